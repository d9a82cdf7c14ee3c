//! `strata franka --config FILE` (a deploy file's `[hardware]` when `kind = "franka"`):
//! the rules' bounds, the tracker's margin, the joint impedance and collision behaviour set
//! at start, and [`FrankaConfig::check`], what the adapter refuses before it connects.
//!
//! The robot itself (its URDF, its joint limits) is not configured: it is the one the
//! robot serves.

use serde::Deserialize;
use std::path::Path;
use strata_runtime::config_values::{count, toml_error, PerJoint};
use strata_runtime::{ConfigError, Exit, Problem};

/// The adapter's config file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrankaConfig {
    /// Which hardware a deploy file's `[hardware]` is; always "franka" here.
    #[serde(default = "default_kind")]
    pub kind: String,
    /// A simulator `strata run` starts and connects to instead of a robot's address
    /// ("franka-sim"); the adapter itself ignores it.
    #[serde(default)]
    pub simulator: Option<String>,
    /// The robot's address, HOST[:PORT] (default port 1337), when `strata run` starts the
    /// adapter; `--robot-ip` overrides it.
    #[serde(default)]
    pub robot_ip: Option<String>,
    /// The link of the robot's URDF whose pose, Jacobian and wrench State reports.
    #[serde(default = "default_tool_link")]
    pub tool_link: String,
    /// The hardware tick: States published and Commands applied per second (default 500).
    #[serde(default = "default_rate_hz")]
    pub rate_hz: f64,
    /// Ticks without a valid Command that are tolerated; one more and the adapter holds
    /// (default 5: 10 ms at 500 Hz).
    #[serde(default = "default_watchdog", deserialize_with = "count")]
    pub watchdog: u32,
    /// Largest accepted |q_v(k+1) − q_v(k)| per joint, rad (default 0.25).
    #[serde(default = "default_max_step")]
    pub max_step_rad: f64,
    /// Realtime: the oldest State a Command may answer, in ticks before the newest (default 2).
    #[serde(default = "default_max_lag", deserialize_with = "count")]
    pub max_lag: u64,
    /// The rules' bound on |q̇_v| per joint, rad/s (default 1.0; Franka allows 2.175–2.61).
    #[serde(default = "default_max_qdot_v")]
    pub max_qdot_v: PerJoint,
    /// The rules' bound on |q̈_v| per joint, rad/s² (default 5.0; Franka allows 7.5–10).
    #[serde(default = "default_max_qddot_v")]
    pub max_qddot_v: PerJoint,
    /// The fraction of Franka's velocity, acceleration and jerk bounds the 1 kHz set point
    /// uses (default 0.9).
    #[serde(default = "default_margin")]
    pub margin: f64,
    /// The joint impedance controller's stiffness K, N·m/rad, set at start and served in
    /// the Model (default libfranka's examples': 3000, 3000, 3000, 2500, 2500, 2000, 2000).
    #[serde(default = "default_stiffness")]
    pub stiffness: Vec<f64>,
    /// The damping D served in the Model, N·m·s/rad. Franka does not publish the damping
    /// of its joint impedance controller; the default (2·√K·0.5 kg·m²: critical for half a
    /// kg·m² of link inertia) is an estimate that only `model_damped` feedback reads.
    #[serde(default)]
    pub damping: Option<Vec<f64>>,
    /// Collision thresholds on the joint torques, N·m (lower: contact is reported, upper:
    /// a reflex stops the arm); default 20 and 40 on every joint.
    #[serde(default = "default_torque_thresholds")]
    pub collision_torque: [f64; 2],
    /// Collision thresholds on the Cartesian force, N and N·m; default 20 and 40.
    #[serde(default = "default_torque_thresholds")]
    pub collision_force: [f64; 2],
    /// State says LINK_DEGRADED when the robot's control_command_success_rate (the share
    /// of the last 100 set points that arrived in time) falls below this (default 0.9).
    #[serde(default = "default_link_degraded_below")]
    pub link_degraded_below: f64,
    /// The rules' bound on the energy ½ (q_v − q)ᵀ K (q_v − q) of the joint impedance
    /// controller's spring, J (strata-hardware's `SpringEnergyBound`; the same key as
    /// lwr-sim's). A set point beyond it is pulled towards q; none by default.
    #[serde(default)]
    pub max_spring_energy_j: Option<f64>,
}

fn default_kind() -> String {
    "franka".into()
}
fn default_tool_link() -> String {
    "link8".into()
}
fn default_rate_hz() -> f64 {
    500.0
}
fn default_watchdog() -> u32 {
    strata_hardware::DEFAULT_WATCHDOG
}
fn default_max_step() -> f64 {
    0.25
}
fn default_max_lag() -> u64 {
    strata_hardware::DEFAULT_MAX_LAG
}
fn default_max_qdot_v() -> PerJoint {
    PerJoint::All(1.0)
}
fn default_max_qddot_v() -> PerJoint {
    PerJoint::All(5.0)
}
fn default_margin() -> f64 {
    0.9
}
fn default_stiffness() -> Vec<f64> {
    vec![3000.0, 3000.0, 3000.0, 2500.0, 2500.0, 2000.0, 2000.0]
}
fn default_torque_thresholds() -> [f64; 2] {
    [20.0, 40.0]
}
fn default_link_degraded_below() -> f64 {
    0.9
}

impl Default for FrankaConfig {
    fn default() -> Self {
        toml::from_str("").expect("every key has a default")
    }
}

/// A Franka arm has seven joints.
pub const DOF: usize = 7;

impl FrankaConfig {
    /// Reads a config file; errors name the file, the line and the key.
    pub fn load(path: &Path) -> Result<Self, Exit> {
        let text = std::fs::read_to_string(path).map_err(|e| Exit::Input(format!("{}: {e}", path.display())))?;
        Self::parse(&text).map_err(|e| Exit::Input(format!("{}{e}", path.display())))
    }

    /// Parses config text; the error names the line and the key (not the file).
    pub fn parse(text: &str) -> Result<Self, ConfigError> {
        toml::from_str::<FrankaConfig>(text).map_err(|e| toml_error(text, &e))
    }

    /// What the adapter refuses in this config before it connects to a robot; the key is
    /// the config's own. `strata franka` and the launcher's deploy check both call it.
    pub fn check(&self) -> Result<(), Problem> {
        if self.kind != "franka" {
            return Err(Problem::new("kind", format!("\"{}\": this is the Franka adapter's config (kind = \"franka\")", self.kind)));
        }
        if let Some(sim) = self.simulator.as_deref().filter(|s| *s != "franka-sim") {
            return Err(Problem::new("simulator", format!("\"{sim}\": the only simulator strata run can start is \"franka-sim\"")));
        }
        if let (Some(_), Some(ip)) = (&self.simulator, &self.robot_ip) {
            return Err(Problem::new("robot_ip", format!("\"{ip}\" beside simulator = \"franka-sim\": give one of them")));
        }
        if !(self.margin > 0.0 && self.margin <= 1.0) {
            return Err(Problem::new("margin", format!("{} must be in (0, 1]", self.margin)));
        }
        if self.tool_link.trim().is_empty() {
            return Err(Problem::new("tool_link", "must name a link of the robot's URDF"));
        }
        if !(self.rate_hz > 0.0 && self.rate_hz <= 1000.0) || (1000.0 / self.rate_hz).fract().abs() > 1e-9 {
            return Err(Problem::new(
                "rate_hz",
                format!("{}: the robot's 1 kHz cycle must be a whole multiple of the tick (1000, 500, 250, … Hz)", self.rate_hz),
            ));
        }
        if !(self.max_step_rad > 0.0 && self.max_step_rad.is_finite()) {
            return Err(Problem::new("max_step_rad", format!("must be a positive number of rad, got {}", self.max_step_rad)));
        }
        for (key, bound, cap) in
            [("max_qdot_v", &self.max_qdot_v, &crate::limits::PANDA_MAX_VELOCITY), ("max_qddot_v", &self.max_qddot_v, &crate::limits::PANDA_MAX_ACCELERATION)]
        {
            let values = bound.per_joint(DOF).ok_or_else(|| Problem::new(key, format!("needs 1 or {DOF} values")))?;
            for (j, v) in values.iter().enumerate() {
                let cap = if key == "max_qddot_v" { cap[j].min(crate::limits::FR3_MAX_ACCELERATION) } else { cap[j] };
                if !(v.is_finite() && *v > 0.0 && *v <= self.margin * cap) {
                    return Err(Problem::new(
                        key,
                        format!("joint {}: {v} must be positive and at most margin × Franka's bound = {:.3}", j + 1, self.margin * cap),
                    ));
                }
            }
        }
        if self.stiffness.len() != DOF || self.stiffness.iter().any(|k| !(k.is_finite() && *k > 0.0)) {
            return Err(Problem::new("stiffness", format!("needs {DOF} positive values, got {:?}", self.stiffness)));
        }
        if let Some(d) = &self.damping {
            if d.len() != DOF || d.iter().any(|d| !(d.is_finite() && *d >= 0.0)) {
                return Err(Problem::new("damping", format!("needs {DOF} values ≥ 0, got {d:?}")));
            }
        }
        for (key, [lower, upper]) in [("collision_torque", self.collision_torque), ("collision_force", self.collision_force)] {
            if !(lower > 0.0 && lower <= upper && upper.is_finite()) {
                return Err(Problem::new(key, format!("[{lower}, {upper}]: needs 0 < lower ≤ upper")));
            }
        }
        if !(0.0..=1.0).contains(&self.link_degraded_below) {
            return Err(Problem::new("link_degraded_below", format!("{} must be a share in [0, 1]", self.link_degraded_below)));
        }
        if let Some(e) = self.max_spring_energy_j {
            strata_hardware::check_max_spring_energy(e).map_err(|reason| Problem::new("max_spring_energy_j", reason))?;
        }
        Ok(())
    }

    /// The rules' bound on the spring's energy (`max_spring_energy_j` with `stiffness`), if
    /// the config sets one.
    pub fn energy_bound(&self) -> Result<Option<strata_hardware::SpringEnergyBound>, Problem> {
        self.max_spring_energy_j
            .map(|e| strata_hardware::SpringEnergyBound::new(self.stiffness.clone(), e).map_err(|reason| Problem::new("max_spring_energy_j", reason)))
            .transpose()
    }

    /// [`FrankaConfig::check`] for the config read from `path`; the error names the file,
    /// the key's line and the key.
    pub fn check_file(&self, path: Option<&Path>) -> Result<(), Exit> {
        self.check().map_err(|p| match path {
            Some(path) => {
                let text = std::fs::read_to_string(path).unwrap_or_default();
                Exit::Input(p.in_file(&path.display().to_string(), &text).to_string())
            }
            None => Exit::Input(format!("default config: {p}")),
        })
    }

    /// The damping served in the Model (see [`FrankaConfig::damping`]).
    pub fn damping(&self) -> Vec<f64> {
        self.damping
            .clone()
            .unwrap_or_else(|| self.stiffness.iter().map(|k| 2.0 * (k * 0.5).sqrt()).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_defaults_pass_the_check() {
        FrankaConfig::default().check().unwrap();
        assert_eq!(FrankaConfig::default().damping().len(), DOF);
    }

    #[test]
    fn every_refused_value_names_its_key() {
        let key = |text: &str| FrankaConfig::parse(text).unwrap().check().unwrap_err().key;
        assert_eq!(key("kind = \"lwr\""), "kind");
        assert_eq!(key("simulator = \"gazebo\""), "simulator");
        assert_eq!(key("rate_hz = 300"), "rate_hz");
        assert_eq!(key("rate_hz = 2000"), "rate_hz");
        assert_eq!(key("max_step_rad = 0"), "max_step_rad");
        assert_eq!(key("max_qdot_v = 2.5"), "max_qdot_v", "beyond 0.9 × 2.175");
        assert_eq!(key("max_qddot_v = [1, 2, 3]"), "max_qddot_v");
        assert_eq!(key("margin = 1.5"), "margin");
        assert_eq!(key("margin = 0"), "margin", "checked before the bounds that use it");
        assert_eq!(key("simulator = \"franka-sim\"\nrobot_ip = \"10.0.0.2\""), "robot_ip");
        assert_eq!(key("stiffness = [1, 2]"), "stiffness");
        assert_eq!(key("damping = [1, 2, 3, 4, 5, 6, -7]"), "damping");
        assert_eq!(key("collision_torque = [40, 20]"), "collision_torque");
        assert_eq!(key("link_degraded_below = 2"), "link_degraded_below");
        assert_eq!(key("max_spring_energy_j = 0"), "max_spring_energy_j");
        assert_eq!(key("max_spring_energy_j = -1.0"), "max_spring_energy_j");
        assert_eq!(key("max_spring_energy_j = inf"), "max_spring_energy_j");
        let e = FrankaConfig::parse("watchdog = -1\n").unwrap_err();
        assert_eq!(e.to_string(), ":1: watchdog: expected a whole number ≥ 0, found -1");
        let e = FrankaConfig::parse("\nq0 = [0.0]\n").unwrap_err();
        assert_eq!(e.line, Some(2), "{e}");
    }

    /// `max_spring_energy_j` gives the rules a bound over the config's own stiffness; none
    /// without the key.
    #[test]
    fn the_energy_bound_uses_the_configured_stiffness() {
        assert_eq!(FrankaConfig::default().energy_bound().unwrap(), None);
        let c = FrankaConfig::parse("max_spring_energy_j = 0.8\nstiffness = [600, 600, 600, 600, 250, 150, 50]").unwrap();
        c.check().unwrap();
        let b = c.energy_bound().unwrap().expect("a bound");
        assert_eq!((b.max_energy_j, b.stiffness), (0.8, vec![600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0]));
    }

    #[test]
    fn the_shipped_franka_configs_pass_the_check() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy/hardware");
        let mut seen = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.file_name().is_some_and(|n| n.to_string_lossy().starts_with("franka")) {
                FrankaConfig::load(&path).unwrap().check_file(Some(&path)).unwrap();
                seen += 1;
            }
        }
        assert!(seen > 0, "deploy/hardware/franka*.toml");
    }
}
