//! The live side of `smtgps tap`: finds the run, opens a subscriber on each chosen channel, and
//! hands every message it receives to a writer thread until the run ends or Ctrl-C.
//!
//! A tap never slows or blocks the job (see the [module docs](super) for why): it only
//! subscribes, its node is open-only (it never creates a service, so a tap killed at any moment
//! cannot leave one half-created) and cleans up nobody's dead nodes, and compression and file
//! writes happen on its own writer thread, so the receiving loop only copies messages out of
//! shared memory.
//!
//! The run is live while any of its processes other than taps has a live iceoryx2 node (what
//! `smtgps list` shows) and its supervisor's process is alive (see `Liveness`); once not,
//! the tap receives what is left and finishes the file.

use std::collections::BTreeSet;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use iceoryx2::prelude::{CallbackProgression, WaitSet, WaitSetGuard, ipc};
use iceoryx2::waitset::WaitSetAttachmentError;
use smtgps_wire::{
    Channel, Control, Expect, Heartbeat, MAX_TAPS, Role, RolloutRequest, RunName, SliceSubscriber,
    Subscriber, TaskAssignment, WireError, WireNode, WireNodeBuilder,
};

use crate::encode::JsonMessage;
use crate::error::TapError;
use crate::record::{Record, Recorder};
use crate::stats::{HeartbeatGaps, RolloutLedger, StopReason, TapSummary};
use smtgps_process::jobs::LiveProcess;

/// How often the tap checks that the run is still live.
const LIVENESS_PERIOD: Duration = Duration::from_millis(200);
/// The longest wait on the channels before the loop comes round (Ctrl-C, liveness).
const WAIT: Duration = Duration::from_millis(50);
/// How long the tap waits for the run's services once the run's processes are live (the
/// supervisor creates them right after its node).
const SERVICES_TIMEOUT: Duration = Duration::from_secs(10);
/// The poll period while waiting for the run's services.
const POLL: Duration = Duration::from_millis(10);
/// The poll period while waiting for the run to start (listing the nodes takes milliseconds:
/// a tap waiting for a run must not take a core from the run's start-up).
const POLL_RUN: Duration = Duration::from_millis(50);

/// What `smtgps tap` was asked.
#[derive(Debug, Clone)]
pub struct TapOptions {
    /// The run name.
    pub run: String,
    /// The MCAP file to write (must not exist).
    pub output: PathBuf,
    /// The channels to record.
    pub channels: Vec<Channel>,
    /// How long to wait for the run to appear (0: it must be live now).
    pub wait: Duration,
}

/// The channels named in `names` (each a [`Channel::name`]), or every channel if `all`; in
/// [`Channel::ALL`] order, without repeats.
pub fn parse_channels(names: &[String], all: bool) -> Result<Vec<Channel>, TapError> {
    if all {
        return Ok(Channel::ALL.to_vec());
    }
    let mut chosen = BTreeSet::new();
    for name in names.iter().map(|n| n.trim()).filter(|n| !n.is_empty()) {
        let c = Channel::from_name(name).ok_or_else(|| TapError::UnknownChannel {
            name: name.to_string(),
            known: Channel::ALL.iter().map(|c| c.name()).collect(),
        })?;
        chosen.insert(c);
    }
    if chosen.is_empty() {
        return Err(TapError::Usage(
            "no channel to record: give --channels a,b or --all".to_string(),
        ));
    }
    Ok(Channel::ALL
        .into_iter()
        .filter(|c| chosen.contains(c))
        .collect())
}

/// The run's live processes: (those other than taps, the taps).
fn run_processes(run: &str) -> (Vec<LiveProcess>, Vec<LiveProcess>) {
    let procs = smtgps_process::jobs::live_runs()
        .remove(run)
        .unwrap_or_default();
    procs
        .into_iter()
        .partition(|p| !p.name.starts_with(&format!("{}-", Role::Tap.name())))
}

/// Whether a process is alive (not gone, not a zombie), from `/proc/<pid>/stat`; None where
/// `/proc` cannot tell.
fn process_alive(pid: u32) -> Option<bool> {
    std::fs::read_to_string("/proc/self/stat").ok()?;
    let alive = std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .ok()
        .and_then(|stat| {
            let (_, rest) = stat.rsplit_once(')')?;
            let state = rest.split_whitespace().next()?;
            Some(state != "Z" && state != "X")
        })
        .unwrap_or(false);
    Some(alive)
}

/// Tells whether the run is still live: while one of its processes other than a tap has a live
/// node. Listing iceoryx2's nodes takes milliseconds, so it is done every [`NODES_PERIOD`];
/// in between, where `/proc` tells, the supervisor's process is checked (a file read): the
/// supervisor outlives its workers (it shuts them down first), so its exit is the run's end.
#[derive(Debug, Clone)]
struct Liveness {
    run: String,
    supervisor: Option<u32>,
    nodes_checked: Instant,
}

/// How often [`Liveness`] lists the nodes.
const NODES_PERIOD: Duration = Duration::from_secs(1);

impl Liveness {
    fn new(run: &str, procs: &[LiveProcess]) -> Self {
        let supervisor = procs
            .iter()
            .find(|p| p.name == format!("{}-0", Role::Supervisor.name()))
            .map(|p| p.pid)
            .filter(|&pid| pid != 0 && process_alive(pid).is_some());
        Liveness {
            run: run.to_string(),
            supervisor,
            nodes_checked: Instant::now(),
        }
    }

    fn is_live(&mut self) -> bool {
        let by_pid = self.supervisor.and_then(process_alive);
        if by_pid == Some(false) {
            return false;
        }
        if by_pid.is_none() || self.nodes_checked.elapsed() >= NODES_PERIOD {
            self.nodes_checked = Instant::now();
            return !run_processes(&self.run).0.is_empty();
        }
        true
    }
}

/// Wall-clock nanoseconds since the Unix epoch, advancing with a monotonic clock (so log times
/// never go backwards within a file).
#[derive(Debug, Clone, Copy)]
struct Clock {
    unix0: u64,
    t0: Instant,
}

impl Clock {
    fn new() -> Self {
        let unix0 = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64);
        Clock {
            unix0,
            t0: Instant::now(),
        }
    }

    fn now_ns(&self) -> u64 {
        self.unix0 + self.t0.elapsed().as_nanos() as u64
    }
}

/// A subscriber of one channel.
enum Port {
    Slice(SliceSubscriber),
    Task(Subscriber<TaskAssignment>),
    Request(Subscriber<RolloutRequest>),
    Control(Subscriber<Control>),
    Heartbeat(Subscriber<Heartbeat>),
}

/// What the drains learn besides the records: heartbeat gaps, rollouts asked for and
/// answered, the run epochs seen, and the heartbeats found missing by the current drain.
#[derive(Debug, Default)]
struct Tracker {
    gaps: HeartbeatGaps,
    ledger: RolloutLedger,
    epochs: BTreeSet<u64>,
    lost: u64,
}

impl Port {
    /// Subscribes to `channel` accepting every epoch and every dimension (the wire still
    /// checks the schema version, the kind and the lengths).
    fn open(node: &WireNode, channel: Channel) -> Result<Port, WireError> {
        Ok(match channel {
            Channel::Task => Port::Task(node.subscriber(None)?),
            Channel::RolloutRequest => Port::Request(node.subscriber(None)?),
            Channel::Control => Port::Control(node.subscriber(None)?),
            Channel::Heartbeat => Port::Heartbeat(node.subscriber(None)?),
            c => Port::Slice(node.slice_subscriber(c, Expect::any())?),
        })
    }

    fn channel(&self) -> Channel {
        match self {
            Port::Slice(s) => s.channel(),
            Port::Task(_) => Channel::Task,
            Port::Request(_) => Channel::RolloutRequest,
            Port::Control(_) => Channel::Control,
            Port::Heartbeat(_) => Channel::Heartbeat,
        }
    }

    /// Attaches the port's wake-ups to `ws`.
    fn attach<'w, 'a>(
        &'a self,
        ws: &'w WaitSet<ipc::Service>,
    ) -> Result<WaitSetGuard<'w, 'a, ipc::Service>, WaitSetAttachmentError> {
        match self {
            Port::Slice(s) => ws.attach_notification(s),
            Port::Task(s) => ws.attach_notification(s),
            Port::Request(s) => ws.attach_notification(s),
            Port::Control(s) => ws.attach_notification(s),
            Port::Heartbeat(s) => ws.attach_notification(s),
        }
    }

    fn drain_wakeups(&self) -> Result<(), WireError> {
        match self {
            Port::Slice(s) => s.drain_wakeups(),
            Port::Task(s) => s.drain_wakeups(),
            Port::Request(s) => s.drain_wakeups(),
            Port::Control(s) => s.drain_wakeups(),
            Port::Heartbeat(s) => s.drain_wakeups(),
        }
    }

    fn rejected(&self) -> u64 {
        match self {
            Port::Slice(s) => s.rejected(),
            Port::Task(s) => s.rejected(),
            Port::Request(s) => s.rejected(),
            Port::Control(s) => s.rejected(),
            Port::Heartbeat(s) => s.rejected(),
        }
    }

    /// Receives every waiting message into `out`; returns the most it took from one
    /// publisher's queue (see [`Taken`]).
    fn drain(
        &self,
        clock: &Clock,
        out: &mut Vec<Record>,
        tally: &mut Tracker,
    ) -> Result<usize, WireError> {
        match self {
            Port::Slice(s) => drain_slice(s, clock, out, tally),
            Port::Task(s) => drain_fixed(s, clock, out, tally, |_, _| 0),
            Port::Request(s) => drain_fixed(s, clock, out, tally, |r, t| {
                t.ledger.request(r);
                0
            }),
            Port::Control(s) => drain_fixed(s, clock, out, tally, |_, _| 0),
            Port::Heartbeat(s) => drain_fixed(s, clock, out, tally, |hb, t| {
                t.lost += t.gaps.see(hb);
                u64::from(hb.pid)
            }),
        }
    }
}

/// Messages taken off a subscriber in one drain, per publisher. iceoryx2 keeps one queue per
/// publisher-subscriber connection, and a queue can only have dropped a message if the drain
/// finds it holding its capacity; the publisher is told by the message (a slice header's
/// `producer`, a heartbeat's `pid`; the other fixed channels have one publisher). Rejected
/// messages, whose publisher is unknown, count towards every one.
#[derive(Debug, Default)]
struct Taken {
    by_source: std::collections::BTreeMap<u64, usize>,
    unknown: usize,
}

impl Taken {
    fn add(&mut self, source: u64) {
        *self.by_source.entry(source).or_default() += 1;
    }

    /// The most any one queue can have held.
    fn most(&self) -> usize {
        self.by_source.values().copied().max().unwrap_or(0) + self.unknown
    }
}

fn drain_slice(
    s: &SliceSubscriber,
    clock: &Clock,
    out: &mut Vec<Record>,
    tally: &mut Tracker,
) -> Result<usize, WireError> {
    let mut taken = Taken::default();
    loop {
        match s.receive() {
            Ok(Some(m)) => {
                taken.add(u64::from(m.header().producer));
                tally.epochs.insert(m.header().run_epoch);
                if s.channel() == Channel::Trajectory {
                    tally.ledger.answer(m.header());
                }
                out.push(Record::slice(
                    s.channel(),
                    m.header(),
                    m.payload(),
                    clock.now_ns(),
                ));
            }
            Ok(None) => return Ok(taken.most()),
            // Counted in the subscriber's rejections.
            Err(e) if e.is_rejection() => taken.unknown += 1,
            Err(e) => return Err(e),
        }
    }
}

/// Like [`drain_slice`]; `seen` notes a message and says which publisher sent it.
fn drain_fixed<M: JsonMessage>(
    s: &Subscriber<M>,
    clock: &Clock,
    out: &mut Vec<Record>,
    tally: &mut Tracker,
    mut seen: impl FnMut(&M, &mut Tracker) -> u64,
) -> Result<usize, WireError> {
    let mut taken = Taken::default();
    loop {
        match s.receive() {
            Ok(Some(m)) => {
                tally.epochs.insert(m.stamp().run_epoch);
                taken.add(seen(&m, tally));
                out.push(Record::fixed(&m, clock.now_ns()));
            }
            Ok(None) => return Ok(taken.most()),
            Err(e) if e.is_rejection() => taken.unknown += 1,
            Err(e) => return Err(e),
        }
    }
}

/// Creates the output file; it must not exist.
fn create_output(path: &Path) -> Result<File, TapError> {
    match File::options().write(true).create_new(true).open(path) {
        Ok(f) => Ok(f),
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => Err(TapError::Exists {
            path: path.display().to_string(),
        }),
        Err(e) => Err(TapError::io(path.display(), e)),
    }
}

/// Waits (up to `wait`) for a live process of `run` other than a tap; returns the run's
/// liveness check and the names of its live taps.
fn wait_for_run(
    run: &str,
    wait: Duration,
    stop: &dyn Fn() -> bool,
) -> Result<(Liveness, Vec<String>), TapError> {
    let deadline = Instant::now() + wait;
    loop {
        let (procs, taps) = run_processes(run);
        if !procs.is_empty() {
            let taps = taps.into_iter().map(|p| p.name).collect();
            return Ok((Liveness::new(run, &procs), taps));
        }
        if stop() {
            return Err(TapError::Interrupted(format!(
                "while waiting for run '{run}' to start"
            )));
        }
        if Instant::now() >= deadline {
            return Err(TapError::NotLive {
                run: run.to_string(),
            });
        }
        std::thread::sleep(POLL_RUN);
    }
}

/// The lowest tap instance no live tap of the run uses.
fn free_instance(run: &str, taps: &[String]) -> Result<u32, TapError> {
    (0..MAX_TAPS as u32)
        .find(|i| !taps.contains(&format!("{}-{i}", Role::Tap.name())))
        .ok_or_else(|| TapError::TooManyTaps {
            run: run.to_string(),
            max: MAX_TAPS,
            live: taps.to_vec(),
        })
}

/// Subscribes to every channel, waiting for services the supervisor has not created yet.
fn open_ports(
    node: &WireNode,
    channels: &[Channel],
    live: &mut Liveness,
    stop: &dyn Fn() -> bool,
) -> Result<Vec<Port>, TapError> {
    let run = node.run().to_string();
    let deadline = Instant::now() + SERVICES_TIMEOUT;
    let mut ports = Vec::with_capacity(channels.len());
    for &c in channels {
        loop {
            match Port::open(node, c) {
                Ok(p) => {
                    ports.push(p);
                    break;
                }
                Err(WireError::ServiceMissing { .. })
                    if Instant::now() < deadline && !stop() && live.is_live() =>
                {
                    std::thread::sleep(POLL);
                }
                Err(WireError::ServiceMissing { .. }) => {
                    return Err(TapError::NotLive { run });
                }
                Err(e) => return Err(e.into()),
            }
        }
    }
    Ok(ports)
}

/// Records the run's channels into `opts.output` until the run ends or `stop()` says so (the
/// CLI passes Ctrl-C's flag), then finishes the file and returns what was recorded.
///
/// The output file is created first (a bad path fails before anything else) and removed again
/// if the run is not found. Once recording has started, a failure still finishes the file with
/// what was recorded, then is returned.
pub fn tap(opts: &TapOptions, stop: &dyn Fn() -> bool) -> Result<TapSummary, TapError> {
    let run = RunName::new(&opts.run).map_err(smtgps_wire::WireError::from)?;
    if opts.channels.is_empty() {
        return Err(TapError::Usage("no channel to record".to_string()));
    }
    let file = create_output(&opts.output)?;
    let name = opts.output.display().to_string();
    let started = wait_for_run(run.as_str(), opts.wait, stop).and_then(|(mut live, taps)| {
        let instance = free_instance(run.as_str(), &taps)?;
        let node = WireNodeBuilder::new(run.as_str(), Role::Tap)
            .instance(instance)
            .cleanup_dead_nodes(false)
            .open_only(true)
            .create()?;
        let ports = open_ports(&node, &opts.channels, &mut live, stop)?;
        let recorder = Recorder::new(BufWriter::new(file), &name, &run, &opts.channels)?;
        Ok((live, node, ports, recorder))
    });
    let (mut live, node, ports, recorder) = match started {
        Ok(s) => s,
        Err(e) => {
            let _ = std::fs::remove_file(&opts.output);
            return Err(e);
        }
    };
    eprintln!(
        "smtgps tap: recording {} channel(s) of run '{run}' to {name} as {}-{} (Ctrl-C stops)",
        opts.channels.len(),
        Role::Tap.name(),
        node.instance()
    );
    let clock = Clock::new();
    let mut summary = TapSummary::new(
        run.as_str(),
        opts.output.clone(),
        &opts.channels,
        clock.now_ns(),
    );
    let (tx, rx) = mpsc::channel::<Record>();
    let writer = std::thread::Builder::new()
        .name("tap-writer".to_string())
        .spawn(move || -> Result<_, TapError> {
            let mut recorder = recorder;
            for r in rx {
                recorder.write(&r)?;
            }
            Ok(recorder)
        })
        .map_err(|e| TapError::Internal(format!("starting the tap's writer thread: {e}")))?;

    let mut tracker = Tracker::default();
    let looped = receive_loop(
        &ports,
        &mut live,
        &clock,
        &tx,
        &mut summary,
        &mut tracker,
        stop,
    );
    drop(tx);
    summary.epochs = std::mem::take(&mut tracker.epochs);
    summary.ended_ns = clock.now_ns();
    for p in &ports {
        if let Some(s) = summary.channel_mut(p.channel()) {
            s.rejected = p.rejected();
        }
    }
    // The services stay open until the file is finished: dropping them is the last step.
    let written = writer
        .join()
        .map_err(|_| TapError::Internal("the tap's writer thread panicked".to_string()))
        .and_then(|r| r);
    summary.stopped = match &looped {
        Ok(reason) => *reason,
        Err(_) => StopReason::Failed,
    };
    // Rollouts still in flight when a recording stops early are not lost: count the unanswered
    // ones only when the tap saw the run to its end (and recorded both channels).
    let both = [Channel::RolloutRequest, Channel::Trajectory]
        .iter()
        .all(|c| opts.channels.contains(c));
    if both
        && summary.stopped == StopReason::RunEnded
        && let Some(t) = summary.channel_mut(Channel::Trajectory)
    {
        t.lost = tracker.ledger.unanswered();
    }
    let finished = written.and_then(|recorder| {
        let w = recorder.finish(&summary)?;
        w.into_inner()
            .map_err(|e| TapError::io(&name, e.into_error()))?
            .sync_all()
            .map_err(|e| TapError::io(&name, e))
    });
    drop(ports);
    drop(node);
    // A writer's failure is the cause of a loop's "writer stopped": report it first.
    finished?;
    looped?;
    Ok(summary)
}

/// Waits on every port, drains them all, and passes the records to the writer, until the run
/// ends or `stop()`.
///
/// One wait set holds every port for the whole recording. After a wake-up the ports are drained
/// in passes until a pass finds nothing (or [`WAIT`] has passed): in a burst the busiest
/// channel is visited again after each of the others, not once per wake-up.
fn receive_loop(
    ports: &[Port],
    live: &mut Liveness,
    clock: &Clock,
    tx: &mpsc::Sender<Record>,
    summary: &mut TapSummary,
    tracker: &mut Tracker,
    stop: &dyn Fn() -> bool,
) -> Result<StopReason, TapError> {
    let waiting = |what: &str, e: &dyn core::fmt::Debug| {
        TapError::Internal(format!("the tap's wait set: {what}: {e:?}"))
    };
    let ws = smtgps_wire::waitset()?;
    let mut guards = Vec::with_capacity(ports.len());
    for p in ports {
        guards.push(
            p.attach(&ws)
                .map_err(|e| waiting("attaching a channel", &e))?,
        );
    }
    let mut records = Vec::new();
    let mut checked = Instant::now();
    let reason = loop {
        if stop() {
            break StopReason::Interrupted;
        }
        // Checked before the drain, so that whatever the run sent before it ended is received.
        let ended = checked.elapsed() >= LIVENESS_PERIOD && {
            checked = Instant::now();
            !live.is_live()
        };
        if !ended {
            ws.wait_and_process_once_with_timeout(|_| CallbackProgression::Stop, WAIT)
                .map_err(|e| waiting("waiting", &e))?;
        }
        for p in ports {
            p.drain_wakeups()?;
        }
        let drained = Instant::now();
        loop {
            let mut got = 0;
            for p in ports {
                let most = p.drain(clock, &mut records, tracker)?;
                let lost = std::mem::take(&mut tracker.lost);
                got += records.len();
                if let Some(s) = summary.channel_mut(p.channel()) {
                    s.recorded += records.len() as u64;
                    s.lost += lost;
                    if most >= p.channel().limits().subscriber_buffer {
                        s.queue_full += 1;
                    }
                }
                for r in records.drain(..) {
                    tx.send(r).map_err(|_| {
                        TapError::Internal("the tap's writer thread stopped".to_string())
                    })?;
                }
            }
            if got == 0 || drained.elapsed() >= WAIT {
                break;
            }
        }
        if ended {
            break StopReason::RunEnded;
        }
    };
    drop(guards);
    Ok(reason)
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};

    use super::*;
    use crate::encode::decode_slice;
    use crate::info::info_file;
    use smtgps_shared::shape::Shape;
    use smtgps_wire::{
        ControlCommand, Header, Publisher, SlicePublisher, WireNodeBuilder, trajectory_len,
    };

    fn scratch_file(name: &str) -> PathBuf {
        let p =
            std::env::temp_dir().join(format!("smtgps-unit-{name}-{}.mcap", std::process::id()));
        let _ = std::fs::remove_file(&p);
        p
    }

    #[test]
    fn channel_lists_are_parsed_and_unknown_names_listed() {
        let list = |s: &str| s.split(',').map(str::to_string).collect::<Vec<_>>();
        assert_eq!(
            parse_channels(&list("heartbeat,trajectory,heartbeat"), false).unwrap(),
            [Channel::Trajectory, Channel::Heartbeat]
        );
        assert_eq!(parse_channels(&[], true).unwrap(), Channel::ALL);
        let e = parse_channels(&list("trajectory,trajectories"), false).unwrap_err();
        let text = e.to_string();
        assert!(
            text.contains("'trajectories'") && text.contains("policy-linearisation"),
            "{text}"
        );
        assert!(matches!(
            parse_channels(&[], false),
            Err(TapError::Usage(_))
        ));
    }

    #[test]
    fn a_tap_of_a_run_that_is_not_live_says_so_and_leaves_no_file() {
        let out = scratch_file("notlive");
        let opts = TapOptions {
            run: format!("unit-{}-nobody", std::process::id()),
            output: out.clone(),
            channels: Channel::ALL.to_vec(),
            wait: Duration::ZERO,
        };
        let e = tap(&opts, &|| false).unwrap_err();
        let text = e.to_string();
        assert!(
            text.contains("is live on this host") && text.contains("smtgps list"),
            "{text}"
        );
        assert!(!out.exists());
        // An existing output file is refused, not overwritten.
        std::fs::write(&out, b"keep").unwrap();
        let e = tap(&opts, &|| false).unwrap_err();
        assert!(matches!(e, TapError::Exists { .. }), "{e}");
        assert_eq!(std::fs::read(&out).unwrap(), b"keep");
        let _ = std::fs::remove_file(&out);
    }

    /// A stand-in for a run: a supervisor node that creates every channel's services and
    /// publishes on a few of them.
    struct FakeRun {
        task: Publisher<TaskAssignment>,
        control: Publisher<Control>,
        heartbeat: Publisher<Heartbeat>,
        trajectory: SlicePublisher,
        _others: Vec<SlicePublisher>,
        requests: Publisher<RolloutRequest>,
        _node: WireNode,
    }

    const SHAPE: Shape = Shape { t: 4, dx: 2, du: 1 };

    impl FakeRun {
        fn new(run: &str) -> Self {
            let node = WireNodeBuilder::new(run, Role::Supervisor)
                .cleanup_dead_nodes(false)
                .create()
                .unwrap();
            let n = trajectory_len(SHAPE);
            let others = [
                Channel::Dynamics,
                Channel::Controller,
                Channel::Policy,
                Channel::Fisher,
                Channel::PolicyLinearisation,
            ]
            .into_iter()
            .map(|c| node.slice_publisher(c, 5, 8).unwrap())
            .collect();
            FakeRun {
                task: node.publisher(5).unwrap(),
                control: node.publisher(5).unwrap(),
                heartbeat: node.publisher(5).unwrap(),
                trajectory: node.slice_publisher(Channel::Trajectory, 5, n).unwrap(),
                _others: others,
                requests: node.publisher(5).unwrap(),
                _node: node,
            }
        }

        /// Sends heartbeats until one reaches a subscriber (the tap subscribes to heartbeat
        /// last, so then every port of it is open).
        fn wait_for_tap(&self) {
            let deadline = Instant::now() + Duration::from_secs(20);
            let mut seq = 1000;
            while self
                .heartbeat
                .send(Heartbeat {
                    pid: 1,
                    seq,
                    ..Default::default()
                })
                .unwrap()
                == 0
            {
                assert!(Instant::now() < deadline, "the tap never subscribed");
                seq += 1;
                std::thread::sleep(Duration::from_millis(5));
            }
        }

        fn trajectory(&self, sample: u32) -> Vec<f64> {
            let p: Vec<f64> = (0..trajectory_len(SHAPE))
                .map(|i| f64::from(sample) + i as f64 / 3.0)
                .collect();
            let h = Header::new(SHAPE).with_task(0).with_sample(sample);
            self.trajectory.send_parts(h, &[&p]).unwrap();
            p
        }
    }

    fn spawn_tap(
        run: &str,
        out: &Path,
        stop: Arc<AtomicBool>,
    ) -> std::thread::JoinHandle<Result<TapSummary, TapError>> {
        let opts = TapOptions {
            run: run.to_string(),
            output: out.to_path_buf(),
            channels: Channel::ALL.to_vec(),
            wait: Duration::from_secs(20),
        };
        std::thread::spawn(move || tap(&opts, &|| stop.load(Ordering::SeqCst)))
    }

    #[test]
    fn a_tap_records_a_run_until_it_ends_and_counts_missed_heartbeats_and_rollouts() {
        let run = format!("unit-{}-tap-ends", std::process::id());
        let out = scratch_file("ends");
        let fake = FakeRun::new(&run);
        let handle = spawn_tap(&run, &out, Arc::new(AtomicBool::new(false)));
        fake.wait_for_tap();
        fake.task
            .send(TaskAssignment {
                task: 3,
                ..Default::default()
            })
            .unwrap();
        // 21 rollouts asked for, 20 answered: one unanswered.
        fake.requests
            .send(RolloutRequest {
                sample_begin: 0,
                sample_end: 21,
                ..Default::default()
            })
            .unwrap();
        let sent: Vec<Vec<f64>> = (0..20).map(|s| fake.trajectory(s)).collect();
        // Heartbeats 1, 2, then 5: two missed.
        for seq in [1, 2, 5] {
            fake.heartbeat
                .send(Heartbeat {
                    pid: 7,
                    seq,
                    ..Default::default()
                })
                .unwrap();
        }
        fake.control
            .send(Control {
                command: ControlCommand::Shutdown as u32,
                ..Default::default()
            })
            .unwrap();
        // Give the tap time to receive before the publishers (and their messages) go.
        std::thread::sleep(Duration::from_millis(500));
        drop(fake);
        let summary = handle.join().unwrap().unwrap();
        assert_eq!(summary.stopped, StopReason::RunEnded);
        let count = |c: Channel| summary.channels.iter().find(|s| s.channel == c).unwrap();
        assert_eq!(count(Channel::Trajectory).recorded, 20);
        assert_eq!(count(Channel::Task).recorded, 1);
        assert_eq!(count(Channel::Control).recorded, 1);
        assert_eq!(count(Channel::Heartbeat).lost, 2);
        assert_eq!(count(Channel::Trajectory).lost, 1);
        assert_eq!(summary.lost(), 3);
        assert!(summary.epochs.contains(&5), "{:?}", summary.epochs);
        assert!(
            summary.line().contains("the run ended"),
            "{}",
            summary.line()
        );

        let info = info_file(&out).unwrap();
        assert_eq!(info.summary, Ok(()));
        assert_eq!(info.channels.len(), Channel::ALL.len());
        assert_eq!(info.tap_value("lost"), Some("3"));
        assert_eq!(info.messages, summary.recorded());
        let bytes = std::fs::read(&out).unwrap();
        let mut got = Vec::new();
        let mut last_time = 0;
        for m in mcap::MessageStream::new(&bytes).unwrap() {
            let m = m.unwrap();
            assert!(m.log_time >= last_time, "log times go forward");
            last_time = m.log_time;
            // The publish time is the publisher's own stamp, taken before the tap received it.
            assert!(
                m.publish_time > 0 && m.publish_time <= m.log_time,
                "publish {} log {}",
                m.publish_time,
                m.log_time
            );
            if m.channel.topic == format!("smtgps/{run}/trajectory") {
                let (h, p) = decode_slice(&m.data).unwrap();
                assert_eq!(h.run_epoch, 5);
                assert_eq!(h.sample as usize, got.len());
                got.push(p);
            }
        }
        assert_eq!(got, sent);
        let _ = std::fs::remove_file(&out);
    }

    #[test]
    fn a_stopped_tap_finishes_a_readable_file() {
        let run = format!("unit-{}-tap-stop", std::process::id());
        let out = scratch_file("stop");
        let fake = FakeRun::new(&run);
        let stop = Arc::new(AtomicBool::new(false));
        let handle = spawn_tap(&run, &out, stop.clone());
        fake.wait_for_tap();
        for s in 0..5 {
            fake.trajectory(s);
        }
        std::thread::sleep(Duration::from_millis(200));
        stop.store(true, Ordering::SeqCst);
        let summary = handle.join().unwrap().unwrap();
        assert_eq!(summary.stopped, StopReason::Interrupted);
        let info = info_file(&out).unwrap();
        assert_eq!(info.summary, Ok(()));
        assert_eq!(info.tap_value("stopped"), Some("interrupted"));
        let traj = info
            .channels
            .iter()
            .find(|c| c.topic.ends_with("/trajectory"))
            .unwrap();
        assert_eq!(traj.messages, 5);
        drop(fake);
        let _ = std::fs::remove_file(&out);
    }

    /// The services' overflow settings: a subscriber that never reads (a stuck tap) neither
    /// blocks nor fails the publisher, and costs the other subscribers nothing; it loses its
    /// own oldest messages.
    #[test]
    fn a_tap_that_never_reads_neither_blocks_nor_fails_the_publisher() {
        let run = format!("unit-{}-stuck-tap", std::process::id());
        let owner = WireNodeBuilder::new(&run, Role::Sampler)
            .cleanup_dead_nodes(false)
            .create()
            .unwrap();
        let n = trajectory_len(SHAPE);
        let out = owner.slice_publisher(Channel::Trajectory, 1, n).unwrap();
        let fitter = owner
            .slice_subscriber(Channel::Trajectory, Expect::shape(SHAPE))
            .unwrap();
        let tap_node = WireNodeBuilder::new(&run, Role::Tap)
            .cleanup_dead_nodes(false)
            .open_only(true)
            .create()
            .unwrap();
        let stuck = tap_node
            .slice_subscriber(Channel::Trajectory, Expect::any())
            .unwrap();
        let beats = owner.publisher::<Heartbeat>(1).unwrap();
        let stuck_beats = tap_node.subscriber::<Heartbeat>(None).unwrap();
        let capacity = Channel::Trajectory.limits().subscriber_buffer;
        let total = 10 * capacity;
        let start = Instant::now();
        for s in 0..total as u32 {
            let reached = out
                .send_parts(Header::new(SHAPE).with_sample(s), &[&vec![f64::from(s); n]])
                .unwrap();
            assert_eq!(reached, 2, "both subscribers are connected");
            let got = fitter.receive().unwrap().unwrap();
            assert_eq!(
                got.header().sample,
                s,
                "the reading subscriber misses nothing"
            );
            beats
                .send(Heartbeat {
                    seq: u64::from(s),
                    ..Default::default()
                })
                .unwrap();
        }
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "{total} sends took {:?}",
            start.elapsed()
        );
        // The stuck subscriber holds the newest `capacity` messages: the oldest were dropped.
        let mut kept = Vec::new();
        while let Some(m) = stuck.receive().unwrap() {
            kept.push(m.header().sample);
        }
        let expected: Vec<u32> = (total - capacity..total).map(|s| s as u32).collect();
        assert_eq!(kept, expected);
        let mut kept_beats = 0;
        while stuck_beats.receive().unwrap().is_some() {
            kept_beats += 1;
        }
        assert_eq!(kept_beats, Channel::Heartbeat.limits().subscriber_buffer);
    }
}
