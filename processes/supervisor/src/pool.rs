//! The worker pool: the worker binaries and their directory, the spawned processes and how
//! they are started, and the [`Supervisor`] methods that start them, watch their heartbeats
//! and exits (restarting a dead sampler up to `[pipeline] max_restarts` times), list the live samplers
//! and shut every worker down at the end.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use smtgps_process::ProcessError;
use smtgps_wire::{
    Control, ControlCommand, NodeLiveness, Phase, ProcessState, Role, cleanup_dead_nodes,
};

use crate::Supervisor;
use smtgps_process::worker::interrupted;

/// The worker binaries, by role.
pub const WORKERS: [(&str, Role); 4] = [
    ("smtgps-dynamics-fitter", Role::DynamicsFitter),
    ("smtgps-ilqr", Role::Ilqr),
    ("smtgps-ewc-learner", Role::EwcLearner),
    ("smtgps-sampler", Role::Sampler),
];

/// The worker binaries' directory, checked: every binary must be there.
pub fn worker_dir(explicit: Option<&Path>) -> Result<PathBuf, ProcessError> {
    let dir = match explicit {
        Some(d) => d.to_path_buf(),
        None => std::env::current_exe()
            .map_err(|e| ProcessError::io("the smtgps executable", e))?
            .parent()
            .map(Path::to_path_buf)
            .ok_or_else(|| {
                ProcessError::Internal("the smtgps executable has no directory".into())
            })?,
    };
    let missing: Vec<String> = WORKERS
        .iter()
        .map(|(b, _)| dir.join(format!("{b}{}", std::env::consts::EXE_SUFFIX)))
        .filter(|p| !p.is_file())
        .map(|p| p.display().to_string())
        .collect();
    if !missing.is_empty() {
        return Err(ProcessError::MissingBinaries(missing));
    }
    Ok(dir)
}

pub(crate) struct Worker {
    pub(crate) name: String,
    pub(crate) role: Role,
    pub(crate) instance: u32,
    /// The spawned process; None for a sampler a user attached (`smtgps sampler --run`).
    pub(crate) child: Option<Child>,
    pub(crate) pid: u32,
    pub(crate) spawned: Instant,
    pub(crate) last_beat: Option<Instant>,
    /// The [`ProcessState`] of its latest heartbeat.
    pub(crate) state: Option<ProcessState>,
    /// The stage its latest heartbeat says it is busy on.
    pub(crate) busy_on: Option<(Phase, u32, u32)>,
    /// Where its heartbeats come from ([`smtgps_wire::domain::place`]): another host or domain
    /// than the supervisor's for a sampler that joined over a tunnel.
    pub(crate) place: u32,
    /// The trajectories of it the supervisor received (samplers).
    pub(crate) rollouts: u64,
    pub(crate) alive: bool,
}

/// The spawned workers; dropping it kills whatever still runs.
pub(crate) struct Workers(pub(crate) Vec<Worker>);

impl Drop for Workers {
    fn drop(&mut self) {
        for w in &mut self.0 {
            w.kill();
        }
    }
}

impl Worker {
    /// A spawned worker.
    pub(crate) fn spawned(name: String, role: Role, instance: u32, child: Child) -> Self {
        Worker {
            name,
            role,
            instance,
            pid: child.id(),
            child: Some(child),
            spawned: Instant::now(),
            last_beat: None,
            state: Some(ProcessState::Starting),
            busy_on: None,
            place: smtgps_wire::domain::place(),
            rollouts: 0,
            alive: true,
        }
    }

    /// A sampler a user started by hand, known from its first heartbeat, sent from `place`.
    pub(crate) fn attached(instance: u32, pid: u32, place: u32, now: Instant) -> Self {
        let remote = place != smtgps_wire::domain::place();
        Worker {
            name: format!(
                "smtgps-sampler {instance} (pid {pid}, {})",
                if remote { "remote" } else { "attached" }
            ),
            role: Role::Sampler,
            instance,
            child: None,
            pid,
            spawned: now,
            last_beat: Some(now),
            state: Some(ProcessState::Idle),
            busy_on: None,
            place,
            rollouts: 0,
            alive: true,
        }
    }

    /// Whether it runs on another host or in another iceoryx2 domain (joined over a tunnel):
    /// its pid means nothing here, and only its heartbeats say it is alive.
    pub(crate) fn remote(&self) -> bool {
        self.place != smtgps_wire::domain::place()
    }

    /// Whether the process still runs; `Err` says why it does not.
    ///
    /// A spawned worker is its child process, waited for. A sampler attached on this host is
    /// not: iceoryx2's registry of nodes says whether its node (`smtgps/<run>/sampler-<i>`)
    /// still has its process (dead at once after `kill -9`, whatever became of its pid). A
    /// remote one's node is on another host, so only its heartbeats say it is alive.
    fn running(&mut self, run: &str) -> Result<(), String> {
        let remote = self.remote();
        match &mut self.child {
            Some(child) => match child.try_wait() {
                Ok(None) => Ok(()),
                Ok(Some(status)) => Err(format!("exited ({status})")),
                Err(e) => Err(format!("cannot be waited for: {e}")),
            },
            None if self.state == Some(ProcessState::Stopping) => Err("stopped".into()),
            None if remote => Ok(()),
            None => match smtgps_wire::node_liveness(run, self.role, self.instance) {
                Ok(NodeLiveness::Alive) => Ok(()),
                Ok(NodeLiveness::Dead) => Err("is gone (its iceoryx2 node is dead)".into()),
                // Cleaned up already, or the registry unreadable: the pid decides.
                Ok(NodeLiveness::Absent) | Err(_) if smtgps_process::process_alive(self.pid) => {
                    Ok(())
                }
                Ok(NodeLiveness::Absent) | Err(_) => Err("is gone".into()),
            },
        }
    }

    /// Kills a spawned worker that still runs (an attached one belongs to its user).
    fn kill(&mut self) {
        if let Some(child) = &mut self.child
            && matches!(child.try_wait(), Ok(None))
        {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// Where a resumed run goes on from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) enum Resume {
    /// A sequential method, after a task: the learner's checkpoint and the last task it was
    /// trained on (0-based).
    AfterTask(PathBuf, u32),
    /// An all-at-once method, after this many iterations: the ilqr, the fitter and the learner
    /// read their states after them from the run directory.
    AfterIteration(u32),
}

/// How the workers are started (kept for restarts).
#[derive(Clone)]
pub(crate) struct Spawn {
    pub(crate) bin_dir: PathBuf,
    pub(crate) config: PathBuf,
    pub(crate) run: String,
    pub(crate) epoch: u64,
    pub(crate) out: PathBuf,
    /// A resumed run: where it goes on from.
    pub(crate) resume: Option<Resume>,
}

fn spawn(s: &Spawn, bin: &str, instance: u32) -> Result<Child, ProcessError> {
    let path = s
        .bin_dir
        .join(format!("{bin}{}", std::env::consts::EXE_SUFFIX));
    let (config, run, epoch) = (&s.config, s.run.as_str(), s.epoch);
    let mut cmd = Command::new(&path);
    match &s.resume {
        Some(Resume::AfterTask(file, task)) if bin == "smtgps-ewc-learner" => {
            cmd.arg("--resume-from")
                .arg(file)
                .args(["--resume-task", &task.to_string()]);
        }
        // The workers that keep state between iterations read it from the run directory.
        Some(Resume::AfterIteration(done))
            if matches!(
                bin,
                "smtgps-ewc-learner" | "smtgps-ilqr" | "smtgps-dynamics-fitter"
            ) =>
        {
            cmd.args(["--resume-iteration", &done.to_string()]);
        }
        _ => {}
    }
    cmd.arg("--config")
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

/// Whether a shutdown is requested now or within `wait`.
fn shutdown_within(wait: Duration) -> bool {
    let until = Instant::now() + wait;
    loop {
        if smtgps_process::is_shutdown() {
            return true;
        }
        if Instant::now() >= until {
            return false;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

impl Supervisor {
    pub(crate) fn live_samplers(&self) -> Vec<u32> {
        self.workers
            .0
            .iter()
            .filter(|w| w.role == Role::Sampler && w.alive && w.last_beat.is_some())
            .map(|w| w.instance)
            .collect()
    }

    pub(crate) fn check_workers(&mut self, now: Instant) -> Result<(), ProcessError> {
        let hb_timeout = Duration::from_millis(self.pipeline().heartbeat_timeout_ms);
        let startup = Duration::from_millis(self.pipeline().startup_timeout_ms);
        let mut dead = Vec::new();
        let run = self.spawn.run.as_str();
        for w in self.workers.0.iter_mut().filter(|w| w.alive) {
            let why = match w.running(run) {
                Err(why) => Some(why),
                Ok(()) => match w.last_beat {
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
            };
            if let Some(why) = why {
                w.alive = false;
                w.kill();
                dead.push((
                    w.role,
                    w.instance,
                    w.child.is_none(),
                    format!("{} {why}", w.name),
                ));
            }
        }
        if !dead.is_empty() && shutdown_within(Duration::from_millis(200)) {
            // A signal to the process group reaches the workers too; one may exit before this
            // process's own handler has run. That is an interruption, not a lost worker.
            return Err(ProcessError::Interrupted(None));
        }
        for (role, instance, attached, msg) in dead {
            if attached {
                // Its user started it and owns it: no restart, its share goes to the others.
                if self.live_samplers().is_empty() {
                    return Err(ProcessError::WorkerLost(msg));
                }
                eprintln!("\nsmtgps: {msg}; its rollouts go to the other samplers");
                continue;
            }
            let done = self
                .restarts
                .iter()
                .find(|(i, _)| *i == instance)
                .map_or(0, |(_, n)| *n);
            let max = self.pipeline().max_restarts;
            if role == Role::Sampler && done < max {
                std::thread::sleep(Duration::from_millis(self.pipeline().restart_backoff_ms));
                // Its node is dead now: clean it up so the new one can take its name.
                cleanup_dead_nodes()?;
                let child = spawn(&self.spawn, "smtgps-sampler", instance)?;
                let name = format!("smtgps-sampler {instance} (pid {})", child.id());
                eprintln!(
                    "\nsmtgps: {msg}; restarted as {name} (restart {} of {max}); its rollouts go to the other samplers meanwhile",
                    done + 1
                );
                self.restarts.retain(|(i, _)| *i != instance);
                self.restarts.push((instance, done + 1));
                self.timings.restarts += 1;
                self.workers
                    .0
                    .push(Worker::spawned(name, role, instance, child));
            } else if role == Role::Sampler && !self.live_samplers().is_empty() {
                eprintln!("\nsmtgps: {msg}; its rollouts go to the other samplers");
            } else {
                return Err(ProcessError::WorkerLost(msg));
            }
        }
        Ok(())
    }

    /// Spawns every worker and waits for each one's first heartbeat. Stops at Ctrl-C (the
    /// caller then shuts down whatever was spawned).
    pub(crate) fn start_workers(&mut self, n_samplers: usize) -> Result<(), ProcessError> {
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
                self.workers.0.push(Worker::spawned(name, role, i, child));
            }
        }
        while self.workers.0.iter().any(|w| w.last_beat.is_none()) {
            interrupted("waiting for the workers' first heartbeats")?;
            self.pump(Duration::from_millis(50))?;
        }
        Ok(())
    }

    /// Stops every worker: at the run's end, or (`restart`) before the run restarts on a new
    /// epoch, which attached samplers then rejoin.
    pub(crate) fn shutdown(&mut self, restart: bool) -> Duration {
        let start = Instant::now();
        let command = if restart {
            ControlCommand::Restart
        } else {
            ControlCommand::Shutdown
        };
        let _ = self.control.send(Control {
            command: command as u32,
            ..Default::default()
        });
        let deadline = start + Duration::from_secs(5);
        let run = self.spawn.run.as_str();
        while Instant::now() < deadline {
            let running = self
                .workers
                .0
                .iter_mut()
                .filter(|w| w.alive || w.child.is_some())
                .map(|w| w.running(run).is_ok())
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
            while let Ok(Some(hb)) = self.heartbeats.receive() {
                if let Some(w) = self
                    .workers
                    .0
                    .iter_mut()
                    .find(|w| w.child.is_none() && hb.is_from(w.role, w.instance))
                {
                    w.state = hb.sender_state();
                }
            }
        }
        for w in &mut self.workers.0 {
            if w.child.is_some() && w.running(run).is_ok() {
                eprintln!("smtgps: {} did not exit on Shutdown; killed", w.name);
                w.kill();
            } else if w.child.is_none() && w.alive && w.running(run).is_ok() {
                eprintln!(
                    "smtgps: {} did not exit on Shutdown; it exits when it sees the supervisor gone",
                    w.name
                );
            }
        }
        start.elapsed()
    }
}
