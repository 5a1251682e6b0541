//! `smtgps-sampler --config <file> --run <name> --epoch <u64> [--instance i]`: spawned by the
//! supervisor (see the library docs).

use std::process::ExitCode;

fn main() -> ExitCode {
    smtgps_process::worker_main(
        |args| format!("smtgps-sampler {}", args.instance),
        smtgps_sampler::run,
    )
}
