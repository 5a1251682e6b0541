//! The global policy π_θ and its sequential multi-task learner (SMT-GPS, eq. 6; docs/design.md §6).
//!
//! The policy is an MLP μθ(o) ([`mlp`]) on the normalised observation ([`normalize`]), with a
//! fixed diagonal Gaussian covariance ([`GlobalPolicy`]). For task m it is trained on the points
//! (o = x_t, u* = K_t x_t + k_t, P = C_t⁻¹) of the task's successful samples under its local
//! controller p_m ([`TaskData::from_samples`]) by minimising ([`loss`])
//!
//! mean ½ (u* − μθ(o))ᵀ P (u* − μθ(o)) + wd · ½‖θ‖² + Σ_{i<m} (λ_i/2) (θ − θ_i)ᵀ diag(F_i) (θ − θ_i)
//!
//! with Adam ([`adam`]); afterwards the task's anchor θ_m, F_m (the diagonal Fisher,
//! [`fisher`]) and λ_m is kept ([`EwcAnchor`]). [`Mode::Policy1`] is the baseline with every
//! λ_i = 0. The policy's linearisation around samples ([`linearize`]) feeds MDGPS, and the whole
//! learner state round-trips through a versioned binary file ([`mod@file`]).
//!
//! Everything is a flat `Vec<f64>` in the parameter order of [`mlp`].

pub mod adam;
mod backward_sums;
pub mod data;
pub mod error;
pub mod ewc;
pub mod file;
pub mod fisher;
pub mod global;
pub mod gpm;
pub mod learner;
pub mod linearize;
pub mod loss;
pub mod mas;
pub mod mlp;
pub mod normalize;
pub mod relabel;
pub mod si;

pub use crate::model::features::Features;
pub use adam::{Adam, AdamParams};
pub use data::{TaskData, Tube};
pub use error::PolicyError;
pub use ewc::{Consolidation, EwcAnchor, Importance, ewc_penalty, online_anchor};
pub use file::{FORMAT_VERSION, MAGIC};
pub use fisher::fisher_diagonal;
pub use global::GlobalPolicy;
pub use gpm::{LayerBasis, ProjectionMemory};
pub use learner::{Mode, PolicyConfig, PolicyLearner, TaskReport, TrainReport};
pub use linearize::DEFAULT_RIDGE;
pub use loss::{LossTerms, Objective, weight_decay_term};
pub use mas::mas_importance;
pub use mlp::{Activation, MlpLayout, Workspace};
pub use normalize::Normalization;
pub use relabel::{Relabel, RelabelTask, RelabelTime, relabel_round, train_task_relabelled};
pub use si::PathIntegral;
