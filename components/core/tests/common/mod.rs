//! Shared helpers for strata-core's tests: a seeded random source (SplitMix64, so every
//! run sees the same configurations) and the bundled LWR model.
#![allow(dead_code)]

use nalgebra::{DMatrix, DVector};
use strata_core::RobotModel;
use strata_robots::{KUKA_LWR4_TOOL, KUKA_LWR4_URDF};

/// A tiny deterministic generator; tests must not depend on the run.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(seed)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [lo, hi).
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * ((self.next_u64() >> 11) as f64 / (1u64 << 53) as f64)
    }
    pub fn vector(&mut self, n: usize, lo: f64, hi: f64) -> DVector<f64> {
        DVector::from_fn(n, |_, _| self.uniform(lo, hi))
    }
    pub fn matrix(&mut self, r: usize, c: usize, lo: f64, hi: f64) -> DMatrix<f64> {
        DMatrix::from_fn(r, c, |_, _| self.uniform(lo, hi))
    }
    /// A configuration inside the LWR's limits (with 0.1 rad to spare).
    pub fn lwr_configuration(&mut self, model: &RobotModel) -> Vec<f64> {
        model.joints.iter().map(|j| self.uniform(j.limits.lower + 0.1, j.limits.upper - 0.1)).collect()
    }
}

pub fn lwr() -> RobotModel {
    RobotModel::from_urdf_str(KUKA_LWR4_URDF, None, Some(KUKA_LWR4_TOOL)).expect("bundled URDF loads")
}
