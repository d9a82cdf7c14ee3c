//! Strata seen from ROS 2, with no bridge: `strata ros2` publishes the arm's joint states,
//! transforms, tool wrench, URDF and the combiner's status as ROS 2 topics over zenoh,
//! named, typed and announced the way rmw_zenoh (ROS 2 Jazzy and later) does, so that
//! `ros2 topic echo /joint_states`, RViz and Foxglove see them (docs/ROS2.md).
//!
//! Pure parts (no network): [`cdr`] (the payload encoding), [`interfaces`] (the message
//! definitions of schemas/ros2/, their RIHS01 type hashes and MCAP schemas), [`msgs`] (the
//! messages), [`rmw`] (rmw_zenoh's keys, tokens, QoS strings and attachments), [`frames`]
//! (State and Model → joint states, transforms, wrench). [`node`] is the process.

pub mod cdr;
pub mod frames;
pub mod interfaces;
pub mod msgs;
pub mod node;
pub mod rmw;
