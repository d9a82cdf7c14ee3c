//! `strata add-task FILE.toml [--id ID]` and `strata remove-task ID` (docs/ARCHITECTURE.md
//! §6, §9): change the task set of a running `strata run`.
//!
//! `strata run` serves two queryables while the set runs:
//! - `strata/{robot}/launch/add-task`, payload JSON `{"file", "text", "id"}`: the task
//!   file is checked exactly as a deploy file's `[[task]]` (same parser, resolved against
//!   the set's robot model), written to `DIR/config/<id>.toml` and started as one more
//!   managed child `task-<id>` (stopped at the end of the run like the others). In
//!   lockstep the combiner awaits a task that has just appeared only up to its
//!   `--lockstep-timeout-ms`, so a newcomer joins without stalling the cycle.
//! - `strata/{robot}/launch/remove-task`, payload: the id: SIGTERM to that child; the
//!   combiner sees its liveliness token go.
//!
//! The commands find the set with `--run DIR` (the `DIR/endpoint` and `DIR/robot` that
//! `strata run` writes; `--robot` other than the default `lwr` overrides DIR/robot) or the
//! usual `--connect ENDPOINT` and `--robot NAME`. `strata add-task` checks the file against
//! the Model the running set's hardware serves before it asks the launcher. Exit status: 0 done; 2 bad input (a task
//! file error names file:line: key, an unknown or duplicate id); 1 no running set answered.

use std::path::{Path, PathBuf};
use std::sync::mpsc::{channel, Sender};
use std::sync::Arc;
use std::time::Duration;
use strata_bus::{Bus, Service, TextQuery};
use strata_core::RobotModel;
use strata_runtime::{BusArgs, Exit};

/// `DIR/robot`: the robot name of the run in DIR.
pub fn robot_file(dir: &Path) -> PathBuf {
    dir.join("robot")
}

/// How long the launcher may take to answer a request.
const ANSWER: Duration = Duration::from_secs(15);

/// A request for the launcher's main loop.
pub enum Request {
    Add { id: String, text: String, reply: TextQuery },
    Remove { id: String, reply: TextQuery },
}

impl Request {
    /// Answers it with `why` as the error, without carrying it out.
    pub fn refuse(self, why: &str) {
        let (Request::Add { reply, .. } | Request::Remove { reply, .. }) = self;
        reply.answer(Err(why.to_owned()));
    }
}

/// Where to find the running set.
#[derive(clap::Args, Debug, Clone)]
pub struct Target {
    #[command(flatten)]
    pub bus: BusArgs,
    /// The output directory of a running `strata run` (it holds the router endpoint in
    /// DIR/endpoint); instead of --connect.
    #[arg(long, value_name = "DIR")]
    pub run: Option<PathBuf>,
}

/// Options of `strata add-task`.
#[derive(clap::Args, Debug)]
pub struct AddArgs {
    /// The task file (a `strata task --config` file, as in deploy/tasks/).
    #[arg(value_name = "FILE")]
    pub file: PathBuf,
    /// Overrides the file's id.
    #[arg(long)]
    pub id: Option<String>,
    #[command(flatten)]
    pub target: Target,
}

/// Options of `strata remove-task`.
#[derive(clap::Args, Debug)]
pub struct RemoveArgs {
    /// Id of a task of the running set.
    #[arg(value_name = "ID")]
    pub id: String,
    #[command(flatten)]
    pub target: Target,
}

/// Checks a task file as `strata run` checks a deploy file's task, against `model`
/// (`tool_link`: the frame of a task that names none; `None` = the model's tip); returns
/// its id.
pub fn check_task(file: &str, text: &str, id: Option<&str>, model: &RobotModel, tool_link: Option<&str>) -> Result<String, String> {
    let cfg = strata_task::RawConfig::parse(file, text).map_err(|e| e.to_string())?;
    let resolved = cfg.resolve(model, tool_link, id).map_err(|e| e.to_string())?;
    Ok(resolved.id)
}

/// Declares the two queryables; requests go to `tx`, and the run's main loop answers
/// them (zenoh's callback does not wait for it). Task files are checked against `model`,
/// the set's robot.
pub fn serve(bus: &Bus, tx: Sender<Request>, model: Arc<RobotModel>) -> Result<Vec<Service>, strata_bus::BusError> {
    let keys = bus.keys().clone();
    // A request the loop no longer takes (the run is ending) is answered here.
    let hand_over = |tx: &std::sync::Mutex<Sender<Request>>, request: Request| {
        if let Err(std::sync::mpsc::SendError(request)) = tx.lock().unwrap().send(request) {
            request.refuse("the run is ending");
        }
    };
    let add_tx = std::sync::Mutex::new(tx.clone());
    let add = bus.serve_text_later(&keys.launch("add-task"), move |query| {
        let checked = serde_json::from_str::<serde_json::Value>(query.text())
            .map_err(|e| format!("add-task: malformed request: {e}"))
            .and_then(|v| {
                let (file, text) = (v["file"].as_str().unwrap_or("task"), v["text"].as_str().unwrap_or(""));
                check_task(file, text, v["id"].as_str(), &model, None).map(|id| (id, text.to_owned()))
            });
        match checked {
            Ok((id, text)) => hand_over(&add_tx, Request::Add { id, text, reply: query }),
            Err(e) => query.answer(Err(e)),
        }
    })?;
    let remove_tx = std::sync::Mutex::new(tx);
    let remove = bus.serve_text_later(&keys.launch("remove-task"), move |query| {
        let id = query.text().trim().to_owned();
        hand_over(&remove_tx, Request::Remove { id, reply: query });
    })?;
    Ok(vec![add, remove])
}

/// The session to the running set.
fn open(t: &Target) -> Result<Bus, Exit> {
    let mut bus = t.bus.clone();
    if let Some(dir) = &t.run {
        let p = dir.join("endpoint");
        match std::fs::read_to_string(&p) {
            Ok(e) => bus.connect.push(e.trim().to_owned()),
            Err(e) => return Err(Exit::Failure(format!("{}: {e} (is a `strata run --out {}` running?)", p.display(), dir.display()))),
        }
        // A secure run: its certificates, presented as `operator` (unless --certs or
        // --identity say otherwise).
        if bus.security.certs.is_none() {
            if let Ok(certs) = std::fs::read_to_string(crate::secure::security_file(dir)) {
                bus.security.certs = Some(PathBuf::from(certs.trim()));
            }
        }
        // The run's robot, unless --robot names another than the default. (A run older
        // than DIR/robot is the default's.)
        if bus.robot == crate::deploy::DEFAULT_ROBOT {
            if let Ok(name) = std::fs::read_to_string(robot_file(dir)) {
                bus.robot = name.trim().to_owned();
            }
        }
    }
    bus.open_as(&strata_security::Identity::Operator).map_err(|e| match e {
        Exit::Input(m) => Exit::Input(format!("no running set: {m}")),
        other => Exit::Failure(format!("no running set: {other}")),
    })
}

fn no_set(key: &str) -> Exit {
    Exit::Failure(format!("no running set answered on {key} (start one with `strata run`; connect with --run DIR or --connect ENDPOINT)"))
}

/// Sends one request to the running set and prints its answer; a refusal is bad input.
fn ask(bus: &Bus, request: &str, payload: &str) -> Result<(), Exit> {
    let key = bus.keys().launch(request);
    match bus.query_text(&key, payload, ANSWER) {
        Ok(Some(Ok(text))) => {
            println!("{text}");
            Ok(())
        }
        Ok(Some(Err(text))) => Err(Exit::Input(text)),
        Ok(None) => Err(no_set(&key)),
        Err(e) => Err(Exit::Failure(e.to_string())),
    }
}

/// The robot of a hardware config that names none: the bundled LWR-IV.
fn default_robot() -> strata_lwr_sim::node::RobotDescription {
    strata_lwr_sim::node::RobotDescription { urdf: strata_robots::KUKA_LWR4_URDF.to_owned(), source: strata_robots::KUKA_LWR4_FILE.to_owned(), tool_link: None }
}

/// The Model the running set's hardware serves.
fn running_model(bus: &Bus) -> Result<strata_schemas::Model, Exit> {
    let key = bus.keys().model();
    match bus.query::<strata_schemas::Model>(&key, ANSWER) {
        Ok(Some(Ok(m))) => Ok(m),
        Ok(Some(Err(e))) => Err(Exit::Failure(format!("the Model on {key} does not decode: {e}"))),
        Ok(None) => Err(no_set(&key)),
        Err(e) => Err(Exit::Failure(e.to_string())),
    }
}

/// How long `strata add-task` watches Status for the task it started.
const JOIN_WATCH: Duration = Duration::from_secs(5);

/// Watches the combiner's Status until task `id` is in it (at most [`JOIN_WATCH`]) and
/// returns its entry: how much freedom the levels above leave it.
fn joined_status(bus: &Bus, id: &str) -> Option<strata_schemas::TaskStatus> {
    let (tx, rx) = channel();
    let wanted = id.to_owned();
    let tx = std::sync::Mutex::new(tx);
    let _sub = bus
        .subscribe::<strata_schemas::Status, _>(&bus.keys().status(), move |r| {
            if let Some(t) = r.message.ok().and_then(|s| s.tasks.into_iter().find(|t| t.task_id == wanted)) {
                let _ = tx.lock().unwrap().send(t);
            }
        })
        .ok()?;
    rx.recv_timeout(JOIN_WATCH).ok()
}

/// The warning for a task that joins with no freedom at all (None when it has some).
pub fn no_freedom_warning(t: &strata_schemas::TaskStatus) -> Option<String> {
    (t.projected_rank == 0 && t.rows > 0).then(|| {
        format!(
            "warning: task {} (priority {}, {} rows) has no freedom: the levels above it span every direction it acts in, so it has no effect (rank after projection 0; give it a higher priority)",
            t.task_id, t.priority, t.rows
        )
    })
}

/// `strata add-task`.
pub fn add_task(args: AddArgs) -> Result<(), Exit> {
    let file = args.file.display().to_string();
    let text = std::fs::read_to_string(&args.file).map_err(|e| Exit::Input(format!("{file}: {e}")))?;
    // Parsed here first, so a malformed file is reported without any set running.
    strata_task::RawConfig::parse(&file, &text).map_err(|e| Exit::Input(e.to_string()))?;
    // Then against the running set's robot, as its task process will resolve it; with no
    // set to ask, against the default robot (the bundled LWR-IV), so that a bad file is
    // still reported as one.
    let session = open(&args.target).and_then(|bus| running_model(&bus).map(|model| (bus, model)));
    let id = match &session {
        Ok((_, model)) => check_task(&file, &text, args.id.as_deref(), &strata_task::node::robot_model(model)?, Some(&model.tool_link)),
        Err(_) => check_task(&file, &text, args.id.as_deref(), &default_robot().model().map_err(Exit::Failure)?, None),
    }
    .map_err(Exit::Input)?;
    let (bus, _) = session?;
    let payload = serde_json::json!({"file": file, "text": text, "id": args.id}).to_string();
    ask(&bus, "add-task", &payload)?;
    match joined_status(&bus, &id) {
        Some(t) => {
            if let Some(w) = no_freedom_warning(&t) {
                eprintln!("strata add-task: {w}");
            }
        }
        None => eprintln!("strata add-task: task {id} is not in the combiner's Status after {JOIN_WATCH:?} (see its log in the run's logs/)"),
    }
    Ok(())
}

/// `strata remove-task`.
pub fn remove_task(args: RemoveArgs) -> Result<(), Exit> {
    strata_bus::keys::check_id(&args.id).map_err(|e| Exit::Input(format!("{}: {e}", args.id)))?;
    ask(&open(&args.target)?, "remove-task", &args.id)
}
