//! The realtime schedule's restart rule, with instants handed in by hand.

use std::time::{Duration, Instant};
use strata_hardware::{LateStart, TickSchedule};

const PERIOD: Duration = Duration::from_millis(2);

fn ms(x: u64) -> Duration {
    Duration::from_millis(x)
}

#[test]
fn deadlines_are_one_period_apart() {
    let t0 = Instant::now();
    let mut s = TickSchedule::new(t0, PERIOD);
    assert_eq!(s.next_deadline(), t0 + ms(2));
    assert_eq!(s.start_tick(t0 + ms(2), 1), None);
    assert_eq!(s.next_deadline(), t0 + ms(4));
    assert_eq!(s.deadline(), t0 + ms(4));
}

#[test]
fn a_tick_less_than_a_period_late_keeps_the_schedule() {
    let t0 = Instant::now();
    let mut s = TickSchedule::new(t0, PERIOD);
    s.next_deadline(); // due at 2 ms
                       // Started 1.9 ms late, and exactly one period late: no restart, the next one is due at 4 ms.
    assert_eq!(s.start_tick(t0 + Duration::from_micros(3900), 1), None);
    assert_eq!(s.next_deadline(), t0 + ms(4));
    assert_eq!(s.start_tick(t0 + ms(6), 2), None);
    assert_eq!(s.next_deadline(), t0 + ms(6), "a late tick is followed by a short one");
    assert_eq!(s.restarts(), 0);
}

#[test]
fn a_tick_more_than_a_period_late_restarts_the_schedule_from_now() {
    let t0 = Instant::now();
    let mut s = TickSchedule::new(t0, PERIOD);
    s.next_deadline(); // due at 2 ms
    let stalled = t0 + ms(202); // 200 ms late
    let late = s.start_tick(stalled, 1).expect("restart");
    assert_eq!(late, LateStart { tick: 1, late: ms(200), restarts: 1 });
    assert_eq!(late.to_string(), "tick 1 started 200.0 ms late; the schedule restarts from now (1 so far)");
    // The next tick is due one period after the late start, not 2 ms after t0.
    assert_eq!(s.next_deadline(), stalled + PERIOD);
    assert_eq!(s.start_tick(stalled + PERIOD, 2), None);
    assert_eq!(s.restarts(), 1);
    // Just over a period late is a restart too.
    let due = s.next_deadline();
    let late = s.start_tick(due + PERIOD + Duration::from_nanos(1), 3).expect("restart");
    assert_eq!((late.restarts, late.late), (2, PERIOD + Duration::from_nanos(1)));
}

#[test]
fn restarts_are_logged_five_times_then_every_hundredth() {
    let t0 = Instant::now();
    let mut s = TickSchedule::new(t0, PERIOD);
    let mut logged = Vec::new();
    let mut now = t0;
    for tick in 1..=300 {
        s.next_deadline();
        now += ms(10);
        let late = s.start_tick(now, tick).expect("10 ms late every tick");
        if late.logged() {
            logged.push(late.restarts);
        }
    }
    assert_eq!(logged, vec![1, 2, 3, 4, 5, 100, 200, 300]);
}
