//! The message pump: the [`Supervisor`] methods that send rollout requests, go-aheads and
//! progress lines, take in every channel's messages (trajectories, heartbeats, controllers,
//! dynamics, policies, Fisher information), re-request overdue rollouts, and run a batch of
//! rollouts or a stage (with its timeout and re-sends) to completion.

use std::time::{Duration, Instant};

use smtgps_process::{Inbox, ProcessError, StageId, is_shutdown, log_rejection, wait_any};
use smtgps_shared::local::task_loop::SampleOutcome;
use smtgps_wire::{
    Control, ControlCommand, ControllerKind, Phase, ProcessState, Received, Role, RolloutRequest,
    SliceChannel, SliceSubscriber, WireError, slice,
};

use crate::Supervisor;
use crate::plan::{self, Batch};
use crate::pool::Worker;
use smtgps_outputs::results::Outcome;

/// The workers' rule ([`log_rejection`]), with the rejections counted for `timings.md`.
fn rejection(e: WireError, rejected: &mut u64) -> Result<(), ProcessError> {
    if e.is_rejection() {
        *rejected += 1;
    }
    log_rejection("smtgps", e)
}

/// The latest (stage, status, arrival) of a stage's results: every waiting message of `inbox`
/// replaces `slot`.
fn latest<C: SliceChannel>(
    inbox: &SliceSubscriber<C>,
    slot: &mut Option<(StageId, u32, Instant)>,
    now: Instant,
    rejected: &mut u64,
) -> Result<(), ProcessError> {
    loop {
        match inbox.receive() {
            Ok(Some(m)) => {
                let h = m.header();
                *slot = Some(((h.task, h.iteration), h.status, now));
            }
            Ok(None) => return Ok(()),
            Err(e) => rejection(e, rejected)?,
        }
    }
}

impl Supervisor {
    /// Tops the current batch up to the window.
    fn top_up(&mut self, now: Instant) -> Result<(), ProcessError> {
        let samplers = self.live_samplers();
        if let Some(b) = &mut self.batch {
            let reqs = b.top_up(&samplers, plan::window(), now);
            self.send_requests(&reqs)?;
        }
        Ok(())
    }

    fn send_requests(&self, reqs: &[RolloutRequest]) -> Result<(), ProcessError> {
        for r in reqs {
            self.requests.send(RolloutRequest {
                config_fingerprint: self.fingerprint,
                ..*r
            })?;
        }
        Ok(())
    }

    pub(crate) fn send_control(
        &self,
        phase: Phase,
        task: u32,
        iteration: u32,
    ) -> Result<(), ProcessError> {
        self.control.send(Control {
            command: ControlCommand::SetPhase as u32,
            phase: phase as u32,
            task,
            iteration,
            ..Default::default()
        })?;
        Ok(())
    }

    fn outcome(&self, m: &Received<slice::Trajectory>) -> Result<Outcome, ProcessError> {
        let tr = m.trajectory()?;
        let s = tr.shape;
        let xf = &tr.xs[(s.t - 1) * s.dx..s.t * s.dx];
        let judged = SampleOutcome::of(self.env.as_ref(), self.config.ilqr(), tr.xs, tr.costs);
        Ok(Outcome {
            cost: judged.cost,
            goal_error: judged.goal_error,
            success: self.env.is_success(xf),
            held: judged.succeeded,
            failed: !m.header().is_ok(),
            benchmark: self.env.benchmark_cost(tr.xs, tr.us),
        })
    }

    /// Waits (bounded) for anything, takes in every message, checks the workers and re-requests
    /// overdue rollouts of the current batch.
    pub(crate) fn pump(&mut self, timeout: Duration) -> Result<(), ProcessError> {
        let timeout = timeout.min(Duration::from_millis(self.pipeline().heartbeat_ms));
        self.refresh_status(false);
        wait_any(
            &self.waitset,
            &[
                &self.trajectories,
                &self.heartbeats,
                &self.controllers,
                &self.dynamics,
                &self.policies,
                &self.fishers,
            ],
            timeout,
        )?;
        let inboxes: [&dyn Inbox; 5] = [
            &self.trajectories,
            &self.controllers,
            &self.dynamics,
            &self.policies,
            &self.fishers,
        ];
        for d in inboxes {
            d.drain_wakeups()?;
        }
        self.heartbeats.drain_wakeups()?;
        let now = Instant::now();
        loop {
            match self.trajectories.receive() {
                Ok(Some(m)) => {
                    let h = *m.header();
                    let t_len = m.trajectory().map_or(0, |tr| tr.shape.t);
                    let n = self.config.ilqr().samples as u32;
                    self.sampled
                        .count((h.task, h.iteration, h.sample, h.flags), n, t_len);
                    if let Some(w) =
                        self.workers.0.iter_mut().find(|w| {
                            w.alive && w.role == Role::Sampler && w.instance == h.producer
                        })
                    {
                        w.rollouts += 1;
                    }
                    if self.batch.is_some() {
                        let o = self.outcome(&m)?;
                        if let Some(b) = &mut self.batch {
                            b.record(h.task, h.iteration, h.sample, h.flags, o);
                        }
                    }
                }
                Ok(None) => break,
                Err(e) => rejection(e, &mut self.rejected)?,
            }
        }
        loop {
            match self.heartbeats.receive() {
                Ok(Some(hb)) => {
                    if let Some(w) = self
                        .workers
                        .0
                        .iter_mut()
                        .find(|w| w.alive && hb.is_from(w.role, w.instance))
                    {
                        w.last_beat = Some(now);
                        w.state = hb.sender_state();
                        w.busy_on = hb.busy_on();
                    } else if hb.sender_role() == Some(Role::Sampler)
                        && hb.sender_state() != Some(ProcessState::Stopping)
                        && !self
                            .workers
                            .0
                            .iter()
                            .any(|w| w.pid == hb.pid && w.place == hb.place)
                    {
                        // A sampler started by hand (`smtgps sampler --run`), here or on
                        // another host over a tunnel: it gets a share of the rollouts from the
                        // next request on.
                        let w = Worker::attached(hb.instance, hb.pid, hb.place, now);
                        eprintln!("\nsmtgps: {} joined the run", w.name);
                        self.workers.0.push(w);
                    }
                }
                Ok(None) => break,
                Err(e) => rejection(e, &mut self.rejected)?,
            }
        }
        let rejected = &mut self.rejected;
        latest(
            &self.controllers,
            &mut self.latest_controller,
            now,
            rejected,
        )?;
        latest(&self.dynamics, &mut self.latest_dynamics, now, rejected)?;
        latest(&self.policies, &mut self.latest_policy, now, rejected)?;
        loop {
            match self.fishers.receive() {
                Ok(Some(_)) => {}
                Ok(None) => break,
                Err(e) => rejection(e, &mut self.rejected)?,
            }
        }
        self.check_workers(now)?;
        if is_shutdown() {
            return Err(ProcessError::Interrupted(None));
        }
        let samplers = self.live_samplers();
        let timeout = Duration::from_millis(self.pipeline().request_timeout_ms);
        let waiting_for_controller = self.batch.as_ref().is_some_and(|b| {
            b.kind == ControllerKind::Local
                && self
                    .latest_controller
                    .is_none_or(|(id, _, _)| id < (b.task, b.iteration))
        });
        if let Some(b) = &mut self.batch {
            if waiting_for_controller {
                // The samplers hold the requests until the controller comes (a search can
                // take seconds): asking again meanwhile would only make them roll out twice.
                b.hold(now);
            }
            let again = b.rerequests(&samplers, timeout, now);
            if !again.is_empty() {
                self.timings.rerequests += again
                    .iter()
                    .map(|r| (r.sample_end - r.sample_begin) as usize)
                    .sum::<usize>();
                if let Some(t) = self.current_task {
                    self.tasks.send(t)?;
                }
                self.send_requests(&again)?;
            }
        }
        self.top_up(now)
    }

    pub(crate) fn progress(&mut self, line: &str, end: bool) {
        self.last_progress = line.to_string();
        self.refresh_status(true);
        // One write each, so that no worker's line lands inside this one.
        use std::io::Write as _;
        let text = if self.tty {
            format!("\r\x1b[K{line}{}", if end { "\n" } else { "" })
        } else {
            format!("{line}\n")
        };
        let _ = std::io::stderr().write_all(text.as_bytes());
    }

    /// Requests a batch and waits until every result is in.
    pub(crate) fn run_batch(&mut self, mut batch: Batch) -> Result<Batch, ProcessError> {
        batch.started = Instant::now();
        self.batch = Some(batch);
        self.top_up(Instant::now())?;
        loop {
            if self.batch.as_ref().is_some_and(Batch::is_complete) {
                break;
            }
            let t = Duration::from_millis(self.pipeline().request_timeout_ms);
            self.pump(t)?;
        }
        self.batch
            .take()
            .ok_or_else(|| ProcessError::Internal("the batch vanished".into()))
    }

    /// Sends a go-ahead and waits for `done` (Some(Ok) / Some(Err)). The stage timeout runs
    /// only while none of the `responsible` workers reports itself busy; when it passes, the
    /// task, the go-ahead and every sample of `inputs` (a window at a time) are sent again.
    pub(crate) fn run_stage(
        &mut self,
        phase: Phase,
        id: StageId,
        inputs: Batch,
        responsible: &[Role],
        done: impl Fn(&Self) -> Option<Result<(), ProcessError>>,
    ) -> Result<(), ProcessError> {
        self.send_control(phase, id.0, id.1)?;
        self.batch = Some(inputs);
        let timeout = Duration::from_millis(self.pipeline().stage_timeout_ms);
        let mut idle_since = Instant::now();
        let result = loop {
            if let Some(r) = done(self) {
                break r;
            }
            let busy = self
                .workers
                .0
                .iter()
                .any(|w| responsible.contains(&w.role) && w.state == Some(ProcessState::Busy));
            if busy {
                idle_since = Instant::now();
            } else if idle_since.elapsed() >= timeout {
                self.timings.resends += 1;
                if let Some(t) = self.current_task {
                    self.tasks.send(t)?;
                }
                if let Some(b) = &mut self.batch {
                    b.resend_all();
                }
                self.send_control(phase, id.0, id.1)?;
                idle_since = Instant::now();
            }
            if let Err(e) = self.pump(timeout.saturating_sub(idle_since.elapsed())) {
                break Err(e);
            }
        };
        self.batch = None;
        result
    }
}

/// The supervisor shows a driver's events as their progress lines.
impl smtgps_shared::method::observe::Observer for Supervisor {
    fn observe(&mut self, event: &smtgps_shared::method::observe::Event<'_>) {
        self.progress(&event.line(), event.ends_task());
    }
}
