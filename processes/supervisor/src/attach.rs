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
use std::time::{Duration, Instant};

use smtgps_process::{ParentWatch, ProcessError, RunHeard, is_shutdown, process_alive};
use smtgps_shared::config::Config;
use smtgps_wire::service::channel_exists;
use smtgps_wire::{Channel, MAX_SAMPLERS, Role, RunName, WireNodeBuilder, domain};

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
    /// The supervisor's pid (the sampler exits when it is gone); 0 for a sampler that joins
    /// from another host or domain, which has no pid to watch.
    pub supervisor: u32,
    /// Whether it joins from another host or iceoryx2 domain, over a tunnel.
    pub remote: bool,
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
    // Remote samplers take instances of their own (see `remote_instance`).
    let instance = samplers
        .iter()
        .filter(|w| !w.remote)
        .map(|w| w.instance + 1)
        .max()
        .unwrap_or(0);
    Ok(AttachPlan {
        config: dir.join("config.toml"),
        dir: dir.to_path_buf(),
        run: run.to_string(),
        epoch: status.epoch,
        instance,
        supervisor: status.supervisor_pid,
        remote: false,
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
        .env(
            ParentWatch::ATTACHED_ENV,
            if plan.remote { "remote" } else { "1" },
        );
    Ok(cmd)
}

/// How long a sampler joining over a tunnel waits for the run's services to be mirrored into
/// its domain and for the run's task assignment.
pub const JOIN_TIMEOUT: Duration = Duration::from_secs(30);

/// The channels a sampler opens.
const SAMPLER_CHANNELS: [Channel; 7] = [
    Channel::Task,
    Channel::RolloutRequest,
    Channel::Control,
    Channel::Controller,
    Channel::Policy,
    Channel::Trajectory,
    Channel::Heartbeat,
];

/// The instance of a sampler that joins from another host or domain: bit 30 set, the rest
/// mixed from its place and pid, so that it meets neither the run's own instances (counted
/// from 0) nor, almost surely, another remote sampler's.
pub fn remote_instance(place: u32, pid: u32) -> u32 {
    let mut h = u64::from(place) << 32 | u64::from(pid);
    // splitmix64's finaliser.
    h ^= h >> 30;
    h = h.wrapping_mul(0xbf58_476d_1ce4_e5b9);
    h ^= h >> 27;
    h = h.wrapping_mul(0x94d0_49bb_1331_11eb);
    h ^= h >> 31;
    0x4000_0000 | (h as u32 & 0x3fff_ffff)
}

/// The plan for joining run `run` from another host or iceoryx2 domain, over a tunnel: no
/// status file to read, so the epoch comes from the run's `task` channel once the tunnel has
/// mirrored the run's services into this domain, and `config` (a copy of the run directory's
/// `config.toml`) must load to the run's config (the task assignment carries its
/// fingerprint). `dir` takes the sampler's own statistics files.
pub fn plan_remote(
    run: &str,
    config: &Path,
    dir: &Path,
    timeout: Duration,
) -> Result<AttachPlan, ProcessError> {
    let fingerprint = Config::load(config)?.fingerprint();
    let name = RunName::new(run)?;
    let place = domain::place();
    let instance = remote_instance(place, std::process::id());
    let where_ = match domain::current() {
        Some(d) => format!("iceoryx2 domain '{d}' of this host"),
        None => "this host's iceoryx2 domain".into(),
    };
    let start = Instant::now();
    let unreachable = |what: String| {
        ProcessError::Usage(format!(
            "run '{run}' is not reachable from {where_}: {what} after {:.0} s. Run a tunnel here \
             (`smtgps tunnel --run {run} --connect tcp/RUN-HOST:7447`) and one on the run's host \
             (`smtgps tunnel --run {run} --listen tcp/0.0.0.0:7447`); to join a run of this host \
             leave out --config",
            timeout.as_secs_f64()
        ))
    };
    loop {
        let mut missing = Vec::new();
        for c in SAMPLER_CHANNELS {
            if !channel_exists(&name, c)? {
                missing.push(c.name());
            }
        }
        if missing.is_empty() {
            break;
        }
        if is_shutdown() {
            return Err(ProcessError::Interrupted(Some(
                "joining over the tunnel".into(),
            )));
        }
        if start.elapsed() > timeout {
            return Err(unreachable(format!("no {} service", missing.join(", "))));
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let node = WireNodeBuilder::new(run, Role::Tap)
        .instance(instance)
        .cleanup_dead_nodes(false)
        .open_only(true)
        .mirrored(true)
        .create()?;
    // The epoch and the config's fingerprint come with the task assignment and with every
    // rollout request: an assignment sent before the tunnel was up is lost, requests keep
    // coming.
    let heard = RunHeard::new(&node)?;
    loop {
        match heard.newest("smtgps", |_| true)? {
            Some((epoch, run_fingerprint)) if run_fingerprint == fingerprint => {
                return Ok(AttachPlan {
                    config: config.to_path_buf(),
                    dir: dir.to_path_buf(),
                    run: run.to_string(),
                    epoch,
                    instance,
                    supervisor: 0,
                    remote: true,
                });
            }
            Some((_, run_fingerprint)) => {
                return Err(ProcessError::Usage(format!(
                    "{} is not run '{run}''s config (fingerprint {fingerprint:016x}, the run's \
                     {run_fingerprint:016x}): copy the run directory's config.toml from the \
                     run's host and pass that",
                    config.display()
                )));
            }
            None => {}
        }
        if is_shutdown() {
            return Err(ProcessError::Interrupted(Some(
                "joining over the tunnel".into(),
            )));
        }
        if start.elapsed() > timeout {
            return Err(unreachable(
                "no task assignment or rollout request came".into(),
            ));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Becomes the sampler of `plan` (returns only on failure).
pub fn exec(plan: &AttachPlan) -> ProcessError {
    use std::os::unix::process::CommandExt;
    match command(plan, None) {
        Ok(mut cmd) => {
            eprintln!(
                "smtgps: joining run '{}' as smtgps-sampler {} (pid {}{})",
                plan.run,
                plan.instance,
                std::process::id(),
                if plan.remote { ", remote" } else { "" }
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
                    remote: false,
                    rollouts: 0,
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
                    remote: false,
                    rollouts: 0,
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
    fn remote_instances_stay_clear_of_the_runs_own_and_of_each_other() {
        let mut seen = std::collections::BTreeSet::new();
        for place in [1u32, 2, 0xdead_beef] {
            for pid in 1..200u32 {
                let i = remote_instance(place, pid);
                assert!((0x4000_0000..0x8000_0000).contains(&i), "{i:#x}");
                assert_ne!(i, smtgps_wire::ANY_SAMPLER);
                assert!(seen.insert(i), "({place}, {pid}) repeats {i:#x}");
            }
        }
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
