//! The combiner's joint-limit setting: `limits = Lock` (section V-C, the default) or
//! `Smooth { band }` (strata_core::joint_limits), on a kinematic robot (q = q_v), and the
//! refusals of `check_settings` that the launcher and `strata combiner` share.

mod common;

use common::{state, DT};
use strata_combiner::node::{check_settings, DEFAULT_LIMIT_BAND_RAD};
use strata_combiner::{Combiner, Config};
use strata_core::{JointLimits, LimitHandling, Method, RobotModel};
use strata_robots::{KUKA_LWR4_TOOL, KUKA_LWR4_URDF};
use strata_schemas::{Command, Contribution, Matrix};

fn limits() -> Vec<JointLimits> {
    RobotModel::from_urdf_str(KUKA_LWR4_URDF, None, Some(KUKA_LWR4_TOOL)).unwrap().limits()
}

/// Rows `a` (each n long) with λ = gain·(target − a·q_v) per row.
fn rows_task(id: &str, priority: u32, seq: u64, q_v: &[f64], a: &[Vec<f64>], target: &[f64], gain: f64) -> Contribution {
    let n = q_v.len();
    let lambda: Vec<f64> = a
        .iter()
        .zip(target)
        .map(|(row, t)| gain * (t - row.iter().zip(q_v).map(|(x, q)| x * q).sum::<f64>()))
        .collect();
    let error_norm = lambda.iter().map(|v| v * v).sum::<f64>().sqrt() / gain;
    Contribution { task_id: id.into(), priority, state_seq: seq, a: Matrix { rows: a.len() as u32, cols: n as u32, data: a.concat() }, lambda, error_norm }
}

fn unit(j: usize) -> Vec<f64> {
    (0..7).map(|i| if i == j { 1.0 } else { 0.0 }).collect()
}

/// 4 s of: priority 1 drives joint 7 towards 3.5 rad (past its upper limit of 2.967 rad)
/// together with the sum of joints 5–7 at 2.0 rad; priority 2 holds every joint at the
/// start. The Commands, the start q.
fn drive_joint_7_into_its_limit(limits: LimitHandling) -> (Vec<Command>, Vec<f64>) {
    let mut c = Combiner::new(self::limits(), DT, Config { limits, ..Config::default() });
    c.alive("push", true);
    c.alive("hold", true);
    let start = vec![0.1, 0.5, 0.0, -1.0, 0.0, 0.6, 2.5];
    let mut q = start.clone();
    let sum = vec![0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0];
    let hold: Vec<Vec<f64>> = (0..7).map(unit).collect();
    let mut out = Vec::new();
    for k in 0..2000 {
        c.contribution("push", Ok(rows_task("push", 1, k, &q, &[unit(6), sum.clone()], &[3.5, 3.1], 1.0)))
            .unwrap();
        c.contribution("hold", Ok(rows_task("hold", 2, k, &q, &hold, &start, 0.5))).unwrap();
        let cmd = c.cycle(&state(k, &q)).unwrap().command;
        q = cmd.q_v.clone();
        out.push(cmd);
    }
    (out, start)
}

fn largest_step(commands: &[Command]) -> f64 {
    commands
        .windows(2)
        .map(|w| w[0].qdot_v.iter().zip(&w[1].qdot_v).map(|(a, b)| (a - b) * (a - b)).sum::<f64>().sqrt())
        .fold(0.0, f64::max)
}

/// With `limits = Smooth` joint 7 slows into its limit without reaching it, and the largest
/// step of q̇_v is a small fraction of Lock's, which stops the joint at the limit at once.
#[test]
fn smooth_limits_slow_a_joint_into_its_limit_without_the_jump_of_lock() {
    let upper = limits()[6].upper;
    let (locked, _) = drive_joint_7_into_its_limit(LimitHandling::Lock);
    let (smoothed, _) = drive_joint_7_into_its_limit(LimitHandling::Smooth { band: DEFAULT_LIMIT_BAND_RAD });
    let highest = |cmds: &[Command]| cmds.iter().map(|c| c.q_v[6]).fold(f64::NEG_INFINITY, f64::max);
    let lock_top = highest(&locked);
    assert!(lock_top <= upper && lock_top >= upper - 1e-3, "Lock stops joint 7 within its margin of the limit: {lock_top}");
    let top = highest(&smoothed);
    assert!(top < upper && top > upper - 0.02, "smooth: joint 7 reached {top}, the limit is {upper}");
    let (lock_step, smooth_step) = (largest_step(&locked), largest_step(&smoothed));
    assert!(lock_step > 0.2, "Lock should jump here: {lock_step}");
    assert!(smooth_step < lock_step / 10.0, "smooth step {smooth_step} rad/s vs Lock's {lock_step}");
    // Priority 1's sum row keeps being met while joint 7 is taken out (joints 5, 6 take over).
    let last = smoothed.last().unwrap();
    let sum: f64 = last.q_v[4..].iter().sum();
    assert!((sum - 3.1).abs() < 1e-2, "the sum of joints 5–7 is {sum}");
}

/// Far from every limit the smooth handling changes nothing: bit-identical Commands.
#[test]
fn far_from_the_limits_smooth_gives_the_same_commands_as_lock_bit_for_bit() {
    let run = |limits: LimitHandling| {
        let mut c = Combiner::new(self::limits(), DT, Config { limits, ..Config::default() });
        c.alive("j", true);
        let mut q = vec![0.1, 0.5, 0.0, -1.0, 0.0, 0.6, 0.0];
        let mut bits = Vec::new();
        for k in 0..500 {
            let all: Vec<Vec<f64>> = (0..7).map(unit).collect();
            c.contribution("j", Ok(rows_task("j", 1, k, &q, &all, &[0.3, 0.2, 0.1, -0.8, 0.2, 0.4, -0.1], 2.0)))
                .unwrap();
            let cmd = c.cycle(&state(k, &q)).unwrap().command;
            bits.extend(cmd.q_v.iter().chain(&cmd.qdot_v).map(|x| x.to_bits()));
            q = cmd.q_v;
        }
        bits
    };
    assert_eq!(run(LimitHandling::Lock), run(LimitHandling::Smooth { band: 0.2 }));
}

#[test]
fn check_settings_gives_the_limit_handling_and_refuses_what_it_cannot_use() {
    let check = |limits: &str, band: Option<f64>| check_settings("eq26", 0.3, 0.0, 20.0, limits, band);
    assert_eq!(check("lock", None).unwrap(), (Method::Eq26, LimitHandling::Lock));
    assert_eq!(check("smooth", None).unwrap(), (Method::Eq26, LimitHandling::Smooth { band: DEFAULT_LIMIT_BAND_RAD }));
    assert_eq!(check("smooth", Some(0.2)).unwrap(), (Method::Eq26, LimitHandling::Smooth { band: 0.2 }));
    assert!((0.1..=0.2).contains(&DEFAULT_LIMIT_BAND_RAD));
    assert_eq!(Config::default().limits, LimitHandling::Lock, "the paper's locking stays the default");
    for (limits, band, key, reason) in [
        ("sideways", None, "limits", "unknown handling 'sideways' (expected \"lock\" or \"smooth\")"),
        ("Smooth", None, "limits", "unknown handling 'Smooth'"),
        ("smooth", Some(0.0), "limit_band_rad", "0 is not a positive number of radians"),
        ("smooth", Some(-0.1), "limit_band_rad", "-0.1 is not a positive number of radians"),
        ("smooth", Some(f64::NAN), "limit_band_rad", "NaN is not a positive number of radians"),
        ("smooth", Some(f64::INFINITY), "limit_band_rad", "inf is not a positive number of radians"),
        ("lock", Some(0.1), "limit_band_rad", "0.1: a band applies to limits = \"smooth\" only (limits is \"lock\")"),
    ] {
        let p = check(limits, band).expect_err(limits);
        assert_eq!(p.key, key, "{limits} {band:?}");
        assert!(p.reason.contains(reason), "{limits} {band:?}: {}", p.reason);
    }
    // The other settings are checked first, as before.
    assert_eq!(check_settings("eq99", 0.3, 0.0, 20.0, "sideways", None).unwrap_err().key, "method");
}
