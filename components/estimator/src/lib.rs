//! # strata-estimator
//!
//! The constraint estimator of section VI-e: from the tool's recent motion, the unit
//! direction d of allowed translation (and, for a hinge, its axis and radius), published
//! as a Constraint every cycle for the wrench tasks that take their σ_d from it
//! (`from_constraint`, Table VI).
//!
//! - [`estimate`]: the math, pure (line and circle fits, the sliding-window [`Estimator`]).
//! - [`config`]: the config file.
//! - [`node`]: `strata estimator`, the thin shell on the bus.

pub mod config;
pub mod estimate;
pub mod node;

pub use estimate::{Estimate, Estimator, EstimatorConfig, Kind};
