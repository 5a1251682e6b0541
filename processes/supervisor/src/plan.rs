//! The supervisor's bookkeeping, free of I/O: how a batch of rollouts is split among the live
//! samplers, which results are in, and which must be requested again.

use std::collections::BTreeMap;
use std::ops::Range;
use std::time::{Duration, Instant};

use smtgps_outputs::results::Outcome;
use smtgps_wire::{ControllerKind, RolloutRequest};

/// Splits `samples` into one contiguous share per sampler (sizes differ by at most one; empty
/// shares are left out).
pub fn split(samples: Range<u32>, samplers: &[u32]) -> Vec<(u32, Range<u32>)> {
    let n = samples.end.saturating_sub(samples.start) as usize;
    let k = samplers.len();
    if n == 0 || k == 0 {
        return Vec::new();
    }
    let mut out = Vec::new();
    let mut begin = samples.start;
    for (i, &s) in samplers.iter().enumerate() {
        let len = (n / k + usize::from(i < n % k)) as u32;
        if len > 0 {
            out.push((s, begin..begin + len));
            begin += len;
        }
    }
    out
}

#[derive(Debug, Clone)]
struct Entry {
    condition: u32,
    sampler: u32,
    sent: Instant,
    outcome: Option<Outcome>,
    /// To be sent (first time, or again for a stage's consumers).
    queued: bool,
    /// Sent and not answered since.
    awaiting: bool,
}

/// Rollouts in flight at most: half a trajectory subscriber's queue, so that a consumer that
/// falls a little behind does not lose the oldest (iceoryx2's safe overflow).
pub fn window() -> usize {
    (smtgps_wire::Channel::Trajectory.limits().subscriber_buffer / 2).max(1)
}

/// One batch of rollouts the supervisor waits for: (task, iteration), the controller kind and
/// flags, and per sample index its condition, where it was sent, when, and its outcome.
#[derive(Debug, Clone)]
pub struct Batch {
    /// Task index.
    pub task: u32,
    /// Iteration.
    pub iteration: u32,
    /// Local controller or global policy.
    pub kind: ControllerKind,
    /// `FLAG_*` bits of the requests.
    pub flags: u32,
    entries: BTreeMap<u32, Entry>,
    /// When the batch was first requested.
    pub started: Instant,
}

impl Batch {
    /// A batch of `samples`, each with its condition.
    pub fn new(
        task: u32,
        iteration: u32,
        kind: ControllerKind,
        flags: u32,
        samples: impl IntoIterator<Item = (u32, u32)>,
        now: Instant,
    ) -> Self {
        let entries = samples
            .into_iter()
            .map(|(s, condition)| {
                (
                    s,
                    Entry {
                        condition,
                        sampler: u32::MAX,
                        sent: now,
                        outcome: None,
                        queued: true,
                        awaiting: false,
                    },
                )
            })
            .collect();
        Batch {
            task,
            iteration,
            kind,
            flags,
            entries,
            started: now,
        }
    }

    fn request(&self, sampler: u32, samples: Range<u32>, condition: u32) -> RolloutRequest {
        RolloutRequest {
            task: self.task,
            iteration: self.iteration,
            condition,
            sample_begin: samples.start,
            sample_end: samples.end,
            controller: self.kind as u32,
            sampler,
            flags: self.flags,
            ..Default::default()
        }
    }

    /// Requests for the given samples, split among `samplers` (contiguous runs of one
    /// condition), marking them sent at `now`.
    fn requests_for(
        &mut self,
        wanted: &[u32],
        samplers: &[u32],
        now: Instant,
    ) -> Vec<RolloutRequest> {
        // Runs of consecutive sample indices with one condition.
        let mut runs: Vec<(Range<u32>, u32)> = Vec::new();
        for &s in wanted {
            let Some(e) = self.entries.get(&s) else {
                continue;
            };
            match runs.last_mut() {
                Some((r, c)) if r.end == s && *c == e.condition => r.end = s + 1,
                _ => runs.push((s..s + 1, e.condition)),
            }
        }
        let mut out = Vec::new();
        for (run, condition) in runs {
            let shares = if run.len() == 1 {
                // A single rollout (a window's refill as results come in) goes to the sampler
                // with the fewest rollouts in flight, the first of them on ties: always the first
                // one would leave the others idle once the window is full.
                vec![(self.least_loaded(samplers), run)]
            } else {
                split(run, samplers)
            };
            for (sampler, r) in shares {
                for s in r.clone() {
                    if let Some(e) = self.entries.get_mut(&s) {
                        e.sampler = sampler;
                        e.sent = now;
                        e.queued = false;
                        e.awaiting = true;
                    }
                }
                out.push(self.request(sampler, r, condition));
            }
        }
        out
    }

    /// The sampler of `samplers` with the fewest rollouts in flight (the first on ties).
    fn least_loaded(&self, samplers: &[u32]) -> u32 {
        let load = |s: u32| {
            self.entries
                .values()
                .filter(|e| e.awaiting && e.sampler == s)
                .count()
        };
        samplers
            .iter()
            .copied()
            .min_by_key(|&s| load(s))
            .unwrap_or(samplers[0])
    }

    /// Requests for queued samples, in sample order, so that at most `window` are in flight,
    /// split among `samplers`.
    pub fn top_up(&mut self, samplers: &[u32], window: usize, now: Instant) -> Vec<RolloutRequest> {
        if samplers.is_empty() {
            return Vec::new();
        }
        let in_flight = self.entries.values().filter(|e| e.awaiting).count();
        let free = window.saturating_sub(in_flight);
        let next: Vec<u32> = self
            .entries
            .iter()
            .filter(|(_, e)| e.queued)
            .map(|(s, _)| *s)
            .take(free)
            .collect();
        self.requests_for(&next, samplers, now)
    }

    /// Samples sent and not yet answered.
    pub fn in_flight(&self) -> usize {
        self.entries.values().filter(|e| e.awaiting).count()
    }

    /// Restarts the timeout of every request in flight at `now` (its answer cannot come yet).
    pub fn hold(&mut self, now: Instant) {
        for e in self.entries.values_mut().filter(|e| e.awaiting) {
            e.sent = now;
        }
    }

    /// Requests again what has not come in `timeout` (or was sent to a sampler not in
    /// `samplers`, e.g. one that died), spread over the live `samplers`.
    pub fn rerequests(
        &mut self,
        samplers: &[u32],
        timeout: Duration,
        now: Instant,
    ) -> Vec<RolloutRequest> {
        if samplers.is_empty() {
            return Vec::new();
        }
        let due: Vec<u32> = self
            .entries
            .iter()
            .filter(|(_, e)| {
                e.awaiting
                    && (now.duration_since(e.sent) >= timeout || !samplers.contains(&e.sampler))
            })
            .map(|(s, _)| *s)
            .collect();
        if due.is_empty() {
            return Vec::new();
        }
        // Rotate the samplers so a re-request prefers another sampler than the first time.
        let mut rotated = samplers.to_vec();
        rotated.rotate_left(1 % samplers.len());
        self.requests_for(&due, &rotated, now)
    }

    /// The batch as already delivered (nothing queued, nothing awaited): the inputs of a stage
    /// whose samples went out as part of another batch.
    pub fn settled(mut self) -> Self {
        for e in self.entries.values_mut() {
            e.queued = false;
            e.awaiting = false;
        }
        self
    }

    /// Queues every sample again (a stage's consumers may have missed some); [`top_up`]
    /// sends them, a window at a time.
    ///
    /// [`top_up`]: Batch::top_up
    pub fn resend_all(&mut self) {
        for e in self.entries.values_mut() {
            e.queued = true;
            e.awaiting = false;
        }
    }

    /// Records a result; false if it is not of this batch or a duplicate. A result is of this
    /// batch when its task, iteration, evaluation flag and controller (local or global) are.
    pub fn record(
        &mut self,
        task: u32,
        iteration: u32,
        sample: u32,
        flags: u32,
        outcome: Outcome,
    ) -> bool {
        let eval = smtgps_wire::FLAG_EVALUATION;
        let global = smtgps_wire::FLAG_GLOBAL_POLICY;
        let want = (self.flags & eval)
            | if self.kind == ControllerKind::Global {
                global
            } else {
                0
            };
        if task != self.task || iteration != self.iteration || (flags & (eval | global)) != want {
            return false;
        }
        match self.entries.get_mut(&sample) {
            Some(e) => {
                e.awaiting = false;
                if e.outcome.is_none() {
                    e.outcome = Some(outcome);
                    true
                } else {
                    false
                }
            }
            None => false,
        }
    }

    /// Whether every result is in.
    pub fn is_complete(&self) -> bool {
        self.entries.values().all(|e| e.outcome.is_some())
    }

    /// Results in.
    pub fn received(&self) -> usize {
        self.entries
            .values()
            .filter(|e| e.outcome.is_some())
            .count()
    }

    /// Samples in the batch.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// True for an empty batch.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// The outcomes in sample order (None where missing).
    pub fn outcomes(&self) -> Vec<(u32, u32, Option<Outcome>)> {
        self.entries
            .iter()
            .map(|(s, e)| (*s, e.condition, e.outcome))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_is_contiguous_balanced_and_complete() {
        assert_eq!(split(0..5, &[0]), vec![(0, 0..5)]);
        assert_eq!(
            split(0..5, &[0, 1, 2]),
            vec![(0, 0..2), (1, 2..4), (2, 4..5)]
        );
        assert_eq!(split(5..7, &[3, 4, 5]), vec![(3, 5..6), (4, 6..7)]);
        assert!(split(0..0, &[0]).is_empty());
        assert!(split(0..3, &[]).is_empty());
        for n in 0..20u32 {
            for k in 1..6u32 {
                let ids: Vec<u32> = (0..k).collect();
                let s = split(0..n, &ids);
                let total: u32 = s.iter().map(|(_, r)| r.len() as u32).sum();
                assert_eq!(total, n);
                for w in s.windows(2) {
                    assert_eq!(w[0].1.end, w[1].1.start);
                }
            }
        }
    }

    /// The sample indices `requests` ask for, in order.
    fn asked(requests: &[RolloutRequest]) -> Vec<u32> {
        requests
            .iter()
            .flat_map(|r| r.sample_begin..r.sample_end)
            .collect()
    }

    fn ok() -> Outcome {
        Outcome {
            cost: 1.0,
            goal_error: 0.1,
            success: true,
            held: true,
            failed: false,
            benchmark: None,
        }
    }

    #[test]
    fn re_requests_what_is_missing_after_the_timeout_or_from_a_dead_sampler() {
        let t0 = Instant::now();
        let mut b = Batch::new(1, 2, ControllerKind::Local, 0, (0..6).map(|s| (s, 3)), t0);
        let reqs = b.top_up(&[0, 1], 16, t0);
        assert_eq!(reqs.len(), 2);
        assert_eq!(
            (reqs[0].sampler, reqs[0].sample_begin, reqs[0].sample_end),
            (0, 0, 3)
        );
        assert_eq!(
            (reqs[1].sampler, reqs[1].sample_begin, reqs[1].sample_end),
            (1, 3, 6)
        );
        assert!(
            reqs.iter()
                .all(|r| r.task == 1 && r.iteration == 2 && r.condition == 3)
        );
        for s in [0, 1, 3] {
            assert!(b.record(1, 2, s, 0, ok()));
        }
        // Duplicates and strangers are ignored.
        assert!(!b.record(1, 2, 0, 0, ok()));
        assert!(!b.record(1, 3, 2, 0, ok()));
        assert!(!b.record(1, 2, 9, 0, ok()));
        let timeout = Duration::from_millis(100);
        assert!(b.rerequests(&[0, 1], timeout, t0).is_empty(), "not yet due");
        // Sampler 1 died: its missing share (4, 5) goes to the live one at once.
        let r = b.rerequests(&[0], timeout, t0);
        assert_eq!(r.len(), 1);
        assert_eq!(
            (r[0].sampler, r[0].sample_begin, r[0].sample_end),
            (0, 4, 6)
        );
        // After the timeout, everything missing (2, 4, 5) is asked again.
        let later = t0 + timeout;
        let r = b.rerequests(&[0, 1], timeout, later);
        assert_eq!(asked(&r), vec![2, 4, 5]);
        for s in [2, 4, 5] {
            assert!(b.record(1, 2, s, 0, ok()));
        }
        assert!(b.is_complete());
        assert!(b.rerequests(&[0, 1], timeout, later + timeout).is_empty());
        // A stage re-send queues everything again; it goes out a window at a time.
        b.resend_all();
        let r = b.top_up(&[0, 1], 4, later);
        assert_eq!(asked(&r), vec![0, 1, 2, 3]);
        assert!(b.top_up(&[0, 1], 4, later).is_empty(), "the window is full");
        assert!(
            !b.record(1, 2, 1, 0, ok()),
            "a duplicate for the supervisor"
        );
        let r = b.top_up(&[0, 1], 4, later);
        assert_eq!((r.len(), r[0].sample_begin, r[0].sample_end), (1, 4, 5));
        assert!(b.is_complete());
    }

    #[test]
    fn a_big_batch_is_sent_a_window_at_a_time() {
        let t0 = Instant::now();
        let mut b = Batch::new(0, 0, ControllerKind::Local, 0, (0..40).map(|s| (s, 0)), t0);
        let r = b.top_up(&[0, 1, 2], 16, t0);
        assert_eq!(asked(&r), (0..16).collect::<Vec<_>>());
        assert_eq!(b.in_flight(), 16);
        for s in 0..10 {
            b.record(0, 0, s, 0, ok());
        }
        let r = b.top_up(&[0, 1, 2], 16, t0);
        assert_eq!(asked(&r), (16..26).collect::<Vec<_>>());
        assert_eq!(window(), 16);
    }

    #[test]
    fn a_refill_goes_to_the_sampler_with_the_fewest_in_flight() {
        let t0 = Instant::now();
        let mut b = Batch::new(0, 0, ControllerKind::Local, 0, (0..10).map(|s| (s, 0)), t0);
        // Window 4: samples 0, 1 to sampler 0 and 2, 3 to sampler 1.
        let r = b.top_up(&[0, 1], 4, t0);
        assert_eq!(
            r.iter()
                .map(|r| (r.sampler, r.sample_begin, r.sample_end))
                .collect::<Vec<_>>(),
            vec![(0, 0, 2), (1, 2, 4)]
        );
        // Sampler 1 answers first: the refill is its.
        b.record(0, 0, 2, 0, ok());
        let r = b.top_up(&[0, 1], 4, t0);
        assert_eq!((r.len(), r[0].sampler, r[0].sample_begin), (1, 1, 4));
        // Then sampler 0 answers twice: both refills go to it, one at a time.
        b.record(0, 0, 0, 0, ok());
        let r = b.top_up(&[0, 1], 4, t0);
        assert_eq!((r[0].sampler, r[0].sample_begin), (0, 5));
        b.record(0, 0, 1, 0, ok());
        let r = b.top_up(&[0, 1], 4, t0);
        assert_eq!((r[0].sampler, r[0].sample_begin), (0, 6));
    }

    #[test]
    fn evaluation_batches_have_one_condition_per_sample() {
        let t0 = Instant::now();
        let flags = smtgps_wire::FLAG_EVALUATION | smtgps_wire::FLAG_NOISELESS;
        let mut b = Batch::new(
            2,
            0,
            ControllerKind::Global,
            flags,
            [(0, 0), (1, 1), (2, 2)],
            t0,
        );
        let reqs = b.top_up(&[0, 1], 16, t0);
        assert_eq!(reqs.len(), 3);
        assert_eq!(
            reqs.iter()
                .map(|r| (r.sampler, r.condition))
                .collect::<Vec<_>>(),
            vec![(0, 0), (1, 1), (0, 2)]
        );
        assert!(reqs.iter().all(|r| r.is_global()));
        // A training result of the same ids is not an evaluation result.
        assert!(!b.record(2, 0, 0, 0, ok()));
        // Nor is a local controller's noiseless rollout (`noiseless_success`) of the same ids.
        assert!(!b.record(2, 0, 0, flags, ok()));
        assert!(b.record(2, 0, 0, flags | smtgps_wire::FLAG_GLOBAL_POLICY, ok()));
        // And a local evaluation batch takes its own, not the global policy's.
        let mut l = Batch::new(2, 0, ControllerKind::Local, flags, [(0, 0)], t0);
        assert!(!l.record(2, 0, 0, flags | smtgps_wire::FLAG_GLOBAL_POLICY, ok()));
        assert!(l.record(2, 0, 0, flags, ok()));
    }
}
