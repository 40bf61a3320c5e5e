//! LDV scale factor and IMU mounting heading calibration from a straight drive (§1.2.3,
//! eq 28–29).
//!
//! - eq (28): k_LDV = s_gps / s_LDV, the GPS distance between the end points P and Q over the
//!   LDV-integrated distance between the same two times.
//! - eq (29): θ = atan((k_A − k_B)/(1 + k_A k_B)), the angle between track A (GPS) and track B
//!   (dead-reckoned from the IMU heading and the LDV velocity), k the slopes of the two tracks in
//!   the local plane. Slopes are infinite for a track running due north, so the lines are fitted
//!   as *directions*: a total-least-squares fit (principal axis of the points' 2×2 scatter
//!   matrix) gives each track's direction angle β (counter-clockwise from east, oriented along
//!   the direction of travel), and θ = β_A − β_B wrapped to (−π, π]. That is the same number as
//!   eq (29) wherever the slopes are finite (tan(β_A − β_B) is eq 29's argument), and it keeps the
//!   sign and quadrant that the arctangent loses.
//!
//! Sign: θ > 0 when track B runs clockwise of track A, i.e. the IMU's heading exceeds the
//! vehicle's by θ (heading clockwise from north). The LDV-to-IMU mounting yaw of
//! [`crate::ldv::mounting_dcm`] (counter-clockwise yaw convention) is then +θ.
//!
//! Points are ENU coordinates [m] relative to any common origin (e.g. P), with their times.
//!
//! **s_gps of eq (28), two measurements.** The paper takes s_gps from the positions of P and Q.
//! GPS position errors are correlated over minutes (a Gauss–Markov process, [`GpsErrorModel`]),
//! so on a drive of a few hundred seconds they barely cancel in Q − P: averaging each stop only
//! removes the white part. The receiver's Doppler velocity has its own, white error,
//! independent of the position's, so the same P–Q distance is measured a second time as
//! |∫ v_GPS dt| between the stops ([`velocity_distance`]). Both are distances of the same two
//! points; [`inverse_variance`] combines them with variances derived from the receiver's error
//! model ([`GpsErrorModel::stop_difference_variance_m2`], [`velocity_distance`]), and eq (28)
//! stays k = s_gps / s_LDV.
//!
//! **Track A's direction of eq (29), likewise.** The line fitted through the GPS positions is
//! tilted by the same correlated error (a few metres across 4 km, ≈ 0.05°); the direction of
//! ∫ v_GPS dt over the drive ([`velocity_direction`]) has only the white velocity error
//! (≈ 0.014°). θ from each (track B's direction taken the same way: its line fit, its chord
//! [`chord_direction`]) and [`inverse_variance_direction`] combines them, with variances from
//! the same model ([`GpsErrorModel::line_direction_variance_rad2`]).

use nalgebra::Vector3;
use thiserror::Error;

use crate::attitude::wrap_pi;

/// A timestamped ENU point [s, m].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackPoint {
    /// Time [s].
    pub t_s: f64,
    /// ENU position [m].
    pub enu: Vector3<f64>,
}

/// Which distance eq (28) compares. Both sides must use the same kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DistanceKind {
    /// Horizontal: GPS east/north only, LDV velocity must be in ENU (its horizontal part is
    /// integrated). What the paper does with latitude/longitude.
    #[default]
    Horizontal,
    /// Along the road in 3-D: GPS with height, LDV speed |v| in any frame (needs no attitude).
    Spatial,
}

/// Horizontal GPS error model from the receiver's spec sheet, the same on the east and north
/// axes: a fix's position error is a first-order Gauss–Markov process (1σ `gm_sigma_m`,
/// correlation time `gm_tau_s`) plus white noise (`white_sigma_m`); its velocity error is
/// white (`velocity_sigma_m_per_s` per axis) and independent of the position error (the
/// velocity comes from the carrier Doppler, not from differenced positions).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GpsErrorModel {
    /// Gauss–Markov 1σ per horizontal axis [m].
    pub gm_sigma_m: f64,
    /// Gauss–Markov correlation time [s].
    pub gm_tau_s: f64,
    /// White position noise 1σ per horizontal axis [m].
    pub white_sigma_m: f64,
    /// White velocity noise 1σ per horizontal axis [m/s].
    pub velocity_sigma_m_per_s: f64,
}

impl GpsErrorModel {
    fn check(&self) -> Result<(), CalibError> {
        let ok = |x: f64| x.is_finite() && x >= 0.0;
        if !(ok(self.gm_sigma_m)
            && ok(self.white_sigma_m)
            && ok(self.velocity_sigma_m_per_s)
            && self.gm_tau_s.is_finite()
            && self.gm_tau_s > 0.0)
        {
            return Err(CalibError::Invalid(format!(
                "GPS error model {self:?}: sigmas must be >= 0 and the correlation time > 0"
            )));
        }
        Ok(())
    }

    /// Covariance of the Gauss–Markov part of one axis' position error at two times `dt_s`
    /// apart [m²]: σ² e^(−|dt|/τ).
    pub fn gm_covariance_m2(&self, dt_s: f64) -> f64 {
        self.gm_sigma_m * self.gm_sigma_m * (-dt_s.abs() / self.gm_tau_s).exp()
    }

    /// Variance [m²] of one axis of mean(fixes at `q_times_s`) − mean(fixes at `p_times_s`),
    /// the error of eq (28)'s Q − P with each end averaged over its stop (the two sets are
    /// distinct fixes). Exactly
    /// Var = C̄(P,P) + C̄(Q,Q) − 2 C̄(P,Q) + σ_w² (1/n_P + 1/n_Q), C̄ the mean GM covariance
    /// over all pairs of the two sets. For one fix at each end, T apart, it is
    /// 2σ²(1 − e^(−T/τ)) + 2σ_w²; for n fixes at each end spread over ≪ τ it tends to
    /// 2σ²(1 − e^(−T/τ)) + 2σ_w²/n: averaging a stop removes the white part only.
    pub fn stop_difference_variance_m2(&self, p_times_s: &[f64], q_times_s: &[f64]) -> f64 {
        let mean_cov = |a: &[f64], b: &[f64]| -> f64 {
            let sum: f64 = a
                .iter()
                .map(|ta| {
                    b.iter()
                        .map(|tb| self.gm_covariance_m2(ta - tb))
                        .sum::<f64>()
                })
                .sum();
            sum / (a.len() * b.len()) as f64
        };
        let (np, nq) = (p_times_s.len() as f64, q_times_s.len() as f64);
        mean_cov(p_times_s, p_times_s) + mean_cov(q_times_s, q_times_s)
            - 2.0 * mean_cov(p_times_s, q_times_s)
            + self.white_sigma_m * self.white_sigma_m * (1.0 / np + 1.0 / nq)
    }

    /// Variance [rad²] of the direction of a line fitted through GPS positions (eq 29's track
    /// A, [`fit_line`]). To first order the direction error is the least-squares slope of the
    /// fixes' across-track errors e_i over their along-line coordinates a_i,
    /// Σ u_i e_i / Σ u_i² with u_i = a_i − ā, so Var = uᵀ C u / (uᵀ u)² with C the across-track
    /// covariance C_ij = σ² e^(−|t_i − t_j|/τ) + σ_w² δ_ij. Correlated over τ, the errors tilt
    /// the line as a whole: a few hundred fixes average out the white part only.
    pub fn line_direction_variance_rad2(&self, pts: &[TrackPoint], fit: &LineFit) -> f64 {
        let (sb, cb) = fit.direction_rad.sin_cos();
        let along: Vec<f64> = pts.iter().map(|p| p.enu.x * cb + p.enu.y * sb).collect();
        let mean = along.iter().sum::<f64>() / along.len().max(1) as f64;
        let u: Vec<f64> = along.iter().map(|a| a - mean).collect();
        let uu: f64 = u.iter().map(|x| x * x).sum();
        let mut ucu = 0.0;
        for (i, (pi, ui)) in pts.iter().zip(&u).enumerate() {
            for (pj, uj) in pts[..i].iter().zip(&u) {
                ucu += 2.0 * ui * uj * self.gm_covariance_m2(pi.t_s - pj.t_s);
            }
            ucu += ui * ui * (self.gm_sigma_m.powi(2) + self.white_sigma_m.powi(2));
        }
        ucu / (uu * uu)
    }
}

/// A GPS distance with the variance of its error [m, m²].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DistanceEstimate {
    /// Distance [m].
    pub s_m: f64,
    /// Error variance [m²].
    pub var_m2: f64,
}

impl DistanceEstimate {
    /// 1σ [m].
    pub fn sigma_m(&self) -> f64 {
        self.var_m2.sqrt()
    }
}

/// A direction of travel, counter-clockwise from east, with the variance of its error
/// [rad, rad²].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DirectionEstimate {
    /// Direction [rad].
    pub direction_rad: f64,
    /// Error variance [rad²].
    pub var_rad2: f64,
}

impl DirectionEstimate {
    /// 1σ [rad].
    pub fn sigma_rad(&self) -> f64 {
        self.var_rad2.sqrt()
    }
}

/// Calibration limits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CalibConfig {
    /// Smallest P–Q distance for eq (28) and smallest track extent for eq (29) [m].
    pub min_baseline_m: f64,
    /// Fewest points per fitted track.
    pub min_points: usize,
    /// Longest gap between the GPS velocity fixes integrated for s_gps [s]: across a longer one
    /// the linear interpolation of the velocity is no longer a measurement.
    pub max_velocity_gap_s: f64,
}

impl Default for CalibConfig {
    fn default() -> Self {
        Self {
            min_baseline_m: 100.0,
            min_points: 3,
            max_velocity_gap_s: 5.0,
        }
    }
}

/// Errors of the calibration.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum CalibError {
    /// Not enough points.
    #[error("{what}: {have} points, at least {need} needed")]
    TooFewPoints {
        /// Which input.
        what: &'static str,
        /// Points supplied (inside the common time span).
        have: usize,
        /// Points required.
        need: usize,
    },
    /// The drive is too short for a meaningful estimate.
    #[error("{what}: baseline {have_m:.2} m shorter than the minimum {min_m:.2} m")]
    ShortBaseline {
        /// Which quantity.
        what: &'static str,
        /// Length found [m].
        have_m: f64,
        /// Minimum [m].
        min_m: f64,
    },
    /// NaN/Inf or unordered times.
    #[error("invalid input: {0}")]
    Invalid(String),
}

/// A total-least-squares line through track points.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LineFit {
    /// Direction angle of travel, counter-clockwise from east [rad].
    pub direction_rad: f64,
    /// Slope dN/dE of the line (±∞ for a north–south track), as eq (29) writes it.
    pub slope: f64,
    /// RMS perpendicular distance of the points from the line [m].
    pub rms_residual_m: f64,
    /// Largest perpendicular distance [m].
    pub max_residual_m: f64,
    /// Extent of the points along the line [m].
    pub length_m: f64,
    /// Points used.
    pub n: usize,
}

/// Result of eq (28) and eq (29).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Calibration {
    /// LDV scale factor k_LDV (eq 28): multiply LDV velocities by it.
    pub k_ldv: f64,
    /// GPS distance P–Q [m].
    pub s_gps_m: f64,
    /// LDV-integrated distance over the same times [m].
    pub s_ldv_m: f64,
    /// Mounting heading angle θ (eq 29) [rad]; see the module docs for the sign.
    pub theta_rad: f64,
    /// Line fit of track A (GPS).
    pub fit_a: LineFit,
    /// Line fit of track B (IMU heading + LDV dead reckoning).
    pub fit_b: LineFit,
}

fn check_track(what: &'static str, pts: &[TrackPoint]) -> Result<(), CalibError> {
    for w in pts.windows(2) {
        if w[1].t_s.partial_cmp(&w[0].t_s) != Some(core::cmp::Ordering::Greater) {
            return Err(CalibError::Invalid(format!(
                "{what}: times not increasing at t = {} s",
                w[1].t_s
            )));
        }
    }
    if pts
        .iter()
        .any(|p| !(p.t_s.is_finite() && p.enu.iter().all(|x| x.is_finite())))
    {
        return Err(CalibError::Invalid(format!(
            "{what}: a point is not finite"
        )));
    }
    Ok(())
}

/// Mean position of the points with t in [t_from, t_to] (averaging GPS over the stops at P and Q
/// beats taking one fix: the fixes are noisy). Error if none falls in the span.
pub fn mean_point(
    pts: &[TrackPoint],
    t_from_s: f64,
    t_to_s: f64,
) -> Result<TrackPoint, CalibError> {
    check_track("points", pts)?;
    let sel: Vec<&TrackPoint> = pts
        .iter()
        .filter(|p| p.t_s >= t_from_s && p.t_s <= t_to_s)
        .collect();
    if sel.is_empty() {
        return Err(CalibError::TooFewPoints {
            what: "points in the averaging span",
            have: 0,
            need: 1,
        });
    }
    let n = sel.len() as f64;
    Ok(TrackPoint {
        t_s: sel.iter().map(|p| p.t_s).sum::<f64>() / n,
        enu: sel.iter().map(|p| p.enu).sum::<Vector3<f64>>() / n,
    })
}

/// ∫ speed dt from `t_from_s` to `t_to_s` over LDV velocity samples (t, v) by the trapezoid rule,
/// the ends interpolated linearly. `kind` picks the horizontal speed (v in ENU) or |v|.
pub fn ldv_distance_m(
    samples: &[(f64, Vector3<f64>)],
    t_from_s: f64,
    t_to_s: f64,
    kind: DistanceKind,
) -> Result<f64, CalibError> {
    if samples.len() < 2 {
        return Err(CalibError::TooFewPoints {
            what: "LDV samples",
            have: samples.len(),
            need: 2,
        });
    }
    for w in samples.windows(2) {
        if w[1].0.partial_cmp(&w[0].0) != Some(core::cmp::Ordering::Greater) {
            return Err(CalibError::Invalid(format!(
                "LDV samples: times not increasing at t = {} s",
                w[1].0
            )));
        }
    }
    if samples
        .iter()
        .any(|(t, v)| !(t.is_finite() && v.iter().all(|x| x.is_finite())))
    {
        return Err(CalibError::Invalid(
            "LDV samples: a sample is not finite".into(),
        ));
    }
    let (first, last) = (samples[0].0, samples[samples.len() - 1].0);
    if !(t_from_s >= first && t_to_s <= last && t_to_s > t_from_s) {
        return Err(CalibError::Invalid(format!(
            "LDV samples cover [{first}, {last}] s, not the requested [{t_from_s}, {t_to_s}] s"
        )));
    }
    let speed = |v: &Vector3<f64>| match kind {
        DistanceKind::Horizontal => v.x.hypot(v.y),
        DistanceKind::Spatial => v.norm(),
    };
    let mut s = 0.0;
    for w in samples.windows(2) {
        let ((ta, va), (tb, vb)) = (w[0], w[1]);
        let (a, b) = (ta.max(t_from_s), tb.min(t_to_s));
        if b <= a {
            continue;
        }
        // Speed is linear in time between samples; integrate that line over [a, b].
        let (sa, sb) = (speed(&va), speed(&vb));
        let at = |t: f64| sa + (sb - sa) * (t - ta) / (tb - ta);
        s += 0.5 * (at(a) + at(b)) * (b - a);
    }
    Ok(s)
}

/// eq (28): k_LDV = s_gps / s_LDV for end points P, Q and the LDV distance between their times.
/// Returns (k, s_gps).
pub fn scale_factor(
    p: &TrackPoint,
    q: &TrackPoint,
    s_ldv_m: f64,
    kind: DistanceKind,
    cfg: &CalibConfig,
) -> Result<(f64, f64), CalibError> {
    let d = q.enu - p.enu;
    let s_gps = match kind {
        DistanceKind::Horizontal => d.x.hypot(d.y),
        DistanceKind::Spatial => d.norm(),
    };
    Ok((scale_factor_of_distances(s_gps, s_ldv_m, cfg)?, s_gps))
}

/// eq (28) itself, k_LDV = s_gps / s_LDV, after checking both distances.
pub fn scale_factor_of_distances(
    s_gps_m: f64,
    s_ldv_m: f64,
    cfg: &CalibConfig,
) -> Result<f64, CalibError> {
    if !(s_gps_m.is_finite() && s_ldv_m.is_finite()) {
        return Err(CalibError::Invalid("distance is not finite".into()));
    }
    for (what, have) in [("GPS distance P-Q", s_gps_m), ("LDV distance", s_ldv_m)] {
        if have < cfg.min_baseline_m {
            return Err(CalibError::ShortBaseline {
                what,
                have_m: have,
                min_m: cfg.min_baseline_m,
            });
        }
    }
    Ok(s_gps_m / s_ldv_m)
}

/// The paper's s_gps for eq (28): the horizontal |Q − P| with P and Q the means of the GPS
/// fixes inside the stop spans `p_span_s` and `q_span_s` ([start, end] s), and the variance of
/// its error from the GPS model. The error that matters is the component along P→Q (the
/// across-track one changes the length by ~e²/(2s), micrometres); the model is the same on
/// both axes, so that variance is the per-axis one. Returns the estimate and the means P, Q.
pub fn position_difference_distance(
    gps: &[TrackPoint],
    p_span_s: (f64, f64),
    q_span_s: (f64, f64),
    model: &GpsErrorModel,
) -> Result<(DistanceEstimate, TrackPoint, TrackPoint), CalibError> {
    model.check()?;
    let p = mean_point(gps, p_span_s.0, p_span_s.1)?;
    let q = mean_point(gps, q_span_s.0, q_span_s.1)?;
    let times = |(a, b): (f64, f64)| -> Vec<f64> {
        gps.iter()
            .map(|x| x.t_s)
            .filter(|t| *t >= a && *t <= b)
            .collect()
    };
    let (tp, tq) = (times(p_span_s), times(q_span_s));
    if tp.iter().any(|t| tq.contains(t)) {
        return Err(CalibError::Invalid(
            "the P and Q averaging spans share fixes".into(),
        ));
    }
    let d = q.enu - p.enu;
    Ok((
        DistanceEstimate {
            s_m: d.x.hypot(d.y),
            var_m2: model.stop_difference_variance_m2(&tp, &tq),
        },
        p,
        q,
    ))
}

/// Weights w_i with ∫ f dt over [t_from, t_to] = Σ w_i f(t_i) for f linear between the
/// samples at `times` (the trapezoid rule, the ends interpolated). The integral's noise
/// variance for white sample errors of variance σ² is σ² Σ w_i².
fn trapezoid_weights(times: &[f64], t_from: f64, t_to: f64) -> Vec<f64> {
    let mut w = vec![0.0; times.len()];
    for (i, seg) in times.windows(2).enumerate() {
        let (ta, tb) = (seg[0], seg[1]);
        let (a, b) = (ta.max(t_from), tb.min(t_to));
        if b <= a {
            continue;
        }
        // ∫_a^b of the line through (ta, f_i) and (tb, f_i+1) = (b − a)·(f(a) + f(b))/2, and
        // f(t) = (1 − α) f_i + α f_i+1 with α = (t − ta)/(tb − ta).
        let (alpha_a, alpha_b) = ((a - ta) / (tb - ta), (b - ta) / (tb - ta));
        let half = 0.5 * (b - a);
        w[i] += half * ((1.0 - alpha_a) + (1.0 - alpha_b));
        w[i + 1] += half * (alpha_a + alpha_b);
    }
    w
}

/// ∫ v_EN dt over [t_from, t_to] by the trapezoid rule, and Σ w_i² of its weights [s²] (the
/// integral's error variance per axis is σ_v² Σ w_i² for white velocity errors).
fn velocity_displacement(
    velocity: &[(f64, [f64; 2])],
    t_from_s: f64,
    t_to_s: f64,
    cfg: &CalibConfig,
) -> Result<([f64; 2], f64), CalibError> {
    if velocity.len() < 2 {
        return Err(CalibError::TooFewPoints {
            what: "GPS velocity fixes",
            have: velocity.len(),
            need: 2,
        });
    }
    for w in velocity.windows(2) {
        let dt = w[1].0 - w[0].0;
        if dt.partial_cmp(&0.0) != Some(core::cmp::Ordering::Greater) {
            return Err(CalibError::Invalid(format!(
                "GPS velocity: times not increasing at t = {} s",
                w[1].0
            )));
        }
        if dt > cfg.max_velocity_gap_s && w[1].0 > t_from_s && w[0].0 < t_to_s {
            return Err(CalibError::Invalid(format!(
                "GPS velocity: {dt:.1} s gap at t = {} s (at most {} s)",
                w[0].0, cfg.max_velocity_gap_s
            )));
        }
    }
    if velocity
        .iter()
        .any(|(t, v)| !(t.is_finite() && v.iter().all(|x| x.is_finite())))
    {
        return Err(CalibError::Invalid(
            "GPS velocity: a fix is not finite".into(),
        ));
    }
    let (first, last) = (velocity[0].0, velocity[velocity.len() - 1].0);
    if !(t_from_s >= first && t_to_s <= last && t_to_s > t_from_s) {
        return Err(CalibError::Invalid(format!(
            "GPS velocity covers [{first}, {last}] s, not the requested [{t_from_s}, {t_to_s}] s"
        )));
    }
    let times: Vec<f64> = velocity.iter().map(|x| x.0).collect();
    let w = trapezoid_weights(&times, t_from_s, t_to_s);
    let (mut d, mut sum_w2) = ([0.0; 2], 0.0);
    for (wi, (_, v)) in w.iter().zip(velocity) {
        d[0] += wi * v[0];
        d[1] += wi * v[1];
        sum_w2 += wi * wi;
    }
    Ok((d, sum_w2))
}

/// s_gps for eq (28) from the GPS velocity: |∫ v_EN dt| over [t_from, t_to], the horizontal
/// displacement the receiver's Doppler velocity measures between two standstills. `velocity`
/// holds (t [s], [v_E, v_N] [m/s]) fixes. The interval must start and end with the car at rest
/// at P and Q; then the displacement is Q − P, the same distance the positions measure but
/// with an independent error. The integral of the velocity *vector* is taken, not of the speed:
/// at rest the speed of a noisy velocity is Rayleigh-distributed with mean σ_v √(π/2), and
/// ∫|v| would count that as metres driven. Variance: σ_v² Σ w_i² along track
/// ([`trapezoid_weights`]); ≈ σ_v² T·(1 s) for 1 Hz fixes over T seconds.
pub fn velocity_distance(
    velocity: &[(f64, [f64; 2])],
    t_from_s: f64,
    t_to_s: f64,
    model: &GpsErrorModel,
    cfg: &CalibConfig,
) -> Result<DistanceEstimate, CalibError> {
    model.check()?;
    let (d, sum_w2) = velocity_displacement(velocity, t_from_s, t_to_s, cfg)?;
    let sv = model.velocity_sigma_m_per_s;
    Ok(DistanceEstimate {
        s_m: d[0].hypot(d[1]),
        var_m2: sv * sv * sum_w2,
    })
}

/// Track A's direction for eq (29) from the GPS velocity: the angle of ∫ v_EN dt over
/// [t_from, t_to] (counter-clockwise from east). With white velocity errors the mean velocity
/// direction is the efficient estimate of a straight track's direction; the GM position error,
/// which tilts a line fitted through the positions, does not enter. Variance: the across-track
/// error of the integral over its length, σ_v² Σ w_i² / |∫ v dt|².
pub fn velocity_direction(
    velocity: &[(f64, [f64; 2])],
    t_from_s: f64,
    t_to_s: f64,
    model: &GpsErrorModel,
    cfg: &CalibConfig,
) -> Result<DirectionEstimate, CalibError> {
    model.check()?;
    let (d, sum_w2) = velocity_displacement(velocity, t_from_s, t_to_s, cfg)?;
    let len = d[0].hypot(d[1]);
    if len.is_nan() || len < cfg.min_baseline_m {
        return Err(CalibError::ShortBaseline {
            what: "GPS velocity track",
            have_m: len,
            min_m: cfg.min_baseline_m,
        });
    }
    let sv = model.velocity_sigma_m_per_s;
    Ok(DirectionEstimate {
        direction_rad: d[1].atan2(d[0]),
        var_rad2: sv * sv * sum_w2 / (len * len),
    })
}

/// The direction [rad] from the point of `track` at `t_from_s` to the one at `t_to_s` (linear
/// interpolation between points): track B's direction over the same interval as
/// [`velocity_direction`], so that a road that is not quite straight affects both alike.
pub fn chord_direction(
    track: &[TrackPoint],
    t_from_s: f64,
    t_to_s: f64,
    cfg: &CalibConfig,
) -> Result<f64, CalibError> {
    check_track("track", track)?;
    let at = |t: f64| -> Result<Vector3<f64>, CalibError> {
        let i = track.partition_point(|p| p.t_s < t);
        match (i.checked_sub(1).and_then(|j| track.get(j)), track.get(i)) {
            (_, Some(b)) if b.t_s == t => Ok(b.enu),
            (Some(a), Some(b)) => Ok(a.enu + (b.enu - a.enu) * ((t - a.t_s) / (b.t_s - a.t_s))),
            _ => Err(CalibError::Invalid(format!(
                "track does not cover t = {t} s"
            ))),
        }
    };
    let d = at(t_to_s)? - at(t_from_s)?;
    let len = d.x.hypot(d.y);
    if len.is_nan() || len < cfg.min_baseline_m {
        return Err(CalibError::ShortBaseline {
            what: "track chord",
            have_m: len,
            min_m: cfg.min_baseline_m,
        });
    }
    Ok(d.y.atan2(d.x))
}

/// Inverse-variance weighting of two independent measurements of one quantity: the minimum-
/// variance unbiased combination (a/σ_a² + b/σ_b²)/(1/σ_a² + 1/σ_b²), variance
/// 1/(1/σ_a² + 1/σ_b²). A zero variance is an exact measurement and wins outright (both zero:
/// their mean).
fn inverse_variance_pair(a: f64, var_a: f64, b: f64, var_b: f64) -> (f64, f64) {
    match (var_a > 0.0, var_b > 0.0) {
        (true, true) => {
            let (ia, ib) = (1.0 / var_a, 1.0 / var_b);
            ((a * ia + b * ib) / (ia + ib), 1.0 / (ia + ib))
        }
        (false, true) => (a, var_a),
        (true, false) => (b, var_b),
        (false, false) => (0.5 * (a + b), 0.0),
    }
}

/// [`inverse_variance_pair`] for two directions (the second unwrapped next to the first).
pub fn inverse_variance_direction(a: DirectionEstimate, b: DirectionEstimate) -> DirectionEstimate {
    let b_near = a.direction_rad + wrap_pi(b.direction_rad - a.direction_rad);
    let (d, v) = inverse_variance_pair(a.direction_rad, a.var_rad2, b_near, b.var_rad2);
    DirectionEstimate {
        direction_rad: wrap_pi(d),
        var_rad2: v,
    }
}

/// Inverse-variance weighting of two independent measurements of one distance
/// ([`inverse_variance_pair`]).
pub fn inverse_variance(a: DistanceEstimate, b: DistanceEstimate) -> DistanceEstimate {
    let (s_m, var_m2) = inverse_variance_pair(a.s_m, a.var_m2, b.s_m, b.var_m2);
    DistanceEstimate { s_m, var_m2 }
}

/// Total-least-squares line through the horizontal (E, N) coordinates of `pts`, oriented from
/// the first point towards the last.
pub fn fit_line(
    what: &'static str,
    pts: &[TrackPoint],
    cfg: &CalibConfig,
) -> Result<LineFit, CalibError> {
    check_track(what, pts)?;
    let need = cfg.min_points.max(2);
    if pts.len() < need {
        return Err(CalibError::TooFewPoints {
            what,
            have: pts.len(),
            need,
        });
    }
    let n = pts.len() as f64;
    let (mx, my) = (
        pts.iter().map(|p| p.enu.x).sum::<f64>() / n,
        pts.iter().map(|p| p.enu.y).sum::<f64>() / n,
    );
    let (mut sxx, mut syy, mut sxy) = (0.0, 0.0, 0.0);
    for p in pts {
        let (dx, dy) = (p.enu.x - mx, p.enu.y - my);
        sxx += dx * dx;
        syy += dy * dy;
        sxy += dx * dy;
    }
    // Principal axis of the 2×2 scatter matrix: the direction minimising the perpendicular
    // sum of squares (closed form for the symmetric 2×2 eigenproblem).
    let mut beta = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    let (sb, cb) = beta.sin_cos();
    let (first, last) = (pts[0].enu, pts[pts.len() - 1].enu);
    if (last.x - first.x) * cb + (last.y - first.y) * sb < 0.0 {
        beta += core::f64::consts::PI; // orient along travel
    }
    let beta = wrap_pi(beta);
    let (sb, cb) = beta.sin_cos();
    let (mut ss, mut max_r, mut lo, mut hi) = (0.0, 0.0f64, f64::INFINITY, f64::NEG_INFINITY);
    for p in pts {
        let (dx, dy) = (p.enu.x - mx, p.enu.y - my);
        let along = dx * cb + dy * sb;
        let perp = -dx * sb + dy * cb;
        ss += perp * perp;
        max_r = max_r.max(perp.abs());
        lo = lo.min(along);
        hi = hi.max(along);
    }
    let length = hi - lo;
    if length.is_nan() || length < cfg.min_baseline_m {
        return Err(CalibError::ShortBaseline {
            what,
            have_m: length,
            min_m: cfg.min_baseline_m,
        });
    }
    Ok(LineFit {
        direction_rad: beta,
        slope: if cb.abs() < 1e-300 {
            f64::INFINITY.copysign(sb)
        } else {
            sb / cb
        },
        rms_residual_m: (ss / n).sqrt(),
        max_residual_m: max_r,
        length_m: length,
        n: pts.len(),
    })
}

/// eq (29) through direction angles: θ = β_A − β_B over the common time span of the tracks.
pub fn mounting_heading(
    track_a: &[TrackPoint],
    track_b: &[TrackPoint],
    cfg: &CalibConfig,
) -> Result<(f64, LineFit, LineFit), CalibError> {
    check_track("track A (GPS)", track_a)?;
    check_track("track B (dead reckoning)", track_b)?;
    let (Some(a0), Some(a1), Some(b0), Some(b1)) = (
        track_a.first(),
        track_a.last(),
        track_b.first(),
        track_b.last(),
    ) else {
        return Err(CalibError::TooFewPoints {
            what: "tracks",
            have: 0,
            need: cfg.min_points.max(2),
        });
    };
    // Compare the same stretch of road: only the time overlap of both tracks.
    let (t_from, t_to) = (a0.t_s.max(b0.t_s), a1.t_s.min(b1.t_s));
    let within = |v: &[TrackPoint]| -> Vec<TrackPoint> {
        v.iter()
            .copied()
            .filter(|p| p.t_s >= t_from && p.t_s <= t_to)
            .collect()
    };
    let fit_a = fit_line("track A (GPS)", &within(track_a), cfg)?;
    let fit_b = fit_line("track B (dead reckoning)", &within(track_b), cfg)?;
    Ok((
        wrap_pi(fit_a.direction_rad - fit_b.direction_rad),
        fit_a,
        fit_b,
    ))
}

/// The whole §1.2.3 procedure: P and Q are the first and last GPS points (pass stop-averaged
/// points via [`mean_point`] for accuracy), s_LDV is integrated over their times, θ from the
/// line fits of the GPS track and the dead-reckoned track.
pub fn calibrate(
    gps: &[TrackPoint],
    ldv: &[(f64, Vector3<f64>)],
    dr_track: &[TrackPoint],
    kind: DistanceKind,
    cfg: &CalibConfig,
) -> Result<Calibration, CalibError> {
    check_track("GPS track", gps)?;
    let (Some(p), Some(q)) = (gps.first(), gps.last()) else {
        return Err(CalibError::TooFewPoints {
            what: "GPS track",
            have: 0,
            need: 2,
        });
    };
    let s_ldv = ldv_distance_m(ldv, p.t_s, q.t_s, kind)?;
    let (k, s_gps) = scale_factor(p, q, s_ldv, kind, cfg)?;
    let (theta, fit_a, fit_b) = mounting_heading(gps, dr_track, cfg)?;
    Ok(Calibration {
        k_ldv: k,
        s_gps_m: s_gps,
        s_ldv_m: s_ldv,
        theta_rad: theta,
        fit_a,
        fit_b,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    type Tracks = (Vec<TrackPoint>, Vec<(f64, Vector3<f64>)>, Vec<TrackPoint>);

    /// Straight drive at course β (CCW from east), speed 11.1 m/s, 4 km; the LDV reads
    /// speed / k_true; the DR track runs at β − θ_true with the LDV distance.
    fn tracks(beta: f64, k_true: f64, theta_true: f64) -> Tracks {
        let v = 11.1;
        let dir = |b: f64| Vector3::new(b.cos(), b.sin(), 0.0);
        let p0 = Vector3::new(120.0, -35.0, 2.0);
        let gps: Vec<TrackPoint> = (0..=360)
            .map(|i| {
                let t = i as f64;
                TrackPoint {
                    t_s: t,
                    enu: p0 + dir(beta) * v * t,
                }
            })
            .collect();
        let ldv: Vec<(f64, Vector3<f64>)> = (0..=36_000)
            .map(|i| {
                let t = i as f64 * 0.01;
                (t, dir(beta - theta_true) * v / k_true)
            })
            .collect();
        let dr: Vec<TrackPoint> = (0..=3600)
            .map(|i| {
                let t = i as f64 * 0.1;
                TrackPoint {
                    t_s: t,
                    enu: p0 + dir(beta - theta_true) * v / k_true * t,
                }
            })
            .collect();
        (gps, ldv, dr)
    }

    #[test]
    fn noise_free_calibration_recovers_scale_and_mounting() {
        let cfg = CalibConfig::default();
        for beta_deg in [30.0, 90.0, -90.0, 179.9, -120.0] {
            let (k_true, theta_true) = (1.0021, 0.43f64.to_radians());
            let (gps, ldv, dr) = tracks(f64::to_radians(beta_deg), k_true, theta_true);
            let c = calibrate(&gps, &ldv, &dr, DistanceKind::Horizontal, &cfg).unwrap();
            let k_ppm = (c.k_ldv / k_true - 1.0) * 1e6;
            let th_err = (c.theta_rad - theta_true).to_degrees();
            println!(
                "calib course {beta_deg}°: k error {k_ppm:.3e} ppm, θ error {th_err:.2e}°, \
                 residuals A {:.1e} m, B {:.1e} m",
                c.fit_a.rms_residual_m, c.fit_b.rms_residual_m
            );
            assert!(k_ppm.abs() < 10.0);
            assert!(th_err.abs() < 0.005);
            assert!(c.fit_a.rms_residual_m < 1e-6);
        }
        // Spatial distance with a |v| sample stream gives the same k on a level road.
        let (gps, ldv, dr) = tracks(0.3, 0.998, -0.2f64.to_radians());
        let c = calibrate(&gps, &ldv, &dr, DistanceKind::Spatial, &cfg).unwrap();
        assert!((c.k_ldv / 0.998 - 1.0).abs() < 1e-5);
        // Stop averaging.
        let m = mean_point(&gps, 0.0, 2.0).unwrap();
        assert!((m.enu - gps[1].enu).norm() < 1e-9);
    }

    /// The replica receiver (docs/replica.md): GM 2.5 m / 300 s + 0.3 m white, velocity 0.05 m/s.
    const REPLICA_GPS: GpsErrorModel = GpsErrorModel {
        gm_sigma_m: 2.5,
        gm_tau_s: 300.0,
        white_sigma_m: 0.3,
        velocity_sigma_m_per_s: 0.05,
    };

    /// Quintic smoothstep 6x⁵ − 15x⁴ + 10x³ on [0, 1] (C², as the simulator's speed ramps).
    fn smoothstep(x: f64) -> f64 {
        let x = x.clamp(0.0, 1.0);
        x * x * x * (10.0 + x * (-15.0 + 6.0 * x))
    }

    /// A calibration drive at 1 Hz: stop at P for 60 s, a 12 s ramp to 11.1 m/s, cruise, a 9 s
    /// ramp down, stop at Q for 60 s; the fixes sit `phase_s` after whole seconds, off the
    /// ramps' knots. Returns (fix times, true speed, P span, Q span, velocity interval, P–Q
    /// distance). Course β is applied by the caller.
    struct Drive {
        t: Vec<f64>,
        speed: Vec<f64>,
        p_span: (f64, f64),
        q_span: (f64, f64),
        v_span: (f64, f64),
        distance_m: f64,
    }

    fn drive(phase_s: f64) -> Drive {
        let (v, ramp_up, cruise, ramp_down, stop) = (11.1, 12.0, 340.0, 9.0, 60.0);
        let t0 = stop; // motion starts
        let t1 = t0 + ramp_up + cruise + ramp_down; // motion ends
        let speed_at = |t: f64| {
            if t < t0 + ramp_up {
                v * smoothstep((t - t0) / ramp_up)
            } else {
                v * (1.0 - smoothstep((t - (t1 - ramp_down)) / ramp_down))
            }
        };
        let t: Vec<f64> = (0..(t1 + stop) as usize)
            .map(|i| i as f64 + phase_s)
            .collect();
        Drive {
            speed: t.iter().map(|&x| speed_at(x)).collect(),
            t,
            p_span: (0.0, t0),
            q_span: (t1, t1 + stop),
            // Rest at both ends, as `ldvnav calibrate` takes it: 5 s into each stop.
            v_span: (t0 - 5.0, t1 + 5.0),
            // ∫ of a smoothstep ramp is half its length × the speed.
            distance_m: v * (0.5 * ramp_up + cruise + 0.5 * ramp_down),
        }
    }

    /// Noise-free: both s_gps measurements and their combination give the P–Q distance, and
    /// eq (28) the scale, to well under the 10 ppm the issue asks (the trapezoid rule on the
    /// C² ramps sampled at 1 Hz is the only approximation).
    #[test]
    fn noise_free_gps_distances_recover_the_scale() {
        let cfg = CalibConfig::default();
        let k_true = 0.99813;
        for (beta_deg, phase) in [(30.0, 0.0), (-100.0, 0.37), (179.0, 0.81)] {
            let d = drive(phase);
            let u = {
                let b: f64 = f64::to_radians(beta_deg);
                [b.cos(), b.sin()]
            };
            let p0 = Vector3::new(-300.0, 812.0, 4.0);
            let q0 = p0 + Vector3::new(u[0], u[1], 0.0) * d.distance_m;
            let gps: Vec<TrackPoint> =
                d.t.iter()
                    .map(|&t| TrackPoint {
                        t_s: t,
                        enu: if t <= d.p_span.1 { p0 } else { q0 },
                    })
                    .filter(|p| p.t_s <= d.p_span.1 || p.t_s >= d.q_span.0)
                    .collect();
            let vel: Vec<(f64, [f64; 2])> =
                d.t.iter()
                    .zip(&d.speed)
                    .map(|(&t, &s)| (t, [s * u[0], s * u[1]]))
                    .collect();
            let (pos, _, _) =
                position_difference_distance(&gps, d.p_span, d.q_span, &REPLICA_GPS).unwrap();
            let v = velocity_distance(&vel, d.v_span.0, d.v_span.1, &REPLICA_GPS, &cfg).unwrap();
            let c = inverse_variance(pos, v);
            // eq (29)'s direction from the velocity, and a chord of the true track.
            let dir = velocity_direction(&vel, d.v_span.0, d.v_span.1, &REPLICA_GPS, &cfg)
                .unwrap()
                .direction_rad;
            let b = f64::to_radians(beta_deg);
            assert!(wrap_pi(dir - b).abs() < 1e-12, "{dir} vs {b}");
            let chord = chord_direction(&[gps[0], gps[gps.len() - 1]], 1.5, 400.0, &cfg).unwrap();
            assert!(wrap_pi(chord - b).abs() < 1e-12, "{chord} vs {b}");
            let s_ldv = d.distance_m / k_true;
            for (what, e) in [("position", pos), ("velocity", v), ("combined", c)] {
                let k = scale_factor_of_distances(e.s_m, s_ldv, &cfg).unwrap();
                let ppm = (k / k_true - 1.0) * 1e6;
                println!(
                    "noise-free s_gps {what} (β {beta_deg}°, phase {phase} s): {ppm:+.2e} ppm"
                );
                assert!(ppm.abs() < 10.0, "{what}: {ppm} ppm");
            }
        }
    }

    /// The closed forms of the stop-difference variance: one fix per end, a GM so slow that it
    /// cancels, and one so fast that it averages like white noise.
    #[test]
    fn stop_difference_variance_closed_forms() {
        let m = REPLICA_GPS;
        let (s2, w2) = (m.gm_sigma_m.powi(2), m.white_sigma_m.powi(2));
        let one = m.stop_difference_variance_m2(&[10.0], &[430.0]);
        let expect = 2.0 * s2 * (1.0 - (-420.0f64 / 300.0).exp()) + 2.0 * w2;
        assert!((one / expect - 1.0).abs() < 1e-12, "{one} {expect}");
        let p: Vec<f64> = (0..60).map(f64::from).collect();
        let q: Vec<f64> = (400..460).map(f64::from).collect();
        let slow = GpsErrorModel {
            gm_tau_s: 1e12,
            ..m
        };
        let v = slow.stop_difference_variance_m2(&p, &q);
        assert!((v / (2.0 * w2 / 60.0) - 1.0).abs() < 1e-5, "{v}");
        let fast = GpsErrorModel {
            gm_tau_s: 1e-6,
            ..m
        };
        let v = fast.stop_difference_variance_m2(&p, &q);
        assert!((v / (2.0 * (s2 + w2) / 60.0) - 1.0).abs() < 1e-9, "{v}");
    }

    /// Sample mean and variance.
    fn mean_var(e: &[f64]) -> (f64, f64) {
        let n = e.len() as f64;
        let mean = e.iter().sum::<f64>() / n;
        let var = e.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
        (mean, var)
    }

    /// Monte Carlo over synthetic GPS errors drawn from the model (per axis: GM by its exact
    /// discrete recursion, white position noise, white velocity noise): the sample variance of
    /// each GPS measurement's error (eq 28's two distances, eq 29's two track directions) and
    /// of their inverse-variance combinations must match the variance the functions claim.
    /// 10 000 drives give a sample variance to ±1.4 % (1σ); the tolerance is ±6 %. It can
    /// fail: the distance variance without the P–Q correlation (2σ² + 2σ_w²/n) is 31 % high,
    /// the line-fit variance with the errors taken as white (σ² + σ_w²)/Σu² is ≈ 50× low, and
    /// both are checked to fall outside. The combinations must also beat either measurement
    /// alone and be unbiased.
    #[test]
    fn combined_estimators_variances_match_monte_carlo() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, StandardNormal};
        let m = REPLICA_GPS;
        let cfg = CalibConfig::default();
        let d = drive(0.0);
        let course = 0.9273f64; // rad, counter-clockwise from east
        let u = [course.cos(), course.sin()];
        // True along-track position at every fix (the exact value does not matter: the
        // direction errors are across track).
        let mut along = vec![0.0; d.t.len()];
        for i in 1..d.t.len() {
            along[i] = along[i - 1] + 0.5 * (d.speed[i] + d.speed[i - 1]) * (d.t[i] - d.t[i - 1]);
        }
        let driving = |t: f64| t > d.p_span.1 + 2.0 && t < d.q_span.0 - 2.0;
        let truth_track: Vec<TrackPoint> =
            d.t.iter()
                .zip(&along)
                .filter(|(t, _)| driving(**t))
                .map(|(&t, &a)| TrackPoint {
                    t_s: t,
                    enu: Vector3::new(a * u[0], a * u[1], 0.0),
                })
                .collect();
        let truth_fit = fit_line("truth", &truth_track, &cfg).unwrap();
        let var_line = m.line_direction_variance_rad2(&truth_track, &truth_fit);
        let (t1, t2) = (truth_track[0].t_s, truth_track[truth_track.len() - 1].t_s);

        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(20_180_028);
        let mut g = || -> f64 { StandardNormal.sample(&mut rng) };
        let phi = (-1.0 / m.gm_tau_s).exp(); // 1 Hz fixes
        let trials = 10_000;
        let mut e: [Vec<f64>; 6] = Default::default();
        let mut claimed = [0.0; 6];
        for _ in 0..trials {
            let mut gm = [m.gm_sigma_m * g(), m.gm_sigma_m * g()];
            let (mut stops, mut track, mut vel) = (Vec::new(), Vec::new(), Vec::new());
            for (i, (&t, &s)) in d.t.iter().zip(&d.speed).enumerate() {
                if i > 0 {
                    for x in &mut gm {
                        *x = phi * *x + m.gm_sigma_m * (1.0 - phi * phi).sqrt() * g();
                    }
                }
                let (ex, ey) = (gm[0] + m.white_sigma_m * g(), gm[1] + m.white_sigma_m * g());
                let fix = TrackPoint {
                    t_s: t,
                    enu: Vector3::new(along[i] * u[0] + ex, along[i] * u[1] + ey, 0.0),
                };
                if t <= d.p_span.1 || t >= d.q_span.0 {
                    stops.push(fix);
                }
                if driving(t) {
                    track.push(fix);
                }
                let sv = m.velocity_sigma_m_per_s;
                vel.push((t, [s * u[0] + sv * g(), s * u[1] + sv * g()]));
            }
            // eq (28): the two distances and their combination.
            let (pos, _, _) = position_difference_distance(&stops, d.p_span, d.q_span, &m).unwrap();
            let v = velocity_distance(&vel, d.v_span.0, d.v_span.1, &m, &cfg).unwrap();
            let c = inverse_variance(pos, v);
            // eq (29): track A's direction from the positions' line and from the velocity.
            let fit = fit_line("A", &track, &cfg).unwrap();
            let line = DirectionEstimate {
                direction_rad: fit.direction_rad,
                var_rad2: var_line,
            };
            let vdir = velocity_direction(&vel, t1, t2, &m, &cfg).unwrap();
            let cdir = inverse_variance_direction(line, vdir);
            for (k, (err, var)) in [
                (pos.s_m - d.distance_m, pos.var_m2),
                (v.s_m - d.distance_m, v.var_m2),
                (c.s_m - d.distance_m, c.var_m2),
                (wrap_pi(line.direction_rad - course), line.var_rad2),
                (wrap_pi(vdir.direction_rad - course), vdir.var_rad2),
                (wrap_pi(cdir.direction_rad - course), cdir.var_rad2),
            ]
            .into_iter()
            .enumerate()
            {
                e[k].push(err);
                claimed[k] = var;
            }
        }
        let names = [
            "s_gps position difference [m]",
            "s_gps velocity integral [m]",
            "s_gps combined [m]",
            "track A direction, line fit [rad]",
            "track A direction, velocity [rad]",
            "track A direction, combined [rad]",
        ];
        for k in 0..6 {
            let (mean, var) = mean_var(&e[k]);
            println!(
                "{}: MC σ {:.3e}, claimed {:.3e} (ratio of variances {:.3}), mean {mean:+.2e}",
                names[k],
                var.sqrt(),
                claimed[k].sqrt(),
                var / claimed[k]
            );
            assert!(
                (var / claimed[k] - 1.0).abs() < 0.06,
                "{}: {var} vs {}",
                names[k],
                claimed[k]
            );
            // Unbiased: the mean within 4σ of its own sampling error.
            assert!(
                mean.abs() < 4.0 * (var / trials as f64).sqrt(),
                "{}: mean {mean}",
                names[k]
            );
        }
        // The test tells the correlated model from white-noise shortcuts.
        let (_, v_pos) = mean_var(&e[0]);
        let naive = 2.0 * (m.gm_sigma_m.powi(2) + m.white_sigma_m.powi(2) / 60.0);
        assert!(
            (v_pos / naive - 1.0).abs() > 0.06,
            "{v_pos} vs naive {naive}"
        );
        let (_, v_line) = mean_var(&e[3]);
        let a: Vec<f64> = truth_track
            .iter()
            .map(|p| p.enu.x * u[0] + p.enu.y * u[1])
            .collect();
        let a_mean = a.iter().sum::<f64>() / a.len() as f64;
        let uu: f64 = a.iter().map(|x| (x - a_mean).powi(2)).sum();
        let white = (m.gm_sigma_m.powi(2) + m.white_sigma_m.powi(2)) / uu;
        assert!(
            (v_line / white - 1.0).abs() > 0.06,
            "{v_line} vs white {white}"
        );
        assert!(claimed[2] < claimed[0].min(claimed[1]));
        assert!(claimed[5] < claimed[3].min(claimed[4]));
    }

    #[test]
    fn eq29_form_agrees_where_slopes_are_finite() {
        let cfg = CalibConfig::default();
        let (gps, _, dr) = tracks(0.7, 1.0, 0.01);
        let (theta, a, b) = mounting_heading(&gps, &dr, &cfg).unwrap();
        let eq29 = ((a.slope - b.slope) / (1.0 + a.slope * b.slope)).atan();
        assert!((theta - eq29).abs() < 1e-12, "{theta} {eq29}");
    }

    #[test]
    fn degenerate_inputs_are_errors() {
        let cfg = CalibConfig::default();
        let (gps, ldv, dr) = tracks(0.5, 1.0, 0.0);
        // Too few points.
        assert!(matches!(
            mounting_heading(&gps[..2], &dr, &cfg),
            Err(CalibError::TooFewPoints { .. })
        ));
        // Too short a baseline: 5 s of driving is 55 m.
        assert!(matches!(
            calibrate(&gps[..6], &ldv, &dr, DistanceKind::Horizontal, &cfg),
            Err(CalibError::ShortBaseline { .. })
        ));
        // Parked: all points coincide.
        let parked: Vec<TrackPoint> = (0..10)
            .map(|i| TrackPoint {
                t_s: i as f64,
                enu: Vector3::zeros(),
            })
            .collect();
        assert!(fit_line("parked", &parked, &cfg).is_err());
        // Non-finite and unordered input.
        let mut bad = gps.clone();
        bad[3].enu.x = f64::NAN;
        assert!(matches!(
            fit_line("bad", &bad, &cfg),
            Err(CalibError::Invalid(_))
        ));
        let mut back = gps.clone();
        back[4].t_s = 1.0;
        assert!(fit_line("back", &back, &cfg).is_err());
        assert!(ldv_distance_m(&ldv, -1.0, 10.0, DistanceKind::Horizontal).is_err());
        assert!(ldv_distance_m(&ldv[..1], 0.0, 0.0, DistanceKind::Horizontal).is_err());
    }
}
