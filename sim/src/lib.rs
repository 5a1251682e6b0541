//! Environments for smtgps (docs/design.md §3).
//!
//! - [`env`]: the [`env::Environment`] trait every simulator implements.
//! - [`pendulum`]: the gymnasium Pendulum-v1 physics with the four Table I conditions.
//! - [`peg`]: a 7-DOF torque-controlled arm in rapier3d inserting a peg into a hole.
//! - [`params`]: the error type parameter validation reports.
//! - [`counter`]: the environment steps this process has taken.

pub mod counter;
pub mod env;
pub mod params;
pub mod peg;
pub mod pendulum;
