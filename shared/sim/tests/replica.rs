//! The replica scenarios match docs/replica.md, and the body motion is what the paper is about.

mod common;

use ldvnav_nav::attitude::{quat_from_array, quat_to_euler};
use ldvnav_nav::earth::horizontal_distance_m;
use ldvnav_sim::{SimOptions, SimSample, Simulator};

const OPTS: SimOptions = SimOptions {
    noise_seed: 1,
    vehicle_seed: 1,
    perfect: true,
};

#[test]
fn replica_route_matches_the_specification() {
    let sc = common::load("paper-2018.toml");
    let sim = Simulator::new(&sc, OPTS).expect("simulator");
    let r = sim.route_summary().clone();
    let stops = &r.stop_durations_s;
    let c_share = r.distance_by_class_m[2] / r.distance_m;
    let b_share = r.distance_by_class_m[1] / r.distance_m;
    println!(
        "paper-2018: duration {:.0} s, distance {:.1} m, {} junction turns, {} curves, {} stops \
         ({:.0}-{:.0} s, total {:.0} s), cruise {:.0}-{:.0} km/h, class B {:.1} % / C {:.1} %, max grade {:.2} %",
        r.duration_s,
        r.distance_m,
        r.turns,
        r.curves,
        stops.len(),
        stops.iter().cloned().fold(f64::INFINITY, f64::min),
        stops.iter().cloned().fold(0.0, f64::max),
        stops.iter().sum::<f64>(),
        r.cruise_speed_range_m_per_s.0 * 3.6,
        r.cruise_speed_range_m_per_s.1 * 3.6,
        b_share * 100.0,
        c_share * 100.0,
        r.max_abs_grade * 100.0
    );
    assert!((r.distance_m / 29_670.0 - 1.0).abs() < 0.005);
    assert!((r.duration_s - 7920.0).abs() < 1.0);
    assert!(r.turns >= 40 && r.curves > 0 && r.curves < r.turns);
    assert!(stops.len() >= 20);
    assert!(stops.iter().all(|&d| (20.0..=90.0).contains(&d)));
    assert!(r.cruise_speed_range_m_per_s.0 * 3.6 >= 20.0 - 1e-9);
    assert!(r.cruise_speed_range_m_per_s.1 * 3.6 <= 60.0 + 1e-9);
    assert!(r.max_abs_grade <= 0.04 + 1e-12);
    assert!((0.25..=0.35).contains(&c_share), "{c_share}");

    // Drive it: distance from the truth, start-to-end, body motion.
    let (mut first, mut last) = (None, None);
    let (mut n, mut sum_vz2, mut max_vz, mut sum_p2, mut max_p, mut max_a) =
        (0u64, 0.0, 0.0_f64, 0.0, 0.0_f64, 0.0_f64);
    let mut prev_v: Option<[f64; 3]> = None;
    for s in sim {
        if let SimSample::Truth(t) = s {
            if first.is_none() {
                first = Some(t);
            }
            let q = quat_from_array(&t.q_nb);
            let v_b = q.inverse() * nalgebra::Vector3::from(t.vel_enu_m_per_s);
            let speed = v_b.y;
            if speed > 1.0 {
                // Body-frame vertical velocity and the pitch relative to the road, while moving.
                n += 1;
                sum_vz2 += v_b.z * v_b.z;
                max_vz = max_vz.max(v_b.z.abs());
                let e = quat_to_euler(&q);
                sum_p2 += e.pitch_rad * e.pitch_rad;
                max_p = max_p.max(e.pitch_rad.abs());
            }
            if let Some(p) = prev_v {
                let a = ((t.vel_enu_m_per_s[0] - p[0]).hypot(t.vel_enu_m_per_s[1] - p[1])) / 0.005;
                max_a = max_a.max(a);
            }
            prev_v = Some(t.vel_enu_m_per_s);
            last = Some(t);
        }
    }
    let (first, last) = (first.expect("truth"), last.expect("truth"));
    let start_end = horizontal_distance_m(
        &common::truth_geodetic(&first),
        &common::truth_geodetic(&last),
    );
    println!(
        "truth: driven {:.1} m, start-to-end {:.0} m, body vertical velocity RMS {:.4} m/s (max {:.3}), \
         pitch incl. grade RMS {:.3}° (max {:.3}°), max horizontal acceleration {:.2} m/s²",
        last.distance_m,
        start_end,
        (sum_vz2 / n as f64).sqrt(),
        max_vz,
        (sum_p2 / n as f64).sqrt().to_degrees(),
        max_p.to_degrees(),
        max_a
    );
    assert!((last.distance_m - r.distance_m).abs() < 1.0);
    assert!(start_end >= 5000.0);
    assert!(max_p.to_degrees() < 4.0);
}

#[test]
fn calibration_run_matches_the_specification() {
    let sc = common::load("paper-2018-calibration.toml");
    let sim = Simulator::new(&sc, OPTS).expect("simulator");
    let r = sim.route_summary().clone();
    let spans = ldvnav_sim::Route::build(&sc).expect("route").spans;
    let p_idx = sc
        .segments
        .iter()
        .position(|s| s.label.as_deref() == Some("P"))
        .expect("P");
    let q_idx = sc
        .segments
        .iter()
        .position(|s| s.label.as_deref() == Some("Q"))
        .expect("Q");
    let pq = spans[q_idx].s0_m - spans[p_idx].s0_m;
    println!(
        "calibration: duration {:.1} s, P→Q {:.2} m, stops P {:.0} s, Q {:.0} s",
        r.duration_s,
        pq,
        spans[p_idx].t1_s - spans[p_idx].t0_s,
        spans[q_idx].t1_s - spans[q_idx].t0_s
    );
    assert!((pq - 4000.0).abs() < 0.1);
    assert_eq!(spans[0].t1_s, 120.0);
    assert_eq!(r.turns + r.curves, 0);
    // Same sensor sections as the drive, so one vehicle seed draws one vehicle.
    let drive = common::load("paper-2018.toml");
    assert_eq!(drive.imu, sc.imu);
    assert_eq!(drive.ldv, sc.ldv);
}
