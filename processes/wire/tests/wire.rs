//! The wire layer through real iceoryx2 channels: round trips read in place, rejected messages,
//! capacity for samplers and taps, event wake-ups, stale services of killed processes, run
//! isolation, and Ctrl-C.
//!
//! Every test uses its own run name (process id + test name), so parallel tests and repeated
//! runs never share a service; every wait is bounded. Tests that need a second process re-run
//! this test binary with `SMTGPS_WIRE_CHILD` set, selecting [`child_entry`]'s mode.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use smtgps_shared::local::controller::LinearGaussianController;
use smtgps_shared::local::trajectory::Trajectory;
use smtgps_shared::model::dynamics::LinearGaussianDynamics;
use smtgps_shared::shape::Shape;
use smtgps_wire::{
    Channel, Control, ControlCommand, CopyIn, Expect, FixedMessage, Header, Heartbeat,
    MAX_SAMPLERS, MAX_TAPS, MessageKind, Phase, Received, Role, RolloutRequest, SCHEMA_VERSION,
    SliceSubscriber, Status, Subscriber, TaskAssignment, WireError, WireNode, WireNodeBuilder,
};

const SHAPE: Shape = Shape {
    t: 10,
    dx: 3,
    du: 2,
};
const EPOCH: u64 = 0x5eed_0001;
const WAIT: Duration = Duration::from_secs(5);
const CHILD_ENV: &str = "SMTGPS_WIRE_CHILD";

fn run_name(test: &str) -> String {
    format!("t{}-{}", std::process::id(), test)
}

fn node(run: &str, role: Role) -> WireNode {
    WireNode::new(run, role).expect("node")
}

/// Deterministic arbitrary bit patterns (NaNs, infinities, subnormals, -0.0 included).
fn bits(seed: u64, n: usize) -> Vec<f64> {
    let mut s = seed;
    (0..n)
        .map(|_| {
            s = s.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = s;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            f64::from_bits(z ^ (z >> 31))
        })
        .collect()
}

fn same_bits(a: &[f64], b: &[f64]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

/// True if `p` lies in a mapping of a `/dev/shm` file (an iceoryx2 data segment), read from
/// `/proc/self/maps`: the payload is read where the publisher wrote it, not from a copy.
fn in_shared_memory(p: *const f64) -> bool {
    let addr = p as usize;
    let maps = std::fs::read_to_string("/proc/self/maps").expect("/proc/self/maps");
    maps.lines().any(|line| {
        let mut f = line.split_whitespace();
        let range = f.next().unwrap_or("");
        let path = f.nth(4).unwrap_or("");
        let mut ends = range.split('-');
        let lo = usize::from_str_radix(ends.next().unwrap_or(""), 16).unwrap_or(usize::MAX);
        let hi = usize::from_str_radix(ends.next().unwrap_or(""), 16).unwrap_or(0);
        path.starts_with("/dev/shm/") && lo <= addr && addr < hi
    })
}

fn receive_one(sub: &SliceSubscriber) -> Received {
    sub.receive_timeout(WAIT)
        .expect("receive")
        .expect("a message within the timeout")
}

/// The next message of `sub`, checked: a header as [`header`]`(task, sample)` gives, stamped
/// for `channel` with a payload of `len`, and the payload inside a shared-memory mapping.
fn receive_checked(
    sub: &SliceSubscriber,
    channel: Channel,
    len: usize,
    task: u32,
    sample: u32,
) -> Received {
    let m = receive_one(sub);
    check_header(m.header(), channel, len, task, sample);
    assert!(in_shared_memory(m.payload().as_ptr()));
    m
}

fn trajectory(seed: u64) -> Trajectory {
    Trajectory {
        shape: SHAPE,
        xs: bits(seed, SHAPE.t * SHAPE.dx),
        us: bits(seed + 1, SHAPE.t * SHAPE.du),
        costs: bits(seed + 2, SHAPE.t),
    }
}

fn controller(seed: u64) -> LinearGaussianController {
    let (t, dx, du) = (SHAPE.t, SHAPE.dx, SHAPE.du);
    LinearGaussianController {
        shape: SHAPE,
        gain: bits(seed, t * du * dx),
        bias: bits(seed + 1, t * du),
        covar: bits(seed + 2, t * du * du),
        chol_covar: bits(seed + 3, t * du * du),
        inv_covar: bits(seed + 4, t * du * du),
    }
}

fn dynamics(seed: u64) -> LinearGaussianDynamics {
    let (t, dx, n) = (SHAPE.t, SHAPE.dx, SHAPE.n());
    LinearGaussianDynamics {
        shape: SHAPE,
        fm: bits(seed, t * dx * n),
        fv: bits(seed + 1, t * dx),
        dynsig: bits(seed + 2, t * dx * dx),
        x0mu: bits(seed + 3, dx),
        x0sigma: bits(seed + 4, dx * dx),
    }
}

fn check_header(h: &Header, channel: Channel, len: usize, task: u32, sample: u32) {
    assert_eq!(h.schema_version, SCHEMA_VERSION);
    assert_eq!(h.message_kind(), Some(channel.kind()));
    assert_eq!(h.run_epoch, EPOCH);
    assert_eq!((h.task, h.iteration, h.sample), (task, 7, sample));
    assert_eq!(
        (h.producer, h.condition, h.flags),
        (3, 2, smtgps_wire::FLAG_NOISELESS)
    );
    assert_eq!(h.status(), Some(Status::Ok));
    assert_eq!(h.shape(), SHAPE);
    assert_eq!(h.len, len as u64);
}

fn header(task: u32, sample: u32) -> Header {
    Header::new(SHAPE)
        .with_task(task)
        .with_iteration(7)
        .with_sample(sample)
        .with_producer(3)
        .with_condition(2)
        .with_flags(smtgps_wire::FLAG_NOISELESS)
}

/// Each big payload through its real channel, publisher and subscriber on two nodes: bitwise
/// equal, header intact, payload read inside a shared-memory mapping. The receive side has no
/// buffer of its own: `Received::payload` and the split views borrow the sample (the API has no
/// owned copy until `to_owned` / `write_into` is called).
#[test]
fn big_payloads_round_trip_bitwise_in_place() {
    let run = run_name("roundtrip");
    let tx = node(&run, Role::Other);
    let rx = node(&run, Role::Other);
    let expect = Expect::shape(SHAPE).with_run_epoch(EPOCH);

    // trajectory: written in place into the loan
    let p = tx
        .slice_publisher(
            Channel::Trajectory,
            EPOCH,
            smtgps_wire::trajectory_len(SHAPE),
        )
        .unwrap();
    let s = rx.slice_subscriber(Channel::Trajectory, expect).unwrap();
    let tr = trajectory(1);
    let mut loan = p
        .loan(header(1, 4), smtgps_wire::trajectory_len(SHAPE))
        .unwrap();
    assert!(in_shared_memory(loan.payload().as_ptr()));
    loan.trajectory_mut().unwrap().copy_from(&tr).unwrap();
    assert_eq!(loan.send().unwrap(), 1);
    let m = receive_checked(
        &s,
        Channel::Trajectory,
        smtgps_wire::trajectory_len(SHAPE),
        1,
        4,
    );
    let v = m.trajectory().unwrap();
    assert!(same_bits(v.xs, &tr.xs) && same_bits(v.us, &tr.us) && same_bits(v.costs, &tr.costs));
    assert_eq!(v.xs.as_ptr(), m.payload().as_ptr());
    let mut back = trajectory(99);
    v.write_into(&mut back);
    assert!(same_bits(&back.xs, &tr.xs) && back.shape == SHAPE);
    drop(m);
    // and the owned path (one memcpy per field)
    p.send_trajectory(header(1, 5), &tr).unwrap();
    let m = receive_one(&s);
    let o = m.trajectory().unwrap().to_owned();
    assert!(same_bits(&o.xs, &tr.xs) && same_bits(&o.us, &tr.us) && same_bits(&o.costs, &tr.costs));

    // controller, and the policy linearisation in the same layout
    for channel in [Channel::Controller, Channel::PolicyLinearisation] {
        let p = tx
            .slice_publisher(channel, EPOCH, smtgps_wire::controller_len(SHAPE))
            .unwrap();
        let s = rx.slice_subscriber(channel, expect).unwrap();
        let c = controller(10);
        p.send_controller(header(2, 0), &c).unwrap();
        let m = receive_checked(&s, channel, smtgps_wire::controller_len(SHAPE), 2, 0);
        let v = m.controller().unwrap();
        assert!(same_bits(v.gain, &c.gain) && same_bits(v.bias, &c.bias));
        assert!(same_bits(v.covar, &c.covar) && same_bits(v.chol_covar, &c.chol_covar));
        assert!(same_bits(v.inv_covar, &c.inv_covar));
    }

    // dynamics
    let p = tx
        .slice_publisher(Channel::Dynamics, EPOCH, smtgps_wire::dynamics_len(SHAPE))
        .unwrap();
    let s = rx.slice_subscriber(Channel::Dynamics, expect).unwrap();
    let d = dynamics(20);
    p.send_dynamics(header(3, 0), &d).unwrap();
    let m = receive_checked(
        &s,
        Channel::Dynamics,
        smtgps_wire::dynamics_len(SHAPE),
        3,
        0,
    );
    let v = m.dynamics().unwrap();
    assert!(same_bits(v.fm, &d.fm) && same_bits(v.fv, &d.fv) && same_bits(v.dynsig, &d.dynsig));
    assert!(same_bits(v.x0mu, &d.x0mu) && same_bits(v.x0sigma, &d.x0sigma));
    assert_eq!(v.to_owned().fm.len(), d.fm.len());

    // policy θ and Fisher diag F: vectors of a length given in the header
    let theta = bits(30, 10_301);
    for channel in [Channel::Policy, Channel::Fisher] {
        let p = tx.slice_publisher(channel, EPOCH, 16).unwrap(); // grows past 16
        let s = rx
            .slice_subscriber(channel, expect.with_vector_len(theta.len()))
            .unwrap();
        p.send_vector(header(4, 0), &theta).unwrap();
        let m = receive_checked(&s, channel, theta.len(), 4, 0);
        assert!(same_bits(m.vector().unwrap(), &theta));
        assert!(matches!(
            m.trajectory(),
            Err(WireError::PayloadClass { .. })
        ));
    }
    assert_eq!(s.rejected(), 0);
}

/// Wrong schema version, kind, epoch, dimensions or length: refused with the named error,
/// counted per reason, and the next good message still comes through.
#[test]
fn bad_messages_are_rejected_named_counted_and_skipped() {
    let run = run_name("reject");
    let tx = node(&run, Role::Other);
    let rx = node(&run, Role::Other);
    let n = smtgps_wire::trajectory_len(SHAPE);
    let p = tx.slice_publisher(Channel::Trajectory, EPOCH, n).unwrap();
    let s = rx
        .slice_subscriber(
            Channel::Trajectory,
            Expect::shape(SHAPE).with_run_epoch(EPOCH),
        )
        .unwrap();
    let good = {
        let mut h = header(0, 0);
        h.schema_version = SCHEMA_VERSION;
        h.kind = MessageKind::Trajectory.as_u32();
        h.run_epoch = EPOCH;
        h.len = n as u64;
        h
    };
    let payload = bits(5, n);
    let cases = rejected_cases(good, &payload);
    for (h, data) in &cases {
        p.send_raw(*h, data).unwrap();
    }
    p.send_raw(Header { sample: 42, ..good }, &payload).unwrap();
    let (errors, received) = receive_past_rejections(&s);
    check_rejection_errors(&errors, cases.len());
    let r = s.rejections();
    assert_eq!(
        (
            r.schema_version,
            r.kind,
            r.run_epoch,
            r.dimensions,
            r.length
        ),
        (1, 1, 1, 1, 2)
    );
    assert_eq!(s.rejected(), 6);
    let m = received.expect("the good message after the bad ones");
    assert_eq!(m.header().sample, 42);
    assert!(same_bits(m.payload(), &payload));

    // A publisher refuses to send a length that does not fit its header's dimensions.
    assert!(matches!(
        p.loan(header(0, 0), n + 1),
        Err(WireError::Length { .. })
    ));

    check_fixed_message_rejection(&tx, &rx);
}

/// One bad trajectory message per reason, made from the `good` header and its `payload`:
/// schema version, kind, run epoch, dimensions, and a length one too long and one too short.
fn rejected_cases(good: Header, payload: &[f64]) -> Vec<(Header, Vec<f64>)> {
    let n = payload.len();
    let other = Shape::new(SHAPE.t, SHAPE.dx + 1, SHAPE.du);
    vec![
        (
            Header {
                schema_version: SCHEMA_VERSION + 1,
                ..good
            },
            payload.to_vec(),
        ),
        (
            Header {
                kind: MessageKind::Controller.as_u32(),
                ..good
            },
            payload.to_vec(),
        ),
        (
            Header {
                run_epoch: EPOCH - 1,
                ..good
            },
            payload.to_vec(),
        ),
        (
            Header {
                len: smtgps_wire::trajectory_len(other) as u64,
                ..good.with_shape(other)
            },
            bits(6, smtgps_wire::trajectory_len(other)),
        ),
        (
            Header {
                len: n as u64 + 1,
                ..good
            },
            payload.to_vec(),
        ),
        (
            Header {
                len: (n - 1) as u64,
                ..good
            },
            payload[1..].to_vec(),
        ),
    ]
}

/// Receives from `s` until the first good message (bounded by `WAIT`), checking every error
/// on the way is a rejection; returns (the errors, the good message).
fn receive_past_rejections(s: &SliceSubscriber) -> (Vec<WireError>, Option<Received>) {
    let mut errors = Vec::new();
    let mut received = None;
    let deadline = Instant::now() + WAIT;
    while received.is_none() && Instant::now() < deadline {
        if !s.wait(Duration::from_millis(200)).unwrap() {
            continue;
        }
        match s.receive() {
            Ok(Some(m)) => received = Some(m),
            Ok(None) => {}
            Err(e) => {
                assert!(e.is_rejection(), "{e}");
                errors.push(e);
            }
        }
    }
    (errors, received)
}

/// Checks the errors of [`rejected_cases`] name their reasons, in order, one per case.
fn check_rejection_errors(errors: &[WireError], cases: usize) {
    assert!(
        matches!(errors[0], WireError::SchemaVersion { got, expected, .. } if got == SCHEMA_VERSION + 1 && expected == SCHEMA_VERSION)
    );
    assert!(errors[0].to_string().contains("use another run name"));
    assert!(matches!(
        errors[1],
        WireError::Kind {
            got: 18,
            expected: MessageKind::Trajectory,
            ..
        }
    ));
    assert!(matches!(errors[2], WireError::RunEpoch { got, .. } if got == EPOCH - 1));
    assert!(matches!(
        errors[3],
        WireError::Dimensions {
            got: (10, 4, 2),
            expected: (10, 3, 2),
            ..
        }
    ));
    assert!(matches!(errors[4], WireError::Length { .. }));
    assert!(matches!(errors[5], WireError::Length { .. }));
    assert_eq!(errors.len(), cases);
}

/// Fixed-size messages: the same checks on their stamp (a bad schema version is refused and
/// counted, and the next good message still comes through).
fn check_fixed_message_rejection(tx: &WireNode, rx: &WireNode) {
    let tp = tx.publisher::<TaskAssignment>(EPOCH).unwrap();
    let ts = rx.subscriber::<TaskAssignment>(Some(EPOCH)).unwrap();
    let mut bad = TaskAssignment {
        task: 1,
        ..Default::default()
    };
    bad.stamp.schema_version = SCHEMA_VERSION + 7;
    bad.stamp.kind = TaskAssignment::KIND.as_u32();
    bad.stamp.run_epoch = EPOCH;
    tp.send_raw(bad, true).unwrap();
    tp.send(TaskAssignment {
        task: 2,
        ..Default::default()
    })
    .unwrap();
    let mut got = None;
    let deadline = Instant::now() + WAIT;
    while got.is_none() && Instant::now() < deadline {
        match ts.receive_timeout(Duration::from_millis(200)) {
            Ok(m) => got = m,
            Err(WireError::SchemaVersion { got, .. }) => assert_eq!(got, SCHEMA_VERSION + 7),
            Err(e) => panic!("{e}"),
        }
    }
    assert_eq!(got.map(|m| m.task), Some(2));
    assert_eq!(ts.rejections().schema_version, 1);
}

/// A service created by binaries of another schema is refused when opened, with an error that
/// says what to do.
#[test]
fn service_of_another_schema_is_refused() {
    use iceoryx2::prelude::*;
    use iceoryx2::service::attribute::{AttributeKey, AttributeSpecifier, AttributeValue};
    let run = run_name("schema");
    let n = node(&run, Role::Other);
    let name = ServiceName::new(&format!("smtgps/{run}/dynamics")).unwrap();
    let attrs = AttributeSpecifier::new()
        .define(
            &AttributeKey::try_from(smtgps_wire::service::SCHEMA_ATTRIBUTE).unwrap(),
            &AttributeValue::try_from("999").unwrap(),
        )
        .unwrap();
    let _foreign = n
        .node()
        .service_builder(&name)
        .publish_subscribe::<[f64]>()
        .user_header::<Header>()
        .create_with_attributes(&attrs)
        .unwrap();
    let e = n
        .slice_subscriber(Channel::Dynamics, Expect::shape(SHAPE))
        .unwrap_err();
    assert!(
        matches!(&e, WireError::ServiceSchema { got: Some(999), expected, .. } if *expected == SCHEMA_VERSION),
        "{e}"
    );
    let text = e.to_string();
    assert!(
        text.contains("schema 999") && text.contains("use another run name"),
        "{text}"
    );
}

/// The fixed processes, MAX_SAMPLERS (≥ 8) samplers and MAX_TAPS (4) taps, each its own node
/// with the ports its role has, plus every tap on every channel: all ports open, and every
/// message reaches every subscriber.
#[test]
fn samplers_and_taps_fit_on_every_channel() {
    const { assert!(MAX_SAMPLERS >= 8 && MAX_TAPS >= 4) };
    let run = run_name("capacity");
    let expect = Expect::shape(SHAPE).with_run_epoch(EPOCH);
    let nodes = |role: Role, count: usize| -> Vec<WireNode> {
        (0..count)
            .map(|i| {
                WireNodeBuilder::new(&run, role)
                    .instance(i as u32)
                    .create()
                    .unwrap()
            })
            .collect()
    };
    let sup = node(&run, Role::Supervisor);
    let fit = node(&run, Role::DynamicsFitter);
    let ilqr = node(&run, Role::Ilqr);
    let ewc = node(&run, Role::EwcLearner);
    let samplers = nodes(Role::Sampler, MAX_SAMPLERS);
    let taps = nodes(Role::Tap, MAX_TAPS);
    let fixed = [&sup, &fit, &ilqr, &ewc];

    // subscribers, by channel
    let slice_subs = slice_subscribers(fixed, &samplers, &taps, expect);
    let subs = fixed_subscribers(fixed, &samplers, &taps);

    // publishers
    let traj_pubs: Vec<_> = samplers
        .iter()
        .map(|s| {
            s.slice_publisher(
                Channel::Trajectory,
                EPOCH,
                smtgps_wire::trajectory_len(SHAPE),
            )
            .unwrap()
        })
        .collect();
    let heartbeat_pubs: Vec<_> = fixed
        .iter()
        .copied()
        .chain(samplers.iter())
        .map(|n| n.publisher::<Heartbeat>(EPOCH).unwrap())
        .collect();
    let dyn_pub = fit.slice_publisher(Channel::Dynamics, EPOCH, 1).unwrap();
    let ctl_pub = ilqr.slice_publisher(Channel::Controller, EPOCH, 1).unwrap();
    let pol_pub = ewc.slice_publisher(Channel::Policy, EPOCH, 1).unwrap();
    let fis_pub = ewc.slice_publisher(Channel::Fisher, EPOCH, 1).unwrap();
    let lin_pub = ewc
        .slice_publisher(Channel::PolicyLinearisation, EPOCH, 1)
        .unwrap();
    let task_pub = sup.publisher::<TaskAssignment>(EPOCH).unwrap();
    let req_pub = sup.publisher::<RolloutRequest>(EPOCH).unwrap();
    let ctl_msg_pub = sup.publisher::<Control>(EPOCH).unwrap();

    // one message from every publisher
    for (i, p) in traj_pubs.iter().enumerate() {
        p.send_trajectory(header(0, i as u32), &trajectory(i as u64))
            .unwrap();
    }
    for (i, p) in heartbeat_pubs.iter().enumerate() {
        p.send(Heartbeat {
            pid: std::process::id(),
            seq: i as u64,
            ..Default::default()
        })
        .unwrap();
    }
    dyn_pub.send_dynamics(header(0, 0), &dynamics(1)).unwrap();
    ctl_pub
        .send_controller(header(0, 0), &controller(1))
        .unwrap();
    pol_pub.send_vector(header(0, 0), &bits(1, 100)).unwrap();
    fis_pub.send_vector(header(0, 0), &bits(2, 100)).unwrap();
    lin_pub
        .send_controller(header(0, 0), &controller(2))
        .unwrap();
    task_pub.send(TaskAssignment::default()).unwrap();
    req_pub
        .send(RolloutRequest {
            sample_end: 5,
            sampler: smtgps_wire::ANY_SAMPLER,
            ..Default::default()
        })
        .unwrap();
    ctl_msg_pub
        .send(Control {
            command: ControlCommand::SetPhase as u32,
            phase: Phase::LocalOptimisation as u32,
            ..Default::default()
        })
        .unwrap();

    drain_slices(&slice_subs);
    drain_all(&subs.task, 1);
    drain_all(&subs.control, 1);
    drain_all(&subs.request, 1);
    drain_all(&subs.heartbeat, heartbeat_pubs.len());
}

/// The slice subscribers of every role's node (`fixed` = supervisor, fitter, iLQR, learner),
/// each tap on every slice channel, by channel.
fn slice_subscribers(
    fixed: [&WireNode; 4],
    samplers: &[WireNode],
    taps: &[WireNode],
    expect: Expect,
) -> Vec<(Channel, SliceSubscriber)> {
    let [sup, fit, ilqr, ewc] = fixed;
    let mut slice_subs: Vec<(Channel, SliceSubscriber)> = Vec::new();
    let mut add = |n: &WireNode, c: Channel| {
        slice_subs.push((c, n.slice_subscriber(c, expect).unwrap()));
    };
    add(sup, Channel::Trajectory);
    add(sup, Channel::Policy);
    add(sup, Channel::Fisher);
    add(fit, Channel::Trajectory);
    add(ilqr, Channel::Dynamics);
    add(ilqr, Channel::PolicyLinearisation);
    add(ewc, Channel::Trajectory);
    add(ewc, Channel::Controller);
    for s in samplers {
        add(s, Channel::Controller);
        add(s, Channel::Policy);
    }
    for t in taps {
        for c in Channel::ALL {
            if c.payload() == smtgps_wire::PayloadClass::Slice {
                add(t, c);
            }
        }
    }
    slice_subs
}

/// The fixed-size messages' subscribers of every node, by message.
struct FixedSubscribers {
    task: Vec<Subscriber<TaskAssignment>>,
    request: Vec<Subscriber<RolloutRequest>>,
    control: Vec<Subscriber<Control>>,
    heartbeat: Vec<Subscriber<Heartbeat>>,
}

/// Task and control subscribers on every node, rollout requests on samplers and taps,
/// heartbeats on the supervisor and the taps.
fn fixed_subscribers(
    fixed: [&WireNode; 4],
    samplers: &[WireNode],
    taps: &[WireNode],
) -> FixedSubscribers {
    let sup = fixed[0];
    let mut task_subs: Vec<Subscriber<TaskAssignment>> = Vec::new();
    let mut request_subs: Vec<Subscriber<RolloutRequest>> = Vec::new();
    let mut control_subs: Vec<Subscriber<Control>> = Vec::new();
    let mut heartbeat_subs: Vec<Subscriber<Heartbeat>> = Vec::new();
    for n in fixed
        .iter()
        .copied()
        .chain(samplers.iter())
        .chain(taps.iter())
    {
        task_subs.push(n.subscriber(Some(EPOCH)).unwrap());
        control_subs.push(n.subscriber(Some(EPOCH)).unwrap());
    }
    for n in samplers.iter().chain(taps.iter()) {
        request_subs.push(n.subscriber(Some(EPOCH)).unwrap());
    }
    heartbeat_subs.push(sup.subscriber(Some(EPOCH)).unwrap());
    for t in taps {
        heartbeat_subs.push(t.subscriber(Some(EPOCH)).unwrap());
    }
    FixedSubscribers {
        task: task_subs,
        request: request_subs,
        control: control_subs,
        heartbeat: heartbeat_subs,
    }
}

/// Checks every slice subscriber receives its messages (one per sampler on the trajectory
/// channel, one elsewhere) and nothing more.
fn drain_slices(slice_subs: &[(Channel, SliceSubscriber)]) {
    for (c, s) in slice_subs {
        let want = if *c == Channel::Trajectory {
            MAX_SAMPLERS
        } else {
            1
        };
        let mut got = 0;
        while got < want {
            receive_one(s);
            got += 1;
        }
        assert!(s.receive().unwrap().is_none(), "{c}");
    }
}

/// Checks every subscriber of `subs` receives `want` messages, none rejected.
fn drain_all<M: FixedMessage>(subs: &[Subscriber<M>], want: usize) {
    for s in subs {
        for _ in 0..want {
            s.receive_timeout(WAIT).unwrap().expect("message");
        }
        assert_eq!(s.rejected(), 0);
    }
}

/// `wait` sleeps on the event service until a message sent from another thread (another node)
/// arrives, and times out cleanly — using (almost) no CPU meanwhile.
#[test]
fn wait_wakes_on_send_and_times_out_without_spinning() {
    let run = run_name("wait");
    let rx = node(&run, Role::Other);
    let s = rx
        .slice_subscriber(Channel::Policy, Expect::shape(SHAPE))
        .unwrap();
    let t_run = run.clone();
    let sender = std::thread::spawn(move || {
        let tx = node(&t_run, Role::Other);
        let p = tx.slice_publisher(Channel::Policy, EPOCH, 8).unwrap();
        std::thread::sleep(Duration::from_millis(300));
        p.send_vector(header(0, 0), &[1.0, 2.0]).unwrap();
        // keep the publisher (and its data segment) until the sample has been read
        std::thread::sleep(Duration::from_millis(500));
    });
    let start = Instant::now();
    assert!(
        s.wait(Duration::from_secs(10)).unwrap(),
        "woken by the send"
    );
    let woke = start.elapsed();
    assert!(
        woke >= Duration::from_millis(250) && woke < Duration::from_secs(5),
        "{woke:?}"
    );
    assert_eq!(receive_one(&s).payload(), &[1.0, 2.0]);
    sender.join().unwrap();

    let cpu0 = thread_cpu_ticks();
    let start = Instant::now();
    assert!(
        !s.wait(Duration::from_millis(600)).unwrap(),
        "nothing was sent"
    );
    let waited = start.elapsed();
    assert!(
        waited >= Duration::from_millis(590) && waited < Duration::from_secs(3),
        "{waited:?}"
    );
    if let (Some(a), Some(b)) = (cpu0, thread_cpu_ticks()) {
        // 600 ms of spinning would be ≈ 60 ticks
        assert!(b - a <= 10, "wait used {} ticks of CPU", b - a);
    }
    assert!(s.receive().unwrap().is_none());
}

/// User + system CPU time of the calling thread in clock ticks (Linux).
fn thread_cpu_ticks() -> Option<u64> {
    let stat = std::fs::read_to_string("/proc/thread-self/stat").ok()?;
    let rest = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    Some(f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?)
}

/// A wait set multiplexes several channels (the subscribers expose the listener's descriptor).
#[test]
fn waitset_wakes_on_the_right_channel() {
    use iceoryx2::prelude::CallbackProgression;
    let run = run_name("waitset");
    let rx = node(&run, Role::Other);
    let a = rx
        .slice_subscriber(Channel::Policy, Expect::shape(SHAPE))
        .unwrap();
    let b = rx.subscriber::<Control>(None).unwrap();
    let tx = node(&run, Role::Other);
    let p = tx.publisher::<Control>(EPOCH).unwrap();
    let ws = smtgps_wire::waitset().unwrap();
    let ga = ws.attach_notification(&a).unwrap();
    let gb = ws.attach_notification(&b).unwrap();
    p.send(Control {
        command: ControlCommand::Shutdown as u32,
        ..Default::default()
    })
    .unwrap();
    let mut hits = (0, 0);
    ws.wait_and_process_once_with_timeout(
        |id| {
            if id.has_event_from(&ga) {
                hits.0 += 1;
            }
            if id.has_event_from(&gb) {
                hits.1 += 1;
            }
            CallbackProgression::Continue
        },
        WAIT,
    )
    .unwrap();
    assert_eq!(hits, (0, 1));
    let m = b.receive().unwrap().expect("control message");
    assert_eq!(
        ControlCommand::from_u32(m.command),
        Some(ControlCommand::Shutdown)
    );
    b.drain_wakeups().unwrap();
}

/// Two run names never see each other's messages.
#[test]
fn runs_are_isolated() {
    let run_a = run_name("iso-a");
    let run_b = run_name("iso-b");
    let a_tx = node(&run_a, Role::Other);
    let a_rx = node(&run_a, Role::Other);
    let b_rx = node(&run_b, Role::Other);
    let p = a_tx.slice_publisher(Channel::Policy, EPOCH, 4).unwrap();
    let sa = a_rx
        .slice_subscriber(Channel::Policy, Expect::any())
        .unwrap();
    let sb = b_rx
        .slice_subscriber(Channel::Policy, Expect::any())
        .unwrap();
    let ta = a_rx.subscriber::<TaskAssignment>(None).unwrap();
    let tb = b_rx.subscriber::<TaskAssignment>(None).unwrap();
    let tp = a_tx.publisher::<TaskAssignment>(EPOCH).unwrap();
    p.send_vector(header(0, 0), &[3.0]).unwrap();
    tp.send(TaskAssignment::default()).unwrap();
    assert_eq!(receive_one(&sa).payload(), &[3.0]);
    assert!(ta.receive_timeout(WAIT).unwrap().is_some());
    assert!(!sb.wait(Duration::from_millis(300)).unwrap());
    assert!(
        tb.receive_timeout(Duration::from_millis(100))
            .unwrap()
            .is_none()
    );
    assert_eq!((sb.rejected(), tb.rejected()), (0, 0));
}

// ---------------------------------------------------------------------------------------------
// Second processes

/// A child process, killed (and reaped) if the test ends before it does.
struct ChildGuard(Child);

impl Drop for ChildGuard {
    fn drop(&mut self) {
        if let Ok(None) = self.0.try_wait() {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

/// Spawns this test binary in child mode `mode` and waits for its "READY" line.
fn spawn_child(mode: &str, run: &str) -> ChildGuard {
    let exe = std::env::current_exe().expect("test binary");
    let mut cmd = Command::new(exe);
    // SIGINT's default action, as a command started from a terminal has it: a harness started in
    // the background by a non-interactive shell inherits SIGINT ignored, across exec too.
    // SAFETY: signal() is async-signal-safe, and nothing else runs between fork and exec.
    unsafe {
        std::os::unix::process::CommandExt::pre_exec(&mut cmd, || {
            libc::signal(libc::SIGINT, libc::SIG_DFL);
            Ok(())
        });
    }
    let mut child = cmd
        .args(["child_entry", "--exact", "--nocapture", "--test-threads=1"])
        .env(CHILD_ENV, format!("{mode}:{run}"))
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("spawn child");
    let stdout = child.stdout.take().expect("child stdout");
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            // libtest prints "test child_entry ... " on the same line
            if line.trim_end().ends_with("READY") {
                let _ = tx.send(());
            }
        }
    });
    let child = ChildGuard(child);
    if rx.recv_timeout(Duration::from_secs(30)).is_err() {
        panic!("child {mode} did not get ready");
    }
    child
}

/// Waits (bounded) for a child to exit.
fn wait_exit(child: &mut Child, timeout: Duration) -> Option<std::process::ExitStatus> {
    let deadline = Instant::now() + timeout;
    while Instant::now() < deadline {
        if let Ok(Some(status)) = child.try_wait() {
            return Some(status);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    None
}

/// The entry of child processes (a no-op in a normal test run).
#[test]
fn child_entry() {
    let Ok(spec) = std::env::var(CHILD_ENV) else {
        return;
    };
    let (mode, run) = spec.split_once(':').expect("mode:run");
    match mode {
        // Holds every publisher slot of `task` (and a trajectory publisher and a subscriber),
        // then sleeps until it is killed.
        "publisher-sleeps" => {
            let n = node(run, Role::Sampler);
            let pubs: Vec<_> = (0..Channel::Task.limits().max_publishers)
                .map(|_| n.publisher::<TaskAssignment>(EPOCH).unwrap())
                .collect();
            pubs[0]
                .send(TaskAssignment {
                    task: 666,
                    ..Default::default()
                })
                .unwrap();
            let tp = n.slice_publisher(Channel::Trajectory, EPOCH, 64).unwrap();
            tp.send_trajectory(header(0, 0), &trajectory(0)).unwrap();
            let _sub = n
                .slice_subscriber(Channel::Controller, Expect::any())
                .unwrap();
            println!("READY");
            std::thread::sleep(Duration::from_secs(60));
        }
        // Waits on a subscriber in a loop, as a worker does, until a signal ends the process.
        "waiter" => {
            let n = node(run, Role::Sampler);
            let s = n.subscriber::<Control>(None).unwrap();
            let _p = n.slice_publisher(Channel::Trajectory, EPOCH, 64).unwrap();
            let ws = smtgps_wire::waitset().unwrap();
            let _guard = ws.attach_notification(&s).unwrap();
            let idle = |_| iceoryx2::prelude::CallbackProgression::Continue;
            let _ = ws.wait_and_process_once_with_timeout(idle, Duration::ZERO);
            println!("READY");
            let deadline = Instant::now() + Duration::from_secs(30);
            while Instant::now() < deadline {
                let _ = s.wait(Duration::from_millis(300));
                let _ = ws.wait_and_process_once_with_timeout(idle, Duration::from_millis(300));
            }
        }
        other => panic!("unknown child mode {other}"),
    }
    std::process::exit(0);
}

/// After `kill -9` of a process holding every publisher slot of a service, a new process of the
/// same run cleans the dead node up at start, opens the same services, creates publishers where
/// the dead one held the slots, and exchanges messages; nothing of the dead process is received.
#[test]
fn stale_services_of_a_killed_process_do_not_block_a_new_run() {
    let run = run_name("stale");
    let mut child = spawn_child("publisher-sleeps", &run);
    let pid = child.0.id();
    {
        // while it lives, its publishers fill the service
        let n = node(&run, Role::Other);
        assert!(n.publisher::<TaskAssignment>(EPOCH).is_err());
    }
    child.0.kill().expect("kill -9"); // SIGKILL
    let status = child.0.wait().expect("reap child");
    assert!(!status.success());

    let n = node(&run, Role::Supervisor); // cleans dead nodes first
    let mut dead_left = 0;
    iceoryx2::prelude::Node::<iceoryx2::prelude::ipc::Service>::list(
        iceoryx2::prelude::Config::global_config(),
        |state| {
            if let iceoryx2::node::NodeState::Dead(view) = &state {
                use iceoryx2::node::NodeView;
                if view.details().as_ref().map(|d| d.process_id().value()) == Some(pid as i32) {
                    dead_left += 1;
                }
            }
            iceoryx2::prelude::CallbackProgression::Continue
        },
    )
    .unwrap();
    assert_eq!(dead_left, 0, "the killed process's node was cleaned up");

    let rx = node(&run, Role::Other);
    let ts = rx.subscriber::<TaskAssignment>(Some(EPOCH)).unwrap();
    let trs = rx
        .slice_subscriber(Channel::Trajectory, Expect::shape(SHAPE))
        .unwrap();
    // every slot the dead process held is free again
    let pubs: Vec<_> = (0..Channel::Task.limits().max_publishers)
        .map(|_| n.publisher::<TaskAssignment>(EPOCH).unwrap())
        .collect();
    pubs[0]
        .send(TaskAssignment {
            task: 1,
            ..Default::default()
        })
        .unwrap();
    let m = ts.receive_timeout(WAIT).unwrap().expect("task message");
    assert_eq!(m.task, 1, "not the dead process's history");
    let tp = n
        .slice_publisher(
            Channel::Trajectory,
            EPOCH,
            smtgps_wire::trajectory_len(SHAPE),
        )
        .unwrap();
    tp.send_trajectory(header(0, 9), &trajectory(9)).unwrap();
    let m = receive_one(&trs);
    assert_eq!(m.header().sample, 9);
    assert!(trs.receive().unwrap().is_none());
    assert!(ts.receive().unwrap().is_none());
}

/// Nodes and wait sets are built with iceoryx2's signal handling disabled: a worker looping on
/// `wait` and on a wait set still dies on SIGINT (Ctrl-C) instead of having it swallowed (with
/// the default mode, the wait set's first wait installs iceoryx2's handler, and the process
/// ignores Ctrl-C).
#[test]
fn sigint_still_ends_a_process_blocked_in_wait() {
    use std::os::unix::process::ExitStatusExt;
    let run = run_name("sigint");
    let mut child = spawn_child("waiter", &run);
    std::thread::sleep(Duration::from_millis(200)); // let it enter wait()
    let killed = Command::new("kill")
        .args(["-INT", &child.0.id().to_string()])
        .status()
        .expect("kill -INT");
    assert!(killed.success());
    let status = wait_exit(&mut child.0, Duration::from_secs(10));
    let status = status.expect("the child ended on SIGINT within 10 s");
    assert_eq!(status.signal(), Some(2), "{status:?}");
    // the next node creation cleans its leftovers
    let _ = smtgps_wire::cleanup_dead_nodes().unwrap();
}

/// A process that starts late gets the latest state message (history 1) once the publisher
/// refreshes its connections (iceoryx2 delivers history only when the publisher updates its
/// connections: on its next send, or on `refresh`).
#[test]
fn late_subscriber_gets_the_latest_controller_after_refresh() {
    let run = run_name("late");
    let tx = node(&run, Role::Ilqr);
    let p = tx
        .slice_publisher(
            Channel::Controller,
            EPOCH,
            smtgps_wire::controller_len(SHAPE),
        )
        .unwrap();
    p.send_controller(header(0, 1), &controller(1)).unwrap();
    p.send_controller(header(0, 2), &controller(2)).unwrap();
    let rx = node(&run, Role::Sampler);
    let s = rx
        .slice_subscriber(Channel::Controller, Expect::shape(SHAPE))
        .unwrap();
    p.refresh().unwrap();
    let m = receive_one(&s);
    assert_eq!(m.header().sample, 2, "the latest one only");
    let c = controller(2);
    assert!(same_bits(m.controller().unwrap().gain, &c.gain));
    assert!(s.receive().unwrap().is_none());
}

/// iceoryx2's registry of nodes names a live process's node alive, and a node nobody holds
/// (never created, or dropped) absent.
#[test]
fn node_liveness_reads_the_registry_of_nodes() {
    use smtgps_wire::{NodeLiveness, node_liveness};
    let run = run_name("liveness");
    let n = WireNodeBuilder::new(&run, Role::Sampler)
        .instance(3)
        .create()
        .unwrap();
    assert_eq!(
        node_liveness(&run, Role::Sampler, 3).unwrap(),
        NodeLiveness::Alive
    );
    assert_eq!(
        node_liveness(&run, Role::Sampler, 4).unwrap(),
        NodeLiveness::Absent
    );
    assert_eq!(
        node_liveness(&run, Role::Ilqr, 3).unwrap(),
        NodeLiveness::Absent
    );
    drop(n);
    assert_eq!(
        node_liveness(&run, Role::Sampler, 3).unwrap(),
        NodeLiveness::Absent
    );
}
