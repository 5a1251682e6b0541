//! `[ilqr]`: the settings of the local loop and its C-step (docs/design.md §4): N samples an
//! iteration, the KL bound ε = kl_step · T, the step rule, the optimiser, the success test.

use serde::{Deserialize, Serialize};

use crate::local::pi2::Pi2Params;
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
/// [`crate::local::optimizer::LocalOptimizer`], built by [`IlqrConfig::local_optimizer`].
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
        kl_bound(self.kl_step, t_len)
    }

    /// Whether the loop stops after an iteration with `successes` of `n` samples succeeding.
    pub fn done(&self, iteration: usize, successes: usize, n: usize) -> bool {
        successes as f64 >= self.success_fraction * n as f64 && iteration + 1 >= self.min_iterations
    }
}

/// ε = kl_step · T, the KL bound of one C-step over a horizon of `t_len` steps.
pub fn kl_bound(kl_step: f64, t_len: usize) -> f64 {
    kl_step * t_len as f64
}
