//! The launcher's one view of the set's bus: a single subscription on `strata/{robot}/**`
//! whose every sample is decoded once, as the message its key carries, and handed to each
//! collector that reads it (monitor, accuracy, series, door/drawer tracker), its bytes to
//! the recorder.
//!
//! Why one: the launcher is a consumer of every sample of every cycle. With a
//! subscription per collector and key, each State was decoded four times and each Truth
//! three, one zenoh callback apiece (README, cost per cycle).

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
pub enum Topic {
    State,
    Truth,
    Command,
    Status,
    Contribution,
    Constraint,
    /// Any other key under the robot's prefix (the Model, liveliness, requests): recorded
    /// only.
    Other,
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
    pub fn topic(&self, key: &str) -> Topic {
        if key == self.state {
            Topic::State
        } else if key == self.truth {
            Topic::Truth
        } else if key == self.command {
            Topic::Command
        } else if key == self.status {
            Topic::Status
        } else if self.keys.task_id_of(key).is_some() {
            Topic::Contribution
        } else if key.strip_prefix(&self.constraint_prefix).is_some_and(|id| !id.is_empty() && !id.contains('/')) {
            Topic::Constraint
        } else {
            Topic::Other
        }
    }
}

impl Collectors {
    /// Hands one sample to every collector that reads its topic. A payload that does not
    /// decode as the key's message is nobody's (the components refuse it too).
    pub fn on_sample(&self, topic: Topic, payload: &[u8], now: Instant) {
        match topic {
            Topic::State => {
                let Ok(s) = decode::<State>(payload) else { return };
                self.monitor.lock().unwrap().on_state(&s);
                self.accuracy.lock().unwrap().on_state(&s);
                if let Some(m) = &self.mechanism {
                    m.lock().unwrap().on_state(&s);
                }
                self.series.lock().unwrap().on_state(s);
            }
            Topic::Truth => {
                let Ok(t) = decode::<Truth>(payload) else { return };
                self.monitor.lock().unwrap().on_truth(&t);
                self.accuracy.lock().unwrap().on_truth(&t);
                self.series.lock().unwrap().on_truth(&t);
                if let Some(m) = &self.mechanism {
                    m.lock().unwrap().on_truth(&t);
                }
            }
            Topic::Command => {
                let Ok(c) = decode::<Command>(payload) else { return };
                self.monitor.lock().unwrap().on_command(now);
                self.accuracy.lock().unwrap().on_command(&c);
                self.series.lock().unwrap().on_command(&c);
            }
            Topic::Status => {
                let Ok(s) = decode::<Status>(payload) else { return };
                self.monitor.lock().unwrap().on_status(s);
            }
            Topic::Contribution => {
                let Ok(c) = decode::<Contribution>(payload) else { return };
                self.monitor.lock().unwrap().on_contribution(&c);
                self.accuracy.lock().unwrap().on_contribution(&c);
                self.series.lock().unwrap().on_contribution(&c);
            }
            Topic::Constraint => {
                if let Some(m) = &self.mechanism {
                    let Ok(c) = decode::<Constraint>(payload) else { return };
                    m.lock().unwrap().on_constraint(&c);
                }
            }
            Topic::Other => {}
        }
    }
}

/// The one subscription: every sample on `strata/{robot}/**` to the collectors and, when
/// recording, its bytes to `record` (the recorder's sink, which never blocks).
pub fn subscribe(
    bus: &Bus,
    collectors: &Arc<Collectors>,
    record: Option<impl Fn(&str, Vec<u8>, u64) + Send + Sync + 'static>,
) -> Result<Subscription, BusError> {
    let routes = Routes::new(bus.keys());
    let c = collectors.clone();
    bus.subscribe_raw(&bus.keys().all(), move |key, payload, log_time| {
        c.on_sample(routes.topic(key), &payload, Instant::now());
        if let Some(record) = &record {
            record(key, payload, log_time);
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
        assert_eq!(r.topic(&keys.task("wipe")), Topic::Contribution);
        assert_eq!(r.topic(&keys.constraint("door")), Topic::Constraint);
        assert_eq!(r.topic(&keys.model()), Topic::Other);
        assert_eq!(r.topic(&keys.alive(strata_bus::Role::Task, "wipe")), Topic::Other);
        // Another robot's keys, and keys below a message's key, are not the message.
        assert_eq!(r.topic(&Keys::new("fr3").state()), Topic::Other);
        assert_eq!(r.topic(&format!("{}/x", keys.state())), Topic::Other);
        assert_eq!(r.topic(&format!("{}/x", keys.constraint("door"))), Topic::Other);
        assert_eq!(r.topic(&keys.constraint("")), Topic::Other);
    }
}
