//! The live view of a run: the supervisor rewrites `status.json` in the run directory as the run
//! goes (on every progress line, and at least every half second while it waits), and
//! `smtgps status --run <name>` reads it back beside the host's live processes.
//!
//! The file is replaced atomically (written beside, then renamed), so a reader never sees half
//! of it.

use std::path::Path;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};
use smtgps_process::ProcessError;

use crate::Supervisor;

/// The file's name in the run directory.
pub const STATUS_FILE: &str = "status.json";

/// How often the supervisor rewrites the file while nothing else happens.
const REFRESH: Duration = Duration::from_millis(500);

/// One worker as the supervisor sees it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WorkerStatus {
    /// E.g. `smtgps-sampler 1 (pid 1234)`.
    pub name: String,
    /// Its role, e.g. `sampler`.
    pub role: String,
    /// The instance of its role (the sampler index; 0 otherwise).
    pub instance: u32,
    /// Its process id.
    pub pid: u32,
    /// Whether it is running.
    pub alive: bool,
    /// Milliseconds since its last heartbeat when the file was written (None: none yet).
    pub heartbeat_age_ms: Option<u64>,
    /// How often its instance was restarted.
    pub restarts: usize,
    /// The stage its last heartbeat said it was busy on, e.g. `policy-training task 2,
    /// iteration 9` (tasks from 1; None: not busy on a named stage).
    #[serde(default)]
    pub busy_on: Option<String>,
    /// Whether it runs on another host or iceoryx2 domain (a sampler joined over a tunnel).
    #[serde(default)]
    pub remote: bool,
    /// The trajectories of it received (samplers; 0 for the others).
    #[serde(default)]
    pub rollouts: u64,
}

/// The run's state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunStatus {
    /// The run name.
    pub run: String,
    /// The supervisor's process id.
    pub supervisor_pid: u32,
    /// The run epoch: a process joining the run (`smtgps sampler --run`) must carry it.
    pub epoch: u64,
    /// `running`, `finished` or `failed: <why>`.
    pub state: String,
    /// The last progress line (task, iteration, mean cost, goal error, successes).
    pub progress: String,
    /// The current task, 1-based (0 before the first).
    pub task: usize,
    /// Tasks in the order.
    pub tasks: usize,
    /// When the file was written (ms since the Unix epoch).
    pub updated_unix_ms: u64,
    /// Every worker spawned, the dead ones included (since the last restart of the whole run).
    pub workers: Vec<WorkerStatus>,
    /// Restarts of the whole run so far (every worker, after a lost one).
    pub run_restarts: usize,
    /// Environment steps spent to learn each task so far (tasks in order, from 1), every phase
    /// counted (`smtgps_outputs::steps`).
    #[serde(default)]
    pub steps_to_learn: Vec<u64>,
    /// Environment steps of the evaluations so far (results only).
    #[serde(default)]
    pub steps_to_evaluate: u64,
}

impl RunStatus {
    /// The text `smtgps status` prints; `live` says whether the run's processes are up.
    pub fn text(&self, live: bool, now_unix_ms: u64) -> String {
        let age = now_unix_ms.saturating_sub(self.updated_unix_ms);
        let mut s = format!(
            "run {} (supervisor pid {}): {}{}\n",
            self.run,
            self.supervisor_pid,
            self.state,
            if live || self.state != "running" {
                String::new()
            } else {
                " — but no process of it is alive (killed?)".to_string()
            }
        );
        s.push_str(&format!(
            "task {}/{}; last: {}\nupdated {:.1} s ago; restarts of the whole run: {}\n",
            self.task,
            self.tasks,
            if self.progress.is_empty() {
                "-"
            } else {
                &self.progress
            },
            age as f64 / 1e3,
            self.run_restarts
        ));
        if !self.steps_to_learn.is_empty() {
            let per_task: Vec<String> = self.steps_to_learn.iter().map(u64::to_string).collect();
            s.push_str(&format!(
                "environment steps: {} to learn (per task: {}), {} to evaluate\n",
                self.steps_to_learn.iter().sum::<u64>(),
                per_task.join(" / "),
                self.steps_to_evaluate
            ));
        }
        let remote = self.workers.iter().filter(|w| w.alive && w.remote).count();
        if remote > 0 {
            s.push_str(&format!(
                "remote samplers: {remote} (over a tunnel, from another host or domain)\n"
            ));
        }
        s.push_str("\nworker\tpid\talive\tlast heartbeat\trestarts\trollouts\tbusy on\n");
        for w in &self.workers {
            s.push_str(&format!(
                "{}\t{}\t{}\t{}\t{}\t{}\t{}\n",
                w.name,
                if w.remote {
                    format!("{} (remote)", w.pid)
                } else {
                    w.pid.to_string()
                },
                if w.alive { "yes" } else { "no" },
                w.heartbeat_age_ms
                    .map_or("none yet".to_string(), |a| format!("{a} ms ago")),
                w.restarts,
                w.rollouts,
                w.busy_on.as_deref().unwrap_or("-")
            ));
        }
        s
    }
}

/// Milliseconds since the Unix epoch.
pub fn unix_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

/// Writes `status` into `dir` atomically.
pub fn write_status(dir: &Path, status: &RunStatus) -> Result<(), ProcessError> {
    let text = serde_json::to_string_pretty(status)
        .map_err(|e| ProcessError::Internal(format!("status.json: {e}")))?;
    let tmp = dir.join(format!("{STATUS_FILE}.tmp"));
    let path = dir.join(STATUS_FILE);
    std::fs::write(&tmp, text)
        .and_then(|()| std::fs::rename(&tmp, &path))
        .map_err(|e| {
            // A full disk: the last status stands, no partial copy beside it.
            let _ = std::fs::remove_file(&tmp);
            ProcessError::io(path.display(), e)
        })
}

/// Reads `status.json` from `dir`.
pub fn read_status(dir: &Path) -> Result<RunStatus, ProcessError> {
    let path = dir.join(STATUS_FILE);
    let text = std::fs::read_to_string(&path).map_err(|e| ProcessError::io(path.display(), e))?;
    serde_json::from_str(&text).map_err(|e| {
        ProcessError::Usage(format!(
            "{}: not a status file of this smtgps version ({e})",
            path.display()
        ))
    })
}

impl Supervisor {
    /// The run's status now, in state `state`.
    pub(crate) fn status(&self, state: &str, now: Instant) -> RunStatus {
        let workers = self
            .workers
            .0
            .iter()
            .map(|w| WorkerStatus {
                name: w.name.clone(),
                role: w.role.name().to_string(),
                instance: w.instance,
                pid: w.pid,
                alive: w.alive,
                heartbeat_age_ms: w
                    .last_beat
                    .map(|t| now.saturating_duration_since(t).as_millis() as u64),
                restarts: self
                    .restarts
                    .iter()
                    .find(|(i, _)| w.role == smtgps_wire::Role::Sampler && *i == w.instance)
                    .map_or(0, |(_, n)| *n),
                busy_on: w.busy_on.map(|(phase, task, iteration)| {
                    format!("{} task {}, iteration {iteration}", phase.name(), task + 1)
                }),
                remote: w.remote(),
                rollouts: w.rollouts,
            })
            .collect();
        let steps = self.sampled.all(&self.spawn.out);
        RunStatus {
            run: self.spawn.run.clone(),
            supervisor_pid: std::process::id(),
            epoch: self.spawn.epoch,
            state: state.to_string(),
            progress: self.last_progress.clone(),
            task: self.current_task.map_or(0, |t| t.task as usize + 1),
            tasks: self.config.run().task_order.len(),
            updated_unix_ms: unix_ms(),
            workers,
            run_restarts: self.timings.recoveries,
            steps_to_learn: steps.values().map(|t| t.learning()).collect(),
            steps_to_evaluate: steps.values().map(|t| t.evaluation).sum(),
        }
    }

    /// Rewrites `status.json` (state `running`) if `force` or the last write is older than the
    /// refresh period. A failed write is reported once and otherwise ignored: the live view must
    /// never stop the run.
    pub(crate) fn refresh_status(&mut self, force: bool) {
        let now = Instant::now();
        if !force
            && self
                .status_written
                .is_some_and(|t| now.saturating_duration_since(t) < REFRESH)
        {
            return;
        }
        self.status_written = Some(now);
        let status = self.status("running", now);
        if let Err(e) = write_status(&self.spawn.out, &status)
            && !self.status_failed
        {
            self.status_failed = true;
            eprintln!("\nsmtgps: cannot write the live status ({e}); the run goes on");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn status_round_trips_through_the_file_and_prints_every_worker() {
        let dir = std::env::temp_dir().join(format!("smtgps-status-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let s = RunStatus {
            run: "r".into(),
            supervisor_pid: 1,
            epoch: 7,
            state: "running".into(),
            progress: "task 1/2 (condition 0) iteration 3: mean cost 1.000".into(),
            task: 1,
            tasks: 2,
            updated_unix_ms: 10_000,
            workers: vec![WorkerStatus {
                name: "smtgps-sampler 0 (pid 5)".into(),
                role: "sampler".into(),
                instance: 0,
                pid: 5,
                alive: true,
                heartbeat_age_ms: Some(40),
                restarts: 1,
                busy_on: Some("policy-training task 2, iteration 9".into()),
                remote: false,
                rollouts: 3,
            }],
            run_restarts: 2,
            steps_to_learn: vec![4504, 990],
            steps_to_evaluate: 297,
        };
        write_status(&dir, &s).unwrap();
        assert_eq!(read_status(&dir).unwrap(), s);
        let t = s.text(true, 12_500);
        assert!(
            t.contains("task 1/2; last: task 1/2 (condition 0) iteration 3"),
            "{t}"
        );
        assert!(
            t.contains("updated 2.5 s ago; restarts of the whole run: 2"),
            "{t}"
        );
        assert!(
            t.contains("smtgps-sampler 0 (pid 5)\t5\tyes\t40 ms ago\t1\t3\tpolicy-training task 2, iteration 9"),
            "{t}"
        );
        assert!(!t.contains("remote"), "{t}");
        // A remote sampler is counted apart and marked.
        let mut remote = s.clone();
        remote.workers[0].remote = true;
        let rt = remote.text(true, 12_500);
        assert!(rt.contains("remote samplers: 1 "), "{rt}");
        assert!(rt.contains("\t5 (remote)\tyes"), "{rt}");
        assert!(
            t.contains(
                "restarts of the whole run: 2\nenvironment steps: 5494 to learn (per task: 4504 / 990), 297 to evaluate\n\nworker"
            ),
            "{t}"
        );
        assert!(s.text(false, 12_500).contains("no process of it is alive"));
        std::fs::write(dir.join(STATUS_FILE), "{}").unwrap();
        assert!(
            read_status(&dir)
                .unwrap_err()
                .to_string()
                .contains("not a status file")
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
