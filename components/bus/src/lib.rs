//! # strata-bus
//!
//! Strata's zenoh layer, and the only crate that knows zenoh: opening (and closing) a
//! session from a config file or an endpoint, the key expressions of the contract
//! (docs/ARCHITECTURE.md §3), typed publishers and subscribers that speak
//! [`strata_schemas`] payloads, liveliness tokens, the model queryable and the launcher's
//! text queryables. It knows nothing of the math, nor of processes: command-line options,
//! signals, scheduling and how a node runs live in strata-runtime.
//!
//! Topology (docs/ARCHITECTURE.md §5): one zenoh router (`strata router`), every component
//! a client of it. On loopback with multicast scouting off, peers neither find nor relay
//! for each other, so the router is where all traffic meets — unless components are linked
//! directly as peers (`--listen` / several `--connect`, what `strata run --topology mesh`
//! does for the cycle's hardware, tasks and combiner).

pub mod keys;
pub mod ros2;

use std::fmt;
use std::marker::PhantomData;
use std::path::PathBuf;
use std::time::Duration;
use strata_schemas::{decode, encode, DecodeError, Message};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::sample::SampleKind;
use zenoh::Wait;

pub use keys::{Keys, Role};

/// The `{robot}` of a session that carries every robot's keys and uses none itself (the
/// router): its key expressions (`strata/*/…`) match every robot's.
pub const EVERY_ROBOT: &str = "*";

/// The router endpoint components connect to by default.
pub const DEFAULT_ENDPOINT: &str = "tcp/127.0.0.1:7447";

/// How a component's session is set up.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SessionMode {
    /// A client of a router: every component, by default.
    Client,
    /// A peer: talks directly to the peers it is linked with (`connect`/`listen`) and
    /// through the router to everyone else. Used to take the router off the cycle's
    /// hot path (hardware ↔ tasks ↔ combiner).
    Peer,
    /// The router itself.
    Router,
}

/// The largest message a Strata session accepts from a link (zenoh's
/// `transport/link/rx/max_message_size`; its default is 1 GiB).
pub const MAX_MESSAGE_BYTES: usize = 4 * 1024 * 1024;

/// Where a session comes from: a zenoh config file, or endpoints on the command line.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BusOptions {
    /// Robot name, the `{robot}` of every key (default `lwr`).
    pub robot: String,
    /// A zenoh JSON5 config file; its settings win over `mode`, `connect` and `listen`.
    pub config: Option<PathBuf>,
    /// Client or router.
    pub mode: SessionMode,
    /// Endpoints to connect to (client default: [`DEFAULT_ENDPOINT`]).
    pub connect: Vec<String>,
    /// Endpoints to listen on (router default: [`DEFAULT_ENDPOINT`]).
    pub listen: Vec<String>,
    /// Mutual TLS on every link and an access-control policy (docs/SECURITY.md); `None`:
    /// plain TCP, which only loopback endpoints may use unless `insecure`.
    pub tls: Option<Tls>,
    /// Allow plain TCP to other hosts (`--insecure`).
    pub insecure: bool,
}

/// The files of one component's identity (`strata certs`, docs/SECURITY.md).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Tls {
    /// The set's CA certificate: the only one this session trusts.
    pub ca: PathBuf,
    /// This component's certificate (common name = its role/id) and private key, which it
    /// presents both when it listens and when it connects.
    pub cert: PathBuf,
    pub key: PathBuf,
    /// zenoh's `access_control` section (JSON5), applied to every link of this session.
    pub access_control: Option<PathBuf>,
}

impl BusOptions {
    /// A client of the router at `endpoint`.
    pub fn client(robot: &str, endpoint: &str) -> Self {
        BusOptions { connect: vec![endpoint.into()], ..BusOptions::new(robot, SessionMode::Client) }
    }

    /// A router listening on `endpoint`.
    pub fn router(endpoint: &str) -> Self {
        BusOptions { listen: vec![endpoint.into()], ..BusOptions::new(EVERY_ROBOT, SessionMode::Router) }
    }

    /// A session of `mode` for `robot` with no endpoints, plain TCP.
    pub fn new(robot: &str, mode: SessionMode) -> Self {
        BusOptions { robot: robot.into(), config: None, mode, connect: Vec::new(), listen: Vec::new(), tls: None, insecure: false }
    }

    fn zenoh_config(&self) -> Result<zenoh::Config, BusError> {
        let setting = |what: &str, e: zenoh::Error| BusError::Config(format!("{what}: {e}"));
        let mut config = match &self.config {
            Some(path) => zenoh::Config::from_file(path).map_err(|e| BusError::Config(format!("{}: {e}", path.display())))?,
            None => {
                let mut config = zenoh::Config::default();
                let mode = match self.mode {
                    SessionMode::Client => "\"client\"",
                    SessionMode::Peer => "\"peer\"",
                    SessionMode::Router => "\"router\"",
                };
                config.insert_json5("mode", mode).map_err(|e| setting("mode", e))?;
                // Loopback deployments: no multicast discovery, the router is configured.
                config.insert_json5("scouting/multicast/enabled", "false").map_err(|e| setting("scouting", e))?;
                // Room for 16 express samples per link instead of zenoh's 2. With 2, a
                // router fanning in many tasks' contributions waits up to 1 ms per sample for
                // a slot and then drops it (cycle bench, 16 tasks at 500 Hz through the
                // router: 35–45 % misses with 2, 6–7 % with 16; 64 tasks in lockstep: 3 → 58
                // cycles/s). Batching the contributions instead (not express) did better
                // still for 64 tasks in lockstep (≈ 200 cycles/s) but cost every realtime
                // set ≈ 70 µs of p50 latency and more at p99, so every sample stays express.
                config
                    .insert_json5("transport/link/tx/queue/size/real_time", "16")
                    .map_err(|e| setting("queue", e))?;
                // No Strata message comes near 4 MiB (a State is ≈ 1 kB, a Model its URDF's
                // text); zenoh's 1 GiB let one peer's 12.8 MB contribution hold up a router's
                // link to the combiner for several cycles. Larger messages are dropped on
                // receipt, before they take a link's time.
                config
                    .insert_json5("transport/link/rx/max_message_size", &MAX_MESSAGE_BYTES.to_string())
                    .map_err(|e| setting("max_message_size", e))?;
                // A cut link: zenoh's 10 s lease kept the dead link, and QUIC's loss
                // recovery, backing off through the cut, came back 1.3–1.9 s after the
                // link did. With a 1 s lease (keep-alives every 250 ms; every cycle sends
                // far more) both ends close it during the cut, and a client tries its
                // router again every ≤ 300 ms, each attempt given 500 ms (zenoh's 10 s
                // would outlast the cut with one lost handshake): back ≤ 0.8 s after the
                // link (docs/ARCHITECTURE.md §5, tests/hosts.rs).
                for (key, value) in [
                    ("transport/link/tx/lease", LEASE_MS.to_string()),
                    ("transport/unicast/open_timeout", OPEN_TIMEOUT_MS.to_string()),
                    ("connect/retry", "{ period_init_ms: 100, period_max_ms: 300, period_increase_factor: 1.5 }".to_owned()),
                ] {
                    config.insert_json5(key, &value).map_err(|e| setting(key, e))?;
                }
                if self.mode == SessionMode::Client {
                    // The first connection, too, is tried again (zenoh tries a client's
                    // once): a client started just before its router, or whose first
                    // QUIC handshake packet was lost, would give up within 500 ms.
                    let timeout = CONNECT_TIMEOUT_MS.to_string();
                    config.insert_json5("connect/timeout_ms", &timeout).map_err(|e| setting("connect/timeout_ms", e))?;
                }
                config
            }
        };
        if !self.connect.is_empty() {
            let endpoints = json_list(&self.connect);
            config
                .insert_json5("connect/endpoints", &endpoints)
                .map_err(|e| setting(&format!("connect {endpoints}"), e))?;
        }
        if !self.listen.is_empty() {
            let endpoints = json_list(&self.listen);
            config
                .insert_json5("listen/endpoints", &endpoints)
                .map_err(|e| setting(&format!("listen {endpoints}"), e))?;
        } else if self.config.is_none() && self.mode == SessionMode::Peer {
            // zenoh's default for a peer is to listen on every interface (tcp/[::]:0). A
            // peer listens on a free loopback port instead: the other peers of the machine
            // still link to it directly (the estimator's Constraints reach the tasks that
            // way), nothing beyond the machine can.
            let scheme = if self.tls.is_some() { SECURE_SCHEME } else { "tcp" };
            let endpoint = json_list(&[format!("{scheme}/127.0.0.1:0")]);
            config
                .insert_json5("listen/endpoints", &endpoint)
                .map_err(|e| setting(&format!("listen {endpoint}"), e))?;
        }
        if let Some(tls) = &self.tls {
            apply_tls(&mut config, tls)?;
        }
        check_endpoints(&config, self.tls.is_some(), self.insecure)?;
        Ok(config)
    }
}

/// Mutual TLS with `tls`'s identity on every link, and its access control.
fn apply_tls(config: &mut zenoh::Config, tls: &Tls) -> Result<(), BusError> {
    for p in [&tls.ca, &tls.cert, &tls.key] {
        if !p.is_file() {
            return Err(BusError::Config(format!("{}: no such file (make the set's certificates with `strata certs`)", p.display())));
        }
    }
    let path = |p: &PathBuf| serde_json::to_string(&p.display().to_string()).expect("strings serialise");
    let settings = [
        ("root_ca_certificate", path(&tls.ca)),
        ("listen_certificate", path(&tls.cert)),
        ("listen_private_key", path(&tls.key)),
        ("connect_certificate", path(&tls.cert)),
        ("connect_private_key", path(&tls.key)),
        // Both ends present a certificate from the set's CA, and a connecting node checks
        // that the listener's certificate names the address it dialled.
        ("enable_mtls", "true".to_owned()),
        ("verify_name_on_connect", "true".to_owned()),
        // A link whose certificate expires is closed rather than kept.
        ("close_link_on_expiration", "true".to_owned()),
    ];
    for (key, value) in settings {
        config
            .insert_json5(&format!("transport/link/tls/{key}"), &value)
            .map_err(|e| BusError::Config(format!("tls {key}: {e}")))?;
    }
    if let Some(acl) = &tls.access_control {
        let text = std::fs::read_to_string(acl).map_err(|e| BusError::Config(format!("{}: {e}", acl.display())))?;
        config
            .insert_json5("access_control", &text)
            .map_err(|e| BusError::Config(format!("{}: {e}", acl.display())))?;
    }
    Ok(())
}

/// The transports of the secure profile: both mutual TLS (TLS 1.3 inside QUIC for
/// `quic/`), both read `transport/link/tls`. `quic/` is the one Strata uses: zenoh
/// 1.10.2's `tls/` link reads and writes one TLS stream from two tasks at once
/// (eclipse-zenoh/zenoh#2557), which dropped the links of a set across hosts within a
/// second at 500 Hz (docs/SECURITY.md).
pub const SECURE_SCHEMES: [&str; 2] = ["quic", "tls"];

/// The scheme of the secure profile's endpoints.
pub const SECURE_SCHEME: &str = "quic";

/// A free port on loopback for `scheme` (UDP for `quic`, TCP otherwise), as the
/// endpoint `scheme/127.0.0.1:PORT`: free a moment ago.
pub fn free_loopback_endpoint(scheme: &str) -> std::io::Result<String> {
    let port = if scheme == "quic" {
        std::net::UdpSocket::bind("127.0.0.1:0")?.local_addr()?.port()
    } else {
        std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port()
    };
    Ok(format!("{scheme}/127.0.0.1:{port}"))
}

/// The host of an endpoint `proto/host:port[#…]` (`tcp/127.0.0.1:7447` → `127.0.0.1`).
fn endpoint_host(endpoint: &str) -> Option<(&str, &str)> {
    let (proto, rest) = endpoint.split_once('/')?;
    let address = rest.split(['#', '?']).next().unwrap_or(rest);
    let host = match address.strip_prefix('[') {
        Some(v6) => v6.split(']').next().unwrap_or(v6),
        None => address.rsplit_once(':').map_or(address, |(h, _)| h),
    };
    Some((proto, host))
}

/// Whether `host` is this machine's loopback: 127.0.0.0/8, ::1 or localhost.
pub fn is_loopback(host: &str) -> bool {
    host == "localhost" || host.parse::<std::net::IpAddr>().is_ok_and(|a| a.is_loopback())
}

/// A secure session links over `tls/` only; a plain one only on loopback, unless
/// `insecure` (docs/SECURITY.md).
fn check_endpoints(config: &zenoh::Config, secure: bool, insecure: bool) -> Result<(), BusError> {
    let mode = config
        .get_json("mode")
        .ok()
        .and_then(|m| serde_json::from_str::<String>(&m).ok())
        .unwrap_or_else(|| "peer".into());
    let mut endpoints = Vec::new();
    for key in ["connect/endpoints", "listen/endpoints"] {
        if let Ok(text) = config.get_json(key) {
            match serde_json::from_str::<serde_json::Value>(&text) {
                // Per mode: only this session's.
                Ok(serde_json::Value::Object(per_mode)) => per_mode.get(&mode).into_iter().for_each(|v| collect_strings(v, &mut endpoints)),
                Ok(value) => collect_strings(&value, &mut endpoints),
                Err(_) => {}
            }
        }
    }
    for e in &endpoints {
        let Some((proto, host)) = endpoint_host(e) else { continue };
        if secure && !SECURE_SCHEMES.contains(&proto) {
            return Err(BusError::Config(format!("endpoint {e}: a secure session links over quic/ or tls/ only (e.g. quic/{host}:7447)")));
        }
        if !secure && !insecure && !is_loopback(host) {
            return Err(BusError::Config(format!(
                "endpoint {e} is not on loopback and the session is not secure: anyone who reaches it could \
                 command the robot. Make the set's certificates (`strata certs --set FILE --out DIR`) and run \
                 with `--certs DIR` (or `strata run --secure`), or pass `--insecure` to link in the clear anyway"
            )));
        }
    }
    Ok(())
}

/// Every string in a JSON list of endpoints.
fn collect_strings(value: &serde_json::Value, out: &mut Vec<String>) {
    match value {
        serde_json::Value::String(s) => out.push(s.clone()),
        serde_json::Value::Array(items) => items.iter().for_each(|v| collect_strings(v, out)),
        _ => {}
    }
}

fn json_list(items: &[String]) -> String {
    serde_json::to_string(items).expect("strings serialise")
}

/// Why the bus could not do what was asked.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum BusError {
    /// The zenoh configuration is unusable.
    Config(String),
    /// The session could not be opened (no router at the endpoint, port in use, …).
    Open(String),
    /// A declaration or a put failed.
    Zenoh(String),
}

impl fmt::Display for BusError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            BusError::Config(e) => write!(f, "zenoh config: {e}"),
            BusError::Open(e) => write!(f, "cannot open the zenoh session: {e}"),
            BusError::Zenoh(e) => write!(f, "zenoh: {e}"),
        }
    }
}

impl std::error::Error for BusError {}

fn zenoh_error(e: zenoh::Error) -> BusError {
    BusError::Zenoh(e.to_string())
}

/// How long a link may stay silent before both ends close it, ms (zenoh: 10 000).
pub const LEASE_MS: u64 = 1000;
/// How long one attempt to open a link may take, ms (zenoh: 10 000).
pub const OPEN_TIMEOUT_MS: u64 = 500;

/// How long a client keeps trying to reach its router when the session opens, ms.
pub const CONNECT_TIMEOUT_MS: u64 = 2000;

/// The zenoh runtime of a Strata process (zenoh-runtime's RON syntax): the receive,
/// network and accept pools handed over to the application pool, which keeps one worker,
/// so that a sample is received and handled on one thread. A link is read by the reactor
/// of the pool that made it (network: links this process opened; accept: links it
/// accepted): on their own threads every sample woke that thread, then the application's
/// (README, cost per cycle: the launcher 166–176 → 116–130 µs per cycle, lockstep surface
/// tracking 3.2–3.4× → 3.7–4.0× real time). zenoh's default (two receive workers beside
/// the application's) wakes more threads still. The transmit pool keeps its thread: a
/// callback that queues more than a link's real-time slots waits for it
/// ([`ZENOH_RUNTIME_ONE_THREAD`]).
pub const ZENOH_RUNTIME: &str = "(rx: (handover: app), net: (handover: app), acc: (handover: app), app: (worker_threads: 1))";

/// The runtime of a task in a process of its own, which answers each State with one
/// Contribution: every zenoh pool on the one application worker, so that a State is
/// received, answered and the answer sent on one thread, without waking a transmit thread
/// (README, cycle benchmark: the task's CPU per cycle 88 → 52 µs in lockstep, context
/// switches 3.5 → 1.0). Only for a process whose callbacks send a sample or two each: one
/// that queues more than a link's 16 real-time slots before it returns waits for a
/// transmit task that cannot run until it returns (64 co-located tasks on this runtime,
/// each answering the one State, stopped coming up). The hardware and the combiner on it
/// once left a set of 16 co-located tasks half up (5 of 16 tokens seen in 200 s), which
/// [`ZENOH_RUNTIME`], its transmit thread kept, never did: they keep that.
pub const ZENOH_RUNTIME_ONE_THREAD: &str = "(rx: (handover: app), tx: (handover: app), net: (handover: app), acc: (handover: app), app: (worker_threads: 1))";

/// Where zenoh reads its runtime from, once, when its first runtime starts.
const ZENOH_RUNTIME_ENV: &str = "ZENOH_RUNTIME";

/// The runtime a Strata process set for itself, which its children inherit with
/// `ZENOH_RUNTIME`: theirs is then not an operator's but replaced by their own role's.
pub const ZENOH_RUNTIME_SET_BY_STRATA_ENV: &str = "STRATA_ZENOH_RUNTIME";

/// Sets `runtime` ([`ZENOH_RUNTIME`] or [`ZENOH_RUNTIME_ONE_THREAD`]) for this process,
/// unless the environment names another that Strata did not set (kept: an operator's
/// experiment, passed on to every child of `strata run`). Call it first in `main`, before
/// any thread starts and before zenoh is used. Returns the runtime in force.
pub fn configure_zenoh_runtime(runtime: &str) -> String {
    let inherited = std::env::var(ZENOH_RUNTIME_SET_BY_STRATA_ENV).ok();
    match std::env::var(ZENOH_RUNTIME_ENV) {
        Ok(own) if !own.trim().is_empty() && inherited.as_deref() != Some(own.as_str()) => own,
        _ => {
            std::env::set_var(ZENOH_RUNTIME_ENV, runtime);
            std::env::set_var(ZENOH_RUNTIME_SET_BY_STRATA_ENV, runtime);
            runtime.to_owned()
        }
    }
}

/// An open zenoh session bound to one robot's keys. A clone is another handle on the
/// same session (tasks co-located in one process share it); [`Bus::close`] on any
/// handle closes it for all.
#[derive(Clone)]
pub struct Bus {
    session: zenoh::Session,
    keys: Keys,
}

impl Bus {
    /// Opens the session. A client tries its router for up to [`CONNECT_TIMEOUT_MS`]
    /// and fails with [`BusError::Open`] if none answers.
    pub fn open(options: &BusOptions) -> Result<Bus, BusError> {
        let config = options.zenoh_config()?;
        let session = zenoh::open(config).wait().map_err(|e| BusError::Open(e.to_string()))?;
        Ok(Bus { session, keys: Keys::new(&options.robot) })
    }

    /// The key expressions of this robot.
    pub fn keys(&self) -> &Keys {
        &self.keys
    }

    /// A publisher of `M` on `key`, tuned for the control cycle: express (no batching),
    /// real-time priority, and dropping rather than blocking when congested (a stale
    /// sample is worthless to a 2 ms loop).
    pub fn publisher<M: Message>(&self, key: &str) -> Result<Publisher<M>, BusError> {
        self.declare_publisher(key, CongestionControl::Drop)
    }

    /// A publisher like [`Bus::publisher`] that never drops: when the link is congested,
    /// `put` waits (zenoh's `CongestionControl::Block`). For lockstep runs, where the
    /// cycle waits anyway and every sample counts — a dropped Truth or State sample would
    /// make the launcher's figures differ between two identical runs.
    pub fn publisher_lossless<M: Message>(&self, key: &str) -> Result<Publisher<M>, BusError> {
        self.declare_publisher(key, CongestionControl::Block)
    }

    fn declare_publisher<M: Message>(&self, key: &str, congestion: CongestionControl) -> Result<Publisher<M>, BusError> {
        self.declare_publisher_at(key, congestion, Priority::RealTime, true)
    }

    fn declare_publisher_at<M: Message>(&self, key: &str, congestion: CongestionControl, priority: Priority, express: bool) -> Result<Publisher<M>, BusError> {
        let inner = self
            .session
            .declare_publisher(key.to_owned())
            .express(express)
            .priority(priority)
            .congestion_control(congestion)
            .wait()
            .map_err(zenoh_error)?;
        Ok(Publisher { inner, _message: PhantomData })
    }

    /// A publisher for a report off the cycle (the combiner's TaskErrors): zenoh's data
    /// priority and batching, so that a large report does not queue on the real-time lane
    /// beside the Commands; lossless in lockstep, dropping when congested in realtime (a
    /// stalled observer must not hold up the one who reports; a receiver tells a lost one
    /// from the report's counter).
    pub fn report_publisher_for<M: Message>(&self, key: &str, lockstep: bool) -> Result<Publisher<M>, BusError> {
        let congestion = if lockstep { CongestionControl::Block } else { CongestionControl::Drop };
        self.declare_publisher_at(key, congestion, Priority::Data, false)
    }

    /// [`Bus::publisher_lossless`] in lockstep, [`Bus::publisher`] in realtime.
    pub fn publisher_for<M: Message>(&self, key: &str, lockstep: bool) -> Result<Publisher<M>, BusError> {
        if lockstep {
            self.publisher_lossless(key)
        } else {
            self.publisher(key)
        }
    }

    /// Calls `handler` for every payload on `key` (which may hold wildcards), decoded as
    /// `M`; a payload that does not decode is handed over as the error, never dropped
    /// silently.
    pub fn subscribe<M, F>(&self, key: &str, handler: F) -> Result<Subscription, BusError>
    where
        M: Message + Send + 'static,
        F: Fn(Received<M>) + Send + Sync + 'static,
    {
        self.subscribe_with_limit(key, |_| usize::MAX, handler)
    }

    /// [`Bus::subscribe`] with a size limit per key, checked before anything is decoded: a
    /// payload longer than `limit(key)` bytes is handed over as
    /// [`DecodeError::OverSize`](strata_schemas::DecodeError::OverSize), so one oversized
    /// input costs the receiver nothing but its length.
    pub fn subscribe_with_limit<M, L, F>(&self, key: &str, limit: L, handler: F) -> Result<Subscription, BusError>
    where
        M: Message + Send + 'static,
        L: Fn(&str) -> usize + Send + Sync + 'static,
        F: Fn(Received<M>) + Send + Sync + 'static,
    {
        let inner = self
            .session
            .declare_subscriber(key.to_owned())
            .callback(move |sample| {
                let key = sample.key_expr().as_str().to_owned();
                let (len, limit) = (sample.payload().len(), limit(&key));
                let message = if len > limit { Err(strata_schemas::DecodeError::OverSize { len, limit }) } else { decode::<M>(&sample.payload().to_bytes()) };
                handler(Received { key, message });
            })
            .wait()
            .map_err(zenoh_error)?;
        Ok(Subscription { _inner: inner })
    }

    /// Declares this component alive as `role`/`id` until the token is dropped (or the
    /// process dies: the router then withdraws it).
    pub fn alive_token(&self, role: Role, id: &str) -> Result<AliveToken, BusError> {
        let token = self.session.liveliness().declare_token(self.keys.alive(role, id)).wait().map_err(zenoh_error)?;
        Ok(AliveToken { _token: token })
    }

    /// Calls `handler` for every component of `role` (all roles with `None`) that appears
    /// or disappears, starting with those already alive.
    pub fn watch_alive<F>(&self, role: Option<Role>, handler: F) -> Result<Subscription, BusError>
    where
        F: Fn(Liveliness) + Send + Sync + 'static,
    {
        let prefix = self.keys.alive_prefix();
        let key = match role {
            Some(role) => format!("{prefix}/{}/*", role.as_str()),
            None => format!("{prefix}/**"),
        };
        let inner = self
            .session
            .liveliness()
            .declare_subscriber(key)
            .history(true)
            .callback(move |sample| {
                if let Some((role, id)) = keys::parse_alive(&prefix, sample.key_expr().as_str()) {
                    handler(Liveliness { role, id, alive: sample.kind() == SampleKind::Put });
                }
            })
            .wait()
            .map_err(zenoh_error)?;
        Ok(Subscription { _inner: inner })
    }

    /// Answers every query on `key` with `reply()` encoded (the hardware's Model).
    pub fn serve<M, F>(&self, key: &str, reply: F) -> Result<Service, BusError>
    where
        M: Message,
        F: Fn() -> M + Send + Sync + 'static,
    {
        let inner = self
            .session
            .declare_queryable(key.to_owned())
            .callback(move |query| {
                let payload = encode(&reply());
                if let Err(e) = query.reply(query.key_expr().clone(), payload).wait() {
                    eprintln!("strata-bus: reply on {} failed: {e}", query.key_expr());
                }
            })
            .wait()
            .map_err(zenoh_error)?;
        Ok(Service { _inner: inner })
    }

    /// Queries `key` and returns the first reply that decodes as `M`, as soon as it
    /// arrives; when no reply decodes, the first one's [`DecodeError`]; `None` if nobody
    /// answers within `timeout`. Anyone may serve a key, so a reply that does not decode
    /// (a broken or hostile peer, another build) never hides one that does; to see every
    /// reply, use [`Bus::query_all`].
    pub fn query<M: Message>(&self, key: &str, timeout: Duration) -> Result<Option<Result<M, DecodeError>>, BusError> {
        let mut undecodable = None;
        for reply in self.query_all::<M>(key, timeout)? {
            match reply {
                Ok(message) => return Ok(Some(Ok(message))),
                Err(e) => {
                    undecodable.get_or_insert(e);
                }
            }
        }
        Ok(undecodable.map(Err))
    }

    /// Queries `key` and yields every reply, decoded as `M` (or why it is not one), as it
    /// arrives, until every queryable has answered or `timeout` has passed. Replies are
    /// not consolidated: zenoh's default keeps only the last reply per key, so of two
    /// queryables answering on one key (the hardware and a broken peer) only one would be
    /// heard. Error replies (and zenoh's timeout notice) are left out.
    pub fn query_all<M: Message>(&self, key: &str, timeout: Duration) -> Result<Replies<M>, BusError> {
        let inner = self
            .session
            .get(key.to_owned())
            .consolidation(zenoh::query::ConsolidationMode::None)
            .timeout(timeout)
            .wait()
            .map_err(zenoh_error)?;
        Ok(Replies { inner, _message: PhantomData })
    }

    /// Calls `handler(key, payload, receive time in ns since the Unix epoch)` for every
    /// sample on `key` (wildcards allowed), undecoded: the launcher's recording.
    pub fn subscribe_raw<F>(&self, key: &str, handler: F) -> Result<Subscription, BusError>
    where
        F: Fn(&str, Vec<u8>, u64) + Send + Sync + 'static,
    {
        let inner = self
            .session
            .declare_subscriber(key.to_owned())
            .callback(move |sample| {
                handler(sample.key_expr().as_str(), sample.payload().to_bytes().into_owned(), unix_time_ns());
            })
            .wait()
            .map_err(zenoh_error)?;
        Ok(Subscription { _inner: inner })
    }

    /// Answers every query on `key` that carries a UTF-8 payload with `reply(payload)`:
    /// `Ok(text)` as a reply, `Err(text)` as an error reply (the hardware's `recover`).
    /// `reply` runs in zenoh's callback: one that waits belongs in
    /// [`Bus::serve_text_later`].
    pub fn serve_text<F>(&self, key: &str, reply: F) -> Result<Service, BusError>
    where
        F: Fn(&str) -> Result<String, String> + Send + Sync + 'static,
    {
        self.serve_text_later(key, move |query| {
            let answer = reply(query.text());
            query.answer(answer);
        })
    }

    /// Hands every query on `key` to `take` as a [`TextQuery`], which may be answered
    /// later from any thread (the launcher's control requests, `strata add-task` /
    /// `strata remove-task`, which its main loop answers): zenoh's callback returns at
    /// once, so a request that takes seconds does not hold up the process's zenoh worker,
    /// which reads its links too ([`ZENOH_RUNTIME`]).
    pub fn serve_text_later<F>(&self, key: &str, take: F) -> Result<Service, BusError>
    where
        F: Fn(TextQuery) + Send + Sync + 'static,
    {
        let inner = self
            .session
            .declare_queryable(key.to_owned())
            .callback(move |query| {
                let text = query.payload().map(|p| String::from_utf8_lossy(&p.to_bytes()).into_owned()).unwrap_or_default();
                take(TextQuery { query, text });
            })
            .wait()
            .map_err(zenoh_error)?;
        Ok(Service { _inner: inner })
    }

    /// Sends `payload` as a query on `key` and returns the first answer of a
    /// [`Bus::serve_text`] service (`Ok` reply or `Err` error reply); `None` if nobody
    /// answers within `timeout`.
    pub fn query_text(&self, key: &str, payload: &str, timeout: Duration) -> Result<Option<Result<String, String>>, BusError> {
        let replies = self
            .session
            .get(key.to_owned())
            .payload(payload.to_owned())
            .timeout(timeout)
            .wait()
            .map_err(zenoh_error)?;
        Ok(replies.recv().ok().map(|reply| match reply.result() {
            Ok(sample) => Ok(String::from_utf8_lossy(&sample.payload().to_bytes()).into_owned()),
            Err(e) => Err(String::from_utf8_lossy(&e.payload().to_bytes()).into_owned()),
        }))
    }

    /// The zenoh session, for what this crate does not wrap.
    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }

    /// Closes the session: every declaration still alive (publishers, subscriptions,
    /// tokens) is undeclared. Dropping the last handle closes it too; this says when, and
    /// reports a failure.
    pub fn close(self) -> Result<(), BusError> {
        self.session.close().wait().map_err(zenoh_error)
    }
}

/// One received payload: where it came from and what it decoded to.
#[derive(Debug, Clone, PartialEq)]
pub struct Received<M> {
    /// The concrete key it was published on.
    pub key: String,
    /// The message, or why the payload is not one.
    pub message: Result<M, DecodeError>,
}

/// A query of [`Bus::serve_text_later`], not answered yet. Dropped unanswered, the asker
/// gets no reply and waits out its timeout.
pub struct TextQuery {
    query: zenoh::query::Query,
    text: String,
}

impl TextQuery {
    /// Its payload as text (lossy UTF-8; empty without one).
    pub fn text(&self) -> &str {
        &self.text
    }

    /// Answers it: `Ok(text)` as a reply, `Err(text)` as an error reply.
    pub fn answer(self, result: Result<String, String>) {
        let sent = match result {
            Ok(ok) => self.query.reply(self.query.key_expr().clone(), ok).wait(),
            Err(e) => self.query.reply_err(e).wait(),
        };
        if let Err(e) = sent {
            eprintln!("strata-bus: reply on {} failed: {e}", self.query.key_expr());
        }
    }
}

/// A component appearing (`alive`) or disappearing.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Liveliness {
    /// Its role.
    pub role: Role,
    /// Its id within the role.
    pub id: String,
    /// True when it appeared, false when it left or died.
    pub alive: bool,
}

/// A typed publisher; see [`Bus::publisher`].
pub struct Publisher<M> {
    inner: zenoh::pubsub::Publisher<'static>,
    _message: PhantomData<fn(&M)>,
}

impl<M: Message> Publisher<M> {
    /// Encodes and publishes one message.
    pub fn put(&self, message: &M) -> Result<(), BusError> {
        self.inner.put(encode(message)).wait().map_err(zenoh_error)
    }

    /// Publishes raw bytes (tests of malformed input).
    pub fn put_raw(&self, bytes: Vec<u8>) -> Result<(), BusError> {
        self.inner.put(bytes).wait().map_err(zenoh_error)
    }
}

/// The replies of one query, decoded, in arrival order; see [`Bus::query_all`]. Each
/// `next` waits for the next reply; the iterator ends when the query does.
pub struct Replies<M> {
    inner: zenoh::handlers::FifoChannelHandler<zenoh::query::Reply>,
    _message: PhantomData<fn() -> M>,
}

impl<M: Message> Iterator for Replies<M> {
    type Item = Result<M, DecodeError>;

    fn next(&mut self) -> Option<Self::Item> {
        while let Ok(reply) = self.inner.recv() {
            if let Ok(sample) = reply.result() {
                return Some(decode::<M>(&sample.payload().to_bytes()));
            }
        }
        None
    }
}

/// Keeps a subscription alive; dropping it undeclares.
pub struct Subscription {
    _inner: zenoh::pubsub::Subscriber<()>,
}

/// Keeps a liveliness token declared; dropping it withdraws the token.
pub struct AliveToken {
    _token: zenoh::liveliness::LivelinessToken,
}

/// Keeps a queryable declared; dropping it undeclares.
pub struct Service {
    _inner: zenoh::query::Queryable<()>,
}

/// Now, in ns since the Unix epoch: the receive time [`Bus::subscribe_raw`] hands out.
pub fn unix_time_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn real_time_queue(config: &zenoh::Config) -> String {
        config.get_json("transport/link/tx/queue/size/real_time").expect("the key exists")
    }

    #[test]
    fn sessions_and_the_deploy_configs_give_express_samples_16_queue_slots_per_link() {
        let default = zenoh::Config::default();
        assert_eq!(real_time_queue(&default), "2", "zenoh's own default, which stalls a router fanning in many tasks");
        for options in [BusOptions::client("lwr", DEFAULT_ENDPOINT), BusOptions::router(DEFAULT_ENDPOINT)] {
            assert_eq!(real_time_queue(&options.zenoh_config().unwrap()), "16", "{:?}", options.mode);
        }
        for file in ["client.json5", "router.json5"] {
            let path = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../deploy/zenoh")).join(file);
            let options = BusOptions { config: Some(path), ..BusOptions::client("lwr", DEFAULT_ENDPOINT) };
            assert_eq!(real_time_queue(&options.zenoh_config().unwrap()), "16", "deploy/zenoh/{file}");
        }
    }

    #[test]
    fn sessions_and_the_deploy_configs_refuse_messages_over_4_mib() {
        let max = |config: &zenoh::Config| config.get_json("transport/link/rx/max_message_size").expect("the key exists");
        assert_eq!(max(&zenoh::Config::default()), "1073741824", "zenoh's own default");
        for options in [BusOptions::client("lwr", DEFAULT_ENDPOINT), BusOptions::router(DEFAULT_ENDPOINT)] {
            assert_eq!(max(&options.zenoh_config().unwrap()), MAX_MESSAGE_BYTES.to_string(), "{:?}", options.mode);
        }
        for file in ["client.json5", "router.json5"] {
            let path = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../deploy/zenoh")).join(file);
            let options = BusOptions { config: Some(path), ..BusOptions::client("lwr", DEFAULT_ENDPOINT) };
            assert_eq!(max(&options.zenoh_config().unwrap()), MAX_MESSAGE_BYTES.to_string(), "deploy/zenoh/{file}");
        }
    }
}
