//! The lossless replay's slices ([`Pub::batching`]): every sample arrives, once, in order, as
//! single samples; a partial batch waits for `notify_pending` or the publisher's end; a live
//! set's batching publisher still sends each sample at once; and a batching producer far
//! ahead of a slow subscriber waits for it (lossless) instead of dropping.

use std::time::Duration;

use ldvnav_bus::catalogue::{Imu, REPLAY_BATCH, Topic};
use ldvnav_bus::{Bus, Delivery, Domain, Pub, Sub};
use ldvnav_samples::ImuIncrement;

fn imu(seq: u64) -> ImuIncrement {
    ImuIncrement {
        t_ns: 5_000_000 * seq,
        seq,
        ..ImuIncrement::default()
    }
}

/// Everything waiting in `sub` now, as sequence numbers.
fn drain(sub: &Sub<Imu>) -> Vec<u64> {
    let mut v = Vec::new();
    while let Some(r) = sub.try_recv().expect("receive") {
        v.push(r.value.seq);
    }
    v
}

/// Runs `body` in a fresh domain and removes the domain afterwards, pass or fail.
fn in_domain(stem: &str, body: impl FnOnce(&Domain)) {
    let d = Domain::unique(stem);
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| body(&d)));
    d.remove_leftovers();
    if let Err(p) = r {
        std::panic::resume_unwind(p);
    }
}

#[test]
fn lossless_slices_arrive_as_single_samples_in_order() {
    assert_eq!(Imu::QOS.lossless_batch, REPLAY_BATCH);
    in_domain("batch-order", |d| {
        let bus = Bus::open("t", d, Delivery::Lossless).expect("bus");
        let sub = Sub::<Imu>::new(&bus).expect("sub");
        let mut publ = Pub::<Imu>::batching(&bus).expect("pub");
        let n = 3 * REPLAY_BATCH as u64 + 8;
        for k in 0..n {
            publ.send(&imu(k)).expect("send");
        }
        // Three full slices went out; the last 8 samples wait in the batch.
        let first = drain(&sub);
        assert_eq!(first, (0..3 * REPLAY_BATCH as u64).collect::<Vec<_>>());
        assert!(!sub.has_samples());
        publ.notify_pending().expect("flush");
        assert!(sub.has_samples());
        assert_eq!(
            drain(&sub),
            (3 * REPLAY_BATCH as u64..n).collect::<Vec<_>>()
        );
        assert_eq!(publ.sent(), n);
        // Nothing is sent twice: an empty batch sends nothing.
        publ.notify_pending().expect("flush");
        assert!(drain(&sub).is_empty());
    });
}

#[test]
fn a_batching_publisher_sends_its_last_batch_when_dropped() {
    in_domain("batch-drop", |d| {
        let bus = Bus::open("t", d, Delivery::Lossless).expect("bus");
        let sub = Sub::<Imu>::new(&bus).expect("sub");
        let mut publ = Pub::<Imu>::batching(&bus).expect("pub");
        for k in 0..10 {
            publ.send(&imu(k)).expect("send");
        }
        assert!(!sub.has_samples(), "10 samples are less than a slice");
        drop(publ);
        assert_eq!(drain(&sub), (0..10).collect::<Vec<_>>());
        assert_eq!(sub.publishers(), 0);
    });
}

#[test]
fn live_sets_send_every_sample_at_once() {
    in_domain("batch-live", |d| {
        let bus = Bus::open("t", d, Delivery::Live).expect("bus");
        let sub = Sub::<Imu>::new(&bus).expect("sub");
        let mut publ = Pub::<Imu>::batching(&bus).expect("pub");
        for k in 0..5 {
            assert_eq!(
                publ.send(&imu(k)).expect("send"),
                1,
                "sample {k} reached the subscriber"
            );
            assert_eq!(drain(&sub), vec![k]);
        }
    });
}

/// The producer (its own node, on a thread) publishes 20 buffers' worth while the subscriber
/// reads slowly at first: the producer must wait (a lossless subscriber's buffer holds 8192
/// samples in 128 slices), and every sample arrives once, in order.
#[test]
fn a_producer_ahead_of_a_slow_subscriber_waits_and_loses_nothing() {
    in_domain("batch-wait", |d| {
        let bus = Bus::open("sub", d, Delivery::Lossless).expect("bus");
        let sub = Sub::<Imu>::new(&bus).expect("sub");
        let n = 20 * Imu::QOS.buffer as u64 + 17;
        let dp = d.clone();
        let producer = std::thread::spawn(move || {
            let bus = Bus::open("pub", &dp, Delivery::Lossless).expect("bus");
            let mut publ = Pub::<Imu>::batching(&bus).expect("pub");
            for k in 0..n {
                publ.send(&imu(k)).expect("send");
            }
            publ.notify_pending().expect("flush");
        });
        let mut got = Vec::with_capacity(n as usize);
        while got.len() < n as usize {
            match sub.try_recv().expect("receive") {
                Some(r) => got.push(r.value.seq),
                None => {
                    assert!(
                        !producer.is_finished() || sub.has_samples() || got.len() == n as usize,
                        "the producer ended with {} of {n} samples delivered",
                        got.len()
                    );
                    std::thread::sleep(Duration::from_millis(1));
                }
            }
            if got.len() == 1000 {
                // A consumer that stalls: the producer fills the buffer and waits for it.
                std::thread::sleep(Duration::from_millis(200));
            }
        }
        producer.join().expect("producer");
        assert!(got.iter().copied().eq(0..n), "every sample once, in order");
    });
}

/// iceoryx2 attaches a subscriber to a new publisher only when the subscriber next looks, and
/// until then a full buffer to it drops samples even for a lossless publisher: a producer
/// that appears and sends fast (a replay, or a bridge handing on a lossless link) lost a
/// contiguous block after the first buffer-full. The lossless publisher re-sends a slice that
/// missed a subscriber, so one that looks only after the producer is far ahead still gets
/// every sample, once, in order.
#[test]
fn a_lossless_subscriber_that_looks_late_loses_nothing() {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicU64, Ordering};
    in_domain("late-look", |d| {
        let bus = Bus::open("t-sub", d, Delivery::Lossless).expect("bus");
        let sub = Sub::<Imu>::new(&bus).expect("sub");
        // One sample per slice: the subscriber's lossless buffer holds this many of them.
        const N: u64 = 400;
        let sent = Arc::new(AtomicU64::new(0));
        let (dp, sent_p) = (d.clone(), sent.clone());
        let producer = std::thread::spawn(move || {
            let bus = Bus::open("t-pub", &dp, Delivery::Lossless).expect("bus");
            let mut publ = Pub::<Imu>::new(&bus).expect("pub");
            assert!(publ.wait_for_subscribers(&bus, 1, Duration::from_secs(30)));
            for k in 0..N {
                publ.send(&imu(k)).expect("send");
                sent_p.store(k + 1, Ordering::Relaxed);
            }
            publ.notify_pending().expect("flush");
        });
        // Do not look until the producer is past the buffer or has stopped making progress
        // (it waits for this subscriber now): either way it got ahead of a subscriber that
        // never looked.
        let buffer = (Imu::QOS.buffer / Imu::QOS.lossless_batch) as u64;
        let mut last = (0, std::time::Instant::now());
        loop {
            let n = sent.load(Ordering::Relaxed);
            if n >= N || n > buffer + 8 {
                break;
            }
            if n != last.0 {
                last = (n, std::time::Instant::now());
            } else if n > 0 && last.1.elapsed() > Duration::from_millis(300) {
                break;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        let mut got = Vec::new();
        let t0 = std::time::Instant::now();
        while got.len() < N as usize && t0.elapsed() < Duration::from_secs(60) {
            got.extend(drain(&sub));
            std::thread::sleep(Duration::from_millis(1));
        }
        producer.join().expect("producer");
        got.extend(drain(&sub));
        assert_eq!(got, (0..N).collect::<Vec<_>>(), "{} of {N}", got.len());
    });
}
