//! `strata experiment fig3|fig4|fig5 [--out DIR]`: the sweeps of the paper's section VI,
//! each point a lockstep `strata run` with `--set` overrides, run in parallel (up to the
//! core count), then a table (`DIR/<fig>.csv`, `DIR/<fig>.json`) and a plot
//! (`DIR/<fig>.png`).
//!
//! - fig3 (Fig. 3): surface tracking with joint stiffness K ∈ {100, 200, 400, 800, 1600}
//!   Nm/rad on every joint (`hardware.controller.stiffness`): force and position RMS
//!   error against K.
//! - fig4 (Fig. 4): surface tracking with the circle at 0.05–0.4 Hz
//!   (`task.circle.desired.terms`): the same errors against execution speed.
//! - fig5 (Fig. 5): ‖q̇_v‖ over time for circle drawing with the joint-limit-violating
//!   constrained stack against the relaxed one, and the constrained stack once more with
//!   the continuous joint-limit handling (`combiner.limits=smooth`, "smooth").
//! - mechanisms (beyond the paper): the door and drawer sets on a grid of mechanisms
//!   they do not ship ([`crate::mechanism_grid`]).

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use strata_runtime::Exit;

use crate::plot::{write_png, Chart, Line, SIZE};

/// Options of `strata experiment`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Which figure: fig3 (stiffness sweep), fig4 (speed sweep), fig5 (‖q̇_v‖, constrained vs relaxed circle drawing, and constrained with smooth joint limits), mechanisms (the door and drawer sets on 30 mechanisms they do not ship).
    #[arg(value_name = "FIG", value_parser = ["fig3", "fig4", "fig5", "mechanisms"])]
    pub fig: String,
    /// Output directory [default: out/experiments]; every run in DIR/<fig>/<point>/.
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Simulated seconds per run (default: each deploy file's duration_s).
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
    /// Sweep values instead of the defaults (fig3: K in Nm/rad; fig4: circle frequency in Hz), comma-separated.
    #[arg(long, value_name = "LIST", value_delimiter = ',')]
    pub values: Vec<f64>,
    /// Runs at once [default: the number of cores].
    #[arg(long, value_name = "N")]
    pub jobs: Option<usize>,
}

/// Fig. 3: joint stiffness K (Nm/rad).
pub const FIG3_K: [f64; 5] = [100.0, 200.0, 400.0, 800.0, 1600.0];
/// Fig. 4: circle frequency (Hz); the paper's surface tracking runs at 0.1 Hz.
pub const FIG4_HZ: [f64; 5] = [0.05, 0.1, 0.2, 0.3, 0.4];

/// One point of a sweep: a `strata run` of `file` with `sets`.
pub(crate) struct Point {
    pub(crate) label: String,
    pub(crate) x: f64,
    pub(crate) file: PathBuf,
    pub(crate) sets: Vec<String>,
    pub(crate) out: PathBuf,
}

pub(crate) fn repo_file(p: &str) -> PathBuf {
    // The deploy files live in the checkout; run from its root (README) or anywhere in
    // it: look upwards for deploy/.
    let mut dir = std::env::current_dir().unwrap_or_default();
    loop {
        let c = dir.join(p);
        if c.exists() {
            return c;
        }
        if !dir.pop() {
            return PathBuf::from(p);
        }
    }
}

/// Runs every point, at most `jobs` at once; returns each point's metrics.json (or why not).
pub(crate) fn run_points(points: &[Point], duration: Option<f64>, jobs: usize, fig: &str) -> Vec<Result<serde_json::Value, String>> {
    let exe = std::env::current_exe().expect("the strata binary");
    let mut results: Vec<Option<Result<serde_json::Value, String>>> = (0..points.len()).map(|_| None).collect();
    let mut running: Vec<(usize, std::process::Child)> = Vec::new();
    let mut next = 0;
    let t0 = Instant::now();
    while results.iter().any(|r| r.is_none()) {
        while running.len() < jobs && next < points.len() {
            let p = &points[next];
            let _ = std::fs::create_dir_all(&p.out);
            let mut cmd = Command::new(&exe);
            // Lockstep gives the same figures whatever the processes; the tasks in the
            // combiner's process make it the fastest (README, cost per cycle).
            cmd.arg("run")
                .arg(&p.file)
                .arg("--lockstep")
                .arg("--colocate-combiner")
                .arg("--out")
                .arg(&p.out)
                .args(["--record", "off"]);
            if let Some(d) = duration {
                cmd.arg("--duration").arg(d.to_string());
            }
            for s in &p.sets {
                cmd.arg("--set").arg(s);
            }
            let err = std::fs::File::create(p.out.join("run.err"));
            cmd.stdin(Stdio::null()).stdout(Stdio::null());
            match err {
                Ok(f) => cmd.stderr(f),
                Err(_) => cmd.stderr(Stdio::null()),
            };
            match cmd.spawn() {
                Ok(c) => running.push((next, c)),
                Err(e) => results[next] = Some(Err(format!("cannot start strata run: {e}"))),
            }
            next += 1;
        }
        std::thread::sleep(Duration::from_millis(100));
        let mut i = 0;
        while i < running.len() {
            if let Ok(Some(status)) = running[i].1.try_wait() {
                let (k, _) = running.remove(i);
                let p = &points[k];
                let r = if status.success() {
                    std::fs::read_to_string(p.out.join("metrics.json"))
                        .map_err(|e| e.to_string())
                        .and_then(|t| serde_json::from_str(&t).map_err(|e| e.to_string()))
                } else {
                    let err = std::fs::read_to_string(p.out.join("run.err")).unwrap_or_default();
                    Err(format!("strata run exited with {status}: {}", err.lines().rev().take(3).collect::<Vec<_>>().join(" | ")))
                };
                let done = results.iter().filter(|r| r.is_some()).count() + 1;
                eprintln!(
                    "strata experiment {fig}: {} {} ({done}/{}, {:.0} s)",
                    p.label,
                    if r.is_ok() { "done" } else { "FAILED" },
                    points.len(),
                    t0.elapsed().as_secs_f64()
                );
                results[k] = Some(r);
            } else {
                i += 1;
            }
        }
    }
    results.into_iter().map(|r| r.unwrap()).collect()
}

fn num(m: &serde_json::Value, key: &str) -> Option<f64> {
    m.get(key).and_then(|v| v.as_f64())
}

/// The sweep table: one row per point with the metrics of the figure.
fn table(points: &[Point], results: &[Result<serde_json::Value, String>], x_name: &str, keys: &[&str]) -> (String, serde_json::Value) {
    let mut csv = format!("{x_name},{}\n", keys.join(","));
    let mut rows = Vec::new();
    for (p, r) in points.iter().zip(results) {
        let m = r.as_ref().ok();
        let vals: Vec<Option<f64>> = keys.iter().map(|k| m.and_then(|m| num(m, k))).collect();
        csv.push_str(&format!("{},{}\n", p.x, vals.iter().map(|v| v.map(|v| v.to_string()).unwrap_or_default()).collect::<Vec<_>>().join(",")));
        let mut row = serde_json::Map::new();
        row.insert(x_name.into(), serde_json::json!(p.x));
        for (k, v) in keys.iter().zip(&vals) {
            row.insert((*k).into(), serde_json::json!(v));
        }
        row.insert("run".into(), serde_json::json!(p.out.display().to_string()));
        if let Err(e) = r {
            row.insert("error".into(), serde_json::json!(e));
        }
        rows.push(serde_json::Value::Object(row));
    }
    (csv, serde_json::Value::Array(rows))
}

/// `key` (× `scale`) against the swept value; `labels` = [title, x label, y label].
fn sweep_chart(points: &[Point], results: &[Result<serde_json::Value, String>], key: &str, scale: f64, labels: [&str; 3], log_x: bool) -> Chart {
    let [title, x_label, y_label] = labels;
    let pts: Vec<(f64, f64)> = points
        .iter()
        .zip(results)
        .filter_map(|(p, r)| Some((p.x, num(r.as_ref().ok()?, key)? * scale)))
        .collect();
    Chart { log_x, ..Chart::new(title, x_label, y_label, vec![Line::markers(key, pts)]) }
}

/// `strata experiment`.
/// `strata experiment FIG`: the sweep's lockstep runs, the table and the chart. Bad input is
/// refused before any run starts; a failed run fails the command after the table is written.
pub fn run(args: Args) -> Result<(), Exit> {
    let out = args.out.clone().unwrap_or_else(|| PathBuf::from("out/experiments"));
    let jobs = args
        .jobs
        .unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1))
        .max(1);
    if let Some(d) = args.duration {
        if !(d.is_finite() && d > 0.0) {
            return Err(Exit::Input(format!("--duration: expected a positive number of seconds, found {d}")));
        }
    }
    let fig = args.fig.as_str();
    if fig == "mechanisms" {
        if !args.values.is_empty() {
            return Err(Exit::Input("mechanisms: --values does not apply (the grid is fixed; see docs/ARCHITECTURE.md)".into()));
        }
        return crate::mechanism_grid::run(&out, args.duration, jobs);
    }
    let dir = out.join(fig);
    let surface = repo_file("deploy/surface_tracking.toml");
    let points: Vec<Point> = match fig {
        "fig3" => {
            let ks = if args.values.is_empty() { FIG3_K.to_vec() } else { args.values.clone() };
            ks.iter()
                .map(|k| Point {
                    label: format!("K = {k} Nm/rad"),
                    x: *k,
                    file: surface.clone(),
                    sets: vec![format!("hardware.controller.stiffness=[{}]", vec![k.to_string(); 7].join(", "))],
                    out: dir.join(format!("K{k}")),
                })
                .collect()
        }
        "fig4" => {
            let hz = if args.values.is_empty() { FIG4_HZ.to_vec() } else { args.values.clone() };
            hz.iter()
                .map(|f| Point {
                    label: format!("circle at {f} Hz"),
                    x: *f,
                    file: surface.clone(),
                    sets: vec![format!("task.circle.desired.terms=[{{ circle = {{ axes = [1, 2], radius = 0.05, frequency_hz = {f} }} }}]")],
                    out: dir.join(format!("f{f}")),
                })
                .collect()
        }
        _ => {
            // "smooth": the constrained set with the continuous joint-limit handling.
            let constrained = "deploy/circle_drawing_constrained.toml";
            let files: [(&str, &str, &[&str]); 3] =
                [("constrained", constrained, &[]), ("relaxed", "deploy/circle_drawing.toml", &[]), ("smooth", constrained, &["combiner.limits=smooth"])];
            let mut v = Vec::new();
            for (i, (label, f, sets)) in files.iter().enumerate() {
                let file = repo_file(f);
                if !file.exists() {
                    return Err(Exit::Input(format!("fig5: {f} not found (run from the checkout)")));
                }
                v.push(Point { label: (*label).into(), x: i as f64, file, sets: sets.iter().map(|s| s.to_string()).collect(), out: dir.join(label) });
            }
            v
        }
    };
    std::fs::create_dir_all(&dir).map_err(|e| Exit::Failure(format!("{}: {e}", dir.display())))?;
    // Check every point's file and overrides before starting anything.
    for p in &points {
        crate::overrides::load(&p.file, &p.sets).map_err(|e| Exit::Input(format!("{fig}: {e}")))?;
    }
    eprintln!("strata experiment {fig}: {} lockstep runs, {jobs} at a time, in {}", points.len(), dir.display());
    let results = run_points(&points, args.duration, jobs, fig);
    let keys: &[&str] = match fig {
        "fig5" => &["qdot_v_max_jump", "qdot_v_max_norm", "max_joint_limit_violation_rad", "position_rms_error_m"],
        _ => &["force_rms_error_n", "position_rms_error_m", "force_mean_n", "orientation_max_error_deg"],
    };
    let x_name = match fig {
        "fig3" => "stiffness_nm_per_rad",
        "fig4" => "circle_frequency_hz",
        _ => "set",
    };
    let (csv, mut rows) = table(&points, &results, x_name, keys);
    if fig == "fig5" {
        for (row, p) in rows.as_array_mut().unwrap().iter_mut().zip(&points) {
            row["set"] = serde_json::json!(p.label);
        }
    }
    let csv = if fig == "fig5" {
        csv.replacen("\n0,", "\nconstrained,", 1)
            .replacen("\n1,", "\nrelaxed,", 1)
            .replacen("\n2,", "\nsmooth,", 1)
    } else {
        csv
    };
    let charts = match fig {
        "fig3" => vec![
            sweep_chart(&points, &results, "force_rms_error_n", 1.0, ["Fig. 3: force RMS error vs joint stiffness", "K (Nm/rad)", "force RMS error (N)"], true),
            sweep_chart(
                &points,
                &results,
                "position_rms_error_m",
                1e3,
                ["Fig. 3: position RMS error vs joint stiffness", "K (Nm/rad)", "position RMS error (mm)"],
                true,
            ),
        ],
        "fig4" => vec![
            sweep_chart(
                &points,
                &results,
                "force_rms_error_n",
                1.0,
                ["Fig. 4: force RMS error vs execution speed", "circle frequency (Hz)", "force RMS error (N)"],
                false,
            ),
            sweep_chart(
                &points,
                &results,
                "position_rms_error_m",
                1e3,
                ["Fig. 4: position RMS error vs execution speed", "circle frequency (Hz)", "position RMS error (mm)"],
                false,
            ),
        ],
        _ => {
            let lines = points.iter().map(|p| Line::new(&p.label, read_series(&p.out.join("qdot_v.csv")))).collect();
            vec![Chart::new("Fig. 5: ‖q̇_v‖, constrained (lock, smooth limits) vs relaxed circle drawing", "time (s)", "‖q̇_v‖ (rad/s)", lines)]
        }
    };
    let png = out.join(format!("{fig}.png"));
    let writes = [(out.join(format!("{fig}.csv")), csv.clone()), (out.join(format!("{fig}.json")), serde_json::to_string_pretty(&rows).unwrap() + "\n")];
    for (p, text) in &writes {
        std::fs::write(p, text).map_err(|e| Exit::Failure(format!("{}: {e}", p.display())))?;
    }
    if let Err(e) = write_png(&png, &charts, (SIZE.0, SIZE.1 / 2 * charts.len().max(2) as u32)) {
        eprintln!("strata experiment: {e}");
    }
    print!("{csv}");
    let failed: Vec<&str> = points.iter().zip(&results).filter(|(_, r)| r.is_err()).map(|(p, _)| p.label.as_str()).collect();
    eprintln!("strata experiment {fig}: wrote {}, {}.csv, {}.json", png.display(), fig, fig);
    if !failed.is_empty() {
        return Err(Exit::Failure(format!("{fig}: failed runs: {} (see run.err in each run's directory)", failed.join(", "))));
    }
    Ok(())
}

/// `time,value` lines of a CSV with a header.
fn read_series(path: &Path) -> Vec<(f64, f64)> {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    text.lines()
        .skip(1)
        .filter_map(|l| l.split_once(','))
        .filter_map(|(a, b)| Some((a.parse().ok()?, b.parse().ok()?)))
        .collect()
}
