//! The combiner's error log (TaskErrors, docs/ARCHITECTURE.md §8): every contribution that
//! entered a cycle, once, in the order combined; nothing it refused or did not combine.
//! Expected values are written out.

mod common;

use common::DT;
use strata_combiner::{Combiner, Config};
use strata_core::{JointLimits, RobotModel};
use strata_robots::{KUKA_LWR4_TOOL, KUKA_LWR4_URDF};
use strata_schemas::{Contribution, Matrix, State, TaskError};

const Q: [f64; 7] = [0.1, 0.5, 0.0, -1.0, 0.0, 0.6, 0.0];

fn state(seq: u64) -> State {
    common::state(seq, &Q)
}

/// Joint `j` at rest, reporting `error_norm`.
fn joint(id: &str, priority: u32, j: usize, seq: u64, error_norm: f64) -> Contribution {
    let mut a = Matrix::zeros(1, 7);
    a.data[j] = 1.0;
    Contribution { task_id: id.into(), priority, state_seq: seq, a, lambda: vec![0.0], error_norm }
}

fn combiner() -> Combiner {
    let limits: Vec<JointLimits> = RobotModel::from_urdf_str(KUKA_LWR4_URDF, None, Some(KUKA_LWR4_TOOL)).unwrap().limits();
    let mut c = Combiner::new(limits, DT, Config { blend_s: 0.0, ..Config::default() }).with_id("left");
    c.alive("a", true);
    c.alive("b", true);
    c
}

/// State `seq` answered by a (priority 1, joint 0) and b (priority 2, joint 1) with these
/// error norms, and combined.
fn cycle_with_both(c: &mut Combiner, seq: u64, a_error: f64, b_error: f64) {
    c.state_arrived(seq);
    c.contribution("a", Ok(joint("a", 1, 0, seq, a_error))).unwrap();
    c.contribution("b", Ok(joint("b", 2, 1, seq, b_error))).unwrap();
    c.cycle(&state(seq)).unwrap();
}

fn entry(task: u32, priority: u32, state_seq: u64, error_norm: f64) -> TaskError {
    TaskError { task, priority, state_seq, error_norm }
}

#[test]
fn each_combined_contribution_is_logged_once_and_nothing_else() {
    let mut c = combiner();
    assert_eq!(c.take_task_errors(0), None, "nothing combined, nothing to send");
    for k in 0..2 {
        c.state_arrived(k);
        c.contribution("b", Ok(joint("b", 2, 1, k, 10.0 + k as f64))).unwrap();
        c.contribution("a", Ok(joint("a", 1, 0, k, 0.5 + k as f64))).unwrap();
        c.cycle(&state(k)).unwrap();
    }
    // State 2: b's contribution is refused (non-finite), a stranger without a token is
    // refused; b's State-1 answer stands in and is not logged again.
    c.state_arrived(2);
    c.contribution("a", Ok(joint("a", 1, 0, 2, 2.5))).unwrap();
    assert!(c.contribution("b", Ok(joint("b", 2, 1, 2, f64::NAN))).is_err());
    assert!(c.contribution("ghost", Ok(joint("ghost", 1, 2, 2, 7.0))).is_err());
    assert_eq!(c.cycle(&state(2)).unwrap().live, ["a", "b"]);
    assert_eq!(c.task_errors_waiting(), 5);

    let log = c.take_task_errors(7).expect("five entries");
    assert_eq!((log.seq, log.combiner_id.as_str()), (7, "left"));
    // Ids in the order first combined (the live set's order: a, then b), each once.
    assert_eq!(log.task_ids, ["a", "b"]);
    assert_eq!(log.entries, [entry(0, 1, 0, 0.5), entry(1, 2, 0, 10.0), entry(0, 1, 1, 1.5), entry(1, 2, 1, 11.0), entry(0, 1, 2, 2.5)]);
    assert!(log.check().is_ok());
    assert_eq!((c.take_task_errors(8), c.task_errors_waiting()), (None, 0), "the log starts afresh");

    // The next message has its own id table: b alone this time, at index 0.
    c.state_arrived(3);
    c.contribution("b", Ok(joint("b", 3, 1, 3, 13.0))).unwrap();
    c.cycle(&state(3)).unwrap();
    let next = c.take_task_errors(8).expect("b's entry");
    assert_eq!((next.task_ids, next.entries), (vec!["b".to_owned()], vec![entry(0, 3, 3, 13.0)]));
}

#[test]
fn a_task_that_leaves_and_comes_back_keeps_one_id_in_the_message() {
    let mut c = combiner();
    cycle_with_both(&mut c, 0, 1.0, 2.0);
    // a restarts (its entry in the machine is made afresh) within the same message.
    c.alive("a", false);
    c.alive("a", true);
    cycle_with_both(&mut c, 1, 3.0, 4.0);
    let log = c.take_task_errors(0).unwrap();
    assert_eq!(log.task_ids, ["a", "b"]);
    assert_eq!(log.entries, [entry(0, 1, 0, 1.0), entry(1, 2, 0, 2.0), entry(0, 1, 1, 3.0), entry(1, 2, 1, 4.0)]);
}

/// The hardware starting over (a lower State seq) forgets every contribution: the new
/// ones are logged again, under the same id of the message.
#[test]
fn after_the_hardware_starts_over_its_new_contributions_are_logged_again() {
    let mut c = combiner();
    for k in [5, 6] {
        cycle_with_both(&mut c, k, k as f64, 10.0 + k as f64);
    }
    // State 0 starts the machine over (nothing to log: every contribution forgotten).
    c.state_arrived(0);
    c.cycle(&state(0)).unwrap();
    cycle_with_both(&mut c, 1, 0.25, 0.5);
    let log = c.take_task_errors(0).unwrap();
    assert_eq!(log.task_ids, ["a", "b"]);
    assert_eq!(log.entries, [entry(0, 1, 5, 5.0), entry(1, 2, 5, 15.0), entry(0, 1, 6, 6.0), entry(1, 2, 6, 16.0), entry(0, 1, 1, 0.25), entry(1, 2, 1, 0.5)]);
}
