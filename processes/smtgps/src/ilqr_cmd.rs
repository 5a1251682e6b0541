//! `smtgps ilqr`: the trajectory-centric loop alone on each task condition, printing the cost
//! per iteration and the final state (no global policy).

use smtgps_shared::local::rollout::{TaskEnv, TaskId};
use std::path::Path;
use std::time::Instant;

use anyhow::Context;
use smtgps_shared::config::Config;
use smtgps_shared::local::ilqr::solve_condition_restarting;
use smtgps_shared::method::experiment::{make_cost, make_env, restarts, starting_controller};

/// Solves each condition of `config_path` (all in task order, or only `only`) and prints a line
/// per iteration.
pub fn run(config_path: &Path, only: Option<usize>) -> anyhow::Result<bool> {
    let config = Config::load(config_path)?;
    let mut env = make_env(&config).context("building the environment")?;
    let conditions = config.conditions();
    let order: Vec<usize> = match only {
        Some(i) if i < conditions.len() => vec![i],
        Some(i) => anyhow::bail!(
            "--condition {i} does not exist: {} has conditions 0..{}",
            config_path.display(),
            conditions.len()
        ),
        None => config.run().task_order.clone(),
    };
    let ilqr = config.ilqr();
    let mut all = true;
    for (task, &index) in order.iter().enumerate() {
        let cond = &conditions[index];
        let cost = make_cost(&config, cond);
        let init =
            starting_controller(&config, env.as_mut(), cond, config.run().seed, task as u64)?;
        println!(
            "condition {index} {:?}: N = {} samples per iteration, at most {} iterations",
            cond, ilqr.samples, ilqr.max_iterations
        );
        let start = Instant::now();
        let mut fresh = restarts(&config, cond, config.run().seed, task as u64);
        let result = solve_condition_restarting(&mut TaskEnv { env: env.as_mut(), condition: cond, cost: cost.as_ref() }, init, ilqr, config.dynamics(), TaskId { run_seed: config.run().seed, task: task as u64 }, &mut fresh, |r| {
                println!(
                    "  iter {:>3}  mean cost {:>12.3}  mean goal error {:>8.4}  successes {}/{}{}{}",
                    r.iteration,
                    r.mean_cost,
                    r.mean_goal_error,
                    r.successes,
                    ilqr.samples,
                    r.noiseless_goal_error
                        .map_or(String::new(), |e| format!("  noiseless {e:>8.4}")),
                    match (r.kl, r.eta) {
                        (Some(kl), Some(eta)) => format!("  KL {kl:>8.3}  η {eta:.3e}"),
                        _ => String::new(),
                    }
                )
            })
        .with_context(|| format!("condition {index}"))?;
        let xf = result
            .samples
            .last()
            .map(|s| s.final_state().to_vec())
            .unwrap_or_default();
        let shown: Vec<String> = xf.iter().take(8).map(|v| format!("{v:.4}")).collect();
        println!(
            "  {} after {} iterations ({:.2} s); last sample's final state [{}{}]",
            if result.succeeded {
                "SUCCESS"
            } else {
                "NOT SOLVED"
            },
            result.iterations.len(),
            start.elapsed().as_secs_f64(),
            shown.join(", "),
            if xf.len() > 8 { ", …" } else { "" }
        );
        all &= result.succeeded;
    }
    Ok(all)
}
