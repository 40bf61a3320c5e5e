//! The `device` source of `imu-acq` and `ldv-acq`: frames from hardware over a serial line or
//! UDP (docs/devices.md), parsed by `ldvnav-devices`, stamped with the device's own clock
//! mapped to the set's sensor time, and published as they arrive (no pacing: the device is the
//! clock).
//!
//! Sensor time here is host time: (CLOCK_MONOTONIC − `LDVNAV_EPOCH_NS`) × `--speed` (the same
//! mapping the paced sources publish by, so a set mixing sources stays on one axis; `--speed`
//! other than 1 is for emulated devices only). The clock fit runs on that axis.

use std::io::Read as _;
use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::Context as _;
use clap::{Args, ValueEnum};
use ldvnav_bus::catalogue::Topic;
use ldvnav_bus::health::{DEFAULT_INTERVAL, HeartbeatPublisher};
use ldvnav_bus::{Pub, monotonic_ns};
use ldvnav_devices::frame::{imu_flags, ldv_flags};
use ldvnav_devices::{
    AxisMap, ClockSync, DeviceKind, Frame, ImuDifferencer, Parsed, ParserStats, StreamParser,
    SyncConfig, XsensIncrements, XsensParser, XsensStats, beam_frequency_hz,
};
use ldvnav_samples::{ImuIncrement, LdvDoppler, imu_status, ldv_status, service_state};
use serde::Serialize;

use crate::{Failure, SpeedArg};

/// `--transport`.
#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum TransportKind {
    /// UDP datagrams to `--udp-bind`.
    Udp,
    /// A serial line (`--serial-path`, `--serial-baud`, `--serial-parity`).
    Serial,
}

/// `--serial-parity`.
#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub enum ParityArg {
    /// No parity bit.
    None,
    /// Even parity.
    Even,
    /// Odd parity.
    Odd,
}

/// `--format`: the device's wire format (docs/devices.md).
#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum DeviceFormat {
    /// ldvnav's own IMU and LDV counter frames (CRC-32, sync words).
    Ldvnav,
    /// The Xsens MTi MTData2 message of the XBus protocol (IMU only): PacketCounter,
    /// SampleTimeFine, DeltaQ, DeltaV, StatusWord.
    XsensMtdata2,
}

/// Arguments of the `device` source.
#[derive(Args, Debug, Clone)]
pub struct DeviceArgs {
    /// Device link (device source).
    #[arg(long, value_enum, default_value = "udp")]
    pub transport: TransportKind,
    /// Address to receive the device's datagrams on (udp).
    #[arg(long, default_value = "127.0.0.1:47100")]
    pub udp_bind: String,
    /// Serial device, e.g. /dev/ttyUSB0 (serial).
    #[arg(long)]
    pub serial_path: Option<PathBuf>,
    /// Serial line rate [baud] (serial).
    #[arg(long, default_value_t = 460_800)]
    pub serial_baud: u32,
    /// Serial parity (serial).
    #[arg(long, value_enum, default_value = "none")]
    pub serial_parity: ParityArg,
    /// Wire format of the device's frames.
    #[arg(long, value_enum, default_value = "ldvnav")]
    pub format: DeviceFormat,
    /// IMU sensor axes → body axes (right, forward, up), as the signed sensor axis of each
    /// body axis (xsens-mtdata2; the default is a sensor mounted x forward, y left, z up).
    #[arg(long, default_value = "-y,x,z")]
    pub imu_axes: AxisMap,
    /// Device clock rate [Hz] (default: IMU 10 MHz, LDV counter 100 MHz, xsens-mtdata2 10 kHz,
    /// its SampleTimeFine).
    #[arg(long)]
    pub tick_hz: Option<f64>,
    /// LDV counter's reference clock [Hz] (gate ticks).
    #[arg(long, default_value_t = 100e6)]
    pub ref_hz: f64,
    /// Nominal frame rate [Hz] (default: IMU 200, LDV 100): a silence of 5 periods is a gap.
    #[arg(long)]
    pub frame_rate_hz: Option<f64>,
    /// Fixed link latency subtracted from every stamp [s] (the least delay the clock fit cannot
    /// see: on a serial line at least a frame's transmission time; docs/devices.md).
    #[arg(long, default_value_t = 0.0)]
    pub latency_s: f64,
    /// Write the device counters as JSON to this file every second and at exit.
    #[arg(long)]
    pub device_stats: Option<PathBuf>,
}

/// The counters of a device link (the stats file; the heartbeat carries their sums).
#[derive(Debug, Clone, Default, Serialize)]
pub struct DeviceStats {
    /// `imu` or `ldv`.
    pub device: String,
    /// The stream parser's counters (CRC errors, short frames, sequence gaps, ...).
    #[serde(flatten)]
    pub parser: ParserStats,
    /// Samples published.
    pub published: u64,
    /// Reads that filled the whole buffer (the reader fell behind) plus samples the bus
    /// dropped.
    pub overruns: u64,
    /// Frames refused after decoding (a stamp before the epoch, a gate of zero ticks).
    pub refused: u64,
    /// IMU frames lost in transport whose motion a later increment carries (ldvnav frames:
    /// from the accumulators; xsens-mtdata2: filled from the neighbours' increments).
    pub bridged: u64,
    /// Frames that only restarted the IMU's differences (the first after a start or a gap
    /// longer than the bridge).
    pub restarted: u64,
    /// Silences (pulled cable) so far.
    pub silences: u64,
    /// Silent now.
    pub silent: bool,
    /// Clock fit locked.
    pub sync_locked: bool,
    /// Times the clock fit was lost.
    pub sync_lost: u64,
    /// The fit's least-delay residual [µs] (bound of the stamp error inside the window).
    pub sync_residual_us: f64,
    /// Fitted device clock rate error [ppm].
    pub sync_drift_ppm: f64,
    /// The Xsens parser's own counters (xsens-mtdata2 only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub xsens: Option<XsensStats>,
}

/// The stream parser of the link's format.
enum Parser {
    Native(StreamParser),
    Xsens(XsensParser),
}

impl Parser {
    fn push(&mut self, b: &[u8], out: &mut Vec<Parsed>) {
        match self {
            Parser::Native(p) => p.push(b, out),
            Parser::Xsens(p) => p.push(b, out),
        }
    }
    fn stats(&self) -> ParserStats {
        match self {
            Parser::Native(p) => p.stats(),
            Parser::Xsens(p) => p.stats(),
        }
    }
    /// Drops a partial frame at a silence; an Xsens message that only waited for the next
    /// bytes is judged first and may come out.
    fn flush_partial(&mut self, out: &mut Vec<Parsed>) {
        match self {
            Parser::Native(p) => p.flush_partial(),
            Parser::Xsens(p) => p.flush_partial(out),
        }
    }
}

enum Link {
    Udp(UdpSocket),
    /// The port, `None` while it is gone (a USB adapter unplugged: reopened every 0.5 s, the
    /// silence meanwhile a flagged gap), and what reopens it.
    Serial {
        port: Option<Box<dyn serialport::SerialPort>>,
        args: DeviceArgs,
        retry_ns: u64,
    },
}

/// How long one read waits before the loop beats and checks for a stop.
const READ_TIMEOUT: Duration = Duration::from_millis(5);

fn open_serial(a: &DeviceArgs) -> anyhow::Result<Box<dyn serialport::SerialPort>> {
    let path = a
        .serial_path
        .as_ref()
        .context("--transport serial needs --serial-path")?;
    let parity = match a.serial_parity {
        ParityArg::None => serialport::Parity::None,
        ParityArg::Even => serialport::Parity::Even,
        ParityArg::Odd => serialport::Parity::Odd,
    };
    serialport::new(path.to_string_lossy(), a.serial_baud)
        .parity(parity)
        .data_bits(serialport::DataBits::Eight)
        .stop_bits(serialport::StopBits::One)
        .flow_control(serialport::FlowControl::None)
        .timeout(READ_TIMEOUT)
        .open()
        .with_context(|| format!("--serial-path {}", path.display()))
}

impl Link {
    fn open(a: &DeviceArgs) -> Result<Self, Failure> {
        match a.transport {
            TransportKind::Udp => {
                let s = UdpSocket::bind(&a.udp_bind)
                    .with_context(|| format!("--udp-bind {}", a.udp_bind))
                    .map_err(Failure::config)?;
                s.set_read_timeout(Some(READ_TIMEOUT))
                    .map_err(Failure::runtime)?;
                Ok(Link::Udp(s))
            }
            // The first open must work: a wrong path is a configuration error.
            TransportKind::Serial => Ok(Link::Serial {
                port: Some(open_serial(a).map_err(Failure::config)?),
                args: a.clone(),
                retry_ns: 0,
            }),
        }
    }

    /// Bytes read into `buf` (0 after the timeout, or while a serial port is gone).
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let transient = |e: &std::io::Error| {
            matches!(
                e.kind(),
                std::io::ErrorKind::TimedOut
                    | std::io::ErrorKind::WouldBlock
                    | std::io::ErrorKind::Interrupted
            )
        };
        match self {
            Link::Udp(s) => match s.recv(buf) {
                Err(e) if transient(&e) => Ok(0),
                r => r,
            },
            Link::Serial {
                port,
                args,
                retry_ns,
            } => {
                let now = monotonic_ns();
                let Some(p) = port else {
                    if now >= *retry_ns {
                        match open_serial(args) {
                            Ok(p) => {
                                tracing::info!("serial port reopened");
                                *port = Some(p);
                            }
                            Err(_) => *retry_ns = now + 500_000_000,
                        }
                    }
                    std::thread::sleep(READ_TIMEOUT);
                    return Ok(0);
                };
                match p.read(buf) {
                    Err(e) if transient(&e) => Ok(0),
                    Err(e) => {
                        tracing::warn!("serial port: {e} (unplugged?): reopening every 0.5 s");
                        *port = None;
                        *retry_ns = now + 500_000_000;
                        Ok(0)
                    }
                    r => r,
                }
            }
        }
    }
}

/// What turning frames into payloads needs besides the frame.
pub(crate) struct Convert<'a> {
    imu: &'a mut ImuDifferencer,
    xsens: &'a mut XsensIncrements,
    ref_hz: f64,
    sync: &'a ClockSync,
    /// IMU frames lost in transport whose motion this increment carries.
    bridged: u64,
}

/// Device frame → payload, with the stamp already mapped.
pub(crate) trait FromFrame: Sized {
    fn from_frame(p: &Parsed, t_ns: u64, c: &mut Convert) -> Option<Self>;
}

impl FromFrame for ImuIncrement {
    fn from_frame(p: &Parsed, t_ns: u64, c: &mut Convert) -> Option<Self> {
        let (d, gyro_valid, accel_valid) = match p.frame {
            Frame::Imu(f) => (
                c.imu.next(&f, p.seq)?,
                f.status & imu_flags::GYRO_VALID != 0,
                f.status & imu_flags::ACCEL_VALID != 0,
            ),
            Frame::Xsens(f) => (c.xsens.next(&f, p.seq)?, f.gyro_valid(), f.accel_valid()),
            Frame::Ldv(_) => return None,
        };
        c.bridged += d.bridged;
        let mut status = 0;
        if gyro_valid {
            status |= imu_status::GYRO_VALID;
        }
        if accel_valid {
            status |= imu_status::ACCEL_VALID;
        }
        Some(ImuIncrement {
            t_ns,
            seq: p.seq,
            interval_ns: c.sync.duration_ns(d.interval_ticks).round() as u64,
            dtheta_rad: d.dtheta_rad,
            dv_m_per_s: d.dv_m_per_s,
            status,
            reserved: 0,
        })
    }
}

impl FromFrame for LdvDoppler {
    fn from_frame(p: &Parsed, t_ns: u64, c: &mut Convert) -> Option<Self> {
        let ref_hz = c.ref_hz;
        let Frame::Ldv(f) = p.frame else { return None };
        let beam = |b: &ldvnav_devices::BeamCount, valid: u16, neg: u16| -> f64 {
            if f.status & valid == 0 {
                return f64::NAN;
            }
            match beam_frequency_hz(b, ref_hz) {
                Some(hz) if f.status & neg != 0 => -hz,
                Some(hz) => hz,
                None => f64::NAN,
            }
        };
        let fwd = beam(&f.fwd, ldv_flags::FWD_VALID, ldv_flags::FWD_NEGATIVE);
        let bwd = beam(&f.bwd, ldv_flags::BWD_VALID, ldv_flags::BWD_NEGATIVE);
        let mut status = 0;
        if fwd.is_finite() {
            status |= ldv_status::FWD_VALID;
        }
        if bwd.is_finite() {
            status |= ldv_status::BWD_VALID;
        }
        Some(LdvDoppler {
            t_ns,
            seq: p.seq,
            doppler_fwd_hz: fwd,
            doppler_bwd_hz: bwd,
            status,
            reserved: 0,
        })
    }
}

/// The acquisition loop of the device source.
pub(crate) fn run_device<T: Topic>(
    name: &str,
    a: &crate::AcqArgs,
    kind: DeviceKind,
) -> Result<(), Failure>
where
    T::Payload: FromFrame + crate::acq::Stamped,
{
    let d = &a.device;
    let speed = match a.speed {
        SpeedArg::Factor(f) => f,
        SpeedArg::Max => {
            return Err(Failure::config(anyhow::anyhow!(
                "--source device: --speed max has no meaning (the device sets the pace)"
            )));
        }
    };
    let xsens = d.format == DeviceFormat::XsensMtdata2;
    if xsens && kind != DeviceKind::Imu {
        return Err(Failure::config(anyhow::anyhow!(
            "{name}: --format xsens-mtdata2 is an IMU format; an LDV counter sends ldvnav frames"
        )));
    }
    let (tick_default, rate_default) = match kind {
        DeviceKind::Imu if xsens => (ldvnav_devices::xsens::SAMPLE_TIME_FINE_HZ, 200.0),
        DeviceKind::Imu => (10e6, 200.0),
        DeviceKind::Ldv => (100e6, 100.0),
    };
    let tick_hz = d.tick_hz.unwrap_or(tick_default);
    // The Xsens parser's ticks are SampleTimeFine's, subdivided (its regular-rate line).
    let fit_tick_hz = if xsens {
        tick_hz * ldvnav_devices::xsens::SUB_TICKS as f64
    } else {
        tick_hz
    };
    let rate_hz = d.frame_rate_hz.unwrap_or(rate_default);
    for (key, v) in [
        ("--tick-hz", tick_hz),
        ("--ref-hz", d.ref_hz),
        ("--frame-rate-hz", rate_hz),
    ] {
        if !(v.is_finite() && v > 0.0) {
            return Err(Failure::config(anyhow::anyhow!(
                "{key} {v}: a positive rate"
            )));
        }
    }
    if !(d.latency_s.is_finite() && d.latency_s >= 0.0) {
        return Err(Failure::config(anyhow::anyhow!(
            "--latency-s {}: a non-negative latency",
            d.latency_s
        )));
    }
    let epoch_ns: i64 = match std::env::var("LDVNAV_EPOCH_NS") {
        Ok(v) => v.parse().map_err(|_| {
            Failure::config(anyhow::anyhow!("LDVNAV_EPOCH_NS={v:?} is not a ns count"))
        })?,
        Err(_) => 0,
    };
    let mut link = Link::open(d)?;
    let (bus, id) = a.bus.open(name)?;
    let mut out = Pub::<T>::new(&bus).map_err(Failure::bus)?;
    let mut hb = HeartbeatPublisher::new(&bus, &id, DEFAULT_INTERVAL).map_err(Failure::bus)?;
    hb.set_state(service_state::READY).map_err(Failure::bus)?;

    let mut parser = if xsens {
        Parser::Xsens(XsensParser::new())
    } else {
        Parser::Native(StreamParser::new(kind))
    };
    let mut cfg = SyncConfig::for_tick_hz(fit_tick_hz);
    cfg.latency_ns = d.latency_s * 1e9;
    let mut sync = ClockSync::new(cfg);
    let mut stats = DeviceStats {
        device: match kind {
            DeviceKind::Imu => "imu".into(),
            DeviceKind::Ldv => "ldv".into(),
        },
        ..DeviceStats::default()
    };
    // Silence: 5 periods of the device, and never under 200 ms of wall time: a descheduled
    // reader or sender on a loaded machine is not a pulled cable (at load 7 on 2 cores a 50 ms
    // floor counted a third silence in the devices test), and 200 ms is the bus input's floor
    // for the same reason (ldvnav_bus::input).
    let silence_ns = ((5.0 / rate_hz / speed * 1e9) as u64).max(200_000_000);
    let mut buf = vec![0u8; 65536];
    let mut frames: Vec<Parsed> = Vec::new();
    let mut last_bytes_ns: Option<u64> = None;
    let mut last_t: Option<u64> = None;
    let mut last_stats_ns = 0u64;
    let mut stamps: Vec<(u64, u64, u64)> = Vec::new();
    // Bridges up to 10 lost IMU frames (50 ms at 200 Hz; docs/devices.md).
    let mut imu_diff = ImuDifferencer::new(10);
    // Fills up to 3 lost Xsens frames (15 ms at 200 Hz) from their neighbours' increments;
    // a longer loss is a gap for the navigation's IMU gap handling (docs/devices.md).
    let mut xsens_inc = XsensIncrements::new(3, d.imu_axes);
    let to_sensor = |mono: u64| ((mono as i64 - epoch_ns) as f64 * speed) as i64;
    while !bus.stop_requested() {
        let n = link.read(&mut buf).map_err(Failure::runtime)?;
        let rx = monotonic_ns();
        frames.clear();
        let mut observe = true;
        if n > 0 {
            if n == buf.len() {
                stats.overruns += 1;
            }
            if stats.silent {
                tracing::info!(
                    "{name}: device back after {:.3} s of wall time",
                    (rx - last_bytes_ns.unwrap_or(rx)) as f64 / 1e9
                );
                stats.silent = false;
            }
            last_bytes_ns = Some(rx);
            parser.push(&buf[..n], &mut frames);
        } else if let Some(last) = last_bytes_ns
            && !stats.silent
            && rx.saturating_sub(last) > silence_ns
        {
            stats.silent = true;
            stats.silences += 1;
            // An Xsens message that waited for the next bytes (to be told from a damaged one)
            // comes out here; received before the silence, it does not enter the clock fit.
            parser.flush_partial(&mut frames);
            observe = false;
            tracing::warn!(
                "{name}: device silent for {} ms: a gap (cable?)",
                silence_ns / 1_000_000
            );
        }
        let host = to_sensor(rx);
        for p in &frames {
            if observe {
                sync.observe(p.frame.tick(), host);
            }
            let Some(t) = sync.map(p.frame.tick()).filter(|t| *t > 0) else {
                stats.refused += 1;
                continue;
            };
            // The fit moves by microseconds when it updates: keep stamps increasing.
            let t = (t as u64).max(last_t.map_or(0, |l| l + 1));
            let mut c = Convert {
                imu: &mut imu_diff,
                xsens: &mut xsens_inc,
                ref_hz: d.ref_hz,
                sync: &sync,
                bridged: 0,
            };
            let sample = T::Payload::from_frame(p, t, &mut c);
            stats.bridged += c.bridged;
            let Some(sample) = sample else {
                // The first IMU frame after a start or a long gap: no increment yet.
                stats.restarted += 1;
                continue;
            };
            out.send(&sample).map_err(Failure::runtime)?;
            last_t = Some(t);
            if a.stamps.is_some() {
                stamps.push((t, monotonic_ns(), rx));
            }
        }
        if !frames.is_empty() {
            out.notify_pending().map_err(Failure::runtime)?;
        }
        let ps = parser.stats();
        let st = sync.status();
        stats.parser = ps;
        stats.published = out.sent();
        stats.sync_locked = st.locked;
        stats.sync_lost = st.lost;
        stats.sync_residual_us = st.residual_ns / 1e3;
        stats.sync_drift_ppm = st.drift_ppm;
        if let Parser::Xsens(p) = &parser {
            stats.xsens = Some(p.xsens_stats());
        }
        hb.set_counters(
            out.sent(),
            ps.corrupted() + stats.refused,
            ps.lost_frames + out.dropped() + stats.overruns,
        );
        // Degraded while silent or while the clock fit is not locked.
        let degraded = stats.silent || (ps.frames > 0 && !st.locked);
        let want = [service_state::READY, service_state::DEGRADED][degraded as usize];
        if hb.state() != want {
            hb.set_state(want).map_err(Failure::runtime)?;
        }
        hb.tick().map_err(Failure::runtime)?;
        if rx.saturating_sub(last_stats_ns) >= 1_000_000_000 {
            last_stats_ns = rx;
            if let Some(p) = &d.device_stats {
                write_stats(p, &stats).map_err(Failure::runtime)?;
            }
        }
    }
    out.notify_pending().map_err(Failure::runtime)?;
    hb.stopping();
    tracing::info!(
        "{name}: device: {}",
        serde_json::to_string(&stats).unwrap_or_default()
    );
    if let Some(p) = &d.device_stats {
        write_stats(p, &stats).map_err(Failure::runtime)?;
    }
    if let Some(path) = &a.stamps {
        write_receive_stamps(path, &stamps).map_err(Failure::runtime)?;
    }
    Ok(())
}

/// Writes the stats file whole (a reader never sees half of it).
fn write_stats(path: &Path, s: &DeviceStats) -> anyhow::Result<()> {
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, serde_json::to_vec_pretty(s)?)
        .with_context(|| format!("--device-stats {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("--device-stats {}", path.display()))?;
    Ok(())
}

/// `t_ns,monotonic_ns,receive_monotonic_ns` of every published sample.
fn write_receive_stamps(path: &Path, v: &[(u64, u64, u64)]) -> anyhow::Result<()> {
    use std::io::Write as _;
    let mut w = std::io::BufWriter::new(std::fs::File::create(path)?);
    writeln!(w, "t_ns,monotonic_ns,receive_monotonic_ns")?;
    for (t, m, r) in v {
        writeln!(w, "{t},{m},{r}")?;
    }
    w.flush()?;
    Ok(())
}
