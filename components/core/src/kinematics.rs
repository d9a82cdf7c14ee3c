//! Forward kinematics, the geometric Jacobian (eq. 1), its time derivative, and gravity
//! torques g(q) of eq. 4, as free functions over a [`RobotModel`].
//!
//! Conventions: every vector is in the root ("world") frame; a twist is [v; ω] with v the
//! velocity of the frame origin; a Jacobian is 6×n with that row order.

use crate::model::{FrameId, JointKind, RobotModel};
use nalgebra::{DMatrix, DVector, Isometry3, Translation3, UnitQuaternion, Vector3};

/// Joint placements for one configuration: the output of [`forward_kinematics`].
#[derive(Debug, Clone)]
pub struct Placements {
    /// World pose of each joint's child frame (joint motion included).
    pub child: Vec<Isometry3<f64>>,
    /// World axis of each joint.
    pub axis: Vec<Vector3<f64>>,
    /// World position of each joint frame origin (a point on the axis).
    pub origin: Vec<Vector3<f64>>,
}

/// Places every joint of the chain for configuration `q` (length n).
pub fn forward_kinematics(model: &RobotModel, q: &[f64]) -> Placements {
    assert_eq!(q.len(), model.dof(), "q has {} entries, the model {} joints", q.len(), model.dof());
    let n = model.dof();
    let mut placements = Placements { child: Vec::with_capacity(n), axis: Vec::with_capacity(n), origin: Vec::with_capacity(n) };
    let mut parent = Isometry3::identity();
    for (joint, &qi) in model.joints.iter().zip(q) {
        let frame = parent * joint.origin;
        let motion = match joint.kind {
            JointKind::Revolute => Isometry3::from_parts(Translation3::identity(), UnitQuaternion::from_axis_angle(&joint.axis, qi)),
            JointKind::Prismatic => Isometry3::from_parts(Translation3::from(joint.axis.into_inner() * qi), UnitQuaternion::identity()),
        };
        placements.axis.push(frame.rotation * joint.axis.into_inner());
        placements.origin.push(frame.translation.vector);
        parent = frame * motion;
        placements.child.push(parent);
    }
    placements
}

/// World pose of a frame, given the placements of its configuration.
pub fn frame_pose(model: &RobotModel, placements: &Placements, frame: FrameId) -> Isometry3<f64> {
    let f = &model.frames[frame];
    match f.joint {
        Some(j) => placements.child[j] * f.offset,
        None => f.offset,
    }
}

/// World pose of a frame at configuration `q`.
pub fn pose(model: &RobotModel, q: &[f64], frame: FrameId) -> Isometry3<f64> {
    frame_pose(model, &forward_kinematics(model, q), frame)
}

/// Geometric Jacobian of the point `point` (world coordinates) rigidly attached after
/// joint `last` (inclusive): columns past `last` are zero.
fn point_jacobian(model: &RobotModel, placements: &Placements, last: Option<usize>, point: &Vector3<f64>) -> DMatrix<f64> {
    let mut jac = DMatrix::zeros(6, model.dof());
    let Some(last) = last else { return jac };
    for i in 0..=last {
        let z = placements.axis[i];
        let column = match model.joints[i].kind {
            JointKind::Revolute => {
                let v = z.cross(&(point - placements.origin[i]));
                [v.x, v.y, v.z, z.x, z.y, z.z]
            }
            JointKind::Prismatic => [z.x, z.y, z.z, 0.0, 0.0, 0.0],
        };
        jac.column_mut(i).copy_from_slice(&column);
    }
    jac
}

/// Geometric Jacobian J(q) of a frame: the twist [v; ω] of its origin is J q̇ (eq. 1).
pub fn jacobian(model: &RobotModel, placements: &Placements, frame: FrameId) -> DMatrix<f64> {
    let p = frame_pose(model, placements, frame).translation.vector;
    point_jacobian(model, placements, model.frames[frame].joint, &p)
}

/// Time derivative J̇(q, q̇) of [`jacobian`].
///
/// With ω_i the angular velocity of the link carrying joint axis z_i and ṗ_i the velocity
/// of the axis point, a revolute column [z_i × (p − p_i); z_i] has derivative
/// [ż_i × (p − p_i) + z_i × (ṗ − ṗ_i); ż_i] with ż_i = ω_i × z_i; a prismatic column
/// [z_i; 0] has [ż_i; 0].
pub fn jacobian_derivative(model: &RobotModel, placements: &Placements, qdot: &[f64], frame: FrameId) -> DMatrix<f64> {
    let n = model.dof();
    assert_eq!(qdot.len(), n, "q̇ has {} entries, the model {} joints", qdot.len(), n);
    let mut jdot = DMatrix::zeros(6, n);
    let Some(last) = model.frames[frame].joint else { return jdot };
    let p = frame_pose(model, placements, frame).translation.vector;

    // Velocity of a world point attached after joint `upto` (exclusive), and the angular
    // velocity of the link before joint `upto`.
    let point_velocity = |point: &Vector3<f64>, upto: usize| -> Vector3<f64> {
        (0..upto).fold(Vector3::zeros(), |acc, j| {
            let z = placements.axis[j];
            acc + match model.joints[j].kind {
                JointKind::Revolute => z.cross(&(point - placements.origin[j])) * qdot[j],
                JointKind::Prismatic => z * qdot[j],
            }
        })
    };
    let p_dot = point_velocity(&p, last + 1);
    let mut omega = Vector3::zeros();
    // `i` walks four parallel arrays (axes, origins, joints, q̇) and a column of J̇.
    #[allow(clippy::needless_range_loop)]
    for i in 0..=last {
        let z = placements.axis[i];
        let z_dot = omega.cross(&z);
        let column = match model.joints[i].kind {
            JointKind::Revolute => {
                let pi_dot = point_velocity(&placements.origin[i], i);
                let r = p - placements.origin[i];
                let v = z_dot.cross(&r) + z.cross(&(p_dot - pi_dot));
                [v.x, v.y, v.z, z_dot.x, z_dot.y, z_dot.z]
            }
            JointKind::Prismatic => [z_dot.x, z_dot.y, z_dot.z, 0.0, 0.0, 0.0],
        };
        jdot.column_mut(i).copy_from_slice(&column);
        if model.joints[i].kind == JointKind::Revolute {
            omega += z * qdot[i];
        }
    }
    jdot
}

/// Standard gravity in the root frame of an upright robot, m/s².
pub const GRAVITY: Vector3<f64> = Vector3::new(0.0, 0.0, -9.81);

/// Joint torques g(q) that hold the chain against `gravity` (eq. 4): g = −Σ_b J_b,vᵀ m_b g,
/// with J_b,v the translational Jacobian of body b's centre of mass.
pub fn gravity_torques(model: &RobotModel, placements: &Placements, gravity: &Vector3<f64>) -> DVector<f64> {
    let n = model.dof();
    let mut tau = DVector::zeros(n);
    for body in &model.bodies {
        let Some(last) = body.joint else { continue };
        let com = placements.child[last] * nalgebra::Point3::from(body.com);
        let weight = gravity * body.mass;
        for i in 0..=last {
            let z = placements.axis[i];
            let v = match model.joints[i].kind {
                JointKind::Revolute => z.cross(&(com.coords - placements.origin[i])),
                JointKind::Prismatic => z,
            };
            tau[i] -= v.dot(&weight);
        }
    }
    tau
}

/// Potential energy U(q) = −Σ_b m_b gᵀ c_b, whose gradient is [`gravity_torques`].
pub fn potential_energy(model: &RobotModel, placements: &Placements, gravity: &Vector3<f64>) -> f64 {
    model
        .bodies
        .iter()
        .map(|b| {
            let com = match b.joint {
                Some(j) => placements.child[j] * nalgebra::Point3::from(b.com),
                None => nalgebra::Point3::from(b.com),
            };
            -b.mass * gravity.dot(&com.coords)
        })
        .sum()
}

/// Joint-space inertia matrix M(q) = Σ_b m_b J_b,vᵀ J_b,v + J_b,ωᵀ I_b J_b,ω, with J_b the
/// Jacobian of body b's centre of mass and I_b its inertia in world axes; ½ q̇ᵀ M q̇ is
/// the kinetic energy.
pub fn joint_space_inertia(model: &RobotModel, placements: &Placements) -> DMatrix<f64> {
    let n = model.dof();
    let mut m = DMatrix::zeros(n, n);
    for body in &model.bodies {
        let Some(last) = body.joint else { continue };
        let frame = placements.child[last];
        let com = (frame * nalgebra::Point3::from(body.com)).coords;
        let r = frame.rotation.to_rotation_matrix();
        let inertia = r.matrix() * body.inertia * r.matrix().transpose();
        // Linear and angular velocity of the body per unit velocity of each joint.
        let columns: Vec<(Vector3<f64>, Vector3<f64>)> = (0..=last)
            .map(|i| {
                let z = placements.axis[i];
                match model.joints[i].kind {
                    JointKind::Revolute => (z.cross(&(com - placements.origin[i])), z),
                    JointKind::Prismatic => (z, Vector3::zeros()),
                }
            })
            .collect();
        for (i, (vi, wi)) in columns.iter().enumerate() {
            for (j, (vj, wj)) in columns.iter().enumerate() {
                m[(i, j)] += body.mass * vi.dot(vj) + wi.dot(&(inertia * wj));
            }
        }
    }
    m
}
