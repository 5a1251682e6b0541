//! The supervisor of `smtgps run`: spawns the worker processes, drives the config's method
//! (`shared::method::interface::Method`: SMT-GPS, Policy1 or MDGPS) over iceoryx2 channels
//! through its one driver ([`drive`]), and writes the run directory. The protocol below is
//! SMT-GPS's; MDGPS's requests go through the same steps (docs/design.md §2).
//!
//! # Protocol
//!
//! 1. Clean up dead nodes, create every service (the workers only open them, so a worker
//!    stopped at any moment cannot leave one half-created), spawn `smtgps-dynamics-fitter`,
//!    `smtgps-ilqr`, `smtgps-ewc-learner` and `[pipeline] samplers` × `smtgps-sampler` from the
//!    directory of this executable (`--config --run --epoch --instance`), and wait for each
//!    one's first heartbeat. Ctrl-C at any step stops the start-up: the workers spawned so far
//!    get `control Shutdown`, and the services are dropped once they have exited.
//! 2. For each task m in `run.task_order`: publish `task` (ilqr answers with the initial
//!    controller, iteration 0). Per iteration k: split samples 0..N among the live samplers
//!    (`rollout-request`); read each trajectory's costs and final state in place; decide success
//!    as `solve_condition` does. Not yet successful: `control SetPhase(LocalOptimisation, m, k)`
//!    → the fitter publishes `dynamics (m, k)` → ilqr publishes `controller (m, k+1)`.
//! 3. Successful at k: request `collect_samples` more rollouts of the same controller (samples
//!    N.. of (m, k)); wait for task m − 1's policy if its S-step is still under way; then
//!    `control SetPhase(PolicyTraining, m, k)` → the learner, once it holds all of D_m, trains
//!    on the successful ones; its heartbeats name the stage (Busy on (PolicyTraining, m, k))
//!    while it does, then it publishes `policy` and `fisher` (m). That Busy heartbeat lets the
//!    run go on (steps 4 and 2): the S-step of task m runs beside task m − 1's evaluation and
//!    task m + 1's local loop, neither of which uses the policy being trained.
//! 4. Evaluate task m − 1's policy on every task up to m − 1 (after step 3 of task m, or once
//!    task m's loop ends unsolved; the last task's own policy at once after its step 3):
//!    noiselessly (task m − 1, iteration 0, sample j = the task evaluated, flags EVALUATION |
//!    NOISELESS, controller Global), then with its own noise, `noisy_evaluations` = R rollouts
//!    per task (iteration 1, samples j·R .. (j + 1)·R, flags EVALUATION); the samplers hold
//!    the newest two policies, so task m's coming out meanwhile changes nothing. Its results
//!    rows follow.
//! 5. `control Shutdown`; every worker exits.
//!
//! Nothing is assumed delivered (docs/design.md §9): rollouts not answered in `request_timeout_ms` are
//! requested again (from other samplers first; at once when their sampler died); a stage whose
//! result does not come in `stage_timeout_ms` gets its go-ahead, its task assignment and its
//! samples re-sent; every consumer ignores duplicates and re-publishes stored results.

pub mod attach;
mod drive;
pub mod plan;
mod pool;
mod pump;
mod serve;
mod startup;
pub mod status;
pub mod task_add;
#[cfg(feature = "remote")]
pub mod tunnel;

use std::path::PathBuf;
use std::time::{Duration, Instant};

use iceoryx2::prelude::{WaitSet, ipc};

use smtgps_process::{ProcessError, StageId, shape_of};
use smtgps_shared::config::Config;
use smtgps_shared::method::experiment::make_env;
use smtgps_shared::shape::Shape;
use smtgps_sim::env::Environment;
use smtgps_wire::policy::policy_layout;
use smtgps_wire::{
    Control, Heartbeat, Publisher, RolloutRequest, RunName, SliceSubscriber, Subscriber,
    TaskAssignment, WireNode, new_run_epoch, slice,
};

use drive::drive;
use plan::Batch;
use pool::{Spawn, Workers};
pub use pool::{WORKERS, worker_dir};
use smtgps_outputs::files::{read_compute, read_steps};
use smtgps_outputs::hold;
use smtgps_outputs::results::{self, TaskResult, Timings};
use smtgps_outputs::steps;
use smtgps_process::worker::interrupted;

/// What `smtgps run` was asked.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// The config file.
    pub config: PathBuf,
    /// Overrides `run.name`.
    pub run: Option<String>,
    /// Overrides `pipeline.samplers`.
    pub samplers: Option<usize>,
    /// The run directory (default `runs/<run name>`).
    pub out: Option<PathBuf>,
    /// Overrides `run.seed` (the run directory's `config.toml` holds the override).
    pub seed: Option<u64>,
    /// `--set section.key=value` overrides, applied after the file (and before `seed`).
    pub set: Vec<smtgps_shared::config::Override>,
    /// The directory of the worker binaries (default: this executable's).
    pub bin_dir: Option<PathBuf>,
    /// Continue the run in the run directory from its last checkpoint
    /// (`learner-after-taskN.bin`) and the results of the tasks before it.
    pub resume: bool,
}

/// What a finished run produced.
#[derive(Debug, Clone)]
pub struct RunSummary {
    /// The run directory.
    pub dir: PathBuf,
    /// One row per task.
    pub rows: Vec<TaskResult>,
    /// Stage timings.
    pub timings: Timings,
    /// The hold test after the last task (empty without `[pipeline] hold_starts`).
    pub holds: Vec<hold::Hold>,
}

/// The run in progress: the workers, the run's ports and what has come in so far. Its fields
/// are private to the crate root, which every module of the crate descends from: the
/// `impl Supervisor` blocks of [`pool`], [`pump`] and [`startup`] and the functions of
/// [`algorithm`] use them directly.
struct Supervisor {
    /// First, so that it drops first: on any early return, whatever still runs is killed before
    /// the services below are dropped.
    workers: Workers,
    config: Config,
    /// `config.fingerprint()`, stamped on every task assignment and rollout request.
    fingerprint: u64,
    env: Box<dyn Environment>,
    tasks: Publisher<TaskAssignment>,
    requests: Publisher<RolloutRequest>,
    control: Publisher<Control>,
    trajectories: SliceSubscriber<slice::Trajectory>,
    heartbeats: Subscriber<Heartbeat>,
    controllers: SliceSubscriber<slice::Controller>,
    dynamics: SliceSubscriber<slice::Dynamics>,
    policies: SliceSubscriber<slice::Policy>,
    fishers: SliceSubscriber<slice::Fisher>,
    batch: Option<Batch>,
    latest_controller: Option<(StageId, u32, Instant)>,
    /// Per task, the mean benchmark cost of its latest local iteration's samples (where the
    /// environment has one): the local row's `benchmark_cost` (a task's row is written after
    /// the next task's loop has begun, so each keeps its own).
    local_benchmark: std::collections::BTreeMap<u32, f64>,
    /// The samplers' environment steps seen so far, per task and phase (`steps`).
    sampled: steps::SampledSteps,
    latest_dynamics: Option<(StageId, u32, Instant)>,
    latest_policy: Option<(StageId, u32, Instant)>,
    timings: Timings,
    rejected: u64,
    current_task: Option<TaskAssignment>,
    tty: bool,
    spawn: Spawn,
    /// Restarts so far, per sampler instance.
    restarts: Vec<(u32, usize)>,
    /// The last progress line, for the live status.
    last_progress: String,
    /// When `status.json` was last written (None: not yet).
    status_written: Option<Instant>,
    /// Whether writing it failed once (reported once).
    status_failed: bool,
    /// Held so that the channel's services exist for the whole run.
    #[allow(dead_code)]
    linearisation: SliceSubscriber<slice::PolicyLinearisation>,
    /// The supervisor's node (its ports above keep it alive too).
    #[allow(dead_code)]
    node: WireNode,
    /// The one WaitSet its pump waits on, made once for the run.
    waitset: WaitSet<ipc::Service>,
}

impl Supervisor {
    fn pipeline(&self) -> &smtgps_shared::config::PipelineConfig {
        self.config.pipeline()
    }

    /// Messages rejected so far by the supervisor's subscribers.
    fn rejected_total(&self) -> u64 {
        self.rejected
            + self.trajectories.rejected()
            + self.heartbeats.rejected()
            + self.controllers.rejected()
            + self.dynamics.rejected()
            + self.policies.rejected()
            + self.fishers.rejected()
    }
}

///
/// Nothing in the run directory is touched before the run's services are created: a start
/// refused (a live run of this name, a service left half-created by a killed run) or
/// interrupted by Ctrl-C loses no data. After that, whatever ends the run — Ctrl-C while the
/// workers start or later, a failure — shuts every spawned worker down before the services are
/// dropped.
/// Recovery after a lost worker: every worker restarts on a new epoch (the old one's messages
/// are then rejected) and the run resumes after the last task its results hold (an
/// all-at-once method: after its last whole iteration, from the workers' states), as
/// `smtgps run --resume` would; the current task (or iteration) is redone, with the same seeds. Returns the
/// new supervisor and the results already done; the old one's rejections add to `rejected`.
fn restart(
    mut sup: Supervisor,
    lost: &str,
    dir: &std::path::Path,
    shape: Shape,
    layout: &smtgps_shared::policy::MlpLayout,
    rejected: &mut u64,
) -> Result<(Supervisor, Vec<TaskResult>), ProcessError> {
    let n = sup.timings.recoveries + 1;
    let max = sup.config.pipeline().max_restarts;
    eprintln!("\nsmtgps: {lost}; restarting every worker (restart {n} of {max})");
    let took = sup.shutdown(true);
    sup.timings.shutdown += took;
    *rejected += sup.rejected_total();
    let _ = std::fs::remove_dir_all(attach::claims_dir(&sup.spawn.run, sup.spawn.epoch));
    // With the tasks added while it ran (`smtgps task add`).
    let config = sup.config.clone();
    let (rows, resume) = startup::recovery_point(dir, &config, layout)?;
    match &resume {
        Some(pool::Resume::AfterTask(file, task)) => eprintln!(
            "smtgps: resuming after task {} from {}",
            task + 1,
            file.display()
        ),
        Some(pool::Resume::AfterIteration(n)) => {
            eprintln!("smtgps: resuming after {n} iterations from the workers' states")
        }
        None if smtgps_shared::method::choice::serving(&config).all_at_once => {
            eprintln!("smtgps: starting again from the first iteration")
        }
        None => eprintln!("smtgps: starting again from the first task"),
    }
    std::thread::sleep(Duration::from_millis(config.pipeline().restart_backoff_ms));
    interrupted("restarting the workers")?;
    let spawn = Spawn {
        epoch: new_run_epoch(),
        resume,
        ..sup.spawn.clone()
    };
    let mut timings = std::mem::take(&mut sup.timings);
    timings.recoveries = n;
    let mut next = startup::open_supervisor(&config, shape, layout, spawn)?;
    next.timings = timings;
    Ok((next, rows))
}

/// The hold test of the last checkpoint's policy (`[pipeline] hold_starts`), appended to
/// `results.md`; none without starts or a checkpoint.
fn hold_tests(config: &Config, dir: &std::path::Path) -> Result<Vec<hold::Hold>, ProcessError> {
    match hold::last_checkpoint(dir, config.run().task_order.len()) {
        Some(checkpoint) if !config.pipeline().hold_starts.is_empty() => {
            let holds = hold::hold_test(config, &checkpoint)?;
            results::append(dir, "results.md", &hold::hold_md(&holds))?;
            Ok(holds)
        }
        _ => Ok(Vec::new()),
    }
}

/// The sampler processes of a run of `config` under `opts`, once the options are checked
/// (`--samplers` in range; no `--resume` of a method that cannot go on where it stopped).
fn checked_samplers(opts: &RunOptions, config: &Config) -> Result<usize, ProcessError> {
    let n = opts.samplers.unwrap_or(config.pipeline().samplers);
    if n == 0 || n > smtgps_wire::MAX_SAMPLERS {
        return Err(ProcessError::Usage(format!(
            "--samplers {n}: must be in 1..={}",
            smtgps_wire::MAX_SAMPLERS
        )));
    }
    if opts.resume && !smtgps_shared::method::choice::serving(config).resumes {
        return Err(ProcessError::Usage(format!(
            "--resume: a run of {} ([policy] mode = \"{}\") cannot be resumed; start it again",
            config.policy().mode.label(),
            config.policy().mode.name()
        )));
    }
    Ok(n)
}

/// Runs the main job (see the module docs) and writes the run directory.
pub fn run(opts: &RunOptions) -> Result<RunSummary, ProcessError> {
    let start = Instant::now();
    smtgps_process::quiet_iceoryx();
    let startup::ConfigFile {
        path: config_path,
        text: config_text,
        config,
    } = startup::read_config(opts)?;
    let run_name = opts
        .run
        .clone()
        .unwrap_or_else(|| config.run().name.clone());
    RunName::new(&run_name)?;
    let n_samplers = checked_samplers(opts, &config)?;
    let resumes = smtgps_shared::method::choice::serving(&config).resumes;
    let bin_dir = worker_dir(opts.bin_dir.as_deref())?;
    let dir = opts
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("runs").join(&run_name));

    let shape: Shape = shape_of(make_env(&config)?.as_ref());
    let layout = policy_layout(&config, shape)?;
    let _lock = startup::lock_run(&run_name)?;
    startup::wait_for_earlier_runs(&run_name, &config)?;
    let epoch = new_run_epoch();
    interrupted("creating the run's services")?;
    let spawn = Spawn {
        bin_dir,
        config: config_path,
        run: run_name.clone(),
        epoch,
        // Set once the run directory exists (below).
        out: PathBuf::new(),
        resume: None,
    };
    let mut sup = startup::open_supervisor(&config, shape, &layout, spawn)?;
    interrupted("creating the run's services")?;

    let done = if opts.resume {
        let (rows, resume) = startup::resume_point(&dir, &config, &layout)?;
        sup.spawn.resume = resume;
        rows
    } else {
        Vec::new()
    };
    // A fresh run, or a resumed one with nothing to continue from, starts in a clean directory.
    let archive = !opts.resume || sup.spawn.resume.is_none();
    let abs_dir = startup::prepare_run_dir(&dir, &config_text, archive)?;
    sup.spawn.config = abs_dir.join("config.toml");
    sup.spawn.out = abs_dir;

    let mut done = done;
    let mut rejected = 0;
    let result = loop {
        let result = sup.start_workers(n_samplers).and_then(|()| {
            if sup.timings.recoveries == 0 {
                sup.timings.startup = start.elapsed();
            }
            drive(&mut sup, &dir, done.clone())
        });
        let max = config.pipeline().max_restarts;
        let Err(ProcessError::WorkerLost(lost)) = &result else {
            break result;
        };
        if !resumes {
            let why = format!(
                "{lost}; a run of {} ([policy] mode = \"{}\") does not recover a lost worker: start it again",
                config.policy().mode.label(),
                config.policy().mode.name()
            );
            break Err(ProcessError::WorkerLost(why));
        }
        if sup.timings.recoveries >= max {
            let why = format!(
                "{lost} (past [pipeline] max_restarts = {max}); continue the run with `smtgps run {} --resume`",
                dir.join("config.toml").display()
            );
            break Err(ProcessError::WorkerLost(why));
        }
        let (next, rows) = restart(sup, lost, &dir, shape, &layout, &mut rejected)?;
        sup = next;
        done = rows;
    };
    sup.timings.total = start.elapsed();
    let took = sup.shutdown(false);
    sup.timings.shutdown += took;
    let _ = std::fs::remove_dir_all(attach::claims_dir(&run_name, sup.spawn.epoch));
    let state = match &result {
        Ok(_) => "finished".to_string(),
        Err(e) => format!("failed: {e}"),
    };
    let _ = status::write_status(&sup.spawn.out, &sup.status(&state, Instant::now()));
    if let Err(e) = &result {
        startup::mark_stopped(&dir, e);
    }
    sup.timings.rejected = rejected + sup.rejected_total();
    let rows = result?;
    sup.timings.compute = read_compute(&dir);
    sup.timings.steps = read_steps(&dir);
    let own = smtgps_sim::counter::steps_taken();
    let holds = hold_tests(&sup.config, &dir)?;
    sup.timings.steps.push((
        "supervisor".into(),
        smtgps_process::PHASE_EVALUATION.into(),
        smtgps_sim::counter::steps_taken() - own,
    ));
    results::write(
        &dir,
        "timings.md",
        &(results::timings_md(&sup.timings, n_samplers) + &results::steps_md(&rows)),
    )?;
    Ok(RunSummary {
        dir,
        rows,
        timings: sup.timings.clone(),
        holds,
    })
}
