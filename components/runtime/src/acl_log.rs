//! The access control's refusals in the node's log (docs/SECURITY.md).
//!
//! zenoh drops what its access control denies and says so only in its own trace output.
//! A secure node installs [`install`]: a `tracing` layer that listens to zenoh's
//! access-control module alone and turns each refusal into a line of this node's log
//! through a [`RateLimitedLog`] — the first of each kind (peer and key, message kind) in
//! full, then one summary a second — so that a hostile peer is visible and cannot flood
//! it.

use crate::RateLimitedLog;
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
static REFUSED: AtomicU64 = AtomicU64::new(0);

/// Starts logging the access control's refusals as "strata `who`: access control refused
/// …". Once per process; later calls do nothing.
pub fn install(who: &str) {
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

/// A refusal as zenoh words it: who (zenoh id and, the first time, the certificate it
/// presented), the message kind and the key. `None` for anything else it logs.
fn refusal(message: &str) -> Option<(String, &'static str)> {
    let (who, kind, key) = refusal_parts(message)?;
    Some((if key.is_empty() { who } else { format!("{who} → {key}") }, kind))
}

/// (zenoh id, message kind, key expression) of a refusal.
fn refusal_parts(message: &str) -> Option<(String, &'static str, String)> {
    let (who, rest) = message.split_once(" is unauthorized to ").or_else(|| {
        // A link whose certificate matches no subject: everything it sends is denied.
        message.split_once(" did not match any configured ACL subject").map(|(who, _)| (who, "any message"))
    })?;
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
        if metadata.target().starts_with(TARGET) {
            Interest::always()
        } else {
            Interest::never()
        }
    }

    fn enabled(&self, metadata: &Metadata<'_>, _: Context<'_, S>) -> bool {
        metadata.target().starts_with(TARGET)
    }

    fn on_event(&self, event: &Event<'_>, _: Context<'_, S>) {
        let mut text = MessageText(String::new());
        event.record(&mut text);
        let Some((zid, kind)) = refusal(&text.0) else { return };
        REFUSED.fetch_add(1, Ordering::Relaxed);
        if let Some(log) = LOG.get() {
            let now = Instant::now();
            let mut log = log.lock().unwrap_or_else(|e| e.into_inner());
            log.log(now, &zid, kind, || format!("access control refused: {}", text.0));
            log.flush(now);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zenohs_refusals_are_read_and_its_permissions_are_not() {
        let first = "7f3a on task/circle+Tls is unauthorized to Put (ingress) on strata/lwr/command";
        assert_eq!(refusal(first), Some(("7f3a → strata/lwr/command".to_owned(), "put")));
        let cached = "Using cached result: 7f3a is unauthorized to Declare Liveliness Subscriber (ingress) on strata/lwr/alive/**";
        assert_eq!(refusal(cached), Some(("7f3a → strata/lwr/alive/**".to_owned(), "liveliness subscriber")));
        let token = "7f3a on x is unauthorized to Declare/Undeclare Liveliness Token (ingress) on strata/lwr/alive/combiner/main";
        assert_eq!(refusal(token), Some(("7f3a → strata/lwr/alive/combiner/main".to_owned(), "liveliness token")));
        let query = "7f3a on x is unauthorized to Query (ingress) on strata/lwr/launch/add-task";
        assert_eq!(refusal(query).map(|r| r.1), Some("query"));
        let stranger = "7f3a did not match any configured ACL subject. Default permission `Deny` will be applied on all messages";
        assert_eq!(refusal(stranger), Some(("7f3a".to_owned(), "any message")));
        assert_eq!(refusal("7f3a on x is authorized to Put (ingress) on strata/lwr/tasks/x"), None);
        assert_eq!(refusal("Using cached result: 7f3a is authorized to Put (ingress) on k"), None);
    }
}
