//! `strata franka` end to end against franka-sim (a MuJoCo FR3 speaking Franka's own
//! network protocol, v10), started with both enforce switches: a set point that breaks
//! one of Franka's limits, or 20 lost cycles in a row, abort the motion as on the real
//! robot. franka-sim checks protocol, timing, limits and error handling — not force
//! control (its servo is stiff, it estimates no external wrench).
//!
//! franka-sim comes from the project's venv (deploy/scripts/install_franka_sim.sh, which
//! tests/run_all.sh runs). Without it these tests say so and pass; under CI they fail.
//! They run one at a time: franka-sim and the set share two cores.

mod common;

use common::{strata_bin, wait_or_kill, Proc, Recorder, Set};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};
use strata_bus::Role;
use strata_schemas::{Command as CommandMsg, State};

/// One franka-sim at a time.
fn one_at_a_time() -> MutexGuard<'static, ()> {
    static LOCK: Mutex<()> = Mutex::new(());
    LOCK.lock().unwrap_or_else(|p| p.into_inner())
}

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn venv() -> PathBuf {
    root().join(".venv")
}

/// franka-sim's server and model, or why they are not there (a skip, or under CI a failure).
fn franka_sim_files() -> Option<(PathBuf, PathBuf)> {
    let (server, model) = (venv().join("bin/run-franka-sim-server"), venv().join("share/strata/fr3_arm.xml"));
    if server.exists() && model.exists() {
        return Some((server, model));
    }
    let why = format!("{} or {} is missing: run `bash deploy/scripts/install_franka_sim.sh`", server.display(), model.display());
    assert!(std::env::var_os("CI").is_none(), "{why}");
    eprintln!("skipped: {why}");
    None
}

/// A franka-sim server on a free port, with both enforce switches; killed on drop.
struct FrankaSim {
    child: Child,
    port: u16,
    log: PathBuf,
}

impl FrankaSim {
    fn start(dir: &Path, name: &str) -> Option<FrankaSim> {
        let (server, model) = franka_sim_files()?;
        let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let log = dir.join(format!("{name}.log"));
        let out = File::create(&log).unwrap();
        let child = Command::new(&server)
            .args(["--no-gripper", "--port", &port.to_string(), "--enforce-motion-limits", "--enforce-comm-constraints"])
            .env("FR3_MJCF", &model)
            .stdin(Stdio::null())
            .stdout(out.try_clone().unwrap())
            .stderr(out)
            .spawn()
            .expect("franka-sim");
        let sim = FrankaSim { child, port, log };
        // Ready when its own probe completes a real handshake and reads a state.
        let check = venv().join("bin/franka-sim-check");
        let ok = Command::new(check)
            .args(["--port", &port.to_string(), "--timeout", "60"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .expect("franka-sim-check");
        assert!(ok.success(), "franka-sim did not come up on port {port}: {}", sim.log_text());
        Some(sim)
    }

    fn address(&self) -> String {
        format!("127.0.0.1:{}", self.port)
    }

    fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// Lines where franka-sim reports a broken limit, a reflex or a lost link.
    fn violations(&self) -> Vec<String> {
        violations(&self.log_text())
    }
}

fn violations(log: &str) -> Vec<String> {
    log.lines()
        .filter(|l| {
            let l = l.to_lowercase();
            l.contains("violation") || l.contains("discontinuity") || l.contains("kreflex") || l.contains("aborted")
        })
        .map(str::to_owned)
        .collect()
}

impl Drop for FrankaSim {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        if std::thread::panicking() {
            let text = self.log_text();
            let lines: Vec<&str> = text.lines().collect();
            eprintln!("--- franka-sim (last lines of {}):", self.log.display());
            for l in &lines[lines.len().saturating_sub(20)..] {
                eprintln!("    {l}");
            }
        }
    }
}

/// The adapter's stop line: (reflexes, period p50 ms, p99 ms, max ms, cycles longer than 1 ms).
fn stop_line(log: &str) -> (u64, u64, u64, u64, u64) {
    let (r, p50, p99, max, late, _) = stop_line_us(log);
    (r, p50, p99, max, late)
}

/// [`stop_line`] and the loop's period on the machine's clock: (p50, p99, max) µs.
fn stop_line_us(log: &str) -> (u64, u64, u64, u64, u64, (u64, u64, u64)) {
    let line = log
        .lines()
        .find(|l| l.contains("strata franka: stopped after"))
        .unwrap_or_else(|| panic!("no stop line in the adapter's log:\n{log}"));
    let number_before = |word: &str| -> u64 {
        let at = line.find(word).unwrap_or_else(|| panic!("'{word}' not in: {line}"));
        line[..at].trim_end().rsplit(|c: char| !c.is_ascii_digit()).next().unwrap().parse().unwrap()
    };
    let number_after = |word: &str| -> u64 {
        let at = line.find(word).unwrap_or_else(|| panic!("'{word}' not in: {line}")) + word.len();
        line[at..].trim_start().split(|c: char| !c.is_ascii_digit()).next().unwrap().parse().unwrap()
    };
    let clock = &line[line.find("machine's clock").unwrap_or_else(|| panic!("no loop period in: {line}"))..];
    let us = |word: &str| -> u64 {
        let at = clock.find(word).unwrap_or_else(|| panic!("'{word}' not in: {clock}")) + word.len();
        clock[at..].trim_start().split(|c: char| !c.is_ascii_digit()).next().unwrap().parse().unwrap()
    };
    (
        number_before(" reflexes"),
        number_after("period p50"),
        number_after("p99"),
        number_after("max"),
        number_before(" longer than 1 ms"),
        (us("p50"), us("p99"), us("max")),
    )
}

/// `strata franka` on `set`'s bus, connected to `sim`.
fn adapter(set: &mut Set, sim: &FrankaSim) -> usize {
    let config = root().join("deploy/hardware/franka.toml");
    set.spawn("franka", "franka", &["--robot-ip", &sim.address(), "--realtime", "ignore", "--config", config.to_str().unwrap()])
}

/// The first State on the bus (the adapter is up, its motion running).
fn first_state(rec: &Recorder) -> State {
    rec.until("a State from strata franka", Duration::from_secs(30), |_, ev| match ev {
        common::Ev::State(s) => Some(s.clone()),
        _ => None,
    })
}

/// Every State that arrives within `d`.
fn states_for(rec: &Recorder, d: Duration) -> Vec<(Instant, State)> {
    let end = Instant::now() + d;
    let mut out = Vec::new();
    while let Ok((at, ev)) = rec.rx.recv_timeout(end.saturating_duration_since(Instant::now())) {
        if let common::Ev::State(s) = ev {
            out.push((at, s));
        }
    }
    out
}

/// The test client as the set's combiner: a liveliness token "combiner/test" and, for every
/// State, `q_v(state)` as its Command (None: no answer), with q̇_v = `qdot_v(state)` as a
/// combiner sends it (a late Command is taken at q_v + q̇_v·lag).
struct TestCombiner {
    _token: strata_bus::AliveToken,
    _sub: strata_bus::Subscription,
}

impl TestCombiner {
    fn start(bus: &strata_bus::Bus, q_v: impl Fn(&State) -> Option<Vec<f64>> + Send + Sync + 'static) -> TestCombiner {
        Self::with_velocity(bus, q_v, |s| vec![0.0; s.q.len()])
    }

    fn with_velocity(
        bus: &strata_bus::Bus,
        q_v: impl Fn(&State) -> Option<Vec<f64>> + Send + Sync + 'static,
        qdot_v: impl Fn(&State) -> Vec<f64> + Send + Sync + 'static,
    ) -> TestCombiner {
        let token = bus.alive_token(Role::Combiner, "test").unwrap();
        let publisher = bus.publisher::<CommandMsg>(&bus.keys().command()).unwrap();
        let sub = bus
            .subscribe::<State, _>(&bus.keys().state(), move |r| {
                let Ok(s) = r.message else { return };
                if let Some(q) = q_v(&s) {
                    let _ = publisher.put(&CommandMsg { seq: s.seq, qdot_v: qdot_v(&s), q_v: q, combiner_id: "test".into() });
                }
            })
            .unwrap();
        TestCombiner { _token: token, _sub: sub }
    }
}

/// `strata run deploy/<set>.toml --out DIR --no-plots ARGS…` with franka-sim from the venv:
/// its exit status (None: killed after `timeout`), the run directory and its stderr.
fn run_set(set: &str, args: &[&str], timeout: Duration) -> (Option<std::process::ExitStatus>, PathBuf, String) {
    let out = std::env::temp_dir().join(format!("strata-franka-{}-{set}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    std::fs::create_dir_all(&out).unwrap();
    let file = root().join(format!("deploy/{set}.toml"));
    let mut run = Command::new(strata_bin())
        .args(["run", file.to_str().unwrap(), "--out", out.to_str().unwrap(), "--no-plots"])
        .args(args)
        .env("STRATA_VENV", venv())
        .stdout(Stdio::null())
        .stderr(File::create(out.join("run.err")).unwrap())
        .spawn()
        .unwrap();
    let status = wait_or_kill(&mut run, timeout);
    let err = std::fs::read_to_string(out.join("run.err")).unwrap_or_default();
    (status, out, err)
}

#[test]
fn the_circle_set_runs_20_s_on_franka_sim_without_a_reflex_and_tracks_the_circle() {
    let _one = one_at_a_time();
    if franka_sim_files().is_none() {
        return;
    }
    let (status, out, err) = run_set("franka_circle", &[], Duration::from_secs(240));
    let adapter_log = std::fs::read_to_string(out.join("logs/franka.log")).unwrap_or_default();
    let sim_log = std::fs::read_to_string(out.join("logs/franka-sim.log")).unwrap_or_default();
    assert!(status.is_some_and(|s| s.success()), "strata run: {status:?}\n{err}\n--- franka:\n{adapter_log}\n--- franka-sim:\n{sim_log}");
    let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    let num = |k: &str| m[k].as_f64().unwrap_or_else(|| panic!("metrics.json: no {k}: {m}"));
    let (reflexes, p50, p99, max, late, (w50, w99, wmax)) = stop_line_us(&adapter_log);
    let (pos_rms, pos_max, ori_max) = (num("position_rms_error_m"), num("position_max_error_m"), num("orientation_max_error_deg"));
    eprintln!(
        "franka_circle on franka-sim, 20 s: position RMS {:.2} mm, max {:.2} mm, orientation max {:.3}°; {reflexes} reflexes; \
         robot cycle p50 {p50} ms, p99 {p99} ms, max {max} ms, {late} longer than 1 ms; the loop's period on this machine's clock \
         p50 {w50} µs, p99 {w99} µs, max {wmax} µs",
        pos_rms * 1e3,
        pos_max * 1e3,
        ori_max
    );
    eprintln!("  {}", adapter_log.lines().find(|l| l.contains("stopped after")).unwrap_or_default());
    assert_eq!(reflexes, 0, "{adapter_log}");
    assert_eq!(violations(&sim_log), Vec::<String>::new(), "franka-sim reported a broken limit");
    // The circle (R 0.05 m at 0.1 Hz: 31 mm/s) through Λ = 10 lags by about v/Λ = 3 mm.
    assert!(pos_rms < 0.005 && pos_max < 0.008, "position RMS {pos_rms} m, max {pos_max} m");
    assert!(ori_max < 1.0, "orientation max {ori_max}°");
    assert!(num("max_joint_limit_violation_rad") <= 0.0);
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn the_weak_joint_set_runs_on_franka_sim_with_its_torque_task_free_under_the_held_position() {
    let _one = one_at_a_time();
    if franka_sim_files().is_none() {
        return;
    }
    let (status, out, err) = run_set("franka_weak_joint", &["--duration", "4"], Duration::from_secs(120));
    assert!(status.is_some_and(|s| s.success()), "strata run: {status:?}\n{err}");
    assert!(!err.contains("no freedom"), "the torque task must keep a freedom under the held position: {err}");
    let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(m["tasks"].as_object().map(|t| t.len()), Some(2), "{m}");
    assert!(m["position_max_error_m"].as_f64().unwrap() < 1e-3, "{m}");
    let adapter_log = std::fs::read_to_string(out.join("logs/franka.log")).unwrap_or_default();
    assert_eq!(stop_line(&adapter_log).0, 0);
    assert_eq!(violations(&std::fs::read_to_string(out.join("logs/franka-sim.log")).unwrap_or_default()), Vec::<String>::new());
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn a_killed_combiner_brings_the_arm_to_rest_within_the_limits_and_it_holds() {
    let _one = one_at_a_time();
    let mut set = Set::start("franka-kill");
    let Some(sim) = FrankaSim::start(&set.dir, "franka-sim") else { return };
    let bus = set.client();
    let rec = Recorder::new(&bus);
    let hw = adapter(&mut set, &sim);
    let circle = set.file(
        "circle.toml",
        "id = \"circle\"\npriority = 1\ntype = \"pose\"\ngain = 10.0\n[desired]\nbase = \"initial\"\nin = \"full\"\n\
         terms = [{ circle = { axes = [1, 2], radius = 0.05, frequency_hz = 0.25 } }]\n",
    );
    let posture = set.file("posture.toml", "id = \"posture\"\npriority = 2\ntype = \"joint_position\"\ngain = 0.6\n[desired]\nbase = \"initial\"\n");
    set.spawn("task-circle", "task", &["--config", &circle]);
    set.spawn("task-posture", "task", &["--config", &posture]);
    let combiner = set.spawn("combiner", "combiner", &["--expect", "circle", "--expect", "posture"]);
    first_state(&rec);
    // Moving: the tool at 79 mm/s on its circle. Speeds from q over 20 ms (franka-sim's
    // q̇ is noisy: 0.08 rad/s with q still to 0.1 mrad).
    let speed = |states: &[(Instant, State)], i: usize| {
        let j = states[..i].iter().rposition(|(_, s)| states[i].1.time - s.time >= 0.02).unwrap_or(0);
        common::max_diff(&states[i].1.q, &states[j].1.q) / (states[i].1.time - states[j].1.time).max(1e-3)
    };
    let moving = states_for(&rec, Duration::from_secs(4));
    let fastest = (1..moving.len()).map(|i| speed(&moving, i)).fold(0.0, f64::max);
    assert!(fastest > 0.02, "the arm moves: a joint at up to {fastest} rad/s");
    set.proc(combiner).signal("KILL");
    let killed = Instant::now();
    let after = states_for(&rec, Duration::from_secs(3));
    let hold = after.iter().find(|(_, s)| s.flags & State::HOLD != 0).map(|(at, _)| *at - killed);
    let hold = hold.unwrap_or_else(|| panic!("no State says HOLD after the combiner died"));
    // At rest: from some time on, no joint moves by more than 0.5 mrad any more.
    let last = &after.last().expect("States after the kill").1;
    let rest = after
        .iter()
        .position(|(_, s)| after.iter().skip_while(|(_, t)| t.seq < s.seq).all(|(_, t)| common::max_diff(&t.q, &last.q) < 5e-4));
    let rest_at = rest.map(|i| after[i].0 - killed).expect("at rest");
    let settled_for = after.last().unwrap().0 - after[rest.unwrap()].0;
    eprintln!(
        "combiner killed with a joint at {fastest:.3} rad/s: HOLD after {:.0} ms; every joint within 0.5 mrad of its final q after {:.0} ms, and for the {:.1} s after",
        hold.as_secs_f64() * 1e3,
        rest_at.as_secs_f64() * 1e3,
        settled_for.as_secs_f64()
    );
    assert!(hold < Duration::from_millis(200), "HOLD {hold:?} after the kill");
    assert!(rest_at < Duration::from_millis(1500) && settled_for > Duration::from_secs(1), "not at rest: from {rest_at:?} on, for {settled_for:?}");
    assert!(after.iter().all(|(_, s)| s.flags & State::REFLEX == 0), "a reflex");
    assert_eq!(set.proc(hw).terminate(Duration::from_secs(10)), Some(0), "the adapter ends cleanly");
    let (reflexes, ..) = stop_line(&set.proc(hw).log_text());
    assert_eq!(reflexes, 0);
    assert_eq!(sim.violations(), Vec::<String>::new(), "franka-sim: the deceleration broke a limit");
}

#[test]
fn a_0_2_rad_step_is_rate_limited_without_a_reflex_and_a_larger_one_is_refused() {
    let _one = one_at_a_time();
    let mut set = Set::start("franka-step");
    let Some(sim) = FrankaSim::start(&set.dir, "franka-sim") else { return };
    let bus = set.client();
    let rec = Recorder::new(&bus);
    let hw = adapter(&mut set, &sim);
    let q0 = first_state(&rec).q;
    // First 0.3 rad (beyond max_step_rad = 0.25: refused), from State 200 on 0.2 rad.
    let target = Arc::new(q0.clone());
    let t = target.clone();
    let _combiner = TestCombiner::start(&bus, move |s| {
        let mut q = (*t).clone();
        q[0] += if s.seq < 200 { 0.3 } else { 0.2 };
        Some(q)
    });
    let states = states_for(&rec, Duration::from_secs(4));
    let rejected = states.iter().filter(|(_, s)| s.flags & State::COMMAND_REJECTED != 0).count();
    let limited = states.iter().filter(|(_, s)| s.flags & State::SETPOINT_LIMITED != 0).count();
    let last = &states.last().expect("States").1;
    let speed = states
        .windows(2)
        .map(|w| (w[1].1.q_v[0] - w[0].1.q_v[0]).abs() / (w[1].1.time - w[0].1.time).max(1e-6))
        .fold(0.0, f64::max);
    eprintln!(
        "0.3 then 0.2 rad steps on joint 1: {rejected} States COMMAND_REJECTED, {limited} SETPOINT_LIMITED, q_v at up to {speed:.3} rad/s; \
         joint 1 at {:.4} rad of {:.4}",
        last.q[0] - q0[0],
        0.2
    );
    assert!(rejected > 0, "the 0.3 rad step must be refused");
    assert!(limited > 0, "the 0.2 rad step is bounded by max_qdot_v / max_qddot_v");
    assert!(speed <= 1.0 + 1e-6, "q_v faster than max_qdot_v: {speed}");
    assert!((last.q[0] - q0[0] - 0.2).abs() < 2e-3, "joint 1 ends at {} rad from the start", last.q[0] - q0[0]);
    assert!(states.iter().all(|(_, s)| s.flags & State::REFLEX == 0), "a reflex");
    assert_eq!(set.proc(hw).terminate(Duration::from_secs(10)), Some(0));
    assert_eq!(stop_line(&set.proc(hw).log_text()).0, 0);
    assert_eq!(sim.violations(), Vec::<String>::new());
}

/// A CSV of franka_joint_motion.py: (t, q) rows.
fn read_csv(path: &Path) -> Vec<(f64, Vec<f64>)> {
    let text = std::fs::read_to_string(path).unwrap();
    text.lines()
        .skip(1)
        .map(|l| {
            let v: Vec<f64> = l.split(',').map(|x| x.parse().unwrap()).collect();
            (v[0], v[1..8].to_vec())
        })
        .collect()
}

/// `q` of `trace` at time `t`, linearly between samples.
fn at(trace: &[(f64, Vec<f64>)], t: f64) -> Vec<f64> {
    let i = trace.partition_point(|(s, _)| *s <= t).clamp(1, trace.len() - 1);
    let ((t0, a), (t1, b)) = (&trace[i - 1], &trace[i]);
    let w = if t1 > t0 { ((t - t0) / (t1 - t0)).clamp(0.0, 1.0) } else { 1.0 };
    a.iter().zip(b).map(|(a, b)| a + (b - a) * w).collect()
}

#[test]
fn the_same_joint_motion_through_pylibfranka_and_strata_franka_gives_the_same_trajectory() {
    let _one = one_at_a_time();
    // The move: joint 4 by 0.2 rad, q0 + A (1 − cos(π t / T)) / 2 over T = 2 s.
    let (joint, amplitude, duration) = (3usize, 0.2, 2.0);
    // The adapter's tick, from the config it runs with.
    let config: toml::Table = toml::from_str(&std::fs::read_to_string(root().join("deploy/hardware/franka.toml")).unwrap()).unwrap();
    let tick = 1.0 / config["rate_hz"].as_integer().expect("rate_hz") as f64;
    let tick_time = move |seq: u64, seq0: u64| seq.saturating_sub(seq0) as f64 * tick;
    let profile = move |t: f64| amplitude * (1.0 - (std::f64::consts::PI * t.clamp(0.0, duration) / duration).cos()) / 2.0;

    // Franka's own libfranka (pylibfranka) on a fresh franka-sim.
    let mut set = Set::start("franka-compare");
    // Each path against the profile it was asked for: franka-sim's own timing (it runs
    // below real time here) moves either by about a millisecond.
    let own = |trace: &[(f64, Vec<f64>)]| {
        let start = trace.first().map(|(_, q)| q[joint]).unwrap_or_default();
        trace
            .iter()
            .filter(|(t, _)| (0.0..=duration + 0.5).contains(t))
            .map(|(t, q)| (q[joint] - start - profile(*t)).abs())
            .fold(0.0, f64::max)
    };
    // The reference is the instrument: a run that franka-sim's timing on this shared
    // machine disturbed (its path 1.5 mrad or more off its own profile; 0.6–0.8 mrad
    // undisturbed, docs/FRANKA.md) is made again on a fresh franka-sim, up to 3 times.
    let mut reference = Vec::new();
    for attempt in 1..=3 {
        let Some(sim) = FrankaSim::start(&set.dir, &format!("franka-sim-libfranka-{attempt}")) else { return };
        let csv = set.dir.join(format!("libfranka-{attempt}.csv"));
        let script = root().join("tests/tools/franka_joint_motion.py");
        let status = Command::new(venv().join("bin/python"))
            .args([script.to_str().unwrap(), "--host", "127.0.0.1", "--port", &sim.port.to_string()])
            .args(["--joint", &(joint + 1).to_string(), "--amplitude", &amplitude.to_string(), "--duration", &duration.to_string()])
            .args(["--out", csv.to_str().unwrap()])
            .stdout(File::create(set.dir.join(format!("libfranka-{attempt}.out"))).unwrap())
            .stderr(File::create(set.dir.join(format!("libfranka-{attempt}.log"))).unwrap())
            .status()
            .unwrap();
        let log = std::fs::read_to_string(set.dir.join(format!("libfranka-{attempt}.log"))).unwrap_or_default();
        assert!(status.success(), "franka_joint_motion.py: {status}\n{log}");
        assert_eq!(sim.violations(), Vec::<String>::new());
        reference = read_csv(&csv);
        let off = own(&reference);
        if off < 1.5e-3 {
            break;
        }
        eprintln!("libfranka's reference run {attempt} is {:.3} mrad off its own profile (franka-sim's timing on this machine)", off * 1e3);
    }
    assert!(own(&reference) < 1.5e-3, "libfranka's reference was disturbed in 3 runs of 3: {:.3} mrad off its own profile", own(&reference) * 1e3);

    // The same q_v(t) as Commands through strata franka, on another fresh franka-sim.
    let sim = FrankaSim::start(&set.dir, "franka-sim-strata").expect("franka-sim");
    let bus = set.client();
    let rec = Recorder::new(&bus);
    let hw = adapter(&mut set, &sim);
    let q0 = first_state(&rec).q;
    // The motion starts with the first State that names an applied Command (the adapter
    // follows the test combiner from then on); before, the Commands hold q0. Its seq and
    // time: the profile runs on the ticks' time, (seq − seq₀)·2 ms, since a State's time
    // is the robot's clock at the state it carries, which after lost robot cycles can be
    // a millisecond past its tick (docs/FRANKA.md, The tick); a profile read at that time
    // would ask for a 1 ms jump the rules' bounds then limit.
    let start = Arc::new(Mutex::new(None::<(u64, f64)>));
    let (started, started_v) = (start.clone(), start.clone());
    let n = q0.len();
    let velocity = move |t: f64| {
        if (0.0..duration).contains(&t) {
            amplitude * std::f64::consts::PI / (2.0 * duration) * (std::f64::consts::PI * t / duration).sin()
        } else {
            0.0
        }
    };
    let _combiner = TestCombiner::with_velocity(
        &bus,
        move |s| {
            if s.command_seq == State::NO_COMMAND {
                return Some(q0.clone());
            }
            let (seq0, _) = *started.lock().unwrap().get_or_insert((s.seq, s.time));
            let mut q = q0.clone();
            // Command(k) is applied from tick k + 1: ask for the profile one tick ahead.
            q[joint] += profile(tick_time(s.seq, seq0) + tick);
            Some(q)
        },
        move |s| {
            let mut v = vec![0.0; n];
            if let Some((seq0, _)) = *started_v.lock().unwrap() {
                v[joint] = velocity(tick_time(s.seq, seq0) + tick);
            }
            v
        },
    );
    let states = states_for(&rec, Duration::from_secs_f64(duration + 1.5));
    assert_eq!(set.proc(hw).terminate(Duration::from_secs(10)), Some(0));
    assert_eq!(sim.violations(), Vec::<String>::new());
    // The motion's start on the robot's clock: the start State's tick (its time may be a
    // millisecond past it), the earliest time − (seq − seq₀)·tick of the States since.
    let (seq0, _) = start.lock().unwrap().expect("the test combiner answered");
    let t0 = states
        .iter()
        .filter(|(_, s)| s.seq >= seq0)
        .map(|(_, s)| s.time - tick_time(s.seq, seq0))
        .fold(f64::INFINITY, f64::min);
    let strata: Vec<(f64, Vec<f64>)> = states.iter().map(|(_, s)| (s.time - t0, s.q.clone())).collect();
    // Kept beside the libfranka-N.csv of the reference runs for a failure's analysis.
    let rows: Vec<String> = strata
        .iter()
        .map(|(t, q)| format!("{t},{}", q.iter().map(|v| v.to_string()).collect::<Vec<_>>().join(",")))
        .collect();
    std::fs::write(set.dir.join("strata.csv"), format!("t,q1,q2,q3,q4,q5,q6,q7\n{}\n", rows.join("\n"))).unwrap();
    // The profile is within the rules' bounds: a tick is limited only after the test
    // combiner missed one (a State whose Command came late or not at all, from this
    // machine's load: the set point then coasted at its velocity while the profile
    // accelerated, and the gap is closed within the acceleration bound).
    // Each miss explains two limited ticks at most. (A State published after lost robot
    // cycles ended several ticks at once is a miss too: no Command came for those ticks.)
    let missed = |s: &State| s.command_seq != State::NO_COMMAND && s.command_seq + 2 != s.seq;
    let misses = states.iter().filter(|(_, s)| missed(s)).count();
    let limited: Vec<usize> = (0..states.len()).filter(|&i| states[i].1.flags & State::SETPOINT_LIMITED != 0).collect();
    let unexplained: Vec<u64> = limited
        .iter()
        .filter(|&&i| !states[i.saturating_sub(6)..=i].iter().any(|(_, s)| missed(s)))
        .map(|&i| states[i].1.seq)
        .collect();
    assert!(
        unexplained.is_empty() && limited.len() <= 2 * misses,
        "{} States limited, {} of them with every Command of the 6 ticks before on time (the first: seq {:?}); {misses} missed",
        limited.len(),
        unexplained.len(),
        &unexplained[..unexplained.len().min(8)]
    );

    // The two measured trajectories, both from their motion's start, compared at
    // libfranka's samples up to 0.5 s past the end of the move; the best time offset
    // within ±10 ms is the difference of the two pipelines' delays.
    let compare = |offset: f64| {
        reference
            .iter()
            .filter(|(t, _)| *t + offset >= 0.0 && *t <= duration + 0.5)
            .map(|(t, q)| {
                let s = at(&strata, t + offset);
                common::max_diff(q, &s)
            })
            .fold(0.0, f64::max)
    };
    let (offset, worst) = (-10..=10)
        .map(|ms| (ms as f64 * 1e-3, compare(ms as f64 * 1e-3)))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .unwrap();
    let aligned = compare(0.0);
    let end_ref = at(&reference, duration + 0.5);
    let end_strata = at(&strata, duration + 0.5);
    eprintln!(
        "joint 4 by {amplitude} rad in {duration} s: libfranka vs strata franka, measured q: max |Δq| {:.3} mrad at the same robot time, \
         {:.3} mrad with strata {:+.0} ms; at rest {:.3} mrad apart; each from its profile: libfranka {:.3} mrad, strata {:.3} mrad",
        aligned * 1e3,
        worst * 1e3,
        offset * 1e3,
        common::max_diff(&end_ref, &end_strata) * 1e3,
        own(&reference) * 1e3,
        own(&strata) * 1e3
    );
    // Within 1 % of the move once strata's pipeline delay (a tick and the tracker's lag,
    // ±franka-sim's own timing) is taken out, and within 0.5 mrad at rest.
    assert!(worst < 2e-3, "the measured trajectories differ by {worst} rad with strata {offset} s later ({aligned} rad at the same robot time)");
    assert!(common::max_diff(&end_ref, &end_strata) < 5e-4, "at rest {} rad apart", common::max_diff(&end_ref, &end_strata));
}

/// The adapter refuses a config value before it connects, naming the file, line and key.
#[test]
fn a_bad_adapter_config_is_refused_with_its_file_line_and_key() {
    let dir = std::env::temp_dir().join(format!("strata-franka-{}-config", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("franka.toml");
    std::fs::write(&file, "kind = \"franka\"\n\nmax_qdot_v = 3.0\n").unwrap();
    let p = Proc::spawn(&dir, "franka", &["franka", "--robot-ip", "127.0.0.1:1", "--config", file.to_str().unwrap()]);
    let mut p = p;
    assert_eq!(p.wait_exit(Duration::from_secs(10)), Some(2));
    let log = p.log_text();
    assert!(log.contains(&format!("{}:3: max_qdot_v: joint 1: 3 must be positive and at most", file.display())), "{log}");
    // No robot there: exit 1, naming the address.
    std::fs::write(&file, "kind = \"franka\"\n").unwrap();
    let mut p = Proc::spawn(&dir, "franka-none", &["franka", "--robot-ip", "127.0.0.1:1", "--realtime", "ignore", "--config", file.to_str().unwrap()]);
    assert_eq!(p.wait_exit(Duration::from_secs(20)), Some(1));
    assert!(p.log_text().contains("connecting (robot at 127.0.0.1:1)"), "{}", p.log_text());
    let mut p = Proc::spawn(&dir, "franka-lockstep", &["franka", "--robot-ip", "127.0.0.1:1", "--lockstep"]);
    assert_eq!(p.wait_exit(Duration::from_secs(10)), Some(2));
    assert!(p.log_text().contains("realtime only"), "{}", p.log_text());
    let _ = std::fs::remove_dir_all(&dir);
}

/// A stalled adapter (SIGSTOP: more than 20 cycles lost) makes the robot abort the motion
/// with a reflex, as the real FCI does. The adapter then says REFLEX and HOLD with q_v =
/// the measured q until `strata recover`, after which it moves again.
#[test]
fn a_reflex_holds_the_arm_until_strata_recover_and_then_it_moves_again() {
    let _one = one_at_a_time();
    let mut set = Set::start("franka-reflex");
    let Some(sim) = FrankaSim::start(&set.dir, "franka-sim") else { return };
    let bus = set.client();
    let rec = Recorder::new(&bus);
    let hw = adapter(&mut set, &sim);
    // A combiner that answers State's q_v, plus 2 mrad on joint 1 once asked to push.
    let push = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let pushing = push.clone();
    let _combiner = TestCombiner::start(&bus, move |s| {
        let mut q = s.q_v.clone();
        if pushing.load(std::sync::atomic::Ordering::SeqCst) {
            q[0] += 0.002;
        }
        Some(q)
    });
    first_state(&rec);
    states_for(&rec, Duration::from_millis(500));
    // Nothing to recover from yet: refused, and it does not arm a later recovery.
    let mut early = Proc::spawn(&set.dir, "recover-early", &["recover", "--connect", &set.endpoint]);
    assert_eq!(early.wait_exit(Duration::from_secs(10)), Some(1), "{}", early.log_text());
    assert!(early.log_text().contains("no reflex to recover from"), "{}", early.log_text());
    set.proc(hw).signal("STOP");
    std::thread::sleep(Duration::from_millis(200));
    set.proc(hw).signal("CONT");
    let held = states_for(&rec, Duration::from_secs(2));
    let reflex: Vec<&State> = held.iter().map(|(_, s)| s).filter(|s| s.flags & State::REFLEX != 0).collect();
    assert!(!reflex.is_empty(), "no State says REFLEX after a 200 ms stall:\n{}", set.proc(hw).log_text());
    assert!(reflex.iter().all(|s| s.flags & State::HOLD != 0 && common::max_diff(&s.q_v, &s.q) < 1e-9), "REFLEX comes with HOLD and q_v = q");
    let log = set.proc(hw).log_text();
    assert!(log.contains("reflex: the robot stopped the motion"), "{log}");
    // Commands do not move a held arm.
    push.store(true, std::sync::atomic::Ordering::SeqCst);
    let still = states_for(&rec, Duration::from_millis(500));
    let last = &still.last().unwrap().1;
    assert!(last.flags & State::REFLEX != 0, "still held before recovery");
    assert!(common::max_diff(&last.q, &reflex[0].q) < 1e-3, "a held arm moved");
    // strata recover, as an operator would.
    let mut recover = Proc::spawn(&set.dir, "recover", &["recover", "--connect", &set.endpoint]);
    assert_eq!(recover.wait_exit(Duration::from_secs(10)), Some(0), "{}", recover.log_text());
    let after = states_for(&rec, Duration::from_secs(2));
    let free = after
        .iter()
        .position(|(_, s)| s.flags & State::REFLEX == 0)
        .expect("REFLEX cleared after strata recover");
    let (first_free, last) = (&after[free].1, &after.last().unwrap().1);
    eprintln!(
        "a 200 ms stall: {} States REFLEX | HOLD; after strata recover free again, joint 1 then moved {:.4} rad",
        reflex.len(),
        last.q[0] - first_free.q[0]
    );
    assert!(last.q[0] - first_free.q[0] > 0.05, "the arm moves again after recovery");
    assert_eq!(set.proc(hw).terminate(Duration::from_secs(10)), Some(0));
    let (reflexes, ..) = stop_line(&set.proc(hw).log_text());
    assert_eq!(reflexes, 1);
}

/// A Franka set's `[hardware]` is checked before franka-sim starts: a bad value names the
/// deploy file's line and the dotted key, `--lockstep` is refused, and nothing runs.
#[test]
fn a_franka_set_with_a_bad_value_or_lockstep_is_refused_before_anything_starts() {
    let dir = std::env::temp_dir().join(format!("strata-franka-{}-deploy", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let text = std::fs::read_to_string(root().join("deploy/franka_circle.toml")).unwrap();
    let file = dir.join("bad.toml");
    std::fs::write(&file, text.replace("max_qdot_v = 1.0", "max_qdot_v = 3.0")).unwrap();
    let line = text.lines().position(|l| l.starts_with("max_qdot_v")).unwrap() + 1;
    let run = |args: &[&str]| {
        let out = Command::new(strata_bin())
            .arg("run")
            .args(args)
            .args(["--out", dir.join("out").to_str().unwrap()])
            .env("STRATA_VENV", venv())
            .output()
            .unwrap();
        (out.status.code(), String::from_utf8_lossy(&out.stderr).into_owned())
    };
    let (code, err) = run(&[file.to_str().unwrap()]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains(&format!("{}:{line}: hardware.max_qdot_v: joint 1: 3 must be positive", file.display())), "{err}");
    let (code, err) = run(&[root().join("deploy/franka_circle.toml").to_str().unwrap(), "--lockstep"]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("realtime only"), "{err}");
    assert!(!dir.join("out/logs/franka-sim.log").exists(), "franka-sim was started");
    let _ = std::fs::remove_dir_all(&dir);
}
