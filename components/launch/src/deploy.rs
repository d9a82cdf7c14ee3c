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
//!
//! [estimator]                    # optional; exactly a `strata estimator --config` file
//! id = "door"
//!
//! [[task]]                       # exactly a `strata task --config` file each
//! id = ".."
//! [task.subspace]
//! [task.desired]
//! ```
//!
//! The `[hardware]`, `[estimator]` and every `[[task]]` section are cut out of the text
//! with their line numbers kept (other lines blanked) and checked by the component's own
//! parser, so every error names the deploy file, the line and the key. A task that takes
//! σ_d `from_constraint` must name the set's estimator.
//!
//! The robot is the hardware's: `[hardware] urdf` and `tool_link`
//! ([`strata_lwr_sim::node::NodeConfig::robot`]); its model is built once here and every
//! task is resolved against it, so that dimension and frame errors show before anything
//! starts. A relative `urdf` is written into the cut-out hardware config as an absolute
//! path (that config lives in another directory); nothing else of the text changes.

use serde::Deserialize;
use std::path::Path;
use std::sync::Arc;
use strata_core::RobotModel;
use strata_lwr_sim::node::RobotDescription;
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
    pub tasks: Vec<DeployTask>,
    /// σ_d along base x of the first wrench task acting on x (N), if any.
    pub force_target_n: Option<f64>,
    /// The scene is not free space.
    pub contact_scene: bool,
    /// The `[estimator]` section: (its id, the section as a `strata estimator --config`
    /// file).
    pub estimator: Option<(String, String)>,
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
}

#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct RawCombiner {
    #[serde(default)]
    method: Option<Spanned<String>>,
    #[serde(default)]
    max_age: Option<Spanned<i64>>,
    #[serde(default)]
    blend_s: Option<Spanned<f64>>,
}

use strata_runtime::line_of;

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
        let method = match &c.method {
            Some(m) if !["eq26", "eq27"].contains(&m.get_ref().as_str()) => {
                return Err(at(m.span(), "combiner.method", &format!("'{}': expected \"eq26\" or \"eq27\"", m.get_ref())))
            }
            Some(m) => m.get_ref().clone(),
            None => "eq26".into(),
        };
        let max_age = match &c.max_age {
            Some(a) if *a.get_ref() < 0 => return Err(at(a.span(), "combiner.max_age", "expected a number of cycles ≥ 0")),
            Some(a) => *a.get_ref() as u64,
            None => strata_combiner::Config::default().max_age,
        };
        let blend_s = match &c.blend_s {
            Some(b) if !(b.get_ref().is_finite() && *b.get_ref() >= 0.0) => return Err(at(b.span(), "combiner.blend_s", "expected a number of seconds ≥ 0")),
            Some(b) => *b.get_ref(),
            None => 0.3,
        };
        let (hw, est, task_sections) = sections(text);
        let (hw_padded, mut hardware_text) = hw.ok_or_else(|| format!("{file}: hardware: missing (required)"))?;
        let node = strata_lwr_sim::node::NodeConfig::parse(&hw_padded).map_err(|e| format!("{file}{e}"))?;
        node.sim_config().map_err(|e| format!("{file}: hardware{e}"))?;
        let dir = Path::new(file).parent().unwrap_or(Path::new(""));
        let urdf_at = || root_key_line(&hw_padded, "urdf").map(|l| format!("{file}:{l}")).unwrap_or_else(|| file.to_owned());
        let robot = node.robot(dir).map_err(|e| format!("{}: hardware.urdf: {e}", urdf_at()))?;
        let model = robot.model().map_err(|e| format!("{}: hardware.urdf: {e}", urdf_at()))?;
        if let Some(urdf) = node.urdf.as_ref().filter(|u| u.is_relative()) {
            let absolute = std::fs::canonicalize(dir.join(urdf)).map_err(|e| format!("{}: hardware.urdf: {}: {e}", urdf_at(), urdf.display()))?;
            hardware_text = with_absolute_urdf(&hardware_text, &absolute)
                .ok_or_else(|| format!("{}: hardware.urdf: write it as a key of [hardware] (urdf = \"...\")", urdf_at()))?;
        }
        let contact_scene = node.scene != strata_lwr_sim::SceneConfig::FreeSpace;
        if task_sections.len() != raw.task.len() {
            return Err(format!("{file}: task: write every task as a [[task]] table (with [task.subspace], [task.desired] …), not inline"));
        }
        if raw.task.is_empty() {
            return Err(format!("{file}: task: a set needs at least one [[task]]"));
        }
        let estimator = match &est {
            Some((padded, plain)) => {
                let c = strata_estimator::config::Config::parse(file, padded).map_err(|e| e.to_string())?;
                Some((c.id, plain.clone()))
            }
            None => None,
        };
        let mut tasks: Vec<DeployTask> = Vec::new();
        for (padded, plain) in &task_sections {
            let cfg = RawConfig::parse(file, padded).map_err(|e| e.to_string())?;
            let resolved = cfg.resolve(&model, None, None).map_err(|e| e.to_string())?;
            if let Some(fc) = &resolved.from_constraint {
                match &estimator {
                    Some((id, _)) if *id == fc.estimator => {}
                    Some((id, _)) => {
                        return Err(format!("{file}: task '{}': from_constraint.estimator: '{}' is not the set's estimator '{id}'", cfg.id, fc.estimator))
                    }
                    None => return Err(format!("{file}: task '{}': from_constraint.estimator: '{}', but the set has no [estimator]", cfg.id, fc.estimator)),
                }
            }
            if tasks.iter().any(|t| t.id == cfg.id) {
                return Err(format!("{file}: task: id '{}' is used twice", cfg.id));
            }
            tasks.push(DeployTask { id: cfg.id.clone(), priority: cfg.priority, text: plain.clone() });
        }
        let force_target_n = raw.task.iter().find_map(force_target);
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
            tasks,
            force_target_n,
            contact_scene,
            estimator,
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
        assert!(e.starts_with("s.toml:14: window_m:"), "{e}");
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
        assert!(e.starts_with("s.toml:25: priority:"), "{e}");
        let bad = SET.replace("method = \"eq26\"", "method = \"eq99\"");
        let e = Deploy::parse("s.toml", &bad).unwrap_err();
        assert!(e.starts_with("s.toml:10: combiner.method:"), "{e}");
        let bad = SET.replace("kind = \"flexible_surface\"", "kind = \"flexible_surface\"\nbogus = 1");
        assert!(Deploy::parse("s.toml", &bad).is_err());
        let bad = SET.replace("axes = [0]", "axes = [9]");
        let e = Deploy::parse("s.toml", &bad).unwrap_err();
        assert!(e.starts_with("s.toml:18: subspace.axes:"), "{e}");
        let bad = SET.replace("q0 =", "qq0 =");
        let e = Deploy::parse("s.toml", &bad).unwrap_err();
        assert!(e.starts_with("s.toml:5:") && e.contains("qq0"), "{e}");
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
