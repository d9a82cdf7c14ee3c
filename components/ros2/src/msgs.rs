//! The ROS 2 messages Strata publishes, written to CDR field by field in the order of
//! their definitions in schemas/ros2/ (a test reads each back against those definitions).

use crate::cdr::CdrWriter;
use nalgebra::Isometry3;

/// A ROS 2 message Strata can write.
pub trait RosMessage {
    /// The full type name, `pkg/msg/Name` (its definition is schemas/ros2/pkg/msg/Name.msg).
    const TYPE: &'static str;
    fn write(&self, w: &mut CdrWriter);

    /// The CDR payload with its encapsulation header.
    fn to_cdr(&self) -> Vec<u8> {
        let mut w = CdrWriter::new();
        self.write(&mut w);
        w.finish()
    }
}

/// builtin_interfaces/Time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    /// From nanoseconds (since the Unix epoch, or since the start of a run).
    pub fn from_ns(ns: u64) -> Time {
        Time { sec: (ns / 1_000_000_000) as i32, nanosec: (ns % 1_000_000_000) as u32 }
    }

    pub fn write(&self, w: &mut CdrWriter) {
        w.i32(self.sec);
        w.u32(self.nanosec);
    }
}

/// std_msgs/Header.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

impl Header {
    pub fn write(&self, w: &mut CdrWriter) {
        self.stamp.write(w);
        w.string(&self.frame_id);
    }
}

/// std_msgs/String.
#[derive(Debug, Clone, PartialEq)]
pub struct StringMsg {
    pub data: String,
}

impl RosMessage for StringMsg {
    const TYPE: &'static str = "std_msgs/msg/String";
    fn write(&self, w: &mut CdrWriter) {
        w.string(&self.data);
    }
}

/// sensor_msgs/JointState.
#[derive(Debug, Clone, PartialEq)]
pub struct JointState {
    pub header: Header,
    pub name: Vec<String>,
    pub position: Vec<f64>,
    pub velocity: Vec<f64>,
    pub effort: Vec<f64>,
}

impl RosMessage for JointState {
    const TYPE: &'static str = "sensor_msgs/msg/JointState";
    fn write(&self, w: &mut CdrWriter) {
        self.header.write(w);
        w.string_sequence(&self.name);
        w.f64_sequence(&self.position);
        w.f64_sequence(&self.velocity);
        w.f64_sequence(&self.effort);
    }
}

fn vector3(w: &mut CdrWriter, v: &[f64; 3]) {
    for &x in v {
        w.f64(x);
    }
}

/// geometry_msgs/TransformStamped: `frame_id` → `child_frame_id`.
#[derive(Debug, Clone, PartialEq)]
pub struct TransformStamped {
    pub header: Header,
    pub child_frame_id: String,
    /// Translation x, y, z (m).
    pub translation: [f64; 3],
    /// Rotation as a quaternion x, y, z, w.
    pub rotation: [f64; 4],
}

impl TransformStamped {
    /// The pose of `child` in `parent` as a transform.
    pub fn new(header: Header, child: &str, pose: &Isometry3<f64>) -> Self {
        let t = pose.translation.vector;
        let q = pose.rotation.quaternion().coords; // i, j, k, w
        TransformStamped { header, child_frame_id: child.to_owned(), translation: [t.x, t.y, t.z], rotation: [q.x, q.y, q.z, q.w] }
    }

    pub fn write(&self, w: &mut CdrWriter) {
        self.header.write(w);
        w.string(&self.child_frame_id);
        vector3(w, &self.translation);
        for &x in &self.rotation {
            w.f64(x);
        }
    }
}

/// tf2_msgs/TFMessage.
#[derive(Debug, Clone, PartialEq)]
pub struct TfMessage {
    pub transforms: Vec<TransformStamped>,
}

impl RosMessage for TfMessage {
    const TYPE: &'static str = "tf2_msgs/msg/TFMessage";
    fn write(&self, w: &mut CdrWriter) {
        w.sequence_len(self.transforms.len());
        for t in &self.transforms {
            t.write(w);
        }
    }
}

/// geometry_msgs/WrenchStamped.
#[derive(Debug, Clone, PartialEq)]
pub struct WrenchStamped {
    pub header: Header,
    pub force: [f64; 3],
    pub torque: [f64; 3],
}

impl RosMessage for WrenchStamped {
    const TYPE: &'static str = "geometry_msgs/msg/WrenchStamped";
    fn write(&self, w: &mut CdrWriter) {
        self.header.write(w);
        vector3(w, &self.force);
        vector3(w, &self.torque);
    }
}

/// diagnostic_msgs/DiagnosticStatus levels.
pub const DIAGNOSTIC_OK: u8 = 0;
pub const DIAGNOSTIC_WARN: u8 = 1;
pub const DIAGNOSTIC_ERROR: u8 = 2;

/// diagnostic_msgs/DiagnosticStatus.
#[derive(Debug, Clone, PartialEq)]
pub struct DiagnosticStatus {
    pub level: u8,
    pub name: String,
    pub message: String,
    pub hardware_id: String,
    /// diagnostic_msgs/KeyValue pairs.
    pub values: Vec<(String, String)>,
}

/// diagnostic_msgs/DiagnosticArray.
#[derive(Debug, Clone, PartialEq)]
pub struct DiagnosticArray {
    pub header: Header,
    pub status: Vec<DiagnosticStatus>,
}

impl RosMessage for DiagnosticArray {
    const TYPE: &'static str = "diagnostic_msgs/msg/DiagnosticArray";
    fn write(&self, w: &mut CdrWriter) {
        self.header.write(w);
        w.sequence_len(self.status.len());
        for s in &self.status {
            w.u8(s.level);
            w.string(&s.name);
            w.string(&s.message);
            w.string(&s.hardware_id);
            w.sequence_len(s.values.len());
            for (k, v) in &s.values {
                w.string(k);
                w.string(v);
            }
        }
    }
}
