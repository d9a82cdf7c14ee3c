//! The message types. Field order is wire order: reordering, inserting or
//! retyping a field changes the bytes and needs a new `SCHEMA_VERSION`.
//!
//! Every `Vec` field is deserialized through [`bounded_vec`] so that a length
//! prefix that cannot possibly fit the decode limit is refused up front.

use serde::{Deserialize, Serialize};

use crate::codec::bounded_vec;

/// A dense matrix of `f64`, row-major: element (r, c) is `data[r * cols + c]`.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct Matrix {
    /// Number of rows.
    pub rows: u32,
    /// Number of columns.
    pub cols: u32,
    /// `rows * cols` numbers, row after row.
    #[serde(deserialize_with = "bounded_vec")]
    pub data: Vec<f64>,
}

impl Matrix {
    /// A `rows × cols` matrix of zeros.
    pub fn zeros(rows: u32, cols: u32) -> Matrix {
        Matrix { rows, cols, data: vec![0.0; rows as usize * cols as usize] }
    }

    /// A matrix from row-major data; fails if `data.len() != rows * cols`.
    pub fn from_row_major(rows: u32, cols: u32, data: Vec<f64>) -> Result<Matrix, crate::Invalid> {
        let m = Matrix { rows, cols, data };
        crate::check::shape("matrix", &m)?;
        Ok(m)
    }

    /// A matrix from a slice of equally long rows; fails on ragged rows.
    ///
    /// An empty slice gives a 0×0 matrix.
    pub fn from_rows<R: AsRef<[f64]>>(rows: &[R]) -> Result<Matrix, crate::Invalid> {
        let cols = rows.first().map_or(0, |r| r.as_ref().len());
        let mut data = Vec::with_capacity(rows.len() * cols);
        for (i, r) in rows.iter().enumerate() {
            let r = r.as_ref();
            if r.len() != cols {
                return Err(crate::Invalid::Length { field: format!("row {i}"), found: r.len(), expected: cols });
            }
            data.extend_from_slice(r);
        }
        let dim =
            |n: usize, what: &str| u32::try_from(n).map_err(|_| crate::Invalid::TooLarge { field: format!("matrix {what}"), found: n, max: u32::MAX as usize });
        Ok(Matrix { rows: dim(rows.len(), "rows")?, cols: dim(cols, "columns")?, data })
    }

    /// Element (r, c), or `None` when out of range or when `data` is too short.
    pub fn get(&self, r: usize, c: usize) -> Option<f64> {
        if r >= self.rows as usize || c >= self.cols as usize {
            return None;
        }
        self.data.get(r * self.cols as usize + c).copied()
    }

    /// Row `r` as a slice, or `None` when out of range or when `data` is too short.
    pub fn row(&self, r: usize) -> Option<&[f64]> {
        if r >= self.rows as usize {
            return None;
        }
        let cols = self.cols as usize;
        self.data.get(r * cols..(r + 1) * cols)
    }
}

#[cfg(feature = "nalgebra")]
impl Matrix {
    /// The wire form of a dense matrix (row-major); dimensions past `u32::MAX` are not
    /// representable and panic.
    pub fn from_dmatrix(m: &nalgebra::DMatrix<f64>) -> Matrix {
        let dim = |n: usize| u32::try_from(n).expect("a matrix dimension fits in u32");
        Matrix { rows: dim(m.nrows()), cols: dim(m.ncols()), data: m.transpose().as_slice().to_vec() }
    }

    /// The dense matrix of a wire matrix. `data` must hold `rows × cols` numbers (checked
    /// by [`Matrix::check`] on receipt); a shorter one panics.
    pub fn to_dmatrix(&self) -> nalgebra::DMatrix<f64> {
        nalgebra::DMatrix::from_row_slice(self.rows as usize, self.cols as usize, &self.data)
    }
}

/// A rigid pose in the world frame.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct Pose {
    /// Position in metres.
    pub position: [f64; 3],
    /// Orientation as a unit quaternion `[x, y, z, w]` (scalar last).
    pub orientation: [f64; 4],
}

impl Pose {
    /// The identity pose: at the origin, not rotated.
    pub const IDENTITY: Pose = Pose { position: [0.0; 3], orientation: [0.0, 0.0, 0.0, 1.0] };
}

#[cfg(feature = "nalgebra")]
impl Pose {
    /// The pose of an isometry (quaternion scalar last, as on the wire).
    pub fn from_isometry(iso: &nalgebra::Isometry3<f64>) -> Pose {
        let q = iso.rotation.coords; // nalgebra stores [x, y, z, w] too
        Pose { position: iso.translation.vector.into(), orientation: [q.x, q.y, q.z, q.w] }
    }

    /// The rotation; the quaternion is normalised, so a slightly denormalised one on the
    /// wire still gives a rotation.
    pub fn rotation(&self) -> nalgebra::UnitQuaternion<f64> {
        let [x, y, z, w] = self.orientation;
        nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z))
    }

    /// This pose as an isometry.
    pub fn isometry(&self) -> nalgebra::Isometry3<f64> {
        nalgebra::Isometry3::from_parts(nalgebra::Vector3::from(self.position).into(), self.rotation())
    }
}

/// The robot's state at one hardware tick, published on `strata/{robot}/state`.
///
/// `n` is the number of joints; every joint vector has length `n` and both
/// Jacobians are 6×n.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct State {
    /// Tick counter, increasing by one per tick.
    pub seq: u64,
    /// Hardware time in seconds.
    pub time: f64,
    /// `seq` of the [`Command`] whose `q_v` the measured motion (`q`, `qdot`,
    /// `tau_measured`, `wrench`) ran under; [`State::NO_COMMAND`] before any was applied.
    pub command_seq: u64,
    /// Measured joint positions (rad).
    #[serde(deserialize_with = "bounded_vec")]
    pub q: Vec<f64>,
    /// Measured joint velocities (rad/s).
    #[serde(deserialize_with = "bounded_vec")]
    pub qdot: Vec<f64>,
    /// Virtual joint positions the impedance controller pulled towards while the
    /// measured motion ran (rad): the set point applied at the tick before this one.
    #[serde(deserialize_with = "bounded_vec")]
    pub q_v: Vec<f64>,
    /// Measured joint torques (N m).
    #[serde(deserialize_with = "bounded_vec")]
    pub tau_measured: Vec<f64>,
    /// External wrench at the tool origin, world frame: `[fx, fy, fz, mx, my, mz]`
    /// in N and N m.
    pub wrench: [f64; 6],
    /// Tool pose at `q`.
    pub tool_pose: Pose,
    /// Tool pose at `q_v`.
    pub tool_pose_virtual: Pose,
    /// Tool Jacobian at `q`: 6×n, twist `[v; ω]`, world-aligned, at the tool origin.
    pub jacobian: Matrix,
    /// Tool Jacobian at `q_v`, same convention as `jacobian`.
    pub jacobian_virtual: Matrix,
    /// Bit set of [`State::HOLD`], [`State::COMMAND_REJECTED`],
    /// [`State::TORQUE_SATURATED`], [`State::AT_JOINT_LIMIT`],
    /// [`State::SETPOINT_LIMITED`], [`State::REFLEX`], [`State::LINK_DEGRADED`] and
    /// [`State::ENERGY_LIMITED`]. Unassigned bits are sent as 0 and ignored by
    /// receivers, so new flags need no version bump.
    pub flags: u32,
    /// The hardware's clock when it published this State: nanoseconds since the Unix
    /// epoch (0: unknown). Receivers compare it only with other States of the same
    /// hardware (how much later than the others this one arrives), never with their own
    /// clock, so hosts need no synchronised clocks.
    pub sent_ns: u64,
}

impl State {
    /// `command_seq` before the first command was applied.
    pub const NO_COMMAND: u64 = u64::MAX;
    /// Flag: the watchdog is holding the last `q_v` with zero velocity.
    pub const HOLD: u32 = 1;
    /// Flag: a [`Command`] was refused (wrong length, non-finite, over limit) before the
    /// set point this State carries was applied.
    pub const COMMAND_REJECTED: u32 = 2;
    /// Flag: at least one joint torque was clipped to its limit.
    pub const TORQUE_SATURATED: u32 = 4;
    /// Flag: at least one joint is at its position limit.
    pub const AT_JOINT_LIMIT: u32 = 8;
    /// Flag: the applied set point was limited to the hardware's q̇_v / q̈_v bounds or
    /// its spring-energy bound (then [`State::ENERGY_LIMITED`] too): the `q_v` this State
    /// carries is not the one its Command asked for.
    pub const SETPOINT_LIMITED: u32 = 16;
    /// Flag: the robot stopped itself (a real arm's reflex: a limit, a collision, lost
    /// packets); the State also says HOLD, and q_v is the measured q until it is recovered.
    pub const REFLEX: u32 = 32;
    /// Flag: the link to the robot is losing packets (a real arm during a motion: its
    /// share of the last 100 set points that arrived in time is below the adapter's
    /// `link_degraded_below`, default 0.9).
    pub const LINK_DEGRADED: u32 = 64;
    /// Flag: the hardware's bound on the energy ½ (q_v − q)ᵀ K (q_v − q) of its joint
    /// impedance controller's spring pulled the applied set point towards q (an adapter
    /// configured with one, e.g. `max_spring_energy_j` of strata lwr-sim); always with
    /// [`State::SETPOINT_LIMITED`].
    pub const ENERGY_LIMITED: u32 = 128;

    /// Whether every bit of `flag` is set in `flags`.
    pub fn has_flag(&self, flag: u32) -> bool {
        self.flags & flag == flag
    }
}

/// The combiner's answer to one [`State`], published on `strata/{robot}/command`.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct Command {
    /// `seq` of the State this command answers.
    pub seq: u64,
    /// Virtual joint positions to apply (rad), length n.
    #[serde(deserialize_with = "bounded_vec")]
    pub q_v: Vec<f64>,
    /// Virtual joint velocities (rad/s), length n.
    #[serde(deserialize_with = "bounded_vec")]
    pub qdot_v: Vec<f64>,
    /// The id of the combiner that sent it, as in its liveliness token
    /// `strata/{robot}/alive/combiner/{combiner_id}`: the hardware applies the Commands
    /// of one live combiner at a time.
    pub combiner_id: String,
}

/// One subtask's rows for one cycle, published on `strata/{robot}/tasks/{task_id}`:
/// the task asks for `a · q̇_v = lambda`.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct Contribution {
    /// The task's id; also the last chunk of its key expression.
    pub task_id: String,
    /// Priority level, 1 = highest; equal priorities stack into one level.
    pub priority: u32,
    /// `seq` of the State this contribution answers.
    pub state_seq: u64,
    /// The task matrix A, m×n.
    pub a: Matrix,
    /// The desired task velocity λ, length m.
    #[serde(deserialize_with = "bounded_vec")]
    pub lambda: Vec<f64>,
    /// The task error norm, for diagnostics only.
    pub error_norm: f64,
}

/// What an estimator believes the grasped object's motion is constrained to.
///
/// Wire: `u32` variant index, in declaration order (0, 1, 2).
#[derive(Serialize, Deserialize, Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ConstraintKind {
    /// Not (yet) identified. Index 0.
    Unknown,
    /// Moves along a line (a drawer). Index 1.
    Prismatic,
    /// Turns about an axis (a door). Index 2.
    Revolute,
}

/// An estimated motion constraint, published on
/// `strata/{robot}/constraint/{estimator_id}`.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct Constraint {
    /// Estimate counter, increasing with every estimate: `strata estimator` publishes one
    /// estimate per State and uses that State's seq, so that a task can tell which cycle
    /// an estimate answers.
    pub seq: u64,
    /// The estimator's id; also the last chunk of its key expression.
    pub estimator_id: String,
    /// The kind of constraint.
    pub kind: ConstraintKind,
    /// Unit direction of allowed motion at the tool, world frame.
    pub direction: [f64; 3],
    /// Confidence in the estimate, 0 (none) to 1 (certain).
    pub confidence: f64,
    /// For `Revolute`: a point on the axis (m, world). Zero otherwise.
    pub axis_point: [f64; 3],
    /// For `Revolute`: unit axis direction (world). Zero otherwise.
    pub axis_direction: [f64; 3],
    /// For `Revolute`: distance from the axis to the tool (m). Zero otherwise.
    pub radius: f64,
    /// Bit set of [`Constraint::AT_END`]. Unassigned bits are sent as 0 and ignored by
    /// receivers, so new flags need no version bump.
    pub flags: u32,
}

impl Constraint {
    /// The mechanism has reached the end of its travel: it stopped while the pull along
    /// `direction` rose (an end stop, or a spring it cannot be pulled past). A task that
    /// pulls along `direction` should go to a holding force.
    pub const AT_END: u32 = 1;

    /// Whether [`Constraint::AT_END`] is set.
    pub fn at_end(&self) -> bool {
        self.flags & Constraint::AT_END != 0
    }
}

/// One active task as the combiner saw it in a cycle (part of [`Status`]).
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct TaskStatus {
    /// The task's id.
    pub task_id: String,
    /// Its priority level.
    pub priority: u32,
    /// Number of rows (m) it contributed.
    pub rows: u32,
    /// Rank of its rows after projection onto the nullspace of every higher level (eq.
    /// 26): how many of its directions can act; 0 = it has no effect.
    pub projected_rank: u32,
    /// How many cycles old its newest contribution was.
    pub age_cycles: u32,
    /// ‖A_i q̇_v − λ_i‖ after combination.
    pub residual: f64,
    /// The error norm the task reported.
    pub error_norm: f64,
}

/// Refused inputs from one task (part of [`Status`]).
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct Rejection {
    /// The task whose input was refused.
    pub task_id: String,
    /// The most recent reason, human-readable.
    pub reason: String,
    /// How many of its inputs were refused so far.
    pub count: u64,
}

/// Combiner diagnostics, published on `strata/{robot}/status` (at least 10 Hz).
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct Status {
    /// Status counter, increasing by one per status message.
    pub seq: u64,
    /// Cycles combined so far.
    pub cycles: u64,
    /// Latency of the latest cycle, State received to Command published (ns).
    pub latency_ns: u64,
    /// Compute time of the latest cycle (ns).
    pub compute_ns: u64,
    /// Cycles whose deadline was missed so far.
    pub deadline_misses: u64,
    /// The tasks combined in the latest cycle.
    #[serde(deserialize_with = "bounded_vec")]
    pub tasks: Vec<TaskStatus>,
    /// Inputs refused so far, over all tasks.
    pub rejected_total: u64,
    /// Refused inputs per task.
    #[serde(deserialize_with = "bounded_vec")]
    pub rejected: Vec<Rejection>,
}

/// One contribution the combiner took into a cycle, as it reported its task's error (part
/// of [`TaskErrors`]).
#[derive(Serialize, Deserialize, Debug, Clone, Copy, PartialEq)]
pub struct TaskError {
    /// The task: an index into [`TaskErrors::task_ids`].
    pub task: u32,
    /// The contribution's priority level.
    pub priority: u32,
    /// The State the contribution answers.
    pub state_seq: u64,
    /// The error norm ‖σ̃_i‖ the task reported with it.
    pub error_norm: f64,
}

/// The tasks' error norms as the combiner combined them, published on
/// `strata/{robot}/task_errors` with every Status (and sooner when many are waiting):
/// each contribution that entered a cycle, once, in the order combined, since the
/// message before. A contribution no cycle took (refused, replaced by the task's next one
/// before a cycle used it, too old for the live set) is not in it; one late for its own
/// cycle that stood in for a later one is, under the State it answers.
///
/// One message per Status period instead of every Contribution: an observer that reads
/// the tasks' errors (the launcher's metrics and plots) is not one more receiver of every
/// task's sample on the cycle's path (docs/ARCHITECTURE.md §8).
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct TaskErrors {
    /// Counter, increasing by one per message of this combiner.
    pub seq: u64,
    /// The id of the combiner's liveliness token.
    pub combiner_id: String,
    /// The task ids the entries name, each once.
    #[serde(deserialize_with = "bounded_vec")]
    pub task_ids: Vec<String>,
    /// One per contribution combined, oldest first.
    #[serde(deserialize_with = "bounded_vec")]
    pub entries: Vec<TaskError>,
}

/// The contact wrench on one simulated object (part of [`Truth`]).
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct ContactTruth {
    /// The object's name in the scene.
    pub object: String,
    /// Force exerted on the object by the robot, world frame (N).
    pub force: [f64; 3],
    /// Torque exerted on the object by the robot, world frame (N m).
    pub torque: [f64; 3],
}

/// The joint coordinate of one articulated object, e.g. a door (part of [`Truth`]).
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct ObjectJointTruth {
    /// The object's name in the scene.
    pub object: String,
    /// Joint position (rad or m).
    pub position: f64,
    /// Joint velocity (rad/s or m/s).
    pub velocity: f64,
}

/// Simulator ground truth, published on `strata/{robot}/truth`; for evaluation
/// only, never for control.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct Truth {
    /// The State seq this truth belongs to.
    pub seq: u64,
    /// Simulation time in seconds.
    pub time: f64,
    /// True tool pose.
    pub tool_pose: Pose,
    /// Contact wrenches, one per touched object.
    #[serde(deserialize_with = "bounded_vec")]
    pub contacts: Vec<ContactTruth>,
    /// Articulated object coordinates.
    #[serde(deserialize_with = "bounded_vec")]
    pub objects: Vec<ObjectJointTruth>,
}

/// The robot description, served by the hardware node's queryable on
/// `strata/{robot}/model`.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct Model {
    /// The robot name, as in the key expressions.
    pub robot: String,
    /// The full URDF text.
    pub urdf: String,
    /// The URDF link the kinematic chain starts from.
    pub base_link: String,
    /// The URDF link whose origin is the tool frame.
    pub tool_link: String,
    /// Names of the n actuated joints, in the order of every joint vector.
    #[serde(deserialize_with = "bounded_vec")]
    pub joint_names: Vec<String>,
    /// Pose of `base_link` in the world.
    pub base_pose: Pose,
    /// Joint impedance stiffness K per joint (N m/rad).
    #[serde(deserialize_with = "bounded_vec")]
    pub stiffness: Vec<f64>,
    /// Joint impedance damping per joint (N m s/rad).
    #[serde(deserialize_with = "bounded_vec")]
    pub damping: Vec<f64>,
    /// Hardware tick rate (Hz).
    pub rate_hz: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[cfg(feature = "nalgebra")]
    #[test]
    fn a_dense_matrix_goes_to_the_wire_row_major_and_back() {
        let m = nalgebra::DMatrix::from_row_slice(2, 3, &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        let wire = Matrix::from_dmatrix(&m);
        assert_eq!((wire.rows, wire.cols), (2, 3));
        assert_eq!(wire.data, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0], "row-major: element (r, c) at r·cols + c");
        assert_eq!(wire.get(1, 0), Some(m[(1, 0)]));
        assert_eq!(wire.to_dmatrix(), m);
    }

    #[cfg(feature = "nalgebra")]
    #[test]
    fn a_pose_turns_into_the_isometry_it_names_and_back() {
        // 90° about z, scalar last on the wire: sin 45° = cos 45°.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let pose = Pose { position: [1.0, 2.0, 3.0], orientation: [0.0, 0.0, h, h] };
        let iso = pose.isometry();
        let x = iso * nalgebra::Point3::new(1.0, 0.0, 0.0);
        assert!((x - nalgebra::Point3::new(1.0, 3.0, 3.0)).norm() < 1e-12, "x axis goes to +y, then is moved: {x}");
        let back = Pose::from_isometry(&iso);
        assert_eq!(back.position, pose.position);
        for (a, b) in back.orientation.iter().zip(pose.orientation) {
            assert!((a - b).abs() < 1e-15, "{:?}", back.orientation);
        }
    }

    #[test]
    fn matrix_helpers() {
        let m = Matrix::from_rows(&[[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]).unwrap();
        assert_eq!((m.rows, m.cols), (2, 3));
        assert_eq!(m.get(1, 0), Some(4.0));
        assert_eq!(m.get(2, 0), None);
        assert_eq!(m.get(0, 3), None);
        assert_eq!(m.row(1), Some(&[4.0, 5.0, 6.0][..]));
        assert_eq!(Matrix::zeros(6, 7).data.len(), 42);
        assert!(Matrix::from_rows(&[vec![1.0], vec![1.0, 2.0]]).is_err());
        assert_eq!(Matrix::from_rows::<[f64; 0]>(&[]).unwrap(), Matrix::zeros(0, 0));
        assert!(Matrix::from_row_major(2, 2, vec![1.0; 3]).is_err());
        // A malformed matrix must not make get/row panic.
        let short = Matrix { rows: 2, cols: 2, data: vec![1.0] };
        assert_eq!(short.get(1, 1), None);
        assert_eq!(short.row(1), None);
    }

    #[test]
    fn state_flags() {
        let mut s = crate::State {
            seq: 0,
            time: 0.0,
            command_seq: State::NO_COMMAND,
            q: vec![],
            qdot: vec![],
            q_v: vec![],
            tau_measured: vec![],
            wrench: [0.0; 6],
            tool_pose: Pose::IDENTITY,
            tool_pose_virtual: Pose::IDENTITY,
            jacobian: Matrix::zeros(6, 0),
            jacobian_virtual: Matrix::zeros(6, 0),
            flags: State::HOLD | State::AT_JOINT_LIMIT,
            sent_ns: 0,
        };
        assert!(s.has_flag(State::HOLD));
        assert!(!s.has_flag(State::COMMAND_REJECTED));
        s.flags = 0;
        assert!(!s.has_flag(State::HOLD));
    }
}
