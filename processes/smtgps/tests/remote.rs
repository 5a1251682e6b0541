//! Samplers on other machines, on one machine: two iceoryx2 domains (each its own prefix and
//! root path, so neither sees the other's shared memory) joined by two `smtgps tunnel`s over
//! loopback Zenoh (multicast scouting off). Built with the `remote` feature only:
//! `scripts/test-remote.sh` builds it and runs these.
#![cfg(feature = "remote")]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

fn smtgps() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_smtgps"))
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("smtgps-remote-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The shipped pendulum config, shortened as the e2e tests shorten it.
const SETS: [&str; 6] = [
    "run.task_order=[0, 1]",
    "policy.steps_per_task=400",
    "policy.relabel_steps=100",
    "pipeline.collect_samples=10",
    "pipeline.noisy_evaluations=4",
    "pipeline.request_timeout_ms=500",
];

fn with_sets(cmd: &mut Command) -> &mut Command {
    for s in SETS {
        cmd.args(["--set", s]);
    }
    cmd
}

fn pendulum() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/pendulum.toml")
}

/// A process killed when the test ends, whatever happens.
struct Guard(Child);

impl Drop for Guard {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn spawn(cmd: &mut Command, log: &Path) -> Guard {
    Guard(
        cmd.stdin(Stdio::null())
            .stdout(std::fs::File::create(log.with_extension("out")).unwrap())
            .stderr(std::fs::File::create(log).unwrap())
            .spawn()
            .unwrap(),
    )
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// The resolved config file a remote sampler is given (what the run directory's config.toml
/// holds).
fn run_config(dir: &Path, extra: &[&str]) -> PathBuf {
    let mut cmd = Command::new(smtgps());
    with_sets(cmd.arg("config").arg("show").arg(pendulum()));
    for s in extra {
        cmd.args(["--set", s]);
    }
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let path = dir.join("run-config.toml");
    std::fs::write(&path, out.stdout).unwrap();
    path
}

/// A run of the short config and `extra` overrides in `domain` with one local sampler, into
/// `out`.
fn run_cmd(domain: &str, run: &str, out: &Path, extra: &[&str]) -> Command {
    let mut cmd = Command::new(smtgps());
    cmd.args(["--domain", domain, "run"])
        .arg(pendulum())
        .args(["--run", run, "--samplers", "1", "--out"])
        .arg(out);
    with_sets(&mut cmd);
    for s in extra {
        cmd.args(["--set", s]);
    }
    cmd
}

fn wait_for(mut child: Guard, limit: Duration, what: &str, log: &Path) -> std::process::ExitStatus {
    let start = Instant::now();
    loop {
        if let Some(s) = child.0.try_wait().unwrap() {
            return s;
        }
        assert!(
            start.elapsed() < limit,
            "{what} still runs after {} s: {}",
            limit.as_secs(),
            std::fs::read_to_string(log).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The run's status file, parsed (None while it is not there or half-written).
fn status(out: &Path) -> Option<serde_json::Value> {
    let text = std::fs::read_to_string(out.join("status.json")).ok()?;
    serde_json::from_str(&text).ok()
}

/// The remote samplers' rollouts in the run's status.
fn remote_rollouts(out: &Path) -> u64 {
    status(out)
        .and_then(|s| {
            s["workers"].as_array().map(|ws| {
                ws.iter()
                    .filter(|w| w["remote"].as_bool() == Some(true))
                    .map(|w| w["rollouts"].as_u64().unwrap_or(0))
                    .sum()
            })
        })
        .unwrap_or(0)
}

struct Setup {
    dir: PathBuf,
    extra: Vec<&'static str>,
    domain_a: String,
    run: String,
    reference: String,
    tunnel_a: Guard,
    tunnel_b: Guard,
    sampler_b: Guard,
}

/// The undisturbed one-sampler run's results (the short config with `extra`), then tunnels in
/// domains a and b and a sampler in domain b waiting for the run of domain a.
fn setup(name: &str, extra: &[&'static str]) -> Setup {
    let dir = scratch(name);
    let pid = std::process::id();
    let (a, b) = (format!("{name}-a{pid}"), format!("{name}-b{pid}"));
    let run = format!("{name}-{pid}");
    // The reference, in a domain of its own.
    let ref_out = dir.join("reference");
    let ref_log = dir.join("reference.log");
    let reference = spawn(
        &mut run_cmd(&format!("{name}-r{pid}"), &run, &ref_out, extra),
        &ref_log,
    );
    let s = wait_for(
        reference,
        Duration::from_secs(300),
        "the reference run",
        &ref_log,
    );
    assert!(
        s.success(),
        "{}",
        std::fs::read_to_string(&ref_log).unwrap()
    );
    let reference = std::fs::read_to_string(ref_out.join("results.csv")).unwrap();

    let port = free_port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let tunnel = |domain: &str, flag: &str, log: &str| {
        spawn(
            Command::new(smtgps())
                .args(["--domain", domain, "tunnel", "--run", &run, flag, &endpoint])
                .env("IOX2_LOG_LEVEL", "Info"),
            &dir.join(log),
        )
    };
    let tunnel_a = tunnel(&a, "--listen", "tunnel-a.log");
    let tunnel_b = tunnel(&b, "--connect", "tunnel-b.log");
    let config = run_config(&dir, extra);
    let sampler_b = spawn(
        Command::new(smtgps())
            .args(["--domain", &b, "sampler", "--run", &run, "--config"])
            .arg(&config)
            .arg("--out")
            .arg(dir.join("b")),
        &dir.join("sampler-b.log"),
    );
    Setup {
        dir,
        extra: extra.to_vec(),
        domain_a: a,
        run,
        reference,
        tunnel_a,
        tunnel_b,
        sampler_b,
    }
}

impl Setup {
    /// The run in domain a (spawned).
    fn start_run(&self, log: &Path) -> Guard {
        spawn(
            &mut run_cmd(&self.domain_a, &self.run, &self.dir.join("a"), &self.extra),
            log,
        )
    }

    /// Waits until the run's status shows rollouts of the remote sampler.
    fn wait_for_remote_work(&self, out: &Path) {
        let start = Instant::now();
        while remote_rollouts(out) == 0 {
            assert!(
                start.elapsed() < Duration::from_secs(120),
                "the remote sampler never worked:\n{}",
                self.logs()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    fn domain_a(&self) -> &str {
        &self.domain_a
    }
    fn run_name(&self) -> &str {
        &self.run
    }
    fn logs(&self) -> String {
        ["run.log", "tunnel-a.log", "tunnel-b.log", "sampler-b.log"]
            .iter()
            .map(|f| {
                format!(
                    "--- {f}\n{}",
                    std::fs::read_to_string(self.dir.join(f)).unwrap_or_default()
                )
            })
            .collect()
    }
}

#[test]
fn a_sampler_in_another_domain_serves_the_run_over_the_tunnel_and_changes_nothing() {
    let s = setup("serve", &[]);
    let out = s.dir.join("a");
    let log = s.dir.join("run.log");
    let job = s.start_run(&log);
    let status = wait_for(job, Duration::from_secs(300), "the run", &log);
    assert!(status.success(), "{}", s.logs());
    let results = std::fs::read_to_string(out.join("results.csv")).unwrap();
    assert_eq!(results, s.reference, "results differ with a remote sampler");
    let rollouts = remote_rollouts(&out);
    eprintln!("the remote sampler ran {rollouts} rollouts of the run");
    assert!(
        rollouts > 0,
        "the remote sampler did no work:\n{}",
        s.logs()
    );
    let text = Command::new(smtgps())
        .args([
            "--domain",
            s.domain_a(),
            "status",
            "--run",
            s.run_name(),
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&text.stdout);
    assert!(text.contains("(remote)"), "{text}");
    // The run's shutdown crosses the tunnel: the remote sampler exits by itself.
    let sampler_log = s.dir.join("sampler-b.log");
    let Setup { sampler_b, .. } = s;
    let st = wait_for(
        sampler_b,
        Duration::from_secs(20),
        "the remote sampler",
        &sampler_log,
    );
    assert!(
        st.success(),
        "{}",
        std::fs::read_to_string(&sampler_log).unwrap()
    );
}

#[test]
fn killing_the_remote_domains_tunnel_mid_run_leaves_the_results_unchanged() {
    // Long enough that the tunnel dies mid-run.
    let mut s = setup("cut", &["policy.steps_per_task=20000"]);
    let out = s.dir.join("a");
    let log = s.dir.join("run.log");
    let job = s.start_run(&log);
    s.wait_for_remote_work(&out);
    let _ = s.tunnel_b.0.kill();
    let _ = s.tunnel_b.0.wait();
    eprintln!(
        "killed domain b's tunnel after {} remote rollouts",
        remote_rollouts(&out)
    );
    let status = wait_for(job, Duration::from_secs(300), "the run", &log);
    assert!(status.success(), "{}", s.logs());
    let results = std::fs::read_to_string(out.join("results.csv")).unwrap();
    assert_eq!(results, s.reference, "results differ after the tunnel died");
    let _ = &s.tunnel_a;
}

#[test]
fn a_remote_sampler_rejoins_the_run_when_it_restarts() {
    // Four tasks: the run is surely mid-way once the remote sampler has worked.
    let s = setup(
        "rejoin",
        &["policy.steps_per_task=20000", "run.task_order=[0, 1, 2, 3]"],
    );
    let out = s.dir.join("a");
    let log = s.dir.join("run.log");
    let job = s.start_run(&log);
    s.wait_for_remote_work(&out);
    // A lost fitter restarts the run on a new epoch; the remote sampler rejoins it.
    let fitter = status(&out)
        .and_then(|st| {
            st["workers"].as_array().and_then(|ws| {
                ws.iter()
                    .find(|w| {
                        w["alive"] == true
                            && w["name"]
                                .as_str()
                                .is_some_and(|n| n.starts_with("smtgps-dynamics-fitter"))
                    })
                    .and_then(|w| w["pid"].as_u64())
            })
        })
        .expect("the fitter's pid");
    assert!(
        Command::new("kill")
            .args(["-9", &fitter.to_string()])
            .status()
            .unwrap()
            .success()
    );
    let status_end = wait_for(job, Duration::from_secs(300), "the run", &log);
    assert!(status_end.success(), "{}", s.logs());
    let run_log = std::fs::read_to_string(&log).unwrap();
    assert!(run_log.contains("restarting every worker"), "{run_log}");
    assert_eq!(
        run_log.matches("remote) joined the run").count(),
        2,
        "{}",
        s.logs()
    );
    let sampler = std::fs::read_to_string(s.dir.join("sampler-b.log")).unwrap();
    assert!(
        sampler.contains("rejoining it on its new epoch"),
        "{sampler}"
    );
    assert!(
        remote_rollouts(&out) > 0,
        "no remote work after the restart"
    );
    let results = std::fs::read_to_string(out.join("results.csv")).unwrap();
    assert_eq!(results, s.reference, "results differ after the restart");
}
