//! The steps a driver asks the workers for, one function a request (protocol steps 2 to 4 of
//! the crate docs): a unit's assignment, its rollouts (and noiseless rollout), a fit and C-step
//! against the previous controller or the policy, D_m and a task's S-step, the S-step of every
//! unit at once, the policy's evaluation, and a task's row of the results. [`crate::drive`]
//! calls them in its method's order.

use std::path::Path;
use std::time::Instant;

use smtgps_process::ProcessError;
use smtgps_shared::local::task_loop::SampleOutcome;
use smtgps_shared::method::observe::{At, Event, Observer};
use smtgps_shared::method::request::History;
use smtgps_wire::{
    ControllerKind, FLAG_EVALUATION, FLAG_NOISELESS, Phase, Role, Status, TaskAssignment,
};

use crate::Supervisor;
use crate::plan::Batch;
use smtgps_outputs::results::{self, Evaluation, NoisyEvaluation, Outcome, TaskResult};

/// One unit of the method (a task of the order, or a condition), as the steps below need it.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Task {
    /// m, its place in the order.
    pub m: usize,
    /// The order's length.
    pub of: usize,
    /// m as the wire carries it.
    pub id: u32,
    /// Its condition index.
    pub condition: usize,
    /// N, the samples per iteration.
    pub n: u32,
}

impl Task {
    /// Where the task's events happen.
    pub fn at(&self) -> At {
        At {
            task: self.m,
            of: self.of,
            condition: self.condition,
        }
    }
}

/// Unit `t` begins: its assignment goes out (the workers take its condition; the ilqr
/// publishes its current controller).
pub(crate) fn assign(
    sup: &mut Supervisor,
    t: Task,
    max_iterations: usize,
) -> Result<(), ProcessError> {
    let assignment = TaskAssignment {
        task: t.id,
        condition: t.condition as u32,
        samples_per_iteration: t.n,
        max_iterations: max_iterations as u32,
        run_seed: sup.config.run().seed,
        config_fingerprint: sup.fingerprint,
        ..Default::default()
    };
    sup.current_task = Some(assignment);
    sup.tasks.send(assignment)?;
    Ok(())
}

/// Samples 0..`n` of (`task`, `k`)'s local controller from `condition`, with their outcomes in
/// sample order; a rollout that failed in its sampler stops the run (`what` names the task or
/// condition in the message).
pub(crate) fn local_rollouts(
    sup: &mut Supervisor,
    (task, k): (u32, u32),
    condition: u32,
    n: u32,
    what: &str,
) -> Result<(Batch, Vec<Outcome>), ProcessError> {
    let t0 = Instant::now();
    let batch = Batch::new(
        task,
        k,
        ControllerKind::Local,
        0,
        (0..n).map(|s| (s, condition)),
        t0,
    );
    let batch = sup.run_batch(batch)?;
    sup.timings.sampling += t0.elapsed();
    let outcomes: Vec<Outcome> = batch.outcomes().into_iter().filter_map(|o| o.2).collect();
    if let Some(i) = outcomes.iter().position(|o| o.failed) {
        return Err(ProcessError::StageFailed(format!(
            "{what} {task}, iteration {k}: rollout {i} failed in the sampler (see its message above)"
        )));
    }
    Ok((batch, outcomes))
}

/// One unit's samples of its latest iteration, as an iteration's report needs them.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Sampled {
    /// Their mean cost.
    pub mean_cost: f64,
    /// How many passed the success test at T.
    pub successes: usize,
}

/// Iteration k of unit `t` (protocol step 2; `what` names the unit in messages): N rollouts of
/// the local controller, as the local loop judges them, and as a report counts them; a rollout
/// that failed in its sampler stops the run.
pub(crate) fn sample(
    sup: &mut Supervisor,
    t: Task,
    k: u32,
    what: &str,
) -> Result<(Batch, Vec<SampleOutcome>, Sampled), ProcessError> {
    let (batch, outcomes) = local_rollouts(sup, (t.id, k), t.condition as u32, t.n, what)?;
    let total: f64 = outcomes.iter().map(|o| o.cost).sum();
    let sampled = Sampled {
        mean_cost: total / outcomes.len() as f64,
        successes: outcomes.iter().filter(|o| o.success).count(),
    };
    let benchmarks: Option<Vec<f64>> = outcomes.iter().map(|o| o.benchmark).collect();
    match benchmarks.filter(|b| !b.is_empty()) {
        Some(b) => sup
            .local_benchmark
            .insert(t.id, b.iter().sum::<f64>() / b.len() as f64),
        None => sup.local_benchmark.remove(&t.id),
    };
    let judged: Vec<SampleOutcome> = outcomes
        .iter()
        .map(|o| SampleOutcome {
            cost: o.cost,
            goal_error: o.goal_error,
            succeeded: o.held,
        })
        .collect();
    Ok((batch, judged, sampled))
}

/// The noiseless rollout of iteration k's local controller (`[ilqr] noiseless_success`), as the
/// local loop judges it. Flagged as an evaluation, so neither the fit nor D_m takes it.
pub(crate) fn sample_noiseless(
    sup: &mut Supervisor,
    t: Task,
    k: u32,
) -> Result<SampleOutcome, ProcessError> {
    let t0 = Instant::now();
    let batch = Batch::new(
        t.id,
        k,
        ControllerKind::Local,
        FLAG_EVALUATION | FLAG_NOISELESS,
        std::iter::once((0, t.condition as u32)),
        t0,
    );
    let batch = sup.run_batch(batch)?;
    sup.timings.sampling += t0.elapsed();
    match batch.outcomes().first().and_then(|o| o.2) {
        Some(o) if !o.failed => Ok(SampleOutcome {
            cost: o.cost,
            goal_error: o.goal_error,
            succeeded: o.held,
        }),
        _ => Err(ProcessError::StageFailed(format!(
            "task {}, iteration {k}: the local controller's noiseless rollout failed in the sampler (see its message above)",
            t.id
        ))),
    }
}

/// Task `t`'s row of the results (from its local loop's `history`), with its progress line.
pub(crate) fn task_row(
    sup: &mut Supervisor,
    t: Task,
    history: Option<History<'_>>,
    train_points: usize,
    global: Vec<Evaluation>,
) -> TaskResult {
    let solved_at = history.and_then(|h| h.solved_at);
    let last = history.and_then(|h| h.reports.last());
    let (iters, cost, goal_error, successes) = last.map_or((0, f64::NAN, f64::NAN, 0), |r| {
        (r.iteration, r.mean_cost, r.mean_goal_error, r.successes)
    });
    let solved = solved_at.is_some();
    sup.observe(&Event::TaskDone {
        at: t.at(),
        solved,
        last,
        policy_successes: global.iter().filter(|e| e.held).count(),
    });
    TaskResult {
        task: t.m,
        condition: t.condition,
        iterations: iters + 1,
        solved,
        local_cost: cost,
        local_goal_error: goal_error,
        local_benchmark: sup.local_benchmark.get(&t.id).copied(),
        local_successes: successes,
        samples: t.n as usize,
        train_points: train_points * sup.env.dims().horizon,
        global,
        steps: Some(sup.sampled.task(&sup.spawn.out, t.id)),
    }
}

/// `results.csv` and `results.md` with every row so far.
pub(crate) fn write_results(
    sup: &Supervisor,
    dir: &Path,
    rows: &[TaskResult],
    collect: u32,
) -> Result<(), ProcessError> {
    let config = &sup.config;
    let header = format!(
        "Environment {}, seed {}, mode {:?}, task order {:?} (condition indices), N = {}, collect_samples = {collect}, policy steps per task = {}.",
        config.environment(),
        config.run().seed,
        config.policy().mode,
        config.run().task_order,
        config.ilqr().samples,
        config.policy().steps_per_task
    );
    results::write(dir, "results.csv", &results::results_csv(rows))?;
    let mut md = results::results_md(rows, &header);
    if !rows.is_empty() {
        md.push_str(&smtgps_outputs::retention::Retention::of(rows).markdown());
    }
    results::write(dir, "results.md", &md)?;
    Ok(())
}

/// Takes in the tasks `smtgps task add` appended to the run's config since the last look: the
/// supervisor then works on the grown `run.task_order`. Any other change to the file is
/// reported once per look and ignored.
pub(crate) fn adopt_added_tasks(sup: &mut Supervisor) {
    match crate::task_add::reload(&sup.config, &sup.spawn.config) {
        Ok(Some(new)) => {
            let before = sup.config.run().task_order.len();
            let conditions = new.conditions();
            for (i, &c) in new.run().task_order.iter().enumerate().skip(before) {
                eprintln!(
                    "\nsmtgps: task {} added: condition {c} {:?}",
                    i + 1,
                    conditions.get(c).map_or(&[][..], |v| &v[..])
                );
            }
            sup.fingerprint = new.fingerprint();
            sup.config = new;
        }
        Ok(None) => {}
        Err(why) => eprintln!("\nsmtgps: {why}"),
    }
}

/// Waits for the resumed learner's policy of `task` (bounded by the start-up timeout).
pub(crate) fn wait_for_resumed_policy(sup: &mut Supervisor, task: u32) -> Result<(), ProcessError> {
    let limit = std::time::Duration::from_millis(sup.config.pipeline().startup_timeout_ms);
    let t0 = Instant::now();
    while sup.latest_policy.is_none_or(|p| (p.0).0 != task) {
        if t0.elapsed() > limit {
            return Err(ProcessError::WorkerLost(format!(
                "the resumed learner did not publish its checkpoint's policy (task {}) within {} ms",
                task + 1,
                limit.as_millis()
            )));
        }
        sup.pump(std::time::Duration::from_millis(50))?;
    }
    Ok(())
}

/// Ok when a stage's result has status Ok, else the stage failed with `failure`.
pub(crate) fn stage_result(status: u32, failure: String) -> Result<(), ProcessError> {
    if Status::from_u32(status) == Some(Status::Ok) {
        Ok(())
    } else {
        Err(ProcessError::StageFailed(failure))
    }
}

/// Whether the fit-and-step stage of `id` = (m, k) is over: its dynamics failed, or the
/// controller of (m, k + 1) came (Ok or failed). `what` names the stage's unit ("task",
/// "condition"), `step` the step, and `see` the workers whose messages tell more.
pub(crate) fn step_done(
    s: &Supervisor,
    id: (u32, u32),
    what: &str,
    [step, see]: [&str; 2],
) -> Option<Result<(), ProcessError>> {
    let (m, k) = id;
    if let Some((did, st, _)) = s.latest_dynamics
        && did == id
        && Status::from_u32(st) != Some(Status::Ok)
    {
        return Some(Err(ProcessError::StageFailed(format!(
            "the dynamics fit of {what} {m}, iteration {k} failed (see smtgps-dynamics-fitter's message)"
        ))));
    }
    match s.latest_controller {
        Some((cid, st, _)) if cid == (m, k + 1) => Some(stage_result(
            st,
            format!("the {step} of {what} {m}, iteration {k} failed (see {see})"),
        )),
        _ => None,
    }
}

/// Fit and step: dynamics (m, k) from the iteration's rollouts `batch`, then controller
/// (m, k + 1).
pub(crate) fn fit_and_step(
    sup: &mut Supervisor,
    task: u32,
    k: u32,
    batch: Batch,
) -> Result<(), ProcessError> {
    let t1 = Instant::now();
    let responsible = [Role::DynamicsFitter, Role::Ilqr];
    sup.run_stage(
        Phase::LocalOptimisation,
        (task, k),
        batch,
        &responsible,
        |s| step_done(s, (task, k), "task", ["LQR step", "smtgps-ilqr's message"]),
    )?;
    let t_ctrl = sup
        .latest_controller
        .map(|c| c.2)
        .unwrap_or_else(Instant::now);
    let t_dyn = sup
        .latest_dynamics
        .filter(|d| d.0 == (task, k))
        .map(|d| d.2)
        .unwrap_or(t_ctrl);
    sup.timings.fitting += t_dyn.saturating_duration_since(t1);
    sup.timings.lqr += t_ctrl.saturating_duration_since(t_dyn);
    Ok(())
}

/// Task `t` solved at iteration `k` (protocol step 3): D_m, the iteration's N samples
/// (`local_successes` of them successful) and `collect` more of the same controller; then,
/// once the `previous` task's S-step (if one is under way) has published its policy, the
/// go-ahead to train the global policy on D_m. Returns once the learner holds all of D_m (it
/// is busy training on it, or done), so the samplers may move on: the S-step goes on beside
/// the previous task's evaluation and the next task's local loop, and [`wait_for_training`]
/// waits for its policy. Returns the successful samples of D_m.
pub(crate) fn collect_and_train(
    sup: &mut Supervisor,
    t: Task,
    k: u32,
    collect: u32,
    local_successes: usize,
    previous: Option<(u32, u32)>,
) -> Result<usize, ProcessError> {
    let Task {
        id: task,
        condition,
        n,
        ..
    } = t;
    let mut train_points = 0;
    // D_m: the iteration's N samples and `collect` more of the same controller.
    let t0 = Instant::now();
    let all = Batch::new(
        task,
        k,
        ControllerKind::Local,
        0,
        (0..n + collect).map(|s| (s, condition as u32)),
        t0,
    )
    .settled();
    if collect > 0 {
        let extra = Batch::new(
            task,
            k,
            ControllerKind::Local,
            0,
            (n..n + collect).map(|s| (s, condition as u32)),
            t0,
        );
        let extra = sup.run_batch(extra)?;
        train_points = extra
            .outcomes()
            .iter()
            .filter(|o| o.2.is_some_and(|o| o.held))
            .count();
    }
    train_points += local_successes;
    sup.timings.collect += t0.elapsed();
    if let Some(id) = previous {
        wait_for_training(sup, id)?;
    }
    let t1 = Instant::now();
    sup.observe(&Event::Training {
        at: t.at(),
        iteration: k as usize,
        samples: train_points,
    });
    sup.run_stage(
        Phase::PolicyTraining,
        (task, k),
        all,
        &[Role::EwcLearner],
        |s| {
            let learner_busy_on_it = s.workers.0.iter().any(|w| {
                w.role == Role::EwcLearner && w.busy_on == Some((Phase::PolicyTraining, task, k))
            });
            match training_result(s, task) {
                None if learner_busy_on_it => Some(Ok(())),
                r => r,
            }
        },
    )?;
    sup.timings.training += t1.elapsed();
    Ok(train_points)
}

/// The outcome of training on task `task`, once its policy (or its failure) is in.
fn training_result(sup: &Supervisor, task: u32) -> Option<Result<(), ProcessError>> {
    match sup.latest_policy {
        Some(((t, _), st, _)) if t == task => Some(stage_result(
            st,
            format!(
                "training the global policy on task {} failed (see smtgps-ewc-learner's message)",
                task + 1
            ),
        )),
        _ => None,
    }
}

/// Waits for the S-step of (task, iteration), under way since [`collect_and_train`], to publish
/// its policy. Its inputs are all with the learner, so nothing is re-requested from the
/// samplers (they hold the next task's controller); an idle learner is given the go-ahead again
/// (it re-publishes a result it holds).
pub(crate) fn wait_for_training(
    sup: &mut Supervisor,
    (task, k): (u32, u32),
) -> Result<(), ProcessError> {
    let t0 = Instant::now();
    let nothing = Batch::new(task, k, ControllerKind::Local, 0, std::iter::empty(), t0).settled();
    let r = sup.run_stage(
        Phase::PolicyTraining,
        (task, k),
        nothing,
        &[Role::EwcLearner],
        |s| training_result(s, task),
    );
    sup.timings.training += t0.elapsed();
    r
}

/// The global policy trained after task `policy_task` on each of `tasks` (their conditions):
/// one noiseless rollout each (iteration 0, sample j = the task evaluated) and `r` with the
/// policy's own noise (iteration 1, samples j·r .. (j+1)·r; 0: noiseless only).
pub(crate) fn evaluate(
    sup: &mut Supervisor,
    policy_task: u32,
    tasks: &[usize],
    r: u32,
) -> Result<Vec<Evaluation>, ProcessError> {
    let now = Instant::now();
    let noiseless = Batch::new(
        policy_task,
        0,
        ControllerKind::Global,
        FLAG_EVALUATION | FLAG_NOISELESS,
        tasks.iter().enumerate().map(|(j, &c)| (j as u32, c as u32)),
        now,
    );
    let noiseless = sup.run_batch(noiseless)?;
    let mut noisy = Vec::new();
    if r > 0 {
        let batch = Batch::new(
            policy_task,
            1,
            ControllerKind::Global,
            FLAG_EVALUATION,
            tasks
                .iter()
                .enumerate()
                .flat_map(|(j, &c)| (j as u32 * r..(j as u32 + 1) * r).map(move |s| (s, c as u32))),
            now,
        );
        noisy = sup.run_batch(batch)?.outcomes();
    }
    let mut global = Vec::new();
    for (j, c, o) in noiseless.outcomes() {
        let Some(o) = o else { continue };
        let mine: Vec<Outcome> = noisy
            .iter()
            .filter(|(s, _, _)| s / r.max(1) == j)
            .filter_map(|(_, _, o)| *o)
            .collect();
        global.push(Evaluation {
            task: j as usize,
            condition: c as usize,
            cost: o.cost,
            goal_error: o.goal_error,
            success: o.success && !o.failed,
            held: o.held && !o.failed,
            benchmark: o.benchmark,
            noisy: NoisyEvaluation::of(&mine),
        });
    }
    Ok(global)
}

/// Unit m's C-step of iteration k against the policy: its fit, the policy's linearisation, the
/// new controller (the fitter publishes `dynamics (m, k)`, the learner `policy-linearisation
/// (m, k)`, and the ilqr, from both, `controller (m, k + 1)`).
pub(crate) fn c_step(sup: &mut Supervisor, t: Task, k: u32) -> Result<(), ProcessError> {
    let (m, condition, n) = (t.id, t.condition as u32, t.n);
    let t0 = Instant::now();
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

/// The S-step of iteration k on every unit at once (the learner publishes the policy as
/// version k).
pub(crate) fn train_joint(sup: &mut Supervisor, k: u32) -> Result<(), ProcessError> {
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
