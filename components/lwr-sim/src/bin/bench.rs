//! Simulated controller ticks per second per scene, and the real-time factor, at 500 Hz
//! and 1 kHz. Run with `cargo run --release -p strata-lwr-sim --bin lwr-sim-bench`
//! (optionally `-- SECONDS`, default 20 simulated seconds per case).
//!
//! Every scene runs a motion that keeps the solver busy: free space moves every joint;
//! the surfaces are pressed and wiped along y; the obstacle is pushed against; the door
//! is swung along its arc and the drawer pulled in and out; the person pushes link 4 while
//! the arm holds.
use nalgebra::{Isometry3, UnitQuaternion, Vector3};
use std::time::Instant;
use strata_core::kinematics::{forward_kinematics, jacobian, pose};
use strata_core::linalg::pinv;
use strata_core::tasks::pose_error;
use strata_lwr_sim::scene::{Door, Drawer, FlexibleSurface, Obstacle, Paper, PersonPush, Plane};
use strata_lwr_sim::{LwrSim, SceneConfig, SimConfig};

/// The configuration near `q` that moves the tool by dx (translation, rotation vector).
fn offset(sim: &LwrSim, q: &[f64], dx: [f64; 6]) -> Vec<f64> {
    let m = sim.model();
    let p = pose(m, q, m.tip);
    let target = Isometry3::from_parts(
        (p.translation.vector + Vector3::new(dx[0], dx[1], dx[2])).into(),
        UnitQuaternion::from_scaled_axis(Vector3::new(dx[3], dx[4], dx[5])) * p.rotation,
    );
    let mut q = q.to_vec();
    for _ in 0..50 {
        let e = pose_error(&target, &pose(m, &q, m.tip));
        let dq = pinv(&jacobian(m, &forward_kinematics(m, &q), m.tip)) * e;
        q.iter_mut().zip(dq.iter()).for_each(|(a, b)| *a += b);
    }
    q
}

/// q_v(t) = q0 + s(t) (a − q0) + w(t) (b − a): a press/pull to `a`, then an oscillation
/// between `a` and `b`.
struct Motion {
    q0: Vec<f64>,
    a: Vec<f64>,
    b: Vec<f64>,
    free: bool,
}

impl Motion {
    fn at(&self, t: f64) -> Vec<f64> {
        if self.free {
            return self.q0.iter().enumerate().map(|(i, q)| q + 0.3 * (t * (1.0 + 0.3 * i as f64)).sin()).collect();
        }
        let s = (t / 1.0).min(1.0);
        let s = s * s * (3.0 - 2.0 * s);
        let w = if t > 1.0 { 0.5 * (1.0 - (1.5 * (t - 1.0)).cos()) } else { 0.0 };
        (0..self.q0.len())
            .map(|j| self.q0[j] + s * (self.a[j] - self.q0[j]) + w * (self.b[j] - self.a[j]))
            .collect()
    }
}

fn main() {
    let seconds: f64 = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(20.0);
    let door = Door::default();
    let (r, phi) = (door.radius_m, 0.3f64);
    let drawer = Drawer::default();
    let ax = drawer.axis;
    // (scene, first target, second target) as tool offsets from the start pose.
    let cases: Vec<(SceneConfig, [f64; 6], [f64; 6])> = vec![
        (SceneConfig::FreeSpace, [0.0; 6], [0.0; 6]),
        (SceneConfig::FlexibleSurface(FlexibleSurface::default()), [0.04, 0.0, 0.0, 0.0, 0.0, 0.0], [0.04, 0.1, 0.05, 0.0, 0.0, 0.0]),
        (SceneConfig::Table(Plane::default()), [0.035, 0.0, 0.0, 0.0, 0.0, 0.0], [0.035, 0.1, 0.05, 0.0, 0.0, 0.0]),
        (SceneConfig::Paper(Paper::default()), [0.025, 0.0, 0.0, 0.0, 0.0, 0.0], [0.025, 0.1, 0.05, 0.0, 0.0, 0.0]),
        (SceneConfig::Obstacle(Obstacle::default()), [0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.09, 0.0, 0.0, 0.0, 0.0]),
        (SceneConfig::Door(door), [0.0; 6], [-r * phi.sin(), r * (1.0 - phi.cos()), 0.0, 0.0, 0.0, -phi]),
        (SceneConfig::Drawer(drawer), [0.0; 6], [0.2 * ax[0], 0.2 * ax[1], 0.2 * ax[2], 0.0, 0.0, 0.0]),
        (SceneConfig::PersonPush(PersonPush { duration_s: 1e9, ..PersonPush::default() }), [0.0; 6], [0.0; 6]),
    ];
    for (scene, a, b) in cases {
        for rate_hz in [500.0, 1000.0] {
            let kind = scene.kind();
            let q0 = scene.suggested_q0();
            let config = SimConfig { rate_hz, scene: scene.clone(), ..SimConfig::default() };
            let substeps = config.substeps;
            let mut sim = LwrSim::new(config, &q0).expect("sim");
            let motion = Motion { q0: q0.to_vec(), a: offset(&sim, &q0, a), b: offset(&sim, &q0, b), free: matches!(scene, SceneConfig::FreeSpace) };
            let ticks = (seconds * rate_hz) as usize;
            let q_v: Vec<Vec<f64>> = (0..ticks).map(|k| motion.at(k as f64 / rate_hz)).collect();
            let (mut max_f, mut t_max, mut max_late): (f64, f64, f64) = (0.0, 0.0, 0.0);
            let start = Instant::now();
            for qv in &q_v {
                let s = sim.step(qv);
                let f = s.tool_wrench[..3].iter().map(|x| x * x).sum::<f64>().sqrt();
                if f > max_f {
                    max_f = f;
                    t_max = s.time;
                }
                if s.time > 2.0 {
                    max_late = max_late.max(f);
                }
            }
            let wall = start.elapsed().as_secs_f64();
            let truth = sim.truth();
            let contact: f64 = truth.contacts.iter().map(|c| c.force.iter().map(|x| x * x).sum::<f64>().sqrt()).fold(0.0, f64::max);
            println!(
                "{kind:16} {rate_hz:6.0} Hz, {substeps} substeps: {ticks} ticks in {wall:.3} s = {:6.0} ticks/s, \
                 {:5.1} µs/tick, real-time factor {:5.1}   (max |F/T f| {max_f:.1} N at {t_max:.3} s, {max_late:.1} N after 2 s; final contact {contact:.1} N)",
                ticks as f64 / wall,
                wall / ticks as f64 * 1e6,
                seconds / wall
            );
        }
    }
}
