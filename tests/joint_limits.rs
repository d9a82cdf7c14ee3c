//! The continuous joint-limit handling end to end: `strata run
//! deploy/circle_drawing_constrained.toml --lockstep` (Fig. 5's constrained set, joint 7
//! driven into its limit at t ≈ 4.5 s) with the paper's locking and with
//! `--set combiner.limits=smooth`, as real process trees; metrics.json from the simulator's
//! ground truth and the Commands (components/launch/src/accuracy.rs), and the refusals of
//! the new settings before anything starts.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

mod common;

use common::{repo, start_run, test_dir, wait_or_kill};

/// The relaxed set's largest ‖q̇_v‖ step per cycle over its 20 s (deploy/circle_drawing.toml,
/// as measured for issue 16): the smooth handling must not step more.
const RELAXED_MAX_JUMP: f64 = 0.0125;

/// A lockstep run of the constrained set for 8 s (past the limit at ≈ 4.5 s and the end of
/// the turn at 6 s) with `sets`: metrics.json, the ‖q̇_v‖ series (time, norm) and the
/// combiner's log.
fn run(name: &str, sets: &[&str]) -> (serde_json::Value, Vec<(f64, f64)>, String) {
    let dir: PathBuf = test_dir("joint-limits", name);
    let out = dir.join("out");
    let file = repo("deploy/circle_drawing_constrained.toml");
    let mut args = vec![file.as_str(), "--lockstep", "--duration", "8", "--no-plots", "--record", "off", "--out", out.to_str().unwrap()];
    for s in sets {
        args.extend(["--set", s]);
    }
    let mut child = start_run(&dir, &args);
    let status = wait_or_kill(&mut child, Duration::from_secs(600)).unwrap_or_else(|| panic!("{name}: strata run did not finish within 600 s"));
    let stderr = std::fs::read_to_string(dir.join("run.err")).unwrap_or_default();
    assert_eq!(status.code(), Some(0), "{name}: {stderr}");
    let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(m["completed"], true, "{name}: {m}");
    assert_eq!(m["hardware_rejected_commands"], 0, "{name}: {m}");
    let series = std::fs::read_to_string(out.join("qdot_v.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .filter_map(|l| {
            let mut f = l.split(',');
            Some((f.next()?.parse().ok()?, f.next()?.parse().ok()?))
        })
        .collect();
    let log = std::fs::read_to_string(out.join("logs").join("combiner.log")).unwrap_or_default();
    let _ = std::fs::remove_dir_all(&dir);
    (m, series, log)
}

fn num(m: &serde_json::Value, key: &str) -> f64 {
    m[key].as_f64().unwrap_or_else(|| panic!("metrics.json has no number {key}: {m}"))
}

/// The largest step of ‖q̇_v‖ between consecutive cycles with both in [from, to) s.
fn largest_step(series: &[(f64, f64)], from: f64, to: f64) -> f64 {
    series
        .windows(2)
        .filter(|w| w[0].0 >= from && w[1].0 < to)
        .map(|w| (w[1].1 - w[0].1).abs())
        .fold(0.0, f64::max)
}

/// Fig. 5's constrained set: locked, ‖q̇_v‖ jumps by more than 0.1 rad/s where joint 7
/// reaches its limit; with `combiner.limits=smooth` the largest step of the whole run is
/// no larger than the relaxed set's, the steps where Lock jumps are a fiftieth of Lock's,
/// joint 7 comes close to its limit without ever reaching it, and the pose task tracks as
/// well as with Lock (position RMS error at most 10 % worse).
#[test]
fn circle_drawing_constrained_with_smooth_limits_has_no_jump_and_tracks_as_well() {
    let ((lock, lock_series, lock_log), (smooth, smooth_series, smooth_log)) = std::thread::scope(|s| {
        let l = s.spawn(|| run("lock", &[]));
        let m = s.spawn(|| run("smooth", &["combiner.limits=smooth"]));
        (l.join().unwrap(), m.join().unwrap())
    });
    // The setting reached the combiner (and the default is the paper's locking).
    assert!(lock_log.contains("limits Lock,"), "{lock_log}");
    assert!(smooth_log.contains("limits Smooth { band: 0.1 },"), "{smooth_log}");
    // Lock: the limit is reached and ‖q̇_v‖ jumps (the test can tell).
    assert!(num(&lock, "min_joint_limit_margin_rad") < 1e-3, "Lock did not reach a limit: {lock}");
    let lock_jump = num(&lock, "qdot_v_max_jump");
    assert!(lock_jump > 0.1, "Lock's jump {lock_jump}: {lock}");
    // Smooth: no larger step than the relaxed set's, anywhere.
    let jump = num(&smooth, "qdot_v_max_jump");
    assert!(jump > 0.0 && jump <= RELAXED_MAX_JUMP, "smooth: largest ‖q̇_v‖ step {jump} rad/s > {RELAXED_MAX_JUMP}: {smooth}");
    // Where Lock jumps (the limit at ≈ 4.5 s and after), smooth steps by a fiftieth.
    let (lock_window, smooth_window) = (largest_step(&lock_series, 4.0, 5.9), largest_step(&smooth_series, 4.0, 5.9));
    assert!((lock_window - lock_jump).abs() < 1e-9, "Lock's largest step {lock_jump} is not in 4.0–5.9 s ({lock_window})");
    assert!(smooth_window < lock_window / 50.0, "smooth steps {smooth_window} rad/s in 4.0–5.9 s, Lock {lock_window}");
    // Joint 7 approaches the limit but never reaches or passes it.
    assert_eq!(num(&smooth, "max_joint_limit_violation_rad"), 0.0, "{smooth}");
    let margin = num(&smooth, "min_joint_limit_margin_rad");
    assert!(margin > 0.0 && margin < 0.02, "smooth: closest approach {margin} rad: {smooth}");
    // The higher levels track as with Lock.
    let (rms, lock_rms) = (num(&smooth, "position_rms_error_m"), num(&lock, "position_rms_error_m"));
    assert!(rms <= 1.1 * lock_rms, "smooth position RMS {rms} m vs Lock's {lock_rms} m");
}

/// `strata run … --set combiner.limits=…` and `strata combiner --limits …` refuse what the
/// combiner cannot use with status 2 before anything starts, naming the `--set` or the
/// option and the key.
#[test]
fn bad_limit_settings_are_refused_before_anything_starts() {
    let dir = test_dir("joint-limits", "refused");
    let out = dir.join("out");
    let file = repo("deploy/circle_drawing_constrained.toml");
    for (set, reason) in [
        ("combiner.limits=sideways", "combiner.limits: unknown handling 'sideways' (expected \"lock\" or \"smooth\")"),
        ("combiner.limit_band_rad=0.1", "combiner.limit_band_rad: 0.1: a band applies to limits = \"smooth\" only"),
    ] {
        let mut child = start_run(&dir, &[&file, "--lockstep", "--out", out.to_str().unwrap(), "--set", set]);
        let status = wait_or_kill(&mut child, Duration::from_secs(20)).expect("strata run hung on a refusable value");
        let err = std::fs::read_to_string(dir.join("run.err")).unwrap_or_default();
        assert_eq!(status.code(), Some(2), "{set}: {err}");
        assert!(err.contains(&format!("circle_drawing_constrained.toml: --set {set}: {reason}")), "{set}: {err}");
        assert!(!out.exists(), "{set}: something was started or written: {err}");
    }
    // Both together, in the file: its line.
    let text = std::fs::read_to_string(&file)
        .unwrap()
        .replace("blend_s = 0.3", "blend_s = 0.3\nlimits = \"smooth\"\nlimit_band_rad = -0.2");
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, &text).unwrap();
    let line = text.lines().position(|l| l.starts_with("limit_band_rad")).unwrap() + 1;
    let mut child = start_run(&dir, &[bad.to_str().unwrap(), "--lockstep", "--out", out.to_str().unwrap()]);
    let status = wait_or_kill(&mut child, Duration::from_secs(20)).expect("strata run hung");
    let err = std::fs::read_to_string(dir.join("run.err")).unwrap_or_default();
    assert_eq!(status.code(), Some(2), "{err}");
    assert!(err.contains(&format!("bad.toml:{line}: combiner.limit_band_rad: -0.2 is not a positive number of radians")), "{err}");
    // The combiner's own options, checked before it touches the network.
    for (args, needle) in [
        (&["--limits", "sideways"][..], "--limits: unknown handling 'sideways'"),
        (&["--limits", "smooth", "--limit-band-rad=-1"][..], "--limit-band-rad: -1 is not a positive number of radians"),
        (&["--limit-band-rad", "0.1"][..], "--limit-band-rad: 0.1: a band applies to limits = \"smooth\" only"),
    ] {
        let mut child = Command::new(env!("CARGO_BIN_EXE_strata"))
            .arg("combiner")
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(dir.join("combiner.err")).unwrap())
            .spawn()
            .unwrap();
        let status = wait_or_kill(&mut child, Duration::from_secs(20)).expect("strata combiner hung on a bad option");
        let err = std::fs::read_to_string(dir.join("combiner.err")).unwrap_or_default();
        assert_eq!(status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(needle), "{args:?}: {err}");
    }
    let _ = std::fs::remove_dir_all(Path::new(&dir));
}
