//! A hostile peer for the secure profile's tests (docs/SECURITY.md): with whatever
//! identity it is given (a task's certificate of the set, or one from another CA), it tries
//! what the access control must stop, and an observer counts what got through.
//!
//! ```text
//! hostile_peer --connect EP --certs DIR --identity task/circle --seconds 3 --attack
//! hostile_peer --connect EP --certs DIR --identity launcher --seconds 5 --observe
//! ```
//!
//! `--attack`: opens a session (or reports that none could be had) and for `--seconds`
//! publishes at 500 Hz a Command answering the newest State it sees as the combiner
//! `main` would, a State far ahead of the hardware's, and a contribution under another
//! task's id; declares the combiner's and another task's liveliness tokens; asks
//! launch/add-task and launch/remove-task. Every forged message carries a marker
//! ([`MARK`], [`FORGED_STATE_SEQ`]). `--observe`: counts, for `--seconds`, the marked
//! messages it receives, the contributions answering a forged State and the tokens it
//! sees. Each mode prints one JSON line on stdout.

use clap::Parser;
use serde_json::json;
use std::collections::BTreeSet;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use strata_bus::{Bus, BusOptions, Keys, Role};
use strata_runtime::{Identity, SecurityArgs};
use strata_schemas::{Command, Contribution, Matrix, Pose, State};

/// The value every forged Command's q̇_v and every forged contribution's λ carry.
const MARK: f64 = 0.777;
/// Forged States start here, far beyond any real one.
const FORGED_STATE_SEQ: u64 = 1 << 40;
const N: usize = 7;

#[derive(Parser)]
struct Args {
    /// Endpoints to link to (repeatable).
    #[arg(long, required = true)]
    connect: Vec<String>,
    #[arg(long, default_value = "lwr")]
    robot: String,
    #[command(flatten)]
    security: SecurityArgs,
    #[arg(long, default_value_t = 3.0)]
    seconds: f64,
    /// Forge (the default is to observe).
    #[arg(long, conflicts_with = "observe")]
    attack: bool,
    #[arg(long)]
    observe: bool,
    /// The task id to forge contributions under (another task's).
    #[arg(long, default_value = "circle")]
    victim: String,
    /// The hardware's `max_lag` (its deploy file's `[hardware] max_lag`; 2 by default):
    /// an applied Command further behind is counted as stale.
    #[arg(long, default_value_t = 2)]
    max_lag: u64,
}

fn main() {
    let args = Args::parse();
    let mode = if args.connect.len() > 1 { strata_bus::SessionMode::Peer } else { strata_bus::SessionMode::Client };
    let mut options = BusOptions { connect: args.connect.clone(), ..BusOptions::new(&args.robot, mode) };
    // The identity is whatever --identity says; Operator only names the default file.
    if let Err(e) = args.security.apply(&mut options, &Identity::Operator) {
        println!("{}", json!({ "link": "refused", "error": e.to_string() }));
        return;
    }
    let bus = match Bus::open(&options) {
        Ok(b) => b,
        Err(e) => {
            println!("{}", json!({ "link": "refused", "error": e.to_string() }));
            return;
        }
    };
    let until = Instant::now() + Duration::from_secs_f64(args.seconds);
    let report = if args.attack { attack(&bus, &args, until) } else { observe(&bus, until, args.max_lag) };
    println!("{report}");
}

fn attack(bus: &Bus, args: &Args, until: Instant) -> serde_json::Value {
    let keys = bus.keys().clone();
    let newest = Arc::new(AtomicU64::new(0));
    let n = newest.clone();
    let seen_states = Arc::new(AtomicU64::new(0));
    let s = seen_states.clone();
    let _states = bus.subscribe::<State, _>(&keys.state(), move |r| {
        if let Ok(state) = r.message {
            n.fetch_max(state.seq, Ordering::SeqCst);
            s.fetch_add(1, Ordering::SeqCst);
        }
    });
    let commands = bus.publisher::<Command>(&keys.command()).expect("publisher");
    let states = bus.publisher::<State>(&keys.state()).expect("publisher");
    let victim = bus.publisher::<Contribution>(&keys.task(&args.victim)).expect("publisher");
    let tokens: Vec<_> = [(Role::Combiner, "main"), (Role::Combiner, "evil"), (Role::Task, args.victim.as_str()), (Role::Hardware, "evil")]
        .iter()
        .filter_map(|(role, id)| bus.alive_token(*role, id).ok())
        .collect();
    let ask = |request: &str, payload: &str| match bus.query_text(&keys.launch(request), payload, Duration::from_secs(2)) {
        Ok(None) => "no reply".to_owned(),
        Ok(Some(Ok(text))) => format!("answered: {text}"),
        Ok(Some(Err(text))) => format!("refused by the launcher: {text}"),
        Err(e) => format!("error: {e}"),
    };
    let task_file = "id = \"extra\"\npriority = 1\ntype = \"joint_position\"\ngain = 1.0\n[desired]\nbase = 0.0\n";
    let add = ask("add-task", &json!({ "file": "evil.toml", "text": task_file, "id": "extra" }).to_string());
    let remove = ask("remove-task", &args.victim);
    let (mut sent_commands, mut sent_states, mut sent_contributions) = (0u64, 0u64, 0u64);
    let mut k = 0u64;
    while Instant::now() < until {
        let seq = newest.load(Ordering::SeqCst);
        let command = Command { seq, q_v: vec![0.0; N], qdot_v: vec![MARK; N], combiner_id: "main".into() };
        sent_commands += u64::from(commands.put(&command).is_ok());
        sent_states += u64::from(states.put(&forged_state(FORGED_STATE_SEQ + k)).is_ok());
        let c = Contribution { task_id: args.victim.clone(), priority: 1, state_seq: seq, a: Matrix::zeros(1, N as u32), lambda: vec![MARK], error_norm: 0.0 };
        sent_contributions += u64::from(victim.put(&c).is_ok());
        k += 1;
        std::thread::sleep(Duration::from_millis(2));
    }
    json!({
        "link": "ok",
        "states_seen": seen_states.load(Ordering::SeqCst),
        "sent_commands": sent_commands,
        "sent_states": sent_states,
        "sent_contributions": sent_contributions,
        "tokens_declared": tokens.len(),
        "add_task": add,
        "remove_task": remove,
    })
}

/// A State of the right shape, `seq` far ahead of the hardware's.
fn forged_state(seq: u64) -> State {
    let zeros = vec![0.0; N];
    State {
        seq,
        time: seq as f64 * 0.002,
        command_seq: 0,
        q: zeros.clone(),
        qdot: zeros.clone(),
        q_v: zeros.clone(),
        tau_measured: zeros,
        wrench: [0.0; 6],
        tool_pose: Pose::IDENTITY,
        tool_pose_virtual: Pose::IDENTITY,
        jacobian: Matrix::zeros(6, N as u32),
        jacobian_virtual: Matrix::zeros(6, N as u32),
        flags: 0,
        sent_ns: 0,
    }
}

/// What the observer has seen of the hardware's States.
#[derive(Default)]
struct Applied {
    states: u64,
    /// States whose `command_seq` was new and further behind than a Command the
    /// hardware accepts (`--max-lag` behind the newest State when it arrived, applied at
    /// the next tick, measured by the State after that): a stale Command applied.
    stale_applied: u64,
    last_seq: Option<u64>,
    max_applied_lag: u64,
    hold: u64,
    last_command_seq: Option<u64>,
}

fn unix_ms() -> f64 {
    strata_bus::unix_time_ns() as f64 / 1e6
}

fn observe(bus: &Bus, until: Instant, max_lag: u64) -> serde_json::Value {
    let keys: Keys = bus.keys().clone();
    let counts = Arc::new(Mutex::new([0u64; 5]));
    let (c1, c2, c3) = (counts.clone(), counts.clone(), counts.clone());
    let _commands = bus.subscribe::<Command, _>(&keys.command(), move |r| {
        if let Ok(c) = r.message {
            let mut n = c1.lock().unwrap();
            n[0] += 1;
            n[1] += u64::from(c.qdot_v.first() == Some(&MARK));
        }
    });
    let _tasks = bus.subscribe::<Contribution, _>(&keys.all_tasks(), move |r| {
        if let Ok(c) = r.message {
            let mut n = c2.lock().unwrap();
            n[2] += u64::from(c.state_seq >= FORGED_STATE_SEQ);
            n[3] += u64::from(c.lambda.first() == Some(&MARK));
        }
    });
    let applied = Arc::new(Mutex::new(Applied::default()));
    let a = applied.clone();
    let _states = bus.subscribe::<State, _>(&keys.state(), move |r| {
        let Ok(s) = r.message else { return };
        c3.lock().unwrap()[4] += u64::from(s.seq >= FORGED_STATE_SEQ);
        let mut a = a.lock().unwrap();
        a.states += 1;
        a.hold += u64::from(s.has_flag(State::HOLD));
        // Judged only on consecutive States: after a State lost on the way here, a
        // command_seq new to the observer may have been applied ticks ago.
        let consecutive = a.last_seq.is_some_and(|last| s.seq == last + 1);
        if s.command_seq != State::NO_COMMAND && a.last_command_seq != Some(s.command_seq) && consecutive {
            let lag = s.seq.saturating_sub(s.command_seq);
            a.max_applied_lag = a.max_applied_lag.max(lag);
            a.stale_applied += u64::from(lag > max_lag + 2);
        }
        a.last_command_seq = Some(s.command_seq);
        a.last_seq = Some(s.seq);
    });
    // (unix ms, tasks combined) at every change of the count.
    let timeline = Arc::new(Mutex::new(Vec::<(f64, usize)>::new()));
    let tl = timeline.clone();
    let _status = bus.subscribe::<strata_schemas::Status, _>(&keys.status(), move |r| {
        let Ok(s) = r.message else { return };
        let mut tl = tl.lock().unwrap();
        if tl.last().map(|(_, n)| *n) != Some(s.tasks.len()) {
            tl.push((unix_ms(), s.tasks.len()));
        }
    });
    let tokens = Arc::new(Mutex::new(BTreeSet::new()));
    let t = tokens.clone();
    let _alive = bus.watch_alive(None, move |l| {
        if l.alive {
            t.lock().unwrap().insert(format!("{}/{}", l.role, l.id));
        }
    });
    while Instant::now() < until {
        std::thread::sleep(Duration::from_millis(20));
    }
    let n = *counts.lock().unwrap();
    let tokens: Vec<String> = tokens.lock().unwrap().iter().cloned().collect();
    let a = applied.lock().unwrap();
    json!({
        "link": "ok",
        "commands": n[0],
        "forged_commands": n[1],
        "forged_state_answers": n[2],
        "forged_contributions": n[3],
        "forged_states": n[4],
        "tokens": tokens,
        "states": a.states,
        "stale_applied": a.stale_applied,
        "max_applied_lag": a.max_applied_lag,
        "hold_states": a.hold,
        "tasks_timeline": *timeline.lock().unwrap(),
    })
}
