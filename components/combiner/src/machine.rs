//! The combiner as a pure, deterministic state machine: no zenoh, no threads, no clocks.
//!
//! Fed [`Combiner::alive`] (liveliness events), [`Combiner::contribution`] (every payload
//! received on `strata/{robot}/tasks/{id}`) and [`Combiner::cycle`] (one State), it
//! decides which tasks are live, refuses bad inputs, stacks and solves (eq. 26/27 with
//! joint-limit locking, or the continuous handling of `limits = Smooth`, and velocity
//! limits), blends between task sets, integrates q_v, keeps the controller's spring within
//! its energy bound if one is set (`Config::max_spring_energy_j`, keeping level 1's share:
//! strata-core's `energy` module) and returns the Command. The node around it only moves bytes and keeps time; two runs fed
//! the same inputs in the same per-cycle grouping give bit-identical commands.
//!
//! ## Which tasks are live at cycle k
//!
//! A task is known from its liveliness token only (a contribution from an id without one
//! is refused: a stray publisher takes no part). It is live at cycle k (State seq k) if it
//! holds its token and its newest valid contribution is
//! - no more than `max_age` cycles behind the newest contribution of any task
//!   (s_max − state_seq ≤ max_age), and
//! - no more than `max_stall` cycles behind the State itself (k − state_seq ≤ max_stall).
//!
//! The first rule drops a hung task as soon as the others have moved on; the second
//! bounds how long a stall of the whole pipeline (every task late in the same cycles:
//! the machine was busy, the States did not get through) is bridged with the last
//! contributions. Counting age against the State alone would drop every task at once in
//! such a stall and blend twice (out, and back in) for what was one late burst.
//! A task is removed at once when its token is withdrawn (contributions still in flight
//! for States up to that moment are ignored; later ones are refused until the token is
//! back).
//!
//! ## Duplicate ids
//!
//! A subtask answers every State once, in order, and zenoh keeps one publisher's samples
//! in order; so a contribution whose `state_seq` is not newer than the newest accepted one
//! of the same id comes from a second publisher with that id. It is refused ("duplicate
//! id") and counted; the first contribution to arrive for a State wins. A bit-identical
//! repeat of the newest contribution is not a duplicate: a lockstep hardware repeats
//! State(k) while it waits, and every task answers each repeat the same way. This needs nothing
//! from the transport (zenoh's `source_info` is unstable in 1.10 and strata-bus does not
//! expose attachments) and works for publishers in any language.
//!
//! ## Blending
//!
//! The solution is blended over *phases*, one per task set: every change of the live set
//! (a task added or removed, or a priority changed) at cycle c makes the new set the
//! target, whose weight rises from what it had at c, b_T (0 for a set not in the blend),
//! as w_T = b_T + (1 − b_T)·s(τ), with the smoothstep s(τ) = 3τ² − 2τ³, τ = (cycle − c)/B,
//! B = blend_s/Δt cycles, while every other phase's weight shrinks from its value at c by
//! the factor (1 − s). Each phase with a non-zero weight is solved every cycle from the
//! newest contributions of its tasks (a removed task's last one), and q̇_v = Σ wᵢ q̇_v,i.
//! Once s = 1 the other phases are dropped. A change during a blend thus continues
//! smoothly from wherever the blend was; and a task that leaves and comes back within the
//! blend (late under load beyond `max_age`) only dips: its set was still almost all of
//! the blend, and it returns to that weight, instead of a second blend from zero.
//!
//! A State whose seq is lower than the previous one means the hardware started over: the
//! machine forgets every contribution and q_v (which restarts from that State's q).

use crate::refusals::RefusalCounts;
use nalgebra::DVector;
use std::collections::BTreeMap;
use strata_core::hierarchy::{integrate, projected_ranks, LimitHandling, LimitState, StackError, MAX_MAGNITUDE};
use strata_core::{solve, stack_levels, HierarchyOptions, JointLimits, Method, TaskRows};
use strata_schemas::{Command, Contribution, Invalid, State, Status, TaskError, TaskErrors, TaskStatus};

/// Settings of the combination.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Config {
    /// Eq. 26 (default) or eq. 27.
    pub method: Method,
    /// A task whose newest contribution is this many cycles behind the newest one of any
    /// task is left out (a hung task).
    pub max_age: u64,
    /// A task whose newest contribution is this many cycles behind the State is left out
    /// even when every task is that late (a stalled pipeline); ≥ `max_age`.
    pub max_stall: u64,
    /// Blend time on every change of the task set (s); 0 switches at once.
    pub blend_s: f64,
    /// Damping of every pseudo-inverse (0: none).
    pub damping: f64,
    /// A joint this close to a position limit (rad) counts as at it (section V-C; `Lock`
    /// only).
    pub limit_margin: f64,
    /// Lock a joint at its limit (section V-C, the default) or take it out of the
    /// hierarchy smoothly inside a band ([`strata_core::joint_limits`]).
    pub limits: LimitHandling,
    /// Most rows one task may contribute; 0 = 2n.
    pub max_rows: usize,
    /// A bound on the energy ½ (q_v − q)ᵀ K (q_v − q) of the controller's spring, J (None:
    /// no bound). A q_v beyond it is brought back to it keeping level 1's A₁ (q_v − q)
    /// ([`strata_core::energy::hierarchy_energy_cap`]); K is the Model's
    /// ([`Combiner::with_stiffness`]).
    pub max_spring_energy_j: Option<f64>,
}

impl Config {
    /// Most rows one task may contribute to a robot of `n` joints.
    pub fn rows_limit(&self, n: usize) -> usize {
        if self.max_rows == 0 {
            2 * n
        } else {
            self.max_rows
        }
    }

    /// The largest Contribution payload accepted on the key of task `id` for a robot of
    /// `n` joints: `rows_limit` rows of n columns (checked before decoding).
    pub fn payload_limit(&self, id: &str, n: usize) -> usize {
        Contribution::encoded_len(id.len(), self.rows_limit(n), n)
    }
}

/// Default `max_age`: 50 ms at 500 Hz, so that a task descheduled for a few ms under load
/// keeps its place (docs/ARCHITECTURE.md §8).
pub const DEFAULT_MAX_AGE: u64 = 25;
/// Default `max_stall`.
pub const DEFAULT_MAX_STALL: u64 = 50;
/// Default `blend_s`, s.
pub const DEFAULT_BLEND_S: f64 = 0.3;
/// Default `damping`.
pub const DEFAULT_DAMPING: f64 = 0.0;
/// Default band of `limits = "smooth"` (rad): see docs/PAPER.md, V-C.
pub const DEFAULT_LIMIT_BAND_RAD: f64 = 0.1;

impl Default for Config {
    fn default() -> Self {
        Config {
            method: Method::Eq26,
            max_age: DEFAULT_MAX_AGE,
            max_stall: DEFAULT_MAX_STALL,
            blend_s: DEFAULT_BLEND_S,
            damping: DEFAULT_DAMPING,
            limit_margin: 1e-3,
            limits: LimitHandling::Lock,
            max_rows: 0,
            max_spring_energy_j: None,
        }
    }
}

/// Why an input was refused: the category (counted separately per task) and the detail.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Refusal {
    /// The task, from the key the payload came on.
    pub task: String,
    /// "malformed", "inconsistent id", "priority 0", "non-finite", "shape", "wrong n",
    /// "out of range" or "duplicate id".
    pub category: &'static str,
    /// What exactly was wrong.
    pub detail: String,
}

impl std::fmt::Display for Refusal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "task {}: refused ({}): {}", self.task, self.category, self.detail)
    }
}

/// What one cycle produced: the combined Command and the changes of the live set.
#[derive(Debug, Clone, PartialEq)]
pub struct Combined {
    /// The command for the hardware (seq = the State's seq).
    pub command: Command,
    /// The live tasks of this cycle, by id.
    pub live: Vec<String>,
    /// Tasks that became live this cycle.
    pub joined: Vec<String>,
    /// Tasks that stopped being live this cycle (removed, or stale beyond max_age).
    pub left: Vec<String>,
    /// Number of blend phases solved (1 when not blending).
    pub phases: usize,
    /// Whether expected contributions were missing (the deadline case).
    pub missed: bool,
}

#[derive(Debug, Clone, Default)]
struct Entry {
    latest: Option<Contribution>,
    /// A contribution that arrived before the State it answers (links deliver the State
    /// and the answer to it on different paths): taken up when that State arrives.
    early: Option<Contribution>,
    /// Withdrawn token: ignore contributions for States up to `left_at`.
    gone: bool,
    left_at: u64,
    /// Missed a cycle: not waited for until it answers the newest State again (a task
    /// on a slower path answers older ones, and is never waited for).
    late: bool,
    /// The State seq of its newest contribution in the error log (each goes in once,
    /// however many cycles it stands in for).
    logged: Option<u64>,
    /// Its index in the error log's task ids, once it has an entry there.
    log_index: Option<u32>,
}

impl Entry {
    /// Its contribution for State `seq` is still awaited (see [`Combiner::waiting_for`]).
    fn awaited_for(&self, seq: u64) -> bool {
        !self.gone && !self.late && self.latest.as_ref().is_none_or(|c| c.state_seq < seq)
    }
}

type SetKey = Vec<(String, u32)>;

#[derive(Debug, Clone)]
struct Phase {
    set: SetKey,
    /// Its weight when the last change started (the target's: what it had before).
    base: f64,
}

/// The combiner's state.
#[derive(Debug, Clone)]
pub struct Combiner {
    /// The id in this combiner's liveliness token, sent in every Command.
    id: String,
    config: Config,
    limits: Vec<JointLimits>,
    velocity: Vec<f64>,
    dt: f64,
    tasks: BTreeMap<String, Entry>,
    /// The blend: every set with a weight, the target (the live set) last.
    phases: Vec<Phase>,
    /// The cycle of the last change of the live set.
    change: u64,
    q_v: Option<Vec<f64>>,
    cycles: u64,
    last_seq: Option<u64>,
    /// The newest State seen (arrived, combined or not).
    newest_state: Option<u64>,
    live: Vec<String>,
    /// Diagnostics of the latest cycle's tasks; `projected_rank` is filled in by
    /// [`Combiner::status`] from `report_rows` (same order).
    report: Vec<TaskStatus>,
    report_rows: Vec<TaskRows>,
    /// Every refusal, bounded however many ids a peer makes up.
    refusals: RefusalCounts,
    deadline_misses: u64,
    /// The controller's stiffness K (the Model's), for the energy bound.
    stiffness: Vec<f64>,
    /// Cycles whose q_v the energy bound changed, and of those how many kept level 1.
    energy_capped: u64,
    energy_capped_kept: u64,
    /// The contributions combined since the last [`Combiner::take_task_errors`].
    error_log: TaskErrors,
}

/// How many error-log entries make the node publish TaskErrors from the cycle instead of
/// waiting for the next Status (64 tasks at 500 Hz fill it in 128 ms).
pub const TASK_ERRORS_FLUSH: usize = 4096;

/// The most ticks one Command integrates q_v over, when States were skipped (the hardware
/// coasts for at most its watchdog, 5 ticks by default, then holds and says so).
const MAX_GAP: u64 = 10;

/// The ticks from the set point a State carries (applied at the tick before the State's)
/// to the one its answer sets (applied at the tick after it).
const RESYNC_TICKS: u64 = 2;

fn smoothstep(t: f64) -> f64 {
    let t = t.clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

fn category(e: &Invalid) -> &'static str {
    match e {
        Invalid::EmptyTaskId => "malformed",
        Invalid::ZeroPriority => "priority 0",
        Invalid::NonFinite { .. } => "non-finite",
        Invalid::Shape { .. } | Invalid::Length { .. } | Invalid::TooLarge { .. } | Invalid::Index { .. } => "shape",
    }
}

impl Combiner {
    /// A combiner for a robot with these joint limits (position and velocity, from the
    /// Model's URDF) ticking every `dt` seconds.
    pub fn new(limits: Vec<JointLimits>, dt: f64, config: Config) -> Self {
        let velocity = limits.iter().map(|l| l.velocity).collect();
        Combiner {
            id: "main".to_owned(),
            config,
            limits,
            velocity,
            dt,
            tasks: BTreeMap::new(),
            phases: vec![Phase { set: Vec::new(), base: 1.0 }],
            change: 0,
            q_v: None,
            cycles: 0,
            last_seq: None,
            newest_state: None,
            live: Vec::new(),
            report: Vec::new(),
            report_rows: Vec::new(),
            refusals: RefusalCounts::new(),
            deadline_misses: 0,
            stiffness: Vec::new(),
            energy_capped: 0,
            energy_capped_kept: 0,
            error_log: TaskErrors { seq: 0, combiner_id: "main".to_owned(), task_ids: Vec::new(), entries: Vec::new() },
        }
    }

    /// The controller's joint stiffness K (N·m/rad, one per joint; the Model's), which the
    /// energy bound (`Config::max_spring_energy_j`) needs: without it there is no bound.
    pub fn with_stiffness(mut self, stiffness: &[f64]) -> Self {
        self.stiffness = stiffness.to_vec();
        self
    }

    /// Cycles whose q_v the energy bound changed so far, and how many of them kept level
    /// 1's A₁ (q_v − q) (the rest were scaled whole: level 1 alone needed more).
    pub fn energy_capped(&self) -> (u64, u64) {
        (self.energy_capped, self.energy_capped_kept)
    }

    /// The same combiner under another id (default "main"): the id of its liveliness token,
    /// which every Command carries.
    pub fn with_id(mut self, id: &str) -> Self {
        self.id = id.to_owned();
        self.error_log.combiner_id = id.to_owned();
        self
    }

    /// Number of joints n.
    pub fn dof(&self) -> usize {
        self.limits.len()
    }

    /// The settings.
    pub fn config(&self) -> &Config {
        &self.config
    }

    /// The q_v the next command will start from (None before the first State).
    pub fn q_v(&self) -> Option<&[f64]> {
        self.q_v.as_deref()
    }

    /// A liveliness event for task `id`.
    pub fn alive(&mut self, id: &str, alive: bool) {
        let last = self.last_seq.unwrap_or(0);
        let entry = self.tasks.entry(id.to_owned()).or_default();
        if alive {
            if entry.gone {
                // Back (a restarted process): start afresh.
                *entry = Entry::default();
            }
        } else {
            entry.gone = true;
            entry.left_at = last;
            entry.late = false;
        }
    }

    fn refuse(&mut self, task: &str, category: &'static str, detail: String) -> Refusal {
        let known = self.tasks.contains_key(task);
        self.refusals.record(task, category, &detail, known);
        Refusal { task: task.to_owned(), category, detail }
    }

    /// One payload received on `strata/{robot}/tasks/{key_id}`: decoded, or the decode
    /// error's text. Valid contributions become the task's newest; anything else is
    /// refused, counted and returned for the log.
    ///
    /// Valid means, beyond the message's own check: from a task holding a liveliness
    /// token, at most [`Config::rows_limit`] rows of n columns, magnitudes within
    /// [`MAX_MAGNITUDE`], and answering a State the combiner has seen, at most `max_stall`
    /// States before the newest. One that answers a State not seen yet is held (one per
    /// task) until that State arrives, if it is at most `max_stall` States ahead; further
    /// ahead it answers no State this hardware will publish soon and is refused. So no
    /// packet, whatever seq it claims, makes later real contributions look old.
    pub fn contribution(&mut self, key_id: &str, payload: Result<Contribution, String>) -> Result<(), Refusal> {
        let c = match payload {
            Ok(c) => c,
            Err(e) => return Err(self.refuse(key_id, "malformed", e)),
        };
        if c.task_id != key_id {
            return Err(self.refuse(key_id, "inconsistent id", format!("task_id '{}' published on the key of '{key_id}'", c.task_id)));
        }
        if let Err(e) = c.check() {
            return Err(self.refuse(key_id, category(&e), e.to_string()));
        }
        let n = self.dof();
        if c.a.cols as usize != n {
            return Err(self.refuse(key_id, "wrong n", format!("A has {} columns, the robot {n} joints", c.a.cols)));
        }
        let rows_limit = self.config.rows_limit(n);
        if c.a.rows as usize > rows_limit {
            return Err(self.refuse(key_id, "too many rows", format!("{} rows, at most {rows_limit} accepted", c.a.rows)));
        }
        if let Some(v) = c.a.data.iter().chain(&c.lambda).find(|v| v.abs() > MAX_MAGNITUDE) {
            return Err(self.refuse(key_id, "out of range", format!("{v:e} is beyond the accepted magnitude {MAX_MAGNITUDE:e}")));
        }
        let entry = self.tasks.get(key_id);
        if entry.is_none_or(|e| e.gone) {
            if entry.is_some_and(|e| c.state_seq <= e.left_at) {
                return Ok(()); // in flight when its token was withdrawn
            }
            return Err(self.refuse(key_id, "no liveliness token", format!("no token on alive/task/{key_id}: a stray publisher takes no part")));
        }
        let max_stall = self.config.max_stall;
        match self.newest_state {
            Some(newest) if c.state_seq > newest.saturating_add(max_stall) => {
                let detail = format!("answers State {}, {} States beyond the newest ({newest})", c.state_seq, c.state_seq - newest);
                Err(self.refuse(key_id, "future State", detail))
            }
            Some(newest) if c.state_seq <= newest => self.accept(key_id, c),
            // Ahead of the States seen (or none seen yet): held until its State arrives.
            _ => {
                let entry = self.tasks.get_mut(key_id).expect("checked above");
                match &entry.early {
                    Some(held) if *held == c => Ok(()),
                    Some(held) if c.state_seq <= held.state_seq => {
                        let detail = format!("a second publisher of this id: a contribution for State {} after one for State {}", c.state_seq, held.state_seq);
                        Err(self.refuse(key_id, "duplicate id", detail))
                    }
                    _ => {
                        entry.early = Some(c);
                        Ok(())
                    }
                }
            }
        }
    }

    /// A valid contribution for a State seen: the task's newest unless stale or a
    /// duplicate.
    fn accept(&mut self, key_id: &str, c: Contribution) -> Result<(), Refusal> {
        if let Some(newest) = self.newest_state {
            if newest - c.state_seq > self.config.max_stall {
                let detail = format!("answers State {}, more than max_stall = {} States before the newest ({newest})", c.state_seq, self.config.max_stall);
                return Err(self.refuse(key_id, "stale", detail));
            }
        }
        let entry = self.tasks.get_mut(key_id).expect("only known tasks are accepted");
        if let Some(prev) = &entry.latest {
            if *prev == c {
                return Ok(()); // the same answer again (the lockstep hardware repeats States)
            }
            if c.state_seq <= prev.state_seq {
                let detail = format!("a second publisher of this id: a contribution for State {} after one for State {}", c.state_seq, prev.state_seq);
                return Err(self.refuse(key_id, "duplicate id", detail));
            }
        }
        // Waited for again once it keeps pace: its answer is to the newest State. One that
        // answers older States (its round trip is longer than the deadline: another host,
        // a slower link) would otherwise make every cycle wait out the deadline in vain.
        if self.newest_state.is_none_or(|newest| c.state_seq >= newest) {
            entry.late = false;
        }
        entry.latest = Some(c);
        Ok(())
    }

    /// A State arrived (before it is combined): contributions held for it are taken up.
    /// Returns the refusals among them, for the log. A seq lower than the newest seen is a
    /// hardware that started over: held contributions are dropped.
    pub fn state_arrived(&mut self, seq: u64) -> Vec<Refusal> {
        if self.newest_state.is_some_and(|newest| seq < newest) {
            self.tasks.values_mut().for_each(|e| e.early = None);
        }
        self.newest_state = Some(seq);
        let due: Vec<(String, Contribution)> = self
            .tasks
            .iter_mut()
            .filter(|(_, e)| e.early.as_ref().is_some_and(|c| c.state_seq <= seq))
            .map(|(id, e)| (id.clone(), e.early.take().expect("filtered")))
            .collect();
        due.into_iter().filter_map(|(id, c)| self.accept(&id, c).err()).collect()
    }

    /// The tasks whose contribution for State `seq` is still awaited: known, not removed,
    /// not late, and without a contribution for `seq`. Lockstep waits until this is empty;
    /// realtime until it is empty or the deadline passes. A task that missed a deadline is
    /// late until it answers the newest State seen.
    pub fn waiting_for(&self, seq: u64) -> Vec<String> {
        self.tasks.iter().filter(|(_, e)| e.awaited_for(seq)).map(|(id, _)| id.clone()).collect()
    }

    /// Whether [`Combiner::waiting_for`] is not empty, without listing (asked on every
    /// contribution).
    pub fn is_waiting(&self, seq: u64) -> bool {
        self.tasks.values().any(|e| e.awaited_for(seq))
    }

    /// Whether task `id` has contributed for State `seq` (or a newer one).
    pub fn has_answered(&self, id: &str, seq: u64) -> bool {
        self.tasks.get(id).and_then(|e| e.latest.as_ref()).is_some_and(|c| c.state_seq >= seq)
    }

    /// Whether task `id` has a contribution recent enough for a cycle at State `seq`: for
    /// a State at most `max_age` before it. (A task whose round trip is longer than a
    /// tick never answers the newest State before the next one arrives.)
    pub fn has_contributed(&self, id: &str, seq: u64) -> bool {
        self.tasks
            .get(id)
            .filter(|e| !e.gone)
            .and_then(|e| e.latest.as_ref())
            .is_some_and(|c| c.state_seq.saturating_add(self.config.max_age) >= seq)
    }

    fn live_set(&self, seq: u64) -> SetKey {
        let answered = |e: &Entry| if e.gone { None } else { e.latest.as_ref().map(|c| c.state_seq) };
        let newest = self.tasks.values().filter_map(answered).max().unwrap_or(seq).min(seq);
        let max_stall = self.config.max_stall.max(self.config.max_age);
        self.tasks
            .iter()
            .filter_map(|(id, e)| {
                let c = e.latest.as_ref()?;
                let behind_others = newest.saturating_sub(c.state_seq);
                let behind_state = seq.saturating_sub(c.state_seq);
                (!e.gone && behind_others <= self.config.max_age && behind_state <= max_stall).then(|| (id.clone(), c.priority))
            })
            .collect()
    }

    /// The weight of every phase at this cycle (they sum to 1; the target last).
    fn weights(&self, blend: f64) -> Vec<f64> {
        let s = if blend == 0.0 { 1.0 } else { smoothstep((self.cycles - self.change) as f64 / blend) };
        let last = self.phases.len().saturating_sub(1);
        self.phases
            .iter()
            .enumerate()
            .map(|(i, p)| if i == last { p.base + (1.0 - p.base) * s } else { p.base * (1.0 - s) })
            .collect()
    }

    fn blend_cycles(&self) -> f64 {
        if self.config.blend_s > 0.0 && self.dt > 0.0 {
            (self.config.blend_s / self.dt).max(1.0)
        } else {
            0.0
        }
    }

    /// The newest contribution of each task of `set` that has one, with its id.
    fn rows<'s>(&self, set: &'s SetKey) -> (Vec<&'s str>, Vec<TaskRows>) {
        set.iter()
            .filter_map(|(id, _)| {
                let c = self.tasks.get(id)?.latest.as_ref()?;
                Some((id.as_str(), TaskRows { priority: c.priority, a: c.a.to_dmatrix(), lambda: DVector::from_column_slice(&c.lambda) }))
            })
            .unzip()
    }

    /// Eq. 26/27 for one task set. Contributions are checked on arrival against everything
    /// `stack_levels` refuses, so an error here means a checked input slipped through: it
    /// is returned (the cycle is refused and logged), never replaced by a zero velocity.
    fn solve_set(&self, set: &SetKey, q_v: &[f64]) -> Result<DVector<f64>, String> {
        let n = self.dof();
        let (ids, rows) = self.rows(set);
        if rows.is_empty() {
            return Ok(DVector::zeros(n));
        }
        let levels =
            stack_levels(n, &rows).map_err(|e: StackError| format!("task {}: {} (a contribution passed the checks on arrival)", ids[e.task()], e.reason()))?;
        let options = HierarchyOptions { method: self.config.method, damping: self.config.damping, ..Default::default() };
        let limits = LimitState { q_v, limits: &self.limits, margin: self.config.limit_margin, handling: self.config.limits };
        Ok(solve(&levels, n, &[], Some(limits), Some(&self.velocity), &options).qdot_v)
    }

    /// The energy bound on `q_v` against the State's `q`: the bounded q_v if it binds
    /// (`Config::max_spring_energy_j`), keeping the A₁ (q_v − q) of the highest level of
    /// `set` (the target of a blend: while sets blend, the newest one's level 1 is kept).
    /// Capping the command itself, not only what the hardware applies, keeps q_v from
    /// winding up while the robot is held. The pull towards q is not held to the velocity
    /// limits (it can only shorten the spring); the hardware's set-point bounds apply to it.
    fn energy_bound(&mut self, set: &SetKey, q_v: &[f64], q: &[f64]) -> Option<Vec<f64>> {
        let max_energy = self.config.max_spring_energy_j?;
        if self.stiffness.len() != q.len() {
            return None;
        }
        if strata_core::energy::spring_energy(&self.stiffness, q_v, q) <= max_energy {
            return None;
        }
        let (_, rows) = self.rows(set);
        let level_1 = stack_levels(q.len(), &rows).ok().and_then(|levels| levels.into_iter().next()).map(|l| l.a);
        let level_1 = level_1.unwrap_or_else(|| nalgebra::DMatrix::zeros(0, q.len()));
        let cap = strata_core::energy::hierarchy_energy_cap(&self.stiffness, q_v, q, max_energy, &level_1)?;
        // Level 1's share need not lie between q and q_v: keep the set point within the
        // limits (which only shortens |q_v − q| while q is within them), and count the
        // cycle as keeping level 1 only if the clamp left it alone.
        let clamped: Vec<f64> = cap.q_v.iter().zip(&self.limits).map(|(v, l)| v.clamp(l.lower, l.upper)).collect();
        self.energy_capped += 1;
        self.energy_capped_kept += (cap.kept_level_1 && clamped == cap.q_v) as u64;
        Some(clamped)
    }

    /// One cycle for `state`: the Command answering it. A State with the wrong number of
    /// joints or a non-finite q is refused (no command), and so is a cycle whose task stack
    /// cannot be combined (which the checks on arrival rule out).
    pub fn cycle(&mut self, state: &State) -> Result<Combined, String> {
        let n = self.dof();
        if state.q.len() != n {
            return Err(format!("State {}: q has {} entries, the robot {n} joints", state.seq, state.q.len()));
        }
        if !state.q.iter().all(|v| v.is_finite()) {
            return Err(format!("State {}: q holds a non-finite number", state.seq));
        }
        let k = state.seq;
        // Fed without `state_arrived` (a caller that combines each State as it arrives):
        // a newer State than any seen, or one that starts the hardware over.
        let started_over = self.last_seq.is_some_and(|last| k < last) && self.newest_state.is_some_and(|newest| k < newest);
        if self.newest_state.is_none_or(|newest| k > newest) || started_over {
            let _ = self.state_arrived(k);
        }
        let previous_seq = self.last_seq.filter(|last| *last < k);
        if self.last_seq.is_some_and(|last| k < last) {
            // The hardware started over: forget every contribution and q_v, keep the
            // tasks known by liveliness and the refusal counts.
            for entry in self.tasks.values_mut() {
                let gone = entry.gone;
                *entry = Entry { gone, ..Entry::default() };
            }
            self.tasks.retain(|_, e| !e.gone);
            self.phases = vec![Phase { set: Vec::new(), base: 1.0 }];
            self.change = self.cycles;
            self.q_v = None;
            self.live.clear();
        }
        // Deadline bookkeeping: who was expected and did not answer.
        let missing = self.waiting_for(k);
        let missed = !missing.is_empty();
        if missed {
            self.deadline_misses += 1;
            for id in &missing {
                if let Some(e) = self.tasks.get_mut(id) {
                    e.late = true;
                }
            }
        }
        self.last_seq = Some(k);
        // The hardware held (watchdog), refused our command or limited its set point: it
        // applied State.q_v, not ours. Continue from what it applied, so the next command
        // is accepted and the motion resumes without a jump. State(k).q_v is the set point
        // of tick k − 1 (the one its motion ran under, docs/ARCHITECTURE.md §2) and this
        // Command is applied at tick k + 1: two ticks on from it.
        let diverged = state.flags & (State::HOLD | State::COMMAND_REJECTED | State::SETPOINT_LIMITED) != 0;
        let resync = diverged && state.q_v.len() == n && state.q_v.iter().all(|v| v.is_finite());
        if resync {
            self.q_v = Some(state.q_v.clone());
        }
        // q_v is integrated over the time since the State answered last (States skipped in
        // realtime, up to MAX_GAP ticks): the hardware carried the set point on at its
        // velocity meanwhile, so the motion keeps its speed however many cycles are missed.
        // After a resync q_v is the State's, two ticks before the Command is applied (when
        // the hardware did apply our Commands, that is where integrating them would be).
        let ticks = match previous_seq {
            _ if resync => RESYNC_TICKS,
            Some(prev) if self.q_v.is_some() => (k - prev).min(MAX_GAP),
            _ => 1,
        };
        let q_v = self.q_v.clone().unwrap_or_else(|| state.q.clone());

        // The live set and the blend phases.
        let set = self.live_set(k);
        let previous: Vec<String> = self.live.clone();
        let live: Vec<String> = set.iter().map(|(id, _)| id.clone()).collect();
        let joined = live.iter().filter(|id| !previous.contains(id)).cloned().collect();
        let left = previous.iter().filter(|id| !live.contains(id)).cloned().collect();
        let blend = self.blend_cycles();
        if self.phases.last().map(|p| &p.set) != Some(&set) {
            if blend == 0.0 || self.cycles == 0 {
                self.phases.clear();
            }
            // Every weight as it is now becomes a base; the new target keeps what it had.
            let now = self.weights(blend);
            let mut phases: Vec<Phase> = self
                .phases
                .drain(..)
                .zip(now)
                .filter(|(_, w)| *w > 0.0)
                .map(|(p, w)| Phase { base: w, ..p })
                .collect();
            let had = phases.iter().position(|p| p.set == set).map_or(0.0, |i| phases.remove(i).base);
            // Nothing else in the blend (the first cycle, or no blending): all at once.
            let base = if phases.is_empty() { 1.0 } else { had };
            phases.push(Phase { set: set.clone(), base });
            self.phases = phases;
            self.change = self.cycles;
        }
        let mut weights = self.weights(blend);
        if weights.last() == Some(&1.0) && self.phases.len() > 1 {
            // The blend is over: only the live set is left.
            self.phases.drain(..self.phases.len() - 1);
            weights = vec![1.0];
        }
        let phases = std::mem::take(&mut self.phases);
        let mut qdot = DVector::zeros(n);
        let mut solved = 0;
        let mut refused = None;
        for (phase, w) in phases.iter().zip(&weights) {
            if *w > 0.0 {
                match self.solve_set(&phase.set, &q_v) {
                    Ok(step) => qdot += step * *w,
                    Err(e) => {
                        refused = Some(e);
                        break;
                    }
                }
                solved += 1;
            }
        }
        self.phases = phases;
        if let Some(e) = refused {
            return Err(format!("State {k}: {e}"));
        }

        // Safety: finite, within the velocity limits, q_v within the position limits (the
        // energy bound below may pull q_v further towards q).
        if !qdot.iter().all(|v| v.is_finite()) {
            qdot = DVector::zeros(n);
        }
        for (v, limit) in qdot.iter_mut().zip(&self.velocity) {
            *v = v.clamp(-limit, *limit);
        }
        let dt = self.dt * ticks as f64;
        let mut next = integrate(&q_v, &qdot, dt, &self.limits);
        if let Some(bounded) = self.energy_bound(&set, &next, &state.q) {
            next = bounded;
        }
        let qdot_v: Vec<f64> = if dt > 0.0 { next.iter().zip(&q_v).map(|(a, b)| (a - b) / dt).collect() } else { vec![0.0; n] };

        // Diagnostics for the newest set, with the final q̇_v.
        let qdot_final = DVector::from_column_slice(&qdot_v);
        (self.report, self.report_rows) = set
            .iter()
            .filter_map(|(id, _)| {
                let c = self.tasks.get(id)?.latest.as_ref()?;
                let rows = TaskRows { priority: c.priority, a: c.a.to_dmatrix(), lambda: DVector::from_column_slice(&c.lambda) };
                let residual = (&rows.a * &qdot_final - &rows.lambda).norm();
                let status = TaskStatus {
                    task_id: id.clone(),
                    priority: c.priority,
                    rows: c.a.rows,
                    projected_rank: 0,
                    age_cycles: k.saturating_sub(c.state_seq).min(u32::MAX as u64) as u32,
                    residual,
                    error_norm: c.error_norm,
                };
                Some((status, rows))
            })
            .unzip();
        self.log_task_errors(&set);
        // Forget removed tasks no phase needs any more.
        let needed: Vec<String> = self.phases.iter().flat_map(|p| p.set.iter().map(|(id, _)| id.clone())).collect();
        self.tasks.retain(|id, e| !(e.gone && e.left_at + 1000 < k && !needed.contains(id)));

        self.live = live.clone();
        self.cycles += 1;
        self.q_v = Some(next.clone());
        Ok(Combined { command: Command { seq: k, q_v: next, qdot_v, combiner_id: self.id.clone() }, live, joined, left, phases: solved, missed })
    }

    /// Each live task's contribution in this cycle into the error log, unless it is there
    /// already (it stands in for a later State).
    fn log_task_errors(&mut self, set: &SetKey) {
        let log = &mut self.error_log;
        for (id, _) in set {
            let Some(entry) = self.tasks.get_mut(id) else { continue };
            let Some(c) = &entry.latest else { continue };
            if entry.logged.is_some_and(|seq| c.state_seq <= seq) {
                continue;
            }
            // Looked up once per message; an entry made afresh (the task came back, the
            // hardware started over) finds its id there again.
            let task = *entry.log_index.get_or_insert_with(|| match log.task_ids.iter().position(|t| t == id) {
                Some(i) => i as u32,
                None => {
                    log.task_ids.push(id.clone());
                    (log.task_ids.len() - 1) as u32
                }
            });
            log.entries
                .push(TaskError { task, priority: c.priority, state_seq: c.state_seq, error_norm: c.error_norm });
            entry.logged = Some(c.state_seq);
        }
    }

    /// How many contributions wait in the error log.
    pub fn task_errors_waiting(&self) -> usize {
        self.error_log.entries.len()
    }

    /// The contributions combined since the last call, each once, oldest first, as the
    /// TaskErrors message `seq` (None when there are none); the log starts afresh.
    pub fn take_task_errors(&mut self, seq: u64) -> Option<TaskErrors> {
        if self.error_log.entries.is_empty() {
            return None;
        }
        for entry in self.tasks.values_mut() {
            entry.log_index = None;
        }
        let fresh = TaskErrors { seq: 0, combiner_id: self.id.clone(), task_ids: Vec::new(), entries: Vec::with_capacity(self.error_log.entries.capacity()) };
        let log = std::mem::replace(&mut self.error_log, fresh);
        Some(TaskErrors { seq, ..log })
    }

    /// Diagnostics: the tasks of the latest cycle and the refusals so far (per task and
    /// category for at most a few task ids, the rest folded: [`RefusalCounts`]). Timing fields
    /// (`latency_ns`, `compute_ns`) are left 0 for the node to fill in.
    ///
    /// Each task's `projected_rank` (how many of its directions can act after projection
    /// onto the nullspace of the higher levels, eq. 26) is computed here, at the Status
    /// rate, not in the cycle; joint-limit locking is not taken into account.
    pub fn status(&self, seq: u64) -> Status {
        let mut tasks = self.report.clone();
        // The rows were checked on arrival, so the stack is valid. Were it not, every cycle
        // that solves it is refused and logged (`cycle`), and the ranks here stay 0.
        if let Ok(ranks) = projected_ranks(self.dof(), &self.report_rows, HierarchyOptions::default().tolerance) {
            for (task, rank) in tasks.iter_mut().zip(ranks) {
                task.projected_rank = u32::try_from(rank).unwrap_or(u32::MAX);
            }
        }
        Status {
            seq,
            cycles: self.cycles,
            latency_ns: 0,
            compute_ns: 0,
            deadline_misses: self.deadline_misses,
            tasks,
            rejected_total: self.refusals.total(),
            rejected: self.refusals.rejections(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use strata_schemas::{Matrix, Pose};

    /// A stack the checks on arrival would have refused, put in by hand: the cycle is
    /// refused with the task and the reason, not answered with a zero velocity.
    #[test]
    fn a_stack_that_cannot_be_combined_refuses_the_cycle() {
        let limits = vec![JointLimits { lower: -1.0, upper: 1.0, velocity: 1.0, effort: 1.0 }; 2];
        let mut c = Combiner::new(limits, 0.01, Config { blend_s: 0.0, ..Config::default() });
        let bad = Contribution {
            task_id: "bad".into(),
            priority: 0,
            state_seq: 0,
            a: Matrix { rows: 1, cols: 2, data: vec![1.0, 0.0] },
            lambda: vec![0.5],
            error_norm: 0.0,
        };
        c.tasks.insert("bad".into(), Entry { latest: Some(bad), ..Entry::default() });
        let state = State {
            seq: 0,
            time: 0.0,
            command_seq: State::NO_COMMAND,
            q: vec![0.0; 2],
            qdot: vec![0.0; 2],
            q_v: vec![0.0; 2],
            tau_measured: vec![0.0; 2],
            wrench: [0.0; 6],
            tool_pose: Pose::IDENTITY,
            tool_pose_virtual: Pose::IDENTITY,
            jacobian: Matrix::zeros(6, 2),
            jacobian_virtual: Matrix::zeros(6, 2),
            flags: 0,
            sent_ns: 0,
        };
        let err = c.cycle(&state).unwrap_err();
        assert!(err.starts_with("State 0: task bad: priority 0"), "{err}");
        assert_eq!(c.status(0).cycles, 0, "a refused cycle is not counted as combined");
    }
}
