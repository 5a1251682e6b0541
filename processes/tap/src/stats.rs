//! What a tap counts: messages recorded, lost and rejected per channel; the summary line it
//! prints at the end and the MCAP metadata record (`smtgps.tap`) that keeps the same counts in
//! the file.
//!
//! # What "lost" can mean here
//!
//! iceoryx2 0.10 samples carry no sequence number, and a subscriber with safe overflow is not
//! told when its oldest message was dropped. So the tap counts:
//! - **lost** — heartbeats missing from a process's own `seq` (exact, for the heartbeat
//!   channel), and rollouts requested on `rollout-request` that no recorded trajectory answers
//!   (for the trajectory channel, when the tap recorded both to the run's end: the supervisor
//!   waits for every rollout it asks for; requests the tap itself missed are not counted);
//! - **queue full** — the times one of a channel's queues (iceoryx2 keeps one per publisher, told
//!   apart by a slice header's `producer` or a heartbeat's `pid`) was found holding as many
//!   messages as it can (one drain took ≥ its capacity from one publisher): only then can an older
//!   message have been dropped, so zero means none was; a non-zero count means some may have
//!   been (how many is unknown; messages of one producer from a restarted process are counted
//!   together, which can only over-report);
//! - **rejected** — messages the wire checks refused (another schema version or kind, or a length
//!   that disagrees with the header), not recorded.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;

use smtgps_wire::{Channel, FLAG_GLOBAL_POLICY, Header, Heartbeat, RolloutRequest, SCHEMA_VERSION};

/// The name of the metadata record a tap writes when it finishes.
pub const METADATA_NAME: &str = "smtgps.tap";

/// The counts of one channel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChannelStats {
    /// The channel.
    pub channel: Channel,
    /// Messages recorded.
    pub recorded: u64,
    /// Messages known lost (heartbeat sequence gaps).
    pub lost: u64,
    /// Messages the wire checks rejected.
    pub rejected: u64,
    /// Times the channel's queue was found full (older messages may have been dropped).
    pub queue_full: u64,
}

impl ChannelStats {
    /// Zero counts for `channel`.
    pub fn new(channel: Channel) -> Self {
        ChannelStats {
            channel,
            recorded: 0,
            lost: 0,
            rejected: 0,
            queue_full: 0,
        }
    }
}

/// Why a tap stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopReason {
    /// Every process of the run is gone.
    RunEnded,
    /// Ctrl-C or SIGTERM.
    Interrupted,
    /// An error stopped the recording (the tap reports it).
    Failed,
}

impl StopReason {
    /// How the summary and the metadata say it.
    pub fn text(self) -> &'static str {
        match self {
            StopReason::RunEnded => "the run ended",
            StopReason::Interrupted => "interrupted",
            StopReason::Failed => "failed",
        }
    }
}

/// What a tap did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TapSummary {
    /// The run.
    pub run: String,
    /// The MCAP file.
    pub path: PathBuf,
    /// The counts, one per recorded channel, in [`Channel::ALL`] order.
    pub channels: Vec<ChannelStats>,
    /// The run epochs seen in the messages.
    pub epochs: BTreeSet<u64>,
    /// When recording started, ns since the Unix epoch.
    pub started_ns: u64,
    /// When it ended.
    pub ended_ns: u64,
    /// Why it stopped.
    pub stopped: StopReason,
}

impl TapSummary {
    /// An empty summary of `channels`.
    pub fn new(run: &str, path: PathBuf, channels: &[Channel], started_ns: u64) -> Self {
        TapSummary {
            run: run.to_string(),
            path,
            channels: channels.iter().map(|&c| ChannelStats::new(c)).collect(),
            epochs: BTreeSet::new(),
            started_ns,
            ended_ns: started_ns,
            stopped: StopReason::RunEnded,
        }
    }

    /// The counts of `channel`, if it is recorded.
    pub fn channel_mut(&mut self, channel: Channel) -> Option<&mut ChannelStats> {
        self.channels.iter_mut().find(|s| s.channel == channel)
    }

    fn total(&self, f: impl Fn(&ChannelStats) -> u64) -> u64 {
        self.channels.iter().map(f).sum()
    }

    /// Messages recorded.
    pub fn recorded(&self) -> u64 {
        self.total(|s| s.recorded)
    }

    /// Messages known lost.
    pub fn lost(&self) -> u64 {
        self.total(|s| s.lost)
    }

    /// Messages rejected.
    pub fn rejected(&self) -> u64 {
        self.total(|s| s.rejected)
    }

    /// The channels whose queue was found full, with the count.
    fn queue_full_text(&self) -> String {
        let full: Vec<String> = self
            .channels
            .iter()
            .filter(|s| s.queue_full > 0)
            .map(|s| format!("{} ×{}", s.channel, s.queue_full))
            .collect();
        if full.is_empty() {
            "none".to_string()
        } else {
            full.join(", ")
        }
    }

    /// The line `smtgps tap` prints when it ends.
    pub fn line(&self) -> String {
        format!(
            "smtgps tap: recorded {} messages of run '{}' on {} channel(s) in {:.1} s to {} \
             ({}); lost {} (heartbeat gaps, unanswered rollouts), queue full (older messages \
             may be lost) on {}, rejected {}",
            self.recorded(),
            self.run,
            self.channels.len(),
            self.ended_ns.saturating_sub(self.started_ns) as f64 * 1e-9,
            self.path.display(),
            self.stopped.text(),
            self.lost(),
            self.queue_full_text(),
            self.rejected()
        )
    }

    /// The key-value pairs of the `smtgps.tap` metadata record.
    pub fn metadata(&self) -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        let mut put = |k: &str, v: String| {
            m.insert(k.to_string(), v);
        };
        put("run", self.run.clone());
        put(
            "recorder",
            format!("smtgps tap {}", env!("CARGO_PKG_VERSION")),
        );
        put("wire_schema_version", SCHEMA_VERSION.to_string());
        let names: Vec<&str> = self.channels.iter().map(|s| s.channel.name()).collect();
        put("channels", names.join(","));
        let epochs: Vec<String> = self.epochs.iter().map(u64::to_string).collect();
        put("run_epochs", epochs.join(","));
        put("started_unix_ns", self.started_ns.to_string());
        put("ended_unix_ns", self.ended_ns.to_string());
        put("stopped", self.stopped.text().to_string());
        put("recorded", self.recorded().to_string());
        put("lost", self.lost().to_string());
        put("rejected", self.rejected().to_string());
        put("queue_full", self.total(|s| s.queue_full).to_string());
        put(
            "lost_note",
            "lost: heartbeats missing from a process's seq, and (when the tap recorded \
             rollout-request and trajectory to the run's end) requested rollouts no recorded \
             trajectory answers; queue_full: times a publisher's queue was found full, when \
             older messages may have been dropped (iceoryx2 samples carry no sequence number); \
             rejected: refused by the wire checks"
                .to_string(),
        );
        for s in &self.channels {
            let c = s.channel.name();
            put(&format!("{c}.recorded"), s.recorded.to_string());
            put(&format!("{c}.lost"), s.lost.to_string());
            put(&format!("{c}.rejected"), s.rejected.to_string());
            put(&format!("{c}.queue_full"), s.queue_full.to_string());
        }
        m
    }
}

/// A rollout's identity: (task, iteration, sample, condition, flags without
/// `FLAG_GLOBAL_POLICY`, which the sampler adds for global-policy rollouts).
type RolloutKey = (u32, u32, u32, u32, u32);

/// The longest sample range of one request the ledger takes (a foreign message cannot make it
/// allocate without bound).
const MAX_REQUEST_RANGE: u32 = 1 << 16;

/// Rollouts asked for on `rollout-request` and the trajectories that answer them (a re-request
/// and a duplicate answer count once).
#[derive(Debug, Clone, Default)]
pub struct RolloutLedger {
    requested: BTreeSet<RolloutKey>,
    answered: BTreeSet<RolloutKey>,
}

impl RolloutLedger {
    /// Notes the rollouts `r` asks for.
    pub fn request(&mut self, r: &RolloutRequest) {
        let end = r
            .sample_end
            .min(r.sample_begin.saturating_add(MAX_REQUEST_RANGE));
        for sample in r.sample_begin..end {
            self.requested.insert((
                r.task,
                r.iteration,
                sample,
                r.condition,
                r.flags & !FLAG_GLOBAL_POLICY,
            ));
        }
    }

    /// Notes the rollout a trajectory's header answers.
    pub fn answer(&mut self, h: &Header) {
        self.answered.insert((
            h.task,
            h.iteration,
            h.sample,
            h.condition,
            h.flags & !FLAG_GLOBAL_POLICY,
        ));
    }

    /// Rollouts requested that no trajectory answered.
    pub fn unanswered(&self) -> u64 {
        self.requested.difference(&self.answered).count() as u64
    }
}

/// Heartbeats missing from each process's sequence (`Heartbeat::seq` increments by one with
/// every heartbeat a process sends).
#[derive(Debug, Clone, Default)]
pub struct HeartbeatGaps {
    last: BTreeMap<(u32, u32, u32), u64>,
}

impl HeartbeatGaps {
    /// Notes `hb`; returns how many heartbeats of its process were missed just before it. The
    /// first heartbeat seen of a process counts none (the tap may have started late).
    pub fn see(&mut self, hb: &Heartbeat) -> u64 {
        let key = (hb.pid, hb.role, hb.instance);
        let missed = match self.last.get(&key) {
            Some(&last) if hb.seq > last => hb.seq - last - 1,
            _ => 0,
        };
        self.last.insert(key, hb.seq);
        missed
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn heartbeat_gaps_count_missing_sequence_numbers_per_process() {
        let mut g = HeartbeatGaps::default();
        let hb = |pid, seq| Heartbeat {
            pid,
            seq,
            ..Default::default()
        };
        assert_eq!(g.see(&hb(1, 5)), 0, "the first seen counts none");
        assert_eq!(g.see(&hb(1, 6)), 0);
        assert_eq!(g.see(&hb(2, 1)), 0);
        assert_eq!(g.see(&hb(1, 9)), 2);
        assert_eq!(g.see(&hb(2, 2)), 0);
        // A restarted process (new pid) starts its own sequence.
        assert_eq!(g.see(&hb(3, 1)), 0);
    }

    #[test]
    fn the_ledger_counts_requested_rollouts_that_no_trajectory_answers() {
        use smtgps_shared::shape::Shape;
        use smtgps_wire::{FLAG_EVALUATION, FLAG_NOISELESS};
        let mut l = RolloutLedger::default();
        let req = |task, iteration, begin, end, flags| RolloutRequest {
            task,
            iteration,
            sample_begin: begin,
            sample_end: end,
            flags,
            ..Default::default()
        };
        l.request(&req(0, 0, 0, 5, 0));
        // A re-request of samples 3..5 counts once.
        l.request(&req(0, 0, 3, 5, 0));
        // An evaluation of the same (task, iteration, sample) is another rollout.
        l.request(&req(0, 0, 0, 1, FLAG_EVALUATION | FLAG_NOISELESS));
        assert_eq!(l.unanswered(), 6);
        let answer = |sample, flags| {
            Header::new(Shape::new(1, 1, 1))
                .with_sample(sample)
                .with_flags(flags)
        };
        for s in 0..5 {
            l.answer(&answer(s, 0));
        }
        // A duplicate answer counts once.
        l.answer(&answer(4, 0));
        assert_eq!(l.unanswered(), 1);
        // The sampler marks global-policy rollouts; the key ignores that bit.
        l.answer(&answer(
            0,
            FLAG_EVALUATION | FLAG_NOISELESS | FLAG_GLOBAL_POLICY,
        ));
        assert_eq!(l.unanswered(), 0);
        // A foreign request's range is bounded.
        l.request(&req(1, 0, 0, u32::MAX, 0));
        assert_eq!(l.unanswered(), u64::from(MAX_REQUEST_RANGE));
    }

    #[test]
    fn the_summary_line_and_metadata_carry_the_counts() {
        let mut s = TapSummary::new(
            "r1",
            PathBuf::from("r1.mcap"),
            &[Channel::Trajectory, Channel::Heartbeat],
            1_000_000_000,
        );
        s.ended_ns = 3_500_000_000;
        let t = s.channel_mut(Channel::Trajectory).unwrap();
        t.recorded = 40;
        t.queue_full = 1;
        let h = s.channel_mut(Channel::Heartbeat).unwrap();
        h.recorded = 10;
        h.lost = 2;
        h.rejected = 1;
        s.epochs.insert(77);
        let line = s.line();
        for part in [
            "recorded 50 messages",
            "'r1'",
            "2 channel(s)",
            "2.5 s",
            "r1.mcap",
            "the run ended",
            "lost 2",
            "trajectory ×1",
            "rejected 1",
        ] {
            assert!(line.contains(part), "{part:?} not in {line}");
        }
        let m = s.metadata();
        assert_eq!(m["lost"], "2");
        assert_eq!(m["recorded"], "50");
        assert_eq!(m["heartbeat.lost"], "2");
        assert_eq!(m["trajectory.queue_full"], "1");
        assert_eq!(m["channels"], "trajectory,heartbeat");
        assert_eq!(m["run_epochs"], "77");
    }
}
