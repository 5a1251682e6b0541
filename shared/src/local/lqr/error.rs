//! Errors of the LQR passes, the KL and the dual search.

use thiserror::Error;

/// Why an LQR pass, the KL or the dual search could not produce a result.
///
/// Every error names what failed: the time step for a non-positive-definite Q_uu, the array and
/// the numpy index for a non-finite input, the array and both sizes for a shape mismatch.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum LqrError {
    /// Q_uu (or the covariance Q_uu⁻¹) stayed non-positive-definite at time step `t` while η was
    /// raised by δ = del0, 2 del0, 4 del0, … until it reached the error threshold (1e16).
    #[error(
        "Q_uu is not positive definite at time step t = {t} even at eta = {eta:e} \
         (the threshold is {threshold:e}): check that the dynamics and the cost are reasonably \
         well conditioned"
    )]
    NotPositiveDefinite {
        /// The time step whose Cholesky factorisation failed in the last sweep.
        t: usize,
        /// The η of the last sweep.
        eta: f64,
        /// The threshold η had to stay below.
        threshold: f64,
    },
    /// Q_uu is not positive definite at time step `t` in an unconstrained pass (no η to raise).
    #[error("Q_uu is not positive definite at time step t = {t} (unconstrained pass)")]
    CostNotPositiveDefinite {
        /// The time step whose Cholesky factorisation failed.
        t: usize,
    },
    /// An input array holds NaN or ±∞.
    #[error("non-finite value {value} in {array} at index {index:?}")]
    NonFinite {
        /// Which array (for example `dynamics.fm`).
        array: &'static str,
        /// The numpy index of the first offending entry (for example [t, i, j]).
        index: Vec<usize>,
        /// The offending value.
        value: f64,
    },
    /// A slice does not hold as many values as its shape says.
    #[error("shape mismatch in {array}: expected shape {expected:?} ({} values), got {got} values", expected.iter().product::<usize>())]
    ShapeMismatch {
        /// Which array.
        array: &'static str,
        /// The shape it should have.
        expected: Vec<usize>,
        /// The number of values it has.
        got: usize,
    },
    /// Two inputs disagree on (T, dX, dU).
    #[error("dimension mismatch: {what} has (T, dX, dU) = {got:?}, expected {expected:?}")]
    DimensionMismatch {
        /// Which input.
        what: &'static str,
        /// (T, dX, dU) of the first input.
        expected: (usize, usize, usize),
        /// (T, dX, dU) of this input.
        got: (usize, usize, usize),
    },
    /// A scalar parameter (η, ε, an option) is out of its range.
    #[error("invalid parameter {name} = {value}: {reason}")]
    InvalidParameter {
        /// The parameter's name.
        name: &'static str,
        /// Its value.
        value: f64,
        /// What it must be.
        reason: &'static str,
    },
    /// A Cholesky factor handed in has a non-positive diagonal entry (it is no factor of a
    /// positive-definite covariance).
    #[error("{array} at time step t = {t} has a non-positive diagonal entry {value}")]
    InvalidCholesky {
        /// Which array.
        array: &'static str,
        /// The time step.
        t: usize,
        /// The offending diagonal value.
        value: f64,
    },
    /// A covariance handed in is not positive definite (its Cholesky factorisation failed).
    #[error("{array} at time step t = {t} is not positive definite")]
    CovarianceNotPositiveDefinite {
        /// Which array.
        array: &'static str,
        /// The time step.
        t: usize,
    },
    /// A computed quantity overflowed (finite inputs, non-finite result) at time step `t`.
    #[error("non-finite {quantity} at time step t = {t} (overflow: the problem is badly scaled)")]
    NonFiniteResult {
        /// What overflowed.
        quantity: &'static str,
        /// The time step.
        t: usize,
    },
}
