//! `smtgps ddpg`: the DDPG baseline on the pendulum tasks in sequence, in-process; writes its
//! learning curve and evaluations into the run directory.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use smtgps_shared::baseline::ddpg::{DdpgExperiment, train};

/// Runs `config_path` (seed overridden by `seed`) and writes `ddpg-curve.csv`,
/// `ddpg-results.csv` and `ddpg-results.md` into `out` (default `runs/<run.name>`).
pub fn run(config_path: &Path, seed: Option<u64>, out: Option<PathBuf>) -> anyhow::Result<()> {
    let mut exp = DdpgExperiment::load(config_path).map_err(anyhow::Error::msg)?;
    if let Some(s) = seed {
        exp.ddpg.seed = s;
    }
    let dir = out.unwrap_or_else(|| PathBuf::from("runs").join(&exp.run.name));
    std::fs::create_dir_all(&dir).with_context(|| dir.display().to_string())?;
    std::fs::copy(config_path, dir.join("config.toml"))
        .with_context(|| dir.join("config.toml").display().to_string())?;
    let start = Instant::now();
    let curve = std::cell::RefCell::new(String::from("task,episode,steps,return\n"));
    let mut results =
        String::from("after_task,task,condition,final_error,success,gymnasium_cost\n");
    let mut md = format!(
        "# smtgps DDPG baseline\n\nPendulum, seed {}, task order {:?}, {} steps per task, episodes start at {:?}.\n\
         Gymnasium's cost (Σ wrap(θ)² + 0.1 θ̇² + 0.001 u², lower is better) and reward (its negative).\n\n\
         | after task | on task | condition | final \\|wrap θ_T\\| | success | gymnasium cost (horizon) |\n|---|---|---|---|---|---|\n",
        exp.ddpg.seed, exp.run.task_order, exp.ddpg.steps_per_task, exp.ddpg.starts
    );
    let mut random =
        String::from("\n| after task | random-start return (mean ± std, 200 steps) |\n|---|---|\n");
    train(
        &exp,
        |e| {
            let _ = writeln!(
                curve.borrow_mut(),
                "{},{},{},{:.6}",
                e.task,
                e.episode,
                e.steps,
                e.ret
            );
            if e.episode % 10 == 0 {
                eprintln!(
                    "task {} episode {} ({} steps, {:.0} s): return {:.1}",
                    e.task + 1,
                    e.episode,
                    e.steps,
                    start.elapsed().as_secs_f64(),
                    e.ret
                );
            }
        },
        |evals, r| {
            for e in evals {
                let _ = writeln!(
                    results,
                    "{},{},{},{:.6},{},{:.6}",
                    e.after_task,
                    e.task,
                    e.condition,
                    e.final_error,
                    if e.success { "yes" } else { "no" },
                    e.gymnasium_cost
                );
                let _ = writeln!(
                    md,
                    "| {} | {} | {} | {:.4} | {} | {:.1} |",
                    e.after_task + 1,
                    e.task + 1,
                    e.condition,
                    e.final_error,
                    if e.success { "yes" } else { "no" },
                    e.gymnasium_cost
                );
            }
            let _ = writeln!(random, "| {} | {:.1} ± {:.1} |", r.after_task + 1, r.mean, r.std);
            let ok = evals.iter().filter(|e| e.success).count();
            eprintln!(
                "after task {}: the actor alone succeeds on {ok} of {} tasks; random-start return {:.1} ± {:.1}",
                r.after_task + 1,
                evals.len(),
                r.mean,
                r.std
            );
            let _ = std::fs::write(dir.join("ddpg-curve.csv"), curve.borrow().as_str());
            let _ = std::fs::write(dir.join("ddpg-results.csv"), &results);
            let _ = std::fs::write(dir.join("ddpg-results.md"), format!("{md}{random}"));
        },
    )
    .map_err(anyhow::Error::msg)?;
    // Environment steps: the training's own (its transitions, the curve's last count) and
    // the rest this process took (the evaluations), as the workers write theirs.
    let learning = curve
        .borrow()
        .lines()
        .last()
        .and_then(|l| l.split(',').nth(2))
        .and_then(|v| v.parse::<u64>().ok())
        .unwrap_or(0);
    let all = smtgps_sim::counter::steps_taken();
    let steps = format!(
        "ddpg-training\t{learning}\n{}\t{}\n",
        smtgps_process::PHASE_EVALUATION,
        all.saturating_sub(learning)
    );
    std::fs::write(dir.join("steps-ddpg.txt"), steps)
        .with_context(|| dir.join("steps-ddpg.txt").display().to_string())?;
    println!(
        "environment steps: {learning} to learn, {} to evaluate",
        all.saturating_sub(learning)
    );
    println!(
        "smtgps ddpg: {} tasks in {:.1} s; results in {}",
        exp.run.task_order.len(),
        start.elapsed().as_secs_f64(),
        dir.display()
    );
    Ok(())
}
