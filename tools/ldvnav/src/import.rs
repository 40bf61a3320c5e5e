//! `ldvnav import`: outside data sets → MCAP in the project layout, so `ldvnav run` and `eval`
//! take them like a simulator file. Formats (docs/formats.md):
//! - `kf-gins`: the KF-GINS IMU text file (time [s], Δθ x y z [rad], Δv x y z [m/s], body
//!   front-right-down), optionally with its GNSS file;
//! - `csv`: the ldvnav tagged CSV (`imu`, `ldv`, `gps`, `truth` rows).
//!
//! A bad row is skipped and counted with its file and line; the rest of the file is imported.
//! Times are put in order per stream after parsing (the longest increasing run of rows in file
//! order is kept), so one wrong stamp costs its own row, not the rest of the stream; an IMU row
//! after lost ones covers its own nominal interval, and the gap is reported and left visible in
//! the stamps and sequence numbers for the navigator to bridge.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use ldvnav_nav::attitude::{Euler, euler_to_quat, quat_to_array};
use ldvnav_nav::earth::Geodetic;
use ldvnav_record::{Writer, WriterOptions};
use ldvnav_samples::{
    GpsFix, ImuIncrement, LdvDoppler, TruthState, gps_status, imu_status, ldv_status,
};

use crate::common::{self, meta, start_entries};

/// Input format.
#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
pub enum Format {
    /// KF-GINS IMU text: time, Δθ xyz [rad], Δv xyz [m/s], front-right-down body frame.
    KfGins,
    /// The ldvnav tagged CSV (docs/formats.md).
    Csv,
}

/// Arguments of `ldvnav import`.
#[derive(Args)]
pub struct ImportArgs {
    /// Input format.
    #[arg(long, value_enum)]
    format: Format,
    /// Input file (KF-GINS IMU text, or the tagged CSV).
    #[arg(long)]
    input: PathBuf,
    /// KF-GINS only: its GNSS file (time, lat [deg], lon [deg], height [m], std N E D [m]).
    #[arg(long)]
    gnss: Option<PathBuf>,
    /// Start latitude [deg] for `ldvnav run` (default: first truth row, else first GPS fix).
    #[arg(long, requires_all = ["start_lon_deg", "start_height_m"])]
    start_lat_deg: Option<f64>,
    /// Start longitude [deg].
    #[arg(long, requires = "start_lat_deg")]
    start_lon_deg: Option<f64>,
    /// Start ellipsoidal height [m].
    #[arg(long, requires = "start_lat_deg")]
    start_height_m: Option<f64>,
    /// The input times are GPS seconds of this GPS week (KF-GINS files are): the recording's
    /// calendar is then the drive's own (docs/formats.md, "Time").
    #[arg(long, conflicts_with = "time_origin_unix_s")]
    gps_week: Option<u32>,
    /// The Unix time [s] of input time 0 (default: input times ≥ 1e9 s are Unix time itself,
    /// smaller ones count from 2018-01-01T00:00:00Z, the project's documented epoch).
    #[arg(long)]
    time_origin_unix_s: Option<f64>,
    /// Output MCAP file.
    #[arg(long)]
    out: PathBuf,
    /// Print a JSON summary on stdout.
    #[arg(long)]
    json: bool,
}

/// Metadata record describing the import (format, source, epoch, counts).
pub const IMPORT_META: &str = "ldvnav.import";
/// Rejected rows printed before the rest are only counted.
const SHOWN_REJECTS: usize = 10;

/// A sample with its input time, before the run epoch is known, and where it came from.
struct Timed<T> {
    t_s: f64,
    /// Index into [`Parsed::files`] and 1-based line number.
    file: usize,
    line: usize,
    sample: T,
}

/// A rejected row: where, and why (the message starts with `FILE:LINE: `).
struct Rejected {
    file: usize,
    line: usize,
    why: String,
}

/// Everything parsed from the inputs.
#[derive(Default)]
struct Parsed {
    imu: Vec<Timed<ImuIncrement>>,
    ldv: Vec<Timed<LdvDoppler>>,
    gps: Vec<Timed<GpsFix>>,
    truth: Vec<Timed<TruthState>>,
    /// Every rejected row.
    rejected: Vec<Rejected>,
    /// The input files, as named on the command line.
    files: Vec<String>,
    rows: u64,
}

impl Parsed {
    fn reject(&mut self, file: usize, line: usize, why: String) {
        self.rejected.push(Rejected { file, line, why });
    }
}

/// One input line split into fields, with where it came from for error messages.
struct Line<'a> {
    file: &'a str,
    file_index: usize,
    number: usize,
    fields: Vec<&'a str>,
}

impl Line<'_> {
    fn at(&self) -> String {
        format!("{}:{}", self.file, self.number)
    }

    fn expect_len(&self, n: usize, what: &str) -> Result<(), String> {
        if self.fields.len() == n {
            Ok(())
        } else {
            Err(format!(
                "{}: {what} needs {n} fields, found {}",
                self.at(),
                self.fields.len()
            ))
        }
    }

    /// Field `i` as a finite number; `name` is the column name for the message.
    fn num(&self, i: usize, name: &str) -> Result<f64, String> {
        let raw = self.fields.get(i).copied().unwrap_or("").trim();
        match raw.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => Err(format!(
                "{}: column {} ({name}) is `{raw}`, not a finite number",
                self.at(),
                i + 1
            )),
        }
    }

    /// Field `i` as a number, or `None` when empty.
    fn opt_num(&self, i: usize, name: &str) -> Result<Option<f64>, String> {
        if self.fields.get(i).is_none_or(|f| f.trim().is_empty()) {
            Ok(None)
        } else {
            self.num(i, name).map(Some)
        }
    }

    fn flag(&self, i: usize, name: &str) -> Result<bool, String> {
        match self.fields.get(i).map(|f| f.trim()) {
            Some("1") => Ok(true),
            Some("0") => Ok(false),
            other => Err(format!(
                "{}: column {} ({name}) is `{}`, expected 0 or 1",
                self.at(),
                i + 1,
                other.unwrap_or("")
            )),
        }
    }
}

/// Non-empty, non-comment lines of a text file, split on commas or whitespace. A line that is
/// not UTF-8 (a Latin-1 `°` from a spreadsheet export, say) is an error of that line only.
fn lines<'a>(
    file: &'a str,
    file_index: usize,
    text: &'a [u8],
    comma: bool,
) -> impl Iterator<Item = Result<Line<'a>, (usize, String)>> + 'a {
    text.split(|b| *b == b'\n')
        .enumerate()
        .filter_map(move |(i, raw)| {
            let number = i + 1;
            let l = match std::str::from_utf8(raw) {
                // A spreadsheet's UTF-8 export starts with a byte-order mark: not a field.
                Ok(l) if i == 0 => l.trim_start_matches('\u{feff}').trim(),
                Ok(l) => l.trim(),
                Err(e) => {
                    let at = e.valid_up_to();
                    return Some(Err((
                        number,
                        format!(
                            "{file}:{number}: not UTF-8 text (byte 0x{:02X} at column {}); \
                             save the file as UTF-8",
                            raw[at],
                            at + 1
                        ),
                    )));
                }
            };
            if l.is_empty() || l.starts_with('#') || l.starts_with('%') {
                return None;
            }
            let fields = if comma {
                // A spreadsheet quotes fields ("imu","0.005",…): the quotes are not the value.
                l.split(',').map(|f| unquote(f.trim())).collect()
            } else {
                l.split(|c: char| c.is_whitespace() || c == ',')
                    .filter(|f| !f.is_empty())
                    .collect()
            };
            Some(Ok(Line {
                file,
                file_index,
                number,
                fields,
            }))
        })
}

/// A field without the double quotes around it (none of the format's fields contains a comma
/// or a quote, so no escapes are needed).
fn unquote(f: &str) -> &str {
    f.strip_prefix('"')
        .and_then(|g| g.strip_suffix('"'))
        .map_or(f, str::trim)
}

/// Largest |time| accepted [s]: Unix and GNSS times are ~2e9 s, where a double still resolves
/// 0.2 µs; at 1e10 s it resolves 2 µs, beyond that the IMU intervals would be noise.
const MAX_ABS_TIME_S: f64 = 1e10;

/// Appends `sample` at `t_s` to its stream (ordering is [`keep_in_order`]'s job).
fn push<T>(v: &mut Vec<Timed<T>>, line: &Line, t_s: f64, sample: T) -> Result<(), String> {
    if t_s.abs() > MAX_ABS_TIME_S {
        return Err(format!(
            "{}: time {t_s} s is beyond ±{MAX_ABS_TIME_S:e} s (times are seconds: Unix, GNSS \
             or from the start)",
            line.at()
        ));
    }
    v.push(Timed {
        t_s,
        file: line.file_index,
        line: line.number,
        sample,
    });
    Ok(())
}

/// Latitude, longitude [deg] and height [m] of a position row, checked.
fn position(line: &Line, cols: &[&str], first: usize) -> Result<(f64, f64, f64), String> {
    let lat = line.num(first, cols[first])?;
    let lon = line.num(first + 1, cols[first + 1])?;
    let h = line.num(first + 2, cols[first + 2])?;
    if !(-90.0..=90.0).contains(&lat) {
        return Err(format!(
            "{}: latitude {lat}° is outside [−90°, 90°]",
            line.at()
        ));
    }
    if !(-180.0..=360.0).contains(&lon) {
        return Err(format!(
            "{}: longitude {lon}° is outside [−180°, 360°]",
            line.at()
        ));
    }
    if !(MIN_HEIGHT_M..=MAX_HEIGHT_M).contains(&h) {
        return Err(format!(
            "{}: height {h} m is outside [{MIN_HEIGHT_M} m, {MAX_HEIGHT_M} m] (ellipsoidal \
             height of a land vehicle)",
            line.at()
        ));
    }
    // East longitudes past 180° (0–360° conventions) in the navigation's (−180°, 180°].
    Ok((lat, if lon > 180.0 { lon - 360.0 } else { lon }, h))
}

/// Ellipsoidal heights a land vehicle can have [m]: the Dead Sea shore is −430 m above sea
/// level, the geoid is within ±110 m of the ellipsoid; the highest roads are below 6 km.
const MIN_HEIGHT_M: f64 = -1000.0;
const MAX_HEIGHT_M: f64 = 10_000.0;

/// Longest gap inside one stream [s]. Beyond it the rows on the smaller side are taken as
/// wrong stamps (an hour of silence inside one drive's file is not a pause of the sensor).
const MAX_STREAM_GAP_S: f64 = 3600.0;

/// Keeps the rows of one stream whose times increase: the longest strictly increasing run in
/// file order (the earlier of equal stamps), then, if that run has gaps longer than
/// [`MAX_STREAM_GAP_S`], its largest part. Every other row is rejected with the reason, so one
/// outlier stamp (`imu,1e9,…` in the middle of a drive) costs that row only.
fn keep_in_order<T>(
    rows: Vec<Timed<T>>,
    stream: &str,
    files: &[String],
) -> (Vec<Timed<T>>, Vec<Rejected>) {
    let n = rows.len();
    // Longest strictly increasing subsequence, found as the longest strictly decreasing one of
    // the rows taken from the end: tails[k] is the row with the latest time that starts
    // (in file order) an increasing run of length k + 1; on a tie the earlier row wins.
    let mut tails: Vec<usize> = Vec::new();
    let mut next: Vec<usize> = vec![usize::MAX; n];
    for j in (0..n).rev() {
        let t = rows[j].t_s;
        let k = tails.partition_point(|&i| rows[i].t_s > t);
        if k > 0 {
            next[j] = tails[k - 1];
        }
        if k == tails.len() {
            tails.push(j);
        } else {
            tails[k] = j;
        }
    }
    let mut keep = vec![false; n];
    let mut chain = Vec::with_capacity(tails.len());
    let mut j = tails.last().copied().unwrap_or(usize::MAX);
    while j != usize::MAX {
        chain.push(j);
        j = next[j];
    }
    // Split at long gaps and keep the largest part.
    let mut best = (0, 0);
    let mut start = 0;
    for i in 1..=chain.len() {
        if i == chain.len() || rows[chain[i]].t_s - rows[chain[i - 1]].t_s > MAX_STREAM_GAP_S {
            if i - start > best.1 - best.0 {
                best = (start, i);
            }
            start = i;
        }
    }
    for &i in &chain[best.0..best.1] {
        keep[i] = true;
    }
    let times: Vec<f64> = rows.iter().map(|r| r.t_s).collect();
    let kept_chain = &chain[best.0..best.1];
    let mut kept = Vec::with_capacity(kept_chain.len());
    let mut rejected = Vec::new();
    let mut prev_kept: Option<f64> = None;
    let mut upcoming = kept_chain.iter().copied().peekable();
    for (i, r) in rows.into_iter().enumerate() {
        while upcoming.peek().is_some_and(|&k| k <= i) {
            upcoming.next();
        }
        if keep[i] {
            prev_kept = Some(r.t_s);
            kept.push(r);
            continue;
        }
        let at = format!("{}:{}", files[r.file], r.line);
        let t = r.t_s;
        let why = match (prev_kept, upcoming.peek().map(|&k| times[k])) {
            (Some(p), _) if t <= p => {
                format!("{at}: time {t} s does not increase (previous {p} s)")
            }
            (_, Some(after)) if t >= after => format!(
                "{at}: time {t} s is out of order: the {stream} stream goes on at {after} s after it"
            ),
            _ => format!(
                "{at}: time {t} s is more than {MAX_STREAM_GAP_S} s away from the rest of the \
                 {stream} stream: taken as a wrong stamp"
            ),
        };
        rejected.push(Rejected {
            file: r.file,
            line: r.line,
            why,
        });
    }
    (kept, rejected)
}
/// KF-GINS IMU body axes are front-right-down; ours are right-forward-up (ARCHITECTURE.md):
/// x_ours = y_frd, y_ours = x_frd, z_ours = −z_frd (a proper rotation, determinant +1).
fn frd_to_rfu(v: [f64; 3]) -> [f64; 3] {
    [v[1], v[0], -v[2]]
}

fn imu_sample(dtheta_rad: [f64; 3], dv_m_per_s: [f64; 3]) -> ImuIncrement {
    ImuIncrement {
        dtheta_rad,
        dv_m_per_s,
        status: imu_status::GYRO_VALID | imu_status::ACCEL_VALID,
        ..ImuIncrement::default()
    }
}

/// Runs `row` on every data line of `text` (file `file`), rejecting what it refuses.
fn parse_lines(
    p: &mut Parsed,
    file: &str,
    text: &[u8],
    comma: bool,
    mut row: impl FnMut(&mut Parsed, &Line) -> Result<(), String>,
) {
    let index = p.files.len();
    p.files.push(file.to_string());
    for line in lines(file, index, text, comma) {
        match line {
            Ok(line) => {
                if !line
                    .fields
                    .first()
                    .is_some_and(|f| f.eq_ignore_ascii_case("stream"))
                {
                    p.rows += 1;
                }
                if let Err(e) = row(p, &line) {
                    p.reject(index, line.number, e);
                }
            }
            Err((number, e)) => {
                p.rows += 1;
                p.reject(index, number, e);
            }
        }
    }
}

/// A standard deviation column: finite and > 0 (a zero σ would make a filter's measurement
/// covariance singular).
fn sigma(line: &Line, i: usize, name: &str) -> Result<f64, String> {
    let v = line.num(i, name)?;
    if v > 0.0 {
        Ok(v)
    } else {
        Err(format!(
            "{}: column {} ({name}) is {v}, a standard deviation must be > 0",
            line.at(),
            i + 1
        ))
    }
}

fn parse_kf_gins_imu(p: &mut Parsed, file: &str, text: &[u8]) {
    parse_lines(p, file, text, false, |p, line| {
        line.expect_len(7, "a KF-GINS IMU row (time, dθ xyz, dv xyz)")?;
        let n = |i, name| line.num(i, name);
        let dtheta = [n(1, "dθx")?, n(2, "dθy")?, n(3, "dθz")?];
        let dv = [n(4, "dvx")?, n(5, "dvy")?, n(6, "dvz")?];
        let s = imu_sample(frd_to_rfu(dtheta), frd_to_rfu(dv));
        push(&mut p.imu, line, n(0, "time")?, s)
    });
}

/// Columns of a KF-GINS GNSS row.
const KF_GINS_GNSS: &[&str] = &[
    "time", "lat_deg", "lon_deg", "height_m", "std_n_m", "std_e_m", "std_d_m",
];

fn parse_kf_gins_gnss(p: &mut Parsed, file: &str, text: &[u8]) {
    parse_lines(p, file, text, false, |p, line| {
        line.expect_len(7, "a KF-GINS GNSS row (time, lat, lon, h, std N E D)")?;
        let c = KF_GINS_GNSS;
        let (lat, lon, h) = position(line, c, 1)?;
        let fix = GpsFix {
            lat_rad: lat.to_radians(),
            lon_rad: lon.to_radians(),
            height_m: h,
            // N, E, D standard deviations → E, N, U.
            pos_std_enu_m: [
                sigma(line, 5, c[5])?,
                sigma(line, 4, c[4])?,
                sigma(line, 6, c[6])?,
            ],
            status: gps_status::POSITION_VALID,
            ..GpsFix::default()
        };
        push(&mut p.gps, line, line.num(0, c[0])?, fix)
    });
}

/// Column lists of the tagged CSV, tag first; the docs and the parser share them.
pub const CSV_IMU: &[&str] = &[
    "imu",
    "t_s",
    "dtheta_x_rad",
    "dtheta_y_rad",
    "dtheta_z_rad",
    "dv_x_m_per_s",
    "dv_y_m_per_s",
    "dv_z_m_per_s",
];
/// `ldv` row columns.
pub const CSV_LDV: &[&str] = &[
    "ldv",
    "t_s",
    "doppler_fwd_hz",
    "doppler_bwd_hz",
    "fwd_valid",
    "bwd_valid",
];
/// `gps` row columns.
pub const CSV_GPS: &[&str] = &[
    "gps",
    "t_s",
    "lat_deg",
    "lon_deg",
    "height_m",
    "vel_e_m_per_s",
    "vel_n_m_per_s",
    "vel_u_m_per_s",
    "std_e_m",
    "std_n_m",
    "std_u_m",
    "num_sats",
];
/// `truth` row columns.
pub const CSV_TRUTH: &[&str] = &[
    "truth",
    "t_s",
    "lat_deg",
    "lon_deg",
    "height_m",
    "vel_e_m_per_s",
    "vel_n_m_per_s",
    "vel_u_m_per_s",
    "roll_deg",
    "pitch_deg",
    "heading_deg",
    "distance_m",
];

fn csv_row(p: &mut Parsed, line: &Line) -> Result<(), String> {
    let n = |i: usize, cols: &[&str]| line.num(i, cols[i]);
    // Tags in any case (`IMU`, `Gps`): a hand-edited file's capitals are no error.
    let tag = line
        .fields
        .first()
        .copied()
        .unwrap_or("")
        .to_ascii_lowercase();
    match tag.as_str() {
        "imu" => {
            let c = CSV_IMU;
            line.expect_len(c.len(), "an imu row")?;
            let s = imu_sample(
                [n(2, c)?, n(3, c)?, n(4, c)?],
                [n(5, c)?, n(6, c)?, n(7, c)?],
            );
            push(&mut p.imu, line, n(1, c)?, s)
        }
        "ldv" => {
            let c = CSV_LDV;
            line.expect_len(c.len(), "an ldv row")?;
            let mut status = 0;
            if line.flag(4, c[4])? {
                status |= ldv_status::FWD_VALID;
            }
            if line.flag(5, c[5])? {
                status |= ldv_status::BWD_VALID;
            }
            let s = LdvDoppler {
                doppler_fwd_hz: n(2, c)?,
                doppler_bwd_hz: n(3, c)?,
                status,
                ..LdvDoppler::default()
            };
            push(&mut p.ldv, line, n(1, c)?, s)
        }
        "gps" => {
            let c = CSV_GPS;
            line.expect_len(c.len(), "a gps row")?;
            let vel = [
                line.opt_num(5, c[5])?,
                line.opt_num(6, c[6])?,
                line.opt_num(7, c[7])?,
            ];
            let mut status = gps_status::POSITION_VALID;
            let vel_enu_m_per_s = match vel {
                [Some(e), Some(nn), Some(u)] => {
                    status |= gps_status::VELOCITY_VALID;
                    [e, nn, u]
                }
                [None, None, None] => [0.0; 3],
                _ => return Err(format!("{}: give all three velocities or none", line.at())),
            };
            let sats = n(11, c)?;
            if sats < 0.0 || sats.fract() != 0.0 || sats > f64::from(u32::MAX) {
                return Err(format!("{}: num_sats `{sats}` is not a count", line.at()));
            }
            let (lat, lon, h) = position(line, c, 2)?;
            let s = GpsFix {
                lat_rad: lat.to_radians(),
                lon_rad: lon.to_radians(),
                height_m: h,
                vel_enu_m_per_s,
                pos_std_enu_m: [
                    sigma(line, 8, c[8])?,
                    sigma(line, 9, c[9])?,
                    sigma(line, 10, c[10])?,
                ],
                status,
                num_sats: sats as u32,
                ..GpsFix::default()
            };
            push(&mut p.gps, line, n(1, c)?, s)
        }
        "truth" => {
            let c = CSV_TRUTH;
            line.expect_len(c.len(), "a truth row")?;
            let e = Euler::from_heading(
                n(9, c)?.to_radians(),
                n(8, c)?.to_radians(),
                n(10, c)?.to_radians(),
            );
            let (lat, lon, h) = position(line, c, 2)?;
            let s = TruthState {
                lat_rad: lat.to_radians(),
                lon_rad: lon.to_radians(),
                height_m: h,
                vel_enu_m_per_s: [n(5, c)?, n(6, c)?, n(7, c)?],
                q_nb: quat_to_array(&euler_to_quat(&e)),
                // Not in the CSV: angular rate and specific force stay NaN (unknown), which no
                // consumer of imported truth reads.
                omega_ib_b_rad_per_s: [f64::NAN; 3],
                f_b_m_per_s2: [f64::NAN; 3],
                distance_m: line.opt_num(11, c[11])?.unwrap_or(f64::NAN),
                ..TruthState::default()
            };
            push(&mut p.truth, line, n(1, c)?, s)
        }
        // A header row naming the columns.
        "stream" => Ok(()),
        other => Err(format!(
            "{}: unknown row tag `{other}` (expected imu, ldv, gps or truth)",
            line.at()
        )),
    }
}

fn parse_csv(p: &mut Parsed, file: &str, text: &[u8]) {
    parse_lines(p, file, text, true, csv_row);
}

/// Distance along the ground track where the CSV left it empty: trapezoidal integration of
/// the horizontal speed, continuing from the last given value.
fn fill_distance(truth: &mut [Timed<TruthState>]) {
    let mut prev: Option<(f64, f64, f64)> = None; // (t_s, speed, distance)
    for row in truth.iter_mut() {
        let v = row.sample.vel_enu_m_per_s;
        let speed = v[0].hypot(v[1]);
        let d = match (row.sample.distance_m.is_nan(), prev) {
            (false, _) => row.sample.distance_m,
            (true, None) => 0.0,
            (true, Some((t0, s0, d0))) => d0 + 0.5 * (s0 + speed) * (row.t_s - t0),
        };
        row.sample.distance_m = d;
        prev = Some((row.t_s, speed, d));
    }
}

/// GPS time 0 (1980-01-06T00:00:00Z) as Unix time [s].
pub const GPS_EPOCH_UNIX_S: f64 = 315_964_800.0;
/// GPS time − UTC since 2017-01-01 [s] (the leap seconds GPS time does not have).
pub const GPS_MINUS_UTC_S: f64 = 18.0;
/// Seconds in a GPS week.
pub const GPS_WEEK_S: f64 = 604_800.0;
/// Key of the import metadata saying how the time origin was found.
pub const TIME_ORIGIN_KEY: &str = "time_origin";
/// Its value when no calendar was given (input times are not Unix, no week, no origin).
pub const TIME_ORIGIN_ASSUMED: &str = "assumed";

/// The recording's time origin [Unix ns]: the Unix instant of its sensor time 0, which is input
/// time `epoch_s` (the earliest instant in the data).
fn time_origin_unix_ns(
    epoch_s: f64,
    gps_week: Option<u32>,
    origin_unix_s: Option<f64>,
) -> Result<u64> {
    let unix_s = match (gps_week, origin_unix_s) {
        (Some(w), _) => GPS_EPOCH_UNIX_S + f64::from(w) * GPS_WEEK_S - GPS_MINUS_UTC_S + epoch_s,
        (None, Some(o)) => o + epoch_s,
        (None, None) if epoch_s >= 1e9 => epoch_s,
        (None, None) => ldvnav_record::DEFAULT_TIME_ORIGIN_UNIX_NS as f64 * 1e-9 + epoch_s,
    };
    if !(unix_s.is_finite() && (0.0..=4.0e9).contains(&unix_s)) {
        bail!(
            "the recording's start {unix_s} s (Unix) is outside 1970..2096: check --gps-week / \
             --time-origin-unix-s"
        );
    }
    Ok((unix_s * 1e9).round() as u64)
}

/// Nanoseconds since the run epoch `t0_s`.
fn to_ns(t_s: f64, t0_s: f64) -> u64 {
    ((t_s - t0_s) * 1e9).round().max(0.0) as u64
}

/// Imported samples in the project's time base, with the epoch that was chosen.
struct Streams {
    imu: Vec<ImuIncrement>,
    ldv: Vec<LdvDoppler>,
    gps: Vec<GpsFix>,
    truth: Vec<TruthState>,
    epoch_s: f64,
    /// What the import found about the data's timing, for the report.
    timing: Timing,
}

/// Timing facts of the imported streams (reported on stderr, in `--json` and the metadata).
#[derive(Default, serde::Serialize)]
struct Timing {
    /// Nominal IMU interval (median row spacing) [s].
    imu_interval_s: Option<f64>,
    /// IMU gaps: spacings over 1.5 nominal intervals, i.e. lost rows.
    imu_gaps: usize,
    /// Rows the gaps stand for (spacing / nominal − 1, rounded, summed).
    imu_lost_rows: u64,
    /// Longest IMU gap [s] and where it ends (input time) [s].
    imu_longest_gap_s: f64,
    imu_longest_gap_at_s: f64,
    /// Rows per second of each stream (median spacing).
    ldv_rate_hz: Option<f64>,
    gps_rate_hz: Option<f64>,
    truth_rate_hz: Option<f64>,
    /// LDV stamps that fall between IMU stamps (not on an IMU tick).
    ldv_off_imu_ticks: usize,
}

/// A spacing beyond this many nominal intervals is a gap of lost rows, not clock jitter.
const IMU_GAP_INTERVALS: f64 = 1.5;

/// Median spacing of a stream's times [s] (None with fewer than two rows).
fn median_spacing<T>(rows: &[Timed<T>]) -> Option<f64> {
    let mut d: Vec<f64> = rows.windows(2).map(|w| w[1].t_s - w[0].t_s).collect();
    if d.is_empty() {
        return None;
    }
    d.sort_by(f64::total_cmp);
    Some(d[d.len() / 2])
}

/// Sets times, sequence numbers and IMU intervals. The epoch (t_ns = 0) is the earliest
/// instant of the data: the first row of any stream, or the start of the first IMU interval.
/// An IMU row covers the interval since the previous row, except after a gap (a spacing over
/// [`IMU_GAP_INTERVALS`] nominal intervals): the rows in between were lost, so the row covers
/// one nominal interval, and its sequence number skips the lost rows — the gap stays visible to
/// the navigator, which must bridge it, instead of becoming one long increment (whose Δv would
/// lack the gravity reaction of the missing time: g·dt per lost row).
fn finish_streams(mut p: Parsed) -> Result<Streams> {
    fill_distance(&mut p.truth);
    let nominal = median_spacing(&p.imu);
    let mut timing = Timing {
        imu_interval_s: nominal,
        ldv_rate_hz: median_spacing(&p.ldv).map(|d| 1.0 / d),
        gps_rate_hz: median_spacing(&p.gps).map(|d| 1.0 / d),
        truth_rate_hz: median_spacing(&p.truth).map(|d| 1.0 / d),
        ..Timing::default()
    };
    // The first row's interval: the spacing to the second row, unless that is a gap.
    let first_interval_s = match (p.imu.as_slice(), nominal) {
        ([], _) => 0.0,
        ([a, b, ..], Some(d)) if b.t_s - a.t_s <= IMU_GAP_INTERVALS * d => b.t_s - a.t_s,
        (_, Some(d)) => d,
        _ => bail!("a single IMU row: its interval is unknown"),
    };
    let firsts = [
        p.imu.first().map(|r| r.t_s - first_interval_s),
        p.ldv.first().map(|r| r.t_s),
        p.gps.first().map(|r| r.t_s),
        p.truth.first().map(|r| r.t_s),
    ];
    let Some(epoch_s) = firsts.into_iter().flatten().reduce(f64::min) else {
        bail!("no sample could be imported");
    };
    let mut imu = Vec::with_capacity(p.imu.len());
    let nominal_s = nominal.unwrap_or(first_interval_s);
    let nominal_ns = (nominal_s * 1e9).round() as u64;
    let mut prev: Option<(f64, u64, u64)> = None; // (t_s, t_ns, seq)
    for r in &p.imu {
        let t_ns = to_ns(r.t_s, epoch_s);
        let (interval_ns, seq) = match prev {
            None => (t_ns - to_ns(r.t_s - first_interval_s, epoch_s), 0),
            Some((t0, t0_ns, seq0)) => {
                let dt = r.t_s - t0;
                if dt > IMU_GAP_INTERVALS * nominal_s {
                    let lost = ((dt / nominal_s).round() as u64).saturating_sub(1).max(1);
                    timing.imu_gaps += 1;
                    timing.imu_lost_rows += lost;
                    if dt > timing.imu_longest_gap_s {
                        timing.imu_longest_gap_s = dt;
                        timing.imu_longest_gap_at_s = r.t_s;
                    }
                    (nominal_ns, seq0 + lost + 1)
                } else {
                    (t_ns - t0_ns, seq0 + 1)
                }
            }
        };
        prev = Some((r.t_s, t_ns, seq));
        imu.push(ImuIncrement {
            t_ns,
            seq,
            interval_ns,
            ..r.sample
        });
    }
    macro_rules! stamp {
        ($v:expr) => {
            $v.iter()
                .enumerate()
                .map(|(i, r)| {
                    let mut s = r.sample;
                    s.t_ns = to_ns(r.t_s, epoch_s);
                    s.seq = i as u64;
                    s
                })
                .collect::<Vec<_>>()
        };
    }
    let ldv = stamp!(p.ldv);
    timing.ldv_off_imu_ticks = ldv
        .iter()
        .filter(|l| imu.binary_search_by_key(&l.t_ns, |i| i.t_ns).is_err())
        .count();
    Ok(Streams {
        imu,
        ldv,
        gps: stamp!(p.gps),
        truth: stamp!(p.truth),
        epoch_s,
        timing,
    })
}

/// Writes the streams in time order (truth, IMU, LDV, GPS at equal times, as the simulator).
fn write_streams(
    s: &Streams,
    out: &Path,
    metadata: &[(&str, BTreeMap<String, String>)],
    time_origin_unix_ns: u64,
) -> Result<u64> {
    let opts = WriterOptions {
        time_origin_unix_ns,
        ..WriterOptions::default()
    };
    let mut w = Writer::create(out, opts)?;
    for (name, entries) in metadata {
        w.write_metadata(name, entries)?;
    }
    let mut order: Vec<(u64, u8, usize)> = Vec::new();
    order.extend(s.truth.iter().enumerate().map(|(i, x)| (x.t_ns, 0, i)));
    order.extend(s.imu.iter().enumerate().map(|(i, x)| (x.t_ns, 1, i)));
    order.extend(s.ldv.iter().enumerate().map(|(i, x)| (x.t_ns, 2, i)));
    order.extend(s.gps.iter().enumerate().map(|(i, x)| (x.t_ns, 3, i)));
    order.sort_unstable();
    for &(_, stream, i) in &order {
        match stream {
            0 => w.write(&s.truth[i])?,
            1 => w.write(&s.imu[i])?,
            2 => w.write(&s.ldv[i])?,
            _ => w.write(&s.gps[i])?,
        }
    }
    w.finish()?;
    Ok(order.len() as u64)
}

/// The bytes of an input file; a directory or an unreadable path is named as such.
fn read_input(p: &Path) -> Result<Vec<u8>> {
    let meta = std::fs::metadata(p).with_context(|| format!("cannot open {}", p.display()))?;
    if meta.is_dir() {
        bail!("{} is a directory, not a data file", p.display());
    }
    std::fs::read(p).with_context(|| format!("reading {}", p.display()))
}

/// Puts every stream in time order ([`keep_in_order`]) and sorts the rejections by file and
/// line.
fn order_streams(p: &mut Parsed) {
    let files = p.files.clone();
    let mut rejected = std::mem::take(&mut p.rejected);
    macro_rules! order {
        ($field:ident, $name:expr) => {{
            let (kept, mut r) = keep_in_order(std::mem::take(&mut p.$field), $name, &files);
            p.$field = kept;
            rejected.append(&mut r);
        }};
    }
    order!(imu, "imu");
    order!(ldv, "ldv");
    order!(gps, "gps");
    order!(truth, "truth");
    rejected.sort_by_key(|r| (r.file, r.line));
    p.rejected = rejected;
}

/// Time span [s] of a stream in input time.
fn span<T>(rows: &[Timed<T>]) -> Option<(f64, f64)> {
    Some((rows.first()?.t_s, rows.last()?.t_s))
}

/// Problems of the imported streams as a whole (each a warning line; the import goes on).
fn stream_warnings(p: &Parsed) -> Vec<String> {
    let mut w = Vec::new();
    let imu = span(&p.imu);
    if imu.is_none() {
        w.push("no IMU rows: `ldvnav run` cannot navigate this recording".to_string());
    }
    for (name, s) in [
        ("ldv", span(&p.ldv)),
        ("gps", span(&p.gps)),
        ("truth", span(&p.truth)),
    ] {
        if let (Some((i0, i1)), Some((s0, s1))) = (imu, s)
            && (s1 < i0 || s0 > i1)
        {
            w.push(format!(
                "the {name} rows ([{s0}, {s1}] s) do not overlap the IMU's ([{i0}, {i1}] s): \
                 different time bases?"
            ));
        }
    }
    w
}

/// `ldvnav import`.
pub fn main(a: ImportArgs) -> Result<()> {
    let mut inputs = vec![a.input.as_path()];
    inputs.extend(a.gnss.as_deref());
    common::refuse_overwriting_input(&a.out, &inputs)?;
    let input = a.input.display().to_string();
    let mut parsed = Parsed::default();
    match a.format {
        Format::KfGins => {
            parse_kf_gins_imu(&mut parsed, &input, &read_input(&a.input)?);
            if let Some(g) = &a.gnss {
                parse_kf_gins_gnss(&mut parsed, &g.display().to_string(), &read_input(g)?);
            }
        }
        Format::Csv => {
            if a.gnss.is_some() {
                bail!("--gnss belongs to --format kf-gins; a CSV carries gps rows itself");
            }
            parse_csv(&mut parsed, &input, &read_input(&a.input)?);
        }
    }
    order_streams(&mut parsed);
    let rejected: Vec<String> = std::mem::take(&mut parsed.rejected)
        .into_iter()
        .map(|r| r.why)
        .collect();
    let rows = parsed.rows;
    for e in rejected.iter().take(SHOWN_REJECTS) {
        eprintln!("ldvnav: import: skipped {e}");
    }
    if rejected.len() > SHOWN_REJECTS {
        eprintln!(
            "ldvnav: import: … and {} more rows skipped",
            rejected.len() - SHOWN_REJECTS
        );
    }
    if rows == 0 {
        bail!("{input}: no data rows (only blank, comment or header lines)");
    }
    if rejected.len() as u64 == rows {
        bail!(
            "{input}: every one of its {rows} rows was rejected (the first: {}); nothing imported",
            rejected.first().map_or("?", String::as_str)
        );
    }
    let warnings = stream_warnings(&parsed);
    for w in &warnings {
        eprintln!("ldvnav: import: warning: {w}");
    }
    let start = match (a.start_lat_deg, a.start_lon_deg, a.start_height_m) {
        (Some(lat), Some(lon), Some(h)) => Some(Geodetic::from_deg(lat, lon, h)),
        _ => parsed
            .truth
            .first()
            .map(|t| (t.sample.lat_rad, t.sample.lon_rad, t.sample.height_m))
            .or_else(|| {
                parsed
                    .gps
                    .first()
                    .map(|g| (g.sample.lat_rad, g.sample.lon_rad, g.sample.height_m))
            })
            .map(|(lat_rad, lon_rad, height_m)| Geodetic {
                lat_rad,
                lon_rad,
                height_m,
            }),
    };
    let streams = finish_streams(parsed).with_context(|| format!("importing {input}"))?;
    let counts = [
        ("imu", streams.imu.len()),
        ("ldv", streams.ldv.len()),
        ("gps", streams.gps.len()),
        ("truth", streams.truth.len()),
    ];
    let mut info: BTreeMap<String, String> = [
        ("format", format!("{:?}", a.format).to_lowercase()),
        ("input", input.clone()),
        ("epoch_s", format!("{:e}", streams.epoch_s)),
        ("rows", rows.to_string()),
        ("rejected_rows", rejected.len().to_string()),
        ("software", format!("ldvnav {}", env!("CARGO_PKG_VERSION"))),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    if a.gps_week.is_none() && a.time_origin_unix_s.is_none() && streams.epoch_s < 1e9 {
        // Seconds of week (or of a day) with no week given: the calendar of the file is the
        // documented default, not the drive's; an export takes its seconds from `epoch_s`.
        info.insert(TIME_ORIGIN_KEY.into(), TIME_ORIGIN_ASSUMED.into());
    }
    if let Some(g) = &a.gnss {
        info.insert("gnss".into(), g.display().to_string());
    }
    let tm = &streams.timing;
    let rate = |r: Option<f64>| r.map_or("-".to_string(), |r| format!("{r:.2} Hz"));
    eprintln!(
        "ldvnav: import: rates: imu {}, ldv {} ({} of {} stamps between IMU ticks), gps {}, truth {}",
        rate(tm.imu_interval_s.map(|d| 1.0 / d)),
        rate(tm.ldv_rate_hz),
        tm.ldv_off_imu_ticks,
        streams.ldv.len(),
        rate(tm.gps_rate_hz),
        rate(tm.truth_rate_hz),
    );
    if tm.imu_gaps > 0 {
        eprintln!(
            "ldvnav: import: warning: the IMU has {} gaps, {} rows lost (longest {:.3} s, ending \
             at input time {} s); they stay gaps in the recording (stamps and sequence numbers), \
             for the navigator to bridge",
            tm.imu_gaps, tm.imu_lost_rows, tm.imu_longest_gap_s, tm.imu_longest_gap_at_s
        );
    }
    if let Ok(serde_json::Value::Object(m)) = serde_json::to_value(tm) {
        for (k, v) in m {
            info.insert(format!("timing.{k}"), v.to_string());
        }
    }
    info.insert("warnings".into(), warnings.len().to_string());
    let mut metadata = vec![(IMPORT_META, info)];
    if let Some(p) = &start {
        metadata.push((meta::START, start_entries(p)));
    }
    let origin = time_origin_unix_ns(streams.epoch_s, a.gps_week, a.time_origin_unix_s)?;
    let messages = common::write_atomically(&a.out, |tmp| {
        write_streams(&streams, tmp, &metadata, origin)
    })?;
    if a.json {
        let mut j = serde_json::json!({
            "out": a.out.display().to_string(),
            "messages": messages,
            "rows": rows,
            "rejected_rows": rejected.len(),
            "epoch_s": streams.epoch_s,
            "start_known": start.is_some(),
            "timing": serde_json::to_value(&streams.timing)?,
            "warnings": warnings,
        });
        for (k, n) in counts {
            j[k] = n.into();
        }
        println!("{j}");
    } else {
        let c: Vec<String> = counts.iter().map(|(k, n)| format!("{n} {k}")).collect();
        eprintln!(
            "wrote {} ({}), {} rows skipped{}",
            a.out.display(),
            c.join(", "),
            rejected.len(),
            if start.is_some() {
                ""
            } else {
                "; no start position (give --start-lat-deg/--start-lon-deg/--start-height-m for `ldvnav run`)"
            }
        );
    }
    Ok(())
}
