//! Opening unknown doors and drawers (Table VI, section VI-e) with `strata run
//! --lockstep`: router, simulated LWR-IV, the constraint estimator, the four Table VI
//! tasks and the combiner as real processes. The figures come from the run's
//! metrics.json and mechanism.csv, which the launcher computes from the simulator's
//! Truth (never seen by the controller) and the scene config.

mod common;

use common::Proc;
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::{Duration, Instant};
use strata_bus::{Bus, BusOptions};
use strata_schemas::Truth;

fn dir(test: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("strata-door-drawer-{}-{test}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn deploy(name: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy").join(name).display().to_string()
}

/// One set at a time: the runs are long, the machine small, and sets started at the same
/// moment have been seen to race for a free port.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner())
}

/// `strata run deploy/<set> --lockstep --out <dir>/<name> [extra]`; its metrics.json.
fn run(dir: &Path, set: &str, extra: &[&str]) -> (PathBuf, serde_json::Value) {
    let _one = one_at_a_time();
    let out = dir.join(set.trim_end_matches(".toml"));
    let file = deploy(set);
    let out_s = out.display().to_string();
    let mut args = vec!["run", file.as_str(), "--lockstep", "--out", out_s.as_str()];
    args.extend_from_slice(extra);
    let mut p = Proc::spawn(dir, &format!("run-{set}"), &args);
    let code = p.wait_exit(Duration::from_secs(400));
    assert_eq!(code, Some(0), "strata run {set}: {}", p.log_text());
    let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    (out, m)
}

fn num(m: &serde_json::Value, key: &str) -> f64 {
    m[key].as_f64().unwrap_or_else(|| panic!("metrics.json has no number {key}: {m}"))
}

/// The issue's figures for one run: goal reached within 30 s, estimate error ≤ 10° RMS
/// after the first 2 cm, internal force ≤ 5 N RMS, no joint at its limit.
fn check_opening(set: &str, m: &serde_json::Value, opening_key: &str, goal: f64) {
    let opening = num(m, opening_key);
    let reached = num(m, "opening_goal_reached_s");
    let error = num(m, "estimate_error_rms_deg");
    let internal = num(m, "internal_force_rms_n");
    println!(
        "{set}: {opening_key} {opening:.3} (goal {goal} reached at {reached:.2} s), estimate error {error:.2}° RMS (max {:.2}°), \
         internal force {internal:.2} N RMS (max {:.2} N), grasp force max {:.2} N",
        num(m, "estimate_error_max_deg"),
        num(m, "internal_force_max_n"),
        num(m, "grasp_force_max_n")
    );
    assert_eq!(num(m, "opening_goal"), goal);
    assert!(opening >= goal, "{set}: {opening_key} = {opening} < {goal}");
    assert!(reached <= 30.0, "{set}: goal reached at {reached} s");
    assert!(num(m, "estimate_samples") > 1000.0, "{set}: too few estimates compared: {m}");
    assert!(error <= 10.0, "{set}: estimate error {error}° RMS");
    assert!(internal <= 5.0, "{set}: internal force {internal} N RMS");
    assert_eq!(num(m, "at_joint_limit_cycles"), 0.0, "{set}: a joint reached its limit");
    assert_eq!(num(m, "rejected_inputs"), 0.0);
    assert_eq!(num(m, "hardware_rejected_commands"), 0.0);
}

/// Beyond the paper: the set met the end of its travel and stopped pulling on. The
/// estimator said "at the end" after the goal was reached (the end is past it), no grasp
/// force peak came from it, and the pull went to what holds the mechanism there: over the
/// last 2 s at most `hold_n` along the true direction and no more than when the end was
/// detected (a drawer at its stop: much less; a door at its spring's balance: the same).
fn check_end_stop(set: &str, out: &Path, m: &serde_json::Value, hold_n: f64) {
    let at_end = num(m, "at_end_s");
    let grasp = num(m, "grasp_force_max_n");
    assert!(at_end > num(m, "opening_goal_reached_s") && at_end < 28.0, "{set}: at the end at {at_end} s");
    assert!(grasp <= 30.0, "{set}: grasp force peak {grasp} N");
    let csv = std::fs::read_to_string(out.join("mechanism.csv")).unwrap();
    let rows: Vec<(f64, f64)> = csv
        .lines()
        .skip(1)
        .map(|l| {
            let v: Vec<f64> = l.split(',').map(|x| x.parse().unwrap_or(f64::NAN)).collect();
            (v[0], v[3]) // time, force along the true direction
        })
        .collect();
    let end = rows.last().unwrap().0;
    let at = rows.iter().find(|(t, _)| *t >= at_end).unwrap().1;
    let tail: Vec<f64> = rows.iter().filter(|(t, _)| *t >= end - 2.0).map(|r| r.1).collect();
    let hold = tail.iter().sum::<f64>() / tail.len() as f64;
    println!("{set}: at the end at {at_end:.2} s pulling {at:.2} N, then holding with {hold:.2} N; grasp force max {grasp:.2} N");
    // A door at its spring's balance holds with what it pulled; one at its stop, less.
    assert!(hold <= hold_n && hold <= at + 0.5, "{set}: still pulling {hold} N (at the end: {at} N)");
}

#[test]
fn the_door_opens_60_degrees_within_30_s_and_so_does_the_mirrored_door() {
    let d = dir("doors");
    for set in ["door_opening.toml", "door_opening_mirrored.toml"] {
        let (out, m) = run(&d, set, &[]);
        check_opening(set, &m, "door_angle_deg", 60.0);
        // The set pulls at most 10 N, which the door's spring balances at 66°, short of its stop.
        check_end_stop(set, &out, &m, 10.5);
    }
}

#[test]
fn the_drawer_opens_25_cm_within_30_s_straight_and_at_30_degrees() {
    let d = dir("drawers");
    for set in ["drawer_opening.toml", "drawer_opening_30deg.toml"] {
        let (out, m) = run(&d, set, &[]);
        check_opening(set, &m, "drawer_travel_m", 0.25);
        // No spring: holding_n = 2 N and the stop.
        check_end_stop(set, &out, &m, 3.0);
    }
}

/// Beyond the paper: a first guess 45° off the true direction. The governed pull starts at
/// 2 N and grows only until the handle moves, which it can do only along its true
/// direction, so the estimate turns before the pull is large: the internal force stays
/// low. The paper's constant 10 N presses the handle sideways with 10 N · sin 45° until
/// the estimate turns; the same run with it is the comparison.
#[test]
fn a_first_guess_45_degrees_off_costs_little_internal_force() {
    let d = dir("guess");
    let guess = "estimator.initial_direction=[-0.7071, 0.7071, 0.0]";
    let (_, governed) = run(&d, "drawer_opening.toml", &["--set", guess, "--duration", "20"]);
    check_opening("drawer_opening.toml, guess 45° off", &governed, "drawer_travel_m", 0.25);
    let paper_dir = d.join("paper");
    std::fs::create_dir_all(&paper_dir).unwrap();
    let paper = run(
        &paper_dir,
        "drawer_opening.toml",
        &["--set", guess, "--duration", "20", "--set", r#"task.drawer_force.from_constraint={ estimator = "drawer", magnitude = 10.0 }"#],
    )
    .1;
    let (g, p) = (num(&governed, "internal_force_rms_n"), num(&paper, "internal_force_rms_n"));
    let (gm, pm) = (num(&governed, "internal_force_max_n"), num(&paper, "internal_force_max_n"));
    println!("guess 45° off: internal force {g:.2} N RMS (max {gm:.2} N) governed, {p:.2} N RMS (max {pm:.2} N) with the paper's constant 10 N");
    assert!(g <= 5.0, "internal force {g} N RMS");
    assert!(gm < pm, "the governed pull presses less sideways: max {gm} N vs {pm} N");
}

/// Beyond the paper: the sets on 30 mechanisms they do not ship (`strata experiment
/// mechanisms`: doors of radius 0.25–0.5 m, either hinge, springs 1–4 N·m/rad, 2–10 kg;
/// drawers within ±60° of −x and sloped ±25°, friction 1–6 N). Every one opens within
/// 30 s with at most 5 N internal force RMS and 30 N grasp force over the whole run, end
/// stop included — checked here from each run's own metrics.json, not only from the table.
#[test]
fn the_sets_open_every_mechanism_of_the_grid_gently() {
    let _one = one_at_a_time();
    let d = dir("grid");
    let out = d.display().to_string();
    let mut p = Proc::spawn(&d, "experiment", &["experiment", "mechanisms", "--out", out.as_str(), "--jobs", "2"]);
    let code = p.wait_exit(Duration::from_secs(3000));
    let table = std::fs::read_to_string(d.join("mechanisms.csv")).unwrap_or_default();
    println!("{table}");
    assert_eq!(code, Some(0), "strata experiment mechanisms: {}", p.log_text());
    let rows: Vec<serde_json::Value> = serde_json::from_str(&std::fs::read_to_string(d.join("mechanisms.json")).unwrap()).unwrap();
    assert_eq!(rows.len(), 30);
    assert!(d.join("mechanisms.png").exists());
    let (mut doors, mut drawers) = (0, 0);
    for row in &rows {
        let name = row["name"].as_str().unwrap();
        let m: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(Path::new(row["run"].as_str().unwrap()).join("metrics.json")).unwrap()).unwrap();
        let (key, goal) = if name.starts_with("door") {
            doors += 1;
            ("door_angle_max_deg", 60.0)
        } else {
            drawers += 1;
            ("drawer_travel_max_m", 0.25)
        };
        assert!(num(&m, key) >= goal, "{name}: {key} {}", num(&m, key));
        assert!(num(&m, "opening_goal_reached_s") <= 30.0, "{name}");
        assert!(num(&m, "internal_force_rms_n") <= 5.0, "{name}: internal force {} N RMS", num(&m, "internal_force_rms_n"));
        assert!(num(&m, "grasp_force_max_n") <= 30.0, "{name}: grasp force {} N", num(&m, "grasp_force_max_n"));
        assert_eq!(row["pass"], true, "{name}");
    }
    assert_eq!((doors, drawers), (16, 14));
}

#[test]
fn two_lockstep_runs_give_identical_figures() {
    let d = dir("determinism");
    let a = dir("determinism-b");
    let (out1, mut m1) = run(&d, "drawer_opening_30deg.toml", &["--duration", "3"]);
    let (out2, mut m2) = run(&a, "drawer_opening_30deg.toml", &["--duration", "3"]);
    // The figures of the physics, from Truth: not wall time, not the recording's message
    // counts (they depend on how often a waiting hardware repeated its State), not the
    // per-task error samples or the estimate error, whose messages the launcher's
    // best-effort subscriptions were seen to miss now and then under load (checked
    // below with a tolerance).
    let (e1, e2) = (num(&m1, "estimate_error_rms_deg"), num(&m2, "estimate_error_rms_deg"));
    assert!((e1 - e2).abs() <= 0.01 * e1.max(e2), "estimate error {e1}° vs {e2}° RMS");
    let keys = ["cycles", "drawer_travel_m", "drawer_travel_max_m", "internal_force_rms_n", "internal_force_max_n", "grasp_force_max_n"];
    for m in [&mut m1, &mut m2] {
        m.as_object_mut().unwrap().retain(|k, _| keys.contains(&k.as_str()));
    }
    assert_eq!(m1.as_object().unwrap().len(), keys.len(), "{m1}");
    assert!(num(&m1, "drawer_travel_m") > 0.02, "the drawer moved: {m1}");
    assert_eq!(m1, m2, "metrics differ");
    // Every column but the estimate error (6th), row by row.
    let csv = |o: &Path| -> Vec<String> {
        let text = std::fs::read_to_string(o.join("mechanism.csv")).unwrap();
        text.lines()
            .map(|l| l.split(',').enumerate().filter(|(i, _)| *i != 5).map(|(_, x)| x).collect::<Vec<_>>().join(","))
            .collect()
    };
    let (c1, c2) = (csv(&out1), csv(&out2));
    assert!(c1.len() > 1000, "{} rows", c1.len());
    assert_eq!(c1, c2, "time series differ");
}

/// The router endpoint of a running set, from its log.
fn endpoint(out: &Path) -> String {
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let log = std::fs::read_to_string(out.join("logs/router.log")).unwrap_or_default();
        if let Some(rest) = log.split("listening on ").nth(1) {
            return rest.split_whitespace().next().unwrap().to_owned();
        }
        assert!(Instant::now() < deadline, "no router endpoint in {}", out.display());
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn child_pid(out: &Path, name: &str) -> u32 {
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("children.json")).unwrap()).unwrap();
    let c = v
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["name"] == name)
        .unwrap_or_else(|| panic!("no {name} in children.json: {v}"));
    c["pid"].as_u64().unwrap() as u32
}

#[test]
fn killing_the_estimator_holds_the_robot_and_the_opening_resumes_after_a_restart() {
    let _one = one_at_a_time();
    let d = dir("kill");
    let out = d.join("out");
    let file = deploy("drawer_opening.toml");
    let out_s = out.display().to_string();
    let mut set = Proc::spawn(&d, "run", &["run", &file, "--lockstep", "--out", &out_s]);
    let ep = endpoint(&out);
    let bus = Bus::open(&BusOptions::client("lwr", &ep)).unwrap();
    let (tx, rx) = mpsc::channel::<(f64, f64)>();
    let _truth = bus
        .subscribe::<Truth, _>(&bus.keys().truth(), move |r| {
            if let Ok(t) = r.message {
                if let Some(o) = t.objects.iter().find(|o| o.object == "drawer") {
                    let _ = tx.send((t.time, o.position));
                }
            }
        })
        .unwrap();
    let until = |what: &str, f: &mut dyn FnMut(f64, f64) -> bool| -> f64 {
        let deadline = Instant::now() + Duration::from_secs(200);
        loop {
            let (t, x) = rx
                .recv_timeout(deadline.saturating_duration_since(Instant::now()))
                .unwrap_or_else(|_| panic!("{what}: timed out"));
            if f(t, x) {
                return t;
            }
        }
    };
    // Mid-opening, moving: kill -9 the estimator.
    let t_kill = until("drawer at 6 cm", &mut |_, x| x >= 0.06);
    let pid = child_pid(&out, "estimator");
    assert!(std::process::Command::new("kill").args(["-9", &pid.to_string()]).status().unwrap().success());
    // 3 simulated seconds without it, then a new estimator on the same router.
    let t_restart = until("3 s after the kill", &mut |t, _| t >= t_kill + 3.0);
    let config = out.join("config/estimator.toml").display().to_string();
    let mut estimator = Proc::spawn(&d, "estimator-again", &["estimator", "--connect", &ep, "--config", &config]);
    assert_eq!(set.wait_exit(Duration::from_secs(300)), Some(0), "strata run: {}", set.log_text());
    assert!(estimator.running(), "the restarted estimator died: {}", estimator.log_text());
    drop(estimator);

    let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(num(&m, "estimator_exits"), 1.0);
    let csv = std::fs::read_to_string(out.join("mechanism.csv")).unwrap();
    // time_s, opening, travel_m, force_along_n, internal_force_n, …
    let rows: Vec<Vec<f64>> = csv.lines().skip(1).map(|l| l.split(',').take(5).map(|x| x.parse().unwrap()).collect()).collect();
    let at = |t: f64| rows.iter().find(|r| r[0] >= t).unwrap_or_else(|| panic!("no row at {t} s"));
    // Holds: after the force has faded (0.5 s), the drawer moves less than 5 mm until the
    // estimator is back.
    let (x_hold, x_back) = (at(t_kill + 0.5)[1], at(t_restart)[1]);
    let goal_at = rows.iter().find(|r| r[1] >= 0.25).map(|r| r[0]);
    println!(
        "killed at t = {t_kill:.2} s (drawer {:.3} m), restarted at {t_restart:.2} s: drawer {x_hold:.4} → {x_back:.4} m while it was gone; \
         0.25 m at {goal_at:?} s, final {:.3} m",
        at(t_kill)[1],
        num(&m, "drawer_travel_m")
    );
    assert!((x_back - x_hold).abs() < 0.005, "the drawer moved {} m without the estimator", x_back - x_hold);
    // No force spike beyond the 10 N target + 20 % from the kill until the drawer reaches
    // 0.25 m (its end stop, at 0.3 m, is another matter).
    let goal_at = goal_at.expect("the drawer never reached 0.25 m after the restart");
    assert!(goal_at > t_restart, "reached 0.25 m before the restart ({goal_at} s)");
    assert!(goal_at <= 30.0);
    let spike = rows
        .iter()
        .filter(|r| r[0] >= t_kill && r[0] <= goal_at)
        .map(|r| r[3].hypot(r[4]))
        .fold(0.0, f64::max);
    println!("largest grasp force from the kill to 0.25 m: {spike:.2} N");
    assert!(spike <= 12.0, "grasp force reached {spike} N around the fault");
    let task_log = std::fs::read_to_string(out.join("logs/task-drawer_force.log")).unwrap();
    assert!(task_log.contains("σ_d = 0 (the estimator is gone)"), "{task_log}");
}
