//! The bytes of one recorded message: fixed-size messages as JSON objects, `[f64]` payloads as
//! the 72-byte [`Header`] followed by the payload as little-endian f64 (see the
//! [module docs](super) for the layout).

use serde_json::{Map, Value};
use smtgps_wire::{
    Control, ControlCommand, ControllerKind, FLAG_EVALUATION, FLAG_GLOBAL_POLICY, FLAG_NOISELESS,
    FixedMessage, Header, Heartbeat, Phase, ProcessState, Role, RolloutRequest, TaskAssignment,
};

use crate::error::TapError;

/// Bytes of the header in front of a recorded payload.
pub const HEADER_BYTES: usize = 72;

/// The type of a header field.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FieldType {
    /// Little-endian u32.
    U32,
    /// Little-endian u64.
    U64,
}

impl FieldType {
    /// Its size in bytes.
    pub fn size(self) -> usize {
        match self {
            FieldType::U32 => 4,
            FieldType::U64 => 8,
        }
    }

    /// Its name in the layout schema (`u32`, `u64`).
    pub fn name(self) -> &'static str {
        match self {
            FieldType::U32 => "u32",
            FieldType::U64 => "u64",
        }
    }
}

/// The header's fields in byte order: (name, type, byte offset). The same order and offsets as
/// the `#[repr(C)]` [`Header`] (checked by a test).
pub const HEADER_FIELDS: [(&str, FieldType, usize); 15] = [
    ("schema_version", FieldType::U32, 0),
    ("kind", FieldType::U32, 4),
    ("run_epoch", FieldType::U64, 8),
    ("task", FieldType::U32, 16),
    ("iteration", FieldType::U32, 20),
    ("sample", FieldType::U32, 24),
    ("t", FieldType::U32, 28),
    ("dx", FieldType::U32, 32),
    ("du", FieldType::U32, 36),
    ("status", FieldType::U32, 40),
    ("flags", FieldType::U32, 44),
    ("producer", FieldType::U32, 48),
    ("condition", FieldType::U32, 52),
    ("len", FieldType::U64, 56),
    ("sent_unix_ns", FieldType::U64, 64),
];

/// The header's field values in [`HEADER_FIELDS`] order.
fn header_values(h: &Header) -> [u64; 15] {
    [
        h.schema_version.into(),
        h.kind.into(),
        h.run_epoch,
        h.task.into(),
        h.iteration.into(),
        h.sample.into(),
        h.t.into(),
        h.dx.into(),
        h.du.into(),
        h.status.into(),
        h.flags.into(),
        h.producer.into(),
        h.condition.into(),
        h.len,
        h.sent_unix_ns,
    ]
}

/// A slice message as recorded: the header, then every f64 of `payload`, little-endian.
pub fn encode_slice(header: &Header, payload: &[f64]) -> Vec<u8> {
    let mut out = Vec::with_capacity(HEADER_BYTES + 8 * payload.len());
    for ((_, ty, _), v) in HEADER_FIELDS.iter().zip(header_values(header)) {
        match ty {
            // The u32 fields hold u32 values (header_values widened them).
            FieldType::U32 => out.extend_from_slice(&(v as u32).to_le_bytes()),
            FieldType::U64 => out.extend_from_slice(&v.to_le_bytes()),
        }
    }
    for x in payload {
        out.extend_from_slice(&x.to_le_bytes());
    }
    out
}

/// A recorded slice message read back: its header and its payload.
pub fn decode_slice(bytes: &[u8]) -> Result<(Header, Vec<f64>), TapError> {
    let bad = |why: String| TapError::Decode(why);
    if bytes.len() < HEADER_BYTES {
        return Err(bad(format!(
            "{} bytes: shorter than the {HEADER_BYTES}-byte header",
            bytes.len()
        )));
    }
    let mut v = [0u64; 15];
    for (slot, (_, ty, offset)) in v.iter_mut().zip(HEADER_FIELDS) {
        let field = &bytes[offset..offset + ty.size()];
        *slot = match ty {
            FieldType::U32 => u32::from_le_bytes(field.try_into().unwrap_or_default()).into(),
            FieldType::U64 => u64::from_le_bytes(field.try_into().unwrap_or_default()),
        };
    }
    let u32_at = |i: usize| v[i] as u32;
    let header = Header {
        schema_version: u32_at(0),
        kind: u32_at(1),
        run_epoch: v[2],
        task: u32_at(3),
        iteration: u32_at(4),
        sample: u32_at(5),
        t: u32_at(6),
        dx: u32_at(7),
        du: u32_at(8),
        status: u32_at(9),
        flags: u32_at(10),
        producer: u32_at(11),
        condition: u32_at(12),
        len: v[13],
        sent_unix_ns: v[14],
    };
    let body = &bytes[HEADER_BYTES..];
    if !body.len().is_multiple_of(8) || (body.len() / 8) as u64 != header.len {
        return Err(bad(format!(
            "the payload has {} bytes, the header says {} f64",
            body.len(),
            header.len
        )));
    }
    let payload = body
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().unwrap_or_default()))
        .collect();
    Ok((header, payload))
}

/// The JSON type of a field of a fixed-size message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JsonType {
    /// A JSON integer (u32, or a u64 counter well below 2^53).
    Integer,
    /// A decimal string: a u64 that may exceed 2^53, which JavaScript (Foxglove) cannot hold
    /// exactly as a number.
    BigInteger,
    /// A name decoded from a numeric field.
    Name,
    /// A flag decoded from a bit field.
    Boolean,
}

impl JsonType {
    /// The JSON Schema `type`.
    pub fn schema_type(self) -> &'static str {
        match self {
            JsonType::Integer => "integer",
            JsonType::BigInteger | JsonType::Name => "string",
            JsonType::Boolean => "boolean",
        }
    }
}

/// One field of a fixed-size message as recorded.
#[derive(Debug, Clone, PartialEq)]
pub struct JsonField {
    /// The JSON key (the struct field's name, or a decoded name beside it).
    pub name: &'static str,
    /// Its JSON type.
    pub ty: JsonType,
    /// The JSON Schema description.
    pub description: &'static str,
    /// The value.
    pub value: Value,
}

fn int(name: &'static str, description: &'static str, v: impl Into<u64>) -> JsonField {
    JsonField {
        name,
        ty: JsonType::Integer,
        description,
        value: Value::from(v.into()),
    }
}

fn big(name: &'static str, description: &'static str, v: u64) -> JsonField {
    JsonField {
        name,
        ty: JsonType::BigInteger,
        description,
        value: Value::from(v.to_string()),
    }
}

fn named(name: &'static str, description: &'static str, v: &'static str) -> JsonField {
    JsonField {
        name,
        ty: JsonType::Name,
        description,
        value: Value::from(v),
    }
}

fn flag(name: &'static str, description: &'static str, v: bool) -> JsonField {
    JsonField {
        name,
        ty: JsonType::Boolean,
        description,
        value: Value::from(v),
    }
}

/// A message as received: a `[f64]` message already encoded (header + little-endian f64: a
/// copy out of shared memory), or a fixed-size message, encoded as JSON only when it is written
/// (on the tap's writer thread, not in its receiving loop).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Body {
    /// The recorded bytes of a `[f64]` message.
    Encoded(Vec<u8>),
    /// A `task` message.
    Task(TaskAssignment),
    /// A `rollout-request` message.
    Request(RolloutRequest),
    /// A `control` message.
    Control(Control),
    /// A `heartbeat` message.
    Heartbeat(Heartbeat),
}

/// A fixed-size message the tap records as JSON.
pub trait JsonMessage: FixedMessage {
    /// The MCAP schema name, e.g. `smtgps.Heartbeat`.
    const SCHEMA_NAME: &'static str;
    /// What the message is (the JSON Schema description).
    const DESCRIPTION: &'static str;
    /// Its fields, stamp first, each numeric field's decoded name beside it.
    fn fields(&self) -> Vec<JsonField>;
    /// The message as a record's body.
    fn body(&self) -> Body;
}

fn stamp_fields<M: FixedMessage>(m: &M) -> Vec<JsonField> {
    let s = m.stamp();
    vec![
        int(
            "schema_version",
            "SCHEMA_VERSION of the producer",
            s.schema_version,
        ),
        int("kind", "MessageKind as u32", s.kind),
        big(
            "run_epoch",
            "the run epoch of the producer (u64 as a decimal string)",
            s.run_epoch,
        ),
        big(
            "sent_unix_ns",
            "when it was sent, ns since the Unix epoch (u64 as a decimal string; 0: not stamped)",
            s.sent_unix_ns,
        ),
    ]
}

/// The JSON object of a fixed-size message.
pub fn fixed_json<M: JsonMessage>(m: &M) -> Vec<u8> {
    let object: Map<String, Value> = m
        .fields()
        .into_iter()
        .map(|f| (f.name.to_string(), f.value))
        .collect();
    // Serialising a map of strings to plain values cannot fail.
    serde_json::to_vec(&Value::Object(object)).unwrap_or_default()
}

fn phase_name(v: u32) -> &'static str {
    Phase::from_u32(v).map_or("unknown", Phase::name)
}

fn state_name(v: u32) -> &'static str {
    ProcessState::from_u32(v).map_or("unknown", ProcessState::name)
}

impl JsonMessage for TaskAssignment {
    fn body(&self) -> Body {
        Body::Task(*self)
    }
    const SCHEMA_NAME: &'static str = "smtgps.TaskAssignment";
    const DESCRIPTION: &'static str = "Which task the run works on now (channel `task`)";
    fn fields(&self) -> Vec<JsonField> {
        let mut f = stamp_fields(self);
        f.extend([
            int(
                "task",
                "task index m (0-based, in arrival order)",
                self.task,
            ),
            int(
                "condition",
                "the environment's condition index of the task",
                self.condition,
            ),
            int(
                "samples_per_iteration",
                "rollouts per iteration N",
                self.samples_per_iteration,
            ),
            int(
                "max_iterations",
                "at most K iterations for the task",
                self.max_iterations,
            ),
            big(
                "run_seed",
                "the run seed (u64 as a decimal string)",
                self.run_seed,
            ),
            big(
                "config_fingerprint",
                "the run config's fingerprint (u64 as a decimal string)",
                self.config_fingerprint,
            ),
        ]);
        f
    }
}

impl JsonMessage for RolloutRequest {
    fn body(&self) -> Body {
        Body::Request(*self)
    }
    const SCHEMA_NAME: &'static str = "smtgps.RolloutRequest";
    const DESCRIPTION: &'static str =
        "Run rollouts sample_begin..sample_end of (task, iteration) (channel `rollout-request`)";
    fn fields(&self) -> Vec<JsonField> {
        let mut f = stamp_fields(self);
        let controller =
            ControllerKind::from_u32(self.controller).map_or("unknown", ControllerKind::name);
        f.extend([
            int("task", "task index m", self.task),
            int("iteration", "iteration", self.iteration),
            int("condition", "the condition to start from", self.condition),
            int("sample_begin", "first sample index", self.sample_begin),
            int(
                "sample_end",
                "one past the last sample index",
                self.sample_end,
            ),
            int("controller", "ControllerKind as u32", self.controller),
            named("controller_name", "local or global", controller),
            int(
                "sampler",
                "the sampler instance that should run it (4294967295: any)",
                self.sampler,
            ),
            flag(
                "any_sampler",
                "any sampler may take it",
                self.sampler == smtgps_wire::ANY_SAMPLER,
            ),
            int("flags", "FLAG_* bits", self.flags),
            flag(
                "noiseless",
                "FLAG_NOISELESS: the mean action",
                self.flags & FLAG_NOISELESS != 0,
            ),
            flag(
                "evaluation",
                "FLAG_EVALUATION: an evaluation rollout",
                self.flags & FLAG_EVALUATION != 0,
            ),
            big(
                "config_fingerprint",
                "the run config's fingerprint (u64 as a decimal string)",
                self.config_fingerprint,
            ),
        ]);
        f
    }
}

impl JsonMessage for Control {
    fn body(&self) -> Body {
        Body::Control(*self)
    }
    const SCHEMA_NAME: &'static str = "smtgps.Control";
    const DESCRIPTION: &'static str = "Phase change or shutdown (channel `control`)";
    fn fields(&self) -> Vec<JsonField> {
        let mut f = stamp_fields(self);
        let command =
            ControlCommand::from_u32(self.command).map_or("unknown", ControlCommand::name);
        f.extend([
            int("command", "ControlCommand as u32", self.command),
            named("command_name", "set-phase or shutdown", command),
            int("phase", "Phase as u32", self.phase),
            named("phase_name", "the phase's name", phase_name(self.phase)),
            int("task", "task index m", self.task),
            int("iteration", "iteration", self.iteration),
        ]);
        f
    }
}

impl JsonMessage for Heartbeat {
    fn body(&self) -> Body {
        Body::Heartbeat(*self)
    }
    const SCHEMA_NAME: &'static str = "smtgps.Heartbeat";
    const DESCRIPTION: &'static str = "A process is alive (channel `heartbeat`)";
    fn fields(&self) -> Vec<JsonField> {
        let mut f = stamp_fields(self);
        f.extend([
            int("pid", "OS process id", self.pid),
            int("role", "Role as u32", self.role),
            named(
                "role_name",
                "the role's name",
                Role::from_u32(self.role).map_or("unknown", Role::name),
            ),
            int(
                "instance",
                "instance of the role (sampler index; 0 otherwise)",
                self.instance,
            ),
            int("state", "ProcessState as u32", self.state),
            named("state_name", "the state's name", state_name(self.state)),
            int(
                "seq",
                "increments with every heartbeat of the process",
                self.seq,
            ),
            int(
                "busy_phase",
                "while busy on a stage: its Phase as u32 (0 otherwise)",
                self.busy_phase,
            ),
            named(
                "busy_phase_name",
                "the busy stage's phase name",
                phase_name(self.busy_phase),
            ),
            int(
                "busy_task",
                "while busy on a stage: its task",
                self.busy_task,
            ),
            int(
                "busy_iteration",
                "while busy on a stage: its iteration",
                self.busy_iteration,
            ),
            int(
                "place",
                "where the sender runs: a fingerprint of its host and iceoryx2 domain",
                self.place,
            ),
        ]);
        f
    }
}

/// The `FLAG_*` bits of a slice header, by name (for the layout schema).
pub const HEADER_FLAGS: [(&str, u32); 3] = [
    ("global_policy", FLAG_GLOBAL_POLICY),
    ("noiseless", FLAG_NOISELESS),
    ("evaluation", FLAG_EVALUATION),
];

#[cfg(test)]
mod tests {
    use super::*;
    use smtgps_shared::shape::Shape;
    use smtgps_wire::{ControlCommand, MessageKind, SCHEMA_VERSION};

    #[test]
    fn the_header_fields_have_the_structs_offsets_and_fill_the_header() {
        use core::mem::offset_of;
        let offsets = [
            offset_of!(Header, schema_version),
            offset_of!(Header, kind),
            offset_of!(Header, run_epoch),
            offset_of!(Header, task),
            offset_of!(Header, iteration),
            offset_of!(Header, sample),
            offset_of!(Header, t),
            offset_of!(Header, dx),
            offset_of!(Header, du),
            offset_of!(Header, status),
            offset_of!(Header, flags),
            offset_of!(Header, producer),
            offset_of!(Header, condition),
            offset_of!(Header, len),
        ];
        for ((name, ty, offset), expected) in HEADER_FIELDS.iter().zip(offsets) {
            assert_eq!(*offset, expected, "{name}");
            assert!(offset + ty.size() <= HEADER_BYTES, "{name}");
        }
        let covered: usize = HEADER_FIELDS.iter().map(|(_, ty, _)| ty.size()).sum();
        assert_eq!(covered, HEADER_BYTES);
        assert_eq!(core::mem::size_of::<Header>(), HEADER_BYTES);
    }

    #[test]
    fn a_slice_message_round_trips_bit_for_bit() {
        let shape = Shape::new(3, 2, 1);
        let mut h = Header::new(shape)
            .with_task(2)
            .with_iteration(5)
            .with_sample(7)
            .with_producer(3)
            .with_condition(9)
            .with_flags(FLAG_NOISELESS);
        h.schema_version = SCHEMA_VERSION;
        h.kind = MessageKind::Trajectory.as_u32();
        h.run_epoch = u64::MAX - 12345;
        let payload: Vec<f64> = (0..12)
            .map(|i| match i {
                0 => -0.0,
                1 => f64::MIN_POSITIVE / 3.0,
                2 => f64::NAN,
                3 => f64::INFINITY,
                i => (i as f64).sqrt() * 1e-300,
            })
            .collect();
        h.len = payload.len() as u64;
        let bytes = encode_slice(&h, &payload);
        assert_eq!(bytes.len(), HEADER_BYTES + 8 * payload.len());
        // The header bytes are the struct's own little-endian memory image.
        assert_eq!(&bytes[8..16], &h.run_epoch.to_le_bytes());
        assert_eq!(&bytes[56..64], &h.len.to_le_bytes());
        let (h2, p2) = decode_slice(&bytes).unwrap();
        assert_eq!(h2, h);
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&p2), bits(&payload));
        assert!(matches!(
            decode_slice(&bytes[..bytes.len() - 8]),
            Err(TapError::Decode(_))
        ));
        assert!(matches!(
            decode_slice(&bytes[..10]),
            Err(TapError::Decode(_))
        ));
    }

    #[test]
    fn fixed_messages_are_json_objects_with_decoded_names() {
        let mut c = Control {
            command: ControlCommand::SetPhase as u32,
            phase: Phase::PolicyTraining as u32,
            task: 1,
            iteration: 4,
            ..Default::default()
        };
        c.stamp.run_epoch = u64::MAX;
        let v: Value = serde_json::from_slice(&fixed_json(&c)).unwrap();
        assert_eq!(v["command_name"], "set-phase");
        assert_eq!(v["phase_name"], "policy-training");
        assert_eq!(v["task"], 1);
        assert_eq!(v["run_epoch"], u64::MAX.to_string());
        let hb = Heartbeat {
            role: Role::Sampler as u32,
            state: 2,
            seq: 41,
            busy_phase: Phase::PolicyTraining as u32,
            busy_task: 2,
            busy_iteration: 7,
            ..Default::default()
        };
        let v: Value = serde_json::from_slice(&fixed_json(&hb)).unwrap();
        assert_eq!(v["role_name"], "sampler");
        assert_eq!(v["state_name"], "busy");
        assert_eq!(v["seq"], 41);
        assert_eq!(v["busy_phase_name"], "policy-training");
        assert_eq!(
            (v["busy_task"].clone(), v["busy_iteration"].clone()),
            (2.into(), 7.into())
        );
        assert_eq!(hb.busy_on(), Some((Phase::PolicyTraining, 2, 7)));
        let idle = Heartbeat { state: 1, ..hb };
        assert_eq!(idle.busy_on(), None, "only a Busy heartbeat names a stage");
        let r = RolloutRequest {
            sampler: smtgps_wire::ANY_SAMPLER,
            flags: FLAG_EVALUATION,
            ..Default::default()
        };
        let v: Value = serde_json::from_slice(&fixed_json(&r)).unwrap();
        assert_eq!(v["any_sampler"], true);
        assert_eq!(v["evaluation"], true);
        assert_eq!(v["noiseless"], false);
    }
}
