//! The deploy file's sections cut out of its text: `[hardware]`, `[estimator]` and every
//! `[[task]]`, each twice — padded (every other line blank, so that a component's parser
//! reports the deploy file's own line numbers) and stand-alone (the text written to
//! `DIR/config/*.toml`, read by the child).
//!
//! A cut by lines, not a rewrite from parsed values: the children's configs must be the
//! deploy file's text byte for byte (comments, number spellings, blank lines, key order),
//! and the toml crate's spanned values give the byte ranges of values, not of headers,
//! comments and the lines between keys; rebuilding a section from them would come back to
//! cutting at the header lines, which is what this does. The root keys are still parsed
//! with spans ([`super::Deploy::parse`]).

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
pub(super) type Section = (String, String);

pub(super) fn sections(text: &str) -> (Option<Section>, Option<Section>, Vec<Section>) {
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
