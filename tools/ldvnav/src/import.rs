//! `ldvnav import`: outside data sets → MCAP in the project layout, so `ldvnav run` and `eval`
//! take them like a simulator file. Formats (docs/formats.md):
//! - `kf-gins`: the KF-GINS IMU text file (time [s], Δθ x y z [rad], Δv x y z [m/s], body
//!   front-right-down), optionally with its GNSS file;
//! - `csv`: the ldvnav tagged CSV (`imu`, `ldv`, `gps`, `truth` rows).
//!
//! A bad row is skipped and counted with its file and line; the rest of the file is imported.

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

use crate::common::{meta, start_entries};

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

/// A sample with its input time, before the run epoch is known.
struct Timed<T> {
    t_s: f64,
    sample: T,
}

/// Everything parsed from the inputs.
#[derive(Default)]
struct Parsed {
    imu: Vec<Timed<ImuIncrement>>,
    ldv: Vec<Timed<LdvDoppler>>,
    gps: Vec<Timed<GpsFix>>,
    truth: Vec<Timed<TruthState>>,
    /// `file:line: what` of every rejected row.
    rejected: Vec<String>,
    rows: u64,
}

/// One input line split into fields, with where it came from for error messages.
struct Line<'a> {
    file: &'a str,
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

/// Non-empty, non-comment lines of a text file, split on commas or whitespace.
fn lines<'a>(file: &'a str, text: &'a str, comma: bool) -> impl Iterator<Item = Line<'a>> + 'a {
    text.lines().enumerate().filter_map(move |(i, l)| {
        let l = l.trim();
        if l.is_empty() || l.starts_with('#') || l.starts_with('%') {
            return None;
        }
        let fields = if comma {
            l.split(',').map(str::trim).collect()
        } else {
            l.split(|c: char| c.is_whitespace() || c == ',')
                .filter(|f| !f.is_empty())
                .collect()
        };
        Some(Line {
            file,
            number: i + 1,
            fields,
        })
    })
}

/// Appends `value` at `t_s` unless time does not increase on that stream.
fn push<T>(v: &mut Vec<Timed<T>>, line: &Line, t_s: f64, sample: T) -> Result<(), String> {
    if let Some(last) = v.last()
        && t_s <= last.t_s
    {
        return Err(format!(
            "{}: time {t_s} s does not increase (previous {} s)",
            line.at(),
            last.t_s
        ));
    }
    v.push(Timed { t_s, sample });
    Ok(())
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

fn parse_kf_gins_imu(p: &mut Parsed, file: &str, text: &str) {
    for line in lines(file, text, false) {
        p.rows += 1;
        let row = || -> Result<(f64, ImuIncrement), String> {
            line.expect_len(7, "a KF-GINS IMU row (time, dθ xyz, dv xyz)")?;
            let n = |i, name| line.num(i, name);
            let dtheta = [n(1, "dθx")?, n(2, "dθy")?, n(3, "dθz")?];
            let dv = [n(4, "dvx")?, n(5, "dvy")?, n(6, "dvz")?];
            Ok((
                n(0, "time")?,
                imu_sample(frd_to_rfu(dtheta), frd_to_rfu(dv)),
            ))
        };
        let r = row().and_then(|(t, s)| push(&mut p.imu, &line, t, s));
        if let Err(e) = r {
            p.rejected.push(e);
        }
    }
}

fn parse_kf_gins_gnss(p: &mut Parsed, file: &str, text: &str) {
    for line in lines(file, text, false) {
        p.rows += 1;
        let row = || -> Result<(f64, GpsFix), String> {
            line.expect_len(7, "a KF-GINS GNSS row (time, lat, lon, h, std N E D)")?;
            let n = |i, name| line.num(i, name);
            let fix = GpsFix {
                lat_rad: n(1, "lat_deg")?.to_radians(),
                lon_rad: n(2, "lon_deg")?.to_radians(),
                height_m: n(3, "height_m")?,
                // N, E, D standard deviations → E, N, U.
                pos_std_enu_m: [n(5, "std_e_m")?, n(4, "std_n_m")?, n(6, "std_d_m")?],
                status: gps_status::POSITION_VALID,
                ..GpsFix::default()
            };
            Ok((n(0, "time")?, fix))
        };
        let r = row().and_then(|(t, s)| push(&mut p.gps, &line, t, s));
        if let Err(e) = r {
            p.rejected.push(e);
        }
    }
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
    let tag = line.fields.first().copied().unwrap_or("");
    match tag {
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
            let s = GpsFix {
                lat_rad: n(2, c)?.to_radians(),
                lon_rad: n(3, c)?.to_radians(),
                height_m: n(4, c)?,
                vel_enu_m_per_s,
                pos_std_enu_m: [n(8, c)?, n(9, c)?, n(10, c)?],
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
            let s = TruthState {
                lat_rad: n(2, c)?.to_radians(),
                lon_rad: n(3, c)?.to_radians(),
                height_m: n(4, c)?,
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

fn parse_csv(p: &mut Parsed, file: &str, text: &str) {
    for line in lines(file, text, true) {
        if line.fields.first() != Some(&"stream") {
            p.rows += 1;
        }
        if let Err(e) = csv_row(p, &line) {
            p.rejected.push(e);
        }
    }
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
}

/// Sets times, sequence numbers and IMU intervals. The epoch (t_ns = 0) is the earliest
/// instant of the data: the first row of any stream, or the start of the first IMU interval.
fn finish_streams(mut p: Parsed) -> Result<Streams> {
    fill_distance(&mut p.truth);
    // An increment covers the interval since the previous row; the first one is taken to be
    // as long as the second.
    let first_interval_s = match p.imu.as_slice() {
        [a, b, ..] => b.t_s - a.t_s,
        [_] => bail!("a single IMU row: its interval is unknown"),
        [] => 0.0,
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
    let mut prev_ns = 0;
    let imu = p
        .imu
        .iter()
        .enumerate()
        .map(|(i, r)| {
            let t_ns = to_ns(r.t_s, epoch_s);
            let start = if i == 0 {
                to_ns(r.t_s - first_interval_s, epoch_s)
            } else {
                prev_ns
            };
            prev_ns = t_ns;
            ImuIncrement {
                t_ns,
                seq: i as u64,
                interval_ns: t_ns - start,
                ..r.sample
            }
        })
        .collect();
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
                .collect()
        };
    }
    Ok(Streams {
        imu,
        ldv: stamp!(p.ldv),
        gps: stamp!(p.gps),
        truth: stamp!(p.truth),
        epoch_s,
    })
}

/// Writes the streams in time order (truth, IMU, LDV, GPS at equal times, as the simulator).
fn write_streams(
    s: &Streams,
    out: &Path,
    metadata: &[(&str, BTreeMap<String, String>)],
) -> Result<u64> {
    let mut w = Writer::create(out, WriterOptions::default())?;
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

fn read_text(p: &Path) -> Result<String> {
    std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))
}

/// `ldvnav import`.
pub fn main(a: ImportArgs) -> Result<()> {
    let input = a.input.display().to_string();
    let mut parsed = Parsed::default();
    match a.format {
        Format::KfGins => {
            parse_kf_gins_imu(&mut parsed, &input, &read_text(&a.input)?);
            if let Some(g) = &a.gnss {
                parse_kf_gins_gnss(&mut parsed, &g.display().to_string(), &read_text(g)?);
            }
        }
        Format::Csv => {
            if a.gnss.is_some() {
                bail!("--gnss belongs to --format kf-gins; a CSV carries gps rows itself");
            }
            parse_csv(&mut parsed, &input, &read_text(&a.input)?);
        }
    }
    let rejected = std::mem::take(&mut parsed.rejected);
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
    if let Some(g) = &a.gnss {
        info.insert("gnss".into(), g.display().to_string());
    }
    let mut metadata = vec![(IMPORT_META, info)];
    if let Some(p) = &start {
        metadata.push((meta::START, start_entries(p)));
    }
    let messages = write_streams(&streams, &a.out, &metadata)?;
    if a.json {
        let mut j = serde_json::json!({
            "out": a.out.display().to_string(),
            "messages": messages,
            "rows": rows,
            "rejected_rows": rejected.len(),
            "epoch_s": streams.epoch_s,
            "start_known": start.is_some(),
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
