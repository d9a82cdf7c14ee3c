//! Benchmarks of the per-cycle math: one combine of the Table II stack (eq. 26 and 27),
//! combines of 1–64 random tasks, and the LWR's Jacobian + J̇ + gravity.
//!
//! `cargo bench -p strata-core --bench combine`

use criterion::{black_box, criterion_group, criterion_main, BenchmarkId, Criterion};
use nalgebra::{DMatrix, DVector};
use strata_core::hierarchy::solve;
use strata_core::kinematics::{forward_kinematics, gravity_torques, jacobian, jacobian_derivative, GRAVITY};
use strata_core::paper::table2_surface_tracking;
use strata_core::{stack_levels, HierarchyOptions, Method, RobotModel, RobotState, TaskRows};
use strata_robots::{KUKA_LWR4_TOOL, KUKA_LWR4_URDF};

fn lwr() -> RobotModel {
    RobotModel::from_urdf_str(KUKA_LWR4_URDF, None, Some(KUKA_LWR4_TOOL)).unwrap()
}

/// The three tasks of Table II (wrench 1 row, pose 4 rows, joint position 7 rows),
/// evaluated at a working configuration.
fn table2_rows(model: &RobotModel) -> Vec<TaskRows> {
    let q = [0.1, 0.8, -0.1, -1.3, 0.1, 0.9, 0.0];
    let q_v: Vec<f64> = q.iter().map(|v| v + 0.01).collect();
    let qdot = [0.01; 7];
    let k = [400.0; 7];
    let state = RobotState { q: &q, qdot: &qdot, q_v: &q_v, stiffness: &k, damping: &[], measured_wrench: None, measured_torque: None };
    table2_surface_tracking(model, 0.1, 0.1)
        .iter()
        .map(|s| {
            let initial = s.current_value(model, &state);
            let out = s.evaluate(model, &state, 1.0, &initial);
            TaskRows { priority: s.priority, a: out.a, lambda: out.lambda }
        })
        .collect()
}

fn random_rows(count: usize) -> Vec<TaskRows> {
    let mut seed = 0x1234_5678_u64;
    let mut next = move || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        (seed >> 11) as f64 / (1u64 << 53) as f64
    };
    (0..count)
        .map(|i| {
            let m = 1 + (i % 3);
            TaskRows { priority: 1 + (i % 8) as u32, a: DMatrix::from_fn(m, 7, |_, _| next() * 2.0 - 1.0), lambda: DVector::from_fn(m, |_, _| next()) }
        })
        .collect()
}

fn bench_table2(c: &mut Criterion) {
    let model = lwr();
    let rows = table2_rows(&model);
    let mut group = c.benchmark_group("table2_combine");
    for (name, method) in [("eq26", Method::Eq26), ("eq27", Method::Eq27)] {
        let options = HierarchyOptions { method, ..HierarchyOptions::default() };
        group.bench_function(name, |b| {
            b.iter(|| {
                let levels = stack_levels(7, black_box(&rows)).unwrap();
                solve(&levels, 7, &[], None, None, &options)
            })
        });
    }
    group.finish();
}

fn bench_random(c: &mut Criterion) {
    let mut group = c.benchmark_group("random_tasks_eq26");
    for count in [1, 4, 16, 64] {
        let rows = random_rows(count);
        group.bench_with_input(BenchmarkId::from_parameter(count), &rows, |b, rows| {
            b.iter(|| {
                let levels = stack_levels(7, black_box(rows)).unwrap();
                solve(&levels, 7, &[], None, None, &HierarchyOptions::default())
            })
        });
    }
    group.finish();
}

fn bench_kinematics(c: &mut Criterion) {
    let model = lwr();
    let q = [0.1, 0.8, -0.1, -1.3, 0.1, 0.9, 0.0];
    let qdot = [0.3, -0.2, 0.1, 0.4, -0.5, 0.2, 0.1];
    c.bench_function("lwr_jacobian_jdot_gravity", |b| {
        b.iter(|| {
            let placements = forward_kinematics(&model, black_box(&q));
            let j = jacobian(&model, &placements, model.tip);
            let jd = jacobian_derivative(&model, &placements, black_box(&qdot), model.tip);
            let g = gravity_torques(&model, &placements, &GRAVITY);
            (j, jd, g)
        })
    });
    c.bench_function("table2_task_evaluation", |b| b.iter(|| table2_rows(black_box(&model))));
}

criterion_group!(benches, bench_table2, bench_random, bench_kinematics);
criterion_main!(benches);
