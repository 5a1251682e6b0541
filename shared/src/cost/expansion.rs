//! The per-step quadratic expansion of a cost, the form the LQR consumes.

use crate::shape::Shape;

/// ℓ(x, u) ≈ ½ [x;u]ᵀ C_t [x;u] + c_tᵀ [x;u] + cc_t per step (the reference code's `Cm`, `cv`,
/// `cc`), averaged over samples.
///
/// Layout (row-major): `cm` (T, n, n), `cv` (T, n), `cc` (T), n = dX + dU.
#[derive(Debug, Clone, PartialEq)]
pub struct CostExpansion {
    /// T, dX, dU.
    pub shape: Shape,
    /// C_t, (T, n, n).
    pub cm: Vec<f64>,
    /// c_t, (T, n).
    pub cv: Vec<f64>,
    /// Constant term, (T).
    pub cc: Vec<f64>,
}

impl CostExpansion {
    /// All-zero expansion.
    pub fn zeros(shape: Shape) -> Self {
        let (t, n) = (shape.t, shape.n());
        Self {
            shape,
            cm: vec![0.0; t * n * n],
            cv: vec![0.0; t * n],
            cc: vec![0.0; t],
        }
    }
}
