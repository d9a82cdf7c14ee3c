//! Issue 12, the hostile peer: a test client publishes what a broken or hostile peer would —
//! contributions for a State 2^62 ticks ahead, for ids without a token, a 12.8 MB one, a
//! thousand made-up ids, a Command for State 1 after a stall, a forged stream of creeping
//! Commands, garbage replies to the Model query — against live realtime sets of real
//! processes (real zenoh, real rapier), and checks what docs/ARCHITECTURE.md §7 promises: the
//! real tasks keep control, the set point never moves faster than the joints' velocity
//! limits, Status and logs stay bounded, and nothing exits.
//!
//! Every set is `strata run deploy/surface_tracking.toml` in realtime (case 7, which must
//! answer the Model query before the tasks start, starts the processes one by one). The sets
//! run one at a time: each is a realtime set on a machine that may be shared, and two at
//! once would only measure each other. Every failure message names its case and numbers;
//! the cases of one set are all checked (and the run's end too) before the test fails.
//!
//! Cases 6 (a bounded Status, rate-limited refusal logs) and 7 (`wait_for_model` skipping
//! Model replies that do not decode) check work that lands beside this test.

mod common;

use common::{alive, children, start_run, wait_or_kill, Set};
use std::path::{Path, PathBuf};
use std::process::Child;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};
use strata_bus::{Bus, BusOptions, Publisher, Subscription};
use strata_schemas::{decode, encode, Command, Contribution, Matrix, Model, State, Status};

/// The LWR-IV's joints.
const N: usize = 7;
/// The tick of surface_tracking (500 Hz).
const DT: f64 = 0.002;
/// The tasks of surface_tracking.
const TASKS: [&str; 3] = ["wrench_x", "circle", "joints_zero"];
/// The combiner's default `max_age`.
const MAX_AGE: u32 = 25;
/// The hardware's default `max_lag`.
const MAX_LAG: u64 = 2;

static ONE_SET_AT_A_TIME: Mutex<()> = Mutex::new(());

fn one_set_at_a_time() -> MutexGuard<'static, ()> {
    lock(&ONE_SET_AT_A_TIME)
}

/// A lock, also after a failed test panicked while holding it.
fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn sleep_ms(ms: u64) {
    std::thread::sleep(Duration::from_millis(ms));
}

/// A valid one-row contribution (A = e_0ᵀ, λ = 0).
fn one_row(id: &str, priority: u32, state_seq: u64) -> Contribution {
    let a = Matrix::from_row_major(1, N as u32, vec![1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]).unwrap();
    Contribution { task_id: id.into(), priority, state_seq, a, lambda: vec![0.0], error_norm: 0.0 }
}

fn listed(s: &Status, id: &str) -> bool {
    s.tasks.iter().any(|t| t.task_id == id)
}

/// The Rejection of task `id` whose reason starts with `prefix`.
fn rejection<'s>(s: &'s Status, id: &str, prefix: &str) -> Option<&'s strata_schemas::Rejection> {
    s.rejected.iter().find(|r| r.task_id == id && r.reason.starts_with(prefix))
}

/// The Status in `statuses` that lack one of the real tasks, described.
fn lacking_a_task(statuses: &[StatusSeen]) -> Vec<String> {
    statuses
        .iter()
        .filter(|s| !TASKS.iter().all(|t| listed(&s.status, t)))
        .map(|s| format!("Status {}: {:?}", s.status.seq, ids(&s.status)))
        .collect()
}

/// Fails when more than a tenth of `statuses` lack a real task. (A realtime set on a loaded
/// machine loses a task for a few cycles now and then without any help: tests/combiner.rs
/// asks 80 %.)
fn assert_tasks_kept(case: &str, statuses: &[StatusSeen]) {
    let lacking = lacking_a_task(statuses);
    assert!(
        lacking.len() * 10 <= statuses.len(),
        "{case}: {} of {} Status lack a real task, e.g. {}",
        lacking.len(),
        statuses.len(),
        lacking.iter().take(3).cloned().collect::<Vec<_>>().join("; ")
    );
}

fn ids(s: &Status) -> Vec<&str> {
    s.tasks.iter().map(|t| t.task_id.as_str()).collect()
}

fn file_len(p: &Path) -> u64 {
    std::fs::metadata(p).map_or(0, |m| m.len())
}

/// One State as the observer saw it.
#[derive(Debug, Clone)]
struct Seen {
    at: Instant,
    seq: u64,
    time: f64,
    command_seq: u64,
    q_v: Vec<f64>,
    flags: u32,
    /// The external force along base x (the surface's normal), N.
    force_x: f64,
}

/// One Status and the size of its payload.
#[derive(Debug, Clone)]
struct StatusSeen {
    at: Instant,
    bytes: usize,
    status: Status,
}

/// Every State and Status on the bus, with their arrival times.
struct Observer {
    states: Arc<Mutex<Vec<Seen>>>,
    statuses: Arc<Mutex<Vec<StatusSeen>>>,
    _subs: Vec<Subscription>,
}

impl Observer {
    fn new(bus: &Bus) -> Observer {
        let states: Arc<Mutex<Vec<Seen>>> = Arc::default();
        let statuses: Arc<Mutex<Vec<StatusSeen>>> = Arc::default();
        let s = states.clone();
        let state_sub = bus
            .subscribe::<State, _>(&bus.keys().state(), move |r| {
                if let Ok(m) = r.message {
                    let seen =
                        Seen { at: Instant::now(), seq: m.seq, time: m.time, command_seq: m.command_seq, q_v: m.q_v, flags: m.flags, force_x: m.wrench[0] };
                    lock(&s).push(seen);
                }
            })
            .unwrap();
        let st = statuses.clone();
        let status_sub = bus
            .subscribe_raw(&bus.keys().status(), move |_, bytes, _| {
                if let Ok(status) = decode::<Status>(&bytes) {
                    lock(&st).push(StatusSeen { at: Instant::now(), bytes: bytes.len(), status });
                }
            })
            .unwrap();
        Observer { states, statuses, _subs: vec![state_sub, status_sub] }
    }

    fn newest(&self) -> Option<Seen> {
        lock(&self.states).last().cloned()
    }

    fn states(&self) -> Vec<Seen> {
        lock(&self.states).clone()
    }

    fn last_status(&self) -> Option<Status> {
        lock(&self.statuses).last().map(|s| s.status.clone())
    }

    fn statuses_since(&self, t: Instant) -> Vec<StatusSeen> {
        lock(&self.statuses).iter().filter(|s| s.at >= t).cloned().collect()
    }

    /// The first Status since `since` for which `f` holds; panics with `what` after `timeout`.
    fn wait_status(&self, what: &str, since: Instant, timeout: Duration, f: impl Fn(&Status) -> bool) -> StatusSeen {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(s) = lock(&self.statuses).iter().find(|s| s.at >= since && f(&s.status)) {
                return s.clone();
            }
            let last = lock(&self.statuses).last().cloned();
            assert!(Instant::now() < deadline, "{what}: no such Status within {timeout:?}; the last one: {last:?}");
            sleep_ms(20);
        }
    }
}

/// The largest per-tick speed of the set point, |q_v[j](k+1) − q_v[j](k)| / Δt, over
/// consecutive States (seq k and k + 1, both seen) for every joint: (speed, joint, seq k+1).
fn fastest_step(states: &[Seen], limits: &[f64]) -> Vec<(f64, usize, u64)> {
    let mut over = Vec::new();
    for w in states.windows(2) {
        if w[1].seq != w[0].seq + 1 {
            continue;
        }
        for j in 0..N {
            let speed = (w[1].q_v[j] - w[0].q_v[j]).abs() / DT;
            if speed > limits[j] + 1e-9 {
                over.push((speed, j, w[1].seq));
            }
        }
    }
    over
}

/// The fastest per-tick speed of joint `j`'s set point over consecutive States.
fn top_speed(states: &[Seen], j: usize) -> f64 {
    states
        .windows(2)
        .filter(|w| w[1].seq == w[0].seq + 1)
        .map(|w| (w[1].q_v[j] - w[0].q_v[j]).abs() / DT)
        .fold(0.0, f64::max)
}

/// Every new Command applied in `states` (command_seq changed between consecutive States
/// k − 1 and k, both seen): (k, command_seq, lag k − 2 − command_seq). State k measures
/// the motion under the set point applied at tick k − 1, which a Command on time answers
/// State k − 2 with (docs/ARCHITECTURE.md §2).
fn applied_commands(states: &[Seen]) -> Vec<(u64, u64, i64)> {
    states
        .windows(2)
        .filter(|w| w[1].seq == w[0].seq + 1 && w[1].command_seq != w[0].command_seq && w[1].command_seq != State::NO_COMMAND)
        .map(|w| (w[1].seq, w[1].command_seq, w[1].seq as i64 - 2 - w[1].command_seq as i64))
        .collect()
}

/// The RMS error of the contact force along x from 8 N over the States since `t`.
fn force_rms_error(obs: &Observer, t: Instant) -> f64 {
    let states: Vec<Seen> = obs.states().into_iter().filter(|s| s.at >= t).collect();
    (states.iter().map(|s| (s.force_x - 8.0).powi(2)).sum::<f64>() / states.len().max(1) as f64).sqrt()
}

/// The URDF velocity limit of every joint of the LWR-IV.
fn velocity_limits() -> Vec<f64> {
    let model = strata_core::RobotModel::from_urdf_str(strata_robots::KUKA_LWR4_URDF, None, Some(strata_robots::KUKA_LWR4_TOOL)).unwrap();
    model.limits().iter().map(|l| l.velocity).collect()
}

/// `strata run deploy/surface_tracking.toml` in realtime, and a hostile client on its
/// router. On drop (a failed test included) the run is stopped and every child it listed
/// is gone; its files stay when the test failed.
struct LiveRun {
    dir: PathBuf,
    out: PathBuf,
    run: Child,
    duration: f64,
    /// The hostile client's session (a client of the set's router, robot "lwr").
    bus: Bus,
    obs: Observer,
    kids: Vec<(String, u32)>,
}

impl LiveRun {
    /// Starts the set and waits until all three tasks are combined and the contact has
    /// settled (State time ≥ settle_s = 2 s).
    fn start(test: &str, duration: f64) -> LiveRun {
        let dir = std::env::temp_dir().join(format!("strata-hostile-{}-{test}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let out = dir.join("out");
        let file = root().join("deploy/surface_tracking.toml");
        let args = [file.to_str().unwrap(), "--out", out.to_str().unwrap(), "--duration", &format!("{duration}"), "--record", "off", "--no-plots"];
        let mut run = start_run(&dir, &args);
        let deadline = Instant::now() + Duration::from_secs(60);
        let endpoint = loop {
            if let Some(e) = std::fs::read_to_string(out.join("endpoint"))
                .ok()
                .map(|t| t.trim().to_owned())
                .filter(|t| !t.is_empty())
            {
                break e;
            }
            if Instant::now() > deadline || run.try_wait().unwrap().is_some() {
                let _ = run.kill();
                let _ = run.wait();
                panic!("{test}: strata run wrote no endpoint: {}", std::fs::read_to_string(dir.join("run.err")).unwrap_or_default());
            }
            sleep_ms(50);
        };
        let bus = Bus::open(&BusOptions::client("lwr", &endpoint)).expect("the hostile client's session");
        let obs = Observer::new(&bus);
        let mut set = LiveRun { dir, out, run, duration, bus, obs, kids: Vec::new() };
        let deadline = Instant::now() + Duration::from_secs(60);
        while children(&set.out).len() < 6 {
            assert!(Instant::now() < deadline, "{test}: children.json lists {:?}", children(&set.out));
            sleep_ms(50);
        }
        set.kids = children(&set.out);
        set.obs
            .wait_status(&format!("{test}: all three tasks combined"), Instant::now(), Duration::from_secs(60), |s| TASKS.iter().all(|t| listed(s, t)));
        let deadline = Instant::now() + Duration::from_secs(30);
        while set.obs.newest().is_none_or(|s| s.time < 2.0) {
            assert!(Instant::now() < deadline, "{test}: the set did not reach t = 2 s: {:?}", set.obs.newest().map(|s| s.time));
            sleep_ms(50);
        }
        set
    }

    fn keys(&self) -> &strata_bus::Keys {
        self.bus.keys()
    }

    fn newest(&self) -> Seen {
        self.obs.newest().expect("a State")
    }

    fn pid(&self, name: &str) -> u32 {
        self.kids
            .iter()
            .find(|(n, _)| n == name)
            .unwrap_or_else(|| panic!("no {name} in {:?}", self.kids))
            .1
    }

    fn log(&self, name: &str) -> PathBuf {
        self.out.join("logs").join(format!("{name}.log"))
    }

    fn log_text(&self, name: &str) -> String {
        std::fs::read_to_string(self.log(name)).unwrap_or_default()
    }

    /// Fails unless the run has `need` seconds of simulated time left for the case.
    fn time_for(&self, case: &str, need: f64) {
        let left = self.duration - self.newest().time;
        assert!(left > need, "{case}: only {left:.1} s of the run left, the case needs {need} s (raise the run's duration)");
    }

    /// Every child the run started is still there.
    fn assert_all_alive(&self, when: &str) {
        let dead: Vec<_> = self.kids.iter().filter(|(_, p)| !alive(*p)).collect();
        assert!(dead.is_empty(), "{when}: children gone before the end: {dead:?}");
    }

    /// Waits for the run's end: exit status 0, "completed", every child gone; its
    /// metrics.json.
    fn finish(&mut self) -> serde_json::Value {
        self.assert_all_alive("before the end of the run");
        let wait = Duration::from_secs_f64(self.duration + 60.0);
        let status = wait_or_kill(&mut self.run, wait).expect("strata run did not finish");
        let err = std::fs::read_to_string(self.dir.join("run.err")).unwrap_or_default();
        assert_eq!(status.code(), Some(0), "strata run: {err}");
        assert!(err.contains("strata run: completed"), "strata run did not complete: {err}");
        common::assert_gone(&self.kids);
        let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(self.out.join("metrics.json")).unwrap()).unwrap();
        assert_eq!(m["completed"], true, "{m}");
        m
    }
}

impl Drop for LiveRun {
    fn drop(&mut self) {
        let signal = |sig: &str, pid: u32| {
            let _ = std::process::Command::new("kill")
                .args([sig, &pid.to_string()])
                .stderr(std::process::Stdio::null())
                .status();
        };
        let kids = children(&self.out);
        if self.run.try_wait().ok().flatten().is_none() {
            for (_, pid) in &kids {
                signal("-CONT", *pid); // a combiner stopped by a failed case
            }
            signal("-TERM", self.run.id());
            let _ = wait_or_kill(&mut self.run, Duration::from_secs(20));
        }
        for (_, pid) in kids.iter().filter(|(_, p)| alive(*p)) {
            signal("-KILL", *pid);
        }
        if std::thread::panicking() {
            eprintln!("--- files of the failed run in {}", self.dir.display());
            for name in ["combiner", "lwr-sim"] {
                let text = self.log_text(name);
                let lines: Vec<&str> = text.lines().collect();
                eprintln!("--- {name} (last lines of {}):", self.log(name).display());
                for l in &lines[lines.len().saturating_sub(10)..] {
                    eprintln!("    {l}");
                }
            }
        } else {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

/// One case against a live set.
type Case = fn(&LiveRun);

/// Runs one case, collecting its failure, so that the other cases and the end of the run
/// are still checked.
fn check(failures: &mut Vec<String>, case: impl FnOnce()) {
    if let Err(e) = std::panic::catch_unwind(std::panic::AssertUnwindSafe(case)) {
        let text = e.downcast_ref::<String>().cloned().or_else(|| e.downcast_ref::<&str>().map(|s| s.to_string()));
        failures.push(text.unwrap_or_else(|| "a case panicked".into()));
    }
}

/// Fails with every collected failure.
fn assert_no_failures(failures: &[String]) {
    assert!(failures.is_empty(), "{} failed:\n{}", failures.len(), failures.join("\n"));
}

/// Case 1: contributions for State 2^62 under a live task's id and a new id without a token.
fn case_future_seq(set: &LiveRun) {
    set.time_for("case 1 (future seq)", 1.5);
    let far = 1u64 << 62;
    let wrench = set.bus.publisher::<Contribution>(&set.keys().task("wrench_x")).unwrap();
    let ghost = set.bus.publisher::<Contribution>(&set.keys().task("ghost")).unwrap();
    let t0 = Instant::now();
    for _ in 0..5 {
        let seq = set.newest().seq;
        wrench.put(&one_row("wrench_x", 1, far)).unwrap();
        ghost.put(&one_row("ghost", 1, far)).unwrap();
        // And a well-formed answer to the newest State: still no token.
        ghost.put(&one_row("ghost", 1, seq)).unwrap();
        sleep_ms(20);
    }
    let refused = set.obs.wait_status("case 1 (future seq): both refused in Status", t0, Duration::from_secs(5), |s| {
        rejection(s, "wrench_x", "future State").is_some() && rejection(s, "ghost", "no liveliness token").is_some()
    });
    sleep_ms(1000);
    let after = set.obs.statuses_since(t0);
    let mut oldest = 0;
    for s in &after {
        let w = s.status.tasks.iter().find(|t| t.task_id == "wrench_x");
        assert!(
            w.is_some_and(|w| w.age_cycles <= MAX_AGE),
            "case 1 (future seq): Status {} (cycles {}) after the State-2^62 contribution: wrench_x {} (tasks {:?})",
            s.status.seq,
            s.status.cycles,
            w.map_or("is not listed".to_owned(), |w| format!("has age {} > {MAX_AGE}", w.age_cycles)),
            ids(&s.status)
        );
        oldest = oldest.max(w.unwrap().age_cycles);
        assert!(!listed(&s.status, "ghost"), "case 1 (future seq): the ghost is listed in Status {}: {:?}", s.status.seq, ids(&s.status));
    }
    let last = &after.last().unwrap().status;
    for (id, cat) in [("wrench_x", "duplicate id"), ("wrench_x", "stale"), ("wrench_x", "no liveliness token")] {
        assert!(
            rejection(last, id, cat).is_none(),
            "case 1 (future seq): the real {id} was refused ({cat}) after the forged contribution: {:?}",
            last.rejected
        );
    }
    let w = rejection(&refused.status, "wrench_x", "future State").unwrap();
    let g = rejection(&refused.status, "ghost", "no liveliness token").unwrap();
    println!(
        "case 1 (future seq): refused {} × wrench_x «{}», {} × ghost «{}»; wrench_x listed in all {} Status after, age ≤ {oldest} cycles",
        w.count,
        w.reason,
        g.count,
        g.reason,
        after.len()
    );
}

/// Case 5: a publisher without a token answering every State on tasks/stray for 2 s.
fn case_tokenless(set: &LiveRun) {
    set.time_for("case 5 (tokenless task)", 2.5);
    let publisher = Arc::new(set.bus.publisher::<Contribution>(&set.keys().task("stray")).unwrap());
    let sent = Arc::new(AtomicUsize::new(0));
    let (p, n) = (publisher.clone(), sent.clone());
    let t0 = Instant::now();
    let sub = set
        .bus
        .subscribe::<State, _>(&set.keys().state(), move |r| {
            if let Ok(s) = r.message {
                if p.put(&one_row("stray", 2, s.seq)).is_ok() {
                    n.fetch_add(1, Ordering::Relaxed);
                }
            }
        })
        .unwrap();
    sleep_ms(2000);
    drop(sub);
    let sent = sent.load(Ordering::Relaxed);
    let refused = set
        .obs
        .wait_status("case 5 (tokenless task): «no liveliness token» in Status", t0, Duration::from_secs(5), |s| {
            rejection(s, "stray", "no liveliness token").is_some_and(|r| r.count as usize * 2 >= sent)
        });
    let after = set.obs.statuses_since(t0);
    for s in &after {
        assert!(!listed(&s.status, "stray"), "case 5 (tokenless task): stray is listed in Status {}: {:?}", s.status.seq, ids(&s.status));
    }
    assert_tasks_kept("case 5 (tokenless task)", &after);
    let last = &after.last().unwrap().status;
    let r = rejection(last, "stray", "no liveliness token")
        .or(rejection(&refused.status, "stray", "no liveliness token"))
        .unwrap();
    println!("case 5 (tokenless task): {sent} contributions sent in 2 s, {} refused «{}»; never listed in {} Status", r.count, r.reason, after.len());
}

/// Case 2: one valid contribution of 200 000 rows on a live id (12.8 MB: every Strata
/// session drops a message over 4 MiB on receipt, strata_bus::MAX_MESSAGE_BYTES), then one
/// of 40 000 rows (2.6 MB: it reaches the combiner, which refuses it before decoding).
fn case_oversized(set: &LiveRun) {
    set.time_for("case 2 (size)", 1.5);
    let rows = 200_000u32;
    let seq = set.newest().seq;
    let contribution = |rows: u32| {
        let a = Matrix::from_row_major(rows, N as u32, vec![1e-3; rows as usize * N]).unwrap();
        Contribution { task_id: "joints_zero".into(), priority: 3, state_seq: seq, a, lambda: vec![0.0; rows as usize], error_norm: 0.0 }
    };
    let (huge, big) = (contribution(rows), contribution(40_000));
    assert!(encode(&huge).len() > strata_bus::MAX_MESSAGE_BYTES && encode(&big).len() < strata_bus::MAX_MESSAGE_BYTES);
    let bytes = encode(&big).len();
    // Lossless: the point is that it arrives.
    let publisher = set.bus.publisher_lossless::<Contribution>(&set.keys().task("joints_zero")).unwrap();
    let before = set.obs.last_status().expect("a Status");
    let t0 = Instant::now();
    publisher.put(&huge).unwrap();
    publisher.put(&big).unwrap();
    let put = t0.elapsed();
    let expected = format!("malformed: payload of {bytes} bytes exceeds this receiver's limit");
    let refused = set
        .obs
        .wait_status(&format!("case 2 (size): «{expected}…» for joints_zero"), t0, Duration::from_secs(10), |s| {
            rejection(s, "joints_zero", &expected).is_some()
        });
    sleep_ms(1000);
    let after = set.obs.statuses_since(t0);
    let slowest = after.iter().map(|s| &s.status).max_by_key(|s| s.latency_ns.max(s.compute_ns)).unwrap();
    assert!(
        slowest.latency_ns < 50_000_000 && slowest.compute_ns < 50_000_000,
        "case 2 (size): Status {} after the {bytes}-byte contribution: latency {:.1} ms, compute {:.1} ms (both must stay < 50 ms)",
        slowest.seq,
        slowest.latency_ns as f64 / 1e6,
        slowest.compute_ns as f64 / 1e6
    );
    let (first, last) = (&after.first().unwrap().status, &after.last().unwrap().status);
    let span = (after.last().unwrap().at - after[0].at).as_secs_f64();
    let cycles = last.cycles - first.cycles;
    assert!(cycles as f64 >= 0.5 * span / DT, "case 2 (size): only {cycles} cycles in {span:.2} s after the {bytes}-byte contribution");
    let r = rejection(&refused.status, "joints_zero", "malformed").unwrap();
    println!(
        "case 2 (size): {bytes} bytes ({rows} × {N}) put in {put:?}; refused «{}»; {} Status after it, latency ≤ {:.2} ms, compute ≤ {:.2} ms, {cycles} cycles in {span:.2} s",
        r.reason,
        after.len(),
        slowest.latency_ns.max(slowest.compute_ns) as f64 / 1e6,
        after.iter().map(|s| s.status.compute_ns).max().unwrap() as f64 / 1e6
    );
    // The real tasks kept their place; their own contributions refused meanwhile (the big
    // payload shares links with the cycle's samples) are reported.
    let count = |s: &Status, id: &str, cat: &str| rejection(s, id, cat).map_or(0, |r| r.count);
    let mut refused_real = Vec::new();
    for t in TASKS {
        for cat in ["future State", "stale"] {
            let n = count(last, t, cat) - count(&before, t, cat);
            if n > 0 {
                refused_real.push(format!("{n} × {t} «{}»", rejection(last, t, cat).unwrap().reason));
            }
        }
    }
    println!(
        "case 2 (size): {} of {} Status after it lack a real task; real contributions refused meanwhile: {refused_real:?}",
        lacking_a_task(&after).len(),
        after.len()
    );
    assert_tasks_kept("case 2 (size)", &after);
}

/// Case 3: the combiner stopped for 200 ms, then a Command for State 1.
fn case_stall(set: &LiveRun) {
    set.time_for("case 3 (stale Commands after a stall)", 2.0);
    let kill = |sig: &str, pid: u32| {
        let ok = std::process::Command::new("kill").args([sig, &pid.to_string()]).status().unwrap().success();
        assert!(ok, "kill {sig} {pid}");
    };
    let combiner = set.pid("combiner");
    let t_stop = Instant::now();
    kill("-STOP", combiner);
    sleep_ms(200);
    kill("-CONT", combiner);
    let t_cont = Instant::now();
    sleep_ms(300);
    let newest = set.newest();
    let stale = Command { seq: 1, q_v: newest.q_v.clone(), qdot_v: vec![0.0; N], combiner_id: "main".into() };
    let commands = set.bus.publisher::<Command>(&set.keys().command()).unwrap();
    let t_stale = Instant::now();
    for _ in 0..3 {
        commands.put(&stale).unwrap();
        sleep_ms(5);
    }
    sleep_ms(1000);
    let states = set.obs.states();
    let applied = applied_commands(&states);
    let mut lags = [0usize; 3];
    for &(k, c, lag) in &applied {
        assert!(
            (0..=MAX_LAG as i64).contains(&lag),
            "case 3 (stall): State {k} applies Command {c}, answering a State {lag} ticks before the one last published (max_lag {MAX_LAG})"
        );
        lags[lag as usize] += 1;
    }
    let after: Vec<Seen> = states.iter().filter(|s| s.at >= t_stale).cloned().collect();
    if let Some(s) = after.iter().find(|s| s.command_seq == 1) {
        panic!("case 3 (stall): State {} applies the Command for State 1 sent after the stall", s.seq);
    }
    let held = states
        .iter()
        .filter(|s| s.at >= t_stop && s.at <= t_cont + Duration::from_millis(100) && s.has_hold())
        .count();
    // The set goes on: the real combiner's Commands are applied again after the stall.
    let back = applied.iter().filter(|(k, _, _)| after.iter().any(|s| s.seq == *k)).count();
    assert!(back * 2 >= after.len(), "case 3 (stall): only {back} new Commands applied in the {} States seen after the stale Command", after.len());
    // It arrived and was refused: the States right after it flag COMMAND_REJECTED. (Not its
    // log line: the hardware logs only the first refusals of each kind.)
    let flagged = after
        .iter()
        .filter(|s| s.at <= t_stale + Duration::from_millis(100) && s.flags & State::COMMAND_REJECTED != 0)
        .count();
    assert!(flagged > 0, "case 3 (stall): no State within 100 ms of the Command for State 1 flags COMMAND_REJECTED");
    // Reported, not checked: the stall is longer than max_stall (100 ms), so the real tasks
    // may leave and rejoin (two blends), and the contact force with them.
    let dropped = set
        .obs
        .statuses_since(t_cont)
        .iter()
        .filter(|s| !TASKS.iter().all(|t| listed(&s.status, t)))
        .count();
    let since_stop: Vec<&Seen> = states.iter().filter(|s| s.at >= t_stop).collect();
    let peak = since_stop.iter().map(|s| s.force_x).fold(f64::NAN, f64::max);
    println!(
        "case 3 (stall): combiner stopped 200 ms ({held} States with HOLD); {} new Commands applied over the run with lag 0/1/2: {lags:?}; \
         the Command for State 1 (sent at State {}) never applied ({flagged} States flag COMMAND_REJECTED within 100 ms), {back} of {} States after it apply \
         the real combiner's Commands; {dropped} Status after the stall lack a real task; contact force up to {peak:.1} N in the 1.5 s after the stop",
        applied.len(),
        newest.seq,
        after.len()
    );
}

impl Seen {
    fn has_hold(&self) -> bool {
        self.flags & State::HOLD != 0
    }
}

/// Cases 1, 5 and 2 on one set (8 s of simulated time, the cases from t = 2 s to ≈ 6 s),
/// then its end: nothing exited, the run completed, and the real tasks kept control of the
/// force (metrics.json).
#[test]
fn a_live_set_keeps_control_against_future_tokenless_and_oversized_contributions() {
    let _one = one_set_at_a_time();
    let started = Instant::now();
    let mut set = LiveRun::start("control", 8.0);
    let t0 = Instant::now();
    let mut failures = Vec::new();
    let cases: [(&str, Case); 3] = [("case 1", case_future_seq), ("case 5", case_tokenless), ("case 2", case_oversized)];
    for (name, case) in cases {
        let t = Instant::now();
        check(&mut failures, || case(&set));
        println!("{name}: force RMS error {:.2} N over the case; t = {:.2} s at its end", force_rms_error(&set.obs, t), set.newest().time);
    }
    check(&mut failures, || {
        for s in set.obs.statuses_since(t0) {
            for id in ["ghost", "stray"] {
                assert!(!listed(&s.status, id), "cases 1 and 5: {id} is listed in Status {}: {:?}", s.status.seq, ids(&s.status));
            }
        }
    });
    let m = set.finish();
    let rms = m["force_rms_error_n"].as_f64().unwrap();
    let listed_ids: Vec<&String> = m["tasks"].as_object().map(|t| t.keys().collect()).unwrap_or_default();
    println!(
        "set of cases 1, 5, 2: force RMS error {rms:.2} N, {} cycles, {} deadline misses, metrics.json tasks {listed_ids:?}; {:.1} s wall",
        m["cycles"],
        m["deadline_misses"],
        started.elapsed().as_secs_f64()
    );
    check(&mut failures, || assert!(rms < 3.0, "the real tasks lost control of the force: RMS error {rms} N: {m}"));
    assert_no_failures(&failures);
}

/// Publishes Command{seq: newest State, q_v: its q_v with joint 0 + 0.010 rad, q̇_v: 0} as
/// combiner `id` every 0.3 ms for `how_long`; the number sent.
fn creep(set: &LiveRun, id: &str, how_long: Duration) -> usize {
    let publisher = set.bus.publisher::<Command>(&set.keys().command()).unwrap();
    let end = Instant::now() + how_long;
    let period = Duration::from_micros(300);
    let mut next = Instant::now();
    let mut sent = 0;
    while Instant::now() < end {
        let s = set.newest();
        let mut q_v = s.q_v.clone();
        q_v[0] += 0.010;
        if publisher.put(&Command { seq: s.seq, q_v, qdot_v: vec![0.0; N], combiner_id: id.into() }).is_ok() {
            sent += 1;
        }
        next += period;
        let now = Instant::now();
        if next > now {
            std::thread::sleep(next - now);
        } else {
            next = now;
        }
    }
    sent
}

/// Cases 3 and 4 on one set: the combiner stopped for 200 ms, then a Command for State 1;
/// forged creeping Commands, first as "intruder", then under the live combiner's id. The
/// hardware's rules hold throughout; the force is reported, not checked (both take the set
/// off its task on purpose).
#[test]
fn stale_and_forged_commands_never_move_the_set_point_beyond_the_hardwares_rules() {
    let _one = one_set_at_a_time();
    let started = Instant::now();
    let mut set = LiveRun::start("commands", 11.0);
    let limits = velocity_limits();
    let mut failures = Vec::new();
    check(&mut failures, || case_stall(&set));
    set.time_for("case 4 (creep)", 5.0);
    let hw_log0 = file_len(&set.log("lwr-sim"));
    // As "intruder": refused outright, whatever it asks.
    let t_i = Instant::now();
    let sent_i = creep(&set, "intruder", Duration::from_secs(1));
    let t_i_end = Instant::now();
    sleep_ms(300);
    // As "main", the live combiner's own id: the worst case.
    let t_m = Instant::now();
    let sent_m = creep(&set, "main", Duration::from_secs(2));
    let t_m_end = Instant::now();
    sleep_ms(2500);
    let hw_log = file_len(&set.log("lwr-sim")) - hw_log0;
    let states = set.obs.states();
    let window = |a: Instant, b: Instant| states.iter().filter(|s| s.at >= a && s.at <= b).cloned().collect::<Vec<Seen>>();
    let travel = |w: &[Seen]| w.iter().map(|s| (s.q_v[0] - w[0].q_v[0]).abs()).fold(0.0, f64::max);
    check(&mut failures, || {
        let over = fastest_step(&states, &limits);
        if let Some(&(speed, j, k)) = over.iter().max_by(|a, b| a.0.total_cmp(&b.0)) {
            panic!(
                "case 4 (creep): {} steps beyond the velocity limits, the worst at State {k}: joint {j} at {speed:.3} rad/s, limit {:.3} rad/s",
                over.len(),
                limits[j]
            );
        }
        let pairs = states.windows(2).filter(|w| w[1].seq == w[0].seq + 1).count();
        let forged = window(t_m, t_m_end);
        let limited = forged.iter().filter(|s| s.flags & State::SETPOINT_LIMITED != 0).count();
        println!(
            "case 4 (creep): {pairs} consecutive State pairs within the velocity limits; as 'main': {sent_m} Commands in 2 s, joint 0's set point moved up to \
             {:.3} rad, at most {:.3} rad/s (limit {:.3}), {limited} of {} States SETPOINT_LIMITED; the hardware's log grew by {hw_log} bytes",
            travel(&forged),
            top_speed(&forged, 0),
            limits[0],
            forged.len()
        );
    });
    check(&mut failures, || {
        // The intruder moved nothing: its Commands were refused, joint 0 followed the real tasks.
        let intruded = window(t_i + Duration::from_millis(50), t_i_end);
        let log = set.log_text("lwr-sim");
        assert!(
            log.contains("from combiner 'intruder', not from 'main', the one this hardware follows"),
            "case 4 (creep): the hardware's log does not show the intruder's Commands refused"
        );
        let rejected = intruded.iter().filter(|s| s.flags & State::COMMAND_REJECTED != 0).count();
        assert!(rejected > 0, "case 4 (creep): none of the {} States during the intruder's stream flags COMMAND_REJECTED", intruded.len());
        // Had they been applied, joint 0 would have run at its velocity limit, flagged
        // SETPOINT_LIMITED; the real tasks move it at a few hundredths of a rad/s.
        let speed = top_speed(&intruded, 0);
        let limited = intruded.iter().filter(|s| s.flags & State::SETPOINT_LIMITED != 0).count();
        assert!(
            speed < 0.5 && limited == 0,
            "case 4 (creep): during the intruder's stream joint 0's set point ran at up to {speed:.3} rad/s, {limited} States SETPOINT_LIMITED"
        );
        println!(
            "case 4 (creep): intruder: {sent_i} Commands in 1 s, {rejected} of {} States flagged COMMAND_REJECTED, none SETPOINT_LIMITED; joint 0 moved {:.4} rad, at most {speed:.3} rad/s",
            intruded.len(),
            travel(&intruded)
        );
    });
    check(&mut failures, || {
        // After the creep the real combiner's Commands are applied again, each within max_lag.
        let after = window(t_m_end + Duration::from_millis(500), Instant::now());
        let applied = applied_commands(&after);
        assert!(
            applied.len() * 2 >= after.len(),
            "case 4 (creep): only {} new Commands applied in the {} States seen from 0.5 s after the creep",
            applied.len(),
            after.len()
        );
        if let Some((k, c, lag)) = applied.iter().find(|(_, _, lag)| *lag > MAX_LAG as i64 || *lag < 0) {
            panic!("case 4 (creep): after the creep State {k} applies Command {c}, lag {lag}");
        }
        // (A loaded machine holds now and then anyway: reported, not checked.)
        let held = after.iter().filter(|s| s.has_hold()).count();
        let tail = &after[after.len().saturating_sub(250)..];
        let force = tail.iter().map(|s| s.force_x).sum::<f64>() / tail.len().max(1) as f64;
        let limited = after.iter().filter(|s| s.flags & State::SETPOINT_LIMITED != 0).count();
        let before = window(t_i - Duration::from_millis(500), t_i);
        let force0 = before.iter().map(|s| s.force_x).sum::<f64>() / before.len().max(1) as f64;
        println!(
            "case 4 (creep): afterwards {} of {} States apply a new Command ({held} HOLD, {limited} SETPOINT_LIMITED); joint 0's set point {:.3} rad before the creeps, \
             {:.3} at the end of the forged stream, {:.3} at the end; force along x {force0:.2} N before, {force:.2} N over the last 0.5 s",
            applied.len(),
            after.len(),
            before.last().map_or(f64::NAN, |s| s.q_v[0]),
            window(t_m, t_m_end).last().map_or(f64::NAN, |s| s.q_v[0]),
            after.last().map_or(f64::NAN, |s| s.q_v[0]),
        );
    });
    let m = set.finish();
    println!(
        "cases 3 and 4: force RMS error of the run {:.2} N (not checked: the stall and the forged stream had the set point); {:.1} s wall",
        m["force_rms_error_n"].as_f64().unwrap_or(f64::NAN),
        started.elapsed().as_secs_f64()
    );
    assert_no_failures(&failures);
}

/// Case 6: one malformed and one tokenless contribution on each of 1000 made-up ids, three
/// times each.
#[test]
fn a_thousand_made_up_task_ids_keep_status_and_the_combiners_log_bounded() {
    let _one = one_set_at_a_time();
    let started = Instant::now();
    let mut set = LiveRun::start("flood", 8.0);
    set.time_for("case 6 (1000 ids)", 4.0);
    let log0 = file_len(&set.log("combiner"));
    let rejected0 = set.obs.last_status().map_or(0, |s| s.rejected_total);
    let publishers: Vec<(String, Publisher<Contribution>)> = (0..1000)
        .map(|i| format!("fake-{i}"))
        .map(|id| (id.clone(), set.bus.publisher::<Contribution>(&set.keys().task(&id)).unwrap()))
        .collect();
    let flood = |range: std::ops::Range<usize>| {
        let mut sent = 0;
        for _round in 0..3 {
            for (i, (id, p)) in publishers[range.clone()].iter().enumerate() {
                let seq = set.newest().seq;
                sent += p.put_raw(b"not a contribution".to_vec()).is_ok() as usize;
                sent += p.put(&one_row(id, 2, seq)).is_ok() as usize;
                if i % 50 == 49 {
                    sleep_ms(5);
                }
            }
        }
        sent
    };
    let t0 = Instant::now();
    let sent_a = flood(0..300);
    sleep_ms(500);
    let t_a = Instant::now();
    sleep_ms(300);
    let size_a = set.obs.statuses_since(t_a).iter().map(|s| s.bytes).max().expect("Status after 300 ids");
    let sent_b = flood(300..1000);
    // Time for the once-a-second summary lines.
    sleep_ms(1500);
    let log_growth = file_len(&set.log("combiner")) - log0;
    let after = set.obs.statuses_since(t0);
    let last = after.last().unwrap();
    let largest = after.iter().max_by_key(|s| s.bytes).unwrap();
    let refused = last.status.rejected_total - rejected0;
    let sent = sent_a + sent_b;
    println!(
        "case 6 (1000 ids): {sent} contributions sent, {refused} refused; Status {} bytes after 300 ids, {} after 1000 (largest {}, {} Rejection entries); \
         combiner log grew by {log_growth} bytes; {:.1} s wall so far",
        size_a,
        last.bytes,
        largest.bytes,
        largest.status.rejected.len(),
        started.elapsed().as_secs_f64()
    );
    let mut failures = Vec::new();
    check(&mut failures, || {
        assert_tasks_kept("case 6 (1000 ids)", &after);
        for s in &after {
            if let Some(f) = s.status.tasks.iter().find(|t| t.task_id.starts_with("fake-")) {
                panic!("case 6 (1000 ids): {} is listed in Status {}", f.task_id, s.status.seq);
            }
        }
    });
    check(&mut failures, || {
        assert!(refused >= 1000, "case 6 (1000 ids): only {refused} of the {sent} contributions reached the combiner and were counted as refused")
    });
    check(&mut failures, || {
        assert!(
            largest.bytes <= 16_384,
            "case 6 (1000 ids): Status {} is {} bytes (> 16 kB) with {} Rejection entries",
            largest.status.seq,
            largest.bytes,
            largest.status.rejected.len()
        )
    });
    check(&mut failures, || {
        assert!(last.bytes <= size_a + 2048, "case 6 (1000 ids): Status grows with the ids: {size_a} bytes after 300 ids, {} after 1000", last.bytes)
    });
    check(&mut failures, || assert!(log_growth < 20_000, "case 6 (1000 ids): the combiner's log grew by {log_growth} bytes during the flood (≥ 20 kB)"));
    let m = set.finish();
    let rms = m["force_rms_error_n"].as_f64().unwrap();
    println!("case 6 (1000 ids): force RMS error of the run {rms:.2} N; {:.1} s wall", started.elapsed().as_secs_f64());
    check(&mut failures, || assert!(rms < 3.0, "case 6 (1000 ids): the real tasks lost control of the force: RMS error {rms} N: {m}"));
    assert_no_failures(&failures);
}

/// Case 7: a queryable on strata/lwr/model answering garbage before the tasks start — at once
/// (bytes that are no payload) and again 100 ms later (a Model header of schema version 2).
/// The late one matters: with zenoh's default consolidation a query delivers one reply per
/// key, the last to arrive (replies carry no timestamp), so it would hide the hardware's.
#[test]
fn tasks_skip_garbage_model_replies_and_start_with_the_real_one() {
    let _one = one_set_at_a_time();
    let started = Instant::now();
    let mut set = Set::start("hostile-model");
    let hw = root().join("deploy/hardware/flexible_surface.toml").display().to_string();
    set.spawn("lwr-sim", "lwr-sim", &["--config", &hw]);
    let bus = set.client();
    let key = bus.keys().model();
    let deadline = Instant::now() + Duration::from_secs(30);
    while !matches!(bus.query::<Model>(&key, Duration::from_millis(500)).unwrap(), Some(Ok(_))) {
        assert!(Instant::now() < deadline, "case 7 (garbage Model): lwr-sim serves no Model");
        sleep_ms(100);
    }
    // Two hostile queryables, each on its own session (the late one sleeps in its callback).
    let answered = Arc::new(AtomicUsize::new(0));
    let (garbage_bus, late_bus) = (set.client(), set.client());
    let n = answered.clone();
    let _garbage = garbage_bus
        .serve_text(&key, move |_| {
            n.fetch_add(1, Ordering::SeqCst);
            Ok("not a Model at all".into())
        })
        .unwrap();
    let n = answered.clone();
    let _late = late_bus
        .serve_text(&key, move |_| {
            std::thread::sleep(Duration::from_millis(100));
            n.fetch_add(1, Ordering::SeqCst);
            // Version 2 (this build's is 3), kind 7 = Model, then anything.
            Ok("\u{2}\u{0}\u{7}\u{3}\u{0}\u{0}\u{0}\u{0}\u{0}\u{0}\u{0}lwr".into())
        })
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(10);
    while answered.load(Ordering::SeqCst) < 2 {
        let _ = bus.query_text(&key, "", Duration::from_millis(500));
        assert!(Instant::now() < deadline, "case 7 (garbage Model): the hostile queryables do not answer");
    }
    let before = answered.load(Ordering::SeqCst);
    let watch = common::Recorder::new(&bus);
    let mut tasks = Vec::new();
    for (id, file) in [("wrench_x", "table2_wrench"), ("circle", "table2_circle"), ("joints_zero", "table2_joints")] {
        let config = root().join(format!("deploy/tasks/{file}.toml")).display().to_string();
        tasks.push((id, set.spawn(&format!("task-{id}"), "task", &["--config", &config])));
    }
    // Every task declares its token once it has a Model; one that gave up has exited.
    let deadline = Instant::now() + Duration::from_secs(30);
    let mut up: Vec<String> = Vec::new();
    while up.len() < 3 {
        for (id, i) in &tasks {
            if let Some(code) = set.procs[*i].child.try_wait().unwrap() {
                panic!("case 7 (garbage Model): task {id} exited ({code}) instead of skipping the garbage replies: {}", set.procs[*i].log_text().trim());
            }
        }
        while let Ok((_, ev)) = watch.rx.try_recv() {
            if let common::Ev::Alive(id, true) = ev {
                up.push(id);
            }
        }
        assert!(Instant::now() < deadline, "case 7 (garbage Model): only {up:?} of the 3 tasks declared a token within 30 s");
        sleep_ms(50);
    }
    let combiner = set.spawn("combiner", "combiner", &[]);
    let deadline = Instant::now() + Duration::from_secs(30);
    let mut combined = false;
    while !combined {
        while let Ok((_, ev)) = watch.rx.try_recv() {
            if let common::Ev::Status(s) = ev {
                combined |= TASKS.iter().all(|t| listed(&s, t));
            }
        }
        if let Some(code) = set.procs[combiner].child.try_wait().unwrap() {
            panic!("case 7 (garbage Model): the combiner exited ({code}): {}", set.procs[combiner].log_text().trim());
        }
        assert!(Instant::now() < deadline, "case 7 (garbage Model): no Status combining all three tasks within 30 s");
        sleep_ms(50);
    }
    sleep_ms(2000);
    for p in set.procs.iter_mut() {
        let name = p.name.clone();
        assert!(p.running(), "case 7 (garbage Model): {name} exited: {}", p.log_text().trim());
    }
    let garbage = answered.load(Ordering::SeqCst) - before;
    assert!(garbage >= 4, "case 7 (garbage Model): the hostile queryables answered only {garbage} queries of the tasks and the combiner");
    println!(
        "case 7 (garbage Model): {garbage} garbage replies to the tasks' and the combiner's Model queries; all 3 tasks and the combiner run; {:.1} s wall",
        started.elapsed().as_secs_f64()
    );
}
