//! What the study examples share: one task's local loop and its relabelled S-step, seeded from
//! the run's seed and the task's place in the order.

use smtgps_shared::config::Config;
use smtgps_shared::cost::Cost;
use smtgps_shared::local::controller::LinearGaussianController;
use smtgps_shared::local::error::IlqrError;
use smtgps_shared::local::ilqr::{ConditionResult, solve_condition};
use smtgps_shared::local::rollout::{RolloutId, TaskEnv, TaskId, sample_rollouts};
use smtgps_shared::local::trajectory::{RolloutError, Trajectory};
use smtgps_shared::policy::{
    PolicyError, PolicyLearner, RelabelTask, TaskData, TaskReport, train_task_relabelled,
};
use smtgps_sim::env::Environment;

/// One task of a study: its initial condition, its cost, and its index in the run's order
/// (the task of every seed stream).
pub struct StudyTask<'a> {
    /// x0.
    pub cond: &'a [f64],
    /// ℓ.
    pub cost: &'a dyn Cost,
    /// The task's index in the order.
    pub index: u64,
}

impl StudyTask<'_> {
    /// The local loop on the task in `env` from `init` with the config's `[ilqr]` and dynamics,
    /// seeded by (`seed`, the task's index), reporting nothing.
    pub fn solve(
        &self,
        config: &Config,
        env: &mut dyn Environment,
        init: LinearGaussianController,
        seed: u64,
    ) -> Result<ConditionResult, IlqrError> {
        solve_condition(
            &mut TaskEnv {
                env,
                condition: self.cond,
                cost: self.cost,
            },
            init,
            config.ilqr(),
            config.dynamics(),
            TaskId {
                run_seed: seed,
                task: self.index,
            },
            |_| {},
        )
    }

    /// The relabelled S-step of the task: `learner` trained on `data`, then on the states its
    /// own rollouts in `env` visit labelled by `teacher`, with the config's action limits and
    /// `[policy]` relabelling, seeded by `seed`.
    pub fn train_relabelled(
        &self,
        config: &Config,
        learner: &mut PolicyLearner,
        data: &TaskData,
        env: &mut dyn Environment,
        teacher: &LinearGaussianController,
        seed: u64,
    ) -> Result<TaskReport, PolicyError> {
        train_task_relabelled(
            learner,
            data,
            env,
            &RelabelTask {
                condition: self.cond,
                cost: self.cost,
                controller: teacher,
                task: self.index,
            },
            &config.action_limits(),
            &config.policy().relabel(),
            seed,
        )
    }

    /// The solved task's `samples` and `count` more seeded rollouts of `collector` on the task
    /// in `env` with `noise_smoothing`, the first of them `first`: the task's D_m.
    pub fn samples_and_more(
        &self,
        env: &mut dyn Environment,
        samples: &[Trajectory],
        collector: &LinearGaussianController,
        noise_smoothing: f64,
        first: RolloutId,
        count: usize,
    ) -> Result<Vec<Trajectory>, RolloutError> {
        let mut all = samples.to_vec();
        all.extend(sample_rollouts(
            &mut TaskEnv {
                env,
                condition: self.cond,
                cost: self.cost,
            },
            collector,
            noise_smoothing,
            first,
            count,
        )?);
        Ok(all)
    }
}
