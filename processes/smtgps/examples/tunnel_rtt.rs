//! The round trip of a run's messages through two `smtgps tunnel`s on one host, against the
//! direct shared-memory path (the README's "Samplers on other machines" figures).
//!
//! A pinger in iceoryx2 domain A sends a pendulum controller (the gains message: T = 100,
//! dX = 2, dU = 1) on a run's `controller` channel; an echo process answers each with a
//! trajectory on `trajectory`; the pinger times the round trip. Direct: the echo in domain A
//! too. Tunnelled: the echo in domain B, with `smtgps tunnel` in each domain joined over
//! loopback TCP. Build with the `remote` feature and run:
//!
//! ```sh
//! cargo run --release --features remote -p smtgps --example tunnel_rtt [-- N [POLL_MS]]
//! ```

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use smtgps_shared::shape::Shape;
use smtgps_wire::domain::DOMAIN_ENV;
use smtgps_wire::{Expect, Header, Role, WireNodeBuilder, controller_len, slice, trajectory_len};

const SHAPE: Shape = Shape {
    t: 100,
    dx: 2,
    du: 1,
};
const EPOCH: u64 = 7;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.get(1).map(String::as_str) == Some("echo") {
        echo(
            &args[2],
            args.get(3).map(String::as_str) == Some("mirrored"),
        );
        return;
    }
    let n: usize = args.get(1).and_then(|a| a.parse().ok()).unwrap_or(300);
    let poll: u64 = args.get(2).and_then(|a| a.parse().ok()).unwrap_or(1);
    let pid = std::process::id();
    // One domain for this process (its iceoryx2 config is fixed at its first node); the two
    // measurements are two runs in it.
    let domains = (format!("rtt-a{pid}"), format!("rtt-b{pid}"));
    // SAFETY: set before this process makes any node or thread.
    unsafe { std::env::set_var(DOMAIN_ENV, &domains.0) };
    let direct = rounds(&format!("rtt-d{pid}"), &domains, None, n, poll);
    let tunnelled = rounds(&format!("rtt-t{pid}"), &domains, Some(free_port()), n, poll);
    let kb = |len: usize| (64 + 8 * len) as f64 / 1024.0;
    println!(
        "round trip of a controller ({:.1} KB) out and a trajectory ({:.1} KB) back, {n} rounds, \
         one at a time, tunnel --poll {poll}:",
        kb(controller_len(SHAPE)),
        kb(trajectory_len(SHAPE))
    );
    println!("| path | p50 | p90 | p99 | max |\n|---|---|---|---|---|");
    for (what, t) in [
        ("shared memory, one domain", direct),
        ("two tunnels over loopback TCP", tunnelled),
    ] {
        println!(
            "| {what} | {:.3} ms | {:.3} ms | {:.3} ms | {:.3} ms |",
            pct(&t, 0.5),
            pct(&t, 0.9),
            pct(&t, 0.99),
            pct(&t, 1.0)
        );
    }
}

fn pct(sorted: &[f64], q: f64) -> f64 {
    let i = ((sorted.len() as f64 - 1.0) * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free loopback port")
}

struct Guard(Child);

impl Drop for Guard {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn smtgps() -> PathBuf {
    let exe = std::env::current_exe().expect("the example's path");
    // target/release/examples/tunnel_rtt → target/release/smtgps
    exe.parent()
        .and_then(|p| p.parent())
        .map(|p| p.join("smtgps"))
        .expect("the target directory")
}

/// The sorted round trips (ms) of `n` pings of run `run`: the echo beside the pinger
/// (`port` None) or in another domain behind two tunnels joined on `port`.
fn rounds(
    run: &str,
    (domain_a, domain_b): &(String, String),
    port: Option<u16>,
    n: usize,
    poll: u64,
) -> Vec<f64> {
    let node = WireNodeBuilder::new(run, Role::Supervisor)
        .create()
        .expect("the pinger's node");
    let out = node
        .outbox::<slice::Controller>(EPOCH, controller_len(SHAPE))
        .expect("controller publisher");
    let back = node
        .inbox::<slice::Trajectory>(Expect::shape(SHAPE).with_run_epoch(EPOCH))
        .expect("trajectory subscriber");
    let mut guards = Vec::new();
    let echo_domain = match port {
        None => domain_a.clone(),
        Some(port) => {
            let endpoint = format!("tcp/127.0.0.1:{port}");
            for (domain, flag) in [(domain_a, "--listen"), (domain_b, "--connect")] {
                guards.push(Guard(
                    Command::new(smtgps())
                        .args(["--domain", domain, "tunnel", "--run", run, flag, &endpoint])
                        .args(["--poll", &poll.to_string()])
                        .stderr(Stdio::null())
                        .spawn()
                        .expect("smtgps tunnel (build with --features remote)"),
                ));
            }
            domain_b.clone()
        }
    };
    let exe = std::env::current_exe().expect("the example's path");
    guards.push(Guard(
        Command::new(exe)
            .args(["echo", run, if port.is_some() { "mirrored" } else { "" }])
            .env(DOMAIN_ENV, &echo_domain)
            .spawn()
            .expect("the echo process"),
    ));
    // Ping until the echo answers (the tunnels connect, the mirrors appear), then measure.
    let mut times = Vec::with_capacity(n);
    let mut seq = 0u32;
    let start = Instant::now();
    let mut warm = 0;
    while times.len() < n {
        seq += 1;
        let sent = Instant::now();
        out.send_parts(
            Header::new(SHAPE).with_iteration(seq),
            &[&vec![0.5; controller_len(SHAPE)]],
        )
        .expect("send");
        let answered = loop {
            if back.wait(Duration::from_millis(1)).expect("wait") {
                let mut got = false;
                while let Some(m) = back.receive().transpose() {
                    if m.expect("receive").header().iteration == seq {
                        got = true;
                    }
                }
                if got {
                    break true;
                }
            }
            if sent.elapsed() > Duration::from_millis(500) {
                break false;
            }
        };
        if answered {
            warm += 1;
            // The first answers come while the link settles.
            if warm > 20 {
                times.push(sent.elapsed().as_secs_f64() * 1e3);
            }
        }
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "no answers through {run}"
        );
    }
    times.sort_by(f64::total_cmp);
    times
}

/// Answers every controller of run `run` with a trajectory of the same iteration.
fn echo(run: &str, mirrored: bool) {
    let node = WireNodeBuilder::new(run, Role::Sampler)
        .instance(1)
        .cleanup_dead_nodes(false)
        .open_only(mirrored)
        .mirrored(mirrored)
        .create()
        .expect("the echo's node");
    // The mirrors appear once the tunnels have met.
    let start = Instant::now();
    let (inbox, out) = loop {
        let opened = node
            .inbox::<slice::Controller>(Expect::shape(SHAPE).with_run_epoch(EPOCH))
            .and_then(|i| {
                node.outbox::<slice::Trajectory>(EPOCH, trajectory_len(SHAPE))
                    .map(|o| (i, o))
            });
        match opened {
            Ok(pair) => break pair,
            Err(e) if start.elapsed() > Duration::from_secs(60) => panic!("echo: {e}"),
            Err(_) => std::thread::sleep(Duration::from_millis(20)),
        }
    };
    let payload = vec![0.25; trajectory_len(SHAPE)];
    loop {
        if inbox.wait(Duration::from_millis(1)).expect("wait") {
            while let Some(m) = inbox.receive().transpose() {
                let it = m.expect("receive").header().iteration;
                out.send_parts(Header::new(SHAPE).with_iteration(it), &[&payload])
                    .expect("send");
            }
        }
    }
}
