//! [`worker_main`]: the `main` of every worker binary.

use std::process::ExitCode;

use clap::Parser;

use crate::error::ProcessError;
use crate::worker::{WorkerArgs, install_ctrlc};

/// Parses the [`WorkerArgs`], installs the signal handlers ([`install_ctrlc`]) and runs the
/// worker's `run`; an error is printed to stderr as `<label>: error: <error>`, `label` the
/// worker's name in its messages, and is a failure exit status.
pub fn worker_main(
    label: impl FnOnce(&WorkerArgs) -> String,
    run: impl FnOnce(&WorkerArgs) -> Result<(), ProcessError>,
) -> ExitCode {
    let args = WorkerArgs::parse();
    match install_ctrlc().and_then(|()| run(&args)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("{}: error: {e}", label(&args));
            ExitCode::FAILURE
        }
    }
}
