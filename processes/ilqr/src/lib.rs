//! The ilqr process: on each task assignment it publishes the task's starting local controller
//! (iteration 0: the `[controller]` initial one, or the `[search]` result); then for every
//! iteration whose dynamics arrive it takes the C-step of `solve_condition` (`ilqr::c_step`,
//! the same function) on the iteration's N samples (collected from `trajectory`, ordered by
//! sample index), η carried from step to step, and publishes the controller of the next
//! iteration.
//!
//! The dynamics are used in place (a view over the received message). A repeated dynamics
//! message for a step already taken re-publishes that step's controller.

use std::time::Duration;

use smtgps_process::batch::Offer;
use smtgps_process::{
    Flow, Handler, Heartbeats, Input, IterationBatch, PHASE_SEARCH, PHASE_STEP_SELECTION,
    ProcessError, Runtime, Source, StageId, WorkerArgs, append_task_steps, load_config, run_worker,
    shape_of, worker_node,
};
use smtgps_shared::config::Config;
use smtgps_shared::cost::Cost;
use smtgps_shared::local::controller::LinearGaussianController;
use smtgps_shared::local::ilqr::c_step;
use smtgps_shared::local::rollout::{RolloutId, TaskEnv};
use smtgps_shared::local::task_loop::{LocalLoop, SampleOutcome};
use smtgps_shared::method::experiment::{
    fresh_start_beside, make_cost, make_env, starting_controller_beside,
};
use smtgps_shared::shape::Shape;
use smtgps_sim::env::Environment;
use smtgps_wire::{
    DynamicsSlices, FLAG_EVALUATION, Header, ProcessState, Role, Status, TrajectorySlices,
    controller_len, slice,
};

/// The name this worker logs under.
const WHO: &str = "smtgps-ilqr";

/// The optimiser's state, free of I/O.
pub struct Optimiser {
    config: Config,
    /// The run's config file, read again for a condition added while the job runs.
    config_path: Option<std::path::PathBuf>,
    env: Box<dyn Environment>,
    shape: Shape,
    n: usize,
    task: Option<(u32, usize)>,
    cost: Option<Box<dyn Cost>>,
    /// The latest controller, of (task, iteration).
    controller: Option<(StageId, LinearGaussianController)>,
    eta: f64,
    batch: Option<IterationBatch>,
    /// The task's local loop, fed the same sample outcomes as the supervisor's: it says when the
    /// loop has stalled and the step starts afresh (`[search] retry_after`).
    local: LocalLoop,
}

/// The result of a step.
#[derive(Debug)]
pub enum Step<'a> {
    /// The controller to publish (a new step's, or the stored one re-published).
    Controller(StageId, &'a LinearGaussianController),
    /// The step of (task, iteration) failed.
    Failed(StageId, String),
    /// Not ready (samples missing) or not for the current controller.
    NotReady,
}

impl Optimiser {
    /// From the config.
    pub fn new(config: Config) -> Result<Self, ProcessError> {
        let env = make_env(&config)?;
        let local = LocalLoop::new(config.ilqr()).with_retry_after(config.search().retry_after);
        Ok(Optimiser {
            shape: shape_of(env.as_ref()),
            n: config.ilqr().samples,
            eta: config.ilqr().initial_eta,
            env,
            config,
            config_path: None,
            local,
            task: None,
            cost: None,
            controller: None,
            batch: None,
        })
    }

    /// Reads `path` again when a task names a condition the optimiser does not know (one added
    /// with `smtgps task add`).
    pub fn with_config_path(mut self, path: &std::path::Path) -> Self {
        self.config_path = Some(path.to_path_buf());
        self
    }

    /// The run's (T, dX, dU).
    pub fn shape(&self) -> Shape {
        self.shape
    }

    /// A task assignment: a new task gets its initial controller (iteration 0), which is
    /// returned for publishing; a repeated assignment returns the latest controller again.
    /// `wait` is called about every heartbeat period while a search runs.
    pub fn on_task(
        &mut self,
        task: u32,
        condition: usize,
        wait: &mut dyn FnMut(),
    ) -> Result<Step<'_>, ProcessError> {
        match self.task {
            Some((t, _)) if t > task => return Ok(Step::NotReady),
            Some((t, _)) if t == task => {}
            _ => {
                if condition >= self.config.conditions().len()
                    && let Some(path) = &self.config_path
                {
                    self.config = smtgps_process::load_config(path)?;
                }
                let conditions = self.config.conditions();
                let Some(cond) = conditions.get(condition) else {
                    return Err(ProcessError::BadRequest(format!(
                        "task {task} names condition {condition}; the config has {}",
                        conditions.len()
                    )));
                };
                let cost = make_cost(&self.config, cond);
                let period = self.period();
                let init = starting_controller_beside(
                    &self.config,
                    self.env.as_mut(),
                    cond,
                    self.config.run().seed,
                    u64::from(task),
                    period,
                    wait,
                )?;
                self.cost = Some(cost);
                self.controller = Some(((task, 0), init));
                self.eta = self.config.ilqr().initial_eta;
                self.batch = None;
                self.local = LocalLoop::new(self.config.ilqr())
                    .with_retry_after(self.config.search().retry_after);
                self.task = Some((task, condition));
            }
        }
        Ok(match &self.controller {
            Some((id, c)) => Step::Controller(*id, c),
            None => Step::NotReady,
        })
    }

    /// A trajectory (training samples 0..N of the current task are kept).
    pub fn on_trajectory(&mut self, h: &Header, tr: &TrajectorySlices<'_>) -> Offer {
        if h.flags & FLAG_EVALUATION != 0 || !h.is_ok() {
            return Offer::Outside;
        }
        if self.task.is_none_or(|(t, _)| t != h.task) {
            return Offer::Outside;
        }
        let id = (h.task, h.iteration);
        match &self.batch {
            Some(b) if b.id > id => return Offer::Outside,
            Some(b) if b.id == id => {}
            _ => self.batch = Some(IterationBatch::new(id, self.shape, self.n)),
        }
        self.batch
            .as_mut()
            .map_or(Offer::Outside, |b| b.offer(id, h.sample, tr))
    }

    /// Whether the dynamics of `id` can be used now (the batch is complete and the controller
    /// is that iteration's, or the step was taken already).
    pub fn ready_for(&self, id: StageId) -> bool {
        match &self.controller {
            Some((cid, _)) if *cid == (id.0, id.1 + 1) => true,
            Some((cid, _)) if *cid == id => self
                .batch
                .as_ref()
                .is_some_and(|b| b.id == id && b.is_complete()),
            _ => false,
        }
    }

    /// The heartbeat period.
    fn period(&self) -> Duration {
        Duration::from_millis(self.config.pipeline().heartbeat_ms)
    }

    /// Dynamics of (task, iteration) (a view over the received message): the LQR step, and
    /// a fresh start from a new search if the loop stalled (`wait` is called about every
    /// heartbeat period while it runs; its environment steps are added to `search_steps`).
    pub fn on_dynamics(
        &mut self,
        id: StageId,
        dynamics: &DynamicsSlices<'_>,
        search_steps: &mut u64,
        wait: &mut dyn FnMut(),
    ) -> Step<'_> {
        let Some((cid, _)) = &self.controller else {
            return Step::NotReady;
        };
        let cid = *cid;
        if cid == (id.0, id.1 + 1) {
            let (i, c) = self
                .controller
                .as_ref()
                .map(|(i, c)| (*i, c))
                .expect("checked");
            return Step::Controller(i, c);
        }
        if cid != id || !self.ready_for(id) {
            return Step::NotReady;
        }
        let (Some(batch), Some(cost), Some((_, controller))) =
            (&self.batch, &self.cost, &self.controller)
        else {
            return Step::NotReady;
        };
        let samples: Vec<(&[f64], &[f64])> = (0..batch.len()).map(|i| batch.sample(i)).collect();
        let Some(condition) = self
            .task
            .and_then(|(_, c)| self.config.conditions().get(c).cloned())
        else {
            return Step::NotReady;
        };
        let ids = RolloutId {
            run_seed: self.config.run().seed,
            task: u64::from(id.0),
            iteration: u64::from(id.1),
            sample: 0,
        };
        // The supervisor asked for this step: its loop's verdict on these samples was "step".
        let outcomes: Vec<SampleOutcome> = samples
            .iter()
            .map(|(xs, _)| SampleOutcome {
                cost: 0.0,
                goal_error: 0.0,
                succeeded: self
                    .config
                    .ilqr()
                    .succeeds(self.env.as_ref(), xs, self.shape.dx),
            })
            .collect();
        // One step per iteration, in order, from the task's start (a restarted run redoes it).
        debug_assert_eq!(self.local.iteration(), id.1 as usize);
        self.local.record(&outcomes);
        match c_step(
            &mut TaskEnv {
                env: self.env.as_mut(),
                condition: &condition,
                cost: cost.as_ref(),
            },
            *dynamics,
            &samples,
            controller,
            self.eta,
            self.config.ilqr(),
            ids,
        ) {
            Ok(step) => {
                self.eta = step.next_eta;
                let next = (id.0, id.1 + 1);
                let retry = self.local.fresh_start();
                self.local.stepped(step.kl, step.eta);
                let mut controller = step.controller;
                if let Some(attempt) = retry {
                    let period = self.period();
                    let before = smtgps_sim::counter::steps_taken();
                    let fresh = fresh_start_beside(
                        &self.config,
                        &condition,
                        self.config.run().seed,
                        u64::from(id.0),
                        attempt,
                        period,
                        wait,
                    );
                    *search_steps += smtgps_sim::counter::steps_taken() - before;
                    match fresh {
                        Ok(Some(c)) => {
                            eprintln!(
                                "\nsmtgps-ilqr: task {} stalled (no sample succeeded in {} iterations); starting afresh from search attempt {attempt}",
                                id.0 + 1,
                                self.config.search().retry_after
                            );
                            controller = c;
                            self.eta = self.config.ilqr().initial_eta;
                        }
                        Ok(None) => {}
                        Err(e) => return Step::Failed(id, format!("fresh start {attempt}: {e}")),
                    }
                }
                self.controller = Some((next, controller));
                let (i, c) = self
                    .controller
                    .as_ref()
                    .map(|(i, c)| (*i, c))
                    .expect("just set");
                Step::Controller(i, c)
            }
            Err(e) => Step::Failed(id, e.to_string()),
        }
    }
}

pub mod mdgps;

fn publish(
    out: &smtgps_wire::SlicePublisher<slice::Controller>,
    shape: Shape,
    step: Step<'_>,
) -> Result<(), ProcessError> {
    match step {
        Step::Controller((task, iteration), c) => {
            out.send_controller(
                Header::new(shape).with_task(task).with_iteration(iteration),
                c,
            )?;
        }
        Step::Failed((task, iteration), e) => {
            eprintln!("smtgps-ilqr: task {task}, iteration {iteration}: LQR step failed: {e}");
            let h = Header::new(shape)
                .with_task(task)
                .with_iteration(iteration + 1)
                .with_status(Status::Failed);
            out.send_parts(h, &[&vec![0.0; controller_len(shape)]])?;
        }
        Step::NotReady => {}
    }
    Ok(())
}

/// The optimiser's loop (Algorithm 2): what it does with each message, and the LQR step once
/// the waiting dynamics can be used.
struct IlqrLoop<'a> {
    args: &'a WorkerArgs,
    opt: Optimiser,
    shape: Shape,
    out: smtgps_wire::SlicePublisher<slice::Controller>,
    /// Dynamics that came before their samples were complete wait here (in place).
    waiting: Option<smtgps_wire::Received<slice::Dynamics>>,
    clock: smtgps_process::ComputeClock,
}

impl Handler for IlqrLoop<'_> {
    fn inputs(&self) -> Vec<Source> {
        vec![
            Source::Control,
            Source::Tasks,
            Source::Trajectories,
            Source::Dynamics,
        ]
    }

    fn on_input(&mut self, hb: &mut Heartbeats, input: Input) -> Result<Flow, ProcessError> {
        match input {
            Input::Task(t) => {
                let t0 = std::time::Instant::now();
                let before = smtgps_sim::counter::steps_taken();
                let step = self.opt.on_task(t.task, t.condition as usize, &mut || {
                    let _ = hb.tick(ProcessState::Busy);
                })?;
                self.clock.total += t0.elapsed();
                let steps = smtgps_sim::counter::steps_taken() - before;
                append_task_steps(self.args, Role::Ilqr, (t.task, 0), PHASE_SEARCH, steps);
                publish(&self.out, self.shape, step)?;
            }
            Input::Trajectory(m) => {
                self.opt.on_trajectory(m.header(), &m.trajectory()?);
            }
            Input::Dynamics(m) => self.waiting = Some(m),
            _ => {}
        }
        Ok(Flow::Continue)
    }

    fn on_pass(&mut self, hb: &mut Heartbeats) -> Result<Flow, ProcessError> {
        let Some(m) = &self.waiting else {
            return Ok(Flow::Continue);
        };
        let h = *m.header();
        let id = (h.task, h.iteration);
        if !h.is_ok() {
            self.waiting = None; // the supervisor sees the failure on `dynamics` itself
        } else if self.opt.ready_for(id) {
            hb.send(ProcessState::Busy)?;
            let d = m.dynamics()?;
            let t0 = std::time::Instant::now();
            let before = smtgps_sim::counter::steps_taken();
            let mut search = 0;
            let step = self.opt.on_dynamics(id, &d, &mut search, &mut || {
                let _ = hb.tick(ProcessState::Busy);
            });
            self.clock.total += t0.elapsed();
            // A stalled loop's fresh start is search, the rest step selection.
            let steps = smtgps_sim::counter::steps_taken() - before;
            append_task_steps(self.args, Role::Ilqr, id, PHASE_SEARCH, search);
            let selection = steps.saturating_sub(search);
            append_task_steps(self.args, Role::Ilqr, id, PHASE_STEP_SELECTION, selection);
            publish(&self.out, self.shape, step)?;
            self.waiting = None;
        }
        Ok(Flow::Continue)
    }

    fn on_heartbeat(&mut self) -> Result<(), ProcessError> {
        // A sampler that attached late gets the latest controller from the history.
        Ok(self.out.refresh()?)
    }
}

/// Runs the optimiser until a Shutdown control message or Ctrl-C (under
/// `[policy] mode = "mdgps"`, the optimiser of every condition: [`mdgps`]).
pub fn run(args: &WorkerArgs) -> Result<(), ProcessError> {
    let config = load_config(&args.config)?;
    if smtgps_shared::method::choice::serving(&config).all_at_once {
        return mdgps::run(args, config);
    }
    let heartbeat = Duration::from_millis(config.pipeline().heartbeat_ms);
    let opt = Optimiser::new(config)?.with_config_path(&args.config);
    let shape = opt.shape();
    let epoch = args.epoch;
    let node = worker_node(args, Role::Ilqr)?;
    let mut ilqr = IlqrLoop {
        args,
        opt,
        shape,
        out: node.outbox::<slice::Controller>(epoch, controller_len(shape))?,
        waiting: None,
        clock: smtgps_process::ComputeClock::default(),
    };
    let rt = Runtime::new(WHO, &node, epoch, shape, heartbeat);
    run_worker(rt, &mut ilqr)?;
    ilqr.clock
        .write_with_steps(args, Role::Ilqr, smtgps_process::PHASE_OPTIMIZER);
    Ok(())
}

#[cfg(test)]
mod tests;
