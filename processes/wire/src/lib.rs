//! The services of a run over iceoryx2 shared memory: names, payload types, headers, limits, and
//! how every process creates or opens them (docs/design.md §2).
//!
//! - [`channel`] — [`Channel`] (`task`, `rollout-request`, `control`, `trajectory`, `dynamics`,
//!   `controller`, `policy`, `fisher`, `policy-linearisation`, `heartbeat`), service names
//!   `smtgps/<run>/<channel>` ([`RunName`]), and each channel's [`Limits`].
//! - [`header`] — [`SCHEMA_VERSION`], [`MessageKind`], and the [`Header`] of `[f64]` payloads.
//! - [`message`] — the fixed-size messages ([`TaskAssignment`], [`RolloutRequest`], [`Control`],
//!   [`Heartbeat`]).
//! - [`layout`] — payload lengths from (T, dX, dU) and zero-copy split views, matching the field
//!   order of [`Trajectory`](smtgps_shared::local::trajectory::Trajectory),
//!   [`LinearGaussianController`](smtgps_shared::local::controller::LinearGaussianController) and
//!   [`LinearGaussianDynamics`](smtgps_shared::model::dynamics::LinearGaussianDynamics).
//! - [`node`] — [`WireNode`] / [`WireNodeBuilder`] (signal handling disabled: see its docs for
//!   Ctrl-C), [`cleanup_dead_nodes`], [`waitset`].
//! - [`publish`] — [`SlicePublisher`] (loan in place, or one memcpy per field), [`Publisher`].
//! - [`subscribe`] — [`SliceSubscriber`] (read in place, checked, counted rejections, blocking
//!   `wait`), [`Subscriber`].
//! - [`service`] — the one place the services are opened (`open_or_create`, explicit limits, the
//!   schema attribute).
//! - [`domain`] — the iceoryx2 domain of a process (`SMTGPS_DOMAIN`): which shared memory it
//!   sees, and the one iceoryx2 config every node uses.
//! - [`error`] — [`WireError`].
//!
//! ```no_run
//! use std::time::Duration;
//! use smtgps_shared::shape::Shape;
//! use smtgps_wire::{Channel, Expect, Header, Role, WireNode, trajectory_len};
//!
//! # fn main() -> Result<(), smtgps_wire::WireError> {
//! let shape = Shape::new(100, 2, 1);
//! let epoch = 42;
//! // sampler 3
//! let node = WireNode::new("default", Role::Sampler)?;
//! let out = node.slice_publisher(Channel::Trajectory, epoch, trajectory_len(shape))?;
//! let header = Header::new(shape).with_task(0).with_iteration(1).with_sample(4).with_producer(3);
//! let mut loan = out.loan(header, trajectory_len(shape))?;
//! let tr = loan.trajectory_mut()?; // roll out straight into tr.xs, tr.us, tr.costs
//! # let _ = tr;
//! loan.send()?;
//!
//! // dynamics fitter
//! let node = WireNode::new("default", Role::DynamicsFitter)?;
//! let inbox = node.slice_subscriber(Channel::Trajectory, Expect::shape(shape).with_run_epoch(epoch))?;
//! if inbox.wait(Duration::from_millis(100))? {
//!     while let Some(msg) = inbox.receive().transpose() {
//!         match msg {
//!             Ok(m) => { let tr = m.trajectory()?; let _cost = tr.total_cost(); }
//!             Err(e) if e.is_rejection() => eprintln!("{e}"), // counted in inbox.rejections()
//!             Err(e) => return Err(e),
//!         }
//!     }
//! }
//! # Ok(())
//! # }
//! ```

pub mod domain;
pub mod error;
pub mod node;
pub mod publish;
pub mod service;
pub mod subscribe;

/// The messages, their modules and their items, under the paths the wire layer has always
/// given them (`smtgps_wire::Header`, `smtgps_wire::layout::…`).
pub use smtgps_message::*;

pub use error::WireError;
pub use node::{
    CleanupReport, NodeLiveness, WireNode, WireNodeBuilder, cleanup_dead_nodes, node_liveness,
    waitset,
};
pub use publish::{Loan, Publisher, SlicePublisher};
pub use subscribe::{
    AnyChannel, Expect, Received, Rejections, SliceChannel, SliceSubscriber, Subscriber,
    TypedChannel, slice, validate,
};
