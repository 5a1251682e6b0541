//! The dual search on η for the KL-constrained C-step: minimise the expected cost subject to
//! KL(p_new ‖ p_ref) ≤ ε (the reference code's `TrajOptLQRPython.update`).
//!
//! Each iteration runs a backward pass at η (which may raise η on a non-PD Q_uu), the forward
//! pass and the KL. It stops when |KL − ε| < 0.1 ε. Otherwise the bracket [lo, hi] (initially
//! [1e-8, 1e16]) shrinks geometrically: KL < ε means η was too big, hi ← η and
//! η ← max(√(lo·hi), 0.1 hi); KL > ε means η was too small, lo ← η and
//! η ← min(√(lo·hi), 10 lo). At most 50 iterations.

use crate::local::controller::LinearGaussianController;
use crate::local::lqr::LqrOptions;
use crate::local::lqr::backward::BackwardWorkspace;
use crate::local::lqr::error::LqrError;
use crate::local::lqr::forward::forward_prepared;
use crate::local::lqr::kl::{KlWorkspace, check_cholesky_diagonal, finite_kl};
use crate::local::lqr::view::{
    ControllerMut, ControllerRef, ControllerRole, CostRef, DynamicsRef, Marginals, MarginalsRef,
    positive, same_shape,
};

/// The η, KL trace of a dual search, one entry per iteration.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct DualTrace {
    /// The η given to each backward pass (the reference's `eta_hist`).
    pub eta_in: Vec<f64>,
    /// The η each backward pass used (larger than `eta_in` only after a non-PD retry; the
    /// reference's `eta_out_hist`).
    pub eta_out: Vec<f64>,
    /// The KL of each iteration's controller (the reference's `kl_hist`).
    pub kl: Vec<f64>,
}

/// The result of a dual search.
#[derive(Debug, Clone, PartialEq)]
pub struct DualSolution {
    /// The controller of the last iteration.
    pub controller: LinearGaussianController,
    /// The η that controller was computed at.
    pub eta: f64,
    /// The η to start the next search from: `eta` if converged, else the next step of the
    /// bracket (what the reference's `update()` returns and stores as the next iteration's η).
    pub next_eta: f64,
    /// Its KL(p_new ‖ p_ref).
    pub kl: f64,
    /// KL_t, (T).
    pub kl_per_t: Vec<f64>,
    /// The controller's state-action marginals under the dynamics.
    pub marginals: Marginals,
    /// Whether |KL − ε| < tolerance · ε.
    pub converged: bool,
    /// The bound ε.
    pub epsilon: f64,
    /// Backward sweeps over all iterations (retries included).
    pub sweeps: usize,
    /// One entry per iteration.
    pub trace: DualTrace,
}

/// The dual search for the controller minimising the cost subject to KL(p_new ‖ p_ref) ≤ ε,
/// starting from η = `eta0`, with `reference` the previous controller (or, for MDGPS, the global
/// policy's linearisation K̄, k̄, S̄).
///
/// Checks every input once. Errors from a backward pass (η ≥ 1e16 without a positive-definite
/// Q_uu) end the search.
pub fn update<'a>(
    dynamics: impl Into<DynamicsRef<'a>>,
    cost: impl Into<CostRef<'a>>,
    reference: impl Into<ControllerRef<'a>>,
    eta0: f64,
    epsilon: f64,
    options: &LqrOptions,
) -> Result<DualSolution, LqrError> {
    let dynamics = dynamics.into();
    let cost = cost.into();
    let reference = reference.into();
    let shape = dynamics.shape;
    same_shape("cost", shape, cost.shape)?;
    same_shape("reference controller", shape, reference.shape)?;
    dynamics.validate()?;
    cost.validate()?;
    reference.validate(ControllerRole::Reference)?;
    check_cholesky_diagonal("reference.chol_covar", reference.chol_covar, shape)?;
    options.validate()?;
    positive("eta0", eta0)?;
    positive("epsilon", epsilon)?;

    let mut backward = BackwardWorkspace::new(shape);
    backward.set_reference(reference);
    let mut kl_workspace = KlWorkspace::new(shape);
    let mut controller = LinearGaussianController::zero(shape, 1.0);
    let mut marginals = Marginals::zeros(shape);
    let mut kl_per_t = vec![0.0; shape.t];
    let mut scratch = vec![0.0; shape.dx * shape.n()];
    let mut trace = DualTrace::default();

    let mut min_eta = options.min_eta;
    let mut max_eta = options.max_eta;
    let mut eta = eta0;
    let mut used_eta = eta0;
    let mut kl = f64::NAN;
    let mut converged = false;
    let mut sweeps = 0;
    for _ in 0..options.max_iterations {
        trace.eta_in.push(eta);
        let info = {
            let mut out = ControllerMut::from(&mut controller);
            backward.run_prepared(dynamics, cost, eta, options, &mut out)?
        };
        sweeps += info.sweeps;
        eta = info.eta;
        used_eta = eta;
        trace.eta_out.push(eta);

        let new = ControllerRef::from(&controller);
        forward_prepared(
            &dynamics,
            &new,
            &mut marginals.mu,
            &mut marginals.sigma,
            &mut scratch,
        )?;
        kl = kl_workspace.run_prepared(
            &MarginalsRef::from(&marginals),
            &new,
            &reference,
            &mut kl_per_t,
        );
        finite_kl(kl, &kl_per_t)?;
        trace.kl.push(kl);

        let con = kl - epsilon;
        if con.abs() < options.tolerance * epsilon {
            converged = true;
            break;
        }
        if con < 0.0 {
            // η too big: the constraint is slack.
            max_eta = eta;
            let geom = (min_eta * max_eta).sqrt();
            eta = geom.max(0.1 * max_eta);
        } else {
            // η too small: the constraint is violated.
            min_eta = eta;
            let geom = (min_eta * max_eta).sqrt();
            eta = geom.min(10.0 * min_eta);
        }
    }

    Ok(DualSolution {
        controller,
        eta: used_eta,
        next_eta: eta,
        kl,
        kl_per_t,
        marginals,
        converged,
        epsilon,
        sweeps,
        trace,
    })
}
