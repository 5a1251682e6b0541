//! Seeded fault schedules for a run of `smtgps run`: from a seed, 1–3 faults at random moments
//! (kill -9 of a random worker, of the supervisor, or of the run's whole process group), applied
//! to a live run; after a kill of the supervisor or of the group the run is continued with
//! `--resume`. A moment is a point of the run's progress (a task's iteration, as the
//! undisturbed run went through them) and a delay after it, so that every fault lands in the
//! run however fast the machine is. The test that uses it checks the final results against an undisturbed run's and
//! that the run left no iceoryx2 node or service behind.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// One fault.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fault {
    /// kill -9 of one live worker, the `pick`-th (mod their number) of status.json's list.
    Worker { pick: u64 },
    /// kill -9 of the supervisor, then `--resume`.
    Supervisor,
    /// kill -9 of every process of the run at once (a power cut), then `--resume`.
    Group,
}

impl Fault {
    fn name(self) -> &'static str {
        match self {
            Fault::Worker { .. } => "worker",
            Fault::Supervisor => "supervisor",
            Fault::Group => "group",
        }
    }
}

/// A fault `after_ms` after the run's current part (its first start or its last `--resume`)
/// reports task `at.0` (1-based) at iteration `at.1` or later.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Planned {
    pub at: (usize, usize),
    pub after_ms: u64,
    pub fault: Fault,
}

/// splitmix64: the schedule's own stream (independent of the run's seeds).
struct Stream(u64);

impl Stream {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in lo..hi.
    fn range(&mut self, lo: u64, hi: u64) -> u64 {
        lo + self.next() % (hi - lo).max(1)
    }
}

/// The schedule of `seed` over the progress points `points` (task, iteration) of the
/// undisturbed run, in order: 1–3 faults, each at a point drawn from them and 0–`jitter_ms`
/// after it, sorted by point.
pub fn schedule(seed: u64, points: &[(usize, usize)], jitter_ms: u64) -> Vec<Planned> {
    let mut s = Stream(seed);
    let n = s.range(1, 4);
    let mut plan: Vec<Planned> = (0..n)
        .map(|_| {
            let at = points[s.range(0, points.len() as u64) as usize];
            let after_ms = s.range(0, jitter_ms);
            let fault = match s.range(0, 3) {
                0 => Fault::Worker { pick: s.next() },
                1 => Fault::Supervisor,
                _ => Fault::Group,
            };
            Planned {
                at,
                after_ms,
                fault,
            }
        })
        .collect();
    plan.sort_by_key(|p| (p.at, p.after_ms));
    plan
}

/// The progress points of a finished run's `results.csv`: (task, iteration) for every iteration
/// of every task's local loop (1-based tasks, iterations 1..=its count), but the last task's
/// last (the run may end before a fault there lands).
pub fn progress_points(results_csv: &str) -> Vec<(usize, usize)> {
    let mut points = Vec::new();
    for line in results_csv.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        if f.len() > 4
            && f[3] == "local"
            && let (Ok(task), Ok(iterations)) = (f[1].parse::<usize>(), f[4].parse::<usize>())
        {
            points.extend((1..=iterations).map(|i| (task + 1, i)));
        }
    }
    points.pop();
    points
}

/// Whether the progress line in a run's `status.json` text is at task `task` (1-based) and
/// iteration `iteration` or later (a poll may miss the exact line: iterations are fast).
pub fn reached(status: &str, task: usize, iteration: usize) -> bool {
    let Ok(v) = serde_json::from_str::<serde_json::Value>(status) else {
        return false;
    };
    progress_reached(&v, task, iteration)
}

fn progress_reached(v: &serde_json::Value, task: usize, iteration: usize) -> bool {
    let progress = v["progress"].as_str().unwrap_or("");
    let number_after = |key: &str| -> Option<usize> {
        let rest = progress.split(key).nth(1)?;
        rest.split(|c: char| !c.is_ascii_digit())
            .next()?
            .parse()
            .ok()
    };
    match (number_after("task "), number_after("iteration ")) {
        (Some(t), _) if t > task => true,
        (Some(t), Some(i)) => t == task && i >= iteration,
        // "task m/n: local controller solved …" comes after every iteration of task m.
        (Some(t), None) => t == task && progress.contains("solved"),
        _ => false,
    }
}

/// Whether the status.json of `dir` is written by supervisor `pid` and at (task, iteration).
fn part_reached(dir: &Path, pid: u32, (task, iteration): (usize, usize)) -> bool {
    let text = std::fs::read_to_string(dir.join("status.json")).unwrap_or_default();
    let Ok(v) = serde_json::from_str::<serde_json::Value>(&text) else {
        return false;
    };
    v["supervisor_pid"].as_u64() == Some(u64::from(pid)) && progress_reached(&v, task, iteration)
}

/// What happened to a schedule.
#[derive(Debug)]
pub struct Outcome {
    /// One entry per planned fault: what was done, or why it was not (the run ended first).
    pub applied: Vec<String>,
    /// How many faults were applied.
    pub landed: usize,
    /// The run directory.
    pub dir: PathBuf,
    /// Whether the last part of the run exited 0.
    pub finished: bool,
    /// The run's log (every part's stderr).
    pub log: PathBuf,
    /// The iceoryx2 nodes and services of the run seen while it ran, just before its first
    /// fault (what [`leftovers`] must find none of at the end).
    pub seen_live: Vec<String>,
}

fn start(bin: &Path, config: &Path, run: &str, dir: &Path, log: &Path, resume: bool) -> Child {
    use std::os::unix::process::CommandExt as _;
    let err = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .expect("the run's log");
    let mut cmd = Command::new(bin);
    cmd.arg("run")
        .arg(config)
        .args(["--run", run, "--out"])
        .arg(dir)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(err)
        .process_group(0);
    if resume {
        cmd.arg("--resume");
    }
    cmd.spawn().expect("smtgps run")
}

/// The workers' pids in the run's status.json (empty if it cannot be read yet).
fn worker_pids(dir: &Path) -> Vec<u32> {
    let text = std::fs::read_to_string(dir.join("status.json")).unwrap_or_default();
    let Ok(v) = serde_json::from_str::<serde_json::Value>(&text) else {
        return Vec::new();
    };
    v["workers"]
        .as_array()
        .map(|ws| {
            ws.iter()
                .filter_map(|w| w["pid"].as_u64().map(|p| p as u32))
                .filter(|p| Path::new(&format!("/proc/{p}")).exists())
                .collect()
        })
        .unwrap_or_default()
}

fn kill9(target: &str) -> bool {
    Command::new("kill")
        .args(["-9", "--", target])
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

/// Waits (at most `limit`) until none of `pids` lives (the workers see their parent gone and
/// stop).
pub fn wait_gone(pids: &[u32], what: &str, limit: Duration) {
    let start = Instant::now();
    while pids
        .iter()
        .any(|p| Path::new(&format!("/proc/{p}")).exists())
    {
        assert!(
            start.elapsed() < limit,
            "{what}: workers {pids:?} outlived the supervisor"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Runs `config` as run `run` in `dir` with the faults of `plan` applied, each when the run's
/// current part reaches its point and its delay after; waits for the end (at most `limit`).
pub fn run_schedule(
    bin: &Path,
    config: &Path,
    run: &str,
    dir: &Path,
    plan: &[Planned],
    limit: Duration,
) -> Outcome {
    let log = dir.with_extension("log");
    let _ = std::fs::remove_file(&log);
    let mut child = start(bin, config, run, dir, &log, false);
    let mut applied = Vec::new();
    let mut seen_live = Vec::new();
    for (i, p) in plan.iter().enumerate() {
        // The point in this part of the run (its own supervisor's status), then the delay.
        let mut due = None;
        let ended = loop {
            if child.try_wait().expect("try_wait").is_some() {
                break true;
            }
            if due.is_none() && part_reached(dir, child.id(), p.at) {
                due = Some(Instant::now() + Duration::from_millis(p.after_ms));
            }
            if due.is_some_and(|d| Instant::now() >= d) {
                break false;
            }
            std::thread::sleep(Duration::from_millis(2));
        };
        if ended {
            for q in &plan[i..] {
                applied.push(format!(
                    "{} at task {} iteration {} +{} ms: not applied (the run had ended)",
                    q.fault.name(),
                    q.at.0,
                    q.at.1,
                    q.after_ms
                ));
            }
            break;
        }
        if i == 0 {
            seen_live = leftovers(run);
        }
        let workers = worker_pids(dir);
        match p.fault {
            Fault::Worker { pick } => {
                let done = match workers.get((pick % workers.len().max(1) as u64) as usize) {
                    Some(&pid) if kill9(&pid.to_string()) => format!("kill -9 worker {pid}"),
                    _ => "no live worker to kill yet".to_string(),
                };
                applied.push(format!(
                    "worker at task {} iteration {} +{} ms: {done}",
                    p.at.0, p.at.1, p.after_ms
                ));
            }
            Fault::Supervisor | Fault::Group => {
                let target = if p.fault == Fault::Group {
                    format!("-{}", child.id())
                } else {
                    child.id().to_string()
                };
                assert!(kill9(&target), "kill -9 {target}");
                let _ = child.wait();
                wait_gone(&workers, p.fault.name(), Duration::from_secs(30));
                applied.push(format!(
                    "{} at task {} iteration {} +{} ms: kill -9 {target}, then --resume",
                    p.fault.name(),
                    p.at.0,
                    p.at.1,
                    p.after_ms
                ));
                child = start(bin, config, run, dir, &log, true);
            }
        }
    }
    let started = Instant::now();
    let finished = loop {
        if let Some(status) = child.try_wait().expect("try_wait") {
            break status.success();
        }
        if started.elapsed() > limit {
            let _ = kill9(&format!("-{}", child.id()));
            let _ = child.wait();
            break false;
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    let landed = applied.iter().filter(|a| a.contains("kill -9")).count();
    Outcome {
        applied,
        dir: dir.to_path_buf(),
        landed,
        finished,
        log,
        seen_live,
    }
}

/// The iceoryx2 nodes (alive or dead) and services of run `run` left on this host.
pub fn leftovers(run: &str) -> Vec<String> {
    use iceoryx2::node::{NodeState, NodeView};
    use iceoryx2::prelude::*;
    let prefix = format!("smtgps/{run}/");
    let config = iceoryx2::config::Config::global_config();
    let mut left = Vec::new();
    let _ = Node::<ipc::Service>::list(config, |state| {
        let (kind, name) = match &state {
            NodeState::Alive(v) => (
                "live node",
                v.details().as_ref().map(|d| d.name().as_str().to_string()),
            ),
            NodeState::Dead(v) => (
                "dead node",
                v.details().as_ref().map(|d| d.name().as_str().to_string()),
            ),
            _ => ("node", None),
        };
        if let Some(name) = name
            && name.starts_with(&prefix)
        {
            left.push(format!("{kind} {name}"));
        }
        CallbackProgression::Continue
    });
    let _ = ipc::Service::list(config, |service| {
        let name = service.static_details.name().as_str().to_string();
        if name.starts_with(&prefix) {
            left.push(format!("service {name}"));
        }
        CallbackProgression::Continue
    });
    left
}
