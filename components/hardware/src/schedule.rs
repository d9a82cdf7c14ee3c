//! A realtime adapter's tick deadlines and the restart rule (docs/ARCHITECTURE.md §8,
//! "Schedule restart").
//!
//! Tick k + 1 is due one period after tick k was due. A tick that starts more than a period
//! after its deadline (the machine stalled the process) starts the schedule over from now
//! instead of catching up with a burst of ticks that no controller could answer in time:
//! the adapter's time pauses with it.

use std::time::{Duration, Instant};

/// Deadlines one period apart, restarted after a stall. Time comes in as an argument.
#[derive(Debug, Clone)]
pub struct TickSchedule {
    period: Duration,
    /// When the Command answering the State just published is due: the next tick's start.
    deadline: Instant,
    /// Restarts so far.
    restarts: u64,
}

/// A tick that started more than a period late.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LateStart {
    /// The tick that started late.
    pub tick: u64,
    /// How late it started, after its deadline.
    pub late: Duration,
    /// Restarts so far, this one included.
    pub restarts: u64,
}

impl LateStart {
    /// Whether this restart is logged: the first five, then every hundredth.
    pub fn logged(&self) -> bool {
        self.restarts <= 5 || self.restarts.is_multiple_of(100)
    }
}

impl std::fmt::Display for LateStart {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "tick {} started {:.1} ms late; the schedule restarts from now ({} so far)", self.tick, self.late.as_secs_f64() * 1e3, self.restarts)
    }
}

impl TickSchedule {
    /// A schedule whose first tick starts at `start`.
    pub fn new(start: Instant, period: Duration) -> Self {
        TickSchedule { period, deadline: start, restarts: 0 }
    }

    /// Moves on by one period after a State is published and returns the new deadline:
    /// when the Command answering it is due, the start of the next tick.
    pub fn next_deadline(&mut self) -> Instant {
        self.deadline += self.period;
        self.deadline
    }

    /// The current deadline.
    pub fn deadline(&self) -> Instant {
        self.deadline
    }

    /// The restart rule for `tick`, starting at `now`: more than a period after the
    /// deadline restarts the schedule from `now`.
    pub fn start_tick(&mut self, now: Instant, tick: u64) -> Option<LateStart> {
        if now > self.deadline + self.period {
            self.restarts += 1;
            let late = now - self.deadline;
            self.deadline = now;
            Some(LateStart { tick, late, restarts: self.restarts })
        } else {
            None
        }
    }

    /// Restarts so far.
    pub fn restarts(&self) -> u64 {
        self.restarts
    }

    /// The period.
    pub fn period(&self) -> Duration {
        self.period
    }
}
