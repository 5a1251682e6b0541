//! The model-free baseline the paper compares against.
//!
//! - [`ddpg`]: DDPG (Lillicrap et al. 2016) on the pendulum's tasks in sequence.

pub mod ddpg;
