//! The task types of Table I in closed loop: eq. 9–11 (the error of a task alone decays as
//! exp(−Λt)), and the force tasks against an ideal IFC (identity 15: τ = K (q_v − q)).

mod common;

use common::{lwr, Rng};
use nalgebra::{DMatrix, DVector, Vector3};
use strata_core::hierarchy::combine;
use strata_core::kinematics::{forward_kinematics, jacobian};
use strata_core::tasks::{model_wrench, pinv_derivative, pose_vector};
use strata_core::{DesiredIn, Feedback, Gain, HierarchyOptions, Level, RobotModel, RobotState, Subspace, Task, TaskKind, TaskSpec, Term, Trajectory};

const K: f64 = 400.0;

fn spec(kind: TaskKind, subspace: Subspace, gain: Gain, desired: Trajectory, desired_in: DesiredIn) -> TaskSpec {
    TaskSpec { priority: 1, kind, subspace, gain, desired, desired_in, feedforward: false }
}

/// Integrates q̇_v of one task alone, the robot following its virtual configuration
/// exactly (q = q_v), and returns the error norm at each step.
fn run_alone(model: &RobotModel, task: &mut Task, q0: &[f64], dt: f64, steps: usize) -> Vec<f64> {
    let mut q_v = q0.to_vec();
    let stiffness = vec![K; 7];
    let zero = vec![0.0; 7];
    let mut errors = Vec::with_capacity(steps);
    for k in 0..steps {
        let state = RobotState { q: &q_v, qdot: &zero, q_v: &q_v, stiffness: &stiffness, damping: &[], measured_wrench: None, measured_torque: None };
        let out = task.evaluate(model, &state, k as f64 * dt);
        errors.push(out.error.norm());
        let (qdot, _) = combine(&[Level { priority: 1, a: out.a, lambda: out.lambda }], &[false; 7], &HierarchyOptions::default());
        for (q, v) in q_v.iter_mut().zip(qdot.iter()) {
            *q += dt * v;
        }
    }
    errors
}

fn assert_exponential(errors: &[f64], gain: f64, dt: f64, what: &str) {
    let e0 = errors[0];
    let mut worst: f64 = 0.0;
    for (k, e) in errors.iter().enumerate() {
        let expected = e0 * (-gain * k as f64 * dt).exp();
        worst = worst.max((e - expected).abs() / expected);
    }
    assert!(worst < 0.01, "{what}: error departs from exp(−Λt) by {:.3} %", worst * 100.0);
}

#[test]
fn a_pose_task_alone_decays_as_exp_minus_lambda_t() {
    let model = lwr();
    let q0 = [0.3, 0.6, -0.2, -1.3, 0.3, 0.8, 0.2];
    let start = strata_core::kinematics::pose(&model, &q0, model.tip);
    // Target: 6 cm away and turned by 0.15 rad.
    let mut target = pose_vector(&start);
    target[0] += 0.03;
    target[1] -= 0.04;
    target[2] += 0.03;
    let turned = nalgebra::UnitQuaternion::from_scaled_axis(Vector3::new(0.05, -0.1, 0.1)) * start.rotation;
    target.fixed_rows_mut::<3>(3).copy_from(&turned.scaled_axis());
    let gain = 3.0;
    let kind = TaskKind::Pose { frame: model.tip };
    let mut task = Task::new(spec(kind, Subspace::full(6), Gain::Scalar(gain), Trajectory::constant(target), DesiredIn::Full));
    let dt = 2e-4;
    let errors = run_alone(&model, &mut task, &q0, dt, 7500); // 1.5 s: e^{-4.5}
    assert!(errors[0] > 0.05);
    assert_exponential(&errors, gain, dt, "pose");
}

#[test]
fn a_joint_task_alone_decays_as_exp_minus_lambda_t() {
    let model = lwr();
    let q0 = [0.3, 0.6, -0.2, -1.3, 0.3, 0.8, 0.2];
    let target = DVector::from_column_slice(&[0.0, 0.3, 0.1, -1.0, 0.0, 0.5, 0.0]);
    let gain = 0.6;
    let mut task = Task::new(spec(TaskKind::JointPosition, Subspace::full(7), Gain::Scalar(gain), Trajectory::constant(target), DesiredIn::Full));
    let dt = 1e-4;
    let errors = run_alone(&model, &mut task, &q0, dt, 30000); // 3 s
    assert_exponential(&errors, gain, dt, "joint");
}

#[test]
fn a_moving_target_lags_by_rate_over_gain_and_feedforward_removes_the_lag() {
    // Table II's circle in y-z, pose task in the 2-D position subspace.
    let model = lwr();
    let q0 = [0.0, 0.7, 0.0, -1.4, 0.0, 0.9, 0.0];
    let (radius, frequency, gain) = (0.05, 0.25, 10.0);
    let circle = Trajectory::hold_initial().with(Term::Circle { axes: [1, 2], radius, frequency_hz: frequency });
    let make = |feedforward: bool| {
        let mut s = spec(TaskKind::Pose { frame: model.tip }, Subspace::axes(6, &[1, 2]), Gain::Scalar(gain), circle.clone(), DesiredIn::Full);
        s.feedforward = feedforward;
        Task::new(s)
    };
    let dt = 1e-3;
    let lagging = run_alone(&model, &mut make(false), &q0, dt, 4000);
    let tracking = run_alone(&model, &mut make(true), &q0, dt, 4000);
    // Steady state of ė = σ̇_d − Λe for a circle of speed v = 2πfR: |e| = v/√(Λ² + ω²).
    let omega = std::f64::consts::TAU * frequency;
    let expected = radius * omega / (gain * gain + omega * omega).sqrt();
    let late = |e: &[f64]| e[2000..].iter().copied().fold(0.0, f64::max);
    assert!((late(&lagging) - expected).abs() / expected < 0.02, "lag {} vs {expected}", late(&lagging));
    assert!(late(&tracking) < 0.01 * expected, "feed-forward leaves {}", late(&tracking));
}

/// Ideal IFC: q follows a prescribed motion, τ = K (q_v − q), and q_v integrates the
/// task's q̇_v. Returns σ − σ_d at the end, and the largest error over the last second.
fn ifc_run(model: &RobotModel, spec: TaskSpec, seconds: f64) -> (DVector<f64>, f64) {
    let dt = 1e-4;
    let steps = (seconds / dt) as usize;
    let stiffness = vec![K; 7];
    let q_of = |t: f64| -> (Vec<f64>, Vec<f64>) {
        let base = [0.2, 0.7, -0.1, -1.4, 0.2, 0.8, 0.1];
        let q = (0..7).map(|j| base[j] + 0.1 * (0.7 * t + j as f64).sin()).collect();
        let qdot = (0..7).map(|j| 0.07 * (0.7 * t + j as f64).cos()).collect();
        (q, qdot)
    };
    let mut q_v = q_of(0.0).0;
    q_v[1] += 0.01; // some initial deflection
    let mut task = Task::new(spec);
    let mut late = 0.0_f64;
    let mut last = DVector::zeros(0);
    for k in 0..steps {
        let t = k as f64 * dt;
        let (q, qdot) = q_of(t);
        let state = RobotState { q: &q, qdot: &qdot, q_v: &q_v, stiffness: &stiffness, damping: &[], measured_wrench: None, measured_torque: None };
        let out = task.evaluate(model, &state, t);
        last = -out.error.clone();
        if t > seconds - 1.0 {
            late = late.max(out.error.norm());
        }
        let (v, _) = combine(&[Level { priority: 1, a: out.a, lambda: out.lambda }], &[false; 7], &HierarchyOptions::default());
        for (qv, v) in q_v.iter_mut().zip(v.iter()) {
            *qv += dt * v;
        }
    }
    (last, late)
}

#[test]
fn a_wrench_task_reaches_its_static_wrench_while_the_robot_moves() {
    // Table II's first task: 8 N along x, Λ = 2.5, S = e_x; plus a full 6-D variant.
    let model = lwr();
    let kind = TaskKind::Wrench { frame: model.tip, feedback: Feedback::Model };
    let table2 = spec(kind.clone(), Subspace::axes(6, &[0]), Gain::Scalar(2.5), Trajectory::constant(DVector::from_element(1, 8.0)), DesiredIn::Subspace);
    let (_, late) = ifc_run(&model, table2, 5.0);
    assert!(late < 8.0 * 2e-3, "1-D wrench error over the last second {late} N");
    let wrench = DVector::from_column_slice(&[8.0, -3.0, 5.0, 0.5, 0.2, -0.4]);
    let full = spec(kind, Subspace::full(6), Gain::Scalar(2.5), Trajectory::constant(wrench.clone()), DesiredIn::Full);
    let (_, late) = ifc_run(&model, full, 5.0);
    assert!(late < wrench.norm() * 2e-3, "6-D wrench error over the last second {late}");
}

#[test]
fn without_the_eta_compensation_the_wrench_task_lags_a_moving_robot() {
    // Evidence that η = Ȧ_h (q_v − q) − A_h q̇ matters: drop it and the error stays large.
    let model = lwr();
    let stiffness = vec![K; 7];
    let kind = TaskKind::Wrench { frame: model.tip, feedback: Feedback::Model };
    let s = spec(kind, Subspace::axes(6, &[0]), Gain::Scalar(2.5), Trajectory::constant(DVector::from_element(1, 8.0)), DesiredIn::Subspace);
    let dt = 1e-4;
    let mut q_v = vec![0.2, 0.71, -0.1, -1.4, 0.2, 0.8, 0.1];
    let mut worst = 0.0_f64;
    let mut task = Task::new(s);
    for k in 0..50000 {
        let t = k as f64 * dt;
        let q: Vec<f64> = (0..7)
            .map(|j| [0.2, 0.7, -0.1, -1.4, 0.2, 0.8, 0.1][j] + 0.1 * (0.7 * t + j as f64).sin())
            .collect();
        let qdot: Vec<f64> = (0..7).map(|j| 0.07 * (0.7 * t + j as f64).cos()).collect();
        let state = RobotState { q: &q, qdot: &qdot, q_v: &q_v, stiffness: &stiffness, damping: &[], measured_wrench: None, measured_torque: None };
        let out = task.evaluate(&model, &state, t);
        let lambda = DVector::from_element(1, 2.5 * out.error[0]); // Λσ̃ only
        if t > 4.0 {
            worst = worst.max(out.error.norm());
        }
        let (v, _) = combine(&[Level { priority: 1, a: out.a, lambda }], &[false; 7], &HierarchyOptions::default());
        for (qv, v) in q_v.iter_mut().zip(v.iter()) {
            *qv += dt * v;
        }
    }
    assert!(worst > 0.1, "without η the error stays at {worst} N");
}

#[test]
fn a_joint_torque_task_reaches_its_static_torque_while_the_robot_moves() {
    let model = lwr();
    let target = DVector::from_column_slice(&[2.0, -5.0, 1.0, 3.0, 0.0, 0.5, -0.2]);
    let s =
        spec(TaskKind::JointTorque { feedback: Feedback::Model }, Subspace::full(7), Gain::Scalar(1.0), Trajectory::constant(target.clone()), DesiredIn::Full);
    let (_, late) = ifc_run(&model, s, 8.0);
    assert!(late < target.norm() * 2e-3, "torque error over the last second {late} Nm");
    // Table VI's weak joint: only joint 6, σ_d = 0.
    let weak = spec(
        TaskKind::JointTorque { feedback: Feedback::Model },
        Subspace::axes(7, &[5]),
        Gain::Scalar(1.0),
        Trajectory::constant(DVector::zeros(1)),
        DesiredIn::Subspace,
    );
    let (error, _) = ifc_run(&model, weak, 8.0);
    assert!(error[0].abs() < 1e-3, "joint 6 torque {}", error[0]);
}

#[test]
fn the_model_wrench_maps_back_to_the_commanded_torque() {
    // τ = Jᵀ h (eq. 2) for h = J^{T+} τ (eq. 3) whenever τ lies in the range of Jᵀ.
    let model = lwr();
    let mut rng = Rng::new(21);
    for _ in 0..50 {
        let q = rng.lwr_configuration(&model);
        let j = jacobian(&model, &forward_kinematics(&model, &q), model.tip);
        let h_true = rng.vector(6, -10.0, 10.0);
        let tau = j.transpose() * &h_true;
        let q_v: Vec<f64> = q.iter().zip(tau.iter()).map(|(q, t)| q + t / K).collect();
        let h = model_wrench(&j, &[K; 7], &q_v, &q);
        assert!((h - h_true).norm() < 1e-8);
    }
}

#[test]
fn the_pseudo_inverse_derivative_matches_finite_differences() {
    let model = lwr();
    let mut rng = Rng::new(22);
    let h = 1e-6;
    for _ in 0..100 {
        let q = rng.lwr_configuration(&model);
        let qdot: Vec<f64> = rng.vector(7, -1.5, 1.5).iter().copied().collect();
        let at = |s: f64| -> DMatrix<f64> {
            let qs: Vec<f64> = q.iter().zip(&qdot).map(|(a, b)| a + s * b).collect();
            jacobian(&model, &forward_kinematics(&model, &qs), model.tip).transpose()
        };
        let x = at(0.0);
        let x_pinv = strata_core::linalg::pinv(&x);
        let x_dot = (at(h) - at(-h)) / (2.0 * h);
        let numeric = (strata_core::linalg::pinv(&at(h)) - strata_core::linalg::pinv(&at(-h))) / (2.0 * h);
        let analytic = pinv_derivative(&x, &x_pinv, &x_dot);
        let scale = numeric.abs().max().max(1.0);
        assert!((analytic - &numeric).abs().max() / scale < 1e-5);
    }
}

#[test]
fn tool_frame_subspace_uses_tool_axes() {
    // Table IV: with T_IE the rotational rows act about the tool's own x and z axes; a
    // rotation about tool y is left free, whatever the tool orientation.
    let model = lwr();
    let q = [0.4, 0.6, -0.3, -1.2, 0.5, 0.9, 0.7];
    let basis = DMatrix::from_fn(6, 4, |r, c| if (r, c) == (1, 0) || (r, c) == (2, 1) || (r, c) == (3, 2) || (r, c) == (5, 3) { 1.0 } else { 0.0 });
    let s = spec(TaskKind::Pose { frame: model.tip }, Subspace { basis, tool_frame: true }, Gain::Scalar(10.0), Trajectory::hold_initial(), DesiredIn::Full);
    let stiffness = [K; 7];
    let state = RobotState { q: &q, qdot: &[0.0; 7], q_v: &q, stiffness: &stiffness, damping: &[], measured_wrench: None, measured_torque: None };
    let initial = s.current_value(&model, &state);
    let out = s.evaluate(&model, &state, 0.0, &initial);
    let pose = strata_core::kinematics::pose(&model, &q, model.tip);
    let tool_y = pose.rotation * Vector3::y();
    // A joint motion that turns the tool purely about its y axis changes no row.
    let j = jacobian(&model, &forward_kinematics(&model, &q), model.tip);
    let twist = DVector::from_column_slice(&[0.0, 0.0, 0.0, tool_y.x, tool_y.y, tool_y.z]);
    let qdot = strata_core::linalg::pinv(&j) * twist;
    assert!((&out.a * qdot).norm() < 1e-9);
    assert!(out.error.norm() < 1e-12, "hold-initial starts with zero error");
}

#[test]
fn bad_specs_name_what_is_wrong() {
    let model = lwr();
    let kind = TaskKind::Wrench { frame: model.tip, feedback: Feedback::Model };
    let mut s = spec(kind, Subspace::axes(6, &[0]), Gain::Scalar(2.5), Trajectory::constant(DVector::from_element(2, 8.0)), DesiredIn::Subspace);
    assert_eq!(s.check(&model).unwrap_err(), "desired: the desired value has 2 entries, the task space 1");
    s.desired = Trajectory::constant(DVector::from_element(1, 8.0));
    s.gain = Gain::Scalar(-1.0);
    assert_eq!(s.check(&model).unwrap_err(), "gain: gain -1 is not a positive number");
    s.gain = Gain::Full(DMatrix::from_row_slice(1, 1, &[2.0]));
    assert!(s.check(&model).is_ok());
    s.subspace.basis[(0, 0)] = 2.0;
    assert!(s.check(&model).unwrap_err().starts_with("subspace: the columns of S are not orthonormal"));
}

#[test]
fn measured_feedback_replaces_the_model_wrench_and_torque() {
    // With Feedback::Measured, σ is the supplied F/T wrench (or joint torque), not the
    // model's J^{T+} K (q_v − q): the error moves by exactly the difference.
    let model = lwr();
    let q = [0.2, 0.7, -0.1, -1.4, 0.2, 0.8, 0.1];
    let q_v = [0.2, 0.72, -0.1, -1.38, 0.2, 0.8, 0.1];
    let stiffness = [K; 7];
    let j = jacobian(&model, &forward_kinematics(&model, &q), model.tip);
    let h_model = model_wrench(&j, &stiffness, &q_v, &q);
    let offset = [1.5, -2.0, 0.5, 0.1, 0.0, -0.2];
    let measured: [f64; 6] = std::array::from_fn(|i| h_model[i] + offset[i]);
    let tau_measured = [3.0, -1.0, 2.0, 0.5, 0.0, -0.5, 0.25];
    let state = RobotState {
        q: &q,
        qdot: &[0.0; 7],
        q_v: &q_v,
        stiffness: &stiffness,
        damping: &[],
        measured_wrench: Some(measured),
        measured_torque: Some(&tau_measured),
    };
    let wrench = |feedback| {
        spec(TaskKind::Wrench { frame: model.tip, feedback }, Subspace::full(6), Gain::Scalar(1.0), Trajectory::constant(DVector::zeros(6)), DesiredIn::Full)
    };
    let zero = DVector::zeros(6);
    let by_model = wrench(Feedback::Model).evaluate(&model, &state, 0.0, &zero);
    let by_sensor = wrench(Feedback::Measured).evaluate(&model, &state, 0.0, &zero);
    assert!((&by_model.error + &h_model).norm() < 1e-9);
    assert!((&by_model.error - &by_sensor.error - DVector::from_column_slice(&offset)).norm() < 1e-9);
    let torque = spec(
        TaskKind::JointTorque { feedback: Feedback::Measured },
        Subspace::full(7),
        Gain::Scalar(1.0),
        Trajectory::constant(DVector::zeros(7)),
        DesiredIn::Full,
    );
    let out = torque.evaluate(&model, &state, 0.0, &DVector::zeros(7));
    assert!((out.error + DVector::from_column_slice(&tau_measured)).norm() < 1e-12);
}

#[test]
fn damped_model_feedback_takes_the_ifc_damping_torque_out_of_the_model_wrench_and_torque() {
    // σ of `model_damped` is J^{T+}(K (q_v − q) − D q̇) (and K (q_v − q) − D q̇ for a torque
    // task): it differs from identity (15) by exactly J^{T+} D q̇, built here by hand, and
    // not at all when the robot stands still. A and η do not depend on the feedback.
    let model = lwr();
    let q = [0.2, 0.7, -0.1, -1.4, 0.2, 0.8, 0.1];
    let q_v = [0.2, 0.72, -0.1, -1.38, 0.2, 0.8, 0.1];
    let qdot = [0.3, -0.2, 0.1, 0.4, -0.5, 0.2, 0.6];
    let stiffness = [K; 7];
    let damping = [22.0, 25.0, 12.0, 14.0, 3.0, 4.0, 1.5];
    let j = jacobian(&model, &forward_kinematics(&model, &q), model.tip);
    let damping_torque = DVector::from_iterator(7, damping.iter().zip(qdot).map(|(d, v)| d * v));
    let damping_wrench = strata_core::linalg::pinv(&j.transpose()) * &damping_torque;
    assert!(damping_wrench.norm() > 1.0, "the case must move the wrench: {damping_wrench}");
    let wrench = |feedback| {
        spec(TaskKind::Wrench { frame: model.tip, feedback }, Subspace::full(6), Gain::Scalar(1.0), Trajectory::constant(DVector::zeros(6)), DesiredIn::Full)
    };
    let torque =
        |feedback| spec(TaskKind::JointTorque { feedback }, Subspace::full(7), Gain::Scalar(1.0), Trajectory::constant(DVector::zeros(7)), DesiredIn::Full);
    for (qdot, expected_wrench, expected_torque) in [(qdot, damping_wrench.clone(), damping_torque.clone()), ([0.0; 7], DVector::zeros(6), DVector::zeros(7))] {
        let state = RobotState { q: &q, qdot: &qdot, q_v: &q_v, stiffness: &stiffness, damping: &damping, measured_wrench: None, measured_torque: None };
        let (static_w, damped_w) = (
            wrench(Feedback::Model).evaluate(&model, &state, 0.0, &DVector::zeros(6)),
            wrench(Feedback::ModelDamped).evaluate(&model, &state, 0.0, &DVector::zeros(6)),
        );
        // error = σ_d − σ with σ_d = 0: σ_damped = σ_static − J^{T+} D q̇.
        assert!((&damped_w.error - &static_w.error - &expected_wrench).norm() < 1e-9, "{} vs {}", &damped_w.error - &static_w.error, expected_wrench);
        assert_eq!(damped_w.a, static_w.a);
        // λ = Λσ̃ − η with Λ = I: the same η under either feedback.
        assert!(((&damped_w.lambda - &damped_w.error) - (&static_w.lambda - &static_w.error)).norm() < 1e-9);
        let (static_t, damped_t) = (
            torque(Feedback::Model).evaluate(&model, &state, 0.0, &DVector::zeros(7)),
            torque(Feedback::ModelDamped).evaluate(&model, &state, 0.0, &DVector::zeros(7)),
        );
        assert!((&damped_t.error - &static_t.error - &expected_torque).norm() < 1e-9);
        assert_eq!(damped_t.a, static_t.a);
    }
}
