//! Desired values σ_d(t) and their rates, as in the tables of section VI.
//!
//! A trajectory is a base value (a constant, or the task variable's value when the task
//! starts) plus a sum of offset terms. The terms are written in the coordinates of the
//! full task space (6 for Cartesian tasks, n for joint tasks) or directly in subspace
//! coordinates; see [`crate::tasks::DesiredIn`].

use nalgebra::DVector;
use std::f64::consts::TAU;

/// Where a trajectory starts from.
#[derive(Debug, Clone, PartialEq)]
pub enum Base {
    /// A given value.
    Constant(DVector<f64>),
    /// The task variable's value at the first evaluation ("σ_init" in the tables).
    Initial,
}

/// An offset added to the base.
#[derive(Debug, Clone, PartialEq)]
pub enum Term {
    /// The circle of Table II: component `axes[0]` gets R cos(2πft) − R and `axes[1]`
    /// gets R sin(2πft), starting at the base value.
    Circle { axes: [usize; 2], radius: f64, frequency_hz: f64 },
    /// The wiping motion of Table III: `axes[0]` gets R₁ cos(2πf₁t) − R₁ and `axes[1]`
    /// gets R₂ sin(2πf₂t).
    Wiping { axes: [usize; 2], radii: [f64; 2], frequencies_hz: [f64; 2] },
    /// A linear ramp from 0 to `delta`, over `duration_s` from `start_s` on, then held.
    Ramp { delta: DVector<f64>, start_s: f64, duration_s: f64 },
}

/// σ_d(t) = base + Σ terms(t).
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    /// The starting value.
    pub base: Base,
    /// The offsets, summed.
    pub terms: Vec<Term>,
}

/// A sample of a trajectory: σ_d and σ̇_d.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// σ_d(t).
    pub value: DVector<f64>,
    /// σ̇_d(t).
    pub rate: DVector<f64>,
}

impl Trajectory {
    /// A constant σ_d.
    pub fn constant(value: DVector<f64>) -> Self {
        Trajectory { base: Base::Constant(value), terms: Vec::new() }
    }

    /// σ_d = σ_init: hold the value the task found.
    pub fn hold_initial() -> Self {
        Trajectory { base: Base::Initial, terms: Vec::new() }
    }

    /// Adds an offset term.
    pub fn with(mut self, term: Term) -> Self {
        self.terms.push(term);
        self
    }

    /// Samples σ_d(t), `initial` being the task variable at its start (used by
    /// [`Base::Initial`]; its length sets the dimension then).
    pub fn sample(&self, t: f64, initial: &DVector<f64>) -> Sample {
        let mut value = match &self.base {
            Base::Constant(v) => v.clone(),
            Base::Initial => initial.clone(),
        };
        let mut rate = DVector::zeros(value.len());
        for term in &self.terms {
            match term {
                Term::Circle { axes, radius, frequency_hz } => {
                    let w = TAU * frequency_hz;
                    value[axes[0]] += radius * (w * t).cos() - radius;
                    value[axes[1]] += radius * (w * t).sin();
                    rate[axes[0]] -= radius * w * (w * t).sin();
                    rate[axes[1]] += radius * w * (w * t).cos();
                }
                Term::Wiping { axes, radii, frequencies_hz } => {
                    let (w1, w2) = (TAU * frequencies_hz[0], TAU * frequencies_hz[1]);
                    value[axes[0]] += radii[0] * (w1 * t).cos() - radii[0];
                    value[axes[1]] += radii[1] * (w2 * t).sin();
                    rate[axes[0]] -= radii[0] * w1 * (w1 * t).sin();
                    rate[axes[1]] += radii[1] * w2 * (w2 * t).cos();
                }
                Term::Ramp { delta, start_s, duration_s } => {
                    let (fraction, slope) = if t <= *start_s {
                        (0.0, 0.0)
                    } else if *duration_s <= 0.0 || t >= start_s + duration_s {
                        (1.0, 0.0)
                    } else {
                        ((t - start_s) / duration_s, 1.0 / duration_s)
                    };
                    value += delta * fraction;
                    rate += delta * slope;
                }
            }
        }
        Sample { value, rate }
    }

    /// The dimension this trajectory needs, if it fixes one; and the largest axis index
    /// its terms use, for checking against the task space.
    pub fn dimension(&self) -> Option<usize> {
        match &self.base {
            Base::Constant(v) => Some(v.len()),
            Base::Initial => None,
        }
    }

    /// Checks the terms against a space of dimension `dim`; names the first bad term.
    pub fn check(&self, dim: usize) -> Result<(), String> {
        if let Some(d) = self.dimension() {
            if d != dim {
                return Err(format!("the desired value has {d} entries, the task space {dim}"));
            }
        }
        for (i, term) in self.terms.iter().enumerate() {
            let (kind, axes, numbers): (&str, Vec<usize>, Vec<f64>) = match term {
                Term::Circle { axes, radius, frequency_hz } => ("circle", axes.to_vec(), vec![*radius, *frequency_hz]),
                Term::Wiping { axes, radii, frequencies_hz } => ("wiping", axes.to_vec(), vec![radii[0], radii[1], frequencies_hz[0], frequencies_hz[1]]),
                Term::Ramp { delta, start_s, duration_s } => {
                    if delta.len() != dim {
                        return Err(format!("term {i} (ramp): delta has {} entries, the task space {dim}", delta.len()));
                    }
                    if *duration_s < 0.0 {
                        return Err(format!("term {i} (ramp): duration_s {duration_s} is negative"));
                    }
                    ("ramp", Vec::new(), delta.iter().copied().chain([*start_s, *duration_s]).collect())
                }
            };
            if let Some(a) = axes.iter().find(|&&a| a >= dim) {
                return Err(format!("term {i} ({kind}): axis {a} is outside the task space of dimension {dim}"));
            }
            if axes.len() == 2 && axes[0] == axes[1] {
                return Err(format!("term {i} ({kind}): both axes are {}; a planar motion needs two different axes", axes[0]));
            }
            if numbers.iter().any(|v| !v.is_finite()) {
                return Err(format!("term {i} ({kind}): a parameter is not a finite number"));
            }
        }
        Ok(())
    }
}
