//! One-way hand-off latency between two processes through the real wire channels, beside the
//! same transfer over a Unix socket.
//!
//! The bench re-executes itself as the peer (`SMTGPS_HANDOFF_PEER` selects the mode). One
//! hand-off is: the producer has the payload and makes it available; the consumer is woken and
//! can read it as `&[f64]`.
//!
//! - **iceoryx2 in place** (the production path, as the sampler's `run_one`): the producer
//!   `SlicePublisher::loan`s a sample of the payload's length and computes the payload into it
//!   in place; then, with the payload written, it stores `CLOCK_MONOTONIC` (ns) into element 0
//!   and calls `Loan::send` (send + notify). The consumer sleeps in `SliceSubscriber::wait`, is
//!   woken, reads the first and the last element in place (the last one is checked against the
//!   value the producer wrote; nothing is copied), then reads `CLOCK_MONOTONIC` itself. Latency
//!   is measured one way directly: receive time − send time. `CLOCK_MONOTONIC` is one
//!   system-wide clock (the one behind `Instant`), read through `libc::clock_gettime` because an
//!   `Instant` cannot be sent to another process. The consumer reports its latency back in an
//!   8 B message, which is not timed; the producer waits for it before the next hand-off. This
//!   is direct, not "round trip minus the 8 B one-way latency", so the figure carries neither
//!   the echo nor the noise of a difference of two measured distributions.
//!
//!   A zero-copy channel's latency does not grow with the payload, but back to back a larger
//!   payload also means a longer time between hand-offs (its loan, zero-filled, and its fill:
//!   ≈ 160 µs for the dynamics), which the consumer spends asleep, and on a virtual machine
//!   waking a vCPU that has been idle for tens of µs can itself cost tens of µs. So the mode
//!   runs twice: back to back, and **paced**, every size's hand-off sent no sooner than the
//!   largest size's loan and fill (p50) after its iteration began (the producer spins out the
//!   rest), so the consumer sleeps as long for every size and only the payload differs. Under
//!   the table: the ratio of the largest payload's p50 to the 8 B p50, back to back and paced
//!   (the claim: ≈ 1), and a control, 8 B paced by writing as much private memory as the
//!   largest loan instead of spinning (the same stores), which shows what the producer's writes
//!   (caches) add to any message sent right after them.
//! - **iceoryx2 + event** (echo): `SlicePublisher::send_parts` (one memcpy of an owned payload
//!   into the loaned sample) + notify; the consumer sleeps in `SliceSubscriber::wait`, reads the
//!   payload in place, and echoes it by copying it into its own loan. One-way latency is half
//!   the round trip, so it includes the memcpy on each side: it grows with the payload.
//! - **iceoryx2 + busy poll** (reference): the echo without the notification; the consumer
//!   spins on `receive`.
//! - **Unix socket**: a 16-byte header (sequence, length) and the f64s as little-endian bytes,
//!   serialized into a reused buffer, `write_all`; the consumer `read_exact`s and deserializes
//!   into a reused `Vec<f64>` (the naive alternative, no serde crate); echoed, half the round
//!   trip.
//!
//! Payloads are the peg problem's sizes (T = 100, dX = 26, dU = 7): 8 B, a trajectory, K + k + C
//! of a controller (190 KB), a whole controller (with chol and inverse) and the dynamics.
//!
//! `cargo bench -p smtgps-shared --bench handoff`

use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::PathBuf;
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use smtgps_shared::shape::Shape;
use smtgps_wire::{Channel, Expect, Header, Role, SlicePublisher, SliceSubscriber, WireNode};

const PEER_ENV: &str = "SMTGPS_HANDOFF_PEER";
/// `Header::iteration` of the message that stops the peer.
const STOP: u32 = u32::MAX;
/// `Header::iteration` of handshake messages.
const HELLO: u32 = u32::MAX - 1;
const PEER_IDLE: Duration = Duration::from_secs(20);
const REPLY_TIMEOUT: Duration = Duration::from_secs(5);

#[derive(Clone, Copy, PartialEq, Eq)]
enum Mode {
    InPlace,
    Event,
    Poll,
    Socket,
}

impl Mode {
    fn name(self) -> &'static str {
        match self {
            Mode::InPlace => "in-place",
            Mode::Event => "event",
            Mode::Poll => "poll",
            Mode::Socket => "socket",
        }
    }

    fn from_name(s: &str) -> Option<Mode> {
        Mode::ALL.into_iter().find(|m| m.name() == s)
    }

    const ALL: [Mode; 4] = [Mode::InPlace, Mode::Event, Mode::Poll, Mode::Socket];

    /// Whether the consumer sleeps on the event service (else it spins).
    fn wakes(self) -> bool {
        matches!(self, Mode::InPlace | Mode::Event)
    }
}

type Result<T> = std::result::Result<T, Box<dyn std::error::Error>>;

fn main() -> Result<()> {
    if let Ok(spec) = std::env::var(PEER_ENV) {
        return peer(&spec);
    }
    let peg = Shape::new(100, 26, 7);
    let (t, dx, du) = (peg.t, peg.dx, peg.du);
    let sizes: [(&str, usize); 5] = [
        ("8 B", 1),
        ("trajectory", smtgps_wire::trajectory_len(peg)),
        ("K, k, C", t * du * dx + t * du + t * du * du),
        ("controller", smtgps_wire::controller_len(peg)),
        ("dynamics", smtgps_wire::dynamics_len(peg)),
    ];
    let run = format!("handoff{}", std::process::id());
    let mut results = Vec::new();
    let mut in_place = None;
    for mode in Mode::ALL {
        let r = match mode {
            Mode::InPlace => {
                let r = bench_in_place(&run, &sizes)?;
                let per_size = r.sizes.clone();
                in_place = Some(r);
                per_size
            }
            Mode::Socket => bench_socket(&sizes)?,
            _ => bench_iceoryx(mode, &run, &sizes)?,
        };
        results.push(r);
    }
    print_table(&sizes, &results, &in_place.ok_or("in-place mode not run")?);
    Ok(())
}

fn iterations(len: usize) -> (usize, usize) {
    // (warm-up, measured)
    if len > 100_000 {
        (100, 1000)
    } else {
        (200, 3000)
    }
}

/// (p50, p99) of one-way latency in µs, per size (in the order of `Mode::ALL`).
type Stats = Vec<(f64, f64)>;

fn stats(mut one_way_us: Vec<f64>) -> (f64, f64) {
    one_way_us.sort_by(f64::total_cmp);
    let at = |q: f64| one_way_us[((one_way_us.len() - 1) as f64 * q).round() as usize];
    (at(0.50), at(0.99))
}

fn payload(len: usize) -> Vec<f64> {
    (0..len).map(|i| i as f64 * 0.5 + 1.0).collect()
}

/// The one-way latency (p50, p99 in µs: half the round trip) per size of `sizes`:
/// `round_trip(i, data)` sends message `i` with the payload `data` and returns the time until
/// its echo is back and checked. The first iterations of each size warm up, unmeasured.
fn round_trips(
    sizes: &[(&str, usize)],
    mut round_trip: impl FnMut(usize, &[f64]) -> Result<Duration>,
) -> Result<Stats> {
    let mut out = Vec::new();
    for &(_, len) in sizes {
        let data = payload(len);
        let (warm, n) = iterations(len);
        let mut one_way = Vec::with_capacity(n);
        for i in 0..warm + n {
            let dt = round_trip(i, &data)?;
            if i >= warm {
                one_way.push(dt.as_secs_f64() * 1e6 / 2.0);
            }
        }
        out.push(stats(one_way));
    }
    Ok(out)
}

/// Element `j` of the in-place payload of hand-off `seq` (the consumer checks the last one).
fn in_place_value(j: usize, seq: u32) -> f64 {
    j as f64 * 0.5 + f64::from(seq)
}

/// `CLOCK_MONOTONIC` in ns: one system-wide clock, so both processes' readings compare.
fn now_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec and CLOCK_MONOTONIC is always available.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    assert_eq!(rc, 0, "clock_gettime(CLOCK_MONOTONIC)");
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

fn spawn_peer(spec: &str) -> Result<Child> {
    Ok(Command::new(std::env::current_exe()?)
        .env(PEER_ENV, spec)
        .spawn()?)
}

fn finish_peer(mut child: Child) {
    let deadline = Instant::now() + Duration::from_secs(5);
    while Instant::now() < deadline {
        if let Ok(Some(_)) = child.try_wait() {
            return;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let _ = child.kill();
    let _ = child.wait();
}

// ---------------------------------------------------------------------------------------------
// iceoryx2

struct Ends {
    out: SlicePublisher,
    inbox: SliceSubscriber,
}

fn ends(node: &WireNode, send_on: Channel, receive_on: Channel, mode: Mode) -> Result<Ends> {
    let max = smtgps_wire::dynamics_len(Shape::new(100, 26, 7));
    let mut out = node.slice_publisher(send_on, 1, max)?;
    out.set_wakeup(mode.wakes());
    let inbox = node.slice_subscriber(receive_on, Expect::any())?;
    Ok(Ends { out, inbox })
}

/// The next message with `iteration == want_iteration` and `sample == want_sample`, waiting
/// on the event (Event, InPlace) or spinning (Poll); stale handshake echoes are skipped.
fn next(
    e: &Ends,
    mode: Mode,
    timeout: Duration,
    want: Option<(u32, u32)>,
) -> Result<Option<smtgps_wire::Received>> {
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(m) = e.inbox.receive()? {
            let h = m.header();
            match want {
                Some(w) if (h.iteration, h.sample) != w => continue,
                _ => return Ok(Some(m)),
            }
        }
        if mode.wakes() {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() || !e.inbox.wait(left)? {
                return Ok(None);
            }
        } else if Instant::now() >= deadline {
            return Ok(None);
        }
    }
}

/// Pings until the peer answers, then drops the extra answers.
/// A node of run `<run>-<mode>`, its ends (send θ on `policy`, receive on `fisher`) and the
/// peer spawned to answer in `mode`, after the handshake.
fn start_peer(run: &str, mode: Mode) -> Result<(WireNode, Ends, Child)> {
    let run = format!("{run}-{}", mode.name());
    let node = WireNode::new(&run, Role::Other)?;
    let e = ends(&node, Channel::Policy, Channel::Fisher, mode)?;
    let child = spawn_peer(&format!("{}:{run}", mode.name()))?;
    handshake(&e, mode)?;
    Ok((node, e, child))
}

fn handshake(e: &Ends, mode: Mode) -> Result<()> {
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        e.out
            .send_vector(Header::default().with_iteration(HELLO), &[0.0])?;
        if next(e, mode, Duration::from_millis(50), None)?.is_some() {
            break;
        }
        if Instant::now() >= deadline {
            return Err("peer did not answer".into());
        }
    }
    std::thread::sleep(Duration::from_millis(100));
    while e.inbox.receive()?.is_some() {}
    Ok(())
}

/// `Header::flags` of an in-place report whose payload read back as written.
const READ_OK: u32 = 1;

/// One in-place measurement: a payload of `len` f64, hand-off after the producer wrote
/// `private` f64 of its own memory and, from the start of the iteration, spun at least `pause`.
#[derive(Clone, Copy)]
struct Case {
    len: usize,
    private: usize,
    pause: Duration,
}

/// What the in-place mode measured.
struct InPlace {
    /// Per size, back to back.
    sizes: Stats,
    /// Per size, paced: each hand-off at least `fill_us` after its iteration began.
    paced: Stats,
    /// p50 (µs) of the largest loan plus its fill, before the clock.
    fill_us: f64,
    /// 8 B, after the producer wrote as much private memory as the largest loan.
    after_write: (f64, f64),
}

/// The production path: loan, write in place, timestamp, send; the peer times its in-place read
/// and reports the one-way latency (see the module doc); then paced, then the write control.
fn bench_in_place(run: &str, sizes: &[(&str, usize)]) -> Result<InPlace> {
    let mode = Mode::InPlace;
    let (_node, e, child) = start_peer(run, mode)?;

    let mut per_size = Vec::new();
    let mut fill_us = 0.0;
    for &(_, len) in sizes {
        let (latency, fill) = in_place_case(
            &e,
            Case {
                len,
                private: 0,
                pause: Duration::ZERO,
            },
        )?;
        per_size.push(latency);
        fill_us = fill; // the largest size's, last
    }
    let pause = Duration::from_secs_f64(fill_us * 1e-6);
    let mut paced = Vec::new();
    for &(_, len) in sizes {
        let case = Case {
            len,
            private: 0,
            pause,
        };
        paced.push(in_place_case(&e, case)?.0);
    }
    let largest = sizes[sizes.len() - 1].1;
    let (after_write, _) = in_place_case(
        &e,
        Case {
            len: 1,
            private: largest,
            pause: Duration::ZERO,
        },
    )?;
    e.out
        .send_vector(Header::default().with_iteration(STOP), &[0.0])?;
    finish_peer(child);
    Ok(InPlace {
        sizes: per_size,
        paced,
        fill_us,
        after_write,
    })
}

/// (p50, p99) of the one-way latency (µs), and the p50 (µs) of the private write, the loan and
/// the fill, all before the clock.
fn in_place_case(e: &Ends, case: Case) -> Result<((f64, f64), f64)> {
    let mode = Mode::InPlace;
    let len = case.len;
    let (warm, n) = iterations(len.max(case.private));
    let mut one_way = Vec::with_capacity(n);
    let mut fills = Vec::with_capacity(n);
    let mut scratch = vec![0.0; case.private];
    for i in 0..warm + n {
        let seq = i as u32;
        let start = Instant::now();
        if case.private > 0 {
            // the write control: the stores of the largest loan's zero-fill and fill, elsewhere
            scratch.fill(0.0);
            for (j, v) in scratch.iter_mut().enumerate() {
                *v = in_place_value(j, seq);
            }
            std::hint::black_box(&mut scratch);
        }
        let h = Header::default()
            .with_iteration(len as u32)
            .with_sample(seq);
        let mut loan = e.out.loan(h, len)?;
        // the producer computes its result into the loan (as a rollout fills its trajectory),
        // before the clock starts
        let p = loan.payload_mut();
        for (j, v) in p.iter_mut().enumerate() {
            *v = in_place_value(j, seq);
        }
        let fill = start.elapsed();
        while start.elapsed() < case.pause {
            std::hint::spin_loop();
        }
        p[0] = f64::from_bits(now_ns());
        loan.send()?;
        let m =
            next(e, mode, REPLY_TIMEOUT, Some((len as u32, seq)))?.ok_or("no report from peer")?;
        if m.header().flags != READ_OK || m.payload().len() != 1 {
            return Err("the peer read another payload than the one written".into());
        }
        let ns = m.payload()[0].to_bits();
        drop(m);
        if i >= warm {
            one_way.push(ns as f64 / 1e3);
            fills.push(fill.as_secs_f64() * 1e6);
        }
    }
    Ok((stats(one_way), stats(fills).0))
}

fn peer_in_place(run: &str) -> Result<()> {
    let mode = Mode::InPlace;
    let node = WireNode::new(run, Role::Other)?;
    let e = ends(&node, Channel::Fisher, Channel::Policy, mode)?;
    loop {
        let Some(m) = next(&e, mode, PEER_IDLE, None)? else {
            return Ok(()); // idle: the parent is gone
        };
        let h = *m.header();
        match h.iteration {
            STOP => return Ok(()),
            HELLO => {
                e.out.send_parts(h, &[m.payload()])?;
                continue;
            }
            _ => {}
        }
        // read in place: the send time (element 0) and the last element, then the clock;
        // black_box keeps both loads before the clock read
        let p = m.payload();
        let (first, last) = std::hint::black_box((p[0], p[p.len() - 1]));
        let received = now_ns();
        let len = p.len();
        drop(m);
        let read_ok = len == h.iteration as usize
            && (len == 1 || last.to_bits() == in_place_value(len - 1, h.sample).to_bits());
        let latency = received.saturating_sub(first.to_bits());
        let report = Header::default()
            .with_iteration(h.iteration)
            .with_sample(h.sample)
            .with_flags(if read_ok { READ_OK } else { 0 });
        e.out.send_vector(report, &[f64::from_bits(latency)])?;
    }
}

fn bench_iceoryx(mode: Mode, run: &str, sizes: &[(&str, usize)]) -> Result<Stats> {
    let (_node, e, child) = start_peer(run, mode)?;

    let out = round_trips(sizes, |i, data| {
        let (len, seq) = (data.len(), i as u32);
        let h = Header::default()
            .with_iteration(len as u32)
            .with_sample(seq);
        let t0 = Instant::now();
        e.out.send_parts(h, &[data])?;
        let m =
            next(&e, mode, REPLY_TIMEOUT, Some((len as u32, seq)))?.ok_or("no reply from peer")?;
        let p = m.payload();
        let dt = t0.elapsed();
        if p.len() != len || p[len - 1].to_bits() != data[len - 1].to_bits() {
            return Err("echo differs".into());
        }
        Ok(dt)
    })?;
    e.out
        .send_vector(Header::default().with_iteration(STOP), &[0.0])?;
    finish_peer(child);
    Ok(out)
}

fn peer_iceoryx(mode: Mode, run: &str) -> Result<()> {
    let node = WireNode::new(run, Role::Other)?;
    let e = ends(&node, Channel::Fisher, Channel::Policy, mode)?;
    loop {
        let Some(m) = next(&e, mode, PEER_IDLE, None)? else {
            return Ok(()); // idle: the parent is gone
        };
        if m.header().iteration == STOP {
            return Ok(());
        }
        let h = *m.header();
        // echo: one memcpy from the received sample (in place) into our loan
        e.out.send_parts(h, &[m.payload()])?;
    }
}

// ---------------------------------------------------------------------------------------------
// Unix socket

fn write_msg(s: &mut UnixStream, buf: &mut Vec<u8>, seq: u64, data: &[f64]) -> Result<()> {
    buf.clear();
    buf.extend_from_slice(&seq.to_le_bytes());
    buf.extend_from_slice(&(data.len() as u64).to_le_bytes());
    for v in data {
        buf.extend_from_slice(&v.to_le_bytes());
    }
    s.write_all(buf)?;
    Ok(())
}

fn read_msg(s: &mut UnixStream, bytes: &mut Vec<u8>, out: &mut Vec<f64>) -> Result<u64> {
    let mut head = [0u8; 16];
    s.read_exact(&mut head)?;
    let seq = u64::from_le_bytes(head[..8].try_into()?);
    let len = usize::try_from(u64::from_le_bytes(head[8..].try_into()?))?;
    bytes.resize(len * 8, 0);
    s.read_exact(bytes)?;
    out.clear();
    out.extend(
        bytes
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]])),
    );
    Ok(seq)
}

fn socket_path() -> PathBuf {
    std::env::temp_dir().join(format!("smtgps-handoff-{}.sock", std::process::id()))
}

fn bench_socket(sizes: &[(&str, usize)]) -> Result<Stats> {
    let path = socket_path();
    let _ = std::fs::remove_file(&path);
    let listener = UnixListener::bind(&path)?;
    let child = spawn_peer(&format!("socket:{}", path.display()))?;
    let (mut s, _) = listener.accept()?;
    s.set_read_timeout(Some(REPLY_TIMEOUT))?;
    let (mut wbuf, mut rbytes, mut rdata) = (Vec::new(), Vec::new(), Vec::new());
    let out = round_trips(sizes, |i, data| {
        let len = data.len();
        let t0 = Instant::now();
        write_msg(&mut s, &mut wbuf, i as u64, data)?;
        let seq = read_msg(&mut s, &mut rbytes, &mut rdata)?;
        let dt = t0.elapsed();
        if seq != i as u64 || rdata.len() != len || rdata[len - 1] != data[len - 1] {
            return Err("echo differs".into());
        }
        Ok(dt)
    })?;
    write_msg(&mut s, &mut wbuf, u64::MAX, &[])?;
    finish_peer(child);
    let _ = std::fs::remove_file(&path);
    Ok(out)
}

fn peer_socket(path: &str) -> Result<()> {
    let mut s = UnixStream::connect(path)?;
    s.set_read_timeout(Some(PEER_IDLE))?;
    let (mut wbuf, mut rbytes, mut rdata) = (Vec::new(), Vec::new(), Vec::new());
    loop {
        let seq = read_msg(&mut s, &mut rbytes, &mut rdata)?;
        if seq == u64::MAX {
            return Ok(());
        }
        write_msg(&mut s, &mut wbuf, seq, &rdata)?;
    }
}

fn peer(spec: &str) -> Result<()> {
    let (mode, arg) = spec.split_once(':').ok_or("peer spec is mode:arg")?;
    match Mode::from_name(mode).ok_or("unknown peer mode")? {
        Mode::InPlace => peer_in_place(arg),
        Mode::Socket => peer_socket(arg),
        m => peer_iceoryx(m, arg),
    }
}

// ---------------------------------------------------------------------------------------------

fn print_table(sizes: &[(&str, usize)], r: &[Stats], in_place: &InPlace) {
    let (ip, ev, po, so) = (&r[0], &r[1], &r[2], &r[3]);
    let pc = &in_place.paced;
    println!();
    println!(
        "One-way hand-off latency between two processes (µs; in place: measured one way, \
         send to in-place read; the others: half the round trip of an echo)"
    );
    println!();
    println!(
        "| payload | bytes | iceoryx2 in place p50 | p99 | in place, paced p50 | p99 | iceoryx2+event (copy, echo) p50 | p99 | iceoryx2 poll p50 | p99 | unix socket p50 | p99 | socket / iceoryx2+event p50 | p99 |"
    );
    println!("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    for (i, (name, len)) in sizes.iter().enumerate() {
        let bytes = len * 8;
        let b = if bytes >= 1 << 20 {
            format!("{:.2} MB", bytes as f64 / 1e6)
        } else if bytes >= 1000 {
            format!("{:.1} KB", bytes as f64 / 1e3)
        } else {
            format!("{bytes} B")
        };
        println!(
            "| {name} | {b} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.2} | {:.2} |",
            ip[i].0,
            ip[i].1,
            pc[i].0,
            pc[i].1,
            ev[i].0,
            ev[i].1,
            po[i].0,
            po[i].1,
            so[i].0,
            so[i].1,
            so[i].0 / ev[i].0,
            so[i].1 / ev[i].1
        );
    }
    let (last, first) = (ip.len() - 1, 0);
    println!();
    println!(
        "iceoryx2 in place, {} / {}: back to back p50 ratio {:.2}, p99 ratio {:.2}; \
         paced p50 ratio {:.2}, p99 ratio {:.2} (zero copy: ≈ 1)",
        sizes[last].0,
        sizes[first].0,
        ip[last].0 / ip[first].0,
        ip[last].1 / ip[first].1,
        pc[last].0 / pc[first].0,
        pc[last].1 / pc[first].1
    );
    let w = in_place.after_write;
    println!(
        "paced: every hand-off sent ≥ {:.0} µs after its iteration began (the p50 of the {} loan and \
         fill, before the clock); control, {} paced by writing as much private memory instead: \
         p50 {:.1}, p99 {:.1}",
        in_place.fill_us, sizes[last].0, sizes[first].0, w.0, w.1
    );
}
