//! The bound on the energy of the controller's spring, E = ½ (q_v − q)ᵀ K (q_v − q), fed by
//! hand: the cap itself, its effect on the applied set point tick by tick, its flags, and
//! how it combines with the velocity and acceleration bounds and with a combiner that
//! continues from State.q_v. Expected values are written out, not computed by the
//! machine's own code.

use strata_core::JointLimits;
use strata_hardware::{check_max_spring_energy, spring_energy, HardwareRules, RulesConfig, SpringEnergyBound, Verdict};
use strata_schemas::{Command, State};

const Q0: [f64; 3] = [0.1, -0.2, 0.3];
const K: [f64; 3] = [100.0, 200.0, 400.0];
const DT: f64 = 0.002;

/// Rules with wide position limits, `max_step_rad` = 0.02 and the given set point bounds,
/// following "main".
fn rules(max_qdot_v: f64, max_qddot_v: f64, bound: Option<f64>) -> HardwareRules {
    let limit = JointLimits { lower: -3.0, upper: 3.0, velocity: 1.0, effort: 10.0 };
    let config = RulesConfig {
        limits: vec![limit; 3],
        watchdog: 5,
        max_step_rad: 0.02,
        lockstep: true,
        max_lag: 2,
        max_qdot_v: vec![max_qdot_v; 3],
        max_qddot_v: vec![max_qddot_v; 3],
        period: DT,
    };
    let mut r = HardwareRules::new(config, &Q0);
    if let Some(e) = bound {
        r = r.with_energy_bound(SpringEnergyBound::new(K.to_vec(), e).unwrap());
    }
    r.combiner_alive("main", true);
    r
}

fn cmd(seq: u64, q_v: &[f64], qdot_v: &[f64]) -> Command {
    Command { seq, q_v: q_v.to_vec(), qdot_v: qdot_v.to_vec(), combiner_id: "main".into() }
}

fn energy(q_v: &[f64], q: &[f64]) -> f64 {
    // ½ Σ K_i (q_v,i − q_i)², written out.
    0.5 * (100.0 * (q_v[0] - q[0]).powi(2) + 200.0 * (q_v[1] - q[1]).powi(2) + 400.0 * (q_v[2] - q[2]).powi(2))
}

#[test]
fn the_energy_by_hand() {
    // ½ (100·0.1² + 200·0 + 400·0.05²) = ½ (1 + 1) = 1 J.
    assert!((spring_energy(&K, &[0.2, -0.2, 0.25], &Q0) - 1.0).abs() < 1e-14);
    let b = SpringEnergyBound::new(K.to_vec(), 0.5).unwrap();
    assert!((b.energy(&[0.2, -0.2, 0.25], &Q0) - 1.0).abs() < 1e-14);
    assert_eq!(b.energy(&Q0, &Q0), 0.0);
}

#[test]
fn the_cap_pulls_q_v_towards_q_along_q_v_minus_q_to_e_max() {
    let b = SpringEnergyBound::new(K.to_vec(), 0.25).unwrap();
    // E = 1 J, four times the bound: (q_v − q) is halved.
    let mut q_v = [0.2, -0.2, 0.25];
    assert!(b.cap(&mut q_v, &Q0));
    let expected = [0.15, -0.2, 0.275];
    for j in 0..3 {
        assert!((q_v[j] - expected[j]).abs() < 1e-15, "joint {j}: {q_v:?}");
    }
    assert!((energy(&q_v, &Q0) - 0.25).abs() < 1e-12, "E = {}", energy(&q_v, &Q0));
    // At or below the bound: untouched, bit for bit.
    let mut at = q_v;
    assert!(!b.cap(&mut at, &Q0) || energy(&at, &Q0) <= 0.25 * (1.0 + 1e-12));
    let mut below = [0.12, -0.19, 0.3];
    let copy = below;
    assert!(!b.cap(&mut below, &Q0));
    assert_eq!(below, copy);
}

#[test]
fn a_bad_bound_is_refused_naming_its_value() {
    for bad in [-1.0, 0.0, f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
        let e = check_max_spring_energy(bad).unwrap_err();
        assert!(e.contains(&bad.to_string()), "{bad}: {e}");
        assert!(SpringEnergyBound::new(K.to_vec(), bad).is_err(), "{bad}");
    }
    assert!(SpringEnergyBound::new(vec![100.0, -1.0, 0.0], 1.0).unwrap_err().contains("entry 1"));
    assert!(SpringEnergyBound::new(vec![100.0, f64::NAN, 0.0], 1.0).is_err());
    check_max_spring_energy(1e-6).unwrap();
}

#[test]
#[should_panic(expected = "one entry per joint")]
fn the_bound_needs_a_stiffness_per_joint() {
    let r = rules(1.0, 100.0, None);
    let _ = r.with_energy_bound(SpringEnergyBound::new(vec![100.0; 2], 1.0).unwrap());
}

/// Below the bound the rules apply exactly what they apply without one, and flag nothing
/// more; a bound that never binds is the same as none, bit for bit, through the velocity
/// and acceleration bounds.
#[test]
fn below_the_bound_nothing_changes() {
    let mut plain = rules(1.0, 10.0, None);
    let mut bounded = rules(1.0, 10.0, Some(10.0));
    let q = [0.1, -0.2, 0.29];
    for seq in 0..300u64 {
        let (hp, hb) = (plain.state_header(&[false; 3], &q), bounded.state_header(&[false; 3], &q));
        assert_eq!(hp, hb, "tick {seq}");
        // A target the velocity and acceleration bounds reach only over many ticks.
        let target = [0.1 + 0.01 * (seq as f64 * 0.05).sin(), -0.2 + 0.015, 0.3 - 0.001 * seq as f64 / 300.0];
        let c = cmd(seq, &target, &[0.0; 3]);
        assert_eq!(plain.command(Ok(c.clone())), bounded.command(Ok(c)));
        let (p, b) = (plain.end_tick().q_v.to_vec(), bounded.end_tick().q_v.to_vec());
        assert_eq!(p, b, "tick {seq}");
        assert!(energy(&b, &q) < 10.0);
    }
    assert!(plain.limited_total() > 0, "the velocity bounds did bind");
    assert_eq!(plain.limited_total(), bounded.limited_total());
    assert_eq!(bounded.energy_limited_total(), 0);
}

/// The tool is blocked (q stays at Q0) while the Commands move q_v away at 0.05 rad/s on
/// every joint: once E would pass E_max the set point stays on E = E_max, in the direction
/// the Commands ask, and exactly those ticks flag the next State ENERGY_LIMITED and
/// SETPOINT_LIMITED.
#[test]
fn e_never_exceeds_the_bound_after_a_tick_and_the_flag_says_exactly_when_it_bound() {
    let e_max = 0.05;
    let mut r = rules(1.0, 100.0, Some(e_max));
    let q = Q0;
    let v = 0.05;
    let mut expect_flag = false;
    let mut bound_ticks = 0;
    for seq in 0..300u64 {
        let h = r.state_header(&[false; 3], &q);
        assert_eq!(h.flags & State::ENERGY_LIMITED != 0, expect_flag, "tick {seq}: flags {:#b}", h.flags);
        assert_eq!(h.flags & State::SETPOINT_LIMITED != 0, expect_flag, "tick {seq}: ENERGY_LIMITED comes with SETPOINT_LIMITED");
        // The Command the combiner would send with no bound: the straight line from Q0.
        let t = (seq + 1) as f64 * DT;
        let target: Vec<f64> = Q0.iter().map(|q| q + v * t).collect();
        assert_eq!(r.command(Ok(cmd(seq, &target, &[v; 3]))), Verdict::Accepted { seq });
        let applied = r.end_tick().q_v.to_vec();
        let e = energy(&applied, &q);
        assert!(e <= e_max * (1.0 + 1e-12), "tick {seq}: E = {e} J above {e_max} J");
        // The direction of the pull is the Command's: (applied − q) = s (target − q), 0 < s ≤ 1.
        let s = (applied[0] - q[0]) / (target[0] - q[0]);
        assert!(s > 0.0 && s <= 1.0, "tick {seq}: s = {s}");
        for j in 0..3 {
            assert!(((applied[j] - q[j]) - s * (target[j] - q[j])).abs() < 1e-15, "tick {seq} joint {j}");
        }
        // It binds exactly when the asked-for set point holds more than E_max.
        expect_flag = energy(&target, &q) > e_max;
        if expect_flag {
            bound_ticks += 1;
            assert!((e - e_max).abs() < 1e-12 * e_max, "tick {seq}: a bound set point sits on E_max: {e}");
        } else {
            assert_eq!(applied, target, "tick {seq}: below the bound the Command is applied as asked");
        }
    }
    // ½ (100 + 200 + 400) (0.05 t)² = 0.05 J at t = 0.239 s: ticks 119 to 299.
    assert_eq!(bound_ticks, 181, "ticks bound");
    assert_eq!(r.energy_limited_total(), bound_ticks);
    assert_eq!(r.limited_total(), bound_ticks, "no other bound bound");
    assert!((r.spring_energy().unwrap() - e_max).abs() < 1e-12 * e_max);
}

/// A combiner as strata-combiner's: it integrates q_v += Δt q̇_v and, after a State
/// flagged HOLD, COMMAND_REJECTED or SETPOINT_LIMITED, continues from State.q_v.
struct Combiner {
    q_v: Vec<f64>,
    resync: bool,
}

impl Combiner {
    fn answer(&mut self, seq: u64, flags: u32, state_q_v: &[f64], qdot_v: &[f64]) -> Command {
        if self.resync && flags & (State::HOLD | State::COMMAND_REJECTED | State::SETPOINT_LIMITED) != 0 {
            self.q_v = state_q_v.to_vec();
        }
        for (q, v) in self.q_v.iter_mut().zip(qdot_v) {
            *q += v * DT;
        }
        cmd(seq, &self.q_v, qdot_v)
    }
}

/// The blocked tool again, with the LWR's set point bounds (1.9 rad/s, 100 rad/s²) and a
/// combiner that asks 0.1 rad/s outwards, then slides along the bound, then the obstacle
/// goes and q follows. Per tick the set point moves within its velocity and acceleration
/// bounds (the bound engages and releases without a jump), E stays ≤ E_max, and the
/// combiner, continuing from State.q_v, does not wind up: every Command is accepted and
/// asks about one step of q̇_v beyond the applied set point at most.
#[test]
fn the_bound_keeps_the_set_point_within_its_velocity_and_acceleration_bounds_and_nothing_winds_up() {
    let (vmax, amax, e_max) = (1.9, 100.0, 0.02);
    let mut r = rules(vmax, amax, Some(e_max));
    let mut combiner = Combiner { q_v: Q0.to_vec(), resync: true };
    let mut q = Q0.to_vec();
    let mut previous = Q0.to_vec();
    let mut velocity = [0.0; 3];
    let mut state_q_v = Q0.to_vec();
    let mut bound_ticks = [0u64; 3];
    for seq in 0..1500u64 {
        let phase = match seq {
            0..500 => 0,    // outwards, blocked
            500..1000 => 1, // sideways along the bound, blocked
            _ => 2,         // free: q follows q_v with a lag
        };
        let h = r.state_header(&[false; 3], &q);
        if h.flags & State::ENERGY_LIMITED != 0 {
            bound_ticks[phase] += 1;
        }
        let qdot_v = match phase {
            0 => [0.1, 0.1, 0.1],
            // Along the bound: (0, −1, 1)·K·(1, 1, 1) > 0, so every step leaves it.
            _ => [0.0, -0.1, 0.1],
        };
        let c = combiner.answer(h.seq, h.flags, &state_q_v, &qdot_v);
        let asked = c.q_v.clone();
        assert_eq!(r.command(Ok(c)), Verdict::Accepted { seq }, "tick {seq}: no refusal, no wind-up");
        let applied = r.end_tick().q_v.to_vec();
        for j in 0..3 {
            // At most about one step of q̇_v (the cap pulls back along (q_v − q), not per
            // joint): nothing accumulates.
            assert!((asked[j] - applied[j]).abs() <= 2.0 * 0.1 * DT, "tick {seq} joint {j}: the combiner ran {} rad ahead", asked[j] - applied[j]);
            let v = (applied[j] - previous[j]) / DT;
            assert!(v.abs() <= vmax + 1e-9, "tick {seq} joint {j}: {v} rad/s");
            let a = (v - velocity[j]) / DT;
            assert!(a.abs() <= amax * (1.0 + 1e-6), "tick {seq} joint {j}: {a} rad/s²");
            velocity[j] = v;
        }
        let e = energy(&applied, &q);
        assert!(e <= e_max * (1.0 + 1e-12), "tick {seq}: E = {e}");
        previous.clone_from(&applied);
        state_q_v.clone_from(&applied);
        if phase == 2 {
            // The controller pulls the free arm after its set point: q closes a tenth of
            // the gap per tick.
            for j in 0..3 {
                q[j] += 0.1 * (applied[j] - q[j]);
            }
        }
    }
    assert!(bound_ticks[0] > 100, "the bound engaged while pushing outwards: {bound_ticks:?}");
    assert!(bound_ticks[1] > 400, "and held while sliding along it: {bound_ticks:?}");
    assert!(bound_ticks[2] < 20, "and released once the arm followed: {bound_ticks:?}");
    assert_eq!(r.refused_total(), 0);
}

/// Without the resync on SETPOINT_LIMITED a combiner would integrate its own q_v past the
/// bound until the hardware refused its steps: the flag is what keeps it in step.
#[test]
fn a_combiner_that_ignored_the_flag_would_wind_up() {
    let mut r = rules(1.9, 100.0, Some(0.02));
    let mut combiner = Combiner { q_v: Q0.to_vec(), resync: false };
    let mut state_q_v = Q0.to_vec();
    let mut refused = 0;
    for _ in 0..1000 {
        let h = r.state_header(&[false; 3], &Q0);
        let c = combiner.answer(h.seq, h.flags, &state_q_v, &[0.1; 3]);
        if matches!(r.command(Ok(c)), Verdict::Refused { .. }) {
            refused += 1;
        }
        state_q_v = r.end_tick().q_v.to_vec();
    }
    assert!(refused > 0, "its q_v ran more than max_step_rad ahead of the bounded set point");
}

/// A set point at rest (no Command: the watchdog holds it) while the arm is pushed away
/// from it: the bound pulls the set point after the arm (flagged), so the spring never
/// holds more than E_max.
#[test]
fn the_bound_also_applies_without_a_command_and_when_q_moves_away() {
    let e_max = 0.01;
    let mut r = rules(1.9, 100.0, Some(e_max));
    r.state_header(&[false; 3], &Q0);
    assert!(r.command(Ok(cmd(0, &Q0, &[0.0; 3]))) == Verdict::Accepted { seq: 0 });
    r.end_tick();
    let mut q = Q0.to_vec();
    let mut flagged = 0;
    for tick in 1..200 {
        // Pushed along joint 1 at 0.2 rad/s; no Commands come.
        q[1] -= 0.2 * DT;
        let h = r.state_header(&[false; 3], &q);
        if h.flags & State::ENERGY_LIMITED != 0 {
            assert_ne!(h.flags & State::SETPOINT_LIMITED, 0);
            flagged += 1;
        }
        let applied = r.end_tick().q_v.to_vec();
        let e = energy(&applied, &q);
        assert!(e <= e_max * (1.0 + 1e-12), "tick {tick}: E = {e}");
    }
    // ½·200·Δ² = 0.01 J at Δ = 0.01 rad, reached after 25 ticks; bound from then on.
    assert!((170..=176).contains(&flagged), "{flagged}");
    assert!(r.holding());
}

/// A set point arriving at the bound faster than the acceleration bound can stop it in a
/// tick (0.5 rad/s against 10 rad/s²): the velocity and acceleration bounds alone would
/// carry it past E_max; the energy bound pulls it back onto E = E_max that tick, the
/// safety bound winning over the acceleration bound (a jump towards q, never away).
#[test]
fn the_energy_bound_wins_over_the_acceleration_bound() {
    let e_max = 0.02;
    let mut r = rules(1.0, 10.0, Some(e_max));
    let mut previous = Q0.to_vec();
    let mut velocity = [0.0f64; 3];
    let mut over_acceleration = 0;
    for seq in 0..300u64 {
        r.state_header(&[false; 3], &Q0);
        // The Command asks the set point to move at 0.5 rad/s (reached at 10 rad/s² after
        // 50 ticks), always one step ahead of what was applied.
        let target: Vec<f64> = r.applied().iter().map(|q| q + 0.5 * DT).collect();
        assert_eq!(r.command(Ok(cmd(seq, &target, &[0.5; 3]))), Verdict::Accepted { seq });
        let applied = r.end_tick().q_v.to_vec();
        let e = energy(&applied, &Q0);
        assert!(e <= e_max * (1.0 + 1e-12), "tick {seq}: E = {e}");
        for j in 0..3 {
            let v = (applied[j] - previous[j]) / DT;
            assert!(v <= 1.0 + 1e-9, "tick {seq} joint {j}: {v} rad/s outwards");
            if ((v - velocity[j]) / DT).abs() > 10.0 * (1.0 + 1e-6) {
                over_acceleration += 1;
                assert!(v < velocity[j], "tick {seq} joint {j}: only a pull back towards q may exceed the acceleration bound");
            }
            velocity[j] = v;
        }
        previous = applied;
    }
    assert!(over_acceleration > 0, "the bound stopped the set point within one tick");
    assert!((energy(&previous, &Q0) - e_max).abs() < 1e-9, "it rests on the bound");
}
