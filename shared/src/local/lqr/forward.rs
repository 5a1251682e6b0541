//! The forward pass: the state-action marginals N(μ_t, Σ_t) of a controller under linear-Gaussian
//! dynamics, from x_0 ~ N(x0mu, x0sigma).
//!
//! With z_t = [x_t; u_t] and u_t = K_t x_t + k_t + noise of covariance C_t:
//! μ_u = K μ_x + k, Σ_ux = K Σ_xx, Σ_xu = Σ_uxᵀ, Σ_uu = K Σ_xx Kᵀ + C, and then
//! μ_{t+1,x} = F μ_t + f, Σ_{t+1,xx} = F Σ_t Fᵀ + Σ_dyn (symmetrised).

use faer::Accum;
use faer::MatRef;
use faer::Par;
use faer::linalg::matmul::matmul;
use faer::reborrow::{Reborrow, ReborrowMut};

use crate::local::lqr::backward::{mat, mat_mut};
use crate::local::lqr::error::LqrError;
use crate::local::lqr::view::all_finite;
use crate::local::lqr::view::{
    ControllerRef, ControllerRole, DynamicsRef, Marginals, check_len, same_shape,
};
use crate::shape::Shape;

/// The marginals of `controller` under `dynamics`.
pub fn forward<'a>(
    dynamics: impl Into<DynamicsRef<'a>>,
    controller: impl Into<ControllerRef<'a>>,
) -> Result<Marginals, LqrError> {
    let dynamics = dynamics.into();
    let mut marginals = Marginals::zeros(dynamics.shape);
    forward_into(
        dynamics,
        controller.into(),
        &mut marginals.mu,
        &mut marginals.sigma,
    )?;
    Ok(marginals)
}

/// The marginals of `controller` under `dynamics`, written into `mu` (T, n) and `sigma`
/// (T, n, n). Checks shapes and finiteness of the inputs first.
pub fn forward_into(
    dynamics: DynamicsRef<'_>,
    controller: ControllerRef<'_>,
    mu: &mut [f64],
    sigma: &mut [f64],
) -> Result<(), LqrError> {
    let shape = dynamics.shape;
    same_shape("controller", shape, controller.shape)?;
    dynamics.validate()?;
    controller.validate(ControllerRole::New)?;
    let (t, n) = (shape.t, shape.n());
    check_len("output.mu", mu.len(), &[t, n])?;
    check_len("output.sigma", sigma.len(), &[t, n, n])?;
    let mut scratch = vec![0.0; shape.dx * n];
    forward_prepared(&dynamics, &controller, mu, sigma, &mut scratch)
}

/// The forward pass on checked inputs; `scratch` holds dX·n values.
pub(crate) fn forward_prepared(
    dynamics: &DynamicsRef<'_>,
    controller: &ControllerRef<'_>,
    mu: &mut [f64],
    sigma: &mut [f64],
    scratch: &mut [f64],
) -> Result<(), LqrError> {
    let shape = dynamics.shape;
    let Shape { t: horizon, dx, du } = shape;
    let n = shape.n();
    if horizon == 0 {
        return Ok(());
    }

    // Σ_0,xx = x0sigma, μ_0,x = x0mu.
    {
        let mut s0 = mat_mut(&mut sigma[..n * n], n, n);
        s0.rb_mut()
            .submatrix_mut(0, 0, dx, dx)
            .copy_from(mat(dynamics.x0sigma, dx, dx));
        mu[..dx].copy_from_slice(dynamics.x0mu);
    }

    for t in 0..horizon {
        let gain = mat(&controller.gain[t * du * dx..(t + 1) * du * dx], du, dx);
        let bias = &controller.bias[t * du..(t + 1) * du];
        let covar = mat(&controller.covar[t * du * du..(t + 1) * du * du], du, du);
        let (sigma_done, sigma_rest) = sigma.split_at_mut((t + 1) * n * n);
        let sigma_t = &mut sigma_done[t * n * n..];
        let (mu_done, mu_rest) = mu.split_at_mut((t + 1) * n);
        let mu_t = &mut mu_done[t * n..];

        {
            let s = mat_mut(sigma_t, n, n);
            let (top, bottom) = s.split_at_row_mut(dx);
            let (s_xx, mut s_xu) = top.split_at_col_mut(dx);
            let (mut s_ux, mut s_uu) = bottom.split_at_col_mut(dx);
            let s_xx = s_xx.rb();
            // Σ_ux = K Σ_xx, Σ_xu = Σ_uxᵀ, Σ_uu = Σ_ux Kᵀ + C.
            matmul(s_ux.rb_mut(), Accum::Replace, gain, s_xx, 1.0, Par::Seq);
            s_xu.copy_from(s_ux.rb().transpose());
            s_uu.copy_from(covar);
            matmul(
                s_uu.rb_mut(),
                Accum::Add,
                s_ux.rb(),
                gain.transpose(),
                1.0,
                Par::Seq,
            );
        }
        symmetrise_block(sigma_t, n, dx, du);
        {
            // μ_u = K μ_x + k.
            let (mu_x, mu_u) = mu_t.split_at_mut(dx);
            affine(mu_u, bias, gain, mu_x);
        }

        if t + 1 < horizon {
            let fm = mat(&dynamics.fm[t * dx * n..(t + 1) * dx * n], dx, n);
            let s = mat(sigma_t, n, n);
            // F Σ_t (dX, n), then Σ_{t+1,xx} = (F Σ_t) Fᵀ + Σ_dyn.
            let mut fs = mat_mut(scratch, dx, n);
            matmul(fs.rb_mut(), Accum::Replace, fm, s, 1.0, Par::Seq);
            let next = &mut sigma_rest[..n * n];
            {
                let mut s_next = mat_mut(next, n, n).submatrix_mut(0, 0, dx, dx);
                s_next.copy_from(mat(
                    &dynamics.dynsig[t * dx * dx..(t + 1) * dx * dx],
                    dx,
                    dx,
                ));
                matmul(
                    s_next.rb_mut(),
                    Accum::Add,
                    fs.rb(),
                    fm.transpose(),
                    1.0,
                    Par::Seq,
                );
            }
            symmetrise_leading(next, n, dx);
            // μ_{t+1,x} = F μ_t + f.
            affine(
                &mut mu_rest[..dx],
                &dynamics.fv[t * dx..(t + 1) * dx],
                fm,
                mu_t,
            );
        }
        if !all_finite(sigma_t) || !all_finite(mu_t) {
            return Err(LqrError::NonFiniteResult {
                quantity: "state-action marginals",
                t,
            });
        }
    }
    Ok(())
}

/// `out = offset + m v`, the matrix `m` (out's length × v's length).
fn affine(out: &mut [f64], offset: &[f64], m: MatRef<'_, f64>, v: &[f64]) {
    out.copy_from_slice(offset);
    let (rows, cols) = (out.len(), v.len());
    matmul(
        mat_mut(out, rows, 1),
        Accum::Add,
        m,
        mat(v, cols, 1),
        1.0,
        Par::Seq,
    );
}

/// Symmetrises the Σ_uu block of a row-major (n, n) matrix (Σ_xu = Σ_uxᵀ is exact already).
fn symmetrise_block(a: &mut [f64], n: usize, dx: usize, du: usize) {
    for i in 0..du {
        for j in i + 1..du {
            let (r, c) = (dx + i, dx + j);
            let s = 0.5 * (a[r * n + c] + a[c * n + r]);
            a[r * n + c] = s;
            a[c * n + r] = s;
        }
    }
}

/// Symmetrises the leading (m, m) block of a row-major (n, n) matrix.
fn symmetrise_leading(a: &mut [f64], n: usize, m: usize) {
    for i in 0..m {
        for j in i + 1..m {
            let s = 0.5 * (a[i * n + j] + a[j * n + i]);
            a[i * n + j] = s;
            a[j * n + i] = s;
        }
    }
}
