//! Under overload, answer the newest State and skip a backlog, never a burst of old ones.
//!
//! A task or estimator answers each State inside the zenoh callback that brought it
//! ([`crate::NodeShell`]). When its process is descheduled for 20 ms on a busy machine, 10
//! States queue in its socket; on resume zenoh hands them over back to back, and answering
//! each would send 10 answers to States the hardware has left behind, the newest last.
//! [`BacklogFilter`] tells, State by State, which of them a newer State had already
//! overtaken when it arrived, so that only those are skipped (and counted).
//!
//! ## The rule
//!
//! Every State carries `sent_ns`, the hardware's wall clock when it published it. Its
//! *offset* is `arrival − sent_ns`: the transit time plus whatever offset there is
//! between the two hosts' clocks. The filter keeps the smallest offset over the last
//! [`WINDOW`] of States (by their sending time): the fastest transit seen, against which
//! a constant clock offset between the hosts cancels out, and slow drift with it as the
//! window moves. A State whose offset exceeds that minimum by more than
//! [`LATE_PERIODS`] × the hardware's period arrived after the next State had been
//! published: it is skipped. The newest State of a burst arrived promptly and is
//! answered.
//!
//! Two guards keep the rule from ever starving a node:
//!
//! - A run of skips must come out of a queue: each skipped State after the first must
//!   be at least half a period less late than the one before (back-to-back arrivals of
//!   States sent a period apart). A second late State in a row that is not — States
//!   arriving on schedule, only later than the window says — means the offset itself
//!   moved (a clock step, a slower path): it is answered and the window starts over from
//!   it. So a clock step costs one skipped State (a few, should the transit jitter by
//!   more than half a period).
//! - `sent_ns = 0` (a hardware that does not stamp its States) disables the rule, and a
//!   filter made for lockstep never skips (a deterministic run answers every State).
//!   Nor does one that has seen a State stamped like the one before it: a realtime
//!   hardware stamps every State anew, a lockstep one republishes the State it waits on
//!   with its stamp — and there, a late State has no newer one behind it (the hardware
//!   waits for its answer). A node started without `--lockstep` in a lockstep set so
//!   turns the rule off by itself, at the latest when the hardware waits for the
//!   combiner's first Command.
//!
//! ## Why `sent_ns` and not the State's `time`
//!
//! `time` is simulated time. When the hardware itself stalls, its schedule restarts from
//! now (docs/ARCHITECTURE.md §8): simulated time pauses, and a State published after the
//! stall would look as late as the stall was long, though it is the newest there is.
//! `sent_ns` is wall clock at publication, so such a State is as fresh on arrival as any.
//! (Were the hardware stalled between stamping a State and sending it, that one State is
//! skipped; the next follows as soon as the hardware resumes.)

use std::collections::VecDeque;
use std::time::Duration;

/// How far back the smallest offset is kept, in the States' sending time.
pub const WINDOW: Duration = Duration::from_secs(2);

/// How many periods later than the fastest State of the window a State may arrive and
/// still be answered: more than 1 (a newer State exists), with room for the jitter of
/// the hardware's own ticks.
pub const LATE_PERIODS: f64 = 1.5;

/// The window is kept as the minima of this many buckets of sending time (fixed memory).
const BUCKETS: usize = 8;
const BUCKET_NS: u64 = WINDOW.as_nanos() as u64 / BUCKETS as u64;

/// What to do with one State.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backlog {
    /// Answer it.
    Answer,
    /// Skip it: it arrived `late_ns` later than the fastest State of the window implies,
    /// after a newer State had been published.
    Skip { late_ns: u64 },
}

/// The log line of State `seq`, skipped `late_ns` later than the window's fastest.
pub fn skip_line(seq: u64, late_ns: u64) -> String {
    format!(
        "State {seq} arrived {:.1} ms later than the fastest of the last 2 s, after a newer one had been published: skipped as a backlog; the stop line counts every skip",
        late_ns as f64 / 1e6
    )
}

/// The backlog rule of the module docs, fed every State's `sent_ns` and arrival time.
#[derive(Debug, Clone)]
pub struct BacklogFilter {
    /// Never skip (lockstep).
    off: bool,
    period_ns: i128,
    /// Lateness beyond which a State is skipped, ns.
    threshold_ns: i128,
    /// The smallest offset per bucket of sending time (`sent_ns / BUCKET_NS`), oldest
    /// first; the last [`BUCKETS`] buckets that had States, so that a gap in the States
    /// (a long stall of either side) does not empty the window.
    buckets: VecDeque<(u64, i128)>,
    /// The previous State's lateness and whether it was skipped.
    previous: Option<(i128, bool)>,
    /// The previous State's `sent_ns`.
    last_sent: u64,
    skipped: u64,
}

impl BacklogFilter {
    /// A filter for a hardware ticking every `period`; `lockstep`: never skip.
    pub fn new(period: Duration, lockstep: bool) -> Self {
        let period_ns = period.as_nanos() as i128;
        BacklogFilter {
            off: lockstep,
            period_ns,
            threshold_ns: (LATE_PERIODS * period_ns as f64) as i128,
            buckets: VecDeque::with_capacity(BUCKETS + 1),
            previous: None,
            last_sent: 0,
            skipped: 0,
        }
    }

    /// One State, published at `sent_ns` by the hardware's clock, arriving at
    /// `arrival_ns` by this host's (both Unix ns): answer it or skip it.
    pub fn check(&mut self, sent_ns: u64, arrival_ns: u64) -> Backlog {
        if sent_ns != 0 && sent_ns == std::mem::replace(&mut self.last_sent, sent_ns) {
            self.off = true; // a lockstep hardware's republication
        }
        if self.off || sent_ns == 0 || arrival_ns == 0 {
            self.previous = None;
            return Backlog::Answer;
        }
        let offset = arrival_ns as i128 - sent_ns as i128;
        let min = self.buckets.iter().map(|b| b.1).min().map_or(offset, |m| m.min(offset));
        let late = offset - min;
        let overtaken = late > self.threshold_ns;
        let from_a_queue = match self.previous {
            Some((before, true)) => before - late >= self.period_ns / 2,
            _ => true,
        };
        if overtaken && !from_a_queue {
            // Late again, but on schedule: the offset moved (a clock step, a slower path).
            self.buckets.clear();
        }
        self.insert(sent_ns / BUCKET_NS, offset);
        let skip = overtaken && from_a_queue;
        self.previous = Some((if skip { late } else { 0 }, skip));
        if skip {
            self.skipped += 1;
            Backlog::Skip { late_ns: late.clamp(0, u64::MAX as i128) as u64 }
        } else {
            Backlog::Answer
        }
    }

    /// A filter for a hardware ticking at `rate_hz` (the Model's rate); a rate that is not
    /// a positive finite number disables the rule, as `lockstep` does.
    pub fn for_rate(rate_hz: f64, lockstep: bool) -> Self {
        if rate_hz > 0.0 && rate_hz.is_finite() {
            Self::new(Duration::from_secs_f64(1.0 / rate_hz), lockstep)
        } else {
            Self::new(Duration::ZERO, true)
        }
    }

    /// States skipped so far.
    pub fn skipped(&self) -> u64 {
        self.skipped
    }

    fn insert(&mut self, bucket: u64, offset: i128) {
        match self.buckets.back_mut() {
            // The same bucket, or a clock that went back: the newest bucket takes it.
            Some(last) if last.0 >= bucket => last.1 = last.1.min(offset),
            _ => self.buckets.push_back((bucket, offset)),
        }
        while self.buckets.len() > BUCKETS {
            self.buckets.pop_front();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const P: u64 = 2_000_000; // 500 Hz
    const MS: u64 = 1_000_000;
    /// A plausible Unix time in ns (late 2025).
    const T0: u64 = 1_765_000_000_000_000_000;

    /// A deterministic jitter in [0, max) ns.
    struct Jitter(u64);
    impl Jitter {
        fn next(&mut self, max: u64) -> u64 {
            self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (self.0 >> 33) % max
        }
    }

    /// One State as the receiver sees it: sent at `sent` (hardware clock), arriving at
    /// `arrival` (true time) read by a receiver whose clock is `skew` ns ahead.
    fn feed(f: &mut BacklogFilter, sent: u64, arrival: u64, skew: i64) -> Backlog {
        f.check(sent, arrival.checked_add_signed(skew).unwrap())
    }

    /// Steady operation for `n` ticks from tick `from`: transit 80 µs + jitter < 1 ms.
    fn steady(f: &mut BacklogFilter, from: u64, n: u64, skew: i64, jitter: &mut Jitter) -> u64 {
        let mut skipped = 0;
        for k in from..from + n {
            let sent = T0 + k * P;
            if feed(f, sent, sent + 80_000 + jitter.next(MS), skew) != Backlog::Answer {
                skipped += 1;
            }
        }
        skipped
    }

    const SKEWS: [i64; 3] = [0, 5_000_000_000, -5_000_000_000];

    #[test]
    fn steady_arrivals_skip_nothing() {
        for skew in SKEWS {
            let mut f = BacklogFilter::new(Duration::from_nanos(P), false);
            assert_eq!(steady(&mut f, 0, 10_000, skew, &mut Jitter(1)), 0, "skew {skew}");
            assert_eq!(f.skipped(), 0);
        }
    }

    /// The receiver is descheduled for 20 ms: the 10 States sent meanwhile arrive back to
    /// back when it resumes, `phase` ns after the newest was sent.
    fn burst_after_a_receiver_stall(skew: i64, phase: u64) -> Vec<Backlog> {
        let mut f = BacklogFilter::new(Duration::from_nanos(P), false);
        let mut jitter = Jitter(7);
        assert_eq!(steady(&mut f, 0, 1000, skew, &mut jitter), 0);
        // Ticks 1000..1010 are sent while it is stalled; it resumes after the last.
        let resume = T0 + 1009 * P + phase;
        let verdicts: Vec<Backlog> = (1000..1010)
            .enumerate()
            .map(|(i, k)| feed(&mut f, T0 + k * P, resume + i as u64 * 20_000, skew))
            .collect();
        // Afterwards it keeps up again: nothing more skipped.
        assert_eq!(steady(&mut f, 1010, 1000, skew, &mut jitter), 0);
        verdicts
    }

    #[test]
    fn a_burst_after_a_stall_of_the_receiver_is_skipped_but_its_newest_state() {
        for skew in SKEWS {
            // Resuming just before the next tick: 9 skipped, the newest answered.
            let v = burst_after_a_receiver_stall(skew, 1_900_000);
            assert_eq!(v.iter().filter(|b| **b != Backlog::Answer).count(), 9, "skew {skew}: {v:?}");
            assert_eq!(v[9], Backlog::Answer);
            assert!(matches!(v[0], Backlog::Skip { late_ns } if late_ns > 17 * MS), "{v:?}");
            // Resuming just after the newest was sent: the one before it had been overtaken
            // by less than 1.5 periods and is answered too.
            let v = burst_after_a_receiver_stall(skew, 100_000);
            assert_eq!(v.iter().filter(|b| **b != Backlog::Answer).count(), 8, "skew {skew}: {v:?}");
            assert_eq!(&v[8..], [Backlog::Answer, Backlog::Answer]);
        }
    }

    #[test]
    fn a_stall_of_the_hardware_skips_nothing() {
        for skew in SKEWS {
            let mut f = BacklogFilter::new(Duration::from_nanos(P), false);
            let mut jitter = Jitter(3);
            assert_eq!(steady(&mut f, 0, 1000, skew, &mut jitter), 0);
            // The hardware sends nothing for 20 ms (its simulated time pauses); its schedule
            // restarts and each State is stamped as it goes out, so each arrives promptly.
            assert_eq!(steady(&mut f, 1010, 1000, skew, &mut jitter), 0, "skew {skew}");
            // A stall of 5 s, longer than the window: the same.
            assert_eq!(steady(&mut f, 4500, 1000, skew, &mut jitter), 0, "skew {skew}");
            // Stalled between stamping a State and sending it: that one State at most.
            let sent = T0 + 5500 * P;
            assert!(matches!(feed(&mut f, sent, sent + 20 * MS, skew), Backlog::Skip { .. }));
            let sent = T0 + 5501 * P + 20 * MS;
            assert_eq!(feed(&mut f, sent, sent + 100_000, skew), Backlog::Answer);
            assert_eq!(steady(&mut f, 5512, 1000, skew, &mut jitter), 0);
        }
    }

    #[test]
    fn a_backlog_behind_a_stall_longer_than_the_window_is_still_skipped() {
        let mut f = BacklogFilter::new(Duration::from_nanos(P), false);
        let mut jitter = Jitter(5);
        assert_eq!(steady(&mut f, 0, 1000, 0, &mut jitter), 0);
        // Stalled 5 s; of the States queued, the 50 newest are still there on resume.
        let resume = T0 + 3500 * P + 1_500_000;
        let answered: Vec<u64> = (3451..=3500)
            .filter(|k| f.check(T0 + k * P, resume + (k - 3451) * 10_000) == Backlog::Answer)
            .collect();
        assert_eq!(answered, [3500]);
    }

    #[test]
    fn without_sent_ns_or_in_lockstep_nothing_is_skipped() {
        let mut unstamped = BacklogFilter::new(Duration::from_nanos(P), false);
        let mut lockstep = BacklogFilter::new(Duration::from_nanos(P), true);
        for k in 0..1000 {
            let sent = T0 + k * P;
            assert_eq!(unstamped.check(0, sent + 80_000), Backlog::Answer);
            assert_eq!(lockstep.check(sent, sent + 80_000), Backlog::Answer);
        }
        // A burst of old States (for lockstep: one State republished every 50 ms while
        // the hardware waits, with its first stamp).
        for i in 0..10 {
            assert_eq!(unstamped.check(0, T0 + 3000 * P + i * 10_000), Backlog::Answer);
            assert_eq!(lockstep.check(T0 + 1000 * P, T0 + 1000 * P + i * 50 * MS), Backlog::Answer);
        }
        assert_eq!((unstamped.skipped(), lockstep.skipped()), (0, 0));
        // A State republished with its stamp (a lockstep hardware waiting) turns the rule
        // off for good, whatever the filter was made for.
        let mut f = BacklogFilter::new(Duration::from_nanos(P), false);
        assert_eq!(f.check(T0, T0 + 80_000), Backlog::Answer);
        assert_eq!(f.check(T0, T0 + 50 * MS), Backlog::Answer, "the republication");
        assert_eq!(f.check(T0 + P, T0 + P + 20 * MS), Backlog::Answer, "late, but nothing newer behind it in lockstep");
        // So does a filter for an unusable rate; a usable one skips the old State.
        for rate in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            let mut f = BacklogFilter::for_rate(rate, false);
            assert_eq!(f.check(T0, T0 + 80_000), Backlog::Answer);
            assert_eq!(f.check(T0 + P, T0 + P + 80 * MS), Backlog::Answer, "rate {rate}");
        }
        let mut f = BacklogFilter::for_rate(500.0, false);
        assert_eq!(f.check(T0, T0 + 80_000), Backlog::Answer);
        assert!(matches!(f.check(T0 + P, T0 + P + 80 * MS), Backlog::Skip { .. }));
    }

    #[test]
    fn a_clock_step_costs_one_state_at_most_and_drift_none() {
        for step in [100 * MS as i64, -100 * MS as i64, 3_600_000 * MS as i64] {
            let mut f = BacklogFilter::new(Duration::from_nanos(P), false);
            let mut jitter = Jitter(11);
            assert_eq!(steady(&mut f, 0, 1000, 0, &mut jitter), 0);
            // The receiver's clock steps: every State now seems `step` later.
            assert!(steady(&mut f, 1000, 3000, step, &mut jitter) <= 1, "step {step}");
        }
        // The hardware's clock steps back an hour: the same, seen from the other side.
        let mut f = BacklogFilter::new(Duration::from_nanos(P), false);
        let mut jitter = Jitter(13);
        assert_eq!(steady(&mut f, 0, 1000, 0, &mut jitter), 0);
        let mut skipped = 0;
        for k in 1000..4000 {
            let true_sent = T0 + k * P;
            skipped += u64::from(f.check(true_sent - 3_600_000 * MS, true_sent + 80_000 + jitter.next(MS)) != Backlog::Answer);
        }
        assert!(skipped <= 1, "{skipped}");
        // The receiver's clock runs 100 ppm fast (or slow) for a minute.
        for ppm in [100i64, -100] {
            let mut f = BacklogFilter::new(Duration::from_nanos(P), false);
            let mut jitter = Jitter(17);
            let mut skipped = 0;
            for k in 0..30_000u64 {
                let sent = T0 + k * P;
                let drift = (k * P) as i64 * ppm / 1_000_000;
                skipped += u64::from(feed(&mut f, sent, sent + 80_000 + jitter.next(MS), drift) != Backlog::Answer);
            }
            assert_eq!(skipped, 0, "{ppm} ppm");
        }
    }

    #[test]
    fn an_overloaded_receiver_answers_the_newest_it_can() {
        // Each answer takes 3 ms (longer than the 2 ms period), a skip nothing: it answers
        // about two States of three, none more than 1.5 periods late, and never falls behind.
        let mut f = BacklogFilter::new(Duration::from_nanos(P), false);
        let mut busy_until = 0;
        let mut answered = 0;
        for k in 0..1000u64 {
            let sent = T0 + k * P;
            let arrival = (sent + 80_000).max(busy_until);
            if f.check(sent, arrival) == Backlog::Answer {
                busy_until = arrival + 3 * MS;
                answered += 1;
                assert!(arrival - sent < 4 * MS, "State {k} answered {} ms late", (arrival - sent) / MS);
            }
        }
        assert!((500..=800).contains(&answered), "{answered}");
    }
}
