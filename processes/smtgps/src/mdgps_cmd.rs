//! `smtgps mdgps`: the MDGPS batch baseline on every condition of a config at once, in-process
//! (`smtgps_shared::method::mdgps`); writes its iterations, a summary and the trained policy (as the
//! checkpoint after the last task, so the experiments evaluate it as they do a sequential run's)
//! into the run directory.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Context;
use smtgps_outputs::mdgps_log::MdgpsLog;
use smtgps_shared::config::{Config, Override};
use smtgps_shared::local::trajectory::rollout_actor;
use smtgps_shared::method::error::RunError;
use smtgps_shared::method::experiment::make_cost;
use smtgps_shared::method::experiment::make_env;
use smtgps_shared::method::inproc::{run_mdgps, run_mdgps_sequential};
use smtgps_shared::method::mdgps::MdgpsOptions;
use smtgps_shared::policy::PolicyLearner;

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
    let overrides = Override::with_seed(&[], seed).map_err(anyhow::Error::msg)?;
    let (config, text) = Config::load_resolved(config_path, &overrides)?;
    smtgps_shared::parallel::set_threads(config.pipeline().threads);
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
    let samples = config.ilqr().samples;
    let mut log = MdgpsLog::new(&dir, samples);
    let mut seq = String::from("after_task,task,condition,final_goal_error,success\n");
    let observe =
        |r: &smtgps_shared::method::mdgps::IterationReport| eprintln!("{}", log.observe(r));
    if sequential {
        let mut env = make_env(&config)?;
        run_mdgps_sequential(&config, &mut learner, &options, observe, |m, learner| {
            after_task(&config, env.as_mut(), m, learner, &dir, &mut seq)
        })?;
    } else {
        run_mdgps(&config, &mut learner, &options, observe)?;
    }
    let tasks = config.run().task_order.len();
    if !sequential {
        learner.save(&dir.join(format!("learner-after-task{tasks}.bin")))?;
    }
    log.write_summary(&config, &options).context("results.md")?;
    let ok = log.last().iter().filter(|c| c.policy_success).count();
    println!(
        "smtgps mdgps: {} iterations in {:.1} s; the policy alone succeeds on {ok} of {}; results in {}",
        options.iterations,
        log.seconds(),
        log.last().len(),
        dir.display()
    );
    Ok(())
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
) -> Result<(), RunError> {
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
    std::fs::write(dir.join("results.csv"), &*seq).map_err(|e| RunError::Options(e.to_string()))
}
