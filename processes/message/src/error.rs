//! [`MessageError`]: a payload that does not fit its layout, a run name that cannot scope a
//! service.

use thiserror::Error;

/// Errors of the messages themselves (the transport's are `smtgps_wire::WireError`, which
/// carries these).
#[derive(Debug, Error, Clone, PartialEq, Eq)]
pub enum MessageError {
    /// A run name that cannot scope service names.
    #[error("run name {name:?} is not usable: {reason} (use 1-64 characters of A-Z a-z 0-9 . _ -)")]
    RunName {
        /// The name given.
        name: String,
        /// Why it was refused.
        reason: &'static str,
    },

    /// A slice or an owned value does not have the length its layout requires.
    #[error("{layout} layout: `{part}` has {got} f64, the shape needs {expected}")]
    Layout {
        /// The layout (trajectory, controller, dynamics, vector).
        layout: &'static str,
        /// The part (`whole`, `xs`, `gain`, ...).
        part: &'static str,
        /// Its length.
        got: usize,
        /// The length required.
        expected: usize,
    },
}
