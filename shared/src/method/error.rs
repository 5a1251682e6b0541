//! What can stop a method's run in one process: the one error of [`super::drive`], its runs
//! ([`super::inproc`]) and MDGPS's per-condition steps ([`super::mdgps`]).

use thiserror::Error;

use crate::local::error::IlqrError;
use crate::local::lqr::LqrError;
use crate::local::trajectory::RolloutError;
use crate::method::experiment::ExperimentError;
use crate::method::request::MethodError;
use crate::model::dynamics::DynamicsError;
use crate::policy::PolicyError;

/// What can stop a method driven in this process.
#[derive(Debug, Error)]
pub enum RunError {
    #[error(transparent)]
    Experiment(#[from] ExperimentError),
    #[error("local loop: {0}")]
    Local(#[from] IlqrError),
    #[error("rollout: {0}")]
    Rollout(#[from] RolloutError),
    #[error("policy: {0}")]
    Policy(#[from] PolicyError),
    #[error("dynamics fit: {0}")]
    Dynamics(#[from] DynamicsError),
    #[error("LQR: {0}")]
    Lqr(#[from] LqrError),
    #[error(transparent)]
    Method(#[from] MethodError),
    /// The run's options or units do not fit together (the message says how).
    #[error("{0}")]
    Options(String),
    /// A driver asked for a condition's C-step before giving it the iteration's fit.
    #[error(
        "an MDGPS C-step before its iteration's dynamics and cost fit (the schedule's order was not kept)"
    )]
    NoFit,
}
