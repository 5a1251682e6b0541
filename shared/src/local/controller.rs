//! Time-varying linear-Gaussian controllers p(u_t | x_t) = N(K_t x_t + k_t, C_t).

use crate::codec::{CodecError, Reader, Writer};
use crate::shape::Shape;

/// A time-varying linear-Gaussian controller {K_t, k_t, C_t}, with the Cholesky factor and the
/// inverse of C_t kept beside it.
///
/// Layout (row-major): `gain` (T, dU, dX), `bias` (T, dU), `covar`, `chol_covar`, `inv_covar`
/// (T, dU, dU). `chol_covar[t]` is UPPER triangular with C_t = cholᵀ chol (the reference code's
/// convention), so an action is u = K x + k + cholᵀ ξ with ξ ~ N(0, I).
#[derive(Debug, Clone, PartialEq)]
pub struct LinearGaussianController {
    /// T, dX, dU.
    pub shape: Shape,
    /// K_t, (T, dU, dX).
    pub gain: Vec<f64>,
    /// k_t, (T, dU).
    pub bias: Vec<f64>,
    /// C_t, (T, dU, dU).
    pub covar: Vec<f64>,
    /// Upper Cholesky factor of C_t, (T, dU, dU).
    pub chol_covar: Vec<f64>,
    /// C_t⁻¹ (the controller's precision; Q_uu of the LQR), (T, dU, dU).
    pub inv_covar: Vec<f64>,
}

impl LinearGaussianController {
    /// K = 0, k = 0, C = var · I at every step.
    pub fn zero(shape: Shape, var: f64) -> Self {
        let (t, dx, du) = (shape.t, shape.dx, shape.du);
        let mut covar = vec![0.0; t * du * du];
        let mut chol = vec![0.0; t * du * du];
        let mut inv = vec![0.0; t * du * du];
        for s in 0..t {
            for i in 0..du {
                let o = s * du * du + i * du + i;
                covar[o] = var;
                chol[o] = var.sqrt();
                inv[o] = 1.0 / var;
            }
        }
        Self {
            shape,
            gain: vec![0.0; t * du * dx],
            bias: vec![0.0; t * du],
            covar,
            chol_covar: chol,
            inv_covar: inv,
        }
    }

    /// u = K_t x + k_t + chol(C_t)ᵀ ξ, written into `u` (dU); the mean action where `xi` is None.
    pub fn action(&self, t: usize, x: &[f64], xi: Option<&[f64]>, u: &mut [f64]) {
        let gains = Gains {
            shape: self.shape,
            gain: &self.gain,
            bias: &self.bias,
            chol: &self.chol_covar,
        };
        affine_gaussian_action(gains, t, x, xi, u);
    }

    /// Its arrays into a state file ([`crate::codec`]), in field order.
    pub fn encode(&self, w: &mut Writer) {
        for v in [
            &self.gain,
            &self.bias,
            &self.covar,
            &self.chol_covar,
            &self.inv_covar,
        ] {
            w.vec(v);
        }
    }

    /// A controller of `shape` from [`Self::encode`]'s bytes: every length is `shape`'s, every
    /// value finite.
    pub fn decode(r: &mut Reader<'_>, shape: Shape) -> Result<Self, CodecError> {
        let (t, dx, du) = (shape.t, shape.dx, shape.du);
        Ok(Self {
            shape,
            gain: r.finite_vec("controller gain", t * du * dx)?,
            bias: r.finite_vec("controller bias", t * du)?,
            covar: r.finite_vec("controller covariance", t * du * du)?,
            chol_covar: r.finite_vec("controller covariance factor", t * du * du)?,
            inv_covar: r.finite_vec("controller precision", t * du * du)?,
        })
    }
}

/// The flat arrays an action reads: `gain` K (T, dU, dX), `bias` k (T, dU) and the upper
/// Cholesky factor `chol` of Σ (T, dU, dU), of an owned controller or of one read in place from
/// a shared-memory message.
#[derive(Debug, Clone, Copy)]
pub struct Gains<'a> {
    /// T, dX, dU.
    pub shape: Shape,
    /// K.
    pub gain: &'a [f64],
    /// k.
    pub bias: &'a [f64],
    /// chol(Σ), upper.
    pub chol: &'a [f64],
}

/// u = K_t x + k_t + chol_tᵀ ξ over flat controller arrays, so an owned controller and one read
/// in place from a shared-memory message compute the same action bit for bit.
pub fn affine_gaussian_action(
    gains: Gains<'_>,
    t: usize,
    x: &[f64],
    xi: Option<&[f64]>,
    u: &mut [f64],
) {
    let Gains {
        shape,
        gain,
        bias,
        chol,
    } = gains;
    let (dx, du) = (shape.dx, shape.du);
    let gain = &gain[t * du * dx..(t + 1) * du * dx];
    let bias = &bias[t * du..(t + 1) * du];
    for i in 0..du {
        let row = &gain[i * dx..(i + 1) * dx];
        u[i] = bias[i] + row.iter().zip(x).map(|(g, xj)| g * xj).sum::<f64>();
    }
    if let Some(xi) = xi {
        // (cholᵀ ξ)_i = Σ_j chol[j][i] ξ_j, chol upper triangular (j ≤ i).
        let chol = &chol[t * du * du..(t + 1) * du * du];
        for i in 0..du {
            u[i] += (0..=i).map(|j| chol[j * du + i] * xi[j]).sum::<f64>();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn action_is_affine_plus_upper_cholesky_noise() {
        let shape = Shape::new(1, 2, 2);
        let mut c = LinearGaussianController::zero(shape, 1.0);
        c.gain = vec![1.0, 2.0, 3.0, 4.0];
        c.bias = vec![0.5, -0.5];
        // C = cholᵀ chol with chol = [[2, 1], [0, 3]]: cholᵀ ξ = [2 ξ0, ξ0 + 3 ξ1].
        c.chol_covar = vec![2.0, 1.0, 0.0, 3.0];
        let mut u = [0.0; 2];
        c.action(0, &[1.0, 1.0], None, &mut u);
        assert_eq!(u, [3.5, 6.5]);
        c.action(0, &[1.0, 1.0], Some(&[1.0, 2.0]), &mut u);
        assert_eq!(u, [5.5, 13.5]);
    }
}
