//! The kinematic profile: speed and yaw rate as functions of time, grade as a function of
//! distance, each a sum of quintic smooth steps so that the value, its first and its second
//! derivative are continuous (jerk-limited). Distance and yaw angle are the closed-form
//! integrals of speed and yaw rate, so the trajectory has no integration error of its own.

use std::sync::atomic::{AtomicUsize, Ordering};

use crate::scenario::{
    CruiseLength, Direction, RoadClass, Scenario, ScenarioError, SegmentKind, TurnShape,
};

/// Length over which a grade change is blended (a vertical curve) [m].
pub const GRADE_TRANSITION_M: f64 = 60.0;
/// Shortest and longest yaw-rate ramp at the start and end of a turn [s].
const TURN_RAMP_MIN_S: f64 = 1.0;
const TURN_RAMP_MAX_S: f64 = 6.0;
/// Peak of S'(τ) for the quintic smooth step: the peak rate is 1.875 Δ / T.
pub const SMOOTHSTEP_PEAK_SLOPE: f64 = 1.875;

/// Quintic smooth step S(τ) = 10τ³ − 15τ⁴ + 6τ⁵ on [0, 1] and its first two derivatives.
#[inline]
fn smoothstep(tau: f64) -> (f64, f64, f64) {
    if tau <= 0.0 {
        (0.0, 0.0, 0.0)
    } else if tau >= 1.0 {
        (1.0, 0.0, 0.0)
    } else {
        let t2 = tau * tau;
        let s = t2 * tau * (10.0 + tau * (-15.0 + 6.0 * tau));
        let d = 30.0 * t2 * (1.0 - tau) * (1.0 - tau);
        let dd = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau);
        (s, d, dd)
    }
}

/// ∫₀^τ S: 2.5τ⁴ − 3τ⁵ + τ⁶ on [0, 1], τ − ½ beyond.
#[inline]
fn smoothstep_integral(tau: f64) -> f64 {
    if tau <= 0.0 {
        0.0
    } else if tau >= 1.0 {
        tau - 0.5
    } else {
        let t4 = tau * tau * tau * tau;
        t4 * (2.5 + tau * (-3.0 + tau))
    }
}

/// Where the last search of one sorted array ended. The simulator evaluates a channel at
/// nearly increasing arguments (RK4 stages, nodes, LDV instants), so the next partition point
/// is almost always the same one or a step on: a check of the neighbours replaces the binary
/// search, whose dependent loads were a third of the simulator's thread (BENCHMARKS.md, issue
/// 17). Only the speed of the search depends on the hint, never its result. Atomic (relaxed)
/// so that a route stays `Sync`; on x86 that is a plain load and store.
#[derive(Debug, Default)]
struct Hint(AtomicUsize);

impl Clone for Hint {
    fn clone(&self) -> Self {
        Self(AtomicUsize::new(self.0.load(Ordering::Relaxed)))
    }
}

/// Forward steps tried from the hint before falling back to a binary search.
const HINT_STEPS: usize = 4;

/// `v.partition_point(|&e| e <= x)` for `v` sorted non-decreasing, starting from `hint`.
/// Exact for any `x` (NaN included: `e <= NaN` is false everywhere, so the point is 0), as the
/// predicate is monotone over a sorted `v`.
#[inline]
fn partition_le(v: &[f64], x: f64, hint: &Hint) -> usize {
    let n = v.len();
    let mut h = hint.0.load(Ordering::Relaxed).min(n);
    let p = if h > 0 && (v[h - 1] > x || x.is_nan()) {
        // The point lies before the hint.
        v[..h - 1].partition_point(|&e| e <= x)
    } else {
        // Every element before `h` is ≤ x: step on over the few that follow.
        let mut steps = 0;
        while h < n && v[h] <= x && steps < HINT_STEPS {
            h += 1;
            steps += 1;
        }
        if h < n && v[h] <= x {
            h + v[h..].partition_point(|&e| e <= x)
        } else {
            h
        }
    };
    hint.0.store(p, Ordering::Relaxed);
    p
}

/// A piecewise-smooth signal x ↦ base + Σ Δ_k S((x − x_k)/L_k). Transitions are stored sorted
/// by start *and* by end, so the finished ones form a prefix (summed in O(1) from prefix
/// arrays) and the active ones are the few after it.
#[derive(Debug, Clone, Default)]
pub(crate) struct Channel {
    base: f64,
    start: Vec<f64>,
    end: Vec<f64>,
    len: Vec<f64>,
    delta: Vec<f64>,
    /// Σ_{j<k} Δ_j.
    sum_delta: Vec<f64>,
    /// Σ_{j<k} Δ_j (x_j + L_j/2): the integral of the finished transitions is x·ΣΔ − this.
    sum_moment: Vec<f64>,
    /// Both arrays sorted (a transition may end up to 1e-9 before the previous one, see
    /// [`Channel::push`]): the hinted search is used only then, since over an unsorted array
    /// it could find a different partition point than the binary search.
    sorted: bool,
    lo_hint: Hint,
    hi_hint: Hint,
}

impl Channel {
    fn new(base: f64) -> Self {
        Self {
            base,
            sum_delta: vec![0.0],
            sum_moment: vec![0.0],
            sorted: true,
            ..Default::default()
        }
    }

    /// Appends a transition; starts and ends must not decrease.
    fn push(&mut self, start: f64, len: f64, delta: f64) {
        let len = len.max(1e-9);
        debug_assert!(self.start.last().is_none_or(|&s| s <= start));
        debug_assert!(self.end.last().is_none_or(|&e| e <= start + len + 1e-9));
        if start.is_nan()
            || len.is_nan()
            || self.start.last().is_some_and(|&s| s > start)
            || self.end.last().is_some_and(|&e| e > start + len)
        {
            self.sorted = false;
        }
        self.start.push(start);
        self.end.push(start + len);
        self.len.push(len);
        self.delta.push(delta);
        let n = self.sum_delta.len() - 1;
        self.sum_delta.push(self.sum_delta[n] + delta);
        self.sum_moment
            .push(self.sum_moment[n] + delta * (start + 0.5 * len));
    }

    /// Final value after every transition.
    #[cfg(test)]
    fn final_value(&self) -> f64 {
        self.base + self.sum_delta.last().copied().unwrap_or(0.0)
    }

    #[inline]
    fn range(&self, x: f64) -> (usize, usize) {
        let (lo, hi) = if self.sorted {
            (
                partition_le(&self.end, x, &self.lo_hint),
                partition_le(&self.start, x, &self.hi_hint),
            )
        } else {
            (
                self.end.partition_point(|&e| e <= x),
                self.start.partition_point(|&s| s <= x),
            )
        };
        (lo, hi.max(lo))
    }

    /// Value and first two derivatives at `x`.
    #[inline]
    pub(crate) fn eval(&self, x: f64) -> (f64, f64, f64) {
        let (lo, hi) = self.range(x);
        let mut v = self.base + self.sum_delta[lo];
        let (mut d, mut dd) = (0.0, 0.0);
        for k in lo..hi {
            let l = self.len[k];
            let (s, sd, sdd) = smoothstep((x - self.start[k]) / l);
            v += self.delta[k] * s;
            d += self.delta[k] * sd / l;
            dd += self.delta[k] * sdd / (l * l);
        }
        (v, d, dd)
    }

    /// ∫₀^x of the signal (x ≥ 0).
    #[inline]
    pub(crate) fn integral(&self, x: f64) -> f64 {
        let (lo, hi) = self.range(x);
        let mut i = self.base * x + x * self.sum_delta[lo] - self.sum_moment[lo];
        for k in lo..hi {
            let l = self.len[k];
            i += self.delta[k] * l * smoothstep_integral((x - self.start[k]) / l);
        }
        i
    }
}

/// Where and when each segment starts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SegmentSpan {
    /// Start time [s].
    pub t0_s: f64,
    /// End time [s].
    pub t1_s: f64,
    /// Distance driven at the start [m].
    pub s0_m: f64,
    /// Distance driven at the end [m].
    pub s1_m: f64,
}

/// Route statistics computed from the segment list alone.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RouteSummary {
    /// Scenario length [s].
    pub duration_s: f64,
    /// Driven distance [m].
    pub distance_m: f64,
    /// Junction turns (`turn` segments).
    pub turns: usize,
    /// Long curves (`curve` segments).
    pub curves: usize,
    /// Durations of full stops after the vehicle first moved [s].
    pub stop_durations_s: Vec<f64>,
    /// Slowest and fastest cruise speed [m/s].
    pub cruise_speed_range_m_per_s: (f64, f64),
    /// Distance driven on each ISO 8608 class A–E [m].
    pub distance_by_class_m: [f64; 5],
    /// Largest |grade| [fraction].
    pub max_abs_grade: f64,
}

/// The scenario's segment list turned into smooth channels.
#[derive(Debug, Clone)]
pub struct Route {
    /// Speed [m/s] versus time [s].
    pub(crate) speed: Channel,
    /// Yaw rate ψ̇ [rad/s] versus time [s].
    pub(crate) yaw_rate: Channel,
    /// Grade angle [rad] versus distance [m].
    pub(crate) grade: Channel,
    /// Initial yaw ψ₀ = −heading₀ [rad].
    pub(crate) yaw0_rad: f64,
    /// Road-class changes: (distance [m], class), sorted, first at 0.
    pub(crate) classes: Vec<(f64, RoadClass)>,
    /// Per segment.
    pub spans: Vec<SegmentSpan>,
    /// Scenario length [s].
    pub duration_s: f64,
    /// Driven distance [m].
    pub distance_m: f64,
    /// Statistics.
    pub summary: RouteSummary,
}

impl Route {
    /// Drives the segment list once, checking every segment against the limits.
    pub fn build(sc: &Scenario) -> Result<Self, ScenarioError> {
        let lim = &sc.limits;
        let mut speed = Channel::new(0.0);
        let mut yaw_rate = Channel::new(0.0);
        let mut grade = Channel::new(0.0);
        let mut classes: Vec<(f64, RoadClass)> = Vec::new();
        let mut spans = Vec::with_capacity(sc.segments.len());
        let mut summary = RouteSummary {
            cruise_speed_range_m_per_s: (f64::INFINITY, 0.0),
            ..Default::default()
        };
        let (mut t, mut s, mut u) = (0.0_f64, 0.0_f64, 0.0_f64);
        let mut current_grade = 0.0_f64;
        let mut current_class: Option<RoadClass> = None;
        let mut moved = false;

        for (index, seg) in sc.segments.iter().enumerate() {
            let kind = seg.kind.name();
            let err = |reason: String| ScenarioError::Segment {
                index,
                kind: kind.to_string(),
                reason,
            };
            let (t0, s0) = (t, s);
            if let Some(c) = seg.road_class {
                if classes.last().is_some_and(|&(d, _)| d == s) {
                    classes.pop();
                }
                if current_class != Some(c) {
                    classes.push((s, c));
                }
                current_class = Some(c);
            }
            if let Some(g) = seg.grade_rad
                && (g - current_grade).abs() > 1e-12
            {
                // Blended over a vertical curve starting where the segment starts; a new
                // change must not begin before the previous one has finished.
                let start = grade_start(&grade, s);
                grade.push(start, GRADE_TRANSITION_M, g - current_grade);
                current_grade = g;
            }
            match seg.kind {
                SegmentKind::Stationary { duration_s } => {
                    if u > 0.0 {
                        return Err(err(format!(
                            "vehicle still moving at {:.1} km/h; brake to 0 first",
                            u * 3.6
                        )));
                    }
                    if moved {
                        summary.stop_durations_s.push(duration_s);
                    }
                    t += duration_s;
                }
                SegmentKind::Accelerate {
                    to_speed_m_per_s: to,
                    rate_m_per_s2: a,
                } => {
                    if a > lim.max_accel_m_per_s2 {
                        return Err(err(format!(
                            "rate_m_per_s2 = {a} exceeds the acceleration limit {} m/s²",
                            lim.max_accel_m_per_s2
                        )));
                    }
                    if to <= u {
                        return Err(err(format!(
                            "to_speed_km_h = {:.1} is not above the current {:.1} km/h; use brake",
                            to * 3.6,
                            u * 3.6
                        )));
                    }
                    if to > lim.max_speed_m_per_s + 1e-9 {
                        return Err(err(format!(
                            "to_speed_km_h = {:.1} exceeds the speed limit {:.1} km/h",
                            to * 3.6,
                            lim.max_speed_m_per_s * 3.6
                        )));
                    }
                    let dur = SMOOTHSTEP_PEAK_SLOPE * (to - u) / a;
                    speed.push(t, dur, to - u);
                    s += 0.5 * (u + to) * dur;
                    t += dur;
                    u = to;
                    moved = true;
                }
                SegmentKind::Brake {
                    to_speed_m_per_s: to,
                    rate_m_per_s2: a,
                } => {
                    if a > lim.max_brake_m_per_s2 {
                        return Err(err(format!(
                            "rate_m_per_s2 = {a} exceeds the braking limit {} m/s²",
                            lim.max_brake_m_per_s2
                        )));
                    }
                    if to >= u {
                        return Err(err(format!(
                            "to_speed_km_h = {:.1} is not below the current {:.1} km/h; use accelerate",
                            to * 3.6,
                            u * 3.6
                        )));
                    }
                    let dur = SMOOTHSTEP_PEAK_SLOPE * (u - to) / a;
                    speed.push(t, dur, to - u);
                    s += 0.5 * (u + to) * dur;
                    t += dur;
                    u = if to < 1e-12 { 0.0 } else { to };
                }
                SegmentKind::Cruise(len) => {
                    if u <= 0.0 {
                        return Err(err(
                            "vehicle is stopped; accelerate first (or use stationary)".into(),
                        ));
                    }
                    let dur = match len {
                        CruiseLength::Distance(d) => d / u,
                        CruiseLength::Duration(d) => d,
                    };
                    let r = &mut summary.cruise_speed_range_m_per_s;
                    r.0 = r.0.min(u);
                    r.1 = r.1.max(u);
                    s += u * dur;
                    t += dur;
                }
                SegmentKind::Turn {
                    angle_rad,
                    direction,
                    shape,
                    curve,
                } => {
                    if u <= 0.0 {
                        return Err(err(
                            "vehicle is stopped; a road vehicle cannot turn in place".into(),
                        ));
                    }
                    let rate = match shape {
                        TurnShape::Radius(r) => u / r,
                        TurnShape::Rate(w) => w,
                    };
                    let lat = u * rate;
                    if lat > lim.max_lateral_accel_m_per_s2 {
                        return Err(err(format!(
                            "lateral acceleration {lat:.2} m/s² at {:.1} km/h exceeds the limit {} m/s²",
                            u * 3.6,
                            lim.max_lateral_accel_m_per_s2
                        )));
                    }
                    // Yaw rate ramps up over `ramp`, holds, ramps down: the two half-ramps add
                    // rate·ramp/2 each, so the duration is angle/rate + ramp.
                    let nominal = angle_rad / rate;
                    let ramp = (0.2 * nominal)
                        .clamp(TURN_RAMP_MIN_S, TURN_RAMP_MAX_S)
                        .min(nominal);
                    let dur = nominal + ramp;
                    let signed = match direction {
                        Direction::Left => rate,
                        Direction::Right => -rate,
                    };
                    yaw_rate.push(t, ramp, signed);
                    yaw_rate.push(t + dur - ramp, ramp, -signed);
                    if curve {
                        summary.curves += 1;
                    } else {
                        summary.turns += 1;
                    }
                    s += u * dur;
                    t += dur;
                }
            }
            if let Some(c) = current_class {
                summary.distance_by_class_m[c as usize] += s - s0;
            }
            spans.push(SegmentSpan {
                t0_s: t0,
                t1_s: t,
                s0_m: s0,
                s1_m: s,
            });
        }
        summary.max_abs_grade = grade_extremes(&grade).tan();
        if summary.cruise_speed_range_m_per_s.0 > summary.cruise_speed_range_m_per_s.1 {
            summary.cruise_speed_range_m_per_s = (0.0, 0.0);
        }
        summary.duration_s = t;
        summary.distance_m = s;
        Ok(Route {
            speed,
            yaw_rate,
            grade,
            yaw0_rad: -sc.start.heading_rad,
            classes,
            spans,
            duration_s: t,
            distance_m: s,
            summary,
        })
    }

    /// Road class at distance `s`.
    pub(crate) fn class_at(&self, s: f64) -> RoadClass {
        let i = self.classes.partition_point(|&(d, _)| d <= s);
        self.classes[i.saturating_sub(1)].1
    }

    /// Index of the segment being driven at time `t`.
    pub(crate) fn segment_at(&self, t: f64, hint: usize) -> usize {
        let mut i = hint.min(self.spans.len() - 1);
        while i + 1 < self.spans.len() && t >= self.spans[i].t1_s {
            i += 1;
        }
        i
    }
}

/// A grade change starts at the segment start unless the previous blend is still running.
fn grade_start(grade: &Channel, s: f64) -> f64 {
    grade.end.last().map_or(s, |&e| e.max(s))
}

/// Largest |grade angle| the channel reaches (blends are monotone, so the plateaus bound it).
fn grade_extremes(grade: &Channel) -> f64 {
    let mut m = grade.base.abs();
    for k in 0..grade.delta.len() {
        m = m.max((grade.base + grade.sum_delta[k + 1]).abs());
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn channel_integral_matches_quadrature_and_derivatives_are_consistent() {
        let mut c = Channel::new(1.0);
        c.push(2.0, 3.0, 4.0);
        c.push(6.0, 1.5, -2.0);
        // Numerical integral with fine Simpson.
        let n = 20_000;
        let x1 = 9.0;
        let h = x1 / n as f64;
        let mut acc = 0.0;
        for i in 0..n {
            let a = i as f64 * h;
            acc += h / 6.0 * (c.eval(a).0 + 4.0 * c.eval(a + 0.5 * h).0 + c.eval(a + h).0);
        }
        assert!(
            (acc - c.integral(x1)).abs() < 1e-9,
            "{acc} {}",
            c.integral(x1)
        );
        for &x in &[2.5, 3.7, 6.4, 7.2] {
            let e = 1e-5;
            let (v0, d0, dd0) = c.eval(x);
            let (vp, dp, _) = c.eval(x + e);
            let (vm, dm, _) = c.eval(x - e);
            assert!(((vp - vm) / (2.0 * e) - d0).abs() < 1e-6);
            assert!(((dp - dm) / (2.0 * e) - dd0).abs() < 1e-5);
            assert!(v0.is_finite());
        }
        assert_eq!(c.final_value(), 3.0);
    }

    /// The hinted search must find the binary search's partition point whatever the order of
    /// the queries: forward steps, long jumps both ways, repeated and equal-to-element values,
    /// the ends and NaN.
    #[test]
    fn hinted_partition_point_equals_the_binary_search() {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        // Sorted with runs of equal elements.
        let mut v = Vec::new();
        let mut x = 0.0;
        for _ in 0..500 {
            x += [0.0, 0.5, 1.0, 7.0][rng.random_range(0..4)];
            v.push(x);
        }
        let hint = Hint::default();
        let mut q = -1.0;
        for i in 0..20_000 {
            q = match i % 5 {
                0 => rng.random_range(-10.0..x + 10.0),
                1 => q + rng.random_range(-2.0..3.0),
                2 => v[rng.random_range(0..v.len())],
                3 if i % 97 == 3 => f64::NAN,
                _ => q + 0.01,
            };
            let want = v.partition_point(|&e| e <= q);
            assert_eq!(partition_le(&v, q, &hint), want, "query {i}: {q}");
            if q.is_nan() {
                q = 0.0;
            }
        }
        assert_eq!(partition_le(&[], 1.0, &hint), 0);
    }

    /// A channel whose ends are out of order (within `push`'s 1e-9 allowance) falls back to
    /// the binary search, and evaluates as it did before the hint.
    #[test]
    fn out_of_order_ends_use_the_binary_search() {
        let mut c = Channel::new(0.0);
        c.push(0.0, 2.0, 1.0);
        c.push(1.0, 1.0 - 5e-10, 1.0);
        assert!(!c.sorted);
        let mut sorted = Channel::new(0.0);
        sorted.push(0.0, 2.0, 1.0);
        sorted.push(1.0, 1.5, 1.0);
        assert!(sorted.sorted);
        for &x in &[-1.0, 0.5, 1.9999999999, 2.0, 2.7, 9.0] {
            assert_eq!(
                c.range(x),
                (
                    c.end.partition_point(|&e| e <= x),
                    c.start.partition_point(|&s| s <= x)
                )
            );
        }
    }
}
