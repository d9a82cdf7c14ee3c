//! `strata estimator --config FILE [--id ID]`: the constraint-estimator node.
//!
//! Startup: parse the file (exit 2 on a bad file, before touching the network), query the
//! hardware's Model for the base pose, subscribe to State, then declare
//! `strata/{robot}/alive/estimator/{id}`.
//!
//! Every State in seq order (in lockstep none skipped, so that the estimate is the same
//! function of the State sequence in every run; in realtime the States a newer one
//! overtook while the process was descheduled are skipped and counted,
//! [`strata_runtime::BacklogFilter`]): the tool position at q, mapped to the world with
//! the Model's base pose, goes into the [`Estimator`]; the estimate is published as a
//! Constraint (world frame) on `strata/{robot}/constraint/{id}` with `seq` = the State's
//! seq, so that a task can tell which cycle an estimate answers. Each State is handled in
//! the zenoh callback that brought it ([`strata_runtime::NodeShell`]; zenoh hands one
//! publisher's samples over in order, one at a time). A repeated State (a lockstep
//! hardware waiting) gets the same Constraint again, byte for byte; a State older than the
//! last one answered gets none ([`strata_runtime::Answered`]).
//!
//! With `--lockstep` the Constraint publisher never drops (the put waits when the link is
//! congested), like every publisher of a lockstep set: a task waits for the Constraint of
//! each State, and a dropped one would cost it `--constraint-wait`; and no State is
//! skipped as a backlog.

use crate::config::Config;
use crate::estimate::{Estimate, Estimator, Kind};
use nalgebra::Vector3;
use std::path::PathBuf;
use std::time::{Duration, Instant};
use strata_bus::{Publisher, Role};
use strata_runtime::{stop_flag, Answered, Backlog, BacklogFilter, BusArgs, Exit, NodeShell, Older, RateLimitedLog};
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
    /// Lockstep run: publish every Constraint losslessly (a congested link makes the put
    /// wait instead of dropping it), as every role of a lockstep set does, and answer every
    /// State, none skipped as a backlog (`strata run --lockstep` sets it).
    #[arg(long)]
    pub lockstep: bool,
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
        flags: if e.at_end { Constraint::AT_END } else { 0 },
    }
}

/// The force the robot exerts at the tool by the IFC's deflection, world frame: the
/// translational part of J^{T+} K (q_v − q) (identity 15), from the State's Jacobian (base
/// frame). Zero when the State's sizes do not fit (the hardware checks them; this only
/// keeps a malformed State from panicking).
pub fn model_pull(s: &State, stiffness: &[f64], base: &nalgebra::Isometry3<f64>) -> Vector3<f64> {
    let n = stiffness.len();
    let j = &s.jacobian;
    if s.q.len() != n || s.q_v.len() != n || j.rows != 6 || j.cols as usize != n || j.data.len() != 6 * n {
        return Vector3::zeros();
    }
    let j = nalgebra::DMatrix::from_row_slice(6, n, &j.data);
    let h = strata_core::tasks::model_wrench(&j, stiffness, &s.q_v, &s.q);
    base.rotation * Vector3::new(h[0], h[1], h[2])
}

/// The estimator's side of the cycle: the state of its [`NodeShell`].
struct Responder {
    id: String,
    /// Robot base in the world.
    base: nalgebra::Isometry3<f64>,
    /// The joint stiffness K of the hardware's impedance controller (its Model): the pull
    /// on the handle is the model wrench J^{T+} K (q_v − q) (identity 15).
    stiffness: Vec<f64>,
    estimator: Estimator,
    publisher: Publisher<Constraint>,
    /// The kind of the last estimate (its changes are logged).
    last_kind: Kind,
    /// The last State answered and its Constraint.
    answered: Answered<Constraint>,
    /// Which States queued up while the process was descheduled (realtime only).
    backlog: BacklogFilter,
    /// Skipped States: the first logged, then at most a summary a second.
    skips: RateLimitedLog,
}

impl Responder {
    /// State `s`, which arrived at `arrival_ns` (Unix ns).
    fn state(&mut self, s: &State, arrival_ns: u64) -> Result<(), Exit> {
        // A State that a newer one overtook while this process was descheduled is skipped
        // (never in lockstep): the newest one's tool position is as good for the fit.
        if let Backlog::Skip { late_ns } = self.backlog.check(s.sent_ns, arrival_ns) {
            self.skips.log(Instant::now(), "", "", || strata_runtime::backlog::skip_line(s.seq, late_ns));
            return Ok(());
        }
        let (id, base, stiffness, estimator, last_kind) = (&self.id, &self.base, &self.stiffness, &mut self.estimator, &mut self.last_kind);
        let answer = self.answered.answer(s.seq, || {
            // Only for a State not answered yet: a repeat gets the stored Constraint.
            let pull = model_pull(s, stiffness, base);
            let p = base * nalgebra::Point3::from(s.tool_pose.position);
            let at_end = estimator.estimate().at_end;
            let e = *estimator.observe(s.time, p.coords, pull);
            if e.at_end != at_end {
                eprintln!("strata estimator {id}: State {}: {}", s.seq, if e.at_end { "at the end of the travel" } else { "moving on from the end" });
            }
            if e.kind != *last_kind {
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
                *last_kind = e.kind;
            }
            Some(constraint(s.seq, id, &e))
        });
        match answer.message() {
            Some(c) => self.publisher.put(c).map_err(Exit::from),
            None => Ok(()),
        }
    }
}

/// Runs the node until SIGINT/SIGTERM.
pub fn run(args: Args) -> Result<(), Exit> {
    let mut config = Config::read(&args.config)?;
    if let Some(id) = &args.id {
        strata_bus::keys::check_id(id).map_err(|e| Exit::Input(format!("--id: {e}")))?;
        config.id = id.clone();
    }
    let stop = stop_flag()?;
    let bus = args.bus.open_as(&strata_security::Identity::Estimator(config.id.clone()))?;
    let model = strata_runtime::wait_for_model_as(&bus, &format!("strata estimator {}", config.id), args.model_timeout, &stop)?;
    let base = model.base_pose.isometry();
    let mut cfg = config.estimator.clone();
    // The guess is written in the robot base frame; the estimate lives in the world.
    cfg.initial_direction = base.rotation * cfg.initial_direction;
    let id = config.id.clone();
    let key = bus.keys().constraint(&id);
    let responder = Responder {
        id: id.clone(),
        base,
        stiffness: model.stiffness.clone(),
        estimator: Estimator::new(cfg),
        publisher: bus.publisher_for::<Constraint>(&key, args.lockstep)?,
        last_kind: Kind::Unknown,
        answered: Answered::new(Older::Ignore),
        backlog: BacklogFilter::for_rate(model.rate_hz, args.lockstep),
        skips: RateLimitedLog::new(&format!("strata estimator {id}"), "States skipped as a backlog"),
    };
    let mut shell = NodeShell::new(bus, stop, responder);
    // The token before the first answer, as for a task.
    shell.declare_alive(Role::Estimator, &id)?;
    let states = shell.keys().state();
    shell.subscribe::<State, _>(&states, |r, m| match m.message {
        Ok(s) => r.state(&s, strata_bus::unix_time_ns()),
        Err(e) => {
            eprintln!("strata estimator: a State payload does not decode: {e}");
            Ok(())
        }
    })?;
    eprintln!("strata estimator {id}: publishing on {key}");

    // Nothing is timed but the summary of skipped States; the main thread watches the
    // stop flag.
    let mut r = shell.run_until_stopped(|r| {
        r.skips.flush(Instant::now());
        Ok(Instant::now() + Duration::from_millis(100))
    })?;
    r.skips.finish(Instant::now());
    eprintln!("strata estimator {id}: stopped; {} States skipped as a backlog", r.backlog.skipped());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::{CommandFactory, Parser};

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        args: Args,
    }

    #[test]
    fn lockstep_is_a_flag_off_by_default_and_documented() {
        let parse = |extra: &[&str]| Cli::try_parse_from(["estimator", "--config", "e.toml"].iter().chain(extra)).expect("parses").args;
        assert!(!parse(&[]).lockstep);
        assert!(parse(&["--lockstep"]).lockstep);
        let help = Cli::command().render_long_help().to_string();
        assert!(help.contains("--lockstep") && help.contains("losslessly"), "{help}");
    }

    #[test]
    fn a_constraint_carries_the_estimate_and_the_state_seq() {
        let e = Estimate {
            kind: Kind::Revolute,
            direction: Vector3::new(0.0, 1.0, 0.0),
            confidence: 0.75,
            axis_point: Vector3::new(1.0, 2.0, 3.0),
            axis_direction: Vector3::new(0.0, 0.0, 1.0),
            radius: 0.4,
            at_end: true,
        };
        let c = constraint(17, "door", &e);
        assert_eq!((c.seq, c.estimator_id.as_str(), c.kind), (17, "door", ConstraintKind::Revolute));
        assert_eq!((c.direction, c.axis_point, c.axis_direction), ([0.0, 1.0, 0.0], [1.0, 2.0, 3.0], [0.0, 0.0, 1.0]));
        assert_eq!((c.confidence, c.radius), (0.75, 0.4));
        assert_eq!(c.flags, Constraint::AT_END);
        assert!(!constraint(18, "door", &Estimate { at_end: false, ..e }).at_end());
    }
}
