//! Shared helpers of the combiner's tests.
#![allow(dead_code)]

use strata_schemas::{Matrix, Pose, State};

/// The combiner's tick in these tests, s.
pub const DT: f64 = 0.002;

/// State `seq` of a robot at `q` (q_v = q, at rest, no command yet), at time seq·DT.
pub fn state(seq: u64, q: &[f64]) -> State {
    let n = q.len();
    State {
        seq,
        time: seq as f64 * DT,
        command_seq: State::NO_COMMAND,
        q: q.to_vec(),
        qdot: vec![0.0; n],
        q_v: q.to_vec(),
        tau_measured: vec![0.0; n],
        wrench: [0.0; 6],
        tool_pose: Pose::IDENTITY,
        tool_pose_virtual: Pose::IDENTITY,
        jacobian: Matrix::zeros(6, n as u32),
        jacobian_virtual: Matrix::zeros(6, n as u32),
        flags: 0,
        sent_ns: 0,
    }
}
