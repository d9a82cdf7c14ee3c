//! `strata lwr-sim`: the simulated LWR as a hardware node on the bus (docs/ARCHITECTURE.md
//! §2 The cycle, §3 Key expressions, §4 Messages).
//!
//! Every tick k it publishes State(k) and Truth(k) first, what a robot measures at its
//! tick: the motion up to tick k, with the set point it ran under (applied at tick k − 1:
//! its q_v, `command_seq` and the rules' flags for it; State(k) is one instant). Then it
//! steps the physics of tick k under the set point applied at tick k (the q_v of
//! Command(k − 1)), while the tasks and the combiner answer State(k), and applies the q_v
//! of Command(k) at tick k + 1: State(k + 2) echoes it. So the physics is off the cycle's
//! path: State(k) leaves at the tick, not a physics step after it. In **lockstep** it
//! applies a set point only once Command(k) has arrived (and republishes State(k) every
//! 50 ms while it waits, so a late combiner finds it); in **realtime** it ticks on the
//! wall clock.
//!
//! The node is a shell: it receives, hands every Command to strata-hardware's
//! [`HardwareRules`] (which Command the tick applies, refusal, the watchdog and HOLD, the
//! State flags) and [`TickSchedule`] (the realtime deadlines and their restart after a
//! stall), steps the simulator with the q_v the rules give, and publishes.
//!
//! All poses, Jacobians and wrenches in State are in the robot's base frame (the URDF
//! root), the frame strata-core works in.

use crate::{LwrSim, Step};
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};
use strata_bus::{Received, Role};
use strata_core::kinematics::{forward_kinematics, frame_pose, jacobian};
use strata_core::RobotModel;
use strata_hardware::{HardwareRules, RulesConfig, StateHeader, TickSchedule};
use strata_runtime::{stop_flag, BusArgs, Exit, MicrosHistogram};
use strata_schemas::{Command, ContactTruth, Matrix, Model, ObjectJointTruth, Pose, State, Truth};

pub use crate::config::{NodeConfig, PerJoint, RobotDescription};
pub use strata_hardware::{check_command, Refusal};

/// Options of `strata lwr-sim`.
#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    pub bus: BusArgs,
    /// Node config (TOML): urdf, tool_link, q0, watchdog, max_step_rad, [controller]
    /// (SimConfig) and [scene]. Defaults to the paper's setup in free space.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Step only when the Command answering the last State has arrived (deterministic).
    #[arg(long)]
    pub lockstep: bool,
    /// Stop after this many simulated seconds (default: run until SIGINT/SIGTERM).
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
    /// Id of this hardware in its liveliness token.
    #[arg(long, default_value = "lwr-sim")]
    pub id: String,
}

/// The F/T wrench of a tick in the robot's base frame (the simulator reports it in the
/// world; the moment is about the tool origin either way).
fn wrench_in_base(world: [f64; 6], base: &nalgebra::Isometry3<f64>) -> [f64; 6] {
    let r = base.rotation.inverse();
    let f = r * nalgebra::Vector3::new(world[0], world[1], world[2]);
    let m = r * nalgebra::Vector3::new(world[3], world[4], world[5]);
    [f.x, f.y, f.z, m.x, m.y, m.z]
}

/// Ground truth of the scene at `seq`, in the world frame.
fn truth_message(sim: &LwrSim, seq: u64) -> Truth {
    let truth = sim.truth();
    Truth {
        seq,
        time: truth.time,
        tool_pose: Pose::from_isometry(&truth.tool_pose),
        contacts: truth
            .contacts
            .into_iter()
            .map(|c| ContactTruth { object: c.object, force: c.force, torque: c.torque })
            .collect(),
        objects: truth
            .objects
            .into_iter()
            .map(|o| ObjectJointTruth { object: o.object, position: o.position, velocity: o.velocity })
            .collect(),
    }
}

/// Builds the State of the current tick from the simulator's last step (what the robot
/// measures at the tick, with the set point the step ran under) and the controller's
/// model.
fn state_message(model: &RobotModel, step: &Step, seq: u64, command_seq: u64, flags: u32, wrench: [f64; 6]) -> State {
    let at_q = forward_kinematics(model, &step.q);
    let at_qv = forward_kinematics(model, &step.q_v);
    State {
        seq,
        time: step.time,
        command_seq,
        q: step.q.clone(),
        qdot: step.qdot.clone(),
        q_v: step.q_v.clone(),
        tau_measured: step.tau_measured.clone(),
        wrench,
        tool_pose: Pose::from_isometry(&frame_pose(model, &at_q, model.tip)),
        tool_pose_virtual: Pose::from_isometry(&frame_pose(model, &at_qv, model.tip)),
        jacobian: Matrix::from_dmatrix(&jacobian(model, &at_q, model.tip)),
        jacobian_virtual: Matrix::from_dmatrix(&jacobian(model, &at_qv, model.tip)),
        flags,
        sent_ns: strata_bus::unix_time_ns(),
    }
}

/// The SCHED_FIFO priority of the tick thread under `--rt-priority p`: one above `p`
/// (99 at most).
fn tick_priority(p: u8) -> u8 {
    p.saturating_add(1).min(strata_runtime::realtime::MAX_PRIORITY)
}

/// The SCHED_FIFO priority of the tick thread's physics step under `--rt-priority p`: one
/// below `p` (1 at least), so that the answer to the State just put (the tasks, the
/// combiner and this process's zenoh threads, all at `p`) preempts it: the step only has
/// to be done by the next deadline, the answer by the next State.
fn physics_priority(p: u8) -> u8 {
    p.saturating_sub(1).max(1)
}

/// What the tick loop receives from the zenoh callbacks.
enum Input {
    Command(Received<Command>),
    Combiner(strata_bus::Liveliness),
}

/// Runs the node until the duration ends or SIGINT/SIGTERM.
pub fn run(args: Args) -> Result<(), Exit> {
    let config = match &args.config {
        Some(path) => NodeConfig::load(path)?,
        None => NodeConfig::default(),
    };
    let source = args.config.as_ref().map(|p| p.display().to_string()).unwrap_or_else(|| "default config".into());
    let sim_config = config.sim_config().map_err(|e| Exit::Input(format!("{source}: {e}")))?;
    if let Some(d) = args.duration {
        if !(d > 0.0 && d.is_finite()) {
            return Err(Exit::Input(format!("--duration {d} must be a positive number of seconds")));
        }
    }
    strata_bus::keys::check_id(&args.id).map_err(|e| Exit::Input(format!("--id: {e}")))?;
    let q0 = config.q0.clone().unwrap_or_else(|| sim_config.scene.suggested_q0().to_vec());
    let config_dir = args.config.as_ref().and_then(|p| p.parent()).map(|p| p.to_path_buf()).unwrap_or_default();
    let robot = config.robot(&config_dir).map_err(|e| Exit::Input(format!("{source}: {e}")))?;
    let robot_model = robot.model().map_err(|e| Exit::Input(format!("{source}: {e}")))?;
    config.check_file(&robot_model, args.config.as_deref())?;
    let tool_link = robot_model.frames[robot_model.tip].name.clone();
    let mut sim = LwrSim::from_urdf(&robot.urdf, &tool_link, sim_config, &q0).map_err(|e| Exit::Input(format!("{source}: {e}")))?;
    let stop = stop_flag()?;

    let bus = args.bus.open_as(&strata_security::Identity::Hardware)?;
    let keys = bus.keys().clone();
    let model = sim.model().clone();
    let period = sim.config().period();
    let model_message = Model {
        robot: args.bus.robot.clone(),
        urdf: robot.urdf.clone(),
        base_link: model.root_link.clone(),
        tool_link: model.frames[model.tip].name.clone(),
        joint_names: model.joint_names(),
        base_pose: Pose::from_isometry(&sim.config().base_pose.isometry()),
        stiffness: sim.config().stiffness.clone(),
        damping: sim.damping_gains(&q0),
        rate_hz: sim.config().rate_hz,
    };
    let _model_service = bus.serve(&keys.model(), move || model_message.clone())?;
    let state_pub = bus.publisher_for::<State>(&keys.state(), args.lockstep)?;
    let truth_pub = bus.publisher_for::<Truth>(&keys.truth(), args.lockstep)?;
    let base = sim.config().base_pose.isometry();
    // Commands and the combiners' liveliness queue up here, in order of arrival; the tick
    // takes them all at its deadline. In realtime nothing wakes this thread when one
    // arrives (it sleeps to the deadline anyway: a wake-up per Command would cost a context
    // switch per cycle); in lockstep the arrival is signalled.
    let inbox = Arc::new((Mutex::new(Vec::<Input>::new()), Condvar::new()));
    let queued = inbox.clone();
    let signal = args.lockstep;
    let _command_sub = bus.subscribe::<Command, _>(&keys.command(), move |r| {
        queued.0.lock().expect("inbox").push(Input::Command(r));
        if signal {
            queued.1.notify_one();
        }
    })?;
    let queued = inbox.clone();
    let _combiners = bus.watch_alive(Some(Role::Combiner), move |l| {
        queued.0.lock().expect("inbox").push(Input::Combiner(l));
        queued.1.notify_one();
    })?;
    let _token = bus.alive_token(Role::Hardware, &args.id)?;
    // The tick owns time: its thread runs a level above the process's --rt-priority (zenoh's
    // threads, made at the session's opening, keep that), so that its wake-up at a deadline
    // preempts the tasks and the combiner answering the State before, not queues behind
    // them, as the Franka adapter's control thread runs above its publisher.
    // A limit that allows P but not P + 1 (RLIMIT_RTPRIO) leaves the tick at P, said once:
    // a run that worked at P still does.
    // Its physics step, after the State is out, runs a level below (`physics_priority`).
    let mut priorities: Option<(u8, u8)> = None;
    if let Some(p) = args.bus.rt_priority {
        let tick = tick_priority(p);
        match strata_runtime::realtime::set_fifo_priority(tick) {
            Ok(()) if tick > p => eprintln!("strata lwr-sim: the tick thread runs at SCHED_FIFO {tick}, zenoh's at {p}"),
            Ok(()) => eprintln!("strata lwr-sim: the tick thread runs at SCHED_FIFO {tick} with zenoh's (none is above 99)"),
            Err(e) => eprintln!("strata lwr-sim: the tick thread stays at SCHED_FIFO {p} with zenoh's: {tick} was refused ({e})"),
        }
        // SCHED_FIFO is policy 1 (strata_runtime::realtime::current_policy).
        let tick = strata_runtime::realtime::current_policy()
            .and_then(|(policy, at)| (policy == 1).then_some(at as u8))
            .unwrap_or(p);
        let physics = physics_priority(p);
        // At P = 1 there is no FIFO level below the answer: the step stays at the tick's.
        if physics < p && physics < tick {
            eprintln!("strata lwr-sim: its physics step runs at SCHED_FIFO {physics}, below the answer to each State");
            priorities = Some((tick, physics));
        }
    }
    let mode = if args.lockstep { "lockstep" } else { "realtime" };
    eprintln!("strata lwr-sim: {mode} at {} Hz on {}, {} joints", sim.config().rate_hz, keys.state(), model.dof());

    // The motion up to the current tick, under the set point applied at the tick before:
    // State(seq) measures it. The rules' `applied()` is the set point of the current tick
    // (the physics of the tick runs under it), `decided` their header from when the set
    // point `last` ran under was applied. What a tick applies, refuses and flags is the
    // rules' decision; the loop moves messages and keeps time.
    let mut last = sim.step(&q0);
    let mut decided = StateHeader { seq: 0, command_seq: State::NO_COMMAND, flags: 0 };
    let limits = model.limits();
    let n = limits.len();
    let max_qdot_v = match &config.max_qdot_v {
        Some(bound) => bound
            .per_joint(n)
            .ok_or_else(|| Exit::Input(format!("{source}: max_qdot_v: needs 1 or {n} values")))?,
        None => limits.iter().map(|l| l.velocity).collect(),
    };
    let max_qddot_v = config
        .max_qddot_v
        .per_joint(n)
        .ok_or_else(|| Exit::Input(format!("{source}: max_qddot_v: needs 1 or {n} values")))?;
    let rules_config = RulesConfig {
        limits,
        watchdog: config.watchdog,
        max_step_rad: config.max_step_rad,
        lockstep: args.lockstep,
        max_lag: config.max_lag,
        max_qdot_v,
        max_qddot_v,
        period,
    };
    let mut rules = HardwareRules::new(rules_config, &q0);
    if let Some(bound) = config.energy_bound().map_err(|e| Exit::Input(format!("{source}: {e}")))? {
        eprintln!("strata lwr-sim: the spring's energy ½ (q_v − q)ᵀ K (q_v − q) is bounded to {} J", bound.max_energy_j);
        rules.set_energy_bound(Some(bound));
    }
    let ticks_total = args.duration.map(|d| (d / period).round() as u64);
    let mut schedule = TickSchedule::new(Instant::now(), Duration::from_secs_f64(period));
    // Each kind of refusal is logged once, then summed up once a second at most.
    let mut refusals = strata_runtime::RateLimitedLog::new("strata lwr-sim", "refused commands");
    let mut times = TickTimes::default();
    let mut tick_started: Option<Instant> = None;

    'ticks: loop {
        if stop.load(Ordering::SeqCst) || ticks_total.is_some_and(|t| rules.seq() >= t) {
            break;
        }
        let applied_now = rules.state_header(&last.saturated, &last.q);
        let header = applied_now.measured_under(decided);
        decided = applied_now;
        let state = state_message(&model, &last, header.seq, header.command_seq, header.flags, wrench_in_base(last.tool_wrench, &base));
        state_pub.put(&state)?;
        let state_put = Instant::now();
        if let Some(started) = tick_started {
            times.to_state.record(state_put - started);
        }
        let truth = truth_message(&sim, header.seq);
        truth_pub.put(&truth)?;
        // The physics of this tick, under the set point just applied, while State(seq) is
        // being answered: the next State's measurement.
        let started = Instant::now();
        // Lowering one's own FIFO priority is never refused; going back up is, if a limit
        // changed meanwhile: then the tick stays at the lower one, said once.
        if let Some((_, physics)) = priorities {
            let _ = strata_runtime::realtime::set_fifo_priority(physics);
        }
        let next = sim.step(rules.applied());
        if let Some((tick, physics)) = priorities {
            if let Err(e) = strata_runtime::realtime::set_fifo_priority(tick) {
                // Never left below the answerers: at least back to theirs, P = physics + 1.
                let back = strata_runtime::realtime::set_fifo_priority(physics + 1).map_or(physics, |()| physics + 1);
                eprintln!("strata lwr-sim: going back to SCHED_FIFO {tick} after the physics was refused ({e}): the tick thread stays at {back}");
                priorities = None;
            }
        }
        times.physics.record(started.elapsed());

        // Wait for Command(seq): forever in lockstep (republishing), until the next tick in
        // realtime.
        let deadline = schedule.next_deadline();
        let mut republish = Instant::now() + Duration::from_millis(50);
        loop {
            let received = {
                let (queue, arrived) = &*inbox;
                let mut queue = queue.lock().expect("inbox");
                if args.lockstep {
                    if queue.is_empty() {
                        queue = arrived.wait_timeout(queue, Duration::from_millis(10)).expect("inbox").0;
                    }
                } else {
                    drop(queue);
                    let now = Instant::now();
                    if now >= deadline {
                        // The tick's own work ran past its deadline: no sleep, no wake-up.
                        times.overran.record(now - deadline);
                    } else {
                        std::thread::sleep(deadline - now);
                        times.woke_late.record(Instant::now().saturating_duration_since(deadline));
                    }
                    queue = inbox.0.lock().expect("inbox");
                }
                std::mem::take(&mut *queue)
            };
            for input in received {
                match input {
                    Input::Command(received) => {
                        let verdict = rules.command(received.message);
                        if let strata_hardware::Verdict::Refused { refusal, .. } = &verdict {
                            refusals.log(Instant::now(), "", refusal.kind(), || verdict.log_line().unwrap_or_default());
                        }
                    }
                    Input::Combiner(l) => {
                        if let Some(event) = rules.combiner_alive(&l.id, l.alive) {
                            eprintln!("strata lwr-sim: {event}");
                        }
                    }
                }
            }
            refusals.flush(Instant::now());
            if !args.lockstep {
                break;
            }
            if rules.has_command() {
                // State 0's wait is the set's start-up (the combiner joining), not a cycle.
                if header.seq > 0 {
                    times.waited.record(state_put.elapsed());
                }
                break;
            }
            if stop.load(Ordering::SeqCst) {
                break 'ticks;
            }
            if Instant::now() >= republish {
                // Truth too: a first Truth put before a subscriber's declaration reached
                // this session is lost, and the metrics would then miss its row.
                state_pub.put(&state)?;
                truth_pub.put(&truth)?;
                republish = Instant::now() + Duration::from_millis(50);
            }
        }
        if !args.lockstep {
            if let Some(late) = schedule.start_tick(Instant::now(), rules.seq() + 1) {
                if late.logged() {
                    eprintln!("strata lwr-sim: {late}");
                }
            }
        }
        tick_started = Some(Instant::now());
        // The next set point acts on the physics that starts from the step just made.
        rules.acting_from(&next.q);
        let applied = rules.end_tick();
        if let Some(event) = applied.watchdog {
            eprintln!("strata lwr-sim: {event}");
        }
        last = next;
    }
    eprintln!(
        "strata lwr-sim: stopped after {} ticks ({:.3} s simulated); {} commands refused; {} ticks with the set point limited{}; the schedule restarted {} times",
        rules.seq(),
        last.time,
        rules.refused_total(),
        rules.limited_total(),
        match rules.energy_bound() {
            Some(_) => format!(" ({} of them by the spring's energy bound)", rules.energy_limited_total()),
            None => String::new(),
        },
        schedule.restarts()
    );
    eprintln!("strata lwr-sim: per tick: {}", times.summary(args.lockstep));
    Ok(())
}

/// Where a tick's wall time went, for the summary at the end: a late State is either the
/// hardware's own (its wake-up; its physics only when that ran past the deadline) or the
/// answer's.
#[derive(Default)]
struct TickTimes {
    /// The physics step: the joint impedance controller and rapier's substeps.
    physics: MicrosHistogram,
    /// From the tick's start (realtime: its wake-up; lockstep: the Command's arrival) to
    /// the State put: the rules, the State's kinematics, the put.
    to_state: MicrosHistogram,
    /// Realtime: how long after its deadline the tick's thread woke from its sleep.
    woke_late: MicrosHistogram,
    /// Realtime: how far past its deadline a tick's own work ran (it did not sleep).
    overran: MicrosHistogram,
    /// Lockstep: from the State put to the Command answering it (from State 1 on).
    waited: MicrosHistogram,
}

impl TickTimes {
    fn summary(&self, lockstep: bool) -> String {
        let times = format!("physics {}; tick start to State put {}", self.physics.summary(), self.to_state.summary());
        if lockstep {
            format!("{times}; waited for the Command {}", self.waited.summary())
        } else {
            format!("{times}; woke after the deadline {}; ran past the deadline {}", self.woke_late.summary(), self.overran.summary())
        }
    }
}
