//! The derivatives of one step's cost, in the row-major layout the LQR consumes.

/// ℓ and its first and second derivatives at one (x, u).
///
/// Layout (row-major): `lx` (dX), `lu` (dU), `lxx` (dX, dX), `luu` (dU, dU), `lux` (dU, dX).
#[derive(Debug, Clone, PartialEq)]
pub struct CostDerivatives {
    /// dX.
    pub dx: usize,
    /// dU.
    pub du: usize,
    /// ℓ.
    pub l: f64,
    /// ∂ℓ/∂x.
    pub lx: Vec<f64>,
    /// ∂ℓ/∂u.
    pub lu: Vec<f64>,
    /// ∂²ℓ/∂x².
    pub lxx: Vec<f64>,
    /// ∂²ℓ/∂u².
    pub luu: Vec<f64>,
    /// ∂²ℓ/∂u∂x.
    pub lux: Vec<f64>,
}

impl CostDerivatives {
    /// Zeroed storage for dX, dU.
    pub fn new(dx: usize, du: usize) -> Self {
        Self {
            dx,
            du,
            l: 0.0,
            lx: vec![0.0; dx],
            lu: vec![0.0; du],
            lxx: vec![0.0; dx * dx],
            luu: vec![0.0; du * du],
            lux: vec![0.0; du * dx],
        }
    }

    /// Sets every entry to zero.
    pub fn clear(&mut self) {
        self.l = 0.0;
        for v in [
            &mut self.lx,
            &mut self.lu,
            &mut self.lxx,
            &mut self.luu,
            &mut self.lux,
        ] {
            v.fill(0.0);
        }
    }
}
