//! Seeded fault schedules for a run of `smtgps run`: from a seed, 1–3 faults at random moments
//! (kill -9 of a random worker, of the supervisor, or of the run's whole process group), applied
//! to a live run; after a kill of the supervisor or of the group the run is continued with
//! `--resume`. The test that uses it checks the final results against an undisturbed run's and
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

/// A fault `after_ms` after the start of the run's current part (its first start or its last
/// `--resume`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Planned {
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

/// The schedule of `seed` for a run whose undisturbed wall time is `wall_ms`: 1–3 faults, each
/// 5–90 % of that wall time after the start of the part of the run it falls in.
pub fn schedule(seed: u64, wall_ms: u64) -> Vec<Planned> {
    let mut s = Stream(seed);
    let n = s.range(1, 4);
    (0..n)
        .map(|_| {
            let after_ms = s.range(wall_ms * 5 / 100, wall_ms * 90 / 100);
            let fault = match s.range(0, 3) {
                0 => Fault::Worker { pick: s.next() },
                1 => Fault::Supervisor,
                _ => Fault::Group,
            };
            Planned { after_ms, fault }
        })
        .collect()
}

/// What happened to a schedule.
#[derive(Debug)]
pub struct Outcome {
    /// One entry per planned fault: what was done, or why it was not (the run ended first).
    pub applied: Vec<String>,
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

/// Waits until none of `pids` lives (the workers see their parent gone and stop).
fn wait_gone(pids: &[u32], what: &str) {
    let start = Instant::now();
    while pids
        .iter()
        .any(|p| Path::new(&format!("/proc/{p}")).exists())
    {
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "{what}: workers {pids:?} outlived the supervisor"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Runs `config` as run `run` in `dir` with the faults of `plan` applied, each as long after the
/// start of the run's current part as it says; waits for the end (at most `limit`).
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
    let mut part_start = Instant::now();
    let mut applied = Vec::new();
    let mut seen_live = Vec::new();
    for (i, p) in plan.iter().enumerate() {
        let due = part_start + Duration::from_millis(p.after_ms);
        let ended = loop {
            if child.try_wait().expect("try_wait").is_some() {
                break true;
            }
            if Instant::now() >= due {
                break false;
            }
            std::thread::sleep(Duration::from_millis(2));
        };
        if ended {
            for q in &plan[i..] {
                applied.push(format!(
                    "{} at +{} ms: not applied (the run had ended)",
                    q.fault.name(),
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
                applied.push(format!("worker at +{} ms: {done}", p.after_ms));
            }
            Fault::Supervisor | Fault::Group => {
                let target = if p.fault == Fault::Group {
                    format!("-{}", child.id())
                } else {
                    child.id().to_string()
                };
                assert!(kill9(&target), "kill -9 {target}");
                let _ = child.wait();
                wait_gone(&workers, p.fault.name());
                applied.push(format!(
                    "{} at +{} ms: kill -9 {target}, then --resume",
                    p.fault.name(),
                    p.after_ms
                ));
                child = start(bin, config, run, dir, &log, true);
                part_start = Instant::now();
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
    Outcome {
        applied,
        dir: dir.to_path_buf(),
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
