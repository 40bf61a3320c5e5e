//! `ldvnav run`: alignment + navigation of a recording in one process.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use ldvnav_fusion::Mode;
use ldvnav_fusion::config::SensorFile;

use crate::common::{
    self, NavOptions, load_calibration, load_sensors, navigate_filtered, navigate_with,
    report_read_problems, start_of,
};

/// Mode on the command line.
#[derive(Clone, Copy, ValueEnum)]
pub enum ModeArg {
    /// No aiding after alignment. The height is held at its value at the end of the alignment
    /// (the vertical channel is damped towards it with a 100 s time constant, as a land INS
    /// without a barometer does: free, it diverges with τ ≈ 570 s), so this mode's height is
    /// not inertial and on a hilly drive its height error is the terrain's relief.
    PureSins,
    /// Forward beam only (eq 6); filter and calibration as for ldv2d.
    Ldv1d,
    /// Both beams (eq 4–5), the paper's 15-state filter (eq 25–27) with a `--calibration`
    /// (eq 28–29); without one the LDV's scale, mounting pitch and mounting heading errors
    /// are estimated as three more states (the nominal installation is all that is known;
    /// the sheet's `filter.ldv_installation_states` chooses otherwise).
    Ldv2d,
    /// Beam-level filter with online LDV calibration (beyond the paper).
    LdvBeam,
    /// Loosely coupled GNSS/INS without the LDV: aligned from GNSS, 23-state filter (IMU
    /// biases and, when the sheet gives them, scale factors and the gyros' non-orthogonality),
    /// fixes at their own stamps.
    GnssIns,
    /// The beam-level LDV filter with GNSS aiding: GNSS calibrates the LDV online and bounds
    /// the heading; in GNSS outages the LDV carries the solution.
    LdvGnss,
}

impl From<ModeArg> for Mode {
    fn from(m: ModeArg) -> Self {
        match m {
            ModeArg::PureSins => Mode::PureSins,
            ModeArg::Ldv1d => Mode::Ldv1d,
            ModeArg::Ldv2d => Mode::Ldv2d,
            ModeArg::LdvBeam => Mode::LdvBeam,
            ModeArg::GnssIns => Mode::GnssIns,
            ModeArg::LdvGnss => Mode::LdvGnss,
        }
    }
}

/// Arguments of `ldvnav run`.
#[derive(Args)]
pub struct RunArgs {
    /// Input MCAP (simulator output or a recording).
    #[arg(long)]
    input: PathBuf,
    /// Aiding mode.
    #[arg(long, value_enum)]
    mode: ModeArg,
    /// Calibration file from `ldvnav calibrate` (default: scale 1, mounting 0; modes ldv1d and
    /// ldv2d then estimate the installation, starting from there).
    #[arg(long)]
    calibration: Option<PathBuf>,
    /// Sensor spec file (default: the sheet the recording's scenario names with
    /// `sensor_sheet`, else the embedded config/sensors/paper-2018.toml).
    #[arg(long)]
    sensors: Option<PathBuf>,
    /// Output MCAP with the navigation solution, filter status and alignment.
    #[arg(long)]
    out: PathBuf,
    /// Forward–backward (Rauch–Tung–Striebel) smoothing for post-processing (mode ldv-beam):
    /// the output holds the smoothed solution.
    #[arg(long)]
    smooth: bool,
    /// Print a JSON summary on stdout.
    #[arg(long)]
    json: bool,
    /// Replay through the real service processes (imu-acq, ldv-acq, align, navfilter over
    /// iceoryx2, lossless, as fast as possible) instead of in this process. The output is the
    /// same, byte for byte.
    #[arg(long)]
    services: bool,
}

/// `ldvnav run`.
pub fn main(a: RunArgs) -> Result<()> {
    // Configuration first: a bad key should not wait for a large recording to load.
    let inputs: Vec<&std::path::Path> = [Some(a.input.as_path()), a.sensors.as_deref()]
        .into_iter()
        .chain([a.calibration.as_deref()])
        .flatten()
        .collect();
    common::refuse_overwriting_input(&a.out, &inputs)?;
    let mut sensors = load_sensors(a.sensors.as_deref())?;
    let cal = load_calibration(a.calibration.as_deref())?;
    // Navigation never reads the truth of a simulated drive: not decoded, not held. With
    // --services the producers read the file themselves: this process needs its metadata and
    // the IMU stream (the gap report) only.
    use ldvnav_record::Stream;
    let unread: &[Stream] = if a.services {
        &[Stream::Truth, Stream::Ldv, Stream::Gps]
    } else {
        &[Stream::Truth]
    };
    let rec = ldvnav_record::read_all_but(&a.input, unread)
        .with_context(|| format!("reading {}", a.input.display()))?;
    report_read_problems(&rec);
    // Without --sensors, the sheet the drive's scenario names: a smoke drive's 60 s window, a
    // replica-class drive's 300 s one (a sheet whose window the drive cannot fill leaves the
    // alignment unfinished).
    let mut picked_sheet: Option<common::RemoveOnDrop> = None;
    if a.sensors.is_none()
        && let Some((from, text)) = common::sheet_of_recording(&rec)?
    {
        sensors = SensorFile::parse_str(&from, &text)?;
        eprintln!("sensors: {from}, as the recording's scenario names (--sensors overrides)");
        if a.services {
            // The service processes read a sheet from a file.
            let p = std::env::temp_dir()
                .join(format!("ldvnav-run-{}-sensors.toml", std::process::id()));
            std::fs::write(&p, text).with_context(|| format!("writing {}", p.display()))?;
            picked_sheet = Some(common::RemoveOnDrop(p));
        }
    }
    let mode: Mode = a.mode.into();
    let start = start_of(&rec)?;
    let cfg = sensors.to_config(mode, start, &cal);
    if cfg.ldv.installation_states {
        eprintln!(
            "{}: the LDV's scale and mounting errors are estimated as filter states (18; \
             the sheet's filter.ldv_installation_states), {}",
            mode.name(),
            if cal != ldvnav_fusion::config::CalibrationFile::default() {
                "starting from the calibration file's"
            } else {
                "starting from the nominal installation (no calibration, or one equal to it)"
            }
        );
    }
    let t = std::time::Instant::now();
    if a.smooth && !matches!(mode, Mode::LdvBeam | Mode::LdvGnss) {
        anyhow::bail!("--smooth needs --mode ldv-beam");
    }
    if a.services && a.smooth {
        // Smoothing is post-processing of the recorded forward pass, in this process.
        anyhow::bail!("--smooth runs offline only (not with --services)");
    }
    let vertical = (mode == Mode::PureSins).then(|| {
        format!(
            "height held at its value at the end of the alignment (vertical channel damped, \
             τ = {} s): the pure-SINS height is not inertial",
            ldvnav_fusion::PURE_SINS_VERTICAL_TAU_S
        )
    });
    let meta: BTreeMap<String, String> = [
        ("mode", mode.name().to_string()),
        ("smoothed", a.smooth.to_string()),
        ("input", a.input.display().to_string()),
        (
            "calibration",
            a.calibration
                .as_ref()
                .map(|p| p.display().to_string())
                .unwrap_or_else(|| "none".into()),
        ),
        ("scale_factor", cal.ldv.scale_factor_for(mode).to_string()),
        (
            "ldv_installation_states",
            cfg.ldv.installation_states.to_string(),
        ),
        (
            "mounting_heading_deg",
            cal.ldv.mounting_heading_deg.to_string(),
        ),
        (
            "vertical_channel",
            vertical
                .clone()
                .unwrap_or_else(|| "free (the filter bounds it)".into()),
        ),
        ("software", format!("ldvnav {}", env!("CARGO_PKG_VERSION"))),
        (
            "runner",
            if a.services { "services" } else { "offline" }.to_string(),
        ),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    // A file older than the time origin reads as sensor time from 0: keep the documented
    // default calendar for it rather than 1970.
    let origin = match rec.time_origin_unix_ns() {
        0 => ldvnav_record::DEFAULT_TIME_ORIGIN_UNIX_NS,
        t => t,
    };
    let opts = NavOptions {
        gps: &rec.gps,
        smooth: a.smooth,
    };
    let (out, counts, secs) = if a.services {
        let set = crate::services::ReplaySet {
            input: &a.input,
            mode,
            sensors: a
                .sensors
                .as_deref()
                .or(picked_sheet.as_ref().map(|p| p.0.as_path())),
            calibration: a.calibration.as_deref(),
            start_deg: common::start_deg_of(&rec)?,
            nav_streams: cfg.navigation_streams().iter().map(|s| s.0).collect(),
            align_streams: (mode != Mode::GnssIns)
                .then(|| cfg.alignment_streams().iter().map(|s| s.0).collect()),
            no_alignment: common::no_alignment(&cfg),
        };
        // Written while the set runs, as the offline runner writes while navigating: the
        // same bytes (`common::NavFileSink`).
        let (out, counts) = common::write_atomically(&a.out, |tmp| {
            let mut sink = common::NavFileSink::start(tmp, mode, &meta, origin)?;
            let out = crate::services::run_replay_set(&set, &mut sink);
            // The set's failure, if any, is the one to report.
            let counts = sink.finish();
            Ok((out?, counts?))
        })?;
        (out, counts, t.elapsed().as_secs_f64())
    } else if a.smooth {
        // The smoothed solutions exist only once the forward pass has ended.
        let mut out = navigate_with(cfg, &rec.imu, &rec.ldv, opts)?;
        if let Some(s) = out.smoothed.take() {
            out.nav = s;
        }
        let secs = t.elapsed().as_secs_f64();
        common::write_nav(&a.out, &out, &meta, origin)?;
        let counts = common::NavCounts::of(&out);
        (out, counts, secs)
    } else {
        // Written while navigating, on a second thread (`common::NavFileSink`): the same
        // bytes; the time is then that of both.
        let (out, counts) = common::write_atomically(&a.out, |tmp| {
            let mut sink = common::NavFileSink::start(tmp, mode, &meta, origin)?;
            let out = navigate_filtered(cfg, &rec.imu, &rec.ldv, opts, &mut sink);
            let counts = sink.finish()?;
            Ok((out?, counts))
        })?;
        (out, counts, t.elapsed().as_secs_f64())
    };
    if let Some(v) = &vertical {
        eprintln!("ldvnav: pure SINS: {v}");
    }
    for e in out.errors.iter().take(10) {
        eprintln!("ldvnav: rejected: {}", ldvnav_fusion::Chain(e));
    }
    if out.counters.internal_errors > 0 {
        eprintln!(
            "ldvnav: {} internal errors (results the pipeline holds impossible: a bug to report)",
            out.counters.internal_errors
        );
    }
    // IMU gaps (lost increments; a damaged chunk's among them) by the rule every consumer
    // applies, and the solutions the navigation flagged for them while it bridged them.
    let (gaps, gap_ns) = ldvnav_fusion::gap::stream_gaps(&rec.imu, cfg.imu.rate_hz);
    let gap_s = gap_ns as f64 * 1e-9;
    let bad_chunks = rec.stats.bad_chunks;
    let gap_solutions = counts.imu_gap_solutions;
    if gaps > 0 || bad_chunks > 0 {
        eprintln!(
            "ldvnav: {gaps} IMU gaps, {gap_s:.3} s in all ({bad_chunks} damaged chunks skipped \
             by the reader): bridged, {gap_solutions} solutions flagged IMU_GAP"
        );
    }
    if a.json {
        println!(
            "{}",
            serde_json::json!({
                "out": a.out.display().to_string(),
                "mode": mode.name(),
                "nav_solutions": counts.nav,
                "filter_updates": counts.status,
                "rejected_samples": out.errors.len(),
                "imu_gaps": gaps,
                "imu_gap_s": gap_s,
                "imu_gap_solutions": gap_solutions,
                "damaged_chunks": bad_chunks,
                "vertical_channel": vertical,
                "seconds": secs,
            })
        );
    } else {
        eprintln!(
            "{}: {} solutions, {} filter updates, {} rejected samples, {gaps} IMU gaps \
             ({gap_s:.3} s), {secs:.1} s",
            a.out.display(),
            counts.nav,
            counts.status,
            out.errors.len()
        );
    }
    Ok(())
}
