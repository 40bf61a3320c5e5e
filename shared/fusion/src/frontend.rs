//! Input checks and the sensor bookkeeping both halves of the pipeline keep: last time stamps,
//! the IMU rate history for the lever-arm term, standstill recognition. The [`Aligner`] and the
//! [`Navigator`] each own one and feed it every sample, so in separate processes they see the
//! same checks and the same derived values as in one.
//!
//! [`Aligner`]: crate::Aligner
//! [`Navigator`]: crate::Navigator

use ldvnav_nav::ldv::{self, Beam};
use ldvnav_nav::state::{Increment, InputError};
use ldvnav_samples::{ImuIncrement, LdvDoppler, imu_status, ldv_status};
use nalgebra::{Matrix3, Vector3};

use crate::{Counters, FusionConfig, Mode, SampleError, increment_of};

/// Last valid LDV forward speed below which a following all-invalid sample means standstill
/// [m/s]: decelerating through the 0.03 m/s floor, the last valid sample is well below this,
/// while a dropout at driving speed is not mistaken for a stop.
const STANDSTILL_ENTRY_SPEED_M_PER_S: f64 = 0.3;

/// Samples after a rejected one during which the solution carries `INPUT_REJECTED` (1 s of
/// IMU at 200 Hz).
const REJECTED_MEMORY_SAMPLES: u32 = 200;

const NS: f64 = 1e-9;

/// What one accepted LDV sample says.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum LdvReading {
    /// LDV-frame velocity of the configured mode, scale factor applied [m/s].
    Velocity(Vector3<f64>),
    /// The beams went invalid right after a slow valid sample: the car stands still.
    Standstill,
    /// The beams the mode needs are flagged invalid (a dropout): nothing to use.
    Nothing,
}

impl LdvReading {
    /// The velocity to dead-reckon with (zero at standstill).
    pub(crate) fn velocity(self) -> Option<Vector3<f64>> {
        match self {
            LdvReading::Velocity(v) => Some(v),
            LdvReading::Standstill => Some(Vector3::zeros()),
            LdvReading::Nothing => None,
        }
    }
}

/// See the module documentation.
#[derive(Debug, Clone)]
pub(crate) struct Frontend {
    /// C_l^b from the calibrated mounting angles.
    pub(crate) c_bl: Matrix3<f64>,
    pub(crate) last_imu_ns: Option<u64>,
    pub(crate) last_ldv_ns: Option<u64>,
    /// ω_ib^b of the last accepted IMU interval, for the lever-arm term.
    last_rate_b: Vector3<f64>,
    /// ω_ib^b of the interval before it, and the last interval's length [s]: see `rate_at`.
    prev_rate_b: Vector3<f64>,
    last_imu_dt_s: f64,
    /// |forward speed| of the last valid LDV sample [m/s].
    last_valid_speed: f64,
    /// Samples to go before `INPUT_REJECTED` clears.
    pub(crate) rejected_recently: u32,
    pub(crate) counters: Counters,
}

impl Frontend {
    pub(crate) fn new(cfg: &FusionConfig) -> Self {
        Self {
            c_bl: ldv::mounting_dcm(&cfg.ldv.mounting),
            last_imu_ns: None,
            last_ldv_ns: None,
            last_rate_b: Vector3::zeros(),
            prev_rate_b: Vector3::zeros(),
            last_imu_dt_s: 0.0,
            last_valid_speed: 0.0,
            rejected_recently: 0,
            counters: Counters::default(),
        }
    }

    /// Checks one IMU sample and, when it is good, takes it into the bookkeeping.
    pub(crate) fn imu(&mut self, s: &ImuIncrement) -> Result<Increment, SampleError> {
        let inc = match check_imu(s, self.last_imu_ns) {
            Ok(i) => i,
            Err(e) => {
                self.counters.imu_rejected += 1;
                self.rejected_recently = REJECTED_MEMORY_SAMPLES;
                return Err(e);
            }
        };
        let rate = inc.dtheta / inc.dt_s;
        self.prev_rate_b = if self.last_imu_ns.is_some() {
            self.last_rate_b
        } else {
            rate
        };
        self.last_imu_ns = Some(s.t_ns);
        self.last_rate_b = rate;
        self.last_imu_dt_s = inc.dt_s;
        self.counters.imu_ok += 1;
        self.rejected_recently = self.rejected_recently.saturating_sub(1);
        Ok(inc)
    }

    /// Checks one LDV sample and, when it is good, takes it into the bookkeeping.
    pub(crate) fn ldv(
        &mut self,
        cfg: &FusionConfig,
        s: &LdvDoppler,
    ) -> Result<LdvReading, SampleError> {
        let v_l = match check_ldv(cfg, s, self.last_ldv_ns) {
            Ok(v) => v,
            Err(e) => {
                self.counters.ldv_rejected += 1;
                self.rejected_recently = REJECTED_MEMORY_SAMPLES;
                return Err(e);
            }
        };
        self.last_ldv_ns = Some(s.t_ns);
        // The LDV reports its beams invalid below its minimum speed (0.1 km/h): invalid right
        // after a valid slow sample means the car has stopped, which is itself a measurement —
        // zero velocity, good to the minimum speed. Without it, dead reckoning integrates the
        // last crawl speed across every stop and the filter coasts unaided through them.
        Ok(match v_l {
            Some(v) => {
                self.last_valid_speed = v.y.abs();
                self.counters.ldv_ok += 1;
                LdvReading::Velocity(v * cfg.ldv.scale_factor)
            }
            None if self.last_valid_speed < STANDSTILL_ENTRY_SPEED_M_PER_S => {
                LdvReading::Standstill
            }
            None => LdvReading::Nothing,
        })
    }

    /// The IMU's velocity in b from the LDV-frame velocity (eq 20 and eq 27 hold for the IMU
    /// point; before navigation ω_nb ≈ ω_ib, Earth rate being 1e-4 of a turn rate). The
    /// lever-arm term is removed only along the axes the mode's beams measure; the rest is the
    /// no-side-slip (1-D: no vertical motion) assumption about the IMU itself
    /// (`ldv::imu_body_velocity`). Removing all of ω × l invented a lateral velocity of yaw
    /// rate × 1.2 m; the alignment reads V at two single epochs, so one of them on a curve
    /// (67 mm/s) cost 6° of heading with a 60 s window on the smoke drive.
    pub(crate) fn imu_velocity_b(
        &self,
        cfg: &FusionConfig,
        v_l: &Vector3<f64>,
        omega_nb_b: &Vector3<f64>,
    ) -> Vector3<f64> {
        let measured = if cfg.mode == Mode::Ldv1d {
            ldv::MEASURED_AXES_1D
        } else {
            ldv::MEASURED_AXES_2D
        };
        ldv::imu_body_velocity(v_l, &self.c_bl, omega_nb_b, &cfg.ldv.lever_arm_b, measured)
    }

    /// ω_ib^b at `t_ns` (at or just after the last IMU epoch). An interval's mean rate belongs
    /// to its midpoint, half an interval before the LDV sample stamped at its end; on a rough
    /// road (pitch accelerations of rad/s²) that lag leaves up to 5 mm/s of vertical lever-arm
    /// velocity, and one alignment epoch turns that into 0.45° of tilt with the 60 s smoke
    /// window. Linear extrapolation through the last two interval means leaves 0.8 mm/s.
    pub(crate) fn rate_at(&self, t_ns: u64) -> Vector3<f64> {
        let Some(t_imu) = self.last_imu_ns else {
            return self.last_rate_b;
        };
        if self.last_imu_dt_s <= 0.0 {
            return self.last_rate_b;
        }
        let ahead_s = (t_ns as f64 - t_imu as f64) * NS;
        // x = distance from the last interval's midpoint in intervals; beyond one interval past
        // its end (an IMU gap) the linear model is not trusted further.
        let x = (ahead_s / self.last_imu_dt_s + 0.5).clamp(0.0, 1.5);
        self.last_rate_b + (self.last_rate_b - self.prev_rate_b) * x
    }
}

fn check_imu(s: &ImuIncrement, last_ns: Option<u64>) -> Result<Increment, SampleError> {
    let need = imu_status::GYRO_VALID | imu_status::ACCEL_VALID;
    if s.status & need != need {
        return Err(SampleError::ImuFlagged {
            seq: s.seq,
            t_ns: s.t_ns,
            status: s.status,
        });
    }
    let err = |source| SampleError::Imu {
        seq: s.seq,
        t_ns: s.t_ns,
        source,
    };
    if let Some(last) = last_ns
        && s.t_ns <= last
    {
        return Err(err(InputError::TimeNotIncreasing {
            t_ns: s.t_ns,
            last_ns: last,
        }));
    }
    let inc = increment_of(s);
    inc.validate().map_err(err)?;
    Ok(inc)
}

/// LDV-frame velocity of the configured mode, or `None` when the beams it needs are flagged
/// invalid (a normal condition at standstill or in a dropout).
fn check_ldv(
    cfg: &FusionConfig,
    s: &LdvDoppler,
    last_ns: Option<u64>,
) -> Result<Option<Vector3<f64>>, SampleError> {
    let bad = |why: String| SampleError::Ldv {
        seq: s.seq,
        t_ns: s.t_ns,
        why,
    };
    if let Some(last) = last_ns
        && s.t_ns <= last
    {
        return Err(bad(format!(
            "time went backwards or repeated: {} ns after {} ns",
            s.t_ns, last
        )));
    }
    let g = &cfg.ldv.geometry;
    let vmax = cfg.ldv.speed_range_m_per_s.1;
    let fwd_ok = s.status & ldv_status::FWD_VALID != 0;
    let bwd_ok = s.status & ldv_status::BWD_VALID != 0;
    if fwd_ok {
        g.check_frequency(Beam::Forward, s.doppler_fwd_hz, vmax)
            .map_err(|e| bad(e.to_string()))?;
    }
    if bwd_ok {
        g.check_frequency(Beam::Backward, s.doppler_bwd_hz, vmax)
            .map_err(|e| bad(e.to_string()))?;
    }
    Ok(match cfg.mode {
        Mode::Ldv1d if fwd_ok => Some(g.velocity_1d(s.doppler_fwd_hz)),
        // Pure SINS still dead-reckons with the 2-D velocity (the table's DR row).
        Mode::Ldv2d | Mode::PureSins | Mode::LdvBeam if fwd_ok && bwd_ok => {
            Some(g.velocity_2d(s.doppler_fwd_hz, s.doppler_bwd_hz))
        }
        _ => None,
    })
}
