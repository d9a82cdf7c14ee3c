//! Kinematics against independent evidence: central finite differences for J and J̇, the
//! gradient of the potential energy for g(q), and the standard DH model for FK.

mod common;

use common::{lwr, Rng};
use nalgebra::{DMatrix, Isometry3, Matrix4, Vector3};
use strata_core::kinematics::{forward_kinematics, frame_pose, gravity_torques, jacobian, jacobian_derivative, pose, potential_energy, GRAVITY};
use strata_core::RobotModel;

const H: f64 = 1e-6;

fn shifted(q: &[f64], direction: &[f64], h: f64) -> Vec<f64> {
    q.iter().zip(direction).map(|(a, d)| a + h * d).collect()
}

/// Column j of J by central differences: linear velocity of the origin and the rotation
/// vector of R(q + h e_j) R(q − h e_j)ᵀ over 2h.
fn jacobian_fd(model: &RobotModel, q: &[f64], frame: usize) -> DMatrix<f64> {
    let n = model.dof();
    let mut jac = DMatrix::zeros(6, n);
    for j in 0..n {
        let mut e = vec![0.0; n];
        e[j] = 1.0;
        let plus = pose(model, &shifted(q, &e, H), frame);
        let minus = pose(model, &shifted(q, &e, -H), frame);
        let v = (plus.translation.vector - minus.translation.vector) / (2.0 * H);
        let w = (plus.rotation * minus.rotation.inverse()).scaled_axis() / (2.0 * H);
        jac.column_mut(j).copy_from_slice(&[v.x, v.y, v.z, w.x, w.y, w.z]);
    }
    jac
}

#[test]
fn jacobian_matches_finite_differences_at_200_configurations() {
    let model = lwr();
    let mut rng = Rng::new(1);
    let mut worst: f64 = 0.0;
    for _ in 0..200 {
        let q = rng.lwr_configuration(&model);
        for frame in [model.tip, model.frame_id("lwr_link_4").unwrap()] {
            let analytic = jacobian(&model, &forward_kinematics(&model, &q), frame);
            let numeric = jacobian_fd(&model, &q, frame);
            worst = worst.max((analytic - numeric).abs().max());
        }
    }
    assert!(worst < 1e-8, "largest |J − J_fd| = {worst:e}");
}

#[test]
fn jacobian_derivative_matches_finite_differences_at_200_configurations() {
    let model = lwr();
    let mut rng = Rng::new(2);
    let mut worst: f64 = 0.0;
    for _ in 0..200 {
        let q = rng.lwr_configuration(&model);
        let qdot: Vec<f64> = rng.vector(7, -2.0, 2.0).iter().copied().collect();
        let analytic = jacobian_derivative(&model, &forward_kinematics(&model, &q), &qdot, model.tip);
        // d/dt J(q(t)) = (J(q + h q̇) − J(q − h q̇)) / 2h.
        let plus = jacobian(&model, &forward_kinematics(&model, &shifted(&q, &qdot, H)), model.tip);
        let minus = jacobian(&model, &forward_kinematics(&model, &shifted(&q, &qdot, -H)), model.tip);
        let numeric = (plus - minus) / (2.0 * H);
        let scale = analytic.abs().max().max(1.0);
        worst = worst.max((analytic - numeric).abs().max() / scale);
    }
    assert!(worst < 1e-7, "largest relative |J̇ − J̇_fd| = {worst:e}");
}

#[test]
fn gravity_torques_are_the_gradient_of_potential_energy() {
    let model = lwr();
    let mut rng = Rng::new(3);
    let mut worst: f64 = 0.0;
    for _ in 0..200 {
        let q = rng.lwr_configuration(&model);
        let g = gravity_torques(&model, &forward_kinematics(&model, &q), &GRAVITY);
        for j in 0..7 {
            let mut e = vec![0.0; 7];
            e[j] = 1.0;
            let up = potential_energy(&model, &forward_kinematics(&model, &shifted(&q, &e, H)), &GRAVITY);
            let down = potential_energy(&model, &forward_kinematics(&model, &shifted(&q, &e, -H)), &GRAVITY);
            worst = worst.max((g[j] - (up - down) / (2.0 * H)).abs());
        }
    }
    assert!(worst < 1e-6, "largest |g − ∂U/∂q| = {worst:e} Nm");
}

#[test]
fn gravity_at_the_stretched_pose_is_zero_and_a_bent_shoulder_carries_the_arm() {
    let model = lwr();
    let g0 = gravity_torques(&model, &forward_kinematics(&model, &[0.0; 7]), &GRAVITY);
    assert!(g0.abs().max() < 1e-9, "upright arm needs no torque, got {g0}");
    // Shoulder at 90°: joint 2 holds every moving mass beyond it at its COM lever.
    let q = [0.0, std::f64::consts::FRAC_PI_2, 0.0, 0.0, 0.0, 0.0, 0.0];
    let g = gravity_torques(&model, &forward_kinematics(&model, &q), &GRAVITY);
    let placements = forward_kinematics(&model, &q);
    let joint2 = placements.origin[1];
    let moment: f64 = model
        .bodies
        .iter()
        .filter(|b| b.joint.is_some_and(|j| j >= 1))
        .map(|b| {
            let c = placements.child[b.joint.unwrap()] * nalgebra::Point3::from(b.com);
            // Axis −y: torque to hold = −(r × m g)·(−y).
            let r = c.coords - joint2;
            -(r.cross(&(GRAVITY * b.mass))).dot(&-Vector3::y())
        })
        .sum();
    assert!((g[1] - moment).abs() < 1e-9 && g[1].abs() > 10.0, "g2 = {}, expected {moment}", g[1]);
}

/// Standard DH: T_i = Rz(θ_i) Tz(d_i) Tx(a_i) Rx(α_i).
fn dh_pose(q: &[f64]) -> Matrix4<f64> {
    use std::f64::consts::FRAC_PI_2 as P;
    let d = [0.3105, 0.0, 0.4, 0.0, 0.39, 0.0, 0.078];
    let alpha = [P, -P, -P, P, P, -P, 0.0];
    let mut t = Matrix4::identity();
    for i in 0..7 {
        let (ct, st) = (q[i].cos(), q[i].sin());
        let (ca, sa) = (alpha[i].cos(), alpha[i].sin());
        #[rustfmt::skip]
        let link = Matrix4::new(
            ct, -st * ca,  st * sa, 0.0,
            st,  ct * ca, -ct * sa, 0.0,
            0.0,      sa,       ca, d[i],
            0.0,     0.0,      0.0, 1.0,
        );
        t *= link;
    }
    t
}

#[test]
fn forward_kinematics_equals_the_standard_dh_model() {
    let model = lwr();
    let mut rng = Rng::new(4);
    for _ in 0..200 {
        let q = rng.lwr_configuration(&model);
        let ours: Isometry3<f64> = frame_pose(&model, &forward_kinematics(&model, &q), model.tip);
        let diff = (ours.to_homogeneous() - dh_pose(&q)).abs().max();
        assert!(diff < 1e-12, "FK differs from DH by {diff:e} at q = {q:?}");
    }
    let home = pose(&model, &[0.0; 7], model.tip);
    assert!((home.translation.vector - Vector3::new(0.0, 0.0, 1.1785)).norm() < 1e-12);
}

#[test]
fn model_reads_the_lwr_chain_and_limits() {
    let model = lwr();
    assert_eq!(model.dof(), 7);
    assert_eq!(model.joint_names(), (1..=7).map(|i| format!("lwr_joint_{i}")).collect::<Vec<_>>());
    let deg = std::f64::consts::PI / 180.0;
    let limits = model.limits();
    for (l, (p, v, e)) in limits.iter().zip([
        (170., 110., 176.),
        (120., 110., 176.),
        (170., 128., 100.),
        (120., 128., 100.),
        (170., 204., 100.),
        (120., 184., 38.),
        (170., 184., 38.),
    ]) {
        assert!((l.upper - p * deg).abs() < 1e-9 && (l.lower + p * deg).abs() < 1e-9);
        assert!((l.velocity - v * deg).abs() < 1e-9 && (l.effort - e).abs() < 1e-9);
    }
    assert!((model.moving_mass() - (4.0 * 2.303 + 1.601 + 1.493 + 0.109)).abs() < 1e-9);
}

#[test]
fn bad_urdfs_are_refused_with_the_name_of_what_is_wrong() {
    let err = RobotModel::from_urdf_str("<robot name='x'><link name='a'/></robot", None, None).unwrap_err();
    assert!(err.to_string().contains("does not parse"), "{err}");
    let err = RobotModel::from_urdf_str(strata_robots::KUKA_LWR4_URDF, None, Some("no_such_link")).unwrap_err();
    assert_eq!(err.to_string(), "URDF has no link named 'no_such_link'");
    let bent = strata_robots::KUKA_LWR4_URDF.replacen("<axis xyz=\"0 0 1\"/>", "<axis xyz=\"0 0 0\"/>", 1);
    let err = RobotModel::from_urdf_str(&bent, None, None).unwrap_err();
    assert!(err.to_string().starts_with("joint 'lwr_joint_1': axis"), "{err}");
}

#[test]
fn the_inertia_matrix_gives_the_kinetic_energy_of_finite_difference_body_velocities() {
    // ½ q̇ᵀ M q̇ = Σ ½ m |v_c|² + ½ ωᵀ I ω, with v_c and ω of every body from central
    // differences of its pose along q̇.
    use strata_core::kinematics::joint_space_inertia;
    let model = lwr();
    let mut rng = Rng::new(5);
    for _ in 0..50 {
        let q = rng.lwr_configuration(&model);
        let qdot: Vec<f64> = rng.vector(7, -1.0, 1.0).iter().copied().collect();
        let m = joint_space_inertia(&model, &forward_kinematics(&model, &q));
        assert!((&m - m.transpose()).abs().max() < 1e-12);
        assert!(m.clone().cholesky().is_some(), "M(q) must be positive definite");
        let v = nalgebra::DVector::from_column_slice(&qdot);
        let energy = 0.5 * (v.transpose() * &m * &v)[0];
        let (plus, minus) = (forward_kinematics(&model, &shifted(&q, &qdot, H)), forward_kinematics(&model, &shifted(&q, &qdot, -H)));
        let mut expected = 0.0;
        for b in model.bodies.iter().filter(|b| b.joint.is_some()) {
            let j = b.joint.unwrap();
            let (fp, fm) = (plus.child[j], minus.child[j]);
            let vc = ((fp * nalgebra::Point3::from(b.com)) - (fm * nalgebra::Point3::from(b.com))) / (2.0 * H);
            let w = (fp.rotation * fm.rotation.inverse()).scaled_axis() / (2.0 * H);
            let r = forward_kinematics(&model, &q).child[j].rotation.to_rotation_matrix();
            let inertia = r.matrix() * b.inertia * r.matrix().transpose();
            expected += 0.5 * b.mass * vc.norm_squared() + 0.5 * w.dot(&(inertia * w));
        }
        assert!((energy - expected).abs() < 1e-7 * expected.max(1e-3), "½q̇ᵀMq̇ = {energy}, bodies give {expected}");
    }
}
