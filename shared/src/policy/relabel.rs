//! Training on the states the policy itself visits (DAgger-style relabelling, docs/design.md §6):
//! the policy imitating D_m alone drifts off the local controller's narrow tube in closed loop
//! and meets states it never saw. The linear-Gaussian local controller p_m defines its action
//! u = K_t x + k_t at every state, so after training on D_m the policy is rolled out on the
//! task's condition (its noiseless rollout and `rollouts` with its own noise × `noise_scale`),
//! each visited state is labelled with the local controller's action (clipped to the limits),
//! the points are added to the task's data, and the policy trains `steps` more Adam steps on
//! them. The last round's training adds the task's EWC anchor (θ_m, F_m), with the Fisher over
//! all the points.
//! With `rounds = 0` this is [`PolicyLearner::train_task`] on D_m.

use crate::controller::LinearGaussianController;
use crate::cost::Cost;
use crate::ilqr::{RolloutId, rollout_noise};
use crate::policy::data::TaskData;
use crate::policy::error::PolicyError;
use crate::policy::learner::{PolicyLearner, TaskReport};
use crate::trajectory::rollout_actor;
use smtgps_sim::env::Environment;

/// `[policy]` relabelling settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Relabel {
    /// Rounds of rollout, relabel and train after the training on D_m (0: none).
    pub rounds: usize,
    /// Noisy policy rollouts per round (beside the noiseless one).
    pub rollouts: usize,
    /// Multiplier of the policy's own noise in those rollouts.
    pub noise_scale: f64,
    /// Adam steps of each round's training on the grown data.
    pub steps: usize,
}

/// Seeds of the relabelling rollouts: a stream apart from the local loop's.
const RELABEL_STREAM: u64 = 2 << 40;

/// Trains task `task` at `condition`: `steps_per_task` Adam steps on D_m (`data`), then
/// `relabel.rounds` rounds of relabelled policy rollouts, each followed by `relabel.steps` steps
/// on the grown data; the last adds the anchor. Rollouts are seeded from (run seed, task, round,
/// rollout).
#[allow(clippy::too_many_arguments)]
pub fn train_task_relabelled(
    learner: &mut PolicyLearner,
    data: &TaskData,
    env: &mut dyn Environment,
    condition: &[f64],
    cost: &dyn Cost,
    controller: &LinearGaussianController,
    limits: &[f64],
    relabel: &Relabel,
    run_seed: u64,
    task: u64,
) -> Result<TaskReport, PolicyError> {
    if relabel.rounds == 0 {
        return learner.train_task(data);
    }
    learner.train(data, learner.config().steps_per_task)?;
    let mut grown = data.clone();
    let mut noise = Vec::new();
    for round in 0..relabel.rounds {
        let mut visited = Vec::with_capacity(relabel.rollouts + 1);
        for j in 0..=relabel.rollouts {
            let mut policy = learner.policy();
            let xi = if j == 0 {
                None
            } else {
                let id = RolloutId {
                    run_seed,
                    task,
                    iteration: RELABEL_STREAM | round as u64,
                    sample: j as u64,
                };
                rollout_noise(controller.shape, 0.0, id, &mut noise);
                noise.iter_mut().for_each(|v| *v *= relabel.noise_scale);
                Some(&noise[..])
            };
            visited.push(rollout_actor(env, condition, &mut policy, xi, cost)?);
        }
        let mut extra = TaskData::from_samples(&visited, controller)?;
        extra.clip_targets(limits)?;
        grown = TaskData::merged(&[&grown, &extra])?;
        if round + 1 < relabel.rounds {
            learner.train(&grown, relabel.steps)?;
        }
    }
    learner.train_task_steps(&grown, relabel.steps)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cost::{PendulumCost, PendulumCostParams};
    use crate::policy::PolicyConfig;
    use crate::shape::Shape;
    use crate::trajectory::rollout;
    use smtgps_sim::pendulum::{Pendulum, PendulumParams};

    #[test]
    fn no_rounds_is_the_plain_s_step_and_rounds_add_one_anchor() {
        let mut env = Pendulum::new(PendulumParams::default()).unwrap();
        let cost = PendulumCost::new(PendulumCostParams::default());
        let cond = [0.5, 0.0];
        let shape = Shape::new(100, 2, 1);
        let mut teacher = LinearGaussianController::zero(shape, 0.1);
        for t in 0..shape.t {
            teacher.gain[t * 2] = -3.0;
            teacher.gain[t * 2 + 1] = -1.0;
        }
        let sample = rollout(&mut env, &cond, &teacher, None, &cost).unwrap();
        let data = TaskData::from_samples(&[sample], &teacher).unwrap();
        let config = PolicyConfig {
            hidden: vec![8],
            steps_per_task: 30,
            ..PolicyConfig::default()
        };
        let mut plain = PolicyLearner::new(2, 1, config.clone()).unwrap();
        plain.train_task(&data).unwrap();
        let mut none = PolicyLearner::new(2, 1, config.clone()).unwrap();
        let off = Relabel {
            rounds: 0,
            rollouts: 3,
            noise_scale: 1.0,
            steps: 10,
        };
        let r = train_task_relabelled(
            &mut none,
            &data,
            &mut env,
            &cond,
            &cost,
            &teacher,
            &[2.0],
            &off,
            1,
            0,
        )
        .unwrap();
        assert_eq!(none, plain);
        assert_eq!(r.task, 0);
        let mut relabelled = PolicyLearner::new(2, 1, config).unwrap();
        let on = Relabel { rounds: 2, ..off };
        train_task_relabelled(
            &mut relabelled,
            &data,
            &mut env,
            &cond,
            &cost,
            &teacher,
            &[2.0],
            &on,
            1,
            0,
        )
        .unwrap();
        assert_eq!(relabelled.anchors().len(), 1);
        assert_ne!(relabelled.theta(), plain.theta());
        assert!(relabelled.anchors()[0].fisher.iter().all(|f| f.is_finite()));
    }
}
