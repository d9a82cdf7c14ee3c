//! The refusal counts of the combiner's Status, bounded whatever its peers publish.
//!
//! Every refused contribution is counted per (task id, category), with its newest detail,
//! and reported in every Status (`rejected`). The task id comes from the key the payload
//! arrived on, so a hostile or broken peer that publishes under many made-up ids would
//! make that list, and every Status, grow without end (1000 ids: 147 B → 96 kB per Status,
//! 20 times a second). [`RefusalCounts`] therefore keeps entries of their own for at most
//! [`MAX_TASK_IDS`] distinct ids and folds every further id into one [`OTHERS`] entry per
//! category, which counts its refusals and the distinct ids folded into it and keeps the
//! newest detail and id. Details and ids are cut to [`MAX_REASON_BYTES`] and
//! [`MAX_ID_BYTES`]. The counts always add up to [`RefusalCounts::total`].
//!
//! A task the combiner knows (from its liveliness token or a valid contribution) takes
//! precedence over an unknown id: when the table is full, the unknown id with the fewest
//! refusals is folded into [`OTHERS`] to make room, so that made-up ids published first
//! cannot hide the refusals of a real task (a second publisher under its id, say).
//!
//! Pure and deterministic, like the machine it belongs to: no clocks, no randomness.

use std::collections::{BTreeMap, BTreeSet};
use std::hash::{DefaultHasher, Hash, Hasher};
use strata_schemas::Rejection;

/// Distinct task ids that get entries of their own. A set has a handful of tasks; 16
/// covers any real one with room for a few misconfigured peers, while the Status stays
/// small (a few kB at most) when a peer publishes under thousands of ids.
pub const MAX_TASK_IDS: usize = 16;

/// The `task_id` of the entries that fold every further id, one per category.
pub const OTHERS: &str = "(others)";

/// Longest `reason` in the Status, bytes (a detail can quote a peer's text: a task_id of
/// any length, a decode error).
pub const MAX_REASON_BYTES: usize = 120;

/// Longest `task_id` in the Status, bytes (a key's id can be long).
pub const MAX_ID_BYTES: usize = 64;

/// Distinct folded (id, category) pairs remembered to count the ids of [`OTHERS`]
/// exactly; beyond, the count says "at least". 4096 hashes are ≈ 100 kB at most.
pub const MAX_FOLDED_IDS_COUNTED: usize = 4096;

/// The most bytes one encoded [`Rejection`] takes: two strings (8-byte length each, at
/// most [`MAX_ID_BYTES`] and [`MAX_REASON_BYTES`]) and the count.
pub const MAX_REJECTION_BYTES: usize = 8 + MAX_ID_BYTES + 8 + MAX_REASON_BYTES + 8;

/// One (task id, category) entry.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
struct Count {
    /// The newest detail, cut to [`MAX_REASON_BYTES`].
    detail: String,
    count: u64,
}

/// The [`OTHERS`] entry of one category.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
struct Folded {
    count: u64,
    /// Distinct ids folded into it (a lower bound once the memory of them is full).
    ids: u64,
    /// The id and detail of the newest refusal folded, both cut.
    last_id: String,
    detail: String,
}

/// Refusal counts per (task id, category) for at most [`MAX_TASK_IDS`] ids, the rest
/// folded into [`OTHERS`]; see the module docs.
#[derive(Debug, Clone, Default)]
pub struct RefusalCounts {
    /// The ids with entries of their own, and whether the combiner knows each.
    tracked: BTreeMap<String, bool>,
    counts: BTreeMap<(String, &'static str), Count>,
    others: BTreeMap<&'static str, Folded>,
    /// Hashes of the (id, category) pairs folded so far, at most [`MAX_FOLDED_IDS_COUNTED`].
    folded: BTreeSet<u64>,
    /// A pair could not be remembered: the ids of [`OTHERS`] are lower bounds.
    saturated: bool,
    total: u64,
}

pub use strata_runtime::clip;

impl RefusalCounts {
    /// No refusals yet.
    pub fn new() -> Self {
        Self::default()
    }

    /// One refusal of task `task` (the key's id) for `category` ("malformed", "duplicate
    /// id", …: a fixed set, so the [`OTHERS`] entries are bounded too) with `detail`;
    /// `known`: the combiner knows this task (its token or a valid contribution).
    pub fn record(&mut self, task: &str, category: &'static str, detail: &str, known: bool) {
        self.total += 1;
        if let Some(k) = self.tracked.get_mut(task) {
            *k = known;
        } else if self.tracked.len() < MAX_TASK_IDS {
            self.tracked.insert(task.to_owned(), known);
        } else if let Some(victim) = known.then(|| self.evictable()).flatten() {
            self.evict(&victim);
            self.tracked.insert(task.to_owned(), known);
        } else {
            self.fold(task, category, 1, clip(detail, MAX_REASON_BYTES));
            return;
        }
        let slot = self.counts.entry((task.to_owned(), category)).or_default();
        slot.detail = clip(detail, MAX_REASON_BYTES);
        slot.count += 1;
    }

    /// Refusals counted so far, over every entry.
    pub fn total(&self) -> u64 {
        self.total
    }

    /// The Status's `rejected` list: one entry per tracked (id, category), in id order,
    /// then one [`OTHERS`] entry per category with folded ids. At most [`MAX_TASK_IDS`] ×
    /// categories + categories entries of at most [`MAX_REJECTION_BYTES`] each; `reason`
    /// is "{category}: {detail}".
    pub fn rejections(&self) -> Vec<Rejection> {
        let own = self.counts.iter().map(|((task, category), c)| Rejection {
            task_id: clip(task, MAX_ID_BYTES),
            reason: clip(&format!("{category}: {}", c.detail), MAX_REASON_BYTES),
            count: c.count,
        });
        let bound = if self.saturated { "at least " } else { "" };
        let others = self.others.iter().map(|(category, f)| Rejection {
            task_id: OTHERS.to_owned(),
            reason: clip(&format!("{category}: {bound}{} more task ids, the newest '{}': {}", f.ids, f.last_id, f.detail), MAX_REASON_BYTES),
            count: f.count,
        });
        own.chain(others).collect()
    }

    /// The unknown tracked id with the fewest refusals (ties: the first by id), if any.
    fn evictable(&self) -> Option<String> {
        let refusals = |id: &str| self.counts.iter().filter(|((t, _), _)| t == id).map(|(_, c)| c.count).sum::<u64>();
        self.tracked
            .iter()
            .filter(|(_, known)| !**known)
            .map(|(id, _)| (refusals(id), id))
            .min()
            .map(|(_, id)| id.clone())
    }

    /// Moves every count of tracked id `task` into [`OTHERS`].
    fn evict(&mut self, task: &str) {
        self.tracked.remove(task);
        let keys: Vec<_> = self
            .counts
            .range((task.to_owned(), "")..)
            .take_while(|((t, _), _)| t == task)
            .map(|(k, _)| k.clone())
            .collect();
        for key in keys {
            let c = self.counts.remove(&key).expect("listed above");
            self.fold(task, key.1, c.count, c.detail);
        }
    }

    /// Adds `count` refusals of `task` for `category` to its [`OTHERS`] entry, `detail`
    /// being the newest.
    fn fold(&mut self, task: &str, category: &'static str, count: u64, detail: String) {
        let mut hasher = DefaultHasher::new();
        (task, category).hash(&mut hasher);
        let pair = hasher.finish();
        let new_id = if self.folded.contains(&pair) {
            false
        } else if self.folded.len() < MAX_FOLDED_IDS_COUNTED {
            self.folded.insert(pair)
        } else {
            self.saturated = true;
            false
        };
        let entry = self.others.entry(category).or_default();
        entry.count += count;
        entry.ids += u64::from(new_id);
        entry.last_id = clip(task, MAX_ID_BYTES);
        entry.detail = detail;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use strata_schemas::{encode, Status};

    fn status(rejected: Vec<Rejection>, total: u64) -> Status {
        Status { seq: 0, cycles: 0, latency_ns: 0, compute_ns: 0, deadline_misses: 0, tasks: vec![], rejected_total: total, rejected }
    }

    const CATEGORIES: [&str; 8] = ["malformed", "inconsistent id", "priority 0", "non-finite", "shape", "wrong n", "out of range", "duplicate id"];

    #[test]
    fn a_few_tasks_get_an_entry_per_task_and_category_with_the_newest_detail() {
        let mut r = RefusalCounts::new();
        r.record("a", "non-finite", "lambda[0] is NaN", true);
        r.record("a", "non-finite", "a[0,0] is inf", true);
        r.record("b", "malformed", "too short", false);
        r.record("a", "shape", "2 rows, 1 lambda", true);
        let list = r.rejections();
        let view: Vec<_> = list.iter().map(|x| (x.task_id.as_str(), x.reason.as_str(), x.count)).collect();
        assert_eq!(view, [("a", "non-finite: a[0,0] is inf", 2), ("a", "shape: 2 rows, 1 lambda", 1), ("b", "malformed: too short", 1)]);
        assert_eq!(r.total(), 4);
    }

    /// The case of the issue: a peer publishes under 1000 made-up ids, 20 times each.
    #[test]
    fn a_thousand_made_up_ids_keep_the_status_small_and_the_counts_add_up() {
        let mut r = RefusalCounts::new();
        for round in 0..20 {
            for i in 0..1000 {
                r.record(&format!("ghost-{i}"), "malformed", &format!("payload {round} of ghost-{i} does not decode"), false);
            }
        }
        let list = r.rejections();
        assert!(list.len() <= MAX_TASK_IDS + 1, "{} entries", list.len());
        assert_eq!(list.iter().filter(|x| x.task_id != OTHERS).count(), MAX_TASK_IDS);
        assert_eq!(list.iter().map(|x| x.count).sum::<u64>(), 20_000);
        assert_eq!(r.total(), 20_000);
        let others = list.iter().find(|x| x.task_id == OTHERS).unwrap();
        assert_eq!(others.count, 20 * (1000 - MAX_TASK_IDS as u64));
        assert_eq!(others.reason, "malformed: 984 more task ids, the newest 'ghost-999': payload 19 of ghost-999 does not decode");
        // 17 entries of at most MAX_REJECTION_BYTES and the 67 bytes of the rest: < 4 kB.
        let bytes = encode(&status(list, r.total())).len();
        assert!(bytes < 4_000, "{bytes} bytes");
    }

    #[test]
    fn every_category_from_a_thousand_long_ids_with_long_details_stays_bounded() {
        let mut r = RefusalCounts::new();
        let long = "x".repeat(10_000);
        for i in 0..1000 {
            for category in CATEGORIES {
                r.record(&format!("{long}-{i}"), category, &format!("{long} é"), false);
            }
        }
        let list = r.rejections();
        let max = MAX_TASK_IDS * CATEGORIES.len() + CATEGORIES.len();
        assert_eq!(list.len(), max);
        assert!(list.iter().all(|x| x.task_id.len() <= MAX_ID_BYTES && x.reason.len() <= MAX_REASON_BYTES), "cut");
        assert!(list[0].reason.ends_with('…'), "{}", list[0].reason);
        assert_eq!(list.iter().map(|x| x.count).sum::<u64>(), 8000);
        let bytes = encode(&status(list, r.total())).len();
        assert!(bytes <= 67 + max * MAX_REJECTION_BYTES, "{bytes} bytes");
        assert!(bytes < 30_000, "{bytes} bytes");
    }

    #[test]
    fn a_known_task_refused_after_the_table_filled_with_made_up_ids_gets_its_own_entry() {
        let mut r = RefusalCounts::new();
        for i in 0..100 {
            r.record(&format!("ghost-{i}"), "malformed", "junk", false);
        }
        r.record("ghost-3", "malformed", "junk", false); // the busiest ghost stays
        r.record("joints", "duplicate id", "a second publisher", true);
        let list = r.rejections();
        let joints = list.iter().find(|x| x.task_id == "joints").expect("its own entry");
        assert_eq!((joints.reason.as_str(), joints.count), ("duplicate id: a second publisher", 1));
        assert!(list.iter().any(|x| x.task_id == "ghost-3"));
        assert!(!list.iter().any(|x| x.task_id == "ghost-0"), "the first ghost with a single refusal made room");
        let others = list.iter().find(|x| x.task_id == OTHERS).unwrap();
        assert_eq!(others.count, 100 - 15);
        assert!(others.reason.starts_with("malformed: 85 more task ids"), "{}", others.reason);
        assert_eq!(list.iter().map(|x| x.count).sum::<u64>(), r.total());
        // Known tasks beyond the table are folded, not given room: the table stays bounded.
        for i in 0..100 {
            r.record(&format!("known-{i}"), "shape", "bad", true);
        }
        let list = r.rejections();
        assert_eq!(list.iter().filter(|x| x.task_id != OTHERS).map(|x| &x.task_id).collect::<BTreeSet<_>>().len(), MAX_TASK_IDS);
        assert_eq!(list.iter().map(|x| x.count).sum::<u64>(), r.total());
    }

    #[test]
    fn the_folded_ids_are_counted_exactly_up_to_the_memory_then_as_a_lower_bound() {
        let mut r = RefusalCounts::new();
        let n = MAX_TASK_IDS + MAX_FOLDED_IDS_COUNTED + 10;
        for i in 0..n {
            r.record(&format!("g{i}"), "shape", "bad", false);
        }
        let others = r.rejections().into_iter().find(|x| x.task_id == OTHERS).unwrap();
        assert!(others.reason.starts_with(&format!("shape: at least {MAX_FOLDED_IDS_COUNTED} more task ids")), "{}", others.reason);
        assert_eq!(others.count, (n - MAX_TASK_IDS) as u64);
    }

    #[test]
    fn clip_cuts_at_a_character_boundary_and_marks_the_cut() {
        assert_eq!(clip("short", 10), "short");
        assert_eq!(clip("abcdefghij", 10), "abcdefghij");
        assert_eq!(clip("abcdefghijk", 10), "abcdefg…");
        let cut = clip("ééééé", 8);
        assert!(cut.len() <= 8 && cut.ends_with('…'), "{cut}");
        assert_eq!(cut, "éé…");
    }
}
