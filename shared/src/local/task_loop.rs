//! The local loop of one task (lines 4–8 of Algorithm 2) as an I/O-free state machine: it is
//! told each iteration's sample outcomes and says whether to step the controller, stop with
//! success, or stop out of iterations. It owns the loop's rules once (the success test with its
//! hold steps, the success fraction, the minimum and maximum iterations, the iteration
//! summaries), so the single-process loop ([`crate::local::ilqr::solve_condition`]) and the
//! supervisor's pipeline drive the same rules and report the same numbers.

use smtgps_sim::env::Environment;

use crate::local::config::IlqrConfig;

/// What one iteration saw and did.
#[derive(Debug, Clone, PartialEq)]
pub struct IterationReport {
    /// Iteration index (0-based).
    pub iteration: usize,
    /// Mean total cost of the iteration's samples.
    pub mean_cost: f64,
    /// Mean goal error of their final states.
    pub mean_goal_error: f64,
    /// How many of the samples succeeded.
    pub successes: usize,
    /// The goal error of the controller's noiseless rollout, where it was run
    /// (`noiseless_success`).
    pub noiseless_goal_error: Option<f64>,
    /// The KL of the step taken after sampling (None on the last, successful, iteration).
    pub kl: Option<f64>,
    /// The η of that step.
    pub eta: Option<f64>,
}

/// One rollout of an iteration as the loop judges it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampleOutcome {
    /// Σ ℓ.
    pub cost: f64,
    /// Goal error of the final state.
    pub goal_error: f64,
    /// The success test at T and the `hold_steps` states before it.
    pub succeeded: bool,
}

impl SampleOutcome {
    /// The outcome of a trajectory: states `xs` (T × dX, row-major) and per-step costs.
    pub fn of(env: &dyn Environment, config: &IlqrConfig, xs: &[f64], costs: &[f64]) -> Self {
        let dx = env.dims().dx;
        let final_state = &xs[xs.len().saturating_sub(dx)..];
        SampleOutcome {
            cost: costs.iter().sum(),
            goal_error: env.goal_error(final_state),
            succeeded: config.succeeds(env, xs, dx),
        }
    }
}

/// What the loop does after an iteration's samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// Fit the dynamics and step the controller, then sample iteration k + 1.
    Step,
    /// The controller succeeded at this iteration: stop.
    Solved,
    /// The last iteration did not succeed: stop without a step.
    OutOfIterations,
}

/// The loop's state: the iteration whose samples come next, and one report per iteration.
#[derive(Debug, Clone)]
pub struct LocalLoop {
    config: IlqrConfig,
    iteration: usize,
    reports: Vec<IterationReport>,
    /// `[search] retry_after` (0: no fresh starts).
    retry_after: usize,
    /// Iterations in a row in which no sample succeeded.
    stalled: usize,
    /// Fresh starts so far.
    attempts: usize,
    /// The iteration the controller last started at (0, or the iteration after a fresh start):
    /// `min_iterations` counts from it.
    started_at: usize,
    /// The fresh start the step after the last recorded iteration makes, if any.
    fresh: Option<usize>,
}

impl LocalLoop {
    /// A loop at iteration 0 under `config` (`[ilqr]`).
    pub fn new(config: &IlqrConfig) -> Self {
        LocalLoop {
            config: config.clone(),
            iteration: 0,
            reports: Vec::new(),
            retry_after: 0,
            stalled: 0,
            attempts: 0,
            started_at: 0,
            fresh: None,
        }
    }

    /// With fresh starts of a stalled loop: after `retry_after` iterations in a row in which no
    /// sample succeeded, the step starts the controller afresh (attempt 1, 2, …; see
    /// [`Self::fresh_start`]) and `min_iterations` counts again from the next iteration.
    pub fn with_retry_after(mut self, retry_after: usize) -> Self {
        self.retry_after = retry_after;
        self
    }

    /// The fresh start (its attempt) the step after the last recorded iteration makes: the
    /// loop stalled. The single-process loop, the ilqr process and the supervisor all decide it
    /// from the same sample outcomes.
    pub fn fresh_start(&self) -> Option<usize> {
        self.fresh
    }

    /// The iteration whose samples are awaited.
    pub fn iteration(&self) -> usize {
        self.iteration
    }

    /// Records the current iteration's samples and decides. An empty set counts as no
    /// success (its means are NaN). Under `noiseless_success` this is no success either: the
    /// controller's noiseless rollout is missing (see [`Self::record_with_noiseless`]).
    pub fn record(&mut self, outcomes: &[SampleOutcome]) -> Verdict {
        self.record_with_noiseless(outcomes, None)
    }

    /// [`Self::record`] with the outcome of the controller's noiseless rollout, which
    /// `[ilqr] noiseless_success` requires to succeed as well (otherwise it is only reported).
    pub fn record_with_noiseless(
        &mut self,
        outcomes: &[SampleOutcome],
        noiseless: Option<SampleOutcome>,
    ) -> Verdict {
        let n = outcomes.len();
        let mean = |f: fn(&SampleOutcome) -> f64| outcomes.iter().map(f).sum::<f64>() / n as f64;
        let successes = outcomes.iter().filter(|o| o.succeeded).count();
        self.reports.push(IterationReport {
            iteration: self.iteration,
            mean_cost: mean(|o| o.cost),
            mean_goal_error: mean(|o| o.goal_error),
            successes,
            noiseless_goal_error: noiseless.map(|o| o.goal_error),
            kl: None,
            eta: None,
        });
        self.fresh = None;
        let since_start = self.iteration - self.started_at;
        let mean_ok = !self.config.noiseless_success || noiseless.is_some_and(|o| o.succeeded);
        if n > 0 && mean_ok && self.config.done(since_start, successes, n) {
            return Verdict::Solved;
        }
        if self.iteration + 1 >= self.config.max_iterations {
            return Verdict::OutOfIterations;
        }
        self.stalled = if successes == 0 { self.stalled + 1 } else { 0 };
        if self.retry_after > 0 && self.stalled >= self.retry_after {
            self.stalled = 0;
            self.attempts += 1;
            self.started_at = self.iteration + 1;
            self.fresh = Some(self.attempts);
        }
        Verdict::Step
    }

    /// The step after a [`Verdict::Step`] was taken, with its KL (if bounded) and η: the
    /// iteration's report gets them and the loop moves to the next iteration.
    pub fn stepped(&mut self, kl: Option<f64>, eta: f64) {
        if let Some(r) = self.reports.last_mut() {
            r.kl = kl;
            r.eta = Some(eta);
        }
        self.iteration += 1;
    }

    /// The last iteration's report.
    pub fn last(&self) -> Option<&IterationReport> {
        self.reports.last()
    }

    /// Every iteration's report.
    pub fn reports(&self) -> &[IterationReport] {
        &self.reports
    }

    /// The reports, consuming the loop.
    pub fn into_reports(self) -> Vec<IterationReport> {
        self.reports
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn outcomes(n: usize, ok: usize) -> Vec<SampleOutcome> {
        (0..n)
            .map(|i| SampleOutcome {
                cost: i as f64,
                goal_error: 0.1 * i as f64,
                succeeded: i < ok,
            })
            .collect()
    }

    #[test]
    fn a_stalled_loop_starts_afresh_and_counts_its_minimum_again() {
        let config = IlqrConfig {
            max_iterations: 20,
            min_iterations: 2,
            ..IlqrConfig::default()
        };
        let mut l = LocalLoop::new(&config).with_retry_after(3);
        // Iterations 0–2 without a success: the step after iteration 2 is fresh start 1.
        for k in 0..3 {
            assert_eq!(l.record(&outcomes(4, 0)), Verdict::Step);
            assert_eq!(l.fresh_start(), if k == 2 { Some(1) } else { None });
            l.stepped(None, 1.0);
        }
        // Iteration 3 succeeds, but the minimum (2) now counts from iteration 3: it steps, and
        // iteration 4, the second since the fresh start, solves.
        assert_eq!(l.record(&outcomes(4, 4)), Verdict::Step);
        assert_eq!(l.fresh_start(), None);
        l.stepped(None, 1.0);
        assert_eq!(l.record(&outcomes(4, 4)), Verdict::Solved);
        // A success in between resets the count.
        let mut l = LocalLoop::new(&config).with_retry_after(2);
        for ok in [0, 1, 0, 1] {
            assert_eq!(l.record(&outcomes(4, ok)), Verdict::Step);
            assert_eq!(l.fresh_start(), None);
            l.stepped(None, 1.0);
        }
        // Without retry_after there is never a fresh start.
        let mut l = LocalLoop::new(&config);
        for _ in 0..10 {
            l.record(&outcomes(4, 0));
            assert_eq!(l.fresh_start(), None);
            l.stepped(None, 1.0);
        }
    }

    #[test]
    fn the_loop_steps_until_success_after_the_minimum_or_runs_out() {
        let config = IlqrConfig {
            max_iterations: 4,
            min_iterations: 2,
            success_fraction: 0.8,
            ..IlqrConfig::default()
        };
        let mut l = LocalLoop::new(&config);
        // 4 of 5 meet 0.8, but iteration 0 is before the minimum of 2 iterations.
        assert_eq!(l.record(&outcomes(5, 4)), Verdict::Step);
        let r = l.last().unwrap();
        assert_eq!((r.iteration, r.successes), (0, 4));
        assert_eq!((r.mean_cost, r.mean_goal_error), (2.0, 0.2));
        l.stepped(Some(0.5), 3.0);
        assert_eq!(l.iteration(), 1);
        assert_eq!(l.reports()[0].kl, Some(0.5));
        assert_eq!(l.reports()[0].eta, Some(3.0));
        // 3 of 5 fall short of 0.8.
        assert_eq!(l.record(&outcomes(5, 3)), Verdict::Step);
        l.stepped(None, 1.0);
        assert_eq!(l.record(&outcomes(5, 4)), Verdict::Solved);
        assert_eq!(l.last().unwrap().kl, None);
        // Out of iterations: the last one gets no step.
        let mut l = LocalLoop::new(&config);
        for k in 0..3 {
            assert_eq!(l.record(&outcomes(5, 0)), Verdict::Step, "{k}");
            l.stepped(None, 1.0);
        }
        assert_eq!(l.record(&outcomes(5, 0)), Verdict::OutOfIterations);
        assert_eq!(l.into_reports().len(), 4);
        // No samples: never a success.
        let mut l = LocalLoop::new(&config);
        assert_eq!(l.record(&[]), Verdict::Step);
    }

    #[test]
    fn under_noiseless_success_the_mean_rollout_must_succeed_too() {
        let config = IlqrConfig {
            max_iterations: 3,
            noiseless_success: true,
            ..IlqrConfig::default()
        };
        let mean = |succeeded| SampleOutcome {
            cost: 1.0,
            goal_error: if succeeded { 0.01 } else { 0.14 },
            succeeded,
        };
        let mut l = LocalLoop::new(&config);
        // Every sample succeeds, the mean stops short: step on; it is reported.
        assert_eq!(
            l.record_with_noiseless(&outcomes(5, 5), Some(mean(false))),
            Verdict::Step
        );
        assert_eq!(l.last().unwrap().noiseless_goal_error, Some(0.14));
        l.stepped(None, 1.0);
        // Without the mean rollout the rule cannot hold.
        assert_eq!(l.record(&outcomes(5, 5)), Verdict::Step);
        l.stepped(None, 1.0);
        assert_eq!(
            l.record_with_noiseless(&outcomes(5, 5), Some(mean(true))),
            Verdict::Solved
        );
        // The samples still have to succeed.
        let mut l = LocalLoop::new(&config);
        assert_eq!(
            l.record_with_noiseless(&outcomes(5, 4), Some(mean(true))),
            Verdict::Step
        );
        // Off (the paper's rule), the mean is only reported.
        let mut l = LocalLoop::new(&IlqrConfig::default());
        assert_eq!(
            l.record_with_noiseless(&outcomes(5, 5), Some(mean(false))),
            Verdict::Solved
        );
        assert_eq!(l.last().unwrap().noiseless_goal_error, Some(0.14));
    }
}
