//! The hierarchy's own properties (section V-B/C) on random well-conditioned stacks.

mod common;

use common::{lwr, Rng};
use nalgebra::{DMatrix, DVector};
use proptest::prelude::*;
use proptest::test_runner::{Config, RngSeed};
use strata_core::hierarchy::{combine, projected_ranks, solve, stack_levels, LimitHandling, LimitState, StackError};
use strata_core::kinematics::{forward_kinematics, jacobian};
use strata_core::linalg::{pinv, RankTolerance};
use strata_core::{HierarchyOptions, Level, Method, TaskRows};

fn config() -> Config {
    Config { cases: 300, rng_seed: RngSeed::Fixed(0x0571_3a7a), failure_persistence: None, ..Config::default() }
}

/// A random m × n matrix with singular values in [0.5, 3]: well conditioned by construction.
fn conditioned(rng: &mut Rng, m: usize, n: usize) -> DMatrix<f64> {
    let u = rng.matrix(m, m, -1.0, 1.0).qr().q();
    let v = rng.matrix(n, n, -1.0, 1.0).qr().q();
    let k = m.min(n);
    let mut s = DMatrix::zeros(m, n);
    for i in 0..k {
        s[(i, i)] = rng.uniform(0.5, 3.0);
    }
    u * s * v.transpose()
}

/// Random levels with the given row counts; λ random.
fn random_levels(rng: &mut Rng, n: usize, rows: &[usize]) -> Vec<Level> {
    rows.iter()
        .enumerate()
        .map(|(i, &m)| Level { priority: i as u32 + 1, a: conditioned(rng, m, n), lambda: rng.vector(m, -2.0, 2.0) })
        .collect()
}

fn options(method: Method) -> HierarchyOptions {
    HierarchyOptions { method, ..HierarchyOptions::default() }
}

fn stack_of(levels: &[Level]) -> (DMatrix<f64>, DVector<f64>) {
    let rows: usize = levels.iter().map(|l| l.a.nrows()).sum();
    let n = levels[0].a.ncols();
    let mut a = DMatrix::zeros(rows, n);
    let mut lambda = DVector::zeros(rows);
    let mut r = 0;
    for l in levels {
        a.rows_mut(r, l.a.nrows()).copy_from(&l.a);
        lambda.rows_mut(r, l.a.nrows()).copy_from(&l.lambda);
        r += l.a.nrows();
    }
    (a, lambda)
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn level_one_is_achieved_exactly_when_feasible(seed in any::<u64>(), n in 2usize..9, extra in 0usize..4, eq27 in any::<bool>()) {
        let mut rng = Rng::new(seed);
        let m1 = 1 + (seed as usize % n);
        let rows: Vec<usize> = std::iter::once(m1).chain((0..extra).map(|_| 1 + rng.next_u64() as usize % n)).collect();
        let levels = random_levels(&mut rng, n, &rows);
        let method = if eq27 { Method::Eq27 } else { Method::Eq26 };
        let (qdot, _) = combine(&levels, &vec![false; n], &options(method));
        let residual = (&levels[0].a * &qdot - &levels[0].lambda).norm();
        prop_assert!(residual < 1e-9 * (1.0 + levels[0].lambda.norm()), "level 1 residual {residual:e}");
    }

    #[test]
    fn a_lower_level_never_changes_what_the_higher_levels_get(seed in any::<u64>(), n in 2usize..9, count in 2usize..6, eq27 in any::<bool>(), floored in any::<bool>()) {
        let mut rng = Rng::new(seed);
        let rows: Vec<usize> = (0..count).map(|_| 1 + rng.next_u64() as usize % n).collect();
        let levels = random_levels(&mut rng, n, &rows);
        let method = if eq27 { Method::Eq27 } else { Method::Eq26 };
        // A singular floor (a strong one, so that it acts) keeps the nullspaces exact too.
        let options = HierarchyOptions { singular_floor: if floored { 0.3 } else { 0.0 }, ..options(method) };
        let free = vec![false; n];
        let (all, _) = combine(&levels, &free, &options);
        for k in 1..count {
            let (fewer, _) = combine(&levels[..k], &free, &options);
            for level in &levels[..k] {
                let change = (&level.a * (&all - &fewer)).norm();
                prop_assert!(change < 1e-9, "levels below {k} moved A_j q̇_v by {change:e}");
            }
        }
    }

    #[test]
    fn eq27_achieves_every_level_that_is_feasible_within_the_higher_nullspaces(seed in any::<u64>(), n in 3usize..9) {
        // Total rows ≤ n and a well-conditioned stack: every level is feasible within the
        // nullspace of those above, and the result must be the minimum-norm solution of
        // the whole stack, computed independently.
        let mut rng = Rng::new(seed);
        let mut rows = Vec::new();
        let mut left = n;
        while left > 0 && rows.len() < 4 {
            let m = 1 + rng.next_u64() as usize % left;
            rows.push(m);
            left -= m;
        }
        let total: usize = rows.iter().sum();
        let stacked = conditioned(&mut rng, total, n);
        let mut levels = Vec::new();
        let mut r = 0;
        for (i, &m) in rows.iter().enumerate() {
            levels.push(Level { priority: i as u32 + 1, a: stacked.rows(r, m).into_owned(), lambda: rng.vector(m, -2.0, 2.0) });
            r += m;
        }
        let (qdot, ranks) = combine(&levels, &vec![false; n], &options(Method::Eq27));
        for (i, level) in levels.iter().enumerate() {
            let residual = (&level.a * &qdot - &level.lambda).norm();
            prop_assert!(residual < 1e-9, "level {} residual {residual:e}", i + 1);
            prop_assert_eq!(ranks[i], level.a.nrows());
        }
        let (a, lambda) = stack_of(&levels);
        let min_norm = pinv(&a) * lambda;
        prop_assert!((&qdot - &min_norm).norm() < 1e-9, "eq27 differs from the minimum-norm solution");
    }

    #[test]
    fn locked_joints_get_exactly_zero_velocity(seed in any::<u64>(), n in 2usize..9, eq27 in any::<bool>()) {
        let mut rng = Rng::new(seed);
        let rows: Vec<usize> = (0..3).map(|_| 1 + rng.next_u64() as usize % n).collect();
        let levels = random_levels(&mut rng, n, &rows);
        let locked: Vec<usize> = (0..n).filter(|_| rng.uniform(0.0, 1.0) < 0.4).collect();
        let method = if eq27 { Method::Eq27 } else { Method::Eq26 };
        let solution = solve(&levels, n, &locked, None, None, &options(method));
        for &j in &locked {
            prop_assert!(solution.qdot_v[j] == 0.0, "locked joint {j} moves at {}", solution.qdot_v[j]);
        }
        // The free joints still serve level 1 as well as they can: least squares over them.
        let free: Vec<usize> = (0..n).filter(|j| !locked.contains(j)).collect();
        if !free.is_empty() {
            let a_free = levels[0].a.select_columns(free.iter());
            let best = (&a_free * pinv(&a_free) * &levels[0].lambda - &levels[0].lambda).norm();
            prop_assert!((solution.levels[0].residual - best).abs() < 1e-9);
        }
    }
}

#[test]
fn eq26_and_eq27_agree_when_the_levels_are_orthogonal_in_joint_space() {
    // With A_2 A_1ᵀ = 0 the projection changes nothing, so both recursions coincide.
    let mut rng = Rng::new(11);
    let q = rng.matrix(7, 7, -1.0, 1.0).qr().q();
    let levels = vec![
        Level { priority: 1, a: q.rows(0, 3).into_owned() * 2.0, lambda: rng.vector(3, -1.0, 1.0) },
        Level { priority: 2, a: q.rows(3, 2).into_owned(), lambda: rng.vector(2, -1.0, 1.0) },
    ];
    let (a, _) = combine(&levels, &[false; 7], &options(Method::Eq26));
    let (b, _) = combine(&levels, &[false; 7], &options(Method::Eq27));
    assert!((a - b).norm() < 1e-12);
}

#[test]
fn eq26_is_joint_space_optimal_and_eq27_task_space_optimal() {
    // Two non-orthogonal levels: eq. 27 meets level 2 exactly, eq. 26 in general does not.
    let mut rng = Rng::new(12);
    let levels = random_levels(&mut rng, 4, &[2, 2]);
    let (q26, _) = combine(&levels, &[false; 4], &options(Method::Eq26));
    let (q27, _) = combine(&levels, &[false; 4], &options(Method::Eq27));
    let r26 = (&levels[1].a * &q26 - &levels[1].lambda).norm();
    let r27 = (&levels[1].a * &q27 - &levels[1].lambda).norm();
    assert!(r27 < 1e-10 && r26 > 1e-3, "residuals eq26 {r26:e}, eq27 {r27:e}");
}

#[test]
fn equal_priorities_stack_into_one_level_in_input_order() {
    let mut rng = Rng::new(13);
    let task = |p: u32, m: usize, rng: &mut Rng| TaskRows { priority: p, a: rng.matrix(m, 5, -1.0, 1.0), lambda: rng.vector(m, -1.0, 1.0) };
    let tasks = vec![task(2, 1, &mut rng), task(1, 2, &mut rng), task(2, 2, &mut rng)];
    let levels = stack_levels(5, &tasks).unwrap();
    assert_eq!(levels.len(), 2);
    assert_eq!((levels[0].priority, levels[0].a.nrows()), (1, 2));
    assert_eq!((levels[1].priority, levels[1].a.nrows()), (2, 3));
    assert_eq!(levels[1].a.rows(0, 1), tasks[0].a.rows(0, 1));
    assert_eq!(levels[1].a.rows(1, 2), tasks[2].a.rows(0, 2));
    let bad = vec![TaskRows { priority: 0, ..tasks[0].clone() }];
    assert_eq!(stack_levels(5, &bad).unwrap_err().to_string(), "task 0: priority 0 (1 is the highest)");
    let mut nan = tasks[1].clone();
    nan.lambda[1] = f64::NAN;
    assert_eq!(stack_levels(5, &[nan]).unwrap_err().to_string(), "task 0: lambda holds a non-finite number");
}

#[test]
fn a_joint_at_its_limit_moving_outward_is_locked_and_the_others_take_over() {
    let model = lwr();
    let limits = model.limits();
    let mut q_v = vec![0.3, 0.5, -0.2, -1.2, 0.4, 0.7, 0.1];
    q_v[3] = limits[3].lower; // joint 4 at its lower limit
                              // A joint-position task pulling every joint down: joint 4 would go further out.
    let level = Level { priority: 1, a: DMatrix::identity(7, 7), lambda: DVector::from_element(7, -0.5) };
    let state = LimitState { q_v: &q_v, limits: &limits, margin: 1e-6, handling: LimitHandling::Lock };
    let solution = solve(std::slice::from_ref(&level), 7, &[], Some(state), None, &HierarchyOptions::default());
    assert!(solution.locked[3] && solution.locked.iter().filter(|&&l| l).count() == 1);
    assert_eq!(solution.qdot_v[3], 0.0);
    for j in (0..7).filter(|&j| j != 3) {
        assert!((solution.qdot_v[j] + 0.5).abs() < 1e-12);
    }
    // Moving inward the joint stays free.
    let inward = Level { lambda: DVector::from_element(7, 0.5), ..level };
    let solution = solve(&[inward], 7, &[], Some(state), None, &HierarchyOptions::default());
    assert!(!solution.locked[3] && (solution.qdot_v[3] - 0.5).abs() < 1e-12);
}

#[test]
fn velocity_limits_scale_the_whole_solution_and_keep_its_direction() {
    let model = lwr();
    let limits: Vec<f64> = model.limits().iter().map(|l| l.velocity).collect();
    let level = Level { priority: 1, a: DMatrix::identity(7, 7), lambda: DVector::from_fn(7, |i, _| 4.0 - i as f64) };
    let free = solve(std::slice::from_ref(&level), 7, &[], None, None, &HierarchyOptions::default());
    let limited = solve(&[level], 7, &[], None, Some(&limits), &HierarchyOptions::default());
    let expected = (0..7).map(|j| limits[j] / free.qdot_v[j].abs()).fold(1.0, f64::min);
    assert!((limited.velocity_scale - expected).abs() < 1e-15 && expected < 1.0);
    assert!((&free.qdot_v * expected - &limited.qdot_v).norm() < 1e-12);
    assert!(limited.qdot_v.iter().zip(&limits).all(|(v, l)| v.abs() <= l * (1.0 + 1e-12)));
    assert!(limited.qdot_v.iter().zip(&limits).any(|(v, l)| (v.abs() - l).abs() < 1e-12));
}

#[test]
fn damping_makes_qdot_v_continuous_through_a_singular_configuration() {
    // Sweep the elbow (joint 4) through 0, where the LWR is stretched and its 6-D
    // Jacobian loses rank, asking for a fixed twist that has a part along the arm.
    let model = lwr();
    let twist = DVector::from_column_slice(&[0.05, 0.02, 0.1, 0.0, 0.05, 0.0]);
    let largest_jump = |damping: f64| -> (f64, f64) {
        let options = HierarchyOptions { damping, ..HierarchyOptions::default() };
        let mut previous: Option<DVector<f64>> = None;
        let (mut jump, mut peak) = (0.0_f64, 0.0_f64);
        for k in 0..=2000 {
            let q4 = -0.05 + 0.1 * k as f64 / 2000.0;
            let q = [0.2, 0.6, 0.0, q4, 0.0, 0.6, 0.0];
            let j = jacobian(&model, &forward_kinematics(&model, &q), model.tip);
            let (qdot, _) = combine(&[Level { priority: 1, a: j, lambda: twist.clone() }], &[false; 7], &options);
            if let Some(p) = &previous {
                jump = jump.max((&qdot - p).norm());
            }
            peak = peak.max(qdot.norm());
            previous = Some(qdot);
        }
        (jump, peak)
    };
    let (undamped_jump, undamped_peak) = largest_jump(0.0);
    let (damped_jump, damped_peak) = largest_jump(0.05);
    assert!(damped_jump < 0.01, "damped q̇_v jumps by {damped_jump} rad/s per 50 µrad of elbow");
    assert!(undamped_jump > 100.0 * damped_jump, "undamped jump {undamped_jump}, damped {damped_jump}");
    assert!(damped_peak < 5.0 && undamped_peak > 10.0 * damped_peak, "peaks {undamped_peak} vs {damped_peak}");
}

// ---- projected_ranks: each task's rank after projection onto the nullspace of the levels above

/// Independent evidence for a task's rank after projection: the projector of eq. 25,
/// N = Z Zᵀ with Z a kernel basis of the stacked higher rows from nalgebra's SVD (not the
/// solver's Jacobi SVD), and the rank of A N counted from nalgebra's singular values with
/// the same tolerance as the solver (relative to ‖A‖_F).
fn rank_after_explicit_projection(above: &[&DMatrix<f64>], a: &DMatrix<f64>) -> usize {
    let n = a.ncols();
    let rows: usize = above.iter().map(|x| x.nrows()).sum();
    // Pad with zero rows to at least n × n, so the SVD's V is the full n × n basis.
    let mut x = DMatrix::zeros(rows.max(n), n);
    let mut r = 0;
    for m in above {
        x.rows_mut(r, m.nrows()).copy_from(m);
        r += m.nrows();
    }
    let svd = x.clone().svd(false, true);
    let v_t = svd.v_t.expect("asked for V");
    let cut = RankTolerance::default().threshold(x.norm());
    let kernel: Vec<usize> = (0..n).filter(|&k| svd.singular_values[k] <= cut).collect();
    let z = v_t.transpose().select_columns(kernel.iter());
    let projector = &z * z.transpose();
    let projected = a * projector;
    let cut = RankTolerance::default().threshold(a.norm());
    projected.svd(false, false).singular_values.iter().filter(|&&s| s > cut).count()
}

fn task(priority: u32, a: DMatrix<f64>) -> TaskRows {
    let m = a.nrows();
    TaskRows { priority, a, lambda: DVector::zeros(m) }
}

/// Rows selecting `joints` of n: the matrix of a joint-position task.
fn selection(n: usize, joints: &[usize]) -> DMatrix<f64> {
    DMatrix::from_fn(joints.len(), n, |r, c| if joints[r] == c { 1.0 } else { 0.0 })
}

fn ranks(n: usize, tasks: &[TaskRows]) -> Vec<usize> {
    projected_ranks(n, tasks, RankTolerance::default()).unwrap()
}

#[test]
fn a_task_under_a_full_rank_level_has_no_freedom() {
    // The README's old example: a joint-torque task on joint 6 at priority 4 under the
    // full-rank priority-3 joint position task (7 rows).
    let tasks = [task(3, selection(7, &[0, 1, 2, 3, 4, 5, 6])), task(4, selection(7, &[6]))];
    assert_eq!(ranks(7, &tasks), vec![7, 0]);
    assert_eq!(rank_after_explicit_projection(&[&tasks[0].a], &tasks[1].a), 0);
    // Anything further down has none either; above the full-rank level, it keeps its own.
    let tasks = [task(3, DMatrix::identity(7, 7)), task(4, selection(7, &[6])), task(9, selection(7, &[0, 1])), task(2, selection(7, &[6]))];
    assert_eq!(ranks(7, &tasks), vec![6, 0, 0, 1]);
}

#[test]
fn a_task_orthogonal_to_the_levels_above_keeps_its_own_rank() {
    // Joints 0–2 above; below, 3 rows of rank 2 on joints 3–6 only.
    let below = DMatrix::from_row_slice(3, 7, &[0., 0., 0., 1., 2., 0., 0., 0., 0., 0., 0., 0., 1., -1., 0., 0., 0., 2., 4., 0., 0.]);
    let tasks = [task(1, selection(7, &[0, 1, 2])), task(2, below)];
    assert_eq!(ranks(7, &tasks), vec![3, 2]);
    assert_eq!(rank_after_explicit_projection(&[&tasks[0].a], &tasks[1].a), 2);
}

#[test]
fn a_partially_overlapping_task_keeps_the_difference() {
    // Above: e1, e2. Below: e2, e3, e4 (rank 3, one direction shared) → 2.
    let tasks = [task(1, selection(5, &[0, 1])), task(2, selection(5, &[1, 2, 3]))];
    assert_eq!(ranks(5, &tasks), vec![2, 2]);
    // The same with the shared direction tilted: above spans e1 and (e2 + e3)/√2.
    let s = std::f64::consts::FRAC_1_SQRT_2;
    let above = DMatrix::from_row_slice(2, 5, &[1., 0., 0., 0., 0., 0., s, s, 0., 0.]);
    let tasks = [task(1, above), task(2, selection(5, &[1, 2, 3]))];
    assert_eq!(ranks(5, &tasks), vec![2, 2]);
    assert_eq!(rank_after_explicit_projection(&[&tasks[0].a], &tasks[1].a), 2);
}

#[test]
fn tasks_of_equal_priority_do_not_take_freedom_from_each_other() {
    // Two tasks on joint 0 at priority 1 each keep rank 1; a third on joint 0 below has none.
    let tasks = [task(1, selection(3, &[0])), task(2, selection(3, &[0, 1])), task(1, selection(3, &[0])), task(3, selection(3, &[0]))];
    assert_eq!(ranks(3, &tasks), vec![1, 1, 1, 0]);
    // Members of one level keep their own rank where they overlap; the levels below lose
    // the level's union.
    let tasks = [task(1, selection(3, &[0])), task(1, selection(3, &[0, 1])), task(2, selection(3, &[1, 2]))];
    assert_eq!(ranks(3, &tasks), vec![1, 2, 1]);
}

#[test]
fn projected_ranks_refuse_what_the_solver_refuses() {
    assert!(matches!(projected_ranks(7, &[task(0, selection(7, &[0]))], RankTolerance::default()), Err(StackError::PriorityZero { task: 0 })));
    assert!(matches!(projected_ranks(6, &[task(1, selection(7, &[0]))], RankTolerance::default()), Err(StackError::Columns { task: 0, .. })));
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn projected_ranks_match_an_explicit_nullspace_projector(seed in any::<u64>(), n in 2usize..9, count in 1usize..6) {
        let mut rng = Rng::new(seed);
        // Random tasks, some sharing a priority, some rank-deficient (a repeated row).
        let tasks: Vec<TaskRows> = (0..count)
            .map(|_| {
                let priority = 1 + (rng.next_u64() % 3) as u32;
                let m = 1 + rng.next_u64() as usize % n;
                let mut a = conditioned(&mut rng, m, n);
                if m > 1 && rng.next_u64().is_multiple_of(3) {
                    let first = a.row(0).into_owned();
                    a.row_mut(m - 1).copy_from(&(first * 2.0));
                }
                task(priority, a)
            })
            .collect();
        let got = projected_ranks(n, &tasks, RankTolerance::default()).unwrap();
        for (i, t) in tasks.iter().enumerate() {
            let above: Vec<&DMatrix<f64>> = tasks.iter().filter(|u| u.priority < t.priority).map(|u| &u.a).collect();
            let expected = rank_after_explicit_projection(&above, &t.a);
            prop_assert_eq!(got[i], expected, "task {} (priority {}) of {:?}", i, t.priority, tasks.iter().map(|t| (t.priority, t.a.nrows())).collect::<Vec<_>>());
        }
        // A level of one task claims what its task can: the solver's eq. 27 rank agrees.
        let solved = solve(&stack_levels(n, &tasks).unwrap(), n, &[], None, None, &options(Method::Eq27));
        for report in &solved.levels {
            let members: Vec<usize> = (0..count).filter(|&i| tasks[i].priority == report.priority).collect();
            if members.len() == 1 {
                prop_assert_eq!(report.rank, got[members[0]]);
            }
        }
    }
}
