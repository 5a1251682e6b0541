//! Time-varying linear-Gaussian dynamics p(x_{t+1} | x_t, u_t) = N(F_t [x_t; u_t] + f_t, Σ_t),
//! fitted per time step with a normal-inverse-Wishart prior from a GMM (DESIGN.md §4).

use crate::shape::Shape;

/// Fitted linear-Gaussian dynamics and the initial-state estimate.
///
/// Layout (row-major): `fm` (T, dX, dX + dU), `fv` (T, dX), `dynsig` (T, dX, dX); index T-1 is
/// unused (all zeros). `x0mu` (dX), `x0sigma` (dX, dX).
#[derive(Debug, Clone, PartialEq)]
pub struct LinearGaussianDynamics {
    /// T, dX, dU.
    pub shape: Shape,
    /// F_t, (T, dX, dX + dU).
    pub fm: Vec<f64>,
    /// f_t, (T, dX).
    pub fv: Vec<f64>,
    /// Σ_t, (T, dX, dX).
    pub dynsig: Vec<f64>,
    /// Mean of the initial state, (dX).
    pub x0mu: Vec<f64>,
    /// Covariance of the initial state, (dX, dX).
    pub x0sigma: Vec<f64>,
}

impl LinearGaussianDynamics {
    /// All-zero dynamics of the given shape.
    pub fn zeros(shape: Shape) -> Self {
        let (t, dx, n) = (shape.t, shape.dx, shape.n());
        Self {
            shape,
            fm: vec![0.0; t * dx * n],
            fv: vec![0.0; t * dx],
            dynsig: vec![0.0; t * dx * dx],
            x0mu: vec![0.0; dx],
            x0sigma: vec![0.0; dx * dx],
        }
    }
}
