//! A subtask in another language: schemas/python/weak_joint_task.py (eclipse-zenoh and the
//! pure-Python codec only) joins a running Rust set and does what Table VI's second task
//! does — it takes the static torque off joint 6 — without disturbing the higher-priority
//! task.
//!
//! Needs `python3` with eclipse-zenoh 1.10.2 on PATH (tests/run_all.sh puts the venv's
//! first); fails, rather than skips, without it.

mod common;

use common::{Ev, Recorder, Set};
use std::process::{Child, Command, Stdio};
use std::time::Duration;
use strata_schemas::State;

const LONG: Duration = Duration::from_secs(120);
/// A bent pose with the wrist tilted, so that the unmodelled tool mass loads joint 6.
const Q0: [f64; 7] = [0.0, 0.6, 0.0, -1.2, 0.0, 1.5, 0.0];

/// The Python subtask, killed on drop.
struct Python(Child);

impl Drop for Python {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn joint6_torque(s: &State) -> f64 {
    400.0 * (s.q_v[5] - s.q[5])
}

#[test]
fn the_python_weak_joint_task_unloads_joint_6_and_leaves_the_pose_task_alone() {
    let mut set = Set::start("python-weak-joint");
    let bus = set.client();
    let rec = Recorder::new(&bus);
    // lockstep simulator with a 3 kg tool its controller does not know about
    let list = Q0.iter().map(|x| format!("{x:?}")).collect::<Vec<_>>().join(", ");
    let sim_config = set.file("lwr-sim.toml", &format!("q0 = [{list}]\n[controller]\ntool_mass_kg = 3.0\n"));
    set.spawn("lwr-sim", "lwr-sim", &["--config", &sim_config, "--lockstep"]);
    // priority 1: hold the tool position (3 rows); the set's other freedom is unused
    let hold = "id = \"hold\"\npriority = 1\ntype = \"pose\"\ngain = 10.0\n[subspace]\naxes = [0, 1, 2]\n[desired]\nbase = \"initial\"\n";
    let file = set.file("hold.toml", hold);
    set.spawn("task-hold", "task", &["--config", &file]);
    rec.wait_alive(&["hold"], LONG);
    set.spawn("combiner", "combiner", &["--lockstep", "--expect", "hold"]);

    // Let the arm settle under the tool's weight, then take the loaded torque; it must be
    // steady, so that what follows is the Python task's doing.
    let earlier = rec.until("State 1000", LONG, |_, ev| match ev {
        Ev::State(s) if s.seq >= 1000 => Some(s.clone()),
        _ => None,
    });
    let settled = rec.until("State 1500", LONG, |_, ev| match ev {
        Ev::State(s) if s.seq >= 1500 => Some(s.clone()),
        _ => None,
    });
    let before = joint6_torque(&settled);
    let drift = (before - joint6_torque(&earlier)).abs();
    assert!(drift < 0.02 * before.abs(), "joint 6 torque still drifting before the join: {drift} Nm per second");
    let hold_before = settled.tool_pose_virtual.position;
    assert!(before.abs() > 0.3, "joint 6 should carry the tool's weight, carries {before} Nm");

    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/schemas/python/weak_joint_task.py");
    let python = Command::new("python3")
        .args([script, "--connect", &set.endpoint, "--id", "weak_joint", "--priority", "2", "--joint", "6", "--lockstep"])
        .stdout(Stdio::null())
        .spawn()
        .unwrap_or_else(|e| panic!("cannot run python3 {script}: {e} (tests/run_all.sh installs it in .venv)"));
    let _python = Python(python);
    rec.wait_alive(&["weak_joint"], LONG);
    let joined_at = rec.until("the Python task's first contribution", LONG, |_, ev| match ev {
        Ev::Contribution(id, c) if id == "weak_joint" => Some(c.state_seq),
        _ => None,
    });
    // Joint 6 unloads as the wrist swings the tool under its axis, against the joint's
    // damping (time constant D₆ / (m g l) ≈ 3 s); the priority-1 target holds all along.
    let mut worst_hold = 0.0_f64;
    let after = rec.until("12 s after the join", LONG, |_, ev| match ev {
        Ev::State(s) => {
            let d: f64 = s
                .tool_pose_virtual
                .position
                .iter()
                .zip(&hold_before)
                .map(|(a, b)| (a - b) * (a - b))
                .sum::<f64>()
                .sqrt();
            worst_hold = worst_hold.max(d);
            (s.seq >= joined_at + 6000).then(|| s.clone())
        }
        _ => None,
    });
    let torque = joint6_torque(&after);
    println!("joint 6 static torque {before:.3} Nm before the Python task, {torque:.3} Nm after; priority-1 target moved ≤ {worst_hold:.2e} m");
    assert!(torque.abs() < 0.6 * before.abs(), "joint 6 still carries {torque} Nm (was {before})");
    assert!(worst_hold < 1e-3, "the priority-1 position moved by {worst_hold} m");
}

/// schemas/README.md §9 step 1: a reply on the Model's key that does not decode (a broken
/// peer) is skipped, logged once, and the Python task waits on until the hardware's Model
/// comes.
#[test]
fn the_python_task_skips_a_garbage_model_reply_and_starts_on_the_real_one() {
    let mut set = Set::start("python-garbage-model");
    let bus = set.client();
    let rec = Recorder::new(&bus);
    let hostile = set.client();
    let _garbage = hostile.serve_text(&hostile.keys().model(), |_| Ok("not a Model".into())).unwrap();
    let log = set.dir.join("python.log");
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/schemas/python/weak_joint_task.py");
    let python = Command::new("python3")
        .args([script, "--connect", &set.endpoint, "--id", "weak_joint", "--lockstep"])
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap_or_else(|e| panic!("cannot run python3 {script}: {e} (tests/run_all.sh installs it in .venv)"));
    let mut python = Python(python);
    let skipped = "weak_joint_task: skipped a Model reply that does not decode: schema version 28526, expected 4";
    let text = || std::fs::read_to_string(&log).unwrap_or_default();
    let deadline = std::time::Instant::now() + LONG;
    while !text().contains(skipped) {
        assert!(python.0.try_wait().unwrap().is_none(), "the Python task exited:\n{}", text());
        assert!(std::time::Instant::now() < deadline, "no skipped reply in its log:\n{}", text());
        std::thread::sleep(Duration::from_millis(50));
    }
    // The garbage answers query after query; then the hardware comes.
    std::thread::sleep(Duration::from_secs(1));
    set.sim(&Q0, &["--lockstep"]);
    rec.wait_alive(&["weak_joint"], LONG);
    rec.until("the Python task's first contribution", LONG, |_, ev| matches!(ev, Ev::Contribution(id, _) if id == "weak_joint").then_some(()));
    assert!(python.0.try_wait().unwrap().is_none(), "the Python task exited:\n{}", text());
    assert_eq!(text().matches(skipped).count(), 1, "the skipped reply logged once:\n{}", text());
}
