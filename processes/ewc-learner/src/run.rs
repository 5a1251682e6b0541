//! The learner's loop: its channels, the training thread, the policy and Fisher it publishes,
//! its checkpoints and its resume.

use std::sync::mpsc::{self, TryRecvError};
use std::time::Duration;

use smtgps_process::{
    Flow, Handler, Heartbeats, Input, ProcessError, Runtime, Source, StageId, WorkerArgs,
    load_config, run_worker, worker_node,
};
use smtgps_shared::policy::{PolicyError, PolicyLearner, TaskReport};
use smtgps_shared::shape::Shape;
use smtgps_wire::policy::policy_len;
use smtgps_wire::{Header, Phase, ProcessState, Role, SlicePublisher, Status, slice};

use crate::{Learner, Poll, WHO, train_task};

/// Where a trained policy and its Fisher information go.
struct Outputs {
    shape: Shape,
    policy_len: usize,
    policy: SlicePublisher<slice::Policy>,
    fisher: SlicePublisher<slice::Fisher>,
}

impl Outputs {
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
                smtgps_process::say(&match t.training {
                    Some((points, loss)) => format!(
                        "{WHO}: task {} trained on {points} points (iteration {}), loss {loss:.4}",
                        t.id.0 + 1,
                        t.id.1,
                    ),
                    None => format!("{WHO}: task {} restored from its checkpoint", t.id.0 + 1),
                });
            }
            Poll::Failed((task, iteration), e) => {
                eprintln!("{WHO}: task {}: training failed: {e}", task + 1);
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

/// How often the loop looks for the training thread's result while it also takes in messages.
const TRAINING_POLL: Duration = Duration::from_millis(5);

/// The training thread's result, if it is there.
fn finished(rx: &Job) -> Result<Option<JobResult>, ProcessError> {
    match rx.try_recv() {
        Ok(r) => Ok(Some(r)),
        Err(TryRecvError::Empty) => Ok(None),
        Err(TryRecvError::Disconnected) => Err(ProcessError::Internal(
            "the training thread panicked".into(),
        )),
    }
}

/// Saves the checkpoint after `task` into the run directory; Err names the file, why it could
/// not be written and the fix.
fn checkpoint(core: &Learner, args: &WorkerArgs, task: u32) -> Result<(), String> {
    let Some(dir) = &args.out else {
        return Ok(());
    };
    let path = dir.join(format!("learner-after-task{}.bin", task + 1));
    core.save(&path).map_err(|e| match e {
        // The I/O error names the file and, for a full or read-only disk, what to do.
        ProcessError::Io { .. } => format!("the checkpoint could not be written: {e}"),
        e => format!(
            "the checkpoint {} could not be written ({e}); nothing half-written is kept: \
             continue with `smtgps run … --resume` once the cause is fixed",
            path.display()
        ),
    })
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

/// The learner's loop (Algorithm 2): the training thread's result looked for after each wait,
/// the messages taken in, and a training started (or its result published) after each pass.
struct LearnerLoop<'a> {
    args: &'a WorkerArgs,
    config: smtgps_shared::config::Config,
    core: Learner,
    /// The policy sizes, for a resumed checkpoint.
    sizes: Vec<usize>,
    outputs: Outputs,
    /// The training thread's result, while it trains.
    job: Option<Job>,
    clock: smtgps_process::ComputeClock,
}

impl Handler for LearnerLoop<'_> {
    fn inputs(&self) -> Vec<Source> {
        vec![Source::Controllers, Source::Trajectories, Source::Control]
    }

    fn on_start(&mut self, _hb: &mut Heartbeats) -> Result<(), ProcessError> {
        if let Some(p) = resumed(&mut self.core, self.args, &self.sizes)? {
            self.outputs.publish(p)?;
        }
        Ok(())
    }

    fn wait_at_most(&self) -> Option<Duration> {
        // While training, the next task's trajectories keep coming (its D_m may come whole
        // before the training ends): wake on them as when idle, and look for the training's
        // result every few milliseconds.
        self.job.as_ref().map(|_| TRAINING_POLL)
    }

    fn on_wake(&mut self, hb: &mut Heartbeats) -> Result<Flow, ProcessError> {
        let Some(rx) = &self.job else {
            return Ok(Flow::Continue);
        };
        if let Some((id, learner, points, result, took)) = finished(rx)? {
            self.job = None;
            hb.set_stage(None);
            self.clock.total += took;
            // The checkpoint is on disk before the policy goes out, so the task's results
            // row (written once the policy is in) never comes without it; a checkpoint
            // that cannot be written fails the stage, which stops the run.
            let p = match self.core.finish(id, learner, points, result) {
                Poll::Publish(t) => match checkpoint(&self.core, self.args, id.0) {
                    Ok(()) => Poll::Publish(t),
                    Err(why) => self.core.fail_after_training(id, why),
                },
                other => other,
            };
            self.outputs.publish(p)?;
        }
        Ok(Flow::Continue)
    }

    fn on_input(&mut self, _hb: &mut Heartbeats, input: Input) -> Result<Flow, ProcessError> {
        crate::take_input(&mut self.core, input)
    }

    fn on_pass(&mut self, hb: &mut Heartbeats) -> Result<Flow, ProcessError> {
        match self.core.poll() {
            Poll::Train(id, mut learner, data, controller) => {
                let points = data.len();
                // Every heartbeat while training names the stage: the supervisor reads it as
                // "all of D_m is here" and lets the next task begin.
                hb.set_stage(Some((Phase::PolicyTraining, id.0, id.1)));
                hb.send(ProcessState::Busy)?;
                if id.0 as usize >= self.config.run().task_order.len() {
                    // A task added while the job runs (`smtgps task add`): its condition is in
                    // the run's config file now.
                    self.config = load_config(&self.args.config)?;
                }
                let (tx, rx) = mpsc::channel();
                let config = self.config.clone();
                let ledger = self.args.clone();
                std::thread::spawn(move || {
                    let t0 = std::time::Instant::now();
                    // Only this thread steps environments in this process meanwhile.
                    let before = smtgps_sim::counter::steps_taken();
                    let r = train_task(&config, &mut learner, &data, &controller, id.0);
                    let steps = smtgps_sim::counter::steps_taken() - before;
                    smtgps_process::append_task_steps(
                        &ledger,
                        Role::EwcLearner,
                        id,
                        smtgps_process::PHASE_RELABEL,
                        steps,
                    );
                    let _ = tx.send((id, *learner, points, r, t0.elapsed()));
                });
                self.job = Some(rx);
            }
            p => self.outputs.publish(p)?,
        }
        Ok(Flow::Continue)
    }

    fn on_heartbeat(&mut self) -> Result<(), ProcessError> {
        // A sampler that (re)started late gets the latest policy from the history.
        Ok(self.outputs.policy.refresh()?)
    }

    fn state(&self) -> ProcessState {
        if self.job.is_some() {
            ProcessState::Busy
        } else {
            ProcessState::Idle
        }
    }
}

/// Runs the learner until a Shutdown control message or Ctrl-C (under
/// `[policy] mode = "mdgps"`, Algorithm 1's S-steps: [`crate::mdgps`]).
pub fn run(args: &WorkerArgs) -> Result<(), ProcessError> {
    let config = load_config(&args.config)?;
    if smtgps_shared::method::choice::serving(&config).all_at_once {
        return crate::mdgps::run(args, config);
    }
    let core = Learner::new(&config)?;
    let shape = core.shape();
    let layout = smtgps_wire::policy::policy_layout(&config, shape)?;
    let epoch = args.epoch;
    let node = worker_node(args, Role::EwcLearner)?;
    let heartbeat = Duration::from_millis(config.pipeline().heartbeat_ms);
    let mut learner = LearnerLoop {
        args,
        core,
        sizes: layout.sizes().to_vec(),
        outputs: Outputs {
            shape,
            policy_len: policy_len(&layout),
            policy: node.outbox::<slice::Policy>(epoch, policy_len(&layout))?,
            fisher: node.outbox::<slice::Fisher>(epoch, layout.n_params())?,
        },
        config,
        job: None,
        clock: smtgps_process::ComputeClock::default(),
    };
    let rt = Runtime::new(WHO, &node, epoch, shape, heartbeat);
    run_worker(rt, &mut learner)?;
    learner
        .clock
        .write_with_steps(args, Role::EwcLearner, smtgps_process::PHASE_RELABEL);
    Ok(())
}
