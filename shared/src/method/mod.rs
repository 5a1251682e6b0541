//! The methods' outer loops over the task conditions (docs/design.md §3):
//!
//! - [`sequence`]: SMT-GPS's sequence of tasks as an I/O-free state machine (Algorithm 2);
//!   [`algorithm2`]: the single-process driver of it; [`observe`]: what a driver reports.
//! - [`mdgps`]: the batch baseline MDGPS (Algorithm 1), every condition from the start.
//! - [`experiment`]: an experiment's environment, cost and initial controller from its config.

pub mod algorithm2;
pub mod experiment;
pub mod mdgps;
pub mod observe;
pub mod sequence;
