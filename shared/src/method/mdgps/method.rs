//! MDGPS (Algorithm 1) as a [`Method`]: [`Schedule`]'s steps in the [`Request`] vocabulary.
//! Every condition is a unit from the start; each iteration begins and samples every unit,
//! improves each against the policy, trains the policy on all of them, evaluates it and closes
//! the iteration.

use crate::method::interface::Method;
use crate::method::request::{
    Against, Close, Done, Fed, History, MethodError, Request, Serving, Train,
};

use super::{Next, Schedule};

/// MDGPS's outer loop: [`Schedule`], plus where it is within a step that takes two requests
/// (a unit's samples begin with its assignment; an iteration's report is an evaluation, then
/// its row).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Mdgps {
    schedule: Schedule,
    units: usize,
    iterations: usize,
    /// The current [`Next::Sample`]'s unit was begun, or the [`Next::Report`]'s policy evaluated.
    half_done: bool,
}

impl Mdgps {
    /// `iterations` iterations over `units` conditions; `untrained`: the policy has not been
    /// trained yet, so the first iteration catches up.
    pub fn new(units: usize, iterations: usize, untrained: bool) -> Self {
        Mdgps {
            schedule: Schedule::new(units, iterations, untrained),
            units,
            iterations,
            half_done: false,
        }
    }
}

impl Mdgps {
    /// A resumed run of `iterations` over `units` conditions, `done` of them over: the first
    /// request is iteration `done`'s first unit.
    pub fn resumed(units: usize, iterations: usize, done: usize) -> Self {
        Mdgps {
            schedule: Schedule::resumed(units, iterations, done),
            units,
            iterations,
            half_done: false,
        }
    }
}

impl Method for Mdgps {
    fn name(&self) -> &'static str {
        "mdgps"
    }

    fn serving(&self) -> Serving {
        Serving::ALL_AT_ONCE
    }

    fn next(&self) -> Request {
        match self.schedule.next() {
            Next::Sample { condition, .. } if !self.half_done => Request::Begin { unit: condition },
            Next::Sample {
                condition,
                iteration,
            } => Request::Sample {
                unit: condition,
                iteration,
                noiseless: false,
            },
            Next::CatchUp => Request::Train {
                what: Train::CatchUp,
                iteration: 0,
            },
            Next::CStep {
                condition,
                iteration,
            } => Request::Improve {
                unit: condition,
                iteration,
                against: Against::Policy,
                fresh_start: None,
            },
            Next::Train { iteration } => Request::Train {
                what: Train::Joint,
                iteration,
            },
            Next::Report { iteration } if !self.half_done => Request::Evaluate {
                units: self.units,
                policy_of: iteration,
                noisy: false,
            },
            Next::Report { iteration } => Request::Close(Close::Iteration(iteration)),
            Next::Finished => Request::Finished,
        }
    }

    fn feed(&mut self, done: Done<'_>) -> Result<Fed, MethodError> {
        match (self.next(), done) {
            (Request::Begin { .. }, Done::Begun) | (Request::Evaluate { .. }, Done::Evaluated) => {
                self.half_done = true;
            }
            (Request::Sample { .. }, Done::Sampled { .. })
            | (Request::Improve { .. }, Done::Improved { .. })
            | (Request::Train { .. }, Done::Trained)
            | (Request::Close(_), Done::Closed) => {
                self.half_done = false;
                self.schedule.done();
            }
            (request, done) => {
                return Err(MethodError {
                    method: "mdgps",
                    request,
                    done: done.name(),
                });
            }
        }
        Ok(Fed::Nothing)
    }

    fn units(&self) -> usize {
        self.units
    }

    fn max_iterations(&self) -> usize {
        self.iterations
    }

    fn grow(&mut self, _units: usize) -> bool {
        false
    }

    fn between_units(&self) -> bool {
        false
    }

    fn history(&self, _unit: usize) -> Option<History<'_>> {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_schedule_step_is_a_request_and_samples_and_reports_take_two() {
        let mut m = Mdgps::new(2, 1, true);
        let mut got = Vec::new();
        loop {
            let r = m.next();
            got.push(r);
            let done = match r {
                Request::Finished => break,
                Request::Begin { .. } => Done::Begun,
                Request::Sample { .. } => Done::Sampled {
                    outcomes: &[],
                    noiseless: None,
                },
                Request::Improve { .. } => Done::Improved {
                    kl: None,
                    eta: f64::NAN,
                },
                Request::Train { .. } => Done::Trained,
                Request::Evaluate { .. } => Done::Evaluated,
                Request::Close(_) => Done::Closed,
            };
            m.feed(done).expect("its own answer");
        }
        let sample = |unit| Request::Sample {
            unit,
            iteration: 0,
            noiseless: false,
        };
        let improve = |unit| Request::Improve {
            unit,
            iteration: 0,
            against: Against::Policy,
            fresh_start: None,
        };
        assert_eq!(
            got,
            vec![
                Request::Begin { unit: 0 },
                sample(0),
                Request::Begin { unit: 1 },
                sample(1),
                Request::Train {
                    what: Train::CatchUp,
                    iteration: 0,
                },
                improve(0),
                improve(1),
                Request::Train {
                    what: Train::Joint,
                    iteration: 0,
                },
                Request::Evaluate {
                    units: 2,
                    policy_of: 0,
                    noisy: false,
                },
                Request::Close(Close::Iteration(0)),
                Request::Finished,
            ]
        );
        let s = Mdgps::new(2, 1, true).serving();
        assert!(s.all_at_once && !s.grows && s.resumes && !s.anchors);
        assert!(
            m.feed(Done::Begun).is_err(),
            "nothing is asked once finished"
        );
    }
}
