//! Dead reckoning: geodetic position from the SINS attitude and the LDV velocity (the fourth
//! row of the replica's evaluation, "2-D LDV/SINS dead reckoning").
//!
//! Each update rotates the body-frame velocity into ENU with C_b^n and integrates
//! (L, λ, h) by the trapezoid rule between consecutive updates, evaluating the geodetic rate
//! (`earth::geodetic_rate`) at the interval's midpoint position so that the curvature terms are
//! second-order accurate as well.

use nalgebra::{Matrix3, Vector3};

use crate::earth::{self, Geodetic};
use crate::state::InputError;

/// Integrates position from attitude and body velocity.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DeadReckoner {
    pos: Geodetic,
    t_ns: u64,
    /// ENU velocity of the last accepted update; `None` until the first one.
    v_prev_n: Option<Vector3<f64>>,
    distance_m: f64,
}

impl DeadReckoner {
    /// Starts at `pos` at sensor time `t_ns`.
    pub fn new(pos: Geodetic, t_ns: u64) -> Self {
        Self {
            pos,
            t_ns,
            v_prev_n: None,
            distance_m: 0.0,
        }
    }

    /// Advances to `t_ns` with the attitude `c_nb` (C_b^n) and the IMU-point velocity `v_b` in
    /// the body frame [m/s] (LDV velocity after mounting and lever-arm compensation).
    ///
    /// The velocity is taken as varying linearly since the previous update (trapezoid). The
    /// first update has no earlier velocity, so it is held constant back to the start time; an
    /// update at exactly the start time only records the starting velocity. Refuses NaN/Inf and
    /// a time that does not increase (apart from that first-at-start case), leaving the state
    /// unchanged.
    pub fn update(
        &mut self,
        t_ns: u64,
        c_nb: &Matrix3<f64>,
        v_b: &Vector3<f64>,
    ) -> Result<(), InputError> {
        if !c_nb.iter().all(|x| x.is_finite()) {
            return Err(InputError::NonFinite {
                what: "dead-reckoning attitude C_b^n",
            });
        }
        if !v_b.iter().all(|x| x.is_finite()) {
            return Err(InputError::NonFinite {
                what: "dead-reckoning body velocity",
            });
        }
        let first_at_start = self.v_prev_n.is_none() && t_ns == self.t_ns;
        if t_ns <= self.t_ns && !first_at_start {
            return Err(InputError::TimeNotIncreasing {
                t_ns,
                last_ns: self.t_ns,
            });
        }
        let v_n = c_nb * v_b;
        let v0 = self.v_prev_n.unwrap_or(v_n);
        let dt = (t_ns - self.t_ns) as f64 * 1e-9;
        if dt > 0.0 {
            let v_avg = (v0 + v_n) * 0.5;
            // Midpoint position for the rate: the radii and sec L change along the step.
            let half = earth::geodetic_rate(&self.pos, &v_avg) * (0.5 * dt);
            let mid = offset(&self.pos, &half);
            let step = earth::geodetic_rate(&mid, &v_avg) * dt;
            self.pos = offset(&self.pos, &step);
            self.distance_m += 0.5 * (v0.norm() + v_n.norm()) * dt;
        }
        self.t_ns = t_ns;
        self.v_prev_n = Some(v_n);
        Ok(())
    }

    /// Current position.
    pub fn position(&self) -> Geodetic {
        self.pos
    }

    /// Time of the last accepted update (or the start) [ns].
    pub fn t_ns(&self) -> u64 {
        self.t_ns
    }

    /// ENU velocity of the last accepted update, if any [m/s].
    pub fn velocity_enu(&self) -> Option<Vector3<f64>> {
        self.v_prev_n
    }

    /// Path length integrated so far, ∫|v| dt [m] (three-dimensional, not reset by
    /// [`DeadReckoner::reset`]).
    pub fn distance_m(&self) -> f64 {
        self.distance_m
    }

    /// Re-anchors the position (e.g. at alignment end or on an external fix). Time, the last
    /// velocity and the travelled distance carry on, so the next interval is still a trapezoid.
    pub fn reset(&mut self, pos: Geodetic) {
        self.pos = pos;
    }
}

fn offset(p: &Geodetic, d: &Vector3<f64>) -> Geodetic {
    Geodetic {
        lat_rad: p.lat_rad + d.x,
        lon_rad: p.lon_rad + d.y,
        height_m: p.height_m + d.z,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::attitude::{Euler, euler_to_dcm};

    const NS: u64 = 1_000_000_000;

    #[test]
    fn east_along_equator_while_climbing_matches_closed_form() {
        // On the equator heading east, L stays 0 and R_N = a, so λ̇ = v_E / (a + h(t)) with
        // h = h0 + v_U t: λ(t) = (v_E / v_U) ln((a + h(t)) / (a + h0)).
        let (ve, vu, h0): (f64, f64, f64) = (20.0, 0.5, 10.0);
        let start = Geodetic {
            lat_rad: 0.0,
            lon_rad: 0.3,
            height_m: h0,
        };
        let mut dr = DeadReckoner::new(start, 5 * NS);
        // Heading 90° (east), pitched so that body-forward speed gives the climb.
        let pitch = (vu / ve).atan();
        let c = euler_to_dcm(&Euler::from_heading(pitch, 0.0, 90f64.to_radians()));
        let v_b = Vector3::new(0.0, ve.hypot(vu), 0.0);
        let t_end = 3600.0;
        let steps = 360_000u64; // 100 Hz
        for k in 0..=steps {
            dr.update(5 * NS + k * NS / 100, &c, &v_b).expect("update");
        }
        let p = dr.position();
        let a = earth::A_M;
        let lon = 0.3 + ve / vu * ((a + h0 + vu * t_end) / (a + h0)).ln();
        let e_east = (p.lon_rad - lon) * (a + h0 + vu * t_end);
        let e_north = p.lat_rad * a;
        let e_up = p.height_m - (h0 + vu * t_end);
        println!(
            "DR 72 km east + 1.8 km climb: error E {e_east:.2e} m, N {e_north:.2e} m, U {e_up:.2e} m, distance {:.3} m",
            dr.distance_m()
        );
        assert!(e_east.abs() < 1e-6 && e_north.abs() < 1e-6 && e_up.abs() < 1e-6);
        assert!((dr.distance_m() - ve.hypot(vu) * t_end).abs() < 1e-6);
    }

    #[test]
    fn north_along_meridian_matches_meridian_arc() {
        // Driving due north at constant speed: ∫ R_M dL = v t. The reference arc length is
        // evaluated by Simpson's rule on earth::radii, independently of the integrator.
        let arc = |l0: f64, l1: f64| {
            let n = 20_000;
            let h = (l1 - l0) / n as f64;
            let mut s = earth::radii(l0).0 + earth::radii(l1).0;
            for i in 1..n {
                let w = if i % 2 == 1 { 4.0 } else { 2.0 };
                s += w * earth::radii(l0 + i as f64 * h).0;
            }
            s * h / 3.0
        };
        let start = Geodetic::from_deg(28.2, 112.9, 0.0);
        let mut dr = DeadReckoner::new(start, 0);
        let c = euler_to_dcm(&Euler::default());
        let v_b = Vector3::new(0.0, 25.0, 0.0);
        dr.update(0, &c, &v_b).expect("first at start");
        for k in 1..=200_000u64 {
            dr.update(k * NS / 100, &c, &v_b).expect("update");
        }
        let p = dr.position();
        let err = arc(start.lat_rad, p.lat_rad) - 25.0 * 2000.0;
        println!("DR 50 km north: along-track error {err:.2e} m");
        assert!(err.abs() < 1e-5, "{err}");
        assert!((p.lon_rad - start.lon_rad).abs() < 1e-15);
    }

    #[test]
    fn time_going_backwards_and_nan_are_rejected() {
        let mut dr = DeadReckoner::new(Geodetic::from_deg(28.2, 112.9, 50.0), 10 * NS);
        let c = Matrix3::identity();
        let v = Vector3::new(0.0, 10.0, 0.0);
        dr.update(11 * NS, &c, &v).expect("forward");
        let before = dr;
        assert_eq!(
            dr.update(10 * NS, &c, &v),
            Err(InputError::TimeNotIncreasing {
                t_ns: 10 * NS,
                last_ns: 11 * NS
            })
        );
        assert!(dr.update(11 * NS, &c, &v).is_err(), "repeated time");
        assert!(matches!(
            dr.update(12 * NS, &c, &Vector3::new(0.0, f64::NAN, 0.0)),
            Err(InputError::NonFinite { .. })
        ));
        let mut bad_c = c;
        bad_c[(1, 1)] = f64::INFINITY;
        assert!(dr.update(12 * NS, &bad_c, &v).is_err());
        assert_eq!(dr, before, "rejected samples must not change the state");
        // Reset keeps the travelled distance and time.
        dr.reset(Geodetic::from_deg(0.0, 0.0, 0.0));
        assert_eq!(dr.distance_m(), before.distance_m());
        assert_eq!(dr.t_ns(), 11 * NS);
    }
}
