//! [`WireError`]: every way a channel can fail to open or a message can be refused.
//!
//! The rejections ([`WireError::is_rejection`]) are what a subscriber returns for a message it
//! will not hand out: another schema version, the wrong kind for the channel, an earlier start of
//! the run, dimensions or a length that do not match what the subscriber expects. The message is
//! released unread, counted (see [`Rejections`](super::Rejections)), and the next message is
//! received normally.

use thiserror::Error;

use smtgps_message::{Channel, MessageError, MessageKind};

/// Errors of the wire layer.
#[derive(Debug, Error, Clone, PartialEq, Eq)]
pub enum WireError {
    /// A payload that does not fit its layout, or a run name that cannot scope a service.
    #[error(transparent)]
    Message(#[from] MessageError),

    /// A slice port was requested on a channel of fixed-size messages, or the other way round.
    #[error("channel `{channel}` carries {carries}; a port for {requested} was requested")]
    PayloadClass {
        /// The channel.
        channel: Channel,
        /// What the channel carries.
        carries: &'static str,
        /// What was requested.
        requested: &'static str,
    },

    /// The service exists but was created by binaries of another wire schema.
    #[error(
        "channel `{channel}` of run `{run}` was created by smtgps wire schema {}; the running \
         binaries speak schema {expected}: stop the other run's processes or use another run name",
        schema_text(.got)
    )]
    ServiceSchema {
        /// The channel.
        channel: Channel,
        /// The run name.
        run: String,
        /// The schema recorded in the existing service (None: not an smtgps service, or unreadable).
        got: Option<u32>,
        /// [`SCHEMA_VERSION`](super::SCHEMA_VERSION) of this binary.
        expected: u32,
    },

    /// The service exists with limits this binary does not accept (an older smtgps build).
    #[error(
        "channel `{channel}` of run `{run}` exists with other limits or types ({detail}): it was \
         created by another smtgps build; stop the other run's processes or use another run name"
    )]
    ServiceSettings {
        /// The channel.
        channel: Channel,
        /// The run name.
        run: String,
        /// iceoryx2's reason.
        detail: String,
    },

    /// A node that only opens services (see
    /// [`WireNodeBuilder::open_only`](super::WireNodeBuilder::open_only)) found a channel's
    /// service absent: the supervisor that creates the run's services is gone or never started.
    #[error(
        "channel `{channel}` of run `{run}` does not exist: this process only joins a run whose \
         services its supervisor created, and that supervisor is gone or was never started \
         (start runs with `smtgps run`)"
    )]
    ServiceMissing {
        /// The channel.
        channel: Channel,
        /// The run name.
        run: String,
    },

    /// A channel's service was left half-created by a process killed while creating it (for
    /// example by `kill -9` during start-up). iceoryx2 0.10 can neither open, create nor remove
    /// such a service (its dead-node clean-up does not see it), so every later start of the run
    /// name would hang in `open_or_create` and then fail; this names it instead.
    #[error(
        "channel `{channel}` of run `{run}` ({pattern} service) was left half-created by a \
         process killed while creating it (e.g. `kill -9` during start-up); iceoryx2 cannot open, \
         create or remove it: use another run name (`smtgps run --run NAME`), or, once no process \
         of run `{run}` is running, delete the file in {dir} that names \
         service_name = \"smtgps/{run}/{channel}\""
    )]
    ServiceHalfCreated {
        /// The channel.
        channel: Channel,
        /// The run name.
        run: String,
        /// The iceoryx2 messaging pattern of the stuck service ("publish-subscribe" or "event").
        pattern: &'static str,
        /// iceoryx2's directory of static service configs, where the stuck one lies.
        dir: String,
    },

    /// A message of another schema version (rejected and counted).
    #[error(
        "channel `{channel}`: a message of wire schema {got}, this binary speaks schema \
         {expected}: a process built from another smtgps version publishes on this run; stop it \
         or use another run name"
    )]
    SchemaVersion {
        /// The channel.
        channel: Channel,
        /// The message's schema version.
        got: u32,
        /// [`SCHEMA_VERSION`](super::SCHEMA_VERSION).
        expected: u32,
    },

    /// A message whose kind is not the channel's (rejected and counted).
    #[error("channel `{channel}`: a message of kind {got}, the channel carries {expected:?} only")]
    Kind {
        /// The channel.
        channel: Channel,
        /// The message's kind field.
        got: u32,
        /// The channel's kind.
        expected: MessageKind,
    },

    /// A message from another start of the run (rejected and counted).
    #[error(
        "channel `{channel}`: a message of run epoch {got}, this process belongs to epoch \
         {expected}: a process of an earlier start of this run is still publishing; stop it or \
         use another run name"
    )]
    RunEpoch {
        /// The channel.
        channel: Channel,
        /// The message's epoch.
        got: u64,
        /// The expected epoch.
        expected: u64,
    },

    /// A message whose (T, dX, dU) is not the run's (rejected and counted).
    #[error(
        "channel `{channel}`: a message of (T, dX, dU) = {got:?}, this process expects {expected:?}"
    )]
    Dimensions {
        /// The channel.
        channel: Channel,
        /// The header's (T, dX, dU).
        got: (u32, u32, u32),
        /// The expected (T, dX, dU).
        expected: (usize, usize, usize),
    },

    /// A message whose payload length disagrees with its header or with the expected layout
    /// (rejected and counted).
    #[error(
        "channel `{channel}`: payload of {payload} f64, header says {header}, the layout needs {}",
        expected_text(.expected)
    )]
    Length {
        /// The channel.
        channel: Channel,
        /// The header's `len`.
        header: u64,
        /// The payload's actual length.
        payload: usize,
        /// The length the layout requires (None: dimensions too large to compute one).
        expected: Option<usize>,
    },

    /// An iceoryx2 call failed.
    #[error("iceoryx2 {op}{}: {detail}", channel_text(.channel))]
    Iceoryx {
        /// The channel, where one is concerned.
        channel: Option<Channel>,
        /// What was being done.
        op: &'static str,
        /// iceoryx2's error.
        detail: String,
    },

    /// The iceoryx2 domain (`SMTGPS_DOMAIN`) cannot be used; the text says why and the fix.
    #[error("{0}")]
    Config(String),
}

impl WireError {
    /// True for the errors a subscriber returns for a refused message (it was counted, and the
    /// subscriber goes on with the next one).
    pub fn is_rejection(&self) -> bool {
        matches!(
            self,
            WireError::SchemaVersion { .. }
                | WireError::Kind { .. }
                | WireError::RunEpoch { .. }
                | WireError::Dimensions { .. }
                | WireError::Length { .. }
        )
    }

    pub(crate) fn iceoryx(
        channel: Option<Channel>,
        op: &'static str,
        e: impl core::fmt::Debug,
    ) -> Self {
        WireError::Iceoryx {
            channel,
            op,
            detail: format!("{e:?}"),
        }
    }
}

fn schema_text(got: &Option<u32>) -> String {
    match got {
        Some(v) => v.to_string(),
        None => "unknown (no smtgps.schema attribute)".to_string(),
    }
}

fn expected_text(expected: &Option<usize>) -> String {
    match expected {
        Some(v) => format!("{v}"),
        None => "more than can be addressed".to_string(),
    }
}

fn channel_text(channel: &Option<Channel>) -> String {
    match channel {
        Some(c) => format!(" on `{c}`"),
        None => String::new(),
    }
}
