//! `ldvnav eval`: errors of a navigation output against truth and GPS, and the figures.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;
use ldvnav_eval::plot::{Line, Style, line_chart};
use ldvnav_eval::{ErrorSeries, NavPoint, RefPoint, Summary, error_series, summarize};
use ldvnav_nav::attitude::quat_from_array;
use ldvnav_nav::earth::{Geodetic, geodetic_to_enu};
use ldvnav_samples::{GpsFix, NavSolution, TruthState, gps_status};
use serde::Serialize;

use crate::common::report_read_problems;

/// Arguments of `ldvnav eval`.
#[derive(Args)]
pub struct EvalArgs {
    /// Simulator file with the truth (and GPS).
    #[arg(long)]
    truth: PathBuf,
    /// Navigation output of `ldvnav run`.
    #[arg(long)]
    nav: PathBuf,
    /// Evaluate the dead-reckoned position instead of the filter's.
    #[arg(long)]
    dead_reckoning: bool,
    /// Directory for PNG plots.
    #[arg(long)]
    plots: Option<PathBuf>,
    /// Print one JSON object on stdout.
    #[arg(long)]
    json: bool,
}

/// Which position of the navigation solution to evaluate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PosSource {
    /// The filter (SINS) position.
    Filter,
    /// The dead-reckoned position.
    DeadReckoning,
}

/// Errors of one navigation run.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// Against the truth, with the JSON field names of docs/cli.md at top level.
    #[serde(flatten)]
    pub truth: Summary,
    /// Against GPS (what the paper could measure).
    pub vs_gps: Summary,
    /// Per-second series against the truth (not serialised).
    #[serde(skip)]
    pub series: ErrorSeries,
}

/// Reference points from truth states.
pub fn truth_points(truth: &[TruthState]) -> Vec<RefPoint> {
    truth.iter().map(truth_point).collect()
}

/// The reference point of one truth state.
pub fn truth_point(t: &TruthState) -> RefPoint {
    RefPoint {
        t_s: t.t_ns as f64 * 1e-9,
        pos: Geodetic {
            lat_rad: t.lat_rad,
            lon_rad: t.lon_rad,
            height_m: t.height_m,
        },
        q_nb: Some(quat_from_array(&t.q_nb)),
        distance_m: t.distance_m,
    }
}

/// Reference points from valid GPS fixes.
pub fn gps_points(gps: &[GpsFix]) -> Vec<RefPoint> {
    gps.iter()
        .filter(|g| g.status & gps_status::POSITION_VALID != 0)
        .map(|g| RefPoint {
            t_s: g.t_ns as f64 * 1e-9,
            pos: Geodetic {
                lat_rad: g.lat_rad,
                lon_rad: g.lon_rad,
                height_m: g.height_m,
            },
            q_nb: None,
            distance_m: f64::NAN,
        })
        .collect()
}

/// Navigation points from solutions.
pub fn nav_points(nav: &[NavSolution], src: PosSource) -> Vec<NavPoint> {
    nav.iter()
        .map(|n| NavPoint {
            t_s: n.t_ns as f64 * 1e-9,
            pos: match src {
                PosSource::Filter => Geodetic {
                    lat_rad: n.lat_rad,
                    lon_rad: n.lon_rad,
                    height_m: n.height_m,
                },
                PosSource::DeadReckoning => Geodetic {
                    lat_rad: n.dr_lat_rad,
                    lon_rad: n.dr_lon_rad,
                    height_m: n.dr_height_m,
                },
            },
            q_nb: quat_from_array(&n.q_nb),
        })
        .collect()
}

/// Distance driven between two times, from the truth.
fn distance_between(truth: &[RefPoint], t0: f64, t1: f64) -> f64 {
    let at = |t: f64| {
        let i = truth
            .partition_point(|r| r.t_s < t)
            .min(truth.len().saturating_sub(1));
        truth.get(i).map(|r| r.distance_m).unwrap_or(0.0)
    };
    at(t1) - at(t0)
}

/// Evaluates one run. `truth_ref` from [`truth_points`] (built once per drive).
pub fn evaluate(
    truth_ref: &[RefPoint],
    gps_ref: &[RefPoint],
    nav: &[NavSolution],
    src: PosSource,
) -> Result<Report> {
    let pts = nav_points(nav, src);
    let from = pts
        .first()
        .map(|p| p.t_s)
        .context("navigation output is empty")?;
    let series = error_series(truth_ref, &pts, from);
    let (t0, t1) = (
        series.t_s.first().copied().unwrap_or(from),
        series.t_s.last().copied().unwrap_or(from),
    );
    let dist = distance_between(truth_ref, t0, t1);
    let truth = summarize(&series, dist)?;
    let g = error_series(gps_ref, &pts, from);
    let vs_gps = summarize(&g, dist).unwrap_or_default();
    Ok(Report {
        truth,
        vs_gps,
        series,
    })
}

/// `ldvnav eval`.
pub fn main(a: EvalArgs) -> Result<()> {
    let truth = ldvnav_record::read_all(&a.truth)
        .with_context(|| format!("reading {}", a.truth.display()))?;
    report_read_problems(&truth);
    let nav =
        ldvnav_record::read_all(&a.nav).with_context(|| format!("reading {}", a.nav.display()))?;
    report_read_problems(&nav);
    anyhow::ensure!(
        !truth.truth.is_empty(),
        "{}: no truth channel",
        a.truth.display()
    );
    let tr = truth_points(&truth.truth);
    let gp = gps_points(&truth.gps);
    let src = if a.dead_reckoning {
        PosSource::DeadReckoning
    } else {
        PosSource::Filter
    };
    // The alignment window's track first: the evaluation covers the whole drive.
    let whole = ldvnav_fusion::whole_drive(&nav.align, &nav.nav);
    let rep = evaluate(&tr, &gp, &whole, src)?;
    if let Some(dir) = &a.plots {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("--plots {}: cannot create the directory", dir.display()))?;
        let mut mode = run_mode(&nav);
        if a.dead_reckoning {
            mode.push_str(", dead reckoning");
        }
        let what = format!(
            "{} on {}",
            file_name(&a.nav),
            describe_drive(&a.truth, &truth)
        );
        let png = dir.join("position_error.png");
        error_plot(&png, &what, &[(&mode, &rep.series)])
            .with_context(|| format!("--plots: writing {}", png.display()))?;
        let png = dir.join("route.png");
        route_plot(&png, &what, &truth.truth, &truth.gps, &[(&mode, &whole)])
            .with_context(|| format!("--plots: writing {}", png.display()))?;
    }
    let outages = outage_errors(&truth.gps, &rep.series);
    if a.json {
        let mut v = serde_json::to_value(&rep)?;
        v["rms_horizontal_error_m"] = serde_json::json!(rms(&rep.series.horizontal_m));
        if let Some(o) = &outages {
            v["gps_outages"] = serde_json::to_value(o)?;
        }
        println!("{v}");
    } else {
        let s = &rep.truth;
        println!(
            "vs truth: max {:.2} m, final {:.2} m, distance {:.0} m, {:.4} % DT, max heading error {:.4}°",
            s.max_horizontal_error_m,
            s.final_horizontal_error_m,
            s.distance_m,
            s.max_error_pct_dt,
            s.max_heading_error_deg
        );
        let g = &rep.vs_gps;
        if g.epochs == 0 {
            // A drive without fixes: a 0.00 m "error" here would read as a perfect match.
            println!("vs GPS:   no GPS fixes in the truth file");
        } else {
            println!(
                "vs GPS:   max {:.2} m, final {:.2} m ({} fixes)",
                g.max_horizontal_error_m, g.final_horizontal_error_m, g.epochs
            );
        }
        if let Some(o) = &outages {
            println!(
                "GPS outages ({}): max {:.2} m, RMS {:.2} m; per-outage max RMS {:.2} m",
                o.count, o.max_horizontal_error_m, o.rms_horizontal_error_m, o.per_outage_max_rms_m
            );
        }
    }
    Ok(())
}

/// Horizontal error inside the recording's GNSS outages.
#[derive(Debug, Clone, serde::Serialize)]
pub struct OutageErrors {
    /// Outages found: gaps of more than [`OUTAGE_GAP_PERIODS`] fix periods [-].
    pub count: usize,
    /// Largest error inside any outage [m].
    pub max_horizontal_error_m: f64,
    /// RMS over every evaluated epoch inside the outages [m].
    pub rms_horizontal_error_m: f64,
    /// RMS over the outages of each outage's maximum [m].
    pub per_outage_max_rms_m: f64,
    /// Each outage: start, end [s] and its maximum error [m].
    pub outages: Vec<(f64, f64, f64)>,
}

/// A gap between valid fixes longer than this many median fix spacings is an outage.
pub const OUTAGE_GAP_PERIODS: f64 = 3.0;

fn rms(x: &[f64]) -> f64 {
    if x.is_empty() {
        return 0.0;
    }
    (x.iter().map(|v| v * v).sum::<f64>() / x.len() as f64).sqrt()
}

/// The errors of `series` inside the GPS stream's outages (`None` without any).
pub fn outage_errors(gps: &[GpsFix], series: &ErrorSeries) -> Option<OutageErrors> {
    let t: Vec<f64> = gps
        .iter()
        .filter(|g| g.status & gps_status::POSITION_VALID != 0)
        .map(|g| g.t_ns as f64 * 1e-9)
        .collect();
    let mut d: Vec<f64> = t.windows(2).map(|w| w[1] - w[0]).collect();
    d.sort_by(f64::total_cmp);
    let period = *d.get(d.len() / 2)?;
    let gaps: Vec<(f64, f64)> = t
        .windows(2)
        .filter(|w| w[1] - w[0] > OUTAGE_GAP_PERIODS * period)
        .map(|w| (w[0], w[1]))
        .collect();
    let mut all = Vec::new();
    let mut outages = Vec::new();
    for (a, b) in gaps {
        let inside: Vec<f64> = series
            .t_s
            .iter()
            .zip(&series.horizontal_m)
            .filter(|(t, _)| **t > a && **t < b)
            .map(|(_, e)| *e)
            .collect();
        if inside.is_empty() {
            continue;
        }
        outages.push((a, b, inside.iter().copied().fold(0.0, f64::max)));
        all.extend(inside);
    }
    if outages.is_empty() {
        return None;
    }
    let maxima: Vec<f64> = outages.iter().map(|o| o.2).collect();
    Some(OutageErrors {
        count: outages.len(),
        max_horizontal_error_m: maxima.iter().copied().fold(0.0, f64::max),
        rms_horizontal_error_m: rms(&all),
        per_outage_max_rms_m: rms(&maxima),
        outages,
    })
}

/// The last component of a path, for titles.
fn file_name(p: &Path) -> String {
    p.file_name().map_or_else(
        || p.display().to_string(),
        |f| f.to_string_lossy().into_owned(),
    )
}

/// A recording named for a title: its file and, from the simulator's metadata, the scenario
/// and seeds ("drive.mcap (scenario smoke, noise seed 3, vehicle seed 1)").
pub fn describe_drive(path: &Path, rec: &ldvnav_record::Recording) -> String {
    let name = file_name(path);
    let Some(sim) = rec.metadata.get(crate::common::meta::SIM) else {
        return name;
    };
    let get = |k: &str| sim.get(k).map_or("?", String::as_str);
    format!(
        "{name} (scenario {}, noise seed {}, vehicle seed {})",
        get("scenario_name"),
        get("noise_seed"),
        get("vehicle_seed")
    )
}

/// The navigation mode of an `ldvnav run` output ("ldv2d", "ldv-beam, smoothed"), from its
/// run metadata; "navigation" when the file does not say (a live recording).
pub fn run_mode(rec: &ldvnav_record::Recording) -> String {
    let Some(run) = rec.metadata.get(crate::common::meta::RUN) else {
        return "navigation".into();
    };
    let mut m = run
        .get("mode")
        .cloned()
        .unwrap_or_else(|| "navigation".into());
    if run.get("smoothed").is_some_and(|v| v == "true") {
        m.push_str(", smoothed");
    }
    m
}

/// The modes of a figure's runs for its title: the one mode, or all of them.
fn modes_of(labels: &[&str]) -> String {
    match labels {
        [one] => format!("mode {one}"),
        many => format!("modes {}", many.join(" / ")),
    }
}

/// Fig 10: horizontal error over time, one line per run (labelled with its mode); the title
/// names the modes and `what` was navigated (file or drive and seed).
pub fn error_plot(path: &Path, what: &str, runs: &[(&str, &ErrorSeries)]) -> Result<()> {
    let pts: Vec<Vec<(f64, f64)>> = runs
        .iter()
        .map(|(_, s)| {
            s.t_s
                .iter()
                .zip(&s.horizontal_m)
                .map(|(t, e)| (*t, *e))
                .collect()
        })
        .collect();
    let lines: Vec<Line<'_>> = runs
        .iter()
        .zip(&pts)
        .map(|((l, _), p)| Line::series(l, p))
        .collect();
    let labels: Vec<&str> = runs.iter().map(|(l, _)| *l).collect();
    line_chart(
        &path.to_string_lossy(),
        &format!("Horizontal position error, {}: {what}", modes_of(&labels)),
        "time [s]",
        "error [m]",
        &lines,
        false,
    )?;
    Ok(())
}

/// Fig 7: the route in the local plane (east, north from the start): GPS, the runs, and the
/// truth drawn last, on top, so a run that follows it closely does not hide it. The title
/// names the modes and `what` was navigated.
pub fn route_plot(
    path: &Path,
    what: &str,
    truth: &[TruthState],
    gps: &[GpsFix],
    runs: &[(&str, &[NavSolution])],
) -> Result<()> {
    route_plot_every(path, what, truth, gps, runs, ROUTE_PLOT_STEP)
}

/// Every how many truth and navigation epochs [`route_plot`] draws one (1 s at 200 Hz).
pub const ROUTE_PLOT_STEP: usize = 200;

/// [`route_plot`] drawing every `step`-th truth and navigation epoch (1: inputs already
/// decimated by [`ROUTE_PLOT_STEP`]).
pub fn route_plot_every(
    path: &Path,
    what: &str,
    truth: &[TruthState],
    gps: &[GpsFix],
    runs: &[(&str, &[NavSolution])],
    step: usize,
) -> Result<()> {
    let Some(t0) = truth.first() else {
        return Ok(());
    };
    let o = Geodetic {
        lat_rad: t0.lat_rad,
        lon_rad: t0.lon_rad,
        height_m: t0.height_m,
    };
    let en = |lat, lon, h| {
        let d = geodetic_to_enu(
            &Geodetic {
                lat_rad: lat,
                lon_rad: lon,
                height_m: h,
            },
            &o,
        );
        (d.x, d.y)
    };
    let tr: Vec<(f64, f64)> = truth
        .iter()
        .step_by(step)
        .map(|t| en(t.lat_rad, t.lon_rad, t.height_m))
        .collect();
    let gp: Vec<(f64, f64)> = gps
        .iter()
        .map(|g| en(g.lat_rad, g.lon_rad, g.height_m))
        .collect();
    let rp: Vec<Vec<(f64, f64)>> = runs
        .iter()
        .map(|(_, n)| {
            n.iter()
                .step_by(step)
                .map(|s| en(s.lat_rad, s.lon_rad, s.height_m))
                .collect()
        })
        .collect();
    let mut lines = vec![Line {
        label: "GPS",
        points: &gp,
        style: Style::Series,
    }];
    for ((l, _), p) in runs.iter().zip(&rp) {
        lines.push(Line::series(l, p));
    }
    lines.push(Line {
        label: "truth",
        points: &tr,
        style: Style::Truth,
    });
    let labels: Vec<&str> = runs.iter().map(|(l, _)| *l).collect();
    line_chart(
        &path.to_string_lossy(),
        &format!("Route, {}: {what}", modes_of(&labels)),
        "east [m]",
        "north [m]",
        &lines,
        true,
    )?;
    Ok(())
}
