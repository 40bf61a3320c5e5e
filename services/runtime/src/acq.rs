//! `imu-acq`, `ldv-acq` and `gps-acq`: publish one sensor's raw samples from a source, paced in
//! real time, N× real time, or as fast as possible.

use std::io::Write as _;
use std::path::PathBuf;
use std::time::Duration;

use clap::Args;
use ldvnav_bus::catalogue::{Gps, Imu, Ldv, Topic};
use ldvnav_bus::health::{DEFAULT_INTERVAL, HeartbeatPublisher};
use ldvnav_bus::{Bus, Pub, monotonic_ns};
use ldvnav_samples::service_state;

use crate::source::{Acquired, Source, SourceArgs, SourceKind};
use crate::{BusArgs, Failure, SpeedArg};
use ldvnav_devices::DeviceKind;

/// Arguments of the acquisition services.
#[derive(Args, Debug, Clone)]
pub struct AcqArgs {
    #[command(flatten)]
    #[allow(missing_docs)]
    pub bus: BusArgs,
    #[command(flatten)]
    #[allow(missing_docs)]
    pub source: SourceArgs,
    #[command(flatten)]
    #[allow(missing_docs)]
    pub device: crate::device::DeviceArgs,
    /// Pacing: a factor of real time (1 = real time) or `max`.
    #[arg(long, default_value = "1")]
    pub speed: SpeedArg,
    /// Publish nothing until this many consumers subscribe (lossless replays: a sample sent
    /// before its consumers listen is lost).
    #[arg(long, default_value_t = 0)]
    pub wait_subscribers: usize,
    /// Write `t_ns,publish_monotonic_ns` of every sample to this CSV at exit (latency
    /// benchmarks).
    #[arg(long)]
    pub stamps: Option<PathBuf>,
}

/// `imu-acq`.
pub fn run_imu_acq(a: AcqArgs) -> Result<(), Failure> {
    if a.source.source == SourceKind::Device {
        return crate::device::run_device::<Imu>("imu-acq", &a, DeviceKind::Imu);
    }
    run::<Imu>("imu-acq", a, ldvnav_record::Stream::Imu, |s| match s {
        Acquired::Imu(i) => Some(i),
        _ => None,
    })
}

/// `ldv-acq`.
pub fn run_ldv_acq(a: AcqArgs) -> Result<(), Failure> {
    if a.source.source == SourceKind::Device {
        return crate::device::run_device::<Ldv>("ldv-acq", &a, DeviceKind::Ldv);
    }
    run::<Ldv>("ldv-acq", a, ldvnav_record::Stream::Ldv, |s| match s {
        Acquired::Ldv(l) => Some(l),
        _ => None,
    })
}

/// `gps-acq`: the GNSS receiver's fixes (simulator or replay; a receiver device link is not
/// implemented yet, docs/devices.md).
pub fn run_gps_acq(a: AcqArgs) -> Result<(), Failure> {
    if a.source.source == SourceKind::Device {
        return Err(Failure::config(anyhow::anyhow!(
            "gps-acq: --source device is not supported (no GNSS receiver protocol yet); use \
             --source sim or --source replay"
        )));
    }
    run::<Gps>("gps-acq", a, ldvnav_record::Stream::Gps, |s| match s {
        Acquired::Gps(g) => Some(g),
        _ => None,
    })
}

/// Sensor time of a payload.
pub(crate) trait Stamped {
    fn t_ns(&self) -> u64;
}
impl Stamped for ldvnav_samples::ImuIncrement {
    fn t_ns(&self) -> u64 {
        self.t_ns
    }
}
impl Stamped for ldvnav_samples::LdvDoppler {
    fn t_ns(&self) -> u64 {
        self.t_ns
    }
}
impl Stamped for ldvnav_samples::GpsFix {
    fn t_ns(&self) -> u64 {
        self.t_ns
    }
}

fn run<T: Topic>(
    name: &str,
    a: AcqArgs,
    stream: ldvnav_record::Stream,
    pick: impl Fn(Acquired) -> Option<T::Payload>,
) -> Result<(), Failure>
where
    T::Payload: Stamped,
{
    let source = Source::open_streams(&a.source, &[stream])?;
    let (bus, id) = a.bus.open(name)?;
    // Lossless sets get slices (a paced producer still announces, so sends, every sample).
    let mut out = Pub::<T>::batching(&bus).map_err(Failure::bus)?;
    let mut hb = HeartbeatPublisher::new(&bus, &id, DEFAULT_INTERVAL).map_err(Failure::bus)?;
    hb.set_state(service_state::READY).map_err(Failure::bus)?;
    if a.wait_subscribers > 0 && !out.wait_for_subscribers(&bus, a.wait_subscribers, Duration::MAX)
    {
        hb.stopping();
        return Ok(());
    }
    let mut stamps: Vec<(u64, u64)> = Vec::new();
    let mut pacer = Pacer::new(a.speed);
    let mut skipped = 0u64;
    let mut last_t_ns: Option<u64> = None;
    for s in source {
        let Some(p) = pick(s) else { continue };
        if pacer.is_stale(p.t_ns()) {
            skipped += 1;
            // Skipping minutes of a drive takes the simulator seconds on a loaded machine: the
            // heartbeats go on meanwhile, or the supervisor takes the catching-up producer for
            // a hung one and kills it again (a restart storm that left a 4 s IMU hole).
            if skipped.is_multiple_of(256) {
                hb.tick().map_err(Failure::runtime)?;
                if bus.stop_requested() {
                    break;
                }
            }
            continue;
        }
        if skipped > 0 {
            // The set's clock (its epoch) started before this process could publish: at a
            // fresh start the set's start-up time, after a restart the time it was down.
            tracing::info!(
                "{name}: publishing from sensor time {:.2} s on: the set's clock was already \
                 there when this producer started, and a sensor sends the present, not the \
                 past ({skipped} earlier samples not sent)",
                p.t_ns() as f64 * 1e-9
            );
            skipped = 0;
        }
        if !pacer.wait_until(&bus, p.t_ns(), &mut hb)? {
            break;
        }
        out.send(&p).map_err(Failure::runtime)?;
        last_t_ns = Some(p.t_ns());
        if a.speed != SpeedArg::Max {
            // Paced: every sample is announced at once, whatever the delivery policy.
            out.notify_pending().map_err(Failure::runtime)?;
        }
        if a.stamps.is_some() {
            stamps.push((p.t_ns(), monotonic_ns()));
        }
        hb.set_counters(out.sent(), 0, out.dropped());
        hb.tick().map_err(Failure::runtime)?;
    }
    out.notify_pending().map_err(Failure::runtime)?;
    if !bus.stop_requested() {
        // A finite source (a scenario's route, a recording) has ended: the set's supervisor
        // sees this process stop cleanly and reports the drive's end.
        tracing::info!(
            "{name}: the drive ended at t = {:.2} s (end of the {})",
            last_t_ns.unwrap_or(0) as f64 * 1e-9,
            match a.source.source {
                crate::source::SourceKind::Sim => "scenario",
                crate::source::SourceKind::Replay => "recording",
                crate::source::SourceKind::Device => "device stream",
            }
        );
    }
    hb.stopping();
    if let Some(path) = &a.stamps {
        write_stamps(path, &stamps).map_err(Failure::runtime)?;
    }
    Ok(())
}

/// Writes `t_ns,monotonic_ns` lines.
pub(crate) fn write_stamps(path: &std::path::Path, v: &[(u64, u64)]) -> anyhow::Result<()> {
    let mut w = std::io::BufWriter::new(std::fs::File::create(path)?);
    writeln!(w, "t_ns,monotonic_ns")?;
    for (t, m) in v {
        writeln!(w, "{t},{m}")?;
    }
    w.flush()?;
    Ok(())
}

/// Maps sensor time to wall time. Sensor time t₀ of the first sample maps to the epoch
/// (`LDVNAV_EPOCH_NS`, CLOCK_MONOTONIC, shared by all producers of a set so they run in step;
/// default: now), and `t` is published at epoch + (t − t₀)/speed.
struct Pacer {
    speed: SpeedArg,
    epoch_ns: u64,
    shared_epoch: bool,
    t0_ns: Option<u64>,
    /// A sample has been published.
    started: bool,
}

/// A paced sample this late at start-up is skipped rather than published (see
/// [`Pacer::is_stale`]) [ns of wall time]. Younger samples every consumer still takes in time
/// order (their silence timeout, `ldvnav_bus::input`, is at least 200 ms), so a restarted
/// producer publishes them instead of leaving a hole; and they are younger than the shortest
/// restart (the supervisor's 50 ms backoff), so none is one its predecessor already published.
const STALE_AFTER_NS: u64 = 20_000_000;

impl Pacer {
    fn new(speed: SpeedArg) -> Self {
        let shared: Option<u64> = std::env::var("LDVNAV_EPOCH_NS")
            .ok()
            .and_then(|v| v.parse().ok());
        Self::with_epoch(speed, shared, monotonic_ns())
    }

    /// A pacer on the set's epoch `shared` (CLOCK_MONOTONIC ns), or on its first sample's
    /// instant `now_ns` when there is none.
    fn with_epoch(speed: SpeedArg, shared: Option<u64>, now_ns: u64) -> Self {
        Self {
            speed,
            epoch_ns: shared.unwrap_or(now_ns),
            shared_epoch: shared.is_some(),
            // With a shared epoch, every producer maps sensor time 0 to it, so the IMU and LDV
            // sample stamped t go out at the same instant; alone, the first sample is t₀.
            t0_ns: shared.map(|_| 0),
            started: false,
        }
    }

    /// When sample time `t_ns` is due (CLOCK_MONOTONIC ns); `None` as fast as possible.
    fn due_ns(&mut self, t_ns: u64) -> Option<u64> {
        let SpeedArg::Factor(f) = self.speed else {
            return None;
        };
        let t0 = *self.t0_ns.get_or_insert(t_ns);
        Some(self.epoch_ns + ((t_ns.saturating_sub(t0)) as f64 / f) as u64)
    }

    /// True, until the first sample goes out, when sample time `t_ns` is already past by more
    /// than the tolerance: a producer started (or restarted) into a running set with a shared
    /// epoch publishes "now", as a real sensor would, not the past. Once publishing, a late
    /// sample is published late (catching up): skipping it would lose an increment.
    fn is_stale(&self, t_ns: u64) -> bool {
        self.is_stale_at(t_ns, monotonic_ns())
    }

    /// [`Self::is_stale`] at the instant `now_ns`.
    fn is_stale_at(&self, t_ns: u64, now_ns: u64) -> bool {
        if self.started || !self.shared_epoch {
            return false;
        }
        match (self.speed, self.t0_ns) {
            (SpeedArg::Factor(f), Some(t0)) => {
                let due = self.epoch_ns + ((t_ns.saturating_sub(t0)) as f64 / f) as u64;
                now_ns > due + STALE_AFTER_NS
            }
            _ => false,
        }
    }

    /// Sleeps until sample time `t_ns` is due, beating meanwhile; `false` on SIGTERM/SIGINT.
    ///
    /// The sleep is cut into slices of at most one heartbeat interval: a producer started
    /// ahead of the set's epoch (a set whose halves start on two hosts on one shared epoch
    /// waits seconds for sensor time 0) or paced slower than its lease is waiting, not hung,
    /// and a sleep without beats of more than the lease had the supervisor kill it as hung.
    fn wait_until(
        &mut self,
        bus: &Bus,
        t_ns: u64,
        hb: &mut HeartbeatPublisher,
    ) -> Result<bool, Failure> {
        let Some(due) = self.due_ns(t_ns) else {
            return Ok(!bus.stop_requested());
        };
        self.started = true;
        loop {
            let now = monotonic_ns();
            if now >= due {
                return Ok(!bus.stop_requested());
            }
            let slice = (due - now).min(DEFAULT_INTERVAL.as_nanos() as u64);
            if !bus.wait(Duration::from_nanos(slice)) {
                return Ok(false);
            }
            hb.tick().map_err(Failure::runtime)?;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: u64 = 1_000_000_000;

    /// On the set's epoch, sensor time t is due at epoch + t / speed, for every producer alike.
    #[test]
    fn a_shared_epoch_maps_sensor_time_to_wall_time() {
        let mut p = Pacer::with_epoch(SpeedArg::Factor(1.0), Some(100 * S), 0);
        assert_eq!(p.due_ns(0), Some(100 * S));
        assert_eq!(p.due_ns(5 * S), Some(105 * S));
        let mut fast = Pacer::with_epoch(SpeedArg::Factor(20.0), Some(100 * S), 0);
        assert_eq!(fast.due_ns(20 * S), Some(101 * S));
    }

    /// Alone (no shared epoch), the first sample is due at once and the rest follow it.
    #[test]
    fn alone_the_first_sample_starts_the_clock() {
        let mut p = Pacer::with_epoch(SpeedArg::Factor(2.0), None, 7 * S);
        assert_eq!(p.due_ns(30 * S), Some(7 * S));
        assert_eq!(p.due_ns(32 * S), Some(8 * S));
        assert!(!p.is_stale_at(0, u64::MAX), "alone, nothing is stale");
    }

    /// Joining a running set: samples more than 20 ms past are skipped until one is
    /// published, then none is (a late sample is caught up on, not lost).
    #[test]
    fn a_late_joiner_skips_the_past_then_catches_up() {
        let mut p = Pacer::with_epoch(SpeedArg::Factor(1.0), Some(100 * S), 0);
        let now = 110 * S;
        assert!(p.is_stale_at(5 * S, now));
        assert!(p.is_stale_at(10 * S - STALE_AFTER_NS - 1, now));
        assert!(!p.is_stale_at(10 * S - STALE_AFTER_NS, now));
        p.started = true;
        assert!(!p.is_stale_at(5 * S, now));
    }

    /// As fast as possible: nothing is due and nothing is stale.
    #[test]
    fn max_speed_is_not_paced() {
        let mut p = Pacer::with_epoch(SpeedArg::Max, Some(100 * S), 0);
        assert_eq!(p.due_ns(5 * S), None);
        assert!(!p.is_stale_at(0, u64::MAX));
    }
}
