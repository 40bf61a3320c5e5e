//! The fleet recorder (`ldvnav-bridge record`, what `ldvnav record --zenoh` runs): every
//! vehicle's bridged streams from Zenoh, one MCAP file per vehicle (the recordings' layout of
//! `ldvnav-record`, the same writer the set's recorder uses), until SIGTERM/SIGINT or
//! `--duration-s`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use clap::Args;
use ldvnav_record::{Recorder, RecorderOptions};
use ldvnav_service::{Failure, exit};
use zenoh::Wait;

use crate::service::{ZenohArgs, check_vehicle, unix_ns};
use crate::topics;

/// Arguments of the fleet recorder.
#[derive(Args, Debug, Clone)]
pub struct RecordArgs {
    #[command(flatten)]
    #[allow(missing_docs)]
    pub zenoh: ZenohArgs,
    /// The vehicle to record, or `*` for every vehicle on the network.
    #[arg(long, default_value = "*")]
    pub vehicle: String,
    /// Directory of the recordings: `<vehicle>.mcap` each (`<vehicle>-1.mcap`, … when the
    /// name is taken: nothing is overwritten).
    #[arg(long)]
    pub out: PathBuf,
    /// Stop after this many seconds of wall time (default: until SIGTERM/SIGINT).
    #[arg(long)]
    pub duration_s: Option<f64>,
}

fn config_err(e: impl Into<anyhow::Error>) -> Failure {
    Failure {
        code: exit::CONFIG,
        error: e.into(),
    }
}
fn runtime(e: impl Into<anyhow::Error>) -> Failure {
    Failure {
        code: exit::RUNTIME,
        error: e.into(),
    }
}

/// A file name of `dir` for `vehicle` that does not exist yet.
fn fresh_path(dir: &Path, vehicle: &str) -> PathBuf {
    let first = dir.join(format!("{vehicle}.mcap"));
    if !first.exists() {
        return first;
    }
    (1..)
        .map(|i| dir.join(format!("{vehicle}-{i}.mcap")))
        .find(|p| !p.exists())
        .unwrap_or(first)
}

/// One vehicle's file and counters.
struct Vehicle {
    rec: Recorder,
    refused: u64,
    ignored: u64,
}

/// `(vehicle, topic)` of a key `ldvnav/<vehicle>/<topic>`.
pub fn split_key(key: &str) -> Option<(&str, &str)> {
    key.strip_prefix("ldvnav/")?.split_once('/')
}

/// Records until stopped; prints one summary line per vehicle.
pub fn run(a: RecordArgs) -> Result<(), Failure> {
    if a.vehicle != "*" {
        check_vehicle(&a.vehicle)?;
    }
    let zcfg = a.zenoh.config()?;
    std::fs::create_dir_all(&a.out)
        .map_err(|e| config_err(anyhow::anyhow!("--out {}: {e}", a.out.display())))?;
    let session = zenoh::open(zcfg)
        .wait()
        .map_err(|e| config_err(anyhow::anyhow!("cannot open the Zenoh session: {e}")))?;
    let sel = format!("ldvnav/{}/**", a.vehicle);
    let sub = session
        .declare_subscriber(sel.clone())
        .with(zenoh::handlers::FifoChannel::new(65_536))
        .wait()
        .map_err(|e| runtime(anyhow::anyhow!("zenoh subscriber {sel}: {e}")))?;
    eprintln!(
        "ldvnav-bridge record: {sel} into {} (listen {:?}, connect {:?})",
        a.out.display(),
        a.zenoh.listen,
        a.zenoh.connect
    );
    let end = a
        .duration_s
        .map(|s| Instant::now() + Duration::from_secs_f64(s.max(0.0)));
    let mut vehicles: BTreeMap<String, Vehicle> = BTreeMap::new();
    let mut next_tick = Instant::now();
    while !ldvnav_bus::stop_requested() && end.is_none_or(|e| Instant::now() < e) {
        match sub.recv_timeout(Duration::from_millis(50)) {
            Ok(Some(sample)) => {
                let key = sample.key_expr().as_str().to_string();
                let Some((vehicle, topic)) = split_key(&key) else {
                    continue;
                };
                if topics::type_name(topic).is_none() {
                    if let Some(v) = vehicles.get_mut(vehicle) {
                        v.ignored += 1;
                    }
                    continue;
                }
                if !vehicles.contains_key(vehicle) {
                    if check_vehicle(vehicle).is_err() {
                        continue;
                    }
                    let path = fresh_path(&a.out, vehicle);
                    let opts = RecorderOptions {
                        // The vehicle's epoch is not known here: the first sample's arrival
                        // minus its sensor time (within the link's latency).
                        time_origin_from_first_sample: true,
                        ..RecorderOptions::default()
                    };
                    let mut rec = Recorder::create(&path, opts, unix_ns() as u64)
                        .map_err(|e| runtime(anyhow::anyhow!("{}: {e}", path.display())))?;
                    let mut meta = BTreeMap::new();
                    meta.insert("vehicle".to_string(), vehicle.to_string());
                    meta.insert("source".to_string(), format!("zenoh {sel}"));
                    rec.add_metadata("ldvnav.fleet", meta)
                        .map_err(|e| runtime(anyhow::anyhow!("{}: {e}", path.display())))?;
                    eprintln!(
                        "ldvnav-bridge record: vehicle {vehicle} into {}",
                        path.display()
                    );
                    vehicles.insert(
                        vehicle.to_string(),
                        Vehicle {
                            rec,
                            refused: 0,
                            ignored: 0,
                        },
                    );
                }
                let v = vehicles.get_mut(vehicle).unwrap_or_else(|| unreachable!());
                let payload = sample.payload().to_bytes();
                let att = sample.attachment().map(|z| z.to_bytes());
                let now = unix_ns() as u64;
                match topics::record(&mut v.rec, topic, &payload, att.as_deref(), now) {
                    Some(Ok(Ok(_))) | None => {}
                    Some(Ok(Err(e))) => {
                        v.refused += 1;
                        if v.refused.is_power_of_two() {
                            eprintln!(
                                "ldvnav-bridge record: {key}: refused ({} so far): {e}",
                                v.refused
                            );
                        }
                    }
                    Some(Err(e)) => {
                        return Err(runtime(anyhow::anyhow!("vehicle {vehicle}: {e}")));
                    }
                }
            }
            Ok(None) => {}
            Err(e) => return Err(runtime(anyhow::anyhow!("zenoh: {e}"))),
        }
        if Instant::now() >= next_tick {
            next_tick = Instant::now() + Duration::from_millis(100);
            for (name, v) in vehicles.iter_mut() {
                v.rec
                    .tick(unix_ns() as u64)
                    .map_err(|e| runtime(anyhow::anyhow!("vehicle {name}: {e}")))?;
            }
        }
    }
    drop(sub);
    let _ = session.close().wait();
    for (name, v) in vehicles {
        let s = v
            .rec
            .finish()
            .map_err(|e| runtime(anyhow::anyhow!("vehicle {name}: {e}")))?;
        let files: Vec<String> = s.files.iter().map(|f| f.display().to_string()).collect();
        println!(
            "vehicle {name}: {} samples, {} lost in {} gaps, {} refused, {} ignored -> {}",
            s.stats.samples,
            s.stats.lost,
            s.stats.gaps,
            v.refused,
            v.ignored,
            files.join(", ")
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_split_into_vehicle_and_topic() {
        assert_eq!(
            split_key("ldvnav/car-1/nav/solution"),
            Some(("car-1", "nav/solution"))
        );
        assert_eq!(split_key("other/car/nav"), None);
        assert_eq!(split_key("ldvnav/car"), None);
    }
}
