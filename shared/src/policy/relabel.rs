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

use crate::cost::Cost;
use crate::local::controller::LinearGaussianController;
use crate::local::rollout::{RolloutId, rollout_noise};
use crate::local::trajectory::rollout_actor;
use crate::policy::data::TaskData;
use crate::policy::error::PolicyError;
use crate::policy::learner::{PolicyLearner, TaskReport};
use smtgps_sim::env::Environment;

/// The step of the local controller that labels a visited state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RelabelTime {
    /// The clock: the state visited at t is labelled u = K_t x + k_t.
    #[default]
    Clock,
    /// The step τ whose state on the local controller's noiseless rollout is nearest to the
    /// visited one (in the policy's normalised inputs): u = K_τ x + k_τ. A policy that stalls
    /// early, away from the controller's path, is labelled by the feedback of the part of the
    /// path it stalled near, not by the late feedback fitted where the task ends (on the peg,
    /// inside the hole, where the walls block the lateral directions).
    Nearest,
}

impl RelabelTime {
    /// The config's byte in the learner's state file.
    pub fn to_byte(self) -> u8 {
        match self {
            Self::Clock => 0,
            Self::Nearest => 1,
        }
    }

    /// The value of a state file's byte.
    pub fn from_byte(b: u8) -> Option<Self> {
        match b {
            0 => Some(Self::Clock),
            1 => Some(Self::Nearest),
            _ => None,
        }
    }
}

/// `[policy]` relabelling settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Relabel {
    /// Which step of the local controller labels a visited state.
    pub time: RelabelTime,
    /// Rounds of rollout, relabel and train after the training on D_m (0: none).
    pub rounds: usize,
    /// Noisy policy rollouts per round (beside the noiseless one).
    pub rollouts: usize,
    /// Multiplier of the policy's own noise in those rollouts.
    pub noise_scale: f64,
    /// Adam steps of each round's training on the grown data.
    pub steps: usize,
    /// The trust region's radius in the policy's normalised inputs (0: every visited state;
    /// see `PolicyConfig::relabel_radius`).
    pub radius: f64,
}

/// Seeds of the relabelling rollouts: a stream apart from the local loop's.
const RELABEL_STREAM: u64 = 2 << 40;

/// Trains on `teacher`'s task: `steps_per_task` Adam steps on D_m (`data`), then
/// `relabel.rounds` rounds of relabelled policy rollouts, each followed by `relabel.steps` steps
/// on the grown data; the last adds the anchor. Rollouts are seeded from (run seed, task, round,
/// rollout).
pub fn train_task_relabelled(
    learner: &mut PolicyLearner,
    data: &TaskData,
    env: &mut dyn Environment,
    teacher: &RelabelTask<'_>,
    limits: &[f64],
    relabel: &Relabel,
    run_seed: u64,
) -> Result<TaskReport, PolicyError> {
    if relabel.rounds == 0 {
        return learner.train_task(data);
    }
    learner.train(data, learner.config().steps_per_task)?;
    let mut grown = data.clone();
    for round in 0..relabel.rounds {
        let extra = relabel_round(learner, env, teacher, limits, relabel, run_seed, round)?;
        grown = TaskData::merged(&[&grown, &extra])?;
        if round + 1 < relabel.rounds {
            learner.train(&grown, relabel.steps)?;
        }
    }
    learner.train_task_steps(&grown, relabel.steps)
}

/// One task's local controller as a labeller: its condition, cost, controller and task index.
#[derive(Clone, Copy)]
pub struct RelabelTask<'a> {
    pub condition: &'a [f64],
    pub cost: &'a dyn Cost,
    pub controller: &'a LinearGaussianController,
    pub task: u64,
}

/// One round of relabelling: the policy's noiseless rollout and `relabel.rollouts` with its
/// noise × `noise_scale` on the task's condition, every visited state labelled with the local
/// controller's action (at the step `relabel.time` picks; clipped to `limits`). Rollouts are
/// seeded from (run seed, task, round, rollout).
pub fn relabel_round(
    learner: &PolicyLearner,
    env: &mut dyn Environment,
    teacher: &RelabelTask<'_>,
    limits: &[f64],
    relabel: &Relabel,
    run_seed: u64,
    round: usize,
) -> Result<TaskData, PolicyError> {
    let RelabelTask {
        condition,
        cost,
        controller,
        task,
    } = *teacher;
    let mut noise = Vec::new();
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
    let mut far = Vec::new();
    let mut extra = match (relabel.time, relabel.radius > 0.0) {
        (RelabelTime::Clock, false) => TaskData::from_samples(&visited, controller)?,
        (time, _) => {
            let mut path = NominalPath::of(learner, env, condition, controller, cost)?;
            let r2 = relabel.radius * relabel.radius;
            let mut point = 0;
            TaskData::from_samples_at(&visited, controller, |t, x| {
                let (tau, d2) = match time {
                    RelabelTime::Clock => (t, path.distance2(x, t)),
                    RelabelTime::Nearest => path.nearest(x),
                };
                if relabel.radius > 0.0 && d2 > r2 {
                    far.push(point);
                }
                point += 1;
                tau
            })?
        }
    };
    if !far.is_empty() {
        let Some(kept) = extra.without(&far) else {
            return Err(PolicyError::Empty {
                what: "relabelled states within relabel_radius of the local controller's path",
            });
        };
        extra = kept;
    }
    extra.clip_targets(limits)?;
    Ok(extra)
}

/// The local controller's noiseless rollout in the policy's normalised inputs, to find the
/// step nearest to a visited state.
struct NominalPath {
    features: crate::policy::Features,
    normalization: crate::policy::Normalization,
    /// (T, dim φ), normalised.
    points: Vec<f64>,
    dim: usize,
    phi: Vec<f64>,
    z: Vec<f64>,
}

impl NominalPath {
    fn of(
        learner: &PolicyLearner,
        env: &mut dyn Environment,
        condition: &[f64],
        controller: &LinearGaussianController,
        cost: &dyn Cost,
    ) -> Result<Self, PolicyError> {
        let normalization = learner.normalization().cloned().ok_or(PolicyError::Empty {
            what: "the policy's normalisation (train before relabelling)",
        })?;
        let features = learner.config().features;
        let mut teacher = controller.clone();
        let tr = rollout_actor(env, condition, &mut teacher, None, cost)?;
        let dx = controller.shape.dx;
        let dim = features.dim(dx);
        let mut phi = vec![0.0; dim];
        let mut points = vec![0.0; controller.shape.t * dim];
        for (t, row) in points.chunks_exact_mut(dim).enumerate() {
            features.map(tr.x(t), &mut phi);
            normalization.apply(&phi, row);
        }
        Ok(Self {
            features,
            normalization,
            points,
            dim,
            phi: vec![0.0; dim],
            z: vec![0.0; dim],
        })
    }

    /// n(φ(x)) into `self.z`: the state as the policy's normalised inputs.
    fn normalise(&mut self, x: &[f64]) {
        self.features.map(x, &mut self.phi);
        self.normalization.apply(&self.phi, &mut self.z);
    }

    /// The first step τ minimising ‖n(φ(x)) − n(φ(x̄_τ))‖, and that distance squared.
    fn nearest(&mut self, x: &[f64]) -> (usize, f64) {
        self.normalise(x);
        let z = &self.z;
        let mut best = (0, f64::INFINITY);
        for (t, row) in self.points.chunks_exact(self.dim).enumerate() {
            let d: f64 = row
                .iter()
                .zip(z.iter())
                .map(|(a, b)| (a - b) * (a - b))
                .sum();
            if d < best.1 {
                best = (t, d);
            }
        }
        best
    }

    /// ‖n(φ(x)) − n(φ(x̄_t))‖²: the distance of x from the path's state at step t.
    fn distance2(&mut self, x: &[f64], t: usize) -> f64 {
        self.normalise(x);
        let row = &self.points[t * self.dim..(t + 1) * self.dim];
        row.iter()
            .zip(self.z.iter())
            .map(|(a, b)| (a - b) * (a - b))
            .sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cost::{PendulumCost, PendulumCostParams};
    use crate::local::trajectory::{Trajectory, rollout};
    use crate::policy::PolicyConfig;
    use crate::shape::Shape;
    use smtgps_sim::pendulum::{Pendulum, PendulumParams};

    /// The pendulum from 0.5 rad, its cost, and a PD teacher u = −(3 + slope · t) θ − θ̇ + bias · t.
    fn pendulum_case(
        slope: f64,
        bias: f64,
    ) -> (Pendulum, PendulumCost, [f64; 2], LinearGaussianController) {
        let env = Pendulum::new(PendulumParams::default()).unwrap();
        let cost = PendulumCost::new(PendulumCostParams::default());
        let shape = Shape::new(100, 2, 1);
        let mut teacher = LinearGaussianController::zero(shape, 0.1);
        for t in 0..shape.t {
            teacher.gain[t * 2] = -3.0 - slope * t as f64;
            teacher.gain[t * 2 + 1] = -1.0;
            teacher.bias[t] = bias * t as f64;
        }
        (env, cost, [0.5, 0.0], teacher)
    }

    /// A small policy (one hidden layer of 4) trained for `steps` steps on `path` labelled by
    /// `teacher`.
    fn trained_on_path(
        path: &Trajectory,
        teacher: &LinearGaussianController,
        steps: usize,
    ) -> PolicyLearner {
        let data = TaskData::from_samples(std::slice::from_ref(path), teacher).unwrap();
        let config = PolicyConfig {
            hidden: vec![4],
            steps_per_task: steps,
            ..PolicyConfig::default()
        };
        let mut learner = PolicyLearner::new(2, 1, config).unwrap();
        learner.train(&data, steps).unwrap();
        learner
    }

    #[test]
    fn no_rounds_is_the_plain_s_step_and_rounds_add_one_anchor() {
        let (mut env, cost, cond, teacher) = pendulum_case(0.0, 0.0);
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
            time: RelabelTime::Clock,
            rounds: 0,
            rollouts: 3,
            noise_scale: 1.0,
            steps: 10,
            radius: 0.0,
        };
        let task = RelabelTask {
            condition: &cond,
            cost: &cost,
            controller: &teacher,
            task: 0,
        };
        let r = train_task_relabelled(&mut none, &data, &mut env, &task, &[2.0], &off, 1).unwrap();
        assert_eq!(none, plain);
        assert_eq!(r.task, 0);
        let mut relabelled = PolicyLearner::new(2, 1, config).unwrap();
        let on = Relabel { rounds: 2, ..off };
        train_task_relabelled(&mut relabelled, &data, &mut env, &task, &[2.0], &on, 1).unwrap();
        assert_eq!(relabelled.anchors().len(), 1);
        assert_ne!(relabelled.theta(), plain.theta());
        assert!(relabelled.anchors()[0].fisher.iter().all(|f| f.is_finite()));
    }

    /// With a trust region, every relabelled point lies within the radius of the controller's
    /// noiseless path at its step (checked against that path rolled out here), the policy's
    /// noisy rollouts lose points that the unbounded round keeps, and a radius no rollout
    /// reaches keeps them all.
    #[test]
    fn the_trust_region_keeps_only_states_near_the_controllers_path() {
        let (mut env, cost, cond, teacher) = pendulum_case(1.0, 0.1);
        let path = rollout(&mut env, &cond, &teacher, None, &cost).unwrap();
        let learner = trained_on_path(&path, &teacher, 5);
        let task = RelabelTask {
            condition: &cond,
            cost: &cost,
            controller: &teacher,
            task: 0,
        };
        let round = |env: &mut Pendulum, radius: f64| {
            let relabel = Relabel {
                time: RelabelTime::Clock,
                rounds: 1,
                rollouts: 6,
                noise_scale: 3.0,
                steps: 1,
                radius,
            };
            relabel_round(&learner, env, &task, &[2.0], &relabel, 1, 0).unwrap()
        };
        let all = round(&mut env, 0.0);
        let huge = round(&mut env, 1e9);
        assert_eq!(all, huge);
        let radius = 0.2;
        let near = round(&mut env, radius);
        assert!(near.len() < all.len(), "{} of {}", near.len(), all.len());
        assert!(!near.is_empty());
        // Each kept point, found among all of the round's points (which are sample-major, T a
        // sample), is within the radius of the path's state at its step.
        let norm = learner.normalization().unwrap().clone();
        let features = learner.config().features;
        let n = |x: &[f64]| {
            let mut phi = vec![0.0; features.dim(2)];
            features.map(x, &mut phi);
            let mut z = phi.clone();
            norm.apply(&phi, &mut z);
            z
        };
        let t_len = teacher.shape.t;
        let mut j = 0;
        for i in 0..all.len() {
            if j < near.len() && all.obs[i * 2..i * 2 + 2] == near.obs[j * 2..j * 2 + 2] {
                let (a, b) = (n(&all.obs[i * 2..i * 2 + 2]), n(path.x(i % t_len)));
                let d: f64 = a.iter().zip(&b).map(|(a, b)| (a - b) * (a - b)).sum();
                assert!(d.sqrt() <= radius + 1e-12, "point {i}: {}", d.sqrt());
                j += 1;
            }
        }
        assert_eq!(j, near.len(), "the kept points are a subsequence of all");
    }

    #[test]
    fn a_state_on_the_controllers_path_is_labelled_at_its_own_step() {
        let (mut env, cost, cond, teacher) = pendulum_case(1.0, 0.1);
        let shape = teacher.shape;
        let path = rollout(&mut env, &cond, &teacher, None, &cost).unwrap();
        let learner = trained_on_path(&path, &teacher, 1);
        let mut nominal = NominalPath::of(&learner, &mut env, &cond, &teacher, &cost).unwrap();
        // The path's own states map to their own steps (the pendulum falls from 0.5 rad, so
        // its states are distinct).
        for t in 0..shape.t {
            assert_eq!(nominal.nearest(path.x(t)), (t, 0.0));
        }
        // Every state of the path visited at step 0 is labelled with the controller's step
        // for that state, not with step 0.
        let mut stalled = path.clone();
        for t in 0..shape.t {
            let x = path.x(12).to_vec();
            stalled.xs[t * 2..t * 2 + 2].copy_from_slice(&x);
        }
        let matched =
            TaskData::from_samples_at(&[stalled.clone()], &teacher, |_, x| nominal.nearest(x).0)
                .unwrap();
        let clock = TaskData::from_samples(&[stalled], &teacher).unwrap();
        let mut want = [0.0];
        teacher.action(12, path.x(12), None, &mut want);
        for t in 0..shape.t {
            assert_eq!(matched.targets[t], want[0]);
        }
        assert_ne!(clock.targets[0], want[0]);
    }
}
