//! Mode `ldv-beam`: the navigation half with the beam-level filter (`ldvnav_nav::kf_beam`):
//! each beam's own Doppler measurement, zero lateral velocity, ZUPTs at stops, the
//! LDV scale and mounting estimated online, per-beam fault detection and exclusion, optional
//! GNSS aiding and a recording for the fixed-interval smoother (`ldvnav run --smooth`).
//!
//! This module is the navigator itself (input, pacing, the SINS and filter steps, the
//! outputs); [`window`] starts it by re-navigating the alignment window in two passes,
//! [`resume`] snapshots and resumes it, [`smoothing`] is the smoother's backward pass.

mod resume;
mod smoothing;
mod window;

use std::collections::VecDeque;

use ldvnav_nav::attitude::Euler;
use ldvnav_nav::dr::DeadReckoner;
use ldvnav_nav::earth::Geodetic;
use ldvnav_nav::kf_beam::{BeamConfig, BeamFilter, BeamReport, Decision, GnssFix, NB, component};
use ldvnav_nav::ldv::{self, mounting_dcm};
use ldvnav_nav::mech::Mechanization;
use ldvnav_nav::state::NavState;
use ldvnav_samples::{
    FilterStatus, GpsFix, ImuIncrement, LdvDoppler, NavSolution, filter_decision, gps_status,
    ldv_status, nav_health, nav_mode,
};
use nalgebra::{SVector, Vector3};

use crate::SampleSink;
use crate::frontend::{Frontend, LdvReading};
use crate::gap::{self, GapBridge};
use crate::navigator::{FilterEstimates, solution_of};
use crate::stamps::{Pacer, Step};
use crate::{Counters, FusionConfig, FusionError, Outputs, SampleError, kf_config};
use ldvnav_nav::state::Increment;
use ldvnav_samples::Sample;

pub use smoothing::Smoothing;

/// Samples kept before the hand-over, in alignment windows: a window spans its driving time
/// plus the stops inside it (324 s for the replica's 300 s), so several windows' worth [-].
const BUFFER_WINDOWS: f64 = 4.0;

/// A smoother mark: the forward filter's correction at that LDV epoch (the navigation
/// solution stamped at the epoch was published before it).
#[derive(Debug, Clone, Copy)]
struct Mark {
    t_ns: u64,
    correction: SVector<f64, NB>,
}

struct Running {
    fe: Frontend,
    /// Measurement-instant order (`stamps`).
    pacer: Pacer<(LdvDoppler, LdvReading)>,
    mech: Mechanization,
    filter: BeamFilter,
    dr: DeadReckoner,
    last_ldv_ns: u64,
    /// Last LDV epoch at which a beam or the stop's zero velocity was used [ns]: the lateral
    /// constraint alone does not make the solution aided (the along-track error is then free).
    last_aided_ns: u64,
    /// Last GNSS fix fused (`beam.gnss_aiding`) [ns].
    last_fix_ns: Option<u64>,
    /// Resumed from a snapshot: the first IMU sample bridges the outage.
    bridge_pending: bool,
    /// Solutions before this time carry `RESUMED` [ns].
    resumed_until_ns: u64,
    /// IMU gaps (`crate::gap`).
    gap: GapBridge,
    next_mark_ns: u64,
    marks: Vec<Mark>,
}

/// The beam-level navigation half (see the module documentation).
pub struct BeamNavigator {
    cfg: FusionConfig,
    fe: Frontend,
    smoothing: bool,
    buffer: VecDeque<Sample>,
    run: Option<Box<Running>>,
    nav_seq: u64,
    status_seq: u64,
    ldv_gated: u64,
    covariance_repairs: u64,
}

impl BeamNavigator {
    /// A navigator waiting for its hand-over; `smoothing` records the forward pass for
    /// [`BeamNavigator::smoothing`].
    pub fn new(cfg: FusionConfig, smoothing: bool) -> Result<Self, FusionError> {
        BeamFilter::new(beam_config(&cfg, &Euler::default()), &cfg.start)
            .map_err(FusionError::Filter)?;
        Ok(Self {
            fe: Frontend::new(&cfg),
            cfg,
            smoothing,
            buffer: VecDeque::new(),
            run: None,
            nav_seq: 0,
            status_seq: 0,
            ldv_gated: 0,
            covariance_repairs: 0,
        })
    }

    /// The navigation state after the last sample (after the hand-over).
    pub fn state(&self) -> Option<NavState> {
        self.run.as_ref().map(|r| *r.mech.state())
    }

    /// The filter (after the hand-over), for its calibration estimates and faults.
    pub fn filter(&self) -> Option<&BeamFilter> {
        self.run.as_ref().map(|r| &r.filter)
    }

    fn buffer(&mut self, b: Sample) {
        let keep_ns = (self.cfg.align.window_s * BUFFER_WINDOWS * 1e9) as u64;
        let t = b.t_ns();
        self.buffer.push_back(b);
        while self.buffer.front().is_some_and(|f| f.t_ns() + keep_ns < t) {
            self.buffer.pop_front();
        }
    }

    /// Runs paced steps in order (after the hand-over); the first error is returned, the rest
    /// still run.
    fn run_steps(
        &mut self,
        mut steps: Vec<Step<(LdvDoppler, LdvReading)>>,
        out: &mut Outputs,
    ) -> Result<(), SampleError> {
        let result = self.run_steps_in(&mut steps, out);
        if let Some(r) = self.run.as_deref_mut() {
            r.pacer.recycle(steps);
        }
        result
    }

    fn run_steps_in(
        &mut self,
        steps: &mut Vec<Step<(LdvDoppler, LdvReading)>>,
        out: &mut Outputs,
    ) -> Result<(), SampleError> {
        let mut result = Ok(());
        let smoothing = self.smoothing;
        for step in steps.drain(..) {
            let Some(r) = self.run.as_deref_mut() else {
                break;
            };
            let r = match step {
                Step::Imu { s, inc, end } => r.imu_step(&s, &inc, end, self.nav_seq).map(|sol| {
                    if let Some(sol) = sol {
                        self.nav_seq += 1;
                        out.nav.push(sol);
                    }
                }),
                Step::Ldv {
                    t_ns,
                    item: (s, reading),
                } => {
                    // Inside an IMU gap the state is bridged to the instant first, and the
                    // stream gets the bridged solution there.
                    let bridged = r.bridge_gap_to(t_ns, self.nav_seq).map(|sol| {
                        if let Some(sol) = sol {
                            self.nav_seq += 1;
                            out.nav.push(sol);
                        }
                    });
                    let Some(r) = self.run.as_deref_mut() else {
                        break;
                    };
                    bridged.and(
                        r.ldv_step(&self.cfg, t_ns, &s, reading, smoothing)
                            .map(|x| {
                                if let Some((rep, status)) = x {
                                    self.account(&rep, status, out);
                                }
                            }),
                    )
                }
            };
            if result.is_ok() {
                result = r;
            }
        }
        result
    }

    fn push_ldv_screened(&mut self, s: &LdvDoppler, out: &mut Outputs) -> Result<(), SampleError> {
        let Some(r) = self.run.as_deref_mut() else {
            self.fe.ldv(&self.cfg, s)?;
            self.buffer(Sample::Ldv(*s));
            return Ok(());
        };
        let steps = r.arrive_ldv(&self.cfg, s)?;
        self.run_steps(steps, out)
    }

    fn account(&mut self, rep: &BeamReport, mut status: FilterStatus, out: &mut Outputs) {
        status.seq = self.status_seq;
        self.status_seq += 1;
        let rejected = rep
            .components
            .iter()
            .filter(|c| matches!(c.decision, Decision::Rejected | Decision::Excluded))
            .count() as u64;
        self.ldv_gated += rejected;
        if rep.covariance_repaired {
            self.covariance_repairs += 1;
        }
        status.rejections_total = self.ldv_gated;
        out.status.push(status);
    }
}

impl SampleSink for BeamNavigator {
    /// True once started.
    fn is_navigating(&self) -> bool {
        self.run.is_some()
    }
    /// Counters since the hand-over.
    fn counters(&self) -> Counters {
        let fe = self
            .run
            .as_ref()
            .map_or(self.fe.counters, |r| r.fe.counters);
        Counters {
            ldv_gated: self.ldv_gated,
            covariance_repairs: self.covariance_repairs,
            ..fe
        }
    }
    /// One IMU sample.
    fn push_imu(&mut self, s: &ImuIncrement, out: &mut Outputs) -> Result<(), SampleError> {
        match self.run.as_deref_mut() {
            None => {
                self.fe.imu(s)?;
                self.buffer(Sample::Imu(*s));
                Ok(())
            }
            Some(r) => {
                let steps = r.arrive_imu(s)?;
                self.run_steps(steps, out)
            }
        }
    }
    /// One LDV sample.
    fn push_ldv(&mut self, s: &LdvDoppler, out: &mut Outputs) -> Result<(), SampleError> {
        // One bad beam masks that beam, not the sample (`frontend::screen_ldv`).
        let (s, masked) = crate::frontend::screen_ldv(&self.cfg, s);
        let used = self.push_ldv_screened(&s, out);
        let fe = match self.run.as_deref_mut() {
            Some(r) => &mut r.fe,
            None => &mut self.fe,
        };
        fe.beam_masked(used, masked)
    }
    /// One GNSS fix: fused when `beam.gnss_aiding` is on, otherwise ignored.
    fn push_gps(&mut self, s: &GpsFix, _out: &mut Outputs) -> Result<(), SampleError> {
        match self.run.as_deref_mut() {
            None => {
                self.buffer(Sample::Gps(*s));
                Ok(())
            }
            Some(r) => r.gps(&self.cfg, s),
        }
    }
}

impl Running {
    /// An IMU sample in: checked, then paced.
    fn arrive_imu(
        &mut self,
        s: &ImuIncrement,
    ) -> Result<Vec<Step<(LdvDoppler, LdvReading)>>, SampleError> {
        let inc = self.fe.imu(s)?;
        let mut steps = self.pacer.buffer();
        self.pacer.push_imu(s, &inc, &mut steps);
        Ok(steps)
    }

    /// An LDV sample in: checked, then paced.
    fn arrive_ldv(
        &mut self,
        cfg: &FusionConfig,
        s: &LdvDoppler,
    ) -> Result<Vec<Step<(LdvDoppler, LdvReading)>>, SampleError> {
        let reading = self.fe.ldv(cfg, s)?;
        let mut steps = self.pacer.buffer();
        if !self.pacer.push_ldv(s.t_ns, (*s, reading), &mut steps) {
            self.fe.counters.ldv_stale += 1;
        }
        Ok(steps)
    }

    /// A SINS step over an increment or a part of one; at the IMU epoch, the solution.
    fn imu_step(
        &mut self,
        s: &ImuIncrement,
        inc: &Increment,
        end: bool,
        seq: u64,
    ) -> Result<Option<NavSolution>, SampleError> {
        if s.t_ns <= self.mech.state().t_ns {
            // Already in the state (a resumed filter gets its producer's recent history), or
            // a state bridged across an IMU gap past it.
            if self.gap.health(self.mech.state().t_ns) != 0 {
                self.fe.counters.imu_stale += 1;
            }
            return Ok(None);
        }
        if self.bridge_pending {
            self.bridge_pending = false;
            self.resumed_until_ns = s.t_ns + crate::navigator::RESUMED_FLAG_NS;
            crate::cannot_fail(
                &mut self.fe.counters.internal_errors,
                "bridging a resumed outage",
                crate::navigator::bridge(
                    &mut self.mech,
                    self.filter.kf_mut(),
                    s.t_ns.saturating_sub(s.interval_ns),
                ),
            );
        }
        let period_ns = self.fe.imu_period_ns;
        let Some(inc) = gap::prepare_increment(
            &mut self.gap,
            &mut self.mech,
            self.filter.kf_mut(),
            s,
            inc,
            period_ns,
        )
        .map_err(|e| SampleError::Filter {
            t_ns: s.t_ns,
            source: e,
        })?
        else {
            return Ok(None);
        };
        let st = crate::navigator::sins_step(&mut self.mech, self.filter.kf_mut(), s, &inc)?;
        self.gap.after_increment(&self.mech, inc.dt_s);
        Ok(end.then(|| self.solution(&st, seq)))
    }

    /// An LDV instant inside an IMU gap (`gap::gap_ahead`): the state bridged there, and its
    /// solution (flagged `IMU_GAP`).
    fn bridge_gap_to(&mut self, t_ns: u64, seq: u64) -> Result<Option<NavSolution>, SampleError> {
        let period_ns = self.fe.imu_period_ns;
        if t_ns <= self.last_ldv_ns
            || !gap::gap_ahead(self.mech.state().t_ns, t_ns, period_ns, self.gap.is_open())
        {
            return Ok(None);
        }
        self.gap
            .bridge_to(&mut self.mech, self.filter.kf_mut(), t_ns, period_ns, None)
            .map_err(|e| SampleError::Filter { t_ns, source: e })?;
        let st = *self.mech.state();
        Ok(Some(self.solution(&st, seq)))
    }

    fn solution(&self, st: &NavState, seq: u64) -> NavSolution {
        let kf = self.filter.kf();
        let recent = self.last_aided_ns + 1_000_000_000 >= st.t_ns;
        // Inside an IMU gap the solution is the LDV's dead reckoning at a held attitude:
        // neither aided nor coasting SINS.
        let mut health = if self.gap.is_open() {
            0
        } else if recent && kf.pending_s() < 1.0 {
            nav_health::LDV_AIDING
        } else {
            nav_health::COASTING
        };
        health |= self.gap.health(st.t_ns);
        if kf.health().last_step_repaired {
            health |= nav_health::COVARIANCE_REPAIRED;
        }
        health |= self.fe.input_health(st.t_ns);
        if st.t_ns < self.resumed_until_ns {
            health |= nav_health::RESUMED;
        }
        if self
            .last_fix_ns
            .is_some_and(|t| st.t_ns.saturating_sub(t) <= crate::gnss::COAST_AFTER_NS)
        {
            health |= nav_health::GNSS_AIDING;
        }
        // Fault exclusion in the solution itself, so a consumer of the navigation stream alone
        // sees it (the filter status carries the per-epoch decisions).
        let [fwd, bwd] = self.filter.excluded();
        if fwd.is_some() {
            health |= nav_health::FWD_BEAM_EXCLUDED;
        }
        if bwd.is_some() {
            health |= nav_health::BWD_BEAM_EXCLUDED;
        }
        let est = FilterEstimates {
            sigmas: kf.sigmas_with(&st.pos, &self.mech.lat_trig_at(st.pos.lat_rad)),
            gyro_bias: kf.gyro_bias(),
            accel_bias: kf.accel_bias(),
        };
        solution_of(
            st,
            &self.dr.position(),
            &est,
            nav_mode::LDV_BEAM,
            health,
            seq,
        )
    }

    /// One LDV measurement at its instant `t_ns`, the state propagated there.
    fn ldv_step(
        &mut self,
        cfg: &FusionConfig,
        t_ns: u64,
        s: &LdvDoppler,
        reading: LdvReading,
        smoothing: bool,
    ) -> Result<Option<(BeamReport, FilterStatus)>, SampleError> {
        if t_ns <= self.last_ldv_ns {
            return Ok(None);
        }
        self.last_ldv_ns = t_ns;
        let fwd = s.status & ldv_status::FWD_VALID != 0;
        let bwd = s.status & ldv_status::BWD_VALID != 0;
        // A stop: the front end's standstill, and really no beam at all (one beam valid at low
        // speed is a dropout of the other, not a stop).
        let standstill = reading == LdvReading::Standstill && !fwd && !bwd;
        let rate = self.fe.rate_at(t_ns);
        let mut st = *self.mech.state();
        let f_hz = [
            fwd.then_some(s.doppler_fwd_hz),
            bwd.then_some(s.doppler_bwd_hz),
        ];
        let rep = self
            .filter
            .update_ldv(&mut st, &rate, f_hz, standstill)
            .map_err(|e| crate::ldv_error(s, e))?;
        *self.mech.state_mut() = st;
        let used = [component::FWD, component::BWD, component::ZUPT]
            .iter()
            .any(|&i| rep.components[i].decision == Decision::Accepted);
        if used {
            self.last_aided_ns = t_ns;
        }
        self.dead_reckon(cfg, t_ns, s, &st, &rate, standstill);
        if smoothing && t_ns >= self.next_mark_ns {
            self.filter.kf_mut().smoother_mark(t_ns);
            self.marks.push(Mark {
                t_ns,
                correction: SVector::from_column_slice(&rep.correction),
            });
            self.next_mark_ns += cfg.beam.smoother_mark_ns;
        }
        let status = self.status(t_ns, &rep);
        Ok(Some((rep, status)))
    }

    /// The parallel dead reckoner: SINS attitude with the 2-D LDV velocity, calibrated with
    /// the filter's current scale and mounting estimates.
    fn dead_reckon(
        &mut self,
        cfg: &FusionConfig,
        t_ns: u64,
        s: &LdvDoppler,
        st: &NavState,
        rate: &Vector3<f64>,
        standstill: bool,
    ) {
        let c_nb = st.q_nb.to_rotation_matrix().into_inner();
        let both = s.status & ldv_status::BOTH_VALID == ldv_status::BOTH_VALID;
        let v_b = if standstill {
            Vector3::zeros()
        } else if both {
            let v_l = cfg
                .ldv
                .geometry
                .velocity_2d(s.doppler_fwd_hz, s.doppler_bwd_hz)
                / (1.0 + self.filter.scale());
            let w_nb = ldvnav_nav::kf::omega_nb_body(
                &self.filter.kf().compensated_rate(rate),
                &c_nb,
                &st.pos,
                &st.vel_enu,
            );
            ldv::imu_body_velocity(
                &v_l,
                &mounting_dcm(&self.filter.mounting()),
                &w_nb,
                &cfg.ldv.lever_arm_b,
                ldv::MEASURED_AXES_2D,
            )
        } else {
            return;
        };
        crate::dead_reckon_step(
            &mut self.dr,
            t_ns,
            &c_nb,
            &v_b,
            &mut self.fe.counters.internal_errors,
        );
    }

    fn status(&self, t_ns: u64, rep: &BeamReport) -> FilterStatus {
        let f = &self.filter;
        let sig = f.calibration_sigmas();
        let m = f.mounting();
        let mut status = FilterStatus {
            t_ns,
            num_components: 4,
            gate_threshold: f.config().fde.gate_nis,
            nis: rep.nis,
            updates_total: self.fe.counters.ldv_ok,
            ldv_calibration: [f.scale(), m.pitch_rad, m.yaw_rad],
            ldv_calibration_std: sig,
            ..Default::default()
        };
        if self.gap.health(t_ns) != 0 {
            status.decisions |= filter_decision::IMU_GAP;
        }
        for (i, c) in rep.components.iter().enumerate() {
            status.innovation[i] = c.innovation;
            status.innovation_std[i] = c.std;
            let i = i as u32;
            status.decisions |= match c.decision {
                Decision::Absent => 0,
                Decision::Accepted => filter_decision::accepted(i),
                Decision::Rejected => filter_decision::rejected(i),
                Decision::Excluded => filter_decision::excluded(i),
            };
        }
        for (i, fault) in rep.excluded.iter().enumerate() {
            if fault.is_some() {
                status.decisions |= filter_decision::excluded(i as u32);
            }
        }
        status
    }

    fn gps(&mut self, cfg: &FusionConfig, s: &GpsFix) -> Result<(), SampleError> {
        if !cfg.beam.gnss_aiding || s.status & gps_status::POSITION_VALID == 0 {
            return Ok(());
        }
        let fix = GnssFix {
            pos: Geodetic {
                lat_rad: s.lat_rad,
                lon_rad: s.lon_rad,
                height_m: s.height_m,
            },
            vel_enu: (s.status & gps_status::VELOCITY_VALID != 0)
                .then(|| Vector3::from(s.vel_enu_m_per_s)),
            pos_std_m: Vector3::from(s.pos_std_enu_m),
            vel_std_m_per_s: cfg.beam.gnss_velocity_sigma_m_per_s,
        };
        let rate = self.fe.rate_at(s.t_ns);
        let mut st = *self.mech.state();
        self.filter
            .update_gnss(&mut st, &fix, &cfg.beam.gnss_lever_arm_b, &rate, true)
            .map_err(|e| SampleError::Filter {
                t_ns: s.t_ns,
                source: e,
            })?;
        *self.mech.state_mut() = st;
        self.last_fix_ns = Some(s.t_ns);
        Ok(())
    }
}

/// The beam filter's configuration from the pipeline's: IMU part as the 15-state filter, LDV
/// from the spec sheet, starting from the configured calibration (scale k̂ = 1/k_cal − 1: the
/// calibration file's k multiplies velocities) and `mounting`.
fn beam_config(cfg: &FusionConfig, mounting: &Euler) -> BeamConfig {
    const G0: f64 = 9.806_65;
    let b = &cfg.beam;
    let mut kf = kf_config(cfg);
    // Under gravity the accelerometer triad's x and y non-orthogonality to z and its z scale
    // factor read as constant body-frame biases of g × the error: the bias states take them.
    let i = &mut kf.initial.accel_bias_m_per_s2;
    let g_nonorth = G0 * cfg.imu.accel_nonorthogonality_rad;
    *i = Vector3::new(
        i.x.hypot(g_nonorth),
        i.y.hypot(g_nonorth),
        i.z.hypot(G0 * cfg.imu.accel_scale_factor),
    );
    BeamConfig {
        kf,
        geometry: cfg.ldv.geometry,
        lever_arm_b_m: cfg.ldv.lever_arm_b,
        noise_rel: cfg.ldv.noise_rel,
        beam_noise_floor_m_per_s: b.beam_noise_floor_m_per_s,
        lateral_sigma_m_per_s: b.lateral_sigma_m_per_s,
        zupt_sigma_m_per_s: b.zupt_sigma_m_per_s,
        scale0: 1.0 / cfg.ldv.scale_factor - 1.0,
        scale_sigma0: b.scale_sigma,
        mounting0: *mounting,
        mount_sigma0_rad: b.mount_sigma_rad,
        scale_rw_per_sqrt_s: b.scale_rw_per_sqrt_s,
        mount_rw_rad_per_sqrt_s: b.mount_rw_rad_per_sqrt_s,
        gyro_nonorthogonality_sigma_rad: cfg.imu.gyro_nonorthogonality_rad,
        gyro_scale_sigma: cfg.imu.gyro_scale_factor,
        fde: b.fde,
    }
}
