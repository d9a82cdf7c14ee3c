//! `strata run deploy/<set>.toml [--lockstep] [--duration S] [--out DIR]`
//! (docs/ARCHITECTURE.md §6, §9):
//! validates a deploy file, writes every component's config into `DIR/config/`, starts
//! router, hardware, tasks, the set's estimator (if it has an `[estimator]`) and combiner
//! as child processes (each in its own process group, stderr to `DIR/logs/<name>.log`),
//! shows progress from its own bus subscriptions, stops every child (SIGTERM, then SIGKILL
//! after a grace period) and writes `DIR/metrics.json`; door and drawer sets also
//! `DIR/mechanism.csv` and `DIR/mechanism.png` ([`mechanism`]).
//!
//! Also in `DIR`: `recording.mcap`, every message of the run ([`record`]); PNG plots of
//! force, task errors, ‖q̇_v‖ and joints ([`series`], [`plot`]); `endpoint`, the router of
//! the set, and `robot`, its robot name, where `strata add-task` / `strata remove-task`
//! reach it ([`control`]). Children and their command lines: [`children`]; the launcher's
//! view of the bus: [`observe`], feeding [`monitor`]; metrics.json: [`metrics`].
//! `--set KEY=VALUE` changes the deploy file before it is checked ([`overrides`]);
//! `strata experiment` sweeps it ([`experiment`]).
//!
//! Exit status: 0 the run reached its duration; 1 a child exited on its own (named, with
//! the tail of its log), the set could not be started, or the hardware refused every
//! Command it was sent for 2 s (with its last logged refusal) — except the estimator,
//! whose tasks fall back to zero force: its exit is reported, counted (`estimator_exits`)
//! and the run goes on; 2 the deploy file or an option is invalid, including any value a
//! component would refuse at its start (nothing was started: [`deploy`]); 130 stopped by
//! SIGINT/SIGTERM before the end.

pub mod accuracy;
pub mod children;
pub mod control;
pub mod deploy;
pub mod experiment;
pub mod franka;
pub mod mechanism;
pub mod mechanism_grid;
pub mod metrics;
pub mod monitor;
pub mod observe;
pub mod overrides;
pub mod placement;
pub mod plot;
pub mod record;
pub mod record_ros;
pub mod render;
pub mod scene3d;
pub mod secure;
pub mod series;

use children::{Child, Joining, Launch, Mesh};
use deploy::Deploy;
use metrics::TaskChanges;
use monitor::Monitor;
use observe::Collectors;
use std::collections::{BTreeMap, BTreeSet};
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use strata_bus::{Bus, BusOptions};
use strata_runtime::{Exit, Identity};

/// Options of `strata run`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The deploy file (TOML; see deploy/surface_tracking.toml).
    #[arg(value_name = "FILE")]
    pub file: PathBuf,
    /// Lockstep: the simulator waits for every command and the combiner for every task
    /// (deterministic runs).
    #[arg(long)]
    pub lockstep: bool,
    /// Simulated seconds to run (default: the file's duration_s).
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
    /// Output directory [default: out/<name>].
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// How the cycle's components link: `mesh` = hardware, tasks and combiner as zenoh
    /// peers linked directly (the router still carries discovery, liveliness and
    /// everything else), which shortens the cycle (README, cycle benchmark);
    /// `router` = every component a client of the router.
    #[arg(long, value_name = "TOPOLOGY", default_value = "mesh", value_parser = ["mesh", "router"])]
    pub topology: String,
    /// Run every child under SCHED_FIFO at PRIO (1–99; needs root or CAP_SYS_NICE).
    #[arg(long, value_name = "PRIO", value_parser = clap::value_parser!(u8).range(1..=99))]
    pub rt_priority: Option<u8>,
    /// Pin every child to these CPUs (e.g. `1` or `0,2-3`).
    #[arg(long, value_name = "LIST")]
    pub cpus: Option<strata_runtime::realtime::CpuList>,
    /// DIR/recording.mcap: `json` = every message raw (strata-bincode) and decoded as
    /// JSON (Foxglove plots it), `raw` = raw only, `off` = none.
    #[arg(long, value_name = "MODE", default_value = "json", value_parser = ["json", "raw", "off"])]
    pub record: String,
    /// Do not write the PNG plots.
    #[arg(long)]
    pub no_plots: bool,
    /// Change one value of the deploy file before it is checked, e.g.
    /// `hardware.controller.stiffness=[800,800,800,800,800,800,800]` or
    /// `task.circle.gain=5.0` (a task by its id). VALUE is TOML; a bare word is a string
    /// (`task.wrench_x.feedback=model_damped`). Repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Run the set in the secure profile (docs/SECURITY.md): mutual TLS on every link,
    /// one certificate per component (common name = its role/id), the set's access
    /// control at every node. The same as `[security] secure = true`.
    #[arg(long)]
    pub secure: bool,
    /// The certificate directory of a secure run (`strata certs`); identities it lacks
    /// are made where it holds the CA's key [default: a new CA in OUT/certs].
    #[arg(long, value_name = "DIR")]
    pub certs: Option<PathBuf>,
    /// Start only the part of the set placed on this host (`[hosts]`, `[placement]`):
    /// the hardware's host runs the launcher (progress, recording, metrics); another
    /// host's part ends when the hardware has been gone for 5 s (a shorter cut link is
    /// ridden out).
    #[arg(long, value_name = "NAME")]
    pub host: Option<String>,
    /// Link in the clear (tcp/) to hosts not on loopback: anyone who reaches the set's
    /// endpoints can then command the robot.
    #[arg(long, conflicts_with = "secure")]
    pub insecure: bool,
    /// Run the set's tasks in one `strata task` process (each still its own task on the
    /// bus, sharing one zenoh session) instead of one process each: less CPU per cycle on
    /// a host with few cores (README, cycle benchmark). `strata remove-task` then refuses
    /// to stop one of them; `strata add-task` still starts a process of its own.
    #[arg(long)]
    pub colocate_tasks: bool,
    /// Run the set's tasks inside the combiner's process (`strata combiner --task …`;
    /// each still its own task on the bus): in the clear on the combiner's zenoh session,
    /// so that their contributions reach it without a hop over a link, the fastest
    /// lockstep on a host with few cores (README, cost per cycle); with `--secure` each
    /// on a session of its own. `strata remove-task` then refuses to stop one of them;
    /// `strata add-task` still starts a process of its own.
    #[arg(long, conflicts_with = "colocate_tasks")]
    pub colocate_combiner: bool,
    /// Show the set to ROS 2 as well: start `strata ros2` (/joint_states, /tf, /wrench,
    /// /robot_description, /diagnostics over rmw_zenoh, docs/ROS2.md) with the set's
    /// `[ros2]` section, or domain 0 and node `strata` when it has none.
    #[arg(long)]
    pub ros2: bool,
}

/// How long the set may take to publish its first State.
const START_TIMEOUT: Duration = Duration::from_secs(60);

/// How long the hardware may refuse every Command it is sent before the run is ended
/// (a hardware that refuses everything never ends it: [`monitor::Applying`]).
const REFUSED_FOR: Duration = Duration::from_secs(2);

/// The refusals the hardware logged (`refused a command (…)`), without the log line's
/// `strata lwr-sim: `: its log names each kind once (the rest are counted in summaries),
/// so every kind's line is quoted, the newest last — the cause and what followed from it
/// (a lagging combiner's stale Commands) alike.
fn last_refusal(log: &Path) -> Option<String> {
    let text = std::fs::read_to_string(log).ok()?;
    let mut lines: Vec<&str> = Vec::new();
    for line in text
        .lines()
        .filter(|l| l.contains("refused a command"))
        .map(|l| l.trim_start_matches("strata lwr-sim: ").trim_start_matches("strata franka: "))
    {
        lines.retain(|l| *l != line);
        lines.push(line);
    }
    let newest = &lines[lines.len().saturating_sub(4)..];
    (!newest.is_empty()).then(|| newest.join(" | "))
}

/// How a run ended; each kind is one exit status (docs/ARCHITECTURE.md §9).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Ending {
    /// It reached its duration.
    Completed,
    /// A child exited on its own, the set could not be started, or the hardware refused
    /// every Command.
    Failed,
    /// SIGINT or SIGTERM before the end.
    Interrupted,
}

/// One `strata run`: the checked set and where its files go.
struct Run<'a> {
    args: &'a Args,
    set: &'a Deploy,
    site: Site,
    /// Simulated seconds to run.
    duration: f64,
    /// The strata binary, started for every child.
    exe: PathBuf,
    out: PathBuf,
    config_dir: PathBuf,
    logs: PathBuf,
    wall0: Instant,
    /// A Franka set: the robot's address, its URDF, franka-sim if this run started it.
    franka: Option<&'a franka::Prepared>,
}

/// What of the set this `strata run` starts, and how it links.
struct Site {
    /// The secure profile: mutual TLS and access control.
    secure: bool,
    /// `quic` (the secure profile) or `tcp`.
    scheme: &'static str,
    /// The host this run is the part of (`--host`), for a set across hosts.
    host: Option<String>,
}

impl Site {
    /// Checks `--secure`, `--host` and `--insecure` against the set's `[security]`,
    /// `[hosts]` and `[placement]`.
    fn of(args: &Args, set: &Deploy) -> Result<Site, Exit> {
        let secure = args.secure || set.security.secure;
        if secure && args.insecure {
            return Err(Exit::Input(format!("--insecure: {} asks for the secure profile ([security] secure = true)", args.file.display())));
        }
        if set.ros2.is_some() && (secure || args.lockstep) {
            // Where the face was asked for: the file's [ros2], or the flag.
            let at = std::fs::read_to_string(&args.file)
                .ok()
                .and_then(|t| strata_runtime::key_line(&t, "ros2"))
                .map(|line| format!("{}:{line}: ros2", args.file.display()))
                .unwrap_or_else(|| "--ros2".to_owned());
            let why = if secure {
                "in a secure set: the ROS 2 face's keys (<domain>/…, @ros2_lv/…) are outside the set's access control; run it on a plain loopback set"
            } else {
                "with --lockstep: a lockstep set publishes its States losslessly, so a stalled ROS 2 face could hold up the cycle; run it in realtime (a lockstep recording has /tf and /robot_description for Foxglove anyway)"
            };
            return Err(Exit::Input(format!("{at}: the ROS 2 face {why} (docs/ROS2.md)")));
        }
        let site = Site { secure, scheme: if secure { strata_bus::SECURE_SCHEME } else { "tcp" }, host: args.host.clone() };
        match (&set.placement, &args.host) {
            (None, None) => Ok(site),
            (None, Some(h)) => Err(Exit::Input(format!("--host {h}: {} places nothing on hosts (it has no [hosts])", args.file.display()))),
            (Some(p), None) => {
                let names: Vec<&str> = p.hosts.iter().map(|h| h.name.as_str()).collect();
                Err(Exit::Input(format!(
                    "{} runs across hosts ({}): start each part on its host with `strata run {} --host NAME` (deploy/scripts/start_host.sh)",
                    args.file.display(),
                    names.join(", "),
                    args.file.display()
                )))
            }
            (Some(p), Some(h)) => {
                if p.host(h).is_none() {
                    let names: Vec<&str> = p.hosts.iter().map(|h| h.name.as_str()).collect();
                    return Err(Exit::Input(format!("--host {h}: not a host of {} (hosts: {})", args.file.display(), names.join(", "))));
                }
                if let Some(far) = p.hosts.iter().find(|h| !strata_bus::is_loopback(&h.address)).filter(|_| !secure && !args.insecure) {
                    return Err(Exit::Input(format!(
                        "{}: hosts.{}.address {} is not loopback and the set is not secure: anyone who reaches it could command the robot. \
                         Run with --secure (or [security] secure = true) and --certs DIR from `strata certs --set {} --out DIR`, or pass --insecure",
                        args.file.display(),
                        far.name,
                        far.address,
                        args.file.display()
                    )));
                }
                if secure && args.certs.is_none() {
                    return Err(Exit::Input(format!(
                        "--certs: a secure set across hosts needs one certificate directory for all of them: make it with `strata certs --set {} --out DIR` and give every host its part",
                        args.file.display()
                    )));
                }
                Ok(site)
            }
        }
    }

    /// Whether a component placed on `host` starts here.
    fn here(&self, host: &str) -> bool {
        self.host.as_deref().is_none_or(|h| h == host)
    }
}

/// What the collectors gathered, at the end of a run that started.
struct Collected {
    collectors: Arc<Collectors>,
    /// Times the estimator child exited (a fault the set rides out: its tasks fall back).
    estimator_exits: u64,
    changes: TaskChanges,
    /// DIR/recording.mcap, once closed.
    recording: Option<Result<record::Summary, String>>,
}

/// How `drive` ended: the outcome line, its kind and, if the set ran, what was
/// collected.
type Ended = (String, Ending, Option<Collected>);

/// `strata run`: a completed run prints its last line itself and returns `Ok`; any other
/// ending returns that line as the [`Exit`] the binary prints.
pub fn run(args: Args) -> Result<(), Exit> {
    let (file, edited) = overrides::edited(&args.file, &args.set).map_err(Exit::Input)?;
    let deploy_text = edited.text.clone();
    let franka_hw = deploy::franka_hardware(&file, &deploy_text).map_err(|e| Exit::Input(edited.map_error(&file, &e)))?;
    let default_out = |name: &str| args.out.clone().unwrap_or_else(|| Path::new("out").join(name));
    // A Franka set's robot is the one the robot serves: franka-sim (if the set asks for
    // it) starts, and the robot is asked for its URDF, before the whole set is checked.
    let mut prepared = None;
    if let Some(hardware) = &franka_hw {
        let name = toml::from_str::<toml::Table>(&deploy_text)
            .ok()
            .and_then(|t| t.get("name")?.as_str().map(str::to_owned))
            .unwrap_or_default();
        let logs = default_out(&name).join("logs");
        std::fs::create_dir_all(&logs).map_err(|e| Exit::Failure(format!("{}: {e}", logs.display())))?;
        prepared = Some(franka::prepare(&file, hardware, &logs, args.lockstep).map_err(Exit::Input)?);
    }
    // franka-sim, if started, is stopped however this function ends.
    let prepared = franka::StopOnDrop(prepared);
    let mut set = overrides::check(&file, &edited, prepared.0.as_ref().map(|p| p.urdf.as_str())).map_err(Exit::Input)?;
    if args.ros2 && set.ros2.is_none() {
        set.ros2 = Some(deploy::Ros2Face::default());
    }
    let duration = args.duration.unwrap_or(set.duration_s);
    if !(duration.is_finite() && duration > 0.0) {
        return Err(Exit::Input(format!("--duration: expected a positive number of seconds, found {duration}")));
    }
    for (asked, option) in [(args.colocate_tasks, "--colocate-tasks"), (args.colocate_combiner, "--colocate-combiner")] {
        if asked && set.placement.is_some() {
            return Err(Exit::Input(format!(
                "{option}: {} places its components on several hosts ([placement]); co-located tasks run on one host, so run this set with a process per task",
                args.file.display()
            )));
        }
    }
    let site = Site::of(&args, &set)?;
    let out = default_out(&set.name);
    let (config_dir, logs) = (out.join("config"), out.join("logs"));
    for d in [&config_dir, &logs] {
        std::fs::create_dir_all(d).map_err(|e| Exit::Failure(format!("{}: {e}", d.display())))?;
    }
    write_configs(&set, &deploy_text, &config_dir).map_err(Exit::Failure)?;
    let exe = std::env::current_exe().map_err(|e| Exit::Failure(format!("cannot find the strata binary: {e}")))?;
    let stop = strata_runtime::stop_flag()?;
    let run = Run { args: &args, set: &set, site, duration, exe, out, config_dir, logs, wall0: Instant::now(), franka: prepared.0.as_ref() };
    let mut children: Vec<Child> = Vec::new();
    let (outcome, ending, collected) = drive(&run, &stop, &mut children);
    // Components first (so none sees the router vanish), then the router.
    let n = children.len();
    if n > 1 {
        children::stop_all(&mut children[1..]);
    }
    if n > 0 {
        children::stop_all(&mut children[..1]);
    }
    let wall = run.wall0.elapsed().as_secs_f64();
    let summary = match collected {
        Some(c) => write_outputs(&run, &outcome, wall, &c),
        None => outcome,
    };
    match ending {
        Ending::Completed => {
            eprintln!("strata run: {summary}");
            Ok(())
        }
        Ending::Failed => Err(Exit::Failure(summary)),
        Ending::Interrupted => Err(Exit::Interrupted(summary)),
    }
}

/// `DIR/config/`: hardware.toml, deploy.toml (the deploy file as run, with its --set
/// overrides applied), `<id>.toml` per task, estimator.toml.
fn write_configs(set: &Deploy, deploy_text: &str, config_dir: &Path) -> Result<(), String> {
    let mut writes = vec![(config_dir.join("hardware.toml"), set.hardware_text.as_str()), (config_dir.join("deploy.toml"), deploy_text)];
    for t in &set.tasks {
        writes.push((config_dir.join(format!("{}.toml", t.id)), t.text.as_str()));
    }
    if let Some((_, text)) = &set.estimator {
        writes.push((config_dir.join("estimator.toml"), text.as_str()));
    }
    for (p, text) in &writes {
        std::fs::write(p, text).map_err(|e| format!("{}: {e}", p.display()))?;
    }
    Ok(())
}

/// Starts the router listening on `listen` (`tcp/`, `quic/` HOST:PORT) and waits until it
/// says it listens (its log's "listening on" line: a UDP port cannot be probed).
fn start_router(run: &Run, listen: &str, security: &[String], children: &mut Vec<Child>) -> Result<(), String> {
    let scheduling = children::scheduling_args(run.args.rt_priority, run.args.cpus.as_ref());
    let launch = Launch {
        robot: run.set.robot_name.clone(),
        endpoint: listen.to_owned(),
        mesh: None,
        lockstep: false,
        scheduling,
        security: security.to_vec(),
        franka: None,
        colocate_tasks: false,
        colocate_combiner: false,
    };
    children.push(Child::spawn(&run.exe, &children::router_spec(&launch), &run.logs)?);
    children::write_children(&run.out, children);
    let deadline = Instant::now() + Duration::from_secs(10);
    let router = children.len() - 1;
    while !std::fs::read_to_string(&children[router].log)
        .unwrap_or_default()
        .contains("strata router: listening on")
    {
        if children[router].poll().is_some() || Instant::now() > deadline {
            return Err(format!("the router did not come up on {listen}; {}", children[router].tail_text()));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    Ok(())
}

/// A loopback endpoint on a port free a moment ago, for the router.
fn loopback_endpoint(scheme: &str) -> Result<String, String> {
    strata_bus::free_loopback_endpoint(scheme).map_err(|e| format!("no free loopback port: {e}"))
}

/// The secure profile's part of every child's command line (`--certs DIR`, or
/// `--insecure`), with the certificate directory made ready for what starts here.
fn security_args(run: &Run) -> Result<(Vec<String>, Option<PathBuf>), String> {
    if !run.site.secure {
        return Ok((if run.args.insecure { vec!["--insecure".to_owned()] } else { Vec::new() }, None));
    }
    let dir = run.args.certs.clone().unwrap_or_else(|| run.out.join("certs"));
    std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let dir = std::fs::canonicalize(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let set = run.set;
    let mut needed = vec![Identity::Launcher];
    let placement = set.placement.as_ref();
    let here = |host: Option<&String>| host.is_none_or(|h| run.site.here(h));
    if here(placement.map(|p| &p.router)) {
        needed.push(Identity::Router);
    }
    if here(placement.map(|p| &p.hardware)) {
        needed.push(Identity::Hardware);
    }
    if here(placement.map(|p| &p.combiner)) {
        needed.push(Identity::Combiner);
    }
    for t in &set.tasks {
        if here(placement.map(|p| p.task_host(&t.id).to_owned()).as_ref()) {
            needed.push(Identity::Task(t.id.clone()));
        }
    }
    if let Some((id, _)) = set.estimator.as_ref().filter(|_| here(placement.map(|p| &p.estimator))) {
        needed.push(Identity::Estimator(id.clone()));
    }
    let done = secure::prepare(set, &run.args.file.display().to_string(), &dir, &needed)?;
    eprintln!("strata run: secure profile: {done}");
    let _ = std::fs::write(secure::security_file(&run.out), format!("{}\n", dir.display()));
    Ok((vec!["--certs".to_owned(), dir.display().to_string()], Some(dir)))
}

/// Whether the child `spec` is placed on this run's host.
fn placed_here(run: &Run, spec: &children::ChildSpec) -> bool {
    let Some(p) = &run.set.placement else { return true };
    let host = match spec.role {
        children::ChildRole::Router => &p.router,
        children::ChildRole::Hardware => &p.hardware,
        children::ChildRole::Combiner => &p.combiner,
        children::ChildRole::Estimator => &p.estimator,
        children::ChildRole::Ros2 => &p.router,
        children::ChildRole::Task => p.task_host(spec.name.strip_prefix("task-").unwrap_or(&spec.name)),
    };
    run.site.here(host)
}

/// How long the part of a set on one host waits for the router on another.
const ROUTER_TIMEOUT: Duration = Duration::from_secs(60);

/// A session of the launcher's own (`--certs`: as `launcher`). Across hosts the router
/// may start after this part: it is tried until [`ROUTER_TIMEOUT`].
///
/// In a mesh on loopback the launcher links to the hardware and the combiner directly
/// too, as the tasks do: the State, Truth and Command it observes every cycle then skip
/// the router, which otherwise spent more CPU per cycle than any task relaying them
/// (README, cycle benchmark).
fn launcher_bus(run: &Run, stop: &AtomicBool, endpoint: &str, certs: Option<&PathBuf>, mesh: Option<&Mesh>) -> Result<Bus, String> {
    let mut options = BusOptions::client(&run.set.robot_name, endpoint);
    if let Some(m) = mesh.filter(|m| m.tasks) {
        options.mode = strata_bus::SessionMode::Peer;
        options.connect.extend([m.hardware.clone(), m.combiner.clone()]);
    }
    let security = strata_runtime::SecurityArgs { certs: certs.cloned(), identity: None, insecure: run.args.insecure };
    security.apply(&mut options, &Identity::Launcher).map_err(|e| e.to_string())?;
    let deadline = Instant::now() + ROUTER_TIMEOUT;
    let mut said = false;
    loop {
        match Bus::open(&options) {
            Ok(bus) => return Ok(bus),
            Err(strata_bus::BusError::Open(e)) if run.set.placement.is_some() && Instant::now() < deadline && !stop.load(Ordering::SeqCst) => {
                if !said {
                    eprintln!("strata run: waiting for the router at {endpoint} (up to {} s): {e}", ROUTER_TIMEOUT.as_secs());
                    said = true;
                }
                std::thread::sleep(Duration::from_millis(300));
            }
            Err(e) => return Err(format!("cannot open a bus session: {e}")),
        }
    }
}

/// How long the hardware's token must stay gone before a part of a set across hosts
/// ends: a cut link (this host's, or the hardware's) withdraws every token beyond it
/// within the 1 s lease, and the part rides that out, its components rejoining when the
/// link returns.
pub const PART_GRACE: Duration = Duration::from_secs(5);

/// The part of a set across hosts that does not hold the hardware: its components run
/// until the hardware's liveliness token, once seen, has been gone for [`PART_GRACE`]
/// (the launcher on the hardware's host has ended the run), a child exits on its own, or
/// SIGINT/SIGTERM.
fn run_part(run: &Run, stop: &AtomicBool, children: &mut Vec<Child>, bus: Bus, specs: Vec<children::ChildSpec>) -> Ended {
    let (seen, alive) = (Arc::new(AtomicBool::new(false)), Arc::new(AtomicBool::new(false)));
    let (s, a) = (seen.clone(), alive.clone());
    let _watch = match bus.watch_alive(Some(strata_bus::Role::Hardware), move |l| {
        if l.alive {
            s.store(true, Ordering::SeqCst);
        }
        a.store(l.alive, Ordering::SeqCst);
    }) {
        Ok(w) => w,
        Err(e) => return (format!("failed: cannot watch the hardware: {e}"), Ending::Failed, None),
    };
    for spec in &specs {
        match Child::spawn(&run.exe, spec, &run.logs) {
            Ok(c) => children.push(c),
            Err(e) => return (format!("failed: {e}"), Ending::Failed, None),
        }
    }
    children::write_children(&run.out, children);
    let host = run.site.host.as_deref().unwrap_or_default();
    let names: Vec<&str> = children.iter().map(|c| c.name.as_str()).collect();
    eprintln!("strata run: part {host} of {}: {}; logs in {}; ends when the hardware goes", run.set.name, names.join(", "), run.logs.display());
    let mut said = false;
    let mut gone_since: Option<Instant> = None;
    let ended = loop {
        std::thread::sleep(Duration::from_millis(50));
        if stop.load(Ordering::SeqCst) {
            break ("interrupted".to_owned(), Ending::Interrupted);
        }
        if seen.load(Ordering::SeqCst) && !said {
            said = true;
            eprintln!("strata run: part {host}: the hardware is up");
        }
        match (said && !alive.load(Ordering::SeqCst), gone_since) {
            (true, None) => {
                gone_since = Some(Instant::now());
                eprintln!("strata run: part {host}: the hardware's token is gone; ending in {} s unless it comes back", PART_GRACE.as_secs());
            }
            (true, Some(t)) if t.elapsed() >= PART_GRACE => break ("completed: the hardware went".to_owned(), Ending::Completed),
            (false, Some(t)) => {
                gone_since = None;
                eprintln!("strata run: part {host}: the hardware is back after {:.1} s", t.elapsed().as_secs_f64());
            }
            _ => {}
        }
        if let Some(i) = (0..children.len()).find(|&i| children[i].poll().is_some()) {
            let c = &children[i];
            eprintln!("strata run: {} (pid {}) exited on its own ({}); last lines of {}:", c.name, c.pid(), c.exited.unwrap(), c.log.display());
            for l in c.tail(15) {
                eprintln!("    {l}");
            }
            break (format!("failed: {} exited on its own ({})", c.name, c.exited.unwrap()), Ending::Failed);
        }
    };
    (ended.0, ended.1, None)
}

/// The recorder of every message of the run (`None` with `--record off`); its samples
/// come through [`observe::subscribe`].
fn start_recording(run: &Run) -> Result<Option<record::Recorder>, String> {
    let args = run.args;
    if args.record == "off" {
        return Ok(None);
    }
    let meta = BTreeMap::from([
        ("scenario".to_owned(), run.set.name.clone()),
        ("deploy_file".to_owned(), args.file.display().to_string()),
        ("lockstep".to_owned(), args.lockstep.to_string()),
        ("duration_s".to_owned(), run.duration.to_string()),
    ]);
    // The scene in 3D (`/scene`) of a simulated set; a scene that cannot be drawn is
    // reported and the run is recorded without it.
    let scene = scene3d::shapes_for_set(run.set).unwrap_or_else(|e| {
        eprintln!("strata run: {}: hardware.scene cannot be drawn ({e}); the recording has no /scene", run.args.file.display());
        None
    });
    record::Recorder::create(&run.out.join("recording.mcap"), args.record == "json", meta, scene).map(Some)
}

/// Every collector of the run, empty.
fn empty_collectors(run: &Run) -> Result<Collectors, String> {
    let (set, duration) = (run.set, run.duration);
    let doors = matches!(set.hardware, deploy::Hardware::LwrSim);
    let tracker =
        if doors { mechanism::Tracker::for_set(&set.hardware_text, &set.model, set.estimator.as_ref().map(|e| e.0.clone()), duration) } else { Ok(None) };
    let mechanism = match tracker {
        Ok(t) => t.map(|t| Arc::new(Mutex::new(t))),
        Err(e) => return Err(format!("the door/drawer truth: {e}")),
    };
    Ok(Collectors {
        monitor: Arc::new(Mutex::new(Monitor::new(duration, set.settle_s, set.force_target_n))),
        accuracy: Arc::new(Mutex::new(accuracy::Accuracy::new(set, duration))),
        series: Arc::new(Mutex::new(series::RunSeries::new(duration))),
        mechanism,
    })
}

/// Starts the router, opens the launcher's bus session and its collectors, spawns the
/// set, runs the loop (control requests, stop flag, done, exited children, progress),
/// stops the components and collects.
fn drive(run: &Run, stop: &AtomicBool, children: &mut Vec<Child>) -> Ended {
    let failed = |m: String| (m, Ending::Failed, None);
    let (args, set) = (run.args, run.set);
    let (security, certs) = match security_args(run) {
        Ok(s) => s,
        Err(e) => return failed(e),
    };
    let scheme = run.site.scheme;
    // The router: on a free loopback port, or on its host's address across hosts.
    let endpoint = match &set.placement {
        None => match loopback_endpoint(scheme).and_then(|e| start_router(run, &e, &security, children).map(|()| e)) {
            Ok(e) => e,
            Err(e) => return failed(e),
        },
        Some(p) => {
            if run.site.here(&p.router) {
                let listen = format!("{scheme}/{}:{}", p.host(&p.router).map_or("", |h| h.address.as_str()), placement::ROUTER_PORT);
                if let Err(e) = start_router(run, &listen, &security, children) {
                    return failed(e);
                }
            }
            p.router_endpoint(run.site.host.as_deref().unwrap_or_default(), scheme)
        }
    };
    // On loopback the cycle's ends link directly (a mesh) by default. Across hosts every
    // component is a client of the router, except that the hardware and the combiner,
    // on one host, link directly there too: a State and its Command then skip the router.
    let mesh = match &set.placement {
        _ if args.topology != "mesh" => None,
        None => Some(Mesh::on_free_ports(scheme)),
        Some(p) => (p.combiner == p.hardware && run.site.here(&p.hardware)).then(|| Mesh::hardware_and_combiner(scheme)),
    };
    // Our own subscriptions, before anything publishes.
    let bus = match launcher_bus(run, stop, &endpoint, certs.as_ref(), mesh.as_ref()) {
        Ok(b) => b,
        Err(e) => return failed(e),
    };
    let launch = Launch {
        robot: set.robot_name.clone(),
        endpoint: endpoint.clone(),
        mesh,
        lockstep: args.lockstep,
        scheduling: children::scheduling_args(args.rt_priority, args.cpus.as_ref()),
        security,
        franka: run.franka.map(|f| (f.address.clone(), f.simulated)),
        colocate_tasks: args.colocate_tasks,
        colocate_combiner: args.colocate_combiner,
    };
    let specs: Vec<children::ChildSpec> = children::specs(set, &run.config_dir, &launch).into_iter().filter(|s| placed_here(run, s)).collect();
    if set.placement.as_ref().is_some_and(|p| !run.site.here(&p.hardware)) {
        return run_part(run, stop, children, bus, specs);
    }
    // The recording's file first: an unwritable one shows before anything starts.
    let recorder = match start_recording(run) {
        Ok(r) => r,
        Err(e) => return failed(e),
    };
    let _ = std::fs::write(run.out.join("endpoint"), format!("{endpoint}\n"));
    let _ = std::fs::write(control::robot_file(&run.out), format!("{}\n", set.robot_name));
    let (control_tx, control_rx) = std::sync::mpsc::channel();
    let control_services = match control::serve(&bus, control_tx, set.model.clone()) {
        Ok(v) => v,
        Err(e) => return failed(format!("cannot declare the control queryables: {e}")),
    };
    // The collectors and the recorder subscribed before anything publishes, so that the
    // recording holds every message from the first State on (observe::subscribe).
    let collectors = match empty_collectors(run) {
        Ok(c) => Arc::new(c),
        Err(e) => return failed(e),
    };
    let mut samples = match observe::subscribe(&bus, &collectors, recorder.as_ref().map(|r| r.sink())) {
        Ok(s) => s,
        Err(e) => return failed(format!("cannot subscribe: {e}")),
    };
    let tokens = match monitor::watch_tasks(&bus, &collectors.monitor) {
        Ok(s) => s,
        Err(e) => return failed(format!("cannot watch the tasks' liveliness: {e}")),
    };
    let monitor = collectors.monitor.clone();
    for spec in specs {
        match Child::spawn(&run.exe, &spec, &run.logs) {
            Ok(c) => children.push(c),
            Err(e) => return failed(e),
        }
    }
    children::write_children(&run.out, children);
    let tasks = set.tasks.len();
    eprintln!(
        "strata run: {} ({tasks} task{}{}) on {endpoint}; logs in {}",
        set.name,
        if tasks == 1 { "" } else { "s" },
        if args.lockstep { ", lockstep" } else { "" },
        run.logs.display()
    );
    let tty = std::io::stderr().is_terminal();
    let mut last_print = Instant::now() - Duration::from_secs(10);
    let progress = |m: &Monitor, end: bool| {
        let line = m.progress_line();
        if tty {
            eprint!("\r{line}\x1b[K{}", if end { "\n" } else { "" });
        } else {
            eprintln!("{line}");
        }
    };
    let out = run.out.display();
    eprintln!("strata run: change the running set with `strata add-task FILE.toml --run {out}` / `strata remove-task ID --run {out}`");
    let mut estimator_exits = 0;
    let mut ros2_exited = false;
    let mut changes = TaskChanges::default();
    // The recorder that still waits for the Model (None once recorded, or not recording).
    let mut model_recorder = recorder.as_ref();
    // Children stopped on request (remove-task): their exit is no failure.
    let mut retired: BTreeSet<usize> = BTreeSet::new();
    let (outcome, code) = loop {
        std::thread::sleep(Duration::from_millis(20));
        samples.drop_reference_when_started(&collectors);
        while let Ok(request) = control_rx.try_recv() {
            control_request(request, run, &launch, children, &mut retired, &mut changes);
        }
        if stop.load(Ordering::SeqCst) {
            progress(&monitor.lock().unwrap(), true);
            break (format!("interrupted at t = {:.2} s", monitor.lock().unwrap().time), Ending::Interrupted);
        }
        let done = monitor.lock().unwrap().time >= run.duration - 1e-9;
        if done {
            progress(&monitor.lock().unwrap(), true);
            break ("completed".to_owned(), Ending::Completed);
        }
        let mut exited: Vec<usize> = (0..children.len()).filter(|&i| children[i].poll().is_some() && !retired.contains(&i)).collect();
        // The estimator may die: its tasks fall back to σ_d = 0 and the set holds
        // (docs/ARCHITECTURE.md §7), so the run goes on; it is reported once and counted
        // in metrics.json.
        if let Some(k) = exited.iter().position(|&i| children[i].name == "estimator") {
            let c = &children[exited[k]];
            if estimator_exits == 0 {
                estimator_exits += 1;
                eprintln!("strata run: the estimator (pid {}) exited ({}); its tasks fall back to zero force, the run goes on", c.pid(), c.exited.unwrap());
            }
            exited.remove(k);
        }
        // The ROS 2 face is outside the cycle: its end is reported, the run goes on.
        if let Some(k) = exited.iter().position(|&i| children[i].name == "ros2") {
            let c = &children[exited[k]];
            if !ros2_exited {
                ros2_exited = true;
                eprintln!("strata run: the ROS 2 face (pid {}) exited ({}); see {}; the run goes on", c.pid(), c.exited.unwrap(), c.log.display());
            }
            exited.remove(k);
        }
        if let Some(&i) = exited.first() {
            progress(&monitor.lock().unwrap(), true);
            let c = &children[i];
            let status = c.exited.unwrap();
            eprintln!("strata run: {} (pid {}) exited on its own ({status}) before the end; last lines of {}:", c.name, c.pid(), c.log.display());
            for l in c.tail(15) {
                eprintln!("    {l}");
            }
            break (format!("failed: {} exited on its own ({status})", c.name), Ending::Failed);
        }
        if let Some(r) = model_recorder.filter(|_| monitor.lock().unwrap().states > 0) {
            model_recorder = None;
            record_model(&bus, r);
        }
        {
            let mut m = monitor.lock().unwrap();
            for w in std::mem::take(&mut m.warnings) {
                eprintln!("{}strata run: {w}", if tty { "\r\x1b[K" } else { "" });
            }
            if m.states == 0 && run.wall0.elapsed() > START_TIMEOUT {
                drop(m);
                break (format!("failed: no State from {} within {START_TIMEOUT:?}", children::hardware_name(set)), Ending::Failed);
            }
            if let Some(refused) = m.applying.refused_for(Instant::now()).filter(|d| *d >= REFUSED_FOR) {
                progress(&m, true);
                drop(m);
                let log = children
                    .iter()
                    .find(|c| c.name == children::hardware_name(set))
                    .map(|c| c.log.clone())
                    .unwrap_or_default();
                let reason = match last_refusal(&log) {
                    Some(r) => format!(": {r}"),
                    None => format!(" ({} names no refusal)", log.display()),
                };
                break (format!("failed: the hardware refused every Command for {:.1} s{reason}", refused.as_secs_f64()), Ending::Failed);
            }
            if last_print.elapsed() > if tty { Duration::from_millis(200) } else { Duration::from_secs(2) } {
                progress(&m, false);
                last_print = Instant::now();
            }
        }
    };
    if matches!(code, Ending::Completed) {
        wait_for_the_last_task_errors(&monitor);
    }
    // Requests that came too late are answered, not left to time out.
    drop(control_services);
    while let Ok(request) = control_rx.try_recv() {
        request.refuse("the run is ending");
    }
    // Stop the components while our session still works, then leave.
    let n = children.len();
    children::stop_all(&mut children[1..n]);
    drop((samples, tokens));
    drop(bus);
    let recording = recorder.map(|r| r.finish());
    (outcome, code, Some(Collected { collectors, estimator_exits, changes, recording }))
}

/// The combiner sends the tasks' errors with its Status (TaskErrors, a few times a
/// second): before the set is stopped, wait for those of the run's last State, so that
/// metrics.json and the plots hold the whole run, not what came before the last Status.
/// At most [`LAST_ERRORS_WAIT`]; not at all in a run without tasks.
fn wait_for_the_last_task_errors(monitor: &Mutex<Monitor>) {
    let started = Instant::now();
    loop {
        let m = monitor.lock().unwrap();
        let Some(end) = m.end_seq.filter(|_| !m.ever_alive.is_empty()) else { return };
        if m.newest_error_seq().is_some_and(|newest| newest >= end) {
            return;
        }
        if started.elapsed() >= LAST_ERRORS_WAIT {
            eprintln!(
                "strata run: no TaskErrors of the combiner for State {end} within {LAST_ERRORS_WAIT:?}; the tasks' errors in metrics.json end at {}",
                m.newest_error_seq().map_or("none".into(), |s| format!("State {s}"))
            );
            return;
        }
        drop(m);
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// The longest wait for the combiner's last TaskErrors: its Status comes at 10 Hz at least.
const LAST_ERRORS_WAIT: Duration = Duration::from_secs(1);

/// Asks the hardware for its Model (a queryable, so the recording's subscription does not
/// see it) and records the answer on its key; a missing answer is reported, not fatal.
fn record_model(bus: &Bus, recorder: &record::Recorder) {
    let key = bus.keys().model();
    match bus.query::<strata_schemas::Model>(&key, Duration::from_secs(2)) {
        Ok(Some(Ok(model))) => recorder.record(&key, strata_schemas::encode(&model)),
        Ok(Some(Err(e))) => eprintln!("strata run: the Model on {key} does not decode ({e}); it is not in the recording"),
        Ok(None) => eprintln!("strata run: no answer on {key} within 2 s; the Model is not in the recording"),
        Err(e) => eprintln!("strata run: cannot query {key} ({e}); the Model is not in the recording"),
    }
}

/// One `strata add-task` / `strata remove-task` request, in the main loop (which owns
/// the children).
fn control_request(request: control::Request, run: &Run, launch: &Launch, children: &mut Vec<Child>, retired: &mut BTreeSet<usize>, changes: &mut TaskChanges) {
    let running = |children: &mut Vec<Child>, name: &str| children.iter_mut().position(|c| c.name == name && c.poll().is_none());
    let result = match request {
        control::Request::Add { id, text, reply } => {
            let path = run.config_dir.join(format!("{id}.toml"));
            let spec = children::task_spec(launch, &id, &path, Joining::Added);
            let result = if running(children, &spec.name).is_some() {
                Err(format!("add-task: a task '{id}' is already running; give another --id"))
            } else if run.site.secure && !secure::members(run.set).tasks.contains(&id) {
                Err(format!(
                    "add-task: '{id}' cannot join this secure set: the access control of its running nodes names only its tasks and [security] joinable_tasks; add '{id}' there and restart the set"
                ))
            } else {
                std::fs::write(&path, &text)
                    .map_err(|e| format!("add-task: {}: {e}", path.display()))
                    .and_then(|()| Child::spawn(&run.exe, &spec, &run.logs))
                    .map(|c| {
                        let msg = format!("started task {id} (pid {}; log {})", c.pid(), c.log.display());
                        children.push(c);
                        children::write_children(&run.out, children);
                        changes.added.push(id.clone());
                        msg
                    })
            };
            (result, reply)
        }
        control::Request::Remove { id, reply } => {
            let colocated = children::colocates(launch, run.set) && run.set.tasks.iter().any(|t| t.id == id);
            let result = match running(children, &format!("task-{id}")) {
                None if colocated && launch.colocate_combiner => Err(format!(
                    "remove-task: task '{id}' runs in the combiner's process (--colocate-combiner), which cannot stop it alone; run the set without --colocate-combiner to remove tasks while it runs"
                )),
                None if colocated => Err(format!(
                    "remove-task: task '{id}' runs co-located with the set's other tasks in one process (--colocate-tasks), which cannot stop one of them alone; run the set without --colocate-tasks to remove tasks while it runs"
                )),
                None => Err(format!("remove-task: no running task '{id}'")),
                Some(i) => {
                    retired.insert(i);
                    children::stop_all(std::slice::from_mut(&mut children[i]));
                    changes.removed.push(id.clone());
                    Ok(format!("stopped task {id} ({})", children[i].exited.map(|s| s.to_string()).unwrap_or_default()))
                }
            };
            (result, reply)
        }
    };
    let (result, reply) = result;
    match &result {
        Ok(m) => eprintln!("strata run: {m}"),
        Err(e) => eprintln!("strata run: {e}"),
    }
    reply.answer(result);
}

/// metrics.json, mechanism.csv, qdot_v.csv and the plots of a run that started.
/// Writes metrics.json, the CSVs and the plots; returns the run's last line.
fn write_outputs(run: &Run, outcome: &str, wall: f64, c: &Collected) -> String {
    let (args, set, out) = (run.args, run.set, &run.out);
    let series = c.collectors.series.lock().unwrap();
    let mechanism = c.collectors.mechanism.as_ref().map(|t| t.lock().unwrap());
    let mut parts = vec![
        metrics::RunInfo { set, file: &args.file, lockstep: args.lockstep, duration: run.duration, wall, outcome }.metrics(),
        c.collectors.monitor.lock().unwrap().metrics(set),
        c.collectors.accuracy.lock().unwrap().metrics(),
    ];
    if let Some(t) = &mechanism {
        parts.push(t.metrics());
        parts.push(serde_json::Map::from_iter([("estimator_exits".to_owned(), serde_json::json!(c.estimator_exits))]));
        let csv = out.join("mechanism.csv");
        if let Err(e) = std::fs::write(&csv, t.csv()) {
            eprintln!("strata run: {}: {e}", csv.display());
        }
    }
    match &c.recording {
        Some(Ok(r)) => {
            if r.dropped > 0 {
                eprintln!("strata run: the recording dropped {} of {} messages (the writer fell behind)", r.dropped, r.dropped + r.messages);
            }
            parts.push(r.metrics());
        }
        Some(Err(e)) => eprintln!("strata run: recording: {e}"),
        None => {}
    }
    parts.push(c.changes.metrics());
    let csv = out.join("qdot_v.csv");
    if let Err(e) = std::fs::write(&csv, series.qdot_v_csv()) {
        eprintln!("strata run: {}: {e}", csv.display());
    }
    let mut plots = Vec::new();
    if !args.no_plots {
        let file_name = |f: &PathBuf| f.file_name().map(|f| f.to_string_lossy().into_owned());
        match series.write_plots(out, &set.model, set.force_target_n, set.contact_scene) {
            Ok(files) => plots.extend(files.iter().filter_map(file_name)),
            Err(e) => eprintln!("strata run: plots: {e}"),
        }
        if let Some(t) = &mechanism {
            match t.write_plot(out) {
                Ok(p) => plots.extend(file_name(&p)),
                Err(e) => eprintln!("strata run: plots: {e}"),
            }
        }
    }
    parts.push(metrics::plots(&plots));
    parts.push(metrics::overrides(&args.set));
    let metrics = metrics::assemble(parts);
    let path = out.join("metrics.json");
    match std::fs::write(&path, serde_json::to_string_pretty(&metrics).unwrap() + "\n") {
        Ok(()) => format!("{outcome}; wrote {} (wall {wall:.1} s)", path.display()),
        Err(e) => format!("{outcome}; {}: {e}", path.display()),
    }
}
