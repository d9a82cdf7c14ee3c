//! The deploy file: one scenario with everything in it.
//!
//! ```toml
//! name = "surface_tracking"
//! duration_s = 20.0
//! settle_s = 2.0                 # metrics on contact force start here (simulated s)
//!
//! [hardware]                     # exactly a `strata lwr-sim --config` file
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

use serde::Deserialize;
use std::path::Path;
use strata_task::RawConfig;
use toml::{Spanned, Value};

/// A checked deploy file.
#[derive(Debug, Clone)]
pub struct Deploy {
    pub name: String,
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

/// A table header line: (array?, dotted name, the rest of the line after the brackets).
fn header(line: &str) -> Option<(bool, String, String)> {
    let t = line.trim_start();
    let (array, body) = if let Some(b) = t.strip_prefix("[[") {
        (true, b)
    } else if let Some(b) = t.strip_prefix('[') {
        (false, b)
    } else {
        return None;
    };
    let close = if array { "]]" } else { "]" };
    let end = body.find(close)?;
    let name: String = body[..end].split('.').map(|p| p.trim()).collect::<Vec<_>>().join(".");
    let first = name.chars().next()?;
    if !(first.is_ascii_alphabetic() || first == '_') || !name.chars().all(|c| c.is_ascii_alphanumeric() || "_-.".contains(c)) {
        return None;
    }
    Some((array, name, body[end + close.len()..].to_owned()))
}

/// Which section a line belongs to.
#[derive(Clone, Copy, PartialEq)]
enum Owner {
    Root,
    Hardware,
    Estimator,
    Task(usize),
}

/// The `[hardware]` and `[[task]]` sections: each as (text with the file's line numbers,
/// other lines blank; the same as a stand-alone file).
/// (text with the deploy file's line numbers, stand-alone text) of one section.
type Section = (String, String);

fn sections(text: &str) -> (Option<Section>, Option<Section>, Vec<Section>) {
    let lines: Vec<&str> = text.lines().collect();
    let mut owner = Owner::Root;
    let mut owners = Vec::with_capacity(lines.len());
    let mut rewritten: Vec<Option<String>> = Vec::with_capacity(lines.len());
    let mut tasks = 0;
    let mut hardware = false;
    let mut estimator = false;
    for l in &lines {
        let mut new = None;
        if let Some((array, name, rest)) = header(l) {
            let wrap = |n: &str| if array { format!("[[{n}]]{rest}") } else { format!("[{n}]{rest}") };
            if name == "hardware" && !array {
                owner = Owner::Hardware;
                hardware = true;
                new = Some(String::new());
            } else if let Some(sub) = name.strip_prefix("hardware.") {
                owner = Owner::Hardware;
                hardware = true;
                new = Some(wrap(sub));
            } else if name == "estimator" && !array {
                owner = Owner::Estimator;
                estimator = true;
                new = Some(String::new());
            } else if let (Some(sub), false) = (name.strip_prefix("estimator."), array) {
                owner = Owner::Estimator;
                estimator = true;
                new = Some(format!("[{sub}]{rest}"));
            } else if name == "task" && array {
                owner = Owner::Task(tasks);
                tasks += 1;
                new = Some(String::new());
            } else if let (Some(sub), Owner::Task(_)) = (name.strip_prefix("task."), owner) {
                new = Some(wrap(sub));
            } else {
                owner = Owner::Root;
            }
        }
        owners.push(owner);
        rewritten.push(new);
    }
    let build = |who: Owner| {
        let mut padded = String::new();
        let mut plain = String::new();
        for (i, l) in lines.iter().enumerate() {
            if owners[i] == who {
                let line = rewritten[i].clone().unwrap_or_else(|| l.to_string());
                padded.push_str(&line);
                if rewritten[i].as_deref() != Some("") {
                    plain.push_str(&line);
                    plain.push('\n');
                }
            }
            padded.push('\n');
        }
        (padded, plain.trim_start_matches('\n').to_owned())
    };
    let hw = hardware.then(|| build(Owner::Hardware));
    let est = estimator.then(|| build(Owner::Estimator));
    (hw, est, (0..tasks).map(|i| build(Owner::Task(i))).collect())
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
            None => 2,
        };
        let blend_s = match &c.blend_s {
            Some(b) if !(b.get_ref().is_finite() && *b.get_ref() >= 0.0) => return Err(at(b.span(), "combiner.blend_s", "expected a number of seconds ≥ 0")),
            Some(b) => *b.get_ref(),
            None => 0.3,
        };
        let (hw, est, task_sections) = sections(text);
        let (hw_padded, hardware_text) = hw.ok_or_else(|| format!("{file}: hardware: missing (required)"))?;
        let node = strata_lwr_sim::node::NodeConfig::parse(&hw_padded).map_err(|e| format!("{file}{e}"))?;
        node.sim_config().map_err(|e| format!("{file}: hardware{e}"))?;
        let contact_scene = node.scene != strata_lwr_sim::SceneConfig::FreeSpace;
        if task_sections.len() != raw.task.len() {
            return Err(format!("{file}: task: write every task as a [[task]] table (with [task.subspace], [task.desired] …), not inline"));
        }
        if raw.task.is_empty() {
            return Err(format!("{file}: task: a set needs at least one [[task]]"));
        }
        // The simulator always runs the bundled LWR-IV: resolve every task against it, so
        // that dimension and frame errors also show before anything starts.
        let model = strata_core::RobotModel::from_urdf_str(strata_robots::KUKA_LWR4_URDF, None, Some(strata_robots::KUKA_LWR4_TOOL))
            .map_err(|e| format!("the bundled LWR-IV URDF: {e}"))?;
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
            let resolved = cfg.resolve(&model, Some(strata_robots::KUKA_LWR4_TOOL), None).map_err(|e| e.to_string())?;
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
        Ok(Deploy { name, duration_s, settle_s, hardware_text, method, max_age, blend_s, tasks, force_target_n, contact_scene, estimator })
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
}
