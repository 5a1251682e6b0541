//! The sampler process: runs the rollouts it is assigned on the `rollout-request` channel —
//! the task's local controller (read in place from the latest `controller` message) or the
//! global policy (from the latest `policy` message) — writing each step straight into a loaned
//! `trajectory` sample. Each rollout is seeded from (run seed, task, iteration, sample), so the
//! results do not depend on how many samplers share the work.
//!
//! A request waits until the controller (or policy) it names has arrived; a request for an
//! older one than the sampler holds is stale (the stage is over) and dropped. Under MDGPS
//! (`[policy] mode = "mdgps"`) the conditions take turns: the ilqr publishes the controller of
//! the condition sampled next, the sampler holds the latest one received whatever its
//! (task, iteration), and a request for another waits ([`Order::Latest`]).

use std::collections::VecDeque;
use std::time::Duration;

use smtgps_process::rollout::{SliceController, rollout_noise};
use smtgps_process::{
    Flow, Handler, Heartbeats, Input, ParentWatch, ProcessError, RunHeard, Runtime, Source,
    StageId, WorkerArgs, load_config, run_worker, shape_of, worker_node,
};
use smtgps_shared::config::Config;
use smtgps_shared::cost::Cost;
use smtgps_shared::local::rollout::scale_noise;
use smtgps_shared::local::trajectory::{Actor, rollout_into};
use smtgps_shared::method::experiment::{make_cost, make_env};
use smtgps_shared::policy::GlobalPolicy;
use smtgps_shared::shape::Shape;
use smtgps_sim::env::Environment;
use smtgps_wire::policy::{policy_from_payload, policy_layout, policy_len};
use smtgps_wire::{
    ANY_SAMPLER, ControllerKind, Expect, FLAG_EVALUATION, FLAG_GLOBAL_POLICY, FLAG_NOISELESS,
    Header, ProcessState, Received, Role, RolloutRequest, SlicePublisher, Status, slice,
    trajectory_len,
};

/// Whether a request is for this sampler.
pub fn addressed_to(req: &RolloutRequest, instance: u32) -> bool {
    req.sampler == ANY_SAMPLER || req.sampler == instance
}

/// What to do with a pending request given what the sampler holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Readiness {
    /// Its controller (or policy) is here: run it.
    Run,
    /// Not yet: keep it.
    Wait,
    /// Stale (the sampler holds a newer one) or malformed: drop it.
    Drop,
}

/// How the local controllers of a run follow each other.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Order {
    /// In (task, iteration) order (Algorithm 2): an older one than the sampler holds is stale.
    Ascending,
    /// Condition by condition, each published again before it is sampled (Algorithm 1): the
    /// latest one received is held, and nothing is stale.
    Latest,
}

impl Order {
    /// The order of `config`'s method.
    pub fn of(config: &Config) -> Self {
        if smtgps_shared::method::choice::serving(config).all_at_once {
            Order::Latest
        } else {
            Order::Ascending
        }
    }

    /// Whether a controller of `id` replaces the one of `held`.
    pub fn replaces(self, id: StageId, held: Option<StageId>) -> bool {
        match self {
            Order::Ascending => held.is_none_or(|h| id >= h),
            Order::Latest => true,
        }
    }
}

/// Readiness of `req` when the sampler holds the local controller `controller` and the
/// policies trained after the tasks `policies` (ascending; under MDGPS: after those
/// iterations), its controllers following each other in `order`.
pub fn readiness(
    req: &RolloutRequest,
    controller: Option<StageId>,
    policies: &[u32],
    order: Order,
) -> Readiness {
    if req.sample_end < req.sample_begin {
        return Readiness::Drop;
    }
    match ControllerKind::from_u32(req.controller) {
        Some(ControllerKind::Local) => match controller {
            Some(id) if id == (req.task, req.iteration) => Readiness::Run,
            Some(id) if id > (req.task, req.iteration) && order == Order::Ascending => {
                Readiness::Drop
            }
            _ => Readiness::Wait,
        },
        Some(ControllerKind::Global) => match policies.first() {
            _ if policies.contains(&req.task) => Readiness::Run,
            Some(&oldest) if oldest > req.task => Readiness::Drop,
            _ => Readiness::Wait,
        },
        None => Readiness::Drop,
    }
}

/// The rollout side of a sampler: environment, costs, conditions, noise buffer.
pub struct Roller {
    env: Box<dyn Environment>,
    costs: Vec<Box<dyn Cost>>,
    conditions: Vec<Vec<f64>>,
    shape: Shape,
    seed: u64,
    smoothing: f64,
    instance: u32,
    noise: Vec<f64>,
    /// N: a local controller's samples from N on are D_m's extra rollouts.
    collect_from: u32,
    /// `[pipeline] collect_noise`: the noise multiplier of those rollouts.
    collect_noise: f64,
    /// The run's config file, read again for a condition added while the job runs.
    config_path: Option<std::path::PathBuf>,
}

impl Roller {
    /// From the config.
    pub fn new(config: &Config, instance: u32) -> Result<Self, ProcessError> {
        let env = make_env(config)?;
        let conditions = config.conditions();
        let costs = conditions.iter().map(|c| make_cost(config, c)).collect();
        Ok(Roller {
            shape: shape_of(env.as_ref()),
            env,
            costs,
            conditions,
            seed: config.run().seed,
            smoothing: config.ilqr().noise_smoothing,
            instance,
            noise: Vec::new(),
            collect_from: config.ilqr().samples as u32,
            collect_noise: config.pipeline().collect_noise,
            config_path: None,
        })
    }

    /// Reads `path` again when a request names a condition this sampler does not know (one
    /// added with `smtgps task add`).
    pub fn with_config_path(mut self, path: &std::path::Path) -> Self {
        self.config_path = Some(path.to_path_buf());
        self
    }

    /// Takes in the conditions added to the config file since it was read.
    fn reload_conditions(&mut self) -> Result<(), ProcessError> {
        if let Some(path) = &self.config_path {
            let config = load_config(path)?;
            self.conditions = config.conditions();
            self.costs = self
                .conditions
                .iter()
                .map(|c| make_cost(&config, c))
                .collect();
        }
        Ok(())
    }

    /// The run's (T, dX, dU).
    pub fn shape(&self) -> Shape {
        self.shape
    }

    /// Runs sample `sample` of `req` with `actor` straight into a loan of `out` and sends it.
    pub fn run_one(
        &mut self,
        req: &RolloutRequest,
        sample: u32,
        actor: &mut dyn Actor,
        out: &SlicePublisher<slice::Trajectory>,
    ) -> Result<(), ProcessError> {
        let global = req.is_global();
        let flags = req.flags | if global { FLAG_GLOBAL_POLICY } else { 0 };
        let header = Header::new(self.shape)
            .with_task(req.task)
            .with_iteration(req.iteration)
            .with_sample(sample)
            .with_condition(req.condition)
            .with_flags(flags)
            .with_producer(self.instance);
        if req.condition as usize >= self.conditions.len() {
            self.reload_conditions()?;
        }
        let Some(cond) = self.conditions.get(req.condition as usize) else {
            return Err(ProcessError::BadRequest(format!(
                "rollout request for condition {} (the config has {})",
                req.condition,
                self.conditions.len()
            )));
        };
        let noise = if flags & FLAG_NOISELESS != 0 {
            None
        } else {
            rollout_noise(
                self.shape,
                self.smoothing,
                self.seed,
                u64::from(req.task),
                u64::from(req.iteration),
                u64::from(sample),
                &mut self.noise,
            );
            if !global && sample >= self.collect_from {
                scale_noise(&mut self.noise, self.collect_noise);
            }
            Some(&self.noise[..])
        };
        let mut loan = out.loan(header, trajectory_len(self.shape))?;
        let tr = loan.trajectory_mut()?;
        let cost = self.costs[req.condition as usize].as_ref();
        if let Err(e) = rollout_into(self.env.as_mut(), cond, actor, noise, cost, tr) {
            eprintln!(
                "smtgps-sampler {}: rollout (task {}, iteration {}, sample {sample}) failed: {e}",
                self.instance, req.task, req.iteration
            );
            loan.set_status(Status::RolloutFailed);
        }
        loan.send()?;
        Ok(())
    }
}

/// Keeps `policy`, trained after `task`, among the newest two of `held` (ascending by task; a
/// policy of a held task replaces it, as a re-publication does).
fn hold_policy<P>(held: &mut Vec<(u32, P)>, task: u32, policy: P) {
    held.retain(|(t, _)| *t != task);
    held.push((task, policy));
    held.sort_by_key(|(t, _)| *t);
    if held.len() > 2 {
        held.remove(0);
    }
}

/// The tasks of the (at most two) held policies, ascending, without allocating: the array and
/// how many of it are held.
fn held_tasks<P>(held: &[(u32, P)]) -> ([u32; 2], usize) {
    let mut tasks = [0; 2];
    for (slot, (t, _)) in tasks.iter_mut().zip(held) {
        *slot = *t;
    }
    (tasks, held.len().min(2))
}

/// Applies the injected fault (if any) to the `rollouts`-th rollout: exits the process, or
/// says the rollout is dropped.
fn dropped_by(fault: Option<Fault>, rollouts: u64, who: &str) -> bool {
    match fault {
        Some(Fault::ExitAfter(n)) if rollouts > n => {
            eprintln!("{who}: injected fault: exiting");
            std::process::exit(3);
        }
        Some(Fault::DropEvery(n)) => rollouts.is_multiple_of(n),
        _ => false,
    }
}

/// Fault injection for tests, from `SMTGPS_TEST_SAMPLER_FAULT=<instance>:<exit|drop>:<n>[;…]`:
/// sampler `instance` exits abruptly (`exit`) after n rollouts, or silently drops every n-th
/// rollout it runs (`drop`), so the supervisor's re-requests can be tested end to end.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fault {
    /// Exit (status 3) after this many rollouts.
    ExitAfter(u64),
    /// Drop every n-th rollout (not sent).
    DropEvery(u64),
}

/// The fault injected into sampler `instance`, if any (see [`Fault`]).
pub fn fault_for(spec: Option<&str>, instance: u32) -> Option<Fault> {
    spec?.split(';').find_map(|one| {
        let mut parts = one.split(':');
        let i: u32 = parts.next()?.trim().parse().ok()?;
        let kind = parts.next()?;
        let n: u64 = parts.next()?.parse().ok().filter(|n| *n > 0)?;
        if i != instance {
            return None;
        }
        match kind {
            "exit" => Some(Fault::ExitAfter(n)),
            "drop" => Some(Fault::DropEvery(n)),
            _ => None,
        }
    })
}

/// What a sampler's loops of every epoch add up to.
#[derive(Debug, Default)]
struct Tally {
    /// Rollouts run (or dropped by an injected fault).
    rollouts: u64,
    /// Environment steps of the global policy's evaluation rollouts (the rest are the local
    /// controllers').
    evaluation_steps: u64,
    clock: smtgps_process::ComputeClock,
}

/// A sampler's loop in one run epoch: the controller and policies it holds, the requests
/// waiting for theirs, and the rollouts run after each pass.
struct SamplerLoop<'a> {
    who: &'a str,
    instance: u32,
    config: &'a Config,
    layout: &'a smtgps_shared::policy::MlpLayout,
    roller: &'a mut Roller,
    order: Order,
    fault: Option<Fault>,
    tally: &'a mut Tally,
    out: SlicePublisher<slice::Trajectory>,
    /// The latest local controller, read in place.
    held: Option<Received<slice::Controller>>,
    /// The newest two policies, oldest first: a task's policy is evaluated while the learner
    /// trains the next one (docs/design.md §2), which may come out meanwhile.
    policies: Vec<(u32, GlobalPolicy)>,
    /// The requests addressed to this sampler whose controller (or policy) has not come.
    pending: VecDeque<RolloutRequest>,
}

impl Handler for SamplerLoop<'_> {
    fn inputs(&self) -> Vec<Source> {
        vec![
            Source::Control,
            Source::Controllers,
            Source::Policies,
            Source::Requests,
        ]
    }

    fn expect(&self, source: Source, expect: Expect) -> Expect {
        match source {
            Source::Policies => expect.with_vector_len(policy_len(self.layout)),
            _ => expect,
        }
    }

    fn on_input(&mut self, _hb: &mut Heartbeats, input: Input) -> Result<Flow, ProcessError> {
        match input {
            Input::Controller(m) => {
                let h = *m.header();
                let held_id = self
                    .held
                    .as_ref()
                    .map(|c| (c.header().task, c.header().iteration));
                if h.is_ok() && self.order.replaces((h.task, h.iteration), held_id) {
                    self.held = Some(m);
                }
            }
            Input::Policy(m) => {
                let task = m.header().task;
                if m.header().is_ok() && self.policies.last().is_none_or(|(t, _)| task >= *t) {
                    let features = self.config.policy().features;
                    let dx = self.roller.shape().dx;
                    let p = policy_from_payload(features, dx, self.layout, m.vector())?;
                    hold_policy(&mut self.policies, task, p);
                }
            }
            Input::Request(r) if addressed_to(&r, self.instance) => self.pending.push_back(r),
            _ => {}
        }
        Ok(Flow::Continue)
    }

    fn on_pass(&mut self, hb: &mut Heartbeats) -> Result<Flow, ProcessError> {
        let held_id = self
            .held
            .as_ref()
            .map(|c| (c.header().task, c.header().iteration));
        let (tasks, n_held) = held_tasks(&self.policies);
        let mut keep = VecDeque::new();
        while let Some(req) = self.pending.pop_front() {
            match readiness(&req, held_id, &tasks[..n_held], self.order) {
                Readiness::Wait => keep.push_back(req),
                Readiness::Drop => {}
                Readiness::Run => self.run_request(&req, hb)?,
            }
        }
        self.pending = keep;
        Ok(Flow::Continue)
    }

    fn state(&self) -> ProcessState {
        if self.pending.is_empty() {
            ProcessState::Idle
        } else {
            ProcessState::Busy
        }
    }
}

impl SamplerLoop<'_> {
    /// Runs the rollouts of a request whose controller (or policy) is here.
    fn run_request(
        &mut self,
        req: &RolloutRequest,
        hb: &mut Heartbeats,
    ) -> Result<(), ProcessError> {
        for s in req.sample_begin..req.sample_end {
            self.tally.rollouts += 1;
            if dropped_by(self.fault, self.tally.rollouts, self.who) {
                continue;
            }
            let before = smtgps_sim::counter::steps_taken();
            let (roller, out, clock) = (&mut *self.roller, &self.out, &mut self.tally.clock);
            if req.is_global() {
                let held = self.policies.iter_mut().find(|(t, _)| *t == req.task);
                let Some((_, p)) = held else { break };
                clock.measure(|| roller.run_one(req, s, p, out))?;
            } else {
                let Some(c) = self.held.as_ref() else { break };
                let mut actor = SliceController(c.controller()?);
                clock.measure(|| roller.run_one(req, s, &mut actor, out))?;
            }
            // The local controllers' noiseless checks are flagged as evaluations too
            // (neither the fit nor D_m takes them), but the C-step's success rule reads
            // them: they cost learning steps.
            if req.is_global() && req.flags & FLAG_EVALUATION != 0 {
                self.tally.evaluation_steps += smtgps_sim::counter::steps_taken() - before;
            }
            hb.tick(ProcessState::Busy)?;
        }
        Ok(())
    }
}

/// Runs the sampler until a Shutdown control message or Ctrl-C.
pub fn run(args: &WorkerArgs) -> Result<(), ProcessError> {
    let config = load_config(&args.config)?;
    let who = format!("smtgps-sampler {}", args.instance);
    let mut roller = Roller::new(&config, args.instance)?.with_config_path(&args.config);
    let shape = roller.shape();
    let layout = policy_layout(&config, shape)?;
    let mut epoch = args.epoch;
    let node = worker_node(args, Role::Sampler)?;
    let heartbeat = Duration::from_millis(config.pipeline().heartbeat_ms);
    let fault = fault_for(
        std::env::var("SMTGPS_TEST_SAMPLER_FAULT").ok().as_deref(),
        args.instance,
    );
    let mut tally = Tally::default();
    let order = Order::of(&config);
    let parent = ParentWatch::new();
    // One loop per run epoch: a sampler a user attached rejoins the run when it restarts on a
    // new epoch (`control Restart`); a spawned one is spawned again.
    loop {
        let mut sampler = SamplerLoop {
            who: &who,
            instance: args.instance,
            config: &config,
            layout: &layout,
            roller: &mut roller,
            order,
            fault,
            tally: &mut tally,
            out: node.outbox::<slice::Trajectory>(epoch, trajectory_len(shape))?,
            held: None,
            policies: Vec::new(),
            pending: VecDeque::new(),
        };
        let rt = Runtime::new(&who, &node, epoch, shape, heartbeat);
        let stopped = run_worker(rt, &mut sampler)?;
        drop(sampler);
        if !(stopped.restart() && parent.attached()) {
            break;
        }
        let pipeline = config.pipeline();
        let limit =
            Duration::from_millis(pipeline.startup_timeout_ms + pipeline.restart_backoff_ms)
                .max(Duration::from_secs(30));
        match next_epoch(&node, epoch, &parent, limit)? {
            Some(next) => {
                eprintln!("{who}: the run restarted; rejoining it on its new epoch");
                epoch = next;
            }
            None => break,
        }
    }
    tally.clock.write(args, Role::Sampler);
    let all = smtgps_sim::counter::steps_taken();
    smtgps_process::write_steps(
        args,
        Role::Sampler,
        &[
            (smtgps_process::PHASE_LOCAL, all - tally.evaluation_steps),
            (smtgps_process::PHASE_EVALUATION, tally.evaluation_steps),
        ],
    );
    Ok(())
}

/// The epoch the run restarted on after `old`: from the first task assignment or rollout
/// request of another epoch (None: the supervisor or Ctrl-C stopped the wait, or none came
/// within `limit`, which is said).
fn next_epoch(
    node: &smtgps_wire::WireNode,
    old: u64,
    parent: &ParentWatch,
    limit: Duration,
) -> Result<Option<u64>, ProcessError> {
    let heard = RunHeard::new(node)?;
    let start = std::time::Instant::now();
    let who = "smtgps-sampler";
    loop {
        if let Some((epoch, _)) = heard.newest(who, |e| e != old)? {
            return Ok(Some(epoch));
        }
        if parent.should_stop(who) {
            return Ok(None);
        }
        if start.elapsed() > limit {
            eprintln!(
                "{who}: the run did not come back within {} s of its restart; exiting",
                limit.as_secs()
            );
            return Ok(None);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn req(task: u32, iteration: u32, kind: ControllerKind, sampler: u32) -> RolloutRequest {
        RolloutRequest {
            task,
            iteration,
            sample_begin: 0,
            sample_end: 3,
            controller: kind as u32,
            sampler,
            ..Default::default()
        }
    }

    #[test]
    fn fault_specs_parse_for_their_instance_only() {
        assert_eq!(fault_for(Some("1:exit:7"), 1), Some(Fault::ExitAfter(7)));
        assert_eq!(fault_for(Some("1:exit:7"), 0), None);
        assert_eq!(fault_for(Some("0:drop:3"), 0), Some(Fault::DropEvery(3)));
        for bad in ["", "x", "0:drop", "0:drop:0", "0:boom:1"] {
            assert_eq!(fault_for(Some(bad), 0), None, "{bad}");
        }
        assert_eq!(fault_for(None, 0), None);
        let two = Some("2:drop:4;1:exit:6");
        assert_eq!(fault_for(two, 1), Some(Fault::ExitAfter(6)));
        assert_eq!(fault_for(two, 2), Some(Fault::DropEvery(4)));
        assert_eq!(fault_for(two, 0), None);
    }

    #[test]
    fn requests_are_addressed_by_instance() {
        let r = req(0, 0, ControllerKind::Local, 2);
        assert!(addressed_to(&r, 2));
        assert!(!addressed_to(&r, 1));
        assert!(addressed_to(
            &req(0, 0, ControllerKind::Local, ANY_SAMPLER),
            7
        ));
    }

    #[test]
    fn a_request_waits_for_its_controller_and_stale_ones_are_dropped() {
        const A: Order = Order::Ascending;
        let r = req(1, 2, ControllerKind::Local, 0);
        assert_eq!(readiness(&r, None, &[], A), Readiness::Wait);
        assert_eq!(readiness(&r, Some((1, 1)), &[], A), Readiness::Wait);
        assert_eq!(readiness(&r, Some((0, 9)), &[], A), Readiness::Wait);
        assert_eq!(readiness(&r, Some((1, 2)), &[], A), Readiness::Run);
        assert_eq!(readiness(&r, Some((1, 3)), &[], A), Readiness::Drop);
        assert_eq!(readiness(&r, Some((2, 0)), &[], A), Readiness::Drop);
        let g = req(1, 0, ControllerKind::Global, 0);
        assert_eq!(readiness(&g, Some((1, 2)), &[], A), Readiness::Wait);
        assert_eq!(readiness(&g, None, &[0], A), Readiness::Wait);
        assert_eq!(readiness(&g, None, &[1], A), Readiness::Run);
        assert_eq!(readiness(&g, None, &[2], A), Readiness::Drop);
        // Task 1's policy is still held beside task 2's (its evaluation runs while task 2
        // trains); one older than every held policy is stale.
        assert_eq!(readiness(&g, None, &[1, 2], A), Readiness::Run);
        assert_eq!(readiness(&g, None, &[0, 2], A), Readiness::Wait);
        assert_eq!(readiness(&g, None, &[2, 3], A), Readiness::Drop);
        let mut bad = r;
        bad.controller = 7;
        assert_eq!(readiness(&bad, Some((1, 2)), &[], A), Readiness::Drop);
    }

    #[test]
    fn the_newest_two_policies_are_held_in_task_order() {
        let mut held = Vec::new();
        hold_policy(&mut held, 0, 'a');
        hold_policy(&mut held, 1, 'b');
        assert_eq!(held, vec![(0, 'a'), (1, 'b')]);
        // A re-publication replaces; a third task pushes out the oldest.
        hold_policy(&mut held, 1, 'c');
        assert_eq!(held, vec![(0, 'a'), (1, 'c')]);
        hold_policy(&mut held, 2, 'd');
        assert_eq!(held, vec![(1, 'c'), (2, 'd')]);
        assert_eq!(held_tasks(&held), ([1, 2], 2));
        assert_eq!(held_tasks(&held[..1]), ([1, 0], 1));
    }

    #[test]
    fn under_mdgps_the_latest_controller_is_held_and_nothing_is_stale() {
        const L: Order = Order::Latest;
        // Condition 1's controller of iteration 2, while the sampler holds condition 3's.
        let r = req(1, 2, ControllerKind::Local, 0);
        assert_eq!(readiness(&r, Some((3, 2)), &[], L), Readiness::Wait);
        assert_eq!(readiness(&r, Some((1, 3)), &[], L), Readiness::Wait);
        assert_eq!(readiness(&r, Some((1, 2)), &[], L), Readiness::Run);
        // Published again before it is sampled, an older (task, iteration) replaces a newer.
        assert!(L.replaces((1, 2), Some((3, 2))));
        assert!(!Order::Ascending.replaces((1, 2), Some((3, 2))));
        assert!(Order::Ascending.replaces((3, 2), Some((1, 2))));
        // Policies still come in order (MDGPS numbers them by iteration).
        let g = req(1, 0, ControllerKind::Global, 0);
        assert_eq!(readiness(&g, None, &[2], L), Readiness::Drop);
        assert_eq!(readiness(&g, None, &[1], L), Readiness::Run);
    }
}
