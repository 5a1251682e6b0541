//! Policy learner throughput: Adam steps per second of the 26-100-100-7 net at batch 25, and
//! one task's training (5000 steps on 500 peg-shaped points with 3 earlier EWC anchors); then
//! the single-point pass a sampler runs at every control step, on the peg's 26-256-256-7 net:
//! the running sum per unit (`forward_one`) against the units side by side over transposed
//! weights (`forward_one_transposed`, what `GlobalPolicy` runs; the same bits), with the ratio.

mod support;
use std::hint::black_box;
use std::time::Duration;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use smtgps_shared::policy::{EwcAnchor, MlpLayout, PolicyConfig, PolicyLearner, TaskData};
use smtgps_shared::rng::Rng;

const DX: usize = 26;
const DU: usize = 7;

/// 500 points (5 samples × 100 steps) with smooth states, affine targets and a diagonal-heavy
/// precision, like a peg task's D_m.
fn peg_like_data(seed: u64) -> TaskData {
    let mut rng = Rng::new(seed);
    let n = 500;
    let mut obs = vec![0.0; n * DX];
    rng.fill_normal(&mut obs);
    let mut gain = vec![0.0; DU * DX];
    rng.fill_normal(&mut gain);
    let mut targets = vec![0.0; n * DU];
    for j in 0..n {
        for k in 0..DU {
            let s: f64 = (0..DX).map(|i| gain[k * DX + i] * obs[j * DX + i]).sum();
            targets[j * DU + k] = 0.3 * s.tanh();
        }
    }
    let mut precision = vec![0.0; n * DU * DU];
    for j in 0..n {
        for k in 0..DU {
            precision[j * DU * DU + k * DU + k] = 1.0 + rng.uniform();
        }
    }
    TaskData::new(DX, DU, obs, targets, precision).expect("synthetic data is valid")
}

fn learner_with_anchors(anchors: usize) -> PolicyLearner {
    let mut learner = PolicyLearner::new(DX, DU, PolicyConfig::default()).expect("default config");
    let n = learner.layout().n_params();
    let mut rng = Rng::new(99);
    for _ in 0..anchors {
        let mut theta = learner.theta().to_vec();
        theta.iter_mut().for_each(|t| *t += 0.01 * rng.normal());
        let fisher = (0..n).map(|_| rng.uniform()).collect();
        learner
            .push_anchor(EwcAnchor {
                theta,
                fisher,
                lambda: 1.0,
                floor: 0.0,
            })
            .expect("anchor shape");
    }
    learner
}

fn bench(c: &mut Criterion) {
    let data = peg_like_data(1);
    let mut group = c.benchmark_group("policy");
    group.measurement_time(Duration::from_secs(3));
    group.sample_size(10);
    let mut learner = learner_with_anchors(3);
    group.throughput(Throughput::Elements(100));
    group.bench_function("100 adam steps, 26-100-100-7, batch 25, 3 anchors", |b| {
        b.iter(|| learner.train(&data, 100).expect("training"))
    });
    let mut learner = learner_with_anchors(3);
    group.throughput(Throughput::Elements(5000));
    group.bench_function("one task: 5000 steps, 500 points, 3 anchors", |b| {
        b.iter(|| learner.train(&data, 5000).expect("training"))
    });
    let learner = learner_with_anchors(0);
    group.throughput(Throughput::Elements(500));
    group.bench_function("fisher of one task, 500 points", |b| {
        b.iter(|| learner.fisher(&data).expect("fisher"))
    });
    group.finish();
    single_point_pass();
}

fn single_point_pass() {
    let layout = MlpLayout::new(&[DX, 256, 256, DU]).expect("layout");
    let mut rng = Rng::new(7);
    let theta = layout.init(&mut rng, 0.05);
    let transposed = layout.transposed_weights(&theta);
    let mut input = vec![0.0; DX];
    rng.fill_normal(&mut input);
    let width = layout.max_width();
    let (mut a, mut b, mut out) = (vec![0.0; width], vec![0.0; width], vec![0.0; DU]);
    let rows = support::min_time(
        &mut || {
            layout.forward_one(&theta, black_box(&input), &mut out, &mut a, &mut b);
            black_box(&out);
        },
        20,
        1000,
    );
    let columns = support::min_time(
        &mut || {
            layout.forward_one_transposed(
                &theta,
                &transposed,
                black_box(&input),
                &mut out,
                &mut a,
                &mut b,
            );
            black_box(&out);
        },
        20,
        1000,
    );
    println!(
        "single-point pass, 26-256-256-7 (min of 20 × 1000): running sums {:.1} µs, \
         transposed {:.1} µs, {:.1}× faster (100 control steps: {:.2} ms against {:.2} ms)",
        rows.as_secs_f64() * 1e6,
        columns.as_secs_f64() * 1e6,
        rows.as_secs_f64() / columns.as_secs_f64(),
        columns.as_secs_f64() * 1e5,
        rows.as_secs_f64() * 1e5,
    );
}

criterion_group!(benches, bench);
criterion_main!(benches);
