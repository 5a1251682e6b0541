//! The methods' outer loops over the task conditions (docs/design.md §3):
//!
//! - [`Method`]: the one interface of an outer loop, an I/O-free state machine that says what
//!   comes next ([`request::Request`]) and is fed what was done ([`request::Done`]); every
//!   driver (in one process: [`drive`]; over the worker processes: the supervisor) drives any
//!   method through it, and every worker serves it from [`request::Serving`], not its name.
//! - [`smtgps`]: SMT-GPS (Algorithm 2) over [`sequence`]'s state machine; [`policy1`] is it
//!   without anchors; [`mdgps`]: the batch baseline MDGPS (Algorithm 1), every condition from
//!   the start.
//! - [`observe`]: what a driver reports; [`experiment`]: an experiment's environment, cost and
//!   initial controller from its config.

pub mod algorithm2;
pub mod drive;
pub mod experiment;
pub mod mdgps;
pub mod observe;
pub mod policy1;
pub mod request;
pub mod sequence;
pub mod smtgps;

use crate::config::Config;
use crate::policy::Mode;
use request::{Done, Fed, History, MethodError, Request, Serving};

/// A method's outer loop: what to do next, and what follows from each result. It holds
/// decisions only; the samples, controllers and policy stay with the drivers and workers.
pub trait Method {
    /// Its name (in errors and logs).
    fn name(&self) -> &'static str;
    /// What the workers serving it do differently.
    fn serving(&self) -> Serving;
    /// What the driver does next (reads only: asking twice gives the same request).
    fn next(&self) -> Request;
    /// The request [`Self::next`] named is done; a result that does not answer it is refused.
    fn feed(&mut self, done: Done<'_>) -> Result<Fed, MethodError>;
    /// How many units it runs (the tasks of the order, or the conditions).
    fn units(&self) -> usize;
    /// The most iterations a unit's local loop runs.
    fn max_iterations(&self) -> usize;
    /// The order grew to `units` (tasks added while the job runs): whether the method takes
    /// them (after the ones before).
    fn grow(&mut self, units: usize) -> bool;
    /// Whether no unit's local loop is under way, so that added units may be taken in.
    fn between_units(&self) -> bool;
    /// Unit `unit`'s local loop so far, for a method that keeps one per unit.
    fn history(&self, unit: usize) -> Option<History<'_>>;
}

/// The method `config`'s `[policy] mode` names, at task `first` (`first` > 0: a resumed run);
/// `untrained`: the policy has not been trained yet.
pub fn for_config(config: &Config, first: usize, untrained: bool) -> Box<dyn Method> {
    let ilqr = config.ilqr();
    let tasks = config.run().task_order.len();
    let smtgps = || smtgps::SmtGps::new(ilqr, config.search().retry_after, tasks, first);
    match config.policy().mode {
        Mode::Smtgps => Box::new(smtgps()),
        Mode::Policy1 => Box::new(policy1::Policy1(smtgps())),
        Mode::Mdgps => Box::new(mdgps::method::Mdgps::new(
            tasks,
            config.mdgps_options().iterations,
            untrained,
        )),
    }
}

/// What the workers serving `config`'s method do differently.
pub fn serving(config: &Config) -> Serving {
    for_config(config, 0, true).serving()
}
