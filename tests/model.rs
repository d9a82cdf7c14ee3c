//! Waiting for the Model when more than the hardware answers on `strata/{robot}/model`: a
//! reply that does not decode (a broken or hostile peer, another build) is skipped and the
//! wait goes on, in-process (`strata_runtime::wait_for_model` over real zenoh sessions
//! through a `strata router` process) and end to end (`strata task` processes).

mod common;

use common::{Ev, Recorder, Set};
use std::collections::BTreeSet;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use strata_bus::{Bus, Service};
use strata_runtime::{wait_for_model, Exit};
use strata_schemas::{Command, Model, Pose};

const Q0: [f64; 7] = [0.0, 0.6, 0.0, -1.2, 0.0, 0.8, 0.0];

/// What "not a Model" decodes to: its first two bytes read as the schema version.
const TEXT_REASON: &str = "schema version 28526, expected 4";
/// A Command served on the Model's key.
const COMMAND_REASON: &str = "payload is a Command (2), expected a Model (7)";

fn model() -> Model {
    Model {
        robot: "lwr".into(),
        urdf: "<robot name='x'/>".into(),
        base_link: "lwr_base_link".into(),
        tool_link: "lwr_tool_link".into(),
        joint_names: vec!["j1".into()],
        base_pose: Pose::IDENTITY,
        stiffness: vec![400.0],
        damping: vec![20.0],
        rate_hz: 500.0,
    }
}

/// Serves "not a Model" (UTF-8 text) on the Model key; each reply waits `delay` first
/// while `slow` is set.
fn serve_text_garbage(bus: &Bus, slow: Arc<AtomicBool>, delay: Duration) -> Service {
    bus.serve_text(&bus.keys().model(), move |_| {
        if slow.load(Ordering::SeqCst) {
            std::thread::sleep(delay);
        }
        Ok("not a Model".into())
    })
    .unwrap()
}

/// Serves a well-formed message of the wrong kind (a Command) on the Model key.
fn serve_wrong_kind(bus: &Bus) -> Service {
    bus.serve::<Command, _>(&bus.keys().model(), || Command { seq: 1, q_v: vec![0.0], qdot_v: vec![0.0], combiner_id: "main".into() })
        .unwrap()
}

/// Queries until one query hears `want` replies (declarations take a moment to cross the
/// router); returns the reasons of those that do not decode, and the Models.
fn replies_once_all_are_heard(client: &Bus, want: usize) -> (BTreeSet<String>, Vec<Model>) {
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let replies: Vec<_> = client.query_all::<Model>(&client.keys().model(), Duration::from_secs(2)).unwrap().collect();
        if replies.len() >= want {
            let reasons = replies.iter().filter_map(|r| r.as_ref().err().map(|e| e.to_string())).collect();
            return (reasons, replies.into_iter().filter_map(Result::ok).collect());
        }
        assert!(Instant::now() < deadline, "never {want} replies to one query; the last had {}", replies.len());
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn garbage_model_replies_never_hide_the_real_one_whichever_comes_first() {
    let set = Set::start("model-garbage");
    let real = model();
    let slow_real = Arc::new(AtomicBool::new(false));
    let slow_garbage = Arc::new(AtomicBool::new(false));
    let hardware = set.client();
    let served = real.clone();
    let slow = slow_real.clone();
    let _real = hardware
        .serve::<Model, _>(&hardware.keys().model(), move || {
            if slow.load(Ordering::SeqCst) {
                std::thread::sleep(Duration::from_millis(150));
            }
            served.clone()
        })
        .unwrap();
    let hostile = set.client();
    let _text = serve_text_garbage(&hostile, slow_garbage.clone(), Duration::from_millis(150));
    let other_build = set.client();
    let _command = serve_wrong_kind(&other_build);
    let client = set.client();

    // One query hears all three: replies on one key are not consolidated into one.
    let (reasons, models) = replies_once_all_are_heard(&client, 3);
    assert_eq!(reasons, BTreeSet::from([TEXT_REASON.to_owned(), COMMAND_REASON.to_owned()]));
    assert_eq!(models, vec![real.clone()]);

    let stop = AtomicBool::new(false);
    // The Model after the garbage, before it, and at about the same time. zenoh's default
    // consolidation delivered only the last reply per key, so the garbage won whenever it
    // came last.
    for (real_late, garbage_late) in [(true, false), (false, true), (false, false)] {
        slow_real.store(real_late, Ordering::SeqCst);
        slow_garbage.store(garbage_late, Ordering::SeqCst);
        for _ in 0..3 {
            let what = format!(
                "Model {} the garbage",
                if real_late {
                    "after"
                } else if garbage_late {
                    "before"
                } else {
                    "with"
                }
            );
            assert_eq!(client.query::<Model>(&client.keys().model(), Duration::from_secs(2)).unwrap(), Some(Ok(real.clone())), "query, {what}");
            assert_eq!(wait_for_model(&client, 5.0, &stop), Ok(real.clone()), "wait_for_model, {what}");
        }
    }
}

#[test]
fn only_garbage_fails_after_the_whole_timeout_naming_the_reasons_and_a_late_model_is_taken() {
    let set = Set::start("model-only-garbage");
    let client = set.client();
    let stop = AtomicBool::new(false);
    // Nobody at all: the old message.
    let Err(Exit::Failure(none)) = wait_for_model(&client, 0.3, &stop) else { panic!("a Model from nowhere") };
    assert_eq!(none, "no Model on strata/lwr/model within 0.3 s (is the hardware node running?)");

    let hostile = set.client();
    let _text = serve_text_garbage(&hostile, Arc::new(AtomicBool::new(false)), Duration::ZERO);
    let other_build = set.client();
    let _command = serve_wrong_kind(&other_build);
    replies_once_all_are_heard(&client, 2);
    assert!(matches!(client.query::<Model>(&client.keys().model(), Duration::from_secs(2)).unwrap(), Some(Err(_))));

    let started = Instant::now();
    let Err(Exit::Failure(message)) = wait_for_model(&client, 1.5, &stop) else { panic!("garbage taken for a Model") };
    let waited = started.elapsed();
    assert!(waited >= Duration::from_millis(1500), "gave up after {waited:?}, before the timeout");
    assert!(message.starts_with("only undecodable replies on strata/lwr/model within 1.5 s ("), "{message}");
    assert!(message.contains("none a Model of schema version 4"), "{message}");
    assert!(message.contains(TEXT_REASON) && message.contains(COMMAND_REASON), "{message}");
    assert_eq!(message.matches(TEXT_REASON).count(), 1, "each reason once: {message}");

    // The hardware comes up while the garbage goes on: the wait takes its Model.
    let endpoint = set.endpoint.clone();
    let waiter = std::thread::spawn(move || {
        let client = Bus::open(&strata_bus::BusOptions::client("lwr", &endpoint)).unwrap();
        wait_for_model(&client, 30.0, &AtomicBool::new(false))
    });
    std::thread::sleep(Duration::from_secs(1));
    assert!(!waiter.is_finished(), "the wait ended on garbage alone");
    let hardware = set.client();
    let served = model();
    let _real = hardware.serve::<Model, _>(&hardware.keys().model(), move || served.clone()).unwrap();
    assert_eq!(waiter.join().unwrap(), Ok(model()));
}

fn task_file(set: &Set, id: &str, priority: u32) -> String {
    let base = Q0.iter().map(|x| format!("{x:?}")).collect::<Vec<_>>().join(", ");
    let text = format!("id = \"{id}\"\npriority = {priority}\ntype = \"joint_position\"\ngain = 1.0\n[desired]\nbase = [{base}]\n");
    set.file(&format!("{id}.toml"), &text)
}

fn wait_for_log(set: &mut Set, index: usize, text: &str, timeout: Duration) {
    let deadline = Instant::now() + timeout;
    while !set.proc(index).log_text().contains(text) {
        assert!(set.proc(index).running(), "{} exited", set.procs[index].name);
        assert!(Instant::now() < deadline, "{}: no {text:?} in its log within {timeout:?}", set.procs[index].name);
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Issue 12, item 4: with a broken peer serving the Model's key, 1–2 of 3 tasks exited at
/// start. Now every task skips the garbage (one log line per reason, however often it
/// answers), waits, and starts once the simulator serves the real Model.
#[test]
fn three_tasks_start_despite_a_garbage_model_queryable() {
    let mut set = Set::start("model-tasks");
    let observer = set.client();
    let rec = Recorder::new(&observer);
    let hostile = set.client();
    let _text = serve_text_garbage(&hostile, Arc::new(AtomicBool::new(false)), Duration::ZERO);
    let ids = ["first", "second", "third"];
    let mut tasks = Vec::new();
    for (i, id) in ids.iter().enumerate() {
        let file = task_file(&set, id, i as u32 + 1);
        tasks.push(set.spawn(&format!("task-{id}"), "task", &["--config", &file]));
    }
    let skipped = format!("skipped a Model reply on strata/lwr/model that does not decode: {TEXT_REASON}");
    for &t in &tasks {
        wait_for_log(&mut set, t, &skipped, Duration::from_secs(30));
    }
    // The garbage answers query after query in the meantime.
    std::thread::sleep(Duration::from_secs(1));
    set.sim(&Q0, &["--lockstep"]);
    rec.wait_alive(&ids, Duration::from_secs(30));
    let mut answered = BTreeSet::new();
    rec.until("a Contribution from every task", Duration::from_secs(30), |_, ev| {
        if let Ev::Contribution(id, _) = ev {
            answered.insert(id.clone());
        }
        (answered.len() == ids.len()).then_some(())
    });
    for &t in &tasks {
        assert!(set.proc(t).running(), "{} exited", set.procs[t].name);
        let log = set.proc(t).log_text();
        assert_eq!(log.matches(&skipped).count(), 1, "{}: the skipped reply logged once:\n{log}", set.procs[t].name);
    }
}

#[test]
fn a_task_that_hears_only_garbage_exits_saying_so() {
    let mut set = Set::start("model-task-garbage");
    let hostile = set.client();
    let _text = serve_text_garbage(&hostile, Arc::new(AtomicBool::new(false)), Duration::ZERO);
    let file = task_file(&set, "lonely", 1);
    let t = set.spawn("task-lonely", "task", &["--config", &file, "--model-timeout", "2"]);
    let started = Instant::now();
    let code = set.proc(t).wait_exit(Duration::from_secs(30));
    let log = set.proc(t).log_text();
    assert_eq!(code, Some(1), "{log}");
    assert!(started.elapsed() >= Duration::from_secs(2), "exited before the timeout:\n{log}");
    assert!(log.contains("only undecodable replies on strata/lwr/model within 2 s ("), "{log}");
    assert!(log.contains(TEXT_REASON), "{log}");
}
