//! The section VI sets end to end: each test runs `strata run deploy/<set>.toml
//! --lockstep` as a real process tree (router, lwr-sim, tasks, combiner) and asserts on
//! its metrics.json, whose accuracy figures come from the simulator's ground truth
//! (Truth), not from what the tasks believe. Lockstep runs are deterministic; durations
//! are cut where the assertion allows, to keep the binary's wall time moderate.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

mod common;

use common::{start_run, wait_or_kill};

fn set_file(name: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("deploy")
        .join(format!("{name}.toml"))
        .display()
        .to_string()
}

/// `strata run deploy/<name>.toml --lockstep [--duration S]`; the parsed metrics.json.
fn run(name: &str, duration: Option<f64>) -> serde_json::Value {
    run_with(name, duration, &[])
}

/// [`run`] with `--set KEY=VALUE` overrides.
fn run_with(name: &str, duration: Option<f64>, overrides: &[&str]) -> serde_json::Value {
    // Tests run in parallel and several run the same set: every run gets its own directory.
    static RUNS: AtomicUsize = AtomicUsize::new(0);
    let run = RUNS.fetch_add(1, Ordering::Relaxed);
    let dir: PathBuf = std::env::temp_dir().join(format!("strata-sets-{}-{run}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("out");
    let mut args = vec![set_file(name), "--lockstep".into(), "--out".into(), out.display().to_string()];
    if let Some(d) = duration {
        args.extend(["--duration".into(), d.to_string()]);
    }
    for o in overrides {
        args.extend(["--set".into(), o.to_string()]);
    }
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let mut child = start_run(&dir, &args);
    let status = wait_or_kill(&mut child, Duration::from_secs(600)).unwrap_or_else(|| panic!("{name}: strata run did not finish within 600 s"));
    let stderr = std::fs::read_to_string(dir.join("run.err")).unwrap_or_default();
    assert_eq!(status.code(), Some(0), "{name}: {stderr}");
    let text = std::fs::read_to_string(out.join("metrics.json")).unwrap_or_else(|e| panic!("{name}: metrics.json: {e}\n{stderr}"));
    let m: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(m["completed"], true, "{name}: {m}");
    assert_eq!(m["hardware_rejected_commands"], 0, "{name}: the hardware refused commands: {m}");
    let _ = std::fs::remove_dir_all(&dir);
    m
}

fn num(m: &serde_json::Value, key: &str) -> f64 {
    m[key].as_f64().unwrap_or_else(|| panic!("metrics.json has no number {key}: {m}"))
}

/// Table II at K = 400 (the deploy file's default): the true contact force against the
/// 8 N target and the true tool position against the circle, in the task's y-z subspace.
/// 12 s: contact at ≈ 0.4 s, settling at 2 s, then one full lap of the 0.1 Hz circle.
#[test]
fn surface_tracking_k400_tracks_8_n_and_the_circle() {
    let m = run("surface_tracking", Some(12.0));
    assert!(num(&m, "first_contact_s") < num(&m, "settle_s"), "contact before the force metrics start: {m}");
    let force = num(&m, "force_rms_error_n");
    assert!(force <= 1.5, "force RMS error {force:.3} N > 1.5 N: {m}");
    assert!((num(&m, "force_mean_n") - 8.0).abs() < 1.0, "mean force off the target: {m}");
    let position = num(&m, "position_rms_error_m");
    assert!(position <= 0.010, "in-plane position RMS error {:.2} mm > 10 mm: {m}", position * 1e3);
    assert_eq!(m["pose_reference_task"], "circle");
    // The circle was really drawn (2R = 0.1 m across), not held still with a zero error.
    assert!(num(&m, "tool_max_displacement_m") > 0.08, "{m}");
    assert_eq!(num(&m, "max_joint_limit_violation_rad"), 0.0, "{m}");
}

/// The same set with the hardware and the combiner at 1 kHz (`hardware.controller.rate_hz`;
/// the combiner and tasks follow the Model's rate) tracks as well as at 500 Hz: the same
/// bounds, and force and position errors within 10 % of the 500 Hz run's (20 s runs:
/// 1.065 N / 6.96 mm at 1 kHz, 1.062 N / 6.92 mm at 500 Hz).
#[test]
fn surface_tracking_at_1_khz_tracks_as_at_500_hz() {
    let (at500, at1k) = (run("surface_tracking", Some(12.0)), run_with("surface_tracking", Some(12.0), &["hardware.controller.rate_hz=1000"]));
    assert_eq!((num(&at500, "cycles"), num(&at1k, "cycles")), (6000.0, 12000.0), "the rates: {at500} {at1k}");
    for key in ["force_rms_error_n", "position_rms_error_m"] {
        let (a, b) = (num(&at500, key), num(&at1k, key));
        println!("{key}: 500 Hz {a:.4}, 1 kHz {b:.4}");
        assert!((b - a).abs() <= 0.1 * a, "{key}: 1 kHz {b} against 500 Hz {a}");
    }
    assert!(num(&at1k, "force_rms_error_n") <= 1.5 && num(&at1k, "position_rms_error_m") <= 0.010, "{at1k}");
    assert!((num(&at1k, "force_mean_n") - 8.0).abs() < 1.0, "{at1k}");
}

/// `feedback = "model_damped"` takes the IFC's damping torque D q̇ out of identity (15):
/// while the circle is drawn the true contact force stays much closer to 8 N than with
/// the paper's static model wrench (20 s runs: RMS error 0.38 N against 1.06 N).
#[test]
fn surface_tracking_holds_the_force_tighter_with_the_damped_model_wrench() {
    let paper = run("surface_tracking", Some(12.0));
    let damped = run_with("surface_tracking", Some(12.0), &["task.wrench_x.feedback=\"model_damped\""]);
    assert!(damped["overrides"].to_string().contains("model_damped"), "the override was not applied: {damped}");
    let (e_paper, e_damped) = (num(&paper, "force_rms_error_n"), num(&damped, "force_rms_error_n"));
    println!("force RMS error: identity (15) {e_paper:.3} N, model_damped {e_damped:.3} N");
    assert!(e_damped < 0.6 * e_paper, "model_damped {e_damped:.3} N is not clearly better than identity (15) {e_paper:.3} N");
    assert!((num(&damped, "force_mean_n") - 8.0).abs() < 0.3, "{damped}");
    // The circle is drawn as well as before.
    assert!(num(&damped, "position_rms_error_m") <= 0.010, "{damped}");
}

/// The second third-task variant (joint torque 0) tracks just as well.
#[test]
fn surface_tracking_with_the_torque_task_tracks_too() {
    let m = run("surface_tracking_torque", Some(12.0));
    assert!(num(&m, "force_rms_error_n") <= 1.5, "{m}");
    assert!(num(&m, "position_rms_error_m") <= 0.010, "{m}");
}

/// The unknown obstacle: the run completes with finite, bounded figures, the force on the
/// box is bounded, the arm is blocked for a while and tracks the circle again afterwards.
#[test]
fn obstacle_is_survived_with_a_bounded_force_and_tracking_resumes() {
    let m = run("surface_tracking_obstacle", None);
    let on_box = m["object_force_max_n"]["obstacle"].as_f64().expect("the obstacle reports its contact");
    // It was hit (a real contact), but the IFC's stiffness bounds the force: K (q_v − q)
    // over the few cm by which q_v passes through the box gives tens of N. 150 N is far
    // below what the drives could push (176 Nm on joints 1-2 at under 1 m: over 170 N),
    // so a force that kept growing while q_v runs on would break it.
    assert!(on_box > 5.0, "the obstacle was not hit: {m}");
    assert!(on_box < 150.0, "force on the obstacle {on_box:.1} N is not bounded: {m}");
    // Blocked: the position error while passing the box is far above the free tracking's.
    let max = num(&m, "position_max_error_m");
    assert!(max > 0.02, "the obstacle did not block the path: {m}");
    // Resumed: the last quarter (past the box) tracks like the free run.
    let tail = num(&m, "position_rms_error_last_quarter_m");
    assert!(tail <= 0.010, "tracking did not resume after the obstacle: {:.1} mm: {m}", tail * 1e3);
    assert!(num(&m, "force_max_n").is_finite() && num(&m, "qdot_v_max_norm") < 1.0, "{m}");
    assert_eq!(num(&m, "max_joint_limit_violation_rad"), 0.0, "{m}");
}

/// Fig. 5: holding the whole orientation (S₂) drives joint 7 into its limit and ‖q̇_v‖
/// jumps; with the rotation about the pen free the arm avoids it. 10 s: the limit is hit
/// at ≈ 4.5 s. No joint goes beyond its limit in either (the combiner stops a joint at it;
/// the plant may overshoot by float noise, hence 1e-4 rad).
#[test]
fn circle_drawing_relaxed_is_smooth_and_the_constrained_hits_a_limit() {
    let (relaxed, constrained) = std::thread::scope(|s| {
        let r = s.spawn(|| run("circle_drawing", Some(10.0)));
        let c = s.spawn(|| run("circle_drawing_constrained", Some(10.0)));
        (r.join().unwrap(), c.join().unwrap())
    });
    let margin = num(&constrained, "min_joint_limit_margin_rad");
    assert!(margin < 1e-3, "the constrained set did not reach a joint limit (margin {margin} rad): {constrained}");
    for (name, m) in [("relaxed", &relaxed), ("constrained", &constrained)] {
        let v = num(m, "max_joint_limit_violation_rad");
        assert!(v <= 1e-4, "{name}: a joint went {v} rad beyond its limit: {m}");
    }
    assert!(num(&relaxed, "min_joint_limit_margin_rad") > 0.05, "the relaxed set came near a limit: {relaxed}");
    let (jr, jc) = (num(&relaxed, "qdot_v_max_jump"), num(&constrained, "qdot_v_max_jump"));
    assert!(jr > 0.0 && jc > 0.0, "no q̇_v recorded: {relaxed} {constrained}");
    assert!(jr <= jc / 5.0, "relaxed jump {jr:.4} rad/s is more than a fifth of the constrained {jc:.4} rad/s");
}

/// Table V: a 20 N push moves the tool by more than 5 cm while its orientation stays
/// within 3°.
#[test]
fn cup_holding_keeps_the_orientation_under_a_20_n_push() {
    let m = run("cup_holding", None);
    assert!((m["object_force_max_n"]["person"].as_f64().unwrap() - 20.0).abs() < 1e-6, "the push is 20 N: {m}");
    let moved = num(&m, "tool_max_displacement_m");
    assert!(moved >= 0.05, "the tool moved only {:.1} mm: {m}", moved * 1e3);
    let ori = num(&m, "orientation_max_error_deg");
    assert!(ori <= 3.0, "orientation error {ori:.2}° > 3°: {m}");
    assert!(m["position_rms_error_m"].is_null(), "Table V holds no position: {m}");
}

/// Table III: after the first touch the tool stays on the table ≥ 99 % of the time.
/// 10 s: two and a half strokes of the 0.25 Hz pattern and half the 0.05 Hz sweep.
#[test]
fn table_wiping_keeps_contact() {
    let m = run("table_wiping", Some(10.0));
    assert!(num(&m, "first_contact_s") < 1.0, "{m}");
    let share = num(&m, "contact_fraction_after_first_contact");
    assert!(share >= 0.99, "in contact {:.2} % of the time after the first touch: {m}", share * 100.0);
    assert!(num(&m, "tool_max_displacement_m") > 0.05, "no wiping motion: {m}");
}
