//! # strata-runtime
//!
//! What every node of Strata shares around the bus, so that each role's shell is thin
//! and all of them behave alike. strata-bus is the one crate that knows zenoh; this one
//! knows processes and the node's side of the cycle:
//!
//! - [`node::NodeShell`]: the one concurrency pattern of the callback-driven nodes (task,
//!   estimator, combiner): inputs answered in the zenoh callback that brought them, timed
//!   work on the main thread, a clean end (docs/ARCHITECTURE.md §2, §8).
//! - [`answered::Answered`]: the one rule for a State repeated by a lockstep hardware
//!   (answered again, byte for byte).
//! - [`backlog::BacklogFilter`]: the one rule for States that queued up while a node was
//!   descheduled (the newest answered, the backlog skipped and counted; never in lockstep).
//! - [`log::RateLimitedLog`]: log lines a flood of bad inputs cannot multiply (each kind
//!   once, then a summary a second at most).
//! - The command-line session options ([`BusArgs`]), the stop flag set by SIGINT/SIGTERM
//!   ([`stop_flag`]), realtime scheduling ([`realtime`], [`apply_scheduling`]).
//! - How a node ends ([`Exit`], one exit status per kind), config-file errors that name
//!   the file and line ([`ConfigError`], [`line_of`], [`toml_number`]; a checked value's
//!   [`Problem`] placed by its key, [`key_line`]), and waiting for
//!   the hardware's Model ([`wait_for_model`]).

pub mod acl_log;
pub mod answered;
pub mod backlog;
pub mod config_values;
pub mod log;
pub mod node;
pub mod realtime;
pub mod timing;
pub mod toml_keys;

pub use answered::{Answer, Answered, Older};
pub use backlog::{Backlog, BacklogFilter};
pub use log::{clip, RateLimitedLog};
pub use node::NodeShell;
pub use strata_security::Identity;
pub use timing::MicrosHistogram;
pub use toml_keys::{key_at, key_line};

use std::fmt;
use std::path::PathBuf;
use std::time::Duration;
use strata_bus::{Bus, BusError, BusOptions, SessionMode, Tls, DEFAULT_ENDPOINT};
use strata_security::CertDir;

/// An error in a component's config file, shown as `file:line: key: message`: one type
/// for every role's parser (task, estimator), so that all of them report alike.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfigError {
    /// The file as given.
    pub file: String,
    /// 1-based line, when known.
    pub line: Option<usize>,
    /// The key at fault ("" for the file as a whole).
    pub key: String,
    /// What is wrong.
    pub message: String,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.file)?;
        if let Some(line) = self.line {
            write!(f, ":{line}")?;
        }
        if self.key.is_empty() {
            write!(f, ": {}", self.message)
        } else {
            write!(f, ": {}: {}", self.key, self.message)
        }
    }
}

impl std::error::Error for ConfigError {}

/// A value a component refuses, found by a check of parsed values: the dotted key at
/// fault (`controller.stiffness`) and why. [`Problem::in_file`] places it in the text it
/// came from; [`Problem::under`] names it from an enclosing file (`hardware.` in a
/// deploy file).
#[derive(Debug, Clone, PartialEq)]
pub struct Problem {
    pub key: String,
    pub reason: String,
}

impl Problem {
    pub fn new(key: impl Into<String>, reason: impl Into<String>) -> Problem {
        Problem { key: key.into(), reason: reason.into() }
    }

    /// The same problem with its key inside table `prefix`.
    pub fn under(self, prefix: &str) -> Problem {
        let key = if self.key.is_empty() { prefix.to_owned() } else { format!("{prefix}.{}", self.key) };
        Problem { key, ..self }
    }

    /// The error of `file`, whose text is `text`, at the line of the key ([`key_line`]).
    pub fn in_file(self, file: &str, text: &str) -> ConfigError {
        ConfigError { file: file.to_owned(), line: key_line(text, &self.key), key: self.key, message: self.reason }
    }
}

impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.key, self.reason)
    }
}

/// The 1-based line of byte `offset` in `text` (a TOML span's start), for [`ConfigError`].
pub fn line_of(text: &str, offset: usize) -> usize {
    text[..offset.min(text.len())].bytes().filter(|&b| b == b'\n').count() + 1
}

/// How a command ends when it cannot go on. The binary maps each kind to one exit
/// status ([`Exit::status`]) and prints the message, which names what was wrong.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Exit {
    /// A bad config file, option or value: nothing was started (status 2).
    Input(String),
    /// The bus or the component failed while running (status 1).
    Failure(String),
    /// Stopped by SIGINT or SIGTERM before the work was done (status 130, the shell's
    /// 128 + SIGINT). A node that is stopped this way ends with `Ok`: running until
    /// stopped is its job; this is for commands with an end of their own (`strata run`).
    Interrupted(String),
}

impl Exit {
    /// The process exit status of this ending.
    pub fn status(&self) -> u8 {
        match self {
            Exit::Input(_) => 2,
            Exit::Failure(_) => 1,
            Exit::Interrupted(_) => 130,
        }
    }
}

impl fmt::Display for Exit {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Exit::Input(m) | Exit::Failure(m) | Exit::Interrupted(m) => f.write_str(m),
        }
    }
}

/// A bad config file is bad input: nothing was started (exit 2).
impl From<ConfigError> for Exit {
    fn from(e: ConfigError) -> Self {
        Exit::Input(e.to_string())
    }
}

impl From<BusError> for Exit {
    fn from(e: BusError) -> Self {
        match e {
            BusError::Config(_) => Exit::Input(e.to_string()),
            _ => Exit::Failure(e.to_string()),
        }
    }
}

/// The command-line options every networked role shares: `--robot`, and either
/// `--zenoh CONFIG` or `--connect ENDPOINT`.
#[derive(clap::Args, Debug, Clone)]
pub struct BusArgs {
    /// Robot name: the {robot} in every key expression.
    #[arg(long, default_value = "lwr")]
    pub robot: String,
    /// zenoh JSON5 config file (see deploy/zenoh/); `--connect` still adds endpoints.
    #[arg(long, value_name = "CONFIG")]
    pub zenoh: Option<PathBuf>,
    /// Router endpoint to connect to [default: tcp/127.0.0.1:7447]. Repeatable: with more
    /// than one (e.g. the router and another component's `--listen`), the component runs
    /// as a zenoh peer linked to each.
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Run as a zenoh peer listening on ENDPOINT (repeatable), so that other components can
    /// link to this one directly with `--connect` instead of going through the router.
    /// Default: a client of the router, listening nowhere.
    #[arg(long, value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Run this process's threads under SCHED_FIFO at PRIO (1–99; a simulated hardware's
    /// tick thread one above, 99 at most, where the priority limit allows it) for a
    /// steadier cycle on a busy machine; needs root or CAP_SYS_NICE. Default: ordinary
    /// scheduling.
    #[arg(long, value_name = "PRIO", value_parser = clap::value_parser!(u8).range(1..=99))]
    pub rt_priority: Option<u8>,
    /// Pin this process's threads to these CPUs (e.g. `1` or `0,2-3`). Together with
    /// `--rt-priority`, put every process of the cycle on the same CPU: wake-ups then
    /// stay on one CPU (see strata_runtime::realtime). Default: any CPU.
    #[arg(long, value_name = "LIST")]
    pub cpus: Option<realtime::CpuList>,
    #[command(flatten)]
    pub security: SecurityArgs,
}

/// The secure profile's options (docs/SECURITY.md), shared by every role and the router.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct SecurityArgs {
    /// Link over mutual TLS with this component's identity from DIR (made by `strata
    /// certs`: DIR/ca.crt, DIR/<role>[/<id>].crt and .key) and apply the set's access
    /// control DIR/acl.json5 to every link. Endpoints are then `quic/HOST:PORT` (`tls/`
    /// works too; docs/SECURITY.md says why quic).
    #[arg(long, value_name = "DIR")]
    pub certs: Option<PathBuf>,
    /// With --certs: the identity to present, a certificate's common name (e.g.
    /// `operator`, `task/circle`) [default: this component's role and id].
    #[arg(long, value_name = "CN", requires = "certs")]
    pub identity: Option<String>,
    /// Link in the clear (tcp/) to endpoints that are not on loopback. Without it, such an
    /// endpoint is refused unless --certs is given: anyone who reaches a plain endpoint
    /// can command the robot.
    #[arg(long, conflicts_with = "certs")]
    pub insecure: bool,
}

impl SecurityArgs {
    /// The files of `identity` (or of `--identity`) in `--certs DIR`, if given.
    pub fn tls(&self, identity: &Identity) -> Result<Option<Tls>, Exit> {
        let Some(dir) = &self.certs else { return Ok(None) };
        let identity = match &self.identity {
            Some(cn) => Identity::parse(cn).map_err(|e| Exit::Input(format!("--identity: {e}")))?,
            None => identity.clone(),
        };
        let files = CertDir::new(dir);
        let acl = files.acl();
        if !acl.is_file() {
            return Err(Exit::Input(format!(
                "{}: no access control in the certificate directory (make it with `strata certs --set FILE --out {}`)",
                acl.display(),
                dir.display()
            )));
        }
        Ok(Some(Tls { ca: files.ca_cert(), cert: files.cert(&identity), key: files.key(&identity), access_control: Some(acl) }))
    }

    /// Puts the secure profile into `options`, and logs the access control's refusals.
    pub fn apply(&self, options: &mut BusOptions, identity: &Identity) -> Result<(), Exit> {
        options.insecure = self.insecure;
        options.tls = self.tls(identity)?;
        if options.tls.is_some() {
            acl_log::install(&identity.common_name());
        }
        Ok(())
    }
}

impl BusArgs {
    /// Session options of a client component.
    pub fn options(&self) -> BusOptions {
        let connect = if self.connect.is_empty() && self.zenoh.is_none() { vec![DEFAULT_ENDPOINT.to_owned()] } else { self.connect.clone() };
        // A component that listens, or links to more than one endpoint, must be a peer:
        // a client holds exactly one session, to one router.
        let mode = if self.listen.is_empty() && connect.len() <= 1 { SessionMode::Client } else { SessionMode::Peer };
        BusOptions { config: self.zenoh.clone(), connect, listen: self.listen.clone(), ..BusOptions::new(&self.robot, mode) }
    }

    /// Opens the session as `identity` (the certificate it presents with `--certs`),
    /// naming the endpoint when no router answers. With `--rt-priority` the process first
    /// switches to SCHED_FIFO, so that zenoh's threads inherit it.
    pub fn open_as(&self, identity: &Identity) -> Result<Bus, Exit> {
        strata_bus::keys::check_id(&self.robot).map_err(|e| Exit::Input(format!("--robot: {e}")))?;
        apply_scheduling(self.rt_priority, self.cpus.as_ref().map(|c| c.0.as_slice()))?;
        let mut options = self.options();
        self.security.apply(&mut options, identity)?;
        match Bus::open(&options) {
            // A direct link is an optimisation: when its port is taken (another set grabbed
            // it between the launcher picking it and this process binding it), go on
            // without it; the peers linked to it reach this component through the router.
            Err(BusError::Open(e)) if !options.listen.is_empty() => {
                eprintln!("strata: cannot listen on {} ({e}); going on without the direct link", options.listen.join(", "));
                let fallback = BusOptions { listen: Vec::new(), ..options };
                Bus::open(&fallback).map_err(Exit::from)
            }
            other => other.map_err(Exit::from),
        }
    }
}

/// Pins the calling thread to `cpus` and switches it to SCHED_FIFO at `priority` (see
/// [`realtime`]); `None` leaves either alone. Call before opening the bus, so that
/// zenoh's threads inherit both. A refusal is a failure (exit 1): a control process asked
/// to run realtime must not silently run without it.
pub fn apply_scheduling(priority: Option<u8>, cpus: Option<&[usize]>) -> Result<(), Exit> {
    if let Some(cpus) = cpus {
        realtime::set_cpu_affinity(cpus).map_err(|e| Exit::Failure(format!("--cpus: {e}")))?;
    }
    if let Some(p) = priority {
        realtime::set_fifo_priority(p).map_err(|e| Exit::Failure(format!("--rt-priority {p}: {e}")))?;
    }
    Ok(())
}

/// A flag that turns true on SIGINT or SIGTERM: the loop of every node polls it and
/// stops cleanly (tokens withdrawn, session closed). Installable once per process.
pub fn stop_flag() -> Result<std::sync::Arc<std::sync::atomic::AtomicBool>, Exit> {
    let flag = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let set = flag.clone();
    ctrlc::set_handler(move || set.store(true, std::sync::atomic::Ordering::SeqCst))
        .map_err(|e| Exit::Failure(format!("cannot install the signal handler: {e}")))?;
    Ok(flag)
}

/// A TOML number, integer or float, as f64 (config parsers accept `1` where `1.0` is meant).
pub fn toml_number(v: &toml::Value) -> Option<f64> {
    match v {
        toml::Value::Integer(i) => Some(*i as f64),
        toml::Value::Float(f) => Some(*f),
        _ => None,
    }
}

/// Asks the hardware's queryable (`strata/{robot}/model`) for its Model until one answers, `timeout` seconds
/// at most, or `stop` is set: how every role learns the robot it works for. Logs as
/// `strata`; see [`wait_for_model_as`].
pub fn wait_for_model(bus: &Bus, timeout: f64, stop: &std::sync::atomic::AtomicBool) -> Result<strata_schemas::Model, Exit> {
    wait_for_model_as(bus, "strata", timeout, stop)
}

/// [`wait_for_model`], its log lines starting with `who` (e.g. `strata task joints`).
///
/// Every query gathers all the replies that come within 0.5 s and takes the first that
/// decodes. Anyone can serve the key, so a reply that does not decode (a broken or hostile
/// peer, a build of another schema version) is skipped, logged once per distinct reason,
/// and the wait goes on: only when `timeout` has passed with nothing but such replies does
/// it fail, saying so.
pub fn wait_for_model_as(bus: &Bus, who: &str, timeout: f64, stop: &std::sync::atomic::AtomicBool) -> Result<strata_schemas::Model, Exit> {
    let key = bus.keys().model();
    let deadline = std::time::Instant::now() + Duration::from_secs_f64(timeout.max(0.0));
    let mut skipped = Skipped::default();
    loop {
        if stop.load(std::sync::atomic::Ordering::SeqCst) {
            return Err(Exit::Failure("stopped while waiting for the Model".into()));
        }
        for reply in bus.query_all::<strata_schemas::Model>(&key, Duration::from_millis(500))? {
            match reply {
                Ok(model) => return Ok(model),
                Err(e) => {
                    if let Some(line) = skipped.add(&e) {
                        eprintln!("{who}: skipped a Model reply on {key} that does not decode: {line}");
                    }
                }
            }
        }
        if std::time::Instant::now() > deadline {
            return Err(Exit::Failure(match skipped.count {
                0 => format!("no Model on {key} within {timeout} s (is the hardware node running?)"),
                n => format!(
                    "only undecodable replies on {key} within {timeout} s ({n} replies, none a Model of schema version {}: {}); is the hardware node a build of another version?",
                    strata_schemas::SCHEMA_VERSION,
                    skipped.reasons.join("; ")
                ),
            }));
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// The Model replies [`wait_for_model_as`] skipped: how many, and the distinct reasons,
/// each logged once; a peer inventing new garbage every time gets [`Skipped::LOGGED`] lines.
#[derive(Default)]
struct Skipped {
    count: usize,
    reasons: Vec<String>,
}

impl Skipped {
    /// The most distinct reasons logged (and named in the final error).
    const LOGGED: usize = 5;

    /// Counts `error`; the line to log if its reason is new, `None` if it was seen or
    /// enough were logged.
    fn add(&mut self, error: &strata_schemas::DecodeError) -> Option<String> {
        self.count += 1;
        let reason = error.to_string();
        if self.reasons.len() > Self::LOGGED || self.reasons.contains(&reason) {
            return None;
        }
        if self.reasons.len() == Self::LOGGED {
            self.reasons.push("…".into());
            return Some(format!("{reason} (further undecodable replies are skipped without a log line)"));
        }
        self.reasons.push(reason.clone());
        Some(reason)
    }
}

#[cfg(test)]
mod tests {
    use super::Skipped;
    use strata_schemas::DecodeError;

    #[test]
    fn each_reason_is_logged_once_and_at_most_a_few_are() {
        let mut skipped = Skipped::default();
        let short = DecodeError::MissingHeader { len: 1 };
        let version = DecodeError::WrongVersion { found: 2, expected: 3 };
        assert_eq!(skipped.add(&short).as_deref(), Some("payload of 1 bytes is shorter than the 3-byte header"));
        assert_eq!(skipped.add(&short), None);
        assert_eq!(skipped.add(&version).as_deref(), Some("schema version 2, expected 3"));
        assert_eq!(skipped.add(&short), None);
        assert_eq!(skipped.count, 4);
        for needed in 1..=3 {
            assert!(skipped.add(&DecodeError::Truncated { needed }).is_some());
        }
        let last = skipped.add(&DecodeError::Truncated { needed: 4 }).unwrap();
        assert!(last.ends_with("(further undecodable replies are skipped without a log line)"), "{last}");
        assert_eq!(skipped.add(&DecodeError::Truncated { needed: 5 }), None);
        assert_eq!(skipped.add(&short), None);
        assert_eq!(skipped.count, 10);
        assert_eq!(skipped.reasons.len(), Skipped::LOGGED + 1);
        assert_eq!(skipped.reasons.last().unwrap(), "…");
    }
}
