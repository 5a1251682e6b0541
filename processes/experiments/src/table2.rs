//! Table II: the pendulum, DDPG against SMT-GPS. After each task i, the policy alone on tasks
//! 1..i: gymnasium's per-episode cost summed over those tasks, the mean final |wrap θ_T|, and
//! (SMT-GPS) the share of its 50 noisy rollouts per task that succeed. The learning curve of
//! DDPG is drawn too.

use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;

use anyhow::Context;

use crate::csv::{self, Row};
use crate::plot::{Mark, Panel, Series, draw};
use crate::stats::fmt_mean_std;
use crate::{Job, over_seeds};

/// The paper's Table II: (average loss, final θ) per task, DDPG then SMT-GPS. It prints rewards
/// (negative); we print costs (positive).
const PAPER_DDPG: [(f64, f64); 4] = [
    (-267.7, 0.0257),
    (-440.1, 0.0251),
    (-639.4, 0.0246),
    (-866.2, 0.0243),
];
const PAPER_SMTGPS: [(f64, f64); 4] = [
    (-244.8, 0.0035),
    (-401.6, 0.0047),
    (-579.0, 0.0052),
    (-777.1, 0.0058),
];

/// A learning curve: (steps, return, 0).
type Curve = Vec<(f64, f64, f64)>;

/// One method's seed, after each task: (Σ gymnasium cost over tasks 1..i, mean final error,
/// successes, rollouts, largest noiseless final error).
#[derive(Debug, Clone, PartialEq)]
struct After {
    cost_sum: f64,
    final_error: f64,
    successes: usize,
    rollouts: usize,
    worst_noiseless: f64,
}

/// SMT-GPS's rows of `results.csv`: after task a, the `global-noisy` and `global` rows.
fn smtgps_seed(dir: &Path, tasks: usize) -> anyhow::Result<Vec<After>> {
    let rows = csv::read(&dir.join("results.csv"))?;
    (0..tasks)
        .map(|a| {
            let at = |kind: &str| -> Vec<&Row> {
                rows.iter()
                    .filter(|r| {
                        csv::text(r, "after_task") == a.to_string()
                            && csv::text(r, "controller") == kind
                    })
                    .collect()
            };
            let noisy = at("global-noisy");
            let mut after = After {
                cost_sum: 0.0,
                final_error: 0.0,
                successes: 0,
                rollouts: 0,
                worst_noiseless: 0.0,
            };
            for r in &noisy {
                after.cost_sum += csv::num(r, "benchmark_cost")?;
                after.final_error += csv::num(r, "final_goal_error")? / noisy.len() as f64;
                let (k, n) = csv::text(r, "successes")
                    .split_once('/')
                    .context("successes is not k/n")?;
                after.successes += k.parse::<usize>()?;
                after.rollouts += n.parse::<usize>()?;
            }
            for r in at("global") {
                after.worst_noiseless = after.worst_noiseless.max(csv::num(r, "final_goal_error")?);
            }
            anyhow::ensure!(
                !noisy.is_empty(),
                "{}: no global-noisy rows after task {}",
                dir.display(),
                a + 1
            );
            Ok(after)
        })
        .collect()
}

/// DDPG's `ddpg-results.csv` (one deterministic rollout per task), after each of its tasks.
fn ddpg_seed(dir: &Path) -> anyhow::Result<Vec<After>> {
    let rows = csv::read(&dir.join("ddpg-results.csv"))?;
    let tasks = rows
        .iter()
        .map(|r| csv::num(r, "after_task"))
        .collect::<anyhow::Result<Vec<f64>>>()?
        .into_iter()
        .fold(0usize, |m, a| m.max(a as usize + 1));
    (0..tasks)
        .map(|a| {
            let at: Vec<&Row> = rows
                .iter()
                .filter(|r| csv::text(r, "after_task") == a.to_string())
                .collect();
            anyhow::ensure!(
                !at.is_empty(),
                "{}: no rows after task {}",
                dir.display(),
                a + 1
            );
            let mut after = After {
                cost_sum: 0.0,
                final_error: 0.0,
                successes: 0,
                rollouts: at.len(),
                worst_noiseless: 0.0,
            };
            for r in &at {
                after.cost_sum += csv::num(r, "gymnasium_cost")?;
                let e = csv::num(r, "final_error")?;
                after.final_error += e / at.len() as f64;
                after.worst_noiseless = after.worst_noiseless.max(e);
                after.successes += usize::from(csv::text(r, "success") == "yes");
            }
            Ok(after)
        })
        .collect()
}

/// The environment steps a run spent learning (every phase of its `steps-*.txt` files but the
/// evaluation), per task; `None` for a run that wrote none (made before they were counted).
fn learning_steps_per_task(dir: &Path, tasks: usize) -> Option<f64> {
    let steps = smtgps_outputs::files::read_steps(dir);
    if steps.is_empty() {
        return None;
    }
    let learn: u64 = steps
        .iter()
        .filter(|(_, phase, _)| phase != smtgps_process::PHASE_EVALUATION)
        .map(|(_, _, n)| n)
        .sum();
    Some(learn as f64 / tasks.max(1) as f64)
}

/// Runs Table II; returns why it is partial, if it is.
pub fn run(job: &Job) -> anyhow::Result<Option<String>> {
    let started = Instant::now();
    let dir = job.folder("table2")?;
    let s = &job.settings;
    let pend = job.plain_config(&s.pendulum, "pendulum.toml")?;
    let tasks = smtgps_shared::config::Config::parse(&pend.1, &pend.0)?
        .run()
        .task_order
        .len();
    let mut steps: Vec<(&str, f64)> = Vec::new();
    let smt = over_seeds(s.seeds, |seed| {
        let run = job.ensure_run("run", "pendulum-smtgps", &pend, seed)?;
        steps.extend(learning_steps_per_task(&run, tasks).map(|n| ("smtgps", n)));
        smtgps_seed(&run, tasks)
    });
    let ddpg_cfg = job.plain_config(&s.ddpg, "pendulum-ddpg.toml")?;
    let mut curves: Vec<(u64, Curve)> = Vec::new();
    let ddpg = if smt.partial.is_none() {
        // DDPG runs on one thread: make the seeds side by side, then read them in order.
        job.prefetch("ddpg", "pendulum-ddpg", &ddpg_cfg, s.ddpg_seeds());
        over_seeds(s.ddpg_seeds(), |seed| {
            let run = job.ensure_run("ddpg", "pendulum-ddpg", &ddpg_cfg, seed)?;
            let curve = csv::read(&run.join("ddpg-curve.csv"))?
                .iter()
                .map(|r| Ok((csv::num(r, "steps")?, csv::num(r, "return")?, 0.0)))
                .collect::<anyhow::Result<Vec<_>>>()?;
            curves.push((seed, curve));
            let after = ddpg_seed(&run)?;
            steps.extend(learning_steps_per_task(&run, after.len()).map(|n| ("ddpg", n)));
            Ok(after)
        })
    } else {
        super::Progress {
            done: Vec::new(),
            partial: Some("not started".into()),
        }
    };
    let partial = smt.partial.clone().or(ddpg.partial.clone());
    std::fs::write(dir.join("table2.csv"), csv(&smt, &ddpg)).context("table2.csv")?;
    let md = markdown(&smt, &ddpg, tasks)
        + &steps_markdown(&steps)
        + &job.provenance(started, partial.as_deref());
    std::fs::write(dir.join("table2.md"), md).context("table2.md")?;
    draw_curves(&dir, &curves)?;
    Ok(partial)
}

/// The environment steps each method spent learning, per task: mean ± std over its seeds.
fn steps_markdown(steps: &[(&str, f64)]) -> String {
    let mut md = String::from(
        "\n## Environment steps to learn, per task\n\nEvery simulator step each method took to learn (SMT-GPS: the search, the step \
         selection, the local controllers' rollouts, D_m and relabelling; DDPG: its training transitions), counted where \
         it was taken, not the evaluations. The paper's point for GPS is few trials.\n\n| method | seeds | steps per task |\n|---|---|---|\n",
    );
    for (key, label) in [("smtgps", "SMT-GPS"), ("ddpg", "DDPG")] {
        let v: Vec<f64> = steps
            .iter()
            .filter(|(k, _)| *k == key)
            .map(|(_, n)| *n)
            .collect();
        let _ = writeln!(md, "| {label} | {} | {} |", v.len(), fmt_mean_std(&v, 0));
    }
    md
}

/// One row per (method, seed, task after which).
fn csv(smt: &super::Progress<Vec<After>>, ddpg: &super::Progress<Vec<After>>) -> String {
    let mut out = String::from(
        "method,seed,after_task,gymnasium_cost_sum,mean_final_error,successes,rollouts,worst_noiseless_final_error\n",
    );
    for (name, p) in [("ddpg", ddpg), ("smtgps", smt)] {
        for (seed, afters) in &p.done {
            for (a, x) in afters.iter().enumerate() {
                let _ = writeln!(
                    out,
                    "{name},{seed},{},{:.4},{:.6},{},{},{:.6}",
                    a + 1,
                    x.cost_sum,
                    x.final_error,
                    x.successes,
                    x.rollouts,
                    x.worst_noiseless
                );
            }
        }
    }
    out
}

/// The table beside the paper's, and the target's check.
fn markdown(
    smt: &super::Progress<Vec<After>>,
    ddpg: &super::Progress<Vec<After>>,
    tasks: usize,
) -> String {
    /// `f` of every seed's [`After`] of task `a` (of the seeds that got that far).
    fn col<T>(p: &super::Progress<Vec<After>>, a: usize, f: fn(&After) -> T) -> Vec<T> {
        p.done.iter().filter_map(|(_, v)| v.get(a).map(f)).collect()
    }
    let mut md = format!(
        "# Table II: pendulum, DDPG vs SMT-GPS\n\n\
         After each task i, the policy alone on tasks 1..i from Table I's starts. **Cost**: gymnasium's Pendulum-v1 per-episode cost \
         Σ wrap(θ)² + 0.1 θ̇² + 0.001 u² over our 100 steps, summed over tasks 1..i (lower is better). The paper prints its \"average loss\" \
         as a reward (negative) in its own units, so only the trend compares. **Final |θ|**: mean over tasks 1..i of |wrap θ_T| (rad). \
         SMT-GPS: 50 rollouts per task with the policy's own noise ({} seeds); DDPG's actor is deterministic, so its 50 evaluations \
         from one start are one rollout ({} seeds). Mean ± std over seeds.\n\n\
         | after task | paper DDPG loss | paper DDPG θ | DDPG cost | DDPG final \\|θ\\| | paper SMT-GPS loss | paper SMT-GPS θ | SMT-GPS cost | SMT-GPS final \\|θ\\| | SMT-GPS noisy successes |\n|---|---|---|---|---|---|---|---|---|---|\n",
        smt.done.len(),
        ddpg.done.len()
    );
    for a in 0..tasks {
        let paper = |t: &[(f64, f64); 4], which: usize| -> String {
            t.get(a).map_or("–".into(), |v| {
                if which == 0 {
                    format!("{:.1}", v.0)
                } else {
                    format!("{:.4}", v.1)
                }
            })
        };
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {}/{} |",
            a + 1,
            paper(&PAPER_DDPG, 0),
            paper(&PAPER_DDPG, 1),
            fmt_mean_std(&col(ddpg, a, |x| x.cost_sum), 1),
            fmt_mean_std(&col(ddpg, a, |x| x.final_error), 4),
            paper(&PAPER_SMTGPS, 0),
            paper(&PAPER_SMTGPS, 1),
            fmt_mean_std(&col(smt, a, |x| x.cost_sum), 1),
            fmt_mean_std(&col(smt, a, |x| x.final_error), 4),
            col(smt, a, |x| x.successes).iter().sum::<usize>(),
            col(smt, a, |x| x.rollouts).iter().sum::<usize>()
        );
    }
    let _ = write!(
        md,
        "\n## The target: after the last task, every task solved with final |θ| ≤ 0.01 rad (noiseless)\n\n| seed | SMT-GPS largest final \\|θ\\| | DDPG largest final \\|θ\\| |\n|---|---|---|\n"
    );
    let last = tasks - 1;
    let n = smt.done.len().max(ddpg.done.len());
    for i in 0..n {
        let g = |p: &super::Progress<Vec<After>>| {
            p.done
                .get(i)
                .and_then(|(_, v)| v.get(last))
                .map_or("–".into(), |x| format!("{:.4}", x.worst_noiseless))
        };
        let _ = writeln!(md, "| {} | {} | {} |", i + 1, g(smt), g(ddpg));
    }
    let met = smt
        .done
        .iter()
        .filter(|(_, v)| v.get(last).is_some_and(|x| x.worst_noiseless <= 0.01))
        .count();
    let _ = writeln!(
        md,
        "\nSMT-GPS meets it on {met} of {} seeds.",
        smt.done.len()
    );
    md
}

/// DDPG's return per episode, one line per seed.
fn draw_curves(dir: &Path, curves: &[(u64, Curve)]) -> anyhow::Result<()> {
    if !curves.is_empty() {
        let panel = Panel {
            title: "DDPG on the four tasks in sequence (every transition replayed)".into(),
            x_desc: "environment steps".into(),
            y_desc: "episode return (−cost)".into(),
            y_range: None,
            series: curves
                .iter()
                .map(|(seed, c)| Series {
                    label: format!("seed {seed}"),
                    color: (*seed as usize - 1) % 4,
                    mark: Mark::Line,
                    points: c.clone(),
                })
                .collect(),
        };
        draw(
            &dir.join("ddpg-curve.svg"),
            "DDPG learning curve (pendulum)",
            1,
            1,
            &[panel],
        )?;
    }
    Ok(())
}
