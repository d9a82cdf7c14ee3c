//! The robot as ROS 2 sees it: joint states, the transforms of every link (as
//! robot_state_publisher would publish them), and the tool's wrench, all from a State and
//! the Model the hardware serves.
//!
//! Frames: `world` (Foxglove's and RViz's fixed frame) → the chain's base link (the
//! Model's `base_pose`), then base link → every other link of the chain, each directly
//! (strata-core's forward kinematics gives each link's pose in the base frame, so the tree
//! is flat below the base: tf2 composes the same poses as from robot_state_publisher's
//! joint-by-joint tree).

use crate::msgs::{Header, JointState, TfMessage, Time, TransformStamped, WrenchStamped};
use nalgebra::{Isometry3, Vector3};
use strata_core::kinematics::{forward_kinematics, frame_pose};
use strata_core::RobotModel;
use strata_schemas::{Model, State};

/// The fixed frame of every transform tree Strata publishes.
pub const WORLD_FRAME: &str = "world";

/// What turns States into ROS 2 messages for one robot.
#[derive(Debug, Clone)]
pub struct RobotFrames {
    pub model: RobotModel,
    /// The base link in the world.
    pub base_pose: Isometry3<f64>,
    pub joint_names: Vec<String>,
    pub tool_link: String,
}

impl RobotFrames {
    /// From the hardware's Model: its URDF from `base_link` to `tool_link`.
    pub fn from_model(m: &Model) -> Result<RobotFrames, String> {
        let model = RobotModel::from_urdf_str(&m.urdf, Some(&m.base_link), Some(&m.tool_link)).map_err(|e| format!("the Model's URDF: {e}"))?;
        if model.dof() != m.joint_names.len() {
            return Err(format!("the Model names {} joints, its URDF chain has {}", m.joint_names.len(), model.dof()));
        }
        Ok(RobotFrames { model, base_pose: m.base_pose.isometry(), joint_names: m.joint_names.clone(), tool_link: m.tool_link.clone() })
    }

    /// `world` → base link, base link → every other link, at joint positions `q`.
    pub fn transforms(&self, q: &[f64], stamp: Time) -> TfMessage {
        let header = |frame: &str| Header { stamp, frame_id: frame.to_owned() };
        let base = &self.model.root_link;
        let placements = forward_kinematics(&self.model, q);
        let mut transforms = vec![TransformStamped::new(header(WORLD_FRAME), base, &self.base_pose)];
        for (id, f) in self.model.frames.iter().enumerate() {
            if &f.name != base {
                transforms.push(TransformStamped::new(header(base), &f.name, &frame_pose(&self.model, &placements, id)));
            }
        }
        TfMessage { transforms }
    }

    /// sensor_msgs/JointState of a State: q, q̇ and the measured torques.
    pub fn joint_state(&self, s: &State, stamp: Time) -> JointState {
        JointState {
            header: Header { stamp, frame_id: String::new() },
            name: self.joint_names.clone(),
            position: s.q.clone(),
            velocity: s.qdot.clone(),
            effort: s.tau_measured.clone(),
        }
    }

    /// The State's wrench (at the tool origin, in the axes `tool_pose` is given in) in the
    /// tool link's own axes, as an F/T sensor at the tool reports it; frame_id = the tool
    /// link.
    pub fn tool_wrench(&self, s: &State, stamp: Time) -> WrenchStamped {
        let r = s.tool_pose.isometry().rotation.inverse();
        let f = r * Vector3::new(s.wrench[0], s.wrench[1], s.wrench[2]);
        let m = r * Vector3::new(s.wrench[3], s.wrench[4], s.wrench[5]);
        WrenchStamped { header: Header { stamp, frame_id: self.tool_link.clone() }, force: [f.x, f.y, f.z], torque: [m.x, m.y, m.z] }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};
    use strata_core::kinematics::pose;
    use strata_schemas::Pose;

    fn model() -> Model {
        Model {
            robot: "lwr".into(),
            urdf: strata_robots_urdf(),
            base_link: "lwr_base_link".into(),
            tool_link: "lwr_tool_link".into(),
            joint_names: (1..=7).map(|i| format!("lwr_joint_{i}")).collect(),
            base_pose: Pose::from_isometry(&Isometry3::from_parts(Translation3::new(0.1, -0.2, 0.3), UnitQuaternion::from_euler_angles(0.0, 0.0, 0.5))),
            stiffness: vec![1000.0; 7],
            damping: vec![10.0; 7],
            rate_hz: 500.0,
        }
    }

    fn strata_robots_urdf() -> String {
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../deploy/robots/kuka_lwr4.urdf")).unwrap()
    }

    fn iso(t: &TransformStamped) -> Isometry3<f64> {
        let [x, y, z, w] = t.rotation;
        Isometry3::from_parts(
            Translation3::new(t.translation[0], t.translation[1], t.translation[2]),
            UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z)),
        )
    }

    #[test]
    fn every_link_is_where_forward_kinematics_puts_it() {
        let f = RobotFrames::from_model(&model()).unwrap();
        let q = [0.3, -0.5, 0.2, 1.4, -0.3, 0.6, 0.9];
        let tf = f.transforms(&q, Time::from_ns(1_500_000_000));
        assert_eq!(tf.transforms[0].header.frame_id, WORLD_FRAME);
        assert_eq!(tf.transforms[0].child_frame_id, "lwr_base_link");
        // Every link of the URDF but the base appears once, parented to the base.
        let children: Vec<&str> = tf.transforms[1..].iter().map(|t| t.child_frame_id.as_str()).collect();
        assert_eq!(children, (1..=7).map(|i| format!("lwr_link_{i}")).chain(["lwr_tool_link".into()]).collect::<Vec<_>>());
        // Every link where forward kinematics, computed afresh here link by link, puts it.
        for t in &tf.transforms[1..] {
            let id = f.model.frame_id(&t.child_frame_id).unwrap();
            let fk = pose(&f.model, &q, id);
            assert!((iso(t).translation.vector - fk.translation.vector).norm() < 1e-12, "{}", t.child_frame_id);
            assert!(iso(t).rotation.angle_to(&fk.rotation) < 1e-12, "{}", t.child_frame_id);
        }
        // The tool: world pose = base pose × FK.
        let tool = tf.transforms.iter().find(|t| t.child_frame_id == "lwr_tool_link").unwrap();
        let fk = pose(&f.model, &q, f.model.tip);
        assert!((iso(tool).translation.vector - fk.translation.vector).norm() < 1e-12);
        let world = iso(&tf.transforms[0]) * iso(tool);
        let expected = model().base_pose.isometry() * fk;
        assert!((world.translation.vector - expected.translation.vector).norm() < 1e-12);
        assert!(world.rotation.angle_to(&expected.rotation) < 1e-12);
        assert_eq!(tool.header.stamp, Time { sec: 1, nanosec: 500_000_000 });
    }

    #[test]
    fn the_wrench_is_given_in_the_tool_frame() {
        let f = RobotFrames::from_model(&model()).unwrap();
        // The tool turned 90° about base z: a force along base +x is along tool −y.
        let tool = Isometry3::from_parts(Translation3::new(0.5, 0.0, 0.5), UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_2));
        let s = State {
            seq: 1,
            time: 0.0,
            command_seq: 0,
            q: vec![0.0; 7],
            qdot: vec![0.0; 7],
            q_v: vec![0.0; 7],
            tau_measured: vec![0.0; 7],
            wrench: [5.0, 0.0, 0.0, 0.0, 0.0, 2.0],
            tool_pose: Pose::from_isometry(&tool),
            tool_pose_virtual: Pose::IDENTITY,
            jacobian: strata_schemas::Matrix { rows: 0, cols: 0, data: vec![] },
            jacobian_virtual: strata_schemas::Matrix { rows: 0, cols: 0, data: vec![] },
            flags: 0,
            sent_ns: 0,
        };
        let w = f.tool_wrench(&s, Time::default());
        assert_eq!(w.header.frame_id, "lwr_tool_link");
        assert!((w.force[1] + 5.0).abs() < 1e-12 && w.force[0].abs() < 1e-12);
        assert!((w.torque[2] - 2.0).abs() < 1e-12);
    }

    #[test]
    fn a_model_whose_joints_do_not_match_its_urdf_is_refused() {
        let mut m = model();
        m.joint_names.pop();
        assert_eq!(RobotFrames::from_model(&m).unwrap_err(), "the Model names 6 joints, its URDF chain has 7");
    }
}
