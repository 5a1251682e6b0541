//! The ilqr process under MDGPS (`[policy] mode = "mdgps"`, Algorithm 1): every condition is a
//! task of its own, all at once, each with one [`ConditionState`] (`shared::mdgps`, the state
//! the single-process loop holds too). A task assignment publishes that condition's current
//! controller (its starting one the first time), so that the samplers hold it while it is
//! sampled. When both the dynamics and the policy's linearisation of (task, iteration) are in,
//! and the iteration's N samples, the optimiser takes the condition's step adjustment and C-step
//! (by `[ilqr] step_rule`; the best-η rule rates its candidates by rollouts in this process's
//! own environment) and publishes the controller of (task, iteration + 1); a repeated request
//! re-publishes it.

use std::collections::BTreeMap;

use smtgps_process::batch::Offer;
use smtgps_process::{
    Flow, Handler, Heartbeats, Input, IterationBatch, ProcessError, Source, StageId, shape_of,
};
use smtgps_shared::config::Config;
use smtgps_shared::cost::Cost;
use smtgps_shared::cost::expansion::CostExpansion;
use smtgps_shared::local::controller::LinearGaussianController;
use smtgps_shared::local::rollout::{RolloutId, TaskEnv};
use smtgps_shared::method::experiment::{make_cost, make_env, starting_controller_beside};
use smtgps_shared::method::mdgps::state::{Keeper, StateHeader, load_states, save_states};
use smtgps_shared::method::mdgps::{ConditionState, MdgpsOptions, OnSystem};
use smtgps_shared::shape::Shape;
use smtgps_sim::env::Environment;
use smtgps_wire::{
    ControllerSlices, DynamicsSlices, FLAG_EVALUATION, Header, ProcessState, Received,
    SlicePublisher, TrajectorySlices, slice,
};

use crate::Step;

/// One condition: its cost, its state, the iteration its controller is of, and the samples of
/// that iteration.
struct Condition {
    /// Its initial state (the best-η C-step rates candidates from it).
    condition: Vec<f64>,
    cost: Box<dyn Cost>,
    state: ConditionState,
    iteration: u32,
    batch: Option<IterationBatch>,
}

/// The optimiser of every condition, free of I/O.
pub struct MdgpsOptimiser {
    config: Config,
    env: Box<dyn Environment>,
    shape: Shape,
    n: usize,
    options: MdgpsOptions,
    conditions: BTreeMap<u32, Condition>,
}

impl MdgpsOptimiser {
    /// From the config.
    pub fn new(config: Config) -> Result<Self, ProcessError> {
        let env = make_env(&config)?;
        let shape = shape_of(env.as_ref());
        Ok(MdgpsOptimiser {
            n: config.ilqr().samples,
            options: config.mdgps_options(),
            shape,
            env,
            config,
            conditions: BTreeMap::new(),
        })
    }

    /// The run's (T, dX, dU).
    pub fn shape(&self) -> Shape {
        self.shape
    }

    /// The header of this run's state file after `done` iterations.
    fn header(&self, done: usize) -> StateHeader {
        StateHeader::of(Keeper::Optimiser, done, self.shape, &self.config)
    }

    /// The iterations every condition of the run has finished (its C-step taken), once each has
    /// a state.
    pub fn iterations_done(&self) -> Option<usize> {
        let all = self.config.run().task_order.len();
        let first = self.conditions.values().next()?.iteration;
        (self.conditions.len() == all && self.conditions.values().all(|c| c.iteration == first))
            .then_some(first as usize)
    }

    /// Writes every condition's state after `done` iterations into the run directory `dir`
    /// (`ilqr-after-iterationN.bin`, durably) and removes the one it supersedes.
    pub fn save(&self, dir: &std::path::Path, done: usize) -> Result<(), ProcessError> {
        let states: Vec<(u32, &ConditionState)> = self
            .conditions
            .iter()
            .map(|(t, c)| (*t, &c.state))
            .collect();
        let path = Keeper::Optimiser.path(dir, done);
        save_states(&path, self.header(done), &states, ConditionState::encode).map_err(|e| {
            ProcessError::Internal(format!(
                "the state after iteration {done} could not be written ({e}); free the disk, then continue with `smtgps run … --resume`"
            ))
        })?;
        smtgps_shared::method::mdgps::state::remove_superseded(Keeper::Optimiser, dir, done);
        Ok(())
    }

    /// A resumed run: every condition's state after `done` iterations, read from the run
    /// directory `dir`; each condition's next controller is then of iteration `done`.
    pub fn resume(&mut self, dir: &std::path::Path, done: usize) -> Result<(), ProcessError> {
        let path = Keeper::Optimiser.path(dir, done);
        let shape = self.shape;
        let states = load_states(&path, self.header(done), |r| {
            ConditionState::decode(r, shape)
        })
        .map_err(|e| ProcessError::Usage(e.to_string()))?;
        // The file holds tasks 0..units, each once (`load_states` checks it).
        let (order, conditions) = (&self.config.run().task_order, self.config.conditions());
        for (task, state) in states {
            let Some(cond) = order.get(task as usize).and_then(|&c| conditions.get(c)) else {
                return Err(ProcessError::Usage(format!(
                    "{}: task {task} names no condition of this config; resume with the config the run wrote",
                    path.display()
                )));
            };
            self.conditions.insert(
                task,
                Condition {
                    condition: cond.clone(),
                    cost: make_cost(&self.config, cond),
                    state,
                    iteration: done as u32,
                    batch: None,
                },
            );
        }
        Ok(())
    }

    /// A task assignment: task `task` (condition `condition`) is sampled next. Returns its
    /// current controller to publish, made from the `[controller]` (or `[search]`) start the
    /// first time, as the single-process loop makes it.
    /// `wait` is called about every heartbeat period while a search runs.
    pub fn on_task(
        &mut self,
        task: u32,
        condition: usize,
        wait: &mut dyn FnMut(),
    ) -> Result<Step<'_>, ProcessError> {
        if !self.conditions.contains_key(&task) {
            let conditions = self.config.conditions();
            let Some(cond) = conditions.get(condition) else {
                return Err(ProcessError::BadRequest(format!(
                    "task {task} names condition {condition}; the config has {}",
                    conditions.len()
                )));
            };
            let seed = self.config.run().seed;
            let period = std::time::Duration::from_millis(self.config.pipeline().heartbeat_ms);
            let start = starting_controller_beside(
                &self.config,
                self.env.as_mut(),
                cond,
                seed,
                u64::from(task),
                period,
                wait,
            )?;
            let initial_eta = self.config.ilqr().initial_eta;
            self.conditions.insert(
                task,
                Condition {
                    condition: cond.clone(),
                    cost: make_cost(&self.config, cond),
                    state: ConditionState::new(start, initial_eta),
                    iteration: 0,
                    batch: None,
                },
            );
        }
        Ok(match self.conditions.get(&task) {
            Some(c) => Step::Controller((task, c.iteration), c.state.controller()),
            None => Step::NotReady,
        })
    }

    /// A trajectory: samples 0..N of the iteration of a condition's current controller are
    /// kept.
    pub fn on_trajectory(&mut self, h: &Header, tr: &TrajectorySlices<'_>) -> Offer {
        if h.flags & FLAG_EVALUATION != 0 || !h.is_ok() {
            return Offer::Outside;
        }
        let (shape, n) = (self.shape, self.n);
        let Some(c) = self.conditions.get_mut(&h.task) else {
            return Offer::Outside;
        };
        let id = (h.task, h.iteration);
        if h.iteration != c.iteration {
            return Offer::Outside;
        }
        if c.batch.as_ref().is_none_or(|b| b.id != id) {
            c.batch = Some(IterationBatch::new(id, shape, n));
        }
        c.batch
            .as_mut()
            .map_or(Offer::Outside, |b| b.offer(id, h.sample, tr))
    }

    /// Whether the step of `id` can be taken now (its samples are in) or was taken already.
    pub fn ready_for(&self, id: StageId) -> bool {
        self.conditions.get(&id.0).is_some_and(|c| {
            c.iteration == id.1 + 1
                || (c.iteration == id.1
                    && c.batch
                        .as_ref()
                        .is_some_and(|b| b.id == id && b.is_complete()))
        })
    }

    /// The dynamics and the policy's linearisation of `id` (views over the received messages):
    /// the condition's step adjustment and C-step (a repeated one re-publishes its result).
    pub fn on_step(
        &mut self,
        id: StageId,
        dynamics: &DynamicsSlices<'_>,
        reference: ControllerSlices<'_>,
    ) -> Step<'_> {
        if !self.ready_for(id) {
            return Step::NotReady;
        }
        let options = self.options;
        let (shape, run_seed) = (self.shape, self.config.run().seed);
        let ilqr = self.config.ilqr();
        let Some(c) = self.conditions.get_mut(&id.0) else {
            return Step::NotReady;
        };
        if c.iteration == id.1 {
            let Some(batch) = c.batch.as_ref() else {
                return Step::NotReady;
            };
            let expansion = CostExpansion::around_samples(
                c.cost.as_ref(),
                shape,
                (0..batch.len()).map(|i| batch.sample(i)),
            );
            let (lo, hi) = (options.min_step_mult, options.max_step_mult);
            let step = c
                .state
                .fitted(dynamics.to_owned(), expansion, lo, hi)
                .map_err(|e| e.to_string())
                .and_then(|_| {
                    let system = OnSystem {
                        task: TaskEnv {
                            env: self.env.as_mut(),
                            condition: &c.condition,
                            cost: c.cost.as_ref(),
                        },
                        ids: RolloutId {
                            run_seed,
                            task: u64::from(id.0),
                            iteration: u64::from(id.1),
                            sample: 0,
                        },
                    };
                    c.state
                        .c_step(reference, ilqr, system)
                        .map(|_| ())
                        .map_err(|e| e.to_string())
                });
            if let Err(e) = step {
                return Step::Failed(id, e);
            }
            c.iteration += 1;
            c.batch = None;
        }
        Step::Controller((id.0, c.iteration), c.state.controller())
    }

    /// The current controller of `task`, if it has one.
    pub fn controller(&self, task: u32) -> Option<(StageId, &LinearGaussianController)> {
        self.conditions
            .get(&task)
            .map(|c| ((task, c.iteration), c.state.controller()))
    }
}

/// The MDGPS loop of the ilqr process (see the module docs), until a Shutdown control message
/// or Ctrl-C.
pub fn run(args: &smtgps_process::WorkerArgs, config: Config) -> Result<(), ProcessError> {
    use smtgps_process::{Runtime, run_worker, worker_node};
    use smtgps_wire::{Role, controller_len};
    let heartbeat = std::time::Duration::from_millis(config.pipeline().heartbeat_ms);
    let mut opt = MdgpsOptimiser::new(config)?;
    let saved = match args.resumed_iterations()? {
        Some((dir, done)) => {
            opt.resume(dir, done)?;
            eprintln!("{}: resumed after {done} iterations", crate::WHO);
            done
        }
        None => 0,
    };
    let shape = opt.shape();
    let epoch = args.epoch;
    let node = worker_node(args, Role::Ilqr)?;
    let mut ilqr = MdgpsLoop {
        opt,
        shape,
        out: node.outbox::<slice::Controller>(epoch, controller_len(shape))?,
        waiting_dynamics: None,
        waiting_reference: None,
        clock: smtgps_process::ComputeClock::default(),
        dir: args.out.clone(),
        saved,
    };
    let rt = Runtime::new(crate::WHO, &node, epoch, shape, heartbeat);
    run_worker(rt, &mut ilqr)?;
    ilqr.clock
        .write_with_steps(args, Role::Ilqr, smtgps_process::PHASE_OPTIMIZER);
    Ok(())
}

/// The optimiser's loop under MDGPS: what it does with each message, and the step once a
/// condition's dynamics and linearisation are both in.
struct MdgpsLoop {
    opt: MdgpsOptimiser,
    shape: Shape,
    out: SlicePublisher<slice::Controller>,
    /// The dynamics of a step wait here (in place) until its linearisation is in too.
    waiting_dynamics: Option<Received<slice::Dynamics>>,
    /// The linearisation of a step, waiting (in place) beside its dynamics.
    waiting_reference: Option<Received<slice::PolicyLinearisation>>,
    clock: smtgps_process::ComputeClock,
    /// The run directory, where the state after each iteration goes.
    dir: Option<std::path::PathBuf>,
    /// The iterations done when the state was last written (or resumed from).
    saved: usize,
}

impl MdgpsLoop {
    /// Once every condition has taken iteration k's C-step: the state after it, written before
    /// the last controller goes out, so that the run can resume from it. A failed write ends the
    /// worker (the supervisor then restarts the run from the last state written, or stops and
    /// names `--resume`): going on without it could leave no whole iteration to resume from.
    fn save_if_done(&mut self) -> Result<(), ProcessError> {
        let (Some(dir), Some(done)) = (&self.dir, self.opt.iterations_done()) else {
            return Ok(());
        };
        if done > self.saved {
            self.opt.save(dir, done)?;
            self.saved = done;
        }
        Ok(())
    }
}

impl Handler for MdgpsLoop {
    fn inputs(&self) -> Vec<Source> {
        vec![
            Source::Tasks,
            Source::Control,
            Source::Trajectories,
            Source::Dynamics,
            Source::Linearisations,
        ]
    }

    fn on_input(&mut self, hb: &mut Heartbeats, input: Input) -> Result<Flow, ProcessError> {
        match input {
            Input::Task(t) => {
                let step = self.opt.on_task(t.task, t.condition as usize, &mut || {
                    let _ = hb.tick(ProcessState::Busy);
                })?;
                crate::publish(&self.out, self.shape, step)?;
            }
            Input::Trajectory(m) => {
                self.opt.on_trajectory(m.header(), &m.trajectory()?);
            }
            Input::Dynamics(m) => self.waiting_dynamics = Some(m),
            Input::Linearisation(m) => self.waiting_reference = Some(m),
            _ => {}
        }
        Ok(Flow::Continue)
    }

    fn on_pass(&mut self, hb: &mut Heartbeats) -> Result<Flow, ProcessError> {
        if let (Some(d), Some(r)) = (&self.waiting_dynamics, &self.waiting_reference) {
            let (hd, hr) = (*d.header(), *r.header());
            let id = (hd.task, hd.iteration);
            if !hd.is_ok() || !hr.is_ok() {
                // The supervisor sees the failure on its own channel.
                self.waiting_dynamics = None;
                self.waiting_reference = None;
            } else if (hr.task, hr.iteration) == id && self.opt.ready_for(id) {
                hb.send(ProcessState::Busy)?;
                let t0 = std::time::Instant::now();
                let failed = match self.opt.on_step(id, &d.dynamics()?, r.controller()?) {
                    Step::Failed(id, e) => Some(Step::Failed(id, e)),
                    Step::Controller(..) => None,
                    Step::NotReady => Some(Step::NotReady),
                };
                self.clock.total += t0.elapsed();
                if failed.is_none() {
                    self.save_if_done()?;
                }
                let step = failed.unwrap_or_else(|| match self.opt.controller(id.0) {
                    Some((at, c)) => Step::Controller(at, c),
                    None => Step::NotReady,
                });
                crate::publish(&self.out, self.shape, step)?;
                self.waiting_dynamics = None;
                self.waiting_reference = None;
            }
        }
        Ok(Flow::Continue)
    }

    fn on_heartbeat(&mut self) -> Result<(), ProcessError> {
        // A sampler that attached late gets the latest controller from the history.
        Ok(self.out.refresh()?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use smtgps_shared::local::rollout::{RolloutId, TaskEnv, sample_rollouts};
    use smtgps_shared::local::trajectory::Trajectory;
    use smtgps_shared::model::dynamics::fit_dynamics;
    use smtgps_wire::split_trajectory;
    use std::path::Path;

    #[test]
    fn steps_each_condition_from_its_fit_and_reference_as_the_condition_state_does() {
        let config = Config::load_with_sets(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/pendulum.toml"),
            &["policy.mode=mdgps", "search.kind=none"],
        )
        .unwrap();
        let mut opt = MdgpsOptimiser::new(config.clone()).unwrap();
        let shape = opt.shape();
        // Condition 2 (task 1) first: conditions need not come in order.
        let Ok(Step::Controller(id, start)) = opt.on_task(1, 2, &mut || {}) else {
            panic!("a new condition gets its starting controller");
        };
        assert_eq!(id, (1, 0));
        let start = start.clone();
        assert!(!opt.ready_for((1, 0)), "no samples yet");
        let mut env = make_env(&config).unwrap();
        let cond = config.conditions()[2].clone();
        let cost = make_cost(&config, &cond);
        let first = RolloutId {
            run_seed: config.run().seed,
            task: 1,
            iteration: 0,
            sample: 0,
        };
        let (n, smoothing) = (config.ilqr().samples, config.ilqr().noise_smoothing);
        let samples: Vec<Trajectory> = sample_rollouts(
            &mut TaskEnv {
                env: env.as_mut(),
                condition: &cond,
                cost: cost.as_ref(),
            },
            &start,
            smoothing,
            first,
            n,
        )
        .unwrap();
        for (i, tr) in samples.iter().enumerate() {
            let p: Vec<f64> = [&tr.xs[..], &tr.us, &tr.costs].concat();
            let h = Header::new(shape)
                .with_task(1)
                .with_iteration(0)
                .with_sample(i as u32);
            opt.on_trajectory(&h, &split_trajectory(&p, shape).unwrap());
        }
        assert!(opt.ready_for((1, 0)) && !opt.ready_for((0, 0)));
        let xs: Vec<f64> = samples.iter().flat_map(|t| t.xs.clone()).collect();
        let us: Vec<f64> = samples.iter().flat_map(|t| t.us.clone()).collect();
        let mut prior = config.dynamics().prior_for_task(config.run().seed, 1);
        let fit = config.dynamics().fit_options();
        let dynamics = fit_dynamics(&xs, &us, shape, n, &mut prior, &fit).unwrap();
        // The reference: the start itself (any controller of the shape will do).
        let Step::Controller(id, got) = opt.on_step((1, 0), &(&dynamics).into(), (&start).into())
        else {
            panic!("should step");
        };
        assert_eq!(id, (1, 1));
        let got = got.clone();
        let mut want = ConditionState::new(start.clone(), config.ilqr().initial_eta);
        let expansion = CostExpansion::around_samples(
            cost.as_ref(),
            shape,
            samples.iter().map(|t| (&t.xs[..], &t.us[..])),
        );
        want.fitted(dynamics.clone(), expansion, 0.5, 3.0).unwrap();
        // The pendulum's step rule is best-eta: the step rates its candidates by rollouts.
        assert_eq!(
            config.ilqr().step_rule,
            smtgps_shared::local::config::StepRule::BestEta
        );
        let system = OnSystem {
            task: TaskEnv {
                env: env.as_mut(),
                condition: &cond,
                cost: cost.as_ref(),
            },
            ids: first,
        };
        let stepped = want.c_step(&start, config.ilqr(), system);
        assert_eq!(&got, stepped.unwrap());
        // A repeated step re-publishes; the assignment now names iteration 1.
        let again = opt.on_step((1, 0), &(&dynamics).into(), (&start).into());
        assert!(matches!(again, Step::Controller((1, 1), c) if *c == got));
        assert!(matches!(
            opt.on_task(1, 2, &mut || {}),
            Ok(Step::Controller((1, 1), _))
        ));
        assert!(matches!(
            opt.on_task(0, 9, &mut || {}),
            Err(ProcessError::BadRequest(_))
        ));
    }
}
