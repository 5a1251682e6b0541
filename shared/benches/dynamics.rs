//! Dynamics benchmarks on the GPS reference cases (`dyn_{arm,pend}_N{5,20}`), single-threaded:
//! the GMM prior update (EM from the reference's own initial labels, so the work is the
//! reference's: the same number of EM iterations) plus the fit, and the pieces apart.
//!
//! After criterion's report it prints the min of 7 timed runs (the statistic of the reference's
//! timings) and the speed-up over the reference's 1-thread minimum (shared/reference/README.md).
//! Skips with a notice when the cases are absent.
//!
//! `cargo bench -p smtgps-shared --bench dynamics -- --measurement-time 2 --warm-up-time 1`

#[path = "../tests/common/mod.rs"]
mod common;

mod support;
use std::hint::black_box;
use std::time::{Duration, Instant};
use support::REFERENCE_SOURCE;

use common::Case;
use smtgps_shared::model::dynamics::{FitOptions, GmmPrior, PriorOptions, fit};
use smtgps_shared::shape::Shape;

struct Problem {
    name: &'static str,
    shape: Shape,
    n: usize,
    x: Vec<f64>,
    u: Vec<f64>,
    labels: Vec<usize>,
    options: PriorOptions,
    fit_options: FitOptions,
    /// The reference's 1-thread minimum, ms.
    reference_ms: f64,
}

fn load(name: &'static str, reference_ms: f64) -> Option<Problem> {
    let c = Case::load(name)?;
    Some(Problem {
        name,
        shape: c.dims(),
        n: c.scalar("N") as usize,
        x: c.array("X").to_vec(),
        u: c.array("U").to_vec(),
        labels: c.labels(),
        options: c.prior_options(),
        fit_options: c.fit_options(),
        reference_ms,
    })
}

impl Problem {
    fn fresh_prior(&self) -> GmmPrior {
        let mut prior = GmmPrior::new(self.options, 0);
        prior
            .update_with_labels(&self.x, &self.u, self.shape, self.n, &self.labels)
            .expect("prior update");
        prior
    }

    /// Multiply-adds of the matrix products of [`Self::prior_and_fit`] as the code computes
    /// them, from its EM report (K clusters, N points, e E-steps) in D dimensions:
    /// - the EM: its initial covariances from the labels, D² N / 2; per E-step each cluster's
    ///   Cholesky factor and triangular inverse, D³ / 3, and whitening of every point, D² N; per
    ///   M-step (one fewer) the means, D N, and the lower triangle of each covariance, D² N / 2;
    /// - the step priors: every sample's point at every step through every cluster, K D² per
    ///   point, and Φ_t = Σ_i w_ti Σ_i, D² K per step;
    /// - the fit at each step: the samples' moments, D² n / 2, the factor of the (x, u) block,
    ///   n_xu³ / 6, two triangular solves, n_xu² dX, and Zᵀ Z, dX² n_xu.
    ///
    /// Everything elementwise is left out, so it is a floor.
    fn madds(&self, report: &smtgps_shared::model::dynamics::EmReport) -> f64 {
        let (k, n, e) = (
            report.clusters as f64,
            report.points as f64,
            report.esteps as f64,
        );
        let d = self.shape.d() as f64;
        let (dx, nxu) = (self.shape.dx as f64, self.shape.n() as f64);
        let (steps, samples) = ((self.shape.t - 1) as f64, self.n as f64);
        let em = d * d * n / 2.0
            + e * k * (d * d * d / 3.0 + d * d * n)
            + (e - 1.0).max(0.0) * k * (d * n + d * d * n / 2.0);
        let step_priors = steps * samples * k * d * d + steps * d * d * k;
        let fit = steps
            * (d * d * samples / 2.0 + nxu * nxu * nxu / 6.0 + nxu * nxu * dx + dx * dx * nxu);
        em + step_priors + fit
    }

    /// Prior update (EM from scratch) + fit: what the reference's timing measures.
    fn prior_and_fit(&self) {
        let prior = self.fresh_prior();
        black_box(
            fit(
                &self.x,
                &self.u,
                self.shape,
                self.n,
                Some(&prior),
                &self.fit_options,
            )
            .expect("fit"),
        );
    }
}

/// CPU time of this thread so far (Linux `/proc/thread-self/schedstat`), if available.
fn thread_cpu() -> Option<Duration> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    let ns: u64 = s.split_whitespace().next()?.parse().ok()?;
    Some(Duration::from_nanos(ns))
}

/// Min over 7 runs of the mean over `inner` calls: (wall time, thread CPU time). The CPU time
/// is less disturbed by other processes on a shared machine.
fn min_of_7(f: &mut dyn FnMut(), inner: usize) -> (Duration, Option<Duration>) {
    let mut wall = Duration::MAX;
    let mut cpu: Option<Duration> = None;
    for _ in 0..7 {
        let (c0, start) = (thread_cpu(), Instant::now());
        for _ in 0..inner {
            f();
        }
        wall = wall.min(start.elapsed() / inner as u32);
        if let (Some(c0), Some(c1)) = (c0, thread_cpu()) {
            let c = (c1 - c0) / inner as u32;
            cpu = Some(cpu.map_or(c, |m| m.min(c)));
        }
    }
    (wall, cpu)
}

fn main() {
    let Some(problems) = support::present([
        load("dyn_arm_N5", 158.0),
        load("dyn_arm_N20", 581.0),
        load("dyn_pend_N5", 162.0),
        load("dyn_pend_N20", 606.0),
    ]) else {
        return;
    };

    let mut criterion = support::criterion();
    for p in &problems {
        let mut group = criterion.benchmark_group(format!("dynamics/{}", p.name));
        group.bench_function("prior+fit", |b| b.iter(|| p.prior_and_fit()));
        group.bench_function("prior update (EM)", |b| {
            b.iter(|| black_box(p.fresh_prior()))
        });
        let prior = p.fresh_prior();
        group.bench_function("step priors", |b| {
            b.iter(|| black_box(prior.eval_steps(&p.x, &p.u, p.shape, p.n).expect("eval")))
        });
        group.bench_function("fit given prior", |b| {
            b.iter(|| {
                black_box(fit(&p.x, &p.u, p.shape, p.n, Some(&prior), &p.fit_options).expect("fit"))
            })
        });
        group.finish();
    }
    criterion.final_summary();
    if std::env::args().any(|a| a == "--profile-time") {
        return; // profiling one benchmark: skip the summary runs
    }

    println!("\n{REFERENCE_SOURCE}");
    println!(
        "\nmin of 7 (single-threaded), GMM prior update + fit, vs the reference's 1-thread min:"
    );
    let peak = support::peak_madds_per_second();
    let mut floors = Vec::new();
    for p in &problems {
        let (wall, cpu) = min_of_7(&mut || p.prior_and_fit(), 5);
        let ms = wall.as_secs_f64() * 1e3;
        let report = *p.fresh_prior().last_report().expect("report");
        floors.push(support::floor_note(p.madds(&report), peak, ms));
        let cpu = cpu.map_or(String::new(), |c| {
            format!("  (thread CPU {:.3} ms)", c.as_secs_f64() * 1e3)
        });
        println!(
            "{:>13}: {ms:8.3} ms{cpu}   reference {:6.1} ms   speed-up {:6.1}x   \
             (K {}, {} points, {} e-steps)",
            p.name,
            p.reference_ms,
            p.reference_ms / ms,
            report.clusters,
            report.points,
            report.esteps
        );
    }
    println!(
        "\nfloors: the matrix products of the prior update and fit (the EM's Cholesky factors, \
         triangular inverses, whitening products, means and covariances; the step priors' \
         densities and Φ; each step's moments, factor, solves and Zᵀ Z; the elementwise work \
         left out), at the peak of a 256³ product on one thread:"
    );
    for (p, floor) in problems.iter().zip(&floors) {
        println!("{:>13}: {floor}", p.name);
    }
    // The EM over its clusters on 2 threads (`[pipeline] threads = 2`): the same numbers.
    println!(
        "\nmin of 7, GMM prior update + fit on 1 and on 2 threads (the same fit, bit for bit):"
    );
    for p in &problems {
        smtgps_shared::parallel::set_threads(1);
        let one = fit_bits(p);
        let (wall1, _) = min_of_7(&mut || p.prior_and_fit(), 5);
        smtgps_shared::parallel::set_threads(2);
        let two = fit_bits(p);
        let (wall2, _) = min_of_7(&mut || p.prior_and_fit(), 5);
        smtgps_shared::parallel::set_threads(1);
        let (ms1, ms2) = (wall1.as_secs_f64() * 1e3, wall2.as_secs_f64() * 1e3);
        println!(
            "{:>13}: 1 thread {ms1:8.3} ms   2 threads {ms2:8.3} ms   ratio {:.2}   identical: {}",
            p.name,
            ms2 / ms1,
            if one == two { "yes" } else { "NO" }
        );
    }
}

/// The bits of the fit after a fresh prior update.
fn fit_bits(p: &Problem) -> Vec<u64> {
    let prior = p.fresh_prior();
    let d = fit(&p.x, &p.u, p.shape, p.n, Some(&prior), &p.fit_options).expect("fit");
    d.fm.iter()
        .chain(&d.fv)
        .chain(&d.dynsig)
        .map(|v| v.to_bits())
        .collect()
}
