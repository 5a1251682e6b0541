//! The one driver over the worker processes: any [`Method`]'s requests served by the steps of
//! [`crate::serve`], in the method's order (protocol steps 2 to 4 of the crate docs).
//!
//! - A closed task's row goes into `results.csv` and `results.md`, rewritten after each task.
//! - A closed iteration of every unit goes into `mdgps.csv` ([`MdgpsLog`]), with its summary in
//!   `results.md` at the end and one row per unit returned.
//! - A task's S-step may run in the learner beside the requests that follow, until the policy
//!   it makes is evaluated or the next S-step begins.

use std::path::Path;
use std::time::Instant;

use smtgps_outputs::mdgps_log::MdgpsLog;
use smtgps_outputs::results::{Evaluation, TaskResult};
use smtgps_process::ProcessError;
use smtgps_shared::method::choice;
use smtgps_shared::method::mdgps::{ConditionReport, IterationReport};
use smtgps_shared::method::observe::report_sampled;
use smtgps_shared::method::request::{Against, Close, Done, Fed, Request, Train};
use smtgps_wire::Phase;

use crate::Supervisor;
use crate::plan::Batch;
use crate::pool::Resume;
use crate::serve::{self, Sampled, Task};

/// Runs `sup`'s method on every unit of `run.task_order` (after the rows `done` of a resumed
/// run) and writes the results files as units and iterations close; returns one row per unit.
pub(crate) fn drive(
    sup: &mut Supervisor,
    dir: &Path,
    done: Vec<TaskResult>,
) -> Result<Vec<TaskResult>, ProcessError> {
    let ilqr = sup.config.ilqr().clone();
    let n = ilqr.samples as u32;
    let collect = sup.config.pipeline().collect_samples as u32;
    let mut rows: Vec<TaskResult> = done;
    if !rows.is_empty() {
        // A resumed run: the learner publishes its checkpoint's policy on start.
        serve::wait_for_resumed_policy(sup, rows.len() as u32 - 1)?;
    }
    // An all-at-once method resumed after `iterations` (its workers read their states).
    let iterations = match &sup.spawn.resume {
        Some(Resume::AfterIteration(k)) => *k as usize,
        _ => 0,
    };
    let mut method = choice::for_config(&sup.config, rows.len().max(iterations), true);
    let word = if method.serving().all_at_once {
        "condition"
    } else {
        "task"
    };
    let mut log = if iterations > 0 {
        let units = sup.config.run().task_order.len();
        MdgpsLog::resumed(dir, n as usize, units, iterations).map_err(ProcessError::Usage)?
    } else {
        MdgpsLog::new(dir, n as usize)
    };
    let mut sampled = vec![Sampled::default(); method.units()];
    let mut batch: Option<Batch> = None;
    let mut train_points = 0;
    let mut global: Vec<Evaluation> = Vec::new();
    // A task's S-step under way beside the next requests: (task, iteration).
    let mut training: Option<(u32, u32)> = None;
    loop {
        let request = method.next();
        // Tasks added while the job runs (`smtgps task add`) are learned after the ones before.
        if matches!(request, Request::Finished) || method.between_units() {
            if method.serving().grows {
                serve::adopt_added_tasks(sup);
            }
            method.grow(sup.config.run().task_order.len());
            sampled.resize(method.units(), Sampled::default());
        }
        let request = method.next();
        let order = sup.config.run().task_order.clone();
        let unit = |m: usize| {
            order.get(m).map(|&condition| Task {
                m,
                of: order.len(),
                id: m as u32,
                condition,
                n,
            })
        };
        let done = match request {
            Request::Finished => break,
            Request::Begin { unit: m } => {
                let Some(t) = unit(m) else { break };
                serve::assign(sup, t, method.max_iterations())?;
                Done::Begun
            }
            Request::Sample {
                unit: m,
                iteration,
                noiseless,
            } => {
                let Some(t) = unit(m) else { break };
                let k = iteration as u32;
                let (b, judged, counted) = serve::sample(sup, t, k, word)?;
                batch = Some(b);
                sampled[m] = counted;
                let noiseless = if noiseless {
                    Some(serve::sample_noiseless(sup, t, k)?)
                } else {
                    None
                };
                let fed = method.feed(Done::Sampled {
                    outcomes: &judged,
                    noiseless,
                });
                if let Fed::Judged(verdict) = fed.map_err(internal)? {
                    let (samples, max) = (ilqr.samples, ilqr.max_iterations);
                    let last = method.history(m).and_then(|h| h.reports.last());
                    report_sampled(sup, t.at(), last, verdict, samples, max);
                }
                continue;
            }
            Request::Improve {
                unit: m,
                iteration,
                against,
                ..
            } => {
                let Some(t) = unit(m) else { break };
                let k = iteration as u32;
                match against {
                    Against::Previous => {
                        let b = batch
                            .take()
                            .ok_or_else(|| ProcessError::Internal("no samples to fit".into()))?;
                        serve::fit_and_step(sup, t.id, k, b)?;
                    }
                    Against::Policy => serve::c_step(sup, t, k)?,
                }
                Done::Improved {
                    kl: None,
                    eta: f64::NAN,
                }
            }
            Request::Train { what, iteration } => {
                let k = iteration as u32;
                match what {
                    Train::Task(m) => {
                        let Some(t) = unit(m) else { break };
                        let successes = method
                            .history(m)
                            .and_then(|h| h.reports.last())
                            .map_or(0, |r| r.successes);
                        let previous = training.take();
                        train_points =
                            serve::collect_and_train(sup, t, k, collect, successes, previous)?;
                        training = Some((t.id, k));
                    }
                    Train::CatchUp => sup.send_control(Phase::CatchUp, 0, 0)?,
                    Train::Joint => serve::train_joint(sup, k)?,
                }
                Done::Trained
            }
            Request::Evaluate {
                units,
                policy_of,
                noisy,
            } => {
                // The policy of `policy_of` is in unless its S-step is the one under way.
                if let Some(id) = training.take_if(|(task, _)| *task as usize == policy_of) {
                    serve::wait_for_training(sup, id)?;
                }
                let t0 = Instant::now();
                let r = if noisy {
                    sup.config.pipeline().noisy_evaluations as u32
                } else {
                    0
                };
                let of = policy_of as u32;
                global = serve::evaluate(sup, of, &order[..units.min(order.len())], r)?;
                sup.timings.evaluation += t0.elapsed();
                Done::Evaluated
            }
            Request::Close(Close::Unit(m)) => {
                let Some(t) = unit(m) else { break };
                let (points, evaluated) = (
                    std::mem::take(&mut train_points),
                    std::mem::take(&mut global),
                );
                let row = serve::task_row(sup, t, method.history(m), points, evaluated);
                rows.push(row);
                serve::write_results(sup, dir, &rows, collect)?;
                Done::Closed
            }
            Request::Close(Close::Iteration(iteration)) => {
                let conditions = global
                    .iter()
                    .zip(&sampled)
                    .map(|(e, s)| ConditionReport {
                        condition: e.condition,
                        mean_cost: s.mean_cost,
                        successes: s.successes,
                        policy_error: e.goal_error,
                        policy_success: e.success,
                        // The step multiplier stays in the ilqr.
                        step_mult: f64::NAN,
                    })
                    .collect();
                let line = log.observe(&IterationReport {
                    iteration,
                    conditions,
                });
                if let Some(e) = log.write_error() {
                    return Err(ProcessError::Internal(format!(
                        "{e}; free the disk, then continue with `smtgps run … --resume`"
                    )));
                }
                sup.progress(&line, true);
                Done::Closed
            }
        };
        method.feed(done).map_err(internal)?;
    }
    if !log.last().is_empty() {
        rows = iteration_rows(sup, dir, &log, &sampled, global)?;
    }
    Ok(rows)
}

/// A method's refusal, which only a driver's own mistake can cause.
fn internal(e: smtgps_shared::method::request::MethodError) -> ProcessError {
    ProcessError::Internal(e.to_string())
}

/// After the last iteration of every unit: `results.md`'s summary, and one row per unit, the
/// last holding the final policy's evaluation on every unit.
fn iteration_rows(
    sup: &Supervisor,
    dir: &Path,
    log: &MdgpsLog,
    sampled: &[Sampled],
    mut global: Vec<Evaluation>,
) -> Result<Vec<TaskResult>, ProcessError> {
    let config = &sup.config;
    let options = config.mdgps_options();
    let order = &config.run().task_order;
    let n = config.ilqr().samples;
    log.write_summary(config, &options).map_err(|e| {
        ProcessError::Internal(format!("{}: {e}", dir.join("results.md").display()))
    })?;
    let units = order.len();
    Ok((0..units)
        .map(|m| TaskResult {
            task: m,
            condition: order[m],
            iterations: options.iterations,
            solved: sampled[m].successes == n,
            local_cost: sampled[m].mean_cost,
            local_goal_error: f64::NAN,
            local_benchmark: None,
            local_successes: sampled[m].successes,
            samples: n,
            train_points: n * sup.env.dims().horizon,
            // Every unit trains at once: its steps are counted per run (timings.md).
            steps: None,
            global: if m + 1 == units {
                std::mem::take(&mut global)
            } else {
                Vec::new()
            },
        })
        .collect())
}
