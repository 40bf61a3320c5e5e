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
use ldvnav_fusion::{Fusion, Mode, run_streams_gps_until};
use ldvnav_nav::attitude::{quat_from_array, quat_to_euler, wrap_pi};
use ldvnav_nav::earth::{Geodetic, geodetic_to_enu};
use ldvnav_samples::{GpsFix, ImuIncrement, LdvDoppler, NavSolution, TruthState};
use ldvnav_sim::scenario::GpsSpec;
use ldvnav_sim::{Scenario, SimOptions, SimSample, Simulator};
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
}

struct Drive {
    imu: Vec<ImuIncrement>,
    ldv: Vec<LdvDoppler>,
    gps: Vec<GpsFix>,
    truth: Vec<TruthState>,
    distance_m: f64,
    duration_s: f64,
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
    /// Each outage's (start s, max horizontal error m).
    pub outage_max_m: Vec<(f64, f64)>,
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
    };
    for s in Simulator::new(&sc, opts)? {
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

fn case(
    template: &Scenario,
    sheet: &SensorFile,
    route: u64,
    modes: &[Mode],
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
    for &mode in modes {
        for outages in [false, true] {
            if outages && spans.is_empty() {
                continue;
            }
            let gps = if outages { &gps_out } else { &d.gps };
            let nav = run_mode(sheet, &sc, mode, &d, gps)?;
            let e = horizontal_errors(&d, &nav);
            let aligned_s = e.first().map_or(f64::NAN, |x| x.0);
            let heading_at_align_deg = e.first().map_or(f64::NAN, |x| x.2);
            let heading_max_deg = e.iter().map(|x| x.2.abs()).fold(0.0, f64::max);
            let rms_m = (e.iter().map(|x| x.1 * x.1).sum::<f64>() / e.len().max(1) as f64).sqrt();
            let max_m = e.iter().map(|x| x.1).fold(0.0, f64::max);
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
            cases.push(GnssCase {
                route,
                mode: mode.name().to_string(),
                outages,
                distance_m: d.distance_m,
                duration_s: d.duration_s,
                aligned_s,
                heading_at_align_deg,
                heading_max_deg,
                rms_m,
                max_m,
                outage_max_m,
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
        .map(|&r| case(&template, &sheet, r, &modes))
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
                "route {:3} {:9} {:8}: {:6.0} m {:4.0} s, aligned {:5.1} s (heading {:+.3}°, max {:.3}°), RMS {:.3} m, max {:.3} m{}",
                c.route,
                c.mode,
                if c.outages { "outages" } else { "all" },
                c.distance_m,
                c.duration_s,
                c.aligned_s,
                c.heading_at_align_deg,
                c.heading_max_deg,
                c.rms_m,
                c.max_m,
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
    for m in &modes {
        for outages in [false, true] {
            let sel: Vec<&GnssCase> = cases
                .iter()
                .filter(|c| c.mode == m.name() && c.outages == outages)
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
                m.name(),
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
                "mode": m.name(),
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
