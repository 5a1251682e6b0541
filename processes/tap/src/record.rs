//! The MCAP side of a tap: one MCAP channel per recorded service, zstd-compressed chunks, and
//! the `smtgps.tap` metadata record at the end. It knows nothing of iceoryx2: it writes
//! [`Record`]s, so it is tested in memory.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::io::{Seek, Write};

use mcap::records::Metadata;
use smtgps_wire::{Channel, Header, PayloadClass, RunName};

use crate::encode::{Body, JsonMessage, encode_slice, fixed_json};
use crate::error::TapError;
use crate::schema::channel_schema;
use crate::stats::{METADATA_NAME, TapSummary};

/// The uncompressed size at which a chunk is closed: small enough that a tap killed with
/// SIGKILL loses little (every closed chunk is readable), large enough to compress well.
pub const CHUNK_BYTES: u64 = 256 * 1024;

/// One message to record: its channel, when the tap received it, and its content.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Record {
    /// The channel.
    pub channel: Channel,
    /// Receive time, ns since the Unix epoch (the MCAP log time).
    pub time_ns: u64,
    /// Send time, ns since the Unix epoch, from the message's own stamp (the MCAP publish
    /// time; 0: not stamped, the receive time stands in).
    pub sent_ns: u64,
    /// The message.
    pub body: Body,
}

impl Body {
    /// The bytes as recorded.
    pub fn bytes(&self) -> Cow<'_, [u8]> {
        match self {
            Body::Encoded(b) => Cow::Borrowed(b),
            Body::Task(m) => Cow::Owned(fixed_json(m)),
            Body::Request(m) => Cow::Owned(fixed_json(m)),
            Body::Control(m) => Cow::Owned(fixed_json(m)),
            Body::Heartbeat(m) => Cow::Owned(fixed_json(m)),
        }
    }
}

impl Record {
    /// A fixed-size message (JSON in the file).
    pub fn fixed<M: JsonMessage>(msg: &M, time_ns: u64) -> Self {
        Record {
            channel: M::CHANNEL,
            time_ns,
            sent_ns: msg.stamp().sent_unix_ns,
            body: msg.body(),
        }
    }

    /// A `[f64]` message, as header + little-endian f64.
    pub fn slice(channel: Channel, header: &Header, payload: &[f64], time_ns: u64) -> Self {
        Record {
            channel,
            time_ns,
            sent_ns: header.sent_unix_ns,
            body: Body::Encoded(encode_slice(header, payload)),
        }
    }
}

/// Writes a run's messages into an MCAP file.
pub struct Recorder<W: Write + Seek> {
    writer: mcap::Writer<W>,
    /// The MCAP channel id and the next sequence number of each channel.
    channels: BTreeMap<Channel, (u16, u32)>,
    /// Names the file in errors.
    name: String,
}

impl<W: Write + Seek> Recorder<W> {
    /// Starts an MCAP file on `w` (`name` names it in errors) with one channel per entry of
    /// `channels`, each with its schema; topics are the service names `smtgps/<run>/<channel>`.
    pub fn new(w: W, name: &str, run: &RunName, channels: &[Channel]) -> Result<Self, TapError> {
        let err = |e| TapError::mcap(name, e);
        let mut writer = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            // Compress on the writer's thread only: the machine's cores are the job's.
            .compression_threads(0)
            .chunk_size(Some(CHUNK_BYTES))
            .profile("smtgps")
            .library(format!(
                "smtgps tap {} (mcap-rust {})",
                env!("CARGO_PKG_VERSION"),
                mcap::VERSION
            ))
            .create(w)
            .map_err(err)?;
        let mut ids = BTreeMap::new();
        for &channel in channels {
            let schema = channel_schema(channel);
            let schema_id = writer
                .add_schema(schema.name, schema.encoding, &schema.data)
                .map_err(err)?;
            let mut metadata = BTreeMap::new();
            metadata.insert("run".to_string(), run.to_string());
            metadata.insert("channel".to_string(), channel.name().to_string());
            let class = match channel.payload() {
                PayloadClass::Fixed => "fixed",
                PayloadClass::Slice => "slice",
            };
            metadata.insert("payload".to_string(), class.to_string());
            let topic = run.service_name(channel);
            let id = writer
                .add_channel(schema_id, &topic, schema.message_encoding, &metadata)
                .map_err(err)?;
            ids.insert(channel, (id, 0));
        }
        Ok(Recorder {
            writer,
            channels: ids,
            name: name.to_string(),
        })
    }

    /// Writes `record` on its channel (log time = its receive time, publish time = its send
    /// time, the receive time where the message has none; sequence = its index on the
    /// channel). A channel the recorder was not made with is an error.
    pub fn write(&mut self, record: &Record) -> Result<(), TapError> {
        let Some((id, seq)) = self.channels.get_mut(&record.channel) else {
            return Err(TapError::Internal(format!(
                "the recorder of {} has no channel `{}`",
                self.name, record.channel
            )));
        };
        let header = mcap::records::MessageHeader {
            channel_id: *id,
            sequence: *seq,
            log_time: record.time_ns,
            publish_time: if record.sent_ns > 0 {
                record.sent_ns
            } else {
                record.time_ns
            },
        };
        *seq = seq.wrapping_add(1);
        self.writer
            .write_to_known_channel(&header, &record.body.bytes())
            .map_err(|e| TapError::mcap(&self.name, e))
    }

    /// Writes the `smtgps.tap` metadata of `summary`, the summary section and the footer, and
    /// hands back the output.
    pub fn finish(mut self, summary: &TapSummary) -> Result<W, TapError> {
        let err = |name: &str, e| TapError::mcap(name, e);
        self.writer
            .write_metadata(&Metadata {
                name: METADATA_NAME.to_string(),
                metadata: summary.metadata(),
            })
            .map_err(|e| err(&self.name, e))?;
        self.writer.finish().map_err(|e| err(&self.name, e))?;
        Ok(self.writer.into_inner())
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use std::io::Cursor;
    use std::sync::Arc;

    use super::*;
    use crate::encode::decode_slice;
    use crate::schema::{SLICE_ENCODING, SLICE_SCHEMA_ENCODING};
    use crate::stats::StopReason;
    use smtgps_shared::shape::Shape;
    use smtgps_wire::{
        Control, ControlCommand, Heartbeat, MessageKind, SCHEMA_VERSION, TaskAssignment,
        trajectory_len,
    };

    /// A stamped trajectory header of `shape`.
    fn trajectory_header(shape: Shape, sample: u32) -> Header {
        let mut h = Header::new(shape).with_task(1).with_sample(sample);
        h.schema_version = SCHEMA_VERSION;
        h.kind = MessageKind::Trajectory.as_u32();
        h.run_epoch = 99;
        h.len = trajectory_len(shape) as u64;
        h
    }

    /// An MCAP file written by the recorder: 3 trajectories, 2 heartbeats, 1 task, 1 control,
    /// on a recorder of all channels. Returns the bytes and the trajectories' payloads.
    pub(crate) fn sample_file() -> (Vec<u8>, Vec<Vec<f64>>) {
        let run = RunName::new("unit-run").unwrap();
        let mut rec = Recorder::new(Cursor::new(Vec::new()), "mem", &run, &Channel::ALL).unwrap();
        let shape = Shape::new(5, 3, 1);
        let mut payloads = Vec::new();
        let t0 = 1_700_000_000_000_000_000u64;
        rec.write(&Record::fixed(
            &TaskAssignment {
                task: 1,
                run_seed: u64::MAX,
                ..Default::default()
            },
            t0,
        ))
        .unwrap();
        for i in 0..3u32 {
            let p: Vec<f64> = (0..trajectory_len(shape))
                .map(|j| (j as f64 + 0.1) * f64::from(i + 1) / 7.0)
                .collect();
            let h = trajectory_header(shape, i);
            rec.write(&Record::slice(
                Channel::Trajectory,
                &h,
                &p,
                t0 + 1000 * u64::from(i + 1),
            ))
            .unwrap();
            payloads.push(p);
        }
        for seq in [1, 2] {
            rec.write(&Record::fixed(
                &Heartbeat {
                    seq,
                    pid: 42,
                    ..Default::default()
                },
                t0 + 5000 + seq,
            ))
            .unwrap();
        }
        rec.write(&Record::fixed(
            &Control {
                command: ControlCommand::Shutdown as u32,
                ..Default::default()
            },
            t0 + 9000,
        ))
        .unwrap();
        let mut summary = TapSummary::new("unit-run", "mem".into(), &Channel::ALL, t0);
        summary.ended_ns = t0 + 10_000;
        summary.stopped = StopReason::Interrupted;
        summary.channel_mut(Channel::Heartbeat).unwrap().lost = 3;
        summary.channel_mut(Channel::Trajectory).unwrap().recorded = 3;
        let bytes = rec.finish(&summary).unwrap().into_inner();
        (bytes, payloads)
    }

    #[test]
    fn recorded_messages_read_back_with_their_channels_schemas_times_and_values() {
        let (bytes, payloads) = sample_file();
        let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
        assert_eq!(summary.channels.len(), Channel::ALL.len());
        let stats = summary.stats.as_ref().unwrap();
        assert_eq!(stats.message_count, 7);
        assert!(stats.chunk_count >= 1);
        assert!(
            summary
                .chunk_indexes
                .iter()
                .all(|c| c.compression == "zstd"),
            "chunks are zstd-compressed"
        );
        let by_topic: BTreeMap<&str, &Arc<mcap::Channel>> = summary
            .channels
            .values()
            .map(|c| (c.topic.as_str(), c))
            .collect();
        let traj = by_topic["smtgps/unit-run/trajectory"];
        assert_eq!(traj.message_encoding, SLICE_ENCODING);
        let schema = traj.schema.as_ref().unwrap();
        assert_eq!(
            (schema.name.as_str(), schema.encoding.as_str()),
            ("smtgps.Trajectory", SLICE_SCHEMA_ENCODING)
        );
        let layout: serde_json::Value = serde_json::from_slice(&schema.data).unwrap();
        assert_eq!(layout["payload"]["parts"][0]["name"], "xs");
        let hb = by_topic["smtgps/unit-run/heartbeat"];
        assert_eq!(hb.message_encoding, "json");
        assert_eq!(hb.schema.as_ref().unwrap().encoding, "jsonschema");
        assert_eq!(stats.channel_message_counts.get(&traj.id).copied(), Some(3));

        let mut trajectories = Vec::new();
        let mut kinds = Vec::new();
        for m in mcap::MessageStream::new(&bytes).unwrap() {
            let m = m.unwrap();
            assert_eq!(m.log_time, m.publish_time);
            let name = m.channel.metadata["channel"].clone();
            kinds.push(name.clone());
            match name.as_str() {
                "trajectory" => {
                    let (h, p) = decode_slice(&m.data).unwrap();
                    assert_eq!(h.shape(), Shape::new(5, 3, 1));
                    assert_eq!(h.sample, m.sequence);
                    assert_eq!(
                        m.log_time,
                        1_700_000_000_000_000_000 + 1000 * (h.sample as u64 + 1)
                    );
                    trajectories.push(p);
                }
                "task" => {
                    let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
                    assert_eq!(v["task"], 1);
                    assert_eq!(v["run_seed"], u64::MAX.to_string());
                }
                "heartbeat" => {
                    let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
                    assert_eq!(v["pid"], 42);
                }
                "control" => {
                    let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
                    assert_eq!(v["command_name"], "shutdown");
                }
                other => panic!("no message was written on {other}"),
            }
        }
        assert_eq!(
            kinds,
            [
                "task",
                "trajectory",
                "trajectory",
                "trajectory",
                "heartbeat",
                "heartbeat",
                "control"
            ]
        );
        // The payloads come back exactly, bit for bit.
        assert_eq!(trajectories, payloads);

        let meta = &summary.metadata_indexes;
        assert_eq!(meta.len(), 1);
        assert_eq!(meta[0].name, METADATA_NAME);
        let m = mcap::read::metadata(&bytes, &meta[0]).unwrap();
        assert_eq!(m.metadata["lost"], "3");
        assert_eq!(m.metadata["stopped"], "interrupted");
    }

    #[test]
    fn the_publish_time_is_the_messages_send_time_and_the_log_time_its_receive_time() {
        use smtgps_wire::Stamp;
        let run = RunName::new("unit-run").unwrap();
        let mut rec = Recorder::new(
            Cursor::new(Vec::new()),
            "mem",
            &run,
            &[Channel::Heartbeat, Channel::Trajectory],
        )
        .unwrap();
        let sent = Heartbeat {
            stamp: Stamp {
                sent_unix_ns: 1_000,
                ..Stamp::default()
            },
            ..Heartbeat::default()
        };
        rec.write(&Record::fixed(&sent, 1_500)).unwrap();
        rec.write(&Record::fixed(&Heartbeat::default(), 2_000))
            .unwrap();
        let shape = Shape::new(1, 1, 1);
        let header = Header {
            sent_unix_ns: 2_500,
            len: trajectory_len(shape) as u64,
            ..Header::new(shape)
        };
        let payload = vec![0.5; trajectory_len(shape)];
        rec.write(&Record::slice(
            Channel::Trajectory,
            &header,
            &payload,
            3_000,
        ))
        .unwrap();
        let summary = TapSummary::new("unit-run", "mem".into(), &Channel::ALL, 0);
        let bytes = rec.finish(&summary).unwrap().into_inner();
        let times: Vec<(u64, u64)> = mcap::MessageStream::new(&bytes)
            .unwrap()
            .map(|m| m.map(|m| (m.publish_time, m.log_time)).unwrap())
            .collect();
        // An unstamped message (0) takes its receive time.
        assert_eq!(times, [(1_000, 1_500), (2_000, 2_000), (2_500, 3_000)]);
        let (h, _) = decode_slice(
            &mcap::MessageStream::new(&bytes)
                .unwrap()
                .nth(2)
                .unwrap()
                .unwrap()
                .data,
        )
        .unwrap();
        assert_eq!(h.sent_unix_ns, 2_500);
    }

    #[test]
    fn a_message_on_a_channel_the_recorder_lacks_is_refused() {
        let run = RunName::new("unit-run").unwrap();
        let mut rec =
            Recorder::new(Cursor::new(Vec::new()), "mem", &run, &[Channel::Control]).unwrap();
        let r = rec.write(&Record::fixed(&Heartbeat::default(), 1));
        assert!(matches!(r, Err(TapError::Internal(m)) if m.contains("heartbeat")));
    }
}
