//! The access-control policy of a set (docs/SECURITY.md): zenoh's `access_control`
//! section, the same for every node of the set, whose subjects are certificate common
//! names ([`Identity`]).
//!
//! zenoh applies a policy on the node that carries it, per link, to what comes in from
//! the linked node, identified by the common name of the certificate it presented. Each
//! message is therefore checked where it first enters another process: by the router for
//! its clients, by the hardware and the combiner for the peers linked to them directly.
//! The router passes on only what it let in, so what arrives from `router` is let in
//! whole. What a node sends is its own affair (every egress is allowed); what it may
//! receive is what this module lists, per role, and everything else is denied — puts,
//! subscriptions, liveliness, queryables, queries and replies alike.

use crate::Identity;
use serde_json::{json, Value};
use strata_bus::{Keys, Role};

/// Who may be in a set: the robot's name and the ids of its tasks and estimators
/// (including those that may be added while it runs: the policy of a running node
/// cannot change).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Members {
    pub robot: String,
    pub tasks: Vec<String>,
    pub estimators: Vec<String>,
}

impl Members {
    /// Every identity of the set, the router and the operator included, in a fixed order.
    pub fn identities(&self) -> Vec<Identity> {
        let mut ids = vec![Identity::Router, Identity::Hardware, Identity::Combiner, Identity::Launcher, Identity::Operator];
        ids.extend(self.tasks.iter().map(|t| Identity::Task(t.clone())));
        ids.extend(self.estimators.iter().map(|e| Identity::Estimator(e.clone())));
        ids
    }
}

/// zenoh's message kinds, as its configuration spells them.
const PUT: &str = "put";
const SUBSCRIBE: &str = "declare_subscriber";
const QUERY: &str = "query";
const QUERYABLE: &str = "declare_queryable";
const REPLY: &str = "reply";
const TOKEN: &str = "liveliness_token";
const WATCH: &str = "declare_liveliness_subscriber";
const LIVELINESS_QUERY: &str = "liveliness_query";
const ALL: [&str; 9] = [PUT, "delete", SUBSCRIBE, QUERY, QUERYABLE, REPLY, TOKEN, WATCH, LIVELINESS_QUERY];

/// What one identity may send into a node: (message kinds, key expressions) pairs.
fn grants(identity: &Identity, keys: &Keys) -> Vec<(Vec<&'static str>, Vec<String>)> {
    let alive_all = format!("{}/**", keys.alive_prefix());
    // Every component follows liveliness (who is in the set) and, but for the hardware,
    // asks for the Model.
    let mut g: Vec<(Vec<&'static str>, Vec<String>)> = vec![(vec![WATCH, LIVELINESS_QUERY], vec![alive_all])];
    if *identity != Identity::Hardware && *identity != Identity::Router {
        g.push((vec![QUERY], vec![keys.model()]));
    }
    match identity {
        Identity::Router => return vec![(ALL.to_vec(), vec!["**".to_owned()])],
        Identity::Hardware => {
            g.push((vec![PUT], vec![keys.state(), keys.truth()]));
            g.push((vec![SUBSCRIBE], vec![keys.command()]));
            g.push((vec![TOKEN], vec![keys.alive(Role::Hardware, "*")]));
            g.push((vec![QUERYABLE, REPLY], vec![keys.model(), keys.hardware("*")]));
        }
        Identity::Combiner => {
            g.push((vec![PUT], vec![keys.command(), keys.status(), keys.task_errors()]));
            g.push((vec![SUBSCRIBE], vec![keys.state(), keys.all_tasks()]));
            g.push((vec![TOKEN], vec![keys.alive(Role::Combiner, "*")]));
        }
        Identity::Task(id) => {
            g.push((vec![PUT], vec![keys.task(id)]));
            g.push((vec![SUBSCRIBE], vec![keys.state(), keys.constraint("*")]));
            g.push((vec![TOKEN], vec![keys.alive(Role::Task, id)]));
        }
        Identity::Estimator(id) => {
            g.push((vec![PUT], vec![keys.constraint(id)]));
            g.push((vec![SUBSCRIBE], vec![keys.state()]));
            g.push((vec![TOKEN], vec![keys.alive(Role::Estimator, id)]));
        }
        Identity::Launcher => {
            // It records every key of the robot and serves (and may ask) launch/*.
            g.push((vec![SUBSCRIBE], vec![keys.all()]));
            g.push((vec![QUERYABLE, REPLY, QUERY], vec![keys.launch("*")]));
        }
        Identity::Operator => {
            // `strata add-task` reads the Model and Status to say how a task joined.
            g.push((vec![SUBSCRIBE], vec![keys.status()]));
            g.push((vec![QUERY], vec![keys.launch("*"), keys.hardware("*")]));
        }
    }
    g
}

/// The rule id of one identity's grant `n`: `task/circle` → `task-circle-2`.
fn rule_id(identity: &Identity, n: usize) -> String {
    format!("{}-{n}", identity.common_name().replace('/', "-"))
}

/// The `access_control` section of every node of the set `members`: default deny; each
/// identity may send in what [`grants`] lists; every node may send out anything.
pub fn policy(members: &Members) -> Value {
    let keys = Keys::new(&members.robot);
    let identities = members.identities();
    let mut rules = vec![json!({ "id": "send", "messages": ALL, "flows": ["egress"], "permission": "allow", "key_exprs": ["**"] })];
    let mut subjects = vec![json!({ "id": "everyone", "cert_common_names": identities.iter().map(Identity::common_name).collect::<Vec<_>>() })];
    let mut policies = vec![json!({ "id": "send", "rules": ["send"], "subjects": ["everyone"] })];
    for identity in &identities {
        let cn = identity.common_name();
        let subject = cn.replace('/', "-");
        subjects.push(json!({ "id": subject, "cert_common_names": [cn] }));
        let mut ids = Vec::new();
        for (n, (messages, key_exprs)) in grants(identity, &keys).into_iter().enumerate() {
            let id = rule_id(identity, n);
            rules.push(json!({ "id": id, "messages": messages, "flows": ["ingress"], "permission": "allow", "key_exprs": key_exprs }));
            ids.push(id);
        }
        policies.push(json!({ "id": subject, "rules": ids, "subjects": [subject] }));
    }
    json!({ "enabled": true, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies })
}

/// [`policy`] as the text of `acl.json5`, with a header saying where it came from.
pub fn policy_text(members: &Members, source: &str) -> String {
    let body = serde_json::to_string_pretty(&policy(members)).expect("JSON values serialise");
    format!(
        "// The access control of every node of the set {source} (docs/SECURITY.md), made by `strata certs`.\n\
         // Subjects are certificate common names; everything not allowed here is denied.\n{body}\n"
    )
}

/// Whether `identity` may send `message` (a zenoh message kind, e.g. `put`) on the
/// concrete key `key` into a node carrying [`policy`]`(members)`: the policy as zenoh
/// reads it, for tests and for `strata certs --check`.
pub fn allows(members: &Members, identity: &Identity, message: &str, key: &str) -> bool {
    if !members.identities().contains(identity) {
        return false;
    }
    grants(identity, &Keys::new(&members.robot))
        .iter()
        .any(|(messages, key_exprs)| messages.contains(&message) && key_exprs.iter().any(|k| includes(k, key)))
}

/// Whether the key expression `pattern` (`*` one chunk, `**` any chunks) includes the
/// concrete key or key expression `key`.
fn includes(pattern: &str, key: &str) -> bool {
    fn chunks<'a>(p: &[&'a str], k: &[&'a str]) -> bool {
        match (p.first(), k.first()) {
            (None, None) => true,
            (Some(&"**"), _) => chunks(&p[1..], k) || (!k.is_empty() && chunks(p, &k[1..])),
            (Some(&"*"), Some(&kc)) => kc != "**" && chunks(&p[1..], &k[1..]),
            (Some(pc), Some(kc)) => pc == kc && chunks(&p[1..], &k[1..]),
            _ => false,
        }
    }
    let p: Vec<&str> = pattern.split('/').collect();
    let k: Vec<&str> = key.split('/').collect();
    chunks(&p, &k)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn members() -> Members {
        Members { robot: "lwr".into(), tasks: vec!["circle".into(), "wrench_x".into()], estimators: vec!["door".into()] }
    }

    #[test]
    fn key_expression_inclusion() {
        assert!(includes("strata/lwr/tasks/*", "strata/lwr/tasks/circle"));
        assert!(includes("strata/lwr/tasks/*", "strata/lwr/tasks/*"));
        assert!(!includes("strata/lwr/tasks/*", "strata/lwr/tasks/**"));
        assert!(!includes("strata/lwr/tasks/*", "strata/lwr/tasks/a/b"));
        assert!(includes("strata/lwr/**", "strata/lwr/tasks/a/b"));
        assert!(includes("strata/lwr/**", "strata/lwr"));
        assert!(includes("**", "strata/lwr/command"));
        assert!(!includes("strata/lwr/state", "strata/lwr/command"));
    }

    /// The table of docs/SECURITY.md: only the hardware publishes State, only the
    /// combiner commands, a task only under its own id, only operator and launcher ask
    /// launch/*.
    #[test]
    fn each_role_sends_only_its_own_keys() {
        let m = members();
        let task = Identity::Task("circle".into());
        let cases: &[(&Identity, &str, &str, bool)] = &[
            (&Identity::Hardware, PUT, "strata/lwr/state", true),
            (&Identity::Combiner, PUT, "strata/lwr/state", false),
            (&task, PUT, "strata/lwr/state", false),
            (&Identity::Combiner, PUT, "strata/lwr/command", true),
            (&task, PUT, "strata/lwr/command", false),
            (&Identity::Launcher, PUT, "strata/lwr/command", false),
            (&Identity::Combiner, PUT, "strata/lwr/task_errors", true),
            (&task, PUT, "strata/lwr/task_errors", false),
            (&Identity::Launcher, SUBSCRIBE, "strata/lwr/task_errors", true),
            (&task, PUT, "strata/lwr/tasks/circle", true),
            (&task, PUT, "strata/lwr/tasks/wrench_x", false),
            (&task, TOKEN, "strata/lwr/alive/task/circle", true),
            (&task, TOKEN, "strata/lwr/alive/task/wrench_x", false),
            (&task, TOKEN, "strata/lwr/alive/combiner/main", false),
            (&Identity::Combiner, TOKEN, "strata/lwr/alive/combiner/main", true),
            (&task, QUERY, "strata/lwr/launch/add-task", false),
            (&Identity::Operator, QUERY, "strata/lwr/launch/add-task", true),
            (&Identity::Launcher, QUERYABLE, "strata/lwr/launch/add-task", true),
            (&task, QUERYABLE, "strata/lwr/launch/add-task", false),
            (&task, QUERYABLE, "strata/lwr/model", false),
            (&Identity::Hardware, QUERYABLE, "strata/lwr/model", true),
            (&Identity::Hardware, QUERYABLE, "strata/lwr/hardware/recover", true),
            (&Identity::Operator, QUERY, "strata/lwr/hardware/recover", true),
            (&task, QUERY, "strata/lwr/hardware/recover", false),
            (&Identity::Combiner, QUERY, "strata/lwr/hardware/recover", false),
            (&task, REPLY, "strata/lwr/model", false),
            (&task, QUERY, "strata/lwr/model", true),
            (&task, SUBSCRIBE, "strata/lwr/state", true),
            (&task, SUBSCRIBE, "strata/lwr/command", false),
            (&task, SUBSCRIBE, "strata/lwr/tasks/*", false),
            (&Identity::Combiner, SUBSCRIBE, "strata/lwr/tasks/*", true),
            (&Identity::Estimator("door".into()), PUT, "strata/lwr/constraint/door", true),
            (&Identity::Estimator("door".into()), PUT, "strata/lwr/constraint/other", false),
            (&task, "delete", "strata/lwr/tasks/circle", false),
            // Another robot's keys are nobody's but the router's.
            (&Identity::Hardware, PUT, "strata/other/state", false),
            (&Identity::Router, PUT, "strata/lwr/command", true),
            // An identity outside the set has nothing.
            (&Identity::Task("stranger".into()), PUT, "strata/lwr/tasks/stranger", false),
        ];
        for (identity, message, key, expected) in cases {
            assert_eq!(allows(&m, identity, message, key), *expected, "{identity} {message} {key}");
        }
    }

    #[test]
    fn the_policy_names_every_identity_once_and_denies_by_default() {
        let p = policy(&members());
        assert_eq!(p["default_permission"], "deny");
        let subjects = p["subjects"].as_array().unwrap();
        let everyone = subjects[0]["cert_common_names"].as_array().unwrap();
        assert_eq!(everyone.len(), members().identities().len());
        // Every rule a policy names exists, and every ingress rule is someone's.
        let rules: Vec<&str> = p["rules"].as_array().unwrap().iter().map(|r| r["id"].as_str().unwrap()).collect();
        for policy in p["policies"].as_array().unwrap() {
            for r in policy["rules"].as_array().unwrap() {
                assert!(rules.contains(&r.as_str().unwrap()), "{r}");
            }
        }
        let text = policy_text(&members(), "deploy/x.toml");
        assert!(text.starts_with("// The access control"));
    }
}
