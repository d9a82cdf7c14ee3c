//! Graceful degradation under CPU load (issue 12, item 5): the realtime surface-tracking
//! set beside two CPU-bound busy loops at normal priority must still track force and
//! position. Before the fix the same load gave a true force RMS error of 3.6–14.8 N (a
//! late force task was dropped from the hierarchy and blended back, again and again).
//!
//! The busy loops are threads of this test, bounded: they stop when the run ends, and after
//! 120 s whatever happens. With root (SCHED_FIFO allowed) the set runs a second time with
//! `--rt-priority 50`. Both runs print their misses and accuracy, the figures the README
//! reports (`cargo test --release --test load -- --nocapture`).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

mod common;

use common::{start_run, wait_or_kill};

/// Goals of the issue: true force RMS error, largest true force, position RMS error.
const FORCE_RMS_N: f64 = 1.5;
const FORCE_MAX_N: f64 = 12.0;
const POSITION_RMS_M: f64 = 0.010;

/// CPU-bound loops at normal priority, as many as asked, until dropped or 120 s passed.
struct BusyLoops {
    stop: Arc<AtomicBool>,
    threads: Vec<std::thread::JoinHandle<u64>>,
}

impl BusyLoops {
    fn start(count: usize) -> BusyLoops {
        let stop = Arc::new(AtomicBool::new(false));
        let threads = (0..count)
            .map(|_| {
                let stop = stop.clone();
                std::thread::spawn(move || {
                    let until = Instant::now() + Duration::from_secs(120);
                    let mut spins = 0u64;
                    while !stop.load(Ordering::Relaxed) && Instant::now() < until {
                        for _ in 0..10_000 {
                            spins = std::hint::black_box(spins.wrapping_add(1));
                        }
                    }
                    spins
                })
            })
            .collect();
        BusyLoops { stop, threads }
    }
}

impl Drop for BusyLoops {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

fn dir(test: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("strata-load-{}-{test}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Runs the realtime set beside two busy loops; metrics.json.
fn loaded_run(test: &str, extra: &[&str]) -> serde_json::Value {
    let d = dir(test);
    let out = d.join("out");
    let set = Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/surface_tracking.toml");
    let mut args = vec![set.to_str().unwrap(), "--out", out.to_str().unwrap(), "--record", "off", "--no-plots"];
    args.extend_from_slice(extra);
    let _load = BusyLoops::start(2);
    let mut run = start_run(&d, &args);
    let status = wait_or_kill(&mut run, Duration::from_secs(100)).expect("strata run did not finish within 100 s");
    let err = std::fs::read_to_string(d.join("run.err")).unwrap_or_default();
    assert_eq!(status.code(), Some(0), "{err}");
    let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    let f = |k: &str| m[k].as_f64().unwrap_or(f64::NAN);
    println!(
        "{test}: {} deadline misses of {} cycles, {} Commands refused by the hardware; force RMS error {:.2} N, max {:.1} N; position RMS error {:.1} mm",
        m["deadline_misses"],
        m["cycles"],
        m["hardware_rejected_commands"],
        f("force_rms_error_n"),
        f("force_max_n"),
        f("position_rms_error_m") * 1e3
    );
    m
}

fn assert_goals(what: &str, m: &serde_json::Value) {
    let f = |k: &str| m[k].as_f64().unwrap_or(f64::NAN);
    assert_eq!(m["completed"], true, "{what}: {m}");
    assert!(f("force_rms_error_n") <= FORCE_RMS_N, "{what}: force RMS error {} N > {FORCE_RMS_N} N: {m}", f("force_rms_error_n"));
    assert!(f("force_max_n") <= FORCE_MAX_N, "{what}: force max {} N > {FORCE_MAX_N} N: {m}", f("force_max_n"));
    assert!(f("position_rms_error_m") <= POSITION_RMS_M, "{what}: position RMS error {} m > {POSITION_RMS_M} m: {m}", f("position_rms_error_m"));
}

#[test]
fn surface_tracking_beside_two_busy_loops_keeps_its_accuracy() {
    let m = loaded_run("normal", &[]);
    assert_goals("normal priority", &m);
    if euid_is_root() {
        let m = loaded_run("rt", &["--rt-priority", "50"]);
        assert_goals("--rt-priority 50", &m);
    } else {
        println!("--rt-priority 50 skipped: SCHED_FIFO needs root (or CAP_SYS_NICE)");
    }
}

/// Whether this process runs as root (SCHED_FIFO allowed without capabilities).
fn euid_is_root() -> bool {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("Uid:"))
                .and_then(|l| l.split_whitespace().nth(2))
                .map(|euid| euid == "0")
        })
        .unwrap_or(false)
}
