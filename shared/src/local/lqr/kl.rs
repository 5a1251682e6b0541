//! The KL divergence KL(p_new ‖ p_ref) between the trajectory distributions of two
//! linear-Gaussian controllers under the same dynamics, evaluated under the new controller's
//! state marginals (the reference code's `traj_distr_kl`).
//!
//! Because both trajectory distributions share the dynamics, the divergence is the sum over t of
//! E_{x_t ~ p_new}[KL(p_new(u_t | x_t) ‖ p_ref(u_t | x_t))], and each term is
//!
//! ½ [tr(C_ref⁻¹ C_new) − dU + log|C_ref| − log|C_new|
//!    + (ΔK μ_x + Δk)ᵀ C_ref⁻¹ (ΔK μ_x + Δk) + tr(ΔKᵀ C_ref⁻¹ ΔK Σ_xx)],
//!
//! ΔK = K_ref − K_new, Δk = k_ref − k_new, clipped below at 0 as the reference does. This is the
//! same quantity as the reference's formula (which expands E[log p_new − log p_ref] over the
//! joint (x, u) marginal), written so that no large terms cancel: it needs only the state block of
//! the marginals (μ_x, Σ_xx), and every term is computed from the Cholesky factors
//! (tr(C_ref⁻¹ C_new) = ‖U_ref⁻ᵀ U_newᵀ‖², the quadratic forms as squared norms after a
//! triangular solve with U_refᵀ).

use faer::linalg::matmul::matmul;
use faer::linalg::triangular_solve::solve_lower_triangular_in_place;
use faer::reborrow::{Reborrow, ReborrowMut};
use faer::{Accum, Par};

use crate::local::lqr::backward::{mat, mat_mut};
use crate::local::lqr::error::LqrError;
use crate::local::lqr::view::{ControllerRef, ControllerRole, MarginalsRef, check_len, same_shape};
use crate::shape::Shape;

/// The KL divergence in total and per time step.
#[derive(Debug, Clone, PartialEq)]
pub struct Kl {
    /// Σ_t KL_t.
    pub total: f64,
    /// KL_t, (T).
    pub per_t: Vec<f64>,
}

/// Preallocated buffers of the KL for one shape.
#[derive(Debug, Clone)]
pub struct KlWorkspace {
    shape: Shape,
    /// U_ref⁻ᵀ ΔK (dU, dX), then (U_ref⁻ᵀ ΔK) Σ_xx (dU, dX).
    g: Vec<f64>,
    h: Vec<f64>,
    /// U_ref⁻ᵀ (ΔK μ_x + Δk) (dU).
    d: Vec<f64>,
    /// U_ref⁻ᵀ U_newᵀ (dU, dU).
    w: Vec<f64>,
}

impl KlWorkspace {
    /// Buffers for shape `shape`.
    pub fn new(shape: Shape) -> Self {
        let Shape { dx, du, .. } = shape;
        Self {
            shape,
            g: vec![0.0; du * dx],
            h: vec![0.0; du * dx],
            d: vec![0.0; du],
            w: vec![0.0; du * du],
        }
    }

    /// KL(p_new ‖ p_ref) under `marginals` (the new controller's, from the forward pass),
    /// per time step into `per_t` (T); returns the total. Checks every input first.
    pub fn run(
        &mut self,
        marginals: MarginalsRef<'_>,
        new: ControllerRef<'_>,
        reference: ControllerRef<'_>,
        per_t: &mut [f64],
    ) -> Result<f64, LqrError> {
        same_shape("marginals", self.shape, marginals.shape)?;
        same_shape("new controller", self.shape, new.shape)?;
        same_shape("reference controller", self.shape, reference.shape)?;
        marginals.validate()?;
        new.validate(ControllerRole::New)?;
        reference.validate(ControllerRole::Reference)?;
        check_len("output.kl_per_t", per_t.len(), &[self.shape.t])?;
        check_cholesky_diagonal("controller.chol_covar", new.chol_covar, self.shape)?;
        check_cholesky_diagonal("reference.chol_covar", reference.chol_covar, self.shape)?;
        let total = self.run_prepared(&marginals, &new, &reference, per_t);
        finite_kl(total, per_t)
    }

    /// The KL on checked inputs.
    pub(crate) fn run_prepared(
        &mut self,
        marginals: &MarginalsRef<'_>,
        new: &ControllerRef<'_>,
        reference: &ControllerRef<'_>,
        per_t: &mut [f64],
    ) -> f64 {
        let Shape { t: horizon, dx, du } = self.shape;
        let n = self.shape.n();
        let mut total = 0.0;
        for (t, kl_t) in per_t.iter_mut().enumerate().take(horizon) {
            let gsl = t * du * dx..(t + 1) * du * dx;
            let bsl = t * du..(t + 1) * du;
            let csl = t * du * du..(t + 1) * du * du;
            let u_ref = mat(&reference.chol_covar[csl.clone()], du, du);
            let u_new = mat(&new.chol_covar[csl], du, du);
            let mu_x = &marginals.mu[t * n..t * n + dx];
            let sigma = mat(&marginals.sigma[t * n * n..(t + 1) * n * n], n, n);
            let sigma_xx = sigma.submatrix(0, 0, dx, dx);

            // log|C| = 2 Σ log diag U.
            let mut logdet_ref = 0.0;
            let mut logdet_new = 0.0;
            for i in 0..du {
                logdet_ref += 2.0 * u_ref[(i, i)].ln();
                logdet_new += 2.0 * u_new[(i, i)].ln();
            }

            // tr(C_ref⁻¹ C_new) = ‖U_ref⁻ᵀ U_newᵀ‖²_F.
            // (Only the upper triangles of the factors are read, as in the reference.)
            let mut w = mat_mut(&mut self.w, du, du);
            for i in 0..du {
                for j in 0..du {
                    w[(i, j)] = if i >= j { u_new[(j, i)] } else { 0.0 };
                }
            }
            solve_lower_triangular_in_place(u_ref.transpose(), w.rb_mut(), Par::Seq);
            let trace = self.w.iter().map(|v| v * v).sum::<f64>();

            // ΔK, Δk and the mean difference ΔK μ_x + Δk.
            for ((g, &kr), &kn) in self
                .g
                .iter_mut()
                .zip(&reference.gain[gsl.clone()])
                .zip(&new.gain[gsl])
            {
                *g = kr - kn;
            }
            for (i, d) in self.d.iter_mut().enumerate() {
                let row = &self.g[i * dx..(i + 1) * dx];
                let dk = reference.bias[bsl.start + i] - new.bias[bsl.start + i];
                *d = dk + row.iter().zip(mu_x).map(|(a, b)| a * b).sum::<f64>();
            }
            let mut d = mat_mut(&mut self.d, du, 1);
            solve_lower_triangular_in_place(u_ref.transpose(), d.rb_mut(), Par::Seq);
            let mean_term = self.d.iter().map(|v| v * v).sum::<f64>();

            // tr(ΔKᵀ C_ref⁻¹ ΔK Σ_xx) = Σ G ∘ (G Σ_xx), G = U_ref⁻ᵀ ΔK.
            let mut g = mat_mut(&mut self.g, du, dx);
            solve_lower_triangular_in_place(u_ref.transpose(), g.rb_mut(), Par::Seq);
            let mut h = mat_mut(&mut self.h, du, dx);
            matmul(h.rb_mut(), Accum::Replace, g.rb(), sigma_xx, 1.0, Par::Seq);
            let state_term = self.g.iter().zip(&self.h).map(|(a, b)| a * b).sum::<f64>();

            let value =
                0.5 * (trace - du as f64 + logdet_ref - logdet_new + mean_term + state_term);
            *kl_t = value.max(0.0);
            total += *kl_t;
        }
        total
    }
}

/// KL(p_new ‖ p_ref) under `marginals` (the new controller's, from the forward pass), in total
/// and per time step.
pub fn kl_divergence<'a>(
    marginals: impl Into<MarginalsRef<'a>>,
    new: impl Into<ControllerRef<'a>>,
    reference: impl Into<ControllerRef<'a>>,
) -> Result<Kl, LqrError> {
    let marginals = marginals.into();
    let mut per_t = vec![0.0; marginals.shape.t];
    let total = KlWorkspace::new(marginals.shape).run(
        marginals,
        new.into(),
        reference.into(),
        &mut per_t,
    )?;
    Ok(Kl { total, per_t })
}

/// Errors naming the first time step whose KL overflowed (finite inputs, non-finite KL).
pub(crate) fn finite_kl(total: f64, per_t: &[f64]) -> Result<f64, LqrError> {
    if total.is_finite() {
        return Ok(total);
    }
    let t = per_t.iter().position(|v| !v.is_finite()).unwrap_or(0);
    Err(LqrError::NonFiniteResult {
        quantity: "KL divergence",
        t,
    })
}

/// Errors unless every diagonal entry of every (dU, dU) factor is positive.
pub(crate) fn check_cholesky_diagonal(
    array: &'static str,
    chol: &[f64],
    shape: Shape,
) -> Result<(), LqrError> {
    let du = shape.du;
    for t in 0..shape.t {
        for i in 0..du {
            let value = chol[t * du * du + i * du + i];
            if value.is_nan() || value <= 0.0 {
                return Err(LqrError::InvalidCholesky { array, t, value });
            }
        }
    }
    Ok(())
}
