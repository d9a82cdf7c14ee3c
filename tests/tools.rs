//! The tools around `strata run`: the MCAP recording and the PNG plots it writes,
//! `strata add-task` / `strata remove-task` on a running set, and the shell scripts in
//! deploy/scripts/. Every case checks that no process is left behind.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

mod common;

use common::{alive, assert_gone, children, start_run, wait_or_kill};

fn dir(test: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("strata-tools-{}-{test}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn repo(p: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p).display().to_string()
}

fn strata() -> Command {
    Command::new(env!("CARGO_BIN_EXE_strata"))
}

fn stderr_of(dir: &Path) -> String {
    std::fs::read_to_string(dir.join("run.err")).unwrap_or_default()
}

fn metrics(out: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap()
}

/// Width, height and the number of distinct colours of a PNG.
fn png_facts(path: &Path) -> (u32, u32, usize) {
    let decoder = png::Decoder::new(std::fs::File::open(path).unwrap());
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    let px = info.color_type.samples();
    let mut colours = std::collections::HashSet::new();
    for p in buf[..info.buffer_size()].chunks(px) {
        colours.insert(p.to_vec());
    }
    (info.width, info.height, colours.len())
}

#[test]
fn run_writes_an_mcap_recording_and_png_plots() {
    let d = dir("record");
    let out = d.join("out");
    let mut run = start_run(&d, &[&repo("deploy/surface_tracking.toml"), "--lockstep", "--duration", "3", "--out", out.to_str().unwrap()]);
    let status = wait_or_kill(&mut run, Duration::from_secs(120)).expect("strata run did not finish");
    assert_eq!(status.code(), Some(0), "{}", stderr_of(&d));
    assert_gone(&children(&out));
    let m = metrics(&out);
    let cycles = m["cycles"].as_u64().unwrap();
    assert_eq!(m["recording"]["dropped"], 0, "{m}");

    // Read back with the mcap crate: channels, encodings, counts.
    let bytes = std::fs::read(out.join("recording.mcap")).unwrap();
    let mut per_topic: BTreeMap<String, u64> = BTreeMap::new();
    let mut encodings: BTreeMap<String, String> = BTreeMap::new();
    let (mut last_seq, mut last_time) = (None::<u64>, 0.0);
    let mut json_seqs = Vec::new();
    for msg in mcap::MessageStream::new(&bytes).unwrap() {
        let msg = msg.unwrap();
        let topic = msg.channel.topic.clone();
        *per_topic.entry(topic.clone()).or_default() += 1;
        encodings.insert(topic.clone(), msg.channel.message_encoding.clone());
        if topic == "strata/lwr/state" {
            // Independent of the recorder: the raw bytes decode with the wire codec.
            let st = strata_schemas::decode::<strata_schemas::State>(&msg.data).expect("raw State decodes");
            assert!(last_seq.is_none_or(|s| st.seq >= s), "states out of order");
            last_seq = Some(st.seq);
            last_time = st.time;
        }
        if topic == "strata/lwr/model" {
            let model = strata_schemas::decode::<strata_schemas::Model>(&msg.data).expect("raw Model decodes");
            assert_eq!((model.joint_names.len(), model.stiffness.len(), model.damping.len()), (7, 7, 7), "{model:?}");
            assert!(model.urdf.contains("<robot"), "the Model carries the URDF");
        }
        if topic == "json/strata/lwr/state" {
            let v: serde_json::Value = serde_json::from_slice(&msg.data).expect("JSON State parses");
            json_seqs.push(v["seq"].as_u64().unwrap());
        }
    }
    for topic in [
        "strata/lwr/state",
        "strata/lwr/command",
        "strata/lwr/truth",
        "strata/lwr/status",
        "strata/lwr/tasks/wrench_x",
        "strata/lwr/tasks/circle",
        "strata/lwr/tasks/joints_zero",
    ] {
        assert!(per_topic.get(topic).is_some_and(|n| *n > 0), "{topic} missing: {per_topic:?}");
        assert_eq!(encodings[topic], "strata-bincode");
        let json = format!("json/{topic}");
        assert_eq!(per_topic.get(&json), per_topic.get(topic), "{json}: every message also as JSON");
        assert_eq!(encodings[&json], "json");
    }
    // The Model once, though it is a queryable and not published.
    assert_eq!((per_topic.get("strata/lwr/model"), per_topic.get("json/strata/lwr/model")), (Some(&1), Some(&1)), "{per_topic:?}");
    let states = per_topic["strata/lwr/state"];
    // One State per tick; the lockstep hardware may repeat a State while it waits, and
    // the recording goes on until the set is stopped.
    assert!(states >= cycles && states <= cycles + cycles / 20 + 50, "{states} States recorded, {cycles} cycles");
    assert!(last_time >= 3.0 - 1e-6, "last recorded State at {last_time} s");
    assert_eq!(json_seqs.len() as u64, states);
    // `messages` counts the bus's samples: their raw channels (the JSON copies and the
    // derived ROS 2 and scene channels are not samples of their own).
    assert_eq!(m["recording"]["messages"].as_u64().unwrap(), per_topic.iter().filter(|(t, _)| t.starts_with("strata/")).map(|(_, n)| n).sum::<u64>());
    for derived in ["/tf", "/joint_states", "/robot_description", "/scene", "/robot"] {
        assert!(m["recording"]["topics"][derived].as_u64().is_some_and(|n| n > 0), "{derived} not in metrics.json's recording.topics");
    }

    // Plots: real PNGs of the stated size with lines and text (many colours).
    let plots: Vec<String> = m["plots"].as_array().unwrap().iter().map(|p| p.as_str().unwrap().to_owned()).collect();
    for name in ["force.png", "task_errors.png", "qdot_v.png", "joints.png"] {
        assert!(plots.contains(&name.to_owned()), "{name} not in {plots:?}");
        let (w, h, colours) = png_facts(&out.join(name));
        assert_eq!(w, 1200, "{name}");
        assert!(h >= 350, "{name}: {h}");
        assert!(colours > 20, "{name} looks blank: {colours} colours");
    }
    let (_, h, _) = png_facts(&out.join("joints.png"));
    assert_eq!(h, 7 * 220, "one panel per joint");
    let _ = std::fs::remove_dir_all(&d);
}

/// Waits until the progress line shows `tasks N` (the launcher's liveliness view).
fn wait_tasks(d: &Path, n: usize, from: usize) -> usize {
    let deadline = Instant::now() + Duration::from_secs(60);
    let needle = format!("tasks {n} ");
    loop {
        let err = stderr_of(d);
        if let Some(i) = err[from.min(err.len())..].find(&needle) {
            return from + i + needle.len();
        }
        assert!(Instant::now() < deadline, "never saw '{needle}':\n{err}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn tool(args: &[&str]) -> (Option<i32>, String) {
    let o = strata().args(args).output().unwrap();
    (o.status.code(), String::from_utf8_lossy(&o.stderr).into_owned() + &String::from_utf8_lossy(&o.stdout))
}

/// Checks that the set still runs, stops it with SIGTERM (status 130, no child left) and
/// returns its metrics.
fn interrupt_running_set(run: &mut Child, d: &Path, out: &Path) -> serde_json::Value {
    assert!(run.try_wait().unwrap().is_none(), "the set stopped:\n{}", stderr_of(d));
    Command::new("kill").args(["-TERM", &run.id().to_string()]).status().unwrap();
    let status = wait_or_kill(run, Duration::from_secs(30)).expect("strata run did not stop");
    assert_eq!(status.code(), Some(130), "{}", stderr_of(d));
    assert_gone(&children(out));
    metrics(out)
}

#[test]
fn add_task_and_remove_task_change_a_running_lockstep_set() {
    let d = dir("addremove");
    let out = d.join("out");
    let o = out.to_str().unwrap();
    let mut run = start_run(&d, &[&repo("deploy/surface_tracking.toml"), "--lockstep", "--duration", "1000", "--record", "off", "--no-plots", "--out", o]);
    let at = wait_tasks(&d, 3, 0);
    let joints = repo("deploy/tasks/table2_joints.toml");
    let (code, text) = tool(&["add-task", &joints, "--id", "extra", "--run", o]);
    assert_eq!(code, Some(0), "{text}");
    assert!(text.contains("started task extra"), "{text}");
    let at = wait_tasks(&d, 4, at);
    // The same id twice is refused.
    let (code, text) = tool(&["add-task", &joints, "--id", "extra", "--run", o]);
    assert_eq!(code, Some(2), "{text}");
    let extra = children(&out).into_iter().find(|(n, _)| n == "task-extra").expect("task-extra in children.json");
    let (code, text) = tool(&["remove-task", "extra", "--run", o]);
    assert_eq!(code, Some(0), "{text}");
    wait_tasks(&d, 3, at);
    assert!(!alive(extra.1), "task-extra still runs after remove-task");
    let (code, text) = tool(&["remove-task", "extra", "--run", o]);
    assert_eq!(code, Some(2), "unknown id: {text}");
    let m = interrupt_running_set(&mut run, &d, &out);
    assert_eq!(m["tasks_added"], serde_json::json!(["extra"]));
    assert_eq!(m["tasks_removed"], serde_json::json!(["extra"]));
    assert!(m["tasks"]["extra"]["samples"].as_u64().unwrap() > 0, "the added task never contributed: {m}");
    let _ = std::fs::remove_dir_all(&d);
}

/// A set whose three tasks share a process (`flag`; the process `host`), each still seen
/// and metered as its own; `add-task` starts a process of its own, which `remove-task`
/// stops; a co-located task cannot be removed alone and says why (`why`).
fn a_co_located_set_adds_and_removes_its_own_tasks(test: &str, flag: &str, host: &str, why: &str) {
    let d = dir(test);
    let out = d.join("out");
    let o = out.to_str().unwrap();
    let mut run =
        start_run(&d, &[&repo("deploy/surface_tracking.toml"), flag, "--lockstep", "--duration", "1000", "--record", "off", "--no-plots", "--out", o]);
    let at = wait_tasks(&d, 3, 0);
    let names: Vec<String> = children(&out).into_iter().map(|(n, _)| n).collect();
    assert!(names.contains(&host.to_owned()) && !names.iter().any(|n| n.starts_with("task-")), "children: {names:?}");
    assert_eq!(names.iter().any(|n| n == "tasks"), host == "tasks", "a process of the tasks' own: {names:?}");
    let (code, text) = tool(&["add-task", &repo("deploy/tasks/table2_joints.toml"), "--id", "extra", "--run", o]);
    assert_eq!(code, Some(0), "{text}");
    let at = wait_tasks(&d, 4, at);
    assert!(children(&out).iter().any(|(n, _)| n == "task-extra"), "no process of its own for the added task");
    let (code, text) = tool(&["remove-task", "circle", "--run", o]);
    assert_eq!(code, Some(2), "{text}");
    assert!(text.contains(why), "{text}");
    let (code, text) = tool(&["remove-task", "extra", "--run", o]);
    assert_eq!(code, Some(0), "{text}");
    wait_tasks(&d, 3, at);
    let m = interrupt_running_set(&mut run, &d, &out);
    for id in ["wrench_x", "circle", "joints_zero", "extra"] {
        assert!(m["tasks"][id]["samples"].as_u64().unwrap_or(0) > 0, "{id} never contributed: {m}");
    }
    assert_eq!(m["tasks_removed"], serde_json::json!(["extra"]));
    let _ = std::fs::remove_dir_all(&d);
}

/// `strata run --colocate-tasks`: the tasks in one process of their own, `tasks`.
#[test]
fn a_co_located_set_adds_and_removes_its_own_tasks_and_refuses_a_co_located_one() {
    a_co_located_set_adds_and_removes_its_own_tasks("colocated", "--colocate-tasks", "tasks", "task 'circle' runs co-located with the set's other tasks");
}

/// `strata run --colocate-combiner`: the tasks in the combiner's process.
#[test]
fn a_set_in_the_combiners_process_adds_and_removes_its_own_tasks_and_refuses_a_hosted_one() {
    a_co_located_set_adds_and_removes_its_own_tasks("hosted", "--colocate-combiner", "combiner", "task 'circle' runs in the combiner's process");
}

#[test]
fn add_task_reports_bad_files_and_a_missing_set() {
    let d = dir("addbad");
    let text = std::fs::read_to_string(repo("deploy/tasks/table2_joints.toml")).unwrap();
    let line = text.lines().position(|l| l.starts_with("gain")).unwrap() + 1;
    let bad = d.join("bad.toml");
    std::fs::write(&bad, text.replace("gain = 0.6", "gain = \"strong\"")).unwrap();
    let (code, err) = tool(&["add-task", bad.to_str().unwrap(), "--connect", "tcp/127.0.0.1:9"]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains(&format!("bad.toml:{line}: gain")), "{err}");
    // A good file but no set: a free port nobody listens on.
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let (code, err) = tool(&["add-task", &repo("deploy/tasks/table2_joints.toml"), "--connect", &format!("tcp/127.0.0.1:{port}")]);
    assert_eq!(code, Some(1), "{err}");
    let (code, err) = tool(&["remove-task", "x", "--run", d.join("nothing").to_str().unwrap()]);
    assert_eq!(code, Some(1), "{err}");
    let _ = std::fs::remove_dir_all(&d);
}

fn free_endpoint() -> String {
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    format!("tcp/127.0.0.1:{port}")
}

fn script_pids(logs: &Path) -> Vec<(String, u32)> {
    let text = std::fs::read_to_string(logs.join("pids")).unwrap_or_default();
    text.lines()
        .filter_map(|l| l.split_once(' '))
        .map(|(n, p)| (n.to_owned(), p.trim().parse().unwrap()))
        .collect()
}

fn script(logs: &Path, args: &[&str]) -> Child {
    Command::new("bash")
        .arg(repo("deploy/scripts/surface_tracking.sh"))
        .args(args)
        .args(["--endpoint", &free_endpoint(), "--logs", logs.to_str().unwrap()])
        .env("STRATA", env!("CARGO_BIN_EXE_strata"))
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(logs.with_extension("err")).unwrap())
        .spawn()
        .unwrap()
}

#[test]
fn shell_script_runs_the_set_by_hand_and_cleans_up() {
    let d = dir("script");
    // To its duration: the combiner commanded every tick, every component is gone.
    let logs = d.join("logs");
    std::fs::create_dir_all(&logs).unwrap();
    let mut sh = script(&logs, &["--lockstep", "--duration", "2"]);
    let status = wait_or_kill(&mut sh, Duration::from_secs(90)).expect("script did not finish");
    let err = std::fs::read_to_string(logs.with_extension("err")).unwrap();
    assert_eq!(status.code(), Some(0), "{err}");
    let pids = script_pids(&logs);
    let names: Vec<&str> = pids.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, ["router", "lwr-sim", "task-wrench_x", "task-circle", "task-joints_zero", "combiner"]);
    assert_gone(&pids);
    let combiner = std::fs::read_to_string(logs.join("combiner.log")).unwrap();
    let cycles: u64 = combiner
        .split("stopped after ")
        .nth(1)
        .and_then(|s| s.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("{combiner}"));
    assert!(cycles >= 990, "{cycles} cycles in 2 s at 500 Hz");

    // SIGTERM to the script mid-run: the trap stops every child.
    let logs = d.join("logs2");
    std::fs::create_dir_all(&logs).unwrap();
    let mut sh = script(&logs, &["--lockstep"]);
    let deadline = Instant::now() + Duration::from_secs(60);
    while !std::fs::read_to_string(logs.join("combiner.log")).unwrap_or_default().contains("joined") {
        assert!(Instant::now() < deadline, "set did not start");
        std::thread::sleep(Duration::from_millis(100));
    }
    Command::new("kill").args(["-TERM", &sh.id().to_string()]).status().unwrap();
    let status = wait_or_kill(&mut sh, Duration::from_secs(20)).expect("script did not stop on SIGTERM");
    assert_eq!(status.code(), Some(130));
    assert_gone(&script_pids(&logs));
    let _ = std::fs::remove_dir_all(&d);
}

/// `strata experiment FIG --values … --duration S` and its JSON table (x, metric).
fn experiment(fig: &str, values: &str, duration: &str, key: &str) -> Vec<(f64, f64)> {
    let d = dir(fig);
    let o = strata()
        .args(["experiment", fig, "--values", values, "--duration", duration, "--out", d.to_str().unwrap()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(0), "{err}");
    let rows: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d.join(format!("{fig}.json"))).unwrap()).unwrap();
    let x_key = if fig == "fig3" { "stiffness_nm_per_rad" } else { "circle_frequency_hz" };
    let table: Vec<(f64, f64)> = rows
        .as_array()
        .unwrap()
        .iter()
        .map(|r| (r[x_key].as_f64().unwrap(), r[key].as_f64().unwrap_or_else(|| panic!("{key}: {r}"))))
        .collect();
    // The CSV says the same, and the figure exists.
    let csv = std::fs::read_to_string(d.join(format!("{fig}.csv"))).unwrap();
    assert_eq!(csv.lines().count(), table.len() + 1, "{csv}");
    let (w, _, colours) = png_facts(&d.join(format!("{fig}.png")));
    assert!(w == 1200 && colours > 20);
    for (x, _) in &table {
        let runs = std::fs::read_dir(d.join(fig)).unwrap().count();
        assert_eq!(runs, table.len(), "one run directory per point ({x})");
    }
    let _ = std::fs::remove_dir_all(&d);
    table
}

#[test]
fn fig3_position_error_falls_as_the_joint_stiffness_grows() {
    let t = experiment("fig3", "100,400,1600", "6", "position_rms_error_m");
    assert_eq!(t.iter().map(|p| p.0).collect::<Vec<_>>(), [100.0, 400.0, 1600.0]);
    for w in t.windows(2) {
        assert!(w[1].1 < w[0].1, "position RMS error does not fall with K: {t:?}");
    }
}

#[test]
fn fig4_position_error_grows_with_the_execution_speed() {
    let t = experiment("fig4", "0.05,0.2,0.4", "6", "position_rms_error_m");
    for w in t.windows(2) {
        assert!(w[1].1 > w[0].1, "position RMS error does not grow with speed: {t:?}");
    }
}

#[test]
fn set_overrides_reach_the_run_and_bad_ones_name_the_key() {
    let d = dir("set");
    let out = d.join("out");
    let o = strata()
        .args([
            "run",
            &repo("deploy/surface_tracking.toml"),
            "--lockstep",
            "--duration",
            "0.5",
            "--record",
            "off",
            "--no-plots",
            "--out",
            out.to_str().unwrap(),
        ])
        .args(["--set", "hardware.controller.stiffness=[800, 800, 800, 800, 800, 800, 800]", "--set", "task.circle.gain=5.0"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", String::from_utf8_lossy(&o.stderr));
    let hw = std::fs::read_to_string(out.join("config/hardware.toml")).unwrap();
    assert!(hw.contains("stiffness = [800, 800, 800, 800, 800, 800, 800]"), "{hw}");
    let circle = std::fs::read_to_string(out.join("config/circle.toml")).unwrap();
    assert!(circle.contains("gain = 5.0"), "{circle}");
    assert_eq!(metrics(&out)["overrides"].as_array().unwrap().len(), 2);
    assert_gone(&children(&out));
    let o = strata()
        .args(["run", &repo("deploy/surface_tracking.toml"), "--out", d.join("bad").to_str().unwrap(), "--set", "task.circle.gain=\"fast\""])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("surface_tracking.toml: --set task.circle.gain=\"fast\": task.circle.gain:"), "{err}");
    let o = strata()
        .args(["run", &repo("deploy/surface_tracking.toml"), "--out", d.join("bad").to_str().unwrap(), "--set", "task.nosuch.gain=1"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("task.nosuch"));
    assert!(!d.join("bad").exists());
    let _ = std::fs::remove_dir_all(&d);
}

/// Needs `python3` with the `mcap` package on PATH (tests/run_all.sh installs
/// tests/tools/requirements.txt into .venv and puts it first); fails, rather than skips,
/// without it.
#[test]
fn the_recording_opens_with_the_python_mcap_reader() {
    let d = dir("pymcap");
    let out = d.join("out");
    let mut run = start_run(&d, &[&repo("deploy/surface_tracking.toml"), "--lockstep", "--duration", "1", "--no-plots", "--out", out.to_str().unwrap()]);
    let status = wait_or_kill(&mut run, Duration::from_secs(90)).expect("strata run did not finish");
    assert_eq!(status.code(), Some(0), "{}", stderr_of(&d));
    let o = Command::new("python3")
        .arg(repo("tests/tools/read_mcap.py"))
        .arg(out.join("recording.mcap"))
        .output()
        .expect("python3");
    assert!(o.status.success(), "python3 with the mcap package (pip install -r tests/tools/requirements.txt): {}", String::from_utf8_lossy(&o.stderr));
    let py: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let m = metrics(&out);
    // The Python reader sees what the launcher says it wrote.
    for (topic, n) in m["recording"]["topics"].as_object().unwrap() {
        assert_eq!(&py["topics"][topic], n, "{topic}");
    }
    let total: u64 = m["recording"]["topics"].as_object().unwrap().values().map(|n| n.as_u64().unwrap()).sum();
    assert_eq!(py["statistics_messages"].as_u64(), Some(total));
    assert_eq!(py["encodings"]["strata/lwr/state"], "strata-bincode");
    assert_eq!(py["encodings"]["json/strata/lwr/state"], "json");
    assert!(py["last_state"]["time"].as_f64().unwrap() >= 1.0 - 1e-6, "{py}");
    assert_eq!(py["metadata"]["strata"]["scenario"], "surface_tracking");
    assert_gone(&children(&out));
    let _ = std::fs::remove_dir_all(&d);
}
