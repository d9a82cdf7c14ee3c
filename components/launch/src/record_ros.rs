//! The recording's ROS 2 channels, which Foxglove's 3D panel reads with no setup (and
//! rosbags decodes; they carry no rosbag2 QoS metadata, so `ros2 bag play` would replay
//! `/robot_description` as volatile): `/robot_description` (std_msgs/String: the URDF of the Model, once),
//! `/tf` (tf2_msgs/TFMessage: `world` → base link → every link, from the State's q by
//! strata-core's forward kinematics) and `/joint_states` (sensor_msgs/JointState), each
//! State at most every [`TF_PERIOD_S`] of simulated time. Message encoding `cdr`, schema
//! encoding `ros2msg` with the definitions of schemas/ros2/ in the file; header stamps are
//! the sample's log time, so that the transforms, the scene and the playback clock agree.

use strata_ros2::frames::RobotFrames;
use strata_ros2::interfaces::ros2msg_schema;
use strata_ros2::msgs::{JointState, RosMessage, StringMsg, TfMessage, Time};
use strata_schemas::{decode, Kind, Model, State};

/// Simulated time between two recorded transforms: 100 Hz.
pub const TF_PERIOD_S: f64 = 0.01;

/// One message for a ROS 2 channel: topic, type name, CDR payload.
pub struct RosSample {
    pub topic: &'static str,
    pub type_name: &'static str,
    pub cdr: Vec<u8>,
}

/// Turns the raw samples of a run into ROS 2 messages.
#[derive(Default)]
pub struct RosChannels {
    frames: Option<RobotFrames>,
    last_tf: Option<f64>,
    /// Why the Model gave no frames, said once.
    failed: bool,
}

impl RosChannels {
    /// The ROS 2 messages a raw sample of kind `kind` gives (none for most).
    pub fn on_sample(&mut self, kind: Kind, payload: &[u8], log_time: u64) -> Vec<RosSample> {
        match kind {
            Kind::Model => {
                let Ok(model) = decode::<Model>(payload) else { return Vec::new() };
                match RobotFrames::from_model(&model) {
                    Ok(f) => self.frames = Some(f),
                    Err(e) if !self.failed => {
                        self.failed = true;
                        eprintln!("strata run: recording: no /tf channel: {e}");
                    }
                    Err(_) => {}
                }
                vec![RosSample { topic: "/robot_description", type_name: StringMsg::TYPE, cdr: StringMsg { data: model.urdf }.to_cdr() }]
            }
            Kind::State => {
                let Some(frames) = &self.frames else { return Vec::new() };
                let Ok(s) = decode::<State>(payload) else { return Vec::new() };
                if s.q.len() != frames.model.dof() || !s.time.is_finite() || self.last_tf.is_some_and(|t| s.time < t + TF_PERIOD_S - 1e-9 && s.time >= t) {
                    return Vec::new();
                }
                self.last_tf = Some(s.time);
                let stamp = Time::from_ns(log_time);
                vec![
                    RosSample { topic: "/tf", type_name: TfMessage::TYPE, cdr: frames.transforms(&s.q, stamp).to_cdr() },
                    RosSample { topic: "/joint_states", type_name: JointState::TYPE, cdr: frames.joint_state(&s, stamp).to_cdr() },
                ]
            }
            _ => Vec::new(),
        }
    }
}

/// The `ros2msg` schema text of a type Strata records.
pub fn schema(type_name: &str) -> String {
    // Every recorded type is one of schemas/ros2/ (strata-ros2's tests parse them all).
    ros2msg_schema(type_name).unwrap_or_default()
}
