//! Log lines that a flood of bad inputs cannot multiply.
//!
//! A node that logs one line per refused input writes as fast as a broken or hostile
//! peer publishes (the combiner's log grew 163 kB in a fuzzing run; the hardware logged
//! every refused Command). [`RateLimitedLog`] prints the first occurrence of each
//! (source, reason) key at once, in full, and after that only counts: at most one summary
//! line per [`SUMMARY_PERIOD`] gives the counts per key since the last summary, e.g.
//!
//! ```text
//! strata combiner: task ghost-17: refused (duplicate id): … (repeats: one summary a second)
//! strata combiner: in the last 1.0 s: 312 refused contributions (task ghost-17: duplicate id ×200, (others): malformed ×112)
//! ```
//!
//! Memory is bounded: at most [`MAX_KEYS`] keys of their own; a further source is counted
//! under [`OTHERS`] with its reason (reasons are `&'static str`, a fixed set). Lines are
//! cut to [`MAX_LINE_BYTES`] and sources to [`MAX_SOURCE_BYTES`], since both may quote a
//! peer's text. Time comes in as an argument, so that the rule is tested without a clock;
//! the node calls [`RateLimitedLog::flush`] from its main loop so that a summary comes
//! out even when the flood stops.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

/// At most one summary line per this period.
pub const SUMMARY_PERIOD: Duration = Duration::from_secs(1);

/// Keys (source, reason) with a count of their own; further sources go to [`OTHERS`].
/// A set has a handful of peers; 32 covers every real one with room to spare.
pub const MAX_KEYS: usize = 32;

/// The source under which every source beyond [`MAX_KEYS`] keys is counted.
pub const OTHERS: &str = "(others)";

/// Longest line printed for a first occurrence (the caller's text), bytes.
pub const MAX_LINE_BYTES: usize = 400;

/// Longest source named in a summary, bytes.
pub const MAX_SOURCE_BYTES: usize = 64;

/// A log that prints each kind of occurrence once and then sums repeats up once a
/// [`SUMMARY_PERIOD`]; see the module docs.
#[derive(Debug, Clone)]
pub struct RateLimitedLog {
    /// Printed before every line, e.g. "strata combiner".
    prefix: String,
    /// What the summary counts, plural: "refused contributions".
    noun: &'static str,
    /// Every key seen, with its occurrences since the last summary.
    keys: BTreeMap<(String, &'static str), u64>,
    /// When the first occurrence counted since the last summary came.
    window: Option<Instant>,
    /// Occurrences counted since the last summary.
    pending: u64,
    /// Occurrences so far, printed or counted.
    total: u64,
}

/// `text` cut to at most `max` bytes at a character boundary, "…" marking the cut.
pub fn clip(text: &str, max: usize) -> String {
    if text.len() <= max {
        return text.to_owned();
    }
    let mut end = max.saturating_sub('…'.len_utf8());
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    format!("{}…", &text[..end])
}

impl RateLimitedLog {
    /// A log whose lines start with "`prefix`: " and whose summaries count `noun`
    /// ("refused commands").
    pub fn new(prefix: &str, noun: &'static str) -> Self {
        RateLimitedLog { prefix: prefix.to_owned(), noun, keys: BTreeMap::new(), window: None, pending: 0, total: 0 }
    }

    /// One occurrence of (`source`, `reason`) at `now`; `line` describes it. Returns the
    /// line to print now: for the first occurrence of its key only (repeats are counted
    /// for the next summary). `source` names the sender ("task ghost-17", or "" when
    /// there is none to name) and `reason` the kind; a log of one kind only passes ""
    /// for both, and its summary then lists no keys.
    pub fn record(&mut self, now: Instant, source: &str, reason: &'static str, line: impl FnOnce() -> String) -> Option<String> {
        self.total += 1;
        let source = clip(source, MAX_SOURCE_BYTES);
        let key = if self.keys.contains_key(&(source.clone(), reason)) || self.keys.len() < MAX_KEYS { (source, reason) } else { (OTHERS.to_owned(), reason) };
        match self.keys.get_mut(&key) {
            Some(count) => {
                *count += 1;
                self.pending += 1;
                self.window.get_or_insert(now);
                None
            }
            None => {
                self.keys.insert(key, 0);
                Some(format!("{}: {} (repeats: one summary a second)", self.prefix, clip(&line(), MAX_LINE_BYTES)))
            }
        }
    }

    /// The summary line if one is due at `now`: occurrences were counted and the first of
    /// them came at least a [`SUMMARY_PERIOD`] ago. Counting starts over.
    pub fn summary(&mut self, now: Instant) -> Option<String> {
        match self.window {
            Some(start) if now.saturating_duration_since(start) >= SUMMARY_PERIOD => self.rest(now),
            _ => None,
        }
    }

    /// The summary of everything counted since the last one, due or not (at the end of
    /// a run); None when nothing was counted.
    pub fn rest(&mut self, now: Instant) -> Option<String> {
        let start = self.window.take()?;
        let mut counted: Vec<(&(String, &'static str), &u64)> = self.keys.iter().filter(|(_, n)| **n > 0).collect();
        counted.sort_by(|a, b| b.1.cmp(a.1).then(a.0.cmp(b.0)));
        let items: Vec<String> = counted
            .iter()
            .filter(|((source, reason), _)| !(source.is_empty() && reason.is_empty()))
            .map(|((source, reason), n)| match (source.is_empty(), reason.is_empty()) {
                (false, false) => format!("{source}: {reason} ×{n}"),
                (true, _) => format!("{reason} ×{n}"),
                (false, true) => format!("{source} ×{n}"),
            })
            .collect();
        let secs = now.saturating_duration_since(start).as_secs_f64();
        let listed = if items.is_empty() { String::new() } else { format!(" ({})", items.join(", ")) };
        let line = format!("{}: in the last {secs:.1} s: {} {}{listed}", self.prefix, self.pending, self.noun);
        self.keys.values_mut().for_each(|n| *n = 0);
        self.pending = 0;
        Some(line)
    }

    /// [`RateLimitedLog::record`], printing the line to stderr.
    pub fn log(&mut self, now: Instant, source: &str, reason: &'static str, line: impl FnOnce() -> String) {
        if let Some(line) = self.record(now, source, reason, line) {
            eprintln!("{line}");
        }
    }

    /// [`RateLimitedLog::summary`], printing it to stderr: call it from the node's main
    /// loop.
    pub fn flush(&mut self, now: Instant) {
        if let Some(line) = self.summary(now) {
            eprintln!("{line}");
        }
    }

    /// [`RateLimitedLog::rest`], printing it to stderr: call it once as the node stops.
    pub fn finish(&mut self, now: Instant) {
        if let Some(line) = self.rest(now) {
            eprintln!("{line}");
        }
    }

    /// Occurrences so far, printed or counted.
    pub fn total(&self) -> u64 {
        self.total
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(t0: Instant, ms: u64) -> Instant {
        t0 + Duration::from_millis(ms)
    }

    #[test]
    fn the_first_occurrence_of_each_key_is_printed_at_once_and_repeats_only_counted() {
        let t0 = Instant::now();
        let mut log = RateLimitedLog::new("strata combiner", "refused contributions");
        let first = log.record(t0, "task evil", "non-finite", || "task evil: refused (non-finite): lambda[0] is NaN".into());
        assert_eq!(first.as_deref(), Some("strata combiner: task evil: refused (non-finite): lambda[0] is NaN (repeats: one summary a second)"));
        let mut described = false;
        for i in 1..100 {
            let line = log.record(ms(t0, i), "task evil", "non-finite", || {
                described = true;
                String::new()
            });
            assert_eq!(line, None, "repeat {i} is counted, not printed");
        }
        assert!(!described, "a repeat's line is not even formatted");
        // Another reason of the same source, and another source, are keys of their own.
        assert!(log.record(ms(t0, 100), "task evil", "shape", || "shape".into()).is_some());
        assert!(log.record(ms(t0, 100), "task other", "non-finite", || "other".into()).is_some());
        assert_eq!(log.total(), 102);
    }

    #[test]
    fn one_summary_per_second_with_the_counts_since_the_last_one() {
        let t0 = Instant::now();
        let mut log = RateLimitedLog::new("strata combiner", "refused contributions");
        assert_eq!(log.summary(t0), None, "nothing counted");
        log.record(t0, "task ghost-17", "duplicate id", || "dup".into());
        log.record(t0, "task b", "malformed", || "bad".into());
        assert_eq!(log.summary(ms(t0, 5000)), None, "first occurrences were printed: nothing to sum up");
        for i in 0..200 {
            log.record(ms(t0, 5000 + i), "task ghost-17", "duplicate id", String::new);
        }
        for i in 0..112 {
            log.record(ms(t0, 5000 + i), "task b", "malformed", String::new);
        }
        assert_eq!(log.summary(ms(t0, 5999)), None, "not a second since the first one counted");
        let line = log.summary(ms(t0, 6000)).expect("due");
        assert_eq!(line, "strata combiner: in the last 1.0 s: 312 refused contributions (task ghost-17: duplicate id ×200, task b: malformed ×112)");
        assert_eq!(log.summary(ms(t0, 6001)), None, "counting started over");
        // The next summary counts only what came after, and comes a second after it.
        log.record(ms(t0, 6500), "task b", "malformed", String::new);
        assert_eq!(log.summary(ms(t0, 7000)), None);
        let line = log.summary(ms(t0, 7600)).expect("due");
        assert_eq!(line, "strata combiner: in the last 1.1 s: 1 refused contributions (task b: malformed ×1)");
        // At the end, what is left is summed up at once.
        log.record(ms(t0, 7700), "task b", "malformed", String::new);
        assert_eq!(log.summary(ms(t0, 7800)), None);
        assert_eq!(log.rest(ms(t0, 7800)).as_deref(), Some("strata combiner: in the last 0.1 s: 1 refused contributions (task b: malformed ×1)"));
        assert_eq!(log.rest(ms(t0, 7900)), None);
    }

    #[test]
    fn a_summary_at_most_once_a_second_under_a_steady_flood() {
        let t0 = Instant::now();
        let mut log = RateLimitedLog::new("strata lwr-sim", "refused commands");
        let mut printed = Vec::new();
        // 5 s of a refusal every 2 ms, the node flushing every tick.
        for i in 0..2500 {
            let now = ms(t0, 2 * i);
            printed.extend(log.record(now, "", "step too large", || "refused a command".into()));
            printed.extend(log.summary(now));
        }
        assert_eq!(printed.len(), 1 + 4, "the first line, then one summary per second: {printed:#?}");
        assert_eq!(printed[1], "strata lwr-sim: in the last 1.0 s: 501 refused commands (step too large ×501)");
        assert_eq!(log.total(), 2500);
    }

    #[test]
    fn a_log_of_one_kind_lists_no_keys() {
        let t0 = Instant::now();
        let mut log = RateLimitedLog::new("strata task joints", "States skipped as a backlog");
        log.record(t0, "", "", || "State 7 skipped".into());
        log.record(t0, "", "", String::new);
        assert_eq!(log.rest(ms(t0, 1000)).as_deref(), Some("strata task joints: in the last 1.0 s: 1 States skipped as a backlog"));
    }

    #[test]
    fn keys_are_bounded_further_sources_counted_as_others() {
        let t0 = Instant::now();
        let mut log = RateLimitedLog::new("strata combiner", "refused contributions");
        let mut printed = 0;
        for round in 0..3 {
            for i in 0..1000 {
                printed += log
                    .record(ms(t0, round), &format!("task ghost-{i}"), "malformed", || "x".repeat(10_000))
                    .map_or(0, |l| {
                        assert!(l.len() <= "strata combiner: ".len() + MAX_LINE_BYTES + " (repeats: one summary a second)".len(), "cut");
                        1
                    });
            }
        }
        assert_eq!(printed, MAX_KEYS + 1, "one line per key of its own and one for the others");
        assert_eq!(log.keys.len(), MAX_KEYS + 1);
        let line = log.summary(ms(t0, 2000)).unwrap();
        assert!(
            line.starts_with("strata combiner: in the last 2.0 s: 2967 refused contributions ((others): malformed ×2903, task ghost-0: malformed ×2"),
            "{line}"
        );
        // A long source is cut in the summary.
        let mut log = RateLimitedLog::new("p", "n");
        log.record(t0, &"s".repeat(1000), "r", String::new);
        log.record(t0, &"s".repeat(1000), "r", String::new);
        assert!(log.rest(t0).unwrap().len() < 200);
    }
}
