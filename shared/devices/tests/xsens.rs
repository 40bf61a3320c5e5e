//! The Xsens MTData2 format: the byte layout, the round trip body increment → emulator's
//! message → parser → increment (within the f32 quantisation), the axis mapping, lost frames
//! filled from their neighbours and long losses left a gap, and the unwrapping of
//! SampleTimeFine and PacketCounter.

use ldvnav_devices::xsens::{
    Precision, RegularRate, XsensFrame, encode_message, encode_mtdata2, quat_to_rotvec,
    sample_from_body, xdi,
};
use ldvnav_devices::{AxisMap, Frame, Parsed, XsensIncrements, XsensParser, XsensSample};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn parse(bytes: &[u8]) -> (Vec<Parsed>, XsensParser) {
    let mut p = XsensParser::new();
    let mut out = Vec::new();
    p.push(bytes, &mut out);
    (out, p)
}

fn xs(p: &Parsed) -> XsensFrame {
    match p.frame {
        Frame::Xsens(f) => f,
        f => panic!("not an Xsens frame: {f:?}"),
    }
}

fn sample(counter: u16, time: u32) -> XsensSample {
    XsensSample {
        packet_counter: counter,
        sample_time_fine: time,
        delta_q: [1.0, 0.0, 0.0, 0.0],
        delta_v: [0.0, 0.0, 0.049],
        status_word: Some(0),
    }
}

#[test]
fn layout_matches_the_documented_table() {
    let b = encode_mtdata2(&sample(0x0102, 0x0A0B_0C0D), Precision::F32);
    // 4 header + (5 + 7 + 19 + 15 + 7) data + 1 checksum.
    assert_eq!(b.len(), 58);
    assert_eq!(&b[..4], &[0xFA, 0xFF, 0x36, 53]);
    // PacketCounter then SampleTimeFine, big-endian identifiers, sizes and values.
    assert_eq!(&b[4..9], &[0x10, 0x20, 2, 0x01, 0x02]);
    assert_eq!(&b[9..16], &[0x10, 0x60, 4, 0x0A, 0x0B, 0x0C, 0x0D]);
    assert_eq!(&b[16..19], &[0x80, 0x30, 16]);
    assert_eq!(&b[19..23], &1.0f32.to_be_bytes());
    assert_eq!(&b[35..38], &[0x40, 0x10, 12]);
    assert_eq!(&b[46..50], &0.049f32.to_be_bytes());
    assert_eq!(&b[50..53], &[0xE0, 0x20, 4]);
    // The checksum makes the sum from the bus id on 0 mod 256.
    assert_eq!(b[1..].iter().fold(0u8, |a, &x| a.wrapping_add(x)), 0);
    // The protocol's own example: ReqDID (MID 0x00, no data) is FA FF 00 00 01.
    assert_eq!(
        encode_message(0x00, &[]),
        vec![0xFA, 0xFF, 0x00, 0x00, 0x01]
    );
    let f64_ = encode_mtdata2(&sample(1, 2), Precision::F64);
    assert_eq!(f64_.len(), 58 + 16 + 12);
    assert_eq!(&f64_[16..19], &[0x80, 0x33, 32]);
}

#[test]
fn both_precisions_and_the_extended_length_decode() {
    let s = XsensSample {
        delta_q: [0.999_999_5, 1e-3, -2e-4, 3e-4],
        delta_v: [0.01, -0.02, 0.049],
        ..sample(7, 123_456)
    };
    for p in [Precision::F32, Precision::F64] {
        let (out, _) = parse(&encode_mtdata2(&s, p));
        assert_eq!(out.len(), 1, "{p:?}");
        let f = xs(&out[0]);
        assert_eq!(
            (f.seq, f.sample_time_fine, f.tick),
            (7, 123_456, 123_456_000)
        );
        let tol = if p == Precision::F32 { 1e-7 } else { 0.0 };
        for k in 0..4 {
            assert!((f.delta_q[k] - s.delta_q[k]).abs() <= tol * s.delta_q[k].abs().max(1e-3));
        }
    }
    // An unknown packet of 250 bytes pushes the data over 254: the extended length.
    let mut data = encode_mtdata2(&s, Precision::F32)[4..57].to_vec();
    data.extend_from_slice(&[0x08, 0x10, 250]);
    data.extend(std::iter::repeat_n(0xAB, 250));
    let b = encode_message(0x36, &data);
    assert_eq!(&b[3..6], &[0xFF, 0x01, 0x32]);
    let (out, p) = parse(&b);
    assert_eq!(out.len(), 1);
    assert_eq!(xs(&out[0]).unknown_packets, 1);
    assert_eq!(p.xsens_stats().unknown_packets, 1);
}

#[test]
fn refusals_are_counted_by_cause() {
    let good = encode_mtdata2(&sample(1, 10), Precision::F32);
    // A wrong size for a known identifier (DeltaV of 8 bytes), checksum correct.
    let mut data = good[4..57].to_vec();
    data[33] = 8;
    data.drain(42..46);
    let (out, p) = parse(&encode_message(0x36, &data));
    assert!(out.is_empty());
    assert_eq!(p.xsens_stats().bad_structure, 1);
    // No SampleTimeFine.
    let mut data = good[4..57].to_vec();
    data.drain(5..12);
    let (out, p) = parse(&encode_message(0x36, &data));
    assert!(out.is_empty());
    assert_eq!(p.xsens_stats().incomplete, 1);
    // DeltaQ that is not a unit quaternion.
    let s = XsensSample {
        delta_q: [0.9, 0.0, 0.0, 0.0],
        ..sample(1, 10)
    };
    let (out, p) = parse(&encode_mtdata2(&s, Precision::F32));
    assert!(out.is_empty());
    assert_eq!(p.xsens_stats().implausible, 1);
    assert_eq!(p.stats().corrupted(), 1);
    // Another message (MID 0x42, an error message) is passed over, not counted as damage.
    let (out, p) = parse(&encode_message(0x42, &[0x04]));
    assert!(out.is_empty());
    assert_eq!(p.stats().corrupted(), 0);
}

#[test]
fn axis_mapping_parses_validates_and_maps() {
    let d = AxisMap::default();
    assert_eq!(d.to_string(), "-y,x,z");
    assert_eq!("-y,x,z".parse::<AxisMap>().unwrap(), d);
    // Default: sensor x forward, y left, z up.
    assert_eq!(d.to_body([1.0, 0.0, 0.0]), [0.0, 1.0, 0.0]);
    assert_eq!(d.to_body([0.0, 1.0, 0.0]), [-1.0, 0.0, 0.0]);
    assert_eq!(d.to_body([0.0, 0.0, 1.0]), [0.0, 0.0, 1.0]);
    // A sensor mounted upside down with x to the right: body right = x, forward = y, up = −z
    // would be a reflection; x right, y backward, z down is a rotation.
    assert!("x,y,-z".parse::<AxisMap>().is_err());
    let m: AxisMap = "x,-y,-z".parse().unwrap();
    assert_eq!(m.to_body([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0]);
    for bad in ["x,y", "x,x,z", "x,y,w", "-y,x,-z", ""] {
        assert!(bad.parse::<AxisMap>().is_err(), "{bad:?}");
    }
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for s in ["x,y,z", "y,z,x", "-z,y,x", "-y,x,z", "y,-x,z"] {
        let m: AxisMap = s.parse().unwrap();
        let v: [f64; 3] = [0, 1, 2].map(|_| rng.random_range(-1.0..1.0));
        assert_eq!(m.to_body(m.to_sensor(v)), v, "{s}");
        // A rotation keeps the cross product: (a × b) maps to (Ma × Mb).
        let cross = |a: [f64; 3], b: [f64; 3]| {
            [
                a[1] * b[2] - a[2] * b[1],
                a[2] * b[0] - a[0] * b[2],
                a[0] * b[1] - a[1] * b[0],
            ]
        };
        let (a, b) = ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0]);
        assert_eq!(
            m.to_body(cross(a, b)),
            cross(m.to_body(a), m.to_body(b)),
            "{s}"
        );
    }
}

/// A smoothly turning and accelerating vehicle's body increments over 5 ms frames.
fn trajectory(n: usize, seed: u64) -> Vec<([f64; 3], [f64; 3])> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let ph: [f64; 6] = [0; 6].map(|_| rng.random_range(0.0..std::f64::consts::TAU));
    (0..n)
        .map(|k| {
            let t = k as f64 * 0.005;
            let w = [0, 1, 2].map(|i| 0.8 * (0.7 * t + ph[i]).sin() * 0.005);
            let v = [0, 1, 2].map(|i| {
                2.0 * (0.3 * t + ph[3 + i]).sin() * 0.005 + if i == 2 { 0.049 } else { 0.0 }
            });
            (w, v)
        })
        .collect()
}

fn encode_all(truth: &[([f64; 3], [f64; 3])], axes: &AxisMap, t0: u32) -> Vec<Vec<u8>> {
    truth
        .iter()
        .enumerate()
        .map(|(k, (w, v))| {
            let s = sample_from_body(
                k as u16,
                t0.wrapping_add(50 * k as u32),
                *w,
                *v,
                (true, true),
                axes,
            );
            encode_mtdata2(&s, Precision::F32)
        })
        .collect()
}

#[test]
fn round_trip_returns_the_body_increments_within_f32_quantisation() {
    let truth = trajectory(20_000, 1);
    for axes in ["-y,x,z", "y,z,x", "x,-y,-z"] {
        let axes: AxisMap = axes.parse().unwrap();
        let bytes: Vec<u8> = encode_all(&truth, &axes, 0).concat();
        let (out, p) = parse(&bytes);
        assert_eq!(out.len(), truth.len());
        assert_eq!(p.stats().corrupted(), 0);
        let mut inc = XsensIncrements::new(3, axes);
        assert!(
            inc.next(&xs(&out[0]), out[0].seq).is_none(),
            "first frame: no interval"
        );
        let (mut worst_a, mut worst_v) = (0.0f64, 0.0f64);
        for (k, p) in out.iter().enumerate().skip(1) {
            let d = inc.next(&xs(p), p.seq).unwrap();
            assert_eq!((d.interval_ticks, d.bridged), (50_000, 0));
            for i in 0..3 {
                worst_a = worst_a.max((d.dtheta_rad[i] - truth[k].0[i]).abs());
                // f32 keeps 24 bits: half an ulp relative.
                let tol_v = truth[k].1[i].abs() * 2f64.powi(-24) * 1.01 + 1e-15;
                let ev = (d.dv_m_per_s[i] - truth[k].1[i]).abs();
                assert!(
                    ev <= tol_v,
                    "frame {k} axis {i}: Δv error {ev:e} > {tol_v:e}"
                );
                worst_v = worst_v.max(ev);
            }
        }
        // Δθ goes through a quaternion: components of ~2·10⁻³ (ulp 2.3·10⁻¹⁰) and q0 ≈ 1
        // (ulp 6·10⁻⁸, relative to the angle): a few 10⁻¹⁰ rad.
        assert!(worst_a < 1e-9, "{axes}: worst Δθ error {worst_a:e} rad");
        eprintln!("{axes}: worst Δθ error {worst_a:.2e} rad, Δv {worst_v:.2e} m/s");
    }
}

#[test]
fn up_to_three_lost_frames_are_filled_and_longer_losses_stay_gaps() {
    let truth = trajectory(4_000, 2);
    let axes = AxisMap::default();
    let msgs = encode_all(&truth, &axes, 1_000);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut inc = XsensIncrements::new(3, axes);
    let mut p = XsensParser::new();
    let (mut k, mut out) = (0usize, Vec::new());
    let (mut filled, mut gaps, mut restarts) = (0u64, 0u64, 0u64);
    let mut prev_k: Option<usize> = None;
    let mut skipped = 0u64;
    let mut handle = |out: &[Parsed], filled: &mut u64, gaps: &mut u64, restarts: &mut u64| {
        for x in out {
            let k = x.seq as usize;
            let d = inc.next(&xs(x), x.seq);
            let lost = prev_k.map(|pk| k - pk - 1);
            match (d, lost) {
                (None, None) => *restarts += 1,
                (None, Some(l)) => {
                    assert!(l > 3, "a loss of {l} must be filled");
                    *gaps += 1;
                }
                (Some(d), Some(l)) => {
                    assert!(l <= 3);
                    assert_eq!(d.bridged as usize, l);
                    assert_eq!(d.interval_ticks, 50_000 * (l as u64 + 1));
                    // The span's true motion against the filled one: the rate is smooth (0.8
                    // rad/s swinging at 0.7 rad/s, 2 m/s² at 0.3 rad/s), so linear
                    // interpolation over ≤ 20 ms misses by ~ rate'' · T³: far under 10⁻⁶.
                    for i in 0..3 {
                        let ta: f64 = (k - l..=k).map(|j| truth[j].0[i]).sum();
                        let tv: f64 = (k - l..=k).map(|j| truth[j].1[i]).sum();
                        assert!((d.dtheta_rad[i] - ta).abs() < 1e-6, "Δθ over {l} lost");
                        assert!((d.dv_m_per_s[i] - tv).abs() < 1e-6, "Δv over {l} lost");
                    }
                    *filled += l as u64;
                }
                (Some(_), None) => unreachable!(),
            }
            prev_k = Some(k);
        }
    };
    while k < msgs.len() {
        out.clear();
        p.push(&msgs[k], &mut out);
        handle(&out, &mut filled, &mut gaps, &mut restarts);
        // Lose 0 (mostly) to 6 frames.
        let skip = if rng.random_bool(0.2) {
            rng.random_range(1..=6)
        } else {
            0
        };
        skipped += skip as u64;
        k += 1 + skip;
    }
    out.clear();
    p.flush_partial(&mut out);
    handle(&out, &mut filled, &mut gaps, &mut restarts);
    eprintln!("filled {filled} frames, {gaps} gaps, {restarts} restarts");
    assert!(filled > 100 && gaps > 30 && restarts == 1);
    // Every frame skipped is counted lost by the parser, filled or not.
    assert_eq!(p.stats().lost_frames, skipped);
}

#[test]
fn sample_time_fine_and_packet_counter_unwrap() {
    // Counter through 2¹⁶, SampleTimeFine through 2³² (4.97 days at 10 kHz).
    let t0 = u32::MAX - 120;
    let bytes: Vec<u8> = (0..6u32)
        .flat_map(|k| {
            encode_mtdata2(
                &sample(65_533u16.wrapping_add(k as u16), t0.wrapping_add(50 * k)),
                Precision::F32,
            )
        })
        .collect();
    let (out, p) = parse(&bytes);
    let seqs: Vec<u64> = out.iter().map(|x| x.seq).collect();
    let ticks: Vec<u64> = out.iter().map(|x| xs(x).tick).collect();
    assert_eq!(seqs, (65_533..65_539).collect::<Vec<u64>>());
    assert_eq!(
        ticks,
        (0..6)
            .map(|k| (t0 as u64 + 50 * k) * 1000)
            .collect::<Vec<u64>>()
    );
    assert_eq!(p.xsens_stats().time_wraps, 1);
    // A step back that is not a wrap (the device restarted) is passed on as a step back,
    // for the clock fit to see.
    let mut b2 = bytes.clone();
    b2.extend(encode_mtdata2(&sample(3, 100), Precision::F32));
    let (out, _) = parse(&b2);
    let last = xs(out.last().unwrap()).tick;
    assert_eq!(last, (100 + (1u64 << 32)) * 1000);
    assert!(last < ticks[5]);
}

#[test]
fn regular_rate_recovers_sample_instants_between_ticks() {
    // A device whose samples fall between its 10 kHz ticks (its output period 50.0025 ticks:
    // the emulator's 200 Hz on a clock 50 ppm fast), then a clock step of 30 ticks.
    let mut r = RegularRate::default();
    let (mut worst_raw, mut worst) = (0.0f64, 0.0f64);
    for k in 0..20_000u64 {
        let step = if k >= 10_000 { 30.0 } else { 0.0 };
        let truth = 1e6 + 50.0025 * k as f64 + 0.3 + step;
        let tick = truth.round() as u64;
        let got = r.next(k, tick);
        // Judged once the window is full (after the start and after the step).
        if (3200..10_000).contains(&k) || k >= 13_200 {
            worst = worst.max((got - truth).abs());
            worst_raw = worst_raw.max((tick as f64 - truth).abs());
        }
    }
    eprintln!("regular rate: worst {worst:.4} ticks, raw {worst_raw:.4}");
    // Raw ticks miss by up to half a tick (50 µs); the line by about 0.5 / 8 slides of the
    // phase through a tick in its 3200-message window.
    assert!(worst_raw > 0.45, "{worst_raw}");
    assert!(worst < 0.1, "regular-rate error {worst} ticks");
    // Samples on the ticks (an MTi's own output): the ticks come back.
    let mut r = RegularRate::default();
    for k in 0..5000u64 {
        assert!((r.next(k, 7 + 50 * k) - (7 + 50 * k) as f64).abs() < 1e-6);
    }
}

#[test]
fn a_rotation_vector_survives_the_quaternion() {
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    for _ in 0..10_000 {
        let r: [f64; 3] = [0, 1, 2].map(|_| rng.random_range(-1.0..1.0));
        let q = ldvnav_devices::xsens::rotvec_to_quat(r);
        let back = quat_to_rotvec(q);
        let neg = quat_to_rotvec(q.map(|x| -x));
        for i in 0..3 {
            assert!((back[i] - r[i]).abs() < 1e-12 && (neg[i] - r[i]).abs() < 1e-12);
        }
    }
    assert_eq!(quat_to_rotvec([1.0, 0.0, 0.0, 0.0]), [0.0; 3]);
    let _ = xdi::DELTA_Q;
}
