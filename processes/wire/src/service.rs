//! Opening a channel's services: the only code that calls iceoryx2's service builders.
//!
//! Every service is opened with `open_or_create` — or, by a node built with
//! [`WireNodeBuilder::open_only`](super::WireNodeBuilder::open_only) (the workers of a run), with
//! `open` only — with every limit of [`Channel::limits`] set explicitly (so whichever process
//! comes first creates it with the same settings the others require) and with the attribute
//! `smtgps.schema = SCHEMA_VERSION`, so that a process of another schema fails to open it with
//! [`WireError::ServiceSchema`] instead of exchanging messages it would misread.
//!
//! A process killed while it creates a service leaves that service half-created, and iceoryx2
//! 0.10 can neither open, create nor remove it afterwards (its dead-node clean-up does not see
//! it): `open_or_create` waits the creation timeout and fails with `HangsInCreation`, which is
//! reported as [`WireError::ServiceHalfCreated`] naming the run, the channel and the remedy.
//! That is why the workers never create services: the supervisor creates all of them before it
//! starts any worker, so a worker killed at any moment (e.g. by a supervisor stopping a run
//! during start-up) cannot leave one half-created.

use iceoryx2::prelude::*;
use iceoryx2::service::attribute::{AttributeKey, AttributeValue, AttributeVerifier};
use iceoryx2::service::builder::event::{EventOpenError, EventOpenOrCreateError};
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeCreateError, PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
};
use iceoryx2::service::port_factory::{event, publish_subscribe};

use super::channel::Channel;
use super::domain::EVENT_ID_MAX;
use super::error::WireError;
use super::header::{Header, SCHEMA_VERSION};
use super::node::WireNode;
use super::run_name::RunName;

/// The service attribute holding the creator's schema version.
pub const SCHEMA_ATTRIBUTE: &str = "smtgps.schema";

/// The publish-subscribe service of a slice channel.
pub(crate) type SliceService = publish_subscribe::PortFactory<ipc::Service, [f64], Header>;
/// The publish-subscribe service of a fixed-size channel.
pub(crate) type FixedService<M> = publish_subscribe::PortFactory<ipc::Service, M, ()>;
/// The event service of a channel.
pub(crate) type EventService = event::PortFactory<ipc::Service>;

fn schema_verifier(channel: Channel) -> Result<AttributeVerifier, WireError> {
    let key = AttributeKey::try_from(SCHEMA_ATTRIBUTE)
        .map_err(|e| WireError::iceoryx(Some(channel), "attribute key", e))?;
    let value = AttributeValue::try_from(SCHEMA_VERSION.to_string().as_str())
        .map_err(|e| WireError::iceoryx(Some(channel), "attribute value", e))?;
    AttributeVerifier::new()
        .require(&key, &value)
        .map_err(|e| WireError::iceoryx(Some(channel), "attribute", e))
}

fn service_name(node: &WireNode, channel: Channel) -> Result<ServiceName, WireError> {
    let name = node.run().service_name(channel);
    ServiceName::new(&name).map_err(|e| WireError::iceoryx(Some(channel), "service name", e))
}

/// The schema recorded by the existing service of `channel`, if it can be read.
fn existing_schema(node: &WireNode, channel: Channel, pattern: MessagingPattern) -> Option<u32> {
    let name = service_name(node, channel).ok()?;
    let details = ipc::Service::details(&name, node.node().config(), pattern).ok()??;
    let key = AttributeKey::try_from(SCHEMA_ATTRIBUTE).ok()?;
    let value = details.static_details.attributes().key_value(&key, 0)?;
    value.to_string().parse().ok()
}

/// Maps an open failure that means "created by another build" to a named error.
fn incompatible(
    node: &WireNode,
    channel: Channel,
    pattern: MessagingPattern,
    detail: String,
) -> WireError {
    let got = existing_schema(node, channel, pattern);
    // A tunnel's mirror has no schema attribute to tell by: the cause is iceoryx2's.
    if got != Some(SCHEMA_VERSION) && !node.mirrored() {
        WireError::ServiceSchema {
            channel,
            run: node.run().to_string(),
            got,
            expected: SCHEMA_VERSION,
        }
    } else {
        WireError::ServiceSettings {
            channel,
            run: node.run().to_string(),
            detail,
        }
    }
}

/// The service of `channel` is stuck in creation (its creator died mid-way).
fn half_created(node: &WireNode, channel: Channel, pattern: &'static str) -> WireError {
    WireError::ServiceHalfCreated {
        channel,
        run: node.run().to_string(),
        pattern,
        dir: node.node().config().global.service_dir().to_string(),
    }
}

/// The service of `channel` does not exist (or is being removed) for an open-only node.
fn missing(node: &WireNode, channel: Channel) -> WireError {
    WireError::ServiceMissing {
        channel,
        run: node.run().to_string(),
    }
}

/// Maps a failure to open an existing publish-subscribe service; `op` names the call for the
/// errors passed on as they are.
fn pubsub_open_error(
    node: &WireNode,
    channel: Channel,
    op: &'static str,
    e: PublishSubscribeOpenError,
) -> WireError {
    use PublishSubscribeOpenError as O;
    match e {
        O::IncompatibleTypes
        | O::IncompatibleAttributes
        | O::IncompatibleOverflowBehavior
        | O::DoesNotSupportRequestedAmountOfPublishers
        | O::DoesNotSupportRequestedAmountOfSubscribers
        | O::DoesNotSupportRequestedAmountOfNodes
        | O::DoesNotSupportRequestedMinBufferSize
        | O::DoesNotSupportRequestedMinHistorySize
        | O::DoesNotSupportRequestedMinSubscriberBorrowedSamples => incompatible(
            node,
            channel,
            MessagingPattern::PublishSubscribe,
            format!("{e:?}"),
        ),
        O::HangsInCreation => half_created(node, channel, "publish-subscribe"),
        e => WireError::iceoryx(Some(channel), op, e),
    }
}

fn pubsub_error(
    node: &WireNode,
    channel: Channel,
    e: PublishSubscribeOpenOrCreateError,
) -> WireError {
    const OP: &str = "open_or_create publish-subscribe";
    match e {
        PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(o) => {
            pubsub_open_error(node, channel, OP, o)
        }
        PublishSubscribeOpenOrCreateError::PublishSubscribeCreateError(
            PublishSubscribeCreateError::HangsInCreation,
        ) => half_created(node, channel, "publish-subscribe"),
        e => WireError::iceoryx(Some(channel), OP, e),
    }
}

/// Maps a failure to open an existing event service (see [`pubsub_open_error`]).
fn event_open_error(
    node: &WireNode,
    channel: Channel,
    op: &'static str,
    e: EventOpenError,
) -> WireError {
    use EventOpenError as O;
    match e {
        O::IncompatibleAttributes
        | O::DoesNotSupportRequestedAmountOfNotifiers
        | O::DoesNotSupportRequestedAmountOfListeners
        | O::DoesNotSupportRequestedAmountOfNodes
        | O::DoesNotSupportRequestedMaxEventId
        | O::IncompatibleNotifierCreatedEvent
        | O::IncompatibleNotifierDroppedEvent
        | O::IncompatibleNotifierDeadEvent
        | O::IncompatibleDeadline => {
            incompatible(node, channel, MessagingPattern::Event, format!("{e:?}"))
        }
        O::HangsInCreation => half_created(node, channel, "event"),
        e => WireError::iceoryx(Some(channel), op, e),
    }
}

fn event_error(node: &WireNode, channel: Channel, e: EventOpenOrCreateError) -> WireError {
    const OP: &str = "open_or_create event";
    match e {
        EventOpenOrCreateError::EventOpenError(o) => event_open_error(node, channel, OP, o),
        e => WireError::iceoryx(Some(channel), OP, e),
    }
}

/// An open-only node's failure to open a service: absent (or being removed) is
/// [`WireError::ServiceMissing`]; the rest as for `open_or_create`.
fn pubsub_open_only_error(
    node: &WireNode,
    channel: Channel,
    e: PublishSubscribeOpenError,
) -> WireError {
    match e {
        PublishSubscribeOpenError::DoesNotExist
        | PublishSubscribeOpenError::IsMarkedForDestruction => missing(node, channel),
        e => pubsub_open_error(node, channel, "open publish-subscribe", e),
    }
}

/// See [`pubsub_open_only_error`].
fn event_open_only_error(node: &WireNode, channel: Channel, e: EventOpenError) -> WireError {
    match e {
        EventOpenError::DoesNotExist | EventOpenError::IsMarkedForDestruction => {
            missing(node, channel)
        }
        e => event_open_error(node, channel, "open event", e),
    }
}

/// Opens the service of `builder` (open-only nodes) or opens or creates it, with the channel's
/// schema `verifier` (not for the services a tunnel mirrored, see
/// [`WireNodeBuilder::mirrored`](super::WireNodeBuilder::mirrored)), mapping a failure with
/// `$open_only_error` or `$open_or_create_error`.
macro_rules! open_builder {
    ($builder:expr, $node:expr, $channel:expr, $verifier:expr, $open_only_error:ident, $open_or_create_error:ident) => {
        if $node.opens_only() && $node.mirrored() {
            // A tunnel's mirror carries no attributes: every message's schema is still checked.
            let _ = &$verifier;
            $builder
                .open()
                .map_err(|e| $open_only_error($node, $channel, e))
        } else if $node.opens_only() {
            $builder
                .open_with_attributes(&$verifier)
                .map_err(|e| $open_only_error($node, $channel, e))
        } else {
            $builder
                .open_or_create_with_attributes(&$verifier)
                .map_err(|e| $open_or_create_error($node, $channel, e))
        }
    };
}

/// [`open_builder!`] for a publish-subscribe builder (of slices or of fixed messages), with the
/// channel's limits applied first.
macro_rules! open_pubsub {
    ($builder:expr, $node:expr, $channel:expr, $verifier:expr) => {{
        let l = $channel.limits();
        let builder = $builder
            .max_publishers(l.max_publishers)
            .max_subscribers(l.max_subscribers)
            .max_nodes(l.max_nodes)
            .subscriber_max_buffer_size(l.subscriber_buffer)
            .subscriber_max_borrowed_samples(l.subscriber_borrowed)
            .history_size(l.history)
            .enable_safe_overflow(true);
        open_builder!(
            builder,
            $node,
            $channel,
            $verifier,
            pubsub_open_only_error,
            pubsub_error
        )
    }};
}

/// Opens (or, unless the node is open-only, creates) the publish-subscribe service of a slice
/// channel.
pub(crate) fn slice_service(node: &WireNode, channel: Channel) -> Result<SliceService, WireError> {
    let name = service_name(node, channel)?;
    let verifier = schema_verifier(channel)?;
    let builder = node
        .node()
        .service_builder(&name)
        .publish_subscribe::<[f64]>()
        .user_header::<Header>();
    open_pubsub!(builder, node, channel, verifier)
}

/// Opens (or, unless the node is open-only, creates) the publish-subscribe service of a
/// fixed-size channel.
pub(crate) fn fixed_service<M: super::message::FixedMessage>(
    node: &WireNode,
) -> Result<FixedService<M>, WireError> {
    let channel = M::CHANNEL;
    let name = service_name(node, channel)?;
    let verifier = schema_verifier(channel)?;
    let builder = node.node().service_builder(&name).publish_subscribe::<M>();
    open_pubsub!(builder, node, channel, verifier)
}

/// Whether the data and the event service of `channel` of run `run` exist in this process's
/// iceoryx2 domain (a sampler joining over a tunnel waits for the tunnel to mirror them).
pub fn channel_exists(run: &RunName, channel: Channel) -> Result<bool, WireError> {
    let name = ServiceName::new(&run.service_name(channel))
        .map_err(|e| WireError::iceoryx(Some(channel), "service name", e))?;
    let config = crate::domain::config()?;
    for pattern in [MessagingPattern::PublishSubscribe, MessagingPattern::Event] {
        let exists = ipc::Service::does_exist(&name, config, pattern)
            .map_err(|e| WireError::iceoryx(Some(channel), "Service::does_exist", e))?;
        if !exists {
            return Ok(false);
        }
    }
    Ok(true)
}

/// Opens (or, unless the node is open-only, creates) the event service of a channel (the same
/// name as its data service).
pub(crate) fn event_service(node: &WireNode, channel: Channel) -> Result<EventService, WireError> {
    let name = service_name(node, channel)?;
    let verifier = schema_verifier(channel)?;
    let l = channel.limits();
    let builder = node
        .node()
        .service_builder(&name)
        .event()
        .max_notifiers(l.max_publishers)
        .max_listeners(l.max_subscribers)
        .max_nodes(l.max_nodes)
        .event_id_max_value(EVENT_ID_MAX)
        .disable_notifier_created_event()
        .disable_notifier_dropped_event()
        .disable_notifier_dead_event()
        .disable_deadline();
    open_builder!(
        builder,
        node,
        channel,
        verifier,
        event_open_only_error,
        event_error
    )
}

#[cfg(test)]
mod tests {
    use core::time::Duration;

    use super::*;
    use crate::{Control, ControlCommand, Expect, Role, WireNodeBuilder};
    use smtgps_shared::shape::Shape;

    fn exists(run: &str, channel: Channel, pattern: MessagingPattern) -> bool {
        let name = ServiceName::new(&format!("smtgps/{run}/{channel}")).unwrap();
        ipc::Service::does_exist(&name, crate::domain::config().unwrap(), pattern).unwrap()
    }

    #[test]
    fn an_open_only_node_opens_what_exists_and_creates_nothing() {
        let run = format!("unit-{}-open-only", std::process::id());
        let joiner = WireNodeBuilder::new(&run, Role::Sampler)
            .cleanup_dead_nodes(false)
            .open_only(true)
            .create()
            .unwrap();
        assert!(joiner.opens_only());
        match joiner.subscriber::<Control>(None) {
            Err(WireError::ServiceMissing {
                channel: Channel::Control,
                run: r,
            }) => assert_eq!(r, run),
            other => panic!("expected ServiceMissing, got {other:?}"),
        }
        let shape = Shape::new(3, 2, 1);
        match joiner.slice_subscriber(Channel::Trajectory, Expect::shape(shape)) {
            Err(WireError::ServiceMissing {
                channel: Channel::Trajectory,
                ..
            }) => {}
            other => panic!("expected ServiceMissing, got {other:?}"),
        }
        for c in [Channel::Control, Channel::Trajectory] {
            assert!(!exists(&run, c, MessagingPattern::PublishSubscribe), "{c}");
            assert!(!exists(&run, c, MessagingPattern::Event), "{c}");
        }
        // Once an ordinary node (the supervisor) has created them, the open-only node joins.
        let owner = WireNodeBuilder::new(&run, Role::Supervisor)
            .cleanup_dead_nodes(false)
            .create()
            .unwrap();
        assert!(!owner.opens_only());
        let tx = owner.publisher::<Control>(7).unwrap();
        let rx = joiner.subscriber::<Control>(Some(7)).unwrap();
        tx.send(Control {
            command: ControlCommand::Shutdown as u32,
            ..Default::default()
        })
        .unwrap();
        let got = rx.receive_timeout(Duration::from_secs(2)).unwrap();
        assert_eq!(
            got.map(|c| c.command),
            Some(ControlCommand::Shutdown as u32)
        );
    }

    #[test]
    fn a_half_created_service_is_named_with_the_remedy() {
        let e = WireError::ServiceHalfCreated {
            channel: Channel::Policy,
            run: "r1".into(),
            pattern: "event",
            dir: "/tmp/iceoryx2/services".into(),
        };
        let text = e.to_string();
        for part in [
            "`policy`",
            "`r1`",
            "event service",
            "another run name",
            "/tmp/iceoryx2/services",
            "smtgps/r1/policy",
        ] {
            assert!(text.contains(part), "{part:?} not in {text}");
        }
        assert!(!e.is_rejection());
    }
}
