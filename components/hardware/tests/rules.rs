//! One test per rule of `HardwareRules`, fed by hand; the expected values are written out,
//! not computed by the machine's own code.

use strata_core::JointLimits;
use strata_hardware::{HardwareRules, Refusal, RulesConfig, StateHeader, Verdict, WatchdogEvent};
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

fn rules(lockstep: bool) -> HardwareRules {
    HardwareRules::new(config(lockstep), &Q0)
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
fn realtime_applies_the_newest_valid_command_of_the_tick_whatever_state_it_answers() {
    let mut r = rules(false);
    header(&mut r);
    end(&mut r); // tick 0 without a command
    assert_eq!(header(&mut r).seq, 1);
    // An answer to State 0 arriving during tick 1 is valid in realtime.
    assert_eq!(r.command(Ok(cmd(0, near(0.005)))), Verdict::Accepted { seq: 0 });
    assert_eq!(r.command(Ok(cmd(1, near(0.01)))), Verdict::Accepted { seq: 1 });
    // The newest one wins, even when it answers an older State than the one before it.
    assert_eq!(r.command(Ok(cmd(0, near(0.015)))), Verdict::Accepted { seq: 0 });
    assert_eq!(end(&mut r), (near(0.015).to_vec(), None));
    assert_eq!(header(&mut r), StateHeader { seq: 2, command_seq: 0, flags: 0 });
    // Each is checked against the q_v applied in the tick, not against its predecessor.
    assert_eq!(r.command(Ok(cmd(2, near(0.03)))), Verdict::Accepted { seq: 2 });
    assert_eq!(r.command(Ok(cmd(2, near(0.0)))), Verdict::Accepted { seq: 2 });
    assert_eq!(end(&mut r).0, near(0.0).to_vec());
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
    header(&mut r);
    r.command(Ok(cmd(0, near(0.01))));
    end(&mut r);
    // Ticks 1..=5 end without a command: tolerated.
    for tick in 1..=5 {
        assert_eq!(header(&mut r).flags, 0, "tick {tick}: no HOLD yet");
        assert_eq!(end(&mut r), (near(0.01).to_vec(), None), "tick {tick}: the last q_v is applied");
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
fn saturation_and_joint_limits_flag_the_state_they_describe() {
    let mut r = rules(true);
    assert_eq!(r.state_header(&[false, true, false], &[0.0; 3]).flags, State::TORQUE_SATURATED);
    // At a limit counts (≤ lower or ≥ upper); just inside does not.
    assert_eq!(r.state_header(&[false; 3], &[0.0, 0.5, 0.0]).flags, State::AT_JOINT_LIMIT);
    assert_eq!(r.state_header(&[false; 3], &[-1.0, 0.0, 0.0]).flags, State::AT_JOINT_LIMIT);
    assert_eq!(r.state_header(&[false; 3], &[0.0, 0.4999, 1.9999]).flags, 0);
    assert_eq!(r.state_header(&[true; 3], &[0.0, 0.0, 2.5]).flags, State::TORQUE_SATURATED | State::AT_JOINT_LIMIT);
}
