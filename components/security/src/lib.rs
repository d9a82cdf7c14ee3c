//! # strata-security
//!
//! Strata's secure profile (docs/SECURITY.md): every component holds its own key and a
//! certificate from the set's CA whose common name says what it is ([`Identity`]:
//! `hardware`, `combiner`, `task/<id>`, …); every link is mutual TLS; and every node
//! carries the same access-control policy ([`acl`]), whose subjects are those common
//! names — never zenoh ids, which any peer may claim.
//!
//! A certificate directory (`strata certs --out DIR`) holds:
//!
//! | file | what |
//! |---|---|
//! | `ca.crt`, `ca.key` | the set's CA (the key stays where certificates are made) |
//! | `<cn>.crt`, `<cn>.key` | one identity, e.g. `hardware.crt`, `task/circle.key` |
//! | `acl.json5` | the set's access control (zenoh's `access_control` section) |

pub mod acl;
pub mod certs;

use std::fmt;
use std::path::{Path, PathBuf};

/// What a certificate says its holder is: its common name.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Identity {
    /// The zenoh router (`strata router`).
    Router,
    /// The robot or its simulator.
    Hardware,
    /// The combiner.
    Combiner,
    /// `strata run`: observes, records, serves launch/*.
    Launcher,
    /// A person's tools: `strata add-task`, `strata remove-task`.
    Operator,
    /// One subtask, by id.
    Task(String),
    /// One constraint estimator, by id.
    Estimator(String),
}

impl Identity {
    /// The certificate's common name: `router`, `hardware`, `combiner`, `launcher`,
    /// `operator`, `task/<id>`, `estimator/<id>`.
    pub fn common_name(&self) -> String {
        match self {
            Identity::Router => "router".into(),
            Identity::Hardware => "hardware".into(),
            Identity::Combiner => "combiner".into(),
            Identity::Launcher => "launcher".into(),
            Identity::Operator => "operator".into(),
            Identity::Task(id) => format!("task/{id}"),
            Identity::Estimator(id) => format!("estimator/{id}"),
        }
    }

    /// The identity of a common name, or why it names none.
    pub fn parse(cn: &str) -> Result<Identity, String> {
        let simple = match cn {
            "router" => Some(Identity::Router),
            "hardware" => Some(Identity::Hardware),
            "combiner" => Some(Identity::Combiner),
            "launcher" => Some(Identity::Launcher),
            "operator" => Some(Identity::Operator),
            _ => None,
        };
        if let Some(i) = simple {
            return Ok(i);
        }
        let with_id = |id: &str, make: fn(String) -> Identity| {
            strata_bus::keys::check_id(id)
                .map(|()| make(id.to_owned()))
                .map_err(|e| format!("identity '{cn}': {e}"))
        };
        match cn.split_once('/') {
            Some(("task", id)) => with_id(id, Identity::Task),
            Some(("estimator", id)) => with_id(id, Identity::Estimator),
            _ => Err(format!("identity '{cn}': expected router, hardware, combiner, launcher, operator, task/<id> or estimator/<id>")),
        }
    }
}

impl fmt::Display for Identity {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.common_name())
    }
}

/// The files of a certificate directory.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CertDir {
    pub dir: PathBuf,
}

impl CertDir {
    pub fn new(dir: &Path) -> Self {
        CertDir { dir: dir.to_owned() }
    }
    /// The CA's certificate, which every node trusts.
    pub fn ca_cert(&self) -> PathBuf {
        self.dir.join("ca.crt")
    }
    /// The CA's key: only where certificates are made.
    pub fn ca_key(&self) -> PathBuf {
        self.dir.join("ca.key")
    }
    /// `identity`'s certificate (`task/circle` → `DIR/task/circle.crt`).
    pub fn cert(&self, identity: &Identity) -> PathBuf {
        self.dir.join(format!("{}.crt", identity.common_name()))
    }
    /// `identity`'s private key.
    pub fn key(&self, identity: &Identity) -> PathBuf {
        self.dir.join(format!("{}.key", identity.common_name()))
    }
    /// The set's access control.
    pub fn acl(&self) -> PathBuf {
        self.dir.join("acl.json5")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn common_names_parse_back() {
        for i in [
            Identity::Router,
            Identity::Hardware,
            Identity::Combiner,
            Identity::Launcher,
            Identity::Operator,
            Identity::Task("circle".into()),
            Identity::Estimator("door".into()),
        ] {
            assert_eq!(Identity::parse(&i.common_name()), Ok(i));
        }
        for bad in ["", "task/", "task/a/b", "task/a*", "robot", "estimator"] {
            assert!(Identity::parse(bad).is_err(), "{bad} parsed");
        }
    }
}
