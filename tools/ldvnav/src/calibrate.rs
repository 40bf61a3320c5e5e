//! `ldvnav calibrate`: the command line of the paper's §1.2.3 calibration procedure, which is
//! `ldvnav_fusion::calibration` (stop detection, P and Q, stationary alignment, dead reckoning,
//! eq 28–29): the flags, the calibration file it writes and what it prints.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use ldvnav_fusion::calibration::{GpsDirection, GpsDistance, Methods, calibrate, to_file};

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
    /// The GPS distance P–Q of eq (28): the paper's stop-averaged position difference, or that
    /// combined with the integrated GPS velocity by inverse variance (needs the sensor sheet's
    /// `[gps]` section).
    #[arg(long, value_enum, default_value_t = GpsDistanceArg::Combined)]
    gps_distance: GpsDistanceArg,
    /// The GPS track direction of eq (29): the paper's line fitted through the positions, or
    /// that combined with the direction of the integrated GPS velocity by inverse variance
    /// (needs the sensor sheet's `[gps]` section).
    #[arg(long, value_enum, default_value_t = GpsDirectionArg::Combined)]
    gps_direction: GpsDirectionArg,
    /// Print a JSON summary on stdout.
    #[arg(long)]
    json: bool,
}

/// `--gps-distance` on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum GpsDistanceArg {
    /// |Q − P| from the stop-averaged GPS positions (the paper's eq 28).
    PositionDifference,
    /// |Q − P| and |∫ v_GPS dt| by inverse-variance weighting.
    Combined,
}

impl From<GpsDistanceArg> for GpsDistance {
    fn from(a: GpsDistanceArg) -> Self {
        match a {
            GpsDistanceArg::PositionDifference => GpsDistance::PositionDifference,
            GpsDistanceArg::Combined => GpsDistance::Combined,
        }
    }
}

/// `--gps-direction` on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum GpsDirectionArg {
    /// The line fitted through the GPS positions (the paper's eq 29).
    LineFit,
    /// That and the direction of ∫ v_GPS dt by inverse-variance weighting.
    Combined,
}

impl From<GpsDirectionArg> for GpsDirection {
    fn from(a: GpsDirectionArg) -> Self {
        match a {
            GpsDirectionArg::LineFit => GpsDirection::LineFit,
            GpsDirectionArg::Combined => GpsDirection::Combined,
        }
    }
}

/// `ldvnav calibrate`.
pub fn main(a: CalibrateArgs) -> Result<()> {
    let rec = ldvnav_record::read_all(&a.input)
        .with_context(|| format!("reading {}", a.input.display()))?;
    report_read_problems(&rec);
    let sensors = load_sensors(a.sensors.as_deref())?;
    let methods = Methods {
        distance: a.gps_distance.into(),
        direction: a.gps_direction.into(),
    };
    let report = calibrate(&sensors, &rec.imu, &rec.ldv, &rec.gps, methods)?;
    let file = to_file(&report);
    let sigma = |x: Option<f64>| x.map_or("unknown".to_string(), |s| format!("{s:.3} m"));
    let text = format!(
        "# ldvnav calibration from {} (eq 28: k = s_gps / s_ldv; eq 29: IMU mounting heading)\n\
         # s_gps ({}) = {:.3} m, s_ldv = {:.3} m, GPS fit rms {:.2} m\n\
         # s_gps position difference {:.3} m (1σ {}), velocity integral {} (1σ {})\n\
         # GPS direction for θ: {}\n{}",
        a.input.display(),
        report.methods.distance.name(),
        report.s_gps_m,
        report.s_ldv_m,
        report.gps_fit_rms_m,
        report.s_gps_position_m,
        sigma(report.s_gps_position_sigma_m),
        report
            .s_gps_velocity_m
            .map_or("-".to_string(), |s| format!("{s:.3} m")),
        sigma(report.s_gps_velocity_sigma_m),
        report.methods.direction.name(),
        file.to_toml()
    );
    std::fs::write(&a.out, text).with_context(|| format!("writing {}", a.out.display()))?;
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        eprintln!(
            "k = {:.6} (1σ {} ppm; 1-D forward beam {:.6}), θ = {:.4}° → {}",
            report.scale_factor,
            report
                .scale_factor_sigma_ppm
                .map_or("unknown".to_string(), |s| format!("{s:.0}")),
            report.forward_beam_scale_factor,
            report.mounting_heading_deg,
            a.out.display()
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use ldvnav_fusion::config::CalibrationFile;
    use ldvnav_nav::earth::Geodetic;
    use ldvnav_sim::{Scenario, SimOptions};

    /// Issue 13: eq (28) over the 2-D velocity fits the mean of both beams' scales; applied to
    /// the 1-D mode, whose velocity is the forward beam's alone, it leaves the forward beam's
    /// difference from that mean and on some vehicles makes the 1-D mode worse than no scale
    /// calibration. The calibration file now carries the 1-D mode's own scale. Over three
    /// vehicle seeds (the replica's calibration run): the 1-D velocity's scale error after
    /// calibration is the calibration's own noise (< 3σ of its GPS model), whatever the
    /// forward beam's error. The smoke drives' 1-D errors are printed (θ only / the 2-D k /
    /// its own k); they are dominated by the 60 s alignment's heading (RESULTS.md) and do not
    /// resolve a few hundred ppm of scale, so they are not asserted.
    #[test]
    fn the_one_d_mode_gets_its_own_scale_factor() {
        use crate::common::{navigate, simulate};
        use crate::evaluate::{PosSource, evaluate, gps_points, truth_points};
        use ldvnav_fusion::Mode;
        let cal_scn = Scenario::from_toml_str(include_str!(
            "../../../config/scenarios/paper-2018-calibration.toml"
        ))
        .expect("calibration scenario");
        let drive = Scenario::from_toml_str(include_str!("../../../config/scenarios/smoke.toml"))
            .expect("smoke scenario");
        let paper = load_sensors(None).expect("paper sheet");
        let smoke_sheet = load_sensors(Some(
            &std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../../config/sensors/smoke.toml"),
        ))
        .expect("smoke sheet");
        for vseed in 1..=3u64 {
            let copts = SimOptions {
                noise_seed: 1_000_000 + vseed,
                vehicle_seed: vseed,
                perfect: false,
            };
            let (c, v) = simulate(&cal_scn, copts, "calibration").expect("calibration run");
            let r =
                calibrate(&paper, &c.imu, &c.ldv, &c.gps, Methods::COMBINED).expect("calibrate");
            let sigma = r.scale_factor_sigma_ppm.expect("sheet has [gps]") * 1e-6;
            let kf = v.ldv_scale_error[0];
            let err_1d = |k: f64| (1.0 + kf) * k - 1.0;
            let dopts = SimOptions {
                noise_seed: vseed,
                vehicle_seed: vseed,
                perfect: false,
            };
            let (d, v2) = simulate(&drive, dopts, "drive").expect("drive");
            assert_eq!(v, v2, "the calibration run and the drive share the vehicle");
            let truth = truth_points(&d.truth);
            let gps = gps_points(&d.gps);
            let start = Geodetic {
                lat_rad: d.truth[0].lat_rad,
                lon_rad: d.truth[0].lon_rad,
                height_m: d.truth[0].height_m,
            };
            let run = |cal: &CalibrationFile| {
                let cfg = smoke_sheet.to_config(Mode::Ldv1d, start, cal);
                let out = navigate(cfg, &d.imu, &d.ldv).expect("navigate");
                evaluate(&truth, &gps, &out.nav, PosSource::Filter)
                    .expect("evaluate")
                    .truth
                    .max_horizontal_error_m
            };
            let full = to_file(&r);
            let mut heading_only = full.clone();
            heading_only.ldv.scale_factor = 1.0;
            heading_only.ldv.forward_beam_scale_factor = None;
            let mut mean_of_beams = full.clone();
            mean_of_beams.ldv.forward_beam_scale_factor = None;
            let (e_none, e_mean, e_own) = (run(&heading_only), run(&mean_of_beams), run(&full));
            println!(
                "vehicle {vseed}: beams {:+.0} / {:+.0} ppm; 1-D scale error uncalibrated {:+.0} ppm, \
                 with the 2-D k {:+.0} ppm, with its own k {:+.0} ppm (1σ {:.0}); 1-D max error \
                 {e_none:.2} m (θ only), {e_mean:.2} m (2-D k), {e_own:.2} m (own k)",
                kf * 1e6,
                v.ldv_scale_error[1] * 1e6,
                kf * 1e6,
                err_1d(r.scale_factor) * 1e6,
                err_1d(r.forward_beam_scale_factor) * 1e6,
                sigma * 1e6
            );
            // Both scale factors divide the same s_gps, so what is left in the 1-D velocity
            // with its own k is the calibration's noise (GPS distance, 1σ from its model),
            // while the 2-D k also leaves the forward beam's difference from the beams' mean.
            let own = err_1d(r.forward_beam_scale_factor).abs();
            assert!(
                own < 3.0 * sigma,
                "vehicle {vseed}: 1-D scale error {own} after calibration (1σ {sigma})"
            );
            let mean = err_1d(r.scale_factor).abs();
            let beam_difference = (kf - 0.5 * (kf + v.ldv_scale_error[1])).abs();
            assert!(
                (mean - own).abs() <= beam_difference + 1e-4,
                "vehicle {vseed}: the two k differ by more than the beams' difference"
            );
            let _ = (e_none, e_mean, e_own);
        }
    }
}
