//! The MCAP schema and message encoding of every channel: a JSON Schema for the fixed-size
//! messages (`json` messages, `jsonschema` schemas, which Foxglove shows and plots), and a
//! self-describing JSON layout for the `[f64]` payloads (see the [module docs](super)).

use serde_json::{Value, json};
use smtgps_wire::{
    Channel, Control, Heartbeat, Layout, PayloadClass, RolloutRequest, SCHEMA_VERSION,
    TaskAssignment,
};

use crate::encode::{HEADER_BYTES, HEADER_FIELDS, HEADER_FLAGS, JsonMessage};

/// The message encoding of the fixed-size channels.
pub const JSON_ENCODING: &str = "json";
/// The schema encoding of the fixed-size channels.
pub const JSON_SCHEMA_ENCODING: &str = "jsonschema";
/// The message encoding of the `[f64]` channels: the 72-byte header, then the payload as
/// little-endian f64.
pub const SLICE_ENCODING: &str = "smtgps-header-f64le";
/// The schema encoding of the `[f64]` channels: a JSON object naming the header's fields and
/// offsets and the payload's parts and their shapes in terms of T, dX, dU.
pub const SLICE_SCHEMA_ENCODING: &str = "smtgps-layout-json";

/// What an MCAP channel of the tap declares: its schema and its message encoding.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChannelSchema {
    /// The schema's name, e.g. `smtgps.Trajectory`.
    pub name: &'static str,
    /// The schema's encoding ([`JSON_SCHEMA_ENCODING`] or [`SLICE_SCHEMA_ENCODING`]).
    pub encoding: &'static str,
    /// The schema's text (JSON).
    pub data: Vec<u8>,
    /// The channel's message encoding ([`JSON_ENCODING`] or [`SLICE_ENCODING`]).
    pub message_encoding: &'static str,
}

/// The schema and encoding of `channel`.
pub fn channel_schema(channel: Channel) -> ChannelSchema {
    match channel {
        Channel::Task => json_schema::<TaskAssignment>(),
        Channel::RolloutRequest => json_schema::<RolloutRequest>(),
        Channel::Control => json_schema::<Control>(),
        Channel::Heartbeat => json_schema::<Heartbeat>(),
        _ => slice_schema(channel),
    }
}

/// Serialising a `json!` value cannot fail.
fn bytes(v: &Value) -> Vec<u8> {
    serde_json::to_vec_pretty(v).unwrap_or_default()
}

fn json_schema<M: JsonMessage>() -> ChannelSchema {
    let fields = M::default().fields();
    let properties: serde_json::Map<String, Value> = fields
        .iter()
        .map(|f| {
            (
                f.name.to_string(),
                json!({"type": f.ty.schema_type(), "description": f.description}),
            )
        })
        .collect();
    let required: Vec<&str> = fields.iter().map(|f| f.name).collect();
    let schema = json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": M::SCHEMA_NAME,
        "description": format!("{} (smtgps wire schema {SCHEMA_VERSION})", M::DESCRIPTION),
        "type": "object",
        "properties": properties,
        "required": required,
    });
    ChannelSchema {
        name: M::SCHEMA_NAME,
        encoding: JSON_SCHEMA_ENCODING,
        data: bytes(&schema),
        message_encoding: JSON_ENCODING,
    }
}

/// The schema name of a slice channel.
fn slice_schema_name(channel: Channel) -> &'static str {
    match channel {
        Channel::Trajectory => "smtgps.Trajectory",
        Channel::Dynamics => "smtgps.Dynamics",
        Channel::Controller => "smtgps.Controller",
        Channel::Policy => "smtgps.Policy",
        Channel::Fisher => "smtgps.Fisher",
        Channel::PolicyLinearisation => "smtgps.PolicyLinearisation",
        // Fixed-size channels never get here (see channel_schema).
        _ => "smtgps.Unknown",
    }
}

/// The payload's parts, in order, each flat row-major: (name, shape, what it is).
pub fn layout_parts(layout: Layout) -> Vec<(&'static str, Vec<&'static str>, &'static str)> {
    match layout {
        Layout::Trajectory => vec![
            ("xs", vec!["T", "dX"], "states"),
            ("us", vec!["T", "dU"], "commanded actions"),
            ("costs", vec!["T"], "per-step costs"),
        ],
        Layout::Controller => vec![
            ("gain", vec!["T", "dU", "dX"], "feedback gains K_t"),
            ("bias", vec!["T", "dU"], "biases k_t"),
            ("covar", vec!["T", "dU", "dU"], "action covariances C_t"),
            (
                "chol_covar",
                vec!["T", "dU", "dU"],
                "upper Cholesky factors of C_t",
            ),
            ("inv_covar", vec!["T", "dU", "dU"], "C_t inverses"),
        ],
        Layout::Dynamics => vec![
            ("fm", vec!["T", "dX", "dX+dU"], "F_t"),
            ("fv", vec!["T", "dX"], "f_t"),
            ("dynsig", vec!["T", "dX", "dX"], "noise covariances Sigma_t"),
            ("x0mu", vec!["dX"], "mean of the initial state"),
            (
                "x0sigma",
                vec!["dX", "dX"],
                "covariance of the initial state",
            ),
        ],
        Layout::Vector => vec![("values", vec!["len"], "the vector")],
    }
}

fn vector_note(channel: Channel) -> &'static str {
    match channel {
        Channel::Policy => {
            "the global policy: [theta | normalisation scale (dO) | normalisation bias (dO) | \
             variance (dU)], the network's sizes from the run's config [policy] \
             (processes/wire/src/policy.rs)"
        }
        Channel::Fisher => "the diagonal Fisher information of the task, theta's length",
        _ => "",
    }
}

fn slice_schema(channel: Channel) -> ChannelSchema {
    // Every slice channel has a layout (PayloadClass::Slice); Vector is the fallback of none.
    let layout = Layout::of(channel.kind()).unwrap_or(Layout::Vector);
    debug_assert_eq!(channel.payload(), PayloadClass::Slice);
    let header: Vec<Value> = HEADER_FIELDS
        .iter()
        .map(|(name, ty, offset)| json!({"name": name, "type": ty.name(), "offset": offset}))
        .collect();
    let parts: Vec<Value> = layout_parts(layout)
        .into_iter()
        .map(|(name, shape, what)| json!({"name": name, "shape": shape, "description": what}))
        .collect();
    let flags: serde_json::Map<String, Value> = HEADER_FLAGS
        .iter()
        .map(|(name, bit)| (name.to_string(), Value::from(*bit)))
        .collect();
    let schema = json!({
        "title": slice_schema_name(channel),
        "description": format!(
            "channel `{channel}` of an smtgps run (wire schema {SCHEMA_VERSION}): the \
             {HEADER_BYTES}-byte header, then `len` f64, all little-endian; the payload is the \
             {} layout, its parts laid end to end in this order, each flat row-major. {}",
            layout.name(),
            vector_note(channel)
        ),
        "message_encoding": SLICE_ENCODING,
        "byte_order": "little-endian",
        "header": {"size": HEADER_BYTES, "fields": header, "flags": flags},
        "dimensions": {"T": "t", "dX": "dx", "dU": "du", "len": "len"},
        "payload": {
            "offset": HEADER_BYTES,
            "element": "f64",
            "length_field": "len",
            "layout": layout.name(),
            "order": "row-major",
            "parts": parts,
        },
    });
    ChannelSchema {
        name: slice_schema_name(channel),
        encoding: SLICE_SCHEMA_ENCODING,
        data: bytes(&schema),
        message_encoding: SLICE_ENCODING,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use smtgps_shared::shape::Shape;

    #[test]
    fn every_channel_has_a_schema_of_its_payload_class() {
        let mut names = Vec::new();
        for c in Channel::ALL {
            let s = channel_schema(c);
            let v: Value = serde_json::from_slice(&s.data).unwrap();
            match c.payload() {
                PayloadClass::Fixed => {
                    assert_eq!(
                        (s.encoding, s.message_encoding),
                        ("jsonschema", "json"),
                        "{c}"
                    );
                    assert_eq!(v["type"], "object", "{c}");
                    assert_eq!(v["properties"]["run_epoch"]["type"], "string", "{c}");
                }
                PayloadClass::Slice => {
                    assert_eq!(
                        (s.encoding, s.message_encoding),
                        (SLICE_SCHEMA_ENCODING, SLICE_ENCODING),
                        "{c}"
                    );
                    assert_eq!(v["header"]["size"], 72, "{c}");
                    assert_eq!(v["header"]["fields"].as_array().unwrap().len(), 15, "{c}");
                    assert_eq!(v["payload"]["offset"], 72, "{c}");
                }
            }
            names.push(s.name);
        }
        names.sort();
        names.dedup();
        assert_eq!(names.len(), Channel::ALL.len());
    }

    #[test]
    fn the_layout_parts_add_up_to_the_wire_lengths() {
        let shape = Shape::new(7, 3, 2);
        let dim = |d: &str| match d {
            "T" => shape.t,
            "dX" => shape.dx,
            "dU" => shape.du,
            "dX+dU" => shape.dx + shape.du,
            other => panic!("unknown dimension {other}"),
        };
        for layout in [Layout::Trajectory, Layout::Controller, Layout::Dynamics] {
            let total: usize = layout_parts(layout)
                .iter()
                .map(|(_, s, _)| s.iter().map(|d| dim(d)).product::<usize>())
                .sum();
            assert_eq!(Some(total), layout.checked_len(shape), "{layout:?}");
        }
    }
}
