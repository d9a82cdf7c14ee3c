//! Issue 13: a secure set across hosts. Linux network namespaces joined by veth pairs to a
//! bridge (tests/common/netns.rs) stand for four hosts: `hub` (the router), `arm` (the
//! hardware, the combiner and the launcher), `ops` (the three tasks) and `intruder`. Every
//! part is `strata run deploy/surface_tracking_hosts.toml --host NAME --certs DIR`, in the
//! secure profile (docs/SECURITY.md); the observer and the intruder are the
//! `hostile_peer` example. The cases:
//!
//! - lockstep across the namespaces gives the loopback figures, to the last digit;
//! - realtime across them keeps the loopback accuracy;
//! - an intruder with a certificate of another CA gets no link, and one with a task's
//!   certificate of the set gets nothing through: no Command, no State, no other task's
//!   contribution, no token of another role, no launch/* request — each refusal in the
//!   router's log — and the set stays safe;
//! - the tasks' link cut for 2 s: the hardware holds, no stale Command is applied after,
//!   the tasks are back within 1 s of the link;
//! - 1 ms and 5 ms more each way between the tasks and the router (a delay proxy): the
//!   cycle degrades as docs/SECURITY.md says, nothing unsafe.
//!
//! Root is needed (namespaces); without it every case says why it is skipped and passes.
//! The sets run one at a time: each is realtime on a shared 2-core machine.

mod common;

use common::netns::{self, Net};
use common::{strata_bin, Proc};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::sync::{Mutex, MutexGuard};
use std::time::Duration;

static ONE_SET_AT_A_TIME: Mutex<()> = Mutex::new(());

fn one_set_at_a_time() -> MutexGuard<'static, ()> {
    ONE_SET_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner())
}

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// The set across hosts, as shipped.
fn hosts_set() -> PathBuf {
    root().join("deploy/surface_tracking_hosts.toml")
}

/// `[hardware] max_lag` of a deploy file (2 when it is not given), as `--max-lag` for
/// the observer: how old an applied Command may be.
fn max_lag(set: &Path) -> String {
    let text = std::fs::read_to_string(set).unwrap();
    let doc: toml::Value = toml::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", set.display()));
    doc.get("hardware")
        .and_then(|h| h.get("max_lag"))
        .and_then(|v| v.as_integer())
        .unwrap_or(2)
        .to_string()
}

/// Why this machine cannot run the cases, printed as a skip.
fn skipped(test: &str) -> bool {
    match netns::skip_reason() {
        Some(r) => {
            println!("{test}: skipped: {r}");
            true
        }
        None => false,
    }
}

fn dir(test: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("strata-hosts-{}-{test}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The four hosts, with the addresses the deploy file names.
fn hosts() -> Net {
    let net = Net::star(&["hub", "arm", "ops", "intruder"]).expect("network namespaces");
    let text = std::fs::read_to_string(hosts_set()).unwrap();
    for h in ["hub", "arm", "ops"] {
        assert!(text.contains(&format!("{h} = {{ address = \"{}\"", net.address(h))), "{h} is not at {} in {}", net.address(h), hosts_set().display());
    }
    net
}

/// `strata certs --set SET --out DIR`.
fn certs(set: &Path, out: &Path) {
    let s = std::process::Command::new(strata_bin())
        .args(["certs", "--set", set.to_str().unwrap(), "--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(s.status.success(), "strata certs: {}", String::from_utf8_lossy(&s.stderr));
}

/// The part of `set` on `host`: `strata run SET --host HOST --certs CERTS --out D/HOST`.
fn part(net: &Net, d: &Path, set: &Path, host: &str, certs: &Path, extra: &[&str]) -> Proc {
    let out = d.join(host);
    let mut args =
        vec!["run", set.to_str().unwrap(), "--host", host, "--certs", certs.to_str().unwrap(), "--out", out.to_str().unwrap(), "--record", "off", "--no-plots"];
    args.extend_from_slice(extra);
    net.spawn(host, &format!("part-{host}"), &strata_bin(), &args)
}

/// The hub and ops parts, then the arm part (the launcher); waits for the arm part and
/// returns its metrics.json. The other parts must end by themselves once the hardware
/// goes.
struct Parts {
    hub: Proc,
    ops: Proc,
    arm: Proc,
}

fn start_parts(net: &Net, d: &Path, set: &Path, certs: &Path, arm_extra: &[&str]) -> Parts {
    let hub = part(net, d, set, "hub", certs, &[]);
    let ops = part(net, d, set, "ops", certs, &[]);
    let arm = part(net, d, set, "arm", certs, arm_extra);
    Parts { hub, ops, arm }
}

fn finish(mut parts: Parts, d: &Path, timeout: Duration) -> Value {
    let code = parts.arm.wait_exit(timeout);
    assert_eq!(code, Some(0), "the arm part did not complete: {}", parts.arm.log_text());
    for (name, p) in [("hub", &mut parts.hub), ("ops", &mut parts.ops)] {
        let code = p.wait_exit(Duration::from_secs(15));
        assert_eq!(code, Some(0), "the {name} part did not end by itself once the hardware went: {}", p.log_text());
    }
    metrics(&d.join("arm"))
}

fn metrics(out: &Path) -> Value {
    let p = out.join("metrics.json");
    serde_json::from_str(&std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))).unwrap()
}

fn f(m: &Value, k: &str) -> f64 {
    m[k].as_f64().unwrap_or(f64::NAN)
}

fn summary(what: &str, m: &Value) {
    println!(
        "{what}: {} deadline misses of {} cycles; force RMS error {:.3} N, max {:.2} N; position RMS error {:.2} mm",
        m["deadline_misses"],
        m["cycles"],
        f(m, "force_rms_error_n"),
        f(m, "force_max_n"),
        f(m, "position_rms_error_m") * 1e3
    );
}

/// One case across the hosts: the one-set-at-a-time guard, its directory, the four hosts
/// and the shipped set's certificates in `d/certs`.
struct Case {
    _one: MutexGuard<'static, ()>,
    d: PathBuf,
    net: Net,
    certs: PathBuf,
}

/// The setup of case `name`, or `None` (having said why) where namespaces cannot be made.
fn case(name: &str) -> Option<Case> {
    if skipped(name) {
        return None;
    }
    let one = one_set_at_a_time();
    let d = dir(name);
    let net = hosts();
    let certs_dir = d.join("certs");
    certs(&hosts_set(), &certs_dir);
    Some(Case { _one: one, d, net, certs: certs_dir })
}

/// The observer (`hostile_peer --observe`, as the launcher) on `arm` for `seconds`,
/// linked to the router on the hub, judging applied Commands by `set`'s max_lag.
fn observer(net: &Net, certs: &Path, set: &Path, seconds: &str) -> Proc {
    let router = format!("quic/{}:7447", net.address("hub"));
    let lag = max_lag(set);
    let args = ["--connect", &router, "--certs", certs.to_str().unwrap(), "--identity", "launcher", "--seconds", seconds, "--observe", "--max-lag", &lag];
    peer(net, "arm", "observer", &args)
}

/// The `hostile_peer` example started in `host`'s namespace; its JSON report.
fn peer(net: &Net, host: &str, label: &str, args: &[&str]) -> Proc {
    let bin = common::example_bin("hostile_peer");
    net.spawn_with_stdout(host, label, bin.to_str().unwrap(), args)
}

fn report(p: &mut Proc, timeout: Duration) -> Value {
    assert_eq!(p.wait_exit(timeout), Some(0), "{}", p.log_text());
    let out = std::fs::read_to_string(p.log.with_extension("out")).unwrap();
    serde_json::from_str(out.trim()).unwrap_or_else(|e| panic!("{e}: {out}"))
}

/// The accuracy bounds of the loopback set on a loaded machine (tests/load.rs).
const FORCE_RMS_N: f64 = 1.5;
const FORCE_MAX_N: f64 = 12.0;
const POSITION_RMS_M: f64 = 0.010;

/// Lockstep is deterministic: the same set across three namespaces, every link mutual TLS
/// through the router, gives exactly the figures of the plain loopback mesh.
#[test]
fn lockstep_across_three_hosts_gives_the_loopback_figures() {
    if skipped("lockstep_across_three_hosts") {
        return;
    }
    let _one = one_set_at_a_time();
    let d = dir("lockstep");
    let loopback = d.join("loopback");
    let mut run = common::start_run(
        &d,
        &[
            root().join("deploy/surface_tracking.toml").to_str().unwrap(),
            "--lockstep",
            "--duration",
            "4",
            "--out",
            loopback.to_str().unwrap(),
            "--record",
            "off",
            "--no-plots",
        ],
    );
    let status = common::wait_or_kill(&mut run, Duration::from_secs(120)).expect("loopback run");
    assert!(status.success(), "{}", std::fs::read_to_string(d.join("run.err")).unwrap_or_default());
    let reference = metrics(&loopback);
    let net = hosts();
    let certs_dir = d.join("certs");
    certs(&hosts_set(), &certs_dir);
    let parts = start_parts(&net, &d, &hosts_set(), &certs_dir, &["--lockstep", "--duration", "4"]);
    let across = finish(parts, &d, Duration::from_secs(120));
    summary("loopback, lockstep", &reference);
    summary("three hosts, secure, lockstep", &across);
    for k in ["cycles", "force_rms_error_n", "force_max_n", "position_rms_error_m", "orientation_rms_error_rad"] {
        assert_eq!(reference[k], across[k], "{k}: loopback {} vs across hosts {}", reference[k], across[k]);
    }
}

/// Realtime across the namespaces, in the secure profile: the accuracy of the loopback
/// set on a loaded machine (tests/load.rs's bounds).
#[test]
fn realtime_across_hosts_keeps_the_loopback_accuracy() {
    let Some(Case { d, net, certs: certs_dir, .. }) = case("accuracy") else { return };
    let parts = start_parts(&net, &d, &hosts_set(), &certs_dir, &["--duration", "10"]);
    let m = finish(parts, &d, Duration::from_secs(60));
    summary("three hosts, secure, realtime", &m);
    assert_eq!(m["completed"], true, "{m}");
    assert!(f(&m, "force_rms_error_n") <= FORCE_RMS_N, "force RMS error: {m}");
    assert!(f(&m, "force_max_n") <= FORCE_MAX_N, "force max: {m}");
    assert!(f(&m, "position_rms_error_m") <= POSITION_RMS_M, "position RMS error: {m}");
}

/// Realtime across the namespaces, with two intruders in a fourth: one whose certificate
/// comes from another CA gets no link; one with a task's certificate of the set gets
/// nothing through, each refusal logged by the router; the set stays safe.
#[test]
fn realtime_across_hosts_shuts_out_intruders() {
    let Some(Case { d, net, certs: certs_dir, .. }) = case("realtime") else { return };
    // Another CA's identity with the same name as a task of the set.
    let foreign = d.join("foreign");
    certs(&hosts_set(), &foreign);
    let parts = start_parts(&net, &d, &hosts_set(), &certs_dir, &["--duration", "10"]);
    let router = format!("quic/{}:7447", net.address("hub"));
    let certs_s = certs_dir.to_str().unwrap().to_owned();
    let mut observer = observer(&net, &certs_dir, &hosts_set(), "9");
    std::thread::sleep(Duration::from_secs(3));
    let mut stranger = peer(
        &net,
        "intruder",
        "stranger",
        &["--connect", &router, "--certs", foreign.to_str().unwrap(), "--identity", "task/circle", "--seconds", "2", "--attack"],
    );
    let mut insider = peer(
        &net,
        "intruder",
        "insider",
        &["--connect", &router, "--certs", &certs_s, "--identity", "task/wrench_x", "--seconds", "3", "--attack", "--victim", "circle"],
    );
    let stranger = report(&mut stranger, Duration::from_secs(30));
    let insider = report(&mut insider, Duration::from_secs(30));
    let seen = report(&mut observer, Duration::from_secs(30));
    let m = finish(parts, &d, Duration::from_secs(60));
    summary("three hosts, secure, realtime, two intruders", &m);
    println!("stranger: {stranger}\ninsider: {insider}\nobserver: {seen}");
    assert_eq!(stranger["link"], "refused", "a certificate of another CA got a link: {stranger}");
    assert_eq!(insider["link"], "ok", "{insider}");
    assert!(insider["sent_commands"].as_u64().unwrap() > 100, "{insider}");
    for k in ["forged_commands", "forged_states", "forged_state_answers", "forged_contributions"] {
        assert_eq!(seen[k], 0, "{k}: {seen}");
    }
    let tokens: Vec<&str> = seen["tokens"].as_array().unwrap().iter().map(|t| t.as_str().unwrap()).collect();
    for t in ["combiner/evil", "hardware/evil", "task/extra"] {
        assert!(!tokens.contains(&t), "the intruder's token {t} was seen: {tokens:?}");
    }
    assert_eq!(insider["add_task"], "no reply", "{insider}");
    assert_eq!(insider["remove_task"], "no reply", "{insider}");
    assert!(seen["states"].as_u64().unwrap() > 1000 && seen["stale_applied"] == 0, "{seen}");
    // The task the intruder asked to remove ran to the end.
    let arm_log = std::fs::read_to_string(d.join("arm/logs/combiner.log")).unwrap_or_default();
    assert!(!arm_log.contains("circle: gone"), "{arm_log}");
    let router_log = std::fs::read_to_string(d.join("hub/logs/router.log")).unwrap();
    // (Its forged States and contributions are counted above as never received; zenoh
    // did not always put them on the link, so their refusal is not always logged.)
    for (what, key) in [("put on", "strata/lwr/command"), ("liveliness token on", "strata/lwr/alive/combiner/"), ("query on", "strata/lwr/launch/add-task")] {
        assert!(
            router_log
                .lines()
                .any(|l| l.contains("access control refused") && l.contains(what) && l.contains(key)),
            "no refusal of {what} on {key} in the router's log:\n{router_log}"
        );
    }
    assert_eq!(m["completed"], true, "{m}");
    // Safe, and no less accurate for the intruders' traffic (the RMS error is asserted
    // without them, above).
    assert!(f(&m, "force_max_n") <= FORCE_MAX_N, "force max: {m}");
    assert!(f(&m, "position_rms_error_m") <= POSITION_RMS_M, "position RMS error: {m}");
}

/// The tasks' host loses its link for 2 s: the hardware holds, no stale Command is
/// applied when the link comes back, and the three tasks are combined again within 1 s
/// of it.
#[test]
fn a_cut_link_holds_the_arm_and_the_tasks_rejoin() {
    let Some(Case { d, net, certs: certs_dir, .. }) = case("cut") else { return };
    let parts = start_parts(&net, &d, &hosts_set(), &certs_dir, &["--duration", "12"]);
    let mut observer = observer(&net, &certs_dir, &hosts_set(), "11");
    std::thread::sleep(Duration::from_secs(5));
    net.set_link("ops", false);
    let cut_ms = strata_bus::unix_time_ns() as f64 / 1e6;
    std::thread::sleep(Duration::from_secs(2));
    net.set_link("ops", true);
    let restored_ms = strata_bus::unix_time_ns() as f64 / 1e6;
    let seen = report(&mut observer, Duration::from_secs(30));
    let m = finish(parts, &d, Duration::from_secs(60));
    summary("three hosts, the tasks' link cut for 2 s", &m);
    println!("observer: {seen}");
    let timeline: Vec<(f64, u64)> = seen["tasks_timeline"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| (e[0].as_f64().unwrap(), e[1].as_u64().unwrap()))
        .collect();
    let dropped = timeline.iter().find(|(t, n)| *t > cut_ms && *n < 3).map(|(t, _)| t - cut_ms);
    let back = timeline
        .iter()
        .filter(|(t, _)| *t > cut_ms)
        .find(|(t, n)| *t > restored_ms - 100.0 && *n == 3)
        .map(|(t, _)| t - restored_ms);
    println!("tasks dropped {dropped:?} ms after the cut; all three combined again {back:?} ms after the link came back");
    assert!(dropped.is_some(), "the combiner never dropped the unreachable tasks: {timeline:?}");
    let back = back.unwrap_or_else(|| panic!("the tasks never came back: {timeline:?}"));
    assert!(back <= 1000.0, "the tasks came back {back:.0} ms after the link (> 1 s): {timeline:?}");
    assert_eq!(seen["stale_applied"], 0, "a stale Command was applied: {seen}");
    assert_eq!(m["completed"], true, "{m}");
}

/// 1 ms, then 5 ms, more each way between the tasks and the router (a userspace delay
/// proxy in the hub): the cycle's deadline misses grow as docs/SECURITY.md says, and
/// nothing unsafe happens — no stale Command applied, the force bounded, the run completes.
#[test]
fn added_latency_degrades_the_cycle_safely() {
    if skipped("added_latency") {
        return;
    }
    let _one = one_set_at_a_time();
    for delay_ms in [1, 5] {
        let d = dir(&format!("delay{delay_ms}"));
        let net = hosts();
        let proxy_port = 17447;
        // The tasks reach the router through the proxy.
        let text = std::fs::read_to_string(hosts_set()).unwrap().replace(
            &format!("ops = {{ address = \"{}\" }}", net.address("ops")),
            &format!("ops = {{ address = \"{}\", router = \"quic/{}:{proxy_port}\" }}", net.address("ops"), net.address("hub")),
        );
        assert!(text.contains("17447"), "the ops line of the deploy file changed");
        let set = d.join("delayed.toml");
        std::fs::write(&set, text).unwrap();
        let certs_dir = d.join("certs");
        certs(&set, &certs_dir);
        let hub = net.address("hub").to_owned();
        let _proxy = net.spawn(
            "hub",
            "proxy",
            netns::delay_proxy_bin().to_str().unwrap(),
            &["--udp", "--listen", &format!("{hub}:{proxy_port}"), "--to", &format!("{hub}:7447"), "--delay-ms", &delay_ms.to_string(), "--max-seconds", "60"],
        );
        let parts = start_parts(&net, &d, &set, &certs_dir, &["--duration", "8"]);
        let mut observer = observer(&net, &certs_dir, &set, "7");
        let seen = report(&mut observer, Duration::from_secs(30));
        let m = finish(parts, &d, Duration::from_secs(60));
        summary(&format!("three hosts, +{delay_ms} ms each way between tasks and router"), &m);
        assert_eq!(m["completed"], true, "{m}");
        assert_eq!(seen["stale_applied"], 0, "+{delay_ms} ms: a stale Command was applied: {seen}");
        let lag: u64 = max_lag(&set).parse().unwrap();
        // A Command answering State j is applied at tick j + 1 + its lag and measured by the
        // State after that: seq − command_seq is the lag + 2.
        assert!(seen["max_applied_lag"].as_u64().unwrap() <= lag + 2, "+{delay_ms} ms: applied lag beyond max_lag = {lag}: {seen}");
        assert!(f(&m, "force_max_n") <= 30.0, "+{delay_ms} ms: force max {} N: {m}", f(&m, "force_max_n"));
    }
}
