//! Shared by the benches that print the GPS reference code's timings beside ours.
/// Where the reference timings printed beside ours come from (they are figures recorded once,
/// not measured in this run).
#[allow(dead_code)]
pub const REFERENCE_SOURCE: &str = "Reference timings: the GPS reference code (cbfinn/gps 82fa6cc, \
numpy with OpenBLAS, 1 thread, min of 7) on its cases, as recorded in \
../shared/reference/README.md for a 2-core machine of this kind; they were not measured in this \
run or side by side with it. A side-by-side run of the reference on this machine (reported in issue 13) measured the \
arm's LQR backward pass 20x slower than ours, against the 26x these figures give.";

/// Multiply-adds per second of one dense f64 matrix product (256 × 256 × 256 with faer on one
/// thread, the best of 20): what this machine does at best on the products the floors count.
#[allow(dead_code)]
pub fn peak_madds_per_second() -> f64 {
    use faer::linalg::matmul::matmul;
    use faer::{Accum, Mat, Par};
    let n = 256;
    let a = Mat::<f64>::from_fn(n, n, |i, j| ((i * 7 + j * 3) % 11) as f64 * 0.1);
    let b = Mat::<f64>::from_fn(n, n, |i, j| ((i * 5 + j) % 13) as f64 * 0.1);
    let mut c = Mat::<f64>::zeros(n, n);
    let best = (0..20)
        .map(|_| {
            let t0 = std::time::Instant::now();
            matmul(
                c.as_mut(),
                Accum::Replace,
                a.as_ref(),
                b.as_ref(),
                1.0,
                Par::Seq,
            );
            std::hint::black_box(&c);
            t0.elapsed()
        })
        .min()
        .unwrap_or_default();
    (n * n * n) as f64 / best.as_secs_f64().max(1e-12)
}

/// "floor F ms (M million multiply-adds at P G/s), measured = R× the floor": the time the
/// counted products would take at the measured peak, beside the time measured.
#[allow(dead_code)]
pub fn floor_note(madds: f64, peak: f64, measured_ms: f64) -> String {
    let floor_ms = madds / peak * 1e3;
    let floor = if floor_ms < 0.1 {
        format!("{:.2} µs", floor_ms * 1e3)
    } else {
        format!("{floor_ms:.3} ms")
    };
    format!(
        "floor {floor} ({:.3} M multiply-adds at {:.1} G/s), measured {:.1}× the floor",
        madds / 1e6,
        peak / 1e9,
        measured_ms / floor_ms
    )
}

/// The best of `runs` timings of `inner` calls of `f`, per call, after one call to warm caches
/// and the allocator.
#[allow(dead_code)]
pub fn min_time(f: &mut dyn FnMut(), runs: usize, inner: usize) -> std::time::Duration {
    f();
    (0..runs)
        .map(|_| {
            let start = std::time::Instant::now();
            for _ in 0..inner {
                f();
            }
            start.elapsed() / inner.max(1) as u32
        })
        .min()
        .unwrap_or_default()
}

/// The reference problems that loaded (a `load` gives None for a case that is absent), or None
/// after a notice when none did.
#[allow(dead_code)]
pub fn present<P>(loaded: impl IntoIterator<Item = Option<P>>) -> Option<Vec<P>> {
    let problems: Vec<P> = loaded.into_iter().flatten().collect();
    if problems.is_empty() {
        eprintln!("NOTICE: no reference cases found; nothing to benchmark");
        return None;
    }
    Some(problems)
}

/// Criterion as the reference benchmarks run it (2 s measurement, 0.5 s warm-up, 20 samples),
/// then as the command line says.
#[allow(dead_code)]
pub fn criterion() -> criterion::Criterion {
    criterion::Criterion::default()
        .measurement_time(std::time::Duration::from_secs(2))
        .warm_up_time(std::time::Duration::from_millis(500))
        .sample_size(20)
        .configure_from_args()
}
