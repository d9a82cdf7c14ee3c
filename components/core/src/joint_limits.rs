//! Continuous joint-limit handling: a joint is taken out of the hierarchy smoothly as it
//! approaches a position limit, instead of being locked when it reaches it.
//!
//! Section V-C locks a joint at its limit by zeroing its column in every A_0…k
//! ([`LimitHandling::Lock`], the paper's method and the default). The rank drop is
//! instantaneous, so q̇_v jumps (Fig. 5); the paper leaves continuous handling to future
//! work (sections V-C and VII) and points to [19], [20]. [`LimitHandling::Smooth`] is such
//! a handling.
//!
//! ## The method
//!
//! It is the continuous inverse of Mansard, Khatib and Kheddar, "A unified approach to
//! integrate unilateral constraints in the stack of tasks", IEEE Transactions on Robotics
//! 25(3), 2009, pp. 670–685, applied to the column zeroing of section V-C. Given an
//! activation h_j ∈ [0, 1] of every joint, the solution is the mean of the locked
//! solutions over every subset of the activated joints, weighted by the products of h_j and
//! 1 − h_j (their eq. 13, with the subset of locked columns in place of the subset of
//! active rows):
//!
//! ```text
//! q̇_v = Σ_{L ⊆ B} β_L q̇_v(L),   β_L = Π_{j ∈ L} h_j · Π_{j ∈ B∖L} (1 − h_j),   Σ_L β_L = 1,
//! ```
//!
//! where B is the set of joints with 0 < h_j < 1 (a joint with h_j = 1 is locked in every
//! term) and q̇_v(L) is eq. 26/27 with the joints of L locked ([`combine`]). At h_j = 0 the
//! joint is free in every term; at h_j = 1 it is locked in every term, which is what
//! [`LimitHandling::Lock`] does at the limit.
//!
//! The activation of joint j, at distance d_j from its nearer limit, is
//!
//! ```text
//! h_j = (1 − s(d_j / b_j)) · s(1 + σ_j / v_r),   s(x) = 3x² − 2x³ on [0, 1] (0 below, 1 above),
//! ```
//!
//! with b_j = min(b, half the joint's range) for the band b of [`LimitHandling::Smooth`],
//! v_r = [`REVERSAL_RAMP`], and σ_j the velocity of joint j towards that limit in the mixture
//! of the joints before it (in index order, j itself free): the band factor goes from 0 at
//! the band's edge to 1 at the limit, and the direction factor is 1 for any motion
//! outward and 0 for motion inward faster than v_r. Joints are activated one after
//! another, each from the mixture of those before it.
//!
//! ## Properties
//!
//! - **Exact outside the band.** With no joint within b_j of a limit, q̇_v is [`combine`]
//!   with no joint locked, bit for bit (one term, weight 1).
//! - **One-sided.** A joint moving inward faster than v_r is not touched (h_j = 0). The
//!   direction ramp lies on the inward side, so that any outward motion (σ_j ≥ 0) gives the
//!   full band factor: at the limit it is h_j = 1.
//! - **Lock at the limit.** A joint at its limit (d_j ≤ 0) that would move outward gets
//!   h_j = 1: exactly zero velocity and [`LimitHandling::Lock`]'s solution, computed with
//!   the locked terms' floor on the singular values (next section), which changes only
//!   directions with σ below ε_i = 10⁻² ‖A_i‖_F.
//! - **Never beyond the limit.** Inside the band an outward-moving joint keeps the share
//!   1 − h_j = s(d_j/b_j) ≤ 3 (d_j/b_j)² of its free velocity σ_j (one joint in the band),
//!   so an Euler step of Δt leaves it inside whenever 3 σ_j Δt < b_j (σ_j < 16 rad/s for
//!   b = 0.1 rad at 500 Hz): the limit is approached, never crossed. With several joints in
//!   the band, locking one can push another outward; a joint at its limit that the
//!   mixture still moves outward is then locked in every term (Lock's rule), repeated
//!   until none is: a jump in that corner only.
//! - **Continuous.** Every q̇_v(L) is as continuous in q as [`combine`] is, and every h_j is
//!   continuous in q and in σ_j, hence q̇_v is. With the levels held fixed and one joint in
//!   the band moving outward, q̇_v is Lipschitz in that joint's position with constant
//!   (3 / (2 b_j)) ‖q̇_v({j}) − q̇_v(∅)‖ (the smoothstep's slope is at most 3/2), and in σ_j
//!   with constant (3 / (2 v_r)) ‖q̇_v({j}) − q̇_v(∅)‖.
//! - **Strict.** For a given activation every q̇_v(L) is a strict eq. 26/27 solution, so a
//!   lower level never changes A_i q̇_v of a higher level i ([`combine_activated`]). The
//!   activation itself depends on where the whole solution moves the joints, as Lock's
//!   locking does: the limits rank above every level, as the column zeroing of every
//!   A_0…k does in section V-C.
//!
//! ## Filtered locked terms
//!
//! Locking a joint can leave a level nearly singular where the free solution is not: on
//! the LWR, with the elbow (joint 4) locked and q3 ≈ q5 ≈ 0, a 5-row pose task over the
//! other six joints keeps a singular value of 10⁻⁵ of its largest, and its locked solution
//! asks for 10⁵ rad/s. Weighted by an h_j of 0.002 as the elbow enters the band, that
//! term alone is tens of rad/s, and the velocity scaling that follows stalls every task
//! (`deploy/drawer_opening.toml` with a 0.2 rad band: the handle's internal force wound up
//! to 268 N). So every term that locks a joint for the limits is combined with a floor on
//! the singular values, [`LOCKED_SINGULAR_FLOOR`] ([`locked_options`]): a direction of
//! level i with σ < ε_i = 10⁻² ‖A_i‖_F is inverted as σ/ε_i² instead of 1/σ, so no gain
//! exceeds 1/ε_i, and every direction with σ ≥ ε_i exactly as before. The nullspaces stay
//! exact, so the terms stay strict. The term with no joint locked for the limits is the
//! caller's, so the handling stays exact outside the bands.
//!
//! Cost: 2^m combinations for m joints with 0 < h_j < 1 (typically none or one), plus one
//! per joint locked in every term.

use crate::hierarchy::{combine, HierarchyOptions, Level, LimitState};
use crate::model::JointLimits;
use nalgebra::DVector;

/// How [`crate::hierarchy::solve`] keeps the joints within their position limits.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum LimitHandling {
    /// Section V-C: a joint within `margin` of a limit that would move further out is
    /// locked (its column removed from every A), and the levels are combined again.
    #[default]
    Lock,
    /// The continuous handling of this module: a joint inside the band `band` (rad or m)
    /// of a limit is taken out of the hierarchy smoothly as it approaches the limit.
    Smooth {
        /// Width of the band (rad or m), > 0; capped at half a joint's range.
        band: f64,
    },
}

/// v_r: a joint moving inward faster than this (rad/s or m/s) is not slowed by the band;
/// slower inward motion is slowed partly, any outward motion fully. The ramp makes the
/// activation continuous where the direction of a joint in the band reverses.
pub const REVERSAL_RAMP: f64 = 0.05;

/// The floor on the singular values (`HierarchyOptions::singular_floor`, relative to each
/// level's size) of every term that locks a joint for the limits (the module docs,
/// "Filtered locked terms").
pub const LOCKED_SINGULAR_FLOOR: f64 = 1e-2;

/// The options a term with joints locked for the limits is combined with: `options` with a
/// singular floor of at least [`LOCKED_SINGULAR_FLOOR`].
pub fn locked_options(options: &HierarchyOptions) -> HierarchyOptions {
    HierarchyOptions { singular_floor: options.singular_floor.max(LOCKED_SINGULAR_FLOOR), ..*options }
}

/// s(x) = 3x² − 2x³ on [0, 1], 0 below, 1 above (and 0 for NaN).
pub fn smoothstep(x: f64) -> f64 {
    if !(x > 0.0) {
        0.0
    } else if x >= 1.0 {
        1.0
    } else {
        x * x * (3.0 - 2.0 * x)
    }
}

/// The distance d_j of a joint at `q` from its nearer limit (negative beyond it), the band
/// b_j it gets (`band` capped at half its range) and the direction towards that limit
/// (+1 upper, −1 lower).
pub fn nearer_limit(q: f64, limits: &JointLimits, band: f64) -> (f64, f64, f64) {
    let (up, down) = (limits.upper - q, q - limits.lower);
    let band = band.min(0.5 * (limits.upper - limits.lower));
    if up <= down {
        (up, band, 1.0)
    } else {
        (down, band, -1.0)
    }
}

/// h_j = (1 − s(d / b)) · s(1 + σ / v_r) for a joint at distance `distance` from its nearer
/// limit, band `band`, moving towards that limit at `toward` (negative: away from it).
/// A band ≤ 0 is no band: 1 − s is then 1 at or beyond the limit and 0 elsewhere.
pub fn activation(distance: f64, band: f64, toward: f64) -> f64 {
    let x = if band > 0.0 {
        distance / band
    } else if distance > 0.0 {
        1.0
    } else {
        0.0
    };
    (1.0 - smoothstep(x)) * smoothstep(1.0 + toward / REVERSAL_RAMP)
}

/// One locked solution q̇_v(L) and its weight β_L.
#[derive(Debug, Clone)]
struct Term {
    weight: f64,
    locked: Vec<bool>,
    qdot: DVector<f64>,
    ranks: Vec<usize>,
}

/// The mixture Σ β_L q̇_v(L), built one activated joint at a time.
#[derive(Debug, Clone)]
struct Mixture {
    terms: Vec<Term>,
}

impl Mixture {
    fn new(locked: Vec<bool>, qdot: DVector<f64>, ranks: Vec<usize>) -> Self {
        Mixture { terms: vec![Term { weight: 1.0, locked, qdot, ranks }] }
    }

    /// Joint j's velocity in the mixture.
    fn velocity(&self, j: usize) -> f64 {
        if let [only] = self.terms.as_slice() {
            return only.qdot[j];
        }
        self.terms.iter().map(|t| t.weight * t.qdot[j]).sum()
    }

    /// Activates joint j with h ∈ (0, 1]: every term splits into (1 − h) of itself and h of
    /// itself with j locked (j free in every term); at h = 1 j is locked in every term.
    fn activate(&mut self, j: usize, h: f64, levels: &[Level], options: &HierarchyOptions) {
        let filtered = locked_options(options);
        let lock = |t: &Term| {
            let mut locked = t.locked.clone();
            locked[j] = true;
            let (qdot, ranks) = combine(levels, &locked, &filtered);
            (locked, qdot, ranks)
        };
        if h >= 1.0 {
            for t in self.terms.iter_mut().filter(|t| !t.locked[j]) {
                (t.locked, t.qdot, t.ranks) = lock(t);
            }
            return;
        }
        let mut split = Vec::with_capacity(2 * self.terms.len());
        for t in self.terms.drain(..) {
            let (locked, qdot, ranks) = lock(&t);
            split.push(Term { weight: t.weight * h, locked, qdot, ranks });
            split.push(Term { weight: t.weight * (1.0 - h), ..t });
        }
        self.terms = split;
    }

    /// Σ β_L q̇_v(L); the single term as it is when there is one.
    fn qdot(&self) -> DVector<f64> {
        if let [only] = self.terms.as_slice() {
            return only.qdot.clone();
        }
        let mut sum = DVector::zeros(self.terms[0].qdot.len());
        for t in &self.terms {
            sum.axpy(t.weight, &t.qdot, 1.0);
        }
        sum
    }

    /// The ranks of the heaviest term (the first of equal weights).
    fn ranks(&self) -> Vec<usize> {
        let mut best = &self.terms[0];
        for t in &self.terms[1..] {
            if t.weight > best.weight {
                best = t;
            }
        }
        best.ranks.clone()
    }

    /// Joints locked in every term.
    fn locked(&self) -> Vec<bool> {
        let n = self.terms[0].locked.len();
        (0..n).map(|j| self.terms.iter().all(|t| t.locked[j])).collect()
    }
}

/// q̇_v for a given activation: Σ_L β_L q̇_v(L) over the joints with 0 < h_j < 1, every
/// joint with h_j ≥ 1 and every joint of `locked` locked in every term (h_j ≤ 0: free);
/// a term that locks a joint beyond `locked` is combined with [`locked_options`].
/// Returns q̇_v and the ranks of the heaviest term. For a given activation this is strict:
/// every term is an eq. 26/27 solution, so levels below level i never change A_i q̇_v.
pub fn combine_activated(levels: &[Level], locked: &[bool], activation: &[f64], options: &HierarchyOptions) -> (DVector<f64>, Vec<usize>) {
    let mut base = locked.to_vec();
    for (j, &h) in activation.iter().enumerate() {
        if h >= 1.0 {
            base[j] = true;
        }
    }
    let base_options = if base == locked { *options } else { locked_options(options) };
    let (qdot, ranks) = combine(levels, &base, &base_options);
    let mut mixture = Mixture::new(base.clone(), qdot, ranks);
    for (j, &h) in activation.iter().enumerate() {
        if !base[j] && h > 0.0 {
            mixture.activate(j, h, levels, options);
        }
    }
    (mixture.qdot(), mixture.ranks())
}

/// What [`smooth`] found: q̇_v, the ranks of its heaviest term, each joint's activation
/// h_j, and the joints locked in every term.
#[derive(Debug, Clone, PartialEq)]
pub struct Smoothed {
    pub qdot_v: DVector<f64>,
    pub ranks: Vec<usize>,
    pub activation: Vec<f64>,
    pub locked: Vec<bool>,
}

/// [`LimitHandling::Smooth`] (see the module docs): `free` is [`combine`] of `levels` with
/// the joints of `locked` locked (the solution without limits, with its ranks), which
/// comes back unchanged when no joint is inside its band.
pub fn smooth(levels: &[Level], locked: &[bool], free: (DVector<f64>, Vec<usize>), state: &LimitState<'_>, band: f64, options: &HierarchyOptions) -> Smoothed {
    let n = locked.len();
    let mut activations: Vec<f64> = locked.iter().map(|&l| if l { 1.0 } else { 0.0 }).collect();
    let mut mixture = Mixture::new(locked.to_vec(), free.0, free.1);
    let near: Vec<(f64, f64, f64)> = (0..n).map(|j| nearer_limit(state.q_v[j], &state.limits[j], band)).collect();
    for j in 0..n {
        let (distance, band_j, side) = near[j];
        if locked[j] || distance >= band_j {
            continue;
        }
        let h = activation(distance, band_j, side * mixture.velocity(j));
        activations[j] = h;
        if h > 0.0 {
            mixture.activate(j, h, levels, options);
        }
    }
    // Several joints in the band: locking one may push another, already at its limit,
    // outward. Lock it in every term (section V-C's rule) until none is.
    loop {
        let everywhere = mixture.locked();
        let qdot = mixture.qdot();
        let out: Vec<usize> = (0..n).filter(|&j| !everywhere[j] && near[j].0 <= 0.0 && near[j].2 * qdot[j] > 0.0).collect();
        if out.is_empty() {
            return Smoothed { qdot_v: qdot, ranks: mixture.ranks(), activation: activations, locked: everywhere };
        }
        for j in out {
            activations[j] = 1.0;
            mixture.activate(j, 1.0, levels, options);
        }
    }
}
