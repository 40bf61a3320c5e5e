//! The paper's §1.2.3 calibration procedure on a calibration run (`ldvnav calibrate`): stop
//! detection, P and Q, the stationary alignment and the dead reckoning around the maths of
//! eq (28)–(29) in `ldvnav_nav::calib`.
//!
//! The car stands, then drives a straight road from a stop at P to a stop at Q. From that:
//! eq (28) k = s_GPS / s_LDV, and eq (29) the mounting heading θ between the GPS track (the
//! vehicle's heading) and the track dead-reckoned from the IMU heading and the LDV velocity.
//! The IMU heading comes from a stationary analytic alignment on the initial stop and free
//! inertial navigation through the run (a few minutes: the gyro-bias heading *drift* is
//! negligible). The alignment's own heading error, the east gyro error over Earth rate
//! (ε_E / (Ω cos L): 0.005 °/h of bias is 0.02°, the ARW over a 180 s stop 0.015°), goes into θ
//! one to one; with the GPS velocity's direction it is the larger part of θ's error.
//!
//! s_GPS (`--gps-distance`): `position-difference` is the paper's |Q − P| with P and Q averaged
//! over their stops; `combined` (default) also measures the same distance as |∫ v_GPS dt| from
//! the receiver's Doppler velocity and weights the two by their inverse variances from the
//! sheet's `[gps]` error model (`ldvnav_nav::calib`). Why: the position error is correlated
//! over minutes and barely cancels between P and Q (≈ 3 m 1σ on the replica's 4 km, ≈ 750 ppm
//! of k), the velocity's white error integrates to ≈ 1 m. `--gps-direction` does the same for
//! eq (29)'s GPS track direction: `line-fit` (the paper's line through the positions) or
//! `combined` (default) with the direction of ∫ v_GPS dt.

use ldvnav_nav::align::{AlignError, coarse_align_stationary, mean_rates};
use ldvnav_nav::attitude::wrap_pi;
use ldvnav_nav::calib::{
    CalibConfig, DirectionEstimate, DistanceEstimate, DistanceKind, TrackPoint, chord_direction,
    inverse_variance, inverse_variance_direction, ldv_distance_m, mean_point, mounting_heading,
    position_difference_distance, scale_factor_of_distances, velocity_direction, velocity_distance,
};
use ldvnav_nav::dr::DeadReckoner;
use ldvnav_nav::earth::{Geodetic, geodetic_to_enu};
use ldvnav_nav::kf;
use ldvnav_nav::mech::{Mechanization, VerticalChannel, VerticalChannelError};
use ldvnav_nav::state::{Increment, NavState};
use ldvnav_samples::{GpsFix, ImuIncrement, LdvDoppler, gps_status, ldv_status};
use nalgebra::{UnitQuaternion, Vector3};
use serde::Serialize;
use thiserror::Error;

use crate::config::{CalibrationFile, CalibrationLdv, SensorFile};
use crate::{FusionConfig, Mode, increment_of};

/// `--gps-distance`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum GpsDistance {
    /// |Q − P| from the stop-averaged GPS positions (the paper's eq 28).
    PositionDifference,
    /// |Q − P| and |∫ v_GPS dt| by inverse-variance weighting.
    Combined,
}

impl GpsDistance {
    /// The flag value.
    pub fn name(self) -> &'static str {
        match self {
            GpsDistance::PositionDifference => "position-difference",
            GpsDistance::Combined => "combined",
        }
    }
}

/// `--gps-direction`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum GpsDirection {
    /// The line fitted through the GPS positions (the paper's eq 29).
    LineFit,
    /// That and the direction of ∫ v_GPS dt by inverse-variance weighting.
    Combined,
}

impl GpsDirection {
    /// The flag value.
    pub fn name(self) -> &'static str {
        match self {
            GpsDirection::LineFit => "line-fit",
            GpsDirection::Combined => "combined",
        }
    }
}

/// The two methods of `ldvnav calibrate`: which GPS distance eq (28) uses and which GPS track
/// direction eq (29) uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Methods {
    /// eq (28).
    pub distance: GpsDistance,
    /// eq (29).
    pub direction: GpsDirection,
}

impl Methods {
    /// Position and velocity for both (the default).
    pub const COMBINED: Methods = Methods {
        distance: GpsDistance::Combined,
        direction: GpsDirection::Combined,
    };
    /// The paper's: GPS positions only.
    pub const POSITIONS_ONLY: Methods = Methods {
        distance: GpsDistance::PositionDifference,
        direction: GpsDirection::LineFit,
    };
}

/// Why a calibration run gave no calibration. The messages name what was wrong with the run
/// or the sheet and, where there is one, the way out.
#[derive(Debug, Error)]
pub enum CalibError {
    /// The recording has no IMU increment.
    #[error("no IMU data")]
    NoImu,
    /// No IMU increment before the end of the first stop.
    #[error("no IMU data in the first stop")]
    NoImuInFirstStop,
    /// Fewer than the two stops P and Q.
    #[error("calibration run needs a stop at P and a stop at Q; found {found} stops of ≥ 10 s")]
    TooFewStops {
        /// Stops of at least 10 s found.
        found: usize,
    },
    /// No GPS fix with POSITION_VALID.
    #[error("no valid GPS fix")]
    NoValidGps,
    /// No GPS fix between the stops P and Q.
    #[error("no GPS fix while driving from P to Q")]
    NoGpsWhileDriving,
    /// A velocity form was asked for and the receiver gave no velocity.
    #[error(
        "{flags} needs GPS velocity, and the recording has {fixes} GPS fixes with \
         VELOCITY_VALID; a receiver without velocity calibrates with \
         --gps-distance position-difference --gps-direction line-fit"
    )]
    NoGpsVelocity {
        /// The flags that asked for it.
        flags: &'static str,
        /// Fixes with VELOCITY_VALID.
        fixes: usize,
    },
    /// `--gps-distance combined` without the sheet's `[gps]` error model.
    #[error(
        "--gps-distance combined needs the GPS error model: the sensor sheet has no [gps] \
         section (add it, or use --gps-distance position-difference)"
    )]
    DistanceNeedsGpsModel,
    /// `--gps-direction combined` without the sheet's `[gps]` error model.
    #[error(
        "--gps-direction combined needs the GPS error model: the sensor sheet has no [gps] \
         section (add it, or use --gps-direction line-fit)"
    )]
    DirectionNeedsGpsModel,
    /// The drive bends: eq (28)–(29) would mean nothing.
    #[error(
        "not a straight calibration drive: the GPS positions lie {rms_m:.1} m (rms) off their \
         fitted line, more than {limit_m:.1} m ({}); eq (28)-(29) need one straight run \
         (the paper's calibration drive), so no calibration was written",
        straight_limit_reason(*.gps_sigma_m)
    )]
    NotStraight {
        /// RMS distance of the GPS positions from their line [m] (NaN: no fit).
        rms_m: f64,
        /// The limit [m].
        limit_m: f64,
        /// The sheet's GPS 1σ the limit comes from [m] (None: no `[gps]` error model).
        gps_sigma_m: Option<f64>,
    },
    /// Eq (28)–(29)'s maths refused its input.
    #[error(transparent)]
    Maths(#[from] ldvnav_nav::calib::CalibError),
    /// The stationary alignment on the first stop failed.
    #[error(transparent)]
    Alignment(#[from] AlignError),
    /// The dead reckoning's vertical channel refused its setting.
    #[error(transparent)]
    VerticalChannel(#[from] VerticalChannelError),
}

fn straight_limit_reason(gps_sigma_m: Option<f64>) -> String {
    match gps_sigma_m {
        Some(sigma) => format!("{STRAIGHT_FIT_SIGMAS} × the sheet's GPS 1σ of {sigma:.1} m"),
        None => "the limit without a [gps] error model".to_string(),
    }
}

/// Seconds of each stop next to the drive that the GPS velocity integral covers. The stop spans
/// come from the LDV (speed ≤ 0.05 m/s); a jerk-limited start stays below that for ≈ 1 s, so
/// 5 s inside the stop surely starts and ends at rest, where the displacement is Q − P. More of
/// the stop would add only velocity noise (0.05 m/s per 1 Hz fix at rest).
const VELOCITY_REST_MARGIN_S: f64 = 5.0;

/// What the calibration found, for reports.
#[derive(Debug, Clone, Serialize)]
pub struct CalibReport {
    /// Which s_gps `scale_factor` used and which GPS direction `mounting_heading_deg` used.
    pub methods: Methods,
    /// eq (28) with that s_gps: the calibration.
    pub scale_factor: f64,
    /// 1σ of `scale_factor` from the GPS error model [ppm] (None without a `[gps]` section).
    pub scale_factor_sigma_ppm: Option<f64>,
    /// eq (28) with the same s_gps over the 1-D velocity of eq (6) (the forward beam alone):
    /// the 1-D mode's scale factor.
    pub forward_beam_scale_factor: f64,
    /// eq (28) with the position difference.
    pub scale_factor_position_difference: f64,
    /// eq (28) with the combined distance (None without a `[gps]` section).
    pub scale_factor_combined: Option<f64>,
    /// eq (29) with that direction [°]: the calibration.
    pub mounting_heading_deg: f64,
    /// 1σ of `mounting_heading_deg` from the GPS error model [°] (the IMU's own heading error
    /// from the stationary alignment is not in it).
    pub mounting_heading_sigma_deg: Option<f64>,
    /// eq (29) with the GPS line fit [°].
    pub mounting_heading_line_fit_deg: f64,
    /// 1σ of `mounting_heading_line_fit_deg` [°].
    pub mounting_heading_line_fit_sigma_deg: Option<f64>,
    /// eq (29) with the GPS velocity direction alone [°].
    pub mounting_heading_velocity_deg: Option<f64>,
    /// 1σ of `mounting_heading_velocity_deg` [°].
    pub mounting_heading_velocity_sigma_deg: Option<f64>,
    /// eq (29) with the combined direction [°].
    pub mounting_heading_combined_deg: Option<f64>,
    /// GPS distance P→Q used [m].
    pub s_gps_m: f64,
    /// P→Q from the stop-averaged positions [m] and its 1σ from the model [m].
    pub s_gps_position_m: f64,
    /// 1σ of `s_gps_position_m` [m].
    pub s_gps_position_sigma_m: Option<f64>,
    /// P→Q as |∫ v_GPS dt| [m].
    pub s_gps_velocity_m: Option<f64>,
    /// 1σ of `s_gps_velocity_m` [m].
    pub s_gps_velocity_sigma_m: Option<f64>,
    /// LDV distance P→Q [m].
    pub s_ldv_m: f64,
    /// LDV distance P→Q from the forward beam alone (eq 6) [m].
    pub s_ldv_forward_beam_m: f64,
    /// RMS residual of the GPS line fit [m].
    pub gps_fit_rms_m: f64,
    /// RMS residual of the dead-reckoned line fit [m].
    pub dr_fit_rms_m: f64,
}

const NS: f64 = 1e-9;

/// Spans [start, end] (s) where the vehicle stands (no LDV sample reports motion) for ≥ 10 s.
fn stops(ldv: &[LdvDoppler], sensors: &SensorFile, end_s: f64) -> Vec<(f64, f64)> {
    let g = sensors.ldv_geometry();
    let mut out = Vec::new();
    let mut still_since: Option<f64> = Some(0.0);
    for s in ldv {
        let t = s.t_ns as f64 * NS;
        let moving = s.status & ldv_status::BOTH_VALID == ldv_status::BOTH_VALID
            && g.solve_2d(s.doppler_fwd_hz, s.doppler_bwd_hz).0.abs() > 0.05;
        match (moving, still_since) {
            (true, Some(t0)) => {
                if t - t0 >= 10.0 {
                    out.push((t0, t));
                }
                still_since = None;
            }
            (false, None) => still_since = Some(t),
            _ => {}
        }
    }
    if let Some(t0) = still_since
        && end_s - t0 >= 10.0
    {
        out.push((t0, end_s));
    }
    out
}

/// The whole procedure on in-memory streams.
pub fn calibrate(
    sensors: &SensorFile,
    imu: &[ImuIncrement],
    ldv: &[LdvDoppler],
    gps: &[GpsFix],
    methods: Methods,
) -> Result<CalibReport, CalibError> {
    let end_s = imu
        .last()
        .map(|s| s.t_ns as f64 * NS)
        .ok_or(CalibError::NoImu)?;
    let stops = stops(ldv, sensors, end_s);
    if stops.len() < 2 {
        return Err(CalibError::TooFewStops { found: stops.len() });
    }
    // P and Q: the stops around the longest drive.
    let (pi, _) = stops
        .windows(2)
        .enumerate()
        .map(|(i, w)| (i, w[1].0 - w[0].1))
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .ok_or(CalibError::TooFewStops { found: stops.len() })?;
    let (p_stop, q_stop) = (stops[pi], stops[pi + 1]);
    let first_stop = stops[0];

    let valid_gps: Vec<&GpsFix> = gps
        .iter()
        .filter(|g| g.status & gps_status::POSITION_VALID != 0)
        .collect();
    let g0 = valid_gps.first().ok_or(CalibError::NoValidGps)?;
    let origin = Geodetic {
        lat_rad: g0.lat_rad,
        lon_rad: g0.lon_rad,
        height_m: g0.height_m,
    };
    let gps_pts: Vec<TrackPoint> = valid_gps
        .iter()
        .map(|g| TrackPoint {
            t_s: g.t_ns as f64 * NS,
            enu: geodetic_to_enu(
                &Geodetic {
                    lat_rad: g.lat_rad,
                    lon_rad: g.lon_rad,
                    height_m: g.height_m,
                },
                &origin,
            ),
        })
        .collect();

    let start_pt = mean_point(&gps_pts, first_stop.0, first_stop.1)?;
    let start = ldvnav_nav::earth::enu_to_geodetic(&start_pt.enu, &origin);
    let cfg = sensors.to_config(Mode::Ldv2d, start, &CalibrationFile::default());
    // Stationary analytic alignment on the first stop. It must end before the car moves, but
    // on a jerk-limited start the car creeps (and the body pitches) for about a second below
    // the LDV's minimum speed before the beams see it: ending 1 s before the LDV reports
    // motion left 0.1 s of that in the window and 0.004° of heading error (noise-free test
    // below). So a first pass aligns on the first half of the stop, surely at rest, and finds
    // the onset from the IMU (`DeadReckoned::first_onset_s`); the second aligns up to it.
    let half_s = 0.5 * (first_stop.0 + first_stop.1);
    let mut run = dead_reckon(imu, ldv, &cfg, &origin, half_s)?;
    if let Some(onset) = run.first_onset_s
        && onset > half_s
    {
        run = dead_reckon(imu, ldv, &cfg, &origin, onset)?;
    }
    let DeadReckoned {
        track_b,
        ldv_vel,
        ldv_vel_1d,
        ..
    } = run;
    let ccfg = CalibConfig::default();
    // Integrate the LDV over the whole P→Q drive, from mid-stop to mid-stop.
    let (ta, tb) = (0.5 * (p_stop.0 + p_stop.1), 0.5 * (q_stop.0 + q_stop.1));
    let ta_ldv = ta.max(ldv_vel.first().map(|x| x.0).unwrap_or(ta));
    let s_ldv = ldv_distance_m(&ldv_vel, ta_ldv, tb, DistanceKind::Horizontal)?;
    // The same distance as the 1-D mode sees it (eq 6, forward beam only): eq (28) over the
    // 2-D velocity fits the mean of both beams' scales, which is not the forward beam's, so the
    // 1-D mode gets a scale factor of its own.
    let s_ldv_1d = ldv_distance_m(&ldv_vel_1d, ta_ldv, tb, DistanceKind::Horizontal)?;
    // eq (28)'s s_gps: the stop-averaged position difference, and (with the sheet's GPS model)
    // the GPS velocity integrated from rest at P to rest at Q.
    let model = sensors.gps_error_model();
    // The receiver reports velocity in the local ENU frame at each fix; the positions (tracks A
    // and B) are in the tangent plane at `origin`. Over the 4 km road the local north turns
    // against the origin's by Δλ sin L (≈ 0.017° at its far end), so the velocity is rotated
    // into the origin's frame (ECEF in between) before it is integrated: unrotated, its
    // direction disagreed with the positions' by 0.002° on the 0.9 km noise-free test below.
    let c_origin = ldvnav_nav::earth::c_en(&origin);
    let gps_vel: Vec<(f64, [f64; 2])> = gps
        .iter()
        .filter(|g| g.status & gps_status::VELOCITY_VALID != 0)
        .map(|g| {
            let here = Geodetic {
                lat_rad: g.lat_rad,
                lon_rad: g.lon_rad,
                height_m: g.height_m,
            };
            let v = c_origin
                * ldvnav_nav::earth::c_en(&here).transpose()
                * Vector3::from(g.vel_enu_m_per_s);
            (g.t_ns as f64 * NS, [v.x, v.y])
        })
        .collect();
    // The velocity forms need fixes with VELOCITY_VALID; the paper's forms need positions
    // only, so a receiver without velocity calibrates with `position-difference` / `line-fit`
    // (the velocity figures are then absent from the report), and only a method that asks for
    // the velocity fails without it.
    let wants_velocity =
        methods.distance == GpsDistance::Combined || methods.direction == GpsDirection::Combined;
    let use_velocity = |flags: &'static str| -> Result<bool, CalibError> {
        if gps_vel.len() >= 2 {
            Ok(true)
        } else if wants_velocity {
            Err(CalibError::NoGpsVelocity {
                flags,
                fixes: gps_vel.len(),
            })
        } else {
            Ok(false)
        }
    };
    let (pos, vel) = match &model {
        Some(m) => {
            let (pos, _, _) = position_difference_distance(&gps_pts, p_stop, q_stop, m)?;
            let from = (p_stop.1 - VELOCITY_REST_MARGIN_S).max(ta);
            let to = (q_stop.0 + VELOCITY_REST_MARGIN_S).min(tb);
            let vel = if use_velocity("--gps-distance combined / --gps-direction combined")? {
                Some(velocity_distance(&gps_vel, from, to, m, &ccfg)?)
            } else {
                None
            };
            (pos, vel)
        }
        None => {
            let p = mean_point(&gps_pts, p_stop.0, p_stop.1)?;
            let q = mean_point(&gps_pts, q_stop.0, q_stop.1)?;
            let d = q.enu - p.enu;
            let pos = DistanceEstimate {
                s_m: d.x.hypot(d.y),
                var_m2: f64::NAN,
            };
            (pos, None)
        }
    };
    let combined = vel.map(|v| inverse_variance(pos, v));
    let chosen = match methods.distance {
        GpsDistance::PositionDifference => pos,
        GpsDistance::Combined => combined.ok_or(CalibError::DistanceNeedsGpsModel)?,
    };
    let k = scale_factor_of_distances(chosen.s_m, s_ldv, &ccfg)?;
    let k_1d = scale_factor_of_distances(chosen.s_m, s_ldv_1d, &ccfg)?;
    let k_pos = scale_factor_of_distances(pos.s_m, s_ldv, &ccfg)?;
    let k_comb = combined
        .map(|c| scale_factor_of_distances(c.s_m, s_ldv, &ccfg))
        .transpose()?;
    let finite = |x: f64| x.is_finite().then_some(x);
    // Tracks of the drive itself (moving part between the stops).
    let in_drive = |t: f64| t > p_stop.1 + 2.0 && t < q_stop.0 - 2.0;
    let track_a: Vec<TrackPoint> = gps_pts
        .iter()
        .copied()
        .filter(|p| in_drive(p.t_s))
        .collect();
    let track_b: Vec<TrackPoint> = track_b.into_iter().filter(|p| in_drive(p.t_s)).collect();
    // eq (29) as the paper: the line fits of track A (GPS positions) and track B.
    let (theta_fit, fit_a, fit_b) = mounting_heading(&track_a, &track_b, &ccfg)?;
    // With the GPS model: the same angle with track A's direction from the GPS velocity over
    // the span of track A (and track B's chord over the same span), and the two combined.
    let (line, vel_theta, comb_theta) = match &model {
        Some(m) if vel.is_none() => (
            DirectionEstimate {
                direction_rad: theta_fit,
                var_rad2: m.line_direction_variance_rad2(&track_a, &fit_a),
            },
            None,
            None,
        ),
        Some(m) => {
            let line = DirectionEstimate {
                direction_rad: theta_fit,
                var_rad2: m.line_direction_variance_rad2(&track_a, &fit_a),
            };
            let (t1, t2) = match (track_a.first(), track_a.last()) {
                (Some(a), Some(b)) => (a.t_s, b.t_s),
                _ => return Err(CalibError::NoGpsWhileDriving),
            };
            let dir_a = velocity_direction(&gps_vel, t1, t2, m, &ccfg)?;
            let dir_b = chord_direction(&track_b, t1, t2, &ccfg)?;
            let vel = DirectionEstimate {
                direction_rad: wrap_pi(dir_a.direction_rad - dir_b),
                var_rad2: dir_a.var_rad2,
            };
            (line, Some(vel), Some(inverse_variance_direction(line, vel)))
        }
        None => (
            DirectionEstimate {
                direction_rad: theta_fit,
                var_rad2: f64::NAN,
            },
            None,
            None,
        ),
    };
    let theta = match methods.direction {
        GpsDirection::LineFit => line,
        GpsDirection::Combined => comb_theta.ok_or(CalibError::DirectionNeedsGpsModel)?,
    };
    let deg = |x: f64| x.to_degrees();

    let report = CalibReport {
        methods,
        scale_factor: k,
        // σ_k / k = σ_s / s_gps (the LDV distance's own white noise, 0.043 % per 10 ms sample,
        // is ≈ 9 mm, 2 ppm, over the 4 km drive).
        scale_factor_sigma_ppm: finite(chosen.sigma_m() / chosen.s_m * 1e6),
        forward_beam_scale_factor: k_1d,
        scale_factor_position_difference: k_pos,
        scale_factor_combined: k_comb,
        mounting_heading_deg: deg(theta.direction_rad),
        mounting_heading_sigma_deg: finite(deg(theta.sigma_rad())),
        mounting_heading_line_fit_deg: deg(line.direction_rad),
        mounting_heading_line_fit_sigma_deg: finite(deg(line.sigma_rad())),
        mounting_heading_velocity_deg: vel_theta.map(|v| deg(v.direction_rad)),
        mounting_heading_velocity_sigma_deg: vel_theta.map(|v| deg(v.sigma_rad())),
        mounting_heading_combined_deg: comb_theta.map(|v| deg(v.direction_rad)),
        s_gps_m: chosen.s_m,
        s_gps_position_m: pos.s_m,
        s_gps_position_sigma_m: finite(pos.sigma_m()),
        s_gps_velocity_m: vel.map(|v| v.s_m),
        s_gps_velocity_sigma_m: vel.map(|v| v.sigma_m()),
        s_ldv_m: s_ldv,
        s_ldv_forward_beam_m: s_ldv_1d,
        gps_fit_rms_m: fit_a.rms_residual_m,
        dr_fit_rms_m: fit_b.rms_residual_m,
    };
    check_straight(sensors, &report)?;
    Ok(report)
}

/// GPS positions of a straight drive scatter about their fitted line by the GPS error alone;
/// more than this many of its 1σ is a drive that is not straight.
const STRAIGHT_FIT_SIGMAS: f64 = 5.0;
/// The limit without a `[gps]` error model in the sheet [m] (5 × a typical 3 m receiver).
const STRAIGHT_FIT_RMS_M: f64 = 15.0;

/// Eq (28)–(29) compare distances and directions along one straight line: a drive that bends
/// gives a scale and a mounting heading that mean nothing (k = 0.843 from a drive whose GPS
/// fit rms was 77 m). Refused, with the reason.
fn check_straight(sensors: &SensorFile, r: &CalibReport) -> Result<(), CalibError> {
    let gps_sigma_m = sensors
        .gps_error_model()
        .map(|g| g.gm_sigma_m.hypot(g.white_sigma_m));
    let limit_m = gps_sigma_m.map_or(STRAIGHT_FIT_RMS_M, |sigma| STRAIGHT_FIT_SIGMAS * sigma);
    // A NaN rms (no fit) is refused too.
    if r.gps_fit_rms_m.is_nan() || r.gps_fit_rms_m > limit_m {
        return Err(CalibError::NotStraight {
            rms_m: r.gps_fit_rms_m,
            limit_m,
            gps_sigma_m,
        });
    }
    Ok(())
}

/// Track B and the ENU LDV velocity of a calibration run, dead-reckoned from a stationary
/// alignment on the stop that ends at `align_end_s`.
struct DeadReckoned {
    track_b: Vec<TrackPoint>,
    /// LDV velocity in ENU per LDV epoch, crawl below the LDV's minimum speed filled in.
    ldv_vel: Vec<(f64, Vector3<f64>)>,
    /// The same from the forward beam alone (eq 6, the 1-D mode's velocity); the crawl below
    /// the LDV's minimum speed is the 2-D fill (a few millimetres, where the beams' scale
    /// difference is nothing).
    ldv_vel_1d: Vec<(f64, Vector3<f64>)>,
    /// When the car started to move after the alignment stop (from the crawl fill) [s].
    first_onset_s: Option<f64>,
}

fn dead_reckon(
    imu: &[ImuIncrement],
    ldv: &[LdvDoppler],
    cfg: &FusionConfig,
    origin: &Geodetic,
    align_end_s: f64,
) -> Result<DeadReckoned, CalibError> {
    let start = cfg.start;
    let align_to_ns = (align_end_s / NS) as u64;
    let incs: Vec<Increment> = imu
        .iter()
        .filter(|s| s.t_ns <= align_to_ns)
        .map(increment_of)
        .collect();
    let (mean_f, mean_w) = mean_rates(&incs)?;
    let c_nb = coarse_align_stationary(&mean_f, &mean_w, start.lat_rad)?;
    let t_start = incs
        .last()
        .map(|i| i.t_ns)
        .ok_or(CalibError::NoImuInFirstStop)?;
    let mut mech = Mechanization::new(NavState {
        t_ns: t_start,
        pos: start,
        vel_enu: Vector3::zeros(),
        q_nb: UnitQuaternion::from_matrix(&c_nb),
    });
    mech.set_vertical_channel(VerticalChannel::Damped {
        height_ref_m: start.height_m,
        time_constant_s: 100.0,
    })?;
    let mut dr = DeadReckoner::new(start, t_start);
    let mut track_b = Vec::new();
    let mut epochs = Vec::new();
    let mut j = ldv.partition_point(|s| s.t_ns <= t_start);
    for s in imu.iter().filter(|s| s.t_ns > t_start) {
        let inc = increment_of(s);
        if mech.update(&inc).is_err() {
            continue;
        }
        let omega = inc.dtheta / inc.dt_s;
        while let Some(l) = ldv.get(j) {
            if l.t_ns > s.t_ns {
                break;
            }
            j += 1;
            let st = *mech.state();
            let c = st.q_nb.to_rotation_matrix().into_inner();
            let valid = l.status & ldv_status::BOTH_VALID == ldv_status::BOTH_VALID;
            // Invalid below 0.1 km/h: the car stands or creeps (the run has no dropouts).
            let (v_b, v_b_1d) = if valid {
                let g = &cfg.ldv.geometry;
                let w_nb = kf::omega_nb_body(&omega, &c, &st.pos, &st.vel_enu);
                let body = |v_l: Vector3<f64>, axes| {
                    ldvnav_nav::ldv::imu_body_velocity(
                        &v_l,
                        &nalgebra::Matrix3::identity(),
                        &w_nb,
                        &cfg.ldv.lever_arm_b,
                        axes,
                    )
                };
                (
                    body(
                        g.velocity_2d(l.doppler_fwd_hz, l.doppler_bwd_hz),
                        ldvnav_nav::ldv::MEASURED_AXES_2D,
                    ),
                    Some(body(
                        g.velocity_1d(l.doppler_fwd_hz),
                        ldvnav_nav::ldv::MEASURED_AXES_1D,
                    )),
                )
            } else {
                (Vector3::zeros(), None)
            };
            if dr.update(l.t_ns, &c, &v_b).is_ok() {
                let t = l.t_ns as f64 * NS;
                track_b.push(TrackPoint {
                    t_s: t,
                    enu: geodetic_to_enu(&dr.position(), origin),
                });
                epochs.push(CrawlEpoch {
                    t_s: t,
                    valid,
                    v_ldv_n: c * v_b,
                    v_ldv_1d_n: v_b_1d.map(|v| c * v),
                    v_ins_n: st.vel_enu,
                });
            }
        }
    }
    let first_onset_s = fill_crawl(&mut epochs);
    Ok(DeadReckoned {
        track_b,
        ldv_vel: epochs.iter().map(|e| (e.t_s, e.v_ldv_n)).collect(),
        ldv_vel_1d: epochs
            .iter()
            .map(|e| (e.t_s, e.v_ldv_1d_n.unwrap_or(e.v_ldv_n)))
            .collect(),
        first_onset_s,
    })
}

/// Unit vector of the horizontal part of `v`: the direction of travel, which at creeping
/// speed the vertical body motion (pitch rate × lever arm, heave) would otherwise swamp.
fn horizontal_direction(v: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(v.x, v.y, 0.0).normalize()
}

/// One LDV epoch of the calibration dead reckoning.
struct CrawlEpoch {
    t_s: f64,
    valid: bool,
    v_ldv_n: Vector3<f64>,
    /// The 1-D (forward beam) velocity of a valid epoch.
    v_ldv_1d_n: Option<Vector3<f64>>,
    v_ins_n: Vector3<f64>,
}

/// Fills the LDV velocity of invalid epochs next to valid ones with the velocity the IMU
/// carries across the gap: anchored at the neighbouring valid LDV velocity, changed by the
/// SINS velocity change since (or until) then, and zero once that has run down to standstill:
/// where it reaches zero or stops falling (towards the stop). The second condition matters:
/// the free-inertial velocity drifts by ~0.3 mm/s over the run, and a fill that waited for
/// exactly zero ran on through a whole stop at that drift.
///
/// Why: the beams report invalid below 0.1 km/h, and a jerk-limited start or stop spends about
/// a second there. Counting it as standing still loses ~5 mm per start and per stop, 11 ppm on
/// the noise-free 0.9 km calibration test, more than the 10 ppm eq (28) should reach. Velocity
/// *changes* over that second come from the accelerometers to ~0.2 mm/s (20 µg), even though
/// the free-inertial velocity itself has drifted by then. Returns the time the car first
/// starts moving (where the backward fill of the first valid run reaches standstill).
fn fill_crawl(epochs: &mut [CrawlEpoch]) -> Option<f64> {
    let n = epochs.len();
    // Forward from the last valid epoch of each run (decelerating into a stop).
    let mut i = 0;
    while i < n {
        if epochs[i].valid && i + 1 < n && !epochs[i + 1].valid {
            let (v0, w0) = (epochs[i].v_ldv_n, epochs[i].v_ins_n);
            let dir = horizontal_direction(&v0);
            let mut k = i + 1;
            let mut last = v0.dot(&dir);
            while k < n && !epochs[k].valid {
                let v = v0 + (epochs[k].v_ins_n - w0);
                let speed = v.dot(&dir);
                if !(speed > 0.0 && speed < last) {
                    break;
                }
                epochs[k].v_ldv_n = v;
                last = speed;
                k += 1;
            }
            i = k;
        } else {
            i += 1;
        }
    }
    // Backward from the first valid epoch of each run (accelerating out of a stop). A filled
    // epoch is never overwritten: in a stop the two fills meet at standstill.
    let mut first_onset = None;
    for i in (1..n).rev() {
        if !epochs[i].valid || epochs[i - 1].valid {
            continue;
        }
        let (v0, w0) = (epochs[i].v_ldv_n, epochs[i].v_ins_n);
        let dir = horizontal_direction(&v0);
        let mut k = i;
        let mut onset = epochs[i].t_s;
        let mut last = v0.dot(&dir);
        while k > 0 && !epochs[k - 1].valid && epochs[k - 1].v_ldv_n == Vector3::zeros() {
            let v = v0 - (w0 - epochs[k - 1].v_ins_n);
            let speed = v.dot(&dir);
            if !(speed > 0.0 && speed < last) {
                break;
            }
            epochs[k - 1].v_ldv_n = v;
            last = speed;
            onset = epochs[k - 1].t_s;
            k -= 1;
        }
        // The onset is between the last epoch at rest and the first one moving.
        first_onset = Some(if k > 0 { epochs[k - 1].t_s } else { onset });
    }
    first_onset
}

/// The calibration file of a report.
pub fn to_file(r: &CalibReport) -> CalibrationFile {
    CalibrationFile {
        ldv: CalibrationLdv {
            scale_factor: r.scale_factor,
            forward_beam_scale_factor: Some(r.forward_beam_scale_factor),
            mounting_heading_deg: r.mounting_heading_deg,
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ldvnav_sim::{Scenario, SimOptions, SimSample, Simulator, VehicleParams};

    /// The replica's sensor sheet, the one `ldvnav calibrate` uses by default.
    fn paper_sheet() -> SensorFile {
        SensorFile::parse_str(
            "config/sensors/paper-2018.toml",
            include_str!("../../../config/sensors/paper-2018.toml"),
        )
        .expect("sensor sheet")
    }

    /// The replica's calibration scenario, shortened so that it simulates in seconds: 20 s of
    /// warm-up, 20 s stops at P and Q, 800 m of road instead of 3.9 km.
    fn short_calibration_scenario() -> Scenario {
        let text = include_str!("../../../config/scenarios/paper-2018-calibration.toml")
            .replace("duration_s = 120.0", "duration_s = 20.0")
            .replace("duration_s = 60.0", "duration_s = 20.0")
            .replace("distance_m = 3864.97", "distance_m = 800.0");
        Scenario::from_toml_str(&text).expect("scenario")
    }

    /// The shortened calibration run with every noise source off, on a vehicle with known LDV
    /// scale errors and mounting heading.
    fn noise_free_run() -> (
        VehicleParams,
        Vec<ImuIncrement>,
        Vec<LdvDoppler>,
        Vec<GpsFix>,
    ) {
        let scn = short_calibration_scenario();
        let vehicle = VehicleParams {
            ldv_scale_error: [0.0021, 0.0013],
            ldv_mount_yaw_rad: 0.45f64.to_radians(),
            ..VehicleParams::default()
        };
        let opts = SimOptions {
            perfect: true,
            ..SimOptions::default()
        };
        let sim = Simulator::with_vehicle(&scn, opts, vehicle).expect("simulator");
        let (mut imu, mut ldv, mut gps) = (Vec::new(), Vec::new(), Vec::new());
        for s in sim {
            match s {
                SimSample::Imu(x) => imu.push(x),
                SimSample::Ldv(x) => ldv.push(x),
                SimSample::Gps(x) => gps.push(x),
                SimSample::Truth(_) => {}
            }
        }
        (vehicle, imu, ldv, gps)
    }

    /// Issue 4: with every noise source off (perfect IMU, noise-free LDV, exact GPS) eq (28)–(29)
    /// must recover the simulated LDV scale and mounting heading; what is left is the method's
    /// own error, not the sensors'. The issue asks for 10 ppm and 0.005°. Before the crawl fill
    /// and the onset-bounded alignment this gave +11.3 ppm and −0.0039° (see `fill_crawl` and
    /// `calibrate`); now −0.26 ppm and −0.00001°, so the bounds below are 2 ppm and 0.001°.
    #[test]
    fn noise_free_calibration_recovers_scale_and_heading() {
        let (vehicle, imu, ldv, gps) = noise_free_run();
        let sensors = paper_sheet();
        for methods in [Methods::POSITIONS_ONLY, Methods::COMBINED] {
            let r = calibrate(&sensors, &imu, &ldv, &gps, methods).expect("calibration");
            // eq (4): the 2-D forward velocity scales by 1 + (k_fwd + k_bwd)/2.
            let k_true =
                1.0 / (1.0 + 0.5 * (vehicle.ldv_scale_error[0] + vehicle.ldv_scale_error[1]));
            let k_err_ppm = (r.scale_factor / k_true - 1.0) * 1e6;
            let theta_err_deg = r.mounting_heading_deg - vehicle.ldv_mount_yaw_rad.to_degrees();
            println!(
                "noise-free eq 28/29 ({:?}): k {:.7} (true {k_true:.7}, {k_err_ppm:+.2} ppm), θ {:.5}° ({theta_err_deg:+.5}°), s_gps {:.3} m (position {:.3} m, velocity {:.3?} m)",
                methods,
                r.scale_factor,
                r.mounting_heading_deg,
                r.s_gps_m,
                r.s_gps_position_m,
                r.s_gps_velocity_m
            );
            assert_eq!(r.methods, methods);
            assert!(k_err_ppm.abs() < 2.0, "scale error {k_err_ppm} ppm");
            // The 1-D mode's own eq (28): the forward beam's scale, 1 / (1 + k_fwd), to the
            // same few ppm (eq 6 neglects the vertical velocity, which averages out on the
            // straight, level calibration road).
            let k1_true = 1.0 / (1.0 + vehicle.ldv_scale_error[0]);
            let k1_err_ppm = (r.forward_beam_scale_factor / k1_true - 1.0) * 1e6;
            println!(
                "  1-D forward beam: k {:.7} ({k1_err_ppm:+.2} ppm)",
                r.forward_beam_scale_factor
            );
            assert!(
                k1_err_ppm.abs() < 5.0,
                "forward-beam scale error {k1_err_ppm} ppm"
            );
            assert!(
                theta_err_deg.abs() < 0.001,
                "heading error {theta_err_deg}°"
            );
        }
    }

    /// Issue 13: a receiver without velocity (no fix has VELOCITY_VALID) calibrates with the
    /// paper's positions-only forms, to exactly what they give when velocity is there; the
    /// forms that need the velocity refuse, naming the flag and the way out.
    #[test]
    fn positions_only_calibration_needs_no_gps_velocity() {
        let (_, imu, ldv, gps) = noise_free_run();
        let no_velocity: Vec<GpsFix> = gps
            .iter()
            .map(|g| GpsFix {
                status: g.status & !gps_status::VELOCITY_VALID,
                vel_enu_m_per_s: [0.0; 3],
                ..*g
            })
            .collect();
        let sensors = paper_sheet();
        let with = calibrate(&sensors, &imu, &ldv, &gps, Methods::POSITIONS_ONLY).expect("with");
        let without = calibrate(&sensors, &imu, &ldv, &no_velocity, Methods::POSITIONS_ONLY)
            .expect("positions-only calibration without GPS velocity");
        assert_eq!(with.scale_factor, without.scale_factor);
        assert_eq!(
            with.forward_beam_scale_factor,
            without.forward_beam_scale_factor
        );
        assert_eq!(with.mounting_heading_deg, without.mounting_heading_deg);
        assert!(
            without.s_gps_velocity_m.is_none() && without.mounting_heading_velocity_deg.is_none()
        );
        let e = calibrate(&sensors, &imu, &ldv, &no_velocity, Methods::COMBINED)
            .expect_err("the combined forms need velocity");
        let msg = format!("{e:#}");
        assert!(
            msg.contains("VELOCITY_VALID") && msg.contains("--gps-distance position-difference"),
            "{msg}"
        );
    }
}
