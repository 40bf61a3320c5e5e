//! The sensor input of a consumer (alignment, navigation filter): IMU and LDV subscribers, the
//! time-ordered merge, silence detection, and per-producer sequence accounting.

use std::time::Duration;

use ldvnav_samples::{ImuIncrement, LdvDoppler, stream_rank};

use crate::catalogue::{Imu, Ldv};
use crate::merge::{StreamSpec, TimeMerge};
use crate::port::{Sub, WaitOutcome, Waiter};
use crate::wake::Predictor;
use crate::{Bus, BusError, Delivery, monotonic_ns};

/// One merged input sample.
#[derive(Debug, Clone, Copy)]
pub enum Sample {
    /// IMU increment.
    Imu(ImuIncrement),
    /// LDV Doppler sample.
    Ldv(LdvDoppler),
}

impl Sample {
    /// Sensor time [ns].
    pub fn t_ns(&self) -> u64 {
        match self {
            Sample::Imu(s) => s.t_ns,
            Sample::Ldv(s) => s.t_ns,
        }
    }

    /// [`stream_rank`] of its stream.
    pub fn rank(&self) -> u32 {
        match self {
            Sample::Imu(_) => stream_rank::IMU,
            Sample::Ldv(_) => stream_rank::LDV,
        }
    }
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

/// Counters of the input side, for heartbeats and status.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct InputStats {
    /// Samples received per stream (IMU, LDV).
    pub received: [u64; 2],
    /// Samples missing by sequence number, per stream (gaps within one producer).
    pub lost: [u64; 2],
    /// Times a stream's producer changed (a restart or a swap: sequence numbers restart).
    pub producer_changes: [u64; 2],
    /// Times a stream was declared silent.
    pub silences: [u64; 2],
    /// Samples released out of order (they came after their stream was declared silent).
    pub out_of_order: u64,
}

#[derive(Debug, Default, Clone, Copy)]
struct Track {
    origin: Option<u128>,
    last_seq: u64,
    last_arrival_ns: u64,
    seen_publisher: bool,
}

/// See the module documentation.
pub struct SensorInput {
    imu: Sub<Imu>,
    ldv: Sub<Ldv>,
    merge: TimeMerge<Sample>,
    waiter: Waiter,
    delivery: Delivery,
    silence_ns: [u64; 2],
    track: [Track; 2],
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
    /// Subscribes to IMU and LDV. The rates give the watermarks and the live silence timeouts.
    pub fn new(bus: &Bus, imu_rate_hz: f64, ldv_rate_hz: f64) -> Result<Self, BusError> {
        let imu = Sub::<Imu>::new(bus)?;
        let ldv = Sub::<Ldv>::new(bus)?;
        let mut waiter = Waiter::new();
        waiter.add(&imu);
        waiter.add(&ldv);
        let silence = |rate: f64| {
            let d = Duration::from_secs_f64(SILENT_AFTER_PERIODS / rate.max(1e-3));
            match bus.delivery() {
                Delivery::Live => d.max(MIN_SILENCE),
                Delivery::Lossless => REPLAY_SILENCE,
            }
            .as_nanos() as u64
        };
        Ok(Self {
            imu,
            ldv,
            merge: TimeMerge::new(&match bus.delivery() {
                Delivery::Live => [
                    StreamSpec::at_rate(stream_rank::IMU, imu_rate_hz),
                    StreamSpec::at_rate(stream_rank::LDV, ldv_rate_hz),
                ],
                Delivery::Lossless => [
                    StreamSpec::unbounded(stream_rank::IMU),
                    StreamSpec::unbounded(stream_rank::LDV),
                ],
            }),
            waiter,
            delivery: bus.delivery(),
            silence_ns: [silence(imu_rate_hz), silence(ldv_rate_hz)],
            // Live, a stream that never appears is silent after its timeout from now; in a
            // lossless replay it is waited for (its producer may start a little later).
            track: [Track {
                last_arrival_ns: monotonic_ns(),
                ..Track::default()
            }; 2],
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
            self.imu.take_events();
            self.ldv.take_events();
            self.events_pending = false;
        }
        loop {
            if self.stop || bus.stop_requested() {
                self.stop = true;
                return Ok(Next::Stop);
            }
            self.pull()?;
            if let Some((_, s)) = self.merge.pop() {
                return Ok(Next::Sample(s));
            }
            let now = monotonic_ns();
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
                let due = self.track[j].last_arrival_ns + self.silence_ns[j];
                wait = wait.min(Duration::from_nanos(due.saturating_sub(now)).max(MIN_POLL));
            }
            if let Some(p) = self.predictive
                && let Some(due) = p.next_due_ns()
                && due + crate::wake::SPIN_NS > now
                && due < now + wait.as_nanos() as u64
                && crate::wake::predictive_wait(due, || {
                    self.imu.has_samples() || self.ldv.has_samples()
                })
            {
                self.events_pending = true;
                continue;
            }
            if self.waiter.wait(wait) == WaitOutcome::Interrupted {
                // A signal: the next turn checks for SIGTERM/SIGINT.
                continue;
            }
            self.imu.take_events();
            self.ldv.take_events();
        }
    }

    /// Receives into the merge wherever it has room.
    fn pull(&mut self) -> Result<(), BusError> {
        let now = monotonic_ns();
        if self.merge.wants(0)
            && let Some(r) = self.imu.try_recv()?
        {
            self.account(0, r.origin, r.value.seq, now);
            if let Some(p) = self.predictive.as_mut() {
                p.arrived(now);
            }
            let _ = self.merge.offer(0, r.value.t_ns, Sample::Imu(r.value));
        }
        if self.merge.wants(1)
            && let Some(r) = self.ldv.try_recv()?
        {
            self.account(1, r.origin, r.value.seq, now);
            let _ = self.merge.offer(1, r.value.t_ns, Sample::Ldv(r.value));
        }
        Ok(())
    }

    /// Sequence accounting keyed on the producer: numbers restart with every publisher.
    fn account(&mut self, i: usize, origin: u128, seq: u64, now: u64) {
        let t = &mut self.track[i];
        t.last_arrival_ns = now;
        t.seen_publisher = true;
        self.stats.received[i] += 1;
        if t.origin != Some(origin) {
            if t.origin.is_some() {
                self.stats.producer_changes[i] += 1;
            }
            t.origin = Some(origin);
        } else if seq > t.last_seq + 1 {
            self.stats.lost[i] += seq - t.last_seq - 1;
        }
        t.last_seq = seq;
    }

    fn update_silence(&mut self, now: u64) {
        let pubs = [self.imu.publishers(), self.ldv.publishers()];
        for (j, &n_pub) in pubs.iter().enumerate() {
            let t = &mut self.track[j];
            if n_pub > 0 {
                t.seen_publisher = true;
            }
            if !self.merge.wants(j) || self.merge.is_silent(j) {
                continue;
            }
            let gone = self.delivery == Delivery::Lossless && t.seen_publisher && n_pub == 0;
            let waited_ns = now.saturating_sub(t.last_arrival_ns);
            let quiet = (self.delivery == Delivery::Live || t.seen_publisher)
                && waited_ns > self.silence_ns[j];
            if gone || quiet {
                self.merge.set_silent(j, true);
                self.stats.silences[j] += 1;
            }
        }
    }

    fn all_gone(&self) -> bool {
        let pubs = [self.imu.publishers(), self.ldv.publishers()];
        (0..2).all(|j| self.track[j].seen_publisher && pubs[j] == 0)
            && !self.imu.has_samples()
            && !self.ldv.has_samples()
    }
}

/// Shortest sleep before re-checking a silence deadline.
const MIN_POLL: Duration = Duration::from_micros(200);
