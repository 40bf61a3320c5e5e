//! `ldvnav emulate --device {imu,ldv}`: plays the simulator or a recording as device frames
//! (docs/devices.md) over UDP on loopback or a pseudo-terminal, on the device's own clock, with
//! transport delays and byte faults, so the `device` source can be run and tested without
//! hardware. The IMU can also be an Xsens MTi sending MTData2 messages (`--format
//! xsens-mtdata2`, mounted as `--imu-axes` says).
//!
//! Time: a sample of sensor time t is measured at t on the set's axis; the device stamps it
//! with its own clock, ticks = ((t·(1 + drift) + offset) · tick rate) + jitter, and the frame
//! leaves at t + latency + transport jitter (+ a spike), never before the frame ahead of it (a
//! byte stream is a queue), paced at epoch + (that instant)/speed of wall time
//! (`LDVNAV_EPOCH_NS`, shared with the set, or now). A device switched on into a running set
//! starts "now": samples already past at start are skipped.

use std::io::Write as _;
use std::net::UdpSocket;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use ldvnav_bus::monotonic_ns;
use ldvnav_devices::frame::{imu_flags, ldv_flags};
use ldvnav_devices::xsens::{Precision, SAMPLE_TIME_FINE_HZ, encode_mtdata2, sample_from_body};
use ldvnav_devices::{
    AxisMap, BeamCount, ImuAccumulator, ImuFrame, LdvFrame, count_beam, encode_imu, encode_ldv,
};
use ldvnav_samples::{imu_status, ldv_status};
use ldvnav_service::{Acquired, DeviceFormat, Source, SourceArgs, SpeedArg};
use rand::{Rng, RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

/// `--device`.
#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub enum DeviceArg {
    /// The IMU (increments at its rate).
    Imu,
    /// The LDV frequency counter.
    Ldv,
}

/// `--transport`.
#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub enum LinkArg {
    /// One datagram per frame to `--udp-target`.
    Udp,
    /// A pseudo-terminal: the reader opens the slave (its path at `--pty-link`) as a serial
    /// port.
    Pty,
}

/// Arguments of `ldvnav emulate`.
#[derive(Args, Debug)]
pub struct EmulateArgs {
    /// Which device.
    #[arg(long, value_enum)]
    pub device: DeviceArg,
    #[command(flatten)]
    #[allow(missing_docs)]
    pub source: SourceArgs,
    /// Link.
    #[arg(long, value_enum, default_value = "udp")]
    pub transport: LinkArg,
    /// Where the datagrams go (udp).
    #[arg(long, default_value = "127.0.0.1:47100")]
    pub udp_target: String,
    /// Symlink to create to the pseudo-terminal's slave (pty; replaced if it exists).
    #[arg(long)]
    pub pty_link: Option<PathBuf>,
    /// Pacing: a factor of real time.
    #[arg(long, default_value = "1")]
    pub speed: SpeedArg,
    /// Wire format (xsens-mtdata2: the IMU as an Xsens MTi sends MTData2 messages).
    #[arg(long, value_enum, default_value = "ldvnav")]
    pub format: DeviceFormat,
    /// How the emulated Xsens sensor is mounted: the signed sensor axis of each body axis
    /// (right, forward, up), as the reader's `--imu-axes` (xsens-mtdata2).
    #[arg(long, default_value = "-y,x,z")]
    pub imu_axes: AxisMap,
    /// Device clock rate [Hz] (default: IMU 10 MHz, LDV 100 MHz, xsens-mtdata2 10 kHz).
    #[arg(long)]
    pub tick_hz: Option<f64>,
    /// LDV counter reference clock [Hz].
    #[arg(long, default_value_t = 100e6)]
    pub ref_hz: f64,
    /// LDV counter gate [s].
    #[arg(long, default_value_t = 0.01)]
    pub gate_s: f64,
    /// Device clock at sensor time 0 [s] (a device switched on before the set).
    #[arg(long, default_value_t = 1000.0, allow_hyphen_values = true)]
    pub clock_offset_s: f64,
    /// Device clock rate error [ppm] (positive: fast).
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub clock_drift_ppm: f64,
    /// Device clock stamp jitter, Gaussian 1 σ [s].
    #[arg(long, default_value_t = 0.0)]
    pub clock_jitter_s: f64,
    /// Least transport delay [s of sensor time].
    #[arg(long, default_value_t = 0.0)]
    pub transport_latency_s: f64,
    /// Transport jitter: half-normal delay, 1 σ [s of sensor time].
    #[arg(long, default_value_t = 0.0)]
    pub transport_jitter_s: f64,
    /// Delay spikes [per s of sensor time].
    #[arg(long, default_value_t = 0.0)]
    pub spike_rate_per_s: f64,
    /// Length of a delay spike [s].
    #[arg(long, default_value_t = 0.02)]
    pub spike_s: f64,
    /// Probability of each sent bit to flip.
    #[arg(long, default_value_t = 0.0)]
    pub bit_error_rate: f64,
    /// Probability of each byte to be lost.
    #[arg(long, default_value_t = 0.0)]
    pub drop_byte_rate: f64,
    /// Probability of each byte to be sent twice.
    #[arg(long, default_value_t = 0.0)]
    pub dup_byte_rate: f64,
    /// Bursts of random bytes between frames [per s of sensor time].
    #[arg(long, default_value_t = 0.0)]
    pub garbage_rate_per_s: f64,
    /// Bytes per garbage burst.
    #[arg(long, default_value_t = 64)]
    pub garbage_bytes: usize,
    /// Pull the cable at this sensor time [s] ...
    #[arg(long)]
    pub pull_at_s: Option<f64>,
    /// ... for this long [s of sensor time] (frames meanwhile are lost; the one in flight is
    /// cut).
    #[arg(long, default_value_t = 2.0)]
    pub pull_s: f64,
    /// Seed of the clock jitter, the transport and the faults.
    #[arg(long, default_value_t = 1)]
    pub fault_seed: u64,
    /// Write the emulator's counters as JSON here every second and at exit.
    #[arg(long)]
    pub stats: Option<PathBuf>,
}

/// What the emulator did (the stats file): the reference a reader's counters are checked
/// against.
#[derive(Debug, Default, Clone, Serialize)]
pub struct EmulatorStats {
    /// Frames made from the source (after the start-up skip).
    pub frames: u64,
    /// Frames sent with every byte as encoded.
    pub intact: u64,
    /// Frames sent with at least one byte flipped, lost or duplicated.
    pub corrupted: u64,
    /// Frames lost to the pulled cable (the one cut in half included).
    pub pulled: u64,
    /// Garbage bursts sent.
    pub garbage_bursts: u64,
    /// Bits flipped.
    pub bit_flips: u64,
    /// Bytes dropped.
    pub dropped_bytes: u64,
    /// Bytes duplicated.
    pub duplicated_bytes: u64,
    /// Bytes the link refused (a pseudo-terminal nobody reads).
    pub overflow_bytes: u64,
    /// Samples already past at start.
    pub skipped_stale: u64,
    /// Times this emulator sent a frame 150 ms or more after it was due (counted once per
    /// stretch of late frames): a loaded host starved it, and a reader may take the pause
    /// for a silence of the device (a real device does not pause with its host's load).
    pub stalls: u64,
    /// Sequence number of the first frame sent.
    pub first_seq: u64,
}

enum Link {
    Udp(UdpSocket, String),
    Pty {
        master: std::fs::File,
        _slave: std::fs::File,
    },
}

impl Link {
    fn open(a: &EmulateArgs) -> Result<Self> {
        match a.transport {
            LinkArg::Udp => {
                let s = UdpSocket::bind("127.0.0.1:0").context("binding the emulator's socket")?;
                Ok(Link::Udp(s, a.udp_target.clone()))
            }
            LinkArg::Pty => {
                let link = a
                    .pty_link
                    .as_ref()
                    .context("--transport pty needs --pty-link PATH")?;
                let (master, slave, name) = open_pty()?;
                let _ = std::fs::remove_file(link);
                std::os::unix::fs::symlink(&name, link)
                    .with_context(|| format!("--pty-link {} → {}", link.display(), name))?;
                eprintln!("emulate: pseudo-terminal {name} (link {})", link.display());
                Ok(Link::Pty {
                    master,
                    _slave: slave,
                })
            }
        }
    }

    /// Sends `b`; bytes the link refuses are counted, never waited for (a device does not
    /// wait for its receiver).
    fn send(&mut self, b: &[u8], st: &mut EmulatorStats) -> Result<()> {
        match self {
            Link::Udp(s, to) => {
                if let Err(e) = s.send_to(b, to.as_str()) {
                    // Nobody listening yet (ICMP port unreachable) is a lost datagram.
                    if e.kind() != std::io::ErrorKind::ConnectionRefused {
                        return Err(e).with_context(|| format!("sending to {to}"));
                    }
                    st.overflow_bytes += b.len() as u64;
                }
            }
            Link::Pty { master, .. } => match master.write(b) {
                Ok(n) => st.overflow_bytes += (b.len() - n) as u64,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                    st.overflow_bytes += b.len() as u64;
                }
                Err(e) => return Err(e).context("writing to the pseudo-terminal"),
            },
        }
        Ok(())
    }
}

/// A raw, non-blocking pseudo-terminal: (master, slave, slave path).
fn open_pty() -> Result<(std::fs::File, std::fs::File, String)> {
    use std::os::fd::FromRawFd;
    let (mut m, mut s) = (-1, -1);
    // SAFETY: openpty writes two descriptors; the name, termios and winsize are not used.
    let r = unsafe {
        libc::openpty(
            &mut m,
            &mut s,
            std::ptr::null_mut(),
            std::ptr::null(),
            std::ptr::null(),
        )
    };
    if r != 0 {
        return Err(std::io::Error::last_os_error()).context("openpty");
    }
    // SAFETY: both descriptors were just returned by openpty and are owned here.
    let (master, slave) = unsafe { (std::fs::File::from_raw_fd(m), std::fs::File::from_raw_fd(s)) };
    // SAFETY: plain termios and fcntl calls on descriptors owned above; the buffer outlives
    // ttyname_r.
    unsafe {
        let mut t: libc::termios = std::mem::zeroed();
        if libc::tcgetattr(s, &mut t) == 0 {
            libc::cfmakeraw(&mut t);
            libc::tcsetattr(s, libc::TCSANOW, &t);
        }
        let fl = libc::fcntl(m, libc::F_GETFL);
        libc::fcntl(m, libc::F_SETFL, fl | libc::O_NONBLOCK);
        let mut buf = [0 as libc::c_char; 128];
        if libc::ttyname_r(s, buf.as_mut_ptr(), buf.len()) != 0 {
            bail!(
                "ttyname of the pseudo-terminal: {}",
                std::io::Error::last_os_error()
            );
        }
        let name = std::ffi::CStr::from_ptr(buf.as_ptr())
            .to_string_lossy()
            .into_owned();
        Ok((master, slave, name))
    }
}

/// Byte faults, each a Bernoulli process over the stream (geometric gaps, so a rate of 10⁻⁵
/// costs one draw per fault, not one per bit).
struct Faults {
    rng: ChaCha8Rng,
    bit_p: f64,
    drop_p: f64,
    dup_p: f64,
    next_flip_bit: u64,
    next_drop: u64,
    next_dup: u64,
    bit_pos: u64,
    byte_pos: u64,
}

fn geometric(rng: &mut ChaCha8Rng, p: f64) -> u64 {
    if p <= 0.0 {
        return u64::MAX;
    }
    if p >= 1.0 {
        return 0;
    }
    let u: f64 = rng.random_range(f64::MIN_POSITIVE..1.0);
    (u.ln() / (1.0 - p).ln()).floor().min(1e18) as u64
}

impl Faults {
    fn new(a: &EmulateArgs) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(a.fault_seed ^ 0x6661_756c_7473);
        let next_flip_bit = geometric(&mut rng, a.bit_error_rate);
        let next_drop = geometric(&mut rng, a.drop_byte_rate);
        let next_dup = geometric(&mut rng, a.dup_byte_rate);
        Self {
            rng,
            bit_p: a.bit_error_rate,
            drop_p: a.drop_byte_rate,
            dup_p: a.dup_byte_rate,
            next_flip_bit,
            next_drop,
            next_dup,
            bit_pos: 0,
            byte_pos: 0,
        }
    }

    /// Applies the faults to one frame's bytes; true when any byte changed.
    fn apply(&mut self, frame: &[u8], out: &mut Vec<u8>, st: &mut EmulatorStats) -> bool {
        let mut touched = false;
        for &b0 in frame {
            let mut b = b0;
            let bits_end = self.bit_pos + 8;
            while self.next_flip_bit < bits_end {
                b ^= 1 << (self.next_flip_bit - self.bit_pos);
                st.bit_flips += 1;
                let gap = geometric(&mut self.rng, self.bit_p);
                self.next_flip_bit = self.next_flip_bit.saturating_add(1).saturating_add(gap);
            }
            self.bit_pos = bits_end;
            touched |= b != b0;
            let pos = self.byte_pos;
            self.byte_pos += 1;
            if pos == self.next_drop {
                self.next_drop = pos.saturating_add(1 + geometric(&mut self.rng, self.drop_p));
                st.dropped_bytes += 1;
                touched = true;
                continue;
            }
            out.push(b);
            if pos == self.next_dup {
                self.next_dup = pos.saturating_add(1 + geometric(&mut self.rng, self.dup_p));
                st.duplicated_bytes += 1;
                out.push(b);
                touched = true;
            }
        }
        touched
    }
}

/// One sample as a device frame, with the sensor time it was measured at.
struct Encoder {
    device: DeviceArg,
    format: DeviceFormat,
    axes: AxisMap,
    tick_hz: f64,
    ref_hz: f64,
    gate_ticks: u32,
    offset_s: f64,
    drift: f64,
    jitter_s: f64,
    acc: ImuAccumulator,
    rng: ChaCha8Rng,
}

impl Encoder {
    fn tick(&mut self, t_ns: u64) -> u64 {
        let t = t_ns as f64 * 1e-9;
        let mut dev = t * (1.0 + self.drift) + self.offset_s;
        if self.jitter_s > 0.0 {
            let g: f64 = self.rng.sample(rand_distr::StandardNormal);
            dev += self.jitter_s * g.clamp(-3.0, 3.0);
        }
        (dev * self.tick_hz).round().max(0.0) as u64
    }

    fn encode(&mut self, s: &Acquired) -> Option<(u64, u64, Vec<u8>)> {
        match (self.device, s) {
            (DeviceArg::Imu, Acquired::Imu(i)) if self.format == DeviceFormat::XsensMtdata2 => {
                // SampleTimeFine is the device clock in 10 kHz ticks, wrapping at 2³².
                let time = self.tick(i.t_ns) as u32;
                let valid = (
                    i.status & imu_status::GYRO_VALID != 0,
                    i.status & imu_status::ACCEL_VALID != 0,
                );
                let m = sample_from_body(
                    i.seq as u16,
                    time,
                    i.dtheta_rad,
                    i.dv_m_per_s,
                    valid,
                    &self.axes,
                );
                Some((i.t_ns, i.seq, encode_mtdata2(&m, Precision::F32)))
            }
            (DeviceArg::Imu, Acquired::Imu(i)) => {
                let (dtheta, dv) = self.acc.add(i.dtheta_rad, i.dv_m_per_s);
                let mut status = 0;
                if i.status & imu_status::GYRO_VALID != 0 {
                    status |= imu_flags::GYRO_VALID;
                }
                if i.status & imu_status::ACCEL_VALID != 0 {
                    status |= imu_flags::ACCEL_VALID;
                }
                let f = ImuFrame {
                    seq: i.seq as u16,
                    status,
                    tick: self.tick(i.t_ns),
                    interval_ticks: (i.interval_ns as f64
                        * 1e-9
                        * (1.0 + self.drift)
                        * self.tick_hz)
                        .round() as u32,
                    dtheta,
                    dv,
                };
                Some((i.t_ns, i.seq, encode_imu(&f).to_vec()))
            }
            (DeviceArg::Ldv, Acquired::Ldv(l)) => {
                let mut status = 0;
                let mut beam = |hz: f64, valid: bool, vflag: u16, nflag: u16| -> BeamCount {
                    match count_beam(hz, self.gate_ticks, self.ref_hz).filter(|_| valid) {
                        Some(mut b) => {
                            status |= vflag;
                            if hz < 0.0 {
                                status |= nflag;
                            }
                            b.level = 200;
                            b
                        }
                        None => BeamCount::default(),
                    }
                };
                let fwd = beam(
                    l.doppler_fwd_hz,
                    l.status & ldv_status::FWD_VALID != 0,
                    ldv_flags::FWD_VALID,
                    ldv_flags::FWD_NEGATIVE,
                );
                let bwd = beam(
                    l.doppler_bwd_hz,
                    l.status & ldv_status::BWD_VALID != 0,
                    ldv_flags::BWD_VALID,
                    ldv_flags::BWD_NEGATIVE,
                );
                let f = LdvFrame {
                    seq: l.seq as u16,
                    status,
                    tick: self.tick(l.t_ns),
                    fwd,
                    bwd,
                };
                Some((l.t_ns, l.seq, encode_ldv(&f).to_vec()))
            }
            _ => None,
        }
    }
}

/// `ldvnav emulate`.
pub fn main(a: EmulateArgs) -> Result<()> {
    let SpeedArg::Factor(speed) = a.speed else {
        bail!("--speed max: a device has its own pace; give a factor of real time");
    };
    let positive = [("--ref-hz", a.ref_hz), ("--gate-s", a.gate_s)];
    for (k, v) in positive
        .into_iter()
        .chain(a.tick_hz.map(|t| ("--tick-hz", t)))
    {
        if !(v.is_finite() && v > 0.0) {
            bail!("{k} {v}: must be positive");
        }
    }
    for (k, v) in [
        ("--bit-error-rate", a.bit_error_rate),
        ("--drop-byte-rate", a.drop_byte_rate),
        ("--dup-byte-rate", a.dup_byte_rate),
    ] {
        if !(0.0..=1.0).contains(&v) {
            bail!("{k} {v}: a probability in [0, 1]");
        }
    }
    for (k, v) in [
        ("--clock-jitter-s", a.clock_jitter_s),
        ("--transport-latency-s", a.transport_latency_s),
        ("--transport-jitter-s", a.transport_jitter_s),
        ("--spike-rate-per-s", a.spike_rate_per_s),
        ("--spike-s", a.spike_s),
        ("--garbage-rate-per-s", a.garbage_rate_per_s),
        ("--pull-s", a.pull_s),
    ] {
        if !(v.is_finite() && v >= 0.0) {
            bail!("{k} {v}: must be finite and non-negative");
        }
    }
    let xsens = a.format == DeviceFormat::XsensMtdata2;
    if xsens && a.device != DeviceArg::Imu {
        bail!("--format xsens-mtdata2 is an IMU format (--device imu)");
    }
    ldvnav_bus::install_stop_signals().context("installing the SIGTERM/SIGINT handlers")?;
    // The default 50 µs timer slack would be a transport delay of the emulated device.
    ldvnav_bus::wake::set_timer_slack_1ns();
    let source = Source::open(&a.source).map_err(|f| f.error)?;
    let mut link = Link::open(&a)?;
    let mut enc = Encoder {
        device: a.device,
        format: a.format,
        axes: a.imu_axes,
        tick_hz: a.tick_hz.unwrap_or(match a.device {
            DeviceArg::Imu if xsens => SAMPLE_TIME_FINE_HZ,
            DeviceArg::Imu => 10e6,
            DeviceArg::Ldv => 100e6,
        }),
        ref_hz: a.ref_hz,
        gate_ticks: (a.gate_s * a.ref_hz).round().clamp(1.0, u32::MAX as f64) as u32,
        offset_s: a.clock_offset_s,
        drift: a.clock_drift_ppm * 1e-6,
        jitter_s: a.clock_jitter_s,
        acc: ImuAccumulator::default(),
        rng: ChaCha8Rng::seed_from_u64(a.fault_seed ^ 0x0063_6c6f_636b),
    };
    let mut faults = Faults::new(&a);
    let mut trng = ChaCha8Rng::seed_from_u64(a.fault_seed ^ 0x0074_7261_6e73);
    let shared_epoch: Option<u64> = std::env::var("LDVNAV_EPOCH_NS")
        .ok()
        .and_then(|v| v.parse().ok());
    let mut epoch: Option<(u64, u64)> = shared_epoch.map(|e| (e, 0));
    let mut st = EmulatorStats::default();
    let mut last_due = 0u64;
    let mut stalled = false;
    let mut last_t: Option<u64> = None;
    let mut spike_until_ns = 0u64;
    let mut last_stats = 0u64;
    let mut bytes = Vec::with_capacity(256);
    let pull = a
        .pull_at_s
        .map(|p| ((p * 1e9) as u64, ((p + a.pull_s) * 1e9) as u64));
    let mut cut_done = false;
    for s in source {
        if ldvnav_bus::stop_requested() {
            break;
        }
        let Some((t, seq, frame)) = enc.encode(&s) else {
            continue;
        };
        let (e0, t0) = *epoch.get_or_insert((monotonic_ns(), t));
        let wall_of = |ts: u64| e0 + ((ts.saturating_sub(t0)) as f64 / speed) as u64;
        if st.frames == 0 && monotonic_ns() > wall_of(t) + 20_000_000 {
            st.skipped_stale += 1;
            continue;
        }
        if st.frames == 0 {
            st.first_seq = seq;
        }
        st.frames += 1;
        let period_s = last_t.map_or(0.0, |l| t.saturating_sub(l) as f64 * 1e-9);
        last_t = Some(t);
        // Transport: least delay + half-normal jitter + spikes, FIFO.
        let mut delay_s = a.transport_latency_s;
        if a.transport_jitter_s > 0.0 {
            let g: f64 = trng.sample(rand_distr::StandardNormal);
            delay_s += a.transport_jitter_s * g.abs();
        }
        if a.spike_rate_per_s > 0.0 && trng.random_bool((a.spike_rate_per_s * period_s).min(1.0)) {
            spike_until_ns = t + (a.spike_s * 1e9) as u64;
        }
        if t < spike_until_ns {
            delay_s += (spike_until_ns - t) as f64 * 1e-9;
        }
        let due = wall_of(t + (delay_s * 1e9) as u64).max(last_due);
        last_due = due;
        bytes.clear();
        if a.garbage_rate_per_s > 0.0
            && trng.random_bool((a.garbage_rate_per_s * period_s).min(1.0))
        {
            let mut g = vec![0u8; a.garbage_bytes];
            trng.fill_bytes(&mut g);
            bytes.extend_from_slice(&g);
            st.garbage_bursts += 1;
        }
        let pulled = pull.is_some_and(|(from, to)| t >= from && t < to);
        if pulled {
            st.pulled += 1;
            if !cut_done {
                // The frame in flight when the cable comes out: its first half arrives.
                bytes.extend_from_slice(&frame[..frame.len() / 2]);
                cut_done = true;
            } else {
                bytes.clear();
            }
        } else if faults.apply(&frame, &mut bytes, &mut st) {
            st.corrupted += 1;
        } else {
            st.intact += 1;
        }
        if !sleep_until(due) {
            break;
        }
        let late = monotonic_ns().saturating_sub(due) >= STALL_NS;
        if late && !stalled {
            st.stalls += 1;
        }
        stalled = late;
        if !bytes.is_empty() {
            link.send(&bytes, &mut st)?;
        }
        let now = monotonic_ns();
        if now.saturating_sub(last_stats) >= 1_000_000_000 {
            last_stats = now;
            if let Some(p) = &a.stats {
                write_stats(p, &st)?;
            }
        }
    }
    eprintln!("emulate: {}", serde_json::to_string(&st)?);
    if let Some(p) = &a.stats {
        write_stats(p, &st)?;
    }
    Ok(())
}

/// A frame sent this much after it was due is a stall of the emulator ([`EmulatorStats::stalls`]):
/// most of the readers' 200 ms silence threshold.
const STALL_NS: u64 = 150_000_000;

/// Sleeps until CLOCK_MONOTONIC `due` (absolute sleeps, so a loaded machine's late wake-ups
/// do not add up); false on SIGTERM/SIGINT.
fn sleep_until(due: u64) -> bool {
    loop {
        if ldvnav_bus::stop_requested() {
            return false;
        }
        let now = monotonic_ns();
        if now >= due {
            return true;
        }
        ldvnav_bus::wake::sleep_until(due.min(now + 50_000_000));
    }
}

fn write_stats(path: &Path, s: &EmulatorStats) -> Result<()> {
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, serde_json::to_vec_pretty(s)?)
        .with_context(|| format!("--stats {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("--stats {}", path.display()))?;
    Ok(())
}
