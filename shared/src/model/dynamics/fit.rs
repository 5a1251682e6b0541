//! The per-time-step dynamics fit with a normal-inverse-Wishart prior (the reference's
//! `DynamicsLRPrior.fit` and `gauss_fit_joint_prior`), and the initial-state estimate.
//!
//! At each t < T − 1, over the N samples' points y = [x_t; u_t; x_{t+1}] with mean μ̂ and
//! (population) covariance S, and the step's prior (μ0, Φ, m, n0):
//!
//! Σ = (N S + Φ + (N m / (N + m)) (μ̂ − μ0)(μ̂ − μ0)ᵀ) / (N + n0), plus a regularisation of the
//! xu block, then conditioning on xu: F = (Σ_xu,xu⁻¹ Σ_xu,x')ᵀ, f = μ̂_x' − F μ̂_xu and
//! Σ_dyn = Σ_x'x' − F Σ_xu,xu Fᵀ. Step T − 1 stays zero.

use faer::linalg::matmul::matmul;
use faer::linalg::matmul::triangular::{BlockStructure, matmul as triangular_matmul};
use faer::linalg::triangular_solve::{
    solve_lower_triangular_in_place, solve_upper_triangular_in_place,
};
use faer::{Accum, MatMut, MatRef, Par};

use super::LinearGaussianDynamics;
use super::error::DynamicsError;
use super::input::{check_samples, transition_point};
use super::linalg::{CholeskyScratch, clear_upper_simd_state, mirror_lower};
use super::prior::{GmmPrior, InitialStatePrior, StepPriors, mean_var_x0};
use crate::shape::Shape;

/// How the regularisation constant is added to the xu block of the joint covariance Σ before
/// conditioning.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum XuRegularization {
    /// reg · I on the xu block (the default, and what docs/design.md §4 and the paper describe).
    ///
    /// This is a true ridge: it bounds the smallest eigenvalue of Σ_xu,xu below by reg, so the
    /// conditioning is well posed even without a prior or with fewer samples than dX + dU.
    #[default]
    Identity,
    /// reg added to *every* entry of the xu block (a constant block reg · 11ᵀ): what the
    /// reference code does (`sig_reg[it, it] = regularization`). That is a rank-one change
    /// that leaves Σ_xu,xu singular in all other directions, so it regularises almost nothing;
    /// select it only to reproduce the reference's numbers.
    ConstantBlock,
}

/// Settings of the fit. The defaults are the reference cases' values.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitOptions {
    /// The regularisation constant, 1e-6.
    pub regularization: f64,
    /// How it is applied to the xu block (default [`XuRegularization::Identity`]).
    pub xu_regularization: XuRegularization,
    /// Floor of the per-coordinate variance of x_0 in the initial-state covariance, 1e-6.
    pub initial_state_var: f64,
}

impl Default for FitOptions {
    fn default() -> Self {
        Self {
            regularization: 1e-6,
            xu_regularization: XuRegularization::Identity,
            initial_state_var: 1e-6,
        }
    }
}

impl FitOptions {
    /// The reference code's behaviour (constant-block regularisation), for the reference tests.
    pub fn reference() -> Self {
        Self {
            xu_regularization: XuRegularization::ConstantBlock,
            ..Self::default()
        }
    }

    fn validate(&self) -> Result<(), DynamicsError> {
        if !(self.regularization.is_finite() && self.regularization >= 0.0) {
            return Err(DynamicsError::InvalidOption {
                name: "regularization",
                reason: "must be finite and non-negative",
            });
        }
        if !(self.initial_state_var.is_finite() && self.initial_state_var >= 0.0) {
            return Err(DynamicsError::InvalidOption {
                name: "initial_state_var",
                reason: "must be finite and non-negative",
            });
        }
        Ok(())
    }
}

/// Updates the GMM prior with the samples and fits the dynamics to them: the reference's
/// Errors unless `x` and `u` hold `n` samples of `shape` and there are at least the two a fit
/// needs.
fn check_fit_samples(x: &[f64], u: &[f64], shape: Shape, n: usize) -> Result<(), DynamicsError> {
    check_samples(x, u, shape, n)?;
    if n < 2 {
        return Err(DynamicsError::TooFewSamples { n, min: 2 });
    }
    Ok(())
}

/// `update_prior` + `fit` + initial-state estimate, in one call.
///
/// `x` is (n, T, dX) and `u` (n, T, dU), flat row-major. The prior keeps its last
/// `max_samples − 1` trajectories across calls (the current ones included) and refits its GMM
/// (warm-started when K is unchanged); every step's prior comes from it. Needs n ≥ 2.
pub fn fit_dynamics(
    x: &[f64],
    u: &[f64],
    shape: Shape,
    n: usize,
    prior: &mut GmmPrior,
    options: &FitOptions,
) -> Result<LinearGaussianDynamics, DynamicsError> {
    check_fit_samples(x, u, shape, n)?;
    options.validate()?;
    prior.update(x, u, shape, n)?;
    fit(x, u, shape, n, Some(prior), options)
}

/// Fits the dynamics to the samples with the prior's current state (no update), or with no
/// prior at all (`None`: the maximum-likelihood Gaussian per step, plus the regularisation).
pub fn fit(
    x: &[f64],
    u: &[f64],
    shape: Shape,
    n: usize,
    prior: Option<&GmmPrior>,
    options: &FitOptions,
) -> Result<LinearGaussianDynamics, DynamicsError> {
    check_fit_samples(x, u, shape, n)?;
    match prior {
        Some(p) => {
            let steps = p.eval_steps(x, u, shape, n)?;
            let x0 = p.initial_state()?;
            fit_with_priors(x, u, shape, n, Some(&steps), Some(&x0), options)
        }
        None => fit_with_priors(x, u, shape, n, None, None, options),
    }
}

/// The fit with explicitly given per-step priors and initial-state prior (either may be absent).
pub fn fit_with_priors(
    x: &[f64],
    u: &[f64],
    shape: Shape,
    n: usize,
    steps: Option<&StepPriors>,
    x0_prior: Option<&InitialStatePrior>,
    options: &FitOptions,
) -> Result<LinearGaussianDynamics, DynamicsError> {
    check_fit_samples(x, u, shape, n)?;
    options.validate()?;
    let (tt, dx, nxu, d) = (shape.t, shape.dx, shape.n(), shape.d());
    if let Some(sp) = steps
        && (sp.dim != d || sp.steps() != tt - 1 || sp.phi.len() != (tt - 1) * d * d)
    {
        return Err(DynamicsError::Length {
            array: "step priors",
            layout: format!("T − 1 = {} steps of D = {d}", tt - 1),
            expected: (tt - 1) * d * d,
            actual: sp.phi.len(),
        });
    }
    if let Some(p) = x0_prior
        && (p.mu0.len() != dx || p.phi.len() != dx * dx)
    {
        return Err(DynamicsError::Length {
            array: "initial-state prior",
            layout: format!("μ0 (dX) and Φ (dX, dX) with dX = {dx}"),
            expected: dx * dx,
            actual: p.phi.len(),
        });
    }

    let mut out = LinearGaussianDynamics::zeros(shape);
    let fit_steps = |range: std::ops::Range<usize>, out: &mut LinearGaussianDynamics| {
        let mut w = StepWork::new(shape, n);
        for t in range {
            let prior_t = steps.map(|sp| StepPrior {
                mu0: &sp.mu0[t * d..(t + 1) * d],
                phi: &sp.phi[t * d * d..(t + 1) * d * d],
                m: sp.m[t],
                n0: sp.n0[t],
            });
            let samples = Samples { x, u, shape, n };
            fit_step(samples, t, prior_t, options, &mut w, out)?;
            let ok = out.fm[t * dx * nxu..(t + 1) * dx * nxu]
                .iter()
                .chain(&out.fv[t * dx..(t + 1) * dx])
                .chain(&out.dynsig[t * dx * dx..(t + 1) * dx * dx])
                .all(|v| v.is_finite());
            if !ok {
                return Err(DynamicsError::FitNotFinite { t });
            }
        }
        Ok(())
    };
    let parts = crate::parallel::threads().min(tt - 1);
    let per_part = (tt - 1).div_ceil(parts.max(1));
    if crate::parallel::worth_splitting(parts, per_part * (d * d * n + nxu * nxu * nxu)) {
        // Each run of steps on its own, into its own copy, then the runs copied in step order:
        // the same numbers, and the same (first failing step's) error, as on one thread.
        use rayon::prelude::*;
        let ranges: Vec<_> = (0..parts)
            .map(|p| p * per_part..((p + 1) * per_part).min(tt - 1))
            .collect();
        let fitted: Vec<_> = crate::parallel::pool().install(|| {
            ranges
                .par_iter()
                .map(|r| {
                    let mut part = LinearGaussianDynamics::zeros(shape);
                    fit_steps(r.clone(), &mut part).map(|()| part)
                })
                .collect()
        });
        for (r, part) in ranges.into_iter().zip(fitted) {
            let part = part?;
            for (dst, src, len) in [
                (&mut out.fm, &part.fm, dx * nxu),
                (&mut out.fv, &part.fv, dx),
                (&mut out.dynsig, &part.dynsig, dx * dx),
            ] {
                dst[r.start * len..r.end * len].copy_from_slice(&src[r.start * len..r.end * len]);
            }
        }
    } else {
        fit_steps(0..tt - 1, &mut out)?;
    }
    initial_state(x, shape, n, x0_prior, options, &mut out);
    Ok(out)
}

/// One step's prior, borrowed.
#[derive(Clone, Copy)]
struct StepPrior<'a> {
    mu0: &'a [f64],
    phi: &'a [f64],
    m: f64,
    n0: f64,
}

/// Buffers reused across the steps of one fit.
struct StepWork {
    /// D × N column-major: the points, then centred.
    ys: Vec<f64>,
    /// D: μ̂.
    mean: Vec<f64>,
    /// D × D: Σ.
    sigma: Vec<f64>,
    /// n × n: the xu block, then (regularised copy, and) its Cholesky factor.
    xu: Vec<f64>,
    xu_factor: Vec<f64>,
    /// n × dX column-major: L⁻¹ Σ_xu,x'.
    z: Vec<f64>,
    /// dX × dX: Zᵀ Z.
    zz: Vec<f64>,
    chol: CholeskyScratch,
}

impl StepWork {
    fn new(shape: Shape, n: usize) -> Self {
        let (dx, nxu, d) = (shape.dx, shape.n(), shape.d());
        Self {
            ys: vec![0.0; d * n],
            mean: vec![0.0; d],
            sigma: vec![0.0; d * d],
            xu: vec![0.0; nxu * nxu],
            xu_factor: vec![0.0; nxu * nxu],
            z: vec![0.0; nxu * dx],
            zz: vec![0.0; dx * dx],
            chol: CholeskyScratch::new(nxu),
        }
    }
}

/// The N samples a fit reads: states `x` (N, T, dX) and actions `u` (N, T, dU), row-major.
#[derive(Clone, Copy)]
struct Samples<'a> {
    x: &'a [f64],
    u: &'a [f64],
    shape: Shape,
    n: usize,
}

/// Fits step t into `out`: the samples' joint Gaussian over [x_t; u_t; x_{t+1}], with the
/// step's prior if any, regularised and conditioned on xu.
fn fit_step(
    samples: Samples<'_>,
    t: usize,
    prior: Option<StepPrior<'_>>,
    options: &FitOptions,
    w: &mut StepWork,
    out: &mut LinearGaussianDynamics,
) -> Result<(), DynamicsError> {
    let Samples { x, u, shape, n } = samples;
    sample_moments(x, u, shape, n, t, w);
    let d = shape.d();
    let nf = n as f64;
    match prior {
        Some(p) => apply_prior(&p, nf, d, w),
        None => w.sigma.iter_mut().for_each(|v| *v /= nf),
    }
    regularize_xu(options, shape.n(), d, &mut w.sigma);
    conditional_covariance(shape, t, w, out)?;
    conditional_mean(shape, t, w, out);
    Ok(())
}

/// The points y_s = [x_t; u_t; x_{t+1}] of the N samples, their mean μ̂ into `w.mean`, the
/// points centred, and N S = Σ_s (y_s − μ̂)(y_s − μ̂)ᵀ into `w.sigma`.
fn sample_moments(x: &[f64], u: &[f64], shape: Shape, n: usize, t: usize, w: &mut StepWork) {
    let d = shape.d();
    let nf = n as f64;
    for s in 0..n {
        transition_point(x, u, shape, s, t, &mut w.ys[s * d..(s + 1) * d]);
    }
    // μ̂ (equal sample weights 1/N, as the reference's dwts).
    let weight = 1.0 / nf;
    w.mean.iter_mut().for_each(|v| *v = 0.0);
    for col in w.ys.chunks_exact(d) {
        for (m, &y) in w.mean.iter_mut().zip(col) {
            *m += y * weight;
        }
    }
    for col in w.ys.chunks_exact_mut(d) {
        for (y, &m) in col.iter_mut().zip(&w.mean) {
            *y -= m;
        }
    }
    let centred = MatRef::from_column_major_slice(&w.ys, d, n);
    triangular_matmul(
        MatMut::from_column_major_slice_mut(&mut w.sigma, d, d),
        BlockStructure::TriangularLower,
        Accum::Replace,
        centred,
        BlockStructure::Rectangular,
        centred.transpose(),
        BlockStructure::Rectangular,
        1.0,
        Par::Seq,
    );
    clear_upper_simd_state();
    mirror_lower(&mut w.sigma, d);
}

/// Σ = (N S + Φ + (N m/(N + m)) δ δᵀ) / (N + n0) with δ = μ̂ − μ0, in place of N S in
/// `w.sigma`, then made exactly symmetric.
fn apply_prior(p: &StepPrior<'_>, nf: f64, d: usize, w: &mut StepWork) {
    let c = nf * p.m / (nf + p.m);
    let denom = nf + p.n0;
    for a in 0..d {
        let da = w.mean[a] - p.mu0[a];
        for b in 0..d {
            let db = w.mean[b] - p.mu0[b];
            let i = a * d + b;
            w.sigma[i] = (w.sigma[i] + p.phi[i] + c * da * db) / denom;
        }
    }
    // Φ from the prior is symmetric to rounding; make Σ exactly symmetric.
    for a in 0..d {
        for b in a + 1..d {
            let v = 0.5 * (w.sigma[a * d + b] + w.sigma[b * d + a]);
            w.sigma[a * d + b] = v;
            w.sigma[b * d + a] = v;
        }
    }
}

/// Adds the regularisation to the xu block (the first `nxu` rows and columns) of the D × D
/// `sigma`, as `options` says.
fn regularize_xu(options: &FitOptions, nxu: usize, d: usize, sigma: &mut [f64]) {
    let reg = options.regularization;
    match options.xu_regularization {
        XuRegularization::Identity => {
            for j in 0..nxu {
                sigma[j * d + j] += reg;
            }
        }
        XuRegularization::ConstantBlock => {
            for a in 0..nxu {
                for b in 0..nxu {
                    sigma[a * d + b] += reg;
                }
            }
        }
    }
}

/// Σ_xu,xu = L Lᵀ into `w.xu_factor`, Z = L⁻¹ Σ_xu,x' into `w.z`, and
/// Σ_dyn = Σ_x'x' − Zᵀ Z into `out` at t.
fn conditional_covariance(
    shape: Shape,
    t: usize,
    w: &mut StepWork,
    out: &mut LinearGaussianDynamics,
) -> Result<(), DynamicsError> {
    let (dx, nxu, d) = (shape.dx, shape.n(), shape.d());
    for a in 0..nxu {
        w.xu[a * nxu..(a + 1) * nxu].copy_from_slice(&w.sigma[a * d..a * d + nxu]);
    }
    w.chol
        .factor_with_jitter(&mut w.xu, &mut w.xu_factor, nxu)
        .ok_or(DynamicsError::NotPositiveDefinite {
            what: "xu block of the joint covariance at t =",
            index: t,
        })?;
    let l = MatRef::from_column_major_slice(&w.xu_factor, nxu, nxu);
    // Z = L⁻¹ Σ_xu,x' (n × dX, column a = column nxu + a of Σ restricted to the xu rows).
    for a in 0..dx {
        let col = (nxu + a) * d;
        w.z[a * nxu..(a + 1) * nxu].copy_from_slice(&w.sigma[col..col + nxu]);
    }
    solve_lower_triangular_in_place(
        l,
        MatMut::from_column_major_slice_mut(&mut w.z, nxu, dx),
        Par::Seq,
    );
    clear_upper_simd_state();
    // Σ_dyn = Σ_x'x' − F Σ_xu,xu Fᵀ = Σ_x'x' − Zᵀ Z.
    let z = MatRef::from_column_major_slice(&w.z, nxu, dx);
    matmul(
        MatMut::from_column_major_slice_mut(&mut w.zz, dx, dx),
        Accum::Replace,
        z.transpose(),
        z,
        1.0,
        Par::Seq,
    );
    clear_upper_simd_state();
    let dynsig = &mut out.dynsig[t * dx * dx..(t + 1) * dx * dx];
    for a in 0..dx {
        for b in 0..dx {
            let sxx = w.sigma[(nxu + a) * d + nxu + b];
            dynsig[a * dx + b] = sxx - 0.5 * (w.zz[a * dx + b] + w.zz[b * dx + a]);
        }
    }
    Ok(())
}

/// F = (L⁻ᵀ Z)ᵀ and f = μ̂_x' − F μ̂_xu into `out` at t, from the factor L in `w.xu_factor`
/// and Z in `w.z`.
fn conditional_mean(shape: Shape, t: usize, w: &StepWork, out: &mut LinearGaussianDynamics) {
    let (dx, nxu) = (shape.dx, shape.n());
    let l = MatRef::from_column_major_slice(&w.xu_factor, nxu, nxu);
    // Fᵀ = L⁻ᵀ Z: F (dX, n) row-major is Fᵀ (n × dX) column-major, solved in place in the output.
    let fm = &mut out.fm[t * dx * nxu..(t + 1) * dx * nxu];
    fm.copy_from_slice(&w.z);
    solve_upper_triangular_in_place(
        l.transpose(),
        MatMut::from_column_major_slice_mut(fm, nxu, dx),
        Par::Seq,
    );
    clear_upper_simd_state();
    let fv = &mut out.fv[t * dx..(t + 1) * dx];
    for a in 0..dx {
        let row = &fm[a * nxu..(a + 1) * nxu];
        let pred: f64 = row.iter().zip(&w.mean[..nxu]).map(|(f, m)| f * m).sum();
        fv[a] = w.mean[nxu + a] - pred;
    }
}

/// x0mu = mean of x_0; x0sigma = diag(max(var x_0, initial_state_var)), plus, with a prior,
/// Φ + (N m/(N + m)) (x0mu − μ0)(x0mu − μ0)ᵀ / (N + n0) (the reference's `_update_dynamics`,
/// which adds Φ without dividing it by N + n0).
fn initial_state(
    x: &[f64],
    shape: Shape,
    n: usize,
    prior: Option<&InitialStatePrior>,
    options: &FitOptions,
    out: &mut LinearGaussianDynamics,
) {
    let dx = shape.dx;
    let (mean, var) = mean_var_x0(x, n, shape.t, dx);
    out.x0sigma.iter_mut().for_each(|v| *v = 0.0);
    for (j, v) in var.iter().enumerate() {
        out.x0sigma[j * dx + j] = v.max(options.initial_state_var);
    }
    if let Some(p) = prior {
        let nf = n as f64;
        let c = nf * p.m / (nf + p.m);
        for a in 0..dx {
            for b in 0..dx {
                let outer = (mean[a] - p.mu0[a]) * (mean[b] - p.mu0[b]);
                out.x0sigma[a * dx + b] += p.phi[a * dx + b] + c * outer / (nf + p.n0);
            }
        }
    }
    out.x0mu = mean;
}
