//! The hardware's config file (`strata lwr-sim --config`, a deploy file's `[hardware]`):
//! the robot, the start pose, the rules' bounds, the controller and the scene, and
//! [`NodeConfig::check`], what the hardware refuses in it before it starts, the one check
//! both the node and the launcher run.

use crate::SimConfig;
use serde::Deserialize;
use std::path::{Path, PathBuf};
use strata_core::RobotModel;
pub use strata_runtime::config_values::PerJoint;
use strata_runtime::config_values::{count, toml_error};
use strata_runtime::{ConfigError, Exit, Problem};

/// The node's config file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NodeConfig {
    /// The robot's URDF file; a relative path is taken from the directory of the config
    /// file (the deploy file's, under `strata run`). Default: the LWR-IV Strata ships
    /// (deploy/robots/kuka_lwr4.urdf, embedded in the binary).
    #[serde(default)]
    pub urdf: Option<PathBuf>,
    /// The tool link of that URDF, whose pose, Jacobian and wrench State reports (default:
    /// the URDF's deepest link).
    #[serde(default)]
    pub tool_link: Option<String>,
    /// Initial joint positions, rad (default: the scene's suggested start).
    #[serde(default)]
    pub q0: Option<Vec<f64>>,
    /// Ticks without a valid command that are tolerated; one more and the node holds its q_v
    /// (default 5: 10 ms at 500 Hz).
    #[serde(default = "default_watchdog", deserialize_with = "count")]
    pub watchdog: u32,
    /// Largest accepted |q_v(k+1) − q_v(k)| per joint, rad: a larger step is refused.
    #[serde(default = "default_max_step")]
    pub max_step_rad: f64,
    /// Realtime: a Command is applied only if it answers the newest State or one at most
    /// this many ticks older (default 2).
    #[serde(default = "default_max_lag", deserialize_with = "count")]
    pub max_lag: u64,
    /// Bound on the set point's velocity |q̇_v| per joint, rad/s: one number for every
    /// joint or one per joint (default: the URDF's joint velocity limits, for the LWR-IV
    /// its published axis speeds). A faster set point is limited to it and flagged
    /// SETPOINT_LIMITED.
    #[serde(default)]
    pub max_qdot_v: Option<PerJoint>,
    /// Bound on the set point's acceleration |q̈_v| per joint, rad/s²: one number or one per
    /// joint (default 100).
    #[serde(default = "default_max_qddot_v")]
    pub max_qddot_v: PerJoint,
    /// Bound on the energy E = ½ (q_v − q)ᵀ K (q_v − q) stored in the controller's spring,
    /// J (K = `[controller] stiffness`): a set point with more is pulled towards q along
    /// (q_v − q) until E = this, and flagged ENERGY_LIMITED and SETPOINT_LIMITED
    /// (strata-hardware's `SpringEnergyBound`). Default: none.
    #[serde(default)]
    pub max_spring_energy_j: Option<f64>,
    /// The built-in controller and the plant ([`SimConfig`]; its scene comes from
    /// `[scene]`).
    #[serde(default)]
    pub controller: SimConfig,
    /// The scene (`kind = "free_space"` etc.).
    #[serde(default)]
    pub scene: crate::SceneConfig,
}

fn default_watchdog() -> u32 {
    strata_hardware::DEFAULT_WATCHDOG
}
fn default_max_step() -> f64 {
    0.02
}
fn default_max_lag() -> u64 {
    strata_hardware::DEFAULT_MAX_LAG
}
fn default_max_qddot_v() -> PerJoint {
    PerJoint::All(100.0)
}

impl Default for NodeConfig {
    fn default() -> Self {
        NodeConfig {
            urdf: None,
            tool_link: None,
            q0: None,
            watchdog: default_watchdog(),
            max_step_rad: default_max_step(),
            max_lag: default_max_lag(),
            max_qdot_v: None,
            max_qddot_v: default_max_qddot_v(),
            max_spring_energy_j: None,
            controller: SimConfig::default(),
            scene: crate::SceneConfig::default(),
        }
    }
}

impl NodeConfig {
    /// Reads a config file; errors name the file, the line and the key.
    pub fn load(path: &Path) -> Result<Self, Exit> {
        let text = std::fs::read_to_string(path).map_err(|e| Exit::Input(format!("{}: {e}", path.display())))?;
        Self::parse(&text).map_err(|e| Exit::Input(format!("{}{e}", path.display())))
    }

    /// Parses config text. The error names no file (its `file` is empty: it shows as
    /// `:LINE: key: message`, to be prefixed with the file's name), and the line and the
    /// key where toml gives a place.
    pub fn parse(text: &str) -> Result<Self, ConfigError> {
        toml::from_str::<NodeConfig>(text).map_err(|e| toml_error(text, &e))
    }

    /// What the hardware refuses in this config for the robot `model` (built from
    /// [`NodeConfig::robot`]) before it starts: everything the simulator refuses
    /// ([`SimConfig::check`], the scene's checks, the start configuration), q0 outside the
    /// URDF's position limits (the rules would refuse every Command near it), and the
    /// bounds of the rules. `strata lwr-sim` and the launcher's deploy check both call it.
    /// The key is the config's own (`controller.stiffness`, `scene.mass_kg`, `q0`).
    pub fn check(&self, model: &RobotModel) -> Result<(), Problem> {
        let n = model.dof();
        let sim = self.sim_config()?;
        sim.check(n).map_err(|p| if p.key.starts_with("scene") { p } else { p.under("controller") })?;
        crate::check_joints(model)?;
        let q0 = self.start(n)?;
        crate::check_q0(&q0, n)?;
        for (j, (q, l)) in q0.iter().zip(model.limits()).enumerate() {
            if *q < l.lower || *q > l.upper {
                let name = &model.joints[j].name;
                return Err(Problem::new(
                    "q0",
                    format!("entry {j}: {q} is outside the limits [{}, {}] of joint {name} (the hardware would refuse every Command)", l.lower, l.upper),
                ));
            }
        }
        if !(self.max_step_rad > 0.0) {
            return Err(Problem::new("max_step_rad", format!("must be a positive number of rad, got {}", self.max_step_rad)));
        }
        for (key, bound) in [("max_qdot_v", self.max_qdot_v.as_ref()), ("max_qddot_v", Some(&self.max_qddot_v))] {
            let Some(bound) = bound else { continue };
            let values = bound
                .per_joint(n)
                .ok_or_else(|| Problem::new(key, format!("needs 1 or {n} values (the robot's joints)")))?;
            if let Some((j, v)) = values.iter().enumerate().find(|(_, v)| !(v.is_finite() && **v > 0.0)) {
                let which = if matches!(bound, PerJoint::All(_)) { String::new() } else { format!("entry {j}: ") };
                return Err(Problem::new(key, format!("{which}{v} is not a positive finite bound")));
            }
        }
        if let Some(e) = self.max_spring_energy_j {
            strata_hardware::check_max_spring_energy(e).map_err(|reason| Problem::new("max_spring_energy_j", reason))?;
        }
        let mount = sim.base_pose.isometry();
        let tool = mount * strata_core::kinematics::pose(model, &q0, model.tip);
        sim.scene.check_start(&mount, &tool).map_err(|p| p.under("scene"))
    }

    /// [`NodeConfig::check`] for the config read from `path` (`None`: the defaults); the
    /// error names the file, the key's line and the key.
    pub fn check_file(&self, model: &RobotModel, path: Option<&Path>) -> Result<(), Exit> {
        self.check(model).map_err(|p| match path {
            Some(path) => {
                let text = std::fs::read_to_string(path).unwrap_or_default();
                Exit::Input(p.in_file(&path.display().to_string(), &text).to_string())
            }
            None => Exit::Input(format!("default config: {p}")),
        })
    }

    /// The start configuration: `q0`, or the scene's suggested start for a robot of `n`
    /// joints.
    pub fn start(&self, n: usize) -> Result<Vec<f64>, Problem> {
        match &self.q0 {
            Some(q0) => Ok(q0.clone()),
            None if n == crate::LWR_DOF => Ok(self.scene.suggested_q0().to_vec()),
            None => Err(Problem::new("q0", format!("missing: the scene's suggested start is for 7 joints, the robot has {n}"))),
        }
    }

    /// The robot this hardware is: its URDF text (read from `urdf`, relative to `dir`, or
    /// the bundled LWR-IV) and its tool link. The error names the file.
    pub fn robot(&self, dir: &Path) -> Result<RobotDescription, String> {
        match &self.urdf {
            None => Ok(RobotDescription {
                urdf: strata_robots::KUKA_LWR4_URDF.to_owned(),
                source: strata_robots::KUKA_LWR4_FILE.to_owned(),
                tool_link: self.tool_link.clone(),
            }),
            Some(file) => {
                let path = if file.is_absolute() { file.clone() } else { dir.join(file) };
                let urdf = std::fs::read_to_string(&path).map_err(|e| format!("urdf {}: {e}", path.display()))?;
                Ok(RobotDescription { urdf, source: path.display().to_string(), tool_link: self.tool_link.clone() })
            }
        }
    }

    /// The rules' bound on the spring's energy (`max_spring_energy_j` with the
    /// controller's stiffness), if one is set; the error names the key.
    pub fn energy_bound(&self) -> Result<Option<strata_hardware::SpringEnergyBound>, Problem> {
        self.max_spring_energy_j
            .map(|e| {
                strata_hardware::SpringEnergyBound::new(self.controller.stiffness.clone(), e).map_err(|reason| Problem::new("max_spring_energy_j", reason))
            })
            .transpose()
    }

    /// The simulator configuration: `[controller]` with `[scene]` as its scene. Parsing
    /// already checked every field's type with its line; `[controller]` must not hold a
    /// scene.
    pub fn sim_config(&self) -> Result<SimConfig, Problem> {
        if self.controller.scene != crate::SceneConfig::default() {
            return Err(Problem::new("controller.scene", "the scene goes in its own [scene] table"));
        }
        let mut config = self.controller.clone();
        config.scene = self.scene.clone();
        Ok(config)
    }
}

/// A robot as the hardware's config names it (see [`NodeConfig::robot`]).
#[derive(Debug, Clone, PartialEq)]
pub struct RobotDescription {
    /// The URDF text.
    pub urdf: String,
    /// Where it came from (a path, or the bundled file's name), for messages.
    pub source: String,
    /// The tool link; `None` = the URDF's deepest link.
    pub tool_link: Option<String>,
}

impl RobotDescription {
    /// The kinematic model of the chain from the URDF's root to the tool link.
    pub fn model(&self) -> Result<RobotModel, String> {
        RobotModel::from_urdf_str(&self.urdf, None, self.tool_link.as_deref()).map_err(|e| match (&e, &self.tool_link) {
            (strata_core::model::ModelError::UnknownLink(l), Some(tool)) if l == tool => format!("tool_link = \"{tool}\": {}: {e}", self.source),
            _ => format!("{}: {e}", self.source),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lwr() -> RobotModel {
        NodeConfig::default().robot(Path::new("")).unwrap().model().unwrap()
    }

    #[test]
    fn the_defaults_pass_the_check() {
        NodeConfig::default().check(&lwr()).unwrap();
    }

    /// Parse errors name the key they point at; the check names the config's own key.
    #[test]
    fn errors_name_the_key() {
        let e = NodeConfig::parse("q0 = [0.0, 0.1, 0.0, 1.0, 0.0, 0.2, 0.0]\n[controller]\nrate_hz = \"fast\"\n").unwrap_err();
        assert_eq!((e.line, e.key.as_str()), (Some(3), "controller.rate_hz"), "{e}");
        assert_eq!(e.to_string(), format!(":3: controller.rate_hz: {}", e.message));
        let e = NodeConfig::parse("watchdog = -1\n").unwrap_err();
        assert_eq!(e.to_string(), ":1: watchdog: expected a whole number ≥ 0, found -1");
        let check = |text: &str| NodeConfig::parse(text).unwrap().check(&lwr()).unwrap_err();
        let p = check("q0 = [0.0, 0.1, 0.0, 1.0, 0.0, 0.2, -3.0]\n");
        assert_eq!(p.key, "q0");
        assert!(p.reason.starts_with("entry 6: -3 is outside the limits"), "{p}");
        assert_eq!(check("[controller]\nstiffness = [1.0]\n").key, "controller.stiffness");
        assert_eq!(check("[scene]\nkind = \"table\"\nthickness = 0\n").key, "scene.thickness");
        assert_eq!(check("[controller.scene]\nkind = \"table\"\n").key, "controller.scene");
    }

    /// The spring-energy bound: off by default, a positive finite number of J, refused
    /// otherwise with the key and the value.
    #[test]
    fn the_spring_energy_bound_is_checked_and_takes_the_controllers_stiffness() {
        assert_eq!(NodeConfig::default().energy_bound().unwrap(), None);
        let check = |text: &str| NodeConfig::parse(text).unwrap().check(&lwr());
        for bad in ["-1.0", "0.0", "nan", "inf"] {
            let p = check(&format!("max_spring_energy_j = {bad}\n")).unwrap_err();
            assert_eq!(p.key, "max_spring_energy_j", "{bad}: {p}");
            let shown = bad.parse::<f64>().unwrap().to_string();
            assert!(p.reason.contains(&shown), "{bad}: the value is named: {p}");
        }
        let e = NodeConfig::parse("max_spring_energy_j = \"a lot\"\n").unwrap_err();
        assert_eq!(e.key, "max_spring_energy_j", "{e}");
        let config = NodeConfig::parse("max_spring_energy_j = 0.5\n[controller]\nstiffness = [100, 200, 300, 400, 500, 600, 700]\n").unwrap();
        config.check(&lwr()).unwrap();
        let bound = config.energy_bound().unwrap().unwrap();
        assert_eq!((bound.max_energy_j, bound.stiffness), (0.5, vec![100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0]));
    }

    /// deploy/scripts/ start the hardware with these.
    #[test]
    fn the_shipped_hardware_configs_pass_the_check() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy/hardware");
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            // The Franka adapter's configs are strata-franka's to check.
            if path.file_name().is_some_and(|n| n.to_string_lossy().starts_with("franka")) {
                continue;
            }
            let config = NodeConfig::load(&path).unwrap();
            let model = config.robot(&dir).unwrap().model().unwrap();
            config.check_file(&model, Some(&path)).unwrap();
        }
    }

    /// A robot of other than 7 joints needs its own q0: the scenes' suggested starts are
    /// the LWR-IV's.
    #[test]
    fn another_robot_needs_its_own_q0() {
        let urdf = strata_robots::KUKA_LWR4_URDF;
        let six = RobotDescription { urdf: urdf.into(), source: "lwr".into(), tool_link: Some("lwr_link_6".into()) }
            .model()
            .unwrap();
        assert_eq!(six.dof(), 6);
        let p = NodeConfig::default().check(&six).unwrap_err();
        assert_eq!(p.key, "controller.stiffness", "the default K is for 7 joints: {p}");
        let controller = SimConfig { stiffness: vec![400.0; 6], damping_ratio: vec![0.7; 6], armature: vec![0.1; 6], ..SimConfig::default() };
        let six_joint = NodeConfig { controller, ..NodeConfig::default() };
        let p = six_joint.check(&six).unwrap_err();
        assert_eq!(p.key, "q0");
        assert!(p.reason.contains("the robot has 6"), "{p}");
        NodeConfig { q0: Some(vec![0.0; 6]), ..six_joint }.check(&six).unwrap();
    }
}
