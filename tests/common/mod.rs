//! Process helpers for the combiner and task end-to-end tests: a router on a free port,
//! `strata` roles as child processes with their stderr in log files, a recorder of the
//! bus traffic. Every process is killed and reaped when its guard drops, also when the
//! test fails (the last lines of its log are printed then).
#![allow(dead_code)]

pub mod netns;

use std::fs::File;
use std::net::TcpListener;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};
use strata_bus::{Bus, BusOptions, Subscription};
use strata_schemas::{Command as CommandMsg, Contribution, State, Status};

/// The `strata` binary the processes run: this build's, or `$STRATA_BENCH_BIN` (the cycle
/// bench against another build, for A/B comparisons on the same machine).
pub fn strata_bin() -> String {
    std::env::var("STRATA_BENCH_BIN").unwrap_or_else(|_| env!("CARGO_BIN_EXE_strata").to_owned())
}

/// A fresh directory for one test: `$TMP/strata-<suite>-<pid>-<test>`.
pub fn test_dir(suite: &str, test: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("strata-{suite}-{}-{test}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A path in the repository, as a string.
pub fn repo(p: &str) -> String {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(p).display().to_string()
}

/// `strata run ARGS…` with stderr to `dir/run.err`.
pub fn start_run(dir: &std::path::Path, args: &[&str]) -> Child {
    let err = File::create(dir.join("run.err")).expect("run.err");
    Command::new(strata_bin())
        .arg("run")
        .args(args)
        .stdout(Stdio::null())
        .stderr(err)
        .spawn()
        .expect("strata run")
}

/// The exit status of `child` within `timeout`; after that it is killed and `None`.
pub fn wait_or_kill(child: &mut Child, timeout: Duration) -> Option<std::process::ExitStatus> {
    let deadline = Instant::now() + timeout;
    while Instant::now() < deadline {
        if let Some(s) = child.try_wait().expect("try_wait") {
            return Some(s);
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let _ = child.kill();
    let _ = child.wait();
    None
}

/// A child process, killed (and continued first, if stopped) and reaped on drop.
pub struct Proc {
    pub child: Child,
    pub name: String,
    pub log: PathBuf,
}

impl Proc {
    pub fn spawn(dir: &std::path::Path, name: &str, args: &[&str]) -> Proc {
        let log = dir.join(format!("{name}.log"));
        let err = File::create(&log).expect("log file");
        let child = Command::new(strata_bin())
            .args(args)
            .stdout(Stdio::null())
            .stderr(err)
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {name}: {e}"));
        Proc { child, name: name.into(), log }
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// `kill -SIG pid`.
    pub fn signal(&self, sig: &str) {
        let status = Command::new("kill").args([&format!("-{sig}"), &self.pid().to_string()]).status().expect("kill");
        assert!(status.success(), "kill -{sig} {} ({}) failed", self.pid(), self.name);
    }

    /// Still running?
    pub fn running(&mut self) -> bool {
        self.child.try_wait().expect("try_wait").is_none()
    }

    /// SIGTERM, then the exit code within `timeout` (None: still running).
    pub fn terminate(&mut self, timeout: Duration) -> Option<i32> {
        self.signal("TERM");
        self.wait_exit(timeout)
    }

    /// The exit code once it exits by itself within `timeout` (None: still running).
    pub fn wait_exit(&mut self, timeout: Duration) -> Option<i32> {
        let deadline = Instant::now() + timeout;
        while Instant::now() < deadline {
            if let Some(status) = self.child.try_wait().expect("try_wait") {
                return status.code();
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        None
    }

    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = Command::new("kill").args(["-CONT", &self.pid().to_string()]).stderr(Stdio::null()).status();
        let _ = self.child.kill();
        let _ = self.child.wait();
        if std::thread::panicking() {
            let text = self.log_text();
            let lines: Vec<&str> = text.lines().collect();
            eprintln!("--- {} (last lines of {}):", self.name, self.log.display());
            for l in &lines[lines.len().saturating_sub(15)..] {
                eprintln!("    {l}");
            }
        }
    }
}

/// A set of processes around one router. Fields drop in order: the components, then the
/// router.
pub struct Set {
    pub procs: Vec<Proc>,
    pub router: Proc,
    pub endpoint: String,
    pub dir: PathBuf,
}

impl Set {
    pub fn start(test: &str) -> Set {
        Set::start_with(test, &[])
    }

    /// As [`Set::start`], with extra arguments for `strata router`.
    pub fn start_with(test: &str, router_args: &[&str]) -> Set {
        let dir = std::env::temp_dir().join(format!("strata-e2e-{}-{test}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let port = TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let endpoint = format!("tcp/127.0.0.1:{port}");
        let mut args = vec!["router", "--listen", &endpoint];
        args.extend_from_slice(router_args);
        let router = Proc::spawn(&dir, "router", &args);
        let deadline = Instant::now() + Duration::from_secs(10);
        while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
            assert!(Instant::now() < deadline, "router did not come up on {endpoint}");
            std::thread::sleep(Duration::from_millis(20));
        }
        Set { procs: Vec::new(), router, endpoint, dir }
    }

    /// A router on a free loopback `quic/` port in the secure profile: `--certs certs`
    /// (made by the caller, with its acl.json5), plus `router_args`; ready once its log
    /// says it listens (a QUIC port cannot be probed with a TCP connect).
    pub fn start_secure(test: &str, router_args: &[&str], certs: &std::path::Path) -> Set {
        let dir = std::env::temp_dir().join(format!("strata-e2e-{}-{test}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let endpoint = strata_bus::free_loopback_endpoint("quic").expect("a free UDP port");
        let mut args = vec!["router", "--listen", &endpoint, "--certs", certs.to_str().expect("UTF-8 path")];
        args.extend_from_slice(router_args);
        let mut router = Proc::spawn(&dir, "router", &args);
        let deadline = Instant::now() + Duration::from_secs(10);
        while !std::fs::read_to_string(&router.log).unwrap_or_default().contains("strata router: listening on") {
            assert!(router.running(), "the router exited: {}", router.log_text());
            assert!(Instant::now() < deadline, "router did not come up on {endpoint}: {}", router.log_text());
            std::thread::sleep(Duration::from_millis(20));
        }
        Set { procs: Vec::new(), router, endpoint, dir }
    }

    pub fn client(&self) -> Bus {
        Bus::open(&BusOptions::client("lwr", &self.endpoint)).expect("client session")
    }

    /// Starts `strata ROLE --connect ENDPOINT ARGS…`; returns its index in `procs`.
    pub fn spawn(&mut self, name: &str, role: &str, args: &[&str]) -> usize {
        let mut all = vec![role, "--connect", &self.endpoint];
        all.extend_from_slice(args);
        let p = Proc::spawn(&self.dir, name, &all);
        self.procs.push(p);
        self.procs.len() - 1
    }

    /// Starts `strata lwr-sim` (free space) with its start configuration pinned to `q0`, so
    /// that the tests do not depend on the simulator's defaults.
    pub fn sim(&mut self, q0: &[f64], extra: &[&str]) -> usize {
        let list = q0.iter().map(|x| format!("{x:?}")).collect::<Vec<_>>().join(", ");
        let file = self.file("lwr-sim.toml", &format!("q0 = [{list}]\n"));
        let mut args = vec!["--config", file.as_str()];
        args.extend_from_slice(extra);
        self.spawn("lwr-sim", "lwr-sim", &args)
    }

    /// Writes a task config file into the test's directory.
    pub fn file(&self, name: &str, text: &str) -> String {
        let path = self.dir.join(name);
        std::fs::write(&path, text).unwrap();
        path.display().to_string()
    }

    pub fn proc(&mut self, index: usize) -> &mut Proc {
        &mut self.procs[index]
    }
}

impl Drop for Set {
    fn drop(&mut self) {
        while let Some(p) = self.procs.pop() {
            drop(p);
        }
        // Logs stay for a failed test (their tails are printed), go for a passing one.
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

/// What the recorder saw, in arrival order.
#[derive(Debug, Clone)]
#[allow(clippy::large_enum_variant)]
pub enum Ev {
    State(State),
    Command(CommandMsg),
    Status(Status),
    Contribution(String, Contribution),
    TaskErrors(strata_schemas::TaskErrors),
    Alive(String, bool),
}

/// Subscribes to State, Command, Status, TaskErrors, every task's contributions and task
/// liveliness.
pub struct Recorder {
    pub rx: mpsc::Receiver<(Instant, Ev)>,
    _subs: Vec<Subscription>,
}

impl Recorder {
    pub fn new(bus: &Bus) -> Recorder {
        let (tx, rx) = mpsc::channel();
        let mut subs = Vec::new();
        let t = tx.clone();
        subs.push(
            bus.subscribe::<State, _>(&bus.keys().state(), move |r| {
                if let Ok(m) = r.message {
                    let _ = t.send((Instant::now(), Ev::State(m)));
                }
            })
            .unwrap(),
        );
        let t = tx.clone();
        subs.push(
            bus.subscribe::<CommandMsg, _>(&bus.keys().command(), move |r| {
                if let Ok(m) = r.message {
                    let _ = t.send((Instant::now(), Ev::Command(m)));
                }
            })
            .unwrap(),
        );
        let t = tx.clone();
        subs.push(
            bus.subscribe::<Status, _>(&bus.keys().status(), move |r| {
                if let Ok(m) = r.message {
                    let _ = t.send((Instant::now(), Ev::Status(m)));
                }
            })
            .unwrap(),
        );
        let t = tx.clone();
        let keys = bus.keys().clone();
        subs.push(
            bus.subscribe::<Contribution, _>(&bus.keys().all_tasks(), move |r| {
                if let (Some(id), Ok(m)) = (keys.task_id_of(&r.key), r.message) {
                    let _ = t.send((Instant::now(), Ev::Contribution(id.to_owned(), m)));
                }
            })
            .unwrap(),
        );
        let t = tx.clone();
        subs.push(
            bus.subscribe::<strata_schemas::TaskErrors, _>(&bus.keys().task_errors(), move |r| {
                if let Ok(m) = r.message {
                    let _ = t.send((Instant::now(), Ev::TaskErrors(m)));
                }
            })
            .unwrap(),
        );
        let t = tx;
        subs.push(
            bus.watch_alive(Some(strata_bus::Role::Task), move |l| {
                let _ = t.send((Instant::now(), Ev::Alive(l.id, l.alive)));
            })
            .unwrap(),
        );
        Recorder { rx, _subs: subs }
    }

    /// Feeds events to `f` until it returns `Some`, or panics after `timeout`.
    pub fn until<T>(&self, what: &str, timeout: Duration, mut f: impl FnMut(&Instant, &Ev) -> Option<T>) -> T {
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.rx.recv_timeout(left) {
                Ok((at, ev)) => {
                    if let Some(v) = f(&at, &ev) {
                        return v;
                    }
                }
                Err(_) => panic!("{what}: not within {timeout:?}"),
            }
        }
    }

    /// Waits until every id in `ids` has a liveliness token.
    pub fn wait_alive(&self, ids: &[&str], timeout: Duration) {
        let mut seen: Vec<String> = Vec::new();
        self.until(&format!("tokens of {ids:?}"), timeout, |_, ev| {
            if let Ev::Alive(id, true) = ev {
                seen.push(id.clone());
            }
            ids.iter().all(|i| seen.iter().any(|s| s == i)).then_some(())
        });
    }
}

/// Largest |a − b| over two vectors.
pub fn max_diff(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max)
}

/// The (name, pid) of every child a `strata run` wrote into OUT/children.json.
pub fn children(out: &std::path::Path) -> Vec<(String, u32)> {
    let text = std::fs::read_to_string(out.join("children.json")).unwrap_or_else(|_| "[]".into());
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    v.as_array()
        .unwrap()
        .iter()
        .map(|c| (c["name"].as_str().unwrap().to_owned(), c["pid"].as_u64().unwrap() as u32))
        .collect()
}

/// A pid that still exists and is not a zombie.
pub fn alive(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Ok(stat) => !stat.rsplit(')').next().unwrap_or("").trim_start().starts_with('Z'),
        Err(_) => false,
    }
}

/// Every pid gone within 3 s (the kernel may take a moment to tear down); otherwise
/// kills the rest and fails naming them.
pub fn assert_gone(pids: &[(String, u32)]) {
    let deadline = Instant::now() + Duration::from_secs(3);
    loop {
        let left: Vec<_> = pids.iter().filter(|(_, p)| alive(*p)).collect();
        if left.is_empty() {
            return;
        }
        if Instant::now() > deadline {
            for (_, p) in &left {
                let _ = Command::new("kill").args(["-9", &p.to_string()]).status();
            }
            panic!("processes still alive: {left:?}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The example `name` of this build: `target/PROFILE/examples/NAME`, next to the `deps/`
/// directory holding the test executable. `cargo test` builds examples; when only some
/// tests were selected (`cargo test --test hosts`) and it is missing, it is built here with
/// `cargo build --example NAME --profile test` (same target directory; `cargo test` builds
/// examples with the test profile too). Parallel tests wait for one build.
pub fn example_bin(name: &str) -> PathBuf {
    static BUILDING: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _one = BUILDING.lock().unwrap_or_else(|e| e.into_inner());
    let exe = std::env::current_exe().expect("current_exe");
    let profile_dir = exe.parent().and_then(|deps| deps.parent()).expect("test executable in target/PROFILE/deps/");
    let bin = profile_dir.join("examples").join(name);
    if bin.exists() {
        return bin;
    }
    let target_dir = profile_dir.parent().expect("target directory");
    let profile = match profile_dir.file_name().and_then(|n| n.to_str()) {
        // `cargo test` builds examples with the test profile (into target/debug), so the
        // crates this needs are those the tests were built with.
        Some("debug") => "test",
        Some(other) => other,
        None => panic!("profile directory of {}", exe.display()),
    };
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let manifest = concat!(env!("CARGO_MANIFEST_DIR"), "/Cargo.toml");
    eprintln!("{} is missing, building it", bin.display());
    let status = Command::new(cargo)
        .args(["build", "--example", name, "--profile", profile, "--manifest-path", manifest, "--target-dir"])
        .arg(target_dir)
        .status()
        .unwrap_or_else(|e| panic!("cargo build --example {name}: {e}"));
    assert!(status.success() && bin.exists(), "cargo build --example {name} failed ({status})");
    bin
}
