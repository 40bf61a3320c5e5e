//! Plain navigation-state and input types shared by the mechanization, the filter, the
//! alignment and dead reckoning. (The IPC payloads live in `ldvnav-samples`; converting between
//! the two is the caller's job so that this crate stays free of transport.)

use nalgebra::{UnitQuaternion, Vector3};
use thiserror::Error;

use crate::earth::Geodetic;

/// Full-state navigation solution of the strapdown system.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NavState {
    /// Sensor time [ns] the state refers to.
    pub t_ns: u64,
    /// Geodetic position of the IMU.
    pub pos: Geodetic,
    /// Velocity of the IMU relative to the Earth, in ENU [m/s].
    pub vel_enu: Vector3<f64>,
    /// Attitude q_b^n (rotates body vectors into ENU).
    pub q_nb: UnitQuaternion<f64>,
}

/// One IMU interval's increments in the body frame (right-forward-up).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Increment {
    /// Sensor time at the end of the interval [ns].
    pub t_ns: u64,
    /// Interval length [s].
    pub dt_s: f64,
    /// ∫ω_ib^b dt over the interval [rad].
    pub dtheta: Vector3<f64>,
    /// ∫f^b dt over the interval [m/s].
    pub dv: Vector3<f64>,
}

/// Why an input sample was refused. Every variant names what was wrong.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum InputError {
    /// A value was NaN or infinite.
    #[error("{what} is not finite")]
    NonFinite {
        /// Which field.
        what: &'static str,
    },
    /// The interval length is zero, negative or absurd.
    #[error("IMU interval {dt_s} s is outside (0, {max_s}] s")]
    BadInterval {
        /// The offending interval [s].
        dt_s: f64,
        /// The largest accepted interval [s].
        max_s: f64,
    },
    /// Sensor time did not increase.
    #[error("time went backwards or repeated: {t_ns} ns after {last_ns} ns")]
    TimeNotIncreasing {
        /// The sample's time [ns].
        t_ns: u64,
        /// The last accepted time [ns].
        last_ns: u64,
    },
    /// An increment implies a rate no IMU can output (a corrupt sample).
    #[error("{what} magnitude {value} exceeds the plausible limit {limit}")]
    Implausible {
        /// Which field.
        what: &'static str,
        /// Its magnitude.
        value: f64,
        /// The limit.
        limit: f64,
    },
}

/// Largest IMU interval accepted (a gap above this is a lost stream, not a sample) [s].
pub const MAX_IMU_INTERVAL_S: f64 = 0.1;
/// Plausibility limits: 2000 °/s and 50 g, far beyond any road vehicle.
pub const MAX_RATE_RAD_PER_S: f64 = 35.0;
/// See [`MAX_RATE_RAD_PER_S`].
pub const MAX_ACCEL_M_PER_S2: f64 = 500.0;

impl Increment {
    /// Checks finiteness, interval and plausibility. Never lets NaN/Inf into the navigation
    /// state: one bad sample would otherwise poison the solution for the rest of the run.
    pub fn validate(&self) -> Result<(), InputError> {
        if !self.dt_s.is_finite() {
            return Err(InputError::NonFinite {
                what: "IMU interval",
            });
        }
        if !(self.dt_s > 0.0 && self.dt_s <= MAX_IMU_INTERVAL_S) {
            return Err(InputError::BadInterval {
                dt_s: self.dt_s,
                max_s: MAX_IMU_INTERVAL_S,
            });
        }
        if !self.dtheta.iter().all(|x| x.is_finite()) {
            return Err(InputError::NonFinite {
                what: "IMU angular increment",
            });
        }
        if !self.dv.iter().all(|x| x.is_finite()) {
            return Err(InputError::NonFinite {
                what: "IMU velocity increment",
            });
        }
        // Within a quarter of both limits (squared, no square root or division: a road
        // vehicle's every sample) the exact checks below cannot refuse, whatever the
        // rounding; a non-finite square of huge components goes to them too.
        let (lw, la) = (
            0.25 * MAX_RATE_RAD_PER_S * self.dt_s,
            0.25 * MAX_ACCEL_M_PER_S2 * self.dt_s,
        );
        if self.dtheta.norm_squared() <= lw * lw && self.dv.norm_squared() <= la * la {
            return Ok(());
        }
        let w = self.dtheta.norm() / self.dt_s;
        if w > MAX_RATE_RAD_PER_S {
            return Err(InputError::Implausible {
                what: "angular rate [rad/s]",
                value: w,
                limit: MAX_RATE_RAD_PER_S,
            });
        }
        let a = self.dv.norm() / self.dt_s;
        if a > MAX_ACCEL_M_PER_S2 {
            return Err(InputError::Implausible {
                what: "specific force [m/s^2]",
                value: a,
                limit: MAX_ACCEL_M_PER_S2,
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn inc(dtheta: Vector3<f64>, dv: Vector3<f64>) -> Increment {
        Increment {
            t_ns: 5_000_000,
            dt_s: 0.005,
            dtheta,
            dv,
        }
    }

    /// The plausibility limits decide at the limits themselves, on either side of the quick
    /// acceptance, and components too large to square are still refused.
    #[test]
    fn plausibility_limits_hold_at_the_limits() {
        let dt = 0.005;
        let axis = Vector3::new(0.6, -0.8, 0.0);
        let dv = Vector3::new(0.0, 0.0, 9.8 * dt);
        let rate = |w: f64| inc(axis * (w * dt), dv).validate();
        assert!(rate(0.25 * MAX_RATE_RAD_PER_S).is_ok());
        assert!(rate(0.3 * MAX_RATE_RAD_PER_S).is_ok());
        assert!(rate(MAX_RATE_RAD_PER_S * (1.0 - 1e-9)).is_ok());
        assert!(matches!(
            rate(MAX_RATE_RAD_PER_S * (1.0 + 1e-9)),
            Err(InputError::Implausible { what, .. }) if what.starts_with("angular")
        ));
        let accel = |a: f64| inc(Vector3::zeros(), axis * (a * dt)).validate();
        assert!(accel(0.3 * MAX_ACCEL_M_PER_S2).is_ok());
        assert!(accel(MAX_ACCEL_M_PER_S2 * (1.0 - 1e-9)).is_ok());
        assert!(matches!(
            accel(MAX_ACCEL_M_PER_S2 * (1.0 + 1e-9)),
            Err(InputError::Implausible { what, .. }) if what.starts_with("specific")
        ));
        let huge = inc(Vector3::new(1e200, 0.0, 0.0), dv).validate();
        assert!(matches!(huge, Err(InputError::Implausible { .. })));
    }
}
