//! `strata certs`: the secure profile's identities (docs/SECURITY.md). A CA for the set
//! and one key and certificate per component, common name = its role/id, and the set's
//! access control, all in one directory.

use std::path::PathBuf;
use strata_launch::deploy::Deploy;
use strata_runtime::{Exit, Identity};
use strata_security::{acl, certs, CertDir};

#[derive(clap::Args)]
#[command(group(clap::ArgGroup::new("what").required(true).args(["set", "add"])))]
pub struct Args {
    /// Make the CA (if DIR has none), a certificate for every component of this deploy
    /// set (router, hardware, combiner, launcher, operator, each task/<id> — its
    /// [security] joinable_tasks too — and estimator/<id>) and DIR/acl.json5.
    #[arg(long, value_name = "FILE")]
    set: Option<PathBuf>,
    /// Make (or remake) one identity with DIR's CA, e.g. `task/wipe` for a task that
    /// joins later (it must also be in the set's [security] joinable_tasks).
    #[arg(long, value_name = "CN")]
    add: Option<String>,
    /// The certificate directory.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Another name every certificate carries (an address or host name components listen
    /// on), besides localhost, 127.0.0.1, ::1 and the set's [hosts]. Repeatable.
    #[arg(long = "host", value_name = "ADDR")]
    hosts: Vec<String>,
}

pub fn run(args: Args) -> Result<(), Exit> {
    let dir = CertDir::new(&args.out);
    if let Some(path) = &args.set {
        let set = Deploy::load(path).map_err(Exit::Input)?;
        let members = strata_launch::secure::members(&set);
        let mut hosts = strata_launch::secure::hosts(&set);
        hosts.extend(args.hosts.iter().cloned());
        let issued = certs::issue_all(&dir, &members.identities(), &hosts).map_err(Exit::Failure)?;
        let acl_path = dir.acl();
        std::fs::write(&acl_path, acl::policy_text(&members, &path.display().to_string()))
            .map_err(|e| Exit::Failure(format!("{}: {e}", acl_path.display())))?;
        if issued.ca_made {
            eprintln!("strata certs: a new CA in {} (ca.key stays here: it signs every identity)", args.out.display());
        }
        for (what, list) in [("made", &issued.made), ("kept", &issued.kept)] {
            if !list.is_empty() {
                let names: Vec<String> = list.iter().map(Identity::common_name).collect();
                eprintln!("strata certs: {what}: {}", names.join(", "));
            }
        }
        eprintln!("strata certs: access control of the set: {}", acl_path.display());
    }
    if let Some(cn) = &args.add {
        let identity = Identity::parse(cn).map_err(|e| Exit::Input(format!("--add: {e}")))?;
        if !dir.ca_key().is_file() {
            return Err(Exit::Input(format!(
                "--add {cn}: {} has no CA key (make the set's CA with `strata certs --set FILE --out DIR`)",
                dir.ca_key().display()
            )));
        }
        certs::issue(&dir, &identity, &args.hosts).map_err(Exit::Failure)?;
        eprintln!("strata certs: made {} and {}", dir.cert(&identity).display(), dir.key(&identity).display());
    }
    Ok(())
}
