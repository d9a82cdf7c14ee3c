//! `strata`: one binary, one subcommand per role (docs/ARCHITECTURE.md §9), so that a deploy script can
//! start every component by hand.

mod kin;
mod router;
mod solve;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

#[derive(Parser)]
#[command(name = "strata", version, about = "Hierarchical force and position tasks for indirect force controlled robots (eq. 26/27 of the paper)")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Combine a task stack once: JSON in (file or stdin), JSON out. No network.
    Solve(solve::Args),
    /// Forward kinematics, Jacobian and gravity torques of a URDF chain, as JSON.
    Kin(kin::Args),
    /// The zenoh router every component connects to; runs until SIGINT or SIGTERM.
    Router(router::Args),
    /// The simulated KUKA LWR-IV hardware node (rapier physics, built-in joint impedance controller).
    LwrSim(strata_lwr_sim::node::Args),
    /// The combiner: gathers the subtasks' contributions every cycle and commands the hardware.
    Combiner(strata_combiner::node::Args),
    /// One subtask (a task of Table I) as its own process.
    Task(strata_task::node::Args),
    /// The constraint estimator: the direction of allowed tool motion (doors, drawers), published every cycle.
    Estimator(strata_estimator::node::Args),
    /// Run a deploy set (router, hardware, tasks, combiner as child processes) and write metrics.
    Run(strata_launch::Args),
    /// Add a task (a `strata task --config` file) to a running `strata run` set.
    AddTask(strata_launch::control::AddArgs),
    /// Stop one task of a running `strata run` set.
    RemoveTask(strata_launch::control::RemoveArgs),
    /// Reproduce a figure of the paper's section VI (fig3: stiffness sweep, fig4: speed sweep, fig5: ‖q̇_v‖ constrained vs relaxed) from lockstep runs.
    Experiment(strata_launch::experiment::Args),
}

/// A failure the user can fix: printed as one line, exit code 2.
#[derive(Debug)]
pub struct InputError(pub String);

impl std::fmt::Display for InputError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

/// Exit status of a networked role: 0 after a clean stop, 2 for bad input, 1 for a failure.
fn component_exit(role: &str, result: Result<(), strata_runtime::Exit>) -> ExitCode {
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(exit) => {
            eprintln!("strata {role}: {exit}");
            ExitCode::from(exit.status())
        }
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Solve(args) => solve::run(args),
        Command::Kin(args) => kin::run(args),
        Command::Router(args) => return component_exit("router", router::run(args)),
        Command::LwrSim(args) => return component_exit("lwr-sim", strata_lwr_sim::node::run(args)),
        Command::Combiner(args) => return component_exit("combiner", strata_combiner::node::run(args)),
        Command::Task(args) => return component_exit("task", strata_task::node::run(args)),
        Command::Estimator(args) => return component_exit("estimator", strata_estimator::node::run(args)),
        Command::Run(args) => return strata_launch::run(args),
        Command::AddTask(args) => return strata_launch::control::add_task(args),
        Command::RemoveTask(args) => return strata_launch::control::remove_task(args),
        Command::Experiment(args) => return strata_launch::experiment::run(args),
    };
    match result {
        Ok(output) => {
            println!("{output}");
            ExitCode::SUCCESS
        }
        Err(InputError(message)) => {
            eprintln!("strata: {message}");
            ExitCode::from(2)
        }
    }
}
