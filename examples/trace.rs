//! The lockstep loop of a deploy file in one process, with a CSV line per tick: for
//! looking at the physics of a set (force, position, q − q_v) without the bus.
//!
//! `cargo run --release --example trace -- deploy/surface_tracking.toml [SECONDS] > trace.csv`
//!
//! Same simulator, tasks and combiner as `strata run --lockstep` (which is deterministic),
//! but not a substitute for it: metrics and tests always go through the real processes.
//! Columns: t, the Truth contact force along base x (sum over objects), the model wrench
//! f_x = (J(q)^{T+} K (q_v − q))_x, the F/T f_x, the tool position from the plant (x, y, z),
//! the task error norm of every task, q − q_v, q̇_v and q per joint, the torque balance
//! res = K (q_v − q) − Jᵀ w_FT (what the deflection holds besides the contact), the IFC's
//! damping torque D q̇, and J^{T+} res (its image in the model wrench, 6 + a 0 column).

use nalgebra::DMatrix;
use strata_combiner::machine::{Combiner, Config};
use strata_core::kinematics::{forward_kinematics, frame_pose, jacobian};
use strata_core::tasks::model_wrench;
use strata_core::{Method, RobotModel, RobotState, Task};
use strata_launch::deploy::Deploy;
use strata_lwr_sim::node::NodeConfig;
use strata_lwr_sim::{LwrSim, Step};
use strata_schemas::{Contribution, Matrix, Pose, State};

fn matrix(m: DMatrix<f64>) -> Matrix {
    Matrix { rows: m.nrows() as u32, cols: m.ncols() as u32, data: m.transpose().as_slice().to_vec() }
}

/// State(seq) as `strata lwr-sim` publishes it: the motion of the last step with the set
/// point it ran under, Command(seq − 2)'s (the physics of the tick runs after the State).
fn state_of(model: &RobotModel, step: &Step, seq: u64) -> State {
    let at_q = forward_kinematics(model, &step.q);
    let at_qv = forward_kinematics(model, &step.q_v);
    State {
        seq,
        time: step.time,
        command_seq: seq.checked_sub(2).unwrap_or(State::NO_COMMAND),
        q: step.q.clone(),
        qdot: step.qdot.clone(),
        q_v: step.q_v.clone(),
        tau_measured: step.tau_measured.clone(),
        wrench: step.tool_wrench, // identity mount assumed (checked below)
        tool_pose: Pose::from_isometry(&frame_pose(model, &at_q, model.tip)),
        tool_pose_virtual: Pose::from_isometry(&frame_pose(model, &at_qv, model.tip)),
        jacobian: matrix(jacobian(model, &at_q, model.tip)),
        jacobian_virtual: matrix(jacobian(model, &at_qv, model.tip)),
        flags: 0,
        sent_ns: 0,
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let path = args.get(1).expect("usage: trace DEPLOY.toml [SECONDS]");
    let set = Deploy::load(std::path::Path::new(path)).unwrap_or_else(|e| panic!("{e}"));
    let duration: f64 = args.get(2).map(|s| s.parse().expect("SECONDS")).unwrap_or(set.duration_s);
    let hw = NodeConfig::parse(&set.hardware_text).unwrap_or_else(|e| panic!("{path}{e}"));
    let cfg = hw.sim_config().unwrap();
    assert_eq!(cfg.base_pose, Default::default(), "trace assumes the identity mount");
    let q0 = hw.q0.clone().unwrap_or_else(|| cfg.scene.suggested_q0().to_vec());
    let mut sim = LwrSim::new(cfg, &q0).unwrap();
    let model = sim.model().clone();
    let stiffness = sim.config().stiffness.clone();
    // D at the start, as the hardware's Model gives it to `strata task`.
    let damping = sim.damping_gains(&q0);
    let tool = model.frames[model.tip].name.clone();
    let mut tasks: Vec<(String, Task)> = set
        .tasks
        .iter()
        .map(|t| {
            let raw = strata_task::config::RawConfig::parse(path, &t.text).unwrap_or_else(|e| panic!("{e}"));
            let tc = raw.resolve(&model, Some(&tool), None).unwrap_or_else(|e| panic!("{e}"));
            (tc.id, Task::new(tc.spec))
        })
        .collect();
    let method = if set.method == "eq27" { Method::Eq27 } else { Method::Eq26 };
    let config = Config { method, max_age: set.max_age, blend_s: set.blend_s, ..Config::default() };
    let mut combiner = Combiner::new(model.limits(), sim.config().period(), config);
    for (id, _) in &tasks {
        combiner.alive(id, true);
    }
    let n = model.dof();
    let mut header = vec!["t".to_string(), "f_truth".into(), "f_model".into(), "f_ft".into(), "x".into(), "y".into(), "z".into()];
    header.extend(tasks.iter().map(|(id, _)| format!("e_{id}")));
    header.extend((1..=n).map(|i| format!("dq{i}")));
    header.extend((1..=n).map(|i| format!("qdv{i}")));
    header.extend((1..=n).map(|i| format!("q{i}")));
    header.extend((1..=n).map(|i| format!("res{i}")));
    header.extend((1..=n).map(|i| format!("damp{i}")));
    header.extend((1..=n).map(|i| format!("hres{i}")));
    println!("{}", header.join(","));
    let mut step = sim.step(&q0);
    let mut set_point = q0.clone();
    // The tasks count t from the first State they answer, as `strata task` does.
    let t0 = step.time;
    let mut seq = 0u64;
    while step.time <= duration + 1e-9 {
        let state = state_of(&model, &step, seq);
        let robot = RobotState {
            q: &state.q,
            qdot: &state.qdot,
            q_v: &state.q_v,
            stiffness: &stiffness,
            damping: &damping,
            measured_wrench: Some(state.wrench),
            measured_torque: Some(&state.tau_measured),
        };
        let mut errors = Vec::new();
        for (id, task) in tasks.iter_mut() {
            let out = task.evaluate(&model, &robot, state.time - t0);
            let (m, c) = out.a.shape();
            let data: Vec<f64> = (0..m).flat_map(|r| (0..c).map(move |k| (r, k))).map(|(r, k)| out.a[(r, k)]).collect();
            errors.push(out.error.norm());
            let contribution = Contribution {
                task_id: id.clone(),
                priority: task.spec.priority,
                state_seq: seq,
                a: Matrix { rows: m as u32, cols: c as u32, data },
                lambda: out.lambda.iter().copied().collect(),
                error_norm: out.error.norm(),
            };
            combiner.contribution(id, Ok(contribution)).unwrap();
        }
        let cycle = combiner.cycle(&state).unwrap();
        let truth = sim.truth();
        let f_truth: f64 = truth.contacts.iter().map(|c| c.force[0]).sum();
        let j = jacobian(&model, &forward_kinematics(&model, &step.q), model.tip);
        let h = model_wrench(&j, &stiffness, &step.q_v, &step.q);
        let p = truth.tool_pose.translation.vector;
        let mut row = vec![step.time, f_truth, h[0], step.tool_wrench[0], p.x, p.y, p.z];
        row.extend(errors);
        row.extend((0..n).map(|i| step.q[i] - step.q_v[i]));
        row.extend(cycle.command.qdot_v.iter().copied());
        // Torque balance: K (q_v − q) − Jᵀ w_FT = what else the deflection holds (the IFC's
        // damping, model errors, dynamics), and its image in the model wrench.
        let w = nalgebra::DVector::from_column_slice(&step.tool_wrench);
        let tau_k = strata_core::tasks::model_torque(&stiffness, &step.q_v, &step.q);
        let res = &tau_k - j.transpose() * &w;
        row.extend(step.q.iter().copied());
        row.extend(res.iter().copied());
        let d = sim.damping_gains(&step.q);
        row.extend((0..n).map(|i| d[i] * step.qdot[i]));
        let hres = strata_core::linalg::pinv(&j.transpose()) * &res;
        row.extend(hres.iter().copied().chain(std::iter::once(0.0)));
        println!("{}", row.iter().map(|v| format!("{v:.6}")).collect::<Vec<_>>().join(","));
        // The tick's physics under the set point applied at it; Command(seq)'s from the next.
        step = sim.step(&set_point);
        set_point.clone_from(&cycle.command.q_v);
        seq += 1;
    }
}
