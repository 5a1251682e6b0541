//! `smtgps mcap info FILE`: an MCAP file's channels, message counts, time span, and the counts
//! of the `smtgps.tap` metadata record (lost, rejected), read from the file's summary section;
//! a file without one (a tap killed with SIGKILL, or a file cut short) is read from start to end
//! instead, as far as it goes.

use std::collections::BTreeMap;
use std::path::Path;

use mcap::read::{ChunkFlattener, Options};
use mcap::records::Record as McapRecord;

use crate::error::TapError;
use crate::stats::METADATA_NAME;

/// One channel of a file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChannelInfo {
    /// The MCAP channel id.
    pub id: u16,
    /// The topic.
    pub topic: String,
    /// The message encoding.
    pub message_encoding: String,
    /// The schema's name and encoding ("" for none).
    pub schema: (String, String),
    /// Messages on it.
    pub messages: u64,
}

/// What `smtgps mcap info` tells of a file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct McapInfo {
    /// The file's size in bytes.
    pub bytes: u64,
    /// The header's profile and library.
    pub profile: String,
    /// The writing library.
    pub library: String,
    /// The channels, by id.
    pub channels: Vec<ChannelInfo>,
    /// All messages.
    pub messages: u64,
    /// The earliest and latest log time (ns since the Unix epoch); None without messages.
    pub span: Option<(u64, u64)>,
    /// Chunks and their compression (from the summary).
    pub chunks: Option<(u64, String)>,
    /// Whether the file has its summary section (a tap that finished wrote one); when not,
    /// the reason the linear read stopped, if it stopped early.
    pub summary: Result<(), Option<String>>,
    /// The metadata records, by name.
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
}

impl McapInfo {
    /// The `smtgps.tap` record's `key`, if there is one.
    pub fn tap_value(&self, key: &str) -> Option<&str> {
        self.metadata
            .get(METADATA_NAME)
            .and_then(|m| m.get(key))
            .map(String::as_str)
    }

    /// The lines `smtgps mcap info` prints.
    pub fn text(&self, name: &str) -> String {
        let mut s = format!("file:      {name} ({})\n", size_text(self.bytes));
        if !self.profile.is_empty() || !self.library.is_empty() {
            s.push_str(&format!(
                "written:   profile '{}', by {}\n",
                self.profile, self.library
            ));
        }
        match (&self.summary, &self.chunks) {
            (Ok(()), Some((n, compression))) => s.push_str(&format!(
                "summary:   yes; {n} chunk(s), compression {}\n",
                if compression.is_empty() {
                    "none"
                } else {
                    compression
                }
            )),
            (Ok(()), None) => s.push_str("summary:   yes\n"),
            (Err(why), _) => s.push_str(&format!(
                "summary:   none (the writer did not finish: killed?); counted by reading the \
                 file{}\n",
                why.as_ref()
                    .map(|w| format!(" up to where it breaks off ({w})"))
                    .unwrap_or_default()
            )),
        }
        s.push_str(&format!("messages:  {}\n", self.messages));
        if let Some((a, b)) = self.span {
            s.push_str(&format!(
                "time span: {} .. {} ({:.3} s)\n",
                utc_text(a),
                utc_text(b),
                b.saturating_sub(a) as f64 * 1e-9
            ));
        }
        if let Some(run) = self.tap_value("run") {
            s.push_str(&format!(
                "run:       {run} (stopped: {})\n",
                self.tap_value("stopped").unwrap_or("?")
            ));
            s.push_str(&format!(
                "lost:      {} (heartbeat gaps, unanswered rollouts); queue found full {} time(s) (older messages may \
                 be lost); rejected {}\n",
                self.tap_value("lost").unwrap_or("?"),
                self.tap_value("queue_full").unwrap_or("?"),
                self.tap_value("rejected").unwrap_or("?")
            ));
        } else if self.summary.is_err() {
            s.push_str("lost:      unknown (no smtgps.tap metadata: the tap did not finish)\n");
        }
        let width = self
            .channels
            .iter()
            .map(|c| c.topic.len())
            .max()
            .unwrap_or(5)
            .max(5);
        s.push_str(&format!(
            "channels:  {}\n  {:<width$}  {:>8}  {:<20}  schema\n",
            self.channels.len(),
            "topic",
            "messages",
            "encoding"
        ));
        for c in &self.channels {
            let schema = if c.schema.0.is_empty() {
                "none".to_string()
            } else {
                format!("{} ({})", c.schema.0, c.schema.1)
            };
            s.push_str(&format!(
                "  {:<width$}  {:>8}  {:<20}  {schema}\n",
                c.topic, c.messages, c.message_encoding
            ));
        }
        s
    }
}

/// `n` bytes as B, KiB or MiB.
fn size_text(n: u64) -> String {
    match n {
        n if n < 1024 => format!("{n} B"),
        n if n < 1024 * 1024 => format!("{:.1} KiB", n as f64 / 1024.0),
        n => format!("{:.1} MiB", n as f64 / (1024.0 * 1024.0)),
    }
}

/// ns since the Unix epoch as `YYYY-MM-DD hh:mm:ss.mmm UTC`.
pub fn utc_text(ns: u64) -> String {
    let secs = ns / 1_000_000_000;
    let ms = (ns / 1_000_000) % 1000;
    let (days, rem) = (secs / 86_400, secs % 86_400);
    // Civil date from days since 1970-01-01 (H. Hinnant's algorithm), for days ≥ 0.
    let z = days + 719_468;
    let era = z / 146_097;
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + u64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02} {:02}:{:02}:{:02}.{ms:03} UTC",
        rem / 3600,
        (rem / 60) % 60,
        rem % 60
    )
}

/// Reads and summarises the MCAP file at `path`.
pub fn info_file(path: &Path) -> Result<McapInfo, TapError> {
    let bytes = std::fs::read(path).map_err(|e| TapError::io(path.display(), e))?;
    info(&bytes, &path.display().to_string())
}

/// Summarises an MCAP file held in `bytes` (`name` names it in errors).
pub fn info(bytes: &[u8], name: &str) -> Result<McapInfo, TapError> {
    if !bytes.starts_with(mcap::MAGIC) {
        return Err(TapError::NotMcap {
            path: name.to_string(),
            why: "it does not start with the MCAP magic bytes".to_string(),
        });
    }
    match mcap::Summary::read(bytes) {
        Ok(Some(summary)) if summary.stats.is_some() => from_summary(bytes, name, &summary),
        _ => scan(bytes, name),
    }
}

/// The header record's profile and library.
fn header(bytes: &[u8]) -> (String, String) {
    let first = mcap::read::LinearReader::new_with_options(bytes, Options::IgnoreEndMagic.into())
        .ok()
        .and_then(|mut r| r.next());
    match first {
        Some(Ok(McapRecord::Header(h))) => (h.profile, h.library),
        _ => (String::new(), String::new()),
    }
}

fn from_summary(bytes: &[u8], name: &str, summary: &mcap::Summary) -> Result<McapInfo, TapError> {
    let stats = summary.stats.clone().unwrap_or_default();
    let mut channels: Vec<ChannelInfo> = summary
        .channels
        .values()
        .map(|c| ChannelInfo {
            id: c.id,
            topic: c.topic.clone(),
            message_encoding: c.message_encoding.clone(),
            schema: c
                .schema
                .as_ref()
                .map(|s| (s.name.clone(), s.encoding.clone()))
                .unwrap_or_default(),
            messages: stats
                .channel_message_counts
                .get(&c.id)
                .copied()
                .unwrap_or(0),
        })
        .collect();
    channels.sort_by_key(|c| c.id);
    let mut metadata = BTreeMap::new();
    for index in &summary.metadata_indexes {
        let m = mcap::read::metadata(bytes, index).map_err(|e| TapError::mcap(name, e))?;
        metadata.insert(m.name, m.metadata);
    }
    let compression = summary
        .chunk_indexes
        .first()
        .map(|c| c.compression.clone())
        .unwrap_or_default();
    let (profile, library) = header(bytes);
    Ok(McapInfo {
        bytes: bytes.len() as u64,
        profile,
        library,
        channels,
        messages: stats.message_count,
        span: (stats.message_count > 0)
            .then_some((stats.message_start_time, stats.message_end_time)),
        chunks: Some((u64::from(stats.chunk_count), compression)),
        summary: Ok(()),
        metadata,
    })
}

/// Reads every record from the start, as far as the file goes.
fn scan(bytes: &[u8], name: &str) -> Result<McapInfo, TapError> {
    let mut channels: BTreeMap<u16, ChannelInfo> = BTreeMap::new();
    let mut schemas: BTreeMap<u16, (String, String)> = BTreeMap::new();
    let mut metadata = BTreeMap::new();
    let mut messages = 0;
    let mut span: Option<(u64, u64)> = None;
    let mut broke_off = None;
    let mut finished = false;
    let reader =
        ChunkFlattener::new_with_options(bytes, Options::IgnoreEndMagic.into()).map_err(|e| {
            TapError::NotMcap {
                path: name.to_string(),
                why: e.to_string(),
            }
        })?;
    for record in reader {
        match record {
            Ok(McapRecord::Schema { header, .. }) => {
                schemas.insert(header.id, (header.name, header.encoding));
            }
            Ok(McapRecord::Channel(c)) => {
                let schema = schemas.get(&c.schema_id).cloned().unwrap_or_default();
                channels.entry(c.id).or_insert(ChannelInfo {
                    id: c.id,
                    topic: c.topic,
                    message_encoding: c.message_encoding,
                    schema,
                    messages: 0,
                });
            }
            Ok(McapRecord::Message { header, .. }) => {
                messages += 1;
                if let Some(c) = channels.get_mut(&header.channel_id) {
                    c.messages += 1;
                }
                let t = header.log_time;
                span = Some(span.map_or((t, t), |(a, b)| (a.min(t), b.max(t))));
            }
            Ok(McapRecord::Metadata(m)) => {
                metadata.insert(m.name, m.metadata);
            }
            Ok(McapRecord::Footer(_)) => finished = true,
            Ok(_) => {}
            Err(e) => {
                broke_off = Some(e.to_string());
                break;
            }
        }
    }
    let (profile, library) = header(bytes);
    Ok(McapInfo {
        bytes: bytes.len() as u64,
        profile,
        library,
        channels: channels.into_values().collect(),
        messages,
        span,
        chunks: None,
        summary: if finished { Ok(()) } else { Err(broke_off) },
        metadata,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::record::tests::sample_file;

    #[test]
    fn info_counts_channels_messages_and_time_span_and_reports_the_lost_count() {
        let (bytes, _) = sample_file();
        let i = info(&bytes, "mem.mcap").unwrap();
        assert_eq!(i.summary, Ok(()));
        assert_eq!(i.messages, 7);
        assert_eq!(i.channels.len(), 10);
        let count = |topic: &str| {
            i.channels
                .iter()
                .find(|c| c.topic == topic)
                .map(|c| c.messages)
        };
        assert_eq!(count("smtgps/unit-run/trajectory"), Some(3));
        assert_eq!(count("smtgps/unit-run/heartbeat"), Some(2));
        assert_eq!(count("smtgps/unit-run/fisher"), Some(0));
        let t0 = 1_700_000_000_000_000_000u64;
        assert_eq!(i.span, Some((t0, t0 + 9000)));
        assert_eq!(i.tap_value("lost"), Some("3"));
        assert_eq!(i.chunks.as_ref().map(|c| c.1.as_str()), Some("zstd"));
        let text = i.text("mem.mcap");
        for part in [
            "messages:  7",
            "lost:      3",
            "smtgps/unit-run/trajectory",
            "smtgps.Trajectory (smtgps-layout-json)",
            "2023-11-14 22:13:20.000 UTC",
            "(0.000 s)",
            "stopped: interrupted",
            "compression zstd",
        ] {
            assert!(text.contains(part), "{part:?} not in\n{text}");
        }
        // Reading the whole file gives the summary's counts.
        let s = scan(&bytes, "mem.mcap").unwrap();
        assert_eq!(s.summary, Ok(()));
        assert_eq!((s.messages, s.span), (i.messages, i.span));
        let counts = |x: &McapInfo| x.channels.iter().map(|c| c.messages).collect::<Vec<_>>();
        assert_eq!(counts(&s), counts(&i));
        assert_eq!(s.metadata, i.metadata);
    }

    #[test]
    fn a_file_cut_short_is_read_as_far_as_it_goes() {
        let (bytes, _) = sample_file();
        let cut = &bytes[..bytes.len() * 2 / 3];
        let i = info(cut, "cut.mcap").unwrap();
        assert!(i.summary.is_err(), "{:?}", i.summary);
        assert!(i.messages <= 7);
        assert!(i.text("cut.mcap").contains("summary:   none"));
        assert!(matches!(
            info(b"not an mcap file", "x.txt"),
            Err(TapError::NotMcap { .. })
        ));
    }

    #[test]
    fn utc_text_formats_the_unix_epoch_and_a_leap_day() {
        assert_eq!(utc_text(0), "1970-01-01 00:00:00.000 UTC");
        // 2024-02-29 12:34:56.789 UTC
        assert_eq!(
            utc_text(1_709_210_096_789_000_000),
            "2024-02-29 12:34:56.789 UTC"
        );
    }
}
