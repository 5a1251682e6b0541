//! The errors of the policy learner, its data and its state file.

use std::path::PathBuf;

use thiserror::Error;

/// Everything that can go wrong in [`crate::policy`].
#[derive(Debug, Error)]
pub enum PolicyError {
    /// A rollout of the policy (for relabelling) failed.
    #[error("policy rollout for relabelling: {0}")]
    Rollout(#[from] crate::local::trajectory::RolloutError),
    /// A configuration value is out of range.
    #[error("policy config: {field} {reason}")]
    Config {
        /// The offending field.
        field: &'static str,
        /// Why it was refused.
        reason: String,
    },
    /// An array has the wrong length, or two inputs disagree on a dimension.
    #[error("{what}: expected {expected}, got {got}")]
    Dimension {
        /// Which array or dimension.
        what: &'static str,
        /// The expected size.
        expected: usize,
        /// The size given.
        got: usize,
    },
    /// A training or linearisation input holds no points.
    #[error("{what} is empty")]
    Empty {
        /// Which input.
        what: &'static str,
    },
    /// A NaN or infinity in an input array.
    #[error("non-finite value {value} in {array} at point {point} (entry {index})")]
    NonFinite {
        /// Which array (for example `"targets"`).
        array: &'static str,
        /// The point (row) it belongs to.
        point: usize,
        /// The entry within that point.
        index: usize,
        /// The value.
        value: f64,
    },
    /// A target precision with a diagonal entry that is not positive.
    #[error("precision of point {point} has diagonal entry {index} = {value}, expected > 0")]
    NonPositivePrecision {
        /// The point.
        point: usize,
        /// The diagonal index.
        index: usize,
        /// The value.
        value: f64,
    },
    /// The training loss became NaN or infinite. θ holds the parameters before that step.
    #[error(
        "non-finite loss {loss} at training step {step} of this call (optimiser step {global_step})"
    )]
    NonFiniteLoss {
        /// The step within the training call, from 0.
        step: usize,
        /// The optimiser's step count at that step, from 1.
        global_step: u64,
        /// The loss value.
        loss: f64,
    },
    /// The parameters became non-finite after the last update of a training call.
    #[error("non-finite parameter θ[{index}] after training step {step} of this call")]
    NonFiniteParameters {
        /// The last step of the call.
        step: usize,
        /// The first non-finite entry of θ.
        index: usize,
    },
    /// The Gaussian regression of the linearisation failed at a time step.
    #[error("linearisation at t = {t}: {reason}")]
    Linearization {
        /// Time step.
        t: usize,
        /// What failed.
        reason: &'static str,
    },
    /// Reading or writing a state file failed.
    #[error("policy file {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating system's error.
        source: std::io::Error,
    },
    /// The bytes do not start with the policy file magic: not a policy file.
    #[error("not a policy state file (magic {found:?}, expected {expected:?})")]
    BadMagic {
        /// The first bytes found (at most 8).
        found: Vec<u8>,
        /// The magic of this format.
        expected: &'static [u8],
    },
    /// A policy file of a format version this build does not read.
    #[error("policy file format version {found}, this build reads version {supported}")]
    UnsupportedVersion {
        /// The file's version.
        found: u32,
        /// The version this build reads and writes.
        supported: u32,
    },
    /// The file ends inside a field.
    #[error(
        "policy file truncated in field {field} at byte {offset}: needs {needed} bytes, {available} left"
    )]
    Truncated {
        /// The field being read.
        field: &'static str,
        /// Byte offset of the field.
        offset: usize,
        /// Bytes the field needs.
        needed: usize,
        /// Bytes left in the file.
        available: usize,
    },
    /// The file's network has other layer sizes than the caller expects.
    #[error("policy file has layer sizes {found:?}, expected {expected:?}")]
    ShapeMismatch {
        /// The caller's layer sizes.
        expected: Vec<usize>,
        /// The file's layer sizes.
        found: Vec<usize>,
    },
    /// The file loads, but was written under other `[policy]` settings than the run that reads
    /// it ([`crate::policy::PolicyLearner::load_for`]).
    #[error("it was written with other [policy] settings than this config's")]
    OtherSettings,
    /// The file is internally inconsistent (a length that does not match the network, a bad
    /// flag, trailing bytes).
    #[error("policy file corrupt in field {field}: {reason}")]
    Corrupt {
        /// The field.
        field: &'static str,
        /// What is wrong.
        reason: String,
    },
}

/// Checks each `(what, got, expected)` length or dimension in turn: the first that differs is a
/// [`PolicyError::Dimension`].
pub(crate) fn check_dimensions(checks: &[(&'static str, usize, usize)]) -> Result<(), PolicyError> {
    match checks.iter().find(|(_, got, expected)| got != expected) {
        None => Ok(()),
        Some(&(what, got, expected)) => Err(PolicyError::Dimension {
            what,
            expected,
            got,
        }),
    }
}

/// Checks that every value of `data` (rows of `width`) is finite, naming the array and point.
pub(crate) fn check_finite(
    array: &'static str,
    data: &[f64],
    width: usize,
) -> Result<(), PolicyError> {
    match data.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(PolicyError::NonFinite {
            array,
            point: i / width.max(1),
            index: i % width.max(1),
            value: data[i],
        }),
    }
}
