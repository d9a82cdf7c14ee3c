//! `DIR/metrics.json`, assembled from every collector's part in one order: the run and
//! the launcher's own [`Monitor`], the accuracy against ground truth
//! ([`crate::accuracy::Accuracy::metrics`]), the door or drawer
//! ([`crate::mechanism::Tracker::metrics`]), the recording, the tasks added and removed,
//! the plots and the `--set` overrides. The object is a serde_json map (sorted by key,
//! serde_json's preserve_order feature is off); a later part's key replaces an earlier's.
//! Acceptance figures: docs/ARCHITECTURE.md §7.

use serde_json::{json, Map, Value};
use std::collections::BTreeMap;
use std::path::Path;

use crate::deploy::Deploy;
use crate::monitor::Monitor;

/// √(Σx² / n), `None` without samples.
pub fn rms(sq: f64, n: u64) -> Option<f64> {
    (n > 0).then(|| (sq / n as f64).sqrt())
}

/// The RMS of a task's error norms (summed in the given order) and their number.
pub fn task_rms<'a>(errors: impl IntoIterator<Item = &'a f64>) -> (Option<f64>, usize) {
    let (sq, n) = errors.into_iter().fold((0.0, 0usize), |(sq, n), e| (sq + e * e, n + 1));
    (rms(sq, n as u64), n)
}

/// The run itself: what was run and how it ended.
pub struct RunInfo<'a> {
    pub set: &'a Deploy,
    /// The deploy file as given on the command line.
    pub file: &'a Path,
    pub lockstep: bool,
    /// Simulated seconds asked for.
    pub duration: f64,
    /// Wall-clock seconds.
    pub wall: f64,
    pub outcome: &'a str,
}

impl RunInfo<'_> {
    pub fn metrics(&self) -> Map<String, Value> {
        into_map(json!({
            "scenario": self.set.name,
            "file": self.file.display().to_string(),
            "lockstep": self.lockstep,
            "completed": self.outcome == "completed",
            "outcome": self.outcome,
            "duration_s": self.duration,
            "wall_s": self.wall,
            "settle_s": self.set.settle_s,
        }))
    }
}

impl Monitor {
    /// Cycles, refusals, the contact force (contact scenes) and, per task, the RMS of its
    /// error norms over the run and after settling; a task that joined with
    /// `strata add-task` over all its contributions, marked `added`.
    pub fn metrics(&self, set: &Deploy) -> Map<String, Value> {
        let end = self.end_seq.unwrap_or(u64::MAX);
        let settle = self.settle_seq.unwrap_or(u64::MAX);
        let mut tasks = Map::new();
        for t in &set.tasks {
            let empty = (t.priority, BTreeMap::new());
            let (priority, samples) = self.errors.get(&t.id).unwrap_or(&empty);
            // A run shorter than settle_s has nothing after settling.
            let over = |from: u64| if from > end { task_rms([]) } else { task_rms(samples.range(from..=end).map(|(_, e)| e)) };
            let (all, n) = over(0);
            let (settled, _) = over(settle);
            tasks.insert(t.id.clone(), json!({"priority": priority, "rms_error_norm": all, "rms_error_norm_after_settle": settled, "samples": n}));
        }
        // A task the set did not start counts if it held a token (added with `strata
        // add-task`); contributions under ids that never did were refused by the combiner.
        for (id, (priority, samples)) in &self.errors {
            if !tasks.contains_key(id) && self.ever_alive.contains(id) {
                let (rms, n) = task_rms(samples.values());
                tasks.insert(id.clone(), json!({"priority": priority, "rms_error_norm": rms, "samples": n, "added": true}));
            }
        }
        let status = self.status.as_ref();
        let contact = set.contact_scene;
        let f = &self.force;
        let measured = contact && f.n > 0;
        into_map(json!({
            "simulated_s": self.time,
            "cycles": self.ticks,
            "combiner_cycles": status.map(|s| s.cycles).unwrap_or(0),
            "deadline_misses": status.map(|s| s.deadline_misses).unwrap_or(0),
            "rejected_inputs": status.map(|s| s.rejected_total).unwrap_or(0),
            "hardware_rejected_commands": self.hardware_rejected,
            "force_target_n": if contact { set.force_target_n } else { None },
            "force_rms_error_n": if contact && set.force_target_n.is_some() { rms(f.sq, f.n) } else { None },
            "force_mean_n": if measured { Some(f.sum / f.n as f64) } else { None },
            "force_min_n": if measured { Some(f.min) } else { None },
            "force_max_n": if measured { Some(f.max) } else { None },
            "contact_fraction": if measured { Some(f.positive as f64 / f.n as f64) } else { None },
            "final_contact_force_n": self.end_contact_force_x,
            "tasks": tasks,
        }))
    }
}

impl crate::record::Summary {
    /// `recording`: the file, messages written and dropped, messages per topic.
    pub fn metrics(&self) -> Map<String, Value> {
        into_map(json!({
            "recording": {"file": self.path.display().to_string(), "messages": self.messages, "dropped": self.dropped, "topics": self.per_topic},
        }))
    }
}

/// Tasks started by `strata add-task` and stopped by `strata remove-task`.
#[derive(Debug, Default, Clone)]
pub struct TaskChanges {
    pub added: Vec<String>,
    pub removed: Vec<String>,
}

impl TaskChanges {
    pub fn metrics(&self) -> Map<String, Value> {
        into_map(json!({"tasks_added": self.added, "tasks_removed": self.removed}))
    }
}

/// `plots`: the file names of the PNGs written, if any were.
pub fn plots(files: &[String]) -> Map<String, Value> {
    if files.is_empty() {
        Map::new()
    } else {
        into_map(json!({ "plots": files }))
    }
}

/// `overrides`: the `--set` arguments.
pub fn overrides(sets: &[String]) -> Map<String, Value> {
    into_map(json!({ "overrides": sets }))
}

/// The parts in order, one object.
pub fn assemble(parts: impl IntoIterator<Item = Map<String, Value>>) -> Value {
    let mut all = Map::new();
    for p in parts {
        all.extend(p);
    }
    Value::Object(all)
}

fn into_map(v: Value) -> Map<String, Value> {
    match v {
        Value::Object(m) => m,
        _ => unreachable!("json! of an object literal"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn task_rms_by_hand() {
        let (r, n) = task_rms(&[3.0, 4.0]);
        assert_eq!(n, 2);
        assert!((r.unwrap() - 12.5f64.sqrt()).abs() < 1e-15);
        assert_eq!(task_rms(&[]), (None, 0));
        assert_eq!(rms(8.0, 2), Some(2.0));
    }

    /// Set tasks count up to the end and after settling; a task the set did not start is
    /// marked added and counts all its samples.
    #[test]
    fn per_task_figures() {
        let text = "name = \"s\"\nduration_s = 1\n[hardware]\n[hardware.scene]\nkind = \"free_space\"\n[[task]]\nid = \"a\"\npriority = 1\ntype = \"joint_position\"\ngain = 1.0\n[task.desired]\nbase = 0.0\n";
        let set = Deploy::parse("s.toml", text).unwrap();
        let mut m = Monitor::new(1.0, 0.5, None);
        m.end_seq = Some(3);
        m.settle_seq = Some(2);
        m.errors.insert("a".into(), (1, BTreeMap::from([(1, 1.0), (2, 2.0), (3, 2.0), (4, 100.0)])));
        m.errors.insert("x".into(), (4, BTreeMap::from([(7, 3.0), (8, 4.0)])));
        m.errors.insert("stray".into(), (1, BTreeMap::from([(7, 3.0)])));
        m.ever_alive.insert("x".into());
        let out = m.metrics(&set);
        let a = &out["tasks"]["a"];
        assert_eq!(a["samples"], 3);
        assert!((a["rms_error_norm"].as_f64().unwrap() - 3.0f64.sqrt()).abs() < 1e-15, "{a}");
        assert_eq!(a["rms_error_norm_after_settle"], 2.0);
        let x = &out["tasks"]["x"];
        assert_eq!((x["samples"].as_u64(), x["added"].as_bool(), x["priority"].as_u64()), (Some(2), Some(true), Some(4)));
        assert!(out["tasks"].get("stray").is_none(), "an id that never held a token is no task: {}", out["tasks"]);
        assert!(out["force_mean_n"].is_null(), "free space has no force figures");
    }

    #[test]
    fn later_parts_replace_earlier_keys_and_keys_are_sorted() {
        let v = assemble([into_map(json!({"b": 1, "a": 1})), into_map(json!({"b": 2}))]);
        assert_eq!(serde_json::to_string(&v).unwrap(), r#"{"a":1,"b":2}"#);
    }
}
