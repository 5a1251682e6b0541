//! The command line, Ctrl-C, heartbeats and waits of every worker process.

use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use iceoryx2::prelude::{
    CallbackProgression, FileDescriptor, FileDescriptorBased, SynchronousMultiplexing, WaitSet, ipc,
};
use smtgps_shared::config::Config;
use smtgps_shared::shape::Shape;
use smtgps_sim::env::Environment;
use smtgps_wire::{
    Heartbeat, Phase, ProcessState, Publisher, Role, WireError, WireNode, WireNodeBuilder,
};

use crate::error::ProcessError;

/// The command line every worker takes: the same config file as the supervisor (the config
/// never crosses the wire), the run name, the run epoch and the instance.
#[derive(Debug, Clone, clap::Parser)]
pub struct WorkerArgs {
    /// The experiment's config file.
    #[arg(long)]
    pub config: PathBuf,
    /// The run name (scopes the services: smtgps/<run>/<channel>).
    #[arg(long)]
    pub run: String,
    /// The run epoch chosen by the supervisor; messages of other epochs are rejected.
    #[arg(long)]
    pub epoch: u64,
    /// The instance of the role (sampler index).
    #[arg(long, default_value_t = 0)]
    pub instance: u32,
    /// The run directory, for checkpoints (the ewc-learner writes its state there).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// The ewc-learner: continue from this checkpoint (a resumed run).
    #[arg(long)]
    pub resume_from: Option<PathBuf>,
    /// The ewc-learner: the last task the checkpoint was trained on (0-based).
    #[arg(long)]
    pub resume_task: Option<u32>,
    /// A resumed run of an all-at-once method (MDGPS): the iterations done. The ilqr, the
    /// dynamics-fitter and the ewc-learner read their state after them from `--out`.
    #[arg(long)]
    pub resume_iteration: Option<u32>,
}

impl WorkerArgs {
    /// A resumed run of an all-at-once method: the run directory its state is read from and
    /// the iterations done (`--resume-iteration` with `--out`; Err for the first without the
    /// second).
    pub fn resumed_iterations(&self) -> Result<Option<(&Path, usize)>, ProcessError> {
        match (&self.out, self.resume_iteration) {
            (Some(dir), Some(done)) => Ok(Some((dir, done as usize))),
            (None, Some(_)) => Err(ProcessError::Usage(
                "--resume-iteration needs --out, the run directory that holds the states".into(),
            )),
            (_, None) => Ok(None),
        }
    }
}

/// The worker's node in its run: role `role`, instance `args.instance`, opening the services the
/// supervisor created (never creating them) and leaving dead nodes to the supervisor.
pub fn worker_node(args: &WorkerArgs, role: Role) -> Result<WireNode, ProcessError> {
    Ok(WireNodeBuilder::new(&args.run, role)
        .instance(args.instance)
        .cleanup_dead_nodes(false)
        .open_only(true)
        .mirrored(ParentWatch::new().remote)
        .create()?)
}

/// Loads the config file.
pub fn load_config(path: &Path) -> Result<Config, ProcessError> {
    let config = Config::load(path)?;
    smtgps_shared::parallel::set_threads(config.pipeline().threads);
    Ok(config)
}

/// (T, dX, dU) of an environment.
pub fn shape_of(env: &dyn Environment) -> Shape {
    let d = env.dims();
    Shape::new(d.horizon, d.dx, d.du)
}

/// Notices when the supervisor is gone — killed with `kill -9` or crashed — so that a worker
/// never outlives its run. A spawned worker watches its parent; a sampler a user attached
/// (`smtgps sampler --run`, [`ParentWatch::ATTACHED_ENV`] set) watches the supervisor's pid.
///
/// A sampler that joined from another host or domain ([`ParentWatch::ATTACHED_ENV`] =
/// `remote`) has no supervisor pid it could watch: it stops at the run's shutdown message or at
/// Ctrl-C.
#[derive(Debug, Clone, Copy)]
pub struct ParentWatch {
    pid: u32,
    attached: bool,
    remote: bool,
}

impl ParentWatch {
    /// The environment variable the supervisor sets to its pid for the workers it spawns.
    pub const ENV: &'static str = "SMTGPS_SUPERVISOR_PID";
    /// Set (to 1) for a worker that is not the supervisor's child: it attached to a live run;
    /// `remote` when it joined over a tunnel.
    pub const ATTACHED_ENV: &'static str = "SMTGPS_ATTACHED";

    /// Watches the supervisor named by [`ParentWatch::ENV`] (so a supervisor that dies before
    /// this process gets here is still noticed), else the current parent.
    pub fn new() -> Self {
        let pid = std::env::var(Self::ENV)
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(std::os::unix::process::parent_id);
        let attached = std::env::var_os(Self::ATTACHED_ENV);
        ParentWatch {
            pid,
            attached: attached.as_ref().is_some_and(|v| v == "1"),
            remote: attached.is_some_and(|v| v == "remote"),
        }
    }

    /// Whether this worker was started by a user (`smtgps sampler --run`), here or from
    /// another host, rather than spawned by the supervisor.
    pub fn attached(&self) -> bool {
        self.attached || self.remote
    }

    /// True once the supervisor is gone: a spawned worker's parent is no longer the supervisor
    /// (it died and this process was re-parented); an attached worker's supervisor pid is gone.
    pub fn gone(&self) -> bool {
        if self.remote {
            false
        } else if self.attached {
            !process_alive(self.pid)
        } else {
            std::os::unix::process::parent_id() != self.pid
        }
    }

    /// Whether a worker's loop ends now: Ctrl-C ([`is_shutdown`]), or the supervisor gone
    /// (said on stderr under the worker's name `who`).
    pub fn should_stop(&self, who: &str) -> bool {
        if is_shutdown() {
            return true;
        }
        if self.gone() {
            eprintln!("{who}: the supervisor is gone; exiting");
            return true;
        }
        false
    }
}

impl Default for ParentWatch {
    fn default() -> Self {
        Self::new()
    }
}

/// Whether a process with id `pid` exists (the null signal probes it and touches nothing).
pub fn process_alive(pid: u32) -> bool {
    let Ok(pid) = i32::try_from(pid) else {
        return false;
    };
    if pid <= 0 {
        return false;
    }
    // SAFETY: kill with signal 0 sends nothing; it only checks that the process exists and may
    // be signalled. It reads no memory of ours.
    let r = unsafe { libc::kill(pid, 0) };
    r == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
}

/// The number of the signal that asked for the shutdown (0: none yet).
static SHUTDOWN: std::sync::OnceLock<std::sync::Arc<std::sync::atomic::AtomicUsize>> =
    std::sync::OnceLock::new();

fn shutdown_flag() -> &'static std::sync::Arc<std::sync::atomic::AtomicUsize> {
    SHUTDOWN.get_or_init(Default::default)
}

/// Silences iceoryx2's warnings (e.g. "no config file was loaded": the defaults are what a run
/// uses) unless `IOX2_LOG_LEVEL` asks for them.
pub fn quiet_iceoryx() {
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
}

/// Installs handlers of Ctrl-C (SIGINT), SIGTERM and SIGHUP that record the signal for
/// [`is_shutdown`] and [`shutdown_signal`] (the process then stops at its next check).
pub fn install_ctrlc() -> Result<(), ProcessError> {
    use signal_hook::consts::signal::{SIGHUP, SIGINT, SIGTERM};
    quiet_iceoryx();
    for signal in [SIGINT, SIGTERM, SIGHUP] {
        signal_hook::flag::register_usize(signal, shutdown_flag().clone(), signal as usize)
            .map_err(|e| ProcessError::Ctrlc(e.to_string()))?;
    }
    Ok(())
}

/// Whether Ctrl-C (or SIGTERM, SIGHUP) came.
pub fn is_shutdown() -> bool {
    shutdown_signal().is_some()
}

/// The error of a Ctrl-C noticed while `doing` (start-up steps check it between steps).
pub fn interrupted(doing: &str) -> Result<(), crate::ProcessError> {
    if is_shutdown() {
        Err(crate::ProcessError::Interrupted(Some(doing.to_string())))
    } else {
        Ok(())
    }
}

/// The signal that asked for the shutdown, if one did: a command that stops for it exits with
/// 128 + its number, as shells expect (130 after Ctrl-C, 143 after SIGTERM).
pub fn shutdown_signal() -> Option<i32> {
    match shutdown_flag().load(Ordering::SeqCst) {
        0 => None,
        s => i32::try_from(s).ok(),
    }
}

/// A process's heartbeat publisher: [`Heartbeats::tick`] sends one when the period is up.
#[derive(Debug)]
pub struct Heartbeats {
    publisher: Publisher<Heartbeat>,
    role: Role,
    instance: u32,
    period: Duration,
    seq: u64,
    last: Option<Instant>,
    /// The stage every heartbeat names while Busy on it.
    stage: Option<(Phase, u32, u32)>,
}

impl Heartbeats {
    /// A heartbeat publisher of `node` every `period`.
    pub fn new(node: &WireNode, epoch: u64, period: Duration) -> Result<Self, WireError> {
        Ok(Heartbeats {
            publisher: node.publisher::<Heartbeat>(epoch)?,
            role: node.role(),
            instance: node.instance(),
            period,
            seq: 0,
            last: None,
            stage: None,
        })
    }

    /// A worker's heartbeats every `period`, the first (Idle) sent at once.
    pub fn start(node: &WireNode, epoch: u64, period: Duration) -> Result<Self, WireError> {
        let mut hb = Self::new(node, epoch, period)?;
        hb.send(ProcessState::Idle)?;
        Ok(hb)
    }

    /// Sends a heartbeat now.
    pub fn send(&mut self, state: ProcessState) -> Result<(), WireError> {
        self.seq += 1;
        self.last = Some(Instant::now());
        let (phase, task, iteration) = self.stage.unwrap_or((Phase::Idle, 0, 0));
        self.publisher.send(Heartbeat {
            pid: std::process::id(),
            role: self.role as u32,
            instance: self.instance,
            state: state as u32,
            seq: self.seq,
            busy_phase: phase as u32,
            busy_task: task,
            busy_iteration: iteration,
            place: smtgps_wire::domain::place(),
            ..Default::default()
        })?;
        Ok(())
    }

    /// Sends a heartbeat if the period is up.
    pub fn tick(&mut self, state: ProcessState) -> Result<(), WireError> {
        match self.last {
            Some(t) if t.elapsed() < self.period => Ok(()),
            _ => self.send(state),
        }
    }

    /// The stage (phase, task, iteration) the heartbeats name from now on (None: none); a
    /// supervisor reads it from a Busy heartbeat as "this stage's inputs are all here".
    pub fn set_stage(&mut self, stage: Option<(Phase, u32, u32)>) {
        self.stage = stage;
    }

    /// Time until the next heartbeat is due.
    pub fn until_next(&self) -> Duration {
        match self.last {
            Some(t) => self.period.saturating_sub(t.elapsed()),
            None => Duration::ZERO,
        }
    }
}

/// A borrowed file descriptor a [`WaitSet`](iceoryx2::waitset::WaitSet) can watch.
struct Fd<'a>(&'a FileDescriptor);

impl core::fmt::Debug for Fd<'_> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str("Fd")
    }
}

impl FileDescriptorBased for Fd<'_> {
    fn file_descriptor(&self) -> &FileDescriptor {
        self.0
    }
}

impl SynchronousMultiplexing for Fd<'_> {}

/// Blocks until any of `sources` (subscribers) has a wake-up or `timeout` passes, on the
/// caller's iceoryx2 WaitSet `ws` (made once by [`smtgps_wire::waitset`], signal handling
/// disabled): no sleep, no spin. The sources are attached for this wait only, so the caller
/// may hold them in the same struct as the WaitSet. The caller then drains every source's
/// wake-ups *first* and receives everything after, so a message that arrives in between leaves
/// a fresh wake-up for the next wait.
pub fn wait_any(
    ws: &WaitSet<ipc::Service>,
    sources: &[&dyn FileDescriptorBased],
    timeout: Duration,
) -> Result<(), ProcessError> {
    let err = |what: &str, e: &dyn core::fmt::Debug| ProcessError::Wait(format!("{what}: {e:?}"));
    let fds: Vec<Fd<'_>> = sources.iter().map(|s| Fd(s.file_descriptor())).collect();
    let mut guards = Vec::with_capacity(fds.len());
    for fd in &fds {
        guards.push(
            ws.attach_notification(fd)
                .map_err(|e| err("waitset attach", &e))?,
        );
    }
    ws.wait_and_process_once_with_timeout(|_| CallbackProgression::Stop, timeout)
        .map_err(|e| err("waitset wait", &e))?;
    drop(guards);
    Ok(())
}

/// Time a worker spends computing (rollouts, fits, LQR steps, training), written to
/// `<run dir>/compute-<role>-<instance>.txt` (nanoseconds) when it exits, so the supervisor can
/// tell compute from waiting and messaging.
#[derive(Debug, Clone, Copy, Default)]
pub struct ComputeClock {
    /// Accumulated compute time.
    pub total: Duration,
}

impl ComputeClock {
    /// Runs `f`, adding its wall time.
    pub fn measure<T>(&mut self, f: impl FnOnce() -> T) -> T {
        let t = Instant::now();
        let r = f();
        self.total += t.elapsed();
        r
    }

    /// [`Self::write`], and the environment steps this process took in one phase
    /// ([`write_steps`]).
    pub fn write_with_steps(&self, args: &WorkerArgs, role: Role, phase: &str) {
        self.write(args, role);
        write_steps(args, role, &[(phase, smtgps_sim::counter::steps_taken())]);
    }

    /// Writes the total into the run directory (if the worker has one); errors are reported,
    /// not fatal.
    pub fn write(&self, args: &WorkerArgs, role: Role) {
        if let Some(dir) = &args.out {
            let path = dir.join(format!("compute-{}-{}.txt", role.name(), args.instance));
            if let Err(e) = std::fs::write(&path, self.total.as_nanos().to_string()) {
                eprintln!("{}: {}: {e}", role.name(), path.display());
            }
        }
    }
}

/// Writes `line` and a newline to stderr in one write, so that the lines of the run's
/// processes, which share the terminal or pipe, never break into each other (`eprintln!`
/// writes the text and the newline apart, and another process's line can land between them).
pub fn say(line: &str) {
    use std::io::Write as _;
    let _ = std::io::stderr().write_all(format!("{line}\n").as_bytes());
}

/// The phase of the samplers' rollouts of the local controllers: the C-step's samples, their
/// noiseless checks (`[ilqr] noiseless_success`) and D_m.
pub const PHASE_LOCAL: &str = "local-controller-rollouts";
/// The phase of the rollouts of the global policy that only report results (the samplers'
/// evaluations and the supervisor's hold test).
pub const PHASE_EVALUATION: &str = "evaluation";
/// The phase of the ilqr's own rollouts: the global search and the step selection.
pub const PHASE_OPTIMIZER: &str = "search-and-step-selection";
/// The phase of the learner's own rollouts: relabelling.
pub const PHASE_RELABEL: &str = "relabelling";
/// In a task's ledger: the ilqr's search before the local loop (the cross-entropy method or
/// the learned-model teacher).
pub const PHASE_SEARCH: &str = "search";
/// In a task's ledger: the ilqr's step selection (best-eta's evaluation rollouts).
pub const PHASE_STEP_SELECTION: &str = "step-selection";

/// Appends `steps` environment steps of `phase` spent on stage `(task, iteration)` to this
/// worker's ledger `<run dir>/task-steps-<role>-<instance>.tsv` (one
/// `task<TAB>iteration<TAB>phase<TAB>steps` line), so the supervisor can write each task's
/// counts into its results row. Call it once the work is done and before publishing its
/// result. A stage redone after a restart appends its line again, and the reader keeps one
/// per (task, iteration, phase). Nothing is written for 0 steps; errors are reported, not
/// fatal.
pub fn append_task_steps(
    args: &WorkerArgs,
    role: Role,
    (task, iteration): (u32, u32),
    phase: &str,
    steps: u64,
) {
    use std::io::Write as _;
    let Some(dir) = &args.out else { return };
    if steps == 0 {
        return;
    }
    let path = dir.join(format!("task-steps-{}-{}.tsv", role.name(), args.instance));
    let line = format!("{task}\t{iteration}\t{phase}\t{steps}\n");
    let written = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&path)
        .and_then(|mut f| f.write_all(line.as_bytes()));
    if let Err(e) = written {
        eprintln!("{}: {}: {e}", role.name(), path.display());
    }
}

/// Writes the environment steps this worker took, by phase, to
/// `<run dir>/steps-<role>-<instance>.txt` (one `phase<TAB>count` line each) when it exits, so
/// the supervisor can report what the run cost in trials (docs/design.md §4). Errors are
/// reported, not fatal.
pub fn write_steps(args: &WorkerArgs, role: Role, phases: &[(&str, u64)]) {
    if let Some(dir) = &args.out {
        let path = dir.join(format!("steps-{}-{}.txt", role.name(), args.instance));
        let text: String = phases.iter().map(|(p, n)| format!("{p}\t{n}\n")).collect();
        if let Err(e) = std::fs::write(&path, text) {
            eprintln!("{}: {}: {e}", role.name(), path.display());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn this_process_is_alive_and_a_reaped_child_is_not() {
        assert!(process_alive(std::process::id()));
        let mut child = std::process::Command::new("true").spawn().unwrap();
        let pid = child.id();
        child.wait().unwrap();
        assert!(!process_alive(pid));
        assert!(!process_alive(0));
        assert!(!process_alive(u32::MAX));
    }

    #[test]
    fn resume_iteration_needs_the_run_directory() {
        use clap::Parser as _;
        let args = |extra: &[&str]| {
            let base = ["w", "--config", "c.toml", "--run", "r", "--epoch", "1"];
            WorkerArgs::try_parse_from(base.iter().chain(extra)).unwrap()
        };
        assert!(args(&[]).resumed_iterations().unwrap().is_none());
        let a = args(&["--out", "runs/r", "--resume-iteration", "3"]);
        assert_eq!(
            a.resumed_iterations().unwrap(),
            Some((Path::new("runs/r"), 3))
        );
        let e = args(&["--resume-iteration", "3"])
            .resumed_iterations()
            .unwrap_err();
        assert!(e.to_string().contains("--out"), "{e}");
    }
}
