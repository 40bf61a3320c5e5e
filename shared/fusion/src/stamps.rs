//! Measurement stamps: every filter applies an LDV sample at its own measurement instant, not
//! at the last IMU epoch.
//!
//! An LDV runs on its own clock: its samples fall anywhere inside the IMU intervals (another
//! phase, a rate that is no divisor of the IMU's, drift, jitter), and each is stamped a
//! transport latency after it was measured. The sensor sheet's `ldv.latency_s` (L) says how
//! much: a sample stamped s was measured at t = s − L (the stamp is shifted back; L ≥ 0).
//!
//! [`Pacer`] turns the input, in stamp order, into steps in the order of the measurement
//! instants, as KF-GINS does for GNSS between IMU epochs:
//! - an IMU increment ending at t_i is held until the input has reached t_i + L, when no LDV
//!   sample measured before t_i can still arrive (the merge delivers in stamp order), and only
//!   then handed on;
//! - an LDV sample measured inside an increment that has not been handed on waits for it; the
//!   increment is then split at the instant (linear shares of Δθ and Δv: exact for rates
//!   constant over the interval, as the increment itself assumes), the state propagated to the
//!   instant, the sample applied there, and the rest of the increment propagated after it.
//!
//! A sample measured before the state's time cannot be applied at its instant: the state has
//! moved on, and comparing today's velocity with a past measurement turns the vehicle's
//! acceleration into innovation (a·Δt: 0.1 m/s after 0.6 s at 0.15 m/s², twenty beam σ). In-order
//! input never produces one — an increment is held until no earlier measurement can come — so
//! it is input the merge released out of order, after it had declared the stream silent and let
//! the other stream's later samples go first (a producer restarted or swapped in, or one
//! descheduled past the silence timeout). Such a *stale* sample is dropped and counted
//! ([`crate::Counters::ldv_stale`]). Applied, the stale samples after a producer swap had the
//! beam filter exclude both good beams (innovation runs of 0.05–0.1 m/s at 0.4–0.65 s
//! stale); the aligner's pacer, which does not split, passes them on (its integrals place
//! them).
//!
//! With L = 0 nothing is held: an increment goes on as it arrives, and an LDV sample on an IMU
//! tick (the default simulator clock) is applied at that epoch as it always was, so such input
//! gives the same output bit for bit. A latency delays the navigation output by L (at most one
//! IMU interval more), never reorders it. The same steps come out whatever process runs the
//! filter, because they depend on the input order alone.

use std::collections::VecDeque;

use ldvnav_nav::state::Increment;
use ldvnav_samples::ImuIncrement;

/// Runs `step` on every step in order and returns the first error: a rejected step does not
/// hold back the ones after it (each is a measurement of its own).
pub(crate) fn each_step<L, E>(
    steps: &mut Vec<Step<L>>,
    mut step: impl FnMut(Step<L>) -> Result<(), E>,
) -> Result<(), E> {
    let mut result = Ok(());
    for s in steps.drain(..) {
        let r = step(s);
        if result.is_ok() {
            result = r;
        }
    }
    result
}

/// One step of a navigator, in measurement-instant order.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Step<L> {
    /// An IMU increment or a part of one (`end`: the part that ends at the IMU epoch, where a
    /// navigation solution is due). A part's payload carries the part's end time and length.
    Imu {
        /// The payload, restamped for a part.
        s: ImuIncrement,
        /// Its increment.
        inc: Increment,
        /// Ends at the sample's own epoch.
        end: bool,
    },
    /// An LDV measurement at instant `t_ns`, with the state propagated to it (or, for a
    /// sample measured before the state's time, as close as the state is).
    Ldv {
        /// Measurement instant [ns].
        t_ns: u64,
        /// The sample as the navigator took it in.
        item: L,
    },
}

/// See the module documentation.
#[derive(Debug, Clone)]
pub(crate) struct Pacer<L> {
    latency_ns: u64,
    /// Split increments at LDV instants (the navigators); without, LDV steps go on at once
    /// and the consumer places them between IMU epochs itself (the aligner's attitude and
    /// velocity integrals interpolate inside the last interval).
    split: bool,
    imu: VecDeque<(ImuIncrement, Increment)>,
    ldv: VecDeque<(u64, L)>,
    /// End of the last increment handed on [ns].
    released_ns: Option<u64>,
    /// An LDV instant this far past the last increment handed on, with none held, lies in an
    /// IMU gap [ns] (0: never; see [`Pacer::with_gap_after`]).
    gap_after_ns: u64,
    /// The step buffer between samples ([`Pacer::buffer`]).
    spare: Vec<Step<L>>,
}

impl<L> Pacer<L> {
    pub(crate) fn new(latency_ns: u64, split: bool) -> Self {
        Self {
            latency_ns,
            split,
            imu: VecDeque::new(),
            ldv: VecDeque::new(),
            released_ns: None,
            gap_after_ns: 0,
            spare: Vec::new(),
        }
    }

    /// An empty buffer for the steps of one sample, with the capacity of the last one given
    /// back ([`Pacer::recycle`]): one allocation per pacer instead of one per sample.
    pub(crate) fn buffer(&mut self) -> Vec<Step<L>> {
        std::mem::take(&mut self.spare)
    }

    /// Takes a step buffer back for the next sample.
    pub(crate) fn recycle(&mut self, mut steps: Vec<Step<L>>) {
        steps.clear();
        self.spare = steps;
    }

    /// A splitting pacer that hands on an LDV sample measured more than `ns` after the last
    /// increment handed on, when no increment is held, at once (with those waiting before
    /// it) instead of waiting for the increment that covers it: in stamp order every
    /// increment ending before the instant would have arrived, so the IMU has a gap (a killed
    /// producer), and the navigator bridges the state to each such sample (`crate::gap`)
    /// rather than holding the whole gap's LDV back until the IMU returns.
    pub(crate) fn with_gap_after(mut self, ns: u64) -> Self {
        self.gap_after_ns = ns;
        self
    }

    /// Measurement instant of an LDV sample stamped `stamp_ns`.
    pub(crate) fn instant(&self, stamp_ns: u64) -> u64 {
        stamp_ns.saturating_sub(self.latency_ns)
    }

    /// End of the last increment handed on.
    pub(crate) fn released_ns(&self) -> Option<u64> {
        self.released_ns
    }

    /// An accepted IMU sample; appends the steps it releases.
    pub(crate) fn push_imu(&mut self, s: &ImuIncrement, inc: &Increment, out: &mut Vec<Step<L>>) {
        self.imu.push_back((*s, *inc));
        self.release(s.t_ns, out);
    }

    /// An accepted LDV sample stamped `stamp_ns`; appends the steps it releases. Returns
    /// false, and appends nothing for it, when a splitting pacer finds the sample stale
    /// (measured before the state's time: see the module documentation).
    #[must_use]
    pub(crate) fn push_ldv(&mut self, stamp_ns: u64, item: L, out: &mut Vec<Step<L>>) -> bool {
        self.release(stamp_ns, out);
        let t_ns = self.instant(stamp_ns);
        if self.split && self.released_ns.is_some_and(|r| t_ns < r) {
            return false;
        }
        let at_or_before_state = self.released_ns.is_none_or(|r| t_ns <= r);
        let in_imu_gap = self.split
            && self.gap_after_ns > 0
            && self.imu.is_empty()
            && self
                .released_ns
                .is_some_and(|r| t_ns > r.saturating_add(self.gap_after_ns));
        if in_imu_gap {
            while let Some((t, waiting)) = self.ldv.pop_front() {
                out.push(Step::Ldv {
                    t_ns: t,
                    item: waiting,
                });
            }
        }
        if !self.split || at_or_before_state || in_imu_gap {
            out.push(Step::Ldv { t_ns, item });
        } else {
            self.ldv.push_back((t_ns, item));
        }
        true
    }

    /// Hands on every held increment the input at `now_ns` has covered by the latency.
    fn release(&mut self, now_ns: u64, out: &mut Vec<Step<L>>) {
        while let Some(&(s, inc)) = self.imu.front()
            && s.t_ns.saturating_add(self.latency_ns) <= now_ns
        {
            self.imu.pop_front();
            self.emit(s, inc, out);
        }
    }

    fn emit(&mut self, s: ImuIncrement, inc: Increment, out: &mut Vec<Step<L>>) {
        let end_ns = s.t_ns;
        let start_ns = end_ns.saturating_sub(s.interval_ns);
        // Measured at or before the increment's start (after an IMU gap): at the state there.
        while let Some((t, _)) = self.ldv.front()
            && *t <= start_ns
        {
            let (t_ns, item) = self.ldv.pop_front().expect("front");
            out.push(Step::Ldv { t_ns, item });
        }
        let mut from_ns = start_ns;
        let (mut dtheta, mut dv) = (inc.dtheta, inc.dv);
        while let Some((t, _)) = self.ldv.front()
            && *t < end_ns
        {
            let (t_ns, item) = self.ldv.pop_front().expect("front");
            if t_ns > from_ns {
                // The part [from, t] of what is left of [from, end]: its linear share.
                let r = (t_ns - from_ns) as f64 / (end_ns - from_ns) as f64;
                let part = Increment {
                    t_ns,
                    dt_s: (t_ns - from_ns) as f64 * 1e-9,
                    dtheta: dtheta * r,
                    dv: dv * r,
                };
                dtheta -= part.dtheta;
                dv -= part.dv;
                let ps = ImuIncrement {
                    t_ns,
                    interval_ns: t_ns - from_ns,
                    dtheta_rad: part.dtheta.into(),
                    dv_m_per_s: part.dv.into(),
                    ..s
                };
                out.push(Step::Imu {
                    s: ps,
                    inc: part,
                    end: false,
                });
                from_ns = t_ns;
            }
            out.push(Step::Ldv { t_ns, item });
        }
        let (s, inc) = if from_ns == start_ns {
            (s, inc)
        } else {
            let rest = Increment {
                t_ns: end_ns,
                dt_s: (end_ns - from_ns) as f64 * 1e-9,
                dtheta,
                dv,
            };
            let rs = ImuIncrement {
                interval_ns: end_ns - from_ns,
                dtheta_rad: dtheta.into(),
                dv_m_per_s: dv.into(),
                ..s
            };
            (rs, rest)
        };
        out.push(Step::Imu { s, inc, end: true });
        self.released_ns = Some(end_ns);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn imu(t_ms: u64) -> (ImuIncrement, Increment) {
        let s = ImuIncrement {
            t_ns: t_ms * MS,
            seq: t_ms,
            interval_ns: 5 * MS,
            dtheta_rad: [0.01, 0.0, -0.02],
            dv_m_per_s: [0.0, 0.05, 0.049],
            ..Default::default()
        };
        let inc = crate::increment_of(&s);
        (s, inc)
    }

    fn trace(steps: &[Step<u32>]) -> Vec<(char, u64, bool)> {
        steps
            .iter()
            .map(|s| match s {
                Step::Imu { s, end, .. } => ('i', s.t_ns, *end),
                Step::Ldv { t_ns, .. } => ('l', *t_ns, false),
            })
            .collect()
    }

    /// Without latency, an increment goes on as it arrives and a sample on its epoch right
    /// after it; a sample inside the next interval waits for it and splits it, the parts
    /// summing to the increment.
    #[test]
    fn without_latency_samples_split_the_interval_they_fall_in() {
        let mut p = Pacer::new(0, true);
        let mut out = Vec::new();
        let (s, i) = imu(5);
        p.push_imu(&s, &i, &mut out);
        assert!(p.push_ldv(5 * MS, 1, &mut out));
        assert_eq!(trace(&out), [('i', 5 * MS, true), ('l', 5 * MS, false)]);
        out.clear();
        assert!(p.push_ldv(7 * MS, 2, &mut out));
        assert!(out.is_empty(), "waits for the increment that covers it");
        let (s, i) = imu(10);
        p.push_imu(&s, &i, &mut out);
        assert_eq!(
            trace(&out),
            [
                ('i', 7 * MS, false),
                ('l', 7 * MS, false),
                ('i', 10 * MS, true)
            ]
        );
        let parts: Vec<&Increment> = out
            .iter()
            .filter_map(|s| match s {
                Step::Imu { inc, .. } => Some(inc),
                _ => None,
            })
            .collect();
        assert!((parts[0].dt_s - 0.002).abs() < 1e-15 && (parts[1].dt_s - 0.003).abs() < 1e-15);
        let sum = parts[0].dtheta + parts[1].dtheta;
        assert_eq!(sum, i.dtheta);
        assert!((parts[0].dv - i.dv * 0.4).norm() < 1e-15);
        assert_eq!(parts[1].dv + parts[0].dv, i.dv);
    }

    /// With a 2 ms latency the increment waits until the input has passed its end by 2 ms; a
    /// sample stamped 1 ms after an epoch was measured 1 ms before it, inside that increment.
    #[test]
    fn a_latency_holds_the_increment_until_no_earlier_sample_can_come() {
        let mut p = Pacer::new(2 * MS, true);
        let mut out = Vec::new();
        let (s, i) = imu(5);
        p.push_imu(&s, &i, &mut out);
        let (s, i) = imu(10);
        p.push_imu(&s, &i, &mut out);
        assert_eq!(trace(&out), [('i', 5 * MS, true)]);
        out.clear();
        assert!(p.push_ldv(11 * MS, 7, &mut out));
        assert!(out.is_empty());
        assert!(p.push_ldv(12 * MS + 500_000, 8, &mut out));
        assert_eq!(
            trace(&out),
            [
                ('i', 9 * MS, false),
                ('l', 9 * MS, false),
                ('i', 10 * MS, true)
            ]
        );
        out.clear();
        let (s, i) = imu(15);
        p.push_imu(&s, &i, &mut out);
        assert!(out.is_empty(), "10.5 ms < 15 ms");
        let (s, i) = imu(20);
        p.push_imu(&s, &i, &mut out);
        assert_eq!(
            trace(&out),
            [
                ('i', 10 * MS + 500_000, false),
                ('l', 10 * MS + 500_000, false),
                ('i', 15 * MS, true)
            ]
        );
    }

    /// A sample measured before the state's time (released out of order by the merge after a
    /// silence) is dropped by a splitting pacer, however it is stamped relative to its
    /// latency; one on the state's epoch is applied there, and the aligner's pacer passes a
    /// stale one on.
    #[test]
    fn samples_measured_before_the_state_are_stale() {
        for latency_ms in [0, 2] {
            let mut p = Pacer::new(latency_ms * MS, true);
            let mut out = Vec::new();
            for t in [5, 10, 15] {
                let (s, i) = imu(t);
                p.push_imu(&s, &i, &mut out);
            }
            let released = p.released_ns().unwrap();
            out.clear();
            // Measured 1 ns and 3 ms before the state: stale.
            assert!(!p.push_ldv(released - 1 + latency_ms * MS, 1, &mut out));
            assert!(!p.push_ldv(released - 3 * MS + latency_ms * MS, 2, &mut out));
            assert!(out.is_empty(), "{latency_ms} ms: {:?}", trace(&out));
            // On the state's epoch: applied there.
            assert!(p.push_ldv(released + latency_ms * MS, 3, &mut out));
            assert_eq!(trace(&out).last(), Some(&('l', released, false)));
        }
        let mut p = Pacer::new(0, false);
        let mut out = Vec::new();
        let (s, i) = imu(10);
        p.push_imu(&s, &i, &mut out);
        out.clear();
        assert!(p.push_ldv(7 * MS, 1, &mut out));
        assert_eq!(trace(&out), [('l', 7 * MS, false)]);
    }

    /// The aligner's pacer does not split: LDV steps go on at once, IMU ones after the
    /// latency.
    #[test]
    fn without_splitting_ldv_steps_go_on_at_once() {
        let mut p = Pacer::new(2 * MS, false);
        let mut out = Vec::new();
        let (s, i) = imu(5);
        p.push_imu(&s, &i, &mut out);
        assert!(p.push_ldv(6 * MS, 1, &mut out));
        assert!(p.push_ldv(8 * MS, 2, &mut out));
        assert_eq!(
            trace(&out),
            [
                ('l', 4 * MS, false),
                ('i', 5 * MS, true),
                ('l', 6 * MS, false)
            ]
        );
    }

    /// An IMU gap (increments missing after 10 ms, LDV samples going on): a pacer with the
    /// gap release hands on the samples measured more than its 7.5 ms past the last
    /// increment at once, with the one waiting before them; without it they all wait for the
    /// next increment. With the increment that covers a sample held (a latency), the sample
    /// waits for it as before.
    #[test]
    fn samples_inside_an_imu_gap_go_on_at_once() {
        let mut p = Pacer::new(0, true).with_gap_after(7_500_000);
        let mut out = Vec::new();
        for t in [5, 10] {
            let (s, i) = imu(t);
            p.push_imu(&s, &i, &mut out);
        }
        out.clear();
        assert!(p.push_ldv(14 * MS, 1, &mut out));
        assert!(out.is_empty(), "inside the next interval: waits");
        assert!(p.push_ldv(20 * MS, 2, &mut out));
        assert_eq!(trace(&out), [('l', 14 * MS, false), ('l', 20 * MS, false)]);
        out.clear();
        let (s, i) = imu(30);
        p.push_imu(&s, &i, &mut out);
        assert_eq!(trace(&out), [('i', 30 * MS, true)]);
        let mut plain = Pacer::new(0, true);
        let mut out = Vec::new();
        let (s, i) = imu(10);
        plain.push_imu(&s, &i, &mut out);
        out.clear();
        assert!(plain.push_ldv(20 * MS, 2, &mut out));
        assert!(out.is_empty());
        let mut held = Pacer::new(2 * MS, true).with_gap_after(7_500_000);
        let mut out = Vec::new();
        for t in [5, 30] {
            let (s, i) = imu(t);
            held.push_imu(&s, &i, &mut out);
        }
        out.clear();
        // Measured at 29 ms, 24 ms after the last increment handed on, but the one covering
        // it is held for the latency: it waits for it (and splits it).
        assert!(held.push_ldv(31 * MS, 1, &mut out));
        assert!(out.is_empty(), "{:?}", trace(&out));
    }
}
