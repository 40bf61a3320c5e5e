//! `ldvnav replica`: the paper's experiment end to end in simulation.
//!
//! For every noise seed, a whole experiment: calibration run → `calibrate` (eq 28–29) → drive →
//! every mode → errors against truth and GPS; then the table (median and worst over seeds) and
//! Fig 7–10. One vehicle draw (`--vehicle-seed`) is shared by the calibration runs and the
//! drives, as on a real car. Each seed calibrates afresh because the offline calibration's
//! error is one GPS noise draw that every drive of a seed inherits: one calibration run shared
//! by all seeds would make the median over seeds the median of a single draw. The rows use the
//! calibration from GPS positions and velocity (`calibration::Methods::COMBINED`); one more row
//! runs the 2-D filter with the paper's positions-only calibration of the same run, and the
//! table reports both calibrations' errors.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;
use ldvnav_eval::plot::{Line, line_chart};
use ldvnav_eval::{median_and_worst, quantile};
use ldvnav_fusion::calibration::{self, CalibReport};
use ldvnav_fusion::config::{CalibrationFile, SensorFile};
use ldvnav_fusion::{Fusion, Mode, run_streams_until};
use ldvnav_nav::attitude::quat_from_array;
use ldvnav_nav::ldv::Beam;
use ldvnav_samples::align_phase;
use ldvnav_sim::{Scenario, SimOptions, VehicleParams};
use serde::Serialize;

use crate::common::{NavOptions, SensorData, load_sensors, navigate_filtered, simulate};
use crate::evaluate::{self, PosSource, Report, gps_points};
use crate::replica_beam;
use crate::replica_keep::{RowKeep, StatusKeep};
use ldvnav_eval::RefPoint;
use ldvnav_samples::TruthState;
use ldvnav_sim::{SimSample, Simulator};
use rayon::prelude::*;

/// Arguments of `ldvnav replica`.
#[derive(Args)]
pub struct ReplicaArgs {
    /// Number of noise seeds (drives).
    #[arg(long, default_value_t = 5)]
    seeds: u64,
    /// Vehicle seeds (comma-separated): each vehicle draw (biases, scale factors, mounting
    /// angles) gets its own calibration runs and `--seeds` drives; the table's median, 90 %
    /// and worst are over every drive of every vehicle.
    #[arg(
        long,
        alias = "vehicle-seed",
        value_delimiter = ',',
        default_value = "1"
    )]
    vehicle_seeds: Vec<u64>,
    /// Route seeds (comma-separated): instead of the scenario's own route, the drive and the
    /// dropout drive each take the generated route of each seed — of the scenario's `[route]`
    /// kind where it has one, else the generator's replica class (720 s standing, ≈ 30 km of
    /// urban blocks with stops, junction turns and grades) —, same sensors, start and
    /// vehicle; every route gets every vehicle's drives. The calibration runs keep their own
    /// route, as a vehicle is calibrated once.
    #[arg(long, value_delimiter = ',')]
    route_seeds: Vec<u64>,
    /// Drive scenario.
    #[arg(long, default_value = "config/scenarios/paper-2018.toml")]
    scenario: PathBuf,
    /// Calibration-run scenario.
    #[arg(long, default_value = "config/scenarios/paper-2018-calibration.toml")]
    calibration_scenario: PathBuf,
    /// Robustness scenario: the drive with beam dropouts (same seeds as the drives).
    #[arg(long, default_value = "config/scenarios/robustness-dropouts.toml")]
    robustness_scenario: PathBuf,
    /// Sensor spec file (default: the embedded replica sheet).
    #[arg(long)]
    sensors: Option<PathBuf>,
    /// Output directory (table, JSON, calibration file, figures).
    #[arg(long, default_value = "out/replica")]
    out: PathBuf,
    /// Print one JSON object on stdout.
    #[arg(long)]
    json: bool,
    /// Worker threads (0: one per core). The results do not depend on it.
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Alignment windows whose attitude error the table reports [s].
    #[arg(long, value_delimiter = ',', default_value = "60,120,300")]
    alignment_windows_s: Vec<f64>,
    /// Times from which the bias step and the stuck beam are injected [s] (the first moving
    /// LDV epoch after each; a short drive needs earlier ones).
    #[arg(long, value_delimiter = ',', default_values_t = replica_beam::FAULT_FROM_S)]
    fault_from_s: Vec<f64>,
}

/// Table rows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
enum Row {
    PureSins,
    Ldv1d,
    Ldv2d,
    Ldv2dPositionsCal,
    Ldv2dDr,
    Beam,
    BeamSmoothed,
    Ldv2dDropouts,
    BeamDropouts,
    BeamDropoutsSmoothed,
}

impl Row {
    const ALL: [Row; 10] = [
        Row::PureSins,
        Row::Ldv1d,
        Row::Ldv2d,
        Row::Ldv2dPositionsCal,
        Row::Ldv2dDr,
        Row::Beam,
        Row::BeamSmoothed,
        Row::Ldv2dDropouts,
        Row::BeamDropouts,
        Row::BeamDropoutsSmoothed,
    ];
    fn key(self) -> &'static str {
        match self {
            Row::PureSins => "pure-sins",
            Row::Ldv1d => "ldv1d",
            Row::Ldv2d => "ldv2d",
            Row::Ldv2dPositionsCal => "ldv2d-positions-only-calibration",
            Row::Ldv2dDr => "ldv2d-dead-reckoning",
            Row::Beam => "ldv-beam",
            Row::BeamSmoothed => "ldv-beam-smoothed",
            Row::Ldv2dDropouts => "ldv2d-dropouts",
            Row::BeamDropouts => "ldv-beam-dropouts",
            Row::BeamDropoutsSmoothed => "ldv-beam-dropouts-smoothed",
        }
    }
    fn title(self) -> &'static str {
        match self {
            Row::PureSins => "pure SINS",
            Row::Ldv1d => "1-D LDV/SINS",
            Row::Ldv2d => "2-D LDV/SINS",
            Row::Ldv2dPositionsCal => {
                "2-D LDV/SINS, calibration from GPS positions only (the paper's eq 28–29)"
            }
            Row::Ldv2dDr => "2-D LDV dead reckoning",
            Row::Beam => "beam-level, online calibration, no calibration file (beyond the paper)",
            Row::BeamSmoothed => "beam-level, online calibration, smoothed",
            Row::Ldv2dDropouts => "2-D LDV/SINS, forward-beam dropouts",
            Row::BeamDropouts => "beam-level, forward-beam dropouts",
            Row::BeamDropoutsSmoothed => "beam-level, forward-beam dropouts, smoothed",
        }
    }
    fn paper_m(self) -> &'static str {
        match self {
            Row::PureSins => "936",
            Row::Ldv1d => "17.2",
            Row::Ldv2d => "7.1",
            _ => "—",
        }
    }
}

/// The calibration run of drive noise seed `s` uses noise seed `CALIBRATION_NOISE_SEED_BASE + s`:
/// derived from the drive's seed (every seed is a full experiment, reproducible from that seed
/// alone) and disjoint from the drive seeds below 10⁶.
const CALIBRATION_NOISE_SEED_BASE: u64 = 1_000_000;

/// Errors of one calibration against the simulated vehicle.
#[derive(Debug, Clone, Copy, Serialize)]
struct CalErr {
    /// k error (estimate / simulated − 1) [ppm].
    k_ppm: f64,
    /// θ error (estimate − simulated) [°].
    theta_deg: f64,
}

impl CalErr {
    fn of(c: &CalibrationFile, k_true: f64, theta_true: f64) -> Self {
        Self {
            k_ppm: (c.ldv.scale_factor / k_true - 1.0) * 1e6,
            theta_deg: c.ldv.mounting_heading_deg - theta_true,
        }
    }
}

/// One seed's calibration run, against the simulated vehicle.
#[derive(Debug, Clone, Serialize)]
struct SeedCalibration {
    /// Noise seed of the calibration run.
    noise_seed: u64,
    /// What `calibrate` found with the combined method (it reports the positions-only
    /// estimates and the model's 1σ of both too).
    report: CalibReport,
    /// GPS positions and velocity, eq (28–29) with the combined s_gps and track direction: the
    /// calibration the rows use.
    combined: CalErr,
    /// GPS positions only (the paper's eq 28–29): the comparison row.
    positions_only: CalErr,
}

/// Alignment errors at the end of a window.
#[derive(Debug, Clone, Copy, Serialize, Default)]
struct AlignErr {
    window_s: f64,
    pitch_deg: f64,
    roll_deg: f64,
    heading_deg: f64,
}

#[derive(Serialize)]
struct SeedResult {
    /// The generated route's seed (`--route-seeds`), none on the scenario's own route.
    route_seed: Option<u64>,
    vehicle_seed: u64,
    seed: u64,
    rows: BTreeMap<&'static str, Report>,
    alignment: Vec<AlignErr>,
    beam: replica_beam::BeamSeed,
    calibration: SeedCalibration,
}

/// Alignment-only run: attitude error against the truth at the end of a `window_s` window.
fn alignment_error(
    sensors: &SensorFile,
    scn: &Scenario,
    d: &SensorData,
    truth: &[RefPoint],
    window_s: f64,
) -> Result<AlignErr> {
    let mut s2 = sensors.clone();
    s2.align.window_s = window_s;
    let cfg = s2.to_config(Mode::Ldv2d, scn.start.pos, &Default::default());
    let mut f = Fusion::new(cfg)?;
    let mut sol = None;
    run_streams_until(&mut f, &d.imu, &d.ldv, |o| {
        if let Some(a) = o.align.iter().find(|a| a.phase == align_phase::COMPLETE) {
            sol = Some(*a);
            return false;
        }
        true
    });
    let a = sol.context("alignment did not complete")?;
    anyhow::ensure!(!truth.is_empty(), "no truth");
    // The truth epoch at or after the solution's (sample times in seconds order as in ns).
    let t_a = a.t_ns as f64 * 1e-9;
    let i = truth.partition_point(|t| t.t_s < t_a).min(truth.len() - 1);
    let qe = quat_from_array(&a.q_nb);
    let qt = truth[i].q_nb.context("truth without attitude")?;
    let et = ldvnav_nav::attitude::quat_to_euler(&qt);
    let ee = ldvnav_nav::attitude::quat_to_euler(&qe);
    Ok(AlignErr {
        window_s,
        pitch_deg: (ee.pitch_rad - et.pitch_rad).to_degrees(),
        roll_deg: (ee.roll_rad - et.roll_rad).to_degrees(),
        heading_deg: -ldvnav_nav::attitude::wrap_pi(ee.yaw_rad - et.yaw_rad).to_degrees(),
    })
}

/// A drive simulated into memory without its truth states: the truth as evaluation reference
/// points (what every row is evaluated against) and, for the figures, every
/// [`evaluate::ROUTE_PLOT_STEP`]-th state. The 200 Hz truth states themselves are the largest
/// stream and nothing else reads them.
struct Drive {
    data: SensorData,
    truth: Vec<RefPoint>,
    gps: Vec<RefPoint>,
    truth_plot: Vec<TruthState>,
}

fn simulate_drive(scn: &Scenario, opts: SimOptions) -> Result<(Drive, VehicleParams)> {
    let mut sim = Simulator::new(scn, opts).context("building the simulator")?;
    let vehicle = *sim.vehicle();
    let mut data = SensorData::default();
    let mut truth = Vec::new();
    let mut truth_plot = Vec::new();
    for s in sim.by_ref() {
        match s {
            SimSample::Truth(t) => {
                if truth.len() % evaluate::ROUTE_PLOT_STEP == 0 {
                    truth_plot.push(t);
                }
                truth.push(evaluate::truth_point(&t));
            }
            SimSample::Imu(i) => data.imu.push(i),
            SimSample::Ldv(l) => data.ldv.push(l),
            SimSample::Gps(g) => data.gps.push(g),
        }
    }
    let gps = gps_points(&data.gps);
    Ok((
        Drive {
            data,
            truth,
            gps,
            truth_plot,
        },
        vehicle,
    ))
}

/// What the calibration should have found, from the simulated vehicle.
fn true_calibration(v: &VehicleParams) -> (f64, f64) {
    // The 2-D forward velocity scales by 1 + (k_fwd + k_bwd)/2 (eq 4), so k = 1/that.
    let k = 1.0 / (1.0 + 0.5 * (v.ldv_scale_error[0] + v.ldv_scale_error[1]));
    (k, v.ldv_mount_yaw_rad.to_degrees())
}

/// The study's inputs, shared by every seed.
struct Study<'a> {
    a: &'a ReplicaArgs,
    sensors: SensorFile,
    drive: Scenario,
    calib_scn: Scenario,
    robust_scn: Scenario,
    t_start: std::time::Instant,
    /// Calibration runs by (vehicle seed, noise seed): the calibration drive keeps its own
    /// straight route, so every generated route of `--route-seeds` shares them.
    calibrations: std::sync::Mutex<std::collections::HashMap<(u64, u64), SeedCal>>,
}

/// One seed's outcome and the simulated calibration it was measured against.
struct SeedOut {
    result: SeedResult,
    k_true: f64,
    theta_true: f64,
}

/// One seed's calibration run, calibrated both ways (eq 28–29).
#[derive(Clone)]
struct SeedCal {
    cal: CalibrationFile,
    cal_positions: CalibrationFile,
    report: CalibReport,
    noise_seed: u64,
}

fn calibration_run(x: &Study<'_>, vehicle_seed: u64, seed: u64) -> Result<SeedCal> {
    let cached = |x: &Study<'_>| {
        x.calibrations
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get(&(vehicle_seed, seed))
            .cloned()
    };
    if let Some(c) = cached(x) {
        return Ok(c);
    }
    let c = calibration_run_uncached(x, vehicle_seed, seed)?;
    x.calibrations
        .lock()
        .unwrap_or_else(|p| p.into_inner())
        .insert((vehicle_seed, seed), c.clone());
    Ok(c)
}

fn calibration_run_uncached(x: &Study<'_>, vehicle_seed: u64, seed: u64) -> Result<SeedCal> {
    let copts = SimOptions {
        noise_seed: CALIBRATION_NOISE_SEED_BASE + seed,
        vehicle_seed,
        perfect: false,
    };
    let (cd, _) = simulate(&x.calib_scn, copts, &format!("calibration {seed}"))?;
    let run = |m| calibration::calibrate(&x.sensors, &cd.imu, &cd.ldv, &cd.gps, m);
    // The paper's calibration from the same run, for the comparison row.
    let (report, report_positions) = rayon::join(
        || run(calibration::Methods::COMBINED),
        || run(calibration::Methods::POSITIONS_ONLY),
    );
    let (report, report_positions) = (report?, report_positions?);
    Ok(SeedCal {
        cal: calibration::to_file(&report),
        cal_positions: calibration::to_file(&report_positions),
        report,
        noise_seed: copts.noise_seed,
    })
}

/// One navigation run of a seed; the runs are independent of each other and run in parallel.
#[derive(Debug, Clone, Copy)]
enum Job {
    /// A paper mode with the combined calibration (pure SINS also gives dead reckoning).
    Mode(Mode),
    /// The 2-D filter with the positions-only calibration.
    PositionsCal,
    /// The alignment alone, window `i` of `--alignment-windows-s`.
    Align(usize),
    /// A run of the beam study.
    Beam(replica_beam::BeamJob),
}

enum JobOut {
    Mode(
        Mode,
        Report,
        Option<Report>,
        Option<Vec<ldvnav_samples::NavSolution>>,
    ),
    PositionsCal(Report),
    Align(AlignErr),
    Beam(replica_beam::BeamOut),
}

/// The drives of one route and one vehicle.
struct Case {
    /// The generated route's seed, none on the scenario's own route.
    route_seed: Option<u64>,
    vehicle_seed: u64,
    drive: Scenario,
    robust: Scenario,
}

/// One seed of one case: its calibration run, the drive and the dropout drive, every row's
/// run.
fn run_seed(x: &Study<'_>, case: &Case, seed: u64) -> Result<SeedOut> {
    let vehicle_seed = case.vehicle_seed;
    let a = x.a;
    let opts = SimOptions {
        noise_seed: seed,
        vehicle_seed,
        perfect: false,
    };
    // 1. This seed's calibration run (the drive's vehicle, its own noise) and eq (28–29),
    //    alongside the drive and the dropout drive with the same seeds.
    let (sc, (d, dd)) = rayon::join(
        || calibration_run(x, vehicle_seed, seed),
        || {
            rayon::join(
                || simulate_drive(&case.drive, opts),
                || simulate_drive(&case.robust, opts),
            )
        },
    );
    let SeedCal {
        cal,
        cal_positions,
        report,
        noise_seed,
    } = sc?;
    let ((drive, vehicle), (dropouts, _)) = (d?, dd?);
    let Drive {
        data: d,
        truth: tr,
        gps: gp,
        truth_plot,
    } = drive;
    let Drive {
        data: dd,
        truth: tr_d,
        gps: gp_d,
        ..
    } = dropouts;
    // One vehicle: the files keep their short names; several: each carries its vehicle.
    let mut tag = String::new();
    if let Some(r) = case.route_seed {
        tag.push_str(&format!("route{r}-"));
    }
    if a.vehicle_seeds.len() > 1 {
        tag.push_str(&format!("vehicle{vehicle_seed}-"));
    }
    std::fs::write(
        a.out.join(format!("calibration-{tag}seed{seed}.toml")),
        cal.to_toml(),
    )?;
    std::fs::write(
        a.out
            .join(format!("calibration-positions-only-{tag}seed{seed}.toml")),
        cal_positions.to_toml(),
    )?;
    let (k_true, theta_true) = true_calibration(&vehicle);
    let calibration = SeedCalibration {
        noise_seed,
        combined: CalErr::of(&cal, k_true, theta_true),
        positions_only: CalErr::of(&cal_positions, k_true, theta_true),
        report,
    };

    // 2. Every row's run on the drives with this seed's calibration.
    // The figures' titles name the drive and its seeds.
    let what = format!(
        "{} (noise seed {seed}, vehicle seed {vehicle_seed})",
        case.drive.name
    );
    // The figures are the first case's first drive.
    let first = seed == 1
        && Some(&vehicle_seed) == a.vehicle_seeds.first()
        && case.route_seed == a.route_seeds.first().copied();
    let inputs = replica_beam::SeedInputs {
        sensors: &x.sensors,
        drive: &case.drive,
        cal: &cal,
        data: &d,
        dropouts: &dd,
        refs: [(&tr, &gp), (&tr_d, &gp_d)],
        vehicle: &vehicle,
        fault_from_s: [a.fault_from_s[0], a.fault_from_s[1]],
    };
    // The longest runs first, so that the short ones fill the cores at the end.
    let mut jobs: Vec<Job> = replica_beam::BeamJob::ALL.map(Job::Beam).to_vec();
    jobs.extend(Mode::ALL.map(Job::Mode));
    jobs.push(Job::PositionsCal);
    jobs.extend((0..a.alignment_windows_s.len()).map(Job::Align));
    let outs: Vec<Result<JobOut>> = jobs
        .par_iter()
        .map(|&job| -> Result<JobOut> {
            Ok(match job {
                Job::Mode(mode) => {
                    let cfg = x.sensors.to_config(mode, case.drive.start.pos, &cal);
                    // The first seed's 2-D run is drawn whole (Fig 7).
                    let plot = first && mode == Mode::Ldv2d;
                    let mut keep = RowKeep::new(&tr, &gp, StatusKeep::Nothing);
                    if plot {
                        keep = keep.plot_every(evaluate::ROUTE_PLOT_STEP);
                    }
                    let out =
                        navigate_filtered(cfg, &d.imu, &d.ldv, NavOptions::default(), &mut keep)?;
                    let whole = out.whole_drive();
                    // The route figure's track: every ROUTE_PLOT_STEP-th epoch of the whole
                    // drive, the alignment track's first.
                    let nav = plot.then(|| {
                        let first_nav = out.nav.get(..1).unwrap_or_default();
                        let track = ldvnav_fusion::whole_drive(&out.align, first_nav);
                        let mut v: Vec<_> = track[..track.len() - first_nav.len()]
                            .iter()
                            .step_by(evaluate::ROUTE_PLOT_STEP)
                            .copied()
                            .collect();
                        v.extend(keep.take_plot());
                        v
                    });
                    let rep = evaluate::evaluate(&tr, &gp, &whole, PosSource::Filter)?;
                    // Dead reckoning: the unaided SINS attitude with the 2-D LDV velocity.
                    let dr = if mode == Mode::PureSins {
                        Some(evaluate::evaluate(
                            &tr,
                            &gp,
                            &whole,
                            PosSource::DeadReckoning,
                        )?)
                    } else {
                        None
                    };
                    JobOut::Mode(mode, rep, dr, nav)
                }
                Job::PositionsCal => {
                    // The paper's 2-D filter with the paper's calibration (GPS positions
                    // only), for the effect of the calibration alone.
                    let cfg =
                        x.sensors
                            .to_config(Mode::Ldv2d, case.drive.start.pos, &cal_positions);
                    let mut keep = RowKeep::new(&tr, &gp, StatusKeep::Nothing);
                    let out =
                        navigate_filtered(cfg, &d.imu, &d.ldv, NavOptions::default(), &mut keep)?;
                    JobOut::PositionsCal(evaluate::evaluate(
                        &tr,
                        &gp,
                        &out.whole_drive(),
                        PosSource::Filter,
                    )?)
                }
                Job::Align(i) => JobOut::Align(alignment_error(
                    &x.sensors,
                    &case.drive,
                    &d,
                    &tr,
                    a.alignment_windows_s[i],
                )?),
                Job::Beam(b) => JobOut::Beam(replica_beam::run_job(
                    &inputs,
                    b,
                    first.then_some((a.out.as_path(), what.as_str())),
                )?),
            })
        })
        .collect();
    let mut rows = BTreeMap::new();
    let mut series = Vec::new();
    let mut nav_2d = Vec::new();
    let mut alignment = vec![AlignErr::default(); a.alignment_windows_s.len()];
    let mut beam_outs = Vec::new();
    for (job, out) in jobs.iter().zip(outs) {
        match out? {
            JobOut::Mode(mode, rep, dr, nav) => {
                let row = match mode {
                    Mode::PureSins => Row::PureSins,
                    Mode::Ldv1d => Row::Ldv1d,
                    Mode::Ldv2d | Mode::LdvBeam | Mode::GnssIns | Mode::LdvGnss => Row::Ldv2d,
                };
                if let Some(dr) = dr {
                    if first {
                        series.push((Row::Ldv2dDr, dr.series.clone()));
                    }
                    rows.insert(Row::Ldv2dDr.key(), dr);
                }
                if first {
                    series.push((row, rep.series.clone()));
                }
                if let Some(nav) = nav {
                    nav_2d = nav;
                }
                rows.insert(row.key(), rep);
            }
            JobOut::PositionsCal(rep) => {
                rows.insert(Row::Ldv2dPositionsCal.key(), rep);
            }
            JobOut::Align(e) => {
                if let Job::Align(i) = job {
                    alignment[*i] = e;
                }
            }
            JobOut::Beam(b) => beam_outs.push(b),
        }
    }
    if first {
        figures(&a.out, &what, &d, &truth_plot, &x.sensors, &nav_2d, &series)?;
    }
    drop(nav_2d);
    drop(dd);
    let (beam_rows, beam) = replica_beam::assemble(beam_outs)?;
    rows.extend(beam_rows);
    let (c, p) = (calibration.combined, calibration.positions_only);
    eprintln!(
        "seed {seed}: calibration k error {:+.0} ppm, θ error {:+.4}° (positions only: {:+.0} ppm, {:+.4}°)",
        c.k_ppm, c.theta_deg, p.k_ppm, p.theta_deg
    );
    eprintln!(
        "seed {seed}: 2-D max {:.2} m, 1-D max {:.2} m, pure SINS max {:.0} m ({:.0} s elapsed)",
        rows["ldv2d"].truth.max_horizontal_error_m,
        rows["ldv1d"].truth.max_horizontal_error_m,
        rows["pure-sins"].truth.max_horizontal_error_m,
        x.t_start.elapsed().as_secs_f64()
    );
    eprintln!(
        "seed {seed}: beam-level max {:.2} m forward, {:.2} m smoothed ({:.0} s elapsed)",
        rows["ldv-beam"].truth.max_horizontal_error_m,
        rows["ldv-beam-smoothed"].truth.max_horizontal_error_m,
        x.t_start.elapsed().as_secs_f64()
    );
    Ok(SeedOut {
        result: SeedResult {
            route_seed: case.route_seed,
            vehicle_seed,
            seed,
            rows,
            alignment,
            beam,
            calibration,
        },
        k_true,
        theta_true,
    })
}

/// `ldvnav replica`.
pub fn main(a: ReplicaArgs) -> Result<()> {
    let t_start = std::time::Instant::now();
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    anyhow::ensure!(
        a.fault_from_s.len() == 2,
        "--fault-from-s needs two times (bias step, stuck beam)"
    );
    anyhow::ensure!(
        !a.alignment_windows_s.is_empty(),
        "--alignment-windows-s needs at least one window"
    );
    let x = Study {
        a: &a,
        sensors: load_sensors(a.sensors.as_deref())?,
        drive: Scenario::load(&a.scenario)
            .with_context(|| format!("scenario {}", a.scenario.display()))?,
        calib_scn: Scenario::load(&a.calibration_scenario)
            .with_context(|| format!("scenario {}", a.calibration_scenario.display()))?,
        robust_scn: Scenario::load(&a.robustness_scenario)
            .with_context(|| format!("scenario {}", a.robustness_scenario.display()))?,
        t_start,
        calibrations: Default::default(),
    };
    // Seeds one after the other, each seed's runs in parallel: one seed's drives are in
    // memory at a time, and every run is computed alone from its inputs, so the results do
    // not depend on the number of threads.
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(a.threads)
        .build()
        .context("building the thread pool")?;
    anyhow::ensure!(
        !a.vehicle_seeds.is_empty(),
        "--vehicle-seeds needs at least one seed"
    );
    let routes: Vec<Option<u64>> = if a.route_seeds.is_empty() {
        vec![None]
    } else {
        a.route_seeds.iter().copied().map(Some).collect()
    };
    let mut results = Vec::new();
    // (vehicle seed, simulated k, simulated θ [°]) of each vehicle.
    let mut truths = Vec::new();
    for &route_seed in &routes {
        let on_route = |scn: &Scenario| -> Result<Scenario> {
            Ok(match route_seed {
                None => scn.clone(),
                Some(r) => scn
                    .with_generated_route(
                        r,
                        &scn.route.map(|g| g.params).unwrap_or_default(),
                        scn.start,
                    )
                    .with_context(|| format!("route seed {r} for {}", scn.name))?,
            })
        };
        for &v in &a.vehicle_seeds {
            let case = Case {
                route_seed,
                vehicle_seed: v,
                drive: on_route(&x.drive)?,
                robust: on_route(&x.robust_scn)?,
            };
            for seed in 1..=a.seeds {
                let o = pool.install(|| run_seed(&x, &case, seed))?;
                if seed == 1 && !truths.iter().any(|t: &(u64, f64, f64)| t.0 == v) {
                    truths.push((v, o.k_true, o.theta_true));
                }
                results.push(o.result);
            }
        }
    }

    // 3. Table.
    let table = table(
        &results,
        &truths,
        &a.route_seeds,
        a.seeds,
        &a.alignment_windows_s,
    );
    std::fs::write(a.out.join("table.md"), &table)?;
    let json = json_summary(&results, &truths);
    std::fs::write(
        a.out.join("replica.json"),
        serde_json::to_string_pretty(&json)?,
    )?;
    if a.json {
        println!("{}", serde_json::to_string(&json)?);
    } else {
        println!("{table}");
    }
    eprintln!(
        "replica done in {:.0} s; outputs in {}",
        t_start.elapsed().as_secs_f64(),
        a.out.display()
    );
    Ok(())
}

fn values<F: Fn(&Report) -> f64>(results: &[SeedResult], row: Row, f: F) -> Vec<f64> {
    results.iter().map(|r| f(&r.rows[row.key()])).collect()
}

fn stat<F: Fn(&Report) -> f64>(results: &[SeedResult], row: Row, f: F) -> (f64, f64) {
    median_and_worst(&values(results, row, f))
}

/// "vehicle seed 1" or "vehicle seeds 1, 2, 3".
fn vehicles_text(truths: &[(u64, f64, f64)]) -> String {
    let v: Vec<String> = truths.iter().map(|t| t.0.to_string()).collect();
    match v.len() {
        1 => format!("vehicle seed {}", v[0]),
        _ => format!("vehicle seeds {}", v.join(", ")),
    }
}

fn table(
    results: &[SeedResult],
    truths: &[(u64, f64, f64)],
    routes: &[u64],
    seeds: u64,
    windows_s: &[f64],
) -> String {
    let mut s = String::new();
    let (dist, _) = median_and_worst(&values(results, Row::Ldv2d, |r| r.truth.distance_m));
    let routes = match routes {
        [] => String::new(),
        r => {
            let v: Vec<String> = r.iter().map(u64::to_string).collect();
            format!(", generated routes {}", v.join(", "))
        }
    };
    let _ = writeln!(
        s,
        "Replica: {seeds} noise seeds, {}{routes}, {} drives, evaluated distance {:.2} km (median)\n",
        vehicles_text(truths),
        results.len(),
        dist / 1000.0
    );
    let _ = writeln!(
        s,
        "| row | paper [m] | max error median [m] | max error 90 % [m] | max error worst [m] | % DT median | final median [m] | vs GPS max median [m] |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|");
    for row in Row::ALL {
        let max = values(results, row, |r| r.truth.max_horizontal_error_m);
        let (mm, mw) = median_and_worst(&max);
        let m90 = quantile(&max, 0.9);
        let (pm, _) = stat(results, row, |r| r.truth.max_error_pct_dt);
        let (fm, _) = stat(results, row, |r| r.truth.final_horizontal_error_m);
        let (gm, _) = stat(results, row, |r| r.vs_gps.max_horizontal_error_m);
        let _ = writeln!(
            s,
            "| {} | {} | {mm:.2} | {m90:.2} | {mw:.2} | {pm:.4} | {fm:.2} | {gm:.2} |",
            row.title(),
            row.paper_m()
        );
    }
    let _ = writeln!(
        s,
        "\nAlignment (2-D LDV, refined inertial-frame alignment), attitude error at the window end, median / 90 % / worst |error| over the drives [°]:\n"
    );
    let _ = writeln!(s, "| window [s] | pitch | roll | heading |");
    let _ = writeln!(s, "|---|---|---|---|");
    for (i, w) in windows_s.iter().enumerate() {
        let col = |f: fn(&AlignErr) -> f64| {
            let v: Vec<f64> = results
                .iter()
                .filter_map(|r| r.alignment.get(i))
                .map(|a| f(a).abs())
                .collect();
            let (m, w) = median_and_worst(&v);
            format!("{m:.4} / {:.4} / {w:.4}", quantile(&v, 0.9))
        };
        let _ = writeln!(
            s,
            "| {w:.0} | {} | {} | {} |",
            col(|a| a.pitch_deg),
            col(|a| a.roll_deg),
            col(|a| a.heading_deg)
        );
    }
    let beams: Vec<&replica_beam::BeamSeed> = results.iter().map(|r| &r.beam).collect();
    let row_max = |key: &str| -> Vec<f64> {
        results
            .iter()
            .map(|r| r.rows[key].truth.max_horizontal_error_m)
            .collect()
    };
    s.push_str(&replica_beam::table(&beams, &row_max));
    s.push_str(&calibration_lines(results, truths));
    s
}

/// The per-seed calibration errors of both methods: |error| median / worst over seeds, and each
/// seed's signed error (one calibration run per seed, so these are as many independent draws
/// as drives), with the 1σ the GPS error model gives.
fn calibration_lines(results: &[SeedResult], truths: &[(u64, f64, f64)]) -> String {
    let cals: Vec<&SeedCalibration> = results.iter().map(|r| &r.calibration).collect();
    let line = |what: &str, pick: fn(&SeedCalibration) -> CalErr, sigmas: String| -> String {
        let e: Vec<CalErr> = cals.iter().map(|c| pick(c)).collect();
        let (km, kw) = median_and_worst(&e.iter().map(|x| x.k_ppm.abs()).collect::<Vec<_>>());
        let (tm, tw) = median_and_worst(&e.iter().map(|x| x.theta_deg.abs()).collect::<Vec<_>>());
        let ks: Vec<String> = e.iter().map(|x| format!("{:+.0}", x.k_ppm)).collect();
        let ts: Vec<String> = e.iter().map(|x| format!("{:+.4}", x.theta_deg)).collect();
        format!(
            "| {what} | {km:.0} / {kw:.0} | {} | {tm:.4} / {tw:.4} | {} | {sigmas} |\n",
            ks.join(", "),
            ts.join(", ")
        )
    };
    let first = cals.first().map(|c| &c.report);
    let fmt = |x: Option<f64>, p: usize| x.map_or("—".to_string(), |v| format!("{v:.p$}"));
    let pos_sigma = format!(
        "{} ppm, {}°",
        fmt(
            first.and_then(|r| r
                .s_gps_position_sigma_m
                .map(|s| s / r.s_gps_position_m * 1e6)),
            0
        ),
        fmt(first.and_then(|r| r.mounting_heading_line_fit_sigma_deg), 4)
    );
    let comb_sigma = format!(
        "{} ppm, {}°",
        fmt(first.and_then(|r| r.scale_factor_sigma_ppm), 0),
        fmt(first.and_then(|r| r.mounting_heading_sigma_deg), 4)
    );
    let simulated: Vec<String> = truths
        .iter()
        .map(|(v, k, t)| {
            let who = if truths.len() > 1 {
                format!("vehicle {v}: ")
            } else {
                String::new()
            };
            format!("{who}k = {k:.6}, θ = {t:.4}°")
        })
        .collect();
    let mut s = format!(
        "\nCalibration (eq 28–29), one calibration run per drive (noise seed {CALIBRATION_NOISE_SEED_BASE} + drive seed, the drive's vehicle), simulated {}; |error| median / worst over the drives, and per drive:\n\n",
        simulated.join("; ")
    );
    s.push_str("| GPS measurement | k [ppm] | k per drive [ppm] | θ [°] | θ per drive [°] | model 1σ (GPS part) |\n");
    s.push_str("|---|---|---|---|---|---|\n");
    s.push_str(&line(
        "positions only (the paper's)",
        |c| c.positions_only,
        pos_sigma,
    ));
    s.push_str(&line(
        "positions + velocity, inverse-variance (the other rows' calibration)",
        |c| c.combined,
        comb_sigma,
    ));
    s
}

fn json_summary(results: &[SeedResult], truths: &[(u64, f64, f64)]) -> serde_json::Value {
    let mut modes = serde_json::Map::new();
    for row in Row::ALL {
        let mut median = serde_json::Map::new();
        let mut p90 = serde_json::Map::new();
        let mut worst = serde_json::Map::new();
        type Getter = fn(&Report) -> f64;
        let fields: [(&str, Getter); 4] = [
            ("max_horizontal_error_m", |r| r.truth.max_horizontal_error_m),
            ("final_horizontal_error_m", |r| {
                r.truth.final_horizontal_error_m
            }),
            ("distance_m", |r| r.truth.distance_m),
            ("max_error_pct_dt", |r| r.truth.max_error_pct_dt),
        ];
        for (name, f) in fields {
            let v = values(results, row, f);
            let (m, w) = median_and_worst(&v);
            median.insert(name.into(), m.into());
            p90.insert(name.into(), quantile(&v, 0.9).into());
            worst.insert(name.into(), w.into());
        }
        let (gm, gw) = stat(results, row, |r| r.vs_gps.max_horizontal_error_m);
        median.insert("vs_gps_max_horizontal_error_m".into(), gm.into());
        worst.insert("vs_gps_max_horizontal_error_m".into(), gw.into());
        modes.insert(
            row.key().into(),
            serde_json::json!({"median": median, "p90": p90, "worst": worst}),
        );
    }
    serde_json::json!({
        "modes": modes,
        "vehicles": truths
            .iter()
            .map(|(v, k, t)| serde_json::json!({
                "vehicle_seed": v,
                "true_scale_factor": k,
                "true_mounting_heading_deg": t,
            }))
            .collect::<Vec<_>>(),
        "seeds": results,
    })
}

/// Fig 7–10 from the first seed; `what` names the drive and its seeds for the titles.
fn figures(
    dir: &Path,
    what: &str,
    d: &SensorData,
    truth_plot: &[TruthState],
    sensors: &SensorFile,
    nav_2d: &[ldvnav_samples::NavSolution],
    series: &[(Row, ldvnav_eval::ErrorSeries)],
) -> Result<()> {
    // Both already decimated by ROUTE_PLOT_STEP.
    evaluate::route_plot_every(
        &dir.join("fig7_route.png"),
        &format!("{what} (Fig 7)"),
        truth_plot,
        &d.gps,
        &[("2-D LDV/SINS", nav_2d)],
        1,
    )?;
    let g = sensors.ldv_geometry();
    let fwd: Vec<(f64, f64)> = d
        .ldv
        .iter()
        .step_by(100)
        .map(|s| {
            (
                s.t_ns as f64 * 1e-9,
                g.solve_2d(s.doppler_fwd_hz, s.doppler_bwd_hz).0 * 3.6,
            )
        })
        .collect();
    line_chart(
        &dir.join("fig8_ldv_velocity.png").to_string_lossy(),
        &format!("2-D LDV forward velocity, {what} (Fig 8)"),
        "time [s]",
        "speed [km/h]",
        &[Line::series("2-D LDV", &fwd)],
        false,
    )?;
    // Fig 9: each beam's own 1-D velocity (eq 6 form) over 10 s of cruising.
    // The first stretch of steady driving (> 5 m/s for 10 s) after mid-drive.
    let moving =
        |x: &ldvnav_samples::LdvDoppler| g.solve_2d(x.doppler_fwd_hz, x.doppler_bwd_hz).0 > 5.0;
    let t_mid = d.ldv[d.ldv.len() / 2..]
        .windows(1000)
        .find(|w| w.iter().all(moving))
        .map(|w| w[0].t_ns)
        .unwrap_or(0);
    let win: Vec<_> = d
        .ldv
        .iter()
        .filter(|s| s.t_ns >= t_mid && s.t_ns < t_mid + 10_000_000_000)
        .collect();
    let beam = |b: Beam| -> Vec<(f64, f64)> {
        win.iter()
            .map(|s| {
                let f = if b == Beam::Forward {
                    s.doppler_fwd_hz
                } else {
                    s.doppler_bwd_hz
                };
                (s.t_ns as f64 * 1e-9, g.solve_1d(f))
            })
            .collect()
    };
    let (b1, b2) = (beam(Beam::Forward), beam(Beam::Backward));
    line_chart(
        &dir.join("fig9_beams.png").to_string_lossy(),
        &format!("Forward and backward beam velocities, {what} (Fig 9)"),
        "time [s]",
        "velocity [m/s]",
        &[
            Line::series("forward beam", &b1),
            Line::series("backward beam", &b2),
        ],
        false,
    )?;
    for (row, s) in series {
        evaluate::error_plot(
            &dir.join(format!("fig10_error_{}.png", row.key())),
            &format!("{what} (Fig 10)"),
            &[(row.title(), s)],
        )?;
    }
    let lines: Vec<(&str, &ldvnav_eval::ErrorSeries)> = series
        .iter()
        .filter(|(r, _)| *r != Row::PureSins)
        .map(|(r, s)| (r.title(), s))
        .collect();
    evaluate::error_plot(
        &dir.join("fig10_error_aided.png"),
        &format!("{what} (Fig 10)"),
        &lines,
    )?;
    Ok(())
}
