//! The access control's refusals in the node's log (docs/SECURITY.md).
//!
//! zenoh drops what its access control denies and says so only in its own trace output.
//! A secure node installs [`install`]: a `tracing` layer that listens to zenoh's
//! access-control module alone and turns each refusal into a line of this node's log
//! through a [`RateLimitedLog`] — the first of each kind (peer and key, message kind) in
//! full, then one summary a second — so that a hostile peer is visible and cannot flood
//! it.

use crate::RateLimitedLog;
use std::cell::RefCell;
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Mutex, OnceLock};
use std::time::Instant;
use tracing::field::{Field, Visit};
use tracing::subscriber::Interest;
use tracing::{Event, Metadata, Subscriber};
use tracing_subscriber::layer::{Context, Layer, SubscriberExt};

/// The module whose events are read.
const TARGET: &str = "zenoh::net::routing::interceptor::access_control";

static LOG: OnceLock<Mutex<RateLimitedLog>> = OnceLock::new();
static WARNINGS: OnceLock<Mutex<RateLimitedLog>> = OnceLock::new();
static REFUSED: AtomicU64 = AtomicU64::new(0);
/// The certificate names seen per zenoh id (zenoh names the certificate only in its first
/// decision about a link, the cached ones name the zenoh id alone); bounded.
static NAMES: Mutex<BTreeMap<String, String>> = Mutex::new(BTreeMap::new());
const MAX_NAMES: usize = 64;

thread_local! {
    /// The key expression whose permissions zenoh is computing on this thread, all kinds of
    /// message at once, for its cache: those decisions refuse nothing yet.
    static CACHING: RefCell<Option<(String, bool)>> = const { RefCell::new(None) };
}

/// Starts logging the access control's refusals as "strata `who`: access control refused
/// …". Once per process; later calls do nothing.
pub fn install(who: &str) {
    let _ = WARNINGS.set(Mutex::new(RateLimitedLog::new(&format!("strata {who}"), "zenoh warnings")));
    if LOG
        .set(Mutex::new(RateLimitedLog::new(&format!("strata {who}"), "refused by access control")))
        .is_ok()
    {
        // Another global subscriber (none in Strata's binaries) would keep this one out;
        // refusals are then only counted by zenoh.
        let _ = tracing::subscriber::set_global_default(tracing_subscriber::registry().with(Refusals));
    }
}

/// Refusals seen so far by this process's access control.
pub fn refused_total() -> u64 {
    REFUSED.load(Ordering::Relaxed)
}

/// What one of zenoh's access-control lines says.
#[derive(Debug, PartialEq)]
enum Line {
    /// It starts computing every permission of a key expression for its cache.
    Caching(String),
    /// A decision (`cached`: a cached one) to refuse a message, or to let it in: the
    /// peer's zenoh id, the certificate name if the line gives it, the message kind, the
    /// key expression.
    Decision { refused: bool, zid: String, name: Option<String>, kind: &'static str, key: String, cached: bool },
}

fn read_line(message: &str) -> Option<Line> {
    if let Some(rest) = message.split_once("caching permissions for `").map(|(_, r)| r) {
        return Some(Line::Caching(rest.split('`').next().unwrap_or_default().to_owned()));
    }
    let (refused, (zid, kind, key)) = match refusal_parts(message) {
        Some(parts) => (true, parts),
        None => (false, decision_parts(message, " is authorized to ")?),
    };
    let name = message
        .split_once("CertCommonName(")
        .and_then(|(_, r)| r.split_once(')'))
        .map(|(n, _)| n.to_owned());
    Some(Line::Decision { refused, zid, name, kind, key, cached: message.starts_with("Using cached result: ") })
}

/// (zenoh id, message kind, key expression) of a refusal.
fn refusal_parts(message: &str) -> Option<(String, &'static str, String)> {
    // A link whose certificate matches no subject: everything it sends is denied.
    if message.contains(" did not match any configured ACL subject") {
        let zid = message.split(' ').next().unwrap_or_default().to_owned();
        return Some((zid, "any message", String::new()));
    }
    decision_parts(message, " is unauthorized to ")
}

/// (zenoh id, message kind, key expression) of a decision worded `verb`.
fn decision_parts(message: &str, verb: &str) -> Option<(String, &'static str, String)> {
    let (who, rest) = message.split_once(verb)?;
    let who = who.strip_prefix("Using cached result: ").unwrap_or(who);
    // "7f3a… on task/circle+…" (first decision) or "7f3a…" (cached): the zenoh id alone
    // keys the count, so both land on one line.
    let zid = who.split(" on ").next().unwrap_or(who).to_owned();
    let kinds = [
        ("Liveliness Token", "liveliness token"),
        ("Liveliness Subscriber", "liveliness subscriber"),
        ("Liveliness Query", "liveliness query"),
        ("Subscriber", "subscriber"),
        ("Queryable", "queryable"),
        ("Query", "query"),
        ("Reply", "reply"),
        ("Delete", "delete"),
        ("Put", "put"),
        ("any message", "any message"),
    ];
    let kind = kinds.iter().find(|(spelled, _)| rest.contains(spelled)).map_or("other", |(_, k)| *k);
    let key = rest.rsplit_once(" on ").map_or("", |(_, k)| k).to_owned();
    Some((zid, kind, key))
}

/// A line that is a refusal of a message: (who and key, kind, the line to log).
///
/// zenoh fills its cache for a key expression by deciding every kind of message at once,
/// in a fixed order ending with liveliness subscribers, before any message of that key is
/// decided: those decisions refuse nothing. A decision on another key, of another kind
/// after the last, or from the cache ends the computation.
fn refusal_of(line: Line) -> Option<(String, &'static str, String)> {
    const LAST: &str = "liveliness subscriber";
    let Line::Decision { refused, zid, name, kind, key, cached } = line else {
        if let Line::Caching(key) = line {
            CACHING.with(|c| *c.borrow_mut() = Some((key, false)));
        }
        return None;
    };
    let computing = CACHING.with(|c| {
        let mut c = c.borrow_mut();
        match c.as_mut() {
            Some((k, last)) if !cached && *k == key && !(*last && kind != LAST) => {
                *last |= kind == LAST;
                true
            }
            _ => {
                *c = None;
                false
            }
        }
    });
    let mut names = NAMES.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(n) = &name {
        if names.len() < MAX_NAMES || names.contains_key(&zid) {
            names.insert(zid.clone(), n.clone());
        }
    }
    if computing || !refused {
        return None;
    }
    let who = match names.get(&zid) {
        Some(n) => format!("{n} (zenoh id {zid})"),
        None => format!("zenoh id {zid}"),
    };
    let on = if key.is_empty() { String::new() } else { format!(" on {key}") };
    Some((format!("{who}{on}"), kind, format!("{who}: {kind}{on}")))
}

/// Access control at every level; the rest of zenoh at WARN and above, or at the level
/// `STRATA_ZENOH_LOG` names (`error`, `warn`, `info`, `debug`, `trace`), for debugging.
fn wanted(metadata: &Metadata<'_>) -> bool {
    static LEVEL: OnceLock<tracing::Level> = OnceLock::new();
    let level = LEVEL.get_or_init(|| std::env::var("STRATA_ZENOH_LOG").ok().and_then(|l| l.parse().ok()).unwrap_or(tracing::Level::WARN));
    let target = metadata.target();
    target.starts_with(TARGET) || (target.starts_with("zenoh") && metadata.level() <= level)
}

struct Refusals;

/// The `message` field of an event, formatted.
struct MessageText(String);

impl Visit for MessageText {
    fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            self.0 = format!("{value:?}");
        }
    }
}

impl<S: Subscriber> Layer<S> for Refusals {
    fn register_callsite(&self, metadata: &'static Metadata<'static>) -> Interest {
        if wanted(metadata) {
            Interest::always()
        } else {
            Interest::never()
        }
    }

    fn enabled(&self, metadata: &Metadata<'_>, _: Context<'_, S>) -> bool {
        wanted(metadata)
    }

    fn on_event(&self, event: &Event<'_>, _: Context<'_, S>) {
        let mut text = MessageText(String::new());
        event.record(&mut text);
        if !event.metadata().target().starts_with(TARGET) {
            // zenoh's own warnings and errors: links lost, refused handshakes. Every line
            // when asked for with STRATA_ZENOH_LOG, stamped with the wall clock (Unix
            // seconds) so that the logs of several hosts line up.
            if std::env::var_os("STRATA_ZENOH_LOG").is_some() {
                let at = strata_bus::unix_time_ns() as f64 / 1e9;
                eprintln!("zenoh {} [{at:.3}] {}: {}", event.metadata().level(), event.metadata().target(), text.0);
            } else if let Some(log) = WARNINGS.get() {
                let now = Instant::now();
                let mut log = log.lock().unwrap_or_else(|e| e.into_inner());
                log.log(now, event.metadata().target(), "warning", || format!("zenoh: {}", text.0));
                log.flush(now);
            }
            return;
        }
        // Lines that are neither (permissions granted, links made) leave the cache
        // computation in course: zenoh logs a grant per subject inside it too.
        let Some(line) = read_line(&text.0) else { return };
        let Some((source, kind, what)) = refusal_of(line) else { return };
        REFUSED.fetch_add(1, Ordering::Relaxed);
        if let Some(log) = LOG.get() {
            let now = Instant::now();
            let mut log = log.lock().unwrap_or_else(|e| e.into_inner());
            log.log(now, &source, kind, || format!("access control refused: {what}"));
            log.flush(now);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zenohs_refusals_are_read_and_its_permissions_are_not() {
        let first = "7f3a on Interface(lo)+CertCommonName(task/circle)+Transport(Tls)+7f3a is unauthorized to Put (ingress) on strata/lwr/command";
        assert_eq!(
            read_line(first),
            Some(Line::Decision {
                refused: true,
                zid: "7f3a".into(),
                name: Some("task/circle".into()),
                kind: "put",
                key: "strata/lwr/command".into(),
                cached: false
            })
        );
        let cached = "Using cached result: 7f3a is unauthorized to Declare Liveliness Subscriber (ingress) on strata/lwr/alive/**";
        assert_eq!(
            read_line(cached),
            Some(Line::Decision {
                refused: true,
                zid: "7f3a".into(),
                name: None,
                kind: "liveliness subscriber",
                key: "strata/lwr/alive/**".into(),
                cached: true
            })
        );
        let token = "7f3a on x is unauthorized to Declare/Undeclare Liveliness Token (ingress) on strata/lwr/alive/combiner/main";
        assert!(matches!(read_line(token), Some(Line::Decision { refused: true, kind: "liveliness token", .. })));
        let query = "7f3a on x is unauthorized to Query (ingress) on strata/lwr/launch/add-task";
        assert!(matches!(read_line(query), Some(Line::Decision { refused: true, kind: "query", .. })));
        let stranger = "7f3a did not match any configured ACL subject. Default permission `Deny` will be applied on all messages";
        assert!(matches!(read_line(stranger), Some(Line::Decision { refused: true, kind: "any message", .. })));
        assert_eq!(read_line("ACL (ingress): caching permissions for `strata/lwr/command` ..."), Some(Line::Caching("strata/lwr/command".into())));
        assert!(matches!(read_line("7f3a on x is authorized to Put (ingress) on strata/lwr/tasks/x"), Some(Line::Decision { refused: false, .. })));
        assert!(matches!(
            read_line("Using cached result: 7f3a is authorized to Put (ingress) on k"),
            Some(Line::Decision { refused: false, cached: true, .. })
        ));
        assert_eq!(read_line("Access control is enabled"), None);
    }

    /// The decisions zenoh takes to fill its cache for a key are no refusals; the decision
    /// on a message that follows is, and it names the certificate seen first.
    #[test]
    fn a_cache_computation_refuses_nothing() {
        let on =
            |verb: &str, kind: &str, key: &str| format!("ab on Interface(lo)+CertCommonName(task/x)+Transport(Tls)+ab is {verb} to {kind} (ingress) on {key}");
        let command = "strata/lwr/command";
        let mut lines = vec!["ACL (ingress): caching permissions for `strata/lwr/command` ...".to_owned()];
        for kind in [
            "Query",
            "Reply",
            "Put",
            "Delete",
            "Declare/Undeclare Subscriber",
            "Declare/Undeclare Queryable",
            "Declare/Undeclare Liveliness Token",
            "Liveliness Query",
        ] {
            // One decision per subject: "everyone" has no grant, the task's own may.
            lines.push(on("unauthorized", kind, command));
            lines.push(on("authorized", kind, command));
        }
        lines.push(on("unauthorized", "Declare Liveliness Subscriber", command));
        lines.push(on("unauthorized", "Declare Liveliness Subscriber", command));
        // The messages: one decided without the cache, one with it, one on another key.
        lines.push(on("unauthorized", "Put", command));
        lines.push("Using cached result: ab is unauthorized to Put (ingress) on strata/lwr/command".to_owned());
        lines.push(on("unauthorized", "Put", "strata/lwr/state"));
        let refused: Vec<String> = lines.iter().filter_map(|l| refusal_of(read_line(l)?)).map(|r| r.2).collect();
        assert_eq!(
            refused,
            ["task/x (zenoh id ab): put on strata/lwr/command"; 2]
                .into_iter()
                .chain(["task/x (zenoh id ab): put on strata/lwr/state"])
                .collect::<Vec<_>>()
        );
    }
}
