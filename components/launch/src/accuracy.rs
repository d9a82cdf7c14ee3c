//! Accuracy metrics of a run against ground truth (metrics.json): the true tool
//! pose (Truth) against the σ_d of the set's first pose task, the commanded q̇_v, and the
//! measured q against the joint limits.
//!
//! σ_d(t) is recomputed here with strata-core from the pose task's own config (the same
//! [`TaskSpec`] the task process resolves), started like the task: σ_init is the pose at
//! q_v of the first State, t counts from that State's time. The keys:
//!
//! * `position_rms_error_m`, `position_max_error_m`: ‖Sᵀ_p (p_d − p)‖ over the rows of S
//!   that act on position (the task subspace), p the true tool position; RMS and largest.
//!   `position_rms_error_last_quarter_m`: the RMS over the last quarter of the run.
//! * `orientation_max_error_deg`: the largest norm of the rotational rows of Sᵀ e, e the
//!   rotation vector of R_d Rᵀ (T_IE at the true tool orientation), in degrees.
//! * `qdot_v_max_jump`: max over consecutive Commands k−1, k of | ‖q̇_v(k)‖ − ‖q̇_v(k−1)‖ |,
//!   rad/s: the discontinuity Fig. 5 shows. `qdot_v_max_norm`: the largest ‖q̇_v‖.
//! * `max_joint_limit_violation_rad`: the largest amount by which a measured q_i was
//!   beyond its URDF limit (0 if never); `min_joint_limit_margin_rad`: the closest q_i came
//!   to a limit (negative = beyond it). Over the whole run.
//! * `tool_max_displacement_m`: the largest distance of the true tool position from its
//!   start. Over the whole run.
//! * `first_contact_s`, `contact_fraction_after_first_contact`: the first Truth with a
//!   positive contact force along base x (sum over objects, as `force_*`), and the share
//!   of Truths with a positive force from then on.
//! * `object_force_max_n`: per scene object, the largest ‖f‖ the robot exerted on it.
//!   `object_force_max_20ms_n`: the largest mean of ‖f‖ over 20 ms of Truths (the
//!   quasi-static force: a contact impulse of one tick, an impact or a stick-slip release,
//!   counts with its share of the 20 ms).
//! * `spring_energy_max_j`, `spring_energy_max_at_s`: the largest energy ½ (q_v − q)ᵀ K
//!   (q_v − q) of the controller's spring over the run and the State's time, K the
//!   stiffness of the set's hardware config (`[hardware.controller] stiffness`, a Franka
//!   set's `stiffness`), q_v of State k against q of State k − 1 (the q the controller
//!   sampled for the tick that applied that q_v; the State's own q for the first one).
//!   `spring_energy_bound_j`: the hardware's `max_spring_energy_j` (null: no bound);
//!   `combiner_energy_bound_j`: the combiner's (`[combiner] max_spring_energy_j`);
//!   `energy_limited_ticks`: the States flagged ENERGY_LIMITED (one per tick the bound
//!   changed the set point, in lockstep). Over the whole run.
//!
//! * In a scene with an obstacle (`kind = "obstacle"`): `obstacle_contact_s`, the time of
//!   the tool's first contact with it (more than [`TOUCH_N`]) and of its release (no contact for
//!   [`RELEASE_S`]); `force_rms_error_before_obstacle_n` and
//!   `position_rms_error_before_obstacle_m` from `settle_s` to the first contact, and
//!   `force_rms_error_after_obstacle_n`, `position_rms_error_after_obstacle_m` from
//!   [`RECOVERY_S`] after the release to the next contact or the end of the run: the
//!   tracking before and after the block, without the block itself. The force error is
//!   the contact force along base x against the set's force target, as `force_rms_error_n`.
//!
//! Position, orientation and q̇_v metrics start at the deploy file's `settle_s`.

use nalgebra::{Isometry3, Vector3};
use serde_json::json;
use std::sync::Arc;
use strata_core::tasks::pose_error;
use strata_core::{JointLimits, RobotModel, RobotState, TaskKind, TaskSpec};
use strata_schemas::{Command, Contribution, State, Truth};

use crate::deploy::Deploy;

/// The tool touches an obstacle when it exerts more than this on it, N.
pub const TOUCH_N: f64 = 0.1;
/// An obstacle has released the tool once it has had no contact with it for this long, s.
pub const RELEASE_S: f64 = 0.1;
/// The tracking after an obstacle is measured from this long after the release, s: the
/// time the tool takes to come back to a path that went on without it.
pub const RECOVERY_S: f64 = 1.0;

/// The contacts of the tool with an obstacle, and the tracking errors around them.
#[derive(Debug, Default)]
struct ObstacleWindows {
    /// The obstacle's name in Truth.
    name: String,
    /// First contact, last contact seen, release, first contact after the release.
    first: Option<f64>,
    last: Option<f64>,
    released: Option<f64>,
    next: Option<f64>,
    /// Before the first contact: Σ e², n of the force and position errors.
    before_force: (f64, u64),
    before_position: (f64, u64),
    /// After the first contact: (time, force error², position error²) of every Truth.
    after: Vec<(f64, Option<f64>, Option<f64>)>,
}

impl ObstacleWindows {
    /// One Truth at `time`: whether the obstacle was touched, and the tick's errors.
    fn add(&mut self, time: f64, touched: bool, force_sq: Option<f64>, position_sq: Option<f64>) {
        if touched {
            if self.first.is_none() {
                self.first = Some(time);
            } else if self.released.is_some() && self.next.is_none() {
                self.next = Some(time);
            }
            self.last = Some(time);
        } else if let (Some(last), None) = (self.last, self.released) {
            if time - last >= RELEASE_S - 1e-9 {
                self.released = Some(last);
            }
        }
        if self.first.is_none() {
            if let Some(e) = force_sq {
                self.before_force.0 += e;
                self.before_force.1 += 1;
            }
            if let Some(e) = position_sq {
                self.before_position.0 += e;
                self.before_position.1 += 1;
            }
        } else {
            self.after.push((time, force_sq, position_sq));
        }
    }

    /// RMS of the force and position errors from RECOVERY_S after the release to the next
    /// contact (or the end).
    fn after_rms(&self) -> (Option<f64>, Option<f64>) {
        let Some(released) = self.released else { return (None, None) };
        let window = self
            .after
            .iter()
            .filter(|(t, _, _)| *t >= released + RECOVERY_S - 1e-9 && self.next.is_none_or(|n| *t < n));
        let (mut f, mut p) = ((0.0, 0u64), (0.0, 0u64));
        for (_, fe, pe) in window {
            if let Some(e) = fe {
                f = (f.0 + e, f.1 + 1);
            }
            if let Some(e) = pe {
                p = (p.0 + e, p.1 + 1);
            }
        }
        let rms = |(sq, n): (f64, u64)| (n > 0).then(|| (sq / n as f64).sqrt());
        (rms(f), rms(p))
    }
}

/// The pose task the position and orientation metrics are measured against.
struct PoseReference {
    id: String,
    spec: TaskSpec,
    /// σ_init and t0: the pose and time of the State its first Contribution answers (as
    /// the task process starts its trajectory; in realtime that need not be the first State).
    start: Option<(nalgebra::DVector<f64>, f64)>,
    /// Until then, (seq, pose value, time) of the recent States.
    recent: std::collections::VecDeque<(u64, nalgebra::DVector<f64>, f64)>,
}

/// What the accuracy metrics accumulate (one per run).
pub struct Accuracy {
    model: Arc<RobotModel>,
    limits: Vec<JointLimits>,
    /// World → robot base (Truth is in the world, tasks in the base frame).
    base_inv: Isometry3<f64>,
    settle_s: f64,
    duration_s: f64,
    reference: Option<PoseReference>,
    settle_seq: Option<u64>,
    /// seq of the first State past the run's duration.
    end_seq: Option<u64>,
    // Position within the pose task's translational subspace rows.
    pos_sq: f64,
    pos_n: u64,
    pos_max: f64,
    /// Errors of the last quarter of the run (tracking after a disturbance).
    tail_sq: f64,
    tail_n: u64,
    ori_max: f64,
    ori_n: u64,
    // q̇_v of the Commands.
    last_command: Option<(u64, f64)>,
    qdot_v_max_jump: f64,
    qdot_v_max_norm: f64,
    // Joint limits (from State q).
    limit_violation: f64,
    limit_margin: f64,
    last_state_seq: Option<u64>,
    /// The pose errors come from State's tool pose (the measured q through the URDF), not
    /// from Truth: a real arm's set, which has no simulator's ground truth.
    pose_from_state: bool,
    // Truth.
    last_truth_seq: Option<u64>,
    tool_start: Option<Vector3<f64>>,
    tool_max_displacement: f64,
    first_contact_s: Option<f64>,
    after_contact_n: u64,
    after_contact_positive: u64,
    /// Largest force norm on each scene object, N.
    object_force_max: std::collections::BTreeMap<String, f64>,
    /// Per scene object, the force norms of the last 20 ms and the largest mean over 20 ms.
    object_force_20ms: std::collections::BTreeMap<String, WindowMean>,
    /// The controller's stiffness K (from the set's hardware config), N·m/rad.
    stiffness: Option<Vec<f64>>,
    /// The hardware's `max_spring_energy_j`, J.
    energy_bound: Option<f64>,
    /// The combiner's `max_spring_energy_j`, J.
    combiner_energy_bound: Option<f64>,
    /// (seq, q) of the State seen last.
    previous_q: Option<(u64, Vec<f64>)>,
    /// The largest spring energy seen and the time of its State.
    spring_energy_max: Option<(f64, f64)>,
    /// States flagged ENERGY_LIMITED.
    energy_limited: u64,
    /// σ_d along base x of the set's force task, N.
    force_target: Option<f64>,
    /// The scene's obstacle, if it has one.
    obstacle: Option<ObstacleWindows>,
}

impl Accuracy {
    /// For `set`: its robot model (what the hardware runs), the base pose of its
    /// `[hardware]` and the first (highest-priority) pose task, if any.
    pub fn new(set: &Deploy, duration_s: f64) -> Accuracy {
        let model = set.model.clone();
        let node = strata_lwr_sim::node::NodeConfig::parse(&set.hardware_text).ok();
        let base_inv = node
            .as_ref()
            .and_then(|c| c.sim_config().ok())
            .map(|c| c.base_pose.isometry().inverse())
            .unwrap_or_else(Isometry3::identity);
        let (stiffness, energy_bound) = match &set.hardware {
            crate::deploy::Hardware::Franka(c) => (Some(c.stiffness.clone()), None),
            crate::deploy::Hardware::LwrSim => (node.as_ref().map(|c| c.controller.stiffness.clone()), node.as_ref().and_then(|c| c.max_spring_energy_j)),
        };
        let obstacle = node.as_ref().and_then(|c| match &c.scene {
            strata_lwr_sim::SceneConfig::Obstacle(o) => Some(ObstacleWindows { name: o.name.clone(), ..Default::default() }),
            _ => None,
        });
        let mut reference: Option<(u32, PoseReference)> = None;
        for t in &set.tasks {
            // The deploy file was checked at load; a task that does not resolve has no σ_d.
            let Ok(raw) = strata_task::config::RawConfig::parse("deploy", &t.text) else { continue };
            let Ok(tc) = raw.resolve(&model, None, Some(&t.id)) else { continue };
            if matches!(tc.spec.kind, TaskKind::Pose { .. }) && reference.as_ref().is_none_or(|(p, _)| tc.spec.priority < *p) {
                reference = Some((tc.spec.priority, PoseReference { id: tc.id, spec: tc.spec, start: None, recent: Default::default() }));
            }
        }
        Accuracy {
            limits: model.limits(),
            model,
            base_inv,
            pose_from_state: matches!(set.hardware, crate::deploy::Hardware::Franka(_)),
            settle_s: set.settle_s,
            duration_s,
            reference: reference.map(|(_, r)| r),
            settle_seq: None,
            end_seq: None,
            pos_sq: 0.0,
            pos_n: 0,
            pos_max: 0.0,
            tail_sq: 0.0,
            tail_n: 0,
            ori_max: 0.0,
            ori_n: 0,
            last_command: None,
            qdot_v_max_jump: 0.0,
            qdot_v_max_norm: 0.0,
            limit_violation: 0.0,
            limit_margin: f64::INFINITY,
            last_state_seq: None,
            last_truth_seq: None,
            tool_start: None,
            tool_max_displacement: 0.0,
            first_contact_s: None,
            after_contact_n: 0,
            after_contact_positive: 0,
            object_force_max: Default::default(),
            object_force_20ms: Default::default(),
            stiffness: stiffness.filter(|k| k.len() == set.model.dof()),
            energy_bound,
            combiner_energy_bound: set.max_spring_energy_j,
            previous_q: None,
            spring_energy_max: None,
            energy_limited: 0,
            force_target: set.force_target_n,
            obstacle,
        }
    }

    fn in_run(&self, t: f64) -> bool {
        t <= self.duration_s + 1e-9
    }

    /// A State: a candidate σ_init, the settling seq, the joint limits.
    pub fn on_state(&mut self, st: &State) {
        if self.last_state_seq.is_some_and(|s| st.seq <= s) || st.q.len() != self.limits.len() {
            return;
        }
        self.last_state_seq = Some(st.seq);
        if let Some(r) = &mut self.reference {
            if r.start.is_none() && st.q_v.len() == self.limits.len() {
                // σ_init of a pose task (the only one with a reference) reads q_v alone.
                let zeros = vec![0.0; st.q.len()];
                let robot =
                    RobotState { q: &st.q, qdot: &st.qdot, q_v: &st.q_v, stiffness: &zeros, damping: &zeros, measured_wrench: None, measured_torque: None };
                r.recent.push_back((st.seq, r.spec.current_value(&self.model, &robot), st.time));
                if r.recent.len() > 5000 {
                    r.recent.pop_front();
                }
            }
        }
        if self.settle_seq.is_none() && st.time >= self.settle_s - 1e-9 {
            self.settle_seq = Some(st.seq);
        }
        if !self.in_run(st.time) {
            self.end_seq.get_or_insert(st.seq);
            return;
        }
        self.spring_energy(st);
        for (q, l) in st.q.iter().zip(&self.limits) {
            let margin = (q - l.lower).min(l.upper - q);
            self.limit_margin = self.limit_margin.min(margin);
            self.limit_violation = self.limit_violation.max(-margin);
        }
        if self.pose_from_state && st.time >= self.settle_s - 1e-9 {
            // A real arm has no ground truth: its measured q through the URDF's kinematics.
            self.track_pose(st.time, &st.tool_pose.isometry());
        }
    }

    /// The spring's energy of a State in the run: its q_v against the previous State's q
    /// (its own for the first, or after a gap), and its ENERGY_LIMITED flag.
    fn spring_energy(&mut self, st: &State) {
        if st.flags & State::ENERGY_LIMITED != 0 {
            self.energy_limited += 1;
        }
        let Some(k) = &self.stiffness else { return };
        if st.q_v.len() != k.len() {
            return;
        }
        let q = match &self.previous_q {
            Some((seq, q)) if *seq + 1 == st.seq => q.as_slice(),
            _ => st.q.as_slice(),
        };
        let e = strata_core::energy::spring_energy(k, &st.q_v, q);
        if e.is_finite() && self.spring_energy_max.is_none_or(|(max, _)| e > max) {
            self.spring_energy_max = Some((e, st.time));
        }
        match &mut self.previous_q {
            Some((seq, q)) => {
                *seq = st.seq;
                q.clone_from(&st.q);
            }
            None => self.previous_q = Some((st.seq, st.q.clone())),
        }
    }

    /// The id of the reference pose task, while its first Contribution is still awaited.
    pub fn awaits_reference(&self) -> Option<&str> {
        self.reference.as_ref().filter(|r| r.start.is_none()).map(|r| r.id.as_str())
    }

    /// A Contribution of the reference pose task: its first fixes σ_init and t0 (the first
    /// the task sent, as the task starts its trajectory there, not the first combined: in
    /// realtime the first cycle waits for the whole set).
    pub fn on_contribution(&mut self, c: &Contribution) {
        let Some(r) = &mut self.reference else { return };
        if r.start.is_some() || c.task_id != r.id {
            return;
        }
        if let Some((_, value, time)) = r.recent.iter().find(|(seq, _, _)| *seq == c.state_seq) {
            r.start = Some((value.clone(), *time));
            r.recent.clear();
        }
    }

    /// A Command: ‖q̇_v‖ and its cycle-to-cycle jump, for Commands answering States from
    /// the settling time to the end of the run. Those sent while the set is being stopped
    /// (a task gone first, then a blend) depend on the order the children stop in, not
    /// on the control.
    pub fn on_command(&mut self, c: &Command) {
        let Some(settle) = self.settle_seq else { return };
        if c.seq < settle || self.end_seq.is_some_and(|end| c.seq >= end) || self.last_command.is_some_and(|(s, _)| c.seq <= s) {
            return;
        }
        let norm = c.qdot_v.iter().map(|v| v * v).sum::<f64>().sqrt();
        if let Some((s, previous)) = self.last_command {
            if c.seq == s + 1 {
                self.qdot_v_max_jump = self.qdot_v_max_jump.max((norm - previous).abs());
            }
        }
        self.qdot_v_max_norm = self.qdot_v_max_norm.max(norm);
        self.last_command = Some((c.seq, norm));
    }

    /// A Truth: the true tool pose against σ_d, contact, displacement, object forces.
    pub fn on_truth(&mut self, t: &Truth) {
        if self.last_truth_seq.is_some_and(|s| t.seq <= s) || !self.in_run(t.time) {
            return;
        }
        self.last_truth_seq = Some(t.seq);
        let pose = self.base_inv * t.tool_pose.isometry();
        let p = pose.translation.vector;
        let start = *self.tool_start.get_or_insert(p);
        self.tool_max_displacement = self.tool_max_displacement.max((p - start).norm());
        let settled = t.time >= self.settle_s - 1e-9;
        let f = crate::monitor::contact_force_x(t);
        if self.first_contact_s.is_none() && f > 0.0 {
            self.first_contact_s = Some(t.time);
        }
        if self.first_contact_s.is_some() {
            self.after_contact_n += 1;
            if f > 0.0 {
                self.after_contact_positive += 1;
            }
        }
        for c in &t.contacts {
            let n = c.force.iter().map(|v| v * v).sum::<f64>().sqrt();
            let e = self.object_force_max.entry(c.object.clone()).or_insert(0.0);
            *e = e.max(n);
            self.object_force_20ms
                .entry(c.object.clone())
                .or_insert_with(|| WindowMean::new(0.02))
                .add(t.time, n);
        }
        let position_sq = if settled { self.track_pose(t.time, &pose) } else { None };
        if let Some(o) = &mut self.obstacle {
            let touched = t
                .contacts
                .iter()
                .any(|c| c.object == o.name && c.force.iter().map(|v| v * v).sum::<f64>() > TOUCH_N * TOUCH_N);
            if settled {
                let force_sq = self.force_target.map(|target| (f - target).powi(2));
                o.add(t.time, touched, force_sq, position_sq);
            }
        }
    }

    /// The tool's pose at `time` against the reference pose task's σ_d, within its subspace:
    /// the squared position error, if the subspace has translational rows.
    fn track_pose(&mut self, time: f64, pose: &Isometry3<f64>) -> Option<f64> {
        let Some(r) = &self.reference else { return None };
        let Some((initial, t0)) = &r.start else { return None };
        let (pose_d, _) = r.spec.desired_pose(time - t0, initial);
        let e = pose_error(&pose_d, pose);
        // The subspace rows: translational ones give the position error, rotational ones
        // (with T_IE at the true tool orientation) the orientation error.
        let st = r.spec.subspace.transpose_at(&pose.rotation.to_rotation_matrix());
        let es = &st * &e;
        let (mut pos, mut ori) = (0.0, 0.0);
        let (mut pos_rows, mut ori_rows) = (0, 0);
        for row in 0..st.nrows() {
            let translational: f64 = (0..3).map(|c| st[(row, c)].abs()).sum();
            if translational > 1e-9 {
                pos += es[row] * es[row];
                pos_rows += 1;
            } else {
                ori += es[row] * es[row];
                ori_rows += 1;
            }
        }
        if pos_rows > 0 {
            self.pos_sq += pos;
            self.pos_n += 1;
            self.pos_max = self.pos_max.max(pos.sqrt());
            if time >= 0.75 * self.duration_s {
                self.tail_sq += pos;
                self.tail_n += 1;
            }
        }
        if ori_rows > 0 {
            self.ori_max = self.ori_max.max(ori.sqrt().to_degrees());
            self.ori_n += 1;
        }
        (pos_rows > 0).then_some(pos)
    }

    /// The metrics for metrics.json.
    pub fn metrics(&self) -> serde_json::Map<String, serde_json::Value> {
        match self.json() {
            serde_json::Value::Object(m) => m,
            _ => unreachable!("json! of an object literal"),
        }
    }

    /// The metrics (None where a quantity was not measured).
    pub fn json(&self) -> serde_json::Value {
        let rms = |sq: f64, n: u64| (n > 0).then(|| (sq / n as f64).sqrt());
        let mut metrics = json!({
            "pose_reference_task": self.reference.as_ref().map(|r| r.id.clone()),
            "position_rms_error_m": rms(self.pos_sq, self.pos_n),
            "position_max_error_m": (self.pos_n > 0).then_some(self.pos_max),
            "position_rms_error_last_quarter_m": rms(self.tail_sq, self.tail_n),
            "orientation_max_error_deg": (self.ori_n > 0).then_some(self.ori_max),
            "qdot_v_max_jump": self.last_command.map(|_| self.qdot_v_max_jump),
            "qdot_v_max_norm": self.last_command.map(|_| self.qdot_v_max_norm),
            "max_joint_limit_violation_rad": self.last_state_seq.map(|_| self.limit_violation),
            "min_joint_limit_margin_rad": self.last_state_seq.map(|_| self.limit_margin),
            "tool_max_displacement_m": self.tool_start.map(|_| self.tool_max_displacement),
            "first_contact_s": self.first_contact_s,
            "contact_fraction_after_first_contact": (self.after_contact_n > 0).then(|| self.after_contact_positive as f64 / self.after_contact_n as f64),
            "object_force_max_n": self.object_force_max,
            "object_force_max_20ms_n": self.object_force_20ms.iter().filter_map(|(o, w)| Some((o.clone(), w.max?))).collect::<std::collections::BTreeMap<_, _>>(),
            "spring_energy_max_j": self.spring_energy_max.map(|(e, _)| e),
            "spring_energy_max_at_s": self.spring_energy_max.map(|(_, t)| t),
            "spring_energy_bound_j": self.energy_bound,
            "combiner_energy_bound_j": self.combiner_energy_bound,
            "energy_limited_ticks": self.last_state_seq.map(|_| self.energy_limited),
        });
        if let (Some(o), serde_json::Value::Object(m)) = (&self.obstacle, &mut metrics) {
            let (force_after, position_after) = o.after_rms();
            m.insert("obstacle_contact_s".into(), json!([o.first, o.released]));
            m.insert("force_rms_error_before_obstacle_n".into(), json!(rms(o.before_force.0, o.before_force.1)));
            m.insert("position_rms_error_before_obstacle_m".into(), json!(rms(o.before_position.0, o.before_position.1)));
            m.insert("force_rms_error_after_obstacle_n".into(), json!(force_after));
            m.insert("position_rms_error_after_obstacle_m".into(), json!(position_after));
        }
        metrics
    }
}

/// The largest mean of a sampled signal over a sliding window of `span` seconds: the
/// samples of the last `span` s (those later than t − span), counted once the signal has
/// been sampled for a whole span.
struct WindowMean {
    span: f64,
    first: Option<f64>,
    samples: std::collections::VecDeque<(f64, f64)>,
    max: Option<f64>,
}

impl WindowMean {
    fn new(span: f64) -> WindowMean {
        WindowMean { span, first: None, samples: Default::default(), max: None }
    }

    fn add(&mut self, t: f64, x: f64) {
        let first = *self.first.get_or_insert(t);
        self.samples.push_back((t, x));
        while self.samples.front().is_some_and(|(s, _)| *s <= t - self.span + 1e-9) {
            self.samples.pop_front();
        }
        if t - first >= self.span - 1e-9 {
            let mean = self.samples.iter().map(|(_, x)| x).sum::<f64>() / self.samples.len() as f64;
            self.max = Some(self.max.map_or(mean, |m| m.max(mean)));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use strata_core::kinematics::{forward_kinematics, frame_pose};
    use strata_robots::{KUKA_LWR4_TOOL, KUKA_LWR4_URDF};
    use strata_schemas::{ContactTruth, Matrix, Pose};

    /// The obstacle's windows on synthetic ticks (2 ms): errors before the first touch, none
    /// while touched, the after-window from RECOVERY_S past the release (the last touch
    /// before RELEASE_S without one) to the next touch; and a run that ends in contact.
    #[test]
    fn the_obstacle_windows_cut_the_run_at_the_touch_the_release_and_the_next_touch() {
        let tick = |w: &mut ObstacleWindows, from: f64, to: f64, touched: bool, e: f64| {
            let mut t = from;
            while t < to - 1e-9 {
                w.add(t, touched, Some(e * e), Some(e * e));
                t += 0.002;
            }
        };
        let mut w = ObstacleWindows { name: "box".into(), ..Default::default() };
        tick(&mut w, 2.0, 5.0, false, 1.0); // before: error 1
        tick(&mut w, 5.0, 6.0, true, 50.0); // touched
        tick(&mut w, 6.0, 6.05, false, 9.0); // a gap shorter than RELEASE_S: not a release
        tick(&mut w, 6.05, 8.0, true, 50.0);
        tick(&mut w, 8.0, 9.0, false, 9.0); // free, recovering: not measured
        tick(&mut w, 9.0, 12.0, false, 2.0); // after: error 2
        tick(&mut w, 12.0, 13.0, true, 50.0); // the next touch ends the window
        tick(&mut w, 13.0, 14.0, false, 7.0);
        assert_eq!(w.first, Some(5.0));
        let released = w.released.expect("released");
        assert!((released - 7.998).abs() < 1e-9, "the release is the last touch: {released}");
        assert!((w.next.unwrap() - 12.0).abs() < 1e-9);
        let rms = |(sq, n): (f64, u64)| (sq / n as f64).sqrt();
        assert!((rms(w.before_force) - 1.0).abs() < 1e-12 && (rms(w.before_position) - 1.0).abs() < 1e-12);
        let (f, p) = w.after_rms();
        // 8.998 s on (RECOVERY_S after the release) to 12 s: all but the first tick at 2.
        assert!((f.unwrap() - 2.0).abs() < 0.05 && (p.unwrap() - 2.0).abs() < 0.05, "{f:?} {p:?}");
        // A run that ends in contact: no release, no after-window.
        let mut held = ObstacleWindows { name: "box".into(), ..Default::default() };
        tick(&mut held, 2.0, 5.0, false, 1.0);
        tick(&mut held, 5.0, 9.0, true, 50.0);
        assert_eq!((held.first, held.released), (Some(5.0), None));
        assert_eq!(held.after_rms(), (None, None));
    }

    const SET: &str = r#"name = "t"
duration_s = 4.0
settle_s = 1.0
[hardware]
q0 = [0.0894, -0.6835, -0.0033, 1.4887, 0.1528, 0.6067, 0.0]
[hardware.scene]
kind = "free_space"
[[task]]
id = "circle"
priority = 2
type = "pose"
gain = 10.0
[task.subspace]
axes = [1, 2, 5]
[task.desired]
base = "initial"
terms = [{ circle = { axes = [1, 2], radius = 0.05, frequency_hz = 0.1 } }]
"#;
    const Q0: [f64; 7] = [0.0894, -0.6835, -0.0033, 1.4887, 0.1528, 0.6067, 0.0];

    fn state(seq: u64, time: f64, q: [f64; 7]) -> State {
        let m = Matrix { rows: 0, cols: 0, data: vec![] };
        let p = Pose::from_isometry(&Isometry3::identity());
        State {
            seq,
            time,
            command_seq: 0,
            q: q.to_vec(),
            qdot: vec![0.0; 7],
            q_v: q.to_vec(),
            tau_measured: vec![0.0; 7],
            wrench: [0.0; 6],
            tool_pose: p.clone(),
            tool_pose_virtual: p,
            jacobian: m.clone(),
            jacobian_virtual: m,
            flags: 0,
            sent_ns: 0,
        }
    }

    fn answer(task: &str, state_seq: u64) -> Contribution {
        Contribution { task_id: task.into(), priority: 2, state_seq, a: Matrix { rows: 0, cols: 7, data: vec![] }, lambda: vec![], error_norm: 0.0 }
    }

    /// In realtime a task may first answer a later State, after the robot moved: σ_init
    /// and t0 are that State's, as in the task process, not the first State's.
    #[test]
    fn the_reference_starts_at_the_state_its_first_contribution_answers() {
        let set = Deploy::parse("t.toml", SET).unwrap();
        let mut a = Accuracy::new(&set, 4.0);
        let moved = [Q0[0] + 0.2, Q0[1], Q0[2], Q0[3], Q0[4], Q0[5], Q0[6]];
        a.on_state(&state(0, 0.002, Q0));
        a.on_state(&state(1, 0.004, moved));
        a.on_contribution(&answer("joints", 0));
        assert!(a.reference.as_ref().unwrap().start.is_none(), "another task's answer does not start the reference");
        assert_eq!(a.awaits_reference(), Some("circle"));
        a.on_contribution(&answer("circle", 1));
        assert_eq!(a.awaits_reference(), None, "started: the launcher may drop the subscription");
        let model = RobotModel::from_urdf_str(KUKA_LWR4_URDF, None, Some(KUKA_LWR4_TOOL)).unwrap();
        let moved_pose = frame_pose(&model, &forward_kinematics(&model, &moved), model.tip);
        let (initial, t0) = a.reference.as_ref().unwrap().start.clone().unwrap();
        assert_eq!(t0, 0.004);
        assert!((initial.rows(0, 3) - moved_pose.translation.vector).norm() < 1e-12, "σ_init {initial} is the moved pose");
    }

    /// Known offsets of the true pose from σ_d: only the subspace rows count (y, z and the
    /// rotation about z; x and the other rotations are outside S).
    #[test]
    fn errors_are_measured_in_the_task_subspace_against_the_recomputed_circle() {
        let set = Deploy::parse("t.toml", SET).unwrap();
        let mut a = Accuracy::new(&set, 4.0);
        let model = RobotModel::from_urdf_str(KUKA_LWR4_URDF, None, Some(KUKA_LWR4_TOOL)).unwrap();
        let start = frame_pose(&model, &forward_kinematics(&model, &Q0), model.tip);
        a.on_state(&state(0, 0.002, Q0));
        a.on_contribution(&answer("circle", 0));
        let errors = [(0.5, 0.0, 0.3, 0.0, 0.0, 0.0), (1.5, 0.01, 0.003, 0.004, 0.0, 0.2), (2.5, -0.02, 0.0, -0.005, 2.0f64.to_radians(), 0.0)];
        for (seq, (t, dx, dy, dz, rz, rx)) in (1..).zip(errors) {
            // σ_d(t) by hand: the circle from the start, t counted from the first State.
            let w = std::f64::consts::TAU * 0.1 * (t - 0.002);
            let mut p = start.translation.vector;
            p.y += 0.05 * w.cos() - 0.05 + dy;
            p.z += 0.05 * w.sin() + dz;
            p.x += dx;
            let r = nalgebra::UnitQuaternion::from_euler_angles(rx, 0.0, rz) * start.rotation;
            let truth = Truth {
                seq,
                time: t,
                tool_pose: Pose::from_isometry(&Isometry3::from_parts(p.into(), r)),
                contacts: vec![ContactTruth { object: "x".into(), force: [1.0, 0.0, 0.0], torque: [0.0; 3] }],
                objects: vec![],
            };
            a.on_truth(&truth);
        }
        let m = a.json();
        // t = 0.5 is before settle_s (a 0.3 m error ignored); then 5 mm and 5 mm.
        let rms = m["position_rms_error_m"].as_f64().unwrap();
        assert!((rms - 0.005).abs() < 1e-6, "{m}");
        let ori = m["orientation_max_error_deg"].as_f64().unwrap();
        assert!((ori - 2.0).abs() < 1e-3, "{m}");
        assert_eq!(m["first_contact_s"], 0.5);
    }

    /// q̇_v jumps between consecutive Commands after settling; limits from State q.
    #[test]
    fn qdot_v_jumps_and_joint_limits() {
        let set = Deploy::parse("t.toml", SET).unwrap();
        let mut a = Accuracy::new(&set, 4.0);
        a.on_state(&state(0, 0.002, Q0));
        let c = |seq, v: f64| Command { seq, q_v: Q0.to_vec(), qdot_v: vec![v, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], combiner_id: "main".into() };
        a.on_command(&c(0, 5.0)); // before settling: not counted
        let mut beyond = Q0;
        beyond[6] = 2.9670597283903604 + 0.01; // joint 7 past its 170° limit
        a.on_state(&state(600, 1.2, beyond));
        for (seq, v) in [(600, 0.1), (601, 0.15), (602, -0.1), (604, 1.0)] {
            a.on_command(&c(seq, v)); // 603 missing: 602 → 604 is not a cycle-to-cycle jump
        }
        let m = a.json();
        assert!((m["qdot_v_max_jump"].as_f64().unwrap() - 0.05).abs() < 1e-12, "{m}");
        assert!((m["max_joint_limit_violation_rad"].as_f64().unwrap() - 0.01).abs() < 1e-9, "{m}");
        assert!((m["min_joint_limit_margin_rad"].as_f64().unwrap() + 0.01).abs() < 1e-9, "{m}");
    }

    /// The spring's energy: q_v of State k against q of State k − 1 (its own q after a
    /// gap), with the stiffness of the set's `[hardware.controller]`; the bound as
    /// configured; the States flagged ENERGY_LIMITED.
    #[test]
    fn the_spring_energy_and_the_energy_limited_states() {
        let text = SET
            .replace("[hardware.scene]", "max_spring_energy_j = 0.5\n[hardware.controller]\nstiffness = [100, 200, 300, 400, 500, 600, 700]\n[hardware.scene]");
        let set = Deploy::parse("t.toml", &text).unwrap();
        let mut a = Accuracy::new(&set, 4.0);
        let mut s = state(0, 0.002, Q0);
        a.on_state(&s);
        // Joint 0's q_v 0.1 rad from the previous q (½·100·0.1² = 0.5 J), 0.05 from its own.
        s = state(1, 0.004, Q0);
        s.q_v[0] += 0.1;
        s.q[0] += 0.05;
        a.on_state(&s);
        s = state(2, 0.006, Q0);
        s.q_v[1] += 0.05; // ½·200·0.05² = 0.25 J
        s.flags = State::SETPOINT_LIMITED | State::ENERGY_LIMITED;
        a.on_state(&s);
        s = state(3, 0.008, Q0);
        s.flags = State::SETPOINT_LIMITED; // the velocity bounds: not counted
        a.on_state(&s);
        // After a gap its own q: ½·700·(0.1 − 0.05)² = 0.875 J, not 700·0.1²/2.
        s = state(9, 0.020, Q0);
        s.q_v[6] += 0.1;
        s.q[6] += 0.05;
        a.on_state(&s);
        let m = a.json();
        assert!((m["spring_energy_max_j"].as_f64().unwrap() - 0.875).abs() < 1e-12, "{m}");
        assert_eq!(m["spring_energy_max_at_s"], 0.020);
        assert_eq!(m["spring_energy_bound_j"], 0.5);
        assert_eq!(m["energy_limited_ticks"], 1);
        // No bound configured: null, and the default stiffness.
        let mut b = Accuracy::new(&Deploy::parse("t.toml", SET).unwrap(), 4.0);
        b.on_state(&state(0, 0.002, Q0));
        let mut s = state(1, 0.004, Q0);
        s.q_v[0] += 0.1;
        b.on_state(&s);
        let m = b.json();
        assert!(m["spring_energy_bound_j"].is_null(), "{m}");
        assert!((m["spring_energy_max_j"].as_f64().unwrap() - 2.0).abs() < 1e-12, "½·400·0.1²: {m}");
    }

    /// The 20 ms force: a one-tick impulse counts a tenth at 500 Hz, a held force fully.
    #[test]
    fn the_force_over_20_ms_leaves_out_one_tick_impulses() {
        let mut a = Accuracy::new(&Deploy::parse("t.toml", SET).unwrap(), 4.0);
        for k in 1..=400u64 {
            let t = k as f64 * 0.002;
            let f = match k {
                50 => 100.0,       // an impact: one tick
                250..=274 => 30.0, // held for 50 ms
                _ => 0.0,
            };
            let p = Pose::from_isometry(&Isometry3::identity());
            a.on_truth(&Truth {
                seq: k,
                time: t,
                tool_pose: p,
                contacts: vec![ContactTruth { object: "box".into(), force: [0.0, 0.0, -f], torque: [0.0; 3] }],
                objects: vec![],
            });
        }
        let m = a.json();
        assert_eq!(m["object_force_max_n"]["box"], 100.0);
        assert!((m["object_force_max_20ms_n"]["box"].as_f64().unwrap() - 30.0).abs() < 1e-12, "{m}");
    }

    /// Commands answering States past the duration (sent while the set is being stopped)
    /// count neither as a jump nor towards the largest ‖q̇_v‖.
    #[test]
    fn commands_after_the_end_of_the_run_are_not_counted() {
        let set = Deploy::parse("t.toml", SET).unwrap();
        let mut a = Accuracy::new(&set, 4.0);
        let c = |seq, v: f64| Command { seq, q_v: Q0.to_vec(), qdot_v: vec![v, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], combiner_id: "main".into() };
        a.on_state(&state(600, 1.2, Q0));
        a.on_command(&c(600, 0.1));
        a.on_command(&c(601, 0.12));
        a.on_state(&state(2001, 4.002, Q0)); // the first State past 4 s
        a.on_command(&c(2001, 3.0)); // a task already stopped: the blend jumps
        let m = a.json();
        assert!((m["qdot_v_max_jump"].as_f64().unwrap() - 0.02).abs() < 1e-12, "{m}");
        assert!((m["qdot_v_max_norm"].as_f64().unwrap() - 0.12).abs() < 1e-12, "{m}");
    }
}
