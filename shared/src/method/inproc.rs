//! Each method run in one process over the one in-process driver ([`drive`]): Algorithm 2
//! (SMT-GPS, and Policy1 through the learner's `[policy] mode`), the same steps the supervisor
//! drives through the worker processes; MDGPS on every condition at once, a coupled refinement
//! of one task, and MDGPS's coupling task by task. They serve `smtgps mdgps`, the studies and
//! the tests that want a whole method without processes.

use crate::config::Config;
use crate::local::controller::LinearGaussianController;
use crate::method::drive::{Closed, Start, TaskOutcome, Units, drive};
use crate::method::error::RunError;
use crate::method::mdgps::method::Mdgps;
use crate::method::mdgps::{IterationReport, MdgpsOptions, check_options};
use crate::method::observe::{Observer, Silent};
use crate::method::smtgps::SmtGps;
use crate::policy::{PolicyLearner, TaskData};

/// Runs Algorithm 2 on `config`'s tasks, training `learner` (fresh, or trained on tasks before
/// `first` when resuming); `observer` sees the same events the supervisor reports (and so the
/// same progress lines), `after_task` each task's outcome and the learner after it.
pub fn run_algorithm2(
    config: &Config,
    learner: &mut PolicyLearner,
    first: usize,
    observer: &mut dyn Observer,
    mut after_task: impl FnMut(&TaskOutcome, &PolicyLearner),
) -> Result<Vec<TaskOutcome>, RunError> {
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

/// Runs MDGPS on every condition of `config.run().task_order` at once, training `learner`;
/// reports each iteration to `observe`. Returns the final local controllers.
pub fn run_mdgps(
    config: &Config,
    learner: &mut PolicyLearner,
    options: &MdgpsOptions,
    observe: impl FnMut(&IterationReport),
) -> Result<Vec<LinearGaussianController>, RunError> {
    let all: Vec<usize> = (0..config.run().task_order.len()).collect();
    Ok(mdgps_on(config, learner, options, &all, None, observe)?.0)
}

/// A coupled refinement of task `task` (a position in `run.task_order`) after Algorithm 2's
/// uncoupled solve and S-step: `options.iterations` MDGPS iterations on that condition alone,
/// from `start`, each C-step bounded by KL to the policy's linearisation and each S-step
/// carrying the learner's EWC anchors of the earlier tasks. Returns the refined controller and
/// the last S-step's data (the task's samples labelled with it).
pub fn refine_coupled(
    config: &Config,
    learner: &mut PolicyLearner,
    options: &MdgpsOptions,
    task: usize,
    start: Start,
    observe: impl FnMut(&IterationReport),
) -> Result<(LinearGaussianController, TaskData), RunError> {
    let (mut controllers, data) =
        mdgps_on(config, learner, options, &[task], Some(start), observe)?;
    let controller = controllers
        .pop()
        .ok_or_else(|| RunError::Options("no controller".into()))?;
    Ok((controller, data))
}

/// SMT-GPS with MDGPS's coupled C-step (issue 10's "MDGPS-style coupling"): the tasks arrive
/// one after another; each is solved by [`run_mdgps`]'s loop on its condition alone, the
/// S-steps carrying the EWC term of the earlier tasks (the learner's anchors), and then leaves
/// its anchor (θ_m, F_m on its last samples, λ_m). `after_task(m, learner)` sees the learner
/// after each task.
pub fn run_mdgps_sequential(
    config: &Config,
    learner: &mut PolicyLearner,
    options: &MdgpsOptions,
    mut observe: impl FnMut(&IterationReport),
    mut after_task: impl FnMut(usize, &PolicyLearner) -> Result<(), RunError>,
) -> Result<(), RunError> {
    for m in 0..config.run().task_order.len() {
        let (_, data) = mdgps_on(config, learner, options, &[m], None, &mut observe)?;
        learner.train_task_steps(&data, 0)?;
        after_task(m, learner)?;
    }
    Ok(())
}

/// The MDGPS loop on the tasks `tasks` (positions in `run.task_order`; each seeds its rollouts
/// and prior as that task), from their starting controllers or, for one task, from `start`.
/// Returns the final controllers and the last S-step's data.
fn mdgps_on(
    config: &Config,
    learner: &mut PolicyLearner,
    options: &MdgpsOptions,
    tasks: &[usize],
    start: Option<Start>,
    mut observe: impl FnMut(&IterationReport),
) -> Result<(Vec<LinearGaussianController>, TaskData), RunError> {
    check_options(options)?;
    // A policy trained before (on earlier tasks) is linearised as it is; an untrained one first
    // catches up with the initial controllers.
    let untrained = learner.normalization().is_none();
    let mut method = Mdgps::new(tasks.len(), options.iterations, untrained);
    let units = Units {
        tasks: tasks.to_vec(),
        start,
        joint_steps: options.policy_steps,
        step_mult: (options.min_step_mult, options.max_step_mult),
    };
    let (controllers, data) = drive(
        &mut method,
        config,
        units,
        learner,
        &mut Silent,
        |closed, _| {
            if let Closed::Iteration(report) = closed {
                observe(report);
            }
            Ok(())
        },
    )?;
    let data = data.ok_or_else(|| RunError::Options("no iteration ran".into()))?;
    let controllers = controllers.into_iter().flatten().collect();
    Ok((controllers, data))
}
