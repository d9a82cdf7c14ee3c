//! `strata render RECORDING --at T`: a PNG of a recorded run at simulated time T, and
//! the camera and State it was drawn with as JSON (strata_launch::render).

use std::path::PathBuf;
use strata_launch::render::{render, Options, DEFAULT_HEIGHT, DEFAULT_WIDTH};
use strata_runtime::Exit;

#[derive(clap::Args)]
pub struct Args {
    /// The recording: DIR/recording.mcap of `strata run`.
    #[arg(value_name = "RECORDING")]
    recording: PathBuf,
    /// Simulated time to draw, s (the State nearest to it).
    #[arg(long, value_name = "T", allow_hyphen_values = true)]
    at: f64,
    /// The PNG [default: render_T.png beside the recording]; OUT.json (the same path with
    /// the extension json) gets the camera and the State drawn.
    #[arg(long, value_name = "PNG")]
    out: Option<PathBuf>,
    /// Image width, pixels.
    #[arg(long, default_value_t = DEFAULT_WIDTH)]
    width: u32,
    /// Image height, pixels.
    #[arg(long, default_value_t = DEFAULT_HEIGHT)]
    height: u32,
}

pub fn run(args: Args) -> Result<(), Exit> {
    let options = Options { at: args.at, out: args.out, width: args.width, height: args.height };
    let r = render(&args.recording, &options)?;
    eprintln!("strata render: {} and {} (the State at {:.3} s)", r.png.display(), r.json.display(), r.state_time);
    Ok(())
}
