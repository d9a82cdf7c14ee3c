//! `strata run deploy/<set>.toml [--lockstep] [--duration S] [--out DIR]` (DESIGN §6):
//! validates a deploy file, writes every component's config into `DIR/config/`, starts
//! router, hardware, tasks, the set's estimator (if it has an `[estimator]`) and combiner
//! as child processes (each in its own process group, stderr to `DIR/logs/<name>.log`),
//! shows progress from its own bus subscriptions, stops every child (SIGTERM, then SIGKILL
//! after a grace period) and writes `DIR/metrics.json`; door and drawer sets also
//! `DIR/mechanism.csv` and `DIR/mechanism.png` ([`mechanism`]).
//!
//! Also in `DIR`: `recording.mcap`, every message of the run ([`record`]); PNG plots of
//! force, task errors, ‖q̇_v‖ and joints ([`series`], [`plot`]); `endpoint`, the router of
//! the set, where `strata add-task` / `strata remove-task` reach it ([`control`]).
//! `--set KEY=VALUE` changes the deploy file before it is checked ([`overrides`]);
//! `strata experiment` sweeps it ([`experiment`]).
//!
//! Exit status: 0 the run reached its duration; 1 a child exited on its own (named, with
//! the tail of its log) or the set could not be started — except the estimator, whose
//! tasks fall back to zero force: its exit is reported, counted (`estimator_exits`) and
//! the run goes on; 2 the deploy file or an option is invalid (nothing was started); 130
//! stopped by SIGINT/SIGTERM before the end.

pub mod accuracy;
pub mod control;
pub mod deploy;
pub mod experiment;
pub mod mechanism;
pub mod overrides;
pub mod plot;
pub mod record;
pub mod series;

use deploy::Deploy;
use std::collections::{BTreeMap, BTreeSet};
use std::fs::File;
use std::io::IsTerminal;
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitCode, Stdio};
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use strata_bus::{Bus, BusOptions, Role};
use strata_schemas::{State, Status, Truth};

/// Options of `strata run`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The deploy file (TOML; see deploy/surface_tracking.toml).
    #[arg(value_name = "FILE")]
    pub file: PathBuf,
    /// Lockstep: the simulator waits for every command and the combiner for every task
    /// (deterministic runs).
    #[arg(long)]
    pub lockstep: bool,
    /// Simulated seconds to run (default: the file's duration_s).
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
    /// Output directory [default: out/<name>].
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// How the cycle's components link: `mesh` = hardware, tasks and combiner as zenoh
    /// peers linked directly (the router still carries discovery, liveliness and
    /// everything else), which shortens the cycle (README, cycle benchmark);
    /// `router` = every component a client of the router.
    #[arg(long, value_name = "TOPOLOGY", default_value = "mesh", value_parser = ["mesh", "router"])]
    pub topology: String,
    /// Run every child under SCHED_FIFO at PRIO (1–99; needs root or CAP_SYS_NICE).
    #[arg(long, value_name = "PRIO", value_parser = clap::value_parser!(u8).range(1..=99))]
    pub rt_priority: Option<u8>,
    /// Pin every child to these CPUs (e.g. `1` or `0,2-3`).
    #[arg(long, value_name = "LIST")]
    pub cpus: Option<strata_runtime::realtime::CpuList>,
    /// DIR/recording.mcap: `json` = every message raw (strata-bincode) and decoded as
    /// JSON (Foxglove plots it), `raw` = raw only, `off` = none.
    #[arg(long, value_name = "MODE", default_value = "json", value_parser = ["json", "raw", "off"])]
    pub record: String,
    /// Do not write the PNG plots.
    #[arg(long)]
    pub no_plots: bool,
    /// Change one value of the deploy file before it is checked, e.g.
    /// `hardware.controller.stiffness=[800,800,800,800,800,800,800]` or
    /// `task.circle.gain=5.0` (a task by its id). VALUE is TOML; a bare word is a string
    /// (`task.wrench_x.feedback=model_damped`). Repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}

/// Grace period between SIGTERM and SIGKILL.
const GRACE: Duration = Duration::from_secs(3);
/// How long the set may take to publish its first State.
const START_TIMEOUT: Duration = Duration::from_secs(60);

/// A child process in its own process group.
struct Child_ {
    name: String,
    child: Child,
    log: PathBuf,
    exited: Option<std::process::ExitStatus>,
}

impl Child_ {
    fn spawn(exe: &Path, name: &str, args: &[String], logs: &Path) -> Result<Child_, String> {
        let log = logs.join(format!("{name}.log"));
        let err = File::create(&log).map_err(|e| format!("{}: {e}", log.display()))?;
        let mut cmd = Command::new(exe);
        cmd.args(args).stdin(Stdio::null()).stdout(Stdio::null()).stderr(err);
        {
            use std::os::unix::process::CommandExt;
            // Own process group: a terminal's Ctrl-C reaches only the launcher, which
            // then stops the children in order.
            cmd.process_group(0);
            #[cfg(target_os = "linux")]
            unsafe {
                // Should the launcher itself be killed, the kernel kills the children.
                cmd.pre_exec(|| {
                    libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
                    Ok(())
                });
            }
        }
        let child = cmd.spawn().map_err(|e| format!("cannot start {name}: {e}"))?;
        Ok(Child_ { name: name.into(), child, log, exited: None })
    }

    fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Has it exited (reaped)?
    fn poll(&mut self) -> Option<std::process::ExitStatus> {
        if self.exited.is_none() {
            if let Ok(Some(s)) = self.child.try_wait() {
                self.exited = Some(s);
            }
        }
        self.exited
    }

    fn signal(&self, sig: i32) {
        if self.exited.is_none() {
            // The whole group (the child is its leader), then the child itself.
            unsafe {
                libc::kill(-(self.pid() as i32), sig);
                libc::kill(self.pid() as i32, sig);
            }
        }
    }

    fn tail(&self, n: usize) -> Vec<String> {
        let text = std::fs::read_to_string(&self.log).unwrap_or_default();
        let lines: Vec<&str> = text.lines().collect();
        lines[lines.len().saturating_sub(n)..].iter().map(|s| s.to_string()).collect()
    }
}

/// SIGTERM to all, wait up to GRACE, SIGKILL the rest, reap all.
fn stop_all(children: &mut [Child_]) {
    for c in children.iter_mut() {
        c.poll();
        c.signal(libc::SIGTERM);
    }
    let deadline = Instant::now() + GRACE;
    while Instant::now() < deadline && children.iter_mut().any(|c| c.poll().is_none()) {
        std::thread::sleep(Duration::from_millis(20));
    }
    for c in children.iter_mut() {
        if c.poll().is_none() {
            eprintln!("strata run: {} did not stop within {GRACE:?}; killing it", c.name);
            c.signal(libc::SIGKILL);
            if let Ok(s) = c.child.wait() {
                c.exited = Some(s);
            }
        }
    }
}

/// What the launcher's own subscriptions saw.
#[derive(Default)]
struct Monitor {
    time: f64,
    states: u64,
    hardware_rejected: u64,
    status: Option<Status>,
    alive: BTreeSet<String>,
    contact_force_x: f64,
    force_sq: f64,
    force_sum: f64,
    force_n: u64,
    force_positive: u64,
    force_min: f64,
    force_max: f64,
    /// seq of the first State at or past the end / the settling time.
    end_seq: Option<u64>,
    settle_seq: Option<u64>,
    /// States with time ≤ duration.
    ticks: u64,
    /// Per task: priority and (state_seq, error_norm) of every contribution.
    contributions: BTreeMap<String, (u32, BTreeMap<u64, f64>)>,
    /// Newest State and Truth seq seen (a repeated seq is counted once).
    last_state_seq: Option<u64>,
    last_truth_seq: Option<u64>,
    /// Tool pose against σ_d, q̇_v jumps, joint limits, contact (every set).
    accuracy: Option<Arc<Mutex<accuracy::Accuracy>>>,
    /// Door or drawer figures (sets with such a scene).
    mechanism: Option<Arc<Mutex<mechanism::Tracker>>>,
    /// Times the estimator child exited (a fault the set rides out: its tasks fall back).
    estimator_exits: u64,
    /// Time series for the plots.
    series: Option<Arc<Mutex<series::RunSeries>>>,
    /// DIR/recording.mcap, once closed.
    recording: Option<Result<record::Summary, String>>,
    /// Tasks started by `strata add-task` / stopped by `strata remove-task`.
    added_tasks: Vec<String>,
    removed_tasks: Vec<String>,
}

fn fail(message: String) -> ExitCode {
    eprintln!("strata run: {message}");
    ExitCode::from(1)
}

pub fn run(args: Args) -> ExitCode {
    let (set, deploy_text) = match overrides::load(&args.file, &args.set) {
        Ok(d) => d,
        Err(message) => {
            eprintln!("strata run: {message}");
            return ExitCode::from(2);
        }
    };
    let duration = args.duration.unwrap_or(set.duration_s);
    if !(duration.is_finite() && duration > 0.0) {
        eprintln!("strata run: --duration: expected a positive number of seconds, found {duration}");
        return ExitCode::from(2);
    }
    let out = args.out.clone().unwrap_or_else(|| Path::new("out").join(&set.name));
    let (config_dir, logs) = (out.join("config"), out.join("logs"));
    for d in [&config_dir, &logs] {
        if let Err(e) = std::fs::create_dir_all(d) {
            return fail(format!("{}: {e}", d.display()));
        }
    }
    // Configs.
    let hw_path = config_dir.join("hardware.toml");
    let mut writes = vec![(hw_path.clone(), set.hardware_text.clone())];
    // The deploy file as run (with its --set overrides applied).
    writes.push((config_dir.join("deploy.toml"), deploy_text));
    let mut task_paths = Vec::new();
    for t in &set.tasks {
        let p = config_dir.join(format!("{}.toml", t.id));
        writes.push((p.clone(), t.text.clone()));
        task_paths.push((t.id.clone(), p));
    }
    if let Some((_, text)) = &set.estimator {
        writes.push((config_dir.join("estimator.toml"), text.clone()));
    }
    for (p, text) in &writes {
        if let Err(e) = std::fs::write(p, text) {
            return fail(format!("{}: {e}", p.display()));
        }
    }
    let exe = match std::env::current_exe() {
        Ok(e) => e,
        Err(e) => return fail(format!("cannot find the strata binary: {e}")),
    };
    let stop = match strata_runtime::stop_flag() {
        Ok(s) => s,
        Err(e) => return fail(e.to_string()),
    };
    let wall0 = Instant::now();
    let mut children: Vec<Child_> = Vec::new();
    let result = drive(&args, &set, duration, &exe, &out, &logs, &hw_path, &task_paths, &stop, &mut children, wall0);
    // Components first (so none sees the router vanish), then the router.
    let n = children.len();
    if n > 1 {
        stop_all(&mut children[1..]);
    }
    if n > 0 {
        stop_all(&mut children[..1]);
    }
    let (outcome, code, monitor) = result;
    let wall = wall0.elapsed().as_secs_f64();
    if let Some(m) = &monitor {
        let mut metrics = metrics_json(&set, &args, duration, wall, &outcome, m);
        if let (Some(a), Some(obj)) = (&m.accuracy, metrics.as_object_mut()) {
            if let serde_json::Value::Object(more) = a.lock().unwrap().json() {
                obj.extend(more);
            }
        }
        if let Some(t) = &m.mechanism {
            let t = t.lock().unwrap();
            if let Some(obj) = metrics.as_object_mut() {
                obj.extend(t.metrics());
                obj.insert("estimator_exits".into(), serde_json::json!(m.estimator_exits));
            }
            let csv = out.join("mechanism.csv");
            if let Err(e) = std::fs::write(&csv, t.csv()) {
                eprintln!("strata run: {}: {e}", csv.display());
            }
        }
        extra_outputs(&set, &out, m, &mut metrics, args.no_plots);
        if let Some(o) = metrics.as_object_mut() {
            o.insert("overrides".into(), serde_json::json!(args.set));
        }
        if let (Some(t), false) = (&m.mechanism, args.no_plots) {
            match t.lock().unwrap().write_plot(&out) {
                Ok(p) => {
                    if let Some(obj) = metrics.as_object_mut() {
                        let name = serde_json::json!(p.file_name().map(|f| f.to_string_lossy().into_owned()));
                        match obj.get_mut("plots").and_then(|v| v.as_array_mut()) {
                            Some(list) => list.push(name),
                            None => {
                                obj.insert("plots".into(), serde_json::json!([name]));
                            }
                        }
                    }
                }
                Err(e) => eprintln!("strata run: plots: {e}"),
            }
        }
        let path = out.join("metrics.json");
        match std::fs::write(&path, serde_json::to_string_pretty(&metrics).unwrap() + "\n") {
            Ok(()) => eprintln!("strata run: {outcome}; wrote {} (wall {wall:.1} s)", path.display()),
            Err(e) => eprintln!("strata run: {}: {e}", path.display()),
        }
    } else {
        eprintln!("strata run: {outcome}");
    }
    code
}

#[allow(clippy::too_many_arguments)]
fn drive(
    args: &Args,
    set: &Deploy,
    duration: f64,
    exe: &Path,
    out: &Path,
    logs: &Path,
    hw_path: &Path,
    task_paths: &[(String, PathBuf)],
    stop: &std::sync::atomic::AtomicBool,
    children: &mut Vec<Child_>,
    wall0: Instant,
) -> (String, ExitCode, Option<Monitor>) {
    let failed = |m: String| (m, ExitCode::from(1), None);
    let port = match TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr()) {
        Ok(a) => a.port(),
        Err(e) => return failed(format!("no free loopback port: {e}")),
    };
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let s = |v: &str| v.to_owned();
    let mut router = vec![s("router"), s("--listen"), endpoint.clone()];
    router.extend(scheduling_args(args));
    match Child_::spawn(exe, "router", &router, logs) {
        Ok(c) => children.push(c),
        Err(e) => return failed(e),
    }
    write_children(out, children);
    let deadline = Instant::now() + Duration::from_secs(10);
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        if children[0].poll().is_some() || Instant::now() > deadline {
            return failed(format!("the router did not come up on {endpoint}; {}", tail_text(&children[0])));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    // Our own subscriptions, before anything publishes.
    let bus = match Bus::open(&BusOptions::client("lwr", &endpoint)) {
        Ok(b) => b,
        Err(e) => return failed(format!("cannot open a bus session: {e}")),
    };
    // The recording first, so that it holds every message from the first State on.
    let recorder = if args.record == "off" {
        None
    } else {
        let meta = BTreeMap::from([
            ("scenario".to_owned(), set.name.clone()),
            ("deploy_file".to_owned(), args.file.display().to_string()),
            ("lockstep".to_owned(), args.lockstep.to_string()),
            ("duration_s".to_owned(), duration.to_string()),
        ]);
        match record::Recorder::create(&out.join("recording.mcap"), args.record == "json", meta) {
            Ok(r) => Some(r),
            Err(e) => return failed(e),
        }
    };
    let recording_sub = match &recorder {
        Some(r) => match bus.subscribe_raw(&bus.keys().all(), r.sink()) {
            Ok(sub) => Some(sub),
            Err(e) => return failed(format!("cannot subscribe: {e}")),
        },
        None => None,
    };
    let _ = std::fs::write(out.join("endpoint"), format!("{endpoint}\n"));
    let (control_tx, control_rx) = std::sync::mpsc::channel();
    let control_services = match control::serve(&bus, control_tx) {
        Ok(v) => v,
        Err(e) => return failed(format!("cannot declare the control queryables: {e}")),
    };
    let monitor = Arc::new(Mutex::new(Monitor::default()));
    let settle = set.settle_s;
    let target = set.force_target_n;
    let mut subs = Vec::new();
    let m = monitor.clone();
    subs.push(bus.subscribe::<State, _>(&bus.keys().state(), move |r| {
        if let Ok(st) = r.message {
            let mut m = m.lock().unwrap();
            m.time = m.time.max(st.time);
            m.states += 1;
            if m.last_state_seq.is_some_and(|s| st.seq <= s) {
                return;
            }
            m.last_state_seq = Some(st.seq);
            if st.time <= duration + 1e-9 {
                m.ticks += 1;
            }
            if m.end_seq.is_none() && st.time >= duration - 1e-9 {
                m.end_seq = Some(st.seq);
            }
            if m.settle_seq.is_none() && st.time >= settle - 1e-9 {
                m.settle_seq = Some(st.seq);
            }
            if st.flags & State::COMMAND_REJECTED != 0 {
                m.hardware_rejected += 1;
            }
        }
    }));
    let m = monitor.clone();
    subs.push(bus.subscribe::<Status, _>(&bus.keys().status(), move |r| {
        if let Ok(st) = r.message {
            m.lock().unwrap().status = Some(st);
        }
    }));
    let m = monitor.clone();
    subs.push(bus.subscribe::<Truth, _>(&bus.keys().truth(), move |r| {
        if let Ok(t) = r.message {
            let f: f64 = t.contacts.iter().map(|c| c.force[0]).sum();
            let mut m = m.lock().unwrap();
            if m.last_truth_seq.is_some_and(|s| t.seq <= s) {
                return;
            }
            m.last_truth_seq = Some(t.seq);
            m.contact_force_x = f;
            if t.time >= settle && t.time <= duration + 1e-9 {
                if let Some(target) = target {
                    m.force_sq += (f - target) * (f - target);
                }
                m.force_sum += f;
                m.force_n += 1;
                if f > 0.0 {
                    m.force_positive += 1;
                }
                if m.force_n == 1 {
                    (m.force_min, m.force_max) = (f, f);
                }
                m.force_min = m.force_min.min(f);
                m.force_max = m.force_max.max(f);
            }
        }
    }));
    let m = monitor.clone();
    subs.push(bus.subscribe::<strata_schemas::Contribution, _>(&bus.keys().all_tasks(), move |r| {
        if let Ok(c) = r.message {
            let mut m = m.lock().unwrap();
            let e = m.contributions.entry(c.task_id.clone()).or_insert((c.priority, BTreeMap::new()));
            e.0 = c.priority;
            e.1.insert(c.state_seq, c.error_norm);
        }
    }));
    let m = monitor.clone();
    let alive = bus.watch_alive(Some(Role::Task), move |l| {
        let mut m = m.lock().unwrap();
        if l.alive {
            m.alive.insert(l.id);
        } else {
            m.alive.remove(&l.id);
        }
    });
    let mut subs: Vec<_> = match subs.into_iter().collect::<Result<Vec<_>, _>>() {
        Ok(v) => v,
        Err(e) => return failed(format!("cannot subscribe: {e}")),
    };
    let acc = Arc::new(Mutex::new(accuracy::Accuracy::new(set, duration)));
    match accuracy::subscribe(&bus, &acc) {
        Ok(v) => subs.extend(v),
        Err(e) => return failed(format!("cannot subscribe: {e}")),
    }
    monitor.lock().unwrap().accuracy = Some(acc);
    let run_series = Arc::new(Mutex::new(series::RunSeries::new(duration)));
    match series::subscribe(&bus, &run_series) {
        Ok(v) => subs.extend(v),
        Err(e) => return failed(format!("cannot subscribe: {e}")),
    }
    monitor.lock().unwrap().series = Some(run_series);
    match mechanism::Tracker::for_set(&set.hardware_text, set.estimator.as_ref().map(|e| e.0.clone()), duration) {
        Ok(Some(t)) => {
            let t = Arc::new(Mutex::new(t));
            match mechanism::subscribe(&bus, &t) {
                Ok(v) => subs.extend(v),
                Err(e) => return failed(format!("cannot subscribe: {e}")),
            }
            monitor.lock().unwrap().mechanism = Some(t);
        }
        Ok(None) => {}
        Err(e) => return failed(format!("the door/drawer truth: {e}")),
    }
    let alive = match alive {
        Ok(a) => a,
        Err(e) => return failed(format!("cannot watch liveliness: {e}")),
    };
    // The set. In a mesh the hardware and the combiner listen on their own ports and the
    // cycle's other ends link to them directly.
    let ep = || [s("--connect"), endpoint.clone()];
    let mesh = (args.topology == "mesh").then(|| (free_endpoint(), free_endpoint()));
    let mut sim = vec![s("lwr-sim")];
    sim.extend(ep());
    if let Some((hw, _)) = &mesh {
        sim.extend([s("--listen"), hw.clone()]);
    }
    sim.extend([s("--config"), hw_path.display().to_string()]);
    if args.lockstep {
        sim.push(s("--lockstep"));
    }
    let mut specs = vec![(s("lwr-sim"), sim)];
    for (id, p) in task_paths {
        let mut a = vec![s("task")];
        a.extend(ep());
        if let Some((hw, comb)) = &mesh {
            a.extend([s("--connect"), hw.clone(), s("--connect"), comb.clone()]);
        }
        a.extend([s("--config"), p.display().to_string()]);
        if args.lockstep {
            a.push(s("--lockstep"));
        }
        specs.push((format!("task-{id}"), a));
    }
    if set.estimator.is_some() {
        let mut a = vec![s("estimator")];
        a.extend(ep());
        if let Some((hw, _)) = &mesh {
            a.extend([s("--connect"), hw.clone()]);
        }
        a.extend([s("--config"), out.join("config").join("estimator.toml").display().to_string()]);
        specs.push((s("estimator"), a));
    }
    let mut comb = vec![s("combiner")];
    comb.extend(ep());
    if let Some((hw, comb_ep)) = &mesh {
        comb.extend([s("--listen"), comb_ep.clone(), s("--connect"), hw.clone()]);
    }
    comb.extend([s("--method"), set.method.clone(), s("--max-age"), set.max_age.to_string(), s("--blend-s"), format!("{:?}", set.blend_s)]);
    if args.lockstep {
        comb.push(s("--lockstep"));
        for (id, _) in task_paths {
            comb.extend([s("--expect"), id.clone()]);
        }
    }
    specs.push((s("combiner"), comb));
    for (_, a) in &mut specs {
        a.extend(scheduling_args(args));
    }
    for (name, a) in &specs {
        match Child_::spawn(exe, name, a, logs) {
            Ok(c) => children.push(c),
            Err(e) => return failed(e),
        }
    }
    write_children(out, children);
    eprintln!(
        "strata run: {} ({} task{}{}) on {endpoint}; logs in {}",
        set.name,
        task_paths.len(),
        if task_paths.len() == 1 { "" } else { "s" },
        if args.lockstep { ", lockstep" } else { "" },
        logs.display()
    );
    let tty = std::io::stderr().is_terminal();
    let mut last_print = Instant::now() - Duration::from_secs(10);
    let progress = |m: &Monitor, end: bool| {
        let (cycles, misses) = m.status.as_ref().map(|s| (s.cycles, s.deadline_misses)).unwrap_or((0, 0));
        let line = format!(
            "t {:6.2}/{:.2} s  cycles {cycles}  tasks {}  deadline misses {misses}  contact {:6.2} N",
            m.time.min(duration),
            duration,
            m.alive.len(),
            m.contact_force_x
        );
        if tty {
            eprint!("\r{line}\x1b[K{}", if end { "\n" } else { "" });
        } else {
            eprintln!("{line}");
        }
    };
    eprintln!("strata run: change the running set with `strata add-task FILE.toml --run {}` / `strata remove-task ID --run {}`", out.display(), out.display());
    let mut estimator_reported = false;
    // The recorder that still waits for the Model (None once recorded, or not recording).
    let mut model_recorder = recorder.as_ref();
    // Children stopped on request (remove-task): their exit is no failure.
    let mut retired: BTreeSet<usize> = BTreeSet::new();
    let (outcome, code) = loop {
        std::thread::sleep(Duration::from_millis(20));
        while let Ok(request) = control_rx.try_recv() {
            control_request(request, args, exe, &endpoint, out, logs, children, &mut retired, &monitor);
        }
        if stop.load(Ordering::SeqCst) {
            progress(&monitor.lock().unwrap(), true);
            break (format!("interrupted at t = {:.2} s", monitor.lock().unwrap().time), ExitCode::from(130));
        }
        let done = monitor.lock().unwrap().time >= duration - 1e-9;
        if done {
            progress(&monitor.lock().unwrap(), true);
            break (s("completed"), ExitCode::SUCCESS);
        }
        let mut exited: Vec<usize> = (0..children.len()).filter(|&i| children[i].poll().is_some() && !retired.contains(&i)).collect();
        // The estimator may die: its tasks fall back to σ_d = 0 and the set holds (issue
        // 6), so the run goes on; it is reported once and counted in metrics.json.
        if let Some(k) = exited.iter().position(|&i| children[i].name == "estimator") {
            let c = &children[exited[k]];
            if !estimator_reported {
                estimator_reported = true;
                monitor.lock().unwrap().estimator_exits += 1;
                eprintln!("strata run: the estimator (pid {}) exited ({}); its tasks fall back to zero force, the run goes on", c.pid(), c.exited.unwrap());
            }
            exited.remove(k);
        }
        if let Some(&i) = exited.first() {
            progress(&monitor.lock().unwrap(), true);
            let c = &children[i];
            let status = c.exited.unwrap();
            eprintln!("strata run: {} (pid {}) exited on its own ({status}) before the end; last lines of {}:", c.name, c.pid(), c.log.display());
            for l in c.tail(15) {
                eprintln!("    {l}");
            }
            break (format!("failed: {} exited on its own ({status})", c.name), ExitCode::from(1));
        }
        if let Some(r) = model_recorder.filter(|_| monitor.lock().unwrap().states > 0) {
            model_recorder = None;
            record_model(&bus, r);
        }
        {
            let m = monitor.lock().unwrap();
            if m.states == 0 && wall0.elapsed() > START_TIMEOUT {
                drop(m);
                break (format!("failed: no State from lwr-sim within {START_TIMEOUT:?}"), ExitCode::from(1));
            }
            if last_print.elapsed() > if tty { Duration::from_millis(200) } else { Duration::from_secs(2) } {
                progress(&m, false);
                last_print = Instant::now();
            }
        }
    };
    // Stop the components while our session still works, then leave.
    let n = children.len();
    stop_all(&mut children[1..n]);
    drop(control_services);
    drop(alive);
    drop(subs);
    drop(recording_sub);
    drop(bus);
    let recording = recorder.map(|r| r.finish());
    let mut m = std::mem::take(&mut *monitor.lock().unwrap());
    m.recording = recording;
    (outcome, code, Some(m))
}

/// Asks the hardware for its Model (a queryable, so the recording's subscription does not
/// see it) and records the answer on its key; a missing answer is reported, not fatal.
fn record_model(bus: &Bus, recorder: &record::Recorder) {
    let key = bus.keys().model();
    match bus.query::<strata_schemas::Model>(&key, Duration::from_secs(2)) {
        Ok(Some(Ok(model))) => recorder.record(&key, strata_schemas::encode(&model)),
        Ok(Some(Err(e))) => eprintln!("strata run: the Model on {key} does not decode ({e}); it is not in the recording"),
        Ok(None) => eprintln!("strata run: no answer on {key} within 2 s; the Model is not in the recording"),
        Err(e) => eprintln!("strata run: cannot query {key} ({e}); the Model is not in the recording"),
    }
}

/// One `strata add-task` / `strata remove-task` request, in the main loop (which owns
/// the children).
#[allow(clippy::too_many_arguments)]
fn control_request(
    request: control::Request,
    args: &Args,
    exe: &Path,
    endpoint: &str,
    out: &Path,
    logs: &Path,
    children: &mut Vec<Child_>,
    retired: &mut BTreeSet<usize>,
    monitor: &Mutex<Monitor>,
) {
    let running = |children: &mut Vec<Child_>, name: &str| children.iter_mut().position(|c| c.name == name && c.poll().is_none());
    match request {
        control::Request::Add { id, text, reply } => {
            let name = format!("task-{id}");
            let result = if running(children, &name).is_some() {
                Err(format!("add-task: a task '{id}' is already running; give another --id"))
            } else {
                let path = out.join("config").join(format!("{id}.toml"));
                let mut a =
                    vec!["task".to_owned(), "--connect".into(), endpoint.into(), "--config".into(), path.display().to_string(), "--id".into(), id.clone()];
                if args.lockstep {
                    a.push("--lockstep".into());
                }
                std::fs::write(&path, &text)
                    .map_err(|e| format!("add-task: {}: {e}", path.display()))
                    .and_then(|()| Child_::spawn(exe, &name, &a, logs))
                    .map(|c| {
                        let msg = format!("started task {id} (pid {}; log {})", c.pid(), c.log.display());
                        children.push(c);
                        write_children(out, children);
                        monitor.lock().unwrap().added_tasks.push(id.clone());
                        msg
                    })
            };
            match &result {
                Ok(m) => eprintln!("strata run: {m}"),
                Err(e) => eprintln!("strata run: {e}"),
            }
            let _ = reply.send(result);
        }
        control::Request::Remove { id, reply } => {
            let result = match running(children, &format!("task-{id}")) {
                None => Err(format!("remove-task: no running task '{id}'")),
                Some(i) => {
                    retired.insert(i);
                    stop_all(std::slice::from_mut(&mut children[i]));
                    monitor.lock().unwrap().removed_tasks.push(id.clone());
                    Ok(format!("stopped task {id} ({})", children[i].exited.map(|s| s.to_string()).unwrap_or_default()))
                }
            };
            match &result {
                Ok(m) => eprintln!("strata run: {m}"),
                Err(e) => eprintln!("strata run: {e}"),
            }
            let _ = reply.send(result);
        }
    }
}

/// Recording summary, plots and tasks added during the run (into metrics.json).
fn extra_outputs(set: &Deploy, out: &Path, m: &Monitor, metrics: &mut serde_json::Value, no_plots: bool) {
    let Some(obj) = metrics.as_object_mut() else { return };
    match &m.recording {
        Some(Ok(r)) => {
            if r.dropped > 0 {
                eprintln!("strata run: the recording dropped {} of {} messages (the writer fell behind)", r.dropped, r.dropped + r.messages);
            }
            obj.insert(
                "recording".into(),
                serde_json::json!({"file": r.path.display().to_string(), "messages": r.messages, "dropped": r.dropped, "topics": r.per_topic}),
            );
        }
        Some(Err(e)) => eprintln!("strata run: recording: {e}"),
        None => {}
    }
    // Tasks that joined with `strata add-task`: the same per-task figures.
    if let Some(serde_json::Value::Object(tasks)) = obj.get_mut("tasks") {
        for (id, (priority, samples)) in &m.contributions {
            if !tasks.contains_key(id) {
                let n = samples.len();
                let rms = (n > 0).then(|| (samples.values().map(|e| e * e).sum::<f64>() / n as f64).sqrt());
                tasks.insert(id.clone(), serde_json::json!({"priority": priority, "rms_error_norm": rms, "samples": n, "added": true}));
            }
        }
    }
    obj.insert("tasks_added".into(), serde_json::json!(m.added_tasks));
    obj.insert("tasks_removed".into(), serde_json::json!(m.removed_tasks));
    if let Some(s) = &m.series {
        let csv = out.join("qdot_v.csv");
        if let Err(e) = std::fs::write(&csv, s.lock().unwrap().qdot_v_csv()) {
            eprintln!("strata run: {}: {e}", csv.display());
        }
    }
    if no_plots {
        return;
    }
    if let Some(s) = &m.series {
        match s.lock().unwrap().write_plots(out, set.force_target_n, set.contact_scene) {
            Ok(files) => {
                let names: Vec<String> = files.iter().filter_map(|f| f.file_name()).map(|f| f.to_string_lossy().into_owned()).collect();
                obj.insert("plots".into(), serde_json::json!(names));
            }
            Err(e) => eprintln!("strata run: plots: {e}"),
        }
    }
}

fn tail_text(c: &Child_) -> String {
    format!("last lines of {}:\n    {}", c.log.display(), c.tail(15).join("\n    "))
}

/// DIR/children.json: name and pid of every child started so far.
fn write_children(out: &Path, children: &[Child_]) {
    let list: Vec<_> = children.iter().map(|c| serde_json::json!({"name": c.name, "pid": c.pid()})).collect();
    let _ = std::fs::write(out.join("children.json"), serde_json::to_string_pretty(&list).unwrap() + "\n");
}

fn metrics_json(set: &Deploy, args: &Args, duration: f64, wall: f64, outcome: &str, m: &Monitor) -> serde_json::Value {
    let rms = |sq: f64, n: u64| if n > 0 { Some((sq / n as f64).sqrt()) } else { None };
    let end = m.end_seq.unwrap_or(u64::MAX);
    let settle = m.settle_seq.unwrap_or(u64::MAX);
    let mut tasks = serde_json::Map::new();
    for t in &set.tasks {
        let empty = (t.priority, BTreeMap::new());
        let (priority, samples) = m.contributions.get(&t.id).unwrap_or(&empty);
        let over = |from: u64| {
            // A run shorter than settle_s has nothing after settling.
            let v: Vec<f64> = if from > end { Vec::new() } else { samples.range(from..=end).map(|(_, e)| *e).collect() };
            (rms(v.iter().map(|e| e * e).sum(), v.len() as u64), v.len())
        };
        let (all, n) = over(0);
        let (settled, _) = over(settle);
        tasks.insert(t.id.clone(), serde_json::json!({"priority": priority, "rms_error_norm": all, "rms_error_norm_after_settle": settled, "samples": n}));
    }
    let status = m.status.as_ref();
    let contact = set.contact_scene;
    serde_json::json!({
        "scenario": set.name,
        "file": args.file.display().to_string(),
        "lockstep": args.lockstep,
        "completed": outcome == "completed",
        "outcome": outcome,
        "duration_s": duration,
        "simulated_s": m.time,
        "wall_s": wall,
        "cycles": m.ticks,
        "combiner_cycles": status.map(|s| s.cycles).unwrap_or(0),
        "deadline_misses": status.map(|s| s.deadline_misses).unwrap_or(0),
        "rejected_inputs": status.map(|s| s.rejected_total).unwrap_or(0),
        "hardware_rejected_commands": m.hardware_rejected,
        "settle_s": set.settle_s,
        "force_target_n": if contact { set.force_target_n } else { None },
        "force_rms_error_n": if contact && set.force_target_n.is_some() { rms(m.force_sq, m.force_n) } else { None },
        "force_mean_n": if contact && m.force_n > 0 { Some(m.force_sum / m.force_n as f64) } else { None },
        "force_min_n": if contact && m.force_n > 0 { Some(m.force_min) } else { None },
        "force_max_n": if contact && m.force_n > 0 { Some(m.force_max) } else { None },
        "contact_fraction": if contact && m.force_n > 0 { Some(m.force_positive as f64 / m.force_n as f64) } else { None },
        "final_contact_force_n": m.contact_force_x,
        "tasks": tasks,
    })
}

/// `--rt-priority` / `--cpus` for a child, as given to `strata run`.
fn scheduling_args(args: &Args) -> Vec<String> {
    let mut a = Vec::new();
    if let Some(p) = args.rt_priority {
        a.extend(["--rt-priority".to_owned(), p.to_string()]);
    }
    if let Some(cpus) = &args.cpus {
        a.extend(["--cpus".to_owned(), cpus.0.iter().map(|c| c.to_string()).collect::<Vec<_>>().join(",")]);
    }
    a
}

/// A loopback endpoint on a port that was free a moment ago.
fn free_endpoint() -> String {
    let port = TcpListener::bind("127.0.0.1:0").map(|l| l.local_addr().map(|a| a.port()));
    match port {
        Ok(Ok(port)) => format!("tcp/127.0.0.1:{port}"),
        _ => "tcp/127.0.0.1:0".to_owned(),
    }
}
