//! The LQR, the KL and the dual search against truths computed independently here: the
//! infinite-horizon discrete Riccati solution by value iteration, a hand-derived scalar case,
//! Monte-Carlo estimates of the marginals and of the KL, and the error contracts.

mod common;

use smtgps_shared::cost::expansion::CostExpansion;
use smtgps_shared::local::controller::LinearGaussianController;
use smtgps_shared::local::lqr::{self, ControllerRef, CostRef, DynamicsRef, LqrError, LqrOptions};
use smtgps_shared::model::dynamics::LinearGaussianDynamics;
use smtgps_shared::shape::Shape;

// ---------------------------------------------------------------------------------------------
// Small dense helpers (row-major), independent of the library.

/// a (r, k) · b (k, c).
fn mul(a: &[f64], b: &[f64], r: usize, k: usize, c: usize) -> Vec<f64> {
    let mut out = vec![0.0; r * c];
    for i in 0..r {
        for l in 0..k {
            let x = a[i * k + l];
            for j in 0..c {
                out[i * c + j] += x * b[l * c + j];
            }
        }
    }
    out
}

fn transpose(a: &[f64], r: usize, c: usize) -> Vec<f64> {
    let mut out = vec![0.0; r * c];
    for i in 0..r {
        for j in 0..c {
            out[j * r + i] = a[i * c + j];
        }
    }
    out
}

fn add(a: &[f64], b: &[f64]) -> Vec<f64> {
    a.iter().zip(b).map(|(x, y)| x + y).collect()
}

/// Solves a (n, n) · x = b (n, m) by Gaussian elimination with partial pivoting.
fn solve(a: &[f64], b: &[f64], n: usize, m: usize) -> Vec<f64> {
    let mut a = a.to_vec();
    let mut b = b.to_vec();
    for col in 0..n {
        let piv = (col..n)
            .max_by(|&i, &j| a[i * n + col].abs().total_cmp(&a[j * n + col].abs()))
            .unwrap();
        for j in 0..n {
            a.swap(col * n + j, piv * n + j);
        }
        for j in 0..m {
            b.swap(col * m + j, piv * m + j);
        }
        for i in col + 1..n {
            let f = a[i * n + col] / a[col * n + col];
            for j in col..n {
                a[i * n + j] -= f * a[col * n + j];
            }
            for j in 0..m {
                b[i * m + j] -= f * b[col * m + j];
            }
        }
    }
    let mut x = vec![0.0; n * m];
    for i in (0..n).rev() {
        for j in 0..m {
            let mut s = b[i * m + j];
            for l in i + 1..n {
                s -= a[i * n + l] * x[l * m + j];
            }
            x[i * m + j] = s / a[i * n + i];
        }
    }
    x
}

/// Lower Cholesky factor of a (n, n) positive-definite matrix.
fn cholesky_lower(a: &[f64], n: usize) -> Vec<f64> {
    let mut l = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..=i {
            let mut s = a[i * n + j];
            for k in 0..j {
                s -= l[i * n + k] * l[j * n + k];
            }
            l[i * n + j] = if i == j { s.sqrt() } else { s / l[j * n + j] };
        }
    }
    l
}

fn max_rel(a: &[f64], b: &[f64], floor: f64) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs() / y.abs().max(floor))
        .fold(0.0, f64::max)
}

/// SplitMix64 with Box–Muller normals.
struct Rng {
    state: u64,
    spare: Option<f64>,
}

impl Rng {
    fn new(seed: u64) -> Self {
        Self {
            state: seed,
            spare: None,
        }
    }

    fn next_u64(&mut self) -> u64 {
        common::splitmix::next_u64(&mut self.state)
    }

    /// Uniform in (0, 1).
    fn uniform(&mut self) -> f64 {
        ((self.next_u64() >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }

    fn normal(&mut self) -> f64 {
        if let Some(z) = self.spare.take() {
            return z;
        }
        let (u1, u2) = (self.uniform(), self.uniform());
        let r = (-2.0 * u1.ln()).sqrt();
        let th = 2.0 * std::f64::consts::PI * u2;
        self.spare = Some(r * th.sin());
        r * th.cos()
    }

    fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }
}

// ---------------------------------------------------------------------------------------------
// Problems.

/// Time-invariant dynamics x' = A x + B u + f, noise `noise`·I, x0 ~ N(x0mu, x0var·I).
fn time_invariant(
    t: usize,
    a: &[f64],
    b: &[f64],
    f: &[f64],
    noise: f64,
    x0mu: &[f64],
    x0var: f64,
) -> LinearGaussianDynamics {
    let dx = x0mu.len();
    let du = b.len() / dx;
    let shape = Shape::new(t, dx, du);
    let n = shape.n();
    let mut d = LinearGaussianDynamics::zeros(shape);
    for s in 0..t - 1 {
        for i in 0..dx {
            for j in 0..dx {
                d.fm[s * dx * n + i * n + j] = a[i * dx + j];
            }
            for j in 0..du {
                d.fm[s * dx * n + i * n + dx + j] = b[i * du + j];
            }
            d.fv[s * dx + i] = f[i];
            d.dynsig[s * dx * dx + i * dx + i] = noise;
        }
    }
    d.x0mu = x0mu.to_vec();
    for i in 0..dx {
        d.x0sigma[i * dx + i] = x0var;
    }
    d
}

/// The same ½ zᵀ blockdiag(Q, R) z cost at every step.
fn quadratic_cost(shape: Shape, q: &[f64], r: &[f64]) -> CostExpansion {
    let (dx, du, n) = (shape.dx, shape.du, shape.n());
    let mut c = CostExpansion::zeros(shape);
    for s in 0..shape.t {
        for i in 0..dx {
            for j in 0..dx {
                c.cm[s * n * n + i * n + j] = q[i * dx + j];
            }
        }
        for i in 0..du {
            for j in 0..du {
                c.cm[s * n * n + (dx + i) * n + dx + j] = r[i * du + j];
            }
        }
    }
    c
}

/// A stable-ish, controllable 3-state, 2-action system with its cost weights.
fn riccati_system() -> (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>) {
    let a = vec![1.0, 0.1, 0.0, 0.0, 1.0, 0.1, 0.05, 0.0, 0.98];
    let b = vec![0.0, 0.0, 0.1, 0.0, 0.02, 0.1];
    let q = vec![1.0, 0.1, 0.0, 0.1, 0.5, 0.0, 0.0, 0.0, 0.2];
    let r = vec![0.1, 0.02, 0.02, 0.2];
    (a, b, q, r)
}

/// Infinite-horizon gain by value iteration on the discrete algebraic Riccati equation:
/// P ← Q + AᵀPA − AᵀPB (R + BᵀPB)⁻¹ BᵀPA until it stops changing; K = −(R + BᵀPB)⁻¹ BᵀPA.
fn riccati_gain(a: &[f64], b: &[f64], q: &[f64], r: &[f64], dx: usize, du: usize) -> Vec<f64> {
    let at = transpose(a, dx, dx);
    let bt = transpose(b, dx, du);
    let mut p = q.to_vec();
    for iteration in 0..100_000 {
        let pa = mul(&p, a, dx, dx, dx);
        let pb = mul(&p, b, dx, dx, du);
        let s = add(r, &mul(&bt, &pb, du, dx, du));
        let bpa = mul(&bt, &pa, du, dx, dx);
        let gain_part = solve(&s, &bpa, du, dx); // (R + BᵀPB)⁻¹ BᵀPA
        let atpa = mul(&at, &pa, dx, dx, dx);
        let atpb = mul(&at, &pb, dx, dx, du);
        let correction = mul(&atpb, &gain_part, dx, du, dx);
        let next: Vec<f64> = (0..dx * dx)
            .map(|i| q[i] + atpa[i] - correction[i])
            .collect();
        let change = max_rel(&next, &p, 1e-300);
        p = next;
        if change < 1e-15 {
            println!("value iteration converged after {iteration} iterations");
            let pa = mul(&p, a, dx, dx, dx);
            let pb = mul(&p, b, dx, dx, du);
            let s = add(r, &mul(&bt, &pb, du, dx, du));
            let bpa = mul(&bt, &pa, du, dx, dx);
            return solve(&s, &bpa, du, dx).iter().map(|v| -v).collect();
        }
    }
    panic!("value iteration did not converge");
}

/// A random small problem: dynamics, cost (PD, with cross and linear terms) and a previous
/// controller.
fn random_problem(
    seed: u64,
    shape: Shape,
) -> (
    LinearGaussianDynamics,
    CostExpansion,
    LinearGaussianController,
) {
    let mut rng = Rng::new(seed);
    let Shape { t, dx, .. } = shape;
    let n = shape.n();
    let mut d = LinearGaussianDynamics::zeros(shape);
    for s in 0..t - 1 {
        for i in 0..dx {
            for j in 0..n {
                let diag = if i == j { 0.9 } else { 0.0 };
                d.fm[s * dx * n + i * n + j] = diag + rng.range(-0.15, 0.15);
            }
            d.fv[s * dx + i] = rng.range(-0.05, 0.05);
        }
        let w: Vec<f64> = (0..dx * dx).map(|_| rng.range(-0.1, 0.1)).collect();
        let mut wwt = mul(&w, &transpose(&w, dx, dx), dx, dx, dx);
        for i in 0..dx {
            wwt[i * dx + i] += 1e-3;
        }
        d.dynsig[s * dx * dx..(s + 1) * dx * dx].copy_from_slice(&wwt);
    }
    d.x0mu = (0..dx).map(|_| rng.range(-1.0, 1.0)).collect();
    for i in 0..dx {
        d.x0sigma[i * dx + i] = 0.05;
    }
    let mut c = CostExpansion::zeros(shape);
    for s in 0..t {
        let g: Vec<f64> = (0..n * n).map(|_| rng.range(-0.5, 0.5)).collect();
        let mut ggt = mul(&g, &transpose(&g, n, n), n, n, n);
        for i in 0..n {
            ggt[i * n + i] += 0.1;
        }
        c.cm[s * n * n..(s + 1) * n * n].copy_from_slice(&ggt);
        for i in 0..n {
            c.cv[s * n + i] = rng.range(-0.5, 0.5);
        }
        c.cc[s] = rng.range(0.0, 1.0);
    }
    let prev = random_controller(&mut rng, shape, 0.3, 0.5);
    (d, c, prev)
}

/// A random controller with gains of size `scale` and covariances about `var`·I.
fn random_controller(
    rng: &mut Rng,
    shape: Shape,
    scale: f64,
    var: f64,
) -> LinearGaussianController {
    let Shape { t, dx, du } = shape;
    let mut c = LinearGaussianController::zero(shape, 1.0);
    for s in 0..t {
        for v in &mut c.gain[s * du * dx..(s + 1) * du * dx] {
            *v = rng.range(-scale, scale);
        }
        for v in &mut c.bias[s * du..(s + 1) * du] {
            *v = rng.range(-scale, scale);
        }
        let g: Vec<f64> = (0..du * du).map(|_| rng.range(-0.3, 0.3) * var).collect();
        let mut cov = mul(&g, &transpose(&g, du, du), du, du, du);
        for i in 0..du {
            cov[i * du + i] += var;
        }
        let l = cholesky_lower(&cov, du);
        let mut eye = vec![0.0; du * du];
        for i in 0..du {
            eye[i * du + i] = 1.0;
        }
        let inv = solve(&cov, &eye, du, du);
        c.covar[s * du * du..(s + 1) * du * du].copy_from_slice(&cov);
        c.chol_covar[s * du * du..(s + 1) * du * du].copy_from_slice(&transpose(&l, du, du));
        c.inv_covar[s * du * du..(s + 1) * du * du].copy_from_slice(&inv);
    }
    c
}

// ---------------------------------------------------------------------------------------------
// The backward pass.

#[test]
fn long_horizon_first_gain_is_the_infinite_horizon_riccati_gain() {
    let (a, b, q, r) = riccati_system();
    let (dx, du) = (3, 2);
    let truth = riccati_gain(&a, &b, &q, &r, dx, du);
    let dynamics = time_invariant(400, &a, &b, &[0.0; 3], 1e-4, &[1.0, 0.0, -1.0], 0.01);
    let cost = quadratic_cost(dynamics.shape, &q, &r);

    // The unconstrained pass.
    let controller = lqr::backward_unconstrained(&dynamics, &cost).expect("unconstrained pass");
    let err = max_rel(&controller.gain[..du * dx], &truth, 1e-12);
    println!("unconstrained K_0 vs Riccati: max rel err {err:.2e}");
    assert!(err < 1e-9, "{err}");
    assert!(controller.bias[..du].iter().all(|v| v.abs() < 1e-14));
    // C = Q_uu⁻¹ = (R + BᵀPB)⁻¹ with P the Riccati solution: check C⁻¹ − R = BᵀPB is PD-ish.
    assert!(controller.inv_covar[0] > r[0] && controller.inv_covar[3] > r[3]);

    // The KL-penalised pass with η → 0 against a zero controller: K = −(R + η I)⁻¹ (BᵀPA) → K∞.
    let previous = LinearGaussianController::zero(dynamics.shape, 1.0);
    let pass = lqr::backward(&dynamics, &cost, &previous, 1e-9, &LqrOptions::default())
        .expect("penalised pass");
    let err = max_rel(&pass.controller.gain[..du * dx], &truth, 1e-12);
    println!("η = 1e-9 K_0 vs Riccati: max rel err {err:.2e}");
    assert!(err < 1e-6, "{err}");
    assert_eq!(pass.info.eta, 1e-9);
    assert_eq!(pass.info.sweeps, 1);
}

#[test]
fn scalar_two_step_case_matches_the_hand_derived_formula() {
    // x_1 = a x_0 + b u_0 + f; cost ½ [x;u]ᵀ [[qx, qxu], [qxu, ru]] [x;u] + [lx, lu]·[x;u] at
    // both steps (different numbers); previous controller u ~ N(kb x + kk, s) at both steps.
    let (a, b, f) = (0.9, 0.5, 0.1);
    let c1 = [2.0, 0.3, 0.3, 0.5]; // t = 1
    let l1 = [0.2, -0.1];
    let c0 = [1.0, -0.2, -0.2, 0.4]; // t = 0
    let l0 = [-0.3, 0.05];
    let (kb, kk, s) = (-0.4, 0.2, 0.5);
    let p = 1.0 / s;
    let eta = 0.7;

    let shape = Shape::new(2, 1, 1);
    let mut dynamics = LinearGaussianDynamics::zeros(shape);
    dynamics.fm[..2].copy_from_slice(&[a, b]);
    dynamics.fv[0] = f;
    dynamics.dynsig[0] = 0.01;
    dynamics.x0mu[0] = 0.5;
    dynamics.x0sigma[0] = 0.1;
    let mut cost = CostExpansion::zeros(shape);
    cost.cm[..4].copy_from_slice(&c0);
    cost.cm[4..].copy_from_slice(&c1);
    cost.cv[..2].copy_from_slice(&l0);
    cost.cv[2..].copy_from_slice(&l1);
    let mut prev = LinearGaussianController::zero(shape, s);
    prev.gain = vec![kb, kb];
    prev.bias = vec![kk, kk];

    // t = 1: Q = C/η + PKL, PKL = [[kb² p, −kb p], [−kb p, p]], PKLv = [kb p kk, −p kk].
    let quu1 = c1[3] / eta + p;
    let qux1 = c1[2] / eta - p * kb;
    let qxx1 = c1[0] / eta + kb * kb * p;
    let qu1 = l1[1] / eta - p * kk;
    let qx1 = l1[0] / eta + kb * p * kk;
    let gain1 = -qux1 / quu1;
    let bias1 = -qu1 / quu1;
    let vxx1 = qxx1 + qux1 * gain1;
    let vx1 = qx1 + qux1 * bias1;
    // t = 0: Q = C/η + PKL + [a b]ᵀ V₁ [a b], q = c/η + PKLv + [a b]ᵀ (v₁ + V₁ f).
    let quu0 = c0[3] / eta + p + b * b * vxx1;
    let qux0 = c0[2] / eta - p * kb + a * b * vxx1;
    let qu0 = l0[1] / eta - p * kk + b * (vx1 + vxx1 * f);
    let gain0 = -qux0 / quu0;
    let bias0 = -qu0 / quu0;

    let pass = lqr::backward(&dynamics, &cost, &prev, eta, &LqrOptions::default()).unwrap();
    let c = &pass.controller;
    let ours = [
        c.gain[0], c.gain[1], c.bias[0], c.bias[1], c.covar[0], c.covar[1],
    ];
    let hand = [gain0, gain1, bias0, bias1, 1.0 / quu0, 1.0 / quu1];
    let err = max_rel(&ours, &hand, 1e-300);
    println!("scalar case: ours {ours:?}\n hand {hand:?}\n max rel err {err:.2e}");
    assert!(err < 1e-14, "{err}");
    assert!((c.chol_covar[0] - (1.0 / quu0).sqrt()).abs() < 1e-15);
    assert!((c.inv_covar[1] - quu1).abs() < 1e-14 * quu1);
}

#[test]
fn a_non_pd_step_is_fixed_by_raising_eta_by_doubling_increments() {
    // Q_uu at t = T-1 is −0.5/η + 1 (cost −0.5, previous precision 1): PD once η > 0.5.
    let shape = Shape::new(3, 1, 1);
    let dynamics = time_invariant(3, &[1.0], &[1.0], &[0.0], 0.01, &[1.0], 0.1);
    let mut cost = quadratic_cost(shape, &[1.0], &[1.0]);
    cost.cm[2 * 4 + 3] = -0.5;
    let prev = LinearGaussianController::zero(shape, 1.0);
    let pass = lqr::backward(&dynamics, &cost, &prev, 0.1, &LqrOptions::default()).unwrap();
    // η0 + δ with δ = 1e-4 · 2^j: the first above 0.5 is j = 12, after 13 failed sweeps.
    assert_eq!(pass.info.eta, 0.1 + 1e-4 * 4096.0);
    assert_eq!(pass.info.sweeps, 14);
}

#[test]
fn a_cost_that_never_becomes_pd_is_an_error_naming_the_time_step() {
    // At t = 2, C_uu = −1 and the reference's precision is 0 there, so Q_uu = −1/η < 0 for every
    // η (no coupling through the dynamics: B = 0).
    let shape = Shape::new(5, 1, 1);
    let dynamics = time_invariant(5, &[0.9], &[0.0], &[0.0], 0.01, &[1.0], 0.1);
    let mut cost = quadratic_cost(shape, &[1.0], &[1.0]);
    cost.cm[2 * 4 + 3] = -1.0;
    let mut prev = LinearGaussianController::zero(shape, 1.0);
    prev.inv_covar[2] = 0.0;
    match lqr::backward(&dynamics, &cost, &prev, 1.0, &LqrOptions::default()) {
        Err(LqrError::NotPositiveDefinite { t, eta, threshold }) => {
            assert_eq!(t, 2);
            assert!(eta >= 1e16 && threshold == 1e16);
            let message = LqrError::NotPositiveDefinite { t, eta, threshold }.to_string();
            assert!(message.contains("t = 2"), "{message}");
        }
        other => panic!("expected NotPositiveDefinite, got {other:?}"),
    }
    // A NaN at a step no sweep reaches (below the failing t = 2) is still reported as such.
    let mut nan_dynamics = dynamics.clone();
    nan_dynamics.fm[0] = f64::NAN;
    assert!(matches!(
        lqr::backward(&nan_dynamics, &cost, &prev, 1.0, &LqrOptions::default()),
        Err(LqrError::NonFinite {
            array: "dynamics.fm",
            ..
        })
    ));
    assert!(matches!(
        lqr::backward_unconstrained(&nan_dynamics, &cost),
        Err(LqrError::NonFinite {
            array: "dynamics.fm",
            ..
        })
    ));
    // The unconstrained pass has no η to raise.
    assert!(matches!(
        lqr::backward_unconstrained(&dynamics, &cost),
        Err(LqrError::CostNotPositiveDefinite { t: 2 })
    ));
    // The dual search passes the error on.
    assert!(matches!(
        lqr::update(&dynamics, &cost, &prev, 1.0, 1.0, &LqrOptions::default()),
        Err(LqrError::NotPositiveDefinite { t: 2, .. })
    ));
}

// ---------------------------------------------------------------------------------------------
// Forward pass and KL.

/// Rolls out `samples` trajectories of `controller` under `dynamics`; calls `visit(t, x, u)`.
fn rollouts(
    dynamics: &LinearGaussianDynamics,
    controller: &LinearGaussianController,
    samples: usize,
    seed: u64,
    mut visit: impl FnMut(usize, usize, &[f64], &[f64]),
) {
    let Shape { t: horizon, dx, du } = dynamics.shape;
    let n = dynamics.shape.n();
    let mut rng = Rng::new(seed);
    let l0 = cholesky_lower(&dynamics.x0sigma, dx);
    // (One more factor than needed, so that step t's is ldyn[t] for every t.)
    let ldyn: Vec<Vec<f64>> = (0..horizon)
        .map(|t| {
            let mut s = dynamics.dynsig[t * dx * dx..(t + 1) * dx * dx].to_vec();
            if t + 1 == horizon {
                s.iter_mut().step_by(dx + 1).for_each(|v| *v = 1.0);
            }
            cholesky_lower(&s, dx)
        })
        .collect();
    for sample in 0..samples {
        let xi: Vec<f64> = (0..dx).map(|_| rng.normal()).collect();
        let mut x: Vec<f64> = add(&dynamics.x0mu, &mul(&l0, &xi, dx, dx, 1));
        for (t, ldyn_t) in ldyn.iter().enumerate() {
            let gain = &controller.gain[t * du * dx..(t + 1) * du * dx];
            let upper = &controller.chol_covar[t * du * du..(t + 1) * du * du];
            let xi: Vec<f64> = (0..du).map(|_| rng.normal()).collect();
            // u = K x + k + cholᵀ ξ.
            let noise = mul(&transpose(upper, du, du), &xi, du, du, 1);
            let u: Vec<f64> = add(
                &add(
                    &mul(gain, &x, du, dx, 1),
                    &controller.bias[t * du..(t + 1) * du],
                ),
                &noise,
            );
            visit(sample, t, &x, &u);
            if t + 1 < horizon {
                let z: Vec<f64> = x.iter().chain(&u).copied().collect();
                let fm = &dynamics.fm[t * dx * n..(t + 1) * dx * n];
                let xi: Vec<f64> = (0..dx).map(|_| rng.normal()).collect();
                x = add(
                    &add(&mul(fm, &z, dx, n, 1), &dynamics.fv[t * dx..(t + 1) * dx]),
                    &mul(ldyn_t, &xi, dx, dx, 1),
                );
            }
        }
    }
}

/// log N(u; K x + k, C) with C = cholᵀ chol.
fn log_density(c: &LinearGaussianController, t: usize, x: &[f64], u: &[f64]) -> f64 {
    let Shape { dx, du, .. } = c.shape;
    let gain = &c.gain[t * du * dx..(t + 1) * du * dx];
    let upper = &c.chol_covar[t * du * du..(t + 1) * du * du];
    let mean = add(&mul(gain, x, du, dx, 1), &c.bias[t * du..(t + 1) * du]);
    let r: Vec<f64> = u.iter().zip(&mean).map(|(a, b)| a - b).collect();
    // Solve Uᵀ y = r (Uᵀ lower); (u−m)ᵀ C⁻¹ (u−m) = ‖y‖².
    let lower = transpose(upper, du, du);
    let mut y = vec![0.0; du];
    for i in 0..du {
        let mut s = r[i];
        for j in 0..i {
            s -= lower[i * du + j] * y[j];
        }
        y[i] = s / lower[i * du + i];
    }
    let logdet: f64 = (0..du).map(|i| 2.0 * upper[i * du + i].ln()).sum();
    -0.5 * y.iter().map(|v| v * v).sum::<f64>()
        - 0.5 * logdet
        - 0.5 * du as f64 * (2.0 * std::f64::consts::PI).ln()
}

#[test]
fn kl_of_a_controller_with_itself_is_zero() {
    let shape = Shape::new(20, 4, 2);
    let (dynamics, _, prev) = random_problem(7, shape);
    let marginals = lqr::forward(&dynamics, &prev).unwrap();
    let kl = lqr::kl_divergence(&marginals, &prev, &prev).unwrap();
    println!("KL(p ‖ p) = {:e}", kl.total);
    assert!(kl.total.abs() < 1e-12);
    assert!(kl.per_t.iter().all(|v| v.abs() < 1e-13));
}

#[test]
fn forward_pass_and_kl_match_monte_carlo() {
    let shape = Shape::new(6, 3, 2);
    let (dynamics, _, prev) = random_problem(11, shape);
    let mut rng = Rng::new(99);
    let new = random_controller(&mut rng, shape, 0.4, 0.3);
    let marginals = lqr::forward(&dynamics, &new).unwrap();
    let kl = lqr::kl_divergence(&marginals, &new, &prev).unwrap();

    let (t_len, n) = (shape.t, shape.n());
    let samples = 200_000;
    let mut sum_z = vec![0.0; t_len * n];
    let mut sum_zz = vec![0.0; t_len * n * n];
    let mut per_traj = vec![0.0; samples];
    let mut per_t = vec![0.0; t_len];
    rollouts(&dynamics, &new, samples, 2024, |s, t, x, u| {
        let z: Vec<f64> = x.iter().chain(u).copied().collect();
        for i in 0..n {
            sum_z[t * n + i] += z[i];
            for j in 0..n {
                sum_zz[t * n * n + i * n + j] += z[i] * z[j];
            }
        }
        let d = log_density(&new, t, x, u) - log_density(&prev, t, x, u);
        per_traj[s] += d;
        per_t[t] += d;
    });
    let ns = samples as f64;
    // Marginals: means to 4 standard errors; covariances to 3 % + 1e-3.
    for t in 0..t_len {
        for i in 0..n {
            let mean = sum_z[t * n + i] / ns;
            let var = marginals.sigma[t * n * n + i * n + i];
            let se = (var / ns).sqrt();
            assert!(
                (mean - marginals.mu[t * n + i]).abs() < 4.0 * se,
                "μ[{t}][{i}]: MC {mean} vs {}",
                marginals.mu[t * n + i]
            );
            for j in 0..n {
                let cov = sum_zz[t * n * n + i * n + j] / ns - mean * sum_z[t * n + j] / ns;
                let ours = marginals.sigma[t * n * n + i * n + j];
                assert!(
                    (cov - ours).abs() < 0.03 * ours.abs() + 1e-3,
                    "Σ[{t}][{i},{j}]: MC {cov} vs {ours}"
                );
            }
        }
    }
    // KL: total to 4 standard errors of the Monte-Carlo mean.
    let mc = per_traj.iter().sum::<f64>() / ns;
    let var = per_traj.iter().map(|v| (v - mc).powi(2)).sum::<f64>() / (ns - 1.0);
    let se = (var / ns).sqrt();
    println!("KL: ours {:.5}, Monte-Carlo {mc:.5} ± {se:.5}", kl.total);
    assert!(
        (mc - kl.total).abs() < 4.0 * se,
        "KL {} vs MC {mc} ± {se}",
        kl.total
    );
    assert!(
        kl.total > 10.0 * se,
        "the test needs a KL well above its noise"
    );
    for (t, (&sum, &ours)) in per_t.iter().zip(&kl.per_t).enumerate() {
        let m = sum / ns;
        assert!(
            (m - ours).abs() < 0.05 * ours + 4.0 * se,
            "KL_{t}: ours {ours} vs MC {m}"
        );
    }
}

// ---------------------------------------------------------------------------------------------
// The dual search.

#[test]
fn dual_search_meets_a_binding_constraint_within_ten_percent() {
    let shape = Shape::new(30, 4, 2);
    let (dynamics, cost, prev) = random_problem(5, shape);
    for epsilon in [0.3, 3.0, 30.0] {
        let result = lqr::update(
            &dynamics,
            &cost,
            &prev,
            1.0,
            epsilon,
            &LqrOptions::default(),
        )
        .unwrap();
        println!(
            "ε {epsilon}: KL {:.4}, η {:.4e}, {} iterations, converged {}",
            result.kl,
            result.eta,
            result.trace.kl.len(),
            result.converged
        );
        assert!(result.converged);
        assert!((result.kl - epsilon).abs() < 0.1 * epsilon);
        // The reported KL is that of the returned controller under its own marginals.
        let marginals = lqr::forward(&dynamics, &result.controller).unwrap();
        assert_eq!(marginals, result.marginals);
        let kl = lqr::kl_divergence(&marginals, &result.controller, &prev).unwrap();
        assert_eq!(kl.total, result.kl);
        assert_eq!(kl.per_t, result.kl_per_t);
        // The controller is the backward pass at the reported η.
        let pass =
            lqr::backward(&dynamics, &cost, &prev, result.eta, &LqrOptions::default()).unwrap();
        assert_eq!(pass.controller, result.controller);
        // The trace follows the bracket rule.
        let (mut lo, mut hi) = (1e-8_f64, 1e16_f64);
        for i in 0..result.trace.kl.len() - 1 {
            let eta = result.trace.eta_out[i];
            let next = if result.trace.kl[i] < epsilon {
                hi = eta;
                (lo * hi).sqrt().max(0.1 * hi)
            } else {
                lo = eta;
                (lo * hi).sqrt().min(10.0 * lo)
            };
            assert_eq!(result.trace.eta_in[i + 1], next);
        }
    }
}

#[test]
fn dual_search_returns_the_unconstrained_solution_when_the_constraint_does_not_bind() {
    let shape = Shape::new(30, 4, 2);
    let (dynamics, cost, prev) = random_problem(5, shape);
    let unconstrained = lqr::backward_unconstrained(&dynamics, &cost).unwrap();
    let result = lqr::update(&dynamics, &cost, &prev, 1.0, 1e7, &LqrOptions::default()).unwrap();
    println!(
        "slack: KL {:.3}, η {:.3e} after {} iterations, converged {}",
        result.kl,
        result.eta,
        result.trace.kl.len(),
        result.converged
    );
    // The search walks η down to the bracket's lower end, 1e-8, as the reference does; it never
    // meets |KL − ε| < 0.1 ε, so it reports not converged after 50 iterations.
    assert!(!result.converged);
    assert_eq!(result.trace.kl.len(), 50);
    assert!(result.kl < 1e7);
    assert!(result.eta < 1.1e-8);
    // The mean of the controller is the unconstrained LQR's (to O(η)); its covariance is
    // η Q_uu⁻¹ of the unscaled cost, which goes to 0 with η.
    // (Errors relative to the largest entry: the O(η) deviation is absolute, ≈ η |C_uu⁻¹ C̄⁻¹ K̄|.)
    let scale = |v: &[f64]| v.iter().fold(0.0_f64, |m, x| m.max(x.abs()));
    let err_gain = max_rel(
        &result.controller.gain,
        &unconstrained.gain,
        scale(&unconstrained.gain),
    );
    let err_bias = max_rel(
        &result.controller.bias,
        &unconstrained.bias,
        scale(&unconstrained.bias),
    );
    println!("vs unconstrained: K {err_gain:.2e}, k {err_bias:.2e} (of the largest entry)");
    assert!(err_gain < 1e-6 && err_bias < 1e-6);
    for (c, u) in result.controller.covar.iter().zip(&unconstrained.covar) {
        assert!((c - result.eta * u).abs() < 1e-6 * result.eta * u.abs().max(1e-3));
    }
}

// ---------------------------------------------------------------------------------------------
// Input errors.

#[test]
fn a_nan_in_any_input_array_is_a_named_error() {
    let shape = Shape::new(4, 2, 1);
    let (dynamics, cost, prev) = random_problem(3, shape);
    let options = LqrOptions::default();
    let marginals = lqr::forward(&dynamics, &prev).unwrap();

    type Poison =
        fn(&mut LinearGaussianDynamics, &mut CostExpansion, &mut LinearGaussianController);
    let cases: [(&str, Vec<usize>, Poison); 13] = [
        ("dynamics.fm", vec![0, 1, 2], |d, _, _| {
            d.fm[3 + 2] = f64::NAN
        }),
        ("dynamics.fv", vec![2, 1], |d, _, _| d.fv[5] = f64::NAN),
        ("dynamics.dynsig", vec![0, 1, 0], |d, _, _| {
            d.dynsig[2] = f64::INFINITY
        }),
        ("dynamics.x0mu", vec![1], |d, _, _| d.x0mu[1] = f64::NAN),
        ("dynamics.x0sigma", vec![1, 1], |d, _, _| {
            d.x0sigma[3] = f64::NAN
        }),
        ("cost.cm", vec![3, 2, 2], |_, c, _| c.cm[35] = f64::NAN),
        ("cost.cv", vec![0, 0], |_, c, _| c.cv[0] = f64::NEG_INFINITY),
        ("cost.cc", vec![2], |_, c, _| c.cc[2] = f64::NAN),
        ("reference.gain", vec![3, 0, 1], |_, _, p| {
            p.gain[7] = f64::NAN
        }),
        ("reference.bias", vec![1, 0], |_, _, p| p.bias[1] = f64::NAN),
        ("reference.covar", vec![2, 0, 0], |_, _, p| {
            p.covar[2] = f64::NAN
        }),
        ("reference.chol_covar", vec![0, 0, 0], |_, _, p| {
            p.chol_covar[0] = f64::NAN
        }),
        ("reference.inv_covar", vec![3, 0, 0], |_, _, p| {
            p.inv_covar[3] = f64::NAN
        }),
    ];
    for (name, index, poison) in cases {
        let (mut d, mut c, mut p) = (dynamics.clone(), cost.clone(), prev.clone());
        poison(&mut d, &mut c, &mut p);
        let expect = |result: LqrError, what: &str| match &result {
            LqrError::NonFinite {
                array, index: at, ..
            } => {
                assert_eq!(*array, name, "{what}");
                assert_eq!(*at, index, "{what}: {name}");
                assert!(result.to_string().contains(name), "{result}");
            }
            other => panic!("{what}, {name}: expected NonFinite, got {other:?}"),
        };
        expect(
            lqr::backward(&d, &c, &p, 1.0, &options).unwrap_err(),
            "backward",
        );
        expect(
            lqr::update(&d, &c, &p, 1.0, 1.0, &options).unwrap_err(),
            "update",
        );
        if name.starts_with("dynamics") {
            expect(lqr::forward(&d, &prev).unwrap_err(), "forward");
            expect(
                lqr::backward_unconstrained(&d, &c).unwrap_err(),
                "unconstrained",
            );
        }
        if name.starts_with("cost") {
            expect(
                lqr::backward_unconstrained(&d, &c).unwrap_err(),
                "unconstrained",
            );
        }
        if name.starts_with("reference") {
            expect(lqr::kl_divergence(&marginals, &prev, &p).unwrap_err(), "kl");
        }
    }
    // The controller handed to the forward pass and the KL, and the marginals.
    let mut bad = prev.clone();
    bad.covar[1] = f64::NAN;
    assert!(matches!(
        lqr::forward(&dynamics, &bad),
        Err(LqrError::NonFinite {
            array: "controller.covar",
            ..
        })
    ));
    let mut bad_marginals = marginals.clone();
    bad_marginals.sigma[4] = f64::NAN;
    assert!(matches!(
        lqr::kl_divergence(&bad_marginals, &prev, &prev),
        Err(LqrError::NonFinite {
            array: "marginals.sigma",
            ..
        })
    ));
}

#[test]
fn shape_mismatches_and_bad_parameters_are_named_errors() {
    let shape = Shape::new(4, 2, 1);
    let (dynamics, cost, prev) = random_problem(3, shape);
    let options = LqrOptions::default();

    // A slice of the wrong length, handed in as a view.
    let short = &dynamics.fm[..dynamics.fm.len() - 1];
    let view = DynamicsRef {
        fm: short,
        ..DynamicsRef::from(&dynamics)
    };
    match lqr::backward(view, &cost, &prev, 1.0, &options) {
        Err(LqrError::ShapeMismatch {
            array,
            expected,
            got,
        }) => {
            assert_eq!(array, "dynamics.fm");
            assert_eq!(expected, vec![4, 2, 3]);
            assert_eq!(got, 23);
        }
        other => panic!("{other:?}"),
    }
    let cost_view = CostRef {
        cv: &cost.cv[..3],
        ..CostRef::from(&cost)
    };
    assert!(matches!(
        lqr::update(&dynamics, cost_view, &prev, 1.0, 1.0, &options),
        Err(LqrError::ShapeMismatch {
            array: "cost.cv",
            got: 3,
            ..
        })
    ));
    let prev_view = ControllerRef {
        inv_covar: &prev.inv_covar[..2],
        ..ControllerRef::from(&prev)
    };
    assert!(matches!(
        lqr::backward(&dynamics, &cost, prev_view, 1.0, &options),
        Err(LqrError::ShapeMismatch {
            array: "reference.inv_covar",
            ..
        })
    ));

    // Inputs of different (T, dX, dU).
    let other = LinearGaussianController::zero(Shape::new(5, 2, 1), 1.0);
    assert!(matches!(
        lqr::backward(&dynamics, &cost, &other, 1.0, &options),
        Err(LqrError::DimensionMismatch {
            what: "reference controller",
            ..
        })
    ));

    // Parameters.
    for eta in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        assert!(matches!(
            lqr::backward(&dynamics, &cost, &prev, eta, &options),
            Err(LqrError::InvalidParameter { name: "eta", .. })
        ));
    }
    assert!(matches!(
        lqr::update(&dynamics, &cost, &prev, 1.0, 0.0, &options),
        Err(LqrError::InvalidParameter {
            name: "epsilon",
            ..
        })
    ));
    let bad = LqrOptions {
        min_eta: 1e20,
        ..options
    };
    assert!(matches!(
        lqr::update(&dynamics, &cost, &prev, 1.0, 1.0, &bad),
        Err(LqrError::InvalidParameter {
            name: "options.min_eta",
            ..
        })
    ));
    // A Cholesky factor with a non-positive diagonal.
    let mut bad_prev = prev.clone();
    bad_prev.chol_covar[2] = 0.0;
    assert!(matches!(
        lqr::update(&dynamics, &cost, &bad_prev, 1.0, 1.0, &options),
        Err(LqrError::InvalidCholesky { t: 2, .. })
    ));
}

#[test]
fn only_the_upper_triangle_of_a_cholesky_factor_is_read() {
    let shape = Shape::new(5, 3, 3);
    let (dynamics, _, prev) = random_problem(21, shape);
    let mut rng = Rng::new(4);
    let new = random_controller(&mut rng, shape, 0.3, 0.4);
    let marginals = lqr::forward(&dynamics, &new).unwrap();
    let clean = lqr::kl_divergence(&marginals, &new, &prev).unwrap();
    let (mut dirty_new, mut dirty_prev) = (new.clone(), prev.clone());
    for t in 0..5 {
        for (i, j) in [(1, 0), (2, 0), (2, 1)] {
            dirty_new.chol_covar[t * 9 + i * 3 + j] = 7.0;
            dirty_prev.chol_covar[t * 9 + i * 3 + j] = -3.0;
        }
    }
    let dirty = lqr::kl_divergence(&marginals, &dirty_new, &dirty_prev).unwrap();
    assert_eq!(clean, dirty);
}

#[test]
fn a_controller_from_a_covariance_has_its_factor_and_inverse() {
    let shape = Shape::new(4, 3, 3);
    let mut rng = Rng::new(8);
    let truth = random_controller(&mut rng, shape, 0.5, 0.7);
    let built =
        lqr::controller_from_covariance(shape, &truth.gain, &truth.bias, &truth.covar).unwrap();
    assert_eq!(built.gain, truth.gain);
    assert_eq!(built.bias, truth.bias);
    assert!(max_rel(&built.covar, &truth.covar, 1e-12) < 1e-15);
    assert!(max_rel(&built.chol_covar, &truth.chol_covar, 1e-12) < 1e-13);
    assert!(max_rel(&built.inv_covar, &truth.inv_covar, 1e-12) < 1e-12);
    // S̄ = I, K̄ = 0, k̄ = 0 is the zero controller.
    let zero = LinearGaussianController::zero(shape, 1.0);
    let from_identity =
        lqr::controller_from_covariance(shape, &zero.gain, &zero.bias, &zero.covar).unwrap();
    assert_eq!(from_identity, zero);
    // A covariance that is not positive definite at t = 2.
    let mut bad = truth.covar.clone();
    bad[2 * 9] = -1.0;
    assert!(matches!(
        lqr::controller_from_covariance(shape, &truth.gain, &truth.bias, &bad),
        Err(LqrError::CovarianceNotPositiveDefinite { t: 2, .. })
    ));
    let mut nan = truth.bias.clone();
    nan[4] = f64::NAN;
    assert!(matches!(
        lqr::controller_from_covariance(shape, &truth.gain, &nan, &truth.covar),
        Err(LqrError::NonFinite { array: "bias", .. })
    ));
}
