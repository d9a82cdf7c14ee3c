//! One test per acceptance rule of the combiner machine (docs/ARCHITECTURE.md §7): what a
//! contribution must be to take part, whatever a packet claims. Expected values are written
//! out, not computed with the machine's own code.

use strata_combiner::{Combiner, Config};
use strata_core::{JointLimits, RobotModel};
use strata_robots::{KUKA_LWR4_TOOL, KUKA_LWR4_URDF};
use strata_schemas::{Contribution, Matrix, Pose, State};

const DT: f64 = 0.002;
const Q: [f64; 7] = [0.1, 0.5, 0.0, -1.0, 0.0, 0.6, 0.0];

fn limits() -> Vec<JointLimits> {
    RobotModel::from_urdf_str(KUKA_LWR4_URDF, None, Some(KUKA_LWR4_TOOL)).unwrap().limits()
}

fn state(seq: u64) -> State {
    State {
        seq,
        time: seq as f64 * DT,
        command_seq: State::NO_COMMAND,
        q: Q.to_vec(),
        qdot: vec![0.0; 7],
        q_v: Q.to_vec(),
        tau_measured: vec![0.0; 7],
        wrench: [0.0; 6],
        tool_pose: Pose::IDENTITY,
        tool_pose_virtual: Pose::IDENTITY,
        jacobian: Matrix::zeros(6, 7),
        jacobian_virtual: Matrix::zeros(6, 7),
        flags: 0,
        sent_ns: 0,
    }
}

/// Joint 0 at `velocity` rad/s: A = e_0ᵀ, λ = velocity.
fn joint0(id: &str, seq: u64, velocity: f64) -> Contribution {
    let mut a = Matrix::zeros(1, 7);
    a.data[0] = 1.0;
    Contribution { task_id: id.into(), priority: 1, state_seq: seq, a, lambda: vec![velocity], error_norm: 0.0 }
}

/// A combiner whose task "t" is live at State 0..=9, answered as each State arrives.
fn running() -> Combiner {
    let mut c = Combiner::new(limits(), DT, Config { blend_s: 0.0, ..Config::default() });
    c.alive("t", true);
    for k in 0..10 {
        assert!(c.state_arrived(k).is_empty());
        c.contribution("t", Ok(joint0("t", k, 0.1))).unwrap();
        assert_eq!(c.cycle(&state(k)).unwrap().live, ["t"]);
    }
    c
}

fn category(c: &mut Combiner, id: &str, contribution: Contribution) -> &'static str {
    c.contribution(id, Ok(contribution)).expect_err("refused").category
}

#[test]
fn a_contribution_far_in_the_future_is_refused_and_locks_nobody_out() {
    let mut c = running();
    assert_eq!(category(&mut c, "t", joint0("t", 1 << 62, 5.0)), "future State");
    // The real task goes on, every cycle, with its own answers.
    for k in 10..20 {
        c.state_arrived(k);
        c.contribution("t", Ok(joint0("t", k, 0.1))).expect("not a duplicate of the future one");
        let out = c.cycle(&state(k)).unwrap();
        assert_eq!(out.live, ["t"]);
        assert!((out.command.qdot_v[0] - 0.1).abs() < 1e-12, "State {k}: {:?}", out.command.qdot_v);
    }
    // max_stall = 50 States ahead is the most a contribution may be held for.
    assert_eq!(category(&mut c, "t", joint0("t", 19 + 51, 5.0)), "future State");
    let status = c.status(0);
    assert_eq!(status.rejected_total, 2);
    assert!(status.rejected.iter().all(|r| r.reason.starts_with("future State")), "{:?}", status.rejected);
}

#[test]
fn a_task_without_a_liveliness_token_takes_no_part_and_leaves_no_ghost() {
    let mut c = running();
    // A stray publisher (a recording replayed onto the bus), with a future seq too.
    assert_eq!(category(&mut c, "ghost", joint0("ghost", 10, 1.0)), "no liveliness token");
    assert_eq!(category(&mut c, "ghost", joint0("ghost", 1 << 62, 1.0)), "no liveliness token");
    c.state_arrived(10);
    c.contribution("t", Ok(joint0("t", 10, 0.1))).unwrap();
    let out = c.cycle(&state(10)).unwrap();
    assert_eq!(out.live, ["t"]);
    assert!(c.waiting_for(11) == ["t"], "the ghost is not waited for: {:?}", c.waiting_for(11));
    // Once its token is withdrawn, a task's later contributions are refused the same way.
    c.alive("t", false);
    c.state_arrived(11);
    assert_eq!(category(&mut c, "t", joint0("t", 11, 0.1)), "no liveliness token");
    assert!(c.cycle(&state(11)).unwrap().live.is_empty());
}

#[test]
fn a_contribution_older_than_max_stall_is_refused_as_stale() {
    let mut c = running();
    for k in 10..70 {
        c.state_arrived(k);
    }
    // Newest State 69, max_stall 50: State 19 is the oldest still answerable.
    assert_eq!(category(&mut c, "t", joint0("t", 18, 0.1)), "stale");
    c.contribution("t", Ok(joint0("t", 19, 0.1))).expect("within max_stall");
}

#[test]
fn more_rows_than_the_limit_are_refused_and_the_payload_limit_follows_from_it() {
    let mut c = running();
    let n = 7;
    let rows = |m: usize| Contribution { a: Matrix::zeros(m as u32, 7), lambda: vec![0.0; m], ..joint0("t", 10, 0.0) };
    c.state_arrived(10);
    assert_eq!(category(&mut c, "t", rows(2 * n + 1)), "too many rows");
    c.contribution("t", Ok(rows(2 * n))).expect("2n rows are accepted");
    let config = Config::default();
    assert_eq!(config.rows_limit(7), 14);
    assert_eq!(Config { max_rows: 3, ..config }.rows_limit(7), 3);
    // 55 + L + 8·m·n + 8·m bytes: 14 rows of 7 for id "t".
    assert_eq!(config.payload_limit("t", 7), 55 + 1 + 8 * 14 * 7 + 8 * 14);
    assert_eq!(strata_schemas::encode(&rows(14)).len(), config.payload_limit("t", 7));
}

#[test]
fn a_contribution_that_overtakes_its_state_is_held_until_the_state_arrives() {
    let mut c = running();
    // The answer to State 10 arrives before State 10 does (another link was faster).
    c.contribution("t", Ok(joint0("t", 10, 0.2))).unwrap();
    assert!(!c.has_answered("t", 10), "held, not taken before its State");
    assert!(c.state_arrived(10).is_empty());
    assert!(c.has_answered("t", 10));
    let out = c.cycle(&state(10)).unwrap();
    assert!(!out.missed && (out.command.qdot_v[0] - 0.2).abs() < 1e-12, "{out:?}");
    // A second, different one held for the same State is a second publisher.
    c.contribution("t", Ok(joint0("t", 11, 0.2))).unwrap();
    assert_eq!(category(&mut c, "t", joint0("t", 11, 0.3)), "duplicate id");
}

#[test]
fn q_v_is_integrated_over_the_states_skipped_since_the_last_answer() {
    let mut c = running();
    let before = c.q_v().unwrap()[0];
    // States 10 and 11 were replaced before they were combined; State 12 is answered.
    for k in 10..=12 {
        c.state_arrived(k);
    }
    c.contribution("t", Ok(joint0("t", 12, 0.1))).unwrap();
    let out = c.cycle(&state(12)).unwrap();
    // Three ticks since State 9 was answered: 0.1 rad/s · 3 · 2 ms.
    assert!((out.command.q_v[0] - before - 0.1 * 3.0 * DT).abs() < 1e-15, "{} → {}", before, out.command.q_v[0]);
    assert!((out.command.qdot_v[0] - 0.1).abs() < 1e-12, "the velocity is the task's: {}", out.command.qdot_v[0]);
    // After the hardware held or limited its set point, q_v restarts from its q_v: that
    // is tick k − 1's set point, and the Command is applied at tick k + 1, two ticks on.
    for flag in [State::HOLD, State::COMMAND_REJECTED, State::SETPOINT_LIMITED] {
        let mut s = state(out.command.seq + 5);
        let seq = s.seq;
        s.flags = flag;
        s.q_v[0] = 0.3;
        c.state_arrived(seq);
        c.contribution("t", Ok(joint0("t", seq, 0.1))).unwrap();
        let next = c.cycle(&s).unwrap();
        assert!((next.command.q_v[0] - (0.3 + 2.0 * 0.1 * DT)).abs() < 1e-15, "flag {flag}: {}", next.command.q_v[0]);
    }
}

#[test]
fn a_resync_while_the_hardware_applies_our_commands_changes_nothing() {
    // A refusal of someone else's Command flags every State while ours are applied as they
    // are: State k carries our Command k − 2's q_v. Resyncing from it two ticks on gives the
    // Command that integrating our own would, so the motion neither stalls nor rocks.
    let mut c = running();
    let mut sent: Vec<f64> = Vec::new();
    for k in 10..40u64 {
        let mut s = state(k);
        if k >= 20 {
            s.flags = State::COMMAND_REJECTED;
            s.q_v[0] = sent[(k - 2 - 10) as usize];
        }
        c.state_arrived(k);
        c.contribution("t", Ok(joint0("t", k, 0.1))).unwrap();
        sent.push(c.cycle(&s).unwrap().command.q_v[0]);
    }
    for w in sent.windows(2) {
        assert!((w[1] - w[0] - 0.1 * DT).abs() < 1e-12, "every Command one tick of 0.1 rad/s on: {} → {}", w[0], w[1]);
    }
}

#[test]
fn a_task_that_leaves_late_and_comes_back_within_the_blend_only_dips() {
    // "a" (priority 1) wants joint 0 at +0.1 rad/s, "b" (priority 2) at −0.1: with both
    // live q̇_0 = 0.1, without "a" −0.1. "a" stalls for 12 cycles (max_age 2: out after 3),
    // then answers again. Its set was all of the blend when it left and returns to that
    // weight: the set without it never weighs more than s(10 / 150) ≈ 1.3 % (it is out of
    // the live set for 10 cycles).
    let mut c = Combiner::new(limits(), DT, Config { max_age: 2, blend_s: 0.3, ..Config::default() });
    c.alive("a", true);
    c.alive("b", true);
    let with_priority = |id: &str, seq: u64, priority: u32, v: f64| Contribution { priority, ..joint0(id, seq, v) };
    let mut lowest = f64::INFINITY;
    let mut left_and_joined = (false, false);
    for k in 0..600 {
        c.state_arrived(k);
        if !(300..312).contains(&k) {
            c.contribution("a", Ok(with_priority("a", k, 1, 0.1))).unwrap();
        }
        c.contribution("b", Ok(with_priority("b", k, 2, -0.1))).unwrap();
        let out = c.cycle(&state(k)).unwrap();
        left_and_joined.0 |= out.left == ["a"];
        left_and_joined.1 |= out.joined == ["a"] && k > 300;
        if k > 10 {
            lowest = lowest.min(out.command.qdot_v[0]);
        }
    }
    assert_eq!(left_and_joined, (true, true), "a left and came back");
    // Out from State 302 (3 behind b) to 312: s(10/150) = 0.0128.
    assert!(
        lowest > 0.1 - 0.2 * 0.013,
        "q̇_0 dipped to {lowest} (a fresh blend back from zero, as before, would dip to 0.04: the set without it peaks at 30 %)"
    );
    assert!(lowest < 0.1 - 1e-6, "a dip there is: {lowest}");
}
