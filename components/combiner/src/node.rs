//! `strata combiner`: the zenoh shell around [`crate::machine::Combiner`].
//!
//! Startup: query the hardware's Model (URDF → joint limits, rate → Δt), watch
//! `strata/{robot}/alive/task/*` (with history, so tasks already running are known),
//! subscribe to `strata/{robot}/tasks/*` and `strata/{robot}/state`, declare
//! `strata/{robot}/alive/combiner/{id}`.
//!
//! Every State k opens a cycle. It is combined as soon as every awaited task (see
//! [`crate::machine::Combiner::waiting_for`]) has contributed for k — inside the zenoh
//! callback that brought the last contribution ([`strata_runtime::NodeShell`]), so the
//! cycle's path has no hop to another thread (each costs a context switch, and those, not
//! the math, dominate a component's CPU) — or, by the main thread, when the wait ends: `--deadline-ms` after the State arrived in realtime mode (default ¾ of a tick),
//! `--lockstep-timeout-ms` in lockstep mode (a task that misses it is not waited for
//! again until it answers; a hung task thus costs one timeout, then ages out after
//! `max_age`, or after `max_stall` when no task answers at all). In realtime mode a newer State replaces one not yet combined (counted as a
//! deadline miss). A State already answered (the lockstep hardware republishes State(k)
//! while it waits) is answered again with the same Command ([`strata_runtime::Answered`]);
//! an older one is a hardware that started over, combined anew.
//!
//! Status goes out on `strata/{robot}/status` at `--status-hz` (default 20) of wall time,
//! and with it the contributions combined since the one before on
//! `strata/{robot}/task_errors` (sooner, after a cycle's Command, once
//! [`TASK_ERRORS_FLUSH`] wait; the last ones as the node ends).
//! Refused contributions are logged once per task and category, then summed up in at most
//! one line a second ([`strata_runtime::RateLimitedLog`]).

use crate::machine::{Combiner, Config, TASK_ERRORS_FLUSH};
use std::time::{Duration, Instant};
use strata_bus::{Liveliness, Publisher, Role};
use strata_core::{LimitHandling, Method, RobotModel};
use strata_runtime::{stop_flag, Answered, BusArgs, Exit, NodeShell, Older, Problem, RateLimitedLog};
use strata_schemas::{Command, Contribution, State, Status, TaskErrors};

/// The defaults of the options a deploy file's `[combiner]` may set (the machine's
/// [`Config::default`] is made of the same constants).
pub use crate::machine::{DEFAULT_BLEND_S, DEFAULT_DAMPING, DEFAULT_LIMIT_BAND_RAD, DEFAULT_MAX_AGE, DEFAULT_MAX_STALL};
/// The id of a combiner unless told otherwise (`strata run` starts it so).
pub const DEFAULT_ID: &str = "main";
/// Status messages per second unless told otherwise.
pub const DEFAULT_STATUS_HZ: f64 = 20.0;

/// Options of `strata combiner`.
#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    pub bus: BusArgs,
    /// Eq. 26 (joint-space optimal, the paper's) or eq. 27 (task-space optimal).
    #[arg(long, default_value = "eq26", value_parser = ["eq26", "eq27"])]
    pub method: String,
    /// A task whose newest contribution is this many cycles behind the newest one of any
    /// task is left out (a hung task); until then its last contribution stands in, so a
    /// task descheduled for a few ms under load keeps its place in the hierarchy.
    #[arg(long, default_value_t = DEFAULT_MAX_AGE)]
    pub max_age: u64,
    /// A task whose newest contribution is this many cycles behind the State is left out
    /// even when every task is that late (a stall of the whole pipeline is bridged with
    /// the last contributions until then); also how far a contribution may answer a State
    /// before or after the newest seen.
    #[arg(long, default_value_t = DEFAULT_MAX_STALL)]
    pub max_stall: u64,
    /// Most rows one task may contribute (0: 2n); larger contributions are refused, and
    /// payloads longer than such a contribution are refused before decoding.
    #[arg(long, default_value_t = 0, value_name = "ROWS")]
    pub max_rows: usize,
    /// Blend time on every add/remove (s); 0 switches at once.
    #[arg(long, default_value_t = DEFAULT_BLEND_S, value_name = "S")]
    pub blend_s: f64,
    /// Wait for every live task's contribution to State k before answering it.
    #[arg(long)]
    pub lockstep: bool,
    /// A task the first cycle waits for, however long it takes (repeatable): with every
    /// task of a set named, two lockstep runs start alike and give identical results.
    #[arg(long, value_name = "ID")]
    pub expect: Vec<String>,
    /// Realtime: how long after a State arrives it is combined at the latest (ms);
    /// default ¾ of the hardware's tick.
    #[arg(long, value_name = "MS")]
    pub deadline_ms: Option<f64>,
    /// Lockstep: how long to wait for a task before going on without it (ms).
    #[arg(long, default_value_t = 1000.0, value_name = "MS")]
    pub lockstep_timeout_ms: f64,
    /// Damping of every pseudo-inverse (0: none).
    #[arg(long, default_value_t = DEFAULT_DAMPING)]
    pub damping: f64,
    /// Joint limits: "lock" locks a joint at its limit (section V-C, the paper's; q̇_v
    /// jumps), "smooth" takes it out of the hierarchy continuously inside a band.
    #[arg(long, default_value = "lock", value_name = "HOW")]
    pub limits: String,
    /// Band of `--limits smooth` (rad) [default: 0.1]; refused with `--limits lock`.
    #[arg(long, value_name = "RAD")]
    pub limit_band_rad: Option<f64>,
    /// Bound the energy ½ (q_v − q)ᵀ K (q_v − q) of the controller's spring (J; K from the
    /// hardware's Model): a q_v beyond it is brought back to it, keeping what the highest
    /// level holds through the spring (docs/ARCHITECTURE.md). Default: no bound.
    #[arg(long, value_name = "J")]
    pub max_spring_energy_j: Option<f64>,
    /// Status messages per second.
    #[arg(long, default_value_t = DEFAULT_STATUS_HZ)]
    pub status_hz: f64,
    /// Id of this combiner in its liveliness token.
    #[arg(long, default_value = DEFAULT_ID)]
    pub id: String,
    /// How long to wait for the hardware's Model (s).
    #[arg(long, default_value_t = 30.0, value_name = "S")]
    pub model_timeout: f64,
    /// Run this subtask (a task config file, as `strata task --config`) in this process,
    /// beside the combiner: repeatable. Each is still its own task on the bus (its own key,
    /// liveliness token and State subscription; `--lockstep` and `--model-timeout` apply
    /// to it too, `strata task`'s other options keep their defaults), and in the clear
    /// they share the combiner's zenoh session, so their contributions reach it inside the
    /// process instead of over a link. With `--certs` each opens its own session with its
    /// own certificate (and only the combiner's listens on `--listen`).
    #[arg(long, value_name = "FILE")]
    pub task: Vec<std::path::PathBuf>,
}

fn ns(d: Duration) -> u64 {
    d.as_nanos().min(u64::MAX as u128) as u64
}

/// What `strata combiner` refuses in its settings before it starts, keyed as a deploy
/// file's `[combiner]` writes them (`blend_s` = `--blend-s`): the launcher checks a deploy
/// file with it. Gives the method and the joint-limit handling (`limits` "lock" or
/// "smooth"; `limit_band_rad`, for "smooth" only, default [`DEFAULT_LIMIT_BAND_RAD`]).
pub fn check_settings(
    method: &str,
    blend_s: f64,
    damping: f64,
    status_hz: f64,
    limits: &str,
    limit_band_rad: Option<f64>,
) -> Result<(Method, LimitHandling), Problem> {
    let method: Method = method.parse().map_err(|e| Problem::new("method", e))?;
    if !(blend_s >= 0.0 && blend_s.is_finite()) {
        return Err(Problem::new("blend_s", format!("{blend_s} is not a non-negative number of seconds")));
    }
    if !(damping >= 0.0 && damping.is_finite()) {
        return Err(Problem::new("damping", format!("{damping} is not a non-negative number")));
    }
    if !(status_hz >= 10.0 && status_hz.is_finite()) {
        return Err(Problem::new("status_hz", format!("{status_hz} is below 10 (Status at 10 Hz at least: docs/ARCHITECTURE.md §4)")));
    }
    let limits = match (limits, limit_band_rad) {
        ("lock", None) => LimitHandling::Lock,
        ("lock", Some(band)) => {
            return Err(Problem::new("limit_band_rad", format!("{band}: a band applies to limits = \"smooth\" only (limits is \"lock\")")));
        }
        ("smooth", band) => {
            let band = band.unwrap_or(DEFAULT_LIMIT_BAND_RAD);
            if !(band > 0.0 && band.is_finite()) {
                return Err(Problem::new("limit_band_rad", format!("{band} is not a positive number of radians")));
            }
            LimitHandling::Smooth { band }
        }
        (other, _) => return Err(Problem::new("limits", format!("unknown handling '{other}' (expected \"lock\" or \"smooth\")"))),
    };
    Ok((method, limits))
}

/// What `run` refuses in its options before it touches the network; gives the method and
/// the joint-limit handling.
pub fn check_args(args: &Args) -> Result<(Method, LimitHandling), Exit> {
    let settings = check_settings(&args.method, args.blend_s, args.damping, args.status_hz, &args.limits, args.limit_band_rad)
        .map_err(|p| Exit::Input(format!("--{}: {}", p.key.replace('_', "-"), p.reason)))?;
    if let Some(e) = args.max_spring_energy_j {
        strata_core::energy::check_max_spring_energy(e).map_err(|r| Exit::Input(format!("--max-spring-energy-j: {r}")))?;
    }
    strata_bus::keys::check_id(&args.id).map_err(|e| Exit::Input(format!("--id: {e}")))?;
    Ok(settings)
}

/// Runs the node until SIGINT/SIGTERM, with the `--task`s beside it.
pub fn run(args: Args) -> Result<(), Exit> {
    check_args(&args)?;
    if !args.task.is_empty() {
        return run_with_tasks(args);
    }
    let stop = stop_flag()?;
    let bus = args.bus.open_as(&strata_security::Identity::Combiner)?;
    run_on(bus, true, args, stop)
}

/// The combiner and its `--task`s in this process: the tasks as `strata task` runs
/// co-located ones, the combiner beside them on their session (in the clear) or its own.
fn run_with_tasks(mut args: Args) -> Result<(), Exit> {
    let mut bus = args.bus.clone();
    if bus.security.certs.is_some() {
        // Each task then opens a session of its own: the combiner's alone listens.
        bus.listen.clear();
    }
    let tasks = strata_task::node::Args {
        bus,
        config: std::mem::take(&mut args.task),
        id: None,
        model_timeout: args.model_timeout,
        lockstep: args.lockstep,
        constraint_max_age: strata_task::node::DEFAULT_CONSTRAINT_MAX_AGE,
        constraint_wait: strata_task::node::DEFAULT_CONSTRAINT_WAIT_S,
    };
    strata_task::node::run_with(
        tasks,
        Some(Box::new(move |shared, stop| match shared {
            Some(bus) => run_on(bus, false, args, stop),
            None => {
                let bus = args.bus.open_as(&strata_security::Identity::Combiner)?;
                run_on(bus, true, args, stop)
            }
        })),
    )
}

/// Runs the node on `bus` until `stop`; `owns_session`: ending it closes the session (not
/// when other nodes of the process share it).
pub fn run_on(bus: strata_bus::Bus, owns_session: bool, args: Args, stop: std::sync::Arc<std::sync::atomic::AtomicBool>) -> Result<(), Exit> {
    let (method, limits) = check_args(&args)?;
    let model_msg = strata_runtime::wait_for_model_as(&bus, &format!("strata combiner {}", args.id), args.model_timeout, &stop)?;
    let model = RobotModel::from_urdf_str(&model_msg.urdf, Some(&model_msg.base_link), Some(&model_msg.tool_link))
        .map_err(|e| Exit::Failure(format!("the hardware's URDF: {e}")))?;
    if !(model_msg.rate_hz > 0.0 && model_msg.rate_hz.is_finite()) {
        return Err(Exit::Failure(format!("the hardware's rate {} Hz is unusable", model_msg.rate_hz)));
    }
    let dt = 1.0 / model_msg.rate_hz;
    let config = Config {
        method,
        max_age: args.max_age,
        max_stall: args.max_stall,
        blend_s: args.blend_s,
        damping: args.damping,
        limits,
        max_rows: args.max_rows,
        max_spring_energy_j: args.max_spring_energy_j,
        ..Config::default()
    };
    if args.max_spring_energy_j.is_some() && (model_msg.stiffness.len() != model.dof() || !model_msg.stiffness.iter().all(|k| k.is_finite() && *k >= 0.0)) {
        return Err(Exit::Failure(format!(
            "--max-spring-energy-j needs the controller's stiffness, one finite K ≥ 0 per joint, and the hardware's Model gives {:?} for {} joints",
            model_msg.stiffness,
            model.dof()
        )));
    }
    let machine = Combiner::new(model.limits(), dt, config).with_id(&args.id).with_stiffness(&model_msg.stiffness);
    let wait = if args.lockstep {
        Duration::from_secs_f64(args.lockstep_timeout_ms.max(0.0) / 1e3)
    } else {
        Duration::from_secs_f64(args.deadline_ms.map_or(0.75 * dt, |ms| ms.max(0.0) / 1e3))
    };

    let responder = Responder {
        machine,
        commands: bus.publisher_for::<Command>(&bus.keys().command(), args.lockstep)?,
        task_errors: bus.report_publisher_for::<TaskErrors>(&bus.keys().task_errors(), args.lockstep)?,
        task_errors_seq: 0,
        lockstep: args.lockstep,
        expect: args.expect.clone(),
        wait,
        pending: None,
        answered: Answered::new(Older::StartOver),
        last_arrival: None,
        skipped: 0,
        latency_ns: 0,
        compute_ns: 0,
        refusals: RateLimitedLog::new("strata combiner", "refused contributions"),
    };
    let n = model.dof();
    let mut shell = if owns_session { NodeShell::new(bus, stop, responder) } else { NodeShell::sharing(bus, stop, responder) };
    shell.watch_alive(Some(Role::Task), |r, l| r.alive(l))?;
    let keys = shell.keys().clone();
    let limit_keys = keys.clone();
    shell.subscribe_with_limit::<Contribution, _, _>(
        &keys.all_tasks(),
        move |key| limit_keys.task_id_of(key).map_or(0, |id| config.payload_limit(id, n)),
        move |r, m| {
            let Some(id) = keys.task_id_of(&m.key) else { return Ok(()) };
            r.contribution(id, m.message.map_err(|e| e.to_string()))
        },
    )?;
    // The token before the first Command: the hardware applies the Commands of a live
    // combiner only.
    shell.declare_alive(Role::Combiner, &args.id)?;
    // Let the liveliness history arrive before the first State, so that tasks already
    // running are waited for from the first cycle.
    std::thread::sleep(Duration::from_millis(300));
    let key = shell.keys().state();
    shell.subscribe::<State, _>(&key, |r, m| match m.message {
        Ok(s) => r.state(Box::new(s), Instant::now()),
        Err(e) => {
            eprintln!("strata combiner: a State payload does not decode: {e}");
            Ok(())
        }
    })?;
    let statuses = shell.bus().publisher_for::<Status>(&shell.keys().status(), args.lockstep)?;
    eprintln!(
        "strata combiner {}: {} joints at {} Hz, {:?}, limits {:?}, max_age {}, max_stall {}, at most {} rows per task, blend {} s, energy bound {}, {}",
        args.id,
        model.dof(),
        model_msg.rate_hz,
        method,
        limits,
        args.max_age,
        args.max_stall,
        config.rows_limit(n),
        args.blend_s,
        args.max_spring_energy_j.map_or("none".to_owned(), |e| format!("{e} J")),
        if args.lockstep { "lockstep" } else { "realtime" }
    );

    // The callbacks combine as soon as the last awaited contribution is in; this thread
    // only ends waits that time out and sends Status. It wakes when the wait for the
    // pending State ends, or, with none pending, when the next State's wait would end if
    // it came on time: once per cycle in the steady state.
    let tick = Duration::from_secs_f64(dt);
    let status_period = Duration::from_secs_f64(1.0 / args.status_hz);
    let mut next_status = Instant::now();
    let mut status_seq = 0u64;
    let mut combiner = shell.run_until_stopped_then(
        |c| {
            c.combine_if_due()?;
            let now = Instant::now();
            c.refusals.flush(now);
            if now >= next_status {
                let mut status = c.machine.status(status_seq);
                status.latency_ns = c.latency_ns;
                status.compute_ns = c.compute_ns;
                status.deadline_misses += c.skipped;
                statuses.put(&status)?;
                c.publish_task_errors()?;
                status_seq += 1;
                next_status += status_period;
                if next_status < now {
                    next_status = now + status_period;
                }
            }
            let wake = match (&c.pending, c.last_arrival) {
                (Some((_, arrived)), _) if *arrived + wait > now => *arrived + wait,
                // Past its wait and still pending: the first State, waiting for every
                // `--expect`ed task; look again in a millisecond.
                (Some(_), _) => now + Duration::from_millis(1),
                (None, Some(last)) if now.duration_since(last) < 10 * tick => (last + tick + wait).max(now + tick / 4),
                (None, _) => now + Duration::from_millis(10),
            };
            Ok(wake.min(next_status))
        },
        |c| c.publish_task_errors(),
    )?;
    combiner.refusals.finish(Instant::now());
    let cycles = combiner.machine.status(0).cycles;
    eprintln!("strata combiner {}: stopped after {cycles} cycles", args.id);
    if let Some(e) = args.max_spring_energy_j {
        let (capped, kept) = combiner.machine.energy_capped();
        eprintln!("strata combiner {}: the {e} J energy bound changed q_v in {capped} cycles ({kept} keeping level 1)", args.id);
    }
    Ok(())
}

/// The node's state between the zenoh callbacks (State, contributions, liveliness) and the
/// main thread (timeouts, Status): the state of its [`NodeShell`].
struct Responder {
    machine: Combiner,
    commands: Publisher<Command>,
    task_errors: Publisher<TaskErrors>,
    task_errors_seq: u64,
    lockstep: bool,
    expect: Vec<String>,
    /// How long after its arrival a State is combined at the latest.
    wait: Duration,
    /// The State being waited on, and when it arrived.
    pending: Option<(Box<State>, Instant)>,
    /// The last State answered and its Command (a repeated State gets it again).
    answered: Answered<Command>,
    last_arrival: Option<Instant>,
    /// States replaced before they were answered (deadline misses).
    skipped: u64,
    latency_ns: u64,
    compute_ns: u64,
    /// Refused contributions: each task and category logged once, then summed up once a
    /// second (a flood of bad payloads must not flood the log).
    refusals: RateLimitedLog,
}

impl Responder {
    /// The contributions combined since the last TaskErrors, if any.
    fn publish_task_errors(&mut self) -> Result<(), Exit> {
        let Some(log) = self.machine.take_task_errors(self.task_errors_seq) else { return Ok(()) };
        self.task_errors_seq += 1;
        self.task_errors.put(&log).map_err(Exit::from)
    }

    fn state(&mut self, state: Box<State>, arrived: Instant) -> Result<(), Exit> {
        self.last_arrival = Some(arrived);
        for refusal in self.machine.state_arrived(state.seq) {
            self.refusals
                .log(arrived, &format!("task {}", refusal.task), refusal.category, || refusal.to_string());
        }
        if let Some(c) = self.answered.repeat(state.seq) {
            // The hardware repeats a State we answered: repeat the answer.
            return self.commands.put(c).map_err(Exit::from);
        }
        if self.pending.as_ref().is_some_and(|(p, _)| p.seq == state.seq) {
            return Ok(()); // a repeat of the State being waited on
        }
        if let Some((old, _)) = &self.pending {
            if self.lockstep {
                eprintln!("strata combiner: State {} replaced State {} before it was answered", state.seq, old.seq);
            }
            self.skipped += 1;
        }
        self.pending = Some((state, arrived));
        self.combine_if_due()
    }

    fn contribution(&mut self, id: &str, payload: Result<Contribution, String>) -> Result<(), Exit> {
        if let Err(refusal) = self.machine.contribution(id, payload) {
            self.refusals
                .log(Instant::now(), &format!("task {}", refusal.task), refusal.category, || refusal.to_string());
        }
        self.combine_if_due()
    }

    fn alive(&mut self, l: Liveliness) -> Result<(), Exit> {
        eprintln!("strata combiner: task {} {}", l.id, if l.alive { "alive" } else { "gone (liveliness)" });
        self.machine.alive(&l.id, l.alive);
        self.combine_if_due()
    }

    /// Combines the pending State when nobody is awaited any more or its wait is over; the
    /// first State waits, without a time limit, until every `--expect`ed task has
    /// contributed (for this State or one at most `max_age` before it: over a slow link
    /// the answer to a State comes after the next State).
    fn combine_if_due(&mut self) -> Result<(), Exit> {
        let due = self.pending.as_ref().is_some_and(|(s, arrived)| {
            let expected = self.answered.last().is_some() || self.expect.iter().all(|id| self.machine.has_contributed(id, s.seq));
            expected && (!self.machine.is_waiting(s.seq) || arrived.elapsed() >= self.wait)
        });
        if !due {
            return Ok(());
        }
        let (state, arrived) = self.pending.take().expect("due implies pending");
        let started = Instant::now();
        match self.machine.cycle(&state) {
            Ok(cycle) => {
                self.compute_ns = ns(started.elapsed());
                let sent = self.commands.put(&cycle.command);
                self.latency_ns = ns(arrived.elapsed());
                for id in &cycle.joined {
                    eprintln!("strata combiner: task {id} joined at State {}", state.seq);
                }
                for id in &cycle.left {
                    eprintln!("strata combiner: task {id} left at State {}", state.seq);
                }
                self.answered.record(state.seq, cycle.command);
                sent?;
                if self.machine.task_errors_waiting() >= TASK_ERRORS_FLUSH {
                    self.publish_task_errors()?;
                }
                Ok(())
            }
            Err(e) => {
                eprintln!("strata combiner: refused {e}");
                Ok(())
            }
        }
    }
}
