//! `strata run`: a short lockstep run of deploy/surface_tracking.toml, SIGTERM mid-run,
//! a broken deploy file, a crashing child. Every case checks that no child survives
//! (the launcher lists its children's pids in DIR/children.json).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

mod common;

use common::{assert_gone, children, start_run, wait_or_kill};

fn dir(test: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("strata-run-{}-{test}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn surface_tracking() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/surface_tracking.toml").display().to_string()
}

fn assert_no_orphans(out: &Path) {
    let kids = children(out);
    assert!(kids.len() >= 2, "children.json lists {kids:?}");
    assert_gone(&kids);
}

fn stderr_of(dir: &Path) -> String {
    std::fs::read_to_string(dir.join("run.err")).unwrap_or_default()
}

/// Waits until the set has started (all children listed and the progress shows time).
fn wait_started(dir: &Path, out: &Path, count: usize) {
    let deadline = Instant::now() + Duration::from_secs(60);
    while children(out).len() < count || !stderr_of(dir).contains("cycles") {
        assert!(Instant::now() < deadline, "set did not start:\n{}", stderr_of(dir));
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn short_lockstep_run_writes_metrics_and_leaves_nothing_behind() {
    let d = dir("short");
    let out = d.join("out");
    let mut run = start_run(&d, &[&surface_tracking(), "--lockstep", "--duration", "4", "--out", out.to_str().unwrap()]);
    let status = wait_or_kill(&mut run, Duration::from_secs(120)).expect("strata run did not finish");
    let err = stderr_of(&d);
    assert_eq!(status.code(), Some(0), "{err}");
    assert_no_orphans(&out);
    let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(m["scenario"], "surface_tracking");
    assert_eq!(m["completed"], true);
    assert_eq!(m["duration_s"], 4.0);
    assert!(m["cycles"].as_u64().unwrap() >= 1900, "{m}");
    assert_eq!(m["deadline_misses"], 0, "lockstep has no deadlines: {m}");
    assert!(m["rejected_inputs"].is_u64());
    assert_eq!(m["force_target_n"], 8.0);
    assert!(m["force_rms_error_n"].as_f64().unwrap().is_finite());
    assert!(m["force_mean_n"].as_f64().unwrap() > 0.5, "no contact force: {m}");
    for id in ["wrench_x", "circle", "joints_zero"] {
        assert!(m["tasks"][id]["rms_error_norm"].as_f64().unwrap().is_finite(), "{id}: {m}");
        // Every State up to the end has each task's error, the last ones included (the
        // combiner sends them with its Status; the launcher waits for them).
        assert_eq!(m["tasks"][id]["samples"], m["cycles"], "{id}: {m}");
    }
    for f in ["hardware.toml", "wrench_x.toml", "circle.toml", "joints_zero.toml"] {
        assert!(out.join("config").join(f).exists(), "{f}");
    }
    for f in ["router", "lwr-sim", "combiner", "task-wrench_x"] {
        assert!(out.join("logs").join(format!("{f}.log")).exists(), "{f}");
    }
    let _ = std::fs::remove_dir_all(&d);
}

/// The contact force at the run's end (`final_contact_force_n`) is the last Truth at or
/// before the duration, not whatever Truth came in while the set was being stopped: two
/// lockstep runs, which stop their sets after different overshoots, give the same bits.
#[test]
fn the_final_contact_force_is_the_runs_end_not_its_shutdowns() {
    let run = |name: &str| -> serde_json::Value {
        let d = dir(name);
        let out = d.join("out");
        let mut run = start_run(&d, &[&surface_tracking(), "--lockstep", "--duration", "1.5", "--record", "off", "--no-plots", "--out", out.to_str().unwrap()]);
        let status = wait_or_kill(&mut run, Duration::from_secs(120)).expect("strata run did not finish");
        assert_eq!(status.code(), Some(0), "{}", stderr_of(&d));
        let m = serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
        let _ = std::fs::remove_dir_all(&d);
        m
    };
    let (a, b) = (run("end-force-a"), run("end-force-b"));
    let (fa, fb) = (a["final_contact_force_n"].as_f64().unwrap(), b["final_contact_force_n"].as_f64().unwrap());
    assert!(fa > 0.5, "the tool presses on the plate at 1.5 s: {fa} N");
    assert_eq!(fa.to_bits(), fb.to_bits(), "final contact force {fa} N against {fb} N (simulated {} and {} s)", a["simulated_s"], b["simulated_s"]);
}

/// Lockstep gives the same figures in any process layout: a process per task, the tasks
/// in one process (`--colocate-tasks`), the tasks in the combiner's process
/// (`--colocate-combiner`). Only what depends on wall time may differ (as
/// tests/tools/compare_metrics.py ignores).
#[test]
fn a_lockstep_set_gives_the_same_metrics_in_every_process_layout() {
    let run = |name: &str, layout: &[&str]| -> serde_json::Value {
        let d = dir(name);
        let out = d.join("out");
        let mut args = vec![surface_tracking(), "--lockstep".into(), "--duration".into(), "1.5".into(), "--record".into(), "off".into(), "--no-plots".into()];
        args.extend(layout.iter().map(|a| a.to_string()));
        args.extend(["--out".to_owned(), out.to_str().unwrap().to_owned()]);
        let mut run = start_run(&d, &args.iter().map(String::as_str).collect::<Vec<_>>());
        let status = wait_or_kill(&mut run, Duration::from_secs(120)).expect("strata run did not finish");
        assert_eq!(status.code(), Some(0), "{}", stderr_of(&d));
        let names: Vec<String> = children(&out).into_iter().map(|(n, _)| n).collect();
        let mut m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
        for wall in ["wall_s", "file", "combiner_cycles", "recording", "simulated_s"] {
            m.as_object_mut().unwrap().remove(wall);
        }
        let _ = std::fs::remove_dir_all(&d);
        m["children"] = serde_json::json!(names.iter().filter(|n| n.starts_with("task") || *n == "combiner").collect::<Vec<_>>());
        m
    };
    let mut apart = run("layout-apart", &[]);
    let mut tasks = run("layout-tasks", &["--colocate-tasks"]);
    let mut hosted = run("layout-hosted", &["--colocate-combiner"]);
    assert_eq!(apart["children"], serde_json::json!(["task-wrench_x", "task-circle", "task-joints_zero", "combiner"]));
    assert_eq!(tasks["children"], serde_json::json!(["tasks", "combiner"]));
    assert_eq!(hosted["children"], serde_json::json!(["combiner"]));
    for m in [&mut apart, &mut tasks, &mut hosted] {
        m.as_object_mut().unwrap().remove("children");
    }
    assert!(apart["tasks"]["circle"]["samples"].as_u64().unwrap() >= 700, "{apart}");
    assert_eq!(tasks, apart, "--colocate-tasks changed the figures");
    assert_eq!(hosted, apart, "--colocate-combiner changed the figures");
}

#[test]
fn sigterm_mid_run_stops_everything_with_status_130() {
    let d = dir("sigterm");
    let out = d.join("out");
    let mut run = start_run(&d, &[&surface_tracking(), "--lockstep", "--duration", "1000", "--out", out.to_str().unwrap()]);
    wait_started(&d, &out, 6);
    std::thread::sleep(Duration::from_secs(1));
    Command::new("kill").args(["-TERM", &run.id().to_string()]).status().unwrap();
    let status = wait_or_kill(&mut run, Duration::from_secs(20)).expect("strata run did not stop on SIGTERM");
    assert_eq!(status.code(), Some(130), "{}", stderr_of(&d));
    assert_no_orphans(&out);
    let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(m["completed"], false);
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn broken_task_fails_before_starting_anything() {
    let d = dir("broken");
    let text = std::fs::read_to_string(surface_tracking()).unwrap();
    let line = text.lines().position(|l| l.starts_with("priority = 3")).unwrap() + 1;
    let bad = text.replace("priority = 3", "priority = \"third\"");
    let file = d.join("broken.toml");
    std::fs::write(&file, bad).unwrap();
    let out = d.join("out");
    let mut run = start_run(&d, &[file.to_str().unwrap(), "--lockstep", "--out", out.to_str().unwrap()]);
    let status = wait_or_kill(&mut run, Duration::from_secs(20)).expect("strata run hung on a broken file");
    let err = stderr_of(&d);
    assert_eq!(status.code(), Some(2), "{err}");
    assert!(err.contains(&format!("broken.toml:{line}: task.joints_zero.priority:")), "{err}");
    assert!(!out.exists(), "something was started or written: {err}");
    // An error only the robot model shows (axis 9 of a 6-D pose) is also caught up front.
    let line = text.lines().position(|l| l.starts_with("axes = [1, 2, 4, 5]")).unwrap() + 1;
    std::fs::write(&file, text.replace("axes = [1, 2, 4, 5]", "axes = [1, 2, 4, 9]")).unwrap();
    let mut run = start_run(&d, &[file.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    let status = wait_or_kill(&mut run, Duration::from_secs(20)).expect("strata run hung on a broken file");
    let err = stderr_of(&d);
    assert_eq!(status.code(), Some(2), "{err}");
    assert!(err.contains(&format!("broken.toml:{line}: task.circle.subspace.axes:")), "{err}");
    assert!(!out.exists(), "something was started or written: {err}");
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn crashing_child_is_named_and_fails_the_run() {
    let d = dir("crash");
    let out = d.join("out");
    let mut run = start_run(&d, &[&surface_tracking(), "--lockstep", "--duration", "1000", "--out", out.to_str().unwrap()]);
    wait_started(&d, &out, 6);
    let (_, sim) = children(&out).into_iter().find(|(n, _)| n == "lwr-sim").unwrap();
    Command::new("kill").args(["-9", &sim.to_string()]).status().unwrap();
    let status = wait_or_kill(&mut run, Duration::from_secs(30)).expect("strata run did not notice the crash");
    let err = stderr_of(&d);
    assert_eq!(status.code(), Some(1), "{err}");
    assert!(err.contains("lwr-sim (pid") && err.contains("exited on its own"), "{err}");
    assert_no_orphans(&out);
    let _ = std::fs::remove_dir_all(&d);
}

/// `robot = NAME` reaches the launcher's session and every child: the run completes and
/// every recorded topic is under `strata/NAME/`.
#[test]
fn another_robot_name_reaches_every_key_expression() {
    let d = dir("arm2");
    let out = d.join("out");
    let o = out.to_str().unwrap();
    let mut run = start_run(&d, &[&surface_tracking(), "--lockstep", "--duration", "1", "--set", "robot=arm2", "--no-plots", "--out", o]);
    let status = wait_or_kill(&mut run, Duration::from_secs(120)).expect("strata run did not finish");
    let err = stderr_of(&d);
    assert_eq!(status.code(), Some(0), "{err}");
    assert_no_orphans(&out);
    let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    assert!(m["cycles"].as_u64().unwrap() > 0, "{m}");
    let topics: Vec<&String> = m["recording"]["topics"].as_object().expect("recording.topics").keys().collect();
    assert!(topics.iter().any(|t| *t == "strata/arm2/state"), "{topics:?}");
    // Every channel of bus samples is the robot's; the channels derived from them for
    // Foxglove (README, "3D in Foxglove") carry no robot name.
    const DERIVED: [&str; 5] = ["/joint_states", "/robot", "/robot_description", "/scene", "/tf"];
    for t in &topics {
        assert!(t.starts_with("strata/arm2/") || t.starts_with("json/strata/arm2/") || DERIVED.contains(&t.as_str()), "{t} is not the robot's: {topics:?}");
        assert!(!t.contains("strata/lwr/"), "{t}");
    }
    for t in DERIVED {
        assert!(topics.iter().any(|x| *x == t), "{t} missing: {topics:?}");
    }
    assert_eq!(std::fs::read_to_string(out.join("robot")).unwrap().trim(), "arm2");
    let sim_log = std::fs::read_to_string(out.join("logs/lwr-sim.log")).unwrap_or_default();
    assert!(!sim_log.contains("panicked"), "{sim_log}");
    let _ = std::fs::remove_dir_all(&d);
}

/// A copy of surface_tracking whose `[hardware]` names a URDF, in `d`.
fn with_urdf(d: &Path, urdf: &str) -> PathBuf {
    let text = std::fs::read_to_string(surface_tracking()).unwrap();
    assert!(text.contains("\n[hardware]\n"), "surface_tracking.toml has a [hardware] line");
    let file = d.join("set.toml");
    std::fs::write(&file, text.replacen("\n[hardware]\n", &format!("\n[hardware]\nurdf = \"{urdf}\"\n"), 1)).unwrap();
    file
}

/// `[hardware] urdf` relative to the deploy file: the run finds it, and the cut-out
/// hardware config names it by its absolute path (it lives in DIR/config/).
#[test]
fn a_relative_urdf_is_found_beside_the_deploy_file() {
    let d = dir("urdf");
    std::fs::create_dir_all(d.join("arms")).unwrap();
    let bundled = Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/robots/kuka_lwr4.urdf");
    std::fs::copy(&bundled, d.join("arms/copy.urdf")).unwrap();
    let file = with_urdf(&d, "arms/copy.urdf");
    let out = d.join("out");
    let mut run = start_run(&d, &[file.to_str().unwrap(), "--lockstep", "--duration", "0.5", "--record", "off", "--no-plots", "--out", out.to_str().unwrap()]);
    let status = wait_or_kill(&mut run, Duration::from_secs(120)).expect("strata run did not finish");
    let err = stderr_of(&d);
    assert_eq!(status.code(), Some(0), "{err}");
    assert_no_orphans(&out);
    let hw = std::fs::read_to_string(out.join("config/hardware.toml")).unwrap();
    let absolute = std::fs::canonicalize(d.join("arms/copy.urdf")).unwrap();
    assert!(hw.starts_with(&format!("urdf = \"{}\"\n", absolute.display())), "{hw}");
    let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    assert!(m["cycles"].as_u64().unwrap() > 0, "{m}");
    let _ = std::fs::remove_dir_all(&d);
}

/// A `[hardware] urdf` that does not exist: status 2, naming the deploy file, its line and
/// the path, before anything starts.
#[test]
fn a_missing_urdf_fails_before_starting_anything() {
    let d = dir("nourdf");
    let file = with_urdf(&d, "arms/missing.urdf");
    let line = std::fs::read_to_string(&file).unwrap().lines().position(|l| l.starts_with("urdf =")).unwrap() + 1;
    let out = d.join("out");
    let mut run = start_run(&d, &[file.to_str().unwrap(), "--lockstep", "--out", out.to_str().unwrap()]);
    let status = wait_or_kill(&mut run, Duration::from_secs(20)).expect("strata run hung on a missing URDF");
    let err = stderr_of(&d);
    assert_eq!(status.code(), Some(2), "{err}");
    assert!(err.contains(&format!("set.toml:{line}: hardware.urdf:")), "{err}");
    assert!(err.contains("arms/missing.urdf"), "{err}");
    assert!(!out.exists(), "something was started or written: {err}");
    let _ = std::fs::remove_dir_all(&d);
}

/// Every value a component would refuse at its start stops `strata run` with status 2
/// before anything starts (no child, nothing written), naming the file's line — or the
/// `--set` that gave the value — and the dotted key.
#[test]
fn values_a_component_would_refuse_fail_before_starting_anything() {
    let d = dir("refusable");
    let out = d.join("out");
    let refused = |file: &str, sets: &[&str]| {
        let mut args = vec![file, "--lockstep", "--out", out.to_str().unwrap()];
        for s in sets {
            args.extend(["--set", s]);
        }
        let started = Instant::now();
        let mut run = start_run(&d, &args);
        let status = wait_or_kill(&mut run, Duration::from_secs(20)).expect("strata run hung on a refusable value");
        let err = stderr_of(&d);
        assert_eq!(status.code(), Some(2), "{sets:?}: {err}");
        assert!(!out.exists(), "{sets:?}: something was started or written: {err}");
        assert!(started.elapsed() < Duration::from_secs(10), "{sets:?}: took {:?}", started.elapsed());
        err
    };
    let set = surface_tracking();
    #[rustfmt::skip]
    let cases = [
        ("hardware.q0=[0.0, 0.0, 0.0, 1.5, 0.0, 0.6, 3.1]", "hardware.q0: entry 6: 3.1 is outside the limits"),
        ("hardware.q0=[0.0, 0.0, 0.0, 1.5, 0.0, 0.6]", "hardware.q0: has 6 entries, the robot 7 joints"),
        ("hardware.controller.stiffness=[400, 400, -400, 400, 400, 400, 400]", "hardware.controller.stiffness: entry 2: -400"),
        ("hardware.controller.rate_hz=0", "hardware.controller.rate_hz: must be a positive number"),
        ("hardware.max_step_rad=-0.5", "hardware.max_step_rad: must be a positive number"),
        ("hardware.watchdog=-1", "hardware.watchdog: expected a whole number ≥ 0, found -1"),
        ("hardware.max_lag=-1", "hardware.max_lag: expected a whole number ≥ 0, found -1"),
        ("hardware.max_qdot_v=0", "hardware.max_qdot_v: 0 is not a positive finite bound"),
        ("hardware.max_qddot_v=[1, 2]", "hardware.max_qddot_v: needs 1 or 7 values"),
        ("hardware.scene.stiffness_n_per_m=-1", "hardware.scene.stiffness_n_per_m: must be positive"),
        ("combiner.status_hz=5", "combiner.status_hz: 5 is below 10"),
        ("combiner.damping=-1.0", "combiner.damping: -1 is not a non-negative number"),
        ("task.circle.gain=-1", "task.circle.gain: -1 is not a positive number"),
    ];
    for (kv, reason) in cases {
        let err = refused(&set, &[kv]);
        assert!(err.contains(&format!("surface_tracking.toml: --set {kv}: {reason}")), "{kv}: {err}");
    }
    // In the file: its line. A task without its type: the line of its [[task]] header.
    let text = std::fs::read_to_string(&set).unwrap();
    let file = d.join("bad.toml");
    let line_of = |t: &str, needle: &str| t.lines().position(|l| l.starts_with(needle)).unwrap() + 1;
    let bad = text.replace("q0 = [0.0894, -0.6835, -0.0033, 1.4887, 0.1528, 0.6067, 0.0]", "q0 = [0.0894, -0.6835, -0.0033, 1.4887, 0.1528, 0.6067]");
    std::fs::write(&file, &bad).unwrap();
    let err = refused(file.to_str().unwrap(), &[]);
    assert!(err.contains(&format!("bad.toml:{}: hardware.q0: has 6 entries", line_of(&bad, "q0 ="))), "{err}");
    let bad = text.replace("type = \"pose\"\n", "");
    std::fs::write(&file, &bad).unwrap();
    let header = bad.lines().enumerate().filter(|(_, l)| l.starts_with("[[task]]")).nth(1).unwrap().0 + 1;
    let err = refused(file.to_str().unwrap(), &[]);
    assert!(err.contains(&format!("bad.toml:{header}: task.circle.type: missing (required)")), "{err}");
    // Co-located tasks run on one host: a set placed on several is refused, by name.
    let mut run = start_run(&d, &[&common::repo("deploy/surface_tracking_hosts.toml"), "--colocate-tasks", "--out", out.to_str().unwrap()]);
    let status = wait_or_kill(&mut run, Duration::from_secs(20)).expect("strata run hung on --colocate-tasks");
    let err = stderr_of(&d);
    assert_eq!(status.code(), Some(2), "{err}");
    assert!(err.contains("--colocate-tasks: ") && err.contains("surface_tracking_hosts.toml places its components on several hosts ([placement])"), "{err}");
    assert!(!out.exists(), "something was started or written: {err}");
    let _ = std::fs::remove_dir_all(&d);
}

/// A hardware that refuses every Command (here: a legal but tiny `max_step_rad`, so that
/// every real step is too large) never ends a run by itself: in lockstep it waits for an
/// acceptable Command, in realtime it holds. The launcher ends the run within 2 s of the
/// first refused Command, status 1, quoting the hardware's refusal.
#[test]
fn a_hardware_that_refuses_every_command_ends_the_run_with_status_1() {
    for mode in ["--lockstep", "--realtime"] {
        let d = dir(&format!("refusing{mode}"));
        let out = d.join("out");
        let mut args = vec![surface_tracking(), "--duration".into(), "1000".into(), "--out".into(), out.display().to_string()];
        args.extend(["--set".into(), "hardware.max_step_rad=1e-12".into(), "--no-plots".into()]);
        if mode == "--lockstep" {
            args.push(mode.into());
        }
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let mut run = start_run(&d, &args);
        let status = wait_or_kill(&mut run, Duration::from_secs(60)).expect("strata run did not end on a refusing hardware");
        let err = stderr_of(&d);
        assert_eq!(status.code(), Some(1), "{mode}: {err}");
        assert!(err.contains("failed: the hardware refused every Command for 2.0 s: refused a command ("), "{mode}: {err}");
        assert!(err.contains("beyond max_step_rad"), "{mode}: {err}");
        assert_no_orphans(&out);
        let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
        assert_eq!(m["completed"], false, "{mode}: {m}");
        let _ = std::fs::remove_dir_all(&d);
    }
}
