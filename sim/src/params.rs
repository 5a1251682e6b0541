//! Validation errors for environment parameters, naming the offending key.

use thiserror::Error;

/// A parameter outside its allowed range. `key` is the dotted path inside the environment's
/// config section (for example `dt` or `damping[2]`); the config loader prefixes the section and
/// the file name.
#[derive(Debug, Error, Clone, PartialEq)]
#[error("{key} = {value}: {expected}")]
pub struct ParamError {
    /// Key path inside the section, e.g. `torque_limit[3]`.
    pub key: String,
    /// The offending value, as written.
    pub value: String,
    /// What is allowed, e.g. "must be > 0".
    pub expected: String,
}

impl ParamError {
    /// Builds an error for `key` with `value` and the rule it broke.
    pub fn new(key: impl Into<String>, value: impl ToString, expected: impl Into<String>) -> Self {
        Self {
            key: key.into(),
            value: value.to_string(),
            expected: expected.into(),
        }
    }
}

/// Err unless `value` is finite and strictly positive.
pub fn positive(key: &str, value: f64) -> Result<(), ParamError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(ParamError::new(key, value, "must be a finite number > 0"))
    }
}

/// Err unless `value` is finite and ≥ 0.
pub fn non_negative(key: &str, value: f64) -> Result<(), ParamError> {
    if value.is_finite() && value >= 0.0 {
        Ok(())
    } else {
        Err(ParamError::new(key, value, "must be a finite number >= 0"))
    }
}

/// Err unless `value` is finite.
pub fn finite(key: &str, value: f64) -> Result<(), ParamError> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(ParamError::new(key, value, "must be a finite number"))
    }
}
