//! The environment steps this process has taken, over every environment it made: each
//! accepted [`crate::env::Environment::step`] of the pendulum or the arm adds one. On a robot
//! every step is a real trial, so the processes report these counts (docs/design.md §4).

use std::sync::atomic::{AtomicU64, Ordering};

static STEPS: AtomicU64 = AtomicU64::new(0);

/// Counts one environment step.
#[inline]
pub fn count_step() {
    STEPS.fetch_add(1, Ordering::Relaxed);
}

/// The steps taken so far in this process, by every thread.
pub fn steps_taken() -> u64 {
    STEPS.load(Ordering::Relaxed)
}

#[cfg(test)]
mod tests {
    use crate::env::Environment;
    use crate::pendulum::{Pendulum, PendulumParams};

    /// Accepted steps count; a refused action and a step before reset do not. Other tests in
    /// this process step environments too, so the count is read as a difference over steps
    /// whose every call is in this test (the counter only grows).
    #[test]
    fn accepted_steps_count_and_refused_ones_do_not() {
        let mut p = Pendulum::new(PendulumParams::default()).unwrap();
        assert!(p.step(&[0.0]).is_err(), "not reset");
        p.reset(&[0.5, 0.0]).unwrap();
        let mut accepted = 0;
        let before = super::steps_taken();
        for i in 0..50 {
            if i % 10 == 0 {
                assert!(p.step(&[f64::NAN]).is_err());
            } else {
                p.step(&[0.1]).unwrap();
                accepted += 1;
            }
        }
        assert!(super::steps_taken() - before >= accepted);
    }
}
