//! Tests of the simulated LWR-IV and its built-in joint impedance controller (eq. 4).
//! Each prints the figure it measures (`cargo test -p strata-lwr-sim -- --nocapture`).

use nalgebra::DVector;
use strata_core::kinematics::{forward_kinematics, jacobian, pose};
use strata_lwr_sim::{JointFriction, LwrSim, MountPose, SimConfig};

/// A bent, non-singular pose (elbow and wrist bent).
const Q0: [f64; 7] = [0.0, 0.6, 0.0, -1.2, 0.0, 0.8, 0.0];

fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max)
}

/// Holds q_v = q0 for `seconds` and returns the largest |q − q0| seen.
fn hold_drift(config: SimConfig, seconds: f64) -> (f64, LwrSim) {
    let ticks = (seconds * config.rate_hz).round() as usize;
    let mut sim = LwrSim::new(config, &Q0).unwrap();
    let mut drift: f64 = 0.0;
    for _ in 0..ticks {
        let s = sim.step(&Q0);
        drift = drift.max(max_abs_diff(&s.q, &Q0));
    }
    (drift, sim)
}

#[test]
fn hold_pose_under_gravity_drifts_less_than_1_mrad_over_10_s() {
    let (drift, sim) = hold_drift(SimConfig::default(), 10.0);
    println!("hold: max |q - q0| over {:.1} s = {drift:.3e} rad", sim.time());
    assert!((sim.time() - 10.0).abs() < 1e-9);
    assert!(drift < 1e-3, "drift {drift} rad");
}

#[test]
fn hold_works_on_a_tilted_mount_and_tool_pose_matches_the_model() {
    let mount = MountPose { xyz: [0.3, -0.2, 0.8], rpy: [0.4, -0.3, 1.0] };
    let config = SimConfig { base_pose: mount, ..SimConfig::default() };
    let (drift, sim) = hold_drift(config, 4.0);
    println!("tilted mount hold: drift {drift:.3e} rad");
    assert!(drift < 1e-3, "drift {drift} rad");
    // The plant's tool pose equals mount · FK(q) of the controller's model.
    let model = sim.model();
    let expected = mount.isometry() * pose(model, sim.q(), model.tip);
    let got = sim.tool_pose();
    let dp = (expected.translation.vector - got.translation.vector).norm();
    let dr = expected.rotation.angle_to(&got.rotation);
    println!("tool pose vs model: {dp:.2e} m, {dr:.2e} rad");
    assert!(dp < 1e-5 && dr < 1e-5);
}

/// Overshoot (fraction of the step) and 2 % settling time of a step response sampled
/// every `dt`.
fn step_metrics(x: &[f64], start: f64, target: f64, dt: f64) -> (f64, f64) {
    let step = target - start;
    let peak = x.iter().map(|v| (v - start) / step).fold(f64::MIN, f64::max);
    let last_out = x.iter().rposition(|v| ((v - target) / step).abs() > 0.02).map_or(0, |k| k + 1);
    (peak - 1.0, last_out as f64 * dt)
}

/// The sampled second-order model of one joint under the IFC: inertia `i`, τ = K(q_v − x)
/// − D ẋ computed at each tick and held for T (zero-order hold), integrated exactly.
fn sampled_model(k: f64, d: f64, i: f64, step: f64, dt: f64, ticks: usize) -> Vec<f64> {
    let (mut x, mut v) = (0.0, 0.0);
    (0..ticks)
        .map(|_| {
            let a = (k * (step - x) - d * v) / i;
            x += v * dt + 0.5 * a * dt * dt;
            v += a * dt;
            x
        })
        .collect()
}

#[test]
fn joint_step_response_matches_the_second_order_model() {
    // Joint 6 is asserted; joint 4 is printed only: its link inertia is coupled to joints
    // 1-3 (off-diagonal M̂), which are compliant too, so it is not a single second-order
    // system; `joint_4_step_response_matches_the_coupled_arm_model` checks it.
    for (joint, asserted) in [(5usize, true), (3, false)] {
        let config = SimConfig::default();
        let dt = config.period();
        let k = config.stiffness[joint];
        let b = config.armature[joint];
        let mut sim = LwrSim::new(config, &Q0).unwrap();
        let inertia = sim.link_inertia_diagonal(&Q0)[joint] + b;
        let d = sim.damping_gains(&Q0)[joint];
        let step = 0.05;
        let mut q_v = Q0;
        q_v[joint] += step;
        let ticks = 1500;
        let x: Vec<f64> = (0..ticks).map(|_| sim.step(&q_v).q[joint]).collect();
        let (os, ts) = step_metrics(&x, Q0[joint], q_v[joint], dt);
        let model = sampled_model(k, d, inertia, step, dt, ticks);
        let (os_m, ts_m) = step_metrics(&model, 0.0, step, dt);
        // The continuous-time figures, for reference.
        let zeta = d / (2.0 * (k * inertia).sqrt());
        let wn = (k / inertia).sqrt();
        let os_c = (-std::f64::consts::PI * zeta / (1.0 - zeta * zeta).sqrt()).exp();
        println!(
            "joint {}: I = {inertia:.4} kg m², D = {d:.2} Nm s/rad, ζ = {zeta:.3}, ωn = {wn:.1} rad/s; \
             overshoot sim {:.3} % / sampled model {:.3} % / continuous {:.3} %; \
             2 % settling sim {:.3} s / model {:.3} s",
            joint + 1,
            os * 100.0,
            os_m * 100.0,
            os_c * 100.0,
            ts,
            ts_m
        );
        if asserted {
            assert!(((os - os_m) / os_m).abs() < 0.10, "overshoot {os} vs model {os_m}");
            assert!(((ts - ts_m) / ts_m).abs() < 0.10, "settling {ts} vs model {ts_m}");
        }
    }
}

/// The sampled linear model of the whole arm about q0: (M̂ + B) ẍ = K(x_v − x) − D ẋ with
/// τ held over each tick; returns joint `joint`'s trajectory for a step of that joint.
fn sampled_arm_model(sim: &LwrSim, joint: usize, step: f64, ticks: usize) -> Vec<f64> {
    let c = sim.config();
    let dt = c.period();
    let mut a = sim.link_inertia_matrix(&Q0);
    for i in 0..7 {
        a[(i, i)] += c.armature[i];
    }
    let a_inv = a.try_inverse().unwrap();
    let d = sim.damping_gains(&Q0);
    let (mut x, mut v) = (DVector::zeros(7), DVector::<f64>::zeros(7));
    (0..ticks)
        .map(|_| {
            let tau = DVector::from_iterator(7, (0..7).map(|i| c.stiffness[i] * (if i == joint { step } else { 0.0 } - x[i]) - d[i] * v[i]));
            let acc = &a_inv * tau;
            x += &v * dt + &acc * (0.5 * dt * dt);
            v += &acc * dt;
            x[joint]
        })
        .collect()
}

#[test]
fn joint_4_step_response_matches_the_coupled_arm_model() {
    // Joint 4 moves links whose inertia couples to joints 1-3 (M̂_24 ≠ 0), and those are
    // compliant too (ωn of joint 2 ≈ 14 rad/s, below joint 4's 28 rad/s), so the step is
    // compared with the sampled linear model of the whole arm, (M̂ + B) ẍ + D ẋ + K x = K x_v.
    let joint = 3;
    let mut sim = LwrSim::new(SimConfig::default(), &Q0).unwrap();
    let dt = sim.config().period();
    let step = 0.05;
    let ticks = 1500;
    let model = sampled_arm_model(&sim, joint, step, ticks);
    let mut q_v = Q0;
    q_v[joint] += step;
    let x: Vec<f64> = (0..ticks).map(|_| sim.step(&q_v).q[joint]).collect();
    let (os, ts) = step_metrics(&x, Q0[joint], q_v[joint], dt);
    let (os_m, ts_m) = step_metrics(&model, 0.0, step, dt);
    println!("joint 4 (coupled arm model): overshoot sim {:.3} % / model {:.3} %; 2 % settling sim {ts:.3} s / model {ts_m:.3} s", os * 100.0, os_m * 100.0);
    assert!(((os - os_m) / os_m).abs() < 0.10, "overshoot {os} vs model {os_m}");
    assert!(((ts - ts_m) / ts_m).abs() < 0.10, "settling {ts} vs model {ts_m}");
}

#[test]
fn controller_inertia_model_matches_the_plant() {
    let mut sim = LwrSim::new(SimConfig::default(), &Q0).unwrap();
    let mut a = sim.link_inertia_matrix(&Q0);
    for i in 0..7 {
        a[(i, i)] += sim.config().armature[i];
    }
    let model: Vec<f64> = a.try_inverse().unwrap().diagonal().iter().copied().collect();
    let plant = sim.plant_inverse_inertia_diagonal();
    let worst = model.iter().zip(&plant).map(|(m, p)| ((m - p) / p).abs()).fold(0.0, f64::max);
    println!("diag((M + B)^-1): model {model:?}\n                  plant {plant:?}; worst relative difference {worst:.2e}");
    assert!(worst < 1e-4, "worst {worst}");
}

#[test]
fn stable_for_k_100_to_2000_at_500_hz_and_1_khz() {
    for rate_hz in [500.0, 1000.0] {
        for k in [100.0, 400.0, 2000.0] {
            let config = SimConfig { rate_hz, stiffness: vec![k; 7], ..SimConfig::default() };
            let mut sim = LwrSim::new(config.clone(), &Q0).unwrap();
            let step = 0.1;
            let q_v: Vec<f64> = Q0.iter().map(|q| q + step).collect();
            // Bounded means: no joint moves faster than an undamped oscillator started by
            // the same step would (step · ωn, ωn from the joint's inertia), with margin.
            let m = sim.link_inertia_diagonal(&Q0);
            let wn_max = (0..7).map(|i| (k / (m[i] + config.armature[i])).sqrt()).fold(0.0, f64::max);
            let bound = 1.5 * step * wn_max;
            let ticks = (10.0 * rate_hz) as usize;
            let (mut max_qdot, mut saturated_ticks) = (0.0f64, 0usize);
            let mut last = None;
            for _ in 0..ticks {
                let s = sim.step(&q_v);
                assert!(s.q.iter().chain(&s.qdot).all(|v| v.is_finite()), "non-finite state");
                max_qdot = max_qdot.max(s.qdot.iter().fold(0.0, |m, v| m.max(v.abs())));
                saturated_ticks += s.saturated.iter().any(|&b| b) as usize;
                last = Some(s);
            }
            let s = last.unwrap();
            let err = max_abs_diff(&s.q, &q_v);
            let vel = s.qdot.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            println!(
                "{rate_hz} Hz, K = {k}: max |q̇| {max_qdot:.3} rad/s, after 10 s |q - q_v| {err:.2e} rad, \
                 |q̇| {vel:.2e} rad/s, saturated ticks {saturated_ticks} (bound on |q̇| {bound:.1})"
            );
            assert!(max_qdot < bound, "max |q̇| {max_qdot} > {bound}");
            assert!(err < 1e-3 && vel < 1e-3, "did not settle: {err} {vel}");
        }
    }
}

#[test]
fn two_runs_of_the_same_commands_are_bit_identical() {
    let run = |bump: f64| -> Vec<u64> {
        let mut sim = LwrSim::new(SimConfig::default(), &Q0).unwrap();
        let mut bits = Vec::new();
        for k in 0..2000 {
            let t = k as f64 * 0.002;
            let mut q_v = Q0;
            q_v[0] += 0.3 * (2.0 * t).sin();
            q_v[3] += 0.2 * (3.0 * t).sin() + bump;
            q_v[5] += 0.4 * (5.0 * t).cos() - 0.4;
            let s = sim.step(&q_v);
            bits.extend(s.q.iter().chain(&s.qdot).chain(&s.tau_measured).map(|v| v.to_bits()));
        }
        bits
    };
    let (a, b) = (run(0.0), run(0.0));
    assert_eq!(a, b, "two identical runs differ");
    // The comparison is not vacuous: a 1e-9 rad change in q_v changes the bits.
    assert_ne!(a, run(1e-9));
    println!("bit-identical: {} values compared", a.len());
}

#[test]
fn unmodelled_tool_mass_sags_by_the_static_deflection() {
    let m = 1.0;
    let config = SimConfig { tool_mass_kg: m, ..SimConfig::default() };
    let k = config.stiffness.clone();
    let gravity = nalgebra::Vector3::from(config.gravity);
    let (drift, sim) = hold_drift(config, 5.0);
    let model = sim.model();
    let placements = forward_kinematics(model, &Q0);
    let j = jacobian(model, &placements, model.tip);
    // Equilibrium K(q_v − q) + ĝ(q) = g(q) + g_tool(q) with g_tool = −J_vᵀ m g:
    // q − q_v = K⁻¹ J_vᵀ m g.
    let jt_f = j.rows(0, 3).transpose() * (gravity * m);
    let predicted = DVector::from_iterator(7, (0..7).map(|i| jt_f[i] / k[i]));
    let sag = DVector::from_iterator(7, (0..7).map(|i| sim.q()[i] - Q0[i]));
    let rel = (&sag - &predicted).norm() / predicted.norm();
    println!("tool mass {m} kg: sag {:?}", sag.as_slice());
    println!("            predicted {:?}; relative error {:.2} %", predicted.as_slice(), rel * 100.0);
    assert!(rel < 0.20, "relative error {rel}");
    let big = predicted.amax();
    for i in 0..7 {
        if predicted[i].abs() > 0.1 * big {
            assert_eq!(sag[i].signum(), predicted[i].signum(), "joint {} sags the wrong way", i + 1);
        }
    }
    // The hold test would catch such a model error: it is far above 1 mrad.
    assert!(drift > 1e-3, "sag {drift}");
}

#[test]
fn joint_torque_sensors_read_gravity_and_the_tool_load_at_rest() {
    let m = 1.0;
    let config = SimConfig { tool_mass_kg: m, ..SimConfig::default() };
    let gravity = nalgebra::Vector3::from(config.gravity);
    let mut sim = LwrSim::new(config, &Q0).unwrap();
    let mut s = sim.step(&Q0);
    for _ in 0..2500 {
        s = sim.step(&Q0);
    }
    // At rest the sensors carry the links and the tool: ĝ(q) − J_vᵀ m g at the sagged q.
    let model = sim.model();
    let j = jacobian(model, &forward_kinematics(model, &s.q), model.tip);
    let tool = j.rows(0, 3).transpose() * (gravity * m);
    let expected = sim.gravity_model(&s.q) - tool;
    let err = (0..7).map(|i| (s.tau_measured[i] - expected[i]).abs()).fold(0.0, f64::max);
    println!("sensor at rest with 1 kg tool: {:?}\n expected {:?}; max error {err:.2e} Nm", s.tau_measured, expected.as_slice());
    assert!(err < 1e-2, "max error {err} Nm");
    // And it is not just τ_c: the commanded torque differs from ĝ by the tool load.
    assert!(max_abs_diff(&s.tau_measured, sim.gravity_model(&s.q).as_slice()) > 1.0);
}

#[test]
fn joint_friction_is_stable_and_leaves_a_bounded_error() {
    let coulomb = vec![2.0; 7];
    let friction = JointFriction { coulomb: coulomb.clone(), viscous: vec![0.5; 7] };
    let config = SimConfig { joint_friction: Some(friction), ..SimConfig::default() };
    let k = config.stiffness.clone();
    let mut sim = LwrSim::new(config, &Q0).unwrap();
    let q_v: Vec<f64> = Q0.iter().map(|q| q + 0.05).collect();
    let mut s = sim.step(&q_v);
    for _ in 0..2500 {
        s = sim.step(&q_v);
        assert!(s.q.iter().all(|v| v.is_finite()));
    }
    // Dry friction stops each joint within its break-away band |q_v − q| ≤ c / K.
    let err: Vec<f64> = (0..7).map(|i| (q_v[i] - s.q[i]).abs()).collect();
    println!("friction: final |q_v - q| {err:?} (bands c/K = {:.4})", coulomb[0] / k[0]);
    for i in 0..7 {
        assert!(err[i] <= coulomb[i] / k[i] * 1.05 + 1e-5, "joint {} error {}", i + 1, err[i]);
    }
}

#[test]
fn config_deserializes_with_defaults() {
    let c: SimConfig = serde_json::from_str("{}").unwrap();
    assert_eq!(c, SimConfig::default());
    let c: SimConfig = serde_json::from_str(r#"{"rate_hz": 1000, "tool_mass_kg": 0.5}"#).unwrap();
    assert_eq!(c.rate_hz, 1000.0);
    assert_eq!(c.substeps, 2);
    assert!(serde_json::from_str::<SimConfig>(r#"{"stifness": [1]}"#).is_err());
    let bad = SimConfig { stiffness: vec![400.0; 6], ..SimConfig::default() };
    assert!(LwrSim::new(bad, &Q0).is_err());
}

/// The model-mismatch switch `gravity_model_error` = e: holding q_v = q0, the arm settles
/// where the spring takes the unbalanced gravity, K (q_v − q) = g(q) − (1 + e) ĝ(q) ≈ −e ĝ.
#[test]
fn gravity_model_error_loads_the_spring_with_minus_e_g() {
    let e = 0.05;
    let config = SimConfig { gravity_model_error: e, ..SimConfig::default() };
    let k = config.stiffness.clone();
    let (_, sim) = hold_drift(config, 3.0);
    let q = sim.q().to_vec();
    let spring: Vec<f64> = (0..7).map(|i| k[i] * (Q0[i] - q[i])).collect();
    // ĝ at q, without the error (the plant's own gravity, which ĝ models exactly here).
    let g = sim.gravity_model(&q) / (1.0 + e);
    let expected: Vec<f64> = g.iter().map(|gi| -e * gi).collect();
    let worst = max_abs_diff(&spring, &expected);
    let scale = expected.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    println!("gravity_model_error {e}: K (q_v - q) = {spring:.3?}, -e g = {expected:.3?}");
    assert!(scale > 0.3, "the pose must load the joints ({scale} Nm)");
    assert!(worst < 0.05 * scale, "spring {spring:?} vs -e g {expected:?}");
    for bad in [-1.5, f64::NAN] {
        let refused = LwrSim::new(SimConfig { gravity_model_error: bad, ..SimConfig::default() }, &Q0);
        assert!(refused.is_err(), "gravity_model_error {bad} was accepted");
    }
}
