//! `ldvnav study gnss`: modes gnss-ins and ldv-gnss over many generated drives of the issue
//! 20 peer's class (KF-GINS on a 15 min, 11.4 km drive, navigation-grade IMU, 2.5 m / 5 m white
//! GNSS at 1 Hz, with and without 60 s outages every 180 s), as medians and worst cases over
//! routes and noise seeds rather than one drive.
//!
//! Each case simulates the scenario's `[route]` generator with its own route seed, noise seed
//! and vehicle seed once, with every fix; the outage variant drops the fixes inside the
//! scenario's `[gps]` outages (the receiver's errors run on through an outage, so this is the
//! drive the simulator gives with the outages on). Both modes align themselves from GNSS (no
//! true initial state): gnss-ins always, ldv-gnss with `align.solver = "gnss-track"`.
//!
//! Metrics, as the peer's: the horizontal error of every solution on a truth node (10 Hz) from
//! the first solution (the end of the alignment) to the end of the drive, its RMS and maximum;
//! with outages, each outage's maximum horizontal error over the solutions inside it, and the
//! RMS and worst of those maxima over the outages.

use anyhow::{Context, Result};
use clap::Args;
use ldvnav_fusion::config::{AlignSolverName, CalibrationFile, SensorFile};
use ldvnav_fusion::gnss::GnssNavigator;
use ldvnav_fusion::{Fusion, Mode, Outputs, SampleSink, run_streams_gps_until};
use ldvnav_nav::attitude::{quat_from_array, quat_to_euler, wrap_pi};
use ldvnav_nav::earth::{Geodetic, geodetic_to_enu};
use ldvnav_nav::state::NavState;
use ldvnav_samples::{GpsFix, ImuIncrement, LdvDoppler, NavSolution, TruthState};
use ldvnav_sim::scenario::GpsSpec;
use ldvnav_sim::{Scenario, SimOptions, SimSample, Simulator, VehicleParams};
use nalgebra::{Matrix3, Vector2, Vector3};
use rayon::prelude::*;
use serde::Serialize;

use crate::common::load_sensors;

/// Arguments of `ldvnav study gnss`.
#[derive(Args)]
pub struct GnssStudyArgs {
    /// Scenario with a `[route]` generator and the `[gps]` outages of the outage variant.
    #[arg(long, default_value = "config/scenarios/peer-gnss-outages.toml")]
    scenario: std::path::PathBuf,
    /// Sensor sheet the filters are tuned from (default: the embedded replica sheet).
    #[arg(long)]
    sensors: Option<std::path::PathBuf>,
    /// Cases: route seeds first..first+N (noise seed 1000 + route, vehicle seed route).
    #[arg(long, default_value_t = 10)]
    routes: u64,
    /// First route seed.
    #[arg(long, default_value_t = 1)]
    first_route: u64,
    /// Modes to run.
    #[arg(long, value_delimiter = ',', default_value = "gnss-ins,ldv-gnss")]
    modes: Vec<String>,
    /// Print every case.
    #[arg(long)]
    verbose: bool,
    /// Print the JSON summary on stdout.
    #[arg(long)]
    json: bool,
    /// Print the error budget at each outage start (filter against truth, with its σ, and each
    /// error's predicted share of the outage's drift).
    #[arg(long)]
    budget: bool,
    /// Also run gnss-ins started from the true state at the self-aligned run's first solution
    /// (as the peer, KF-GINS, starts from its configured initial state), as mode
    /// "gnss-ins-true-start".
    #[arg(long)]
    true_start: bool,
}

/// The true start's 1σ, KF-GINS's example configuration's initial σ: attitude 0.003° level,
/// 0.023° heading; velocity 5 mm/s; position 1 cm.
const TRUE_START_ATT_SIGMA_DEG: [f64; 3] = [0.003, 0.003, 0.023];
const TRUE_START_VEL_SIGMA_M_PER_S: f64 = 0.005;
const TRUE_START_POS_SIGMA_M: f64 = 0.01;

struct Drive {
    imu: Vec<ImuIncrement>,
    ldv: Vec<LdvDoppler>,
    gps: Vec<GpsFix>,
    truth: Vec<TruthState>,
    distance_m: f64,
    duration_s: f64,
    vehicle: VehicleParams,
}

/// One mode on one drive variant.
#[derive(Debug, Clone, Serialize)]
pub struct GnssCase {
    /// Route seed.
    pub route: u64,
    /// Mode name.
    pub mode: String,
    /// With the scenario's outages.
    pub outages: bool,
    /// Route length [m] and duration [s].
    pub distance_m: f64,
    /// See `distance_m`.
    pub duration_s: f64,
    /// First solution [s].
    pub aligned_s: f64,
    /// Heading error at the first solution and its largest [deg].
    pub heading_at_align_deg: f64,
    /// See `heading_at_align_deg`.
    pub heading_max_deg: f64,
    /// Horizontal error RMS and max from the first solution on [m].
    pub rms_m: f64,
    /// See `rms_m`.
    pub max_m: f64,
    /// When the largest horizontal error and the largest heading error were reached [s]: the
    /// self-aligned start's convergence shows as maxima shortly after `aligned_s`.
    pub max_at_s: f64,
    /// See `max_at_s`.
    pub heading_max_at_s: f64,
    /// Each outage's (start s, max horizontal error m).
    pub outage_max_m: Vec<(f64, f64)>,
    /// Each outage's error budget at its start.
    pub budget: Vec<OutageBudget>,
}

/// The filter's errors against the truth at an outage's start (the solution at its first
/// missing fix) and what each would do over the outage's `span_s` in closed form (short against
/// the Schuler period, so no feedback): δr, δv T, the horizontal acceleration error of tilt and
/// accelerometer error (g φ and C e_b, which cancel where the level absorbed the bias) T²/2, and
/// the heading error turning the velocity change, ψ × ∫(v − v₀) dt. Horizontal magnitudes [m],
/// velocities [m/s], angles [rad], accelerations [m/s²]; `*_sigma` the filter's own 1σ.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct OutageBudget {
    /// Outage start [s] and the time to the next fix [s].
    pub start_s: f64,
    /// See `start_s`.
    pub span_s: f64,
    /// Horizontal position error and the filter's horizontal σ (√(σ_E² + σ_N²)).
    pub pos_m: f64,
    /// See `pos_m`.
    pub pos_sigma_m: f64,
    /// Horizontal velocity error and σ.
    pub vel_m_per_s: f64,
    /// See `vel_m_per_s`.
    pub vel_sigma_m_per_s: f64,
    /// Tilt error |φ_E, φ_N| and σ.
    pub tilt_rad: f64,
    /// See `tilt_rad`.
    pub tilt_sigma_rad: f64,
    /// Heading error φ_U and σ.
    pub heading_rad: f64,
    /// See `heading_rad`.
    pub heading_sigma_rad: f64,
    /// Horizontal accelerometer error in n, C ((M − I) f + b − b̂) with f the reaction to gravity.
    pub accel_err_m_per_s2: f64,
    /// Predicted drift terms [m]: δv T, g |φ_h| T²/2, |C e_b|_h T²/2, the two together
    /// |C e_b − φ × f^n|_h T²/2, and ψ |∫(v − v₀) dt|.
    pub drift_vel_m: f64,
    /// See `drift_vel_m`.
    pub drift_tilt_m: f64,
    /// See `drift_vel_m`.
    pub drift_bias_m: f64,
    /// See `drift_vel_m`.
    pub drift_tilt_bias_m: f64,
    /// See `drift_vel_m`.
    pub drift_heading_m: f64,
    /// The vector sum of δr and all terms at the outage's end, and the error there [m].
    pub predicted_end_m: f64,
    /// See `predicted_end_m`.
    pub actual_end_m: f64,
    /// The filter's horizontal σ at the outage's end and the outage's largest error [m].
    pub end_sigma_m: f64,
    /// See `end_sigma_m`.
    pub actual_max_m: f64,
}

fn simulate(sc: &Scenario, opts: SimOptions) -> Result<Drive> {
    let mut sc = sc.clone();
    sc.gps.outage_period_s = 0.0;
    sc.gps.long_outage_duration_s = 0.0;
    let mut d = Drive {
        imu: Vec::new(),
        ldv: Vec::new(),
        gps: Vec::new(),
        truth: Vec::new(),
        distance_m: 0.0,
        duration_s: sc.duration_s(),
        vehicle: VehicleParams::default(),
    };
    let sim = Simulator::new(&sc, opts)?;
    d.vehicle = *sim.vehicle();
    for s in sim {
        match s {
            SimSample::Truth(t) => d.truth.push(t),
            SimSample::Imu(x) => d.imu.push(x),
            SimSample::Ldv(x) => d.ldv.push(x),
            SimSample::Gps(x) => d.gps.push(x),
        }
    }
    d.distance_m = d.truth.last().map_or(0.0, |t| t.distance_m);
    Ok(d)
}

fn geo(lat_rad: f64, lon_rad: f64, height_m: f64) -> Geodetic {
    Geodetic {
        lat_rad,
        lon_rad,
        height_m,
    }
}

/// (t, horizontal error [m], heading error [deg]) of every solution on a truth node.
fn horizontal_errors(d: &Drive, nav: &[NavSolution]) -> Vec<(f64, f64, f64)> {
    let mut j = 0;
    nav.iter()
        .filter_map(|n| {
            while j < d.truth.len() && d.truth[j].t_ns < n.t_ns {
                j += 1;
            }
            let t = d.truth.get(j).filter(|t| t.t_ns == n.t_ns)?;
            let e = geodetic_to_enu(
                &geo(n.lat_rad, n.lon_rad, n.height_m),
                &geo(t.lat_rad, t.lon_rad, t.height_m),
            );
            let yaw = |q: &[f64; 4]| quat_to_euler(&quat_from_array(q)).yaw_rad;
            let dh = wrap_pi(yaw(&n.q_nb) - yaw(&t.q_nb)).to_degrees();
            Some((n.t_ns as f64 * 1e-9, e.x.hypot(e.y), dh))
        })
        .collect()
}

/// The outages of `gps` as (start, end) [s]: the spans without fixes that the spec's outage
/// schedule makes.
fn outage_spans(spec: &GpsSpec, end_s: f64) -> Vec<(f64, f64)> {
    let mut v = Vec::new();
    if spec.outage_period_s > 0.0 {
        let mut a = spec.outage_offset_s;
        while a < end_s {
            v.push((a, (a + spec.outage_duration_s).min(end_s)));
            a += spec.outage_period_s;
        }
    }
    if spec.long_outage_duration_s > 0.0 && spec.long_outage_start_s < end_s {
        v.push((
            spec.long_outage_start_s,
            (spec.long_outage_start_s + spec.long_outage_duration_s).min(end_s),
        ));
    }
    v
}

fn truth_at(d: &Drive, t_ns: u64) -> Option<&TruthState> {
    let i = d.truth.partition_point(|t| t.t_ns < t_ns);
    d.truth.get(i).filter(|t| t.t_ns == t_ns)
}

/// The error budget of the outage (a, b) (see [`OutageBudget`]), from the last solution on a
/// truth node at or before a.
fn outage_budget(d: &Drive, nav: &[NavSolution], a: f64, b: f64) -> Option<OutageBudget> {
    let on_node = |n: &&NavSolution| truth_at(d, n.t_ns).is_some();
    let n0 = nav
        .iter()
        .filter(|n| n.t_ns as f64 * 1e-9 <= a + 1e-6)
        .rfind(on_node)?;
    let n1 = nav
        .iter()
        .filter(|n| n.t_ns as f64 * 1e-9 < b)
        .rfind(on_node)?;
    let (t0, t1) = (truth_at(d, n0.t_ns)?, truth_at(d, n1.t_ns)?);
    let span_s = b - n0.t_ns as f64 * 1e-9;
    let tt = |t: &TruthState| geo(t.lat_rad, t.lon_rad, t.height_m);
    let dr = geodetic_to_enu(&geo(n0.lat_rad, n0.lon_rad, n0.height_m), &tt(t0)).xy();
    let dv = (Vector3::from(n0.vel_enu_m_per_s) - Vector3::from(t0.vel_enu_m_per_s)).xy();
    // Ĉ = (I − [φ×]) C: the rotation from the truth to the estimate is −φ.
    let q_true = quat_from_array(&t0.q_nb);
    let phi = -(quat_from_array(&n0.q_nb) * q_true.inverse()).scaled_axis();
    let c = q_true.to_rotation_matrix().into_inner();
    let g = 9.80665;
    let f_b = c.transpose() * Vector3::new(0.0, 0.0, g);
    let veh = &d.vehicle;
    let e_b = (veh.accel_matrix() - Matrix3::identity()) * f_b
        + Vector3::from(veh.accel_bias_m_per_s2)
        - Vector3::from(n0.accel_bias_m_per_s2);
    let e_n = (c * e_b).xy();
    let a_err = e_n + Vector2::new(-g * phi.y, g * phi.x);
    // ∫(v − v₀) dt over the outage from the truth nodes (10 Hz, trapezoid).
    let (i0, i1) = (
        d.truth.partition_point(|t| t.t_ns < t0.t_ns),
        d.truth
            .partition_point(|t| (t.t_ns as f64) * 1e-9 < b)
            .max(1),
    );
    let v0 = Vector3::from(t0.vel_enu_m_per_s).xy();
    let mut dd = Vector2::zeros();
    for w in d.truth[i0..i1].windows(2) {
        let h = (w[1].t_ns - w[0].t_ns) as f64 * 1e-9;
        let va = Vector3::from(w[0].vel_enu_m_per_s).xy() - v0;
        let vb = Vector3::from(w[1].vel_enu_m_per_s).xy() - v0;
        dd += (va + vb) * (0.5 * h);
    }
    let t_end = n1.t_ns.saturating_sub(n0.t_ns) as f64 * 1e-9;
    // δv̇ = −φ × f^n: the heading part turns the velocity change, −ψ ẑ × Δv.
    let head = Vector2::new(dd.y, -dd.x) * phi.z;
    let predicted = dr + dv * t_end + a_err * (0.5 * t_end * t_end) + head;
    let actual_end = geodetic_to_enu(&geo(n1.lat_rad, n1.lon_rad, n1.height_m), &tt(t1)).xy();
    let actual_max = nav
        .iter()
        .filter(|n| {
            let t = n.t_ns as f64 * 1e-9;
            t > a && t < b
        })
        .filter_map(|n| {
            let t = truth_at(d, n.t_ns)?;
            Some(
                geodetic_to_enu(&geo(n.lat_rad, n.lon_rad, n.height_m), &tt(t))
                    .xy()
                    .norm(),
            )
        })
        .fold(0.0, f64::max);
    let h2 = |s: &[f64; 3]| s[0].hypot(s[1]);
    let half_t2 = 0.5 * span_s * span_s;
    Some(OutageBudget {
        start_s: a,
        span_s,
        pos_m: dr.norm(),
        pos_sigma_m: h2(&n0.pos_std_enu_m),
        vel_m_per_s: dv.norm(),
        vel_sigma_m_per_s: h2(&n0.vel_std_enu_m_per_s),
        tilt_rad: phi.xy().norm(),
        tilt_sigma_rad: h2(&n0.att_std_rad),
        heading_rad: phi.z,
        heading_sigma_rad: n0.att_std_rad[2],
        accel_err_m_per_s2: e_n.norm(),
        drift_vel_m: dv.norm() * span_s,
        drift_tilt_m: g * phi.xy().norm() * half_t2,
        drift_bias_m: e_n.norm() * half_t2,
        drift_tilt_bias_m: a_err.norm() * half_t2,
        drift_heading_m: (phi.z * dd).norm(),
        predicted_end_m: predicted.norm(),
        actual_end_m: actual_end.norm(),
        end_sigma_m: h2(&n1.pos_std_enu_m),
        actual_max_m: actual_max,
    })
}

fn run_mode(
    sheet: &SensorFile,
    sc: &Scenario,
    mode: Mode,
    d: &Drive,
    gps: &[GpsFix],
) -> Result<Vec<NavSolution>> {
    let mut sheet = sheet.clone();
    // Neither mode is given the true initial state: gnss-ins aligns from GNSS always, the
    // beam-level filter here too.
    sheet.align.solver = AlignSolverName::GnssTrack;
    let cfg = sheet.to_config(mode, sc.start.pos, &CalibrationFile::default());
    let mut f = Fusion::new(cfg)?;
    let mut nav = Vec::new();
    let ldv: &[LdvDoppler] = if mode == Mode::GnssIns { &[] } else { &d.ldv };
    let errors = run_streams_gps_until(&mut f, &d.imu, ldv, gps, |o| {
        nav.extend_from_slice(&o.nav);
        true
    });
    anyhow::ensure!(
        errors.is_empty(),
        "{mode:?}: {} sample errors",
        errors.len()
    );
    anyhow::ensure!(!nav.is_empty(), "{mode:?} never aligned");
    Ok(nav)
}

/// Mode gnss-ins started from the truth node at `t_start_ns` (the first IMU epoch on a truth
/// node at or after it) with the [`TRUE_START_ATT_SIGMA_DEG`] σ.
fn run_true_start(
    sheet: &SensorFile,
    sc: &Scenario,
    d: &Drive,
    gps: &[GpsFix],
    t_start_ns: u64,
) -> Result<Vec<NavSolution>> {
    let cfg = sheet.to_config(Mode::GnssIns, sc.start.pos, &CalibrationFile::default());
    let mut nav_half = GnssNavigator::new(cfg)?;
    let t = d
        .truth
        .iter()
        .find(|t| t.t_ns >= t_start_ns && d.imu.binary_search_by_key(&t.t_ns, |s| s.t_ns).is_ok())
        .context("no truth node on an IMU epoch to start from")?;
    let state = NavState {
        t_ns: t.t_ns,
        pos: geo(t.lat_rad, t.lon_rad, t.height_m),
        vel_enu: Vector3::from(t.vel_enu_m_per_s),
        q_nb: quat_from_array(&t.q_nb),
    };
    let k = d.imu.partition_point(|s| s.t_ns <= t.t_ns);
    let g = gps.partition_point(|f| f.t_ns <= t.t_ns);
    // The IMU samples up to the start still go through the front end (its bookkeeping), not
    // into the filter.
    let mut out = Outputs::default();
    for s in &d.imu[..k] {
        nav_half.push_imu(s, &mut out)?;
    }
    nav_half.start_at(
        state,
        Vector3::from(TRUE_START_ATT_SIGMA_DEG).map(f64::to_radians),
        TRUE_START_VEL_SIGMA_M_PER_S,
        Vector3::repeat(TRUE_START_POS_SIGMA_M),
    )?;
    let mut nav = Vec::new();
    let errors = run_streams_gps_until(&mut nav_half, &d.imu[k..], &[], &gps[g..], |o| {
        nav.extend_from_slice(&o.nav);
        true
    });
    anyhow::ensure!(
        errors.is_empty(),
        "true start: {} sample errors",
        errors.len()
    );
    Ok(nav)
}

fn case(
    template: &Scenario,
    sheet: &SensorFile,
    route: u64,
    modes: &[Mode],
    true_start: bool,
) -> Result<Vec<GnssCase>> {
    let g = template
        .route
        .context("the scenario has no [route] generator")?;
    let sc = template
        .with_generated_route(route, &g.params, template.start)
        .with_context(|| format!("route {route}"))?;
    let opts = SimOptions {
        noise_seed: 1000 + route,
        vehicle_seed: route,
        perfect: false,
    };
    let d = simulate(&sc, opts)?;
    let spans = outage_spans(&template.gps, d.duration_s);
    let gps_out: Vec<GpsFix> = d
        .gps
        .iter()
        .filter(|f| !template.gps.in_outage(f.t_ns as f64 * 1e-9))
        .copied()
        .collect();
    let mut cases = Vec::new();
    let mut runs: Vec<(Option<Mode>, bool)> = Vec::new();
    for &mode in modes {
        for outages in [false, true] {
            if !(outages && spans.is_empty()) {
                runs.push((Some(mode), outages));
            }
        }
    }
    if true_start {
        runs.push((None, false));
        if !spans.is_empty() {
            runs.push((None, true));
        }
    }
    // The self-aligned gnss-ins run's first solution per variant: the true start's instant.
    let mut aligned_ns = [None::<u64>; 2];
    for (mode, outages) in runs {
        let gps = if outages { &gps_out } else { &d.gps };
        {
            let nav = match mode {
                Some(mode) => run_mode(sheet, &sc, mode, &d, gps)?,
                None => {
                    let t0 = match aligned_ns[outages as usize] {
                        Some(t) => t,
                        None => run_mode(sheet, &sc, Mode::GnssIns, &d, gps)?[0].t_ns,
                    };
                    run_true_start(sheet, &sc, &d, gps, t0)?
                }
            };
            if mode == Some(Mode::GnssIns) {
                aligned_ns[outages as usize] = nav.first().map(|n| n.t_ns);
            }
            let mode_name = mode.map_or("gnss-ins-true-start", |m| m.name());
            let e = horizontal_errors(&d, &nav);
            let aligned_s = e.first().map_or(f64::NAN, |x| x.0);
            let heading_at_align_deg = e.first().map_or(f64::NAN, |x| x.2);
            let argmax = |key: &dyn Fn(&(f64, f64, f64)) -> f64| {
                e.iter()
                    .map(|x| (x.0, key(x)))
                    .fold((f64::NAN, 0.0), |m, x| if x.1 > m.1 { x } else { m })
            };
            let (heading_max_at_s, heading_max_deg) = argmax(&|x| x.2.abs());
            let rms_m = (e.iter().map(|x| x.1 * x.1).sum::<f64>() / e.len().max(1) as f64).sqrt();
            let (max_at_s, max_m) = argmax(&|x| x.1);
            let outage_max_m = if outages {
                spans
                    .iter()
                    .filter(|(a, _)| *a > aligned_s)
                    .map(|&(a, b)| {
                        let m = e
                            .iter()
                            .filter(|x| x.0 > a && x.0 < b)
                            .map(|x| x.1)
                            .fold(0.0, f64::max);
                        (a, m)
                    })
                    .collect()
            } else {
                Vec::new()
            };
            let budget = if outages {
                spans
                    .iter()
                    .filter(|(a, _)| *a > aligned_s)
                    .filter_map(|&(a, b)| outage_budget(&d, &nav, a, b))
                    .collect()
            } else {
                Vec::new()
            };
            cases.push(GnssCase {
                route,
                mode: mode_name.to_string(),
                outages,
                distance_m: d.distance_m,
                duration_s: d.duration_s,
                aligned_s,
                heading_at_align_deg,
                heading_max_deg,
                rms_m,
                max_m,
                max_at_s,
                heading_max_at_s,
                outage_max_m,
                budget,
            });
        }
    }
    Ok(cases)
}

fn rms(v: &[f64]) -> f64 {
    (v.iter().map(|x| x * x).sum::<f64>() / v.len().max(1) as f64).sqrt()
}

fn median(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => v[n / 2],
        n => 0.5 * (v[n / 2 - 1] + v[n / 2]),
    }
}

fn worst(v: &[f64]) -> f64 {
    v.iter().copied().fold(f64::NAN, f64::max)
}

/// `ldvnav study gnss`.
pub fn main(a: GnssStudyArgs) -> Result<()> {
    let template = Scenario::load(&a.scenario)
        .with_context(|| format!("scenario {}", a.scenario.display()))?;
    let sheet = load_sensors(a.sensors.as_deref())?;
    let modes: Vec<Mode> = a
        .modes
        .iter()
        .map(|m| {
            Mode::EVERY
                .iter()
                .copied()
                .find(|x| x.name() == m)
                .with_context(|| format!("--modes: unknown mode {m:?}"))
        })
        .collect::<Result<_>>()?;
    let routes: Vec<u64> = (a.first_route..a.first_route + a.routes).collect();
    let results: Vec<Result<Vec<GnssCase>>> = routes
        .par_iter()
        .map(|&r| case(&template, &sheet, r, &modes, a.true_start))
        .collect();
    let mut cases = Vec::new();
    for (r, res) in routes.iter().zip(results) {
        match res {
            Ok(c) => cases.extend(c),
            Err(e) => eprintln!("route {r} failed: {e:#}"),
        }
    }
    let say = |line: String| {
        if a.json {
            eprintln!("{line}");
        } else {
            println!("{line}");
        }
    };
    if a.verbose {
        for c in &cases {
            let om: Vec<f64> = c.outage_max_m.iter().map(|x| x.1).collect();
            say(format!(
                "route {:3} {:9} {:8}: {:6.0} m {:4.0} s, aligned {:5.1} s (heading {:+.3}°, max {:.3}° at {:.0} s), RMS {:.3} m, max {:.3} m at {:.0} s{}",
                c.route,
                c.mode,
                if c.outages { "outages" } else { "all" },
                c.distance_m,
                c.duration_s,
                c.aligned_s,
                c.heading_at_align_deg,
                c.heading_max_deg,
                c.heading_max_at_s,
                c.rms_m,
                c.max_m,
                c.max_at_s,
                if om.is_empty() {
                    String::new()
                } else {
                    format!(
                        ", outage maxima RMS {:.3} m, worst {:.3} m ({:?})",
                        rms(&om),
                        worst(&om),
                        om.iter()
                            .map(|x| (x * 100.0).round() / 100.0)
                            .collect::<Vec<_>>()
                    )
                }
            ));
        }
    }
    if a.budget {
        print_budget(&cases, &say);
    }
    let dist: Vec<f64> = cases.iter().map(|c| c.distance_m).collect();
    let dur: Vec<f64> = cases.iter().map(|c| c.duration_s).collect();
    say(format!(
        "{} routes from seed {}: {:.1} km median ({:.1}–{:.1}), {:.0} s median, mean speed {:.1} m/s",
        a.routes,
        a.first_route,
        median(&dist) * 1e-3,
        dist.iter().copied().fold(f64::INFINITY, f64::min) * 1e-3,
        worst(&dist) * 1e-3,
        median(&dur),
        median(&dist) / median(&dur)
    ));
    let mut summary = Vec::new();
    let mut names: Vec<&str> = modes.iter().map(|m| m.name()).collect();
    if a.true_start {
        names.push("gnss-ins-true-start");
    }
    for m in names {
        for outages in [false, true] {
            let sel: Vec<&GnssCase> = cases
                .iter()
                .filter(|c| c.mode == m && c.outages == outages)
                .collect();
            if sel.is_empty() {
                continue;
            }
            let r: Vec<f64> = sel.iter().map(|c| c.rms_m).collect();
            let x: Vec<f64> = sel.iter().map(|c| c.max_m).collect();
            let al: Vec<f64> = sel.iter().map(|c| c.aligned_s).collect();
            let orms: Vec<f64> = sel
                .iter()
                .map(|c| rms(&c.outage_max_m.iter().map(|x| x.1).collect::<Vec<_>>()))
                .collect();
            let oworst: Vec<f64> = sel
                .iter()
                .map(|c| worst(&c.outage_max_m.iter().map(|x| x.1).collect::<Vec<_>>()))
                .collect();
            let all_outages: Vec<f64> = sel
                .iter()
                .flat_map(|c| c.outage_max_m.iter().map(|x| x.1))
                .collect();
            say(format!(
                "{:9} {:11}: RMS median {:.3} m worst {:.3} m; max median {:.3} m worst {:.3} m; aligned at {:.0} s median ({:.0} worst){}",
                m,
                if outages { "outages" } else { "no outages" },
                median(&r),
                worst(&r),
                median(&x),
                worst(&x),
                median(&al),
                worst(&al),
                if outages {
                    format!(
                        "; per-outage max: RMS over a drive's outages median {:.3} m worst {:.3} m, a drive's worst outage median {:.3} m worst {:.3} m; over all {} outages RMS {:.3} m",
                        median(&orms),
                        worst(&orms),
                        median(&oworst),
                        worst(&oworst),
                        all_outages.len(),
                        rms(&all_outages)
                    )
                } else {
                    String::new()
                }
            ));
            summary.push(serde_json::json!({
                "mode": m,
                "outages": outages,
                "rms_m": [median(&r), worst(&r)],
                "max_m": [median(&x), worst(&x)],
                "outage_max_rms_m": [median(&orms), worst(&orms)],
                "outage_max_worst_m": [median(&oworst), worst(&oworst)],
                "aligned_s": [median(&al), worst(&al)],
            }));
        }
    }
    if a.json {
        println!(
            "{}",
            serde_json::json!({ "cases": cases, "summary": summary })
        );
    }
    anyhow::ensure!(
        cases.len() >= routes.len(),
        "some routes failed (see above)"
    );
    Ok(())
}

/// The outages' error budgets, one line each, then per mode the RMS of each term and of each
/// error over its σ (1 for a consistent filter).
fn print_budget(cases: &[GnssCase], say: &impl Fn(String)) {
    say(
        "budget: route mode start | δr (σ) m | δv (σ) mm/s | tilt (σ) µrad | ψ (σ) mrad | C e_b µg \
         | drift m: v t, g θ t²/2, b t²/2, (g θ + b) t²/2, ψ Δv | end: predicted, actual (σ), max"
            .to_string(),
    );
    let mut modes: Vec<&str> = Vec::new();
    for c in cases {
        if !modes.contains(&c.mode.as_str()) {
            modes.push(&c.mode);
        }
    }
    for m in modes {
        let bs: Vec<(u64, &OutageBudget)> = cases
            .iter()
            .filter(|c| c.mode == m)
            .flat_map(|c| c.budget.iter().map(move |b| (c.route, b)))
            .collect();
        for (r, b) in &bs {
            say(format!(
                "budget: {r:3} {m:9} {:5.0} | {:.2} ({:.2}) | {:5.1} ({:5.1}) | {:5.1} ({:5.1}) | {:+.3} ({:.3}) | {:5.1} | {:.2} {:.2} {:.2} {:.2} {:.2} | {:.2} {:.2} ({:.2}) {:.2}",
                b.start_s,
                b.pos_m,
                b.pos_sigma_m,
                b.vel_m_per_s * 1e3,
                b.vel_sigma_m_per_s * 1e3,
                b.tilt_rad * 1e6,
                b.tilt_sigma_rad * 1e6,
                b.heading_rad * 1e3,
                b.heading_sigma_rad * 1e3,
                b.accel_err_m_per_s2 / 9.80665e-6,
                b.drift_vel_m,
                b.drift_tilt_m,
                b.drift_bias_m,
                b.drift_tilt_bias_m,
                b.drift_heading_m,
                b.predicted_end_m,
                b.actual_end_m,
                b.end_sigma_m,
                b.actual_max_m,
            ));
        }
        let q = |f: &dyn Fn(&OutageBudget) -> f64| {
            rms(&bs.iter().map(|(_, b)| f(b)).collect::<Vec<_>>())
        };
        // Each error over its σ (horizontal: |e| / √(σ_E² + σ_N²)), RMS 1 when consistent.
        say(format!(
            "budget {m}: {} outages, RMS: δr {:.2} m, δv {:.1} mm/s, tilt {:.1} µrad, ψ {:.3} mrad; drift v t {:.2}, g θ t²/2 {:.2}, b t²/2 {:.2}, together {:.2}, ψ Δv {:.2}; end predicted {:.2}, actual {:.2}, σ {:.2}, max {:.2} m; error/σ RMS: δr {:.2}, δv {:.2}, tilt {:.2}, ψ {:.2}, end {:.2}",
            bs.len(),
            q(&|b| b.pos_m),
            q(&|b| b.vel_m_per_s * 1e3),
            q(&|b| b.tilt_rad * 1e6),
            q(&|b| b.heading_rad * 1e3),
            q(&|b| b.drift_vel_m),
            q(&|b| b.drift_tilt_m),
            q(&|b| b.drift_bias_m),
            q(&|b| b.drift_tilt_bias_m),
            q(&|b| b.drift_heading_m),
            q(&|b| b.predicted_end_m),
            q(&|b| b.actual_end_m),
            q(&|b| b.end_sigma_m),
            q(&|b| b.actual_max_m),
            q(&|b| b.pos_m / b.pos_sigma_m),
            q(&|b| b.vel_m_per_s / b.vel_sigma_m_per_s),
            q(&|b| b.tilt_rad / b.tilt_sigma_rad),
            q(&|b| b.heading_rad / b.heading_sigma_rad),
            q(&|b| b.actual_end_m / b.end_sigma_m),
        ));
    }
}
