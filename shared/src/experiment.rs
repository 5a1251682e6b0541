//! Building an experiment's environment and cost from its config.

use thiserror::Error;

use crate::config::{Config, ControllerConfig};
use crate::controller::LinearGaussianController;
use crate::cost::{Cost, PegCost, PendulumCost};
use crate::ilqr::{GuessedDynamicsInit, initial_controller_guessed};
use crate::lqr::LqrError;
use crate::search::{SearchKind, cross_entropy};
use crate::shape::Shape;
use crate::trajectory::{RolloutError, Trajectory, rollout};
use smtgps_sim::env::Environment;
use smtgps_sim::params::ParamError;
use smtgps_sim::peg::PegArm;
use smtgps_sim::pendulum::Pendulum;

/// An environment could not be built, or a rollout failed.
#[derive(Debug, Error)]
pub enum ExperimentError {
    /// The environment rejected its parameters.
    #[error("environment parameters: {0}")]
    Params(#[from] ParamError),
    /// A rollout failed.
    #[error(transparent)]
    Rollout(#[from] RolloutError),
    /// The initial controller's LQR failed.
    #[error("initial controller: {0}")]
    Lqr(#[from] LqrError),
    /// A condition index is out of range.
    #[error("condition {index} does not exist (the config has {count})")]
    Condition {
        /// Requested index.
        index: usize,
        /// How many there are.
        count: usize,
    },
}

/// A new environment for the experiment.
pub fn make_env(config: &Config) -> Result<Box<dyn Environment>, ExperimentError> {
    Ok(match config {
        Config::Pendulum(c) => Box::new(Pendulum::new(c.env.clone())?),
        Config::Peg(c) => Box::new(PegArm::new(c.env.clone())?),
    })
}

/// The cost of the experiment at `condition` (the arm's cost depends on its base offset).
pub fn make_cost(config: &Config, condition: &[f64]) -> Box<dyn Cost> {
    match config {
        Config::Pendulum(c) => Box::new(PendulumCost::new(c.cost.clone())),
        Config::Peg(c) => {
            let base = [
                condition.first().copied().unwrap_or(0.0),
                condition.get(1).copied().unwrap_or(0.0),
            ];
            Box::new(PegCost::new(c.cost.clone(), c.env.clone(), base))
        }
    }
}

/// The initial local controller of the config at `condition`: K = 0, k = 0, C = init_var · I,
/// or the [GPS] LQR on guessed dynamics that holds the condition's initial state.
pub fn initial_controller(
    config: &Config,
    env: &mut dyn Environment,
    condition: &[f64],
) -> Result<LinearGaussianController, ExperimentError> {
    let d = env.dims();
    let shape = Shape::new(d.horizon, d.dx, d.du);
    match config.controller() {
        ControllerConfig::Zero { init_var } => Ok(LinearGaussianController::zero(shape, *init_var)),
        ControllerConfig::GuessedDynamics {
            init_var,
            gains,
            stiffness,
            stiffness_vel,
            final_weight,
        } => {
            env.reset(condition)
                .map_err(|source| RolloutError::Sim { t: 0, source })?;
            let mut x0 = vec![0.0; d.dx];
            env.observe(&mut x0)
                .map_err(|source| RolloutError::Sim { t: 0, source })?;
            let init = GuessedDynamicsInit {
                gains: gains.clone(),
                init_var: *init_var,
                stiffness: *stiffness,
                stiffness_vel: *stiffness_vel,
                final_weight: *final_weight,
            };
            Ok(initial_controller_guessed(shape, &x0, d.dt, &init)?)
        }
    }
}

/// The controller the local loop of task `task` starts from: [`initial_controller`], or, under
/// `[search] kind = "cem"`, the best open-loop sequence of the cross-entropy search at
/// `condition` (K = 0, C = variance · I), seeded from (run seed, task).
pub fn starting_controller(
    config: &Config,
    env: &mut dyn Environment,
    condition: &[f64],
    cost: &dyn Cost,
    run_seed: u64,
    task: u64,
) -> Result<LinearGaussianController, ExperimentError> {
    let search = config.search();
    match search.kind {
        SearchKind::None => initial_controller(config, env, condition),
        SearchKind::Cem => {
            let d = env.dims();
            let shape = Shape::new(d.horizon, d.dx, d.du);
            let found = cross_entropy(
                env,
                condition,
                cost,
                &config.action_limits(),
                search,
                run_seed,
                task,
            )?;
            Ok(found.controller(shape, search.variance))
        }
    }
}

/// The outcome of one rollout on one condition.
#[derive(Debug, Clone, PartialEq)]
pub struct ConditionSummary {
    /// Index into the config's conditions.
    pub condition: usize,
    /// The condition vector.
    pub condition_vector: Vec<f64>,
    /// The trajectory.
    pub trajectory: Trajectory,
    /// Σ ℓ.
    pub total_cost: f64,
    /// Distance to the goal at the final state (|θ| wrapped, or metres).
    pub goal_error: f64,
    /// Whether the final state succeeds.
    pub success: bool,
}

/// Rolls the mean of `controller` out from condition `index` and summarises it.
pub fn summarise_mean_rollout(
    config: &Config,
    env: &mut dyn Environment,
    controller: &LinearGaussianController,
    index: usize,
) -> Result<ConditionSummary, ExperimentError> {
    let conditions = config.conditions();
    let cond = conditions.get(index).ok_or(ExperimentError::Condition {
        index,
        count: conditions.len(),
    })?;
    let cost = make_cost(config, cond);
    let trajectory = rollout(env, cond, controller, None, cost.as_ref())?;
    let xf = trajectory.final_state();
    Ok(ConditionSummary {
        condition: index,
        condition_vector: cond.clone(),
        total_cost: trajectory.total_cost(),
        goal_error: env.goal_error(xf),
        success: env.is_success(xf),
        trajectory,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    #[test]
    fn zero_torque_pendulum_falls_and_never_succeeds() {
        let config =
            Config::load(Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/pendulum.toml"))
                .expect("shipped config");
        let mut env = make_env(&config).unwrap();
        for i in 0..4 {
            let cond = config.conditions()[i].clone();
            let ctrl = initial_controller(&config, env.as_mut(), &cond).unwrap();
            let s = summarise_mean_rollout(&config, env.as_mut(), &ctrl, i).unwrap();
            assert!(!s.success, "a zero-torque pendulum cannot stand up: {s:?}");
            // The action cost is zero, so the total is Σ_t ½ (wrap(θ)² + 0.1 θ̇²) (the shipped
            // wrapped angle term, final multiplier 1).
            let cost = PendulumCost::new(match &config {
                Config::Pendulum(c) => c.cost.clone(),
                _ => unreachable!(),
            });
            let by_hand: f64 = (0..100)
                .map(|t| {
                    let x = s.trajectory.x(t);
                    let th = crate::cost::wrap_angle(x[0]);
                    0.5 * (th * th + 0.1 * x[1] * x[1])
                })
                .sum();
            assert!(
                (s.total_cost - by_hand).abs() < 1e-9 * by_hand,
                "{}",
                cost.params.w_u
            );
            assert!(s.trajectory.us.iter().all(|&u| u == 0.0));
        }
    }
}
