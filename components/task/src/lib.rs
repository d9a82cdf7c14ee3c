//! # strata-task
//!
//! The generic subtask node: one task of Table I per process. It reads a task config file
//! ([`config`]), gets the robot model from the hardware's queryable, and answers every
//! State with a Contribution (A, λ, priority) computed by strata-core for its own frame.

pub mod config;
pub mod node;
pub mod pull;

pub use config::{ConfigError, FromConstraint, RawConfig, TaskConfig};
