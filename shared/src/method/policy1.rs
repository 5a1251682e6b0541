//! Policy1, the paper's ablation of SMT-GPS without the EWC term (λ = 0 for every task): the
//! same teachers, the same steps in the same order, and no anchor left after a task. As a
//! [`Method`] it is SMT-GPS with one answer changed, which is all a variant of a method needs
//! (docs/design.md §3, "Adding a method").

use crate::method::interface::Method;
use crate::method::request::{Done, Fed, History, MethodError, Request, Serving};
use crate::method::smtgps::SmtGps;

/// SMT-GPS's outer loop with no anchors.
#[derive(Debug, Clone)]
pub struct Policy1(pub SmtGps);

impl Method for Policy1 {
    fn name(&self) -> &'static str {
        "policy1"
    }

    fn serving(&self) -> Serving {
        Serving {
            anchors: false,
            ..self.0.serving()
        }
    }

    fn next(&self) -> Request {
        self.0.next()
    }

    fn feed(&mut self, done: Done<'_>) -> Result<Fed, MethodError> {
        self.0.feed(done)
    }

    fn units(&self) -> usize {
        self.0.units()
    }

    fn max_iterations(&self) -> usize {
        self.0.max_iterations()
    }

    fn grow(&mut self, units: usize) -> bool {
        self.0.grow(units)
    }

    fn between_units(&self) -> bool {
        self.0.between_units()
    }

    fn history(&self, unit: usize) -> Option<History<'_>> {
        self.0.history(unit)
    }
}
