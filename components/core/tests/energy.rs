//! The spring's energy bound (components/core/src/energy.rs) against its definition: the
//! energy it leaves, what level 1 sees of the spring, and the nearest-point property
//! checked by sampling the admissible set independently of the closed form.

mod common;

use common::Rng;
use nalgebra::{DMatrix, DVector};
use strata_core::energy::{hierarchy_energy_cap, radial_energy_cap, spring_energy};
use strata_core::linalg::kernel;

const K: [f64; 7] = [400.0, 400.0, 300.0, 300.0, 200.0, 100.0, 50.0];

fn k_norm(x: &DVector<f64>) -> f64 {
    x.iter().zip(&K).map(|(x, k)| k * x * x).sum::<f64>().sqrt()
}

#[test]
fn below_the_bound_nothing_changes() {
    let q = [0.1; 7];
    let q_v = [0.11; 7];
    let e = spring_energy(&K, &q_v, &q);
    assert!(radial_energy_cap(&K, &q_v, &q, e * 1.001).is_none());
    assert!(hierarchy_energy_cap(&K, &q_v, &q, e * 1.001, &DMatrix::identity(1, 7)).is_none());
}

/// Over random springs, deviations and level-1 rows: the capped set point holds exactly
/// E_max, keeps A₁ (q_v − q), and no other admissible set point (sampled on the set
/// {A₁ Δ'' = A₁ Δ, E(Δ'') = E_max}) is nearer to q_v in the K metric.
#[test]
fn the_cap_holds_e_max_keeps_level_1_and_is_the_nearest_such_set_point() {
    let mut rng = Rng::new(0xe_4e26);
    let mut checked = 0;
    for case in 0..200 {
        let m = 1 + case % 4;
        let a = rng.matrix(m, 7, -1.0, 1.0) * 100.0;
        let q: Vec<f64> = (0..7).map(|_| rng.uniform(-1.0, 1.0)).collect();
        let delta = rng.vector(7, -0.1, 0.1);
        let q_v: Vec<f64> = (0..7).map(|j| q[j] + delta[j]).collect();
        let e = spring_energy(&K, &q_v, &q);
        let e_max = e * rng.uniform(0.05, 0.9);
        let cap = hierarchy_energy_cap(&K, &q_v, &q, e_max, &a).expect("E > E_max");
        let capped = DVector::from_iterator(7, cap.q_v.iter().zip(&q).map(|(v, q)| v - q));
        let e_capped = spring_energy(&K, &cap.q_v, &q);
        if !cap.kept_level_1 {
            // Level 1 alone needs more than E_max: its share, scaled to E = E_max.
            assert!((e_capped / e_max - 1.0).abs() < 1e-9);
            continue;
        }
        assert!((e_capped / e_max - 1.0).abs() < 1e-9, "case {case}: E = {e_capped}, E_max = {e_max}");
        let kept = (&a * &capped - &a * &delta).norm();
        assert!(kept < 1e-9 * (&a * &delta).norm().max(1.0), "case {case}: A₁Δ changed by {kept}");
        // Sample the admissible set: Δ'' = Δ' + w (A₁ w = 0), scaled back onto E = E_max
        // along a direction of the nullspace of A₁ through the K-smallest point.
        let distance = k_norm(&(&capped - &delta));
        let null = kernel(&a, 1e-9 * a.norm());
        for _ in 0..200 {
            let w = &null * rng.vector(null.ncols(), -1.0, 1.0) * 0.05;
            let mut other = &capped + w;
            // Back onto E = E_max keeping A₁: E(other + s (capped − other)) is quadratic in s.
            let d = &capped - &other;
            let (aa, bb, cc) =
                (0.5 * k_norm(&d).powi(2), d.iter().zip(other.iter()).zip(&K).map(|((d, o), k)| k * d * o).sum::<f64>(), 0.5 * k_norm(&other).powi(2) - e_max);
            let disc = bb * bb - 4.0 * aa * cc;
            if disc < 0.0 {
                continue;
            }
            let s = (-bb + disc.sqrt()) / (2.0 * aa);
            other += d * s;
            assert!((0.5 * k_norm(&other).powi(2) / e_max - 1.0).abs() < 1e-9);
            assert!(k_norm(&(&other - &delta)) >= distance * (1.0 - 1e-9), "case {case}: a nearer admissible set point");
            checked += 1;
        }
    }
    assert!(checked > 10_000, "only {checked} samples compared: the test would not tell");
}

/// Without level-1 rows, or with a joint without stiffness (no K⁻¹), the cap is radial;
/// and so when level 1 alone needs more than E_max.
#[test]
fn the_cap_falls_back_to_scaling_the_whole_deviation() {
    let q = [0.0; 7];
    let q_v = [0.1, -0.1, 0.05, 0.0, 0.02, 0.0, 0.1];
    let e = spring_energy(&K, &q_v, &q);
    let radial = radial_energy_cap(&K, &q_v, &q, 0.5 * e).unwrap();
    assert!((spring_energy(&K, &radial, &q) / (0.5 * e) - 1.0).abs() < 1e-12);
    for j in 0..7 {
        assert!((radial[j] - 0.5_f64.sqrt() * q_v[j]).abs() < 1e-15, "radial: along q_v − q");
    }
    let none = hierarchy_energy_cap(&K, &q_v, &q, 0.5 * e, &DMatrix::zeros(0, 7)).unwrap();
    assert_eq!((none.q_v.clone(), none.kept_level_1), (radial.clone(), false));
    let mut soft = K;
    soft[3] = 0.0;
    let cap = hierarchy_energy_cap(&soft, &q_v, &q, 0.1 * spring_energy(&soft, &q_v, &q), &DMatrix::identity(1, 7)).unwrap();
    assert!(!cap.kept_level_1);
    // Level 1 = every joint: keeping A₁Δ would keep all of Δ, which holds E > E_max; its
    // share is all of Δ, so the result is the radial cap.
    let all = hierarchy_energy_cap(&K, &q_v, &q, 0.5 * e, &DMatrix::identity(7, 7)).unwrap();
    assert!(!all.kept_level_1);
    for j in 0..7 {
        assert!((all.q_v[j] - radial[j]).abs() < 1e-12, "joint {j}: {} vs {}", all.q_v[j], radial[j]);
    }
}

/// As level 1's own share of the energy rises through E_max, the capped set point moves
/// continuously: from keeping level 1 and scaling the rest (t → 0) to level 1's share
/// scaled down, with no jump at the switch.
#[test]
fn the_cap_is_continuous_where_level_1_alone_reaches_the_bound() {
    let k = [100.0, 200.0];
    let a = DMatrix::from_row_slice(1, 2, &[1.0, 0.0]);
    let e_max = 0.3;
    // E(Δ_p) = ½ 100 a² crosses 0.3 J at a = √0.006 ≈ 0.0775.
    let mut previous: Option<Vec<f64>> = None;
    let mut largest = 0.0_f64;
    let steps = 20_000;
    for i in 0..=steps {
        let x = 0.07 + 0.015 * i as f64 / steps as f64;
        let cap = hierarchy_energy_cap(&k, &[x, 0.1], &[0.0, 0.0], e_max, &a).unwrap();
        assert!((spring_energy(&k, &cap.q_v, &[0.0, 0.0]) / e_max - 1.0).abs() < 1e-9);
        if let Some(p) = &previous {
            largest = largest.max(((cap.q_v[0] - p[0]).powi(2) + (cap.q_v[1] - p[1]).powi(2)).sqrt());
        }
        previous = Some(cap.q_v);
    }
    // The input moves 7.5e-7 per step; the set point must not move much more anywhere.
    assert!(largest < 1e-3, "the cap jumps by {largest}");
}

/// The radial cap shrinks what level 1 sees by the same factor; the hierarchy's keeps it.
#[test]
fn the_hierarchy_cap_keeps_what_the_radial_cap_shrinks() {
    let q = [0.0; 7];
    // Level 1 sees joint 0 only; the deviation is mostly elsewhere.
    let a = DMatrix::from_fn(1, 7, |_, c| if c == 0 { 1.0 } else { 0.0 });
    let q_v = [0.02, 0.1, -0.1, 0.1, 0.0, 0.0, 0.0];
    let e = spring_energy(&K, &q_v, &q);
    let radial = radial_energy_cap(&K, &q_v, &q, 0.25 * e).unwrap();
    let cap = hierarchy_energy_cap(&K, &q_v, &q, 0.25 * e, &a).unwrap();
    assert!(cap.kept_level_1);
    assert!((radial[0] - 0.5 * 0.02).abs() < 1e-15, "radial halves level 1's joint");
    assert!((cap.q_v[0] - 0.02).abs() < 1e-15, "the hierarchy's cap keeps it: {}", cap.q_v[0]);
    assert!((spring_energy(&K, &cap.q_v, &q) / (0.25 * e) - 1.0).abs() < 1e-12);
}
