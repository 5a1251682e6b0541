//! The supervisor of `smtgps run`: spawns the worker processes, drives Algorithm 2 over
//! iceoryx2 channels, and writes the run directory.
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
//!    N.. of (m, k)), then `control SetPhase(PolicyTraining, m, k)` → the learner trains on the
//!    successful ones and publishes `policy` and `fisher` (m).
//! 4. Evaluate the global policy on every task so far: noiselessly (task m, iteration 0,
//!    sample j = the task evaluated, flags EVALUATION | NOISELESS, controller Global), then with
//!    its own noise, `noisy_evaluations` = R rollouts per task (iteration 1, samples j·R ..
//!    (j + 1)·R, flags EVALUATION).
//! 5. `control Shutdown`; every worker exits.
//!
//! Nothing is assumed delivered (docs/design.md §9): rollouts not answered in `request_timeout_ms` are
//! requested again (from other samplers first; at once when their sampler died); a stage whose
//! result does not come in `stage_timeout_ms` gets its go-ahead, its task assignment and its
//! samples re-sent; every consumer ignores duplicates and re-publishes stored results.

pub mod plan;
pub mod results;

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use smtgps_process::policy_wire::{policy_layout, policy_len};
use smtgps_process::{ProcessError, StageId, is_shutdown, shape_of, wait_any};
use smtgps_shared::config::Config;
use smtgps_shared::experiment::make_env;
use smtgps_shared::shape::Shape;
use smtgps_shared::wire::{
    Channel, Control, ControlCommand, ControllerKind, Expect, FLAG_EVALUATION, FLAG_NOISELESS,
    Heartbeat, Phase, ProcessState, Publisher, Received, Role, RolloutRequest, RunName,
    SliceSubscriber, Status, Subscriber, TaskAssignment, WireError, WireNode, cleanup_dead_nodes,
    new_run_epoch,
};
use smtgps_sim::env::Environment;

use plan::{Batch, Outcome};
use results::{Evaluation, NoisyEvaluation, TaskResult, Timings};

/// The worker binaries, by role.
pub const WORKERS: [(&str, Role); 4] = [
    ("smtgps-dynamics-fitter", Role::DynamicsFitter),
    ("smtgps-ilqr", Role::Ilqr),
    ("smtgps-ewc-learner", Role::EwcLearner),
    ("smtgps-sampler", Role::Sampler),
];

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
    /// The directory of the worker binaries (default: this executable's).
    pub bin_dir: Option<PathBuf>,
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
}

/// The worker binaries' directory, checked: every binary must be there.
pub fn worker_dir(explicit: Option<&Path>) -> Result<PathBuf, ProcessError> {
    let dir = match explicit {
        Some(d) => d.to_path_buf(),
        None => std::env::current_exe()
            .map_err(|e| ProcessError::io("the smtgps executable", e))?
            .parent()
            .map(Path::to_path_buf)
            .ok_or_else(|| {
                ProcessError::Protocol("the smtgps executable has no directory".into())
            })?,
    };
    let missing: Vec<String> = WORKERS
        .iter()
        .map(|(b, _)| dir.join(format!("{b}{}", std::env::consts::EXE_SUFFIX)))
        .filter(|p| !p.is_file())
        .map(|p| p.display().to_string())
        .collect();
    if !missing.is_empty() {
        return Err(ProcessError::Protocol(format!(
            "worker binaries missing: {}; they are built next to smtgps by `cargo build --release --workspace`",
            missing.join(", ")
        )));
    }
    Ok(dir)
}

struct Worker {
    name: String,
    role: Role,
    instance: u32,
    child: Child,
    spawned: Instant,
    last_beat: Option<Instant>,
    /// The [`ProcessState`] of its latest heartbeat.
    state: u32,
    alive: bool,
}

/// The spawned workers; dropping it kills whatever still runs.
struct Workers(Vec<Worker>);

impl Drop for Workers {
    fn drop(&mut self) {
        for w in &mut self.0 {
            if matches!(w.child.try_wait(), Ok(None)) {
                let _ = w.child.kill();
                let _ = w.child.wait();
            }
        }
    }
}

/// How the workers are started (kept for restarts).
struct Spawn {
    bin_dir: PathBuf,
    config: PathBuf,
    run: String,
    epoch: u64,
    out: PathBuf,
}

/// Restarts of one sampler instance before its death stops the run (if no other is left).
const MAX_RESTARTS: usize = 3;

fn spawn(s: &Spawn, bin: &str, instance: u32) -> Result<Child, ProcessError> {
    let path = s
        .bin_dir
        .join(format!("{bin}{}", std::env::consts::EXE_SUFFIX));
    let (config, run, epoch) = (&s.config, s.run.as_str(), s.epoch);
    Command::new(&path)
        .arg("--config")
        .arg(config)
        .arg("--out")
        .arg(&s.out)
        .args([
            "--run",
            run,
            "--epoch",
            &epoch.to_string(),
            "--instance",
            &instance.to_string(),
        ])
        .env(
            smtgps_process::ParentWatch::ENV,
            std::process::id().to_string(),
        )
        .stdin(Stdio::null())
        .spawn()
        .map_err(|e| ProcessError::io(path.display(), e))
}

fn rejection(e: WireError, rejected: &mut u64) -> Result<(), ProcessError> {
    if e.is_rejection() {
        *rejected += 1;
        eprintln!("smtgps: rejected a message: {e}");
        Ok(())
    } else {
        Err(e.into())
    }
}

struct Supervisor {
    /// First, so that it drops first: on any early return, whatever still runs is killed before
    /// the services below are dropped.
    workers: Workers,
    config: Config,
    env: Box<dyn Environment>,
    epoch: u64,
    tasks: Publisher<TaskAssignment>,
    requests: Publisher<RolloutRequest>,
    control: Publisher<Control>,
    trajectories: SliceSubscriber,
    heartbeats: Subscriber<Heartbeat>,
    controllers: SliceSubscriber,
    dynamics: SliceSubscriber,
    policies: SliceSubscriber,
    fishers: SliceSubscriber,
    batch: Option<Batch>,
    latest_controller: Option<(StageId, u32, Instant)>,
    latest_dynamics: Option<(StageId, u32, Instant)>,
    latest_policy: Option<(StageId, u32, Instant)>,
    timings: Timings,
    rejected: u64,
    current_task: Option<TaskAssignment>,
    tty: bool,
    spawn: Spawn,
    /// Restarts so far, per sampler instance.
    restarts: Vec<(u32, usize)>,
    /// Held so that the channel's services exist for the whole run.
    #[allow(dead_code)]
    linearisation: SliceSubscriber,
    /// The supervisor's node (its ports above keep it alive too).
    #[allow(dead_code)]
    node: WireNode,
}

impl Supervisor {
    fn pipeline(&self) -> &smtgps_shared::config::PipelineConfig {
        self.config.pipeline()
    }

    fn live_samplers(&self) -> Vec<u32> {
        self.workers
            .0
            .iter()
            .filter(|w| w.role == Role::Sampler && w.alive && w.last_beat.is_some())
            .map(|w| w.instance)
            .collect()
    }

    /// Tops the current batch up to the window.
    fn top_up(&mut self, now: Instant) -> Result<(), ProcessError> {
        let samplers = self.live_samplers();
        if let Some(b) = &mut self.batch {
            let reqs = b.top_up(&samplers, plan::window(), now);
            self.send_requests(&reqs)?;
        }
        Ok(())
    }

    fn send_requests(&self, reqs: &[RolloutRequest]) -> Result<(), ProcessError> {
        for r in reqs {
            self.requests.send(*r)?;
        }
        Ok(())
    }

    fn send_control(&self, phase: Phase, task: u32, iteration: u32) -> Result<(), ProcessError> {
        self.control.send(Control {
            command: ControlCommand::SetPhase as u32,
            phase: phase as u32,
            task,
            iteration,
            ..Default::default()
        })?;
        Ok(())
    }

    fn outcome(&self, m: &Received) -> Result<Outcome, ProcessError> {
        let tr = m.trajectory()?;
        let s = tr.shape;
        let xf = &tr.xs[(s.t - 1) * s.dx..s.t * s.dx];
        Ok(Outcome {
            cost: tr.costs.iter().sum(),
            goal_error: self.env.goal_error(xf),
            success: self.env.is_success(xf),
            held: self.config.ilqr().succeeds(self.env.as_ref(), tr.xs, s.dx),
            failed: m.header().status != Status::Ok as u32,
            benchmark: self.env.benchmark_cost(tr.xs, tr.us),
        })
    }

    /// Waits (bounded) for anything, takes in every message, checks the workers and re-requests
    /// overdue rollouts of the current batch.
    fn pump(&mut self, timeout: Duration) -> Result<(), ProcessError> {
        let timeout = timeout.min(Duration::from_millis(self.pipeline().heartbeat_ms));
        wait_any(
            &[
                &self.trajectories,
                &self.heartbeats,
                &self.controllers,
                &self.dynamics,
                &self.policies,
                &self.fishers,
            ],
            timeout,
        )?;
        for d in [
            &self.trajectories,
            &self.controllers,
            &self.dynamics,
            &self.policies,
            &self.fishers,
        ] {
            d.drain_wakeups()?;
        }
        self.heartbeats.drain_wakeups()?;
        let now = Instant::now();
        loop {
            match self.trajectories.receive() {
                Ok(Some(m)) => {
                    let h = *m.header();
                    if self.batch.is_some() {
                        let o = self.outcome(&m)?;
                        if let Some(b) = &mut self.batch {
                            b.record(h.task, h.iteration, h.sample, h.flags, o);
                        }
                    }
                }
                Ok(None) => break,
                Err(e) => rejection(e, &mut self.rejected)?,
            }
        }
        loop {
            match self.heartbeats.receive() {
                Ok(Some(hb)) => {
                    if let Some(w) =
                        self.workers.0.iter_mut().find(|w| {
                            w.alive && w.role as u32 == hb.role && w.instance == hb.instance
                        })
                    {
                        w.last_beat = Some(now);
                        w.state = hb.state;
                    }
                }
                Ok(None) => break,
                Err(e) => rejection(e, &mut self.rejected)?,
            }
        }
        for (sub, slot) in [
            (&self.controllers, &mut self.latest_controller),
            (&self.dynamics, &mut self.latest_dynamics),
            (&self.policies, &mut self.latest_policy),
        ] {
            loop {
                match sub.receive() {
                    Ok(Some(m)) => {
                        let h = m.header();
                        *slot = Some(((h.task, h.iteration), h.status, now));
                    }
                    Ok(None) => break,
                    Err(e) => rejection(e, &mut self.rejected)?,
                }
            }
        }
        loop {
            match self.fishers.receive() {
                Ok(Some(_)) => {}
                Ok(None) => break,
                Err(e) => rejection(e, &mut self.rejected)?,
            }
        }
        self.check_workers(now)?;
        if is_shutdown() {
            return Err(ProcessError::Protocol("interrupted (Ctrl-C)".into()));
        }
        let samplers = self.live_samplers();
        let timeout = Duration::from_millis(self.pipeline().request_timeout_ms);
        if let Some(b) = &mut self.batch {
            let again = b.rerequests(&samplers, timeout, now);
            if !again.is_empty() {
                self.timings.rerequests += again
                    .iter()
                    .map(|r| (r.sample_end - r.sample_begin) as usize)
                    .sum::<usize>();
                if let Some(t) = self.current_task {
                    self.tasks.send(t)?;
                }
                self.send_requests(&again)?;
            }
        }
        self.top_up(now)
    }

    fn check_workers(&mut self, now: Instant) -> Result<(), ProcessError> {
        let hb_timeout = Duration::from_millis(self.pipeline().heartbeat_timeout_ms);
        let startup = Duration::from_millis(self.pipeline().startup_timeout_ms);
        let mut dead = Vec::new();
        for w in self.workers.0.iter_mut().filter(|w| w.alive) {
            let why = match w.child.try_wait() {
                Ok(Some(status)) => Some(format!("exited ({status})")),
                Ok(None) => match w.last_beat {
                    Some(t) if now.duration_since(t) > hb_timeout => Some(format!(
                        "sent no heartbeat for {} ms",
                        now.duration_since(t).as_millis()
                    )),
                    None if now.duration_since(w.spawned) > startup => Some(format!(
                        "sent no first heartbeat within {} ms (pipeline.startup_timeout_ms)",
                        startup.as_millis()
                    )),
                    _ => None,
                },
                Err(e) => Some(format!("cannot be waited for: {e}")),
            };
            if let Some(why) = why {
                w.alive = false;
                let _ = w.child.kill();
                let _ = w.child.wait();
                dead.push((w.role, w.instance, format!("{} {why}", w.name)));
            }
        }
        for (role, instance, msg) in dead {
            let done = self
                .restarts
                .iter()
                .find(|(i, _)| *i == instance)
                .map_or(0, |(_, n)| *n);
            if role == Role::Sampler && done < MAX_RESTARTS {
                // Its node is dead now: clean it up so the new one can take its name.
                cleanup_dead_nodes()?;
                let child = spawn(&self.spawn, "smtgps-sampler", instance)?;
                let name = format!("smtgps-sampler {instance} (pid {})", child.id());
                eprintln!(
                    "\nsmtgps: {msg}; restarted as {name} (restart {} of {MAX_RESTARTS}); its rollouts go to the other samplers meanwhile",
                    done + 1
                );
                self.restarts.retain(|(i, _)| *i != instance);
                self.restarts.push((instance, done + 1));
                self.timings.restarts += 1;
                self.workers.0.push(Worker {
                    name,
                    role,
                    instance,
                    child,
                    spawned: now,
                    last_beat: None,
                    state: ProcessState::Starting as u32,
                    alive: true,
                });
            } else if role == Role::Sampler && !self.live_samplers().is_empty() {
                eprintln!("\nsmtgps: {msg}; its rollouts go to the other samplers");
            } else {
                return Err(ProcessError::Protocol(format!("{msg}; the run stops")));
            }
        }
        Ok(())
    }

    fn progress(&self, line: &str, end: bool) {
        if self.tty {
            eprint!("\r\x1b[K{line}{}", if end { "\n" } else { "" });
        } else {
            eprintln!("{line}");
        }
    }

    /// Requests a batch and waits until every result is in.
    fn run_batch(&mut self, mut batch: Batch) -> Result<Batch, ProcessError> {
        batch.started = Instant::now();
        self.batch = Some(batch);
        self.top_up(Instant::now())?;
        loop {
            if self.batch.as_ref().is_some_and(Batch::is_complete) {
                break;
            }
            let t = Duration::from_millis(self.pipeline().request_timeout_ms);
            self.pump(t)?;
        }
        self.batch
            .take()
            .ok_or_else(|| ProcessError::Protocol("the batch vanished".into()))
    }

    /// Sends a go-ahead and waits for `done` (Some(Ok) / Some(Err)). The stage timeout runs
    /// only while none of the `responsible` workers reports itself busy; when it passes, the
    /// task, the go-ahead and every sample of `inputs` (a window at a time) are sent again.
    fn run_stage(
        &mut self,
        phase: Phase,
        id: StageId,
        inputs: Batch,
        responsible: &[Role],
        done: impl Fn(&Self) -> Option<Result<(), ProcessError>>,
    ) -> Result<(), ProcessError> {
        self.send_control(phase, id.0, id.1)?;
        self.batch = Some(inputs);
        let timeout = Duration::from_millis(self.pipeline().stage_timeout_ms);
        let mut idle_since = Instant::now();
        let result = loop {
            if let Some(r) = done(self) {
                break r;
            }
            let busy = self
                .workers
                .0
                .iter()
                .any(|w| responsible.contains(&w.role) && w.state == ProcessState::Busy as u32);
            if busy {
                idle_since = Instant::now();
            } else if idle_since.elapsed() >= timeout {
                self.timings.resends += 1;
                if let Some(t) = self.current_task {
                    self.tasks.send(t)?;
                }
                if let Some(b) = &mut self.batch {
                    b.resend_all();
                }
                self.send_control(phase, id.0, id.1)?;
                idle_since = Instant::now();
            }
            if let Err(e) = self.pump(timeout.saturating_sub(idle_since.elapsed())) {
                break Err(e);
            }
        };
        self.batch = None;
        result
    }

    /// Spawns every worker and waits for each one's first heartbeat. Stops at Ctrl-C (the
    /// caller then shuts down whatever was spawned).
    fn start_workers(&mut self, n_samplers: usize) -> Result<(), ProcessError> {
        for (bin, role) in WORKERS {
            let count = if role == Role::Sampler { n_samplers } else { 1 };
            for i in 0..count as u32 {
                interrupted("starting the workers")?;
                let child = spawn(&self.spawn, bin, i)?;
                let name = if role == Role::Sampler {
                    format!("{bin} {i} (pid {})", child.id())
                } else {
                    format!("{bin} (pid {})", child.id())
                };
                self.workers.0.push(Worker {
                    name,
                    role,
                    instance: i,
                    child,
                    spawned: Instant::now(),
                    last_beat: None,
                    state: ProcessState::Starting as u32,
                    alive: true,
                });
            }
        }
        while self.workers.0.iter().any(|w| w.last_beat.is_none()) {
            interrupted("waiting for the workers' first heartbeats")?;
            self.pump(Duration::from_millis(50))?;
        }
        Ok(())
    }

    fn shutdown(&mut self) -> Duration {
        let start = Instant::now();
        let _ = self.control.send(Control {
            command: ControlCommand::Shutdown as u32,
            ..Default::default()
        });
        let deadline = start + Duration::from_secs(5);
        while Instant::now() < deadline {
            let running = self
                .workers
                .0
                .iter_mut()
                .map(|w| matches!(w.child.try_wait(), Ok(None)))
                .filter(|running| *running)
                .count();
            if running == 0 {
                break;
            }
            // A worker still starting up subscribes to `control` after the Shutdown was sent:
            // deliver it from the history.
            let _ = self.control.refresh();
            // Workers send a last heartbeat (Stopping) as they exit: wake on it.
            let _ = self.heartbeats.wait(Duration::from_millis(20));
            while let Ok(Some(_)) = self.heartbeats.receive() {}
        }
        for w in &mut self.workers.0 {
            if matches!(w.child.try_wait(), Ok(None)) {
                eprintln!("smtgps: {} did not exit on Shutdown; killed", w.name);
                let _ = w.child.kill();
                let _ = w.child.wait();
            }
        }
        start.elapsed()
    }
}

/// The error of a Ctrl-C noticed while `doing` (start-up steps check it between steps).
fn interrupted(doing: &str) -> Result<(), ProcessError> {
    if is_shutdown() {
        Err(ProcessError::Protocol(format!(
            "interrupted (Ctrl-C) while {doing}"
        )))
    } else {
        Ok(())
    }
}

/// Runs the main job (see the module docs) and writes the run directory.
///
/// Nothing in the run directory is touched before the run's services are created: a start
/// refused (a live run of this name, a service left half-created by a killed run) or
/// interrupted by Ctrl-C loses no data. After that, whatever ends the run — Ctrl-C while the
/// workers start or later, a failure — shuts every spawned worker down before the services are
/// dropped.
pub fn run(opts: &RunOptions) -> Result<RunSummary, ProcessError> {
    let start = Instant::now();
    smtgps_process::quiet_iceoryx();
    let config_path = std::fs::canonicalize(&opts.config)
        .map_err(|e| ProcessError::io(opts.config.display(), e))?;
    let mut config_text = std::fs::read_to_string(&config_path)
        .map_err(|e| ProcessError::io(opts.config.display(), e))?;
    if let Some(seed) = opts.seed {
        config_text =
            smtgps_shared::config::override_run_seed(&config_text, seed).ok_or_else(|| {
                ProcessError::Protocol(format!(
                    "--seed {seed}: {} has no `seed` key in [run] to override",
                    opts.config.display()
                ))
            })?;
    }
    let config = Config::parse(&config_text, &opts.config)?;
    let run_name = opts
        .run
        .clone()
        .unwrap_or_else(|| config.run().name.clone());
    RunName::new(&run_name)?;
    let n_samplers = opts.samplers.unwrap_or(config.pipeline().samplers);
    if n_samplers == 0 || n_samplers > smtgps_shared::wire::MAX_SAMPLERS {
        return Err(ProcessError::Protocol(format!(
            "--samplers {n_samplers}: must be in 1..={}",
            smtgps_shared::wire::MAX_SAMPLERS
        )));
    }
    let bin_dir = worker_dir(opts.bin_dir.as_deref())?;
    let dir = opts
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("runs").join(&run_name));

    let shape: Shape = shape_of(make_env(&config)?.as_ref());
    let layout = policy_layout(&config, shape)?;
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
        match refuse_live_run(&run_name) {
            Ok(()) => break,
            Err(e) if Instant::now() >= patience => return Err(e),
            Err(_) => {
                interrupted("waiting for an earlier run of this name to exit")?;
                std::thread::sleep(Duration::from_millis(50));
                cleanup_dead_nodes()?;
            }
        }
    }
    let epoch = new_run_epoch();
    interrupted("creating the run's services")?;
    let built = (|| -> Result<Supervisor, ProcessError> {
        let node = WireNode::new(&run_name, Role::Supervisor)?;
        let ex = Expect::shape(shape).with_run_epoch(epoch);
        // Every channel's services exist before any worker starts (the workers only open them).
        let linearisation = node.slice_subscriber(Channel::PolicyLinearisation, ex)?;
        let sup = Supervisor {
            tasks: node.publisher::<TaskAssignment>(epoch)?,
            requests: node.publisher::<RolloutRequest>(epoch)?,
            control: node.publisher::<Control>(epoch)?,
            trajectories: node.slice_subscriber(Channel::Trajectory, ex)?,
            heartbeats: node.subscriber::<Heartbeat>(Some(epoch))?,
            controllers: node.slice_subscriber(Channel::Controller, ex)?,
            dynamics: node.slice_subscriber(Channel::Dynamics, ex)?,
            policies: node
                .slice_subscriber(Channel::Policy, ex.with_vector_len(policy_len(&layout)))?,
            fishers: node.slice_subscriber(Channel::Fisher, ex)?,
            workers: Workers(Vec::new()),
            batch: None,
            latest_controller: None,
            latest_dynamics: None,
            latest_policy: None,
            timings: Timings::default(),
            rejected: 0,
            current_task: None,
            tty: std::io::stderr().is_terminal(),
            spawn: Spawn {
                bin_dir: bin_dir.clone(),
                config: config_path.clone(),
                run: run_name.clone(),
                epoch,
                // Set once the run directory exists (below).
                out: PathBuf::new(),
            },
            restarts: Vec::new(),
            env: make_env(&config)?,
            epoch,
            config: config.clone(),
            linearisation,
            node,
        };
        Ok(sup)
    })();
    let mut sup = match built {
        Ok(s) => s,
        // iceoryx2 reports a service still in creation after its creation timeout as
        // `HangsInCreation`. A live process of this run may be creating it (a second start of the
        // same run): refuse as for any live run. Otherwise its creator was killed mid-way (the
        // next start of the name would fail the same way): name it and the remedy, at once.
        Err(ProcessError::Wire(e @ WireError::ServiceHalfCreated { .. })) => {
            refuse_live_run(&run_name)?;
            return Err(e.into());
        }
        // A signal cuts short iceoryx2's waits: report the Ctrl-C, not the cut-short call.
        Err(e) => {
            interrupted("creating the run's services")?;
            return Err(e);
        }
    };
    interrupted("creating the run's services")?;

    std::fs::create_dir_all(&dir).map_err(|e| ProcessError::io(dir.display(), e))?;
    let abs_dir = std::fs::canonicalize(&dir).map_err(|e| ProcessError::io(dir.display(), e))?;
    // Compute reports of an earlier run in this directory would be counted as this one's.
    for (name, _) in read_compute(&dir) {
        let _ = std::fs::remove_file(dir.join(format!("compute-{name}.txt")));
    }
    // The workers read the run's own copy (which holds a --seed override).
    std::fs::write(dir.join("config.toml"), &config_text)
        .map_err(|e| ProcessError::io(dir.join("config.toml").display(), e))?;
    sup.spawn.config = abs_dir.join("config.toml");
    sup.spawn.out = abs_dir;

    let result = sup.start_workers(n_samplers).and_then(|()| {
        sup.timings.startup = start.elapsed();
        drive(&mut sup, &dir)
    });
    sup.timings.total = start.elapsed();
    sup.timings.shutdown = sup.shutdown();
    sup.timings.rejected = sup.rejected
        + sup.trajectories.rejected()
        + sup.heartbeats.rejected()
        + sup.controllers.rejected()
        + sup.dynamics.rejected()
        + sup.policies.rejected();
    let rows = result?;
    sup.timings.compute = read_compute(&dir);
    results::write(
        &dir,
        "timings.md",
        &results::timings_md(&sup.timings, n_samplers),
    )?;
    let _ = sup.epoch;
    Ok(RunSummary {
        dir,
        rows,
        timings: sup.timings.clone(),
    })
}

/// The compute times the workers wrote into the run directory, by file name.
fn read_compute(dir: &Path) -> Vec<(String, Duration)> {
    let mut out = Vec::new();
    let Ok(entries) = std::fs::read_dir(dir) else {
        return out;
    };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().to_string();
        if let Some(who) = name
            .strip_prefix("compute-")
            .and_then(|n| n.strip_suffix(".txt"))
            && let Ok(text) = std::fs::read_to_string(e.path())
            && let Ok(ns) = text.trim().parse::<u64>()
        {
            out.push((who.to_string(), Duration::from_nanos(ns)));
        }
    }
    out.sort();
    out
}

/// Refuses to start a run whose name a live run already uses.
fn refuse_live_run(run: &str) -> Result<(), ProcessError> {
    use iceoryx2::node::{NodeState, NodeView};
    use iceoryx2::prelude::*;
    let prefix = format!("smtgps/{run}/");
    let mut live = Vec::new();
    let _ = Node::<ipc::Service>::list(iceoryx2::config::Config::global_config(), |state| {
        if let NodeState::Alive(view) = &state
            && let Some(d) = view.details()
            && d.name().as_str().starts_with(&prefix)
        {
            live.push(d.name().as_str().to_string());
        }
        CallbackProgression::Continue
    });
    if live.is_empty() {
        Ok(())
    } else {
        Err(ProcessError::Protocol(format!(
            "run '{run}' is already running on this host (live nodes: {}); stop it or choose another run name (--run)",
            live.join(", ")
        )))
    }
}

/// The global policy trained after task `policy_task` on each of `tasks` (their conditions):
/// one noiseless rollout each (iteration 0, sample j = the task evaluated) and
/// `noisy_evaluations` with the policy's own noise (iteration 1, samples j·R .. (j+1)·R).
fn evaluate(
    sup: &mut Supervisor,
    policy_task: u32,
    tasks: &[usize],
) -> Result<Vec<Evaluation>, ProcessError> {
    let now = Instant::now();
    let noiseless = Batch::new(
        policy_task,
        0,
        ControllerKind::Global,
        FLAG_EVALUATION | FLAG_NOISELESS,
        tasks.iter().enumerate().map(|(j, &c)| (j as u32, c as u32)),
        now,
    );
    let noiseless = sup.run_batch(noiseless)?;
    let r = sup.config.pipeline().noisy_evaluations as u32;
    let mut noisy = Vec::new();
    if r > 0 {
        let batch = Batch::new(
            policy_task,
            1,
            ControllerKind::Global,
            FLAG_EVALUATION,
            tasks
                .iter()
                .enumerate()
                .flat_map(|(j, &c)| (j as u32 * r..(j as u32 + 1) * r).map(move |s| (s, c as u32))),
            now,
        );
        noisy = sup.run_batch(batch)?.outcomes();
    }
    let mut global = Vec::new();
    for (j, c, o) in noiseless.outcomes() {
        let Some(o) = o else { continue };
        let mine: Vec<Outcome> = noisy
            .iter()
            .filter(|(s, _, _)| s / r.max(1) == j)
            .filter_map(|(_, _, o)| *o)
            .collect();
        global.push(Evaluation {
            task: j as usize,
            condition: c as usize,
            cost: o.cost,
            goal_error: o.goal_error,
            success: o.success && !o.failed,
            benchmark: o.benchmark,
            noisy: NoisyEvaluation::of(&mine),
        });
    }
    Ok(global)
}

fn drive(sup: &mut Supervisor, dir: &Path) -> Result<Vec<TaskResult>, ProcessError> {
    let order = sup.config.run().task_order.clone();
    let ilqr = sup.config.ilqr().clone();
    let n = ilqr.samples as u32;
    let collect = sup.config.pipeline().collect_samples as u32;
    let header = format!(
        "Environment {}, seed {}, mode {:?}, task order {:?} (condition indices), N = {}, collect_samples = {}, policy steps per task = {}.",
        sup.config.environment(),
        sup.config.run().seed,
        sup.config.policy().mode,
        order,
        n,
        collect,
        sup.config.policy().steps_per_task
    );
    let mut rows: Vec<TaskResult> = Vec::new();
    let mut have_policy = false;
    for (m, &condition) in order.iter().enumerate() {
        let task = m as u32;
        let assignment = TaskAssignment {
            task,
            condition: condition as u32,
            samples_per_iteration: n,
            max_iterations: ilqr.max_iterations as u32,
            run_seed: sup.config.run().seed,
            ..Default::default()
        };
        sup.current_task = Some(assignment);
        sup.tasks.send(assignment)?;
        let mut solved_at = None;
        let mut last = None;
        for k in 0..ilqr.max_iterations as u32 {
            let t0 = Instant::now();
            let batch = Batch::new(
                task,
                k,
                ControllerKind::Local,
                0,
                (0..n).map(|s| (s, condition as u32)),
                t0,
            );
            let batch = sup.run_batch(batch)?;
            sup.timings.sampling += t0.elapsed();
            let outcomes: Vec<Outcome> = batch.outcomes().into_iter().filter_map(|o| o.2).collect();
            if let Some(i) = outcomes.iter().position(|o| o.failed) {
                return Err(ProcessError::Protocol(format!(
                    "task {task}, iteration {k}: rollout {i} failed in the sampler (see its message above)"
                )));
            }
            let successes = outcomes.iter().filter(|o| o.held).count();
            let mean_cost = outcomes.iter().map(|o| o.cost).sum::<f64>() / n as f64;
            let mean_err = outcomes.iter().map(|o| o.goal_error).sum::<f64>() / n as f64;
            sup.progress(
                &format!(
                    "task {}/{} (condition {condition}) iteration {k}: mean cost {mean_cost:.3}, final goal error {mean_err:.4}, successes {successes}/{n}",
                    m + 1,
                    order.len()
                ),
                false,
            );
            last = Some((k, mean_cost, mean_err, successes));
            if ilqr.done(k as usize, successes, n as usize) {
                solved_at = Some(k);
                break;
            }
            if k as usize + 1 == ilqr.max_iterations {
                break;
            }
            // Fit and step: dynamics (m, k), then controller (m, k + 1).
            let t1 = Instant::now();
            let responsible = [Role::DynamicsFitter, Role::Ilqr];
            sup.run_stage(Phase::LocalOptimisation, (task, k), batch, &responsible, |s| {
                if let Some((id, st, _)) = s.latest_dynamics
                    && id == (task, k)
                    && st != Status::Ok as u32
                {
                    return Some(Err(ProcessError::Protocol(format!(
                        "the dynamics fit of task {task}, iteration {k} failed (see smtgps-dynamics-fitter's message)"
                    ))));
                }
                match s.latest_controller {
                    Some((id, st, _)) if id == (task, k + 1) => Some(if st == Status::Ok as u32 {
                        Ok(())
                    } else {
                        Err(ProcessError::Protocol(format!(
                            "the LQR step of task {task}, iteration {k} failed (see smtgps-ilqr's message)"
                        )))
                    }),
                    _ => None,
                }
            })?;
            let t_ctrl = sup
                .latest_controller
                .map(|c| c.2)
                .unwrap_or_else(Instant::now);
            let t_dyn = sup
                .latest_dynamics
                .filter(|d| d.0 == (task, k))
                .map(|d| d.2)
                .unwrap_or(t_ctrl);
            sup.timings.fitting += t_dyn.saturating_duration_since(t1);
            sup.timings.lqr += t_ctrl.saturating_duration_since(t_dyn);
        }
        let (iters, local_cost, local_err, local_succ) = last.unwrap_or((0, f64::NAN, f64::NAN, 0));
        let mut train_points = 0;
        if let Some(k) = solved_at {
            // D_m: the iteration's N samples and `collect` more of the same controller.
            let t0 = Instant::now();
            let all = Batch::new(
                task,
                k,
                ControllerKind::Local,
                0,
                (0..n + collect).map(|s| (s, condition as u32)),
                t0,
            )
            .settled();
            if collect > 0 {
                let extra = Batch::new(
                    task,
                    k,
                    ControllerKind::Local,
                    0,
                    (n..n + collect).map(|s| (s, condition as u32)),
                    t0,
                );
                let extra = sup.run_batch(extra)?;
                train_points = extra
                    .outcomes()
                    .iter()
                    .filter(|o| o.2.is_some_and(|o| o.held))
                    .count();
            }
            train_points += local_succ;
            sup.timings.collect += t0.elapsed();
            let t1 = Instant::now();
            sup.progress(
                &format!(
                    "task {}/{}: local controller solved at iteration {k}; training the global policy on {train_points} samples",
                    m + 1,
                    order.len()
                ),
                false,
            );
            sup.run_stage(Phase::PolicyTraining, (task, k), all, &[Role::EwcLearner], |s| {
                match s.latest_policy {
                    Some(((t, _), st, _)) if t == task => Some(if st == Status::Ok as u32 {
                        Ok(())
                    } else {
                        Err(ProcessError::Protocol(format!(
                            "training the global policy on task {task} failed (see smtgps-ewc-learner's message)"
                        )))
                    }),
                    _ => None,
                }
            })?;
            sup.timings.training += t1.elapsed();
            have_policy = true;
        } else {
            sup.progress(
                &format!(
                    "task {}/{}: the local controller did not succeed in {} iterations; the policy is not trained on it",
                    m + 1,
                    order.len(),
                    ilqr.max_iterations
                ),
                false,
            );
        }
        let mut global = Vec::new();
        let policy_task = sup.latest_policy.map(|p| (p.0).0);
        if have_policy && let Some(pt) = policy_task {
            let t0 = Instant::now();
            global = evaluate(sup, pt, &order[..=m])?;
            sup.timings.evaluation += t0.elapsed();
        }
        let ok = global.iter().filter(|e| e.success).count();
        sup.progress(
            &format!(
                "task {}/{} (condition {condition}): local {} after {} iteration(s), mean cost {local_cost:.3}; global policy succeeds on {ok}/{} tasks so far",
                m + 1,
                order.len(),
                if solved_at.is_some() { "solved" } else { "NOT solved" },
                iters + 1,
                m + 1
            ),
            true,
        );
        rows.push(TaskResult {
            task: m,
            condition,
            iterations: iters as usize + 1,
            solved: solved_at.is_some(),
            local_cost,
            local_goal_error: local_err,
            local_successes: local_succ,
            samples: n as usize,
            train_points: train_points * sup.env.dims().horizon,
            global,
        });
        results::write(dir, "results.csv", &results::results_csv(&rows))?;
        results::write(dir, "results.md", &results::results_md(&rows, &header))?;
    }
    Ok(rows)
}
