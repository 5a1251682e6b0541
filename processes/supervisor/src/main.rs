//! `smtgps`: the command a user runs from a shell.
//!
//! - `smtgps run <config> [--run NAME] [--samplers N] [--out DIR]`: the main job, SMT-GPS
//!   (Algorithm 2) through the worker processes (see the `smtgps_supervisor` library docs);
//!   writes `runs/<run name>/` (config.toml, results.md, results.csv, timings.md).
//! - `smtgps ilqr <config> [--condition i]`: the trajectory-centric loop alone, in-process.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod ilqr_cmd;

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
    /// Run the main job (SMT-GPS through the worker processes) on a config file, e.g.
    /// configs/pendulum.toml. The workers (smtgps-sampler, smtgps-dynamics-fitter, smtgps-ilqr,
    /// smtgps-ewc-learner) must be next to this executable: `cargo build --release --workspace`.
    Run {
        /// The experiment's config file.
        config: PathBuf,
        /// The run name (default: run.name of the config); scopes the shared-memory services.
        #[arg(long)]
        run: Option<String>,
        /// Sampler processes (default: pipeline.samplers of the config).
        #[arg(long)]
        samplers: Option<usize>,
        /// The run directory (default: runs/<run name>).
        #[arg(long)]
        out: Option<PathBuf>,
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
        Command::Run {
            config,
            run,
            samplers,
            out,
        } => run_main(smtgps_supervisor::RunOptions {
            config,
            run,
            samplers,
            out,
            bin_dir: None,
        }),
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

fn run_main(opts: smtgps_supervisor::RunOptions) -> anyhow::Result<()> {
    smtgps_process::install_ctrlc()?;
    let s = smtgps_supervisor::run(&opts)?;
    let ok = s
        .rows
        .last()
        .map(|r| r.global.iter().filter(|e| e.success).count())
        .unwrap_or(0);
    println!(
        "smtgps: {} tasks in {:.2} s; the global policy alone succeeds on {ok} of {} tasks; results in {}",
        s.rows.len(),
        s.timings.total.as_secs_f64(),
        s.rows.len(),
        s.dir.display()
    );
    Ok(())
}
