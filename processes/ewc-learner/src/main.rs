//! `smtgps-ewc-learner --config <file> --run <name> --epoch <u64>`: spawned by the supervisor
//! (see the library docs).

use std::process::ExitCode;

use clap::Parser;
use smtgps_process::{WorkerArgs, install_ctrlc};

fn main() -> ExitCode {
    let args = WorkerArgs::parse();
    match install_ctrlc().and_then(|()| smtgps_ewc_learner::run(&args)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("smtgps-ewc-learner: error: {e}");
            ExitCode::FAILURE
        }
    }
}
