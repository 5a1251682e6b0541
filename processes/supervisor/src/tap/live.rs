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
//! `smtgps list` shows); once none has, the tap receives what is left and finishes the file.

use std::collections::BTreeSet;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use iceoryx2::prelude::FileDescriptorBased;
use smtgps_shared::wire::{
    Channel, Control, Expect, Heartbeat, MAX_TAPS, Role, RolloutRequest, RunName, SliceSubscriber,
    Subscriber, TaskAssignment, WireError, WireNode, WireNodeBuilder,
};

use super::encode::JsonMessage;
use super::error::TapError;
use super::record::{Record, Recorder};
use super::stats::{HeartbeatGaps, StopReason, TapSummary};

/// How often the tap checks that the run is still live.
const LIVENESS_PERIOD: Duration = Duration::from_millis(200);
/// The longest wait on the channels before the loop comes round (Ctrl-C, liveness).
const WAIT: Duration = Duration::from_millis(50);
/// How long the tap waits for the run's services once the run's processes are live (the
/// supervisor creates them right after its node).
const SERVICES_TIMEOUT: Duration = Duration::from_secs(10);
/// The poll period while waiting for the run or its services.
const POLL: Duration = Duration::from_millis(10);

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

/// The run's live processes: (those other than taps, the taps), as `<role>-<instance>`.
fn run_processes(run: &str) -> (Vec<String>, Vec<String>) {
    let procs = crate::jobs::live_runs().remove(run).unwrap_or_default();
    procs
        .into_iter()
        .map(|p| p.name)
        .partition(|name| !name.starts_with(&format!("{}-", Role::Tap.name())))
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

/// What a drain adds to the summary besides the records.
struct Tally<'a> {
    gaps: &'a mut HeartbeatGaps,
    epochs: &'a mut BTreeSet<u64>,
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

    fn fd(&self) -> &dyn FileDescriptorBased {
        match self {
            Port::Slice(s) => s,
            Port::Task(s) => s,
            Port::Request(s) => s,
            Port::Control(s) => s,
            Port::Heartbeat(s) => s,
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

    /// Receives every waiting message into `out`; returns how many it took off the queue
    /// (rejected ones included).
    fn drain(
        &self,
        clock: &Clock,
        out: &mut Vec<Record>,
        tally: &mut Tally<'_>,
    ) -> Result<usize, WireError> {
        match self {
            Port::Slice(s) => drain_slice(s, clock, out, tally),
            Port::Task(s) => drain_fixed(s, clock, out, tally, |_, _| {}),
            Port::Request(s) => drain_fixed(s, clock, out, tally, |_, _| {}),
            Port::Control(s) => drain_fixed(s, clock, out, tally, |_, _| {}),
            Port::Heartbeat(s) => drain_fixed(s, clock, out, tally, |hb, t| {
                t.lost += t.gaps.see(hb);
            }),
        }
    }
}

fn drain_slice(
    s: &SliceSubscriber,
    clock: &Clock,
    out: &mut Vec<Record>,
    tally: &mut Tally<'_>,
) -> Result<usize, WireError> {
    let mut n = 0;
    loop {
        match s.receive() {
            Ok(Some(m)) => {
                n += 1;
                tally.epochs.insert(m.header().run_epoch);
                out.push(Record::slice(
                    s.channel(),
                    m.header(),
                    m.payload(),
                    clock.now_ns(),
                ));
            }
            Ok(None) => return Ok(n),
            // Counted in the subscriber's rejections.
            Err(e) if e.is_rejection() => n += 1,
            Err(e) => return Err(e),
        }
    }
}

fn drain_fixed<M: JsonMessage>(
    s: &Subscriber<M>,
    clock: &Clock,
    out: &mut Vec<Record>,
    tally: &mut Tally<'_>,
    mut seen: impl FnMut(&M, &mut Tally<'_>),
) -> Result<usize, WireError> {
    let mut n = 0;
    loop {
        match s.receive() {
            Ok(Some(m)) => {
                n += 1;
                tally.epochs.insert(m.stamp().run_epoch);
                seen(&m, tally);
                out.push(Record::fixed(&m, clock.now_ns()));
            }
            Ok(None) => return Ok(n),
            Err(e) if e.is_rejection() => n += 1,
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

/// Waits (up to `wait`) for a live process of `run` other than a tap; returns the live taps.
fn wait_for_run(
    run: &str,
    wait: Duration,
    stop: &dyn Fn() -> bool,
) -> Result<Vec<String>, TapError> {
    let deadline = Instant::now() + wait;
    loop {
        let (procs, taps) = run_processes(run);
        if !procs.is_empty() {
            return Ok(taps);
        }
        if stop() || Instant::now() >= deadline {
            return Err(TapError::NotLive {
                run: run.to_string(),
            });
        }
        std::thread::sleep(POLL);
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
                    if Instant::now() < deadline
                        && !stop()
                        && !run_processes(&run).0.is_empty() =>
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
    let run = RunName::new(&opts.run)?;
    if opts.channels.is_empty() {
        return Err(TapError::Usage("no channel to record".to_string()));
    }
    let file = create_output(&opts.output)?;
    let name = opts.output.display().to_string();
    let started = wait_for_run(run.as_str(), opts.wait, stop)
        .and_then(|taps| free_instance(run.as_str(), &taps))
        .and_then(|instance| {
            let node = WireNodeBuilder::new(run.as_str(), Role::Tap)
                .instance(instance)
                .cleanup_dead_nodes(false)
                .open_only(true)
                .create()?;
            let ports = open_ports(&node, &opts.channels, stop)?;
            let recorder = Recorder::new(BufWriter::new(file), &name, &run, &opts.channels)?;
            Ok((node, ports, recorder))
        });
    let (node, ports, recorder) = match started {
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

    let mut epochs = BTreeSet::new();
    let looped = receive_loop(&ports, &clock, &tx, &mut summary, &mut epochs, stop);
    drop(tx);
    summary.epochs = epochs;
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
fn receive_loop(
    ports: &[Port],
    clock: &Clock,
    tx: &mpsc::Sender<Record>,
    summary: &mut TapSummary,
    epochs: &mut BTreeSet<u64>,
    stop: &dyn Fn() -> bool,
) -> Result<StopReason, TapError> {
    let run = summary.run.clone();
    let fds: Vec<&dyn FileDescriptorBased> = ports.iter().map(Port::fd).collect();
    let mut gaps = HeartbeatGaps::default();
    let mut records = Vec::new();
    let mut checked = Instant::now();
    let reason = loop {
        if stop() {
            break StopReason::Interrupted;
        }
        // Checked before the drain, so that whatever the run sent before it ended is received.
        let ended = checked.elapsed() >= LIVENESS_PERIOD && {
            checked = Instant::now();
            run_processes(&run).0.is_empty()
        };
        if !ended {
            smtgps_process::wait_any(&fds, WAIT)?;
        }
        for p in ports {
            p.drain_wakeups()?;
        }
        for p in ports {
            let mut tally = Tally {
                gaps: &mut gaps,
                epochs: &mut *epochs,
                lost: 0,
            };
            let n = p.drain(clock, &mut records, &mut tally)?;
            let lost = tally.lost;
            if let Some(s) = summary.channel_mut(p.channel()) {
                s.recorded += records.len() as u64;
                s.lost += lost;
                if n >= p.channel().limits().subscriber_buffer {
                    s.queue_full += 1;
                }
            }
            for r in records.drain(..) {
                tx.send(r).map_err(|_| {
                    TapError::Internal("the tap's writer thread stopped".to_string())
                })?;
            }
        }
        if ended {
            break StopReason::RunEnded;
        }
    };
    Ok(reason)
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};

    use super::*;
    use crate::tap::encode::decode_slice;
    use crate::tap::info::info_file;
    use smtgps_shared::shape::Shape;
    use smtgps_shared::wire::{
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
        _requests: Publisher<RolloutRequest>,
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
                _requests: node.publisher(5).unwrap(),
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
    fn a_tap_records_a_run_until_it_ends_and_counts_missed_heartbeats() {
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
        assert_eq!(summary.lost(), 2);
        assert!(summary.epochs.contains(&5), "{:?}", summary.epochs);
        assert!(
            summary.line().contains("the run ended"),
            "{}",
            summary.line()
        );

        let info = info_file(&out).unwrap();
        assert_eq!(info.summary, Ok(()));
        assert_eq!(info.channels.len(), Channel::ALL.len());
        assert_eq!(info.tap_value("lost"), Some("2"));
        assert_eq!(info.messages, summary.recorded());
        let bytes = std::fs::read(&out).unwrap();
        let mut got = Vec::new();
        let mut last_time = 0;
        for m in mcap::MessageStream::new(&bytes).unwrap() {
            let m = m.unwrap();
            assert!(m.log_time >= last_time, "log times go forward");
            last_time = m.log_time;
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
