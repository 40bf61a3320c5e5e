//! A consumer's input takes each sample of a producer once: a lossless publisher re-sends a
//! slice that missed a subscriber still attaching, and the subscribers that had it see it
//! twice. A repeat (sequence number and stamp both not past the last taken) is dropped and
//! counted; a producer that starts its numbers again but stamps the present (one restarted
//! behind a bridge's single publisher) is not a repeat, and a stamp going back with a new
//! number (a clock fault) still reaches the consumer, which rejects it itself.

use std::time::Duration;

use ldvnav_bus::catalogue::Imu;
use ldvnav_bus::input::{Next, SensorInput, StreamUse};
use ldvnav_bus::{Bus, Delivery, Domain, Pub};
use ldvnav_samples::{ImuIncrement, Sample, StreamKind};

fn imu(seq: u64, t_ms: u64) -> ImuIncrement {
    ImuIncrement {
        t_ns: t_ms * 1_000_000,
        seq,
        ..ImuIncrement::default()
    }
}

#[test]
fn repeats_are_dropped_and_counted_restarts_and_clock_faults_pass() {
    let d = Domain::unique("repeats");
    let r = std::panic::catch_unwind(|| {
        let bus = Bus::open("t", &d, Delivery::Lossless).expect("bus");
        let mut input = SensorInput::new(
            &bus,
            &[StreamUse {
                kind: StreamKind::Imu,
                rate_hz: 200.0,
            }],
        )
        .expect("input");
        let mut publ = Pub::<Imu>::new(&bus).expect("pub");
        let sent = [
            imu(0, 5),
            imu(1, 10),
            imu(2, 15),
            imu(1, 10), // a repeated slice: dropped
            imu(2, 15), // dropped
            imu(3, 20),
            imu(0, 25), // numbers start again, the stamp moves on: taken
            imu(1, 22), // a new number with an earlier stamp: passed on
        ];
        for s in &sent {
            publ.send(s).expect("send");
        }
        publ.notify_pending().expect("notify");
        let mut got = Vec::new();
        for _ in 0..50 {
            match input.next(&bus, Duration::from_millis(100)).expect("next") {
                Next::Sample(Sample::Imu(s)) => got.push((s.seq, s.t_ns / 1_000_000)),
                Next::Sample(_) => unreachable!("only IMU"),
                Next::EndOfInput | Next::Stop => panic!("ended with the producer still there"),
                Next::Idle if got.len() >= 6 => break,
                Next::Idle => {}
            }
        }
        // The producer leaves: its stream ends, with nothing more in it.
        drop(publ);
        let end = (0..50)
            .map(|_| input.next(&bus, Duration::from_millis(100)).expect("next"))
            .find(|n| !matches!(n, Next::Idle));
        assert!(matches!(end, Some(Next::EndOfInput)), "{end:?}");
        // In arrival order (one stream is not re-sorted: the consumer judges a stamp going
        // back); the repeats never come out.
        assert_eq!(
            got,
            vec![(0, 5), (1, 10), (2, 15), (3, 20), (0, 25), (1, 22)],
            "{:?}",
            input.stats()
        );
        let st = input.stats();
        let k = StreamKind::Imu as usize;
        assert_eq!(st.duplicates[k], 2, "{st:?}");
        assert_eq!(st.received[k], 6, "{st:?}");
    });
    d.remove_leftovers();
    if let Err(p) = r {
        std::panic::resume_unwind(p);
    }
}
