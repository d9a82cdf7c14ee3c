//! Which Command a tick applies, which are refused, the set point's bounds, the combiner
//! followed, the watchdog and the State flags (docs/ARCHITECTURE.md §2 The cycle, §7
//! Acceptance rules).
//!
//! ## The tick
//!
//! Tick k publishes State(k); the q_v of the Command answering it is applied at tick k + 1.
//! "The next State" below is the next header [`HardwareRules::state_header`] gives; an
//! adapter that publishes a State before its motion under the new set point (it measures,
//! then steps) publishes that header with the State after, whose motion ran under the set
//! point it describes ([`StateHeader::measured_under`]).
//! - **Lockstep**: only a Command with seq = k is applied; the adapter waits for it. One
//!   answering an older State is a late answer, superseded: ignored, neither counted nor
//!   flagged.
//! - **Realtime**: a Command is applied if it answers State k or one at most `max_lag`
//!   ticks older, and is newer than the last one accepted; of several in one tick the
//!   last accepted wins. An older one is stale, one not newer than the last is out of
//!   order: both refused.
//! - In both, a Command with seq > k answers no State published yet: refused (wrong seq).
//!
//! ## One combiner at a time
//!
//! The adapter follows one combiner: the first whose liveliness token it saw, until that
//! token is withdrawn; then the next live one in order of appearance. A Command whose
//! `combiner_id` is not the followed one's is refused, and so is every Command while no
//! combiner is live (a stray publisher, a recording replayed onto the bus).
//!
//! ## Refusal
//!
//! A Command whose payload does not decode, whose n is not the robot's, that holds a
//! non-finite number, a target beyond a joint's position limits, or a step
//! |q_v − applied| beyond `max_step_rad` on any joint (against the q_v applied in the
//! current tick, not against another command of the same tick) is refused: counted,
//! flagged COMMAND_REJECTED in the next State, never applied. A refusal changes neither
//! what is applied nor the watchdog.
//!
//! ## The set point's bounds
//!
//! An accepted q_v is reached only as fast as the bounds allow: per joint, the set point's
//! velocity (its step over the tick) stays within ±`max_qdot_v` and changes by at most
//! `max_qddot_v`·Δt from the previous tick's (a tick without a Command holds the set
//! point's velocity goes on, see below). A q_v the bounds do not reach in one tick is
//! approached as far as they allow and the next State is flagged SETPOINT_LIMITED; the
//! adapter never jumps and never creeps faster than its limits, whatever it is sent.
//!
//! A late Command (realtime, answering State j < k) is taken at the time it is applied:
//! q_v + q̇_v·(k − j)·Δt. A tick without a Command carries the set point on at its
//! velocity (the combiner integrates q_v over the same time, so the next Command goes on
//! from there): missed cycles under load leave the set point continuous.
//!
//! ## The spring's energy bound (optional)
//!
//! The joint impedance controller the set point feeds, τ = K (q_v − q) − D q̇ + g, stores
//! E = ½ (q_v − q)ᵀ K (q_v − q) in its spring (K diagonal, the adapter's stiffness). An
//! adapter may bound it ([`HardwareRules::with_energy_bound`], [`SpringEnergyBound`]):
//! after every tick the q_v handed to the controller has E ≤ E_max against the q the
//! controller samples for that tick: the q of the State published last, or the one given
//! by [`HardwareRules::acting_from`] (an adapter that steps after its State knows the
//! next tick's start before the tick ends). A set point with
//! E > E_max is pulled towards q along (q_v − q), q_v' = q + √(E_max/E)·(q_v − q), so
//! E(q_v') = E_max: the direction of the spring's pull is kept, its size is cut. The cap
//! is applied to the tick's target before the velocity and acceleration bounds (so the
//! set point approaches the capped target within them and stays continuous), and once
//! more to what they give (so E ≤ E_max holds even when they could not reach it, or q
//! moved away from a set point at rest: then the pull towards q may exceed the
//! acceleration bound for that tick). A tick in which the bound changed the set point
//! flags the next State ENERGY_LIMITED and SETPOINT_LIMITED (the combiner continues from
//! State.q_v, so its q_v cannot wind up against the bound). Without a bound (the default)
//! nothing of this runs.
//!
//! ## Watchdog
//!
//! Every tick that ends without a valid Command counts; after `watchdog` + 1 such ticks in
//! a row the adapter holds: the set point decelerates to rest at `max_qddot_v` and stays,
//! every State says HOLD, and the start of the hold is logged once. The next valid Command ends the hold (logged, with the
//! number of silent ticks) and is applied as any other.

use strata_core::energy::radial_energy_cap;
use strata_core::JointLimits;
use strata_schemas::{Command, DecodeError, State};

/// Ticks without a valid Command an adapter tolerates by default (10 ms at 500 Hz).
pub const DEFAULT_WATCHDOG: u32 = 5;
/// How many ticks older than the newest State a Command may answer by default.
pub const DEFAULT_MAX_LAG: u64 = 2;

pub use strata_core::energy::{check_max_spring_energy, spring_energy};

/// A bound on the energy stored in the joint impedance controller's spring (see the
/// module's docs, "The spring's energy bound").
#[derive(Debug, Clone, PartialEq)]
pub struct SpringEnergyBound {
    /// The controller's stiffness K per joint, N·m/rad (diagonal).
    pub stiffness: Vec<f64>,
    /// E_max, J: the largest ½ (q_v − q)ᵀ K (q_v − q) a tick applies.
    pub max_energy_j: f64,
}

impl SpringEnergyBound {
    /// The bound `max_energy_j` on the spring of stiffness `stiffness`; refused unless
    /// E_max is a positive finite number and every K_i a finite number ≥ 0.
    pub fn new(stiffness: Vec<f64>, max_energy_j: f64) -> Result<Self, String> {
        check_max_spring_energy(max_energy_j)?;
        if let Some((j, k)) = stiffness.iter().enumerate().find(|(_, k)| !(k.is_finite() && **k >= 0.0)) {
            return Err(format!("stiffness entry {j}: {k} is not a finite number ≥ 0"));
        }
        Ok(SpringEnergyBound { stiffness, max_energy_j })
    }

    /// E of the spring between `q_v` and `q`, J.
    pub fn energy(&self, q_v: &[f64], q: &[f64]) -> f64 {
        spring_energy(&self.stiffness, q_v, q)
    }

    /// Pulls `q_v` towards `q` along (q_v − q) until E = E_max if E > E_max: q_v ← q +
    /// √(E_max/E)·(q_v − q). Whether it did.
    pub fn cap(&self, q_v: &mut [f64], q: &[f64]) -> bool {
        let Some(capped) = radial_energy_cap(&self.stiffness, q_v, q, self.max_energy_j) else { return false };
        q_v.copy_from_slice(&capped);
        true
    }
}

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
    /// Realtime: answers a State more than `max_lag` ticks older than the newest.
    Stale { seq: u64, newest: u64, max_lag: u64 },
    /// Realtime: not newer than the Command accepted last.
    OutOfOrder { seq: u64, last: u64 },
    /// Not from the combiner the adapter follows (`None`: no combiner is live).
    NotFollowed { combiner_id: String, following: Option<String> },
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
            Refusal::Stale { .. } => "stale",
            Refusal::OutOfOrder { .. } => "out of order",
            Refusal::NotFollowed { .. } => "not the followed combiner",
        }
    }
}

impl std::fmt::Display for Refusal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Refusal::Undecodable(e) => write!(f, "payload does not decode: {e}"),
            Refusal::Invalid(e) => write!(f, "{e}"),
            Refusal::BeyondLimit { joint, value } => write!(f, "q_v[{joint}] = {value} is beyond the joint's position limits"),
            Refusal::StepTooLarge { joint, step } => write!(f, "q_v[{joint}] moves by {step:.4} rad in one tick, beyond max_step_rad"),
            Refusal::WrongSeq { seq, expected } => write!(f, "seq {seq} answers no State awaiting a command (expected {expected})"),
            Refusal::Stale { seq, newest, max_lag } => write!(f, "seq {seq} answers a State more than max_lag = {max_lag} ticks before the newest ({newest})"),
            Refusal::OutOfOrder { seq, last } => write!(f, "seq {seq} is not newer than the Command accepted last ({last})"),
            Refusal::NotFollowed { combiner_id, following: Some(f_id) } => {
                write!(f, "from combiner '{combiner_id}', not from '{f_id}', the one this hardware follows")
            }
            Refusal::NotFollowed { combiner_id, following: None } => write!(f, "from combiner '{combiner_id}' while no combiner is live"),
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
    /// HOLD, COMMAND_REJECTED, TORQUE_SATURATED, AT_JOINT_LIMIT, SETPOINT_LIMITED,
    /// ENERGY_LIMITED ([`State`]'s bits).
    pub flags: u32,
}

impl StateHeader {
    /// The flags that describe the measurement (the step's torques and joint positions);
    /// the others describe the decision that set the set point (HOLD, COMMAND_REJECTED,
    /// SETPOINT_LIMITED, ENERGY_LIMITED).
    pub const MEASURED_FLAGS: u32 = State::TORQUE_SATURATED | State::AT_JOINT_LIMIT;

    /// The header of a State whose measurement ran under an earlier set point: this
    /// header's seq and measured flags, with the Command and the decision flags of
    /// `decided`, the header taken when that set point was applied. An adapter that
    /// measures at the tick and then steps (`strata lwr-sim`) publishes State(k) from
    /// the motion under the set point of tick k − 1: `header_k.measured_under(header_k−1)`
    /// keeps q, q_v, `command_seq` and the flags of one instant together.
    pub fn measured_under(self, decided: StateHeader) -> StateHeader {
        StateHeader { seq: self.seq, command_seq: decided.command_seq, flags: (self.flags & Self::MEASURED_FLAGS) | (decided.flags & !Self::MEASURED_FLAGS) }
    }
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

/// A change of the combiner the adapter follows, to be logged.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FollowEvent {
    /// Now following this combiner (the first live one, or the next after one left).
    Following(String),
    /// The followed combiner's token is gone and no other combiner is live.
    Lost(String),
}

impl std::fmt::Display for FollowEvent {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            FollowEvent::Following(id) => write!(f, "following combiner '{id}'"),
            FollowEvent::Lost(id) => write!(f, "combiner '{id}' is gone and no other is live: refusing every Command until one is"),
        }
    }
}

/// The hardware's rules over one run: fed the State it publishes, every Command it
/// receives, the combiners' liveliness and the end of every tick.
#[derive(Debug, Clone)]
pub struct HardwareRules {
    config: RulesConfig,
    /// The tick of the State published last (or about to be).
    seq: u64,
    /// The q_v applied in the current tick.
    applied: Vec<f64>,
    /// The set point's velocity in the current tick (its last step over the period).
    velocity: Vec<f64>,
    /// Live combiners in the order their tokens appeared; the first is followed.
    combiners: Vec<String>,
    /// The set point was limited since the last State.
    limited_since_state: bool,
    /// Ticks whose set point was limited so far.
    limited_total: u64,
    /// The seq of the Command whose q_v was accepted last.
    command_seq: u64,
    /// The newest valid Command of this tick.
    next: Option<Command>,
    /// Ticks in a row that ended without a valid Command.
    since_command: u32,
    /// Commands refused so far.
    refused_total: u64,
    /// A Command was refused since the last State.
    refused_since_state: bool,
    /// The bound on the spring's energy, if any.
    energy: Option<SpringEnergyBound>,
    /// The joint positions of the State published last (q0 before the first).
    q: Vec<f64>,
    /// The energy bound changed the set point since the last State.
    energy_limited_since_state: bool,
    /// Ticks whose set point the energy bound changed so far.
    energy_limited_total: u64,
}

impl HardwareRules {
    /// The rules at tick 0, the robot at `q0` (the q_v applied until a Command arrives).
    pub fn new(config: RulesConfig, q0: &[f64]) -> Self {
        HardwareRules {
            velocity: vec![0.0; q0.len()],
            config,
            seq: 0,
            applied: q0.to_vec(),
            combiners: Vec::new(),
            limited_since_state: false,
            limited_total: 0,
            command_seq: u64::MAX,
            next: None,
            since_command: 0,
            refused_total: 0,
            refused_since_state: false,
            energy: None,
            q: q0.to_vec(),
            energy_limited_since_state: false,
            energy_limited_total: 0,
        }
    }

    /// These rules with a bound on the energy of the controller's spring (see the module's
    /// docs); its stiffness must have one entry per joint.
    ///
    /// # Panics
    /// If the bound's stiffness has another length than the robot's joints.
    pub fn with_energy_bound(mut self, bound: SpringEnergyBound) -> Self {
        self.set_energy_bound(Some(bound));
        self
    }

    /// Sets (`Some`) or removes (`None`) the bound on the spring's energy from the next
    /// end of a tick on.
    ///
    /// # Panics
    /// If the bound's stiffness has another length than the robot's joints.
    pub fn set_energy_bound(&mut self, bound: Option<SpringEnergyBound>) {
        if let Some(b) = &bound {
            assert_eq!(b.stiffness.len(), self.applied.len(), "the energy bound's stiffness needs one entry per joint");
        }
        self.energy = bound;
    }

    /// The bound on the spring's energy, if any.
    pub fn energy_bound(&self) -> Option<&SpringEnergyBound> {
        self.energy.as_ref()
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
        if self.limited_since_state {
            flags |= State::SETPOINT_LIMITED;
        }
        if self.energy_limited_since_state {
            flags |= State::SETPOINT_LIMITED | State::ENERGY_LIMITED;
        }
        if q.len() == self.q.len() {
            self.q.copy_from_slice(q);
        }
        self.refused_since_state = false;
        self.limited_since_state = false;
        self.energy_limited_since_state = false;
        StateHeader { seq: self.seq, command_seq: self.command_seq, flags }
    }

    /// A combiner's liveliness token appeared (`alive`) or was withdrawn: the combiner
    /// followed, and its change if any.
    pub fn combiner_alive(&mut self, id: &str, alive: bool) -> Option<FollowEvent> {
        let before = self.following().map(str::to_owned);
        if alive {
            if !self.combiners.iter().any(|c| c == id) {
                self.combiners.push(id.to_owned());
            }
        } else {
            self.combiners.retain(|c| c != id);
        }
        match (before, self.following()) {
            (before, Some(now)) if before.as_deref() != Some(now) => Some(FollowEvent::Following(now.to_owned())),
            (Some(before), None) => Some(FollowEvent::Lost(before)),
            _ => None,
        }
    }

    /// The combiner whose Commands are applied (the first live one).
    pub fn following(&self) -> Option<&str> {
        self.combiners.first().map(String::as_str)
    }

    /// Which Command rule, if any, refuses `cmd` before its numbers are looked at;
    /// `Ok(false)`: a superseded late answer in lockstep, ignored.
    fn admissible(&self, cmd: &Command) -> Result<bool, Refusal> {
        if cmd.seq > self.seq {
            return Err(Refusal::WrongSeq { seq: cmd.seq, expected: self.seq });
        }
        let accepted_last = (self.command_seq != u64::MAX).then_some(self.command_seq);
        if self.config.lockstep && (cmd.seq < self.seq || accepted_last == Some(cmd.seq)) {
            return Ok(false);
        }
        if self.following() != Some(cmd.combiner_id.as_str()) {
            return Err(Refusal::NotFollowed { combiner_id: cmd.combiner_id.clone(), following: self.following().map(str::to_owned) });
        }
        if self.seq - cmd.seq > self.config.max_lag {
            return Err(Refusal::Stale { seq: cmd.seq, newest: self.seq, max_lag: self.config.max_lag });
        }
        if let Some(last) = accepted_last.filter(|last| cmd.seq <= *last) {
            return Err(Refusal::OutOfOrder { seq: cmd.seq, last });
        }
        Ok(true)
    }

    /// One received payload on the command key, in order of arrival.
    pub fn command(&mut self, payload: Result<Command, DecodeError>) -> Verdict {
        let checked = match payload {
            Err(e) => Err(Refusal::Undecodable(e)),
            Ok(cmd) => match self.admissible(&cmd) {
                Ok(false) => return Verdict::Superseded { seq: cmd.seq },
                Ok(true) => check_command(&cmd, &self.applied, &self.config.limits, self.config.max_step_rad).map(|()| cmd),
                Err(refusal) => Err(refusal),
            },
        };
        match checked {
            Ok(cmd) => {
                self.command_seq = cmd.seq;
                self.next = Some(cmd);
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
    ///
    /// A Command answering State j applied at the end of tick k > j (realtime, late) is
    /// taken at the time it is applied: q_v + q̇_v·(k − j)·Δt, its own velocity carrying it
    /// over the ticks it was late. A tick without a Command carries the set point on at
    /// its velocity while the watchdog tolerates it (the combiner integrates q_v over the
    /// same time, so its next Command continues from there); once the watchdog holds, the
    /// set point decelerates to rest within the bounds and stays.
    pub fn end_tick(&mut self) -> Applied<'_> {
        let watchdog = match self.next.take() {
            Some(cmd) => {
                let resumed = self.holding().then_some(WatchdogEvent::Resumed { silent_ticks: self.since_command });
                self.since_command = 0;
                let late = (self.seq - cmd.seq) as f64 * self.config.period;
                let mut target: Vec<f64> = if late > 0.0 { cmd.q_v.iter().zip(&cmd.qdot_v).map(|(q, v)| q + v * late).collect() } else { cmd.q_v };
                let capped = self.energy.as_ref().is_some_and(|b| b.cap(&mut target, &self.q));
                let bounded = self.bounded_step(&target, &cmd.qdot_v);
                let capped = self.cap_applied() || capped;
                if bounded || capped {
                    self.limited_since_state = true;
                    self.limited_total += 1;
                }
                if capped {
                    self.energy_limited_since_state = true;
                    self.energy_limited_total += 1;
                }
                resumed
            }
            None => {
                self.since_command += 1;
                self.coast();
                if self.cap_applied() {
                    self.limited_since_state = true;
                    self.limited_total += 1;
                    self.energy_limited_since_state = true;
                    self.energy_limited_total += 1;
                }
                (self.since_command == self.config.watchdog + 1).then_some(WatchdogEvent::HoldStarted { watchdog: self.config.watchdog })
            }
        };
        self.seq += 1;
        Applied { q_v: &self.applied, watchdog }
    }

    /// The energy bound on the set point this tick applies: pulled towards the State's q
    /// if its E is above E_max, and its velocity (the step over the tick) changed by as
    /// much. Whether it was.
    fn cap_applied(&mut self) -> bool {
        let Some(capped) = self
            .energy
            .as_ref()
            .and_then(|b| radial_energy_cap(&b.stiffness, &self.applied, &self.q, b.max_energy_j))
        else {
            return false;
        };
        let dt = self.config.period;
        for ((a, v), c) in self.applied.iter_mut().zip(self.velocity.iter_mut()).zip(capped) {
            if dt > 0.0 {
                *v += (c - *a) / dt;
            }
            *a = c;
        }
        true
    }

    /// A tick without a Command: the set point goes on at its velocity while the watchdog
    /// tolerates the silence, and decelerates at `max_qddot_v` once it holds; it stops at a
    /// position limit.
    fn coast(&mut self) {
        let dt = self.config.period;
        let holding = self.holding();
        for j in 0..self.applied.len() {
            let v = self.velocity[j];
            let v = if holding { v.signum() * (v.abs() - self.config.max_qddot_v[j] * dt).max(0.0) } else { v };
            let lim = &self.config.limits[j];
            let next = (self.applied[j] + v * dt).clamp(lim.lower, lim.upper);
            self.velocity[j] = if dt > 0.0 { (next - self.applied[j]) / dt } else { 0.0 };
            self.applied[j] = next;
        }
    }

    /// Moves the applied set point to `target` (the Command's q_v at the end of this tick,
    /// moving on at `target_velocity`, its q̇_v) if the bounds allow it in one tick; else as
    /// close as they allow, never beyond the position limits. Whether it was limited.
    ///
    /// A limited joint heads for the target's motion: its velocity plus the speed from
    /// which the remaining gap e can still be closed at `max_qddot_v`, √(2·q̈_max·|e|) (a
    /// stationary target is approached without overshoot), then bounded by the
    /// acceleration and velocity limits.
    fn bounded_step(&mut self, target: &[f64], target_velocity: &[f64]) -> bool {
        let dt = self.config.period;
        if !(dt > 0.0) {
            self.applied.copy_from_slice(target);
            return false;
        }
        let mut limited = false;
        for j in 0..self.applied.len() {
            let (vmax, amax) = (self.config.max_qdot_v[j], self.config.max_qddot_v[j]);
            let lo = (self.velocity[j] - amax * dt).max(-vmax);
            let hi = (self.velocity[j] + amax * dt).min(vmax);
            let (lo, hi) = (lo.min(hi), hi.max(lo));
            let direct = (target[j] - self.applied[j]) / dt;
            // A combiner that clamps q̇_v to the same limit lands on it up to rounding.
            let slack = 1e-9 * vmax;
            let next = if (lo - slack..=hi + slack).contains(&direct) {
                target[j]
            } else {
                limited = true;
                let v_t = target_velocity[j].clamp(-vmax, vmax);
                let gap = target[j] - self.applied[j] - v_t * dt;
                let closing = (gap / dt).clamp(-(2.0 * amax * gap.abs()).sqrt(), (2.0 * amax * gap.abs()).sqrt());
                let lim = &self.config.limits[j];
                (self.applied[j] + (v_t + closing).clamp(lo, hi) * dt).clamp(lim.lower, lim.upper)
            };
            self.velocity[j] = (next - self.applied[j]) / dt;
            self.applied[j] = next;
        }
        limited
    }

    /// The joint positions the set point of the next tick will act from, for the energy
    /// bound, when they are known before the tick ends: an adapter that measures and then
    /// steps (`strata lwr-sim`) has the next tick's start already when it ends this one.
    /// Without this call the bound uses the q of the State published last. A q of another
    /// length is ignored.
    pub fn acting_from(&mut self, q: &[f64]) {
        if q.len() == self.q.len() {
            self.q.copy_from_slice(q);
        }
    }

    /// The robot is at rest at `q` whatever was applied (a real arm after a reflex and its
    /// recovery, or one that cannot move): the set point starts over there, at rest, and
    /// the next State is flagged SETPOINT_LIMITED, so the combiner continues from the
    /// State's q_v. The seq, the followed combiner, the counters and the watchdog go on.
    pub fn restart_at(&mut self, q: &[f64]) {
        self.applied.copy_from_slice(q);
        self.q.copy_from_slice(q);
        self.velocity.iter_mut().for_each(|v| *v = 0.0);
        self.next = None;
        self.limited_since_state = true;
    }

    /// Ticks whose set point was limited so far (flag SETPOINT_LIMITED): by the velocity
    /// or acceleration bounds, or by the energy bound.
    pub fn limited_total(&self) -> u64 {
        self.limited_total
    }

    /// Ticks whose set point the energy bound changed so far (flag ENERGY_LIMITED; they
    /// count in [`HardwareRules::limited_total`] too).
    pub fn energy_limited_total(&self) -> u64 {
        self.energy_limited_total
    }

    /// The energy of the controller's spring between the q_v applied in the current tick
    /// and the q of the State published last, J; `None` without an energy bound (the
    /// rules know no K then).
    pub fn spring_energy(&self) -> Option<f64> {
        self.energy.as_ref().map(|b| b.energy(&self.applied, &self.q))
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
