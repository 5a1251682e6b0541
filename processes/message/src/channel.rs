//! The channels of a run, their service names, and their limits: the one table every process
//! creates or opens its services from.
//!
//! | channel | payload | producers | consumers |
//! |---|---|---|---|
//! | `task` | [`TaskAssignment`](super::TaskAssignment) | supervisor | everyone |
//! | `rollout-request` | [`RolloutRequest`](super::RolloutRequest) | supervisor | samplers |
//! | `control` | [`Control`](super::Control) | supervisor | everyone |
//! | `trajectory` | `[f64]`, [trajectory layout](super::layout) | samplers | supervisor, dynamics-fitter, ewc-learner |
//! | `dynamics` | `[f64]`, dynamics layout | dynamics-fitter | ilqr |
//! | `controller` | `[f64]`, controller layout | ilqr | samplers, ewc-learner |
//! | `policy` | `[f64]`, θ | ewc-learner | samplers, supervisor |
//! | `fisher` | `[f64]`, diag F (θ's length) | ewc-learner | supervisor |
//! | `policy-linearisation` | `[f64]`, controller layout | ewc-learner | ilqr (MDGPS) |
//! | `heartbeat` | [`Heartbeat`](super::Heartbeat) | everyone | supervisor |
//!
//! Taps (recorders) may subscribe to any channel. Limits (see [`Channel::limits`]) leave room for
//! [`MAX_SAMPLERS`] samplers and [`MAX_TAPS`] taps beside the [`FIXED_PROCESSES`], plus
//! [`SPARE_PORTS`] ports held by restarted processes whose dead predecessors have not been
//! cleaned up yet.

use core::fmt;

use super::header::MessageKind;

/// The fixed processes of a run: supervisor, dynamics-fitter, ilqr, ewc-learner.
pub const FIXED_PROCESSES: usize = 4;
/// Samplers every channel has room for.
pub const MAX_SAMPLERS: usize = smtgps_shared::config::MAX_SAMPLERS;
/// Taps (extra subscribers on any channel) every channel has room for.
pub const MAX_TAPS: usize = 4;
/// Ports a restarted process may need while its dead predecessor's are still registered.
pub const SPARE_PORTS: usize = 4;
/// Nodes that may open one service: every process of a run plus the spare.
pub const MAX_NODES: usize = FIXED_PROCESSES + MAX_SAMPLERS + MAX_TAPS + SPARE_PORTS;

/// Subscribers on a channel that samplers read.
const SUBSCRIBERS_WITH_SAMPLERS: usize = FIXED_PROCESSES + MAX_SAMPLERS + MAX_TAPS + SPARE_PORTS;
/// Subscribers on a channel that only fixed processes and taps read.
const SUBSCRIBERS_WITHOUT_SAMPLERS: usize = FIXED_PROCESSES + MAX_TAPS + SPARE_PORTS;
/// Publishers on a channel with one producing process (the spare covers restarts).
const SINGLE_PRODUCER: usize = 1 + SPARE_PORTS;

/// The longest run name.
pub const MAX_RUN_NAME: usize = smtgps_shared::config::MAX_RUN_NAME;

/// One channel of a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Channel {
    /// Which task condition the run works on.
    Task,
    /// A batch (or a share of one) of rollouts for the samplers.
    RolloutRequest,
    /// Phase changes and shutdown.
    Control,
    /// Sampled trajectories.
    Trajectory,
    /// Fitted linear-Gaussian dynamics.
    Dynamics,
    /// Local linear-Gaussian controllers.
    Controller,
    /// Global policy weights θ.
    Policy,
    /// Diagonal Fisher information of the global policy.
    Fisher,
    /// The global policy's time-varying linearisation (MDGPS), controller layout.
    PolicyLinearisation,
    /// Liveness of every process.
    Heartbeat,
}

/// What a channel carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PayloadClass {
    /// A `[f64]` slice with a [`Header`](super::Header).
    Slice,
    /// One fixed-size `#[repr(C)]` message.
    Fixed,
}

/// The limits a channel's services are created and opened with.
///
/// The event service of a channel has `max_notifiers = max_publishers`,
/// `max_listeners = max_subscribers` and the same `max_nodes`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Publishers (and notifiers).
    pub max_publishers: usize,
    /// Subscribers (and listeners).
    pub max_subscribers: usize,
    /// Nodes that may open the service.
    pub max_nodes: usize,
    /// Messages a subscriber's queue holds; beyond it the oldest is dropped (safe overflow).
    pub subscriber_buffer: usize,
    /// Messages a subscriber may hold (received, not yet dropped) at once.
    pub subscriber_borrowed: usize,
    /// Messages a late subscriber receives from each publisher's history.
    pub history: usize,
    /// Messages a publisher may have loaned and not yet sent at once.
    pub publisher_loans: usize,
}

impl Channel {
    /// Every channel, in a fixed order.
    pub const ALL: [Channel; 10] = [
        Channel::Task,
        Channel::RolloutRequest,
        Channel::Control,
        Channel::Trajectory,
        Channel::Dynamics,
        Channel::Controller,
        Channel::Policy,
        Channel::Fisher,
        Channel::PolicyLinearisation,
        Channel::Heartbeat,
    ];

    /// The channel's name, the last component of its service name.
    pub fn name(self) -> &'static str {
        match self {
            Channel::Task => "task",
            Channel::RolloutRequest => "rollout-request",
            Channel::Control => "control",
            Channel::Trajectory => "trajectory",
            Channel::Dynamics => "dynamics",
            Channel::Controller => "controller",
            Channel::Policy => "policy",
            Channel::Fisher => "fisher",
            Channel::PolicyLinearisation => "policy-linearisation",
            Channel::Heartbeat => "heartbeat",
        }
    }

    /// The channel of a name (as [`Channel::name`] spells it).
    pub fn from_name(name: &str) -> Option<Channel> {
        Channel::ALL.into_iter().find(|c| c.name() == name)
    }

    /// The one message kind the channel carries.
    pub fn kind(self) -> MessageKind {
        match self {
            Channel::Task => MessageKind::Task,
            Channel::RolloutRequest => MessageKind::RolloutRequest,
            Channel::Control => MessageKind::Control,
            Channel::Trajectory => MessageKind::Trajectory,
            Channel::Dynamics => MessageKind::Dynamics,
            Channel::Controller => MessageKind::Controller,
            Channel::Policy => MessageKind::Policy,
            Channel::Fisher => MessageKind::Fisher,
            Channel::PolicyLinearisation => MessageKind::PolicyLinearisation,
            Channel::Heartbeat => MessageKind::Heartbeat,
        }
    }

    /// Slice or fixed-size messages.
    pub fn payload(self) -> PayloadClass {
        match self {
            Channel::Task | Channel::RolloutRequest | Channel::Control | Channel::Heartbeat => {
                PayloadClass::Fixed
            }
            _ => PayloadClass::Slice,
        }
    }

    /// The limits of the channel's services (the same in every process).
    pub fn limits(self) -> Limits {
        let base = Limits {
            max_publishers: SINGLE_PRODUCER,
            max_subscribers: SUBSCRIBERS_WITH_SAMPLERS,
            max_nodes: MAX_NODES,
            subscriber_buffer: 4,
            subscriber_borrowed: 2,
            history: 1,
            publisher_loans: 2,
        };
        match self {
            // The latest assignment / phase / controller / policy is state: a late (or
            // restarted) process gets it from the history.
            Channel::Task => base,
            Channel::Control => Limits {
                subscriber_buffer: 8,
                ..base
            },
            Channel::Controller => base,
            // A task's policy is evaluated while the next one trains: a sampler (re)started
            // meanwhile gets both from the history.
            Channel::Policy => Limits { history: 2, ..base },
            // Requests are re-sent when not answered (docs/design.md §9): no history, a deep queue so
            // that a whole batch addressed to one sampler fits.
            Channel::RolloutRequest => Limits {
                subscriber_buffer: 64,
                subscriber_borrowed: 4,
                history: 0,
                ..base
            },
            // One iteration's samples from every sampler must fit until the fitter reads them.
            Channel::Trajectory => Limits {
                max_publishers: MAX_SAMPLERS + SPARE_PORTS,
                max_subscribers: SUBSCRIBERS_WITHOUT_SAMPLERS,
                subscriber_buffer: 32,
                subscriber_borrowed: 4,
                history: 0,
                publisher_loans: 4,
                ..base
            },
            Channel::Dynamics | Channel::Fisher | Channel::PolicyLinearisation => Limits {
                max_subscribers: SUBSCRIBERS_WITHOUT_SAMPLERS,
                subscriber_buffer: 2,
                ..base
            },
            Channel::Heartbeat => Limits {
                max_publishers: MAX_NODES,
                max_subscribers: SUBSCRIBERS_WITHOUT_SAMPLERS,
                subscriber_buffer: 64,
                history: 0,
                ..base
            },
        }
    }
}

impl fmt::Display for Channel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_are_distinct() {
        for c in Channel::ALL {
            assert_eq!(Channel::from_name(c.name()), Some(c));
        }
        let mut names: Vec<_> = Channel::ALL.iter().map(|c| c.name()).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), Channel::ALL.len());
    }

    #[test]
    fn limits_leave_room_for_samplers_and_taps() {
        for c in Channel::ALL {
            let l = c.limits();
            assert!(l.max_nodes >= FIXED_PROCESSES + 8 + 4, "{c}");
            assert!(l.max_subscribers >= FIXED_PROCESSES + MAX_TAPS, "{c}");
            assert!(l.history <= l.subscriber_buffer, "{c}");
        }
        assert!(Channel::Trajectory.limits().max_publishers >= 8);
        for c in [
            Channel::Task,
            Channel::RolloutRequest,
            Channel::Control,
            Channel::Controller,
            Channel::Policy,
        ] {
            assert!(
                c.limits().max_subscribers >= FIXED_PROCESSES + 8 + MAX_TAPS,
                "{c}"
            );
        }
    }
}
