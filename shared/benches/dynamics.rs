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
use criterion::Criterion;
use smtgps_shared::dynamics::{FitOptions, GmmOptions, GmmPrior, PriorOptions, StopRule, fit};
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
        shape: Shape::new(
            c.scalar("T") as usize,
            c.scalar("dX") as usize,
            c.scalar("dU") as usize,
        ),
        n: c.scalar("N") as usize,
        x: c.array("X").to_vec(),
        u: c.array("U").to_vec(),
        labels: c.array("gmm_cidx").iter().map(|&v| v as usize).collect(),
        options: PriorOptions {
            max_clusters: c.scalar("max_clusters") as usize,
            min_samples_per_cluster: c.scalar("min_samples_per_cluster") as usize,
            max_samples: c.scalar("max_samples") as usize,
            strength: c.scalar("strength"),
            gmm: GmmOptions {
                stop_rule: StopRule::Reference,
                ..GmmOptions::default()
            },
        },
        fit_options: FitOptions {
            regularization: c.scalar("regularization"),
            initial_state_var: c.scalar("initial_state_var"),
            ..FitOptions::reference()
        },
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
    let problems: Vec<Problem> = [
        load("dyn_arm_N5", 158.0),
        load("dyn_arm_N20", 581.0),
        load("dyn_pend_N5", 162.0),
        load("dyn_pend_N20", 606.0),
    ]
    .into_iter()
    .flatten()
    .collect();
    if problems.is_empty() {
        eprintln!("NOTICE: no reference cases found; nothing to benchmark");
        return;
    }

    let mut criterion = Criterion::default()
        .measurement_time(Duration::from_secs(2))
        .warm_up_time(Duration::from_millis(500))
        .sample_size(20)
        .configure_from_args();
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
    for p in &problems {
        let (wall, cpu) = min_of_7(&mut || p.prior_and_fit(), 5);
        let ms = wall.as_secs_f64() * 1e3;
        let report = *p.fresh_prior().last_report().expect("report");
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
