//! The one interface of a method's outer loop (docs/design.md §2, "The Method interface").

use crate::method::request::{Done, Fed, History, MethodError, Request, Serving};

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
