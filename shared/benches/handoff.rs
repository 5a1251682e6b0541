//! One-way hand-off latency between two processes through the real wire channels, beside the
//! same transfer over a Unix socket.
//!
//! The bench re-executes itself as the peer (`SMTGPS_HANDOFF_PEER` selects the mode). The
//! parent sends a payload, the peer echoes it, and one-way latency is half the round trip.
//! One hand-off is: the producer has the payload in its own memory and makes it available; the
//! consumer is woken and can read it as `&[f64]`.
//!
//! - **iceoryx2 + event** (production path): `SlicePublisher::send_parts` (one memcpy into the
//!   loaned sample) + notify; the consumer sleeps in `SliceSubscriber::wait`, then reads the
//!   payload in place. The peer echoes by copying the received payload into its own loan.
//! - **iceoryx2 + busy poll** (reference): the same without the notification; the consumer spins
//!   on `receive`.
//! - **Unix socket**: a 16-byte header (sequence, length) and the f64s as little-endian bytes,
//!   serialized into a reused buffer, `write_all`; the consumer `read_exact`s and deserializes
//!   into a reused `Vec<f64>` (the naive alternative, no serde crate).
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
use smtgps_shared::wire::{
    self, Channel, Expect, Header, Role, SlicePublisher, SliceSubscriber, WireNode,
};

const PEER_ENV: &str = "SMTGPS_HANDOFF_PEER";
/// `Header::iteration` of the message that stops the peer.
const STOP: u32 = u32::MAX;
/// `Header::iteration` of handshake messages.
const HELLO: u32 = u32::MAX - 1;
const PEER_IDLE: Duration = Duration::from_secs(20);
const REPLY_TIMEOUT: Duration = Duration::from_secs(5);

#[derive(Clone, Copy, PartialEq, Eq)]
enum Mode {
    Event,
    Poll,
    Socket,
}

impl Mode {
    fn name(self) -> &'static str {
        match self {
            Mode::Event => "event",
            Mode::Poll => "poll",
            Mode::Socket => "socket",
        }
    }

    fn from_name(s: &str) -> Option<Mode> {
        [Mode::Event, Mode::Poll, Mode::Socket]
            .into_iter()
            .find(|m| m.name() == s)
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
        ("trajectory", wire::trajectory_len(peg)),
        ("K, k, C", t * du * dx + t * du + t * du * du),
        ("controller", wire::controller_len(peg)),
        ("dynamics", wire::dynamics_len(peg)),
    ];
    let run = format!("handoff{}", std::process::id());
    let mut results = Vec::new();
    for mode in [Mode::Event, Mode::Poll, Mode::Socket] {
        let r = match mode {
            Mode::Socket => bench_socket(&sizes)?,
            _ => bench_iceoryx(mode, &run, &sizes)?,
        };
        results.push(r);
    }
    print_table(&sizes, &results);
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

/// (p50, p99) of one-way latency in µs, per size.
type Stats = Vec<(f64, f64)>;

fn stats(mut one_way_us: Vec<f64>) -> (f64, f64) {
    one_way_us.sort_by(f64::total_cmp);
    let at = |q: f64| one_way_us[((one_way_us.len() - 1) as f64 * q).round() as usize];
    (at(0.50), at(0.99))
}

fn payload(len: usize) -> Vec<f64> {
    (0..len).map(|i| i as f64 * 0.5 + 1.0).collect()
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
    let max = wire::dynamics_len(Shape::new(100, 26, 7));
    let mut out = node.slice_publisher(send_on, 1, max)?;
    out.set_wakeup(mode == Mode::Event);
    let inbox = node.slice_subscriber(receive_on, Expect::any())?;
    Ok(Ends { out, inbox })
}

/// The next message with `iteration == want_iteration` and `sample == want_sample`, waiting
/// on the event (Event) or spinning (Poll); stale handshake echoes are skipped.
fn next(
    e: &Ends,
    mode: Mode,
    timeout: Duration,
    want: Option<(u32, u32)>,
) -> Result<Option<wire::Received>> {
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(m) = e.inbox.receive()? {
            let h = m.header();
            match want {
                Some(w) if (h.iteration, h.sample) != w => continue,
                _ => return Ok(Some(m)),
            }
        }
        if mode == Mode::Event {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() || !e.inbox.wait(left)? {
                return Ok(None);
            }
        } else if Instant::now() >= deadline {
            return Ok(None);
        }
    }
}

fn bench_iceoryx(mode: Mode, run: &str, sizes: &[(&str, usize)]) -> Result<Stats> {
    let run = format!("{run}-{}", mode.name());
    let node = WireNode::new(&run, Role::Other)?;
    let e = ends(&node, Channel::Policy, Channel::Fisher, mode)?;
    let child = spawn_peer(&format!("{}:{run}", mode.name()))?;

    // handshake: ping until the peer answers
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        e.out
            .send_vector(Header::default().with_iteration(HELLO), &[0.0])?;
        if next(&e, mode, Duration::from_millis(50), None)?.is_some() {
            break;
        }
        if Instant::now() >= deadline {
            return Err("peer did not answer".into());
        }
    }
    std::thread::sleep(Duration::from_millis(100));
    while e.inbox.receive()?.is_some() {}

    let mut out = Vec::new();
    for &(_, len) in sizes {
        let data = payload(len);
        let (warm, n) = iterations(len);
        let mut one_way = Vec::with_capacity(n);
        for i in 0..warm + n {
            let seq = i as u32;
            let h = Header::default()
                .with_iteration(len as u32)
                .with_sample(seq);
            let t0 = Instant::now();
            e.out.send_parts(h, &[&data])?;
            let m = next(&e, mode, REPLY_TIMEOUT, Some((len as u32, seq)))?
                .ok_or("no reply from peer")?;
            let p = m.payload();
            let dt = t0.elapsed();
            if p.len() != len || p[len - 1].to_bits() != data[len - 1].to_bits() {
                return Err("echo differs".into());
            }
            drop(m);
            if i >= warm {
                one_way.push(dt.as_secs_f64() * 1e6 / 2.0);
            }
        }
        out.push(stats(one_way));
    }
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
    let mut out = Vec::new();
    for &(_, len) in sizes {
        let data = payload(len);
        let (warm, n) = iterations(len);
        let mut one_way = Vec::with_capacity(n);
        for i in 0..warm + n {
            let t0 = Instant::now();
            write_msg(&mut s, &mut wbuf, i as u64, &data)?;
            let seq = read_msg(&mut s, &mut rbytes, &mut rdata)?;
            let dt = t0.elapsed();
            if seq != i as u64 || rdata.len() != len || rdata[len - 1] != data[len - 1] {
                return Err("echo differs".into());
            }
            if i >= warm {
                one_way.push(dt.as_secs_f64() * 1e6 / 2.0);
            }
        }
        out.push(stats(one_way));
    }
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
        Mode::Socket => peer_socket(arg),
        m => peer_iceoryx(m, arg),
    }
}

// ---------------------------------------------------------------------------------------------

fn print_table(sizes: &[(&str, usize)], r: &[Stats]) {
    let (ev, po, so) = (&r[0], &r[1], &r[2]);
    println!();
    println!("One-way hand-off latency between two processes (µs; half the round trip)");
    println!();
    println!(
        "| payload | bytes | iceoryx2+event p50 | p99 | iceoryx2 poll p50 | p99 | unix socket p50 | p99 | socket / iceoryx2+event p50 | p99 |"
    );
    println!("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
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
            "| {name} | {b} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.2} | {:.2} |",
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
}
