//! The adapter's motion as a pure machine: the hardware rules at the 2 ms tick, the
//! reference between two ticks and the 1 kHz tracker (no network, no robot, no clock: the
//! robot's own period comes in as an argument).
//!
//! One robot cycle of a shell (`period`: the time the robot reports since the last one):
//!
//! ```text
//! for _ in 0..motion.advance(period):            // tick boundaries crossed (usually 0 or 1)
//!     for every Command received:  log motion.rules_mut().command(payload)
//!     log motion.end_tick()                      // the next q_v; State(seq) is due
//! publish State(motion.rules_mut().state_header(..)) if a tick ended
//! send motion.setpoint(period)                   // the 1 kHz set point
//! ```
//!
//! Tick k + 1 moves the reference in a straight line from the q_v applied in tick k to the
//! one the rules apply in tick k + 1, reaching it at the end of the tick: the reference is
//! continuous, and a smooth q_v is followed one tick late plus the tracker's lag.

use crate::limits::MotionLimits;
use crate::tracker::SetpointTracker;
use strata_hardware::{HardwareRules, RulesConfig, WatchdogEvent};

/// What the adapter is doing with the robot's motion.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// Following q_v.
    Moving,
    /// Coming to rest to end the motion (a stop was asked for).
    Stopping,
}

/// The rules, the reference and the tracker of one motion.
#[derive(Debug, Clone)]
pub struct MotionLoop {
    rules: HardwareRules,
    tracker: SetpointTracker,
    /// The hardware tick, s.
    tick: f64,
    /// Robot time since the current tick started, s.
    since_tick: f64,
    /// The reference of the current tick runs from `from` to `to`.
    from: Vec<f64>,
    to: Vec<f64>,
    /// The reference at this cycle and its velocity (kept, not allocated per cycle).
    reference: Vec<f64>,
    reference_velocity: Vec<f64>,
    phase: Phase,
}

/// The robot's cycle, s.
pub const ROBOT_CYCLE: f64 = 1e-3;

impl MotionLoop {
    /// A motion starting at rest at the measured `q`.
    pub fn new(rules: RulesConfig, limits: MotionLimits, q: &[f64]) -> Self {
        let tick = rules.period;
        MotionLoop {
            rules: HardwareRules::new(rules, q),
            tracker: SetpointTracker::new(limits, q),
            tick,
            since_tick: 0.0,
            from: q.to_vec(),
            to: q.to_vec(),
            reference: q.to_vec(),
            reference_velocity: vec![0.0; q.len()],
            phase: Phase::Moving,
        }
    }

    /// The rules (Commands, liveliness, State headers go to them).
    pub fn rules(&self) -> &HardwareRules {
        &self.rules
    }

    /// The rules, to feed.
    pub fn rules_mut(&mut self) -> &mut HardwareRules {
        &mut self.rules
    }

    /// The tracker.
    pub fn tracker(&self) -> &SetpointTracker {
        &self.tracker
    }

    /// Moving or stopping.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// Robot time moved on by `period` s: the number of tick boundaries crossed.
    pub fn advance(&mut self, period: f64) -> u32 {
        if !(period > 0.0) {
            return 0;
        }
        self.since_tick += period;
        let mut crossed = 0;
        // A microsecond of slack: the robot's periods are whole milliseconds.
        while self.since_tick >= self.tick - 1e-6 {
            self.since_tick = (self.since_tick - self.tick).max(0.0);
            crossed += 1;
        }
        crossed
    }

    /// Ends the rules' tick: the next q_v becomes the end of the reference.
    pub fn end_tick(&mut self) -> Option<WatchdogEvent> {
        let applied = self.rules.end_tick();
        let watchdog = applied.watchdog;
        self.from.clone_from(&self.to);
        self.to.copy_from_slice(applied.q_v);
        watchdog
    }

    /// The set point for the cycle that just began, `period` s after the last. Robot
    /// cycles lost in between (a period of n > 1 ms) were carried on by the robot at
    /// constant acceleration; the tracker does the same before it steps, so the robot's
    /// differences to the new set point keep the bounds.
    pub fn setpoint(&mut self, period: f64) -> &[f64] {
        if !(period > 0.0) {
            return self.tracker.position();
        }
        let cycles = (period / ROBOT_CYCLE).round().max(1.0) as usize;
        for _ in 1..cycles {
            self.tracker.extrapolate(ROBOT_CYCLE);
        }
        match self.phase {
            Phase::Stopping => self.tracker.brake(ROBOT_CYCLE),
            Phase::Moving => {
                let s = (self.since_tick / self.tick).clamp(0.0, 1.0);
                for j in 0..self.to.len() {
                    let (a, b) = (self.from[j], self.to[j]);
                    self.reference[j] = a + (b - a) * s;
                    self.reference_velocity[j] = (b - a) / self.tick;
                }
                self.tracker.step(&self.reference, &self.reference_velocity, ROBOT_CYCLE)
            }
        }
    }

    /// Come to rest and end the motion.
    pub fn stop(&mut self) {
        self.phase = Phase::Stopping;
    }

    /// Stopping, and at rest: the motion may be finished with the current set point.
    pub fn finished(&self) -> bool {
        self.phase == Phase::Stopping && self.tracker.at_rest()
    }

    /// A new motion at rest at the measured `q` (after a reflex and its recovery): the
    /// rules start over there (flagging SETPOINT_LIMITED), the tracker too.
    pub fn restart_at(&mut self, q: &[f64]) {
        self.rules.restart_at(q);
        self.tracker.reset(q);
        self.from = q.to_vec();
        self.to = q.to_vec();
        self.since_tick = 0.0;
        self.phase = Phase::Moving;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tracker::backward_differences;
    use strata_core::JointLimits;
    use strata_schemas::{Command, State};

    fn joints() -> Vec<JointLimits> {
        (0..7).map(|_| JointLimits { lower: -2.5, upper: 2.5, velocity: 2.62, effort: 87.0 }).collect()
    }

    fn rules(watchdog: u32) -> RulesConfig {
        RulesConfig {
            limits: joints(),
            watchdog,
            max_step_rad: 0.25,
            lockstep: false,
            max_lag: 2,
            max_qdot_v: vec![1.0; 7],
            max_qddot_v: vec![5.0; 7],
            period: 0.002,
        }
    }

    fn motion(watchdog: u32) -> MotionLoop {
        let limits = MotionLimits::franka(&joints(), &[Some((0.3, 6.0)); 7], 0.9).unwrap();
        let mut m = MotionLoop::new(rules(watchdog), limits, &[0.0; 7]);
        m.rules_mut().combiner_alive("c", true);
        m
    }

    /// Runs `ms` robot cycles of 1 ms; `command(seq)` is what the combiner answers State
    /// seq with (None: nothing). The set points sent and the States' flags.
    fn drive(m: &mut MotionLoop, ms: usize, command: impl Fn(u64) -> Option<Vec<f64>>) -> (Vec<Vec<f64>>, Vec<u32>) {
        let (sent, flags, _) = drive_recording(m, ms, command);
        (sent, flags)
    }

    /// As [`drive`], with the rules' applied q_v at every cycle too.
    fn drive_recording(m: &mut MotionLoop, ms: usize, command: impl Fn(u64) -> Option<Vec<f64>>) -> (Vec<Vec<f64>>, Vec<u32>, Vec<Vec<f64>>) {
        let (mut sent, mut flags, mut applied) = (vec![m.tracker().position().to_vec()], Vec::new(), vec![m.rules().applied().to_vec()]);
        let mut pending: Option<Command> = None;
        for _ in 0..ms {
            for _ in 0..m.advance(1e-3) {
                if let Some(c) = pending.take() {
                    m.rules_mut().command(Ok(c));
                }
                m.end_tick();
                let header = m.rules_mut().state_header(&[false; 7], &[0.0; 7]);
                flags.push(header.flags);
                pending = command(header.seq).map(|q_v| Command { seq: header.seq, q_v, qdot_v: vec![0.0; 7], combiner_id: "c".into() });
            }
            sent.push(m.setpoint(1e-3).to_vec());
            applied.push(m.rules().applied().to_vec());
        }
        (sent, flags, applied)
    }

    fn assert_within_franka_bounds(sent: &[Vec<f64>]) {
        let robot = MotionLimits::franka(&joints(), &[Some((0.3, 6.0)); 7], 1.0).unwrap();
        let [v, a, j] = backward_differences(sent, 1e-3);
        for i in 0..7 {
            assert!(
                v[i] <= robot.max_velocity[i] + 1e-9 && a[i] <= robot.max_acceleration[i] + 1e-6 && j[i] <= robot.max_jerk[i] + 1e-3,
                "joint {i}: {} {} {}",
                v[i],
                a[i],
                j[i]
            );
        }
    }

    #[test]
    fn a_tick_ends_every_second_millisecond_and_a_lost_cycle_ends_it_on_time() {
        let mut m = motion(10);
        assert_eq!(m.advance(1e-3), 0);
        assert_eq!(m.advance(1e-3), 1);
        assert_eq!(m.advance(1e-3), 0);
        assert_eq!(m.advance(3e-3), 2, "3 ms at once: the tick due after 1 ms and the one after 3 ms");
        assert_eq!(m.advance(0.0), 0, "the first cycle of a motion reports no time");
    }

    #[test]
    fn a_ramp_of_q_v_is_followed_one_tick_late_and_reached_at_rest() {
        let mut m = motion(10);
        // The combiner moves joint 0 at 0.2 rad/s for 0.5 s, then stays.
        let target = |seq: u64| {
            let t = ((seq + 1) as f64 * 0.002).min(0.5);
            let mut q = vec![0.0; 7];
            q[0] = 0.2 * t;
            Some(q)
        };
        let (sent, flags, applied) = drive_recording(&mut m, 1000, target);
        assert_within_franka_bounds(&sent);
        // The rules bound the ramp's start and end (0.2 rad/s within a tick is 100 rad/s²);
        // at rest on the target nothing is limited.
        assert!(flags[..50].iter().any(|f| f & State::SETPOINT_LIMITED != 0));
        assert!(flags[flags.len() - 100..].iter().all(|f| f & State::SETPOINT_LIMITED == 0));
        // Mid-ramp: behind the rules' q_v by about a tick (the reference reaches each q_v
        // at the end of the tick it is applied in) and the tracker's millisecond.
        let at = |ms: usize| sent[ms][0];
        let lag = (applied[300][0] - at(300)) / 0.2;
        assert!(lag > 0.0005 && lag < 0.004, "lag {:.4} s", lag);
        assert!((at(1000) - 0.1).abs() < 1e-4, "at rest on the target: {}", at(1000));
    }

    #[test]
    fn a_0_2_rad_step_is_rate_limited_by_the_rules_and_smoothed_within_the_robots_bounds() {
        let mut m = motion(10);
        let step = |_| Some(vec![0.2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        // The step is 0.2 rad ≤ max_step_rad from the start; then it stays the same target.
        let (sent, flags) = drive(&mut m, 1500, step);
        assert_within_franka_bounds(&sent);
        assert!(flags.iter().any(|f| f & State::SETPOINT_LIMITED != 0), "the rules' bounds limited it");
        assert!((sent.last().unwrap()[0] - 0.2).abs() < 1e-4);
    }

    #[test]
    fn without_commands_the_watchdog_holds_and_the_arm_decelerates_to_rest_within_the_bounds() {
        let mut m = motion(5);
        // Moving at 0.5 rad/s, then the combiner dies at 300 ms.
        let (mut sent, _) = drive(&mut m, 300, |seq| {
            let mut q = vec![0.0; 7];
            q[1] = 0.5 * (seq + 1) as f64 * 0.002;
            Some(q)
        });
        let speed = (sent[300][1] - sent[299][1]) / 1e-3;
        assert!(speed > 0.4, "moving at {speed} rad/s");
        let (after, flags) = drive(&mut m, 1000, |_| None);
        sent.extend(after.into_iter().skip(1));
        assert_within_franka_bounds(&sent);
        assert!(flags.iter().any(|f| f & State::HOLD != 0));
        let end = sent.len() - 1;
        assert!((sent[end][1] - sent[end - 100][1]).abs() < 1e-9, "at rest: {} then {}", sent[end - 100][1], sent[end][1]);
    }

    #[test]
    fn a_stop_brakes_to_rest_and_then_the_motion_is_finished() {
        let mut m = motion(10);
        let (mut sent, _) = drive(&mut m, 200, |seq| Some(vec![0.6 * (seq + 1) as f64 * 0.002; 7]));
        m.stop();
        let mut ms = 0;
        while !m.finished() {
            m.advance(1e-3);
            sent.push(m.setpoint(1e-3).to_vec());
            ms += 1;
            assert!(ms < 1000);
        }
        assert!(ms > 20, "it was moving");
        // From rest through the motion and the stop: every bound holds.
        assert_within_franka_bounds(&sent);
        let end = sent.len() - 1;
        assert!(crate::tracker::backward_differences(&sent[end - 1..], 1e-3)[0].iter().all(|v| *v < 1e-3), "at rest when finished");
    }

    #[test]
    fn lost_robot_cycles_are_carried_on_at_constant_acceleration_within_the_bounds() {
        let mut m = motion(10);
        // Joint 0 accelerating towards 0.3 rad/s; every 37th cycle comes 2 ms late.
        let target = |seq: u64| {
            let mut q = vec![0.0; 7];
            q[0] = 0.3 * (seq + 1) as f64 * 0.002;
            Some(q)
        };
        let mut seen = vec![m.tracker().position().to_vec()];
        let mut pending: Option<Command> = None;
        for k in 1..600 {
            let period = if k % 37 == 0 { 2e-3 } else { 1e-3 };
            if period > 1e-3 {
                // What the robot did with the lost cycle: the last set point carried on.
                let t = m.tracker();
                seen.push(
                    t.position()
                        .iter()
                        .zip(t.velocity())
                        .zip(t.acceleration())
                        .map(|((q, v), a)| q + (v + a * 1e-3) * 1e-3)
                        .collect(),
                );
            }
            for _ in 0..m.advance(period) {
                if let Some(c) = pending.take() {
                    m.rules_mut().command(Ok(c));
                }
                m.end_tick();
                let header = m.rules_mut().state_header(&[false; 7], &[0.0; 7]);
                pending = target(header.seq).map(|q_v| Command { seq: header.seq, q_v, qdot_v: vec![0.0; 7], combiner_id: "c".into() });
            }
            seen.push(m.setpoint(period).to_vec());
        }
        assert_within_franka_bounds(&seen);
        assert!(seen.last().unwrap()[0] > 0.1, "it moved: {}", seen.last().unwrap()[0]);
    }

    #[test]
    fn a_restart_after_a_reflex_starts_at_the_measured_q_at_rest() {
        let mut m = motion(10);
        drive(&mut m, 100, |seq| Some(vec![0.3 * (seq + 1) as f64 * 0.002; 7]));
        let q = [0.01, 0.02, 0.0, 0.0, 0.0, 0.0, 0.0];
        m.restart_at(&q);
        assert_eq!(m.tracker().position(), &q);
        assert!(m.tracker().at_rest());
        assert_eq!(m.rules().applied(), &q);
        // Held there until a Command says otherwise.
        let (sent, flags) = drive(&mut m, 20, |_| None);
        assert!(sent.iter().all(|s| s[..] == q));
        assert_ne!(flags[0] & State::SETPOINT_LIMITED, 0);
    }
}
