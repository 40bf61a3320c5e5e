//! The Xsens MTi "MTData2" message of the Xsens low-level (XBus) protocol, as an IMU wire
//! format besides ldvnav's own (docs/devices.md, "Xsens MTi MTData2"): its encoder (what the
//! emulator sends), its stream parser, the sensor-to-body axis mapping and the conversion of
//! its per-interval increments into ldvnav's, with lost frames filled from their neighbours.
//!
//! Layout (MT Low Level Communication Protocol Documentation, MT0101P, revision 2019.A):
//! preamble 0xFA, bus id 0xFF, message id 0x36, a length byte (0xFF: a two-byte big-endian
//! length follows), the data — packets of a two-byte big-endian data identifier (XDI), a size
//! byte and a big-endian payload — and a checksum byte that makes the byte sum from the bus id
//! through the checksum 0 mod 256.

use crate::frame::{Frame, ImuDelta};
use crate::parser::{ByteWindow, Parsed, ParserStats, SeqUnwrap};

/// First byte of every XBus message.
pub const PREAMBLE: u8 = 0xFA;
/// Bus identifier of a device talking to its host ("master").
pub const BUS_ID: u8 = 0xFF;
/// Message identifier of MTData2.
pub const MID_MTDATA2: u8 = 0x36;
/// Length byte that announces a two-byte extended length.
pub const LEN_EXTENDED: u8 = 0xFF;
/// Longest MTData2 data field accepted [bytes]. A strapdown configuration needs under 100;
/// the bound limits how long a damaged length byte can make the parser wait before it
/// judges the candidate (and so delays the frames behind it).
pub const MAX_DATA_LEN: usize = 1024;
/// SampleTimeFine clock [Hz].
pub const SAMPLE_TIME_FINE_HZ: f64 = 10_000.0;
/// Sub-ticks of the parser's output [`XsensFrame::tick`] per SampleTimeFine tick: a 10 MHz
/// clock, as ldvnav's own IMU frame.
pub const SUB_TICKS: u64 = 1000;
/// Rate of [`XsensFrame::tick`] [Hz].
pub const TICK_HZ: f64 = SAMPLE_TIME_FINE_HZ * SUB_TICKS as f64;
/// Messages in the regular-rate fit of the sample times (16 s at 200 Hz).
const REGULAR_WINDOW: usize = 3200;
/// A sample time further than this from the regular-rate line [SampleTimeFine ticks] is a
/// step of the device's clock or output rate: the fit starts over.
const REGULAR_STEP_TICKS: f64 = 2.0;

/// Data identifiers (XDI) this reader understands. The two low bits of an XDI select the
/// precision (00 f32, 11 f64); DeltaQ and DeltaV are in the sensor frame whatever the
/// coordinate-system bits, so only the identifiers below (coordinate bits 00) are known.
pub mod xdi {
    /// Packet counter, u16 (wraps at 2¹⁶).
    pub const PACKET_COUNTER: u16 = 0x1020;
    /// Sample time, u32 in ticks of 10 kHz (wraps after 2³² ticks, 4.97 days).
    pub const SAMPLE_TIME_FINE: u16 = 0x1060;
    /// Orientation increment over the output interval, unit quaternion (q0 real), 4 × f32.
    pub const DELTA_Q: u16 = 0x8030;
    /// DeltaQ, 4 × f64.
    pub const DELTA_Q_F64: u16 = 0x8033;
    /// Velocity increment over the output interval [m/s], 3 × f32.
    pub const DELTA_V: u16 = 0x4010;
    /// DeltaV, 3 × f64.
    pub const DELTA_V_F64: u16 = 0x4013;
    /// Status word, u32.
    pub const STATUS_WORD: u16 = 0xE020;
}

/// StatusWord bits the reader uses.
pub mod status_word {
    /// Clipping flags of the accelerometer's x, y, z axes (bits 8–10): the range was exceeded.
    pub const CLIP_ACC: u32 = 0b111 << 8;
    /// Clipping flags of the gyro's x, y, z axes (bits 11–13).
    pub const CLIP_GYR: u32 = 0b111 << 11;
}

/// Largest |ΔV| of one output interval accepted [m/s]: 100 g over 50 ms is far beyond any
/// vehicle; a larger value is a damaged float that the 8-bit checksum let through.
pub const MAX_DV_M_PER_S: f64 = 50.0;
/// Largest deviation of a DeltaQ's squared norm from 1 accepted. f32 rounding of a unit
/// quaternion stays under 10⁻⁶; a damaged component that keeps the norm closer than this is
/// a change of at most a few 10⁻⁶ in it.
pub const MAX_NORM_ERROR: f64 = 1e-5;

/// One MTData2 message as the emulator writes it (the packets a strapdown user configures).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct XsensSample {
    /// PacketCounter.
    pub packet_counter: u16,
    /// SampleTimeFine [10 kHz ticks].
    pub sample_time_fine: u32,
    /// DeltaQ (q0 real, q1..q3 vector), sensor frame.
    pub delta_q: [f64; 4],
    /// DeltaV [m/s], sensor frame.
    pub delta_v: [f64; 3],
    /// StatusWord (`None`: packet not sent).
    pub status_word: Option<u32>,
}

/// One decoded MTData2 message.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct XsensFrame {
    /// PacketCounter.
    pub seq: u16,
    /// SampleTimeFine as sent.
    pub sample_time_fine: u32,
    /// The sample instant on the device clock [1/[`TICK_HZ`] s = 100 ns] (set by the parser):
    /// SampleTimeFine unwrapped to 64 bits, on the line of the regular output rate
    /// ([`RegularRate`]).
    pub tick: u64,
    /// DeltaQ (q0 real), sensor frame.
    pub delta_q: [f64; 4],
    /// DeltaV [m/s], sensor frame.
    pub delta_v: [f64; 3],
    /// StatusWord, if the message held one.
    pub status_word: Option<u32>,
    /// Packets with an identifier this reader does not know (skipped by their size).
    pub unknown_packets: u16,
}

impl XsensFrame {
    /// Gyro triad healthy: no gyro clipping flag (a message without StatusWord: assumed).
    pub fn gyro_valid(&self) -> bool {
        self.status_word
            .is_none_or(|s| s & status_word::CLIP_GYR == 0)
    }
    /// Accelerometer triad healthy: no accelerometer clipping flag.
    pub fn accel_valid(&self) -> bool {
        self.status_word
            .is_none_or(|s| s & status_word::CLIP_ACC == 0)
    }
}

/// Float precision of DeltaQ and DeltaV on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Precision {
    /// IEEE single (XDI low bits 00).
    F32,
    /// IEEE double (XDI low bits 11).
    F64,
}

fn put_packet(b: &mut Vec<u8>, id: u16, payload: &[u8]) {
    b.extend_from_slice(&id.to_be_bytes());
    b.push(payload.len() as u8);
    b.extend_from_slice(payload);
}

fn floats(v: &[f64], p: Precision) -> Vec<u8> {
    let mut b = Vec::with_capacity(v.len() * 8);
    for &x in v {
        match p {
            Precision::F32 => b.extend_from_slice(&(x as f32).to_be_bytes()),
            Precision::F64 => b.extend_from_slice(&x.to_be_bytes()),
        }
    }
    b
}

/// Encodes one MTData2 message (packets in the order PacketCounter, SampleTimeFine, DeltaQ,
/// DeltaV, StatusWord).
pub fn encode_mtdata2(s: &XsensSample, p: Precision) -> Vec<u8> {
    let mut data = Vec::with_capacity(96);
    put_packet(
        &mut data,
        xdi::PACKET_COUNTER,
        &s.packet_counter.to_be_bytes(),
    );
    put_packet(
        &mut data,
        xdi::SAMPLE_TIME_FINE,
        &s.sample_time_fine.to_be_bytes(),
    );
    let (q, v) = match p {
        Precision::F32 => (xdi::DELTA_Q, xdi::DELTA_V),
        Precision::F64 => (xdi::DELTA_Q_F64, xdi::DELTA_V_F64),
    };
    put_packet(&mut data, q, &floats(&s.delta_q, p));
    put_packet(&mut data, v, &floats(&s.delta_v, p));
    if let Some(w) = s.status_word {
        put_packet(&mut data, xdi::STATUS_WORD, &w.to_be_bytes());
    }
    encode_message(MID_MTDATA2, &data)
}

/// Wraps `data` in an XBus message (preamble, bus id, `mid`, length, checksum).
pub fn encode_message(mid: u8, data: &[u8]) -> Vec<u8> {
    let mut b = Vec::with_capacity(data.len() + 7);
    b.extend_from_slice(&[PREAMBLE, BUS_ID, mid]);
    if data.len() < LEN_EXTENDED as usize {
        b.push(data.len() as u8);
    } else {
        b.push(LEN_EXTENDED);
        b.extend_from_slice(&(data.len() as u16).to_be_bytes());
    }
    b.extend_from_slice(data);
    let sum = b[1..].iter().fold(0u8, |a, &x| a.wrapping_add(x));
    b.push(sum.wrapping_neg());
    b
}

/// Why a message whose checksum holds was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Refusal {
    /// Packets do not exactly fill the data, a known identifier has the wrong size, or one
    /// appears twice.
    Structure,
    /// PacketCounter, SampleTimeFine, DeltaQ or DeltaV missing.
    Incomplete,
    /// A value no sensor sends: not finite, DeltaQ not a unit quaternion, |ΔV| too large.
    Implausible,
}

fn be_f(b: &[u8], n: usize, f64_: bool) -> Vec<f64> {
    (0..n)
        .map(|k| {
            if f64_ {
                let mut a = [0u8; 8];
                a.copy_from_slice(&b[8 * k..8 * k + 8]);
                f64::from_be_bytes(a)
            } else {
                let mut a = [0u8; 4];
                a.copy_from_slice(&b[4 * k..4 * k + 4]);
                f32::from_be_bytes(a) as f64
            }
        })
        .collect()
}

/// Decodes the data field of an MTData2 message (checksum already checked).
fn decode_data(data: &[u8]) -> Result<XsensFrame, Refusal> {
    let mut f = XsensFrame::default();
    let (mut counter, mut time, mut dq, mut dv) = (false, false, false, false);
    let mut i = 0;
    while i < data.len() {
        if data.len() - i < 3 {
            return Err(Refusal::Structure);
        }
        let id = u16::from_be_bytes([data[i], data[i + 1]]);
        let size = data[i + 2] as usize;
        let p0 = i + 3;
        if data.len() - p0 < size {
            return Err(Refusal::Structure);
        }
        let payload = &data[p0..p0 + size];
        let want = match id {
            xdi::PACKET_COUNTER => Some(2),
            xdi::SAMPLE_TIME_FINE | xdi::STATUS_WORD => Some(4),
            xdi::DELTA_Q => Some(16),
            xdi::DELTA_Q_F64 => Some(32),
            xdi::DELTA_V => Some(12),
            xdi::DELTA_V_F64 => Some(24),
            _ => None,
        };
        match want {
            Some(n) if n != size => return Err(Refusal::Structure),
            None => f.unknown_packets = f.unknown_packets.saturating_add(1),
            Some(_) => {}
        }
        let seen = |flag: &mut bool| {
            let dup = *flag;
            *flag = true;
            if dup { Err(Refusal::Structure) } else { Ok(()) }
        };
        match id {
            xdi::PACKET_COUNTER => {
                seen(&mut counter)?;
                f.seq = u16::from_be_bytes([payload[0], payload[1]]);
            }
            xdi::SAMPLE_TIME_FINE => {
                seen(&mut time)?;
                f.sample_time_fine = u32::from_be_bytes(payload.try_into().unwrap_or([0; 4]));
            }
            xdi::STATUS_WORD => {
                if f.status_word.is_some() {
                    return Err(Refusal::Structure);
                }
                f.status_word = Some(u32::from_be_bytes(payload.try_into().unwrap_or([0; 4])));
            }
            xdi::DELTA_Q | xdi::DELTA_Q_F64 => {
                seen(&mut dq)?;
                let q = be_f(payload, 4, id == xdi::DELTA_Q_F64);
                f.delta_q.copy_from_slice(&q);
            }
            xdi::DELTA_V | xdi::DELTA_V_F64 => {
                seen(&mut dv)?;
                let v = be_f(payload, 3, id == xdi::DELTA_V_F64);
                f.delta_v.copy_from_slice(&v);
            }
            _ => {}
        }
        i = p0 + size;
    }
    if !(counter && time && dq && dv) {
        return Err(Refusal::Incomplete);
    }
    let n2: f64 = f.delta_q.iter().map(|x| x * x).sum();
    let dv2: f64 = f.delta_v.iter().map(|x| x * x).sum();
    if !(n2 - 1.0).abs().le(&MAX_NORM_ERROR) || !dv2.le(&(MAX_DV_M_PER_S * MAX_DV_M_PER_S)) {
        return Err(Refusal::Implausible);
    }
    Ok(f)
}

/// Counters of the Xsens parser beyond the common ones.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct XsensStats {
    /// Messages with a valid checksum refused for their structure (packet sizes that do not
    /// fill the data exactly, a known identifier with the wrong size, a repeated packet).
    pub bad_structure: u64,
    /// Messages with a valid checksum and structure that lack a packet the reader needs.
    pub incomplete: u64,
    /// Messages with a valid checksum and structure holding impossible values.
    pub implausible: u64,
    /// Packets with an unknown identifier, skipped (not an error).
    pub unknown_packets: u64,
    /// Times SampleTimeFine wrapped at 2³² (unwrapped).
    pub time_wraps: u64,
}

/// The incremental stream parser of MTData2 messages: any chunking in, frames out in stream
/// order, every unusable byte counted. Like [`crate::StreamParser`] it never panics or blocks
/// and gives up one byte per rejected candidate. The 8-bit checksum lets one damaged
/// candidate in 256 through; the structure (packets exactly filling the length, known sizes,
/// the four packets the reader needs) and the values' plausibility catch those
/// (docs/devices.md gives the measured false-accept rate).
#[derive(Debug, Clone)]
pub struct XsensParser {
    win: ByteWindow,
    seq: SeqUnwrap,
    last_time: Option<(u32, u64)>,
    regular: RegularRate,
    stats: ParserStats,
    xstats: XsensStats,
}

impl Default for XsensParser {
    fn default() -> Self {
        Self::new()
    }
}

impl XsensParser {
    /// A new parser.
    pub fn new() -> Self {
        Self {
            win: ByteWindow::new(),
            seq: SeqUnwrap::default(),
            last_time: None,
            regular: RegularRate::default(),
            stats: ParserStats::default(),
            xstats: XsensStats::default(),
        }
    }

    /// The common counters: `crc_errors` are checksum failures; `bad_headers` lengths over
    /// [`MAX_DATA_LEN`] and every refusal of [`XsensStats`] but unknown packets.
    pub fn stats(&self) -> ParserStats {
        self.stats
    }

    /// The Xsens-specific counters.
    pub fn xsens_stats(&self) -> XsensStats {
        self.xstats
    }

    /// Forgets a partial message (after a silence) and counts it as short. A whole message
    /// that only waited for the bytes after it (to tell it from a damaged one) is judged
    /// without them first and, if it holds, appended to `out`.
    pub fn flush_partial(&mut self, out: &mut Vec<Parsed>) {
        self.scan_until(out, true);
        self.win.discard_rest(PREAMBLE, &mut self.stats);
    }

    /// Feeds bytes; decoded frames are appended to `out` in stream order.
    pub fn push(&mut self, bytes: &[u8], out: &mut Vec<Parsed>) {
        self.win.append(bytes, &mut self.stats);
        self.scan(out);
    }

    fn header_at(&self, i: usize) -> bool {
        self.win.buf.len() >= i + 3 && self.win.buf[i..i + 3] == [PREAMBLE, BUS_ID, MID_MTDATA2]
    }

    fn skip_one(&mut self) {
        self.win.pos += 1;
        self.stats.skipped_bytes += 1;
    }

    /// Whether a valid MTData2 message starts inside the candidate `[i, i + total)` and runs
    /// past its end (`None`: the bytes that decide it are not there yet; at `final_`,
    /// missing bytes count as no such message).
    fn overlaps_next(&self, i: usize, total: usize, final_: bool) -> Option<bool> {
        for j in 1..total {
            let at = i + j;
            if self.win.buf[at] != PREAMBLE {
                continue;
            }
            let end = self.win.buf.len();
            let prefix = [PREAMBLE, BUS_ID, MID_MTDATA2];
            let head = (end - at).min(3);
            if self.win.buf[at..at + head] != prefix[..head] {
                continue;
            }
            // Its header, length and bytes: all must be there to judge it.
            let Some((hdr, len)) = self.length_at(at) else {
                if final_ {
                    continue;
                }
                return None;
            };
            if len > MAX_DATA_LEN || j + hdr + len < total {
                continue;
            }
            let t = hdr + len + 1;
            if end < at + t {
                if final_ {
                    continue;
                }
                return None;
            }
            let m = &self.win.buf[at..at + t];
            if m[1..].iter().fold(0u8, |a, &x| a.wrapping_add(x)) == 0
                && decode_data(&m[hdr..hdr + len]).is_ok()
            {
                return Some(true);
            }
        }
        Some(false)
    }

    /// Header length and data length of the message starting at `at`, if its length bytes
    /// are there.
    fn length_at(&self, at: usize) -> Option<(usize, usize)> {
        let b = &self.win.buf;
        if b.len() < at + 4 {
            return None;
        }
        if b[at + 3] != LEN_EXTENDED {
            return Some((4, b[at + 3] as usize));
        }
        if b.len() < at + 6 {
            return None;
        }
        Some((6, u16::from_be_bytes([b[at + 4], b[at + 5]]) as usize))
    }

    fn scan(&mut self, out: &mut Vec<Parsed>) {
        self.scan_until(out, false);
    }

    fn scan_until(&mut self, out: &mut Vec<Parsed>, final_: bool) {
        loop {
            let Some(i) = self.win.seek(PREAMBLE, 4, &mut self.stats) else {
                return;
            };
            // Another bus id or message (a configuration reply, an error message) is not
            // ours: passed over like garbage.
            if !self.header_at(i) {
                self.skip_one();
                continue;
            }
            let (hdr, len) = if self.win.buf[i + 3] == LEN_EXTENDED {
                if self.win.buf.len() < i + 6 {
                    if final_ {
                        self.skip_one();
                        continue;
                    }
                    return;
                }
                (
                    6,
                    u16::from_be_bytes([self.win.buf[i + 4], self.win.buf[i + 5]]) as usize,
                )
            } else {
                (4, self.win.buf[i + 3] as usize)
            };
            if len > MAX_DATA_LEN {
                self.stats.bad_headers += 1;
                self.skip_one();
                continue;
            }
            let total = hdr + len + 1;
            if self.win.buf.len() < i + total {
                // At a silence the rest is not coming: the candidate was cut short, and a
                // message inside what it announced is still looked for.
                if final_ {
                    self.stats.short_frames += 1;
                    self.skip_one();
                    continue;
                }
                return;
            }
            let cand = &self.win.buf[i..i + total];
            let sum = cand[1..].iter().fold(0u8, |a, &x| a.wrapping_add(x));
            // A message cut short (bytes lost, a truncated send) makes the candidate run into
            // the next message, whose bytes then stand as its end and checksum (right one
            // time in 256) and can even keep its packet structure. So a candidate whose
            // checksum holds is refused (as short) when a valid message starts inside it and
            // runs past its end: accepting it would lose that one too. Deciding may need the
            // bytes after the candidate; a genuine message holds the start of a header only
            // by chance (FA FF 36 in a payload, about once in 10⁶), so the wait for them is
            // almost only ever for damaged ones.
            let overlaps = if sum == 0 {
                match self.overlaps_next(i, total, final_) {
                    Some(o) => o,
                    None => return,
                }
            } else {
                false
            };
            if overlaps {
                self.stats.short_frames += 1;
            } else if sum == 0 {
                match decode_data(&cand[hdr..hdr + len]) {
                    Ok(f) => {
                        self.win.pos = i + total;
                        self.accept(f, out);
                        continue;
                    }
                    Err(r) => {
                        self.stats.bad_headers += 1;
                        match r {
                            Refusal::Structure => self.xstats.bad_structure += 1,
                            Refusal::Incomplete => self.xstats.incomplete += 1,
                            Refusal::Implausible => self.xstats.implausible += 1,
                        }
                    }
                }
            } else if (1..total).any(|j| self.header_at(i + j)) {
                self.stats.short_frames += 1;
            } else {
                self.stats.crc_errors += 1;
            }
            self.skip_one();
        }
    }

    fn accept(&mut self, mut f: XsensFrame, out: &mut Vec<Parsed>) {
        let Some(seq) = self.seq.next(f.seq, &mut self.stats) else {
            return;
        };
        self.xstats.unknown_packets += f.unknown_packets as u64;
        // SampleTimeFine wraps at 2³²: a step from the top quarter of the range to the bottom
        // one is a wrap; any other step back is the device's own (a restart), passed on for
        // the clock fit to see.
        let raw = f.sample_time_fine;
        let unwrapped = match self.last_time {
            None => raw as u64,
            Some((last_raw, last_tick)) => {
                let base = last_tick - last_raw as u64;
                if last_raw >= 3 << 30 && raw < 1 << 30 {
                    self.xstats.time_wraps += 1;
                    base + (1u64 << 32) + raw as u64
                } else {
                    base + raw as u64
                }
            }
        };
        self.last_time = Some((raw, unwrapped));
        f.tick = (self.regular.next(seq, unwrapped) * SUB_TICKS as f64).round() as u64;
        self.stats.frames += 1;
        out.push(Parsed {
            frame: Frame::Xsens(f),
            seq,
        });
    }
}

/// Sample times on the line of the device's regular output rate. SampleTimeFine counts at
/// 10 kHz: a stamp taken from it alone is quantised to ±50 µs when the samples fall between
/// its ticks. An MTi outputs at a fixed rate of its own clock, so the sample times of
/// successive messages lie on a line in their sequence number, and the least-squares line
/// through the last 3200 (16 s at 200 Hz, the clock fit's window) averages the rounding out:
/// the rounding error runs through one tick as the samples' phase slides along the ticks,
/// and the line's error is about its half-tick amplitude divided by the number of such slides
/// in the window (50 ppm off the nominal period at 200 Hz: one slide per 2 s, 8 in the window,
/// a few µs). Where the phase does not slide (samples on the ticks, as an MTi's own output
/// is), the line gives back the ticks. A time off the line by more than 2 ticks (an output
/// rate changed, the clock stepped, the device restarted) starts the line over.
#[derive(Debug, Clone, Default)]
pub struct RegularRate {
    pts: std::collections::VecDeque<(u64, u64)>,
    /// Reference point of the sums (the first point since the line started over).
    origin: (u64, u64),
    /// Σx, Σy, Σx², Σxy over the kept points, x and y relative to `origin`: exact integers.
    sums: [i128; 4],
}

impl RegularRate {
    /// The sample time [SampleTimeFine ticks, fractional] of the message numbered `seq`
    /// (unwrapped) with SampleTimeFine `tick` (unwrapped).
    pub fn next(&mut self, seq: u64, tick: u64) -> f64 {
        let restart = match self.pts.back() {
            None => true,
            Some(&(s0, t0)) => {
                seq <= s0
                    || tick < t0
                    || self
                        .fit(seq)
                        .is_some_and(|at| (tick as f64 - at).abs() > REGULAR_STEP_TICKS)
            }
        };
        if restart {
            self.pts.clear();
            self.sums = [0; 4];
            self.origin = (seq, tick);
        }
        self.pts.push_back((seq, tick));
        self.add(seq, tick, 1);
        if self.pts.len() > REGULAR_WINDOW
            && let Some((s, t)) = self.pts.pop_front()
        {
            self.add(s, t, -1);
        }
        self.fit(seq).unwrap_or(tick as f64)
    }

    fn add(&mut self, seq: u64, tick: u64, sign: i128) {
        let x = (seq - self.origin.0) as i128;
        let y = tick as i128 - self.origin.1 as i128;
        for (k, v) in [x, y, x * x, x * y].into_iter().enumerate() {
            self.sums[k] += sign * v;
        }
    }

    /// The least-squares line through the kept points, at `seq` (`None` under two points).
    fn fit(&self, seq: u64) -> Option<f64> {
        let n = self.pts.len() as i128;
        if n < 2 {
            return None;
        }
        let [sx, sy, sxx, sxy] = self.sums;
        let den = n * sxx - sx * sx;
        if den <= 0 {
            return None;
        }
        let slope = (n * sxy - sx * sy) as f64 / den as f64;
        let x = (seq - self.origin.0) as f64;
        let (mx, my) = (sx as f64 / n as f64, sy as f64 / n as f64);
        Some(self.origin.1 as f64 + my + slope * (x - mx))
    }
}

/// Sensor axes → body axes (right, forward, up): body axis k is `sign[k]` × sensor axis
/// `axis[k]`. Written as three signed sensor axes, one per body axis: "-y,x,z" (the default:
/// sensor x forward, y left, z up) says body right = −y, forward = x, up = z.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxisMap {
    axis: [usize; 3],
    sign: [f64; 3],
}

impl Default for AxisMap {
    fn default() -> Self {
        Self {
            axis: [1, 0, 2],
            sign: [-1.0, 1.0, 1.0],
        }
    }
}

impl std::str::FromStr for AxisMap {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let parts: Vec<&str> = s.split(',').map(str::trim).collect();
        if parts.len() != 3 {
            return Err(format!(
                "{s:?}: three signed sensor axes, for body right, forward, up (e.g. \"-y,x,z\")"
            ));
        }
        let mut m = AxisMap {
            axis: [0; 3],
            sign: [1.0; 3],
        };
        for (k, p) in parts.iter().enumerate() {
            let (sign, name) = match p.strip_prefix('-') {
                Some(r) => (-1.0, r),
                None => (1.0, p.strip_prefix('+').unwrap_or(p)),
            };
            m.axis[k] = match name {
                "x" => 0,
                "y" => 1,
                "z" => 2,
                _ => return Err(format!("{s:?}: {p:?} is not a sensor axis (x, y, z)")),
            };
            m.sign[k] = sign;
        }
        let mut seen = [false; 3];
        for &a in &m.axis {
            if std::mem::replace(&mut seen[a], true) {
                return Err(format!("{s:?}: a sensor axis used twice"));
            }
        }
        if m.determinant() < 0.0 {
            return Err(format!(
                "{s:?}: a reflection (both frames are right-handed: flip one sign or swap two axes)"
            ));
        }
        Ok(m)
    }
}

impl std::fmt::Display for AxisMap {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let n = ["x", "y", "z"];
        let s: Vec<String> = (0..3)
            .map(|k| {
                format!(
                    "{}{}",
                    if self.sign[k] < 0.0 { "-" } else { "" },
                    n[self.axis[k]]
                )
            })
            .collect();
        write!(f, "{}", s.join(","))
    }
}

impl AxisMap {
    /// The matrix's determinant: +1 for a rotation, −1 for a reflection.
    fn determinant(&self) -> f64 {
        // Sign of the permutation times the product of the signs.
        let [a, b, c] = self.axis;
        let inversions = (a > b) as u8 + (a > c) as u8 + (b > c) as u8;
        let perm = if inversions.is_multiple_of(2) {
            1.0
        } else {
            -1.0
        };
        perm * self.sign.iter().product::<f64>()
    }

    /// A sensor-frame vector in body axes.
    pub fn to_body(&self, v: [f64; 3]) -> [f64; 3] {
        [0, 1, 2].map(|k| self.sign[k] * v[self.axis[k]])
    }

    /// A body-frame vector in sensor axes (the emulator's direction).
    pub fn to_sensor(&self, b: [f64; 3]) -> [f64; 3] {
        let mut s = [0.0; 3];
        for k in 0..3 {
            s[self.axis[k]] = self.sign[k] * b[k];
        }
        s
    }
}

/// Rotation vector of a unit quaternion (q0 real) [rad]: the axis times the angle, the
/// shorter way round.
pub fn quat_to_rotvec(q: [f64; 4]) -> [f64; 3] {
    let (w, v) = if q[0] < 0.0 {
        (-q[0], [-q[1], -q[2], -q[3]])
    } else {
        (q[0], [q[1], q[2], q[3]])
    };
    let s = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    // angle / sin(angle/2), with its limit 2/w for small angles (no division by ~0).
    let k = if s < 1e-12 {
        2.0 / w
    } else {
        2.0 * s.atan2(w) / s
    };
    v.map(|x| x * k)
}

/// Unit quaternion (q0 real) of a rotation vector [rad].
pub fn rotvec_to_quat(r: [f64; 3]) -> [f64; 4] {
    let a = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt();
    let k = if a < 1e-12 { 0.5 } else { (a / 2.0).sin() / a };
    [(a / 2.0).cos(), r[0] * k, r[1] * k, r[2] * k]
}

/// Turns successive MTData2 frames into ldvnav increments in body axes. DeltaQ / DeltaV are
/// per-interval increments, so a frame lost in transport takes its motion with it: up to
/// `max_fill` lost frames are filled, each with the mean of its two received neighbours'
/// increments (the rates interpolated linearly across the gap), and published with the next
/// frame as one increment over the whole span, counted as bridged. A longer loss stays a
/// gap: the first frame after it restarts (nothing published), as after a start, because
/// the interval its increment covers is not known.
#[derive(Debug, Clone)]
pub struct XsensIncrements {
    max_fill: u64,
    axes: AxisMap,
    prev: Option<(u64, u64, [f64; 3], [f64; 3])>,
}

impl XsensIncrements {
    /// Fills losses of up to `max_fill` frames; maps sensor axes to body axes by `axes`.
    pub fn new(max_fill: u64, axes: AxisMap) -> Self {
        Self {
            max_fill,
            axes,
            prev: None,
        }
    }

    /// The increment that ends at frame `f` (unwrapped sequence `seq`), or `None` for the
    /// first frame after a start or a long gap.
    pub fn next(&mut self, f: &XsensFrame, seq: u64) -> Option<ImuDelta> {
        let dtheta = quat_to_rotvec(f.delta_q);
        let dv = f.delta_v;
        let (pseq, ptick, pa, pv) = self.prev.replace((seq, f.tick, dtheta, dv))?;
        let lost = seq.checked_sub(pseq + 1)?;
        if lost > self.max_fill || f.tick <= ptick {
            return None;
        }
        // Rotation vectors of one interval each add to first order; over a few 5 ms frames
        // the non-commutativity (coning) left out is of the order |ω|²·T², far below what
        // the filled estimate itself is uncertain by.
        let fill = |now: [f64; 3], before: [f64; 3]| {
            [0, 1, 2].map(|k| now[k] + lost as f64 * 0.5 * (now[k] + before[k]))
        };
        Some(ImuDelta {
            interval_ticks: f.tick - ptick,
            dtheta_rad: self.axes.to_body(fill(dtheta, pa)),
            dv_m_per_s: self.axes.to_body(fill(dv, pv)),
            bridged: lost,
        })
    }
}

/// The message an Xsens sensor mounted by `axes` sends for a body-frame increment (what the
/// emulator writes): Δθ as DeltaQ, Δv as DeltaV, both in sensor axes; a triad that is not
/// valid (or not finite) is sent as no motion with its clipping flags set.
pub fn sample_from_body(
    packet_counter: u16,
    sample_time_fine: u32,
    dtheta_body_rad: [f64; 3],
    dv_body_m_per_s: [f64; 3],
    valid: (bool, bool),
    axes: &AxisMap,
) -> XsensSample {
    let gyro_ok = valid.0 && dtheta_body_rad.iter().all(|x| x.is_finite());
    let accel_ok = valid.1 && dv_body_m_per_s.iter().all(|x| x.is_finite());
    let mut status = 0;
    let dq = if gyro_ok {
        rotvec_to_quat(axes.to_sensor(dtheta_body_rad))
    } else {
        status |= status_word::CLIP_GYR;
        [1.0, 0.0, 0.0, 0.0]
    };
    let dv = if accel_ok {
        axes.to_sensor(dv_body_m_per_s)
    } else {
        status |= status_word::CLIP_ACC;
        [0.0; 3]
    };
    XsensSample {
        packet_counter,
        sample_time_fine,
        delta_q: dq,
        delta_v: dv,
        status_word: Some(status),
    }
}
