//! `smtgps-dynamics-fitter --config <file> --run <name> --epoch <u64>`: spawned by the
//! supervisor (see the library docs).

use std::process::ExitCode;

use clap::Parser;
use smtgps_process::{WorkerArgs, install_ctrlc};

fn main() -> ExitCode {
    let args = WorkerArgs::parse();
    match install_ctrlc().and_then(|()| smtgps_dynamics_fitter::run(&args)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("smtgps-dynamics-fitter: error: {e}");
            ExitCode::FAILURE
        }
    }
}
