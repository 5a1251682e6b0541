//! The dynamics fit against independent truths: data simulated here from known linear-Gaussian
//! systems (a seeded SplitMix64 + Box–Muller written in this file), not the reference code.

mod common;

use faer::linalg::solvers::DenseSolveCore;
use faer::{Mat, Side};
use smtgps_shared::model::dynamics::{
    DynamicsError, FitOptions, GmmInit, GmmOptions, GmmPrior, LabelInit, LinearGaussianDynamics,
    PriorOptions, SplitMix64, XuRegularization, fit, fit_dynamics,
};
use smtgps_shared::shape::Shape;

/// SplitMix64 with Box–Muller normals.
struct Normal {
    state: u64,
}

impl Normal {
    fn new(seed: u64) -> Self {
        Self { state: seed }
    }

    fn next_u64(&mut self) -> u64 {
        common::splitmix::next_u64(&mut self.state)
    }

    /// Uniform in (0, 1].
    fn uniform(&mut self) -> f64 {
        ((self.next_u64() >> 11) + 1) as f64 / (1u64 << 53) as f64
    }

    fn normal(&mut self) -> f64 {
        let (u1, u2) = (self.uniform(), self.uniform());
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
}

/// x_{t+1} = A x_t + B u_t + c + w, w ~ N(0, W); x_0 ~ N(x0mu, x0std² I); actions
/// u_t = G x_t + N(0, ustd² I) (a fixed linear controller with exploration noise).
struct System {
    dx: usize,
    du: usize,
    a: Vec<f64>,
    b: Vec<f64>,
    c: Vec<f64>,
    /// W and its lower Cholesky factor.
    w: Vec<f64>,
    w_chol: Vec<f64>,
    x0mu: Vec<f64>,
    x0std: f64,
    gain: Vec<f64>,
    ustd: f64,
}

impl System {
    /// A random stable system: A = 0.8 I + 0.15 G/√dX, B and c Gaussian, W = σ² (I + ½ R Rᵀ/dX)
    /// (correlated noise).
    fn random(dx: usize, du: usize, noise: f64, rng: &mut Normal) -> Self {
        let mut a = vec![0.0; dx * dx];
        for i in 0..dx {
            for j in 0..dx {
                a[i * dx + j] = 0.15 * rng.normal() / (dx as f64).sqrt();
            }
            a[i * dx + i] += 0.8;
        }
        let b: Vec<f64> = (0..dx * du).map(|_| 0.5 * rng.normal()).collect();
        let c: Vec<f64> = (0..dx).map(|_| 0.1 * rng.normal()).collect();
        let r: Vec<f64> = (0..dx * dx).map(|_| rng.normal()).collect();
        let mut w = vec![0.0; dx * dx];
        for i in 0..dx {
            for j in 0..dx {
                let rr: f64 = (0..dx).map(|k| r[i * dx + k] * r[j * dx + k]).sum();
                w[i * dx + j] =
                    noise * noise * (0.5 * rr / dx as f64 + if i == j { 1.0 } else { 0.0 });
            }
        }
        let wm = Mat::<f64>::from_fn(dx, dx, |i, j| w[i * dx + j]);
        let l = wm.llt(Side::Lower).expect("W is PD");
        let mut w_chol = vec![0.0; dx * dx];
        for i in 0..dx {
            for j in 0..=i {
                w_chol[i * dx + j] = l.L()[(i, j)];
            }
        }
        let x0mu: Vec<f64> = (0..dx).map(|_| rng.normal()).collect();
        let gain: Vec<f64> = (0..du * dx).map(|_| -0.05 * rng.normal()).collect();
        Self {
            dx,
            du,
            a,
            b,
            c,
            w,
            w_chol,
            x0mu,
            x0std: 0.3,
            gain,
            ustd: 1.0,
        }
    }

    fn shape(&self, t: usize) -> Shape {
        Shape::new(t, self.dx, self.du)
    }

    /// n rollouts of length t: X (n, t, dX), U (n, t, dU).
    fn simulate(&self, n: usize, t: usize, rng: &mut Normal) -> (Vec<f64>, Vec<f64>) {
        let (dx, du) = (self.dx, self.du);
        let mut xs = vec![0.0; n * t * dx];
        let mut us = vec![0.0; n * t * du];
        let mut xi = vec![0.0; dx];
        for s in 0..n {
            let mut x: Vec<f64> = (0..dx)
                .map(|j| self.x0mu[j] + self.x0std * rng.normal())
                .collect();
            for step in 0..t {
                let u: Vec<f64> = (0..du)
                    .map(|i| {
                        let fb: f64 = (0..dx).map(|j| self.gain[i * dx + j] * x[j]).sum();
                        fb + self.ustd * rng.normal()
                    })
                    .collect();
                xs[(s * t + step) * dx..(s * t + step + 1) * dx].copy_from_slice(&x);
                us[(s * t + step) * du..(s * t + step + 1) * du].copy_from_slice(&u);
                xi.iter_mut().for_each(|v| *v = rng.normal());
                let next: Vec<f64> = (0..dx)
                    .map(|i| {
                        let ax: f64 = (0..dx).map(|j| self.a[i * dx + j] * x[j]).sum();
                        let bu: f64 = (0..du).map(|j| self.b[i * du + j] * u[j]).sum();
                        let w: f64 = (0..=i).map(|j| self.w_chol[i * dx + j] * xi[j]).sum();
                        ax + bu + self.c[i] + w
                    })
                    .collect();
                x = next;
            }
        }
        (xs, us)
    }

    /// Mean squared one-step prediction error of the fitted model on rollouts (x, u): the mean
    /// over samples and t < T − 1 of ‖x_{t+1} − (F_t [x_t; u_t] + f_t)‖².
    fn prediction_error(
        &self,
        dyn_: &LinearGaussianDynamics,
        xs: &[f64],
        us: &[f64],
        n: usize,
    ) -> f64 {
        let (dx, du, t) = (self.dx, self.du, dyn_.shape.t);
        let nxu = dx + du;
        let mut total = 0.0;
        for s in 0..n {
            for step in 0..t - 1 {
                let x = &xs[(s * t + step) * dx..(s * t + step + 1) * dx];
                let u = &us[(s * t + step) * du..(s * t + step + 1) * du];
                let next = &xs[(s * t + step + 1) * dx..(s * t + step + 2) * dx];
                for (a, &target) in next.iter().enumerate() {
                    let row = &dyn_.fm[(step * dx + a) * nxu..(step * dx + a + 1) * nxu];
                    let pred: f64 = row[..dx].iter().zip(x).map(|(f, v)| f * v).sum::<f64>()
                        + row[dx..].iter().zip(u).map(|(f, v)| f * v).sum::<f64>()
                        + dyn_.fv[step * dx + a];
                    total += (target - pred).powi(2);
                }
            }
        }
        total / (n * (t - 1)) as f64
    }
}

/// With N = 50 samples and no prior the fit is ordinary least squares per step, whose error
/// given the design is exactly Gaussian: row a of F̂ − F is N(0, W_aa (X̃ᵀX̃)⁻¹) with X̃ the
/// centred [x_t; u_t] of the 50 samples, and f̂_a − f_a has variance W_aa (1/N + x̄ᵀ(X̃ᵀX̃)⁻¹x̄).
/// The ML covariance satisfies N Σ̂ ~ Wishart(W, ν = N − n − 1), so
/// E[N Σ̂_ab] = ν W_ab and Var = ν (W_ab² + W_aa W_bb). We require every standardised error
/// |z| ≤ 5: over the ~1,400 checked entries a correct fit fails with probability below 1e-3,
/// while a wrong F (even by one standard error ~0.007 in every entry) or a mis-scaled Σ
/// (a 1/(N − 1) instead of 1/N divisor shifts N Σ̂ by ~ν/N of its mean, > 5σ at this size only
/// for gross errors) is caught. The tolerance is therefore what N = 50 allows, no looser.
#[test]
fn fit_recovers_a_known_system_from_50_samples() {
    let mut rng = Normal::new(2024);
    let (dx, du, t, n) = (4, 2, 20, 50);
    let sys = System::random(dx, du, 0.05, &mut rng);
    let (xs, us) = sys.simulate(n, t, &mut rng);
    let shape = sys.shape(t);
    let fitted = fit(&xs, &us, shape, n, None, &FitOptions::default()).expect("fit");
    let nxu = dx + du;
    let nu = (n - nxu - 1) as f64;
    let mut worst = [0.0f64; 3];
    for step in 0..t - 1 {
        // Design of this step.
        let xu = |s: usize, j: usize| {
            if j < dx {
                xs[(s * t + step) * dx + j]
            } else {
                us[(s * t + step) * du + j - dx]
            }
        };
        let mean: Vec<f64> = (0..nxu)
            .map(|j| (0..n).map(|s| xu(s, j)).sum::<f64>() / n as f64)
            .collect();
        let gram = Mat::<f64>::from_fn(nxu, nxu, |i, j| {
            (0..n)
                .map(|s| (xu(s, i) - mean[i]) * (xu(s, j) - mean[j]))
                .sum()
        });
        let ginv = gram
            .llt(Side::Lower)
            .expect("design has full rank")
            .inverse();
        let xbar_q: f64 = (0..nxu)
            .map(|i| {
                (0..nxu)
                    .map(|j| mean[i] * ginv[(i, j)] * mean[j])
                    .sum::<f64>()
            })
            .sum();
        for a in 0..dx {
            let waa = sys.w[a * dx + a];
            for j in 0..nxu {
                let truth = if j < dx {
                    sys.a[a * dx + j]
                } else {
                    sys.b[a * du + j - dx]
                };
                let got = fitted.fm[(step * dx + a) * nxu + j];
                let z = (got - truth) / (waa * ginv[(j, j)]).sqrt();
                worst[0] = worst[0].max(z.abs());
            }
            let z =
                (fitted.fv[step * dx + a] - sys.c[a]) / (waa * (1.0 / n as f64 + xbar_q)).sqrt();
            worst[1] = worst[1].max(z.abs());
            for b in 0..dx {
                let (wab, wbb) = (sys.w[a * dx + b], sys.w[b * dx + b]);
                let got = n as f64 * fitted.dynsig[(step * dx + a) * dx + b];
                let z = (got - nu * wab) / (nu * (wab * wab + waa * wbb)).sqrt();
                worst[2] = worst[2].max(z.abs());
            }
        }
    }
    println!(
        "max |z|: F {:.2}, f {:.2}, Σ {:.2}",
        worst[0], worst[1], worst[2]
    );
    assert!(
        worst.iter().all(|&z| z <= 5.0),
        "standardised errors {worst:?} exceed 5"
    );
    // Step T − 1 is zero, and the initial state is the sample estimate.
    let last = t - 1;
    assert!(fitted.fm[last * dx * nxu..].iter().all(|&v| v == 0.0));
    assert!(fitted.dynsig[last * dx * dx..].iter().all(|&v| v == 0.0));
    for j in 0..dx {
        let z = (fitted.x0mu[j] - sys.x0mu[j]) / (sys.x0std / (n as f64).sqrt());
        assert!(z.abs() <= 5.0, "x0mu[{j}] z = {z}");
    }
}

/// The same system through `fit_dynamics` (GMM prior built from these 50 samples, as in real
/// use): the prior weighs about one sample against 50, so the estimates stay within the same
/// statistical tolerance of the truth (|z| ≤ 5 on F and f).
#[test]
fn fit_with_gmm_prior_stays_near_the_truth_at_50_samples() {
    let mut rng = Normal::new(77);
    let (dx, du, t, n) = (4, 2, 20, 50);
    let sys = System::random(dx, du, 0.05, &mut rng);
    let (xs, us) = sys.simulate(n, t, &mut rng);
    let mut prior = GmmPrior::new(
        PriorOptions {
            max_samples: 51,
            ..PriorOptions::default()
        },
        1,
    );
    let fitted = fit_dynamics(
        &xs,
        &us,
        sys.shape(t),
        n,
        &mut prior,
        &FitOptions::default(),
    )
    .expect("fit");
    let plain = fit(&xs, &us, sys.shape(t), n, None, &FitOptions::default()).expect("fit");
    let nxu = dx + du;
    // Compare the deviation from the truth with the no-prior fit's (which is statistically
    // exact, see above): the prior may move F by a fraction of its sampling error only.
    let rms = |d: &LinearGaussianDynamics| {
        let mut s = 0.0;
        for step in 0..t - 1 {
            for a in 0..dx {
                for j in 0..nxu {
                    let truth = if j < dx {
                        sys.a[a * dx + j]
                    } else {
                        sys.b[a * du + j - dx]
                    };
                    s += (d.fm[(step * dx + a) * nxu + j] - truth).powi(2);
                }
            }
        }
        (s / ((t - 1) * dx * nxu) as f64).sqrt()
    };
    let (with_prior, without) = (rms(&fitted), rms(&plain));
    println!("rms error of F: with GMM prior {with_prior:.5}, without {without:.5}");
    assert!(with_prior <= 1.1 * without, "{with_prior} vs {without}");
    assert!(fitted.dynsig.iter().all(|v| v.is_finite()));
}

/// N = 5 rollouts of a 26-state, 7-action system (the arm's size): 5 points cannot determine
/// the 33-column F, so the fit without a prior is poor; the GMM prior, fed with the earlier
/// iterations' samples of the same system (3 × 5 rollouts, then these 5), must predict
/// held-out transitions better. Also: the default 1e-6·I regularisation is no worse than the
/// reference's constant block on the same data, and the default k-means++ label seeding no
/// worse than the reference-like random labels.
#[test]
fn gmm_prior_beats_no_prior_at_5_samples() {
    let mut rng = Normal::new(99);
    let (dx, du, t, n) = (26, 7, 40, 5);
    let sys = System::random(dx, du, 0.02, &mut rng);
    let shape = sys.shape(t);
    let options = FitOptions::default();
    let batches: Vec<_> = (0..4).map(|_| sys.simulate(n, t, &mut rng)).collect();
    let (hx, hu) = sys.simulate(20, t, &mut rng);
    let run = |init: LabelInit| {
        let mut prior = GmmPrior::new(
            PriorOptions {
                gmm: GmmOptions {
                    init,
                    ..GmmOptions::default()
                },
                ..PriorOptions::default()
            },
            5,
        );
        let mut fitted = None;
        for (xs, us) in &batches {
            fitted = Some(fit_dynamics(xs, us, shape, n, &mut prior, &options).expect("fit"));
        }
        assert_eq!(prior.trajectories(), 19);
        (fitted.expect("fit"), prior)
    };
    let (with_prior, prior) = run(LabelInit::NearestSeeds);
    let (with_balanced, _) = run(LabelInit::Balanced);
    let (xs, us) = &batches[3];
    let without = fit(xs, us, shape, n, None, &options).expect("fit");
    let constant_block = fit(
        xs,
        us,
        shape,
        n,
        Some(&prior),
        &FitOptions {
            xu_regularization: XuRegularization::ConstantBlock,
            ..options
        },
    )
    .expect("fit");

    let e_prior = sys.prediction_error(&with_prior, &hx, &hu, 20);
    let e_balanced = sys.prediction_error(&with_balanced, &hx, &hu, 20);
    let e_none = sys.prediction_error(&without, &hx, &hu, 20);
    let e_block = sys.prediction_error(&constant_block, &hx, &hu, 20);
    let noise: f64 = (0..dx).map(|i| sys.w[i * dx + i]).sum();
    println!(
        "held-out one-step MSE: GMM prior {e_prior:.5} (random balanced labels {e_balanced:.5}), \
         no prior {e_none:.5}, reference constant-block reg {e_block:.5} \
         (noise floor tr W = {noise:.5})"
    );
    assert!(e_prior < 0.5 * e_none, "prior {e_prior} vs none {e_none}");
    assert!(
        e_prior <= e_block * (1.0 + 1e-3),
        "identity {e_prior} vs block {e_block}"
    );
    assert!(
        e_prior <= e_balanced * 1.05,
        "k-means++ {e_prior} vs balanced {e_balanced}"
    );
    assert!(with_prior.dynsig.iter().all(|v| v.is_finite()));
}

fn small_case() -> (Vec<f64>, Vec<f64>, Shape, usize) {
    let mut rng = Normal::new(3);
    let sys = System::random(3, 2, 0.1, &mut rng);
    let (xs, us) = sys.simulate(6, 10, &mut rng);
    (xs, us, sys.shape(10), 6)
}

#[test]
fn nan_or_inf_in_x_or_u_is_a_named_error() {
    let (mut xs, us, shape, n) = small_case();
    let mut prior = GmmPrior::new(PriorOptions::default(), 0);
    // X[2, 7, 1]
    xs[(2 * shape.t + 7) * shape.dx + 1] = f64::NAN;
    let err = fit_dynamics(&xs, &us, shape, n, &mut prior, &FitOptions::default()).unwrap_err();
    match err {
        DynamicsError::NonFinite {
            array,
            sample,
            t,
            entry,
            value,
        } => {
            assert_eq!((array, sample, t, entry), ("X", 2, 7, 1));
            assert!(value.is_nan());
        }
        other => panic!("unexpected error {other:?}"),
    }
    println!("{err}");
    assert_eq!(
        prior.trajectories(),
        0,
        "a rejected batch must not enter the prior"
    );

    let (xs, mut us, shape, n) = small_case();
    us[(4 * shape.t + 9) * shape.du] = f64::INFINITY;
    let err = fit(&xs, &us, shape, n, None, &FitOptions::default()).unwrap_err();
    assert!(
        matches!(
            err,
            DynamicsError::NonFinite {
                array: "U",
                sample: 4,
                t: 9,
                entry: 0,
                ..
            }
        ),
        "{err:?}"
    );
}

#[test]
fn wrong_lengths_and_shapes_are_named_errors() {
    let (xs, us, shape, n) = small_case();
    let options = FitOptions::default();
    let err = fit(&xs[1..], &us, shape, n, None, &options).unwrap_err();
    assert!(
        matches!(err, DynamicsError::Length { array: "X", .. }),
        "{err:?}"
    );
    let err = fit(&xs, &us[..us.len() - 2], shape, n, None, &options).unwrap_err();
    assert!(
        matches!(err, DynamicsError::Length { array: "U", .. }),
        "{err:?}"
    );
    let one = shape.t * shape.dx;
    let err = fit(
        &xs[..one],
        &us[..shape.t * shape.du],
        shape,
        1,
        None,
        &options,
    )
    .unwrap_err();
    assert!(
        matches!(err, DynamicsError::TooFewSamples { n: 1, .. }),
        "{err:?}"
    );
    let short = Shape::new(1, shape.dx, shape.du);
    let err = fit(
        &xs[..n * shape.dx],
        &us[..n * shape.du],
        short,
        n,
        None,
        &options,
    )
    .unwrap_err();
    assert!(matches!(err, DynamicsError::InvalidShape { .. }), "{err:?}");

    let mut prior = GmmPrior::new(PriorOptions::default(), 0);
    prior.update(&xs, &us, shape, n).expect("update");
    // The same arrays read as twice as many trajectories of half the length.
    let other = Shape::new(shape.t / 2, shape.dx, shape.du);
    let err = prior.update(&xs, &us, other, 2 * n).unwrap_err();
    assert!(
        matches!(err, DynamicsError::ShapeMismatch { .. }),
        "{err:?}"
    );

    let mut gmm = smtgps_shared::model::dynamics::Gmm::new();
    let points = vec![0.5; 10 * 2];
    let err = gmm
        .fit(
            &points,
            2,
            3,
            GmmInit::Labels(&[0, 1, 0, 1, 0, 1, 0, 1, 0, 1]),
            &GmmOptions::default(),
        )
        .unwrap_err();
    assert!(
        matches!(err, DynamicsError::InvalidLabels { .. }),
        "{err:?}"
    );
}

#[test]
fn prior_is_deterministic_warm_starts_and_keeps_max_samples_minus_one() {
    let mut rng = Normal::new(11);
    let sys = System::random(3, 1, 0.05, &mut rng);
    let (t, n) = (30, 5);
    let batches: Vec<_> = (0..5).map(|_| sys.simulate(n, t, &mut rng)).collect();
    let run = || {
        let mut prior = GmmPrior::new(PriorOptions::default(), 42);
        let mut reports = Vec::new();
        let mut last = None;
        for (xs, us) in &batches {
            last = Some(
                fit_dynamics(xs, us, sys.shape(t), n, &mut prior, &FitOptions::default())
                    .expect("fit"),
            );
            reports.push(*prior.last_report().expect("report"));
        }
        (last.expect("fit"), reports, prior.trajectories())
    };
    let (a, reports, kept) = run();
    let (b, _, _) = run();
    assert_eq!(a, b, "same seed, same data: identical fits");
    assert_eq!(kept, 19);
    // K = ⌊N_traj · 29 / 40⌋ clamped to [2, 20] over 5, 10, 15, then 19 kept trajectories:
    // 3, 7, 10, 13, 13; the last update keeps K and warm-starts.
    let ks: Vec<usize> = reports.iter().map(|r| r.clusters).collect();
    assert_eq!(ks, vec![3, 7, 10, 13, 13]);
    let warm: Vec<bool> = reports.iter().map(|r| r.warm_started).collect();
    assert_eq!(warm, vec![false, false, false, false, true]);
    // With the cluster count capped, consecutive updates warm-start.
    let mut prior = GmmPrior::new(
        PriorOptions {
            max_clusters: 4,
            ..PriorOptions::default()
        },
        42,
    );
    // K: 3 (5 trajectories), then capped at 4, so from the third update on EM warm-starts.
    for (i, (xs, us)) in batches.iter().enumerate() {
        let r = prior.update(xs, us, sys.shape(t), n).expect("update");
        assert_eq!(r.clusters, if i == 0 { 3 } else { 4 }, "update {i}");
        assert_eq!(r.warm_started, i >= 2, "update {i}");
    }
    // A different seed gives different initial labels (so, in general, a different mixture).
    let mut other = GmmPrior::new(PriorOptions::default(), 43);
    let (xs, us) = &batches[0];
    other.update(xs, us, sys.shape(t), n).expect("update");
    let mut same = GmmPrior::new(PriorOptions::default(), 42);
    same.update(xs, us, sys.shape(t), n).expect("update");
    assert_ne!(other.gmm().mu(), same.gmm().mu());
}

#[test]
fn splitmix_is_the_reference_sequence() {
    // First outputs of SplitMix64 seeded with 0 (Vigna's reference implementation).
    let mut r = SplitMix64::new(0);
    assert_eq!(r.next_u64(), 0xE220_A839_7B1D_CDAF);
    assert_eq!(r.next_u64(), 0x6E78_9E6A_A1B9_65F4);
}

/// EM on a known mixture: 600 + 300 points from two well-separated 3-D Gaussians. The fitted
/// means are within 5 standard errors (σ/√N_i per coordinate) of the truth, the weights within
/// 5 binomial standard errors of 2/3 and 1/3, and every log-density matches the closed form.
#[test]
fn em_recovers_a_known_two_component_mixture() {
    let mut rng = Normal::new(5);
    let d = 3;
    let means = [[0.0, 1.0, -1.0], [4.0, -3.0, 2.0]];
    let stds = [[0.5, 0.2, 1.0], [0.3, 0.6, 0.4]];
    let counts = [600usize, 300];
    let mut points = Vec::new();
    for c in 0..2 {
        for _ in 0..counts[c] {
            for j in 0..d {
                points.push(means[c][j] + stds[c][j] * rng.normal());
            }
        }
    }
    let mut gmm = smtgps_shared::model::dynamics::Gmm::new();
    let report = gmm
        .fit(
            &points,
            d,
            2,
            GmmInit::Random(&mut SplitMix64::new(9)),
            &GmmOptions::default(),
        )
        .expect("EM");
    println!("{report:?}");
    let total = (counts[0] + counts[1]) as f64;
    for i in 0..2 {
        let mu = &gmm.mu()[i * d..(i + 1) * d];
        let c = if (mu[0] - means[0][0]).abs() < (mu[0] - means[1][0]).abs() {
            0
        } else {
            1
        };
        for j in 0..d {
            let se = stds[c][j] / (counts[c] as f64).sqrt();
            let z = (mu[j] - means[c][j]) / se;
            assert!(z.abs() < 5.0, "cluster {i} mean {j}: z = {z}");
            let var = gmm.sigma()[i * d * d + j * d + j];
            // Variance estimate: relative standard error √(2/N_i).
            let rel = (var / (stds[c][j] * stds[c][j]) - 1.0) / (2.0 / counts[c] as f64).sqrt();
            assert!(rel.abs() < 5.0, "cluster {i} variance {j}: z = {rel}");
        }
        let p = counts[c] as f64 / total;
        let z = (gmm.logmass()[i].exp() - p) / (p * (1.0 - p) / total).sqrt();
        assert!(z.abs() < 5.0, "cluster {i} weight: z = {z}");
    }
    // log-densities against the closed form log π_i + log N(y; μ_i, Σ_i), Σ_i via faer.
    let dens = gmm.log_densities(&points[..5 * d]).expect("densities");
    for p in 0..5 {
        let y = &points[p * d..(p + 1) * d];
        for i in 0..2 {
            let s = Mat::<f64>::from_fn(d, d, |a, b| gmm.sigma()[i * d * d + a * d + b]);
            let inv = s.llt(Side::Lower).expect("PD").inverse();
            let det = s.determinant();
            let mu = &gmm.mu()[i * d..(i + 1) * d];
            let q: f64 = (0..d)
                .map(|a| {
                    (0..d)
                        .map(|b| (y[a] - mu[a]) * inv[(a, b)] * (y[b] - mu[b]))
                        .sum::<f64>()
                })
                .sum();
            let want = gmm.logmass()[i]
                - 0.5 * (d as f64 * (2.0 * std::f64::consts::PI).ln() + det.ln() + q);
            let got = dens[p * 2 + i];
            assert!(
                (got - want).abs() < 1e-9 * want.abs().max(1.0),
                "{got} vs {want}"
            );
        }
    }
}

/// `[pipeline] threads`: the prior's EM (over its clusters) and the fit (over its time steps)
/// give the same bits on 1 thread and on 2, on a case large enough to be split.
#[test]
fn the_prior_and_the_fit_are_the_same_on_one_thread_and_on_two() {
    let mut rng = Normal::new(5);
    let sys = System::random(20, 6, 0.05, &mut rng);
    let (t, n) = (100, 10);
    let batches: Vec<_> = (0..2).map(|_| sys.simulate(n, t, &mut rng)).collect();
    let run = |threads: usize| {
        smtgps_shared::parallel::set_threads(threads);
        let mut prior = GmmPrior::new(PriorOptions::default(), 7);
        let fits: Vec<_> = batches
            .iter()
            .map(|(xs, us)| {
                fit_dynamics(xs, us, sys.shape(t), n, &mut prior, &FitOptions::default())
                    .expect("fit")
            })
            .collect();
        smtgps_shared::parallel::set_threads(1);
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let gmm = prior.gmm();
        let model = [bits(gmm.mu()), bits(gmm.sigma()), bits(gmm.logmass())];
        (fits, model, *prior.last_report().expect("report"))
    };
    let (one, model_one, report) = run(1);
    let (two, model_two, _) = run(2);
    // Big enough to be split: K clusters of D² · points multiply-adds each.
    let d = 2 * 20 + 6;
    assert!(
        report.clusters > 1 && d * d * report.points >= 1 << 20,
        "{report:?}"
    );
    assert_eq!(model_one, model_two, "the GMM differs");
    for (a, b) in one.iter().zip(&two) {
        let bits = |d: &LinearGaussianDynamics| {
            d.fm.iter()
                .chain(&d.fv)
                .chain(&d.dynsig)
                .chain(&d.x0mu)
                .chain(&d.x0sigma)
                .map(|x| x.to_bits())
                .collect::<Vec<_>>()
        };
        assert_eq!(bits(a), bits(b), "the fit differs");
    }
}

/// A prior written after some updates and read back continues as the one kept in memory: the
/// following fits are equal bit for bit, through re-initialisations (new K, drawing labels from
/// the stored generator) and warm starts; a cut file is an error naming its field.
#[test]
fn a_prior_read_back_fits_as_the_one_it_was_written_from() {
    use smtgps_shared::codec::{Reader, Writer};
    let mut rng = Normal::new(12);
    let sys = System::random(3, 1, 0.05, &mut rng);
    let (t, n) = (30, 5);
    let shape = sys.shape(t);
    let batches: Vec<_> = (0..6).map(|_| sys.simulate(n, t, &mut rng)).collect();
    let options = PriorOptions {
        max_clusters: 6,
        ..PriorOptions::default()
    };
    let round_trip = |p: &GmmPrior| {
        let mut w = Writer::default();
        p.encode(&mut w);
        let bytes = w.into_bytes();
        let mut r = Reader::new(&bytes, 0, "the test");
        let back = GmmPrior::decode(&mut r, options, shape).expect("decode");
        r.finish().expect("nothing follows");
        (back, bytes)
    };
    for written_after in [0, 1, 2, 4] {
        let mut kept = GmmPrior::new(options, 42);
        for (xs, us) in &batches[..written_after] {
            fit_dynamics(xs, us, shape, n, &mut kept, &FitOptions::default()).expect("fit");
        }
        let (mut back, bytes) = round_trip(&kept);
        for (i, (xs, us)) in batches[written_after..].iter().enumerate() {
            let a = fit_dynamics(xs, us, shape, n, &mut kept, &FitOptions::default()).expect("a");
            let b = fit_dynamics(xs, us, shape, n, &mut back, &FitOptions::default()).expect("b");
            assert_eq!(a, b, "written after {written_after}, update {i}");
            assert_eq!(kept.last_report(), back.last_report());
        }
        assert_eq!(kept.gmm().mu(), back.gmm().mu());
        for cut in [0, 9, bytes.len() / 2, bytes.len() - 1] {
            let mut r = Reader::new(&bytes[..cut], 0, "the test");
            let e = GmmPrior::decode(&mut r, options, shape).expect_err("cut");
            assert!(e.to_string().contains("field"), "{e}");
        }
    }
}
