//! Time-ordered merge of several sensor streams by sensor time stamp, with watermarks.
//!
//! The filter must see samples in one order — sensor time, then stream rank (IMU before LDV at
//! equal stamps) — whatever order they arrive in from different processes. The merge holds one
//! head sample per stream and releases the earliest head only when no other stream can still
//! deliver an earlier one. For a stream without a waiting sample that is known from its
//! watermark: a sensor sampling at a nominal rate never stamps two samples closer than
//! `min_interval_ns`, so its next sample is no earlier than `last + min_interval`. That lets
//! the IMU sample between two LDV samples go at once, instead of waiting up to one LDV period.
//!
//! A stream that has gone silent (its producer died or hung) must not stall the others: the
//! caller marks it [`TimeMerge::set_silent`] — from wall time in live runs, from the
//! producer's disappearance in replays — and the merge then ignores it until it delivers
//! again. This module holds no clock: the decisions depend only on the samples and those calls,
//! so a replay gives the same order every time.

/// One stream's ordering parameters.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StreamSpec {
    /// Rank at equal time stamps (lower first): `ldvnav_samples::stream_rank`.
    pub rank: u32,
    /// Smallest spacing of consecutive time stamps the sensor guarantees [ns].
    pub min_interval_ns: u64,
}

impl StreamSpec {
    /// A stream at `rate_hz` whose stamps are never closer than 98 % of the nominal period: a
    /// sensor's own clock stamps its samples to far better than 2 % of a period, and a tighter
    /// watermark lets the IMU samples between two LDV samples go at once (at 1 kHz IMU and
    /// 100 Hz LDV, half the period as the bound held every other IMU sample back by up to
    /// 5 ms).
    pub fn at_rate(rank: u32, rate_hz: f64) -> Self {
        Self {
            rank,
            min_interval_ns: (0.98e9 / rate_hz.max(1e-3)) as u64,
        }
    }

    /// A stream whose next stamp is not bounded (the merge always waits for it): for lossless
    /// replays, where waiting costs nothing and the order must not depend on the data keeping
    /// its nominal spacing.
    pub fn unbounded(rank: u32) -> Self {
        Self {
            rank,
            min_interval_ns: 0,
        }
    }
}

#[derive(Debug, Clone)]
struct Stream<T> {
    spec: StreamSpec,
    head: Option<(u64, T)>,
    last_t_ns: Option<u64>,
    silent: bool,
}

/// Counters of a merge.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct MergeStats {
    /// Samples released.
    pub released: u64,
    /// Samples released after a later sample of another stream had already gone (they arrived
    /// after their stream was declared silent, or broke their stream's watermark).
    pub out_of_order: u64,
}

/// See the module documentation.
#[derive(Debug, Clone)]
pub struct TimeMerge<T> {
    streams: Vec<Stream<T>>,
    last_key: Option<(u64, u32)>,
    stats: MergeStats,
}

impl<T> TimeMerge<T> {
    /// A merge over `specs` (stream index = position).
    pub fn new(specs: &[StreamSpec]) -> Self {
        Self {
            streams: specs
                .iter()
                .map(|&spec| Stream {
                    spec,
                    head: None,
                    last_t_ns: None,
                    silent: false,
                })
                .collect(),
            last_key: None,
            stats: MergeStats::default(),
        }
    }

    /// True when stream `i` has no waiting sample (the caller should try to receive one).
    pub fn wants(&self, i: usize) -> bool {
        self.streams[i].head.is_none()
    }

    /// Hands the merge stream `i`'s next sample. Returns it back if the stream already has a
    /// waiting sample (offer only when [`Self::wants`]). A sample revives a silent stream.
    pub fn offer(&mut self, i: usize, t_ns: u64, item: T) -> Result<(), T> {
        let s = &mut self.streams[i];
        if s.head.is_some() {
            return Err(item);
        }
        s.head = Some((t_ns, item));
        s.silent = false;
        Ok(())
    }

    /// Marks stream `i` silent (ignored while it has no sample) or not.
    pub fn set_silent(&mut self, i: usize, silent: bool) {
        self.streams[i].silent = silent;
    }

    /// True when stream `i` is marked silent.
    pub fn is_silent(&self, i: usize) -> bool {
        self.streams[i].silent
    }

    /// The stream the merge is waiting for, if a head is held back only by it (or by several:
    /// the first).
    pub fn blocked_on(&self) -> Option<usize> {
        let c = self.candidate()?;
        self.blocker(c)
    }

    /// Releases the next sample in processing order, if it is certain.
    pub fn pop(&mut self) -> Option<(usize, T)> {
        let c = self.candidate()?;
        if self.blocker(c).is_some() {
            return None;
        }
        Some(self.take(c))
    }

    /// Releases every waiting sample in order, ignoring watermarks (end of input).
    pub fn drain(&mut self) -> Option<(usize, T)> {
        let c = self.candidate()?;
        Some(self.take(c))
    }

    /// Counters.
    pub fn stats(&self) -> MergeStats {
        self.stats
    }

    fn take(&mut self, c: usize) -> (usize, T) {
        let s = &mut self.streams[c];
        let (t, item) = s.head.take().expect("candidate has a head");
        // A sample stamped before its predecessor does not move the watermark back: the
        // consumer rejects it as time going backwards, the merge just passes it on.
        s.last_t_ns = Some(s.last_t_ns.map_or(t, |l| l.max(t)));
        let key = (t, s.spec.rank);
        if self.last_key.is_some_and(|k| key < k) {
            self.stats.out_of_order += 1;
        }
        self.last_key = Some(self.last_key.map_or(key, |k| k.max(key)));
        self.stats.released += 1;
        (c, item)
    }

    fn candidate(&self) -> Option<usize> {
        self.streams
            .iter()
            .enumerate()
            .filter_map(|(i, s)| s.head.as_ref().map(|(t, _)| ((*t, s.spec.rank), i)))
            .min()
            .map(|(_, i)| i)
    }

    /// A stream without a waiting sample that may still deliver one ahead of `c`'s head.
    fn blocker(&self, c: usize) -> Option<usize> {
        let (t, _) = self.streams[c].head.as_ref()?;
        let key = (*t, self.streams[c].spec.rank);
        self.streams.iter().enumerate().position(|(j, s)| {
            if j == c || s.head.is_some() || s.silent {
                return false;
            }
            match s.last_t_ns {
                // Never seen: anything may come.
                None => true,
                // With no guaranteed spacing the stream's next sample may carry the same stamp.
                Some(last) => key >= (last + s.spec.min_interval_ns, s.spec.rank),
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn merge() -> TimeMerge<&'static str> {
        // IMU 200 Hz (rank 0), LDV 100 Hz (rank 1).
        TimeMerge::new(&[StreamSpec::at_rate(0, 200.0), StreamSpec::at_rate(1, 100.0)])
    }

    /// Whatever the arrival order, the output order is sensor time, IMU first at equal time.
    #[test]
    fn order_is_independent_of_arrival() {
        let imu: Vec<u64> = (1..=40).map(|k| k * 5 * MS).collect();
        let ldv: Vec<u64> = (1..=20).map(|k| k * 10 * MS).collect();
        let mut reference = None;
        // Arrival patterns: IMU far ahead, LDV far ahead, alternating.
        for pattern in [(8usize, 1usize), (1, 8), (1, 1), (3, 2)] {
            let mut m =
                TimeMerge::new(&[StreamSpec::at_rate(0, 200.0), StreamSpec::at_rate(1, 100.0)]);
            let (mut i, mut j) = (0, 0);
            let mut out = Vec::new();
            let mut pending_imu: Vec<u64> = Vec::new();
            let mut pending_ldv: Vec<u64> = Vec::new();
            while out.len() < imu.len() + ldv.len() {
                for _ in 0..pattern.0 {
                    if i < imu.len() {
                        pending_imu.push(imu[i]);
                        i += 1;
                    }
                }
                for _ in 0..pattern.1 {
                    if j < ldv.len() {
                        pending_ldv.push(ldv[j]);
                        j += 1;
                    }
                }
                let end = i == imu.len() && j == ldv.len();
                loop {
                    if m.wants(0) && !pending_imu.is_empty() {
                        let t = pending_imu.remove(0);
                        m.offer(0, t, t).unwrap();
                    }
                    if m.wants(1) && !pending_ldv.is_empty() {
                        let t = pending_ldv.remove(0);
                        m.offer(1, t, t).unwrap();
                    }
                    let next = if end { m.drain() } else { m.pop() };
                    match next {
                        Some((s, t)) => out.push((t, s)),
                        None => break,
                    }
                }
            }
            let mut sorted = out.clone();
            sorted.sort();
            assert_eq!(out, sorted, "pattern {pattern:?}");
            assert_eq!(m.stats().out_of_order, 0);
            match &reference {
                None => reference = Some(out),
                Some(r) => assert_eq!(&out, r, "pattern {pattern:?}"),
            }
        }
    }

    /// The IMU sample between two LDV stamps is released without waiting for the next LDV
    /// sample (watermark), the one at an LDV stamp waits for it.
    #[test]
    fn watermark_releases_between_ldv_samples() {
        let mut m = merge();
        m.offer(0, 10 * MS, "imu10").unwrap();
        assert_eq!(m.pop(), None, "LDV never seen: must wait");
        m.offer(1, 10 * MS, "ldv10").unwrap();
        assert_eq!(m.pop(), Some((0, "imu10")));
        assert_eq!(m.pop(), Some((1, "ldv10")));
        m.offer(0, 15 * MS, "imu15").unwrap();
        assert_eq!(
            m.pop(),
            Some((0, "imu15")),
            "15 ms is before LDV's next (≥ 19.8 ms)"
        );
        m.offer(0, 20 * MS, "imu20").unwrap();
        assert_eq!(m.pop(), None, "an LDV sample at 20 ms may still come");
        assert_eq!(m.blocked_on(), Some(1));
    }

    /// Unbounded streams (lossless replay) are always waited for: the order never depends on
    /// the data keeping its spacing.
    #[test]
    fn unbounded_streams_are_always_waited_for() {
        let mut m = TimeMerge::new(&[StreamSpec::unbounded(0), StreamSpec::unbounded(1)]);
        m.offer(1, 10 * MS, "ldv10").unwrap();
        m.offer(0, 10 * MS, "imu10").unwrap();
        assert_eq!(m.pop(), Some((0, "imu10")));
        assert_eq!(
            m.pop(),
            None,
            "the next IMU sample may also be stamped 10 ms"
        );
        m.offer(0, 11 * MS, "imu11").unwrap();
        assert_eq!(m.pop(), Some((1, "ldv10")));
        assert_eq!(m.pop(), None, "an LDV sample at 10 ms may still come");
    }

    /// A silent stream does not stall the others; a sample revives it.
    #[test]
    fn silent_stream_is_skipped_until_it_returns() {
        let mut m = merge();
        m.offer(1, 10 * MS, "ldv10").unwrap();
        m.offer(0, 5 * MS, "imu5").unwrap();
        assert_eq!(m.pop(), Some((0, "imu5")));
        assert_eq!(m.pop(), None);
        m.set_silent(0, true);
        assert_eq!(m.pop(), Some((1, "ldv10")));
        m.offer(0, 8 * MS, "imu8-late").unwrap();
        assert!(!m.is_silent(0));
        m.offer(1, 20 * MS, "ldv20").unwrap();
        assert_eq!(m.pop(), Some((0, "imu8-late")));
        assert_eq!(m.stats().out_of_order, 1);
    }
}
