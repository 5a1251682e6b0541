//! `smtgps`: the command a user runs from a shell.
//!
//! `smtgps run <config>` runs the main job on a configuration file. Until the multi-process
//! supervisor lands it rolls each task condition out under the config's initial controller and
//! prints a per-condition summary (final state, total cost, success).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod ilqr_cmd;
mod summary;

#[derive(Parser)]
#[command(
    name = "smtgps",
    version,
    about = "Sequential Multi-Task Guided Policy Search"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the main job on a config file (e.g. configs/pendulum.toml).
    Run {
        /// The experiment's config file.
        config: PathBuf,
    },
    /// Run the trajectory-centric loop (sample, fit, LQR step) on each task condition alone.
    Ilqr {
        /// The experiment's config file.
        config: PathBuf,
        /// Only this condition (an index into env.conditions).
        #[arg(long)]
        condition: Option<usize>,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Run { config } => summary::run(&config),
        Command::Ilqr { config, condition } => match ilqr_cmd::run(&config, condition) {
            Ok(true) => Ok(()),
            Ok(false) => Err(anyhow::anyhow!("some conditions were not solved")),
            Err(e) => Err(e),
        },
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
