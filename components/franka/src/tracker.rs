//! The 1 kHz set point: a jerk-limited tracker of the hardware's 2 ms set point q_v.
//!
//! Strata's hardware rules bound q_v's velocity and acceleration per 2 ms tick; the robot
//! checks its 1 ms commanded positions for velocity, acceleration *and jerk*
//! ([`crate::limits`]). Between two ticks the reference is the straight line from the
//! previous q_v to the new one; each millisecond the tracker moves its set point
//! (position p, velocity v, acceleration a per joint) towards it by a cascade of bounded
//! loops, each with the braking curve of the bound below it, so that a large step is
//! closed as fast as the bounds allow without overshoot and a smooth reference is followed
//! with a lag of about one millisecond:
//!
//! - velocity wanted: v* = v_ref + sign(e)·min(k_p·|e|, √(2·(q̈_max/2)·|e|)), e = x_ref − p,
//!   within the velocity range at p (the cap and the position-based envelope);
//! - acceleration wanted: a* = sign(Δv)·min(q̈_max, k_v·|Δv|, √(2·(q⃛_max/2)·|Δv|)),
//!   Δv = v* − v (the acceleration can be brought back to zero by the time Δv closes);
//! - jerk (a* − a)/Δt clamped to ±q⃛_max, then a to ±q̈_max, then v to the velocity range.
//!
//! With positions integrated as p += v·Δt after v += a·Δt, the robot's backward
//! differences of the set points are exactly v, a and the clamped jerk, so the bounds hold
//! for what the robot computes, not only for the tracker's own state.

use crate::limits::MotionLimits;

/// The position loop's gain k_p, 1/s: a time constant of about 17 ms.
const POSITION_GAIN: f64 = 60.0;
/// The velocity loop's gain k_v, 1/s (well above k_p, so the cascade does not oscillate).
const VELOCITY_GAIN: f64 = 250.0;
/// Below these the set point is at rest (rad/s, rad/s²).
const REST_VELOCITY: f64 = 1e-4;
const REST_ACCELERATION: f64 = 1e-2;

/// The set point of every joint and its first two derivatives.
#[derive(Debug, Clone)]
pub struct SetpointTracker {
    limits: MotionLimits,
    q: Vec<f64>,
    v: Vec<f64>,
    a: Vec<f64>,
}

impl SetpointTracker {
    /// At rest at `q` (a motion starts at the measured q, at rest).
    pub fn new(limits: MotionLimits, q: &[f64]) -> Self {
        let n = q.len();
        SetpointTracker { limits, q: q.to_vec(), v: vec![0.0; n], a: vec![0.0; n] }
    }

    /// Starts again at rest at `q`.
    pub fn reset(&mut self, q: &[f64]) {
        self.q.copy_from_slice(q);
        self.v.iter_mut().for_each(|v| *v = 0.0);
        self.a.iter_mut().for_each(|a| *a = 0.0);
    }

    /// The set point.
    pub fn position(&self) -> &[f64] {
        &self.q
    }

    /// The set point's velocity, rad/s.
    pub fn velocity(&self) -> &[f64] {
        &self.v
    }

    /// The set point's acceleration, rad/s².
    pub fn acceleration(&self) -> &[f64] {
        &self.a
    }

    /// The bounds it keeps.
    pub fn limits(&self) -> &MotionLimits {
        &self.limits
    }

    /// Whether every joint is at rest.
    pub fn at_rest(&self) -> bool {
        self.v.iter().all(|v| v.abs() < REST_VELOCITY) && self.a.iter().all(|a| a.abs() < REST_ACCELERATION)
    }

    /// One cycle of `dt` s towards `target`, which moves on at `target_velocity`.
    pub fn step(&mut self, target: &[f64], target_velocity: &[f64], dt: f64) -> &[f64] {
        if !(dt > 0.0) {
            return &self.q;
        }
        for j in 0..self.q.len() {
            let l = &self.limits;
            // Targets stay where the envelope still allows motion (a target on the limit
            // itself could only be reached at zero speed); a clamped target stands still.
            let (lo, hi) = l.target_range(j);
            let x = target[j].clamp(lo, hi);
            let feed_forward = if x == target[j] { target_velocity[j] } else { 0.0 };
            let e = x - self.q[j];
            let closing = (POSITION_GAIN * e.abs()).min((l.max_acceleration[j] * e.abs()).sqrt());
            let wanted = feed_forward + e.signum() * closing;
            self.advance(j, wanted, dt);
        }
        &self.q
    }

    /// A robot cycle that came and went without a set point (a lost packet): the robot
    /// carries the last one on at constant acceleration (libfranka's rate limiting
    /// assumes so), and so does the tracker, so that the next set point's differences are
    /// taken from where the robot believes it is.
    pub fn extrapolate(&mut self, dt: f64) {
        for j in 0..self.q.len() {
            let l = &self.limits;
            let (lo, hi) = l.velocity_range(j, self.q[j]);
            let v = (self.v[j] + self.a[j] * dt).clamp(lo, hi);
            self.a[j] = (v - self.v[j]) / dt;
            self.v[j] = v;
            self.q[j] = (self.q[j] + v * dt).clamp(l.lower[j], l.upper[j]);
        }
    }

    /// One cycle of `dt` s towards rest, as fast as the bounds allow.
    pub fn brake(&mut self, dt: f64) -> &[f64] {
        if dt > 0.0 {
            for j in 0..self.q.len() {
                self.advance(j, 0.0, dt);
            }
        }
        &self.q
    }

    /// Moves joint `j` one cycle towards velocity `wanted` within the bounds.
    fn advance(&mut self, j: usize, wanted: f64, dt: f64) {
        let l = &self.limits;
        let (lo, hi) = l.velocity_range(j, self.q[j]);
        let (amax, jmax) = (l.max_acceleration[j], l.max_jerk[j]);
        // Towards a limit no faster than the set point can still stop at the edge of the
        // target range, braking at half the acceleration (room for the jerk ramps) or at
        // the envelope's own deceleration, whichever is less: the envelope's hard clamp
        // below then never acts.
        let (t_lo, t_hi) = l.target_range(j);
        let braking = 0.5 * amax.min(l.deceleration[j]);
        let (lo, hi) = (lo.max(-(2.0 * braking * (self.q[j] - t_lo).max(0.0)).sqrt()), hi.min((2.0 * braking * (t_hi - self.q[j]).max(0.0)).sqrt()));
        let dv = wanted.clamp(lo, hi) - self.v[j];
        let a_wanted = dv.signum() * amax.min(VELOCITY_GAIN * dv.abs()).min((jmax * dv.abs()).sqrt());
        let jerk = ((a_wanted - self.a[j]) / dt).clamp(-jmax, jmax);
        let mut a = (self.a[j] + jerk * dt).clamp(-amax, amax);
        let mut v = self.v[j] + a * dt;
        if v < lo || v > hi {
            // Only near a position limit, where the envelope closes faster than the
            // bounds let the set point slow down: the range wins.
            v = v.clamp(lo, hi);
            a = (v - self.v[j]) / dt;
        }
        self.a[j] = a;
        self.v[j] = v;
        self.q[j] = (self.q[j] + v * dt).clamp(l.lower[j], l.upper[j]);
    }
}

/// The largest |backward difference| of a sequence of set points sampled every `dt`, per
/// order (velocity, acceleration, jerk) and joint, as the robot computes them; the
/// sequence starts at rest (the motion's first command repeats the measured q).
pub fn backward_differences(setpoints: &[Vec<f64>], dt: f64) -> [Vec<f64>; 3] {
    let n = setpoints.first().map_or(0, Vec::len);
    let mut worst = [vec![0.0; n], vec![0.0; n], vec![0.0; n]];
    for j in 0..n {
        let (mut v_prev, mut a_prev) = (0.0, 0.0);
        for w in setpoints.windows(2) {
            let v = (w[1][j] - w[0][j]) / dt;
            let a = (v - v_prev) / dt;
            let jerk = (a - a_prev) / dt;
            worst[0][j] = f64::max(worst[0][j], v.abs());
            worst[1][j] = f64::max(worst[1][j], a.abs());
            worst[2][j] = f64::max(worst[2][j], jerk.abs());
            (v_prev, a_prev) = (v, a);
        }
    }
    worst
}

#[cfg(test)]
mod tests {
    use super::*;
    use strata_core::JointLimits;

    const DT: f64 = 1e-3;

    fn limits(margin: f64) -> MotionLimits {
        let joints: Vec<JointLimits> = (0..7).map(|_| JointLimits { lower: -2.5, upper: 2.5, velocity: 2.62, effort: 87.0 }).collect();
        let mut envelope = [Some((0.3, 6.0)); 7];
        envelope[4] = Some((0.35, 17.0));
        MotionLimits::franka(&joints, &envelope, margin).unwrap()
    }

    /// Runs the tracker on a reference (position and velocity at time t) for `seconds`.
    fn run(reference: impl Fn(f64) -> (Vec<f64>, Vec<f64>), seconds: f64) -> (Vec<Vec<f64>>, Vec<Vec<f64>>) {
        let mut t = SetpointTracker::new(limits(0.9), &reference(0.0).0);
        let (mut out, mut refs) = (vec![t.position().to_vec()], vec![reference(0.0).0]);
        for k in 1..=(seconds / DT).round() as usize {
            let (x, v) = reference(k as f64 * DT);
            out.push(t.step(&x, &v, DT).to_vec());
            refs.push(x);
        }
        (out, refs)
    }

    /// The robot's bounds (margin 1) hold for every backward difference.
    fn assert_within_the_robots_bounds(setpoints: &[Vec<f64>]) {
        let robot = limits(1.0);
        let [v, a, j] = backward_differences(setpoints, DT);
        for i in 0..7 {
            assert!(v[i] <= robot.max_velocity[i] + 1e-9, "joint {i}: velocity {} > {}", v[i], robot.max_velocity[i]);
            assert!(a[i] <= robot.max_acceleration[i] + 1e-6, "joint {i}: acceleration {} > {}", a[i], robot.max_acceleration[i]);
            assert!(j[i] <= robot.max_jerk[i] + 1e-3, "joint {i}: jerk {} > {}", j[i], robot.max_jerk[i]);
        }
    }

    #[test]
    fn a_step_of_0_2_rad_is_closed_within_the_bounds_without_overshoot() {
        let (out, _) = run(|t| (vec![if t > 0.05 { 0.2 } else { 0.0 }; 7], vec![0.0; 7]), 1.5);
        assert_within_the_robots_bounds(&out);
        let overshoot = out.iter().flatten().fold(f64::MIN, |m, &q| m.max(q)) - 0.2;
        assert!(overshoot < 1e-6, "overshoot {overshoot}");
        let settled = out.iter().position(|q| q.iter().all(|q| (q - 0.2).abs() < 1e-3)).unwrap();
        // The slowest joint (q̈ 7.5·0.9, jerk 3 750·0.9) needs ≈ 0.35 s for 0.2 rad.
        assert!(settled as f64 * DT < 0.6, "settled after {} ms", settled);
        assert!(out.last().unwrap().iter().all(|q| (q - 0.2).abs() < 1e-6));
    }

    #[test]
    fn a_smooth_reference_sampled_every_2_ms_is_followed_within_a_millisecond_of_lag() {
        // Table II's circle speed in joint space is ≈ 0.3 rad/s; this is 0.94 rad/s.
        let f = |s: f64| 0.3 * (2.0 * std::f64::consts::PI * 0.5 * s).sin();
        let reference = |t: f64| {
            let k = (t / 2e-3).floor();
            let (a, b) = (f(k * 2e-3), f((k + 1.0) * 2e-3));
            (vec![a + (b - a) * (t - k * 2e-3) / 2e-3; 7], vec![(b - a) / 2e-3; 7])
        };
        let (out, refs) = run(reference, 4.0);
        assert_within_the_robots_bounds(&out);
        // After the start (the reference starts moving at 0.94 rad/s, the set point at rest).
        let lag = out[1000..]
            .iter()
            .zip(&refs[1000..])
            .flat_map(|(q, x)| q.iter().zip(x).map(|(q, x)| (q - x).abs()))
            .fold(0.0, f64::max);
        assert!(lag < 0.94 * 1.5e-3, "largest error {lag} rad");
    }

    #[test]
    fn jumps_and_reversals_of_the_reference_never_break_a_bound() {
        // A reference that jumps ±0.15 rad every 80 ms and reverses its velocity: what a
        // hostile or broken upstream could ask for.
        let reference = |t: f64| {
            let k = (t / 0.08).floor() as i64;
            let x = if k % 2 == 0 { 0.15 } else { -0.15 } + 0.05 * (t * 13.0).sin();
            (vec![x; 7], vec![if k % 3 == 0 { 2.0 } else { -2.0 }; 7])
        };
        let (out, _) = run(reference, 2.0);
        assert_within_the_robots_bounds(&out);
    }

    #[test]
    fn braking_from_full_speed_comes_to_rest_within_the_bounds() {
        let mut t = SetpointTracker::new(limits(0.9), &[0.0; 7]);
        let mut out = vec![t.position().to_vec()];
        for k in 0..400 {
            out.push(t.step(&[k as f64 * DT * 5.0; 7], &[5.0; 7], DT).to_vec());
        }
        assert!(t.velocity().iter().all(|v| v.abs() > 1.5), "at speed: {:?}", t.velocity());
        let mut ms = 0;
        while !t.at_rest() {
            out.push(t.brake(DT).to_vec());
            ms += 1;
            assert!(ms < 1000, "still moving after 1 s");
        }
        assert_within_the_robots_bounds(&out);
        // From 1.96 rad/s at q̈ 6.75 rad/s² (joint 2) the stop takes ≈ 0.3 s, plus the jerk ramps.
        assert!(ms < 450, "{ms} ms to rest");
    }

    #[test]
    fn a_ramp_into_a_position_limit_stops_short_of_it_within_every_bound() {
        // q_v running at 1 rad/s into the limit (and past it), as a ramp the rules would
        // stop dead at the limit: the set point stops where the envelope still allows
        // motion, and never breaks a bound on the way. Joint 4 has the envelope (0.35, 17):
        // following it would need 11 rad/s² at 1 rad/s.
        let (out, _) = run(|t| (vec![t.min(3.0); 7], vec![if t < 3.0 { 1.0 } else { 0.0 }; 7]), 4.0);
        assert_within_the_robots_bounds(&out);
        let l = limits(1.0);
        let last = out.last().unwrap();
        for j in 0..7 {
            assert!(out.iter().all(|q| q[j] < l.upper[j]), "joint {j} reached its limit");
            let hi = limits(0.9).target_range(j).1;
            assert!((last[j] - hi).abs() < 1e-6, "joint {j} at rest at {} (its target range ends at {hi})", last[j]);
        }
    }

    #[test]
    fn a_lost_cycle_is_carried_on_as_the_robot_does_and_the_next_set_point_keeps_every_bound() {
        // Accelerating hard when a cycle is lost: the robot extrapolates at constant
        // acceleration; the sequence it sees (with the extrapolated point) keeps the bounds.
        let mut t = SetpointTracker::new(limits(0.9), &[0.0; 7]);
        let mut seen = vec![t.position().to_vec()];
        for k in 1..=1000 {
            if k % 50 == 0 {
                t.extrapolate(DT);
                seen.push(t.position().to_vec());
                t.step(&[0.5; 7], &[0.0; 7], DT);
            } else {
                t.step(&[0.5; 7], &[0.0; 7], DT);
            }
            seen.push(t.position().to_vec());
        }
        assert_within_the_robots_bounds(&seen);
        assert!(seen.last().unwrap().iter().all(|q| (q - 0.5).abs() < 1e-3), "it still arrives: {:?}", seen.last());
    }

    #[test]
    fn the_backward_differences_of_a_known_signal_are_its_derivatives() {
        // q = t³ from rest, every ms: velocity (k³ − (k−1)³)·Δt², acceleration 6(k−1)·Δt,
        // jerk exactly 6 from the third sample on (1 and 5 before).
        let q: Vec<Vec<f64>> = (0..50).map(|k| vec![(k as f64 * DT).powi(3)]).collect();
        let [v, a, j] = backward_differences(&q, DT);
        assert!((v[0] - (49f64.powi(3) - 48f64.powi(3)) * DT * DT).abs() < 1e-12, "{}", v[0]);
        assert!((a[0] - 6.0 * 48.0 * DT).abs() < 1e-9, "{}", a[0]);
        assert!((j[0] - 6.0).abs() < 1e-5, "{}", j[0]);
    }
}
