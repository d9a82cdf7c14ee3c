//! `strata combiner` end to end: router + `strata lwr-sim --lockstep` + combiner + task
//! processes over real zenoh on loopback. The test listens, sends signals to processes and
//! publishes bad contributions itself.

mod common;

use common::{Ev, Recorder, Set};
use std::collections::BTreeMap;
use std::time::{Duration, Instant};
use strata_schemas::{Command, Contribution, Matrix, Status};

const LONG: Duration = Duration::from_secs(120);
const Q0: [f64; 7] = [0.0, 0.6, 0.0, -1.2, 0.0, 0.8, 0.0];

fn list(v: &[f64]) -> String {
    format!("[{}]", v.iter().map(|x| format!("{x:?}")).collect::<Vec<_>>().join(", "))
}

const HOLD: &str = "id = \"hold\"\npriority = 1\ntype = \"pose\"\ngain = 5.0\n[subspace]\naxes = [0, 1, 2]\n[desired]\nbase = \"initial\"\n";

fn mover() -> String {
    let target: Vec<f64> = Q0.iter().zip([0.6, 0.0, 0.6, 0.0, 0.6, 0.0, 0.6]).map(|(a, b)| a + b).collect();
    format!("id = \"mover\"\npriority = 2\ntype = \"joint_position\"\ngain = 1.0\n[desired]\nbase = {}\n", list(&target))
}

/// Router, lockstep simulator, the tasks, then the lockstep combiner with `combiner_args`.
/// Returns the set, the recorder and the index of each task process.
fn start(test: &str, tasks: &[(&str, String)], combiner_args: &[&str]) -> (Set, Recorder, strata_bus::Bus, BTreeMap<String, usize>) {
    let mut set = Set::start(test);
    let bus = set.client();
    let rec = Recorder::new(&bus);
    set.sim(&Q0, &["--lockstep"]);
    let mut index = BTreeMap::new();
    for (id, text) in tasks {
        let file = set.file(&format!("{id}.toml"), text);
        index.insert(id.to_string(), set.spawn(&format!("task-{id}"), "task", &["--config", &file]));
    }
    let ids: Vec<&str> = tasks.iter().map(|(id, _)| *id).collect();
    rec.wait_alive(&ids, Duration::from_secs(30));
    let mut args = vec!["--lockstep"];
    args.extend_from_slice(combiner_args);
    set.spawn("combiner", "combiner", &args);
    (set, rec, bus, index)
}

fn listed(status: &Status, id: &str) -> bool {
    status.tasks.iter().any(|t| t.task_id == id)
}

/// Largest cycle-to-cycle change of q̇_v over the commands with seq in `range`, and the
/// seq of the command where it happened.
fn largest_step(commands: &BTreeMap<u64, Command>, range: std::ops::Range<u64>) -> (f64, u64) {
    let mut worst = (0.0_f64, 0);
    for k in range.start + 1..range.end {
        if let (Some(a), Some(b)) = (commands.get(&(k - 1)), commands.get(&k)) {
            let step = common::max_diff(&a.qdot_v, &b.qdot_v);
            if step > worst.0 {
                worst = (step, k);
            }
        }
    }
    worst
}

struct ChangeRun {
    /// State answered by the mover's first contribution, and by its last one.
    first: u64,
    last: u64,
    /// Largest cycle-to-cycle |Δq̇_v| around the add and the removal, and where.
    add: (f64, u64),
    remove: (f64, u64),
    qdot_at_kill: f64,
}

/// Runs `hold` alone, starts `mover` at State 200 (a task added at runtime), SIGKILLs it
/// 400 cycles after its first contribution, follows 300 more cycles.
fn change_run(test: &str, blend: &str) -> ChangeRun {
    let (mut set, rec, _bus, _) = start(test, &[("hold", HOLD.into())], &["--blend-s", blend, "--status-hz", "2000"]);
    let mut commands: BTreeMap<u64, Command> = BTreeMap::new();
    let mut first: Option<u64> = None;
    let mut last_mover = 0u64;
    fn record(ev: &Ev, commands: &mut BTreeMap<u64, Command>, first: &mut Option<u64>, last_mover: &mut u64) {
        match ev {
            Ev::Command(c) => {
                commands.insert(c.seq, c.clone());
            }
            Ev::Contribution(id, c) if id == "mover" => {
                *first = Some(first.map_or(c.state_seq, |f| f.min(c.state_seq)));
                *last_mover = (*last_mover).max(c.state_seq);
            }
            _ => {}
        }
    }
    rec.until("State 200", LONG, |_, ev| {
        record(ev, &mut commands, &mut first, &mut last_mover);
        matches!(ev, Ev::State(s) if s.seq >= 200).then_some(())
    });
    let file = set.file("mover.toml", &mover());
    let mover_proc = set.spawn("task-mover", "task", &["--config", &file]);
    rec.until("400 cycles of the mover", LONG, |_, ev| {
        record(ev, &mut commands, &mut first, &mut last_mover);
        matches!(ev, Ev::State(s) if first.is_some_and(|f| s.seq >= f + 400)).then_some(())
    });
    set.proc(mover_proc).signal("KILL");
    // Until 300 cycles after the kill; the first Status after Command(L + 3) must not list it.
    let mut removal_checked = false;
    let mut newest = 0u64;
    let mut misses = 0u64;
    let mut after_kill = false;
    rec.until("300 cycles after the kill", LONG, |_, ev| {
        record(ev, &mut commands, &mut first, &mut last_mover);
        match ev {
            Ev::Command(c) => {
                newest = newest.max(c.seq);
                after_kill = true;
            }
            Ev::Status(s) => {
                misses = s.deadline_misses;
                if !removal_checked && after_kill && newest >= last_mover + 3 {
                    assert!(!listed(s, "mover"), "mover still listed after Command({newest}), last contribution for {last_mover}");
                    assert!(listed(s, "hold"), "hold left the stack: {s:?}");
                    removal_checked = true;
                }
            }
            _ => {}
        }
        (removal_checked && newest >= last_mover + 300).then_some(())
    });
    assert_eq!(misses, 0, "the combiner waited out a deadline (join or removal not seen at once)");
    for name in ["lwr-sim", "task-hold", "combiner"] {
        let p = set.procs.iter_mut().find(|p| p.name == name).unwrap();
        assert!(p.running(), "{name} stopped");
    }
    let (f, l) = (first.unwrap(), last_mover);
    // The observer may miss a sample under load (publishers drop rather than block); the
    // step measure below only uses consecutive Commands it saw.
    let seen = (0..l + 300).filter(|k| commands.contains_key(k)).count() as u64;
    assert!(seen * 100 >= (l + 300) * 98, "saw only {seen} of {} Commands", l + 300);
    let qdot_at_kill = commands[&l].qdot_v.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
    ChangeRun { first: f, last: l, add: largest_step(&commands, f - 50..f + 300), remove: largest_step(&commands, l - 50..l + 300), qdot_at_kill }
}

#[test]
fn a_task_added_at_runtime_and_then_sigkilled_joins_and_leaves_within_3_cycles_smoothly() {
    let blended = change_run("change-blend", "0.3");
    let jump = change_run("change-noblend", "0");
    // Without blending the largest step is where the stack changed.
    let (add_gap, remove_gap) = (jump.add.1 - jump.first, jump.remove.1 - jump.last);
    let (add_ratio, remove_ratio) = (jump.add.0 / blended.add.0, jump.remove.0 / blended.remove.0);
    println!(
        "added: first contribution for State {}, in the stack {add_gap} cycle(s) later; largest |Δq̇_v| per cycle {:.2e} blended, {:.2e} not (×{add_ratio:.0})",
        jump.first, blended.add.0, jump.add.0
    );
    println!(
        "SIGKILLed after State {} (q̇_v up to {:.3} rad/s): out of the stack {remove_gap} cycle(s) later; largest |Δq̇_v| per cycle {:.2e} blended, {:.2e} not (×{remove_ratio:.0})",
        jump.last, blended.qdot_at_kill, blended.remove.0, jump.remove.0
    );
    assert!(add_gap <= 3, "took effect {add_gap} cycles after its first contribution");
    assert!(remove_gap <= 3, "removed {remove_gap} cycles after its last contribution");
    assert!(blended.qdot_at_kill > 0.05, "the mover was not moving much: {}", blended.qdot_at_kill);
    assert!(add_ratio >= 10.0 && remove_ratio >= 10.0, "blending only ×{add_ratio:.1} (add), ×{remove_ratio:.1} (remove)");
}

#[test]
fn sigstop_drops_a_hung_task_after_max_age_and_sigcont_takes_it_back() {
    let (mut set, rec, _bus, index) =
        start("stop-cont", &[("hold", HOLD.into()), ("mover", mover())], &["--max-age", "2", "--lockstep-timeout-ms", "200", "--status-hz", "200"]);
    rec.until("State 200", LONG, |_, ev| matches!(ev, Ev::State(s) if s.seq >= 200).then_some(()));
    let mover_proc = index["mover"];
    set.proc(mover_proc).signal("STOP");
    let stopped_at = Instant::now();
    let mut last_age = 0;
    let dropped = rec.until("the hung task dropped", Duration::from_secs(20), |at, ev| match ev {
        Ev::Status(s) if s.deadline_misses >= 1 && !listed(s, "mover") => Some((*at, s.clone())),
        Ev::Status(s) => {
            if let Some(t) = s.tasks.iter().find(|t| t.task_id == "mover") {
                last_age = t.age_cycles;
            }
            None
        }
        _ => None,
    });
    assert!(listed(&dropped.1, "hold"));
    assert!(last_age <= 2, "listed with age {last_age} > max_age");
    // The rest goes on without it.
    let before = dropped.1.cycles;
    let later = rec.until("cycles without the hung task", Duration::from_secs(20), |_, ev| match ev {
        Ev::Status(s) if s.cycles >= before + 200 => Some(s.clone()),
        _ => None,
    });
    assert!(!listed(&later, "mover") && listed(&later, "hold"));
    set.proc(mover_proc).signal("CONT");
    let back = rec.until("the task back after SIGCONT", Duration::from_secs(20), |_, ev| match ev {
        Ev::Status(s) if listed(s, "mover") => Some(s.clone()),
        _ => None,
    });
    let mut listed_count = 0;
    rec.until("the task staying", Duration::from_secs(20), |_, ev| match ev {
        Ev::Status(s) => {
            assert!(listed(s, "mover"), "dropped again: {s:?}");
            listed_count += 1;
            (listed_count >= 10).then_some(())
        }
        _ => None,
    });
    println!(
        "SIGSTOP: dropped {:.0} ms later (deadline misses {}), {} cycles without it, back after SIGCONT at cycle {} with {} misses",
        (dropped.0 - stopped_at).as_secs_f64() * 1e3,
        dropped.1.deadline_misses,
        later.cycles - before,
        back.cycles,
        back.deadline_misses
    );
    for p in set.procs.iter_mut() {
        assert!(p.running(), "{} stopped", p.name);
    }
}

fn contribution(id: &str, seq: u64, rows: u32, cols: u32) -> Contribution {
    Contribution { task_id: id.into(), priority: 3, state_seq: seq, a: Matrix::zeros(rows, cols), lambda: vec![0.0; rows as usize], error_norm: 0.0 }
}

#[test]
fn malformed_payloads_nans_and_wrong_dimensions_are_refused_and_counted() {
    let joints =
        format!("id = \"joints\"\npriority = 1\ntype = \"joint_position\"\ngain = 1.0\n[desired]\nbase = {}\n", list(&[0.1, 0.5, 0.1, -1.0, 0.1, 0.7, 0.1]));
    let (mut set, rec, bus, _) = start("malformed", &[("joints", joints)], &["--status-hz", "100"]);
    let evil = bus.publisher::<Contribution>(&bus.keys().task("evil")).unwrap();
    let twin = bus.publisher::<Contribution>(&bus.keys().task("joints")).unwrap();
    let expected = [
        ("evil", "malformed"),
        ("evil", "non-finite"),
        ("evil", "wrong n"),
        ("evil", "priority 0"),
        ("evil", "inconsistent id"),
        ("evil", "shape"),
        ("joints", "duplicate id"),
    ];
    let mut seq = 0;
    let mut last_put = Instant::now() - Duration::from_secs(1);
    let status = rec.until("every refusal counted", Duration::from_secs(60), |_, ev| {
        match ev {
            Ev::State(s) => seq = s.seq,
            Ev::Contribution(id, c) if id == "joints" && c.error_norm != 12345.0 => {
                // Another publisher of "joints", answering the same State differently.
                let mut copy = c.clone();
                copy.lambda[0] += 0.01;
                copy.error_norm = 12345.0;
                twin.put(&copy).unwrap();
            }
            Ev::Status(s) => {
                let all = expected
                    .iter()
                    .all(|(task, cat)| s.rejected.iter().any(|r| r.task_id == *task && r.reason.starts_with(cat)));
                if all && s.cycles > 10 {
                    return Some(s.clone());
                }
            }
            _ => {}
        }
        if last_put.elapsed() > Duration::from_millis(50) {
            last_put = Instant::now();
            // A Contribution header of this build's version, then a body cut short.
            let [v0, v1] = strata_schemas::SCHEMA_VERSION.to_le_bytes();
            evil.put_raw(vec![v0, v1, 3, 0xff, 0xff]).unwrap();
            evil.put_raw(b"not a payload at all".to_vec()).unwrap();
            let mut nan = contribution("evil", seq, 1, 7);
            nan.lambda[0] = f64::NAN;
            evil.put(&nan).unwrap();
            evil.put(&contribution("evil", seq, 2, 6)).unwrap();
            let mut zero = contribution("evil", seq, 1, 7);
            zero.priority = 0;
            evil.put(&zero).unwrap();
            evil.put(&contribution("someone-else", seq, 1, 7)).unwrap();
            let mut shape = contribution("evil", seq, 2, 7);
            shape.a.data.pop();
            evil.put(&shape).unwrap();
        }
        None
    });
    for r in &status.rejected {
        println!("refused {} × {}: {}", r.count, r.task_id, r.reason);
    }
    assert_eq!(status.rejected_total, status.rejected.iter().map(|r| r.count).sum::<u64>());
    assert_eq!(status.tasks.iter().map(|t| t.task_id.as_str()).collect::<Vec<_>>(), ["joints"], "evil never joined");
    // Nothing stopped: the loop still turns.
    let cycles = status.cycles;
    rec.until("more cycles", Duration::from_secs(20), |_, ev| matches!(ev, Ev::Status(s) if s.cycles > cycles + 100).then_some(()));
    for p in set.procs.iter_mut() {
        assert!(p.running(), "{} stopped", p.name);
    }
    let log = set.procs.iter().find(|p| p.name == "combiner").unwrap().log_text();
    assert!(log.contains("task evil: refused (non-finite): lambda[0] is NaN"), "{log}");
    assert!(log.contains("task joints: refused (duplicate id)"), "{log}");
}

/// The Table II circle and joint tasks from deploy/tasks, lockstep: the Commands seen for
/// States 0..n, by seq. The observer's subscription may drop a sample under load (the
/// publishers drop rather than block); the hardware does not miss any, since lockstep
/// resends on every republished State, so a gap here is not a difference in behaviour.
fn lockstep_commands(test: &str, n: u64) -> BTreeMap<u64, Command> {
    let root = env!("CARGO_MANIFEST_DIR");
    let circle = std::fs::read_to_string(format!("{root}/deploy/tasks/table2_circle.toml")).unwrap();
    let joints = std::fs::read_to_string(format!("{root}/deploy/tasks/table2_joints.toml")).unwrap();
    // Every task named, and no timeout that a loaded machine could hit: deterministic.
    let args = ["--expect", "circle", "--expect", "joints_zero", "--lockstep-timeout-ms", "60000"];
    let (_set, rec, _bus, _) = start(test, &[("circle", circle), ("joints_zero", joints)], &args);
    let mut out: BTreeMap<u64, Command> = BTreeMap::new();
    rec.until("the commands", LONG, |_, ev| {
        if let Ev::Command(c) = ev {
            if let Some(prev) = out.get(&c.seq) {
                assert_eq!(prev, c, "a repeated Command differs");
            }
            if c.seq < n {
                out.insert(c.seq, c.clone());
            }
            return (c.seq + 1 >= n).then_some(());
        }
        None
    });
    out
}

#[test]
fn the_same_lockstep_set_run_twice_gives_bit_identical_command_streams() {
    let n = 1000;
    let a = lockstep_commands("determinism-1", n);
    let b = lockstep_commands("determinism-2", n);
    let common_seqs: Vec<u64> = a.keys().filter(|k| b.contains_key(k)).copied().collect();
    assert!(common_seqs.len() as u64 >= n * 95 / 100, "only {} of {n} Commands observed in both runs", common_seqs.len());
    assert!(a.contains_key(&0) && b.contains_key(&0));
    let bits = |c: &Command| c.q_v.iter().chain(&c.qdot_v).map(|x| x.to_bits()).collect::<Vec<u64>>();
    let moved = common::max_diff(&a[common_seqs.last().unwrap()].q_v, &a[&0].q_v);
    println!("{} of {n} Commands observed in both runs, bit-identical; q_v moved up to {moved:.3} rad", common_seqs.len());
    assert!(moved > 1e-3, "nothing moved");
    for k in &common_seqs {
        assert_eq!(bits(&a[k]), bits(&b[k]), "Command {k} differs between the runs");
    }
}

/// The combiner's TaskErrors name every contribution it combined, once, with the error
/// norm the task sent, up to its last cycle: the entries of the cycles after the last
/// Status go out as it is stopped (SIGTERM), before its session closes.
#[test]
fn task_errors_hold_every_combined_contribution_once_up_to_the_combiners_last_cycle() {
    let (mut set, rec, _bus, _) = start("task-errors", &[("hold", HOLD.into()), ("mover", mover())], &["--status-hz", "10"]);
    let combiner = set.procs.len() - 1;
    #[derive(Default)]
    struct Seen {
        /// (task, State seq) → the bits of the error norm it sent, and of each entry logged.
        sent: BTreeMap<(String, u64), u64>,
        logged: BTreeMap<(String, u64), Vec<u64>>,
        commands: Vec<u64>,
        messages: Vec<u64>,
    }
    impl Seen {
        fn on(&mut self, ev: &Ev) {
            match ev {
                Ev::Contribution(id, c) => {
                    self.sent.entry((id.clone(), c.state_seq)).or_insert(c.error_norm.to_bits());
                }
                Ev::Command(c) => self.commands.push(c.seq),
                Ev::TaskErrors(t) => {
                    assert!(t.check().is_ok(), "{t:?}");
                    assert_eq!(t.combiner_id, "main");
                    self.messages.push(t.seq);
                    for e in &t.entries {
                        self.logged
                            .entry((t.task_ids[e.task as usize].clone(), e.state_seq))
                            .or_default()
                            .push(e.error_norm.to_bits());
                    }
                }
                _ => {}
            }
        }
    }
    let mut seen = Seen::default();
    rec.until("300 Commands", LONG, |_, ev| {
        seen.on(ev);
        seen.commands.iter().any(|&k| k >= 300).then_some(())
    });
    // Stopped mid-run: its last cycles are in no Status-period message yet.
    assert_eq!(set.proc(combiner).terminate(Duration::from_secs(10)), Some(0), "combiner exit status on SIGTERM");
    // The hardware repeats its State while it waits: read for a second, not until quiet.
    let until = Instant::now() + Duration::from_secs(1);
    while let Ok((_, ev)) = rec.rx.recv_timeout(until.saturating_duration_since(Instant::now())) {
        seen.on(&ev);
    }
    let Seen { sent, logged, commands, messages } = seen;
    let last = *commands.iter().max().unwrap();
    assert!(messages.windows(2).all(|w| w[1] == w[0] + 1), "TaskErrors seq {messages:?}");
    for id in ["hold", "mover"] {
        for k in 0..=last {
            let key = (id.to_owned(), k);
            assert_eq!(logged.get(&key).map(Vec::len), Some(1), "{id}'s contribution to State {k} (the last Command answers {last}): {:?}", logged.get(&key));
            assert_eq!(logged[&key][0], sent[&key], "{id} at State {k}: the error norm logged is not the one sent");
        }
    }
    assert!(logged.keys().all(|(_, k)| *k <= last), "an entry for a State no Command answered");
    println!("{} TaskErrors for {} cycles of two tasks, the last entries sent on SIGTERM", messages.len(), last + 1);
}

#[test]
fn realtime_mode_drives_a_task_reports_status_at_10_hz_and_stops_cleanly_on_sigterm() {
    let mut set = Set::start("realtime");
    let bus = set.client();
    let rec = Recorder::new(&bus);
    set.sim(&Q0, &[]);
    let target = [0.2, 0.5, 0.1, -1.1, 0.1, 0.7, 0.1];
    let text = format!("id = \"joints\"\npriority = 1\ntype = \"joint_position\"\ngain = 2.0\n[desired]\nbase = {}\n", list(&target));
    let file = set.file("joints.toml", &text);
    let task = set.spawn("task-joints", "task", &["--config", &file]);
    rec.wait_alive(&["joints"], Duration::from_secs(30));
    let combiner = set.spawn("combiner", "combiner", &[]);
    let mut statuses: Vec<(Instant, Status)> = Vec::new();
    let state = rec.until("q_v at the target in realtime", Duration::from_secs(60), |at, ev| match ev {
        Ev::Status(s) => {
            statuses.push((*at, s.clone()));
            None
        }
        Ev::State(s) if common::max_diff(&s.q_v, &target) < 1e-3 && statuses.len() > 20 => Some(s.clone()),
        _ => None,
    });
    let span = (statuses.last().unwrap().0 - statuses[0].0).as_secs_f64();
    let rate = (statuses.len() - 1) as f64 / span;
    let last = &statuses.last().unwrap().1;
    println!(
        "realtime: target reached at {:.2} s; {} cycles, {} deadline misses, latency {:.0} µs, compute {:.0} µs; Status at {rate:.1} Hz",
        state.time,
        last.cycles,
        last.deadline_misses,
        last.latency_ns as f64 / 1e3,
        last.compute_ns as f64 / 1e3
    );
    assert!(rate >= 10.0, "Status at {rate:.1} Hz");
    // Realtime on a shared machine: the task may age out for a cycle now and then, but it
    // is in the stack nearly all the time.
    let listed_share = statuses.iter().filter(|(_, s)| listed(s, "joints")).count() as f64 / statuses.len() as f64;
    assert!(listed_share > 0.8, "the task was listed in only {:.0} % of the Status messages", listed_share * 100.0);
    assert_eq!(set.proc(combiner).terminate(Duration::from_secs(10)), Some(0), "combiner exit status on SIGTERM");
    assert_eq!(set.proc(task).terminate(Duration::from_secs(10)), Some(0), "task exit status on SIGTERM");
    assert!(set.procs[combiner].log_text().contains("stopped after"));
}
