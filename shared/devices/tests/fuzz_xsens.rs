//! Property test of the Xsens MTData2 parser over 10⁶ byte sequences: random bytes, and
//! streams of valid messages with garbage bursts and damaged messages, pushed in random
//! chunks. Beyond "never panics": every intact message comes out in order (the parser is
//! back in step at the first message after any garbage, so within two), and what else comes
//! out — damaged messages the 8-bit checksum and the structural and plausibility checks let
//! through — is counted as false accepts and bounded (docs/devices.md gives the rate).

use ldvnav_devices::xsens::{Precision, encode_message, encode_mtdata2, sample_from_body};
use ldvnav_devices::{AxisMap, Frame, Parsed, XsensFrame, XsensParser};
use rand::{Rng, RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

mod common;

/// Sequences per test (×2 tests = 10⁶).
const SEQUENCES: usize = 500_000;

/// A message of a vehicle's typical increments (5 ms frames), and the frame it decodes to.
fn message(seq: u16, rng: &mut ChaCha8Rng) -> (XsensFrame, Vec<u8>) {
    let w: [f64; 3] = [0, 1, 2].map(|_| rng.random_range(-5e-3..5e-3));
    let v: [f64; 3] = [0, 1, 2].map(|_| rng.random_range(-0.15..0.15));
    let time: u32 = rng.random();
    let valid = (rng.random_bool(0.95), rng.random_bool(0.95));
    let s = sample_from_body(seq, time, w, v, valid, &AxisMap::default());
    let p = if rng.random_bool(0.2) {
        Precision::F64
    } else {
        Precision::F32
    };
    let b = encode_mtdata2(&s, p);
    // What the parser gives back: the values at the wire's precision.
    let mut single = XsensParser::new();
    let mut out = Vec::new();
    single.push(&b, &mut out);
    single.flush_partial(&mut out);
    assert_eq!(out.len(), 1, "{b:02x?}: {:?}", single.stats());
    let Frame::Xsens(f) = out[0].frame else {
        unreachable!()
    };
    // Compared by the time sent (the parser's tick depends on the stream's history).
    let f = XsensFrame {
        tick: f.sample_time_fine as u64,
        ..f
    };
    (f, b)
}

fn push_chunked(p: &mut XsensParser, bytes: &[u8], rng: &mut ChaCha8Rng) -> Vec<Parsed> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < bytes.len() {
        let n = rng.random_range(1..=180).min(bytes.len() - i);
        p.push(&bytes[i..i + n], &mut out);
        i += n;
    }
    p.flush_partial(&mut out);
    out
}

fn garbage(rng: &mut ChaCha8Rng, n: usize) -> Vec<u8> {
    let mut g = vec![0u8; n];
    rng.fill_bytes(&mut g);
    // False starts made common: preambles, whole MTData2 headers, and other messages.
    for _ in 0..rng.random_range(0..4) {
        if n >= 4 {
            let at = rng.random_range(0..=n - 4);
            g[at..at + 3].copy_from_slice(&[0xFA, 0xFF, 0x36]);
            if rng.random_bool(0.5) {
                // A plausible length byte.
                g[at + 3] = rng.random_range(40..90);
            }
        }
    }
    if n >= 8 && rng.random_bool(0.1) {
        let m = encode_message(0x42, &[rng.random()]);
        let at = rng.random_range(0..=n - m.len());
        g[at..at + m.len()].copy_from_slice(&m);
    }
    g
}

/// The kinds of damage, by [`damage`]'s class.
const CLASSES: [&str; common::DAMAGE_CLASSES] = [
    "one bit flipped",
    "2-5 bits flipped",
    "a byte dropped",
    "a byte duplicated",
    "cut short",
    "garbage inside",
];

fn frames(out: &[Parsed]) -> Vec<XsensFrame> {
    out.iter()
        .map(|p| match p.frame {
            // The unwrapped tick depends on the stream's history; the sent time is compared.
            Frame::Xsens(f) => XsensFrame {
                tick: f.sample_time_fine as u64,
                ..f
            },
            f => panic!("not an Xsens frame: {f:?}"),
        })
        .collect()
}

#[test]
fn random_bytes_never_panic_and_almost_never_yield_a_message() {
    let mut rng = ChaCha8Rng::seed_from_u64(0x5eed_0036);
    let (mut bytes_total, mut accepted, mut judged) = (0u64, 0u64, 0u64);
    for _ in 0..SEQUENCES {
        let n = rng.random_range(0..400);
        let bytes = garbage(&mut rng, n);
        let mut p = XsensParser::new();
        let out = push_chunked(&mut p, &bytes, &mut rng);
        let s = p.stats();
        assert_eq!(s.bytes, n as u64);
        assert!(s.skipped_bytes <= s.bytes);
        bytes_total += n as u64;
        accepted += out.len() as u64;
        judged += s.corrupted();
    }
    eprintln!(
        "Xsens random: {SEQUENCES} sequences, {bytes_total} bytes, {judged} candidates \
         rejected, {accepted} accepted (false accepts)"
    );
    assert!(judged > 100_000, "planted headers are judged and rejected");
    // A candidate needs its checksum (1 in 256), packets that fill its length exactly with
    // the four the reader needs at their sizes, a unit DeltaQ and a bounded DeltaV: none in
    // random bytes.
    assert_eq!(accepted, 0);
}

#[test]
fn mutated_streams_resync_at_once_and_false_accepts_are_rare() {
    let mut rng = ChaCha8Rng::seed_from_u64(0xfa11_0036);
    let (mut damaged_total, mut bursts, mut redrawn, mut false_accepts) = (0u64, 0u64, 0u64, 0u64);
    let (mut rejected, mut lost_total, mut cost) = (0u64, 0u64, 0u64);
    let mut by_class = [(0u64, 0u64); CLASSES.len()];
    let mut case = 0;
    while case < SEQUENCES {
        let n = rng.random_range(2..8usize);
        let seq0: u16 = rng.random();
        // One kind of damage per case, so that false accepts are told by kind.
        let class = rng.random_range(0..CLASSES.len());
        let mut bytes = Vec::new();
        let mut intact = Vec::new();
        let mut damaged = 0u64;
        let mut damaged_origs: Vec<Vec<u8>> = Vec::new();
        for k in 0..n {
            if rng.random_bool(0.25) {
                let len = rng.random_range(1..120);
                bytes.extend(garbage(&mut rng, len));
                bursts += 1;
            }
            let (frame, mut enc) = message(seq0.wrapping_add(k as u16), &mut rng);
            if k > 0 && k + 1 < n && rng.random_bool(0.3) {
                damaged_origs.push(enc.clone());
                common::damage(&mut enc, class, &mut rng, garbage);
                damaged += 1;
            } else {
                intact.push(frame);
            }
            bytes.extend(enc);
        }
        // Damage that is no damage in context (the message still whole in the stream) says
        // nothing: draw another case.
        if damaged_origs
            .iter()
            .any(|o| bytes.windows(o.len()).any(|w| w == o.as_slice()))
        {
            redrawn += 1;
            continue;
        }
        let mut p = XsensParser::new();
        let out = push_chunked(&mut p, &bytes, &mut rng);
        let got = frames(&out);
        // Every intact message out, in order; anything else is a false accept. A false
        // accept can cost the intact message behind it (a damaged sequence number makes that
        // one a duplicate): a missing intact message must be explained by one.
        let extra = got.iter().filter(|g| !intact.contains(g)).count() as u64;
        let kept: Vec<&XsensFrame> = got.iter().filter(|g| intact.contains(g)).collect();
        let missing = intact.len() - kept.len();
        assert!(
            kept.iter().zip(&intact).all(|(a, b)| *a == b) || missing > 0,
            "case {case}: out of order"
        );
        if missing > 0 {
            assert!(
                extra >= missing as u64,
                "case {case}: {missing} intact messages missing, {extra} false accepts: got \
                 {got:?} from {bytes:02x?}, {:?}",
                p.stats()
            );
            cost += missing as u64;
        }
        false_accepts += extra;
        by_class[class].0 += damaged;
        by_class[class].1 += extra;
        let s = p.stats();
        if extra == 0 {
            assert_eq!(s.lost_frames, damaged, "case {case}: {s:?}");
        }
        damaged_total += damaged;
        rejected += s.corrupted();
        lost_total += s.lost_frames;
        case += 1;
    }
    let rate = false_accepts as f64 / damaged_total as f64;
    eprintln!(
        "Xsens mutated: {SEQUENCES} sequences, {damaged_total} damaged messages, {bursts} \
         garbage bursts, {redrawn} redrawn, {rejected} rejections, {lost_total} lost; false \
         accepts {false_accepts} ({rate:.2e} per damaged message), costing {cost} intact messages"
    );
    for (name, (d, fa)) in CLASSES.iter().zip(by_class) {
        eprintln!(
            "  {name}: {d} damaged, {fa} accepted ({:.2e})",
            fa as f64 / d.max(1) as f64
        );
    }
    assert!(redrawn < SEQUENCES as u64 / 100);
    assert!(rejected as f64 >= 0.8 * damaged_total as f64);
    // A flipped bit changes the byte sum by ±2^k: the checksum catches every one.
    assert_eq!(by_class[0].1, 0, "a single flipped bit accepted");
    // Bytes lost, cut or duplicated shift the packets: the structure and the overlap rule
    // catch what the checksum's 1 in 256 lets through, but for damage confined to the last
    // payload (a few per cent of it).
    for k in [2, 3, 4, 5] {
        let r = by_class[k].1 as f64 / by_class[k].0 as f64;
        assert!(r < 1e-3, "{}: false-accept rate {r:.2e}", CLASSES[k]);
    }
    // Several flipped bits can cancel in an additive checksum (the same bit flipped both
    // ways in two bytes): the one weakness structure cannot cover, for damage inside the
    // values. Below the checksum's own 1/256 for random damage, not zero.
    let multi = by_class[1].1 as f64 / by_class[1].0 as f64;
    assert!(multi < 1.5e-2, "multi-bit false-accept rate {multi:.2e}");
    assert!(rate < 3.9e-3, "false-accept rate {rate:.2e}");
}
