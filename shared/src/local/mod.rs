//! The C-step's side of the method: local time-varying linear-Gaussian controllers p(u|x) =
//! N(K_t x + k_t, Σ_t), their rollouts, and their optimisation on the fitted models (lines 3–8
//! of Algorithm 2; docs/design.md §4).
//!
//! - [`controller`], [`trajectory`], [`noise`], [`rollout`]: the controller, a rollout of it in
//!   an environment, and the seeded exploration noise of each rollout.
//! - [`lqr`]: the backward and forward passes, the KL to a reference and the dual on η.
//! - [`optimizer`]: the C-step's optimisers (KL-bounded and best-η LQR, PI², PI² then LQR)
//!   behind one trait; [`pi2`]: path-integral policy improvement.
//! - [`task_loop`]: the loop's rules as an I/O-free state machine; [`ilqr`]: the
//!   single-process loop that drives it (sample, fit, C-step) on one condition.
//! - [`config`]: `[ilqr]`; [`error`]: what can go wrong in the loop.
//! - [`search`]: the global search over whole trajectories before the C-step;
//!   [`teacher`]: the learned-model teacher, trajectory optimisation on a fitted global model.

pub mod config;
pub mod controller;
pub mod error;
pub mod ilqr;
pub mod lqr;
pub mod noise;
pub mod optimizer;
pub mod pi2;
pub mod rollout;
pub mod search;
pub mod task_loop;
pub mod teacher;
pub mod trajectory;
