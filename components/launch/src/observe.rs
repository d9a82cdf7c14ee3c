//! The launcher's one view of the set's bus: every sample is decoded once, as the message
//! its key carries, and handed to each collector that reads it (monitor, accuracy, series,
//! door/drawer tracker), its bytes to the recorder first.
//!
//! Recording, the launcher subscribes to `strata/{robot}/**` (the recording holds every
//! message). Not recording, it subscribes only to the keys the collectors read. The tasks'
//! errors come from the combiner's TaskErrors, a message per Status period, not from
//! every Contribution: a launcher subscribed to every Contribution is one more receiver of
//! every task's sample on the cycle's path. The one Contribution read is the reference pose
//! task's first (σ_init and t0 of the accuracy metrics): not recording, its key has a
//! subscription of its own, which the launcher drops once that Contribution is in.
//!
//! A Contribution or Constraint counts only when the id in it is its key's, as the
//! combiner and the tasks also require: a publisher cannot speak for another task or
//! estimator through its own key. A TaskErrors counts only when it is the set's combiner's
//! ([`SET_COMBINER`]) and its own check passes.
//!
//! Before, each collector subscribed to each key it reads (a State was decoded three or
//! four times, one zenoh callback apiece); the launcher's CPU did not change measurably
//! (README, cost per cycle), but there is one place that says what a key carries.

use crate::{accuracy::Accuracy, mechanism::Tracker, monitor::Monitor, series::RunSeries};
use std::sync::{Arc, Mutex};
use std::time::Instant;
use strata_bus::{Bus, BusError, Keys, Subscription};
use strata_schemas::{decode, Command, Constraint, Contribution, State, Status, TaskErrors, Truth};

/// The collectors while the run goes on, each behind its own lock: the launcher's loop
/// reads the monitor while samples arrive.
pub struct Collectors {
    pub monitor: Arc<Mutex<Monitor>>,
    pub accuracy: Arc<Mutex<Accuracy>>,
    pub series: Arc<Mutex<RunSeries>>,
    /// A door or drawer set's tracker (None for any other set).
    pub mechanism: Option<Arc<Mutex<Tracker>>>,
}

/// The message a sample's key says it carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Topic<'k> {
    State,
    Truth,
    Command,
    Status,
    TaskErrors,
    /// A task's Contribution: decoded for the reference pose task only (the combiner's
    /// TaskErrors give the errors).
    Contribution {
        task_id: &'k str,
    },
    Constraint {
        estimator_id: &'k str,
    },
    /// Any other key under the robot's prefix (a stray publisher's): recorded only.
    Other,
}

/// A sample decoded as its key's message.
#[derive(Debug, Clone, PartialEq)]
// One per sample, moved once into the collectors and never stored: boxing the State would
// only add an allocation.
#[allow(clippy::large_enum_variant)]
pub enum Observed {
    State(State),
    Truth(Truth),
    Command(Command),
    Status(Status),
    TaskErrors(TaskErrors),
    Contribution(Contribution),
    Constraint(Constraint),
}

impl Observed {
    /// `payload` as the message of `topic`; None when it is not one, names another id than
    /// its key does, is another combiner's or fails its check (TaskErrors), or is read by
    /// no collector (a Contribution of any task but `reference`).
    pub fn decode(topic: Topic<'_>, payload: &[u8], reference: Option<&str>) -> Option<Observed> {
        Some(match topic {
            Topic::State => Observed::State(decode(payload).ok()?),
            Topic::Truth => Observed::Truth(decode(payload).ok()?),
            Topic::Command => Observed::Command(decode(payload).ok()?),
            Topic::Status => Observed::Status(decode(payload).ok()?),
            Topic::TaskErrors => Observed::TaskErrors(decode::<TaskErrors>(payload).ok().filter(|t| t.combiner_id == SET_COMBINER && t.check().is_ok())?),
            Topic::Contribution { task_id } if reference == Some(task_id) => {
                Observed::Contribution(decode::<Contribution>(payload).ok().filter(|c| c.task_id == task_id)?)
            }
            Topic::Contribution { .. } => return None,
            Topic::Constraint { estimator_id } => Observed::Constraint(decode::<Constraint>(payload).ok().filter(|c| c.estimator_id == estimator_id)?),
            Topic::Other => return None,
        })
    }
}

/// The keys the collectors read, built once.
pub struct Routes {
    keys: Keys,
    state: String,
    truth: String,
    command: String,
    status: String,
    task_errors: String,
    constraint_prefix: String,
}

impl Routes {
    pub fn new(keys: &Keys) -> Routes {
        Routes {
            keys: keys.clone(),
            state: keys.state(),
            truth: keys.truth(),
            command: keys.command(),
            status: keys.status(),
            task_errors: keys.task_errors(),
            constraint_prefix: keys.constraint(""),
        }
    }

    /// What `key` carries.
    pub fn topic<'k>(&self, key: &'k str) -> Topic<'k> {
        if key == self.state {
            Topic::State
        } else if key == self.truth {
            Topic::Truth
        } else if key == self.command {
            Topic::Command
        } else if key == self.status {
            Topic::Status
        } else if key == self.task_errors {
            Topic::TaskErrors
        } else if let Some(task_id) = self.keys.task_id_of(key) {
            Topic::Contribution { task_id }
        } else if let Some(estimator_id) = key.strip_prefix(&self.constraint_prefix).filter(|id| !id.is_empty() && !id.contains('/')) {
            Topic::Constraint { estimator_id }
        } else {
            Topic::Other
        }
    }
}

impl Collectors {
    /// Hands one message to every collector that reads it, as it arrives.
    pub fn on_message(&self, message: Observed) {
        match message {
            Observed::State(s) => {
                self.monitor.lock().unwrap().on_state(&s);
                self.accuracy.lock().unwrap().on_state(&s);
                if let Some(m) = &self.mechanism {
                    m.lock().unwrap().on_state(&s);
                }
                self.series.lock().unwrap().on_state(s);
            }
            Observed::Truth(t) => {
                self.monitor.lock().unwrap().on_truth(&t);
                self.accuracy.lock().unwrap().on_truth(&t);
                self.series.lock().unwrap().on_truth(&t);
                if let Some(m) = &self.mechanism {
                    m.lock().unwrap().on_truth(&t);
                }
            }
            Observed::Command(c) => {
                // Only the Commands' arrival times are read (the monitor's "applying").
                self.monitor.lock().unwrap().on_command(Instant::now());
                self.accuracy.lock().unwrap().on_command(&c);
                self.series.lock().unwrap().on_command(&c);
            }
            Observed::Status(s) => self.monitor.lock().unwrap().on_status(s),
            Observed::TaskErrors(t) => {
                // The series takes what the monitor keeps: made-up ids stay bounded.
                let kept = self.monitor.lock().unwrap().on_task_errors(&t);
                self.series.lock().unwrap().on_task_errors(&kept);
            }
            Observed::Contribution(c) => self.accuracy.lock().unwrap().on_contribution(&c),
            Observed::Constraint(c) => {
                if let Some(m) = &self.mechanism {
                    m.lock().unwrap().on_constraint(&c);
                }
            }
        }
    }
}

/// The keys the collectors read, when nothing is recorded: the cycle's State and Command,
/// Truth, Status, TaskErrors and (a door or drawer set) the estimators' Constraints.
pub fn collected_keys(keys: &Keys, mechanism: bool) -> Vec<String> {
    let mut collected = vec![keys.state(), keys.truth(), keys.command(), keys.status(), keys.task_errors()];
    if mechanism {
        collected.push(keys.constraint("*"));
    }
    collected
}

/// The id of the combiner `strata run` starts (its default): the TaskErrors the
/// collectors read.
pub const SET_COMBINER: &str = strata_combiner::node::DEFAULT_ID;

/// The launcher's subscriptions while the set runs.
pub struct Subscriptions {
    _kept: Vec<Subscription>,
    /// The reference pose task's key, until its first Contribution is in (not recording).
    reference: Option<Subscription>,
}

impl Subscriptions {
    /// Drops the reference task's subscription once the accuracy metrics have what they
    /// need from it (called from the launcher's loop, not from a callback).
    pub fn drop_reference_when_started(&mut self, collectors: &Collectors) {
        if self.reference.is_some() && collectors.accuracy.lock().unwrap().awaits_reference().is_none() {
            self.reference = None;
        }
    }
}

/// The subscriptions: recording, one on `strata/{robot}/**`, every sample to the recorder
/// (its sink, which never blocks) and then, decoded, to the collectors (a collector that
/// fails cannot cost the recording a sample); not recording, one per
/// [`collected_keys`], and one on the reference pose task's key until its first
/// Contribution.
pub fn subscribe(
    bus: &Bus,
    collectors: &Arc<Collectors>,
    record: Option<impl Fn(&str, Vec<u8>, u64) + Send + Sync + 'static>,
) -> Result<Subscriptions, BusError> {
    let routes = Arc::new(Routes::new(bus.keys()));
    let reference: Option<String> = collectors.accuracy.lock().unwrap().awaits_reference().map(str::to_owned);
    let observe = move |routes: Arc<Routes>, reference: Option<String>, c: Arc<Collectors>| {
        move |key: &str, payload: Vec<u8>, _: u64| {
            if let Some(m) = Observed::decode(routes.topic(key), &payload, reference.as_deref()) {
                c.on_message(m);
            }
        }
    };
    let Some(record) = record else {
        let kept = collected_keys(bus.keys(), collectors.mechanism.is_some())
            .iter()
            .map(|key| bus.subscribe_raw(key, observe(routes.clone(), None, collectors.clone())))
            .collect::<Result<Vec<_>, _>>()?;
        let reference = match &reference {
            Some(id) => Some(bus.subscribe_raw(&bus.keys().task(id), observe(routes, reference.clone(), collectors.clone()))?),
            None => None,
        };
        return Ok(Subscriptions { _kept: kept, reference });
    };
    let c = collectors.clone();
    let all = bus.subscribe_raw(&bus.keys().all(), move |key, payload, log_time| {
        let message = Observed::decode(routes.topic(key), &payload, reference.as_deref());
        record(key, payload, log_time);
        if let Some(m) = message {
            c.on_message(m);
        }
    })?;
    Ok(Subscriptions { _kept: vec![all], reference: None })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_key_names_its_topic_and_a_stranger_key_is_recorded_only() {
        let keys = Keys::new("lwr");
        let r = Routes::new(&keys);
        assert_eq!(r.topic(&keys.state()), Topic::State);
        assert_eq!(r.topic(&keys.truth()), Topic::Truth);
        assert_eq!(r.topic(&keys.command()), Topic::Command);
        assert_eq!(r.topic(&keys.status()), Topic::Status);
        assert_eq!(r.topic(&keys.task_errors()), Topic::TaskErrors);
        assert_eq!(r.topic(&keys.task("wipe")), Topic::Contribution { task_id: "wipe" });
        assert_eq!(r.topic(&keys.constraint("door")), Topic::Constraint { estimator_id: "door" });
        assert_eq!(r.topic(&keys.model()), Topic::Other);
        assert_eq!(r.topic(&keys.alive(strata_bus::Role::Task, "wipe")), Topic::Other);
        // Another robot's keys, and keys below a message's key, are not the message.
        assert_eq!(r.topic(&Keys::new("fr3").state()), Topic::Other);
        assert_eq!(r.topic(&format!("{}/x", keys.state())), Topic::Other);
        assert_eq!(r.topic(&format!("{}/x", keys.constraint("door"))), Topic::Other);
        assert_eq!(r.topic(&keys.constraint("")), Topic::Other);
    }

    fn contribution(task_id: &str) -> strata_schemas::Contribution {
        strata_schemas::Contribution {
            task_id: task_id.into(),
            priority: 1,
            state_seq: 7,
            a: strata_schemas::Matrix { rows: 1, cols: 7, data: vec![1.0; 7] },
            lambda: vec![0.5],
            error_norm: 0.25,
        }
    }

    fn constraint(estimator_id: &str) -> Constraint {
        Constraint {
            seq: 7,
            estimator_id: estimator_id.into(),
            kind: strata_schemas::ConstraintKind::Prismatic,
            direction: [1.0, 0.0, 0.0],
            confidence: 0.9,
            axis_point: [0.0; 3],
            axis_direction: [0.0; 3],
            radius: 0.0,
            flags: 0,
        }
    }

    /// A Contribution or Constraint counts only under its own id's key, a Contribution only
    /// the reference task's, a TaskErrors only the set's combiner's and when it passes its
    /// check; a payload that is not the key's message counts nowhere.
    #[test]
    fn a_sample_is_its_keys_message_with_its_keys_id_or_nothing() {
        use strata_schemas::{encode, TaskError};
        let keys = Keys::new("lwr");
        let r = Routes::new(&keys);
        let on = |key: &str, payload: &[u8]| Observed::decode(r.topic(key), payload, Some("wipe"));
        let wipe = encode(&contribution("wipe"));
        assert_eq!(on(&keys.task("wipe"), &wipe), Some(Observed::Contribution(contribution("wipe"))), "the reference task's");
        assert_eq!(on(&keys.task("hold"), &wipe), None, "another task's key");
        let hold = encode(&contribution("hold"));
        assert_eq!(on(&keys.task("hold"), &hold), None, "the collectors read no other task's Contribution");
        let errors = TaskErrors {
            seq: 1,
            combiner_id: "main".into(),
            task_ids: vec!["wipe".into()],
            entries: vec![TaskError { task: 0, priority: 1, state_seq: 7, error_norm: 0.25 }],
        };
        assert_eq!(on(&keys.task_errors(), &encode(&errors)), Some(Observed::TaskErrors(errors.clone())));
        let mut bad = errors.clone();
        bad.entries[0].task = 1;
        assert_eq!(on(&keys.task_errors(), &encode(&bad)), None, "an entry naming no task id");
        let other = TaskErrors { combiner_id: "standby".into(), ..errors };
        assert_eq!(on(&keys.task_errors(), &encode(&other)), None, "another combiner's");
        let door = encode(&constraint("door"));
        assert_eq!(on(&keys.constraint("door"), &door), Some(Observed::Constraint(constraint("door"))));
        assert_eq!(on(&keys.constraint("drawer"), &door), None, "another estimator's key");
        // The right bytes under the wrong key, bytes that are no message, and a stray key.
        assert_eq!(on(&keys.state(), &wipe), None);
        assert_eq!(on(&keys.command(), &door), None);
        assert_eq!(on(&keys.truth(), b"\x03\x00garbage"), None);
        assert_eq!(on(&format!("{}/x", keys.state()), &wipe), None);
    }

    /// Not recording, no subscription of the launcher covers a task's key: it would be one
    /// more receiver of every Contribution.
    #[test]
    fn not_recording_the_launcher_subscribes_to_no_tasks_key() {
        let keys = Keys::new("lwr");
        for mechanism in [false, true] {
            let collected = collected_keys(&keys, mechanism);
            assert!(collected.iter().all(|k| !k.contains("tasks") && !k.contains("**")), "{collected:?}");
            let r = Routes::new(&keys);
            let topics: Vec<Topic> = collected.iter().map(|k| r.topic(k)).collect();
            assert_eq!(topics[..5], [Topic::State, Topic::Truth, Topic::Command, Topic::Status, Topic::TaskErrors]);
            assert_eq!(collected.len(), if mechanism { 6 } else { 5 }, "{collected:?}");
        }
        assert_eq!(collected_keys(&keys, true)[5], "strata/lwr/constraint/*");
    }
}
