//! Algorithm 2 in one process: the [`Sequence`] driven by library calls, the same steps the
//! supervisor drives through the worker processes (its rollouts, fits, C-steps, D_m and S-steps
//! are seeded alike, so the two give the same local controllers, policies and final errors).
//! It serves studies and tests that want the whole method without processes.

use thiserror::Error;

use crate::config::Config;
use crate::cost::Cost;
use crate::local::error::IlqrError;
use crate::local::ilqr::LocalState;
use crate::local::rollout::{RolloutId, TaskEnv, TaskId, collect_rollouts};
use crate::local::task_loop::IterationReport;
use crate::local::task_loop::SampleOutcome;
use crate::local::trajectory::{RolloutError, Trajectory, rollout_actor};
use crate::method::experiment::{
    ExperimentError, fresh_start, make_cost, make_env, starting_controller,
};
use crate::method::observe::{At, Event, Observer, report_sampled};
use crate::method::sequence::{Next, Sequence};
use crate::policy::{PolicyError, PolicyLearner, RelabelTask, TaskData, train_task_relabelled};
use smtgps_sim::env::Environment;

/// What can stop the in-process Algorithm 2.
#[derive(Debug, Error)]
pub enum Algorithm2Error {
    #[error(transparent)]
    Experiment(#[from] ExperimentError),
    #[error("local loop: {0}")]
    Local(#[from] IlqrError),
    #[error("rollout: {0}")]
    Rollout(#[from] RolloutError),
    #[error("policy: {0}")]
    Policy(#[from] PolicyError),
}

/// One task's outcome.
#[derive(Debug, Clone)]
pub struct TaskOutcome {
    /// m, its place in `run.task_order`.
    pub task: usize,
    /// Its condition index.
    pub condition: usize,
    /// The iteration its local controller succeeded at, if it did.
    pub solved_at: Option<usize>,
    /// One report per iteration of its local loop.
    pub iterations: Vec<IterationReport>,
    /// The successful samples of D_m (0 if the task was not solved).
    pub train_samples: usize,
    /// The policy alone after this task, noiseless, on every task 0..=m: (final goal error,
    /// the hold test: the success test at x_T and at the `[ilqr] hold_steps` states before it);
    /// empty while there is no policy.
    pub policy: Vec<(f64, bool)>,
}

/// Runs Algorithm 2 on `config`'s tasks, training `learner` (fresh, or trained on tasks before
/// `first` when resuming); `observer` sees the same events the supervisor reports (and so the
/// same progress lines), `after_task` each task's outcome and the learner after it.
pub fn run_algorithm2(
    config: &Config,
    learner: &mut PolicyLearner,
    first: usize,
    observer: &mut dyn Observer,
    mut after_task: impl FnMut(&TaskOutcome, &PolicyLearner),
) -> Result<Vec<TaskOutcome>, Algorithm2Error> {
    let ilqr = config.ilqr().clone();
    let seed = config.run().seed;
    let order = config.run().task_order.clone();
    let conditions = config.conditions();
    let mut env = make_env(config)?;
    let mut seq = Sequence::new(&ilqr, config.search().retry_after, order.len(), first);
    let mut out = Vec::new();
    // The local loop's state and the task it is for.
    let mut state: Option<(usize, LocalState)> = None;
    let mut samples: Vec<Trajectory> = Vec::new();
    let mut train_samples = 0;
    let mut policy = Vec::new();
    // A D_m collected whose S-step waits until the policy is next needed: the sequence puts
    // the previous task's evaluation and end after it (see `Sequence`).
    let mut deferred: Option<DeferredStep> = None;
    loop {
        let next = seq.next();
        if let Some(d) = deferred.take_if(|d| next.task().is_none_or(|t| t >= d.task)) {
            d.train(config, env.as_mut(), learner)?;
        }
        let Some(m) = next.task() else { break };
        let Some(&ci) = order.get(m) else { break };
        let cond = &conditions[ci];
        let cost = make_cost(config, cond);
        let at = At {
            task: m,
            of: order.len(),
            condition: ci,
        };
        match next {
            Next::Finished => break,
            Next::Sample { iteration, .. } => {
                if state.as_ref().is_none_or(|(task, _)| *task != m) {
                    let init = starting_controller(config, env.as_mut(), cond, seed, m as u64)?;
                    let id = TaskId {
                        run_seed: seed,
                        task: m as u64,
                    };
                    let s = LocalState::new(init, &ilqr, config.dynamics(), id);
                    state = Some((m, s));
                }
                let (_, s) = state.as_ref().expect("set above");
                let mut task = TaskEnv {
                    env: env.as_mut(),
                    condition: cond,
                    cost: cost.as_ref(),
                };
                samples = s.sample(&mut task, &ilqr, iteration)?;
                let outcomes: Vec<SampleOutcome> = samples
                    .iter()
                    .map(|t| SampleOutcome::of(env.as_ref(), &ilqr, &t.xs, &t.costs))
                    .collect();
                let mut task = TaskEnv {
                    env: env.as_mut(),
                    condition: cond,
                    cost: cost.as_ref(),
                };
                let noiseless = s.noiseless_outcome(&mut task, &ilqr, iteration)?;
                let verdict = seq.sampled_with_noiseless(&outcomes, noiseless);
                let (n, max) = (ilqr.samples, ilqr.max_iterations);
                report_sampled(observer, at, &seq, verdict, n, max);
            }
            Next::Improve {
                iteration,
                fresh_start: fresh,
                ..
            } => {
                let (_, s) = state.as_mut().expect("sampled before");
                let mut task = TaskEnv {
                    env: env.as_mut(),
                    condition: cond,
                    cost: cost.as_ref(),
                };
                let step = s.improve(&mut task, &ilqr, &samples, iteration)?;
                seq.improved(step.kl, step.eta);
                if let Some(attempt) = fresh
                    && let Some(c) =
                        fresh_start(config, env.as_mut(), cond, seed, m as u64, attempt)?
                {
                    s.start_afresh(c, &ilqr);
                }
            }
            Next::CollectAndTrain { iteration, .. } => {
                let (_, s) = state.as_ref().expect("sampled before");
                let d_m = TaskStep {
                    config,
                    task: at,
                    condition: cond,
                    cost: cost.as_ref(),
                    iteration,
                };
                let (good, step) = collect(&d_m, env.as_mut(), s, &samples, observer)?;
                train_samples = good;
                deferred = Some(step);
                seq.trained();
            }
            Next::Evaluate { .. } => {
                policy = evaluate_policy(config, env.as_mut(), learner, &order[..=m])?;
                seq.evaluated();
            }
            Next::TaskDone { .. } => {
                let (local, solved_at) = seq.ending(m);
                let outcome = TaskOutcome {
                    task: m,
                    condition: ci,
                    solved_at,
                    iterations: local.reports().to_vec(),
                    train_samples: std::mem::take(&mut train_samples),
                    policy: std::mem::take(&mut policy),
                };
                observer.observe(&Event::TaskDone {
                    at,
                    solved: outcome.solved_at.is_some(),
                    last: outcome.iterations.last(),
                    policy_successes: outcome.policy.iter().filter(|p| p.1).count(),
                });
                after_task(&outcome, learner);
                out.push(outcome);
                seq.task_done();
            }
        }
    }
    Ok(out)
}

/// Task `task`'s D_m step: at its solved `iteration`, on `condition` with `cost`.
struct TaskStep<'a> {
    config: &'a Config,
    task: At,
    condition: &'a [f64],
    cost: &'a dyn Cost,
    iteration: usize,
}

/// A task's D_m, labelled, with what its S-step needs.
struct DeferredStep {
    task: usize,
    condition: Vec<f64>,
    controller: crate::local::controller::LinearGaussianController,
    data: TaskData,
}

impl DeferredStep {
    /// The S-step on the data (with the config's relabelling).
    fn train(
        self,
        config: &Config,
        env: &mut dyn Environment,
        learner: &mut PolicyLearner,
    ) -> Result<(), Algorithm2Error> {
        let cost = make_cost(config, &self.condition);
        train_task_relabelled(
            learner,
            &self.data,
            env,
            &RelabelTask {
                condition: &self.condition,
                cost: cost.as_ref(),
                controller: &self.controller,
                task: self.task as u64,
            },
            &config.action_limits(),
            &config.policy().relabel(),
            config.run().seed,
        )?;
        Ok(())
    }
}

/// D_m, the solved iteration's `samples` and `collect_samples` more of the controller, its
/// successful rollouts labelled by it: the successful rollouts' count and the S-step to take.
fn collect(
    step: &TaskStep<'_>,
    env: &mut dyn Environment,
    state: &LocalState,
    samples: &[Trajectory],
    observer: &mut dyn Observer,
) -> Result<(usize, DeferredStep), Algorithm2Error> {
    let config = step.config;
    let ilqr = config.ilqr();
    let seed = config.run().seed;
    let m = step.task.task as u64;
    let first = RolloutId {
        run_seed: seed,
        task: m,
        iteration: step.iteration as u64,
        sample: ilqr.samples as u64,
    };
    let mut task = TaskEnv {
        env: &mut *env,
        condition: step.condition,
        cost: step.cost,
    };
    let extra = collect_rollouts(
        &mut task,
        &state.controller,
        ilqr.noise_smoothing,
        first,
        config.pipeline().collect_samples,
        config.pipeline().collect_noise,
    )?;
    let dx = env.dims().dx;
    let good: Vec<Trajectory> = samples
        .iter()
        .chain(&extra)
        .filter(|t| ilqr.succeeds(&*env, &t.xs, dx))
        .cloned()
        .collect();
    observer.observe(&Event::Training {
        at: step.task,
        iteration: step.iteration,
        samples: good.len(),
    });
    let mut data = TaskData::from_samples(&good, &state.controller)?;
    data.clip_targets(&config.action_limits())?;
    let deferred = DeferredStep {
        task: step.task.task,
        condition: step.condition.to_vec(),
        controller: state.controller.clone(),
        data,
    };
    Ok((good.len(), deferred))
}

/// The policy alone, noiseless, on each of `tasks` (condition indices): (final goal error,
/// whether it passes the hold test).
fn evaluate_policy(
    config: &Config,
    env: &mut dyn Environment,
    learner: &PolicyLearner,
    tasks: &[usize],
) -> Result<Vec<(f64, bool)>, Algorithm2Error> {
    let conditions = config.conditions();
    let mut actor = learner.policy();
    let mut policy = Vec::with_capacity(tasks.len());
    for &cj in tasks {
        let c = &conditions[cj];
        let cost = make_cost(config, c);
        let tr = rollout_actor(env, c, &mut actor, None, cost.as_ref())?;
        let x = tr.final_state();
        let held = config.ilqr().succeeds(&*env, &tr.xs, tr.shape.dx);
        policy.push((env.goal_error(x), held));
    }
    Ok(policy)
}
