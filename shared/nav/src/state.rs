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
