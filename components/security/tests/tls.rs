//! Real zenoh sessions over mutual TLS with the files `certs::issue_all` writes: zenoh
//! loads the keys, checks the chain and the listener's address, refuses a certificate
//! of another CA or none at all, and reads the common name as its access-control subject.
//!
//! Each test listens on its own free port, with multicast scouting off; the connector
//! is a client, so a link that TLS refuses shows up as `zenoh::open` failing.

use std::net::TcpListener;
use std::path::Path;
use std::time::{Duration, Instant};
use strata_security::certs::issue_all;
use strata_security::{CertDir, Identity};
use zenoh::sample::Sample;
use zenoh::{Config, Session, Wait};

fn circle() -> Identity {
    Identity::Task("circle".into())
}

/// A port nothing listens on right now.
fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

fn set(config: &mut Config, key: &str, value: &str) {
    config.insert_json5(key, value).unwrap_or_else(|e| panic!("{key} = {value}: {e}"));
}

fn path_json(path: &Path) -> String {
    serde_json::to_string(&path.display().to_string()).unwrap()
}

/// The TLS settings of a node holding `identity`'s files from `dir`; `mtls` on whether it
/// presents its certificate when connecting and asks for one when listening.
fn tls(config: &mut Config, dir: &CertDir, identity: &Identity, mtls: bool) {
    let (key, cert) = (path_json(&dir.key(identity)), path_json(&dir.cert(identity)));
    set(config, "scouting/multicast/enabled", "false");
    set(config, "transport/link/tls/root_ca_certificate", &path_json(&dir.ca_cert()));
    set(config, "transport/link/tls/listen_private_key", &key);
    set(config, "transport/link/tls/listen_certificate", &cert);
    set(config, "transport/link/tls/connect_private_key", &key);
    set(config, "transport/link/tls/connect_certificate", &cert);
    set(config, "transport/link/tls/enable_mtls", if mtls { "true" } else { "false" });
    set(config, "transport/link/tls/verify_name_on_connect", "true");
}

/// A peer listening on `tls/127.0.0.1:port` as `identity`, mTLS required.
fn listener(dir: &CertDir, identity: &Identity, port: u16, acl: Option<&str>) -> Session {
    let mut config = Config::default();
    set(&mut config, "mode", "\"peer\"");
    set(&mut config, "listen/endpoints", &format!("[\"tls/127.0.0.1:{port}\"]"));
    tls(&mut config, dir, identity, true);
    if let Some(acl) = acl {
        set(&mut config, "access_control", acl);
    }
    zenoh::open(config).wait().expect("the listener opens")
}

/// A client connecting to `tls/127.0.0.1:port` as `identity`: one attempt, bounded.
fn connector(dir: &CertDir, identity: &Identity, port: u16, mtls: bool) -> zenoh::Result<Session> {
    let mut config = Config::default();
    set(&mut config, "mode", "\"client\"");
    set(&mut config, "connect/endpoints", &format!("[\"tls/127.0.0.1:{port}\"]"));
    set(&mut config, "connect/timeout_ms", "2000");
    set(&mut config, "connect/exit_on_failure", "true");
    tls(&mut config, dir, identity, mtls);
    zenoh::open(config).wait()
}

/// Puts `keys` in turn, every 100 ms, until `until` says the samples received so far
/// suffice or `within` has passed; returns every sample's key.
fn put_and_collect(from: &Session, to: &Session, keys: &[&str], within: Duration, until: impl Fn(&[String]) -> bool) -> Vec<String> {
    let sub = to.declare_subscriber("demo/**").wait().unwrap();
    let deadline = Instant::now() + within;
    let mut got = Vec::new();
    while Instant::now() < deadline && !until(&got) {
        for key in keys {
            from.put(*key, "hello").wait().unwrap();
        }
        while let Ok(Some(sample)) = sub.recv_timeout(Duration::from_millis(100)) {
            got.push(key_of(&sample));
        }
    }
    got
}

fn key_of(sample: &Sample) -> String {
    sample.key_expr().as_str().to_owned()
}

#[test]
fn a_put_crosses_a_mutual_tls_link() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = CertDir::new(tmp.path());
    issue_all(&dir, &[Identity::Hardware, circle()], &[]).unwrap();
    let port = free_port();
    let hardware = listener(&dir, &Identity::Hardware, port, None);
    let task = connector(&dir, &circle(), port, true).expect("task/circle connects");
    let got = put_and_collect(&task, &hardware, &["demo/x"], Duration::from_secs(10), |got| !got.is_empty());
    assert_eq!(got.first().map(String::as_str), Some("demo/x"), "nothing arrived over TLS");
}

/// Asserts that `connect` got no link to `hardware`: it failed to open, or what it puts
/// never arrives.
fn assert_no_link(hardware: &Session, connect: zenoh::Result<Session>) {
    match connect {
        Err(e) => eprintln!("refused as it should be: {e}"),
        Ok(session) => {
            let got = put_and_collect(&session, hardware, &["demo/x"], Duration::from_secs(2), |got| !got.is_empty());
            assert!(got.is_empty(), "a put arrived: {got:?}");
        }
    }
}

#[test]
fn a_certificate_of_another_ca_gets_no_link() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = CertDir::new(tmp.path());
    issue_all(&dir, &[Identity::Hardware], &[]).unwrap();
    let other_tmp = tempfile::tempdir().unwrap();
    let other = CertDir::new(other_tmp.path());
    issue_all(&other, &[circle()], &[]).unwrap();
    // The intruder trusts the set's CA (so it accepts the listener), but its own
    // certificate is from another CA.
    std::fs::copy(dir.ca_cert(), other.ca_cert()).unwrap();
    let port = free_port();
    let hardware = listener(&dir, &Identity::Hardware, port, None);
    assert_no_link(&hardware, connector(&other, &circle(), port, true));
}

#[test]
fn no_client_certificate_gets_no_link() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = CertDir::new(tmp.path());
    issue_all(&dir, &[Identity::Hardware, circle()], &[]).unwrap();
    let port = free_port();
    let hardware = listener(&dir, &Identity::Hardware, port, None);
    assert_no_link(&hardware, connector(&dir, &circle(), port, false));
}

#[test]
fn the_access_control_subject_is_the_common_name() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = CertDir::new(tmp.path());
    issue_all(&dir, &[Identity::Hardware, circle(), Identity::Combiner], &[]).unwrap();
    let acl = serde_json::json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": [
            { "id": "put_allowed", "messages": ["put"], "flows": ["ingress"], "permission": "allow",
              "key_exprs": ["demo/allowed"] },
            { "id": "send", "messages": ["put", "delete", "declare_subscriber", "query", "reply",
              "declare_queryable", "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"],
              "flows": ["egress"], "permission": "allow", "key_exprs": ["**"] },
        ],
        "subjects": [{ "id": "circle", "cert_common_names": ["task/circle"] }],
        "policies": [{ "id": "circle", "rules": ["put_allowed", "send"], "subjects": ["circle"] }],
    })
    .to_string();
    let port = free_port();
    let hardware = listener(&dir, &Identity::Hardware, port, Some(&acl));
    let task = connector(&dir, &circle(), port, true).expect("task/circle connects");
    // demo/denied goes first on the same link: had it been let in, it would arrive first.
    let got = put_and_collect(&task, &hardware, &["demo/denied", "demo/allowed"], Duration::from_secs(10), |got| {
        got.iter().filter(|k| *k == "demo/allowed").count() >= 3
    });
    assert!(got.iter().any(|k| k == "demo/allowed"), "demo/allowed did not arrive: {got:?}");
    assert!(!got.iter().any(|k| k == "demo/denied"), "demo/denied was let in: {got:?}");

    // The same puts from another common name match no subject: all denied.
    let combiner = connector(&dir, &Identity::Combiner, port, true).expect("combiner connects");
    let got = put_and_collect(&combiner, &hardware, &["demo/denied", "demo/allowed"], Duration::from_secs(2), |got| !got.is_empty());
    assert!(got.is_empty(), "puts of 'combiner' were let in: {got:?}");
}
