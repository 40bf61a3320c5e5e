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
    /// Seconds of week of the recording's t = 0. Default: from the recording's time origin
    /// (its calendar: GPS time = UTC + 18 s); for a run of a KF-GINS import made without
    /// `--gps-week`, the import's `epoch_s` (the input's own seconds of week).
    #[arg(long)]
    epoch_sow_s: Option<f64>,
    /// GPS week of the recording's t = 0 (default: from the time origin, as the seconds of
    /// week; 0 where the origin was assumed). Rows after a week's end go on in the next week.
    #[arg(long)]
    gps_week: Option<u32>,
}

/// GPS week and seconds of week of a Unix instant (GPS − UTC = 18 s, the leap seconds since
/// 1980 as of 2017; no leap second has been added since).
pub fn gps_week_sow(unix_ns: u64) -> (u32, f64) {
    // The Unix instant in f64 seconds keeps 0.2 µs at 2026: below the format's 1 µs.
    let gps_s =
        unix_ns as f64 * 1e-9 - crate::import::GPS_EPOCH_UNIX_S + crate::import::GPS_MINUS_UTC_S;
    let week = (gps_s / crate::import::GPS_WEEK_S).floor().max(0.0);
    (week as u32, gps_s - week * crate::import::GPS_WEEK_S)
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
    let (week0, sow0) = match import_epoch_of_run(&rec) {
        // No calendar: the input's own seconds, week unknown.
        Some(e) => (0, e),
        None => match rec.time_origin_unix_ns() {
            0 => (0, 0.0),
            t => gps_week_sow(t),
        },
    };
    let (week, epoch) = (a.gps_week.unwrap_or(week0), a.epoch_sow_s.unwrap_or(sow0));
    let text = kf_gins_nav(&rec.nav, week, epoch);
    common::write_atomically(&a.out, |tmp| {
        let mut f = std::fs::File::create(tmp)
            .with_context(|| format!("cannot create {}", tmp.display()))?;
        f.write_all(text.as_bytes())
            .with_context(|| format!("writing {}", tmp.display()))?;
        if f.metadata().is_ok_and(|m| m.is_file()) {
            f.sync_all()?;
        }
        Ok(())
    })?;
    eprintln!(
        "{}: {} solutions (week {}, t = 0 at {} s of week)",
        a.out.display(),
        rec.nav.len(),
        week,
        epoch
    );
    Ok(())
}

/// The import epoch (`epoch_s`) of the recording a run names (`ldvnav.run` → `input` →
/// `ldvnav.import`), when that import had no calendar (its time origin was assumed): the
/// input's own seconds are then the only true time.
fn import_epoch_of_run(rec: &ldvnav_record::Recording) -> Option<f64> {
    let input = rec.metadata.get(meta::RUN)?.get("input")?;
    let src = ldvnav_record::read_all(Path::new(input)).ok()?;
    let info = src.metadata.get(crate::import::IMPORT_META)?;
    if info.get(crate::import::TIME_ORIGIN_KEY).map(String::as_str)
        != Some(crate::import::TIME_ORIGIN_ASSUMED)
    {
        return None;
    }
    info.get("epoch_s")?.parse().ok()
}

/// KF-GINS navigation rows. Our ENU velocity becomes N, E, D; roll (about forward) and pitch
/// (about right, nose up) are KF-GINS's; yaw is the heading, clockwise from north, in
/// (−180, 180] as KF-GINS writes it.
pub fn kf_gins_nav(nav: &[NavSolution], week: u32, epoch_sow_s: f64) -> String {
    let mut s = String::with_capacity(nav.len() * 160);
    for n in nav {
        // Past the week's end the rows go on in the next week.
        let t = epoch_sow_s + n.t_ns as f64 * 1e-9;
        let weeks = (t / crate::import::GPS_WEEK_S).floor().max(0.0);
        let (week, sow) = (week + weeks as u32, t - weeks * crate::import::GPS_WEEK_S);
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The simulator's documented epoch, 2018-01-01T00:00:00Z, a Monday: GPS week 1982 began
    /// on Sunday 2017-12-31, so one day and the 18 leap seconds into it (an independent
    /// calendar fact, not this code's arithmetic).
    #[test]
    fn the_simulator_epoch_is_week_1982_day_1() {
        let (week, sow) = gps_week_sow(1_514_764_800_000_000_000);
        assert_eq!(week, 1982);
        assert!((sow - 86_418.0).abs() < 1e-6, "{sow}");
    }

    /// A row past the end of the week is written in the next week, from 0 s.
    #[test]
    fn rows_roll_over_into_the_next_week() {
        let n = NavSolution {
            t_ns: 1_000_000_000,
            ..NavSolution::default()
        };
        let text = kf_gins_nav(&[n], 2000, 604_799.5);
        let cols: Vec<f64> = text
            .split_whitespace()
            .map(|x| x.parse().unwrap())
            .collect();
        assert_eq!(cols[0], 2001.0);
        assert!((cols[1] - 0.5).abs() < 1e-6, "{}", cols[1]);
    }
}
