//! `smtgps-sampler --config <file> --run <name> --epoch <u64> [--instance i]`: spawned by the
//! supervisor (see the library docs).

use std::process::ExitCode;

use clap::Parser;
use smtgps_process::{WorkerArgs, install_ctrlc};

fn main() -> ExitCode {
    let args = WorkerArgs::parse();
    let result = install_ctrlc().and_then(|()| smtgps_sampler::run(&args));
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("smtgps-sampler {}: error: {e}", args.instance);
            ExitCode::FAILURE
        }
    }
}
