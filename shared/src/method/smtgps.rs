//! SMT-GPS (the paper's Algorithm 2) as a [`Method`]: [`Sequence`]'s steps in the
//! [`Request`] vocabulary. Tasks come one after another; each task's local loop improves its
//! controller against the previous one, and a solved task's D_m trains the policy with its EWC
//! anchor left after it.

use crate::local::config::IlqrConfig;
use crate::method::interface::Method;
use crate::method::request::{
    Against, Close, Done, Fed, History, MethodError, Request, Serving, Train,
};
use crate::method::sequence::{Next, Sequence};

/// SMT-GPS's outer loop: [`Sequence`], plus the task whose [`Request::Begin`] was done.
#[derive(Debug, Clone)]
pub struct SmtGps {
    seq: Sequence,
    noiseless: bool,
    max_iterations: usize,
    begun: Option<usize>,
}

impl SmtGps {
    /// At task `first` of `tasks` (`first` > 0: a resumed run, its policy trained up to task
    /// `first` − 1), under `[ilqr]` and `[search] retry_after`.
    pub fn new(ilqr: &IlqrConfig, retry_after: usize, tasks: usize, first: usize) -> Self {
        SmtGps {
            seq: Sequence::new(ilqr, retry_after, tasks, first),
            noiseless: ilqr.noiseless_success,
            max_iterations: ilqr.max_iterations,
            begun: None,
        }
    }

    /// The sequence it runs (its position, the current task's local loop).
    pub fn sequence(&self) -> &Sequence {
        &self.seq
    }

    fn wrong(&self, done: &Done<'_>) -> MethodError {
        MethodError {
            method: "smt-gps",
            request: self.next(),
            done: done.name(),
        }
    }
}

impl Method for SmtGps {
    fn name(&self) -> &'static str {
        "smt-gps"
    }

    fn serving(&self) -> Serving {
        Serving::SEQUENTIAL
    }

    fn next(&self) -> Request {
        match self.seq.next() {
            Next::Sample { task, .. } if self.begun != Some(task) => Request::Begin { unit: task },
            Next::Sample { task, iteration } => Request::Sample {
                unit: task,
                iteration,
                noiseless: self.noiseless,
            },
            Next::Improve {
                task,
                iteration,
                fresh_start,
            } => Request::Improve {
                unit: task,
                iteration,
                against: Against::Previous,
                fresh_start,
            },
            Next::CollectAndTrain { task, iteration } => Request::Train {
                what: Train::Task(task),
                iteration,
            },
            Next::Evaluate { task, policy_task } => Request::Evaluate {
                units: task + 1,
                policy_of: policy_task,
                noisy: true,
            },
            Next::TaskDone { task } => Request::Close(Close::Unit(task)),
            Next::Finished => Request::Finished,
        }
    }

    fn feed(&mut self, done: Done<'_>) -> Result<Fed, MethodError> {
        let next = self.next();
        match (next, done) {
            (Request::Begin { unit }, Done::Begun) => self.begun = Some(unit),
            (
                Request::Sample { .. },
                Done::Sampled {
                    outcomes,
                    noiseless,
                },
            ) => {
                return Ok(Fed::Judged(
                    self.seq.sampled_with_noiseless(outcomes, noiseless),
                ));
            }
            (Request::Improve { .. }, Done::Improved { kl, eta }) => self.seq.improved(kl, eta),
            (Request::Train { .. }, Done::Trained) => self.seq.trained(),
            (Request::Evaluate { .. }, Done::Evaluated) => self.seq.evaluated(),
            (Request::Close(_), Done::Closed) => self.seq.task_done(),
            (_, done) => return Err(self.wrong(&done)),
        }
        Ok(Fed::Nothing)
    }

    fn units(&self) -> usize {
        self.seq.tasks()
    }

    fn max_iterations(&self) -> usize {
        self.max_iterations
    }

    fn grow(&mut self, units: usize) -> bool {
        self.seq.set_tasks(units);
        true
    }

    fn between_units(&self) -> bool {
        self.seq.local().reports().is_empty()
    }

    fn history(&self, unit: usize) -> Option<History<'_>> {
        let (local, solved_at) = self.seq.ending(unit);
        Some(History {
            reports: local.reports(),
            solved_at,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::local::task_loop::SampleOutcome;

    fn ilqr() -> IlqrConfig {
        IlqrConfig {
            max_iterations: 3,
            min_iterations: 0,
            success_fraction: 1.0,
            noiseless_success: false,
            ..IlqrConfig::default()
        }
    }

    /// Drives `method`, each task succeeding from iteration `solve_at[task]` on.
    fn requests(method: &mut dyn Method, solve_at: &[Option<usize>]) -> Vec<Request> {
        let mut out = Vec::new();
        loop {
            let r = method.next();
            assert_eq!(r, method.next(), "next reads only");
            out.push(r);
            let outcomes;
            let done = match r {
                Request::Finished => return out,
                Request::Begin { .. } => Done::Begun,
                Request::Sample {
                    unit, iteration, ..
                } => {
                    let ok = solve_at[unit].is_some_and(|k| iteration >= k);
                    outcomes = vec![
                        SampleOutcome {
                            cost: 1.0,
                            goal_error: 0.1,
                            succeeded: ok,
                        };
                        2
                    ];
                    Done::Sampled {
                        outcomes: &outcomes,
                        noiseless: None,
                    }
                }
                Request::Improve { .. } => Done::Improved { kl: None, eta: 1.0 },
                Request::Train { .. } => Done::Trained,
                Request::Evaluate { .. } => Done::Evaluated,
                Request::Close(Close::Unit(u)) => {
                    // The closing task's history is its own: solved where it was told to be.
                    let h = method.history(u).expect("a history per task");
                    assert_eq!(h.solved_at, solve_at[u].filter(|&k| k < 3));
                    Done::Closed
                }
                Request::Close(_) => Done::Closed,
            };
            method.feed(done).expect("the request's own answer");
            assert!(out.len() < 200, "the method does not end");
        }
    }

    #[test]
    fn the_requests_follow_the_sequence_with_one_begin_per_task() {
        let mut m = SmtGps::new(&ilqr(), 0, 2, 0);
        let got = requests(&mut m, &[Some(1), Some(0)]);
        let sample = |unit, iteration| Request::Sample {
            unit,
            iteration,
            noiseless: false,
        };
        assert_eq!(
            got,
            vec![
                Request::Begin { unit: 0 },
                sample(0, 0),
                Request::Improve {
                    unit: 0,
                    iteration: 0,
                    against: Against::Previous,
                    fresh_start: None,
                },
                sample(0, 1),
                Request::Train {
                    what: Train::Task(0),
                    iteration: 1,
                },
                // Task 1's loop runs beside task 0's S-step; task 0 ends after task 1's D_m.
                Request::Begin { unit: 1 },
                sample(1, 0),
                Request::Train {
                    what: Train::Task(1),
                    iteration: 0,
                },
                Request::Evaluate {
                    units: 1,
                    policy_of: 0,
                    noisy: true,
                },
                Request::Close(Close::Unit(0)),
                Request::Evaluate {
                    units: 2,
                    policy_of: 1,
                    noisy: true,
                },
                Request::Close(Close::Unit(1)),
                Request::Finished,
            ]
        );
    }

    #[test]
    fn an_answer_to_another_request_is_refused_and_changes_nothing() {
        let mut m = SmtGps::new(&ilqr(), 0, 1, 0);
        let before = m.next();
        let e = m.feed(Done::Trained).unwrap_err();
        assert_eq!(e.request, before);
        assert_eq!(e.done, "Trained");
        assert_eq!(m.next(), before);
    }

    #[test]
    fn policy1_is_smt_gps_without_anchors_and_takes_the_same_steps() {
        let mut a = SmtGps::new(&ilqr(), 0, 3, 0);
        let mut b = crate::method::policy1::Policy1(SmtGps::new(&ilqr(), 0, 3, 0));
        let solve = [Some(2), None, Some(0)];
        assert_eq!(requests(&mut a, &solve), requests(&mut b, &solve));
        assert!(a.serving().anchors && !b.serving().anchors);
        assert_eq!(
            Serving {
                anchors: true,
                ..b.serving()
            },
            a.serving()
        );
    }

    #[test]
    fn a_task_added_while_it_runs_is_learned_after_the_others() {
        let mut m = SmtGps::new(&ilqr(), 0, 1, 0);
        assert!(m.between_units());
        assert!(m.grow(2));
        assert_eq!(m.units(), 2);
        let got = requests(&mut m, &[Some(0), Some(0)]);
        let begins: Vec<_> = got
            .iter()
            .filter(|r| matches!(r, Request::Begin { .. }))
            .collect();
        assert_eq!(begins.len(), 2);
    }
}
