//! One worker runtime: the event loop every worker runs, with the worker's own part a
//! [`Handler`].
//!
//! [`run_worker`] opens the inputs the handler declares (in its drain order), attaches them to
//! one WaitSet made once for the loop, starts the heartbeats and then, until a stop, repeats one
//! *pass*:
//!
//! 1. the stop check: Ctrl-C, or the supervisor gone ([`ParentWatch`]);
//! 2. one wait on the WaitSet, until an input has a wake-up or the next heartbeat is due (or the
//!    handler's [`Handler::wait_at_most`], for a worker that also watches a thread);
//! 3. [`Handler::on_wake`];
//! 4. every input drained in the declared order, each message handed to
//!    [`Handler::on_input`] as it is received — a shutdown or restart [`Control`] stops the loop
//!    instead (the handler never sees it), a rejected message is logged and skipped;
//! 5. [`Handler::on_pass`]: what the worker does with what came (a step, a fit, rollouts);
//! 6. [`Handler::on_heartbeat`] when a heartbeat is due, then the heartbeat itself
//!    ([`Heartbeats::tick`] in the handler's [`Handler::state`]).
//!
//! At the end a Stopping heartbeat goes out and [`run_worker`] says why it stopped.
//!
//! Slices are handed over as [`Received`] samples, read in place in shared memory: a handler
//! may keep one (the ilqr holds its dynamics until the iteration's samples are complete) and
//! nothing is copied.

use std::time::Duration;

use smtgps_shared::shape::Shape;
use smtgps_wire::{
    Control, Expect, ProcessState, Received, RolloutRequest, SliceSubscriber, Subscriber,
    TaskAssignment, WireError, WireNode, slice,
};

use crate::error::ProcessError;
use crate::inbox::{Flow, Inbox, Waiter, log_rejection};
use crate::worker::{Heartbeats, ParentWatch};

/// An input a handler declares: a channel its worker subscribes to in the run's epoch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    /// `task-assignment` ([`Input::Task`]).
    Tasks,
    /// `control` ([`Input::Control`]; a shutdown stops the loop instead).
    Control,
    /// `rollout-request` ([`Input::Request`]).
    Requests,
    /// `trajectory` ([`Input::Trajectory`]).
    Trajectories,
    /// `controller` ([`Input::Controller`]).
    Controllers,
    /// `dynamics` ([`Input::Dynamics`]).
    Dynamics,
    /// `policy` ([`Input::Policy`]).
    Policies,
    /// `policy-linearisation` ([`Input::Linearisation`]).
    Linearisations,
}

/// One message handed to [`Handler::on_input`]; a slice is the received sample itself, in
/// shared memory (keep it to read it later, in place).
#[derive(Debug)]
pub enum Input {
    /// A task assignment.
    Task(TaskAssignment),
    /// A control message other than a shutdown.
    Control(Control),
    /// A rollout request.
    Request(RolloutRequest),
    /// A trajectory.
    Trajectory(Received<slice::Trajectory>),
    /// A local controller.
    Controller(Received<slice::Controller>),
    /// Fitted dynamics.
    Dynamics(Received<slice::Dynamics>),
    /// A global policy.
    Policy(Received<slice::Policy>),
    /// The global policy's linearisation (MDGPS).
    Linearisation(Received<slice::PolicyLinearisation>),
}

/// A worker's own part of the loop: which inputs it reads, in which order, and what it does
/// with each message and after each pass. Every hook but [`Handler::inputs`] and
/// [`Handler::on_input`] does nothing by default. The hooks get the worker's heartbeats, to
/// send a Busy one before a long computation or tick them while it runs.
pub trait Handler {
    /// The inputs, in the order they are drained on every pass (each at most once).
    fn inputs(&self) -> Vec<Source>;

    /// What a slice input accepts beyond the run's shape and epoch (`expect`), e.g. a policy's
    /// vector length.
    fn expect(&self, _source: Source, expect: Expect) -> Expect {
        expect
    }

    /// Once, after the inputs are open and the first (Idle) heartbeat is out.
    fn on_start(&mut self, _hb: &mut Heartbeats) -> Result<(), ProcessError> {
        Ok(())
    }

    /// The longest one wait may last (None: until the next heartbeat is due).
    fn wait_at_most(&self) -> Option<Duration> {
        None
    }

    /// After each wait, before the drains.
    fn on_wake(&mut self, _hb: &mut Heartbeats) -> Result<Flow, ProcessError> {
        Ok(Flow::Continue)
    }

    /// One received message; [`Flow::Stop`] ends the loop at once.
    fn on_input(&mut self, hb: &mut Heartbeats, input: Input) -> Result<Flow, ProcessError>;

    /// After every input was drained.
    fn on_pass(&mut self, _hb: &mut Heartbeats) -> Result<Flow, ProcessError> {
        Ok(Flow::Continue)
    }

    /// When a heartbeat is due, just before it goes out (e.g. refresh a publisher's history).
    fn on_heartbeat(&mut self) -> Result<(), ProcessError> {
        Ok(())
    }

    /// The state the pass's heartbeat names.
    fn state(&self) -> ProcessState {
        ProcessState::Idle
    }
}

/// Where and how a worker's loop runs.
#[derive(Debug, Clone, Copy)]
pub struct Runtime<'a> {
    /// The name the worker logs under.
    pub who: &'a str,
    /// The worker's node.
    pub node: &'a WireNode,
    /// The run epoch: messages of other epochs are rejected.
    pub epoch: u64,
    /// The run's (T, dX, dU), which every slice input must have.
    pub shape: Shape,
    /// The heartbeat period.
    pub heartbeat: Duration,
}

impl<'a> Runtime<'a> {
    /// The loop of `who` on `node` in run epoch `epoch`, for slices of `shape`, with a
    /// heartbeat every `heartbeat`.
    pub fn new(
        who: &'a str,
        node: &'a WireNode,
        epoch: u64,
        shape: Shape,
        heartbeat: Duration,
    ) -> Self {
        Runtime {
            who,
            node,
            epoch,
            shape,
            heartbeat,
        }
    }
}

/// Why a worker's loop ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stopped {
    /// The run's shutdown (or restart: [`Control::is_restart`]) control message.
    Shutdown(Control),
    /// Ctrl-C, or the supervisor is gone.
    Outside,
    /// The handler said [`Flow::Stop`].
    Handler,
}

impl Stopped {
    /// Whether the run restarts on a new epoch (a `Restart` control message stopped the loop).
    pub fn restart(&self) -> bool {
        matches!(self, Stopped::Shutdown(c) if c.is_restart())
    }
}

/// One opened input.
enum Port {
    Tasks(Subscriber<TaskAssignment>),
    Control(Subscriber<Control>),
    Requests(Subscriber<RolloutRequest>),
    Trajectories(SliceSubscriber<slice::Trajectory>),
    Controllers(SliceSubscriber<slice::Controller>),
    Dynamics(SliceSubscriber<slice::Dynamics>),
    Policies(SliceSubscriber<slice::Policy>),
    Linearisations(SliceSubscriber<slice::PolicyLinearisation>),
}

impl Port {
    fn open(
        rt: &Runtime<'_>,
        source: Source,
        handler: &impl Handler,
    ) -> Result<Self, ProcessError> {
        let (node, epoch) = (rt.node, Some(rt.epoch));
        let expect = || handler.expect(source, Expect::shape(rt.shape).with_run_epoch(rt.epoch));
        Ok(match source {
            Source::Tasks => Port::Tasks(node.subscriber(epoch)?),
            Source::Control => Port::Control(node.subscriber(epoch)?),
            Source::Requests => Port::Requests(node.subscriber(epoch)?),
            Source::Trajectories => Port::Trajectories(node.inbox(expect())?),
            Source::Controllers => Port::Controllers(node.inbox(expect())?),
            Source::Dynamics => Port::Dynamics(node.inbox(expect())?),
            Source::Policies => Port::Policies(node.inbox(expect())?),
            Source::Linearisations => Port::Linearisations(node.inbox(expect())?),
        })
    }

    fn inbox(&self) -> &dyn Inbox {
        match self {
            Port::Tasks(s) => s,
            Port::Control(s) => s,
            Port::Requests(s) => s,
            Port::Trajectories(s) => s,
            Port::Controllers(s) => s,
            Port::Dynamics(s) => s,
            Port::Policies(s) => s,
            Port::Linearisations(s) => s,
        }
    }

    /// The next waiting message, if any.
    fn receive(&self) -> Result<Option<Input>, WireError> {
        Ok(match self {
            Port::Tasks(s) => s.receive()?.map(Input::Task),
            Port::Control(s) => s.receive()?.map(Input::Control),
            Port::Requests(s) => s.receive()?.map(Input::Request),
            Port::Trajectories(s) => s.receive()?.map(Input::Trajectory),
            Port::Controllers(s) => s.receive()?.map(Input::Controller),
            Port::Dynamics(s) => s.receive()?.map(Input::Dynamics),
            Port::Policies(s) => s.receive()?.map(Input::Policy),
            Port::Linearisations(s) => s.receive()?.map(Input::Linearisation),
        })
    }
}

/// Runs `handler`'s loop (see the module documentation) until a shutdown control message,
/// Ctrl-C, the supervisor's end or the handler's stop; the last heartbeat says Stopping.
pub fn run_worker(rt: Runtime<'_>, handler: &mut impl Handler) -> Result<Stopped, ProcessError> {
    let sources = handler.inputs();
    for (i, s) in sources.iter().enumerate() {
        if sources[..i].contains(s) {
            return Err(ProcessError::Internal(format!(
                "{}: input {s:?} declared twice",
                rt.who
            )));
        }
    }
    let ports = sources
        .iter()
        .map(|&s| Port::open(&rt, s, handler))
        .collect::<Result<Vec<_>, _>>()?;
    let inboxes: Vec<&dyn Inbox> = ports.iter().map(Port::inbox).collect();
    let waitset = smtgps_wire::waitset()?;
    let waiter = Waiter::attach(&waitset, &inboxes)?;
    let mut hb = Heartbeats::start(rt.node, rt.epoch, rt.heartbeat)?;
    let parent = ParentWatch::new();
    let stopped = run_loop(&rt, handler, &ports, &waiter, &mut hb, &parent);
    let _ = hb.send(ProcessState::Stopping);
    stopped
}

fn run_loop(
    rt: &Runtime<'_>,
    handler: &mut impl Handler,
    ports: &[Port],
    waiter: &Waiter<'_, '_>,
    hb: &mut Heartbeats,
    parent: &ParentWatch,
) -> Result<Stopped, ProcessError> {
    handler.on_start(hb)?;
    loop {
        if parent.should_stop(rt.who) {
            return Ok(Stopped::Outside);
        }
        let timeout = match handler.wait_at_most() {
            Some(most) => hb.until_next().min(most),
            None => hb.until_next(),
        };
        waiter.wait(timeout)?;
        if handler.on_wake(hb)? == Flow::Stop {
            return Ok(Stopped::Handler);
        }
        for port in ports {
            if let Some(stopped) = drain_port(rt.who, port, handler, hb)? {
                return Ok(stopped);
            }
        }
        if handler.on_pass(hb)? == Flow::Stop {
            return Ok(Stopped::Handler);
        }
        if hb.until_next().is_zero() {
            handler.on_heartbeat()?;
        }
        hb.tick(handler.state())?;
    }
}

/// Hands every message waiting on `port` to the handler; Some once the loop stops.
fn drain_port(
    who: &str,
    port: &Port,
    handler: &mut impl Handler,
    hb: &mut Heartbeats,
) -> Result<Option<Stopped>, ProcessError> {
    loop {
        match port.receive() {
            Ok(None) => return Ok(None),
            Ok(Some(Input::Control(c))) if c.is_shutdown() => {
                return Ok(Some(Stopped::Shutdown(c)));
            }
            Ok(Some(input)) => {
                if handler.on_input(hb, input)? == Flow::Stop {
                    return Ok(Some(Stopped::Handler));
                }
            }
            Err(e) => log_rejection(who, e)?,
        }
    }
}

#[cfg(test)]
mod tests;
