//! Where a dotted key of a TOML text is: the line of `controller.stiffness` in a config
//! file, or the key a parse error points at. A check that runs on parsed values (a
//! config's `check`) knows the key at fault but not its line; these give it back, so that
//! every error names `file:line: key`.
//!
//! The text is parsed once more by toml_edit, which keeps the span of every key and value:
//! dotted keys, inline tables and arrays of tables are found as the parser sees them, not
//! by matching lines.

use std::ops::Range;
use toml_edit::{ImDocument, Item, Table, TableLike, Value};

/// One step of a dotted key: a table key, or `[i]`, an index into an array.
fn steps(key: &str) -> Vec<Result<&str, usize>> {
    let mut out = Vec::new();
    for part in key.split('.').filter(|p| !p.is_empty()) {
        let (name, mut rest) = part.split_once('[').map(|(n, r)| (n, Some(r))).unwrap_or((part, None));
        if !name.is_empty() {
            out.push(Ok(name));
        }
        while let Some(r) = rest {
            let (index, after) = r.split_once(']').unwrap_or((r, ""));
            match index.parse() {
                Ok(i) => out.push(Err(i)),
                Err(_) => out.push(Ok(index)),
            }
            rest = after.strip_prefix('[');
        }
    }
    out
}

/// Where a step of a key leads: an item of a table, a `[[table]]` of an array of tables,
/// an element of an array.
#[derive(Clone, Copy)]
enum At<'a> {
    Item(&'a Item),
    Table(&'a Table),
    Value(&'a Value),
}

impl<'a> At<'a> {
    fn table(self) -> Option<&'a dyn TableLike> {
        match self {
            At::Item(i) => i.as_table_like(),
            At::Table(t) => Some(t),
            At::Value(v) => v.as_inline_table().map(|t| t as &dyn TableLike),
        }
    }

    /// The entry `name` of a table, and the span of its key.
    fn key(self, name: &str) -> Option<(At<'a>, Option<Range<usize>>)> {
        let (key, item) = self.table()?.get_key_value(name)?;
        Some((At::Item(item), key.span()))
    }

    /// Element `i` of an array, and its span (a `[[table]]`'s header, an array's value).
    fn index(self, i: usize) -> Option<(At<'a>, Option<Range<usize>>)> {
        match self {
            At::Item(Item::ArrayOfTables(a)) => a.get(i).map(|t| (At::Table(t), t.span())),
            At::Item(Item::Value(Value::Array(a))) | At::Value(Value::Array(a)) => a.get(i).map(|v| (At::Value(v), v.span())),
            _ => None,
        }
    }

    /// Every entry below this one, depth first, with its dotted key and the span from its
    /// key to the end of its value.
    fn entries(self, path: &str, out: &mut Vec<(String, Range<usize>)>) {
        let join = |part: &str| if path.is_empty() { part.to_owned() } else { format!("{path}.{part}") };
        if let Some(t) = self.table() {
            for (name, item) in t.iter() {
                let key = t.get_key_value(name).and_then(|(k, _)| k.span());
                let span = match (key, item.span()) {
                    (Some(k), Some(v)) => Some(k.start..v.end.max(k.end)),
                    (k, v) => k.or(v),
                };
                let child = join(name);
                if let Some(span) = span {
                    out.push((child.clone(), span));
                }
                At::Item(item).entries(&child, out);
            }
            return;
        }
        let mut i = 0;
        while let Some((child, span)) = self.index(i) {
            let child_path = format!("{path}[{i}]");
            if let Some(span) = span {
                out.push((child_path.clone(), span));
            }
            child.entries(&child_path, out);
            i += 1;
        }
    }
}

/// The span of `key` in `text` (`controller.stiffness`, `scene.grasp.linear_stiffness`,
/// `task[1].gain`, `q0[3]`): of the key itself, or of an array's element; of the deepest
/// part of it the text has when the rest is missing (a value left at its default is placed
/// at the table that would hold it). `None` when the text does not parse or has not even
/// the key's first part.
pub fn key_span(text: &str, key: &str) -> Option<Range<usize>> {
    let doc = ImDocument::parse(text).ok()?;
    let mut at = At::Table(doc.as_table());
    let mut found = None;
    for step in steps(key) {
        let next = match step {
            Ok(name) => at.key(name),
            Err(i) => at.index(i),
        };
        let Some((next, span)) = next else { break };
        found = span.or(found);
        at = next;
    }
    found
}

/// The 1-based line of `key` in `text` (see [`key_span`]).
pub fn key_line(text: &str, key: &str) -> Option<usize> {
    key_span(text, key).map(|s| crate::line_of(text, s.start))
}

/// The dotted key whose entry holds byte `offset` of `text` (where a parse error points),
/// the innermost one; `None` outside every entry or when the text does not parse.
pub fn key_at(text: &str, offset: usize) -> Option<String> {
    let doc = ImDocument::parse(text).ok()?;
    let mut entries = Vec::new();
    At::Table(doc.as_table()).entries("", &mut entries);
    entries.into_iter().rev().find(|(_, span)| span.contains(&offset)).map(|(key, _)| key)
}

#[cfg(test)]
mod tests {
    use super::*;

    const TEXT: &str = "q0 = [0.0,\n  1.0]\nwatchdog = 5\n\n[controller]\nstiffness = [1, 2]\nbase_pose = { xyz = [0, 0, 1] }\n\n[scene]\nkind = \"door\"\ngrasp.linear_stiffness = 3\n\n[[task]]\nid = \"a\"\n[[task]]\nid = \"b\"\ngain = 2\n";

    #[test]
    fn keys_are_found_at_any_depth() {
        assert_eq!(key_line(TEXT, "q0"), Some(1));
        assert_eq!(key_line(TEXT, "watchdog"), Some(3));
        assert_eq!(key_line(TEXT, "controller.stiffness"), Some(6));
        assert_eq!(key_line(TEXT, "controller.base_pose.xyz"), Some(7));
        assert_eq!(key_line(TEXT, "scene.grasp.linear_stiffness"), Some(11));
        assert_eq!(key_line(TEXT, "task[1].gain"), Some(17));
        assert_eq!(key_line(TEXT, "task[0]"), Some(13));
    }

    #[test]
    fn a_missing_key_is_placed_at_the_table_that_would_hold_it() {
        assert_eq!(key_line(TEXT, "controller.damping"), key_line(TEXT, "controller"));
        assert!(key_line(TEXT, "controller").is_some());
        assert_eq!(key_line(TEXT, "nothing"), None);
        assert_eq!(key_line("not = = toml", "not"), None);
    }

    #[test]
    fn the_key_at_an_offset() {
        let at = |needle: &str| key_at(TEXT, TEXT.find(needle).unwrap());
        assert_eq!(at("1.0]").as_deref(), Some("q0[1]"));
        assert_eq!(at("5\n").as_deref(), Some("watchdog"));
        assert_eq!(at("2]").as_deref(), Some("controller.stiffness[1]"));
        assert_eq!(at("3\n").as_deref(), Some("scene.grasp.linear_stiffness"));
        assert_eq!(at("2\n").as_deref(), Some("task[1].gain"));
    }
}
