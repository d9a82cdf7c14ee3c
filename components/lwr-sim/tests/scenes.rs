//! Tests of the scenes: contact sensing (F/T and Truth against the model wrench), door and
//! drawer, stability in contact, obstacle, person pushing, determinism. Each prints the
//! figures it measures (`cargo test -p strata-lwr-sim --test scenes -- --nocapture`).

use nalgebra::{DMatrix, DVector, Isometry3, UnitQuaternion, Vector3};
use strata_core::kinematics::{forward_kinematics, jacobian, pose};
use strata_core::linalg::pinv;
use strata_core::tasks::{damped_model_torque, model_wrench, pose_error};
use strata_lwr_sim::scene::{Door, Drawer, FlexibleSurface, Obstacle, Paper, PersonPush, Plane, Q0_FRONT, Q0_PEN};
use strata_lwr_sim::{LwrSim, SceneConfig, SimConfig, Step};

fn sim_with(scene: SceneConfig, k: f64) -> LwrSim {
    let q0 = scene.suggested_q0();
    let config = SimConfig { stiffness: vec![k; 7], scene, ..SimConfig::default() };
    LwrSim::new(config, &q0).expect("sim")
}

fn jac(sim: &LwrSim, q: &[f64]) -> DMatrix<f64> {
    let m = sim.model();
    jacobian(m, &forward_kinematics(m, q), m.tip)
}

/// The configuration near `q` whose tool pose is `target` (Newton on J⁺, base = world).
fn ik(sim: &LwrSim, q: &[f64], target: &Isometry3<f64>) -> Vec<f64> {
    let m = sim.model();
    let mut q = q.to_vec();
    for _ in 0..50 {
        let e = pose_error(target, &pose(m, &q, m.tip));
        if e.norm() < 1e-12 {
            break;
        }
        let dq = pinv(&jac(sim, &q)) * e;
        q.iter_mut().zip(dq.iter()).for_each(|(a, b)| *a += b);
    }
    q
}

/// The set point that moves the tool from its pose at `q` by the translation dx[..3]
/// and the rotation vector dx[3..] (world frame, about the tool origin).
fn offset(sim: &LwrSim, q: &[f64], dx: [f64; 6]) -> Vec<f64> {
    let m = sim.model();
    let p = pose(m, q, m.tip);
    let rot = UnitQuaternion::from_scaled_axis(Vector3::new(dx[3], dx[4], dx[5]));
    let target = Isometry3::from_parts((p.translation.vector + Vector3::new(dx[0], dx[1], dx[2])).into(), rot * p.rotation);
    ik(sim, q, &target)
}

/// Ramps q_v from the current q to `target` over `ramp_s` (smoothstep), then holds it
/// until `total_s`. Returns the last step.
fn ramp_and_hold(sim: &mut LwrSim, target: &[f64], ramp_s: f64, total_s: f64) -> Step {
    let start = sim.q().to_vec();
    let rate = sim.config().rate_hz;
    let ticks = (total_s * rate).round() as usize;
    let ramp = (ramp_s * rate).round().max(1.0) as usize;
    let mut last = None;
    for k in 0..ticks {
        let s = ((k + 1) as f64 / ramp as f64).min(1.0);
        let s = s * s * (3.0 - 2.0 * s);
        let q_v: Vec<f64> = start.iter().zip(target).map(|(a, b)| a + s * (b - a)).collect();
        last = Some(sim.step(&q_v));
    }
    last.expect("ticks > 0")
}

fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs().max(1e-12)
}

fn truth_force(sim: &LwrSim, name: &str) -> Vector3<f64> {
    let t = sim.truth();
    let c = t.contacts.iter().find(|c| c.object == name).expect("object in Truth");
    Vector3::from(c.force)
}

fn joint_truth(sim: &LwrSim, name: &str) -> (f64, f64) {
    let t = sim.truth();
    let o = t.objects.iter().find(|o| o.object == name).expect("object in Truth");
    (o.position, o.velocity)
}

#[test]
fn suggested_q0_puts_the_tool_in_front_pointing_along_x() {
    let sim = sim_with(SceneConfig::FreeSpace, 400.0);
    let p = sim.tool_pose();
    let z = p.rotation * Vector3::z();
    println!("Q0_FRONT: tool at {:?}, tool z = {:?}", p.translation.vector.as_slice(), z.as_slice());
    assert!((p.translation.vector - Vector3::new(0.55, 0.0, 0.6)).norm() < 1e-3);
    assert!((z - Vector3::x()).norm() < 1e-3);
    let sim = sim_with(SceneConfig::Paper(Paper::default()), 400.0);
    let p = sim.tool_pose();
    assert!((p.translation.vector - Vector3::new(0.45, 0.0, 0.6)).norm() < 1e-3);
}

/// In free space the true external wrench is 0. While the joints move steadily, identity
/// (15) reads the IFC's damping torque D q̇ as a wrench; `model_damped` subtracts it, with
/// D taken at the start as the hardware's Model gives it. What is left is the joints'
/// friction and the arm's dynamics.
#[test]
fn while_the_arm_moves_in_free_space_the_damped_model_wrench_reads_far_less_than_identity_15() {
    let mut sim = sim_with(SceneConfig::FreeSpace, 400.0);
    let q0 = sim.q().to_vec();
    let damping_at_start = sim.damping_gains(&q0);
    let stiffness = sim.config().stiffness.clone();
    let rate = sim.config().rate_hz;
    let velocity = [0.15, 0.15, 0.15, -0.15, 0.15, 0.15, 0.15];
    let (mut static_sum, mut damped_sum, mut samples) = (0.0, 0.0, 0);
    for k in 1..=(2.0 * rate) as usize {
        let t = k as f64 / rate;
        let q_v: Vec<f64> = q0.iter().zip(velocity).map(|(q, v)| q + v * t).collect();
        let s = sim.step(&q_v);
        if t < 1.0 {
            continue; // the start transient
        }
        let j = jac(&sim, &s.q);
        let j_t_pinv = pinv(&j.transpose());
        let h_static = model_wrench(&j, &stiffness, &q_v, &s.q);
        let h_damped = &j_t_pinv * damped_model_torque(&stiffness, &damping_at_start, &q_v, &s.q, &s.qdot);
        static_sum += h_static.rows(0, 3).norm();
        damped_sum += h_damped.rows(0, 3).norm();
        samples += 1;
    }
    let (static_mean, damped_mean) = (static_sum / samples as f64, damped_sum / samples as f64);
    println!("free space, |q̇| = 0.4 rad/s: mean |force| read by identity (15) {static_mean:.2} N, by model_damped {damped_mean:.2} N (true 0)");
    assert!(static_mean > 2.0, "identity (15) reads only {static_mean} N: the motion is too slow to show the damping torque");
    assert!(damped_mean < 0.25 * static_mean, "model_damped reads {damped_mean} N against identity (15)'s {static_mean} N");
}

/// Presses into `scene` by commanding the tool `depth` beyond its start along +x, and
/// compares the model wrench, the F/T wrench and Truth along x.
fn static_contact(scene: SceneConfig, name: &str, depth: f64) -> (LwrSim, f64) {
    let mut sim = sim_with(scene, 400.0);
    let q0 = sim.q().to_vec();
    let q_v = offset(&sim, &q0, [depth, 0.0, 0.0, 0.0, 0.0, 0.0]);
    let s = ramp_and_hold(&mut sim, &q_v, 1.0, 4.0);
    let h = model_wrench(&jac(&sim, &s.q), &sim.config().stiffness, &q_v, &s.q);
    let truth = truth_force(&sim, name);
    let ft = s.tool_wrench;
    println!(
        "{name}: model wrench {:?}\n  F/T {:?}\n  Truth force {:?}; |qdot| max {:.2e}",
        h.as_slice().iter().map(|x| format!("{x:.3}")).collect::<Vec<_>>(),
        ft.iter().map(|x| format!("{x:.3}")).collect::<Vec<_>>(),
        truth.as_slice(),
        s.qdot.iter().fold(0.0f64, |m, x| m.max(x.abs()))
    );
    println!(
        "  normal force: model {:.3} N, F/T {:.3} N, Truth {:.3} N (errors {:.2} %, {:.2} %)",
        h[0],
        ft[0],
        truth.x,
        100.0 * rel(h[0], truth.x),
        100.0 * rel(ft[0], truth.x)
    );
    assert!(truth.x > 5.0 && truth.x < 15.0, "static force {} N not in 5-15 N", truth.x);
    assert!(rel(h[0], truth.x) < 0.05, "model wrench {} vs Truth {}", h[0], truth.x);
    assert!(rel(ft[0], truth.x) < 0.05, "F/T {} vs Truth {}", ft[0], truth.x);
    // The F/T force equals the Truth force and the model wrench in every component, the
    // tangential (friction) ones included.
    for i in 0..3 {
        assert!((ft[i] - truth[i]).abs() < 0.05 * truth.x, "F/T {ft:?} vs Truth {truth:?}");
        assert!((ft[i] - h[i]).abs() < 0.05 * truth.x, "F/T {ft:?} vs model {h:?}");
    }
    (sim, truth.x)
}

#[test]
fn static_contact_on_the_flexible_surface_matches_model_truth_and_spring() {
    let surface = FlexibleSurface::default();
    let k = surface.stiffness_n_per_m;
    let (sim, f) = static_contact(SceneConfig::FlexibleSurface(surface), "surface", 0.04);
    let (delta, v) = joint_truth(&sim, "surface");
    println!("  spring: k δ = {k} × {delta:.5} = {:.3} N vs Truth {f:.3} N (v = {v:.1e})", k * delta);
    assert!(rel(k * delta, f) < 0.02, "k δ = {} vs {}", k * delta, f);
}

/// An obstacle scene may carry the flexible plate of surface tracking: the same spring
/// and the same contact sensing, and the box (not there yet) reports no force.
#[test]
fn obstacle_scene_with_a_flexible_surface_senses_the_plate() {
    let surface = FlexibleSurface::default();
    let k = surface.stiffness_n_per_m;
    let obstacle = Obstacle { appear_at_s: 100.0, flexible_surface: Some(surface), ..Obstacle::default() };
    let (sim, f) = static_contact(SceneConfig::Obstacle(obstacle), "surface", 0.04);
    let (delta, _) = joint_truth(&sim, "surface");
    println!("  obstacle scene: k δ = {:.3} N vs Truth {f:.3} N", k * delta);
    assert!(rel(k * delta, f) < 0.02, "k δ = {} vs {}", k * delta, f);
    assert_eq!(truth_force(&sim, "obstacle").norm(), 0.0);
}

#[test]
fn static_contact_on_the_table_matches_model_and_truth() {
    static_contact(SceneConfig::Table(Plane::default()), "table", 0.032);
}

#[test]
fn static_contact_with_the_pen_on_paper_matches_model_and_truth() {
    let (sim, f) = static_contact(SceneConfig::Paper(Paper::default()), "paper", 0.022);
    // The pen tip is 0.1 m ahead of the tool origin on the tool axis, so the F/T torque
    // is r × f with r = R_tool (0, 0, 0.1), and it matches the model wrench's torque.
    let w = sim.tool_wrench();
    let s_q = sim.q().to_vec();
    let q_v = offset(&sim, &Q0_PEN, [0.022, 0.0, 0.0, 0.0, 0.0, 0.0]);
    let h = model_wrench(&jac(&sim, &s_q), &sim.config().stiffness, &q_v, &s_q);
    let r = sim.tool_pose().rotation * Vector3::new(0.0, 0.0, 0.1);
    let m = r.cross(&Vector3::new(w[0], w[1], w[2]));
    println!("  pen: F/T torque {:?}\n  r × f {:?}\n  model torque {:?} (normal {f:.2} N)", &w[3..], m.as_slice(), &h.as_slice()[3..]);
    let tol = 0.05 * 0.1 * f;
    for i in 0..3 {
        assert!((w[3 + i] - m[i]).abs() < tol, "torque {w:?} vs r × f {m:?}");
        assert!((w[3 + i] - h[3 + i]).abs() < tol, "torque {w:?} vs model {h:?}");
    }
}

/// Pushes the tool by `dx` (twist) with the handle grasped; returns (Δ joint position,
/// grasp force on the object).
fn push_articulated(scene: SceneConfig, name: &str, dx: [f64; 6]) -> (f64, Vector3<f64>, LwrSim) {
    let mut sim = sim_with(scene, 400.0);
    let (p0, _) = joint_truth(&sim, name);
    let q0 = sim.q().to_vec();
    let q_v = offset(&sim, &q0, dx);
    ramp_and_hold(&mut sim, &q_v, 1.0, 3.0);
    let (p1, _) = joint_truth(&sim, name);
    let f = truth_force(&sim, name);
    (p1 - p0, f, sim)
}

#[test]
fn door_opens_along_its_circle_and_resists_radial_and_axial_pushes() {
    let door = || SceneConfig::Door(Door::default());
    // Along the circle: the handle turns by −0.1 rad about the (vertical) hinge axis at
    // r = 0.5 m, hinge at +y: Δp = (−r sin 0.1, r (1 − cos 0.1), 0), and the tool turns with it.
    let (r, phi) = (Door::default().radius_m, 0.1f64);
    let arc = [-r * phi.sin(), r * (1.0 - phi.cos()), 0.0, 0.0, 0.0, -phi];
    let (d_pull, f_pull, sim) = push_articulated(door(), "door", arc);
    // The door's spring alone: k φ / r (plus the leaf's inertia, at rest: none).
    let spring = Door::default().stiffness_nm_per_rad * d_pull / r;
    let ft = sim.tool_wrench();
    let (d_rad, f_rad, _) = push_articulated(door(), "door", [0.0, 0.02, 0.0, 0.0, 0.0, 0.0]);
    let (d_ax, f_ax, _) = push_articulated(door(), "door", [0.0, 0.0, 0.02, 0.0, 0.0, 0.0]);
    println!(
        "door: along the arc (5 cm, 0.1 rad): angle {d_pull:.4} rad, grasp force {:.2} N (F/T {:.2} N; the spring alone: {spring:.2} N)\n  \
         radial push 2 cm: angle {d_rad:.2e} rad, force {:.2} N\n  axial push 2 cm: angle {d_ax:.2e} rad, force {:.2} N",
        f_pull.norm(),
        Vector3::new(ft[0], ft[1], ft[2]).norm(),
        f_rad.norm(),
        f_ax.norm()
    );
    // Allowed: ≈ 0.1 rad, against a 5 N·m/rad spring only.
    assert!(d_pull > 0.08 && d_pull < 0.11, "door angle {d_pull}");
    // Orthogonal: the arm's Cartesian stiffness is not isotropic, so a radial set-point
    // offset has a small tangential component that turns the door a little.
    assert!(d_rad.abs() < 0.1 * d_pull && d_ax.abs() < 0.1 * d_pull);
    assert!(f_rad.norm() > 5.0 * f_pull.norm() && f_ax.norm() > 5.0 * f_pull.norm());
    // The F/T reads the grasp force.
    assert!((Vector3::new(ft[0], ft[1], ft[2]) - f_pull).norm() < 0.05 * f_pull.norm().max(1.0));
}

#[test]
fn drawer_slides_along_its_axis_against_friction_and_resists_orthogonal_pushes() {
    let drawer = Drawer::default();
    let a = drawer.axis;
    let friction = drawer.friction_n;
    let scene = || SceneConfig::Drawer(Drawer::default());
    let pull = 0.05;
    let (d_pull, f_pull, _) = push_articulated(scene(), "drawer", [pull * a[0], pull * a[1], pull * a[2], 0.0, 0.0, 0.0]);
    // While sliding (mid-ramp, constant speed), the pull is the dry friction plus c v.
    let mut sim = sim_with(scene(), 400.0);
    let q0 = sim.q().to_vec();
    let q_v = offset(&sim, &q0, [pull * a[0], pull * a[1], pull * a[2], 0.0, 0.0, 0.0]);
    ramp_and_hold(&mut sim, &q_v, 1.0, 0.5);
    let (_, v_mid) = joint_truth(&sim, "drawer");
    let f_mid = truth_force(&sim, "drawer").dot(&Vector3::from(a));
    let expected_mid = friction + Drawer::default().damping_n_s_per_m * v_mid;
    // Orthogonal in the x-y plane, and vertical.
    let (d_side, f_side, _) = push_articulated(scene(), "drawer", [-0.02 * a[1], 0.02 * a[0], 0.0, 0.0, 0.0, 0.0]);
    let (d_up, f_up, _) = push_articulated(scene(), "drawer", [0.0, 0.0, 0.02, 0.0, 0.0, 0.0]);
    let f_along = f_pull.dot(&Vector3::from(a));
    println!(
        "drawer: pull 5 cm along the axis: slid {d_pull:.4} m, final force along the axis {f_along:.2} N; \
         mid-ramp at {v_mid:.4} m/s: {f_mid:.3} N vs friction + c v = {expected_mid:.3} N\n  \
         sideways 2 cm: slid {d_side:.2e} m, force {:.2} N\n  up 2 cm: slid {d_up:.2e} m, force {:.2} N",
        f_side.norm(),
        f_up.norm()
    );
    assert!(d_pull > 0.04 && d_pull < 0.055, "drawer slid {d_pull}");
    assert!(v_mid > 0.03, "not sliding at mid-ramp: {v_mid}");
    assert!(rel(f_mid, expected_mid) < 0.2, "sliding force {f_mid} vs {expected_mid}");
    assert!(f_along.abs() <= friction * 1.05, "at rest, |f| ≤ the dry friction: {f_along}");
    // Orthogonal: the arm's anisotropic Cartesian stiffness turns part of a sideways
    // set-point offset into a pull along the slide, so the drawer gives a little there.
    assert!(d_side.abs() < 0.25 * d_pull && d_up.abs() < 0.1 * d_pull);
    assert!(f_side.norm() > 5.0 * f_pull.norm() && f_up.norm() > 5.0 * f_pull.norm());
}

#[test]
fn stable_in_contact_for_k_100_400_2000() {
    // Pressed 1 cm (surface) / 2 mm (rigid table) beyond first contact, then wiped along
    // y with a 2 cm, 0.32 Hz sinusoid; 10 s each.
    for (scene, name, depth) in
        [(SceneConfig::FlexibleSurface(FlexibleSurface::default()), "surface", 0.04), (SceneConfig::Table(Plane::default()), "table", 0.032)]
    {
        for k in [100.0, 400.0, 2000.0] {
            let mut sim = sim_with(scene.clone(), k);
            let q0 = sim.q().to_vec();
            let q_press = offset(&sim, &q0, [depth, 0.0, 0.0, 0.0, 0.0, 0.0]);
            let q_wipe = offset(&sim, &q0, [depth, 0.02, 0.0, 0.0, 0.0, 0.0]);
            let rate = sim.config().rate_hz;
            let mut max_qdot: f64 = 0.0;
            let (mut f_min, mut f_max, mut f_sum, mut n) = (f64::MAX, 0.0f64, 0.0, 0);
            for i in 0..(10.0 * rate) as usize {
                let t = i as f64 / rate;
                let s = (t / 1.0).min(1.0);
                let s = s * s * (3.0 - 2.0 * s);
                let w = if t > 2.0 { (2.0 * (t - 2.0)).sin() } else { 0.0 };
                let q_v: Vec<f64> = (0..7).map(|j| q0[j] + s * (q_press[j] - q0[j]) + w * (q_wipe[j] - q_press[j])).collect();
                let st = sim.step(&q_v);
                assert!(st.q.iter().chain(&st.qdot).chain(&st.tool_wrench).all(|x| x.is_finite()), "K = {k}: not finite");
                max_qdot = st.qdot.iter().fold(max_qdot, |m, x| m.max(x.abs()));
                if t > 5.0 {
                    let f = st.tool_wrench[0];
                    f_min = f_min.min(f);
                    f_max = f_max.max(f);
                    f_sum += f;
                    n += 1;
                }
            }
            let mean = f_sum / n as f64;
            let truth = truth_force(&sim, name).x;
            println!(
                "{name}, K = {k}: max |qdot| {max_qdot:.3} rad/s; f_x over the last 5 s: mean {mean:.2} N, min {f_min:.2}, max {f_max:.2}; final Truth {truth:.2} N"
            );
            assert!(max_qdot < 1.0, "K = {k}: |qdot| up to {max_qdot}");
            assert!(f_min > 0.3 * mean && mean > 1.0, "K = {k}: contact lost or bouncing ({f_min} N, mean {mean})");
            assert!(f_max < 2.0 * mean + 5.0, "K = {k}: force grows to {f_max} N (mean {mean})");
        }
    }
}

#[test]
fn obstacle_appears_at_its_time_and_the_arm_stays_bounded() {
    let obstacle = Obstacle::default();
    let appear = obstacle.appear_at_s;
    let face_y = obstacle.position[1] - obstacle.half_extents[1];
    let mut sim = sim_with(SceneConfig::Obstacle(obstacle), 400.0);
    let q0 = sim.q().to_vec();
    let rate = sim.config().rate_hz;
    // Before it appears, the tool passes through where it will be.
    let inside = offset(&sim, &q0, [0.0, face_y + 0.01, 0.0, 0.0, 0.0, 0.0]);
    let mut reached: f64 = 0.0;
    let mut early_force: f64 = 0.0;
    let seg = |sim: &mut LwrSim, from: &[f64], to: &[f64], secs: f64, f: &mut dyn FnMut(&Step)| {
        let n = (secs * rate) as usize;
        for i in 0..n {
            let s = (i + 1) as f64 / n as f64;
            let s = s * s * (3.0 - 2.0 * s);
            let q_v: Vec<f64> = from.iter().zip(to).map(|(a, b)| a + s * (b - a)).collect();
            let st = sim.step(&q_v);
            f(&st);
        }
    };
    let mut watch = |st: &Step| {
        reached = reached.max(st.tool_pose.translation.y + 0.02);
        early_force = early_force.max(st.tool_wrench.iter().fold(0.0f64, |m, x| m.max(x.abs())));
    };
    seg(&mut sim, &q0, &inside, 0.4, &mut watch);
    seg(&mut sim, &inside, &q0, 0.4, &mut watch);
    let early_truth = truth_force(&sim, "obstacle").norm();
    println!("obstacle: before {appear} s the tool reached y = {reached:.3} (face at {face_y:.3}), max |F/T| {early_force:.2e}, Truth {early_truth:.2e}");
    assert!(sim.time() < appear);
    assert!(reached > face_y, "the tool did not pass the face");
    assert!(early_force == 0.0 && early_truth == 0.0);
    // Wait for it, then move into it: 0.2 m along +y commanded.
    let wait = appear + 0.2 - sim.time();
    seg(&mut sim, &q0, &q0, wait, &mut |_| {});
    // The wrist housing (r = 0.055 m) touches first, at tool y ≈ 0.065; command 0.09.
    let into = offset(&sim, &q0, [0.0, 0.09, 0.0, 0.0, 0.0, 0.0]);
    let mut max_qdot: f64 = 0.0;
    let mut max_y: f64 = 0.0;
    seg(&mut sim, &q0, &into, 1.0, &mut |st| {
        max_qdot = st.qdot.iter().fold(max_qdot, |m, x| m.max(x.abs()));
        max_y = max_y.max(st.tool_pose.translation.y);
    });
    seg(&mut sim, &into, &into, 1.5, &mut |st| {
        max_qdot = st.qdot.iter().fold(max_qdot, |m, x| m.max(x.abs()));
        max_y = max_y.max(st.tool_pose.translation.y);
    });
    let f = truth_force(&sim, "obstacle");
    let ft = sim.tool_wrench();
    println!(
        "  after: Truth force {:?} N, F/T f_y {:.2} N, tool max y {max_y:.4} (wrist edge {:.4}), max |qdot| {max_qdot:.3}",
        f.as_slice(),
        ft[1],
        max_y + 0.055
    );
    assert!(f.y > 5.0, "no contact force on the obstacle: {f:?}");
    // The wrist touches it, not the tool: the flange F/T does not see that contact.
    assert!(ft[1].abs() < 1e-9);
    assert!(max_y + 0.055 < face_y + 0.005, "the arm went into it: {max_y}");
    assert!(max_qdot < 2.0 && sim.qdot().iter().all(|x| x.abs() < 1e-2));
}

#[test]
fn person_push_deflects_the_arm_by_the_joint_compliance() {
    let push = PersonPush { link: 7, direction: [0.0, 1.0, 0.3], magnitude_n: 10.0, start_s: 0.5, duration_s: 3.0, ramp_s: 0.3, ..PersonPush::default() };
    let dir = Vector3::new(0.0, 1.0, 0.3).normalize();
    let f = dir * push.magnitude_n;
    let mut sim = sim_with(SceneConfig::PersonPush(push), 400.0);
    let q0 = Q0_FRONT;
    let rate = sim.config().rate_hz;
    for _ in 0..(2.5 * rate) as usize {
        sim.step(&q0);
    }
    let dq: Vec<f64> = sim.q().iter().zip(&q0).map(|(a, b)| a - b).collect();
    // Static: K (q − q_v) = Jᵀ f (link 7's origin is the tool origin).
    let j = jac(&sim, &q0);
    let wrench = DVector::from_row_slice(&[f.x, f.y, f.z, 0.0, 0.0, 0.0]);
    let tau = j.transpose() * wrench;
    let pred: Vec<f64> = tau.iter().map(|t| t / 400.0).collect();
    let dot: f64 = dq.iter().zip(&pred).map(|(a, b)| a * b).sum();
    let na = dq.iter().map(|a| a * a).sum::<f64>().sqrt();
    let nb = pred.iter().map(|a| a * a).sum::<f64>().sqrt();
    let tool_dy = sim.tool_pose().translation.y;
    let truth = truth_force(&sim, "person");
    println!(
        "person push: dq {:?}\n  predicted K⁻¹Jᵀf {:?}\n  cos {:.4}, |dq|/|pred| {:.3}; tool moved {tool_dy:.4} m along y; Truth {:?}",
        dq.iter().map(|x| format!("{x:.4}")).collect::<Vec<_>>(),
        pred.iter().map(|x| format!("{x:.4}")).collect::<Vec<_>>(),
        dot / (na * nb),
        na / nb,
        truth.as_slice()
    );
    assert!(dot / (na * nb) > 0.95);
    assert!(na / nb > 0.8 && na / nb < 1.25);
    assert!(tool_dy > 0.0);
    assert!((truth + f).norm() < 1e-9, "Truth reports −f");
    // After the push, the arm goes back.
    for _ in 0..(2.0 * rate) as usize {
        sim.step(&q0);
    }
    let back = sim.q().iter().zip(&q0).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
    println!("  2 s after the push: max |q − q0| {back:.2e} rad");
    assert!(back < 1e-3);
}

#[test]
fn two_runs_of_a_contact_scene_are_bit_identical() {
    let run = |eps: f64| {
        let mut sim = sim_with(SceneConfig::FlexibleSurface(FlexibleSurface::default()), 400.0);
        let q0 = sim.q().to_vec();
        let dq = offset(&sim, &q0, [0.04, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let dy = offset(&sim, &q0, [0.0, 0.03, 0.03, 0.0, 0.0, 0.0]);
        let mut bits = Vec::new();
        for i in 0..1500 {
            let t = i as f64 / 500.0;
            let s = (t / 0.5).min(1.0);
            let w = (3.0 * t).sin();
            let q_v: Vec<f64> = (0..7)
                .map(|j| q0[j] + s * (dq[j] - q0[j]) + w * (dy[j] - q0[j]) + if i >= 700 { eps } else { 0.0 })
                .collect();
            let st = sim.step(&q_v);
            bits.extend(st.q.iter().chain(&st.tool_wrench).map(|x| x.to_bits()));
        }
        (bits, sim.truth().contacts[0].force[0])
    };
    let (a, fa) = run(0.0);
    let (b, _) = run(0.0);
    let (c, _) = run(1e-6);
    println!("bit-identical: {} values, final contact force {fa:.2} N", a.len());
    assert!(fa > 1.0, "the run was not in contact");
    let differ = |x: &[u64], y: &[u64]| x.iter().zip(y).filter(|(p, q)| p != q).count();
    println!("  identical run: {} values differ; perturbed run (q_v + 1e-6 rad from tick 700): {}", differ(&a, &b), differ(&a, &c));
    assert!(a == b, "two runs differ");
    assert!(a != c, "a perturbed run must differ");
}

#[test]
fn scene_config_deserializes_with_defaults() {
    let c: SimConfig = serde_json::from_str(r#"{"scene": {"kind": "flexible_surface", "stiffness_n_per_m": 3000}}"#).unwrap();
    match &c.scene {
        SceneConfig::FlexibleSurface(s) => {
            assert_eq!(s.stiffness_n_per_m, 3000.0);
            assert_eq!(s.radius_m, FlexibleSurface::default().radius_m);
        }
        other => panic!("{other:?}"),
    }
    let c: SimConfig = serde_json::from_str("{}").unwrap();
    assert_eq!(c.scene, SceneConfig::FreeSpace);
    for json in [
        r#"{"kind": "door", "hinge_side": "right", "radius_m": 0.6}"#,
        r#"{"kind": "drawer", "travel_m": 0.2}"#,
        r#"{"kind": "obstacle", "appear_at_s": 3, "surface": {"name": "t"}}"#,
        r#"{"kind": "paper", "pen_length": 0.12}"#,
        r#"{"kind": "table"}"#,
        r#"{"kind": "person_push", "link": 4}"#,
        r#"{"kind": "free_space"}"#,
    ] {
        let s: SceneConfig = serde_json::from_str(json).unwrap_or_else(|e| panic!("{json}: {e}"));
        // Builds.
        LwrSim::new(SimConfig { scene: s.clone(), ..SimConfig::default() }, &s.suggested_q0()).unwrap();
    }
    assert!(serde_json::from_str::<SceneConfig>(r#"{"kind": "table", "colour": 1}"#).is_err());
    assert!(serde_json::from_str::<SceneConfig>(r#"{"kind": "swimming_pool"}"#).is_err());
    let bad = SceneConfig::Door(Door { handle_position: Some([0.0, 0.0, 0.0]), ..Door::default() });
    assert!(LwrSim::new(SimConfig { scene: bad, ..SimConfig::default() }, &Q0_FRONT).is_err());
}

#[test]
fn the_true_mechanism_of_a_door_and_a_drawer_opens_towards_the_robot() {
    use strata_lwr_sim::scene::{HingeSide, Mechanism};
    let mount = nalgebra::Isometry3::identity();
    let handle = Vector3::new(0.7, 0.0, 0.4);
    for (side, y) in [(HingeSide::Left, 1.0), (HingeSide::Right, -1.0)] {
        let door = SceneConfig::Door(Door { radius_m: 0.3, hinge_side: side, ..Door::default() });
        let m = door.mechanism(&mount, &handle).unwrap().unwrap();
        let Mechanism::Revolute { hinge, .. } = m else { panic!("{m:?}") };
        assert!((hinge - Vector3::new(0.7, 0.3 * y, 0.4)).norm() < 1e-12, "{side:?}: hinge {hinge}");
        // Closed: the handle moves along −x; a quarter turn later it has swung 0.3 m
        // towards the robot, in line with the hinge, and moves away from the wall.
        assert!((m.direction(0.0) - Vector3::new(-1.0, 0.0, 0.0)).norm() < 1e-12);
        let quarter = std::f64::consts::FRAC_PI_2;
        assert!((m.handle(quarter) - Vector3::new(0.4, 0.3 * y, 0.4)).norm() < 1e-12, "{side:?}: {}", m.handle(quarter));
        assert!((m.direction(quarter) - Vector3::new(0.0, y, 0.0)).norm() < 1e-12, "{side:?}: {}", m.direction(quarter));
        assert!((m.travel(quarter) - 0.3 * quarter).abs() < 1e-12);
    }
    let drawer = SceneConfig::Drawer(Drawer::default());
    let m = drawer.mechanism(&mount, &handle).unwrap().unwrap();
    let a = Drawer::default().axis;
    assert!((m.direction(0.1) - Vector3::from(a)).norm() < 1e-12);
    assert!((m.handle(0.1) - (handle + Vector3::from(a) * 0.1)).norm() < 1e-12);
    assert!(SceneConfig::FreeSpace.mechanism(&mount, &handle).unwrap().is_none());
}
