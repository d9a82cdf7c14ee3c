//! `--set KEY=VALUE`: change one value of a deploy file before it is checked (sweeps of
//! `strata experiment`, quick trials with `strata run`).
//!
//! KEY is the dotted path of the value: `duration_s`, `hardware.controller.stiffness`,
//! `combiner.method`; a task is named by its id: `task.circle.gain`,
//! `task.circle.desired.terms`. VALUE is TOML (`400.0`, `[800, 800]`, `"eq27"`); a bare
//! word that is not TOML (`eq27`, what a shell leaves of `"eq27"`) is taken as a string. The
//! text is edited line-wise, so every other line keeps its number and errors still name
//! the file's line; an error in an overridden value names the `--set`.

/// Where a line of the edited text came from.
#[derive(Debug, Clone, PartialEq)]
enum Origin {
    File(usize),
    Set(String),
}

/// A deploy file's text with overrides applied, and where each line came from.
pub struct Edited {
    pub text: String,
    origins: Vec<Origin>,
}

impl Edited {
    /// Rewrites the `file:LINE:` of an error about the edited text to the file's own line
    /// or to the `--set` that produced that line.
    pub fn map_error(&self, file: &str, error: &str) -> String {
        let Some(rest) = error.strip_prefix(&format!("{file}:")) else { return error.to_owned() };
        let digits: String = rest.chars().take_while(|c| c.is_ascii_digit()).collect();
        let Ok(line) = digits.parse::<usize>() else { return error.to_owned() };
        let tail = &rest[digits.len()..];
        match self.origins.get(line.wrapping_sub(1)) {
            Some(Origin::File(l)) => format!("{file}:{l}{tail}"),
            Some(Origin::Set(kv)) => format!("{file}: --set {kv}{tail}"),
            None => error.to_owned(),
        }
    }
}

/// The dotted name of a table header line (`[a.b]`, `[[task]]`), if it is one.
fn header_name(line: &str) -> Option<(bool, String)> {
    let t = line.trim_start();
    let (array, body) = if let Some(b) = t.strip_prefix("[[") { (true, b) } else { (false, t.strip_prefix('[')?) };
    let end = body.find(if array { "]]" } else { "]" })?;
    Some((array, body[..end].split('.').map(|p| p.trim()).collect::<Vec<_>>().join(".")))
}

/// `key = value` on this line: the key.
fn key_of(line: &str) -> Option<&str> {
    let t = line.trim_start();
    if t.starts_with('#') || t.starts_with('[') {
        return None;
    }
    let (k, _) = t.split_once('=')?;
    Some(k.trim())
}

/// Applies every `KEY=VALUE` of `sets` in order.
pub fn apply(text: &str, sets: &[String]) -> Result<Edited, String> {
    let mut lines: Vec<String> = text.lines().map(str::to_owned).collect();
    let mut origins: Vec<Origin> = (1..=lines.len()).map(Origin::File).collect();
    for kv in sets {
        let (key, value) = kv.split_once('=').ok_or_else(|| format!("--set {kv}: expected KEY=VALUE"))?;
        let (key, value) = (key.trim(), toml_value(value.trim()));
        let value = value.as_str();
        let path: Vec<&str> = key.split('.').collect();
        if path.iter().any(|p| p.is_empty()) || value.is_empty() {
            return Err(format!("--set {kv}: expected KEY=VALUE with a dotted KEY"));
        }
        let (table, name) = (path[..path.len() - 1].join("."), path[path.len() - 1]);
        // The table path of every line; a [[task]] is `task.<its id>`.
        let mut tables = Vec::with_capacity(lines.len());
        let mut current = String::new();
        let mut task_start: Option<usize> = None;
        let mut task_tables: Vec<(usize, usize)> = Vec::new(); // (first line, task index)
        let mut tasks = 0;
        for (i, l) in lines.iter().enumerate() {
            if let Some((array, n)) = header_name(l) {
                if array && n == "task" {
                    task_start = Some(tasks);
                    tasks += 1;
                    current = format!("task.#{}", tasks - 1);
                    task_tables.push((i, tasks - 1));
                } else if let (Some(t), Some(sub)) = (task_start, n.strip_prefix("task.")) {
                    current = format!("task.#{t}.{sub}");
                } else {
                    task_start = None;
                    current = n;
                }
            }
            tables.push(current.clone());
        }
        // Task index → id (from its `id = "…"` line).
        for t in 0..tasks {
            let id = lines.iter().zip(&tables).find_map(|(l, tb)| {
                (tb == &format!("task.#{t}") && key_of(l) == Some("id")).then(|| l.split_once('=').unwrap().1.trim().trim_matches('"').to_owned())
            });
            if let Some(id) = id {
                let from = format!("task.#{t}");
                for tb in tables.iter_mut() {
                    if tb == &from || tb.starts_with(&format!("{from}.")) {
                        *tb = tb.replacen(&from, &format!("task.{id}"), 1);
                    }
                }
            }
        }
        let found = (0..lines.len()).find(|&i| tables[i] == table && key_of(&lines[i]) == Some(name));
        if let Some(i) = found {
            let before = lines[i].split_once('=').unwrap().1;
            let opens = before.matches('[').count() + before.matches('{').count();
            let closes = before.matches(']').count() + before.matches('}').count();
            if opens != closes {
                return Err(format!("--set {kv}: {key} spans several lines in the file; edit the file instead"));
            }
            let indent: String = lines[i].chars().take_while(|c| c.is_whitespace()).collect();
            lines[i] = format!("{indent}{name} = {value}");
            origins[i] = Origin::Set(kv.clone());
            continue;
        }
        let header = if table.is_empty() { Some(None) } else { (0..lines.len()).find(|&i| tables[i] == table && header_name(&lines[i]).is_some()).map(Some) };
        match header {
            Some(h) => {
                let at = h.map(|h| h + 1).unwrap_or(0);
                lines.insert(at, format!("{name} = {value}"));
                origins.insert(at, Origin::Set(kv.clone()));
            }
            None if path[0] == "task" => {
                let ids: Vec<String> = tables
                    .iter()
                    .filter_map(|t| t.strip_prefix("task."))
                    .map(|t| t.split('.').next().unwrap().to_owned())
                    .collect::<std::collections::BTreeSet<_>>()
                    .into_iter()
                    .collect();
                return Err(format!("--set {kv}: no table [{table}] in the file (tasks: {})", ids.join(", ")));
            }
            None => {
                lines.push(format!("[{table}]"));
                lines.push(format!("{name} = {value}"));
                origins.push(Origin::Set(kv.clone()));
                origins.push(Origin::Set(kv.clone()));
            }
        }
    }
    let mut text: String = lines.join("\n");
    text.push('\n');
    Ok(Edited { text, origins })
}

/// `value` as TOML text: itself, or quoted when it is a bare word that TOML would refuse
/// (`model_damped` → `"model_damped"`; `true`, `400`, `[1, 2]` and `inf` stay as they are).
fn toml_value(value: &str) -> String {
    let bare_word = value.starts_with(|c: char| c.is_ascii_alphabetic()) && value.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-');
    if bare_word && toml::from_str::<toml::Table>(&format!("v = {value}")).is_err() {
        format!("\"{value}\"")
    } else {
        value.to_owned()
    }
}

/// Reads `path`, applies `sets` and checks the result as a deploy file.
pub fn load(path: &std::path::Path, sets: &[String]) -> Result<(crate::deploy::Deploy, String), String> {
    let (file, edited) = edited(path, sets)?;
    let set = check(&file, &edited, None)?;
    Ok((set, edited.text))
}

/// Reads `path` and applies `sets`: the file's name for messages, and the text as run.
pub fn edited(path: &std::path::Path, sets: &[String]) -> Result<(String, Edited), String> {
    let file = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|e| format!("{file}: {e}"))?;
    Ok((file.clone(), apply(&text, sets)?))
}

/// Checks the edited text of `file` as a deploy file, a Franka set against the URDF its
/// robot serves; an error in an overridden line names the `--set`.
pub fn check(file: &str, edited: &Edited, served_urdf: Option<&str>) -> Result<crate::deploy::Deploy, String> {
    crate::deploy::Deploy::parse_with(file, &edited.text, served_urdf).map_err(|e| edited.map_error(file, &e))
}

#[cfg(test)]
mod tests {
    use super::*;

    const SET: &str = "name = \"s\"\nduration_s = 2\n\n[hardware]\nq0 = [0.0, 0.1, 0.0, 1.0, 0.0, 0.2, 0.0]\n[hardware.scene]\nkind = \"flexible_surface\"\n\n[[task]]\nid = \"w\"\npriority = 1\ntype = \"wrench\"\ngain = 2.5\n[task.subspace]\naxes = [0]\n[task.desired]\nbase = [8.0]\nin = \"subspace\"\n\n[[task]]\nid = \"j\"\npriority = 2\ntype = \"joint_position\"\ngain = 0.6\n[task.desired]\nbase = 0.0\n";

    #[test]
    fn replaces_inserts_and_appends_by_dotted_key() {
        let sets: Vec<String> = [
            "task.j.gain=0.9",
            "task.w.desired.base=[4.0]",
            "hardware.controller.stiffness=[800, 800, 800, 800, 800, 800, 800]",
            "duration_s=3",
            "hardware.watchdog=7",
        ]
        .map(String::from)
        .into();
        let e = apply(SET, &sets).unwrap();
        let d = crate::deploy::Deploy::parse("s.toml", &e.text).unwrap();
        assert_eq!(d.duration_s, 3.0);
        assert_eq!(d.force_target_n, Some(4.0));
        assert!(d.tasks[1].text.contains("gain = 0.9"), "{}", d.tasks[1].text);
        assert!(d.tasks[0].text.contains("gain = 2.5"));
        let hw = strata_lwr_sim::node::NodeConfig::parse(&d.hardware_text).unwrap();
        assert_eq!(hw.controller.stiffness, vec![800.0; 7]);
        assert_eq!(hw.watchdog, 7);
    }

    #[test]
    fn a_bare_word_is_a_string_and_toml_stays_toml() {
        let e = apply(SET, &["task.w.feedback=model_damped".into(), "combiner.method=\"eq27\"".into(), "task.j.feedforward=true".into()]).unwrap();
        let d = crate::deploy::Deploy::parse("s.toml", &e.text).unwrap();
        assert!(d.tasks[0].text.contains("feedback = \"model_damped\""), "{}", d.tasks[0].text);
        assert!(d.tasks[1].text.contains("feedforward = true"), "{}", d.tasks[1].text);
        assert!(e.text.contains("method = \"eq27\""), "{}", e.text);
        assert_eq!(toml_value("inf"), "inf");
        assert_eq!(toml_value("1e-3"), "1e-3");
        // Not a bare word: left for the TOML parser to name.
        assert_eq!(toml_value("[1, 2"), "[1, 2");
    }

    #[test]
    fn errors_name_the_set_or_the_files_line() {
        let e = apply(SET, &["task.j.gain=\"big\"".into()]).unwrap();
        let err = crate::deploy::Deploy::parse("s.toml", &e.text).map_err(|x| e.map_error("s.toml", &x)).unwrap_err();
        assert!(err.starts_with("s.toml: --set task.j.gain=\"big\": task.j.gain:"), "{err}");
        // An inserted line shifts the text; errors elsewhere still name the file's line.
        let bad = SET.replace("priority = 2", "priority = \"second\"");
        let e = apply(&bad, &["hardware.watchdog=7".into()]).unwrap();
        let err = crate::deploy::Deploy::parse("s.toml", &e.text).map_err(|x| e.map_error("s.toml", &x)).unwrap_err();
        assert!(err.starts_with("s.toml:22: task.j.priority:"), "{err}");
        let err = apply(SET, &["task.nope.gain=1".into()]).err().unwrap();
        assert!(err.contains("task.nope") && err.contains("j, w"), "{err}");
        assert!(apply(SET, &["gain".into()]).is_err());
    }
}
