//! Publishers: payloads written in place into loaned shared memory, then sent and notified.
//!
//! Two ways to write a slice payload, neither with an intermediate buffer:
//! - [`SlicePublisher::loan`]: a zero-filled sample whose `&mut [f64]` the producer computes
//!   into directly (e.g. a sampler rolling out straight into the trajectory's xs / us / costs via
//!   [`Loan::trajectory_mut`]), then [`Loan::send`];
//! - [`SlicePublisher::send_parts`] (and `send_trajectory` / `send_controller` /
//!   `send_dynamics` / `send_vector`): one `memcpy` per field of an owned value into an
//!   uninitialised loan — no fill, no second copy.
//!
//! `send` delivers the message and then notifies the channel's event service, which wakes every
//! subscriber blocked in [`SliceSubscriber::wait`](super::SliceSubscriber::wait).

use core::marker::PhantomData;
use core::mem::MaybeUninit;

use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher as IoxPublisher;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::sample_mut::SampleMut;
use iceoryx2::sample_mut_uninit::SampleMutUninit;

use smtgps_shared::local::controller::LinearGaussianController;
use smtgps_shared::local::trajectory::Trajectory;
use smtgps_shared::model::dynamics::LinearGaussianDynamics;
use smtgps_shared::shape::Shape;

use super::MessageError;
use super::channel::Channel;
use super::domain::EVENT_SENT;
use super::error::WireError;
use super::header::{Header, SCHEMA_VERSION, Status};
use super::layout::{self, DynamicsSlicesMut, Layout};
use super::message::FixedMessage;
use super::node::WireNode;
use super::service as svc;
use super::subscribe::{AnyChannel, SliceChannel, TypedChannel, slice, slice_layout};
use smtgps_shared::local::lqr::ControllerMut;
use smtgps_shared::local::trajectory::TrajectoryBuffers;

fn notifier(node: &WireNode, channel: Channel) -> Result<Notifier<ipc::Service>, WireError> {
    svc::event_service(node, channel)?
        .notifier_builder()
        .default_event_id(EventId::new(EVENT_SENT))
        .create()
        .map_err(|e| WireError::iceoryx(Some(channel), "notifier create", e))
}

fn notify(notifier: &Notifier<ipc::Service>, channel: Channel) -> Result<(), WireError> {
    notifier
        .notify()
        .map(|_| ())
        .map_err(|e| WireError::iceoryx(Some(channel), "notify", e))
}

/// A publisher of `[f64]` payloads on one slice channel (`C`: the channel as a type, from
/// [`WireNode::outbox`], with that channel's send and loan accessors alone; or [`AnyChannel`],
/// from [`WireNode::slice_publisher`], with every accessor checked against the channel's layout).
///
/// ```
/// # use smtgps_wire::{Header, SlicePublisher, WireError, slice};
/// fn send(out: &SlicePublisher<slice::Policy>, h: Header, theta: &[f64]) -> Result<usize, WireError> {
///     out.send_vector(h, theta)
/// }
/// ```
/// ```compile_fail
/// # use smtgps_wire::{Header, SlicePublisher, WireError, slice};
/// fn send(out: &SlicePublisher<slice::Trajectory>, h: Header, theta: &[f64]) -> Result<usize, WireError> {
///     out.send_vector(h, theta) // a trajectory channel takes no vector
/// }
/// ```
///
/// Keep it alive as long as its messages matter: dropping a publisher withdraws the messages
/// it sent that subscribers have not received yet (they live in its data segment).
#[derive(Debug)]
pub struct SlicePublisher<C: SliceChannel = AnyChannel> {
    channel: Channel,
    layout: Layout,
    run_epoch: u64,
    publisher: IoxPublisher<ipc::Service, [f64], Header>,
    notifier: Notifier<ipc::Service>,
    wake: bool,
    kind: PhantomData<fn() -> C>,
}

impl<C: SliceChannel> SlicePublisher<C> {
    pub(crate) fn new(
        node: &WireNode,
        channel: Channel,
        run_epoch: u64,
        initial_len: usize,
    ) -> Result<Self, WireError> {
        let layout = slice_layout(channel, "a slice publisher")?;
        let service = svc::slice_service(node, channel)?;
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(initial_len.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(channel.limits().publisher_loans)
            .create()
            .map_err(|e| WireError::iceoryx(Some(channel), "publisher create", e))?;
        let notifier = notifier(node, channel)?;
        Ok(SlicePublisher {
            channel,
            layout,
            run_epoch,
            publisher,
            notifier,
            wake: true,
            kind: PhantomData,
        })
    }

    /// Whether sends notify the channel's event service (default true). Turning it off saves
    /// the notification's system call for consumers that busy-poll (benchmarks); a subscriber
    /// blocked in `wait` then only sees a message when its timeout expires.
    pub fn set_wakeup(&mut self, wake: bool) {
        self.wake = wake;
    }

    /// The channel.
    pub fn channel(&self) -> Channel {
        self.channel
    }

    /// The run epoch stamped into every header.
    pub fn run_epoch(&self) -> u64 {
        self.run_epoch
    }

    /// Changes the run epoch stamped into later headers.
    pub fn set_run_epoch(&mut self, run_epoch: u64) {
        self.run_epoch = run_epoch;
    }

    /// Checks that `len` is the layout's length for the header's dimensions, and stamps the
    /// header.
    fn stamp(&self, mut header: Header, len: usize) -> Result<Header, WireError> {
        if self.layout != Layout::Vector {
            let expected = self.layout.checked_len(header.shape());
            if expected != Some(len) {
                return Err(WireError::Length {
                    channel: self.channel,
                    header: len as u64,
                    payload: len,
                    expected,
                });
            }
        }
        header.schema_version = SCHEMA_VERSION;
        header.kind = self.channel.kind().as_u32();
        header.run_epoch = self.run_epoch;
        header.len = len as u64;
        Ok(header)
    }

    fn loan_uninit(
        &self,
        header: Header,
        len: usize,
    ) -> Result<SampleMutUninit<ipc::Service, [MaybeUninit<f64>], Header>, WireError> {
        let header = self.stamp(header, len)?;
        let mut sample = self
            .publisher
            .loan_slice_uninit(len)
            .map_err(|e| WireError::iceoryx(Some(self.channel), "loan", e))?;
        *sample.user_header_mut() = header;
        Ok(sample)
    }

    /// Loans a sample of `len` f64, zero-filled, with `header` (its `schema_version`, `kind`,
    /// `run_epoch` and `len` are stamped here; `len` must be the layout's length for the
    /// header's (T, dX, dU), except on vector channels). Write the payload in place, then
    /// [`Loan::send`].
    pub fn loan(&self, header: Header, len: usize) -> Result<Loan<'_, C>, WireError> {
        let sample = self.loan_uninit(header, len)?.write_from_fn(|_| 0.0);
        Ok(Loan {
            sample,
            publisher: self,
        })
    }

    /// Sends a payload made of `parts` laid end to end (one memcpy each into the loaned
    /// sample, no fill), then notifies. Returns the number of subscribers it reached.
    pub fn send_parts(&self, header: Header, parts: &[&[f64]]) -> Result<usize, WireError> {
        let len = parts.iter().map(|p| p.len()).sum();
        let mut sample = self.loan_uninit(header, len)?;
        let dst = sample.payload_mut();
        let mut offset = 0;
        for part in parts {
            let n = part.len();
            // SAFETY: `dst` has `len` = Σ part lengths elements, so `offset + n <= len`; the
            // source is a distinct (non-overlapping) slice of initialised f64, and
            // `MaybeUninit<f64>` has the layout of f64.
            unsafe {
                core::ptr::copy_nonoverlapping(
                    part.as_ptr(),
                    dst[offset..offset + n].as_mut_ptr().cast::<f64>(),
                    n,
                );
            }
            offset += n;
        }
        // SAFETY: every one of the `len` elements was written by the loop above.
        let sample = unsafe { sample.assume_init() };
        self.finish(sample)
    }

    /// Sends `header` exactly as given (nothing stamped, nothing checked) with `payload`: a
    /// stand-in for a process of another build, for tests of the subscribers' checks.
    #[doc(hidden)]
    pub fn send_raw(&self, header: Header, payload: &[f64]) -> Result<usize, WireError> {
        let sample = self
            .publisher
            .loan_slice_uninit(payload.len())
            .map_err(|e| WireError::iceoryx(Some(self.channel), "loan", e))?;
        let mut sample = sample.write_from_slice(payload);
        *sample.user_header_mut() = header;
        self.finish(sample)
    }

    fn put_trajectory(&self, header: Header, tr: &Trajectory) -> Result<usize, WireError> {
        self.expect_layout(Layout::Trajectory)?;
        let parts = layout::trajectory_parts(tr)?;
        self.send_parts(header.with_shape(tr.shape), &parts)
    }

    fn put_controller(
        &self,
        header: Header,
        c: &LinearGaussianController,
    ) -> Result<usize, WireError> {
        self.expect_layout(Layout::Controller)?;
        let parts = layout::controller_parts(c)?;
        self.send_parts(header.with_shape(c.shape), &parts)
    }

    fn put_dynamics(&self, header: Header, d: &LinearGaussianDynamics) -> Result<usize, WireError> {
        self.expect_layout(Layout::Dynamics)?;
        let parts = layout::dynamics_parts(d)?;
        self.send_parts(header.with_shape(d.shape), &parts)
    }

    fn put_vector(&self, header: Header, v: &[f64]) -> Result<usize, WireError> {
        self.expect_layout(Layout::Vector)?;
        self.send_parts(header, &[v])
    }

    /// Connects subscribers that appeared since the last send (delivering them the history),
    /// and wakes them. Call it now and then (e.g. with each heartbeat) on a channel whose
    /// latest message is state (`controller`, `policy`), so a process that starts late gets it
    /// without waiting for the next send.
    pub fn refresh(&self) -> Result<(), WireError> {
        self.publisher
            .update_connections()
            .map_err(|e| WireError::iceoryx(Some(self.channel), "update_connections", e))?;
        notify(&self.notifier, self.channel)
    }

    fn expect_layout(&self, layout: Layout) -> Result<(), WireError> {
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

    fn finish(
        &self,
        mut sample: SampleMut<ipc::Service, [f64], Header>,
    ) -> Result<usize, WireError> {
        sample.user_header_mut().sent_unix_ns = super::header::unix_ns();
        let reached = sample
            .send()
            .map_err(|e| WireError::iceoryx(Some(self.channel), "send", e))?;
        if self.wake {
            notify(&self.notifier, self.channel)?;
        }
        Ok(reached)
    }
}

/// A loaned sample in shared memory, its payload initialised (zeros) and writable in place.
#[derive(Debug)]
pub struct Loan<'p, C: SliceChannel = AnyChannel> {
    sample: SampleMut<ipc::Service, [f64], Header>,
    publisher: &'p SlicePublisher<C>,
}

impl<C: SliceChannel> Loan<'_, C> {
    /// The header (already stamped).
    pub fn header(&self) -> &Header {
        self.sample.user_header()
    }

    /// Sets the status (e.g. [`Status::RolloutFailed`] once a rollout written in place fails).
    pub fn set_status(&mut self, status: Status) {
        self.sample.user_header_mut().status = status as u32;
    }

    /// Sets the `FLAG_*` bits.
    pub fn set_flags(&mut self, flags: u32) {
        self.sample.user_header_mut().flags = flags;
    }

    /// The payload.
    pub fn payload(&self) -> &[f64] {
        self.sample.payload()
    }

    /// The payload, writable in place.
    pub fn payload_mut(&mut self) -> &mut [f64] {
        self.sample.payload_mut()
    }

    /// The payload split by `split` into its `layout`'s parts, once the channel is checked to
    /// carry that layout.
    fn split_as<'s, V>(
        &'s mut self,
        layout: Layout,
        split: fn(&'s mut [f64], Shape) -> Result<V, MessageError>,
    ) -> Result<V, WireError> {
        self.publisher.expect_layout(layout)?;
        let shape = self.header().shape();
        Ok(split(self.sample.payload_mut(), shape)?)
    }

    fn as_trajectory(&mut self) -> Result<TrajectoryBuffers<'_>, WireError> {
        self.split_as(Layout::Trajectory, layout::split_trajectory_mut)
    }

    fn as_controller(&mut self) -> Result<ControllerMut<'_>, WireError> {
        self.split_as(Layout::Controller, layout::split_controller_mut)
    }

    fn as_dynamics(&mut self) -> Result<DynamicsSlicesMut<'_>, WireError> {
        self.split_as(Layout::Dynamics, layout::split_dynamics_mut)
    }

    /// Sends the sample and wakes the channel's waiting subscribers. Returns the number of
    /// subscribers it reached.
    pub fn send(self) -> Result<usize, WireError> {
        self.publisher.finish(self.sample)
    }
}

/// The checked accessors of a channel chosen at run time, and each typed channel's own.
macro_rules! publisher_methods {
    ($c:ty; $($method:ident($put:ident, $arg:ty), $doc:literal;)*) => {
        impl SlicePublisher<$c> {$(
            #[doc = $doc]
            pub fn $method(&self, header: Header, value: $arg) -> Result<usize, WireError> {
                self.$put(header, value)
            }
        )*}
    };
}
macro_rules! loan_methods {
    ($c:ty; $($method:ident($as:ident) -> $view:ty, $doc:literal;)*) => {
        impl Loan<'_, $c> {$(
            #[doc = $doc]
            pub fn $method(&mut self) -> Result<$view, WireError> {
                self.$as()
            }
        )*}
    };
}

publisher_methods!(AnyChannel;
    send_trajectory(put_trajectory, &Trajectory), "Sends an owned trajectory (its shape overrides the header's dimensions); checked against the channel's layout.";
    send_controller(put_controller, &LinearGaussianController), "Sends an owned controller (on `controller` or `policy-linearisation`); checked against the channel's layout.";
    send_dynamics(put_dynamics, &LinearGaussianDynamics), "Sends owned dynamics; checked against the channel's layout.";
    send_vector(put_vector, &[f64]), "Sends a vector (θ on `policy`, diag F on `fisher`); checked against the channel's layout.";
);
publisher_methods!(slice::Trajectory; send_trajectory(put_trajectory, &Trajectory), "Sends an owned trajectory (its shape overrides the header's dimensions).";);
publisher_methods!(slice::Controller; send_controller(put_controller, &LinearGaussianController), "Sends an owned controller.";);
publisher_methods!(slice::PolicyLinearisation; send_controller(put_controller, &LinearGaussianController), "Sends the policy's linearisation (a controller).";);
publisher_methods!(slice::Dynamics; send_dynamics(put_dynamics, &LinearGaussianDynamics), "Sends owned dynamics.";);
publisher_methods!(slice::Policy; send_vector(put_vector, &[f64]), "Sends the policy's parameters θ.";);
publisher_methods!(slice::Fisher; send_vector(put_vector, &[f64]), "Sends a task's diagonal Fisher information.";);

loan_methods!(AnyChannel;
    trajectory_mut(as_trajectory) -> TrajectoryBuffers<'_>, "The payload as a trajectory (xs, us, costs), writable in place; checked against the channel's layout.";
    controller_mut(as_controller) -> ControllerMut<'_>, "The payload as a controller (K, k, covar, chol, inv), writable in place; checked against the channel's layout.";
    dynamics_mut(as_dynamics) -> DynamicsSlicesMut<'_>, "The payload as dynamics (fm, fv, dynsig, x0mu, x0sigma), writable in place; checked against the channel's layout.";
);
loan_methods!(slice::Trajectory; trajectory_mut(as_trajectory) -> TrajectoryBuffers<'_>, "The payload as a trajectory (xs, us, costs), writable in place.";);
loan_methods!(slice::Controller; controller_mut(as_controller) -> ControllerMut<'_>, "The payload as a controller (K, k, covar, chol, inv), writable in place.";);
loan_methods!(slice::PolicyLinearisation; controller_mut(as_controller) -> ControllerMut<'_>, "The payload as a controller, writable in place.";);
loan_methods!(slice::Dynamics; dynamics_mut(as_dynamics) -> DynamicsSlicesMut<'_>, "The payload as dynamics (fm, fv, dynsig, x0mu, x0sigma), writable in place.";);

/// A publisher of fixed-size messages `M` on `M::CHANNEL` (like [`SlicePublisher`], keep it
/// alive while its messages matter).
#[derive(Debug)]
pub struct Publisher<M: FixedMessage> {
    run_epoch: u64,
    publisher: IoxPublisher<ipc::Service, M, ()>,
    notifier: Notifier<ipc::Service>,
}

impl<M: FixedMessage> Publisher<M> {
    pub(crate) fn new(node: &WireNode, run_epoch: u64) -> Result<Self, WireError> {
        let channel = M::CHANNEL;
        let service = svc::fixed_service::<M>(node)?;
        let publisher = service
            .publisher_builder()
            .max_loaned_samples(channel.limits().publisher_loans)
            .create()
            .map_err(|e| WireError::iceoryx(Some(channel), "publisher create", e))?;
        let notifier = notifier(node, channel)?;
        Ok(Publisher {
            run_epoch,
            publisher,
            notifier,
        })
    }

    /// The run epoch stamped into every message.
    pub fn run_epoch(&self) -> u64 {
        self.run_epoch
    }

    /// Changes the run epoch stamped into later messages.
    pub fn set_run_epoch(&mut self, run_epoch: u64) {
        self.run_epoch = run_epoch;
    }

    /// Stamps (schema version, kind, run epoch) and sends `msg`, then wakes the waiting
    /// subscribers. Returns the number of subscribers it reached.
    pub fn send(&self, mut msg: M) -> Result<usize, WireError> {
        let stamp = msg.stamp_mut();
        stamp.schema_version = SCHEMA_VERSION;
        stamp.kind = M::KIND.as_u32();
        stamp.run_epoch = self.run_epoch;
        stamp.sent_unix_ns = super::header::unix_ns();
        self.send_raw(msg, true)
    }

    /// Sends `msg` exactly as given, stamp included, without waking subscribers unless
    /// `wake` (for tests of the subscribers' checks and for benchmarks).
    #[doc(hidden)]
    pub fn send_raw(&self, msg: M, wake: bool) -> Result<usize, WireError> {
        let channel = M::CHANNEL;
        let sample = self
            .publisher
            .loan_uninit()
            .map_err(|e| WireError::iceoryx(Some(channel), "loan", e))?
            .write_payload(msg);
        let reached = sample
            .send()
            .map_err(|e| WireError::iceoryx(Some(channel), "send", e))?;
        if wake {
            notify(&self.notifier, channel)?;
        }
        Ok(reached)
    }

    /// Connects subscribers that appeared since the last send (delivering the history) and
    /// wakes them; see [`SlicePublisher::refresh`].
    pub fn refresh(&self) -> Result<(), WireError> {
        self.publisher
            .update_connections()
            .map_err(|e| WireError::iceoryx(Some(M::CHANNEL), "update_connections", e))?;
        notify(&self.notifier, M::CHANNEL)
    }
}

/// A node's publishers.
impl WireNode {
    /// A publisher on a slice channel, its data segment sized for `initial_len` f64 (it grows
    /// by powers of two for longer payloads), stamping `run_epoch` into every header.
    pub fn slice_publisher(
        &self,
        channel: Channel,
        run_epoch: u64,
        initial_len: usize,
    ) -> Result<SlicePublisher, WireError> {
        SlicePublisher::new(self, channel, run_epoch, initial_len)
    }

    /// A publisher on slice channel `C` (a [`slice`](crate::slice) type), with `C`'s send and
    /// loan accessors alone.
    pub fn outbox<C: TypedChannel>(
        &self,
        run_epoch: u64,
        initial_len: usize,
    ) -> Result<SlicePublisher<C>, WireError> {
        SlicePublisher::new(self, C::CHANNEL, run_epoch, initial_len)
    }

    /// A publisher of fixed-size messages `M` on `M::CHANNEL`.
    pub fn publisher<M: FixedMessage>(&self, run_epoch: u64) -> Result<Publisher<M>, WireError> {
        Publisher::new(self, run_epoch)
    }
}
