//! Making a set's certificates (`strata certs`): one CA per set, and per [`Identity`] a
//! key and a certificate signed by it whose common name is the identity's
//! ([`Identity::common_name`]) — the name zenoh's access control reads as the subject.
//!
//! Keys are ECDSA P-256 in PKCS#8 PEM (`BEGIN PRIVATE KEY`), one of the three forms
//! zenoh's TLS link loads (PKCS#1 RSA, PKCS#8, SEC1). Every identity certificate is good
//! for both ends of a link (extended key usage serverAuth and clientAuth): a component
//! listens and connects with the same one. Its subject alternative names are
//! `localhost`, `127.0.0.1`, `::1` and the hosts given, since a connecting node checks
//! the listener's address against them (`verify_name_on_connect`).
//!
//! Existing files are never replaced behind the caller's back: [`issue_all`] keeps what
//! is there (after checking it) and fails on a half CA or half identity, and only
//! [`issue`] replaces an identity, on purpose. Keys are created 0600 (never readable by
//! others, not even for a moment) and written through a temporary file and a rename, so
//! a crash leaves either the old file or the new one.

use crate::{CertDir, Identity};
use rcgen::{BasicConstraints, CertificateParams, DistinguishedName, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair, KeyUsagePurpose};
use std::collections::BTreeSet;
use std::fs::{self, DirBuilder, OpenOptions};
use std::io::Write;
use std::net::IpAddr;
use std::os::unix::fs::{DirBuilderExt, OpenOptionsExt, PermissionsExt};
use std::path::Path;
use time::{Duration, OffsetDateTime};
use x509_parser::certificate::X509Certificate;
use x509_parser::extensions::GeneralName;

/// The CA certificate's common name.
pub const CA_COMMON_NAME: &str = "Strata set CA";
/// The names every identity certificate holds besides the hosts given.
pub const LOCAL_NAMES: [&str; 3] = ["localhost", "127.0.0.1", "::1"];
/// How long an identity certificate is good for.
const IDENTITY_DAYS: i64 = 365;
/// How long the CA is good for.
const CA_DAYS: i64 = 3650;
/// How far in the past validity starts, for clocks that lag the one that made it.
const SKEW_DAYS: i64 = 1;

/// What [`issue_all`] did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Issued {
    /// Whether the CA was made now (else the one in the directory signed).
    pub ca_made: bool,
    /// The identities given a new key and certificate.
    pub made: Vec<Identity>,
    /// The identities whose key and certificate were there already and are kept.
    pub kept: Vec<Identity>,
}

/// Makes the CA in `dir` if `dir` has none (ca.key + ca.crt), then a key and certificate for
/// every identity that has none yet (existing ones are kept: running twice changes nothing).
/// `hosts`: the subject alternative names of every certificate besides localhost,
/// 127.0.0.1 and ::1 (IP addresses or DNS names: the addresses nodes listen on, which
/// zenoh checks on connect, `verify_name_on_connect`).
///
/// Everything is checked before anything is written: a half CA or half identity (one of
/// its two files missing), a file that does not parse, a key that is not its
/// certificate's, a kept certificate not signed by the CA, with another common name or
/// without one of `hosts` — each fails, naming the file, and leaves `dir` as it was.
pub fn issue_all(dir: &CertDir, identities: &[Identity], hosts: &[String]) -> Result<Issued, String> {
    let names = alt_names(hosts)?;
    let existing = load_ca(dir)?;
    let ca_made = existing.is_none();
    let ca = match existing {
        Some(ca) => ca,
        None => new_ca()?,
    };
    let mut made = Vec::new();
    let mut kept = Vec::new();
    let mut seen = BTreeSet::new();
    for identity in identities {
        if !seen.insert(identity.clone()) {
            continue;
        }
        let (key, cert) = (dir.key(identity), dir.cert(identity));
        match (key.exists(), cert.exists()) {
            (true, true) => {
                check_kept(&ca, &key, &cert, identity, hosts)?;
                kept.push(identity.clone());
            }
            (false, false) => made.push(identity.clone()),
            (true, false) => return Err(half(&key, &cert)),
            (false, true) => return Err(half(&cert, &key)),
        }
    }
    if ca_made {
        make_dir(&dir.dir)?;
        write_file(&dir.ca_key(), &ca.key.serialize_pem(), 0o600)?;
        write_file(&dir.ca_cert(), &ca.cert_pem, 0o644)?;
    }
    for identity in &made {
        write_identity(dir, &ca, identity, &names)?;
    }
    Ok(Issued { ca_made, made, kept })
}

/// Gives `identity` a new key and certificate from the CA in `dir`, replacing any it has
/// (`strata certs --add`). Unlike [`issue_all`] this never makes a CA: a directory
/// without one is refused, since a certificate from a new CA would be trusted by no
/// node of the set.
pub fn issue(dir: &CertDir, identity: &Identity, hosts: &[String]) -> Result<(), String> {
    let names = alt_names(hosts)?;
    let ca =
        load_ca(dir)?.ok_or_else(|| format!("{}: no CA there ({} and {} are missing)", dir.dir.display(), dir.ca_key().display(), dir.ca_cert().display()))?;
    write_identity(dir, &ca, identity, &names)
}

/// The common name of the certificate in the PEM file at `path`.
pub fn common_name_of(path: &Path) -> Result<String, String> {
    let pem = read_pem_cert(path)?;
    let cert = parse_cert(&pem, path)?;
    common_name(&cert, path)
}

/// A CA that signs: its key, its certificate and the issuer rcgen built from them.
struct Ca {
    key: KeyPair,
    cert_pem: String,
    issuer: Issuer<'static, KeyPair>,
    /// The end of the CA's validity, which no certificate it signs outlives.
    not_after: OffsetDateTime,
}

/// The CA in `dir`, checked (both files parse, the key is the certificate's, the
/// certificate is a CA), or `None` if `dir` has neither file.
fn load_ca(dir: &CertDir) -> Result<Option<Ca>, String> {
    let (key_path, cert_path) = (dir.ca_key(), dir.ca_cert());
    match (key_path.exists(), cert_path.exists()) {
        (false, false) => return Ok(None),
        (true, false) => return Err(half(&key_path, &cert_path)),
        (false, true) => return Err(half(&cert_path, &key_path)),
        (true, true) => {}
    }
    let key = read_key(&key_path)?;
    let cert_pem = read_text(&cert_path)?;
    let pem = read_pem_cert(&cert_path)?;
    let cert = parse_cert(&pem, &cert_path)?;
    if !cert.is_ca() {
        return Err(format!("{}: not a CA certificate (no basic constraints CA)", cert_path.display()));
    }
    check_key_matches(&key, &cert, &key_path, &cert_path)?;
    let not_after = cert.validity().not_after.to_datetime();
    let issuer_key = read_key(&key_path)?;
    let issuer = Issuer::from_ca_cert_pem(&cert_pem, issuer_key).map_err(|e| format!("{}: cannot sign with this CA: {e}", cert_path.display()))?;
    Ok(Some(Ca { key, cert_pem, issuer, not_after }))
}

/// A new CA, in memory only: written by the caller once everything else checked out.
fn new_ca() -> Result<Ca, String> {
    let key = KeyPair::generate().map_err(|e| format!("cannot generate the CA key: {e}"))?;
    let mut params = CertificateParams::default();
    params.distinguished_name = name(CA_COMMON_NAME);
    // Path length 0: the CA signs the set's identities, never another CA.
    params.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
    params.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    let (not_before, not_after) = validity(CA_DAYS, None);
    params.not_before = not_before;
    params.not_after = not_after;
    let cert = params.self_signed(&key).map_err(|e| format!("cannot sign the CA certificate: {e}"))?;
    let issuer_key = KeyPair::from_pem(&key.serialize_pem()).map_err(|e| format!("cannot reload the CA key: {e}"))?;
    Ok(Ca { key, cert_pem: cert.pem(), issuer: Issuer::new(params, issuer_key), not_after })
}

/// Makes and writes `identity`'s key, then its certificate signed by `ca`.
fn write_identity(dir: &CertDir, ca: &Ca, identity: &Identity, names: &[String]) -> Result<(), String> {
    let cn = identity.common_name();
    let key = KeyPair::generate().map_err(|e| format!("{cn}: cannot generate a key: {e}"))?;
    let mut params = CertificateParams::new(names.to_vec()).map_err(|e| format!("{cn}: bad host name: {e}"))?;
    params.distinguished_name = name(&cn);
    params.is_ca = IsCa::ExplicitNoCa;
    params.key_usages = vec![KeyUsagePurpose::DigitalSignature];
    params.extended_key_usages = vec![ExtendedKeyUsagePurpose::ServerAuth, ExtendedKeyUsagePurpose::ClientAuth];
    params.use_authority_key_identifier_extension = true;
    let (not_before, not_after) = validity(IDENTITY_DAYS, Some(ca.not_after));
    params.not_before = not_before;
    params.not_after = not_after;
    let cert = params.signed_by(&key, &ca.issuer).map_err(|e| format!("{cn}: cannot sign the certificate: {e}"))?;
    let (key_path, cert_path) = (dir.key(identity), dir.cert(identity));
    if let Some(parent) = key_path.parent() {
        make_dir(parent)?;
    }
    write_file(&key_path, &key.serialize_pem(), 0o600)?;
    write_file(&cert_path, &cert.pem(), 0o644)
}

/// Checks an identity's existing files before they are kept.
fn check_kept(ca: &Ca, key_path: &Path, cert_path: &Path, identity: &Identity, hosts: &[String]) -> Result<(), String> {
    let key = read_key(key_path)?;
    let pem = read_pem_cert(cert_path)?;
    let cert = parse_cert(&pem, cert_path)?;
    let cn = common_name(&cert, cert_path)?;
    if cn != identity.common_name() {
        return Err(format!("{}: common name is '{cn}', not '{}'", cert_path.display(), identity.common_name()));
    }
    check_key_matches(&key, &cert, key_path, cert_path)?;
    let ca_pem = x509_parser::pem::parse_x509_pem(ca.cert_pem.as_bytes())
        .map_err(|e| format!("the CA certificate does not parse: {e}"))?
        .1;
    let ca_cert = ca_pem.parse_x509().map_err(|e| format!("the CA certificate does not parse: {e}"))?;
    cert.verify_signature(Some(ca_cert.public_key()))
        .map_err(|e| format!("{}: not signed by this directory's CA ({e})", cert_path.display()))?;
    let have = cert_names(&cert, cert_path)?;
    for host in hosts {
        if !have.contains(&normalize(host)) {
            return Err(format!(
                "{}: made without host '{host}' (it has {}); reissue it or remove it",
                cert_path.display(),
                have.iter().cloned().collect::<Vec<_>>().join(", ")
            ));
        }
    }
    Ok(())
}

/// The subject alternative names to write: the local ones, then `hosts`, without repeats.
fn alt_names(hosts: &[String]) -> Result<Vec<String>, String> {
    let mut names: Vec<String> = LOCAL_NAMES.iter().map(|s| s.to_string()).collect();
    for host in hosts {
        let host = host.trim();
        if host.is_empty() {
            return Err("an empty host name".into());
        }
        let host = normalize(host);
        if !names.contains(&host) {
            names.push(host);
        }
    }
    Ok(names)
}

/// A host as a certificate holds it: an IP address in its canonical form, a DNS name in
/// lower case.
fn normalize(host: &str) -> String {
    match host.trim().parse::<IpAddr>() {
        Ok(ip) => ip.to_string(),
        Err(_) => host.trim().to_ascii_lowercase(),
    }
}

/// The DNS names and IP addresses a certificate is good for, normalized.
fn cert_names(cert: &X509Certificate<'_>, path: &Path) -> Result<BTreeSet<String>, String> {
    let san = cert
        .subject_alternative_name()
        .map_err(|e| format!("{}: bad subject alternative names: {e}", path.display()))?;
    let mut names = BTreeSet::new();
    for general in san.iter().flat_map(|ext| ext.value.general_names.iter()) {
        match general {
            GeneralName::DNSName(dns) => {
                names.insert(dns.to_ascii_lowercase());
            }
            GeneralName::IPAddress(bytes) => {
                if let Ok(v4) = <[u8; 4]>::try_from(*bytes) {
                    names.insert(IpAddr::from(v4).to_string());
                } else if let Ok(v6) = <[u8; 16]>::try_from(*bytes) {
                    names.insert(IpAddr::from(v6).to_string());
                }
            }
            _ => {}
        }
    }
    Ok(names)
}

/// A distinguished name of one common name.
fn name(cn: &str) -> DistinguishedName {
    let mut dn = DistinguishedName::new();
    dn.push(DnType::CommonName, cn);
    dn
}

/// From a day ago (for lagging clocks) to `days` from now, but not past `cap`.
fn validity(days: i64, cap: Option<OffsetDateTime>) -> (OffsetDateTime, OffsetDateTime) {
    let now = OffsetDateTime::now_utc();
    let end = now + Duration::days(days);
    (now - Duration::days(SKEW_DAYS), cap.map_or(end, |cap| end.min(cap)))
}

fn half(present: &Path, missing: &Path) -> String {
    format!(
        "{} exists but {} does not: refusing to replace half of a key pair (restore the missing file, or remove both)",
        present.display(),
        missing.display()
    )
}

fn read_text(path: &Path) -> Result<String, String> {
    fs::read_to_string(path).map_err(|e| format!("{}: cannot read: {e}", path.display()))
}

fn read_key(path: &Path) -> Result<KeyPair, String> {
    KeyPair::from_pem(&read_text(path)?).map_err(|e| format!("{}: not a private key in PEM: {e}", path.display()))
}

fn read_pem_cert(path: &Path) -> Result<x509_parser::pem::Pem, String> {
    let bytes = fs::read(path).map_err(|e| format!("{}: cannot read: {e}", path.display()))?;
    let (_, pem) = x509_parser::pem::parse_x509_pem(&bytes).map_err(|e| format!("{}: not a certificate in PEM: {e}", path.display()))?;
    if pem.label != "CERTIFICATE" {
        return Err(format!("{}: holds a '{}', not a CERTIFICATE", path.display(), pem.label));
    }
    Ok(pem)
}

fn parse_cert<'a>(pem: &'a x509_parser::pem::Pem, path: &Path) -> Result<X509Certificate<'a>, String> {
    pem.parse_x509().map_err(|e| format!("{}: not an X.509 certificate: {e}", path.display()))
}

fn common_name(cert: &X509Certificate<'_>, path: &Path) -> Result<String, String> {
    let cn = cert
        .subject()
        .iter_common_name()
        .next()
        .ok_or_else(|| format!("{}: no common name", path.display()))?;
    cn.as_str()
        .map(str::to_owned)
        .map_err(|e| format!("{}: unreadable common name: {e}", path.display()))
}

fn check_key_matches(key: &KeyPair, cert: &X509Certificate<'_>, key_path: &Path, cert_path: &Path) -> Result<(), String> {
    use rcgen::PublicKeyData;
    if key.subject_public_key_info() != cert.public_key().raw {
        return Err(format!("{} is not the key of {}", key_path.display(), cert_path.display()));
    }
    Ok(())
}

/// Makes `dir` and its missing parents 0700; an existing directory is left as it is.
fn make_dir(dir: &Path) -> Result<(), String> {
    DirBuilder::new()
        .recursive(true)
        .mode(0o700)
        .create(dir)
        .map_err(|e| format!("{}: cannot make the directory: {e}", dir.display()))
}

/// Writes `path` whole or not at all: into a temporary file of the same directory,
/// created with `mode` (so a key is never readable by others), then renamed over `path`.
fn write_file(path: &Path, contents: &str, mode: u32) -> Result<(), String> {
    let file_name = path.file_name().ok_or_else(|| format!("{}: not a file name", path.display()))?;
    let tmp = path.with_file_name(format!(".{}.{}.tmp", file_name.to_string_lossy(), std::process::id()));
    let result = (|| {
        let _ = fs::remove_file(&tmp);
        let mut file = OpenOptions::new().write(true).create_new(true).mode(mode).open(&tmp)?;
        // The umask may have taken bits off a certificate's 0644; set them as meant.
        file.set_permissions(fs::Permissions::from_mode(mode))?;
        file.write_all(contents.as_bytes())?;
        file.sync_all()?;
        fs::rename(&tmp, path)
    })();
    result.map_err(|e| {
        let _ = fs::remove_file(&tmp);
        format!("{}: cannot write: {e}", path.display())
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rustls_pki_types::{CertificateDer, UnixTime};
    use std::os::unix::fs::MetadataExt;
    use std::path::PathBuf;

    fn ids() -> Vec<Identity> {
        vec![Identity::Router, Identity::Hardware, Identity::Task("circle".into()), Identity::Estimator("door".into())]
    }

    fn mode(path: &Path) -> u32 {
        fs::metadata(path).unwrap().mode() & 0o777
    }

    /// Every file under `dir`, with its bytes.
    fn snapshot(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
        let mut out = Vec::new();
        for entry in fs::read_dir(dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                out.extend(snapshot(&path));
            } else {
                let bytes = fs::read(&path).unwrap();
                out.push((path, bytes));
            }
        }
        out.sort();
        out
    }

    fn der(path: &Path) -> CertificateDer<'static> {
        CertificateDer::from(read_pem_cert(path).unwrap().contents)
    }

    /// Verifies `cert` against `ca` as rustls does, for both ends of a link.
    fn verify(ca: &Path, cert: &Path) -> Result<(), webpki::Error> {
        let ca_der = der(ca);
        let anchor = webpki::anchor_from_trusted_cert(&ca_der).unwrap();
        let cert_der = der(cert);
        let ee = webpki::EndEntityCert::try_from(&cert_der).unwrap();
        for usage in [webpki::KeyUsage::server_auth(), webpki::KeyUsage::client_auth()] {
            ee.verify_for_usage(webpki::ALL_VERIFICATION_ALGS, std::slice::from_ref(&anchor), &[], UnixTime::now(), usage, None, None)?;
        }
        Ok(())
    }

    #[test]
    fn files_modes_and_names() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = CertDir::new(&tmp.path().join("certs"));
        let issued = issue_all(&dir, &ids(), &["10.1.2.3".into(), "robot.lan".into()]).unwrap();
        assert!(issued.ca_made);
        assert_eq!(issued.made, ids());
        assert!(issued.kept.is_empty());
        assert_eq!(mode(&dir.dir), 0o700);
        assert_eq!(mode(&dir.dir.join("task")), 0o700);
        assert_eq!(mode(&dir.ca_key()), 0o600);
        assert_eq!(mode(&dir.ca_cert()), 0o644);
        assert_eq!(common_name_of(&dir.ca_cert()).unwrap(), CA_COMMON_NAME);
        for id in ids() {
            assert_eq!(mode(&dir.key(&id)), 0o600, "{id}");
            assert_eq!(mode(&dir.cert(&id)), 0o644, "{id}");
            assert_eq!(common_name_of(&dir.cert(&id)).unwrap(), id.common_name());
            // PKCS#8, which zenoh's TLS link loads.
            assert!(fs::read_to_string(dir.key(&id)).unwrap().starts_with("-----BEGIN PRIVATE KEY-----"));
            verify(&dir.ca_cert(), &dir.cert(&id)).unwrap();
            let cert_der = der(&dir.cert(&id));
            let ee = webpki::EndEntityCert::try_from(&cert_der).unwrap();
            for host in ["localhost", "127.0.0.1", "::1", "10.1.2.3", "robot.lan"] {
                let name = rustls_pki_types::ServerName::try_from(host).unwrap();
                ee.verify_is_valid_for_subject_name(&name).unwrap_or_else(|e| panic!("{id} {host}: {e}"));
            }
            let other = rustls_pki_types::ServerName::try_from("10.1.2.4").unwrap();
            assert!(ee.verify_is_valid_for_subject_name(&other).is_err());
        }
        // No temporary file is left behind.
        assert!(snapshot(&dir.dir).iter().all(|(p, _)| !p.to_string_lossy().ends_with(".tmp")));
    }

    #[test]
    fn running_twice_changes_nothing() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = CertDir::new(tmp.path());
        let hosts = vec!["10.1.2.3".to_string()];
        issue_all(&dir, &ids(), &hosts).unwrap();
        let before = snapshot(tmp.path());
        let again = issue_all(&dir, &ids(), &hosts).unwrap();
        assert_eq!(again, Issued { ca_made: false, made: vec![], kept: ids() });
        assert_eq!(snapshot(tmp.path()), before);
        // Fewer hosts asked for than the certificates hold is fine too.
        issue_all(&dir, &ids(), &[]).unwrap();
        assert_eq!(snapshot(tmp.path()), before);
    }

    #[test]
    fn later_identities_are_signed_by_the_same_ca() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = CertDir::new(tmp.path());
        issue_all(&dir, &[Identity::Hardware], &[]).unwrap();
        let ca = fs::read(dir.ca_cert()).unwrap();
        let hardware = fs::read(dir.cert(&Identity::Hardware)).unwrap();
        let late = Identity::Task("late".into());
        let issued = issue_all(&dir, &[Identity::Hardware, late.clone()], &[]).unwrap();
        assert_eq!(issued, Issued { ca_made: false, made: vec![late.clone()], kept: vec![Identity::Hardware] });
        assert_eq!(fs::read(dir.ca_cert()).unwrap(), ca);
        assert_eq!(fs::read(dir.cert(&Identity::Hardware)).unwrap(), hardware);
        verify(&dir.ca_cert(), &dir.cert(&late)).unwrap();

        // Reissuing replaces the key and certificate, from the same CA.
        let old_key = fs::read(dir.key(&late)).unwrap();
        issue(&dir, &late, &["10.9.9.9".into()]).unwrap();
        assert_ne!(fs::read(dir.key(&late)).unwrap(), old_key);
        assert_eq!(mode(&dir.key(&late)), 0o600);
        verify(&dir.ca_cert(), &dir.cert(&late)).unwrap();

        // A certificate of another CA does not verify against this one.
        let other = tempfile::tempdir().unwrap();
        let other_dir = CertDir::new(other.path());
        issue_all(&other_dir, &[Identity::Hardware], &[]).unwrap();
        assert!(verify(&dir.ca_cert(), &other_dir.cert(&Identity::Hardware)).is_err());
    }

    #[test]
    fn half_a_ca_is_refused() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = CertDir::new(tmp.path());
        issue_all(&dir, &[Identity::Hardware], &[]).unwrap();
        fs::remove_file(dir.ca_cert()).unwrap();
        let key = fs::read(dir.ca_key()).unwrap();
        let err = issue_all(&dir, &[Identity::Hardware], &[]).unwrap_err();
        assert!(err.contains(&dir.ca_key().display().to_string()) && err.contains("ca.crt"), "{err}");
        assert_eq!(fs::read(dir.ca_key()).unwrap(), key, "the CA key was replaced");
        assert!(!dir.ca_cert().exists());
        let err = issue(&dir, &Identity::Hardware, &[]).unwrap_err();
        assert!(err.contains("ca.crt"), "{err}");

        let tmp = tempfile::tempdir().unwrap();
        let dir = CertDir::new(tmp.path());
        issue_all(&dir, &[], &[]).unwrap();
        fs::remove_file(dir.ca_key()).unwrap();
        let err = issue_all(&dir, &[], &[]).unwrap_err();
        assert!(err.contains(&dir.ca_cert().display().to_string()), "{err}");
    }

    #[test]
    fn bad_or_mismatched_files_are_refused() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = CertDir::new(tmp.path());
        let circle = Identity::Task("circle".into());
        issue_all(&dir, &[Identity::Hardware, circle.clone()], &["10.1.2.3".into()]).unwrap();
        let path_of = |p: PathBuf| p.display().to_string();

        // A certificate that does not parse.
        fs::write(dir.cert(&Identity::Hardware), "not a certificate").unwrap();
        let err = issue_all(&dir, &[Identity::Hardware], &[]).unwrap_err();
        assert!(err.contains(&path_of(dir.cert(&Identity::Hardware))), "{err}");

        // A key that is not its certificate's.
        issue(&dir, &Identity::Hardware, &[]).unwrap();
        fs::copy(dir.key(&circle), dir.key(&Identity::Hardware)).unwrap();
        let err = issue_all(&dir, &[Identity::Hardware], &[]).unwrap_err();
        assert!(err.contains(&path_of(dir.key(&Identity::Hardware))), "{err}");

        // A certificate with another common name.
        issue(&dir, &Identity::Hardware, &[]).unwrap();
        fs::copy(dir.cert(&circle), dir.cert(&Identity::Hardware)).unwrap();
        fs::copy(dir.key(&circle), dir.key(&Identity::Hardware)).unwrap();
        let err = issue_all(&dir, &[Identity::Hardware], &[]).unwrap_err();
        assert!(err.contains("'task/circle'"), "{err}");

        // Half an identity.
        fs::remove_file(dir.cert(&Identity::Hardware)).unwrap();
        let err = issue_all(&dir, &[Identity::Hardware], &[]).unwrap_err();
        assert!(err.contains(&path_of(dir.key(&Identity::Hardware))), "{err}");

        // A certificate made without a host now asked for.
        let err = issue_all(&dir, std::slice::from_ref(&circle), &["10.1.2.4".into()]).unwrap_err();
        assert!(err.contains("10.1.2.4") && err.contains(&path_of(dir.cert(&circle))), "{err}");

        // A certificate from another CA.
        let other = tempfile::tempdir().unwrap();
        let other_dir = CertDir::new(other.path());
        issue_all(&other_dir, std::slice::from_ref(&circle), &[]).unwrap();
        fs::copy(other_dir.cert(&circle), dir.cert(&circle)).unwrap();
        fs::copy(other_dir.key(&circle), dir.key(&circle)).unwrap();
        let err = issue_all(&dir, std::slice::from_ref(&circle), &[]).unwrap_err();
        assert!(err.contains("not signed"), "{err}");
    }
}
