//! The schema version, the message kinds, and the [`Header`] in front of every `[f64]` payload.

use iceoryx2::prelude::ZeroCopySend;

use smtgps_shared::shape::Shape;

use crate::wire_enum::wire_enum;

/// The wire schema of this build. Bump it with any change to a header, a message struct, a
/// payload layout or a channel's limits: processes of different schemas then refuse each other's
/// services and messages with an error that says so, instead of misreading them.
pub const SCHEMA_VERSION: u32 = 4;

/// A fresh run epoch for a (re)start of a run: the wall clock in nanoseconds mixed with the
/// process id, so two starts never share one. The supervisor picks it and hands it to the
/// processes it spawns; a sampler that attaches later can learn it from the `task` channel.
pub fn new_run_epoch() -> u64 {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0);
    (nanos ^ (u64::from(std::process::id()) << 40)) | 1
}

wire_enum! {
    /// Which message a header or a fixed-size message carries; each channel carries one kind.
    pub enum MessageKind {
        /// [`TaskAssignment`](super::TaskAssignment).
        Task = 1,
        /// [`RolloutRequest`](super::RolloutRequest).
        RolloutRequest = 2,
        /// [`Control`](super::Control).
        Control = 3,
        /// [`Heartbeat`](super::Heartbeat).
        Heartbeat = 4,
        /// Trajectory layout: xs, us, costs.
        Trajectory = 16,
        /// Dynamics layout: fm, fv, dynsig, x0mu, x0sigma.
        Dynamics = 17,
        /// Controller layout: K, k, covar, chol, inv.
        Controller = 18,
        /// Policy weights θ.
        Policy = 19,
        /// Diagonal Fisher information, θ's length.
        Fisher = 20,
        /// The global policy's linearisation, controller layout.
        PolicyLinearisation = 21,
    }
    /// The kind of a raw header field, if it is one.
    fn from_u32;
}

impl MessageKind {
    /// The raw value.
    pub fn as_u32(self) -> u32 {
        self as u32
    }
}

wire_enum! {
    /// Outcome recorded in [`Header::status`].
    pub enum Status {
        /// The payload is a valid result.
        Ok = 0,
        /// The rollout failed (environment error, non-finite state); the payload is what was
        /// recorded up to the failure (zeros after it). The identity fields say which rollout.
        RolloutFailed = 1,
        /// The producer could not compute a result (e.g. the LQR or the fit failed); the payload is
        /// not to be used.
        Failed = 2,
    }
    /// The status of a raw header field, if it is one.
    fn from_u32;
}

/// [`Header::flags`]: the trajectory was produced by the global policy, not the local controller.
pub const FLAG_GLOBAL_POLICY: u32 = 1 << 0;
/// [`Header::flags`]: the rollout ran without exploration noise (the mean action).
pub const FLAG_NOISELESS: u32 = 1 << 1;
/// [`Header::flags`]: an evaluation rollout (not a training sample).
pub const FLAG_EVALUATION: u32 = 1 << 2;

/// The user header of every `[f64]` payload (72 bytes, `#[repr(C)]`).
///
/// `schema_version`, `kind`, `run_epoch`, `len` and `sent_unix_ns` are stamped by the publisher
/// ([`SlicePublisher`](super::SlicePublisher)); the others are the caller's. A subscriber checks
/// the stamped fields and (T, dX, dU) before it hands the payload out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("smtgps::wire::Header")]
pub struct Header {
    /// [`SCHEMA_VERSION`] of the producer.
    pub schema_version: u32,
    /// [`MessageKind`] as u32.
    pub kind: u32,
    /// Distinguishes one start of a run from another (chosen by the supervisor).
    pub run_epoch: u64,
    /// Task index m.
    pub task: u32,
    /// Iteration of the task's local optimisation.
    pub iteration: u32,
    /// Sample index within the iteration (rollouts are seeded from run seed, task, iteration,
    /// sample).
    pub sample: u32,
    /// Horizon T.
    pub t: u32,
    /// State dimension dX.
    pub dx: u32,
    /// Action dimension dU.
    pub du: u32,
    /// [`Status`] as u32.
    pub status: u32,
    /// `FLAG_*` bits.
    pub flags: u32,
    /// Which instance produced it (sampler index; 0 for single processes).
    pub producer: u32,
    /// The initial condition a rollout started from (equals `task` for training rollouts; an
    /// index into the test conditions for [`FLAG_EVALUATION`] rollouts).
    pub condition: u32,
    /// Payload length in f64.
    pub len: u64,
    /// When it was sent: the publisher's wall clock, ns since the Unix epoch (0: not stamped).
    /// A tap records it as the message's MCAP publish time; across hosts it is the sending
    /// host's clock.
    pub sent_unix_ns: u64,
}

/// The wall clock now, ns since the Unix epoch (0 if the clock is before it).
pub fn unix_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

impl Header {
    /// A header for a payload of `shape`, identity fields zero, status OK. Dimensions above
    /// `u32::MAX` are saturated (and then refused when the message is loaned).
    pub fn new(shape: Shape) -> Self {
        let sat = |v: usize| u32::try_from(v).unwrap_or(u32::MAX);
        Header {
            t: sat(shape.t),
            dx: sat(shape.dx),
            du: sat(shape.du),
            ..Header::default()
        }
    }

    /// Sets the task index.
    pub fn with_task(mut self, task: u32) -> Self {
        self.task = task;
        self
    }

    /// Sets the iteration.
    pub fn with_iteration(mut self, iteration: u32) -> Self {
        self.iteration = iteration;
        self
    }

    /// Sets the sample index.
    pub fn with_sample(mut self, sample: u32) -> Self {
        self.sample = sample;
        self
    }

    /// Sets the initial condition index.
    pub fn with_condition(mut self, condition: u32) -> Self {
        self.condition = condition;
        self
    }

    /// Sets the status.
    pub fn with_status(mut self, status: Status) -> Self {
        self.status = status as u32;
        self
    }

    /// Sets the flags.
    pub fn with_flags(mut self, flags: u32) -> Self {
        self.flags = flags;
        self
    }

    /// Sets the producer instance.
    pub fn with_producer(mut self, producer: u32) -> Self {
        self.producer = producer;
        self
    }

    /// Replaces (T, dX, dU) with those of `shape` (saturated like [`Header::new`]).
    pub fn with_shape(self, shape: Shape) -> Self {
        let dims = Header::new(shape);
        Header {
            t: dims.t,
            dx: dims.dx,
            du: dims.du,
            ..self
        }
    }

    /// (T, dX, dU) as a [`Shape`].
    pub fn shape(&self) -> Shape {
        Shape::new(self.t as usize, self.dx as usize, self.du as usize)
    }

    /// The kind, if the field holds one.
    pub fn message_kind(&self) -> Option<MessageKind> {
        MessageKind::from_u32(self.kind)
    }

    /// The status, if the field holds one.
    pub fn status(&self) -> Option<Status> {
        Status::from_u32(self.status)
    }

    /// Whether the message reports success (`Status::Ok`).
    pub fn is_ok(&self) -> bool {
        self.status() == Some(Status::Ok)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_is_72_bytes_with_fixed_offsets() {
        assert_eq!(core::mem::size_of::<Header>(), 72);
        assert_eq!(core::mem::align_of::<Header>(), 8);
        assert_eq!(core::mem::offset_of!(Header, run_epoch), 8);
        assert_eq!(core::mem::offset_of!(Header, len), 56);
        assert_eq!(core::mem::offset_of!(Header, sent_unix_ns), 64);
    }

    #[test]
    fn kinds_round_trip() {
        for k in [
            MessageKind::Task,
            MessageKind::RolloutRequest,
            MessageKind::Control,
            MessageKind::Heartbeat,
            MessageKind::Trajectory,
            MessageKind::Dynamics,
            MessageKind::Controller,
            MessageKind::Policy,
            MessageKind::Fisher,
            MessageKind::PolicyLinearisation,
        ] {
            assert_eq!(MessageKind::from_u32(k.as_u32()), Some(k));
        }
        assert_eq!(MessageKind::from_u32(0), None);
    }
}
