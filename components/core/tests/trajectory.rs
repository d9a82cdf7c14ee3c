//! Desired-value trajectories (section VI, Tables II and III) against independent
//! evidence: central finite differences of the value for the rate, and the analytic
//! points of a circle, a Lissajous wiping motion and a ramp.

mod common;

use common::Rng;
use nalgebra::DVector;
use std::f64::consts::PI;
use strata_core::trajectory::{Base, Term, Trajectory};

const H: f64 = 1e-6;

fn v(x: &[f64]) -> DVector<f64> {
    DVector::from_column_slice(x)
}

/// Largest |rate − (value(t + h) − value(t − h)) / 2h| over the given times, relative to
/// the size of the rate.
fn worst_rate_error(traj: &Trajectory, initial: &DVector<f64>, times: &[f64]) -> f64 {
    times
        .iter()
        .map(|&t| {
            let s = traj.sample(t, initial);
            let fd = (traj.sample(t + H, initial).value - traj.sample(t - H, initial).value) / (2.0 * H);
            (s.rate - &fd).amax() / fd.amax().max(1.0)
        })
        .fold(0.0, f64::max)
}

/// 400 times in [0, 10] s, none within 10 h of the given kinks.
fn times(seed: u64, kinks: &[f64]) -> Vec<f64> {
    let mut rng = Rng::new(seed);
    let mut out = Vec::new();
    while out.len() < 400 {
        let t = rng.uniform(0.0, 10.0);
        if kinks.iter().all(|k| (t - k).abs() > 10.0 * H) {
            out.push(t);
        }
    }
    out
}

fn circle() -> Term {
    Term::Circle { axes: [1, 2], radius: 0.05, frequency_hz: 0.25 }
}

fn wiping() -> Term {
    Term::Wiping { axes: [0, 1], radii: [0.1, 0.03], frequencies_hz: [0.2, 0.9] }
}

fn ramp() -> Term {
    Term::Ramp { delta: v(&[0.1, -0.2, 0.3, 0.0, 0.05, -0.4]), start_s: 1.5, duration_s: 2.5 }
}

const RAMP_KINKS: [f64; 2] = [1.5, 4.0];

#[test]
fn circle_rate_equals_the_finite_difference_of_its_value() {
    let base = v(&[0.4, 0.1, 0.7, 0.0, 0.0, 0.0]);
    let traj = Trajectory::constant(base.clone()).with(circle());
    let e = worst_rate_error(&traj, &base, &times(1, &[]));
    assert!(e < 1e-7, "circle: worst |σ̇ − FD| = {e:e}");
}

#[test]
fn wiping_rate_equals_the_finite_difference_of_its_value() {
    let base = v(&[0.4, 0.1, 0.7]);
    let traj = Trajectory::constant(base.clone()).with(wiping());
    let e = worst_rate_error(&traj, &base, &times(2, &[]));
    assert!(e < 1e-7, "wiping: worst |σ̇ − FD| = {e:e}");
}

#[test]
fn ramp_rate_equals_the_finite_difference_of_its_value_away_from_its_corners() {
    let base = v(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    let traj = Trajectory::constant(base.clone()).with(ramp());
    let e = worst_rate_error(&traj, &base, &times(3, &RAMP_KINKS));
    assert!(e < 1e-7, "ramp: worst |σ̇ − FD| = {e:e}");
}

#[test]
fn a_sum_of_terms_on_a_constant_or_initial_base_has_the_rate_of_its_value() {
    let base = v(&[0.3, -0.2, 0.9, 0.1, 0.2, 0.3]);
    let terms = vec![circle(), wiping(), ramp(), Term::Circle { axes: [4, 3], radius: 0.2, frequency_hz: 1.3 }];
    let constant = Trajectory { base: Base::Constant(base.clone()), terms: terms.clone() };
    let initial = Trajectory { base: Base::Initial, terms };
    let ts = times(4, &RAMP_KINKS);
    // `initial` is ignored by a constant base: pass something else to prove it.
    let e = worst_rate_error(&constant, &DVector::zeros(6), &ts);
    assert!(e < 1e-7, "sum on a constant base: worst |σ̇ − FD| = {e:e}");
    let e = worst_rate_error(&initial, &base, &ts);
    assert!(e < 1e-7, "sum on the initial value: worst |σ̇ − FD| = {e:e}");
    // The two agree when the initial value is the constant, and the sum is the sum of
    // the single-term offsets.
    for &t in &ts[..50] {
        let a = constant.sample(t, &DVector::zeros(6));
        let b = initial.sample(t, &base);
        assert!((&a.value - &b.value).amax() < 1e-15 && (&a.rate - &b.rate).amax() < 1e-15);
        let mut offsets = DVector::zeros(6);
        for term in &constant.terms {
            offsets += Trajectory::constant(DVector::zeros(6)).with(term.clone()).sample(t, &base).value;
        }
        assert!((&a.value - (&base + offsets)).amax() < 1e-14, "sum of terms at t = {t}");
    }
}

#[test]
fn circle_starts_at_the_base_and_passes_its_analytic_points() {
    // Table II: the circle in the y-z plane (axes 1, 2), R = 5 cm, f = 0.25 Hz.
    let (r, f) = (0.05, 0.25);
    let base = v(&[0.4, 0.1, 0.7, 0.0, 0.0, 0.0]);
    let traj = Trajectory::constant(base.clone()).with(Term::Circle { axes: [1, 2], radius: r, frequency_hz: f });
    let at = |t: f64| traj.sample(t, &base);
    let close = |a: &DVector<f64>, b: &DVector<f64>| (a - b).amax() < 1e-12;
    assert!(close(&at(0.0).value, &base), "t = 0 starts at the base");
    // Starts moving along +axes[1] at speed 2πfR.
    assert!(close(&at(0.0).rate, &v(&[0.0, 0.0, 2.0 * PI * f * r, 0.0, 0.0, 0.0])));
    let period = 1.0 / f;
    // A quarter turn: y = base − R, z = base + R.
    assert!(close(&at(period / 4.0).value, &(&base + v(&[0.0, -r, r, 0.0, 0.0, 0.0]))));
    // The far side: y = base − 2R, z back at base.
    assert!(close(&at(period / 2.0).value, &(&base + v(&[0.0, -2.0 * r, 0.0, 0.0, 0.0, 0.0]))));
    assert!(close(&at(3.0 * period / 4.0).value, &(&base + v(&[0.0, -r, -r, 0.0, 0.0, 0.0]))));
    assert!(close(&at(period).value, &base), "one period closes the circle");
    // Every sample lies on the circle of radius R centred at base − R along axes[0], and
    // moves at the constant speed 2πfR; the other axes never move.
    let centre = &base + v(&[0.0, -r, 0.0, 0.0, 0.0, 0.0]);
    for &t in &times(5, &[]) {
        let s = at(t);
        let d = &s.value - &centre;
        assert!(((d[1] * d[1] + d[2] * d[2]).sqrt() - r).abs() < 1e-14, "off the circle at t = {t}");
        assert!((s.rate.norm() - 2.0 * PI * f * r).abs() < 1e-14, "speed at t = {t}");
        assert!([0, 3, 4, 5].iter().all(|&k| s.value[k] == base[k] && s.rate[k] == 0.0));
    }
}

#[test]
fn wiping_starts_at_the_base_and_passes_its_analytic_points() {
    // Table III: R₁ cos(2πf₁t) − R₁ on axes[0] and R₂ sin(2πf₂t) on axes[1].
    let (r1, r2, f1, f2) = (0.1, 0.03, 0.2, 0.9);
    let base = v(&[0.5, 0.0, 0.3]);
    let traj = Trajectory::constant(base.clone()).with(Term::Wiping { axes: [0, 1], radii: [r1, r2], frequencies_hz: [f1, f2] });
    let at = |t: f64| traj.sample(t, &base);
    let close = |a: &DVector<f64>, b: &DVector<f64>| (a - b).amax() < 1e-12;
    assert!(close(&at(0.0).value, &base), "t = 0 starts at the base");
    assert!(close(&at(0.0).rate, &v(&[0.0, 2.0 * PI * f2 * r2, 0.0])), "starts sideways along axes[1]");
    // axes[0] reaches base − 2R₁ at half its period, axes[1] its peak R₂ at a quarter of its.
    let half1 = 1.0 / (2.0 * f1);
    let expected = v(&[base[0] - 2.0 * r1, base[1] + r2 * (2.0 * PI * f2 * half1).sin(), base[2]]);
    assert!(close(&at(half1).value, &expected));
    let quarter2 = 1.0 / (4.0 * f2);
    let expected = v(&[base[0] + r1 * (2.0 * PI * f1 * quarter2).cos() - r1, base[1] + r2, base[2]]);
    assert!(close(&at(quarter2).value, &expected));
    // The motion stays in the box [base − 2R₁, base] × [base − R₂, base + R₂].
    for &t in &times(6, &[]) {
        let s = at(t).value;
        assert!(s[0] <= base[0] + 1e-15 && s[0] >= base[0] - 2.0 * r1 - 1e-15);
        assert!((s[1] - base[1]).abs() <= r2 + 1e-15 && s[2] == base[2]);
    }
}

#[test]
fn ramp_holds_before_start_and_after_start_plus_duration() {
    let base = v(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    let Term::Ramp { delta, start_s, duration_s } = ramp() else { unreachable!() };
    let traj = Trajectory::constant(base.clone()).with(ramp());
    let end = start_s + duration_s;
    for t in [-3.0, 0.0, 0.7, start_s - 1e-9, start_s] {
        let s = traj.sample(t, &base);
        assert_eq!(s.value, base, "before the ramp, t = {t}");
        assert_eq!(s.rate, DVector::zeros(6), "before the ramp, t = {t}");
    }
    for t in [end, end + 1e-9, end + 3.0, 1e6] {
        let s = traj.sample(t, &base);
        assert!((&s.value - (&base + &delta)).amax() < 1e-15, "after the ramp, t = {t}: {}", s.value);
        assert_eq!(s.rate, DVector::zeros(6), "after the ramp, t = {t}");
    }
    // Half way: half the delta at the slope delta / duration.
    let mid = traj.sample(start_s + duration_s / 2.0, &base);
    assert!((&mid.value - (&base + &delta * 0.5)).amax() < 1e-15);
    assert!((&mid.rate - &delta / duration_s).amax() < 1e-15);
    // A ramp of zero duration is a step at its start.
    let step = Trajectory::constant(base.clone()).with(Term::Ramp { delta: delta.clone(), start_s: 2.0, duration_s: 0.0 });
    assert_eq!(step.sample(2.0, &base).value, base);
    assert!((step.sample(2.0 + 1e-9, &base).value - (&base + &delta)).amax() < 1e-15);
    assert_eq!(step.sample(2.0 + 1e-9, &base).rate, DVector::zeros(6));
}

#[test]
fn initial_base_takes_the_value_the_task_found() {
    let traj = Trajectory::hold_initial().with(Term::Circle { axes: [0, 1], radius: 0.1, frequency_hz: 1.0 });
    let found = v(&[0.2, -0.4]);
    assert_eq!(traj.sample(0.0, &found).value, found);
    assert!((traj.sample(0.5, &found).value - v(&[0.2 - 0.2, -0.4])).amax() < 1e-12);
    assert_eq!(traj.dimension(), None);
    assert_eq!(Trajectory::constant(DVector::zeros(4)).dimension(), Some(4));
}

#[test]
fn check_accepts_terms_that_fit_the_space() {
    let traj = Trajectory::constant(DVector::zeros(6)).with(circle()).with(wiping()).with(ramp());
    assert_eq!(traj.check(6), Ok(()));
    let traj = Trajectory::hold_initial().with(Term::Circle { axes: [5, 0], radius: -0.1, frequency_hz: 0.0 });
    assert_eq!(traj.check(6), Ok(()));
}

#[test]
fn check_refuses_an_axis_outside_the_space_naming_the_term() {
    let traj = Trajectory::hold_initial()
        .with(ramp())
        .with(Term::Circle { axes: [2, 6], radius: 0.1, frequency_hz: 1.0 });
    let err = traj.check(6).unwrap_err();
    assert!(err.contains("term 1") && err.contains("axis 6") && err.contains("dimension 6"), "{err}");
    let traj = Trajectory::hold_initial().with(Term::Wiping { axes: [3, 0], radii: [0.1, 0.1], frequencies_hz: [1.0, 1.0] });
    let err = traj.check(3).unwrap_err();
    assert!(err.contains("term 0") && err.contains("axis 3"), "{err}");
    // The same terms fit a larger space.
    assert_eq!(traj.check(4), Ok(()));
}

#[test]
fn check_refuses_a_ramp_of_the_wrong_length_naming_the_term() {
    let traj = Trajectory::hold_initial()
        .with(circle())
        .with(Term::Ramp { delta: DVector::zeros(3), start_s: 0.0, duration_s: 1.0 });
    let err = traj.check(6).unwrap_err();
    assert!(err.contains("term 1") && err.contains("ramp") && err.contains("3 entries") && err.contains("6"), "{err}");
    assert_eq!(traj.check(3), Ok(()), "in a 3-D space the same terms fit");
}

#[test]
fn check_refuses_a_non_finite_parameter_naming_the_term() {
    let bad_terms = [
        Term::Circle { axes: [0, 1], radius: f64::NAN, frequency_hz: 1.0 },
        Term::Circle { axes: [0, 1], radius: 0.1, frequency_hz: f64::INFINITY },
        Term::Wiping { axes: [0, 1], radii: [0.1, f64::NEG_INFINITY], frequencies_hz: [1.0, 1.0] },
        Term::Wiping { axes: [0, 1], radii: [0.1, 0.1], frequencies_hz: [f64::NAN, 1.0] },
        Term::Ramp { delta: v(&[0.0, f64::NAN, 0.0]), start_s: 0.0, duration_s: 1.0 },
        Term::Ramp { delta: DVector::zeros(3), start_s: f64::INFINITY, duration_s: 1.0 },
        Term::Ramp { delta: DVector::zeros(3), start_s: 0.0, duration_s: f64::NAN },
    ];
    for bad in bad_terms {
        let traj = Trajectory::constant(DVector::zeros(3)).with(ramp_of(3)).with(ramp_of(3)).with(bad.clone());
        let err = traj.check(3).unwrap_err();
        assert!(err.contains("term 2") && err.contains("finite"), "{bad:?}: {err}");
    }
}

fn ramp_of(n: usize) -> Term {
    Term::Ramp { delta: DVector::from_element(n, 0.1), start_s: 0.0, duration_s: 1.0 }
}

#[test]
fn check_refuses_a_constant_base_of_the_wrong_dimension() {
    let err = Trajectory::constant(DVector::zeros(3)).check(6).unwrap_err();
    assert!(err.contains("3 entries") && err.contains("6"), "{err}");
}

#[test]
fn check_refuses_a_planar_term_on_one_axis_and_a_negative_ramp_duration() {
    let circle = Trajectory::hold_initial().with(Term::Circle { axes: [2, 2], radius: 0.1, frequency_hz: 0.2 });
    assert_eq!(circle.check(6).unwrap_err(), "term 0 (circle): both axes are 2; a planar motion needs two different axes");
    let wiping = Trajectory::hold_initial().with(Term::Wiping { axes: [1, 1], radii: [0.1, 0.1], frequencies_hz: [0.2, 0.4] });
    assert!(wiping.check(6).unwrap_err().starts_with("term 0 (wiping): both axes are 1"));
    let ramp = Trajectory::hold_initial().with(Term::Ramp { delta: nalgebra::DVector::zeros(6), start_s: 0.0, duration_s: -1.0 });
    assert_eq!(ramp.check(6).unwrap_err(), "term 0 (ramp): duration_s -1 is negative");
}
