//! What the launcher sees of the bus ([`crate::observe`]): the progress line's time,
//! cycles, tasks and contact force; the States (run length, settling, refused commands);
//! the combiner's Status; the tasks' error norms (its TaskErrors); the force statistics;
//! whether the hardware applies the Commands it is sent ([`Applying`]). The bus callback
//! only forwards into [`Monitor`], whose methods do the arithmetic.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use strata_bus::{Bus, BusError, Role, Subscription};
use strata_schemas::{State, Status, TaskErrors, Truth};

/// The contact force along base x of a Truth: the sum over the scene's objects of the
/// force on each (the `force_*` metrics, the progress line, first contact).
pub fn contact_force_x(t: &Truth) -> f64 {
    t.contacts.iter().map(|c| c.force[0]).sum()
}

/// The contact force along base x over the measured window (after settling, up to the
/// end of the run).
#[derive(Debug, Default, Clone, PartialEq)]
pub struct ForceStats {
    /// Σ (f − σ_d)² (only when the set has a force target).
    pub sq: f64,
    pub sum: f64,
    pub n: u64,
    /// Samples with f > 0.
    pub positive: u64,
    pub min: f64,
    pub max: f64,
}

impl ForceStats {
    /// One sample `f`, against `target` if the set has one.
    pub fn add(&mut self, f: f64, target: Option<f64>) {
        if let Some(target) = target {
            self.sq += (f - target) * (f - target);
        }
        self.sum += f;
        self.n += 1;
        if f > 0.0 {
            self.positive += 1;
        }
        if self.n == 1 {
            (self.min, self.max) = (f, f);
        }
        self.min = self.min.min(f);
        self.max = self.max.max(f);
    }
}

/// Whether the hardware applies the Commands it is sent. A hardware that refuses every
/// Command never ends the run by itself (in lockstep it waits for an acceptable one, in
/// realtime it holds), so the launcher ends it ([`Applying::refused_for`]).
///
/// A Command counts as applied when a State names a newer `command_seq` than the one
/// before. The clock starts at the first Command after the last one applied, never
/// before the combiner sends anything: a set whose tasks take seconds to come up, or
/// whose combiner waits for the Model, is not refusing anything. It starts again after a
/// pause of [`Applying::SENDING`] without Commands (a combiner waiting for a task, a
/// machine that stalled): only Commands that keep coming and keep being refused count.
#[derive(Debug, Default, Clone)]
pub struct Applying {
    /// `command_seq` of the newest State.
    command_seq: Option<u64>,
    /// When the first Command since the last one applied arrived.
    unapplied_since: Option<Instant>,
    /// When the newest Command arrived.
    last_command: Option<Instant>,
}

impl Applying {
    /// Commands still count as being sent this long after the newest one (a lockstep
    /// combiner repeats its answer to every republished State, every 50 ms).
    pub const SENDING: Duration = Duration::from_secs(1);

    pub fn on_state(&mut self, command_seq: u64) {
        if self.command_seq != Some(command_seq) {
            self.command_seq = Some(command_seq);
            self.unapplied_since = None;
        }
    }

    pub fn on_command(&mut self, now: Instant) {
        let paused = self.last_command.is_none_or(|l| now.saturating_duration_since(l) >= Self::SENDING);
        if paused {
            self.unapplied_since = Some(now);
        } else {
            self.unapplied_since.get_or_insert(now);
        }
        self.last_command = Some(now);
    }

    /// How long Commands have been arriving without one applied, at `now`; `None` while
    /// the hardware applies them or nothing is being sent.
    pub fn refused_for(&self, now: Instant) -> Option<Duration> {
        let since = self.unapplied_since?;
        let sending = self.last_command.is_some_and(|l| now.saturating_duration_since(l) < Self::SENDING);
        sending.then(|| now.saturating_duration_since(since))
    }
}

/// Per task: its priority and the error norm of every contribution combined, by the seq of
/// the State it answers.
pub type ErrorsByTask = BTreeMap<String, (u32, BTreeMap<u64, f64>)>;

/// One TaskErrors entry of task `id` into `errors`: its priority now, its error norm at
/// its State seq.
pub fn add_task_error(errors: &mut ErrorsByTask, id: &str, e: &strata_schemas::TaskError) {
    let by_seq = errors.entry(id.to_owned()).or_insert((e.priority, BTreeMap::new()));
    by_seq.0 = e.priority;
    by_seq.1.insert(e.state_seq, e.error_norm);
}

/// What the launcher saw of the bus.
#[derive(Debug, Default)]
pub struct Monitor {
    /// Run length (simulated s) and settling time; the force target of the set.
    duration: f64,
    settle: f64,
    force_target: Option<f64>,
    pub time: f64,
    pub states: u64,
    pub hardware_rejected: u64,
    pub status: Option<Status>,
    pub alive: BTreeSet<String>,
    /// Every task id that ever held a liveliness token (the combiner combines no other).
    pub ever_alive: BTreeSet<String>,
    /// Contact force along base x of the newest Truth (the progress line).
    pub contact_force_x: f64,
    /// Contact force along base x of the last Truth at or before the duration: the run's
    /// end (metrics.json `final_contact_force_n`), whenever the set is stopped after it.
    pub end_contact_force_x: f64,
    pub force: ForceStats,
    /// seq of the first State at or past the end / the settling time.
    pub end_seq: Option<u64>,
    pub settle_seq: Option<u64>,
    /// States with time ≤ duration.
    pub ticks: u64,
    /// The combiner's TaskErrors, by task.
    pub errors: ErrorsByTask,
    /// Tasks the newest Status lists with no freedom (rank after projection 0).
    pub without_freedom: BTreeSet<String>,
    /// Warnings not yet printed: a task that joined (or came to be) with no freedom.
    pub warnings: Vec<String>,
    /// Whether the hardware applies the Commands it is sent.
    pub applying: Applying,
    /// Newest State and Truth seq seen (a repeated seq is counted once).
    last_state_seq: Option<u64>,
    last_truth_seq: Option<u64>,
    /// The counter of the newest TaskErrors.
    last_task_errors_seq: Option<u64>,
}

impl Monitor {
    /// For a run of `duration` s whose metrics start at `settle` s; `force_target`: σ_d
    /// of the set's force task along base x, if any.
    pub fn new(duration: f64, settle: f64, force_target: Option<f64>) -> Monitor {
        Monitor { duration, settle, force_target, ..Default::default() }
    }

    pub fn on_state(&mut self, st: &State) {
        self.applying.on_state(st.command_seq);
        self.time = self.time.max(st.time);
        self.states += 1;
        if self.last_state_seq.is_some_and(|s| st.seq <= s) {
            return;
        }
        self.last_state_seq = Some(st.seq);
        if st.time <= self.duration + 1e-9 {
            self.ticks += 1;
        }
        if self.end_seq.is_none() && st.time >= self.duration - 1e-9 {
            self.end_seq = Some(st.seq);
        }
        if self.settle_seq.is_none() && st.time >= self.settle - 1e-9 {
            self.settle_seq = Some(st.seq);
        }
        if st.flags & State::COMMAND_REJECTED != 0 {
            self.hardware_rejected += 1;
        }
    }

    /// A Status: the newest one, and a warning for every task that has just come to have
    /// no freedom at all (eq. 26 leaves it nothing: it has no effect).
    pub fn on_status(&mut self, st: Status) {
        let mut without = BTreeSet::new();
        for t in &st.tasks {
            if let Some(w) = crate::control::no_freedom_warning(t) {
                if !self.without_freedom.contains(&t.task_id) {
                    self.warnings.push(w);
                }
                without.insert(t.task_id.clone());
            }
        }
        self.without_freedom = without;
        self.status = Some(st);
    }

    pub fn on_truth(&mut self, t: &Truth) {
        let f = contact_force_x(t);
        if self.last_truth_seq.is_some_and(|s| t.seq <= s) {
            return;
        }
        self.last_truth_seq = Some(t.seq);
        self.contact_force_x = f;
        if t.time <= self.duration + 1e-9 {
            self.end_contact_force_x = f;
        }
        if t.time >= self.settle && t.time <= self.duration + 1e-9 {
            self.force.add(f, self.force_target);
        }
    }

    /// A Command arrived at `now` (wall time).
    pub fn on_command(&mut self, now: Instant) {
        self.applying.on_command(now);
    }

    /// A TaskErrors (the set's combiner's): each entry's error norm under its task and
    /// State seq; gives back the entries kept, for the series. A gap in its counter (a
    /// realtime report dropped on a congested link) is said once per gap.
    pub fn on_task_errors(&mut self, t: &TaskErrors) -> TaskErrors {
        if let Some(last) = self.last_task_errors_seq.filter(|last| t.seq > last + 1) {
            self.warnings
                .push(format!("the combiner's TaskErrors {}..{} were lost: metrics.json and the plots lack those tasks' errors", last + 1, t.seq - 1));
        }
        self.last_task_errors_seq = Some(self.last_task_errors_seq.map_or(t.seq, |last| last.max(t.seq)));
        let mut kept = TaskErrors { entries: Vec::with_capacity(t.entries.len()), ..t.clone() };
        for e in &t.entries {
            let Some(id) = t.task_ids.get(e.task as usize) else { continue };
            // Ids that never held a token take no part (a stray or hostile publisher): kept
            // only while few, so that made-up ids cannot grow the launcher.
            if !self.ever_alive.contains(id) && !self.errors.contains_key(id) && self.errors.len() >= MAX_UNTOKENED {
                continue;
            }
            add_task_error(&mut self.errors, id, e);
            kept.entries.push(*e);
        }
        kept
    }

    /// The newest State seq any task's combined error is known for.
    pub fn newest_error_seq(&self) -> Option<u64> {
        self.errors.values().filter_map(|(_, by_seq)| by_seq.last_key_value().map(|(seq, _)| *seq)).max()
    }

    pub fn on_alive(&mut self, id: String, alive: bool) {
        if alive {
            self.ever_alive.insert(id.clone());
            self.alive.insert(id);
        } else {
            self.alive.remove(&id);
        }
    }

    /// (cycles, deadline misses) of the newest Status.
    pub fn cycles(&self) -> (u64, u64) {
        self.status.as_ref().map(|s| (s.cycles, s.deadline_misses)).unwrap_or((0, 0))
    }

    /// The progress line.
    pub fn progress_line(&self) -> String {
        let (cycles, misses) = self.cycles();
        let mut line = format!(
            "t {:6.2}/{:.2} s  cycles {cycles}  tasks {}  deadline misses {misses}  contact {:6.2} N",
            self.time.min(self.duration),
            self.duration,
            self.alive.len(),
            self.contact_force_x
        );
        if !self.without_freedom.is_empty() {
            line += &format!("  no freedom: {}", self.without_freedom.iter().cloned().collect::<Vec<_>>().join(", "));
        }
        line
    }
}

/// How many task ids' errors are kept before one is seen holding a token.
const MAX_UNTOKENED: usize = 64;

/// Watches the tasks' liveliness for `monitor` (its samples come through
/// [`crate::observe`]).
pub fn watch_tasks(bus: &Bus, monitor: &Arc<Mutex<Monitor>>) -> Result<Subscription, BusError> {
    let m = monitor.clone();
    bus.watch_alive(Some(Role::Task), move |l| m.lock().unwrap().on_alive(l.id, l.alive))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Isometry3 as Isometry;
    use strata_schemas::{ContactTruth, Pose};

    fn truth(seq: u64, time: f64, forces: &[f64]) -> Truth {
        Truth {
            seq,
            time,
            tool_pose: Pose::from_isometry(&Isometry::identity()),
            contacts: forces
                .iter()
                .map(|f| ContactTruth { object: "o".into(), force: [*f, 9.0, 9.0], torque: [0.0; 3] })
                .collect(),
            objects: vec![],
        }
    }

    fn status(tasks: &[(&str, u32, u32)]) -> Status {
        let tasks = tasks
            .iter()
            .map(|&(id, rows, projected_rank)| strata_schemas::TaskStatus {
                task_id: id.into(),
                priority: 4,
                rows,
                projected_rank,
                age_cycles: 0,
                residual: 0.0,
                error_norm: 0.0,
            })
            .collect();
        Status { seq: 0, cycles: 0, latency_ns: 0, compute_ns: 0, deadline_misses: 0, tasks, rejected_total: 0, rejected: vec![] }
    }

    /// A task with no freedom is warned about once when it joins (or comes to have none),
    /// and named in the progress line while it has none.
    #[test]
    fn a_task_without_freedom_is_warned_about_once_and_shown_while_it_lasts() {
        let mut m = Monitor::new(1.0, 0.5, None);
        m.on_status(status(&[("joints", 7, 7)]));
        assert!(m.warnings.is_empty() && m.without_freedom.is_empty());
        m.on_status(status(&[("joints", 7, 7), ("weak", 1, 0)]));
        m.on_status(status(&[("joints", 7, 7), ("weak", 1, 0)]));
        assert_eq!(m.warnings.len(), 1, "{:?}", m.warnings);
        assert!(m.warnings[0].contains("task weak") && m.warnings[0].contains("no effect"), "{}", m.warnings[0]);
        assert!(m.progress_line().ends_with("no freedom: weak"), "{}", m.progress_line());
        m.on_status(status(&[("joints", 7, 7), ("weak", 1, 1)]));
        assert!(m.without_freedom.is_empty() && !m.progress_line().contains("no freedom"));
        m.on_status(status(&[("weak", 1, 0)]));
        assert_eq!(m.warnings.len(), 2, "no freedom again: warned again");
    }

    /// The clock of refused Commands runs only while Commands arrive and no State names a
    /// newer one as applied: not during a startup without Commands, not in a healthy run.
    #[test]
    fn refusals_are_timed_from_the_first_command_not_applied() {
        let t0 = Instant::now();
        let at = |ms: u64| t0 + Duration::from_millis(ms);
        let mut a = Applying::default();
        // Startup: States without a Command applied, and no Command for a long time.
        for ms in (0..10_000).step_by(100) {
            a.on_state(State::NO_COMMAND);
            assert_eq!(a.refused_for(at(ms)), None);
        }
        // The first Commands are applied at once (realtime: the next State names one).
        for k in 0..50u64 {
            a.on_command(at(10_000 + 2 * k));
            a.on_state(k);
            assert_eq!(a.refused_for(at(10_001 + 2 * k)), None);
        }
        // Then every Command is refused: the State keeps naming Command 49.
        for ms in (10_200..13_000).step_by(50) {
            a.on_command(at(ms));
            a.on_state(49);
        }
        assert_eq!(a.refused_for(at(13_000)), Some(Duration::from_millis(2_800)));
        // The combiner stops sending: nothing is being refused any more.
        assert_eq!(a.refused_for(at(14_000)), None);
        // It sends again after the pause: the clock starts anew.
        a.on_command(at(14_100));
        assert_eq!(a.refused_for(at(14_100)), Some(Duration::ZERO));
        // One applied Command stops it.
        a.on_state(50);
        assert_eq!(a.refused_for(at(14_200)), None);
    }

    #[test]
    fn the_contact_force_sums_x_over_the_objects() {
        assert_eq!(contact_force_x(&truth(0, 0.0, &[1.5, -0.5, 2.0])), 3.0);
        assert_eq!(contact_force_x(&truth(0, 0.0, &[])), 0.0);
    }

    /// Force statistics count Truths from settle_s to the end, each seq once.
    #[test]
    fn force_statistics_over_the_settled_window() {
        let mut m = Monitor::new(1.0, 0.5, Some(8.0));
        for (seq, time, f) in [(0, 0.2, 100.0), (1, 0.5, 6.0), (2, 0.75, 10.0), (2, 0.75, 50.0), (3, 1.0, -1.0), (4, 1.2, 70.0)] {
            m.on_truth(&truth(seq, time, &[f]));
        }
        let s = &m.force;
        assert_eq!((s.n, s.positive, s.min, s.max), (3, 2, -1.0, 10.0));
        assert_eq!(s.sum, 15.0);
        assert_eq!(s.sq, 4.0 + 4.0 + 81.0);
        assert_eq!(m.contact_force_x, 70.0, "the newest Truth, also after the end");
        assert_eq!(m.end_contact_force_x, -1.0, "the run's end: the last Truth at or before the duration");
    }

    #[test]
    fn states_mark_settling_the_end_and_refused_commands() {
        use strata_schemas::Matrix;
        let st = |seq: u64, time: f64, flags: u32| State {
            seq,
            time,
            command_seq: 0,
            q: vec![],
            qdot: vec![],
            q_v: vec![],
            tau_measured: vec![],
            wrench: [0.0; 6],
            tool_pose: Pose::from_isometry(&Isometry::identity()),
            tool_pose_virtual: Pose::from_isometry(&Isometry::identity()),
            jacobian: Matrix { rows: 0, cols: 0, data: vec![] },
            jacobian_virtual: Matrix { rows: 0, cols: 0, data: vec![] },
            flags,
            sent_ns: 0,
        };
        let mut m = Monitor::new(1.0, 0.5, None);
        for (seq, time, flags) in [(1, 0.25, 0), (2, 0.5, State::COMMAND_REJECTED), (2, 0.5, 0), (3, 1.0, 0), (4, 1.25, 0)] {
            m.on_state(&st(seq, time, flags));
        }
        assert_eq!((m.states, m.ticks, m.settle_seq, m.end_seq, m.hardware_rejected), (5, 3, Some(2), Some(3), 1));
        assert_eq!(m.time, 1.25);
        assert!(m.progress_line().starts_with("t   1.00/1.00 s  cycles 0  tasks 0"), "{}", m.progress_line());
    }

    /// TaskErrors: every entry of a token-holding task is kept; made-up ids are kept only
    /// while few, and what is dropped does not reach the series either; a gap in the
    /// counter is said once.
    #[test]
    fn task_errors_keep_the_tasks_errors_bound_made_up_ids_and_say_when_some_were_lost() {
        use strata_schemas::{TaskError, TaskErrors};
        let mut m = Monitor::new(1.0, 0.5, None);
        m.on_alive("wipe".into(), true);
        let message = |seq: u64, ids: Vec<String>| {
            let entries = (0..ids.len() as u32)
                .map(|task| TaskError { task, priority: 1, state_seq: seq, error_norm: seq as f64 })
                .collect();
            TaskErrors { seq, combiner_id: "main".into(), task_ids: ids, entries }
        };
        let made_up: Vec<String> = (0..100).map(|i| format!("ghost{i}")).collect();
        let kept = m.on_task_errors(&message(0, made_up));
        assert_eq!((m.errors.len(), kept.entries.len()), (MAX_UNTOKENED, MAX_UNTOKENED), "made-up ids bounded");
        let kept = m.on_task_errors(&message(1, vec!["wipe".into(), "ghost99".into()]));
        assert_eq!(kept.entries.len(), 1, "the task with a token is kept, a further made-up id is not");
        assert_eq!(m.errors["wipe"].1, BTreeMap::from([(1, 1.0)]));
        assert!(m.warnings.is_empty(), "{:?}", m.warnings);
        m.on_task_errors(&message(4, vec!["wipe".into()]));
        assert_eq!(m.warnings, ["the combiner's TaskErrors 2..3 were lost: metrics.json and the plots lack those tasks' errors"]);
        assert_eq!(m.newest_error_seq(), Some(4));
    }
}
