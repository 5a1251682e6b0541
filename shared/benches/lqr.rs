//! LQR benchmarks on the GPS reference cases (`lqr_arm`, `lqr_pend`): one backward pass, the
//! dual search (`update`), the forward pass and the KL, single-threaded.
//!
//! After criterion's report it prints the min of 100 timed single calls of each (the reference's
//! timings are the min of 7) and the speed-up over the reference's 1-thread minimum
//! (shared/reference/README.md). Skips with a notice when the cases are absent.
//!
//! `cargo bench -p smtgps-shared --bench lqr -- --measurement-time 2 --warm-up-time 1`

#[path = "../tests/common/mod.rs"]
mod common;

mod support;
use std::hint::black_box;
use support::REFERENCE_SOURCE;

use common::Case;
use smtgps_shared::cost::expansion::CostExpansion;
use smtgps_shared::local::controller::LinearGaussianController;
use smtgps_shared::local::lqr::{self, BackwardWorkspace, LqrOptions};
use smtgps_shared::model::dynamics::LinearGaussianDynamics;
use smtgps_shared::shape::Shape;

struct Problem {
    name: &'static str,
    dynamics: LinearGaussianDynamics,
    cost: CostExpansion,
    previous: LinearGaussianController,
    /// The dual search's final controller, for the forward pass and the KL.
    solution: LinearGaussianController,
    eta0: f64,
    epsilon: f64,
    /// Reference 1-thread minimum (ms): backward, update, forward, KL.
    reference_ms: [Option<f64>; 4],
}

fn load(name: &'static str, reference_ms: [Option<f64>; 4]) -> Option<Problem> {
    let c = Case::load(name)?;
    Some(Problem {
        name,
        dynamics: c.dynamics(),
        cost: c.cost(),
        previous: c.controller("prev_"),
        solution: c.controller(""),
        eta0: c.scalar("eta0"),
        epsilon: c.scalar("kl_step"),
        reference_ms,
    })
}

/// The four measured operations of one problem.
/// A named operation to time.
type Operation<'a> = (&'static str, Box<dyn FnMut() + 'a>);

fn operations(p: &Problem) -> [Operation<'_>; 4] {
    let options = LqrOptions::default();
    let marginals = lqr::forward(&p.dynamics, &p.solution).expect("forward");
    [
        (
            "backward",
            Box::new(move || {
                black_box(
                    lqr::backward(&p.dynamics, &p.cost, &p.previous, p.eta0, &options)
                        .expect("backward"),
                );
            }),
        ),
        (
            "update",
            Box::new(move || {
                black_box(
                    lqr::update(
                        &p.dynamics,
                        &p.cost,
                        &p.previous,
                        p.eta0,
                        p.epsilon,
                        &options,
                    )
                    .expect("update"),
                );
            }),
        ),
        (
            "forward",
            Box::new(move || {
                black_box(lqr::forward(&p.dynamics, &p.solution).expect("forward"));
            }),
        ),
        (
            "kl",
            Box::new(move || {
                black_box(lqr::kl_divergence(&marginals, &p.solution, &p.previous).expect("kl"));
            }),
        ),
    ]
}

/// Min over `runs` timed single calls (the reference's figures are the min of 7; more runs
/// make the min robust on a busy machine).
fn main() {
    let Some(problems) = support::present([
        load("lqr_arm", [Some(20.8), Some(135.0), Some(2.9), Some(12.2)]),
        load("lqr_pend", [Some(11.9), Some(128.0), None, None]),
    ]) else {
        return;
    };

    let mut criterion = support::criterion();
    for p in &problems {
        let mut group = criterion.benchmark_group(format!("lqr/{}", p.name));
        for (name, mut op) in operations(p) {
            group.bench_function(name, |b| b.iter(&mut op));
        }
        group.finish();
    }
    criterion.final_summary();
    if std::env::args().any(|a| a == "--profile-time" || a == "--list") {
        return; // profiling (or listing) one benchmark: no summary
    }

    // The floor of each backward pass: its counted products at this machine's peak.
    let peak = support::peak_madds_per_second();
    println!(
        "\nfloors: the matrix products of one backward pass (PKL of the reference, Fᵀ V F, \
         Fᵀ (v + V f), the gains' and covariance's Cholesky factors and triangular solves, V and v; \
         the elementwise work left out), at the peak of a 256³ product on one thread"
    );
    // A workspace reused across passes, as the dual search does (no allocation per pass).
    for p in &problems {
        let options = LqrOptions::default();
        let mut workspace = BackwardWorkspace::new(p.dynamics.shape);
        let mut out = LinearGaussianController::zero(p.dynamics.shape, 1.0);
        let mut op = || {
            workspace
                .run(
                    (&p.dynamics).into(),
                    (&p.cost).into(),
                    (&p.previous).into(),
                    p.eta0,
                    &options,
                    (&mut out).into(),
                )
                .expect("backward");
        };
        let t = support::min_time(&mut op, 100, 1);
        let ms = t.as_secs_f64() * 1e3;
        println!(
            "{:>9} backward (reused workspace): {ms:.3} ms; {}",
            p.name,
            support::floor_note(backward_madds(p.dynamics.shape), peak, ms)
        );
    }

    println!("\n{REFERENCE_SOURCE}");
    println!("\nmin of 100 single calls (single-threaded) vs the reference's 1-thread min of 7:");
    for p in &problems {
        for ((name, mut op), reference) in operations(p).into_iter().zip(p.reference_ms) {
            let t = support::min_time(&mut op, 100, 1);
            let ms = t.as_secs_f64() * 1e3;
            match reference {
                Some(r) => println!(
                    "{:>9} {name:>9}: {ms:8.3} ms   reference {r:7.1} ms   speed-up {:6.1}x",
                    p.name,
                    r / ms
                ),
                None => println!(
                    "{:>9} {name:>9}: {ms:8.3} ms   (no reference timing)",
                    p.name
                ),
            }
        }
    }
}

/// Multiply-adds of the matrix products of one backward pass of `shape`, as
/// `BackwardWorkspace` computes them: per step PKL_t from the reference (K̄ᵀ C̄⁻¹, its products
/// with K̄ and k̄), Fᵀ V' F and Fᵀ (v' + V' f) (all steps but the last), the Cholesky factors of
/// Q_uu and C, the triangular solves for K, k and C, and V = Q_xx + Q_xu K, v = q_x + Q_xu k.
/// Scaling, copies and symmetrising are left out, so this is a floor.
fn backward_madds(shape: Shape) -> f64 {
    let (t, dx, du) = (shape.t as f64, shape.dx as f64, shape.du as f64);
    let n = dx + du;
    let reference = dx * du * du + dx * du * dx + du * du * dx + dx * du + du * du;
    let next_value = dx * dx * n + n * dx * n + dx * dx + n * dx;
    let gains = du * du * du / 6.0 + du * du * dx + du * du;
    let covariance = du * du * du + du * du * du / 6.0;
    let value = dx * du * dx + dx * du;
    t * (reference + gains + covariance + value) + (t - 1.0) * next_value
}
