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

use smtgps_process::{ProcessError, StageId, shape_of};
use smtgps_shared::config::Config;
use smtgps_shared::local::config::IlqrConfig;
use smtgps_shared::local::controller::LinearGaussianController;
use smtgps_shared::local::trajectory::Trajectory;
use smtgps_shared::method::experiment::make_env;
use smtgps_shared::policy::{PolicyError, PolicyLearner, TaskData, TaskReport, Tube};
use smtgps_shared::shape::Shape;
use smtgps_sim::env::Environment;
use smtgps_wire::policy::policy_parts;
use smtgps_wire::{Control, ControllerSlices, FLAG_EVALUATION, Header, Phase, TrajectorySlices};

pub mod mdgps;
mod run;
mod s_step;
pub use run::run;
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
    /// Points trained on and the final data loss; `None` for a policy restored from a
    /// checkpoint, which trained on nothing in this process.
    pub training: Option<(usize, f64)>,
}

impl Trained {
    /// The result of `learner` after training `id` (on `training`'s points, to its final data
    /// loss; `None` when restored): its policy payload and its last anchor's Fisher.
    fn of(id: StageId, learner: &PolicyLearner, training: Option<(usize, f64)>) -> Self {
        Trained {
            id,
            policy: policy_parts(&learner.policy()).concat(),
            fisher: learner
                .anchors()
                .last()
                .map(|a| a.fisher.clone())
                .unwrap_or_default(),
            training,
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
    tube: Tube,
    run_seed: u64,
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

/// What a learner's core takes from the messages it reads, under either method (the Algorithm
/// 2 [`Learner`] and [`mdgps::MdgpsLearner`]).
pub trait Inputs {
    /// A local controller of (task, iteration).
    fn on_controller(&mut self, id: StageId, c: &ControllerSlices<'_>);
    /// A trajectory.
    fn on_trajectory(&mut self, h: &Header, tr: &TrajectorySlices<'_>);
    /// A control message: a go-ahead.
    fn on_control(&mut self, c: &Control);
}

/// One message of the learner's inputs into `core`.
fn take_input(
    core: &mut impl Inputs,
    input: smtgps_process::Input,
) -> Result<smtgps_process::Flow, ProcessError> {
    use smtgps_process::Input;
    match input {
        Input::Controller(m) if m.header().is_ok() => {
            let h = *m.header();
            core.on_controller((h.task, h.iteration), &m.controller()?);
        }
        Input::Trajectory(m) => core.on_trajectory(m.header(), &m.trajectory()?),
        Input::Control(c) => core.on_control(&c),
        _ => {}
    }
    Ok(smtgps_process::Flow::Continue)
}

impl Inputs for Learner {
    /// A local controller (copied: it is needed after newer messages arrive).
    fn on_controller(&mut self, id: StageId, c: &ControllerSlices<'_>) {
        if self.controller.as_ref().is_none_or(|(cid, _)| id > *cid) {
            self.controller = Some((id, c.to_owned()));
        }
    }

    /// A trajectory: training samples 0..N + collect of the newest iteration are kept.
    fn on_trajectory(&mut self, h: &Header, tr: &TrajectorySlices<'_>) {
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
    fn on_control(&mut self, c: &Control) {
        if c.sets_phase(Phase::PolicyTraining) {
            self.go = Some((c.task, c.iteration));
        }
    }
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
            tube: config.pipeline().tube(),
            run_seed: config.run().seed,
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
        let data = TaskData::for_task(
            &samples,
            controller,
            &self.limits,
            self.tube,
            self.run_seed,
            u64::from(go.0),
        );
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
                let t = Trained::of(id, &learner, Some((points, report.loss.data)));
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
    /// The stage `id`, trained, fails after all: its checkpoint could not be saved (`why`
    /// names the file). Its result is dropped, so that a repeated request gets the failure too.
    pub fn fail_after_training(&mut self, id: StageId, why: String) -> Poll {
        if self.trained.as_ref().is_some_and(|t| t.id == id) {
            self.trained = None;
        }
        self.failed = Some((id, why.clone()));
        Poll::Failed(id, why)
    }

    /// Continues from `learner`, a checkpoint trained on tasks up to `task`: its policy is the
    /// stored result of `task`, published now (iteration 0: the checkpoint does not keep it).
    pub fn resume(&mut self, learner: PolicyLearner, task: u32) -> Poll {
        let t = Trained::of((task, 0), &learner, None);
        self.learner = Some(learner);
        self.trained = Some(t.clone());
        Poll::Publish(t)
    }

    /// Saves the learner's state (θ, normalisation, every anchor θ_i, F_i, λ_i, Adam) to
    /// `path`, if it is not training.
    pub fn save(&self, path: &std::path::Path) -> Result<(), ProcessError> {
        match &self.learner {
            // An I/O error keeps its own kind, so that a full or read-only disk says what to do.
            Some(l) => l.save(path).map_err(|e| match e {
                smtgps_shared::policy::PolicyError::Io { path, source } => {
                    ProcessError::io(path.display(), source)
                }
                e => e.into(),
            }),
            None => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests;
