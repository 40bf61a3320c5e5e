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
    /// Records everything waiting; how many.
    fn drain(&self, rec: &mut Recorder) -> Result<usize, Failure> {
        let mut n = 0;
        while let Some(r) = self.sub.try_recv().map_err(Failure::runtime)? {
            rec.record(PublisherId(r.origin), &r.value, wall_ns())
                .map_err(Failure::runtime)?;
            n += 1;
        }
        self.sub.take_events();
        Ok(n)
    }
}

/// The output path, never an existing recording: a restarted recorder (after a crash) must not
/// overwrite what its predecessor wrote, so it records to `F.1.mcap`, `F.2.mcap`, … instead
/// (rotated series likewise). Creates the directory.
fn fresh_output(out: &std::path::Path) -> anyhow::Result<PathBuf> {
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)
            .map_err(|e| anyhow::anyhow!("creating {}: {e}", dir.display()))?;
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
            eprintln!(
                "recorder: {} exists: recording to {}",
                out.display(),
                p.display()
            );
            return Ok(p);
        }
    }
    unreachable!("an unused name exists")
}

fn wall_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// `recorder`.
pub fn run_recorder(a: RecorderArgs) -> Result<(), Failure> {
    let (bus, id) = a.bus.open("recorder")?;
    let out = fresh_output(&a.out).map_err(Failure::config)?;
    let opts = RecorderOptions {
        rotate_bytes: a.rotate_mib.map(|m| m * 1024 * 1024),
        rotate_duration_ns: a.rotate_s.map(|s| (s * 1e9) as u64),
        ..RecorderOptions::default()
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
    }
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
    rec.event(
        ldvnav_record::LogLevel::Info,
        &id,
        "recorder attached",
        wall_ns(),
    )
    .map_err(Failure::runtime)?;
    while !bus.stop_requested() {
        let n = imu.drain(&mut rec)?
            + ldv.drain(&mut rec)?
            + gps.drain(&mut rec)?
            + truth.drain(&mut rec)?
            + align.drain(&mut rec)?
            + nav.drain(&mut rec)?
            + status.drain(&mut rec)?
            + beats.drain(&mut rec)?;
        rec.tick(wall_ns()).map_err(Failure::runtime)?;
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
    eprintln!(
        "recorder: {} samples, {} gaps ({} samples lost), {} file(s): {}",
        summary.stats.samples,
        summary.stats.gaps,
        summary.stats.lost,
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
