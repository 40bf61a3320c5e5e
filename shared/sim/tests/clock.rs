//! The LDV on its own clock (`[ldv]` clock_offset_s, clock_drift_ppm, clock_jitter_s,
//! latency_s): samples taken at the clock's true instants, stamped latency + jitter later,
//! delivered in time order; the default clock unchanged.

mod common;

use ldvnav_samples::LdvDoppler;
use ldvnav_sim::scenario::LdvClock;
use ldvnav_sim::{Scenario, SimOptions, SimSample, Simulator};

const OPTS: SimOptions = SimOptions {
    noise_seed: 3,
    vehicle_seed: 2,
    perfect: false,
};

fn ldv_of(sc: &Scenario) -> (Vec<LdvDoppler>, Vec<(u64, u8)>) {
    let mut ldv = Vec::new();
    let mut keys = Vec::new();
    for s in Simulator::new(sc, OPTS).expect("simulator") {
        let rank = match s {
            SimSample::Truth(_) => 0,
            SimSample::Imu(_) => 1,
            SimSample::Ldv(l) => {
                ldv.push(l);
                2
            }
            SimSample::Gps(_) => 3,
        };
        keys.push((s.t_ns(), rank));
    }
    (ldv, keys)
}

/// A pure latency moves the stamp, not the measurement: the same instants (the default
/// clock's), so the same frequencies, validity and noise draws, every stamp 2 ms later; and
/// the stream stays in time order.
#[test]
fn latency_delays_the_stamp_not_the_measurement() {
    let sc = common::load("smoke.toml");
    let (sync, _) = ldv_of(&sc);
    let mut late = sc.clone();
    late.ldv.clock = LdvClock {
        latency_s: 0.002,
        ..LdvClock::default()
    };
    let (delayed, keys) = ldv_of(&late);
    assert!(keys.windows(2).all(|w| w[0] <= w[1]), "time order");
    // The last samples' stamps fall after the drive's end.
    assert!(delayed.len() + 1 >= sync.len() && delayed.len() <= sync.len());
    for (a, b) in sync.iter().zip(&delayed) {
        assert_eq!(b.t_ns, a.t_ns + 2_000_000);
        assert_eq!((b.seq, b.status), (a.seq, a.status));
        // The instant k / rate is recomputed in floating point (≈ 1e-16 s off the node's),
        // so the frequencies agree to rounding, not bit for bit.
        for (x, y) in [
            (a.doppler_fwd_hz, b.doppler_fwd_hz),
            (a.doppler_bwd_hz, b.doppler_bwd_hz),
        ] {
            assert!((x - y).abs() <= 1e-9 * x.abs().max(1.0), "{x} vs {y}");
        }
    }
}

/// 97 Hz (no divisor of 200 Hz), +50 ppm, 3.3 ms phase, 2 ms latency, 0.1 ms jitter: sample k
/// is stamped at offset + k / (97 (1 + 50e-6)) + latency + jitter, the jitter within its 3σ
/// clip with an RMS near its σ, stamps strictly increasing and the whole stream in time
/// order; the count is the clock's.
#[test]
fn an_own_clock_samples_at_its_instants() {
    let mut sc = common::load("smoke.toml");
    sc.ldv.rate_hz = 97.0;
    let clock = LdvClock {
        offset_s: 0.0033,
        drift: 50e-6,
        jitter_s: 1e-4,
        latency_s: 0.002,
    };
    sc.ldv.clock = clock;
    let sim = Simulator::new(&sc, OPTS).expect("simulator");
    let expected = sim.expected_counts().ldv;
    let (ldv, keys) = ldv_of(&sc);
    assert!(keys.windows(2).all(|w| w[0] <= w[1]), "time order");
    assert!(ldv.windows(2).all(|w| w[0].t_ns < w[1].t_ns));
    assert!(ldv.len() as u64 + 1 >= expected && ldv.len() as u64 <= expected + 1);
    let spacing = 1.0 / (97.0 * (1.0 + 50e-6));
    let mut ss = 0.0;
    for (k, s) in ldv.iter().enumerate() {
        assert_eq!(s.seq, k as u64);
        let t_true = clock.offset_s + k as f64 * spacing;
        let j = s.t_ns as f64 * 1e-9 - t_true - clock.latency_s;
        assert!(
            j.abs() <= 3.0 * clock.jitter_s + 1e-9,
            "sample {k}: jitter {j}"
        );
        ss += j * j;
    }
    let rms = (ss / ldv.len() as f64).sqrt();
    // The 3σ clip removes 2.7 % of the variance; 23 000 samples leave ±1 % of noise.
    assert!(
        (rms / clock.jitter_s - 0.987).abs() < 0.03,
        "jitter RMS {rms}"
    );
    // Most samples fall strictly inside IMU intervals.
    let on_ticks = ldv.iter().filter(|s| s.t_ns % 5_000_000 == 0).count();
    assert!(
        on_ticks * 100 < ldv.len(),
        "{on_ticks} of {} on IMU ticks",
        ldv.len()
    );
}

/// Keys are checked when the scenario loads: a jitter that could swap two stamps, a
/// negative latency.
#[test]
fn clock_keys_are_checked() {
    let text = common::scenario_text("smoke.toml");
    let with =
        |extra: &str| text.replace("rate_hz = 100.0\n", &format!("rate_hz = 100.0\n{extra}\n"));
    let e = Scenario::from_toml_str(&with("clock_jitter_s = 0.002")).unwrap_err();
    assert!(e.to_string().contains("clock_jitter_s"), "{e}");
    let e = Scenario::from_toml_str(&with("latency_s = -0.001")).unwrap_err();
    assert!(e.to_string().contains("latency_s"), "{e}");
    let ok = Scenario::from_toml_str(&with("clock_drift_ppm = -50.0\nclock_offset_s = 0.004"))
        .expect("valid clock");
    assert!((ok.ldv.clock.drift + 50e-6).abs() < 1e-15);
}
