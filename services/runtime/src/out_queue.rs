//! The navigation filter's outputs on their way to the bus, in the order they were made.
//!
//! Live, they leave at a bounded rate. Why: at the hand-over the beam navigator re-navigates
//! the alignment window and emits it at once — 12 000 solutions and 6 000 statuses for the
//! smoke drive's 60 s — and a live publisher drops what a subscriber's buffer (4096, 2048)
//! cannot take: the recorder lost a third of the back-filled window. Paced at
//! [`LIVE_OUTPUT_RATE_HZ`] the burst drains in a quarter of a second while the live solutions
//! queue behind it (their order, and so every subscriber's sequence accounting, is kept).
//! Lossless sets block on the slowest subscriber anyway and send at once.

use std::collections::VecDeque;

use ldvnav_samples::{FilterStatus, NavSolution};

/// Live output rate while a backlog drains, per stream [samples/s]: well above any live rate
/// (200 Hz × a 20× replay), well below what a subscriber drains (the recorder: 2 M/s).
pub(crate) const LIVE_OUTPUT_RATE_HZ: f64 = 50_000.0;

/// Largest burst the bucket allows, per stream: a quarter of the smallest subscriber buffer.
pub(crate) const LIVE_OUTPUT_BURST: f64 = 512.0;

/// See the module documentation.
pub(crate) struct OutQueue {
    pub(crate) nav: VecDeque<NavSolution>,
    pub(crate) status: VecDeque<FilterStatus>,
    paced: bool,
    /// Samples the bucket may send now, and when it was last filled [ns].
    tokens: f64,
    filled_ns: Option<u64>,
}

impl OutQueue {
    /// A queue, `paced` (live) or not (lossless).
    pub(crate) fn new(paced: bool) -> Self {
        Self {
            nav: VecDeque::new(),
            status: VecDeque::new(),
            paced,
            tokens: LIVE_OUTPUT_BURST,
            filled_ns: None,
        }
    }

    /// How many of each stream may go out now, at most `wanted`. `now_ns` (CLOCK_MONOTONIC)
    /// is read only when the bucket cannot cover them: in steady state the queue holds one
    /// epoch's outputs, and the receive path need not pay a clock read per sample.
    pub(crate) fn budget(&mut self, wanted: usize, now_ns: impl FnOnce() -> u64) -> usize {
        if !self.paced || self.tokens >= wanted as f64 {
            return wanted;
        }
        let now = now_ns();
        // Nothing accrues before the first read; the bucket starts full anyway.
        let dt = now.saturating_sub(self.filled_ns.unwrap_or(now)) as f64 * 1e-9;
        self.filled_ns = Some(now);
        self.tokens = (self.tokens + dt * LIVE_OUTPUT_RATE_HZ).min(LIVE_OUTPUT_BURST);
        (self.tokens as usize).min(wanted)
    }

    /// `n` samples of each stream went out.
    pub(crate) fn spend(&mut self, n: usize) {
        if self.paced {
            self.tokens -= n as f64;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Unpaced (lossless) sends everything at once.
    #[test]
    fn lossless_is_not_paced() {
        let mut q = OutQueue::new(false);
        assert_eq!(q.budget(100_000, || panic!("no clock read")), 100_000);
    }

    /// Paced: a burst of the bucket's size at once, then the rate, never more than the burst
    /// however long the pause; and the clock is read only when the bucket runs short.
    #[test]
    fn live_drains_a_backlog_at_the_rate() {
        let mut q = OutQueue::new(true);
        let burst = LIVE_OUTPUT_BURST as usize;
        assert_eq!(q.budget(burst, || panic!("covered by the bucket")), burst);
        q.spend(burst);
        // Empty bucket, clock at 0: nothing yet.
        assert_eq!(q.budget(10_000, || 0), 0);
        // 4 ms later: 200 samples at 50 000/s.
        let n = q.budget(10_000, || 4_000_000);
        assert_eq!(n, (0.004 * LIVE_OUTPUT_RATE_HZ) as usize);
        q.spend(n);
        // After an hour's pause, still only the burst.
        let n = q.budget(1_000_000, || 3_600_000_000_000);
        assert_eq!(n, burst);
    }

    /// The hand-over's 12 000 back-filled solutions of the smoke drive drain in 12 000 / rate
    /// seconds of simulated clock (within one burst), in order.
    #[test]
    fn a_hand_over_burst_drains_in_a_quarter_second() {
        let mut q = OutQueue::new(true);
        for k in 0..12_000u64 {
            q.nav.push_back(NavSolution {
                seq: k,
                ..NavSolution::default()
            });
        }
        let (mut now, mut sent) = (0u64, Vec::new());
        while !q.nav.is_empty() {
            let n = q.budget(q.nav.len(), || now);
            sent.extend(q.nav.drain(..n).map(|x| x.seq));
            q.spend(n);
            now += 1_000_000; // the filter's loop, every millisecond
        }
        let drained_s = now as f64 * 1e-9;
        let ideal_s = (12_000.0 - LIVE_OUTPUT_BURST) / LIVE_OUTPUT_RATE_HZ;
        assert!(
            (drained_s - ideal_s).abs() < 2e-3,
            "{drained_s} s against {ideal_s} s"
        );
        assert!(sent.iter().copied().eq(0..12_000));
    }
}
