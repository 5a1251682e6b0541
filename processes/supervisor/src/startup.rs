//! Start-up of `smtgps run`, the steps before the workers are spawned (protocol step 1 of the
//! crate docs): reading the config (with a `--seed` override), waiting for or refusing an
//! earlier run of the same name, creating the run's node and every channel's services around a
//! new [`Supervisor`], and preparing the run directory; also the Ctrl-C check the start-up steps
//! make between steps and the workers' compute reports in the run directory.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use smtgps_process::ProcessError;
use smtgps_process::worker::interrupted;
use smtgps_shared::config::{Config, Override};
use smtgps_shared::method::experiment::make_env;
use smtgps_shared::policy::MlpLayout;
use smtgps_shared::shape::Shape;
use smtgps_wire::policy::policy_len;
use smtgps_wire::{
    Control, Expect, Heartbeat, Role, RolloutRequest, TaskAssignment, WireError, WireNode,
    cleanup_dead_nodes, slice,
};

use crate::pool::{Resume, Spawn, Workers};
use crate::{RunOptions, Supervisor};
use smtgps_outputs::results::Timings;

/// The config file of a run, as read.
pub(crate) struct ConfigFile {
    /// The file, canonical.
    pub(crate) path: PathBuf,
    /// The resolved config with the `--set` and `--seed` overrides applied: every key, its
    /// value and where it came from (the run directory's `config.toml`).
    pub(crate) text: String,
    /// The text, parsed.
    pub(crate) config: Config,
}

/// Reads and parses `opts.config`, applying `opts.set` and `opts.seed`.
pub(crate) fn read_config(opts: &RunOptions) -> Result<ConfigFile, ProcessError> {
    let config_path = std::fs::canonicalize(&opts.config)
        .map_err(|e| ProcessError::io(opts.config.display(), e))?;
    let overrides = Override::with_seed(&opts.set, opts.seed).map_err(ProcessError::Usage)?;
    let (config, text) = Config::load_resolved(&opts.config, &overrides)?;
    Ok(ConfigFile {
        path: config_path,
        text,
        config,
    })
}

/// Takes the run name's lock for the life of the returned file: a second `smtgps run` of the same
/// name on this host is refused at once, even one started at the same moment (the live-node check
/// alone cannot see a run that has not created its nodes yet). The lock is the OS's (flock): it
/// goes with the process, so a killed supervisor leaves none behind.
pub(crate) fn lock_run(run_name: &str) -> Result<std::fs::File, ProcessError> {
    let dir = std::env::temp_dir().join("smtgps-runs");
    std::fs::create_dir_all(&dir).map_err(|e| ProcessError::io(dir.display(), e))?;
    let path = dir.join(format!("{run_name}.lock"));
    let file = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .read(true)
        .write(true)
        .open(&path)
        .map_err(|e| ProcessError::io(path.display(), e))?;
    match file.try_lock() {
        Ok(()) => {
            // Whoever holds it says so (for the refusal's message); errors here change nothing.
            let _ = file.set_len(0);
            let _ =
                std::io::Write::write_all(&mut &file, std::process::id().to_string().as_bytes());
            Ok(file)
        }
        Err(std::fs::TryLockError::WouldBlock) => {
            let holder = std::fs::read_to_string(&path).unwrap_or_default();
            Err(ProcessError::AlreadyRunning {
                run: run_name.to_string(),
                live: vec![format!("the supervisor with pid {}", holder.trim())],
            })
        }
        Err(std::fs::TryLockError::Error(e)) => Err(ProcessError::io(path.display(), e)),
    }
}

/// Cleans up dead nodes and waits (a while) for a live earlier run named `run_name` to exit;
/// refuses to start if it does not.
pub(crate) fn wait_for_earlier_runs(run_name: &str, config: &Config) -> Result<(), ProcessError> {
    let report = cleanup_dead_nodes()?;
    if report.cleaned > 0 {
        eprintln!(
            "smtgps: cleaned up {} dead node(s) left by an earlier run",
            report.cleaned
        );
    }
    // Workers of a killed earlier run of this name exit within a heartbeat period of noticing
    // that their supervisor is gone: give them a moment before refusing.
    let patience = Instant::now() + Duration::from_millis(20 * config.pipeline().heartbeat_ms);
    interrupted("cleaning up after earlier runs")?;
    loop {
        match refuse_live_run(run_name) {
            Ok(()) => break,
            Err(e) if Instant::now() >= patience => return Err(e),
            Err(_) => {
                interrupted("waiting for an earlier run of this name to exit")?;
                std::thread::sleep(Duration::from_millis(50));
                cleanup_dead_nodes()?;
            }
        }
    }
    Ok(())
}

/// Refuses to start a run whose name a live run already uses.
fn refuse_live_run(run: &str) -> Result<(), ProcessError> {
    match smtgps_process::jobs::live_runs().remove(run) {
        None => Ok(()),
        Some(procs) => Err(ProcessError::AlreadyRunning {
            run: run.to_string(),
            live: procs
                .into_iter()
                .map(|p| format!("smtgps/{run}/{}", p.name))
                .collect(),
        }),
    }
}

/// Creates the supervisor's node, every channel's services and the [`Supervisor`] around them
/// (no worker yet). A failure is reported as a live run of this name, as a service left
/// half-created or as a Ctrl-C where it was one.
pub(crate) fn open_supervisor(
    config: &Config,
    shape: Shape,
    layout: &MlpLayout,
    spawn: Spawn,
) -> Result<Supervisor, ProcessError> {
    let run_name = spawn.run.clone();
    match create_supervisor(config, shape, layout, spawn) {
        Ok(s) => Ok(s),
        // iceoryx2 reports a service still in creation after its creation timeout as
        // `HangsInCreation`. A live process of this run may be creating it (a second start of the
        // same run): refuse as for any live run. Otherwise its creator was killed mid-way (the
        // next start of the name would fail the same way): name it and the remedy, at once.
        Err(ProcessError::Wire(e @ WireError::ServiceHalfCreated { .. })) => {
            refuse_live_run(&run_name)?;
            Err(e.into())
        }
        // A signal cuts short iceoryx2's waits: report the Ctrl-C, not the cut-short call.
        Err(e) => {
            interrupted("creating the run's services")?;
            Err(e)
        }
    }
}

fn create_supervisor(
    config: &Config,
    shape: Shape,
    layout: &MlpLayout,
    spawn: Spawn,
) -> Result<Supervisor, ProcessError> {
    let epoch = spawn.epoch;
    let node = WireNode::new(&spawn.run, Role::Supervisor)?;
    let ex = Expect::shape(shape).with_run_epoch(epoch);
    // Every channel's services exist before any worker starts (the workers only open them).
    let linearisation = node.inbox::<slice::PolicyLinearisation>(ex)?;
    let sup = Supervisor {
        tasks: node.publisher::<TaskAssignment>(epoch)?,
        requests: node.publisher::<RolloutRequest>(epoch)?,
        control: node.publisher::<Control>(epoch)?,
        trajectories: node.inbox::<slice::Trajectory>(ex)?,
        heartbeats: node.subscriber::<Heartbeat>(Some(epoch))?,
        controllers: node.inbox::<slice::Controller>(ex)?,
        dynamics: node.inbox::<slice::Dynamics>(ex)?,
        policies: node.inbox::<slice::Policy>(ex.with_vector_len(policy_len(layout)))?,
        fishers: node.inbox::<slice::Fisher>(ex)?,
        workers: Workers(Vec::new()),
        batch: None,
        latest_controller: None,
        local_benchmark: Default::default(),
        sampled: Default::default(),
        latest_dynamics: None,
        latest_policy: None,
        timings: Timings::default(),
        rejected: 0,
        current_task: None,
        tty: std::io::stderr().is_terminal(),
        spawn,
        restarts: Vec::new(),
        last_progress: String::new(),
        status_written: None,
        status_failed: false,
        env: make_env(config)?,
        config: config.clone(),
        fingerprint: config.fingerprint(),
        linearisation,
        node,
        waitset: smtgps_wire::waitset()?,
    };
    Ok(sup)
}

/// Creates the run directory `dir`, removes compute reports of an earlier run from it and writes
/// the run's own `config.toml` (`config_text`); returns the directory, canonical.
pub(crate) fn prepare_run_dir(
    dir: &Path,
    config_text: &str,
    archive: bool,
) -> Result<PathBuf, ProcessError> {
    std::fs::create_dir_all(dir).map_err(|e| ProcessError::io(dir.display(), e))?;
    let abs_dir = std::fs::canonicalize(dir).map_err(|e| ProcessError::io(dir.display(), e))?;
    if archive {
        archive_earlier_run(dir)?;
    }
    // The workers read the run's own copy (which holds a --seed override).
    std::fs::write(dir.join("config.toml"), config_text)
        .map_err(|e| ProcessError::io(dir.join("config.toml").display(), e))?;
    Ok(abs_dir)
}

/// Where a resumed run continues: the results rows of the tasks before its last checkpoint and
/// (the checkpoint, the last task it was trained on), or no rows and None when no task has both
/// yet (the run then starts from the beginning). The checkpoint must load with this config's
/// network and hold this config's `[policy]` settings; the results must cover those tasks. An
/// all-at-once method goes on after its last whole iteration instead ([`iteration_point`]).
pub(crate) fn resume_point(
    dir: &Path,
    config: &Config,
    layout: &smtgps_shared::policy::MlpLayout,
) -> Result<(Vec<smtgps_outputs::results::TaskResult>, Option<Resume>), ProcessError> {
    if smtgps_shared::method::choice::serving(config).all_at_once {
        return iteration_point(dir, config, layout, "--resume");
    }
    let tasks = config.run().task_order.len();
    // A task's checkpoint is written when its S-step ends, its results row when its report is
    // out (after the next task's local loop): the run resumes after the last task with both.
    // Each file is written durably (complete or absent), so what is there is whole.
    let reported = results_rows(dir)?;
    let Some(n) = (1..=tasks.min(reported))
        .rev()
        .find(|n| dir.join(format!("learner-after-task{n}.bin")).is_file())
    else {
        eprintln!(
            "smtgps: resuming {}: no task has both its checkpoint (learner-after-taskN.bin) and its results row yet, so the run starts from the beginning (the earlier files move to previous-N/)",
            dir.display()
        );
        return Ok((Vec::new(), None));
    };
    let (rows, checkpoint) = resume_at(dir, config, layout, n, "--resume")?;
    eprintln!(
        "smtgps: resuming {} after task {n} of {tasks} from {}",
        dir.display(),
        checkpoint.display()
    );
    Ok((rows, Some(Resume::AfterTask(checkpoint, n as u32 - 1))))
}

/// Where a run that lost a worker continues: after the last task its `results.csv` holds (its
/// checkpoint `learner-after-taskN.bin` is written before the row), or from the start when it
/// holds none; an all-at-once method after its last whole iteration ([`iteration_point`]).
pub(crate) fn recovery_point(
    dir: &Path,
    config: &Config,
    layout: &smtgps_shared::policy::MlpLayout,
) -> Result<(Vec<smtgps_outputs::results::TaskResult>, Option<Resume>), ProcessError> {
    if smtgps_shared::method::choice::serving(config).all_at_once {
        return iteration_point(dir, config, layout, "restart");
    }
    let n = results_rows(dir)?;
    if n == 0 {
        return Ok((Vec::new(), None));
    }
    let (rows, checkpoint) = resume_at(dir, config, layout, n, "restart")?;
    Ok((rows, Some(Resume::AfterTask(checkpoint, n as u32 - 1))))
}

/// Where a run of an all-at-once method (MDGPS) goes on: after the last iteration n whose rows
/// `mdgps.csv` holds whole and whose three state files (`shared::method::mdgps::state`) are
/// there and read back under this config; or from the start when there is none. The last
/// iteration is always made again, so that the run's final rows come from its own evaluation.
fn iteration_point(
    dir: &Path,
    config: &Config,
    layout: &smtgps_shared::policy::MlpLayout,
    what: &str,
) -> Result<(Vec<smtgps_outputs::results::TaskResult>, Option<Resume>), ProcessError> {
    use smtgps_shared::method::mdgps::state;
    let (units, iterations) = (
        config.run().task_order.len(),
        config.mdgps_options().iterations,
    );
    let csv = dir.join("mdgps.csv");
    let whole = match std::fs::read_to_string(&csv) {
        Ok(text) => smtgps_outputs::mdgps_log::completed_iterations(&text, units)
            .map_err(|e| ProcessError::Usage(format!("{what}: {}: {e}", csv.display())))?,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => 0,
        Err(e) => return Err(ProcessError::io(csv.display(), e)),
    };
    let Some(n) = state::latest_kept(dir, whole.min(iterations.saturating_sub(1))) else {
        eprintln!(
            "smtgps: {what} of {}: no iteration has its row in mdgps.csv and its states (ilqr-, fitter- and learner-after-iterationN.bin) yet, so the run starts from the beginning (the earlier files move to previous-N/)",
            dir.display()
        );
        return Ok((Vec::new(), None));
    };
    let shape = smtgps_process::shape_of(make_env(config)?.as_ref());
    state::check_states(dir, config, shape, layout.sizes(), n)
        .map_err(|e| ProcessError::Usage(format!("{what}: {e}")))?;
    eprintln!(
        "smtgps: {what} of {}: going on after {n} of {iterations} iterations",
        dir.display()
    );
    Ok((Vec::new(), Some(Resume::AfterIteration(n as u32))))
}

/// How many task rows the run's `results.csv` holds (0 when there is none yet).
fn results_rows(dir: &Path) -> Result<usize, ProcessError> {
    let csv = dir.join("results.csv");
    match std::fs::read_to_string(&csv) {
        Ok(text) => Ok(smtgps_outputs::results::parse_results_csv(&text)
            .map_err(|e| ProcessError::Usage(format!("{}: {e}", csv.display())))?
            .len()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(0),
        Err(e) => Err(ProcessError::io(csv.display(), e)),
    }
}

/// The results rows of tasks 1..=n and the checkpoint after task n, checked: the checkpoint loads
/// with this config's network and holds its `[policy]` settings, the rows cover those tasks.
fn resume_at(
    dir: &Path,
    config: &Config,
    layout: &smtgps_shared::policy::MlpLayout,
    n: usize,
    what: &str,
) -> Result<(Vec<smtgps_outputs::results::TaskResult>, PathBuf), ProcessError> {
    let checkpoint = dir.join(format!("learner-after-task{n}.bin"));
    let refuse = |why: String| {
        ProcessError::Usage(format!(
            "{what}: checkpoint {}: {why}",
            checkpoint.display()
        ))
    };
    smtgps_shared::policy::PolicyLearner::load_for(&checkpoint, layout.sizes(), config.policy())
        .map_err(|e| refuse(e.to_string()))?;
    let csv = dir.join("results.csv");
    let text = std::fs::read_to_string(&csv).map_err(|e| ProcessError::io(csv.display(), e))?;
    let mut rows = smtgps_outputs::results::parse_results_csv(&text)
        .map_err(|e| ProcessError::Usage(format!("{what}: {}: {e}", csv.display())))?;
    rows.retain(|r| r.task < n);
    if rows.len() != n || rows.iter().enumerate().any(|(i, r)| r.task != i) {
        return Err(ProcessError::Usage(format!(
            "{what}: {} does not hold the results of tasks 1..{n} that the checkpoint follows",
            csv.display()
        )));
    }
    Ok((rows, checkpoint))
}

/// Whether `name` is a file a run writes into its directory.
fn is_run_file(name: &str) -> bool {
    use smtgps_shared::method::mdgps::state::Keeper;
    matches!(
        name,
        "config.toml" | "results.md" | "results.csv" | "mdgps.csv" | "timings.md" | "status.json"
    ) || (name.starts_with("learner-after-task") && name.ends_with(".bin"))
        || Keeper::ALL.iter().any(|k| k.owns(name))
        || ((name.starts_with("compute-") || name.starts_with("steps-")) && name.ends_with(".txt"))
        || (name.starts_with("task-steps-") && name.ends_with(".tsv"))
}

/// Moves an earlier run's files out of `dir` into `dir/previous-N` (the first free N), so that
/// a new run starts from a clean directory and nothing of the earlier one is lost or mixed in.
fn archive_earlier_run(dir: &Path) -> Result<(), ProcessError> {
    let files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| ProcessError::io(dir.display(), e))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.is_file()
                && p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(is_run_file)
        })
        .collect();
    if files.is_empty() {
        return Ok(());
    }
    let archive = (1..)
        .map(|n| dir.join(format!("previous-{n}")))
        .find(|p| !p.exists())
        .expect("some previous-N is free");
    std::fs::create_dir(&archive).map_err(|e| ProcessError::io(archive.display(), e))?;
    for f in &files {
        let to = archive.join(f.file_name().unwrap_or_default());
        std::fs::rename(f, &to).map_err(|e| ProcessError::io(f.display(), e))?;
    }
    eprintln!(
        "smtgps: {} held an earlier run; its files are now in {}",
        dir.display(),
        archive.display()
    );
    Ok(())
}

/// Marks `results.md` of a run that stopped before its end (creating it if no task finished).
pub(crate) fn mark_stopped(dir: &Path, why: &ProcessError) {
    let path = dir.join("results.md");
    let mut text = std::fs::read_to_string(&path)
        .unwrap_or_else(|_| "# smtgps run results\n\nNo task finished.\n".to_string());
    text.push_str(&format!(
        "\n**The run stopped before its end: {why}.** The rows above are the tasks it finished.\n"
    ));
    let _ = std::fs::write(&path, text);
}
