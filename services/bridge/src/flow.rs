//! Flow control of a lossless link (a set with `delivery = "lossless"`: a replay as fast as
//! possible, split over two hosts).
//!
//! On one host a lossless producer waits for its slowest consumer (iceoryx2's
//! `RetryUntilDelivered`). Across the link the far consumers are out of its sight, and Zenoh's
//! own back-pressure is not a substitute: a blocked `put` closes the session after 5 s
//! (`wait_before_close`), and a receiving bridge that stops reading blocks Zenoh's receive
//! path for every key of that link, so one stalled stream would stall the others the far
//! time-ordered merge is waiting for. So the far bridge grants **credit** per topic:
//!
//! - the receiving bridge publishes on `ldvnav/<vehicle>/@flow/credit/<topic>` ([`Credit`])
//!   that it is ready (after its consumers subscribed), then, as it publishes into its domain,
//!   the last sample it handed over;
//! - the sending bridge keeps at most [`WINDOW`] samples of a topic unacknowledged by the
//!   slowest receiver it has heard from, and takes no more from iceoryx2 until credit comes:
//!   the samples wait in its subscriber's buffer and the producer, lossless, waits for it,
//!   exactly as it waits for a local consumer. Each topic has its own window, so one stream
//!   held up never holds the others;
//! - when a topic's producers have all left and every sample is acknowledged, the sender
//!   says so on `ldvnav/<vehicle>/@flow/end/<topic>`: the receiver drops its publisher of the
//!   topic, and the far consumers see the end of input as they would on one host.
//!
//! `@flow` is a verbatim chunk: the `*` and `**` of a back end's subscriptions never match it.

use std::collections::{HashMap, VecDeque};

/// Samples of one topic in flight (sent, not yet acknowledged by the slowest receiver): far
/// below the receiver's queue (`IN_QUEUE`), so Zenoh's receive path never waits on it; 5 s
/// of IMU at 200 Hz, a few milliseconds of a replay.
pub const WINDOW: usize = 1024;

/// A receiver acknowledges at least every this many samples (and whenever it runs dry).
pub const ACK_EVERY: u64 = 128;

/// First bytes of a credit message.
pub const CREDIT_MAGIC: [u8; 4] = *b"LDVC";
/// Its layout version.
pub const CREDIT_VERSION: u8 = 1;
/// Its size [bytes].
pub const CREDIT_LEN: usize = 48;

/// The credit key of a topic.
pub fn credit_key(vehicle: &str, topic: &str) -> String {
    format!("ldvnav/{vehicle}/@flow/credit/{topic}")
}

/// The end-of-stream key of a topic.
pub fn end_key(vehicle: &str, topic: &str) -> String {
    format!("ldvnav/{vehicle}/@flow/end/{topic}")
}

/// One credit message, little-endian: magic `LDVC` (4), version (1), 3 reserved, the
/// receiver's id (u64, random per process), how many samples it has published into its domain
/// (u64; 0: ready, nothing yet), the last one's producer id (u128) and `seq` (u64).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Credit {
    /// The receiving bridge.
    pub receiver: u64,
    /// Samples it has published (0: ready, nothing received yet).
    pub published: u64,
    /// The last published sample's producer.
    pub source: u128,
    /// Its sequence number.
    pub seq: u64,
}

impl Credit {
    /// Its bytes.
    pub fn encode(&self) -> [u8; CREDIT_LEN] {
        let mut b = [0u8; CREDIT_LEN];
        b[..4].copy_from_slice(&CREDIT_MAGIC);
        b[4] = CREDIT_VERSION;
        b[8..16].copy_from_slice(&self.receiver.to_le_bytes());
        b[16..24].copy_from_slice(&self.published.to_le_bytes());
        b[24..40].copy_from_slice(&self.source.to_le_bytes());
        b[40..48].copy_from_slice(&self.seq.to_le_bytes());
        b
    }

    /// Parses one; what is wrong is named.
    pub fn decode(b: &[u8]) -> Result<Self, String> {
        if b.len() != CREDIT_LEN {
            return Err(format!(
                "credit of {} bytes, expected {CREDIT_LEN}",
                b.len()
            ));
        }
        if b[..4] != CREDIT_MAGIC || b[4] != CREDIT_VERSION {
            return Err(format!(
                "credit header {:02x?}, expected \"LDVC\" version {CREDIT_VERSION}",
                &b[..5]
            ));
        }
        let u64_at = |i: usize| u64::from_le_bytes(b[i..i + 8].try_into().unwrap_or_default());
        Ok(Self {
            receiver: u64_at(8),
            published: u64_at(16),
            source: u128::from_le_bytes(b[24..40].try_into().unwrap_or_default()),
            seq: u64_at(40),
        })
    }
}

/// The sending side's account of one topic: what is in flight, and how far each receiver has
/// acknowledged (positions count samples sent on this topic since the bridge started).
#[derive(Debug, Default)]
pub struct OutFlow {
    /// (producer, seq) of the samples in flight, oldest first; the front is position `base`.
    inflight: VecDeque<(u128, u64)>,
    base: u64,
    /// Each receiver's position: every sample before it is acknowledged.
    acked: HashMap<u64, u64>,
    /// A producer of the topic has been seen since the last end was sent.
    pub producing: bool,
}

impl OutFlow {
    /// Takes a receiver's credit. A new receiver starts at the oldest sample in flight (it may
    /// still be waiting for it).
    pub fn credit(&mut self, c: &Credit) {
        let base = self.base;
        let pos = self.acked.entry(c.receiver).or_insert(base);
        if c.published > 0 {
            let from = pos.saturating_sub(base) as usize;
            if let Some(j) = self
                .inflight
                .iter()
                .skip(from)
                .position(|&(s, q)| (s, q) == (c.source, c.seq))
            {
                *pos = base + (from + j) as u64 + 1;
            }
        }
        // Acknowledged by every receiver: no longer in flight.
        let slowest = self.acked.values().copied().min().unwrap_or(base);
        let done = slowest.saturating_sub(base) as usize;
        self.inflight.drain(..done.min(self.inflight.len()));
        self.base = base + done as u64;
    }

    /// How many more samples may be sent now: none before a receiver has said it is ready.
    pub fn budget(&self) -> usize {
        if self.acked.is_empty() {
            0
        } else {
            WINDOW.saturating_sub(self.inflight.len())
        }
    }

    /// A sample was sent.
    pub fn sent(&mut self, source: u128, seq: u64) {
        self.inflight.push_back((source, seq));
    }

    /// Samples sent and not yet acknowledged by every receiver.
    pub fn in_flight(&self) -> usize {
        self.inflight.len()
    }

    /// Receivers heard from.
    pub fn receivers(&self) -> usize {
        self.acked.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn credit_round_trip_and_bad_bytes() {
        let c = Credit {
            receiver: 7,
            published: 12,
            source: u128::MAX - 3,
            seq: 99,
        };
        assert_eq!(Credit::decode(&c.encode()), Ok(c));
        assert!(
            Credit::decode(&c.encode()[..40])
                .unwrap_err()
                .contains("40 bytes")
        );
        let mut b = c.encode();
        b[4] = 2;
        assert!(Credit::decode(&b).unwrap_err().contains("version"));
    }

    fn ack(receiver: u64, seq: u64) -> Credit {
        Credit {
            receiver,
            published: seq + 1,
            source: 1,
            seq,
        }
    }

    /// Nothing goes before a receiver is ready; then a window, refilled as it acknowledges.
    #[test]
    fn the_window_follows_the_acknowledgements() {
        let mut f = OutFlow::default();
        assert_eq!(f.budget(), 0, "no receiver yet");
        f.credit(&Credit {
            receiver: 1,
            published: 0,
            source: 0,
            seq: 0,
        });
        assert_eq!(f.budget(), WINDOW);
        for q in 0..WINDOW as u64 {
            f.sent(1, q);
        }
        assert_eq!(f.budget(), 0, "a full window waits");
        f.credit(&ack(1, 99));
        assert_eq!((f.in_flight(), f.budget()), (WINDOW - 100, 100));
        // An acknowledgement of something no longer (or never) in flight changes nothing.
        f.credit(&ack(1, 50));
        f.credit(&ack(1, 5000));
        assert_eq!(f.in_flight(), WINDOW - 100);
        f.credit(&ack(1, WINDOW as u64 - 1));
        assert_eq!((f.in_flight(), f.budget()), (0, WINDOW));
    }

    /// Two receivers: the slower one holds the window.
    #[test]
    fn the_slowest_receiver_holds_the_window() {
        let mut f = OutFlow::default();
        for r in [1, 2] {
            f.credit(&Credit {
                receiver: r,
                published: 0,
                source: 0,
                seq: 0,
            });
        }
        for q in 0..500 {
            f.sent(1, q);
        }
        f.credit(&ack(1, 499));
        assert_eq!(f.in_flight(), 500, "receiver 2 has acknowledged nothing");
        f.credit(&ack(2, 199));
        assert_eq!(f.in_flight(), 300);
        f.credit(&ack(2, 499));
        assert_eq!((f.in_flight(), f.receivers()), (0, 2));
    }
}
