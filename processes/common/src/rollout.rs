//! Rollouts written straight into a loaned trajectory sample (no owned trajectory, no copy),
//! by a local controller read in place from its received message, or by the global policy.
//!
//! The rollout itself is `trajectory::rollout_into`: it writes into the loaned sample's
//! [`TrajectoryBuffers`](smtgps_shared::local::trajectory::TrajectoryBuffers) what
//! `trajectory::rollout_actor` records, step by step, so a trajectory sampled with a
//! [`SliceController`] is bit-identical to the single-process loop's.

use smtgps_shared::local::controller::{Gains, affine_gaussian_action};
use smtgps_shared::local::rollout::RolloutId;
use smtgps_shared::local::trajectory::Actor;
use smtgps_shared::shape::Shape;
use smtgps_wire::ControllerSlices;

/// A local linear-Gaussian controller over the slices of a received `controller` message.
#[derive(Debug, Clone, Copy)]
pub struct SliceController<'a>(pub ControllerSlices<'a>);

impl Actor for SliceController<'_> {
    fn dims(&self) -> (Option<usize>, usize, usize) {
        let s = self.0.shape;
        (Some(s.t), s.dx, s.du)
    }

    /// u = K_t x + k_t + cholᵀ ξ, the arithmetic of `LinearGaussianController::action`.
    fn act(&mut self, t: usize, x: &[f64], xi: Option<&[f64]>, u: &mut [f64]) {
        let c = &self.0;
        let gains = Gains {
            shape: c.shape,
            gain: c.gain,
            bias: c.bias,
            chol: c.chol_covar,
        };
        affine_gaussian_action(gains, t, x, xi, u);
    }
}

/// The exploration noise of rollout (run seed, task, iteration, sample): what `sample_rollout`
/// draws, written into `noise` (resized to T·dU).
pub fn rollout_noise(
    shape: Shape,
    smoothing: f64,
    run_seed: u64,
    task: u64,
    iteration: u64,
    sample: u64,
    noise: &mut Vec<f64>,
) {
    let id = RolloutId {
        run_seed,
        task,
        iteration,
        sample,
    };
    smtgps_shared::local::rollout::rollout_noise(shape, smoothing, id, noise);
}

#[cfg(test)]
mod tests {
    use super::*;
    use smtgps_shared::config::Config;
    use smtgps_shared::local::controller::LinearGaussianController;
    use smtgps_shared::local::rollout::{RolloutId, TaskEnv, sample_rollout};
    use smtgps_shared::local::trajectory::rollout_into;
    use smtgps_shared::method::experiment::{make_cost, make_env};
    use smtgps_wire::{
        ControllerSlices, controller_len, split_controller, split_trajectory_mut, trajectory_len,
    };
    use std::path::Path;

    #[test]
    fn in_place_rollout_is_bit_identical_to_sample_rollout() {
        let config =
            Config::load(Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/pendulum.toml"))
                .unwrap();
        let mut env = make_env(&config).unwrap();
        let cond = config.conditions()[2].clone();
        let cost = make_cost(&config, &cond);
        let shape = super::super::worker::shape_of(env.as_ref());
        let mut c = LinearGaussianController::zero(shape, 0.7);
        for (i, g) in c.gain.iter_mut().enumerate() {
            *g = ((i as f64) * 0.37).sin();
        }
        for (i, b) in c.bias.iter_mut().enumerate() {
            *b = ((i as f64) * 0.11).cos();
        }
        let id = RolloutId {
            run_seed: 9,
            task: 1,
            iteration: 3,
            sample: 4,
        };
        let mut noise = Vec::new();
        let want = sample_rollout(
            &mut TaskEnv {
                env: env.as_mut(),
                condition: &cond,
                cost: cost.as_ref(),
            },
            &c,
            2.0,
            id,
            &mut noise,
        )
        .unwrap();
        // The controller as it lies in a message.
        let mut payload = Vec::with_capacity(controller_len(shape));
        for part in [&c.gain, &c.bias, &c.covar, &c.chol_covar, &c.inv_covar] {
            payload.extend_from_slice(part);
        }
        let slices: ControllerSlices<'_> = split_controller(&payload, shape).unwrap();
        let mut buf = vec![0.0; trajectory_len(shape)];
        let mut noise2 = Vec::new();
        rollout_noise(shape, 2.0, 9, 1, 3, 4, &mut noise2);
        rollout_into(
            env.as_mut(),
            &cond,
            &mut SliceController(slices),
            Some(&noise2),
            cost.as_ref(),
            split_trajectory_mut(&mut buf, shape).unwrap(),
        )
        .unwrap();
        let n = shape.t * shape.dx;
        assert_eq!(&buf[..n], &want.xs[..]);
        assert_eq!(&buf[n..n + shape.t * shape.du], &want.us[..]);
        assert_eq!(&buf[n + shape.t * shape.du..], &want.costs[..]);
    }
}
