//! # strata-robots
//!
//! The robots Strata ships, as data: each URDF file of this folder, embedded, so that
//! the `strata` binary has a default robot when a config names none and tests have one
//! to work on. No library crate of Strata embeds a robot of its own: strata-core reads
//! whatever URDF text it is given, the hardware serves the one its config names (in the
//! Model, `strata/{robot}/model`) and every other role learns the robot from there.

/// The KUKA LWR-IV (`kuka_lwr4.urdf` beside this file; its figures and sources are in
/// this folder's README).
pub const KUKA_LWR4_URDF: &str = include_str!("kuka_lwr4.urdf");

/// Where [`KUKA_LWR4_URDF`] lives in the repository, for messages that name it.
pub const KUKA_LWR4_FILE: &str = "deploy/robots/kuka_lwr4.urdf";

/// The tool link of the LWR-IV: the flange, which is also the URDF's deepest link (what
/// strata-core picks when no tip is named).
pub const KUKA_LWR4_TOOL: &str = "lwr_tool_link";
