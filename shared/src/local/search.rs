//! A global search over whole trajectories before the local C-step (docs/design.md §4): the
//! cross-entropy method over open-loop action sequences.
//!
//! The local LQR step only improves a controller near the trajectories it samples, and from a
//! naive start the pendulum's cost landscape traps it in late arrivals. The cross-entropy method
//! samples whole open-loop action sequences around a mean (temporally smoothed Gaussian noise
//! times a per-step spread), rolls each out in the environment, refits the mean and spread to the
//! best `elite_fraction` of them, and repeats; it returns the best single sequence ever seen (not
//! the elite mean, which blurs distinct swing modes). The local controller then starts from it:
//! K = 0, k_t = the sequence, C = `variance` · I. Nothing in it is specific to an environment.
//!
//! Every candidate is seeded from (run seed, task, round, candidate) on a stream of its own, so
//! the search is reproducible and independent of the iteration streams.

use serde::{Deserialize, Serialize};

use crate::cost::Cost;
use crate::local::controller::LinearGaussianController;
use crate::local::noise::smoothed_noise;
use crate::local::rollout::{TaskEnv, TaskId};
use crate::local::trajectory::{RolloutError, rollout};
use crate::rng::{Rng, mix_seed};
use crate::shape::Shape;
use smtgps_sim::env::Environment;
use smtgps_sim::params::{ParamError, non_negative, positive};

/// Which search runs before the local optimiser.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SearchKind {
    /// No search: the local optimiser starts from `[controller]`'s initial controller.
    None,
    /// The cross-entropy method over open-loop action sequences.
    Cem,
    /// The learned-model teacher (`[model]`, [`crate::local::teacher::learn`]): trajectory
    /// optimisation on a model fitted to the task's own transitions, verified on the
    /// environment; the local loop starts from the linear-Gaussian controller it finds.
    Model,
}

/// Which cost the search scores its candidates with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SearchCost {
    /// The local loop's cost, `[cost]` as written.
    Training,
    /// `[cost]` without its final emphasis (final multiplier 1 over the last state only): the
    /// search then favours early arrivals over a precise last state, which the local optimiser
    /// refines under the training cost (docs/design.md §4).
    Running,
}

/// `[search]`: the global search's settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SearchConfig {
    /// Which search.
    pub kind: SearchKind,
    /// Which cost scores the candidates.
    pub cost: SearchCost,
    /// Candidates per round.
    pub population: usize,
    /// Share of each round's candidates that refit the mean and spread.
    pub elite_fraction: f64,
    /// Rounds.
    pub rounds: usize,
    /// Independent searches (each from its own seed stream); the best sequence of all is kept.
    pub restarts: usize,
    /// Initial per-step spread of every action, as a fraction of its limit.
    pub initial_spread: f64,
    /// Floor of the spread, as a fraction of the action limit (keeps the search exploring).
    pub min_spread: f64,
    /// σ (steps) of the candidates' Gaussian smoothing (0: white noise).
    pub smoothing: f64,
    /// C = variance · I of the controller the local optimiser starts from.
    pub variance: f64,
    /// A stalled local loop starts afresh: after this many iterations in a row in which no
    /// sample succeeded at T, the loop restarts from a new search on a stream of its own
    /// (0: never).
    pub retry_after: usize,
}

impl Default for SearchConfig {
    fn default() -> Self {
        Self {
            kind: SearchKind::None,
            cost: SearchCost::Training,
            population: 200,
            elite_fraction: 0.1,
            rounds: 40,
            restarts: 1,
            initial_spread: 1.0,
            min_spread: 0.025,
            smoothing: 2.0,
            variance: 0.1,
            retry_after: 0,
        }
    }
}

impl SearchConfig {
    /// Checks every value's range; the error names the key.
    pub fn validate(&self) -> Result<(), ParamError> {
        if self.population < 2 {
            return Err(ParamError::new(
                "population",
                self.population,
                "must be >= 2",
            ));
        }
        let f = self.elite_fraction;
        if !(f.is_finite() && f > 0.0 && f <= 1.0) {
            return Err(ParamError::new("elite_fraction", f, "must be in (0, 1]"));
        }
        if self.rounds == 0 {
            return Err(ParamError::new("rounds", 0, "must be >= 1"));
        }
        if self.restarts == 0 {
            return Err(ParamError::new("restarts", 0, "must be >= 1"));
        }
        positive("initial_spread", self.initial_spread)?;
        non_negative("min_spread", self.min_spread)?;
        non_negative("smoothing", self.smoothing)?;
        positive("variance", self.variance)
    }

    /// Elites per round (at least one).
    pub fn elites(&self) -> usize {
        ((self.population as f64 * self.elite_fraction).round() as usize).clamp(1, self.population)
    }
}

/// What the search found.
#[derive(Debug, Clone, PartialEq)]
pub struct SearchResult {
    /// The best open-loop sequence, (T × dU), within the action limits.
    pub actions: Vec<f64>,
    /// Its total cost.
    pub cost: f64,
    /// The best cost after each round.
    pub best_per_round: Vec<f64>,
    /// Rollouts run.
    pub rollouts: usize,
}

impl SearchResult {
    /// The controller the local optimiser starts from: K = 0, k = the sequence, C = var · I.
    pub fn controller(&self, shape: Shape, variance: f64) -> LinearGaussianController {
        let mut c = LinearGaussianController::zero(shape, variance);
        c.bias.copy_from_slice(&self.actions);
        c
    }
}

/// Seeds of the search's candidates: a stream apart from the iterations' rollouts.
const SEARCH_STREAM: u64 = 0x5EA2_C4F1_0000_0001;

/// Runs the cross-entropy search at `condition` `restarts` times and keeps the cheapest
/// sequence (the first on ties). `limits` are the per-action bounds |u_j| ≤ l_j (every candidate
/// is clipped to them, so the sequence is what the actuator can do). `best_per_round` follows
/// the search that won; `rollouts` counts them all.
pub fn cross_entropy(
    task: &mut TaskEnv<'_>,
    limits: &[f64],
    config: &SearchConfig,
    id: TaskId,
) -> Result<SearchResult, RolloutError> {
    cross_entropy_attempt(task, limits, config, id, 0)
}

/// [`cross_entropy`] for a stalled local loop's `attempt`-th fresh start (0: the first search):
/// its searches take the streams after the earlier attempts' (`attempt` × `restarts` on).
pub fn cross_entropy_attempt(
    on: &mut TaskEnv<'_>,
    limits: &[f64],
    config: &SearchConfig,
    id: TaskId,
    attempt: usize,
) -> Result<SearchResult, RolloutError> {
    let TaskId { run_seed, task } = id;
    let mut best: Option<SearchResult> = None;
    for r in 0..config.restarts {
        let restart = attempt * config.restarts + r;
        // Restart 0 keeps the stream of a single search.
        let stream = if restart == 0 {
            mix_seed(run_seed, &[task], SEARCH_STREAM)
        } else {
            mix_seed(run_seed, &[task, restart as u64], SEARCH_STREAM)
        };
        let found = search_once(on.env, on.condition, on.cost, limits, config, stream, task)?;
        best = Some(match best {
            Some(b) if b.cost <= found.cost => b,
            _ => found,
        });
    }
    let mut best = best.expect("restarts >= 1 (validated)");
    best.rollouts = config.restarts * config.rounds * config.population;
    Ok(best)
}

fn search_once(
    env: &mut dyn Environment,
    condition: &[f64],
    cost: &dyn Cost,
    limits: &[f64],
    config: &SearchConfig,
    stream: u64,
    task: u64,
) -> Result<SearchResult, RolloutError> {
    let d = env.dims();
    let shape = Shape::new(d.horizon, d.dx, d.du);
    let (t_len, du) = (shape.t, shape.du);
    let limit = |j: usize| limits.get(j).copied().unwrap_or(f64::INFINITY);
    let scale = |j: usize| {
        let l = limit(j);
        if l.is_finite() { l } else { 1.0 }
    };
    let mut mean = vec![0.0; t_len * du];
    let mut spread: Vec<f64> = (0..t_len * du)
        .map(|i| config.initial_spread * scale(i % du))
        .collect();
    let elites = config.elites();
    let mut candidate = LinearGaussianController::zero(shape, 1.0);
    let mut noise = vec![0.0; t_len * du];
    let mut scored: Vec<(f64, Vec<f64>)> = Vec::with_capacity(config.population);
    let mut best: Option<(f64, Vec<f64>)> = None;
    let mut best_per_round = Vec::with_capacity(config.rounds);
    for round in 0..config.rounds {
        scored.clear();
        for j in 0..config.population {
            let mut rng = Rng::for_rollout(stream, task, round as u64, j as u64);
            smoothed_noise(&mut rng, t_len, du, config.smoothing, &mut noise);
            for (i, b) in candidate.bias.iter_mut().enumerate() {
                let l = limit(i % du);
                *b = (mean[i] + spread[i] * noise[i]).clamp(-l, l);
            }
            let tr = rollout(env, condition, &candidate, None, cost)?;
            scored.push((tr.total_cost(), candidate.bias.clone()));
        }
        // Ties keep the candidate order, so the search is deterministic.
        scored.sort_by(|a, b| a.0.total_cmp(&b.0));
        if best.as_ref().is_none_or(|b| scored[0].0 < b.0) {
            best = Some(scored[0].clone());
        }
        best_per_round.push(best.as_ref().map_or(f64::INFINITY, |b| b.0));
        for i in 0..t_len * du {
            let m = scored[..elites].iter().map(|s| s.1[i]).sum::<f64>() / elites as f64;
            let v = scored[..elites]
                .iter()
                .map(|s| (s.1[i] - m).powi(2))
                .sum::<f64>()
                / elites as f64;
            mean[i] = m;
            spread[i] = v.sqrt().max(config.min_spread * scale(i % du));
        }
    }
    let (cost, actions) = best.unwrap_or((f64::INFINITY, mean));
    Ok(SearchResult {
        actions,
        cost,
        best_per_round,
        rollouts: config.rounds * config.population,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cost::{PendulumCost, PendulumCostParams};
    use smtgps_sim::pendulum::{Pendulum, PendulumParams};

    #[test]
    fn the_search_improves_on_doing_nothing_stays_in_limits_and_repeats() {
        let mut env = Pendulum::new(PendulumParams::default()).unwrap();
        let cost = PendulumCost::new(PendulumCostParams::default());
        let cond = [std::f64::consts::PI, 0.0];
        let config = SearchConfig {
            kind: SearchKind::Cem,
            population: 40,
            rounds: 8,
            ..SearchConfig::default()
        };
        let run = |env: &mut Pendulum, seed| {
            let mut task = TaskEnv {
                env,
                condition: &cond,
                cost: &cost,
            };
            let id = TaskId {
                run_seed: seed,
                task: 0,
            };
            cross_entropy(&mut task, &[2.0], &config, id).unwrap()
        };
        let a = run(&mut env, 1);
        let zero = LinearGaussianController::zero(Shape::new(100, 2, 1), 1.0);
        let idle = rollout(&mut env, &cond, &zero, None, &cost)
            .unwrap()
            .total_cost();
        assert!(a.cost < idle, "search {} vs zero torque {idle}", a.cost);
        assert!(a.actions.iter().all(|u| u.abs() <= 2.0));
        assert!(a.best_per_round.windows(2).all(|w| w[1] <= w[0]));
        assert_eq!(a.rollouts, 320);
        // Its reported cost is the sequence's own, and the same seed gives the same search.
        let c = a.controller(Shape::new(100, 2, 1), 0.1);
        let again = rollout(&mut env, &cond, &c, None, &cost)
            .unwrap()
            .total_cost();
        assert!((again - a.cost).abs() < 1e-9);
        assert_eq!(run(&mut env, 1), a);
        assert_ne!(run(&mut env, 2).actions, a.actions);
        // Restarts keep the best of independent searches: never worse than the first alone.
        let three = SearchConfig {
            restarts: 3,
            ..config.clone()
        };
        let mut task = TaskEnv {
            env: &mut env,
            condition: &cond,
            cost: &cost,
        };
        let id = TaskId {
            run_seed: 1,
            task: 0,
        };
        let b = cross_entropy(&mut task, &[2.0], &three, id).unwrap();
        assert!(b.cost <= a.cost);
        assert_eq!(b.rollouts, 960);
    }
}
