//! The endless drive (`[endless]` scenarios): legs of generated route joined where the car
//! stands, so the truth and the sensors run on without a step, and two simulators with the same
//! seeds give the same drive sample for sample (two producers of a set share one truth).

use ldvnav_sim::{Scenario, SimOptions, SimSample, Simulator};

/// The vehicle set's endless scenario with short legs (2 blocks of ~300 m), so a test sees
/// several joins in minutes of sensor time.
fn short_legs() -> Scenario {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../config/scenarios/endless.toml"
    );
    let text = std::fs::read_to_string(path).unwrap();
    let text = text
        .replace("blocks_per_leg = 8", "blocks_per_leg = 2")
        .replace("mean_block_m = 600.0", "mean_block_m = 300.0");
    assert!(text.contains("blocks_per_leg = 2") && text.contains("mean_block_m = 300.0"));
    Scenario::from_toml_str(&text).unwrap()
}

/// Angle between two attitude quaternions (scalar first) [rad].
fn angle(a: [f64; 4], b: [f64; 4]) -> f64 {
    let d: f64 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
    2.0 * d.abs().min(1.0).acos()
}

/// One stream's sample: its sequence number is the next, its stamp one period after the last
/// (the legs' time axes and counters are one).
fn next_in_stream(state: &mut (u64, Option<u64>), seq: u64, t_ns: u64, period_ns: u64) {
    assert_eq!(seq, state.0, "sequence at {t_ns} ns");
    if let Some(p) = state.1 {
        assert_eq!(t_ns - p, period_ns, "spacing at {t_ns} ns");
    }
    *state = (seq + 1, Some(t_ns));
}

#[test]
fn legs_join_without_a_step_and_two_simulators_agree() {
    let sc = short_legs();
    assert!(sc.endless.is_some());
    for seed in [1_u64, 2, 3] {
        let opts = SimOptions {
            noise_seed: seed,
            vehicle_seed: seed + 10,
            perfect: false,
        };
        let mut a = Simulator::new(&sc, opts).unwrap();
        let mut b = Simulator::new(&sc, opts).unwrap();
        assert!(a.is_endless() && a.duration_s().is_infinite());
        let mut last_truth: Option<ldvnav_samples::TruthState> = None;
        let (mut imu, mut ldv, mut gps) = ((0u64, None), (0u64, None), (0u64, None));
        let mut joins = 0;
        let mut worst_join_angle = 0.0_f64;
        let mut worst_join_force = 0.0_f64;
        let mut leg = a.leg();
        while a.leg() < 4 {
            let x = a.next().expect("an endless drive never ends");
            let y = b.next().unwrap();
            assert_eq!(
                x,
                y,
                "seed {seed}: the two simulators differ at t = {} ns",
                x.t_ns()
            );
            let new_leg = a.leg() != leg;
            leg = a.leg();
            match x {
                SimSample::Truth(t) => {
                    if let Some(p) = last_truth {
                        // One IMU interval apart, always: the legs' time axes are one axis.
                        assert_eq!(t.t_ns - p.t_ns, 5_000_000, "seed {seed} at {} ns", t.t_ns);
                        assert_eq!(t.seq, p.seq + 1);
                        assert!(t.distance_m >= p.distance_m);
                        if new_leg {
                            joins += 1;
                            // The car stands still at a join, on the same road: attitude and
                            // specific force are the previous leg's, to rounding.
                            worst_join_angle = worst_join_angle.max(angle(t.q_nb, p.q_nb));
                            let df: f64 = (0..3)
                                .map(|i| (t.f_b_m_per_s2[i] - p.f_b_m_per_s2[i]).powi(2))
                                .sum::<f64>()
                                .sqrt();
                            worst_join_force = worst_join_force.max(df);
                            let v: f64 = t.vel_enu_m_per_s.iter().map(|v| v * v).sum::<f64>();
                            assert!(v.sqrt() < 1e-3, "seed {seed}: moving at a join");
                            assert!((t.height_m - p.height_m).abs() < 1e-6);
                            assert!((t.lat_rad - p.lat_rad).abs() < 1e-12);
                            assert!((t.lon_rad - p.lon_rad).abs() < 1e-12);
                        }
                    }
                    last_truth = Some(t);
                }
                SimSample::Imu(i) => next_in_stream(&mut imu, i.seq, i.t_ns, 5_000_000),
                SimSample::Ldv(l) => next_in_stream(&mut ldv, l.seq, l.t_ns, 10_000_000),
                SimSample::Gps(g) => next_in_stream(&mut gps, g.seq, g.t_ns, 1_000_000_000),
            }
        }
        assert_eq!(joins, 4, "seed {seed}");
        // At rest on the same road the body attitude is the previous leg's exactly; what
        // is left is the suspension's decayed motion (a 20 s stop is > 40 time constants)
        // and rounding: far below the IMU's 0.0008°/√h noise over one sample.
        assert!(
            worst_join_angle < 1e-7,
            "seed {seed}: {worst_join_angle} rad"
        );
        assert!(
            worst_join_force < 1e-5,
            "seed {seed}: {worst_join_force} m/s²"
        );
    }
}

#[test]
fn a_scenario_is_endless_or_has_segments_not_both() {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../config/scenarios/endless.toml"
    );
    let text = std::fs::read_to_string(path).unwrap()
        + "\n[[segment]]\nkind = \"stationary\"\nduration_s = 1.0\nroad_class = \"B\"\n";
    let e = Scenario::from_toml_str(&text).unwrap_err().to_string();
    assert!(e.contains("either [endless] or [[segment]]"), "{e}");
}
