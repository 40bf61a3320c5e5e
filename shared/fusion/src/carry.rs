//! The track of alignment windows given up (an IMU gap inside the window, a failed solve),
//! carried into the window that finally solves, so that window starts where the vehicle is
//! rather than at the configured start.
//!
//! A window that cannot be solved still knows everything but its initial attitude: the gyros
//! give C_b(t)^ib0 at every LDV epoch (eq 12) to gyro accuracy, and the LDV the body velocity.
//! The carry keeps those epochs with their attitude relative to one frame, r (the body frame
//! at the first given-up window's start, frozen in inertial space), rotates r on through the
//! IMU gap (rates interpolated between the increments either side, as the aligner fills short
//! gaps) and through the parked stretch before the next window, and once a window solves
//! C_ib0^i, eq (8) run backwards gives every carried epoch its attitude in n and the track is
//! dead-reckoned from the configured start to the new window's start.
//!
//! Why not dead-reckon the failed window with its own best attitude: its heading comes from
//! the Earth rate turning gravity in the inertial frame, whose observability grows with the
//! window's length squared, so a window cut at 10 s of 300 has next to none (and eq 24 refuses
//! it); the carried error would grow as the cut comes earlier. Chained, the carried position
//! is off by what dead reckoning with the new window's attitude and LDV calibration costs
//! (heading and scale errors times the distance driven before it) plus the rotation the
//! interpolated rates miss across the gap (a car's yaw-rate change over the gap, times the
//! gap, times the distance driven before it).

use ldvnav_nav::align::{AlignmentResult, InertialFrameAlignment};
use ldvnav_nav::attitude::rotvec_to_quat;
use ldvnav_nav::dr::DeadReckoner;
use ldvnav_nav::earth::Geodetic;
use ldvnav_nav::state::Increment;
use nalgebra::{UnitQuaternion, Vector3};

/// See the module documentation.
#[derive(Debug, Clone)]
pub(crate) struct Carry {
    /// LDV epochs since the first given-up window's start: time, C_b^r, body velocity [m/s].
    epochs: Vec<(u64, UnitQuaternion<f64>, Vector3<f64>)>,
    /// Epochs after the last rotation integrated (waiting for it): time, velocity (`None`:
    /// a dropout, the last velocity is held).
    waiting: Vec<(u64, Option<Vector3<f64>>)>,
    /// Last epoch the rotation is integrated to [ns] and C_b^r there.
    t_ns: u64,
    q: UnitQuaternion<f64>,
    /// The epoch before (interpolation of an LDV epoch inside the last interval).
    t_prev_ns: u64,
    q_prev: UnitQuaternion<f64>,
    /// Previous increment's Δθ (coning correction, as eq 12's integration has it).
    prev_dtheta: Vector3<f64>,
    /// The running window's start [ns] and C_ib0^r (r → that window's ib0).
    window: Option<(u64, UnitQuaternion<f64>)>,
    /// The first given-up window's start [ns]: where the configured start position holds.
    t_start_ns: u64,
}

impl Carry {
    /// Takes a given-up window's epochs; the carry then stands at the window's last IMU epoch.
    /// `carry` is the one the window started from (`None` for the drive's first window).
    pub(crate) fn absorb(carry: Option<Carry>, align: &InertialFrameAlignment) -> Carry {
        let t0_ns = align.t0_ns();
        let mut c = carry.unwrap_or(Carry {
            epochs: Vec::new(),
            waiting: Vec::new(),
            t_ns: t0_ns,
            q: UnitQuaternion::identity(),
            t_prev_ns: t0_ns,
            q_prev: UnitQuaternion::identity(),
            prev_dtheta: Vector3::zeros(),
            window: None,
            t_start_ns: t0_ns,
        });
        let q_w = c
            .window
            .take()
            .map_or(UnitQuaternion::identity(), |(_, q)| q);
        for e in align.relative_epochs() {
            match e.q_ib0_b {
                Some(q) => c
                    .epochs
                    .push((e.t_ns, q_w * q, e.v_b.unwrap_or_else(Vector3::zeros))),
                None => c.waiting.push((e.t_ns, e.v_b)),
            }
        }
        let (t_ns, q) = align.relative_attitude();
        (c.t_ns, c.q, c.t_prev_ns, c.q_prev) = (t_ns, q_w * q, t_ns, q_w * q);
        c.prev_dtheta = Vector3::zeros();
        c
    }

    /// Rotates on across missing increments from the last epoch to `t_ns`, with the rates
    /// varying linearly from `w0` (before the gap) to `w1` (after it) [rad/s].
    pub(crate) fn bridge(&mut self, t_ns: u64, w0: &Vector3<f64>, w1: &Vector3<f64>) {
        if t_ns <= self.t_ns {
            return;
        }
        let (t_a, span_s) = (self.t_ns, (t_ns - self.t_ns) as f64 * 1e-9);
        // ∫ω from t_a to the fraction x of the gap, ω linear in x.
        let rot = |x: f64| span_s * (w0 * x + (w1 - w0) * (0.5 * x * x));
        let q_a = self.q;
        let waiting = std::mem::take(&mut self.waiting);
        for (t, v) in waiting {
            if t <= t_ns {
                let x = (t - t_a.min(t)) as f64 * 1e-9 / span_s;
                self.place(t, q_a * rotvec_to_quat(&rot(x)), v);
            } else {
                self.waiting.push((t, v));
            }
        }
        self.q_prev = q_a;
        self.t_prev_ns = t_a;
        self.q = q_a * rotvec_to_quat(&rot(1.0));
        self.t_ns = t_ns;
        self.prev_dtheta = Vector3::zeros();
    }

    /// One increment (ending at `inc.t_ns`, starting at the carry's last epoch).
    pub(crate) fn imu(&mut self, inc: &Increment) {
        if inc.t_ns <= self.t_ns {
            return;
        }
        let phi = inc.dtheta + self.prev_dtheta.cross(&inc.dtheta) / 12.0;
        self.prev_dtheta = inc.dtheta;
        self.q_prev = self.q;
        self.t_prev_ns = self.t_ns;
        self.q = UnitQuaternion::new_normalize((self.q * rotvec_to_quat(&phi)).into_inner());
        self.t_ns = inc.t_ns;
        let waiting = std::mem::take(&mut self.waiting);
        for (t, v) in waiting {
            if t <= self.t_ns {
                let q = self.at(t);
                self.place(t, q, v);
            } else {
                self.waiting.push((t, v));
            }
        }
    }

    /// One LDV epoch while no window runs: a velocity, a stop (zero) or a dropout (`None`).
    pub(crate) fn ldv(&mut self, t_ns: u64, v_b: Option<Vector3<f64>>) {
        if t_ns <= self.t_ns && self.waiting.is_empty() {
            let q = self.at(t_ns);
            self.place(t_ns, q, v_b);
        } else {
            self.waiting.push((t_ns, v_b));
        }
    }

    /// A window starts at `t0_ns` (an IMU epoch, the carry's last): its ib0 is C_b^r there.
    pub(crate) fn window_starts(&mut self, t0_ns: u64) {
        // Epochs still waiting lie after t₀: the new window has them.
        self.waiting.clear();
        self.window = Some((t0_ns, self.at(t0_ns)));
    }

    /// The position at the running window's start, dead-reckoned from `start` through the
    /// carried epochs with the window's solved attitude (eq 8 backwards) and its fitted LDV
    /// calibration.
    pub(crate) fn position(&self, res: &AlignmentResult, start: Geodetic) -> Geodetic {
        let Some((t0_ns, q_w)) = self.window else {
            return start;
        };
        let q_wi = q_w.inverse();
        // As a window's own track: from its start, the first velocity held back to it.
        let mut dr = DeadReckoner::new(start, self.t_start_ns.min(t0_ns));
        let mut last = None;
        for (t, q, v) in self.epochs.iter().filter(|e| e.0 < t0_ns) {
            let c_nb = res.c_nb_before(*t, &(q_wi * q), &dr.position());
            let v = res.ldv_corrected(v);
            if dr.update(*t, &c_nb, &v).is_ok() {
                last = Some((c_nb, v));
            }
        }
        // Up to t₀ (under one LDV interval) with the last velocity held.
        if let Some((c_nb, v)) = last
            && t0_ns > dr.t_ns()
        {
            let c_end = res.c_nb_before(t0_ns, &UnitQuaternion::identity(), &dr.position());
            let _ = dr.update(t0_ns, &c_end, &(c_end.transpose() * (c_nb * v)));
        }
        dr.position()
    }

    /// C_b^r at `t_ns` inside the last interval (slerp; exact for a constant rate).
    fn at(&self, t_ns: u64) -> UnitQuaternion<f64> {
        if t_ns >= self.t_ns || self.t_ns <= self.t_prev_ns {
            return self.q;
        }
        let f = t_ns.saturating_sub(self.t_prev_ns) as f64 / (self.t_ns - self.t_prev_ns) as f64;
        self.q_prev.slerp(&self.q, f)
    }

    fn place(&mut self, t_ns: u64, q: UnitQuaternion<f64>, v_b: Option<Vector3<f64>>) {
        if self.epochs.last().is_some_and(|e| e.0 >= t_ns) {
            return;
        }
        // A dropout holds the last velocity in r, as the window's own track does.
        let v = match (v_b, self.epochs.last()) {
            (Some(v), _) => v,
            (None, Some(&(_, q_l, v_l))) => q.inverse() * (q_l * v_l),
            (None, None) => Vector3::zeros(),
        };
        self.epochs.push((t_ns, q, v));
    }
}
