//! `strata estimator --config FILE [--id ID]`: the constraint-estimator node.
//!
//! Startup: parse the file (exit 2 on a bad file, before touching the network), query the
//! hardware's Model for the base pose, subscribe to State, then declare
//! `strata/{robot}/alive/estimator/{id}`.
//!
//! Every State, in seq order and none skipped (a queue is worked off in order, so that
//! the estimate is the same function of the State sequence in every run): the tool
//! position at q, mapped to the world with the Model's base pose, goes into the
//! [`Estimator`]; the estimate is published as a Constraint (world frame) on
//! `strata/{robot}/constraint/{id}` with `seq` = the State's seq, so that a task can tell
//! which cycle an estimate answers. A repeated State (a lockstep hardware waiting) gets the
//! same Constraint again.

use crate::config::Config;
use crate::estimate::{Estimate, Estimator, Kind};
use nalgebra::Vector3;
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::mpsc;
use std::time::Duration;
use strata_bus::Role;
use strata_runtime::{stop_flag, BusArgs, Exit};
use strata_schemas::{Constraint, ConstraintKind, State};

/// Options of `strata estimator`.
#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    pub bus: BusArgs,
    /// The estimator config file (TOML; see components/estimator/README.md).
    #[arg(long, value_name = "FILE")]
    pub config: PathBuf,
    /// Overrides the file's id (the key strata/{robot}/constraint/{id}).
    #[arg(long)]
    pub id: Option<String>,
    /// How long to wait for the hardware's Model (s).
    #[arg(long, default_value_t = 30.0, value_name = "S")]
    pub model_timeout: f64,
}

/// The Constraint message of an estimate.
pub fn constraint(seq: u64, id: &str, e: &Estimate) -> Constraint {
    let kind = match e.kind {
        Kind::Unknown => ConstraintKind::Unknown,
        Kind::Prismatic => ConstraintKind::Prismatic,
        Kind::Revolute => ConstraintKind::Revolute,
    };
    let a = |v: Vector3<f64>| [v.x, v.y, v.z];
    Constraint {
        seq,
        estimator_id: id.to_owned(),
        kind,
        direction: a(e.direction),
        confidence: e.confidence,
        axis_point: a(e.axis_point),
        axis_direction: a(e.axis_direction),
        radius: e.radius,
    }
}

/// Runs the node until SIGINT/SIGTERM.
pub fn run(args: Args) -> Result<(), Exit> {
    let mut config = Config::read(&args.config).map_err(|e| Exit::Input(e.to_string()))?;
    if let Some(id) = &args.id {
        strata_bus::keys::check_id(id).map_err(|e| Exit::Input(format!("--id: {e}")))?;
        config.id = id.clone();
    }
    let stop = stop_flag()?;
    let bus = args.bus.open()?;
    let model = strata_runtime::wait_for_model(&bus, args.model_timeout, &stop)?;
    let base = model.base_pose.isometry();
    let mut cfg = config.estimator.clone();
    // The guess is written in the robot base frame; the estimate lives in the world.
    cfg.initial_direction = base.rotation * cfg.initial_direction;
    let mut estimator = Estimator::new(cfg);
    let id = config.id.clone();
    let key = bus.keys().constraint(&id);
    let publisher = bus.publisher::<Constraint>(&key)?;
    let (tx, rx) = mpsc::channel::<Box<State>>();
    let _states = bus.subscribe::<State, _>(&bus.keys().state(), move |r| match r.message {
        Ok(s) => {
            let _ = tx.send(Box::new(s));
        }
        Err(e) => eprintln!("strata estimator: a State payload does not decode: {e}"),
    })?;
    let _token = bus.alive_token(Role::Estimator, &id)?;
    eprintln!("strata estimator {id}: publishing on {key}");

    let mut last: Option<Constraint> = None;
    let mut last_kind = Kind::Unknown;
    while !stop.load(Ordering::SeqCst) {
        let first = match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(s) => s,
            Err(mpsc::RecvTimeoutError::Timeout) => continue,
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
        };
        let mut states = vec![first];
        states.extend(rx.try_iter());
        states.sort_by_key(|s| s.seq);
        for s in states {
            match &last {
                Some(c) if s.seq < c.seq => continue,
                Some(c) if s.seq == c.seq => {
                    publisher.put(c)?;
                    continue;
                }
                _ => {}
            }
            let p = base * nalgebra::Point3::from(s.tool_pose.position);
            let e = *estimator.update(p.coords);
            if e.kind != last_kind {
                eprintln!(
                    "strata estimator {id}: State {}: now {:?} (d = [{:.3}, {:.3}, {:.3}], confidence {:.2}{})",
                    s.seq,
                    e.kind,
                    e.direction.x,
                    e.direction.y,
                    e.direction.z,
                    e.confidence,
                    if e.kind == Kind::Revolute { format!(", radius {:.3} m", e.radius) } else { String::new() }
                );
                last_kind = e.kind;
            }
            let c = constraint(s.seq, &id, &e);
            publisher.put(&c)?;
            last = Some(c);
        }
    }
    eprintln!("strata estimator {id}: stopped");
    Ok(())
}
