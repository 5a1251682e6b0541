//! `smtgps mdgps`: the MDGPS batch baseline on every condition of a config at once, in-process
//! (`smtgps_shared::mdgps`); writes its iterations, a summary and the trained policy (as the
//! checkpoint after the last task, so the experiments evaluate it as they do a sequential run's)
//! into the run directory.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use smtgps_shared::config::{Config, override_run_seed};
use smtgps_shared::experiment::make_cost;
use smtgps_shared::experiment::make_env;
use smtgps_shared::mdgps::{MdgpsError, MdgpsOptions, run_mdgps, run_mdgps_sequential};
use smtgps_shared::policy::PolicyLearner;
use smtgps_shared::trajectory::rollout_actor;

/// Runs MDGPS on `config_path` (seed overridden by `seed`; `policy_steps` Adam steps per
/// S-step and `iterations` iterations override `[mdgps]`) into `out` (default
/// `runs/<run.name>-mdgps`).
pub fn run(
    config_path: &Path,
    seed: Option<u64>,
    out: Option<PathBuf>,
    iterations: Option<usize>,
    policy_steps: Option<usize>,
    sequential: bool,
) -> anyhow::Result<()> {
    let text =
        std::fs::read_to_string(config_path).with_context(|| config_path.display().to_string())?;
    let text = match seed {
        Some(s) => override_run_seed(&text, s)
            .with_context(|| format!("{}: no run.seed to override", config_path.display()))?,
        None => text,
    };
    let config = Config::parse(&text, config_path)?;
    let run_seed = config.run().seed;
    let dir =
        out.unwrap_or_else(|| PathBuf::from("runs").join(format!("{}-mdgps", config.run().name)));
    std::fs::create_dir_all(&dir).with_context(|| dir.display().to_string())?;
    std::fs::write(dir.join("config.toml"), &text)
        .with_context(|| dir.join("config.toml").display().to_string())?;
    let defaults = config.mdgps_options();
    let options = MdgpsOptions {
        iterations: iterations.unwrap_or(defaults.iterations),
        policy_steps: policy_steps.unwrap_or(defaults.policy_steps),
        ..defaults
    };
    let env = make_env(&config)?;
    let d = env.dims();
    let mut learner = PolicyLearner::new(d.dx, d.du, config.policy().clone())?;
    let start = Instant::now();
    let mut csv = String::from(
        "iteration,condition,mean_cost,successes,samples,policy_final_error,policy_success,step_mult\n",
    );
    let samples = config.ilqr().samples;
    let mut last = Vec::new();
    let mut seq = String::from("after_task,task,condition,final_goal_error,success\n");
    let observe = |r: &smtgps_shared::mdgps::IterationReport| {
        for c in &r.conditions {
            let _ = writeln!(
                csv,
                "{},{},{:.6},{},{samples},{:.6},{},{:.4}",
                r.iteration,
                c.condition,
                c.mean_cost,
                c.successes,
                c.policy_error,
                if c.policy_success { "yes" } else { "no" },
                c.step_mult
            );
        }
        let ok = r.conditions.iter().filter(|c| c.policy_success).count();
        eprintln!(
            "mdgps iteration {} ({:.0} s): local successes {:?} of {samples}; the policy alone succeeds on {ok} of {}",
            r.iteration,
            start.elapsed().as_secs_f64(),
            r.conditions.iter().map(|c| c.successes).collect::<Vec<_>>(),
            r.conditions.len()
        );
        let _ = std::fs::write(dir.join("mdgps.csv"), &csv);
        last = r.conditions.clone();
    };
    if sequential {
        let mut env = make_env(&config)?;
        run_mdgps_sequential(
            &config,
            &mut learner,
            run_seed,
            &options,
            observe,
            |m, learner| after_task(&config, env.as_mut(), m, learner, &dir, &mut seq),
        )?;
    } else {
        run_mdgps(&config, &mut learner, run_seed, &options, observe)?;
    }
    let tasks = config.run().task_order.len();
    if !sequential {
        learner.save(&dir.join(format!("learner-after-task{tasks}.bin")))?;
    }
    let md = summary_md(
        &config,
        &options,
        samples,
        start.elapsed().as_secs_f64(),
        &last,
    );
    std::fs::write(dir.join("results.md"), md).context("results.md")?;
    let ok = last.iter().filter(|c| c.policy_success).count();
    println!(
        "smtgps mdgps: {} iterations in {:.1} s; the policy alone succeeds on {ok} of {}; results in {}",
        options.iterations,
        start.elapsed().as_secs_f64(),
        last.len(),
        dir.display()
    );
    Ok(())
}

/// `results.md`: the run's settings and the policy alone on each condition after the last
/// iteration.
fn summary_md(
    config: &Config,
    options: &MdgpsOptions,
    samples: usize,
    seconds: f64,
    last: &[smtgps_shared::mdgps::ConditionReport],
) -> String {
    let mut md = format!(
        "# smtgps MDGPS baseline\n\nSeed {}, conditions {:?} trained together, {} iterations of {} samples each, {} Adam steps per S-step, {seconds:.1} s.\n\
         The policy alone after the last iteration (noiseless):\n\n| condition | final goal error | success | local successes | step multiplier |\n|---|---|---|---|---|\n",
        config.run().seed,
        config.run().task_order,
        options.iterations,
        samples,
        options.policy_steps,
    );
    for c in last {
        let _ = writeln!(
            md,
            "| {} | {:.4} | {} | {}/{samples} | {:.2} |",
            c.condition,
            c.policy_error,
            if c.policy_success { "yes" } else { "no" },
            c.successes,
            c.step_mult
        );
    }
    md
}

/// After task m of a sequential run: its checkpoint, and the policy alone on every task so far
/// (a row of `results.csv` each, rewritten whole).
fn after_task(
    config: &Config,
    env: &mut dyn smtgps_sim::env::Environment,
    m: usize,
    learner: &PolicyLearner,
    dir: &Path,
    seq: &mut String,
) -> Result<(), MdgpsError> {
    learner.save(&dir.join(format!("learner-after-task{}.bin", m + 1)))?;
    let order = &config.run().task_order;
    let conditions = config.conditions();
    let mut policy = learner.policy();
    let mut ok = 0;
    for (i, &c) in order[..=m].iter().enumerate() {
        let cost = make_cost(config, &conditions[c]);
        let tr = rollout_actor(env, &conditions[c], &mut policy, None, cost.as_ref())?;
        let x = tr.final_state();
        let (e, yes) = (env.goal_error(x), env.is_success(x));
        ok += usize::from(yes);
        let _ = writeln!(seq, "{m},{i},{c},{e:.6},{}", if yes { "yes" } else { "no" });
    }
    eprintln!(
        "mdgps (sequential): after task {}, the policy alone succeeds on {ok} of {}",
        m + 1,
        m + 1
    );
    std::fs::write(dir.join("results.csv"), &*seq).map_err(|e| MdgpsError::Options(e.to_string()))
}
