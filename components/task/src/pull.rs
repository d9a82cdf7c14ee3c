//! How hard a `from_constraint` wrench task pulls (beyond the paper, docs/ARCHITECTURE.md
//! "Opening unknown mechanisms gently").
//!
//! The paper's Table VI pulls with a constant 10 N along the estimated d. On a mechanism
//! it was not tuned for that is too much or too little: a light door runs into its stop
//! and the grasp takes the impact, a stiff one stops at its spring's balance, a wrong
//! first guess presses the handle sideways with the full force, and at the end stop the
//! robot pulls on. [`PullGovernor`] instead governs the pull so that the handle opens at
//! a set speed:
//!
//! - **Moving**: ḟ = r · sat((v_ref − v) / v_ref), the pull rising while the handle is
//!   slower than v_ref (at most r N/s, when it stands still) and falling while it is
//!   faster, down to a push that brakes a mechanism running ahead (a drawer sloping
//!   down), −`magnitude` ≤ f ≤ `magnitude`. It starts at `holding_n`, so a first guess
//!   off the true direction presses sideways only with what it takes to move the handle
//!   and, since the handle can only move along the true direction, the estimate turns
//!   before the pull has grown. When the estimate turns, the pull keeps only its
//!   component along the new direction, f ← f · max(0, d_old · d_new): the true
//!   direction's share of the pull does not jump when the estimate finds it.
//! - **At the end** (the estimator's Constraint says [`Constraint::AT_END`](strata_schemas::Constraint::AT_END)):
//!   ḟ = r · (sat(−v / (v_ref/10)) − ¼), sat to [0, 1]: the pull decays by r/4 towards
//!   `holding_n` while the handle stays and rises again as it is pushed back (a door
//!   spring), by up to ¾ r from v_ref/10 on: it holds the mechanism at its end with
//!   about the least force that does, letting it creep back at most v_ref/40.
//!
//! Pure: the pull is a function of the sequence of (State seq, time, speed, at-end) it is
//! given, and a repeated State (a lockstep hardware waiting) gets the pull it got the
//! first time.

/// The pull's settings (`from_constraint` keys of a task file).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PullSettings {
    /// The largest pull, N (`magnitude`).
    pub max_n: f64,
    /// The opening speed the pull is governed to, m/s (`speed_m_per_s`).
    pub speed_m_per_s: f64,
    /// The smallest pull, and the first: N (`holding_n`).
    pub holding_n: f64,
    /// How fast the pull changes at most, N/s (`rate_n_per_s`).
    pub rate_n_per_s: f64,
}

/// The governed pull of one task.
#[derive(Debug, Clone, PartialEq)]
pub struct PullGovernor {
    settings: PullSettings,
    /// The last State seen: its seq, time and the pull before and after it.
    last: Option<Step>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Step {
    seq: u64,
    time: f64,
    /// The direction it pulled along (unit).
    direction: [f64; 3],
    /// The pull before this State and the time step taken for it.
    before: f64,
    dt: f64,
    /// The pull for it.
    after: f64,
}

/// Longest time step taken into account (s): a gap in the States (a restart, a stall of
/// the process) does not become one large jump of the pull.
const MAX_STEP_S: f64 = 0.05;

impl PullGovernor {
    /// A governor that starts at `holding_n`.
    pub fn new(settings: PullSettings) -> PullGovernor {
        PullGovernor { settings, last: None }
    }

    /// The settings.
    pub fn settings(&self) -> &PullSettings {
        &self.settings
    }

    /// The pull (N) for State `seq` at `time` (s), with the handle's speed `speed` along d
    /// (m/s, positive = opening) and whether the mechanism is at its end. A repeat of the
    /// last seq gets the same pull for the same inputs; an older seq (a hardware that
    /// started over) starts the governor anew.
    pub fn pull(&mut self, seq: u64, time: f64, direction: [f64; 3], speed: f64, at_end: bool) -> f64 {
        let s = self.settings;
        let (before, dt) = match self.last {
            Some(l) if l.seq == seq => (l.before, l.dt),
            Some(l) if l.seq < seq => {
                // A turned estimate keeps the old pull's component along the new direction: the
                // mechanism, which moves only along its true direction, feels no jump when the
                // estimate turns towards it (a wrong first guess needed a larger pull to move it).
                let along = (0..3).map(|k| l.direction[k] * direction[k]).sum::<f64>().clamp(0.0, 1.0);
                (l.after * along, if time.is_finite() { (time - l.time).clamp(0.0, MAX_STEP_S) } else { 0.0 })
            }
            _ => (s.holding_n, 0.0),
        };
        let speed = if speed.is_finite() { speed } else { 0.0 };
        let rate = if at_end {
            // Decay by a quarter of the rate while the handle stays; rise with its speed back.
            s.rate_n_per_s * ((-speed / (0.1 * s.speed_m_per_s)).clamp(0.0, 1.0) - 0.25)
        } else {
            s.rate_n_per_s * ((s.speed_m_per_s - speed) / s.speed_m_per_s).clamp(-1.0, 1.0)
        };
        // Moving, the pull may turn into a push that brakes a mechanism running ahead of
        // v_ref (a drawer sloping down); at the end it holds with at least `holding_n`.
        let least = if at_end { s.holding_n } else { -s.max_n };
        let after = (before + rate * dt).clamp(least, s.max_n);
        self.last = Some(Step { seq, time, direction, before, dt, after });
        after
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const X: [f64; 3] = [1.0, 0.0, 0.0];
    const S: PullSettings = PullSettings { max_n: 25.0, speed_m_per_s: 0.03, holding_n: 2.0, rate_n_per_s: 10.0 };
    const DT: f64 = 0.002;

    /// Runs the governor over `n` States of 2 ms from `seq0`, the handle at `speed`.
    fn run(g: &mut PullGovernor, seq0: u64, n: u64, speed: f64, at_end: bool) -> f64 {
        let mut f = f64::NAN;
        for k in seq0..seq0 + n {
            f = g.pull(k, k as f64 * DT, X, speed, at_end);
        }
        f
    }

    #[test]
    fn a_still_handle_gets_a_pull_rising_at_the_rate_up_to_the_magnitude() {
        let mut g = PullGovernor::new(S);
        assert_eq!(g.pull(0, 0.0, X, 0.0, false), S.holding_n, "it starts at holding_n");
        // 1 s standing still: +10 N.
        let f = run(&mut g, 1, 500, 0.0, false);
        assert!((f - (S.holding_n + 10.0)).abs() < 1e-9, "{f}");
        let f = run(&mut g, 501, 5000, 0.0, false);
        assert_eq!(f, S.max_n, "capped at the magnitude");
    }

    #[test]
    fn the_pull_settles_where_the_handle_opens_at_the_set_speed_and_brakes_a_runaway() {
        // A handle whose speed follows the pull through friction: v = (f − 6 N) / 100 N·s/m.
        let mut g = PullGovernor::new(S);
        let (mut f, mut v) = (S.holding_n, 0.0_f64);
        for k in 0..20_000u64 {
            f = g.pull(k, k as f64 * DT, X, v, false);
            let target = ((f - 6.0) / 100.0).max(0.0);
            v += (target - v) * 0.05; // a lag of 40 ms
        }
        assert!((v - S.speed_m_per_s).abs() < 1e-4, "settles at v_ref: {v}");
        assert!((f - 9.0).abs() < 0.01, "with the pull friction + 100·v_ref = 9 N: {f}");
        // A handle running ahead of v_ref by itself (a drawer sloping down) gets a push.
        let f = run(&mut g, 20_000, 2000, 3.0 * S.speed_m_per_s, false);
        assert_eq!(f, -S.max_n, "brakes with at most the magnitude");
    }

    #[test]
    fn the_pull_never_changes_faster_than_the_rate() {
        let mut g = PullGovernor::new(S);
        let mut last = g.pull(0, 0.0, X, 0.0, false);
        for k in 1..5000u64 {
            // Speeds and end flags all over the place.
            let speed = ((k * 7919) % 13) as f64 * 0.01 - 0.06;
            let f = g.pull(k, k as f64 * DT, X, speed, k % 700 > 500);
            assert!((f - last).abs() <= S.rate_n_per_s * DT + 1e-12, "step {} at {k}", f - last);
            assert!((-S.max_n..=S.max_n).contains(&f));
            last = f;
        }
    }

    #[test]
    fn at_the_end_the_pull_decays_to_holding_and_rises_when_the_handle_is_pushed_back() {
        let mut g = PullGovernor::new(S);
        let f = run(&mut g, 0, 1000, 0.0, false);
        assert!(f > 20.0);
        // At the end and still: −r/4 = 2.5 N/s down to holding_n.
        let f1 = run(&mut g, 1000, 500, 0.0, true);
        assert!((f - f1 - 2.5).abs() < 1e-9, "{f} → {f1}");
        assert_eq!(run(&mut g, 1500, 20_000, 0.0, true), S.holding_n);
        // Pushed back at v_ref/40 it holds; at v_ref/10 or faster it rises at ¾ r.
        assert!((run(&mut g, 21_500, 500, -S.speed_m_per_s / 40.0, true) - S.holding_n).abs() < 1e-9);
        let f2 = run(&mut g, 22_000, 500, -S.speed_m_per_s, true);
        assert!((f2 - (S.holding_n + 7.5)).abs() < 1e-9, "{f2}");
        // Moving on (the end cleared): governed again.
        let f3 = run(&mut g, 22_500, 100, 0.0, false);
        assert!(f3 > f2);
    }

    #[test]
    fn a_turned_estimate_keeps_the_pull_along_the_new_direction() {
        let mut g = PullGovernor::new(S);
        let f = run(&mut g, 0, 1000, 0.0, false);
        let d = [0.5, 3f64.sqrt() / 2.0, 0.0]; // 60° from X
        let turned = g.pull(1000, 1000.0 * DT, d, 0.0, false);
        assert!((turned - (f * 0.5 + S.rate_n_per_s * DT)).abs() < 1e-9, "{f} → {turned}");
        // Reversed: nothing of the old pull is along it.
        let reversed = g.pull(1001, 1001.0 * DT, [-0.5, -(3f64.sqrt()) / 2.0, 0.0], 0.0, false);
        assert!((reversed - S.rate_n_per_s * DT).abs() < 1e-9, "{reversed}");
    }

    #[test]
    fn a_repeated_state_gets_the_same_pull_and_an_older_one_starts_over() {
        let mut g = PullGovernor::new(S);
        run(&mut g, 0, 100, 0.0, false);
        let f = g.pull(100, 100.0 * DT, X, 0.01, false);
        for _ in 0..5 {
            assert_eq!(g.pull(100, 100.0 * DT, X, 0.01, false).to_bits(), f.to_bits(), "a lockstep repeat");
        }
        assert_eq!(g.pull(101, 101.0 * DT, X, 0.01, false), f + S.rate_n_per_s * DT * (0.02 / 0.03), "then on as if the repeats never came");
        assert_eq!(g.pull(3, 3.0 * DT, X, 0.0, false), S.holding_n, "a hardware that started over");
        // A gap in the States counts as at most 50 ms; a NaN time or speed moves nothing.
        let g0 = g.pull(4, 4.0 * DT, X, 0.0, false);
        assert!((g.pull(5, 100.0, X, 0.0, false) - g0 - S.rate_n_per_s * MAX_STEP_S).abs() < 1e-9);
        let g1 = g.pull(6, f64::NAN, X, f64::NAN, false);
        assert!(g1.is_finite());
    }
}
