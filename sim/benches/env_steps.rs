//! Environment steps per second, single-threaded, for both environments.
//!
//! Each iteration is one episode as a sampler runs it: reset, then T × (step + observe). The
//! throughput counts control steps (and, for the arm, also physics substeps of 0.01 s), so
//! criterion prints elements/s. Targets (docs/design.md §8): pendulum ≥ 10 M steps/s, arm ≥ 15 000
//! physics steps/s.
//!
//! Run: `cargo bench -p smtgps-sim --bench env_steps`.

use std::hint::black_box;
use std::time::Duration;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use smtgps_sim::env::Environment;
use smtgps_sim::peg::{DX, NUM_JOINTS, PegArm, PegParams, kinematics, layout};
use smtgps_sim::pendulum::{Pendulum, PendulumParams};

/// Deterministic pseudo-random actions in [-amp, amp], row-major T × dU.
fn actions(t: usize, du: usize, amp: f64, seed: u64) -> Vec<f64> {
    let mut s = seed;
    (0..t * du)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            amp * (2.0 * ((s >> 11) as f64 / (1u64 << 53) as f64) - 1.0)
        })
        .collect()
}

/// One episode: reset to `condition`, then step through `us` observing every state.
fn episode(env: &mut dyn Environment, condition: &[f64], us: &[f64], x: &mut [f64]) {
    let du = env.dims().du;
    env.reset(condition).expect("valid condition");
    for u in us.chunks_exact(du) {
        env.step(black_box(u)).expect("valid action");
        env.observe(x).expect("state buffer of dX");
    }
}

fn bench_pendulum(c: &mut Criterion) {
    let mut env = Pendulum::new(PendulumParams::default()).expect("default parameters");
    let d = env.dims();
    let us = actions(d.horizon, d.du, 2.5, 1);
    let mut x = vec![0.0; d.dx];
    let mut group = c.benchmark_group("pendulum");
    group.measurement_time(Duration::from_secs(3));
    group.throughput(Throughput::Elements(d.horizon as u64));
    group.bench_function("control_steps", |b| {
        b.iter(|| episode(&mut env, &[std::f64::consts::PI, 0.0], &us, &mut x))
    });
    group.finish();
}

/// Joint angles with the peg inserted in the hole at base offset `base`: damped least squares on
/// the two end-effector points, continued down from the peg held vertically above the hole.
fn inserted_q(p: &PegParams, base: [f64; 2]) -> [f64; NUM_JOINTS] {
    let mut q = p.x0_q;
    let [hx, hy] = p.hole_center;
    let (start, end) = (p.table_top_z + 0.1, p.hole_floor_z);
    for k in 0..=20 {
        let z = start + (end - start) * k as f64 / 20.0;
        let target = [hx, hy, z, hx, hy, z + p.peg_length];
        for _ in 0..100 {
            let e = kinematics::ee_points(p, base, &q);
            let r: Vec<f64> = (0..6).map(|i| target[i] - e.points[i]).collect();
            // Gauss-Seidel sweeps on (J Jᵀ + λ I) y = r, then Δq = Jᵀ y.
            let a: Vec<Vec<f64>> = (0..6)
                .map(|i| {
                    (0..6)
                        .map(|j| {
                            let d: f64 = (0..NUM_JOINTS).map(|c| e.jac[i][c] * e.jac[j][c]).sum();
                            d + if i == j { 1e-4 } else { 0.0 }
                        })
                        .collect()
                })
                .collect();
            let mut y = [0.0; 6];
            for _ in 0..50 {
                for i in 0..6 {
                    let s: f64 = (0..6).filter(|&j| j != i).map(|j| a[i][j] * y[j]).sum();
                    y[i] = (r[i] - s) / a[i][i];
                }
            }
            for (c, qc) in q.iter_mut().enumerate() {
                *qc += (0..6).map(|i| e.jac[i][c] * y[i]).sum::<f64>();
            }
        }
    }
    q
}

fn bench_peg(c: &mut Criterion) {
    let params = PegParams::default();
    let mut env = PegArm::new(params.clone()).expect("default parameters");
    let d = env.dims();
    let substeps = params.substeps as u64;
    let base = params.conditions[0];
    let us = actions(d.horizon, d.du, 10.0, 2);
    let mut x = vec![0.0; DX];

    let mut group = c.benchmark_group("peg");
    group.measurement_time(Duration::from_secs(3));
    group.sample_size(10);
    // Free motion from x0 under random torques (no contact).
    group.throughput(Throughput::Elements(d.horizon as u64));
    group.bench_function("control_steps", |b| {
        b.iter(|| episode(&mut env, &base, &us, &mut x))
    });
    group.throughput(Throughput::Elements(d.horizon as u64 * substeps));
    group.bench_function("physics_steps", |b| {
        b.iter(|| episode(&mut env, &base, &us, &mut x))
    });

    // Rebuilding the world (what every reset does).
    group.throughput(Throughput::Elements(1));
    group.bench_function("reset", |b| {
        b.iter(|| env.reset(black_box(&base)).expect("valid condition"))
    });

    // The peg inside the hole, pushed sideways and down into the walls (contacts every step).
    let q_in = inserted_q(&params, base);
    let push: Vec<f64> = {
        let e = kinematics::ee_points(&params, base, &q_in);
        let f = [20.0, 10.0, -20.0];
        (0..NUM_JOINTS)
            .map(|j| (0..6).map(|r| f[r % 3] * e.jac[r][j]).sum())
            .collect()
    };
    let us_push: Vec<f64> = (0..d.horizon).flat_map(|_| push.clone()).collect();
    env.reset_to_joints(&base, &q_in, &[0.0; NUM_JOINTS])
        .expect("finite joint state");
    env.observe(&mut x).expect("state buffer of dX");
    assert!(
        x[layout::EE + 2] < params.table_top_z,
        "the benchmark's start must have the peg in the hole"
    );
    group.throughput(Throughput::Elements(d.horizon as u64 * substeps));
    group.bench_function("physics_steps_in_contact", |b| {
        b.iter(|| {
            env.reset_to_joints(&base, &q_in, &[0.0; NUM_JOINTS])
                .expect("finite joint state");
            for u in us_push.chunks_exact(NUM_JOINTS) {
                env.step(black_box(u)).expect("valid action");
                env.observe(&mut x).expect("state buffer of dX");
            }
        })
    });
    group.finish();
}

criterion_group!(benches, bench_pendulum, bench_peg);
criterion_main!(benches);
