//! Round trips of the frame contents: IMU accumulators → increments (exact sums, lost frames
//! bridged, long gaps not), and the reciprocal counter's frequency resolution.

use ldvnav_devices::frame::{DTHETA_LSB_RAD, DV_LSB_M_PER_S};
use ldvnav_devices::{ImuAccumulator, ImuDifferencer, ImuFrame, beam_frequency_hz, count_beam};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// One interval's true Δθ [rad] and Δv [m/s].
type Truth = ([f64; 3], [f64; 3]);

fn frames(n: usize, seed: u64) -> (Vec<ImuFrame>, Vec<Truth>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut acc = ImuAccumulator::default();
    let mut f = Vec::new();
    let mut truth = Vec::new();
    for k in 0..n {
        // A turning, accelerating vehicle: up to 1 rad/s and 3 g over 5 ms, and gravity.
        let a: [f64; 3] = [0, 1, 2].map(|_| rng.random_range(-5e-3..5e-3));
        let v: [f64; 3] =
            [0, 1, 2].map(|i| rng.random_range(-0.15..0.15) + if i == 2 { 0.049 } else { 0.0 });
        let (da, dv) = acc.add(a, v);
        f.push(ImuFrame {
            seq: k as u16,
            status: 3,
            tick: 1_000 + 50_000 * k as u64,
            interval_ticks: 50_000,
            dtheta: da,
            dv,
        });
        truth.push((a, v));
    }
    (f, truth)
}

#[test]
fn increments_sum_to_the_truth_and_lost_frames_are_bridged() {
    let (f, truth) = frames(200_000, 1);
    let mut d = ImuDifferencer::new(10);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let (mut sum, mut want) = ([0.0f64; 6], [0.0f64; 6]);
    let mut bridged = 0;
    let mut started = false;
    for (k, fr) in f.iter().enumerate() {
        // 1 % of frames lost in transport, never the first or the last.
        if k > 0 && k + 1 < f.len() && rng.random_bool(0.01) {
            if started {
                for i in 0..3 {
                    want[i] += truth[k].0[i];
                    want[3 + i] += truth[k].1[i];
                }
            }
            continue;
        }
        if started {
            for i in 0..3 {
                want[i] += truth[k].0[i];
                want[3 + i] += truth[k].1[i];
            }
        }
        if let Some(x) = d.next(fr, k as u64) {
            bridged += x.bridged;
            for i in 0..3 {
                sum[i] += x.dtheta_rad[i];
                sum[3 + i] += x.dv_m_per_s[i];
            }
        }
        started = true;
    }
    assert!(bridged > 1000, "{bridged}");
    // 1000 s of motion, sums over ±10⁶ LSB wraps: exact to one LSB, nothing lost.
    for i in 0..3 {
        assert!(
            (sum[i] - want[i]).abs() <= 1.01 * DTHETA_LSB_RAD,
            "Δθ {i}: {}",
            sum[i] - want[i]
        );
        assert!(
            (sum[3 + i] - want[3 + i]).abs() <= 1.01 * DV_LSB_M_PER_S,
            "Δv {i}"
        );
    }
}

#[test]
fn a_gap_longer_than_the_bridge_restarts_the_differences() {
    let (f, _) = frames(100, 3);
    let mut d = ImuDifferencer::new(10);
    assert!(
        d.next(&f[0], 0).is_none(),
        "no increment for the first frame"
    );
    let x = d.next(&f[1], 1).unwrap();
    assert_eq!((x.interval_ticks, x.bridged), (50_000, 0));
    let x = d.next(&f[12], 12).unwrap();
    assert_eq!((x.interval_ticks, x.bridged), (11 * 50_000, 10));
    assert!(d.next(&f[24], 24).is_none(), "11 frames lost: not bridged");
    assert_eq!(d.next(&f[25], 25).unwrap().interval_ticks, 50_000);
}

#[test]
fn reciprocal_count_resolves_one_part_in_the_gate() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let (gate, ref_hz) = (1_000_000u32, 100e6);
    for _ in 0..100_000 {
        let f: f64 = rng.random_range(1e3..120e6);
        let b = count_beam(f, gate, ref_hz).unwrap();
        let got = beam_frequency_hz(&b, ref_hz).unwrap();
        // The gate is rounded to a reference tick: half a tick of ~1e6.
        assert!(
            ((got - f) / f).abs() <= 0.5 / b.gate_ticks as f64 + 1e-12,
            "{f} → {got}"
        );
    }
    assert!(count_beam(f64::NAN, gate, ref_hz).is_none());
    assert_eq!(
        beam_frequency_hz(&count_beam(10.0, gate, ref_hz).unwrap(), ref_hz),
        Some(0.0)
    );
}
