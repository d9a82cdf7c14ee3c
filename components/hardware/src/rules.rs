//! Which Command a tick applies, which are refused, the watchdog and the State flags
//! (docs/ARCHITECTURE.md §2 The cycle, §7 Acceptance rules).
//!
//! ## The tick
//!
//! Tick k publishes State(k); the q_v of the Command answering it is applied at tick k + 1.
//! - **Lockstep**: only a Command with seq = k is applied; the adapter waits for it. One
//!   answering an older State is a late answer, superseded: ignored, neither counted nor
//!   flagged.
//! - **Realtime**: the newest valid Command received before tick k + 1 is applied,
//!   whatever State it answers (an older one too).
//! - In both, a Command with seq > k answers no State published yet: refused (wrong seq).
//!
//! ## Refusal
//!
//! A Command whose payload does not decode, whose n is not the robot's, that holds a
//! non-finite number, a target beyond a joint's position limits, or a step
//! |q_v − applied| beyond `max_step_rad` on any joint (against the q_v applied in the
//! current tick, not against another command of the same tick) is refused: counted,
//! logged with the running total, flagged COMMAND_REJECTED in the next State, never
//! applied. A refusal changes neither what is applied nor the watchdog.
//!
//! ## Watchdog
//!
//! Every tick that ends without a valid Command counts; after `watchdog` + 1 such ticks in
//! a row the adapter holds: it keeps applying its last q_v, every State says HOLD, and the
//! start of the hold is logged once. The next valid Command ends the hold (logged, with the
//! number of silent ticks) and is applied as any other.

use strata_core::JointLimits;
use strata_schemas::{Command, DecodeError, State};

/// What the rules need to know of the robot and the adapter's config.
#[derive(Debug, Clone, PartialEq)]
pub struct RulesConfig {
    /// The robot's joint limits, one per joint (n = their number).
    pub limits: Vec<JointLimits>,
    /// Ticks without a valid Command that are tolerated; one more and the adapter holds.
    pub watchdog: u32,
    /// Largest accepted |q_v(k+1) − q_v(k)| per joint, rad.
    pub max_step_rad: f64,
    /// Lockstep (only the answer to the State just published is applied) or realtime.
    pub lockstep: bool,
    /// Realtime: the oldest State a Command may answer, in ticks before the newest.
    pub max_lag: u64,
    /// Bound on the set point's velocity per joint, rad/s.
    pub max_qdot_v: Vec<f64>,
    /// Bound on the set point's acceleration per joint, rad/s².
    pub max_qddot_v: Vec<f64>,
    /// The tick, s (the set point's velocity is its step divided by it).
    pub period: f64,
}

/// Why a command was refused.
#[derive(Debug, Clone, PartialEq)]
pub enum Refusal {
    /// The payload is not a Command.
    Undecodable(DecodeError),
    /// Structurally invalid (wrong n, non-finite).
    Invalid(String),
    /// A joint target outside its position limits.
    BeyondLimit { joint: usize, value: f64 },
    /// A step larger than the configured bound.
    StepTooLarge { joint: usize, step: f64 },
    /// Not the answer to a State this node published.
    WrongSeq { seq: u64, expected: u64 },
}

impl std::fmt::Display for Refusal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Refusal::Undecodable(e) => write!(f, "payload does not decode: {e}"),
            Refusal::Invalid(e) => write!(f, "{e}"),
            Refusal::BeyondLimit { joint, value } => write!(f, "q_v[{joint}] = {value} is beyond the joint's position limits"),
            Refusal::StepTooLarge { joint, step } => write!(f, "q_v[{joint}] moves by {step:.4} rad in one tick, beyond max_step_rad"),
            Refusal::WrongSeq { seq, expected } => write!(f, "seq {seq} answers no State awaiting a command (expected {expected})"),
        }
    }
}

impl Refusal {
    /// The kind of refusal, without its values: the key a rate-limited log counts under.
    pub fn kind(&self) -> &'static str {
        match self {
            Refusal::Undecodable(_) => "undecodable",
            Refusal::Invalid(_) => "invalid",
            Refusal::BeyondLimit { .. } => "beyond limit",
            Refusal::StepTooLarge { .. } => "step too large",
            Refusal::WrongSeq { .. } => "wrong seq",
        }
    }
}

/// The safety check of a command against the joint limits and the last applied q_v: n,
/// finite numbers, then per joint in order the position limits and the step bound.
pub fn check_command(command: &Command, applied: &[f64], limits: &[JointLimits], max_step: f64) -> Result<(), Refusal> {
    command.check(applied.len()).map_err(|e| Refusal::Invalid(e.to_string()))?;
    for (j, (&target, lim)) in command.q_v.iter().zip(limits).enumerate() {
        if target < lim.lower || target > lim.upper {
            return Err(Refusal::BeyondLimit { joint: j, value: target });
        }
        let step = (target - applied[j]).abs();
        if step > max_step {
            return Err(Refusal::StepTooLarge { joint: j, step });
        }
    }
    Ok(())
}

/// What the machine decided about one received Command.
#[derive(Debug, Clone, PartialEq)]
pub enum Verdict {
    /// Valid: its q_v is applied at the end of this tick unless a later valid one of the
    /// same tick replaces it.
    Accepted { seq: u64 },
    /// Lockstep: a late answer to an older State; ignored, not an error.
    Superseded { seq: u64 },
    /// Refused; `total` is the number refused so far, this one included.
    Refused { refusal: Refusal, total: u64 },
}

impl Verdict {
    /// The line the adapter logs for this verdict, if any.
    pub fn log_line(&self) -> Option<String> {
        match self {
            Verdict::Refused { refusal, total } => Some(format!("refused a command ({refusal}); {total} refused so far")),
            Verdict::Accepted { .. } | Verdict::Superseded { .. } => None,
        }
    }
}

/// The fields of the State about to be published that the rules decide.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StateHeader {
    /// The tick this State describes.
    pub seq: u64,
    /// The seq of the Command whose q_v was applied last (`u64::MAX`: none yet).
    pub command_seq: u64,
    /// HOLD, COMMAND_REJECTED, TORQUE_SATURATED, AT_JOINT_LIMIT ([`State`]'s bits).
    pub flags: u32,
}

/// A change of the watchdog at the end of a tick, to be logged.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WatchdogEvent {
    /// `watchdog` + 1 ticks in a row ended without a valid Command: the hold starts.
    HoldStarted { watchdog: u32 },
    /// A valid Command after a hold of `silent_ticks` ticks without one.
    Resumed { silent_ticks: u32 },
}

impl std::fmt::Display for WatchdogEvent {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            WatchdogEvent::HoldStarted { watchdog } => write!(f, "no valid command for {watchdog} ticks: holding q_v"),
            WatchdogEvent::Resumed { silent_ticks } => write!(f, "commands are back after {silent_ticks} ticks; resuming"),
        }
    }
}

/// What the end of a tick hands to the controller.
#[derive(Debug, Clone, PartialEq)]
pub struct Applied<'a> {
    /// The q_v to apply in the next tick (the last applied one when no valid Command came).
    pub q_v: &'a [f64],
    /// A hold that starts or ends with this tick.
    pub watchdog: Option<WatchdogEvent>,
}

/// The hardware's rules over one run: fed the State it publishes, every Command it
/// receives, and the end of every tick.
#[derive(Debug, Clone)]
pub struct HardwareRules {
    config: RulesConfig,
    /// The tick of the State published last (or about to be).
    seq: u64,
    /// The q_v applied in the current tick.
    applied: Vec<f64>,
    /// The seq of the Command whose q_v was accepted last.
    command_seq: u64,
    /// The q_v of the newest valid Command of this tick.
    next: Option<Vec<f64>>,
    /// Ticks in a row that ended without a valid Command.
    since_command: u32,
    /// Commands refused so far.
    refused_total: u64,
    /// A Command was refused since the last State.
    refused_since_state: bool,
}

impl HardwareRules {
    /// The rules at tick 0, the robot at `q0` (the q_v applied until a Command arrives).
    pub fn new(config: RulesConfig, q0: &[f64]) -> Self {
        HardwareRules {
            config,
            seq: 0,
            applied: q0.to_vec(),
            command_seq: u64::MAX,
            next: None,
            since_command: 0,
            refused_total: 0,
            refused_since_state: false,
        }
    }

    /// The header of State(seq), about to be published for the tick whose joint positions
    /// are `q` and whose torque saturation per joint is `saturated`. A refusal flags only
    /// the first State after it: this clears the mark.
    pub fn state_header(&mut self, saturated: &[bool], q: &[f64]) -> StateHeader {
        let mut flags = 0;
        if self.holding() {
            flags |= State::HOLD;
        }
        if self.refused_since_state {
            flags |= State::COMMAND_REJECTED;
        }
        if saturated.iter().any(|&s| s) {
            flags |= State::TORQUE_SATURATED;
        }
        if q.iter().zip(&self.config.limits).any(|(q, l)| *q <= l.lower || *q >= l.upper) {
            flags |= State::AT_JOINT_LIMIT;
        }
        self.refused_since_state = false;
        StateHeader { seq: self.seq, command_seq: self.command_seq, flags }
    }

    /// One received payload on the command key, in order of arrival.
    pub fn command(&mut self, payload: Result<Command, DecodeError>) -> Verdict {
        let checked = match payload {
            Err(e) => Err(Refusal::Undecodable(e)),
            Ok(cmd) if cmd.seq > self.seq || (self.config.lockstep && cmd.seq != self.seq) => {
                if cmd.seq < self.seq {
                    return Verdict::Superseded { seq: cmd.seq };
                }
                Err(Refusal::WrongSeq { seq: cmd.seq, expected: self.seq })
            }
            Ok(cmd) => check_command(&cmd, &self.applied, &self.config.limits, self.config.max_step_rad).map(|()| cmd),
        };
        match checked {
            Ok(cmd) => {
                self.command_seq = cmd.seq;
                self.next = Some(cmd.q_v);
                Verdict::Accepted { seq: self.command_seq }
            }
            Err(refusal) => {
                self.refused_total += 1;
                self.refused_since_state = true;
                Verdict::Refused { refusal, total: self.refused_total }
            }
        }
    }

    /// Whether a valid Command arrived in this tick (a lockstep adapter waits for one).
    pub fn has_command(&self) -> bool {
        self.next.is_some()
    }

    /// Ends the tick: the q_v to apply next and the watchdog's change, if any. The next
    /// State is seq + 1.
    pub fn end_tick(&mut self) -> Applied<'_> {
        let watchdog = match self.next.take() {
            Some(q_v) => {
                let resumed = self.holding().then_some(WatchdogEvent::Resumed { silent_ticks: self.since_command });
                self.since_command = 0;
                self.applied = q_v;
                resumed
            }
            None => {
                self.since_command += 1;
                (self.since_command == self.config.watchdog + 1).then_some(WatchdogEvent::HoldStarted { watchdog: self.config.watchdog })
            }
        };
        self.seq += 1;
        Applied { q_v: &self.applied, watchdog }
    }

    /// Whether the adapter holds its q_v (more than `watchdog` ticks without a command).
    pub fn holding(&self) -> bool {
        self.since_command > self.config.watchdog
    }

    /// The seq of the current tick's State.
    pub fn seq(&self) -> u64 {
        self.seq
    }

    /// The q_v applied in the current tick.
    pub fn applied(&self) -> &[f64] {
        &self.applied
    }

    /// Commands refused so far.
    pub fn refused_total(&self) -> u64 {
        self.refused_total
    }

    /// The config the rules were built with.
    pub fn config(&self) -> &RulesConfig {
        &self.config
    }
}
