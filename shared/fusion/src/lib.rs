//! The ldvnav navigation pipeline: payload samples in, navigation payloads out.
//!
//! ```text
//!  Parked ──(LDV speed > threshold)──▶ Aligning (eq 8–24) ──(window complete)──▶ Navigating
//!  known start          C_b^ib0, ∫C f dt, V, U; eq 24 solve;     SINS + 15-state filter (eq 25–27)
//!  position             dead reckoning across the window          + parallel dead reckoner
//! ```
//!
//! The offline runner (`ldvnav run`) and the services call exactly this code, sample by sample,
//! in sensor-time order (IMU before LDV at equal stamps; [`merge_key`] gives the order). It
//! holds no clock and does no I/O, so the same input gives the same output bytes.

pub mod config;

use ldvnav_nav::align::{AlignConfig, AlignModel, AlignmentResult, InertialFrameAlignment};
use ldvnav_nav::attitude::{quat_to_array, quat_to_euler};
use ldvnav_nav::dr::DeadReckoner;
use ldvnav_nav::earth::Geodetic;
use ldvnav_nav::kf::{self, Gate, InitialSigmas, Kf, KfConfig, VelocityModel};
use ldvnav_nav::ldv::{self, Beam, mounting_dcm};
use ldvnav_nav::mech::{Mechanization, VerticalChannel};
use ldvnav_nav::state::{Increment, InputError, NavState};
use ldvnav_samples::{
    AlignmentSolution, FilterStatus, ImuIncrement, LdvDoppler, NavSolution, align_phase,
    filter_decision, imu_status, ldv_status, nav_health, nav_mode,
};
use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use thiserror::Error;

use config::{AlignModelName, VelocityModelName};
pub use config::{FusionConfig, Mode};

/// Why one input sample was refused. The pipeline keeps running; the caller counts and logs.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum SampleError {
    /// An IMU sample was invalid.
    #[error("IMU sample seq {seq} at {t_ns} ns rejected: {source}")]
    Imu {
        /// Its sequence number.
        seq: u64,
        /// Its time.
        t_ns: u64,
        /// Why.
        source: InputError,
    },
    /// The IMU flagged its own sample invalid.
    #[error("IMU sample seq {seq} at {t_ns} ns flagged invalid by the sensor (status {status:#x})")]
    ImuFlagged {
        /// Its sequence number.
        seq: u64,
        /// Its time.
        t_ns: u64,
        /// Status bits.
        status: u32,
    },
    /// The filter refused a step (its state was left unchanged).
    #[error("filter step at {t_ns} ns refused: {why}")]
    Filter {
        /// Sample time.
        t_ns: u64,
        /// Why.
        why: String,
    },
    /// An alignment window failed and restarts at the next moving LDV sample.
    #[error("alignment window ending at {t_ns} ns failed: {why}")]
    AlignmentFailed {
        /// Time of the failure.
        t_ns: u64,
        /// Why.
        why: String,
    },
    /// An LDV sample was invalid.
    #[error("LDV sample seq {seq} at {t_ns} ns rejected: {why}")]
    Ldv {
        /// Its sequence number.
        seq: u64,
        /// Its time.
        t_ns: u64,
        /// Why.
        why: String,
    },
}

/// Fatal configuration problems found when the pipeline is built.
#[derive(Debug, Error)]
pub enum FusionError {
    /// The alignment configuration was refused.
    #[error("alignment configuration: {0}")]
    Align(String),
    /// The filter configuration was refused.
    #[error("filter configuration: {0}")]
    Filter(String),
}

/// What one call produced. The caller drains the vectors (they are cleared by the next call).
#[derive(Debug, Default, Clone)]
pub struct Outputs {
    /// Navigation solutions (IMU rate while navigating; the alignment window is back-filled at
    /// the LDV rate when it completes).
    pub nav: Vec<NavSolution>,
    /// Filter diagnostics, one per LDV update.
    pub status: Vec<FilterStatus>,
    /// Alignment results (one when the window completes, or one FAILED per failed window).
    pub align: Vec<AlignmentSolution>,
}

impl Outputs {
    /// Empties every vector, keeping capacity.
    pub fn clear(&mut self) {
        self.nav.clear();
        self.status.clear();
        self.align.clear();
    }
}

/// Counters for health reporting.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Counters {
    /// IMU samples accepted.
    pub imu_ok: u64,
    /// IMU samples rejected.
    pub imu_rejected: u64,
    /// LDV samples accepted (at least one beam used).
    pub ldv_ok: u64,
    /// LDV samples rejected (bad values, time going backwards).
    pub ldv_rejected: u64,
    /// LDV velocity updates rejected by the χ² gate.
    pub ldv_gated: u64,
    /// Alignment windows that failed and restarted.
    pub align_failures: u64,
    /// Filter covariance repairs.
    pub covariance_repairs: u64,
}

/// Sort key that puts samples of several streams in the pipeline's processing order: sensor
/// time, then IMU before LDV before anything else at equal time (the LDV update at t must see
/// the state propagated to t).
pub fn merge_key(t_ns: u64, stream_rank: u8) -> (u64, u8) {
    (t_ns, stream_rank)
}

struct Aligning {
    align: InertialFrameAlignment,
    t0_ns: u64,
}

struct Navigating {
    mech: Mechanization,
    kf: Kf,
    dr: DeadReckoner,
    gate: Option<Gate>,
    last_ldv_ns: u64,
}

#[allow(clippy::large_enum_variant)]
enum Phase {
    Parked,
    Aligning(Box<Aligning>),
    Navigating(Box<Navigating>),
}

/// The navigation pipeline.
pub struct Fusion {
    cfg: FusionConfig,
    phase: Phase,
    c_bl: Matrix3<f64>,
    last_imu_ns: Option<u64>,
    last_ldv_ns: Option<u64>,
    nav_seq: u64,
    status_seq: u64,
    align_seq: u64,
    counters: Counters,
    rejected_recently: u32,
    /// ω_ib^b of the last accepted IMU interval, for the lever-arm term before navigation
    /// starts (Earth rate is 1e-4 of a turn rate there, so ω_nb ≈ ω_ib is exact enough).
    last_rate_b: Vector3<f64>,
    /// ω_ib^b of the interval before it, and the last interval's length [s]: see `rate_at`.
    prev_rate_b: Vector3<f64>,
    last_imu_dt_s: f64,
    /// Consecutive LDV updates the χ² gate refused.
    gated_in_a_row: u32,
    /// |forward speed| of the last valid LDV sample [m/s].
    last_valid_speed: f64,
}

/// Last valid LDV forward speed below which a following all-invalid sample means standstill
/// [m/s]: decelerating through the 0.03 m/s floor, the last valid sample is well below this,
/// while a dropout at driving speed is not mistaken for a stop.
const STANDSTILL_ENTRY_SPEED_M_PER_S: f64 = 0.3;

/// After this many consecutive gate rejections (1 s at 100 Hz) the filter, not the sensor, is
/// taken to be wrong: the update is applied so the filter can recover instead of coasting away.
const MAX_GATED_IN_A_ROW: u32 = 100;

const NS: f64 = 1e-9;

impl Fusion {
    /// A pipeline parked at `cfg.start`, waiting for the vehicle to move.
    pub fn new(cfg: FusionConfig) -> Result<Self, FusionError> {
        let a = align_config(&cfg);
        a.validate()
            .map_err(|e| FusionError::Align(e.to_string()))?;
        Kf::new(kf_config(&cfg), &cfg.start).map_err(|e| FusionError::Filter(e.to_string()))?;
        Ok(Self {
            c_bl: mounting_dcm(&cfg.ldv.mounting),
            cfg,
            phase: Phase::Parked,
            last_imu_ns: None,
            last_ldv_ns: None,
            nav_seq: 0,
            status_seq: 0,
            align_seq: 0,
            counters: Counters::default(),
            rejected_recently: 0,
            last_rate_b: Vector3::zeros(),
            prev_rate_b: Vector3::zeros(),
            last_imu_dt_s: 0.0,
            gated_in_a_row: 0,
            last_valid_speed: 0.0,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &FusionConfig {
        &self.cfg
    }

    /// Health counters.
    pub fn counters(&self) -> Counters {
        self.counters
    }

    /// True once the filter navigates.
    pub fn is_navigating(&self) -> bool {
        matches!(self.phase, Phase::Navigating(_))
    }

    /// One IMU sample.
    pub fn push_imu(&mut self, s: &ImuIncrement, out: &mut Outputs) -> Result<(), SampleError> {
        let inc = match self.check_imu(s) {
            Ok(i) => i,
            Err(e) => {
                self.counters.imu_rejected += 1;
                self.rejected_recently = 200;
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
        let err = |source| SampleError::Imu {
            seq: s.seq,
            t_ns: s.t_ns,
            source,
        };
        match &mut self.phase {
            Phase::Parked => Ok(()),
            Phase::Aligning(a) => {
                a.align.feed_imu(&inc).map_err(err)?;
                if a.align.is_complete() {
                    self.finish_alignment(out)?;
                }
                Ok(())
            }
            Phase::Navigating(n) => {
                let corrected = Increment {
                    dtheta: inc.dtheta - n.kf.gyro_bias() * inc.dt_s,
                    dv: inc.dv - n.kf.accel_bias() * inc.dt_s,
                    ..inc
                };
                n.mech.update(&corrected).map_err(err)?;
                let st = *n.mech.state();
                let c_nb = st.q_nb.to_rotation_matrix().into_inner();
                let f_n = n.mech.specific_force_n();
                // Propagating the covariance once per LDV interval instead of per IMU step
                // loses nothing measurable at 200 Hz and halves the filter's cost.
                if let Err(e) = n.kf.accumulate(&st, &c_nb, &f_n, inc.dt_s) {
                    return Err(SampleError::Filter {
                        t_ns: s.t_ns,
                        why: e.to_string(),
                    });
                }
                let health =
                    health_bits(n, self.cfg.mode, self.last_ldv_ns, self.rejected_recently);
                let mode = mode_code(self.cfg.mode);
                let sol = nav_solution(n, &st, mode, health, self.nav_seq);
                self.nav_seq += 1;
                out.nav.push(sol);
                Ok(())
            }
        }
    }

    /// One LDV sample.
    pub fn push_ldv(&mut self, s: &LdvDoppler, out: &mut Outputs) -> Result<(), SampleError> {
        let v_l = match self.check_ldv(s) {
            Ok(v) => v,
            Err(e) => {
                self.counters.ldv_rejected += 1;
                self.rejected_recently = 200;
                return Err(e);
            }
        };
        self.last_ldv_ns = Some(s.t_ns);
        // The LDV reports its beams invalid below its minimum speed (0.1 km/h): invalid right
        // after a valid slow sample means the car has stopped, which is itself a measurement —
        // zero velocity, good to the minimum speed. Without it, dead reckoning integrates the
        // last crawl speed across every stop and the filter coasts unaided through them.
        let standstill = v_l.is_none() && self.last_valid_speed < STANDSTILL_ENTRY_SPEED_M_PER_S;
        let v_l = match v_l {
            Some(v) => {
                self.last_valid_speed = v.y.abs();
                self.counters.ldv_ok += 1;
                v * self.cfg.ldv.scale_factor
            }
            None if standstill => Vector3::zeros(),
            None => return Ok(()),
        };
        if matches!(self.phase, Phase::Parked) {
            if v_l.norm() <= self.cfg.align.motion_threshold_m_per_s {
                return Ok(());
            }
            // The window starts at the IMU epoch at or before this sample, so the first
            // increment fed starts exactly at t₀.
            let t0 = self.last_imu_ns.unwrap_or(s.t_ns).min(s.t_ns);
            let align = InertialFrameAlignment::new(align_config(&self.cfg), self.cfg.start, t0)
                .map_err(|e| ldv_error(s, e))?;
            self.phase = Phase::Aligning(Box::new(Aligning { align, t0_ns: t0 }));
        }
        if matches!(self.phase, Phase::Aligning(_)) {
            // The window solve reads velocities at two epochs only; stops add nothing.
            if standstill {
                return Ok(());
            }
            let v_b = self.imu_velocity_b(&v_l, &self.rate_at(s.t_ns));
            let Phase::Aligning(a) = &mut self.phase else {
                return Ok(());
            };
            a.align
                .feed_velocity(s.t_ns, v_b)
                .map_err(|e| ldv_error(s, e))?;
            if a.align.is_complete() {
                self.finish_alignment(out)?;
            }
            return Ok(());
        }
        self.update_navigation(s, &v_l, standstill, out)
    }

    /// One LDV sample while navigating: dead reckoning in every mode, the filter update in the
    /// aided modes.
    fn update_navigation(
        &mut self,
        s: &LdvDoppler,
        v_l: &Vector3<f64>,
        standstill: bool,
        out: &mut Outputs,
    ) -> Result<(), SampleError> {
        let rate_b = self.rate_at(s.t_ns);
        let Phase::Navigating(n) = &self.phase else {
            return Ok(());
        };
        if s.t_ns <= n.last_ldv_ns {
            return Ok(());
        }
        let st = *n.mech.state();
        let c_nb = st.q_nb.to_rotation_matrix().into_inner();
        let v_b = if standstill {
            Vector3::zeros()
        } else {
            let w_nb = kf::omega_nb_body(&(rate_b - n.kf.gyro_bias()), &c_nb, &st.pos, &st.vel_enu);
            self.imu_velocity_b(v_l, &w_nb)
        };
        let r_b = ldv_covariance(&self.cfg, &self.c_bl, s);
        let aided = self.cfg.mode != Mode::PureSins;
        let gate_off = self.gated_in_a_row >= MAX_GATED_IN_A_ROW;
        let Phase::Navigating(n) = &mut self.phase else {
            return Ok(());
        };
        n.last_ldv_ns = s.t_ns;
        // Dead reckoning runs in every mode, from the SINS attitude of this run.
        let _ = n.dr.update(s.t_ns, &c_nb, &v_b);
        // Stops feed dead reckoning only. As a zero-velocity update in the filter they made
        // the 2-D replica worse (11.5 m against 8.0 m median max): with the offline scale
        // factor ~0.09 % off, stops pull the filter's error budget (accelerometer bias, tilt)
        // away from what the moving updates need. The beam-level filter with an estimated
        // scale factor is where ZUPTs belong.
        if !aided || standstill {
            return Ok(());
        }
        let gate = if gate_off { None } else { n.gate };
        let r =
            n.kf.update_velocity(&st, &c_nb, &v_b, &r_b, gate.as_ref())
                .map_err(|e| {
                    self.counters.ldv_rejected += 1;
                    ldv_error(s, e)
                })?;
        let mut status = FilterStatus {
            t_ns: s.t_ns,
            seq: self.status_seq,
            num_components: 3,
            gate_threshold: n.gate.and_then(|g| g.vector_max_nis).unwrap_or(0.0),
            nis: r.nis,
            ..Default::default()
        };
        self.status_seq += 1;
        for i in 0..3 {
            status.innovation[i] = r.innovation[i];
            status.innovation_std[i] = r.s_diag[i].max(0.0).sqrt();
            status.decisions |= if r.accepted[i] && r.applied {
                filter_decision::accepted(i as u32)
            } else {
                filter_decision::rejected(i as u32)
            };
        }
        if r.applied {
            self.gated_in_a_row = 0;
            let mut corrected = st;
            n.kf.feedback(&mut corrected);
            *n.mech.state_mut() = corrected;
        } else {
            self.counters.ldv_gated += 1;
            self.gated_in_a_row += 1;
        }
        if r.covariance_repaired {
            self.counters.covariance_repairs += 1;
        }
        status.updates_total = self.counters.ldv_ok;
        status.rejections_total = self.counters.ldv_gated;
        out.status.push(status);
        Ok(())
    }

    /// The IMU's velocity in b from the LDV-frame velocity (eq 20 and eq 27 hold for the IMU
    /// point; before navigation ω_nb ≈ ω_ib, Earth rate being 1e-4 of a turn rate). The lever-arm term is removed only along the axes the mode's beams measure;
    /// the rest is the no-side-slip (1-D: no vertical motion) assumption about the IMU itself
    /// (`ldv::imu_body_velocity`). Removing all of ω × l invented a lateral velocity of yaw
    /// rate × 1.2 m; the alignment reads V at two single epochs, so one of them on a curve
    /// (67 mm/s) cost 6° of heading with a 60 s window on the smoke drive.
    fn imu_velocity_b(&self, v_l: &Vector3<f64>, omega_nb_b: &Vector3<f64>) -> Vector3<f64> {
        let measured = if self.cfg.mode == Mode::Ldv1d {
            ldv::MEASURED_AXES_1D
        } else {
            ldv::MEASURED_AXES_2D
        };
        ldv::imu_body_velocity(
            v_l,
            &self.c_bl,
            omega_nb_b,
            &self.cfg.ldv.lever_arm_b,
            measured,
        )
    }

    /// ω_ib^b at `t_ns` (at or just after the last IMU epoch). An interval's mean rate belongs
    /// to its midpoint, half an interval before the LDV sample stamped at its end; on a rough
    /// road (pitch accelerations of rad/s²) that lag leaves up to 5 mm/s of vertical lever-arm
    /// velocity, and one alignment epoch turns that into 0.45° of tilt with the 60 s smoke
    /// window. Linear extrapolation through the last two interval means leaves 0.8 mm/s.
    fn rate_at(&self, t_ns: u64) -> Vector3<f64> {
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

    fn check_imu(&self, s: &ImuIncrement) -> Result<Increment, SampleError> {
        let need = imu_status::GYRO_VALID | imu_status::ACCEL_VALID;
        if s.status & need != need {
            return Err(SampleError::ImuFlagged {
                seq: s.seq,
                t_ns: s.t_ns,
                status: s.status,
            });
        }
        if let Some(last) = self.last_imu_ns
            && s.t_ns <= last
        {
            return Err(SampleError::Imu {
                seq: s.seq,
                t_ns: s.t_ns,
                source: InputError::TimeNotIncreasing {
                    t_ns: s.t_ns,
                    last_ns: last,
                },
            });
        }
        let inc = increment_of(s);
        inc.validate().map_err(|source| SampleError::Imu {
            seq: s.seq,
            t_ns: s.t_ns,
            source,
        })?;
        Ok(inc)
    }

    /// LDV-frame velocity of the configured mode, or `None` when the beams it needs are
    /// flagged invalid (a normal condition at standstill or in a dropout).
    fn check_ldv(&self, s: &LdvDoppler) -> Result<Option<Vector3<f64>>, SampleError> {
        let bad = |why: String| SampleError::Ldv {
            seq: s.seq,
            t_ns: s.t_ns,
            why,
        };
        if let Some(last) = self.last_ldv_ns
            && s.t_ns <= last
        {
            return Err(bad(format!(
                "time went backwards or repeated: {} ns after {} ns",
                s.t_ns, last
            )));
        }
        let g = &self.cfg.ldv.geometry;
        let vmax = self.cfg.ldv.speed_range_m_per_s.1;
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
        Ok(match self.cfg.mode {
            Mode::Ldv1d if fwd_ok => Some(g.velocity_1d(s.doppler_fwd_hz)),
            // Pure SINS still dead-reckons with the 2-D velocity (the table's DR row).
            Mode::Ldv2d | Mode::PureSins if fwd_ok && bwd_ok => {
                Some(g.velocity_2d(s.doppler_fwd_hz, s.doppler_bwd_hz))
            }
            _ => None,
        })
    }

    /// Solves the completed window and starts navigating; a failed solve is reported (and
    /// counted, and published as a FAILED alignment) and the window starts over.
    fn finish_alignment(&mut self, out: &mut Outputs) -> Result<(), SampleError> {
        let Phase::Aligning(a) = &self.phase else {
            return Ok(());
        };
        match a.align.solve() {
            Ok(res) => {
                let start = self.cfg.start;
                let t0 = a.t0_ns;
                self.start_navigation(&res, start, t0, out);
                Ok(())
            }
            Err(e) => {
                self.counters.align_failures += 1;
                out.align.push(AlignmentSolution {
                    t_ns: self.last_imu_ns.unwrap_or(0),
                    seq: self.align_seq,
                    window_start_ns: a.t0_ns,
                    phase: align_phase::FAILED,
                    ..Default::default()
                });
                self.align_seq += 1;
                let t_ns = self.last_imu_ns.unwrap_or(0);
                // Start over: parked logic restarts the window at the next moving LDV sample.
                self.phase = Phase::Parked;
                Err(SampleError::AlignmentFailed {
                    t_ns,
                    why: e.to_string(),
                })
            }
        }
    }

    fn start_navigation(
        &mut self,
        res: &AlignmentResult,
        start: Geodetic,
        t0_ns: u64,
        out: &mut Outputs,
    ) {
        // Dead-reckon the window with the aligned attitude history (REPLICA: the solution
        // covers the whole drive), and back-fill it as navigation solutions.
        let mut dr = DeadReckoner::new(start, t0_ns);
        let mode = nav_mode::ALIGNING;
        for e in &res.epochs {
            if dr.update(e.t_ns, &e.c_nb, &e.v_b).is_err() {
                continue;
            }
            let q = UnitQuaternion::from_matrix(&e.c_nb);
            let eul = quat_to_euler(&q);
            let p = dr.position();
            out.nav.push(NavSolution {
                t_ns: e.t_ns,
                seq: self.nav_seq,
                lat_rad: p.lat_rad,
                lon_rad: p.lon_rad,
                height_m: p.height_m,
                vel_enu_m_per_s: e.vel_enu.into(),
                q_nb: quat_to_array(&q),
                pitch_rad: eul.pitch_rad,
                roll_rad: eul.roll_rad,
                heading_rad: eul.heading_rad(),
                dr_lat_rad: p.lat_rad,
                dr_lon_rad: p.lon_rad,
                dr_height_m: p.height_m,
                pos_std_enu_m: [self.cfg.align.position_sigma_m; 3],
                mode,
                ..Default::default()
            });
            self.nav_seq += 1;
        }
        // The final epoch may lie a little before t_end: hold the last velocity up to it.
        let q_end = UnitQuaternion::from_matrix(&res.c_nb);
        let c_end = res.c_nb;
        let v_b_end = c_end.transpose() * res.vel_enu;
        if res.t_end_ns > dr.t_ns() {
            let _ = dr.update(res.t_end_ns, &c_end, &v_b_end);
        }
        let pos_end = dr.position();
        let state = NavState {
            t_ns: res.t_end_ns,
            pos: pos_end,
            vel_enu: res.vel_enu,
            q_nb: q_end,
        };
        let mut mech = Mechanization::new(state);
        if self.cfg.mode == Mode::PureSins {
            // Pure inertial: the vertical channel diverges within minutes (τ ≈ 570 s); hold it to
            // the height at alignment end, as a land INS without a barometer does.
            let _ = mech.set_vertical_channel(VerticalChannel::Damped {
                height_ref_m: pos_end.height_m,
                time_constant_s: 100.0,
            });
        }
        let mut kfc = kf_config(&self.cfg);
        kfc.initial.att_rad = Vector3::new(
            self.cfg.align.tilt_sigma_rad,
            self.cfg.align.tilt_sigma_rad,
            self.cfg.align.heading_sigma_rad,
        );
        kfc.initial.pos_m = Vector3::repeat(self.cfg.align.position_sigma_m);
        let Ok(kf) = Kf::new(kfc, &pos_end) else {
            // Validated in `new`; a failure here would be a bug in the configuration path.
            self.phase = Phase::Parked;
            return;
        };
        let eul = quat_to_euler(&q_end);
        out.align.push(AlignmentSolution {
            t_ns: res.t_end_ns,
            seq: self.align_seq,
            window_start_ns: t0_ns,
            q_nb: quat_to_array(&q_end),
            pitch_rad: eul.pitch_rad,
            roll_rad: eul.roll_rad,
            heading_rad: eul.heading_rad(),
            lat_rad: pos_end.lat_rad,
            lon_rad: pos_end.lon_rad,
            height_m: pos_end.height_m,
            vel_enu_m_per_s: res.vel_enu.into(),
            att_std_rad: kfc.initial.att_rad.into(),
            phase: align_phase::COMPLETE,
            status: 0,
        });
        self.align_seq += 1;
        let gate = if self.cfg.gate_chi2 > 0.0 {
            Some(Gate {
                vector_max_nis: Some(self.cfg.gate_chi2),
                component_max_nis: None,
            })
        } else {
            None
        };
        let dr_nav = DeadReckoner::new(pos_end, res.t_end_ns);
        self.phase = Phase::Navigating(Box::new(Navigating {
            mech,
            kf,
            dr: dr_nav,
            gate,
            last_ldv_ns: res.t_end_ns,
        }));
    }
}

/// The payload's mode code of a pipeline mode.
fn mode_code(mode: Mode) -> u32 {
    match mode {
        Mode::PureSins => nav_mode::PURE_SINS,
        Mode::Ldv1d => nav_mode::LDV_1D,
        Mode::Ldv2d => nav_mode::LDV_2D,
    }
}

/// Health bits of a navigating pipeline.
fn health_bits(
    n: &Navigating,
    mode: Mode,
    last_ldv_ns: Option<u64>,
    rejected_recently: u32,
) -> u32 {
    let mut h = 0;
    if mode != Mode::PureSins {
        let recent = last_ldv_ns.is_some_and(|t| t + 1_000_000_000 >= n.mech.state().t_ns);
        h |= if n.kf.pending_s() < 1.0 && recent {
            nav_health::LDV_AIDING
        } else {
            nav_health::COASTING
        };
    }
    if n.kf.health().last_step_repaired {
        h |= nav_health::COVARIANCE_REPAIRED;
    }
    if rejected_recently > 0 {
        h |= nav_health::INPUT_REJECTED;
    }
    h
}

fn nav_solution(n: &Navigating, st: &NavState, mode: u32, health: u32, seq: u64) -> NavSolution {
    let eul = quat_to_euler(&st.q_nb);
    let sig = n.kf.sigmas(&st.pos);
    let dr = n.dr.position();
    NavSolution {
        t_ns: st.t_ns,
        seq,
        lat_rad: st.pos.lat_rad,
        lon_rad: st.pos.lon_rad,
        height_m: st.pos.height_m,
        vel_enu_m_per_s: st.vel_enu.into(),
        q_nb: quat_to_array(&st.q_nb),
        pitch_rad: eul.pitch_rad,
        roll_rad: eul.roll_rad,
        heading_rad: eul.heading_rad(),
        dr_lat_rad: dr.lat_rad,
        dr_lon_rad: dr.lon_rad,
        dr_height_m: dr.height_m,
        pos_std_enu_m: sig.pos_m.into(),
        vel_std_enu_m_per_s: sig.vel_m_per_s.into(),
        att_std_rad: sig.att_rad.into(),
        gyro_bias_rad_per_s: n.kf.gyro_bias().into(),
        accel_bias_m_per_s2: n.kf.accel_bias().into(),
        mode,
        health,
    }
}

/// Body-frame covariance of the LDV velocity of one sample, from the spec sheet's per-beam
/// relative noise propagated through eq (4)–(5) (or eq 6), plus the configured floor for
/// unmodelled effects on every axis (in 1-D mode that floor is all the filter is told about the
/// vertical jolt the forward beam mistakes for speed — as in the paper).
fn ldv_covariance(cfg: &FusionConfig, c_bl: &Matrix3<f64>, s: &LdvDoppler) -> Matrix3<f64> {
    let g = &cfg.ldv.geometry;
    let (sa, ca) = g.inclination_rad.sin_cos();
    let lam = g.wavelength_m;
    let s1 = cfg.ldv.noise_rel[0] * s.doppler_fwd_hz.abs();
    let s2 = cfg.ldv.noise_rel[1] * s.doppler_bwd_hz.abs();
    let floor = cfg.extra_velocity_noise_m_per_s.powi(2);
    let mut r_l = Matrix3::from_diagonal_element(floor);
    match cfg.mode {
        Mode::Ldv1d => {
            let a = lam / (2.0 * ca);
            r_l[(1, 1)] += (a * s1).powi(2);
        }
        _ => {
            // v_f = a (f1 + f2), v_u = −b (f1 − f2): var, var and covariance −ab(σ1² − σ2²).
            let a = lam / (4.0 * ca);
            let b = lam / (4.0 * sa);
            r_l[(1, 1)] += a * a * (s1 * s1 + s2 * s2);
            r_l[(2, 2)] += b * b * (s1 * s1 + s2 * s2);
            let c = -a * b * (s1 * s1 - s2 * s2);
            r_l[(1, 2)] += c;
            r_l[(2, 1)] += c;
        }
    }
    c_bl * r_l * c_bl.transpose()
}

fn align_config(cfg: &FusionConfig) -> AlignConfig {
    AlignConfig {
        window_s: cfg.align.window_s,
        k1_fraction: cfg.align.epoch1_fraction,
        model: match cfg.align.model {
            AlignModelName::Paper => AlignModel::Paper,
            AlignModelName::Refined => AlignModel::Refined,
        },
        ..AlignConfig::default()
    }
}

fn kf_config(cfg: &FusionConfig) -> KfConfig {
    let spec = kf::ImuSpec {
        gyro_bias_deg_per_h: cfg.imu.gyro_bias_rad_per_s.to_degrees() * 3600.0,
        arw_deg_per_sqrt_h: cfg.imu.gyro_arw_rad_per_sqrt_s.to_degrees() * 60.0,
        accel_bias_ug: cfg.imu.accel_bias_m_per_s2 / 9.806_65e-6,
        vrw_ug_per_sqrt_hz: cfg.imu.accel_vrw_m_per_s_per_sqrt_s / 9.806_65e-6,
        gyro_bias_instability_deg_per_h: cfg.imu.gyro_bias_instability_rad_per_s.to_degrees()
            * 3600.0,
        accel_bias_instability_ug: cfg.imu.accel_bias_instability_m_per_s2 / 9.806_65e-6,
        bias_instability_time_s: 3600.0,
    };
    let mut k = KfConfig::from_imu_spec(
        &spec,
        InitialSigmas {
            att_rad: Vector3::new(
                cfg.align.tilt_sigma_rad,
                cfg.align.tilt_sigma_rad,
                cfg.align.heading_sigma_rad,
            ),
            vel_m_per_s: Vector3::repeat(0.05),
            pos_m: Vector3::repeat(cfg.align.position_sigma_m),
            gyro_bias_rad_per_s: Vector3::zeros(),
            accel_bias_m_per_s2: Vector3::zeros(),
        },
    );
    k.velocity_model = match cfg.velocity_model {
        VelocityModelName::Paper => VelocityModel::Paper,
        VelocityModelName::AttitudeCoupled => VelocityModel::AttitudeCoupled,
    };
    k
}

/// The navigation core's view of an IMU payload (not validated: see [`Increment::validate`]).
pub fn increment_of(s: &ImuIncrement) -> Increment {
    Increment {
        t_ns: s.t_ns,
        dt_s: s.interval_ns as f64 * NS,
        dtheta: Vector3::from(s.dtheta_rad),
        dv: Vector3::from(s.dv_m_per_s),
    }
}

/// An LDV-sample error naming the sample.
fn ldv_error(s: &LdvDoppler, e: impl std::fmt::Display) -> SampleError {
    SampleError::Ldv {
        seq: s.seq,
        t_ns: s.t_ns,
        why: e.to_string(),
    }
}

/// Streams whose order [`run_streams`] fixes at equal timestamps.
const RANK_IMU: u8 = 0;
const RANK_LDV: u8 = 1;

/// Drives `fusion` over recorded IMU and LDV samples in processing order (sensor time, IMU
/// before LDV at equal stamps), handing every call's outputs to `sink`. This is the offline
/// runner's whole loop; the services feed the same `push_*` calls in the same order from their
/// time-ordered merge. Returns the rejected samples' errors (the run continues past them).
pub fn run_streams(
    fusion: &mut Fusion,
    imu: &[ImuIncrement],
    ldv: &[LdvDoppler],
    mut sink: impl FnMut(&Outputs),
) -> Vec<SampleError> {
    run_streams_until(fusion, imu, ldv, |o| {
        sink(o);
        true
    })
}

/// [`run_streams`] that stops as soon as `sink` returns `false` (e.g. once the alignment is
/// complete, for alignment-only studies).
pub fn run_streams_until(
    fusion: &mut Fusion,
    imu: &[ImuIncrement],
    ldv: &[LdvDoppler],
    mut sink: impl FnMut(&Outputs) -> bool,
) -> Vec<SampleError> {
    let mut out = Outputs::default();
    let mut errors = Vec::new();
    let (mut i, mut j) = (0, 0);
    while i < imu.len() || j < ldv.len() {
        let take_imu = match (imu.get(i), ldv.get(j)) {
            (Some(a), Some(b)) => merge_key(a.t_ns, RANK_IMU) <= merge_key(b.t_ns, RANK_LDV),
            (Some(_), None) => true,
            _ => false,
        };
        out.clear();
        let r = if take_imu {
            i += 1;
            fusion.push_imu(&imu[i - 1], &mut out)
        } else {
            j += 1;
            fusion.push_ldv(&ldv[j - 1], &mut out)
        };
        if let Err(e) = r {
            errors.push(e);
        }
        if !sink(&out) {
            break;
        }
    }
    errors
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{CalibrationFile, PAPER_2018_SENSORS, SensorFile};
    use ldvnav_nav::earth::{gravity_enu, omega_ie_enu};

    /// A window too short for eq (24) (U(t_k1) and U(t_k2) nearly parallel) is reported as an
    /// error, published as a FAILED alignment and counted; the pipeline keeps running.
    #[test]
    fn failed_alignment_is_reported_not_swallowed() {
        let mut sheet = SensorFile::parse_str("paper-2018.toml", PAPER_2018_SENSORS).unwrap();
        sheet.align.window_s = 2.0;
        let start = Geodetic::from_deg(28.2, 112.9, 50.0);
        let mut f =
            Fusion::new(sheet.to_config(Mode::Ldv2d, start, &CalibrationFile::default())).unwrap();
        let g = sheet.ldv_geometry();
        // Level, facing north, crawling forward at 1 m/s: increments of a parked IMU are
        // enough to reach the solve.
        let w = omega_ie_enu(start.lat_rad);
        let fz = -gravity_enu(start.lat_rad, start.height_m);
        let v = Vector3::new(0.0, 1.0, 0.0);
        let mut out = Outputs::default();
        let mut errors = Vec::new();
        for k in 1..=1000u64 {
            let t_ns = k * 5_000_000;
            let imu = ImuIncrement {
                t_ns,
                seq: k,
                interval_ns: 5_000_000,
                dtheta_rad: (w * 0.005).into(),
                dv_m_per_s: (fz * 0.005).into(),
                status: imu_status::GYRO_VALID | imu_status::ACCEL_VALID,
                reserved: 0,
            };
            if let Err(e) = f.push_imu(&imu, &mut out) {
                errors.push(e);
            }
            if k % 2 == 0 {
                let ldv = LdvDoppler {
                    t_ns,
                    seq: k / 2,
                    doppler_fwd_hz: g.doppler_hz(Beam::Forward, &v),
                    doppler_bwd_hz: g.doppler_hz(Beam::Backward, &v),
                    status: ldv_status::BOTH_VALID,
                    reserved: 0,
                };
                if let Err(e) = f.push_ldv(&ldv, &mut out) {
                    errors.push(e);
                }
            }
        }
        assert!(
            errors
                .iter()
                .any(|e| matches!(e, SampleError::AlignmentFailed { .. })),
            "{errors:?}"
        );
        assert!(f.counters().align_failures >= 1);
        assert!(!f.is_navigating());
    }
}
