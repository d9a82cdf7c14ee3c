//! The hardware's bound on the energy of the controller's spring, E = ½ (q_v − q)ᵀ K
//! (q_v − q) (`[hardware] max_spring_energy_j`, strata-hardware's `SpringEnergyBound`),
//! end to end: `strata run deploy/surface_tracking_obstacle.toml --lockstep` as a real
//! process tree, with the bound the deploy file sets and with one so high it never binds
//! (the same as none), compared on their metrics.json (ground truth from the simulator's
//! Truth).

use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

mod common;

use common::{repo, start_run, wait_or_kill};

/// A bound that never binds in these sets (the unbounded obstacle run peaks at 1.6 J): the
/// same as none (the rules compare and leave the set point alone).
const NEVER: &str = "hardware.max_spring_energy_j=1e6";

/// `strata run deploy/<name>.toml --lockstep [--duration S] [--set …]`: the exit status,
/// the parsed metrics.json (if any) and the run's stderr.
fn run(name: &str, duration: Option<f64>, overrides: &[&str]) -> (Option<i32>, Option<serde_json::Value>, String) {
    static RUNS: AtomicUsize = AtomicUsize::new(0);
    let n = RUNS.fetch_add(1, Ordering::Relaxed);
    let dir: PathBuf = std::env::temp_dir().join(format!("strata-energy-{}-{n}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("out");
    let mut args = vec![repo(&format!("deploy/{name}.toml")), "--lockstep".into(), "--out".into(), out.display().to_string()];
    if let Some(d) = duration {
        args.extend(["--duration".into(), d.to_string()]);
    }
    for o in overrides {
        args.extend(["--set".into(), o.to_string()]);
    }
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let mut child = start_run(&dir, &args);
    let status = wait_or_kill(&mut child, Duration::from_secs(900)).unwrap_or_else(|| panic!("{name}: strata run did not finish within 900 s"));
    let stderr = std::fs::read_to_string(dir.join("run.err")).unwrap_or_default();
    let metrics = std::fs::read_to_string(out.join("metrics.json")).ok().map(|t| serde_json::from_str(&t).unwrap());
    let _ = std::fs::remove_dir_all(&dir);
    (status.code(), metrics, stderr)
}

/// A completed run's metrics.json.
fn metrics(name: &str, duration: Option<f64>, overrides: &[&str]) -> serde_json::Value {
    let (code, m, stderr) = run(name, duration, overrides);
    assert_eq!(code, Some(0), "{name} {overrides:?}: {stderr}");
    let m = m.unwrap_or_else(|| panic!("{name}: no metrics.json\n{stderr}"));
    assert_eq!(m["completed"], true, "{name}: {m}");
    assert_eq!(m["hardware_rejected_commands"], 0, "{name}: the hardware refused commands: {m}");
    m
}

fn num(m: &serde_json::Value, key: &str) -> f64 {
    m[key].as_f64().unwrap_or_else(|| panic!("metrics.json has no number {key}: {m}"))
}

/// |a/b − 1| ≤ 10 %.
fn within_10_percent(bounded: f64, free: f64) -> bool {
    (bounded / free - 1.0).abs() <= 0.10
}

/// The obstacle set (15 s) with its bound (0.5 J) and without. Measured (lockstep,
/// deterministic): the force on the box held over 20 ms falls from 51.4 N to 31.0 N, its
/// one-tick peak from 89.8 N (a stick-slip release at 1.5 J) to 66.3 N (the first touch at
/// 4.95 s, 0.017 J: the tool's momentum, the same in both runs); the spring never holds
/// more than the bound (1.63 J without); the bound binds 1041 ticks, all against the box.
/// Tracking: the in-plane position RMS error 25.7 → 26.4 mm (+2.8 %), over the last
/// quarter 6.55 → 6.55 mm; the force RMS error over the run 1.91 → 2.84 N (+49 %): the
/// cap shrinks the whole (q_v − q), the x part that holds the 8 N too (the model wrench
/// h_x falls from 8 to 2 N while bound), and the force task (priority 1, Λ = 2.5) takes
/// about a second to rebuild it once the tool is free (8.5-11.25 s: 1.43 → 2.90 N RMS).
#[test]
fn the_energy_bound_cuts_the_force_on_the_obstacle_and_keeps_the_position_tracking() {
    // Lockstep results do not depend on the load: both runs at once.
    let free = std::thread::spawn(|| metrics("surface_tracking_obstacle", None, &[NEVER]));
    let bounded = metrics("surface_tracking_obstacle", None, &[]);
    let free = free.join().unwrap();
    let bound = num(&bounded, "spring_energy_bound_j");
    assert_eq!(free["spring_energy_bound_j"], 1e6, "{free}");
    let on_box = |m: &serde_json::Value, key: &str| num(&m[key], "obstacle");
    let (held_free, held_bounded) = (on_box(&free, "object_force_max_20ms_n"), on_box(&bounded, "object_force_max_20ms_n"));
    let (peak_free, peak_bounded) = (on_box(&free, "object_force_max_n"), on_box(&bounded, "object_force_max_n"));
    let (e_free, e_bounded) = (num(&free, "spring_energy_max_j"), num(&bounded, "spring_energy_max_j"));
    let ticks = num(&bounded, "energy_limited_ticks");
    println!(
        "force on the box over 20 ms {held_free:.1} N → {held_bounded:.1} N, in one tick {peak_free:.1} N → {peak_bounded:.1} N; \
         spring energy max {e_free:.3} J → {e_bounded:.3} J (bound {bound} J, {ticks} ticks bound)"
    );
    let tracking = ["force_rms_error_n", "position_rms_error_m", "position_rms_error_last_quarter_m"];
    for key in tracking {
        println!("{key}: {:.5} → {:.5}", num(&free, key), num(&bounded, key));
    }
    // The force the spring holds on the box: tens of N without the bound, at most 40 N with it.
    assert!(held_free > 45.0, "without the bound the box holds {held_free:.1} N");
    assert!(held_bounded <= 40.0, "with the bound the box holds {held_bounded:.1} N > 40 N: {bounded}");
    assert!(held_bounded > 5.0, "the box was still hit: {bounded}");
    // The one-tick peak falls to the first touch's impact, which the spring does not drive.
    assert!(peak_bounded < peak_free && peak_bounded <= 70.0, "one-tick peak {peak_bounded:.1} N (without the bound {peak_free:.1} N)");
    // The bound binds: the free run's spring holds more, the bounded one never does (E of
    // State k's q_v against State k − 1's q is what the rules bound).
    assert!(e_free > 1.5 * bound, "the free run stays below the bound: {e_free} J");
    assert!(e_bounded <= bound * (1.0 + 1e-9), "E = {e_bounded} J above the bound {bound} J");
    assert_eq!(num(&free, "energy_limited_ticks"), 0.0, "{free}");
    // Only against the box (touched from 4.95 s, free again by ≈ 8 s: at most 1600 of the
    // 7500 ticks).
    assert!(ticks > 50.0 && ticks < 1600.0, "{ticks} ticks bound: {bounded}");
    // The position tracking is unchanged within 10 %, over the run and past the box.
    for key in ["position_rms_error_m", "position_rms_error_last_quarter_m"] {
        let (a, b) = (num(&bounded, key), num(&free, key));
        assert!(within_10_percent(a, b), "{key}: {a:.5} with the bound, {b:.5} without: more than 10 % apart");
    }
    // The force tracking is not (see above): the bound costs about half again the force
    // RMS error; more would mean the force task lost its contact for longer.
    let (a, b) = (num(&bounded, "force_rms_error_n"), num(&free, "force_rms_error_n"));
    assert!(a <= 1.6 * b, "force RMS error {a:.3} N with the bound, {b:.3} N without");
    // Past the box it tracks like the free surface set.
    assert!(num(&bounded, "position_rms_error_last_quarter_m") <= 0.010, "{bounded}");
    assert!(num(&bounded, "position_max_error_m") > 0.02, "the box still blocked the path: {bounded}");
}

/// Normal operation sits below the bound: the surface set with the torque task (the
/// obstacle set without the box) never reaches the obstacle set's bound, and its figures
/// are those of the same run without the bound, bit for bit.
#[test]
fn normal_contact_never_reaches_the_bound() {
    let obstacle = std::fs::read_to_string(repo("deploy/surface_tracking_obstacle.toml")).unwrap();
    let table: toml::Table = obstacle.parse().unwrap();
    let bound = table["hardware"]["max_spring_energy_j"]
        .as_float()
        .expect("the obstacle set sets max_spring_energy_j");
    let set = format!("hardware.max_spring_energy_j={bound}");
    let with = std::thread::spawn(move || metrics("surface_tracking_torque", Some(12.0), &[&set]));
    let without = metrics("surface_tracking_torque", Some(12.0), &[]);
    let with = with.join().unwrap();
    assert_eq!(num(&with, "energy_limited_ticks"), 0.0, "the bound bound in normal contact: {with}");
    assert!(num(&with, "spring_energy_max_j") < bound, "{with}");
    assert!(without["spring_energy_bound_j"].is_null(), "no bound by default: {without}");
    for key in ["force_rms_error_n", "force_max_n", "position_rms_error_m", "position_max_error_m", "spring_energy_max_j", "qdot_v_max_jump", "cycles"] {
        assert_eq!(with[key], without[key], "{key}: a bound that never binds changes nothing");
    }
}

/// A bad bound is refused before anything starts, naming the deploy file's key and value.
#[test]
fn a_bad_bound_is_refused_before_anything_starts() {
    for bad in ["-1.0", "0.0", "nan", "inf"] {
        let set = format!("hardware.max_spring_energy_j={bad}");
        let (code, _, stderr) = run("surface_tracking", None, &[&set]);
        assert_eq!(code, Some(2), "{bad}: {stderr}");
        assert!(stderr.contains("hardware.max_spring_energy_j"), "{bad}: the key is named: {stderr}");
        assert!(stderr.contains(&bad.parse::<f64>().unwrap().to_string()), "{bad}: the value is named: {stderr}");
    }
}
