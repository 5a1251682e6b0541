//! The methods' outer loops over the task conditions (docs/design.md §3):
//!
//! - [`interface::Method`]: the one interface of an outer loop, an I/O-free state machine that says what
//!   comes next ([`request::Request`]) and is fed what was done ([`request::Done`]); every
//!   driver (in one process: [`drive::drive`]; [`inproc`]: its runs of each method; over the worker processes: the supervisor) drives any
//!   method through it, and every worker serves it from [`request::Serving`], not its name.
//! - [`smtgps`]: SMT-GPS (Algorithm 2) over [`sequence`]'s state machine; [`policy1`] is it
//!   without anchors; [`mdgps`]: the batch baseline MDGPS (Algorithm 1), every condition from
//!   the start.
//! - [`observe`]: what a driver reports; [`experiment`]: an experiment's environment, cost and
//!   initial controller from its config.

pub mod choice;
pub mod drive;
pub mod error;
pub mod experiment;
pub mod inproc;
pub mod interface;
pub mod mdgps;
pub mod observe;
pub mod policy1;
pub mod request;
pub mod sequence;
pub mod smtgps;
