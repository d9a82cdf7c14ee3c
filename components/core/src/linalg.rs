//! The linear algebra of the hierarchy: a singular value decomposition, the Moore–Penrose
//! pseudo-inverse with a stated rank tolerance and optional damping, and kernels.
//!
//! The SVD is one-sided Jacobi (Hestenes): it orthogonalises the columns of a tall matrix
//! by plane rotations. For the small, often already orthogonal matrices of a task stack
//! (A = I or K, a single row, J^{T+}K) it converges in a sweep or two, has high relative
//! accuracy, and needs no allocation beyond its inputs.

use nalgebra::{DMatrix, DVector};

/// When a singular value counts as zero.
///
/// A singular value σ_k of a level's matrix counts as non-zero iff
/// σ_k > `relative` · σ_ref and σ_k > `absolute`, where σ_ref is the Frobenius norm of the
/// level's own, unprojected A (an upper bound of its largest singular value that costs no
/// decomposition).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RankTolerance {
    /// Relative threshold (default 1e-9).
    pub relative: f64,
    /// Absolute threshold (default 1e-12).
    pub absolute: f64,
}

impl Default for RankTolerance {
    fn default() -> Self {
        RankTolerance { relative: 1e-9, absolute: 1e-12 }
    }
}

impl RankTolerance {
    /// The threshold a singular value must exceed, for a matrix whose largest singular
    /// value is `sigma_ref`.
    pub fn threshold(&self, sigma_ref: f64) -> f64 {
        (self.relative * sigma_ref).max(self.absolute)
    }
}

/// Thin SVD of a matrix M (r × c) with its columns as the factored side:
/// M = U diag(σ) Vᵀ with U r×c (columns of unit length where σ > 0, zero otherwise),
/// V c×c orthogonal. Singular values are not sorted.
#[derive(Debug, Clone)]
pub struct ColumnSvd {
    /// Left factor, r × c.
    pub u: DMatrix<f64>,
    /// Singular values, c.
    pub sigma: DVector<f64>,
    /// Right factor, c × c, orthogonal.
    pub v: DMatrix<f64>,
}

/// Largest number of Jacobi sweeps; double precision converges in well under 20.
const MAX_SWEEPS: usize = 60;

/// One-sided Jacobi SVD of `m`, consumed as the working matrix. Best for tall or square
/// matrices; a wide one works too, its surplus columns converging to zero.
pub fn column_svd(mut m: DMatrix<f64>) -> ColumnSvd {
    let (r, c) = m.shape();
    let mut v = DMatrix::<f64>::identity(c, c);
    // Squared column norms, updated by each rotation within a sweep.
    let mut norms = vec![0.0; c];
    // Columns this small are rounding noise of a rank-deficient matrix: rotating them
    // against each other would never converge and changes nothing.
    let negligible = m.norm_squared() * f64::EPSILON * f64::EPSILON;
    for _ in 0..MAX_SWEEPS {
        // Refreshed every sweep: the running updates lose digits on cancelling columns.
        for (k, norm) in norms.iter_mut().enumerate() {
            *norm = m.column(k).norm_squared();
        }
        let mut rotated = false;
        for p in 0..c {
            for q in (p + 1)..c {
                let (alpha, beta) = (norms[p], norms[q]);
                if alpha <= negligible || beta <= negligible {
                    continue;
                }
                let data = m.as_slice();
                let gamma: f64 = data[p * r..(p + 1) * r].iter().zip(&data[q * r..(q + 1) * r]).map(|(x, y)| x * y).sum();
                // Columns already orthogonal to working precision: no rotation.
                if gamma.abs() <= f64::EPSILON * (alpha * beta).sqrt() {
                    continue;
                }
                rotated = true;
                let zeta = (beta - alpha) / (2.0 * gamma);
                let t = zeta.signum() / (zeta.abs() + (1.0 + zeta * zeta).sqrt());
                let cos = 1.0 / (1.0 + t * t).sqrt();
                let sin = cos * t;
                rotate_columns(m.as_mut_slice(), r, p, q, cos, sin);
                rotate_columns(v.as_mut_slice(), c, p, q, cos, sin);
                norms[p] = alpha - t * gamma;
                norms[q] = beta + t * gamma;
            }
        }
        if !rotated {
            break;
        }
    }
    let mut sigma = DVector::zeros(c);
    for k in 0..c {
        // Recomputed once at the end: the running updates drift by rounding.
        let norm = m.column(k).norm();
        sigma[k] = norm;
        if norm > 0.0 {
            m.column_mut(k).unscale_mut(norm);
        }
    }
    ColumnSvd { u: m, sigma, v }
}

/// Rotates columns p < q of a column-major matrix with `rows` rows by (cos, sin).
fn rotate_columns(data: &mut [f64], rows: usize, p: usize, q: usize, cos: f64, sin: f64) {
    let (head, tail) = data.split_at_mut(q * rows);
    let (cp, cq) = (&mut head[p * rows..(p + 1) * rows], &mut tail[..rows]);
    for (a, b) in cp.iter_mut().zip(cq.iter_mut()) {
        let (x, y) = (*a, *b);
        *a = cos * x - sin * y;
        *b = sin * x + cos * y;
    }
}

/// The pseudo-inverse of a matrix A (m × n) from its SVD A = R Σ Lᵀ, held as
/// A⁺ = L Σ⁺ Rᵀ (n × m) with Σ⁺ = σ/(σ² + μ²) above the rank threshold and 0 below
/// (or, with a floor ε, σ/(max(σ, ε)² + μ²): [`PseudoInverse::filtered_of_transpose`]).
///
/// The Jacobi SVD runs on whichever of A and Aᵀ is tall, so that it converges in few
/// sweeps.
#[derive(Debug, Clone)]
pub struct PseudoInverse {
    /// L: n × k, orthonormal where kept; spans the row space of A.
    left: DMatrix<f64>,
    /// R: m × k.
    right: DMatrix<f64>,
    inverse_sigma: DVector<f64>,
    rank: usize,
}

impl PseudoInverse {
    /// Decomposes `a` (m × n). Singular values at or below `threshold` are dropped; the
    /// rest are inverted with damping μ (`damping`; 0 gives the Moore–Penrose inverse).
    pub fn new(a: &DMatrix<f64>, threshold: f64, damping: f64) -> Self {
        Self::of_transpose(a.transpose(), threshold, damping)
    }

    /// As [`PseudoInverse::new`] for A, given Aᵀ (n × m).
    pub fn of_transpose(a_transpose: DMatrix<f64>, threshold: f64, damping: f64) -> Self {
        Self::filtered_of_transpose(a_transpose, threshold, damping, 0.0)
    }

    /// As [`PseudoInverse::of_transpose`], with the singular values below `floor` ε
    /// inverted as if they were ε: Σ⁺ = σ/(max(σ, ε)² + μ²). Without damping that is 1/σ
    /// down to ε and σ/ε² below, continuous and at most 1/ε (numerical filtering of small
    /// singular values, Maciejewski and Klein, "Numerical filtering for the operation of
    /// robotic manipulators through kinematically singular configurations", 1988). The
    /// directions with σ ≥ ε are inverted exactly.
    pub fn filtered_of_transpose(a_transpose: DMatrix<f64>, threshold: f64, damping: f64, floor: f64) -> Self {
        let (left, right, sigma) = if a_transpose.nrows() >= a_transpose.ncols() {
            // Aᵀ = U Σ Vᵀ, so A = V Σ Uᵀ: L = U, R = V.
            let svd = column_svd(a_transpose);
            (svd.u, svd.v, svd.sigma)
        } else {
            // A tall: A = U Σ Vᵀ, so L = V, R = U.
            let svd = column_svd(a_transpose.transpose());
            (svd.v, svd.u, svd.sigma)
        };
        let mut rank = 0;
        let inverse_sigma = sigma.map(|s| {
            if s > threshold {
                rank += 1;
                let f = s.max(floor);
                s / (f * f + damping * damping)
            } else {
                0.0
            }
        });
        PseudoInverse { left, right, inverse_sigma, rank }
    }

    /// Numerical rank of A.
    pub fn rank(&self) -> usize {
        self.rank
    }

    /// A⁺ y for y of length m.
    pub fn apply(&self, y: &DVector<f64>) -> DVector<f64> {
        let mut w = self.right.tr_mul(y);
        w.component_mul_assign(&self.inverse_sigma);
        &self.left * w
    }

    /// The explicit n × m matrix A⁺.
    pub fn matrix(&self) -> DMatrix<f64> {
        let mut l = self.left.clone();
        for (k, mut col) in l.column_iter_mut().enumerate() {
            col *= self.inverse_sigma[k];
        }
        l * self.right.transpose()
    }

    /// Orthonormal basis (n × rank) of the row space of A: the columns of L whose singular
    /// values passed the threshold.
    pub fn row_space(&self) -> DMatrix<f64> {
        // Kept singular values have a non-zero inverse even with damping (σ > 0).
        let kept: Vec<usize> = (0..self.inverse_sigma.len()).filter(|&k| self.inverse_sigma[k] != 0.0).collect();
        self.left.select_columns(kept.iter())
    }
}

/// Moore–Penrose pseudo-inverse of `a` with the default relative tolerance.
pub fn pinv(a: &DMatrix<f64>) -> DMatrix<f64> {
    PseudoInverse::new(a, RankTolerance::default().threshold(a.norm()), 0.0).matrix()
}

/// Orthonormal basis of the kernel of `a` (m × n) as the columns of an n × (n − rank)
/// matrix: the right singular vectors whose singular values are at or below `threshold`.
pub fn kernel(a: &DMatrix<f64>, threshold: f64) -> DMatrix<f64> {
    let svd = column_svd(a.clone());
    let kept: Vec<usize> = (0..a.ncols()).filter(|&k| svd.sigma[k] <= threshold).collect();
    svd.v.select_columns(kept.iter())
}

/// Orthogonal projector N(X) = ker(X) ker(X)ᵀ onto the kernel of `x` (eq. 25; the paper
/// stores the basis as rows, hence its transpose on the other factor).
pub fn nullspace_projector(x: &DMatrix<f64>, threshold: f64) -> DMatrix<f64> {
    let z = kernel(x, threshold);
    &z * z.transpose()
}
