//! The run directory's tables: per task the local controller's outcome and the global policy's
//! on every task so far (`results.md`, `results.csv`), and per-stage timings (`timings.md`).
//!
//! The results files hold nothing that depends on timing or on the number of samplers, so two
//! runs of one seed compare equal byte for byte.

use std::fmt::Write as _;
use std::path::Path;
use std::time::Duration;

use smtgps_process::ProcessError;

/// The outcome of one rollout as the supervisor reads it (in place) from its message.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Outcome {
    /// Σ ℓ.
    pub cost: f64,
    /// Goal error of the final state.
    pub goal_error: f64,
    /// Whether the final state succeeds (the paper's test).
    pub success: bool,
    /// Whether the local loop counts it a success: the test also holds over the last
    /// `ilqr.hold_steps` states.
    pub held: bool,
    /// Whether the rollout itself failed.
    pub failed: bool,
    /// The environment's benchmark cost of the rollout (gymnasium's for the pendulum).
    pub benchmark: Option<f64>,
}

/// The global policy on one task, after training on a later (or the same) task.
#[derive(Debug, Clone, PartialEq)]
pub struct Evaluation {
    /// The task evaluated (index in arrival order).
    pub task: usize,
    /// Its condition.
    pub condition: usize,
    /// Σ ℓ of the noiseless rollout.
    pub cost: f64,
    /// Final goal error.
    pub goal_error: f64,
    /// Success of the final state (the paper's test).
    pub success: bool,
    /// The hold test: the success test holds at the final state and at the `[ilqr] hold_steps`
    /// states before it (the local controllers' own test; with `hold_steps = 0` it is
    /// `success`). The retention matrix counts this one.
    pub held: bool,
    /// The environment's benchmark cost of the rollout (gymnasium's for the pendulum).
    pub benchmark: Option<f64>,
    /// The same policy over `[pipeline] noisy_evaluations` rollouts with its own noise.
    pub noisy: Option<NoisyEvaluation>,
}

/// The global policy on one task over rollouts with the policy's own noise, as the paper
/// evaluates it (50 rollouts).
#[derive(Debug, Clone, PartialEq)]
pub struct NoisyEvaluation {
    /// Rollouts.
    pub rollouts: usize,
    /// How many end in success.
    pub successes: usize,
    /// Mean Σ ℓ.
    pub mean_cost: f64,
    /// Mean final goal error.
    pub mean_goal_error: f64,
    /// Mean benchmark cost, where the environment has one.
    pub mean_benchmark: Option<f64>,
}

impl NoisyEvaluation {
    /// Summary of rollouts' outcomes (`None` for none).
    pub fn of(outcomes: &[Outcome]) -> Option<Self> {
        if outcomes.is_empty() {
            return None;
        }
        let n = outcomes.len() as f64;
        let mean = |f: &dyn Fn(&Outcome) -> f64| outcomes.iter().map(f).sum::<f64>() / n;
        let mean_benchmark = outcomes
            .iter()
            .map(|o| o.benchmark)
            .sum::<Option<f64>>()
            .map(|s| s / n);
        Some(NoisyEvaluation {
            rollouts: outcomes.len(),
            successes: outcomes.iter().filter(|o| o.success && !o.failed).count(),
            mean_cost: mean(&|o| o.cost),
            mean_goal_error: mean(&|o| o.goal_error),
            mean_benchmark,
        })
    }
}

/// One task's row.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskResult {
    /// Task index.
    pub task: usize,
    /// Its condition.
    pub condition: usize,
    /// iLQR iterations run.
    pub iterations: usize,
    /// Whether the local controller met the success fraction.
    pub solved: bool,
    /// Mean Σ ℓ of the last iteration's N samples.
    pub local_cost: f64,
    /// Their mean final goal error.
    pub local_goal_error: f64,
    /// Their mean benchmark cost (gymnasium's for the pendulum; None for the arm).
    pub local_benchmark: Option<f64>,
    /// How many of the N succeeded.
    pub local_successes: usize,
    /// N.
    pub samples: usize,
    /// Points the policy was trained on (0: not trained).
    pub train_points: usize,
    /// The global policy on tasks 0..=task after training on this one.
    pub global: Vec<Evaluation>,
    /// The environment steps spent on the task, by phase (None: not counted, in files written
    /// before 2026-12-24).
    pub steps: Option<crate::steps::TaskSteps>,
}

/// Wall time per stage, as the supervisor sees it (request to last result, go-ahead to
/// result): compute plus messaging.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Timings {
    /// Start-up: from the start of the run (config, services, spawning the workers) until every
    /// worker's first heartbeat.
    pub startup: Duration,
    /// Training rollouts of the local controllers.
    pub sampling: Duration,
    /// Dynamics fits.
    pub fitting: Duration,
    /// LQR steps.
    pub lqr: Duration,
    /// Extra rollouts for D_m.
    pub collect: Duration,
    /// Policy training (EWC).
    pub training: Duration,
    /// Evaluation rollouts of the global policy.
    pub evaluation: Duration,
    /// Shutting the workers down.
    pub shutdown: Duration,
    /// Everything, from start to the last result (before shutdown).
    pub total: Duration,
    /// Rollouts requested again (timeouts, dead samplers).
    pub rerequests: usize,
    /// Stage go-aheads sent again.
    pub resends: usize,
    /// Samplers restarted after they died.
    pub restarts: usize,
    /// Times every worker was restarted and the run resumed (a lost fixed worker).
    pub recoveries: usize,
    /// Messages rejected by the supervisor's subscribers.
    pub rejected: u64,
    /// Compute time each worker reported (`compute-<role>-<instance>.txt`), by role name.
    pub compute: Vec<(String, Duration)>,
    /// Environment steps each process took, by phase (`steps-<role>-<instance>.txt`, and the
    /// supervisor's own hold test): (process, phase, steps).
    pub steps: Vec<(String, String, u64)>,
}

impl Timings {
    /// Environment steps spent learning (every phase but the evaluation) and evaluating.
    pub fn learning_and_evaluation_steps(&self) -> (u64, u64) {
        let eval = smtgps_process::PHASE_EVALUATION;
        let (mut learn, mut evaluate) = (0, 0);
        for (_, phase, n) in &self.steps {
            if phase == eval {
                evaluate += n;
            } else {
                learn += n;
            }
        }
        (learn, evaluate)
    }

    /// Environment steps by phase, summed over the processes, in the order first seen.
    pub fn steps_by_phase(&self) -> Vec<(String, u64)> {
        let mut out: Vec<(String, u64)> = Vec::new();
        for (_, phase, n) in &self.steps {
            match out.iter_mut().find(|(p, _)| p == phase) {
                Some((_, total)) => *total += n,
                None => out.push((phase.clone(), *n)),
            }
        }
        out
    }

    /// Every worker's reported compute, summed.
    pub fn worker_compute(&self) -> Duration {
        self.compute.iter().map(|(_, d)| *d).sum()
    }

    /// The workers' summed compute over the wall time from the start to the last result: how
    /// many computations ran at once on average (the stages overlap, so this, not a sum of stage
    /// times, says how well the machine is used). Each worker clocks its computations in wall
    /// time, so computations waiting for a core count too: past the core count, they queue.
    pub fn busy_cores(&self) -> f64 {
        self.worker_compute().as_secs_f64() / self.total.as_secs_f64().max(1e-9)
    }
}

fn f(v: f64) -> String {
    format!("{v:.6}")
}

fn yes(b: bool) -> &'static str {
    if b { "yes" } else { "no" }
}

fn opt(v: Option<f64>) -> String {
    v.map(f).unwrap_or_default()
}

/// `results.csv`: one row per local controller and per global evaluation. Controller `global`
/// is the policy's noiseless rollout; `global-noisy` its rollouts with its own noise (successes
/// k/n, mean cost and final error, success = all n succeed). `benchmark_cost` is the
/// environment's benchmark cost (gymnasium's Pendulum-v1 cost; empty for the arm). `success` is
/// the final state's test (the paper's); `held`, on `global` rows, the hold test (that test at
/// the final state and the `[ilqr] hold_steps` states before it), which the retention matrix
/// counts. A local row's `success` is the local loop's own verdict, which holds already; its
/// `benchmark_cost` is the mean of its samples' (empty in files written before 2026-12-23).
/// The `steps_*` columns, on local rows, are the environment steps spent on the task by phase
/// (`crate::steps`): the optimiser's search and step selection, the local controllers' samples,
/// D_m's extra rollouts, the relabelling, and apart from learning the evaluation after the
/// task (empty where not counted: MDGPS, and files written before 2026-12-24).
pub fn results_csv(rows: &[TaskResult]) -> String {
    let mut s = String::from(
        "after_task,task,condition,controller,iterations,successes,cost,final_goal_error,success,benchmark_cost,held,steps_search,steps_selection,steps_samples,steps_dm,steps_relabel,steps_evaluation\n",
    );
    for r in rows {
        let steps = r.steps.map_or(",,,,,".to_string(), |t| {
            format!(
                "{},{},{},{},{},{}",
                t.search, t.selection, t.samples, t.dm, t.relabel, t.evaluation
            )
        });
        let _ = writeln!(
            s,
            "{},{},{},local,{},{}/{},{},{},{},{},,{steps}",
            r.task,
            r.task,
            r.condition,
            r.iterations,
            r.local_successes,
            r.samples,
            f(r.local_cost),
            f(r.local_goal_error),
            yes(r.solved),
            opt(r.local_benchmark)
        );
        for e in &r.global {
            let _ = writeln!(
                s,
                "{},{},{},global,,,{},{},{},{},{},,,,,,",
                r.task,
                e.task,
                e.condition,
                f(e.cost),
                f(e.goal_error),
                yes(e.success),
                opt(e.benchmark),
                yes(e.held)
            );
            if let Some(n) = &e.noisy {
                let _ = writeln!(
                    s,
                    "{},{},{},global-noisy,,{}/{},{},{},{},{},,,,,,,",
                    r.task,
                    e.task,
                    e.condition,
                    n.successes,
                    n.rollouts,
                    f(n.mean_cost),
                    f(n.mean_goal_error),
                    yes(n.successes == n.rollouts),
                    opt(n.mean_benchmark)
                );
            }
        }
    }
    s
}

/// Parses [`results_csv`]'s text back into rows (a resumed run starts from them). The points
/// trained on are not in the file and come back as 0.
pub fn parse_results_csv(text: &str) -> Result<Vec<TaskResult>, String> {
    let mut rows: Vec<TaskResult> = Vec::new();
    let num = |v: &str, what: &str| -> Result<f64, String> {
        v.parse::<f64>()
            .map_err(|_| format!("{what} `{v}` is not a number"))
    };
    let int = |v: &str, what: &str| -> Result<usize, String> {
        v.parse::<usize>()
            .map_err(|_| format!("{what} `{v}` is not a count"))
    };
    let opt = |v: &str| -> Result<Option<f64>, String> {
        if v.is_empty() {
            Ok(None)
        } else {
            num(v, "benchmark_cost").map(Some)
        }
    };
    let ratio = |v: &str| -> Result<(usize, usize), String> {
        let (k, n) = v
            .split_once('/')
            .ok_or_else(|| format!("successes `{v}` is not k/n"))?;
        Ok((int(k, "successes")?, int(n, "samples")?))
    };
    for (i, line) in text.lines().enumerate().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        let bad = |e: String| format!("line {}: {e}", i + 1);
        // Files written before the `held` column have 10 fields (their rows read as held
        // wherever they succeed), and before the `steps_*` columns 11.
        if ![10, 11, 17].contains(&f.len()) {
            return Err(bad(format!("{} fields, expected 17", f.len())));
        }
        let (after, task, condition) = (
            int(f[0], "after_task").map_err(bad)?,
            int(f[1], "task").map_err(bad)?,
            int(f[2], "condition").map_err(bad)?,
        );
        match f[3] {
            "local" => {
                let (k, n) = ratio(f[5]).map_err(bad)?;
                rows.push(TaskResult {
                    task,
                    condition,
                    iterations: int(f[4], "iterations").map_err(bad)?,
                    solved: f[8] == "yes",
                    local_cost: num(f[6], "cost").map_err(bad)?,
                    local_goal_error: num(f[7], "final_goal_error").map_err(bad)?,
                    local_benchmark: opt(f[9]).map_err(bad)?,
                    local_successes: k,
                    samples: n,
                    train_points: 0,
                    global: Vec::new(),
                    steps: if f.len() == 17 && !f[11].is_empty() {
                        let n = |i: usize| int(f[i], "steps").map(|v| v as u64);
                        Some(crate::steps::TaskSteps {
                            search: n(11).map_err(bad)?,
                            selection: n(12).map_err(bad)?,
                            samples: n(13).map_err(bad)?,
                            dm: n(14).map_err(bad)?,
                            relabel: n(15).map_err(bad)?,
                            evaluation: n(16).map_err(bad)?,
                        })
                    } else {
                        None
                    },
                });
            }
            kind @ ("global" | "global-noisy") => {
                let row = rows
                    .iter_mut()
                    .find(|r| r.task == after)
                    .ok_or_else(|| bad(format!("a {kind} row before its task's local row")))?;
                if kind == "global" {
                    row.global.push(Evaluation {
                        task,
                        condition,
                        cost: num(f[6], "cost").map_err(bad)?,
                        goal_error: num(f[7], "final_goal_error").map_err(bad)?,
                        success: f[8] == "yes",
                        held: f.get(10).map_or(f[8], |h| *h) == "yes",
                        benchmark: opt(f[9]).map_err(bad)?,
                        noisy: None,
                    });
                } else {
                    let (k, n) = ratio(f[5]).map_err(bad)?;
                    let e = row
                        .global
                        .last_mut()
                        .filter(|e| e.task == task)
                        .ok_or_else(|| bad("a global-noisy row without its global row".into()))?;
                    e.noisy = Some(NoisyEvaluation {
                        rollouts: n,
                        successes: k,
                        mean_cost: num(f[6], "cost").map_err(bad)?,
                        mean_goal_error: num(f[7], "final_goal_error").map_err(bad)?,
                        mean_benchmark: opt(f[9]).map_err(bad)?,
                    });
                }
            }
            other => return Err(bad(format!("unknown controller `{other}`"))),
        }
    }
    Ok(rows)
}

/// `results.md`: the same as tables, with a closing verdict on the global policy.
pub fn results_md(rows: &[TaskResult], header: &str) -> String {
    let mut s =
        format!("# smtgps run results\n\n{header}\n\nCosts are positive (lower is better).\n\n");
    s.push_str("## Local controllers (last iteration's samples)\n\n");
    s.push_str("| task | condition | iterations | solved | successes | mean cost | mean final goal error | mean benchmark |\n|---|---|---|---|---|---|---|---|\n");
    for r in rows {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {}/{} | {} | {} | {} |",
            r.task + 1,
            r.condition,
            r.iterations,
            yes(r.solved),
            r.local_successes,
            r.samples,
            f(r.local_cost),
            f(r.local_goal_error),
            opt(r.local_benchmark)
        );
    }
    if rows.iter().any(|r| r.steps.is_some()) {
        s.push_str(&steps_md(rows));
    }
    s.push_str("\n## Global policy alone after each task\n\n");
    s.push_str(
        "Noiseless: one rollout of the policy's mean. Noisy: rollouts with the policy's own noise \
         (successes, mean cost, mean final goal error). Benchmark: the environment's benchmark cost \
         (gymnasium's Pendulum-v1 Σ wrap(θ)² + 0.1 θ̇² + 0.001 u² over the horizon), where it has one.\n\n",
    );
    s.push_str("| after task | on task | condition | cost | final goal error | success | benchmark | noisy successes | noisy cost | noisy final error | noisy benchmark |\n|---|---|---|---|---|---|---|---|---|---|---|\n");
    for r in rows {
        for e in &r.global {
            let (ns, nc, ne, nb) = match &e.noisy {
                Some(n) => (
                    format!("{}/{}", n.successes, n.rollouts),
                    f(n.mean_cost),
                    f(n.mean_goal_error),
                    opt(n.mean_benchmark),
                ),
                None => Default::default(),
            };
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {} | {} | {ns} | {nc} | {ne} | {nb} |",
                r.task + 1,
                e.task + 1,
                e.condition,
                f(e.cost),
                f(e.goal_error),
                yes(e.success),
                opt(e.benchmark)
            );
        }
    }
    if !rows.is_empty() {
        let _ = writeln!(s, "\n{}", verdict(rows));
    }
    s
}

/// The table of environment steps per task and phase (`crate::steps`).
pub fn steps_md(rows: &[TaskResult]) -> String {
    let mut s = String::from(
        "\n## Environment steps per task\n\nEach a control step of the simulator, counted where it is taken \
         (on a robot, each is a real one). To learn: the optimiser's search and step selection, \
         the local controllers' samples and noiseless checks, D_m's extra rollouts and the \
         relabelling; the evaluation only reports results.\n\n\
         | task | search | step selection | samples | D_m | relabelling | to learn | evaluation |\n\
         |---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        if let Some(t) = r.steps {
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {} | {} | {} |",
                r.task + 1,
                t.search,
                t.selection,
                t.samples,
                t.dm,
                t.relabel,
                t.learning(),
                t.evaluation
            );
        }
    }
    s
}

/// The closing verdict on the global policy: on how many tasks it alone passes the hold test
/// after the last task, and on how many the local controllers failed.
pub fn verdict(rows: &[TaskResult]) -> String {
    let Some(last) = rows.last() else {
        return "No task has been reported.".into();
    };
    let ok = last.global.iter().filter(|e| e.held).count();
    let failed = rows.iter().filter(|r| !r.solved).count();
    format!(
        "After the last task the global policy alone succeeds on {ok} of {} tasks (the hold test); the local controllers failed on {failed} of {} tasks.",
        last.global.len().max(rows.len()),
        rows.len()
    )
}

/// `timings.md`.
pub fn timings_md(t: &Timings, samplers: usize) -> String {
    let ms = |d: Duration| format!("{:.1}", d.as_secs_f64() * 1e3);
    let staged = t.sampling + t.fitting + t.lqr + t.collect + t.training + t.evaluation;
    let other = t.total.saturating_sub(staged + t.startup);
    let mut s = format!(
        "# smtgps run timings\n\n{samplers} sampler(s). Stage times are wall times seen by the supervisor \
         (from the request or go-ahead to the last result): compute plus messaging.\n\n| stage | ms |\n|---|---|\n"
    );
    for (name, d) in [
        (
            "start-up (config, services, spawn, every first heartbeat)",
            t.startup,
        ),
        ("sampling (local controllers)", t.sampling),
        ("dynamics fitting", t.fitting),
        ("LQR steps", t.lqr),
        ("collecting D_m", t.collect),
        ("policy training (EWC)", t.training),
        ("evaluation (global policy)", t.evaluation),
        ("other (waiting, messaging between stages)", other),
        ("total (start to last result)", t.total),
        ("shutdown", t.shutdown),
    ] {
        let _ = writeln!(s, "| {name} | {} |", ms(d));
    }
    let _ = writeln!(
        s,
        "\nRollouts re-requested: {}; stage go-aheads re-sent: {}; samplers restarted: {}; runs restarted (every worker, after a lost one): {}; messages rejected: {}.",
        t.rerequests, t.resends, t.restarts, t.recoveries, t.rejected
    );
    if !t.steps.is_empty() {
        let (learn, evaluate) = t.learning_and_evaluation_steps();
        let _ = writeln!(
            s,
            "\nEnvironment steps (each a control step of the simulator, counted where it is taken; on a \
             robot each is a real one): {learn} to learn, {evaluate} to evaluate (results only).\n\n\
             | process | phase | steps |\n|---|---|---|"
        );
        for (who, phase, n) in &t.steps {
            let _ = writeln!(s, "| {who} | {phase} | {n} |");
        }
        for (phase, n) in t.steps_by_phase() {
            let _ = writeln!(s, "| all | {phase} | {n} |");
        }
    }
    if !t.compute.is_empty() {
        s.push_str("\nCompute time reported by each worker:\n\n| worker | ms |\n|---|---|\n");
        for (name, d) in &t.compute {
            let _ = writeln!(s, "| {name} | {} |", ms(*d));
        }
        let _ = writeln!(
            s,
            "\nEvery worker's compute ({samplers} sampler(s)): {} ms in all, {:.2}× the wall time \
             (computations running at once, on average; each clocked in wall time, so past the \
             core count they wait for a core). The S-step of a task runs beside the next task's \
             local loop and the previous task's evaluation, so \"policy training\" above counts \
             only the time the run waited for it.",
            ms(t.worker_compute()),
            t.busy_cores()
        );
    }
    s
}

/// Writes `name` into `dir` durably (complete or absent after any crash: a temporary file,
/// fsync, rename; `smtgps_shared::durable`).
pub fn write(dir: &Path, name: &str, text: &str) -> Result<(), ProcessError> {
    let path = dir.join(name);
    smtgps_shared::durable::write_durably(&path, text.as_bytes())
        .map_err(|e| ProcessError::io(path.display(), e))
}

/// Appends `text` to `name` in `dir`.
pub fn append(dir: &Path, name: &str, text: &str) -> Result<(), ProcessError> {
    use std::io::Write as _;
    let path = dir.join(name);
    std::fs::OpenOptions::new()
        .append(true)
        .open(&path)
        .and_then(|mut f| f.write_all(text.as_bytes()))
        .map_err(|e| ProcessError::io(path.display(), e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tables_list_local_and_global_rows() {
        let rows = vec![TaskResult {
            task: 0,
            condition: 2,
            iterations: 7,
            solved: true,
            local_cost: 12.5,
            local_goal_error: 0.01,
            local_benchmark: Some(25.0),
            local_successes: 5,
            samples: 5,
            train_points: 500,
            steps: Some(crate::steps::TaskSteps {
                search: 594,
                selection: 0,
                samples: 1089,
                dm: 990,
                relabel: 1782,
                evaluation: 5049,
            }),
            global: vec![Evaluation {
                task: 0,
                condition: 2,
                cost: 13.0,
                goal_error: 0.02,
                success: true,
                held: true,
                benchmark: Some(3.0),
                noisy: NoisyEvaluation::of(&[
                    Outcome {
                        cost: 14.0,
                        goal_error: 0.03,
                        success: true,
                        held: true,
                        failed: false,
                        benchmark: Some(4.0),
                    },
                    Outcome {
                        cost: 16.0,
                        goal_error: 0.05,
                        success: false,
                        held: false,
                        failed: false,
                        benchmark: Some(6.0),
                    },
                ]),
            }],
        }];
        let csv = results_csv(&rows);
        assert_eq!(csv.lines().count(), 4);
        assert!(
            csv.contains(
                "0,0,2,local,7,5/5,12.500000,0.010000,yes,25.000000,,594,0,1089,990,1782,5049\n"
            ),
            "{csv}"
        );
        assert!(
            csv.contains("0,0,2,global,,,13.000000,0.020000,yes,3.000000,yes,,,,,,\n"),
            "{csv}"
        );
        // Means over the two noisy rollouts; one of two succeeds.
        assert!(
            csv.contains("0,0,2,global-noisy,,1/2,15.000000,0.040000,no,5.000000,,,,,,,\n"),
            "{csv}"
        );
        // It reads back into the same rows, the points trained on excepted.
        let mut back = parse_results_csv(&csv).unwrap();
        back[0].train_points = rows[0].train_points;
        assert_eq!(back, rows);
        assert!(parse_results_csv("h\n0,0,2,global,,,1,2,yes,\n").is_err());
        // A file from before the steps columns (11 fields) reads with no counts.
        let old: String = csv
            .lines()
            .map(|l| l.split(',').take(11).collect::<Vec<_>>().join(",") + "\n")
            .collect();
        let back = parse_results_csv(&old).unwrap();
        assert_eq!(back[0].steps, None);
        assert_eq!(back[0].global, rows[0].global);
        let md = results_md(&rows, "pendulum");
        assert!(md.contains("succeeds on 1 of 1 tasks"), "{md}");
        assert!(
            md.contains("| 1 | 594 | 0 | 1089 | 990 | 1782 | 4455 | 5049 |"),
            "{md}"
        );
        let t = timings_md(&Timings::default(), 2);
        assert!(t.contains("2 sampler(s)"));
    }
}
