//! Strata's Franka FR3 hardware adapter (`strata franka`).
//!
//! A Franka arm runs the indirect force controller the paper needs: its joint impedance
//! controller follows a joint position set point, commanded over the network every
//! millisecond (Franka's FCI). The adapter offers the same contract as `strata lwr-sim`
//! (State, Command, Model, liveliness, docs/ARCHITECTURE.md §2–§4) and obeys the same
//! [`strata_hardware`] rules; what is Franka's own:
//!
//! - [`limits`]: the bounds the robot checks its commanded positions against;
//! - [`tracker`]: the 1 kHz set point that follows the 2 ms q_v within them;
//! - [`motion`]: the rules, the reference and the tracker as one pure machine;
//! - `node`: the shell, connected to the robot by franka-rs (protocol v10) and to the bus.

pub mod config;
pub mod limits;
pub mod motion;
pub mod node;
pub mod tracker;
