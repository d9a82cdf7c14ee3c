//! `strata task --config FILE [--id ID]`: one subtask as its own process.
//!
//! Startup: parse the file (syntax errors exit 2 before touching the network), query the
//! hardware's Model (URDF, tool link, stiffness K), resolve and check the spec against it
//! (exit 2 on a bad spec), declare `strata/{robot}/alive/task/{id}`, subscribe to State
//! (and to `strata/{robot}/constraint/{estimator}` for `from_constraint`).
//!
//! Every State: A, λ and σ̃ from strata-core for the task's own frame, from q, q̇ and q_v
//! in the State (measured wrench and torques for `feedback = "measured"`), at
//! t = State.time − time of the first State seen; published as a Contribution stamped with
//! the State's seq. The answer is computed in the zenoh callback that received the State
//! ([`strata_runtime::NodeShell`]: a thread hop costs a context switch per cycle, and
//! those, not the math, are most of a task's CPU); a repeated State is answered again,
//! computed anew from the task's current inputs (see `Responder::answer`), and so is an
//! older one (the hardware started over).
//!
//! Under overload the task answers the newest State, not a burst of old ones: when the
//! process was descheduled and States queued up, those a newer State had overtaken on
//! arrival are skipped ([`strata_runtime::BacklogFilter`], from `State.sent_ns`; never
//! with `--lockstep`). The first skip is logged, then at most a summary a second, and the
//! stop line gives the count.
//!
//! `from_constraint` (Table VI): σ_d = magnitude·d with d from the newest Constraint whose
//! seq (the State it answers) is at most the State's seq, turned from the world into the
//! robot base frame with the Model's base pose. With `--lockstep` the task answers State k
//! only with the Constraint answering State k, waiting for it (deterministic runs). The
//! fallback is σ_d = 0 (no force): while no Constraint has arrived, when the newest is more
//! than `--constraint-max-age` cycles old, when the estimator's liveliness token is gone
//! (it died), or, in lockstep, when the Constraint of a State does not come within
//! `--constraint-wait` seconds (it hangs). It returns to the estimate as soon as one
//! arrives again.

use crate::config::{self, TaskConfig};
use std::fmt;
use std::path::PathBuf;
use std::time::{Duration, Instant};
use strata_bus::Role;
use strata_core::{Base, Feedback, RobotModel, RobotState, Task, TaskSpec};
use strata_runtime::{stop_flag, Backlog, BacklogFilter, BusArgs, Exit, NodeShell, RateLimitedLog};
use strata_schemas::{Constraint, Contribution, Matrix, Model, State};

/// Options of `strata task`.
#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    pub bus: BusArgs,
    /// The task config file (TOML; see deploy/tasks/). Repeatable: with several, the tasks
    /// run co-located in this one process, each still its own task on the bus (its own
    /// key, liveliness token and State subscription), sharing one zenoh session — or, with
    /// `--certs`, each with its own session and certificate.
    #[arg(long, value_name = "FILE", required = true)]
    pub config: Vec<PathBuf>,
    /// Overrides the file's id (the key strata/{robot}/tasks/{id}); one `--config` only.
    #[arg(long)]
    pub id: Option<String>,
    /// How long to wait for the hardware's Model (s).
    #[arg(long, default_value_t = 30.0, value_name = "S")]
    pub model_timeout: f64,
    /// Deterministic lockstep run (`strata run --lockstep` sets it): answer every State,
    /// none skipped as a backlog, and, with from_constraint, State k only with the
    /// Constraint of State k, waiting for it.
    #[arg(long)]
    pub lockstep: bool,
    /// With from_constraint: a Constraint more than N cycles older than the State counts
    /// as stale, and the task falls back to σ_d = 0.
    #[arg(long, default_value_t = DEFAULT_CONSTRAINT_MAX_AGE, value_name = "N")]
    pub constraint_max_age: u64,
    /// With from_constraint and --lockstep: how long to wait for the Constraint of a State
    /// before falling back to σ_d = 0 (s; at startup, before the estimator was ever
    /// seen, 30 times as long).
    #[arg(long, default_value_t = DEFAULT_CONSTRAINT_WAIT_S, value_name = "S")]
    pub constraint_wait: f64,
}

/// `--constraint-max-age` unless told otherwise.
pub const DEFAULT_CONSTRAINT_MAX_AGE: u64 = 25;
/// `--constraint-wait` unless told otherwise (s).
pub const DEFAULT_CONSTRAINT_WAIT_S: f64 = 2.0;

/// Where σ_d of a from_constraint task stands.
#[derive(Debug, Clone, PartialEq)]
enum Source {
    /// From the Constraint answering this State seq.
    Estimate(u64),
    /// σ_d = 0, and why.
    Fallback(&'static str),
}

/// The Constraints a from_constraint task has received, and the estimator's liveliness.
struct Constraints {
    from: config::FromConstraint,
    /// Newest last, by seq; a few cycles of history.
    received: std::collections::VecDeque<Constraint>,
    /// None: never seen; then whether its token is present.
    alive: Option<bool>,
    /// In lockstep, the Constraint of a State did not come in time: no more waiting
    /// until one arrives.
    hung: bool,
    max_age: u64,
    /// World to robot base.
    to_base: nalgebra::UnitQuaternion<f64>,
    /// The governed pull, when the task file asks for one.
    governor: Option<crate::pull::PullGovernor>,
}

impl Constraints {
    fn insert(&mut self, c: Constraint) {
        self.hung = false;
        let at = self.received.iter().rposition(|r| r.seq <= c.seq).map_or(0, |i| i + 1);
        if at > 0 && self.received[at - 1].seq == c.seq {
            self.received[at - 1] = c;
        } else {
            self.received.insert(at, c);
        }
        while self.received.len() > 64 {
            self.received.pop_front();
        }
    }

    /// Has the Constraint answering State `seq` (or a later one) arrived?
    fn has(&self, seq: u64) -> bool {
        self.received.back().is_some_and(|c| c.seq >= seq)
    }

    /// The direction d (robot base frame) and the at-end flag of the Constraint for State
    /// `seq`, and where they came from (`None`: σ_d = 0).
    fn direction(&self, seq: u64) -> (Option<(nalgebra::Vector3<f64>, bool)>, Source) {
        if self.alive == Some(false) {
            return (None, Source::Fallback("the estimator is gone"));
        }
        let Some(c) = self.received.iter().rev().find(|c| c.seq <= seq).or(self.received.front()) else {
            return (None, Source::Fallback("no Constraint yet"));
        };
        if seq > c.seq + self.max_age {
            return (None, Source::Fallback("the newest Constraint is stale"));
        }
        (Some((self.to_base * nalgebra::Vector3::from(c.direction), c.at_end())), Source::Estimate(c.seq))
    }

    /// σ_d (full space) for State `seq` with the constant pull `magnitude` (Table VI), and
    /// where it came from.
    fn desired(&self, seq: u64) -> (nalgebra::DVector<f64>, Source) {
        let (d, source) = self.direction(seq);
        (d.map_or_else(|| nalgebra::DVector::zeros(6), |(d, _)| self.from.desired([d.x, d.y, d.z], self.from.magnitude)), source)
    }

    /// σ_d for `state`: with a governed pull ([`crate::pull::PullGovernor`]) its pull for
    /// this State, from the handle's speed along d and the Constraint's at-end flag;
    /// otherwise [`Constraints::desired`].
    fn desired_for(&mut self, state: &State) -> (nalgebra::DVector<f64>, Source) {
        if self.governor.is_none() {
            return self.desired(state.seq);
        }
        let (d, source) = self.direction(state.seq);
        let Some((d, at_end)) = d else {
            // No estimate to pull along: when one comes back the pull starts gently again.
            let settings = *self.governor.as_ref().expect("checked above").settings();
            self.governor = Some(crate::pull::PullGovernor::new(settings));
            return (nalgebra::DVector::zeros(6), source);
        };
        let governor = self.governor.as_mut().expect("checked above");
        let pull = governor.pull(state.seq, state.time, [d.x, d.y, d.z], tool_speed_along(state, &d), at_end);
        (self.from.desired([d.x, d.y, d.z], pull), source)
    }
}

/// The tool's speed along `d` (m/s, both in the robot base frame): the translational rows
/// of J q̇. 0 when the State's Jacobian does not fit its q̇.
fn tool_speed_along(state: &State, d: &nalgebra::Vector3<f64>) -> f64 {
    let (j, n) = (&state.jacobian, state.qdot.len());
    if j.rows != 6 || j.cols as usize != n || j.data.len() != 6 * n {
        return 0.0;
    }
    (0..3).map(|r| d[r] * (0..n).map(|c| j.data[r * n + c] * state.qdot[c]).sum::<f64>()).sum()
}

/// The robot model of a Model message: the chain from its base link to its tool link.
pub fn robot_model(model: &Model) -> Result<RobotModel, Exit> {
    let m = RobotModel::from_urdf_str(&model.urdf, Some(&model.base_link), Some(&model.tool_link))
        .map_err(|e| Exit::Failure(format!("the hardware's URDF: {e}")))?;
    if m.dof() != model.joint_names.len() || m.dof() != model.stiffness.len() {
        return Err(Exit::Failure(format!(
            "the hardware's Model is inconsistent: {} joints in the URDF chain, {} joint names, {} stiffnesses",
            m.dof(),
            model.joint_names.len(),
            model.stiffness.len()
        )));
    }
    Ok(m)
}

/// The joint impedance of the hardware's Model: K and D of eq. 4, one entry per joint.
#[derive(Debug, Clone, PartialEq)]
pub struct Impedance {
    pub stiffness: Vec<f64>,
    pub damping: Vec<f64>,
}

impl Impedance {
    /// K and D of `model`; D must cover every joint when `spec` reads it.
    pub fn of(model: &Model, spec: &TaskSpec) -> Result<Impedance, Exit> {
        let n = model.stiffness.len();
        if spec.kind.feedback() == Some(Feedback::ModelDamped) && (model.damping.len() != n || model.damping.iter().any(|d| !(d.is_finite() && *d >= 0.0))) {
            return Err(Exit::Failure(format!(
                "feedback = \"model_damped\" needs the IFC damping D of all {n} joints, and the hardware's Model gives {:?}",
                model.damping
            )));
        }
        Ok(Impedance { stiffness: model.stiffness.clone(), damping: model.damping.clone() })
    }
}

/// Why a State gets no Contribution.
#[derive(Debug, Clone, PartialEq)]
pub enum StateError {
    /// q, q̇ or q_v does not have one entry per joint of the robot.
    JointCount { seq: u64, q: usize, qdot: usize, q_v: usize, dof: usize },
    /// q, q̇ or q_v holds a NaN or an infinity.
    NonFinite { seq: u64 },
    /// The Contribution computed fails its own check (a non-finite A or λ).
    Unusable { seq: u64, reason: String },
}

impl fmt::Display for StateError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            StateError::JointCount { seq, q, qdot, q_v, dof } => {
                write!(f, "State {seq}: joint vectors of length {q}/{qdot}/{q_v}, the robot has {dof} joints")
            }
            StateError::NonFinite { seq } => write!(f, "State {seq}: a non-finite joint value"),
            StateError::Unusable { seq, reason } => write!(f, "State {seq}: computed an unusable contribution: {reason}"),
        }
    }
}

impl std::error::Error for StateError {}

/// A task's answer to one State, or why it cannot give one.
/// `ifc` holds K and D from the hardware's Model (D is read by `feedback = "model_damped"` only).
pub fn contribution(task: &mut Task, id: &str, model: &RobotModel, ifc: &Impedance, state: &State, t: f64) -> Result<Contribution, StateError> {
    let n = model.dof();
    if state.q.len() != n || state.qdot.len() != n || state.q_v.len() != n {
        return Err(StateError::JointCount { seq: state.seq, q: state.q.len(), qdot: state.qdot.len(), q_v: state.q_v.len(), dof: n });
    }
    let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
    if !finite(&state.q) || !finite(&state.qdot) || !finite(&state.q_v) {
        return Err(StateError::NonFinite { seq: state.seq });
    }
    let torque_ok = state.tau_measured.len() == n;
    let robot = RobotState {
        q: &state.q,
        qdot: &state.qdot,
        q_v: &state.q_v,
        stiffness: &ifc.stiffness,
        damping: &ifc.damping,
        measured_wrench: Some(state.wrench),
        measured_torque: torque_ok.then_some(&state.tau_measured[..]),
    };
    let out = task.evaluate(model, &robot, t);
    let c = Contribution {
        task_id: id.to_owned(),
        priority: task.spec.priority,
        state_seq: state.seq,
        a: Matrix::from_dmatrix(&out.a),
        lambda: out.lambda.iter().copied().collect(),
        error_norm: out.error.norm(),
    };
    c.check().map_err(|e| StateError::Unusable { seq: state.seq, reason: e.to_string() })?;
    Ok(c)
}

/// Everything a task needs to answer a State: the state of its [`NodeShell`], shared by
/// the zenoh callbacks (which answer at once, on zenoh's receiving thread) and the main
/// thread (which only handles the lockstep wait for a Constraint timing out).
struct Responder {
    id: String,
    model: RobotModel,
    ifc: Impedance,
    task: Task,
    publisher: strata_bus::Publisher<Contribution>,
    constraints: Option<Constraints>,
    lockstep: bool,
    constraint_wait: f64,
    source: Option<Source>,
    t0: Option<f64>,
    last_error: Option<StateError>,
    /// The newest State not answered yet (lockstep, waiting for its Constraint).
    pending: Option<Box<State>>,
    waiting_since: Option<Instant>,
    /// Which States queued up while the process was descheduled (realtime only).
    backlog: BacklogFilter,
    /// Skipped States: the first logged, then at most a summary a second.
    skips: RateLimitedLog,
}

impl Responder {
    /// State `s`, which arrived at `arrival_ns` (Unix ns).
    fn state(&mut self, s: State, arrival_ns: u64) -> Result<(), Exit> {
        // A State that a newer one overtook while this process was descheduled is skipped:
        // the newest is answered, not a burst of old ones (never in lockstep).
        if let Backlog::Skip { late_ns } = self.backlog.check(s.sent_ns, arrival_ns) {
            let seq = s.seq;
            self.skips.log(Instant::now(), "", "", || strata_runtime::backlog::skip_line(seq, late_ns));
            return Ok(());
        }
        // Each State is answered as it arrives (zenoh keeps one publisher's samples in
        // order; a lower seq than the last one is a hardware that started over). Only a
        // State still waiting for its Constraint is replaced by a newer one.
        if self.pending.as_ref().is_some_and(|p| s.seq < p.seq) {
            return Ok(());
        }
        self.pending = Some(Box::new(s));
        self.answer()
    }

    fn constraint(&mut self, c: Constraint) -> Result<(), Exit> {
        let cs = self.constraints.as_mut().expect("subscribed only with from_constraint");
        let d = c.direction;
        let norm = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        if !(norm.is_finite() && norm > 1e-9 && c.confidence.is_finite()) {
            eprintln!("strata task {}: refused Constraint {} from {}: direction {d:?} is not usable", self.id, c.seq, c.estimator_id);
            return Ok(());
        }
        let unit = [d[0] / norm, d[1] / norm, d[2] / norm];
        cs.insert(Constraint { direction: unit, ..c });
        self.answer()
    }

    fn estimator_alive(&mut self, alive: bool) -> Result<(), Exit> {
        let cs = self.constraints.as_mut().expect("watched only with from_constraint");
        if cs.alive != Some(alive) {
            eprintln!("strata task {}: estimator '{}' {}", self.id, cs.from.estimator, if alive { "is alive" } else { "is gone" });
        }
        cs.alive = Some(alive);
        self.answer()
    }

    /// Answers the pending State unless, in lockstep, its Constraint is still awaited.
    fn answer(&mut self) -> Result<(), Exit> {
        let Some(seq) = self.pending.as_ref().map(|s| s.seq) else { return Ok(()) };
        if let (Some(cs), true) = (self.constraints.as_mut(), self.lockstep) {
            // Deterministic: State k is answered with the Constraint of State k.
            if !cs.has(seq) && cs.alive != Some(false) && !cs.hung {
                let since = *self.waiting_since.get_or_insert_with(Instant::now);
                let limit = self.constraint_wait * if cs.alive.is_none() { 30.0 } else { 1.0 };
                if since.elapsed().as_secs_f64() < limit {
                    return Ok(());
                }
                eprintln!("strata task {}: no Constraint for State {seq} within {limit} s; σ_d = 0 until one arrives", self.id);
                cs.hung = true;
            }
        }
        self.waiting_since = None;
        let state = self.pending.take().expect("checked above");
        if let Some(cs) = &mut self.constraints {
            let (desired, now) = cs.desired_for(&state);
            let changed = match (&self.source, &now) {
                (Some(Source::Estimate(_)), Source::Estimate(_)) => false,
                (old, new) => old.as_ref() != Some(new),
            };
            if changed {
                match &now {
                    Source::Estimate(c) => {
                        eprintln!("strata task {}: State {}: σ_d from estimator '{}' (Constraint {c})", self.id, state.seq, cs.from.estimator)
                    }
                    Source::Fallback(why) => eprintln!("strata task {}: State {}: σ_d = 0 ({why})", self.id, state.seq),
                }
            }
            self.source = Some(now);
            self.task.spec.desired.base = Base::Constant(desired);
        }
        // A lockstep hardware repeats State(k) while it waits; the task answers every
        // repeat anew from its current inputs, not from a stored answer: the answer is a
        // pure function of the State and the Constraints received, so it is bit-identical
        // (the combiner takes it as a repeat, not as a second publisher) unless a Constraint
        // arrived in between, which a task without `--lockstep` then takes up at once.
        let start = *self.t0.get_or_insert(state.time);
        match contribution(&mut self.task, &self.id, &self.model, &self.ifc, &state, state.time - start) {
            Ok(c) => {
                self.last_error = None;
                self.publisher.put(&c).map_err(Exit::from)
            }
            Err(e) => {
                if self.last_error.as_ref() != Some(&e) {
                    eprintln!("strata task {}: {e}", self.id);
                }
                self.last_error = Some(e);
                Ok(())
            }
        }
    }
}

/// Runs the task, or the co-located tasks, until SIGINT/SIGTERM. Every file is read
/// before the network is touched (a syntax error exits 2 naming its file).
pub fn run(args: Args) -> Result<(), Exit> {
    run_with(args, None)
}

/// Another node of this process beside its tasks (the combiner of `strata combiner
/// --task`), started with them on a thread of its own and stopped with them: given the
/// tasks' shared session, or None when each opens its own (`--certs`).
pub type Beside = Box<dyn FnOnce(Option<strata_bus::Bus>, std::sync::Arc<std::sync::atomic::AtomicBool>) -> Result<(), Exit> + Send>;

/// [`run`], with `beside` in the same process: the tasks then run as co-located tasks do,
/// one as well as several.
pub fn run_with(args: Args, beside: Option<Beside>) -> Result<(), Exit> {
    let raws = args.config.iter().map(|path| config::read(path)).collect::<Result<Vec<_>, _>>()?;
    if let Some(id) = &args.id {
        strata_bus::keys::check_id(id).map_err(|e| Exit::Input(format!("--id: {e}")))?;
        if raws.len() > 1 {
            return Err(Exit::Input(format!("--id names one task, and {} --config files were given: co-located tasks keep their files' ids", raws.len())));
        }
    }
    let ids: Vec<String> = raws.iter().map(|raw| args.id.clone().unwrap_or_else(|| raw.id.clone())).collect();
    for (i, id) in ids.iter().enumerate() {
        if let Some(j) = ids[..i].iter().position(|other| other == id) {
            return Err(Exit::Input(format!(
                "{} and {}: both are task '{id}'; tasks co-located in one process need distinct ids",
                args.config[j].display(),
                args.config[i].display()
            )));
        }
    }
    let stop = stop_flag()?;
    let options = TaskOptions::of(&args);
    if raws.len() == 1 && beside.is_none() {
        let (raw, id) = (raws.into_iter().next().expect("one"), ids.into_iter().next().expect("one"));
        let bus = args.bus.open_as(&strata_security::Identity::Task(id.clone()))?;
        return run_task(bus, Session::Own, raw, &id, options, stop);
    }
    run_colocated(&args, raws, ids, options, stop, beside)
}

/// The options of `strata task` every co-located task shares.
#[derive(Debug, Clone, Copy)]
struct TaskOptions {
    model_timeout: f64,
    lockstep: bool,
    constraint_max_age: u64,
    constraint_wait: f64,
}

impl TaskOptions {
    fn of(args: &Args) -> TaskOptions {
        TaskOptions {
            model_timeout: args.model_timeout,
            lockstep: args.lockstep,
            constraint_max_age: args.constraint_max_age,
            constraint_wait: args.constraint_wait,
        }
    }
}

/// Whether a task's session is its own (closed when the task ends) or shared with the
/// other tasks of the process.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Session {
    Own,
    Shared,
}

/// Several tasks in this process, one thread each (its timed work: a lockstep wait for a
/// Constraint, the skip summaries; the answers come on zenoh's threads). In the clear
/// they share one zenoh session: one link to each peer, one State received for all of
/// them, each still its own publisher, subscriber and liveliness token, so the combiner
/// and outside tools see the same tasks as from separate processes. With `--certs` each
/// opens its own session and presents its own certificate (task/<id>), so that the
/// access control still binds each task to its own key. When one task fails the others
/// are stopped, cleanly, and the process exits with the first failure.
fn run_colocated(
    args: &Args,
    raws: Vec<config::RawConfig>,
    ids: Vec<String>,
    options: TaskOptions,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    beside: Option<Beside>,
) -> Result<(), Exit> {
    let secure = args.bus.security.certs.is_some();
    let shared = if secure { None } else { Some(args.bus.open_as(&strata_security::Identity::Task(ids[0].clone()))?) };
    eprintln!(
        "strata task: {} task{} co-located in this process ({}), {}",
        ids.len(),
        if ids.len() == 1 { "" } else { "s" },
        ids.join(", "),
        if secure { "each with its own session and certificate" } else { "sharing one zenoh session" }
    );
    let mut threads: Vec<(String, std::thread::JoinHandle<Result<(), Exit>>)> = Vec::new();
    if let Some(beside) = beside {
        let bus = shared.clone();
        threads.push(spawn_node("beside-tasks", &stop, move |stop| beside(bus, stop))?);
    }
    for (raw, id) in raws.into_iter().zip(ids) {
        let (bus, session) = match &shared {
            Some(bus) => (bus.clone(), Session::Shared),
            None => match args.bus.open_as(&strata_security::Identity::Task(id.clone())) {
                Ok(bus) => (bus, Session::Own),
                Err(e) => {
                    stop.store(true, std::sync::atomic::Ordering::SeqCst);
                    threads.into_iter().for_each(|(_, t)| drop(t.join()));
                    return Err(e);
                }
            },
        };
        let name = format!("task-{id}");
        threads.push(spawn_node(&name, &stop, move |stop| run_task(bus, session, raw, &id, options, stop))?);
    }
    let mut first = Ok(());
    for (name, t) in threads {
        let result = t.join().unwrap_or_else(|_| Err(Exit::Failure(format!("the thread {name} panicked"))));
        if first.is_ok() {
            first = result;
        }
    }
    if let Some(bus) = shared {
        if let Err(e) = bus.close() {
            eprintln!("strata task: closing the session: {e}");
        }
    }
    first
}

/// Runs `node` on a thread of its own named `name`. One that fails or panics ends the
/// process: `stop` is set, so the others stop cleanly first (a panicking one would
/// otherwise leave them, and their tokens, running).
fn spawn_node(
    name: &str,
    stop: &std::sync::Arc<std::sync::atomic::AtomicBool>,
    node: impl FnOnce(std::sync::Arc<std::sync::atomic::AtomicBool>) -> Result<(), Exit> + Send + 'static,
) -> Result<(String, std::thread::JoinHandle<Result<(), Exit>>), Exit> {
    /// Sets the flag as it is dropped by a panic.
    struct StopOnPanic(std::sync::Arc<std::sync::atomic::AtomicBool>);
    impl Drop for StopOnPanic {
        fn drop(&mut self) {
            if std::thread::panicking() {
                self.0.store(true, std::sync::atomic::Ordering::SeqCst);
            }
        }
    }
    let stop = stop.clone();
    let thread = std::thread::Builder::new().name(name.to_owned()).spawn(move || {
        let _guard = StopOnPanic(stop.clone());
        let result = node(stop.clone());
        if result.is_err() {
            stop.store(true, std::sync::atomic::Ordering::SeqCst);
        }
        result
    });
    Ok((name.to_owned(), thread.map_err(|e| Exit::Failure(format!("cannot start a thread: {e}")))?))
}

/// Runs one task on `bus` until `stop`: its Model, its spec, its inputs and token, then
/// the answers (see the module docs).
fn run_task(
    bus: strata_bus::Bus,
    session: Session,
    raw: config::RawConfig,
    id: &str,
    options: TaskOptions,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
) -> Result<(), Exit> {
    let who = format!("strata task {id}");
    let model_msg = strata_runtime::wait_for_model_as(&bus, &who, options.model_timeout, &stop)?;
    let model = robot_model(&model_msg)?;
    let TaskConfig { id, spec, from_constraint } = raw.resolve(&model, Some(&model_msg.tool_link), Some(id))?;
    let ifc = Impedance::of(&model_msg, &spec)?;
    let to_base = model_msg.base_pose.rotation().inverse();
    let constraints = from_constraint.clone().map(|from| Constraints {
        governor: from.pull.map(crate::pull::PullGovernor::new),
        from,
        received: Default::default(),
        alive: None,
        hung: false,
        max_age: options.constraint_max_age,
        to_base,
    });
    eprintln!("strata task {id}: priority {}, {} rows, publishing on {}", spec.priority, spec.subspace.rows(), bus.keys().task(&id));
    let responder = Responder {
        id: id.clone(),
        model,
        ifc,
        task: Task::new(spec),
        publisher: bus.publisher_for::<Contribution>(&bus.keys().task(&id), options.lockstep)?,
        constraints,
        lockstep: options.lockstep,
        constraint_wait: options.constraint_wait,
        source: None,
        t0: None,
        last_error: None,
        pending: None,
        waiting_since: None,
        backlog: BacklogFilter::for_rate(model_msg.rate_hz, options.lockstep),
        skips: RateLimitedLog::new(&format!("strata task {id}"), "States skipped as a backlog"),
    };
    let mut shell = match session {
        Session::Own => NodeShell::new(bus, stop, responder),
        Session::Shared => NodeShell::sharing(bus, stop, responder),
    };
    if let Some(fc) = &from_constraint {
        let key = shell.keys().constraint(&fc.estimator);
        shell.subscribe::<Constraint, _>(&key, |r, m| match m.message {
            Ok(c) => r.constraint(c),
            Err(e) => {
                eprintln!("strata task: a Constraint payload does not decode: {e}");
                Ok(())
            }
        })?;
        let estimator = fc.estimator.clone();
        shell.watch_alive(Some(Role::Estimator), move |r, l| if l.id == estimator { r.estimator_alive(l.alive) } else { Ok(()) })?;
    }
    // The token before the first answer (schemas/README.md §9): a task the combiner knows
    // from its token is one it waits for.
    shell.declare_alive(Role::Task, &id)?;
    let key = shell.keys().state();
    shell.subscribe::<State, _>(&key, |r, m| match m.message {
        Ok(s) => r.state(s, strata_bus::unix_time_ns()),
        Err(e) => {
            eprintln!("strata task: a State payload does not decode: {e}");
            Ok(())
        }
    })?;

    let mut r = shell.run_until_stopped(|r| {
        // A lockstep wait for a Constraint that never comes ends here.
        r.answer()?;
        r.skips.flush(Instant::now());
        Ok(Instant::now() + Duration::from_millis(if r.pending.is_some() { 5 } else { 100 }))
    })?;
    r.skips.finish(Instant::now());
    eprintln!("strata task {id}: stopped; {} States skipped as a backlog", r.backlog.skipped());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use strata_schemas::ConstraintKind;

    fn constraint(seq: u64, d: [f64; 3]) -> Constraint {
        Constraint {
            seq,
            estimator_id: "door".into(),
            kind: ConstraintKind::Prismatic,
            direction: d,
            confidence: 0.5,
            axis_point: [0.0; 3],
            axis_direction: [0.0; 3],
            radius: 0.0,
            flags: 0,
        }
    }

    fn inputs() -> Constraints {
        Constraints {
            from: config::FromConstraint { estimator: "door".into(), magnitude: 10.0, pull: None },
            received: Default::default(),
            alive: None,
            hung: false,
            max_age: 5,
            to_base: nalgebra::UnitQuaternion::identity(),
            governor: None,
        }
    }

    #[test]
    fn sigma_d_comes_from_the_constraint_of_the_state_and_falls_back_to_zero() {
        let mut c = inputs();
        let (d, s) = c.desired(0);
        assert_eq!(s, Source::Fallback("no Constraint yet"));
        assert_eq!(d, nalgebra::DVector::zeros(6));
        c.alive = Some(true);
        c.insert(constraint(10, [-1.0, 0.0, 0.0]));
        c.insert(constraint(12, [0.0, 1.0, 0.0]));
        c.insert(constraint(11, [0.0, 0.0, 1.0])); // late: sorted in
        assert!(c.has(12) && !c.has(13));
        // State 11 takes the Constraint of State 11, not the newer one.
        let (d, s) = c.desired(11);
        assert_eq!(s, Source::Estimate(11));
        assert_eq!(d.as_slice(), &[0.0, 0.0, 10.0, 0.0, 0.0, 0.0]);
        assert_eq!(c.desired(15).1, Source::Estimate(12));
        // More than max_age cycles old: stale.
        assert_eq!(c.desired(18).1, Source::Fallback("the newest Constraint is stale"));
        assert_eq!(c.desired(18).0, nalgebra::DVector::zeros(6));
        // The estimator died: zero at once.
        c.alive = Some(false);
        assert_eq!(c.desired(12).1, Source::Fallback("the estimator is gone"));
        // It came back and answered: the estimate again.
        c.alive = Some(true);
        c.insert(constraint(18, [-1.0, 0.0, 0.0]));
        assert_eq!(c.desired(18), (nalgebra::DVector::from_column_slice(&[-10.0, 0.0, 0.0, 0.0, 0.0, 0.0]), Source::Estimate(18)));
    }

    #[test]
    fn model_damped_feedback_needs_the_damping_of_every_joint_and_the_others_do_not() {
        let model = |damping: Vec<f64>| Model {
            robot: "lwr".into(),
            urdf: String::new(),
            base_link: "base".into(),
            tool_link: "tool".into(),
            joint_names: (1..=7).map(|i| format!("j{i}")).collect(),
            base_pose: strata_schemas::Pose::IDENTITY,
            stiffness: vec![400.0; 7],
            damping,
            rate_hz: 500.0,
        };
        let spec = |feedback| strata_core::TaskSpec {
            priority: 1,
            kind: strata_core::TaskKind::JointTorque { feedback },
            subspace: strata_core::Subspace::full(7),
            gain: strata_core::Gain::Scalar(1.0),
            desired: strata_core::Trajectory::constant(nalgebra::DVector::zeros(7)),
            desired_in: strata_core::DesiredIn::Full,
            feedforward: false,
        };
        let full = Impedance::of(&model(vec![20.0; 7]), &spec(Feedback::ModelDamped)).unwrap();
        assert_eq!((full.stiffness, full.damping), (vec![400.0; 7], vec![20.0; 7]));
        for bad in [vec![], vec![20.0; 6], vec![20.0, 20.0, 20.0, f64::NAN, 20.0, 20.0, 20.0]] {
            let e = Impedance::of(&model(bad.clone()), &spec(Feedback::ModelDamped)).unwrap_err();
            assert!(e.to_string().contains("model_damped") && e.to_string().contains("all 7 joints"), "{bad:?}: {e}");
            assert!(Impedance::of(&model(bad), &spec(Feedback::Model)).is_ok());
        }
    }

    #[test]
    fn the_world_direction_is_turned_into_the_base_frame() {
        let mut c = inputs();
        // Base turned by +90° about z: world +y is base +x.
        c.to_base = nalgebra::UnitQuaternion::from_axis_angle(&nalgebra::Vector3::z_axis(), std::f64::consts::FRAC_PI_2).inverse();
        c.insert(constraint(0, [0.0, 1.0, 0.0]));
        let (d, _) = c.desired(0);
        assert!((d[0] - 10.0).abs() < 1e-12 && d[1].abs() < 1e-12, "{d}");
    }
}
