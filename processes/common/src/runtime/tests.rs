//! The runtime over real iceoryx2 channels, in this process: a toy handler publishes to itself.

use std::time::{Duration, Instant};

use smtgps_wire::{
    ControlCommand, Header, Heartbeat, Phase, Publisher, Role, SlicePublisher, WireNode,
    trajectory_len,
};

use super::*;

fn shape() -> Shape {
    Shape::new(3, 2, 1)
}
const EPOCH: u64 = 41;

fn run_name(test: &str) -> String {
    format!("t{}-rt-{test}", std::process::id())
}

fn control(command: ControlCommand, task: u32) -> Control {
    Control {
        command: command as u32,
        phase: Phase::LocalOptimisation as u32,
        task,
        ..Default::default()
    }
}

/// What the toy handler saw, in order.
#[derive(Debug, Clone, PartialEq)]
enum Seen {
    Task(u32),
    Control(u32),
    Trajectory(u32),
    Pass,
    Kept(Vec<f64>),
}

/// Declares `inputs`; on start it publishes a control, a task and a trajectory (in that order),
/// and a task of another epoch; it keeps the trajectory and reads it in place on the next pass,
/// then sends a shutdown.
struct Toy {
    inputs: Vec<Source>,
    tasks: Publisher<TaskAssignment>,
    stale_tasks: Publisher<TaskAssignment>,
    control: Publisher<Control>,
    trajectories: SlicePublisher<slice::Trajectory>,
    kept: Option<Received<slice::Trajectory>>,
    seen: Vec<Seen>,
    passes: usize,
}

impl Toy {
    fn new(node: &WireNode, inputs: Vec<Source>) -> Self {
        Toy {
            inputs,
            tasks: node.publisher(EPOCH).unwrap(),
            stale_tasks: node.publisher(EPOCH + 1).unwrap(),
            control: node.publisher(EPOCH).unwrap(),
            trajectories: node.outbox(EPOCH, trajectory_len(shape())).unwrap(),
            kept: None,
            seen: Vec::new(),
            passes: 0,
        }
    }
}

impl Handler for Toy {
    fn inputs(&self) -> Vec<Source> {
        self.inputs.clone()
    }

    fn on_start(&mut self, _hb: &mut Heartbeats) -> Result<(), ProcessError> {
        self.control.send(control(ControlCommand::SetPhase, 5))?;
        self.stale_tasks.send(TaskAssignment {
            task: 99,
            ..Default::default()
        })?;
        self.tasks.send(TaskAssignment {
            task: 7,
            ..Default::default()
        })?;
        let payload: Vec<f64> = (0..trajectory_len(shape()))
            .map(|i| i as f64 * 0.5)
            .collect();
        self.trajectories
            .send_parts(Header::new(shape()).with_task(3), &[&payload])?;
        Ok(())
    }

    fn on_input(&mut self, _hb: &mut Heartbeats, input: Input) -> Result<Flow, ProcessError> {
        match input {
            Input::Task(t) => self.seen.push(Seen::Task(t.task)),
            Input::Control(c) => self.seen.push(Seen::Control(c.task)),
            Input::Trajectory(m) => {
                self.seen.push(Seen::Trajectory(m.header().task));
                self.kept = Some(m);
            }
            other => panic!("not declared: {other:?}"),
        }
        Ok(Flow::Continue)
    }

    fn on_pass(&mut self, _hb: &mut Heartbeats) -> Result<Flow, ProcessError> {
        self.passes += 1;
        if self.seen.is_empty() {
            return Ok(Flow::Continue);
        }
        if !self.seen.contains(&Seen::Pass) {
            self.seen.push(Seen::Pass);
            return Ok(Flow::Continue);
        }
        if let Some(m) = self.kept.take() {
            // Read in place on a later pass: the sample stayed loaned to us.
            self.seen.push(Seen::Kept(m.payload().to_vec()));
            self.control.send(control(ControlCommand::Shutdown, 0))?;
        }
        if self.passes > 200 {
            return Ok(Flow::Stop);
        }
        Ok(Flow::Continue)
    }
}

fn runtime<'a>(node: &'a WireNode, heartbeat: Duration) -> Runtime<'a> {
    Runtime {
        who: "runtime-test",
        node,
        epoch: EPOCH,
        shape: shape(),
        heartbeat,
    }
}

#[test]
fn drains_in_declared_order_keeps_slices_in_place_and_stops_on_shutdown() {
    let payload: Vec<f64> = (0..trajectory_len(shape()))
        .map(|i| i as f64 * 0.5)
        .collect();
    for (name, order) in [
        (
            "order-a",
            vec![Source::Trajectories, Source::Tasks, Source::Control],
        ),
        (
            "order-b",
            vec![Source::Control, Source::Trajectories, Source::Tasks],
        ),
    ] {
        let run = run_name(name);
        let node = WireNode::new(&run, Role::Other).unwrap();
        let mut toy = Toy::new(&node, order.clone());
        let stopped = run_worker(runtime(&node, Duration::from_millis(200)), &mut toy).unwrap();
        assert!(
            matches!(stopped, Stopped::Shutdown(c) if c.command() == Some(ControlCommand::Shutdown)),
            "{stopped:?}"
        );
        assert!(!stopped.restart());
        // The messages in the declared order, not the order sent; the other epoch's task
        // skipped; the shutdown never handed to the handler.
        let want_first: Vec<Seen> = order
            .iter()
            .map(|s| match s {
                Source::Trajectories => Seen::Trajectory(3),
                Source::Tasks => Seen::Task(7),
                Source::Control => Seen::Control(5),
                _ => unreachable!(),
            })
            .collect();
        let mut want = want_first;
        want.push(Seen::Pass);
        want.push(Seen::Kept(payload.clone()));
        assert_eq!(toy.seen, want, "{name}");
    }
}

#[test]
fn a_restart_control_says_restart() {
    struct Restart(Publisher<Control>);
    impl Handler for Restart {
        fn inputs(&self) -> Vec<Source> {
            vec![Source::Control]
        }
        fn on_start(&mut self, _hb: &mut Heartbeats) -> Result<(), ProcessError> {
            self.0.send(control(ControlCommand::Restart, 0))?;
            Ok(())
        }
        fn on_input(&mut self, _: &mut Heartbeats, input: Input) -> Result<Flow, ProcessError> {
            panic!("a restart is not handed over: {input:?}")
        }
    }
    let run = run_name("restart");
    let node = WireNode::new(&run, Role::Other).unwrap();
    let mut h = Restart(node.publisher(EPOCH).unwrap());
    let stopped = run_worker(runtime(&node, Duration::from_millis(200)), &mut h).unwrap();
    assert!(stopped.restart(), "{stopped:?}");
}

/// Counts passes and due heartbeats; stops after `run_for`.
struct Idle {
    started: Instant,
    run_for: Duration,
    passes: usize,
    due: usize,
    /// The heartbeats' states, read while the loop runs (a publisher's samples go with it).
    beats: Option<(smtgps_wire::Subscriber<Heartbeat>, Vec<u32>)>,
}

impl Handler for Idle {
    fn inputs(&self) -> Vec<Source> {
        vec![Source::Tasks]
    }
    fn on_input(&mut self, _: &mut Heartbeats, _: Input) -> Result<Flow, ProcessError> {
        Ok(Flow::Continue)
    }
    fn on_pass(&mut self, _: &mut Heartbeats) -> Result<Flow, ProcessError> {
        self.passes += 1;
        if let Some((beats, states)) = &mut self.beats {
            while let Some(b) = beats.receive()? {
                states.push(b.state);
            }
        }
        Ok(if self.started.elapsed() >= self.run_for {
            Flow::Stop
        } else {
            Flow::Continue
        })
    }
    fn on_heartbeat(&mut self) -> Result<(), ProcessError> {
        self.due += 1;
        Ok(())
    }
}

#[test]
fn an_idle_worker_wakes_once_per_heartbeat_and_beats_each_time() {
    let run = run_name("tick");
    let node = WireNode::new(&run, Role::Other).unwrap();
    let beats = node.subscriber::<Heartbeat>(Some(EPOCH)).unwrap();
    let period = Duration::from_millis(40);
    let mut idle = Idle {
        started: Instant::now(),
        run_for: Duration::from_millis(400),
        passes: 0,
        due: 0,
        beats: Some((beats, Vec::new())),
    };
    let stopped = run_worker(runtime(&node, period), &mut idle).unwrap();
    assert_eq!(stopped, Stopped::Handler);
    // ~10 periods: one wake each (no spin), a heartbeat due on each.
    assert!((8..=12).contains(&idle.passes), "{} passes", idle.passes);
    assert!(
        idle.due + 1 >= idle.passes && idle.due <= idle.passes,
        "{} due of {} passes",
        idle.due,
        idle.passes
    );
    let states = idle.beats.map(|(_, s)| s).unwrap_or_default();
    // The first heartbeat (Idle at the start), then one per period (the last pass's is sent
    // after it was read).
    assert!(
        states.iter().all(|s| *s == ProcessState::Idle as u32),
        "{states:?}"
    );
    assert!(
        (idle.due..=idle.due + 1).contains(&states.len()),
        "{} heartbeats, {} due",
        states.len(),
        idle.due
    );
}

#[test]
fn an_input_declared_twice_is_refused() {
    let run = run_name("twice");
    let node = WireNode::new(&run, Role::Other).unwrap();
    let mut idle = Idle {
        started: Instant::now(),
        run_for: Duration::ZERO,
        passes: 0,
        due: 0,
        beats: None,
    };
    struct Twice<'a>(&'a mut Idle);
    impl Handler for Twice<'_> {
        fn inputs(&self) -> Vec<Source> {
            vec![Source::Tasks, Source::Control, Source::Tasks]
        }
        fn on_input(&mut self, hb: &mut Heartbeats, i: Input) -> Result<Flow, ProcessError> {
            self.0.on_input(hb, i)
        }
    }
    let e = run_worker(
        runtime(&node, Duration::from_millis(40)),
        &mut Twice(&mut idle),
    );
    assert!(matches!(e, Err(ProcessError::Internal(m)) if m.contains("Tasks")));
    assert_eq!(idle.passes, 0);
}
