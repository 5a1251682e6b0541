//! The models fitted to the samples already taken (docs/design.md §4), which the C-step and the
//! learned-model teacher optimise against instead of the environment:
//!
//! - [`dynamics`]: time-varying linear-Gaussian dynamics per step, with the GMM prior;
//! - [`rff`]: a global model of one task's transitions (random-Fourier-feature ridge regression);
//! - [`features`]: the state features φ(x) a model or the policy sees.

pub mod dynamics;
pub mod features;
pub mod rff;
