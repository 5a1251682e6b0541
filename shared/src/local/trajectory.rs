//! Trajectories and rollouts of a linear-Gaussian controller in an environment.
//!
//! A trajectory has T states x_0 … x_{T−1} and T actions u_0 … u_{T−1} (the paper's
//! τ = {x_1, u_1, …, x_T, u_T}); the environment is stepped T − 1 times, so the last action is
//! recorded but has no successor state (the reference code's convention, which is why dynamics
//! index T − 1 is unused). The recorded action is the *commanded* one, before the actuator's
//! clipping: the dynamics fit then learns the reduced gain where the torque saturates.

use thiserror::Error;

use crate::cost::Cost;
use crate::local::controller::LinearGaussianController;
use crate::shape::Shape;
use smtgps_sim::env::{Environment, SimError};

/// Errors of a rollout.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum RolloutError {
    /// The environment refused a step or a reset.
    #[error("rollout step {t}: {source}")]
    Sim {
        /// Time step.
        t: usize,
        /// The environment's error.
        source: SimError,
    },
    /// Controller, cost and environment disagree on T, dX or dU.
    #[error("shape mismatch: {what} has {got:?}, the environment has {expected:?}")]
    Shape {
        /// Which part.
        what: &'static str,
        /// Its shape (T, dX, dU).
        got: (usize, usize, usize),
        /// The environment's (T, dX, dU).
        expected: (usize, usize, usize),
    },
    /// The noise slice is not T × dU.
    #[error("noise has {got} entries, expected T·dU = {expected}")]
    NoiseLength {
        /// Expected T·dU.
        expected: usize,
        /// Given.
        got: usize,
    },
}

/// One sampled trajectory.
///
/// Layout (row-major): `xs` (T, dX), `us` (T, dU), `costs` (T): ℓ(x_t, u_t) per step.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    /// T, dX, dU.
    pub shape: Shape,
    /// States.
    pub xs: Vec<f64>,
    /// Commanded actions.
    pub us: Vec<f64>,
    /// Per-step costs.
    pub costs: Vec<f64>,
}

impl Trajectory {
    /// Σ_t ℓ(x_t, u_t).
    pub fn total_cost(&self) -> f64 {
        self.costs.iter().sum()
    }

    /// The final state x_{T−1}.
    pub fn final_state(&self) -> &[f64] {
        let dx = self.shape.dx;
        &self.xs[(self.shape.t - 1) * dx..self.shape.t * dx]
    }

    /// State x_t.
    pub fn x(&self, t: usize) -> &[f64] {
        &self.xs[t * self.shape.dx..(t + 1) * self.shape.dx]
    }

    /// Action u_t.
    pub fn u(&self, t: usize) -> &[f64] {
        &self.us[t * self.shape.du..(t + 1) * self.shape.du]
    }
}

/// Anything that chooses actions: a local linear-Gaussian controller or the global policy.
pub trait Actor {
    /// (T, dX, dU) it acts for; T is `None` for a time-invariant actor (the global policy).
    fn dims(&self) -> (Option<usize>, usize, usize);

    /// Writes the action at step t for state x into `u`, with standard-normal noise `xi` (dU)
    /// scaled by the actor's covariance, or the mean action where `xi` is None.
    fn act(&mut self, t: usize, x: &[f64], xi: Option<&[f64]>, u: &mut [f64]);
}

impl Actor for LinearGaussianController {
    fn dims(&self) -> (Option<usize>, usize, usize) {
        (Some(self.shape.t), self.shape.dx, self.shape.du)
    }

    fn act(&mut self, t: usize, x: &[f64], xi: Option<&[f64]>, u: &mut [f64]) {
        self.action(t, x, xi, u);
    }
}

/// Runs a linear-Gaussian `controller` in `env` from `condition`:
/// u_t = K_t x_t + k_t + chol(C_t)ᵀ ξ_t with ξ the rows of `noise` (T × dU), or the mean action
/// where `noise` is None.
pub fn rollout(
    env: &mut dyn Environment,
    condition: &[f64],
    controller: &LinearGaussianController,
    noise: Option<&[f64]>,
    cost: &dyn Cost,
) -> Result<Trajectory, RolloutError> {
    let mut c = ControllerActor(controller);
    rollout_actor(env, condition, &mut c, noise, cost)
}

/// Borrows a controller as an [`Actor`] without cloning it.
struct ControllerActor<'a>(&'a LinearGaussianController);

impl Actor for ControllerActor<'_> {
    fn dims(&self) -> (Option<usize>, usize, usize) {
        self.0.dims()
    }

    fn act(&mut self, t: usize, x: &[f64], xi: Option<&[f64]>, u: &mut [f64]) {
        self.0.action(t, x, xi, u);
    }
}

/// Runs any [`Actor`] in `env` from `condition` with noise rows `noise` (T × dU) or its mean.
pub fn rollout_actor(
    env: &mut dyn Environment,
    condition: &[f64],
    actor: &mut dyn Actor,
    noise: Option<&[f64]>,
    cost: &dyn Cost,
) -> Result<Trajectory, RolloutError> {
    let d = env.dims();
    let shape = Shape::new(d.horizon, d.dx, d.du);
    let mut traj = Trajectory {
        shape,
        xs: vec![0.0; shape.t * shape.dx],
        us: vec![0.0; shape.t * shape.du],
        costs: vec![0.0; shape.t],
    };
    rollout_into(
        env,
        condition,
        actor,
        noise,
        cost,
        TrajectoryBuffers {
            shape,
            xs: &mut traj.xs,
            us: &mut traj.us,
            costs: &mut traj.costs,
        },
    )?;
    Ok(traj)
}

/// Where a rollout writes: states (T × dX), commanded actions (T × dU) and per-step costs (T),
/// for example the slices of a loaned shared-memory sample (the wire's trajectory payload is
/// split into exactly this view).
#[derive(Debug, PartialEq)]
pub struct TrajectoryBuffers<'a> {
    /// T, dX, dU.
    pub shape: Shape,
    /// States, (T, dX).
    pub xs: &'a mut [f64],
    /// Commanded actions, (T, dU).
    pub us: &'a mut [f64],
    /// Per-step costs, (T).
    pub costs: &'a mut [f64],
}

/// Runs any [`Actor`] in `env` from `condition`, writing the trajectory into `out` in place
/// (each step straight into the caller's buffers: no owned trajectory, no copy).
pub fn rollout_into(
    env: &mut dyn Environment,
    condition: &[f64],
    actor: &mut dyn Actor,
    noise: Option<&[f64]>,
    cost: &dyn Cost,
    out: TrajectoryBuffers<'_>,
) -> Result<(), RolloutError> {
    let d = env.dims();
    let shape = Shape::new(d.horizon, d.dx, d.du);
    let expected = (shape.t, shape.dx, shape.du);
    let (at, adx, adu) = actor.dims();
    if at.is_some_and(|t| t != shape.t) || (adx, adu) != (shape.dx, shape.du) {
        return Err(RolloutError::Shape {
            what: "controller",
            got: (at.unwrap_or(shape.t), adx, adu),
            expected,
        });
    }
    if out.shape != shape {
        return Err(RolloutError::Shape {
            what: "trajectory buffers",
            got: (out.shape.t, out.shape.dx, out.shape.du),
            expected,
        });
    }
    let (cdx, cdu) = cost.dims();
    if (cdx, cdu) != (shape.dx, shape.du) {
        return Err(RolloutError::Shape {
            what: "cost",
            got: (shape.t, cdx, cdu),
            expected,
        });
    }
    if let Some(n) = noise
        && n.len() != shape.t * shape.du
    {
        return Err(RolloutError::NoiseLength {
            expected: shape.t * shape.du,
            got: n.len(),
        });
    }
    let (t_len, dx, du) = (shape.t, shape.dx, shape.du);
    if out.xs.len() != t_len * dx || out.us.len() != t_len * du || out.costs.len() != t_len {
        return Err(RolloutError::Shape {
            what: "trajectory buffers",
            got: (
                out.costs.len(),
                out.xs.len() / t_len.max(1),
                out.us.len() / t_len.max(1),
            ),
            expected,
        });
    }
    env.reset(condition)
        .map_err(|source| RolloutError::Sim { t: 0, source })?;
    for t in 0..t_len {
        let (x, u) = (
            &mut out.xs[t * dx..(t + 1) * dx],
            &mut out.us[t * du..(t + 1) * du],
        );
        env.observe(x)
            .map_err(|source| RolloutError::Sim { t, source })?;
        actor.act(t, x, noise.map(|n| &n[t * du..(t + 1) * du]), u);
        out.costs[t] = cost.value(x, u, t_len - 1 - t);
        if t + 1 < t_len {
            env.step(u)
                .map_err(|source| RolloutError::Sim { t, source })?;
        }
    }
    Ok(())
}
