//! A study of Algorithm 2 with a coupled refinement per task (issue 10, "MDGPS-style coupling
//! as an option"), on any config: each task is solved by the uncoupled local loop, its D_m
//! trained as the pipeline does (relabelling per the config), and then, with `REFINE=r`, `r`
//! MDGPS iterations on that task alone, from its solved controller: the C-step bounded by KL to
//! the policy's linearisation, each S-step carrying the earlier tasks' EWC anchors
//! (`smtgps_shared::method::inproc::refine_coupled`). Then the task's anchor is set.
//!
//! ```text
//! SEEDS=1,2,3 REFINE=5 cargo run --release -p smtgps-shared --example refine_study -- configs/peg.toml
//! ```
//!
//! Knobs: `SEEDS` (default the config's seed), `REFINE` coupled iterations per task (0),
//! `REFINE_STEPS` Adam steps per coupled S-step (1000), `REFINE_KEEP=1` every coupled S-step
//! also labels D_m's states with the new controller, `NOISY` noisy policy rollouts per task
//! in the evaluation (20), `COLLECT_SCALE` the extra D_m rollouts' noise variance × this (1), `VERBOSE=1` per-task lines, `TRACE=1` the peg's points over the last
//! steps of a failed rollout, `JOINT=1` evaluate the batch bound instead (a fresh policy trained
//! on every task's D_m at once, then relabelled on every task; `JOINT_MULT`).
//!
//! Prints per seed, after the last task: every task's noiseless final goal error (and whether it
//! succeeds), its noisy successes, and the teachers' own noiseless final errors.

mod support;

use std::error::Error;
use std::path::PathBuf;

use smtgps_shared::config::{Config, Override};
use smtgps_shared::local::controller::LinearGaussianController;
use smtgps_shared::local::ilqr::ConditionResult;
use smtgps_shared::local::rollout::{RolloutId, rollout_noise};
use smtgps_shared::local::trajectory::{Trajectory, rollout_actor};
use smtgps_shared::method::drive::Start;
use smtgps_shared::method::experiment::{make_cost, make_env, starting_controller};
use smtgps_shared::method::inproc::refine_coupled;
use smtgps_shared::method::mdgps::MdgpsOptions;
use smtgps_shared::policy::{GlobalPolicy, PolicyLearner, RelabelTask, TaskData, relabel_round};
use smtgps_sim::env::{Dims, Environment};
use support::StudyTask;

type Result<T> = std::result::Result<T, Box<dyn Error>>;

fn knob<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// After the last task, per task: (noiseless error, noiseless success, noisy successes).
type Row = (f64, bool, usize);

fn run(config: &Config, verbose: bool) -> Result<(Vec<Row>, Vec<f64>)> {
    let seed = config.run().seed;
    let refine = knob("REFINE", 0usize);
    let noisy = knob("NOISY", 20usize);
    let mut env = make_env(config)?;
    let d = env.dims();
    let mut learner = PolicyLearner::new(d.dx, d.du, config.policy().clone())?;
    let conditions = config.conditions();
    let order = config.run().task_order.clone();
    let mut teachers: Vec<LinearGaussianController> = Vec::new();
    let mut datasets: Vec<TaskData> = Vec::new();
    for (task, &ci) in order.iter().enumerate() {
        let cond = conditions[ci].clone();
        let cost = make_cost(config, &cond);
        let study_task = StudyTask {
            cond: &cond,
            cost: cost.as_ref(),
            index: task as u64,
        };
        let init = starting_controller(config, env.as_mut(), &cond, seed, task as u64)?;
        let r = study_task.solve(config, env.as_mut(), init, seed)?;
        let (good, data) = collect_task_data(config, env.as_mut(), &study_task, &r)?;
        study_task.train_relabelled(
            config,
            &mut learner,
            &data,
            env.as_mut(),
            &r.controller,
            seed,
        )?;
        let mut teacher = r.controller.clone();
        if refine > 0 {
            let (refined, c) = refine_task(config, &learner, &r, &good, &data, task, verbose)?;
            learner = refined;
            teacher = c;
        }
        teachers.push(teacher);
        datasets.push(data.clone());
        if verbose {
            print_task_line(
                config,
                env.as_mut(),
                &learner,
                &order[..=task],
                &r,
                good.len(),
            )?;
        }
    }
    if std::env::var("JOINT").is_ok_and(|v| v == "1") {
        learner = joint(config, env.as_mut(), &datasets, &teachers, verbose)?;
    }
    evaluate(config, env.as_mut(), &learner, &mut teachers, noisy)
}

/// Task `task`'s D_m: the solved controller's samples plus `collect_samples` extra rollouts
/// (the controller's covariance × `COLLECT_SCALE`), the successful ones labelled by the
/// controller, targets clipped to the action limits; returns (the successful samples, D_m).
fn collect_task_data(
    config: &Config,
    env: &mut dyn Environment,
    study_task: &StudyTask<'_>,
    r: &ConditionResult,
) -> Result<(Vec<Trajectory>, TaskData)> {
    let task = study_task.index;
    let seed = config.run().seed;
    let d = env.dims();
    let ilqr = config.ilqr();
    let limits = config.action_limits();
    let collect = config.pipeline().collect_samples;
    let k = r.iterations.len() as u64 - 1;
    // The extra D_m rollouts with the controller's covariance × COLLECT_SCALE (labels are
    // the controller's own, precision unchanged).
    let scale = knob("COLLECT_SCALE", 1.0f64);
    let mut collector = r.controller.clone();
    collector
        .chol_covar
        .iter_mut()
        .for_each(|c| *c *= scale.sqrt());
    let first = RolloutId {
        run_seed: seed,
        task,
        iteration: k,
        sample: ilqr.samples as u64,
    };
    let samples = study_task.samples_and_more(
        env,
        &r.samples,
        &collector,
        ilqr.noise_smoothing,
        first,
        collect,
    )?;
    let good: Vec<Trajectory> = samples
        .into_iter()
        .filter(|s| ilqr.succeeds(&*env, &s.xs, d.dx))
        .collect();
    if good.is_empty() {
        return Err(format!("task {task}: no successful sample for D_m").into());
    }
    let mut data = TaskData::from_samples(&good, &r.controller)?;
    data.clip_targets(&limits)?;
    Ok((good, data))
}

/// `REFINE` coupled MDGPS iterations on task `task` from its solved controller, on a copy of
/// `learner` without the task's own anchor; returns (the refined learner, the refined teacher).
fn refine_task(
    config: &Config,
    learner: &PolicyLearner,
    r: &ConditionResult,
    good: &[Trajectory],
    data: &TaskData,
    task: usize,
    verbose: bool,
) -> Result<(PolicyLearner, LinearGaussianController)> {
    let shape = r.controller.shape;
    let samples = config.ilqr().samples;
    // The anchor just set is task m's own: drop it for the refinement, which trains on
    // task m, and set it again after.
    let options = MdgpsOptions {
        iterations: knob("REFINE", 0usize),
        policy_steps: knob("REFINE_STEPS", 1000usize),
        min_step_mult: 0.5,
        max_step_mult: 3.0,
    };
    let mut anchors = learner.anchors().to_vec();
    anchors.pop();
    let mut fresh = PolicyLearner::new(shape.dx, shape.du, config.policy().clone())?;
    fresh.set_normalization(learner.normalization().cloned().ok_or("no normalisation")?)?;
    fresh.set_theta(learner.theta())?;
    for a in anchors {
        fresh.push_anchor(a)?;
    }
    let (c, refined) = refine_coupled(
        config,
        &mut fresh,
        &options,
        task,
        Start {
            controller: r.controller.clone(),
            first_iteration: r.iterations.len(),
            states: if knob("REFINE_KEEP", 0usize) == 1 {
                good.to_vec()
            } else {
                Vec::new()
            },
        },
        |it| {
            if verbose {
                let c = &it.conditions[0];
                println!(
                    "    refine {}: local {}/{} cost {:.1}, policy {:.4} m",
                    it.iteration, c.successes, samples, c.mean_cost, c.policy_error
                );
            }
        },
    )?;
    let merged = if knob("REFINE_KEEP", 0usize) == 1 {
        refined
    } else {
        TaskData::merged(&[data, &refined])?
    };
    fresh.train_task_steps(&merged, 0)?;
    Ok((fresh, c))
}

/// Prints the `VERBOSE` line of the last of `tasks` (indices into the conditions): its local
/// result, its D_m size and the policy's noiseless final error on every task so far.
fn print_task_line(
    config: &Config,
    env: &mut dyn Environment,
    learner: &PolicyLearner,
    tasks: &[usize],
    r: &ConditionResult,
    good: usize,
) -> Result<()> {
    let conditions = config.conditions();
    let task = tasks.len() - 1;
    let k = r.iterations.len() as u64 - 1;
    let mut line = String::new();
    let mut policy = learner.policy();
    for &cj in tasks {
        let c = &conditions[cj];
        let cost = make_cost(config, c);
        let tr = rollout_actor(env, c, &mut policy, None, cost.as_ref())?;
        line += &format!(" {:.3}", env.goal_error(tr.final_state()));
    }
    println!(
        "  task {task}: local solved {} at iteration {k}, D_m {good}; policy errors{line}",
        r.succeeded
    );
    Ok(())
}

/// After the last task, per task: the policy's noiseless and `noisy` noisy rollouts (with a
/// `TRACE` of a failed noiseless one) and the teacher's noiseless final error.
fn evaluate(
    config: &Config,
    env: &mut dyn Environment,
    learner: &PolicyLearner,
    teachers: &mut [LinearGaussianController],
    noisy: usize,
) -> Result<(Vec<Row>, Vec<f64>)> {
    let seed = config.run().seed;
    let d = env.dims();
    let ilqr = config.ilqr();
    let conditions = config.conditions();
    let order = &config.run().task_order;
    let mut policy = learner.policy();
    let mut rows = Vec::new();
    let mut teacher_errors = Vec::new();
    let shape = teachers[0].shape;
    let mut noise = Vec::new();
    for (task, &ci) in order.iter().enumerate() {
        let c = &conditions[ci];
        let cost = make_cost(config, c);
        let tr = rollout_actor(env, c, &mut policy, None, cost.as_ref())?;
        let x = tr.final_state();
        if std::env::var("TRACE").is_ok_and(|v| v == "1") && !env.is_success(x) {
            print_trace(&tr, task, d, &mut policy, &teachers[task]);
        }
        let mut wins = 0;
        for j in 0..noisy as u64 {
            let id = RolloutId {
                run_seed: seed,
                task: 1000 + task as u64,
                iteration: 1,
                sample: j,
            };
            rollout_noise(shape, ilqr.noise_smoothing, id, &mut noise);
            let tr = rollout_actor(env, c, &mut policy, Some(&noise), cost.as_ref())?;
            wins += env.is_success(tr.final_state()) as usize;
        }
        rows.push((env.goal_error(x), env.is_success(x), wins));
        let tr = rollout_actor(env, c, &mut teachers[task], None, cost.as_ref())?;
        teacher_errors.push(env.goal_error(tr.final_state()));
    }
    Ok((rows, teacher_errors))
}

/// Prints the `TRACE` of task `task`'s failed rollout `tr`: the peg's points against their
/// targets over the last steps, and the policy's and the teacher's actions at the last state.
fn print_trace(
    tr: &Trajectory,
    task: usize,
    d: Dims,
    policy: &mut GlobalPolicy,
    teacher: &LinearGaussianController,
) {
    // The peg's bottom and top points against their targets over the last steps.
    let targets = [0.0, 0.3, -0.5, 0.0, 0.3, -0.2];
    for t in [
        d.horizon - 30,
        d.horizon - 20,
        d.horizon - 10,
        d.horizon - 1,
    ] {
        let p = &tr.x(t)[14..20];
        let off: Vec<String> = p
            .iter()
            .zip(targets)
            .map(|(a, b)| format!("{:+.4}", a - b))
            .collect();
        println!(
            "    task {task} t {t}: bottom {} top {}",
            off[..3].join(" "),
            off[3..].join(" ")
        );
    }
    // The policy's action at the last state, and the teacher's at its clock step and at
    // every tenth step (u = K_τ x + k_τ).
    let x = tr.x(d.horizon - 1);
    let fmt = |u: &[f64]| {
        u.iter()
            .map(|v| format!("{v:+.1}"))
            .collect::<Vec<_>>()
            .join(" ")
    };
    let mut u = vec![0.0; d.du];
    policy.act(x, None, &mut u);
    println!("      policy u {}", fmt(&u));
    for tau in (0..d.horizon).step_by(10).chain([d.horizon - 1]) {
        teacher.action(tau, x, None, &mut u);
        println!("      teacher τ {tau} u {}", fmt(&u));
    }
}

/// The batch bound: a fresh policy trained on every task's D_m at once (`steps_per_task` ×
/// `JOINT_MULT` steps, default 2), then the config's relabelling rounds over every task at once
/// (each round's points of all tasks merged, `relabel_steps` × tasks steps).
fn joint(
    config: &Config,
    env: &mut dyn smtgps_sim::env::Environment,
    datasets: &[TaskData],
    teachers: &[LinearGaussianController],
    verbose: bool,
) -> Result<PolicyLearner> {
    let d = env.dims();
    let mut learner = PolicyLearner::new(d.dx, d.du, config.policy().clone())?;
    let relabel = config.policy().relabel();
    let limits = config.action_limits();
    let seed = config.run().seed;
    let mut grown = TaskData::merged(&datasets.iter().collect::<Vec<_>>())?;
    let steps = config.policy().steps_per_task * knob("JOINT_MULT", 2usize);
    learner.train(&grown, steps)?;
    let conditions = config.conditions();
    let order = &config.run().task_order;
    for round in 0..relabel.rounds {
        let mut parts = vec![grown.clone()];
        for (task, &ci) in order.iter().enumerate() {
            let cost = make_cost(config, &conditions[ci]);
            let teacher = RelabelTask {
                condition: &conditions[ci],
                cost: cost.as_ref(),
                controller: &teachers[task],
                task: task as u64,
            };
            parts.push(relabel_round(
                &learner, env, &teacher, &limits, &relabel, seed, round,
            )?);
        }
        grown = TaskData::merged(&parts.iter().collect::<Vec<_>>())?;
        learner.train(&grown, relabel.steps * order.len())?;
        if verbose {
            println!("  joint round {round}: {} points", grown.len());
        }
    }
    Ok(learner)
}

fn main() -> Result<()> {
    let path = PathBuf::from(
        std::env::args()
            .nth(1)
            .unwrap_or_else(|| "configs/peg.toml".into()),
    );
    let text = std::fs::read_to_string(&path)?;
    let base = Config::parse(&text, &path)?;
    let seeds: Vec<u64> = std::env::var("SEEDS")
        .map(|s| s.split(',').filter_map(|v| v.trim().parse().ok()).collect())
        .unwrap_or_else(|_| vec![base.run().seed]);
    let verbose = std::env::var("VERBOSE").is_ok_and(|v| v == "1");
    println!(
        "| seed | successes | noiseless final errors | noisy successes | teachers' noiseless errors |"
    );
    println!("|---|---|---|---|---|");
    for seed in seeds {
        let config = Config::parse_with(&text, &path, &Override::with_seed(&[], Some(seed))?)?;
        let (rows, teachers) = run(&config, verbose)?;
        let fmt = |v: &[f64]| {
            v.iter()
                .map(|e| format!("{e:.3}"))
                .collect::<Vec<_>>()
                .join(" ")
        };
        println!(
            "| {seed} | {} | {} | {} | {} |",
            rows.iter().filter(|r| r.1).count(),
            fmt(&rows.iter().map(|r| r.0).collect::<Vec<_>>()),
            rows.iter()
                .map(|r| r.2.to_string())
                .collect::<Vec<_>>()
                .join(" "),
            fmt(&teachers)
        );
    }
    Ok(())
}
