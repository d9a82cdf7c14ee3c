//! `strata run --secure` (docs/SECURITY.md): the certificate directory of the run, its
//! access control, and the options every child gets.
//!
//! The access control is made from the deploy file at every start (one place for each
//! fact: who is in the set is the deploy file's); the certificates are made where the
//! directory holds the CA's key and only checked where it does not (a host that was
//! given its own identities only).

use crate::deploy::Deploy;
use std::path::{Path, PathBuf};
use strata_security::acl::{policy_text, Members};
use strata_security::{certs, CertDir, Identity};

/// `DIR/security`: the certificate directory of the secure run in DIR, for
/// `strata add-task --run DIR`.
pub fn security_file(out: &Path) -> PathBuf {
    out.join("security")
}

/// Who may be in `set`: its tasks and the ids it lets join later, its estimator.
pub fn members(set: &Deploy) -> Members {
    let mut tasks: Vec<String> = set.tasks.iter().map(|t| t.id.clone()).collect();
    tasks.extend(set.security.joinable_tasks.iter().cloned());
    Members { robot: set.robot_name.clone(), tasks, estimators: set.estimator.iter().map(|(id, _)| id.clone()).collect() }
}

/// The names every certificate carries besides loopback: the set's host addresses.
pub fn hosts(set: &Deploy) -> Vec<String> {
    set.placement.as_ref().map(|p| p.addresses()).unwrap_or_default()
}

/// Makes `dir` ready for the identities in `needed`: with the CA's key, every missing
/// certificate is made (a new CA too, in an empty directory); without it, each must be
/// there. Writes the set's access control `dir/acl.json5`. Returns what it did, for the
/// log.
pub fn prepare(set: &Deploy, source: &str, dir: &Path, needed: &[Identity]) -> Result<String, String> {
    let files = CertDir::new(dir);
    let members = members(set);
    let made = if files.ca_key().exists() || !files.ca_cert().exists() {
        let issued = certs::issue_all(&files, &members.identities(), &hosts(set))?;
        format!(
            "{}{} certificate{} made, {} kept",
            if issued.ca_made { "a new CA, " } else { "" },
            issued.made.len(),
            if issued.made.len() == 1 { "" } else { "s" },
            issued.kept.len()
        )
    } else {
        for identity in needed {
            for p in [files.cert(identity), files.key(identity)] {
                if !p.is_file() {
                    return Err(format!(
                        "{}: missing, and {} has no CA key to make it (`strata certs --add {identity} --out DIR` where the CA is)",
                        p.display(),
                        dir.display()
                    ));
                }
            }
        }
        "certificates checked".to_owned()
    };
    let acl = files.acl();
    let text = policy_text(&members, source);
    if std::fs::read_to_string(&acl).ok().as_deref() != Some(text.as_str()) {
        std::fs::write(&acl, &text).map_err(|e| format!("{}: {e}", acl.display()))?;
    }
    Ok(format!("{made} in {}; access control {}", dir.display(), acl.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn members_are_the_set_and_its_joinable_ids() {
        let set = Deploy::parse(
            "d.toml",
            &format!(
                "{}\n[security]\nsecure = true\njoinable_tasks = [\"extra\"]\n",
                std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../deploy/door_opening.toml")).unwrap()
            ),
        )
        .unwrap();
        let m = members(&set);
        assert!(m.tasks.contains(&"extra".to_owned()));
        assert_eq!(m.tasks.len(), set.tasks.len() + 1);
        assert_eq!(m.estimators.len(), 1);
    }
}
