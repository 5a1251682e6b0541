//! Errors of the dynamics fit and the GMM prior.

use crate::shape::Shape;

/// Everything that can go wrong fitting dynamics or updating the GMM prior.
///
/// Bad input is always reported by name (which array, which sample, time step and entry); the
/// fit never panics on input and never returns a NaN model.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DynamicsError {
    /// A flat input slice does not have the length its shape implies.
    #[error("{array} has {actual} entries, expected {expected} ({layout})")]
    Length {
        /// Which input ("X", "U", "labels", "points").
        array: &'static str,
        /// The layout the length was derived from, for example "(N, T, dX) = (5, 100, 26)".
        layout: String,
        /// Expected number of entries.
        expected: usize,
        /// Actual number of entries.
        actual: usize,
    },
    /// A NaN or infinity in the input.
    #[error("{array}[sample {sample}, t {t}, entry {entry}] is {value} (not finite)")]
    NonFinite {
        /// "X" or "U".
        array: &'static str,
        /// Sample (trajectory) index.
        sample: usize,
        /// Time step.
        t: usize,
        /// Entry within the state or action vector.
        entry: usize,
        /// The offending value.
        value: f64,
    },
    /// A shape the fit cannot work with (T < 2, dX = 0, ...).
    #[error("invalid shape {shape:?}: {reason}")]
    InvalidShape {
        /// The shape given.
        shape: Shape,
        /// What is wrong with it.
        reason: &'static str,
    },
    /// Fewer samples than the fit needs.
    #[error("cannot fit dynamics on {n} sample(s); need at least {min}")]
    TooFewSamples {
        /// Samples given.
        n: usize,
        /// Minimum required.
        min: usize,
    },
    /// New samples whose shape differs from the samples the prior already holds.
    #[error("samples of shape {got:?} do not match the prior's shape {expected:?}")]
    ShapeMismatch {
        /// Shape of the trajectories the prior holds.
        expected: Shape,
        /// Shape of the new samples.
        got: Shape,
    },
    /// Initial cluster labels that cannot start EM.
    #[error("invalid initial GMM labels: {reason}")]
    InvalidLabels {
        /// What is wrong with them.
        reason: String,
    },
    /// An option outside its valid range.
    #[error("invalid option {name}: {reason}")]
    InvalidOption {
        /// The option's field name.
        name: &'static str,
        /// What is wrong with it.
        reason: &'static str,
    },
    /// The prior was asked for before it saw any samples.
    #[error("the GMM prior holds no samples yet; call update first")]
    PriorEmpty,
    /// A covariance stayed non-positive-definite after adding growing diagonal jitter.
    #[error("{what} {index} is not positive definite, even after regularisation")]
    NotPositiveDefinite {
        /// Which matrix ("GMM cluster covariance", "xu block of the joint covariance at t").
        what: &'static str,
        /// Cluster index or time step.
        index: usize,
    },
    /// The fit of step t came out non-finite (data so large that the arithmetic overflowed).
    #[error("the dynamics fit at t = {t} is not finite")]
    FitNotFinite {
        /// Time step.
        t: usize,
    },
    /// EM produced a non-finite log-likelihood (overflowing data).
    #[error("GMM EM log-likelihood is not finite at iteration {iteration}")]
    EmNotFinite {
        /// The EM iteration (0-based).
        iteration: usize,
    },
}
