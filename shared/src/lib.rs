//! The maths every smtgps process links, free of I/O: the processes' channels are the
//! `smtgps-wire` crate (processes/wire), which lays its payloads out as these types.
//!
//! - [`config`]: the experiment configuration files (TOML), validated with errors that name the
//!   key and the file.
//! - [`cost`]: the costs of eq. 18 (pendulum) and eq. 19 (peg), with analytic derivatives, and
//!   their per-step quadratic expansion consumed by the LQR.
//! - [`shape`], [`controller`], [`dynamics`], [`lqr`]: the trajectory-centric core (docs/design.md §4),
//!   laid out as flat row-major `f64` arrays so they can cross process boundaries as slices.
//! - [`trajectory`]: trajectories and rollouts of a controller in an environment.
//! - [`experiment`]: an experiment's environment, cost and initial controller from its config.
//! - [`noise`]: the smoothed exploration noise of a rollout.
//! - [`ilqr`]: the sample → fit → optimise loop for one task condition.
//! - [`local_optimizer`]: the C-step's optimisers (KL-bounded and best-η LQR, PI², PI² then
//!   LQR) behind one trait.
//! - [`rng`]: the seeded random streams every rollout draws from.
//! - [`search`]: the global search over whole trajectories (cross-entropy) before the C-step.
//! - [`model`]: the learned-model teacher: a global model fitted to the task's transitions and
//!   trajectory optimisation on it, in place of the search on the environment.

pub mod algorithm2;
pub mod config;
pub mod controller;
pub mod cost;
pub mod ddpg;
pub mod durable;
pub mod dynamics;
pub mod experiment;
pub mod ilqr;
pub mod local_loop;
pub mod local_optimizer;
pub mod lqr;
pub mod mdgps;
pub mod model;
pub mod noise;
pub mod observe;
pub mod parallel;
pub mod pi2;
pub mod policy;
pub mod rng;
pub mod search;
pub mod sequence;
pub mod shape;
pub mod trajectory;
