//! Subscribers: messages read in place, checked before they are handed out, and blocking waits
//! on the channel's event service.
//!
//! [`SliceSubscriber::receive`] returns a [`Received`] guard that holds the iceoryx2 sample: its
//! [`payload`](Received::payload) is the `&[f64]` in the shared-memory segment the publisher
//! wrote, and the split views ([`Received::trajectory`] etc.) are sub-slices of it. Nothing is
//! copied until the caller asks for an owned value (`to_owned` / `write_into`). Dropping the
//! guard releases the sample to the publisher.
//!
//! Every message is checked first, in this order: schema version, kind, run epoch, (T, dX, dU),
//! length. A message that fails is released unread, counted in [`Rejections`], and reported as
//! the named [`WireError`] ([`WireError::is_rejection`]); the next call receives the next message.

use core::cell::Cell;
use core::time::Duration;
use std::marker::PhantomData;
use std::time::Instant;

use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::subscriber::Subscriber as IoxSubscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;

use smtgps_shared::shape::Shape;

use super::channel::{Channel, PayloadClass};
use super::error::WireError;
use super::header::{Header, SCHEMA_VERSION};
use super::layout::{self, ControllerSlices, DynamicsSlices, Layout, TrajectorySlices};
use super::message::FixedMessage;
use super::node::WireNode;
use super::service as svc;

/// What a slice subscriber accepts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Expect {
    /// The run's (T, dX, dU); None accepts any dimensions (taps), the length is still checked
    /// against the header's dimensions.
    pub shape: Option<Shape>,
    /// The run epoch; None accepts every epoch.
    pub run_epoch: Option<u64>,
    /// The length of vector payloads (θ, diag F); None accepts any length that matches the
    /// header's.
    pub vector_len: Option<usize>,
}

impl Expect {
    /// Accepts messages of `shape` from any epoch.
    pub fn shape(shape: Shape) -> Self {
        Expect {
            shape: Some(shape),
            ..Expect::default()
        }
    }

    /// Accepts any dimensions and epochs (still checks schema, kind and self-consistency).
    pub fn any() -> Self {
        Expect::default()
    }

    /// Also requires `run_epoch`.
    pub fn with_run_epoch(mut self, run_epoch: u64) -> Self {
        self.run_epoch = Some(run_epoch);
        self
    }

    /// Also requires vector payloads of `len` f64.
    pub fn with_vector_len(mut self, len: usize) -> Self {
        self.vector_len = Some(len);
        self
    }
}

/// Counts of rejected messages, per reason.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Rejections {
    /// Another schema version.
    pub schema_version: u64,
    /// Another kind than the channel's.
    pub kind: u64,
    /// Another run epoch.
    pub run_epoch: u64,
    /// Other (T, dX, dU).
    pub dimensions: u64,
    /// A length that disagrees with the header or the layout.
    pub length: u64,
}

impl Rejections {
    /// All rejections.
    pub fn total(&self) -> u64 {
        self.schema_version + self.kind + self.run_epoch + self.dimensions + self.length
    }

    fn count(&mut self, e: &WireError) {
        match e {
            WireError::SchemaVersion { .. } => self.schema_version += 1,
            WireError::Kind { .. } => self.kind += 1,
            WireError::RunEpoch { .. } => self.run_epoch += 1,
            WireError::Dimensions { .. } => self.dimensions += 1,
            WireError::Length { .. } => self.length += 1,
            _ => {}
        }
    }
}

/// Checks schema version, kind and epoch of a stamp-like triple.
fn check_stamp(
    channel: Channel,
    schema_version: u32,
    kind: u32,
    run_epoch: u64,
    expected_epoch: Option<u64>,
) -> Result<(), WireError> {
    if schema_version != SCHEMA_VERSION {
        return Err(WireError::SchemaVersion {
            channel,
            got: schema_version,
            expected: SCHEMA_VERSION,
        });
    }
    if kind != channel.kind().as_u32() {
        return Err(WireError::Kind {
            channel,
            got: kind,
            expected: channel.kind(),
        });
    }
    if let Some(expected) = expected_epoch
        && run_epoch != expected
    {
        return Err(WireError::RunEpoch {
            channel,
            got: run_epoch,
            expected,
        });
    }
    Ok(())
}

/// The checks a slice subscriber applies to a message with `header` and a payload of
/// `payload_len` f64 on `channel`.
pub fn validate(
    channel: Channel,
    expect: &Expect,
    header: &Header,
    payload_len: usize,
) -> Result<(), WireError> {
    check_stamp(
        channel,
        header.schema_version,
        header.kind,
        header.run_epoch,
        expect.run_epoch,
    )?;
    let got = (header.t, header.dx, header.du);
    if let Some(s) = expect.shape
        && (got.0 as usize, got.1 as usize, got.2 as usize) != (s.t, s.dx, s.du)
    {
        return Err(WireError::Dimensions {
            channel,
            got,
            expected: (s.t, s.dx, s.du),
        });
    }
    let layout = Layout::of(channel.kind());
    let expected = match layout {
        Some(Layout::Vector) | None => expect.vector_len.or(Some(payload_len)),
        Some(l) => l.checked_len(header.shape()),
    };
    if header.len != payload_len as u64 || expected != Some(payload_len) {
        return Err(WireError::Length {
            channel,
            header: header.len,
            payload: payload_len,
            expected,
        });
    }
    Ok(())
}

fn listener(node: &WireNode, channel: Channel) -> Result<Listener<ipc::Service>, WireError> {
    svc::event_service(node, channel)?
        .listener_builder()
        .create()
        .map_err(|e| WireError::iceoryx(Some(channel), "listener create", e))
}

/// Discards the wake-ups already pending on `listener`.
fn drain(listener: &Listener<ipc::Service>, channel: Channel) -> Result<(), WireError> {
    listener
        .try_wait(|_| {})
        .map(|_| ())
        .map_err(|e| WireError::iceoryx(Some(channel), "listener try_wait", e))
}

/// Blocks on `listener` until `has_samples` is true or `timeout` passes; never spins.
fn wait_on(
    listener: &Listener<ipc::Service>,
    channel: Channel,
    timeout: Duration,
    has_samples: impl Fn() -> Result<bool, WireError>,
) -> Result<bool, WireError> {
    // Wake-ups of messages already received would end the wait at once: drop them. A message
    // is delivered before its wake-up is sent, so none is lost: if its wake-up was drained, the
    // message is seen by `has_samples` below.
    drain(listener, channel)?;
    if has_samples()? {
        return Ok(true);
    }
    let deadline = Instant::now() + timeout;
    loop {
        let remaining = deadline.saturating_duration_since(Instant::now());
        if remaining.is_zero() {
            return Ok(false);
        }
        match listener.timed_wait(|_| {}, remaining) {
            Ok(_) => {}
            // A signal (e.g. Ctrl-C under a ctrlc handler): return so the caller's loop can
            // check its shutdown flag.
            Err(ListenerWaitError::InterruptSignal) => return has_samples(),
            Err(e) => return Err(WireError::iceoryx(Some(channel), "listener timed_wait", e)),
        }
        if has_samples()? {
            return Ok(true);
        }
    }
}

/// A slice channel known at compile time: its subscribers hand out [`Received`] messages with
/// only that channel's accessor, so reading a trajectory as a controller does not compile.
/// [`AnyChannel`] is the channel chosen at run time (a tap), whose messages carry every
/// accessor, each checked against the channel's layout.
///
/// ```
/// # use smtgps_wire::{Received, WireError, slice};
/// fn cost(m: &Received<slice::Trajectory>) -> Result<f64, WireError> {
///     Ok(m.trajectory()?.total_cost())
/// }
/// ```
/// ```compile_fail
/// # use smtgps_wire::{Received, WireError, slice};
/// fn cost(m: &Received<slice::Trajectory>) -> Result<f64, WireError> {
///     Ok(m.controller()?.gain[0]) // a trajectory has no controller accessor
/// }
/// ```
pub trait SliceChannel: std::fmt::Debug {}

/// A slice channel as a type (the [`slice`] types): its [`Channel`].
pub trait TypedChannel: SliceChannel {
    /// The channel.
    const CHANNEL: Channel;
}

/// A slice channel chosen at run time.
#[derive(Debug, Clone, Copy)]
pub struct AnyChannel;

impl SliceChannel for AnyChannel {}

/// The slice channels as types.
pub mod slice {
    use super::{Channel, SliceChannel, TypedChannel};

    macro_rules! slice_channel {
        ($name:ident, $doc:literal) => {
            #[doc = $doc]
            #[derive(Debug, Clone, Copy)]
            pub struct $name;
            impl SliceChannel for $name {}
            impl TypedChannel for $name {
                const CHANNEL: Channel = Channel::$name;
            }
        };
    }
    slice_channel!(Trajectory, "`trajectory`: rollouts (xs, us, costs).");
    slice_channel!(Controller, "`controller`: linear-Gaussian controllers.");
    slice_channel!(Dynamics, "`dynamics`: fitted linear-Gaussian dynamics.");
    slice_channel!(
        Policy,
        "`policy`: the global policy's parameters (a vector)."
    );
    slice_channel!(
        Fisher,
        "`fisher`: a task's diagonal Fisher information (a vector)."
    );
    slice_channel!(
        PolicyLinearisation,
        "`policy-linearisation`: the policy's linearisation (a linear-Gaussian controller)."
    );
}

/// A subscriber of `[f64]` payloads on one slice channel (`C`: the channel as a type, or
/// [`AnyChannel`]).
#[derive(Debug)]
pub struct SliceSubscriber<C: SliceChannel = AnyChannel> {
    channel: Channel,
    layout: Layout,
    expect: Expect,
    subscriber: IoxSubscriber<ipc::Service, [f64], Header>,
    listener: Listener<ipc::Service>,
    rejections: Cell<Rejections>,
    kind: PhantomData<fn() -> C>,
}

impl<C: SliceChannel> SliceSubscriber<C> {
    pub(crate) fn new(
        node: &WireNode,
        channel: Channel,
        expect: Expect,
    ) -> Result<Self, WireError> {
        let layout = slice_layout(channel, "a slice subscriber")?;
        let service = svc::slice_service(node, channel)?;
        let subscriber = service
            .subscriber_builder()
            .create()
            .map_err(|e| WireError::iceoryx(Some(channel), "subscriber create", e))?;
        let listener = listener(node, channel)?;
        Ok(SliceSubscriber {
            channel,
            layout,
            expect,
            subscriber,
            listener,
            rejections: Cell::new(Rejections::default()),
            kind: PhantomData,
        })
    }

    /// The channel.
    pub fn channel(&self) -> Channel {
        self.channel
    }

    /// What it accepts.
    pub fn expect(&self) -> &Expect {
        &self.expect
    }

    /// Changes what it accepts (e.g. the epoch, once learned from the `task` channel).
    pub fn set_expect(&mut self, expect: Expect) {
        self.expect = expect;
    }

    /// Rejected messages so far, per reason.
    pub fn rejections(&self) -> Rejections {
        self.rejections.get()
    }

    /// Rejected messages so far.
    pub fn rejected(&self) -> u64 {
        self.rejections.get().total()
    }

    /// The next message, read in place; None when there is none. A message that fails the
    /// checks is released, counted, and returned as its error.
    ///
    /// At most `Channel::limits().subscriber_borrowed` guards can be held at once (iceoryx2
    /// then refuses to receive more); copy out (`to_owned` / `write_into`) what must be kept.
    pub fn receive(&self) -> Result<Option<Received<C>>, WireError> {
        let Some(sample) = self
            .subscriber
            .receive()
            .map_err(|e| WireError::iceoryx(Some(self.channel), "receive", e))?
        else {
            return Ok(None);
        };
        if let Err(e) = validate(
            self.channel,
            &self.expect,
            sample.user_header(),
            sample.payload().len(),
        ) {
            let mut r = self.rejections.get();
            r.count(&e);
            self.rejections.set(r);
            return Err(e);
        }
        Ok(Some(Received {
            channel: self.channel,
            layout: self.layout,
            sample,
            kind: PhantomData,
        }))
    }

    /// True if a message is waiting (checks nothing).
    pub fn has_samples(&self) -> Result<bool, WireError> {
        self.subscriber
            .has_samples()
            .map_err(|e| WireError::iceoryx(Some(self.channel), "has_samples", e))
    }

    /// Blocks until a message is waiting (true) or `timeout` passes (false); it sleeps on the
    /// channel's event service, it does not poll. A signal ends the wait early.
    pub fn wait(&self, timeout: Duration) -> Result<bool, WireError> {
        wait_on(&self.listener, self.channel, timeout, || self.has_samples())
    }

    /// [`wait`](Self::wait), then [`receive`](Self::receive).
    pub fn receive_timeout(&self, timeout: Duration) -> Result<Option<Received<C>>, WireError> {
        if self.wait(timeout)? {
            self.receive()
        } else {
            Ok(None)
        }
    }

    /// Discards pending wake-ups: call it after a [`WaitSet`] woke on this subscriber, once
    /// its messages are received, so the wait set does not wake again for them.
    pub fn drain_wakeups(&self) -> Result<(), WireError> {
        drain(&self.listener, self.channel)
    }
}

impl<C: SliceChannel> FileDescriptorBased for SliceSubscriber<C> {
    fn file_descriptor(&self) -> &FileDescriptor {
        self.listener.file_descriptor()
    }
}

impl<C: SliceChannel> SynchronousMultiplexing for SliceSubscriber<C> {}

/// A received, checked slice message, read in place in shared memory.
#[derive(Debug)]
pub struct Received<C: SliceChannel = AnyChannel> {
    channel: Channel,
    layout: Layout,
    sample: Sample<ipc::Service, [f64], Header>,
    kind: PhantomData<fn() -> C>,
}

impl<C: SliceChannel> Received<C> {
    /// The channel it came on.
    pub fn channel(&self) -> Channel {
        self.channel
    }

    /// The header.
    pub fn header(&self) -> &Header {
        self.sample.user_header()
    }

    /// (T, dX, dU) of the header.
    pub fn shape(&self) -> Shape {
        self.header().shape()
    }

    /// The payload, in place.
    pub fn payload(&self) -> &[f64] {
        self.sample.payload()
    }

    pub(crate) fn expect_layout(&self, layout: Layout) -> Result<(), WireError> {
        if self.layout == layout {
            Ok(())
        } else {
            Err(WireError::PayloadClass {
                channel: self.channel,
                carries: self.layout.name(),
                requested: layout.name(),
            })
        }
    }
}

impl Received<AnyChannel> {
    /// The payload as a trajectory (xs, us, costs), in place.
    pub fn trajectory(&self) -> Result<TrajectorySlices<'_>, WireError> {
        self.expect_layout(Layout::Trajectory)?;
        Ok(layout::split_trajectory(self.payload(), self.shape())?)
    }

    /// The payload as a controller (K, k, covar, chol, inv), in place.
    pub fn controller(&self) -> Result<ControllerSlices<'_>, WireError> {
        self.expect_layout(Layout::Controller)?;
        Ok(layout::split_controller(self.payload(), self.shape())?)
    }

    /// The payload as dynamics (fm, fv, dynsig, x0mu, x0sigma), in place.
    pub fn dynamics(&self) -> Result<DynamicsSlices<'_>, WireError> {
        self.expect_layout(Layout::Dynamics)?;
        Ok(layout::split_dynamics(self.payload(), self.shape())?)
    }

    /// The payload as a vector (θ, diag F), in place.
    pub fn vector(&self) -> Result<&[f64], WireError> {
        self.expect_layout(Layout::Vector)?;
        Ok(self.payload())
    }
}

/// `$name`, the payload of channel `$c` split into its layout's `$view` in place.
macro_rules! split_accessor {
    ($($c:ident: $name:ident -> $view:ident, $split:ident, $doc:literal;)*) => {$(
        impl Received<slice::$c> {
            #[doc = $doc]
            pub fn $name(&self) -> Result<$view<'_>, WireError> {
                Ok(layout::$split(self.payload(), self.shape())?)
            }
        }
    )*};
}
split_accessor! {
    Trajectory: trajectory -> TrajectorySlices, split_trajectory,
        "The payload as a trajectory (xs, us, costs), in place.";
    Controller: controller -> ControllerSlices, split_controller,
        "The payload as a controller (K, k, covar, chol, inv), in place.";
    PolicyLinearisation: controller -> ControllerSlices, split_controller,
        "The payload as a controller (K, k, covar, chol, inv), in place.";
    Dynamics: dynamics -> DynamicsSlices, split_dynamics,
        "The payload as dynamics (fm, fv, dynsig, x0mu, x0sigma), in place.";
}

macro_rules! vector_accessor {
    ($($c:ident),*) => {$(
        impl Received<slice::$c> {
            /// The payload as a vector (θ, diag F), in place.
            pub fn vector(&self) -> &[f64] {
                self.payload()
            }
        }
    )*};
}
vector_accessor!(Policy, Fisher);

/// A subscriber of fixed-size messages `M` on `M::CHANNEL`.
#[derive(Debug)]
pub struct Subscriber<M: FixedMessage> {
    run_epoch: Option<u64>,
    subscriber: IoxSubscriber<ipc::Service, M, ()>,
    listener: Listener<ipc::Service>,
    rejections: Cell<Rejections>,
}

impl<M: FixedMessage> Subscriber<M> {
    pub(crate) fn new(node: &WireNode, run_epoch: Option<u64>) -> Result<Self, WireError> {
        let channel = M::CHANNEL;
        let service = svc::fixed_service::<M>(node)?;
        let subscriber = service
            .subscriber_builder()
            .create()
            .map_err(|e| WireError::iceoryx(Some(channel), "subscriber create", e))?;
        let listener = listener(node, channel)?;
        Ok(Subscriber {
            run_epoch,
            subscriber,
            listener,
            rejections: Cell::new(Rejections::default()),
        })
    }

    /// The accepted epoch (None: any).
    pub fn run_epoch(&self) -> Option<u64> {
        self.run_epoch
    }

    /// Changes the accepted epoch.
    pub fn set_run_epoch(&mut self, run_epoch: Option<u64>) {
        self.run_epoch = run_epoch;
    }

    /// Rejected messages so far, per reason.
    pub fn rejections(&self) -> Rejections {
        self.rejections.get()
    }

    /// Rejected messages so far.
    pub fn rejected(&self) -> u64 {
        self.rejections.get().total()
    }

    /// The next message (a copy: they are small); None when there is none. A message that
    /// fails the checks is counted and returned as its error.
    pub fn receive(&self) -> Result<Option<M>, WireError> {
        let channel = M::CHANNEL;
        let Some(sample) = self
            .subscriber
            .receive()
            .map_err(|e| WireError::iceoryx(Some(channel), "receive", e))?
        else {
            return Ok(None);
        };
        let msg = *sample.payload();
        let s = msg.stamp();
        if let Err(e) = check_stamp(
            channel,
            s.schema_version,
            s.kind,
            s.run_epoch,
            self.run_epoch,
        ) {
            let mut r = self.rejections.get();
            r.count(&e);
            self.rejections.set(r);
            return Err(e);
        }
        Ok(Some(msg))
    }

    /// True if a message is waiting (checks nothing).
    pub fn has_samples(&self) -> Result<bool, WireError> {
        self.subscriber
            .has_samples()
            .map_err(|e| WireError::iceoryx(Some(M::CHANNEL), "has_samples", e))
    }

    /// Blocks until a message is waiting (true) or `timeout` passes (false), on the channel's
    /// event service. A signal ends the wait early.
    pub fn wait(&self, timeout: Duration) -> Result<bool, WireError> {
        wait_on(&self.listener, M::CHANNEL, timeout, || self.has_samples())
    }

    /// [`wait`](Self::wait), then [`receive`](Self::receive).
    pub fn receive_timeout(&self, timeout: Duration) -> Result<Option<M>, WireError> {
        if self.wait(timeout)? {
            self.receive()
        } else {
            Ok(None)
        }
    }

    /// Discards pending wake-ups (see [`SliceSubscriber::drain_wakeups`]).
    pub fn drain_wakeups(&self) -> Result<(), WireError> {
        drain(&self.listener, M::CHANNEL)
    }
}

impl<M: FixedMessage> FileDescriptorBased for Subscriber<M> {
    fn file_descriptor(&self) -> &FileDescriptor {
        self.listener.file_descriptor()
    }
}

impl<M: FixedMessage> SynchronousMultiplexing for Subscriber<M> {}

/// The layout of a slice channel, or the error for a fixed-size one.
pub(crate) fn slice_layout(channel: Channel, requested: &'static str) -> Result<Layout, WireError> {
    match (channel.payload(), Layout::of(channel.kind())) {
        (PayloadClass::Slice, Some(layout)) => Ok(layout),
        _ => Err(WireError::PayloadClass {
            channel,
            carries: "fixed-size messages",
            requested,
        }),
    }
}

/// A node's subscribers.
impl WireNode {
    /// A subscriber on a slice channel chosen at run time that hands out only messages matching
    /// `expect` (their accessors check the channel's layout).
    pub fn slice_subscriber(
        &self,
        channel: Channel,
        expect: Expect,
    ) -> Result<SliceSubscriber, WireError> {
        SliceSubscriber::new(self, channel, expect)
    }

    /// A subscriber on slice channel `C` (a [`slice`](crate::slice) type) that hands out only
    /// messages matching `expect`, each with `C`'s accessor alone.
    pub fn inbox<C: TypedChannel>(&self, expect: Expect) -> Result<SliceSubscriber<C>, WireError> {
        SliceSubscriber::new(self, C::CHANNEL, expect)
    }

    /// A subscriber of fixed-size messages `M`; `run_epoch` None accepts every epoch.
    pub fn subscriber<M: FixedMessage>(
        &self,
        run_epoch: Option<u64>,
    ) -> Result<Subscriber<M>, WireError> {
        Subscriber::new(self, run_epoch)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::layout::trajectory_len;

    fn good(shape: Shape) -> Header {
        let mut h = Header::new(shape);
        h.schema_version = SCHEMA_VERSION;
        h.kind = Channel::Trajectory.kind().as_u32();
        h.run_epoch = 7;
        h.len = trajectory_len(shape) as u64;
        h
    }

    #[test]
    fn validate_names_each_failure() {
        let shape = Shape::new(10, 2, 1);
        let ex = Expect::shape(shape).with_run_epoch(7);
        let n = trajectory_len(shape);
        let c = Channel::Trajectory;
        assert_eq!(validate(c, &ex, &good(shape), n), Ok(()));
        let mut h = good(shape);
        h.schema_version += 1;
        assert!(matches!(
            validate(c, &ex, &h, n),
            Err(WireError::SchemaVersion { .. })
        ));
        let mut h = good(shape);
        h.kind = Channel::Controller.kind().as_u32();
        assert!(matches!(
            validate(c, &ex, &h, n),
            Err(WireError::Kind { .. })
        ));
        let mut h = good(shape);
        h.run_epoch = 6;
        assert!(matches!(
            validate(c, &ex, &h, n),
            Err(WireError::RunEpoch { .. })
        ));
        let h = good(Shape::new(10, 3, 1));
        assert!(matches!(
            validate(c, &ex, &h, n),
            Err(WireError::Dimensions { .. })
        ));
        assert!(matches!(
            validate(c, &ex, &good(shape), n - 1),
            Err(WireError::Length { .. })
        ));
        // Without an expected shape the length is still checked against the header's.
        let mut h = good(shape);
        h.t = u32::MAX;
        h.dx = u32::MAX;
        assert!(matches!(
            validate(c, &Expect::any(), &h, n),
            Err(WireError::Length { .. })
        ));
    }
}
