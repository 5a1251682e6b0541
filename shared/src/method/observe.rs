//! What the drivers report as a method runs, and the observers that turn it into output. The
//! supervisor (through the workers) and [`crate::method::drive::drive`] (in one process) emit
//! the same [`Event`]s at the same requests, so their progress lines are one definition
//! ([`Event::line`]) and a test can hold them equal.

use crate::local::task_loop::IterationReport;
use crate::local::task_loop::Verdict;

/// Where in the run an event happened: task m (0-based) of `of`, at condition `condition`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct At {
    /// m, the task's place in `run.task_order`.
    pub task: usize,
    /// The order's length.
    pub of: usize,
    /// The task's condition index.
    pub condition: usize,
}

/// One step of Algorithm 2 as a driver reports it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Event<'a> {
    /// An iteration's `samples` rollouts were judged (the local loop's report of them).
    Sampled {
        at: At,
        report: &'a IterationReport,
        samples: usize,
    },
    /// The local loop ran out of iterations: the task is not trained on.
    OutOfIterations { at: At, max_iterations: usize },
    /// The local controller succeeded at `iteration`; the policy trains on D_m's `samples`
    /// successful rollouts.
    Training {
        at: At,
        iteration: usize,
        samples: usize,
    },
    /// The task is done: its local loop's last report, and how many of the tasks so far the
    /// global policy alone (noiseless) passes the hold test on (the success test at x_T and at
    /// the `[ilqr] hold_steps` states before it).
    TaskDone {
        at: At,
        solved: bool,
        last: Option<&'a IterationReport>,
        policy_successes: usize,
    },
}

impl Event<'_> {
    /// The event's progress line.
    pub fn line(&self) -> String {
        match *self {
            Event::Sampled {
                at,
                report: r,
                samples,
            } => format!(
                "task {}/{} (condition {}) iteration {}: mean cost {:.3}, final goal error {:.4}, successes {}/{samples}{}",
                at.task + 1,
                at.of,
                at.condition,
                r.iteration,
                r.mean_cost,
                r.mean_goal_error,
                r.successes,
                r.noiseless_goal_error
                    .map_or(String::new(), |e| format!(", noiseless {e:.4}"))
            ),
            Event::OutOfIterations { at, max_iterations } => format!(
                "task {}/{}: the local controller did not succeed in {max_iterations} iterations; the policy is not trained on it",
                at.task + 1,
                at.of
            ),
            Event::Training {
                at,
                iteration,
                samples,
            } => format!(
                "task {}/{}: local controller solved at iteration {iteration}; training the global policy on {samples} samples",
                at.task + 1,
                at.of
            ),
            Event::TaskDone {
                at,
                solved,
                last,
                policy_successes,
            } => format!(
                "task {}/{} (condition {}): local {} after {} iteration(s), mean cost {:.3}; global policy holds on {policy_successes}/{} tasks so far",
                at.task + 1,
                at.of,
                at.condition,
                if solved { "solved" } else { "NOT solved" },
                last.map_or(0, |r| r.iteration) + 1,
                last.map_or(f64::NAN, |r| r.mean_cost),
                at.task + 1
            ),
        }
    }

    /// Whether the event closes a task (a progress display ends its line there).
    pub fn ends_task(&self) -> bool {
        matches!(self, Event::TaskDone { .. })
    }
}

/// Receives a driver's events (progress lines, timings, files).
pub trait Observer {
    /// One event, in the order the driver reaches it.
    fn observe(&mut self, event: &Event<'_>);
}

impl<F: FnMut(&Event<'_>)> Observer for F {
    fn observe(&mut self, event: &Event<'_>) {
        self(event)
    }
}

/// The events of an iteration a method just judged (with `verdict`): its `report` (the unit's
/// last in the method's history), and the end of the local loop if it ran out of iterations.
/// Both drivers report an iteration through this.
pub fn report_sampled(
    observer: &mut dyn Observer,
    at: At,
    report: Option<&IterationReport>,
    verdict: Verdict,
    samples: usize,
    max_iterations: usize,
) {
    if let Some(report) = report {
        observer.observe(&Event::Sampled {
            at,
            report,
            samples,
        });
    }
    if verdict == Verdict::OutOfIterations {
        observer.observe(&Event::OutOfIterations { at, max_iterations });
    }
}

/// An observer that ignores everything.
pub struct Silent;

impl Observer for Silent {
    fn observe(&mut self, _: &Event<'_>) {}
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report(iteration: usize, noiseless: Option<f64>) -> IterationReport {
        IterationReport {
            iteration,
            mean_cost: 12.5,
            mean_goal_error: 0.25,
            successes: 3,
            noiseless_goal_error: noiseless,
            kl: None,
            eta: None,
        }
    }

    #[test]
    fn lines_number_tasks_from_one_and_iterations_from_zero() {
        let at = At {
            task: 1,
            of: 4,
            condition: 3,
        };
        let r = report(2, Some(0.0123));
        let sampled = Event::Sampled {
            at,
            report: &r,
            samples: 5,
        };
        assert_eq!(
            sampled.line(),
            "task 2/4 (condition 3) iteration 2: mean cost 12.500, final goal error 0.2500, successes 3/5, noiseless 0.0123"
        );
        assert!(!sampled.ends_task());
        let plain = report(0, None);
        let line = Event::Sampled {
            at,
            report: &plain,
            samples: 5,
        }
        .line();
        assert!(line.ends_with("successes 3/5"), "{line}");
        let done = Event::TaskDone {
            at,
            solved: true,
            last: Some(&r),
            policy_successes: 2,
        };
        assert_eq!(
            done.line(),
            "task 2/4 (condition 3): local solved after 3 iteration(s), mean cost 12.500; global policy holds on 2/2 tasks so far"
        );
        assert!(done.ends_task());
        let mut seen = Vec::new();
        let mut collect = |e: &Event<'_>| seen.push(e.line());
        collect.observe(&Event::OutOfIterations {
            at,
            max_iterations: 50,
        });
        collect.observe(&Event::Training {
            at,
            iteration: 9,
            samples: 63,
        });
        assert_eq!(
            seen,
            [
                "task 2/4: the local controller did not succeed in 50 iterations; the policy is not trained on it",
                "task 2/4: local controller solved at iteration 9; training the global policy on 63 samples"
            ]
        );
    }
}
