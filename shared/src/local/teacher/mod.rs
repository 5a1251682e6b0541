//! The learned-model teacher (docs/design.md §4): a local controller found on a global model
//! fitted to the task's own transitions, so that the search costs environment steps only for
//! the rollouts that gather data and verify the controller.
//!
//! - [`crate::model::rff`]: the model, random-Fourier-feature ridge regression of Δx on (x, u).
//! - [`plan`]: trajectory optimisation on it (the cross-entropy method, box-constrained iLQR
//!   from many starts, the time-varying LQR gains about the plan).
//! - [`learn`]: the loop on the environment: gather, fit, plan, execute the linear-Gaussian
//!   controller, refit, and keep the cheapest controller that succeeds.

pub mod learn;
pub mod plan;

use serde::{Deserialize, Serialize};

use crate::model::features::Features;
use smtgps_sim::params::{ParamError, non_negative, positive};

/// `[model]`: the learned-model teacher's settings (used under `[search] kind = "model"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// The state features φ(x) the model sees ("state" or "angle-trig").
    pub observation: Features,
    /// Scales of φ(x), one per entry ([]: 1).
    pub input_scale: Vec<f64>,
    /// D, the random Fourier features.
    pub features: usize,
    /// ℓ, their length-scale (in the scaled inputs).
    pub length_scale: f64,
    /// λ, the ridge on the weights.
    pub ridge: f64,
    /// Rollouts of smooth random actions that seed the data.
    pub random_rollouts: usize,
    /// σ (steps) of their smoothing.
    pub random_smoothing: f64,
    /// The most plan-and-execute rounds on the environment.
    pub rounds: usize,
    /// Rounds run after the first success, to find a cheaper controller.
    pub refine: usize,
    /// The planner's action limits, × the actuator's (below 1 leaves the feedback room).
    pub plan_limit: f64,
    /// With `plan_limit` < 1: each round also plans at the full limits, and the plan within
    /// `plan_limit` is taken only when its model cost is at most (1 + this) × the full-limit
    /// plan's; otherwise the full-limit plan is (0: always the plan within `plan_limit`).
    pub plan_limit_share: f64,
    /// The cross-entropy method on the model: candidates per round, elites, rounds, the initial
    /// spread (× the limit), the smoothing σ (steps) and the share of the old mean kept.
    pub cem_population: usize,
    /// See `cem_population`.
    pub cem_elites: usize,
    /// See `cem_population`.
    pub cem_rounds: usize,
    /// See `cem_population`.
    pub cem_spread: f64,
    /// See `cem_population`.
    pub cem_smoothing: f64,
    /// See `cem_population`.
    pub cem_keep: f64,
    /// Starting sequences of the multi-start iLQR (besides the CEM's best and the last plan).
    pub starts: usize,
    /// The iLQR's most iterations per start.
    pub ilqr_iterations: usize,
    /// The iLQR stops a start when a step improves it by less than this share.
    pub ilqr_tolerance: f64,
    /// At this iLQR iteration, starts above prune_ratio × the best are dropped (0: never).
    pub prune_at: usize,
    /// See `prune_at`.
    pub prune_ratio: f64,
    /// Once a rollout is verified, each round also polishes the best verified teacher on the
    /// model corrected along its rollout (Abbeel, Quigley & Ng 2006: each step's prediction
    /// gets that rollout's residual at the same step, so the model reproduces it), by an iLQR
    /// within the plan's limits from that teacher run on the corrected model, and executes the
    /// polished plan when the corrected model scores it cheaper than the round's global plan.
    pub correct_refine: bool,
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            observation: Features::State,
            input_scale: Vec::new(),
            features: 200,
            length_scale: 1.5,
            ridge: 1e-3,
            random_rollouts: 1,
            random_smoothing: 4.0,
            rounds: 15,
            refine: 3,
            plan_limit: 1.0,
            plan_limit_share: 0.0,
            cem_population: 300,
            cem_elites: 40,
            cem_rounds: 6,
            cem_spread: 0.75,
            cem_smoothing: 3.0,
            cem_keep: 0.1,
            starts: 48,
            ilqr_iterations: 60,
            ilqr_tolerance: 1e-4,
            prune_at: 0,
            prune_ratio: 1.3,
            correct_refine: true,
        }
    }
}

impl ModelConfig {
    /// Checks every value's range; the error names the key.
    pub fn validate(&self) -> Result<(), ParamError> {
        for (key, v) in [
            ("features", self.features),
            ("random_rollouts", self.random_rollouts),
            ("rounds", self.rounds),
            ("cem_population", self.cem_population),
            ("cem_elites", self.cem_elites),
            ("cem_rounds", self.cem_rounds),
            ("starts", self.starts),
        ] {
            if v == 0 {
                return Err(ParamError::new(key, 0, "must be >= 1"));
            }
        }
        if self.cem_elites > self.cem_population {
            return Err(ParamError::new(
                "cem_elites",
                self.cem_elites,
                "must be <= cem_population",
            ));
        }
        positive("length_scale", self.length_scale)?;
        positive("ridge", self.ridge)?;
        positive("cem_spread", self.cem_spread)?;
        non_negative("cem_smoothing", self.cem_smoothing)?;
        non_negative("random_smoothing", self.random_smoothing)?;
        non_negative("ilqr_tolerance", self.ilqr_tolerance)?;
        positive("prune_ratio", self.prune_ratio)?;
        non_negative("plan_limit_share", self.plan_limit_share)?;
        if !(self.plan_limit > 0.0 && self.plan_limit <= 1.0) {
            return Err(ParamError::new(
                "plan_limit",
                self.plan_limit,
                "must be in (0, 1]",
            ));
        }
        if !(0.0..1.0).contains(&self.cem_keep) {
            return Err(ParamError::new(
                "cem_keep",
                self.cem_keep,
                "must be in [0, 1)",
            ));
        }
        if self
            .input_scale
            .iter()
            .any(|s| !(s.is_finite() && *s > 0.0))
        {
            return Err(ParamError::new(
                "input_scale",
                format!("{:?}", self.input_scale),
                "every entry must be finite and > 0",
            ));
        }
        Ok(())
    }
}
