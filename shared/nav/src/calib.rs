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

/// Calibration limits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CalibConfig {
    /// Smallest P–Q distance for eq (28) and smallest track extent for eq (29) [m].
    pub min_baseline_m: f64,
    /// Fewest points per fitted track.
    pub min_points: usize,
}

impl Default for CalibConfig {
    fn default() -> Self {
        Self {
            min_baseline_m: 100.0,
            min_points: 3,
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
    if !(s_gps.is_finite() && s_ldv_m.is_finite()) {
        return Err(CalibError::Invalid("distance is not finite".into()));
    }
    for (what, have) in [("GPS distance P-Q", s_gps), ("LDV distance", s_ldv_m)] {
        if have < cfg.min_baseline_m {
            return Err(CalibError::ShortBaseline {
                what,
                have_m: have,
                min_m: cfg.min_baseline_m,
            });
        }
    }
    Ok((s_gps / s_ldv_m, s_gps))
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
