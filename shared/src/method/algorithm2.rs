//! Algorithm 2 in one process: SMT-GPS's [`SmtGps`] (Policy1's too: the learner's `[policy]
//! mode` leaves its anchors out) driven by [`drive`], the same steps the supervisor drives
//! through the worker processes. It serves studies and tests that want the whole method
//! without processes.

use crate::config::Config;
use crate::method::drive::{Closed, DriveError, TaskOutcome, Units, drive};
use crate::method::observe::Observer;
use crate::method::smtgps::SmtGps;
use crate::policy::PolicyLearner;

/// What can stop the in-process Algorithm 2.
pub type Algorithm2Error = DriveError;

/// Runs Algorithm 2 on `config`'s tasks, training `learner` (fresh, or trained on tasks before
/// `first` when resuming); `observer` sees the same events the supervisor reports (and so the
/// same progress lines), `after_task` each task's outcome and the learner after it.
pub fn run_algorithm2(
    config: &Config,
    learner: &mut PolicyLearner,
    first: usize,
    observer: &mut dyn Observer,
    mut after_task: impl FnMut(&TaskOutcome, &PolicyLearner),
) -> Result<Vec<TaskOutcome>, Algorithm2Error> {
    let tasks = config.run().task_order.len();
    let retry_after = config.search().retry_after;
    let mut method = SmtGps::new(config.ilqr(), retry_after, tasks, first);
    let mut out = Vec::new();
    drive(
        &mut method,
        config,
        Units::default(),
        learner,
        observer,
        |closed, learner| {
            if let Closed::Task(outcome) = closed {
                after_task(outcome, learner);
                out.push(outcome.clone());
            }
            Ok(())
        },
    )?;
    Ok(out)
}
