//! Building an experiment's environment and cost from its config.

use thiserror::Error;

use crate::config::{Config, ControllerConfig};
use crate::cost::{Cost, PegCost, PendulumCost, PendulumCostParams};
use crate::local::controller::LinearGaussianController;
use crate::local::ilqr::{GuessedDynamicsInit, initial_controller_guessed};
use crate::local::lqr::LqrError;
use crate::local::rollout::{TaskEnv, TaskId};
use crate::local::search::{SearchCost, SearchKind, cross_entropy_attempt};
use crate::local::trajectory::{RolloutError, Trajectory, rollout};
use crate::shape::Shape;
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
    /// The learned-model teacher failed.
    #[error("the learned-model teacher: {0}")]
    Teacher(#[from] crate::local::teacher::learn::TeacherError),
    /// The thread that ran the search panicked.
    #[error("the search's thread panicked (a bug: please report it with the config)")]
    Panicked,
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
        Config::Pendulum(c) => {
            Box::new(PendulumCost::new(c.cost.clone()).with_limit(c.env.max_torque))
        }
        Config::Peg(c) => {
            let base = [
                condition.first().copied().unwrap_or(0.0),
                condition.get(1).copied().unwrap_or(0.0),
            ];
            Box::new(PegCost::new(c.cost.clone(), c.env.clone(), base))
        }
    }
}

/// The cost `[search]` scores its candidates with at `condition`: [`make_cost`]'s under
/// `cost = "training"`; under `"running"` the same without the final emphasis (final multiplier
/// 1, applied to the last state only, and no precision term).
pub fn make_search_cost(config: &Config, condition: &[f64]) -> Box<dyn Cost> {
    if config.search().cost == SearchCost::Training {
        return make_cost(config, condition);
    }
    match config {
        Config::Pendulum(c) => Box::new(
            PendulumCost::new(PendulumCostParams {
                final_multiplier: 1.0,
                hold_window: 1,
                hold_l1: 0.0,
                ..c.cost.clone()
            })
            .with_limit(c.env.max_torque),
        ),
        Config::Peg(c) => {
            let mut peg = c.clone();
            peg.cost.final_multiplier = 1.0;
            make_cost(&Config::Peg(peg), condition)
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
/// `condition` (K = 0, C = variance · I) under [`make_search_cost`], seeded from (run seed, task).
pub fn starting_controller(
    config: &Config,
    env: &mut dyn Environment,
    condition: &[f64],
    run_seed: u64,
    task: u64,
) -> Result<LinearGaussianController, ExperimentError> {
    match fresh_start(config, env, condition, run_seed, task, 0)? {
        Some(c) => Ok(c),
        None => initial_controller(config, env, condition),
    }
}

/// The controller a local loop starts from on its `attempt`-th start (0: the first; a stalled
/// loop's fresh starts count on, see `[search] retry_after`): the cross-entropy search's best
/// sequence on that attempt's streams. None without a search (`kind = "none"`: starting again
/// from the same initial controller would repeat the stall).
pub fn fresh_start(
    config: &Config,
    env: &mut dyn Environment,
    condition: &[f64],
    run_seed: u64,
    task: u64,
    attempt: usize,
) -> Result<Option<LinearGaussianController>, ExperimentError> {
    let search = config.search();
    match search.kind {
        SearchKind::None => Ok(None),
        SearchKind::Cem => {
            let d = env.dims();
            let shape = Shape::new(d.horizon, d.dx, d.du);
            let cost = make_search_cost(config, condition);
            let mut on = TaskEnv {
                env,
                condition,
                cost: cost.as_ref(),
            };
            let id = TaskId { run_seed, task };
            let found =
                cross_entropy_attempt(&mut on, &config.action_limits(), search, id, attempt)?;
            Ok(Some(found.controller(shape, search.variance)))
        }
        SearchKind::Model => {
            let cost = make_search_cost(config, condition);
            let mut on = TaskEnv {
                env,
                condition,
                cost: cost.as_ref(),
            };
            let found = crate::local::teacher::learn::learn_teacher(
                &mut on,
                config.ilqr(),
                &config.action_limits(),
                config.model(),
                search.variance,
                (run_seed, task, attempt),
            )?;
            Ok(Some(found.controller))
        }
    }
}

/// [`fresh_start`] on a thread of its own, with an environment of its own made from `config`
/// (every rollout resets it, so the result is the same bit for bit), while this thread calls
/// `wait` about every `period`: a worker keeps its heartbeats going through a search that runs
/// for seconds.
pub fn fresh_start_beside(
    config: &Config,
    condition: &[f64],
    run_seed: u64,
    task: u64,
    attempt: usize,
    period: std::time::Duration,
    wait: &mut dyn FnMut(),
) -> Result<Option<LinearGaussianController>, ExperimentError> {
    std::thread::scope(|s| {
        let search = s.spawn(|| {
            let mut env = make_env(config)?;
            fresh_start(config, env.as_mut(), condition, run_seed, task, attempt)
        });
        let nap = period.min(std::time::Duration::from_millis(20));
        while !search.is_finished() {
            wait();
            std::thread::sleep(nap);
        }
        search.join().unwrap_or(Err(ExperimentError::Panicked))
    })
}

/// [`starting_controller`] computed as [`fresh_start_beside`] computes a fresh start.
pub fn starting_controller_beside(
    config: &Config,
    env: &mut dyn Environment,
    condition: &[f64],
    run_seed: u64,
    task: u64,
    period: std::time::Duration,
    wait: &mut dyn FnMut(),
) -> Result<LinearGaussianController, ExperimentError> {
    match fresh_start_beside(config, condition, run_seed, task, 0, period, wait)? {
        Some(c) => Ok(c),
        None => initial_controller(config, env, condition),
    }
}

/// The fresh starts of a stalled local loop at `condition` of task `task` under `config`'s
/// `[search] retry_after`, for [`crate::local::ilqr::solve_condition_restarting`].
pub fn restarts<'a>(
    config: &'a Config,
    condition: &'a [f64],
    run_seed: u64,
    task: u64,
) -> crate::local::ilqr::Restarts<'a> {
    crate::local::ilqr::Restarts {
        after: config.search().retry_after,
        start: Box::new(move |env, attempt| {
            fresh_start(config, env, condition, run_seed, task, attempt).map_err(|e| {
                crate::local::error::IlqrError::FreshStart {
                    attempt,
                    why: e.to_string(),
                }
            })
        }),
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
            // The action cost is zero, so the total is Σ_t ½ m_t (wrap(θ)² + 0.1 θ̇²) (the
            // shipped wrapped angle term; m_t = 20 over the last 40 states, 1 before), plus
            // l1 √(α + wrap(θ)²) over those 40 states.
            let cost = PendulumCost::new(match &config {
                Config::Pendulum(c) => c.cost.clone(),
                _ => unreachable!(),
            });
            let (l1, alpha) = (cost.params.hold_l1, cost.params.l1_alpha);
            let by_hand: f64 = (0..100)
                .map(|t| {
                    let x = s.trajectory.x(t);
                    let th = crate::cost::wrap_angle(x[0]);
                    let (m, l) = if t >= 60 { (20.0, l1) } else { (1.0, 0.0) };
                    0.5 * m * (th * th + 0.1 * x[1] * x[1]) + l * (alpha + th * th).sqrt()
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

    #[test]
    fn the_running_search_cost_drops_the_final_emphasis_only() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
        let Config::Pendulum(mut pend) = Config::load(root.join("pendulum.toml")).unwrap() else {
            panic!("pendulum config");
        };
        pend.cost.hold_window = 20;
        pend.cost.final_multiplier = 10.0;
        pend.cost.hold_l1 = 0.5;
        pend.cost.l1_alpha = 0.01;
        let x = [0.3, -0.5];
        let u = [0.7];
        for kind in [SearchCost::Training, SearchCost::Running] {
            pend.search.cost = kind;
            let config = Config::Pendulum(pend.clone());
            let train = make_cost(&config, &[0.5, 0.0]);
            let search = make_search_cost(&config, &[0.5, 0.0]);
            // ½ w_u u² + ½ (w_x θ² + w_v θ̇²) × the multiplier, and l1 √(α + θ²) = 0.5 · √0.1,
            // over the last 20 states.
            let by_hand = |m: f64, l1: f64| {
                0.5e-3 * 0.49 + 0.5 * m * (0.09 + 0.1 * 0.25) + l1 * 0.1f64.sqrt()
            };
            for to_go in [0, 19, 20, 99] {
                let (m, l1) = if to_go < 20 { (10.0, 0.5) } else { (1.0, 0.0) };
                assert!((train.value(&x, &u, to_go) - by_hand(m, l1)).abs() < 1e-12);
                let expect = if kind == SearchCost::Running {
                    (1.0, 0.0)
                } else {
                    (m, l1)
                };
                let got = search.value(&x, &u, to_go);
                assert!(
                    (got - by_hand(expect.0, expect.1)).abs() < 1e-12,
                    "{kind:?} {to_go}: {got}"
                );
            }
        }
        // The arm: the final-only term is kept, its multiplier set to 1.
        let Config::Peg(mut peg) = Config::load(root.join("peg.toml")).unwrap() else {
            panic!("peg config");
        };
        peg.search.cost = SearchCost::Running;
        let cond = peg.env.conditions[0].to_vec();
        let mut one = peg.clone();
        one.cost.final_multiplier = 1.0;
        one.search.cost = SearchCost::Training;
        let (dx, du) = make_cost(&Config::Peg(peg.clone()), &cond).dims();
        let (x, u) = (vec![0.1; dx], vec![0.2; du]);
        let search = make_search_cost(&Config::Peg(peg.clone()), &cond);
        let reference = make_cost(&Config::Peg(one), &cond);
        let train = make_cost(&Config::Peg(peg), &cond);
        for to_go in [0, 1, 50] {
            assert_eq!(search.value(&x, &u, to_go), reference.value(&x, &u, to_go));
        }
        assert!(train.value(&x, &u, 0) > search.value(&x, &u, 0));
    }
}
