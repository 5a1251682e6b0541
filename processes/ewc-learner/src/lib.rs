//! The ewc-learner process: buffers the current iteration's trajectories (all of samples
//! 0..N + collect_samples, from `trajectory`) and the latest local controller (from
//! `controller`); when the supervisor says the task's local controller succeeded at an iteration
//! (control `SetPhase(PolicyTraining, task, iteration)`), it trains the global policy on the
//! successful ones (D_m, targets clipped to the actuator limits) with the EWC term of every
//! earlier task (`[policy] mode`: smtgps, or policy1 with λ = 0), in a background thread so its
//! heartbeat goes on, and publishes the policy (θ, normalisation, variance; see
//! `smtgps_wire::policy`) on `policy` and the task's diagonal Fisher on `fisher`.
//!
//! A repeated go-ahead for a task already trained re-publishes the stored result.

use std::sync::mpsc::{self, RecvTimeoutError};
use std::time::Duration;

use smtgps_process::{
    Flow, Heartbeats, ParentWatch, ProcessError, StageId, Waiter, WorkerArgs, drain_control,
    drain_slices, is_shutdown, load_config, shape_of,
};
use smtgps_shared::config::Config;
use smtgps_shared::controller::LinearGaussianController;
use smtgps_shared::experiment::make_env;
use smtgps_shared::ilqr::IlqrConfig;
use smtgps_shared::policy::{PolicyError, PolicyLearner, TaskData, TaskReport};
use smtgps_shared::shape::Shape;
use smtgps_shared::trajectory::Trajectory;
use smtgps_sim::env::Environment;
use smtgps_wire::policy::{policy_len, policy_parts};
use smtgps_wire::{
    Channel, Control, ControllerSlices, Expect, FLAG_EVALUATION, Header, Phase, ProcessState, Role,
    SlicePublisher, Status, TrajectorySlices, WireNodeBuilder,
};

mod s_step;
pub use s_step::train_task;

/// The name this worker logs under.
const WHO: &str = "smtgps-ewc-learner";

/// A trained task, as published.
#[derive(Debug, Clone, PartialEq)]
pub struct Trained {
    /// The (task, iteration) whose samples it was trained on.
    pub id: StageId,
    /// The policy payload.
    pub policy: Vec<f64>,
    /// diag F of the task.
    pub fisher: Vec<f64>,
    /// Points trained on.
    pub points: usize,
    /// The final data loss.
    pub loss: f64,
}

impl Trained {
    /// The result of `learner` after training `id` on `points` points with final data loss
    /// `loss`: its policy payload and its last anchor's Fisher.
    fn of(id: StageId, learner: &PolicyLearner, points: usize, loss: f64) -> Self {
        Trained {
            id,
            policy: policy_parts(&learner.policy()).concat(),
            fisher: learner
                .anchors()
                .last()
                .map(|a| a.fisher.clone())
                .unwrap_or_default(),
            points,
            loss,
        }
    }
}

/// The learner's state, free of I/O.
pub struct Learner {
    env: Box<dyn Environment>,
    ilqr: IlqrConfig,
    shape: Shape,
    total: usize,
    limits: Vec<f64>,
    learner: Option<PolicyLearner>,
    controller: Option<(StageId, LinearGaussianController)>,
    batch: Option<(StageId, Vec<Option<Trajectory>>)>,
    go: Option<StageId>,
    training: Option<StageId>,
    trained: Option<Trained>,
    failed: Option<(StageId, String)>,
}

/// What [`Learner::poll`] asks the shell to do.
#[derive(Debug)]
pub enum Poll {
    /// Nothing.
    Nothing,
    /// Train `learner` on `data` (for (task, iteration)), then hand both back to
    /// [`Learner::finish`].
    Train(
        StageId,
        Box<PolicyLearner>,
        TaskData,
        Box<LinearGaussianController>,
    ),
    /// Publish the stored result.
    Publish(Trained),
    /// Training on (task, iteration) failed: publish a failure.
    Failed(StageId, String),
}

impl Learner {
    /// From the config.
    pub fn new(config: &Config) -> Result<Self, ProcessError> {
        let env = make_env(config)?;
        let shape = shape_of(env.as_ref());
        let learner = PolicyLearner::new(shape.dx, shape.du, config.policy().clone())?;
        Ok(Learner {
            env,
            ilqr: config.ilqr().clone(),
            shape,
            total: config.ilqr().samples + config.pipeline().collect_samples,
            limits: config.action_limits(),
            learner: Some(learner),
            controller: None,
            batch: None,
            go: None,
            training: None,
            trained: None,
            failed: None,
        })
    }

    /// The run's shape.
    pub fn shape(&self) -> Shape {
        self.shape
    }

    /// A local controller (copied: it is needed after newer messages arrive).
    pub fn on_controller(&mut self, id: StageId, c: &ControllerSlices<'_>) {
        if self.controller.as_ref().is_none_or(|(cid, _)| id > *cid) {
            self.controller = Some((id, c.to_owned()));
        }
    }

    /// A trajectory: training samples 0..N + collect of the newest iteration are kept.
    pub fn on_trajectory(&mut self, h: &Header, tr: &TrajectorySlices<'_>) {
        if h.flags & FLAG_EVALUATION != 0 {
            return;
        }
        let id = (h.task, h.iteration);
        let i = h.sample as usize;
        if i >= self.total {
            return;
        }
        match &self.batch {
            Some((bid, _)) if *bid > id => return,
            Some((bid, _)) if *bid == id => {}
            _ => self.batch = Some((id, vec![None; self.total])),
        }
        if let Some((_, v)) = &mut self.batch
            && v[i].is_none()
        {
            // A failed rollout counts as seen, not successful.
            v[i] = Some(if h.is_ok() {
                tr.to_owned()
            } else {
                Trajectory {
                    shape: tr.shape,
                    xs: Vec::new(),
                    us: Vec::new(),
                    costs: Vec::new(),
                }
            });
        }
    }

    /// A control message: the go-ahead to train on (task, iteration).
    pub fn on_control(&mut self, c: &Control) {
        if c.sets_phase(Phase::PolicyTraining) {
            self.go = Some((c.task, c.iteration));
        }
    }

    /// How many of the go-ahead's samples are in.
    pub fn have(&self) -> usize {
        self.batch
            .as_ref()
            .map_or(0, |(_, v)| v.iter().filter(|s| s.is_some()).count())
    }

    /// The next thing to do.
    pub fn poll(&mut self) -> Poll {
        let Some(go) = self.go else {
            return Poll::Nothing;
        };
        if let Some(t) = &self.trained
            && t.id.0 >= go.0
        {
            self.go = None;
            return Poll::Publish(t.clone());
        }
        if let Some((id, e)) = &self.failed
            && *id == go
        {
            self.go = None;
            return Poll::Failed(*id, e.clone());
        }
        if self.training.is_some() {
            return Poll::Nothing;
        }
        let complete =
            matches!(&self.batch, Some((id, v)) if *id == go && v.iter().all(Option::is_some));
        let Some((cid, controller)) = &self.controller else {
            return Poll::Nothing;
        };
        if !complete || *cid != go {
            return Poll::Nothing;
        }
        let samples: Vec<Trajectory> = self
            .batch
            .as_ref()
            .map(|(_, v)| {
                v.iter()
                    .flatten()
                    .filter(|s| {
                        !s.xs.is_empty() && self.ilqr.succeeds(self.env.as_ref(), &s.xs, s.shape.dx)
                    })
                    .cloned()
                    .collect()
            })
            .unwrap_or_default();
        let data = TaskData::from_samples(&samples, controller).and_then(|mut d| {
            d.clip_targets(&self.limits)?;
            Ok(d)
        });
        match (data, self.learner.take()) {
            (Ok(d), Some(l)) => {
                self.training = Some(go);
                Poll::Train(go, Box::new(l), d, Box::new(controller.clone()))
            }
            (Err(e), l) => {
                self.learner = l;
                self.failed = Some((go, e.to_string()));
                self.go = None;
                Poll::Failed(go, e.to_string())
            }
            (Ok(_), None) => Poll::Nothing,
        }
    }

    /// Training of `id` ended: keeps the learner, stores the result and returns what to
    /// publish.
    pub fn finish(
        &mut self,
        id: StageId,
        learner: PolicyLearner,
        points: usize,
        result: Result<TaskReport, PolicyError>,
    ) -> Poll {
        self.training = None;
        let out = match result {
            Ok(report) => {
                let t = Trained::of(id, &learner, points, report.loss.data);
                self.trained = Some(t.clone());
                Poll::Publish(t)
            }
            Err(e) => {
                self.failed = Some((id, e.to_string()));
                Poll::Failed(id, e.to_string())
            }
        };
        if self.go == Some(id) {
            self.go = None;
        }
        self.learner = Some(learner);
        out
    }
}

impl Learner {
    /// Continues from `learner`, a checkpoint trained on tasks up to `task`: its policy is the
    /// stored result of `task`, published now (iteration 0: the checkpoint does not keep it).
    pub fn resume(&mut self, learner: PolicyLearner, task: u32) -> Poll {
        let t = Trained::of((task, 0), &learner, 0, f64::NAN);
        self.learner = Some(learner);
        self.trained = Some(t.clone());
        Poll::Publish(t)
    }

    /// Saves the learner's state (θ, normalisation, every anchor θ_i, F_i, λ_i, Adam) to
    /// `path`, if it is not training.
    pub fn save(&self, path: &std::path::Path) -> Result<(), ProcessError> {
        match &self.learner {
            Some(l) => Ok(l.save(path)?),
            None => Ok(()),
        }
    }
}

/// Where a trained policy and its Fisher information go.
struct Outputs<'a> {
    shape: Shape,
    policy_len: usize,
    policy: &'a SlicePublisher,
    fisher: &'a SlicePublisher,
}

impl Outputs<'_> {
    /// Publishes a finished training (policy and Fisher) or its failure (an empty policy with
    /// status Failed); anything else sends nothing.
    fn publish(&self, p: Poll) -> Result<(), ProcessError> {
        match p {
            Poll::Publish(t) => {
                let h = Header::new(self.shape)
                    .with_task(t.id.0)
                    .with_iteration(t.id.1);
                self.policy.send_vector(h, &t.policy)?;
                self.fisher.send_vector(h, &t.fisher)?;
                eprintln!(
                    "{WHO}: task {} trained on {} points (iteration {}), loss {:.4}",
                    t.id.0, t.points, t.id.1, t.loss
                );
            }
            Poll::Failed((task, iteration), e) => {
                eprintln!("{WHO}: task {task}: training failed: {e}");
                let h = Header::new(self.shape)
                    .with_task(task)
                    .with_iteration(iteration)
                    .with_status(Status::Failed);
                self.policy.send_vector(h, &vec![0.0; self.policy_len])?;
            }
            Poll::Nothing | Poll::Train(..) => {}
        }
        Ok(())
    }
}

/// A learner restarted with `--resume-from` takes the checkpoint's state (trained up to
/// `--resume-task`), to be published as that task's policy.
fn resumed(
    core: &mut Learner,
    args: &WorkerArgs,
    sizes: &[usize],
) -> Result<Option<Poll>, ProcessError> {
    let (Some(path), Some(task)) = (&args.resume_from, args.resume_task) else {
        return Ok(None);
    };
    let learner = PolicyLearner::load(path, Some(sizes))?;
    eprintln!(
        "{WHO}: resumed from {} (trained up to task {task})",
        path.display()
    );
    Ok(Some(core.resume(learner, task)))
}

/// The training thread's result, if it arrives within `timeout`.
fn finished(rx: &Job, timeout: Duration) -> Result<Option<JobResult>, ProcessError> {
    match rx.recv_timeout(timeout) {
        Ok(r) => Ok(Some(r)),
        Err(RecvTimeoutError::Timeout) => Ok(None),
        Err(RecvTimeoutError::Disconnected) => Err(ProcessError::Internal(
            "the training thread panicked".into(),
        )),
    }
}

/// The checkpoint of the task boundary after task `task` was trained: a run can be resumed
/// from it (a failed write is reported, not fatal).
fn checkpoint(core: &Learner, args: &WorkerArgs, task: u32) {
    if let Some(dir) = &args.out {
        let path = dir.join(format!("learner-after-task{}.bin", task + 1));
        if let Err(e) = core.save(&path) {
            eprintln!("{WHO}: checkpoint {}: {e}", path.display());
        }
    }
}

type Job = mpsc::Receiver<JobResult>;

/// What the training thread sends back: the stage, the learner, the points trained on, the
/// report and the time it took.
type JobResult = (
    StageId,
    PolicyLearner,
    usize,
    Result<TaskReport, PolicyError>,
    Duration,
);

/// Runs the learner until a Shutdown control message or Ctrl-C.
pub fn run(args: &WorkerArgs) -> Result<(), ProcessError> {
    let mut config = load_config(&args.config)?;
    let mut core = Learner::new(&config)?;
    let shape = core.shape();
    let layout = smtgps_wire::policy::policy_layout(&config, shape)?;
    let epoch = args.epoch;
    let node = WireNodeBuilder::new(&args.run, Role::EwcLearner)
        .cleanup_dead_nodes(false)
        .open_only(true)
        .create()?;
    let control = node.subscriber::<Control>(Some(epoch))?;
    let trajectories = node.slice_subscriber(
        Channel::Trajectory,
        Expect::shape(shape).with_run_epoch(epoch),
    )?;
    let controllers = node.slice_subscriber(
        Channel::Controller,
        Expect::shape(shape).with_run_epoch(epoch),
    )?;
    let policy_out = node.slice_publisher(Channel::Policy, epoch, policy_len(&layout))?;
    let fisher_out = node.slice_publisher(Channel::Fisher, epoch, layout.n_params())?;
    let mut hb = Heartbeats::new(
        &node,
        epoch,
        Duration::from_millis(config.pipeline().heartbeat_ms),
    )?;
    hb.send(ProcessState::Idle)?;
    let mut job: Option<Job> = None;
    let mut clock = smtgps_process::ComputeClock::default();
    let outputs = Outputs {
        shape,
        policy_len: policy_len(&layout),
        policy: &policy_out,
        fisher: &fisher_out,
    };
    let publish = |p: Poll| outputs.publish(p);
    if let Some(p) = resumed(&mut core, args, layout.sizes())? {
        publish(p)?;
    }
    let parent = ParentWatch::new();
    let waitset = smtgps_wire::waitset()?;
    let waiter = Waiter::attach(&waitset, &[&control, &trajectories, &controllers])?;
    loop {
        if is_shutdown() {
            break;
        }
        if parent.gone() {
            eprintln!("{WHO}: the supervisor is gone; exiting");
            break;
        }
        match &job {
            // While training, block on the training thread's result (bounded by the heartbeat
            // period); nothing else is needed until the policy is out.
            Some(rx) => {
                if let Some((id, learner, points, result, took)) = finished(rx, hb.until_next())? {
                    job = None;
                    clock.total += took;
                    let p = core.finish(id, learner, points, result);
                    let trained = matches!(p, Poll::Publish(_));
                    publish(p)?;
                    if trained {
                        checkpoint(&core, args, id.0);
                    }
                }
                waiter.drain_wakeups()?;
            }
            None => waiter.wait(hb.until_next())?,
        }
        drain_slices(WHO, &controllers, |m| {
            if m.header().is_ok() {
                let h = *m.header();
                core.on_controller((h.task, h.iteration), &m.controller()?);
            }
            Ok(Flow::Continue)
        })?;
        drain_slices(WHO, &trajectories, |m| {
            core.on_trajectory(m.header(), &m.trajectory()?);
            Ok(Flow::Continue)
        })?;
        let control_flow = drain_control(WHO, &control, |c| {
            core.on_control(&c);
            Ok(())
        })?;
        if control_flow == Flow::Stop {
            break;
        }
        match core.poll() {
            Poll::Train(id, mut learner, data, controller) => {
                let points = data.len();
                hb.send(ProcessState::Busy)?;
                if id.0 as usize >= config.run().task_order.len() {
                    // A task added while the job runs (`smtgps task add`): its condition is in
                    // the run's config file now.
                    config = load_config(&args.config)?;
                }
                let (tx, rx) = mpsc::channel();
                let config = config.clone();
                std::thread::spawn(move || {
                    let t0 = std::time::Instant::now();
                    let r = train_task(&config, &mut learner, &data, &controller, id.0);
                    let _ = tx.send((id, *learner, points, r, t0.elapsed()));
                });
                job = Some(rx);
            }
            p => publish(p)?,
        }
        if hb.until_next().is_zero() {
            // A sampler that (re)started late gets the latest policy from the history.
            policy_out.refresh()?;
        }
        hb.tick(if job.is_some() {
            ProcessState::Busy
        } else {
            ProcessState::Idle
        })?;
    }
    let _ = hb.send(ProcessState::Stopping);
    clock.write(args, Role::EwcLearner);
    Ok(())
}

#[cfg(test)]
mod tests;
