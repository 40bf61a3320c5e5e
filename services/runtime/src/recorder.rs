//! `recorder`: attaches to a running set at any time and records every stream into MCAP
//! (crash-safe, optionally rotating), with per-producer sequence gaps written into the file.

use std::path::PathBuf;
use std::time::Duration;

use clap::Args;
use ldvnav_bus::catalogue::{
    Align, FilterStatusTopic, Gps, HeartbeatTopic, Imu, Ldv, Nav, Topic, Truth,
};
use ldvnav_bus::health::{DEFAULT_INTERVAL, HeartbeatPublisher};
use ldvnav_bus::{Sub, Waiter};
use ldvnav_record::{PublisherId, RecordSample, Recorder, RecorderOptions, metadata};
use ldvnav_samples::service_state;

use crate::{BusArgs, Failure};

/// Arguments of the recorder.
#[derive(Args, Debug, Clone)]
pub struct RecorderArgs {
    #[command(flatten)]
    #[allow(missing_docs)]
    pub bus: BusArgs,
    /// Output MCAP file (with rotation: F-0000.mcap, F-0001.mcap, …).
    #[arg(long)]
    pub out: PathBuf,
    /// Start a new file after this many MiB.
    #[arg(long)]
    pub rotate_mib: Option<u64>,
    /// Start a new file after this many seconds of sensor time.
    #[arg(long)]
    pub rotate_s: Option<f64>,
    /// Put the recording on the disk (fdatasync) this often [s of wall time], so a power loss
    /// loses no more than that; 0 leaves it to the operating system.
    #[arg(long, default_value_t = 0.5)]
    pub fsync_interval_s: f64,
    /// Finish the file cleanly and stop recording once the file system holding it has less
    /// than this much free [MiB] (checked every 0.5 s): on a full disk the file could not even
    /// get its summary. 0: record until a write fails.
    #[arg(long, default_value_t = 64)]
    pub min_free_mib: u64,
    /// Files recorded as metadata (scenario, sensors, calibration), e.g. `--meta-file
    /// config=config/sensors/paper-2018.toml`.
    #[arg(long, value_parser = parse_meta)]
    pub meta_file: Vec<(String, PathBuf)>,
}

fn parse_meta(s: &str) -> Result<(String, PathBuf), String> {
    let (k, v) = s
        .split_once('=')
        .ok_or_else(|| format!("--meta-file {s:?}: expected KIND=PATH"))?;
    let name = match k {
        "scenario" => metadata::SCENARIO,
        "config" | "sensors" => metadata::CONFIG,
        "calibration" => metadata::CALIBRATION,
        _ => {
            return Err(format!(
                "--meta-file {k}: one of scenario, config, calibration"
            ));
        }
    };
    Ok((name.to_string(), PathBuf::from(v)))
}

/// One subscribed stream.
struct Stream<T: Topic> {
    sub: Sub<T>,
}

impl<T: Topic> Stream<T>
where
    T::Payload: RecordSample,
{
    /// Records what is waiting, at most [`DRAIN_BATCH`] samples; how many.
    fn drain(&self, rec: &mut Recorder) -> Result<usize, Stop> {
        let mut n = 0;
        while n < DRAIN_BATCH
            && let Some(r) = self
                .sub
                .try_recv()
                .map_err(|e| Stop::Fail(Failure::runtime(e)))?
        {
            rec.record(PublisherId(r.origin), &r.value, wall_ns())
                .map_err(Stop::Write)?;
            n += 1;
        }
        self.sub.take_events();
        Ok(n)
    }
}

/// Samples taken from one stream before the loop beats and ticks again. A burst (the
/// navigation filter's hand-over sends its re-navigated window at 50 000 solutions/s, 90 000
/// for the replica's 300 s window) kept the loop in one stream's drain for seconds on a loaded
/// machine, without a heartbeat: the supervisor killed the busy recorder as hung.
const DRAIN_BATCH: usize = 2048;

/// Why the recording loop ended early.
enum Stop {
    /// The bus failed.
    Fail(Failure),
    /// The file could not be written.
    Write(ldvnav_record::WriteError),
}

/// Bytes free for this user on the file system holding `path` (None: not known, e.g. a device).
fn free_bytes(path: &std::path::Path) -> Option<u64> {
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty())?;
    let st = rustix::fs::statvfs(dir).ok()?;
    Some(st.f_bavail * st.f_frsize)
}

/// How the file ended when the disk filled: said the same way whichever check caught it, so a
/// user (and the disk-full test) reads one message.
fn finish_how<T>(r: Result<T, ldvnav_record::WriteError>) -> String {
    match r {
        Ok(_) => "finished cleanly".to_string(),
        Err(e) => {
            format!("left unfinished ({e}), readable up to its last flush with any MCAP reader")
        }
    }
}

/// True when `e` (or what caused it) is the file system being full (ENOSPC, or a quota).
fn is_disk_full(e: &(dyn std::error::Error + 'static)) -> bool {
    let mut cur = Some(e);
    while let Some(x) = cur {
        if let Some(io) = x.downcast_ref::<std::io::Error>()
            && matches!(
                io.kind(),
                std::io::ErrorKind::StorageFull | std::io::ErrorKind::QuotaExceeded
            )
        {
            return true;
        }
        if x.to_string().contains("No space left on device") {
            return true;
        }
        cur = x.source();
    }
    false
}

/// The output path, never an existing recording: a restarted recorder (after a crash) must not
/// overwrite what its predecessor wrote, so it records to `F.1.mcap`, `F.2.mcap`, … instead
/// (rotated series likewise). Creates the directory.
fn fresh_output(out: &std::path::Path) -> anyhow::Result<PathBuf> {
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)
            .map_err(|e| anyhow::anyhow!("creating {}: {e}", dir.display()))?;
    }
    // A device or pipe (/dev/full in a test, a FIFO to another program) is written as is.
    if std::fs::metadata(out).is_ok_and(|m| !m.is_file() && !m.is_dir()) {
        return Ok(out.to_path_buf());
    }
    let taken = |p: &std::path::Path| !ldvnav_record::recording_files(p).is_empty();
    if !taken(out) {
        return Ok(out.to_path_buf());
    }
    let stem = out
        .file_stem()
        .map_or("recording".into(), |s| s.to_string_lossy().into_owned());
    let ext = out
        .extension()
        .map_or("mcap".into(), |s| s.to_string_lossy().into_owned());
    for k in 1.. {
        let p = out.with_file_name(format!("{stem}.{k}.{ext}"));
        if !taken(&p) {
            tracing::info!(
                "recorder: {} exists: recording to {}",
                out.display(),
                p.display()
            );
            return Ok(p);
        }
    }
    unreachable!("an unused name exists")
}

/// The file being written.
fn out_file(rec: &Recorder) -> PathBuf {
    rec.files().last().cloned().unwrap_or_default()
}

fn wall_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// The set's epoch on the calendar [Unix ns], the recording's time origin (sensor time 0):
/// `LDVNAV_EPOCH_UNIX_NS` from the supervisor, else derived from its `LDVNAV_EPOCH_NS`
/// (CLOCK_MONOTONIC) by reading both clocks now; `None` for a recorder started by hand, which
/// then takes it from its first sample.
fn set_epoch_unix_ns() -> Option<u64> {
    if let Some(t) = std::env::var("LDVNAV_EPOCH_UNIX_NS")
        .ok()
        .and_then(|v| v.parse().ok())
    {
        return Some(t);
    }
    let mono: u64 = std::env::var("LDVNAV_EPOCH_NS").ok()?.parse().ok()?;
    let since = ldvnav_bus::monotonic_ns().saturating_sub(mono);
    Some(wall_ns().saturating_sub(since))
}

/// `recorder`.
pub fn run_recorder(a: RecorderArgs) -> Result<(), Failure> {
    if a.rotate_mib == Some(0) {
        return Err(Failure::config(anyhow::anyhow!(
            "--rotate-mib 0: a file needs at least 1 MiB (0 would start a new file per sample)"
        )));
    }
    if let Some(r) = a.rotate_s
        && !(r.is_finite() && r >= 1.0)
    {
        return Err(Failure::config(anyhow::anyhow!(
            "--rotate-s {r}: at least 1 s of sensor time per file"
        )));
    }
    if !(a.fsync_interval_s.is_finite() && (0.0..=3600.0).contains(&a.fsync_interval_s)) {
        return Err(Failure::config(anyhow::anyhow!(
            "--fsync-interval-s {}: 0 (off) or a number of seconds up to 3600",
            a.fsync_interval_s
        )));
    }
    let (bus, id) = a.bus.open("recorder")?;
    let out = fresh_output(&a.out).map_err(Failure::config)?;
    let opts = RecorderOptions {
        rotate_bytes: a.rotate_mib.map(|m| m * 1024 * 1024),
        rotate_duration_ns: a.rotate_s.map(|s| (s * 1e9) as u64),
        fsync_wall_interval_ns: (a.fsync_interval_s > 0.0)
            .then_some((a.fsync_interval_s * 1e9) as u64),
        ..RecorderOptions::default()
    };
    let opts = match set_epoch_unix_ns() {
        Some(origin) => {
            let mut o = opts;
            o.writer.time_origin_unix_ns = origin;
            o
        }
        None => RecorderOptions {
            time_origin_from_first_sample: true,
            ..opts
        },
    };
    let mut rec = Recorder::create(&out, opts, wall_ns()).map_err(Failure::config)?;
    rec.add_metadata(
        metadata::SOFTWARE,
        [
            (
                "software".to_string(),
                format!("ldvnav {}", env!("CARGO_PKG_VERSION")),
            ),
            ("domain".to_string(), bus.domain().name.clone()),
        ]
        .into_iter()
        .collect(),
    )
    .map_err(Failure::runtime)?;
    for (name, path) in &a.meta_file {
        let text = std::fs::read_to_string(path)
            .map_err(|e| Failure::config(anyhow::anyhow!("{}: {e}", path.display())))?;
        rec.add_text_metadata(name, "toml", &text)
            .map_err(Failure::runtime)?;
        if name == metadata::SCENARIO {
            // The drive's origin: the scenario's known start, the same for every file of the
            // recording and for a restarted recorder's files, so a viewer shows one drive.
            let sc = ldvnav_sim::Scenario::from_toml_str(&text).map_err(|e| {
                Failure::config(anyhow::anyhow!(
                    "--meta-file scenario={}: {e}",
                    path.display()
                ))
            })?;
            let p = sc.start.pos;
            rec.set_pose_origin([p.lat_rad, p.lon_rad, p.height_m])
                .map_err(Failure::runtime)?;
        }
    }
    tracing::info!("recorder: writing {}", out_file(&rec).display());
    let mut files_seen = rec.files().len();
    macro_rules! open {
        ($t:ty) => {
            Stream::<$t> {
                sub: Sub::<$t>::new(&bus).map_err(Failure::bus)?,
            }
        };
    }
    let imu = open!(Imu);
    let ldv = open!(Ldv);
    let gps = open!(Gps);
    let truth = open!(Truth);
    let align = open!(Align);
    let nav = open!(Nav);
    let status = open!(FilterStatusTopic);
    let beats = open!(HeartbeatTopic);
    let mut waiter = Waiter::new();
    waiter.add(&imu.sub);
    waiter.add(&ldv.sub);
    waiter.add(&gps.sub);
    waiter.add(&truth.sub);
    waiter.add(&align.sub);
    waiter.add(&nav.sub);
    waiter.add(&status.sub);
    waiter.add(&beats.sub);
    let mut hb = HeartbeatPublisher::new(&bus, &id, DEFAULT_INTERVAL).map_err(Failure::bus)?;
    hb.set_state(service_state::READY).map_err(Failure::bus)?;
    rec.event(ldvnav_record::LogLevel::Info, &id, "recorder attached")
        .map_err(Failure::runtime)?;
    let drain_all = |rec: &mut Recorder| -> Result<usize, Stop> {
        let n = imu.drain(rec)?
            + ldv.drain(rec)?
            + gps.drain(rec)?
            + truth.drain(rec)?
            + align.drain(rec)?
            + nav.drain(rec)?
            + status.drain(rec)?
            + beats.drain(rec)?;
        rec.tick(wall_ns()).map_err(Stop::Write)?;
        Ok(n)
    };
    let reserve = a.min_free_mib * 1024 * 1024;
    let mut next_space_check = 0u64;
    // A fast set (a replay at many times real time) can write the whole reserve between two
    // timed checks: check also after every quarter of the reserve written.
    let mut bytes_at_check = 0u64;
    while !bus.stop_requested() {
        let now = wall_ns();
        let written = rec.bytes_written();
        if written < bytes_at_check {
            bytes_at_check = 0; // a rotated file
        }
        if reserve > 0 && (now >= next_space_check || written - bytes_at_check >= reserve / 4) {
            next_space_check = now + 500_000_000;
            bytes_at_check = written;
            let (file, _) = rec.synced();
            let file = file.to_path_buf();
            if let Some(free) = free_bytes(&file)
                && free < reserve
            {
                let t = rec.stats();
                hb.stopping();
                let how = finish_how(rec.finish());
                tracing::warn!(
                    "recorder: disk full: {:.1} MiB free for {}, below --min-free-mib {}; \
                     recording stopped after {} samples, the file {how}; the set goes on \
                     without a recording",
                    free as f64 / 1048576.0,
                    file.display(),
                    a.min_free_mib,
                    t.samples
                );
                return Ok(());
            }
        }
        let n = match drain_all(&mut rec) {
            Ok(n) => n,
            Err(Stop::Fail(f)) => return Err(f),
            Err(Stop::Write(e)) if is_disk_full(&e) => {
                // Disk full: end the file as well as the disk allows and step aside; the set
                // goes on navigating without a recording (a restart would fail the same way,
                // so this is a clean exit, and the supervisor leaves it stopped).
                let t = rec.stats();
                hb.stopping();
                let how = finish_how(rec.finish());
                tracing::warn!(
                    "recorder: disk full: {e}; recording stopped after {} samples, the file {how}; \
                     the set goes on without a recording",
                    t.samples
                );
                return Ok(());
            }
            Err(Stop::Write(e)) => return Err(Failure::runtime(e)),
        };
        if rec.files().len() != files_seen {
            files_seen = rec.files().len();
            tracing::info!("recorder: writing {} (rotated)", out_file(&rec).display());
        }
        let st = rec.stats();
        hb.set_counters(st.samples, 0, st.lost);
        hb.tick().map_err(Failure::runtime)?;
        if n == 0 {
            waiter.wait(Duration::from_millis(50));
        }
    }
    hb.stopping();
    // SIGTERM/SIGINT: finish the file (summary, indexes) before exiting.
    let summary = rec.finish().map_err(Failure::runtime)?;
    tracing::info!(
        "recorder: {} samples, {} gaps ({} samples lost), {} republished solutions not recorded \
         again, {} file(s): {}",
        summary.stats.samples,
        summary.stats.gaps,
        summary.stats.lost,
        summary.stats.duplicates,
        summary.files.len(),
        summary
            .files
            .iter()
            .map(|p| p.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(())
}
