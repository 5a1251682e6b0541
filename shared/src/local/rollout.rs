//! The seeded rollouts of a local controller: each rollout's exploration noise is drawn from
//! its own stream, seeded by its identity (run seed, task, iteration, sample), so a rollout is
//! the same whichever process or thread runs it.

use crate::cost::Cost;
use crate::local::controller::LinearGaussianController;
use crate::local::noise::smoothed_noise;
use crate::local::trajectory::{RolloutError, Trajectory, rollout};
use crate::rng::Rng;
use crate::shape::Shape;
use smtgps_sim::env::Environment;

/// A task condition on its system: the environment, the initial state x0 (`condition`) and the
/// cost ℓ that scores every rollout from it.
pub struct TaskEnv<'a> {
    /// The environment the rollouts run in.
    pub env: &'a mut dyn Environment,
    /// x0.
    pub condition: &'a [f64],
    /// ℓ.
    pub cost: &'a dyn Cost,
}

impl TaskEnv<'_> {
    /// The same task, borrowed for a shorter while (a step that holds it beside shorter-lived
    /// data).
    pub fn reborrow(&mut self) -> TaskEnv<'_> {
        TaskEnv {
            env: &mut *self.env,
            condition: self.condition,
            cost: self.cost,
        }
    }

    /// One rollout of `controller` with exploration noise `noise` (None: its mean).
    pub fn rollout(
        &mut self,
        controller: &LinearGaussianController,
        noise: Option<&[f64]>,
    ) -> Result<Trajectory, RolloutError> {
        rollout(self.env, self.condition, controller, noise, self.cost)
    }
}

/// The task a run is learning, which seeds its rollouts with their iteration and sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct TaskId {
    /// The run's seed.
    pub run_seed: u64,
    /// Task index (position in the arrival order).
    pub task: u64,
}

impl TaskId {
    /// Rollout `sample` of `iteration`.
    pub fn rollout(self, iteration: u64, sample: u64) -> RolloutId {
        RolloutId {
            run_seed: self.run_seed,
            task: self.task,
            iteration,
            sample,
        }
    }
}

/// Draws the `sample`-th rollout of an iteration: seeded from (run seed, task, iteration,
/// sample), so it does not depend on which process or thread runs it.
pub fn sample_rollout(
    task: &mut TaskEnv<'_>,
    controller: &LinearGaussianController,
    noise_smoothing: f64,
    ids: RolloutId,
    noise: &mut Vec<f64>,
) -> Result<Trajectory, RolloutError> {
    rollout_noise(controller.shape, noise_smoothing, ids, noise);
    task.rollout(controller, Some(noise))
}

/// `count` rollouts of `controller` from `first` on: samples first.sample, first.sample + 1,
/// …, each seeded as [`sample_rollout`] seeds it.
pub fn sample_rollouts(
    task: &mut TaskEnv<'_>,
    controller: &LinearGaussianController,
    noise_smoothing: f64,
    first: RolloutId,
    count: usize,
) -> Result<Vec<Trajectory>, RolloutError> {
    collect_rollouts(task, controller, noise_smoothing, first, count, 1.0)
}

/// D_m's extra rollouts: [`sample_rollouts`] with each rollout's noise multiplied by `scale`
/// (`[pipeline] collect_noise`; 1: the same rollouts, 0: the controller's mean). The labels stay
/// the controller's own, so a larger scale spreads D_m around its path while it steers.
pub fn collect_rollouts(
    task: &mut TaskEnv<'_>,
    controller: &LinearGaussianController,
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
            task.rollout(controller, Some(&noise))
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
