//! `strata recover`: asks a real arm's adapter to recover from a reflex
//! (`strata/{robot}/hardware/recover`, served by `strata franka`; docs/FRANKA.md).

use std::time::Duration;
use strata_runtime::{BusArgs, Exit};

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    bus: BusArgs,
    /// How long to wait for the hardware's answer, s.
    #[arg(long, default_value_t = 3.0)]
    timeout: f64,
}

pub fn run(args: Args) -> Result<(), Exit> {
    if !(args.timeout > 0.0 && args.timeout.is_finite()) {
        return Err(Exit::Input(format!("--timeout {} must be a positive number of seconds", args.timeout)));
    }
    // On a secure set this is the operator's request.
    let bus = args.bus.open_as(&strata_security::Identity::Operator)?;
    let key = bus.keys().hardware("recover");
    match bus.query_text(&key, "", Duration::from_secs_f64(args.timeout))? {
        Some(Ok(answer)) => {
            eprintln!("strata recover: {answer}");
            Ok(())
        }
        Some(Err(refused)) => Err(Exit::Failure(format!("the hardware refused: {refused}"))),
        None => Err(Exit::Failure(format!("no hardware answered on {key} within {} s (is a real arm's adapter, strata franka, running?)", args.timeout))),
    }
}
