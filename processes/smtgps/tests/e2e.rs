//! End to end: the real `smtgps` binary spawns the real workers for a short pendulum run.
//!
//! `cargo test` of this package builds only `smtgps`; the workers are built next to it by
//! `cargo build --release --workspace` (or `cargo test --release --workspace`). Where they are
//! absent these tests print a notice and skip.

use smtgps_shared::local::rollout::{TaskEnv, TaskId};
use smtgps_shared::local::search::SearchKind;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

const WORKERS: [&str; 4] = [
    "smtgps-sampler",
    "smtgps-dynamics-fitter",
    "smtgps-ilqr",
    "smtgps-ewc-learner",
];

fn smtgps() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_smtgps"))
}

fn workers_present() -> bool {
    let dir = smtgps().parent().map(Path::to_path_buf).unwrap_or_default();
    let missing: Vec<_> = WORKERS.iter().filter(|w| !dir.join(w).is_file()).collect();
    if !missing.is_empty() {
        // In CI a skip would be a test that cannot fail: there the README's test command builds
        // the workers first, so their absence is an error.
        assert!(
            std::env::var_os("CI").is_none(),
            "worker binaries {missing:?} are not in {}: the test command must run `cargo build --release --workspace` first",
            dir.display()
        );
        eprintln!(
            "NOTICE: skipping: worker binaries {missing:?} are not in {}; run `cargo build --release --workspace` first",
            dir.display()
        );
    }
    missing.is_empty()
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("smtgps-e2e-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The shipped pendulum config, shortened: two tasks, short training.
fn short_config(dir: &Path) -> PathBuf {
    // The resolved shipped config (every key written out, as `smtgps config show` prints it).
    let (_, text) = smtgps_shared::config::Config::load_resolved(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/pendulum.toml"),
        &[],
    )
    .unwrap();
    write_replaced(
        text,
        "the resolved shipped config",
        dir.join("pendulum-short.toml"),
        &[
            ("task_order = [0, 1, 2, 3]", "task_order = [0, 1]"),
            ("steps_per_task = 4000", "steps_per_task = 400"),
            ("relabel_steps = 1000", "relabel_steps = 100"),
            ("collect_samples = 60", "collect_samples = 10"),
            ("noisy_evaluations = 50", "noisy_evaluations = 4"),
            ("request_timeout_ms = 2000", "request_timeout_ms = 200"),
            // Eq. 18 without the hold window's emphasis or precision term, so that gymnasium's
            // cost is exactly 2 × ours (below).
            ("final_multiplier = 20.0", "final_multiplier = 1.0"),
            ("hold_l1 = 1.0", "hold_l1 = 0.0"),
        ],
    )
}

/// `config` with training long enough (200,000 Adam steps) that a run is surely mid-way when a
/// test acts on it.
fn long_config(dir: &Path, config: &Path) -> PathBuf {
    let long = dir.join("pendulum-long.toml");
    let text = std::fs::read_to_string(config).unwrap();
    std::fs::write(
        &long,
        text.replace("steps_per_task = 400", "steps_per_task = 200000"),
    )
    .unwrap();
    long
}

/// The short config with `replace` applied (each `from` must be in it), written to `dir/file`.
fn short_variant(dir: &Path, file: &str, replace: &[(&str, &str)]) -> PathBuf {
    let text = std::fs::read_to_string(short_config(dir)).unwrap();
    write_replaced(text, "the short config", dir.join(file), replace)
}

/// `text` with `replace` applied (each `from` must be in it), written to `path`.
fn write_replaced(
    mut text: String,
    what: &str,
    path: PathBuf,
    replace: &[(&str, &str)],
) -> PathBuf {
    for (from, to) in replace {
        assert!(text.contains(from), "{from} is not in {what}");
        text = text.replace(from, to);
    }
    std::fs::write(&path, text).unwrap();
    path
}

/// [`spawn_run`] with stderr into `dir/<run_name>.log`, whose path is returned.
fn spawn_logged(config: &Path, run_name: &str, dir: &Path) -> (std::process::Child, PathBuf) {
    let log = dir.join(format!("{run_name}.log"));
    let child = spawn_run(
        config,
        run_name,
        dir,
        Stdio::from(std::fs::File::create(&log).unwrap()),
    );
    (child, log)
}

/// The piped stderr of `child`, line by line as it comes (`rx`) and whole at its end (`reader`).
fn stderr_lines(
    child: &mut std::process::Child,
) -> (
    std::sync::mpsc::Receiver<String>,
    std::thread::JoinHandle<String>,
) {
    let pipe = child.stderr.take().expect("stderr piped");
    let (tx, rx) = std::sync::mpsc::channel::<String>();
    let reader = std::thread::spawn(move || {
        use std::io::BufRead;
        let mut all = String::new();
        for line in std::io::BufReader::new(pipe).lines().map_while(Result::ok) {
            let _ = tx.send(line.clone());
            all.push_str(&line);
            all.push('\n');
        }
        all
    });
    (rx, reader)
}

/// `smtgps run <config> --run <name>` in the background, stdout discarded, stderr to `stderr`.
fn spawn_run(config: &Path, run_name: &str, cwd: &Path, stderr: Stdio) -> std::process::Child {
    let mut cmd = Command::new(smtgps());
    sigint_as_in_a_terminal(&mut cmd);
    cmd.arg("run")
        .arg(config)
        .args(["--run", run_name])
        .current_dir(cwd)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(stderr)
        .spawn()
        .unwrap()
}

/// Gives `cmd`'s process SIGINT's default action, as a command started from a terminal has it.
/// A test harness started in the background by a non-interactive shell inherits SIGINT
/// ignored, and an ignored signal stays ignored across exec: a Ctrl-C sent before the child
/// installs its handler would then be lost instead of ending it.
fn sigint_as_in_a_terminal(cmd: &mut Command) {
    use std::os::unix::process::CommandExt;
    // SAFETY: signal() is async-signal-safe, and nothing else runs between fork and exec.
    unsafe {
        cmd.pre_exec(|| {
            libc::signal(libc::SIGINT, libc::SIG_DFL);
            Ok(())
        });
    }
}

fn run(config: &Path, args: &[&str], cwd: &Path) -> Output {
    run_with(config, args, cwd, None)
}

fn run_with(config: &Path, args: &[&str], cwd: &Path, fault: Option<&str>) -> Output {
    let mut cmd = Command::new(smtgps());
    if let Some(f) = fault {
        cmd.env("SMTGPS_TEST_SAMPLER_FAULT", f);
    }
    cmd.arg("run")
        .arg(config)
        .args(args)
        .current_dir(cwd)
        .stdin(Stdio::null())
        .output()
        .unwrap()
}

/// Asserts that a command succeeded, showing its stderr otherwise.
fn assert_ran(o: &Output) {
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// Runs `config` in `dir` to its end as the run `e2e-<name>-<pid>`, asserting that it
/// succeeded, and returns that run name.
fn run_to_end(config: &Path, dir: &Path, name: &str) -> String {
    let run_name = format!("e2e-{name}-{}", std::process::id());
    assert_ran(&run(config, &["--run", &run_name], dir));
    run_name
}

/// Sends `signal` (`9`, `INT`, `TERM`, …) to `target` (a pid, or `-pgid` for a whole process
/// group) with kill(1); whether it succeeded.
fn kill(signal: &str, target: &str) -> bool {
    Command::new("kill")
        .args([format!("-{signal}").as_str(), "--", target])
        .status()
        .unwrap()
        .success()
}

/// `runs/<name>/results.csv` below `dir`, the results of a run of that name.
fn run_results(dir: &Path, name: &str) -> String {
    std::fs::read_to_string(dir.join("runs").join(name).join("results.csv")).unwrap()
}

/// The short pendulum config with one sampler of its own and a long enough training that a
/// sampler started by hand has time to join, written to `dir/file`.
fn one_sampler_variant(dir: &Path, file: &str) -> PathBuf {
    short_variant(
        dir,
        file,
        &[
            ("samplers = 2", "samplers = 1"),
            ("steps_per_task = 400", "steps_per_task = 10000"),
        ],
    )
}

/// `smtgps config show configs/pendulum.toml` prints the resolved config; run as it is, it gives
/// byte for byte the results of the full file every key of which the shipped config used to
/// write out (shared/tests/fixtures/pendulum-full.toml), and `--set` gives what editing the file
/// gives.
#[test]
fn the_shown_config_runs_to_the_results_of_the_full_file_it_replaced() {
    if !workers_present() {
        return;
    }
    let dir = scratch("config-show");
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let show = |args: &[&str]| {
        let o = Command::new(smtgps())
            .args(["config", "show"])
            .arg(repo.join("configs/pendulum.toml"))
            .args(args)
            .output()
            .unwrap();
        assert_ran(&o);
        String::from_utf8(o.stdout).unwrap()
    };
    let shown = dir.join("shown.toml");
    std::fs::write(&shown, show(&[])).unwrap();
    let pid = std::process::id();
    let results = |config: &Path, name: &str, extra: &[&str]| {
        let out = dir.join(name);
        let mut args = vec![
            "--run".to_string(),
            format!("e2e-{pid}-{name}"),
            "--out".into(),
        ];
        args.push(out.to_str().unwrap().to_string());
        args.extend(extra.iter().map(|s| s.to_string()));
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let o = run(config, &args, &dir);
        assert_ran(&o);
        std::fs::read(out.join("results.csv")).unwrap()
    };
    let full = repo.join("shared/tests/fixtures/pendulum-full.toml");
    assert_eq!(
        results(&shown, "shown", &[]),
        results(&full, "full", &[]),
        "the shown config's results.csv differs from the full file's"
    );
    // The run directory's config.toml is the resolved config, and a --set is one edit of it.
    let written = std::fs::read_to_string(dir.join("shown/config.toml")).unwrap();
    assert!(
        written.contains("\nheartbeat_ms = 100  # file\n"),
        "{written}"
    );
    let edited = write_replaced(
        std::fs::read_to_string(&full).unwrap(),
        "the full pendulum file",
        dir.join("edited.toml"),
        &[("task_order = [0, 1, 2, 3]", "task_order = [2]")],
    );
    assert_eq!(
        results(&shown, "set", &["--set", "run.task_order=[2]"]),
        results(&edited, "edited", &[]),
    );
    let written = std::fs::read_to_string(dir.join("set/config.toml")).unwrap();
    assert!(
        written.contains("\ntask_order = [2]  # --set\n"),
        "{written}"
    );
    // The DDPG baseline's own format is checked as such.
    let o = Command::new(smtgps())
        .args(["config", "check"])
        .arg(repo.join("configs/pendulum-ddpg.toml"))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success() && stdout.contains("the DDPG baseline"),
        "{stdout}"
    );
    let o = run(&shown, &["--set", "polcy.lr=1"], &dir);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && stderr.contains("did you mean `policy`?"),
        "{stderr}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn short_pendulum_run_writes_identical_results_with_one_and_three_samplers() {
    if !workers_present() {
        return;
    }
    let dir = scratch("samplers");
    let config = short_config(&dir);
    let pid = std::process::id();
    let start = Instant::now();
    let mut results = Vec::new();
    let mut first_stderr = String::new();
    // One sampler; three; three of which one drops every 4th rollout (re-requested after the
    // request timeout) and another dies after 6 rollouts (restarted; meanwhile its share goes
    // to the others).
    let faulty = "2:drop:4;1:exit:6";
    for (samplers, fault) in [("1", None), ("3", None), ("3", Some(faulty))] {
        let (csv, md, timings, stderr) = run_short_job(&config, &dir, pid, samplers, fault);
        check_hold_test_and_timings(&md, &timings, samplers);
        check_results_csv(&csv, &config);
        check_progress_and_faults(&md, &stderr, &timings, fault.is_some());
        if fault.is_none() {
            check_step_counts(&timings, &csv, &config);
        }
        if first_stderr.is_empty() {
            first_stderr = stderr;
        }
        results.push((csv, md));
    }
    assert_eq!(
        results[0], results[1],
        "one and three samplers must give identical results"
    );
    assert_eq!(
        results[0], results[2],
        "lost rollouts and a dead sampler must not change the results"
    );
    let cfg = smtgps_shared::config::Config::load(&config).unwrap();
    let mut env = smtgps_shared::method::experiment::make_env(&cfg).unwrap();
    check_local_rows_in_process(&cfg, env.as_mut(), &results[0].0);
    check_algorithm2_in_process(&cfg, env.dims(), &first_stderr, &results[0].0);
    eprintln!("three short runs in {:.1} s", start.elapsed().as_secs_f64());
    let _ = std::fs::remove_dir_all(&dir);
}

/// Runs the short config with `samplers` samplers (and the sampler `fault`, if any), checks
/// it succeeds and writes every file; returns its (results.csv, results.md, timings.md, stderr).
fn run_short_job(
    config: &Path,
    dir: &Path,
    pid: u32,
    samplers: &str,
    fault: Option<&str>,
) -> (String, String, String, String) {
    let tag = if fault.is_some() { "f" } else { "" };
    let run_name = format!("e2e-{pid}-s{samplers}{tag}");
    let out = dir.join(&run_name);
    let o = run_with(
        config,
        &[
            "--run",
            &run_name,
            "--samplers",
            samplers,
            "--out",
            out.to_str().unwrap(),
        ],
        dir,
        fault,
    );
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "smtgps run failed:\n{stderr}");
    for f in [
        "config.toml",
        "results.md",
        "results.csv",
        "timings.md",
        "learner-after-task1.bin",
        "learner-after-task2.bin",
    ] {
        assert!(out.join(f).is_file(), "{f} missing in {}", out.display());
    }
    let csv = std::fs::read_to_string(out.join("results.csv")).unwrap();
    let md = std::fs::read_to_string(out.join("results.md")).unwrap();
    let timings = std::fs::read_to_string(out.join("timings.md")).unwrap();
    (csv, md, timings, stderr.to_string())
}

/// Checks results.md's hold test has one row per shipped hold start, and timings.md names
/// the sampler count.
fn check_hold_test_and_timings(md: &str, timings: &str, samplers: &str) {
    // The hold test of the shipped [pipeline] hold_starts, one row per start.
    let hold = md
        .split("## Hold test")
        .nth(1)
        .expect("a hold-test section");
    assert_eq!(hold.matches("| [0.02, 0.0] |").count(), 1, "{md}");
    assert_eq!(hold.matches("| [-0.02, 0.0] |").count(), 1, "{md}");
    assert!(
        timings.contains(&format!("{samplers} sampler(s)")),
        "{timings}"
    );
}

/// Checks results.csv of the two-task short run: its rows, successful local controllers with
/// every sample succeeding, gymnasium's cost of the noisy rows, finite costs and errors.
fn check_results_csv(csv: &str, config: &Path) {
    let rows: Vec<Vec<&str>> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    // Task 0: local + 1 global + 1 noisy row; task 1: local + 2 global + 2 noisy rows.
    assert_eq!(rows.len(), 8, "{csv}");
    assert!(
        csv.starts_with("after_task,")
            && csv
                .lines()
                .next()
                .unwrap()
                .ends_with(",held,steps_search,steps_selection,steps_samples,steps_dm,steps_relabel,steps_evaluation")
    );
    assert!(rows.iter().all(|r| r.len() == 17), "{csv}");
    for r in rows.iter().filter(|r| r[3] == "global") {
        // Held implies the last state succeeds (the hold test includes it).
        assert!(r[10] == "no" || r[8] == "yes", "{csv}");
    }
    let locals: Vec<_> = rows.iter().filter(|r| r[3] == "local").collect();
    assert_eq!(locals.len(), 2, "{csv}");
    for r in &locals {
        assert_eq!(
            r[8], "yes",
            "the local controller of task {} must succeed: {csv}",
            r[1]
        );
        let n = smtgps_shared::config::Config::load(config)
            .unwrap()
            .ilqr()
            .samples;
        assert_eq!(r[5], format!("{n}/{n}"), "{csv}");
        // Its samples' mean gymnasium cost, beside our own.
        assert!(
            r[9].parse::<f64>().is_ok_and(|g| g.is_finite() && g > 0.0),
            "{csv}"
        );
    }
    assert_eq!(rows.iter().filter(|r| r[3] == "global").count(), 3, "{csv}");
    for r in rows.iter().filter(|r| r[3] == "global-noisy") {
        assert!(r[5].ends_with("/4"), "4 noisy rollouts per task: {csv}");
        // The pendulum reports gymnasium's cost: with w_x = 1, w_v = 0.1 and |u| ≤ 2 it is
        // twice Σ ℓ up to the torque term.
        let (cost, gym) = (r[6].parse::<f64>().unwrap(), r[9].parse::<f64>().unwrap());
        assert!((gym - 2.0 * cost).abs() < 1e-3 * cost + 1.0, "{csv}");
    }
    for r in &rows {
        for v in &r[6..8] {
            assert!(v.parse::<f64>().is_ok_and(f64::is_finite), "{csv}");
        }
    }
}

/// Checks timings.md's environment steps (counted in each process's simulators) against the
/// arithmetic of the config and the iterations results.csv reports, T − 1 steps a rollout:
/// - the local controllers: per task, its iterations × (N samples + the noiseless check), and
///   `collect_samples` more for D_m;
/// - relabelling: per task, `relabel_rounds` × (`relabel_rollouts` + the noiseless one);
/// - evaluation: after task j, each of tasks 1..j once noiselessly and `noisy_evaluations`
///   times, and the hold test's starts once each;
/// - the search and step selection: at least the cross-entropy search's population × rounds
///   per task (the step selection's rollouts come on top, as many as its ladder needs);
/// - rollouts re-requested after a timeout ran twice, and count twice.
fn check_step_counts(timings: &str, csv: &str, config: &Path) {
    let cfg = smtgps_shared::config::Config::load(config).unwrap();
    let phase = |name: &str| -> u64 {
        timings
            .lines()
            .find_map(|l| l.strip_prefix(&format!("| all | {name} | ")))
            .and_then(|v| v.trim_end_matches(" |").parse().ok())
            .unwrap_or_else(|| panic!("no steps of {name} in timings.md:\n{timings}"))
    };
    let steps = smtgps_shared::method::experiment::make_env(&cfg)
        .unwrap()
        .dims()
        .horizon as u64
        - 1;
    let (ilqr, policy, pipeline, search) = (cfg.ilqr(), cfg.policy(), cfg.pipeline(), cfg.search());
    let iterations: Vec<u64> = csv
        .lines()
        .filter(|l| l.split(',').nth(3) == Some("local"))
        .map(|l| l.split(',').nth(4).unwrap().parse().unwrap())
        .collect();
    let tasks = iterations.len() as u64;
    let noiseless = u64::from(ilqr.noiseless_success);
    let local: u64 = iterations
        .iter()
        .map(|k| k * (ilqr.samples as u64 + noiseless) + pipeline.collect_samples as u64)
        .sum();
    let relabel = tasks * policy.relabel_rounds as u64 * (policy.relabel_rollouts as u64 + 1);
    assert_eq!(phase("relabelling"), relabel * steps, "{timings}");
    let evaluated = tasks * (tasks + 1) / 2 * (1 + pipeline.noisy_evaluations as u64);
    let eval = evaluated + pipeline.hold_starts.len() as u64;
    // A rollout re-requested after the short config's 200 ms timeout was slow, not lost (no
    // fault here): the samplers ran it twice, and both runs count.
    let again: u64 = timings
        .split("Rollouts re-requested: ")
        .nth(1)
        .and_then(|t| t.split(';').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no re-request count in timings.md:\n{timings}"));
    assert_eq!(
        phase("local-controller-rollouts") + phase("evaluation"),
        (local + eval + again) * steps,
        "{timings}"
    );
    assert!(
        phase("local-controller-rollouts") >= local * steps,
        "{timings}"
    );
    assert!(phase("evaluation") >= eval * steps, "{timings}");
    let searched = match search.kind {
        SearchKind::Cem => tasks * (search.population * search.rounds * search.restarts) as u64,
        SearchKind::Model => tasks * (cfg.model().random_rollouts as u64 + 1),
        SearchKind::None => 0,
    };
    let search_steps = phase("search-and-step-selection");
    assert!(search_steps >= searched * steps, "{timings}");
    assert_eq!(search_steps % steps, 0, "whole rollouts: {timings}");

    // results.csv's per-task columns: each task's share of the same counts, to the config's
    // arithmetic, and summed over the tasks the workers' own totals.
    let per_task: Vec<(u64, [u64; 6])> = csv
        .lines()
        .filter(|l| l.split(',').nth(3) == Some("local"))
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            assert_eq!(f.len(), 17, "{l}");
            let n = |i: usize| -> u64 { f[i].parse().unwrap_or_else(|_| panic!("{l}")) };
            (n(4), [n(11), n(12), n(13), n(14), n(15), n(16)])
        })
        .collect();
    let mut sums = [0u64; 6];
    for (m, (k, s)) in per_task.iter().enumerate() {
        let [search_m, _selection, samples, dm, relabel_m, evaluation] = *s;
        let m = m as u64;
        assert!(
            samples >= k * (ilqr.samples as u64 + noiseless) * steps,
            "task {m}: {s:?}"
        );
        assert!(
            dm >= pipeline.collect_samples as u64 * steps,
            "task {m}: {s:?}"
        );
        assert_eq!(
            relabel_m,
            policy.relabel_rounds as u64 * (policy.relabel_rollouts as u64 + 1) * steps,
            "task {m}: {s:?}"
        );
        assert!(search_m >= searched / tasks * steps, "task {m}: {s:?}");
        assert!(
            evaluation >= (m + 1) * (1 + pipeline.noisy_evaluations as u64) * steps,
            "task {m}: {s:?}"
        );
        if again == 0 {
            assert_eq!(
                dm,
                pipeline.collect_samples as u64 * steps,
                "task {m}: {s:?}"
            );
            assert_eq!(
                samples,
                k * (ilqr.samples as u64 + noiseless) * steps,
                "task {m}: {s:?}"
            );
        }
        for (a, b) in sums.iter_mut().zip(s) {
            *a += b;
        }
    }
    assert_eq!(sums[0] + sums[1], search_steps, "{csv}\n{timings}");
    assert_eq!(
        sums[2] + sums[3],
        phase("local-controller-rollouts"),
        "{csv}\n{timings}"
    );
    assert_eq!(sums[4], phase("relabelling"), "{csv}\n{timings}");
    let hold = pipeline.hold_starts.len() as u64 * steps;
    assert_eq!(sums[5] + hold, phase("evaluation"), "{csv}\n{timings}");
}

/// The learned-model teacher (`configs/pendulum-model.toml`, made small): its search runs
/// for seconds on the ilqr worker, longer than the heartbeat timeout here, and the worker's
/// heartbeats go on meanwhile (no restart), the samplers wait for its controller without being
/// asked twice (no re-request, so no rollout runs twice), and every environment step is
/// counted to the config's arithmetic: the teacher's random and verifying rollouts, then the
/// local loop's N + 1 and D_m's rollouts, the relabelling and the evaluation.
#[test]
fn the_learned_model_teacher_keeps_its_worker_alive_and_counts_its_steps() {
    if !workers_present() {
        return;
    }
    let dir = scratch("model-teacher");
    let config = shipped_variant(
        &dir,
        "pendulum-model.toml",
        "model-small.toml",
        &[
            ("task_order = [0, 1, 2, 3]", "task_order = [0]"),
            ("heartbeat_timeout_ms = 5000", "heartbeat_timeout_ms = 1000"),
            ("steps_per_task = 4000", "steps_per_task = 300"),
            ("relabel_steps = 1000", "relabel_steps = 100"),
            ("noisy_evaluations = 50", "noisy_evaluations = 2"),
            ("cem_population = 300", "cem_population = 100"),
            ("cem_elites = 40", "cem_elites = 10"),
            ("starts = 48", "starts = 24"),
        ],
    );
    let out = dir.join("out");
    let o = run(
        &config,
        &[
            "--run",
            &format!("model-{}", std::process::id()),
            "--out",
            out.to_str().unwrap(),
        ],
        &dir,
    );
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    assert!(!stderr.contains("sent no heartbeat"), "{stderr}");
    let timings = std::fs::read_to_string(out.join("timings.md")).unwrap();
    let csv = std::fs::read_to_string(out.join("results.csv")).unwrap();
    assert!(timings.contains("Rollouts re-requested: 0;"), "{timings}");
    assert!(
        timings.contains("runs restarted (every worker, after a lost one): 0"),
        "{timings}"
    );
    // The teacher ran for longer than the heartbeat timeout (else the test shows nothing).
    let ilqr_ns: u64 = std::fs::read_to_string(out.join("compute-ilqr-0.txt"))
        .unwrap()
        .trim()
        .parse()
        .unwrap_or(0);
    assert!(ilqr_ns > 1_000_000_000, "the teacher took {ilqr_ns} ns");
    check_step_counts(&timings, &csv, &config);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Checks results.md has the policy's section, stderr the progress and noiseless lines, and,
/// under the sampler fault, the restart and the re-requests.
fn check_progress_and_faults(md: &str, stderr: &str, timings: &str, faulty: bool) {
    assert!(md.contains("## Global policy alone"), "{md}");
    // The retention matrix: a row per task, the scores and the local controllers' verdict.
    let retention = md
        .split("## Retention")
        .nth(1)
        .expect("a retention section");
    assert!(retention.contains("| 2 | `"), "{md}");
    assert!(
        retention.contains("lower triangle ") && retention.contains("BWT "),
        "{md}"
    );
    assert!(
        md.contains("the local controllers failed on 0 of 2 tasks"),
        "{md}"
    );
    assert!(
        stderr.contains("iteration 0"),
        "no progress line:\n{stderr}"
    );
    // The shipped `[ilqr] noiseless_success`: every iteration's noiseless rollout is run
    // and reported (the single-process loop below runs it too, and must agree).
    assert!(
        stderr.contains(", noiseless "),
        "no noiseless rollout reported:\n{stderr}"
    );
    if faulty {
        assert!(stderr.contains("restarted as smtgps-sampler 1"), "{stderr}");
        assert!(!timings.contains("samplers restarted: 0;"), "{timings}");
        assert!(!timings.contains("Rollouts re-requested: 0;"), "{timings}");
    }
}

/// Checks the processes reproduce the single-process loop exactly: every task's local row of
/// `csv` is the single-process solve's, same iterations, same costs.
fn check_local_rows_in_process(
    cfg: &smtgps_shared::config::Config,
    env: &mut dyn smtgps_sim::env::Environment,
    csv: &str,
) {
    for (task, &index) in cfg.run().task_order.iter().enumerate() {
        let cond = cfg.conditions()[index].clone();
        let cost = smtgps_shared::method::experiment::make_cost(cfg, &cond);
        let init = smtgps_shared::method::experiment::starting_controller(
            cfg,
            env,
            &cond,
            cfg.run().seed,
            task as u64,
        )
        .unwrap();
        let mut fresh =
            smtgps_shared::method::experiment::restarts(cfg, &cond, cfg.run().seed, task as u64);
        let r = smtgps_shared::local::ilqr::solve_condition_restarting(
            &mut TaskEnv {
                env,
                condition: &cond,
                cost: cost.as_ref(),
            },
            init,
            cfg.ilqr(),
            cfg.dynamics(),
            TaskId {
                run_seed: cfg.run().seed,
                task: task as u64,
            },
            &mut fresh,
            |_| {},
        )
        .unwrap();
        let last = r.iterations.last().unwrap();
        let row = format!(
            "{task},{task},{index},local,{},{}/{},{:.6},{:.6},yes",
            r.iterations.len(),
            last.successes,
            cfg.ilqr().samples,
            last.mean_cost,
            last.mean_goal_error
        );
        assert!(csv.contains(&row), "{row} not in\n{}", csv);
    }
}

/// Checks the whole of Algorithm 2 in one process (shared::method::inproc::run_algorithm2) prints the processes'
/// progress lines (`stderr`) and gives the policy's noiseless final errors of every row of
/// `csv`, to the digits results.csv prints.
fn check_algorithm2_in_process(
    cfg: &smtgps_shared::config::Config,
    d: smtgps_sim::env::Dims,
    stderr: &str,
    csv: &str,
) {
    let mut learner =
        smtgps_shared::policy::PolicyLearner::new(d.dx, d.du, cfg.policy().clone()).unwrap();
    let mut lines = Vec::new();
    let mut observer = |e: &smtgps_shared::method::observe::Event<'_>| lines.push(e.line());
    let outcomes = smtgps_shared::method::inproc::run_algorithm2(
        cfg,
        &mut learner,
        0,
        &mut observer,
        |_, _| {},
    )
    .unwrap();
    // Its progress lines are the processes' own, in the same order.
    let printed: Vec<&str> = stderr.lines().filter(|l| l.starts_with("task ")).collect();
    assert!(lines.len() > 4, "{lines:?}");
    assert_eq!(
        printed, lines,
        "the in-process progress lines against the processes'"
    );
    let global: Vec<(String, String, String)> = csv
        .lines()
        .map(|l| l.split(',').collect::<Vec<_>>())
        .filter(|f| f.len() > 10 && f[3] == "global")
        .map(|f| (f[0].to_string(), f[7].to_string(), f[10].to_string()))
        .collect();
    let mine: Vec<(String, String, String)> = outcomes
        .iter()
        .flat_map(|o| {
            o.policy.iter().map(move |(e, ok)| {
                let yes = if *ok { "yes" } else { "no" };
                (o.task.to_string(), format!("{e:.6}"), yes.to_string())
            })
        })
        .collect();
    assert!(!mine.is_empty());
    assert_eq!(
        global, mine,
        "the in-process Algorithm 2 against the processes"
    );
}

#[test]
fn a_bad_config_is_a_clear_error() {
    if !workers_present() {
        return;
    }
    let dir = scratch("badconfig");
    let config = short_config(&dir);
    let text = std::fs::read_to_string(&config)
        .unwrap()
        .replace("samplers = 2", "samplers = 0");
    std::fs::write(&config, text).unwrap();
    let o = run(
        &config,
        &["--run", &format!("e2e-{}-bad", std::process::id())],
        &dir,
    );
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        stderr.contains("pipeline.samplers") && stderr.contains("pendulum-short.toml"),
        "{stderr}"
    );
    let o = run(&dir.join("nope.toml"), &[], &dir);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("nope.toml"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn missing_worker_binaries_are_named_with_the_command_that_builds_them() {
    let dir = scratch("nobins");
    let lonely = dir.join("smtgps");
    std::fs::copy(smtgps(), &lonely).unwrap();
    let config = short_config(&dir);
    let o = Command::new(&lonely)
        .arg("run")
        .arg(&config)
        .current_dir(&dir)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(stderr.contains("smtgps-sampler"), "{stderr}");
    assert!(
        stderr.contains("cargo build --release --workspace"),
        "{stderr}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_killed_run_leaves_nothing_that_stops_the_next_one() {
    if !workers_present() {
        return;
    }
    let dir = scratch("killed");
    let config = short_config(&dir);
    let run_name = format!("e2e-{}-killed", std::process::id());
    let mut child = spawn_run(&config, &run_name, &dir, Stdio::null());
    std::thread::sleep(Duration::from_millis(400));
    child.kill().unwrap(); // SIGKILL: no clean-up, the workers are orphaned
    child.wait().unwrap();
    // The orphaned workers notice and exit; the next run of the same name cleans up and runs.
    let o = run(&config, &["--run", &run_name], &dir);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    let csv = run_results(&dir, &run_name);
    assert_eq!(csv.lines().count(), 9, "{csv}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The processes the supervisor `pid` has spawned (its main thread's children), if `/proc`
/// tells.
fn children(pid: u32) -> Option<Vec<u32>> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/task/{pid}/children")).ok()?;
    Some(
        text.split_whitespace()
            .filter_map(|p| p.parse().ok())
            .collect(),
    )
}

/// When an attempt sends its Ctrl-C.
#[derive(Debug, Clone, Copy)]
enum Interrupt {
    /// This long after `smtgps run` was spawned.
    AfterSpawn(u64),
    /// This long after the first worker process appeared (the workers are opening the run's
    /// services and sending their first heartbeats).
    AfterWorkers(u64),
}

/// Ctrl-C at any moment of start-up — right after the spawn, while the services are created,
/// while the workers open them and send their first heartbeats — stops the run within seconds,
/// stops every worker, and leaves nothing that stops the next start of the same run name.
#[test]
fn ctrl_c_during_start_up_leaves_nothing_that_stops_the_next_run() {
    use std::os::unix::process::ExitStatusExt;
    if !workers_present() {
        return;
    }
    let dir = scratch("ctrlc-startup");
    let config = short_config(&dir);
    let run_name = format!("e2e-{}-ctrlc-startup", std::process::id());
    let can_see_workers = children(std::process::id()).is_some();
    if !can_see_workers {
        eprintln!("NOTICE: /proc/<pid>/task/<pid>/children is unreadable: only timed Ctrl-Cs");
    }
    let mut when: Vec<Interrupt> = [0, 150, 300].map(Interrupt::AfterSpawn).to_vec();
    if can_see_workers {
        // The workers open the run's services over the next ~100-150 ms. Before the fix, a
        // Ctrl-C in that window left a service half-created about one time in four: 12 tries
        // make the bug all but certain to show.
        when.extend((0..=110).step_by(10).map(Interrupt::AfterWorkers));
    }
    // Every attempt uses the same run name, so each one also checks that the one before left
    // nothing behind (a half-created service made the next start hang ~25 s, then fail).
    for w in when {
        let mut child = spawn_run(&config, &run_name, &dir, Stdio::piped());
        let pid = child.id();
        let mut workers = Vec::new();
        match w {
            Interrupt::AfterSpawn(ms) => {
                std::thread::sleep(Duration::from_millis(ms));
                workers = children(pid).unwrap_or_default();
            }
            Interrupt::AfterWorkers(ms) => {
                // Start-up takes ~0.1 s; a start stuck on what the attempt before left does not
                // spawn any worker.
                let deadline = Instant::now() + Duration::from_secs(10);
                while workers.is_empty() {
                    workers = children(pid).unwrap_or_default();
                    let exited = matches!(child.try_wait(), Ok(Some(_)));
                    if exited || Instant::now() >= deadline {
                        let _ = child.kill();
                        let o = child.wait_with_output().unwrap();
                        panic!(
                            "{w:?}: no worker spawned (the attempt before left the run name \
                             unusable?):\n{}",
                            String::from_utf8_lossy(&o.stderr)
                        );
                    }
                    std::thread::sleep(Duration::from_millis(1));
                }
                std::thread::sleep(Duration::from_millis(ms));
                workers.extend(children(pid).unwrap_or_default());
            }
        }
        assert!(kill("INT", &pid.to_string()));
        let sent = Instant::now();
        let o = child.wait_with_output().unwrap();
        let took = sent.elapsed();
        let stderr = String::from_utf8_lossy(&o.stderr);
        // A Ctrl-C right after the spawn may come before the handler is installed (before
        // anything is created): then the signal itself ends the process.
        const SIGINT: i32 = 2;
        let by_signal = matches!(w, Interrupt::AfterSpawn(0)) && o.status.signal() == Some(SIGINT);
        assert!(
            by_signal || (!o.status.success() && stderr.contains("interrupted")),
            "Ctrl-C {w:?} ({:?}):\n{stderr}",
            o.status
        );
        assert!(
            took < Duration::from_secs(5),
            "Ctrl-C {w:?}: exited after {took:?}:\n{stderr}"
        );
        assert!(
            !stderr.contains("did not exit on Shutdown") && !stderr.contains("half-created"),
            "Ctrl-C {w:?}:\n{stderr}"
        );
        let left: Vec<_> = workers
            .iter()
            .filter(|p| Path::new(&format!("/proc/{p}")).exists())
            .collect();
        assert!(
            left.is_empty(),
            "Ctrl-C {w:?}: workers {left:?} outlived the supervisor"
        );
    }
    // And the same run name runs to the end.
    let o = run(&config, &["--run", &run_name], &dir);
    assert_ran(&o);
    let csv = run_results(&dir, &run_name);
    assert_eq!(csv.lines().count(), 9, "{csv}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn ctrl_c_shuts_every_worker_down_cleanly() {
    signal_mid_run_shuts_every_worker_down_cleanly("INT", false);
}

/// What `docker stop`, systemd and `kill -- -PGID` send: SIGTERM to the whole process group.
#[test]
fn sigterm_to_the_process_group_shuts_every_worker_down_cleanly() {
    signal_mid_run_shuts_every_worker_down_cleanly("TERM", true);
}

fn signal_mid_run_shuts_every_worker_down_cleanly(signal: &str, to_group: bool) {
    use std::os::unix::process::CommandExt;
    if !workers_present() {
        return;
    }
    let dir = scratch(&format!("sig{signal}"));
    let config = short_config(&dir);
    // Long training, so that Ctrl-C surely comes mid-run (it also interrupts the training).
    let long = long_config(&dir, &config);
    let run_name = format!("e2e-{}-sig{signal}", std::process::id());
    let mut child = Command::new(smtgps())
        .arg("run")
        .arg(&long)
        .args(["--run", &run_name])
        .current_dir(&dir)
        .stdin(Stdio::null())
        .stderr(Stdio::piped())
        // Its own process group, so that a signal to the group reaches it and its workers only.
        .process_group(0)
        .spawn()
        .unwrap();
    // Interrupt once training has started, so that the interruption is mid-run (Ctrl-C during
    // start-up has its own test above).
    let (rx, reader) = stderr_lines(&mut child);
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(line) if line.contains("training the global policy") => break,
            Ok(_) => {}
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => break,
        }
        assert!(Instant::now() < deadline, "training never started");
    }
    std::thread::sleep(Duration::from_millis(100));
    let target = if to_group {
        format!("-{}", child.id())
    } else {
        child.id().to_string()
    };
    assert!(kill(signal, &target));
    let start = Instant::now();
    let status = child.wait().unwrap();
    let stderr = reader.join().unwrap();
    let o = std::process::Output {
        status,
        stdout: Vec::new(),
        stderr: stderr.clone().into_bytes(),
    };
    assert!(start.elapsed() < Duration::from_secs(10), "{stderr}");
    assert!(!o.status.success(), "{stderr}");
    assert!(stderr.contains("interrupted"), "{stderr}");
    // 128 + the signal's number, as shells expect.
    let code = match signal {
        "INT" => 130,
        "TERM" => 143,
        other => panic!("no exit status known for SIG{other}"),
    };
    assert_eq!(o.status.code(), Some(code), "{stderr}");
    assert!(
        !stderr.contains("killed"),
        "a worker did not exit on Shutdown:\n{stderr}"
    );
    // No process of the run is left.
    let listed = Command::new(smtgps()).arg("list").output().unwrap();
    let listed = String::from_utf8_lossy(&listed.stdout);
    assert!(!listed.contains(&format!("{run_name}\t")), "{listed}");
    // The interrupted run's results say so.
    let run_dir = dir.join("runs").join(&run_name);
    let md = std::fs::read_to_string(run_dir.join("results.md")).unwrap();
    assert!(md.contains("The run stopped before its end"), "{md}");
    // Nothing of the run is left: the same run name starts again at once, in a clean directory
    // (the interrupted run's files moved to previous-1, not mixed in).
    let o = run(&config, &["--run", &run_name], &dir);
    assert_ran(&o);
    let md = std::fs::read_to_string(run_dir.join("results.md")).unwrap();
    assert!(!md.contains("stopped before its end"), "{md}");
    let old = std::fs::read_to_string(run_dir.join("previous-1").join("results.md")).unwrap();
    assert!(old.contains("stopped before its end"), "{old}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn list_and_status_show_a_live_run_and_then_its_end() {
    if !workers_present() {
        return;
    }
    let dir = scratch("list");
    let config = short_config(&dir);
    let run_name = format!("e2e-list-{}", std::process::id());
    let mut child = spawn_run(&config, &run_name, &dir, Stdio::null());
    let list = || {
        let o = Command::new(smtgps()).arg("list").output().unwrap();
        assert!(o.status.success());
        String::from_utf8_lossy(&o.stdout).to_string()
    };
    let start = Instant::now();
    let mut seen = String::new();
    while start.elapsed() < Duration::from_secs(20) {
        let out = list();
        if let Some(line) = out
            .lines()
            .find(|l| l.starts_with(&format!("{run_name}\t")))
        {
            // Every process registers its node on its own schedule: wait for all of them
            // (a loaded machine registered the ilqr last), then check them below.
            seen = line.to_string();
            let all = [
                "supervisor-0",
                "dynamics-fitter-0",
                "ilqr-0",
                "ewc-learner-0",
                "sampler-1",
            ];
            if all.iter().all(|p| line.contains(p)) {
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(
        seen.contains("supervisor-0")
            && seen.contains("dynamics-fitter-0")
            && seen.contains("ilqr-0"),
        "the run never showed all its processes: {seen:?}"
    );
    // Its pids are live processes.
    for pid in seen.split('(').skip(1).filter_map(|p| p.split(')').next()) {
        assert!(Path::new(&format!("/proc/{pid}")).exists(), "{seen}");
    }
    let status = || {
        let o = Command::new(smtgps())
            .args(["status", "--run", &run_name])
            .current_dir(&dir)
            .output()
            .unwrap();
        String::from_utf8_lossy(&o.stdout).to_string()
    };
    let shows_workers =
        |s: &str| s.contains(": running") && s.contains("smtgps-sampler 1") && s.contains("ms ago");
    let mut live = status();
    while !shows_workers(&live) && start.elapsed() < Duration::from_secs(20) {
        std::thread::sleep(Duration::from_millis(50));
        live = status();
    }
    assert!(shows_workers(&live), "{live}");
    assert!(child.wait().unwrap().success());
    let done = status();
    assert!(
        done.contains(": finished") && done.contains("task 2/2"),
        "{done}"
    );
    assert!(
        !list().contains(&format!("{run_name}\t")),
        "the ended run is still listed"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn of_two_runs_of_one_name_started_together_the_second_is_refused_every_time() {
    if !workers_present() {
        return;
    }
    let dir = scratch("twice");
    let config = short_config(&dir);
    // Long training, so that the run that starts is still running when the other is refused.
    let long = long_config(&dir, &config);
    let run_name = format!("e2e-{}-twice", std::process::id());
    for attempt in 0..20 {
        let mut pair: Vec<_> = (0..2)
            .map(|_| spawn_run(&long, &run_name, &dir, Stdio::piped()))
            .collect();
        // Wait for one of them to end: it must be a refusal.
        let deadline = Instant::now() + Duration::from_secs(20);
        let refused = loop {
            if let Some(i) = (0..2).find(|&i| matches!(pair[i].try_wait(), Ok(Some(_)))) {
                break i;
            }
            assert!(
                Instant::now() < deadline,
                "attempt {attempt}: neither was refused"
            );
            std::thread::sleep(Duration::from_millis(10));
        };
        let out = pair.remove(refused).wait_with_output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && stderr.contains("is already running"),
            "attempt {attempt}: {stderr}"
        );
        // The other one runs: stop it.
        let mut other = pair.remove(0);
        assert!(
            matches!(other.try_wait(), Ok(None)),
            "attempt {attempt}: the other run ended too"
        );
        assert!(kill("INT", &other.id().to_string()));
        let _ = other.wait();
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_run_resumed_from_its_checkpoint_ends_with_the_uninterrupted_results() {
    if !workers_present() {
        return;
    }
    let dir = scratch("resume");
    let config = short_config(&dir);
    let pid = std::process::id();
    let (full, cut) = (dir.join("full"), dir.join("cut"));
    let full_name = format!("e2e-{pid}-full");
    let o = run(
        &config,
        &["--run", &full_name, "--out", full.to_str().unwrap()],
        &dir,
    );
    assert_ran(&o);
    // The run as the supervisor's death between tasks 1 and 2 leaves it: task 1's checkpoint
    // and results rows, nothing of task 2.
    std::fs::create_dir_all(&cut).unwrap();
    for f in ["config.toml", "learner-after-task1.bin"] {
        std::fs::copy(full.join(f), cut.join(f)).unwrap();
    }
    let csv = std::fs::read_to_string(full.join("results.csv")).unwrap();
    let task1: String = csv
        .lines()
        .enumerate()
        .filter(|(i, l)| *i == 0 || l.starts_with("0,"))
        .map(|(_, l)| format!("{l}\n"))
        .collect();
    std::fs::write(cut.join("results.csv"), &task1).unwrap();
    let cut_name = format!("e2e-{pid}-cut");
    let args = [
        "--run",
        &cut_name,
        "--out",
        cut.to_str().unwrap(),
        "--resume",
    ];
    let o = run(&config, &args, &dir);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    assert!(stderr.contains("resuming"), "{stderr}");
    for f in ["results.csv", "results.md", "learner-after-task2.bin"] {
        assert_eq!(
            std::fs::read(full.join(f)).unwrap(),
            std::fs::read(cut.join(f)).unwrap(),
            "{f} differs from the uninterrupted run's"
        );
    }
    // A truncated checkpoint is refused, naming it, and nothing is touched.
    std::fs::remove_file(cut.join("learner-after-task2.bin")).unwrap();
    let bytes = std::fs::read(cut.join("learner-after-task1.bin")).unwrap();
    std::fs::write(
        cut.join("learner-after-task1.bin"),
        &bytes[..bytes.len() / 2],
    )
    .unwrap();
    let before = std::fs::read(cut.join("results.csv")).unwrap();
    let o = run(&config, &args, &dir);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{stderr}");
    assert!(
        stderr.contains("learner-after-task1.bin") && stderr.contains("truncated"),
        "{stderr}"
    );
    assert_eq!(std::fs::read(cut.join("results.csv")).unwrap(), before);
    let _ = std::fs::remove_dir_all(&dir);
}

/// `smtgps sampler --run NAME` started by hand joins a running job: the supervisor takes it into
/// the pool, a second joiner killed with `kill -9` costs only speed, and the results equal the
/// undisturbed run's byte for byte.
#[test]
fn samplers_started_by_hand_join_a_running_job_and_may_be_killed() {
    if !workers_present() {
        return;
    }
    let dir = scratch("attach");
    let config = one_sampler_variant(&dir, "pendulum-attach.toml");
    let pid = std::process::id();
    let alone = run_to_end(&config, &dir, "alone");

    let joined = format!("e2e-joined-{pid}");
    let (mut job, log) = spawn_logged(&config, &joined, &dir);
    let start = Instant::now();
    let status_path = dir.join("runs").join(&joined).join("status.json");
    while !std::fs::read_to_string(&status_path).is_ok_and(|s| s.contains("iteration 1")) {
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "the run never reached iteration 1"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let sampler = |name: &str| {
        Command::new(smtgps())
            .args(["sampler", "--run", name])
            .current_dir(&dir)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    let kept = sampler(&joined);
    let mut killed = sampler(&joined);
    let joined_twice = || {
        std::fs::read_to_string(&log)
            .unwrap_or_default()
            .matches("attached) joined the run")
            .count()
            == 2
    };
    while !joined_twice() {
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "the samplers never joined:\n{}",
            std::fs::read_to_string(&log).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    killed.kill().unwrap(); // SIGKILL
    killed.wait().unwrap();
    assert!(job.wait().unwrap().success());
    let stderr = std::fs::read_to_string(&log).unwrap();
    // The killed one is noticed (its process is gone); the kept one exits with the run.
    assert!(stderr.contains("attached) is gone"), "{stderr}");
    let kept = kept.wait_with_output().unwrap();
    assert!(
        kept.status.success(),
        "{}",
        String::from_utf8_lossy(&kept.stderr)
    );
    assert!(
        String::from_utf8_lossy(&kept.stderr).contains("joining run"),
        "{}",
        String::from_utf8_lossy(&kept.stderr)
    );
    let csv = |name: &str| run_results(&dir, name);
    assert_eq!(
        csv(&alone),
        csv(&joined),
        "joining samplers changed the results"
    );
    // A run that is over refuses a joiner, with the reason.
    let late = Command::new(smtgps())
        .args(["sampler", "--run", &joined])
        .current_dir(&dir)
        .output()
        .unwrap();
    assert!(!late.status.success());
    let why = String::from_utf8_lossy(&late.stderr);
    assert!(why.contains("is not running (finished)"), "{why}");
    let _ = std::fs::remove_dir_all(&dir);
}

use fault_schedule::reached;

#[test]
fn a_sampler_started_by_hand_rejoins_the_run_when_it_restarts() {
    if !workers_present() {
        return;
    }
    let dir = scratch("rejoin");
    let config = one_sampler_variant(&dir, "pendulum-rejoin.toml");
    let pid = std::process::id();
    let calm = run_to_end(&config, &dir, "rejoin-calm");

    let name = format!("e2e-rejoin-{pid}");
    let (mut job, log) = spawn_logged(&config, &name, &dir);
    let status = dir.join("runs").join(&name).join("status.json");
    let _ = worker_pid(&status, "smtgps-sampler 0", |s| s.contains("iteration 1"));
    let sampler_log = dir.join("rejoin-sampler.log");
    let mut sampler = Command::new(smtgps())
        .args(["sampler", "--run", &name])
        .current_dir(&dir)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&sampler_log).unwrap())
        .spawn()
        .unwrap();
    let joins = || {
        std::fs::read_to_string(&log)
            .unwrap_or_default()
            .matches("attached) joined the run")
            .count()
    };
    let start = Instant::now();
    while joins() < 1 {
        assert!(start.elapsed() < Duration::from_secs(30), "never joined");
        std::thread::sleep(Duration::from_millis(10));
    }
    // A lost fitter restarts the run on a new epoch: the attached sampler rejoins it.
    let fitter = worker_pid(&status, "smtgps-dynamics-fitter", |_| true);
    assert!(kill("9", &fitter.to_string()));
    while joins() < 2 {
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "the attached sampler did not rejoin:\n{}\n{}",
            std::fs::read_to_string(&log).unwrap_or_default(),
            std::fs::read_to_string(&sampler_log).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    assert!(job.wait().unwrap().success());
    let stderr = std::fs::read_to_string(&log).unwrap();
    assert!(stderr.contains("restarting every worker"), "{stderr}");
    assert!(sampler.wait().unwrap().success(), "the sampler failed");
    let said = std::fs::read_to_string(&sampler_log).unwrap();
    assert!(said.contains("rejoining it on its new epoch"), "{said}");
    // It worked in the new epoch (the status lists the new supervisor's workers only).
    let end: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&status).unwrap()).unwrap();
    let rollouts: u64 = end["workers"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|w| w["name"].as_str().is_some_and(|n| n.contains("attached")))
        .map(|w| w["rollouts"].as_u64().unwrap_or(0))
        .sum();
    eprintln!("the rejoined sampler ran {rollouts} rollouts after the restart");
    assert!(rollouts > 0, "{end}");
    let csv = |name: &str| run_results(&dir, name);
    assert_eq!(csv(&calm), csv(&name), "the restart changed the results");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The pid of `worker` (e.g. "smtgps-dynamics-fitter") in a run's `status.json` once `ready`
/// holds for the file's text.
fn worker_pid(status: &Path, worker: &str, ready: impl Fn(&str) -> bool) -> u32 {
    let start = Instant::now();
    loop {
        let text = std::fs::read_to_string(status).unwrap_or_default();
        if ready(&text)
            && let Ok(v) = serde_json::from_str::<serde_json::Value>(&text)
            && let Some(pid) = v["workers"].as_array().and_then(|ws| {
                ws.iter()
                    .filter(|w| w["alive"] == true)
                    .find(|w| w["name"].as_str().is_some_and(|n| n.starts_with(worker)))
                    .and_then(|w| w["pid"].as_u64())
            })
        {
            return pid as u32;
        }
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "{worker} never showed in {}: {text}",
            status.display()
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Whether the run directory's `results.csv` holds task `task`'s rows (1-based): the task is
/// reported, which comes after the next task's local loop (its S-step runs beside that loop).
fn reported(run_dir: &Path, task: usize) -> bool {
    let prefix = format!("{},", task - 1);
    std::fs::read_to_string(run_dir.join("results.csv"))
        .is_ok_and(|t| t.lines().any(|l| l.starts_with(&prefix)))
}

/// `kill -9` of a fixed worker (here the dynamics-fitter in task 1, then the ewc-learner once
/// task 1 is reported, training task 2, then the restarted run's ilqr in task 2) restarts every
/// worker and resumes the run after its last reported task: the run ends with the results of an
/// undisturbed run, byte for byte.
#[test]
fn a_killed_fitter_learner_or_ilqr_restarts_the_run_with_the_undisturbed_results() {
    if !workers_present() {
        return;
    }
    let dir = scratch("recover");
    let config = short_variant(
        &dir,
        "pendulum-recover.toml",
        &[("steps_per_task = 400", "steps_per_task = 5000")],
    );
    let pid = std::process::id();
    let calm = run_to_end(&config, &dir, "calm");

    let hit = format!("e2e-hit-{pid}");
    let (mut job, log) = spawn_logged(&config, &hit, &dir);
    let status = dir.join("runs").join(&hit).join("status.json");
    let fitter = worker_pid(&status, "smtgps-dynamics-fitter", |s| reached(s, 1, 2));
    assert!(kill("9", &fitter.to_string()));
    let hit_dir = dir.join("runs").join(&hit);
    let learner = worker_pid(&status, "smtgps-ewc-learner", |_| reported(&hit_dir, 1));
    let old_ilqr = worker_pid(&status, "smtgps-ilqr", |_| true);
    assert!(kill("9", &learner.to_string()));
    // Then the ilqr of the restarted run, in task 2.
    let start = Instant::now();
    while !std::fs::read_to_string(&log)
        .unwrap_or_default()
        .contains("resuming after task 1")
    {
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "no restart after the learner"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    let ilqr = loop {
        let pid = worker_pid(&status, "smtgps-ilqr", |s| {
            s.contains("task 2/2 (condition 1) iteration")
        });
        if pid != old_ilqr {
            break pid;
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    assert!(kill("9", &ilqr.to_string()));
    assert!(
        job.wait().unwrap().success(),
        "{}",
        std::fs::read_to_string(&log).unwrap()
    );
    let stderr = std::fs::read_to_string(&log).unwrap();
    assert!(
        stderr.contains("restarting every worker (restart 1 of 3)")
            && stderr.contains("starting again from the first task"),
        "{stderr}"
    );
    assert!(
        stderr.contains("restarting every worker (restart 2 of 3)")
            && stderr.contains("resuming after task 1 from"),
        "{stderr}"
    );
    assert!(
        stderr.contains("smtgps-ilqr")
            && stderr.contains("restarting every worker (restart 3 of 3)"),
        "{stderr}"
    );
    let run_dir = |name: &str| dir.join("runs").join(name);
    for f in ["results.csv", "results.md"] {
        assert_eq!(
            std::fs::read_to_string(run_dir(&calm).join(f)).unwrap(),
            std::fs::read_to_string(run_dir(&hit).join(f)).unwrap(),
            "{f}: the restarts changed the results"
        );
    }
    let timings = std::fs::read_to_string(run_dir(&hit).join("timings.md")).unwrap();
    assert!(
        timings.contains("runs restarted (every worker, after a lost one): 3"),
        "{timings}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// `smtgps tap --run NAME ...` in the background (it waits up to 20 s for the run to start),
/// its stdout and stderr piped.
fn spawn_tap(run_name: &str, out: &Path, channels: &[&str], cwd: &Path) -> std::process::Child {
    Command::new(smtgps())
        .args(["tap", "--run", run_name, "--wait", "20", "-o"])
        .arg(out)
        .args(channels)
        .current_dir(cwd)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// The text a finished child printed: (success, stdout, stderr).
fn finished(child: std::process::Child) -> (bool, String, String) {
    let o = child.wait_with_output().unwrap();
    (
        o.status.success(),
        String::from_utf8_lossy(&o.stdout).to_string(),
        String::from_utf8_lossy(&o.stderr).to_string(),
    )
}

/// `smtgps tap` records a whole run into a finished MCAP file and exits by itself when the
/// run ends; a second tap interrupted with SIGINT mid-run leaves a finished, readable file too;
/// `smtgps mcap info` reads both; and the run's results equal the same run's without a tap.
#[test]
fn a_tap_records_a_run_into_an_mcap_file_and_changes_nothing() {
    if !workers_present() {
        return;
    }
    let dir = scratch("tap");
    let config = short_config(&dir);
    let pid = std::process::id();
    let start = Instant::now();
    // The same run without a tap.
    let plain = dir.join("untapped");
    let o = run(
        &config,
        &[
            "--run",
            &format!("e2e-{pid}-untapped"),
            "--out",
            plain.to_str().unwrap(),
        ],
        &dir,
    );
    assert_ran(&o);

    // Two taps started first (they wait for the run), then the run.
    let run_name = format!("e2e-{pid}-tapped");
    let (full, cut) = (dir.join("full.mcap"), dir.join("cut.mcap"));
    let tapped = run_tapped(&config, &dir, &run_name, &full, &cut);

    // The tap changed nothing.
    assert_eq!(
        std::fs::read(plain.join("results.csv")).unwrap(),
        std::fs::read(tapped.join("results.csv")).unwrap(),
        "a tapped run's results.csv differs from the untapped run's"
    );

    let cfg = smtgps_shared::config::Config::load(&config).unwrap();
    let csv = std::fs::read_to_string(tapped.join("results.csv")).unwrap();
    let rollouts = rollouts_of_run(&cfg, &csv);
    let trajectories = check_recorded_rollouts(&full, &run_name, &cfg, rollouts);
    check_mcap_info(&full, &cut, &run_name, trajectories);
    check_training_overlaps_the_next_task(&full, &run_name);
    eprintln!("tap test in {:.1} s", start.elapsed().as_secs_f64());
    let _ = std::fs::remove_dir_all(&dir);
}

/// Starts a tap of every channel into `full` and one of three channels into `cut` (they wait
/// for the run), then the run `run_name` of `config`; SIGINTs the second tap mid-run and
/// checks both taps end well; returns the run's output folder.
fn run_tapped(config: &Path, dir: &Path, run_name: &str, full: &Path, cut: &Path) -> PathBuf {
    let tap_all = spawn_tap(run_name, full, &["--all"], dir);
    let tap_cut = spawn_tap(
        run_name,
        cut,
        &["--channels", "trajectory,heartbeat,control"],
        dir,
    );
    let tapped = dir.join("tapped");
    let mut child = Command::new(smtgps())
        .arg("run")
        .arg(config)
        .args(["--run", run_name, "--out", tapped.to_str().unwrap()])
        .current_dir(dir)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let (rx, reader) = stderr_lines(&mut child);
    interrupt_tap_when_training(&rx, tap_cut);
    assert!(
        child.wait().unwrap().success(),
        "{}",
        reader.join().unwrap()
    );
    wait_for_tap_to_end(tap_all);
    tapped
}

/// Mid-run (task 1's training, seen in the run's stderr lines `rx`), SIGINTs `tap_cut` and
/// checks it ends well, saying it was interrupted.
fn interrupt_tap_when_training(
    rx: &std::sync::mpsc::Receiver<String>,
    tap_cut: std::process::Child,
) {
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(line) if line.contains("training the global policy") => break,
            Ok(_) | Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
                panic!("the run ended before training")
            }
        }
        assert!(Instant::now() < deadline, "training never started");
    }
    assert!(kill("INT", &tap_cut.id().to_string()));
    let (ok, cut_out, cut_err) = finished(tap_cut);
    assert!(ok, "the interrupted tap failed:\n{cut_err}");
    assert!(cut_out.contains("(interrupted)"), "{cut_out}");
}

/// Checks the tap of every channel exits by itself once the run's processes are gone, well,
/// saying the run ended, what it lost and that it recorded all 10 channels.
fn wait_for_tap_to_end(mut tap_all: std::process::Child) {
    // The first tap exits by itself once the run's processes are gone.
    let ended = Instant::now();
    while tap_all.try_wait().unwrap().is_none() {
        if ended.elapsed() > Duration::from_secs(10) {
            let _ = tap_all.kill();
            panic!("the tap did not exit after the run ended");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let (ok, all_out, all_err) = finished(tap_all);
    assert!(ok, "the tap failed:\n{all_err}");
    assert!(
        all_out.contains("(the run ended)") && all_out.contains("lost "),
        "{all_out}"
    );
    assert!(all_err.contains("recording 10 channel(s)"), "{all_err}");
}

/// How many rollouts the run of `cfg` whose results.csv is `csv` made.
fn rollouts_of_run(cfg: &smtgps_shared::config::Config, csv: &str) -> usize {
    // Every rollout of the run is in the file (a re-request may add a duplicate), bar a first
    // batch the tap could have been too late for, or counted lost: the run's rollouts are the
    // local iterations' N each, collect_samples per task, and after task m the noiseless and
    // noisy evaluations of the m tasks so far.
    let n = cfg.ilqr().samples;
    let iterations: usize = csv
        .lines()
        .map(|l| l.split(',').collect::<Vec<_>>())
        .filter(|r| r.get(3) == Some(&"local"))
        .map(|r| r[4].parse::<usize>().unwrap())
        .sum();
    // N samples per iteration, and under `noiseless_success` the controller's noiseless rollout.
    let per_iteration = n + usize::from(cfg.ilqr().noiseless_success);
    let local = iterations * per_iteration;
    let tasks = cfg.run().task_order.len();
    let p = cfg.pipeline();
    local
        + tasks * p.collect_samples
        + (1..=tasks)
            .map(|m| m * (1 + p.noisy_evaluations))
            .sum::<usize>()
}

/// Checks the MCAP file `full` has every channel of the run `run_name` and every one of its
/// `rollouts` rollouts (bar a first batch, or counted lost), decodable to the run's shape with
/// finite costs; returns how many trajectory messages it holds.
fn check_recorded_rollouts(
    full: &Path,
    run_name: &str,
    cfg: &smtgps_shared::config::Config,
    rollouts: usize,
) -> usize {
    use smtgps_wire::Channel;
    let n = cfg.ilqr().samples;
    let bytes = std::fs::read(full).unwrap();
    let summary = mcap::Summary::read(&bytes)
        .unwrap()
        .expect("a summary section");
    let stats = summary.stats.clone().unwrap();
    let count = |topic: &str| {
        summary
            .channels
            .values()
            .find(|c| c.topic == topic)
            .map(|c| {
                stats
                    .channel_message_counts
                    .get(&c.id)
                    .copied()
                    .unwrap_or(0)
            })
    };
    for c in Channel::ALL {
        assert!(
            count(&format!("smtgps/{run_name}/{c}")).is_some(),
            "no channel {c} in the file"
        );
    }
    let trajectories = count(&format!("smtgps/{run_name}/trajectory")).unwrap() as usize;
    let mut distinct = std::collections::BTreeSet::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        if m.channel.topic.ends_with("/trajectory") {
            let (h, _) = smtgps_tap::encode::decode_slice(&m.data).unwrap();
            distinct.insert((h.task, h.iteration, h.sample, h.condition, h.flags));
        }
    }
    let meta = summary
        .metadata_indexes
        .iter()
        .find(|i| i.name == "smtgps.tap")
        .map(|i| mcap::read::metadata(&bytes, i).unwrap())
        .expect("the smtgps.tap metadata");
    let lost: usize = meta.metadata["trajectory.lost"].parse().unwrap();
    assert!(
        distinct.len() + n >= rollouts && distinct.len() + lost <= rollouts,
        "{} distinct trajectories recorded ({trajectories} in all), {lost} counted lost; the \
         run made {rollouts} rollouts",
        distinct.len()
    );
    // A recorded trajectory decodes to the run's (T, dX, dU) with finite costs.
    let shape = smtgps_process::shape_of(
        smtgps_shared::method::experiment::make_env(cfg)
            .unwrap()
            .as_ref(),
    );
    let m = mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(Result::unwrap)
        .find(|m| m.channel.topic.ends_with("/trajectory"))
        .unwrap();
    let (h, p) = smtgps_tap::encode::decode_slice(&m.data).unwrap();
    assert_eq!(h.shape(), shape);
    let tr = smtgps_wire::split_trajectory(&p, shape).unwrap();
    assert!(tr.costs.iter().all(|c| c.is_finite()));
    trajectories
}

/// Checks in the recording `full` that the S-steps ran beside the other stages: task 2's
/// assignment went out before task 1's policy came (in the strict order it follows the policy),
/// and task 1's policy was evaluated while task 2 was under way (after task 2's first rollout,
/// before task 2's policy; in the strict order the evaluation ends before task 2 begins).
///
/// The tap stamps each message as it drains its channel, so two messages a few milliseconds
/// apart on two channels may be stamped in either order when the tap is slow to run (a loaded
/// 2-core machine): the evaluation follows the learner's Busy heartbeat by about a millisecond,
/// so that heartbeat is no anchor for it. The anchors here are hundreds of milliseconds
/// (a training) to seconds (a local loop) away from what they bound.
fn check_training_overlaps_the_next_task(full: &Path, run_name: &str) {
    use smtgps_tap::encode::decode_slice;
    let bytes = std::fs::read(full).unwrap();
    let topic = |c: &str| format!("smtgps/{run_name}/{c}");
    let mut busy = [None, None];
    let mut policy = [None, None];
    let mut assigned = None;
    let mut task_2_began = false;
    let (mut beside, mut evaluated_beside) = (0, 0);
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let t = m.log_time;
        let json = || serde_json::from_slice::<serde_json::Value>(&m.data).unwrap();
        if m.channel.topic == topic("heartbeat") {
            let v = json();
            if v["role_name"] == "ewc-learner" && v["busy_phase_name"] == "policy-training" {
                let task = v["busy_task"].as_u64().unwrap() as usize;
                busy[task] = busy[task].or(Some(t));
            }
        } else if m.channel.topic == topic("task") && assigned.is_none() && json()["task"] == 1 {
            assigned = Some(t);
        } else if m.channel.topic == topic("policy") {
            let task = decode_slice(&m.data).unwrap().0.task as usize;
            policy[task] = policy[task].or(Some(t));
        } else if m.channel.topic == topic("trajectory") {
            let h = decode_slice(&m.data).unwrap().0;
            let global_evaluation = h.flags & smtgps_wire::FLAG_EVALUATION != 0
                && h.flags & smtgps_wire::FLAG_GLOBAL_POLICY != 0;
            if busy[0].is_some() && policy[0].is_none() && h.task == 1 {
                beside += 1;
            }
            if task_2_began && policy[1].is_none() && h.task == 0 && global_evaluation {
                evaluated_beside += 1;
            }
            task_2_began |= h.task == 1;
        }
    }
    let (assigned, policy_1) = (assigned.unwrap(), policy[0].unwrap());
    assert!(
        busy[0].unwrap() < policy_1 && assigned < policy_1,
        "task 2 assigned at {assigned} ns, task 1's policy at {policy_1} ns: the S-step did not \
         overlap task 2"
    );
    assert!(
        evaluated_beside > 0,
        "no evaluation of task 1's policy after task 2's first rollout, before task 2's policy"
    );
    eprintln!(
        "{beside} rollouts of task 2 while task 1 trained; {evaluated_beside} evaluation \
         rollouts of task 1's policy while task 2 was under way"
    );
}

/// Checks `smtgps mcap info` prints the channels and counts of both files: `trajectories`
/// trajectory messages in `full`, and `cut` finished though interrupted, with 3 channels.
fn check_mcap_info(full: &Path, cut: &Path, run_name: &str, trajectories: usize) {
    // `smtgps mcap info` prints the channels and counts of both files.
    let info = |file: &Path| {
        let o = Command::new(smtgps())
            .args(["mcap", "info"])
            .arg(file)
            .output()
            .unwrap();
        assert_ran(&o);
        String::from_utf8_lossy(&o.stdout).to_string()
    };
    let text = info(full);
    let line = text
        .lines()
        .find(|l| l.contains(&format!("smtgps/{run_name}/trajectory ")))
        .unwrap_or_else(|| panic!("{text}"));
    assert!(line.contains(&format!(" {trajectories} ")), "{text}");
    assert!(
        text.contains("summary:   yes") && text.contains("lost:"),
        "{text}"
    );
    let text = info(cut);
    assert!(
        text.contains("summary:   yes") && text.contains("stopped: interrupted"),
        "{text}"
    );
    assert!(text.contains("channels:  3"), "{text}");
}

/// `smtgps task add` while the job runs: a malformed condition is refused with the key and the
/// job goes on; a good one is learned after the configured tasks and evaluated with them.
#[test]
fn a_task_added_while_the_job_runs_is_learned_and_evaluated() {
    if !workers_present() {
        return;
    }
    let dir = scratch("task-add");
    let config = short_variant(
        &dir,
        "pendulum-add.toml",
        &[("steps_per_task = 400", "steps_per_task = 5000")],
    );
    let name = format!("e2e-add-{}", std::process::id());
    let (mut job, log) = spawn_logged(&config, &name, &dir);
    let status = dir.join("runs").join(&name).join("status.json");
    let start = Instant::now();
    while !std::fs::read_to_string(&status).is_ok_and(|s| s.contains("iteration 1")) {
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "the run never started"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    let add = |values: &[&str]| {
        Command::new(smtgps())
            .args(["task", "add", "--run", &name])
            .args(values)
            .current_dir(&dir)
            .output()
            .unwrap()
    };
    for bad in [&["0.6"][..], &["nan", "0.0"][..]] {
        let o = add(bad);
        assert!(!o.status.success(), "{bad:?} was accepted");
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(e.contains("refused") && e.contains("conditions"), "{e}");
    }
    // 0.6π as the third task stalls from the search's start (no sample succeeds) and is solved
    // after a fresh start (`[search] retry_after`).
    let o = add(&["0.6", "0.0"]);
    assert_ran(&o);
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("as condition 4 (task 3)"),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
    assert!(job.wait().unwrap().success());
    let stderr = std::fs::read_to_string(&log).unwrap();
    assert!(stderr.contains("task 3 added: condition 4"), "{stderr}");
    let csv = run_results(&dir, &name);
    let rows: Vec<Vec<&str>> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    // Task 3 (0-based 2) on condition 4: its local controller, and the policy after it on all
    // three tasks, noiseless and noisy.
    assert!(
        rows.iter()
            .any(|r| r[..4] == ["2", "2", "4", "local"] && r[8] == "yes"),
        "{csv}"
    );
    let after: Vec<_> = rows
        .iter()
        .filter(|r| r[0] == "2" && r[3] == "global")
        .collect();
    assert_eq!(after.len(), 3, "{csv}");
    assert_eq!(after[2][2], "4", "{csv}");
    // The run's config records the added task.
    let run_config =
        smtgps_shared::config::Config::load(dir.join("runs").join(&name).join("config.toml"))
            .unwrap();
    assert_eq!(run_config.run().task_order, [0, 1, 4]);
    // Its local loop through the processes, fresh start included, is the in-process loop's.
    let cond = run_config.conditions()[4].clone();
    let mut env = smtgps_shared::method::experiment::make_env(&run_config).unwrap();
    let cost = smtgps_shared::method::experiment::make_cost(&run_config, &cond);
    let seed = run_config.run().seed;
    let init = smtgps_shared::method::experiment::starting_controller(
        &run_config,
        env.as_mut(),
        &cond,
        seed,
        2,
    )
    .unwrap();
    let mut fresh = smtgps_shared::method::experiment::restarts(&run_config, &cond, seed, 2);
    let r = smtgps_shared::local::ilqr::solve_condition_restarting(
        &mut TaskEnv {
            env: env.as_mut(),
            condition: &cond,
            cost: cost.as_ref(),
        },
        init,
        run_config.ilqr(),
        run_config.dynamics(),
        TaskId {
            run_seed: seed,
            task: 2,
        },
        &mut fresh,
        |_| {},
    )
    .unwrap();
    assert!(r.succeeded && r.iterations.len() > run_config.search().retry_after);
    let last = r.iterations.last().unwrap();
    let row = format!(
        "2,2,4,local,{},{}/{},{:.6},{:.6},yes",
        r.iterations.len(),
        last.successes,
        run_config.ilqr().samples,
        last.mean_cost,
        last.mean_goal_error
    );
    assert!(csv.contains(&row), "{row} not in\n{csv}");
    assert!(stderr.contains("stalled"), "{stderr}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `smtgps ddpg` at a small size: it writes its curve and evaluations, one row per task so far
/// after each task; a wrong key is named.
#[test]
fn the_ddpg_baseline_writes_its_curve_and_evaluations() {
    let dir = scratch("ddpg");
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/pendulum-ddpg.toml"),
    )
    .unwrap();
    let small = text
        .replace("task_order = [0, 1, 2, 3]", "task_order = [0, 3]")
        .replace("actor_hidden = [400, 300]", "actor_hidden = [16, 16]")
        .replace("critic_hidden = [400, 300]", "critic_hidden = [16, 16]")
        .replace("batch_size = 256", "batch_size = 16")
        .replace("learning_starts = 10000 ", "learning_starts = 200 ")
        .replace("steps_per_task = 20000", "steps_per_task = 400")
        .replace("eval_episodes = 50 ", "eval_episodes = 3 ");
    assert_ne!(small, text);
    let config = dir.join("ddpg.toml");
    std::fs::write(&config, &small).unwrap();
    let out = dir.join("out");
    let o = Command::new(smtgps())
        .arg("ddpg")
        .arg(&config)
        .args(["--seed", "3", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert_ran(&o);
    let curve = std::fs::read_to_string(out.join("ddpg-curve.csv")).unwrap();
    // 400 steps per task in 200-step episodes: 2 episodes per task.
    assert_eq!(curve.lines().count(), 1 + 4, "{curve}");
    let results = std::fs::read_to_string(out.join("ddpg-results.csv")).unwrap();
    let rows: Vec<&str> = results.lines().skip(1).collect();
    assert_eq!(rows.len(), 1 + 2, "{results}");
    assert!(rows[2].starts_with("1,1,3,"), "{results}");
    let md = std::fs::read_to_string(out.join("ddpg-results.md")).unwrap();
    assert!(md.contains("random-start return"), "{md}");
    std::fs::write(&config, small.replace("gamma = 0.98", "gamma = 1.5")).unwrap();
    let o = Command::new(smtgps())
        .arg("ddpg")
        .arg(&config)
        .output()
        .unwrap();
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("ddpg.gamma") && e.contains("(0, 1)"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Past `[pipeline] max_restarts` a lost worker stops the run with a message naming the limit
/// and the command that continues it; `--resume` then ends with the undisturbed results.
#[test]
fn past_the_restart_limit_the_run_stops_and_resumes() {
    if !workers_present() {
        return;
    }
    let dir = scratch("limit");
    let short = short_config(&dir);
    let text = std::fs::read_to_string(&short)
        .unwrap()
        .replace("steps_per_task = 400", "steps_per_task = 5000");
    let calm_config = dir.join("pendulum-calm.toml");
    std::fs::write(&calm_config, &text).unwrap();
    let config = dir.join("pendulum-limit.toml");
    std::fs::write(
        &config,
        text.replace("max_restarts = 3", "max_restarts = 0"),
    )
    .unwrap();
    let pid = std::process::id();
    let calm = run_to_end(&calm_config, &dir, "limit-calm");
    let name = format!("e2e-limit-{pid}");
    let (mut job, log) = spawn_logged(&config, &name, &dir);
    let status = dir.join("runs").join(&name).join("status.json");
    // Once task 1 is reported: its checkpoint and its rows are both there to resume from.
    let name_dir = dir.join("runs").join(&name);
    let learner = worker_pid(&status, "smtgps-ewc-learner", |_| reported(&name_dir, 1));
    assert!(kill("9", &learner.to_string()));
    assert!(
        !job.wait().unwrap().success(),
        "the run went on past the limit"
    );
    let stderr = std::fs::read_to_string(&log).unwrap();
    assert!(
        stderr.contains("past [pipeline] max_restarts = 0") && stderr.contains("--resume"),
        "{stderr}"
    );
    let run_dir = dir.join("runs").join(&name);
    let md = std::fs::read_to_string(run_dir.join("results.md")).unwrap();
    assert!(md.contains("The run stopped before its end"), "{md}");
    let o = run(
        &run_dir.join("config.toml"),
        &["--run", &name, "--resume"],
        &dir,
    );
    assert_ran(&o);
    assert_eq!(
        run_results(&dir, &calm),
        std::fs::read_to_string(run_dir.join("results.csv")).unwrap(),
        "the resumed run's results differ from the undisturbed run's"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// A tap started while the run is already under way records from then on, exits by itself at
/// the run's end, and leaves a finished file that `smtgps mcap info` reads.
#[test]
fn a_tap_started_late_still_leaves_a_finished_file() {
    if !workers_present() {
        return;
    }
    let dir = scratch("tap-late");
    let config = short_variant(
        &dir,
        "pendulum-late.toml",
        &[("steps_per_task = 400", "steps_per_task = 3000")],
    );
    let name = format!("e2e-tap-late-{}", std::process::id());
    let mut job = spawn_run(&config, &name, &dir, Stdio::null());
    let status = dir.join("runs").join(&name).join("status.json");
    let start = Instant::now();
    while !std::fs::read_to_string(&status).is_ok_and(|s| s.contains("iteration 2")) {
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "the run never started"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    let file = dir.join("late.mcap");
    let tap = Command::new(smtgps())
        .args([
            "tap",
            "--run",
            &name,
            "--channels",
            "trajectory,heartbeat",
            "-o",
        ])
        .arg(&file)
        .current_dir(&dir)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    assert!(job.wait().unwrap().success());
    let (ok, _, err) = finished(tap);
    assert!(ok, "the late tap failed:\n{err}");
    let o = Command::new(smtgps())
        .args(["mcap", "info"])
        .arg(&file)
        .output()
        .unwrap();
    assert_ran(&o);
    let text = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(
        text.contains("summary:   yes") && text.contains("channels:  2"),
        "{text}"
    );
    let line = text
        .lines()
        .find(|l| l.contains(&format!("smtgps/{name}/trajectory ")))
        .unwrap_or_else(|| panic!("{text}"));
    let count: usize = line
        .split_whitespace()
        .find_map(|w| w.parse().ok())
        .unwrap_or(0);
    assert!(count > 0, "no trajectory recorded: {text}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Each fixed worker killed with `kill -9` in a run of its own, at a moment drawn from a seeded
/// stream (a task and an iteration): each run restarts and ends with the undisturbed results.
#[test]
fn each_fixed_worker_killed_at_a_seeded_random_moment_changes_nothing() {
    if !workers_present() {
        return;
    }
    let dir = scratch("random-kill");
    let config = short_variant(
        &dir,
        "pendulum-kill.toml",
        &[("steps_per_task = 400", "steps_per_task = 3000")],
    );
    let pid = std::process::id();
    let calm = run_to_end(&config, &dir, "rk-calm");
    let reference = run_results(&dir, &calm);
    let mut rng = smtgps_shared::rng::Rng::new(20261215);
    for worker in [
        "smtgps-dynamics-fitter",
        "smtgps-ilqr",
        "smtgps-ewc-learner",
    ] {
        let task = 1 + rng.below(2);
        let iteration = 1 + rng.below(8);
        let name = format!("e2e-rk-{}-{pid}", &worker[7..10]);
        let log = dir.join(format!("{name}.log"));
        let mut job = spawn_run(
            &config,
            &name,
            &dir,
            Stdio::from(std::fs::File::create(&log).unwrap()),
        );
        let status = dir.join("runs").join(&name).join("status.json");
        let moment = format!(
            "task {task}/2 (condition {}) iteration {iteration}",
            task - 1
        );
        // At that iteration or just after it: a 10 ms poll can miss one fast iteration's line.
        let victim = worker_pid(&status, worker, |s| reached(s, task, iteration));
        assert!(kill("9", &victim.to_string()));
        assert!(job.wait().unwrap().success(), "{worker} at {moment}");
        let stderr = std::fs::read_to_string(&log).unwrap();
        assert!(
            stderr.contains(worker) && stderr.contains("restarting every worker (restart 1 of 3)"),
            "{worker} at {moment}: {stderr}"
        );
        let got = run_results(&dir, &name);
        assert_eq!(
            got, reference,
            "{worker} killed at {moment} changed the results"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A shipped config with `replace` applied (each `from` must be in it), written to `dir/file`.
fn shipped_variant(dir: &Path, shipped: &str, file: &str, replace: &[(&str, &str)]) -> PathBuf {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../configs")
        .join(shipped);
    // The resolved config (every key written out); the DDPG baseline's file has its own
    // format, every key written.
    let text = if shipped.contains("ddpg") {
        std::fs::read_to_string(&path).unwrap()
    } else {
        smtgps_shared::config::Config::load_resolved(&path, &[])
            .unwrap()
            .1
    };
    write_replaced(text, shipped, dir.join(file), replace)
}

/// `smtgps experiment all` at tiny sizes (one seed, two tasks, a few positions): every
/// experiment writes its CSV, its markdown with the paper's numbers beside ours, its SVGs and
/// its provenance, from runs made through the real processes; a second call reuses every run.
#[test]
fn experiment_all_at_tiny_sizes_writes_every_table_and_figure() {
    let dir = scratch("experiment");
    let pendulum = short_config(&dir);
    let peg = shipped_variant(
        &dir,
        "peg.toml",
        "peg-tiny.toml",
        &[
            ("task_order = [0, 1, 2, 3]", "task_order = [0, 1]"),
            ("hidden = [256, 256]", "hidden = [32, 32]"),
            ("steps_per_task = 8000", "steps_per_task = 300"),
            ("collect_samples = 60", "collect_samples = 5"),
            ("noisy_evaluations = 50", "noisy_evaluations = 2"),
        ],
    );
    let ddpg = shipped_variant(
        &dir,
        "pendulum-ddpg.toml",
        "ddpg-tiny.toml",
        &[
            ("task_order = [0, 1, 2, 3]", "task_order = [0, 1]"),
            ("actor_hidden = [400, 300]", "actor_hidden = [16, 16]"),
            ("critic_hidden = [400, 300]", "critic_hidden = [16, 16]"),
            ("batch_size = 256", "batch_size = 16"),
            ("learning_starts = 10000", "learning_starts = 100"),
            ("steps_per_task = 20000", "steps_per_task = 400"),
            ("eval_episodes = 50", "eval_episodes = 2"),
        ],
    );
    let out = dir.join("results");
    let experiment = || experiment_all(&dir, &out, [&pendulum, &peg, &ddpg]);
    let first = experiment();
    // Six runs, each made once: SMT-GPS, Policy1 (the retention table's) and DDPG on the
    // pendulum, SMT-GPS, Policy1 and MDGPS on the peg.
    assert_eq!(first.matches("made ").count(), 6, "{first}");
    check_every_experiment_folder(&out);
    // Fig. 4's CSV: 2 methods × 1 seed × 2 tasks after which × 6 positions (3 per condition).
    let fig4 = std::fs::read_to_string(out.join("fig4/fig4.csv")).unwrap();
    assert_eq!(fig4.lines().count(), 1 + 2 * 2 * 6, "{fig4}");
    // Table III: 2 per quadrant = 8 positions, one seed, SMT-GPS and MDGPS.
    let table3 = std::fs::read_to_string(out.join("table3/table3.csv")).unwrap();
    assert_eq!(table3.lines().count(), 1 + 2 * 8, "{table3}");
    assert!(
        table3.lines().any(|l| l.starts_with("mdgps,1,")),
        "{table3}"
    );
    // Table II: DDPG and SMT-GPS rows after each of the two tasks.
    let table2 = std::fs::read_to_string(out.join("table2/table2.csv")).unwrap();
    assert_eq!(table2.lines().count(), 1 + 2 * 2, "{table2}");
    // Each method's environment steps to learn, counted in its runs (one seed each).
    let table2_md = std::fs::read_to_string(out.join("table2/table2.md")).unwrap();
    for method in ["SMT-GPS", "DDPG"] {
        assert!(
            table2_md.contains(&format!("| {method} | 1 | ")),
            "{table2_md}"
        );
    }
    assert!(out.join("configs/peg-policy1.toml").is_file());
    let policy1 = std::fs::read_to_string(out.join("configs/peg-policy1.toml")).unwrap();
    assert!(policy1.contains("mode = \"policy1\""), "{policy1}");
    // Retention: 2 methods × 2 environments × 1 seed × the 3 entries of 2 tasks' triangle.
    let retention = std::fs::read_to_string(out.join("retention/retention.csv")).unwrap();
    assert_eq!(retention.lines().count(), 1 + 2 * 2 * 3, "{retention}");
    // A second call makes nothing and writes the same tables.
    let second = experiment();
    assert_eq!(second.matches("made ").count(), 0, "{second}");
    assert_eq!(second.matches("reused ").count(), 12, "{second}");
    assert_eq!(
        std::fs::read_to_string(out.join("fig4/fig4.csv")).unwrap(),
        fig4
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// Runs `smtgps experiment all` at tiny sizes in `dir` into `out` with the `[pendulum, peg,
/// ddpg]` configs, checks it succeeds, and returns its stderr.
fn experiment_all(dir: &Path, out: &Path, [pendulum, peg, ddpg]: [&Path; 3]) -> String {
    let start = Instant::now();
    let o = Command::new(smtgps())
        .arg("experiment")
        .arg("all")
        .arg("--out")
        .arg(out)
        .arg("--pendulum")
        .arg(pendulum)
        .arg("--peg")
        .arg(peg)
        .arg("--ddpg")
        .arg(ddpg)
        .args(["--seeds", "1", "--peg-seeds", "1", "--fig4-per-task", "3"])
        .args(["--table3-per-quadrant", "2"])
        .current_dir(dir)
        .stdin(Stdio::null())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(o.status.success(), "experiment failed: {stderr}");
    eprintln!("experiment all in {:.1} s", start.elapsed().as_secs_f64());
    stderr
}

/// Checks every experiment's folder under `out`: every file readable (each SVG an SVG), and
/// its markdown with the paper's number beside ours, the call's wall time and nothing partial.
fn check_every_experiment_folder(out: &Path) {
    for (folder, files, paper) in [
        (
            "table2",
            &["table2.csv", "table2.md", "ddpg-curve.svg"][..],
            "0.0035",
        ),
        ("table3", &["table3.csv", "table3.md"][..], "0.9667"),
        (
            "fig4",
            &[
                "fig4.csv",
                "fig4.md",
                "fig4-success.svg",
                "fig4-distance.svg",
                "fig4-positions.svg",
            ][..],
            "fails in some areas",
        ),
        ("fig5", &["fig5.csv", "fig5.md", "fig5.svg"][..], "Policy1"),
        (
            "retention",
            &["retention.csv", "retention.md"][..],
            "Table II",
        ),
    ] {
        for f in files {
            let p = out.join(folder).join(f);
            let text =
                std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            if f.ends_with(".svg") {
                assert!(text.starts_with("<svg"), "{} is not an SVG", p.display());
            }
        }
        let md = std::fs::read_to_string(out.join(folder).join(format!("{folder}.md"))).unwrap();
        assert!(
            md.contains(paper),
            "{folder}.md lacks the paper's {paper}:\n{md}"
        );
        assert!(
            md.contains("Wall time of this call") && !md.contains("Partial"),
            "{md}"
        );
        // The binary is named by its build's commit, the command as typed (no local path).
        let commit = String::from_utf8(
            Command::new("git")
                .args(["rev-parse", "HEAD"])
                .output()
                .unwrap()
                .stdout,
        )
        .unwrap();
        assert!(
            md.contains(&format!("- Build: commit `{}`", commit.trim()))
                && md.contains("- Command: `smtgps experiment "),
            "{md}"
        );
    }
}

/// `mdgps.csv` without its last column (the step multiplier, which only the single-process
/// loop reports).
fn without_step_mult(csv: &str) -> String {
    csv.lines()
        .map(|l| l.rsplit_once(',').map_or(l, |(head, _)| head))
        .collect::<Vec<_>>()
        .join("\n")
}

/// MDGPS (Algorithm 1) through the worker processes (`[policy] mode = "mdgps"`) trains the
/// same policy, bit for bit, as `smtgps mdgps` in one process, with one sampler or three (one
/// of which drops rollouts), and reports the same iterations.
#[test]
fn mdgps_through_the_workers_equals_the_single_process_loop() {
    if !workers_present() {
        return;
    }
    let dir = scratch("mdgps");
    let config = short_variant(
        &dir,
        "pendulum-mdgps.toml",
        &[
            ("mode = \"smtgps\"", "mode = \"mdgps\""),
            ("\n[mdgps]\n", "\n[mdgps]\niterations = 3\n"),
            ("policy_steps = 2000", "policy_steps = 200"),
        ],
    );
    let pid = std::process::id();
    let lib = dir.join("lib");
    let o = Command::new(smtgps())
        .arg("mdgps")
        .arg(&config)
        .arg("--out")
        .arg(&lib)
        .output()
        .unwrap();
    assert_ran(&o);
    let read = |d: &Path, f: &str| std::fs::read(d.join(f)).unwrap();
    let lib_csv = String::from_utf8(read(&lib, "mdgps.csv")).unwrap();
    // 3 iterations × 2 conditions, every one with its step multiplier.
    assert_eq!(lib_csv.lines().count(), 1 + 6, "{lib_csv}");
    assert!(
        lib_csv.lines().skip(1).all(|l| !l.ends_with(',')),
        "{lib_csv}"
    );
    for (samplers, fault) in [("1", None), ("3", Some("2:drop:4"))] {
        let out = dir.join(format!("proc-{samplers}"));
        let run_name = format!("e2e-mdgps-{pid}-{samplers}");
        let args = ["--run", &run_name, "--samplers", samplers, "--out"];
        let o = run_with(
            &config,
            &[&args[..], &[out.to_str().unwrap()]].concat(),
            &dir,
            fault,
        );
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.success(), "{stderr}");
        assert_eq!(
            read(&out, "learner-after-task2.bin"),
            read(&lib, "learner-after-task2.bin"),
            "{samplers} sampler(s): the policy differs from the single-process loop's"
        );
        let csv = String::from_utf8(read(&out, "mdgps.csv")).unwrap();
        assert_eq!(without_step_mult(&csv), without_step_mult(&lib_csv));
        assert!(stderr.contains("mdgps iteration 2"), "{stderr}");
        let md = String::from_utf8(read(&out, "results.md")).unwrap();
        assert!(md.starts_with("# smtgps MDGPS baseline"), "{md}");
    }
    // A finished MDGPS run resumed makes its last iteration again, from the states after the
    // one before, and ends where it ended.
    let out = dir.join("proc-1");
    let before = read(&out, "learner-after-task2.bin");
    let o = run(&config, &["--resume", "--out", out.to_str().unwrap()], &dir);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{e}");
    assert!(e.contains("going on after 2 of 3 iterations"), "{e}");
    assert_eq!(read(&out, "learner-after-task2.bin"), before);
    assert_eq!(
        without_step_mult(&String::from_utf8(read(&out, "mdgps.csv")).unwrap()),
        without_step_mult(&lib_csv)
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// How many whole MDGPS iterations (all `units` conditions' rows) a run's `mdgps.csv` holds.
fn mdgps_iterations(run_dir: &Path, units: usize) -> usize {
    let text = std::fs::read_to_string(run_dir.join("mdgps.csv")).unwrap_or_default();
    text.lines().count().saturating_sub(1) / units
}

/// An MDGPS run goes on where it stopped, like any method: killed whole (`kill -9` of its
/// process group, a power cut) mid-iteration, `--resume` continues after its last whole
/// iteration from the ilqr's, the fitter's and the learner's states; a worker killed with -9
/// restarts every worker from there. Each ends with the undisturbed run's `mdgps.csv` and
/// policy, byte for byte.
#[test]
fn an_mdgps_run_killed_or_losing_a_worker_goes_on_to_the_undisturbed_results() {
    if !workers_present() {
        return;
    }
    let dir = scratch("mdgps-resume");
    let config = short_variant(
        &dir,
        "pendulum-mdgps-resume.toml",
        &[
            ("mode = \"smtgps\"", "mode = \"mdgps\""),
            ("\n[mdgps]\n", "\n[mdgps]\niterations = 6\n"),
            ("policy_steps = 2000", "policy_steps = 300"),
        ],
    );
    let pid = std::process::id();
    let calm = run_to_end(&config, &dir, "md-calm");
    let run_dir = |name: &str| dir.join("runs").join(name);
    let read = |name: &str, f: &str| std::fs::read(run_dir(name).join(f)).unwrap();
    let files = ["mdgps.csv", "learner-after-task2.bin"];
    // Only the newest two states of each worker are kept.
    let kept: Vec<String> = std::fs::read_dir(run_dir(&calm))
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains("-after-iteration"))
        .collect();
    assert_eq!(kept.len(), 6, "{kept:?}");

    // Killed whole in iteration 3 (2 whole iterations in mdgps.csv).
    let name = format!("e2e-md-cut-{pid}");
    let mut job = spawn_in_group(&config, &name, &dir);
    let start = Instant::now();
    while mdgps_iterations(&run_dir(&name), 2) < 2 {
        assert!(start.elapsed() < Duration::from_secs(60), "no iteration 2");
        std::thread::sleep(Duration::from_millis(5));
    }
    let text = std::fs::read_to_string(run_dir(&name).join("status.json")).unwrap();
    let workers = status_pids(&text).expect("a status with its workers");
    assert!(kill("9", &format!("-{}", job.id())));
    let _ = job.wait();
    fault_schedule::wait_gone(&workers, "the cut MDGPS run", Duration::from_secs(20));
    let o = run(&config, &["--run", &name, "--resume"], &dir);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    assert!(
        stderr.contains(" of 6 iterations") && stderr.contains("resumed after"),
        "{stderr}"
    );
    for f in files {
        assert!(read(&calm, f) == read(&name, f), "{f} differs ({stderr})");
    }

    // The ilqr killed with -9 in iteration 4: every worker restarts from the states.
    let hit = format!("e2e-md-hit-{pid}");
    let (mut job, log) = spawn_logged(&config, &hit, &dir);
    let status = run_dir(&hit).join("status.json");
    let hit_dir = run_dir(&hit);
    let ilqr = worker_pid(&status, "smtgps-ilqr", |_| {
        mdgps_iterations(&hit_dir, 2) >= 3
    });
    assert!(kill("9", &ilqr.to_string()));
    assert!(
        job.wait().unwrap().success(),
        "{}",
        std::fs::read_to_string(&log).unwrap()
    );
    let stderr = std::fs::read_to_string(&log).unwrap();
    assert!(
        stderr.contains("restarting every worker (restart 1 of")
            && stderr.contains("iterations from the workers' states"),
        "{stderr}"
    );
    for f in files {
        assert!(read(&calm, f) == read(&hit, f), "{f} differs ({stderr})");
    }

    // A damaged state is refused by name before any worker starts, and nothing is archived.
    let state = run_dir(&calm).join("ilqr-after-iteration5.bin");
    let bytes = std::fs::read(&state).unwrap();
    std::fs::write(&state, &bytes[..bytes.len() / 2]).unwrap();
    let o = run(&config, &["--run", &calm, "--resume"], &dir);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{stderr}");
    assert!(
        stderr.contains("ilqr-after-iteration5.bin") && stderr.contains("truncated"),
        "{stderr}"
    );
    assert!(run_dir(&calm).join("mdgps.csv").is_file());
    let _ = std::fs::remove_dir_all(&dir);
}

/// `smtgps run config --run name` in `dir` as the leader of a process group of its own (so
/// that `kill -9 -PGID` cuts every process of the run at once), its output dropped.
fn spawn_in_group(config: &Path, name: &str, dir: &Path) -> std::process::Child {
    use std::os::unix::process::CommandExt as _;
    Command::new(smtgps())
        .arg("run")
        .arg(config)
        .args(["--run", name])
        .current_dir(dir)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .process_group(0)
        .spawn()
        .unwrap()
}

/// The pids of the workers a run's `status.json` text lists (None until it parses).
fn status_pids(text: &str) -> Option<Vec<u32>> {
    let v = serde_json::from_str::<serde_json::Value>(text).ok()?;
    Some(
        v["workers"]
            .as_array()?
            .iter()
            .filter_map(|w| w["pid"].as_u64().map(|p| p as u32))
            .collect(),
    )
}

/// The supervisor alone, or every process of the run at once (a power cut: `kill -9` of the
/// process group), killed at moments from the first iteration to the last task's training:
/// `smtgps run --resume` then continues from the last task whose checkpoint and results row
/// both exist (from the beginning when there is none yet) and ends with the undisturbed run's
/// results, checkpoints and tables, byte for byte.
#[test]
fn a_run_killed_at_any_moment_resumes_to_the_undisturbed_results() {
    if !workers_present() {
        return;
    }
    let dir = scratch("kill-resume");
    let config = short_variant(
        &dir,
        "pendulum-kill-resume.toml",
        &[("steps_per_task = 400", "steps_per_task = 3000")],
    );
    let pid = std::process::id();
    let calm = run_to_end(&config, &dir, "kr-calm");
    let files = [
        "results.csv",
        "results.md",
        "learner-after-task1.bin",
        "learner-after-task2.bin",
    ];
    let read = |name: &str, f: &str| std::fs::read(dir.join("runs").join(name).join(f)).unwrap();
    // (task, iteration, whole group): the first iterations (nothing saved yet), the end of
    // task 1, the second task's loop (task 1 trained beside it), and its last iterations but
    // the final one (this config's task 2 is solved at iteration 9, and its progress lines
    // after that follow each other within milliseconds: a kill aimed at iteration 9 could land
    // after the run had ended); an iteration of 0 is the moment task 1's row is written (task 2
    // then trains: the run resumes after task 1).
    for (i, (task, iteration, group)) in [
        (1, 1, false),
        (1, 9, true),
        (2, 3, false),
        (2, 7, true),
        (2, 0, false),
        (2, 0, true),
    ]
    .into_iter()
    .enumerate()
    {
        let name = format!("e2e-kr-{i}-{pid}");
        let mut job = spawn_in_group(&config, &name, &dir);
        let status = dir.join("runs").join(&name).join("status.json");
        let moment = format!("task {task} iteration {iteration} (group {group})");
        let start = Instant::now();
        let workers: Vec<u32> = loop {
            let text = std::fs::read_to_string(&status).unwrap_or_default();
            let now = if iteration == 0 {
                reported(&dir.join("runs").join(&name), 1)
            } else {
                reached(&text, task, iteration)
            };
            if now && let Some(pids) = status_pids(&text) {
                break pids;
            }
            assert!(
                start.elapsed() < Duration::from_secs(60),
                "{moment} never came: {text}"
            );
            std::thread::sleep(Duration::from_millis(5));
        };
        let target = if group {
            format!("-{}", job.id())
        } else {
            job.id().to_string()
        };
        assert!(kill("9", &target), "{moment}");
        let _ = job.wait();
        // The workers see their parent gone and stop (or were killed with it).
        fault_schedule::wait_gone(&workers, &moment, Duration::from_secs(20));
        let o = run(&config, &["--run", &name, "--resume"], &dir);
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.success(), "{moment}: {stderr}");
        let from = if iteration == 0 {
            "after task 1 of 2"
        } else {
            "starts from the beginning"
        };
        assert!(stderr.contains(from), "{moment}: {stderr}");
        for f in files {
            assert!(
                read(&calm, f) == read(&name, f),
                "{moment}: {f} differs from the undisturbed run's ({stderr})"
            );
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

mod fault_schedule;

/// Runs the seeded fault schedules `seeds` on `config` (in `dir`) beside one undisturbed run;
/// returns one line per schedule and the schedules that failed (results not identical to the
/// undisturbed run's, the run not finished, or iceoryx2 nodes or services left behind).
fn fault_study(config: &Path, dir: &Path, seeds: &[u64]) -> (Vec<String>, Vec<String>) {
    let pid = std::process::id();
    let calm_dir = dir.join("calm");
    let t0 = Instant::now();
    let o = run(
        config,
        &[
            "--run",
            &format!("e2e-fs-calm-{pid}"),
            "--out",
            calm_dir.to_str().unwrap(),
        ],
        dir,
    );
    assert_ran(&o);
    let wall_ms = t0.elapsed().as_millis() as u64;
    let calm = std::fs::read(calm_dir.join("results.csv")).unwrap();
    let points = fault_schedule::progress_points(&String::from_utf8_lossy(&calm));
    // A delay of up to a tenth of the mean iteration's wall time after the point.
    let jitter_ms = (wall_ms / points.len().max(1) as u64 / 10).max(1);
    let (mut lines, mut failed) = (Vec::new(), Vec::new());
    let mut seen_live = false;
    for &seed in seeds {
        let plan = fault_schedule::schedule(seed, &points, jitter_ms);
        let name = format!("e2e-fs-{pid}-{seed}");
        let t = Instant::now();
        let out = fault_schedule::run_schedule(
            &smtgps(),
            config,
            &name,
            &dir.join(format!("s{seed}")),
            &plan,
            Duration::from_secs(600),
        );
        let same = std::fs::read(out.dir.join("results.csv")).ok().as_ref() == Some(&calm);
        let left = fault_schedule::leftovers(&name);
        // The check of what is left sees a live run's nodes and services.
        seen_live |= out.seen_live.iter().any(|n| n.contains("node"))
            && out.seen_live.iter().any(|n| n.starts_with("service"));
        let verdict = match (out.finished, same, left.is_empty()) {
            _ if out.landed == 0 => "no fault landed".to_string(),
            (true, true, true) => "identical results, nothing left".to_string(),
            (false, _, _) => format!("the run did not finish (log {})", out.log.display()),
            (true, false, _) => format!("results.csv DIFFERS (log {})", out.log.display()),
            (true, true, false) => format!("left behind: {}", left.join(", ")),
        };
        let line = format!(
            "schedule {seed:>2}: {} | {verdict} ({:.1} s)",
            out.applied.join("; "),
            t.elapsed().as_secs_f64()
        );
        eprintln!("{line}");
        if !(out.finished && same && left.is_empty() && out.landed > 0) {
            failed.push(line.clone());
        }
        lines.push(line);
    }
    assert!(
        seen_live,
        "no schedule saw its live run's nodes and services: the leftover check sees nothing"
    );
    let held = seeds.len() - failed.len();
    eprintln!(
        "{held} of {} schedules gave the undisturbed results and left nothing (undisturbed run {wall_ms} ms)",
        seeds.len()
    );
    (lines, failed)
}

/// Three seeded fault schedules on the pendulum (1–3 faults each: kill -9 of a random worker, of
/// the supervisor, or of the whole process group at a random moment; after the last two the run
/// goes on with --resume): each ends in the undisturbed run's results.csv and leaves no iceoryx2
/// node or service of the run. scripts/fault-study.sh runs the study on the peg.
#[test]
fn seeded_fault_schedules_end_in_the_undisturbed_results() {
    if !workers_present() {
        return;
    }
    let dir = scratch("faults");
    let config = short_variant(
        &dir,
        "pendulum-faults.toml",
        &[("steps_per_task = 400", "steps_per_task = 3000")],
    );
    // Seeds whose schedules hold each kind of fault (checked below).
    let seeds = [1, 8, 9];
    let points: Vec<(usize, usize)> = (1..=2)
        .flat_map(|t| (1..=10).map(move |i| (t, i)))
        .collect();
    let kinds: std::collections::HashSet<_> = seeds
        .iter()
        .flat_map(|&s| fault_schedule::schedule(s, &points, 10))
        .map(|p| std::mem::discriminant(&p.fault))
        .collect();
    assert_eq!(kinds.len(), 3, "the seeds' schedules miss a kind of fault");
    let (_, failed) = fault_study(&config, &dir, &seeds);
    assert!(failed.is_empty(), "{failed:#?}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The fault-injection study: `SMTGPS_FAULT_SCHEDULES` (30) seeded schedules on
/// `SMTGPS_FAULT_CONFIG` (configs/peg.toml), one line each and the total
/// (scripts/fault-study.sh).
#[test]
#[ignore = "the study (minutes): scripts/fault-study.sh"]
fn fault_injection_study() {
    if !workers_present() {
        return;
    }
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let config = std::env::var("SMTGPS_FAULT_CONFIG")
        .map(PathBuf::from)
        .unwrap_or_else(|_| repo.join("configs/peg.toml"));
    let config = std::fs::canonicalize(&config).unwrap();
    let n: u64 = std::env::var("SMTGPS_FAULT_SCHEDULES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(30);
    let dir = std::env::var("SMTGPS_FAULT_OUT")
        .map(PathBuf::from)
        .unwrap_or_else(|_| scratch("fault-study"));
    std::fs::create_dir_all(&dir).unwrap();
    let seeds: Vec<u64> = (1..=n).collect();
    let (lines, failed) = fault_study(&config, &dir, &seeds);
    std::fs::write(dir.join("study.txt"), lines.join("\n") + "\n").unwrap();
    assert!(failed.is_empty(), "{failed:#?}");
}

/// A tmpfs of `size` mounted at `at` (made), with extra mount `options`; None where this
/// process may not mount (not root, or no CAP_SYS_ADMIN in its container).
fn mount_tmpfs(at: &Path, size: &str, options: &str) -> Option<Tmpfs> {
    std::fs::create_dir_all(at).unwrap();
    let o = Command::new("mount")
        .args(["-t", "tmpfs", "-o"])
        .arg(format!("size={size}{options}"))
        .arg("tmpfs")
        .arg(at)
        .output()
        .ok()?;
    o.status.success().then(|| Tmpfs(at.to_path_buf()))
}

/// A mounted tmpfs, unmounted when dropped.
struct Tmpfs(PathBuf);

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).status();
    }
}

/// A run directory on a disk that fills up mid-run: the run stops by itself with an error that
/// names the file and the fix, leaves no partial file (every results file and checkpoint there
/// loads), and `--resume` once space is back ends in the undisturbed results. A read-only run
/// directory is refused before any worker starts. Both on a tmpfs the test mounts (skipped,
/// with a notice, where it may not mount).
#[test]
fn a_full_or_read_only_disk_stops_the_run_cleanly_and_resume_continues() {
    if !workers_present() {
        return;
    }
    let dir = scratch("disk");
    let Some(ro) = mount_tmpfs(&dir.join("ro"), "1m", ",ro") else {
        eprintln!("SKIPPED: this process may not mount a tmpfs (needs root with CAP_SYS_ADMIN)");
        return;
    };
    let config = short_variant(
        &dir,
        "pendulum-disk.toml",
        &[("steps_per_task = 400", "steps_per_task = 3000")],
    );
    let pid = std::process::id();
    // Read-only: refused at once, no worker started.
    let t = Instant::now();
    let ro_run = ro.0.join("run");
    let o = run(
        &config,
        &[
            "--run",
            &format!("e2e-ro-{pid}"),
            "--out",
            ro_run.to_str().unwrap(),
        ],
        &dir,
    );
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{stderr}");
    assert!(
        stderr.contains(ro_run.to_str().unwrap()) && stderr.contains("read-only"),
        "{stderr}"
    );
    assert!(
        !stderr.contains("smtgps-sampler"),
        "a worker started: {stderr}"
    );
    eprintln!(
        "read-only: refused in {:.2} s: {}",
        t.elapsed().as_secs_f64(),
        stderr.trim()
    );
    drop(ro);

    let calm = dir.join("calm");
    let o = run(
        &config,
        &[
            "--run",
            &format!("e2e-disk-calm-{pid}"),
            "--out",
            calm.to_str().unwrap(),
        ],
        &dir,
    );
    assert_ran(&o);
    let disk = mount_tmpfs(&dir.join("disk"), "16m", "").expect("a second tmpfs");
    let out = disk.0.join("run");
    let name = format!("e2e-disk-{pid}");
    let log = dir.join("disk.log");
    let mut job = Command::new(smtgps())
        .arg("run")
        .arg(&config)
        .args(["--run", &name, "--out", out.to_str().unwrap()])
        .current_dir(&dir)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    // Once task 1 is reported (task 2 then trains), the disk fills up.
    let start = Instant::now();
    while !reported(&out, 1) {
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "task 1 never came"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    let filler = disk.0.join("filler");
    let fill = Command::new("dd")
        .args(["if=/dev/zero", "bs=64k"])
        .arg(format!("of={}", filler.display()))
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(!fill.success(), "dd filled the disk without an error?");
    let status = loop {
        if let Some(s) = job.try_wait().unwrap() {
            break s;
        }
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "the run went on with a full disk"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    let stderr = std::fs::read_to_string(&log).unwrap();
    assert!(
        !status.success(),
        "the run finished on a full disk: {stderr}"
    );
    assert!(
        stderr.contains("the disk is full") && stderr.contains(out.to_str().unwrap()),
        "{stderr}"
    );
    for line in stderr.lines().filter(|l| {
        l.contains("disk is full") || l.contains("checkpoint") || l.starts_with("error")
    }) {
        eprintln!("disk full: {line}");
    }
    // Nothing half-written: no temporary file, and every checkpoint there loads.
    for entry in std::fs::read_dir(&out).unwrap() {
        let p = entry.unwrap().path();
        let f = p.file_name().unwrap().to_string_lossy().to_string();
        assert!(!f.ends_with(".tmp"), "{f} left behind");
        if f.starts_with("learner-after-task") {
            let bytes = std::fs::read(&p).unwrap();
            smtgps_shared::policy::PolicyLearner::from_bytes(&bytes, None)
                .unwrap_or_else(|e| panic!("{f} does not load: {e}"));
        }
    }
    // Space back: --resume ends in the undisturbed results.
    std::fs::remove_file(&filler).unwrap();
    let o = run(
        &config,
        &["--run", &name, "--out", out.to_str().unwrap(), "--resume"],
        &dir,
    );
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    assert_eq!(
        std::fs::read(out.join("results.csv")).unwrap(),
        std::fs::read(calm.join("results.csv")).unwrap(),
        "the resumed run's results differ from the undisturbed run's ({stderr})"
    );
    drop(disk);
    let _ = std::fs::remove_dir_all(&dir);
}
