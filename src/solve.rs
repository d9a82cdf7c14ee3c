//! `strata solve`: one combination (eq. 26/27), JSON in and out, no network
//! (docs/ARCHITECTURE.md §9).

use nalgebra::{DMatrix, DVector};
use serde::Deserialize;
use serde_json::json;
use std::io::Read;
use std::path::PathBuf;
use std::time::Instant;
use strata_core::hierarchy::solve as solve_stack;
use strata_core::linalg::RankTolerance;
use strata_core::{stack_levels, HierarchyOptions, Method, TaskRows};
use strata_runtime::Exit;

#[derive(clap::Args)]
pub struct Args {
    /// Input JSON file, or - (the default) for standard input.
    input: Option<PathBuf>,
    /// Solve N times and report the median time of one solve as "median_ns".
    #[arg(long, value_name = "N")]
    repeat: Option<u32>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Input {
    n: usize,
    #[serde(default = "default_method")]
    method: String,
    #[serde(default)]
    locked_joints: Vec<usize>,
    #[serde(default)]
    damping: f64,
    /// Optional |q̇_v,j| ≤ v_j; the solution is scaled down as a whole.
    #[serde(default)]
    velocity_limits: Option<Vec<f64>>,
    /// Optional relative rank tolerance (default 1e-9).
    #[serde(default)]
    rank_tolerance: Option<f64>,
    /// Parsed one by one so that an error can name its task.
    tasks: Vec<serde_json::Value>,
}

/// JSON has no NaN or Infinity: say so when that is where parsing stopped.
fn non_finite_hint(text: &str, error: &serde_json::Error) -> &'static str {
    if !error.is_syntax() {
        return "";
    }
    let line = text.lines().nth(error.line().saturating_sub(1)).unwrap_or("");
    let at: String = line.chars().skip(error.column().saturating_sub(2)).take(10).collect();
    if ["NaN", "Infinity", "-Infinity", "nan", "inf", "-inf"]
        .iter()
        .any(|t| at.trim_start_matches([',', '[', ' ']).starts_with(t))
    {
        " (JSON has no NaN or Infinity: every number must be finite)"
    } else {
        ""
    }
}

fn default_method() -> String {
    "eq26".into()
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct InputTask {
    id: String,
    priority: u32,
    #[serde(rename = "A")]
    a: Vec<Vec<f64>>,
    lambda: Vec<f64>,
}

fn read_input(path: Option<&PathBuf>) -> Result<(String, String), Exit> {
    match path {
        Some(p) if p.as_os_str() != "-" => {
            let text = std::fs::read_to_string(p).map_err(|e| Exit::Input(format!("{}: {e}", p.display())))?;
            Ok((text, p.display().to_string()))
        }
        _ => {
            let mut text = String::new();
            std::io::stdin().read_to_string(&mut text).map_err(|e| Exit::Input(format!("stdin: {e}")))?;
            Ok((text, "stdin".into()))
        }
    }
}

pub fn run(args: Args) -> Result<String, Exit> {
    let (text, source) = read_input(args.input.as_ref())?;
    let input: Input = serde_json::from_str(&text).map_err(|e| Exit::Input(format!("{source}: {e}{}", non_finite_hint(&text, &e))))?;
    let problem = Problem::from_input(input).map_err(|e| Exit::Input(format!("{source}: {e}")))?;
    let solution = problem.solve();
    let mut out = json!({
        "qdot_v": solution.qdot_v.iter().copied().collect::<Vec<f64>>(),
        "levels": solution.levels.iter().map(|l| json!({
            "priority": l.priority,
            "rows": l.rows,
            "rank": l.rank,
            "residual": l.residual,
        })).collect::<Vec<_>>(),
        "velocity_scale": solution.velocity_scale,
        "locked_joints": (0..problem.n).filter(|&j| solution.locked[j]).collect::<Vec<_>>(),
    });
    if let Some(repeat) = args.repeat {
        if repeat == 0 {
            return Err(Exit::Input("--repeat must be at least 1".into()));
        }
        out["median_ns"] = json!(problem.median_ns(repeat));
    }
    Ok(out.to_string())
}

struct Problem {
    n: usize,
    tasks: Vec<TaskRows>,
    locked: Vec<usize>,
    velocity_limits: Option<Vec<f64>>,
    options: HierarchyOptions,
}

impl Problem {
    fn from_input(input: Input) -> Result<Self, String> {
        let n = input.n;
        if n == 0 {
            return Err("n must be at least 1".into());
        }
        let method: Method = input.method.parse().map_err(|e| format!("method: {e}"))?;
        if !(input.damping >= 0.0 && input.damping.is_finite()) {
            return Err(format!("damping: {} is not a non-negative number", input.damping));
        }
        if let Some(&j) = input.locked_joints.iter().find(|&&j| j >= n) {
            return Err(format!("locked_joints: joint {j} does not exist (0-based, n = {n})"));
        }
        if let Some(v) = &input.velocity_limits {
            if v.len() != n {
                return Err(format!("velocity_limits has {} entries, expected n = {n}", v.len()));
            }
            if let Some(j) = v.iter().position(|x| !(*x > 0.0)) {
                return Err(format!("velocity_limits[{j}] = {} is not a positive number", v[j]));
            }
        }
        let mut tolerance = RankTolerance::default();
        if let Some(r) = input.rank_tolerance {
            if !(r > 0.0 && r < 1.0) {
                return Err(format!("rank_tolerance: {r} is not in (0, 1)"));
            }
            tolerance.relative = r;
        }
        if input.tasks.is_empty() {
            return Err("tasks: the stack is empty".into());
        }
        let mut parsed: Vec<InputTask> = Vec::with_capacity(input.tasks.len());
        for (i, value) in input.tasks.into_iter().enumerate() {
            let id = value.get("id").and_then(|v| v.as_str()).map(|id| format!("task '{id}' ")).unwrap_or_default();
            parsed.push(serde_json::from_value(value).map_err(|e| format!("{id}(tasks[{i}]): {e}"))?);
        }
        let mut tasks = Vec::with_capacity(parsed.len());
        for (i, t) in parsed.iter().enumerate() {
            let name = format!("task '{}' (tasks[{i}])", t.id);
            if parsed[..i].iter().any(|o| o.id == t.id) {
                return Err(format!("{name}: id is used by an earlier task"));
            }
            if t.priority == 0 {
                return Err(format!("{name}: priority 0 (1 is the highest)"));
            }
            if t.a.is_empty() {
                return Err(format!("{name}: A has no rows"));
            }
            if t.lambda.len() != t.a.len() {
                return Err(format!("{name}: lambda has {} entries, A has {} rows", t.lambda.len(), t.a.len()));
            }
            if let Some((r, row)) = t.a.iter().enumerate().find(|(_, row)| row.len() != n) {
                return Err(format!("{name}: A row {r} has {} entries, expected n = {n}", row.len()));
            }
            if let Some(k) = t.lambda.iter().position(|v| !v.is_finite()) {
                return Err(format!("{name}: lambda[{k}] is not finite"));
            }
            let a = DMatrix::from_fn(t.a.len(), n, |r, c| t.a[r][c]);
            tasks.push(TaskRows { priority: t.priority, a, lambda: DVector::from_column_slice(&t.lambda) });
        }
        if let Err(e) = stack_levels(n, &tasks) {
            return Err(format!("task '{}' (tasks[{}]): {}", parsed[e.task()].id, e.task(), e.reason()));
        }
        Ok(Problem {
            n,
            tasks,
            locked: input.locked_joints,
            velocity_limits: input.velocity_limits,
            options: HierarchyOptions { method, tolerance, damping: input.damping, ..HierarchyOptions::default() },
        })
    }

    fn solve(&self) -> strata_core::Solution {
        let levels = stack_levels(self.n, &self.tasks).expect("validated in from_input");
        solve_stack(&levels, self.n, &self.locked, None, self.velocity_limits.as_deref(), &self.options)
    }

    /// Median wall time of one solve, stacking included, over `repeat` solves.
    fn median_ns(&self, repeat: u32) -> u64 {
        let mut times: Vec<u64> = (0..repeat)
            .map(|_| {
                let start = Instant::now();
                std::hint::black_box(self.solve());
                start.elapsed().as_nanos() as u64
            })
            .collect();
        times.sort_unstable();
        times[times.len() / 2]
    }
}
