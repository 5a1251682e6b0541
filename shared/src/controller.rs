//! Time-varying linear-Gaussian controllers p(u_t | x_t) = N(K_t x_t + k_t, C_t).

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
}
