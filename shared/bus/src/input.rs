//! The sensor input of a consumer (alignment, navigation filter): a subscriber per stream it
//! takes (rows of the stream table, `ldvnav_samples::STREAMS`), the time-ordered merge,
//! silence detection, and per-producer sequence accounting.

use std::time::Duration;

pub use ldvnav_samples::Sample;
use ldvnav_samples::{STREAMS, StreamKind};

use crate::catalogue::{Gps, Imu, Ldv};
use crate::merge::{StreamSpec, TimeMerge};
use crate::port::{Sub, WaitOutcome, Waiter};
use crate::wake::{Predictor, Wake};
use crate::{Bus, BusError, Delivery, monotonic_ns};

/// One stream a consumer takes, at the nominal rate its sensor sheet gives.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StreamUse {
    /// Which stream of the table.
    pub kind: StreamKind,
    /// Its nominal rate [Hz]: the merge's watermark and the live silence timeout.
    pub rate_hz: f64,
}

/// What [`SensorInput::next`] produced.
#[derive(Debug, Clone, Copy)]
pub enum Next {
    /// The next sample in processing order.
    Sample(Sample),
    /// Nothing within the wait (time to beat the heart).
    Idle,
    /// Replay finished: every producer that was seen has left and all samples are out.
    EndOfInput,
    /// SIGINT/SIGTERM.
    Stop,
}

/// Counters of the input side, for heartbeats and status, per stream of the table
/// (`[kind as usize]`; zero for a stream the consumer does not take).
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct InputStats {
    /// Samples received.
    pub received: [u64; STREAMS.len()],
    /// Samples missing by sequence number (gaps within one producer).
    pub lost: [u64; STREAMS.len()],
    /// Times a stream's producer changed (a restart or a swap: sequence numbers restart).
    pub producer_changes: [u64; STREAMS.len()],
    /// Times a stream was declared silent.
    pub silences: [u64; STREAMS.len()],
    /// Samples released out of order (they came after their stream was declared silent).
    pub out_of_order: u64,
    /// Repeats dropped: a sample of the same producer whose sequence number and stamp are both
    /// not past the last one taken (a lossless publisher re-sends a slice that missed a
    /// subscriber still attaching; the others see it twice).
    pub duplicates: [u64; STREAMS.len()],
}

impl InputStats {
    /// Samples lost over every stream.
    pub fn lost_total(&self) -> u64 {
        self.lost.iter().sum()
    }

    /// Silences over every stream.
    pub fn silences_total(&self) -> u64 {
        self.silences.iter().sum()
    }
}

#[derive(Debug, Default, Clone, Copy)]
struct Track {
    origin: Option<u128>,
    last_seq: u64,
    last_t_ns: u64,
    last_arrival_ns: u64,
    seen_publisher: bool,
}

/// A subscriber of one sensor stream, whatever its payload.
enum AnySub {
    Imu(Sub<Imu>),
    Ldv(Sub<Ldv>),
    Gps(Sub<Gps>),
}

impl AnySub {
    fn new(bus: &Bus, kind: StreamKind) -> Result<Self, BusError> {
        Ok(match kind {
            StreamKind::Imu => AnySub::Imu(Sub::new(bus)?),
            StreamKind::Ldv => AnySub::Ldv(Sub::new(bus)?),
            StreamKind::Gps => AnySub::Gps(Sub::new(bus)?),
        })
    }

    /// The next waiting sample and the producer it came from.
    fn try_recv(&self) -> Result<Option<(u128, Sample)>, BusError> {
        Ok(match self {
            AnySub::Imu(s) => s.try_recv()?.map(|r| (r.origin, Sample::Imu(r.value))),
            AnySub::Ldv(s) => s.try_recv()?.map(|r| (r.origin, Sample::Ldv(r.value))),
            AnySub::Gps(s) => s.try_recv()?.map(|r| (r.origin, Sample::Gps(r.value))),
        })
    }

    fn has_samples(&self) -> bool {
        match self {
            AnySub::Imu(s) => s.has_samples(),
            AnySub::Ldv(s) => s.has_samples(),
            AnySub::Gps(s) => s.has_samples(),
        }
    }

    fn take_events(&self) {
        match self {
            AnySub::Imu(s) => drop(s.take_events()),
            AnySub::Ldv(s) => drop(s.take_events()),
            AnySub::Gps(s) => drop(s.take_events()),
        }
    }

    fn publishers(&self) -> usize {
        match self {
            AnySub::Imu(s) => s.publishers(),
            AnySub::Ldv(s) => s.publishers(),
            AnySub::Gps(s) => s.publishers(),
        }
    }

    fn add_to(&self, w: &mut Waiter) {
        match self {
            AnySub::Imu(s) => w.add(s),
            AnySub::Ldv(s) => w.add(s),
            AnySub::Gps(s) => w.add(s),
        }
    }
}

/// One subscribed stream: its subscriber, silence timeout and sequence accounting.
struct Input {
    kind: StreamKind,
    sub: AnySub,
    silence_ns: u64,
    track: Track,
}

/// See the module documentation.
pub struct SensorInput {
    /// In the order given to [`SensorInput::new`]; merge stream `i` is `streams[i]`.
    streams: Vec<Input>,
    merge: TimeMerge<Sample>,
    waiter: Waiter,
    delivery: Delivery,
    stats: InputStats,
    stop: bool,
    /// Predictive wake-up on the IMU stream ([`crate::wake`]), live only.
    predictive: Option<Predictor>,
    /// Samples were taken by polling: their notifications still wait in the listener.
    events_pending: bool,
}

/// A live stream is declared silent after this many nominal periods without a sample, and at
/// least [`MIN_SILENCE`], so a dead LDV costs the IMU path one short stall, not one per sample.
const SILENT_AFTER_PERIODS: f64 = 5.0;
/// Of a slow stream, the time past its expected sample after which it is silent [s].
const SLOW_STREAM_SLACK_S: f64 = 0.3;
/// A producer that is only descheduled is not silent: on a 2-core machine at load 10 a process
/// waits tens of milliseconds for a core, and the 20 ms this was before declared a healthy IMU
/// stream silent, let the LDV samples behind it go first and delivered the IMU samples out of
/// order (123 in one run), enough for the beam filter to exclude a good beam. 200 ms is ten
/// times that; a producer that really died costs the other stream one 200 ms stall.
const MIN_SILENCE: Duration = Duration::from_millis(200);
/// In a lossless replay a stream is silent when its producer has gone; a hung producer is
/// given this long.
const REPLAY_SILENCE: Duration = Duration::from_secs(2);

impl SensorInput {
    /// Subscribes to `streams` (each at most once). Their rates give the watermarks and the
    /// live silence timeouts; their table ranks the order at equal stamps.
    pub fn new(bus: &Bus, streams: &[StreamUse]) -> Result<Self, BusError> {
        let mut waiter = Waiter::new();
        let silence = |rate: f64| {
            let period = 1.0 / rate.max(1e-3);
            // A slow stream (GNSS at 1 Hz) going quiet is an outage (a tunnel), not a dead
            // producer: five periods would hold every IMU sample behind its watermark for 5 s;
            // one period and a slack declares it silent 0.3 s after the fix that did not come.
            let d = Duration::from_secs_f64(
                (SILENT_AFTER_PERIODS * period).min(period + SLOW_STREAM_SLACK_S),
            );
            match bus.delivery() {
                Delivery::Live => d.max(MIN_SILENCE),
                Delivery::Lossless => REPLAY_SILENCE,
            }
            .as_nanos() as u64
        };
        let mut inputs: Vec<Input> = Vec::with_capacity(streams.len());
        let mut specs = Vec::with_capacity(streams.len());
        for u in streams {
            if inputs.iter().any(|i| i.kind == u.kind) {
                continue;
            }
            let sub = AnySub::new(bus, u.kind)?;
            sub.add_to(&mut waiter);
            let rank = u.kind.info().rank;
            specs.push(match bus.delivery() {
                Delivery::Live => StreamSpec::at_rate(rank, u.rate_hz),
                Delivery::Lossless => StreamSpec::unbounded(rank),
            });
            inputs.push(Input {
                kind: u.kind,
                sub,
                silence_ns: silence(u.rate_hz),
                // Live, a stream that never appears is silent after its timeout from now; in
                // a lossless replay it is waited for (its producer may start a little later).
                track: Track {
                    last_arrival_ns: monotonic_ns(),
                    ..Track::default()
                },
            });
        }
        Ok(Self {
            streams: inputs,
            merge: TimeMerge::new(&specs),
            waiter,
            delivery: bus.delivery(),
            stats: InputStats::default(),
            stop: false,
            predictive: None,
            events_pending: false,
        })
    }

    /// Wakes up predictively for the IMU stream (sleep until just before the next expected
    /// sample, then poll) instead of on every notification. Live delivery only; it sets this
    /// process's timer slack to 1 ns.
    pub fn set_predictive(&mut self, on: bool) {
        self.predictive = (on && self.delivery == Delivery::Live).then(|| {
            crate::wake::set_timer_slack_1ns();
            Predictor::default()
        });
    }

    /// Counters.
    pub fn stats(&self) -> InputStats {
        InputStats {
            out_of_order: self.merge.stats().out_of_order,
            ..self.stats
        }
    }

    /// The next sample in processing order, waiting up to `max_wait` for one.
    pub fn next(&mut self, bus: &Bus, max_wait: Duration) -> Result<Next, BusError> {
        let t_start = monotonic_ns();
        if self.events_pending {
            // Notifications of samples taken by polling: drained between samples, off the
            // latency path, so the listener's socket never fills up.
            self.take_events();
            self.events_pending = false;
        }
        // One clock read per sample: the arrival stamps only feed the silence timeouts, which
        // are 200 ms and more.
        let mut now = t_start;
        loop {
            if self.stop || bus.stop_requested() {
                self.stop = true;
                return Ok(Next::Stop);
            }
            self.pull(now)?;
            if let Some((_, s)) = self.merge.pop() {
                return Ok(Next::Sample(s));
            }
            now = monotonic_ns();
            self.update_silence(now);
            if let Some((_, s)) = self.merge.pop() {
                return Ok(Next::Sample(s));
            }
            if self.delivery == Delivery::Lossless && self.all_gone() {
                // Input ended: release what is held, ignoring watermarks.
                return Ok(match self.merge.drain() {
                    Some((_, s)) => Next::Sample(s),
                    None => Next::EndOfInput,
                });
            }
            let waited = Duration::from_nanos(now.saturating_sub(t_start));
            if waited >= max_wait {
                return Ok(Next::Idle);
            }
            // Sleep until a producer notifies, the caller's deadline, or a silence deadline.
            let mut wait = max_wait - waited;
            if let Some(j) = self.merge.blocked_on() {
                let s = &self.streams[j];
                let due = s.track.last_arrival_ns + s.silence_ns;
                wait = wait.min(Duration::from_nanos(due.saturating_sub(now)).max(MIN_POLL));
            }
            // Only while the IMU sample is what the merge waits for: a head held for another
            // stream (the LDV sample of the same instant) comes with its event, long before
            // the next IMU sample the predictive sleep would wait for.
            let waits_for_imu = self
                .merge
                .blocked_on()
                .is_none_or(|j| self.streams[j].kind == StreamKind::Imu);
            if let Some(p) = self.predictive.as_mut()
                && waits_for_imu
                && let Some(due) = p.next_due_ns()
                && due + crate::wake::SPIN_NS > now
                && due < now + wait.as_nanos() as u64
            {
                let streams = &self.streams;
                let wake = crate::wake::predictive_wait(due, || {
                    streams.iter().any(|s| s.sub.has_samples())
                });
                if wake != Wake::Late {
                    // Found waiting: the IMU sample's stamp will be late (`Predictor`); an
                    // LDV sample that came during the sleep says nothing about the IMU's.
                    if wake == Wake::Waiting
                        && streams
                            .iter()
                            .any(|s| s.kind == StreamKind::Imu && s.sub.has_samples())
                    {
                        p.overslept();
                    }
                    self.events_pending = true;
                    now = monotonic_ns();
                    continue;
                }
            }
            let woke = self.waiter.wait(wait);
            now = monotonic_ns();
            if woke == WaitOutcome::Interrupted {
                // A signal: the next turn checks for SIGTERM/SIGINT.
                continue;
            }
            self.take_events();
        }
    }

    fn take_events(&self) {
        for s in &self.streams {
            s.sub.take_events();
        }
    }

    /// Receives into the merge wherever it has room; `now` stamps the arrivals.
    fn pull(&mut self, now: u64) -> Result<(), BusError> {
        for i in 0..self.streams.len() {
            if !self.merge.wants(i) {
                continue;
            }
            let Some((origin, sample)) = self.streams[i].sub.try_recv()? else {
                continue;
            };
            if !self.account(i, origin, sample.seq(), sample.t_ns(), now) {
                continue;
            }
            if self.streams[i].kind == StreamKind::Imu
                && let Some(p) = self.predictive.as_mut()
            {
                p.arrived(now);
            }
            // `wants` held: the merge has room for it.
            let offered = self.merge.offer(i, sample.t_ns(), sample);
            debug_assert!(offered.is_ok());
        }
        Ok(())
    }

    /// Sequence accounting keyed on the producer: numbers restart with every publisher.
    /// False for a repeat of what this producer already delivered (dropped, counted): both
    /// its sequence number and its stamp not past the last taken. A producer behind a bridge
    /// that restarts under the bridge's one publisher starts its numbers again but stamps the
    /// present, so it is not taken for a repeat.
    fn account(&mut self, i: usize, origin: u128, seq: u64, t_ns: u64, now: u64) -> bool {
        let k = self.streams[i].kind as usize;
        let t = &mut self.streams[i].track;
        t.last_arrival_ns = now;
        t.seen_publisher = true;
        if t.origin == Some(origin) && seq <= t.last_seq && t_ns <= t.last_t_ns {
            self.stats.duplicates[k] += 1;
            return false;
        }
        self.stats.received[k] += 1;
        if t.origin != Some(origin) {
            if t.origin.is_some() {
                self.stats.producer_changes[k] += 1;
            }
            t.origin = Some(origin);
        } else if seq > t.last_seq + 1 {
            self.stats.lost[k] += seq - t.last_seq - 1;
        }
        t.last_seq = seq;
        t.last_t_ns = t_ns;
        true
    }

    fn update_silence(&mut self, now: u64) {
        for j in 0..self.streams.len() {
            let n_pub = self.streams[j].sub.publishers();
            let s = &mut self.streams[j];
            if n_pub > 0 {
                s.track.seen_publisher = true;
            }
            if !self.merge.wants(j) || self.merge.is_silent(j) {
                continue;
            }
            let gone = self.delivery == Delivery::Lossless && s.track.seen_publisher && n_pub == 0;
            let waited_ns = now.saturating_sub(s.track.last_arrival_ns);
            let quiet = (self.delivery == Delivery::Live || s.track.seen_publisher)
                && waited_ns > s.silence_ns;
            if gone || quiet {
                self.merge.set_silent(j, true);
                self.stats.silences[s.kind as usize] += 1;
            }
        }
    }

    fn all_gone(&self) -> bool {
        self.streams
            .iter()
            .all(|s| s.track.seen_publisher && s.sub.publishers() == 0 && !s.sub.has_samples())
    }
}

/// Shortest sleep before re-checking a silence deadline.
const MIN_POLL: Duration = Duration::from_micros(200);
