//! `ldvnav calibrate`: the paper's §1.2.3 procedure on a calibration run.
//!
//! The car stands, then drives a straight road from a stop at P to a stop at Q. From that:
//! eq (28) k = s_GPS / s_LDV with P and Q averaged over their stops, and eq (29) the mounting
//! heading θ between the GPS track (the vehicle's heading) and the track dead-reckoned from the
//! IMU heading and the LDV velocity. The IMU heading comes from a stationary analytic
//! alignment on the initial stop and free inertial navigation through the run (a few minutes:
//! the gyro-bias heading drift is ≪ the GPS track-fit error).

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;
use ldvnav_fusion::config::{CalibrationFile, CalibrationLdv, SensorFile};
use ldvnav_fusion::increment_of;
use ldvnav_nav::align::{coarse_align_stationary, mean_rates};
use ldvnav_nav::calib::{
    CalibConfig, DistanceKind, TrackPoint, ldv_distance_m, mean_point, mounting_heading,
    scale_factor,
};
use ldvnav_nav::dr::DeadReckoner;
use ldvnav_nav::earth::{Geodetic, geodetic_to_enu};
use ldvnav_nav::kf;
use ldvnav_nav::mech::{Mechanization, VerticalChannel};
use ldvnav_nav::state::{Increment, NavState};
use ldvnav_samples::{GpsFix, ImuIncrement, LdvDoppler, gps_status, ldv_status};
use nalgebra::{UnitQuaternion, Vector3};
use serde::Serialize;

use crate::common::{load_sensors, report_read_problems};

/// Arguments of `ldvnav calibrate`.
#[derive(Args)]
pub struct CalibrateArgs {
    /// Calibration-run MCAP.
    #[arg(long)]
    input: PathBuf,
    /// Sensor spec file (default: the embedded replica sheet).
    #[arg(long)]
    sensors: Option<PathBuf>,
    /// Output calibration TOML.
    #[arg(long)]
    out: PathBuf,
    /// Print a JSON summary on stdout.
    #[arg(long)]
    json: bool,
}

/// What the calibration found, for reports.
#[derive(Debug, Clone, Serialize)]
pub struct CalibReport {
    /// eq (28).
    pub scale_factor: f64,
    /// eq (29) [°].
    pub mounting_heading_deg: f64,
    /// GPS distance P→Q [m].
    pub s_gps_m: f64,
    /// LDV distance P→Q [m].
    pub s_ldv_m: f64,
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
) -> Result<CalibReport> {
    let end_s = imu
        .last()
        .map(|s| s.t_ns as f64 * NS)
        .context("no IMU data")?;
    let stops = stops(ldv, sensors, end_s);
    if stops.len() < 2 {
        bail!(
            "calibration run needs a stop at P and a stop at Q; found {} stops of ≥ 10 s",
            stops.len()
        );
    }
    // P and Q: the stops around the longest drive.
    let (pi, _) = stops
        .windows(2)
        .enumerate()
        .map(|(i, w)| (i, w[1].0 - w[0].1))
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .context("no drive between stops")?;
    let (p_stop, q_stop) = (stops[pi], stops[pi + 1]);
    let first_stop = stops[0];

    let valid_gps: Vec<&GpsFix> = gps
        .iter()
        .filter(|g| g.status & gps_status::POSITION_VALID != 0)
        .collect();
    let g0 = valid_gps.first().context("no valid GPS fix")?;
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

    // Stationary analytic alignment on the first stop (leave 1 s margin before motion).
    let align_to_ns = ((first_stop.1 - 1.0).max(first_stop.0 + 1.0) / NS) as u64;
    let incs: Vec<Increment> = imu
        .iter()
        .filter(|s| s.t_ns <= align_to_ns)
        .map(increment_of)
        .collect();
    let start_pt = mean_point(&gps_pts, first_stop.0, first_stop.1)?;
    let start = ldvnav_nav::earth::enu_to_geodetic(&start_pt.enu, &origin);
    let (mean_f, mean_w) = mean_rates(&incs)?;
    let c_nb = coarse_align_stationary(&mean_f, &mean_w, start.lat_rad)?;
    let t_start = incs
        .last()
        .map(|i| i.t_ns)
        .context("no IMU data in the first stop")?;

    let cfg = sensors.to_config(
        ldvnav_fusion::Mode::Ldv2d,
        start,
        &CalibrationFile::default(),
    );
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
    let mut ldv_vel = Vec::new();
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
            let v_l = if l.status & ldv_status::BOTH_VALID == ldv_status::BOTH_VALID {
                cfg.ldv
                    .geometry
                    .velocity_2d(l.doppler_fwd_hz, l.doppler_bwd_hz)
            } else {
                // Invalid below 0.1 km/h: the car stands (the run has no dropouts).
                Vector3::zeros()
            };
            let w_nb = kf::omega_nb_body(&omega, &c, &st.pos, &st.vel_enu);
            let v_b = ldvnav_nav::ldv::imu_body_velocity(
                &v_l,
                &nalgebra::Matrix3::identity(),
                &w_nb,
                &cfg.ldv.lever_arm_b,
                ldvnav_nav::ldv::MEASURED_AXES_2D,
            );
            if dr.update(l.t_ns, &c, &v_b).is_ok() {
                let t = l.t_ns as f64 * NS;
                track_b.push(TrackPoint {
                    t_s: t,
                    enu: geodetic_to_enu(&dr.position(), &origin),
                });
                ldv_vel.push((t, c * v_b));
            }
        }
    }
    let ccfg = CalibConfig::default();
    let p = mean_point(&gps_pts, p_stop.0, p_stop.1)?;
    let q = mean_point(&gps_pts, q_stop.0, q_stop.1)?;
    // Integrate the LDV over the whole P→Q drive, from mid-stop to mid-stop.
    let (ta, tb) = (0.5 * (p_stop.0 + p_stop.1), 0.5 * (q_stop.0 + q_stop.1));
    let s_ldv = ldv_distance_m(
        &ldv_vel,
        ta.max(ldv_vel.first().map(|x| x.0).unwrap_or(ta)),
        tb,
        DistanceKind::Horizontal,
    )?;
    let (k, s_gps) = scale_factor(&p, &q, s_ldv, DistanceKind::Horizontal, &ccfg)?;
    // Tracks of the drive itself (moving part between the stops).
    let in_drive = |t: f64| t > p_stop.1 + 2.0 && t < q_stop.0 - 2.0;
    let track_a: Vec<TrackPoint> = gps_pts
        .iter()
        .copied()
        .filter(|p| in_drive(p.t_s))
        .collect();
    let track_b: Vec<TrackPoint> = track_b.into_iter().filter(|p| in_drive(p.t_s)).collect();
    let (theta, fit_a, fit_b) = mounting_heading(&track_a, &track_b, &ccfg)?;

    let report = CalibReport {
        scale_factor: k,
        mounting_heading_deg: theta.to_degrees(),
        s_gps_m: s_gps,
        s_ldv_m: s_ldv,
        gps_fit_rms_m: fit_a.rms_residual_m,
        dr_fit_rms_m: fit_b.rms_residual_m,
    };
    Ok(report)
}

/// The calibration file of a report.
pub fn to_file(r: &CalibReport) -> CalibrationFile {
    CalibrationFile {
        ldv: CalibrationLdv {
            scale_factor: r.scale_factor,
            mounting_heading_deg: r.mounting_heading_deg,
        },
    }
}

/// `ldvnav calibrate`.
pub fn main(a: CalibrateArgs) -> Result<()> {
    let rec = ldvnav_record::read_all(&a.input)
        .with_context(|| format!("reading {}", a.input.display()))?;
    report_read_problems(&rec);
    let sensors = load_sensors(a.sensors.as_deref())?;
    let report = calibrate(&sensors, &rec.imu, &rec.ldv, &rec.gps)?;
    let file = to_file(&report);
    let text = format!(
        "# ldvnav calibration from {} (eq 28: k = s_gps / s_ldv; eq 29: IMU mounting heading)\n# s_gps = {:.3} m, s_ldv = {:.3} m, GPS fit rms {:.2} m\n{}",
        a.input.display(),
        report.s_gps_m,
        report.s_ldv_m,
        report.gps_fit_rms_m,
        file.to_toml()
    );
    std::fs::write(&a.out, text).with_context(|| format!("writing {}", a.out.display()))?;
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        eprintln!(
            "k = {:.6}, θ = {:.4}° → {}",
            report.scale_factor,
            report.mounting_heading_deg,
            a.out.display()
        );
    }
    Ok(())
}
