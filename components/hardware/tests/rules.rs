//! One test per rule of `HardwareRules`, fed by hand; the expected values are written out,
//! not computed by the machine's own code.

use strata_core::JointLimits;
use strata_hardware::{FollowEvent, HardwareRules, Refusal, RulesConfig, StateHeader, Verdict, WatchdogEvent};
use strata_schemas::{decode, encode, Command, Contribution, DecodeError, Matrix, State};

const Q0: [f64; 3] = [0.1, -0.2, 0.3];

/// Whether a refusal is the one a case expects.
type IsExpected = Box<dyn Fn(&Refusal) -> bool>;

fn config(lockstep: bool) -> RulesConfig {
    let limit = |lower, upper| JointLimits { lower, upper, velocity: 1.0, effort: 10.0 };
    RulesConfig {
        limits: vec![limit(-1.0, 1.0), limit(-0.5, 0.5), limit(-2.0, 2.0)],
        watchdog: 5,
        max_step_rad: 0.02,
        lockstep,
        max_lag: 2,
        max_qdot_v: vec![100.0; 3],
        max_qddot_v: vec![1e6; 3],
        period: 0.002,
    }
}

/// Rules following combiner "main".
fn rules(lockstep: bool) -> HardwareRules {
    let mut r = HardwareRules::new(config(lockstep), &Q0);
    assert_eq!(r.combiner_alive("main", true), Some(FollowEvent::Following("main".into())));
    r
}

fn cmd(seq: u64, q_v: [f64; 3]) -> Command {
    Command { seq, q_v: q_v.to_vec(), qdot_v: vec![0.0; 3], combiner_id: "main".into() }
}

/// Q0 moved by `d` on every joint.
fn near(d: f64) -> [f64; 3] {
    [0.1 + d, -0.2 + d, 0.3 + d]
}

/// The header of the next State at rest, well inside the limits.
fn header(r: &mut HardwareRules) -> StateHeader {
    r.state_header(&[false; 3], &[0.0; 3])
}

/// Ends a tick and returns (q_v to apply, watchdog event).
fn end(r: &mut HardwareRules) -> (Vec<f64>, Option<WatchdogEvent>) {
    let applied = r.end_tick();
    (applied.q_v.to_vec(), applied.watchdog)
}

#[test]
fn the_first_state_is_seq_0_with_no_command_and_no_flags() {
    let mut r = rules(true);
    assert_eq!(header(&mut r), StateHeader { seq: 0, command_seq: u64::MAX, flags: 0 });
    assert_eq!(r.applied(), &Q0);
}

#[test]
fn lockstep_applies_only_the_answer_to_the_published_state_and_ignores_older_ones() {
    let mut r = rules(true);
    header(&mut r);
    assert_eq!(r.command(Ok(cmd(0, near(0.01)))), Verdict::Accepted { seq: 0 });
    assert_eq!(end(&mut r), (near(0.01).to_vec(), None));
    // State 1: a late answer to State 0 is superseded silently, and does not end the wait.
    assert_eq!(header(&mut r), StateHeader { seq: 1, command_seq: 0, flags: 0 });
    let late = r.command(Ok(cmd(0, near(0.015))));
    assert_eq!(late, Verdict::Superseded { seq: 0 });
    assert_eq!(late.log_line(), None);
    assert!(!r.has_command(), "an older answer does not count as this tick's command");
    assert_eq!(r.refused_total(), 0);
    assert_eq!(r.command(Ok(cmd(1, near(0.02)))), Verdict::Accepted { seq: 1 });
    assert!(r.has_command());
    assert_eq!(end(&mut r).0, near(0.02).to_vec());
    assert_eq!(header(&mut r), StateHeader { seq: 2, command_seq: 1, flags: 0 }, "no COMMAND_REJECTED for a superseded one");
}

#[test]
fn realtime_applies_an_answer_at_most_max_lag_old_taken_at_the_time_it_is_applied() {
    let mut r = rules(false);
    header(&mut r);
    end(&mut r); // tick 0 without a command
    assert_eq!(header(&mut r).seq, 1);
    // An answer to State 0 arriving during tick 1 is one tick late: its q_v is carried on by
    // its own velocity over that tick (2 ms at 1 rad/s on joint 0).
    let late = Command { qdot_v: vec![1.0, 0.0, 0.0], ..cmd(0, near(0.005)) };
    assert_eq!(r.command(Ok(late)), Verdict::Accepted { seq: 0 });
    let (q_v, _) = end(&mut r);
    assert!((q_v[0] - (0.105 + 0.002)).abs() < 1e-15 && q_v[1..] == near(0.005)[1..], "{q_v:?}");
    assert_eq!(header(&mut r), StateHeader { seq: 2, command_seq: 0, flags: 0 });
    // Of two valid ones in a tick the later wins; each is checked against the q_v applied
    // in the tick, not against its predecessor.
    assert_eq!(r.command(Ok(cmd(1, near(0.01)))), Verdict::Accepted { seq: 1 });
    assert_eq!(r.command(Ok(cmd(2, near(0.012)))), Verdict::Accepted { seq: 2 });
    assert_eq!(end(&mut r).0, near(0.012).to_vec());
    assert_eq!(header(&mut r), StateHeader { seq: 3, command_seq: 2, flags: 0 });
}

#[test]
fn realtime_refuses_an_answer_older_than_max_lag_and_one_not_newer_than_the_last() {
    let mut r = rules(false);
    for _ in 0..5 {
        header(&mut r);
        end(&mut r);
    }
    assert_eq!(header(&mut r).seq, 5);
    // max_lag = 2: States 3, 4 and 5 may be answered during tick 5, State 2 may not.
    let stale = r.command(Ok(cmd(2, near(0.001))));
    assert_eq!(stale, Verdict::Refused { refusal: Refusal::Stale { seq: 2, newest: 5, max_lag: 2 }, total: 1 });
    assert_eq!(stale.log_line().unwrap(), "refused a command (seq 2 answers a State more than max_lag = 2 ticks before the newest (5)); 1 refused so far");
    assert_eq!(r.command(Ok(cmd(4, near(0.001)))), Verdict::Accepted { seq: 4 });
    // Out of order: an answer to State 3 after the one to State 4, or a second answer to 4.
    assert_eq!(r.command(Ok(cmd(3, near(0.002)))), Verdict::Refused { refusal: Refusal::OutOfOrder { seq: 3, last: 4 }, total: 2 });
    assert_eq!(r.command(Ok(cmd(4, near(0.002)))), Verdict::Refused { refusal: Refusal::OutOfOrder { seq: 4, last: 4 }, total: 3 });
    let (q_v, _) = end(&mut r);
    assert_eq!(q_v, near(0.001).to_vec(), "the accepted one, a tick late with zero velocity");
    assert_eq!(header(&mut r).flags, State::COMMAND_REJECTED);
    // A Command answering State 1, published long after, is never applied.
    assert!(matches!(r.command(Ok(cmd(1, near(0.0)))), Verdict::Refused { refusal: Refusal::Stale { seq: 1, .. }, .. }));
}

#[test]
fn the_hardware_follows_one_combiner_the_first_live_until_its_token_goes() {
    for lockstep in [true, false] {
        let mut r = HardwareRules::new(config(lockstep), &Q0);
        header(&mut r);
        // No combiner live: every Command is refused.
        let none = r.command(Ok(cmd(0, near(0.001))));
        assert_eq!(none, Verdict::Refused { refusal: Refusal::NotFollowed { combiner_id: "main".into(), following: None }, total: 1 });
        assert_eq!(none.log_line().unwrap(), "refused a command (from combiner 'main' while no combiner is live); 1 refused so far");
        assert_eq!(r.combiner_alive("a", true), Some(FollowEvent::Following("a".into())));
        assert_eq!(r.combiner_alive("b", true), None, "a second combiner is not followed while the first is live");
        assert_eq!(r.combiner_alive("b", true), None, "a repeated token changes nothing");
        let from_b = Command { combiner_id: "b".into(), ..cmd(0, near(0.001)) };
        let refused = r.command(Ok(from_b.clone()));
        assert_eq!(refused, Verdict::Refused { refusal: Refusal::NotFollowed { combiner_id: "b".into(), following: Some("a".into()) }, total: 2 });
        assert_eq!(refused.log_line().unwrap(), "refused a command (from combiner 'b', not from 'a', the one this hardware follows); 2 refused so far");
        assert_eq!(r.command(Ok(Command { combiner_id: "a".into(), ..cmd(0, near(0.001)) })), Verdict::Accepted { seq: 0 });
        end(&mut r);
        header(&mut r);
        // a's token goes: b, live since, is followed from now on.
        assert_eq!(r.combiner_alive("a", false), Some(FollowEvent::Following("b".into())));
        assert_eq!(r.command(Ok(Command { seq: 1, ..from_b.clone() })), Verdict::Accepted { seq: 1 });
        end(&mut r);
        header(&mut r);
        assert_eq!(r.combiner_alive("b", false), Some(FollowEvent::Lost("b".into())));
        assert_eq!(FollowEvent::Lost("b".into()).to_string(), "combiner 'b' is gone and no other is live: refusing every Command until one is");
        assert!(matches!(r.command(Ok(Command { seq: 2, ..from_b })), Verdict::Refused { refusal: Refusal::NotFollowed { following: None, .. }, .. }));
    }
}

/// Rules whose set point bounds bind: 1 rad/s and 10 rad/s² on every joint, 2 ms ticks
/// (so at most 2 mrad per tick, and the per-tick step changes by at most 0.04 mrad).
fn bounded(lockstep: bool) -> HardwareRules {
    let mut r = HardwareRules::new(RulesConfig { max_qdot_v: vec![1.0; 3], max_qddot_v: vec![10.0; 3], ..config(lockstep) }, &Q0);
    r.combiner_alive("main", true);
    r
}

#[test]
fn the_set_point_accelerates_and_moves_no_faster_than_its_bounds_and_says_so() {
    let mut r = bounded(true);
    let target = near(0.015);
    let mut previous = Q0.to_vec();
    let mut velocity = [0.0; 3];
    let mut limited_states = 0;
    for tick in 0..200 {
        let h = header(&mut r);
        if h.flags & State::SETPOINT_LIMITED != 0 {
            limited_states += 1;
        }
        assert_eq!(r.command(Ok(cmd(h.seq, target))), Verdict::Accepted { seq: h.seq }, "tick {tick}");
        let (q_v, _) = end(&mut r);
        for j in 0..3 {
            let v = (q_v[j] - previous[j]) / 0.002;
            assert!(v.abs() <= 1.0 + 1e-9, "tick {tick} joint {j}: {v} rad/s");
            assert!((v - velocity[j]).abs() / 0.002 <= 10.0 + 1e-6, "tick {tick} joint {j}: {} rad/s²", (v - velocity[j]) / 0.002);
            velocity[j] = v;
        }
        previous = q_v;
    }
    assert!(limited_states > 10, "the approach was limited for a while: {limited_states}");
    assert_eq!(r.limited_total(), limited_states, "every limited tick flagged the State after it");
    // 15 mrad at ≤ 10 rad/s² from rest takes ≥ 2·sqrt(0.015/10) ≈ 77 ms; after 400 ms it is there.
    assert!(previous.iter().zip(target).all(|(q, t)| (q - t).abs() < 1e-9), "reached {previous:?}");
    assert_eq!(header(&mut r).flags & State::SETPOINT_LIMITED, 0, "no flag once the target is reached");
}

#[test]
fn a_creeping_publisher_moves_the_set_point_no_faster_than_its_velocity_bound() {
    // The followed combiner itself gone wrong: every tick, q_v 10 mrad beyond the last
    // applied (each step passes max_step_rad = 20 mrad); realtime, several per tick.
    let mut r = bounded(false);
    let mut previous = Q0[0];
    for tick in 0..500 {
        let h = header(&mut r);
        for _ in 0..6 {
            let mut q_v = r.applied().to_vec();
            q_v[0] += 0.01;
            r.command(Ok(cmd(h.seq, [q_v[0], q_v[1], q_v[2]])));
        }
        let (q_v, _) = end(&mut r);
        assert!((q_v[0] - previous) / 0.002 <= 1.0 + 1e-9, "tick {tick}: {} rad/s", (q_v[0] - previous) / 0.002);
        previous = q_v[0];
    }
    // 1 s at ≤ 1 rad/s; a target 10 mrad ahead that claims to stand still is approached no
    // faster than it could be stopped at (√(2 · 10 · 0.01) ≈ 0.45 rad/s).
    let moved = previous - Q0[0];
    assert!(moved > 0.3 && moved <= 0.45, "moved {moved} rad");
}

#[test]
fn a_command_newer_than_the_state_is_refused_in_both_modes() {
    for lockstep in [true, false] {
        let mut r = rules(lockstep);
        header(&mut r);
        let verdict = r.command(Ok(cmd(1, near(0.01))));
        assert_eq!(verdict, Verdict::Refused { refusal: Refusal::WrongSeq { seq: 1, expected: 0 }, total: 1 });
        assert_eq!(verdict.log_line().unwrap(), "refused a command (seq 1 answers no State awaiting a command (expected 0)); 1 refused so far");
        assert!(!r.has_command());
        assert_eq!(end(&mut r).0, Q0.to_vec(), "lockstep {lockstep}: not applied");
        assert_eq!(header(&mut r).flags, State::COMMAND_REJECTED);
    }
}

#[test]
fn each_structural_refusal_is_counted_flags_the_next_state_and_changes_nothing_applied() {
    let mut nan = near(0.01);
    nan[1] = f64::NAN;
    let mut beyond = Q0;
    beyond[1] = 0.6; // joint 1's limits are ±0.5
    let mut jump = Q0;
    jump[2] += 0.03; // max_step_rad = 0.02
    let wrong_n = Command { seq: 0, q_v: vec![0.1, -0.2], qdot_v: vec![0.0; 2], combiner_id: "main".into() };
    let undecodable = decode::<Command>(&[0xde, 0xad]).unwrap_err();
    let contribution = Contribution { task_id: "pose".into(), priority: 1, state_seq: 0, a: Matrix::zeros(1, 3), lambda: vec![0.0], error_norm: 0.0 };
    let not_a_command = decode::<Command>(&encode(&contribution)).unwrap_err();
    let cases: Vec<(&str, Result<Command, DecodeError>, IsExpected)> = vec![
        ("wrong n", Ok(wrong_n), Box::new(|r| matches!(r, Refusal::Invalid(e) if e.contains("q_v")))),
        ("NaN", Ok(cmd(0, nan)), Box::new(|r| matches!(r, Refusal::Invalid(e) if e.contains("q_v")))),
        ("beyond limit", Ok(cmd(0, beyond)), Box::new(|r| *r == Refusal::BeyondLimit { joint: 1, value: 0.6 })),
        ("step too large", Ok(cmd(0, jump)), Box::new(|r| matches!(r, Refusal::StepTooLarge { joint: 2, step } if (step - 0.03).abs() < 1e-12))),
        ("undecodable", Err(undecodable.clone()), Box::new(move |r| *r == Refusal::Undecodable(undecodable.clone()))),
        ("another message", Err(not_a_command.clone()), Box::new(move |r| *r == Refusal::Undecodable(not_a_command.clone()))),
    ];
    for lockstep in [true, false] {
        let mut r = rules(lockstep);
        for (count, (what, payload, expected)) in cases.iter().enumerate() {
            assert_eq!(header(&mut r).flags & State::COMMAND_REJECTED, 0, "{what}: no flag before the refusal");
            let payload = payload.clone().map(|c| Command { seq: r.seq(), ..c });
            match r.command(payload) {
                Verdict::Refused { refusal, total } => {
                    assert!(expected(&refusal), "{what}: refused as {refusal:?}");
                    assert_eq!(total, count as u64 + 1, "{what}: counted");
                }
                other => panic!("{what}: {other:?}"),
            }
            assert!(!r.has_command(), "{what}: no command this tick");
            // Lockstep would wait here; a good answer ends the tick with its own q_v.
            assert_eq!(r.command(Ok(cmd(r.seq(), near(0.01)))), Verdict::Accepted { seq: r.seq() });
            assert_eq!(end(&mut r), (near(0.01).to_vec(), None), "{what}: the refused one changed what is applied");
            assert_eq!(header(&mut r).flags, State::COMMAND_REJECTED, "{what}: the next State says so");
            // Back to Q0 for the next case; the State after that has no flag.
            assert_eq!(r.command(Ok(cmd(r.seq(), Q0))), Verdict::Accepted { seq: r.seq() });
            assert_eq!(end(&mut r).0, Q0.to_vec());
        }
        assert_eq!(r.refused_total(), cases.len() as u64);
    }
}

#[test]
fn refusal_lines_keep_their_wording() {
    let lines = [
        (Refusal::BeyondLimit { joint: 1, value: 3.0 }, "q_v[1] = 3 is beyond the joint's position limits"),
        (Refusal::StepTooLarge { joint: 0, step: 0.5 }, "q_v[0] moves by 0.5000 rad in one tick, beyond max_step_rad"),
        (Refusal::WrongSeq { seq: 7, expected: 0 }, "seq 7 answers no State awaiting a command (expected 0)"),
    ];
    for (refusal, text) in lines {
        assert_eq!(refusal.to_string(), text);
    }
    let undecodable = decode::<Command>(&[0xde, 0xad]).unwrap_err();
    assert_eq!(Refusal::Undecodable(undecodable.clone()).to_string(), format!("payload does not decode: {undecodable}"));
}

#[test]
fn the_watchdog_holds_after_exactly_watchdog_plus_one_silent_ticks_and_resumes_on_the_next_valid_command() {
    let mut r = rules(false);
    // Two ticks to near(0.01), the second at rest: the set point then stays where it is.
    for _ in 0..2 {
        let seq = header(&mut r).seq;
        r.command(Ok(cmd(seq, near(0.01))));
        end(&mut r);
    }
    // Ticks 2..=6 end without a command: tolerated.
    for tick in 2..=6 {
        assert_eq!(header(&mut r).flags, 0, "tick {tick}: no HOLD yet");
        assert_eq!(end(&mut r), (near(0.01).to_vec(), None), "tick {tick}: the set point at rest stays");
    }
    // The sixth silent tick starts the hold, logged once.
    assert_eq!(header(&mut r).flags, 0);
    let (q_v, event) = end(&mut r);
    assert_eq!((q_v, event), (near(0.01).to_vec(), Some(WatchdogEvent::HoldStarted { watchdog: 5 })));
    assert_eq!(event.unwrap().to_string(), "no valid command for 5 ticks: holding q_v");
    assert!(r.holding());
    for tick in 0..20 {
        assert_eq!(header(&mut r).flags, State::HOLD, "held tick {tick}");
        assert_eq!(end(&mut r), (near(0.01).to_vec(), None), "held tick {tick}: q_v held, logged once");
    }
    // A refused command does not end the hold.
    assert_eq!(header(&mut r).flags, State::HOLD);
    assert!(matches!(r.command(Ok(cmd(r.seq(), near(0.05)))), Verdict::Refused { refusal: Refusal::StepTooLarge { .. }, .. }));
    assert_eq!(end(&mut r).1, None);
    assert_eq!(header(&mut r).flags, State::HOLD | State::COMMAND_REJECTED);
    // The next valid one resumes: 5 + 1 + 20 + 1 silent ticks.
    assert_eq!(r.command(Ok(cmd(r.seq(), near(0.02)))), Verdict::Accepted { seq: r.seq() });
    let (q_v, event) = end(&mut r);
    assert_eq!((q_v, event), (near(0.02).to_vec(), Some(WatchdogEvent::Resumed { silent_ticks: 27 })));
    assert_eq!(event.unwrap().to_string(), "commands are back after 27 ticks; resuming");
    assert_eq!(header(&mut r).flags, 0, "HOLD clears");
    // A short gap afterwards is no hold and logs nothing.
    end(&mut r);
    r.state_header(&[false; 3], &[0.0; 3]);
    r.command(Ok(cmd(r.seq(), near(0.02))));
    assert_eq!(end(&mut r).1, None);
}

#[test]
fn without_commands_the_set_point_coasts_while_tolerated_then_decelerates_to_rest() {
    // Moving at 0.5 rad/s on joint 0 (1 mrad per tick), then silence.
    let mut r = bounded(false);
    let mut q = Q0;
    for _ in 0..200 {
        let seq = header(&mut r).seq;
        q[0] += 0.001;
        r.command(Ok(Command { qdot_v: vec![0.5, 0.0, 0.0], ..cmd(seq, q) }));
        end(&mut r);
    }
    assert!((r.applied()[0] - q[0]).abs() < 1e-12, "moving at 0.5 rad/s, reached after the acceleration");
    let mut previous = r.applied()[0];
    // Five tolerated ticks: the set point goes on at 0.5 rad/s.
    for tick in 0..5 {
        header(&mut r);
        let (q_v, _) = end(&mut r);
        assert!(((q_v[0] - previous) / 0.002 - 0.5).abs() < 1e-9, "tick {tick}");
        previous = q_v[0];
    }
    // Then the hold: the velocity falls by 10 rad/s² · 2 ms = 0.02 rad/s per tick, to rest
    // after 25 ticks, and stays there.
    let mut speeds = Vec::new();
    for _ in 0..40 {
        header(&mut r);
        let (q_v, _) = end(&mut r);
        speeds.push((q_v[0] - previous) / 0.002);
        previous = q_v[0];
    }
    assert!(r.holding());
    for (i, pair) in speeds.windows(2).enumerate() {
        assert!(pair[1] <= pair[0] + 1e-12 && pair[0] - pair[1] <= 0.02 + 1e-9, "tick {i}: {pair:?}");
    }
    assert!((speeds[0] - 0.48).abs() < 1e-9, "{}", speeds[0]);
    assert!(speeds[24..].iter().all(|v| v.abs() < 1e-9), "at rest from the 25th held tick: {speeds:?}");
    assert_eq!(r.applied()[1..], Q0[1..], "the joints at rest stay");
}

#[test]
fn saturation_and_joint_limits_flag_the_state_they_describe() {
    let mut r = rules(true);
    assert_eq!(r.state_header(&[false, true, false], &[0.0; 3]).flags, State::TORQUE_SATURATED);
    // At a limit counts (≤ lower or ≥ upper); just inside does not.
    assert_eq!(r.state_header(&[false; 3], &[0.0, 0.5, 0.0]).flags, State::AT_JOINT_LIMIT);
    assert_eq!(r.state_header(&[false; 3], &[-1.0, 0.0, 0.0]).flags, State::AT_JOINT_LIMIT);
    assert_eq!(r.state_header(&[false; 3], &[0.0, 0.4999, 1.9999]).flags, 0);
    assert_eq!(r.state_header(&[true; 3], &[0.0, 0.0, 2.5]).flags, State::TORQUE_SATURATED | State::AT_JOINT_LIMIT);
}

#[test]
fn a_restart_at_the_measured_q_drops_the_pending_command_keeps_the_seq_and_flags_the_next_state() {
    let mut r = rules(false);
    header(&mut r);
    assert_eq!(r.command(Ok(cmd(0, near(0.01)))), Verdict::Accepted { seq: 0 });
    assert_eq!(end(&mut r).0, near(0.01).to_vec());
    header(&mut r);
    assert_eq!(r.command(Ok(cmd(1, near(0.02)))), Verdict::Accepted { seq: 1 });
    // The arm stopped at [0, 0, 0] (a reflex): the pending Command is dropped.
    r.restart_at(&[0.0; 3]);
    assert_eq!(r.applied(), &[0.0; 3]);
    assert!(!r.has_command());
    let h = header(&mut r);
    assert_eq!((h.seq, h.command_seq), (1, 1), "the seq and the last accepted Command go on");
    assert_ne!(h.flags & State::SETPOINT_LIMITED, 0, "the combiner must continue from State.q_v");
    // At rest: a tick without a Command carries nothing on.
    assert_eq!(end(&mut r).0, vec![0.0; 3]);
    // The next Command is checked against the new set point: one near the old set point
    // is a step too large…
    header(&mut r);
    assert!(matches!(r.command(Ok(cmd(2, near(0.02)))), Verdict::Refused { refusal: Refusal::StepTooLarge { .. }, .. }));
    // …and 0.015 rad from [0, 0, 0] is fine.
    assert_eq!(r.command(Ok(cmd(2, [0.015, 0.0, 0.0]))), Verdict::Accepted { seq: 2 });
}

#[test]
fn a_state_measured_under_an_earlier_set_point_carries_that_set_points_command_and_decision() {
    // Tick 0 accepts Command 0 with a refusal beside it; tick 1 sees no Command.
    let mut r = rules(false);
    let h0 = header(&mut r);
    assert!(matches!(r.command(Ok(cmd(5, near(0.01)))), Verdict::Refused { .. }));
    assert_eq!(r.command(Ok(cmd(0, near(0.01)))), Verdict::Accepted { seq: 0 });
    end(&mut r);
    // The header taken when Command 0's set point was applied (tick 1).
    let h1 = r.state_header(&[false; 3], &[0.0; 3]);
    assert_eq!(h1, StateHeader { seq: 1, command_seq: 0, flags: State::COMMAND_REJECTED });
    end(&mut r);
    // Tick 2 measures the motion under Command 0's set point, saturated and at a limit.
    let h2 = r.state_header(&[true, false, false], &[1.0, 0.0, 0.0]);
    assert_eq!(h2, StateHeader { seq: 2, command_seq: 0, flags: State::TORQUE_SATURATED | State::AT_JOINT_LIMIT });
    let published = h2.measured_under(h1);
    assert_eq!(
        published,
        StateHeader { seq: 2, command_seq: 0, flags: State::COMMAND_REJECTED | State::TORQUE_SATURATED | State::AT_JOINT_LIMIT },
        "State 2 is tick 2's measurement with the decision that set the set point it ran under"
    );
    // Tick 1's own State paired the motion under the initial set point with no Command.
    assert_eq!(h1.measured_under(h0), StateHeader { seq: 1, command_seq: u64::MAX, flags: 0 });
    // The measurement's flags are this tick's alone, never the earlier header's.
    let saturated_before = StateHeader { seq: 1, command_seq: 0, flags: State::TORQUE_SATURATED | State::AT_JOINT_LIMIT | State::HOLD };
    let calm_now = StateHeader { seq: 2, command_seq: 1, flags: 0 };
    assert_eq!(calm_now.measured_under(saturated_before), StateHeader { seq: 2, command_seq: 0, flags: State::HOLD });
}
