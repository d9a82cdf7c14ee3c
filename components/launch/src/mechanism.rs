//! Door and drawer figures of `strata run` (Table VI): how far the mechanism
//! opened, how well the estimator's d matched the true allowed direction, and the
//! internal force — the grasp force orthogonal to the true allowed direction.
//!
//! Everything is gathered per State seq (Truth and Constraint carry it) and computed at
//! the end, so that a lockstep run gives the same figures every time. The truth comes
//! from the scene config ([`SceneConfig::mechanism`]) and the simulator's Truth; the
//! controller never sees either.

use std::collections::BTreeMap;
use strata_lwr_sim::scene::Mechanism;
use strata_lwr_sim::SceneConfig;
use strata_schemas::{Constraint, State, Truth};

/// The opening a run must reach: 60° for a door, 0.25 m for a drawer.
pub const DOOR_GOAL_DEG: f64 = 60.0;
pub const DRAWER_GOAL_M: f64 = 0.25;
/// The estimate error counts after this much handle travel (m).
pub const ERROR_AFTER_M: f64 = 0.02;

#[derive(Debug, Clone, Copy)]
struct Sample {
    time: f64,
    /// Joint position (rad or m).
    position: f64,
    /// Grasp force of the robot on the object, world.
    force: [f64; 3],
}

/// What the run saw of one door or drawer.
pub struct Tracker {
    mechanism: Mechanism,
    object: String,
    revolute: bool,
    estimator: Option<String>,
    duration: f64,
    truth: BTreeMap<u64, Sample>,
    estimates: BTreeMap<u64, [f64; 3]>,
    /// The first State seq whose Constraint said the mechanism is at its end.
    at_end: Option<u64>,
    limit_states: BTreeMap<u64, bool>,
}

/// One row of the time series.
#[derive(Debug, Clone, Copy)]
pub struct Row {
    pub time: f64,
    /// Door angle (deg) or drawer travel (m).
    pub opening: f64,
    /// Handle path length from rest (m).
    pub travel_m: f64,
    /// Grasp force along the true allowed direction (N).
    pub force_along_n: f64,
    /// Grasp force orthogonal to it (N).
    pub internal_n: f64,
    /// Angle between the estimate answering this State and the truth (deg), if any.
    pub estimate_error_deg: Option<f64>,
    /// The grasp force, world (N).
    pub force: [f64; 3],
}

impl Tracker {
    /// A tracker for a set whose scene is a door or a drawer (`None` otherwise).
    /// `hardware_text` is the set's `[hardware]` section, `model` its robot's model.
    pub fn for_set(hardware_text: &str, model: &strata_core::RobotModel, estimator: Option<String>, duration: f64) -> Result<Option<Tracker>, String> {
        let node = strata_lwr_sim::node::NodeConfig::parse(hardware_text).map_err(|e| e.to_string())?;
        let sim = node.sim_config().map_err(|e| e.to_string())?;
        let (object, revolute) = match &node.scene {
            SceneConfig::Door(d) => (d.name.clone(), true),
            SceneConfig::Drawer(d) => (d.name.clone(), false),
            _ => return Ok(None),
        };
        let q0 = node.q0.clone().unwrap_or_else(|| node.scene.suggested_q0().to_vec());
        let mount = sim.base_pose.isometry();
        let tool = mount * strata_core::kinematics::pose(model, &q0, model.tip);
        let Some(mechanism) = node.scene.mechanism(&mount, &tool.translation.vector).map_err(|e| e.to_string())? else {
            return Ok(None);
        };
        Ok(Some(Tracker {
            mechanism,
            object,
            revolute,
            estimator,
            duration,
            truth: BTreeMap::new(),
            estimates: BTreeMap::new(),
            at_end: None,
            limit_states: BTreeMap::new(),
        }))
    }

    pub fn on_truth(&mut self, t: &Truth) {
        let Some(joint) = t.objects.iter().find(|o| o.object == self.object) else { return };
        let force = t.contacts.iter().find(|c| c.object == self.object).map(|c| c.force).unwrap_or([0.0; 3]);
        self.truth.insert(t.seq, Sample { time: t.time, position: joint.position, force });
    }

    pub fn on_constraint(&mut self, c: &Constraint) {
        if Some(&c.estimator_id) == self.estimator.as_ref() {
            self.estimates.insert(c.seq, c.direction);
            if c.at_end() && self.at_end.is_none_or(|s| c.seq < s) {
                self.at_end = Some(c.seq);
            }
        }
    }

    pub fn on_state(&mut self, s: &State) {
        self.limit_states.insert(s.seq, s.flags & State::AT_JOINT_LIMIT != 0);
    }

    /// The time series, one row per Truth up to the run's duration.
    pub fn rows(&self) -> Vec<Row> {
        let v3 = |a: [f64; 3]| nalgebra::Vector3::new(a[0], a[1], a[2]);
        self.truth
            .iter()
            .filter(|(_, s)| s.time <= self.duration + 1e-9)
            .map(|(seq, s)| {
                let d = self.mechanism.direction(s.position);
                let f = v3(s.force);
                let along = f.dot(&d);
                let estimate_error_deg = self.estimates.get(seq).map(|e| {
                    let e = v3(*e);
                    e.cross(&d).norm().atan2(e.dot(&d)).to_degrees()
                });
                Row {
                    time: s.time,
                    opening: if self.revolute { s.position.to_degrees() } else { s.position },
                    travel_m: self.mechanism.travel(s.position),
                    force_along_n: along,
                    internal_n: (f - d * along).norm(),
                    estimate_error_deg,
                    force: s.force,
                }
            })
            .collect()
    }

    /// The figures for metrics.json.
    pub fn metrics(&self) -> serde_json::Map<String, serde_json::Value> {
        let rows = self.rows();
        let rms = |v: &[f64]| if v.is_empty() { None } else { Some((v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt()) };
        let max = |v: &[f64]| v.iter().cloned().fold(None, |m: Option<f64>, x| Some(m.map_or(x, |m| m.max(x))));
        let internal: Vec<f64> = rows.iter().map(|r| r.internal_n).collect();
        let grasp: Vec<f64> = rows.iter().map(|r| r.force_along_n.hypot(r.internal_n)).collect();
        let errors: Vec<f64> = rows.iter().filter(|r| r.travel_m >= ERROR_AFTER_M).filter_map(|r| r.estimate_error_deg).collect();
        let (unit, goal) = if self.revolute { ("deg", DOOR_GOAL_DEG) } else { ("m", DRAWER_GOAL_M) };
        let reached = rows.iter().find(|r| r.opening >= goal).map(|r| r.time);
        let final_opening = rows.last().map(|r| r.opening);
        let max_opening = max(&rows.iter().map(|r| r.opening).collect::<Vec<_>>());
        let name = if self.revolute { "door_angle" } else { "drawer_travel" };
        let mut m = serde_json::Map::new();
        let mut put = |k: String, v: serde_json::Value| {
            m.insert(k, v);
        };
        put("mechanism".into(), serde_json::json!(if self.revolute { "door" } else { "drawer" }));
        put(format!("{name}_{unit}"), serde_json::json!(final_opening));
        put(format!("{name}_max_{unit}"), serde_json::json!(max_opening));
        put("opening_goal".into(), serde_json::json!(goal));
        put("opening_goal_reached_s".into(), serde_json::json!(reached));
        put("estimate_error_rms_deg".into(), serde_json::json!(rms(&errors)));
        put("estimate_error_max_deg".into(), serde_json::json!(max(&errors)));
        put("estimate_error_after_m".into(), serde_json::json!(ERROR_AFTER_M));
        put("estimate_samples".into(), serde_json::json!(errors.len()));
        put("internal_force_rms_n".into(), serde_json::json!(rms(&internal)));
        put("internal_force_max_n".into(), serde_json::json!(max(&internal)));
        put("grasp_force_max_n".into(), serde_json::json!(max(&grasp)));
        // When the estimator first said "at the end of the travel" (Constraint::AT_END).
        let at_end_s = self.at_end.and_then(|seq| self.truth.get(&seq)).map(|s| s.time);
        put("at_end_s".into(), serde_json::json!(at_end_s));
        put("at_joint_limit_cycles".into(), serde_json::json!(self.limit_states.values().filter(|b| **b).count()));
        m
    }

    /// The time series as CSV.
    pub fn csv(&self) -> String {
        let mut out = String::from("time_s,opening,travel_m,force_along_n,internal_force_n,estimate_error_deg,fx_n,fy_n,fz_n\n");
        for r in self.rows() {
            let e = r.estimate_error_deg.map(|e| format!("{e:.4}")).unwrap_or_default();
            let [fx, fy, fz] = r.force;
            out.push_str(&format!("{:.4},{:.6},{:.6},{:.4},{:.4},{e},{fx:.4},{fy:.4},{fz:.4}\n", r.time, r.opening, r.travel_m, r.force_along_n, r.internal_n));
        }
        out
    }

    /// Door: "deg"; drawer: "m".
    pub fn opening_label(&self) -> &'static str {
        if self.revolute {
            "door angle (deg)"
        } else {
            "drawer travel (m)"
        }
    }
}

impl Tracker {
    /// `dir/mechanism.png`: the opening, the estimate's error and the grasp forces
    /// against time.
    pub fn write_plot(&self, dir: &std::path::Path) -> Result<std::path::PathBuf, String> {
        use crate::plot::{hline, thin, write_png, Chart, Line, SIZE};
        let rows = self.rows();
        let n = 2000;
        let series = |f: &dyn Fn(&Row) -> Option<f64>| thin(&rows.iter().filter_map(|r| f(r).map(|y| (r.time, y))).collect::<Vec<_>>(), n);
        let t1 = rows.last().map_or(self.duration, |r| r.time);
        let (goal, what) = if self.revolute { (DOOR_GOAL_DEG, "door angle") } else { (DRAWER_GOAL_M, "drawer travel") };
        let charts = vec![
            Chart::new(
                &format!("Opening: {what} (simulator truth)"),
                "time (s)",
                self.opening_label(),
                vec![Line::new(what, series(&|r| Some(r.opening))), hline("goal", goal, 0.0, t1)],
            ),
            Chart::new(
                &format!("Estimate error: angle between the estimator's d and the true direction (counted after {ERROR_AFTER_M} m)"),
                "time (s)",
                "error (deg)",
                vec![Line::new("estimate error", series(&|r| r.estimate_error_deg))],
            ),
            Chart::new(
                "Grasp force: along the true allowed direction and orthogonal to it (internal)",
                "time (s)",
                "force (N)",
                vec![
                    Line::new("along d (true)", series(&|r| Some(r.force_along_n))),
                    Line::new("internal", series(&|r| Some(r.internal_n))),
                    hline("10 N target", 10.0, 0.0, t1),
                ],
            ),
        ];
        let path = dir.join("mechanism.png");
        write_png(&path, &charts, (SIZE.0, SIZE.1 * 3 / 2))?;
        Ok(path)
    }
}
