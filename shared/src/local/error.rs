//! What can go wrong in the local loop, each error naming its stage.

use thiserror::Error;

use crate::local::lqr::LqrError;
use crate::local::pi2::Pi2Error;
use crate::local::trajectory::RolloutError;
use crate::model::dynamics::DynamicsError;

/// Errors of the loop, each naming the stage.
#[derive(Debug, Error)]
pub enum IlqrError {
    /// A rollout failed.
    #[error("iteration {iteration}, sample {sample}: {source}")]
    Rollout {
        /// Iteration.
        iteration: usize,
        /// Sample index.
        sample: usize,
        /// Why.
        source: RolloutError,
    },
    /// The dynamics fit failed.
    #[error("iteration {iteration}: dynamics fit: {source}")]
    Dynamics {
        /// Iteration.
        iteration: usize,
        /// Why.
        source: DynamicsError,
    },
    /// The LQR step failed.
    #[error("iteration {iteration}: LQR: {source}")]
    Lqr {
        /// Iteration.
        iteration: usize,
        /// Why.
        source: LqrError,
    },
    /// The PI² step failed.
    #[error("iteration {iteration}: PI²: {source}")]
    Pi2 {
        /// Iteration.
        iteration: usize,
        /// Why.
        source: Pi2Error,
    },
    /// A stalled loop's fresh start (its search) failed.
    #[error("fresh start {attempt}: {why}")]
    FreshStart {
        /// Attempt.
        attempt: usize,
        /// Why.
        why: String,
    },
}
