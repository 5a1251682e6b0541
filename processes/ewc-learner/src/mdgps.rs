//! The ewc-learner process under MDGPS (`[policy] mode = "mdgps"`, Algorithm 1): it keeps every
//! condition's samples of its latest iteration and its latest local controller, and
//! - on `SetPhase(CatchUp, 0, 0)` trains the untrained policy on every condition's samples of
//!   iteration 0 labelled with the starting controllers (`[mdgps] policy_steps` Adam steps);
//! - on `SetPhase(LocalOptimisation, m, k)` publishes the policy linearised at condition m's
//!   samples of iteration k (`policy-linearisation (m, k)`), the C-step's reference;
//! - on `SetPhase(PolicyTraining, 0, k)` takes the S-step of iteration k: every condition's
//!   samples of iteration k labelled with its new controller (k + 1), and publishes the policy
//!   as version k (`policy`, task = iteration = k), its checkpoint written as the one after the
//!   last task (as `smtgps mdgps` writes it).
//!
//! The data and the training are `shared::mdgps`'s ([`s_step_data`]), so the policy equals the
//! single-process loop's bit for bit. Training runs on a thread of its own, so the heartbeat
//! goes on; a repeated go-ahead re-publishes its stored result.

use std::collections::BTreeMap;

use smtgps_process::{Flow, Handler, Heartbeats, Input, ProcessError, Source, StageId, shape_of};
use smtgps_shared::config::Config;
use smtgps_shared::local::controller::LinearGaussianController;
use smtgps_shared::local::trajectory::Trajectory;
use smtgps_shared::method::experiment::make_env;
use smtgps_shared::method::mdgps::s_step_data;
use smtgps_shared::policy::{PolicyLearner, TaskData};
use smtgps_shared::shape::Shape;
use smtgps_wire::policy::policy_parts;
use smtgps_wire::{
    Control, ControllerSlices, FLAG_EVALUATION, Header, Phase, ProcessState, TrajectorySlices,
};

/// Which training a go-ahead asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Training {
    /// The first S-step, on the starting controllers.
    CatchUp,
    /// The S-step of iteration k.
    Iteration(u32),
}

/// What [`MdgpsLearner::poll`] asks the shell to do.
#[derive(Debug)]
pub enum Poll {
    /// Nothing.
    Nothing,
    /// Train `learner` on `data` for `steps` Adam steps, then hand it back to
    /// [`MdgpsLearner::finish`].
    Train(Training, Box<PolicyLearner>, TaskData, usize),
    /// Publish the policy linearised at (task, iteration)'s samples.
    Linearised(StageId, LinearGaussianController),
    /// Publish the policy of iteration k (its payload).
    Policy(u32, Vec<f64>),
    /// A go-ahead could not be served: publish a failure of (task, iteration).
    Failed(StageId, String),
}

/// One condition's samples of its latest iteration (None: not in yet).
type Samples = (u32, Vec<Option<Trajectory>>);

/// The learner's state under MDGPS, free of I/O.
pub struct MdgpsLearner {
    shape: Shape,
    n: usize,
    conditions: u32,
    limits: Vec<f64>,
    steps: usize,
    learner: Option<PolicyLearner>,
    samples: BTreeMap<u32, Samples>,
    controllers: BTreeMap<u32, (StageId, LinearGaussianController)>,
    linearise: Option<StageId>,
    train: Option<Training>,
    caught_up: bool,
    trained: Option<(u32, Vec<f64>)>,
}

impl crate::Inputs for MdgpsLearner {
    /// A local controller: each condition's latest is kept (copied: it is needed after newer
    /// messages arrive).
    fn on_controller(&mut self, id: StageId, c: &ControllerSlices<'_>) {
        self.controllers.insert(id.0, (id, c.to_owned()));
    }

    /// A trajectory: samples 0..N of each condition's latest iteration are kept.
    fn on_trajectory(&mut self, h: &Header, tr: &TrajectorySlices<'_>) {
        if h.flags & FLAG_EVALUATION != 0 || !h.is_ok() || h.sample as usize >= self.n {
            return;
        }
        let n = self.n;
        let entry = self
            .samples
            .entry(h.task)
            .or_insert_with(|| (h.iteration, vec![None; n]));
        if entry.0 > h.iteration {
            return;
        }
        if entry.0 < h.iteration {
            *entry = (h.iteration, vec![None; n]);
        }
        let slot = &mut entry.1[h.sample as usize];
        if slot.is_none() {
            *slot = Some(tr.to_owned());
        }
    }

    /// A control message: a go-ahead.
    fn on_control(&mut self, c: &Control) {
        if c.sets_phase(Phase::LocalOptimisation) {
            self.linearise = Some((c.task, c.iteration));
        } else if c.sets_phase(Phase::CatchUp) {
            self.train = Some(Training::CatchUp);
        } else if c.sets_phase(Phase::PolicyTraining) {
            self.train = Some(Training::Iteration(c.iteration));
        }
    }
}

impl MdgpsLearner {
    /// From the config.
    pub fn new(config: &Config) -> Result<Self, ProcessError> {
        let shape = shape_of(make_env(config)?.as_ref());
        let learner = PolicyLearner::new(shape.dx, shape.du, config.policy().clone())?;
        Ok(MdgpsLearner {
            shape,
            n: config.ilqr().samples,
            conditions: config.run().task_order.len() as u32,
            limits: config.action_limits(),
            steps: config.mdgps_options().policy_steps,
            caught_up: learner.normalization().is_some(),
            learner: Some(learner),
            samples: BTreeMap::new(),
            controllers: BTreeMap::new(),
            linearise: None,
            train: None,
            trained: None,
        })
    }

    /// The run's shape.
    pub fn shape(&self) -> Shape {
        self.shape
    }

    /// The learner, when it is not training.
    pub fn learner(&self) -> Option<&PolicyLearner> {
        self.learner.as_ref()
    }

    /// A resumed run: the learner's state after the S-step of the last iteration done (so no
    /// catch-up is due).
    pub fn resume(&mut self, learner: PolicyLearner) {
        self.learner = Some(learner);
        self.caught_up = true;
    }

    /// Condition `task`'s complete samples of `iteration`, if they are in.
    fn complete(&self, task: u32, iteration: u32) -> Option<Vec<Trajectory>> {
        match self.samples.get(&task) {
            Some((k, v)) if *k == iteration && v.iter().all(Option::is_some) => {
                Some(v.iter().flatten().cloned().collect())
            }
            _ => None,
        }
    }

    /// Every condition's samples of `iteration`, labelled with its controller of
    /// `labels`: the S-step's data, once everything is in.
    fn data(&self, iteration: u32, labels: u32) -> Option<Result<TaskData, String>> {
        let mut samples = Vec::with_capacity(self.conditions as usize);
        let mut controllers = Vec::with_capacity(self.conditions as usize);
        for m in 0..self.conditions {
            samples.push(self.complete(m, iteration)?);
            match self.controllers.get(&m) {
                Some((id, c)) if *id == (m, labels) => controllers.push(c),
                _ => return None,
            }
        }
        let samples: Vec<&[Trajectory]> = samples.iter().map(|s| &s[..]).collect();
        Some(s_step_data(&samples, &controllers, &self.limits).map_err(|e| e.to_string()))
    }

    /// The next thing to do.
    pub fn poll(&mut self) -> Poll {
        if self.learner.is_none() {
            return Poll::Nothing; // training
        }
        if let Some(t) = self.train {
            let (iteration, labels) = match t {
                Training::CatchUp if self.caught_up => {
                    self.train = None;
                    return Poll::Nothing;
                }
                Training::CatchUp => (0, 0),
                Training::Iteration(k) => {
                    if let Some((v, p)) = &self.trained
                        && *v >= k
                    {
                        self.train = None;
                        return Poll::Policy(*v, p.clone());
                    }
                    (k, k + 1)
                }
            };
            match self.data(iteration, labels) {
                Some(Ok(data)) => {
                    self.train = None;
                    let learner = self.learner.take().map(Box::new);
                    if let Some(l) = learner {
                        return Poll::Train(t, l, data, self.steps);
                    }
                }
                Some(Err(e)) => {
                    self.train = None;
                    return Poll::Failed((0, iteration), e);
                }
                None => {}
            }
        }
        if let Some(id) = self.linearise
            && self.caught_up
            && let (Some(samples), Some(learner)) = (self.complete(id.0, id.1), &self.learner)
        {
            self.linearise = None;
            return match learner.policy().linearize_jacobian(&samples) {
                Ok(c) => Poll::Linearised(id, c),
                Err(e) => Poll::Failed(id, e.to_string()),
            };
        }
        Poll::Nothing
    }

    /// Training `t` ended with `learner`: what to publish (nothing after the catch-up).
    pub fn finish(
        &mut self,
        t: Training,
        learner: PolicyLearner,
        result: Result<(), String>,
    ) -> Poll {
        self.learner = Some(learner);
        match (t, result) {
            (_, Err(e)) => {
                let k = match t {
                    Training::CatchUp => 0,
                    Training::Iteration(k) => k,
                };
                Poll::Failed((0, k), e)
            }
            (Training::CatchUp, Ok(())) => {
                self.caught_up = true;
                Poll::Nothing
            }
            (Training::Iteration(k), Ok(())) => {
                self.caught_up = true;
                let payload = self
                    .learner
                    .as_ref()
                    .map(|l| policy_parts(&l.policy()).concat())
                    .unwrap_or_default();
                self.trained = Some((k, payload.clone()));
                Poll::Policy(k, payload)
            }
        }
    }
}

/// What the training thread sends back: the training, the learner, its result and its time.
type Done = (
    Training,
    PolicyLearner,
    Result<(), String>,
    std::time::Duration,
);

/// Where the learner's results go.
struct Outputs {
    shape: Shape,
    policy_len: usize,
    policy: smtgps_wire::SlicePublisher<smtgps_wire::slice::Policy>,
    linearisation: smtgps_wire::SlicePublisher<smtgps_wire::slice::PolicyLinearisation>,
}

impl Outputs {
    /// Publishes a linearisation, a policy, or a failure (on both channels); nothing else.
    fn publish(&self, p: Poll) -> Result<(), ProcessError> {
        let shape = self.shape;
        match p {
            Poll::Linearised((task, iteration), c) => {
                let h = Header::new(shape).with_task(task).with_iteration(iteration);
                self.linearisation.send_controller(h, &c)?;
            }
            Poll::Policy(k, payload) => {
                let h = Header::new(shape).with_task(k).with_iteration(k);
                self.policy.send_vector(h, &payload)?;
            }
            Poll::Failed((task, iteration), e) => {
                eprintln!("{}: task {task}, iteration {iteration}: {e}", crate::WHO);
                let h = Header::new(shape)
                    .with_task(task)
                    .with_iteration(iteration)
                    .with_status(smtgps_wire::Status::Failed);
                self.policy.send_vector(h, &vec![0.0; self.policy_len])?;
                let len = smtgps_wire::controller_len(shape);
                self.linearisation.send_parts(h, &[&vec![0.0; len]])?;
            }
            Poll::Nothing | Poll::Train(..) => {}
        }
        Ok(())
    }
}

/// Serves `core`'s go-aheads until it has nothing to do or starts a training (returned: the
/// channel its thread answers on).
fn serve(
    core: &mut MdgpsLearner,
    out: &Outputs,
    clock: &mut smtgps_process::ComputeClock,
) -> Result<Option<std::sync::mpsc::Receiver<Done>>, ProcessError> {
    loop {
        match core.poll() {
            Poll::Nothing => return Ok(None),
            Poll::Train(t, mut learner, data, steps) => {
                let (tx, rx) = std::sync::mpsc::channel();
                std::thread::spawn(move || {
                    let t0 = std::time::Instant::now();
                    let r = learner
                        .train(&data, steps)
                        .map(|_| ())
                        .map_err(|e| e.to_string());
                    let _ = tx.send((t, *learner, r, t0.elapsed()));
                });
                return Ok(Some(rx));
            }
            p => {
                let t0 = std::time::Instant::now();
                out.publish(p)?;
                clock.total += t0.elapsed();
            }
        }
    }
}

/// A training that ended: its result published, and after the S-step of iteration k the
/// checkpoint written as the one after the last task (as `smtgps mdgps` writes it; a failed
/// write is reported) and as the learner's state after k + 1 iterations in the run directory
/// `dir` (a resumed run continues from it; see `shared::method::mdgps::state`). A failed state
/// write ends the worker, as the ilqr's and the fitter's do: the supervisor restarts the run
/// from the last state written.
fn finished(
    core: &mut MdgpsLearner,
    out: &Outputs,
    done: Done,
    (checkpoint, dir): (Option<&std::path::Path>, Option<&std::path::Path>),
) -> Result<(), ProcessError> {
    use smtgps_shared::durable::write_durably;
    use smtgps_shared::method::mdgps::state::{Keeper, remove_superseded};
    let (t, learner, result, _) = done;
    let p = core.finish(t, learner, result);
    if let (Poll::Policy(k, _), Some(l)) = (&p, core.learner()) {
        // One serialisation for both files.
        let bytes = l.to_bytes();
        if let Some(path) = checkpoint
            && let Err(e) = write_durably(path, &bytes)
        {
            eprintln!("{}: checkpoint {}: {e}", crate::WHO, path.display());
        }
        if let Some(d) = dir {
            let n = *k as usize + 1;
            let path = Keeper::Learner.path(d, n);
            write_durably(&path, &bytes).map_err(|e| {
                ProcessError::Internal(format!(
                    "{}: the state after iteration {n} could not be written ({e}); free the disk, then continue with `smtgps run … --resume`",
                    path.display()
                ))
            })?;
            remove_superseded(Keeper::Learner, d, n);
        }
    }
    out.publish(p)
}

/// The MDGPS loop of the learner process (see the module docs), until a Shutdown control
/// message or Ctrl-C.
pub fn run(args: &smtgps_process::WorkerArgs, config: Config) -> Result<(), ProcessError> {
    use smtgps_process::{Runtime, run_worker, worker_node};
    use smtgps_wire::policy::{policy_layout, policy_len};
    use smtgps_wire::{Role, controller_len, slice};
    let mut core = MdgpsLearner::new(&config)?;
    let shape = core.shape();
    let layout = policy_layout(&config, shape)?;
    if let Some((dir, done)) = args.resumed_iterations()? {
        use smtgps_shared::method::mdgps::state::{Keeper, load_learner};
        let path = Keeper::Learner.path(dir, done);
        let learner = load_learner(&path, &config, layout.sizes())
            .map_err(|e| ProcessError::Usage(e.to_string()))?;
        core.resume(learner);
        eprintln!("{}: resumed after {done} iterations", crate::WHO);
    }
    let epoch = args.epoch;
    let node = worker_node(args, Role::EwcLearner)?;
    let tasks = config.run().task_order.len();
    let mut learner = MdgpsLoop {
        core,
        out: Outputs {
            shape,
            policy_len: policy_len(&layout),
            policy: node.outbox::<slice::Policy>(epoch, policy_len(&layout))?,
            linearisation: node
                .outbox::<slice::PolicyLinearisation>(epoch, controller_len(shape))?,
        },
        job: None,
        clock: smtgps_process::ComputeClock::default(),
        checkpoint: args
            .out
            .as_ref()
            .map(|d| d.join(format!("learner-after-task{tasks}.bin"))),
        dir: args.out.clone(),
    };
    let rt = Runtime::new(
        crate::WHO,
        &node,
        epoch,
        shape,
        std::time::Duration::from_millis(config.pipeline().heartbeat_ms),
    );
    run_worker(rt, &mut learner)?;
    learner
        .clock
        .write_with_steps(args, Role::EwcLearner, smtgps_process::PHASE_RELABEL);
    Ok(())
}

/// How often the loop looks for the training thread's result while it also takes in messages.
const TRAINING_POLL: std::time::Duration = std::time::Duration::from_millis(5);

/// The learner's loop under MDGPS: the training thread's result looked for after each wait,
/// the messages taken in, and the go-aheads served after each pass.
struct MdgpsLoop {
    core: MdgpsLearner,
    out: Outputs,
    /// The training thread's result, while it trains.
    job: Option<std::sync::mpsc::Receiver<Done>>,
    clock: smtgps_process::ComputeClock,
    /// Where the checkpoint after an S-step goes (the one after the last task).
    checkpoint: Option<std::path::PathBuf>,
    /// The run directory, where the learner's state after each iteration goes.
    dir: Option<std::path::PathBuf>,
}

impl Handler for MdgpsLoop {
    fn inputs(&self) -> Vec<Source> {
        vec![Source::Controllers, Source::Trajectories, Source::Control]
    }

    fn wait_at_most(&self) -> Option<std::time::Duration> {
        self.job.as_ref().map(|_| TRAINING_POLL)
    }

    fn on_wake(&mut self, _hb: &mut Heartbeats) -> Result<Flow, ProcessError> {
        use std::sync::mpsc::TryRecvError;
        let Some(rx) = &self.job else {
            return Ok(Flow::Continue);
        };
        match rx.try_recv() {
            Ok(done) => {
                self.job = None;
                self.clock.total += done.3;
                let files = (self.checkpoint.as_deref(), self.dir.as_deref());
                finished(&mut self.core, &self.out, done, files)?;
            }
            Err(TryRecvError::Empty) => {}
            Err(TryRecvError::Disconnected) => {
                return Err(ProcessError::Internal(
                    "the training thread panicked".into(),
                ));
            }
        }
        Ok(Flow::Continue)
    }

    fn on_input(&mut self, _hb: &mut Heartbeats, input: Input) -> Result<Flow, ProcessError> {
        crate::take_input(&mut self.core, input)
    }

    fn on_pass(&mut self, hb: &mut Heartbeats) -> Result<Flow, ProcessError> {
        if self.job.is_none() {
            self.job = serve(&mut self.core, &self.out, &mut self.clock)?;
            if self.job.is_some() {
                hb.send(ProcessState::Busy)?;
            }
        }
        Ok(Flow::Continue)
    }

    fn on_heartbeat(&mut self) -> Result<(), ProcessError> {
        // A sampler that (re)started late gets the latest policy from the history.
        Ok(self.out.policy.refresh()?)
    }

    fn state(&self) -> ProcessState {
        if self.job.is_some() {
            ProcessState::Busy
        } else {
            ProcessState::Idle
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Inputs as _;
    use smtgps_shared::local::rollout::{RolloutId, TaskEnv, sample_rollouts};
    use smtgps_shared::method::experiment::{make_cost, starting_controller};
    use smtgps_wire::{ControlCommand, split_controller, split_trajectory};
    use std::path::Path;

    fn config() -> Config {
        Config::load_with_sets(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/pendulum.toml"),
            &[
                "policy.mode=mdgps",
                "run.task_order=[0, 1]",
                "search.kind=none",
                "mdgps.policy_steps=20",
            ],
        )
        .unwrap()
    }

    fn go(phase: Phase, task: u32, iteration: u32) -> Control {
        Control {
            command: ControlCommand::SetPhase as u32,
            phase: phase as u32,
            task,
            iteration,
            ..Default::default()
        }
    }

    /// Condition m's starting controller and its N samples of iteration `k`.
    fn condition(config: &Config, m: usize, k: u64) -> (LinearGaussianController, Vec<Trajectory>) {
        let mut env = make_env(config).unwrap();
        let cond = config.conditions()[config.run().task_order[m]].clone();
        let seed = config.run().seed;
        let c = starting_controller(config, env.as_mut(), &cond, seed, m as u64).unwrap();
        let cost = make_cost(config, &cond);
        let first = RolloutId {
            run_seed: seed,
            task: m as u64,
            iteration: k,
            sample: 0,
        };
        let smoothing = config.ilqr().noise_smoothing;
        let n = config.ilqr().samples;
        let s = sample_rollouts(
            &mut TaskEnv {
                env: env.as_mut(),
                condition: &cond,
                cost: cost.as_ref(),
            },
            &c,
            smoothing,
            first,
            n,
        );
        (c, s.unwrap())
    }

    fn give(core: &mut MdgpsLearner, id: StageId, c: &LinearGaussianController, s: &[Trajectory]) {
        let shape = core.shape();
        let cp: Vec<f64> = [&c.gain[..], &c.bias, &c.covar, &c.chol_covar, &c.inv_covar].concat();
        core.on_controller(id, &split_controller(&cp, shape).unwrap());
        for (i, tr) in s.iter().enumerate() {
            let p: Vec<f64> = [&tr.xs[..], &tr.us, &tr.costs].concat();
            let h = Header::new(shape)
                .with_task(id.0)
                .with_iteration(id.1)
                .with_sample(i as u32);
            core.on_trajectory(&h, &split_trajectory(&p, shape).unwrap());
        }
    }

    #[test]
    fn catches_up_on_every_condition_linearises_after_it_and_republishes_its_s_step() {
        let config = config();
        let mut core = MdgpsLearner::new(&config).unwrap();
        let (c0, s0) = condition(&config, 0, 0);
        let (c1, s1) = condition(&config, 1, 0);
        give(&mut core, (0, 0), &c0, &s0);
        // The catch-up needs every condition; a linearisation waits for the catch-up.
        core.on_control(&go(Phase::CatchUp, 0, 0));
        core.on_control(&go(Phase::LocalOptimisation, 0, 0));
        assert!(matches!(core.poll(), Poll::Nothing));
        give(&mut core, (1, 0), &c1, &s1);
        let Poll::Train(Training::CatchUp, mut learner, data, steps) = core.poll() else {
            panic!("should catch up");
        };
        // The single-process loop's data: both conditions, labelled with their controllers.
        let want = s_step_data(&[&s0, &s1], &[&c0, &c1], &config.action_limits()).unwrap();
        assert_eq!(data, want);
        assert_eq!(steps, 20);
        assert!(matches!(core.poll(), Poll::Nothing), "training");
        learner.train(&data, steps).unwrap();
        let trained = (*learner).clone();
        assert!(matches!(
            core.finish(Training::CatchUp, *learner, Ok(())),
            Poll::Nothing
        ));
        // Now the linearisation: the trained policy's Jacobian at condition 0's samples.
        let Poll::Linearised(id, lin) = core.poll() else {
            panic!("should linearise");
        };
        assert_eq!(id, (0, 0));
        assert_eq!(lin, trained.policy().linearize_jacobian(&s0).unwrap());
        // The S-step of iteration 0 needs both new controllers (iteration 1).
        core.on_control(&go(Phase::PolicyTraining, 0, 0));
        assert!(matches!(core.poll(), Poll::Nothing));
        let shape = core.shape();
        let cp: Vec<f64> = [
            &lin.gain[..],
            &lin.bias,
            &lin.covar,
            &lin.chol_covar,
            &lin.inv_covar,
        ]
        .concat();
        for m in 0..2 {
            core.on_controller((m, 1), &split_controller(&cp, shape).unwrap());
        }
        let Poll::Train(Training::Iteration(0), learner, data, _) = core.poll() else {
            panic!("should train the S-step");
        };
        let want = s_step_data(&[&s0, &s1], &[&lin, &lin], &config.action_limits()).unwrap();
        assert_eq!(data, want);
        let Poll::Policy(0, payload) = core.finish(Training::Iteration(0), *learner, Ok(())) else {
            panic!("should publish version 0");
        };
        // A repeated go-ahead re-publishes it; the catch-up is not taken twice.
        core.on_control(&go(Phase::PolicyTraining, 0, 0));
        assert!(matches!(core.poll(), Poll::Policy(0, p) if p == payload));
        core.on_control(&go(Phase::CatchUp, 0, 0));
        assert!(matches!(core.poll(), Poll::Nothing));
    }
}
