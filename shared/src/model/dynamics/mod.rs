//! Time-varying linear-Gaussian dynamics p(x_{t+1} | x_t, u_t) = N(F_t [x_t; u_t] + f_t, Σ_t),
//! fitted per time step with a normal-inverse-Wishart prior from a GMM (docs/design.md §4).
//!
//! - [`gmm`]: the Gaussian mixture over transition points y = [x_t; u_t; x_{t+1}], fitted by EM.
//! - [`prior`]: the GMM prior of one condition (its recent trajectories, the mixture, and the
//!   per-step normal-inverse-Wishart prior μ0, Φ, m, n0 it implies).
//! - [`fit`](mod@fit): the per-step conditional fit (F, f, Σ) and the initial-state estimate;
//!   [`fit_dynamics`] is the one-call entry point (prior update + fit).
//! - [`error`]: [`DynamicsError`]; [`labels`]: seeded initial labels for EM.

pub mod config;
pub mod error;
pub mod fit;
pub mod gmm;
mod input;
mod kernels;
pub mod labels;
mod linalg;
pub mod prior;

pub use config::DynamicsConfig;
pub use error::DynamicsError;
pub use fit::{FitOptions, XuRegularization, fit, fit_dynamics, fit_with_priors};
pub use gmm::{EmReport, EmStop, Gmm, GmmInit, GmmOptions, StopRule};
pub use labels::{LabelInit, SplitMix64};
pub use prior::{GmmPrior, InitialStatePrior, NiwPrior, PriorOptions, StepPriors};

use crate::codec::{CodecError, Reader, Writer};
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

    /// Its arrays into a state file ([`crate::codec`]), in field order.
    pub fn encode(&self, w: &mut Writer) {
        for v in [&self.fm, &self.fv, &self.dynsig, &self.x0mu, &self.x0sigma] {
            w.vec(v);
        }
    }

    /// Dynamics of `shape` from [`Self::encode`]'s bytes: every length is `shape`'s, every
    /// value finite.
    pub fn decode(r: &mut Reader<'_>, shape: Shape) -> Result<Self, CodecError> {
        let (t, dx, n) = (shape.t, shape.dx, shape.n());
        Ok(Self {
            shape,
            fm: r.finite_vec("dynamics F", t * dx * n)?,
            fv: r.finite_vec("dynamics f", t * dx)?,
            dynsig: r.finite_vec("dynamics covariance", t * dx * dx)?,
            x0mu: r.finite_vec("initial-state mean", dx)?,
            x0sigma: r.finite_vec("initial-state covariance", dx * dx)?,
        })
    }
}
