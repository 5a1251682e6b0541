//! The runs an experiment stands on, each made by this executable's own commands in a child
//! process (`smtgps run` through the worker processes, `smtgps ddpg`, `smtgps mdgps`), with stderr in a log
//! beside the run directory. A run whose directory holds a `complete` marker and the same config
//! is reused, so `experiment all` makes each run once and an interrupted experiment goes on
//! where it stopped.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use anyhow::{Context, bail};
use smtgps_process::worker::is_shutdown;

/// The file that marks a finished run: it holds the seed and the config text that made it.
const COMPLETE: &str = "complete";

/// One run to make.
#[derive(Debug, Clone)]
pub struct RunSpec {
    /// The subcommand: "run", "ddpg" or "mdgps".
    pub command: &'static str,
    /// The config file the child reads (written into the experiment's folder).
    pub config: PathBuf,
    /// Its text (what reuse compares).
    pub config_text: String,
    /// The seed.
    pub seed: u64,
    /// The run directory.
    pub dir: PathBuf,
}

/// What happened to a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunOutcome {
    /// Made now.
    Made,
    /// Found complete with the same config.
    Reused,
}

/// The marker's content for `spec`.
fn marker(spec: &RunSpec) -> String {
    format!(
        "{} --seed {}\n{}",
        spec.command, spec.seed, spec.config_text
    )
}

/// Whether `spec.dir` holds a complete run of `spec`'s config and seed.
pub fn is_complete(spec: &RunSpec) -> bool {
    std::fs::read_to_string(spec.dir.join(COMPLETE)).ok() == Some(marker(spec))
}

/// The run's shared-memory name: unique per experiment run directory and process.
fn run_name(spec: &RunSpec) -> String {
    let leaf = spec
        .dir
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "run".into());
    format!("exp-{leaf}-{}", std::process::id())
}

/// Makes `spec`'s run unless it is complete. Ctrl-C (or SIGTERM) stops the child with SIGINT
/// and returns an error saying so; the run directory is then left without its marker.
pub fn ensure(spec: &RunSpec) -> anyhow::Result<RunOutcome> {
    if is_complete(spec) {
        return Ok(RunOutcome::Reused);
    }
    if spec.dir.exists() {
        std::fs::remove_dir_all(&spec.dir)
            .with_context(|| format!("removing the incomplete run {}", spec.dir.display()))?;
    }
    let parent = spec.dir.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).with_context(|| parent.display().to_string())?;
    let exe = std::env::current_exe().context("locating the smtgps executable")?;
    let log_path = spec.dir.with_extension("log");
    let log = std::fs::File::create(&log_path).with_context(|| log_path.display().to_string())?;
    let mut cmd = Command::new(&exe);
    cmd.arg(spec.command)
        .arg(&spec.config)
        .arg("--seed")
        .arg(spec.seed.to_string())
        .arg("--out")
        .arg(&spec.dir);
    if spec.command == "run" {
        cmd.arg("--run").arg(run_name(spec));
    }
    let line = format!("{cmd:?}");
    let mut child = cmd
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::from(log))
        .spawn()
        .with_context(|| format!("starting {}", exe.display()))?;
    let status = loop {
        if let Some(status) = child.try_wait()? {
            break status;
        }
        if is_shutdown() {
            // SAFETY: sends SIGINT to our own child, whose pid we hold and have not reaped.
            unsafe {
                libc::kill(child.id() as i32, libc::SIGINT);
            }
            let _ = child.wait();
            bail!(
                "interrupted while making {} (its log: {})",
                spec.dir.display(),
                log_path.display()
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    if !status.success() {
        bail!("{line} failed ({status}); its log: {}", log_path.display());
    }
    std::fs::write(spec.dir.join(COMPLETE), marker(spec))
        .with_context(|| spec.dir.display().to_string())?;
    Ok(RunOutcome::Made)
}
