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
use std::process::ExitCode;
use std::sync::mpsc::{channel, Sender};
use std::sync::Arc;
use std::time::Duration;
use strata_bus::{Bus, Service};
use strata_core::RobotModel;
use strata_runtime::BusArgs;

/// `DIR/robot`: the robot name of the run in DIR.
pub fn robot_file(dir: &Path) -> PathBuf {
    dir.join("robot")
}

/// How long the launcher may take to answer a request.
const ANSWER: Duration = Duration::from_secs(15);

/// A request for the launcher's main loop.
pub enum Request {
    Add { id: String, text: String, reply: Sender<Result<String, String>> },
    Remove { id: String, reply: Sender<Result<String, String>> },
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

/// Declares the two queryables; requests go to `tx` (the run's main loop answers them).
/// Task files are checked against `model`, the set's robot.
pub fn serve(bus: &Bus, tx: Sender<Request>, model: Arc<RobotModel>) -> Result<Vec<Service>, strata_bus::BusError> {
    let keys = bus.keys().clone();
    let add_tx = std::sync::Mutex::new(tx.clone());
    let add = bus.serve_text(&keys.launch("add-task"), move |payload| {
        let v: serde_json::Value = serde_json::from_str(payload).map_err(|e| format!("add-task: malformed request: {e}"))?;
        let (file, text) = (v["file"].as_str().unwrap_or("task"), v["text"].as_str().unwrap_or(""));
        let id = check_task(file, text, v["id"].as_str(), &model, None)?;
        let (reply, answer) = channel();
        add_tx
            .lock()
            .unwrap()
            .send(Request::Add { id, text: text.to_owned(), reply })
            .map_err(|_| "the run is ending".to_owned())?;
        answer.recv_timeout(ANSWER).map_err(|_| "the run did not answer".to_owned())?
    })?;
    let remove_tx = std::sync::Mutex::new(tx);
    let remove = bus.serve_text(&keys.launch("remove-task"), move |id| {
        let (reply, answer) = channel();
        remove_tx
            .lock()
            .unwrap()
            .send(Request::Remove { id: id.trim().to_owned(), reply })
            .map_err(|_| "the run is ending".to_owned())?;
        answer.recv_timeout(ANSWER).map_err(|_| "the run did not answer".to_owned())?
    })?;
    Ok(vec![add, remove])
}

/// The session to the running set, or the exit status and message.
fn open(t: &Target) -> Result<Bus, (ExitCode, String)> {
    let mut bus = t.bus.clone();
    if let Some(dir) = &t.run {
        let p = dir.join("endpoint");
        match std::fs::read_to_string(&p) {
            Ok(e) => bus.connect.push(e.trim().to_owned()),
            Err(e) => return Err((ExitCode::from(1), format!("{}: {e} (is a `strata run --out {}` running?)", p.display(), dir.display()))),
        }
        // The run's robot, unless --robot names another than the default. (A run older
        // than DIR/robot is the default's.)
        if bus.robot == crate::deploy::DEFAULT_ROBOT {
            if let Ok(name) = std::fs::read_to_string(robot_file(dir)) {
                bus.robot = name.trim().to_owned();
            }
        }
    }
    bus.open().map_err(|e| (ExitCode::from(e.status()), format!("no running set: {e}")))
}

fn ask(role: &str, bus: &Bus, request: &str, payload: &str) -> ExitCode {
    let key = bus.keys().launch(request);
    match bus.query_text(&key, payload, ANSWER) {
        Ok(Some(Ok(text))) => {
            println!("{text}");
            ExitCode::SUCCESS
        }
        Ok(Some(Err(text))) => {
            eprintln!("strata {role}: {text}");
            ExitCode::from(2)
        }
        Ok(None) => {
            eprintln!("strata {role}: no running set answered on {key} (start one with `strata run`; connect with --run DIR or --connect ENDPOINT)");
            ExitCode::from(1)
        }
        Err(e) => {
            eprintln!("strata {role}: {e}");
            ExitCode::from(1)
        }
    }
}

/// The robot of a hardware config that names none: the bundled LWR-IV.
fn default_robot() -> strata_lwr_sim::node::RobotDescription {
    strata_lwr_sim::node::RobotDescription { urdf: strata_robots::KUKA_LWR4_URDF.to_owned(), source: strata_robots::KUKA_LWR4_FILE.to_owned(), tool_link: None }
}

/// The Model the running set's hardware serves, or the exit status and message when
/// none answers.
fn running_model(bus: &Bus) -> Result<strata_schemas::Model, (ExitCode, String)> {
    let key = bus.keys().model();
    match bus.query::<strata_schemas::Model>(&key, ANSWER) {
        Ok(Some(Ok(m))) => Ok(m),
        Ok(Some(Err(e))) => Err((ExitCode::from(1), format!("the Model on {key} does not decode: {e}"))),
        Ok(None) => {
            Err((ExitCode::from(1), format!("no running set answered on {key} (start one with `strata run`; connect with --run DIR or --connect ENDPOINT)")))
        }
        Err(e) => Err((ExitCode::from(1), e.to_string())),
    }
}

/// `strata add-task`.
pub fn add_task(args: AddArgs) -> ExitCode {
    let file = args.file.display().to_string();
    let text = match std::fs::read_to_string(&args.file) {
        Ok(t) => t,
        Err(e) => {
            eprintln!("strata add-task: {file}: {e}");
            return ExitCode::from(2);
        }
    };
    // Parsed here first, so a malformed file is reported without any set running.
    if let Err(e) = strata_task::RawConfig::parse(&file, &text) {
        eprintln!("strata add-task: {e}");
        return ExitCode::from(2);
    }
    // Then against the running set's robot, as its task process will resolve it; with no
    // set to ask, against the default robot (the bundled LWR-IV), so that a bad file is
    // still reported as one.
    let (bus, model) = match open(&args.target).map(|bus| {
        let model = running_model(&bus);
        (bus, model)
    }) {
        Ok((bus, Ok(model))) => (Some(bus), Ok(model)),
        Ok((_, Err((code, message)))) | Err((code, message)) => (None, Err((code, message))),
    };
    let checked = match &model {
        Ok(m) => strata_task::node::robot_model(m)
            .map_err(|e| (ExitCode::from(e.status()), e.to_string()))
            .map(|robot| check_task(&file, &text, args.id.as_deref(), &robot, Some(&m.tool_link))),
        Err(_) => default_robot()
            .model()
            .map_err(|e| (ExitCode::from(1), e))
            .map(|robot| check_task(&file, &text, args.id.as_deref(), &robot, None)),
    };
    match checked {
        Ok(Ok(_)) => {}
        Ok(Err(e)) => {
            eprintln!("strata add-task: {e}");
            return ExitCode::from(2);
        }
        Err((code, e)) => {
            eprintln!("strata add-task: {e}");
            return code;
        }
    }
    let bus = match (bus, model) {
        (Some(bus), Ok(_)) => bus,
        (_, Err((code, message))) => {
            eprintln!("strata add-task: {message}");
            return code;
        }
        (None, Ok(_)) => unreachable!("a Model comes from an open session"),
    };
    let payload = serde_json::json!({"file": file, "text": text, "id": args.id}).to_string();
    ask("add-task", &bus, "add-task", &payload)
}

/// `strata remove-task`.
pub fn remove_task(args: RemoveArgs) -> ExitCode {
    if let Err(e) = strata_bus::keys::check_id(&args.id) {
        eprintln!("strata remove-task: {}: {e}", args.id);
        return ExitCode::from(2);
    }
    match open(&args.target) {
        Ok(bus) => ask("remove-task", &bus, "remove-task", &args.id),
        Err((code, message)) => {
            eprintln!("strata remove-task: {message}");
            code
        }
    }
}
