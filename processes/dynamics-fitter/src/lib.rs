//! The dynamics-fitter process: collects each iteration's N training trajectories (ordered by
//! sample index, duplicates ignored) and, when the supervisor says the iteration did not
//! succeed (control `SetPhase(LocalOptimisation, task, iteration)`), fits linear-Gaussian
//! dynamics with the task's GMM prior and publishes them on `dynamics`.
//!
//! Each task has its own prior, seeded by `DynamicsConfig::prior_for_task` as in `solve_condition`; each
//! (task, iteration) is fitted once (a repeated go-ahead re-publishes the stored fit, so the
//! prior sees exactly the single-process sequence of fits). Under Algorithm 2 the tasks come
//! one after another and an earlier task's messages are stale; under MDGPS
//! (`[policy] mode = "mdgps"`) every condition is a task of its own, all at once, each with its
//! prior, its latest iteration's samples and its last fit.

use std::time::Duration;

use smtgps_process::batch::Offer;
use smtgps_process::{
    Flow, Handler, Heartbeats, Input, IterationBatch, ProcessError, Runtime, Source, StageId,
    WorkerArgs, load_config, run_worker, shape_of, worker_node,
};
use smtgps_shared::config::Config;
use smtgps_shared::method::experiment::make_env;
use smtgps_shared::method::mdgps::state::{
    Keeper, StateHeader, load_states, remove_superseded, save_states,
};
use smtgps_shared::model::dynamics::{FitOptions, GmmPrior, LinearGaussianDynamics, fit_dynamics};
use smtgps_shared::shape::Shape;
use smtgps_wire::{
    Control, FLAG_EVALUATION, Header, Phase, ProcessState, Role, Status, TrajectorySlices,
    dynamics_len, slice,
};

/// The name this worker logs under.
const WHO: &str = "smtgps-dynamics-fitter";

/// One task's prior, the samples of its latest iteration and its last fit.
struct TaskFit {
    prior: GmmPrior,
    batch: Option<IterationBatch>,
    last: Option<(StageId, Result<LinearGaussianDynamics, String>)>,
}

/// The fitter's state, free of I/O.
pub struct Fitter {
    config: Config,
    shape: Shape,
    n: usize,
    fit_options: FitOptions,
    /// Every condition at once (MDGPS), else one task after another.
    all_at_once: bool,
    tasks: std::collections::BTreeMap<u32, TaskFit>,
    go: Option<StageId>,
}

/// What the fitter has to publish.
#[derive(Debug)]
pub enum Output<'a> {
    /// Dynamics of (task, iteration).
    Dynamics(StageId, &'a LinearGaussianDynamics),
    /// The fit of (task, iteration) failed.
    Failed(StageId, &'a str),
}

impl Fitter {
    /// From the config and the run's shape.
    pub fn new(config: Config, shape: Shape) -> Self {
        Fitter {
            n: config.ilqr().samples,
            fit_options: config.dynamics().fit_options(),
            all_at_once: smtgps_shared::method::choice::serving(&config).all_at_once,
            config,
            shape,
            tasks: std::collections::BTreeMap::new(),
            go: None,
        }
    }

    /// Whether messages of `task` are taken: a new task gets its prior (under Algorithm 2 it
    /// replaces the earlier ones, whose messages are stale from then on).
    fn ensure_task(&mut self, task: u32) -> bool {
        if self.tasks.contains_key(&task) {
            return true;
        }
        if !self.all_at_once {
            if self.tasks.keys().any(|&t| t > task) {
                return false;
            }
            self.tasks.clear();
            self.go = None;
        }
        let prior = self.config.dynamics();
        let fit = TaskFit {
            prior: prior.prior_for_task(self.config.run().seed, u64::from(task)),
            batch: None,
            last: None,
        };
        self.tasks.insert(task, fit);
        true
    }

    /// The header of this run's state file after `done` iterations.
    fn header(&self, done: usize) -> StateHeader {
        StateHeader::of(Keeper::Fitter, done, self.shape, &self.config)
    }

    /// All at once (MDGPS): the iterations every condition of the run has been fitted for.
    pub fn iterations_done(&self) -> Option<usize> {
        if !self.all_at_once || self.tasks.len() != self.config.run().task_order.len() {
            return None;
        }
        let fitted = |t: &TaskFit| match &t.last {
            Some(((_, k), Ok(_))) => Some(*k as usize + 1),
            _ => None,
        };
        let first = fitted(self.tasks.values().next()?)?;
        self.tasks
            .values()
            .all(|t| fitted(t) == Some(first))
            .then_some(first)
    }

    /// Writes every condition's prior after `done` iterations into the run directory `dir`
    /// (`fitter-after-iterationN.bin`, durably) and removes the one it supersedes.
    pub fn save(&self, dir: &std::path::Path, done: usize) -> Result<(), ProcessError> {
        let priors: Vec<(u32, &GmmPrior)> =
            self.tasks.iter().map(|(t, f)| (*t, &f.prior)).collect();
        let path = Keeper::Fitter.path(dir, done);
        save_states(&path, self.header(done), &priors, GmmPrior::encode).map_err(|e| {
            ProcessError::Internal(format!(
                "the priors after iteration {done} could not be written ({e}); free the disk, then continue with `smtgps run … --resume`"
            ))
        })?;
        remove_superseded(Keeper::Fitter, dir, done);
        Ok(())
    }

    /// A resumed run of an all-at-once method: every condition's prior after `done` iterations,
    /// read from the run directory `dir`.
    pub fn resume(&mut self, dir: &std::path::Path, done: usize) -> Result<(), ProcessError> {
        let path = Keeper::Fitter.path(dir, done);
        let (options, shape) = (self.config.dynamics().prior_options(), self.shape);
        let priors = load_states(&path, self.header(done), |r| {
            GmmPrior::decode(r, options, shape)
        })
        .map_err(|e| ProcessError::Usage(e.to_string()))?;
        // The file holds tasks 0..units, each once (`load_states` checks it).
        for (task, prior) in priors {
            let fit = TaskFit {
                prior,
                batch: None,
                last: None,
            };
            self.tasks.insert(task, fit);
        }
        Ok(())
    }

    /// A task assignment.
    pub fn on_task(&mut self, task: u32) {
        self.ensure_task(task);
    }

    /// A trajectory (training samples 0..N of each task's latest iteration are kept).
    pub fn on_trajectory(&mut self, h: &Header, tr: &TrajectorySlices<'_>) -> Offer {
        if h.flags & FLAG_EVALUATION != 0 || !h.is_ok() {
            return Offer::Outside;
        }
        if !self.ensure_task(h.task) {
            return Offer::Outside;
        }
        let (shape, n) = (self.shape, self.n);
        let Some(task) = self.tasks.get_mut(&h.task) else {
            return Offer::Outside;
        };
        let id = (h.task, h.iteration);
        match &task.batch {
            Some(b) if b.id > id => return Offer::Outside,
            Some(b) if b.id == id => {}
            _ => task.batch = Some(IterationBatch::new(id, shape, n)),
        }
        task.batch
            .as_mut()
            .map_or(Offer::Outside, |b| b.offer(id, h.sample, tr))
    }

    /// A control message: a go-ahead to fit (task, iteration).
    pub fn on_control(&mut self, c: &Control) {
        if c.sets_phase(Phase::LocalOptimisation) && self.ensure_task(c.task) {
            self.go = Some((c.task, c.iteration));
        }
    }

    /// Whether [`poll`](Self::poll) would fit now (not re-publish): a long call ahead.
    pub fn will_fit(&self) -> bool {
        self.go.is_some_and(|go| {
            self.tasks.get(&go.0).is_some_and(|t| {
                t.last.as_ref().is_none_or(|(id, _)| *id != go)
                    && t.batch
                        .as_ref()
                        .is_some_and(|b| b.id == go && b.is_complete())
            })
        })
    }

    /// Fits if the go-ahead's batch is complete (or returns the stored fit for a repeated
    /// go-ahead); None while there is nothing to publish.
    pub fn poll(&mut self) -> Option<Output<'_>> {
        let go = self.go?;
        let (shape, n) = (self.shape, self.n);
        let task = self.tasks.get_mut(&go.0)?;
        if task.last.as_ref().is_none_or(|(id, _)| *id != go) {
            let batch = task
                .batch
                .as_ref()
                .filter(|b| b.id == go && b.is_complete())?;
            let fit = fit_dynamics(
                &batch.xs,
                &batch.us,
                shape,
                n,
                &mut task.prior,
                &self.fit_options,
            )
            .map_err(|e| e.to_string());
            task.last = Some((go, fit));
        }
        self.go = None;
        match &task.last {
            Some((id, Ok(d))) => Some(Output::Dynamics(*id, d)),
            Some((id, Err(e))) => Some(Output::Failed(*id, e)),
            None => None,
        }
    }
}

/// The fitter's loop: what it does with each message, and the fit after each pass.
struct FitterLoop {
    fitter: Fitter,
    shape: Shape,
    out: smtgps_wire::SlicePublisher<slice::Dynamics>,
    clock: smtgps_process::ComputeClock,
    /// The run directory, where the priors after each iteration go (all at once).
    dir: Option<std::path::PathBuf>,
    /// The iterations done when the priors were last written (or resumed from).
    saved: usize,
}

impl Handler for FitterLoop {
    fn inputs(&self) -> Vec<Source> {
        // The go-ahead after the samples: a fit starts on what has arrived.
        vec![Source::Tasks, Source::Trajectories, Source::Control]
    }

    fn on_input(&mut self, _hb: &mut Heartbeats, input: Input) -> Result<Flow, ProcessError> {
        match input {
            Input::Task(t) => self.fitter.on_task(t.task),
            Input::Trajectory(m) => {
                self.fitter.on_trajectory(m.header(), &m.trajectory()?);
            }
            Input::Control(c) => self.fitter.on_control(&c),
            _ => {}
        }
        Ok(Flow::Continue)
    }

    fn on_pass(&mut self, hb: &mut Heartbeats) -> Result<Flow, ProcessError> {
        let shape = self.shape;
        let fitting = self.fitter.will_fit();
        if fitting {
            hb.send(ProcessState::Busy)?;
        }
        let t = std::time::Instant::now();
        let polled = self.fitter.poll();
        if fitting {
            self.clock.total += t.elapsed();
        }
        match polled {
            Some(Output::Dynamics((task, iteration), d)) => {
                let h = Header::new(shape).with_task(task).with_iteration(iteration);
                self.out.send_dynamics(h, d)?;
            }
            Some(Output::Failed((task, iteration), e)) => {
                eprintln!("{WHO}: task {task}, iteration {iteration}: {e}");
                let h = Header::new(shape)
                    .with_task(task)
                    .with_iteration(iteration)
                    .with_status(Status::Failed);
                self.out.send_parts(h, &[&vec![0.0; dynamics_len(shape)]])?;
            }
            None => {}
        }
        if fitting
            && let (Some(dir), Some(done)) = (&self.dir, self.fitter.iterations_done())
            && done > self.saved
        {
            // The priors after the iteration's last fit. A failed write ends the worker (the
            // supervisor restarts from the last state written): going on without it could leave
            // no whole iteration to resume from.
            self.fitter.save(dir, done)?;
            self.saved = done;
        }
        Ok(Flow::Continue)
    }
}

/// Runs the fitter until a Shutdown control message or Ctrl-C.
pub fn run(args: &WorkerArgs) -> Result<(), ProcessError> {
    let config = load_config(&args.config)?;
    let shape = shape_of(make_env(&config)?.as_ref());
    let epoch = args.epoch;
    let node = worker_node(args, Role::DynamicsFitter)?;
    let heartbeat = Duration::from_millis(config.pipeline().heartbeat_ms);
    let mut fitter = FitterLoop {
        out: node.outbox::<slice::Dynamics>(epoch, dynamics_len(shape))?,
        fitter: Fitter::new(config, shape),
        shape,
        clock: smtgps_process::ComputeClock::default(),
        dir: args.out.clone(),
        saved: 0,
    };
    if let Some((dir, done)) = args.resumed_iterations()? {
        fitter.fitter.resume(dir, done)?;
        fitter.saved = done;
        eprintln!("{WHO}: resumed after {done} iterations");
    }
    let rt = Runtime::new(WHO, &node, epoch, shape, heartbeat);
    run_worker(rt, &mut fitter)?;
    fitter.clock.write(args, Role::DynamicsFitter);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use smtgps_process::rollout::rollout_noise;
    use smtgps_shared::local::rollout::{RolloutId, TaskEnv, sample_rollout};
    use smtgps_shared::method::experiment::{initial_controller, make_cost};
    use smtgps_wire::{SCHEMA_VERSION, split_trajectory};
    use std::path::Path;

    #[test]
    fn fits_once_per_go_ahead_in_sample_order_like_the_single_process_loop() {
        let config =
            Config::load(Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/pendulum.toml"))
                .unwrap();
        let shape = shape_of(make_env(&config).unwrap().as_ref());
        let n = config.ilqr().samples;
        let samples = rollouts(&config, 0, 0);
        let mut noise = Vec::new();
        rollout_noise(shape, 2.0, 1, 0, 0, 0, &mut noise);
        // The reference: the fit solve_condition makes.
        let mut xs = Vec::new();
        let mut us = Vec::new();
        for s in &samples {
            xs.extend_from_slice(&s.xs);
            us.extend_from_slice(&s.us);
        }
        let mut prior = GmmPrior::new(config.dynamics().prior_options(), config.run().seed);
        let want = fit_dynamics(
            &xs,
            &us,
            shape,
            n,
            &mut prior,
            &config.dynamics().fit_options(),
        )
        .unwrap();
        let mut f = Fitter::new(config.clone(), shape);
        f.on_task(0);
        let header = |s: usize| Header {
            schema_version: SCHEMA_VERSION,
            ..Header::new(shape)
                .with_task(0)
                .with_iteration(0)
                .with_sample(s as u32)
        };
        // Reverse order, with a duplicate; no go-ahead yet: nothing.
        for s in (0..n).rev().chain([1]) {
            let payload: Vec<f64> =
                [&samples[s].xs[..], &samples[s].us, &samples[s].costs].concat();
            let tr = split_trajectory(&payload, shape).unwrap();
            f.on_trajectory(&header(s), &tr);
        }
        assert!(f.poll().is_none());
        let go = Control {
            command: smtgps_wire::ControlCommand::SetPhase as u32,
            phase: Phase::LocalOptimisation as u32,
            task: 0,
            iteration: 0,
            ..Default::default()
        };
        f.on_control(&go);
        match f.poll() {
            Some(Output::Dynamics(id, d)) => {
                assert_eq!(id, (0, 0));
                assert_eq!(d, &want);
            }
            other => panic!("{other:?}"),
        }
        assert!(f.poll().is_none());
        // A repeated go-ahead re-publishes the same fit (the prior is not fed twice).
        f.on_control(&go);
        assert!(matches!(f.poll(), Some(Output::Dynamics((0, 0), d)) if d == &want));
    }

    /// N rollouts of condition `c`'s initial controller as task `task`, iteration 0.
    fn rollouts(
        config: &Config,
        c: usize,
        task: u64,
    ) -> Vec<smtgps_shared::local::trajectory::Trajectory> {
        let mut env = make_env(config).unwrap();
        let cond = config.conditions()[c].clone();
        let cost = make_cost(config, &cond);
        let ctrl = initial_controller(config, env.as_mut(), &cond).unwrap();
        let mut noise = Vec::new();
        (0..config.ilqr().samples as u64)
            .map(|sample| {
                let id = RolloutId {
                    run_seed: config.run().seed,
                    task,
                    iteration: 0,
                    sample,
                };
                sample_rollout(
                    &mut TaskEnv {
                        env: env.as_mut(),
                        condition: &cond,
                        cost: cost.as_ref(),
                    },
                    &ctrl,
                    2.0,
                    id,
                    &mut noise,
                )
                .unwrap()
            })
            .collect()
    }

    #[test]
    fn under_mdgps_every_condition_keeps_its_prior_samples_and_fit() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/pendulum.toml");
        let shape = shape_of(make_env(&Config::load(&path).unwrap()).unwrap().as_ref());
        let offer = |f: &mut Fitter,
                     task: u32,
                     samples: &[smtgps_shared::local::trajectory::Trajectory]| {
            for (i, tr) in samples.iter().enumerate() {
                let p: Vec<f64> = [&tr.xs[..], &tr.us, &tr.costs].concat();
                let h = Header {
                    schema_version: SCHEMA_VERSION,
                    ..Header::new(shape).with_task(task).with_sample(i as u32)
                };
                f.on_trajectory(&h, &split_trajectory(&p, shape).unwrap());
            }
        };
        let go = |task: u32| Control {
            command: smtgps_wire::ControlCommand::SetPhase as u32,
            phase: Phase::LocalOptimisation as u32,
            task,
            ..Default::default()
        };
        for mdgps in [false, true] {
            let mode = if mdgps {
                "policy.mode=mdgps"
            } else {
                "policy.mode=smtgps"
            };
            let config = Config::load_with_sets(&path, &[mode]).unwrap();
            let (s0, s1) = (rollouts(&config, 0, 0), rollouts(&config, 1, 1));
            let mut f = Fitter::new(config.clone(), shape);
            // Both conditions' samples in, task 1's first; then the go-ahead of task 0.
            offer(&mut f, 1, &s1);
            offer(&mut f, 0, &s0);
            f.on_control(&go(0));
            let got = f.poll().map(|o| match o {
                Output::Dynamics(id, d) => (id, d.clone()),
                Output::Failed(_, e) => panic!("{e}"),
            });
            if !mdgps {
                // Algorithm 2: task 0 came after task 1, so its messages are stale.
                assert!(got.is_none());
                continue;
            }
            for (task, samples, fitted) in [(0u32, &s0, got), (1, &s1, None)] {
                let fitted = fitted.or_else(|| {
                    f.on_control(&go(task));
                    f.poll().map(|o| match o {
                        Output::Dynamics(id, d) => (id, d.clone()),
                        Output::Failed(_, e) => panic!("{e}"),
                    })
                });
                let xs: Vec<f64> = samples.iter().flat_map(|t| t.xs.clone()).collect();
                let us: Vec<f64> = samples.iter().flat_map(|t| t.us.clone()).collect();
                let mut prior = config
                    .dynamics()
                    .prior_for_task(config.run().seed, u64::from(task));
                let fit = config.dynamics().fit_options();
                let want = fit_dynamics(&xs, &us, shape, samples.len(), &mut prior, &fit).unwrap();
                assert_eq!(fitted, Some(((task, 0), want)), "task {task}");
            }
        }
    }
}
