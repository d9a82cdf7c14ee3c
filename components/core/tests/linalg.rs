//! strata-core's linear algebra against independent evidence: nalgebra's own SVD and
//! pseudo-inverse, the four Penrose conditions, and the closed form of damped least
//! squares.

mod common;

use common::Rng;
use nalgebra::{DMatrix, DVector};
use std::sync::mpsc;
use std::time::Duration;
use strata_core::linalg::{column_svd, kernel, nullspace_projector, pinv, PseudoInverse, RankTolerance};

/// A random r × c matrix of rank `rank` (≤ min(r, c)): the product of an r × rank and a
/// rank × c factor. Rank 0 is the zero matrix.
fn low_rank(rng: &mut Rng, r: usize, c: usize, rank: usize) -> DMatrix<f64> {
    if rank == 0 {
        return DMatrix::zeros(r, c);
    }
    rng.matrix(r, rank, -1.0, 1.0) * rng.matrix(rank, c, -1.0, 1.0)
}

/// (rows, columns, rank) of the matrices every test runs on: tall, square, wide, full
/// rank and rank-deficient, zero, single row and single column.
const SHAPES: &[(usize, usize, usize)] = &[
    (6, 3, 3),
    (9, 4, 4),
    (5, 5, 5),
    (7, 7, 7),
    (3, 6, 3),
    (2, 7, 2),
    (4, 9, 4),
    (8, 5, 2),
    (5, 8, 3),
    (6, 6, 4),
    (7, 7, 1),
    (3, 9, 1),
    (9, 3, 1),
    (4, 4, 0),
    (3, 6, 0),
    (6, 3, 0),
    (1, 7, 1),
    (7, 1, 1),
    (1, 1, 1),
    (1, 5, 0),
    (5, 1, 0),
];

/// Every shape, several random draws each.
fn cases(seed: u64) -> Vec<(DMatrix<f64>, usize)> {
    let mut rng = Rng::new(seed);
    let mut out = Vec::new();
    for &(r, c, k) in SHAPES {
        for _ in 0..8 {
            out.push((low_rank(&mut rng, r, c, k), k));
        }
    }
    out
}

/// Rank by nalgebra's SVD: singular values above 1e-9 of the largest.
fn reference_rank(a: &DMatrix<f64>) -> usize {
    let s = a.clone().svd(false, false).singular_values;
    let top = s.max();
    s.iter().filter(|&&x| x > 1e-9 * top && x > 1e-12).count()
}

fn max_abs(m: &DMatrix<f64>) -> f64 {
    m.iter().fold(0.0_f64, |acc, v| acc.max(v.abs()))
}

fn assert_orthonormal_columns(q: &DMatrix<f64>, tol: f64, what: &str) {
    let gram = q.transpose() * q;
    let err = max_abs(&(gram - DMatrix::identity(q.ncols(), q.ncols())));
    assert!(err < tol, "{what}: columns not orthonormal, |QᵀQ − I| = {err:e}");
}

/// Checks one column SVD against nalgebra's: sorted singular values, reconstruction,
/// orthogonal V, unit U columns where σ is clearly non-zero and orthogonal among them.
fn check_svd(m: &DMatrix<f64>) {
    let (r, c) = m.shape();
    let svd = column_svd(m.clone());
    assert_eq!(svd.u.shape(), (r, c), "U shape for {r}×{c}");
    assert_eq!(svd.sigma.len(), c, "σ length for {r}×{c}");
    assert_eq!(svd.v.shape(), (c, c), "V shape for {r}×{c}");
    let scale = m.norm().max(1.0);

    // Reconstruction M = U diag(σ) Vᵀ.
    let rebuilt = &svd.u * DMatrix::from_diagonal(&svd.sigma) * svd.v.transpose();
    let err = max_abs(&(&rebuilt - m));
    assert!(err < 1e-12 * scale, "{r}×{c}: |U Σ Vᵀ − M| = {err:e}");

    // V orthogonal (both ways: it is square).
    assert_orthonormal_columns(&svd.v, 1e-12, &format!("{r}×{c} V"));
    let err = max_abs(&(&svd.v * svd.v.transpose() - DMatrix::identity(c, c)));
    assert!(err < 1e-12, "{r}×{c}: |V Vᵀ − I| = {err:e}");

    // Singular values, sorted, equal nalgebra's (padded with zeros for wide matrices).
    let mut ours: Vec<f64> = svd.sigma.iter().copied().collect();
    assert!(ours.iter().all(|s| *s >= 0.0), "{r}×{c}: negative σ in {ours:?}");
    ours.sort_by(|a, b| b.partial_cmp(a).unwrap());
    let mut theirs: Vec<f64> = m.clone().svd(false, false).singular_values.iter().copied().collect();
    theirs.sort_by(|a, b| b.partial_cmp(a).unwrap());
    theirs.resize(c, 0.0);
    for (k, (a, b)) in ours.iter().zip(&theirs).enumerate() {
        assert!((a - b).abs() < 1e-12 * scale, "{r}×{c}: σ_{k} = {a:e}, nalgebra {b:e}");
    }

    // Columns of U with clearly non-zero σ are orthonormal.
    let top = ours[0];
    let kept: Vec<usize> = (0..c).filter(|&k| svd.sigma[k] > 1e-6 * top && svd.sigma[k] > 0.0).collect();
    let u_kept = svd.u.select_columns(kept.iter());
    assert_orthonormal_columns(&u_kept, 1e-10, &format!("{r}×{c} U (σ > 0)"));
    // Where σ is exactly 0, U's column is zero.
    for k in (0..c).filter(|&k| svd.sigma[k] == 0.0) {
        assert_eq!(svd.u.column(k).norm(), 0.0, "{r}×{c}: U column {k} of σ = 0 is not zero");
    }
}

#[test]
fn column_svd_matches_nalgebra_on_tall_square_wide_and_rank_deficient_matrices() {
    for (m, _) in cases(11) {
        check_svd(&m);
    }
}

#[test]
fn column_svd_of_the_zero_matrix_is_zero_with_identity_v() {
    for (r, c) in [(3, 3), (1, 4), (4, 1), (2, 6), (6, 2)] {
        let svd = column_svd(DMatrix::zeros(r, c));
        assert!(svd.sigma.iter().all(|&s| s == 0.0), "σ of zero {r}×{c}: {}", svd.sigma);
        assert_eq!(svd.v, DMatrix::identity(c, c), "nothing to rotate in a zero {r}×{c}");
        assert!(svd.u.iter().all(|&x| x == 0.0));
    }
}

/// `f` on another thread, or panic after `secs`: the test fails instead of hanging.
fn within<T: Send + 'static>(secs: u64, f: impl FnOnce() -> T + Send + 'static) -> T {
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(f());
    });
    rx.recv_timeout(Duration::from_secs(secs)).expect("column_svd did not return in time")
}

/// A 7×16 and a 16×7 matrix: the Jacobi iteration must reach orthogonal columns of M V
/// (its own convergence criterion, checked here independently), not stop at a sweep cap.
#[test]
fn column_svd_converges_on_wide_7x16_and_tall_16x7_matrices() {
    let mut rng = Rng::new(12);
    let mut inputs = Vec::new();
    for _ in 0..20 {
        inputs.push(rng.matrix(7, 16, -1.0, 1.0));
        inputs.push(rng.matrix(16, 7, -1.0, 1.0));
        inputs.push(low_rank(&mut rng, 7, 16, 4));
        inputs.push(low_rank(&mut rng, 16, 7, 4));
    }
    let checked = inputs.clone();
    let results = within(60, move || inputs.into_iter().map(column_svd).collect::<Vec<_>>());
    for (m, svd) in checked.iter().zip(&results) {
        let (r, c) = m.shape();
        let scale = m.norm();
        let rebuilt = &svd.u * DMatrix::from_diagonal(&svd.sigma) * svd.v.transpose();
        let err = max_abs(&(&rebuilt - m));
        assert!(err < 1e-12 * scale, "{r}×{c}: |U Σ Vᵀ − M| = {err:e}");
        // M V has mutually orthogonal columns: off-diagonal of (MV)ᵀ(MV) vanishes.
        let mv = m * &svd.v;
        let mut gram = mv.transpose() * &mv;
        gram.fill_diagonal(0.0);
        let off = max_abs(&gram);
        assert!(off < 1e-12 * scale * scale, "{r}×{c}: columns of M V not orthogonal, {off:e}");
        // A wide matrix has at most r non-zero singular values.
        let rank = reference_rank(m);
        let mut s: Vec<f64> = svd.sigma.iter().copied().collect();
        s.sort_by(|a, b| b.partial_cmp(a).unwrap());
        assert!(s[rank..].iter().all(|&x| x < 1e-12 * scale), "{r}×{c} rank {rank}: σ = {s:?}");
    }
}

/// The four Penrose conditions for X = A⁺.
fn check_penrose(a: &DMatrix<f64>, x: &DMatrix<f64>, what: &str) {
    let (m, n) = a.shape();
    assert_eq!(x.shape(), (n, m), "{what}: A⁺ shape");
    let sa = a.norm().max(1.0);
    let sx = x.norm().max(1.0);
    let e1 = max_abs(&(a * x * a - a));
    assert!(e1 < 1e-10 * sa, "{what}: |A A⁺ A − A| = {e1:e}");
    let e2 = max_abs(&(x * a * x - x));
    assert!(e2 < 1e-10 * sx, "{what}: |A⁺ A A⁺ − A⁺| = {e2:e}");
    let ax = a * x;
    let e3 = max_abs(&(&ax - ax.transpose()));
    assert!(e3 < 1e-10, "{what}: A A⁺ not symmetric by {e3:e}");
    let xa = x * a;
    let e4 = max_abs(&(&xa - xa.transpose()));
    assert!(e4 < 1e-10, "{what}: A⁺ A not symmetric by {e4:e}");
}

#[test]
fn pinv_satisfies_the_four_penrose_conditions() {
    for (a, k) in cases(21) {
        let (m, n) = a.shape();
        let what = format!("{m}×{n} rank {k}");
        let x = pinv(&a);
        check_penrose(&a, &x, &what);
        // The Moore–Penrose inverse is unique: nalgebra's must be the same matrix.
        let theirs = a.clone().pseudo_inverse(1e-9 * a.norm().max(1e-300)).unwrap();
        let diff = max_abs(&(&x - &theirs));
        assert!(diff < 1e-9 * theirs.norm().max(1.0), "{what}: pinv differs from nalgebra's by {diff:e}");
    }
}

#[test]
fn pseudo_inverse_reports_the_rank_and_its_apply_equals_its_matrix() {
    let mut rng = Rng::new(22);
    for (a, k) in cases(23) {
        let (m, n) = a.shape();
        let threshold = RankTolerance::default().threshold(a.norm());
        let p = PseudoInverse::new(&a, threshold, 0.0);
        assert_eq!(p.rank(), k, "{m}×{n}: rank");
        assert_eq!(p.rank(), reference_rank(&a), "{m}×{n}: rank vs nalgebra");
        check_penrose(&a, &p.matrix(), &format!("{m}×{n} rank {k} (new)"));
        // Given Aᵀ instead of A: the same inverse.
        let q = PseudoInverse::of_transpose(a.transpose(), threshold, 0.0);
        assert!(max_abs(&(q.matrix() - p.matrix())) < 1e-10 * p.matrix().norm().max(1.0), "{m}×{n}: of_transpose differs");
        let y = rng.vector(m, -1.0, 1.0);
        let direct = p.matrix() * &y;
        let err = (p.apply(&y) - &direct).amax();
        assert!(err < 1e-12 * direct.norm().max(1.0), "{m}×{n}: apply differs from matrix() by {err:e}");
    }
}

/// σ/(σ² + μ²) from nalgebra's SVD: V diag(σ/(σ² + μ²)) Uᵀ.
fn damped_reference(a: &DMatrix<f64>, mu: f64) -> DMatrix<f64> {
    let svd = a.clone().svd(true, true);
    let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
    let d = svd.singular_values.map(|s| s / (s * s + mu * mu));
    vt.transpose() * DMatrix::from_diagonal(&d) * u.transpose()
}

#[test]
fn damping_gives_v_sigma_over_sigma2_plus_mu2_ut_and_the_damped_least_squares_formula() {
    let mut rng = Rng::new(31);
    for &(m, n) in &[(1, 7), (2, 7), (3, 6), (6, 6), (4, 4), (6, 3), (7, 2)] {
        for _ in 0..10 {
            let a = rng.matrix(m, n, -1.0, 1.0);
            for mu in [1e-3, 0.05, 0.3, 2.0] {
                let threshold = RankTolerance::default().threshold(a.norm());
                let ours = PseudoInverse::new(&a, threshold, mu).matrix();
                let svd_formula = damped_reference(&a, mu);
                let e = max_abs(&(&ours - &svd_formula));
                assert!(e < 1e-10 * svd_formula.norm().max(1.0), "{m}×{n} μ = {mu}: differs from V Σ_μ⁺ Uᵀ by {e:e}");
                // Damped least squares: Aᵀ(AAᵀ + μ²I)⁻¹ (= (AᵀA + μ²I)⁻¹Aᵀ, used when tall).
                let dls = if m <= n {
                    let g = &a * a.transpose() + DMatrix::identity(m, m) * (mu * mu);
                    a.transpose() * g.try_inverse().unwrap()
                } else {
                    let g = a.transpose() * &a + DMatrix::identity(n, n) * (mu * mu);
                    g.try_inverse().unwrap() * a.transpose()
                };
                let e = max_abs(&(&ours - &dls));
                assert!(e < 1e-9 * dls.norm().max(1.0), "{m}×{n} μ = {mu}: differs from damped least squares by {e:e}");
            }
        }
    }
}

#[test]
fn damping_keeps_the_rank_and_row_space_of_rank_deficient_matrices() {
    for (a, k) in cases(32) {
        let (m, n) = a.shape();
        let threshold = RankTolerance::default().threshold(a.norm());
        let plain = PseudoInverse::new(&a, threshold, 0.0);
        let damped = PseudoInverse::new(&a, threshold, 0.1);
        assert_eq!(damped.rank(), k, "{m}×{n}: damping changed the rank");
        let (p, q) = (plain.row_space(), damped.row_space());
        assert_eq!(q.ncols(), k);
        // Same subspace: the projectors agree.
        let e = max_abs(&(&p * p.transpose() - &q * q.transpose()));
        assert!(e < 1e-10, "{m}×{n}: damped row space differs by {e:e}");
        // Dropped directions stay dropped: Aᵀ(AAᵀ + μ²I)⁻¹ also holds here.
        let g = &a * a.transpose() + DMatrix::identity(m, m) * 0.01;
        let dls = a.transpose() * g.try_inverse().unwrap();
        let e = max_abs(&(damped.matrix() - &dls));
        assert!(e < 1e-9 * dls.norm().max(1.0), "{m}×{n} rank {k}: differs from damped least squares by {e:e}");
    }
}

#[test]
fn row_space_is_orthonormal_and_spans_the_row_space() {
    for (a, k) in cases(41) {
        let (m, n) = a.shape();
        let p = PseudoInverse::new(&a, RankTolerance::default().threshold(a.norm()), 0.0);
        let basis = p.row_space();
        assert_eq!(basis.shape(), (n, k), "{m}×{n}: row-space basis shape");
        assert_orthonormal_columns(&basis, 1e-10, &format!("{m}×{n} row space"));
        // Every row of A (column of Aᵀ) is reproduced by its projection onto the basis.
        let at = a.transpose();
        let projected = &basis * (basis.transpose() * &at);
        let e = max_abs(&(&projected - &at));
        assert!(e < 1e-10 * a.norm().max(1.0), "{m}×{n}: projection misses a row by {e:e}");
        // And the basis lies in the row space: nalgebra's A⁺A leaves it unchanged.
        if k > 0 {
            let proj = a.clone().pseudo_inverse(1e-9 * a.norm()).unwrap() * &a;
            let e = max_abs(&(&proj * &basis - &basis));
            assert!(e < 1e-9, "{m}×{n}: a basis vector leaves the row space by {e:e}");
        }
    }
}

#[test]
fn kernel_is_orthonormal_annihilated_by_a_and_of_dimension_n_minus_rank() {
    for (a, k) in cases(51) {
        let (m, n) = a.shape();
        let threshold = RankTolerance::default().threshold(a.norm());
        let z = kernel(&a, threshold);
        assert_eq!(z.shape(), (n, n - k), "{m}×{n} rank {k}: kernel shape");
        assert_orthonormal_columns(&z, 1e-10, &format!("{m}×{n} kernel"));
        let az = max_abs(&(&a * &z));
        assert!(az < 1e-10 * a.norm().max(1.0), "{m}×{n}: |A ker| = {az:e}");
        // Kernel ⊕ row space is the whole space.
        let rows = PseudoInverse::new(&a, threshold, 0.0).row_space();
        let both = DMatrix::from_fn(n, n, |r, c| if c < rows.ncols() { rows[(r, c)] } else { z[(r, c - rows.ncols())] });
        assert_orthonormal_columns(&both, 1e-9, &format!("{m}×{n} [row space, kernel]"));
    }
}

#[test]
fn nullspace_projector_is_idempotent_symmetric_and_i_minus_pinv_a() {
    for (a, k) in cases(61) {
        let (m, n) = a.shape();
        let threshold = RankTolerance::default().threshold(a.norm());
        let p = nullspace_projector(&a, threshold);
        assert_eq!(p.shape(), (n, n));
        let e = max_abs(&(&p * &p - &p));
        assert!(e < 1e-10, "{m}×{n}: N² ≠ N by {e:e}");
        let e = max_abs(&(&p - p.transpose()));
        assert!(e < 1e-12, "{m}×{n}: N not symmetric by {e:e}");
        let identity = DMatrix::<f64>::identity(n, n);
        let e = max_abs(&(&p - (&identity - pinv(&a) * &a)));
        assert!(e < 1e-10, "{m}×{n}: N ≠ I − A⁺A by {e:e}");
        if k > 0 {
            let theirs = &identity - a.clone().pseudo_inverse(1e-9 * a.norm()).unwrap() * &a;
            let e = max_abs(&(&p - theirs));
            assert!(e < 1e-9, "{m}×{n}: N ≠ I − A⁺A (nalgebra) by {e:e}");
        } else {
            assert!(max_abs(&(&p - &identity)) < 1e-15, "{m}×{n}: kernel of zero is everything");
        }
        // The trace of a projector is its rank: n − rank(A).
        assert!((p.trace() - (n - k) as f64).abs() < 1e-9, "{m}×{n}: trace {} ≠ {}", p.trace(), n - k);
    }
}

#[test]
fn rank_tolerance_threshold_is_the_larger_of_relative_and_absolute() {
    let t = RankTolerance::default();
    assert_eq!((t.relative, t.absolute), (1e-9, 1e-12));
    assert_eq!(t.threshold(1.0), 1e-9);
    assert_eq!(t.threshold(1e3), 1e-9 * 1e3);
    assert_eq!(t.threshold(1e-4), 1e-12, "small matrices fall back to the absolute floor");
    assert_eq!(t.threshold(0.0), 1e-12);
    let custom = RankTolerance { relative: 1e-3, absolute: 1e-6 };
    assert_eq!(custom.threshold(10.0), 1e-2);
    assert_eq!(custom.threshold(1e-4), 1e-6);
}

#[test]
fn rank_tolerance_decides_which_singular_values_count() {
    let t = RankTolerance::default();
    let rank = |d: &[f64]| {
        let a = DMatrix::from_diagonal(&DVector::from_column_slice(d));
        PseudoInverse::new(&a, t.threshold(a.norm()), 0.0).rank()
    };
    // ‖diag(1, s)‖_F ≈ 1, so the threshold is ≈ 1e-9.
    assert_eq!(rank(&[1.0, 2e-9]), 2);
    assert_eq!(rank(&[1.0, 0.5e-9]), 1);
    // A tiny matrix: the absolute floor 1e-12 decides, not 1e-9 of its norm.
    assert_eq!(rank(&[1e-11]), 1);
    assert_eq!(rank(&[1e-13]), 0);
    assert_eq!(rank(&[0.0, 0.0]), 0);
    // Rotated, the same decisions (the SVD has to find the small direction).
    let mut rng = Rng::new(71);
    let q = rng.matrix(3, 3, -1.0, 1.0).qr().q();
    let w = rng.matrix(3, 3, -1.0, 1.0).qr().q();
    for (s, expected) in [(2e-9, 3), (0.5e-9, 2)] {
        let a = &q * DMatrix::from_diagonal(&DVector::from_column_slice(&[1.0, 0.5, s])) * w.transpose();
        assert_eq!(PseudoInverse::new(&a, t.threshold(a.norm()), 0.0).rank(), expected, "σ_min = {s:e}");
        assert_eq!(kernel(&a, t.threshold(a.norm())).ncols(), 3 - expected, "σ_min = {s:e}");
    }
}

/// The filtered inverse against its closed form on a matrix built from chosen singular
/// values: 1/σ for σ ≥ ε (those directions exactly as the Moore–Penrose inverse), σ/ε²
/// below, never above 1/ε, and continuous at σ = ε.
#[test]
fn the_filtered_inverse_is_exact_above_the_floor_and_at_most_one_over_the_floor_below() {
    let mut rng = Rng::new(0xf1_0042);
    let (m, n) = (4, 6);
    let u = rng.matrix(m, m, -1.0, 1.0).qr().q();
    let v = rng.matrix(n, n, -1.0, 1.0).qr().q();
    let floor = 0.05;
    for sigma_small in [1e-7, 1e-3, 0.02, 0.049_999, 0.05, 0.050_001, 0.2] {
        let sigmas = [3.0, 1.0, 0.4, sigma_small];
        let mut s = DMatrix::zeros(m, n);
        for (i, &x) in sigmas.iter().enumerate() {
            s[(i, i)] = x;
        }
        let a = &u * &s * v.transpose();
        let filtered = PseudoInverse::filtered_of_transpose(a.transpose(), 1e-12, 0.0, floor).matrix();
        // Closed form: V diag(σ/max(σ, ε)²) Uᵀ.
        let mut inverse = DMatrix::zeros(n, m);
        for (i, &x) in sigmas.iter().enumerate() {
            inverse[(i, i)] = x / x.max(floor).powi(2);
        }
        let expected = &v * inverse * u.transpose();
        assert!(max_abs(&(&filtered - &expected)) < 1e-9, "σ = {sigma_small}: off the closed form");
        // No gain above 1/ε: ‖A⁺‖₂ = max Σ⁺.
        let gain = filtered.clone().svd(false, false).singular_values.max();
        assert!(gain <= 1.0 / floor * (1.0 + 1e-9), "σ = {sigma_small}: gain {gain}");
        if sigma_small >= floor {
            assert!(max_abs(&(&filtered - pinv(&a))) < 1e-9, "σ = {sigma_small} ≥ ε: not the Moore–Penrose inverse");
        }
    }
    // Without a floor it is the plain inverse.
    let a = rng.matrix(3, 5, -1.0, 1.0);
    let plain = PseudoInverse::of_transpose(a.transpose(), 1e-12, 0.0).matrix();
    assert_eq!(PseudoInverse::filtered_of_transpose(a.transpose(), 1e-12, 0.0, 0.0).matrix(), plain);
}
