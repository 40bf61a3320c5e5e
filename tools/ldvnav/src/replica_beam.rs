//! The beam-level filter's part of `ldvnav replica` (beyond the paper): online calibration
//! without the calibration file, forward and smoothed; the dropout robustness drive against the
//! paper's 2-D filter; a bias step and a stuck beam injected mid-drive; convergence plots of the
//! estimated scale and mounting angles.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
use ldvnav_eval::median_and_worst;
use ldvnav_eval::plot::{Line, Style, line_chart};
use ldvnav_fusion::Mode;
use ldvnav_fusion::config::{CalibrationFile, SensorFile};
use ldvnav_nav::ldv::LdvGeometry;
use ldvnav_samples::{FilterStatus, LdvDoppler, filter_decision, ldv_status};
use ldvnav_sim::faults::{LdvFault, inject};
use ldvnav_sim::{Scenario, VehicleParams};
use serde::Serialize;

use crate::common::{NavOptions, RunOutput, SensorData, navigate_filtered};
use crate::evaluate::{self, PosSource, Report};
use crate::replica_keep::{RowKeep, StatusKeep};
use ldvnav_eval::RefPoint;

/// Default time from which each fault is injected: the first moving LDV epoch after this [s].
pub const FAULT_FROM_S: [f64; 2] = [3000.0, 5000.0];
/// The bias step added to the forward beam [Hz]: 30 kHz is ≈ 8 mm/s, about 2σ of one sample
/// at 40 km/h, too small for the per-sample gate alone.
const BIAS_STEP_HZ: f64 = 30e3;

/// What the beam study measured on one drive.
#[derive(Debug, Clone, Serialize, Default)]
pub struct BeamSeed {
    /// Final estimation error of [k (ppm), θ_m (°), ψ_m (°)] against the simulated effective
    /// values, forward filter.
    pub calibration_error: [f64; 3],
    /// Its final 1σ, same units.
    pub calibration_sigma: [f64; 3],
    /// Detection delay of the bias step on the forward beam [s] (None: never excluded).
    pub bias_delay_s: Option<f64>,
    /// Detection delay of the stuck backward beam [s].
    pub stuck_delay_s: Option<f64>,
    /// Max horizontal error with the bias step [m].
    pub bias_max_m: f64,
    /// Max horizontal error with the stuck beam [m].
    pub stuck_max_m: f64,
}

/// The effective calibration the filter estimates (`ldvnav_nav::kf_beam` docs): the common
/// scale (k_f + k_b)/2, the beam-plane pitch θ_m + (k_f − k_b)/(2 tan α), the heading ψ_m.
pub fn effective_calibration(v: &VehicleParams, g: &LdvGeometry) -> [f64; 3] {
    let [kf, kb] = v.ldv_scale_error;
    [
        0.5 * (kf + kb),
        v.ldv_mount_pitch_rad + (kf - kb) / (2.0 * g.inclination_rad.tan()),
        v.ldv_mount_yaw_rad,
    ]
}

/// Unit conversion of the three calibration quantities for reports: ppm, °, °.
fn to_report_units(x: [f64; 3]) -> [f64; 3] {
    [x[0] * 1e6, x[1].to_degrees(), x[2].to_degrees()]
}

/// Inputs shared by the runs of one seed.
pub struct SeedInputs<'a> {
    /// Sensor sheet.
    pub sensors: &'a SensorFile,
    /// The replica drive.
    pub drive: &'a Scenario,
    /// The offline calibration (for the paper's 2-D filter on the dropout drive).
    pub cal: &'a CalibrationFile,
    /// The drive's data.
    pub data: &'a SensorData,
    /// The dropout drive's data (same seeds).
    pub dropouts: &'a SensorData,
    /// Truth and GPS references of the drive and of the dropout drive.
    pub refs: [(&'a [RefPoint], &'a [RefPoint]); 2],
    /// The simulated vehicle.
    pub vehicle: &'a VehicleParams,
    /// Time from which each fault is injected [s] (the first moving LDV epoch after it).
    pub fault_from_s: [f64; 2],
}

/// One navigation run of the beam study; the runs of a seed are independent of each other.
#[derive(Debug, Clone, Copy)]
pub enum BeamJob {
    /// The beam-level filter on the drive, forward and smoothed.
    Forward,
    /// The paper's 2-D filter on the dropout drive.
    Dropouts2d,
    /// The beam-level filter on the dropout drive, forward and smoothed.
    DropoutsBeam,
    /// The beam-level filter on the drive with fault `k` of [`FAULTS`] injected.
    Fault(usize),
}

impl BeamJob {
    /// Every run of one seed, the longest first.
    pub const ALL: [BeamJob; 5] = [
        BeamJob::Forward,
        BeamJob::DropoutsBeam,
        BeamJob::Fault(0),
        BeamJob::Fault(1),
        BeamJob::Dropouts2d,
    ];
}

/// What one [`BeamJob`] measured.
pub enum BeamOut {
    /// Forward and smoothed reports, final calibration error and 1σ.
    Forward(Report, Report, Option<([f64; 3], [f64; 3])>),
    /// The 2-D filter with dropouts.
    Dropouts2d(Report),
    /// The beam-level filter with dropouts, forward and smoothed.
    DropoutsBeam(Report, Report),
    /// Fault `k`: detection delay and max error.
    Fault(usize, Option<f64>, f64),
}

/// The faults injected mid-drive.
const FAULTS: [LdvFault; 2] = [LdvFault::ForwardBias(BIAS_STEP_HZ), LdvFault::BackwardStuck];

/// Runs one job of the beam study. With `figures` = (dir, what), the forward run writes this
/// seed's convergence plots to `dir`, titled with `what` (the drive and its seeds).
pub fn run_job(
    x: &SeedInputs<'_>,
    job: BeamJob,
    figures: Option<(&Path, &str)>,
) -> Result<BeamOut> {
    let none = CalibrationFile::default();
    let beam_cfg = x.sensors.to_config(Mode::LdvBeam, x.drive.start.pos, &none);
    let (tr, gp) = x.refs[0];
    let (tr_d, gp_d) = x.refs[1];
    let opts = NavOptions {
        gps: &x.data.gps,
        smooth: true,
    };
    Ok(match job {
        BeamJob::Forward => {
            let status = if figures.is_some() {
                StatusKeep::All
            } else {
                StatusKeep::Last
            };
            let mut keep = RowKeep::new(tr, gp, status);
            let out = navigate_filtered(beam_cfg, &x.data.imu, &x.data.ldv, opts, &mut keep)?;
            let fwd = evaluate::evaluate(tr, gp, &out.whole_drive(), PosSource::Filter)?;
            let smoothed = out
                .whole_drive_smoothed()
                .context("the smoother produced nothing")?;
            let sm = evaluate::evaluate(tr, gp, &smoothed, PosSource::Filter)?;
            let truth = effective_calibration(x.vehicle, &beam_cfg.ldv.geometry);
            let cal = out.status.last().map(|last| {
                let e: [f64; 3] = core::array::from_fn(|i| last.ldv_calibration[i] - truth[i]);
                (
                    to_report_units(e),
                    to_report_units(last.ldv_calibration_std),
                )
            });
            if let Some((dir, what)) = figures {
                convergence_plots(dir, what, &out, &truth, &imu_limits(x.vehicle))?;
            }
            BeamOut::Forward(fwd, sm, cal)
        }
        BeamJob::Dropouts2d => {
            let cfg_2d = x.sensors.to_config(Mode::Ldv2d, x.drive.start.pos, x.cal);
            let mut keep = RowKeep::new(tr_d, gp_d, StatusKeep::Nothing);
            let d2 = navigate_filtered(
                cfg_2d,
                &x.dropouts.imu,
                &x.dropouts.ldv,
                NavOptions::default(),
                &mut keep,
            )?;
            BeamOut::Dropouts2d(evaluate::evaluate(
                tr_d,
                gp_d,
                &d2.whole_drive(),
                PosSource::Filter,
            )?)
        }
        BeamJob::DropoutsBeam => {
            let mut keep = RowKeep::new(tr_d, gp_d, StatusKeep::Nothing);
            let db =
                navigate_filtered(beam_cfg, &x.dropouts.imu, &x.dropouts.ldv, opts, &mut keep)?;
            let drop_beam = evaluate::evaluate(tr_d, gp_d, &db.whole_drive(), PosSource::Filter)?;
            let drop_beam_sm = evaluate::evaluate(
                tr_d,
                gp_d,
                &db.whole_drive_smoothed()
                    .context("the smoother produced nothing")?,
                PosSource::Filter,
            )?;
            BeamOut::DropoutsBeam(drop_beam, drop_beam_sm)
        }
        BeamJob::Fault(k) => {
            let fault = FAULTS[k];
            let from = fault_start(&x.data.ldv, x.fault_from_s[k], &beam_cfg.ldv.geometry)?;
            let mut ldv = x.data.ldv.clone();
            inject(&mut ldv, from, fault);
            let t_fault = ldv[from].t_ns;
            let mut keep = RowKeep::new(
                tr,
                gp,
                StatusKeep::FirstExcluded {
                    beam: k as u32,
                    from_ns: t_fault,
                },
            );
            let run = navigate_filtered(
                beam_cfg,
                &x.data.imu,
                &ldv,
                NavOptions::default(),
                &mut keep,
            )?;
            drop(ldv);
            let rep = evaluate::evaluate(tr, gp, &run.whole_drive(), PosSource::Filter)?;
            let delay = detection_delay(&run.status, k as u32, t_fault);
            BeamOut::Fault(k, delay, rep.truth.max_horizontal_error_m)
        }
    })
}

/// Rows of the beam study for one seed, (key, report), and the extra measurements, from the
/// outputs of [`BeamJob::ALL`].
pub fn assemble(outs: Vec<BeamOut>) -> Result<(Vec<(&'static str, Report)>, BeamSeed)> {
    let mut seed = BeamSeed::default();
    let (mut fwd, mut sm, mut d2, mut db, mut dbs) = (None, None, None, None, None);
    for o in outs {
        match o {
            BeamOut::Forward(f, s, cal) => {
                if let Some((e, sd)) = cal {
                    seed.calibration_error = e;
                    seed.calibration_sigma = sd;
                }
                (fwd, sm) = (Some(f), Some(s));
            }
            BeamOut::Dropouts2d(r) => d2 = Some(r),
            BeamOut::DropoutsBeam(f, s) => (db, dbs) = (Some(f), Some(s)),
            BeamOut::Fault(0, delay, max) => {
                seed.bias_delay_s = delay;
                seed.bias_max_m = max;
            }
            BeamOut::Fault(_, delay, max) => {
                seed.stuck_delay_s = delay;
                seed.stuck_max_m = max;
            }
        }
    }
    let missing = || anyhow::anyhow!("a beam-study run is missing");
    Ok((
        vec![
            ("ldv-beam", fwd.ok_or_else(missing)?),
            ("ldv-beam-smoothed", sm.ok_or_else(missing)?),
            ("ldv2d-dropouts", d2.ok_or_else(missing)?),
            ("ldv-beam-dropouts", db.ok_or_else(missing)?),
            ("ldv-beam-dropouts-smoothed", dbs.ok_or_else(missing)?),
        ],
        seed,
    ))
}

/// Index of the first LDV sample at or after `from_s` with both beams valid above 5 m/s.
fn fault_start(ldv: &[LdvDoppler], from_s: f64, g: &LdvGeometry) -> Result<usize> {
    ldv.iter()
        .position(|s| {
            s.t_ns as f64 * 1e-9 >= from_s
                && s.status & ldv_status::BOTH_VALID == ldv_status::BOTH_VALID
                && g.solve_2d(s.doppler_fwd_hz, s.doppler_bwd_hz).0 > 5.0
        })
        .context("no moving epoch to inject the fault at")
}

/// Time from `t_fault_ns` to the first status that reports `beam` excluded [s].
fn detection_delay(status: &[FilterStatus], beam: u32, t_fault_ns: u64) -> Option<f64> {
    status
        .iter()
        .find(|s| s.t_ns >= t_fault_ns && s.decisions & filter_decision::excluded(beam) != 0)
        .map(|s| (s.t_ns - t_fault_ns) as f64 * 1e-9)
}

/// Where the online calibration cannot go below, set by IMU errors no state models (RESULTS.md,
/// online calibration), in the plots' units: the scale estimate measures the LDV against the
/// accelerometers, so it comes out off by minus the forward (body y) accelerometer's scale
/// factor [ppm]; the mounting angles are measured against the IMU axes, which are off by their
/// non-orthogonality (the vehicle's largest accelerometer term) [°].
fn imu_limits(v: &VehicleParams) -> [f64; 2] {
    let nonorth = v
        .accel_nonorthogonality_rad
        .iter()
        .fold(0.0f64, |m, x| m.max(x.abs()));
    [-v.accel_scale_factor[1] * 1e6, nonorth.to_degrees()]
}

/// Estimate − simulated of k [ppm], θ_m and ψ_m [°] with ±1σ, forward and smoothed, over the
/// drive (one point per second), with the IMU-limited level of [`imu_limits`] dashed.
fn convergence_plots(
    dir: &Path,
    what: &str,
    out: &RunOutput,
    truth: &[f64; 3],
    limits: &[f64; 2],
) -> Result<()> {
    let t0 = out.status.first().map_or(0, |s| s.t_ns);
    let names = [
        (
            "fig_beam_scale.png",
            "LDV scale factor k",
            "estimate − simulated [ppm]",
        ),
        (
            "fig_beam_mount_pitch.png",
            "LDV mounting pitch (effective)",
            "estimate − simulated [°]",
        ),
        (
            "fig_beam_mount_heading.png",
            "LDV mounting heading",
            "estimate − simulated [°]",
        ),
    ];
    let unit = |i: usize, v: f64| if i == 0 { v * 1e6 } else { v.to_degrees() };
    // Two views: the first 10 minutes, where the priors converge, and the rest of the drive.
    const SPLIT_S: f64 = 600.0;
    for (i, (file, title, ylab)) in names.iter().enumerate() {
        let mut est = Vec::new();
        let mut up = Vec::new();
        let mut lo = Vec::new();
        let mut last_s = u64::MAX;
        for s in &out.status {
            let sec = (s.t_ns - t0) / 1_000_000_000;
            if sec == last_s {
                continue;
            }
            last_s = sec;
            let t = s.t_ns as f64 * 1e-9;
            let sd = unit(i, s.ldv_calibration_std[i]);
            est.push((t, unit(i, s.ldv_calibration[i] - truth[i])));
            up.push((t, sd));
            lo.push((t, -sd));
        }
        let smooth: Vec<(f64, f64)> = out
            .smoothed_calibration
            .iter()
            .map(|(t, v, _)| (*t as f64 * 1e-9, unit(i, v[i] - truth[i])))
            .collect();
        let t_split = t0 as f64 * 1e-9 + SPLIT_S;
        for (part, early) in [("", true), ("_rest", false)] {
            let keep = |v: &[(f64, f64)]| -> Vec<(f64, f64)> {
                v.iter()
                    .copied()
                    .filter(|p| (p.0 < t_split) == early)
                    .collect()
            };
            let (e, u, l, sm) = (keep(&est), keep(&up), keep(&lo), keep(&smooth));
            let mut lines = vec![
                Line::series("forward estimate − simulated", &e),
                Line::series("+1σ", &u),
                Line::series("−1σ", &l),
                Line::series("smoothed − simulated", &sm),
            ];
            let span_s = (
                e.first().map_or(0.0, |p| p.0),
                e.last().map_or(0.0, |p| p.0),
            );
            let level = |v: f64| vec![(span_s.0, v), (span_s.1, v)];
            let (hi, lo_lim, label) = if i == 0 {
                let v = limits[0];
                (
                    level(v),
                    None,
                    format!("IMU limit: −forward accel. scale {v:+.1} ppm"),
                )
            } else {
                let v = limits[1];
                (
                    level(v),
                    Some(level(-v)),
                    format!("IMU limit: ±accel. non-orthogonality {v:.4}°"),
                )
            };
            lines.push(Line {
                label: &label,
                points: &hi,
                style: Style::Level,
            });
            if let Some(lo_lim) = &lo_lim {
                lines.push(Line {
                    label: "",
                    points: lo_lim,
                    style: Style::Level,
                });
            }
            let name = file.replace(".png", &format!("{part}.png"));
            let span = if early {
                "first 10 min"
            } else {
                "rest of the drive"
            };
            line_chart(
                &dir.join(name).to_string_lossy(),
                &format!("{title}, {span}: {what}"),
                "time [s]",
                ylab,
                &lines,
                false,
            )?;
        }
    }
    Ok(())
}

/// The study's lines under the replica table.
pub fn table(seeds: &[&BeamSeed], rows: &dyn Fn(&str) -> Vec<f64>) -> String {
    let mut s = String::new();
    let mw = |v: &[f64]| median_and_worst(v);
    let ratio = |num: &str, den: &str| -> (f64, f64) {
        let (a, b) = (rows(num), rows(den));
        let r: Vec<f64> = a.iter().zip(&b).map(|(x, y)| x / y).collect();
        mw(&r)
    };
    let (rb_m, rb_w) = ratio("ldv-beam-dropouts", "ldv-beam");
    let (rs_m, rs_w) = ratio("ldv-beam-dropouts-smoothed", "ldv-beam-smoothed");
    let (r2_m, r2_w) = ratio("ldv2d-dropouts", "ldv2d");
    let _ = writeln!(
        s,
        "\nRobustness (forward beam out ~30 % of the time in 1–20 s bursts), max error with dropouts / without, median / worst over the drives: beam-level {rb_m:.2} / {rb_w:.2} forward, {rs_m:.2} / {rs_w:.2} smoothed; paper 2-D {r2_m:.2} / {r2_w:.2}"
    );
    let delays = |f: fn(&BeamSeed) -> Option<f64>| -> (f64, f64, usize) {
        let v: Vec<f64> = seeds.iter().filter_map(|b| f(b)).collect();
        let (m, w) = mw(&v);
        (m, w, seeds.len() - v.len())
    };
    let (bm, bw, bmiss) = delays(|b| b.bias_delay_s);
    let (sm, sw, smiss) = delays(|b| b.stuck_delay_s);
    let (bx, _) = mw(&seeds.iter().map(|b| b.bias_max_m).collect::<Vec<_>>());
    let (sx, _) = mw(&seeds.iter().map(|b| b.stuck_max_m).collect::<Vec<_>>());
    let _ = writeln!(
        s,
        "\nFault detection (beam-level): {:.0} kHz bias step on the forward beam detected and excluded after {bm:.2} s median / {bw:.2} s worst ({bmiss} missed), max error then {bx:.2} m median; stuck backward beam after {sm:.2} / {sw:.2} s ({smiss} missed), max error {sx:.2} m median",
        BIAS_STEP_HZ / 1e3
    );
    let col = |i: usize| -> ((f64, f64), f64) {
        let e: Vec<f64> = seeds.iter().map(|b| b.calibration_error[i].abs()).collect();
        let sd: Vec<f64> = seeds.iter().map(|b| b.calibration_sigma[i]).collect();
        (mw(&e), mw(&sd).0)
    };
    let ((km, kw), ks) = col(0);
    let ((pm, pw), ps) = col(1);
    let ((hm, hw), hs) = col(2);
    let _ = writeln!(
        s,
        "\nOnline calibration at the end of the drive, |estimate − simulated| median / worst (final 1σ median): k {km:.1} / {kw:.1} ppm ({ks:.1}), mounting pitch (effective) {pm:.4} / {pw:.4}° ({ps:.4}), heading {hm:.4} / {hw:.4}° ({hs:.4})"
    );
    s
}
