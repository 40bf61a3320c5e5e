//! Fault producers: a drop-in replacement for `imu-acq` / `ldv-acq` that publishes the same
//! payloads on the same bus services, from the acquisition services' own source (the embedded
//! simulator or an MCAP replay) paced in real time, and corrupts them on command-line choice. `ldvnav ctl swap` puts one in place of the real
//! acquisition service to see what the filter and the supervisor make of it.
//!
//! Data faults act inside a window of sensor time that opens `--fault-after-s` after the
//! first published sample and lasts `--fault-for-s`; every corrupted sample carries the
//! stream's `FAULT_INJECTED` status bit, so a recording shows where the faults were. Process
//! faults reproduce what a supervisor must survive: a crash after N samples, a hang right
//! after initialisation, a process that ignores SIGTERM.

use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::{Parser, ValueEnum};
use ldvnav_bus::catalogue::{Imu, Ldv};
use ldvnav_bus::health::{DEFAULT_INTERVAL, HeartbeatPublisher};
use ldvnav_bus::{Bus, Pub, monotonic_ns};
use ldvnav_samples::{ImuIncrement, LdvDoppler, imu_status, ldv_status, service_state};
use ldvnav_service::{AcqArgs, Acquired, Source, SpeedArg};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// Mixed into `--seed` for the fault noise generator.
const FAULT_NOISE_STREAM: u64 = 0x000f_a017;

/// Which sensor stream to produce.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Stream {
    /// `ImuIncrement` on ldvnav/imu/increments.
    Imu,
    /// `LdvDoppler` on ldvnav/ldv/doppler.
    Ldv,
}

/// A data fault.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Fault {
    /// Constant offset (`--bias-hz`, `--gyro-bias-deg-per-s`, `--accel-bias-m-per-s2`).
    BiasStep,
    /// Scale factor change (`--scale`).
    ScaleStep,
    /// The output freezes at its value when the fault starts.
    Stuck,
    /// Measurements flagged invalid (LDV: the `--beam` chosen).
    Dropout,
    /// Extra white noise (`--noise-hz`, `--noise-gyro-deg-per-s`, `--noise-accel-m-per-s2`).
    NoiseBurst,
    /// NaN values.
    Nan,
    /// Time stamps jump forward by `--jump-s` and stay shifted.
    TimeJump,
    /// Time stamps jump back by `--jump-s` and stay shifted.
    TimeBackwards,
    /// Only every `--rate-divisor`-th sample is published.
    RateDrop,
}

/// LDV beams a fault applies to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Beam {
    /// Forward-down beam.
    Fwd,
    /// Backward-down beam.
    Bwd,
    /// Both beams.
    Both,
}

/// Command line of `ldvnav-fault` (the acquisition services' common arguments plus faults).
#[derive(Debug, Clone, Parser)]
#[command(
    name = "ldvnav-fault",
    version,
    about = "IMU or LDV producer with injected faults"
)]
pub struct FaultArgs {
    /// Stream to produce.
    #[arg(long, value_enum)]
    pub stream: Stream,
    /// The acquisition services' arguments (bus, source, pacing). Under a supervisor,
    /// `$LDVNAV_DOMAIN` and `$LDVNAV_SERVICE_ID` stand in for a `--domain` left at its default
    /// and a missing `--id`, so `ldvnav ctl swap S -- ldvnav-fault …` needs neither.
    #[command(flatten)]
    pub acq: AcqArgs,

    /// Data fault to inject.
    #[arg(long, value_enum)]
    pub fault: Option<Fault>,
    /// Fault starts this long after the first published sample [s of sensor time].
    #[arg(long, default_value_t = 0.0)]
    pub fault_after_s: f64,
    /// Fault lasts this long [s of sensor time; default: to the end].
    #[arg(long)]
    pub fault_for_s: Option<f64>,
    /// LDV beams affected.
    #[arg(long, value_enum, default_value = "both")]
    pub beam: Beam,
    /// LDV bias step [Hz] (1 MHz ≈ 0.3 m/s along a 532 nm beam).
    #[arg(long, default_value_t = 3.0e6)]
    pub bias_hz: f64,
    /// Gyro bias step, every axis [deg/s].
    #[arg(long, default_value_t = 0.1)]
    pub gyro_bias_deg_per_s: f64,
    /// Accelerometer bias step, every axis [m/s²].
    #[arg(long, default_value_t = 0.5)]
    pub accel_bias_m_per_s2: f64,
    /// Scale factor applied by scale-step (1.1 = +10 %).
    #[arg(long, default_value_t = 1.1)]
    pub scale: f64,
    /// LDV noise-burst σ [Hz].
    #[arg(long, default_value_t = 3.0e6)]
    pub noise_hz: f64,
    /// Gyro noise-burst σ per axis [deg/s].
    #[arg(long, default_value_t = 1.0)]
    pub noise_gyro_deg_per_s: f64,
    /// Accelerometer noise-burst σ per axis [m/s²].
    #[arg(long, default_value_t = 2.0)]
    pub noise_accel_m_per_s2: f64,
    /// Size of a time jump [s].
    #[arg(long, default_value_t = 1.0)]
    pub jump_s: f64,
    /// rate-drop keeps one sample in this many.
    #[arg(long, default_value_t = 10)]
    pub rate_divisor: u64,

    /// Crash (abort) after publishing this many samples (0: before reporting READY).
    #[arg(long)]
    pub crash_after: Option<u64>,
    /// Take this long to initialise before reporting READY [ms] (a slow start).
    #[arg(long, default_value_t = 0)]
    pub init_delay_ms: u64,
    /// Report READY, then hang: no samples, no heartbeats, no reaction to SIGTERM.
    #[arg(long)]
    pub hang_after_init: bool,
    /// Ignore SIGTERM (the supervisor must SIGKILL after its grace period).
    #[arg(long)]
    pub ignore_sigterm: bool,
}

/// How a run ended (the services' exit-code contract).
#[derive(Debug)]
pub enum Exit {
    /// Stopped on request or end of the scenario (0).
    Done,
    /// Usage or configuration (2).
    Config(anyhow::Error),
    /// Bus setup (3).
    Bus(anyhow::Error),
    /// Runtime error (1).
    Runtime(anyhow::Error),
}

impl Exit {
    /// The process exit code.
    pub fn code(&self) -> u8 {
        match self {
            Exit::Done => 0,
            Exit::Runtime(_) => 1,
            Exit::Config(_) => 2,
            Exit::Bus(_) => 3,
        }
    }
}

/// The fault settings, converted to SI once.
#[derive(Debug, Clone, Copy)]
struct Injector {
    fault: Option<Fault>,
    start_after_ns: u64,
    length_ns: Option<u64>,
    beam: Beam,
    bias_hz: f64,
    gyro_bias_rad: f64,
    accel_bias: f64,
    scale: f64,
    noise_hz: f64,
    noise_gyro_rad: f64,
    noise_accel: f64,
    jump_ns: u64,
    rate_divisor: u64,
}

impl Injector {
    fn new(a: &FaultArgs) -> Result<Self> {
        let secs = |what: &str, s: f64| -> Result<u64> {
            if !(s.is_finite() && s >= 0.0) {
                bail!("{what}: {s} is not a non-negative number of seconds");
            }
            Ok((s * 1e9).round() as u64)
        };
        if a.rate_divisor == 0 {
            bail!("--rate-divisor must be at least 1");
        }
        for (what, v) in [
            ("--bias-hz", a.bias_hz),
            ("--gyro-bias-deg-per-s", a.gyro_bias_deg_per_s),
            ("--accel-bias-m-per-s2", a.accel_bias_m_per_s2),
            ("--scale", a.scale),
            ("--noise-hz", a.noise_hz),
            ("--noise-gyro-deg-per-s", a.noise_gyro_deg_per_s),
            ("--noise-accel-m-per-s2", a.noise_accel_m_per_s2),
        ] {
            if !v.is_finite() {
                bail!("{what}: {v} is not a finite number");
            }
        }
        Ok(Self {
            fault: a.fault,
            start_after_ns: secs("--fault-after-s", a.fault_after_s)?,
            length_ns: a
                .fault_for_s
                .map(|s| secs("--fault-for-s", s))
                .transpose()?,
            beam: a.beam,
            bias_hz: a.bias_hz,
            gyro_bias_rad: a.gyro_bias_deg_per_s.to_radians(),
            accel_bias: a.accel_bias_m_per_s2,
            scale: a.scale,
            noise_hz: a.noise_hz,
            noise_gyro_rad: a.noise_gyro_deg_per_s.to_radians(),
            noise_accel: a.noise_accel_m_per_s2,
            jump_ns: secs("--jump-s", a.jump_s)?,
            rate_divisor: a.rate_divisor,
        })
    }

    /// Whether sensor time `t_ns` is inside the fault window opened by the first sample at
    /// `first_ns`.
    fn active(&self, first_ns: u64, t_ns: u64) -> bool {
        let Some(_) = self.fault else { return false };
        let start = first_ns.saturating_add(self.start_after_ns);
        t_ns >= start
            && self
                .length_ns
                .is_none_or(|l| t_ns < start.saturating_add(l))
    }
}

/// State that faults carry from sample to sample.
struct FaultState {
    rng: ChaCha8Rng,
    stuck_imu: Option<ImuIncrement>,
    stuck_ldv: Option<LdvDoppler>,
    in_window: u64,
}

impl FaultState {
    /// The fault acting on this sample (counted into the window), or None outside the window,
    /// where a stuck value is forgotten so the next window freezes at its own onset.
    fn enter(&mut self, inj: &Injector, on: bool) -> Option<Fault> {
        let f = inj.fault.filter(|_| on);
        if f.is_some() {
            self.in_window += 1;
        } else {
            self.stuck_imu = None;
            self.stuck_ldv = None;
        }
        f
    }

    /// Whether a rate drop lets this sample of the window through (the first of every N).
    fn kept(&self, inj: &Injector, f: Fault) -> bool {
        f != Fault::RateDrop || (self.in_window - 1).is_multiple_of(inj.rate_divisor)
    }
}

fn shift_time(t_ns: u64, f: Fault, jump_ns: u64) -> u64 {
    match f {
        Fault::TimeJump => t_ns.saturating_add(jump_ns),
        Fault::TimeBackwards => t_ns.saturating_sub(jump_ns),
        _ => t_ns,
    }
}

/// Applies the fault to one LDV sample; `None` when it is not to be published.
fn corrupt_ldv(
    inj: &Injector,
    st: &mut FaultState,
    mut s: LdvDoppler,
    on: bool,
) -> Option<LdvDoppler> {
    let Some(f) = st.enter(inj, on) else {
        return Some(s);
    };
    let (fwd, bwd) = match inj.beam {
        Beam::Fwd => (true, false),
        Beam::Bwd => (false, true),
        Beam::Both => (true, true),
    };
    let stuck = *st.stuck_ldv.get_or_insert(s);
    let mut each = |v: &mut f64, valid_bit: u32, status: &mut u32, stuck_v: f64| match f {
        Fault::BiasStep => *v += inj.bias_hz,
        Fault::ScaleStep => *v *= inj.scale,
        Fault::Stuck => *v = stuck_v,
        Fault::Dropout => {
            *v = 0.0;
            *status &= !valid_bit;
        }
        Fault::NoiseBurst => *v += inj.noise_hz * st.rng.sample::<f64, _>(StandardNormal),
        Fault::Nan => *v = f64::NAN,
        _ => {}
    };
    if fwd {
        each(
            &mut s.doppler_fwd_hz,
            ldv_status::FWD_VALID,
            &mut s.status,
            stuck.doppler_fwd_hz,
        );
    }
    if bwd {
        each(
            &mut s.doppler_bwd_hz,
            ldv_status::BWD_VALID,
            &mut s.status,
            stuck.doppler_bwd_hz,
        );
    }
    if !st.kept(inj, f) {
        return None;
    }
    s.t_ns = shift_time(s.t_ns, f, inj.jump_ns);
    s.status |= ldv_status::FAULT_INJECTED;
    Some(s)
}

/// Applies the fault to one IMU sample; `None` when it is not to be published.
fn corrupt_imu(
    inj: &Injector,
    st: &mut FaultState,
    mut s: ImuIncrement,
    on: bool,
) -> Option<ImuIncrement> {
    let Some(f) = st.enter(inj, on) else {
        return Some(s);
    };
    let dt = s.interval_ns as f64 * 1e-9;
    let stuck = *st.stuck_imu.get_or_insert(s);
    for k in 0..3 {
        match f {
            // Increments integrate rates over the interval: a rate bias adds bias × dt.
            Fault::BiasStep => {
                s.dtheta_rad[k] += inj.gyro_bias_rad * dt;
                s.dv_m_per_s[k] += inj.accel_bias * dt;
            }
            Fault::ScaleStep => {
                s.dtheta_rad[k] *= inj.scale;
                s.dv_m_per_s[k] *= inj.scale;
            }
            Fault::Stuck => {
                s.dtheta_rad[k] = stuck.dtheta_rad[k];
                s.dv_m_per_s[k] = stuck.dv_m_per_s[k];
            }
            Fault::Dropout => {
                s.dtheta_rad[k] = 0.0;
                s.dv_m_per_s[k] = 0.0;
            }
            // White rate noise of σ integrates to σ·dt over one interval here (a burst is
            // meant to be gross, not a calibrated random walk).
            Fault::NoiseBurst => {
                s.dtheta_rad[k] +=
                    inj.noise_gyro_rad * dt * st.rng.sample::<f64, _>(StandardNormal);
                s.dv_m_per_s[k] += inj.noise_accel * dt * st.rng.sample::<f64, _>(StandardNormal);
            }
            Fault::Nan => {
                s.dtheta_rad[k] = f64::NAN;
                s.dv_m_per_s[k] = f64::NAN;
            }
            _ => {}
        }
    }
    if f == Fault::Dropout {
        s.status &= !(imu_status::GYRO_VALID | imu_status::ACCEL_VALID);
    }
    if !st.kept(inj, f) {
        return None;
    }
    s.t_ns = shift_time(s.t_ns, f, inj.jump_ns);
    s.status |= imu_status::FAULT_INJECTED;
    Some(s)
}

enum Port {
    Imu(Pub<Imu>),
    Ldv(Pub<Ldv>),
}

impl Port {
    fn wait_for_subscribers(&self, bus: &Bus, n: usize) -> bool {
        match self {
            Port::Imu(p) => p.wait_for_subscribers(bus, n, Duration::MAX),
            Port::Ldv(p) => p.wait_for_subscribers(bus, n, Duration::MAX),
        }
    }
    fn notify_pending(&mut self) -> Result<(), ldvnav_bus::BusError> {
        match self {
            Port::Imu(p) => p.notify_pending(),
            Port::Ldv(p) => p.notify_pending(),
        }
    }
    fn dropped(&self) -> u64 {
        match self {
            Port::Imu(p) => p.dropped(),
            Port::Ldv(p) => p.dropped(),
        }
    }
}

/// For the binary's `main` (`ldvnav fault`, `ldvnav-fault`), before [`run`]: SIGINT, and
/// SIGTERM unless `--ignore-sigterm`, set the bus's stop flag (a graceful stop, exit 0). With
/// `--ignore-sigterm` SIGTERM is caught and dropped, so it does nothing at all and the
/// supervisor must SIGKILL after its grace period.
pub fn install_signals(a: &FaultArgs) -> std::io::Result<()> {
    use signal_hook::consts::{SIGINT, SIGTERM};
    if a.ignore_sigterm {
        signal_hook::flag::register(SIGINT, ldvnav_bus::stop_flag())?;
        let nobody_reads = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        signal_hook::flag::register(SIGTERM, nobody_reads)?;
        Ok(())
    } else {
        ldvnav_bus::install_stop_signals()
    }
}

/// Runs the producer until SIGTERM/SIGINT (see [`install_signals`]) or the end of the
/// scenario.
pub fn run(a: &FaultArgs) -> Exit {
    match run_inner(a) {
        Ok(()) => Exit::Done,
        Err(e) => e,
    }
}

/// The acquisition services' default `--domain`.
const DEFAULT_DOMAIN: &str = "vehicle";

/// A runtime failure as this tool's exit.
fn failure(f: ldvnav_service::Failure) -> Exit {
    match f.code {
        ldvnav_service::exit::CONFIG => Exit::Config(f.error),
        ldvnav_service::exit::BUS => Exit::Bus(f.error),
        _ => Exit::Runtime(f.error),
    }
}

fn run_inner(a: &FaultArgs) -> Result<(), Exit> {
    let inj = Injector::new(a).map_err(Exit::Config)?;
    if a.acq.stamps.is_some() {
        return Err(Exit::Config(anyhow::anyhow!(
            "--stamps is for latency benchmarks of the real acquisition services"
        )));
    }
    let mut bus_args = a.acq.bus.clone();
    if let Ok(d) = std::env::var("LDVNAV_DOMAIN")
        && bus_args.domain == DEFAULT_DOMAIN
    {
        bus_args.domain = d;
    }
    bus_args.id = bus_args
        .id
        .or_else(|| std::env::var("LDVNAV_SERVICE_ID").ok());
    let name = match a.stream {
        Stream::Imu => "imu-acq",
        Stream::Ldv => "ldv-acq",
    };
    let epoch_ns = match std::env::var("LDVNAV_EPOCH_NS") {
        Ok(v) => v
            .parse::<u64>()
            .with_context(|| format!("LDVNAV_EPOCH_NS={v:?} is not a CLOCK_MONOTONIC ns value"))
            .map_err(Exit::Config)?,
        Err(_) => monotonic_ns(),
    };
    // The acquisition services' own source (simulator or MCAP replay): the same samples the
    // real producer would publish, before the injector touches them.
    let source = Source::open(&a.acq.source).map_err(failure)?;
    let stream = a.stream;
    let mut samples = source.filter(move |s| is_stream(s, stream));

    let (bus, id) = bus_args.open(name).map_err(failure)?;
    let bus_err = |e: ldvnav_bus::BusError| Exit::Bus(e.into());
    let mut beat = HeartbeatPublisher::new(&bus, &id, DEFAULT_INTERVAL).map_err(bus_err)?;
    let mut port = match a.stream {
        Stream::Imu => Port::Imu(Pub::new(&bus).map_err(bus_err)?),
        Stream::Ldv => Port::Ldv(Pub::new(&bus).map_err(bus_err)?),
    };

    // Heartbeats go on during a slow start: STARTING is a live state, not a hang.
    let init_done = std::time::Instant::now() + Duration::from_millis(a.init_delay_ms);
    while std::time::Instant::now() < init_done {
        beat.tick().map_err(bus_err)?;
        std::thread::sleep(Duration::from_millis(10));
    }
    if a.crash_after == Some(0) {
        std::process::abort();
    }

    // A restarted or swapped-in producer joins a running set: skip what lies in the past of
    // the set's epoch so its samples continue at "now" instead of replaying the drive.
    let speed = match a.acq.speed {
        SpeedArg::Factor(x) => Some(x),
        SpeedArg::Max => None,
    };
    let now_sensor_ns = |x: f64| (monotonic_ns().saturating_sub(epoch_ns) as f64 * x) as u64;
    let skip_before = speed.map_or(0, now_sensor_ns);
    let pending = samples.by_ref().find(|s| t_ns(s) >= skip_before);

    if a.hang_after_init {
        beat.set_state(service_state::READY).map_err(bus_err)?;
        // A deadlock: nothing published, no heartbeat, signals never looked at.
        loop {
            std::thread::sleep(Duration::from_secs(3600));
        }
    }
    if a.acq.wait_subscribers > 0 {
        beat.publish_now().map_err(bus_err)?;
        if !port.wait_for_subscribers(&bus, a.acq.wait_subscribers) {
            return Ok(());
        }
    }
    beat.set_state(service_state::READY).map_err(bus_err)?;

    let mut st = FaultState {
        // Its own stream, so fault noise is not the simulator's noise drawn again.
        rng: ChaCha8Rng::seed_from_u64(a.acq.source.seed ^ FAULT_NOISE_STREAM),
        stuck_imu: None,
        stuck_ldv: None,
        in_window: 0,
    };
    let mut first_ns: Option<u64> = None;
    let mut sent = 0u64;
    let mut samples = pending.into_iter().chain(samples);
    loop {
        let Some(s) = samples.next() else {
            port.notify_pending().map_err(|e| Exit::Runtime(e.into()))?;
            beat.stopping();
            return Ok(());
        };
        let t = t_ns(&s);
        if let Some(x) = speed {
            let due = epoch_ns.saturating_add((t as f64 / x) as u64);
            let now = monotonic_ns();
            if due > now && !bus.wait(Duration::from_nanos(due - now)) {
                beat.stopping();
                return Ok(());
            }
        } else if bus.stop_requested() {
            beat.stopping();
            return Ok(());
        }
        let first = *first_ns.get_or_insert(t);
        let on = inj.active(first, t);
        let published = match (&mut port, s) {
            (Port::Imu(p), Acquired::Imu(x)) => match corrupt_imu(&inj, &mut st, x, on) {
                Some(y) => p.send(&y).map(|_| true),
                None => Ok(false),
            },
            (Port::Ldv(p), Acquired::Ldv(x)) => match corrupt_ldv(&inj, &mut st, x, on) {
                Some(y) => p.send(&y).map(|_| true),
                None => Ok(false),
            },
            _ => Ok(false),
        }
        .map_err(|e| Exit::Runtime(e.into()))?;
        if published {
            sent += 1;
            if speed.is_some() {
                // Paced: announce every sample at once, whatever the delivery policy.
                port.notify_pending().map_err(|e| Exit::Runtime(e.into()))?;
            }
        }
        if a.crash_after.is_some_and(|n| sent >= n) {
            // A crash, not an exit: no heartbeat STOPPING, no cleanup of bus resources.
            std::process::abort();
        }
        beat.set_counters(sent, 0, port.dropped());
        beat.tick().map_err(|e| Exit::Runtime(e.into()))?;
    }
}

fn is_stream(s: &Acquired, stream: Stream) -> bool {
    matches!(
        (s, stream),
        (Acquired::Imu(_), Stream::Imu) | (Acquired::Ldv(_), Stream::Ldv)
    )
}

fn t_ns(s: &Acquired) -> u64 {
    match s {
        Acquired::Imu(x) => x.t_ns,
        Acquired::Ldv(x) => x.t_ns,
        Acquired::Gps(x) => x.t_ns,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(extra: &[&str]) -> FaultArgs {
        let mut v = vec!["ldvnav-fault", "--stream", "ldv", "--scenario", "x.toml"];
        v.extend_from_slice(extra);
        FaultArgs::try_parse_from(v).unwrap()
    }

    fn ldv(t_ns: u64) -> LdvDoppler {
        LdvDoppler {
            t_ns,
            seq: t_ns / 10_000_000,
            doppler_fwd_hz: 1.0e7,
            doppler_bwd_hz: 1.1e7,
            status: ldv_status::BOTH_VALID,
            reserved: 0,
        }
    }

    fn state() -> FaultState {
        FaultState {
            rng: ChaCha8Rng::seed_from_u64(1),
            stuck_imu: None,
            stuck_ldv: None,
            in_window: 0,
        }
    }

    #[test]
    fn window_opens_after_first_sample() {
        let inj = Injector::new(&args(&[
            "--fault",
            "nan",
            "--fault-after-s",
            "1",
            "--fault-for-s",
            "2",
        ]))
        .unwrap();
        let first = 5_000_000_000;
        assert!(!inj.active(first, first + 999_999_999));
        assert!(inj.active(first, first + 1_000_000_000));
        assert!(inj.active(first, first + 2_999_999_999));
        assert!(!inj.active(first, first + 3_000_000_000));
    }

    #[test]
    fn one_beam_dropout_keeps_the_other() {
        let inj = Injector::new(&args(&["--fault", "dropout", "--beam", "bwd"])).unwrap();
        let out = corrupt_ldv(&inj, &mut state(), ldv(10), true).unwrap();
        assert_eq!(out.status & ldv_status::BOTH_VALID, ldv_status::FWD_VALID);
        assert_eq!(out.doppler_fwd_hz, 1.0e7);
        assert_ne!(out.status & ldv_status::FAULT_INJECTED, 0);
        let clean = corrupt_ldv(&inj, &mut state(), ldv(10), false).unwrap();
        assert_eq!(clean, ldv(10));
    }

    #[test]
    fn stuck_freezes_at_onset_and_time_faults_shift() {
        let inj = Injector::new(&args(&["--fault", "stuck"])).unwrap();
        let mut st = state();
        let a = corrupt_ldv(&inj, &mut st, ldv(10), true).unwrap();
        let mut later = ldv(20);
        later.doppler_fwd_hz = 5.0;
        let b = corrupt_ldv(&inj, &mut st, later, true).unwrap();
        assert_eq!(a.doppler_fwd_hz, b.doppler_fwd_hz);
        let inj = Injector::new(&args(&["--fault", "time-backwards", "--jump-s", "0.5"])).unwrap();
        let out = corrupt_ldv(&inj, &mut state(), ldv(2_000_000_000), true).unwrap();
        assert_eq!(out.t_ns, 1_500_000_000);
    }

    #[test]
    fn rate_drop_keeps_one_in_n() {
        let inj = Injector::new(&args(&["--fault", "rate-drop", "--rate-divisor", "4"])).unwrap();
        let mut st = state();
        let kept = (0..40)
            .filter(|&i| corrupt_ldv(&inj, &mut st, ldv(i * 10), true).is_some())
            .count();
        assert_eq!(kept, 10);
    }

    #[test]
    fn imu_bias_step_is_rate_times_interval() {
        let inj = Injector::new(&FaultArgs {
            stream: Stream::Imu,
            ..args(&["--fault", "bias-step", "--gyro-bias-deg-per-s", "1"])
        })
        .unwrap();
        let s = ImuIncrement {
            interval_ns: 5_000_000,
            status: imu_status::GYRO_VALID | imu_status::ACCEL_VALID,
            ..Default::default()
        };
        let out = corrupt_imu(&inj, &mut state(), s, true).unwrap();
        assert!((out.dtheta_rad[2] - 1f64.to_radians() * 0.005).abs() < 1e-15);
    }

    #[test]
    fn bad_values_are_refused() {
        assert!(Injector::new(&args(&["--rate-divisor", "0"])).is_err());
        assert!(Injector::new(&args(&["--fault-after-s=-1"])).is_err());
        assert!(FaultArgs::try_parse_from(["ldvnav-fault", "--stream", "gps"]).is_err());
        assert!(FaultArgs::try_parse_from(["f", "--stream", "imu", "--speed", "0"]).is_err());
    }
}
