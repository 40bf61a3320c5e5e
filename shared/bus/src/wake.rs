//! Wake-up schemes for periodic sensor streams.
//!
//! The event wake-up of iceoryx2 goes through a Unix datagram socket: ~25 µs from notify to
//! the woken consumer on this kind of machine, most of it scheduler wake-up. Sensor streams
//! are periodic, so a consumer can instead sleep until shortly before the next sample is
//! expected, poll its subscriber for a moment, and fall back to the event wait only when the
//! sample is late: poll-class latency at close to event-class CPU. [`Predictor`] learns the
//! arrival period from the arrivals themselves (so it works at any pacing), and the sleep
//! uses absolute CLOCK_MONOTONIC deadlines with 1 ns timer slack.

use crate::monotonic_ns;

/// How long before the expected arrival the consumer stops sleeping [ns]: the wake-up
/// overshoot of an absolute `clock_nanosleep` with 1 ns timer slack is a few tens of µs here.
pub const MARGIN_NS: u64 = 60_000;
/// How long past the expected arrival it keeps polling before falling back to the event wait
/// [ns].
pub const SPIN_NS: u64 = 100_000;

/// Learns a stream's arrival period and says when to expect the next sample.
#[derive(Debug, Clone, Copy, Default)]
pub struct Predictor {
    last_ns: Option<u64>,
    period_ns: Option<f64>,
    /// Consecutive intervals that did not fit the estimate.
    misfits: u32,
}

/// After this many consecutive misfitting intervals the rate itself has changed (a new
/// pacing): the estimate restarts from the last interval.
const MISFITS_TO_RELEARN: u32 = 8;

impl Predictor {
    /// Notes an arrival (CLOCK_MONOTONIC [ns]).
    pub fn arrived(&mut self, now_ns: u64) {
        if let Some(l) = self.last_ns {
            let d = now_ns.saturating_sub(l) as f64;
            // Bursts (several samples per wake-up) and gaps (dropouts) are not the period:
            // only intervals within ±50 % of the estimate move it, slowly.
            self.period_ns = match self.period_ns {
                Some(p) if (0.5 * p..1.5 * p).contains(&d) => {
                    self.misfits = 0;
                    Some(0.9 * p + 0.1 * d)
                }
                Some(p) if self.misfits + 1 < MISFITS_TO_RELEARN => {
                    self.misfits += 1;
                    Some(p)
                }
                _ if d > 0.0 => {
                    self.misfits = 0;
                    Some(d)
                }
                p => p,
            };
        }
        self.last_ns = Some(now_ns);
    }

    /// When the next sample is expected, once the period is known.
    pub fn next_due_ns(&self) -> Option<u64> {
        Some(self.last_ns? + self.period_ns? as u64)
    }
}

/// Sleeps until CLOCK_MONOTONIC reaches `t_ns` (absolute: no drift from the call's own cost).
pub fn sleep_until(t_ns: u64) {
    if monotonic_ns() >= t_ns {
        return;
    }
    let ts = rustix::time::Timespec {
        tv_sec: (t_ns / 1_000_000_000) as i64,
        tv_nsec: (t_ns % 1_000_000_000) as i64,
    };
    // EINTR (a signal) ends the sleep early, which the callers allow for: they re-check the
    // clock and the stop flag.
    let _ = rustix::thread::clock_nanosleep_absolute(rustix::thread::ClockId::Monotonic, &ts);
}

/// Timer slack is the kernel's licence to delay a sleeper's wake-up (50 µs by default);
/// predictive wake-up and periodic publishing need it small.
pub fn set_timer_slack_1ns() {
    // Best effort: a kernel that refuses keeps its default slack, which costs latency, not
    // correctness.
    let _ = rustix::thread::set_current_timer_slack(std::num::NonZeroU64::new(1));
}

/// Sleeps until `MARGIN_NS` before `due`, then polls `ready` until it holds or `SPIN_NS`
/// after `due`. Returns whether it held.
pub fn predictive_wait(due_ns: u64, mut ready: impl FnMut() -> bool) -> bool {
    sleep_until(due_ns.saturating_sub(MARGIN_NS));
    let give_up = due_ns + SPIN_NS;
    loop {
        if ready() {
            return true;
        }
        if monotonic_ns() >= give_up {
            return false;
        }
        std::hint::spin_loop();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn predictor_learns_the_period_and_ignores_bursts() {
        let mut p = Predictor::default();
        assert_eq!(p.next_due_ns(), None);
        for k in 0..20u64 {
            p.arrived(1_000_000 + k * 5_000_000);
        }
        assert_eq!(p.next_due_ns(), Some(1_000_000 + 20 * 5_000_000));
        // A burst of two at once and a 1 s gap leave the estimate near 5 ms.
        p.arrived(1_000_000 + 20 * 5_000_000 + 10);
        p.arrived(1_000_000 + 20 * 5_000_000 + 1_000_000_000);
        let due = p.next_due_ns().unwrap() - (1_000_000 + 20 * 5_000_000 + 1_000_000_000);
        assert!((2_400_000..=5_100_000).contains(&due), "{due}");
    }
}
