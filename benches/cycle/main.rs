//! Cycle benchmark: live sets of 1, 4, 16 and 64 task processes around
//! a router, `strata lwr-sim` and `strata combiner`, at 500 Hz and 1 kHz in realtime mode,
//! and the same sets in lockstep mode; the raw zenoh round trip through the router as the
//! baseline.
//!
//! `cargo bench --bench cycle -- [--seconds S] [--quick] [--tasks 1,4] [--rates 500,1000|none]
//! [--no-lockstep] [--rt-priority P | --rt-compare P] [--cpus LIST] [--topology T]
//! [--no-probe] [--probe-period US] [--trace-misses N] [--platform-only S] [--goals] [--transport T]
//! [--colocate no|yes|combiner|both|all] [--ring-only S]`
//!
//! `--goals`: the realtime goals of a 4-task set — p99 State → Command ≤ 600 µs and no
//! deadline miss in 60 s at 500 Hz, realtime, mesh, with `--rt-compare`/`--cpus` as given —
//! and a verdict for each.
//!
//! `--rt-priority P` runs every process (router, hardware, combiner, tasks) under
//! SCHED_FIFO at P (`--rt-priority` of each role); `--rt-compare P` runs every set twice in
//! the same invocation, ordinary scheduling then SCHED_FIFO, so the two can be compared
//! on the same machine at the same time. With either, the bench process (observer and
//! baseline) itself runs at P in both arms, so that the measuring end is the same.
//! `--cpus LIST` pins the realtime arm's processes (and the bench process) to LIST.
//! `--topology router|mesh|both` (default both): `mesh` links hardware, tasks, combiner
//! and the observer directly as zenoh peers (the hardware and the combiner `--listen`,
//! the others `--connect` to them and to the router), as `strata run` does by default, so
//! the cycle's samples skip the router; `router` makes every process a client of the
//! router; `both` runs every set both ways in the same invocation.
//! `--transport tcp|quic|both` (default tcp): `quic` runs the set in the secure profile
//! (docs/SECURITY.md) — a CA and a certificate per process made for the run, mutual TLS
//! over `quic/` on every link, the set's access control at every node — and `both` runs
//! every set over tcp and then over quic in the same invocation, to compare the two. The
//! baseline round trip is measured over each transport given.
//! `--colocate no|yes|combiner|both|all` (default no): `yes` runs a set's tasks in one
//! `strata task` process with a `--config` each (what `strata run --colocate-tasks` does),
//! `combiner` in the combiner's process with a `--task` each (`strata run
//! --colocate-combiner`; the tasks then start anew with the combiner in every mode), `both`
//! runs every set with a process per task and then co-located, `all` all three; the task
//! CPU column is then per task (the task processes' CPU divided by the task count; in the
//! combiner's process it is "—", the combiner's column holding the tasks' CPU too).
//!
//! Cycle latency is measured **at an observer**: this process subscribes to State and
//! Command through the same router and takes, per seq, arrival(Command k) − arrival(State k).
//! Both samples cross the router once more on their way to the observer, so the figure is
//! the State → tasks → combiner → Command path as seen one hop downstream of the hardware
//! (the hop common to both cancels to first order). The combiner's own view (State received
//! → Command published, and its compute time) comes from Status, sampled at 200 Hz.
//!
//! Beside every run (see `platform.rs`): a stall probe per CPU, which tells the machine's
//! own stalls from the software's misses, and each role's CPU time and context switches
//! per cycle. A miss outside every stall is then put down to the hardware when it put that
//! State over 1.5 ticks after the one before (by its own clock, `State.sent_ns`: its tick
//! was late, however fast the answer), to the way when the State put on time reached the
//! observer over half a tick after its put (the hardware's clock and this process's are
//! one machine's), else to a late answer. `STRATA_BENCH_BIN=PATH` runs the sets with another build of `strata`, for
//! an A/B comparison on the same machine at (nearly) the same time.
//!
//! Every process is a guard that is killed and reaped on drop, also on panic.

#[path = "../../tests/common/mod.rs"]
mod common;
mod platform;

use common::{Proc, Set};
use platform::{CpuUse, StallProbe};
use std::collections::BTreeMap;
use std::sync::mpsc;
use std::time::{Duration, Instant};
use strata_bus::{Bus, BusOptions, Role};
use strata_schemas::{Command as CommandMsg, State, Status};

const Q0: [f64; 7] = [0.0, 0.6, 0.0, -1.2, 0.0, 0.8, 0.0];
const STATUS_HZ: &str = "200";

struct Opts {
    seconds: f64,
    settle: f64,
    tasks: Vec<usize>,
    rates: Vec<f64>,
    lockstep: bool,
    /// Scheduling arms: `None` ordinary, `Some(p)` SCHED_FIFO at p.
    arms: Vec<Option<u8>>,
    /// `--cpus` for the realtime arm's processes.
    cpus: Option<String>,
    /// Topologies to run: `false` every process a client of the router, `true` the mesh.
    topologies: Vec<bool>,
    /// Run the platform stall probe beside the sets.
    probe: bool,
    /// How long each probe thread sleeps per round (`--probe-period US`).
    probe_period: Duration,
    /// Print the timeline of the first N missed cycles outside a stall of every run.
    trace_misses: usize,
    /// Only watch the machine for this many seconds (no sets).
    platform_only: Option<f64>,
    /// Only measure the lockstep floor (the three-process ring) for this many seconds.
    ring_only: Option<f64>,
    /// Check the 4-task realtime goals (p99 ≤ 600 µs, no miss) and say whether each is met.
    goals: bool,
    /// Transports to run: `false` plain tcp/, `true` the secure profile (mutual TLS, quic/).
    transports: Vec<bool>,
    /// Where the tasks run, one set each.
    colocated: Vec<Layout>,
}

fn parse_opts() -> Opts {
    let mut o = Opts {
        seconds: 10.0,
        settle: 2.0,
        tasks: vec![1, 4, 16, 64],
        rates: vec![500.0, 1000.0],
        lockstep: true,
        arms: vec![None],
        cpus: None,
        topologies: vec![false, true],
        probe: true,
        probe_period: platform::PROBE_PERIOD,
        trace_misses: 0,
        platform_only: None,
        ring_only: None,
        goals: false,
        transports: vec![false],
        colocated: vec![Layout::Apart],
    };
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut i = 0;
    let mut seconds_given = false;
    let mut quick = false;
    while i < args.len() {
        let next = |i: usize| args.get(i + 1).cloned().unwrap_or_else(|| panic!("{} needs a value", args[i]));
        match args[i].as_str() {
            "--seconds" => {
                o.seconds = next(i).parse().expect("--seconds S");
                seconds_given = true;
                i += 1;
            }
            "--quick" => quick = true,
            "--goals" => o.goals = true,
            "--tasks" => {
                o.tasks = next(i).split(',').map(|s| s.trim().parse().expect("--tasks 1,4,..")).collect();
                i += 1;
            }
            "--rates" => {
                let v = next(i);
                // `none`: lockstep only.
                o.rates = if v == "none" { Vec::new() } else { v.split(',').map(|s| s.trim().parse().expect("--rates 500,1000 or none")).collect() };
                i += 1;
            }
            "--no-lockstep" => o.lockstep = false,
            "--no-probe" => o.probe = false,
            "--probe-period" => {
                let us: u64 = next(i).parse().expect("--probe-period MICROSECONDS");
                assert!((50..=500).contains(&us), "--probe-period {us}: 50 to 500 µs");
                o.probe_period = Duration::from_micros(us);
                i += 1;
            }
            "--platform-only" => {
                o.platform_only = Some(next(i).parse().expect("--platform-only SECONDS"));
                i += 1;
            }
            "--ring-only" => {
                o.ring_only = Some(next(i).parse().expect("--ring-only SECONDS"));
                i += 1;
            }
            "--trace-misses" => {
                o.trace_misses = next(i).parse().expect("--trace-misses N");
                i += 1;
            }
            "--topology" => {
                o.topologies = one_or_both("--topology", &next(i), ["router", "mesh"]);
                i += 1;
            }
            "--transport" => {
                o.transports = one_or_both("--transport", &next(i), ["tcp", "quic"]);
                i += 1;
            }
            "--cpus" => {
                let list = next(i);
                strata_runtime::realtime::parse_cpu_list(&list).unwrap_or_else(|e| panic!("--cpus: {e}"));
                o.cpus = Some(list);
                i += 1;
            }
            "--rt-priority" | "--rt-compare" => {
                let p: u8 = next(i).parse().expect("--rt-priority P (1-99)");
                o.arms = if args[i] == "--rt-priority" { vec![Some(p)] } else { vec![None, Some(p)] };
                i += 1;
            }
            "--colocate" => {
                o.colocated = match next(i).as_str() {
                    "no" => vec![Layout::Apart],
                    "yes" => vec![Layout::Tasks],
                    "combiner" => vec![Layout::Combiner],
                    "both" => vec![Layout::Apart, Layout::Tasks],
                    "all" => vec![Layout::Apart, Layout::Tasks, Layout::Combiner],
                    other => panic!("--colocate no|yes|combiner|both|all, not {other}"),
                };
                i += 1;
            }
            "--bench" => {} // added by cargo bench
            other => eprintln!("cycle bench: ignoring argument {other}"),
        }
        i += 1;
    }
    if o.goals {
        // Issue 4: 4 tasks at 500 Hz for 60 s, realtime, the default (mesh) topology.
        (o.tasks, o.rates, o.lockstep, o.topologies) = (vec![4], vec![500.0], false, vec![true]);
        if !seconds_given {
            o.seconds = 60.0;
        }
    }
    if quick {
        if !seconds_given {
            o.seconds = 3.0;
        }
        o.settle = 1.0;
    }
    o
}

fn list(v: &[f64]) -> String {
    format!("[{}]", v.iter().map(|x| format!("{x:?}")).collect::<Vec<_>>().join(", "))
}

/// Task i of a set: priorities spread over 4 levels (1 + i mod 4); even tasks hold the
/// tool position (pose, 3 rows), odd ones pull the joints to a common target
/// (joint_position, 7 rows), so levels are consistent but not trivially empty.
fn task_toml(i: usize) -> (String, String) {
    let id = format!("t{i:02}");
    let priority = 1 + i % 4;
    let text = if i.is_multiple_of(2) {
        format!("id = \"{id}\"\npriority = {priority}\ntype = \"pose\"\ngain = 5.0\n[subspace]\naxes = [0, 1, 2]\n[desired]\nbase = \"initial\"\n")
    } else {
        let target: Vec<f64> = Q0.iter().zip([0.3, 0.0, 0.3, 0.0, 0.3, 0.0, 0.3]).map(|(a, b)| a + b).collect();
        format!("id = \"{id}\"\npriority = {priority}\ntype = \"joint_position\"\ngain = 1.0\n[desired]\nbase = {}\n", list(&target))
    };
    (id, text)
}

/// A loopback endpoint on a port that was free a moment ago: `quic/` when `secure`.
fn free_endpoint(secure: bool) -> String {
    strata_bus::free_loopback_endpoint(if secure { "quic" } else { "tcp" }).expect("a free loopback port")
}

/// The secure profile's files for a set of `n` bench tasks, as `strata certs` makes them
/// for a deploy file: a CA, a key and certificate per identity, and the set's access
/// control (acl.json5), in a fresh directory named by `tag`.
fn bench_certs(tag: &str, n: usize) -> std::path::PathBuf {
    use strata_security::{acl, acl::Members, certs, CertDir};
    let dir = std::env::temp_dir().join(format!("strata-bench-certs-{}-{tag}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let files = CertDir::new(&dir);
    let members = Members { robot: "lwr".into(), tasks: (0..n).map(|i| task_toml(i).0).collect(), estimators: Vec::new() };
    certs::issue_all(&files, &members.identities(), &[]).unwrap_or_else(|e| panic!("bench certificates: {e}"));
    std::fs::write(files.acl(), acl::policy_text(&members, "of the cycle bench")).expect("acl.json5");
    dir
}

/// A session of the bench itself as `identity` (the observer presents the launcher's
/// certificate, which may watch State, Command and Status), mutual TLS with `certs`.
fn bench_bus(mut options: BusOptions, certs: Option<&std::path::Path>, identity: strata_security::Identity) -> Bus {
    if let Some(dir) = certs {
        let security = strata_runtime::SecurityArgs { certs: Some(dir.to_owned()), identity: None, insecure: false };
        options.tls = security
            .tls(&identity)
            .unwrap_or_else(|e| panic!("bench identity {}: {e:?}", identity.common_name()));
    }
    Bus::open(&options).unwrap_or_else(|e| panic!("bench session on {:?}: {e}", options.connect))
}

fn pct(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let idx = ((p / 100.0) * (sorted.len() - 1) as f64).round() as usize;
    sorted[idx.min(sorted.len() - 1)]
}

#[derive(Clone, Copy, Default)]
struct Pcts {
    n: usize,
    p50: f64,
    p99: f64,
    p999: f64,
    max: f64,
}

fn pcts(mut v: Vec<f64>) -> Pcts {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    Pcts { n: v.len(), p50: pct(&v, 50.0), p99: pct(&v, 99.0), p999: pct(&v, 99.9), max: v.last().copied().unwrap_or(f64::NAN) }
}

enum Ev {
    /// seq, the hardware's publication time (`State.sent_ns`), arrival.
    State(u64, u64, Instant),
    Command(u64, Instant),
    Status(Box<Status>, Instant),
    Contribution(String, u64, Instant),
}

/// Subscriptions of the observer; events go into one channel with their arrival time.
struct Observer {
    rx: mpsc::Receiver<Ev>,
    _subs: Vec<strata_bus::Subscription>,
}

impl Observer {
    /// With `trace`, the contributions too (they then also travel to the observer, which
    /// adds a little traffic to the cycle: for `--trace-misses` only).
    fn new(bus: &Bus, trace: bool) -> Observer {
        let (tx, rx) = mpsc::channel();
        let mut subs = Vec::new();
        if trace {
            let t = tx.clone();
            let keys = bus.keys().clone();
            subs.push(
                bus.subscribe::<strata_schemas::Contribution, _>(&bus.keys().all_tasks(), move |r| {
                    let at = Instant::now();
                    if let (Some(id), Ok(m)) = (keys.task_id_of(&r.key), r.message) {
                        let _ = t.send(Ev::Contribution(id.to_owned(), m.state_seq, at));
                    }
                })
                .unwrap(),
            );
        }
        let t = tx.clone();
        let s1 = bus
            .subscribe::<State, _>(&bus.keys().state(), move |r| {
                let at = Instant::now();
                if let Ok(m) = r.message {
                    let _ = t.send(Ev::State(m.seq, m.sent_ns, at));
                }
            })
            .unwrap();
        let t = tx.clone();
        let s2 = bus
            .subscribe::<CommandMsg, _>(&bus.keys().command(), move |r| {
                let at = Instant::now();
                if let Ok(m) = r.message {
                    let _ = t.send(Ev::Command(m.seq, at));
                }
            })
            .unwrap();
        let t = tx;
        let s3 = bus
            .subscribe::<Status, _>(&bus.keys().status(), move |r| {
                let at = Instant::now();
                if let Ok(m) = r.message {
                    let _ = t.send(Ev::Status(Box::new(m), at));
                }
            })
            .unwrap();
        subs.extend([s1, s2, s3]);
        Observer { rx, _subs: subs }
    }

    fn drain(&self) {
        while self.rx.try_recv().is_ok() {}
    }

    /// Reads events until a Status lists `n` tasks (true) or `deadline` passes (false).
    fn drain_until_status_lists(&self, n: usize, deadline: Instant) -> bool {
        while let Ok(ev) = self.rx.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
            if matches!(&ev, Ev::Status(s, _) if s.tasks.len() >= n) {
                return true;
            }
        }
        false
    }
}

#[derive(Default, Clone)]
struct RunResult {
    ok: bool,
    note: String,
    states: usize,
    /// Observer latency State k → Command k (µs).
    obs: Pcts,
    /// States with no Command before the next State (observer), fraction.
    obs_miss: f64,
    obs_miss_n: usize,
    /// Status.latency_ns, compute_ns (µs).
    lat: Pcts,
    comp: Pcts,
    /// Δdeadline_misses / Δcycles over the window.
    status_miss: f64,
    status_miss_n: u64,
    status_cycles: u64,
    /// Commands per second (lockstep: cycles per second).
    rate: f64,
    /// Platform stalls (probe) in the window: count, per CPU, longest (ms), total (ms).
    stalls: usize,
    stalls_per_cpu: String,
    stall_max_ms: f64,
    stall_total_ms: f64,
    /// Stolen time (/proc/stat) in the window, ms.
    steal_ms: f64,
    /// Observer misses whose cycle overlaps a platform stall.
    obs_miss_in_stall: usize,
    /// Of the other observer misses: those whose State the hardware itself put late (over
    /// 1.5 ticks after the one before, by its own clock), those put on time that reached
    /// the observer over half a tick after the put (late on the way), and the rest (a late
    /// answer).
    obs_miss_hardware_late: usize,
    obs_miss_delivered_late: usize,
    /// Of those three kinds, how many overlap a shorter stall (≥ 150 µs) of the probe, and
    /// how many of all cycles do (counted, then made a fraction of all cycles).
    obs_miss_hardware_late_near_short: usize,
    obs_miss_delivered_late_near_short: usize,
    obs_miss_answer_late_near_short: usize,
    cycles_near_short_stall: usize,
    /// Fraction of all cycles of the window that overlap a platform stall.
    cycles_in_stall: f64,
    /// CPU µs and context switches per cycle: router, hardware, combiner, mean task.
    cpu: [(f64, f64); 4],
    /// All the set's CPU per cycle over what the machine has per cycle (cores × tick).
    cpu_demand: f64,
    /// The hardware's own account of its ticks (its summary line at the end: physics,
    /// tick start to State put, wake-up after the deadline or wait for the Command).
    hardware_ticks: String,
    /// All the set's processes' CPU µs per cycle.
    cpu_total: f64,
}

/// One mode of one set: starts lwr-sim and the combiner, waits for commands, settles,
/// measures for `seconds`, then kills both (guards).
#[allow(clippy::too_many_arguments)]
fn run_mode(
    set: &Set,
    obs: &Observer,
    probe: &StallProbe,
    n_tasks: usize,
    rate: f64,
    lockstep: bool,
    opts: &Opts,
    ids: &[String],
    alive: &mpsc::Receiver<(String, bool)>,
    rt: &[&str],
    mesh: Option<&(String, String)>,
    hosted: Option<&[String]>,
) -> RunResult {
    let tag = format!("{}-{}{}{}", n_tasks, rate as u64, if lockstep { "-ls" } else { "" }, if rt.is_empty() { "" } else { "-rt" });
    let sim_file = set.file(&format!("lwr-sim-{tag}.toml"), &format!("q0 = {}\n[controller]\nrate_hz = {rate:?}\n", list(&Q0)));
    let mut sim_args = vec!["lwr-sim", "--connect", &set.endpoint, "--config", &sim_file];
    if lockstep {
        sim_args.push("--lockstep");
    }
    sim_args.extend_from_slice(rt);
    if let Some((hw, _)) = mesh {
        sim_args.extend(["--listen", hw.as_str()]);
    }
    let _sim = Proc::spawn(&set.dir, &format!("lwr-sim-{tag}"), &sim_args);
    // Tasks wait for the Model; all tokens must be there before the combiner starts (the
    // combiner's own tasks come with it).
    if hosted.is_none() {
        let deadline = Instant::now() + Duration::from_secs(180);
        let mut seen: std::collections::BTreeSet<String> = std::collections::BTreeSet::new();
        while seen.len() < ids.len() {
            match alive.recv_timeout(Duration::from_millis(50)) {
                Ok((id, true)) => {
                    seen.insert(id);
                }
                Ok((id, false)) => {
                    seen.remove(&id);
                }
                Err(_) => {}
            }
            // Tokens seen in an earlier mode stay valid: alive.rx only carries changes.
            if ALIVE_ALL.with(|a| *a.borrow()) {
                break;
            }
            if Instant::now() > deadline {
                return RunResult { note: format!("only {} of {} tasks alive", seen.len(), ids.len()), ..Default::default() };
            }
        }
        ALIVE_ALL.with(|a| *a.borrow_mut() = true);
    }
    let mut comb_args = vec!["combiner", "--connect", &set.endpoint, "--status-hz", STATUS_HZ];
    if lockstep {
        comb_args.push("--lockstep");
    }
    comb_args.extend_from_slice(rt);
    if let Some((hw, comb)) = mesh {
        comb_args.extend(["--listen", comb.as_str(), "--connect", hw.as_str()]);
    }
    for file in hosted.unwrap_or_default() {
        comb_args.extend(["--task", file.as_str()]);
    }
    let _combiner = Proc::spawn(&set.dir, &format!("combiner-{tag}"), &comb_args);
    if hosted.is_some() {
        // Every task in the Status before measuring, as with tasks of their own.
        let deadline = Instant::now() + Duration::from_secs(60);
        if !obs.drain_until_status_lists(ids.len(), deadline) {
            return RunResult { note: format!("the combiner's {} tasks not all combined within 60 s", ids.len()), ..Default::default() };
        }
    }

    // Wait for the first Command, then settle.
    obs.drain();
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        match obs.rx.recv_timeout(Duration::from_millis(100)) {
            Ok(Ev::Command(..)) => break,
            _ if Instant::now() > deadline => return RunResult { note: "no Command within 60 s".into(), ..Default::default() },
            _ => {}
        }
    }
    std::thread::sleep(Duration::from_secs_f64(opts.settle));
    obs.drain();

    let pids: Vec<u32> = [set.router.pid(), _sim.pid(), _combiner.pid()]
        .into_iter()
        .chain(set.procs.iter().map(|p| p.pid()))
        .collect();
    let cpu_before: Vec<Option<CpuUse>> = pids.iter().map(|&p| CpuUse::of(p)).collect();
    let steal_before = platform::steal_ms();
    let start = Instant::now();
    let end = start + Duration::from_secs_f64(opts.seconds);
    let mut states: BTreeMap<u64, Instant> = BTreeMap::new();
    let mut sent_ns: BTreeMap<u64, u64> = BTreeMap::new();
    let mut cmds: BTreeMap<u64, Instant> = BTreeMap::new();
    let mut statuses: Vec<(Status, Instant)> = Vec::new();
    let mut contributions: BTreeMap<u64, Vec<(String, Instant)>> = BTreeMap::new();
    while Instant::now() < end {
        match obs.rx.recv_timeout(end.saturating_duration_since(Instant::now())) {
            Ok(Ev::State(k, sent, at)) => {
                states.entry(k).or_insert(at);
                sent_ns.entry(k).or_insert(sent);
            }
            Ok(Ev::Command(k, at)) => {
                cmds.entry(k).or_insert(at);
            }
            Ok(Ev::Status(s, at)) => statuses.push((*s, at)),
            Ok(Ev::Contribution(id, k, at)) => contributions.entry(k).or_default().push((id, at)),
            Err(_) => {}
        }
    }
    // Commands answering States of the window may arrive a little later.
    let grace = Instant::now() + Duration::from_millis(100);
    while Instant::now() < grace {
        if let Ok(Ev::Command(k, at)) = obs.rx.recv_timeout(grace.saturating_duration_since(Instant::now())) {
            cmds.entry(k).or_insert(at);
        }
    }
    let elapsed = end.duration_since(start).as_secs_f64();
    let cpu_after: Vec<Option<CpuUse>> = pids.iter().map(|&p| CpuUse::of(p)).collect();
    let steal_after = platform::steal_ms();
    let (alive_procs, hardware_ticks) = {
        let mut s = _sim;
        let mut c = _combiner;
        let r = (s.running(), c.running());
        drop(c);
        // Stopped by SIGTERM, the hardware says where its ticks' time went.
        s.terminate(Duration::from_secs(5));
        let text = s.log_text();
        let ticks = text.lines().find_map(|l| l.strip_prefix("strata lwr-sim: per tick: ")).unwrap_or("—").to_owned();
        drop(s);
        (r, ticks)
    };

    let mut res = RunResult { ok: true, states: states.len(), hardware_ticks, ..Default::default() };
    if !alive_procs.0 || !alive_procs.1 {
        res.note = format!("stopped during the run: lwr-sim {}, combiner {}", alive_procs.0, alive_procs.1);
    }
    let mut lat = Vec::new();
    let mut missed = 0usize;
    let keys: Vec<u64> = states.keys().copied().collect();
    // A cycle "overlaps a stall" when a probe stall touches [State k − 1 ms, State k + one
    // tick]: the State itself may have come late from it, or the answer.
    let short_stalls = probe.between(start - Duration::from_millis(5), end + Duration::from_millis(5));
    let stalls: Vec<platform::Stall> = short_stalls.iter().filter(|s| s.length >= platform::STALL_THRESHOLD).copied().collect();
    let near_short = |s_at: Instant| platform::overlaps(&short_stalls, s_at - Duration::from_millis(1), s_at + Duration::from_secs_f64(1.0 / rate));
    let tick = Duration::from_secs_f64(1.0 / rate);
    let in_stall = |s_at: Instant| platform::overlaps(&stalls, s_at - Duration::from_millis(1), s_at + tick);
    let (mut missed_in_stall, mut cycles_in_stall) = (0usize, 0usize);
    // The hardware's clock (unix time, `sent_ns`) on this process's Instant line, by their
    // offset now: how long a State took from its put to the observer.
    let (unix_now, instant_now) = (strata_bus::unix_time_ns(), Instant::now());
    let put_at = |ns: u64| instant_now.checked_sub(Duration::from_nanos(unix_now.saturating_sub(ns)));
    // `--trace-misses N`: the first N misses outside a stall, the ones a stall does not explain.
    let mut traced = 0usize;
    for (i, k) in keys.iter().enumerate() {
        let s_at = states[k];
        let stalled = in_stall(s_at);
        cycles_in_stall += stalled as usize;
        let short = near_short(s_at);
        res.cycles_near_short_stall += short as usize;
        let next_state = keys.get(i + 1).filter(|n| **n == k + 1).map(|n| states[n]);
        let miss = match cmds.get(k) {
            Some(c_at) => {
                lat.push(c_at.saturating_duration_since(s_at).as_secs_f64() * 1e6);
                next_state.is_some_and(|n| *c_at > n)
            }
            // Only count it when the observer saw the next State (the window's last one has
            // no "next").
            None => i + 1 < keys.len(),
        };
        if miss {
            missed += 1;
            missed_in_stall += stalled as usize;
            let put_late = match (sent_ns.get(&k.wrapping_sub(1)), sent_ns.get(k)) {
                (Some(before), Some(this)) => this.saturating_sub(*before) as f64 > 1.5e9 / rate,
                _ => false,
            };
            res.obs_miss_hardware_late += (!stalled && put_late) as usize;
            // Put on time, but it reached the observer over half a tick after its put.
            let delivered_late = !put_late
                && sent_ns
                    .get(k)
                    .and_then(|ns| put_at(*ns))
                    .is_some_and(|put| s_at.saturating_duration_since(put) > tick / 2);
            res.obs_miss_delivered_late += (!stalled && delivered_late) as usize;
            if !stalled {
                let near = if put_late {
                    &mut res.obs_miss_hardware_late_near_short
                } else if delivered_late {
                    &mut res.obs_miss_delivered_late_near_short
                } else {
                    &mut res.obs_miss_answer_late_near_short
                };
                *near += short as usize;
            }
            if !stalled && traced < opts.trace_misses {
                traced += 1;
                let us =
                    |t: Instant| format!("{:+.0}", (t.saturating_duration_since(s_at).as_secs_f64() - s_at.saturating_duration_since(t).as_secs_f64()) * 1e6);
                let tasks: Vec<String> = contributions
                    .get(k)
                    .map_or(Vec::new(), |c| c.iter().map(|(id, at)| format!("{id} {}", us(*at))).collect());
                let near: Vec<String> = short_stalls
                    .iter()
                    .filter(|st| st.from + st.length + Duration::from_millis(3) >= s_at && st.from <= s_at + Duration::from_millis(3))
                    .map(|st| format!("cpu{} {} for {:.0}", st.cpu, us(st.from), st.length.as_secs_f64() * 1e6))
                    .collect();
                // The hardware's own clock: State k put late (its tick started late) or on
                // time and delivered late (a hop between the two).
                let sent = |j: u64| sent_ns.get(&j).map(|ns| *ns as f64 / 1e3);
                let put_gap = match (sent(k.wrapping_sub(1)), sent(*k), sent(k + 1)) {
                    (Some(before), Some(this), Some(next)) => format!("{:.0} after State {}, {:.0} before State {}", this - before, k - 1, next - this, k + 1),
                    _ => "—".into(),
                };
                eprintln!(
                    "           miss outside a stall at State {k}: contributions [{}], Command {}, next State {}, probe stalls ≥ 150 µs nearby [{}] (µs from State {k}); the hardware put it {put_gap} µs, at {} s (unix, its clock)",
                    tasks.join(", "),
                    cmds.get(k).map_or("never".into(), |c| us(*c)),
                    next_state.map_or("—".into(), us),
                    near.join(", "),
                    sent_ns.get(k).map_or("—".into(), |ns| format!("{}.{:09}", ns / 1_000_000_000, ns % 1_000_000_000))
                );
            }
        }
    }
    let in_window: Vec<_> = stalls.iter().filter(|s| s.from >= start && s.from <= end).collect();
    res.stalls = in_window.len();
    res.stalls_per_cpu = platform::per_cpu(&in_window.iter().map(|s| **s).collect::<Vec<_>>());
    res.stall_max_ms = in_window.iter().map(|s| s.length.as_secs_f64() * 1e3).fold(0.0, f64::max);
    res.stall_total_ms = in_window.iter().map(|s| s.length.as_secs_f64() * 1e3).sum();
    res.steal_ms = match (steal_before, steal_after) {
        (Some(a), Some(b)) => b - a,
        _ => f64::NAN,
    };
    res.obs_miss_in_stall = missed_in_stall;
    res.cycles_in_stall = cycles_in_stall as f64 / keys.len().max(1) as f64;
    let cycles = keys.len() as u64;
    let use_of = |i: usize| match (&cpu_before[i], &cpu_after[i]) {
        (Some(a), Some(b)) => a.per_cycle(b, cycles),
        _ => (f64::NAN, f64::NAN),
    };
    // Per task: the task processes' CPU over the task count (one process each, or the
    // co-located process carrying all of them; in the combiner's, the combiner's).
    let task_uses: Vec<(f64, f64)> = (3..pids.len()).map(use_of).collect();
    let mean = |f: fn(&(f64, f64)) -> f64| if task_uses.is_empty() { f64::NAN } else { task_uses.iter().map(f).sum::<f64>() / n_tasks.max(1) as f64 };
    res.cpu = [use_of(0), use_of(1), use_of(2), (mean(|u| u.0), mean(|u| u.1))];
    let cores = std::thread::available_parallelism().map_or(1, |c| c.get()) as f64;
    let total_us: f64 = (0..pids.len()).map(|i| use_of(i).0).filter(|u| u.is_finite()).sum();
    // Per cycle of the window (lockstep: cycles are shorter than a tick).
    let cycle_us = elapsed * 1e6 / cycles.max(1) as f64;
    res.cpu_demand = total_us / (cores * cycle_us);
    res.cpu_total = total_us;
    res.obs = pcts(lat);
    res.obs_miss_n = missed;
    res.obs_miss = missed as f64 / keys.len().saturating_sub(1).max(1) as f64;
    res.lat = pcts(statuses.iter().map(|(s, _)| s.latency_ns as f64 / 1e3).collect());
    res.comp = pcts(statuses.iter().map(|(s, _)| s.compute_ns as f64 / 1e3).collect());
    if let (Some(a), Some(b)) = (statuses.first(), statuses.last()) {
        res.status_cycles = b.0.cycles.saturating_sub(a.0.cycles);
        res.status_miss_n = b.0.deadline_misses.saturating_sub(a.0.deadline_misses);
        res.status_miss = res.status_miss_n as f64 / res.status_cycles.max(1) as f64;
        let listed = b.0.tasks.len();
        if listed != n_tasks {
            res.note += &format!(" last Status lists {listed} of {n_tasks} tasks");
        }
    }
    res.rate = cmds.range(keys.first().copied().unwrap_or(0)..).count() as f64 / elapsed;
    if lockstep {
        // Count distinct Command seqs seen in the window.
        res.rate = cmds.keys().filter(|k| states.contains_key(k)).count() as f64 / elapsed;
    }
    res
}

thread_local! {
    static ALIVE_ALL: std::cell::RefCell<bool> = const { std::cell::RefCell::new(false) };
}

/// Raw zenoh round trip through a router: session A (the hardware's identity) publishes a
/// State-sized payload on the State key, session B (the combiner's) answers it on the
/// Command key, one at a time at 500 Hz — the keys and identities of the cycle, so that in
/// the secure profile (`secure`) the set's access control lets them through as it does
/// the cycle's own samples.
fn baseline(seconds: f64, payload: State, router_args: &[&str], secure: bool) -> (Pcts, usize) {
    use strata_security::Identity;
    let certs = secure.then(|| bench_certs("baseline", 0));
    let set = match &certs {
        Some(c) => Set::start_secure("bench-baseline-quic", router_args, c),
        None => Set::start_with("bench-baseline", router_args),
    };
    let a = bench_bus(BusOptions::client("lwr", &set.endpoint), certs.as_deref(), Identity::Hardware);
    let b = bench_bus(BusOptions::client("lwr", &set.endpoint), certs.as_deref(), Identity::Combiner);
    let ping_key = a.keys().state();
    let pong_key = a.keys().command();
    let (ping_key, pong_key) = (ping_key.as_str(), pong_key.as_str());
    // B answers from inside its subscriber callback (no thread hop), so the figure is
    // zenoh and the router, plus one decode and one encode per side.
    let pong_pub = b.publisher::<State>(pong_key).unwrap();
    let _b_sub = b
        .subscribe::<State, _>(ping_key, move |r| {
            if let Ok(m) = r.message {
                let _ = pong_pub.put(&m);
            }
        })
        .unwrap();
    let ping_pub = a.publisher::<State>(ping_key).unwrap();
    let (tx, rx) = mpsc::channel::<(u64, Instant)>();
    let _a_sub = a
        .subscribe::<State, _>(pong_key, move |r| {
            let at = Instant::now();
            if let Ok(m) = r.message {
                let _ = tx.send((m.seq, at));
            }
        })
        .unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let mut rtts = Vec::new();
    let mut lost = 0;
    let start = Instant::now();
    let mut seq = 0u64;
    let mut msg = payload;
    while start.elapsed().as_secs_f64() < seconds {
        let slot = start + Duration::from_micros(2000 * seq);
        if let Some(d) = slot.checked_duration_since(Instant::now()) {
            std::thread::sleep(d);
        }
        msg.seq = seq;
        let sent = Instant::now();
        ping_pub.put(&msg).unwrap();
        loop {
            match rx.recv_timeout(Duration::from_millis(100)) {
                Ok((k, at)) if k == seq => {
                    rtts.push(at.duration_since(sent).as_secs_f64() * 1e6);
                    break;
                }
                Ok(_) => continue,
                Err(_) => {
                    lost += 1;
                    break;
                }
            }
        }
        seq += 1;
    }
    (pcts(rtts), lost)
}

/// Where a set's tasks run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Layout {
    /// A process each.
    Apart,
    /// One `strata task` process.
    Tasks,
    /// The combiner's process (`strata combiner --task`).
    Combiner,
}

/// The arms of a two-way option (`--topology router|mesh|both` and the like): `[false]`
/// for the first name, `[true]` for the second, both for `both`.
fn one_or_both(flag: &str, value: &str, names: [&str; 2]) -> Vec<bool> {
    match value {
        v if v == names[0] => vec![false],
        v if v == names[1] => vec![true],
        "both" => vec![false, true],
        other => panic!("{flag} {}|{}|both, not {other}", names[0], names[1]),
    }
}

/// Set to a router endpoint, this executable is the echo process of [`process_floor`].
const ECHO_ENV: &str = "STRATA_BENCH_ECHO";

/// The least a task process does: a client of the router that answers every State with
/// one sample from inside the zenoh callback, as `strata task` does, with the zenoh runtime
/// of a task in a process of its own. Runs until killed.
fn echo(endpoint: &str) {
    strata_bus::configure_zenoh_runtime(strata_bus::ZENOH_RUNTIME_ONE_THREAD);
    let bus = Bus::open(&BusOptions::client("lwr", endpoint)).expect("echo: session");
    let reply = bus.publisher::<State>(&bus.keys().command()).expect("echo: publisher");
    let _answer = bus
        .subscribe::<State, _>(&bus.keys().state(), move |r| {
            if let Ok(m) = r.message {
                let _ = reply.put(&m);
            }
        })
        .expect("echo: subscriber");
    until_the_bench_goes();
}

/// Returns when this process's stdin closes: a child of the bench (its stdin a pipe the
/// bench holds) ends with the bench, also when the bench is killed.
fn until_the_bench_goes() {
    let _ = std::io::Read::read_to_end(&mut std::io::stdin(), &mut Vec::new());
}

/// What one sample in and one out costs a process of its own on this machine: the echo
/// process ([`echo`]) answering States, paced at 500 Hz (`paced`) or back to back as in
/// lockstep; its CPU time and context switches per answer from /proc. Returns (round
/// trips, CPU µs per answer, switches per answer).
fn process_floor(seconds: f64, payload: &State, paced: bool) -> (Pcts, f64, f64) {
    let set = Set::start_with(if paced { "bench-floor-paced" } else { "bench-floor" }, &[]);
    let log = set.dir.join("echo.log");
    let child = std::process::Command::new(std::env::current_exe().expect("this bench"))
        .env(ECHO_ENV, &set.endpoint)
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::null())
        .stderr(std::fs::File::create(&log).expect("echo.log"))
        .spawn()
        .expect("the echo process");
    let echo = Proc { child, name: "echo".into(), log };
    let ping = Bus::open(&BusOptions::client("lwr", &set.endpoint)).expect("ping session");
    let ping_pub = ping.publisher::<State>(&ping.keys().state()).unwrap();
    let (tx, rx) = mpsc::channel::<u64>();
    let _pong = ping
        .subscribe::<State, _>(&ping.keys().command(), move |r| {
            if let Ok(m) = r.message {
                let _ = tx.send(m.seq);
            }
        })
        .unwrap();
    let mut msg = payload.clone();
    let answered = |seq: u64, msg: &mut State| {
        msg.seq = seq;
        let sent = Instant::now();
        ping_pub.put(msg).unwrap();
        while let Ok(k) = rx.recv_timeout(Duration::from_millis(100)) {
            if k == seq {
                return Some(sent.elapsed().as_secs_f64() * 1e6);
            }
        }
        None
    };
    // Until the echo answers (its session up, its subscriber declared).
    let up = Instant::now();
    let mut seq = 0;
    while answered(seq, &mut msg).is_none() {
        assert!(up.elapsed() < Duration::from_secs(20), "the echo process never answered: {}", echo.log_text());
        seq += 1;
    }
    let (mut rtts, start) = (Vec::new(), Instant::now());
    let cpu0 = CpuUse::of(echo.pid()).expect("echo running");
    let (mut cycles, t0) = (0u64, Instant::now());
    while start.elapsed().as_secs_f64() < seconds {
        if paced {
            let slot = t0 + Duration::from_micros(2000 * cycles);
            if let Some(d) = slot.checked_duration_since(Instant::now()) {
                std::thread::sleep(d);
            }
        }
        seq += 1;
        cycles += 1;
        if let Some(rtt) = answered(seq, &mut msg) {
            rtts.push(rtt);
        }
    }
    let cpu1 = CpuUse::of(echo.pid()).expect("echo running");
    let (cpu, switches) = cpu0.per_cycle(&cpu1, cycles);
    (pcts(rtts), cpu, switches)
}

/// Set to `ROLE|LISTEN|CONNECT,CONNECT…` (ROLE `task` or `combiner`; either list may be
/// empty), this executable is one relay of [`ring_floor`].
const RING_ENV: &str = "STRATA_BENCH_RING";
/// Set to `SECONDS|LISTEN|CONNECT,…`, this executable drives the ring and prints its
/// round trips.
const RING_DRIVER_ENV: &str = "STRATA_BENCH_RING_DRIVER";
/// The ring's keys: the hardware's State, a task's answer, the combiner's Command.
const RING_KEYS: [&str; 3] = ["strata/lwr/bench/ring/state", "strata/lwr/bench/ring/contribution", "strata/lwr/bench/ring/command"];

/// A peer session listening on and connecting to the endpoints of a `|`-separated spec.
fn ring_session(listen: &str, connect: &str) -> Bus {
    let list = |s: &str| s.split(',').filter(|e| !e.is_empty()).map(str::to_owned).collect::<Vec<_>>();
    let options = BusOptions {
        mode: strata_bus::SessionMode::Peer,
        listen: list(listen),
        connect: list(connect),
        ..BusOptions::new("lwr", strata_bus::SessionMode::Peer)
    };
    Bus::open(&options).expect("ring: session")
}

/// One relay of the ring: the task answers each State from inside its zenoh callback on
/// the runtime of a task in a process of its own, the combiner each answer on the
/// runtime the combiner runs. Runs until killed.
fn ring_relay(spec: &str) {
    let mut parts = spec.split('|');
    let (role, listen, connect) = (parts.next().unwrap_or(""), parts.next().unwrap_or(""), parts.next().unwrap_or(""));
    let (runtime, from, to) = match role {
        "task" => (strata_bus::ZENOH_RUNTIME_ONE_THREAD, RING_KEYS[0], RING_KEYS[1]),
        "combiner" => (strata_bus::ZENOH_RUNTIME, RING_KEYS[1], RING_KEYS[2]),
        other => panic!("{RING_ENV}: role task or combiner, not {other}"),
    };
    strata_bus::configure_zenoh_runtime(runtime);
    let bus = ring_session(listen, connect);
    let reply = bus.publisher_for::<State>(to, true).expect("ring: publisher");
    let _relay = bus
        .subscribe::<State, _>(from, move |r| {
            if let Ok(m) = r.message {
                let _ = reply.put(&m);
            }
        })
        .expect("ring: subscriber");
    until_the_bench_goes();
}

/// The ring's hardware end, as `strata lwr-sim --lockstep` waits: it puts the State from
/// its main thread and sleeps on a condition variable until the zenoh callback hands it
/// the Command. Prints `ring N P50 P99` (µs) once it has gone round for the seconds given.
fn ring_driver(spec: &str) {
    let mut parts = spec.split('|');
    let seconds: f64 = parts.next().and_then(|s| s.parse().ok()).expect("ring driver: seconds");
    let (listen, connect) = (parts.next().unwrap_or(""), parts.next().unwrap_or(""));
    strata_bus::configure_zenoh_runtime(strata_bus::ZENOH_RUNTIME);
    let bus = ring_session(listen, connect);
    let state_pub = bus.publisher_for::<State>(RING_KEYS[0], true).expect("ring: publisher");
    let inbox = std::sync::Arc::new((std::sync::Mutex::new(None::<u64>), std::sync::Condvar::new()));
    let queued = inbox.clone();
    let _answers = bus
        .subscribe::<State, _>(RING_KEYS[2], move |r| {
            if let Ok(m) = r.message {
                *queued.0.lock().expect("inbox") = Some(m.seq);
                queued.1.notify_one();
            }
        })
        .expect("ring: subscriber");
    let mut msg = sample_state();
    let mut round = |seq: u64, wait: Duration| -> Option<f64> {
        msg.seq = seq;
        let sent = Instant::now();
        state_pub.put(&msg).expect("ring: put");
        let (slot, arrived) = &*inbox;
        let mut slot = slot.lock().expect("inbox");
        while *slot != Some(seq) {
            let left = wait.checked_sub(sent.elapsed())?;
            slot = arrived.wait_timeout(slot, left).expect("inbox").0;
        }
        Some(sent.elapsed().as_secs_f64() * 1e6)
    };
    // Until both relays are up and linked.
    let (up, mut seq) = (Instant::now(), 0);
    while round(seq, Duration::from_millis(100)).is_none() {
        if up.elapsed() > Duration::from_secs(20) {
            eprintln!("ring driver: the ring never closed in 20 s");
            return;
        }
        seq += 1;
    }
    let (start, mut rounds, mut lost) = (Instant::now(), Vec::new(), 0u64);
    while start.elapsed().as_secs_f64() < seconds {
        seq += 1;
        match round(seq, Duration::from_millis(100)) {
            Some(us) => rounds.push(us),
            None => lost += 1,
        }
    }
    let r = pcts(rounds);
    println!("ring {} {} {} {lost}", r.n, r.p50, r.p99);
}

/// The floor of a lockstep cycle on this machine: three processes linked directly as
/// zenoh peers (a hardware end, a task, a combiner) pass a State-sized sample round
/// the ring State → task → combiner → Command back to back, each answering inside its
/// zenoh callback and the hardware end waiting as `strata lwr-sim --lockstep` does, with
/// no work in between. A lockstep cycle is that ring plus the physics and the math.
/// Returns the round trips (µs), their count per second and the rounds lost (no answer
/// within 100 ms), or why there is none.
fn ring_floor(seconds: f64) -> Result<(Pcts, f64, u64), String> {
    let dir = std::env::temp_dir().join(format!("strata-bench-{}-ring", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let (hw, comb) = (free_endpoint(false), free_endpoint(false));
    let exe = std::env::current_exe().map_err(|e| format!("this bench: {e}"))?;
    let spawn = |name: &str, var: &str, spec: String, stdout: std::process::Stdio| -> Result<Proc, String> {
        let log = dir.join(format!("{name}.log"));
        let child = std::process::Command::new(&exe)
            .env(var, spec)
            .stdin(std::process::Stdio::piped())
            .stdout(stdout)
            .stderr(std::fs::File::create(&log).map_err(|e| format!("{}: {e}", log.display()))?)
            .spawn()
            .map_err(|e| format!("cannot start {name}: {e}"))?;
        Ok(Proc { child, name: name.into(), log })
    };
    let _combiner = spawn("ring-combiner", RING_ENV, format!("combiner|{comb}|{hw}"), std::process::Stdio::null())?;
    let _task = spawn("ring-task", RING_ENV, format!("task||{hw},{comb}"), std::process::Stdio::null())?;
    let mut driver = spawn("ring-hardware", RING_DRIVER_ENV, format!("{seconds}|{hw}|"), std::process::Stdio::piped())?;
    let mut out = String::new();
    std::io::Read::read_to_string(driver.child.stdout.as_mut().expect("piped"), &mut out).map_err(|e| format!("the ring driver's output: {e}"))?;
    let v: Vec<f64> = out
        .lines()
        .find_map(|l| l.strip_prefix("ring "))
        .map(|l| l.split_whitespace().filter_map(|x| x.parse().ok()).collect::<Vec<f64>>())
        .filter(|v| v.len() == 4)
        .ok_or_else(|| format!("the ring driver printed no result: {}", driver.log_text().trim()))?;
    let p = Pcts { n: v[0] as usize, p50: v[1], p99: v[2], ..Default::default() };
    Ok((p, v[0] / seconds, v[3] as u64))
}

/// The lockstep floor ([`ring_floor`]) measured for `seconds`, as a line.
fn ring_line(seconds: f64) -> String {
    match ring_floor(seconds) {
        Ok((ring, rings_per_s, lost)) => format!(
            "lockstep floor: State → task → combiner → Command round three peer processes back to back, no work in between: p50 {} µs, p99 {} µs, {:.0} rounds/s ({:.2}× real time at 500 Hz), {lost} lost",
            f(ring.p50),
            f(ring.p99),
            rings_per_s,
            rings_per_s / 500.0
        ),
        Err(why) => format!("lockstep floor: not measured ({why})"),
    }
}

/// A State like the hardware's (7 joints), for a payload of the real size.
fn sample_state() -> State {
    let m = |r: u32, c: u32| strata_schemas::Matrix { rows: r, cols: c, data: vec![0.1; (r * c) as usize] };
    let pose = strata_schemas::Pose { position: [0.1, 0.2, 0.3], orientation: [0.0, 0.0, 0.0, 1.0] };
    State {
        seq: 0,
        time: 0.0,
        command_seq: 0,
        q: Q0.to_vec(),
        qdot: vec![0.0; 7],
        q_v: Q0.to_vec(),
        tau_measured: vec![0.0; 7],
        wrench: [0.0; 6],
        tool_pose: pose.clone(),
        tool_pose_virtual: pose,
        jacobian: m(6, 7),
        jacobian_virtual: m(6, 7),
        flags: 0,
        sent_ns: 0,
    }
}

fn f(x: f64) -> String {
    if x.is_nan() {
        "—".into()
    } else if x >= 100.0 {
        format!("{x:.0}")
    } else {
        format!("{x:.1}")
    }
}

/// `--platform-only S`: the stall probe alone on an otherwise idle machine.
fn platform_only(probe: &StallProbe, seconds: f64) {
    let steal_before = platform::steal_ms();
    let start = Instant::now();
    std::thread::sleep(Duration::from_secs_f64(seconds));
    let end = Instant::now();
    let stalls: Vec<_> = probe
        .between(start, end)
        .into_iter()
        .filter(|s| s.from >= start && s.length >= platform::STALL_THRESHOLD)
        .collect();
    let over = |ms: f64| stalls.iter().filter(|s| s.length.as_secs_f64() * 1e3 >= ms).count();
    println!(
        "platform, {seconds} s with nothing else of this bench running: probe threads SCHED_FIFO 99 {}; {} stalls ≥ {} µs ({}), {} ≥ 1 ms, {} ≥ 2 ms, {} ≥ 5 ms, longest {:.1} ms; steal {:.0} ms",
        if probe.fifo { "(granted)" } else { "(refused: ordinary priority)" },
        stalls.len(),
        platform::STALL_THRESHOLD.as_micros(),
        platform::per_cpu(&stalls),
        over(1.0),
        over(2.0),
        over(5.0),
        stalls.iter().map(|s| s.length.as_secs_f64() * 1e3).fold(0.0, f64::max),
        match (steal_before, platform::steal_ms()) {
            (Some(a), Some(b)) => b - a,
            _ => f64::NAN,
        }
    );
}

fn main() {
    if let Ok(endpoint) = std::env::var(ECHO_ENV) {
        return echo(&endpoint);
    }
    if let Ok(spec) = std::env::var(RING_ENV) {
        return ring_relay(&spec);
    }
    if let Ok(spec) = std::env::var(RING_DRIVER_ENV) {
        return ring_driver(&spec);
    }
    let opts = parse_opts();
    // The measuring end runs at the arms' priority in every arm (before any zenoh thread).
    if let Some(p) = opts.arms.iter().flatten().next() {
        if let Some(cpus) = &opts.cpus {
            let list = strata_runtime::realtime::parse_cpu_list(cpus).expect("checked");
            strata_runtime::realtime::set_cpu_affinity(&list).unwrap_or_else(|e| panic!("--cpus {cpus}: {e}"));
        }
        strata_runtime::realtime::set_fifo_priority(*p).unwrap_or_else(|e| panic!("--rt-priority {p}: {e}"));
    }
    let probe = if opts.probe { StallProbe::start(opts.probe_period) } else { StallProbe::off() };
    if let Some(seconds) = opts.platform_only {
        platform_only(&probe, seconds);
        return;
    }
    if let Some(seconds) = opts.ring_only {
        println!("{}", ring_line(seconds));
        return;
    }
    let t0 = Instant::now();
    println!(
        "cycle bench: tasks {:?}, rates {:?} Hz realtime{}, {} s measured per run after {} s settling",
        opts.tasks,
        opts.rates,
        if opts.lockstep { " + lockstep" } else { "" },
        opts.seconds,
        opts.settle
    );
    let state = sample_state();
    let bytes = strata_schemas::encode(&state).len();
    let mut baselines = Vec::new();
    for (arm, &secure) in opts.arms.iter().flat_map(|a| opts.transports.iter().map(move |t| (a, t))) {
        let p = arm.map(|p| p.to_string());
        let mut router_args: Vec<&str> = p.as_deref().map_or(Vec::new(), |p| vec!["--rt-priority", p]);
        if let (Some(_), Some(cpus)) = (arm, &opts.cpus) {
            router_args.extend(["--cpus", cpus.as_str()]);
        }
        let (base, lost) = baseline(opts.seconds.min(10.0), state.clone(), &router_args, secure);
        let arm_label = match (arm.is_some(), secure) {
            (false, false) => "",
            (true, false) => " (router FIFO)",
            (false, true) => " (quic, mutual TLS)",
            (true, true) => " (quic, mutual TLS, router FIFO)",
        };
        println!(
            "baseline{arm_label}: zenoh round trip A→router→B→router→A, {bytes}-byte State payload, {} samples, {lost} lost: p50 {} µs, p99 {} µs, p99.9 {} µs, max {} µs",
            base.n,
            f(base.p50),
            f(base.p99),
            f(base.p999),
            f(base.max)
        );
        baselines.push((arm_label, base));
    }
    // The floor of a task process on this machine, under ordinary scheduling.
    let mut floors = Vec::new();
    for paced in [true, false] {
        let (rtt, cpu, switches) = process_floor(opts.seconds.min(10.0), &state, paced);
        let how = if paced { "paced at 500 Hz" } else { "back to back, as in lockstep" };
        println!(
            "process floor, {how}: a process of its own answering each State with one sample (a client of the router): {cpu:.1} µs CPU and {switches:.1} context switches per answer; round trip p50 {} µs, {} answers/s",
            f(rtt.p50),
            f(rtt.n as f64 / opts.seconds.min(10.0))
        );
        floors.push((how, rtt, cpu, switches));
    }
    let ring_line = ring_line(opts.seconds.min(10.0));
    println!("{ring_line}");

    let mut rows: Vec<(usize, String, RunResult)> = Vec::new();
    let mut combos: Vec<(usize, Option<u8>, bool, bool, Layout)> = Vec::new();
    for &n in &opts.tasks {
        for &a in &opts.arms {
            for &m in &opts.topologies {
                for &secure in &opts.transports {
                    for &colocated in &opts.colocated {
                        combos.push((n, a, m, secure, colocated));
                    }
                }
            }
        }
    }
    for (n, arm, meshed, secure, colocated) in combos {
        let rt_value = arm.map(|p| p.to_string());
        let mut rt: Vec<&str> = match &rt_value {
            Some(p) => vec!["--rt-priority", p.as_str()],
            None => Vec::new(),
        };
        if let (Some(_), Some(cpus)) = (arm, &opts.cpus) {
            rt.extend(["--cpus", cpus.as_str()]);
        }
        let tag = format!(
            "{}{}{}{}",
            if arm.is_some() { "-rt" } else { "" },
            if meshed { "-mesh" } else { "" },
            if secure { "-quic" } else { "" },
            match colocated {
                Layout::Apart => "",
                Layout::Tasks => "-co",
                Layout::Combiner => "-host",
            }
        );
        let certs = secure.then(|| bench_certs(&format!("{n}{tag}"), n));
        let set = match &certs {
            Some(c) => Set::start_secure(&format!("bench-{n}{tag}"), &rt, c),
            None => Set::start_with(&format!("bench-{n}{tag}"), &rt),
        };
        // Every process of the set presents its own identity from the certificates.
        let certs_arg = certs.as_ref().map(|c| c.to_str().expect("UTF-8 path").to_owned());
        if let Some(c) = &certs_arg {
            rt.extend(["--certs", c.as_str()]);
        }
        let mesh = meshed.then(|| (free_endpoint(secure), free_endpoint(secure)));
        // With --mesh the observer links to the hardware and the combiner as well, so that
        // State and Command reach it by the same kind of path (direct).
        let observer_options = match &mesh {
            None => BusOptions::client("lwr", &set.endpoint),
            Some((hw, comb)) => BusOptions {
                mode: strata_bus::SessionMode::Peer,
                connect: vec![set.endpoint.clone(), hw.clone(), comb.clone()],
                ..BusOptions::client("lwr", &set.endpoint)
            },
        };
        let bus = bench_bus(observer_options, certs.as_deref(), strata_security::Identity::Launcher);
        let obs = Observer::new(&bus, opts.trace_misses > 0);
        let (atx, arx) = mpsc::channel();
        let _alive = bus
            .watch_alive(Some(Role::Task), move |l| {
                let _ = atx.send((l.id, l.alive));
            })
            .unwrap();
        ALIVE_ALL.with(|a| *a.borrow_mut() = false);
        let mut set = set;
        let mut ids = Vec::new();
        let started = Instant::now();
        let mut files = Vec::new();
        for i in 0..n {
            let (id, text) = task_toml(i);
            files.push(set.file(&format!("{id}.toml"), &text));
            ids.push(id);
        }
        // A process per task, or all of them in one (`--config` repeated).
        let groups: Vec<Vec<String>> = match colocated {
            Layout::Apart => files.iter().map(|f| vec![f.clone()]).collect(),
            Layout::Tasks => vec![files.clone()],
            Layout::Combiner => Vec::new(),
        };
        let hosted = (colocated == Layout::Combiner).then_some(files.as_slice());
        for (g, group) in groups.iter().enumerate() {
            let mut task_args: Vec<&str> = group.iter().flat_map(|f| ["--config", f.as_str()]).collect();
            task_args.extend(["--model-timeout", "180"]);
            task_args.extend_from_slice(&rt);
            if let Some((hw, comb)) = &mesh {
                task_args.extend(["--connect", hw.as_str(), "--connect", comb.as_str()]);
            }
            let name = if colocated == Layout::Tasks { "tasks".to_owned() } else { format!("task-{}", ids[g]) };
            set.spawn(&name, "task", &task_args);
        }
        let mut modes: Vec<(f64, bool)> = opts.rates.iter().map(|&r| (r, false)).collect();
        if opts.lockstep {
            modes.push((500.0, true));
        }
        for (rate, lockstep) in modes {
            let r = run_mode(&set, &obs, &probe, n, rate, lockstep, &opts, &ids, &arx, &rt, mesh.as_ref(), hosted);
            let label = format!(
                "{}{}{}{}",
                if lockstep { "lockstep".to_string() } else { format!("{} Hz", rate as u64) },
                if meshed { " mesh" } else { " router" },
                if secure { " quic" } else { "" },
                if arm.is_some() { " FIFO" } else { "" },
            ) + match colocated {
                Layout::Apart => "",
                Layout::Tasks => " co-located",
                Layout::Combiner => " in the combiner",
            };
            eprintln!(
                "  {n:>2} tasks {label:>8}: obs p50 {} p99 {} p99.9 {} µs; combiner lat p50 {} compute p50 {} µs; misses {}/{} (status) {} (obs); {:.0} cmd/s {}  [{:.0} s]",
                f(r.obs.p50),
                f(r.obs.p99),
                f(r.obs.p999),
                f(r.lat.p50),
                f(r.comp.p50),
                r.status_miss_n,
                r.status_cycles,
                r.obs_miss_n,
                r.rate,
                r.note,
                t0.elapsed().as_secs_f64()
            );
            eprintln!("           hardware per tick: {}", r.hardware_ticks);
            eprintln!(
                "           platform: {} stalls ≥ {} µs ({}; longest {:.1} ms), steal {:.0} ms; {} of {} observer misses overlap a stall ({:.2} % of all cycles do); of the {} others, the hardware put the State late in {} (its own tick; {} beside a shorter stall ≥ {} µs), the State reached the observer over half a tick after its put in {} ({} beside a shorter stall), the answer came late in {} ({} beside a shorter stall; {:.2} % of all cycles are beside one)",
                r.stalls,
                platform::STALL_THRESHOLD.as_micros(),
                r.stalls_per_cpu,
                r.stall_max_ms,
                r.steal_ms,
                r.obs_miss_in_stall,
                r.obs_miss_n,
                100.0 * r.cycles_in_stall,
                r.obs_miss_n - r.obs_miss_in_stall,
                r.obs_miss_hardware_late,
                r.obs_miss_hardware_late_near_short,
                platform::SHORT_STALL_THRESHOLD.as_micros(),
                r.obs_miss_delivered_late,
                r.obs_miss_delivered_late_near_short,
                r.obs_miss_n - r.obs_miss_in_stall - r.obs_miss_hardware_late - r.obs_miss_delivered_late,
                r.obs_miss_answer_late_near_short,
                100.0 * r.cycles_near_short_stall as f64 / r.states.max(1) as f64
            );
            rows.push((n, label, r));
        }
        for p in &mut set.procs {
            if !p.running() {
                eprintln!("  warning: {} had exited by the end of the {n}-task set", p.name);
            }
        }
        eprintln!("  ({n}-task set up in {:.1} s of startup+runs)", started.elapsed().as_secs_f64());
        // Keep the logs of every process (the set removes its directory when dropped).
        let keep = std::env::temp_dir().join("strata-bench-logs").join(format!("{n}-tasks{tag}"));
        let _ = std::fs::remove_dir_all(&keep);
        let _ = std::fs::create_dir_all(&keep);
        if let Ok(entries) = std::fs::read_dir(&set.dir) {
            for e in entries.flatten() {
                let _ = std::fs::copy(e.path(), keep.join(e.file_name()));
            }
        }
        drop(obs);
        drop(_alive);
        drop(bus);
        drop(set);
    }

    // The table.
    println!();
    println!("Cycle latency State(k) → Command(k), measured at an observer (this process, one hop past the router); µs.");
    println!("comb.lat / compute: the combiner's own Status.latency_ns (State received → Command published) and compute_ns, sampled at {STATUS_HZ} Hz.");
    println!("miss(status): Δdeadline_misses/Δcycles from Status; miss(obs): States with no Command seen before the next State.");
    println!();
    println!(
        "| tasks | mode | states | obs p50 | obs p99 | obs p99.9 | obs max | ×1 (p50) | comb.lat p50 | comb.lat p99 | compute p50 | compute p99 | ×1 (compute) | miss (status) | miss (obs) | cycles/s |"
    );
    println!("|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    for (n, label, r) in &rows {
        let one = rows.iter().find(|(m, l, _)| *m == 1 && l == label).map(|(_, _, r)| r.clone());
        let ratio = |a: f64, b: Option<f64>| b.filter(|b| *b > 0.0).map_or("—".to_string(), |b| format!("{:.2}", a / b));
        let (ratio_obs, ratio_comp) = if label.starts_with("lockstep") {
            (ratio(one.as_ref().map_or(f64::NAN, |o| o.rate), Some(r.rate)), ratio(r.comp.p50, one.as_ref().map(|o| o.comp.p50)))
        } else {
            (ratio(r.obs.p50, one.as_ref().map(|o| o.obs.p50)), ratio(r.comp.p50, one.as_ref().map(|o| o.comp.p50)))
        };
        if !r.ok {
            println!("| {n} | {label} | — | failed: {} |||||||||||||", r.note);
            continue;
        }
        println!(
            "| {n} | {label} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {}/{} ({:.2}%) | {} ({:.2}%) | {:.0} |{}",
            r.states,
            f(r.obs.p50),
            f(r.obs.p99),
            f(r.obs.p999),
            f(r.obs.max),
            ratio_obs,
            f(r.lat.p50),
            f(r.lat.p99),
            f(r.comp.p50),
            f(r.comp.p99),
            ratio_comp,
            r.status_miss_n,
            r.status_cycles,
            100.0 * r.status_miss,
            r.obs_miss_n,
            100.0 * r.obs_miss,
            r.rate,
            if r.note.is_empty() { String::new() } else { format!(" {}", r.note.trim()) }
        );
    }
    println!("(lockstep rows: ×1 is 1-task cycles/s ÷ this row's cycles/s, i.e. how much longer a cycle takes.)");
    println!();
    println!(
        "Platform: a thread per CPU, pinned, SCHED_FIFO 99{}, sleeping {} µs in a loop; a wake-up ≥ {} µs late is a stall of the machine itself (the vCPU was not running).",
        match (opts.probe, probe.fifo) {
            (false, _) => " (off in this run: --no-probe)",
            (true, true) => "",
            (true, false) => " (FIFO refused here: ordinary priority, so stalls include the guest's own scheduling)",
        },
        opts.probe_period.as_micros(),
        platform::STALL_THRESHOLD.as_micros()
    );
    println!("CPU per cycle: utime + stime of the process over the window ÷ cycles (µs), and context switches per cycle; task = mean over the set's tasks.");
    println!("CPU busy: the whole set's CPU time over the window ÷ (cores × window): above ≈ 100 % the set cannot keep its rate on this machine.");
    println!();
    println!("| tasks | mode | stalls | longest stall (ms) | stalled (ms) | steal (ms) | misses (obs) | of them in a stall | cycles in a stall | router µs, sw | hardware µs, sw | combiner µs, sw | task µs, sw | CPU busy |");
    println!("|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    for (n, label, r) in rows.iter().filter(|(_, _, r)| r.ok) {
        let c = |i: usize| format!("{}, {:.1}", f(r.cpu[i].0), r.cpu[i].1);
        println!(
            "| {n} | {label} | {} | {:.1} | {:.1} | {:.0} | {} | {} | {:.2} % | {} | {} | {} | {} | {:.0} % |",
            r.stalls,
            r.stall_max_ms,
            r.stall_total_ms,
            r.steal_ms,
            r.obs_miss_n,
            r.obs_miss_in_stall,
            100.0 * r.cycles_in_stall,
            c(0),
            c(1),
            c(2),
            c(3),
            100.0 * r.cpu_demand
        );
    }
    // The secure profile's cost: every quic row against its tcp twin of the same run.
    let twins: Vec<_> = rows
        .iter()
        .filter(|(_, l, r)| r.ok && l.contains(" quic"))
        .filter_map(|(n, l, q)| {
            let plain = l.replace(" quic", "");
            rows.iter().find(|(m, k, r)| m == n && *k == plain && r.ok).map(|(_, _, t)| (n, plain, t, q))
        })
        .collect();
    if !twins.is_empty() {
        println!();
        println!("The secure profile's cost (quic, mutual TLS, access control at every node) against plain tcp, same run: tcp → quic, and quic ÷ tcp.");
        println!();
        println!("| tasks | mode | obs p50 µs | obs p99 µs | miss (obs) | CPU per cycle, whole set (µs) | router µs | combiner µs |");
        println!("|---:|---|---|---|---|---|---|---|");
        for (n, label, t, q) in twins {
            let set_cpu = |r: &RunResult| r.cpu_total;
            let cell = |a: f64, b: f64| format!("{} → {} (×{:.2})", f(a), f(b), b / a);
            println!(
                "| {n} | {label} | {} | {} | {} → {} | {} | {} | {} |",
                cell(t.obs.p50, q.obs.p50),
                cell(t.obs.p99, q.obs.p99),
                t.obs_miss_n,
                q.obs_miss_n,
                cell(set_cpu(t), set_cpu(q)),
                cell(t.cpu[0].0, q.cpu[0].0),
                cell(t.cpu[2].0, q.cpu[2].0)
            );
        }
    }
    for (arm_label, base) in &baselines {
        println!(
            "baseline zenoh round trip{arm_label} ({bytes} B, two sessions on one router): p50 {} µs, p99 {} µs, p99.9 {} µs, max {} µs ({} samples)",
            f(base.p50),
            f(base.p99),
            f(base.p999),
            f(base.max),
            base.n
        );
    }
    for (how, rtt, cpu, switches) in &floors {
        println!(
            "process floor ({how}): {cpu:.1} µs CPU, {switches:.1} context switches per answer of a process that only answers each State with one sample; round trip p50 {} µs",
            f(rtt.p50)
        );
    }
    println!("{ring_line}");
    if opts.goals {
        println!();
        for (n, label, r) in rows.iter().filter(|(n, l, _)| *n == 4 && l.starts_with("500 Hz")) {
            let verdict = |ok: bool| if ok { "met" } else { "NOT met" };
            println!("goal p99 ≤ 600 µs with {n} tasks ({label}): {} (p99 {} µs)", verdict(r.ok && r.obs.p99 <= 600.0), f(r.obs.p99));
            println!(
                "goal no deadline miss in {} s at 500 Hz with {n} tasks ({label}): {} ({} observer misses, {} of them during a platform stall; {} combiner misses)",
                opts.seconds,
                verdict(r.ok && r.obs_miss_n == 0 && r.status_miss_n == 0),
                r.obs_miss_n,
                r.obs_miss_in_stall,
                r.status_miss_n
            );
        }
        println!(
            "goal cost no worse than linear in the task count: see `--seconds 10` over 1, 4, 16, 64 tasks (CPU per cycle per task process, compute ×1 column)"
        );
    }
    println!("total {:.0} s", t0.elapsed().as_secs_f64());
}
