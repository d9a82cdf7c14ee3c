//! `strata add-task FILE.toml [--id ID]` and `strata remove-task ID` (DESIGN §6): change
//! the task set of a running `strata run`.
//!
//! `strata run` serves two queryables while the set runs:
//! - `strata/{robot}/launch/add-task`, payload JSON `{"file", "text", "id"}`: the task
//!   file is checked exactly as a deploy file's `[[task]]` (same parser, resolved against
//!   the bundled LWR-IV), written to `DIR/config/<id>.toml` and started as one more
//!   managed child `task-<id>` (stopped at the end of the run like the others). In
//!   lockstep the combiner awaits a task that has just appeared only up to its
//!   `--lockstep-timeout-ms`, so a newcomer joins without stalling the cycle.
//! - `strata/{robot}/launch/remove-task`, payload: the id: SIGTERM to that child; the
//!   combiner sees its liveliness token go.
//!
//! The commands find the set with `--run DIR` (the `DIR/endpoint` that `strata run`
//! writes) or the usual `--connect ENDPOINT`. Exit status: 0 done; 2 bad input (a task
//! file error names file:line: key, an unknown or duplicate id); 1 no running set answered.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::mpsc::{channel, Sender};
use std::time::Duration;
use strata_bus::{Bus, Service};
use strata_runtime::BusArgs;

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

/// Checks a task file as `strata run` checks a deploy file's task; returns its id.
pub fn check_task(file: &str, text: &str, id: Option<&str>) -> Result<String, String> {
    let cfg = strata_task::RawConfig::parse(file, text).map_err(|e| e.to_string())?;
    let model = strata_core::RobotModel::from_urdf_str(strata_robots::KUKA_LWR4_URDF, None, Some(strata_robots::KUKA_LWR4_TOOL))
        .map_err(|e| format!("the bundled LWR-IV URDF: {e}"))?;
    let resolved = cfg.resolve(&model, Some(strata_robots::KUKA_LWR4_TOOL), id).map_err(|e| e.to_string())?;
    Ok(resolved.id)
}

/// Declares the two queryables; requests go to `tx` (the run's main loop answers them).
pub fn serve(bus: &Bus, tx: Sender<Request>) -> Result<Vec<Service>, strata_bus::BusError> {
    let keys = bus.keys().clone();
    let add_tx = std::sync::Mutex::new(tx.clone());
    let add = bus.serve_text(&keys.launch("add-task"), move |payload| {
        let v: serde_json::Value = serde_json::from_str(payload).map_err(|e| format!("add-task: malformed request: {e}"))?;
        let (file, text) = (v["file"].as_str().unwrap_or("task"), v["text"].as_str().unwrap_or(""));
        let id = check_task(file, text, v["id"].as_str())?;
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

fn open(role: &str, t: &Target) -> Result<Bus, ExitCode> {
    let mut bus = t.bus.clone();
    if let Some(dir) = &t.run {
        let p = dir.join("endpoint");
        match std::fs::read_to_string(&p) {
            Ok(e) => bus.connect.push(e.trim().to_owned()),
            Err(e) => {
                eprintln!("strata {role}: {}: {e} (is a `strata run --out {}` running?)", p.display(), dir.display());
                return Err(ExitCode::from(1));
            }
        }
    }
    bus.open().map_err(|e| {
        eprintln!("strata {role}: no running set: {e}");
        ExitCode::from(e.status())
    })
}

fn ask(role: &str, t: &Target, request: &str, payload: &str) -> ExitCode {
    let bus = match open(role, t) {
        Ok(b) => b,
        Err(c) => return c,
    };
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
    // Checked here first, so a bad file is reported without any set running.
    if let Err(e) = check_task(&file, &text, args.id.as_deref()) {
        eprintln!("strata add-task: {e}");
        return ExitCode::from(2);
    }
    let payload = serde_json::json!({"file": file, "text": text, "id": args.id}).to_string();
    ask("add-task", &args.target, "add-task", &payload)
}

/// `strata remove-task`.
pub fn remove_task(args: RemoveArgs) -> ExitCode {
    if let Err(e) = strata_bus::keys::check_id(&args.id) {
        eprintln!("strata remove-task: {}: {e}", args.id);
        return ExitCode::from(2);
    }
    ask("remove-task", &args.target, "remove-task", &args.id)
}
