//! The time series `strata run` keeps for its plots (`DIR/*.png`), from what it sees of
//! the bus ([`crate::observe`]): contact force (Truth) against σ_d, each task's error norm
//! (the combiner's TaskErrors), ‖q̇_v‖ (Command) and the joint positions against their limits (State).

use crate::plot::{hline, write_png, Chart, Line, SIZE};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use strata_schemas::{Command, State, TaskErrors, Truth};

/// Every series of one run, in simulated time.
#[derive(Default)]
pub struct RunSeries {
    duration_s: f64,
    /// State seq → time (Commands and TaskErrors carry only the seq).
    times: BTreeMap<u64, f64>,
    /// Σ contact normal force along base x (Truth), N.
    pub force: Vec<(f64, f64)>,
    /// ‖q̇_v‖ by Command seq, rad/s.
    qdot_v: BTreeMap<u64, f64>,
    /// Joint positions q (State), rad.
    pub q: Vec<(f64, Vec<f64>)>,
    /// Per task: priority and error norm by State seq.
    errors: crate::monitor::ErrorsByTask,
}

impl RunSeries {
    pub fn new(duration_s: f64) -> RunSeries {
        RunSeries { duration_s, ..RunSeries::default() }
    }

    fn in_run(&self, t: f64) -> bool {
        t <= self.duration_s + 1e-9
    }

    /// A State: its time by seq, and q (the first State of each seq in the run).
    pub fn on_state(&mut self, st: State) {
        if self.in_run(st.time) && self.times.insert(st.seq, st.time).is_none() {
            self.q.push((st.time, st.q));
        }
    }

    /// A Truth: the contact force along base x, newer ones only.
    pub fn on_truth(&mut self, t: &Truth) {
        if self.in_run(t.time) && self.force.last().is_none_or(|(t0, _)| t.time > *t0) {
            self.force.push((t.time, t.contacts.iter().map(|c| c.force[0]).sum()));
        }
    }

    /// A Command: ‖q̇_v‖ by its seq.
    pub fn on_command(&mut self, c: &Command) {
        self.qdot_v.insert(c.seq, c.qdot_v.iter().map(|v| v * v).sum::<f64>().sqrt());
    }

    /// A TaskErrors: each entry's priority and error norm under its task, by State seq.
    pub fn on_task_errors(&mut self, t: &TaskErrors) {
        for e in &t.entries {
            let Some(id) = t.task_ids.get(e.task as usize) else { continue };
            crate::monitor::add_task_error(&mut self.errors, id, e);
        }
    }

    fn timed(&self, by_seq: &BTreeMap<u64, f64>) -> Vec<(f64, f64)> {
        by_seq.iter().filter_map(|(s, v)| self.times.get(s).map(|t| (*t, *v))).collect()
    }

    /// ‖q̇_v‖ over time.
    pub fn qdot_v_norm(&self) -> Vec<(f64, f64)> {
        self.timed(&self.qdot_v)
    }

    /// `time_s,qdot_v_norm` lines (DIR/qdot_v.csv; `strata experiment fig5` reads it).
    pub fn qdot_v_csv(&self) -> String {
        let mut s = String::from("time_s,qdot_v_norm\n");
        for (t, v) in self.qdot_v_norm() {
            s.push_str(&format!("{t},{v}\n"));
        }
        s
    }

    /// Task id → (priority, error norm over time).
    pub fn task_errors(&self) -> BTreeMap<String, (u32, Vec<(f64, f64)>)> {
        self.errors.iter().map(|(id, (p, e))| (id.clone(), (*p, self.timed(e)))).collect()
    }

    /// Writes `force.png` (contact scenes), `task_errors.png`, `qdot_v.png` and
    /// `joints.png` (with the joint limits of `model`) into `dir`; returns the files
    /// written.
    pub fn write_plots(&self, dir: &Path, model: &strata_core::RobotModel, force_target_n: Option<f64>, contact: bool) -> Result<Vec<PathBuf>, String> {
        let mut written = Vec::new();
        let t1 = self.duration_s;
        let mut put = |name: &str, charts: Vec<Chart>, size: (u32, u32)| -> Result<(), String> {
            let p = dir.join(name);
            write_png(&p, &charts, size)?;
            written.push(p);
            Ok(())
        };
        if contact {
            let mut lines = vec![Line::new("contact force (Truth)", self.force.clone())];
            if let Some(f) = force_target_n {
                lines.push(hline("σ_d", f, 0.0, t1));
            }
            put("force.png", vec![Chart::new("Contact normal force along base x", "time (s)", "force (N)", lines)], SIZE)?;
        }
        let errors = self.task_errors();
        let charts: Vec<Chart> = errors
            .iter()
            .map(|(id, (p, e))| {
                Chart::new(
                    &format!("task {id} (priority {p}): error norm ‖σ_d − σ‖ in its subspace"),
                    "time (s)",
                    "error norm (task units)",
                    vec![Line::new(id, e.clone())],
                )
            })
            .collect();
        if !charts.is_empty() {
            let h = (260 * charts.len() as u32).max(SIZE.1 / 2);
            put("task_errors.png", charts, (SIZE.0, h))?;
        }
        put(
            "qdot_v.png",
            vec![Chart::new("Virtual joint velocity ‖q̇_v‖ (Command)", "time (s)", "‖q̇_v‖ (rad/s)", vec![Line::new("‖q̇_v‖", self.qdot_v_norm())])],
            SIZE,
        )?;
        let limits = model.limits();
        let n = self.q.first().map(|(_, q)| q.len()).unwrap_or(0);
        let charts: Vec<Chart> = (0..n)
            .map(|j| {
                let mut lines = vec![Line::new(&format!("q{}", j + 1), self.q.iter().map(|(t, q)| (*t, q[j])).collect())];
                if let Some(l) = limits.get(j).filter(|l| l.lower.is_finite() && l.upper.is_finite()) {
                    lines.push(hline("limits", l.lower, 0.0, t1));
                    lines.push(hline("", l.upper, 0.0, t1));
                }
                Chart::new(&format!("joint {}", j + 1), "time (s)", "q (rad)", lines)
            })
            .collect();
        if !charts.is_empty() {
            put("joints.png", charts, (SIZE.0, 220 * n as u32))?;
        }
        Ok(written)
    }
}
