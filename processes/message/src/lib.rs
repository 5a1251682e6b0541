//! What a run's channels carry, free of any transport (docs/design.md §2): the wire crate
//! (`smtgps-wire`) moves these through iceoryx2 and re-exports them.
//!
//! - [`channel`]: [`Channel`] and each channel's [`Limits`]; [`run_name`]: the [`RunName`] that
//!   scopes a run's services (`smtgps/<run>/<channel>`).
//! - [`header`]: [`SCHEMA_VERSION`], [`MessageKind`], and the [`Header`] of `[f64]` payloads.
//! - [`message`]: the fixed-size messages ([`TaskAssignment`], [`RolloutRequest`], [`Control`],
//!   [`Heartbeat`]).
//! - [`layout`]: payload lengths from (T, dX, dU) and zero-copy split views, matching the field
//!   order of the trajectory, the controller and the dynamics; [`policy`]: the policy's.
//! - [`error`]: the messages' own errors, [`MessageError`].

pub mod channel;
pub mod error;
pub mod header;
pub mod layout;
pub mod message;
pub mod policy;
pub mod run_name;
mod wire_enum;

pub use channel::{
    Channel, FIXED_PROCESSES, Limits, MAX_NODES, MAX_SAMPLERS, MAX_TAPS, PayloadClass, SPARE_PORTS,
};
pub use error::MessageError;
pub use header::{
    FLAG_EVALUATION, FLAG_GLOBAL_POLICY, FLAG_NOISELESS, Header, MessageKind, SCHEMA_VERSION,
    Status, new_run_epoch, unix_ns,
};
pub use layout::{
    ControllerSlices, CopyIn, DynamicsSlices, DynamicsSlicesMut, Layout, TrajectorySlices,
    controller_len, dynamics_len, split_controller, split_controller_mut, split_dynamics,
    split_dynamics_mut, split_trajectory, split_trajectory_mut, trajectory_len,
};
pub use message::{
    ANY_SAMPLER, Control, ControlCommand, ControllerKind, FixedMessage, Heartbeat, Phase,
    ProcessState, Role, RolloutRequest, Stamp, TaskAssignment,
};
pub use run_name::RunName;
