//! `strata task` end to end: router + `strata lwr-sim --lockstep` + `strata combiner
//! --lockstep` + task processes over real zenoh on loopback; the test only listens.

mod common;

use common::{max_diff, Ev, Recorder, Set};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use std::time::Duration;
use strata_core::kinematics::pose;
use strata_core::RobotModel;
use strata_robots::{KUKA_LWR4_TOOL, KUKA_LWR4_URDF};
use strata_schemas::State;

const LONG: Duration = Duration::from_secs(120);
const Q0: [f64; 7] = [0.0, 0.6, 0.0, -1.2, 0.0, 0.8, 0.0];

fn norm_diff(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f64>().sqrt()
}

fn model() -> RobotModel {
    RobotModel::from_urdf_str(KUKA_LWR4_URDF, None, Some(KUKA_LWR4_TOOL)).unwrap()
}

fn list(v: &[f64]) -> String {
    format!("[{}]", v.iter().map(|x| format!("{x:?}")).collect::<Vec<_>>().join(", "))
}

/// Router, lockstep simulator and the tasks (files), then the lockstep combiner.
fn start(test: &str, tasks: &[(&str, String)]) -> (Set, Recorder, strata_bus::Bus) {
    let mut set = Set::start(test);
    let bus = set.client();
    let rec = Recorder::new(&bus);
    set.sim(&Q0, &["--lockstep"]);
    let mut ids = Vec::new();
    for (id, text) in tasks {
        let file = set.file(&format!("{id}.toml"), text);
        set.spawn(&format!("task-{id}"), "task", &["--config", &file]);
        ids.push(*id);
    }
    rec.wait_alive(&ids, Duration::from_secs(30));
    set.spawn("combiner", "combiner", &["--lockstep"]);
    (set, rec, bus)
}

/// States (one per seq) until `done` holds or `max_seq` passes; returns the last State.
fn run_until(rec: &Recorder, max_seq: u64, mut done: impl FnMut(&State) -> bool) -> State {
    rec.until("the goal", LONG, |_, ev| match ev {
        Ev::State(s) if done(s) => Some(s.clone()),
        Ev::State(s) if s.seq >= max_seq => panic!("not reached by State {}: q = {:?}, q_v = {:?}", s.seq, s.q, s.q_v),
        _ => None,
    })
}

#[test]
fn a_joint_position_task_alone_drives_q_to_its_target() {
    let target = [0.3, 0.4, 0.2, -1.0, 0.1, 0.6, -0.2];
    let text = format!("id = \"joints\"\npriority = 1\ntype = \"joint_position\"\ngain = 3.0\n[desired]\nbase = {}\n", list(&target));
    let (mut set, rec, _bus) = start("joint-alone", &[("joints", text)]);
    // 5 s of simulated time at most.
    let s = run_until(&rec, 2500, |s| max_diff(&s.q_v, &target) < 1e-4 && max_diff(&s.q, &target) < 5e-3);
    println!("reached at State {} ({:.2} s): |q − target| = {:.2e}", s.seq, s.time, max_diff(&s.q, &target));
    for i in 0..set.procs.len() {
        assert!(set.proc(i).running(), "{} stopped", set.procs[i].name);
    }
}

fn quat(o: [f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(Quaternion::new(o[3], o[0], o[1], o[2]))
}

#[test]
fn a_pose_task_alone_reaches_its_target_pose() {
    let model = model();
    let q_target = [0.3, 0.7, -0.2, -1.0, 0.2, 0.6, 0.3];
    let goal = pose(&model, &q_target, model.tip);
    let p = goal.translation.vector;
    let r = goal.rotation.scaled_axis();
    let base = [p.x, p.y, p.z, r.x, r.y, r.z];
    let text = format!("id = \"pose\"\npriority = 1\ntype = \"pose\"\ngain = 3.0\n[desired]\nbase = {}\n", list(&base));
    let (_set, rec, _bus) = start("pose-alone", &[("pose", text)]);
    let error = |s: &State| {
        let dp = (Vector3::from(s.tool_pose.position) - p).norm();
        let dr = quat(s.tool_pose.orientation).angle_to(&goal.rotation);
        (dp, dr)
    };
    let s = run_until(&rec, 3000, |s| {
        let (dp, dr) = error(s);
        dp < 5e-4 && dr < 1e-3
    });
    let (dp, dr) = error(&s);
    println!("reached at State {} ({:.2} s): position error {dp:.2e} m, rotation error {dr:.2e} rad", s.seq, s.time);
}

#[test]
fn priority_one_holds_while_priority_two_acts_in_its_nullspace() {
    let hold = "id = \"hold\"\npriority = 1\ntype = \"pose\"\ngain = 5.0\n[subspace]\naxes = [0, 1, 2]\n[desired]\nbase = \"initial\"\n".to_owned();
    let target: Vec<f64> = Q0.iter().zip([0.5, 0.0, 0.5, 0.0, 0.5, 0.0, 0.5]).map(|(a, b)| a + b).collect();
    let text = format!("id = \"joints\"\npriority = 2\ntype = \"joint_position\"\ngain = 1.0\n[desired]\nbase = {}\n", list(&target));
    let (_set, rec, _bus) = start("two-levels", &[("hold", hold), ("joints", text)]);
    let mut reference: Option<Vector3<f64>> = None;
    let mut worst = 0.0_f64;
    let mut first_error = None;
    let s = run_until(&rec, 1500, |s| {
        let pv = Vector3::from(s.tool_pose_virtual.position);
        if s.seq == 0 {
            reference = Some(pv);
        }
        if let Some(r) = reference {
            worst = worst.max((pv - r).norm());
        }
        let e = norm_diff(&s.q_v, &target);
        first_error.get_or_insert(e);
        s.seq >= 1500
    });
    let moved = max_diff(&s.q_v, &Q0);
    let err = norm_diff(&s.q_v, &target);
    println!(
        "after {:.1} s: tool position (at q_v) drifted at most {worst:.2e} m; joints moved {moved:.3} rad; priority-2 error {:.3} → {err:.3}",
        s.time,
        first_error.unwrap()
    );
    assert!(reference.is_some(), "State 0 not seen");
    assert!(worst < 1e-3, "priority 1 did not hold: {worst}");
    assert!(moved > 0.1, "priority 2 did not act: {moved}");
    assert!(err < 0.9 * first_error.unwrap(), "priority 2 made no progress");
}

#[test]
fn from_constraint_takes_sigma_d_from_the_estimators_direction() {
    let mut set = Set::start("from-constraint");
    let bus = set.client();
    let rec = Recorder::new(&bus);
    set.sim(&Q0, &["--lockstep"]);
    let root = env!("CARGO_MANIFEST_DIR");
    set.spawn("task-door", "task", &["--config", &format!("{root}/deploy/tasks/table6_door_force.toml")]);
    rec.wait_alive(&["door_force"], Duration::from_secs(30));
    // No combiner: the lockstep simulator repeats State 0 (q = q_v, at rest, so the model
    // wrench is 0) and the task answers every repeat. λ = Λ Sᵀ σ_d = 10 · 10 N · d.
    let constraints = bus.publisher::<strata_schemas::Constraint>(&bus.keys().constraint("door")).unwrap();
    let before = rec.until("a contribution", LONG, |_, ev| match ev {
        Ev::Contribution(id, c) if id == "door_force" => Some(c.clone()),
        _ => None,
    });
    assert!(before.lambda.iter().all(|v| v.abs() < 1e-2), "σ_d = 0 before any constraint: {:?}", before.lambda);
    let d = [0.0, 0.6, 0.8];
    let c = strata_schemas::Constraint {
        seq: 1,
        estimator_id: "door".into(),
        kind: strata_schemas::ConstraintKind::Prismatic,
        direction: d,
        confidence: 0.9,
        axis_point: [0.0; 3],
        axis_direction: [0.0; 3],
        radius: 0.0,
        flags: 0,
    };
    let after = rec.until("a contribution with the constraint", LONG, |_, ev| {
        constraints.put(&c).unwrap();
        match ev {
            Ev::Contribution(id, c) if id == "door_force" && c.lambda.iter().any(|v| v.abs() > 1.0) => Some(c.clone()),
            _ => None,
        }
    });
    println!("λ = {:?} for d = {d:?}", after.lambda);
    for (l, di) in after.lambda.iter().zip(d) {
        assert!((l - 100.0 * di).abs() < 1e-2, "{:?}", after.lambda);
    }
    assert_eq!((after.priority, after.a.rows, after.a.cols), (1, 3, 7));
}

#[test]
fn a_bad_task_file_exits_2_naming_file_line_and_key() {
    let mut set = Set::start("bad-file");
    let file = set.file("bad.toml", "id = \"t\"\npriority = 1\ntype = \"joint_position\"\ngain = -1\n[desired]\nbase = 0.0\n");
    // Syntax and types are checked before the network: no hardware needed for this one.
    let bad = set.file("syntax.toml", "id = \"t\"\npriority = \"high\"\n");
    let i = set.spawn("task-syntax", "task", &["--config", &bad]);
    assert_eq!(set.proc(i).wait_exit(Duration::from_secs(20)), Some(2));
    let log = set.procs[i].log_text();
    assert!(log.contains("syntax.toml:2: priority: expected an integer ≥ 1, found a string"), "{log}");
    // The rest needs the robot model.
    set.sim(&Q0, &["--lockstep"]);
    let j = set.spawn("task-bad", "task", &["--config", &file]);
    assert_eq!(set.proc(j).wait_exit(Duration::from_secs(30)), Some(2));
    let log = set.procs[j].log_text();
    assert!(log.contains("bad.toml:4: gain: -1 is not a positive number"), "{log}");
}

/// Realtime: a task stopped for 50 ms (SIGSTOP) finds ≈ 25 States queued when it resumes;
/// it answers the newest, skips the rest as a backlog (its stop line counts them), and the
/// set goes on.
#[test]
fn a_task_stopped_for_50_ms_skips_the_backlog_and_answers_the_newest_state() {
    let mut set = Set::start("backlog");
    let bus = set.client();
    let rec = Recorder::new(&bus);
    set.sim(&Q0, &[]);
    let text = format!("id = \"joints\"\npriority = 1\ntype = \"joint_position\"\ngain = 1.0\n[desired]\nbase = {}\n", list(&Q0));
    let file = set.file("joints.toml", &text);
    let task = set.spawn("task-joints", "task", &["--config", &file]);
    rec.wait_alive(&["joints"], Duration::from_secs(30));
    let combiner = set.spawn("combiner", "combiner", &[]);
    rec.until("the task in the stack", Duration::from_secs(60), |_, ev| matches!(ev, Ev::Status(s) if s.cycles > 500 && s.tasks.len() == 1).then_some(()));
    let mut behind = Vec::new();
    for _ in 0..3 {
        set.proc(task).signal("STOP");
        std::thread::sleep(Duration::from_millis(50));
        set.proc(task).signal("CONT");
        let resumed = std::time::Instant::now();
        // The first answer after the resume, against the newest State the test has seen.
        let mut newest = 0;
        let first = rec.until("an answer after SIGCONT", Duration::from_secs(10), |at, ev| match ev {
            Ev::State(s) => {
                newest = newest.max(s.seq);
                None
            }
            Ev::Contribution(_, c) if *at > resumed => Some(c.state_seq),
            _ => None,
        });
        behind.push(newest.saturating_sub(first));
        std::thread::sleep(Duration::from_millis(500));
    }
    println!("first answer after each resume: {behind:?} States behind the newest seen");
    rec.until("the task back in the stack", Duration::from_secs(20), |_, ev| matches!(ev, Ev::Status(s) if s.tasks.len() == 1).then_some(()));
    assert!(set.proc(combiner).running(), "the combiner stopped");
    assert_eq!(set.proc(task).terminate(Duration::from_secs(10)), Some(0), "task exit status on SIGTERM");
    let log = set.procs[task].log_text();
    let skipped: u64 = log
        .lines()
        .find_map(|l| {
            l.strip_prefix("strata task joints: stopped; ")?
                .strip_suffix(" States skipped as a backlog")?
                .parse()
                .ok()
        })
        .unwrap_or_else(|| panic!("no stop line with the count:\n{log}"));
    println!("{skipped} States skipped as a backlog");
    assert!(skipped >= 3, "{skipped} States skipped after three 50 ms stops:\n{log}");
    assert!(log.contains("skipped as a backlog; the stop line counts every skip"), "the first skip is logged:\n{log}");
    // Without the rule the first answer is to the oldest queued State, ≈ 25 behind.
    assert!(behind.iter().any(|b| *b <= 5), "the first answer after a resume was always ≥ 6 States old: {behind:?}");
}

/// The States of a lockstep run of `tasks` (id, file text) for seq 0..=`last`, the tasks
/// in one process each or, `colocated`, all in one `strata task` with a `--config` each.
fn lockstep_states(test: &str, tasks: &[(&str, &str)], colocated: bool, last: u64) -> Vec<State> {
    let mut set = Set::start(test);
    let bus = set.client();
    let rec = Recorder::new(&bus);
    set.sim(&Q0, &["--lockstep"]);
    let files: Vec<String> = tasks.iter().map(|(id, text)| set.file(&format!("{id}.toml"), text)).collect();
    if colocated {
        let mut args = Vec::new();
        for f in &files {
            args.extend(["--config", f.as_str()]);
        }
        set.spawn("tasks", "task", &args);
    } else {
        for ((id, _), f) in tasks.iter().zip(&files) {
            set.spawn(&format!("task-{id}"), "task", &["--config", f]);
        }
    }
    let ids: Vec<&str> = tasks.iter().map(|(id, _)| *id).collect();
    rec.wait_alive(&ids, Duration::from_secs(30));
    set.spawn("combiner", "combiner", &["--lockstep"]);
    let mut states: Vec<State> = Vec::new();
    rec.until("the last State", LONG, |_, ev| match ev {
        Ev::State(s) => {
            states.push(s.clone());
            (s.seq >= last).then_some(())
        }
        _ => None,
    });
    assert_eq!(set.procs.len(), if colocated { 3 } else { 2 + tasks.len() }, "processes of the set");
    for i in 0..set.procs.len() {
        assert!(set.proc(i).running(), "{} stopped", set.procs[i].name);
    }
    if colocated {
        let log = set.procs[1].log_text();
        assert!(log.contains(&format!("{} tasks co-located in this process", tasks.len())), "{log}");
    }
    states
}

/// Two levels of the hierarchy in one process (`--config` twice, one zenoh session) drive
/// the lockstep set through the same States, bit for bit, as the same tasks in a process
/// each: the combiner cannot tell them apart.
#[test]
fn co_located_tasks_give_the_states_of_a_process_each_bit_for_bit() {
    let hold = "id = \"hold\"\npriority = 1\ntype = \"pose\"\ngain = 5.0\n[subspace]\naxes = [0, 1, 2]\n[desired]\nbase = \"initial\"\n";
    let target: Vec<f64> = Q0.iter().zip([0.5, 0.0, 0.5, 0.0, 0.5, 0.0, 0.5]).map(|(a, b)| a + b).collect();
    let joints = format!("id = \"joints\"\npriority = 2\ntype = \"joint_position\"\ngain = 1.0\n[desired]\nbase = {}\n", list(&target));
    let tasks = [("hold", hold), ("joints", joints.as_str())];
    let last = 400;
    let apart = lockstep_states("apart", &tasks, false, last);
    let together = lockstep_states("together", &tasks, true, last);
    let by_seq = |states: &[State]| states.iter().map(|s| (s.seq, s.q_v.clone())).collect::<std::collections::BTreeMap<_, _>>();
    let (apart, together) = (by_seq(&apart), by_seq(&together));
    let common: Vec<u64> = apart.keys().filter(|seq| together.contains_key(seq)).copied().collect();
    assert!(common.len() > 300 && common.contains(&last), "States seen by both runs: {} of {}", common.len(), last + 1);
    for seq in &common {
        assert_eq!(apart[seq], together[seq], "q_v at State {seq}");
    }
    let moved = max_diff(&apart[&last], &Q0);
    println!("{} States compared, bit-identical; q_v moved {moved:.3} rad", common.len());
    assert!(moved > 0.05, "the tasks did not act: q_v moved {moved}");
}

/// `strata task` with several `--config` files refuses, before the network, what cannot
/// be co-located: an `--id` for all of them, two files of one id, a bad file (named); so
/// does `strata combiner` with the `--task`s it would run beside it.
#[test]
fn co_located_tasks_refuse_one_id_for_several_files_and_duplicate_ids() {
    let mut set = Set::start("colocate-refusals");
    let a = set.file("a.toml", "id = \"same\"\npriority = 1\ntype = \"joint_position\"\ngain = 1.0\n[desired]\nbase = \"initial\"\n");
    let b = set.file("b.toml", "id = \"same\"\npriority = 2\ntype = \"joint_position\"\ngain = 1.0\n[desired]\nbase = \"initial\"\n");
    let bad = set.file("bad.toml", "id = \"other\"\npriority = 0\n");
    let cases: [(&str, &str, Vec<&str>, String); 5] = [
        ("one-id", "task", vec!["--config", &a, "--config", &b, "--id", "x"], "--id names one task, and 2 --config files were given".to_owned()),
        ("same-id", "task", vec!["--config", &a, "--config", &b], format!("{a} and {b}: both are task 'same'")),
        ("bad-file", "task", vec!["--config", &a, "--config", &bad], "bad.toml:2: priority".to_owned()),
        ("hosted-same-id", "combiner", vec!["--task", &a, "--task", &b], format!("{a} and {b}: both are task 'same'")),
        ("hosted-bad-file", "combiner", vec!["--task", &bad], "bad.toml:2: priority".to_owned()),
    ];
    for (name, role, args, expected) in cases {
        let i = set.spawn(name, role, &args);
        assert_eq!(set.proc(i).wait_exit(Duration::from_secs(20)), Some(2), "{name}: {}", set.procs[i].log_text());
        let log = set.procs[i].log_text();
        assert!(log.contains(&expected), "{name}: expected «{expected}» in: {log}");
    }
}

/// Names of the threads of process `pid` (Linux: /proc/PID/task/*/comm).
fn thread_names(pid: u32) -> Vec<String> {
    let dir = std::fs::read_dir(format!("/proc/{pid}/task")).expect("/proc/PID/task");
    dir.filter_map(|t| std::fs::read_to_string(t.ok()?.path().join("comm")).ok())
        .map(|n| n.trim().to_owned())
        .collect()
}

/// Every strata process runs zenoh's runtime as Strata ships it for its role: a task in a
/// process of its own strata_bus::ZENOH_RUNTIME_ONE_THREAD (all of zenoh on the
/// application's worker: no `rx-`, `tx-`, `acc-` or `net-` threads), co-located tasks and
/// the hardware strata_bus::ZENOH_RUNTIME (no `rx-`, `acc-` or `net-`, a transmit thread);
/// a runtime a parent
/// strata process set is replaced by the role's own, one the environment names otherwise
/// wins.
#[test]
fn processes_run_the_shipped_zenoh_runtime_unless_the_environment_names_one() {
    let mut set = Set::start("zenoh-runtime");
    let bus = set.client();
    let rec = Recorder::new(&bus);
    let sim = set.sim(&Q0, &["--lockstep"]);
    let joints = |id: &str| format!("id = \"{id}\"\npriority = 1\ntype = \"joint_position\"\ngain = 1.0\n[desired]\nbase = \"initial\"\n");
    let file = set.file("joints.toml", &joints("joints"));
    let pair = [set.file("pair-a.toml", &joints("pair-a")), set.file("pair-b.toml", &joints("pair-b"))];
    // Each started with this test's own ZENOH_RUNTIME, if any, removed.
    let spawn = |name: &str, args: &[&str], env: &[(&str, &str)]| {
        let log = set.dir.join(format!("task-{name}.log"));
        let mut command = std::process::Command::new(common::strata_bin());
        command
            .args(["task", "--connect", &set.endpoint])
            .args(args)
            .env_remove("ZENOH_RUNTIME")
            .env_remove(strata_bus::ZENOH_RUNTIME_SET_BY_STRATA_ENV);
        command.envs(env.iter().copied());
        command.stdout(std::process::Stdio::null()).stderr(std::fs::File::create(&log).unwrap());
        common::Proc { child: command.spawn().expect("strata task"), name: format!("task-{name}"), log }
    };
    let two_rx = "(rx: (worker_threads: 2))";
    let one = |id: &'static str| ["--config", file.as_str(), "--id", id];
    let mut own = spawn("own", &one("own"), &[("ZENOH_RUNTIME", two_rx)]);
    let mut shipped = spawn("shipped", &one("shipped"), &[]);
    let mut inherited = spawn("inherited", &one("inherited"), &[("ZENOH_RUNTIME", two_rx), (strata_bus::ZENOH_RUNTIME_SET_BY_STRATA_ENV, two_rx)]);
    let mut pair_proc = spawn("pair", &["--config", &pair[0], "--config", &pair[1]], &[]);
    rec.wait_alive(&["own", "shipped", "inherited", "pair-a", "pair-b"], Duration::from_secs(30));
    let names = |p: &common::Proc| thread_names(p.pid());
    let (hardware, pair_threads, own_threads) = (thread_names(set.procs[sim].pid()), names(&pair_proc), names(&own));
    let one_thread = [("shipped", names(&shipped)), ("inherited", names(&inherited))];
    println!("{one_thread:?}\nco-located: {pair_threads:?}\nhardware: {hardware:?}\nown: {own_threads:?}");
    let count = |names: &[String], prefix: &str| names.iter().filter(|n| n.starts_with(prefix)).count();
    for (what, names) in &one_thread {
        let others: usize = ["rx-", "tx-", "acc-", "net-"].iter().map(|p| count(names, p)).sum();
        assert_eq!(others, 0, "{what}: {names:?}");
        assert!(count(names, "app-") >= 1, "{what}: {names:?}");
    }
    for (what, names) in [("co-located", &pair_threads), ("hardware", &hardware)] {
        let received_elsewhere: usize = ["rx-", "acc-", "net-"].iter().map(|p| count(names, p)).sum();
        assert_eq!(received_elsewhere, 0, "{what}: {names:?}");
        assert!(count(names, "tx-") >= 1 && count(names, "app-") >= 1, "{what}: {names:?}");
    }
    assert!(count(&own_threads, "rx-") >= 2, "{own_threads:?}");
    for p in [&mut own, &mut shipped, &mut inherited, &mut pair_proc] {
        assert!(p.running(), "{}", p.log_text());
    }
}
