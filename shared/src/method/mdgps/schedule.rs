//! Algorithm 1's order of steps as an I/O-free state machine: it says what comes next (a
//! condition's samples and fit, the first S-step's catch-up, a condition's C-step, the S-step on
//! every condition, the iteration's report) and is told when it is done. Every MDGPS driver (the
//! single-process loop of [`crate::method::inproc::run_mdgps`], a driver over the worker processes) follows it,
//! so they take the same steps in the same order.

/// What the driver does next.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Next {
    /// Steps 1-3 for condition m at `iteration`: N rollouts of its local controller p_m, the
    /// dynamics fitted to them with the condition's prior, the cost expanded around them, and the
    /// step multiplier adjusted ([`super::ConditionState::fitted`]).
    Sample { condition: usize, iteration: usize },
    /// The first iteration's catch-up, for an untrained policy only: the S-step on every
    /// condition's samples labelled with the starting controllers, so that the first
    /// linearisation is not of an untrained network.
    CatchUp,
    /// Step 4 for condition m: its C-step against the policy linearised at its samples
    /// ([`super::ConditionState::c_step`]).
    CStep { condition: usize, iteration: usize },
    /// Step 5: the S-step on every condition's samples labelled with the new controllers.
    Train { iteration: usize },
    /// The iteration is over: the policy alone on each condition, reported.
    Report { iteration: usize },
    /// Every iteration is done.
    Finished,
}

/// Where Algorithm 1 is: the iteration and the step within it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Schedule {
    conditions: usize,
    iterations: usize,
    catch_up: bool,
    iteration: usize,
    next: Next,
}

impl Schedule {
    /// `iterations` iterations over `conditions` conditions (both ≥ 1, else it is finished at
    /// once); `untrained`: the policy has not been trained yet, so the first iteration catches up.
    pub fn new(conditions: usize, iterations: usize, untrained: bool) -> Self {
        let next = if conditions == 0 || iterations == 0 {
            Next::Finished
        } else {
            Next::Sample {
                condition: 0,
                iteration: 0,
            }
        };
        Schedule {
            conditions,
            iterations,
            catch_up: untrained,
            iteration: 0,
            next,
        }
    }

    /// A resumed run: `done` of the `iterations` are over (their states kept), so the next step
    /// is iteration `done`'s first sample, with no catch-up; finished if none is left. With
    /// `done` 0 nothing was kept: a fresh start, catch-up included.
    pub fn resumed(conditions: usize, iterations: usize, done: usize) -> Self {
        let mut s = Schedule::new(conditions, iterations, done == 0);
        if done >= iterations {
            s.next = Next::Finished;
        } else if s.next != Next::Finished {
            s.iteration = done;
            s.next = Next::Sample {
                condition: 0,
                iteration: done,
            };
        }
        s
    }

    /// What comes next.
    pub fn next(&self) -> Next {
        self.next
    }

    /// The step [`Self::next`] named is done.
    pub fn done(&mut self) {
        let k = self.iteration;
        let last = self.conditions - 1;
        self.next = match self.next {
            Next::Sample { condition, .. } if condition < last => Next::Sample {
                condition: condition + 1,
                iteration: k,
            },
            Next::Sample { .. } if k == 0 && self.catch_up => Next::CatchUp,
            Next::Sample { .. } | Next::CatchUp => Next::CStep {
                condition: 0,
                iteration: k,
            },
            Next::CStep { condition, .. } if condition < last => Next::CStep {
                condition: condition + 1,
                iteration: k,
            },
            Next::CStep { .. } => Next::Train { iteration: k },
            Next::Train { .. } => Next::Report { iteration: k },
            Next::Report { .. } if k + 1 < self.iterations => {
                self.iteration += 1;
                Next::Sample {
                    condition: 0,
                    iteration: k + 1,
                }
            }
            Next::Report { .. } | Next::Finished => Next::Finished,
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn steps(conditions: usize, iterations: usize, untrained: bool) -> Vec<Next> {
        let mut s = Schedule::new(conditions, iterations, untrained);
        let mut out = Vec::new();
        while s.next() != Next::Finished {
            out.push(s.next());
            s.done();
            assert!(out.len() < 1000, "the schedule does not end");
        }
        out
    }

    #[test]
    fn two_conditions_two_iterations_follow_algorithm_1() {
        use Next::*;
        let s = |condition, iteration| Sample {
            condition,
            iteration,
        };
        let c = |condition, iteration| CStep {
            condition,
            iteration,
        };
        assert_eq!(
            steps(2, 2, true),
            vec![
                s(0, 0),
                s(1, 0),
                CatchUp,
                c(0, 0),
                c(1, 0),
                Train { iteration: 0 },
                Report { iteration: 0 },
                s(0, 1),
                s(1, 1),
                c(0, 1),
                c(1, 1),
                Train { iteration: 1 },
                Report { iteration: 1 },
            ]
        );
        // A trained policy is linearised as it is: no catch-up.
        assert!(!steps(2, 2, false).contains(&CatchUp));
        assert_eq!(steps(2, 2, false).len(), 12);
    }

    #[test]
    fn a_resumed_schedule_takes_the_remaining_iterations_steps_exactly() {
        assert_eq!(Schedule::resumed(2, 3, 0), Schedule::new(2, 3, true));
        for done in 1..3 {
            let mut s = Schedule::resumed(2, 3, done);
            let mut rest = Vec::new();
            while s.next() != Next::Finished {
                rest.push(s.next());
                s.done();
            }
            let all = steps(2, 3, true);
            let from = all
                .iter()
                .position(|&n| {
                    n == Next::Sample {
                        condition: 0,
                        iteration: done,
                    }
                })
                .expect("present");
            assert_eq!(rest, all[from..], "after {done}");
        }
        assert_eq!(Schedule::resumed(2, 3, 3).next(), Next::Finished);
    }

    #[test]
    fn every_step_comes_after_what_it_needs() {
        for (conditions, iterations, untrained) in [(1, 1, true), (3, 4, true), (4, 2, false)] {
            let all = steps(conditions, iterations, untrained);
            let pos = |n: Next| all.iter().position(|&x| x == n).expect("present");
            for k in 0..iterations {
                let train = pos(Next::Train { iteration: k });
                for m in 0..conditions {
                    // A C-step uses its condition's fit, and every S-step the C-steps before it.
                    let sample = pos(Next::Sample {
                        condition: m,
                        iteration: k,
                    });
                    let c_step = pos(Next::CStep {
                        condition: m,
                        iteration: k,
                    });
                    assert!(sample < c_step && c_step < train);
                    // The linearisations of iteration k see every sample of iteration k.
                    let last_sample = pos(Next::Sample {
                        condition: conditions - 1,
                        iteration: k,
                    });
                    assert!(last_sample < c_step);
                }
                assert_eq!(pos(Next::Report { iteration: k }), train + 1);
            }
            assert_eq!(all.contains(&Next::CatchUp), untrained);
            let per = 2 * conditions + 2;
            assert_eq!(all.len(), per * iterations + usize::from(untrained));
        }
        assert!(steps(0, 3, true).is_empty());
        assert!(steps(2, 0, true).is_empty());
    }
}
