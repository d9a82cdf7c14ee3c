//! Strata's wire format.
//!
//! Every message that crosses the bus is defined here, together with the one
//! codec pair that turns it into bytes and back ([`encode`] / [`decode`]).
//! Nothing else in Strata may define a byte layout; other languages work from
//! the byte-level spec in this crate's `README.md` (a pure-Python codec lives
//! in `schemas/python/`).
//!
//! A payload is a 3-byte header — [`SCHEMA_VERSION`] as a little-endian `u16`,
//! then the message's [`Kind`] as one byte — followed by the message body in
//! bincode 2.0.1's `legacy` layout: fixed-width little-endian integers, `u64`
//! length prefixes, `u32` enum variant indices and fixed arrays without a prefix.
//!
//! ```
//! use strata_schemas::{decode, encode, Command};
//!
//! let cmd = Command { seq: 7, q_v: vec![0.1, -0.2], qdot_v: vec![0.0, 0.5], combiner_id: "main".into() };
//! let bytes = encode(&cmd);
//! assert_eq!(&bytes[..3], &[4, 0, 2]); // version 4, Kind::Command
//! assert_eq!(decode::<Command>(&bytes).unwrap(), cmd);
//! assert!(cmd.check(2).is_ok());
//! ```
#![deny(missing_docs)]

mod check;
mod codec;
mod messages;

pub use check::Invalid;
pub use codec::{decode, encode, DecodeError, HEADER_LEN, MAX_BODY_BYTES};
pub use messages::{
    Command, Constraint, ConstraintKind, ContactTruth, Contribution, Matrix, Model, ObjectJointTruth, Pose, Rejection, State, Status, TaskError, TaskErrors,
    TaskStatus, Truth,
};

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

/// Version of the wire format, written as the first two bytes of every payload.
///
/// Bumped whenever the bytes of any message change meaning (see the versioning
/// policy in `README.md`); a decoder refuses any other version.
pub const SCHEMA_VERSION: u16 = 4;

/// Which message a payload carries: the third byte of every payload.
///
/// On the wire the header byte is the explicit discriminant (`kind as u8`).
/// The serde derives exist for diagnostics and JSON only; note that serde would
/// write a variant *index* (0-based), which is why the codec never serializes
/// a `Kind` through serde.
#[derive(Serialize, Deserialize, Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Kind {
    /// [`State`]: hardware → everyone, every tick.
    State = 1,
    /// [`Command`]: combiner → hardware, every cycle.
    Command = 2,
    /// [`Contribution`]: each subtask → combiner, every cycle.
    Contribution = 3,
    /// [`Constraint`]: estimator → subtasks.
    Constraint = 4,
    /// [`Status`]: combiner diagnostics.
    Status = 5,
    /// [`Truth`]: simulator ground truth, for evaluation only.
    Truth = 6,
    /// [`Model`]: the robot description, served by the hardware node.
    Model = 7,
    /// [`TaskErrors`]: combiner → observers, the tasks' error norms as combined.
    TaskErrors = 8,
}

impl Kind {
    /// Every kind, in discriminant order.
    pub const ALL: [Kind; 8] = [Kind::State, Kind::Command, Kind::Contribution, Kind::Constraint, Kind::Status, Kind::Truth, Kind::Model, Kind::TaskErrors];

    /// The kind whose header byte is `byte`, if any.
    pub fn from_byte(byte: u8) -> Option<Kind> {
        Kind::ALL.into_iter().find(|k| *k as u8 == byte)
    }

    /// The message type's name, e.g. `"Contribution"`.
    pub fn name(self) -> &'static str {
        match self {
            Kind::State => "State",
            Kind::Command => "Command",
            Kind::Contribution => "Contribution",
            Kind::Constraint => "Constraint",
            Kind::Status => "Status",
            Kind::Truth => "Truth",
            Kind::Model => "Model",
            Kind::TaskErrors => "TaskErrors",
        }
    }
}

impl std::fmt::Display for Kind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} ({})", self.name(), *self as u8)
    }
}

/// A top-level message: something that is published on its own key and can be
/// passed to [`encode`] / [`decode`].
pub trait Message: Serialize + DeserializeOwned {
    /// The header byte that identifies this message type.
    const KIND: Kind;
}

impl Message for State {
    const KIND: Kind = Kind::State;
}
impl Message for Command {
    const KIND: Kind = Kind::Command;
}
impl Message for Contribution {
    const KIND: Kind = Kind::Contribution;
}
impl Message for Constraint {
    const KIND: Kind = Kind::Constraint;
}
impl Message for Status {
    const KIND: Kind = Kind::Status;
}
impl Message for Truth {
    const KIND: Kind = Kind::Truth;
}
impl Message for Model {
    const KIND: Kind = Kind::Model;
}
impl Message for TaskErrors {
    const KIND: Kind = Kind::TaskErrors;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kind_bytes_round_trip() {
        for k in Kind::ALL {
            assert_eq!(Kind::from_byte(k as u8), Some(k));
        }
        assert_eq!(Kind::from_byte(0), None);
        assert_eq!(Kind::from_byte(8), Some(Kind::TaskErrors));
        assert_eq!(Kind::from_byte(9), None);
        assert_eq!(Kind::Truth.to_string(), "Truth (6)");
    }
}
