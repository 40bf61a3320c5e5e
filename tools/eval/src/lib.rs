//! Evaluation of navigation output: horizontal error against a reference every second, the
//! summary figures the paper reports (maximum, final, % of distance travelled), attitude
//! errors, and PNG plots (the paper's Fig 7–10).
//!
//! Plain data in, numbers and files out: the CLI reads recordings and hands slices here.

pub mod plot;

use ldvnav_nav::attitude::{quat_to_euler, wrap_pi};
use ldvnav_nav::earth::{Geodetic, geodetic_to_enu};
use nalgebra::UnitQuaternion;
use serde::Serialize;
use thiserror::Error;

/// Evaluation errors.
#[derive(Debug, Error)]
pub enum EvalError {
    /// One of the inputs is empty or does not overlap the other in time.
    #[error("nothing to evaluate: {0}")]
    NoOverlap(String),
    /// Plot output failed.
    #[error("plot {path}: {msg}")]
    Plot {
        /// File being written.
        path: String,
        /// What went wrong.
        msg: String,
    },
}

/// One reference epoch (truth or GPS).
#[derive(Debug, Clone, Copy)]
pub struct RefPoint {
    /// Time [s].
    pub t_s: f64,
    /// Position.
    pub pos: Geodetic,
    /// Attitude, if the reference has one (truth does, GPS does not).
    pub q_nb: Option<UnitQuaternion<f64>>,
    /// Distance driven since the start [m] (truth only; NaN otherwise).
    pub distance_m: f64,
}

/// One navigation-output epoch.
#[derive(Debug, Clone, Copy)]
pub struct NavPoint {
    /// Time [s].
    pub t_s: f64,
    /// Position (filter or dead reckoning, as the caller chooses).
    pub pos: Geodetic,
    /// Attitude.
    pub q_nb: UnitQuaternion<f64>,
}

/// Error time series sampled once per second (at reference epochs that fall on whole seconds).
#[derive(Debug, Clone, Default, Serialize)]
pub struct ErrorSeries {
    /// Time [s].
    pub t_s: Vec<f64>,
    /// Horizontal position error [m].
    pub horizontal_m: Vec<f64>,
    /// Pitch, roll, heading error [deg] (empty when the reference has no attitude).
    pub attitude_deg: Vec<[f64; 3]>,
}

/// The figures the paper's table reports, with the JSON field names of docs/cli.md.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct Summary {
    /// Largest horizontal error over the drive [m].
    pub max_horizontal_error_m: f64,
    /// Horizontal error at the last evaluated epoch [m].
    pub final_horizontal_error_m: f64,
    /// Distance driven over the evaluated span [m].
    pub distance_m: f64,
    /// max_horizontal_error_m / distance_m × 100.
    pub max_error_pct_dt: f64,
    /// Largest absolute heading error [deg] (NaN without an attitude reference).
    pub max_heading_error_deg: f64,
    /// Number of evaluated epochs.
    pub epochs: usize,
}

/// Linear interpolation of the navigation output at time `t` (positions only vary by metres
/// between 200 Hz epochs, so interpolating the geodetic coordinates is exact enough).
fn nav_at(nav: &[NavPoint], t: f64, hint: &mut usize) -> Option<NavPoint> {
    while *hint + 1 < nav.len() && nav[*hint + 1].t_s <= t {
        *hint += 1;
    }
    let a = nav.get(*hint)?;
    if (a.t_s - t).abs() < 1e-6 {
        return Some(*a);
    }
    let b = nav.get(*hint + 1)?;
    if !(a.t_s <= t && t <= b.t_s) {
        return None;
    }
    let w = (t - a.t_s) / (b.t_s - a.t_s);
    let lerp = |x: f64, y: f64| x + w * (y - x);
    Some(NavPoint {
        t_s: t,
        pos: Geodetic {
            lat_rad: lerp(a.pos.lat_rad, b.pos.lat_rad),
            lon_rad: lerp(a.pos.lon_rad, b.pos.lon_rad),
            height_m: lerp(a.pos.height_m, b.pos.height_m),
        },
        q_nb: a.q_nb.slerp(&b.q_nb, w),
    })
}

/// The reference epochs [`error_series`] evaluates at from `from_t_s` on: the first epoch of
/// each whole second (GPS is 1 Hz; truth at the IMU rate is decimated). A caller that keeps only
/// the navigation output around these epochs (the last one at or before each and the one after
/// it) gets the same series as from the whole output.
pub fn reference_epochs(
    reference: &[RefPoint],
    from_t_s: f64,
) -> impl Iterator<Item = &RefPoint> + '_ {
    let mut next_t = from_t_s.ceil();
    reference.iter().filter(move |r| {
        if r.t_s + 1e-6 < next_t {
            return false;
        }
        next_t = r.t_s.floor() + 1.0;
        true
    })
}

/// Errors of `nav` against `reference` once per second from `from_t_s` on, at
/// [`reference_epochs`].
pub fn error_series(reference: &[RefPoint], nav: &[NavPoint], from_t_s: f64) -> ErrorSeries {
    let mut out = ErrorSeries::default();
    let mut hint = 0;
    for r in reference_epochs(reference, from_t_s) {
        let Some(n) = nav_at(nav, r.t_s, &mut hint) else {
            continue;
        };
        let d = geodetic_to_enu(&n.pos, &r.pos);
        out.t_s.push(r.t_s);
        out.horizontal_m.push(d.x.hypot(d.y));
        if let Some(q) = r.q_nb {
            let et = quat_to_euler(&q);
            let en = quat_to_euler(&n.q_nb);
            out.attitude_deg.push([
                (en.pitch_rad - et.pitch_rad).to_degrees(),
                (en.roll_rad - et.roll_rad).to_degrees(),
                // heading = −yaw, so the heading error is the negated yaw error.
                -wrap_pi(en.yaw_rad - et.yaw_rad).to_degrees(),
            ]);
        }
    }
    out
}

/// Summary figures of a series; `distance_m` is the distance driven over its span.
pub fn summarize(series: &ErrorSeries, distance_m: f64) -> Result<Summary, EvalError> {
    let last = series.horizontal_m.last().ok_or_else(|| {
        EvalError::NoOverlap("navigation output and reference do not overlap".into())
    })?;
    let max = series.horizontal_m.iter().copied().fold(0.0, f64::max);
    let max_heading = if series.attitude_deg.is_empty() {
        f64::NAN
    } else {
        series
            .attitude_deg
            .iter()
            .map(|a| a[2].abs())
            .fold(0.0, f64::max)
    };
    Ok(Summary {
        max_horizontal_error_m: max,
        final_horizontal_error_m: *last,
        distance_m,
        max_error_pct_dt: if distance_m > 0.0 {
            100.0 * max / distance_m
        } else {
            f64::NAN
        },
        max_heading_error_deg: max_heading,
        epochs: series.horizontal_m.len(),
    })
}

/// The `q` quantile (0–1) of a set of values, linearly interpolated between the sorted values
/// (the sample quantile that puts the smallest at 0 and the largest at 1); NaN when empty.
pub fn quantile(values: &[f64], q: f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let mut v = values.to_vec();
    v.sort_by(|a, b| a.total_cmp(b));
    let x = q.clamp(0.0, 1.0) * (v.len() - 1) as f64;
    let (i, f) = (x.floor() as usize, x - x.floor());
    if i + 1 < v.len() {
        v[i] + f * (v[i + 1] - v[i])
    } else {
        v[i]
    }
}

/// Median and worst (largest) of a set of values, as the replica table reports them.
pub fn median_and_worst(values: &[f64]) -> (f64, f64) {
    if values.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let mut v = values.to_vec();
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    let median = if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    };
    (median, v[n - 1])
}

#[cfg(test)]
mod tests {
    use super::*;
    use ldvnav_nav::earth::enu_to_geodetic;
    use nalgebra::Vector3;

    #[test]
    fn constant_offset_gives_constant_error() {
        let o = Geodetic::from_deg(28.2, 112.9, 50.0);
        let q = UnitQuaternion::identity();
        let reference: Vec<RefPoint> = (0..100)
            .map(|i| RefPoint {
                t_s: i as f64 * 0.5,
                pos: enu_to_geodetic(&Vector3::new(i as f64, 0.0, 0.0), &o),
                q_nb: Some(q),
                distance_m: i as f64,
            })
            .collect();
        let nav: Vec<NavPoint> = reference
            .iter()
            .map(|r| NavPoint {
                t_s: r.t_s,
                pos: enu_to_geodetic(
                    &(Vector3::new(r.distance_m, 0.0, 0.0) + Vector3::new(3.0, 4.0, 0.0)),
                    &o,
                ),
                q_nb: q,
            })
            .collect();
        let s = error_series(&reference, &nav, 0.0);
        // One epoch per whole second: t = 0..49.
        assert_eq!(s.t_s.len(), 50);
        for e in &s.horizontal_m {
            assert!((e - 5.0).abs() < 1e-3, "{e}");
        }
        let sum = summarize(&s, 99.0).unwrap();
        assert!((sum.max_error_pct_dt - 500.0 / 99.0).abs() < 1e-3);
        assert!(sum.max_heading_error_deg.abs() < 1e-9);
    }

    #[test]
    fn median_and_worst_of_five() {
        assert_eq!(median_and_worst(&[5.0, 1.0, 3.0, 9.0, 7.0]), (5.0, 9.0));
        assert_eq!(median_and_worst(&[2.0, 4.0]), (3.0, 4.0));
        assert!(summarize(&ErrorSeries::default(), 1.0).is_err());
    }

    #[test]
    fn quantile_interpolates_between_the_sorted_values() {
        let v = [5.0, 1.0, 3.0, 9.0, 7.0];
        assert_eq!(quantile(&v, 0.5), 5.0);
        assert_eq!(quantile(&v, 0.0), 1.0);
        assert_eq!(quantile(&v, 1.0), 9.0);
        // 0.9 of the way over 4 gaps: 3.6, between 7 and 9.
        assert!((quantile(&v, 0.9) - 8.2).abs() < 1e-12);
        assert_eq!(quantile(&[4.0], 0.9), 4.0);
        assert!(quantile(&[], 0.9).is_nan());
    }
}
