//! The first main job: each condition rolled out under the initial controller, summarised.

use std::path::Path;

use anyhow::Context;
use smtgps_shared::config::Config;
use smtgps_shared::experiment::{initial_controller, make_env, summarise_mean_rollout};

/// Loads `config_path`, rolls out every task condition in arrival order and prints a table.
pub fn run(config_path: &Path) -> anyhow::Result<()> {
    let config = Config::load(config_path)?;
    let mut env = make_env(&config).context("building the environment")?;
    let d = env.dims();
    println!(
        "smtgps: {} (T = {}, dX = {}, dU = {}, dt = {}), run '{}', the initial controller's mean action",
        config.environment(),
        d.horizon,
        d.dx,
        d.du,
        d.dt,
        config.run().name
    );
    println!(
        "{:>4} {:>9}  {:>26}  {:>12}  {:>10}  {:>7}",
        "task", "condition", "condition vector", "total cost", "goal error", "success"
    );
    let conditions = config.conditions();
    for (task, &index) in config.run().task_order.iter().enumerate() {
        let controller = initial_controller(&config, env.as_mut(), &conditions[index])
            .with_context(|| format!("initial controller of condition {index}"))?;
        let s = summarise_mean_rollout(&config, env.as_mut(), &controller, index)
            .with_context(|| format!("rolling out condition {index}"))?;
        let cond = format!(
            "{:?}",
            s.condition_vector
                .iter()
                .map(|v| (v * 1e4).round() / 1e4)
                .collect::<Vec<_>>()
        );
        println!(
            "{:>4} {:>9}  {:>26}  {:>12.3}  {:>10.4}  {:>7}",
            task + 1,
            index,
            cond,
            s.total_cost,
            s.goal_error,
            if s.success { "yes" } else { "no" }
        );
        let xf = s.trajectory.final_state();
        let shown: Vec<String> = xf.iter().take(8).map(|v| format!("{v:.4}")).collect();
        println!(
            "       final state x_T = [{}{}]",
            shown.join(", "),
            if xf.len() > 8 { ", …" } else { "" }
        );
    }
    Ok(())
}
