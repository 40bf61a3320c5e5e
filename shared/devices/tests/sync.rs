//! The device-clock fit against a known truth: a clock 50 ppm fast with an arbitrary offset,
//! frames at the IMU's and the LDV's rates, a transport with a fixed least delay, 1 ms (1 σ)
//! half-normal jitter, FIFO queueing and delay spikes of 5–50 ms on 2 % of the frames. The
//! mapped time must be within 100 µs of the true instant plus the least delay (the constant
//! the fit cannot see, docs/devices.md) for every frame after lock, over several seeds.

use ldvnav_devices::{ClockSync, SyncConfig};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

const TICK_HZ: f64 = 10e6;
const D0_NS: f64 = 300_000.0;

struct Run {
    worst_ns: f64,
    residual_ns: f64,
    lost: u64,
    drift_ppm: f64,
}

/// Frames every `period_s` for `secs`; `gap` (from, to) [s] sends nothing (a pulled cable);
/// `step_at` steps the device clock by 10 ms.
fn run(seed: u64, period_s: f64, secs: f64, gap: Option<(f64, f64)>, step_at: Option<f64>) -> Run {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let jitter = Normal::<f64>::new(0.0, 1e6).unwrap();
    let drift = 50e-6;
    let offset_ticks = 123_456_789_012u64;
    let mut sync = ClockSync::new(SyncConfig::for_tick_hz(TICK_HZ));
    let host0 = 5_000_000_000i64;
    let mut last_rx = 0f64;
    let mut worst: f64 = 0.0;
    let mut step = 0u64;
    let n = (secs / period_s) as usize;
    for k in 0..n {
        let t = k as f64 * period_s;
        if gap.is_some_and(|(a, b)| t >= a && t < b) {
            continue;
        }
        if step_at.is_some_and(|s| t >= s) {
            step = (0.01 * TICK_HZ) as u64;
        }
        let tick = offset_ticks + (t * (1.0 + drift) * TICK_HZ).round() as u64 + step;
        let true_host = host0 as f64 + t * 1e9;
        let mut d = D0_NS + jitter.sample(&mut rng).abs();
        if rng.random_bool(0.02) {
            d += rng.random_range(5e6..50e6);
        }
        // FIFO: a frame is never received before the one sent ahead of it.
        let rx = (true_host + d).max(last_rx + 1000.0);
        last_rx = rx;
        sync.observe(tick, rx as i64);
        let st = sync.status();
        let since_step = step_at.map_or(f64::INFINITY, |s| t - s);
        // Judged once locked, and (after a step) once the window holds only the new clock.
        if st.locked && !(0.0..16.5).contains(&since_step) {
            let err = sync.map(tick).unwrap() as f64 - (true_host + D0_NS);
            if err.abs() > worst && std::env::var("SYNC_DEBUG").is_ok() {
                eprintln!("t {t:.3} err {:.1} µs", err / 1e3);
            }
            worst = worst.max(err.abs());
        }
    }
    let st = sync.status();
    Run {
        worst_ns: worst,
        residual_ns: st.residual_ns,
        lost: st.lost,
        drift_ppm: st.drift_ppm,
    }
}

fn summary(name: &str, v: &mut [f64]) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    let (med, worst) = (v[v.len() / 2], v[v.len() - 1]);
    eprintln!(
        "{name}: sync error median {:.1} µs, worst {:.1} µs over {} seeds",
        med / 1e3,
        worst / 1e3,
        v.len()
    );
    (med, worst)
}

#[test]
fn fifty_ppm_drift_one_ms_jitter_and_spikes_map_within_100_us() {
    for (name, period) in [("IMU 200 Hz", 0.005), ("LDV 100 Hz", 0.01)] {
        let mut errs = Vec::new();
        for seed in 1..=8 {
            let r = run(seed, period, 300.0, None, None);
            assert_eq!(r.lost, 0, "{name} seed {seed}: no step, no lost fit");
            assert!(
                (r.drift_ppm - 50.0).abs() < 2.0,
                "{name} seed {seed}: drift {}",
                r.drift_ppm
            );
            // Every bucket held a frame delayed less than the jitter's σ beyond the least delay.
            assert!(
                r.residual_ns < 1e6,
                "{name} seed {seed}: residual {}",
                r.residual_ns
            );
            errs.push(r.worst_ns);
        }
        let (_, worst) = summary(name, &mut errs);
        assert!(worst < 100_000.0, "{name}: worst {worst} ns");
    }
}

#[test]
fn pulled_cable_keeps_the_fit() {
    let mut errs = Vec::new();
    for seed in 1..=4 {
        let r = run(seed, 0.005, 120.0, Some((50.0, 52.0)), None);
        assert_eq!(r.lost, 0);
        errs.push(r.worst_ns);
    }
    let (_, worst) = summary("2 s gap", &mut errs);
    assert!(worst < 100_000.0);
}

#[test]
fn clock_step_is_flagged_and_the_fit_recovers() {
    let mut errs = Vec::new();
    for seed in 1..=4 {
        let r = run(seed, 0.005, 120.0, None, Some(60.0));
        // A 10 ms step forward reads as a 10 ms longer delay until the window forgets the old
        // clock, or as a clock 1000s of ppm off: either way the fit is declared lost once.
        assert!(r.lost >= 1, "seed {seed}: the step went unnoticed");
        errs.push(r.worst_ns);
    }
    let (_, worst) = summary("after a 10 ms step", &mut errs);
    assert!(worst < 100_000.0);
}

#[test]
fn device_restart_is_a_lost_fit() {
    let mut s = ClockSync::new(SyncConfig::for_tick_hz(TICK_HZ));
    for k in 0..1000u64 {
        s.observe(1_000_000 + k * 50_000, k as i64 * 5_000_000);
    }
    assert!(s.status().locked);
    s.observe(10, 5_000_000_000);
    assert_eq!(s.status().lost, 1);
    assert!(!s.status().locked);
}
