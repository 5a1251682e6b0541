//! Algorithm 2 as an I/O-free state machine (the outer loop; each task's inner loop is a
//! [`LocalLoop`]): it says what comes next — an iteration's samples, a fit and C-step, D_m and
//! the S-step, the policy's evaluation, the end of a task — and is told when each is done. It
//! owns the order of the steps and when a step is skipped (an unsolved task is not trained on,
//! and nothing is evaluated before a policy exists), so every driver (the supervisor over the
//! worker processes, a single-process loop) runs the same sequence.
//!
//! The S-step of task m, the local loop of task m + 1 and the evaluation of an earlier policy do
//! not depend on each other (the local loop never reads the global policy), so the sequence
//! lets them overlap: after [`Next::CollectAndTrain`] of task m comes task m + 1's local loop;
//! then, if task m + 1 is solved, its D_m and S-step, and only then task m's [`Next::Evaluate`]
//! and [`Next::TaskDone`] (if it is not solved, task m's end comes as soon as its loop is
//! over). A driver over processes trains task m while the next task samples, fits and steps,
//! and evaluates task m's policy while it trains task m + 1; a driver in one process may train
//! when the policy is next needed. Every result is the same as in the strict order; only the
//! place of task m's report moves.

use crate::local::config::IlqrConfig;

use crate::local::task_loop::IterationReport;
use crate::local::task_loop::{LocalLoop, SampleOutcome, Verdict};

/// What the driver does next.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Next {
    /// Task `task`'s N rollouts of its local controller at `iteration` (samples 0..N).
    Sample { task: usize, iteration: usize },
    /// A dynamics fit on those samples and a C-step: the controller of `iteration` + 1 (with a
    /// fresh start if `fresh_start` names its attempt).
    Improve {
        task: usize,
        iteration: usize,
        fresh_start: Option<usize>,
    },
    /// D_m: the `collect_samples` more rollouts of the controller solved at `iteration`
    /// (samples N..N + collect), then the S-step on the successful ones. The driver may let the
    /// S-step run on while the steps that follow go on (the previous task's evaluation, the
    /// next task's local loop); it must be finished by this task's [`Next::Evaluate`], and the
    /// previous task's S-step by this one's start.
    CollectAndTrain { task: usize, iteration: usize },
    /// The global policy (last trained on task `policy_task`) alone on every task 0..=`task`.
    Evaluate { task: usize, policy_task: usize },
    /// Task `task` is over: the driver writes its results and calls [`Sequence::task_done`].
    TaskDone { task: usize },
    /// Every task of the order is done.
    Finished,
}

impl Next {
    /// The task the step belongs to (None for [`Next::Finished`]).
    pub fn task(&self) -> Option<usize> {
        match *self {
            Next::Sample { task, .. }
            | Next::Improve { task, .. }
            | Next::CollectAndTrain { task, .. }
            | Next::Evaluate { task, .. }
            | Next::TaskDone { task } => Some(task),
            Next::Finished => None,
        }
    }
}

#[derive(Debug, Clone)]
enum Phase {
    Local,
    Improve(Option<usize>),
    Train(usize),
    Evaluate,
    Done,
}

/// A trained task whose evaluation and end wait for the next task's local loop.
#[derive(Debug, Clone)]
struct Trained {
    task: usize,
    local: LocalLoop,
    solved_at: Option<usize>,
    evaluated: bool,
}

/// Algorithm 2's position: the task, its local loop, and the phase within the task.
#[derive(Debug, Clone)]
pub struct Sequence {
    ilqr: IlqrConfig,
    retry_after: usize,
    tasks: usize,
    task: usize,
    local: LocalLoop,
    phase: Phase,
    /// The task the policy was last trained on (None: no policy yet).
    policy_task: Option<usize>,
    /// The iteration task `task` was solved at, if it was.
    solved_at: Option<usize>,
    /// The tasks trained but not yet ended, oldest first (at most two; see the module docs).
    trained: Vec<Trained>,
}

impl Sequence {
    /// At task `first` of `tasks` (`first` > 0: a resumed run, whose policy was trained up to
    /// task `first` − 1), under `[ilqr]` and `[search] retry_after`.
    pub fn new(ilqr: &IlqrConfig, retry_after: usize, tasks: usize, first: usize) -> Self {
        Sequence {
            ilqr: ilqr.clone(),
            retry_after,
            tasks,
            task: first,
            local: LocalLoop::new(ilqr).with_retry_after(retry_after),
            phase: Phase::Local,
            policy_task: first.checked_sub(1),
            solved_at: None,
            trained: Vec::new(),
        }
    }

    /// The order grew to `tasks` (tasks added while the job runs are learned after the ones
    /// before).
    pub fn set_tasks(&mut self, tasks: usize) {
        self.tasks = self.tasks.max(tasks);
    }

    /// The trained task whose turn it is: the oldest, once a later task is trained too, the
    /// current task's loop ended unsolved, or there is no task after it.
    fn trained_due(&self) -> Option<&Trained> {
        let unsolved_over = matches!(self.phase, Phase::Evaluate | Phase::Done);
        self.trained
            .first()
            .filter(|_| self.trained.len() > 1 || unsolved_over || self.task >= self.tasks)
    }

    /// What comes next.
    pub fn next(&self) -> Next {
        if let Some(t) = self.trained_due() {
            return if t.evaluated {
                Next::TaskDone { task: t.task }
            } else {
                Next::Evaluate {
                    task: t.task,
                    policy_task: t.task,
                }
            };
        }
        let task = self.task;
        if task >= self.tasks {
            return Next::Finished;
        }
        match self.phase {
            Phase::Local => Next::Sample {
                task,
                iteration: self.local.iteration(),
            },
            Phase::Improve(fresh_start) => Next::Improve {
                task,
                iteration: self.local.iteration(),
                fresh_start,
            },
            Phase::Train(iteration) => Next::CollectAndTrain { task, iteration },
            Phase::Evaluate => match self.policy_task {
                Some(policy_task) => Next::Evaluate { task, policy_task },
                None => Next::TaskDone { task },
            },
            Phase::Done => Next::TaskDone { task },
        }
    }

    /// The current iteration's samples: the local loop's verdict decides what follows.
    pub fn sampled(&mut self, outcomes: &[SampleOutcome]) -> Verdict {
        self.sampled_with_noiseless(outcomes, None)
    }

    /// [`Self::sampled`] with the outcome of the controller's noiseless rollout (see
    /// [`LocalLoop::record_with_noiseless`]).
    pub fn sampled_with_noiseless(
        &mut self,
        outcomes: &[SampleOutcome],
        noiseless: Option<SampleOutcome>,
    ) -> Verdict {
        let verdict = self.local.record_with_noiseless(outcomes, noiseless);
        self.phase = match verdict {
            Verdict::Step => Phase::Improve(self.local.fresh_start()),
            Verdict::Solved => {
                self.solved_at = Some(self.local.iteration());
                Phase::Train(self.local.iteration())
            }
            Verdict::OutOfIterations => Phase::Evaluate,
        };
        verdict
    }

    /// The fit and C-step were taken (with the step's KL, if bounded, and η).
    pub fn improved(&mut self, kl: Option<f64>, eta: f64) {
        self.local.stepped(kl, eta);
        self.phase = Phase::Local;
    }

    /// The S-step of the current task is done or under way: the policy is (or will be, by
    /// this task's evaluation) task `task`'s, and the next task's local loop may begin.
    pub fn trained(&mut self) {
        self.policy_task = Some(self.task);
        let local = std::mem::replace(
            &mut self.local,
            LocalLoop::new(&self.ilqr).with_retry_after(self.retry_after),
        );
        self.trained.push(Trained {
            task: self.task,
            local,
            solved_at: self.solved_at.take(),
            evaluated: false,
        });
        self.task += 1;
        self.phase = Phase::Local;
    }

    /// The policy was evaluated (the step [`Self::next`] asked for).
    pub fn evaluated(&mut self) {
        let due = self.trained_due().is_some();
        match self.trained.first_mut() {
            Some(t) if due => t.evaluated = true,
            _ => self.phase = Phase::Done,
        }
    }

    /// The task [`Self::next`] said was done has its results out: on to what follows.
    pub fn task_done(&mut self) {
        if self.trained_due().is_some() {
            self.trained.remove(0);
            return;
        }
        self.task += 1;
        self.local = LocalLoop::new(&self.ilqr).with_retry_after(self.retry_after);
        self.phase = Phase::Local;
        self.solved_at = None;
    }

    /// How many tasks the order has.
    pub fn tasks(&self) -> usize {
        self.tasks
    }

    /// The current task: the one whose local loop runs (or ran last).
    pub fn task(&self) -> usize {
        self.task
    }

    /// The iteration the current task was solved at, if it was.
    pub fn solved_at(&self) -> Option<usize> {
        self.solved_at
    }

    /// The current task's local loop (its iteration reports).
    pub fn local(&self) -> &LocalLoop {
        &self.local
    }

    /// The last iteration's report of the current task.
    pub fn last(&self) -> Option<&IterationReport> {
        self.local.last()
    }

    /// The local loop and solved iteration of `task`, the one a [`Next::Evaluate`] or
    /// [`Next::TaskDone`] names: a trained task waiting for its end, or the current one.
    pub fn ending(&self, task: usize) -> (&LocalLoop, Option<usize>) {
        match self.trained.iter().find(|t| t.task == task) {
            Some(t) => (&t.local, t.solved_at),
            None => (&self.local, self.solved_at),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ilqr(max_iterations: usize) -> IlqrConfig {
        IlqrConfig {
            max_iterations,
            min_iterations: 0,
            success_fraction: 1.0,
            ..IlqrConfig::default()
        }
    }

    fn outcomes(succeed: bool) -> Vec<SampleOutcome> {
        vec![
            SampleOutcome {
                cost: 1.0,
                goal_error: 0.1,
                succeeded: succeed,
            };
            3
        ]
    }

    /// Drives `seq` with each task's iterations succeeding from `solve_at[task]` on (None:
    /// never), and returns every step it asked for.
    fn drive(seq: &mut Sequence, solve_at: &[Option<usize>]) -> Vec<Next> {
        let mut steps = Vec::new();
        loop {
            let next = seq.next();
            steps.push(next);
            match next {
                Next::Sample { task, iteration } => {
                    let ok = solve_at[task].is_some_and(|k| iteration >= k);
                    seq.sampled(&outcomes(ok));
                }
                Next::Improve { .. } => seq.improved(None, 1.0),
                Next::CollectAndTrain { .. } => seq.trained(),
                Next::Evaluate { .. } => seq.evaluated(),
                Next::TaskDone { .. } => seq.task_done(),
                Next::Finished => return steps,
            }
        }
    }

    #[test]
    fn a_solved_task_is_trained_and_evaluated_and_an_unsolved_one_is_not_trained() {
        let mut seq = Sequence::new(&ilqr(3), 0, 3, 0);
        let steps = drive(&mut seq, &[None, Some(1), None]);
        use Next::*;
        let sample = |task, iteration| Sample { task, iteration };
        let improve = |task, iteration| Improve {
            task,
            iteration,
            fresh_start: None,
        };
        assert_eq!(
            steps,
            vec![
                // Task 0 never succeeds: three iterations, no training, and nothing to evaluate.
                sample(0, 0),
                improve(0, 0),
                sample(0, 1),
                improve(0, 1),
                sample(0, 2),
                TaskDone { task: 0 },
                // Task 1 succeeds at iteration 1: D_m and the S-step; task 2's local loop
                // runs beside the S-step, then task 1 is evaluated and ends.
                sample(1, 0),
                improve(1, 0),
                sample(1, 1),
                CollectAndTrain {
                    task: 1,
                    iteration: 1
                },
                sample(2, 0),
                improve(2, 0),
                sample(2, 1),
                improve(2, 1),
                sample(2, 2),
                Evaluate {
                    task: 1,
                    policy_task: 1
                },
                TaskDone { task: 1 },
                // Task 2 fails, but a policy exists: it is evaluated (still task 1's).
                Evaluate {
                    task: 2,
                    policy_task: 1
                },
                TaskDone { task: 2 },
                Finished,
            ]
        );
    }

    #[test]
    fn a_trained_task_ends_after_the_next_tasks_s_step_and_the_last_at_once() {
        let mut seq = Sequence::new(&ilqr(3), 0, 2, 0);
        let steps = drive(&mut seq, &[Some(0), Some(1)]);
        use Next::*;
        let sample = |task, iteration| Sample { task, iteration };
        assert_eq!(
            steps,
            vec![
                sample(0, 0),
                CollectAndTrain {
                    task: 0,
                    iteration: 0
                },
                // Task 1's local loop beside task 0's S-step.
                sample(1, 0),
                Improve {
                    task: 1,
                    iteration: 0,
                    fresh_start: None
                },
                sample(1, 1),
                // Task 1's D_m and S-step, then task 0's evaluation beside that S-step.
                CollectAndTrain {
                    task: 1,
                    iteration: 1
                },
                Evaluate {
                    task: 0,
                    policy_task: 0
                },
                TaskDone { task: 0 },
                // No task after the last: its evaluation and end follow its training.
                Evaluate {
                    task: 1,
                    policy_task: 1
                },
                TaskDone { task: 1 },
                Finished,
            ]
        );
        assert!(steps.iter().all(|s| s.task().is_some() == (*s != Finished)));
    }

    #[test]
    fn each_task_ends_after_the_next_ones_s_step_has_begun() {
        let mut seq = Sequence::new(&ilqr(3), 0, 3, 0);
        let steps = drive(&mut seq, &[Some(0), Some(0), Some(0)]);
        use Next::*;
        let (c, e, d) = (
            |task| CollectAndTrain { task, iteration: 0 },
            |task| Evaluate {
                task,
                policy_task: task,
            },
            |task| TaskDone { task },
        );
        let s = |task| Sample { task, iteration: 0 };
        let want = vec![
            s(0),
            c(0),
            s(1),
            c(1),
            e(0),
            d(0),
            s(2),
            c(2),
            e(1),
            d(1),
            e(2),
            d(2),
            Finished,
        ];
        assert_eq!(steps, want);
    }

    #[test]
    fn a_task_ends_with_its_own_local_loop_while_the_next_one_runs() {
        let mut seq = Sequence::new(&ilqr(3), 0, 2, 0);
        seq.sampled(&outcomes(false));
        seq.improved(None, 1.0);
        seq.sampled(&outcomes(true));
        assert_eq!(seq.solved_at(), Some(1));
        seq.trained();
        // Task 1 runs; task 0's reports and solved iteration are kept for its end.
        assert_eq!(seq.task(), 1);
        assert!(seq.local().reports().is_empty());
        assert_eq!(seq.solved_at(), None);
        seq.sampled(&outcomes(true));
        assert_eq!(seq.local().reports().len(), 1);
        let (local, solved) = seq.ending(0);
        assert_eq!((local.reports().len(), solved), (2, Some(1)));
        let (local, solved) = seq.ending(1);
        assert_eq!((local.reports().len(), solved), (1, Some(0)));
        // A task added while the last one trains runs beside its S-step too.
        let mut seq = Sequence::new(&ilqr(3), 0, 1, 0);
        seq.sampled(&outcomes(true));
        seq.trained();
        assert!(matches!(seq.next(), Next::Evaluate { task: 0, .. }));
        seq.set_tasks(2);
        assert_eq!(
            seq.next(),
            Next::Sample {
                task: 1,
                iteration: 0
            }
        );
    }

    #[test]
    fn a_resumed_sequence_starts_at_its_task_with_the_earlier_policy_and_grows() {
        let mut seq = Sequence::new(&ilqr(2), 0, 2, 1);
        assert_eq!(
            seq.next(),
            Next::Sample {
                task: 1,
                iteration: 0
            }
        );
        seq.sampled(&outcomes(false));
        seq.improved(None, 1.0);
        seq.sampled(&outcomes(false));
        assert_eq!(
            seq.next(),
            Next::Evaluate {
                task: 1,
                policy_task: 0
            }
        );
        seq.evaluated();
        seq.task_done();
        assert_eq!(seq.next(), Next::Finished);
        seq.set_tasks(3);
        assert_eq!(
            seq.next(),
            Next::Sample {
                task: 2,
                iteration: 0
            }
        );
    }

    #[test]
    fn a_stalled_loop_asks_for_a_fresh_start() {
        let mut seq = Sequence::new(&ilqr(5), 2, 1, 0);
        seq.sampled(&outcomes(false));
        assert!(matches!(
            seq.next(),
            Next::Improve {
                fresh_start: None,
                ..
            }
        ));
        seq.improved(None, 1.0);
        seq.sampled(&outcomes(false));
        assert_eq!(
            seq.next(),
            Next::Improve {
                task: 0,
                iteration: 1,
                fresh_start: Some(1)
            }
        );
    }
}
