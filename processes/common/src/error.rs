//! The errors of a process.

use thiserror::Error;

/// Anything that stops a process, naming what it was doing.
#[derive(Debug, Error)]
pub enum ProcessError {
    /// The config file could not be loaded.
    #[error(transparent)]
    Config(#[from] smtgps_shared::config::ConfigError),
    /// A channel failed.
    #[error("wire: {0}")]
    Wire(#[from] smtgps_shared::wire::WireError),
    /// Building the environment or the initial controller failed.
    #[error(transparent)]
    Experiment(#[from] smtgps_shared::experiment::ExperimentError),
    /// The policy learner failed.
    #[error("policy: {0}")]
    Policy(#[from] smtgps_shared::policy::PolicyError),
    /// The dynamics fit failed.
    #[error("dynamics fit: {0}")]
    Dynamics(#[from] smtgps_shared::dynamics::DynamicsError),
    /// The LQR step failed.
    #[error("LQR: {0}")]
    Lqr(#[from] smtgps_shared::lqr::LqrError),
    /// A rollout failed.
    #[error(transparent)]
    Rollout(#[from] smtgps_shared::trajectory::RolloutError),
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// Ctrl-C could not be handled.
    #[error("installing the Ctrl-C handler: {0}")]
    Ctrlc(String),
    /// The protocol went wrong (a worker died, a result never came, a worker failed).
    #[error("{0}")]
    Protocol(String),
}

impl ProcessError {
    /// An I/O error on `path`.
    pub fn io(path: impl std::fmt::Display, source: std::io::Error) -> Self {
        ProcessError::Io {
            path: path.to_string(),
            source,
        }
    }
}
