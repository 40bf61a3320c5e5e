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
use std::collections::VecDeque;

use crate::{Counters, FusionConfig, Mode, SampleError, increment_of};

/// Last valid LDV forward speed below which a following all-invalid sample means standstill
/// [m/s]: decelerating through the 0.03 m/s floor, the last valid sample is well below this,
/// while a dropout at driving speed is not mistaken for a stop.
const STANDSTILL_ENTRY_SPEED_M_PER_S: f64 = 0.3;

/// Samples after a rejected one during which the solution carries `INPUT_REJECTED` (1 s of
/// IMU at 200 Hz).
const REJECTED_MEMORY_SAMPLES: u32 = 200;

const NS: f64 = 1e-9;

/// A step that differs from the nominal LDV period by more than this many periods between
/// samples with consecutive sequence numbers is a step of the producer's clock, not lost
/// samples (those leave a gap in the sequence) [-].
const CLOCK_STEP_PERIODS: f64 = 10.0;

/// Weight of the newest interval in the running mean of LDV sample intervals [-]: a rate
/// drop to a tenth is flagged from the first long interval, while one lost sample (2 periods)
/// moves the mean to 1.2 periods.
const INTERVAL_MEAN_WEIGHT: f64 = 0.2;

/// Running mean interval above this many nominal periods raises `LDV_RATE_LOW` [-].
const RATE_LOW_PERIODS: f64 = 2.5;

/// An interval between accepted LDV samples beyond this many nominal periods is a time gap
/// [-]: one lost sample leaves two periods, a clock's jitter a small fraction of one.
const LDV_GAP_PERIODS: f64 = 1.5;

/// IMU intervals whose mean rates `Frontend::rate_at` keeps: 0.32 s at 200 Hz, beyond the
/// largest latency a sensor sheet may configure for the IMU rates it is used with.
const RATE_HISTORY: usize = 64;

/// One IMU interval's mean rate, with the one before it.
#[derive(Debug, Clone, Copy)]
struct IntervalRate {
    t_end_ns: u64,
    dt_s: f64,
    rate_b: Vector3<f64>,
    prev_rate_b: Vector3<f64>,
}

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
    /// ω_ib^b of the last accepted IMU intervals, for the lever-arm term (newest last; see
    /// `rate_at`): a measurement instant lies up to the latency before the newest interval.
    rates: VecDeque<IntervalRate>,
    /// |forward speed| of the last valid LDV sample [m/s].
    last_valid_speed: f64,
    /// Samples to go before `INPUT_REJECTED` clears.
    pub(crate) rejected_recently: u32,
    /// Time stamp and sequence number of the last LDV sample seen, accepted or not.
    last_seen_ldv: Option<(u64, u64)>,
    /// Sum of the LDV clock steps seen since the stream was last trusted [ns]; non-zero means
    /// the stream's stamps are off the IMU's clock and its samples are refused.
    ldv_clock_step_ns: i64,
    /// Running mean of the intervals between accepted LDV samples [s].
    ldv_interval_mean_s: f64,
    /// Nominal LDV sample period [s].
    ldv_period_s: f64,
    /// Nominal IMU interval, from the sensor sheet's rate [ns].
    pub(crate) imu_period_ns: u64,
    /// Time missing before the last accepted increment: 0, or the IMU gap it closed [ns].
    pub(crate) imu_gap_before_ns: u64,
    pub(crate) counters: Counters,
}

impl Frontend {
    pub(crate) fn new(cfg: &FusionConfig) -> Self {
        Self {
            c_bl: ldv::mounting_dcm(&cfg.ldv.mounting),
            last_imu_ns: None,
            last_ldv_ns: None,
            rates: VecDeque::with_capacity(RATE_HISTORY),
            last_valid_speed: 0.0,
            rejected_recently: 0,
            last_seen_ldv: None,
            ldv_clock_step_ns: 0,
            ldv_interval_mean_s: 1.0 / cfg.ldv.rate_hz,
            ldv_period_s: 1.0 / cfg.ldv.rate_hz,
            imu_period_ns: (1e9 / cfg.imu.rate_hz).round() as u64,
            imu_gap_before_ns: 0,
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
        // A time gap, whatever the sequence numbers say: a producer that numbers what it sends
        // (not what it measured) leaves consecutive numbers across lost increments, and one
        // that reports the longer interval it covers leaves a sequence gap without lost time.
        self.imu_gap_before_ns = self.last_imu_ns.map_or(0, |last| {
            crate::gap::missing_before(
                last,
                s.t_ns.saturating_sub(s.interval_ns),
                self.imu_period_ns,
            )
        });
        if self.imu_gap_before_ns > 0 {
            self.counters.imu_gaps += 1;
            self.counters.imu_gap_ns += self.imu_gap_before_ns;
        }
        let rate = inc.dtheta / inc.dt_s;
        let prev_rate_b = match (self.last_imu_ns, self.rates.back()) {
            (Some(_), Some(r)) => r.rate_b,
            _ => rate,
        };
        if self.rates.len() == RATE_HISTORY {
            self.rates.pop_front();
        }
        self.rates.push_back(IntervalRate {
            t_end_ns: s.t_ns,
            dt_s: inc.dt_s,
            rate_b: rate,
            prev_rate_b,
        });
        self.last_imu_ns = Some(s.t_ns);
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
        let seen = self.last_seen_ldv.replace((s.t_ns, s.seq));
        let checked = self
            .track_clock(s, seen)
            .and_then(|()| check_ldv(cfg, s, self.last_ldv_ns));
        let v_l = match checked {
            Ok(v) => v,
            Err(e) => {
                self.counters.ldv_rejected += 1;
                self.rejected_recently = REJECTED_MEMORY_SAMPLES;
                return Err(e);
            }
        };
        if let Some(last) = self.last_ldv_ns {
            let dt = (s.t_ns - last) as f64 * NS;
            self.ldv_interval_mean_s += INTERVAL_MEAN_WEIGHT * (dt - self.ldv_interval_mean_s);
            // Lost LDV samples: a sequence gap within one producer, or a time gap of more than
            // 1.5 nominal periods (one lost sample leaves two). The navigation uses what comes;
            // `LDV_RATE_LOW` says when that is too little.
            let seq_gap = seen.is_some_and(|(_, q)| s.seq > q.wrapping_add(1));
            if seq_gap || dt > LDV_GAP_PERIODS * self.ldv_period_s {
                self.counters.ldv_gaps += 1;
            }
        }
        self.last_ldv_ns = Some(s.t_ns);
        // The LDV reports its beams invalid below its minimum speed (0.1 km/h): invalid right
        // after a valid slow sample means the car has stopped, which is itself a measurement —
        // zero velocity, good to the minimum speed. Without it, dead reckoning integrates the
        // last crawl speed across every stop and the filter coasts unaided through them.
        let g = &cfg.ldv.geometry;
        let lone_beam = [
            (ldv_status::FWD_VALID, s.doppler_fwd_hz),
            (ldv_status::BWD_VALID, s.doppler_bwd_hz),
        ]
        .into_iter()
        .find(|(bit, _)| s.status & bit != 0);
        Ok(match (v_l, lone_beam) {
            (Some(v), _) => {
                self.last_valid_speed = v.y.abs();
                self.counters.ldv_ok += 1;
                LdvReading::Velocity(v * cfg.ldv.scale_factor)
            }
            // One beam where the mode needs two (a dropout of the other): no velocity, but its
            // speed along the beam, over cos α, still says how fast the car goes — so that a
            // stop reached while the other beam is out is recognised as one.
            (None, Some((_, f))) => {
                self.last_valid_speed = g.beam_velocity(f).abs() / g.inclination_rad.cos();
                LdvReading::Nothing
            }
            (None, None) if self.last_valid_speed < STANDSTILL_ENTRY_SPEED_M_PER_S => {
                LdvReading::Standstill
            }
            (None, None) => LdvReading::Nothing,
        })
    }

    /// Follows the LDV producer's clock against its sequence numbers. A stamp step far from
    /// the nominal period between consecutive sequence numbers is a step of the clock (a
    /// re-synchronisation, a fault), not lost samples: from then on the stamps no longer
    /// match the IMU's clock — a Doppler sample stamped a second late describes the car a
    /// second earlier, and on a rough road that is 0.1 m/s of jolt in the wrong place — so the
    /// stream is refused until its clock steps back by the same amount. A gap in the sequence
    /// (lost samples, another producer after a swap or a restart) starts the account afresh:
    /// its stamps are then taken as they are.
    fn track_clock(&mut self, s: &LdvDoppler, seen: Option<(u64, u64)>) -> Result<(), SampleError> {
        let period_ns = self.ldv_period_s * 1e9;
        match seen {
            Some((t_last, seq_last)) if s.seq == seq_last.wrapping_add(1) => {
                let excess = (s.t_ns as f64 - t_last as f64) - period_ns;
                if excess.abs() > CLOCK_STEP_PERIODS * period_ns {
                    self.ldv_clock_step_ns += excess.round() as i64;
                    if (self.ldv_clock_step_ns.abs() as f64) < CLOCK_STEP_PERIODS * period_ns {
                        // Stepped back: trusted again. The time check still refuses a stamp
                        // at or before the last accepted one.
                        self.ldv_clock_step_ns = 0;
                    }
                }
            }
            _ => self.ldv_clock_step_ns = 0,
        }
        if self.ldv_clock_step_ns != 0 {
            return Err(SampleError::Ldv {
                seq: s.seq,
                t_ns: s.t_ns,
                why: format!(
                    "the LDV clock stepped by {:+.3} s between consecutive samples: refused \
                     until it steps back or the producer restarts",
                    self.ldv_clock_step_ns as f64 * NS
                ),
            });
        }
        Ok(())
    }

    /// Counts a beam [`screen_ldv`] masked (after the sample was used) and passes its error on;
    /// a sample rejected for another reason keeps that error.
    pub(crate) fn beam_masked(
        &mut self,
        used: Result<(), SampleError>,
        masked: Option<SampleError>,
    ) -> Result<(), SampleError> {
        match (used, masked) {
            (Ok(()), Some(e)) => {
                self.counters.ldv_beams_rejected += 1;
                self.rejected_recently = REJECTED_MEMORY_SAMPLES;
                Err(e)
            }
            (r, _) => r,
        }
    }

    /// Health bits of the inputs themselves at navigation time `t_ns`: `INPUT_REJECTED` for a
    /// second after a rejected sample; `LDV_RATE_LOW` while LDV samples arrive at well under
    /// the nominal rate (a failing tracker or link: the filter still uses what comes) or none
    /// has been taken for as long (a stalled or silent producer, a clock that jumped ahead).
    pub(crate) fn input_health(&self, t_ns: u64) -> u32 {
        let mut h = 0;
        if self.rejected_recently > 0 {
            h |= ldvnav_samples::nav_health::INPUT_REJECTED;
        }
        let limit_s = RATE_LOW_PERIODS * self.ldv_period_s;
        let silent = self
            .last_ldv_ns
            .is_some_and(|l| t_ns.saturating_sub(l) as f64 * NS > limit_s);
        if self.ldv_interval_mean_s > limit_s || silent {
            h |= ldvnav_samples::nav_health::LDV_RATE_LOW;
        }
        h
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

    /// ω_ib^b at `t_ns`, a measurement instant at, after or (by up to the latency) before the
    /// last IMU epoch. An interval's mean rate belongs to its midpoint, half an interval before
    /// an LDV sample at its end; on a rough road (pitch accelerations of rad/s²) that lag leaves
    /// up to 5 mm/s of vertical lever-arm velocity, and one alignment epoch turns that into
    /// 0.45° of tilt with the 60 s smoke window. Linear extrapolation through the last two
    /// interval means leaves 0.8 mm/s; an instant before the last midpoint is interpolated
    /// between the midpoints around it.
    pub(crate) fn rate_at(&self, t_ns: u64) -> Vector3<f64> {
        let Some(newest) = self.rates.back() else {
            return Vector3::zeros();
        };
        // The interval whose midpoint is the first at or after t (the newest if none is).
        let mid_after =
            |r: &IntervalRate| (t_ns as f64 - r.t_end_ns as f64) * NS + 0.5 * r.dt_s <= 0.0;
        let r = if mid_after(newest) {
            let j = self.rates.partition_point(|r| !mid_after(r));
            &self.rates[j.min(self.rates.len() - 1)]
        } else {
            newest
        };
        if r.dt_s <= 0.0 {
            return r.rate_b;
        }
        let ahead_s = (t_ns as f64 - r.t_end_ns as f64) * NS;
        // x = distance from the interval's midpoint in intervals: −1…0 interpolates from the
        // interval before; beyond one interval past the newest end (an IMU gap) the linear
        // model is not trusted further.
        let x = (ahead_s / r.dt_s + 0.5).clamp(-1.0, 1.5);
        r.rate_b + (r.rate_b - r.prev_rate_b) * x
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

/// Per-beam screen before the sample checks: with both beams flagged valid and exactly one of
/// their frequencies unusable (NaN, infinite, beyond the speed range), that beam is masked
/// invalid and the rest of the sample goes on, with the error to report once it has been used
/// (a bad forward frequency must not cost the backward beam's measurement). Anything else —
/// both bad, or the only flagged beam bad — is left to [`check_ldv`], which rejects the sample.
pub(crate) fn screen_ldv(cfg: &FusionConfig, s: &LdvDoppler) -> (LdvDoppler, Option<SampleError>) {
    if s.status & ldv_status::BOTH_VALID != ldv_status::BOTH_VALID {
        return (*s, None);
    }
    let g = &cfg.ldv.geometry;
    let vmax = cfg.ldv.speed_range_m_per_s.1;
    let fwd = g.check_frequency(Beam::Forward, s.doppler_fwd_hz, vmax);
    let bwd = g.check_frequency(Beam::Backward, s.doppler_bwd_hz, vmax);
    let mut out = *s;
    let (beam, source) = match (fwd, bwd) {
        (Err(e), Ok(_)) => {
            out.status &= !ldv_status::FWD_VALID;
            out.doppler_fwd_hz = 0.0;
            ("forward", e)
        }
        (Ok(_), Err(e)) => {
            out.status &= !ldv_status::BWD_VALID;
            out.doppler_bwd_hz = 0.0;
            ("backward", e)
        }
        _ => return (*s, None),
    };
    let err = SampleError::LdvBeam {
        seq: s.seq,
        t_ns: s.t_ns,
        beam,
        source,
    };
    (out, Some(err))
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
            .map_err(|e| crate::ldv_error(s, e))?;
    }
    if bwd_ok {
        g.check_frequency(Beam::Backward, s.doppler_bwd_hz, vmax)
            .map_err(|e| crate::ldv_error(s, e))?;
    }
    Ok(match cfg.mode {
        Mode::Ldv1d if fwd_ok => Some(g.velocity_1d(s.doppler_fwd_hz)),
        // Pure SINS still dead-reckons with the 2-D velocity (the table's DR row).
        Mode::Ldv2d | Mode::PureSins | Mode::LdvBeam | Mode::LdvGnss | Mode::GnssIns
            if fwd_ok && bwd_ok =>
        {
            Some(g.velocity_2d(s.doppler_fwd_hz, s.doppler_bwd_hz))
        }
        _ => None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{CalibrationFile, PAPER_2018_SENSORS, SensorFile};
    use ldvnav_nav::earth::Geodetic;
    use ldvnav_samples::nav_health;

    fn frontend() -> (FusionConfig, Frontend) {
        let sheet = SensorFile::parse_str("paper-2018.toml", PAPER_2018_SENSORS).unwrap();
        let start = Geodetic::from_deg(28.2, 112.9, 50.0);
        let cfg = sheet.to_config(Mode::LdvBeam, start, &CalibrationFile::default());
        let fe = Frontend::new(&cfg);
        (cfg, fe)
    }

    /// 10 m/s straight ahead, both beams valid.
    fn sample(cfg: &FusionConfig, t_ns: u64, seq: u64) -> LdvDoppler {
        let v = Vector3::new(0.0, 10.0, 0.0);
        let g = &cfg.ldv.geometry;
        LdvDoppler {
            t_ns,
            seq,
            doppler_fwd_hz: g.doppler_hz(Beam::Forward, &v),
            doppler_bwd_hz: g.doppler_hz(Beam::Backward, &v),
            status: ldv_status::BOTH_VALID,
            reserved: 0,
        }
    }

    const MS: u64 = 1_000_000;

    /// A clock step (+1 s between consecutive sequence numbers) refuses the stream, named and
    /// counted, until the clock steps back; the same step across a sequence gap (samples lost,
    /// or another producer) is taken as it is; a step backwards is refused the same way.
    #[test]
    fn a_clock_step_refuses_the_stream_until_it_steps_back() {
        let (cfg, mut fe) = frontend();
        for k in 1..=10 {
            fe.ldv(&cfg, &sample(&cfg, k * 10 * MS, k)).unwrap();
        }
        let e = fe.ldv(&cfg, &sample(&cfg, 1_110 * MS, 11)).unwrap_err();
        assert!(e.to_string().contains("clock stepped by +1.000 s"), "{e}");
        assert!(fe.ldv(&cfg, &sample(&cfg, 1_120 * MS, 12)).is_err());
        assert_eq!(fe.counters.ldv_rejected, 2);
        assert_ne!(fe.input_health(0) & nav_health::INPUT_REJECTED, 0);
        // Back on the IMU's clock.
        fe.ldv(&cfg, &sample(&cfg, 130 * MS, 13)).unwrap();
        // 1 s later with 100 samples missing from the sequence: a gap, not a step.
        fe.ldv(&cfg, &sample(&cfg, 1_130 * MS, 113)).unwrap();
        assert_eq!(fe.counters.ldv_rejected, 2);
        // Backwards by 1 s between consecutive samples.
        assert!(fe.ldv(&cfg, &sample(&cfg, 140 * MS, 114)).is_err());
        assert!(
            fe.ldv(&cfg, &sample(&cfg, 150 * MS, 115)).is_err(),
            "still a second behind"
        );
    }

    /// A NaN on one beam masks that beam and keeps the other; NaN on both rejects the sample.
    #[test]
    fn one_bad_beam_is_masked_and_two_reject_the_sample() {
        let (cfg, mut fe) = frontend();
        let mut s = sample(&cfg, 10 * MS, 1);
        let bwd_hz = s.doppler_bwd_hz;
        s.doppler_fwd_hz = f64::NAN;
        let (m, e) = screen_ldv(&cfg, &s);
        assert_eq!(m.status, ldv_status::BWD_VALID);
        assert_eq!(m.doppler_bwd_hz, bwd_hz);
        let e = e.expect("named");
        assert!(e.to_string().contains("forward beam rejected"), "{e}");
        assert!(fe.beam_masked(Ok(()), Some(e)).is_err());
        assert_eq!(fe.counters.ldv_beams_rejected, 1);
        assert_ne!(fe.input_health(0) & nav_health::INPUT_REJECTED, 0);
        s.doppler_bwd_hz = f64::INFINITY;
        let (m, e) = screen_ldv(&cfg, &s);
        assert!(e.is_none());
        assert!(fe.ldv(&cfg, &m).is_err());
        assert_eq!(fe.counters.ldv_rejected, 1);
    }

    /// A rate drop to a tenth raises `LDV_RATE_LOW` from the first long interval and clears
    /// when the rate is back; one lost sample does not raise it.
    #[test]
    fn rate_low_follows_the_sample_intervals() {
        let (cfg, mut fe) = frontend();
        let low = |fe: &Frontend| fe.input_health(0) & nav_health::LDV_RATE_LOW != 0;
        let mut t = 0;
        let mut seq = 0;
        let mut step = |fe: &mut Frontend, dt_ms: u64| {
            t += dt_ms * MS;
            seq += dt_ms / 10;
            fe.ldv(&cfg, &sample(&cfg, t, seq)).unwrap();
        };
        for _ in 0..50 {
            step(&mut fe, 10);
        }
        step(&mut fe, 20);
        assert!(!low(&fe), "one lost sample");
        step(&mut fe, 10);
        step(&mut fe, 100);
        assert!(low(&fe), "first interval of a tenth of the rate");
        for _ in 0..10 {
            step(&mut fe, 100);
            assert!(low(&fe));
        }
        for _ in 0..50 {
            step(&mut fe, 10);
        }
        assert!(!low(&fe), "rate back");
    }
}
