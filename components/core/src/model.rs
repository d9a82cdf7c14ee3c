//! The robot model: a serial chain read from a URDF (section III-A).
//!
//! Like pinocchio, the model is plain data and every algorithm is a free function over it
//! (see [`crate::kinematics`]). Frames are expressed in the URDF root frame ("world" in
//! this crate); the scene decides where that root is mounted.

use nalgebra::{Isometry3, Matrix3, Translation3, Unit, UnitQuaternion, Vector3};
use std::fmt;

/// How a moving joint moves its child.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JointKind {
    /// Rotation about the axis; q in rad.
    Revolute,
    /// Translation along the axis; q in m.
    Prismatic,
}

/// Position, velocity and torque limits of one joint, from the URDF `<limit>` tag.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointLimits {
    /// Lowest position (rad or m); `-inf` for a continuous joint.
    pub lower: f64,
    /// Highest position (rad or m); `+inf` for a continuous joint.
    pub upper: f64,
    /// Largest speed |q̇| (rad/s or m/s); `+inf` when the URDF gives none.
    pub velocity: f64,
    /// Largest effort |τ| (Nm or N); `+inf` when the URDF gives none.
    pub effort: f64,
}

/// One moving joint of the chain.
#[derive(Debug, Clone)]
pub struct ChainJoint {
    /// The URDF joint name.
    pub name: String,
    /// Revolute or prismatic.
    pub kind: JointKind,
    /// Pose of the joint frame in the child frame of the previous moving joint (or the
    /// root), with every fixed joint in between folded in.
    pub origin: Isometry3<f64>,
    /// Unit axis in the joint frame.
    pub axis: Unit<Vector3<f64>>,
    /// Limits from the URDF.
    pub limits: JointLimits,
}

/// A named frame rigidly attached to the chain: every link of the chain is one.
#[derive(Debug, Clone)]
pub struct Frame {
    /// The URDF link name.
    pub name: String,
    /// Index of the last moving joint before this frame; `None` when the frame is fixed
    /// to the root.
    pub joint: Option<usize>,
    /// Pose of the frame in that joint's child frame (or in the root frame).
    pub offset: Isometry3<f64>,
}

/// Mass properties of one link, attached like a [`Frame`].
#[derive(Debug, Clone)]
pub struct Body {
    /// The URDF link name.
    pub link: String,
    /// Index of the last moving joint before this body; `None` when fixed to the root.
    pub joint: Option<usize>,
    /// Mass in kg.
    pub mass: f64,
    /// Centre of mass in the child frame of `joint` (or the root frame).
    pub com: Vector3<f64>,
    /// Inertia tensor about the centre of mass, in the axes of the child frame of `joint`.
    pub inertia: Matrix3<f64>,
}

/// Index of a frame in [`RobotModel::frames`].
pub type FrameId = usize;

/// A serial chain from a root link to a tip link.
#[derive(Debug, Clone)]
pub struct RobotModel {
    /// The URDF robot name.
    pub name: String,
    /// The root link of the chain; its frame is "world" for this model.
    pub root_link: String,
    /// The moving joints from root to tip.
    pub joints: Vec<ChainJoint>,
    /// Every link on the chain (root first, tip last), plus links fixed to them.
    pub frames: Vec<Frame>,
    /// Mass properties of every link moved by the chain, and of the root.
    pub bodies: Vec<Body>,
    /// The frame of the tip link, the default frame for tasks.
    pub tip: FrameId,
}

/// Why a URDF could not be turned into a [`RobotModel`].
#[derive(Debug, Clone, PartialEq)]
pub enum ModelError {
    /// The XML did not parse as a URDF.
    Parse(String),
    /// A link named by the caller or by a joint does not exist.
    UnknownLink(String),
    /// The tip link is not below the root link.
    NotAChain { root: String, tip: String },
    /// A joint type this crate does not model (floating, planar, spherical) on the chain.
    UnsupportedJoint { joint: String, kind: String },
    /// A joint axis of zero length, or a non-finite number.
    BadJoint { joint: String, reason: String },
    /// A link's inertial data is not physical.
    BadInertial { link: String, reason: String },
}

impl fmt::Display for ModelError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ModelError::Parse(e) => write!(f, "URDF does not parse: {e}"),
            ModelError::UnknownLink(l) => write!(f, "URDF has no link named '{l}'"),
            ModelError::NotAChain { root, tip } => {
                write!(f, "link '{tip}' is not below link '{root}' in the URDF tree")
            }
            ModelError::UnsupportedJoint { joint, kind } => {
                write!(f, "joint '{joint}' is of type {kind}, which a serial chain cannot hold")
            }
            ModelError::BadJoint { joint, reason } => write!(f, "joint '{joint}': {reason}"),
            ModelError::BadInertial { link, reason } => write!(f, "link '{link}': {reason}"),
        }
    }
}

impl std::error::Error for ModelError {}

fn isometry_of(pose: &urdf_rs::Pose) -> Isometry3<f64> {
    let [x, y, z] = pose.xyz.0;
    let [roll, pitch, yaw] = pose.rpy.0;
    // URDF rpy is fixed-axis roll, then pitch, then yaw: R = Rz(yaw) Ry(pitch) Rx(roll).
    Isometry3::from_parts(Translation3::new(x, y, z), UnitQuaternion::from_euler_angles(roll, pitch, yaw))
}

fn finite_pose(pose: &urdf_rs::Pose) -> bool {
    pose.xyz.0.iter().chain(pose.rpy.0.iter()).all(|v| v.is_finite())
}

impl RobotModel {
    /// Reads the chain from `root` (default: the URDF's root link) to `tip` (default: the
    /// deepest link when the tree is a single chain).
    pub fn from_urdf_str(urdf: &str, root: Option<&str>, tip: Option<&str>) -> Result<Self, ModelError> {
        let robot = urdf_rs::read_from_string(urdf).map_err(|e| ModelError::Parse(e.to_string()))?;
        Self::from_urdf(&robot, root, tip)
    }

    /// As [`RobotModel::from_urdf_str`], from a parsed URDF.
    pub fn from_urdf(robot: &urdf_rs::Robot, root: Option<&str>, tip: Option<&str>) -> Result<Self, ModelError> {
        let link_exists = |name: &str| robot.links.iter().any(|l| l.name == name);
        let parent_joint = |link: &str| robot.joints.iter().find(|j| j.child.link == link);
        let tree_root = robot
            .links
            .iter()
            .find(|l| parent_joint(&l.name).is_none())
            .map(|l| l.name.clone())
            .ok_or_else(|| ModelError::Parse("the URDF has no root link (every link has a parent)".into()))?;
        let root = root.map(str::to_owned).unwrap_or(tree_root);
        if !link_exists(&root) {
            return Err(ModelError::UnknownLink(root));
        }
        let tip = match tip {
            Some(t) => t.to_owned(),
            None => deepest_link(robot, &root),
        };
        if !link_exists(&tip) {
            return Err(ModelError::UnknownLink(tip));
        }

        // Walk up from the tip to the root, then replay the path downwards.
        let mut path = Vec::new();
        let mut link = tip.clone();
        while link != root {
            let joint = parent_joint(&link).ok_or_else(|| ModelError::NotAChain { root: root.clone(), tip: tip.clone() })?;
            path.push(joint);
            link = joint.parent.link.clone();
        }
        path.reverse();

        let mut joints: Vec<ChainJoint> = Vec::new();
        let mut frames = vec![Frame { name: root.clone(), joint: None, offset: Isometry3::identity() }];
        // Pose of the current link in the child frame of the last moving joint.
        let mut offset = Isometry3::identity();
        for j in &path {
            if !finite_pose(&j.origin) {
                return Err(ModelError::BadJoint { joint: j.name.clone(), reason: "origin is not finite".into() });
            }
            let origin = offset * isometry_of(&j.origin);
            let moving = match j.joint_type {
                urdf_rs::JointType::Fixed => None,
                urdf_rs::JointType::Revolute | urdf_rs::JointType::Continuous => Some(JointKind::Revolute),
                urdf_rs::JointType::Prismatic => Some(JointKind::Prismatic),
                ref other => return Err(ModelError::UnsupportedJoint { joint: j.name.clone(), kind: format!("{other:?}").to_lowercase() }),
            };
            match moving {
                None => offset = origin,
                Some(kind) => {
                    let axis = Vector3::from(j.axis.xyz.0);
                    if !(axis.norm() > 1e-12) || !axis.iter().all(|v| v.is_finite()) {
                        return Err(ModelError::BadJoint { joint: j.name.clone(), reason: format!("axis {:?} has no direction", j.axis.xyz.0) });
                    }
                    let limits = if j.joint_type == urdf_rs::JointType::Continuous {
                        JointLimits {
                            lower: f64::NEG_INFINITY,
                            upper: f64::INFINITY,
                            velocity: positive_or_inf(j.limit.velocity),
                            effort: positive_or_inf(j.limit.effort),
                        }
                    } else {
                        let (lower, upper) = (j.limit.lower, j.limit.upper);
                        if !(lower <= upper) {
                            return Err(ModelError::BadJoint { joint: j.name.clone(), reason: format!("lower limit {lower} is above upper limit {upper}") });
                        }
                        JointLimits { lower, upper, velocity: positive_or_inf(j.limit.velocity), effort: positive_or_inf(j.limit.effort) }
                    };
                    joints.push(ChainJoint { name: j.name.clone(), kind, origin, axis: Unit::new_normalize(axis), limits });
                    offset = Isometry3::identity();
                }
            }
            frames.push(Frame { name: j.child.link.clone(), joint: joints.len().checked_sub(1), offset });
        }

        // Links hanging off chain links by fixed joints (a tool, a sensor) are frames too.
        let mut i = 0;
        while i < frames.len() {
            let (name, joint, offset) = (frames[i].name.clone(), frames[i].joint, frames[i].offset);
            for j in robot.joints.iter().filter(|j| j.parent.link == name && j.joint_type == urdf_rs::JointType::Fixed) {
                if !frames.iter().any(|f| f.name == j.child.link) {
                    frames.push(Frame { name: j.child.link.clone(), joint, offset: offset * isometry_of(&j.origin) });
                }
            }
            i += 1;
        }

        let mut bodies = Vec::new();
        for frame in &frames {
            let link = robot.links.iter().find(|l| l.name == frame.name).expect("frame names come from links");
            let inertial = &link.inertial;
            let mass = inertial.mass.value;
            if !(mass >= 0.0) || !mass.is_finite() {
                return Err(ModelError::BadInertial { link: link.name.clone(), reason: format!("mass {mass} is not a non-negative number") });
            }
            if mass == 0.0 {
                continue;
            }
            let to_frame = frame.offset * isometry_of(&inertial.origin);
            let i = &inertial.inertia;
            let local = Matrix3::new(i.ixx, i.ixy, i.ixz, i.ixy, i.iyy, i.iyz, i.ixz, i.iyz, i.izz);
            let r = to_frame.rotation.to_rotation_matrix();
            bodies.push(Body {
                link: link.name.clone(),
                joint: frame.joint,
                mass,
                com: to_frame.translation.vector,
                inertia: r.matrix() * local * r.matrix().transpose(),
            });
        }

        let tip_id = frames.iter().position(|f| f.name == tip).expect("tip is on the path");
        Ok(RobotModel { name: robot.name.clone(), root_link: root, joints, frames, bodies, tip: tip_id })
    }

    /// Number of moving joints n.
    pub fn dof(&self) -> usize {
        self.joints.len()
    }

    /// The frame of a link by its URDF name.
    pub fn frame_id(&self, link: &str) -> Option<FrameId> {
        self.frames.iter().position(|f| f.name == link)
    }

    /// The joint names in chain order.
    pub fn joint_names(&self) -> Vec<String> {
        self.joints.iter().map(|j| j.name.clone()).collect()
    }

    /// Joint limits in chain order.
    pub fn limits(&self) -> Vec<JointLimits> {
        self.joints.iter().map(|j| j.limits).collect()
    }

    /// Total mass of every body moved by at least one joint.
    pub fn moving_mass(&self) -> f64 {
        self.bodies.iter().filter(|b| b.joint.is_some()).map(|b| b.mass).sum()
    }
}

fn positive_or_inf(v: f64) -> f64 {
    if v > 0.0 && v.is_finite() {
        v
    } else {
        f64::INFINITY
    }
}

/// The end of the longest path below `root` (ties: the first in URDF order).
fn deepest_link(robot: &urdf_rs::Robot, root: &str) -> String {
    fn depth_first(robot: &urdf_rs::Robot, link: &str, depth: usize, best: &mut (usize, String)) {
        if depth > best.0 {
            *best = (depth, link.to_owned());
        }
        for j in robot.joints.iter().filter(|j| j.parent.link == link) {
            depth_first(robot, &j.child.link, depth + 1, best);
        }
    }
    let mut best = (0, root.to_owned());
    depth_first(robot, root, 0, &mut best);
    best.1
}
