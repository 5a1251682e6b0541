//! Algorithm 1 (MDGPS, `[policy] mode = "mdgps"`) as the supervisor drives it through the
//! workers, in the order of `shared::mdgps::Schedule`, the order the single-process loop keeps:
//! - a condition's samples: its task assignment (the ilqr publishes the condition's current
//!   controller, which the samplers then hold), then its N rollouts;
//! - the catch-up: `SetPhase(CatchUp)`, the learner trains on the starting controllers;
//! - a condition's C-step: `SetPhase(LocalOptimisation, m, k)`; the fitter publishes
//!   `dynamics (m, k)`, the learner `policy-linearisation (m, k)`, and the ilqr, from both,
//!   `controller (m, k + 1)`;
//! - the S-step: `SetPhase(PolicyTraining, 0, k)`; the learner publishes the policy of
//!   iteration k;
//! - the report: the policy alone (noiseless) on every condition.
//!
//! It writes `mdgps.csv` and `results.md` as `smtgps mdgps` does ([`MdgpsLog`]), and the
//! learner writes the last checkpoint, so the two drivers' runs can be compared file by file.
//! The step multiplier stays in the ilqr, so its column is empty here.

use std::path::Path;
use std::time::Instant;

use smtgps_process::ProcessError;
use smtgps_shared::method::mdgps::{ConditionReport, IterationReport, Next, Schedule};
use smtgps_wire::{ControllerKind, Phase, Role, TaskAssignment};

use crate::Supervisor;
use crate::algorithm::{evaluate_with, local_rollouts, stage_result, step_done};
use crate::plan::Batch;
use smtgps_outputs::mdgps_log::MdgpsLog;
use smtgps_outputs::results::TaskResult;

/// One condition's samples of its latest iteration, as the report needs them.
#[derive(Debug, Clone, Copy, Default)]
struct Sampled {
    mean_cost: f64,
    successes: usize,
}

/// Condition m's N rollouts of its controller of iteration k.
fn sample(sup: &mut Supervisor, m: u32, k: u32, condition: u32) -> Result<Sampled, ProcessError> {
    let n = sup.config.ilqr().samples as u32;
    let assignment = TaskAssignment {
        task: m,
        condition,
        samples_per_iteration: n,
        max_iterations: sup.config.mdgps_options().iterations as u32,
        run_seed: sup.config.run().seed,
        config_fingerprint: sup.fingerprint,
        ..Default::default()
    };
    sup.current_task = Some(assignment);
    sup.tasks.send(assignment)?;
    let (_, outcomes) = local_rollouts(sup, (m, k), condition, n, "condition")?;
    let total: f64 = outcomes.iter().map(|o| o.cost).sum();
    Ok(Sampled {
        mean_cost: total / outcomes.len() as f64,
        successes: outcomes.iter().filter(|o| o.success).count(),
    })
}

/// Condition m's C-step of iteration k: its fit, the policy's linearisation, the new controller.
fn c_step(sup: &mut Supervisor, m: u32, k: u32, condition: u32) -> Result<(), ProcessError> {
    let t0 = Instant::now();
    let n = sup.config.ilqr().samples as u32;
    let inputs = Batch::new(
        m,
        k,
        ControllerKind::Local,
        0,
        (0..n).map(|s| (s, condition)),
        t0,
    )
    .settled();
    let responsible = [Role::DynamicsFitter, Role::Ilqr, Role::EwcLearner];
    sup.run_stage(
        Phase::LocalOptimisation,
        (m, k),
        inputs,
        &responsible,
        |s| {
            let see = "smtgps-ilqr's and smtgps-ewc-learner's messages";
            step_done(s, (m, k), "condition", ["C-step", see])
        },
    )?;
    sup.timings.lqr += t0.elapsed();
    Ok(())
}

/// The S-step of iteration k (the learner publishes the policy as version k).
fn train(sup: &mut Supervisor, k: u32) -> Result<(), ProcessError> {
    let t0 = Instant::now();
    let inputs = Batch::new(0, k, ControllerKind::Local, 0, std::iter::empty(), t0).settled();
    sup.run_stage(
        Phase::PolicyTraining,
        (0, k),
        inputs,
        &[Role::EwcLearner],
        |s| match s.latest_policy {
            Some(((v, _), st, _)) if v == k => Some(stage_result(
                st,
                format!("the S-step of iteration {k} failed (see smtgps-ewc-learner's message)"),
            )),
            _ => None,
        },
    )?;
    sup.timings.training += t0.elapsed();
    Ok(())
}

/// Runs Algorithm 1 on every condition of `run.task_order` (see the module docs); returns one
/// row per condition, the last holding the final policy's evaluation on every condition.
pub(crate) fn drive(sup: &mut Supervisor, dir: &Path) -> Result<Vec<TaskResult>, ProcessError> {
    let config = sup.config.clone();
    let options = config.mdgps_options();
    let order = config.run().task_order.clone();
    let n = config.ilqr().samples;
    let mut log = MdgpsLog::new(dir, n);
    let mut schedule = Schedule::new(order.len(), options.iterations, true);
    let mut sampled = vec![Sampled::default(); order.len()];
    let mut global = Vec::new();
    loop {
        match schedule.next() {
            Next::Sample {
                condition: m,
                iteration: k,
            } => sampled[m] = sample(sup, m as u32, k as u32, order[m] as u32)?,
            Next::CatchUp => sup.send_control(Phase::CatchUp, 0, 0)?,
            Next::CStep {
                condition: m,
                iteration: k,
            } => c_step(sup, m as u32, k as u32, order[m] as u32)?,
            Next::Train { iteration: k } => train(sup, k as u32)?,
            Next::Report { iteration: k } => {
                // The policy of iteration k alone, noiseless, on every condition.
                let t0 = Instant::now();
                global = evaluate_with(sup, k as u32, &order, 0)?;
                sup.timings.evaluation += t0.elapsed();
                let conditions = global
                    .iter()
                    .zip(&sampled)
                    .map(|(e, s)| ConditionReport {
                        condition: e.condition,
                        mean_cost: s.mean_cost,
                        successes: s.successes,
                        policy_error: e.goal_error,
                        policy_success: e.success,
                        step_mult: f64::NAN,
                    })
                    .collect();
                let line = log.observe(&IterationReport {
                    iteration: k,
                    conditions,
                });
                sup.progress(&line, true);
            }
            Next::Finished => break,
        }
        schedule.done();
    }
    log.write_summary(&config, &options).map_err(|e| {
        ProcessError::Internal(format!("{}: {e}", dir.join("results.md").display()))
    })?;
    let rows = order.len();
    Ok((0..rows)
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
            // MDGPS trains every condition at once: its steps are counted per run (timings.md).
            steps: None,
            global: if m + 1 == rows {
                std::mem::take(&mut global)
            } else {
                Vec::new()
            },
        })
        .collect())
}
