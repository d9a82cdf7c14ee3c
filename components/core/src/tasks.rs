//! The four task types of Table I, each in a subspace S (eq. 22–23), giving the linear map
//! λ = A q̇_v of eq. 24 with λ = Λσ̃ − η (eq. 8).
//!
//! | type           | σ        | A            | η                          |
//! |----------------|----------|--------------|----------------------------|
//! | ee pose        | x_v      | J_v          | 0                          |
//! | joint position | q_v      | I_n          | 0                          |
//! | ee wrench      | h        | J^{T+} K     | Ȧ_h (q_v − q) − A_h q̇      |
//! | joint torque   | τ        | K            | −K q̇                       |
//!
//! In a subspace, A_s = Sᵀ A and σ_s = Sᵀ σ. With `tool_frame`, the rotational rows of S
//! are given in tool coordinates: S = T_IE S₀ with T_IE = diag(I₃, R_ee) (Table IV).

use crate::kinematics::{forward_kinematics, frame_pose, jacobian, jacobian_derivative};
use crate::linalg::pinv;
use crate::model::{FrameId, RobotModel};
use crate::trajectory::{Base, Trajectory};
use nalgebra::{DMatrix, DVector, Isometry3, Rotation3, UnitQuaternion, Vector3};

/// The gain Λ of eq. 8: positive definite, m × m.
#[derive(Debug, Clone, PartialEq)]
pub enum Gain {
    /// Λ = λ I.
    Scalar(f64),
    /// Λ = diag(λ₁ … λ_m).
    Diagonal(DVector<f64>),
    /// A full m × m matrix.
    Full(DMatrix<f64>),
}

impl Gain {
    /// Λ v.
    pub fn apply(&self, v: &DVector<f64>) -> DVector<f64> {
        match self {
            Gain::Scalar(k) => v * *k,
            Gain::Diagonal(d) => d.component_mul(v),
            Gain::Full(m) => m * v,
        }
    }

    /// Checks that Λ is m × m and positive definite (its symmetric part has positive
    /// eigenvalues).
    pub fn check(&self, m: usize) -> Result<(), String> {
        match self {
            Gain::Scalar(k) if !(*k > 0.0 && k.is_finite()) => Err(format!("gain {k} is not a positive number")),
            Gain::Scalar(_) => Ok(()),
            Gain::Diagonal(d) if d.len() != m => Err(format!("gain has {} entries, the task {m} rows", d.len())),
            Gain::Diagonal(d) => match d.iter().position(|v| !(*v > 0.0 && v.is_finite())) {
                Some(i) => Err(format!("gain[{i}] = {} is not a positive number", d[i])),
                None => Ok(()),
            },
            Gain::Full(g) if g.nrows() != m || g.ncols() != m => Err(format!("gain is {}×{}, the task needs {m}×{m}", g.nrows(), g.ncols())),
            Gain::Full(g) => {
                if !g.iter().all(|v| v.is_finite()) {
                    return Err("gain holds a non-finite number".into());
                }
                let symmetric = (g + g.transpose()) * 0.5;
                let smallest = symmetric.symmetric_eigenvalues().min();
                if smallest > 0.0 {
                    Ok(())
                } else {
                    Err(format!("gain is not positive definite (smallest eigenvalue of its symmetric part {smallest:.3e})"))
                }
            }
        }
    }
}

/// The subspace matrix S of eq. 22: orthonormal columns spanning the controlled part of
/// the task space.
#[derive(Debug, Clone, PartialEq)]
pub struct Subspace {
    /// S₀, full dimension × m, orthonormal columns.
    pub basis: DMatrix<f64>,
    /// Whether the rotational rows (3..6) of S₀ are in tool coordinates (S = T_IE S₀).
    pub tool_frame: bool,
}

impl Subspace {
    /// The whole space (S = I).
    pub fn full(dim: usize) -> Self {
        Subspace { basis: DMatrix::identity(dim, dim), tool_frame: false }
    }

    /// The span of the given axes (columns of the identity), e.g. `[0]` for Table II's
    /// force direction.
    pub fn axes(dim: usize, axes: &[usize]) -> Self {
        let mut basis = DMatrix::zeros(dim, axes.len());
        for (c, &a) in axes.iter().enumerate() {
            basis[(a, c)] = 1.0;
        }
        Subspace { basis, tool_frame: false }
    }

    /// Rotational rows in tool coordinates (T_IE of Table IV).
    pub fn in_tool_frame(mut self) -> Self {
        self.tool_frame = true;
        self
    }

    /// Number of controlled directions m.
    pub fn rows(&self) -> usize {
        self.basis.ncols()
    }

    /// Checks the shape and that the columns are orthonormal to 1e-9.
    pub fn check(&self, dim: usize) -> Result<(), String> {
        if self.basis.nrows() != dim {
            return Err(format!("S has {} rows, the task space {dim}", self.basis.nrows()));
        }
        if self.basis.ncols() == 0 || self.basis.ncols() > dim {
            return Err(format!("S has {} columns, expected 1 to {dim}", self.basis.ncols()));
        }
        if !self.basis.iter().all(|v| v.is_finite()) {
            return Err("S holds a non-finite number".into());
        }
        let gram = self.basis.tr_mul(&self.basis);
        let off = (gram - DMatrix::<f64>::identity(self.basis.ncols(), self.basis.ncols())).abs().max();
        if off > 1e-9 {
            return Err(format!("the columns of S are not orthonormal (‖SᵀS − I‖ = {off:.3e})"));
        }
        if self.tool_frame && dim != 6 {
            return Err("tool-frame rotational rows need a 6-dimensional Cartesian task".into());
        }
        Ok(())
    }

    /// Sᵀ as an m × dim matrix, with T_IE applied for rotation `r_ee` of the tool.
    pub fn transpose_at(&self, r_ee: &Rotation3<f64>) -> DMatrix<f64> {
        let mut st = self.basis.transpose();
        if self.tool_frame {
            // Sᵀ = S₀ᵀ T_IEᵀ: the rotational columns of S₀ᵀ times R_eeᵀ.
            let rotational = st.columns(3, 3) * r_ee.matrix().transpose();
            st.columns_mut(3, 3).copy_from(&rotational);
        }
        st
    }
}

/// Where σ_d is written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DesiredIn {
    /// In the full task space, then projected by Sᵀ (Table IV).
    #[default]
    Full,
    /// Directly in the subspace coordinates (Table II's 8 N for S = e_x).
    Subspace,
}

/// Where a force task gets its σ from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Feedback {
    /// The static model wrench/torque of identity (15): h = J^{T+} K (q_v − q).
    #[default]
    Model,
    /// The model wrench/torque without the IFC's damping torque, h = J^{T+}(K (q_v − q) −
    /// D q̇): eq. 4 balanced quasi-statically (M q̈ and C q̇ neglected). Identity (15) reads
    /// D q̇ as contact force whenever the robot moves, and J^{T+} D q̇ grows like 1/σ_min²
    /// near a singularity; this one does not. Needs [`RobotState::damping`].
    ModelDamped,
    /// The measured wrench (F/T sensor) or joint torques supplied in [`RobotState`].
    Measured,
}

/// The type of a task and what it acts on.
#[derive(Debug, Clone, PartialEq)]
pub enum TaskKind {
    /// ee pose of a frame at q_v (eq. 13–14). σ = [p; o], error as in [`pose_error`].
    Pose { frame: FrameId },
    /// Joint position q_v (eq. 12).
    JointPosition,
    /// Static wrench at a frame's origin (eq. 18–21), with J = J(q).
    Wrench { frame: FrameId, feedback: Feedback },
    /// Static joint torque (eq. 16–17).
    JointTorque { feedback: Feedback },
}

impl TaskKind {
    /// Where a force task gets its σ from; `None` for pose and joint-position tasks.
    pub fn feedback(&self) -> Option<Feedback> {
        match *self {
            TaskKind::Wrench { feedback, .. } | TaskKind::JointTorque { feedback } => Some(feedback),
            TaskKind::Pose { .. } | TaskKind::JointPosition => None,
        }
    }
}

/// A subtask as the paper's tables write it: type, σ_d, Λ, S, plus its priority.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskSpec {
    /// 1 = highest.
    pub priority: u32,
    /// Type and frame.
    pub kind: TaskKind,
    /// S.
    pub subspace: Subspace,
    /// Λ (m × m).
    pub gain: Gain,
    /// σ_d(t). For pose tasks: 6 entries [position; rotation vector], the rotation offsets
    /// composed onto the base orientation.
    pub desired: Trajectory,
    /// Whether σ_d is in full or subspace coordinates (pose tasks: always full).
    pub desired_in: DesiredIn,
    /// Add the rate Sᵀσ̇_d to λ. Off reproduces eq. 8 as written; on removes the lag of a
    /// moving σ_d.
    pub feedforward: bool,
}

/// What a task sees of the robot in one cycle.
#[derive(Debug, Clone, Copy)]
pub struct RobotState<'a> {
    /// Measured joint positions q.
    pub q: &'a [f64],
    /// Measured joint velocities q̇.
    pub qdot: &'a [f64],
    /// The virtual configuration q_v.
    pub q_v: &'a [f64],
    /// Diagonal of the IFC stiffness K (eq. 4).
    pub stiffness: &'a [f64],
    /// Diagonal of the IFC damping D (eq. 4), for [`Feedback::ModelDamped`]; may be empty
    /// for the other feedback sources.
    pub damping: &'a [f64],
    /// Measured external wrench at the task frame, world frame, [f; m] (for
    /// [`Feedback::Measured`]).
    pub measured_wrench: Option<[f64; 6]>,
    /// Measured external joint torques (for [`Feedback::Measured`]).
    pub measured_torque: Option<&'a [f64]>,
}

/// A task's linear map for one cycle.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskOutput {
    /// A, m × n.
    pub a: DMatrix<f64>,
    /// λ = Λσ̃ − η (+ Sᵀσ̇_d with feed-forward), m.
    pub lambda: DVector<f64>,
    /// σ̃ = σ_d − σ in subspace coordinates, m.
    pub error: DVector<f64>,
}

impl TaskSpec {
    /// Dimension of the full task space: 6 for Cartesian tasks, n for joint tasks.
    pub fn space_dim(&self, n: usize) -> usize {
        match self.kind {
            TaskKind::Pose { .. } | TaskKind::Wrench { .. } => 6,
            TaskKind::JointPosition | TaskKind::JointTorque { .. } => n,
        }
    }

    /// Checks the spec against a model; the message names the offending part.
    pub fn check(&self, model: &RobotModel) -> Result<(), String> {
        let n = model.dof();
        let dim = self.space_dim(n);
        if self.priority == 0 {
            return Err("priority 0 (1 is the highest)".into());
        }
        match self.kind {
            TaskKind::Pose { frame } | TaskKind::Wrench { frame, .. } if frame >= model.frames.len() => {
                return Err(format!("frame index {frame} is not in the model"));
            }
            _ => {}
        }
        self.subspace.check(dim).map_err(|e| format!("subspace: {e}"))?;
        let m = self.subspace.rows();
        self.gain.check(m).map_err(|e| format!("gain: {e}"))?;
        let desired_dim = match (&self.kind, self.desired_in) {
            (TaskKind::Pose { .. }, DesiredIn::Subspace) => return Err("desired: a pose task's σ_d is a full pose; write it in full coordinates".into()),
            (_, DesiredIn::Full) => dim,
            (_, DesiredIn::Subspace) => m,
        };
        self.desired.check(desired_dim).map_err(|e| format!("desired: {e}"))
    }

    /// The task variable now, in the coordinates σ_d is written in: what
    /// [`Base::Initial`] holds on to. For pose tasks [p; rotation vector] of x_v.
    pub fn current_value(&self, model: &RobotModel, state: &RobotState<'_>) -> DVector<f64> {
        let n = model.dof();
        let full = match self.kind {
            TaskKind::Pose { frame } => {
                let pose = frame_pose(model, &forward_kinematics(model, state.q_v), frame);
                return pose_vector(&pose);
            }
            TaskKind::JointPosition => DVector::from_column_slice(state.q_v),
            TaskKind::Wrench { frame, feedback } => {
                let placements = forward_kinematics(model, state.q);
                let j = jacobian(model, &placements, frame);
                measured_or_model_wrench(feedback, &pinv(&j.transpose()), state)
            }
            TaskKind::JointTorque { feedback } => measured_or_model_torque(feedback, state, n),
        };
        match self.desired_in {
            DesiredIn::Full => full,
            DesiredIn::Subspace => {
                let r_ee = self.tool_rotation(model, state);
                self.subspace.transpose_at(&r_ee) * full
            }
        }
    }

    fn tool_rotation(&self, model: &RobotModel, state: &RobotState<'_>) -> Rotation3<f64> {
        match self.kind {
            TaskKind::Pose { frame } if self.subspace.tool_frame => {
                frame_pose(model, &forward_kinematics(model, state.q_v), frame).rotation.to_rotation_matrix()
            }
            TaskKind::Wrench { frame, .. } if self.subspace.tool_frame => {
                frame_pose(model, &forward_kinematics(model, state.q), frame).rotation.to_rotation_matrix()
            }
            _ => Rotation3::identity(),
        }
    }

    /// A, λ and σ̃ at time `t` (since the task started), with `initial` the value
    /// [`TaskSpec::current_value`] gave at the start.
    pub fn evaluate(&self, model: &RobotModel, state: &RobotState<'_>, t: f64, initial: &DVector<f64>) -> TaskOutput {
        let n = model.dof();
        let stiffness = DVector::from_column_slice(state.stiffness);
        match self.kind {
            TaskKind::Pose { frame } => {
                let placements = forward_kinematics(model, state.q_v);
                let pose_v = frame_pose(model, &placements, frame);
                let j_v = jacobian(model, &placements, frame);
                let st = self.subspace.transpose_at(&pose_v.rotation.to_rotation_matrix());
                let (pose_d, twist_d) = self.desired_pose(t, initial);
                let error = st.clone() * pose_error(&pose_d, &pose_v);
                let mut lambda = self.gain.apply(&error);
                if self.feedforward {
                    lambda += &st * twist_d;
                }
                TaskOutput { a: st * j_v, lambda, error }
            }
            TaskKind::JointPosition => {
                let st = self.subspace.basis.transpose();
                let sigma = &st * DVector::from_column_slice(state.q_v);
                self.vector_task(st.clone(), &st, sigma, None, t, initial)
            }
            TaskKind::Wrench { frame, feedback } => {
                let placements = forward_kinematics(model, state.q);
                let pose = frame_pose(model, &placements, frame);
                let j = jacobian(model, &placements, frame);
                let j_dot = jacobian_derivative(model, &placements, state.qdot, frame);
                let st = self.subspace.transpose_at(&pose.rotation.to_rotation_matrix());
                let j_t_pinv = pinv(&j.transpose());
                let j_t_pinv_dot = pinv_derivative(&j.transpose(), &j_t_pinv, &j_dot.transpose());
                let a = &st * &j_t_pinv * DMatrix::from_diagonal(&stiffness);
                let a_dot = &st * j_t_pinv_dot * DMatrix::from_diagonal(&stiffness);
                let deflection = DVector::from_column_slice(state.q_v) - DVector::from_column_slice(state.q);
                let qdot = DVector::from_column_slice(state.qdot);
                let eta = &a_dot * deflection - &a * qdot;
                let sigma = &st * measured_or_model_wrench(feedback, &j_t_pinv, state);
                self.vector_task(a, &st, sigma, Some(eta), t, initial)
            }
            TaskKind::JointTorque { feedback } => {
                let st = self.subspace.basis.transpose();
                let a = &st * DMatrix::from_diagonal(&stiffness);
                let qdot = DVector::from_column_slice(state.qdot);
                let eta = -(&a * qdot);
                let sigma = &st * measured_or_model_torque(feedback, state, n);
                self.vector_task(a, &st, sigma, Some(eta), t, initial)
            }
        }
    }

    /// The common tail of the joint and force tasks (eq. 8 with eq. 24):
    /// σ̃ = σ_d − σ in subspace coordinates, λ = Λσ̃ − η (+ Sᵀσ̇_d with feed-forward).
    fn vector_task(&self, a: DMatrix<f64>, st: &DMatrix<f64>, sigma: DVector<f64>, eta: Option<DVector<f64>>, t: f64, initial: &DVector<f64>) -> TaskOutput {
        let sample = self.desired.sample(t, initial);
        let (sigma_d, rate_d) = self.in_subspace(st, sample.value, sample.rate);
        let error = sigma_d - sigma;
        let mut lambda = self.gain.apply(&error);
        if let Some(eta) = eta {
            lambda -= eta;
        }
        if self.feedforward {
            lambda += rate_d;
        }
        TaskOutput { a, lambda, error }
    }

    fn in_subspace(&self, st: &DMatrix<f64>, value: DVector<f64>, rate: DVector<f64>) -> (DVector<f64>, DVector<f64>) {
        match self.desired_in {
            DesiredIn::Full => (st * value, st * rate),
            DesiredIn::Subspace => (value, rate),
        }
    }

    /// Desired pose and twist at `t`: base pose (initial or constant [p; rotation vector])
    /// with the terms' offsets, positions added and rotation offsets composed on the left.
    pub fn desired_pose(&self, t: f64, initial: &DVector<f64>) -> (Isometry3<f64>, DVector<f64>) {
        let base = match &self.desired.base {
            Base::Constant(v) => v.clone(),
            Base::Initial => initial.clone(),
        };
        let offsets = Trajectory { base: Base::Constant(DVector::zeros(6)), terms: self.desired.terms.clone() }.sample(t, &base);
        let base_pose = pose_from_vector(&base);
        let offset_rotation = UnitQuaternion::from_scaled_axis(Vector3::new(offsets.value[3], offsets.value[4], offsets.value[5]));
        let pose = Isometry3::from_parts((base_pose.translation.vector + offsets.value.fixed_rows::<3>(0)).into(), offset_rotation * base_pose.rotation);
        (pose, offsets.rate)
    }
}

/// The pose error [p_d − p; rotation vector of R_d Rᵀ], world frame: the rotation vector
/// rather than fixed-angle differences, which are singular (section III-A leaves the
/// orientation representation open).
pub fn pose_error(desired: &Isometry3<f64>, actual: &Isometry3<f64>) -> DVector<f64> {
    let dp = desired.translation.vector - actual.translation.vector;
    let dr = (desired.rotation * actual.rotation.inverse()).scaled_axis();
    DVector::from_column_slice(&[dp.x, dp.y, dp.z, dr.x, dr.y, dr.z])
}

/// [p; rotation vector] of a pose.
pub fn pose_vector(pose: &Isometry3<f64>) -> DVector<f64> {
    let p = pose.translation.vector;
    let r = pose.rotation.scaled_axis();
    DVector::from_column_slice(&[p.x, p.y, p.z, r.x, r.y, r.z])
}

/// The pose whose [`pose_vector`] is `v`.
pub fn pose_from_vector(v: &DVector<f64>) -> Isometry3<f64> {
    Isometry3::from_parts(Vector3::new(v[0], v[1], v[2]).into(), UnitQuaternion::from_scaled_axis(Vector3::new(v[3], v[4], v[5])))
}

/// The static wrench that the IFC's deflection commands, h = J^{T+} K (q_v − q) (eq. 3 with
/// eq. 5 and identity 15).
pub fn model_wrench(jacobian: &DMatrix<f64>, stiffness: &[f64], q_v: &[f64], q: &[f64]) -> DVector<f64> {
    let tau = model_torque(stiffness, q_v, q);
    pinv(&jacobian.transpose()) * tau
}

/// The static torque τ = K (q_v − q) of eq. 5.
pub fn model_torque(stiffness: &[f64], q_v: &[f64], q: &[f64]) -> DVector<f64> {
    DVector::from_iterator(q.len(), stiffness.iter().zip(q_v).zip(q).map(|((k, qv), q)| k * (qv - q)))
}

/// The quasi-static torque the IFC applies without gravity, τ = K (q_v − q) − D q̇ (eq. 4
/// with M q̈ and C q̇ neglected): [`Feedback::ModelDamped`].
///
/// # Panics
/// When `damping` and `qdot` are not as long as `q`.
pub fn damped_model_torque(stiffness: &[f64], damping: &[f64], q_v: &[f64], q: &[f64], qdot: &[f64]) -> DVector<f64> {
    assert!(damping.len() == q.len() && qdot.len() == q.len(), "damping ({}) and q̇ ({}) must have the {} entries of q", damping.len(), qdot.len(), q.len());
    DVector::from_fn(q.len(), |i, _| stiffness[i] * (q_v[i] - q[i]) - damping[i] * qdot[i])
}

/// σ of a wrench task: the measured wrench, or the model wrench of `feedback` with the
/// J^{T+} the caller already has (it is the cycle's most expensive factor).
fn measured_or_model_wrench(feedback: Feedback, j_t_pinv: &DMatrix<f64>, state: &RobotState<'_>) -> DVector<f64> {
    match (feedback, state.measured_wrench) {
        (Feedback::Measured, Some(h)) => DVector::from_column_slice(&h),
        _ => j_t_pinv * model_torque_of(feedback, state),
    }
}

fn measured_or_model_torque(feedback: Feedback, state: &RobotState<'_>, n: usize) -> DVector<f64> {
    match (feedback, state.measured_torque) {
        (Feedback::Measured, Some(t)) => DVector::from_column_slice(&t[..n]),
        _ => model_torque_of(feedback, state),
    }
}

/// The model torque `feedback` asks for (identity 15's without a measurement).
fn model_torque_of(feedback: Feedback, state: &RobotState<'_>) -> DVector<f64> {
    match feedback {
        Feedback::ModelDamped => damped_model_torque(state.stiffness, state.damping, state.q_v, state.q, state.qdot),
        Feedback::Model | Feedback::Measured => model_torque(state.stiffness, state.q_v, state.q),
    }
}

/// Time derivative of the pseudo-inverse X⁺ of X(t), given X, X⁺ and Ẋ, valid while the
/// rank of X is constant (Golub & Pereyra 1973):
/// d(X⁺) = −X⁺ Ẋ X⁺ + X⁺ X⁺ᵀ Ẋᵀ (I − X X⁺) + (I − X⁺ X) Ẋᵀ X⁺ᵀ X⁺.
pub fn pinv_derivative(x: &DMatrix<f64>, x_pinv: &DMatrix<f64>, x_dot: &DMatrix<f64>) -> DMatrix<f64> {
    let (rows, cols) = x.shape();
    let left = DMatrix::<f64>::identity(rows, rows) - x * x_pinv;
    let right = DMatrix::<f64>::identity(cols, cols) - x_pinv * x;
    let xt_dot = x_dot.transpose();
    -(x_pinv * x_dot * x_pinv) + x_pinv * x_pinv.transpose() * &xt_dot * left + right * xt_dot * x_pinv.transpose() * x_pinv
}

/// A task together with the value its [`Base::Initial`] trajectory holds: the small piece
/// of state a subtask node keeps between cycles.
#[derive(Debug, Clone)]
pub struct Task {
    /// What the task is.
    pub spec: TaskSpec,
    /// σ at the first evaluation.
    pub initial: Option<DVector<f64>>,
}

impl Task {
    /// A task that has not yet seen the robot.
    pub fn new(spec: TaskSpec) -> Self {
        Task { spec, initial: None }
    }

    /// [`TaskSpec::evaluate`], capturing σ_init on the first call.
    pub fn evaluate(&mut self, model: &RobotModel, state: &RobotState<'_>, t: f64) -> TaskOutput {
        if self.initial.is_none() {
            self.initial = Some(self.spec.current_value(model, state));
        }
        let initial = self.initial.as_ref().expect("set above");
        self.spec.evaluate(model, state, t, initial)
    }
}
