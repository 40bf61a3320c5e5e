//! The two binary frames (docs/devices.md has the byte tables): fixed length, little-endian,
//! a two-byte sync word, a length and version byte, CRC-32 (IEEE 802.3) over everything before
//! it. Encoders are what the emulator sends; [`decode_imu`] / [`decode_ldv`] check one frame.

/// First sync byte of every frame.
pub const SYNC0: u8 = 0xAA;
/// Second sync byte of an IMU frame (`'I'`).
pub const SYNC1_IMU: u8 = 0x49;
/// Second sync byte of an LDV counter frame (`'L'`).
pub const SYNC1_LDV: u8 = 0x4C;
/// Format version in byte 3 of both frames.
pub const VERSION: u8 = 1;
/// Length of an IMU frame [bytes].
pub const IMU_FRAME_LEN: usize = 48;
/// Length of an LDV counter frame [bytes].
pub const LDV_FRAME_LEN: usize = 38;

/// Δθ per LSB [rad]: 2⁻³⁰ (0.9 nrad resolution; the sums wrap at 4 rad, so an increment
/// between two frames received must stay under 2 rad).
pub const DTHETA_LSB_RAD: f64 = 1.0 / (1u64 << 30) as f64;
/// Δv per LSB [m/s]: 2⁻²⁴ (60 nm/s resolution; the sums wrap at 256 m/s, ±128 m/s between
/// two frames received).
pub const DV_LSB_M_PER_S: f64 = 1.0 / (1u64 << 24) as f64;

/// Which device a frame or stream is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceKind {
    /// Strapdown IMU (Δθ, Δv increments).
    Imu,
    /// LDV frequency counter (pulse count and gate time per beam).
    Ldv,
}

impl DeviceKind {
    /// Second sync byte.
    pub const fn sync1(self) -> u8 {
        match self {
            DeviceKind::Imu => SYNC1_IMU,
            DeviceKind::Ldv => SYNC1_LDV,
        }
    }
    /// Frame length [bytes].
    pub const fn frame_len(self) -> usize {
        match self {
            DeviceKind::Imu => IMU_FRAME_LEN,
            DeviceKind::Ldv => LDV_FRAME_LEN,
        }
    }
    /// The four header bytes every frame of this kind starts with.
    pub const fn header(self) -> [u8; 4] {
        [SYNC0, self.sync1(), self.frame_len() as u8, VERSION]
    }
}

/// IMU status bits (frame bytes 6–7).
pub mod imu_flags {
    /// Gyro triad healthy.
    pub const GYRO_VALID: u16 = 1 << 0;
    /// Accelerometer triad healthy.
    pub const ACCEL_VALID: u16 = 1 << 1;
}

/// LDV counter status bits (frame bytes 6–7).
pub mod ldv_flags {
    /// Forward beam: signal above the processor's threshold, count valid.
    pub const FWD_VALID: u16 = 1 << 0;
    /// Backward beam valid.
    pub const BWD_VALID: u16 = 1 << 1;
    /// Forward beam's Doppler shift is negative (direction from the processor's frequency
    /// shift).
    pub const FWD_NEGATIVE: u16 = 1 << 2;
    /// Backward beam's Doppler shift is negative.
    pub const BWD_NEGATIVE: u16 = 1 << 3;
}

/// One IMU frame, decoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ImuFrame {
    /// Device sequence number (wraps at 2¹⁶).
    pub seq: u16,
    /// [`imu_flags`].
    pub status: u16,
    /// Device clock at the end of the integration interval [ticks].
    pub tick: u64,
    /// This frame's integration interval [ticks].
    pub interval_ticks: u32,
    /// Σ Δθ since power-on [LSB of [`DTHETA_LSB_RAD`]], wrapping.
    pub dtheta: [i32; 3],
    /// Σ Δv since power-on [LSB of [`DV_LSB_M_PER_S`]], wrapping.
    pub dv: [i32; 3],
}

/// One beam of an LDV counter frame: `count` whole Doppler cycles counted in `gate_ticks`
/// reference-clock ticks (a reciprocal counter: the gate opens and closes on signal edges, so
/// f = count · f_ref / gate_ticks has no ±1-count error).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct BeamCount {
    /// Doppler cycles counted.
    pub count: u32,
    /// Gate length [reference ticks].
    pub gate_ticks: u32,
    /// Signal level 0–255 (processor's burst amplitude; informative).
    pub level: u8,
}

/// One LDV counter frame, decoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LdvFrame {
    /// Device sequence number (wraps at 2¹⁶).
    pub seq: u16,
    /// [`ldv_flags`].
    pub status: u16,
    /// Device clock at the centre of the gate [ticks].
    pub tick: u64,
    /// Forward beam.
    pub fwd: BeamCount,
    /// Backward beam.
    pub bwd: BeamCount,
}

/// A decoded frame of either device.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Frame {
    /// IMU.
    Imu(ImuFrame),
    /// LDV counter.
    Ldv(LdvFrame),
    /// IMU in the Xsens MTData2 format (`crate::xsens`).
    Xsens(crate::xsens::XsensFrame),
}

impl Frame {
    /// Device sequence number.
    pub fn seq(&self) -> u16 {
        match self {
            Frame::Imu(f) => f.seq,
            Frame::Ldv(f) => f.seq,
            Frame::Xsens(f) => f.seq,
        }
    }
    /// Device clock [ticks].
    pub fn tick(&self) -> u64 {
        match self {
            Frame::Imu(f) => f.tick,
            Frame::Ldv(f) => f.tick,
            Frame::Xsens(f) => f.tick,
        }
    }
}

fn put_u16(b: &mut [u8], at: usize, v: u16) {
    b[at..at + 2].copy_from_slice(&v.to_le_bytes());
}
fn put_u32(b: &mut [u8], at: usize, v: u32) {
    b[at..at + 4].copy_from_slice(&v.to_le_bytes());
}
fn put_u64(b: &mut [u8], at: usize, v: u64) {
    b[at..at + 8].copy_from_slice(&v.to_le_bytes());
}
fn get_u16(b: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([b[at], b[at + 1]])
}
fn get_u32(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}
fn get_u64(b: &[u8], at: usize) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[at..at + 8]);
    u64::from_le_bytes(a)
}

/// CRC-32 (IEEE 802.3: polynomial 0x04C11DB7 reflected, init and final XOR 0xFFFFFFFF).
pub fn crc32(b: &[u8]) -> u32 {
    crc32fast::hash(b)
}

fn seal(b: &mut [u8]) {
    let n = b.len() - 4;
    let c = crc32(&b[..n]);
    put_u32(b, n, c);
}

/// The CRC at the end of `b` matches the bytes before it.
pub fn crc_ok(b: &[u8]) -> bool {
    let n = b.len() - 4;
    crc32(&b[..n]) == get_u32(b, n)
}

/// Encodes an IMU frame.
pub fn encode_imu(f: &ImuFrame) -> [u8; IMU_FRAME_LEN] {
    let mut b = [0u8; IMU_FRAME_LEN];
    b[..4].copy_from_slice(&DeviceKind::Imu.header());
    put_u16(&mut b, 4, f.seq);
    put_u16(&mut b, 6, f.status);
    put_u64(&mut b, 8, f.tick);
    put_u32(&mut b, 16, f.interval_ticks);
    for k in 0..3 {
        put_u32(&mut b, 20 + 4 * k, f.dtheta[k] as u32);
        put_u32(&mut b, 32 + 4 * k, f.dv[k] as u32);
    }
    seal(&mut b);
    b
}

/// Encodes an LDV counter frame.
pub fn encode_ldv(f: &LdvFrame) -> [u8; LDV_FRAME_LEN] {
    let mut b = [0u8; LDV_FRAME_LEN];
    b[..4].copy_from_slice(&DeviceKind::Ldv.header());
    put_u16(&mut b, 4, f.seq);
    put_u16(&mut b, 6, f.status);
    put_u64(&mut b, 8, f.tick);
    put_u32(&mut b, 16, f.fwd.count);
    put_u32(&mut b, 20, f.fwd.gate_ticks);
    put_u32(&mut b, 24, f.bwd.count);
    put_u32(&mut b, 28, f.bwd.gate_ticks);
    b[32] = f.fwd.level;
    b[33] = f.bwd.level;
    seal(&mut b);
    b
}

/// Decodes a whole IMU frame (`b.len() == IMU_FRAME_LEN`, header and CRC already checked).
pub fn decode_imu(b: &[u8]) -> ImuFrame {
    let mut f = ImuFrame {
        seq: get_u16(b, 4),
        status: get_u16(b, 6),
        tick: get_u64(b, 8),
        interval_ticks: get_u32(b, 16),
        ..ImuFrame::default()
    };
    for k in 0..3 {
        f.dtheta[k] = get_u32(b, 20 + 4 * k) as i32;
        f.dv[k] = get_u32(b, 32 + 4 * k) as i32;
    }
    f
}

/// Decodes a whole LDV counter frame (header and CRC already checked).
pub fn decode_ldv(b: &[u8]) -> LdvFrame {
    LdvFrame {
        seq: get_u16(b, 4),
        status: get_u16(b, 6),
        tick: get_u64(b, 8),
        fwd: BeamCount {
            count: get_u32(b, 16),
            gate_ticks: get_u32(b, 20),
            level: b[32],
        },
        bwd: BeamCount {
            count: get_u32(b, 24),
            gate_ticks: get_u32(b, 28),
            level: b[33],
        },
    }
}

/// The IMU's output accumulators: the running sums of Δθ and Δv since power-on, in LSB,
/// wrapping at 2³² (what the frame carries). Each sum is the rounded true sum, so nothing is
/// lost to rounding however long the run, and a frame lost in transport loses no motion: the
/// next frame's sums still hold it.
#[derive(Debug, Clone, Default)]
pub struct ImuAccumulator {
    dtheta: [f64; 3],
    dv: [f64; 3],
}

impl ImuAccumulator {
    /// Adds one interval's Δθ [rad] and Δv [m/s]; the wrapped sums for the frame (NaN adds
    /// nothing: the status word says the triad is invalid).
    pub fn add(&mut self, dtheta_rad: [f64; 3], dv_m_per_s: [f64; 3]) -> ([i32; 3], [i32; 3]) {
        let wrap = |sum: f64| -> i32 { (sum.round() as i128).rem_euclid(1 << 32) as u32 as i32 };
        let mut a = [0i32; 3];
        let mut v = [0i32; 3];
        for k in 0..3 {
            if dtheta_rad[k].is_finite() {
                self.dtheta[k] += dtheta_rad[k] / DTHETA_LSB_RAD;
            }
            if dv_m_per_s[k].is_finite() {
                self.dv[k] += dv_m_per_s[k] / DV_LSB_M_PER_S;
            }
            a[k] = wrap(self.dtheta[k]);
            v[k] = wrap(self.dv[k]);
        }
        (a, v)
    }
}

/// One increment recovered from two IMU frames' accumulators.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuDelta {
    /// Interval since the previous frame received [ticks].
    pub interval_ticks: u64,
    /// Δθ [rad].
    pub dtheta_rad: [f64; 3],
    /// Δv [m/s].
    pub dv_m_per_s: [f64; 3],
    /// Frames lost in between whose motion this increment carries.
    pub bridged: u64,
}

/// Turns the accumulators of successive IMU frames into increments. A frame lost in transport
/// is bridged (the next increment spans both intervals) up to `max_bridge` frames; a longer
/// gap (a pulled cable) is not: the first frame after it starts over with its own interval,
/// and the motion of the gap is lost, as the sequence gap says.
#[derive(Debug, Clone)]
pub struct ImuDifferencer {
    max_bridge: u64,
    prev: Option<(u64, u64, [i32; 3], [i32; 3])>,
}

impl ImuDifferencer {
    /// Bridges gaps of up to `max_bridge` lost frames.
    pub fn new(max_bridge: u64) -> Self {
        Self {
            max_bridge,
            prev: None,
        }
    }

    /// The increment that ends at frame `f` (unwrapped sequence `seq`), or `None` for the
    /// first frame after a start or a long gap, whose own interval's increment is not known.
    pub fn next(&mut self, f: &ImuFrame, seq: u64) -> Option<ImuDelta> {
        let prev = self.prev.replace((seq, f.tick, f.dtheta, f.dv));
        let (pseq, ptick, pa, pv) = prev?;
        let lost = seq.checked_sub(pseq + 1)?;
        if lost > self.max_bridge || f.tick <= ptick {
            return None;
        }
        let d = |now: [i32; 3], before: [i32; 3], lsb: f64| {
            [0, 1, 2].map(|k| now[k].wrapping_sub(before[k]) as f64 * lsb)
        };
        Some(ImuDelta {
            interval_ticks: f.tick - ptick,
            dtheta_rad: d(f.dtheta, pa, DTHETA_LSB_RAD),
            dv_m_per_s: d(f.dv, pv, DV_LSB_M_PER_S),
            bridged: lost,
        })
    }
}

/// What a reciprocal counter reports for a Doppler frequency `f_hz` over a nominal gate of
/// `gate_ticks` reference ticks at `ref_hz`: `count` whole cycles and the gate stretched to the
/// edge that ended the last one. `None` for a frequency that is not finite (no signal).
pub fn count_beam(f_hz: f64, gate_ticks: u32, ref_hz: f64) -> Option<BeamCount> {
    if !f_hz.is_finite() || gate_ticks == 0 || ref_hz <= 0.0 {
        return None;
    }
    let f = f_hz.abs();
    let cycles = (f * gate_ticks as f64 / ref_hz).floor();
    if cycles < 1.0 {
        // Below one cycle per gate: the counter reports zero over the full gate.
        return Some(BeamCount {
            count: 0,
            gate_ticks,
            level: 0,
        });
    }
    let count = cycles.min(u32::MAX as f64) as u32;
    let ticks = (count as f64 * ref_hz / f)
        .round()
        .clamp(1.0, u32::MAX as f64) as u32;
    Some(BeamCount {
        count,
        gate_ticks: ticks,
        level: 0,
    })
}

/// The frequency a beam count stands for [Hz] (unsigned; the sign is in the status word).
/// `None` for a zero gate (a frame that would divide by zero is not a measurement).
pub fn beam_frequency_hz(b: &BeamCount, ref_hz: f64) -> Option<f64> {
    (b.gate_ticks > 0).then(|| b.count as f64 * ref_hz / b.gate_ticks as f64)
}
