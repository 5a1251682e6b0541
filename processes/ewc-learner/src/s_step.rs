//! The S-step the training thread runs: the config's relabelled training of one task.

use smtgps_shared::config::Config;
use smtgps_shared::local::controller::LinearGaussianController;
use smtgps_shared::method::experiment::{make_cost, make_env};
use smtgps_shared::policy::{
    PolicyError, PolicyLearner, RelabelTask, TaskData, TaskReport, train_task_relabelled,
};

/// The S-step of task `task` (run on the training thread): `train_task_relabelled` with the
/// config's `[policy]` relabelling, at the task's condition (`run.task_order[task]`), with the
/// local controller `controller`, in an environment of its own.
pub fn train_task(
    config: &Config,
    learner: &mut PolicyLearner,
    data: &TaskData,
    controller: &LinearGaussianController,
    task: u32,
) -> Result<TaskReport, PolicyError> {
    let relabel = config.policy().relabel();
    if relabel.rounds == 0 {
        return learner.train_task(data);
    }
    let bad = |reason: String| PolicyError::Config {
        field: "relabel_rounds",
        reason,
    };
    let condition = config
        .run()
        .task_order
        .get(task as usize)
        .and_then(|&c| config.conditions().get(c).cloned())
        .ok_or_else(|| bad(format!("task {task} has no condition in run.task_order")))?;
    let mut env = make_env(config).map_err(|e| bad(format!("environment: {e}")))?;
    let cost = make_cost(config, &condition);
    train_task_relabelled(
        learner,
        data,
        env.as_mut(),
        &RelabelTask {
            condition: &condition,
            cost: cost.as_ref(),
            controller,
            task: u64::from(task),
        },
        &config.action_limits(),
        &relabel,
        config.run().seed,
    )
}
