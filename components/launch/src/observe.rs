//! The launcher's one view of the set's bus: a single subscription on `strata/{robot}/**`
//! whose every sample is decoded once, as the message its key carries, and handed to each
//! collector that reads it (monitor, accuracy, series, door/drawer tracker), its bytes to
//! the recorder first.
//!
//! A Contribution or Constraint counts only when the id in it is its key's, as the
//! combiner and the tasks also require: a publisher cannot speak for another task or
//! estimator through its own key.
//!
//! Before, each collector subscribed to each key it reads (a State was decoded three or
//! four times, one zenoh callback apiece); the launcher's CPU did not change measurably
//! (README, cost per cycle), but there is one place that says what a key carries.

use crate::{accuracy::Accuracy, mechanism::Tracker, monitor::Monitor, series::RunSeries};
use std::sync::{Arc, Mutex};
use std::time::Instant;
use strata_bus::{Bus, BusError, Keys, Subscription};
use strata_schemas::{decode, Command, Constraint, Contribution, State, Status, Truth};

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
    Contribution(Contribution),
    Constraint(Constraint),
}

impl Observed {
    /// `payload` as the message of `topic`; None when it is not one, or names another id
    /// than its key does.
    pub fn decode(topic: Topic<'_>, payload: &[u8]) -> Option<Observed> {
        Some(match topic {
            Topic::State => Observed::State(decode(payload).ok()?),
            Topic::Truth => Observed::Truth(decode(payload).ok()?),
            Topic::Command => Observed::Command(decode(payload).ok()?),
            Topic::Status => Observed::Status(decode(payload).ok()?),
            Topic::Contribution { task_id } => Observed::Contribution(decode::<Contribution>(payload).ok().filter(|c| c.task_id == task_id)?),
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
            Observed::Contribution(c) => {
                self.monitor.lock().unwrap().on_contribution(&c);
                self.accuracy.lock().unwrap().on_contribution(&c);
                self.series.lock().unwrap().on_contribution(&c);
            }
            Observed::Constraint(c) => {
                if let Some(m) = &self.mechanism {
                    m.lock().unwrap().on_constraint(&c);
                }
            }
        }
    }
}

/// The one subscription: every sample on `strata/{robot}/**` to the recorder (when
/// recording: its sink, which never blocks), then, decoded, to the collectors; a collector
/// that fails cannot cost the recording a sample.
pub fn subscribe(
    bus: &Bus,
    collectors: &Arc<Collectors>,
    record: Option<impl Fn(&str, Vec<u8>, u64) + Send + Sync + 'static>,
) -> Result<Subscription, BusError> {
    let routes = Routes::new(bus.keys());
    let c = collectors.clone();
    bus.subscribe_raw(&bus.keys().all(), move |key, payload, log_time| {
        let message = Observed::decode(routes.topic(key), &payload);
        if let Some(record) = &record {
            record(key, payload, log_time);
        }
        if let Some(m) = message {
            c.on_message(m);
        }
    })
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

    fn contribution(task_id: &str) -> Contribution {
        Contribution {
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

    /// A Contribution or Constraint counts only under its own id's key; a payload that is
    /// not the key's message counts nowhere.
    #[test]
    fn a_sample_is_its_keys_message_with_its_keys_id_or_nothing() {
        use strata_schemas::encode;
        let keys = Keys::new("lwr");
        let r = Routes::new(&keys);
        let on = |key: &str, payload: &[u8]| Observed::decode(r.topic(key), payload);
        let wipe = encode(&contribution("wipe"));
        assert_eq!(on(&keys.task("wipe"), &wipe), Some(Observed::Contribution(contribution("wipe"))));
        assert_eq!(on(&keys.task("hold"), &wipe), None, "another task's key");
        let door = encode(&constraint("door"));
        assert_eq!(on(&keys.constraint("door"), &door), Some(Observed::Constraint(constraint("door"))));
        assert_eq!(on(&keys.constraint("drawer"), &door), None, "another estimator's key");
        // The right bytes under the wrong key, bytes that are no message, and a stray key.
        assert_eq!(on(&keys.state(), &wipe), None);
        assert_eq!(on(&keys.command(), &door), None);
        assert_eq!(on(&keys.truth(), b"\x03\x00garbage"), None);
        assert_eq!(on(&format!("{}/x", keys.state()), &wipe), None);
    }
}
