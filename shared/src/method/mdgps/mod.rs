//! MDGPS, the batch baseline (the paper's Algorithm 1; Montgomery & Levine 2016, the GPS
//! reference's `algorithm_mdgps`): every condition is known from the start, and each iteration
//! 1. samples N rollouts of each condition's local controller p_m,
//! 2. fits each condition's dynamics (its own GMM prior) and expands its cost around the samples,
//! 3. adapts each condition's step size from the improvement the last C-step predicted against
//!    the one it achieved (docs/design.md §4: mult = pred / (2 max(1e-4, pred − act)) clipped to
//!    [0.1, 5], the step multiplier kept in [min_step_mult, max_step_mult]),
//! 4. C-step: each p_m minimises its cost subject to KL(p_m ‖ π̄_m) ≤ kl_step · step_mult · T,
//!    with π̄_m the policy linearised at the condition's samples (its Jacobian; the same dual search as
//!    SMT-GPS's C-step, against the policy instead of the previous controller). Under
//!    `[ilqr] step_rule = "best-eta"` (the pendulum's) the η of the Lagrangian cost − η log π̄_m
//!    is picked as SMT-GPS's best-η step picks it instead: one backward pass per rung of
//!    `eta_ladder`, the candidates rated by noisy rollouts on the system, the current
//!    controller kept unless one rates better (the step multiplier is then not used),
//! 5. S-step: trains π_θ on every condition's samples at once, each state labelled with the new
//!    local controller's action u = K_t x + k_t (no EWC term: nothing is sequential).
//!
//! As in the reference, the first iteration trains the policy on the initial controllers
//! before its C-step, so that the first linearisation is not of an untrained network.
//!
//! Rollouts are seeded from (run seed, condition, iteration, sample), the prior of condition m
//! from (run seed, m), as SMT-GPS's task m.
//!
//! The method is written once, free of I/O: [`Schedule`] orders the steps and
//! [`ConditionState`] takes steps 2-4 for one condition. [`run_mdgps`] drives them in one
//! process.

use crate::method::error::RunError;

pub use crate::config::mdgps::{MdgpsConfig, MdgpsOptions};

mod condition;
pub mod method;
mod schedule;
pub mod state;

pub use condition::{ConditionState, OnSystem, expected_cost, next_step_mult};
pub use schedule::{Next, Schedule};

/// Checks MDGPS's options before a run.
pub fn check_options(options: &MdgpsOptions) -> Result<(), RunError> {
    if options.iterations == 0 || options.policy_steps == 0 {
        return Err(RunError::Options(
            "iterations and policy steps must be ≥ 1".into(),
        ));
    }
    if !(options.min_step_mult > 0.0 && options.min_step_mult <= options.max_step_mult) {
        return Err(RunError::Options(format!(
            "step multiplier bounds [{}, {}]: expected 0 < min ≤ max",
            options.min_step_mult, options.max_step_mult
        )));
    }
    Ok(())
}

/// The S-step's data: every condition's `samples` (in condition order), each state labelled
/// with its condition's controller's action (clipped to the actuator `limits`) and weighted by
/// its precision. Every driver trains on this, so that they train on the same points.
pub fn s_step_data(
    samples: &[&[crate::local::trajectory::Trajectory]],
    controllers: &[&crate::local::controller::LinearGaussianController],
    limits: &[f64],
) -> Result<crate::policy::TaskData, RunError> {
    if samples.len() != controllers.len() {
        return Err(RunError::Options(format!(
            "{} conditions' samples but {} controllers",
            samples.len(),
            controllers.len()
        )));
    }
    let mut parts = Vec::with_capacity(samples.len());
    for (s, c) in samples.iter().zip(controllers) {
        let mut d = crate::policy::TaskData::from_samples(s, c)?;
        d.clip_targets(limits)?;
        parts.push(d);
    }
    Ok(crate::policy::TaskData::merged(
        &parts.iter().collect::<Vec<_>>(),
    )?)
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
