//! Where an acquisition service's samples come from: the simulator's streaming API (the
//! embedded default), or an MCAP file (simulator output or a recording — finished, rotated or
//! crashed: the reader takes everything up to the last whole record). The `device` source (a
//! serial line or UDP) is not an iterator of samples: `imu-acq`/`ldv-acq` read it in
//! `device.rs`.

use std::path::PathBuf;

use clap::{Args, ValueEnum};
use ldvnav_record::{Reader, Record};
use ldvnav_samples::{GpsFix, ImuIncrement, LdvDoppler};
use ldvnav_sim::{Scenario, SimOptions, SimSample, Simulator};

use crate::Failure;

/// `--source`.
#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub enum SourceKind {
    /// The simulator (needs `--scenario`).
    Sim,
    /// An MCAP file (needs `--input`).
    Replay,
    /// A device over serial or UDP (imu-acq and ldv-acq; docs/devices.md).
    Device,
}

/// Source arguments of the acquisition services.
#[derive(Args, Debug, Clone)]
pub struct SourceArgs {
    /// Where samples come from.
    #[arg(long, value_enum, default_value = "sim")]
    pub source: SourceKind,
    /// Scenario TOML (sim source).
    #[arg(long)]
    pub scenario: Option<PathBuf>,
    /// Noise seed (sim source).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Vehicle seed (sim source).
    #[arg(long, default_value_t = 1)]
    pub vehicle_seed: u64,
    /// Every sensor error off (sim source).
    #[arg(long)]
    pub perfect: bool,
    /// MCAP file (replay source).
    #[arg(long)]
    pub input: Option<PathBuf>,
}

/// One acquired sample.
#[derive(Debug, Clone, Copy)]
pub enum Acquired {
    /// IMU.
    Imu(ImuIncrement),
    /// LDV.
    Ldv(LdvDoppler),
    /// GNSS.
    Gps(GpsFix),
}

/// A stream of samples of every sensor (the caller keeps its own).
pub struct Source {
    inner: Box<dyn Iterator<Item = Acquired> + Send>,
    /// Problems met reading a replay file (damaged records), for the log.
    pub problems: std::sync::Arc<std::sync::atomic::AtomicU64>,
}

impl Source {
    /// Opens the source the arguments name.
    pub fn open(a: &SourceArgs) -> Result<Self, Failure> {
        Self::open_streams(a, &ldvnav_record::Stream::ALL)
    }

    /// Opens the source for a producer of `wanted` only: a replay leaves every other stream of
    /// the file undecoded (each acquisition service reads the whole file; the truth of a
    /// simulated drive alone is 1.6 M records of the 2.2 h drive). The simulator yields all.
    pub fn open_streams(a: &SourceArgs, wanted: &[ldvnav_record::Stream]) -> Result<Self, Failure> {
        let problems = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
        let inner: Box<dyn Iterator<Item = Acquired> + Send> = match a.source {
            SourceKind::Device => {
                return Err(Failure::config(anyhow::anyhow!(
                    "--source device is read by imu-acq and ldv-acq only"
                )));
            }
            SourceKind::Sim => {
                let path = a.scenario.as_ref().ok_or_else(|| {
                    Failure::config(anyhow::anyhow!("--source sim needs --scenario PATH"))
                })?;
                let sc = Scenario::load(path).map_err(Failure::config)?;
                let sim = Simulator::new(
                    &sc,
                    SimOptions {
                        noise_seed: a.seed,
                        vehicle_seed: a.vehicle_seed,
                        perfect: a.perfect,
                    },
                )
                .map_err(Failure::config)?;
                Box::new(sim.filter_map(|s| match s {
                    SimSample::Imu(i) => Some(Acquired::Imu(i)),
                    SimSample::Ldv(l) => Some(Acquired::Ldv(l)),
                    SimSample::Gps(g) => Some(Acquired::Gps(g)),
                    SimSample::Truth(_) => None,
                }))
            }
            SourceKind::Replay => {
                let path = a.input.as_ref().ok_or_else(|| {
                    Failure::config(anyhow::anyhow!("--source replay needs --input F.mcap"))
                })?;
                // A rotated recording (F-0000.mcap, F-0001.mcap, …) plays as one.
                let files = ldvnav_record::recording_files(path);
                if files.is_empty() {
                    return Err(Failure::config(anyhow::anyhow!(
                        "{}: no such recording (nor rotated segments of it)",
                        path.display()
                    )));
                }
                let unwanted: Vec<ldvnav_record::Stream> = ldvnav_record::Stream::ALL
                    .into_iter()
                    .filter(|s| !wanted.contains(s))
                    .collect();
                let mut readers = Vec::new();
                for f in &files {
                    readers.push(
                        Reader::open(f)
                            .map_err(Failure::config)?
                            .leave_out(&unwanted),
                    );
                }
                let p = problems.clone();
                Box::new(readers.into_iter().flatten().filter_map(move |r| match r {
                    Ok(Record::Imu(i)) => Some(Acquired::Imu(i)),
                    Ok(Record::Ldv(l)) => Some(Acquired::Ldv(l)),
                    Ok(Record::Gps(g)) => Some(Acquired::Gps(g)),
                    Ok(_) => None,
                    Err(e) => {
                        tracing::warn!("replay: {e}");
                        p.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        None
                    }
                }))
            }
        };
        Ok(Self { inner, problems })
    }
}

impl Iterator for Source {
    type Item = Acquired;
    fn next(&mut self) -> Option<Acquired> {
        self.inner.next()
    }
}
