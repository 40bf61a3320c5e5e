//! Property tests of both frame parsers over 10⁶ byte sequences: random bytes and streams of
//! valid frames with garbage bursts and damaged frames, pushed in random chunks. Beyond "never
//! panics": every intact frame comes out (so the parser is back in step at the first frame
//! after any garbage), nothing else does, and every damaged frame is counted, by the sequence
//! gap it leaves and (unless only its sync word was hit) by a rejection counter.

use ldvnav_devices::frame::{DeviceKind, IMU_FRAME_LEN, LDV_FRAME_LEN};
use ldvnav_devices::{
    BeamCount, Frame, ImuFrame, LdvFrame, Parsed, StreamParser, encode_imu, encode_ldv,
};
use rand::{Rng, RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

mod common;

/// Sequences per kind and test (×2 kinds ×2 tests = 10⁶).
const SEQUENCES: usize = 250_000;

fn frame_of(kind: DeviceKind, seq: u16, rng: &mut ChaCha8Rng) -> (Frame, Vec<u8>) {
    match kind {
        DeviceKind::Imu => {
            let f = ImuFrame {
                seq,
                status: rng.random(),
                tick: rng.random(),
                interval_ticks: rng.random(),
                dtheta: rng.random(),
                dv: rng.random(),
            };
            (Frame::Imu(f), encode_imu(&f).to_vec())
        }
        DeviceKind::Ldv => {
            let mut beam = || BeamCount {
                count: rng.random(),
                gate_ticks: rng.random(),
                level: rng.random(),
            };
            let f = LdvFrame {
                seq,
                status: 0,
                tick: 0,
                fwd: beam(),
                bwd: beam(),
            };
            let f = LdvFrame {
                status: rng.random(),
                tick: rng.random(),
                ..f
            };
            (Frame::Ldv(f), encode_ldv(&f).to_vec())
        }
    }
}

/// Pushes `bytes` in random chunks (1 byte to 3 frames).
fn push_chunked(p: &mut StreamParser, bytes: &[u8], rng: &mut ChaCha8Rng) -> Vec<Parsed> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < bytes.len() {
        let n = rng.random_range(1..=150).min(bytes.len() - i);
        p.push(&bytes[i..i + n], &mut out);
        i += n;
    }
    out
}

fn garbage(rng: &mut ChaCha8Rng, n: usize) -> Vec<u8> {
    let mut g = vec![0u8; n];
    rng.fill_bytes(&mut g);
    // Make false starts common: sync bytes and whole headers inside the garbage.
    for _ in 0..rng.random_range(0..4) {
        if n >= 4 {
            let at = rng.random_range(0..=n - 4);
            let k = if rng.random_bool(0.5) {
                DeviceKind::Imu
            } else {
                DeviceKind::Ldv
            };
            g[at..at + 4].copy_from_slice(&k.header());
        }
    }
    g
}

#[test]
fn random_bytes_never_panic_and_yield_no_frames() {
    for kind in [DeviceKind::Imu, DeviceKind::Ldv] {
        let mut rng = ChaCha8Rng::seed_from_u64(0x5eed ^ kind.sync1() as u64);
        let mut total = ParserTotals::default();
        for _ in 0..SEQUENCES {
            let n = rng.random_range(0..400);
            let bytes = garbage(&mut rng, n);
            let mut p = StreamParser::new(kind);
            let out = push_chunked(&mut p, &bytes, &mut rng);
            let s = p.stats();
            // A random candidate needs its 4 header bytes and a 32-bit CRC to match: 2⁻³² per
            // planted header, so none in 10⁶ sequences.
            assert!(
                out.is_empty(),
                "{kind:?}: a frame out of garbage {bytes:02x?}"
            );
            assert_eq!(s.bytes, n as u64);
            assert!(s.skipped_bytes <= s.bytes);
            total.add(&s);
        }
        eprintln!("{kind:?} random: {total:?}");
        assert!(
            total.corrupted > 0,
            "planted headers are judged and rejected"
        );
    }
}

#[derive(Debug, Default)]
struct ParserTotals {
    bytes: u64,
    frames: u64,
    corrupted: u64,
    lost: u64,
}
impl ParserTotals {
    fn add(&mut self, s: &ldvnav_devices::ParserStats) {
        self.bytes += s.bytes;
        self.frames += s.frames;
        self.corrupted += s.corrupted();
        self.lost += s.lost_frames;
    }
}

#[test]
fn mutated_streams_resync_at_once_and_count_every_damaged_frame() {
    for kind in [DeviceKind::Imu, DeviceKind::Ldv] {
        let mut rng = ChaCha8Rng::seed_from_u64(0xfa11 ^ kind.sync1() as u64);
        let (mut damaged_total, mut garbage_bursts, mut redrawn) = (0u64, 0u64, 0u64);
        let mut total = ParserTotals::default();
        let mut case = 0;
        while case < SEQUENCES {
            let n = rng.random_range(2..8usize);
            let seq0: u16 = rng.random();
            let mut bytes = Vec::new();
            let mut intact = Vec::new();
            let mut damaged = 0u64;
            let mut damaged_origs: Vec<Vec<u8>> = Vec::new();
            for k in 0..n {
                if rng.random_bool(0.25) {
                    let len = rng.random_range(1..120);
                    bytes.extend(garbage(&mut rng, len));
                    garbage_bursts += 1;
                }
                let (frame, mut enc) = frame_of(kind, seq0.wrapping_add(k as u16), &mut rng);
                // First and last intact: a damaged frame then always shows as a sequence gap.
                if k > 0 && k + 1 < n && rng.random_bool(0.3) {
                    damaged_origs.push(enc.clone());
                    {
                        let class = rng.random_range(0..common::DAMAGE_CLASSES);
                        common::damage(&mut enc, class, &mut rng, garbage);
                    }
                    damaged += 1;
                } else {
                    intact.push(frame);
                }
                bytes.extend(enc);
            }
            // Some damage is no damage in context: a duplicated byte in a run at the end of a
            // frame only appends garbage, and a frame cut by its last byte is whole again when
            // the next byte happens to equal it. Such a case says nothing: draw another.
            if damaged_origs
                .iter()
                .any(|o| bytes.windows(o.len()).any(|w| w == o.as_slice()))
            {
                redrawn += 1;
                continue;
            }
            let mut p = StreamParser::new(kind);
            let out = push_chunked(&mut p, &bytes, &mut rng);
            let got: Vec<Frame> = out.iter().map(|x| x.frame).collect();
            assert_eq!(
                got, intact,
                "{kind:?} case {case}: intact frames in, the same out"
            );
            let s = p.stats();
            assert_eq!(s.lost_frames, damaged, "{kind:?} case {case}: {s:?}");
            // Only a damaged sync word or a frame cut before its header escapes the rejection
            // counters (it is skipped as garbage); everything else is judged and rejected.
            assert!(s.corrupted() <= s.bytes);
            damaged_total += damaged;
            total.add(&s);
            case += 1;
        }
        eprintln!(
            "{kind:?} mutated: {damaged_total} damaged frames, {garbage_bursts} bursts, \
             {redrawn} cases redrawn, {total:?}"
        );
        assert!(
            redrawn < SEQUENCES as u64 / 100,
            "the redraw is for rare cases only"
        );
        assert_eq!(total.lost, damaged_total);
        // Most damage hits the body of a frame: rejected by the CRC or as a short frame.
        assert!(
            total.corrupted as f64 >= 0.8 * damaged_total as f64,
            "{total:?}"
        );
    }
}

#[test]
fn truncated_frame_counts_short_and_flipped_bit_counts_crc() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for kind in [DeviceKind::Imu, DeviceKind::Ldv] {
        let (_, a) = frame_of(kind, 10, &mut rng);
        let (fb, b) = frame_of(kind, 11, &mut rng);
        let (fc, mut c) = frame_of(kind, 12, &mut rng);
        let (fd, d) = frame_of(kind, 13, &mut rng);
        let mut p = StreamParser::new(kind);
        let mut out = Vec::new();
        // a cut short (cable pulled mid-frame), then b, then c with a flipped bit, then d.
        p.push(&a[..a.len() - 7], &mut out);
        p.push(&b, &mut out);
        c[20] ^= 0x10;
        p.push(&c, &mut out);
        p.push(&d, &mut out);
        let s = p.stats();
        assert_eq!(
            out.iter().map(|x| x.frame).collect::<Vec<_>>(),
            vec![fb, fd]
        );
        assert_eq!(
            (s.short_frames, s.crc_errors, s.seq_gaps, s.lost_frames),
            (1, 1, 1, 1)
        );
        let _ = fc;
        assert_eq!(out[1].seq, 13);
    }
}

#[test]
fn sequence_unwraps_duplicates_drop_and_restarts_count() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let mut p = StreamParser::new(DeviceKind::Imu);
    let mut out = Vec::new();
    for s in [65534u16, 65535, 0, 0, 1, 5, 2] {
        p.push(&frame_of(DeviceKind::Imu, s, &mut rng).1, &mut out);
    }
    let seqs: Vec<u64> = out.iter().map(|x| x.seq).collect();
    assert_eq!(seqs, vec![65534, 65535, 65536, 65537, 65541, 65542]);
    let s = p.stats();
    assert_eq!((s.duplicates, s.lost_frames, s.restarts), (1, 3, 1));
}

#[test]
fn frame_lengths_match_the_documented_tables() {
    assert_eq!(DeviceKind::Imu.frame_len(), IMU_FRAME_LEN);
    assert_eq!((IMU_FRAME_LEN, LDV_FRAME_LEN), (48, 38));
    // The CRC is the standard CRC-32 (check value of "123456789").
    assert_eq!(ldvnav_devices::frame::crc32(b"123456789"), 0xCBF4_3926);
}
