//! Structural checks that need no robot context: shapes agree, numbers are
//! finite, ids and priorities are usable. A receiver runs these after
//! [`decode`](crate::decode) succeeds and refuses the message (logging the
//! [`Invalid`]) when they fail.

use std::fmt;

use crate::{Command, Contribution, Matrix, TaskErrors};

/// Why a decoded message is structurally unusable. The `Display` text names
/// the field and the offending value, ready for a log line or a
/// [`Rejection::reason`](crate::Rejection::reason).
#[derive(Debug, Clone, PartialEq)]
pub enum Invalid {
    /// `task_id` is the empty string.
    EmptyTaskId,
    /// `priority` is 0; priorities start at 1.
    ZeroPriority,
    /// A matrix's `data` length disagrees with `rows × cols`.
    Shape {
        /// Which matrix, e.g. `"a"`.
        field: String,
        /// `data.len()`.
        found: usize,
        /// Declared rows.
        rows: u32,
        /// Declared columns.
        cols: u32,
    },
    /// A vector has the wrong length.
    Length {
        /// Which vector, e.g. `"lambda"`.
        field: String,
        /// Its length.
        found: usize,
        /// The length it must have.
        expected: usize,
    },
    /// A number is NaN or infinite.
    NonFinite {
        /// Where, e.g. `"lambda[3]"` or `"a[1,4]"`.
        field: String,
        /// The value found.
        value: f64,
    },
    /// An index points past the list it indexes.
    Index {
        /// Which index, e.g. `"entries[3].task"`.
        field: String,
        /// Its value.
        found: u32,
        /// The length of the list it indexes.
        len: usize,
    },
    /// A size does not fit the wire type (e.g. more than `u32::MAX` rows).
    TooLarge {
        /// Which size.
        field: String,
        /// Its value.
        found: usize,
        /// The largest allowed.
        max: usize,
    },
}

impl fmt::Display for Invalid {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Invalid::EmptyTaskId => write!(f, "task_id is empty"),
            Invalid::ZeroPriority => write!(f, "priority 0 (must be ≥ 1)"),
            Invalid::Shape { field, found, rows, cols } => {
                // u64 so that the product of two u32 cannot overflow.
                let want = u64::from(*rows) * u64::from(*cols);
                write!(f, "{field} has {found} numbers, expected {rows}×{cols} = {want}")
            }
            Invalid::Length { field, found, expected } => {
                write!(f, "{field} has {found} numbers, expected {expected}")
            }
            Invalid::NonFinite { field, value } => write!(f, "{field} is {value}"),
            Invalid::Index { field, found, len } => write!(f, "{field} is {found}, past the end of a list of {len}"),
            Invalid::TooLarge { field, found, max } => {
                write!(f, "{field} is {found} (at most {max})")
            }
        }
    }
}

impl std::error::Error for Invalid {}

/// `data.len() == rows * cols`, without overflow on any platform.
pub(crate) fn shape(field: &str, m: &Matrix) -> Result<(), Invalid> {
    let want = u64::from(m.rows) * u64::from(m.cols);
    if m.data.len() as u64 != want {
        return Err(Invalid::Shape { field: field.to_owned(), found: m.data.len(), rows: m.rows, cols: m.cols });
    }
    Ok(())
}

/// Shape, then every element finite (reported as `field[row,col]`).
fn matrix(field: &str, m: &Matrix) -> Result<(), Invalid> {
    shape(field, m)?;
    let cols = m.cols as usize;
    match m.data.iter().position(|x| !x.is_finite()) {
        None => Ok(()),
        Some(i) => Err(Invalid::NonFinite { field: format!("{field}[{},{}]", i / cols, i % cols), value: m.data[i] }),
    }
}

/// Every element finite (reported as `field[i]`).
fn finite_vec(field: &str, v: &[f64]) -> Result<(), Invalid> {
    match v.iter().position(|x| !x.is_finite()) {
        None => Ok(()),
        Some(i) => Err(Invalid::NonFinite { field: format!("{field}[{i}]"), value: v[i] }),
    }
}

fn finite(field: &str, x: f64) -> Result<(), Invalid> {
    if x.is_finite() {
        Ok(())
    } else {
        Err(Invalid::NonFinite { field: field.to_owned(), value: x })
    }
}

fn length(field: &str, v: &[f64], expected: usize) -> Result<(), Invalid> {
    if v.len() != expected {
        return Err(Invalid::Length { field: field.to_owned(), found: v.len(), expected });
    }
    Ok(())
}

impl Matrix {
    /// `data.len() == rows * cols` and every element finite.
    pub fn check(&self) -> Result<(), Invalid> {
        matrix("matrix", self)
    }
}

impl Contribution {
    /// The encoded length (header included) of a Contribution whose task id is
    /// `id_len` bytes long, with an m×n A: 55 + L + 8·m·n + 8·m (schemas/README.md §3).
    pub fn encoded_len(id_len: usize, m: usize, n: usize) -> usize {
        55 + id_len + 8 * m * n + 8 * m
    }

    /// `task_id` non-empty, `priority ≥ 1`, `a` consistent (m×n with m·n
    /// numbers), `lambda` of length m, and every number finite.
    ///
    /// Whether n matches the robot is for the receiver to check (`a.cols`).
    pub fn check(&self) -> Result<(), Invalid> {
        if self.task_id.is_empty() {
            return Err(Invalid::EmptyTaskId);
        }
        if self.priority == 0 {
            return Err(Invalid::ZeroPriority);
        }
        shape("a", &self.a)?;
        length("lambda", &self.lambda, self.a.rows as usize)?;
        matrix("a", &self.a)?;
        finite_vec("lambda", &self.lambda)?;
        finite("error_norm", self.error_norm)
    }
}

impl TaskErrors {
    /// Every task id non-empty; every entry's `task` an index into `task_ids`, its
    /// priority ≥ 1 and its error norm finite.
    pub fn check(&self) -> Result<(), Invalid> {
        if self.task_ids.iter().any(String::is_empty) {
            return Err(Invalid::EmptyTaskId);
        }
        for (i, e) in self.entries.iter().enumerate() {
            if e.task as usize >= self.task_ids.len() {
                return Err(Invalid::Index { field: format!("entries[{i}].task"), found: e.task, len: self.task_ids.len() });
            }
            if e.priority == 0 {
                return Err(Invalid::ZeroPriority);
            }
            finite(&format!("entries[{i}].error_norm"), e.error_norm)?;
        }
        Ok(())
    }
}

impl Command {
    /// `q_v` and `qdot_v` both of length `n`, every number finite.
    pub fn check(&self, n: usize) -> Result<(), Invalid> {
        length("q_v", &self.q_v, n)?;
        length("qdot_v", &self.qdot_v, n)?;
        finite_vec("q_v", &self.q_v)?;
        finite_vec("qdot_v", &self.qdot_v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The formula against the encoder, for ids and shapes of every size that occurs.
    #[test]
    fn contribution_encoded_len_is_the_encoders_length() {
        for (id, m, n) in [("a", 0, 7), ("wrench_x", 1, 7), ("a-much-longer-task-id", 14, 7), ("joints", 7, 3)] {
            let c = Contribution {
                task_id: id.into(),
                priority: 1,
                state_seq: 9,
                a: Matrix { rows: m as u32, cols: n as u32, data: vec![0.5; m * n] },
                lambda: vec![0.25; m],
                error_norm: 0.0,
            };
            assert_eq!(crate::encode(&c).len(), Contribution::encoded_len(id.len(), m, n), "{id} {m}×{n}");
        }
    }

    fn contribution() -> Contribution {
        Contribution { task_id: "pose".into(), priority: 1, state_seq: 3, a: Matrix::zeros(2, 7), lambda: vec![0.5, -0.5], error_norm: 0.1 }
    }

    #[test]
    fn good_contribution_passes() {
        assert_eq!(contribution().check(), Ok(()));
    }

    #[test]
    fn contribution_errors_name_field_and_value() {
        let mut c = contribution();
        c.priority = 0;
        assert_eq!(c.check().unwrap_err().to_string(), "priority 0 (must be ≥ 1)");

        let mut c = contribution();
        c.task_id.clear();
        assert_eq!(c.check(), Err(Invalid::EmptyTaskId));

        let mut c = contribution();
        c.a.data.pop();
        assert_eq!(c.check().unwrap_err().to_string(), "a has 13 numbers, expected 2×7 = 14");

        let mut c = contribution();
        c.lambda.push(1.0);
        assert_eq!(c.check().unwrap_err().to_string(), "lambda has 3 numbers, expected 2");

        let mut c = contribution();
        c.a.rows = 4;
        c.a.data = vec![0.0; 28];
        c.lambda = vec![0.0, 1.0, 2.0, f64::NAN];
        assert_eq!(c.check().unwrap_err().to_string(), "lambda[3] is NaN");

        let mut c = contribution();
        c.a.data[9] = f64::NEG_INFINITY;
        assert_eq!(c.check().unwrap_err().to_string(), "a[1,2] is -inf");

        let mut c = contribution();
        c.error_norm = f64::INFINITY;
        assert_eq!(c.check().unwrap_err().to_string(), "error_norm is inf");
    }

    #[test]
    fn shape_error_does_not_overflow() {
        let m = Matrix { rows: u32::MAX, cols: u32::MAX, data: vec![] };
        assert_eq!(m.check().unwrap_err().to_string(), "matrix has 0 numbers, expected 4294967295×4294967295 = 18446744065119617025");
    }

    #[test]
    fn command_check() {
        let c = Command { seq: 1, q_v: vec![0.0; 7], qdot_v: vec![0.0; 7], combiner_id: "main".into() };
        assert_eq!(c.check(7), Ok(()));
        assert_eq!(c.check(6).unwrap_err().to_string(), "q_v has 7 numbers, expected 6");
        let mut bad = c.clone();
        bad.qdot_v[5] = f64::NAN;
        assert_eq!(bad.check(7).unwrap_err().to_string(), "qdot_v[5] is NaN");
        let mut short = c;
        short.qdot_v.pop();
        assert_eq!(short.check(7).unwrap_err().to_string(), "qdot_v has 6 numbers, expected 7");
    }

    #[test]
    fn matrix_check() {
        assert_eq!(Matrix::zeros(6, 7).check(), Ok(()));
        let mut m = Matrix::zeros(6, 7);
        m.data[41] = f64::NAN;
        assert_eq!(m.check().unwrap_err().to_string(), "matrix[5,6] is NaN");
    }

    #[test]
    fn task_errors_check() {
        let entry = |task, priority, error_norm| crate::TaskError { task, priority, state_seq: 3, error_norm };
        let mut m = TaskErrors {
            seq: 0,
            combiner_id: "main".into(),
            task_ids: vec!["wipe".into(), "posture".into()],
            entries: vec![entry(0, 1, 0.5), entry(1, 3, 0.0)],
        };
        assert_eq!(m.check(), Ok(()));
        m.entries.push(entry(2, 1, 0.5));
        assert_eq!(m.check().unwrap_err().to_string(), "entries[2].task is 2, past the end of a list of 2");
        m.entries[2] = entry(1, 0, 0.5);
        assert_eq!(m.check(), Err(Invalid::ZeroPriority));
        m.entries[2] = entry(1, 2, f64::INFINITY);
        assert_eq!(m.check().unwrap_err().to_string(), "entries[2].error_norm is inf");
        m.entries.pop();
        m.task_ids[1].clear();
        assert_eq!(m.check(), Err(Invalid::EmptyTaskId));
    }
}
