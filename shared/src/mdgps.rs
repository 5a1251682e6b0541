//! MDGPS, the batch baseline (the paper's Algorithm 1; Montgomery & Levine 2016, the GPS
//! reference's `algorithm_mdgps`): every condition is known from the start, and each iteration
//! 1. samples N rollouts of each condition's local controller p_m,
//! 2. fits each condition's dynamics (its own GMM prior) and expands its cost around the samples,
//! 3. adapts each condition's step size from the improvement the last C-step predicted against
//!    the one it achieved (docs/design.md §4: mult = pred / (2 max(1e-4, pred − act)) clipped to
//!    [0.1, 5], the step multiplier kept in [min_step_mult, max_step_mult]),
//! 4. C-step: each p_m minimises its cost subject to KL(p_m ‖ π̄_m) ≤ kl_step · step_mult · T,
//!    with π̄_m the policy linearised at the condition's samples (its Jacobian; the same dual search as
//!    SMT-GPS's C-step, against the policy instead of the previous controller),
//! 5. S-step: trains π_θ on every condition's samples at once, each state labelled with the new
//!    local controller's action u = K_t x + k_t (no EWC term: nothing is sequential).
//!
//! As in the reference, the first iteration trains the policy on the initial controllers
//! before its C-step, so that the first linearisation is not of an untrained network.
//!
//! Rollouts are seeded from (run seed, condition, iteration, sample), the prior of condition m
//! from (run seed, m), as SMT-GPS's task m.

use thiserror::Error;

use crate::config::Config;
use crate::controller::LinearGaussianController;
use crate::cost::expansion::CostExpansion;
use crate::dynamics::{DynamicsError, LinearGaussianDynamics, fit_dynamics};
use crate::experiment::{ExperimentError, make_cost, make_env, starting_controller};
use crate::ilqr::{RolloutId, sample_rollouts};
use crate::lqr::{LqrError, LqrOptions, forward, update};
use crate::policy::{PolicyError, PolicyLearner, TaskData};
use crate::trajectory::{RolloutError, Trajectory, rollout_actor};

/// What can stop an MDGPS run.
#[derive(Debug, Error)]
pub enum MdgpsError {
    #[error(transparent)]
    Experiment(#[from] ExperimentError),
    #[error("rollout: {0}")]
    Rollout(#[from] RolloutError),
    #[error("dynamics fit: {0}")]
    Dynamics(#[from] DynamicsError),
    #[error("LQR: {0}")]
    Lqr(#[from] LqrError),
    #[error("policy: {0}")]
    Policy(#[from] PolicyError),
    #[error("{0}")]
    Options(String),
}

/// MDGPS's own settings (the rest is the config's `[ilqr]`, `[dynamics]` and `[policy]`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MdgpsOptions {
    /// Iterations of the whole loop.
    pub iterations: usize,
    /// Adam steps of each S-step.
    pub policy_steps: usize,
    /// Bounds of the step multiplier (GPS: 0.5 and 3).
    pub min_step_mult: f64,
    pub max_step_mult: f64,
}

impl MdgpsOptions {
    fn validate(&self) -> Result<(), MdgpsError> {
        if self.iterations == 0 || self.policy_steps == 0 {
            return Err(MdgpsError::Options(
                "iterations and policy steps must be ≥ 1".into(),
            ));
        }
        if !(self.min_step_mult > 0.0 && self.min_step_mult <= self.max_step_mult) {
            return Err(MdgpsError::Options(format!(
                "step multiplier bounds [{}, {}]: expected 0 < min ≤ max",
                self.min_step_mult, self.max_step_mult
            )));
        }
        Ok(())
    }
}

/// One condition's state after an iteration.
#[derive(Debug, Clone, PartialEq)]
pub struct ConditionReport {
    /// Index into `env.conditions`.
    pub condition: usize,
    /// Mean cost of the iteration's samples of p_m.
    pub mean_cost: f64,
    /// How many of them passed the success test at T.
    pub successes: usize,
    /// The policy alone (noiseless) after the iteration's S-step: final goal error and success.
    pub policy_error: f64,
    pub policy_success: bool,
    /// The step multiplier the C-step used.
    pub step_mult: f64,
}

/// One iteration.
#[derive(Debug, Clone, PartialEq)]
pub struct IterationReport {
    pub iteration: usize,
    pub conditions: Vec<ConditionReport>,
}

/// The expected cost of `controller` under linear-Gaussian `dynamics` and the quadratic
/// `expansion`: Σ_t ½ μ_tᵀ C_t μ_t + c_tᵀ μ_t + cc_t + ½ tr(C_t Σ_t), from the forward pass's
/// marginals N(μ_t, Σ_t) (the reference's `estimate_cost`).
pub fn expected_cost(
    dynamics: &LinearGaussianDynamics,
    expansion: &CostExpansion,
    controller: &LinearGaussianController,
) -> Result<f64, LqrError> {
    let m = forward(dynamics, controller)?;
    let (t_len, n) = (expansion.shape.t, expansion.shape.n());
    let mut total = 0.0;
    for t in 0..t_len {
        total += expansion.value(t, &m.mu[t * n..(t + 1) * n]);
        let cm = &expansion.cm[t * n * n..(t + 1) * n * n];
        let sigma = &m.sigma[t * n * n..(t + 1) * n * n];
        total += 0.5 * cm.iter().zip(sigma).map(|(c, s)| c * s).sum::<f64>();
    }
    Ok(total)
}

/// The step multiplier after a C-step that predicted `predicted` and achieved `actual`
/// improvement: mult = predicted / (2 max(1e-4, predicted − actual)) clipped to [0.1, 5], times
/// the current multiplier, kept in [lo, hi].
pub fn next_step_mult(current: f64, predicted: f64, actual: f64, lo: f64, hi: f64) -> f64 {
    let mult = (predicted / (2.0 * (predicted - actual).max(1e-4))).clamp(0.1, 5.0);
    (mult * current).clamp(lo, hi)
}

/// The S-step: `steps` Adam steps on every condition's samples, each state labelled with its
/// condition's controller's action (clipped to the limits) and weighted by its precision.
fn s_step(
    learner: &mut PolicyLearner,
    samples: &[&[Trajectory]],
    controllers: &[LinearGaussianController],
    limits: &[f64],
    steps: usize,
) -> Result<TaskData, MdgpsError> {
    let mut parts = Vec::with_capacity(samples.len());
    for (s, c) in samples.iter().zip(controllers) {
        let mut d = TaskData::from_samples(s, c)?;
        d.clip_targets(limits)?;
        parts.push(d);
    }
    let data = TaskData::merged(&parts.iter().collect::<Vec<_>>())?;
    learner.train(&data, steps)?;
    Ok(data)
}

/// What the previous iteration left for the step adjustment: the controller that drew its
/// samples and the dynamics and cost fitted to them.
struct Previous {
    controller: LinearGaussianController,
    dynamics: LinearGaussianDynamics,
    expansion: CostExpansion,
}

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

/// One condition's iteration: its N samples and the dynamics and cost expansion fitted to them.
struct Sampled {
    samples: Vec<Trajectory>,
    dynamics: LinearGaussianDynamics,
    expansion: CostExpansion,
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

/// Steps 1-2 for condition m: N samples of `controller` seeded at `iteration`, the dynamics
/// fitted to them with the condition's prior, and the cost expanded around them.
#[allow(clippy::too_many_arguments)]
fn sample_and_fit(
    config: &Config,
    env: &mut dyn smtgps_sim::env::Environment,
    conds: &Conditions,
    m: usize,
    controller: &LinearGaussianController,
    prior: &mut crate::dynamics::GmmPrior,
    run_seed: u64,
    iteration: usize,
) -> Result<Sampled, MdgpsError> {
    let ilqr = config.ilqr();
    let shape = controller.shape;
    let first = RolloutId {
        run_seed,
        task: conds.ids[m],
        iteration: iteration as u64,
        sample: 0,
    };
    let samples = sample_rollouts(
        env,
        &conds.states[m],
        controller,
        conds.costs[m].as_ref(),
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
    Ok(Sampled {
        samples,
        dynamics,
        expansion,
    })
}

/// Step 3: the step multiplier after the last C-step, from the improvement it predicted under
/// the previous fit against the one the new fit sees.
fn adjusted_step(
    step_mult: f64,
    previous: Option<&Previous>,
    controller: &LinearGaussianController,
    now: &Sampled,
    options: &MdgpsOptions,
) -> Result<f64, MdgpsError> {
    let Some(p) = previous else {
        return Ok(step_mult);
    };
    let before = expected_cost(&p.dynamics, &p.expansion, &p.controller)?;
    let predicted = expected_cost(&p.dynamics, &p.expansion, controller)?;
    let actual = expected_cost(&now.dynamics, &now.expansion, controller)?;
    Ok(next_step_mult(
        step_mult,
        before - predicted,
        before - actual,
        options.min_step_mult,
        options.max_step_mult,
    ))
}

/// The policy alone on condition m after an S-step, beside the iteration's samples.
fn condition_report(
    env: &mut dyn smtgps_sim::env::Environment,
    conds: &Conditions,
    m: usize,
    policy: &mut crate::policy::GlobalPolicy,
    sampled: &Sampled,
    step_mult: f64,
) -> Result<ConditionReport, MdgpsError> {
    let tr = rollout_actor(env, &conds.states[m], policy, None, conds.costs[m].as_ref())?;
    let x = tr.final_state();
    let s = &sampled.samples;
    Ok(ConditionReport {
        condition: conds.order[m],
        mean_cost: s.iter().map(Trajectory::total_cost).sum::<f64>() / s.len() as f64,
        successes: s.iter().filter(|t| env.is_success(t.final_state())).count(),
        policy_error: env.goal_error(x),
        policy_success: env.is_success(x),
        step_mult,
    })
}

/// Step 5: each condition's C-step against the policy linearised at its samples, bounded by
/// KL ≤ `eps[m]`; `etas` carries each condition's η to its next iteration.
fn c_steps(
    learner: &PolicyLearner,
    sampled: &[Sampled],
    etas: &mut [f64],
    eps: &[f64],
) -> Result<Vec<LinearGaussianController>, MdgpsError> {
    let policy = learner.policy();
    let mut next = Vec::with_capacity(sampled.len());
    for (m, s) in sampled.iter().enumerate() {
        let reference = policy.linearize_jacobian(&s.samples)?;
        let step = update(
            &s.dynamics,
            &s.expansion,
            &reference,
            etas[m],
            eps[m],
            &LqrOptions::default(),
        )?;
        etas[m] = step.next_eta;
        next.push(step.controller);
    }
    Ok(next)
}

/// The MDGPS loop on the tasks `tasks` (positions in `run.task_order`; each seeds its rollouts
/// and prior as that task), from their starting controllers or, for one task, from `start`.
/// Returns the final controllers and the last S-step's data.
fn mdgps_on(
    config: &Config,
    learner: &mut PolicyLearner,
    run_seed: u64,
    options: &MdgpsOptions,
    tasks: &[usize],
    start: Option<Start>,
    mut observe: impl FnMut(&IterationReport),
) -> Result<(Vec<LinearGaussianController>, TaskData), MdgpsError> {
    options.validate()?;
    let ilqr = config.ilqr();
    let conds = Conditions::of(config, tasks);
    let n = conds.len();
    let limits = config.action_limits();
    let mut env = make_env(config)?;
    let (mut controllers, kept, first_iteration) =
        starting_point(config, env.as_mut(), run_seed, &conds, start)?;
    // A policy trained before (on earlier tasks) is linearised as it is; an untrained one first
    // catches up with the initial controllers.
    let untrained = learner.normalization().is_none();
    let shape = controllers[0].shape;
    let mut priors: Vec<_> = (0..n)
        .map(|m| config.dynamics().prior_for_task(run_seed, conds.ids[m]))
        .collect();
    let mut etas = vec![ilqr.initial_eta; n];
    let mut step_mults = vec![1.0; n];
    let mut previous: Vec<Option<Previous>> = (0..n).map(|_| None).collect();
    let mut last_data = None;
    for it in 0..options.iterations {
        // 1-3: samples, dynamics and cost expansions of every condition; the step adjustment.
        let mut sampled = Vec::with_capacity(n);
        for m in 0..n {
            let s = sample_and_fit(
                config,
                env.as_mut(),
                &conds,
                m,
                &controllers[m],
                &mut priors[m],
                run_seed,
                first_iteration + it,
            )?;
            step_mults[m] = adjusted_step(
                step_mults[m],
                previous[m].as_ref(),
                &controllers[m],
                &s,
                options,
            )?;
            sampled.push(s);
        }
        let samples: Vec<&[Trajectory]> = sampled.iter().map(|s| &s.samples[..]).collect();
        // 4: on the first iteration the policy first catches up with the initial controllers.
        if it == 0 && untrained {
            s_step(
                learner,
                &samples,
                &controllers,
                &limits,
                options.policy_steps,
            )?;
        }
        // 5: the C-steps against the policy's linearisation around each condition's samples.
        let eps: Vec<f64> = step_mults
            .iter()
            .map(|m| ilqr.epsilon(shape.t) * m)
            .collect();
        let next = c_steps(learner, &sampled, &mut etas, &eps)?;
        // 6: the S-step: the policy imitates the new controllers at the samples' states (and
        // at the kept ones).
        let with_kept: Vec<Trajectory>;
        let labelled = if kept.is_empty() {
            samples
        } else {
            with_kept = samples[0].iter().chain(&kept).cloned().collect();
            vec![&with_kept[..]]
        };
        last_data = Some(s_step(
            learner,
            &labelled,
            &next,
            &limits,
            options.policy_steps,
        )?);
        let mut policy = learner.policy();
        let mut reports = Vec::with_capacity(n);
        for (m, (new, s)) in next.into_iter().zip(sampled).enumerate() {
            reports.push(condition_report(
                env.as_mut(),
                &conds,
                m,
                &mut policy,
                &s,
                step_mults[m],
            )?);
            previous[m] = Some(Previous {
                controller: std::mem::replace(&mut controllers[m], new),
                dynamics: s.dynamics,
                expansion: s.expansion,
            });
        }
        observe(&IterationReport {
            iteration: it,
            conditions: reports,
        });
    }
    let data = last_data.ok_or_else(|| MdgpsError::Options("no iteration ran".into()))?;
    Ok((controllers, data))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shape::Shape;

    #[test]
    fn the_step_multiplier_follows_the_gps_rule() {
        // Achieved what was predicted: mult = p / (2 · 1e-4) clipped to 5.
        assert_eq!(next_step_mult(1.0, 2.0, 2.0, 0.5, 3.0), 3.0);
        // Achieved half: mult = 2 / (2 · 1) = 1.
        assert_eq!(next_step_mult(1.0, 2.0, 1.0, 0.5, 3.0), 1.0);
        // Got worse: mult = 1 / (2 · 3) clipped to ≥ 0.1 → 1/6, kept ≥ 0.5.
        assert_eq!(next_step_mult(1.0, 1.0, -2.0, 0.5, 3.0), 0.5);
        assert!((next_step_mult(2.0, 1.0, -2.0, 0.1, 3.0) - 2.0 / 6.0).abs() < 1e-12);
    }

    #[test]
    fn expected_cost_of_a_deterministic_scalar_system_matches_its_rollout() {
        // x' = x + u, u = −0.5 x, x0 = 1 exactly: x_t = 0.5^t; cost ½ x² + ½ u² per step.
        let shape = Shape::new(4, 1, 1);
        let mut dynamics = LinearGaussianDynamics::zeros(shape);
        for t in 0..4 {
            dynamics.fm[t * 2] = 1.0;
            dynamics.fm[t * 2 + 1] = 1.0;
        }
        dynamics.x0mu[0] = 1.0;
        let mut controller = LinearGaussianController::zero(shape, 1e-12);
        controller.gain.iter_mut().for_each(|k| *k = -0.5);
        let mut expansion = CostExpansion::zeros(shape);
        for t in 0..4 {
            expansion.cm[t * 4] = 1.0;
            expansion.cm[t * 4 + 3] = 1.0;
        }
        let got = expected_cost(&dynamics, &expansion, &controller).unwrap();
        let want: f64 = (0..4).map(|t| 0.5f64.powi(2 * t) * (0.5 + 0.125)).sum();
        // The 1e-12 action variance adds ½ · 1e-12 per step and its propagation.
        assert!((got - want).abs() < 1e-9, "{got} vs {want}");
    }
}
