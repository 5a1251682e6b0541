//! Opening a channel's services: the only code that calls iceoryx2's service builders.
//!
//! Every service is opened with `open_or_create`, with every limit of [`Channel::limits`] set
//! explicitly (so whichever process comes first creates it with the same settings the others
//! require) and with the attribute `smtgps.schema = SCHEMA_VERSION`, so that a process of
//! another schema fails to open it with [`WireError::ServiceSchema`] instead of exchanging
//! messages it would misread.

use iceoryx2::prelude::*;
use iceoryx2::service::attribute::{AttributeKey, AttributeValue, AttributeVerifier};
use iceoryx2::service::builder::event::{EventOpenError, EventOpenOrCreateError};
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
};
use iceoryx2::service::port_factory::{event, publish_subscribe};

use super::channel::Channel;
use super::error::WireError;
use super::header::{Header, SCHEMA_VERSION};
use super::node::WireNode;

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
    if got != Some(SCHEMA_VERSION) {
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

fn pubsub_error(
    node: &WireNode,
    channel: Channel,
    e: PublishSubscribeOpenOrCreateError,
) -> WireError {
    use PublishSubscribeOpenError as O;
    match e {
        PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
            o @ (O::IncompatibleTypes
            | O::IncompatibleAttributes
            | O::IncompatibleOverflowBehavior
            | O::DoesNotSupportRequestedAmountOfPublishers
            | O::DoesNotSupportRequestedAmountOfSubscribers
            | O::DoesNotSupportRequestedAmountOfNodes
            | O::DoesNotSupportRequestedMinBufferSize
            | O::DoesNotSupportRequestedMinHistorySize
            | O::DoesNotSupportRequestedMinSubscriberBorrowedSamples),
        ) => incompatible(
            node,
            channel,
            MessagingPattern::PublishSubscribe,
            format!("{o:?}"),
        ),
        e => WireError::iceoryx(Some(channel), "open_or_create publish-subscribe", e),
    }
}

fn event_error(node: &WireNode, channel: Channel, e: EventOpenOrCreateError) -> WireError {
    use EventOpenError as O;
    match e {
        EventOpenOrCreateError::EventOpenError(
            o @ (O::IncompatibleAttributes
            | O::DoesNotSupportRequestedAmountOfNotifiers
            | O::DoesNotSupportRequestedAmountOfListeners
            | O::DoesNotSupportRequestedAmountOfNodes
            | O::DoesNotSupportRequestedMaxEventId
            | O::IncompatibleNotifierCreatedEvent
            | O::IncompatibleNotifierDroppedEvent
            | O::IncompatibleNotifierDeadEvent
            | O::IncompatibleDeadline),
        ) => incompatible(node, channel, MessagingPattern::Event, format!("{o:?}")),
        e => WireError::iceoryx(Some(channel), "open_or_create event", e),
    }
}

/// Applies the channel's limits to a publish-subscribe builder (for slices and fixed messages).
macro_rules! with_limits {
    ($builder:expr, $limits:expr) => {{
        let l = $limits;
        $builder
            .max_publishers(l.max_publishers)
            .max_subscribers(l.max_subscribers)
            .max_nodes(l.max_nodes)
            .subscriber_max_buffer_size(l.subscriber_buffer)
            .subscriber_max_borrowed_samples(l.subscriber_borrowed)
            .history_size(l.history)
            .enable_safe_overflow(true)
    }};
}

/// Opens (or creates) the publish-subscribe service of a slice channel.
pub(crate) fn slice_service(node: &WireNode, channel: Channel) -> Result<SliceService, WireError> {
    let name = service_name(node, channel)?;
    let verifier = schema_verifier(channel)?;
    let builder = node
        .node()
        .service_builder(&name)
        .publish_subscribe::<[f64]>()
        .user_header::<Header>();
    with_limits!(builder, channel.limits())
        .open_or_create_with_attributes(&verifier)
        .map_err(|e| pubsub_error(node, channel, e))
}

/// Opens (or creates) the publish-subscribe service of a fixed-size channel.
pub(crate) fn fixed_service<M: super::message::FixedMessage>(
    node: &WireNode,
) -> Result<FixedService<M>, WireError> {
    let channel = M::CHANNEL;
    let name = service_name(node, channel)?;
    let verifier = schema_verifier(channel)?;
    let builder = node.node().service_builder(&name).publish_subscribe::<M>();
    with_limits!(builder, channel.limits())
        .open_or_create_with_attributes(&verifier)
        .map_err(|e| pubsub_error(node, channel, e))
}

/// The event id a publisher's send notifies with.
pub(crate) const EVENT_SENT: usize = 1;
/// The largest event id of a channel's event service.
const EVENT_ID_MAX: usize = 15;

/// Opens (or creates) the event service of a channel (the same name as its data service).
pub(crate) fn event_service(node: &WireNode, channel: Channel) -> Result<EventService, WireError> {
    let name = service_name(node, channel)?;
    let verifier = schema_verifier(channel)?;
    let l = channel.limits();
    node.node()
        .service_builder(&name)
        .event()
        .max_notifiers(l.max_publishers)
        .max_listeners(l.max_subscribers)
        .max_nodes(l.max_nodes)
        .event_id_max_value(EVENT_ID_MAX)
        .disable_notifier_created_event()
        .disable_notifier_dropped_event()
        .disable_notifier_dead_event()
        .disable_deadline()
        .open_or_create_with_attributes(&verifier)
        .map_err(|e| event_error(node, channel, e))
}
