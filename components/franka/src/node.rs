//! `strata franka`: a Franka arm as a hardware node on the bus (docs/FRANKA.md).
//!
//! Three threads, so that nothing on the bus can delay the robot's 1 kHz cycle:
//! - **control** (the main thread): the robot's state stream and its set points, the
//!   [`MotionLoop`] (hardware rules, reference, tracker). Per cycle it takes the Commands
//!   queued since the last tick and hands the State's numbers to the publisher; it never
//!   waits for the bus.
//! - **publisher**: kinematics (poses and Jacobians at q and q_v) and the State's put.
//! - zenoh's own threads: Commands and the combiners' liveliness go into a queue, the
//!   Model and the recovery request are answered in their callbacks.
//!
//! A reflex (the robot stopped itself: a limit, a collision, lost packets) ends the
//! motion. The adapter then publishes State at the tick with HOLD and REFLEX, q_v = the
//! measured q, until an operator asks on `strata/{robot}/hardware/recover` (`strata
//! recover`); then the robot's automatic error recovery runs and a new motion starts at
//! rest at the measured q, the combiner continuing from there (SETPOINT_LIMITED).

use crate::config::{FrankaConfig, DOF};
use crate::limits::{position_based_velocity_limits, MotionLimits};
use crate::motion::MotionLoop;
use franka::{FrankaError, JointPositions, MoveControllerMode, RealtimeConfig, Robot, RobotMode, RobotState};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;
use strata_bus::{Received, Role};
use strata_core::kinematics::{forward_kinematics, frame_pose, jacobian};
use strata_core::RobotModel;
use strata_hardware::{RulesConfig, StateHeader, Verdict};
use strata_runtime::{realtime, stop_flag, BusArgs, Exit, MicrosHistogram, RateLimitedLog};
use strata_schemas::{Command, Matrix, Model, Pose, State};

/// What franka-rs requires of the machine.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum Realtime {
    /// A PREEMPT_RT kernel and realtime priority, as a real robot needs.
    Enforce,
    /// Any kernel (franka-sim, a test machine).
    Ignore,
}

/// Options of `strata franka`.
#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    pub bus: BusArgs,
    /// The robot's (or franka-sim's) address, HOST[:PORT] (port 1337 if none) [default:
    /// robot_ip of the config]. (`--robot` is the robot's name on the bus, as for every role.)
    #[arg(long, value_name = "HOST[:PORT]")]
    pub robot_ip: Option<String>,
    /// Adapter config (TOML): rate_hz, the rules' bounds, margin, stiffness, damping,
    /// collision thresholds, tool_link. Defaults: see deploy/hardware/franka.toml.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Stop after this many seconds of the robot's time (default: run until SIGINT/SIGTERM).
    /// The arm comes to rest within its bounds before the motion ends.
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
    /// Id of this hardware in its liveliness token.
    #[arg(long, default_value = "franka")]
    pub id: String,
    /// franka-rs's realtime requirements.
    #[arg(long, value_enum, default_value = "enforce")]
    pub realtime: Realtime,
    /// Refused: a real arm cannot wait for a Command (present so that the error says so).
    #[arg(long, hide = true)]
    pub lockstep: bool,
}

/// The numbers of one State, handed from the control thread to the publisher.
#[derive(Debug, Clone)]
struct Snapshot {
    seq: u64,
    command_seq: u64,
    flags: u32,
    time: f64,
    q: Vec<f64>,
    qdot: Vec<f64>,
    q_v: Vec<f64>,
    tau: Vec<f64>,
    wrench: [f64; 6],
}

/// The newest Snapshot not yet published (an older one is overwritten, never queued).
type Slot = Arc<(Mutex<Option<Snapshot>>, Condvar)>;

/// What the recovery request and the control thread share.
#[derive(Debug, Default)]
struct Recovery {
    /// The arm is held after a reflex.
    in_reflex: AtomicBool,
    /// An operator asked for recovery while it was.
    asked: AtomicBool,
}

/// What the control thread receives from the bus.
enum Input {
    Command(Received<Command>),
    Combiner(strata_bus::Liveliness),
}

/// How a motion ended.
enum Ended {
    /// Stopped as asked, at rest.
    Stopped,
    /// The robot aborted it.
    Reflex(String),
}

/// The 1 kHz cycle's period, as the robot reports it: a histogram by whole milliseconds
/// and the count of cycles later than 1 ms (a lost cycle shows as a 2 ms period).
#[derive(Debug, Default)]
pub struct PeriodStats {
    /// `counts[k]` cycles had a period of k ms (the last bucket: that many or more).
    counts: [u64; 21],
}

impl PeriodStats {
    /// One cycle of `ms` milliseconds.
    pub fn record(&mut self, ms: u64) {
        self.counts[(ms as usize).min(20)] += 1;
    }

    /// Cycles recorded.
    pub fn total(&self) -> u64 {
        self.counts.iter().sum()
    }

    /// Cycles longer than 1 ms.
    pub fn late(&self) -> u64 {
        self.counts[2..].iter().sum()
    }

    /// The period at quantile `p` ∈ [0, 1], ms.
    pub fn quantile(&self, p: f64) -> u64 {
        let want = (p * self.total() as f64).ceil().max(1.0) as u64;
        let mut seen = 0;
        for (ms, c) in self.counts.iter().enumerate() {
            seen += c;
            if seen >= want {
                return ms as u64;
            }
        }
        0
    }
}

/// The State published for a Snapshot, with the poses and Jacobians of the robot's URDF.
fn state_message(model: &RobotModel, s: &Snapshot) -> State {
    let at_q = forward_kinematics(model, &s.q);
    let at_qv = forward_kinematics(model, &s.q_v);
    State {
        seq: s.seq,
        time: s.time,
        command_seq: s.command_seq,
        q: s.q.clone(),
        qdot: s.qdot.clone(),
        q_v: s.q_v.clone(),
        tau_measured: s.tau.clone(),
        wrench: s.wrench,
        tool_pose: Pose::from_isometry(&frame_pose(model, &at_q, model.tip)),
        tool_pose_virtual: Pose::from_isometry(&frame_pose(model, &at_qv, model.tip)),
        jacobian: Matrix::from_dmatrix(&jacobian(model, &at_q, model.tip)),
        jacobian_virtual: Matrix::from_dmatrix(&jacobian(model, &at_qv, model.tip)),
        flags: s.flags,
        sent_ns: strata_bus::unix_time_ns(),
    }
}

/// The failure of a call to the robot, named.
fn robot_error<'a>(what: &'a str, address: &'a str) -> impl Fn(FrankaError) -> Exit + 'a {
    move |e| Exit::Failure(format!("{what} (robot at {address}): {e}"))
}

/// The URDF the robot at `address` serves (GetRobotModel), on a short connection of its
/// own: what `strata run` checks a Franka set against before the adapter starts.
pub fn served_urdf(address: &str) -> Result<String, String> {
    let robot = Robot::new(address, RealtimeConfig::Ignore).map_err(|e| format!("cannot connect to the robot at {address}: {e}"))?;
    robot.robot_model().map_err(|e| format!("the robot at {address} serves no URDF: {e}"))
}

/// Everything the control thread works with.
struct Control<'a> {
    robot: &'a Robot,
    config: &'a FrankaConfig,
    inbox: &'a Mutex<Vec<Input>>,
    /// The inputs of the tick being taken (the inbox's other buffer).
    inputs: Vec<Input>,
    slot: &'a Slot,
    stop: &'a AtomicBool,
    recovery: &'a Recovery,
    /// The publisher thread failed: the motion is brought to rest and the node ends.
    publisher_failed: &'a AtomicBool,
    /// The robot's clock at the first state, s.
    t0: f64,
    /// The seq of the State published last.
    last_published: Option<u64>,
    /// The rules' header and the q_v applied when the State before was published: the set
    /// point the robot's motion since then ran under, which the next State carries.
    decided: Option<(StateHeader, Vec<f64>)>,
    /// Robot time at which to stop, s since the first cycle.
    stop_at: Option<f64>,
    /// Robot time since the first cycle, s.
    time: f64,
    periods: PeriodStats,
    /// The control loop's own period (wall clock between two robot states) and its work
    /// per cycle (from the state's arrival to the set point sent).
    wall_periods: MicrosHistogram,
    work: MicrosHistogram,
    refusals: RateLimitedLog,
    reflexes: u64,
}

impl Control<'_> {
    /// Feeds what the bus brought to the rules.
    fn take_inputs(&mut self, motion: &mut MotionLoop) {
        // Swapped with a buffer of our own, so that neither side allocates per tick.
        std::mem::swap(&mut *self.inbox.lock().expect("inbox"), &mut self.inputs);
        for input in self.inputs.drain(..) {
            match input {
                Input::Command(received) => {
                    let verdict = motion.rules_mut().command(received.message);
                    if let Verdict::Refused { refusal, .. } = &verdict {
                        let now = std::time::Instant::now();
                        self.refusals.log(now, "", refusal.kind(), || verdict.log_line().unwrap_or_default());
                    }
                }
                Input::Combiner(l) => {
                    if let Some(event) = motion.rules_mut().combiner_alive(&l.id, l.alive) {
                        eprintln!("strata franka: {event}");
                    }
                }
            }
        }
        self.refusals.flush(std::time::Instant::now());
    }

    /// Hands State(seq) for the robot's `state` to the publisher.
    fn publish(&mut self, motion: &mut MotionLoop, state: &RobotState, extra_flags: u32) {
        // A new motion's first cycle after a hold ends no tick: that State is out already.
        if self.last_published == Some(motion.rules().seq()) {
            return;
        }
        self.last_published = Some(motion.rules().seq());
        let applied_now = motion.rules_mut().state_header(&[false; DOF], &state.q);
        // The robot's state was measured under the set point of the tick that just ended
        // (its reference reached it at the boundary): the State carries that one, with its
        // Command and flags (docs/ARCHITECTURE.md §2). After a reflex the arm is held at q
        // and the set point is q from now on.
        let (header, q_v) = match self.decided.replace((applied_now, motion.rules().applied().to_vec())) {
            Some((decided, q_v)) if extra_flags & State::REFLEX == 0 => (applied_now.measured_under(decided), q_v),
            _ => (applied_now, motion.rules().applied().to_vec()),
        };
        let mut flags = header.flags | extra_flags;
        if state.control_command_success_rate < self.config.link_degraded_below && state.robot_mode == RobotMode::Move {
            flags |= State::LINK_DEGRADED;
        }
        let snapshot = Snapshot {
            seq: header.seq,
            command_seq: header.command_seq,
            flags,
            time: self.time,
            q: state.q.to_vec(),
            qdot: state.dq.to_vec(),
            q_v,
            tau: state.tau_J.to_vec(),
            wrench: state.O_F_ext_hat_K,
        };
        let (slot, ready) = &**self.slot;
        *slot.lock().expect("slot") = Some(snapshot);
        ready.notify_one();
    }

    fn stop_due(&self) -> bool {
        self.stop.load(Ordering::SeqCst) || self.publisher_failed.load(Ordering::SeqCst) || self.stop_at.is_some_and(|t| self.time >= t)
    }

    /// The robot's own clock, s since the adapter's first state.
    fn clock(&mut self, state: &RobotState) {
        self.time = state.time.as_secs_f64() - self.t0;
    }

    /// One motion, from rest at the measured q to a stop or a reflex.
    fn run_motion(&mut self, motion: &mut MotionLoop, address: &str) -> Result<Ended, Exit> {
        let mut control = match self.robot.start_joint_position_control(MoveControllerMode::JointImpedance) {
            Ok(c) => c,
            // After a recovery the robot may still refuse (a user stop engaged): hold again.
            Err(e) if self.reflexes > 0 => return Ok(Ended::Reflex(format!("no new motion after the recovery: {e}"))),
            Err(e) => return Err(robot_error("starting a joint position motion", address)(e)),
        };
        let mut first = true;
        let mut last_arrival: Option<std::time::Instant> = None;
        loop {
            let (state, period) = match control.read_once() {
                Ok(read) => read,
                Err(FrankaError::Control(e)) => return Ok(Ended::Reflex(e.message)),
                Err(e) => return Err(robot_error("reading the robot's state", address)(e)),
            };
            let arrival = std::time::Instant::now();
            if let Some(last) = last_arrival.replace(arrival) {
                self.wall_periods.record(arrival - last);
            }
            let ms = period.as_secs_f64() * 1e3;
            if !first {
                self.periods.record(ms.round() as u64);
            }
            let dt = period.as_secs_f64();
            self.clock(&state);
            if self.stop_due() && motion.phase() == crate::motion::Phase::Moving {
                motion.stop();
            }
            let mut tick_ended = first;
            for _ in 0..motion.advance(dt) {
                self.take_inputs(motion);
                if let Some(event) = motion.end_tick() {
                    eprintln!("strata franka: {event}");
                }
                tick_ended = true;
            }
            if tick_ended {
                self.publish(motion, &state, 0);
            }
            first = false;
            let mut q = [0.0; DOF];
            q.copy_from_slice(motion.setpoint(dt));
            let mut out = JointPositions::new(q);
            out.motion_finished = motion.finished();
            let sent = control.write_once(&out, None);
            self.work.record(arrival.elapsed());
            match sent {
                Ok(()) => {}
                Err(FrankaError::Control(e)) => return Ok(Ended::Reflex(e.message)),
                Err(e) => return Err(robot_error("sending a set point", address)(e)),
            }
            if out.motion_finished {
                return Ok(Ended::Stopped);
            }
        }
    }

    /// After a reflex: State with HOLD | REFLEX and q_v = q at every tick until an
    /// operator asks for recovery (true) or the adapter is stopped (false).
    fn hold_until_recovered(&mut self, motion: &mut MotionLoop, address: &str) -> Result<bool, Exit> {
        // A request made before this reflex does not count: the operator decides after it.
        self.recovery.asked.store(false, Ordering::SeqCst);
        self.recovery.in_reflex.store(true, Ordering::SeqCst);
        let held = self.hold(motion, address);
        self.recovery.in_reflex.store(false, Ordering::SeqCst);
        held
    }

    fn hold(&mut self, motion: &mut MotionLoop, address: &str) -> Result<bool, Exit> {
        // The robot sends its state every millisecond: a tick is this many of them.
        let per_tick = (1000.0 / self.config.rate_hz).round() as usize;
        loop {
            if self.stop_due() {
                return Ok(false);
            }
            let mut state = self.robot.read_once().map_err(robot_error("reading the robot's state", address))?;
            for _ in 1..per_tick {
                state = self.robot.read_once().map_err(robot_error("reading the robot's state", address))?;
            }
            self.clock(&state);
            self.take_inputs(motion);
            motion.end_tick();
            motion.rules_mut().restart_at(&state.q);
            self.publish(motion, &state, State::HOLD | State::REFLEX);
            if self.recovery.asked.swap(false, Ordering::SeqCst) {
                eprintln!("strata franka: recovery asked for: running the robot's automatic error recovery");
                match self.robot.automatic_error_recovery() {
                    Ok(()) => return Ok(true),
                    Err(e) => eprintln!("strata franka: the recovery failed: {e}; still holding (ask again with strata recover)"),
                }
            }
        }
    }
}

/// Runs the adapter until the duration ends or SIGINT/SIGTERM.
pub fn run(args: Args) -> Result<(), Exit> {
    if args.lockstep {
        return Err(Exit::Input("--lockstep: a real arm cannot wait for a Command; strata franka runs in realtime only".into()));
    }
    let config = match &args.config {
        Some(path) => FrankaConfig::load(path)?,
        None => FrankaConfig::default(),
    };
    config.check_file(args.config.as_deref())?;
    let address = args
        .robot_ip
        .clone()
        .or_else(|| config.robot_ip.clone())
        .ok_or_else(|| Exit::Input("no robot address: give --robot-ip HOST[:PORT] (or robot_ip in the config)".into()))?;
    if let Some(d) = args.duration {
        if !(d > 0.0 && d.is_finite()) {
            return Err(Exit::Input(format!("--duration {d} must be a positive number of seconds")));
        }
    }
    strata_bus::keys::check_id(&args.id).map_err(|e| Exit::Input(format!("--id: {e}")))?;
    let stop = stop_flag()?;

    // The robot first: no token on the bus until there is an arm behind it. franka-rs
    // raises this thread to SCHED_FIFO 99 where it may: the control thread's priority.
    // The publisher and zenoh's threads get the process's scheduling (--rt-priority,
    // --cpus); the control thread, after franka-rs, its own, above them.
    strata_runtime::apply_scheduling(args.bus.rt_priority, args.bus.cpus.as_ref().map(|c| c.0.as_slice()))?;
    let base_scheduling = realtime::current_policy();
    let realtime = match args.realtime {
        Realtime::Enforce => RealtimeConfig::Enforce,
        Realtime::Ignore => RealtimeConfig::Ignore,
    };
    let robot = Robot::new(&address, realtime).map_err(robot_error("connecting", &address))?;
    let control_scheduling = realtime::current_policy();
    let urdf = robot.robot_model().map_err(robot_error("asking for the robot's URDF", &address))?;
    let model = RobotModel::from_urdf_str(&urdf, None, Some(&config.tool_link))
        .map_err(|e| Exit::Input(format!("the URDF the robot at {address} serves, tool_link \"{}\": {e}", config.tool_link)))?;
    if model.dof() != DOF {
        return Err(Exit::Input(format!("the robot at {address} serves a URDF of {} joints to {}; a Franka arm has {DOF}", model.dof(), config.tool_link)));
    }
    let envelope =
        position_based_velocity_limits(&urdf, &model.joint_names()).map_err(|e| Exit::Input(format!("the URDF the robot at {address} serves: {e}")))?;
    for (name, e) in model.joint_names().iter().zip(&envelope) {
        if e.is_none() {
            eprintln!("strata franka: warning: joint {name} of the robot's URDF has no <position_based_velocity_limits>: its set point is bounded by the velocity cap alone");
        }
    }
    let limits =
        MotionLimits::franka(&model.limits(), &envelope, config.margin).map_err(|e| Exit::Input(format!("the URDF the robot at {address} serves: {e}")))?;
    let [t_lo, t_hi] = config.collision_torque;
    let [f_lo, f_hi] = config.collision_force;
    robot
        .set_collision_behavior_simple([t_lo; DOF], [t_hi; DOF], [f_lo; 6], [f_hi; 6])
        .map_err(robot_error("setting the collision behaviour", &address))?;
    let mut stiffness = [0.0; DOF];
    stiffness.copy_from_slice(&config.stiffness);
    robot.set_joint_impedance(stiffness).map_err(robot_error("setting the joint impedance", &address))?;
    let start = robot.read_once().map_err(robot_error("reading the robot's state", &address))?;
    if start.robot_mode == RobotMode::Reflex {
        return Err(Exit::Failure(format!("the robot at {address} is in a reflex ({}); recover it first", start.current_errors)));
    }
    eprintln!(
        "strata franka: connected to {address} (FCI v{}, {} joints, tool {}), at q = {:?}",
        robot.server_version(),
        model.dof(),
        config.tool_link,
        start.q.iter().map(|q| (q * 1e4).round() / 1e4).collect::<Vec<_>>()
    );

    let bus = args.bus.open_as(&strata_security::Identity::Hardware)?;
    let keys = bus.keys().clone();
    let period = 1.0 / config.rate_hz;
    let model_message = Model {
        robot: args.bus.robot.clone(),
        urdf: urdf.clone(),
        base_link: model.root_link.clone(),
        tool_link: config.tool_link.clone(),
        joint_names: model.joint_names(),
        base_pose: Pose::from_isometry(&nalgebra::Isometry3::identity()),
        stiffness: config.stiffness.clone(),
        damping: config.damping(),
        rate_hz: config.rate_hz,
    };
    let _model_service = bus.serve(&keys.model(), move || model_message.clone())?;
    let recovery = Arc::new(Recovery::default());
    let asked = recovery.clone();
    let _recover_service = bus.serve_text(&keys.hardware("recover"), move |_| {
        if !asked.in_reflex.load(Ordering::SeqCst) {
            return Err("no reflex to recover from: the arm is not held".into());
        }
        asked.asked.store(true, Ordering::SeqCst);
        Ok("asked: the hardware runs the robot's automatic error recovery at its next tick; State's REFLEX flag clears when a new motion has started".into())
    })?;
    let inbox = Arc::new(Mutex::new(Vec::<Input>::new()));
    let queued = inbox.clone();
    let _command_sub = bus.subscribe::<Command, _>(&keys.command(), move |r| queued.lock().expect("inbox").push(Input::Command(r)))?;
    let queued = inbox.clone();
    let _combiners = bus.watch_alive(Some(Role::Combiner), move |l| queued.lock().expect("inbox").push(Input::Combiner(l)))?;

    let slot: Slot = Arc::new((Mutex::new(None), Condvar::new()));
    let state_pub = bus.publisher_for::<State>(&keys.state(), false)?;
    let publishing = Arc::new(AtomicBool::new(true));
    let publisher_failed = Arc::new(AtomicBool::new(false));
    let publisher = {
        let (slot, publishing, model, failed) = (slot.clone(), publishing.clone(), model.clone(), publisher_failed.clone());
        std::thread::Builder::new()
            .name("state-publisher".into())
            .spawn(move || -> Result<(), Exit> {
                // franka-rs raised this process's main thread to SCHED_FIFO 99 where it
                // may; the publisher goes back to the scheduling the process had before.
                if let Some(p) = base_scheduling {
                    let _ = realtime::set_policy(p);
                }
                let (slot, ready) = &*slot;
                loop {
                    let next = {
                        let mut s = slot.lock().expect("slot");
                        while s.is_none() && publishing.load(Ordering::SeqCst) {
                            s = ready.wait_timeout(s, Duration::from_millis(100)).expect("slot").0;
                        }
                        s.take()
                    };
                    match next {
                        Some(snapshot) => {
                            if let Err(e) = state_pub.put(&state_message(&model, &snapshot)) {
                                failed.store(true, Ordering::SeqCst);
                                eprintln!("strata franka: cannot publish State ({e}): bringing the arm to rest and stopping");
                                return Err(e.into());
                            }
                        }
                        None => return Ok(()),
                    }
                }
            })
            .map_err(|e| Exit::Failure(format!("cannot start the State publisher: {e}")))?
    };
    // Opening the bus applied the process's scheduling to this thread again.
    if let Some(p) = control_scheduling {
        let _ = realtime::set_policy(p);
    }
    let _token = bus.alive_token(Role::Hardware, &args.id)?;
    eprintln!("strata franka: realtime at {} Hz on {}; the robot's cycle 1 kHz", config.rate_hz, keys.state());

    let n = DOF;
    let per_joint = |key: &str, b: &strata_runtime::config_values::PerJoint| b.per_joint(n).ok_or_else(|| Exit::Input(format!("{key}: needs 1 or {n} values")));
    let rules = RulesConfig {
        limits: model.limits(),
        watchdog: config.watchdog,
        max_step_rad: config.max_step_rad,
        lockstep: false,
        max_lag: config.max_lag,
        max_qdot_v: per_joint("max_qdot_v", &config.max_qdot_v)?,
        max_qddot_v: per_joint("max_qddot_v", &config.max_qddot_v)?,
        period,
    };
    let mut motion = MotionLoop::new(rules, limits, &start.q);
    if let Some(bound) = config.energy_bound().map_err(|p| Exit::Input(format!("the adapter's config: {p}")))? {
        eprintln!("strata franka: the spring's energy ½ (q_v − q)ᵀ K (q_v − q) is bounded to {} J", bound.max_energy_j);
        motion.rules_mut().set_energy_bound(Some(bound));
    }
    let mut control = Control {
        robot: &robot,
        config: &config,
        inbox: &inbox,
        inputs: Vec::with_capacity(16),
        slot: &slot,
        stop: &stop,
        recovery: &recovery,
        publisher_failed: &publisher_failed,
        t0: start.time.as_secs_f64(),
        last_published: None,
        decided: None,
        stop_at: args.duration,
        time: 0.0,
        periods: PeriodStats::default(),
        wall_periods: MicrosHistogram::default(),
        work: MicrosHistogram::default(),
        refusals: RateLimitedLog::new("strata franka", "refused commands"),
        reflexes: 0,
    };
    let ended = loop {
        match control.run_motion(&mut motion, &address) {
            Ok(Ended::Stopped) => break Ok(()),
            Ok(Ended::Reflex(why)) => {
                control.reflexes += 1;
                eprintln!("strata franka: reflex: the robot stopped the motion ({why}); holding until recovered (strata recover)");
                match control.hold_until_recovered(&mut motion, &address) {
                    Ok(true) => {
                        let state = robot.read_once().map_err(robot_error("reading the robot's state", &address))?;
                        motion.restart_at(&state.q);
                        // The set point starts over at this q: the next State carries it.
                        control.decided = None;
                        eprintln!("strata franka: recovered; a new motion starts at rest at the measured q");
                    }
                    Ok(false) => break Ok(()),
                    Err(e) => break Err(e),
                }
            }
            Err(e) => break Err(e),
        }
    };
    publishing.store(false, Ordering::SeqCst);
    slot.1.notify_one();
    let published = publisher.join().map_err(|_| Exit::Failure("the State publisher panicked".into()))?;
    let p = &control.periods;
    eprintln!(
        "strata franka: stopped after {} ticks ({:.3} s of robot time); {} commands refused; {} ticks with the set point limited; {} reflexes; \
         robot cycles {} (period p50 {} ms, p99 {} ms, max {} ms; {} longer than 1 ms); \
         loop period on this machine's clock p50 {} µs, p99 {} µs, max {} µs; work per cycle p50 {} µs, p99 {} µs",
        motion.rules().seq(),
        control.time,
        motion.rules().refused_total(),
        motion.rules().limited_total(),
        control.reflexes,
        p.total(),
        p.quantile(0.5),
        p.quantile(0.99),
        p.quantile(1.0),
        p.late(),
        control.wall_periods.quantile(0.5),
        control.wall_periods.quantile(0.99),
        control.wall_periods.quantile(1.0),
        control.work.quantile(0.5),
        control.work.quantile(0.99)
    );
    ended?;
    published
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn period_quantiles_count_whole_milliseconds() {
        let mut p = PeriodStats::default();
        for _ in 0..98 {
            p.record(1);
        }
        p.record(2);
        p.record(30);
        assert_eq!((p.total(), p.late()), (100, 2));
        assert_eq!((p.quantile(0.5), p.quantile(0.98), p.quantile(0.99), p.quantile(1.0)), (1, 1, 2, 20));
    }
}
