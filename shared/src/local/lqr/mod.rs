//! LQR backward and forward passes, the KL between linear-Gaussian controllers, and the η dual
//! search for the KL-constrained C-step (docs/design.md §4).
//!
//! The symbols of the paper and of the GPS reference code: a controller u_t ~ N(K_t x_t + k_t, C_t);
//! a cost expansion ½ zᵀ C_t z + c_tᵀ z, z = [x; u]; the state-action function Q_t with blocks
//! Q_xx, Q_ux, Q_uu; the dual variable η of the constraint KL(p_new ‖ p_ref) ≤ ε.
//!
//! - [`backward`] ([`backward::BackwardWorkspace`] to reuse buffers): one pass at η against a
//!   reference controller, raising η by δ on a non-positive-definite Q_uu;
//!   [`backward_unconstrained`]: the plain time-varying LQR of the cost alone.
//! - [`forward`]: the state-action marginals N(μ_t, Σ_t).
//! - [`kl_divergence`]: KL(p_new ‖ p_ref) per step and in total.
//! - [`update`]: the dual search on η (the reference's `TrajOptLQRPython.update`).
//! - [`controller_from_covariance`]: a full reference controller from K̄, k̄, S̄ (MDGPS).
//!
//! Every array is a flat row-major `f64` slice in numpy index order ([`view`]); the owned types
//! of [`crate::local::controller`], [`crate::model::dynamics`] and [`crate::cost::expansion`] convert into the
//! views. The computations run single-threaded on faer views over those slices. Every input is
//! checked for its length and for NaN/∞ before any arithmetic ([`LqrError`]).

pub mod backward;
pub mod dual;
pub mod error;
pub mod forward;
pub mod kl;
pub mod linearisation;
pub mod view;

pub use backward::{Backward, BackwardInfo, BackwardWorkspace, backward, backward_unconstrained};
pub use dual::{DualSolution, DualTrace, update};
pub use error::LqrError;
pub use forward::{forward, forward_into};
pub use kl::{Kl, KlWorkspace, kl_divergence};
pub use linearisation::controller_from_covariance;
pub use view::{
    ControllerMut, ControllerRef, ControllerRole, CostRef, DynamicsMut, DynamicsRef, Marginals,
    MarginalsRef,
};

/// Settings of the backward pass and of the dual search; the defaults are the reference code's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LqrOptions {
    /// First increment δ of η after a non-PD Q_uu (doubling on each retry). Default 1e-4.
    pub del0: f64,
    /// A backward pass fails once the raised η reaches this. Default 1e16.
    pub eta_error_threshold: f64,
    /// Lower end of the dual search's bracket. Default 1e-8.
    pub min_eta: f64,
    /// Upper end of the dual search's bracket. Default 1e16.
    pub max_eta: f64,
    /// Maximum iterations of the dual search. Default 50.
    pub max_iterations: usize,
    /// The search has converged when |KL − ε| < tolerance · ε. Default 0.1.
    pub tolerance: f64,
    /// The reference's `max_ent_traj` multiplier m: the cost is augmented as
    /// C / (η + m) + η / (η + m) PKL. Default 0.
    pub max_ent_traj: f64,
}

impl Default for LqrOptions {
    fn default() -> Self {
        Self {
            del0: 1e-4,
            eta_error_threshold: 1e16,
            min_eta: 1e-8,
            max_eta: 1e16,
            max_iterations: 50,
            tolerance: 0.1,
            max_ent_traj: 0.0,
        }
    }
}

impl LqrOptions {
    /// Errors naming the first setting out of range.
    pub fn validate(&self) -> Result<(), LqrError> {
        view::positive("options.del0", self.del0)?;
        view::positive("options.eta_error_threshold", self.eta_error_threshold)?;
        view::positive("options.min_eta", self.min_eta)?;
        view::positive("options.max_eta", self.max_eta)?;
        view::positive("options.tolerance", self.tolerance)?;
        if self.min_eta >= self.max_eta {
            return Err(LqrError::InvalidParameter {
                name: "options.min_eta",
                value: self.min_eta,
                reason: "must be below options.max_eta",
            });
        }
        if !(self.max_ent_traj.is_finite() && self.max_ent_traj >= 0.0) {
            return Err(LqrError::InvalidParameter {
                name: "options.max_ent_traj",
                value: self.max_ent_traj,
                reason: "must be finite and >= 0",
            });
        }
        if self.max_iterations == 0 {
            return Err(LqrError::InvalidParameter {
                name: "options.max_iterations",
                value: 0.0,
                reason: "must be >= 1",
            });
        }
        Ok(())
    }
}
