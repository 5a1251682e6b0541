//! `smtgps-ewc-learner --config <file> --run <name> --epoch <u64>`: spawned by the supervisor
//! (see the library docs).

use std::process::ExitCode;

fn main() -> ExitCode {
    smtgps_process::worker_main(
        |_| "smtgps-ewc-learner".to_string(),
        smtgps_ewc_learner::run,
    )
}
