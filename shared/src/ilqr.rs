//! The trajectory-centric loop for one task condition (lines 3–8 of Algorithm 2): sample N
//! rollouts of the local controller, fit linear-Gaussian dynamics with the GMM prior, and take a
//! C-step (by default KL-bounded LQR; [`crate::local_optimizer`] has every optimiser), until the
//! controller's samples succeed or K iterations pass.
//!
//! The C-step of SMT-GPS is unconstrained (eq. 5); the bound KL(p_new ‖ p_prev) ≤ ε against the
//! previous controller (ε = kl_step · T) only keeps each step where the fitted dynamics are valid.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::controller::LinearGaussianController;
use crate::cost::Cost;
use crate::cost::expansion::CostExpansion;
use crate::dynamics::{
    DynamicsError, FitOptions, GmmPrior, LinearGaussianDynamics, PriorOptions, fit_dynamics,
};
use crate::local_loop::{LocalLoop, SampleOutcome, Verdict};
pub use crate::local_optimizer::StepOutcome;
use crate::local_optimizer::StepProblem;
use crate::lqr::{DynamicsRef, LqrError, backward_unconstrained};
use crate::noise::smoothed_noise;
use crate::pi2::{Pi2Error, Pi2Params};
use crate::rng::Rng;
use crate::shape::Shape;
use crate::trajectory::{RolloutError, Trajectory, rollout};
use smtgps_sim::env::Environment;
use smtgps_sim::params::{ParamError, non_negative, positive};

/// `[ilqr]`: the loop's settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IlqrConfig {
    /// N, rollouts per iteration.
    pub samples: usize,
    /// K, the most iterations per condition.
    pub max_iterations: usize,
    /// Success stops the loop only from this many iterations on (0: at the first success).
    /// Iterating past the first success refines the controller (for the pendulum, from
    /// swinging through upright at T towards holding it there).
    pub min_iterations: usize,
    /// ε per time step: the total KL bound is kl_step · T nats.
    pub kl_step: f64,
    /// σ of the exploration noise's Gaussian smoothing, in steps (0: white noise).
    pub noise_smoothing: f64,
    /// The controller has succeeded when at least this fraction of an iteration's samples
    /// succeed (1.0: all of them).
    pub success_fraction: f64,
    /// Initial η of the dual search.
    pub initial_eta: f64,
    /// How each iteration chooses η (the C-step's rule).
    pub step_rule: StepRule,
    /// `best-eta`: the η candidates run from 10^lo to 10^hi in half-decade steps.
    pub eta_ladder: [f64; 2],
    /// `best-eta`: noisy rollouts (the same noise for every candidate) that score a candidate.
    pub evaluation_rollouts: usize,
    /// A sample succeeds when the environment's test holds at its final state and at the
    /// `hold_steps` states before it (0: the paper's test at T alone).
    pub hold_steps: usize,
    /// The controller has succeeded only if its noiseless rollout (the mean, u = K x + k)
    /// also passes the success test, beside `success_fraction` of its samples (false: the
    /// samples alone, the paper's rule). A controller whose noise carries its samples home
    /// while its mean stops short is a teacher the deterministic policy cannot imitate.
    pub noiseless_success: bool,
    /// The C-step's optimiser.
    pub optimizer: Optimizer,
    /// PI²: ε, the KL bound of the sample weights per step.
    pub pi2_kl_threshold: f64,
    /// PI²: the covariance damping d (0: the weighted sample covariance itself).
    pub pi2_covariance_damping: f64,
    /// PI²: the lower bound of the temperature η.
    pub pi2_min_temperature: f64,
}

/// The C-step's optimiser (the paper's local policy optimiser: iLQR or PI²); each value is one
/// [`crate::local_optimizer::LocalOptimizer`], built by [`IlqrConfig::local_optimizer`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Optimizer {
    /// The LQR backward pass on the fitted dynamics, η chosen by `step_rule`.
    Lqr,
    /// PI² on the samples' costs-to-go (no model): the feedforward terms and C; K is kept.
    Pi2,
    /// PI² while no sample succeeds at T (far from the goal), the LQR step once one does
    /// (to add feedback and refine), in the spirit of the GPS reference's PILQR.
    Pi2Lqr,
}

/// How the C-step picks the η of its backward pass.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum StepRule {
    /// GPS's dual search: the η whose controller has KL(p_new ‖ p_prev) = kl_step · T
    /// (docs/design.md §4); C = the LQR's Q_uu⁻¹.
    KlBound,
    /// A trust-region search on the system itself: one backward pass per η of `eta_ladder`
    /// around the current controller's mean rollout, each candidate (with the current C) scored
    /// by the mean cost of `evaluation_rollouts` noisy rollouts with common noise, the best one
    /// kept if it beats the current controller on the same noise. It adds feedback where the
    /// KL bound cannot (against a small-variance controller every gain is a large KL).
    BestEta,
}

impl Default for IlqrConfig {
    fn default() -> Self {
        Self {
            samples: 5,
            max_iterations: 50,
            min_iterations: 0,
            kl_step: 1.0,
            noise_smoothing: 2.0,
            success_fraction: 1.0,
            initial_eta: 1.0,
            step_rule: StepRule::KlBound,
            eta_ladder: [-6.0, 3.0],
            evaluation_rollouts: 5,
            hold_steps: 0,
            noiseless_success: false,
            optimizer: Optimizer::Lqr,
            pi2_kl_threshold: 1.0,
            pi2_covariance_damping: 2.0,
            pi2_min_temperature: 1e-3,
        }
    }
}

impl IlqrConfig {
    /// Checks every value's range; the error names the key.
    pub fn validate(&self) -> Result<(), ParamError> {
        if self.samples < 2 {
            return Err(ParamError::new(
                "samples",
                self.samples,
                "must be >= 2 (a dynamics fit needs two samples)",
            ));
        }
        if self.max_iterations == 0 {
            return Err(ParamError::new("max_iterations", 0, "must be >= 1"));
        }
        if self.min_iterations > self.max_iterations {
            return Err(ParamError::new(
                "min_iterations",
                self.min_iterations,
                format!("must be <= max_iterations ({})", self.max_iterations),
            ));
        }
        positive("kl_step", self.kl_step)?;
        non_negative("noise_smoothing", self.noise_smoothing)?;
        let f = self.success_fraction;
        if !(f.is_finite() && f > 0.0 && f <= 1.0) {
            return Err(ParamError::new("success_fraction", f, "must be in (0, 1]"));
        }
        positive("initial_eta", self.initial_eta)?;
        let [lo, hi] = self.eta_ladder;
        if !(lo.is_finite()
            && hi.is_finite()
            && lo <= hi
            && (-16.0..=16.0).contains(&lo)
            && (-16.0..=16.0).contains(&hi))
        {
            return Err(ParamError::new(
                "eta_ladder",
                format!("[{lo}, {hi}]"),
                "must be [lo, hi] with -16 <= lo <= hi <= 16 (decades of η)",
            ));
        }
        if self.evaluation_rollouts == 0 {
            return Err(ParamError::new("evaluation_rollouts", 0, "must be >= 1"));
        }
        self.pi2().validate()
    }

    /// The PI² step's settings.
    pub fn pi2(&self) -> Pi2Params {
        Pi2Params {
            kl_threshold: self.pi2_kl_threshold,
            covariance_damping: self.pi2_covariance_damping,
            min_temperature: self.pi2_min_temperature,
        }
    }

    /// Whether a trajectory (T × dX states, row-major) succeeds: the environment's test at the
    /// final state and at the `hold_steps` states before it.
    pub fn succeeds(&self, env: &dyn Environment, xs: &[f64], dx: usize) -> bool {
        let t_len = xs.len() / dx.max(1);
        (t_len.saturating_sub(self.hold_steps + 1)..t_len)
            .all(|t| env.is_success(&xs[t * dx..(t + 1) * dx]))
    }

    /// ε = kl_step · T, the KL bound of one step.
    pub fn epsilon(&self, t_len: usize) -> f64 {
        crate::local_optimizer::kl_bound(self.kl_step, t_len)
    }

    /// Whether the loop stops after an iteration with `successes` of `n` samples succeeding.
    pub fn done(&self, iteration: usize, successes: usize, n: usize) -> bool {
        successes as f64 >= self.success_fraction * n as f64 && iteration + 1 >= self.min_iterations
    }
}

/// `[dynamics]`: the GMM prior and the fit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DynamicsConfig {
    /// Upper bound on the GMM's clusters.
    pub max_clusters: usize,
    /// Transition points per cluster when choosing the cluster count.
    pub min_samples_per_cluster: usize,
    /// The prior keeps the last max_samples − 1 trajectories of the condition.
    pub max_samples: usize,
    /// Multiplier of the prior's weight.
    pub strength: f64,
    /// Ridge added to the xu block of the joint covariance before conditioning.
    pub regularization: f64,
}

impl Default for DynamicsConfig {
    fn default() -> Self {
        let p = PriorOptions::default();
        Self {
            max_clusters: p.max_clusters,
            min_samples_per_cluster: p.min_samples_per_cluster,
            max_samples: p.max_samples,
            strength: p.strength,
            regularization: FitOptions::default().regularization,
        }
    }
}

impl DynamicsConfig {
    /// Checks every value's range; the error names the key.
    pub fn validate(&self) -> Result<(), ParamError> {
        if self.max_clusters < 1 {
            return Err(ParamError::new("max_clusters", 0, "must be >= 1"));
        }
        if self.min_samples_per_cluster < 1 {
            return Err(ParamError::new(
                "min_samples_per_cluster",
                0,
                "must be >= 1",
            ));
        }
        if self.max_samples < 2 {
            return Err(ParamError::new(
                "max_samples",
                self.max_samples,
                "must be >= 2",
            ));
        }
        positive("strength", self.strength)?;
        non_negative("regularization", self.regularization)
    }

    /// A new task's empty GMM prior, seeded from (run seed, task): `run_seed ^ (task << 32)`.
    pub fn prior_for_task(&self, run_seed: u64, task: u64) -> GmmPrior {
        GmmPrior::new(self.prior_options(), run_seed ^ (task << 32))
    }

    /// The prior's options.
    pub fn prior_options(&self) -> PriorOptions {
        PriorOptions {
            max_clusters: self.max_clusters,
            min_samples_per_cluster: self.min_samples_per_cluster,
            max_samples: self.max_samples,
            strength: self.strength,
            ..PriorOptions::default()
        }
    }

    /// The fit's options.
    pub fn fit_options(&self) -> FitOptions {
        FitOptions {
            regularization: self.regularization,
            ..FitOptions::default()
        }
    }
}

/// Errors of the loop, each naming the stage.
#[derive(Debug, Error)]
pub enum IlqrError {
    /// A rollout failed.
    #[error("iteration {iteration}, sample {sample}: {source}")]
    Rollout {
        /// Iteration.
        iteration: usize,
        /// Sample index.
        sample: usize,
        /// Why.
        source: RolloutError,
    },
    /// The dynamics fit failed.
    #[error("iteration {iteration}: dynamics fit: {source}")]
    Dynamics {
        /// Iteration.
        iteration: usize,
        /// Why.
        source: DynamicsError,
    },
    /// The LQR step failed.
    #[error("iteration {iteration}: LQR: {source}")]
    Lqr {
        /// Iteration.
        iteration: usize,
        /// Why.
        source: LqrError,
    },
    /// The PI² step failed.
    #[error("iteration {iteration}: PI²: {source}")]
    Pi2 {
        /// Iteration.
        iteration: usize,
        /// Why.
        source: Pi2Error,
    },
    /// A stalled loop's fresh start (its search) failed.
    #[error("fresh start {attempt}: {why}")]
    FreshStart {
        /// Attempt.
        attempt: usize,
        /// Why.
        why: String,
    },
}

/// What one iteration saw and did.
#[derive(Debug, Clone, PartialEq)]
pub struct IterationReport {
    /// Iteration index (0-based).
    pub iteration: usize,
    /// Mean total cost of the iteration's samples.
    pub mean_cost: f64,
    /// Mean goal error of their final states.
    pub mean_goal_error: f64,
    /// How many of the samples succeeded.
    pub successes: usize,
    /// The goal error of the controller's noiseless rollout, where it was run
    /// (`noiseless_success`).
    pub noiseless_goal_error: Option<f64>,
    /// The KL of the step taken after sampling (None on the last, successful, iteration).
    pub kl: Option<f64>,
    /// The η of that step.
    pub eta: Option<f64>,
}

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

/// Draws the `sample`-th rollout of an iteration: seeded from (run seed, task, iteration,
/// sample), so it does not depend on which process or thread runs it.
#[allow(clippy::too_many_arguments)]
pub fn sample_rollout(
    env: &mut dyn Environment,
    condition: &[f64],
    controller: &LinearGaussianController,
    cost: &dyn Cost,
    noise_smoothing: f64,
    ids: RolloutId,
    noise: &mut Vec<f64>,
) -> Result<Trajectory, RolloutError> {
    rollout_noise(controller.shape, noise_smoothing, ids, noise);
    rollout(env, condition, controller, Some(noise), cost)
}

/// `count` rollouts of `controller` from `first` on: samples first.sample, first.sample + 1,
/// …, each seeded as [`sample_rollout`] seeds it.
pub fn sample_rollouts(
    env: &mut dyn Environment,
    condition: &[f64],
    controller: &LinearGaussianController,
    cost: &dyn Cost,
    noise_smoothing: f64,
    first: RolloutId,
    count: usize,
) -> Result<Vec<Trajectory>, RolloutError> {
    collect_rollouts(
        env,
        condition,
        controller,
        cost,
        noise_smoothing,
        first,
        count,
        1.0,
    )
}

/// D_m's extra rollouts: [`sample_rollouts`] with each rollout's noise multiplied by `scale`
/// (`[pipeline] collect_noise`; 1: the same rollouts, 0: the controller's mean). The labels stay
/// the controller's own, so a larger scale spreads D_m around its path while it steers.
#[allow(clippy::too_many_arguments)]
pub fn collect_rollouts(
    env: &mut dyn Environment,
    condition: &[f64],
    controller: &LinearGaussianController,
    cost: &dyn Cost,
    noise_smoothing: f64,
    first: RolloutId,
    count: usize,
    scale: f64,
) -> Result<Vec<Trajectory>, RolloutError> {
    let mut noise = Vec::new();
    (0..count as u64)
        .map(|j| {
            let id = RolloutId {
                sample: first.sample + j,
                ..first
            };
            rollout_noise(controller.shape, noise_smoothing, id, &mut noise);
            scale_noise(&mut noise, scale);
            rollout(env, condition, controller, Some(&noise), cost)
        })
        .collect()
}

/// Multiplies a rollout's noise by `scale` (exactly unchanged at 1, as the samplers rely on).
pub fn scale_noise(noise: &mut [f64], scale: f64) {
    if scale != 1.0 {
        noise.iter_mut().for_each(|v| *v *= scale);
    }
}

/// The exploration noise of rollout `ids`: smoothed standard-normal rows (T × dU) drawn from the
/// rollout's own seeded stream, written into `noise` (resized to T·dU).
pub fn rollout_noise(shape: Shape, noise_smoothing: f64, ids: RolloutId, noise: &mut Vec<f64>) {
    noise.resize(shape.t * shape.du, 0.0);
    let mut rng = Rng::for_rollout(ids.run_seed, ids.task, ids.iteration, ids.sample);
    smoothed_noise(&mut rng, shape.t, shape.du, noise_smoothing, noise);
}

/// The identity of one rollout, which also seeds it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct RolloutId {
    /// The run's seed.
    pub run_seed: u64,
    /// Task index (position in the arrival order).
    pub task: u64,
    /// Iteration within the task.
    pub iteration: u64,
    /// Sample index within the iteration.
    pub sample: u64,
}

/// One C-step of the local loop (line 7 of Algorithm 2) by the optimiser of `config`
/// ([`IlqrConfig::local_optimizer`]: `optimizer`, and `step_rule` for the LQR), given the
/// dynamics fitted to an iteration's samples (`samples`: each one's states and actions). The
/// `best-eta` rule rolls candidates out in `env` at `condition`, seeded from `ids` (run seed,
/// task, iteration), so it is reproducible wherever it runs.
#[allow(clippy::too_many_arguments)]
pub fn c_step<'a>(
    env: &mut dyn Environment,
    condition: &[f64],
    cost: &dyn Cost,
    dynamics: impl Into<DynamicsRef<'a>>,
    samples: &[(&[f64], &[f64])],
    controller: &LinearGaussianController,
    eta: f64,
    config: &IlqrConfig,
    ids: RolloutId,
) -> Result<StepOutcome, IlqrError> {
    let mut problem = StepProblem {
        env,
        condition,
        cost,
        dynamics: dynamics.into(),
        samples,
        ids,
    };
    config.local_optimizer().step(&mut problem, controller, eta)
}

/// Runs the loop on one condition from `initial` and reports every iteration to `progress`.
#[allow(clippy::too_many_arguments)]
pub fn solve_condition(
    env: &mut dyn Environment,
    condition: &[f64],
    cost: &dyn Cost,
    initial: LinearGaussianController,
    config: &IlqrConfig,
    dynamics_config: &DynamicsConfig,
    run_seed: u64,
    task: u64,
    progress: impl FnMut(&IterationReport),
) -> Result<ConditionResult, IlqrError> {
    let mut never = Restarts::never();
    solve_condition_restarting(
        env,
        condition,
        cost,
        initial,
        config,
        dynamics_config,
        run_seed,
        task,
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
    run_seed: u64,
    task: u64,
}

impl LocalState {
    /// Task `task`'s optimiser from `initial`.
    pub fn new(
        initial: LinearGaussianController,
        config: &IlqrConfig,
        dynamics_config: &DynamicsConfig,
        run_seed: u64,
        task: u64,
    ) -> Self {
        LocalState {
            controller: initial,
            eta: config.initial_eta,
            dynamics: None,
            prior: dynamics_config.prior_for_task(run_seed, task),
            fit_options: dynamics_config.fit_options(),
            run_seed,
            task,
        }
    }

    /// Iteration `iteration`'s N rollouts of the controller (samples 0..N).
    pub fn sample(
        &self,
        env: &mut dyn Environment,
        condition: &[f64],
        cost: &dyn Cost,
        config: &IlqrConfig,
        iteration: usize,
    ) -> Result<Vec<Trajectory>, IlqrError> {
        let mut noise = Vec::new();
        (0..config.samples)
            .map(|sample| {
                let id = RolloutId {
                    run_seed: self.run_seed,
                    task: self.task,
                    iteration: iteration as u64,
                    sample: sample as u64,
                };
                sample_rollout(
                    env,
                    condition,
                    &self.controller,
                    cost,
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
        env: &mut dyn Environment,
        condition: &[f64],
        cost: &dyn Cost,
        config: &IlqrConfig,
        iteration: usize,
    ) -> Result<Option<SampleOutcome>, IlqrError> {
        if !config.noiseless_success {
            return Ok(None);
        }
        let tr = rollout(env, condition, &self.controller, None, cost).map_err(|source| {
            IlqrError::Rollout {
                iteration,
                sample: config.samples,
                source,
            }
        })?;
        Ok(Some(SampleOutcome::of(&*env, config, &tr.xs, &tr.costs)))
    }

    /// The fit on iteration `iteration`'s `samples` and the C-step (lines 5–7): the controller
    /// is then the step's. Returns the step.
    pub fn improve(
        &mut self,
        env: &mut dyn Environment,
        condition: &[f64],
        cost: &dyn Cost,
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
        let ids = RolloutId {
            run_seed: self.run_seed,
            task: self.task,
            iteration: iteration as u64,
            sample: 0,
        };
        let step = c_step(
            env,
            condition,
            cost,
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
#[allow(clippy::too_many_arguments)]
pub fn solve_condition_restarting(
    env: &mut dyn Environment,
    condition: &[f64],
    cost: &dyn Cost,
    initial: LinearGaussianController,
    config: &IlqrConfig,
    dynamics_config: &DynamicsConfig,
    run_seed: u64,
    task: u64,
    restarts: &mut Restarts<'_>,
    mut progress: impl FnMut(&IterationReport),
) -> Result<ConditionResult, IlqrError> {
    let mut state = LocalState::new(initial, config, dynamics_config, run_seed, task);
    let mut local = LocalLoop::new(config).with_retry_after(restarts.after);
    loop {
        let iteration = local.iteration();
        let samples = state.sample(env, condition, cost, config, iteration)?;
        let outcomes: Vec<SampleOutcome> = samples
            .iter()
            .map(|s| SampleOutcome::of(&*env, config, &s.xs, &s.costs))
            .collect();
        let noiseless = state.noiseless_outcome(env, condition, cost, config, iteration)?;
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
        let step = state.improve(env, condition, cost, config, &samples, iteration)?;
        local.stepped(step.kl, step.eta);
        if let Some(r) = local.last() {
            progress(r);
        }
        if let Some(attempt) = local.fresh_start()
            && let Some(c) = (restarts.start)(env, attempt)?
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
