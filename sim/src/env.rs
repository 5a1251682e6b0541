//! The environment interface every simulator implements.
//!
//! An environment holds one physical system. [`Environment::reset`] puts it at a *condition*
//! (the task parameters of Table I of the paper: an initial angle for the pendulum, a base offset
//! for the arm), [`Environment::step`] applies one action for one control step of `dt` seconds,
//! and [`Environment::observe`] writes the state x into a caller's slice (so a sampler can write
//! each step straight into a shared-memory sample). The same condition and the same actions give
//! a bitwise identical trajectory.

use thiserror::Error;

/// Errors an environment reports instead of clamping or guessing.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum SimError {
    /// The action slice does not have dU entries.
    #[error("action has {got} entries, but this environment takes dU = {expected}")]
    ActionLength { expected: usize, got: usize },
    /// An action entry is NaN or infinite.
    #[error("action entry {index} is {value} (not finite); actions must be finite numbers")]
    NonFiniteAction { index: usize, value: f64 },
    /// The condition slice does not have the expected number of entries.
    #[error("condition has {got} entries, but this environment takes {expected} ({what})")]
    ConditionLength {
        expected: usize,
        got: usize,
        what: &'static str,
    },
    /// A condition entry is NaN or infinite.
    #[error("condition entry {index} is {value} (not finite)")]
    NonFiniteCondition { index: usize, value: f64 },
    /// The output slice for the state does not have dX entries.
    #[error("state buffer has {got} entries, but this environment's state has dX = {expected}")]
    StateLength { expected: usize, got: usize },
    /// `step` was called before `reset`.
    #[error("step called before reset: reset the environment to a condition first")]
    NotReset,
    /// The simulation produced a non-finite state (a physics blow-up).
    #[error("the simulated state became non-finite at entry {index} (value {value})")]
    NonFiniteState { index: usize, value: f64 },
}

/// Sizes of an environment's state and action and its time discretisation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Dims {
    /// State dimension dX.
    pub dx: usize,
    /// Action dimension dU.
    pub du: usize,
    /// Horizon T (number of actions in one episode).
    pub horizon: usize,
    /// Control step in seconds.
    pub dt: f64,
}

/// A simulated system that can be reset to a condition and stepped with actions.
pub trait Environment {
    /// State and action sizes, horizon and control step.
    fn dims(&self) -> Dims;

    /// Number of entries of a condition vector (2 for both built-in environments).
    fn condition_len(&self) -> usize;

    /// Puts the system at the initial state of `condition`.
    fn reset(&mut self, condition: &[f64]) -> Result<(), SimError>;

    /// Applies action `u` (length dU) for one control step.
    ///
    /// A wrong-length or non-finite action is an error; actuator limits (torque clipping) are
    /// the physics of the system and are applied inside.
    fn step(&mut self, u: &[f64]) -> Result<(), SimError>;

    /// Writes the current state x (length dX) into `x`.
    fn observe(&self, x: &mut [f64]) -> Result<(), SimError>;

    /// Whether a (final) state x counts as success for the task.
    fn is_success(&self, x: &[f64]) -> bool;

    /// A scalar measure of how far the state x is from the goal, in the units the paper reports
    /// (|θ| wrapped for the pendulum, end-effector distance in metres for the arm).
    fn goal_error(&self, x: &[f64]) -> f64;

    /// A public benchmark's own per-episode cost of a trajectory (T × dX states and T × dU
    /// actions, row-major), where this system has one, so that results sit beside that
    /// benchmark's users' numbers: gymnasium's Pendulum-v1 cost for the pendulum; `None` for
    /// the arm.
    fn benchmark_cost(&self, _xs: &[f64], _us: &[f64]) -> Option<f64> {
        None
    }
}

/// Checks an action's length and finiteness.
pub fn check_action(u: &[f64], du: usize) -> Result<(), SimError> {
    if u.len() != du {
        return Err(SimError::ActionLength {
            expected: du,
            got: u.len(),
        });
    }
    if let Some((index, &value)) = u.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(SimError::NonFiniteAction { index, value });
    }
    Ok(())
}

/// Checks a condition's length and finiteness.
pub fn check_condition(c: &[f64], expected: usize, what: &'static str) -> Result<(), SimError> {
    if c.len() != expected {
        return Err(SimError::ConditionLength {
            expected,
            got: c.len(),
            what,
        });
    }
    if let Some((index, &value)) = c.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(SimError::NonFiniteCondition { index, value });
    }
    Ok(())
}

/// Checks that a state buffer has dX entries.
pub fn check_state_len(x: &[f64], dx: usize) -> Result<(), SimError> {
    if x.len() != dx {
        return Err(SimError::StateLength {
            expected: dx,
            got: x.len(),
        });
    }
    Ok(())
}

/// Runs the environment from `condition` with the actions `us` (row-major, T × dU) and returns
/// the visited states, row-major (T + 1) × dX, starting with the initial state.
pub fn rollout_open_loop(
    env: &mut dyn Environment,
    condition: &[f64],
    us: &[f64],
) -> Result<Vec<f64>, SimError> {
    let d = env.dims();
    env.reset(condition)?;
    let steps = us.len() / d.du.max(1);
    let mut xs = vec![0.0; (steps + 1) * d.dx];
    env.observe(&mut xs[..d.dx])?;
    for t in 0..steps {
        env.step(&us[t * d.du..(t + 1) * d.du])?;
        env.observe(&mut xs[(t + 1) * d.dx..(t + 2) * d.dx])?;
    }
    Ok(xs)
}
