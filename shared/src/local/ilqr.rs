//! The trajectory-centric loop for one task condition (lines 3–8 of Algorithm 2): sample N
//! rollouts of the local controller, fit linear-Gaussian dynamics with the GMM prior, and take a
//! C-step (by default KL-bounded LQR; [`crate::local::optimizer`] has every optimiser), until the
//! controller's samples succeed or K iterations pass.
//!
//! The C-step of SMT-GPS is unconstrained (eq. 5); the bound KL(p_new ‖ p_prev) ≤ ε against the
//! previous controller (ε = kl_step · T) only keeps each step where the fitted dynamics are valid.

use crate::cost::expansion::CostExpansion;
use crate::local::config::IlqrConfig;
use crate::local::controller::LinearGaussianController;
use crate::local::error::IlqrError;
use crate::local::lqr::{DynamicsRef, LqrError, backward_unconstrained};
use crate::local::optimizer::{StepOutcome, StepProblem};
use crate::local::rollout::{RolloutId, TaskEnv, TaskId, sample_rollout};
use crate::local::task_loop::{IterationReport, LocalLoop, SampleOutcome, Verdict};
use crate::local::trajectory::Trajectory;
use crate::model::dynamics::{
    DynamicsConfig, FitOptions, GmmPrior, LinearGaussianDynamics, fit_dynamics,
};
use crate::shape::Shape;
use smtgps_sim::env::Environment;

/// The outcome of the loop on one condition.
#[derive(Debug, Clone)]
pub struct ConditionResult {
    /// The final local controller p_m.
    pub controller: LinearGaussianController,
    /// The last iteration's samples, from `controller` (the loop takes no step after the last
    /// iteration, so the controller returned is the one they measure).
    pub samples: Vec<Trajectory>,
    /// One report per iteration.
    pub iterations: Vec<IterationReport>,
    /// Whether the controller's samples met the success fraction.
    pub succeeded: bool,
    /// The last dynamics fitted (None if the first samples already succeeded).
    pub dynamics: Option<LinearGaussianDynamics>,
}

/// One C-step of the local loop (line 7 of Algorithm 2) by the optimiser of `config`
/// ([`IlqrConfig::local_optimizer`]: `optimizer`, and `step_rule` for the LQR), given the
/// dynamics fitted to an iteration's samples (`samples`: each one's states and actions). The
/// `best-eta` rule rolls candidates out in `env` at `condition`, seeded from `ids` (run seed,
/// task, iteration), so it is reproducible wherever it runs.
pub fn c_step<'a>(
    task: &mut TaskEnv<'_>,
    dynamics: impl Into<DynamicsRef<'a>>,
    samples: &[(&[f64], &[f64])],
    controller: &LinearGaussianController,
    eta: f64,
    config: &IlqrConfig,
    ids: RolloutId,
) -> Result<StepOutcome, IlqrError> {
    let mut problem = StepProblem {
        task: task.reborrow(),
        dynamics: dynamics.into(),
        samples,
        ids,
        reference: None,
        expansion: None,
        step_mult: 1.0,
    };
    config.local_optimizer().step(&mut problem, controller, eta)
}

/// Runs the loop on one condition from `initial` and reports every iteration to `progress`.
pub fn solve_condition(
    task: &mut TaskEnv<'_>,
    initial: LinearGaussianController,
    config: &IlqrConfig,
    dynamics_config: &DynamicsConfig,
    id: TaskId,
    progress: impl FnMut(&IterationReport),
) -> Result<ConditionResult, IlqrError> {
    let mut never = Restarts::never();
    solve_condition_restarting(
        task,
        initial,
        config,
        dynamics_config,
        id,
        &mut never,
        progress,
    )
}

/// A stalled local loop's fresh starts (see [`LocalLoop::fresh_start`]): after `after` iterations
/// in a row with no sample succeeding, `start(env, attempt)` gives the controller to start from
/// afresh (None: none, the loop goes on).
pub struct Restarts<'a> {
    /// Iterations in a row without a success before a fresh start (0: never).
    pub after: usize,
    /// The fresh start of attempt 1, 2, …
    #[allow(clippy::type_complexity)]
    pub start: Box<
        dyn FnMut(
                &mut dyn Environment,
                usize,
            ) -> Result<Option<LinearGaussianController>, IlqrError>
            + 'a,
    >,
}

impl Restarts<'_> {
    /// No fresh starts.
    pub fn never() -> Self {
        Restarts {
            after: 0,
            start: Box::new(|_, _| Ok(None)),
        }
    }
}

/// One condition's local optimiser between iterations (lines 4–7 of Algorithm 2): the local
/// controller p_m, the η its next dual search starts from, the task's GMM prior (seeded from
/// (run seed, task)) and the last dynamics fitted. Every driver of the local loop (the
/// single-process [`solve_condition`], the in-process Algorithm 2) samples and improves
/// through it.
pub struct LocalState {
    /// The current local controller.
    pub controller: LinearGaussianController,
    /// The η the next dual search starts from.
    pub eta: f64,
    /// The last dynamics fitted (None before the first fit).
    pub dynamics: Option<LinearGaussianDynamics>,
    prior: GmmPrior,
    fit_options: FitOptions,
    id: TaskId,
}

impl LocalState {
    /// Task `task`'s optimiser from `initial`.
    pub fn new(
        initial: LinearGaussianController,
        config: &IlqrConfig,
        dynamics_config: &DynamicsConfig,
        id: TaskId,
    ) -> Self {
        LocalState {
            controller: initial,
            eta: config.initial_eta,
            dynamics: None,
            prior: dynamics_config.prior_for_task(id.run_seed, id.task),
            fit_options: dynamics_config.fit_options(),
            id,
        }
    }

    /// Iteration `iteration`'s N rollouts of the controller (samples 0..N).
    pub fn sample(
        &self,
        task: &mut TaskEnv<'_>,
        config: &IlqrConfig,
        iteration: usize,
    ) -> Result<Vec<Trajectory>, IlqrError> {
        let mut noise = Vec::new();
        (0..config.samples)
            .map(|sample| {
                let id = self.id.rollout(iteration as u64, sample as u64);
                sample_rollout(
                    task,
                    &self.controller,
                    config.noise_smoothing,
                    id,
                    &mut noise,
                )
                .map_err(|source| IlqrError::Rollout {
                    iteration,
                    sample,
                    source,
                })
            })
            .collect()
    }

    /// The outcome of the controller's noiseless rollout (u = K x + k), if `config` asks for
    /// it (`noiseless_success`); it is not one of the iteration's samples (the fit never sees it).
    pub fn noiseless_outcome(
        &self,
        task: &mut TaskEnv<'_>,
        config: &IlqrConfig,
        iteration: usize,
    ) -> Result<Option<SampleOutcome>, IlqrError> {
        if !config.noiseless_success {
            return Ok(None);
        }
        let tr = task
            .rollout(&self.controller, None)
            .map_err(|source| IlqrError::Rollout {
                iteration,
                sample: config.samples,
                source,
            })?;
        Ok(Some(SampleOutcome::of(
            &*task.env, config, &tr.xs, &tr.costs,
        )))
    }

    /// The fit on iteration `iteration`'s `samples` and the C-step (lines 5–7): the controller
    /// is then the step's. Returns the step.
    pub fn improve(
        &mut self,
        task: &mut TaskEnv<'_>,
        config: &IlqrConfig,
        samples: &[Trajectory],
        iteration: usize,
    ) -> Result<StepOutcome, IlqrError> {
        let shape = self.controller.shape;
        let (t_len, dx, du) = (shape.t, shape.dx, shape.du);
        let n = samples.len();
        let mut xs = vec![0.0; n * t_len * dx];
        let mut us = vec![0.0; n * t_len * du];
        for (i, s) in samples.iter().enumerate() {
            xs[i * t_len * dx..(i + 1) * t_len * dx].copy_from_slice(&s.xs);
            us[i * t_len * du..(i + 1) * t_len * du].copy_from_slice(&s.us);
        }
        let fitted = fit_dynamics(&xs, &us, shape, n, &mut self.prior, &self.fit_options)
            .map_err(|source| IlqrError::Dynamics { iteration, source })?;
        let views: Vec<(&[f64], &[f64])> = samples.iter().map(|s| (&s.xs[..], &s.us[..])).collect();
        let ids = self.id.rollout(iteration as u64, 0);
        let step = c_step(
            task,
            &fitted,
            &views,
            &self.controller,
            self.eta,
            config,
            ids,
        )?;
        self.eta = step.next_eta;
        self.controller = step.controller.clone();
        self.dynamics = Some(fitted);
        Ok(step)
    }

    /// A stalled loop's fresh start: the controller is `fresh`, and η starts over.
    pub fn start_afresh(&mut self, fresh: LinearGaussianController, config: &IlqrConfig) {
        self.controller = fresh;
        self.eta = config.initial_eta;
    }
}

/// [`solve_condition`] with fresh starts of a stalled loop.
pub fn solve_condition_restarting(
    task: &mut TaskEnv<'_>,
    initial: LinearGaussianController,
    config: &IlqrConfig,
    dynamics_config: &DynamicsConfig,
    id: TaskId,
    restarts: &mut Restarts<'_>,
    mut progress: impl FnMut(&IterationReport),
) -> Result<ConditionResult, IlqrError> {
    let mut state = LocalState::new(initial, config, dynamics_config, id);
    let mut local = LocalLoop::new(config).with_retry_after(restarts.after);
    loop {
        let iteration = local.iteration();
        let samples = state.sample(task, config, iteration)?;
        let outcomes: Vec<SampleOutcome> = samples
            .iter()
            .map(|s| SampleOutcome::of(&*task.env, config, &s.xs, &s.costs))
            .collect();
        let noiseless = state.noiseless_outcome(task, config, iteration)?;
        match local.record_with_noiseless(&outcomes, noiseless) {
            Verdict::Step => {}
            verdict => {
                if let Some(r) = local.last() {
                    progress(r);
                }
                return Ok(ConditionResult {
                    controller: state.controller,
                    samples,
                    iterations: local.into_reports(),
                    succeeded: verdict == Verdict::Solved,
                    dynamics: state.dynamics,
                });
            }
        }
        let step = state.improve(task, config, &samples, iteration)?;
        local.stepped(step.kl, step.eta);
        if let Some(r) = local.last() {
            progress(r);
        }
        if let Some(attempt) = local.fresh_start()
            && let Some(c) = (restarts.start)(&mut *task.env, attempt)?
        {
            state.start_afresh(c, config);
        }
    }
}

/// `[controller]` settings of the initial controller from guessed dynamics [GPS `init_lqr`].
#[derive(Debug, Clone, PartialEq)]
pub struct GuessedDynamicsInit {
    /// Per-joint gains G of the guessed dynamics q' = q + dt q̇ + dt² G u, q̇' = q̇ + dt G u.
    pub gains: Vec<f64>,
    /// Variance scale: the quadratic cost is divided by it (C = init_var · …).
    pub init_var: f64,
    /// Stiffness on the joint angles.
    pub stiffness: f64,
    /// Relative stiffness on the joint velocities.
    pub stiffness_vel: f64,
    /// Multiplier of the cost at the last step.
    pub final_weight: f64,
}

/// The initial controller of [GPS]: the LQR that holds x0 under the guessed dynamics
/// q' = q + dt q̇ + dt² G u, q̇' = q̇ + dt G u (the first dU state entries are joint angles, the
/// next dU their velocities, the rest unmodelled), for the cost
/// ½ (y − ŷ)ᵀ diag(stiffness, stiffness·stiffness_vel, 0…, 1) (y − ŷ) / init_var, ŷ = [x0; 0].
pub fn initial_controller_guessed(
    shape: Shape,
    x0: &[f64],
    dt: f64,
    init: &GuessedDynamicsInit,
) -> Result<LinearGaussianController, LqrError> {
    let (t_len, dx, du, n) = (shape.t, shape.dx, shape.du, shape.n());
    let mut dyn_ = LinearGaussianDynamics::zeros(shape);
    for t in 0..t_len {
        let fm = &mut dyn_.fm[t * dx * n..(t + 1) * dx * n];
        for j in 0..du {
            let g = init.gains.get(j).copied().unwrap_or(1.0);
            // q_j' = q_j + dt q̇_j + dt² g_j u_j
            fm[j * n + j] = 1.0;
            fm[j * n + du + j] = dt;
            fm[j * n + dx + j] = dt * dt * g;
            // q̇_j' = q̇_j + dt g_j u_j
            fm[(du + j) * n + du + j] = 1.0;
            fm[(du + j) * n + dx + j] = dt * g;
        }
    }
    let mut diag = vec![0.0; n];
    for j in 0..du {
        diag[j] = init.stiffness;
        diag[du + j] = init.stiffness * init.stiffness_vel;
        diag[dx + j] = 1.0;
    }
    let mut cost = CostExpansion::zeros(shape);
    for t in 0..t_len {
        let w = if t + 1 == t_len {
            init.final_weight
        } else {
            1.0
        };
        for i in 0..n {
            let c = w * diag[i] / init.init_var;
            cost.cm[t * n * n + i * n + i] = c;
            let target = if i < dx { x0[i] } else { 0.0 };
            cost.cv[t * n + i] = -c * target;
        }
    }
    backward_unconstrained(&dyn_, &cost)
}
