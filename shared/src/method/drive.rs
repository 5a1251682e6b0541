//! The one driver in one process: any [`Method`]'s requests served by library calls, the
//! same steps the supervisor drives through the worker processes. Rollouts, fits, C-steps, D_m
//! and S-steps are seeded alike in both, so the two give the same controllers, policies and
//! final errors. It serves `smtgps mdgps`, the studies and the tests that want a whole method
//! without processes.
//!
//! Each unit keeps the local state its C-step needs: a [`LocalState`] (fit and step in one,
//! against the previous controller) or a [`ConditionState`] with its own prior (against the
//! policy linearised at its samples).

use crate::config::Config;
use crate::cost::Cost;
use crate::cost::expansion::CostExpansion;
use crate::local::controller::LinearGaussianController;
use crate::local::ilqr::LocalState;
use crate::local::rollout::{RolloutId, TaskEnv, TaskId, collect_rollouts, sample_rollouts};
use crate::local::task_loop::{IterationReport, SampleOutcome};
use crate::local::trajectory::{Trajectory, rollout_actor};
use crate::method::error::RunError;
use crate::method::experiment::{fresh_start, make_cost, make_env, starting_controller};
use crate::method::interface::Method;
use crate::method::mdgps::{self, ConditionState, OnSystem};
use crate::method::observe::{At, Event, Observer, report_sampled};
use crate::method::request::{Against, Close, Done, Fed, Request, Train};
use crate::model::dynamics::{GmmPrior, LinearGaussianDynamics, fit_dynamics};
use crate::policy::{PolicyLearner, RelabelTask, TaskData, train_task_relabelled};
use smtgps_sim::env::Environment;

/// One task's outcome under a method that keeps a local loop per task.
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

/// What a [`Request::Close`] closed, as the driver's caller sees it.
#[derive(Debug, Clone, Copy)]
pub enum Closed<'a> {
    /// A task's outcome.
    Task(&'a TaskOutcome),
    /// An iteration over every unit.
    Iteration(&'a mdgps::IterationReport),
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

/// The units a driven method runs and where they start.
#[derive(Debug, Clone, Default)]
pub struct Units {
    /// The positions in `run.task_order` the units stand for (each seeds its rollouts and
    /// prior as that task); empty: every task of the order, in order.
    pub tasks: Vec<usize>,
    /// Where a single unit starts instead of its configured start.
    pub start: Option<Start>,
    /// The S-step's Adam steps when every unit trains at once (`[mdgps] policy_steps`).
    pub joint_steps: usize,
    /// The step multiplier's bounds of a C-step against the policy.
    pub step_mult: (f64, f64),
}

/// A unit's local state (see the module docs).
enum Local {
    Previous(Box<LocalState>),
    Policy {
        state: Box<ConditionState>,
        prior: Box<GmmPrior>,
    },
}

impl Local {
    fn controller(&self) -> &LinearGaussianController {
        match self {
            Local::Previous(s) => &s.controller,
            Local::Policy { state, .. } => state.controller(),
        }
    }
}

/// A task's D_m, labelled, with what its S-step needs (taken when the policy is next needed).
struct Deferred {
    task: usize,
    controller: LinearGaussianController,
    data: TaskData,
}

/// The environment with each unit's start state and cost.
struct World {
    env: Box<dyn Environment>,
    states: Vec<Vec<f64>>,
    costs: Vec<Box<dyn Cost>>,
}

impl World {
    /// Unit `unit`'s condition on the environment.
    fn task(&mut self, unit: usize) -> TaskEnv<'_> {
        TaskEnv {
            env: self.env.as_mut(),
            condition: &self.states[unit],
            cost: self.costs[unit].as_ref(),
        }
    }
}

/// The driver's state: the environment, each unit's condition, cost, local state and latest
/// samples, and what the last requests left for the next.
struct Driver<'a> {
    config: &'a Config,
    world: World,
    /// Per unit: its task position and condition index.
    ids: Vec<u64>,
    order: Vec<usize>,
    locals: Vec<Option<Local>>,
    samples: Vec<Vec<Trajectory>>,
    /// The rollouts' first iteration number (after a start's own iterations).
    first_iteration: usize,
    /// The start's controller, and the trajectories every joint S-step also labels.
    start: Option<LinearGaussianController>,
    kept: Vec<Trajectory>,
    deferred: Option<Deferred>,
    train_samples: usize,
    /// The last evaluation: per unit evaluated, (final goal error, hold test, success at T).
    evaluation: Vec<(f64, bool, bool)>,
    /// The last joint S-step's data.
    last_data: Option<TaskData>,
    joint_steps: usize,
    step_mult: (f64, f64),
}

/// Drives `method` on `config`'s tasks, training `learner` (fresh, or trained on the tasks
/// before a resumed method's first); `observer` sees the events the supervisor reports,
/// `closed` each closed task or iteration with the learner after it. Returns the units' last
/// controllers and the last joint S-step's data, if one ran.
pub fn drive(
    method: &mut dyn Method,
    config: &Config,
    units: Units,
    learner: &mut PolicyLearner,
    observer: &mut dyn Observer,
    mut closed: impl FnMut(Closed<'_>, &PolicyLearner) -> Result<(), RunError>,
) -> Result<(Vec<Option<LinearGaussianController>>, Option<TaskData>), RunError> {
    let mut d = Driver::new(config, units)?;
    let ilqr = config.ilqr();
    let all_at_once = method.serving().all_at_once;
    loop {
        let request = method.next();
        if let Some(deferred) = d.deferred.take_if(|t| due(request, t.task)) {
            d.train_deferred(deferred, learner)?;
        }
        let done = match request {
            Request::Finished => break,
            Request::Begin { unit } => {
                if d.locals[unit].is_none() || !all_at_once {
                    d.begin(unit, all_at_once)?;
                }
                Done::Begun
            }
            Request::Sample {
                unit,
                iteration,
                noiseless,
            } => {
                let (outcomes, noiseless) = d.sample(unit, iteration, noiseless)?;
                let fed = method.feed(Done::Sampled {
                    outcomes: &outcomes,
                    noiseless,
                })?;
                if let Fed::Judged(verdict) = fed {
                    let (samples, max) = (ilqr.samples, ilqr.max_iterations);
                    let last = method.history(unit).and_then(|h| h.reports.last());
                    report_sampled(observer, d.at(unit), last, verdict, samples, max);
                }
                continue;
            }
            Request::Improve {
                unit,
                iteration,
                against,
                fresh_start: fresh,
            } => {
                let (kl, eta) = d.improve(unit, iteration, against, learner)?;
                method.feed(Done::Improved { kl, eta })?;
                if let Some(attempt) = fresh
                    && let Some(Local::Previous(s)) = d.locals[unit].as_mut()
                {
                    let (seed, m) = (config.run().seed, d.ids[unit]);
                    let c = fresh_start(
                        config,
                        d.world.env.as_mut(),
                        &d.world.states[unit],
                        seed,
                        m,
                        attempt,
                    )?;
                    if let Some(c) = c {
                        s.start_afresh(c, ilqr);
                    }
                }
                continue;
            }
            Request::Train { what, iteration } => {
                d.train(what, iteration, learner, observer)?;
                Done::Trained
            }
            Request::Evaluate { units, .. } => {
                d.evaluate(units, learner)?;
                Done::Evaluated
            }
            Request::Close(what) => {
                d.close(method, what, observer, learner, &mut closed)?;
                Done::Closed
            }
        };
        method.feed(done)?;
    }
    let controllers = d
        .locals
        .iter()
        .map(|l| l.as_ref().map(|l| l.controller().clone()))
        .collect();
    Ok((controllers, d.last_data))
}

/// Whether task `task`'s deferred S-step must be taken before `request`: anything of a later
/// task or of its own, any other S-step, and the end (the evaluations and ends of earlier
/// tasks use the policy before it).
fn due(request: Request, task: usize) -> bool {
    match request {
        Request::Begin { unit } | Request::Sample { unit, .. } | Request::Improve { unit, .. } => {
            unit >= task
        }
        Request::Evaluate { policy_of, .. } => policy_of >= task,
        Request::Close(Close::Unit(unit)) => unit >= task,
        Request::Train { .. } | Request::Close(Close::Iteration(_)) | Request::Finished => true,
    }
}

impl<'a> Driver<'a> {
    fn new(config: &'a Config, units: Units) -> Result<Self, RunError> {
        let all = config.conditions();
        let tasks: Vec<usize> = if units.tasks.is_empty() {
            (0..config.run().task_order.len()).collect()
        } else {
            units.tasks
        };
        let order: Vec<usize> = tasks.iter().map(|&m| config.run().task_order[m]).collect();
        let states: Vec<Vec<f64>> = order.iter().map(|&c| all[c].clone()).collect();
        let n = tasks.len();
        let (start, kept, first_iteration) = match units.start {
            Some(s) if n == 1 => (Some(s.controller), s.states, s.first_iteration),
            Some(_) => {
                let why = "a given start is for one task only";
                return Err(RunError::Options(why.into()));
            }
            None => (None, Vec::new(), 0),
        };
        Ok(Driver {
            config,
            world: World {
                env: make_env(config)?,
                costs: states.iter().map(|c| make_cost(config, c)).collect(),
                states,
            },
            ids: tasks.iter().map(|&m| m as u64).collect(),
            order,
            locals: (0..n).map(|_| None).collect(),
            samples: vec![Vec::new(); n],
            first_iteration,
            start,
            kept,
            deferred: None,
            train_samples: 0,
            evaluation: Vec::new(),
            last_data: None,
            joint_steps: units.joint_steps,
            step_mult: units.step_mult,
        })
    }

    /// Unit `unit` as a task position and condition, for events.
    fn at(&self, unit: usize) -> At {
        At {
            task: self.ids[unit] as usize,
            of: self.config.run().task_order.len(),
            condition: self.order[unit],
        }
    }

    /// The rollouts' ids of `unit` at `iteration`, from sample 0.
    fn ids(&self, unit: usize, iteration: usize) -> RolloutId {
        RolloutId {
            run_seed: self.config.run().seed,
            task: self.ids[unit],
            iteration: (self.first_iteration + iteration) as u64,
            sample: 0,
        }
    }

    /// The unit's local state, from its starting controller (or the given start).
    fn begin(&mut self, unit: usize, all_at_once: bool) -> Result<(), RunError> {
        let config = self.config;
        let (seed, m) = (config.run().seed, self.ids[unit]);
        let init = match self.start.take() {
            Some(c) => c,
            None => starting_controller(
                config,
                self.world.env.as_mut(),
                &self.world.states[unit],
                seed,
                m,
            )?,
        };
        let ilqr = config.ilqr();
        self.locals[unit] = Some(if all_at_once {
            Local::Policy {
                state: Box::new(ConditionState::new(init, ilqr.initial_eta)),
                prior: Box::new(config.dynamics().prior_for_task(seed, m)),
            }
        } else {
            let id = TaskId {
                run_seed: seed,
                task: m,
            };
            Local::Previous(Box::new(LocalState::new(init, ilqr, config.dynamics(), id)))
        });
        Ok(())
    }

    /// N rollouts of the unit's controller at `iteration` (kept as its latest samples), their
    /// outcomes, and the noiseless rollout's if asked for.
    fn sample(
        &mut self,
        unit: usize,
        iteration: usize,
        noiseless: bool,
    ) -> Result<(Vec<SampleOutcome>, Option<SampleOutcome>), RunError> {
        let ilqr = self.config.ilqr();
        let first = self.ids(unit, iteration);
        let Some(local) = self.locals[unit].as_ref() else {
            return Err(RunError::Options(format!("unit {unit} not begun")));
        };
        let mut task = self.world.task(unit);
        let samples = match local {
            Local::Previous(s) => s.sample(&mut task, ilqr, iteration)?,
            Local::Policy { state, .. } => {
                let c = state.controller();
                sample_rollouts(&mut task, c, ilqr.noise_smoothing, first, ilqr.samples)?
            }
        };
        let noiseless = match local {
            Local::Previous(s) if noiseless => s.noiseless_outcome(&mut task, ilqr, iteration)?,
            _ => None,
        };
        let env = self.world.env.as_ref();
        let outcomes = samples
            .iter()
            .map(|t| SampleOutcome::of(env, ilqr, &t.xs, &t.costs))
            .collect();
        self.samples[unit] = samples;
        Ok((outcomes, noiseless))
    }

    /// The unit's fit and C-step on its latest samples: (KL, η) where the step says them.
    fn improve(
        &mut self,
        unit: usize,
        iteration: usize,
        against: Against,
        learner: &PolicyLearner,
    ) -> Result<(Option<f64>, f64), RunError> {
        let config = self.config;
        let ilqr = config.ilqr();
        let ids = self.ids(unit, iteration);
        let samples = &self.samples[unit];
        match (self.locals[unit].as_mut(), against) {
            (Some(Local::Previous(s)), Against::Previous) => {
                let step = s.improve(&mut self.world.task(unit), ilqr, samples, iteration)?;
                Ok((step.kl, step.eta))
            }
            (Some(Local::Policy { state, prior }), Against::Policy) => {
                let cost = self.world.costs[unit].as_ref();
                let (dynamics, expansion) = fit(config, samples, cost, state.controller(), prior)?;
                let (lo, hi) = self.step_mult;
                state.fitted(dynamics, expansion, lo, hi)?;
                let reference = learner.policy().linearize_jacobian(samples)?;
                let system = OnSystem {
                    task: self.world.task(unit),
                    ids,
                };
                state.c_step(&reference, ilqr, system)?;
                Ok((None, f64::NAN))
            }
            _ => Err(RunError::Options(format!(
                "unit {unit}: a C-step against {against:?} on a unit begun for the other kind"
            ))),
        }
    }

    /// An S-step: a task's D_m (trained when the policy is next needed), or every unit at once.
    fn train(
        &mut self,
        what: Train,
        iteration: usize,
        learner: &mut PolicyLearner,
        observer: &mut dyn Observer,
    ) -> Result<(), RunError> {
        match what {
            Train::Task(unit) => {
                let (good, deferred) = self.collect(unit, iteration, observer)?;
                self.train_samples = good;
                self.deferred = Some(deferred);
            }
            Train::CatchUp | Train::Joint => {
                let kept = if what == Train::Joint {
                    &self.kept[..]
                } else {
                    &[]
                };
                let data = self.joint_data(kept)?;
                learner.train(&data, self.joint_steps)?;
                if what == Train::Joint {
                    self.last_data = Some(data);
                }
            }
        }
        Ok(())
    }

    /// Every unit's samples (and the kept trajectories, for one unit), each state labelled
    /// with its unit's controller's action (clipped to the limits), weighted by its precision.
    fn joint_data(&self, kept: &[Trajectory]) -> Result<TaskData, RunError> {
        let with_kept: Vec<Trajectory>;
        let labelled: Vec<&[Trajectory]> = if kept.is_empty() {
            self.samples.iter().map(|s| &s[..]).collect()
        } else {
            with_kept = self.samples[0].iter().chain(kept).cloned().collect();
            vec![&with_kept[..]]
        };
        let mut controllers = Vec::with_capacity(labelled.len());
        for (u, local) in self.locals.iter().enumerate().take(labelled.len()) {
            let why = || RunError::Options(format!("unit {u} trained before it began"));
            controllers.push(local.as_ref().ok_or_else(why)?.controller());
        }
        let limits = self.config.action_limits();
        mdgps::s_step_data(&labelled, &controllers, &limits)
    }

    /// D_m of task `unit`: the solved iteration's samples and `collect_samples` more of its
    /// controller, the successful rollouts labelled by it: their count, and the S-step to take.
    fn collect(
        &mut self,
        unit: usize,
        iteration: usize,
        observer: &mut dyn Observer,
    ) -> Result<(usize, Deferred), RunError> {
        let config = self.config;
        let ilqr = config.ilqr();
        let first = RolloutId {
            sample: ilqr.samples as u64,
            ..self.ids(unit, iteration)
        };
        let controller = match &self.locals[unit] {
            Some(l) => l.controller().clone(),
            None => return Err(RunError::Options(format!("unit {unit} not begun"))),
        };
        let extra = collect_rollouts(
            &mut self.world.task(unit),
            &controller,
            ilqr.noise_smoothing,
            first,
            config.pipeline().collect_samples,
            config.pipeline().collect_noise,
        )?;
        let env = self.world.env.as_ref();
        let dx = env.dims().dx;
        let good: Vec<Trajectory> = self.samples[unit]
            .iter()
            .chain(&extra)
            .filter(|t| ilqr.succeeds(env, &t.xs, dx))
            .cloned()
            .collect();
        observer.observe(&Event::Training {
            at: self.at(unit),
            iteration,
            samples: good.len(),
        });
        let data = TaskData::for_task(
            &good,
            &controller,
            &config.action_limits(),
            config.pipeline().tube(),
            config.run().seed,
            self.ids[unit],
        )?;
        let deferred = Deferred {
            task: unit,
            controller,
            data,
        };
        Ok((good.len(), deferred))
    }

    /// A task's S-step on its D_m (with the config's relabelling).
    fn train_deferred(&mut self, d: Deferred, learner: &mut PolicyLearner) -> Result<(), RunError> {
        let config = self.config;
        let World { env, states, costs } = &mut self.world;
        train_task_relabelled(
            learner,
            &d.data,
            env.as_mut(),
            &RelabelTask {
                condition: &states[d.task],
                cost: costs[d.task].as_ref(),
                controller: &d.controller,
                task: self.ids[d.task],
            },
            &config.action_limits(),
            &config.policy().relabel(),
            config.run().seed,
        )?;
        Ok(())
    }

    /// The policy alone, noiseless, on units 0..`units`.
    fn evaluate(&mut self, units: usize, learner: &PolicyLearner) -> Result<(), RunError> {
        let mut actor = learner.policy();
        let mut out = Vec::with_capacity(units);
        for u in 0..units {
            let env = self.world.env.as_mut();
            let tr = rollout_actor(
                env,
                &self.world.states[u],
                &mut actor,
                None,
                self.world.costs[u].as_ref(),
            )?;
            let x = tr.final_state();
            let held = self.config.ilqr().succeeds(&*env, &tr.xs, tr.shape.dx);
            out.push((env.goal_error(x), held, env.is_success(x)));
        }
        self.evaluation = out;
        Ok(())
    }

    /// A task's outcome, or an iteration's report, to the caller.
    fn close(
        &mut self,
        method: &dyn Method,
        what: Close,
        observer: &mut dyn Observer,
        learner: &PolicyLearner,
        closed: &mut impl FnMut(Closed<'_>, &PolicyLearner) -> Result<(), RunError>,
    ) -> Result<(), RunError> {
        let evaluation = std::mem::take(&mut self.evaluation);
        match what {
            Close::Unit(unit) => {
                let history = method.history(unit);
                let outcome = TaskOutcome {
                    task: self.ids[unit] as usize,
                    condition: self.order[unit],
                    solved_at: history.and_then(|h| h.solved_at),
                    iterations: history.map_or(Vec::new(), |h| h.reports.to_vec()),
                    train_samples: std::mem::take(&mut self.train_samples),
                    policy: evaluation.iter().map(|e| (e.0, e.1)).collect(),
                };
                observer.observe(&Event::TaskDone {
                    at: self.at(unit),
                    solved: outcome.solved_at.is_some(),
                    last: outcome.iterations.last(),
                    policy_successes: outcome.policy.iter().filter(|p| p.1).count(),
                });
                closed(Closed::Task(&outcome), learner)
            }
            Close::Iteration(iteration) => {
                let env = self.world.env.as_ref();
                let mut conditions = Vec::with_capacity(self.samples.len());
                for (u, samples) in self.samples.iter().enumerate() {
                    let (policy_error, _, policy_success) = evaluation[u];
                    let step_mult = match &self.locals[u] {
                        Some(Local::Policy { state, .. }) => state.step_mult(),
                        _ => f64::NAN,
                    };
                    conditions.push(mdgps::ConditionReport {
                        condition: self.order[u],
                        mean_cost: samples.iter().map(Trajectory::total_cost).sum::<f64>()
                            / samples.len() as f64,
                        successes: samples
                            .iter()
                            .filter(|t| env.is_success(t.final_state()))
                            .count(),
                        policy_error,
                        policy_success,
                        step_mult,
                    });
                }
                let report = mdgps::IterationReport {
                    iteration,
                    conditions,
                };
                closed(Closed::Iteration(&report), learner)
            }
        }
    }
}

/// The dynamics fitted with `prior` to `samples` of `controller`, and `cost` expanded around
/// them.
fn fit(
    config: &Config,
    samples: &[Trajectory],
    cost: &dyn Cost,
    controller: &LinearGaussianController,
    prior: &mut GmmPrior,
) -> Result<(LinearGaussianDynamics, CostExpansion), RunError> {
    let shape = controller.shape;
    let xs: Vec<f64> = samples.iter().flat_map(|t| t.xs.iter().copied()).collect();
    let us: Vec<f64> = samples.iter().flat_map(|t| t.us.iter().copied()).collect();
    let options = config.dynamics().fit_options();
    let dynamics = fit_dynamics(&xs, &us, shape, samples.len(), prior, &options)?;
    let expansion =
        CostExpansion::around_samples(cost, shape, samples.iter().map(|t| (&t.xs[..], &t.us[..])));
    Ok((dynamics, expansion))
}
