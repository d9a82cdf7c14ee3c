//! `strata`: one binary, one subcommand per role (docs/ARCHITECTURE.md §9), so that a deploy script can
//! start every component by hand.

mod certs;
mod kin;
mod recover;
mod render;
mod router;
mod solve;

use clap::{Parser, Subcommand};
use std::process::ExitCode;
use strata_runtime::Exit;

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
    /// A Franka FR3 (or franka-sim) as the hardware node, through Franka's network protocol.
    Franka(strata_franka::node::Args),
    /// Ask a real arm's adapter (strata franka) to recover from a reflex.
    Recover(recover::Args),
    /// The combiner: gathers the subtasks' contributions every cycle and commands the hardware.
    Combiner(strata_combiner::node::Args),
    /// One subtask (a task of Table I) as its own process.
    Task(strata_task::node::Args),
    /// The constraint estimator: the direction of allowed tool motion (doors, drawers), published every cycle.
    Estimator(strata_estimator::node::Args),
    /// The arm as ROS 2 sees it over rmw_zenoh: /joint_states, /tf, /wrench, /robot_description, /diagnostics (plain sets only: --certs is refused).
    Ros2(strata_ros2::node::Args),
    /// Run a deploy set (router, hardware, tasks, combiner as child processes) and write metrics.
    Run(strata_launch::Args),
    /// Add a task (a `strata task --config` file) to a running `strata run` set.
    AddTask(strata_launch::control::AddArgs),
    /// Stop one task of a running `strata run` set.
    RemoveTask(strata_launch::control::RemoveArgs),
    /// Make the secure profile's CA, one certificate per component and the access control of a set.
    Certs(certs::Args),
    /// Draw a recording (DIR/recording.mcap of `strata run`) at simulated time T as a PNG: the arm, the scene, the contact forces.
    Render(render::Args),
    /// Reproduce a figure of the paper's section VI (fig3: stiffness sweep, fig4: speed sweep, fig5: ‖q̇_v‖ constrained vs relaxed) from lockstep runs.
    Experiment(strata_launch::experiment::Args),
}

/// Every subcommand ends here: `Ok(Some(text))` prints text on standard output (the
/// offline tools' JSON); an [`Exit`] prints its message on standard error, prefixed with
/// the command, and sets the exit status of its kind (2 bad input, 1 failure, 130
/// interrupted; docs/ARCHITECTURE.md §9).
fn finish(command: &str, result: Result<Option<String>, Exit>) -> ExitCode {
    match result {
        Ok(output) => {
            if let Some(text) = output {
                println!("{text}");
            }
            ExitCode::SUCCESS
        }
        Err(exit) => {
            eprintln!("{command}: {exit}");
            ExitCode::from(exit.status())
        }
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // Before any thread: zenoh reads its runtime once, from the environment. A task in a
    // process of its own sends one sample per State: all of zenoh on one thread.
    let one_thread = matches!(&cli.command, Command::Task(args) if args.config.len() == 1);
    strata_bus::configure_zenoh_runtime(if one_thread { strata_bus::ZENOH_RUNTIME_ONE_THREAD } else { strata_bus::ZENOH_RUNTIME });
    let printed = |r: Result<String, Exit>| r.map(Some);
    let quiet = |r: Result<(), Exit>| r.map(|()| None);
    let (command, result) = match cli.command {
        Command::Solve(args) => ("strata", printed(solve::run(args))),
        Command::Kin(args) => ("strata", printed(kin::run(args))),
        Command::Router(args) => ("strata router", quiet(router::run(args))),
        Command::LwrSim(args) => ("strata lwr-sim", quiet(strata_lwr_sim::node::run(args))),
        Command::Franka(args) => ("strata franka", quiet(strata_franka::node::run(args))),
        Command::Recover(args) => ("strata recover", quiet(recover::run(args))),
        Command::Combiner(args) => ("strata combiner", quiet(strata_combiner::node::run(args))),
        Command::Task(args) => ("strata task", quiet(strata_task::node::run(args))),
        Command::Estimator(args) => ("strata estimator", quiet(strata_estimator::node::run(args))),
        Command::Ros2(args) => ("strata ros2", quiet(strata_ros2::node::run(args))),
        Command::Run(args) => ("strata run", quiet(strata_launch::run(args))),
        Command::AddTask(args) => ("strata add-task", quiet(strata_launch::control::add_task(args))),
        Command::RemoveTask(args) => ("strata remove-task", quiet(strata_launch::control::remove_task(args))),
        Command::Certs(args) => ("strata certs", quiet(certs::run(args))),
        Command::Render(args) => ("strata render", quiet(render::run(args))),
        Command::Experiment(args) => ("strata experiment", quiet(strata_launch::experiment::run(args))),
    };
    finish(command, result)
}
