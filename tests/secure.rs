//! Issue 13 on loopback: `strata certs`, `strata run --secure` and its access control at
//! every node that accepts links — the hardware's and the combiner's own ports of the mesh
//! too, which a peer can dial directly — and the refusal of plain TCP to other hosts.
//! Real processes, real zenoh TLS sessions; the intruder is the `hostile_peer` example.

mod common;

use common::{children, start_run, strata_bin, wait_or_kill};
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn dir(test: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("strata-secure-{}-{test}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn set(name: &str) -> String {
    root().join("deploy").join(name).display().to_string()
}

fn strata(args: &[&str]) -> std::process::Output {
    Command::new(strata_bin()).args(args).stdin(Stdio::null()).output().unwrap()
}

fn metrics(out: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap()
}

fn mode(p: &Path) -> u32 {
    std::fs::metadata(p).unwrap_or_else(|e| panic!("{}: {e}", p.display())).permissions().mode() & 0o777
}

/// `strata certs --set` makes a CA, one identity per component of the set (joinable ids
/// too), keys 0600, and the access control; a second run keeps every file; `--add` makes
/// one more from the same CA; bad requests exit 2 naming what is wrong.
#[test]
fn certs_for_a_set() {
    let d = dir("certs");
    let file = d.join("door.toml");
    std::fs::write(&file, format!("{}\n[security]\njoinable_tasks = [\"extra\"]\n", std::fs::read_to_string(set("door_opening.toml")).unwrap())).unwrap();
    let certs = d.join("certs");
    let out = strata(&["certs", "--set", file.to_str().unwrap(), "--out", certs.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("a new CA"), "{err}");
    let text = std::fs::read_to_string(&file).unwrap();
    let estimator = text
        .lines()
        .skip_while(|l| *l != "[estimator]")
        .find_map(|l| l.strip_prefix("id = \""))
        .map(|l| l.trim_end_matches('"').to_owned());
    let mut identities = vec!["router".to_owned(), "hardware".into(), "combiner".into(), "launcher".into(), "operator".into(), "task/extra".into()];
    if let Some(e) = estimator {
        identities.push(format!("estimator/{e}"));
    }
    for id in &identities {
        assert_eq!(mode(&certs.join(format!("{id}.key"))), 0o600, "{id}.key");
        assert!(certs.join(format!("{id}.crt")).is_file(), "{id}.crt");
    }
    assert_eq!(mode(&certs.join("ca.key")), 0o600);
    assert!(mode(&certs) & 0o077 == 0, "the directory is open to others: {:o}", mode(&certs));
    let acl = std::fs::read_to_string(certs.join("acl.json5")).unwrap();
    assert!(acl.contains("\"task/extra\"") && acl.contains("\"default_permission\": \"deny\""), "{acl}");
    let before: Vec<Vec<u8>> = identities.iter().map(|id| std::fs::read(certs.join(format!("{id}.crt"))).unwrap()).collect();
    let again = strata(&["certs", "--set", file.to_str().unwrap(), "--out", certs.to_str().unwrap()]);
    assert!(again.status.success());
    let after: Vec<Vec<u8>> = identities.iter().map(|id| std::fs::read(certs.join(format!("{id}.crt"))).unwrap()).collect();
    assert_eq!(before, after, "a second run changed certificates");
    let add = strata(&["certs", "--add", "task/later", "--out", certs.to_str().unwrap()]);
    assert!(add.status.success(), "{}", String::from_utf8_lossy(&add.stderr));
    assert_eq!(mode(&certs.join("task/later.key")), 0o600);
    for (args, expected) in [
        (vec!["certs", "--add", "task/a*b", "--out", certs.to_str().unwrap()], "--add: identity 'task/a*b'"),
        (vec!["certs", "--add", "robot", "--out", certs.to_str().unwrap()], "expected router, hardware"),
        (vec!["certs", "--add", "task/x", "--out", d.join("empty").to_str().unwrap()], "has no CA key"),
        (vec!["certs", "--out", certs.to_str().unwrap()], "required"),
    ] {
        let o = strata(&args);
        let e = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {e}");
        assert!(e.contains(expected), "{args:?}: {e}");
    }
}

/// A plain (tcp/) endpoint that is not loopback is refused before anything links, with a
/// message that says how to secure it; `--insecure` lets it through (to fail later,
/// here, for want of a router).
#[test]
fn plain_tcp_to_another_host_is_refused() {
    let d = dir("plain");
    let task = set("tasks/table2_joints.toml");
    let o = strata(&["task", "--connect", "tcp/192.0.2.1:7447", "--config", &task, "--model-timeout", "1"]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(e.contains("tcp/192.0.2.1:7447 is not on loopback") && e.contains("--certs") && e.contains("--insecure"), "{e}");
    let o = strata(&["router", "--listen", "tcp/0.0.0.0:0"]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "a router listening on every interface in the clear: {e}");
    // A secure session links over quic/ or tls/ only.
    let certs = d.join("certs");
    assert!(strata(&["certs", "--set", &set("surface_tracking.toml"), "--out", certs.to_str().unwrap()])
        .status
        .success());
    let o = strata(&["task", "--connect", "tcp/127.0.0.1:1", "--config", &task, "--certs", certs.to_str().unwrap()]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(e.contains("links over quic/ or tls/ only"), "{e}");
    // The set across hosts refuses to start in the clear without --insecure.
    let o = strata(&["run", &set("surface_tracking_hosts.toml"), "--host", "arm"]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(e.contains("--certs"), "{e}");
}

/// Lockstep is deterministic: the secure profile (mutual TLS on every link, access
/// control at every node) gives exactly the figures of the plain run, and so do the
/// set's tasks co-located in one process or in the combiner's, each with its own session
/// and certificate.
#[test]
fn a_secure_lockstep_run_gives_the_plain_figures() {
    let d = dir("lockstep");
    let (plain, secure, colocated, hosted) = (d.join("plain"), d.join("secure"), d.join("colocated"), d.join("hosted"));
    for (out, extra) in
        [(&plain, vec![]), (&secure, vec!["--secure"]), (&colocated, vec!["--secure", "--colocate-tasks"]), (&hosted, vec!["--secure", "--colocate-combiner"])]
    {
        let mut args = vec![
            set("surface_tracking.toml"),
            "--lockstep".into(),
            "--duration".into(),
            "3".into(),
            "--out".into(),
            out.display().to_string(),
            "--record".into(),
            "off".into(),
            "--no-plots".into(),
        ];
        args.extend(extra.into_iter().map(String::from));
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let mut run = start_run(&d, &args);
        let status = wait_or_kill(&mut run, Duration::from_secs(120)).expect("strata run did not finish");
        assert!(status.success(), "{}", std::fs::read_to_string(d.join("run.err")).unwrap_or_default());
    }
    let (a, b, c, h) = (metrics(&plain), metrics(&secure), metrics(&colocated), metrics(&hosted));
    for k in ["cycles", "force_rms_error_n", "force_max_n", "position_rms_error_m", "orientation_rms_error_rad", "tasks"] {
        assert_eq!(a[k], b[k], "{k}: plain {} vs secure {}", a[k], b[k]);
        assert_eq!(a[k], c[k], "{k}: plain {} vs secure co-located {}", a[k], c[k]);
        assert_eq!(a[k], h[k], "{k}: plain {} vs secure in the combiner's process {}", a[k], h[k]);
    }
    let log = std::fs::read_to_string(hosted.join("logs/combiner.log")).unwrap();
    assert!(log.contains("3 tasks co-located in this process (wrench_x, circle, joints_zero), each with its own session and certificate"), "{log}");
    assert!(!log.contains("cannot listen") && !log.contains("Address already in use"), "a task session took the combiner's port:\n{log}");
    let log = std::fs::read_to_string(hosted.join("logs/lwr-sim.log")).unwrap();
    assert!(!log.contains("access control refused"), "the hosted tasks' traffic was refused:\n{log}");
    let log = std::fs::read_to_string(colocated.join("logs/tasks.log")).unwrap();
    assert!(log.contains("3 tasks co-located in this process (wrench_x, circle, joints_zero), each with its own session and certificate"), "{log}");
    let log = std::fs::read_to_string(colocated.join("logs/lwr-sim.log")).unwrap();
    assert!(!log.contains("access control refused"), "the co-located tasks' traffic was refused:\n{log}");
    assert!(secure.join("certs/hardware.key").is_file());
    let log = std::fs::read_to_string(secure.join("logs/lwr-sim.log")).unwrap();
    assert!(!log.contains("access control refused"), "the set's own traffic was refused:\n{log}");
}

/// The hardware's own --listen port of a secure mesh run, dialled directly by a peer
/// with a task's certificate: the hardware's access control refuses its Commands and
/// States (none reaches anyone, none is applied), logs each refusal, and add-task /
/// remove-task asked by it get no answer. The same request as `operator` (what `strata
/// add-task --run DIR` presents) is served; an id the set does not name is refused.
#[test]
fn a_task_certificate_dialling_the_hardware_directly_gets_nothing_through() {
    let d = dir("direct");
    let file = d.join("set.toml");
    std::fs::write(
        &file,
        format!("{}\n[security]\nsecure = true\njoinable_tasks = [\"extra\"]\n", std::fs::read_to_string(set("surface_tracking.toml")).unwrap()),
    )
    .unwrap();
    let out = d.join("out");
    let mut run = start_run(&d, &[file.to_str().unwrap(), "--duration", "14", "--out", out.to_str().unwrap(), "--record", "off", "--no-plots"]);
    let deadline = Instant::now() + Duration::from_secs(60);
    let listen = loop {
        let hw = children(&out).into_iter().find(|(n, _)| n == "lwr-sim");
        let args = hw.and_then(|(_, pid)| std::fs::read(format!("/proc/{pid}/cmdline")).ok()).unwrap_or_default();
        let args: Vec<String> = args.split(|b| *b == 0).map(|a| String::from_utf8_lossy(a).into_owned()).collect();
        if let Some(i) = args.iter().position(|a| a == "--listen") {
            break args[i + 1].clone();
        }
        assert!(Instant::now() < deadline, "no hardware with --listen: {}", std::fs::read_to_string(d.join("run.err")).unwrap_or_default());
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(listen.starts_with("quic/"), "{listen}");
    let endpoint = std::fs::read_to_string(out.join("endpoint")).unwrap().trim().to_owned();
    let certs = out.join("certs");
    std::thread::sleep(Duration::from_secs(2));
    let hostile = common::example_bin("hostile_peer");
    let certs_s = certs.to_str().unwrap();
    let observer = peer_out(&hostile, &["--connect", &endpoint, "--certs", certs_s, "--identity", "launcher", "--seconds", "6", "--observe"]);
    let insider =
        peer_out(&hostile, &["--connect", &listen, "--certs", certs_s, "--identity", "task/joints_zero", "--seconds", "3", "--attack", "--victim", "circle"]);
    let insider = wait_json(insider);
    let seen = wait_json(observer);
    println!("insider: {insider}\nobserver: {seen}");
    assert_eq!(insider["link"], "ok", "{insider}");
    assert!(insider["sent_commands"].as_u64().unwrap() > 100, "{insider}");
    for k in ["forged_commands", "forged_states", "forged_state_answers", "forged_contributions"] {
        assert_eq!(seen[k], 0, "{k}: {seen}");
    }
    assert_eq!(seen["stale_applied"], 0, "{seen}");
    assert_eq!(insider["add_task"], "no reply", "{insider}");
    assert_eq!(insider["remove_task"], "no reply", "{insider}");
    let hw_log = std::fs::read_to_string(out.join("logs/lwr-sim.log")).unwrap();
    // (Its States and contributions go nowhere from here: the hardware subscribes to neither.)
    for (what, key) in [("put on", "strata/lwr/command"), ("liveliness token on", "strata/lwr/alive/combiner/"), ("query on", "strata/lwr/launch/add-task")] {
        assert!(
            hw_log.lines().any(|l| l.contains("access control refused") && l.contains(what) && l.contains(key)),
            "no refusal of {what} on {key} in the hardware's log:\n{hw_log}"
        );
    }
    // The operator may change the set; only ids the set names may join.
    let add = |id: &str| strata(&["add-task", &set("tasks/table2_joints.toml"), "--id", id, "--run", out.to_str().unwrap()]);
    let refused = add("stranger");
    let e = String::from_utf8_lossy(&refused.stderr);
    assert_ne!(refused.status.code(), Some(0), "{e}");
    assert!(e.contains("joinable_tasks"), "{e}");
    let added = add("extra");
    assert!(added.status.success(), "{}", String::from_utf8_lossy(&added.stderr));
    let status = wait_or_kill(&mut run, Duration::from_secs(60)).expect("strata run did not finish");
    let err = std::fs::read_to_string(d.join("run.err")).unwrap_or_default();
    assert!(status.success(), "{err}");
    let m = metrics(&out);
    assert!(m["tasks_added"].to_string().contains("extra"), "{m}");
}

/// `program ARGS…` with stdout captured.
fn peer_out(program: &Path, args: &[&str]) -> std::process::Child {
    Command::new(program).args(args).stdout(Stdio::piped()).stderr(Stdio::null()).spawn().unwrap()
}

fn wait_json(child: std::process::Child) -> serde_json::Value {
    let out = child.wait_with_output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    serde_json::from_str(text.trim()).unwrap_or_else(|e| panic!("{e}: {text}"))
}
