//! The combiner state machine, driven by synthetic tasks on a kinematic robot (q = q_v).

mod common;

use common::{state, DT};
use strata_combiner::{Combiner, Config};
use strata_core::{JointLimits, Method, RobotModel};
use strata_robots::{KUKA_LWR4_TOOL, KUKA_LWR4_URDF};
use strata_schemas::{Contribution, Matrix, State};

fn limits() -> Vec<JointLimits> {
    RobotModel::from_urdf_str(KUKA_LWR4_URDF, None, Some(KUKA_LWR4_TOOL)).unwrap().limits()
}

/// A joint-position task on `joints`: A = S^T, λ = gain·S^T(target − q_v).
fn joint_task(id: &str, priority: u32, seq: u64, q_v: &[f64], joints: &[usize], target: &[f64], gain: f64) -> Contribution {
    let n = q_v.len();
    let mut a = Matrix::zeros(joints.len() as u32, n as u32);
    let mut lambda = Vec::new();
    for (r, &j) in joints.iter().enumerate() {
        a.data[r * n + j] = 1.0;
        lambda.push(gain * (target[j] - q_v[j]));
    }
    let error_norm = lambda.iter().map(|v| v * v).sum::<f64>().sqrt() / gain;
    Contribution { task_id: id.into(), priority, state_seq: seq, a, lambda, error_norm }
}

const ALL: [usize; 7] = [0, 1, 2, 3, 4, 5, 6];

fn start_q() -> Vec<f64> {
    vec![0.1, 0.5, 0.0, -1.0, 0.0, 0.6, 0.0]
}

#[test]
fn a_joint_position_task_drives_q_v_to_its_target_and_starts_from_q() {
    let mut c = Combiner::new(limits(), DT, Config::default());
    c.alive("joints", true);
    let mut q = start_q();
    let target = [0.3, 0.2, 0.1, -0.8, 0.2, 0.4, -0.1];
    for k in 0..3000 {
        c.contribution("joints", Ok(joint_task("joints", 1, k, &q, &ALL, &target, 2.0))).unwrap();
        let out = c.cycle(&state(k, &q)).unwrap();
        if k == 0 {
            assert_eq!(c.status(0).tasks.len(), 1);
        }
        assert_eq!(out.command.seq, k);
        q = out.command.q_v.clone();
    }
    for (a, b) in q.iter().zip(&target) {
        assert!((a - b).abs() < 1e-4, "{q:?}");
    }
    // With no task, q_v starts at q of the first State and stays.
    let mut idle = Combiner::new(limits(), DT, Config::default());
    let out = idle.cycle(&state(5, &start_q())).unwrap();
    assert_eq!(out.command.q_v, start_q());
    assert_eq!(out.command.qdot_v, vec![0.0; 7]);
}

#[test]
fn priority_one_holds_while_priority_two_acts_in_its_nullspace() {
    for method in [Method::Eq26, Method::Eq27] {
        let mut c = Combiner::new(limits(), DT, Config { method, ..Config::default() });
        c.alive("hold", true);
        c.alive("move", true);
        let mut q = start_q();
        let hold = start_q();
        let far = [1.0, 1.0, 1.0, -0.5, 1.0, 1.0, 1.0];
        for k in 0..2000 {
            c.contribution("hold", Ok(joint_task("hold", 1, k, &q, &[0, 3], &hold, 2.0))).unwrap();
            c.contribution("move", Ok(joint_task("move", 2, k, &q, &ALL, &far, 2.0))).unwrap();
            q = c.cycle(&state(k, &q)).unwrap().command.q_v;
            assert!((q[0] - hold[0]).abs() < 1e-12 && (q[3] - hold[3]).abs() < 1e-12, "{method:?} k={k}: {q:?}");
        }
        for j in [1, 2, 4, 5, 6] {
            assert!((q[j] - far[j]).abs() < 1e-3, "{method:?}: joint {j} at {}", q[j]);
        }
    }
}

#[test]
fn malformed_inconsistent_and_duplicate_inputs_are_refused_and_counted() {
    let mut c = Combiner::new(limits(), DT, Config::default());
    c.alive("t", true);
    let q = start_q();
    let good = joint_task("t", 1, 0, &q, &ALL, &[0.0; 7], 1.0);
    c.contribution("t", Ok(good.clone())).unwrap();
    let mut wrong_n = joint_task("t", 1, 1, &q[..6], &[0, 1], &[0.0; 6], 1.0);
    wrong_n.task_id = "t".into();
    let mut nan = good.clone();
    nan.state_seq = 1;
    nan.lambda[2] = f64::NAN;
    let mut zero = good.clone();
    zero.state_seq = 1;
    zero.priority = 0;
    let mut other_id = good.clone();
    other_id.task_id = "u".into();
    let mut huge = good.clone();
    huge.state_seq = 1;
    huge.lambda[0] = 1e200;
    let mut shape = good.clone();
    shape.state_seq = 1;
    shape.lambda.pop();
    let mut second = good.clone();
    second.lambda[0] += 0.5;
    // The same contribution again is a repeat (lockstep), not a duplicate.
    c.contribution("t", Ok(good.clone())).unwrap();
    let cases: Vec<(Result<Contribution, String>, &str)> = vec![
        (Err("payload of 4 bytes is too short".into()), "malformed"),
        (Ok(wrong_n), "wrong n"),
        (Ok(nan), "non-finite"),
        (Ok(zero), "priority 0"),
        (Ok(other_id), "inconsistent id"),
        (Ok(huge), "out of range"),
        (Ok(shape), "shape"),
        (Ok(second), "duplicate id"), // another publisher's contribution for State 0
    ];
    for (payload, category) in cases {
        let refusal = c.contribution("t", payload).unwrap_err();
        assert_eq!(refusal.category, category, "{refusal}");
        assert_eq!(refusal.task, "t");
    }
    // A second NaN counts in the same bucket.
    let mut nan = good.clone();
    nan.state_seq = 1;
    nan.a.data[0] = f64::INFINITY;
    assert_eq!(c.contribution("t", Ok(nan)).unwrap_err().detail, "a[0,0] is inf");
    let out = c.cycle(&state(0, &q)).unwrap();
    assert_eq!(out.live, vec!["t".to_string()]);
    let status = c.status(1);
    assert_eq!(status.rejected_total, 9);
    assert_eq!(status.rejected.len(), 8);
    let nonfinite = status.rejected.iter().find(|r| r.reason.starts_with("non-finite")).unwrap();
    assert_eq!((nonfinite.task_id.as_str(), nonfinite.count), ("t", 2));
    assert_eq!(nonfinite.reason, "non-finite: a[0,0] is inf");
    assert!(out.command.qdot_v.iter().all(|v| v.is_finite()));
    // A bad State is refused, the machine goes on.
    assert!(c.cycle(&state(1, &q[..6])).is_err());
    let mut bad = state(1, &q);
    bad.q[0] = f64::NAN;
    assert!(c.cycle(&bad).is_err());
    assert!(c.cycle(&state(1, &q)).is_ok());
}

/// A peer publishing junk under 1000 made-up ids, 20 rounds: the Status stays a few kB
/// (it grew to 96 kB before the counts were bounded), the counts add up, and a real task's
/// duplicate id, refused after the flood, is still reported under its own id.
#[test]
fn refusals_under_a_thousand_made_up_ids_keep_the_status_bounded() {
    let mut c = Combiner::new(limits(), DT, Config::default());
    c.alive("joints", true);
    let q = start_q();
    let good = joint_task("joints", 1, 0, &q, &ALL, &[0.0; 7], 1.0);
    c.contribution("joints", Ok(good.clone())).unwrap();
    for _ in 0..20 {
        for i in 0..1000 {
            assert!(c.contribution(&format!("ghost-{i}"), Err("payload of 4 bytes is too short".into())).is_err());
        }
    }
    let mut twin = good.clone();
    twin.lambda[0] += 0.5;
    assert_eq!(c.contribution("joints", Ok(twin)).unwrap_err().category, "duplicate id");
    c.cycle(&state(0, &q)).unwrap();
    let status = c.status(1);
    assert_eq!(status.rejected_total, 20_001);
    assert_eq!(status.rejected.iter().map(|r| r.count).sum::<u64>(), status.rejected_total);
    assert!(status.rejected.len() <= strata_combiner::refusals::MAX_TASK_IDS + 1, "{} entries", status.rejected.len());
    assert!(status
        .rejected
        .iter()
        .any(|r| r.task_id == "joints" && r.reason.starts_with("duplicate id") && r.count == 1));
    let others = status
        .rejected
        .iter()
        .find(|r| r.task_id == strata_combiner::refusals::OTHERS)
        .expect("the folded ids");
    assert!(others.reason.starts_with("malformed: 985 more task ids"), "{}", others.reason);
    let bytes = strata_schemas::encode(&status).len();
    assert!(bytes < 4_000, "Status of {bytes} bytes");
}

#[test]
fn a_hung_task_is_dropped_after_max_age_while_the_others_answer_and_taken_back() {
    let mut c = Combiner::new(limits(), DT, Config { max_age: 2, ..Config::default() });
    c.alive("t", true);
    c.alive("u", true);
    let q = start_q();
    for k in 0..10 {
        c.contribution("t", Ok(joint_task("t", 1, k, &q, &ALL, &[0.0; 7], 1.0))).unwrap();
        c.contribution("u", Ok(joint_task("u", 2, k, &q, &ALL, &[0.1; 7], 1.0))).unwrap();
        c.cycle(&state(k, &q)).unwrap();
    }
    // t hangs after State 9; u goes on answering (each State arrives before the answers).
    let answer_u = |c: &mut Combiner, k: u64| {
        assert!(c.state_arrived(k).is_empty());
        c.contribution("u", Ok(joint_task("u", 2, k, &q, &ALL, &[0.1; 7], 1.0))).unwrap()
    };
    answer_u(&mut c, 10);
    assert_eq!(c.waiting_for(10), vec!["t".to_string()]);
    let out = c.cycle(&state(10, &q)).unwrap();
    assert!(out.missed && out.live == ["t", "u"]);
    assert_eq!(c.waiting_for(11), ["u"], "a late task is not waited for");
    answer_u(&mut c, 11);
    assert!(!c.is_waiting(11), "the late t is not waited for and u has answered");
    assert_eq!(c.cycle(&state(11, &q)).unwrap().live, ["t", "u"]);
    answer_u(&mut c, 12);
    let out = c.cycle(&state(12, &q)).unwrap();
    assert!(out.live == ["u"] && out.left == ["t"], "3 cycles behind u: dropped; {out:?}");
    assert_eq!(c.status(0).tasks.len(), 1);
    // Back.
    c.contribution("t", Ok(joint_task("t", 1, 13, &q, &ALL, &[0.0; 7], 1.0))).unwrap();
    answer_u(&mut c, 13);
    let out = c.cycle(&state(13, &q)).unwrap();
    assert_eq!(out.joined, ["t"]);
    assert_eq!(c.waiting_for(14), ["t", "u"]);
    assert!(c.is_waiting(14));
}

/// A task on a slow path (another host, a delayed link) answers every State only after
/// the next two have arrived. After its first miss it is never waited for again — the
/// cycle does not wait out the deadline for it in vain — yet its contributions stay live;
/// once it answers the newest State again, it is waited for again.
#[test]
fn a_task_that_answers_older_states_is_not_waited_for_but_stays_live() {
    let mut c = Combiner::new(limits(), DT, Config::default());
    c.alive("fast", true);
    c.alive("slow", true);
    let q = start_q();
    let mut misses = 0;
    for k in 0..40u64 {
        assert!(c.state_arrived(k).is_empty());
        if k >= 2 {
            c.contribution("slow", Ok(joint_task("slow", 2, k - 2, &q, &ALL, &[0.1; 7], 1.0))).unwrap();
        }
        c.contribution("fast", Ok(joint_task("fast", 1, k, &q, &[0, 1, 2], &[0.0; 3], 1.0))).unwrap();
        let out = c.cycle(&state(k, &q)).unwrap();
        misses += out.missed as u32;
        if k >= 2 {
            assert_eq!(out.live, ["fast", "slow"], "State {k}: the slow task's answers are combined");
            assert!(!out.missed, "State {k}: the slow task was waited for again");
            assert_eq!(c.waiting_for(k + 1), ["fast"], "State {k}");
        }
    }
    assert!(misses <= 2, "{misses} misses: only the first States wait for the slow task");
    // It catches up: its answer to the newest State makes it awaited again.
    assert!(c.state_arrived(40).is_empty());
    c.contribution("slow", Ok(joint_task("slow", 2, 40, &q, &ALL, &[0.1; 7], 1.0))).unwrap();
    c.contribution("fast", Ok(joint_task("fast", 1, 40, &q, &[0, 1, 2], &[0.0; 3], 1.0))).unwrap();
    assert!(!c.cycle(&state(40, &q)).unwrap().missed);
    assert_eq!(c.waiting_for(41), ["fast", "slow"]);
}

/// `has_contributed` (what the first cycle waits for with `--expect`): a contribution for
/// the State or one at most `max_age` before it, from a task that holds its token.
#[test]
fn has_contributed_accepts_an_answer_up_to_max_age_old_from_a_live_task() {
    let mut c = Combiner::new(limits(), DT, Config { max_age: 5, ..Config::default() });
    c.alive("t", true);
    let q = start_q();
    assert!(!c.has_contributed("t", 0), "nothing yet");
    assert!(!c.has_contributed("nobody", 0));
    assert!(c.state_arrived(10).is_empty());
    c.contribution("t", Ok(joint_task("t", 1, 7, &q, &ALL, &[0.0; 7], 1.0))).unwrap();
    assert!(!c.has_answered("t", 10) && c.has_contributed("t", 10), "3 States old");
    assert!(c.has_contributed("t", 12) && !c.has_contributed("t", 13), "max_age = 5 States");
    c.alive("t", false);
    assert!(!c.has_contributed("t", 10), "its token is gone");
}

#[test]
fn a_stall_of_every_task_is_bridged_up_to_max_stall_without_a_blend() {
    let config = Config { max_age: 2, max_stall: 8, blend_s: 0.1, ..Config::default() };
    let mut c = Combiner::new(limits(), DT, config);
    c.alive("t", true);
    c.alive("u", true);
    let q = start_q();
    let answer = |c: &mut Combiner, k: u64| {
        c.contribution("t", Ok(joint_task("t", 1, k, &q, &[0, 1, 2], &[0.0; 3], 1.0))).unwrap();
        c.contribution("u", Ok(joint_task("u", 2, k, &q, &ALL, &[0.1; 7], 1.0))).unwrap();
    };
    for k in 0..100 {
        answer(&mut c, k);
        c.cycle(&state(k, &q)).unwrap();
    }
    // Nobody answers States 100..=107: the whole pipeline is late, up to 8 cycles.
    for k in 100..=107 {
        let out = c.cycle(&state(k, &q)).unwrap();
        assert_eq!(out.missed, k == 100, "State {k}: late tasks are not waited for again");
        assert_eq!(out.live, ["t", "u"], "State {k}: {} cycles behind, within max_stall", k - 99);
        assert!(out.left.is_empty() && out.phases == 1, "State {k}: no task left, no blend started: {out:?}");
    }
    // Answers resume: nothing joins, nothing blends.
    answer(&mut c, 108);
    let out = c.cycle(&state(108, &q)).unwrap();
    assert!(out.joined.is_empty() && out.left.is_empty() && out.phases == 1, "{out:?}");
}

#[test]
fn a_stall_longer_than_max_stall_drops_every_task_and_holds() {
    let config = Config { max_age: 2, max_stall: 8, ..Config::default() };
    let mut c = Combiner::new(limits(), DT, config);
    c.alive("t", true);
    let q = start_q();
    for k in 0..20 {
        c.contribution("t", Ok(joint_task("t", 1, k, &q, &ALL, &[0.5; 7], 1.0))).unwrap();
        c.cycle(&state(k, &q)).unwrap();
    }
    // The only task hangs after State 19 (as if the pipeline stalled).
    for k in 20..=27 {
        assert_eq!(c.cycle(&state(k, &q)).unwrap().live, ["t"], "State {k}: bridged");
    }
    let out = c.cycle(&state(28, &q)).unwrap();
    assert!(out.live.is_empty() && out.left == ["t"], "9 cycles behind the State: dropped; {out:?}");
}

#[test]
fn liveliness_loss_removes_at_once_and_ignores_contributions_in_flight() {
    let mut c = Combiner::new(limits(), DT, Config::default());
    let q = start_q();
    c.alive("t", true);
    assert_eq!(c.waiting_for(0), ["t"], "known from its token, awaited");
    for k in 0..5 {
        c.contribution("t", Ok(joint_task("t", 1, k, &q, &ALL, &[0.0; 7], 1.0))).unwrap();
        c.cycle(&state(k, &q)).unwrap();
    }
    c.alive("t", false);
    assert!(c.waiting_for(5).is_empty());
    c.contribution("t", Ok(joint_task("t", 1, 4, &q, &ALL, &[0.0; 7], 1.0))).unwrap();
    let out = c.cycle(&state(5, &q)).unwrap();
    assert!(out.live.is_empty() && out.left == ["t"]);
    // A restarted process with the same id.
    c.alive("t", true);
    c.contribution("t", Ok(joint_task("t", 1, 6, &q, &ALL, &[0.0; 7], 1.0))).unwrap();
    assert_eq!(c.cycle(&state(6, &q)).unwrap().live, ["t"]);
}

/// Largest cycle-to-cycle change of q̇_v within ±`window` cycles of an add (at 300) and
/// a remove (at 700) of a second task.
fn largest_step(blend_s: f64) -> (f64, f64) {
    let mut c = Combiner::new(limits(), DT, Config { blend_s, ..Config::default() });
    c.alive("a", true);
    c.alive("b", true);
    let mut q = start_q();
    let a_target = [0.3, 0.6, 0.1, -0.9, 0.1, 0.5, 0.1];
    let b_target = [-0.3, 0.2, 0.5, -1.4, -0.4, 0.9, -0.5];
    let mut prev: Option<Vec<f64>> = None;
    let (mut at_add, mut at_remove) = (0.0_f64, 0.0_f64);
    for k in 0..1100u64 {
        c.contribution("a", Ok(joint_task("a", 1, k, &q, &[0, 1, 2], &a_target, 1.0))).unwrap();
        if (300..700).contains(&k) {
            c.contribution("b", Ok(joint_task("b", 2, k, &q, &ALL, &b_target, 1.0))).unwrap();
        }
        if k == 700 {
            c.alive("b", false);
        }
        let out = c.cycle(&state(k, &q)).unwrap();
        if let Some(p) = &prev {
            let step = out.command.qdot_v.iter().zip(p).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
            if (250..650).contains(&k) {
                at_add = at_add.max(step);
            }
            if (650..1100).contains(&k) {
                at_remove = at_remove.max(step);
            }
        }
        prev = Some(out.command.qdot_v.clone());
        q = out.command.q_v;
    }
    (at_add, at_remove)
}

#[test]
fn blending_makes_the_largest_velocity_step_at_least_ten_times_smaller() {
    let (blend_add, blend_remove) = largest_step(0.3);
    let (jump_add, jump_remove) = largest_step(0.0);
    let (r_add, r_remove) = (jump_add / blend_add, jump_remove / blend_remove);
    println!("largest |Δq̇_v| per cycle: add {jump_add:.3e} → {blend_add:.3e} (×{r_add:.1}), remove {jump_remove:.3e} → {blend_remove:.3e} (×{r_remove:.1})");
    assert!(r_add >= 10.0 && r_remove >= 10.0, "add ×{r_add:.1}, remove ×{r_remove:.1}");
}

#[test]
#[allow(clippy::needless_range_loop)]
fn commands_stay_finite_and_within_the_limits() {
    let limits = limits();
    let mut c = Combiner::new(limits.clone(), DT, Config::default());
    c.alive("wild", true);
    let mut q = start_q();
    // A task asking for 1e6 rad/s beyond joint 2's limit.
    let target = [0.0, 1e6, 0.0, 0.0, 0.0, 0.0, 0.0];
    for k in 0..2000 {
        c.contribution("wild", Ok(joint_task("wild", 1, k, &q, &ALL, &target, 1.0))).unwrap();
        let out = c.cycle(&state(k, &q)).unwrap();
        for j in 0..7 {
            let (v, p) = (out.command.qdot_v[j], out.command.q_v[j]);
            assert!(v.is_finite() && v.abs() <= limits[j].velocity * (1.0 + 1e-12), "joint {j}: {v}");
            assert!(p >= limits[j].lower && p <= limits[j].upper, "joint {j}: {p}");
        }
        q = out.command.q_v;
    }
    assert!((q[1] - limits[1].upper).abs() < 1e-2, "parked at the limit: {}", q[1]);
}

#[test]
fn the_same_inputs_give_bit_identical_commands() {
    let run = || {
        let mut c = Combiner::new(limits(), DT, Config::default());
        c.alive("a", true);
        c.alive("b", true);
        let mut q = start_q();
        let mut out = Vec::new();
        for k in 0..600u64 {
            c.contribution("a", Ok(joint_task("a", 1, k, &q, &[0, 2], &[0.4; 7], 1.5))).unwrap();
            if k > 100 {
                c.contribution("b", Ok(joint_task("b", 2, k, &q, &ALL, &[-0.2; 7], 0.7))).unwrap();
            }
            let cmd = c.cycle(&state(k, &q)).unwrap().command;
            q = cmd.q_v.clone();
            out.push(cmd);
        }
        out
    };
    let (a, b) = (run(), run());
    let bits = |v: &Vec<strata_schemas::Command>| v.iter().flat_map(|c| c.q_v.iter().chain(&c.qdot_v).map(|x| x.to_bits())).collect::<Vec<_>>();
    assert_eq!(bits(&a), bits(&b));
}

#[test]
fn a_hardware_restart_starts_over_from_its_q() {
    let mut c = Combiner::new(limits(), DT, Config::default());
    c.alive("t", true);
    let q = start_q();
    for k in 0..50 {
        c.contribution("t", Ok(joint_task("t", 1, k, &q, &ALL, &[0.0; 7], 1.0))).unwrap();
        c.cycle(&state(k, &q)).unwrap();
    }
    // seq back to 0, somewhere else.
    let q2 = vec![0.2; 7];
    let out = c.cycle(&state(0, &q2)).unwrap();
    assert_eq!(out.command.q_v, q2, "q_v restarts from q");
    assert!(out.live.is_empty());
    c.contribution("t", Ok(joint_task("t", 1, 1, &q2, &ALL, &[0.0; 7], 1.0)))
        .expect("not a duplicate after the restart");
    assert_eq!(c.cycle(&state(1, &q2)).unwrap().live, ["t"]);
}

#[test]
fn after_a_hold_or_a_refusal_q_v_continues_from_what_the_hardware_applied() {
    // The hardware held at q_h (watchdog) while our q_v ran ahead: the next command must
    // start from q_h, within one step of it, or the hardware would refuse it.
    let mut c = Combiner::new(limits(), DT, Config::default());
    c.alive("joints", true);
    let q = start_q();
    let target = [0.3, 0.2, 0.1, -0.8, 0.2, 0.4, -0.1];
    let mut q_v = q.clone();
    for k in 0..200 {
        c.contribution("joints", Ok(joint_task("joints", 1, k, &q_v, &ALL, &target, 2.0))).unwrap();
        q_v = c.cycle(&state(k, &q)).unwrap().command.q_v;
    }
    assert!(q_v.iter().zip(&q).any(|(a, b)| (a - b).abs() > 0.1), "q_v ran ahead");
    for flag in [State::HOLD, State::COMMAND_REJECTED] {
        let mut held = state(200, &q);
        held.flags = flag;
        held.seq = if flag == State::HOLD { 200 } else { 201 };
        c.contribution("joints", Ok(joint_task("joints", 1, held.seq, &q, &ALL, &target, 2.0))).unwrap();
        let out = c.cycle(&held).unwrap();
        let step = out.command.q_v.iter().zip(&held.q_v).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        assert!(step < 0.01, "flag {flag}: the command is {step} rad from the applied q_v");
    }
}

#[test]
fn status_reports_each_tasks_rank_after_projection() {
    // A joint-torque task on joint 6 (one row, index 5) at priority 4 under a full-rank
    // priority-3 joint position task (7 rows): eq. 26 leaves it no direction (rank 0). At
    // priority 2, above that task, its one direction acts and the position task keeps 6.
    let target = [0.3, 0.2, 0.1, -0.8, 0.2, 0.4, -0.1];
    for (priority, torque_rank, position_rank) in [(4, 0, 7), (2, 1, 6)] {
        let mut c = Combiner::new(limits(), DT, Config::default());
        c.alive("joints", true);
        c.alive("joint6", true);
        c.alive("hold", true);
        c.alive("rest", true);
        let mut q = start_q();
        for k in 0..3 {
            c.contribution("joints", Ok(joint_task("joints", 3, k, &q, &ALL, &target, 2.0))).unwrap();
            c.contribution("joint6", Ok(joint_task("joint6", priority, k, &q, &[5], &target, 1.0))).unwrap();
            q = c.cycle(&state(k, &q)).unwrap().command.q_v;
        }
        let status = c.status(1);
        let rank = |id: &str| status.tasks.iter().find(|t| t.task_id == id).map(|t| (t.rows, t.projected_rank));
        assert_eq!(rank("joint6"), Some((1, torque_rank)), "joint-torque task at priority {priority}");
        assert_eq!(rank("joints"), Some((7, position_rank)), "joint position task, torque task at priority {priority}");
    }
    // Tasks on separate joints at one level each keep their own rank.
    let mut c = Combiner::new(limits(), DT, Config::default());
    c.alive("joints", true);
    c.alive("joint6", true);
    c.alive("hold", true);
    c.alive("rest", true);
    let q = start_q();
    c.contribution("hold", Ok(joint_task("hold", 1, 0, &q, &[0, 3], &target, 2.0))).unwrap();
    c.contribution("rest", Ok(joint_task("rest", 2, 0, &q, &[1, 2, 4, 5, 6], &target, 2.0))).unwrap();
    c.cycle(&state(0, &q)).unwrap();
    let ranks: Vec<(String, u32)> = c.status(0).tasks.iter().map(|t| (t.task_id.clone(), t.projected_rank)).collect();
    assert_eq!(ranks, vec![("hold".to_string(), 2), ("rest".to_string(), 5)]);
    // No task, no entry.
    assert!(Combiner::new(limits(), DT, Config::default()).status(0).tasks.is_empty());
}
