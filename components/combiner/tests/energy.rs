//! The combiner's bound on the spring's energy (`Config::max_spring_energy_j`, strata-core's
//! `hierarchy_energy_cap`): on a robot held still (State q fixed, as against an obstacle),
//! q_v stops where the spring holds the bound, level 1's A₁ (q_v − q) is what level 1
//! drove it to, and the wind-up is gone for good (the commands stay at the bound).

mod common;

use common::{state, DT};
use strata_combiner::{Combiner, Config};
use strata_core::energy::spring_energy;
use strata_core::JointLimits;
use strata_schemas::{Command, Contribution, Matrix};

const K: [f64; 3] = [100.0, 200.0, 400.0];

fn limits() -> Vec<JointLimits> {
    vec![JointLimits { lower: -3.0, upper: 3.0, velocity: 2.0, effort: f64::INFINITY }; 3]
}

fn task(id: &str, priority: u32, seq: u64, a: &[[f64; 3]], lambda: &[f64]) -> Contribution {
    Contribution {
        task_id: id.into(),
        priority,
        state_seq: seq,
        a: Matrix { rows: a.len() as u32, cols: 3, data: a.concat() },
        lambda: lambda.to_vec(),
        error_norm: 0.0,
    }
}

/// 2 s with q held at 0: level 1 moves joint 0 at 0.005 rad/s for 1 s (then holds), level 2
/// moves joints 1 and 2 at 0.1 rad/s throughout. The Commands and the machine.
fn held(bound: Option<f64>) -> (Vec<Command>, Combiner) {
    let mut c = Combiner::new(limits(), DT, Config { max_spring_energy_j: bound, ..Config::default() }).with_stiffness(&K);
    c.alive("one", true);
    c.alive("two", true);
    let q = [0.0; 3];
    let mut out = Vec::new();
    for k in 0..1000 {
        let v = if k < 500 { 0.005 } else { 0.0 };
        c.contribution("one", Ok(task("one", 1, k, &[[1.0, 0.0, 0.0]], &[v]))).unwrap();
        c.contribution("two", Ok(task("two", 2, k, &[[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], &[0.1, 0.1])))
            .unwrap();
        out.push(c.cycle(&state(k, &q)).unwrap().command);
    }
    (out, c)
}

#[test]
fn against_a_held_robot_q_v_stops_at_the_bound_and_keeps_level_1() {
    let bound = 0.02;
    let (free, _) = held(None);
    let (bounded, machine) = held(Some(bound));
    let q = [0.0; 3];
    let last_free = &free.last().unwrap().q_v;
    assert!(spring_energy(&K, last_free, &q) > 10.0 * bound, "without a bound q_v winds up: {last_free:?}");
    // Level 1 drove joint 0 to 0.005 rad (0.005 rad/s for 1 s); its spring holds
    // 0.00125 J, well inside the bound, so the bound leaves it alone.
    let level_1 = free.last().unwrap().q_v[0];
    assert!((level_1 - 0.005 * 500.0 * DT).abs() < 1e-12, "{level_1}");
    let mut capped_from = None;
    for (k, cmd) in bounded.iter().enumerate() {
        let e = spring_energy(&K, &cmd.q_v, &q);
        assert!(e <= bound * (1.0 + 1e-12), "cycle {k}: E = {e} J above the bound");
        assert!((cmd.q_v[0] - free[k].q_v[0]).abs() < 1e-12, "cycle {k}: level 1's joint {} vs {} unbounded", cmd.q_v[0], free[k].q_v[0]);
        if capped_from.is_none() && e > bound * (1.0 - 1e-9) {
            capped_from = Some(k);
        }
    }
    let from = capped_from.expect("the bound never bound");
    // Reached within the run, and held from then on: no wind-up to undo.
    assert!(from < 600, "the bound bound only from cycle {from}");
    for cmd in &bounded[from..] {
        assert!((spring_energy(&K, &cmd.q_v, &q) / bound - 1.0).abs() < 1e-9);
    }
    let (capped, kept) = machine.energy_capped();
    assert_eq!(capped, (bounded.len() - from) as u64, "counted once per capped cycle");
    assert_eq!(kept, capped, "level 1 alone never needed more than the bound");
}

/// A robot that moves with q_v (q = q_v, no obstacle) never meets the bound: the commands
/// are those of a combiner without one, bit for bit.
#[test]
fn a_robot_that_follows_never_meets_the_bound() {
    let run = |bound: Option<f64>| {
        let mut c = Combiner::new(limits(), DT, Config { max_spring_energy_j: bound, ..Config::default() }).with_stiffness(&K);
        c.alive("two", true);
        let mut q = vec![0.0; 3];
        let mut out = Vec::new();
        for k in 0..500 {
            c.contribution("two", Ok(task("two", 1, k, &[[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], &[0.1, -0.2])))
                .unwrap();
            let cmd = c.cycle(&state(k, &q)).unwrap().command;
            q = cmd.q_v.clone();
            out.push(cmd);
        }
        (out, c.energy_capped())
    };
    let (with, capped) = run(Some(1e-4));
    let (without, _) = run(None);
    assert_eq!(with, without);
    assert_eq!(capped, (0, 0));
}
