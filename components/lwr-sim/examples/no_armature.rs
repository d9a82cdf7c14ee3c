//! What happens without armature: the explicit, sampled torque loop diverges on the light
//! wrist (ω·T ≈ 4 at K = 400, 500 Hz; see `DEFAULT_ARMATURE`). Prints, per armature value,
//! whether a 0.05 rad step on every joint settles.
//! `cargo run --release -p strata-lwr-sim --example no_armature`
use strata_lwr_sim::*;
fn main() {
    let q0 = [0.0, 0.6, 0.0, -1.2, 0.0, 0.8, 0.0];
    for (k, arm) in [(400.0, 0.0), (400.0, 0.005), (400.0, 0.05), (2000.0, 0.005), (2000.0, 0.02), (2000.0, 0.05)] {
        let cfg = SimConfig { armature: vec![arm; 7], stiffness: vec![k; 7], ..SimConfig::default() };
        let mut sim = LwrSim::new(cfg, &q0).unwrap();
        let q_v: Vec<f64> = q0.iter().map(|q| q + 0.05).collect();
        let mut maxv: f64 = 0.0;
        let mut fin = true;
        for _ in 0..2500 {
            let s = sim.step(&q_v);
            if !s.qdot.iter().all(|v| v.is_finite()) {
                fin = false;
                break;
            }
            maxv = maxv.max(s.qdot.iter().fold(0.0, |m, v| m.max(v.abs())));
        }
        let err = sim.q().iter().zip(&q_v).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        println!("K {k}, armature {arm}: finite {fin}, max |qdot| {maxv:.3e}, final err {err:.3e}");
    }
}
