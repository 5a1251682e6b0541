//! The single-process MDGPS loop: [`Schedule`]'s steps taken in this process, one
//! [`ConditionState`] per condition (`smtgps mdgps`, the studies and the tests run it).

use crate::config::Config;
use crate::cost::expansion::CostExpansion;
use crate::local::controller::LinearGaussianController;
use crate::local::rollout::{RolloutId, TaskEnv, sample_rollouts};
use crate::local::trajectory::{Trajectory, rollout_actor};
use crate::method::experiment::{make_cost, make_env, starting_controller};
use crate::model::dynamics::{LinearGaussianDynamics, fit_dynamics};
use crate::policy::{PolicyLearner, TaskData};

use super::{
    ConditionReport, ConditionState, IterationReport, MdgpsError, MdgpsOptions, Next, OnSystem,
    Schedule,
};

/// Runs MDGPS on every condition of `config.run().task_order` at once, training `learner`;
/// reports each iteration to `observe`. Returns the final local controllers.
pub fn run_mdgps(
    config: &Config,
    learner: &mut PolicyLearner,
    run_seed: u64,
    options: &MdgpsOptions,
    observe: impl FnMut(&IterationReport),
) -> Result<Vec<LinearGaussianController>, MdgpsError> {
    let all: Vec<usize> = (0..config.run().task_order.len()).collect();
    Ok(mdgps_on(config, learner, run_seed, options, &all, None, observe)?.0)
}

/// Where a coupled refinement starts: the task's solved local controller, and the first
/// iteration number its rollouts are seeded with (after the solve's own iterations, so that
/// no rollout repeats one of the solve's).
#[derive(Debug, Clone)]
pub struct Start {
    pub controller: LinearGaussianController,
    pub first_iteration: usize,
    /// More trajectories whose states every S-step also labels with the new controller (the
    /// task's D_m, so that a refinement's S-step is not fitted to N samples alone).
    pub states: Vec<Trajectory>,
}

/// A coupled refinement of task `task` (a position in `run.task_order`) after Algorithm 2's
/// uncoupled solve and S-step: `options.iterations` MDGPS iterations on that condition alone,
/// from `start`, each C-step bounded by KL to the policy's linearisation and each S-step
/// carrying the learner's EWC anchors of the earlier tasks. Returns the refined controller and
/// the last S-step's data (the task's samples labelled with it).
pub fn refine_coupled(
    config: &Config,
    learner: &mut PolicyLearner,
    run_seed: u64,
    options: &MdgpsOptions,
    task: usize,
    start: Start,
    observe: impl FnMut(&IterationReport),
) -> Result<(LinearGaussianController, TaskData), MdgpsError> {
    let (mut controllers, data) = mdgps_on(
        config,
        learner,
        run_seed,
        options,
        &[task],
        Some(start),
        observe,
    )?;
    let controller = controllers
        .pop()
        .ok_or_else(|| MdgpsError::Options("no controller".into()))?;
    Ok((controller, data))
}

/// SMT-GPS with MDGPS's coupled C-step (issue 10's "MDGPS-style coupling"): the tasks arrive
/// one after another; each is solved by [`run_mdgps`]'s loop on its condition alone, the
/// S-steps carrying the EWC term of the earlier tasks (the learner's anchors), and then leaves
/// its anchor (θ_m, F_m on its last samples, λ_m). `after_task(m, learner)` sees the learner
/// after each task.
pub fn run_mdgps_sequential(
    config: &Config,
    learner: &mut PolicyLearner,
    run_seed: u64,
    options: &MdgpsOptions,
    mut observe: impl FnMut(&IterationReport),
    mut after_task: impl FnMut(usize, &PolicyLearner) -> Result<(), MdgpsError>,
) -> Result<(), MdgpsError> {
    for m in 0..config.run().task_order.len() {
        let (_, data) = mdgps_on(config, learner, run_seed, options, &[m], None, &mut observe)?;
        learner.train_task_steps(&data, 0)?;
        after_task(m, learner)?;
    }
    Ok(())
}

/// The conditions an MDGPS loop runs on: for each, its index into `env.conditions`, the task
/// id that seeds its rollouts and prior, its start state and its cost.
struct Conditions {
    order: Vec<usize>,
    ids: Vec<u64>,
    states: Vec<Vec<f64>>,
    costs: Vec<Box<dyn crate::cost::Cost>>,
}

impl Conditions {
    fn of(config: &Config, tasks: &[usize]) -> Self {
        let all = config.conditions();
        let order: Vec<usize> = tasks.iter().map(|&m| config.run().task_order[m]).collect();
        let states: Vec<Vec<f64>> = order.iter().map(|&c| all[c].clone()).collect();
        Self {
            ids: tasks.iter().map(|&m| m as u64).collect(),
            costs: states.iter().map(|c| make_cost(config, c)).collect(),
            order,
            states,
        }
    }

    fn len(&self) -> usize {
        self.order.len()
    }
}

/// The starting controllers (from `start` for one task, else each condition's configured
/// start), the trajectories every S-step also labels, and the first iteration's number.
fn starting_point(
    config: &Config,
    env: &mut dyn smtgps_sim::env::Environment,
    run_seed: u64,
    conds: &Conditions,
    start: Option<Start>,
) -> Result<(Vec<LinearGaussianController>, Vec<Trajectory>, usize), MdgpsError> {
    match start {
        Some(s) if conds.len() == 1 => Ok((vec![s.controller], s.states, s.first_iteration)),
        Some(_) => Err(MdgpsError::Options(
            "a given start is for one task only".into(),
        )),
        None => {
            let mut controllers = Vec::with_capacity(conds.len());
            for (m, c) in conds.states.iter().enumerate() {
                controllers.push(starting_controller(config, env, c, run_seed, conds.ids[m])?);
            }
            Ok((controllers, Vec::new(), 0))
        }
    }
}

/// Steps 1-2 for condition m: N samples of `controller` from `first` on (run seed, the
/// condition's task id, the iteration), the dynamics fitted to them with the condition's prior,
/// and the cost expanded around them.
fn sample_and_fit(
    config: &Config,
    env: &mut dyn smtgps_sim::env::Environment,
    conds: &Conditions,
    m: usize,
    controller: &LinearGaussianController,
    prior: &mut crate::model::dynamics::GmmPrior,
    first: RolloutId,
) -> Result<(Vec<Trajectory>, LinearGaussianDynamics, CostExpansion), MdgpsError> {
    let ilqr = config.ilqr();
    let shape = controller.shape;
    let mut task = TaskEnv {
        env,
        condition: &conds.states[m],
        cost: conds.costs[m].as_ref(),
    };
    let samples = sample_rollouts(
        &mut task,
        controller,
        ilqr.noise_smoothing,
        first,
        ilqr.samples,
    )?;
    let xs: Vec<f64> = samples.iter().flat_map(|t| t.xs.iter().copied()).collect();
    let us: Vec<f64> = samples.iter().flat_map(|t| t.us.iter().copied()).collect();
    let fit = config.dynamics().fit_options();
    let dynamics = fit_dynamics(&xs, &us, shape, samples.len(), prior, &fit)?;
    let expansion = CostExpansion::around_samples(
        conds.costs[m].as_ref(),
        shape,
        samples.iter().map(|t| (&t.xs[..], &t.us[..])),
    );
    Ok((samples, dynamics, expansion))
}

/// The S-step: `steps` Adam steps on every condition's samples (and the kept states, for one
/// condition), each state labelled with its condition's controller's action (clipped to the
/// limits) and weighted by its precision.
fn s_step(
    learner: &mut PolicyLearner,
    samples: &[Vec<Trajectory>],
    kept: &[Trajectory],
    states: &[ConditionState],
    limits: &[f64],
    steps: usize,
) -> Result<TaskData, MdgpsError> {
    let with_kept: Vec<Trajectory>;
    let labelled: Vec<&[Trajectory]> = if kept.is_empty() {
        samples.iter().map(|s| &s[..]).collect()
    } else {
        with_kept = samples[0].iter().chain(kept).cloned().collect();
        vec![&with_kept[..]]
    };
    let controllers: Vec<_> = states.iter().map(ConditionState::controller).collect();
    let n = labelled.len();
    let data = super::s_step_data(&labelled, &controllers[..n], limits)?;
    learner.train(&data, steps)?;
    Ok(data)
}

/// The policy alone on condition m after an S-step, beside the iteration's samples.
fn condition_report(
    env: &mut dyn smtgps_sim::env::Environment,
    conds: &Conditions,
    m: usize,
    policy: &mut crate::policy::GlobalPolicy,
    samples: &[Trajectory],
    step_mult: f64,
) -> Result<ConditionReport, MdgpsError> {
    let tr = rollout_actor(env, &conds.states[m], policy, None, conds.costs[m].as_ref())?;
    let x = tr.final_state();
    Ok(ConditionReport {
        condition: conds.order[m],
        mean_cost: samples.iter().map(Trajectory::total_cost).sum::<f64>() / samples.len() as f64,
        successes: samples
            .iter()
            .filter(|t| env.is_success(t.final_state()))
            .count(),
        policy_error: env.goal_error(x),
        policy_success: env.is_success(x),
        step_mult,
    })
}

/// The MDGPS loop on the tasks `tasks` (positions in `run.task_order`; each seeds its rollouts
/// and prior as that task), from their starting controllers or, for one task, from `start`:
/// [`Schedule`]'s steps in order. Returns the final controllers and the last S-step's data.
fn mdgps_on(
    config: &Config,
    learner: &mut PolicyLearner,
    run_seed: u64,
    options: &MdgpsOptions,
    tasks: &[usize],
    start: Option<Start>,
    mut observe: impl FnMut(&IterationReport),
) -> Result<(Vec<LinearGaussianController>, TaskData), MdgpsError> {
    super::check_options(options)?;
    let ilqr = config.ilqr();
    let conds = Conditions::of(config, tasks);
    let n = conds.len();
    let limits = config.action_limits();
    let mut env = make_env(config)?;
    let (controllers, kept, first_iteration) =
        starting_point(config, env.as_mut(), run_seed, &conds, start)?;
    let mut states: Vec<ConditionState> = controllers
        .into_iter()
        .map(|c| ConditionState::new(c, ilqr.initial_eta))
        .collect();
    let mut priors: Vec<_> = (0..n)
        .map(|m| config.dynamics().prior_for_task(run_seed, conds.ids[m]))
        .collect();
    let mut samples: Vec<Vec<Trajectory>> = vec![Vec::new(); n];
    // A policy trained before (on earlier tasks) is linearised as it is; an untrained one first
    // catches up with the initial controllers.
    let untrained = learner.normalization().is_none();
    let mut schedule = Schedule::new(n, options.iterations, untrained);
    let mut last_data = None;
    loop {
        match schedule.next() {
            Next::Sample {
                condition: m,
                iteration,
            } => {
                let first = RolloutId {
                    run_seed,
                    task: conds.ids[m],
                    iteration: (first_iteration + iteration) as u64,
                    sample: 0,
                };
                let (s, dynamics, expansion) = sample_and_fit(
                    config,
                    env.as_mut(),
                    &conds,
                    m,
                    states[m].controller(),
                    &mut priors[m],
                    first,
                )?;
                let (lo, hi) = (options.min_step_mult, options.max_step_mult);
                states[m].fitted(dynamics, expansion, lo, hi)?;
                samples[m] = s;
            }
            Next::CatchUp => {
                s_step(
                    learner,
                    &samples,
                    &[],
                    &states,
                    &limits,
                    options.policy_steps,
                )?;
            }
            Next::CStep {
                condition: m,
                iteration,
            } => {
                let reference = learner.policy().linearize_jacobian(&samples[m])?;
                let system = OnSystem {
                    task: TaskEnv {
                        env: env.as_mut(),
                        condition: &conds.states[m],
                        cost: conds.costs[m].as_ref(),
                    },
                    ids: RolloutId {
                        run_seed,
                        task: conds.ids[m],
                        iteration: (first_iteration + iteration) as u64,
                        sample: 0,
                    },
                };
                states[m].c_step(&reference, ilqr, system)?;
            }
            Next::Train { .. } => {
                let steps = options.policy_steps;
                let data = s_step(learner, &samples, &kept, &states, &limits, steps)?;
                last_data = Some(data);
            }
            Next::Report { iteration } => {
                let mut policy = learner.policy();
                let mut reports = Vec::with_capacity(n);
                for (m, state) in states.iter().enumerate() {
                    let mult = state.step_mult();
                    let (e, s) = (env.as_mut(), &samples[m]);
                    reports.push(condition_report(e, &conds, m, &mut policy, s, mult)?);
                }
                observe(&IterationReport {
                    iteration,
                    conditions: reports,
                });
            }
            Next::Finished => break,
        }
        schedule.done();
    }
    let data = last_data.ok_or_else(|| MdgpsError::Options("no iteration ran".into()))?;
    let controllers = states.into_iter().map(|s| s.controller().clone()).collect();
    Ok((controllers, data))
}
