//! # strata-core
//!
//! The math of "A Practical Approach to Generalized Hierarchical Task Specification for
//! Indirect Force Controlled Robots": a robot model from URDF and its kinematics
//! (section III), the four task types of Table I in subspaces (sections IV and V-A), the
//! desired-value trajectories of section VI, and the strict hierarchy of eq. 26/27 with
//! joint limits (sections V-B and V-C), locked as in the paper or handled continuously
//! ([`joint_limits`]).
//!
//! Pure functions over plain data: no network, no threads, no clocks. Time enters as an
//! argument.

pub mod energy;
pub mod hierarchy;
pub mod joint_limits;
pub mod kinematics;
pub mod linalg;
pub mod model;
pub mod paper;
pub mod tasks;
pub mod trajectory;

pub use hierarchy::{solve, stack_levels, HierarchyOptions, Level, LevelReport, LimitHandling, Method, Solution, TaskRows};
pub use model::{JointLimits, RobotModel};
pub use tasks::{DesiredIn, Feedback, Gain, RobotState, Subspace, Task, TaskKind, TaskOutput, TaskSpec};
pub use trajectory::{Base, Term, Trajectory};
