//! The deploy file: one scenario with everything in it.
//!
//! ```toml
//! name = "surface_tracking"
//! robot = "lwr"                  # optional; the {robot} of every key expression
//! duration_s = 20.0
//! settle_s = 2.0                 # metrics on contact force start here (simulated s)
//!
//! [hardware]                     # exactly a `strata lwr-sim --config` file
//! urdf = "robots/my_arm.urdf"    # optional, relative to this file; default the bundled LWR-IV
//! q0 = [..]
//! [hardware.controller]
//! [hardware.scene]
//!
//! [combiner]                     # optional; the combiner's own defaults otherwise
//! method = "eq26"
//! max_age = 2
//! blend_s = 0.3
//! limits = "lock"                # or "smooth" (with limit_band_rad = 0.1): joint limits
//! # max_stall, damping, status_hz, limit_band_rad, max_spring_energy_j: as
//! # `strata combiner --max-stall` etc.
//!
//! [estimator]                    # optional; exactly a `strata estimator --config` file
//! id = "door"
//!
//! [ros2]                         # optional; the ROS 2 face (`strata ros2`, docs/ROS2.md)
//! domain_id = 0                  # and node = "strata", namespace = "/", rate_hz = 100
//!
//! [[task]]                       # exactly a `strata task --config` file each
//! id = ".."
//! [task.subspace]
//! [task.desired]
//! ```
//!
//! The `[hardware]`, `[estimator]` and every `[[task]]` section are cut out of the text
//! with their line numbers kept (other lines blanked) and checked by the component's own
//! parser and checks — the hardware's [`NodeConfig::check`], the combiner's
//! [`check_settings`], a task's resolution against the robot — so that nothing starts
//! with a value one of them would refuse, and every error is one line
//! `file:line: key: message` with the key dotted from the deploy file's root
//! (`hardware.controller.stiffness`, `task.circle.gain`; a task without an id is
//! `task[i]`, 0-based). A task that takes σ_d `from_constraint` must name the set's
//! estimator.
//!
//! The robot is the hardware's: `[hardware] urdf` and `tool_link`
//! ([`strata_lwr_sim::node::NodeConfig::robot`]); its model is built once here and every
//! task is resolved against it, so that dimension and frame errors show before anything
//! starts. A relative `urdf` is written into the cut-out hardware config as an absolute
//! path (that config lives in another directory); nothing else of the text changes.

use serde::Deserialize;
use std::path::Path;
use std::sync::Arc;
use strata_combiner::node::{check_settings, DEFAULT_BLEND_S, DEFAULT_DAMPING, DEFAULT_MAX_AGE, DEFAULT_STATUS_HZ};
use strata_core::RobotModel;
use strata_lwr_sim::node::{NodeConfig, RobotDescription};
use strata_runtime::{key_line, ConfigError, Problem};
use strata_task::RawConfig;
use toml::{Spanned, Value};

/// A checked deploy file.
#[derive(Debug, Clone)]
pub struct Deploy {
    pub name: String,
    /// The robot name (`robot`, default `lwr`): the {robot} of every key expression.
    pub robot_name: String,
    /// The hardware's robot: URDF text, where it came from, tool link.
    pub robot: RobotDescription,
    /// The kinematic model of `robot`, built once for every collector.
    pub model: Arc<RobotModel>,
    pub duration_s: f64,
    pub settle_s: f64,
    /// The `[hardware]` section as a `strata lwr-sim --config` file.
    pub hardware_text: String,
    pub method: String,
    pub max_age: u64,
    pub blend_s: f64,
    /// `max_stall`, `damping`, `status_hz` of `[combiner]`, when the file gives them (the
    /// combiner's defaults otherwise).
    pub max_stall: Option<u64>,
    pub damping: Option<f64>,
    pub status_hz: Option<f64>,
    /// `limits` and `limit_band_rad` of `[combiner]`, when the file gives them (the
    /// combiner's default "lock" otherwise).
    pub limits: Option<String>,
    pub limit_band_rad: Option<f64>,
    /// `max_spring_energy_j` of `[combiner]` (J): the combiner's bound on the spring's
    /// energy, which keeps level 1's share (none when the file gives none).
    pub max_spring_energy_j: Option<f64>,
    pub tasks: Vec<DeployTask>,
    /// σ_d along base x of the first wrench task acting on x (N), if any.
    pub force_target_n: Option<f64>,
    /// The scene is not free space.
    pub contact_scene: bool,
    /// Which hardware `[hardware]` configures.
    pub hardware: Hardware,
    /// The `[estimator]` section: (its id, the section as a `strata estimator --config`
    /// file).
    pub estimator: Option<(String, String)>,
    /// `[security]`: the secure profile, and the ids that may join later.
    pub security: crate::placement::Security,
    /// `[hosts]` and `[placement]`: where each component runs, for a set across hosts.
    pub placement: Option<crate::placement::Placement>,
    /// `[ros2]` (or `strata run --ros2`): the ROS 2 face.
    pub ros2: Option<Ros2Face>,
}

/// The `[ros2]` section: how `strata ros2` shows the set to ROS 2 (its options of the same
/// names).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Ros2Face {
    pub domain_id: u32,
    pub node: String,
    pub namespace: String,
    pub rate_hz: f64,
}

impl Default for Ros2Face {
    fn default() -> Self {
        Ros2Face { domain_id: 0, node: "strata".into(), namespace: "/".into(), rate_hz: 100.0 }
    }
}

impl Ros2Face {
    /// What `strata ros2` would refuse, as `ros2.<key>: reason`.
    pub fn check(&self) -> Result<(), Problem> {
        if self.domain_id > strata_ros2::node::MAX_DOMAIN_ID {
            return Err(Problem::new("ros2.domain_id", format!("{}: ROS 2 domain ids are 0–{}", self.domain_id, strata_ros2::node::MAX_DOMAIN_ID)));
        }
        strata_ros2::node::check_name("node", &self.node, false).map_err(|e| Problem::new("ros2.node", e))?;
        strata_ros2::node::check_name("namespace", &self.namespace, true).map_err(|e| Problem::new("ros2.namespace", e))?;
        strata_ros2::node::check_rate(self.rate_hz).map_err(|e| Problem::new("ros2.rate_hz", e))
    }

    /// The options of `strata ros2`.
    pub fn args(&self) -> Vec<String> {
        vec![
            "--domain-id".into(),
            self.domain_id.to_string(),
            "--node".into(),
            self.node.clone(),
            "--namespace".into(),
            self.namespace.clone(),
            "--rate-hz".into(),
            format!("{:?}", self.rate_hz),
        ]
    }
}

/// The hardware of a set.
#[derive(Debug, Clone)]
pub enum Hardware {
    /// The simulated LWR-IV (`strata lwr-sim`; `[hardware]` is its config file).
    LwrSim,
    /// A Franka arm or franka-sim (`strata franka`; `[hardware] kind = "franka"`).
    Franka(Box<strata_franka::config::FrankaConfig>),
}

/// `[hardware]` of a Franka set (`padded`: the section cut out with its lines kept),
/// parsed and checked by the adapter's own code; errors name the deploy file's line and
/// the dotted key.
fn franka_config(file: &str, text: &str, padded: &str) -> Result<strata_franka::config::FrankaConfig, String> {
    let config = strata_franka::config::FrankaConfig::parse(padded).map_err(|e| in_section(e, file, "hardware", key_line(text, "hardware")))?;
    config.check().map_err(|p| p.under("hardware").in_file(file, text).to_string())?;
    Ok(config)
}

/// [`franka_config`] of a deploy text, `None` when its hardware is not a Franka arm:
/// what `strata run` checks before it starts franka-sim or asks a robot for its URDF.
pub fn franka_hardware(file: &str, text: &str) -> Result<Option<strata_franka::config::FrankaConfig>, String> {
    let (hw, _, _) = sections(text);
    let Some((padded, _)) = hw else { return Ok(None) };
    let kind = toml::from_str::<toml::Table>(text)
        .ok()
        .and_then(|t| t.get("hardware")?.get("kind")?.as_str().map(str::to_owned));
    match kind.as_deref() {
        Some("franka") => franka_config(file, text, &padded).map(Some),
        _ => Ok(None),
    }
}

/// One `[[task]]`.
#[derive(Debug, Clone)]
pub struct DeployTask {
    pub id: String,
    pub priority: u32,
    /// The section as a `strata task --config` file.
    pub text: String,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawDeploy {
    name: Spanned<String>,
    #[serde(default)]
    robot: Option<Spanned<String>>,
    duration_s: Spanned<f64>,
    #[serde(default)]
    settle_s: Option<Spanned<f64>>,
    #[serde(default)]
    #[allow(dead_code)]
    description: Option<String>,
    #[allow(dead_code)]
    hardware: toml::Table,
    #[serde(default)]
    combiner: Option<RawCombiner>,
    #[serde(default)]
    task: Vec<toml::Table>,
    #[serde(default)]
    #[allow(dead_code)]
    estimator: Option<toml::Table>,
    // Read by crate::placement.
    #[serde(default)]
    #[allow(dead_code)]
    security: Option<toml::Table>,
    #[serde(default)]
    #[allow(dead_code)]
    hosts: Option<toml::Table>,
    #[serde(default)]
    #[allow(dead_code)]
    placement: Option<toml::Table>,
    #[serde(default)]
    ros2: Option<Ros2Face>,
}

#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct RawCombiner {
    #[serde(default)]
    method: Option<String>,
    #[serde(default)]
    max_age: Option<i64>,
    #[serde(default)]
    max_stall: Option<i64>,
    #[serde(default)]
    blend_s: Option<f64>,
    #[serde(default)]
    damping: Option<f64>,
    #[serde(default)]
    status_hz: Option<f64>,
    #[serde(default)]
    limits: Option<String>,
    #[serde(default)]
    limit_band_rad: Option<f64>,
    #[serde(default)]
    max_spring_energy_j: Option<f64>,
}

use strata_runtime::line_of;

/// An error of a section's own parser (its keys relative to the section) as one of the
/// deploy file `file`: the key under `prefix`, the line of the section's header where the
/// parser gives none.
fn in_section(e: ConfigError, file: &str, prefix: &str, header: Option<usize>) -> String {
    let key = if e.key.is_empty() { prefix.to_owned() } else { format!("{prefix}.{}", e.key) };
    ConfigError { file: file.to_owned(), line: e.line.or(header), key, message: e.message }.to_string()
}

mod sections;
use sections::sections;

/// The robot name when a deploy file gives none.
pub const DEFAULT_ROBOT: &str = "lwr";

/// The line number (1-based) of `key = ..` before the first table header of a cut-out
/// section (its own header is blank there, its sub-tables are `[scene]` …).
fn root_key_line(text: &str, key: &str) -> Option<usize> {
    for (i, l) in text.lines().enumerate() {
        let t = l.trim_start();
        if t.starts_with('[') {
            return None;
        }
        if !t.starts_with('#') && t.split_once('=').is_some_and(|(k, _)| k.trim() == key) {
            return Some(i + 1);
        }
    }
    None
}

/// `text` (a stand-alone section) with its root `urdf = ..` line replaced by
/// `urdf = "<absolute>"`; every other line byte for byte as it was, the line count too.
fn with_absolute_urdf(text: &str, absolute: &Path) -> Option<String> {
    let line = root_key_line(text, "urdf")?;
    let value = toml::Value::String(absolute.display().to_string()).to_string();
    let mut out = String::with_capacity(text.len() + value.len());
    for (i, l) in text.split_inclusive('\n').enumerate() {
        if i + 1 == line {
            out.push_str(&format!("urdf = {value}"));
            if l.ends_with('\n') {
                out.push('\n');
            }
        } else {
            out.push_str(l);
        }
    }
    Some(out)
}

/// σ_d along base x of a wrench task whose subspace contains x.
fn force_target(t: &toml::Table) -> Option<f64> {
    if t.get("type")?.as_str()? != "wrench" {
        return None;
    }
    let num = |v: &Value| v.as_float().or_else(|| v.as_integer().map(|i| i as f64));
    let axes: Vec<i64> = match t.get("subspace").and_then(|s| s.get("axes")) {
        Some(Value::Array(a)) => a.iter().filter_map(|v| v.as_integer()).collect(),
        Some(_) => return None,
        None if t.get("subspace").and_then(|s| s.get("basis")).is_some() => return None,
        None => (0..6).collect(),
    };
    let pos = axes.iter().position(|&a| a == 0)?;
    let desired = t.get("desired")?;
    let in_subspace = desired.get("in").and_then(|v| v.as_str()) == Some("subspace");
    match desired.get("base")? {
        Value::Array(a) => num(a.get(if in_subspace { pos } else { 0 })?),
        v => num(v),
    }
}

impl Deploy {
    /// Reads and checks `path`; the error is one line: `file:line: key: message`.
    pub fn load(path: &Path) -> Result<Deploy, String> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| format!("{file}: {e}"))?;
        Self::parse(&file, &text)
    }

    pub fn parse(file: &str, text: &str) -> Result<Deploy, String> {
        Self::parse_with(file, text, None)
    }

    /// As [`Deploy::parse`], for a Franka set with the URDF its robot serves (`strata run`
    /// asks the robot first; without it a Franka set is refused).
    pub fn parse_with(file: &str, text: &str, served_urdf: Option<&str>) -> Result<Deploy, String> {
        let at = |span: std::ops::Range<usize>, key: &str, msg: &str| format!("{file}:{}: {key}: {msg}", line_of(text, span.start));
        let raw: RawDeploy = toml::from_str(text).map_err(|e| match e.span() {
            Some(s) => format!("{file}:{}: {}", line_of(text, s.start), e.message().trim()),
            None => format!("{file}: {}", e.message().trim()),
        })?;
        let name = raw.name.get_ref().clone();
        strata_bus::keys::check_id(&name).map_err(|e| at(raw.name.span(), "name", &e))?;
        let robot_name = match &raw.robot {
            Some(r) => {
                strata_bus::keys::check_id(r.get_ref()).map_err(|e| at(r.span(), "robot", &e))?;
                r.get_ref().clone()
            }
            None => DEFAULT_ROBOT.to_owned(),
        };
        let duration_s = *raw.duration_s.get_ref();
        if !(duration_s.is_finite() && duration_s > 0.0) {
            return Err(at(raw.duration_s.span(), "duration_s", "expected a positive number of seconds"));
        }
        let settle_s = match &raw.settle_s {
            Some(s) if !(s.get_ref().is_finite() && *s.get_ref() >= 0.0) => return Err(at(s.span(), "settle_s", "expected a number of seconds ≥ 0")),
            Some(s) => *s.get_ref(),
            None => 0.0,
        };
        let c = raw.combiner.unwrap_or_default();
        let in_file = |p: Problem| p.in_file(file, text).to_string();
        let ros2 = raw.ros2;
        if let Some(r) = &ros2 {
            r.check().map_err(in_file)?;
        }
        let cycles = |key: &str, v: Option<i64>| match v {
            Some(v) if v < 0 => Err(in_file(Problem::new(format!("combiner.{key}"), format!("{v}: expected a number of cycles ≥ 0")))),
            v => Ok(v.map(|v| v as u64)),
        };
        let max_age = cycles("max_age", c.max_age)?.unwrap_or(DEFAULT_MAX_AGE);
        let max_stall = cycles("max_stall", c.max_stall)?;
        let method = c.method.unwrap_or_else(|| "eq26".into());
        let blend_s = c.blend_s.unwrap_or(DEFAULT_BLEND_S);
        check_settings(
            &method,
            blend_s,
            c.damping.unwrap_or(DEFAULT_DAMPING),
            c.status_hz.unwrap_or(DEFAULT_STATUS_HZ),
            c.limits.as_deref().unwrap_or("lock"),
            c.limit_band_rad,
        )
        .map_err(|p| in_file(p.under("combiner")))?;
        if let Some(e) = c.max_spring_energy_j {
            strata_core::energy::check_max_spring_energy(e).map_err(|r| in_file(Problem::new("combiner.max_spring_energy_j", r)))?;
        }
        let (hw, est, task_sections) = sections(text);
        let (hw_padded, mut hardware_text) = hw.ok_or_else(|| format!("{file}: hardware: missing (required)"))?;
        let (robot, model, contact_scene, hardware) = if raw.hardware.get("kind").and_then(|k| k.as_str()) == Some("franka") {
            let config = franka_config(file, text, &hw_padded)?;
            let urdf = served_urdf.ok_or_else(|| {
                format!(
                    "{file}: hardware: a Franka arm's URDF is the one the robot serves; `strata run` asks the robot (or franka-sim) for it before this check"
                )
            })?;
            let robot = RobotDescription { urdf: urdf.to_owned(), source: "the URDF the robot serves".into(), tool_link: Some(config.tool_link.clone()) };
            let model = robot.model().map_err(|e| in_file(Problem::new("hardware.tool_link", e)))?;
            if model.dof() != strata_franka::config::DOF {
                return Err(in_file(Problem::new("hardware.tool_link", format!("the robot's URDF has {} joints up to it; a Franka arm has 7", model.dof()))));
            }
            (robot, model, false, Hardware::Franka(Box::new(config)))
        } else {
            let node = NodeConfig::parse(&hw_padded).map_err(|e| in_section(e, file, "hardware", key_line(text, "hardware")))?;
            let dir = Path::new(file).parent().unwrap_or(Path::new(""));
            let urdf_at = || root_key_line(&hw_padded, "urdf").map(|l| format!("{file}:{l}")).unwrap_or_else(|| file.to_owned());
            let robot = node.robot(dir).map_err(|e| format!("{}: hardware.urdf: {e}", urdf_at()))?;
            let model = robot.model().map_err(|e| format!("{}: hardware.urdf: {e}", urdf_at()))?;
            node.check(&model).map_err(|p| in_file(p.under("hardware")))?;
            if let Some(urdf) = node.urdf.as_ref().filter(|u| u.is_relative()) {
                let absolute = std::fs::canonicalize(dir.join(urdf)).map_err(|e| format!("{}: hardware.urdf: {}: {e}", urdf_at(), urdf.display()))?;
                hardware_text = with_absolute_urdf(&hardware_text, &absolute)
                    .ok_or_else(|| format!("{}: hardware.urdf: write it as a key of [hardware] (urdf = \"...\")", urdf_at()))?;
            }
            let contact_scene = node.scene != strata_lwr_sim::SceneConfig::FreeSpace;
            (robot, model, contact_scene, Hardware::LwrSim)
        };
        if task_sections.len() != raw.task.len() {
            return Err(format!("{file}: task: write every task as a [[task]] table (with [task.subspace], [task.desired] …), not inline"));
        }
        if raw.task.is_empty() {
            return Err(format!("{file}: task: a set needs at least one [[task]]"));
        }
        let estimator = match &est {
            Some((padded, plain)) => {
                let c = strata_estimator::config::Config::parse(file, padded).map_err(|e| in_section(e, file, "estimator", key_line(text, "estimator")))?;
                Some((c.id, plain.clone()))
            }
            None => None,
        };
        let mut tasks: Vec<DeployTask> = Vec::new();
        for (i, ((padded, plain), table)) in task_sections.iter().zip(&raw.task).enumerate() {
            // Named by its id as `--set` names it, by its index when it has none.
            let prefix = match table.get("id").and_then(|v| v.as_str()) {
                Some(id) => format!("task.{id}"),
                None => format!("task[{i}]"),
            };
            let named = |e: ConfigError| in_section(e, file, &prefix, key_line(text, &format!("task[{i}]")));
            let problem = |key: &str, reason: String| {
                ConfigError { file: file.to_owned(), line: key_line(text, &format!("task[{i}].{key}")), key: format!("{prefix}.{key}"), message: reason }
                    .to_string()
            };
            let cfg = RawConfig::parse(file, padded).map_err(named)?;
            let resolved = cfg.resolve(&model, None, None).map_err(named)?;
            if let Some(fc) = &resolved.from_constraint {
                match &estimator {
                    Some((id, _)) if *id == fc.estimator => {}
                    Some((id, _)) => return Err(problem("from_constraint.estimator", format!("'{}' is not the set's estimator '{id}'", fc.estimator))),
                    None => return Err(problem("from_constraint.estimator", format!("'{}', but the set has no [estimator]", fc.estimator))),
                }
            }
            if tasks.iter().any(|t| t.id == cfg.id) {
                return Err(problem("id", format!("'{}' is used twice", cfg.id)));
            }
            tasks.push(DeployTask { id: cfg.id.clone(), priority: cfg.priority, text: plain.clone() });
        }
        let force_target_n = raw.task.iter().find_map(force_target);
        let ids: Vec<String> = tasks.iter().map(|t| t.id.clone()).collect();
        let (security, placement) = crate::placement::parse(file, text, &ids)?;
        Ok(Deploy {
            name,
            robot_name,
            robot,
            model: Arc::new(model),
            duration_s,
            settle_s,
            hardware_text,
            method,
            max_age,
            blend_s,
            max_stall,
            damping: c.damping,
            status_hz: c.status_hz,
            limits: c.limits,
            limit_band_rad: c.limit_band_rad,
            max_spring_energy_j: c.max_spring_energy_j,
            tasks,
            force_target_n,
            contact_scene,
            hardware,
            estimator,
            security,
            placement,
            ros2,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SET: &str = "name = \"s\"\nduration_s = 2\n\n[hardware]\nq0 = [0.0, 0.1, 0.0, 1.0, 0.0, 0.2, 0.0]\n[hardware.scene]\nkind = \"flexible_surface\"\n\n[combiner]\nmethod = \"eq26\"\n\n[[task]]\nid = \"w\"\npriority = 1\ntype = \"wrench\"\ngain = 2.5\n[task.subspace]\naxes = [0]\n[task.desired]\nbase = [8.0]\nin = \"subspace\"\n\n[[task]]\nid = \"j\"\npriority = 2\ntype = \"joint_position\"\ngain = 0.6\n[task.desired]\nbase = 0.0\n";

    #[test]
    fn parses_a_set_and_cuts_out_the_sections() {
        let d = Deploy::parse("s.toml", SET).unwrap();
        assert_eq!(d.tasks.len(), 2);
        assert_eq!(d.tasks[0].id, "w");
        assert!(d.tasks[0].text.starts_with("id = \"w\""));
        assert!(d.tasks[0].text.contains("[subspace]\naxes = [0]"));
        assert!(d.hardware_text.contains("[scene]\nkind"));
        assert_eq!(d.force_target_n, Some(8.0));
        assert!(d.contact_scene);
        strata_task::RawConfig::parse("t", &d.tasks[1].text).unwrap();
        strata_lwr_sim::node::NodeConfig::parse(&d.hardware_text).unwrap();
    }

    #[test]
    fn an_estimator_section_is_cut_out_and_must_match_the_tasks() {
        let set = SET.replace("[[task]]\nid = \"w\"", "[estimator]\nid = \"door\"\nwindow_m = 0.2\n\n[[task]]\nid = \"w\"");
        let d = Deploy::parse("s.toml", &set).unwrap();
        let (id, text) = d.estimator.clone().unwrap();
        assert_eq!(id, "door");
        assert_eq!(text.trim_end(), "id = \"door\"\nwindow_m = 0.2");
        assert_eq!(d.tasks.len(), 2);
        let bad = set.replace("window_m = 0.2", "window_m = -1");
        let e = Deploy::parse("s.toml", &bad).unwrap_err();
        assert!(e.starts_with("s.toml:14: estimator.window_m:"), "{e}");
        let fc = "type = \"wrench\"\ngain = 2.5\nfrom_constraint = { estimator = \"drawer\", magnitude = 10.0 }\n[task.subspace]\naxes = [0]\n";
        let wrong = set.replace("type = \"wrench\"\ngain = 2.5\n[task.subspace]\naxes = [0]\n[task.desired]\nbase = [8.0]\nin = \"subspace\"\n", fc);
        let e = Deploy::parse("s.toml", &wrong).unwrap_err();
        assert!(e.contains("'drawer' is not the set's estimator 'door'"), "{e}");
        let none = SET.replace("type = \"wrench\"\ngain = 2.5\n[task.subspace]\naxes = [0]\n[task.desired]\nbase = [8.0]\nin = \"subspace\"\n", fc);
        let e = Deploy::parse("s.toml", &none).unwrap_err();
        assert!(e.contains("the set has no [estimator]"), "{e}");
    }

    #[test]
    fn the_door_and_drawer_sets_parse() {
        for f in ["door_opening.toml", "door_opening_mirrored.toml", "drawer_opening.toml", "drawer_opening_30deg.toml"] {
            let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy").join(f);
            let d = Deploy::load(&path).unwrap_or_else(|e| panic!("{e}"));
            assert!(d.estimator.is_some(), "{f}");
            assert_eq!(d.tasks.len(), 4, "{f}: Table VI has four tasks");
        }
    }

    #[test]
    fn errors_name_file_line_and_key() {
        let bad = SET.replace("priority = 2", "priority = \"high\"");
        let e = Deploy::parse("s.toml", &bad).unwrap_err();
        assert!(e.starts_with("s.toml:25: task.j.priority:"), "{e}");
        let bad = SET.replace("method = \"eq26\"", "method = \"eq99\"");
        let e = Deploy::parse("s.toml", &bad).unwrap_err();
        assert!(e.starts_with("s.toml:10: combiner.method:"), "{e}");
        let bad = SET.replace("kind = \"flexible_surface\"", "kind = \"flexible_surface\"\nbogus = 1");
        assert!(Deploy::parse("s.toml", &bad).is_err());
        let bad = SET.replace("axes = [0]", "axes = [9]");
        let e = Deploy::parse("s.toml", &bad).unwrap_err();
        assert!(e.starts_with("s.toml:18: task.w.subspace.axes:"), "{e}");
        let bad = SET.replace("q0 =", "qq0 =");
        let e = Deploy::parse("s.toml", &bad).unwrap_err();
        assert!(e.starts_with("s.toml:5: hardware.qq0:") && e.contains("unknown field"), "{e}");
    }

    /// A set giving every value the checks look at, each one valid.
    const FULL: &str = "name = \"s\"\nduration_s = 2\n\n[hardware]\nq0 = [0.0, 0.1, 0.0, 1.0, 0.0, 0.2, 0.0]\nwatchdog = 5\nmax_step_rad = 0.02\nmax_lag = 2\nmax_qdot_v = 2.0\nmax_qddot_v = [100, 100, 100, 100, 100, 100, 100]\n[hardware.controller]\nrate_hz = 500\nstiffness = [400, 400, 400, 400, 400, 400, 400]\ndamping_ratio = [0.7, 0.7, 0.7, 0.7, 0.7, 0.7, 0.7]\n[hardware.scene]\nkind = \"flexible_surface\"\nstiffness_n_per_m = 2000\n\n[combiner]\nmethod = \"eq26\"\nmax_age = 2\nmax_stall = 25\nblend_s = 0.3\ndamping = 0.0\nstatus_hz = 20\n\n[[task]]\nid = \"w\"\npriority = 1\ntype = \"wrench\"\ngain = 2.5\n[task.subspace]\naxes = [0]\n[task.desired]\nbase = [8.0]\nin = \"subspace\"\n\n[[task]]\nid = \"j\"\npriority = 2\ntype = \"joint_position\"\ngain = 0.6\n[task.desired]\nbase = 0.0\n";

    /// Every value a component would refuse at its start is refused by the deploy check
    /// (which starts nothing: no router, no bus), as `file:line: key: reason` with the
    /// deploy file's line of the key and the key dotted from its root. Each case: the
    /// line(s) replaced, their replacement, the text on the line the error must name,
    /// the key and a piece of the reason.
    #[test]
    fn every_value_a_component_refuses_is_refused_with_its_line_and_key() {
        let d = Deploy::parse("t.toml", FULL).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!((d.max_stall, d.damping, d.status_hz), (Some(25), Some(0.0), Some(20.0)));
        assert_eq!((d.limits.as_deref(), d.limit_band_rad), (None, None), "the combiner's default: not passed on");
        let smooth = Deploy::parse("t.toml", &FULL.replace("status_hz = 20", "status_hz = 20\nlimits = \"smooth\"\nlimit_band_rad = 0.15")).unwrap();
        assert_eq!((smooth.limits.as_deref(), smooth.limit_band_rad), (Some("smooth"), Some(0.15)));
        let q0 = "q0 = [0.0, 0.1, 0.0, 1.0, 0.0, 0.2, 0.0]";
        let stiffness = "stiffness = [400, 400, 400, 400, 400, 400, 400]";
        let scene = "kind = \"flexible_surface\"\nstiffness_n_per_m = 2000";
        #[rustfmt::skip]
        let cases: &[(&str, &str, &str, &str, &str)] = &[
            // The hardware: its start, the rules' bounds, the controller, the scene.
            (q0, "q0 = [0.0, 0.1, 0.0, 1.0, 0.0, 0.2, 3.1]", "q0 =", "hardware.q0", "entry 6: 3.1 is outside the limits"),
            (q0, "q0 = [0.0, 2.2, 0.0, 1.0, 0.0, 0.2, 0.0]", "q0 =", "hardware.q0", "entry 1: 2.2 is outside the limits"),
            (q0, "q0 = [0.0, 0.1, 0.0, 1.0, 0.0, 0.2]", "q0 =", "hardware.q0", "has 6 entries, the robot 7 joints"),
            (q0, "q0 = [0.0, 0.1, 0.0, 1.0, 0.0, 0.2, nan]", "q0 =", "hardware.q0", "entry 6: NaN is not a finite number"),
            (q0, "q0 = \"home\"", "q0 =", "hardware.q0", "invalid type"),
            ("watchdog = 5", "watchdog = -1", "watchdog", "hardware.watchdog", "expected a whole number ≥ 0, found -1"),
            ("watchdog = 5", "watchdog = 1.5", "watchdog", "hardware.watchdog", "expected a whole number ≥ 0"),
            ("max_lag = 2", "max_lag = -2", "max_lag", "hardware.max_lag", "expected a whole number ≥ 0, found -2"),
            ("max_step_rad = 0.02", "max_step_rad = -0.1", "max_step_rad", "hardware.max_step_rad", "must be a positive number"),
            ("max_step_rad = 0.02", "max_step_rad = 0", "max_step_rad", "hardware.max_step_rad", "must be a positive number"),
            ("max_step_rad = 0.02", "max_step_rad = nan", "max_step_rad", "hardware.max_step_rad", "must be a positive number"),
            ("max_qdot_v = 2.0", "max_qdot_v = 0", "max_qdot_v", "hardware.max_qdot_v", "0 is not a positive finite bound"),
            ("max_qdot_v = 2.0", "max_qdot_v = [1, 2]", "max_qdot_v", "hardware.max_qdot_v", "needs 1 or 7 values"),
            ("max_qdot_v = 2.0", "max_qdot_v = \"fast\"", "max_qdot_v", "hardware.max_qdot_v", "did not match"),
            ("max_qddot_v = [100, 100, 100, 100, 100, 100, 100]", "max_qddot_v = [100, 100, 100, -1, 100, 100, 100]", "max_qddot_v", "hardware.max_qddot_v", "entry 3: -1 is not a positive finite bound"),
            ("max_qddot_v = [100, 100, 100, 100, 100, 100, 100]", "max_qddot_v = inf", "max_qddot_v", "hardware.max_qddot_v", "inf is not a positive finite bound"),
            ("rate_hz = 500", "rate_hz = 0", "rate_hz", "hardware.controller.rate_hz", "must be a positive number of Hz"),
            ("rate_hz = 500", "rate_hz = inf", "rate_hz", "hardware.controller.rate_hz", "must be a positive number of Hz"),
            ("rate_hz = 500", "substeps = 0", "substeps", "hardware.controller.substeps", "at least 1"),
            (stiffness, "stiffness = [400, 400, -400, 400, 400, 400, 400]", "stiffness", "hardware.controller.stiffness", "entry 2: -400 is not a finite number ≥ 0"),
            (stiffness, "stiffness = [400, 400, 400, 400, 400, 400]", "stiffness", "hardware.controller.stiffness", "has 6 entries, the robot 7 joints"),
            (stiffness, "stiffness = 400", "stiffness", "hardware.controller.stiffness", "invalid type"),
            ("rate_hz = 500", "damping = [1, 1, 1, 1, 1, 1, -1]", "damping =", "hardware.controller.damping", "entry 6: -1 is not a finite number ≥ 0"),
            ("damping_ratio = [0.7, 0.7, 0.7, 0.7, 0.7, 0.7, 0.7]", "damping_ratio = [0.7, 0.7]", "damping_ratio", "hardware.controller.damping_ratio", "has 2 entries"),
            ("rate_hz = 500", "gravity_model_error = -1", "gravity_model_error", "hardware.controller.gravity_model_error", "above -1"),
            ("rate_hz = 500", "tool_mass_kg = -0.5", "tool_mass_kg", "hardware.controller.tool_mass_kg", "non-negative"),
            ("rate_hz = 500", "base_pose = { xyz = [0, 0, nan] }", "base_pose", "hardware.controller.base_pose.xyz", "must be finite"),
            ("rate_hz = 500", "bogus = 1", "bogus", "hardware.controller.bogus", "unknown field"),
            (scene, "kind = \"flexible_surface\"\nstiffness_n_per_m = -5", "stiffness_n_per_m", "hardware.scene.stiffness_n_per_m", "must be positive, got -5"),
            (scene, "kind = \"table\"\nsize = [0.8, 0]", "size", "hardware.scene.size", "must be positive, got 0"),
            // A default at fault is placed at the table that would hold it.
            (scene, "kind = \"paper\"\npen_radius = 0.1", "[hardware.scene]", "hardware.scene.pen_length", "must exceed the pen's diameter"),
            (scene, "kind = \"obstacle\"\nsurface = { name = \"obstacle\" }", "surface", "hardware.scene.surface.name", "different names"),
            (scene, "kind = \"door\"\nhinge_axis = [0, 1, 0]", "hinge_axis", "hardware.scene.hinge_axis", "orthogonal to base y"),
            (scene, "kind = \"door\"\ngrasp = { linear_stiffness = 0 }", "grasp", "hardware.scene.grasp.linear_stiffness", "must be positive"),
            (scene, "kind = \"door\"\nhandle_position = [0.5, 0.0, 0.5]", "handle_position", "hardware.scene.handle_position", "from the tool at q0"),
            (scene, "kind = \"drawer\"\naxis = [0, 0, 0]", "axis", "hardware.scene.axis", "non-zero finite vector"),
            (scene, "kind = \"person_push\"\nlink = 8", "link", "hardware.scene.link", "must be 1..=7, got 8"),
            (scene, "kind = \"swimming_pool\"", "kind", "hardware.scene.kind", "unknown variant"),
            // The combiner.
            ("method = \"eq26\"", "method = \"eq99\"", "method", "combiner.method", "unknown method 'eq99'"),
            ("max_age = 2", "max_age = -1", "max_age", "combiner.max_age", "-1: expected a number of cycles ≥ 0"),
            ("max_stall = 25", "max_stall = -3", "max_stall", "combiner.max_stall", "-3: expected a number of cycles ≥ 0"),
            ("blend_s = 0.3", "blend_s = -0.1", "blend_s", "combiner.blend_s", "not a non-negative number"),
            ("damping = 0.0", "damping = -1.0", "damping = -1", "combiner.damping", "not a non-negative number"),
            ("status_hz = 20", "status_hz = 5", "status_hz", "combiner.status_hz", "below 10"),
            ("status_hz = 20", "status_hz = 20\nlimits = \"sideways\"", "limits", "combiner.limits", "unknown handling 'sideways' (expected \"lock\" or \"smooth\")"),
            ("status_hz = 20", "status_hz = 20\nlimits = \"smooth\"\nlimit_band_rad = 0", "limit_band_rad", "combiner.limit_band_rad", "0 is not a positive number of radians"),
            ("status_hz = 20", "status_hz = 20\nlimits = \"smooth\"\nlimit_band_rad = nan", "limit_band_rad", "combiner.limit_band_rad", "NaN is not a positive number of radians"),
            ("status_hz = 20", "status_hz = 20\nlimit_band_rad = 0.1", "limit_band_rad", "combiner.limit_band_rad", "applies to limits = \"smooth\" only"),
            // The tasks: a missing key is placed at the task's [[task]] header.
            ("type = \"wrench\"\n", "", "[[task]]", "task.w.type", "missing (required)"),
            ("id = \"w\"\n", "", "[[task]]", "task[0].id", "missing (required)"),
            ("gain = 2.5", "gain = -1", "gain = -1", "task.w.gain", "not a positive number"),
            ("priority = 2", "priority = 0", "priority = 0", "task.j.priority", "not a priority"),
            ("type = \"joint_position\"", "type = \"joint_speed\"", "joint_speed", "task.j.type", "unknown task type"),
            ("id = \"j\"", "id = \"w\"", "id = \"w\"\npriority = 2", "task.w.id", "used twice"),
        ];
        for &(old, new, marker, key, reason) in cases {
            assert!(FULL.contains(old), "{old}");
            let text = FULL.replacen(old, new, 1);
            let line = line_of(&text, text.find(marker).unwrap_or_else(|| panic!("{marker}")));
            let e = Deploy::parse("t.toml", &text).err().unwrap_or_else(|| panic!("{new}: accepted"));
            let prefix = format!("t.toml:{line}: {key}: ");
            assert!(e.starts_with(&prefix) && e.contains(reason), "{new}: expected {prefix}…{reason}…, got\n{e}");
        }
    }

    /// The checks refuse none of the shipped sets.
    #[test]
    fn every_deploy_set_passes_the_check() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy");
        let mut n = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "toml") {
                let text = std::fs::read_to_string(&path).unwrap();
                let file = path.display().to_string();
                // A Franka set is checked against the URDF its robot serves (tests/franka.rs
                // runs both against franka-sim's); here its hardware section, and that it
                // asks for that URDF.
                if franka_hardware(&file, &text).unwrap_or_else(|e| panic!("{e}")).is_some() {
                    let e = Deploy::load(&path).unwrap_err();
                    assert!(e.contains("the URDF the robot serves") || e.contains("a Franka arm's URDF is the one the robot serves"), "{e}");
                } else {
                    Deploy::load(&path).unwrap_or_else(|e| panic!("{e}"));
                }
                n += 1;
            }
        }
        assert!(n >= 10, "{n} sets in {}", dir.display());
    }

    #[test]
    fn the_robot_name_defaults_to_lwr_and_is_checked() {
        assert_eq!(Deploy::parse("s.toml", SET).unwrap().robot_name, "lwr");
        let named = format!("robot = \"arm2\"\n{SET}");
        assert_eq!(Deploy::parse("s.toml", &named).unwrap().robot_name, "arm2");
        let e = Deploy::parse("s.toml", &format!("robot = \"a/b\"\n{SET}")).unwrap_err();
        assert!(e.starts_with("s.toml:1: robot:"), "{e}");
    }

    /// Without `urdf` the cut-out hardware config is the section's text as it was; with a
    /// relative one, only that line changes, to the absolute path.
    #[test]
    fn a_relative_urdf_becomes_absolute_in_the_hardware_config() {
        let plain = "q0 = [0.0, 0.1, 0.0, 1.0, 0.0, 0.2, 0.0]\n[scene]\nkind = \"flexible_surface\"\n\n";
        let d = Deploy::parse("s.toml", SET).unwrap();
        assert_eq!(d.hardware_text, plain);
        assert_eq!(d.robot.source, strata_robots::KUKA_LWR4_FILE);
        let dir = std::env::temp_dir().join(format!("strata-deploy-urdf-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("arms")).unwrap();
        std::fs::write(dir.join("arms/a.urdf"), strata_robots::KUKA_LWR4_URDF).unwrap();
        let file = dir.join("s.toml").display().to_string();
        let set = SET.replace("[hardware]\n", "[hardware]\nurdf = \"arms/a.urdf\"  # a copy\n");
        let d = Deploy::parse(&file, &set).unwrap();
        let absolute = std::fs::canonicalize(dir.join("arms/a.urdf")).unwrap();
        assert_eq!(d.hardware_text, format!("urdf = \"{}\"\n{plain}", absolute.display()));
        assert_eq!(d.model.dof(), 7);
        let node = strata_lwr_sim::node::NodeConfig::parse(&d.hardware_text).unwrap();
        assert_eq!(node.urdf.as_deref(), Some(absolute.as_path()));
        let e = Deploy::parse(&file, &set.replace("arms/a.urdf", "arms/none.urdf")).unwrap_err();
        assert!(e.starts_with(&format!("{file}:5: hardware.urdf:")) && e.contains("arms/none.urdf"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
