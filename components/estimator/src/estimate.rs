//! The estimate (paper section VI-e, "a simple constrained estimator … which gives us the
//! three-dimensional direction vector of possible translational motion d"): pure functions
//! and a small state machine over tool positions. No network, no clocks: the same sequence
//! of positions always gives the same estimates.
//!
//! - [`fit_line`]: principal direction of a point set (a prismatic joint: a drawer).
//! - [`fit_circle`]: plane, centre and radius of a point set (a revolute joint: a door),
//!   an algebraic (Kåsa) fit in the best-fit plane refined by Gauss–Newton on the
//!   geometric distance.
//! - [`Estimator`]: keeps the recent path (one point per `sample_step_m` of motion, over
//!   `window_m` of path) and turns it into d: the line's direction, or, when the path is
//!   measurably curved, the circle's tangent at the newest point. d keeps the sign of the
//!   previous estimate (initially the configured guess), so it never flips because the
//!   mechanism moved backwards.

use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use std::collections::VecDeque;

/// A straight line through a point set.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LineFit {
    /// Mean of the points.
    pub centroid: Vector3<f64>,
    /// Unit direction of largest spread (sign arbitrary).
    pub direction: Vector3<f64>,
    /// RMS distance of the points from the line.
    pub rms: f64,
}

/// A circle through a point set.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CircleFit {
    /// Centre (a point on the rotation axis).
    pub centre: Vector3<f64>,
    /// Unit normal of the circle's plane: the rotation axis (sign arbitrary).
    pub axis: Vector3<f64>,
    /// Radius.
    pub radius: f64,
    /// RMS distance of the points from the circle (in its plane and out of it).
    pub rms: f64,
}

/// The centroid of a point set and the eigen-decomposition of its scatter matrix (per
/// point), eigenvalues ascending.
struct PrincipalAxes {
    centroid: Vector3<f64>,
    /// Eigenvalues, ascending, clamped at 0.
    variances: [f64; 3],
    /// Unit eigenvectors, in the order of `variances`.
    axes: [Vector3<f64>; 3],
}

fn principal_axes(points: &[Vector3<f64>]) -> Option<PrincipalAxes> {
    if points.len() < 2 || points.iter().any(|p| !p.iter().all(|x| x.is_finite())) {
        return None;
    }
    let n = points.len() as f64;
    let c = points.iter().fold(Vector3::zeros(), |a, p| a + p) / n;
    let mut s = Matrix3::zeros();
    for p in points {
        let d = p - c;
        s += d * d.transpose();
    }
    s /= n;
    let e = SymmetricEigen::new(s);
    let mut idx = [0usize, 1, 2];
    idx.sort_by(|&a, &b| e.eigenvalues[a].total_cmp(&e.eigenvalues[b]));
    let vals = idx.map(|i| e.eigenvalues[i].max(0.0));
    let vecs = idx.map(|i| e.eigenvectors.column(i).into_owned().normalize());
    Some(PrincipalAxes { centroid: c, variances: vals, axes: vecs })
}

/// The least-squares line through `points` (at least 2, not all equal).
pub fn fit_line(points: &[Vector3<f64>]) -> Option<LineFit> {
    let PrincipalAxes { centroid, variances: vals, axes: vecs } = principal_axes(points)?;
    if !(vals[2] > 1e-18) {
        return None; // all points (numerically) equal: no direction
    }
    Some(LineFit { centroid, direction: vecs[2], rms: (vals[0] + vals[1]).sqrt() })
}

/// The least-squares circle through `points` (at least 3, not collinear): the plane of
/// least spread, then in it Kåsa's linear fit x² + y² = 2ax + 2by + e refined by up to
/// 20 Gauss–Newton steps on Σ(‖p − c‖ − r)². `None` when the points are (numerically)
/// collinear or the fit is not finite.
pub fn fit_circle(points: &[Vector3<f64>]) -> Option<CircleFit> {
    if points.len() < 3 {
        return None;
    }
    let PrincipalAxes { centroid: c, variances: vals, axes: vecs } = principal_axes(points)?;
    if !(vals[1] > 1e-16) {
        return None; // collinear: the plane (and the circle) is undefined
    }
    let (u, v, normal) = (vecs[2], vecs[1], vecs[0]);
    let xy: Vec<(f64, f64)> = points.iter().map(|p| ((p - c).dot(&u), (p - c).dot(&v))).collect();
    // Kåsa: rows [2x, 2y, 1] · [a, b, e] = x² + y².
    let mut m = Matrix3::zeros();
    let mut rhs = Vector3::zeros();
    for &(x, y) in &xy {
        let row = Vector3::new(2.0 * x, 2.0 * y, 1.0);
        m += row * row.transpose();
        rhs += row * (x * x + y * y);
    }
    let sol = m.svd(true, true).solve(&rhs, 1e-14 * m.norm()).ok()?;
    let (mut a, mut b) = (sol[0], sol[1]);
    let r2 = sol[2] + a * a + b * b;
    if !(r2.is_finite() && r2 > 0.0) {
        return None;
    }
    let mut r = r2.sqrt();
    let cost = |a: f64, b: f64, r: f64| xy.iter().map(|&(x, y)| ((x - a).hypot(y - b) - r).powi(2)).sum::<f64>();
    let mut best = cost(a, b, r);
    for _ in 0..20 {
        let mut jtj = Matrix3::zeros();
        let mut jtr = Vector3::zeros();
        for &(x, y) in &xy {
            let dist = (x - a).hypot(y - b);
            if dist < 1e-12 {
                continue;
            }
            let j = Vector3::new(-(x - a) / dist, -(y - b) / dist, -1.0);
            jtj += j * j.transpose();
            jtr += j * (dist - r);
        }
        let Some(step) = jtj.lu().solve(&(-jtr)) else { break };
        let (na, nb, nr) = (a + step[0], b + step[1], r + step[2]);
        let c_new = cost(na, nb, nr);
        if !(c_new.is_finite() && nr > 0.0 && c_new <= best) {
            break;
        }
        (a, b, r, best) = (na, nb, nr, c_new);
        if step.norm() < 1e-12 * (1.0 + r) {
            break;
        }
    }
    let n = points.len() as f64;
    let rms = (best / n + vals[0]).sqrt();
    let centre = c + u * a + v * b;
    centre.iter().all(|x| x.is_finite()).then_some(CircleFit { centre, axis: normal, radius: r, rms })
}

/// The angle between two directions, rad (0 when either is zero).
pub fn angle_between(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    let (na, nb) = (a.norm(), b.norm());
    if na == 0.0 || nb == 0.0 {
        return 0.0;
    }
    (a.cross(b).norm()).atan2(a.dot(b))
}

/// What the estimate says about the mechanism.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// Not enough motion yet: the configured guess.
    Unknown,
    /// The path is straight: a slide.
    Prismatic,
    /// The path is an arc: a hinge.
    Revolute,
}

/// One estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate {
    pub kind: Kind,
    /// Unit direction of allowed translation at the tool.
    pub direction: Vector3<f64>,
    /// 0 (none) to 1.
    pub confidence: f64,
    /// Revolute only (zero otherwise): a point on the axis, its unit direction (so that
    /// axis × (tool − point) points along `direction`), the radius.
    pub axis_point: Vector3<f64>,
    pub axis_direction: Vector3<f64>,
    pub radius: f64,
    /// The mechanism stopped under a rising pull: the end of its travel ([`EndStop`]).
    pub at_end: bool,
}

/// Tuning of the [`Estimator`]; lengths in m.
#[derive(Debug, Clone, PartialEq)]
pub struct EstimatorConfig {
    /// The guess before anything moved (normalised on use).
    pub initial_direction: Vector3<f64>,
    /// The confidence of that guess.
    pub initial_confidence: f64,
    /// A new point is kept only this far from the last kept one: below it the tool counts
    /// as standing still (no update, the estimate holds). Choose it above the position
    /// noise (≥ 4σ).
    pub sample_step_m: f64,
    /// Path length of the sliding window.
    pub window_m: f64,
    /// Net motion over the window needed before the first estimate from motion.
    pub min_travel_m: f64,
    /// Expected position noise (σ): a circle replaces the line only when the line misses
    /// the points by more than 3σ RMS, and fit quality is judged against it.
    pub noise_m: f64,
    /// Radii accepted for a revolute estimate.
    pub min_radius_m: f64,
    pub max_radius_m: f64,
    /// Confidence grows as 1 − exp(−travelled/confidence_travel_m).
    pub confidence_travel_m: f64,
    /// End stops ([`EndStop`]): path travelled before an end can be detected (the closed
    /// position the mechanism starts from is not an end).
    pub end_min_travel_m: f64,
    /// The handle counts as standing still while it stays within this distance.
    pub end_stall_m: f64,
    /// How long it must stand still.
    pub end_stall_s: f64,
    /// The least pull along d (N) under which standing still counts; the pull must not
    /// have fallen meanwhile.
    pub end_pull_n: f64,
    /// An end is left when the handle moves on along d by this much.
    pub end_clear_m: f64,
}

impl Default for EstimatorConfig {
    fn default() -> Self {
        EstimatorConfig {
            initial_direction: Vector3::new(-1.0, 0.0, 0.0),
            initial_confidence: 0.1,
            sample_step_m: 0.002,
            window_m: 0.1,
            min_travel_m: 0.005,
            noise_m: 1e-4,
            min_radius_m: 0.05,
            max_radius_m: 3.0,
            confidence_travel_m: 0.02,
            end_min_travel_m: 0.03,
            end_stall_m: 0.002,
            end_stall_s: 0.5,
            end_pull_n: 1.0,
            end_clear_m: 0.01,
        }
    }
}

impl EstimatorConfig {
    /// Why the config is unusable, if it is: `(key, message)`.
    pub fn check(&self) -> Result<(), (&'static str, String)> {
        let d = self.initial_direction;
        if !(d.iter().all(|x| x.is_finite()) && d.norm() > 1e-9) {
            return Err(("initial_direction", format!("{:?} is not a direction (finite, non-zero)", d.as_slice())));
        }
        let pos = |k: &'static str, v: f64| if v.is_finite() && v > 0.0 { Ok(()) } else { Err((k, format!("{v} is not a positive length"))) };
        if !(self.initial_confidence.is_finite() && (0.0..=1.0).contains(&self.initial_confidence)) {
            return Err(("initial_confidence", format!("{} is not in [0, 1]", self.initial_confidence)));
        }
        pos("sample_step_m", self.sample_step_m)?;
        pos("window_m", self.window_m)?;
        pos("min_travel_m", self.min_travel_m)?;
        pos("noise_m", self.noise_m)?;
        pos("min_radius_m", self.min_radius_m)?;
        pos("max_radius_m", self.max_radius_m)?;
        pos("confidence_travel_m", self.confidence_travel_m)?;
        pos("end_min_travel_m", self.end_min_travel_m)?;
        pos("end_stall_m", self.end_stall_m)?;
        pos("end_clear_m", self.end_clear_m)?;
        if !(self.end_stall_s.is_finite() && self.end_stall_s > 0.0) {
            return Err(("end_stall_s", format!("{} is not a positive number of seconds", self.end_stall_s)));
        }
        if !(self.end_pull_n.is_finite() && self.end_pull_n > 0.0) {
            return Err(("end_pull_n", format!("{} is not a positive force (N)", self.end_pull_n)));
        }
        if self.window_m < 3.0 * self.sample_step_m {
            return Err(("window_m", format!("{} m holds fewer than 3 samples of sample_step_m = {} m", self.window_m, self.sample_step_m)));
        }
        if self.max_radius_m <= self.min_radius_m {
            return Err(("max_radius_m", format!("{} m is not above min_radius_m = {} m", self.max_radius_m, self.min_radius_m)));
        }
        Ok(())
    }
}

/// The sliding-window estimator. Feed it the tool position of every cycle.
#[derive(Debug, Clone)]
pub struct Estimator {
    cfg: EstimatorConfig,
    points: VecDeque<Vector3<f64>>,
    /// Path length of the window.
    path_m: f64,
    /// Path length accepted since the start.
    travelled_m: f64,
    last: Estimate,
    end: EndStop,
}

impl Estimator {
    /// A fresh estimator: the configured guess, kind unknown.
    pub fn new(cfg: EstimatorConfig) -> Estimator {
        let d = cfg.initial_direction.normalize();
        let last = Estimate {
            kind: Kind::Unknown,
            direction: d,
            confidence: cfg.initial_confidence,
            axis_point: Vector3::zeros(),
            axis_direction: Vector3::zeros(),
            radius: 0.0,
            at_end: false,
        };
        Estimator { cfg, points: VecDeque::new(), path_m: 0.0, travelled_m: 0.0, last, end: EndStop::default() }
    }

    /// The newest estimate.
    pub fn estimate(&self) -> &Estimate {
        &self.last
    }

    /// Path length accepted so far (m).
    pub fn travelled(&self) -> f64 {
        self.travelled_m
    }

    /// [`Estimator::update`], then the end-stop check ([`EndStop`]) with the time `t` (s)
    /// and the pull `pull` the robot exerts on the handle (N, world; the model wrench
    /// J^{T+} K (q_v − q) of identity (15)): the estimate with `at_end` set while the
    /// mechanism is at the end of its travel.
    pub fn observe(&mut self, t: f64, p: Vector3<f64>, pull: Vector3<f64>) -> &Estimate {
        self.update(p);
        if t.is_finite() && p.iter().all(|x| x.is_finite()) && pull.iter().all(|x| x.is_finite()) {
            let along = pull.dot(&self.last.direction);
            self.last.at_end = self.end.update(&self.cfg, t, p, along, self.last.direction, self.travelled_m);
        }
        &self.last
    }

    /// Takes the tool position `p` of one cycle and returns the estimate. A position
    /// within `sample_step_m` of the last kept one (standing still, at an end stop, noise)
    /// changes nothing: the last estimate holds; nothing divides by a velocity.
    pub fn update(&mut self, p: Vector3<f64>) -> &Estimate {
        if !p.iter().all(|x| x.is_finite()) {
            return &self.last;
        }
        let Some(&newest) = self.points.back() else {
            self.points.push_back(p);
            return &self.last;
        };
        let step = (p - newest).norm();
        if step < self.cfg.sample_step_m {
            return &self.last;
        }
        self.points.push_back(p);
        self.path_m += step;
        self.travelled_m += step;
        while self.points.len() > 3 {
            let first = (self.points[1] - self.points[0]).norm();
            if self.path_m - first < self.cfg.window_m {
                break;
            }
            self.points.pop_front();
            self.path_m -= first;
        }
        let oldest = self.points[0];
        let net = (p - oldest).norm();
        // Too little motion, or a path that goes back and forth (jitter): hold.
        if net < self.cfg.min_travel_m || net < 0.5 * self.path_m {
            return &self.last;
        }
        let pts: Vec<Vector3<f64>> = self.points.iter().copied().collect();
        let Some(line) = fit_line(&pts) else { return &self.last };
        let prev = self.last.direction;
        let mut next = Estimate {
            kind: Kind::Prismatic,
            direction: line.direction,
            confidence: 0.0,
            axis_point: Vector3::zeros(),
            axis_direction: Vector3::zeros(),
            radius: 0.0,
            at_end: false,
        };
        let mut rms = line.rms;
        if pts.len() >= 5 && line.rms > 3.0 * self.cfg.noise_m {
            if let Some(c) = fit_circle(&pts) {
                let radial = p - c.centre;
                let tangent = c.axis.cross(&radial);
                if c.radius >= self.cfg.min_radius_m && c.radius <= self.cfg.max_radius_m && c.rms < line.rms / 3.0 && tangent.norm() > 1e-9 {
                    next.kind = Kind::Revolute;
                    next.direction = tangent.normalize();
                    next.axis_point = c.centre;
                    next.axis_direction = c.axis;
                    next.radius = c.radius;
                    rms = c.rms;
                }
            }
        }
        if next.direction.dot(&prev) < 0.0 {
            next.direction = -next.direction;
            next.axis_direction = -next.axis_direction;
        }
        let travel = 1.0 - (-self.travelled_m / self.cfg.confidence_travel_m).exp();
        let quality = 1.0 / (1.0 + (rms / (3.0 * self.cfg.noise_m)).powi(2));
        next.confidence = (travel * quality).clamp(0.0, 1.0);
        next.at_end = self.last.at_end;
        self.last = next;
        &self.last
    }
}

/// End-stop detection (beyond the paper, which pulls on at the end of the travel): the
/// mechanism is at its end when, after `end_min_travel_m` of travel, the handle has
/// stood still (within `end_stall_m` of where it stopped) for `end_stall_s` under a pull
/// along d of at least `end_pull_n` that has not fallen since it stopped. A task that
/// raises its pull while the handle is slow (a governed pull) moves a mechanism that
/// yields (a spring, a stiff slide) on; one that does not yield to it, or to the most
/// the task pulls with, is at its end. The end is left when the handle moves on along d
/// by `end_clear_m`: the stop was stiction, not the end.
#[derive(Debug, Clone, Default)]
pub struct EndStop {
    /// Where and when the handle last stopped, and the pull along d then.
    stopped: Option<(f64, Vector3<f64>, f64)>,
    /// Where the end was detected.
    end: Option<Vector3<f64>>,
}

impl EndStop {
    /// One cycle: time `t`, handle position `p`, pull `along` d (N), travel so far.
    /// Returns whether the mechanism is at its end.
    pub fn update(&mut self, cfg: &EstimatorConfig, t: f64, p: Vector3<f64>, along: f64, d: Vector3<f64>, travelled: f64) -> bool {
        if let Some(end) = self.end {
            if (p - end).dot(&d) > cfg.end_clear_m {
                self.end = None;
                self.stopped = Some((t, p, along));
            }
            return self.end.is_some();
        }
        match self.stopped {
            Some((t0, p0, pull0)) if (p - p0).norm() <= cfg.end_stall_m => {
                if along < pull0 - 0.5 * cfg.end_pull_n {
                    // The pull fell: standing still under it proves nothing.
                    self.stopped = Some((t, p, along));
                } else if travelled >= cfg.end_min_travel_m && t - t0 >= cfg.end_stall_s && along >= cfg.end_pull_n {
                    self.end = Some(p);
                }
            }
            _ => self.stopped = Some((t, p, along)),
        }
        self.end.is_some()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A deterministic Gaussian-ish noise source (sum of 4 uniforms from an LCG).
    struct Noise(u64);
    impl Noise {
        fn uniform(&mut self) -> f64 {
            self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (self.0 >> 11) as f64 / (1u64 << 53) as f64
        }
        /// Roughly N(0, σ²).
        fn gauss(&mut self, sigma: f64) -> f64 {
            let s: f64 = (0..4).map(|_| self.uniform() - 0.5).sum();
            s * sigma * 3f64.sqrt() // var of the sum of 4 U(-½,½) is 1/3
        }
        fn vec(&mut self, sigma: f64) -> Vector3<f64> {
            Vector3::new(self.gauss(sigma), self.gauss(sigma), self.gauss(sigma))
        }
    }

    const DEG: f64 = std::f64::consts::PI / 180.0;

    /// A door: hinge at `hinge`, vertical axis, handle starting at `hinge + r·start` and
    /// turning by `angle` (positive: about +z).
    fn door_point(hinge: Vector3<f64>, r: f64, start: f64, angle: f64) -> Vector3<f64> {
        hinge + r * Vector3::new((start + angle).cos(), (start + angle).sin(), 0.0)
    }

    fn door_tangent(start: f64, angle: f64) -> Vector3<f64> {
        Vector3::new(-(start + angle).sin(), (start + angle).cos(), 0.0)
    }

    #[test]
    fn line_fit_recovers_a_noisy_direction() {
        let d = Vector3::new(-0.866, 0.5, 0.1).normalize();
        let mut noise = Noise(1);
        let p0 = Vector3::new(0.5, 0.1, 0.6);
        let pts: Vec<_> = (0..40).map(|i| p0 + d * (i as f64 * 0.0025) + noise.vec(2e-4)).collect();
        let f = fit_line(&pts).unwrap();
        let err = angle_between(&f.direction, &d).min(angle_between(&-f.direction, &d));
        assert!(err < 0.5 * DEG, "line direction off by {:.3}°", err / DEG);
        assert!(f.rms > 1e-4 && f.rms < 4e-4, "rms {} for σ = 0.2 mm", f.rms);
        assert!(fit_line(&[p0, p0, p0]).is_none(), "equal points have no direction");
    }

    #[test]
    fn circle_fit_recovers_centre_and_radius_of_a_short_noisy_arc() {
        let hinge = Vector3::new(0.7, 0.4, 0.6);
        // A 15° arc (10 cm of a 0.4 m door), σ = 0.1 mm.
        let mut noise = Noise(7);
        let pts: Vec<_> = (0..=50)
            .map(|i| door_point(hinge, 0.4, -90.0 * DEG, i as f64 * 0.3 * DEG) + noise.vec(1e-4))
            .collect();
        let c = fit_circle(&pts).unwrap();
        assert!((c.radius - 0.4).abs() < 0.01, "radius {}", c.radius);
        let off = (c.centre - hinge).xy().norm();
        assert!(off < 0.01, "centre {:?} vs hinge {:?}", c.centre, hinge);
        assert!(c.axis.z.abs() > 0.999, "axis {:?}", c.axis);
        // Exact points: exact fit.
        let exact: Vec<_> = (0..=20).map(|i| door_point(hinge, 0.4, 0.0, i as f64 * DEG)).collect();
        let c = fit_circle(&exact).unwrap();
        assert!((c.radius - 0.4).abs() < 1e-9 && (c.centre - hinge).norm() < 1e-9 && c.rms < 1e-9, "{c:?}");
        // Collinear points have no circle.
        let line: Vec<_> = (0..10).map(|i| Vector3::new(i as f64 * 0.01, 0.0, 0.0)).collect();
        assert!(fit_circle(&line).is_none());
    }

    #[test]
    fn at_the_start_the_guess_with_low_confidence_and_no_nan_when_standing_still() {
        let cfg = EstimatorConfig { initial_direction: Vector3::new(-2.0, 0.0, 0.0), ..Default::default() };
        let mut e = Estimator::new(cfg.clone());
        let p = Vector3::new(0.6, 0.0, 0.5);
        for _ in 0..1000 {
            let est = *e.update(p);
            assert_eq!(est.kind, Kind::Unknown);
            assert_eq!(est.direction, Vector3::new(-1.0, 0.0, 0.0));
            assert_eq!(est.confidence, cfg.initial_confidence);
        }
        // Non-finite input is ignored.
        assert_eq!(e.update(Vector3::new(f64::NAN, 0.0, 0.0)).kind, Kind::Unknown);
        // 3 mm of motion (below min_travel_m): still the guess.
        e.update(p + Vector3::new(0.0, 0.003, 0.0));
        assert_eq!(e.estimate().kind, Kind::Unknown);
    }

    #[test]
    fn a_drawer_under_noise_is_prismatic_and_accurate_and_confidence_grows() {
        let axis = Vector3::new(-(30.0 * DEG).cos(), (30.0 * DEG).sin(), 0.0);
        let mut e = Estimator::new(EstimatorConfig { noise_m: 2e-4, sample_step_m: 0.001, ..Default::default() });
        let mut noise = Noise(3);
        let p0 = Vector3::new(0.6, 0.0, 0.5);
        let mut last_conf = 0.0;
        let mut errors = Vec::new();
        // 1 kHz, 0.1 m/s, 2 s = 0.2 m, σ = 0.2 mm... with a sample step of 1 mm (5σ).
        for k in 0..2000 {
            let s = k as f64 * 1e-4;
            let est = *e.update(p0 + axis * s + noise.vec(2e-4));
            if s > 0.02 {
                errors.push(angle_between(&est.direction, &axis));
                assert!(est.confidence >= last_conf - 0.2, "confidence collapsed at {s}: {}", est.confidence);
                last_conf = est.confidence;
            }
        }
        let rms = (errors.iter().map(|x| x * x).sum::<f64>() / errors.len() as f64).sqrt();
        let max = errors.iter().cloned().fold(0.0, f64::max);
        assert!(rms < 1.0 * DEG && max < 3.0 * DEG, "drawer error RMS {:.2}°, max {:.2}°", rms / DEG, max / DEG);
        assert!(e.estimate().confidence > 0.5, "confidence {}", e.estimate().confidence);
        assert_ne!(e.estimate().kind, Kind::Unknown);
        assert!(e.estimate().direction.dot(&axis) > 0.0, "sign kept from the guess");
    }

    #[test]
    fn a_door_is_revolute_its_tangent_follows_the_arc_and_the_axis_is_found() {
        // Hinge at +y of the handle, door opening towards the robot (−x): the handle starts
        // at angle −90° about the hinge and turns clockwise seen from above (about −z).
        let hinge = Vector3::new(0.7, 0.4, 0.6);
        let r = 0.4;
        let start = -90.0 * DEG;
        let mut e = Estimator::new(EstimatorConfig::default());
        let mut errors = Vec::new();
        for k in 0..=8000 {
            let angle = -(k as f64) * 1e-4; // up to −0.8 rad = −46°
            let est = *e.update(door_point(hinge, r, start, angle));
            let truth = -door_tangent(start, angle); // the opening direction
            if r * -angle > 0.02 {
                errors.push(angle_between(&est.direction, &truth));
            }
        }
        let rms = (errors.iter().map(|x| x * x).sum::<f64>() / errors.len() as f64).sqrt();
        assert!(rms < 1.0 * DEG, "door tangent error RMS {:.3}°", rms / DEG);
        let est = e.estimate();
        assert_eq!(est.kind, Kind::Revolute);
        assert!((est.radius - r).abs() < 0.005, "radius {}", est.radius);
        assert!((est.axis_point - hinge).xy().norm() < 0.005, "axis point {:?}", est.axis_point);
        // axis × (tool − axis point) points along d.
        let p = door_point(hinge, r, start, -0.8);
        assert!(est.axis_direction.cross(&(p - est.axis_point)).normalize().dot(&est.direction) > 0.999);
    }

    #[test]
    fn the_estimate_holds_at_an_end_stop_even_with_noise_and_never_flips_sign() {
        let d = Vector3::new(-1.0, 0.0, 0.0);
        let mut e = Estimator::new(EstimatorConfig { noise_m: 2e-4, sample_step_m: 0.001, ..Default::default() });
        let p0 = Vector3::new(0.6, 0.0, 0.5);
        for k in 0..1000 {
            e.update(p0 + d * (k as f64 * 2e-4));
        }
        let before = *e.estimate();
        assert!(angle_between(&before.direction, &d) < 1e-6);
        // At the stop: σ = 0.2 mm jitter for 10 000 cycles.
        let stop = p0 + d * 0.2;
        let mut noise = Noise(11);
        let mut worst: f64 = 0.0;
        for _ in 0..10_000 {
            let est = e.update(stop + noise.vec(2e-4));
            assert!(est.direction.iter().all(|x| x.is_finite()) && est.confidence.is_finite());
            worst = worst.max(angle_between(&est.direction, &d));
        }
        assert!(worst < 2.0 * DEG, "jitter at the stop turned d by {:.2}°", worst / DEG);
        // Moving back (a spring closing it) does not flip d against its previous sign.
        for k in 0..200 {
            e.update(stop - d * (k as f64 * 2e-4));
        }
        assert!(e.estimate().direction.dot(&d) > 0.99, "{:?}", e.estimate().direction);
    }

    #[test]
    fn same_positions_same_estimates() {
        let run = || {
            let mut e = Estimator::new(EstimatorConfig::default());
            let mut noise = Noise(5);
            (0..3000)
                .map(|k| *e.update(door_point(Vector3::new(0.7, 0.4, 0.6), 0.4, -1.5, -(k as f64) * 2e-4) + noise.vec(5e-5)))
                .collect::<Vec<_>>()
        };
        assert_eq!(run(), run());
    }

    #[test]
    fn config_check_names_the_key() {
        let bad = EstimatorConfig { initial_direction: Vector3::zeros(), ..Default::default() };
        assert_eq!(bad.check().unwrap_err().0, "initial_direction");
        let bad = EstimatorConfig { window_m: 0.004, ..Default::default() };
        assert_eq!(bad.check().unwrap_err().0, "window_m");
        EstimatorConfig::default().check().unwrap();
    }

    /// A drawer along −x pulled open at 3 cm/s by a pull that rises while it is held: `stop_at`
    /// m of travel, then held by its stop while the pull rises at 10 N/s to 25 N. One
    /// position and pull per 2 ms cycle.
    fn drawer_to_its_stop(stop_at: f64, cycles: usize) -> Vec<(f64, Vector3<f64>, Vector3<f64>)> {
        let d = Vector3::new(-1.0, 0.0, 0.0);
        let p0 = Vector3::new(0.8, 0.0, 0.4);
        let mut out = Vec::new();
        let (mut x, mut pull) = (0.0_f64, 6.0_f64);
        for k in 0..cycles {
            let t = k as f64 * 0.002;
            if x < stop_at {
                x = (x + 0.03 * 0.002).min(stop_at);
            } else {
                pull = (pull + 10.0 * 0.002).min(25.0);
            }
            out.push((t, p0 + d * x, d * pull));
        }
        out
    }

    #[test]
    fn a_mechanism_held_by_its_stop_under_a_pull_is_at_its_end() {
        let mut e = Estimator::new(EstimatorConfig::default());
        let path = drawer_to_its_stop(0.1, 5000);
        let mut first_end = None;
        for (k, (t, p, pull)) in path.iter().enumerate() {
            if e.observe(*t, *p, *pull).at_end && first_end.is_none() {
                first_end = Some(k);
            }
        }
        // Moving at 3 cm/s, the stop is reached after 0.1 / 0.03 s = 1667 cycles; it takes
        // end_stall_s = 0.5 s (250 cycles) within end_stall_m = 2 mm to say so, counted from
        // the last point 2 mm before (at most 34 cycles of 0.06 mm before the stop).
        let k = first_end.expect("the end is detected");
        let stop = (0.1_f64 / (0.03 * 0.002)).ceil() as usize;
        assert!(k + 34 >= stop + 250 && k <= stop + 251, "at the end from cycle {k}, the stop at {stop}");
        assert!(e.estimate().at_end, "and stays");
        // Moving on along d by end_clear_m leaves the end; moving back does not.
        let (t, p, pull) = *path.last().unwrap();
        let d = Vector3::new(-1.0, 0.0, 0.0);
        assert!(e.observe(t + 0.1, p - d * 0.008, pull).at_end, "pushed back 8 mm: still at the end");
        assert!(e.observe(t + 0.2, p + d * 0.009, pull).at_end, "9 mm on: still within end_clear_m");
        assert!(!e.observe(t + 0.3, p + d * 0.011, pull).at_end, "11 mm on: it was not the end");
    }

    #[test]
    fn no_end_before_the_travel_or_under_a_falling_or_no_pull() {
        let cfg = EstimatorConfig::default();
        // Stuck from the start (stiction, a locked door): never an end.
        let mut e = Estimator::new(cfg.clone());
        let p = Vector3::new(0.8, 0.0, 0.4);
        for k in 0..3000 {
            assert!(!e.observe(k as f64 * 0.002, p, Vector3::new(-(k as f64) * 0.02, 0.0, 0.0)).at_end);
        }
        // A stop after 1 cm (< end_min_travel_m = 3 cm): no end either.
        let mut e = Estimator::new(cfg.clone());
        assert!(drawer_to_its_stop(0.01, 3000).iter().all(|(t, p, f)| !e.observe(*t, *p, *f).at_end));
        // Standing still after 10 cm under a pull that falls, or under none: no end.
        for falling in [true, false] {
            let mut e = Estimator::new(cfg.clone());
            for (t, p, pull) in drawer_to_its_stop(0.1, 5000) {
                // The stop is reached at t = 3.33 s; then the 6 N falling by 2.5 N/s, or 3 % of
                // the pull (at most 0.75 N, below end_pull_n).
                let f = if !falling {
                    pull * 0.03
                } else if t > 3.4 {
                    pull.normalize() * (6.0 - 2.5 * (t - 3.4))
                } else {
                    pull
                };
                assert!(!e.observe(t, p, f).at_end, "t = {t}, falling = {falling}");
            }
        }
        // A bad input changes nothing.
        let mut e = Estimator::new(cfg);
        let before = *e.estimate();
        assert_eq!(*e.observe(f64::NAN, p, Vector3::zeros()), before);
        assert_eq!(*e.observe(0.0, p, Vector3::new(f64::INFINITY, 0.0, 0.0)), Estimate { ..before });
    }

    #[test]
    fn the_end_stop_settings_are_checked() {
        for (bad, key) in [
            (EstimatorConfig { end_stall_s: 0.0, ..Default::default() }, "end_stall_s"),
            (EstimatorConfig { end_pull_n: -1.0, ..Default::default() }, "end_pull_n"),
            (EstimatorConfig { end_stall_m: f64::NAN, ..Default::default() }, "end_stall_m"),
            (EstimatorConfig { end_min_travel_m: 0.0, ..Default::default() }, "end_min_travel_m"),
            (EstimatorConfig { end_clear_m: -0.01, ..Default::default() }, "end_clear_m"),
        ] {
            assert_eq!(bad.check().unwrap_err().0, key);
        }
    }
}
