//! `ldvnav study align`: the in-motion alignment over many generated routes, start headings,
//! latitudes and vehicles, as distributions (median / 90 % / worst) rather than one drive.
//!
//! Each case simulates a generated route (shared/sim `routegen`) with the replica's sensors
//! and streams it straight into the same `Fusion` pipeline `ldvnav run` uses, until the
//! COMPLETE alignment; nothing is held in memory but the truth around the window's end.

use anyhow::{Context, Result};
use clap::Args;
use ldvnav_fusion::config::{AlignSolverName, ResidualNoiseName, SensorFile};
use ldvnav_fusion::{Fusion, Mode, Outputs, SampleSink};
use ldvnav_nav::attitude::{attitude_error, quat_from_array, quat_to_euler, wrap_pi};
use ldvnav_nav::earth::Geodetic;
use ldvnav_samples::{AlignmentSolution, TruthState, align_phase};
use ldvnav_sim::scenario::Start;
use ldvnav_sim::{RouteParams, Scenario, SimOptions, SimSample, Simulator};
use nalgebra::Vector3;
use rayon::prelude::*;

use crate::common::load_sensors;

/// 95 % point of χ²(3).
const CHI2_3_P95: f64 = 7.815;

/// Arguments of `ldvnav study align`.
#[derive(Args)]
pub struct StudyArgs {
    /// Template scenario: its sensors, body and limits are used; the route is generated.
    #[arg(long, default_value = "config/scenarios/paper-2018.toml")]
    scenario: std::path::PathBuf,
    /// Sensor sheet the filter is tuned from (default: the embedded replica sheet).
    #[arg(long)]
    sensors: Option<std::path::PathBuf>,
    /// Route seeds: 0..N.
    #[arg(long, default_value_t = 20)]
    routes: u64,
    /// Start headings [deg, clockwise from north].
    #[arg(long, value_delimiter = ',', default_value = "0,90,180,270")]
    headings_deg: Vec<f64>,
    /// Start latitudes [deg].
    #[arg(long, value_delimiter = ',', default_value = "0,30,45,60")]
    lats_deg: Vec<f64>,
    /// Vehicle seeds (biases, scale factors, mounting); ignored with --perfect.
    #[arg(long, value_delimiter = ',', default_value = "1,2,3")]
    vehicles: Vec<u64>,
    /// Turn every sensor error off.
    #[arg(long)]
    perfect: bool,
    /// Alignment window [s] (default: the sheet's).
    #[arg(long)]
    window_s: Option<f64>,
    /// Stationary warm-up before the drive [s].
    #[arg(long, default_value_t = 30.0)]
    warmup_s: f64,
    /// How the alignment fit weighs its epochs (default: the sheet's).
    #[arg(long, value_parser = ["independent", "correlated"])]
    residual_noise: Option<String>,
    /// Alignment solver (default: the sheet's).
    #[arg(long, value_parser = ["multi-epoch", "two-epoch"])]
    solver: Option<String>,
    /// Use the template scenario's own route (start heading and latitude still varied)
    /// instead of generated ones; --routes then only varies the noise seed.
    #[arg(long)]
    template_route: bool,
    /// Cycle the start heading and latitude over the routes (route r gets heading
    /// r mod #headings and latitude (r / #headings) mod #latitudes) instead of the full cross
    /// product: every heading and latitude is covered at a fraction of the cost.
    #[arg(long)]
    cycled: bool,
    /// Print every case.
    #[arg(long)]
    verbose: bool,
    /// Print the JSON summary on stdout.
    #[arg(long)]
    json: bool,
}

/// One case's outcome: attitude error at the window end against the truth, and the σ the
/// aligner reported.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct AlignCase {
    /// Route seed.
    pub route: u64,
    /// Start heading [deg].
    pub heading0_deg: f64,
    /// Start latitude [deg].
    pub lat_deg: f64,
    /// Vehicle seed (0 with perfect sensors).
    pub vehicle: u64,
    /// Heading error [deg].
    pub heading_deg: f64,
    /// Pitch error [deg].
    pub pitch_deg: f64,
    /// Roll error [deg].
    pub roll_deg: f64,
    /// Small-angle attitude error φ (E, N, U) [deg].
    pub phi_deg: [f64; 3],
    /// Reported 1σ (E, N, U) [deg].
    pub sigma_deg: [f64; 3],
}

impl AlignCase {
    /// max(|pitch|, |roll|) [deg].
    pub fn tilt_deg(&self) -> f64 {
        self.pitch_deg.abs().max(self.roll_deg.abs())
    }

    /// Normalised squared attitude error φᵀ P⁻¹ φ with the reported diagonal σ (χ²(3)).
    pub fn nees(&self) -> f64 {
        (0..3)
            .map(|i| (self.phi_deg[i] / self.sigma_deg[i]).powi(2))
            .sum()
    }
}

/// Runs one alignment case. `vehicle == None`: perfect sensors.
pub fn align_case(
    template: &Scenario,
    sheet: &SensorFile,
    route: u64,
    start: Start,
    params: &RouteParams,
    vehicle: Option<u64>,
    template_route: bool,
) -> Result<AlignCase> {
    let sc = if template_route {
        let mut sc = template.clone();
        sc.start = start;
        sc
    } else {
        template
            .with_generated_route(route, params, start)
            .with_context(|| format!("route {route}"))?
    };
    let opts = SimOptions {
        noise_seed: 1000 + route,
        vehicle_seed: vehicle.unwrap_or(1),
        perfect: vehicle.is_none(),
    };
    let cfg = sheet.to_config(Mode::Ldv2d, sc.start.pos, &Default::default());
    let mut f = Fusion::new(cfg)?;
    let mut out = Outputs::default();
    let mut truth: Option<TruthState> = None;
    let mut done: Option<(AlignmentSolution, TruthState)> = None;
    // The solution refers to the last processed IMU epoch: keep the truth of every epoch
    // until it has been compared.
    let mut pending: Option<AlignmentSolution> = None;
    for s in Simulator::new(&sc, opts)? {
        out.clear();
        match s {
            SimSample::Truth(t) => {
                if let Some(a) = pending
                    && t.t_ns >= a.t_ns
                {
                    let tt = if t.t_ns == a.t_ns {
                        t
                    } else {
                        truth.context("truth before the alignment")?
                    };
                    done = Some((a, tt));
                    break;
                }
                truth = Some(t);
            }
            SimSample::Imu(i) => {
                let _ = f.push_imu(&i, &mut out);
            }
            SimSample::Ldv(l) => {
                let _ = f.push_ldv(&l, &mut out);
            }
            SimSample::Gps(_) => {}
        }
        if pending.is_none()
            && let Some(a) = out
                .align
                .iter()
                .find(|a| a.phase == align_phase::COMPLETE || a.phase == align_phase::FAILED)
        {
            anyhow::ensure!(
                a.phase == align_phase::COMPLETE,
                "route {route}: alignment failed"
            );
            if truth.is_some_and(|t| t.t_ns == a.t_ns) {
                done = Some((*a, truth.unwrap()));
                break;
            }
            pending = Some(*a);
        }
    }
    let (a, t) = done.with_context(|| format!("route {route}: alignment never completed"))?;
    let (qe, qt) = (quat_from_array(&a.q_nb), quat_from_array(&t.q_nb));
    let (ee, et) = (quat_to_euler(&qe), quat_to_euler(&qt));
    let phi = attitude_error(
        &qe.to_rotation_matrix().into_inner(),
        &qt.to_rotation_matrix().into_inner(),
    );
    let deg = |v: Vector3<f64>| [v.x.to_degrees(), v.y.to_degrees(), v.z.to_degrees()];
    Ok(AlignCase {
        route,
        heading0_deg: start.heading_rad.to_degrees(),
        lat_deg: start.pos.lat_rad.to_degrees(),
        vehicle: vehicle.unwrap_or(0),
        heading_deg: -wrap_pi(ee.yaw_rad - et.yaw_rad).to_degrees(),
        pitch_deg: (ee.pitch_rad - et.pitch_rad).to_degrees(),
        roll_deg: wrap_pi(ee.roll_rad - et.roll_rad).to_degrees(),
        phi_deg: deg(phi),
        sigma_deg: deg(Vector3::from(a.att_std_rad)),
    })
}

/// (median, 90 %, worst) of |x|.
pub fn spread(mut x: Vec<f64>) -> (f64, f64, f64) {
    x.iter_mut().for_each(|v| *v = v.abs());
    x.sort_by(f64::total_cmp);
    if x.is_empty() {
        return (f64::NAN, f64::NAN, f64::NAN);
    }
    let q = |p: f64| x[((p * (x.len() - 1) as f64).round() as usize).min(x.len() - 1)];
    (q(0.5), q(0.9), x[x.len() - 1])
}

/// What the reported heading σ allow at best: the median and 90 % point of |error| over the
/// cases, and the median of the worst case, for errors drawn N(0, σᵢ²) case by case — what an
/// efficient, unbiased aligner whose σ are its errors' would achieve on this matrix. With the
/// correlated residual weighing the σ are the generalised least-squares ones of a model that
/// holds every error source the simulator draws, so these are its information limit; a goal
/// below them needs a longer window or a better IMU, not another estimator. Quantiles by
/// bisection on the mixture's CDF, mean erf(x/(σᵢ√2)), and the worst's, Π erf(x/(σᵢ√2)).
pub fn efficient_spread(sigma: &[f64]) -> (f64, f64, f64) {
    let sigma: Vec<f64> = sigma.iter().copied().filter(|s| *s > 0.0).collect();
    if sigma.is_empty() {
        return (f64::NAN, f64::NAN, f64::NAN);
    }
    let half_normal_cdf = |x: f64, s: f64| libm::erf(x / (s * std::f64::consts::SQRT_2));
    let n = sigma.len() as f64;
    let mixture = |x: f64| sigma.iter().map(|&s| half_normal_cdf(x, s)).sum::<f64>() / n;
    let worst = |x: f64| {
        sigma
            .iter()
            .map(|&s| half_normal_cdf(x, s))
            .product::<f64>()
    };
    let hi = 10.0 * sigma.iter().copied().fold(0.0, f64::max);
    let quantile = |cdf: &dyn Fn(f64) -> f64, p: f64| {
        let (mut lo, mut hi) = (0.0, hi);
        for _ in 0..80 {
            let mid = 0.5 * (lo + hi);
            if cdf(mid) < p { lo = mid } else { hi = mid }
        }
        0.5 * (lo + hi)
    };
    (
        quantile(&mixture, 0.5),
        quantile(&mixture, 0.9),
        quantile(&worst, 0.5),
    )
}

/// `ldvnav study align`.
pub fn main(a: StudyArgs) -> Result<()> {
    let template = Scenario::load(&a.scenario)
        .with_context(|| format!("scenario {}", a.scenario.display()))?;
    let mut sheet = load_sensors(a.sensors.as_deref())?;
    if let Some(w) = a.window_s {
        sheet.align.window_s = w;
    }
    if let Some(r) = &a.residual_noise {
        sheet.align.residual_noise = if r == "correlated" {
            ResidualNoiseName::Correlated
        } else {
            ResidualNoiseName::Independent
        };
    }
    if let Some(s) = &a.solver {
        sheet.align.solver = if s == "two-epoch" {
            AlignSolverName::TwoEpoch
        } else {
            AlignSolverName::MultiEpoch
        };
    }
    let template_route = a.template_route;
    let params = RouteParams {
        warmup_s: a.warmup_s,
        ..RouteParams::default()
    };
    let vehicles: Vec<Option<u64>> = if a.perfect {
        vec![None]
    } else {
        a.vehicles.iter().map(|&v| Some(v)).collect()
    };
    anyhow::ensure!(
        !a.headings_deg.is_empty() && !a.lats_deg.is_empty(),
        "--headings-deg and --lats-deg need at least one value each"
    );
    let mut jobs = Vec::new();
    for r in 0..a.routes {
        let (nh, nl) = (a.headings_deg.len() as u64, a.lats_deg.len() as u64);
        let pairs: Vec<(f64, f64)> = if a.cycled {
            vec![(
                a.headings_deg[(r % nh) as usize],
                a.lats_deg[((r / nh) % nl) as usize],
            )]
        } else {
            a.headings_deg
                .iter()
                .flat_map(|&h| a.lats_deg.iter().map(move |&l| (h, l)))
                .collect()
        };
        for (h, lat) in pairs {
            for &v in &vehicles {
                jobs.push((r, h, lat, v));
            }
        }
    }
    let lon = template.start.pos.lon_rad.to_degrees();
    let h0 = template.start.pos.height_m;
    let results: Vec<Result<AlignCase>> = jobs
        .par_iter()
        .map(|&(r, h, lat, v)| {
            let start = Start {
                pos: Geodetic::from_deg(lat, lon, h0),
                heading_rad: h.to_radians(),
            };
            align_case(&template, &sheet, r, start, &params, v, template_route)
        })
        .collect();
    let mut cases = Vec::new();
    for r in results {
        match r {
            Ok(c) => {
                if a.verbose {
                    eprintln!(
                        "route {:3} h0 {:5.1} lat {:4.1} veh {}: heading {:+.5}° pitch {:+.5}° roll {:+.5}°  σ {:.4}/{:.4}/{:.4}°",
                        c.route,
                        c.heading0_deg,
                        c.lat_deg,
                        c.vehicle,
                        c.heading_deg,
                        c.pitch_deg,
                        c.roll_deg,
                        c.sigma_deg[0],
                        c.sigma_deg[1],
                        c.sigma_deg[2]
                    );
                }
                cases.push(c);
            }
            Err(e) => eprintln!("case failed: {e:#}"),
        }
    }
    let n = cases.len();
    let h = spread(cases.iter().map(|c| c.heading_deg).collect());
    let t = spread(cases.iter().map(AlignCase::tilt_deg).collect());
    let nees: Vec<f64> = cases.iter().map(AlignCase::nees).collect();
    let mean_nees = nees.iter().sum::<f64>() / n.max(1) as f64;
    // With --json, stdout carries the JSON alone.
    let say = |line: String| {
        if a.json {
            eprintln!("{line}");
        } else {
            println!("{line}");
        }
    };
    say(format!(
        "alignment over {n} cases ({} routes{}, {} headings, {} latitudes, {} vehicles{}), window {} s:",
        a.routes,
        if a.cycled { " cycling" } else { " ×" },
        a.headings_deg.len(),
        a.lats_deg.len(),
        vehicles.len(),
        if a.perfect { ", perfect sensors" } else { "" },
        sheet.align.window_s
    ));
    say(format!(
        "  heading |error| median {:.5}°, 90 % {:.5}°, worst {:.5}°",
        h.0, h.1, h.2
    ));
    say(format!(
        "  tilt    |error| median {:.5}°, 90 % {:.5}°, worst {:.5}°",
        t.0, t.1, t.2
    ));
    let heading_sigma: Vec<f64> = cases.iter().map(|c| c.sigma_deg[2]).collect();
    let sigma_spread = spread(heading_sigma.clone());
    let bound = efficient_spread(&heading_sigma);
    // The heading's own NEES: the factor by which the errors bear the σ out on average
    // (below 1: the σ are conservative), and the limit again with σ scaled to match it.
    let heading_nees = cases
        .iter()
        .map(|c| (c.phi_deg[2] / c.sigma_deg[2]).powi(2))
        .sum::<f64>()
        / n.max(1) as f64;
    let scaled: Vec<f64> = heading_sigma
        .iter()
        .map(|s| s * heading_nees.sqrt())
        .collect();
    let borne = efficient_spread(&scaled);
    say(format!(
        "  heading σ reported median {:.5}°, 90 % {:.5}°, largest {:.5}°; errors N(0, σ²) would give |error| median {:.5}°, 90 % {:.5}°, worst {:.5}° (median of the worst)",
        sigma_spread.0, sigma_spread.1, sigma_spread.2, bound.0, bound.1, bound.2
    ));
    say(format!(
        "  heading NEES mean {heading_nees:.2} (χ²(1): 1); with σ scaled by its root: |error| median {:.5}°, 90 % {:.5}°, worst {:.5}°",
        borne.0, borne.1, borne.2
    ));
    let over = nees.iter().filter(|&&x| x > CHI2_3_P95).count();
    say(format!(
        "  attitude NEES mean {mean_nees:.2} (χ²(3): 3), {over} of {n} cases above the 95 % point {CHI2_3_P95}"
    ));
    if a.json {
        println!(
            "{}",
            serde_json::json!({
                "cases": cases,
                "heading_deg": [h.0, h.1, h.2],
                "tilt_deg": [t.0, t.1, t.2],
                "mean_nees": mean_nees,
                "nees_over_p95": over,
                "heading_sigma_deg": [sigma_spread.0, sigma_spread.1, sigma_spread.2],
                "heading_bound_deg": [bound.0, bound.1, bound.2],
                "heading_nees": heading_nees,
                "heading_bound_scaled_deg": [borne.0, borne.1, borne.2],
            })
        );
    }
    anyhow::ensure!(
        n == jobs.len(),
        "{} of {} cases failed",
        jobs.len() - n,
        jobs.len()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::efficient_spread;

    #[test]
    fn efficient_spread_of_equal_sigmas_is_the_half_normal_quantiles() {
        // |N(0, σ²)|: median 0.6745σ, 90 % 1.6449σ; the worst of n has CDF erf(x/(σ√2))ⁿ = ½.
        let s = 0.03;
        let (m, p90, w1) = efficient_spread(&[s]);
        assert!((m / s - 0.674_49).abs() < 1e-4, "{m}");
        assert!((p90 / s - 1.644_85).abs() < 1e-4, "{p90}");
        assert!((w1 - m).abs() < 1e-12, "one case: worst = median");
        let (m60, _, w60) = efficient_spread(&[s; 60]);
        assert!((m60 - m).abs() < 1e-12);
        // erf(x/(σ√2)) = 0.5^(1/60) ⇒ x = 2.5276σ.
        assert!((w60 / s - 2.527_56).abs() < 1e-4, "{}", w60 / s);
        // A mixture's median lies between its components'.
        let (mm, _, _) = efficient_spread(&[0.01, 0.05]);
        assert!(mm > 0.674_49 * 0.01 && mm < 0.674_49 * 0.05, "{mm}");
    }
}
