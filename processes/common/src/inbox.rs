//! A worker's inboxes: one WaitSet for the life of its loop, the wake-ups of every subscriber
//! drained after each wait, and every waiting message handed to a handler with rejections
//! logged and skipped (the same rule in every worker).

use std::fmt::Debug;
use std::time::Duration;

use iceoryx2::prelude::{CallbackProgression, SynchronousMultiplexing, ipc};
use iceoryx2::waitset::{WaitSet, WaitSetGuard};
use smtgps_wire::{
    FixedMessage, RolloutRequest, SliceChannel, SliceSubscriber, Subscriber, TaskAssignment,
    WireError, WireNode,
};

use crate::error::ProcessError;

/// A subscriber a [`Waiter`] watches: its event listener is the file descriptor the WaitSet
/// waits on, and its wake-ups are drained after each wait.
pub trait Inbox: SynchronousMultiplexing + Debug {
    /// Consumes the pending wake-ups (not the messages).
    fn drain_wakeups(&self) -> Result<(), WireError>;
}

impl<M: FixedMessage> Inbox for Subscriber<M> {
    fn drain_wakeups(&self) -> Result<(), WireError> {
        Subscriber::drain_wakeups(self)
    }
}

impl<C: SliceChannel> Inbox for SliceSubscriber<C> {
    fn drain_wakeups(&self) -> Result<(), WireError> {
        SliceSubscriber::drain_wakeups(self)
    }
}

/// One WaitSet with every inbox attached once, for the life of a worker's loop (create the
/// WaitSet with [`smtgps_wire::waitset`] beside it).
pub struct Waiter<'w, 'a> {
    waitset: &'w WaitSet<ipc::Service>,
    inboxes: Vec<&'a dyn Inbox>,
    _guards: Vec<WaitSetGuard<'w, 'a, ipc::Service>>,
}

impl<'w, 'a> Waiter<'w, 'a> {
    /// Attaches every inbox's notifications to `waitset`.
    pub fn attach(
        waitset: &'w WaitSet<ipc::Service>,
        inboxes: &[&'a dyn Inbox],
    ) -> Result<Self, ProcessError> {
        let mut guards = Vec::with_capacity(inboxes.len());
        for inbox in inboxes {
            guards.push(
                waitset
                    .attach_notification(*inbox)
                    .map_err(|e| ProcessError::Wait(format!("waitset attach: {e:?}")))?,
            );
        }
        Ok(Self {
            waitset,
            inboxes: inboxes.to_vec(),
            _guards: guards,
        })
    }

    /// Blocks until any inbox has a wake-up or `timeout` passes (no sleep, no spin), then
    /// drains every inbox's wake-ups, so that a message arriving while the caller receives
    /// leaves a fresh wake-up for the next wait.
    pub fn wait(&self, timeout: Duration) -> Result<(), ProcessError> {
        self.waitset
            .wait_and_process_once_with_timeout(|_| CallbackProgression::Stop, timeout)
            .map_err(|e| ProcessError::Wait(format!("waitset wait: {e:?}")))?;
        self.drain_wakeups()
    }

    /// Drains every inbox's wake-ups without waiting (a worker that blocked on something else).
    pub fn drain_wakeups(&self) -> Result<(), ProcessError> {
        for inbox in &self.inboxes {
            inbox.drain_wakeups()?;
        }
        Ok(())
    }
}

/// What a handler tells [`drain`]: go on, or stop (the worker's loop ends: a shutdown).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flow {
    Continue,
    Stop,
}

/// A rejected message (another run's epoch, a foreign schema, a malformed payload) is logged
/// under the worker's name `who` and skipped; any other receive error is returned.
pub fn log_rejection(who: &str, e: WireError) -> Result<(), ProcessError> {
    if e.is_rejection() {
        eprintln!("{who}: rejected a message: {e}");
        Ok(())
    } else {
        Err(e.into())
    }
}

/// Hands every message `receive` yields to `handle` until it yields none or `handle` says
/// [`Flow::Stop`] (returned); rejections are logged and skipped.
fn drain_with<T>(
    who: &str,
    mut receive: impl FnMut() -> Result<Option<T>, WireError>,
    mut handle: impl FnMut(T) -> Result<Flow, ProcessError>,
) -> Result<Flow, ProcessError> {
    loop {
        match receive() {
            Ok(Some(m)) => {
                if handle(m)? == Flow::Stop {
                    return Ok(Flow::Stop);
                }
            }
            Ok(None) => return Ok(Flow::Continue),
            Err(e) => log_rejection(who, e)?,
        }
    }
}

/// Hands every message waiting on `inbox` to `handle` until it is empty or `handle` says
/// [`Flow::Stop`] (returned).
pub fn drain<M: FixedMessage>(
    who: &str,
    inbox: &Subscriber<M>,
    handle: impl FnMut(M) -> Result<Flow, ProcessError>,
) -> Result<Flow, ProcessError> {
    drain_with(who, || inbox.receive(), handle)
}

/// What a run is heard saying from outside its epoch: its task assignments and rollout requests,
/// of any epoch. A sampler that joins from another host, or rejoins a restarted run, learns the
/// run's epoch and config fingerprint from them (an assignment may be lost before a tunnel is
/// up; requests keep coming).
pub struct RunHeard {
    tasks: Subscriber<TaskAssignment>,
    requests: Subscriber<RolloutRequest>,
}

impl RunHeard {
    /// Subscribes `node` to its run's task assignments and rollout requests.
    pub fn new(node: &WireNode) -> Result<Self, ProcessError> {
        Ok(RunHeard {
            tasks: node.subscriber::<TaskAssignment>(None)?,
            requests: node.subscriber::<RolloutRequest>(None)?,
        })
    }

    /// (epoch, config fingerprint) of the newest waiting message whose epoch `wanted` accepts
    /// (a task assignment before a request); rejections are logged under `who` and skipped.
    pub fn newest(
        &self,
        who: &str,
        wanted: impl Fn(u64) -> bool,
    ) -> Result<Option<(u64, u64)>, ProcessError> {
        let task = newest_on(who, &self.tasks, &wanted, |t| t.config_fingerprint)?;
        let request = newest_on(who, &self.requests, &wanted, |r| r.config_fingerprint)?;
        Ok(task.or(request))
    }
}

/// (epoch, `fingerprint`) of the newest message waiting on `inbox` whose epoch `wanted`
/// accepts; every waiting message is taken (see [`RunHeard::newest`]).
fn newest_on<M: FixedMessage>(
    who: &str,
    inbox: &Subscriber<M>,
    wanted: impl Fn(u64) -> bool,
    fingerprint: impl Fn(&M) -> u64,
) -> Result<Option<(u64, u64)>, ProcessError> {
    let mut newest = None;
    drain(who, inbox, |m| {
        let epoch = m.stamp().run_epoch;
        if wanted(epoch) {
            newest = Some((epoch, fingerprint(&m)));
        }
        Ok(Flow::Continue)
    })?;
    Ok(newest)
}
