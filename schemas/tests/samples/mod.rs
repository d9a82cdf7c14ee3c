//! The sample messages behind the golden files, shared by the integration
//! tests. Values are chosen to exercise the format: negative numbers, -0.0,
//! u64::MAX, non-ASCII strings, empty and non-empty vectors, every enum variant.
#![allow(dead_code)] // each test binary uses a different part

use std::f64::consts::FRAC_1_SQRT_2;

use strata_schemas::{
    decode, encode, Command, Constraint, ConstraintKind, ContactTruth, Contribution, DecodeError, Kind, Matrix, Model, ObjectJointTruth, Pose, Rejection,
    State, Status, TaskError, TaskErrors, TaskStatus, Truth,
};

/// Any one of the eight top-level messages.
#[derive(Debug, Clone, PartialEq)]
pub enum Sample {
    State(State),
    Command(Command),
    Contribution(Contribution),
    Constraint(Constraint),
    Status(Status),
    Truth(Truth),
    Model(Model),
    TaskErrors(TaskErrors),
}

/// Runs `$body` with `$m` bound to the inner message, whatever its type.
macro_rules! with_inner {
    ($s:expr, $m:ident => $body:expr) => {
        match $s {
            Sample::State($m) => $body,
            Sample::Command($m) => $body,
            Sample::Contribution($m) => $body,
            Sample::Constraint($m) => $body,
            Sample::Status($m) => $body,
            Sample::Truth($m) => $body,
            Sample::Model($m) => $body,
            Sample::TaskErrors($m) => $body,
        }
    };
}

impl Sample {
    pub fn kind(&self) -> Kind {
        match self {
            Sample::State(_) => Kind::State,
            Sample::Command(_) => Kind::Command,
            Sample::Contribution(_) => Kind::Contribution,
            Sample::Constraint(_) => Kind::Constraint,
            Sample::Status(_) => Kind::Status,
            Sample::Truth(_) => Kind::Truth,
            Sample::Model(_) => Kind::Model,
            Sample::TaskErrors(_) => Kind::TaskErrors,
        }
    }

    pub fn encode(&self) -> Vec<u8> {
        with_inner!(self, m => encode(m))
    }

    /// Pretty serde_json of the inner message, with a final newline.
    pub fn to_json(&self) -> String {
        with_inner!(self, m => serde_json::to_string_pretty(m).unwrap() + "\n")
    }

    /// Parses JSON as the same message type as `self`.
    pub fn json_like(&self, text: &str) -> serde_json::Result<Sample> {
        Ok(match self {
            Sample::State(_) => Sample::State(serde_json::from_str(text)?),
            Sample::Command(_) => Sample::Command(serde_json::from_str(text)?),
            Sample::Contribution(_) => Sample::Contribution(serde_json::from_str(text)?),
            Sample::Constraint(_) => Sample::Constraint(serde_json::from_str(text)?),
            Sample::Status(_) => Sample::Status(serde_json::from_str(text)?),
            Sample::Truth(_) => Sample::Truth(serde_json::from_str(text)?),
            Sample::Model(_) => Sample::Model(serde_json::from_str(text)?),
            Sample::TaskErrors(_) => Sample::TaskErrors(serde_json::from_str(text)?),
        })
    }
}

/// Decodes `bytes` as the message type of `kind`.
pub fn decode_as(kind: Kind, bytes: &[u8]) -> Result<Sample, DecodeError> {
    Ok(match kind {
        Kind::State => Sample::State(decode(bytes)?),
        Kind::Command => Sample::Command(decode(bytes)?),
        Kind::Contribution => Sample::Contribution(decode(bytes)?),
        Kind::Constraint => Sample::Constraint(decode(bytes)?),
        Kind::Status => Sample::Status(decode(bytes)?),
        Kind::Truth => Sample::Truth(decode(bytes)?),
        Kind::Model => Sample::Model(decode(bytes)?),
        Kind::TaskErrors => Sample::TaskErrors(decode(bytes)?),
    })
}

/// A deterministic 6×n matrix with mixed signs.
fn jacobian(n: u32, offset: f64) -> Matrix {
    let data = (0..6 * n)
        .map(|i| {
            let (r, c) = (f64::from(i / n), f64::from(i % n));
            (r - 2.5) * 0.1 + c * 0.01 + offset
        })
        .collect();
    Matrix::from_row_major(6, n, data).unwrap()
}

/// Every sample, named as its golden file (`<name>.bin` / `<name>.json`). The
/// name is the message type in snake case (`TaskErrors` → `task_errors`), then
/// optionally `_` and a variant (`state_initial`).
pub fn all() -> Vec<(&'static str, Sample)> {
    let tool_pose = Pose { position: [0.45, -0.1, 0.62], orientation: [0.0, 1.0, 0.0, 0.0] };
    let tool_pose_virtual = Pose { position: [0.452, -0.0975, 0.6183], orientation: [0.6, 0.0, -0.8, 0.0] };
    vec![
        (
            "state",
            Sample::State(State {
                seq: 1234,
                time: 2.468,
                command_seq: 1233,
                q: vec![0.1, -0.5, 0.25, 1.2, -0.75, 0.6, -1.5],
                qdot: vec![0.01, -0.02, 0.0, 0.125, -0.003, 1e-9, -2.5e-7],
                q_v: vec![0.1005, -0.501, 0.25, 1.201, -0.7525, 0.6, -1.5],
                tau_measured: vec![-3.5, 42.25, 1.75, -17.0, 0.5, -0.125, 0.0625],
                wrench: [1.5, -2.25, -10.0, 0.125, -0.05, 0.0],
                tool_pose: tool_pose.clone(),
                tool_pose_virtual,
                jacobian: jacobian(7, 0.0),
                jacobian_virtual: jacobian(7, -0.001),
                flags: State::TORQUE_SATURATED | State::AT_JOINT_LIMIT,
                sent_ns: 1_765_000_000_123_456_789,
            }),
        ),
        (
            "state_initial",
            Sample::State(State {
                seq: 0,
                time: 0.0,
                command_seq: State::NO_COMMAND,
                q: vec![-1.0, 0.5],
                qdot: vec![0.0, -0.0],
                q_v: vec![-1.0, 0.5],
                tau_measured: vec![-0.0, 9.81],
                wrench: [0.0; 6],
                tool_pose: Pose::IDENTITY,
                tool_pose_virtual: Pose::IDENTITY,
                jacobian: jacobian(2, 0.5),
                jacobian_virtual: jacobian(2, 0.5),
                flags: State::HOLD | State::COMMAND_REJECTED,
                sent_ns: 0,
            }),
        ),
        ("command", Sample::Command(Command { seq: 41, q_v: vec![0.25, -1.5], qdot_v: vec![0.0, -0.125], combiner_id: "main".into() })),
        (
            "contribution",
            Sample::Contribution(Contribution {
                task_id: "Türgriff-λ".into(),
                priority: 2,
                state_seq: 1234,
                a: Matrix::from_rows(&[[0.0, 0.1, -0.2, 0.3, -0.4, 0.5, -0.6], [1.0, -1.0, 0.0, 0.0, 2.5e-3, -7.0, 1e10]]).unwrap(),
                lambda: vec![0.05, -0.3],
                error_norm: 0.0123,
            }),
        ),
        (
            "constraint",
            Sample::Constraint(Constraint {
                seq: 17,
                estimator_id: "drawer".into(),
                kind: ConstraintKind::Prismatic,
                direction: [0.0, -1.0, 0.0],
                confidence: 0.87,
                axis_point: [0.0; 3],
                axis_direction: [0.0; 3],
                radius: 0.0,
                flags: 0,
            }),
        ),
        (
            "constraint_revolute",
            Sample::Constraint(Constraint {
                seq: 230,
                estimator_id: "door-Ø2".into(),
                kind: ConstraintKind::Revolute,
                direction: [0.6, -0.8, 0.0],
                confidence: 0.95,
                axis_point: [1.2, -0.4, 0.0],
                axis_direction: [0.0, 0.0, 1.0],
                radius: 0.75,
                flags: Constraint::AT_END,
            }),
        ),
        (
            "constraint_unknown",
            Sample::Constraint(Constraint {
                seq: 0,
                estimator_id: String::new(),
                kind: ConstraintKind::Unknown,
                direction: [0.0; 3],
                confidence: 0.0,
                axis_point: [0.0; 3],
                axis_direction: [0.0; 3],
                radius: 0.0,
                flags: 0,
            }),
        ),
        (
            "status",
            Sample::Status(Status {
                seq: 99,
                cycles: 49_500,
                latency_ns: 412_000,
                compute_ns: 35_250,
                deadline_misses: 3,
                tasks: vec![
                    TaskStatus { task_id: "tool-pose".into(), priority: 1, rows: 6, projected_rank: 6, age_cycles: 0, residual: 1.2e-12, error_norm: 0.004 },
                    TaskStatus { task_id: "Türgriff-λ".into(), priority: 2, rows: 2, projected_rank: 1, age_cycles: 1, residual: 0.031, error_norm: 0.0123 },
                ],
                rejected_total: 5,
                rejected: vec![
                    Rejection { task_id: "wrench".into(), reason: "lambda[1] is NaN".into(), count: 4 },
                    Rejection { task_id: "ghost".into(), reason: "priority 0 (must be ≥ 1)".into(), count: 1 },
                ],
            }),
        ),
        (
            "status_idle",
            Sample::Status(Status { seq: 0, cycles: 0, latency_ns: 0, compute_ns: 0, deadline_misses: 0, tasks: vec![], rejected_total: 0, rejected: vec![] }),
        ),
        (
            "task_errors",
            Sample::TaskErrors(TaskErrors {
                seq: 7,
                combiner_id: "main".into(),
                task_ids: vec!["tool-pose".into(), "Türgriff-λ".into()],
                entries: vec![
                    TaskError { task: 0, priority: 1, state_seq: 1233, error_norm: 0.004 },
                    TaskError { task: 1, priority: 2, state_seq: 1233, error_norm: 0.0123 },
                    TaskError { task: 0, priority: 1, state_seq: 1234, error_norm: -0.0 },
                ],
            }),
        ),
        ("task_errors_idle", Sample::TaskErrors(TaskErrors { seq: 0, combiner_id: String::new(), task_ids: vec![], entries: vec![] })),
        (
            "truth",
            Sample::Truth(Truth {
                seq: 1234,
                time: 2.468,
                tool_pose,
                contacts: vec![ContactTruth { object: "table".into(), force: [0.0, 0.0, -15.5], torque: [0.01, -0.2, 0.0] }],
                objects: vec![
                    ObjectJointTruth { object: "door".into(), position: -0.35, velocity: 0.02 },
                    ObjectJointTruth { object: "drawer".into(), position: 0.12, velocity: -0.001 },
                ],
            }),
        ),
        (
            "model",
            Sample::Model(Model {
                robot: "lwr".into(),
                urdf: concat!(
                    "<?xml version=\"1.0\"?>\n",
                    "<robot name=\"lwr\">\n",
                    "  <!-- a stand-in: the real URDF lives in deploy/ — °, Ω -->\n",
                    "  <link name=\"lwr_base_link\"/>\n",
                    "</robot>\n"
                )
                .into(),
                base_link: "lwr_base_link".into(),
                tool_link: "lwr_7_link".into(),
                joint_names: (1..=7).map(|i| format!("lwr_{i}_joint")).collect(),
                base_pose: Pose { position: [0.0, -0.25, 0.8], orientation: [0.0, 0.0, FRAC_1_SQRT_2, FRAC_1_SQRT_2] },
                stiffness: vec![800.0, 800.0, 600.0, 600.0, 400.0, 200.0, 200.0],
                damping: vec![0.7, 0.7, 0.7, 0.7, 0.7, 0.5, 0.5],
                rate_hz: 500.0,
            }),
        ),
    ]
}
