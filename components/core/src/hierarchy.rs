//! The strict task hierarchy of section V-B: recursive nullspace projection (eq. 26, the
//! default, or eq. 27), joint-limit locking (section V-C) or its continuous counterpart
//! ([`crate::joint_limits`]), and velocity-limit scaling.
//!
//! The projector N([A_0 … A_{i−1}]ᵀ) of eq. 25 is never formed. Instead the solver keeps
//! an orthonormal basis W of the row space of all higher levels, so that
//! N x = x − W Wᵀ x, and extends W by the part of each level's rows that W does not yet
//! span. For eq. 27 that projected part is exactly (A_i N)ᵀ, whose decomposition gives
//! both the pseudo-inverse and the new basis vectors.

pub use crate::joint_limits::LimitHandling;
use crate::linalg::{PseudoInverse, RankTolerance};
use crate::model::JointLimits;
use nalgebra::{DMatrix, DVector};
use std::fmt;

/// Which recursion of section V-B combines the levels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Method {
    /// Eq. 26: q̇_vi = N_i A_i⁺ (λ_i − A_i Σ_{j<i} q̇_vj). Optimal in joint space; the
    /// paper's choice.
    #[default]
    Eq26,
    /// Eq. 27: q̇_vi = (A_i N_i)⁺ (λ_i − A_i Σ_{j<i} q̇_vj). Optimal in task space.
    Eq27,
}

impl std::str::FromStr for Method {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "eq26" => Ok(Method::Eq26),
            "eq27" => Ok(Method::Eq27),
            other => Err(format!("unknown method '{other}' (expected \"eq26\" or \"eq27\")")),
        }
    }
}

/// Numerical settings of the combination.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct HierarchyOptions {
    /// Eq. 26 or eq. 27.
    pub method: Method,
    /// When a singular value counts as zero.
    pub tolerance: RankTolerance,
    /// Damping μ of every pseudo-inverse (σ/(σ² + μ²)); 0 for none. The nullspaces stay
    /// exact, so damping never lets a lower level disturb a higher one.
    pub damping: f64,
    /// A floor on the singular values each level is inverted with, relative to the level's
    /// size: below ε_i = `singular_floor` · ‖A_i‖_F (over the free joints) a direction is
    /// inverted as σ/ε_i² instead of 1/σ ([`PseudoInverse::filtered_of_transpose`]), so no
    /// gain exceeds 1/ε_i; directions with σ ≥ ε_i are inverted exactly. No units, so one
    /// value suits levels of any scale; the nullspaces stay exact, as with `damping`.
    /// 0 (the default) for none.
    pub singular_floor: f64,
}

/// One task's rows: λ = A q̇_v (eq. 24) at a priority (1 = highest).
#[derive(Debug, Clone, PartialEq)]
pub struct TaskRows {
    /// Priority; tasks of equal priority stack into one level.
    pub priority: u32,
    /// A, m × n.
    pub a: DMatrix<f64>,
    /// λ = Λσ̃ − η, m.
    pub lambda: DVector<f64>,
}

/// A level of the hierarchy: every task of one priority, stacked.
#[derive(Debug, Clone, PartialEq)]
pub struct Level {
    /// The shared priority.
    pub priority: u32,
    /// The stacked A.
    pub a: DMatrix<f64>,
    /// The stacked λ.
    pub lambda: DVector<f64>,
}

/// Why a stack of tasks cannot be combined.
#[derive(Debug, Clone, PartialEq)]
pub enum StackError {
    /// A task's A has the wrong number of columns.
    Columns { task: usize, found: usize, expected: usize },
    /// A task's λ does not have one entry per row of A.
    Rows { task: usize, rows: usize, lambda: usize },
    /// Priority 0 (1 is the highest).
    PriorityZero { task: usize },
    /// A non-finite number in A or λ.
    NotFinite { task: usize, field: &'static str },
    /// A number so large that the decomposition's squares would overflow.
    OutOfRange { task: usize, field: &'static str, value: f64 },
}

/// Largest magnitude accepted in A and λ: squares and sums of squares stay finite.
pub const MAX_MAGNITUDE: f64 = 1e100;

impl StackError {
    /// Index of the offending task in the input.
    pub fn task(&self) -> usize {
        match *self {
            StackError::Columns { task, .. }
            | StackError::Rows { task, .. }
            | StackError::PriorityZero { task }
            | StackError::NotFinite { task, .. }
            | StackError::OutOfRange { task, .. } => task,
        }
    }

    /// What is wrong with it, without the task.
    pub fn reason(&self) -> String {
        match self {
            StackError::Columns { found, expected, .. } => format!("A has {found} columns, expected n = {expected}"),
            StackError::Rows { rows, lambda, .. } => format!("A has {rows} rows but lambda has {lambda} entries"),
            StackError::PriorityZero { .. } => "priority 0 (1 is the highest)".into(),
            StackError::NotFinite { field, .. } => format!("{field} holds a non-finite number"),
            StackError::OutOfRange { field, value, .. } => format!("{field} holds {value:e}, beyond the accepted magnitude {MAX_MAGNITUDE:e}"),
        }
    }
}

impl fmt::Display for StackError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "task {}: {}", self.task(), self.reason())
    }
}

impl std::error::Error for StackError {}

/// Sorts tasks by priority and stacks equal priorities into one level (in input order).
pub fn stack_levels(n: usize, tasks: &[TaskRows]) -> Result<Vec<Level>, StackError> {
    for (i, t) in tasks.iter().enumerate() {
        if t.priority == 0 {
            return Err(StackError::PriorityZero { task: i });
        }
        if t.a.ncols() != n {
            return Err(StackError::Columns { task: i, found: t.a.ncols(), expected: n });
        }
        if t.a.nrows() != t.lambda.len() {
            return Err(StackError::Rows { task: i, rows: t.a.nrows(), lambda: t.lambda.len() });
        }
        if !t.a.iter().all(|v| v.is_finite()) {
            return Err(StackError::NotFinite { task: i, field: "A" });
        }
        if !t.lambda.iter().all(|v| v.is_finite()) {
            return Err(StackError::NotFinite { task: i, field: "lambda" });
        }
        for (field, values) in [("A", t.a.as_slice()), ("lambda", t.lambda.as_slice())] {
            if let Some(&value) = values.iter().find(|v| v.abs() > MAX_MAGNITUDE) {
                return Err(StackError::OutOfRange { task: i, field, value });
            }
        }
    }
    let mut priorities: Vec<u32> = tasks.iter().map(|t| t.priority).collect();
    priorities.sort_unstable();
    priorities.dedup();
    Ok(priorities
        .into_iter()
        .map(|priority| {
            let members: Vec<&TaskRows> = tasks.iter().filter(|t| t.priority == priority).collect();
            let rows: usize = members.iter().map(|t| t.a.nrows()).sum();
            let mut a = DMatrix::zeros(rows, n);
            let mut lambda = DVector::zeros(rows);
            let mut r = 0;
            for t in members {
                let m = t.a.nrows();
                a.rows_mut(r, m).copy_from(&t.a);
                lambda.rows_mut(r, m).copy_from(&t.lambda);
                r += m;
            }
            Level { priority, a, lambda }
        })
        .collect())
}

/// How many of each task's directions can act: the rank of A_i N, where N is the
/// projector onto the nullspace of every level *above* the task's own (eq. 25/26; tasks
/// of equal priority share a level and do not take freedom from each other). 0 means the
/// task has no effect: with eq. 26 its N A_i⁺ is zero.
///
/// One entry per task, in input order. Ranks use `tolerance` as the solver does: a
/// singular value of A_i N counts if it exceeds the threshold for the task's own,
/// unprojected ‖A_i‖_F, and the higher levels' directions are the same basis the solver
/// builds, level by level. Joint-limit locking is not considered (all joints free).
pub fn projected_ranks(n: usize, tasks: &[TaskRows], tolerance: RankTolerance) -> Result<Vec<usize>, StackError> {
    let levels = stack_levels(n, tasks)?;
    let mut ranks = vec![0; tasks.len()];
    // Orthonormal basis of the row space of all higher levels (n × k).
    let mut basis = DMatrix::<f64>::zeros(n, 0);
    // (A N)ᵀ = N Aᵀ: the rows with the higher levels' directions removed.
    let projected = |basis: &DMatrix<f64>, a: &DMatrix<f64>| {
        let a_t = a.transpose();
        if basis.ncols() == 0 {
            a_t
        } else {
            &a_t - basis * basis.tr_mul(&a_t)
        }
    };
    for level in &levels {
        if basis.ncols() == n {
            break; // nothing left for this level or any below it
        }
        for (rank, task) in ranks.iter_mut().zip(tasks).filter(|(_, t)| t.priority == level.priority) {
            if task.a.nrows() > 0 {
                *rank = PseudoInverse::of_transpose(projected(&basis, &task.a), tolerance.threshold(task.a.norm()), 0.0).rank();
            }
        }
        if level.a.nrows() > 0 {
            let directions = PseudoInverse::of_transpose(projected(&basis, &level.a), tolerance.threshold(level.a.norm()), 0.0).row_space();
            let k = basis.ncols();
            basis = DMatrix::from_fn(n, k + directions.ncols(), |r, c| if c < k { basis[(r, c)] } else { directions[(r, c - k)] });
        }
    }
    Ok(ranks)
}

/// What the combination did at one level.
#[derive(Debug, Clone, PartialEq)]
pub struct LevelReport {
    /// The level's priority.
    pub priority: u32,
    /// Stacked rows m_i.
    pub rows: usize,
    /// Rank of A_i within the nullspace of the higher levels: the directions it claimed.
    pub rank: usize,
    /// ‖A_i q̇_v − λ_i‖ for the final q̇_v.
    pub residual: f64,
}

/// The combined virtual joint velocity and how it came about.
#[derive(Debug, Clone, PartialEq)]
pub struct Solution {
    /// q̇_v, n.
    pub qdot_v: DVector<f64>,
    /// One report per level, highest priority first.
    pub levels: Vec<LevelReport>,
    /// Factor (≤ 1) by which q̇_v was scaled down to respect the velocity limits.
    pub velocity_scale: f64,
    /// Joints held still (given, or locked at a limit), as a mask.
    pub locked: Vec<bool>,
    /// How far each joint is taken out of the hierarchy: 1 for a joint in `locked`, 0 for a
    /// free one, the activation h_j in between for a joint inside the band of
    /// [`LimitHandling::Smooth`] ([`crate::joint_limits`]).
    pub activation: Vec<f64>,
}

/// Eq. 26/27 over the free joints only: locked joints are removed from every A, which is
/// the column zeroing of section V-C done exactly (the joint becomes a static connection
/// and gets exactly zero velocity). Returns q̇_v (n) and the rank each level claimed.
pub fn combine(levels: &[Level], locked: &[bool], options: &HierarchyOptions) -> (DVector<f64>, Vec<usize>) {
    let n = locked.len();
    let free: Vec<usize> = (0..n).filter(|&j| !locked[j]).collect();
    let nf = free.len();
    let mut qdot = DVector::<f64>::zeros(nf);
    let mut ranks = Vec::with_capacity(levels.len());
    // Orthonormal basis of the row space of all higher levels (n_f × k).
    let mut basis = DMatrix::<f64>::zeros(nf, 0);
    for (index, level) in levels.iter().enumerate() {
        let a_free = level.a.select_columns(free.iter());
        if basis.ncols() == nf || a_free.nrows() == 0 {
            // The higher levels use every free direction: nothing is left for this one.
            ranks.push(0);
            continue;
        }
        let size = a_free.norm();
        let threshold = options.tolerance.threshold(size);
        let floor = options.singular_floor * size;
        let residual = &level.lambda - &a_free * &qdot;
        let a_t = a_free.transpose();
        let k = basis.ncols();
        // (A_i N)ᵀ = N A_iᵀ: the rows of A_i with the higher levels' directions removed.
        let project = |m: &DMatrix<f64>| if k == 0 { m.clone() } else { m - &basis * basis.tr_mul(m) };
        let last = index + 1 == levels.len();
        let (rank, directions) = match options.method {
            Method::Eq26 => {
                let pinv = PseudoInverse::filtered_of_transpose(a_t.clone(), threshold, options.damping, floor);
                let step = pinv.apply(&residual);
                qdot += if k == 0 { step } else { &step - &basis * basis.tr_mul(&step) };
                if k == 0 {
                    // Nothing above: N = I and A_i N = A_i, already decomposed.
                    (pinv.rank(), Some(pinv.row_space()))
                } else if last && pinv.rank() == nf {
                    // A_i has full column rank, so A_i N has the rank of N; no basis needed.
                    (nf - k, None)
                } else {
                    let directions = PseudoInverse::of_transpose(project(&a_t), threshold, 0.0).row_space();
                    (directions.ncols(), Some(directions))
                }
            }
            Method::Eq27 => {
                let pinv = PseudoInverse::filtered_of_transpose(project(&a_t), threshold, options.damping, floor);
                qdot += pinv.apply(&residual);
                (pinv.rank(), Some(pinv.row_space()))
            }
        };
        ranks.push(rank);
        if let Some(directions) = directions.filter(|d| !last && d.ncols() > 0) {
            basis = DMatrix::from_fn(nf, k + directions.ncols(), |r, c| if c < k { basis[(r, c)] } else { directions[(r, c - k)] });
        }
    }
    let mut full = DVector::zeros(n);
    for (k, &j) in free.iter().enumerate() {
        full[j] = qdot[k];
    }
    (full, ranks)
}

/// Where the joints are, for joint-limit handling (section V-C).
#[derive(Debug, Clone, Copy)]
pub struct LimitState<'a> {
    /// The virtual configuration q_v.
    pub q_v: &'a [f64],
    /// Position limits of each joint.
    pub limits: &'a [JointLimits],
    /// [`LimitHandling::Lock`]: a joint within this distance of a limit counts as at it
    /// (rad or m). Not used by [`LimitHandling::Smooth`].
    pub margin: f64,
    /// Lock (section V-C, the default) or the continuous handling.
    pub handling: LimitHandling,
}

/// The full pipeline: combine (eq. 26/27); then, with [`LimitHandling::Lock`], lock every
/// joint that sits at a position limit and would move further out and combine again until
/// none does (section V-C), or, with [`LimitHandling::Smooth`], take the joints inside the
/// band out of the hierarchy continuously ([`crate::joint_limits::smooth`]); then scale
/// q̇_v down as a whole so that no joint exceeds its velocity limit.
///
/// `locked` holds joints the caller wants still; `velocity_limits` (|q̇_v,j| ≤ v_j) is
/// optional.
pub fn solve(
    levels: &[Level],
    n: usize,
    locked: &[usize],
    joint_limits: Option<LimitState<'_>>,
    velocity_limits: Option<&[f64]>,
    options: &HierarchyOptions,
) -> Solution {
    let mut mask = vec![false; n];
    for &j in locked {
        mask[j] = true;
    }
    let (mut qdot_v, mut ranks) = combine(levels, &mask, options);
    let mut activation: Vec<f64> = mask.iter().map(|&l| if l { 1.0 } else { 0.0 }).collect();
    match joint_limits {
        Some(state @ LimitState { handling: LimitHandling::Smooth { band }, .. }) => {
            let smoothed = crate::joint_limits::smooth(levels, &mask, (qdot_v, ranks), &state, band, options);
            (qdot_v, ranks, activation, mask) = (smoothed.qdot_v, smoothed.ranks, smoothed.activation, smoothed.locked);
        }
        Some(state) => {
            // Each pass locks at least one more joint, so this ends within n passes.
            loop {
                let mut changed = false;
                for j in 0..n {
                    if mask[j] {
                        continue;
                    }
                    let lim = state.limits[j];
                    let outward =
                        (state.q_v[j] >= lim.upper - state.margin && qdot_v[j] > 0.0) || (state.q_v[j] <= lim.lower + state.margin && qdot_v[j] < 0.0);
                    if outward {
                        mask[j] = true;
                        activation[j] = 1.0;
                        changed = true;
                    }
                }
                if !changed {
                    break;
                }
                (qdot_v, ranks) = combine(levels, &mask, options);
            }
        }
        None => {}
    }
    let mut velocity_scale = 1.0_f64;
    if let Some(limits) = velocity_limits {
        for (v, limit) in qdot_v.iter().zip(limits) {
            if v.abs() > *limit {
                velocity_scale = velocity_scale.min(limit / v.abs());
            }
        }
        qdot_v *= velocity_scale;
    }
    let levels = levels
        .iter()
        .zip(ranks)
        .map(|(level, rank)| LevelReport { priority: level.priority, rows: level.a.nrows(), rank, residual: (&level.a * &qdot_v - &level.lambda).norm() })
        .collect();
    Solution { qdot_v, levels, velocity_scale, locked: mask, activation }
}

/// One Euler step q_v(k+1) = q_v(k) + Δt q̇_v(k), clamped to the position limits.
pub fn integrate(q_v: &[f64], qdot_v: &DVector<f64>, dt: f64, limits: &[JointLimits]) -> Vec<f64> {
    q_v.iter()
        .zip(qdot_v.iter())
        .zip(limits)
        .map(|((q, v), lim)| (q + dt * v).clamp(lim.lower, lim.upper))
        .collect()
}
