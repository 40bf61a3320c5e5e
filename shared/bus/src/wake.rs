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
///
/// An arrival is stamped when the consumer takes the sample, which is late whenever the
/// consumer was not waiting for it: asleep past it, or busy. A stamp late by L puts the next
/// wake-up L late, where the sample is again found waiting and stamped late: the lag holds,
/// up to a period (4–11 ms end to end at 200 Hz, against 79 µs with event wake-ups). So a
/// wake-up that finds the sample already there ([`Self::overslept`]) moves the next stamp
/// earlier by a step that doubles while it keeps happening (from [`MARGIN_NS`], at most half
/// a period), until a wake-up comes before the sample and the polling catches it on time.
#[derive(Debug, Clone, Copy, Default)]
pub struct Predictor {
    last_ns: Option<u64>,
    period_ns: Option<f64>,
    /// Consecutive intervals that did not fit the estimate.
    misfits: u32,
    /// The last wake-up found the sample waiting: the next stamp is late.
    overslept: bool,
    /// How far the last stamp was moved back [ns].
    early_ns: u64,
}

/// After this many consecutive misfitting intervals the rate itself has changed (a new
/// pacing): the estimate restarts from the last interval.
const MISFITS_TO_RELEARN: u32 = 8;

impl Predictor {
    /// Notes an arrival (CLOCK_MONOTONIC [ns]).
    pub fn arrived(&mut self, now_ns: u64) {
        self.early_ns = match (self.overslept, self.period_ns) {
            (true, Some(p)) => (2 * self.early_ns).max(MARGIN_NS).min((p / 2.0) as u64),
            _ => 0,
        };
        self.overslept = false;
        let now_ns = now_ns.saturating_sub(self.early_ns);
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

    /// Notes that the last wake-up found the sample already waiting (see the type's docs).
    pub fn overslept(&mut self) {
        self.overslept = true;
    }

    /// When the next sample is expected, once the period is known (CLOCK_MONOTONIC [ns]).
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

/// What a predictive wait found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wake {
    /// `ready` held at the first look after the sleep: it had come before the wake-up, at an
    /// unknown time ([`Predictor::overslept`]).
    Waiting,
    /// `ready` came to hold while polling: on time.
    Caught,
    /// It did not hold by `SPIN_NS` after `due`.
    Late,
}

/// Sleeps until `MARGIN_NS` before `due`, then polls `ready` until it holds or `SPIN_NS`
/// after `due`.
pub fn predictive_wait(due_ns: u64, mut ready: impl FnMut() -> bool) -> Wake {
    sleep_until(due_ns.saturating_sub(MARGIN_NS));
    if ready() {
        return Wake::Waiting;
    }
    let give_up = due_ns + SPIN_NS;
    loop {
        if ready() {
            return Wake::Caught;
        }
        if monotonic_ns() >= give_up {
            return Wake::Late;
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

    /// A consumer of a 200 Hz stream following `predictive_wait`'s rules, with samples
    /// arriving every 5 ms + 0–20 µs, sleeps that overshoot by 70 µs (a virtual machine's
    /// timer) and an event wake-up 80 µs late: how late each sample is taken, after one was
    /// taken 4.5 ms late (a busy consumer). `correct`: whether a wake-up that finds the
    /// sample waiting is reported.
    fn lateness_after_a_late_take(correct: bool) -> Vec<u64> {
        const P: u64 = 5_000_000;
        const OVERSHOOT_NS: u64 = 70_000;
        let arrival = |k: u64| 1_000_000_000 + k * P + [0, 20_000, 5_000, 15_000][k as usize % 4];
        let mut p = Predictor::default();
        for k in 0..20 {
            p.arrived(arrival(k));
        }
        p.arrived(arrival(20) + 4_500_000);
        (21..200)
            .map(|k| {
                let a = arrival(k);
                let due = p.next_due_ns().expect("period learnt");
                let wake = due.saturating_sub(MARGIN_NS) + OVERSHOOT_NS;
                let taken = if wake >= a {
                    if correct {
                        p.overslept();
                    }
                    wake
                } else if a <= due + SPIN_NS {
                    a
                } else {
                    a + EVENT_LATE_NS
                };
                p.arrived(taken);
                taken - a
            })
            .collect()
    }

    /// How late an event wake-up takes a sample in the modelled consumer [ns].
    const EVENT_LATE_NS: u64 = 80_000;

    /// The lag a late stamp leaves is worked off within a few samples instead of holding
    /// (without the correction every later sample is taken later and later: the overshoot adds
    /// to the lag at each wake-up).
    #[test]
    fn a_late_stamp_does_not_become_a_standing_lag() {
        let held = lateness_after_a_late_take(false);
        assert!(
            held[100..].iter().all(|&l| l > 4_000_000),
            "{:?}",
            &held[100..110]
        );
        let fixed = lateness_after_a_late_take(true);
        // Worked off within 50 samples (a quarter of a second), never later than an event
        // wake-up on the way there; then taken within the overshoot past the margin (10 µs)
        // plus the arrival jitter.
        assert!(fixed.iter().all(|&l| l < 4_500_000), "{fixed:?}");
        assert!(
            fixed[..50]
                .iter()
                .filter(|&&l| l > 2 * EVENT_LATE_NS)
                .count()
                < 10,
            "{fixed:?}"
        );
        let settled = &fixed[50..];
        assert!(settled.iter().all(|&l| l <= 30_000), "{settled:?}");
    }
}
