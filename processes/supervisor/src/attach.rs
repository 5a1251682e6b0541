//! `smtgps sampler --run <name>`: a sampler started by hand joins a running job.
//!
//! The run's `status.json` names what the sampler needs: the run epoch, the supervisor's pid and
//! the sampler instances in use; the run directory holds the config the workers read. The
//! command then becomes the `smtgps-sampler` worker (the process image is replaced, so Ctrl-C
//! and `kill -9` reach the sampler itself). Its first heartbeat makes the supervisor add it to
//! the pool: it gets a share of the rollouts from the next request on. Stopping it costs only
//! speed: its unanswered rollouts are requested again from the others, and the results equal
//! the undisturbed run's (rollouts are seeded per run seed, task, iteration and sample).

use std::path::{Path, PathBuf};
use std::process::Command;

use smtgps_process::{ParentWatch, ProcessError, process_alive};
use smtgps_wire::MAX_SAMPLERS;

use crate::pool::worker_dir;
use crate::status::{RunStatus, read_status};

/// What the sampler is started with.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AttachPlan {
    /// The run's config (the run directory's `config.toml`).
    pub config: PathBuf,
    /// The run directory.
    pub dir: PathBuf,
    /// The run name.
    pub run: String,
    /// The run epoch.
    pub epoch: u64,
    /// The new sampler's instance: one past every instance the run has seen.
    pub instance: u32,
    /// The supervisor's pid (the sampler exits when it is gone).
    pub supervisor: u32,
}

/// The plan for joining run `run` whose directory is `dir`, from its status: refused with a
/// reason and a fix when the run is not running or has no room for another sampler.
pub fn plan(run: &str, dir: &Path, live: bool) -> Result<AttachPlan, ProcessError> {
    let status = read_status(dir).map_err(|e| {
        ProcessError::Usage(format!(
            "{e}\n(no status of run '{run}' in {}: is the name right (see `smtgps list`), or was it started with --out DIR? then pass the same --out)",
            dir.display()
        ))
    })?;
    let live = live && process_alive(status.supervisor_pid);
    let mut plan = plan_from(run, dir, &status, live)?;
    plan.instance = claim_instance(run, plan.epoch, plan.instance)?;
    Ok(plan)
}

/// Where the instances of a run's joining samplers are claimed (one empty file per instance),
/// so that samplers started at the same moment never share one. The supervisor removes it at
/// the end of the run.
pub fn claims_dir(run: &str, epoch: u64) -> PathBuf {
    std::env::temp_dir()
        .join("smtgps-runs")
        .join(format!("{run}-{epoch}.samplers"))
}

/// The first instance from `from` on that no other joiner of this run has claimed.
fn claim_instance(run: &str, epoch: u64, from: u32) -> Result<u32, ProcessError> {
    let dir = claims_dir(run, epoch);
    std::fs::create_dir_all(&dir).map_err(|e| ProcessError::io(dir.display(), e))?;
    for instance in from..from + 4 * MAX_SAMPLERS as u32 {
        match std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(dir.join(instance.to_string()))
        {
            Ok(_) => return Ok(instance),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(ProcessError::io(dir.display(), e)),
        }
    }
    Err(ProcessError::Usage(format!(
        "run '{run}': every sampler instance from {from} on is claimed ({}); too many joiners",
        dir.display()
    )))
}

fn plan_from(
    run: &str,
    dir: &Path,
    status: &RunStatus,
    live: bool,
) -> Result<AttachPlan, ProcessError> {
    if status.state != "running" || !live {
        return Err(ProcessError::Usage(format!(
            "run '{run}' is not running ({}); a sampler can only join a live run: start it with `smtgps run`",
            if status.state == "running" {
                "its supervisor is gone"
            } else {
                &status.state
            }
        )));
    }
    let samplers: Vec<_> = status
        .workers
        .iter()
        .filter(|w| w.role == "sampler")
        .collect();
    let live_samplers = samplers.iter().filter(|w| w.alive).count();
    if live_samplers >= MAX_SAMPLERS {
        return Err(ProcessError::Usage(format!(
            "run '{run}' already has {live_samplers} samplers, the most a run's channels have room for ({MAX_SAMPLERS})"
        )));
    }
    let instance = samplers.iter().map(|w| w.instance + 1).max().unwrap_or(0);
    Ok(AttachPlan {
        config: dir.join("config.toml"),
        dir: dir.to_path_buf(),
        run: run.to_string(),
        epoch: status.epoch,
        instance,
        supervisor: status.supervisor_pid,
    })
}

/// The `smtgps-sampler` command line of `plan`, with the binary from `bin_dir` (the directory of
/// the `smtgps` executable when None).
pub fn command(plan: &AttachPlan, bin_dir: Option<&Path>) -> Result<Command, ProcessError> {
    let bin = worker_dir(bin_dir)?.join(format!("smtgps-sampler{}", std::env::consts::EXE_SUFFIX));
    let mut cmd = Command::new(bin);
    cmd.arg("--config")
        .arg(&plan.config)
        .arg("--out")
        .arg(&plan.dir)
        .args([
            "--run",
            &plan.run,
            "--epoch",
            &plan.epoch.to_string(),
            "--instance",
            &plan.instance.to_string(),
        ])
        .env(ParentWatch::ENV, plan.supervisor.to_string())
        .env(ParentWatch::ATTACHED_ENV, "1");
    Ok(cmd)
}

/// Becomes the sampler of `plan` (returns only on failure).
pub fn exec(plan: &AttachPlan) -> ProcessError {
    use std::os::unix::process::CommandExt;
    match command(plan, None) {
        Ok(mut cmd) => {
            eprintln!(
                "smtgps: joining run '{}' as smtgps-sampler {} (pid {})",
                plan.run,
                plan.instance,
                std::process::id()
            );
            let e = cmd.exec();
            ProcessError::io("smtgps-sampler", e)
        }
        Err(e) => e,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::status::WorkerStatus;

    fn status(state: &str, samplers: &[(u32, bool)]) -> RunStatus {
        RunStatus {
            run: "r".into(),
            supervisor_pid: std::process::id(),
            epoch: 99,
            state: state.into(),
            progress: String::new(),
            task: 1,
            tasks: 4,
            updated_unix_ms: 0,
            workers: samplers
                .iter()
                .map(|&(instance, alive)| WorkerStatus {
                    name: format!("smtgps-sampler {instance}"),
                    role: "sampler".into(),
                    instance,
                    pid: 1,
                    alive,
                    heartbeat_age_ms: None,
                    restarts: 0,
                    busy_on: None,
                })
                .chain([WorkerStatus {
                    name: "smtgps-ilqr".into(),
                    role: "ilqr".into(),
                    instance: 0,
                    pid: 2,
                    alive: true,
                    heartbeat_age_ms: None,
                    restarts: 0,
                    busy_on: None,
                }])
                .collect(),
            run_restarts: 0,
            steps_to_learn: Vec::new(),
            steps_to_evaluate: 0,
        }
    }

    #[test]
    fn a_joining_sampler_takes_the_next_instance_and_the_runs_epoch() {
        let dir = Path::new("/tmp/runs/r");
        let p = plan_from("r", dir, &status("running", &[(0, true), (3, false)]), true).unwrap();
        assert_eq!(p.instance, 4);
        assert_eq!(p.epoch, 99);
        assert_eq!(p.config, dir.join("config.toml"));
        // The worker binaries' directory (empty stand-ins: the command is built, not run).
        let bins = std::env::temp_dir().join(format!("smtgps-attach-{}", std::process::id()));
        std::fs::create_dir_all(&bins).unwrap();
        for (bin, _) in crate::pool::WORKERS {
            std::fs::write(bins.join(bin), "").unwrap();
        }
        let cmd = command(&p, Some(&bins)).unwrap();
        std::fs::remove_dir_all(&bins).unwrap();
        assert_eq!(cmd.get_program(), bins.join("smtgps-sampler").as_os_str());
        let args: Vec<_> = cmd.get_args().map(|a| a.to_string_lossy()).collect();
        assert!(args.windows(2).any(|w| w[0] == "--instance" && w[1] == "4"));
        assert!(args.windows(2).any(|w| w[0] == "--epoch" && w[1] == "99"));
        assert!(
            cmd.get_envs()
                .any(|(k, v)| k == ParentWatch::ATTACHED_ENV && v == Some("1".as_ref()))
        );
        // With no sampler known yet, the first instance is 0.
        assert_eq!(
            plan_from("r", dir, &status("running", &[]), true)
                .unwrap()
                .instance,
            0
        );
    }

    #[test]
    fn joiners_never_share_an_instance() {
        let run = format!("claims-{}", std::process::id());
        let got: Vec<u32> = (0..3)
            .map(|_| claim_instance(&run, 5, 2).unwrap())
            .collect();
        assert_eq!(got, [2, 3, 4]);
        assert_eq!(
            claim_instance(&run, 6, 2).unwrap(),
            2,
            "another epoch starts afresh"
        );
        for e in [5, 6] {
            std::fs::remove_dir_all(claims_dir(&run, e)).unwrap();
        }
    }

    #[test]
    fn a_run_that_is_not_running_or_full_is_refused_with_the_reason() {
        let dir = Path::new("/tmp/runs/r");
        let e = plan_from("r", dir, &status("finished", &[(0, true)]), true).unwrap_err();
        assert!(e.to_string().contains("not running (finished)"), "{e}");
        let e = plan_from("r", dir, &status("running", &[(0, true)]), false).unwrap_err();
        assert!(e.to_string().contains("supervisor is gone"), "{e}");
        let full: Vec<_> = (0..MAX_SAMPLERS as u32).map(|i| (i, true)).collect();
        let e = plan_from("r", dir, &status("running", &full), true).unwrap_err();
        assert!(e.to_string().contains("already has 12 samplers"), "{e}");
    }
}
