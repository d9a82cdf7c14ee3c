//! The rules every Strata hardware adapter obeys, as a pure machine: no zenoh, no threads,
//! no clock reads (time comes in as an argument).
//!
//! An adapter (the simulated LWR-IV of strata-lwr-sim, or a real arm) is a thin shell
//! around two values:
//!
//! - [`HardwareRules`] decides, tick by tick, which Command is applied, which are refused,
//!   when the watchdog holds, and which flags the next State carries
//!   (docs/ARCHITECTURE.md §2 and §7), and, if the adapter sets one
//!   ([`SpringEnergyBound`]), bounds the energy ½ (q_v − q)ᵀ K (q_v − q) of its
//!   controller's spring;
//! - [`TickSchedule`] keeps a realtime adapter's deadlines and restarts them from now after
//!   a stall (docs/ARCHITECTURE.md §8).
//!
//! One tick of a shell:
//!
//! ```text
//! now = rules.state_header(saturated, q)        // seq, command_seq, flags at this tick
//! publish State(seq) with now.measured_under(decided) and the set point its motion ran
//!     under; decided = now                       // one instant (StateHeader::measured_under)
//! deadline = schedule.next_deadline()            // realtime: when Command(seq) is due
//! for every Command received until the deadline (lockstep: until rules.has_command()):
//!     log rules.command(payload).log_line()
//! realtime: log schedule.start_tick(now, seq + 1) if it says so
//! applied = rules.end_tick()                     // q_v to hand to the controller; seq += 1
//! log applied.watchdog
//! ```
//!
//! The machine returns the log lines without the adapter's prefix; the shell prints them
//! as `"<adapter>: <line>"`.

mod rules;
mod schedule;

pub use rules::{
    check_command, check_max_spring_energy, spring_energy, Applied, FollowEvent, HardwareRules, Refusal, RulesConfig, SpringEnergyBound, StateHeader, Verdict,
    WatchdogEvent, DEFAULT_MAX_LAG, DEFAULT_WATCHDOG,
};
pub use schedule::{LateStart, TickSchedule};
