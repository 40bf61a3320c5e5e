//! Mode `gnss-ins`: loosely coupled GNSS/INS without an LDV (`ldvnav_nav::kf_gnss`).
//!
//! # Alignment from GNSS
//! No LDV, so no eq (8)–(24): the navigator waits for a fix while the vehicle moves at
//! `gnss_ins.align_speed_m_per_s` or faster. Level: the mean specific force since the previous
//! fix against the GNSS acceleration plus gravity (f^n = a^n − g^n; a^n from the two fixes'
//! velocities, zero when the receiver gives none), heading: the GNSS track (the fix velocity,
//! or the displacement since the previous fix), taken as the body's forward axis (no
//! sideslip). Both pairs make a TRIAD solution for C_b^n; the filter starts there with the
//! sheet's tilt and heading σ (the track's own σ_v/speed when larger) and refines it: a land
//! vehicle's accelerations and turns make tilt and heading observable through the GNSS
//! velocity and position.
//!
//! # Fixes at their own stamps
//! A fix stamped between two IMU epochs splits the increment that spans it (`stamps::Pacer`,
//! linear shares of Δθ, Δv), so the update sees the state at the fix's instant; solutions stay
//! at IMU epochs. A fix on a tick (the simulator's) is applied at that epoch.
//!
//! # Outages
//! Nothing special: the filter predicts with the IMU's process noise until the next fix; a
//! solution more than [`COAST_AFTER_NS`] after the last applied fix carries `COASTING`.

use ldvnav_nav::earth::{self, Geodetic};
use ldvnav_nav::kf_beam::GnssFix;
use ldvnav_nav::kf_gnss::{GnssInsConfig, GnssInsFilter, GnssReport};
use ldvnav_nav::mech::Mechanization;
use ldvnav_nav::state::{Increment, NavState};
use ldvnav_samples::{
    FilterStatus, GpsFix, ImuIncrement, NavSolution, filter_decision, gps_status, nav_health,
    nav_mode,
};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

use crate::SampleSink;
use crate::frontend::Frontend;
use crate::navigator::{FilterEstimates, solution_of};
use crate::stamps::{Pacer, Step, each_step};
use crate::{Counters, FusionConfig, FusionError, Outputs, SampleError, kf_config};

/// A solution this long after the last applied fix is flagged `COASTING` [ns].
pub const COAST_AFTER_NS: u64 = 1_500_000_000;

const NS: f64 = 1e-9;

/// Unmodelled acceleration across an IMU gap, 1σ [m/s²] (a car's typical manoeuvre; the same
/// value the velocity navigator bridges its gaps with).
const GAP_ACCEL_SIGMA_M_PER_S2: f64 = 1.0;

/// What the aligner keeps between fixes.
#[derive(Debug, Default, Clone, Copy)]
pub(crate) struct Level {
    /// Σ Δv (raw) since the previous fix [m/s] and Σ dt [s].
    pub dv_sum: Vector3<f64>,
    pub dt_sum: f64,
    /// The previous valid fix.
    pub prev: Option<GpsFix>,
}

struct Running {
    pacer: Pacer<GpsFix>,
    mech: Mechanization,
    filter: GnssInsFilter,
    last_fix_ns: u64,
    last_rate_b: Vector3<f64>,
    updates: u64,
    rejections: u64,
}

/// The GNSS/INS navigation half (see the module documentation).
pub struct GnssNavigator {
    cfg: FusionConfig,
    fe: Frontend,
    level: Level,
    run: Option<Box<Running>>,
    /// Filter status of fixes applied outside an IMU call (published with the next one).
    held: Vec<FilterStatus>,
    nav_seq: u64,
    status_seq: u64,
    gated: u64,
}

impl GnssNavigator {
    /// A navigator waiting for a moving fix.
    pub fn new(cfg: FusionConfig) -> Result<Self, FusionError> {
        GnssInsFilter::new(filter_config(&cfg), &cfg.start).map_err(FusionError::Filter)?;
        Ok(Self {
            fe: Frontend::new(&cfg),
            cfg,
            level: Level::default(),
            run: None,
            held: Vec::new(),
            nav_seq: 0,
            status_seq: 0,
            gated: 0,
        })
    }

    fn run_steps(
        &mut self,
        mut steps: Vec<Step<GpsFix>>,
        out: &mut Outputs,
    ) -> Result<(), SampleError> {
        let r = each_step(&mut steps, |step| match step {
            Step::Imu { s, inc, end } => self.imu_step(&s, &inc, end, out),
            Step::Ldv { t_ns, item } => self.fix_step(t_ns, &item, out),
        });
        if let Some(run) = self.run.as_deref_mut() {
            run.pacer.recycle(steps);
        }
        r
    }

    fn imu_step(
        &mut self,
        s: &ImuIncrement,
        inc: &Increment,
        end: bool,
        out: &mut Outputs,
    ) -> Result<(), SampleError> {
        let Some(r) = self.run.as_deref_mut() else {
            return Ok(());
        };
        let t0 = r.mech.state().t_ns;
        if s.t_ns <= t0 {
            return Ok(());
        }
        // The first increment after an alignment at a fix between ticks: only its share after
        // the fix's instant.
        let start = s.t_ns.saturating_sub(s.interval_ns);
        let inc = if start < t0 {
            let share = (s.t_ns - t0) as f64 / s.interval_ns.max(1) as f64;
            Increment {
                dt_s: (s.t_ns - t0) as f64 * NS,
                dtheta: inc.dtheta * share,
                dv: inc.dv * share,
                ..*inc
            }
        } else if start > t0 {
            // An IMU gap: carry the state across at constant velocity with the gap's
            // unmodelled acceleration in the covariance, then go on.
            let gap_s = (start - t0) as f64 * NS;
            bridge(&mut r.mech, &mut r.filter, start, gap_s);
            *inc
        } else {
            *inc
        };
        let comp = r.filter.compensate(&inc);
        r.mech.update(&comp).map_err(|source| SampleError::Imu {
            seq: s.seq,
            t_ns: s.t_ns,
            source,
        })?;
        r.last_rate_b = inc.dtheta / inc.dt_s;
        let st = *r.mech.state();
        r.filter
            .accumulate(&st, &r.mech.specific_force_n(), &comp)
            .map_err(|e| SampleError::Filter {
                t_ns: s.t_ns,
                source: e,
            })?;
        if end {
            let sol = self.solution(&st);
            self.nav_seq += 1;
            out.nav.push(sol);
        }
        Ok(())
    }

    fn solution(&self, st: &NavState) -> NavSolution {
        let r = self.run.as_deref().expect("navigating");
        let mut health = if st.t_ns.saturating_sub(r.last_fix_ns) <= COAST_AFTER_NS {
            nav_health::GNSS_AIDING
        } else {
            nav_health::COASTING
        };
        if r.filter.last_step_repaired() {
            health |= nav_health::COVARIANCE_REPAIRED;
        }
        health |= self.fe.input_health(st.t_ns);
        let est = FilterEstimates {
            sigmas: r.filter.sigmas(&st.pos),
            gyro_bias: r.filter.gyro_bias(),
            accel_bias: r.filter.accel_bias(),
        };
        // No dead reckoner without an LDV: the dead-reckoning fields repeat the solution.
        solution_of(st, &st.pos, &est, nav_mode::GNSS_INS, health, self.nav_seq)
    }

    fn fix_step(&mut self, t_ns: u64, s: &GpsFix, out: &mut Outputs) -> Result<(), SampleError> {
        let cfg = self.cfg;
        let Some(r) = self.run.as_deref_mut() else {
            return Ok(());
        };
        let fix = antenna_fix(&cfg, s);
        let mut st = *r.mech.state();
        let rep = r
            .filter
            .update_gnss(&mut st, &fix, &cfg.gnss.lever_arm_b, &r.last_rate_b)
            .map_err(|e| SampleError::GpsRefused {
                seq: s.seq,
                t_ns,
                source: e,
            })?;
        *r.mech.state_mut() = st;
        if rep.applied {
            r.last_fix_ns = t_ns;
            r.updates += 1;
        } else {
            r.rejections += rep.components as u64;
            self.gated += 1;
        }
        let status = status_of(&rep, t_ns, self.status_seq, r.updates, r.rejections);
        self.status_seq += 1;
        out.status.push(status);
        Ok(())
    }

    /// The first fix while moving fast enough starts the filter (module documentation).
    fn try_align(&mut self, s: &GpsFix) {
        let lv = std::mem::take(&mut self.level);
        self.level.prev = Some(*s);
        let Some(start) = track_start(&self.cfg, &lv, s) else {
            return;
        };
        let g = &self.cfg.gnss;
        let mut fc = filter_config(&self.cfg);
        fc.kf.initial.att_rad = start.att_sigma_rad;
        fc.kf.initial.vel_m_per_s = Vector3::repeat(start.vel_sigma_m_per_s);
        fc.kf.initial.pos_m =
            Vector3::from(s.pos_std_enu_m).map(|x| if x > 0.0 { x } else { g.position_sigma_m });
        let Ok(filter) = GnssInsFilter::new(fc, &start.state.pos) else {
            return;
        };
        let mech = Mechanization::new(start.state);
        self.run = Some(Box::new(Running {
            pacer: Pacer::new(0, true),
            mech,
            filter,
            last_fix_ns: s.t_ns,
            last_rate_b: Vector3::zeros(),
            updates: 0,
            rejections: 0,
        }));
    }
}

/// What the specific force and two GNSS fixes give (module documentation): the IMU's state
/// at the later fix and its 1σ attitude (tilt, tilt, heading) and velocity errors.
pub(crate) struct TrackStart {
    pub state: NavState,
    pub att_sigma_rad: Vector3<f64>,
    pub vel_sigma_m_per_s: f64,
}

/// The alignment from GNSS at fix `s`, given `lv` (the specific force summed since the
/// previous fix, and that fix): `None` until the vehicle moves at `gnss_ins.align_speed_m_per_s`
/// with a track good to `gnss_ins.align_heading_max_deg`. Shared by mode `gnss-ins` and the
/// aligner's `gnss-track` solver.
pub(crate) fn track_start(cfg: &FusionConfig, lv: &Level, s: &GpsFix) -> Option<TrackStart> {
    let prev = lv.prev?;
    let dt = s.t_ns.saturating_sub(prev.t_ns) as f64 * NS;
    if dt <= 0.0 || lv.dt_sum <= 0.0 || dt > 5.0 {
        return None;
    }
    let pos = geo(s);
    let g = &cfg.gnss;
    let both_vel = s.status & prev.status & gps_status::VELOCITY_VALID != 0;
    let (vel, sigma_v, accel) = if both_vel {
        let v = Vector3::from(s.vel_enu_m_per_s);
        let a = (v - Vector3::from(prev.vel_enu_m_per_s)) / dt;
        (v, g.velocity_sigma_m_per_s, a)
    } else {
        let d = earth::geodetic_to_enu(&pos, &geo(&prev));
        let sh = Vector3::from(s.pos_std_enu_m).xy().norm();
        (d / dt, std::f64::consts::SQRT_2 * sh / dt, Vector3::zeros())
    };
    let speed = vel.xy().norm();
    if speed < g.align_speed_m_per_s || sigma_v / speed > g.align_heading_max_rad {
        return None;
    }
    let f_b = lv.dv_sum / lv.dt_sum;
    let f_n = accel - earth::gravity_enu(pos.lat_rad, pos.height_m);
    let c_nb = triad(&f_b, &Vector3::new(0.0, 1.0, 0.0), &f_n, &vel)?;
    let q_nb = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(c_nb));
    // The IMU is the antenna minus the lever arm.
    let imu_pos = earth::enu_to_geodetic(&(-(c_nb * g.lever_arm_b)), &pos);
    let heading_sigma = g.align_heading_sigma_rad.max(sigma_v / speed);
    Some(TrackStart {
        state: NavState {
            t_ns: s.t_ns,
            pos: imu_pos,
            vel_enu: vel,
            q_nb,
        },
        att_sigma_rad: Vector3::new(
            g.align_tilt_sigma_rad,
            g.align_tilt_sigma_rad,
            heading_sigma,
        ),
        vel_sigma_m_per_s: sigma_v,
    })
}

impl SampleSink for GnssNavigator {
    /// True once aligned.
    fn is_navigating(&self) -> bool {
        self.run.is_some()
    }
    /// Health counters.
    fn counters(&self) -> Counters {
        Counters {
            ldv_gated: self.gated,
            covariance_repairs: self.run.as_ref().map_or(0, |r| r.filter.repairs()),
            ..self.fe.counters
        }
    }
    /// One IMU sample.
    fn push_imu(&mut self, s: &ImuIncrement, out: &mut Outputs) -> Result<(), SampleError> {
        out.status.append(&mut self.held);
        let inc = self.fe.imu(s)?;
        let Some(r) = self.run.as_deref_mut() else {
            self.level.dv_sum += inc.dv;
            self.level.dt_sum += inc.dt_s;
            return Ok(());
        };
        let mut steps = r.pacer.buffer();
        r.pacer.push_imu(s, &inc, &mut steps);
        self.run_steps(steps, out)
    }
    /// One GNSS fix: aligns on the first moving one, then updates the filter at its instant.
    fn push_gps(&mut self, s: &GpsFix, _out: &mut Outputs) -> Result<(), SampleError> {
        check_fix(s)?;
        if s.status & gps_status::POSITION_VALID == 0 {
            return Ok(());
        }
        let Some(r) = self.run.as_deref_mut() else {
            self.try_align(s);
            return Ok(());
        };
        let mut steps = r.pacer.buffer();
        if !r.pacer.push_ldv(s.t_ns, *s, &mut steps) {
            self.fe.counters.gps_stale += 1;
        }
        let mut out = Outputs::default();
        let res = self.run_steps(steps, &mut out);
        self.held.append(&mut out.status);
        res
    }

    /// No LDV in this mode.
    fn push_ldv(
        &mut self,
        _s: &ldvnav_samples::LdvDoppler,
        _out: &mut Outputs,
    ) -> Result<(), SampleError> {
        Ok(())
    }
}

/// The filter configuration from the sheet: the IMU part as every mode builds it, the scale
/// factors from the sheet's scale-factor σ (zero freezes them).
pub(crate) fn filter_config(cfg: &FusionConfig) -> GnssInsConfig {
    GnssInsConfig {
        kf: kf_config(cfg),
        gyro_scale_sigma: cfg.imu.gyro_scale_factor,
        accel_scale_sigma: cfg.imu.accel_scale_factor,
        scale_rw_per_sqrt_s: cfg.gnss.scale_rw_per_sqrt_s,
    }
}

fn geo(s: &GpsFix) -> Geodetic {
    Geodetic {
        lat_rad: s.lat_rad,
        lon_rad: s.lon_rad,
        height_m: s.height_m,
    }
}

/// The payload as the filter's fix: the receiver's σ, or the sheet's when it claims none.
pub(crate) fn antenna_fix(cfg: &FusionConfig, s: &GpsFix) -> GnssFix {
    let g = &cfg.gnss;
    let std = Vector3::from(s.pos_std_enu_m);
    let fallback = Vector3::new(g.position_sigma_m, g.position_sigma_m, g.vertical_sigma_m);
    GnssFix {
        pos: geo(s),
        vel_enu: (s.status & gps_status::VELOCITY_VALID != 0)
            .then(|| Vector3::from(s.vel_enu_m_per_s)),
        pos_std_m: std.zip_map(
            &fallback,
            |a, b| if a > 0.0 && a.is_finite() { a } else { b },
        ),
        vel_std_m_per_s: g.velocity_sigma_m_per_s,
    }
}

pub(crate) fn check_fix(s: &GpsFix) -> Result<(), SampleError> {
    let vals = [s.lat_rad, s.lon_rad, s.height_m]
        .into_iter()
        .chain(s.vel_enu_m_per_s)
        .chain(s.pos_std_enu_m);
    if vals.into_iter().any(|v| !v.is_finite()) || s.lat_rad.abs() > std::f64::consts::FRAC_PI_2 {
        return Err(SampleError::Gps {
            seq: s.seq,
            t_ns: s.t_ns,
        });
    }
    Ok(())
}

/// C_b^n from two vector pairs (TRIAD): the first pair exactly, the second in the plane.
fn triad(
    b1: &Vector3<f64>,
    b2: &Vector3<f64>,
    n1: &Vector3<f64>,
    n2: &Vector3<f64>,
) -> Option<Matrix3<f64>> {
    let frame = |a: &Vector3<f64>, b: &Vector3<f64>| {
        let t1 = a.try_normalize(1e-9)?;
        let t2 = t1.cross(b).try_normalize(1e-9)?;
        let t3 = t1.cross(&t2);
        Some(Matrix3::from_columns(&[t1, t2, t3]))
    };
    let mb = frame(b1, b2)?;
    let mn = frame(n1, n2)?;
    Some(mn * mb.transpose())
}

fn bridge(mech: &mut Mechanization, filter: &mut GnssInsFilter, t_ns: u64, gap_s: f64) {
    let mut st = *mech.state();
    let (rm, rn) = earth::radii(st.pos.lat_rad);
    let d = st.vel_enu * gap_s;
    st.pos.lat_rad += d.y / (rm + st.pos.height_m);
    st.pos.lon_rad += d.x / ((rn + st.pos.height_m) * st.pos.lat_rad.cos());
    st.pos.height_m += d.z;
    st.t_ns = t_ns;
    *mech.state_mut() = st;
    mech.reset_history();
    filter.inflate_gap(&st.pos, gap_s, GAP_ACCEL_SIGMA_M_PER_S2);
}

fn status_of(rep: &GnssReport, t_ns: u64, seq: u64, updates: u64, rejections: u64) -> FilterStatus {
    let mut decisions = 0;
    for i in 0..rep.components.min(8) as u32 {
        decisions |= if rep.applied {
            filter_decision::accepted(i)
        } else {
            filter_decision::rejected(i)
        };
    }
    // Four slots: the horizontal position and velocity innovations (E, N each).
    let pick = [0, 1, 3, 4];
    FilterStatus {
        t_ns,
        seq,
        innovation: pick.map(|k| rep.innovation[k]),
        innovation_std: pick.map(|k| rep.innovation_std[k]),
        nis: rep.nis,
        gate_threshold: rep.gate,
        num_components: rep.components as u32,
        decisions,
        updates_total: updates,
        rejections_total: rejections,
        ..Default::default()
    }
}
