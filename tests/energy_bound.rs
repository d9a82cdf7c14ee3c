//! The bounds on the energy of the controller's spring, E = ½ (q_v − q)ᵀ K (q_v − q): the
//! combiner's, which keeps level 1's A₁ (q_v − q) (`[combiner] max_spring_energy_j`,
//! strata-core's `hierarchy_energy_cap`), and the hardware's radial backstop (`[hardware]
//! max_spring_energy_j`, strata-hardware's `SpringEnergyBound`), end to end: `strata run
//! deploy/surface_tracking_obstacle.toml --lockstep` as a real process tree, with the
//! bounds the deploy file sets, with none (bounds so high they never bind) and with the
//! radial cap alone, compared on their metrics.json (ground truth from the simulator's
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

/// The combiner's bound off too.
const NEVER_COMBINER: &str = "combiner.max_spring_energy_j=1e6";

/// The obstacle set (15 s) as shipped (the combiner's hierarchy-respecting bound, 0.3 J,
/// and the hardware's backstop above it), without any bound, and with the hardware's
/// radial cap alone at the combiner's 0.3 J. Measured (lockstep, deterministic):
///
/// | | none | radial (hardware) | hierarchy (combiner) |
/// |---|---|---|---|
/// | force on the box, 20 ms | 51.4 N | 24.7 N | 24.7 N |
/// | one tick | 89.8 N (slip) | 66.5 N | 66.3 N (first touch) |
/// | force RMS error, whole run | 1.91 N | 3.15 N | 1.70 N |
/// | before the box: force, position | 0.997 N, 6.2 mm | same | same |
/// | 1 s after release to the end: force, position | 1.21 N, 7.2 mm | 1.16 N, 7.1 mm | 1.20 N, 7.1 mm |
///
/// The radial cap shrinks the whole (q_v − q), the x part that holds the 8 N too, and the
/// force task has to rebuild it; the hierarchy's keeps task 1's A₁ (q_v − q).
#[test]
fn the_energy_bound_cuts_the_force_on_the_obstacle_and_keeps_the_tracking_before_and_after() {
    // Lockstep results do not depend on the load: all three runs at once.
    let free = std::thread::spawn(|| metrics("surface_tracking_obstacle", None, &[NEVER, NEVER_COMBINER]));
    let radial = std::thread::spawn(|| metrics("surface_tracking_obstacle", None, &["hardware.max_spring_energy_j=0.3", NEVER_COMBINER]));
    let bounded = metrics("surface_tracking_obstacle", None, &[]);
    let (free, radial) = (free.join().unwrap(), radial.join().unwrap());
    let bound = num(&bounded, "combiner_energy_bound_j");
    assert!(num(&bounded, "spring_energy_bound_j") > bound, "the hardware's backstop sits above the combiner's bound: {bounded}");
    let on_box = |m: &serde_json::Value, key: &str| num(&m[key], "obstacle");
    let (held_free, held_bounded) = (on_box(&free, "object_force_max_20ms_n"), on_box(&bounded, "object_force_max_20ms_n"));
    let (peak_free, peak_bounded) = (on_box(&free, "object_force_max_n"), on_box(&bounded, "object_force_max_n"));
    let (e_free, e_bounded) = (num(&free, "spring_energy_max_j"), num(&bounded, "spring_energy_max_j"));
    println!(
        "force on the box over 20 ms {held_free:.1} N → {held_bounded:.1} N, in one tick {peak_free:.1} N → {peak_bounded:.1} N; \
         spring energy max {e_free:.3} J → {e_bounded:.3} J (bound {bound} J)"
    );
    let tracking = [
        "force_rms_error_n",
        "position_rms_error_m",
        "force_rms_error_before_obstacle_n",
        "position_rms_error_before_obstacle_m",
        "force_rms_error_after_obstacle_n",
        "position_rms_error_after_obstacle_m",
    ];
    for key in tracking {
        println!("{key}: none {:.5}, radial {:.5}, hierarchy {:.5}", num(&free, key), num(&radial, key), num(&bounded, key));
    }
    // The force the spring holds on the box: tens of N without the bound, at most 40 N with it.
    assert!(held_free > 45.0, "without the bound the box holds {held_free:.1} N");
    assert!(held_bounded <= 40.0, "with the bound the box holds {held_bounded:.1} N > 40 N: {bounded}");
    assert!(held_bounded > 5.0, "the box was still hit: {bounded}");
    // The one-tick peak falls to the first touch's impact, which the spring does not drive.
    assert!(peak_bounded < peak_free && peak_bounded <= 70.0, "one-tick peak {peak_bounded:.1} N (without the bound {peak_free:.1} N)");
    // The combiner's bound binds and holds: the free run's spring holds more, the bounded
    // one never more than the bound, and the hardware's backstop never has to act.
    assert!(e_free > 3.0 * bound, "the free run stays below the bound: {e_free} J");
    assert!(e_bounded <= bound * (1.0 + 1e-9), "E = {e_bounded} J above the bound {bound} J");
    assert_eq!(num(&bounded, "energy_limited_ticks"), 0.0, "the hardware's backstop acted: {bounded}");
    assert!(num(&radial, "energy_limited_ticks") > 50.0, "the radial cap did not bind: {radial}");
    // The tool met the box once, from ≈ 4.95 s, and was free again before the last quarter.
    let contact = |m: &serde_json::Value| (m["obstacle_contact_s"][0].as_f64().unwrap(), m["obstacle_contact_s"][1].as_f64().unwrap());
    let (first, released) = contact(&bounded);
    assert!((4.0..6.0).contains(&first) && (first + 1.0..11.0).contains(&released), "contact {first}–{released} s: {bounded}");
    // Before the box: the same run, bit for bit. After it (from 1 s after the release):
    // within 10 %.
    for key in ["force_rms_error_before_obstacle_n", "position_rms_error_before_obstacle_m"] {
        assert_eq!(bounded[key], free[key], "{key}: the bound acted before the box");
    }
    for key in ["force_rms_error_after_obstacle_n", "position_rms_error_after_obstacle_m"] {
        let (a, b) = (num(&bounded, key), num(&free, key));
        assert!(within_10_percent(a, b), "{key}: {a:.5} with the bound, {b:.5} without: more than 10 % apart");
    }
    // Over the whole run the hierarchy's cap keeps the force task's push (no worse than
    // without a bound, within 10 %), where the radial cap loses it for a while.
    let (h, f, r) = (num(&bounded, "force_rms_error_n"), num(&free, "force_rms_error_n"), num(&radial, "force_rms_error_n"));
    assert!(h <= 1.1 * f, "force RMS error {h:.3} N with the combiner's bound, {f:.3} N without");
    assert!(r > 1.3 * h, "the radial cap should cost force tracking ({r:.3} N vs {h:.3} N): the test would not tell");
    assert!(num(&bounded, "position_max_error_m") > 0.02, "the box still blocked the path: {bounded}");
}

/// Normal operation sits below the bound: the surface set with the torque task (the
/// obstacle set without the box) never reaches the obstacle set's bound, and its figures
/// are those of the same run without the bound, bit for bit.
#[test]
fn normal_contact_never_reaches_the_bound() {
    let obstacle = std::fs::read_to_string(repo("deploy/surface_tracking_obstacle.toml")).unwrap();
    let table: toml::Table = obstacle.parse().unwrap();
    let bound = table["combiner"]["max_spring_energy_j"]
        .as_float()
        .expect("the obstacle set sets [combiner] max_spring_energy_j");
    let backstop = table["hardware"]["max_spring_energy_j"]
        .as_float()
        .expect("the obstacle set sets [hardware] max_spring_energy_j");
    let (set, hw) = (format!("combiner.max_spring_energy_j={bound}"), format!("hardware.max_spring_energy_j={backstop}"));
    let with = std::thread::spawn(move || metrics("surface_tracking_torque", Some(12.0), &[&set, &hw]));
    let without = metrics("surface_tracking_torque", Some(12.0), &[]);
    let with = with.join().unwrap();
    assert_eq!(num(&with, "energy_limited_ticks"), 0.0, "the bound bound in normal contact: {with}");
    assert!(num(&with, "spring_energy_max_j") < bound, "{with}");
    assert!(without["spring_energy_bound_j"].is_null() && without["combiner_energy_bound_j"].is_null(), "no bound by default: {without}");
    for key in ["force_rms_error_n", "force_max_n", "position_rms_error_m", "position_max_error_m", "spring_energy_max_j", "qdot_v_max_jump", "cycles"] {
        assert_eq!(with[key], without[key], "{key}: a bound that never binds changes nothing");
    }
}

/// A bad bound is refused before anything starts, naming the deploy file's key and value,
/// the hardware's and the combiner's alike.
#[test]
fn a_bad_bound_is_refused_before_anything_starts() {
    for section in ["hardware", "combiner"] {
        for bad in ["-1.0", "0.0", "nan", "inf"] {
            let set = format!("{section}.max_spring_energy_j={bad}");
            let (code, _, stderr) = run("surface_tracking", None, &[&set]);
            assert_eq!(code, Some(2), "{set}: {stderr}");
            assert!(stderr.contains(&format!("{section}.max_spring_energy_j")), "{set}: the key is named: {stderr}");
            assert!(stderr.contains(&bad.parse::<f64>().unwrap().to_string()), "{set}: the value is named: {stderr}");
        }
    }
}
