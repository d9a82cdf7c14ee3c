//! A deploy file's `[security]`, `[hosts]` and `[placement]` (docs/SECURITY.md,
//! docs/ARCHITECTURE.md §5): whether the set runs in the secure profile, which task ids
//! may join it later, and on which host each component runs.
//!
//! ```toml
//! [security]
//! secure = true                 # what `strata run --secure` does
//! joinable_tasks = ["wipe"]     # ids `strata add-task` may add while the set runs
//!
//! [hosts]
//! hub = { address = "10.77.0.1" }
//! arm = { address = "10.77.0.2" }
//! ops = { address = "10.77.0.3", router = "tls/10.77.0.1:17447" }   # through a proxy
//!
//! [placement]
//! router = "hub"
//! hardware = "arm"              # combiner and estimator default to it; `strata run` runs there
//! tasks = "ops"                 # every task; `task = { circle = "arm" }` for one
//! ```

use serde::Deserialize;
use std::collections::BTreeMap;
use strata_runtime::line_of;
use toml::Spanned;

/// The port the router listens on, on its host, when the set runs across hosts.
pub const ROUTER_PORT: u16 = 7447;

/// `[security]`.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Security {
    /// Run in the secure profile (`--secure` does the same).
    pub secure: bool,
    /// Task ids that `strata add-task` may add while the set runs: every node's access
    /// control is fixed when it starts, so an id not named here (nor in a `[[task]]`)
    /// can never join a secure set.
    pub joinable_tasks: Vec<String>,
}

/// One host of a set that runs across hosts.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Host {
    pub name: String,
    /// The address its listening components bind and that the others dial (an IP
    /// address or a DNS name; every certificate names it).
    pub address: String,
    /// How this host's components reach the router, when not directly (a proxy, a port
    /// forward): an endpoint such as `tls/10.77.0.1:17447`.
    pub router: Option<String>,
}

/// Where each component runs.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Placement {
    pub hosts: Vec<Host>,
    pub router: String,
    pub hardware: String,
    pub combiner: String,
    pub estimator: String,
    /// The host of every task not in `task`.
    pub tasks: String,
    /// Hosts of single tasks, by id.
    pub task: BTreeMap<String, String>,
}

impl Placement {
    /// The host named `name`.
    pub fn host(&self, name: &str) -> Option<&Host> {
        self.hosts.iter().find(|h| h.name == name)
    }

    /// The host of task `id`.
    pub fn task_host(&self, id: &str) -> &str {
        self.task.get(id).unwrap_or(&self.tasks)
    }

    /// The router's endpoint as seen from host `from`.
    pub fn router_endpoint(&self, from: &str, scheme: &str) -> String {
        match self.host(from).and_then(|h| h.router.clone()) {
            Some(e) => e,
            None => format!("{scheme}/{}:{ROUTER_PORT}", self.host(&self.router).map_or("", |h| h.address.as_str())),
        }
    }

    /// Every address of the set: the names its certificates carry.
    pub fn addresses(&self) -> Vec<String> {
        self.hosts.iter().map(|h| h.address.clone()).collect()
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSecurity {
    #[serde(default)]
    secure: bool,
    #[serde(default)]
    joinable_tasks: Vec<Spanned<String>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawHost {
    address: Spanned<String>,
    #[serde(default)]
    router: Option<Spanned<String>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawPlacement {
    router: Option<Spanned<String>>,
    hardware: Option<Spanned<String>>,
    combiner: Option<Spanned<String>>,
    estimator: Option<Spanned<String>>,
    tasks: Option<Spanned<String>>,
    #[serde(default)]
    task: BTreeMap<String, Spanned<String>>,
}

#[derive(Deserialize)]
struct RawRoot {
    #[serde(default)]
    security: Option<RawSecurity>,
    #[serde(default)]
    hosts: Option<BTreeMap<String, Spanned<RawHost>>>,
    #[serde(default)]
    placement: Option<Spanned<RawPlacement>>,
}

/// `[security]`, `[hosts]` and `[placement]` of the deploy file `file` (text `text`),
/// whose tasks are `task_ids`. Errors are `FILE:LINE: key: message`.
pub fn parse(file: &str, text: &str, task_ids: &[String]) -> Result<(Security, Option<Placement>), String> {
    let at = |start: usize, key: &str, msg: String| format!("{file}:{}: {key}: {msg}", line_of(text, start));
    let root: RawRoot = toml::from_str(text).map_err(|e| match e.span() {
        Some(s) => format!("{file}:{}: {}", line_of(text, s.start), e.message().trim()),
        None => format!("{file}: {}", e.message().trim()),
    })?;
    let mut security = Security::default();
    if let Some(s) = root.security {
        security.secure = s.secure;
        for id in &s.joinable_tasks {
            strata_bus::keys::check_id(id.get_ref()).map_err(|e| at(id.span().start, "security.joinable_tasks", e))?;
            if task_ids.contains(id.get_ref()) || security.joinable_tasks.contains(id.get_ref()) {
                return Err(at(id.span().start, "security.joinable_tasks", format!("'{}' is named twice (every [[task]] may join already)", id.get_ref())));
            }
            security.joinable_tasks.push(id.get_ref().clone());
        }
    }
    let (hosts, placement) = match (root.hosts, root.placement) {
        (None, None) => return Ok((security, None)),
        (Some(_), None) => {
            return Err(format!("{file}: placement: missing: a set with [hosts] says where each component runs ([placement] router, hardware, tasks …)"))
        }
        (None, Some(p)) => return Err(at(p.span().start, "placement", "no [hosts] to place components on".into())),
        (Some(h), Some(p)) => (h, p),
    };
    let mut list = Vec::new();
    for (name, h) in &hosts {
        strata_bus::keys::check_id(name).map_err(|e| at(h.span().start, &format!("hosts.{name}"), e))?;
        let h = h.get_ref();
        let address = h.address.get_ref();
        if address.is_empty() || address.contains(['/', ' ', '[', ']']) {
            return Err(at(h.address.span().start, &format!("hosts.{name}.address"), format!("'{address}': expected an IP address or a host name")));
        }
        if let Some(r) = &h.router {
            if !r.get_ref().contains('/') {
                return Err(at(r.span().start, &format!("hosts.{name}.router"), format!("'{}': expected an endpoint such as tls/10.0.0.1:7447", r.get_ref())));
            }
        }
        list.push(Host { name: name.clone(), address: address.clone(), router: h.router.as_ref().map(|r| r.get_ref().clone()) });
    }
    let p = placement.get_ref();
    let known = |v: &Spanned<String>, key: &str| -> Result<String, String> {
        if hosts.contains_key(v.get_ref()) {
            Ok(v.get_ref().clone())
        } else {
            let names: Vec<&str> = hosts.keys().map(String::as_str).collect();
            Err(at(v.span().start, &format!("placement.{key}"), format!("'{}' is not a host (hosts: {})", v.get_ref(), names.join(", "))))
        }
    };
    let required = |v: &Option<Spanned<String>>, key: &str| match v {
        Some(v) => known(v, key),
        None => Err(at(placement.span().start, "placement", format!("{key}: missing (required)"))),
    };
    let router = required(&p.router, "router")?;
    let hardware = required(&p.hardware, "hardware")?;
    let or_hardware = |v: &Option<Spanned<String>>, key: &str| v.as_ref().map_or(Ok(hardware.clone()), |v| known(v, key));
    let mut task = BTreeMap::new();
    for (id, h) in &p.task {
        if !task_ids.contains(id) && !security.joinable_tasks.contains(id) {
            return Err(at(h.span().start, &format!("placement.task.{id}"), format!("'{id}' is no task of the set")));
        }
        task.insert(id.clone(), known(h, &format!("task.{id}"))?);
    }
    let placement = Placement {
        combiner: or_hardware(&p.combiner, "combiner")?,
        estimator: or_hardware(&p.estimator, "estimator")?,
        tasks: or_hardware(&p.tasks, "tasks")?,
        hosts: list,
        router,
        hardware,
        task,
    };
    Ok((security, Some(placement)))
}

#[cfg(test)]
mod tests {
    use super::*;

    const HOSTS: &str = r#"
[hosts]
hub = { address = "10.77.0.1" }
arm = { address = "10.77.0.2" }
ops = { address = "10.77.0.3", router = "tls/10.77.0.1:17447" }

[placement]
router = "hub"
hardware = "arm"
tasks = "ops"
task = { circle = "arm" }
"#;

    fn ids() -> Vec<String> {
        vec!["circle".into(), "wrench_x".into()]
    }

    #[test]
    fn hosts_and_defaults() {
        let (security, p) = parse("d.toml", HOSTS, &ids()).unwrap();
        assert_eq!(security, Security::default());
        let p = p.unwrap();
        assert_eq!((p.combiner.as_str(), p.estimator.as_str()), ("arm", "arm"));
        assert_eq!(p.task_host("circle"), "arm");
        assert_eq!(p.task_host("wrench_x"), "ops");
        assert_eq!(p.router_endpoint("arm", "tls"), "tls/10.77.0.1:7447");
        assert_eq!(p.router_endpoint("ops", "tls"), "tls/10.77.0.1:17447");
        assert_eq!(p.addresses(), ["10.77.0.2", "10.77.0.1", "10.77.0.3"]);
    }

    #[test]
    fn security_section() {
        let text = "[security]\nsecure = true\njoinable_tasks = [\"wipe\"]\n";
        let (s, p) = parse("d.toml", text, &ids()).unwrap();
        assert!(s.secure && p.is_none());
        assert_eq!(s.joinable_tasks, ["wipe"]);
    }

    /// Each mistake is named with its file, line and key.
    #[test]
    fn mistakes_name_file_line_and_key() {
        let cases = [
            ("[security]\njoinable_tasks = [\"circle\"]\n", "d.toml:2: security.joinable_tasks: 'circle' is named twice"),
            ("[security]\njoinable_tasks = [\"a/b\"]\n", "d.toml:2: security.joinable_tasks: id 'a/b' contains '/'"),
            ("[security]\nsecure = 1\n", "d.toml:2: invalid type"),
            ("[hosts]\nhub = { address = \"10.0.0.1\" }\n", "d.toml: placement: missing"),
            ("[placement]\nrouter = \"hub\"\n", "d.toml:1: placement: no [hosts]"),
            ("[hosts]\nhub = { address = \"10.0.0.1\" }\n[placement]\nrouter = \"hub\"\n", "d.toml:3: placement: hardware: missing"),
            (
                "[hosts]\nhub = { address = \"10.0.0.1\" }\n[placement]\nrouter = \"hub\"\nhardware = \"arm\"\n",
                "d.toml:5: placement.hardware: 'arm' is not a host (hosts: hub)",
            ),
            (
                "[hosts]\nhub = { address = \"tcp/10.0.0.1\" }\n[placement]\nrouter = \"hub\"\nhardware = \"hub\"\n",
                "d.toml:2: hosts.hub.address: 'tcp/10.0.0.1': expected",
            ),
            ("[hosts]\nhub = { address = \"h\", router = \"h:1\" }\n[placement]\nrouter = \"hub\"\nhardware = \"hub\"\n", "d.toml:2: hosts.hub.router: 'h:1'"),
            (
                "[hosts]\nhub = { address = \"h\" }\n[placement]\nrouter = \"hub\"\nhardware = \"hub\"\ntask = { nope = \"hub\" }\n",
                "d.toml:6: placement.task.nope: 'nope' is no task",
            ),
            ("[hosts]\nhub = { address = \"h\", port = 1 }\n", "d.toml:2: unknown field `port`"),
        ];
        for (text, expected) in cases {
            let e = parse("d.toml", text, &ids()).unwrap_err();
            assert!(e.starts_with(expected), "{text:?}\n  gave {e}\n  expected {expected}");
        }
    }
}
