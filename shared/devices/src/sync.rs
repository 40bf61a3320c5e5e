//! Device clock → host time: an online minimum-delay fit (docs/devices.md, "Time
//! synchronisation").
//!
//! A frame stamped with device tick x is received at host time y = a + b·x + d, where the
//! transport delay d ≥ d₀ is never below its minimum. Every point (x, y) therefore lies on or
//! above the line y = a + d₀ + b·x, and the points nearest that line are the ones that were
//! delayed least. The estimator keeps, per bucket of host time, the point of least delay, and
//! fits over a sliding window of buckets the line that lies below every kept point and is
//! closest to them on average: an edge of their lower convex hull, the one spanning the mean
//! tick (the linear programme's optimum). Delay spikes and queueing only ever raise points, so
//! they move no hull edge; only the least-delayed point of each bucket matters.
//!
//! What it cannot see is d₀ itself (a constant shift common to all points): a PPS edge or a
//! known fixed latency (`latency_ns`) removes it.

use std::collections::VecDeque;

/// Settings of a [`ClockSync`].
#[derive(Debug, Clone, Copy)]
pub struct SyncConfig {
    /// Nominal tick period [ns per tick] (1e9 / tick rate).
    pub nominal_ns_per_tick: f64,
    /// Bucket length [ns of host time]: one least-delay point is kept per bucket.
    pub bucket_ns: i64,
    /// Buckets in the fit window.
    pub window_buckets: usize,
    /// Buckets needed before the fit counts as locked.
    pub min_buckets: usize,
    /// A point this far below the fitted line [ns] cannot be a delay: the device clock
    /// stepped, the fit is declared lost and starts over.
    pub step_tolerance_ns: f64,
    /// A fitted rate further than this from nominal [ppm] is not a clock: lost.
    pub max_drift_ppm: f64,
    /// Fixed transport latency subtracted from every mapped time [ns] (known d₀; 0 = none).
    pub latency_ns: f64,
}

impl SyncConfig {
    /// Defaults for a device clock of `tick_hz`: 0.25 s buckets, a 16 s window, locked after
    /// 5 s, 2 ms step tolerance, ±1000 ppm.
    pub fn for_tick_hz(tick_hz: f64) -> Self {
        Self {
            nominal_ns_per_tick: 1e9 / tick_hz,
            bucket_ns: 250_000_000,
            window_buckets: 64,
            min_buckets: 20,
            step_tolerance_ns: 2e6,
            max_drift_ppm: 1000.0,
            latency_ns: 0.0,
        }
    }
}

/// Health of the fit.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SyncStatus {
    /// Enough buckets for a fitted rate.
    pub locked: bool,
    /// Times the fit was lost (clock step, device restart, rate out of range).
    pub lost: u64,
    /// Mean least-delay residual over the window [ns]: how far above the line each bucket's
    /// best frame was, on average; the scale of the mapping's error (docs/devices.md).
    pub residual_ns: f64,
    /// Fitted rate error of the device clock [ppm] (positive: device fast).
    pub drift_ppm: f64,
    /// Points observed.
    pub points: u64,
}

#[derive(Debug, Clone, Copy)]
struct Pt {
    x: f64,
    z: f64,
}

/// The line z = z0 + s·(x − x0) in reduced coordinates.
#[derive(Debug, Clone, Copy)]
struct Line {
    x0: f64,
    z0: f64,
    s: f64,
}

impl Line {
    fn at(&self, x: f64) -> f64 {
        self.z0 + self.s * (x - self.x0)
    }
}

/// Online device-clock estimator.
#[derive(Debug, Clone)]
pub struct ClockSync {
    cfg: SyncConfig,
    /// Reference: first tick and host time of the current fit (coordinates are relative to
    /// it, and z = y − nominal·x, so f64 keeps sub-ns resolution over days).
    tick_ref: u64,
    host_ref: i64,
    have_ref: bool,
    buckets: VecDeque<(i64, Pt)>,
    line: Option<Line>,
    last_tick: u64,
    status: SyncStatus,
}

impl ClockSync {
    /// A new, unlocked estimator.
    pub fn new(cfg: SyncConfig) -> Self {
        Self {
            cfg,
            tick_ref: 0,
            host_ref: 0,
            have_ref: false,
            buckets: VecDeque::new(),
            line: None,
            last_tick: 0,
            status: SyncStatus::default(),
        }
    }

    /// Health of the fit.
    pub fn status(&self) -> SyncStatus {
        self.status
    }

    fn reduce(&self, tick: u64, host_ns: i64) -> Pt {
        let x = tick.wrapping_sub(self.tick_ref) as i64 as f64;
        let y = (host_ns - self.host_ref) as f64;
        Pt {
            x,
            z: y - self.cfg.nominal_ns_per_tick * x,
        }
    }

    fn reset(&mut self, tick: u64, host_ns: i64) {
        self.tick_ref = tick;
        self.host_ref = host_ns;
        self.have_ref = true;
        self.buckets.clear();
        self.line = None;
        self.status.locked = false;
        self.status.residual_ns = 0.0;
        self.status.drift_ppm = 0.0;
    }

    /// Records that the frame stamped `tick` arrived at host time `host_ns`.
    pub fn observe(&mut self, tick: u64, host_ns: i64) {
        self.status.points += 1;
        if !self.have_ref {
            self.reset(tick, host_ns);
        } else if tick < self.last_tick {
            // The device counter went back: it restarted.
            self.status.lost += 1;
            self.reset(tick, host_ns);
        }
        self.last_tick = tick;
        let mut p = self.reduce(tick, host_ns);
        // Only a locked fit can tell a step: before, a point below the line is just the
        // least delay so far (a device that starts with a backlog is received late at first).
        if let Some(l) = self.line
            && self.status.locked
            && p.z < l.at(p.x) - self.cfg.step_tolerance_ns
        {
            // Earlier than the least delay allows: the device clock stepped.
            self.status.lost += 1;
            self.reset(tick, host_ns);
            p = self.reduce(tick, host_ns);
        }
        let b = (host_ns - self.host_ref).div_euclid(self.cfg.bucket_ns);
        match self.buckets.back_mut() {
            Some((bb, q)) if *bb == b => {
                if p.z >= q.z {
                    return;
                }
                *q = p;
            }
            _ => {
                self.buckets.push_back((b, p));
                let first = b - self.cfg.window_buckets as i64;
                while self.buckets.front().is_some_and(|(fb, _)| *fb <= first) {
                    self.buckets.pop_front();
                }
            }
        }
        if !self.refit() {
            // No crystal is that far off: a clock step inside the window. Start over from the
            // newest point.
            self.status.lost += 1;
            self.reset(tick, host_ns);
            self.buckets.push_back((0, self.reduce(tick, host_ns)));
            self.refit();
        }
    }

    /// Fits the window; `false` when the fitted rate is out of range.
    fn refit(&mut self) -> bool {
        let pts: Vec<Pt> = self.buckets.iter().map(|(_, p)| *p).collect();
        if pts.is_empty() {
            return true;
        }
        let line = if pts.len() < self.cfg.min_buckets {
            // Too short a span for a rate (two buckets' least delays, tens of µs apart, over
            // 0.25 s would read as hundreds of ppm): the nominal rate through the least-delayed
            // point until then.
            let p = pts
                .iter()
                .copied()
                .min_by(|a, b| a.z.total_cmp(&b.z))
                .expect("non-empty");
            Line {
                x0: p.x,
                z0: p.z,
                s: 0.0,
            }
        } else {
            min_delay_line(&pts)
        };
        // More ticks per host second (fewer ns per tick) is a fast device clock.
        let drift_ppm = -line.s / self.cfg.nominal_ns_per_tick * 1e6;
        if drift_ppm.abs() > self.cfg.max_drift_ppm {
            return false;
        }
        self.line = Some(line);
        self.status.drift_ppm = drift_ppm;
        // Over the finished buckets (the one still filling may so far hold only a spike):
        // the mean excess delay of each bucket's best frame over the line, the scale of the
        // mapping's error (docs/devices.md).
        let done = &pts[..pts.len() - 1];
        self.status.residual_ns = if done.is_empty() {
            0.0
        } else {
            done.iter().map(|p| p.z - line.at(p.x)).sum::<f64>() / done.len() as f64
        };
        self.status.locked = pts.len() >= self.cfg.min_buckets;
        true
    }

    /// Host time of device tick `tick` [ns], or `None` before the first point.
    pub fn map(&self, tick: u64) -> Option<i64> {
        let l = self.line?;
        let x = tick.wrapping_sub(self.tick_ref) as i64 as f64;
        let y = l.at(x) + self.cfg.nominal_ns_per_tick * x - self.cfg.latency_ns;
        Some(self.host_ref + y.round() as i64)
    }

    /// Length of `ticks` device ticks in host time [ns] (the fitted rate).
    pub fn duration_ns(&self, ticks: u64) -> f64 {
        let s = self.line.map_or(0.0, |l| l.s);
        ticks as f64 * (self.cfg.nominal_ns_per_tick + s)
    }
}

/// The line below every point that minimises the summed distance to them: the lower-hull edge
/// spanning the points' mean x.
fn min_delay_line(pts: &[Pt]) -> Line {
    // Lower convex hull, monotone chain (points arrive in increasing x).
    let mut hull: Vec<Pt> = Vec::with_capacity(pts.len());
    for &p in pts {
        while hull.len() >= 2 {
            let a = hull[hull.len() - 2];
            let b = hull[hull.len() - 1];
            // Drop b when it is on or above the segment a→p.
            if (b.x - a.x) * (p.z - a.z) - (b.z - a.z) * (p.x - a.x) <= 0.0 {
                hull.pop();
            } else {
                break;
            }
        }
        hull.push(p);
    }
    if hull.len() == 1 {
        return Line {
            x0: hull[0].x,
            z0: hull[0].z,
            s: 0.0,
        };
    }
    let mean_x = pts.iter().map(|p| p.x).sum::<f64>() / pts.len() as f64;
    let k = hull
        .windows(2)
        .position(|w| w[1].x >= mean_x)
        .unwrap_or(hull.len() - 2);
    let (a, b) = (hull[k], hull[k + 1]);
    let s = if b.x > a.x {
        (b.z - a.z) / (b.x - a.x)
    } else {
        0.0
    };
    Line {
        x0: a.x,
        z0: a.z,
        s,
    }
}
