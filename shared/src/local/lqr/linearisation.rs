//! Building a full controller {K̄, k̄, S̄, chol(S̄), S̄⁻¹} from a mean and a covariance, for example
//! a global policy's linearisation (the MDGPS reference of the KL step; the reference code's
//! `PolicyInfo.traj_distr()`).

use faer::Par;
use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt::factor::{cholesky_in_place, cholesky_in_place_scratch};
use faer::linalg::triangular_solve::{
    solve_lower_triangular_in_place, solve_upper_triangular_in_place,
};
use faer::reborrow::{Reborrow, ReborrowMut};

use crate::local::controller::LinearGaussianController;
use crate::local::lqr::backward::{mat, mat_mut};
use crate::local::lqr::error::LqrError;
use crate::local::lqr::view::check;
use crate::shape::Shape;

/// The controller u_t ~ N(K̄_t x_t + k̄_t, S̄_t) with its upper Cholesky factor and inverse
/// computed from `covar`: `gain` (T, dU, dX), `bias` (T, dU), `covar` (T, dU, dU), symmetric
/// positive definite (its lower triangle is read).
pub fn controller_from_covariance(
    shape: Shape,
    gain: &[f64],
    bias: &[f64],
    covar: &[f64],
) -> Result<LinearGaussianController, LqrError> {
    let Shape { t: horizon, dx, du } = shape;
    check("gain", gain, &[horizon, du, dx])?;
    check("bias", bias, &[horizon, du])?;
    check("covar", covar, &[horizon, du, du])?;
    let mut out = LinearGaussianController::zero(shape, 1.0);
    out.gain.copy_from_slice(gain);
    out.bias.copy_from_slice(bias);
    let mut buffer = MemBuffer::new(cholesky_in_place_scratch::<f64>(
        du,
        Par::Seq,
        Default::default(),
    ));
    let stack = MemStack::new(&mut buffer);
    let mut lower = vec![0.0; du * du];
    for t in 0..horizon {
        let range = t * du * du..(t + 1) * du * du;
        // S̄ symmetrised from its lower triangle.
        let s = mat(&covar[range.clone()], du, du);
        let mut sym = mat_mut(&mut out.covar[range.clone()], du, du);
        for i in 0..du {
            for j in 0..=i {
                sym[(i, j)] = s[(i, j)];
                sym[(j, i)] = s[(i, j)];
            }
        }
        lower.copy_from_slice(&out.covar[range.clone()]);
        let mut l = mat_mut(&mut lower, du, du);
        if cholesky_in_place(
            l.rb_mut(),
            Default::default(),
            Par::Seq,
            stack,
            Default::default(),
        )
        .is_err()
        {
            return Err(LqrError::CovarianceNotPositiveDefinite { array: "covar", t });
        }
        let l = l.rb();
        let mut upper = mat_mut(&mut out.chol_covar[range.clone()], du, du);
        for i in 0..du {
            for j in 0..du {
                upper[(i, j)] = if j >= i { l[(j, i)] } else { 0.0 };
            }
        }
        // S̄⁻¹ = L⁻ᵀ L⁻¹.
        let mut inv = mat_mut(&mut out.inv_covar[range], du, du);
        inv.fill(0.0);
        for i in 0..du {
            inv[(i, i)] = 1.0;
        }
        solve_lower_triangular_in_place(l, inv.rb_mut(), Par::Seq);
        solve_upper_triangular_in_place(l.transpose(), inv.rb_mut(), Par::Seq);
        for i in 0..du {
            for j in i + 1..du {
                let v = 0.5 * (inv[(i, j)] + inv[(j, i)]);
                inv[(i, j)] = v;
                inv[(j, i)] = v;
            }
        }
    }
    Ok(out)
}
