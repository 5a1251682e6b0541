//! The maths every smtgps process links, free of I/O: the processes' channels are the
//! `smtgps-wire` crate (processes/wire), which lays its payloads out as these types.
//!
//! The folders follow the paper's steps (docs/design.md §2):
//!
//! - [`model`]: the models fitted to samples: linear-Gaussian dynamics with the GMM prior, and
//!   a global model of a task's transitions.
//! - [`local`]: the C-step: local controllers, their rollouts and noise, LQR, iLQR, PI², the
//!   global search, the local loop, the learned-model teacher.
//! - [`policy`]: the S-step: the global policy, its learner, EWC, the Fisher, relabelling.
//! - [`method`]: the outer loops: SMT-GPS's sequence (Algorithm 2) and MDGPS (Algorithm 1).
//! - [`baseline`]: the DDPG baseline.
//! - [`cost`]: the costs of eq. 18 (pendulum) and eq. 19 (peg), with analytic derivatives, and
//!   their per-step quadratic expansion consumed by the LQR.
//! - [`config`]: the experiment configuration files (TOML), validated with errors that name the
//!   key and the file; kept apart from the steps it configures.
//! - [`rng`], [`shape`], [`parallel`], [`linalg`], [`durable`], [`codec`]: the ground floor (seeded
//!   streams, array shapes, the thread pool, small dense kernels, files written whole, the bytes
//!   of state files; and, inside the crate, `multiversion!`, the loops compiled for wider
//!   instruction sets).

pub mod baseline;
pub mod codec;
pub mod config;
pub mod cost;
pub mod durable;
pub mod linalg;
pub mod local;
pub mod method;
pub mod model;
mod multiversion;
pub mod parallel;
pub mod policy;
pub mod rng;
pub mod shape;
