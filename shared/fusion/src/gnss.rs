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
//! A receiver that gives no velocity (position-only fixes, as KF-GINS's GNSS files) has a
//! track too noisy between two fixes (√2 σ / 1 s, 3.5 m/s at σ = 2.5 m). Then the start
//! comes from the last rest instead: at rest (the specific force as gravity, without spread,
//! no rotation, the fixes still) the accelerometers give the level; from the rest on the IMU
//! navigates in that level frame with zero start velocity and heading 0, and at each fix the
//! heading is the rotation about the vertical that best fits the IMU's horizontal path since
//! the rest to the fixes' (least squares; σ = the fixes' σ over the path's spread about its
//! centroid). The filter starts once that σ is below [`POSITION_ONLY_HEADING_SIGMA_RAD`] (and
//! the sheet's `align_heading_sigma_deg`), with the IMU's own errors over the stretch in its
//! σ. Before it starts, the stretch is navigated again from the rest in the fitted heading (the
//! heading-0 frame's Earth rate and Coriolis terms are the true ones only for a car facing
//! north) and the rotation left is fitted. The start's velocity and position are the fitted
//! heading's rotation of the IMU's, so their errors are the heading error's rotation of them,
//! and the filter starts with that correlation (`GnssInsFilter::correlate_path_with_heading`)
//! for the fitted rotation's share of the heading σ; the rest of that σ (the stretch's gyro
//! errors, inflated for what the model leaves out) is the attitude's own. The start position
//! is the fit's, so its σ is the fit's (the fixes' σ/√m and the path's drift), not one fix's:
//! a fix's 2.5 m there, with the heading correlated, let the first fixes after the start turn
//! the heading by up to 1.7° (the drives' largest errors were those seconds). The level at
//! rest absorbed the accelerometers' horizontal bias, so the start's tilt error
//! is that bias's, and the filter starts with the two correlated
//! (`GnssInsFilter::correlate_level_with_accel_bias`): the horizontal acceleration error starts
//! near zero, as it is, instead of as the sum of two independent σ. Without a rest, the two-fix
//! track above (fast enough vehicles only).
//!
//! A caller that knows the state (KF-GINS starts from its configured initial state and σ)
//! starts the filter there instead (`GnssNavigator::start_at`); `ldvnav study gnss
//! --true-start` compares the two starts.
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
#[derive(Debug, Default, Clone)]
pub(crate) struct Level {
    /// Σ Δv (raw) since the previous fix [m/s] and Σ dt [s].
    pub dv_sum: Vector3<f64>,
    pub dt_sum: f64,
    /// Σ Δθ (raw) since the previous fix [rad].
    dtheta_sum: Vector3<f64>,
    /// Σ |Δv/dt|² since the previous fix (the spread of the specific force: vibration).
    f_sq_sum: f64,
    /// IMU steps since the previous fix.
    steps: u64,
    /// The previous valid fix.
    pub prev: Option<GpsFix>,
    /// Position-only fixes: the drive since the last rest, in a level frame of unknown heading.
    wander: Option<Box<Wander>>,
}

/// Position-only alignment (module documentation): the IMU navigates from the last rest with
/// the level from the rest's specific force, zero velocity and heading 0; the GNSS track of the
/// same stretch then gives the heading as the rotation about the vertical that fits the
/// IMU's horizontal path to the fixes'.
#[derive(Debug, Clone)]
struct Wander {
    mech: Mechanization,
    /// The rest position (the first rest fix).
    origin: Geodetic,
    /// Σ Δv and Σ dt over the rest [m/s, s].
    rest_dv: Vector3<f64>,
    rest_dt: f64,
    /// The rest's end [ns].
    moving_from_ns: u64,
    /// (IMU path, fix) ENU from `origin` at each fix since the rest began [m].
    pairs: Vec<(Vector3<f64>, Vector3<f64>)>,
    /// The increments since the rest's end, and how many of them each pair's path had.
    incs: Vec<Increment>,
    pair_incs: Vec<usize>,
    /// Horizontal σ of the fixes [m].
    sigma_h_m: f64,
    /// C_b^n of the rest in the level frame.
    c_rest: Matrix3<f64>,
}

/// The least-squares rotation about the vertical of the IMU path onto the fixes: the
/// centroids, Σ a·b and Σ a × b of the offsets from them, and the path's spread Σ |a|².
struct Fit {
    cw: Vector3<f64>,
    cn: Vector3<f64>,
    dot: f64,
    cross: f64,
    spread: f64,
}

impl Wander {
    fn fit(&self) -> Fit {
        let m = self.pairs.len().max(1) as f64;
        let (cw, cn) = self
            .pairs
            .iter()
            .fold((Vector3::zeros(), Vector3::zeros()), |(a, b), (p, q)| {
                (a + p / m, b + q / m)
            });
        let (mut dot, mut cross, mut spread) = (0.0, 0.0, 0.0);
        for (p, q) in &self.pairs {
            let (a, b) = ((p - cw).xy(), (q - cn).xy());
            dot += a.dot(&b);
            cross += a.x * b.y - a.y * b.x;
            spread += a.norm_squared();
        }
        Fit {
            cw,
            cn,
            dot,
            cross,
            spread,
        }
    }

    /// Navigates the stretch since the rest again with the rest's attitude turned by `yaw`
    /// about the vertical, replacing each pair's IMU path; false if the mechanization refuses.
    fn renavigate(&mut self, yaw: f64) -> bool {
        let rot = Rotation3::from_axis_angle(&Vector3::z_axis(), yaw).into_inner();
        self.c_rest = rot * self.c_rest;
        let q_nb =
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(self.c_rest));
        let mut mech = Mechanization::new(NavState {
            t_ns: self.moving_from_ns,
            pos: self.origin,
            vel_enu: Vector3::zeros(),
            q_nb,
        });
        let mut k = 0;
        for n in 0..=self.incs.len() {
            if n > 0 && mech.update(&self.incs[n - 1]).is_err() {
                return false;
            }
            while k < self.pairs.len() && self.pair_incs[k] == n {
                self.pairs[k].0 = earth::geodetic_to_enu(&mech.state().pos, &self.origin);
                k += 1;
            }
        }
        self.mech = mech;
        true
    }
}

/// Longest IMU-only stretch a position-only alignment uses [s]: the level frame's errors
/// (tilt from the bias, velocity from the tilt) grow with it.
const WANDER_MAX_S: f64 = 90.0;
/// At rest: the specific force's magnitude within this of gravity's [m/s²]; its spread over
/// the interval's samples within 3σ of the accelerometer noise plus a floor [m/s²]; its
/// direction within 10σ of the noise of the interval's mean plus a floor [rad] of the rest's so
/// far; the angular rate below this [rad/s] (0.1 °/s).
const REST_ACCEL_M_PER_S2: f64 = 0.05;
const REST_SPREAD_FLOOR_M_PER_S2: f64 = 1e-3;
const REST_TILT_FLOOR_RAD: f64 = 2e-5;
const REST_RATE_RAD_PER_S: f64 = 1.745e-3;
/// The position-only start's heading σ from the path fit [rad] (0.5°): a tighter start than
/// the two-fix track's, which a longer stretch buys at no cost on a good IMU.
pub const POSITION_ONLY_HEADING_SIGMA_RAD: f64 = 8.727e-3;

impl Level {
    /// One IMU increment (raw) before the alignment.
    pub(crate) fn imu(&mut self, inc: &Increment) {
        self.dv_sum += inc.dv;
        self.dt_sum += inc.dt_s;
        self.dtheta_sum += inc.dtheta;
        if inc.dt_s > 0.0 {
            self.f_sq_sum += (inc.dv / inc.dt_s).norm_squared();
        }
        self.steps += 1;
        if let Some(w) = self.wander.as_deref_mut() {
            if w.mech.update(inc).is_err() {
                self.wander = None;
            } else {
                w.incs.push(*inc);
            }
        }
    }

    /// One valid fix: the start, once there is one (see [`track_start`]).
    pub(crate) fn fix(&mut self, cfg: &FusionConfig, s: &GpsFix) -> Option<TrackStart> {
        let start = if s.status & gps_status::VELOCITY_VALID != 0 {
            self.wander = None;
            track_start(cfg, self, s)
        } else {
            self.position_only(cfg, s)
                .or_else(|| track_start(cfg, self, s))
        };
        self.dv_sum = Vector3::zeros();
        self.dt_sum = 0.0;
        self.dtheta_sum = Vector3::zeros();
        self.f_sq_sum = 0.0;
        self.steps = 0;
        self.prev = Some(*s);
        start
    }

    /// The position-only start: level at rest, heading from fitting the IMU's path since the
    /// rest to the fixes'.
    fn position_only(&mut self, cfg: &FusionConfig, s: &GpsFix) -> Option<TrackStart> {
        if self.prev.is_none() || self.dt_sum <= 0.0 || self.steps == 0 {
            return None;
        }
        let pos = geo(s);
        let sigma_h =
            Vector3::from(s.pos_std_enu_m).xy().norm().max(1e-3) / std::f64::consts::SQRT_2;
        let sigma_h = if s.pos_std_enu_m[0] > 0.0 {
            sigma_h
        } else {
            cfg.gnss.position_sigma_m
        };
        let f_b = self.dv_sum / self.dt_sum;
        let g = earth::gravity_enu(pos.lat_rad, pos.height_m);
        let n = self.steps as f64;
        let f_spread = (self.f_sq_sum / n - f_b.norm_squared()).max(0.0).sqrt();
        // The accelerometer noise of one sample and of the interval's mean, 1σ per axis.
        let vrw = cfg.imu.accel_vrw_m_per_s_per_sqrt_s;
        let sample_sigma = vrw * (n / self.dt_sum).sqrt();
        let mean_sigma = vrw / self.dt_sum.sqrt();
        // The specific force's direction against the rest's so far: a start of motion tilts it
        // at first order (a/g) where its magnitude changes at second order only.
        let turned = self
            .wander
            .as_deref()
            .filter(|w| w.rest_dt > 0.0)
            .map_or(0.0, |w| {
                let r = w.rest_dv / w.rest_dt;
                (r.cross(&f_b).norm() / (r.norm() * f_b.norm()).max(1e-9)).asin()
            });
        let at_rest = (f_b.norm() - g.norm()).abs() < REST_ACCEL_M_PER_S2
            && f_spread < 3.0 * 3f64.sqrt() * sample_sigma + REST_SPREAD_FLOOR_M_PER_S2
            && turned < 10.0 * mean_sigma / g.norm() + REST_TILT_FLOOR_RAD
            && self.dtheta_sum.norm() / self.dt_sum < REST_RATE_RAD_PER_S;
        if at_rest {
            let (origin, rest_dv, rest_dt, mut pairs) = match self.wander.take() {
                // Still at rest: the same rest, its level averaged over it.
                Some(w) if w.pairs.iter().all(|(p, _)| p.norm() < 1e-6) => {
                    (w.origin, w.rest_dv, w.rest_dt, w.pairs)
                }
                _ => (pos, Vector3::zeros(), 0.0, Vec::new()),
            };
            let rest_dv = rest_dv + self.dv_sum;
            let rest_dt = rest_dt + self.dt_sum;
            let c_nb = triad(
                &(rest_dv / rest_dt),
                &Vector3::new(0.0, 1.0, 0.0),
                &(-g),
                &Vector3::new(0.0, 1.0, 0.0),
            )?;
            pairs.push((Vector3::zeros(), earth::geodetic_to_enu(&pos, &origin)));
            let pair_incs = vec![0; pairs.len()];
            let q_nb =
                UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(c_nb));
            self.wander = Some(Box::new(Wander {
                mech: Mechanization::new(NavState {
                    t_ns: s.t_ns,
                    pos: origin,
                    vel_enu: Vector3::zeros(),
                    q_nb,
                }),
                origin,
                rest_dv,
                rest_dt,
                moving_from_ns: s.t_ns,
                pairs,
                incs: Vec::new(),
                pair_incs,
                sigma_h_m: sigma_h,
                c_rest: c_nb,
            }));
            return None;
        }
        let w = self.wander.as_deref_mut()?;
        let st = *w.mech.state();
        if s.t_ns.saturating_sub(w.moving_from_ns) as f64 * NS > WANDER_MAX_S {
            self.wander = None;
            return None;
        }
        w.pairs.push((
            earth::geodetic_to_enu(&st.pos, &w.origin),
            earth::geodetic_to_enu(&pos, &w.origin),
        ));
        w.pair_incs.push(w.incs.len());
        w.sigma_h_m = w.sigma_h_m.max(sigma_h);
        let speed = st.vel_enu.xy().norm();
        let m = w.pairs.len() as f64;
        let Fit {
            dot, cross, spread, ..
        } = w.fit();
        let gc = &cfg.gnss;
        // The fit's heading σ: the fixes' horizontal σ over the path's spread about its
        // centroid (a rotation's least squares).
        let sigma_fit = w.sigma_h_m / spread.max(1e-9).sqrt();
        if speed < gc.align_speed_m_per_s
            || sigma_fit
                > gc.align_heading_sigma_rad
                    .min(POSITION_ONLY_HEADING_SIGMA_RAD)
        {
            return None;
        }
        // The level frame ran with heading 0, so its Earth rate and Coriolis terms were the true
        // ones only for a vehicle facing north (at 28° latitude a wrong heading tilts it by up
        // to 2 ω_ie cos L sin(α/2) ≈ 0.007°/s). Navigate the stretch again from the rest in the
        // fitted heading; what is left to fit is that heading's own error.
        if !w.renavigate(cross.atan2(dot)) {
            self.wander = None;
            return None;
        }
        let st = *w.mech.state();
        let Fit {
            cw, cn, dot, cross, ..
        } = w.fit();
        let alpha = cross.atan2(dot);
        let rot = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), alpha);
        // The IMU's own errors over the stretch, 1σ: the level from the accelerometer bias at
        // rest, then the gyro bias over the time since.
        let t = (s.t_ns - w.moving_from_ns) as f64 * NS + 0.5 * w.rest_dt;
        // At rest the level absorbed the horizontal accelerometer bias (that part of the tilt
        // is the bias's, in the covariance through `level_bias_map`); the rest is the gyro bias
        // over the time since.
        let tilt = (cfg.imu.gyro_bias_rad_per_s * t).max(1e-6);
        let heading = sigma_fit.hypot(cfg.imu.gyro_bias_rad_per_s * t);
        let vel = rot * st.vel_enu;
        // The velocity's error is the heading's rotation of it (in the covariance through
        // `heading_map`) plus what the tilt, the accelerometer bias (the level cancels it only
        // until the vehicle turns) and the accelerometer noise add over the stretch.
        let accel_bias = filter_config(cfg).kf.initial.accel_bias_m_per_s2.x;
        let vel_sigma = (g.norm() * tilt * t)
            .hypot(accel_bias * t)
            .hypot(cfg.imu.accel_vrw_m_per_s_per_sqrt_s * t.sqrt());
        // Position: the fitted path at this fix (the fixes' mean offset from the rotated path).
        let fitted = cn + rot * (earth::geodetic_to_enu(&st.pos, &w.origin) - cw);
        let up = w.pairs.iter().map(|(p, q)| q.z - p.z).sum::<f64>() / m;
        let here = earth::geodetic_to_enu(&st.pos, &w.origin);
        let enu = Vector3::new(fitted.x, fitted.y, here.z + up);
        let q_nb = rot * st.q_nb;
        let c_nb = q_nb.to_rotation_matrix().into_inner();
        let imu_pos = earth::enu_to_geodetic(&(enu - c_nb * gc.lever_arm_b), &w.origin);
        // Level at rest: Ĉ f̃ = (I − [φ×])(C f + C ∇) = −g^n, so φ × (−g^n) = C ∇ horizontally:
        // φ_E = −(C ∇)_N / g, φ_N = (C ∇)_E / g, with C the rest's C_b^n in the navigation
        // frame. The bias state is the correction to the estimate (zero at the start), the
        // truth's bias less the estimate's.
        let s_map = Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0) / g.norm();
        let c_rest = rot.to_rotation_matrix().into_inner() * w.c_rest;
        let level_bias_map = Some(s_map * c_rest);
        // A heading error δα of the fit turns the velocity and the path's offset from the
        // fixes' centroid: δv = δα ẑ × v, δr = δα ẑ × (r − c), with φ_U = −δα.
        let turn = |v: &Vector3<f64>| Vector3::new(v.y, -v.x, 0.0);
        let heading_map = Some(HeadingMap {
            j_v: turn(&vel),
            j_r: turn(&(fitted - cn)),
            fit_sigma_rad: sigma_fit,
        });
        // The position is the m fixes' mean offset from the path (its error σ/√m), plus the
        // path's own drift from the stretch's middle to its end; the heading's share of it is in
        // `heading_map`. One fix's σ here (2.5 m where the fit knows the position to 0.5 m)
        // let the first fixes after the start, each as noisy as that, pull the position and,
        // through its correlation with the heading, the heading.
        let sigma_u = if s.pos_std_enu_m[2] > 0.0 {
            s.pos_std_enu_m[2]
        } else {
            gc.vertical_sigma_m
        };
        let drift = vel_sigma * 0.5 * t;
        let pos_h = (w.sigma_h_m / m.sqrt()).hypot(drift);
        let pos_u = (sigma_u / m.sqrt()).hypot(drift);
        self.wander = None;
        Some(TrackStart {
            level_bias_map,
            heading_map,
            state: NavState {
                t_ns: s.t_ns,
                pos: imu_pos,
                vel_enu: vel,
                q_nb,
            },
            // Three times the 1σ: the model leaves out the Earth-rate and Coriolis terms of
            // the fitted heading's own error and the gyros' cross-coupling in the stretch's
            // turns.
            att_sigma_rad: Vector3::new(3.0 * tilt, 3.0 * tilt, 3.0 * heading),
            vel_sigma_m_per_s: 3.0 * vel_sigma,
            pos_sigma_m: Some(Vector3::new(pos_h, pos_h, pos_u)),
        })
    }
}

struct Running {
    pacer: Pacer<GpsFix>,
    mech: Mechanization,
    filter: GnssInsFilter,
    last_fix_ns: u64,
    last_rate_b: Vector3<f64>,
    updates: u64,
    rejections: u64,
    /// Sensor time of the next vehicle-constraint update [ns].
    next_constraint_ns: u64,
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
        let vehicle = self.cfg.gnss.vehicle;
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
        let mut st = *r.mech.state();
        r.filter
            .accumulate(&st, &r.mech.specific_force_n(), &comp)
            .map_err(|e| SampleError::Filter {
                t_ns: s.t_ns,
                source: e,
            })?;
        if let Some(v) = vehicle.filter(|_| st.t_ns >= r.next_constraint_ns) {
            r.next_constraint_ns = st.t_ns + v.interval_ns;
            if st.vel_enu.xy().norm() >= v.min_speed_m_per_s {
                r.filter
                    .update_vehicle_constraint(
                        &mut st,
                        &r.last_rate_b,
                        &v.point_lever_b,
                        v.sigma_m_per_s,
                    )
                    .map_err(|e| SampleError::Filter {
                        t_ns: s.t_ns,
                        source: e,
                    })?;
                *r.mech.state_mut() = st;
            }
        }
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
            sigmas: r
                .filter
                .sigmas_with(&st.pos, &r.mech.lat_trig_at(st.pos.lat_rad)),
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
        let Some(start) = self.level.fix(&self.cfg, s) else {
            return;
        };
        let g = &self.cfg.gnss;
        let pos_sigma =
            Vector3::from(s.pos_std_enu_m).map(|x| if x > 0.0 { x } else { g.position_sigma_m });
        let pos_sigma = start.pos_sigma_m.unwrap_or(pos_sigma);
        let _ = self.start_from(start, pos_sigma, s.t_ns);
    }

    /// Starts the filter at a given state instead of aligning from GNSS, as KF-GINS starts from
    /// its configured initial state: `att_sigma_rad` (tilt E, tilt N, heading), the velocity's
    /// 1σ per axis and the position's (ENU) 1σ; the sensor errors start from the sheet's σ.
    /// `state.t_ns` must be an IMU epoch not yet pushed.
    pub fn start_at(
        &mut self,
        state: NavState,
        att_sigma_rad: Vector3<f64>,
        vel_sigma_m_per_s: f64,
        pos_sigma_m: Vector3<f64>,
    ) -> Result<(), FusionError> {
        let start = TrackStart {
            state,
            att_sigma_rad,
            vel_sigma_m_per_s,
            level_bias_map: None,
            heading_map: None,
            pos_sigma_m: None,
        };
        self.start_from(start, pos_sigma_m, state.t_ns)
    }

    fn start_from(
        &mut self,
        start: TrackStart,
        pos_sigma_m: Vector3<f64>,
        t_ns: u64,
    ) -> Result<(), FusionError> {
        self.level = Level::default();
        let mut fc = filter_config(&self.cfg);
        fc.kf.initial.att_rad = start.att_sigma_rad;
        fc.kf.initial.vel_m_per_s = Vector3::repeat(start.vel_sigma_m_per_s);
        fc.kf.initial.pos_m = pos_sigma_m;
        let mut filter = GnssInsFilter::new(fc, &start.state.pos).map_err(FusionError::Filter)?;
        if let Some(m) = &start.level_bias_map {
            filter.correlate_level_with_accel_bias(m);
        }
        if let Some(h) = &start.heading_map {
            filter.correlate_path_with_heading(
                &start.state.pos,
                &h.j_v,
                &h.j_r,
                h.fit_sigma_rad.min(start.att_sigma_rad.z),
            );
        }
        let mech = Mechanization::new(start.state);
        self.run = Some(Box::new(Running {
            pacer: Pacer::new(0, true),
            mech,
            filter,
            last_fix_ns: t_ns,
            last_rate_b: Vector3::zeros(),
            updates: 0,
            rejections: 0,
            next_constraint_ns: t_ns,
        }));
        Ok(())
    }
}

/// What the specific force and two GNSS fixes give (module documentation): the IMU's state
/// at the later fix and its 1σ attitude (tilt, tilt, heading) and velocity errors.
pub(crate) struct TrackStart {
    pub state: NavState,
    pub att_sigma_rad: Vector3<f64>,
    pub vel_sigma_m_per_s: f64,
    /// A level from the accelerometers at rest: the map from the accelerometer bias error
    /// state to the attitude error it left (`GnssInsFilter::correlate_level_with_accel_bias`).
    pub level_bias_map: Option<Matrix3<f64>>,
    /// The start position's own 1σ (ENU) where it is not one fix's (a path fitted to many):
    /// `None` takes the fix's.
    pub pos_sigma_m: Option<Vector3<f64>>,
    /// A heading from rotating an IMU path onto the fixes: the velocity's and the position's
    /// derivatives by the heading error state φ_U, (j_v, j_r) ENU
    /// (`GnssInsFilter::correlate_path_with_heading`).
    pub heading_map: Option<HeadingMap>,
}

/// How a fitted heading's error moves the start's velocity and position (see
/// `GnssInsFilter::correlate_path_with_heading`).
pub(crate) struct HeadingMap {
    /// ∂v/∂φ_U and ∂r/∂φ_U, ENU [m/s/rad], [m/rad].
    pub j_v: Vector3<f64>,
    pub j_r: Vector3<f64>,
    /// 1σ of the part of the heading error that the velocity and the position share: the
    /// rotation fitted to the fixes [rad]. The rest of the start's heading σ (the stretch's
    /// gyro errors after the fit's rotation) is the attitude's alone.
    pub fit_sigma_rad: f64,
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
        level_bias_map: None,
        heading_map: None,
        pos_sigma_m: None,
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
            self.level.imu(&inc);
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
    const G0: f64 = 9.806_65;
    let mut kf = kf_config(cfg);
    // Under gravity the accelerometer triad's non-orthogonality reads as a constant bias of
    // g × the angle (the scale factors have states of their own).
    let bias = kf.initial.accel_bias_m_per_s2;
    kf.initial.accel_bias_m_per_s2 = bias.map(|b| b.hypot(G0 * cfg.imu.accel_nonorthogonality_rad));
    GnssInsConfig {
        kf,
        gyro_scale_sigma: cfg.imu.gyro_scale_factor,
        accel_scale_sigma: cfg.imu.accel_scale_factor,
        scale_rw_per_sqrt_s: cfg.gnss.scale_rw_per_sqrt_s,
        gyro_nonorthogonality_sigma_rad: cfg.imu.gyro_nonorthogonality_rad,
        vehicle_mount_sigma_rad: cfg.gnss.vehicle.map_or(0.0, |v| v.mount_sigma_rad),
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
