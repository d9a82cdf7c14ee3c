//! `strata router`: zenoh's own router, in-process: the one router of a set, which
//! carries discovery, liveliness, queries and every sample not linked directly
//! (docs/ARCHITECTURE.md §5).

use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::time::Duration;
use strata_bus::{Bus, BusOptions, SessionMode, DEFAULT_ENDPOINT};
use strata_runtime::{stop_flag, Exit};

#[derive(clap::Args)]
pub struct Args {
    /// Endpoint to listen on [default: tcp/127.0.0.1:7447]. Repeatable.
    #[arg(long, value_name = "ENDPOINT")]
    listen: Vec<String>,
    /// zenoh JSON5 config file (e.g. deploy/zenoh/router.json5); `--listen` still wins.
    #[arg(long, value_name = "CONFIG")]
    zenoh: Option<PathBuf>,
    /// Run the router's threads under SCHED_FIFO at PRIO (1–99); needs root or
    /// CAP_SYS_NICE. Default: ordinary scheduling.
    #[arg(long, value_name = "PRIO", value_parser = clap::value_parser!(u8).range(1..=99))]
    rt_priority: Option<u8>,
    /// Pin the router's threads to these CPUs (e.g. `1` or `0,2-3`); see `--cpus` of the
    /// other roles. Default: any CPU.
    #[arg(long, value_name = "LIST")]
    cpus: Option<strata_runtime::realtime::CpuList>,
    #[command(flatten)]
    security: strata_runtime::SecurityArgs,
}

pub fn run(args: Args) -> Result<(), Exit> {
    let listen = if args.listen.is_empty() && args.zenoh.is_none() { vec![DEFAULT_ENDPOINT.to_owned()] } else { args.listen };
    // One router serves every robot of its network: its session names none.
    let mut options = BusOptions { config: args.zenoh, listen: listen.clone(), ..BusOptions::new(strata_bus::EVERY_ROBOT, SessionMode::Router) };
    args.security.apply(&mut options, &strata_security::Identity::Router)?;
    let stop = stop_flag()?;
    strata_runtime::apply_scheduling(args.rt_priority, args.cpus.as_ref().map(|c| c.0.as_slice()))?;
    let bus = Bus::open(&options)?;
    let where_ = if listen.is_empty() { "the endpoints of the config file".to_owned() } else { listen.join(", ") };
    eprintln!("strata router: listening on {where_} (zenoh id {})", bus.session().zid());
    while !stop.load(Ordering::SeqCst) {
        std::thread::sleep(Duration::from_millis(20));
    }
    eprintln!("strata router: stopping");
    Ok(())
}
