//! The energy stored in the joint impedance controller's spring, and a bound on it that
//! keeps the hierarchy (beyond the paper).
//!
//! The IFC of eq. 4 pulls q towards q_v with τ = K (q_v − q): whatever blocks the robot
//! (an obstacle, a person) gets the force of a spring holding E = ½ (q_v − q)ᵀ K (q_v − q),
//! and nothing in eq. 26/27 stops q_v from running on while q is held. A bound E ≤ E_max
//! caps that force. The plain cap shrinks the whole deviation Δ = q_v − q radially
//! ([`radial_energy_cap`], what a hardware adapter can do without knowing the tasks). That
//! also shrinks what the highest level holds through the spring, e.g. a force task's push
//! into a surface, which it then has to build up again. [`hierarchy_energy_cap`] keeps
//! level 1's view of the spring, A₁ Δ, and takes the energy out of the rest.
//!
//! ## The hierarchy-respecting cap
//!
//! Of all Δ' with A₁ Δ' = A₁ Δ and E(Δ') ≤ E_max, the one nearest to Δ in the spring's own
//! metric ‖x‖²_K = xᵀ K x. Split Δ = Δ_p + w with Δ_p = K⁻¹ A₁ᵀ (A₁ K⁻¹ A₁ᵀ)⁺ A₁ Δ, the
//! smallest-energy deviation with level 1's A₁ Δ, and A₁ w = 0. The two are K-orthogonal
//! (Δ_pᵀ K w = yᵀ A₁ w = 0 for some y), so E(Δ_p + t w) = E(Δ_p) + t² E(w), and the nearest
//! admissible Δ' keeps Δ_p and scales w by t = √((E_max − E(Δ_p)) / E(w)). When level 1
//! alone needs more than E_max (E(Δ_p) ≥ E_max), the bound wins: Δ_p itself is scaled to
//! E_max, √(E_max / E(Δ_p)) Δ_p, which is where the first case ends as E(Δ_p) → E_max
//! (t → 0), so the cap is continuous across the switch.

use crate::linalg::{PseudoInverse, RankTolerance};
use nalgebra::{DMatrix, DVector};

/// E = ½ (q_v − q)ᵀ K (q_v − q), J, for a diagonal stiffness K (`stiffness`, one per joint,
/// N·m/rad or N/m).
pub fn spring_energy(stiffness: &[f64], q_v: &[f64], q: &[f64]) -> f64 {
    0.5 * stiffness.iter().zip(q_v).zip(q).map(|((k, v), q)| k * (v - q) * (v - q)).sum::<f64>()
}

/// What a config refuses as a bound on the spring's energy, J: anything but a positive
/// finite number (the message names the value; the caller adds its key).
pub fn check_max_spring_energy(max_energy_j: f64) -> Result<(), String> {
    if max_energy_j.is_finite() && max_energy_j > 0.0 {
        Ok(())
    } else {
        Err(format!("{max_energy_j} is not a positive finite number of J (leave the key out for no bound)"))
    }
}

/// The radial cap: if E(q_v) > `max_energy`, the set point q + √(E_max/E) (q_v − q), whose
/// energy is E_max; `None` when E ≤ E_max.
pub fn radial_energy_cap(stiffness: &[f64], q_v: &[f64], q: &[f64], max_energy: f64) -> Option<Vec<f64>> {
    let e = spring_energy(stiffness, q_v, q);
    if !(e > max_energy) {
        return None;
    }
    let s = (max_energy / e).sqrt();
    Some(q_v.iter().zip(q).map(|(v, q)| q + s * (v - q)).collect())
}

/// What [`hierarchy_energy_cap`] did.
#[derive(Debug, Clone, PartialEq)]
pub struct EnergyCap {
    /// The bounded set point.
    pub q_v: Vec<f64>,
    /// Level 1's A₁ (q_v − q) is kept (false: level 1 alone needed more than E_max and its
    /// share was scaled down, or the cap was radial: no level-1 rows, or K has a joint
    /// without stiffness).
    pub kept_level_1: bool,
}

/// The hierarchy-respecting cap of the module docs: if E(q_v) > `max_energy`, the set
/// point nearest to q_v in the K metric that keeps `level_1` · (q_v − q) and holds E_max;
/// `None` when E ≤ E_max. `level_1` is the highest level's stacked A (m × n; m = 0 keeps
/// nothing). When level 1 alone needs more than E_max its share is scaled to E_max; the cap
/// is radial when some K_j is not positive (no K⁻¹) or `level_1` has no rows.
pub fn hierarchy_energy_cap(stiffness: &[f64], q_v: &[f64], q: &[f64], max_energy: f64, level_1: &DMatrix<f64>) -> Option<EnergyCap> {
    let e = spring_energy(stiffness, q_v, q);
    if !(e > max_energy) {
        return None;
    }
    let radial = || EnergyCap { q_v: radial_energy_cap(stiffness, q_v, q, max_energy).expect("E > E_max"), kept_level_1: false };
    if level_1.nrows() == 0 || !stiffness.iter().all(|k| *k > 0.0 && k.is_finite()) {
        return Some(radial());
    }
    let n = q.len();
    let delta = DVector::from_iterator(n, q_v.iter().zip(q).map(|(v, q)| v - q));
    let k_inv = DVector::from_iterator(n, stiffness.iter().map(|k| 1.0 / k));
    // A₁ K⁻¹ (m × n) and A₁ K⁻¹ A₁ᵀ (m × m).
    let a_k_inv = DMatrix::from_fn(level_1.nrows(), n, |r, c| level_1[(r, c)] * k_inv[c]);
    let gram = &a_k_inv * level_1.transpose();
    let threshold = RankTolerance::default().threshold(gram.norm());
    let y = PseudoInverse::new(&gram, threshold, 0.0).apply(&(level_1 * &delta));
    let kept = a_k_inv.tr_mul(&y);
    let rest = &delta - &kept;
    let energy = |x: &DVector<f64>| 0.5 * x.iter().zip(stiffness).map(|(x, k)| k * x * x).sum::<f64>();
    let (e_kept, e_rest) = (energy(&kept), energy(&rest));
    if !(e_kept < max_energy) {
        // Level 1 alone needs more: the bound wins, along level 1's share.
        let s = (max_energy / e_kept).sqrt();
        return Some(EnergyCap { q_v: (0..n).map(|j| q[j] + s * kept[j]).collect(), kept_level_1: false });
    }
    if !(e_rest > 0.0) {
        return Some(radial());
    }
    let t = ((max_energy - e_kept) / e_rest).sqrt().min(1.0);
    let q_v = (0..n).map(|j| q[j] + kept[j] + t * rest[j]).collect();
    Some(EnergyCap { q_v, kept_level_1: true })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_energy_of_a_diagonal_spring() {
        assert!((spring_energy(&[100.0, 400.0], &[0.1, -0.05], &[0.0, 0.0]) - (0.5 * 100.0 * 0.01 + 0.5 * 400.0 * 0.0025)).abs() < 1e-15);
    }
}
