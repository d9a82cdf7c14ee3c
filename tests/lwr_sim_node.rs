//! `strata lwr-sim` as a hardware node: real processes (router, simulator) over real zenoh
//! on loopback, the test acting as the combiner.

mod common;

use common::Set;
use std::sync::mpsc;
use std::time::{Duration, Instant};
use strata_bus::Bus;
use strata_schemas::{Command, Model, State};

const LONG: Duration = Duration::from_secs(20);

/// Starts `strata lwr-sim` in the set; returns its index.
fn lwr_sim(set: &mut Set, extra: &[&str]) -> usize {
    set.spawn("lwr-sim", "lwr-sim", extra)
}

fn recv<T>(rx: &mpsc::Receiver<T>, what: &str, timeout: Duration) -> T {
    rx.recv_timeout(timeout).unwrap_or_else(|_| panic!("no {what} within {timeout:?}"))
}

fn states(bus: &Bus) -> (strata_bus::Subscription, mpsc::Receiver<State>) {
    let (tx, rx) = mpsc::channel();
    let sub = bus
        .subscribe::<State, _>(&bus.keys().state(), move |r| {
            let _ = tx.send(r.message.expect("State decodes"));
        })
        .unwrap();
    (sub, rx)
}

/// Drives a lockstep simulator for `ticks` ticks with q_v = q0 + f(seq), returning every
/// State it published (one per seq).
fn drive_lockstep(bus: &Bus, rx: &mpsc::Receiver<State>, ticks: u64, f: impl Fn(u64) -> [f64; 7]) -> Vec<State> {
    // The simulator applies the Commands of a live combiner only: this test is one.
    let _combiner = bus.alive_token(strata_bus::Role::Combiner, "main").unwrap();
    let publisher = bus.publisher::<Command>(&bus.keys().command()).unwrap();
    let mut out: Vec<State> = Vec::new();
    let mut q0: Option<Vec<f64>> = None;
    while (out.len() as u64) < ticks {
        let state = recv(rx, "State", LONG);
        if out.last().is_some_and(|s| s.seq == state.seq) {
            continue; // a republished State
        }
        assert_eq!(state.seq, out.len() as u64, "lockstep States come in order, one per tick");
        let base = q0.get_or_insert_with(|| state.q_v.clone()).clone();
        let offset = f(state.seq);
        let q_v: Vec<f64> = base.iter().zip(offset).map(|(a, b)| a + b).collect();
        publisher
            .put(&Command { seq: state.seq, q_v, qdot_v: vec![0.0; 7], combiner_id: "main".into() })
            .unwrap();
        out.push(state);
    }
    out
}

fn bits(s: &State) -> Vec<u64> {
    s.q.iter()
        .chain(&s.qdot)
        .chain(&s.q_v)
        .chain(&s.tau_measured)
        .chain(&s.jacobian.data)
        .map(|v| v.to_bits())
        .collect()
}

#[test]
fn two_lockstep_runs_give_bit_identical_state_streams() {
    let wave = |k: u64| {
        let t = k as f64 * 0.002;
        std::array::from_fn(|j| 0.05 * (1.0 - (-(t * 2.0)).exp()) * ((j as f64) * 0.7 + t * 3.0).sin())
    };
    let run = || {
        let mut set = Set::start("lwr-sim-bits");
        let bus = set.client();
        let (_sub, rx) = states(&bus);
        let sim = lwr_sim(&mut set, &["--lockstep"]);
        let stream = drive_lockstep(&bus, &rx, 400, wave);
        assert_eq!(set.proc(sim).terminate(LONG), Some(0), "lwr-sim stops cleanly on SIGTERM");
        stream
    };
    let (first, second) = (run(), run());
    let moved = (first[399].q[1] - first[0].q[1]).abs();
    assert!(moved > 1e-3, "the arm followed the wave ({moved} rad)");
    for (a, b) in first.iter().zip(&second) {
        assert_eq!(a.seq, b.seq);
        assert!(bits(a) == bits(b), "State {} differs between runs", a.seq);
    }
}

#[test]
fn lockstep_waits_for_the_command_and_republishes_its_state() {
    let mut set = Set::start("lwr-sim-1");
    let bus = set.client();
    let (_sub, rx) = states(&bus);
    let _sim = lwr_sim(&mut set, &["--lockstep"]);
    let first = recv(&rx, "State", LONG);
    // Without a command the simulator must not advance, but keeps announcing State(0).
    let again = recv(&rx, "republished State", Duration::from_secs(2));
    assert_eq!((first.seq, again.seq), (0, 0));
    assert_eq!(bits(&first), bits(&again));
    let stream = drive_lockstep(&bus, &rx, 3, |_| [0.0; 7]);
    assert_eq!(stream.last().unwrap().seq, 2);
    assert_eq!(stream[1].command_seq, State::NO_COMMAND, "State 1 measures the motion under q0, before any Command");
    assert_eq!(stream.last().unwrap().command_seq, 0, "State 2 measures the motion under Command 0's q_v and says so");
}

/// A subscriber of Truth that comes after the first Truth was put (a launcher whose
/// declaration had not reached the hardware yet) still gets Truth(0): the waiting lockstep
/// hardware republishes it with State(0), the same bits each time.
#[test]
fn a_waiting_lockstep_hardware_republishes_its_truth_for_a_late_subscriber() {
    let mut set = Set::start("lwr-sim-truth");
    let bus = set.client();
    let (_sub, rx) = states(&bus);
    let _sim = lwr_sim(&mut set, &["--lockstep"]);
    assert_eq!(recv(&rx, "State", LONG).seq, 0);
    let (tx, truths) = mpsc::channel();
    let _late = bus
        .subscribe::<strata_schemas::Truth, _>(&bus.keys().truth(), move |r| {
            let _ = tx.send(r.message.expect("Truth decodes"));
        })
        .unwrap();
    let (a, b) = (recv(&truths, "republished Truth", Duration::from_secs(2)), recv(&truths, "republished Truth", Duration::from_secs(2)));
    assert_eq!((a.seq, b.seq), (0, 0), "the hardware waits at tick 0");
    assert_eq!(a, b, "a republished Truth is the same Truth");
}

#[test]
fn state_carries_the_contract_fields_and_the_model_is_served() {
    let mut set = Set::start("lwr-sim-2");
    let bus = set.client();
    let (_sub, rx) = states(&bus);
    let _sim = lwr_sim(&mut set, &["--lockstep"]);
    let state = recv(&rx, "State", LONG);
    assert_eq!((state.q.len(), state.qdot.len(), state.q_v.len(), state.tau_measured.len()), (7, 7, 7, 7));
    assert_eq!((state.jacobian.rows, state.jacobian.cols, state.jacobian.data.len()), (6, 7, 42));
    // The Jacobian in State is strata-core's of the bundled model at q (row-major).
    let model = strata_core::RobotModel::from_urdf_str(strata_robots::KUKA_LWR4_URDF, None, Some(strata_robots::KUKA_LWR4_TOOL)).unwrap();
    let j = strata_core::kinematics::jacobian(&model, &strata_core::kinematics::forward_kinematics(&model, &state.q), model.tip);
    for r in 0..6 {
        for c in 0..7 {
            assert!((state.jacobian.data[r * 7 + c] - j[(r, c)]).abs() < 1e-12);
        }
    }
    let deadline = Instant::now() + LONG;
    let served: Model = loop {
        if let Some(m) = bus.query::<Model>(&bus.keys().model(), Duration::from_millis(500)).unwrap() {
            break m.unwrap();
        }
        assert!(Instant::now() < deadline, "no Model reply");
    };
    assert_eq!(served.joint_names, model.joint_names());
    assert_eq!(served.stiffness, vec![400.0; 7]);
    assert_eq!(served.rate_hz, 500.0);
    assert_eq!(served.urdf, strata_robots::KUKA_LWR4_URDF);
}

#[test]
fn bad_commands_are_refused_counted_and_never_applied() {
    let mut set = Set::start("lwr-sim-3");
    let bus = set.client();
    let (_sub, rx) = states(&bus);
    let _sim = lwr_sim(&mut set, &["--lockstep"]);
    let state = recv(&rx, "State", LONG);
    // The simulator applies the Commands of a live combiner only: this test is one.
    let _combiner = bus.alive_token(strata_bus::Role::Combiner, "main").unwrap();
    let publisher = bus.publisher::<Command>(&bus.keys().command()).unwrap();
    let q_v = state.q_v.clone();
    let mut nan = q_v.clone();
    nan[2] = f64::NAN;
    let mut beyond = q_v.clone();
    beyond[1] = 3.0; // joint 2's limit is ±120°
    let mut jump = q_v.clone();
    jump[0] += 0.5;
    for bad in [
        Command { seq: 0, q_v: vec![0.0; 6], qdot_v: vec![0.0; 6], combiner_id: "main".into() },
        Command { seq: 0, q_v: nan, qdot_v: vec![0.0; 7], combiner_id: "main".into() },
        Command { seq: 0, q_v: beyond, qdot_v: vec![0.0; 7], combiner_id: "main".into() },
        Command { seq: 0, q_v: jump, qdot_v: vec![0.0; 7], combiner_id: "main".into() },
        Command { seq: 7, q_v: q_v.clone(), qdot_v: vec![0.0; 7], combiner_id: "main".into() },
    ] {
        publisher.put(&bad).unwrap();
    }
    publisher.put_raw(vec![0xde, 0xad]).unwrap();
    // None of them advanced the simulator.
    let deadline = Instant::now() + Duration::from_secs(1);
    while Instant::now() < deadline {
        if let Ok(s) = rx.recv_timeout(Duration::from_millis(100)) {
            assert_eq!(s.seq, 0, "a refused command made the simulator step");
        }
    }
    // A good one still does. State 1 measures the motion under q0 still; State 2, under
    // Command 0's set point, says that a command was refused before it was applied.
    publisher
        .put(&Command { seq: 0, q_v: q_v.clone(), qdot_v: vec![0.0; 7], combiner_id: "main".into() })
        .unwrap();
    let state_of = |seq: u64| loop {
        let s = recv(&rx, "State", LONG);
        if s.seq == seq {
            break s;
        }
    };
    let one = state_of(1);
    assert_eq!((one.command_seq, one.flags & State::COMMAND_REJECTED), (State::NO_COMMAND, 0), "State 1: no Command applied yet");
    publisher.put(&Command { seq: 1, q_v, qdot_v: vec![0.0; 7], combiner_id: "main".into() }).unwrap();
    let two = state_of(2);
    assert_eq!(two.command_seq, 0);
    assert!(two.flags & State::COMMAND_REJECTED != 0, "State 2 must say a command was refused (flags {})", two.flags);
}

#[test]
fn the_watchdog_holds_after_missing_commands_and_resumes_without_a_jump() {
    let mut set = Set::start("lwr-sim-4");
    let bus = set.client();
    let (_sub, rx) = states(&bus);
    let _sim = lwr_sim(&mut set, &[]);
    // The simulator applies the Commands of a live combiner only: this test is one.
    let _combiner = bus.alive_token(strata_bus::Role::Combiner, "main").unwrap();
    let publisher = bus.publisher::<Command>(&bus.keys().command()).unwrap();
    // Command every State for a while, moving joint 1 slowly.
    let mut first_q_v = None;
    let mut last_q_v = Vec::new();
    let start = Instant::now();
    let mut sent = 0.0_f64;
    while start.elapsed() < Duration::from_secs(2) {
        let s = recv(&rx, "State", LONG);
        let base = first_q_v.get_or_insert_with(|| s.q_v.clone()).clone();
        let mut q_v = base.clone();
        q_v[0] += 0.0005 * sent.min(100.0);
        sent += 1.0;
        if s.flags & State::HOLD == 0 {
            last_q_v = q_v.clone();
        }
        publisher
            .put(&Command { seq: s.seq, q_v, qdot_v: vec![0.0; 7], combiner_id: "main".into() })
            .unwrap();
    }
    // Stop commanding: after `watchdog` (5) silent ticks the State says HOLD and q_v stays.
    let mut silent = 0;
    let held = loop {
        let s = recv(&rx, "State", LONG);
        silent += 1;
        if s.flags & State::HOLD != 0 {
            break s;
        }
        assert!(silent < 50, "no HOLD after {silent} silent ticks");
    };
    assert!(silent >= 5, "HOLD came after only {silent} ticks");
    for _ in 0..50 {
        let s = recv(&rx, "State", LONG);
        assert!(s.flags & State::HOLD != 0, "still holding");
        assert_eq!(s.q_v, held.q_v, "q_v held still");
    }
    assert!((held.q_v[0] - last_q_v[0]).abs() < 0.002, "held near the last command");
    // Resume from the held q_v: accepted, HOLD clears, no jump.
    let mut resumed = None;
    for _ in 0..200 {
        let s = recv(&rx, "State", LONG);
        if s.flags & State::HOLD == 0 {
            resumed = Some(s);
            break;
        }
        publisher
            .put(&Command { seq: s.seq, q_v: held.q_v.clone(), qdot_v: vec![0.0; 7], combiner_id: "main".into() })
            .unwrap();
    }
    let resumed = resumed.expect("HOLD cleared after commands returned");
    assert_eq!(resumed.q_v, held.q_v);
}

/// The exit status and stderr of `strata lwr-sim` with a config file `name` holding
/// `text` (no router: a config it refuses never gets that far), and the file's path.
fn lwr_sim_with_config(set: &Set, name: &str, text: &str) -> (Option<i32>, String, String) {
    let path = set.file(name, text);
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_strata"))
        .args(["lwr-sim", "--connect", "tcp/127.0.0.1:1", "--config", &path])
        .output()
        .unwrap();
    (out.status.code(), String::from_utf8_lossy(&out.stderr).into_owned(), path)
}

#[test]
fn a_bad_config_file_is_refused_naming_file_and_line() {
    let set = Set::start("lwr-sim-bad-config");
    let refused = |name: &str, text: &str| lwr_sim_with_config(&set, name, text);
    let (code, stderr, path) = refused("bad-lwr.toml", "q0 = [0.0, 0.6, 0.0, -1.2, 0.0, 0.8, 0.0]\nwatchdog = 5\nwatchdgo = 3\n");
    assert_eq!(code, Some(2), "{stderr}");
    assert!(stderr.contains(&format!("{path}:3:")) && stderr.contains("watchdgo"), "{stderr}");
    // Inside [controller] and [scene] too: the line of the table and the key.
    let (code, stderr, path) = refused("bad-scene.toml", "[controller]\nrate_hz = 500.0\n[scene]\nkind = \"flexible_surface\"\nstiffness = 3.0\n");
    assert_eq!(code, Some(2), "{stderr}");
    assert!(stderr.contains(&format!("{path}:3:")) && stderr.contains("stiffness"), "{stderr}");
    // What the check refuses (NodeConfig::check, the launcher's too): the line and the key.
    let (code, stderr, path) = refused("bad-q0.toml", "watchdog = 5\nq0 = [0.0, 0.6, 0.0, -1.2, 0.0, 0.8, 3.0]\n");
    assert_eq!(code, Some(2), "{stderr}");
    assert!(stderr.contains(&format!("{path}:2: q0: entry 6: 3 is outside the limits")), "{stderr}");
    let (code, stderr, path) = refused("bad-k.toml", "[controller]\nrate_hz = 500.0\nstiffness = [400.0, 400.0]\n");
    assert_eq!(code, Some(2), "{stderr}");
    assert!(stderr.contains(&format!("{path}:3: controller.stiffness: has 2 entries")), "{stderr}");
    let (code, stderr, path) = refused("bad-step.toml", "max_step_rad = 0\n");
    assert_eq!(code, Some(2), "{stderr}");
    assert!(stderr.contains(&format!("{path}:1: max_step_rad:")), "{stderr}");
}

#[test]
fn pressing_on_the_flexible_surface_the_state_wrench_matches_truth_and_the_model_wrench() {
    use nalgebra::DVector;
    use strata_core::kinematics::{forward_kinematics, jacobian};
    use strata_schemas::Truth;
    let mut set = Set::start("lwr-sim-5");
    let bus = set.client();
    let (_sub, rx) = states(&bus);
    let (ttx, truths) = mpsc::channel();
    let _truth_sub = bus
        .subscribe::<Truth, _>(&bus.keys().truth(), move |r| {
            let _ = ttx.send(r.message.expect("Truth decodes"));
        })
        .unwrap();
    let _sim = lwr_sim(&mut set, &["--lockstep", "--config", concat!(env!("CARGO_MANIFEST_DIR"), "/deploy/hardware/flexible_surface.toml")]);
    let model = strata_core::RobotModel::from_urdf_str(strata_robots::KUKA_LWR4_URDF, None, Some(strata_robots::KUKA_LWR4_TOOL)).unwrap();
    // Push q_v 6 cm along +x (into the plate) over 1 s, then hold for 2 s.
    let first = recv(&rx, "State", LONG);
    let j = jacobian(&model, &forward_kinematics(&model, &first.q_v), model.tip);
    let push = strata_core::linalg::pinv(&j) * DVector::from_column_slice(&[0.06, 0.0, 0.0, 0.0, 0.0, 0.0]);
    let ticks = 1500;
    let stream = drive_lockstep(&bus, &rx, ticks, |k| {
        let s = (k as f64 / 500.0).min(1.0);
        std::array::from_fn(|i| push[i] * s)
    });
    let last = stream.last().unwrap();
    let truth = loop {
        let t = recv(&truths, "Truth", LONG);
        if t.seq == last.seq {
            break t;
        }
    };
    let surface = truth.contacts.iter().find(|c| c.object == "surface").expect("the surface reports its contact");
    let model_wrench = strata_core::tasks::model_wrench(&jacobian(&model, &forward_kinematics(&model, &last.q), model.tip), &[400.0; 7], &last.q_v, &last.q);
    assert!(surface.force[0] > 5.0, "pressing gives a real force ({} N)", surface.force[0]);
    let rel = |a: f64, b: f64| (a - b).abs() / b.abs();
    assert!(rel(last.wrench[0], surface.force[0]) < 0.05, "F/T {} vs truth {}", last.wrench[0], surface.force[0]);
    assert!(rel(model_wrench[0], surface.force[0]) < 0.05, "model {} vs truth {}", model_wrench[0], surface.force[0]);
    let plate = truth.objects.iter().find(|o| o.object == "surface").expect("the plate's joint");
    assert!(plate.position > 0.0, "the plate is pressed in ({} m)", plate.position);
}

#[test]
fn a_realtime_hardware_stalled_for_200_ms_resumes_on_its_period_instead_of_catching_up() {
    let mut set = Set::start("lwr-sim-stall");
    let bus = set.client();
    let (tx, rx) = mpsc::channel();
    let _sub = bus
        .subscribe::<State, _>(&bus.keys().state(), move |r| {
            let _ = tx.send((Instant::now(), r.message.expect("State decodes")));
        })
        .unwrap();
    let sim = lwr_sim(&mut set, &[]);
    recv(&rx, "first State", LONG);
    std::thread::sleep(Duration::from_millis(500));
    // The machine taking the process away, as a hypervisor does: SIGSTOP for 200 ms.
    set.proc(sim).signal("STOP");
    std::thread::sleep(Duration::from_millis(200));
    set.proc(sim).signal("CONT");
    let mut seen: Vec<(Instant, State)> = Vec::new();
    let end = Instant::now() + Duration::from_millis(800);
    while Instant::now() < end {
        if let Ok(s) = rx.recv_timeout(Duration::from_millis(50)) {
            seen.push(s);
        }
    }
    let gap = seen
        .windows(2)
        .position(|w| w[1].0 - w[0].0 > Duration::from_millis(100))
        .expect("the stop shows as a gap in the States");
    let resumed = seen[gap + 1].0;
    // Catching up would publish the ≈ 100 missed ticks back to back; restarting the schedule
    // publishes one per 2 ms period: ≈ 10 in the first 20 ms.
    let burst = seen[gap + 1..].iter().filter(|(at, _)| *at - resumed < Duration::from_millis(20)).count();
    assert!(burst <= 25, "{burst} States in the first 20 ms after the stall: the hardware caught up instead of restarting its schedule");
    // Simulated time goes on one period per tick, without a jump.
    for w in seen.windows(2) {
        assert_eq!(w[1].1.seq, w[0].1.seq + 1, "every tick is published");
        assert!((w[1].1.time - w[0].1.time - 0.002).abs() < 1e-9, "State.time advances one period per tick");
    }
    set.proc(sim).terminate(LONG);
    let log = set.proc(sim).log_text();
    assert!(log.contains("the schedule restarts from now"), "the restart is logged:\n{log}");
}

/// The Model served by a hardware whose config names its robot: `urdf` relative to the
/// config file's directory, `tool_link`, and `--robot`.
#[test]
fn a_config_naming_a_relative_urdf_serves_that_text_its_tool_link_and_the_robot_name() {
    let mut set = Set::start("lwr-sim-robot");
    // A copy of the bundled URDF whose tool link sits 0.1 m beyond the flange, so that the
    // served text can only come from the file; the config's tool link is the flange
    // (lwr_link_7), not the copy's deepest link.
    let fixed = "<child link=\"lwr_tool_link\"/>\n    <origin xyz=\"0 0 0\" rpy=\"0 0 0\"/>";
    assert!(strata_robots::KUKA_LWR4_URDF.contains(fixed));
    let urdf = strata_robots::KUKA_LWR4_URDF.replacen(fixed, "<child link=\"lwr_tool_link\"/>\n    <origin xyz=\"0 0 0.1\" rpy=\"0 0 0\"/>", 1);
    assert_ne!(urdf, strata_robots::KUKA_LWR4_URDF);
    std::fs::create_dir_all(set.dir.join("robots")).unwrap();
    std::fs::write(set.dir.join("robots/copy.urdf"), &urdf).unwrap();
    let config = set.file("hw.toml", "urdf = \"robots/copy.urdf\"\ntool_link = \"lwr_link_7\"\n");
    let bus = strata_bus::Bus::open(&strata_bus::BusOptions::client("arm2", &set.endpoint)).unwrap();
    let (_sub, rx) = states(&bus);
    let _sim = lwr_sim(&mut set, &["--lockstep", "--robot", "arm2", "--config", &config]);
    let state = recv(&rx, "State on strata/arm2/state", LONG);
    // State's Jacobian is the one at lwr_link_7 (the flange), not at the copy's deepest link.
    let flange = strata_core::RobotModel::from_urdf_str(&urdf, None, Some("lwr_link_7")).unwrap();
    let tool = strata_core::RobotModel::from_urdf_str(&urdf, None, None).unwrap();
    assert_eq!(tool.frames[tool.tip].name, "lwr_tool_link");
    let at = |m: &strata_core::RobotModel| strata_core::kinematics::jacobian(m, &strata_core::kinematics::forward_kinematics(m, &state.q), m.tip);
    let (j_flange, j_tool) = (at(&flange), at(&tool));
    assert!((&j_flange - &j_tool).abs().max() > 1e-3, "the two tool links give different Jacobians");
    for r in 0..6 {
        for c in 0..7 {
            assert!((state.jacobian.data[r * 7 + c] - j_flange[(r, c)]).abs() < 1e-12, "J[{r},{c}] is not the flange's");
        }
    }
    let deadline = Instant::now() + LONG;
    let served: Model = loop {
        if let Some(m) = bus.query::<Model>(&bus.keys().model(), Duration::from_millis(500)).unwrap() {
            break m.unwrap();
        }
        assert!(Instant::now() < deadline, "no Model reply on strata/arm2/model");
    };
    assert_eq!(served.robot, "arm2");
    assert!(served.urdf == urdf, "the Model holds the configured file's text");
    assert_eq!(served.tool_link, "lwr_link_7");
    assert_eq!(served.base_link, "lwr_base_link");
}

#[test]
fn a_config_naming_a_missing_urdf_or_an_unknown_tool_link_is_refused() {
    let set = Set::start("lwr-sim-bad-robot");
    std::fs::write(set.dir.join("copy.urdf"), strata_robots::KUKA_LWR4_URDF).unwrap();
    let refused = |name: &str, text: &str| lwr_sim_with_config(&set, name, text);
    let (code, stderr, path) = refused("missing.toml", "urdf = \"robots/none.urdf\"\n");
    assert_eq!(code, Some(2), "{stderr}");
    let missing = set.dir.join("robots/none.urdf").display().to_string();
    assert!(stderr.contains(&path) && stderr.contains(&missing), "names the config file and the URDF's path:\n{stderr}");
    let (code, stderr, path) = refused("tool.toml", "urdf = \"copy.urdf\"\ntool_link = \"lwr_gripper\"\n");
    assert_eq!(code, Some(2), "{stderr}");
    assert!(stderr.contains(&path) && stderr.contains("tool_link = \"lwr_gripper\""), "names the config file, the key and the tool link:\n{stderr}");
}

/// The (p50, count) of one histogram in the hardware's per-tick summary line, `NAME p50
/// A µs, p99 B µs, max C µs of N` (a figure in the last bucket as `≥ 20000`), or None for
/// `NAME none`.
fn tick_figures(log: &str, name: &str) -> Option<(u64, u64)> {
    let line = log
        .lines()
        .find_map(|l| l.strip_prefix("strata lwr-sim: per tick: "))
        .unwrap_or_else(|| panic!("no per-tick summary in:\n{log}"));
    let part = line
        .split("; ")
        .find_map(|p| p.strip_prefix(name))
        .unwrap_or_else(|| panic!("no '{name}' in '{line}'"));
    if part == "none" {
        return None;
    }
    let numbers: Vec<u64> = part
        .split(|c: char| !c.is_ascii_digit())
        .filter(|w| !w.is_empty())
        .map(|w| w.parse().unwrap())
        .collect();
    // The digits of "p50", A, "p99", B, C, N.
    assert_eq!(numbers.len(), 6, "'{name}' in '{line}': {numbers:?}");
    Some((numbers[1], numbers[5]))
}

/// The summary at the end says where a tick's time went: in lockstep the wait for the
/// Command is the combiner's answer time (here a test combiner that answers every State
/// 3 ms late; State 0's wait, the set's start-up, is not counted), the physics the
/// simulator's own; in realtime, each tick either sleeps to its deadline and wakes, or
/// its own work ran past the deadline.
#[test]
fn the_hardware_says_where_its_ticks_time_went() {
    let mut set = Set::start("lwr-sim-ticks");
    let bus = set.client();
    let (_sub, rx) = states(&bus);
    let sim = lwr_sim(&mut set, &["--lockstep"]);
    let _combiner = bus.alive_token(strata_bus::Role::Combiner, "main").unwrap();
    let publisher = bus.publisher::<Command>(&bus.keys().command()).unwrap();
    let (mut answered, deadline) = (0u64, Instant::now() + Duration::from_secs(60));
    while answered < 60 {
        assert!(Instant::now() < deadline, "lwr-sim stopped answering at State {answered}");
        let state = recv(&rx, "State", LONG);
        if state.seq < answered {
            continue; // a republished State
        }
        std::thread::sleep(Duration::from_millis(3));
        publisher
            .put(&Command { seq: state.seq, q_v: state.q_v.clone(), qdot_v: vec![0.0; 7], combiner_id: "main".into() })
            .unwrap();
        answered = state.seq + 1;
    }
    recv(&rx, "the last State", LONG);
    assert_eq!(set.proc(sim).terminate(LONG), Some(0), "lwr-sim stops cleanly on SIGTERM");
    let log = set.proc(sim).log_text();
    let (waited, waits) = tick_figures(&log, "waited for the Command ").expect("waits");
    assert!(waited >= 3000, "the wait holds the answer's 3 ms: p50 {waited} µs");
    let (physics, steps) = tick_figures(&log, "physics ").expect("steps");
    assert!(physics < waited, "a free-space step is shorter than the 3 ms answer: p50 {physics} µs, wait {waited} µs");
    // States 0–60 went out, each followed by its tick's physics; the run stopped waiting
    // for Command(60).
    assert_eq!((waits, steps), (59, 61), "a wait per State answered after the first, a step per State published");

    let realtime = set.spawn("lwr-sim-rt", "lwr-sim", &["--duration", "1", "--id", "rt"]);
    assert_eq!(set.proc(realtime).wait_exit(LONG), Some(0), "a 1 s realtime run ends by itself");
    let log = set.proc(realtime).log_text();
    let count = |name: &str| tick_figures(&log, name).map_or(0, |(_, n)| n);
    let (woke, overran) = (count("woke after the deadline "), count("ran past the deadline "));
    assert_eq!(woke + overran, 500, "a tick of 1 s at 500 Hz either woke at its deadline or ran past it: {woke} + {overran}");
    assert!(woke > overran, "free space at 500 Hz sleeps most ticks: {woke} woke, {overran} ran past");
}
