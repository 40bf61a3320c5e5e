//! `ldvnav export`: a navigation MCAP → outside formats (docs/formats.md).
//! - `kf-gins-nav`: KF-GINS's navigation result text, one row per solution: GPS week, seconds
//!   of week, latitude [deg], longitude [deg], ellipsoidal height [m], velocity north, east,
//!   down [m/s], roll, pitch, yaw [deg], so KF-GINS's own tools compare with it.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use ldvnav_samples::NavSolution;

use crate::common::{self, meta};

/// Output format.
#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
pub enum ExportFormat {
    /// KF-GINS navigation result: week, sow, lat, lon, h, vN, vE, vD, roll, pitch, yaw.
    KfGinsNav,
}

/// Arguments of `ldvnav export`.
#[derive(Args)]
pub struct ExportArgs {
    /// Output format.
    #[arg(long, value_enum)]
    format: ExportFormat,
    /// Navigation MCAP (`ldvnav run --out`).
    #[arg(long)]
    input: PathBuf,
    /// Output text file.
    #[arg(long)]
    out: PathBuf,
    /// Seconds of week of the recording's t = 0 (default: the `epoch_s` of the imported
    /// recording the run names, else 0).
    #[arg(long)]
    epoch_sow_s: Option<f64>,
    /// GPS week written in the first column.
    #[arg(long, default_value_t = 0)]
    gps_week: u32,
}

/// `ldvnav export`.
pub fn main(a: ExportArgs) -> Result<()> {
    common::refuse_overwriting_input(&a.out, &[a.input.as_path()])?;
    let rec = ldvnav_record::read_all(&a.input)
        .with_context(|| format!("reading {}", a.input.display()))?;
    common::report_read_problems(&rec);
    if rec.nav.is_empty() {
        bail!(
            "{}: no navigation solutions (/nav/solution): export needs the output of `ldvnav run`",
            a.input.display()
        );
    }
    let epoch = match a.epoch_sow_s {
        Some(e) => e,
        None => epoch_of_run(&rec),
    };
    let text = kf_gins_nav(&rec.nav, a.gps_week, epoch);
    let tmp = a.out.with_extension("tmp-export");
    let mut f =
        std::fs::File::create(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
    f.write_all(text.as_bytes())?;
    f.sync_all()?;
    std::fs::rename(&tmp, &a.out)?;
    eprintln!(
        "{}: {} solutions (week {}, t = 0 at {} s of week)",
        a.out.display(),
        rec.nav.len(),
        a.gps_week,
        epoch
    );
    Ok(())
}

/// The import epoch of the recording a run names (`ldvnav.run` → `input` → `ldvnav.import`
/// → `epoch_s`), or 0.
fn epoch_of_run(rec: &ldvnav_record::Recording) -> f64 {
    let Some(input) = rec.metadata.get(meta::RUN).and_then(|m| m.get("input")) else {
        return 0.0;
    };
    let Ok(src) = ldvnav_record::read_all(Path::new(input)) else {
        return 0.0;
    };
    src.metadata
        .get(crate::import::IMPORT_META)
        .and_then(|m| m.get("epoch_s"))
        .and_then(|s| s.parse().ok())
        .unwrap_or(0.0)
}

/// KF-GINS navigation rows. Our ENU velocity becomes N, E, D; roll (about forward) and pitch
/// (about right, nose up) are KF-GINS's; yaw is the heading, clockwise from north, in
/// (−180, 180] as KF-GINS writes it.
pub fn kf_gins_nav(nav: &[NavSolution], week: u32, epoch_sow_s: f64) -> String {
    let mut s = String::with_capacity(nav.len() * 160);
    for n in nav {
        let sow = epoch_sow_s + n.t_ns as f64 * 1e-9;
        let v = n.vel_enu_m_per_s;
        let mut yaw = n.heading_rad.to_degrees();
        if yaw > 180.0 {
            yaw -= 360.0;
        }
        s.push_str(&format!(
            "{week:4} {sow:14.6} {:16.11} {:16.11} {:12.5} {:12.6} {:12.6} {:12.6} {:14.9} {:14.9} {:14.9}\n",
            n.lat_rad.to_degrees(),
            n.lon_rad.to_degrees(),
            n.height_m,
            v[1],
            v[0],
            -v[2],
            n.roll_rad.to_degrees(),
            n.pitch_rad.to_degrees(),
            yaw,
        ));
    }
    s
}
