//! The continuous joint-limit handling (`LimitHandling::Smooth`, components/core/src/
//! joint_limits.rs) against the paper's locking (section V-C) and against the formulas of
//! its module docs, evaluated here independently from `combine` with and without the
//! joint locked.

mod common;

use common::{lwr, Rng};
use nalgebra::{DMatrix, DVector};
use proptest::prelude::*;
use proptest::test_runner::{Config, RngSeed};
use strata_core::hierarchy::{combine, integrate, solve, LimitHandling, LimitState};
use strata_core::joint_limits::{combine_activated, locked_options, smoothstep, REVERSAL_RAMP};
use strata_core::kinematics::{forward_kinematics, jacobian};
use strata_core::{HierarchyOptions, JointLimits, Level, Method};

type Vector = DVector<f64>;

fn config() -> Config {
    Config { cases: 300, rng_seed: RngSeed::Fixed(0x11a1_75e7), failure_persistence: None, ..Config::default() }
}

/// A random m × n matrix with singular values in [0.5, 3].
fn conditioned(rng: &mut Rng, m: usize, n: usize) -> DMatrix<f64> {
    let u = rng.matrix(m, m, -1.0, 1.0).qr().q();
    let v = rng.matrix(n, n, -1.0, 1.0).qr().q();
    let mut s = DMatrix::zeros(m, n);
    for i in 0..m.min(n) {
        s[(i, i)] = rng.uniform(0.5, 3.0);
    }
    u * s * v.transpose()
}

fn random_levels(rng: &mut Rng, n: usize, rows: &[usize]) -> Vec<Level> {
    rows.iter()
        .enumerate()
        .map(|(i, &m)| Level { priority: i as u32 + 1, a: conditioned(rng, m, n), lambda: rng.vector(m, -2.0, 2.0) })
        .collect()
}

fn options(method: Method) -> HierarchyOptions {
    HierarchyOptions { method, ..HierarchyOptions::default() }
}

/// ±1.5 rad on every joint, no velocity limit.
fn box_limits(n: usize) -> Vec<JointLimits> {
    vec![JointLimits { lower: -1.5, upper: 1.5, velocity: f64::INFINITY, effort: f64::INFINITY }; n]
}

fn smooth<'a>(q_v: &'a [f64], limits: &'a [JointLimits], band: f64) -> LimitState<'a> {
    LimitState { q_v, limits, margin: 1e-3, handling: LimitHandling::Smooth { band } }
}

fn lock<'a>(q_v: &'a [f64], limits: &'a [JointLimits], margin: f64) -> LimitState<'a> {
    LimitState { q_v, limits, margin, handling: LimitHandling::Lock }
}

/// The distance from `limit` on `side` (+1 upper, −1 lower) as the library computes it.
fn distance(q: f64, limit: f64, side: f64) -> f64 {
    if side > 0.0 {
        limit - q
    } else {
        q - limit
    }
}

fn locked_at(n: usize, joints: &[usize]) -> Vec<bool> {
    (0..n).map(|j| joints.contains(&j)).collect()
}

/// Σ_L β_L q̇_v(L) over every subset L of the partly active joints, enumerated here
/// directly (not built up joint by joint as the library does).
fn mixture_by_enumeration(levels: &[Level], activation: &[f64], options: &HierarchyOptions) -> DVector<f64> {
    let n = activation.len();
    let partial: Vec<usize> = (0..n).filter(|&j| activation[j] > 0.0 && activation[j] < 1.0).collect();
    let mut sum = DVector::zeros(n);
    for subset in 0..(1usize << partial.len()) {
        let mut locked: Vec<bool> = activation.iter().map(|&h| h >= 1.0).collect();
        let mut beta = 1.0;
        for (bit, &j) in partial.iter().enumerate() {
            if subset & (1 << bit) != 0 {
                locked[j] = true;
                beta *= activation[j];
            } else {
                beta *= 1.0 - activation[j];
            }
        }
        // A term that locks joints is combined with the locked terms' floor.
        let term_options = if locked.contains(&true) { locked_options(options) } else { *options };
        sum += combine(levels, &locked, &term_options).0 * beta;
    }
    sum
}

proptest! {
    #![proptest_config(config())]

    /// No joint within the band of a limit: the solution is the one without limits, bit
    /// for bit, with every activation 0.
    #[test]
    fn outside_the_band_smooth_is_exactly_the_solution_without_limits(seed in any::<u64>(), n in 2usize..9, count in 1usize..5, eq27 in any::<bool>(), band in 0.05f64..0.5) {
        let mut rng = Rng::new(seed);
        let rows: Vec<usize> = (0..count).map(|_| 1 + rng.next_u64() as usize % n).collect();
        let levels = random_levels(&mut rng, n, &rows);
        let limits = box_limits(n);
        // Every joint at least `band` from both limits (some exactly at the band's edge).
        let edge = {
            let mut q = 1.5 - band;
            while 1.5 - q < band {
                q = q.next_down();
            }
            q
        };
        let q_v: Vec<f64> = (0..n).map(|j| if j % 3 == 0 { edge } else { rng.uniform(-1.5 + band, 1.5 - band) }).collect();
        let method = if eq27 { Method::Eq27 } else { Method::Eq26 };
        let free = solve(&levels, n, &[], None, None, &options(method));
        let smoothed = solve(&levels, n, &[], Some(smooth(&q_v, &limits, band)), None, &options(method));
        prop_assert_eq!(&smoothed.qdot_v, &free.qdot_v);
        prop_assert_eq!(&smoothed.levels, &free.levels);
        prop_assert!(smoothed.activation.iter().all(|&h| h == 0.0) && smoothed.locked.iter().all(|&l| !l));
        // And that is eq. 26/27 over every joint.
        prop_assert_eq!(&smoothed.qdot_v, &combine(&levels, &vec![false; n], &options(method)).0);
    }

    /// A joint at its limit that the solution would move further out gets exactly zero
    /// velocity, and the whole solution is Lock's with the locked terms' floor, bit for bit.
    #[test]
    fn at_the_limit_moving_outward_smooth_is_exactly_lock_with_the_locked_terms_floor(seed in any::<u64>(), n in 2usize..9, count in 1usize..5, eq27 in any::<bool>()) {
        let mut rng = Rng::new(seed);
        let rows: Vec<usize> = (0..count).map(|_| 1 + rng.next_u64() as usize % n).collect();
        let levels = random_levels(&mut rng, n, &rows);
        let method = if eq27 { Method::Eq27 } else { Method::Eq26 };
        let limits = box_limits(n);
        let free = combine(&levels, &vec![false; n], &options(method)).0;
        let j = rng.next_u64() as usize % n;
        prop_assume!(free[j].abs() > 1e-9);
        let mut q_v: Vec<f64> = (0..n).map(|_| rng.uniform(-1.0, 1.0)).collect();
        q_v[j] = if free[j] > 0.0 { 1.5 } else { -1.5 };
        let smoothed = solve(&levels, n, &[], Some(smooth(&q_v, &limits, 0.2)), None, &options(method));
        let locked = solve(&levels, n, &[], Some(lock(&q_v, &limits, 0.0)), None, &locked_options(&options(method)));
        prop_assert_eq!(smoothed.qdot_v[j], 0.0);
        prop_assert_eq!(smoothed.activation[j], 1.0);
        prop_assert_eq!(&smoothed.qdot_v, &locked.qdot_v);
        prop_assert_eq!(&smoothed.locked, &locked.locked);
        // Lock's solution: eq. 26/27 with joint j's column removed.
        prop_assert_eq!(&smoothed.qdot_v, &combine(&levels, &locked_at(n, &[j]), &locked_options(&options(method))).0);
    }

    /// For a given activation the mixture of locked solutions is strict: the levels below
    /// level k never change A_i q̇_v for i < k (as eq. 26/27 itself; cf. tests/hierarchy.rs
    /// a_lower_level_never_changes_what_the_higher_levels_get). And it is the mixture of
    /// the module docs, enumerated independently over every subset.
    #[test]
    fn for_a_given_activation_a_lower_level_never_changes_what_the_higher_levels_get(seed in any::<u64>(), n in 2usize..8, count in 2usize..6, eq27 in any::<bool>()) {
        let mut rng = Rng::new(seed);
        let rows: Vec<usize> = (0..count).map(|_| 1 + rng.next_u64() as usize % n).collect();
        let levels = random_levels(&mut rng, n, &rows);
        let method = if eq27 { Method::Eq27 } else { Method::Eq26 };
        // Some joints free, some partly active, some locked.
        let activation: Vec<f64> = (0..n)
            .map(|_| match rng.next_u64() % 4 {
                0 => 0.0,
                1 => 1.0,
                _ => rng.uniform(0.01, 0.99),
            })
            .collect();
        let none = vec![false; n];
        let (all, _) = combine_activated(&levels, &none, &activation, &options(method));
        let expected = mixture_by_enumeration(&levels, &activation, &options(method));
        prop_assert!((&all - &expected).norm() < 1e-12 * (1.0 + expected.norm()), "mixture differs from the enumeration by {:e}", (&all - &expected).norm());
        for k in 1..count {
            let (fewer, _) = combine_activated(&levels[..k], &none, &activation, &options(method));
            for level in &levels[..k] {
                let change = (&level.a * (&all - &fewer)).norm();
                prop_assert!(change < 1e-9, "levels below {k} moved A_i q̇_v by {change:e}");
            }
        }
        // Fully locked joints do not move at all.
        for j in (0..n).filter(|&j| activation[j] >= 1.0) {
            prop_assert_eq!(all[j], 0.0);
        }
    }
}

/// `solve` with the smooth handling is strict wherever the lower levels leave the
/// activation as it is: the limits rank above every level (as section V-C's locking does),
/// and below them nothing a lower level adds reaches a higher one. Over 400 random stacks
/// with band joints placed where level 1 moves them outward (so that level 1 alone decides
/// their direction); at least a quarter must have a joint partly active and the same
/// activation with and without the lower levels, or the test would not tell.
#[test]
fn solve_is_strict_where_the_lower_levels_leave_the_activation_alone() {
    let mut rng = Rng::new(0x5_7a1c7);
    let mut compared = 0;
    let cases = 400;
    for case in 0..cases {
        let n = 3 + case % 5;
        let rows = [1 + rng.next_u64() as usize % (n - 1), 1 + rng.next_u64() as usize % n, n];
        let levels = random_levels(&mut rng, n, &rows);
        let method = if case % 2 == 0 { Method::Eq26 } else { Method::Eq27 };
        let limits = box_limits(n);
        let first = combine(&levels[..1], &vec![false; n], &options(method)).0;
        let q_v: Vec<f64> = (0..n)
            .map(|j| {
                let d = rng.uniform(0.0, 0.25);
                if j % 2 == 1 || first[j].abs() < 0.2 {
                    0.0
                } else {
                    first[j].signum() * (1.5 - d)
                }
            })
            .collect();
        let state = smooth(&q_v, &limits, 0.2);
        let all = solve(&levels, n, &[], Some(state), None, &options(method));
        let fewer = solve(&levels[..1], n, &[], Some(state), None, &options(method));
        // Counted only where it tells: a joint partly active, the same activation, and the
        // lower levels changing q̇_v.
        if all.activation != fewer.activation || !all.activation.iter().any(|&h| h > 0.0 && h < 1.0) || (&all.qdot_v - &fewer.qdot_v).norm() < 1e-6 {
            continue;
        }
        compared += 1;
        let change = (&levels[0].a * (&all.qdot_v - &fewer.qdot_v)).norm();
        assert!(change < 1e-9, "case {case}: levels 2–3 moved A_1 q̇_v by {change:e} (activation {:?})", all.activation);
    }
    assert!(compared >= cases / 4, "only {compared} of {cases} stacks compared");
}

/// The sweep of one joint through the band, the levels held fixed: q̇_v is
/// F + (1 − s(d/b)) (L − F), F the solution without limits and L with the joint locked;
/// Lipschitz with the stated constant (3 / (2b)) ‖L − F‖, which is attained; equal to F at
/// the band's edge and beyond it, to L at the limit. Lock jumps from F to L in one step.
#[test]
fn a_sweep_through_the_band_is_continuous_with_the_stated_lipschitz_constant() {
    let mut rng = Rng::new(7);
    let n = 7;
    let limits = lwr().limits();
    for method in [Method::Eq26, Method::Eq27] {
        for trial in 0..20 {
            let levels = random_levels(&mut rng, n, &[1 + trial % 3, 2, 7]);
            let free = combine(&levels, &[false; 7], &options(method)).0;
            let j = trial % n;
            let locked = combine(&levels, &locked_at(n, &[j]), &locked_options(&options(method))).0;
            let gap = (&locked - &free).norm();
            // Lock's own locked solution is undamped.
            let lock_gap = (combine(&levels, &locked_at(n, &[j]), &options(method)).0 - &free).norm();
            // Joint j approaches the limit its free velocity points to; the others at 0.
            let (limit, side) = if free[j] > 0.0 { (limits[j].upper, 1.0) } else { (limits[j].lower, -1.0) };
            let band = [0.05, 0.1, 0.2][trial % 3];
            let bound = 1.5 / band * gap;
            let steps = 4000;
            let span = 1.5 * band;
            let (mut largest, mut lock_largest) = (0.0_f64, 0.0_f64);
            if gap < 1e-6 {
                continue;
            }
            let (mut previous, mut previous_lock): (Option<DVector<f64>>, Option<DVector<f64>>) = (None, None);
            for k in 0..=steps {
                let mut q_v = vec![0.0; n];
                q_v[j] = limit - side * span * (1.0 - k as f64 / steps as f64); // 1.5 b … 0
                let d = distance(q_v[j], limit, side);
                let s = solve(&levels, n, &[], Some(smooth(&q_v, &limits, band)), None, &options(method)).qdot_v;
                let l = solve(&levels, n, &[], Some(lock(&q_v, &limits, 1e-3)), None, &options(method)).qdot_v;
                let h = 1.0 - smoothstep(d / band);
                let expected = &free + (&locked - &free) * h;
                assert!((&s - &expected).norm() < 1e-12 * (1.0 + free.norm()), "{method:?} trial {trial}, d = {d}: off the formula");
                if d >= band {
                    assert_eq!(s, free, "outside the band: the free solution");
                }
                if d == 0.0 {
                    assert_eq!(s, locked, "at the limit: Lock's solution");
                    assert_eq!(s[j], 0.0);
                }
                if let (Some(p), Some(pl)) = (&previous, &previous_lock) {
                    largest = largest.max((&s - p).norm() / (span / steps as f64));
                    lock_largest = lock_largest.max((&l - pl).norm());
                }
                previous = Some(s);
                previous_lock = Some(l);
            }
            assert!(largest <= bound * (1.0 + 1e-6), "{method:?} trial {trial}: slope {largest} above the bound {bound}");
            assert!(largest >= bound * 0.99, "{method:?} trial {trial}: slope {largest}, the bound {bound} is not attained");
            // Lock jumps by the whole gap in one step of 0.4 mrad or less.
            assert!((lock_largest - lock_gap).abs() < 1e-9 * (1.0 + lock_gap), "{method:?} trial {trial}: Lock jumps {lock_largest}, gap {lock_gap}");
        }
    }
}

/// The same sweep on the LWR with levels that move with q: a pose task (6 rows, the
/// Jacobian at q) over a joint task pulling joint 7 past its upper limit. Smooth stays on
/// the formula with F and L re-evaluated at every q, and its largest step is a small
/// fraction of Lock's.
#[test]
fn on_the_lwr_a_joint_driven_into_its_limit_slows_smoothly_while_the_pose_task_holds() {
    let model = lwr();
    let limits = model.limits();
    let band = 0.1;
    let twist = DVector::from_column_slice(&[0.02, -0.01, 0.03, 0.0, 0.05, 0.0]);
    let levels_at = |q: &[f64]| {
        let j = jacobian(&model, &forward_kinematics(&model, q), model.tip);
        let target: Vec<f64> = (0..7).map(|i| if i == 6 { 3.5 } else { 0.0 }).collect();
        vec![
            Level { priority: 1, a: j, lambda: twist.clone() },
            Level { priority: 2, a: DMatrix::identity(7, 7), lambda: DVector::from_fn(7, |i, _| 0.6 * (target[i] - q[i])) },
        ]
    };
    let upper = limits[6].upper;
    let steps = 2000;
    let (mut smooth_step, mut lock_step) = (0.0_f64, 0.0_f64);
    let (mut previous, mut previous_lock): (Option<DVector<f64>>, Option<DVector<f64>>) = (None, None);
    for k in 0..=steps {
        let d = 1.5 * band * (1.0 - k as f64 / steps as f64);
        let q = [0.3, 0.7, -0.2, -1.3, 0.4, 0.8, upper - d];
        let levels = levels_at(&q);
        let options = HierarchyOptions::default();
        let s = solve(&levels, 7, &[], Some(smooth(&q, &limits, band)), None, &options);
        let l = solve(&levels, 7, &[], Some(lock(&q, &limits, 1e-3)), None, &options).qdot_v;
        let free = combine(&levels, &[false; 7], &options).0;
        let locked = combine(&levels, &locked_at(7, &[6]), &locked_options(&options)).0;
        assert!(free[6] > REVERSAL_RAMP, "joint 7 must be driven outward: {}", free[6]);
        let expected = &free + (&locked - &free) * (1.0 - smoothstep(d / band));
        assert!((&s.qdot_v - &expected).norm() < 1e-12, "d = {d}: off the formula");
        // The pose task holds throughout: level 1 is met exactly, joint 7 or not.
        assert!((&levels[0].a * &s.qdot_v - &twist).norm() < 1e-9, "d = {d}: level 1 disturbed");
        if let (Some(p), Some(pl)) = (&previous, &previous_lock) {
            smooth_step = smooth_step.max((&s.qdot_v - p).norm());
            lock_step = lock_step.max((&l - pl).norm());
        }
        previous = Some(s.qdot_v);
        previous_lock = Some(l);
    }
    assert!(lock_step > 0.05, "Lock should jump here: {lock_step}");
    assert!(smooth_step < lock_step / 50.0, "smooth step {smooth_step} vs Lock's {lock_step}");
}

/// Driven into its limit by a joint task that wants to go past it, a joint approaches the
/// limit and never crosses it under plain Euler steps (no clamping), and every step of
/// q̇_v stays within the Lipschitz bound: ‖Δq̇_v‖ ≤ ‖ΔF‖ + ‖Δ(L − F)‖ + (3/(2b)) |Δd| ‖L − F‖,
/// F and L evaluated here at every step. Lock with its margin of 1e-3 rad overshoots under
/// the same steps (integrate's clamp is what stops it in the combiner).
#[test]
fn a_joint_driven_into_its_limit_never_crosses_it() {
    // Joints 1 and 2 with room enough never to reach a band.
    let mut limits = box_limits(3);
    for l in &mut limits[1..] {
        (l.lower, l.upper) = (-50.0, 50.0);
    }
    let options = HierarchyOptions::default();
    let dt = 0.002;
    let band = 0.1;
    // Level 1: joint 0 to 3 rad (beyond its upper limit of 1.5) at gain 2; level 2: the
    // three joints' sum at 1 rad/s (joints 1 and 2 take it over as joint 0 slows).
    let levels_at = |q: &[f64]| {
        vec![
            Level { priority: 1, a: DMatrix::from_row_slice(1, 3, &[1.0, 0.0, 0.0]), lambda: DVector::from_element(1, 2.0 * (3.0 - q[0])) },
            Level { priority: 2, a: DMatrix::from_row_slice(1, 3, &[1.0, 1.0, 1.0]), lambda: DVector::from_element(1, 1.0) },
        ]
    };
    let run = |handling: LimitHandling| -> (f64, f64, f64, bool) {
        let mut q = vec![1.0, 0.0, 0.0];
        let (mut highest, mut largest_step) = (f64::NEG_INFINITY, 0.0_f64);
        let mut within_bound = true;
        let mut previous: Option<(Vector, Vector, Vector, f64)> = None;
        for _ in 0..5000 {
            let levels = levels_at(&q);
            let state = LimitState { handling, ..lock(&q, &limits, 1e-3) };
            let s = solve(&levels, 3, &[], Some(state), None, &options).qdot_v;
            let free = combine(&levels, &[false; 3], &options).0;
            let locked = combine(&levels, &locked_at(3, &[0]), &locked_options(&options)).0;
            let d = 1.5 - q[0];
            if let Some((ps, pf, pl, pd)) = &previous {
                let step = (&s - ps).norm();
                let bound = (&free - pf).norm() + ((&locked - &free) - (pl - pf)).norm() + 1.5 / band * (d - pd).abs() * (pl - pf).norm();
                within_bound &= step <= bound * (1.0 + 1e-9) + 1e-12;
                largest_step = largest_step.max(step);
            }
            previous = Some((s.clone(), free, locked, d));
            for (qj, v) in q.iter_mut().zip(s.iter()) {
                *qj += dt * v;
            }
            highest = highest.max(q[0]);
        }
        (highest, largest_step, q[0], within_bound)
    };
    let (highest, step, last, within_bound) = run(LimitHandling::Smooth { band });
    assert!(highest < 1.5, "went to {highest}, beyond the limit 1.5");
    assert!(last > 1.5 - 0.01, "stopped at {last}, short of the limit");
    assert!(within_bound, "a step of q̇_v beyond the Lipschitz bound");
    let (lock_highest, lock_step, _, _) = run(LimitHandling::Lock);
    assert!(lock_highest > 1.5, "Lock reached only {lock_highest}: the test would not tell");
    assert!(lock_step > 5.0 * step, "Lock's step {lock_step} vs smooth {step}");
}

/// Inside the band a joint moving inward faster than the reversal ramp is not touched,
/// bit for bit; slower inward motion is slowed by a factor between the band's and 1.
#[test]
fn inward_motion_inside_the_band_is_untouched() {
    let limits = box_limits(2);
    let options = HierarchyOptions::default();
    // Joint 0 near its upper limit, level 1 moves it inward at 0.3 rad/s.
    let level = |v: f64| vec![Level { priority: 1, a: DMatrix::from_row_slice(1, 2, &[1.0, 1.0]), lambda: DVector::from_element(1, 2.0 * v) }];
    let q = [1.45, 0.0];
    let fast = level(-0.3);
    let s = solve(&fast, 2, &[], Some(smooth(&q, &limits, 0.1)), None, &options);
    assert_eq!(s.qdot_v, combine(&fast, &[false; 2], &options).0);
    assert_eq!(s.activation, vec![0.0, 0.0]);
    // Slowly inward: h = (1 − s(d/b)) s(1 + σ/v_r) with σ = −v_r/2.
    let slow = level(-0.5 * REVERSAL_RAMP);
    let s = solve(&slow, 2, &[], Some(smooth(&q, &limits, 0.1)), None, &options);
    let h = (1.0 - smoothstep(0.5)) * smoothstep(0.5);
    assert!((s.activation[0] - h).abs() < 1e-15, "{} vs {h}", s.activation[0]);
    assert!(s.qdot_v[0] < 0.0 && s.qdot_v[0] > -0.5 * REVERSAL_RAMP, "{}", s.qdot_v[0]);
}

/// At the limit, a joint whose demanded velocity reverses (outward → inward) goes from
/// locked to free continuously, over the reversal ramp, never moving outward; Lock jumps
/// there, by ‖L − F‖ (eq. 26: the locked solution is not the free one even where the free
/// one leaves the joint still). Every step stays within the Lipschitz bound in σ:
/// ‖Δq̇_v‖ ≤ ‖ΔF‖ + ‖Δ(L − F)‖ + (3/(2 v_r)) |Δσ| ‖L − F‖.
#[test]
fn a_reversal_at_the_limit_is_continuous() {
    let limits = box_limits(3);
    let options = HierarchyOptions::default();
    let q = [1.5, 0.0, 0.0];
    // Level 1: q̇0 + q̇1 + q̇2 = 3; level 2: q̇0 − q̇1 = v, swept from 0 to −4. Free:
    // q̇0 = 1 + v/2, zero at v = −2, where Lock's solution (0, 1.75, 1.25) differs from
    // the free one (0, 2, 1).
    let levels = |v: f64| {
        vec![
            Level { priority: 1, a: DMatrix::from_row_slice(1, 3, &[1.0, 1.0, 1.0]), lambda: DVector::from_element(1, 3.0) },
            Level { priority: 2, a: DMatrix::from_row_slice(1, 3, &[1.0, -1.0, 0.0]), lambda: DVector::from_element(1, v) },
        ]
    };
    let (mut smooth_step, mut lock_step) = (0.0_f64, 0.0_f64);
    let mut previous: Option<(Vector, Vector, Vector, Vector)> = None;
    let steps = 4000;
    for k in 0..=steps {
        let v = -4.0 * k as f64 / steps as f64;
        let lv = levels(v);
        let s = solve(&lv, 3, &[], Some(smooth(&q, &limits, 0.1)), None, &options).qdot_v;
        let l = solve(&lv, 3, &[], Some(lock(&q, &limits, 1e-3)), None, &options).qdot_v;
        let free = combine(&lv, &[false; 3], &options).0;
        let locked = combine(&lv, &locked_at(3, &[0]), &locked_options(&options)).0;
        assert!(s[0] <= 0.0, "v = {v}: joint 0 at its upper limit moves outward at {}", s[0]);
        if let Some((ps, pl, pf, plk)) = &previous {
            let step = (&s - ps).norm();
            let bound = (&free - pf).norm() + ((&locked - &free) - (plk - pf)).norm() + 1.5 / REVERSAL_RAMP * (free[0] - pf[0]).abs() * (plk - pf).norm();
            assert!(step <= bound * (1.0 + 1e-9) + 1e-12, "v = {v}: step {step} beyond the bound {bound}");
            smooth_step = smooth_step.max(step);
            lock_step = lock_step.max((&l - pl).norm());
        }
        previous = Some((s, l, free, locked));
    }
    assert!((lock_step - 0.125_f64.sqrt()).abs() < 1e-3, "Lock should jump by ‖L − F‖ = 0.354 at the reversal: {lock_step}");
    assert!(smooth_step < lock_step / 20.0, "smooth {smooth_step} vs Lock {lock_step}");
}

/// Two joints at their limits: locking the one moving outward pushes the other outward
/// too. Both end locked, as with Lock, and neither moves outward.
#[test]
fn a_joint_pushed_outward_by_another_ones_locking_is_locked_too() {
    let limits = box_limits(3);
    let options = HierarchyOptions::default();
    // Level 1: q̇0 + q̇1 + q̇2 = 1; level 2: joint 1 at 3 rad/s. Free: q̇0 = −5/9 (inward at
    // its upper limit), q̇1 = 19/9 (outward). Joint 1 locked: q̇0 = 1/2, outward.
    let levels = vec![
        Level { priority: 1, a: DMatrix::from_row_slice(1, 3, &[1.0, 1.0, 1.0]), lambda: DVector::from_element(1, 1.0) },
        Level { priority: 2, a: DMatrix::from_row_slice(1, 3, &[0.0, 1.0, 0.0]), lambda: DVector::from_element(1, 3.0) },
    ];
    let q = [1.5, 1.5, 0.0];
    let free = combine(&levels, &[false; 3], &options).0;
    assert!((free[0] + 5.0 / 9.0).abs() < 1e-12 && (free[1] - 19.0 / 9.0).abs() < 1e-12, "{free}");
    assert!(combine(&levels, &locked_at(3, &[1]), &options).0[0] > 0.0);
    let s = solve(&levels, 3, &[], Some(smooth(&q, &limits, 0.1)), None, &options);
    let l = solve(&levels, 3, &[], Some(lock(&q, &limits, 0.0)), None, &locked_options(&options));
    assert_eq!(s.locked, vec![true, true, false]);
    assert_eq!(s.qdot_v, l.qdot_v);
    assert_eq!(s.qdot_v[0], 0.0);
    assert_eq!(s.qdot_v[1], 0.0);
}

/// The default is the paper's locking, and Lock reports its locked joints with activation 1.
#[test]
fn lock_is_the_default_and_reports_its_locks_as_activation_one() {
    assert_eq!(LimitHandling::default(), LimitHandling::Lock);
    let limits = box_limits(2);
    let levels = vec![Level { priority: 1, a: DMatrix::identity(2, 2), lambda: DVector::from_column_slice(&[1.0, 1.0]) }];
    let s = solve(&levels, 2, &[], Some(lock(&[1.5, 0.0], &limits, 1e-3)), None, &HierarchyOptions::default());
    assert_eq!((s.locked, s.activation), (vec![true, false], vec![1.0, 0.0]));
    // integrate still clamps whatever comes in.
    assert_eq!(integrate(&[1.5, 0.0], &DVector::from_column_slice(&[1.0, 1.0]), 0.1, &limits), vec![1.5, 0.1]);
}

/// The drawer set's stack on the LWR where the elbow (joint 4) enters a 0.2 rad band with
/// q3 ≈ q5 ≈ 0 (the configuration of a run of deploy/drawer_opening.toml; module docs,
/// "Filtered locked terms"): with the elbow locked, the 5-row pose task is nearly singular
/// over the other six joints, and the undamped locked solution asks for 10⁵ rad/s, so that
/// the velocity scaling would stall every task. With the locked terms' floor on the
/// singular values, q̇_v stays within the LWR's velocity limits all through the band (no
/// scaling), level 1 is met exactly, and at the limit the elbow is still.
#[test]
fn a_locked_elbow_that_leaves_the_pose_task_singular_stalls_no_task() {
    let model = lwr();
    let limits = model.limits();
    let velocity: Vec<f64> = limits.iter().map(|l| l.velocity).collect();
    let options = HierarchyOptions::default();
    let levels_at = |q: &[f64]| {
        let placements = forward_kinematics(&model, q);
        let j = jacobian(&model, &placements, model.tip);
        let r = strata_core::kinematics::pose(&model, q, model.tip).rotation.to_rotation_matrix().into_inner();
        // The pose task's rows in tool coordinates, without the rotation about tool y.
        let mut tool = DMatrix::zeros(6, 7);
        tool.view_mut((0, 0), (3, 7)).copy_from(&(r.transpose() * j.rows(0, 3)));
        tool.view_mut((3, 0), (3, 7)).copy_from(&(r.transpose() * j.rows(3, 3)));
        let pose_rows = DMatrix::from_fn(5, 7, |i, c| tool[([0, 1, 2, 3, 5][i], c)]);
        vec![
            // Level 1: the pull, translational rows.
            Level { priority: 1, a: j.rows(0, 3).into_owned(), lambda: DVector::from_column_slice(&[-0.03, 0.0, 0.0]) },
            // Level 2: the weak joint 6 (stiffness row).
            Level { priority: 2, a: DMatrix::from_fn(1, 7, |_, c| if c == 5 { 400.0 } else { 0.0 }), lambda: DVector::from_element(1, 0.0) },
            // Level 3: hold the pose the drawer has pulled the tool 0.27 m from.
            Level { priority: 3, a: pose_rows, lambda: DVector::from_column_slice(&[0.0, 0.0, 2.7, 0.01, -0.01]) },
            // Level 4: torque minimisation.
            Level { priority: 4, a: DMatrix::identity(7, 7) * 400.0, lambda: DVector::from_element(7, 0.5) },
        ]
    };
    let band = 0.2;
    let upper = limits[3].upper;
    let mut q = [-0.0004, -0.4443, 0.0002, 1.8968, 0.0, 0.7695, 1.5717];
    let levels = levels_at(&q);
    let free = combine(&levels, &[false; 7], &options).0;
    assert!(free[3] > REVERSAL_RAMP, "the elbow must be driven towards its limit: {}", free[3]);
    let undamped = combine(&levels, &locked_at(7, &[3]), &options).0;
    assert!(undamped.norm() > 1e4, "the locked problem should be singular here: ‖L‖ = {}", undamped.norm());
    for k in 0..=200 {
        q[3] = upper - band * (1.0 - k as f64 / 200.0);
        let levels = levels_at(&q);
        let s = solve(&levels, 7, &[], Some(smooth(&q, &limits, band)), Some(&velocity), &options);
        assert_eq!(s.velocity_scale, 1.0, "q4 = {}, h = {}: q̇_v {} beyond the velocity limits", q[3], s.activation[3], s.qdot_v);
        assert!((&levels[0].a * &s.qdot_v - &levels[0].lambda).norm() < 1e-9, "q4 = {}: level 1 disturbed", q[3]);
        if k == 200 {
            assert_eq!(s.qdot_v[3], 0.0, "at the limit the elbow is still");
            // Lock's undamped solution there would be scaled down to nothing.
            let lock = solve(&levels, 7, &[], Some(lock(&q, &limits, 1e-3)), Some(&velocity), &options);
            assert!(lock.velocity_scale < 1e-4, "Lock's scale {}: the test would not tell", lock.velocity_scale);
        }
    }
}
