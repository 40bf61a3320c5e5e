//! The incremental stream parser: bytes in any chunking (serial reads, UDP datagrams) →
//! frames, with every byte and frame it could not use counted. It never panics and never
//! blocks: a candidate frame is only judged once all its bytes are there, and a candidate that
//! fails costs one byte, so the frame after any garbage is found at its first byte.

use crate::frame::{DeviceKind, Frame, SYNC0, crc_ok, decode_imu, decode_ldv};

/// What the parser has seen since it started.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct ParserStats {
    /// Bytes pushed.
    pub bytes: u64,
    /// Frames decoded and passed on.
    pub frames: u64,
    /// Candidate frames (a whole header) whose CRC failed and that held no other header:
    /// corrupted bytes.
    pub crc_errors: u64,
    /// Candidate frames whose CRC failed and that held the start of another frame: bytes were
    /// lost (a dropped byte, a cable pulled mid-frame).
    pub short_frames: u64,
    /// The right sync word followed by a wrong length or version byte.
    pub bad_headers: u64,
    /// Bytes skipped while looking for a sync word (garbage, or the rest of a rejected frame).
    pub skipped_bytes: u64,
    /// Jumps in the device sequence number (each counts once, however many frames it missed).
    pub seq_gaps: u64,
    /// Frames the sequence jumps say are missing.
    pub lost_frames: u64,
    /// Frames with the sequence number of the previous one (dropped, not passed on).
    pub duplicates: u64,
    /// Sequence numbers going backwards by more than half the range: the device restarted.
    pub restarts: u64,
}

impl ParserStats {
    /// Frames that arrived damaged (CRC, short or bad header).
    pub fn corrupted(&self) -> u64 {
        self.crc_errors + self.short_frames + self.bad_headers
    }
}

/// A frame with its sequence number unwrapped to 64 bits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Parsed {
    /// The frame.
    pub frame: Frame,
    /// Device sequence number, unwrapped (first frame: its own 16-bit number).
    pub seq: u64,
}

/// The bytes a parser has received and not yet consumed: `buf[pos..]`. Shared by every
/// frame format's parser (this one and [`crate::xsens::XsensParser`]).
#[derive(Debug, Clone)]
pub(crate) struct ByteWindow {
    pub(crate) buf: Vec<u8>,
    pub(crate) pos: usize,
}

impl ByteWindow {
    pub(crate) fn new() -> Self {
        Self {
            buf: Vec::with_capacity(4096),
            pos: 0,
        }
    }

    /// Appends received bytes, compacting first: what is before `pos` is consumed.
    pub(crate) fn append(&mut self, bytes: &[u8], stats: &mut ParserStats) {
        stats.bytes += bytes.len() as u64;
        if self.pos > 0 && self.pos >= self.buf.len() / 2 {
            self.buf.drain(..self.pos);
            self.pos = 0;
        }
        self.buf.extend_from_slice(bytes);
    }

    /// Moves to the next `lead` byte (a frame's first sync byte), counting what it passes as
    /// skipped. Its index, or `None` when there is none (all consumed) or fewer than `header`
    /// bytes from it have arrived yet.
    pub(crate) fn seek(
        &mut self,
        lead: u8,
        header: usize,
        stats: &mut ParserStats,
    ) -> Option<usize> {
        let avail = &self.buf[self.pos..];
        let Some(off) = avail.iter().position(|&b| b == lead) else {
            stats.skipped_bytes += avail.len() as u64;
            self.pos = self.buf.len();
            return None;
        };
        stats.skipped_bytes += off as u64;
        self.pos += off;
        (self.buf.len() >= self.pos + header).then_some(self.pos)
    }

    /// Forgets the unconsumed rest (after a silence: the next bytes cannot continue it),
    /// counted as a short frame if it starts with the format's first sync byte `lead`.
    pub(crate) fn discard_rest(&mut self, lead: u8, stats: &mut ParserStats) {
        let rest = self.buf.len() - self.pos;
        if rest > 0 {
            if self.buf[self.pos] == lead {
                stats.short_frames += 1;
            }
            stats.skipped_bytes += rest as u64;
        }
        self.buf.clear();
        self.pos = 0;
    }
}

/// The stream parser of one device.
#[derive(Debug, Clone)]
pub struct StreamParser {
    kind: DeviceKind,
    win: ByteWindow,
    seq: SeqUnwrap,
    stats: ParserStats,
}

impl StreamParser {
    /// A parser for frames of `kind`.
    pub fn new(kind: DeviceKind) -> Self {
        Self {
            kind,
            win: ByteWindow::new(),
            seq: SeqUnwrap::default(),
            stats: ParserStats::default(),
        }
    }

    /// Counters so far.
    pub fn stats(&self) -> ParserStats {
        self.stats
    }

    /// Device kind.
    pub fn kind(&self) -> DeviceKind {
        self.kind
    }

    /// Forgets a partial frame (after a silence: the next bytes cannot continue it) and counts
    /// it as short.
    pub fn flush_partial(&mut self) {
        self.win.discard_rest(SYNC0, &mut self.stats);
    }

    /// Feeds bytes; decoded frames are appended to `out` in stream order.
    pub fn push(&mut self, bytes: &[u8], out: &mut Vec<Parsed>) {
        self.win.append(bytes, &mut self.stats);
        self.scan(out);
    }

    fn header_at(&self, i: usize) -> bool {
        self.win.buf.len() >= i + 4 && self.win.buf[i..i + 4] == self.kind.header()
    }

    fn scan(&mut self, out: &mut Vec<Parsed>) {
        let len = self.kind.frame_len();
        let sync1 = self.kind.sync1();
        loop {
            let Some(i) = self.win.seek(SYNC0, 4, &mut self.stats) else {
                return;
            };
            if self.win.buf[i + 1] != sync1 {
                self.skip_one();
                continue;
            }
            if !self.header_at(i) {
                self.stats.bad_headers += 1;
                self.skip_one();
                continue;
            }
            if self.win.buf.len() < i + len {
                return;
            }
            let cand = &self.win.buf[i..i + len];
            if crc_ok(cand) {
                let frame = match self.kind {
                    DeviceKind::Imu => Frame::Imu(decode_imu(cand)),
                    DeviceKind::Ldv => Frame::Ldv(decode_ldv(cand)),
                };
                self.win.pos = i + len;
                self.accept(frame, out);
                continue;
            }
            // A header inside the failed candidate means the frame was cut short and the next
            // one started; otherwise its bytes were damaged. Either way only the first byte is
            // given up, so the next frame is found wherever it starts.
            if (1..len).any(|j| self.header_at(i + j)) {
                self.stats.short_frames += 1;
            } else {
                self.stats.crc_errors += 1;
            }
            self.skip_one();
        }
    }

    fn skip_one(&mut self) {
        self.win.pos += 1;
        self.stats.skipped_bytes += 1;
    }

    fn accept(&mut self, frame: Frame, out: &mut Vec<Parsed>) {
        let Some(seq) = self.seq.next(frame.seq(), &mut self.stats) else {
            return;
        };
        self.stats.frames += 1;
        out.push(Parsed { frame, seq });
    }
}

/// The 16-bit device sequence number unwrapped to 64 bits, with its gaps, duplicates and
/// restarts counted (shared by both parsers).
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct SeqUnwrap {
    last: Option<u64>,
}

impl SeqUnwrap {
    /// The unwrapped number of a frame numbered `s16`, or `None` for a duplicate (dropped).
    pub(crate) fn next(&mut self, s16: u16, stats: &mut ParserStats) -> Option<u64> {
        let seq = match self.last {
            None => s16 as u64,
            Some(last) => {
                let d = s16.wrapping_sub(last as u16);
                if d == 0 {
                    stats.duplicates += 1;
                    return None;
                }
                if d < 0x8000 {
                    if d > 1 {
                        stats.seq_gaps += 1;
                        stats.lost_frames += d as u64 - 1;
                    }
                    last + d as u64
                } else {
                    // Backwards: a restarted device (or a very old duplicate); start over past
                    // the last number so the published sequence never repeats.
                    stats.restarts += 1;
                    last + 1
                }
            }
        };
        self.last = Some(seq);
        Some(seq)
    }
}
