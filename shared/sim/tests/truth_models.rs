//! The independent truth model (`TruthModel::Independent`: ECEF integration with the
//! simulator's own geodesy and the exact normal gravity field) against the default one, which
//! shares `ldvnav_nav::earth` with the filter. They describe the same motion, so the truth
//! positions agree to the integration's round-off; the sensed quantities differ only by what
//! the navigation's Earth model leaves out, the north lean of normal gravity off the ellipsoid
//! (−8e-9 s⁻² · h · sin 2L) and the second-order height series' 1e-10 m/s² per metre. A
//! mechanization fed with the independent increments must still reproduce that truth.

mod common;

use ldvnav_nav::earth::horizontal_distance_m;
use ldvnav_nav::mech::{Mechanization, VerticalChannel};
use ldvnav_sim::{SimOptions, SimSample, Simulator, TruthModel, TruthOptions};

const PERFECT: SimOptions = SimOptions {
    noise_seed: 11,
    vehicle_seed: 3,
    perfect: true,
};

fn independent() -> TruthOptions {
    TruthOptions {
        model: TruthModel::Independent,
        ..TruthOptions::default()
    }
}

#[test]
fn independent_truth_differs_only_by_the_gravity_the_navigation_leaves_out() {
    let sc = common::load("smoke.toml");
    let a = Simulator::new(&sc, PERFECT).expect("sim");
    let b = Simulator::with_truth(&sc, PERFECT, None, independent()).expect("sim");
    let (lat, h) = (sc.start.pos.lat_rad, sc.start.pos.height_m);
    let (mut pos, mut height, mut dth, mut df_n, mut n) = (0.0f64, 0.0f64, 0.0f64, 0.0f64, 0);
    let dt = 1.0 / sc.imu.rate_hz;
    for (x, y) in a.zip(b) {
        match (x, y) {
            (SimSample::Truth(x), SimSample::Truth(y)) => {
                pos = pos.max(horizontal_distance_m(
                    &common::truth_geodetic(&x),
                    &common::truth_geodetic(&y),
                ));
                height = height.max((x.height_m - y.height_m).abs());
            }
            (SimSample::Imu(x), SimSample::Imu(y)) => {
                for k in 0..3 {
                    dth = dth.max((x.dtheta_rad[k] - y.dtheta_rad[k]).abs());
                }
                let d =
                    nalgebra::Vector3::from(y.dv_m_per_s) - nalgebra::Vector3::from(x.dv_m_per_s);
                df_n = df_n.max(d.norm() / dt);
                n += 1;
            }
            (x, y) => assert_eq!(x.t_ns(), y.t_ns()),
        }
    }
    // The lean of normal gravity at the smoke route's height (50 m ± its grades): the
    // independent specific force has it, the default's does not.
    let lean = 8.1e-9 * h * (2.0 * lat).sin();
    println!(
        "smoke, {n} IMU intervals: truth position {pos:.2e} m, height {height:.2e} m; \
         |ΔΔθ| {dth:.2e} rad; |Δf| up to {df_n:.3e} m/s² (normal-gravity lean at the start {lean:.3e})"
    );
    // Same velocity integrated two ways (RK4 in geodetic coordinates / in ECEF): round-off.
    assert!(pos < 1e-4 && height < 1e-4, "{pos} m, {height} m");
    // Earth rates: Ω differs by 1.5e-12 rad/s (the original against the 1997 WGS-84 value) and
    // the transport rates by round-off: ≪ 1e-13 rad per 5 ms interval.
    assert!(dth < 1e-13, "{dth}");
    // Specific force: the lean (3.4e-7 m/s² at 50 m, 28°) plus the height series' 5e-9, and
    // the grades' ±30 m of height change it by ±2e-7.
    assert!(
        df_n > 0.5 * lean && df_n < 2.0 * lean + 2e-8,
        "{df_n} vs lean {lean}"
    );
}

/// The navigation's mechanization (with its own Earth model) on the independent increments,
/// started from the true state with the height damped to the truth: the smoke drive stays
/// within the default truth's bound of 5 cm.
#[test]
fn mechanization_reproduces_the_independent_truth() {
    let sc = common::load("smoke.toml");
    let mut sim = Simulator::with_truth(&sc, PERFECT, None, independent()).expect("sim");
    let first = match sim.next() {
        Some(SimSample::Truth(t)) => t,
        other => panic!("first sample must be the t = 0 truth, got {other:?}"),
    };
    let mut mech = Mechanization::new(common::nav_state(&first));
    let mut truth = first;
    let mut max_h = 0.0f64;
    for s in sim {
        match s {
            SimSample::Truth(t) => truth = t,
            SimSample::Imu(i) => {
                mech.set_vertical_channel(VerticalChannel::Damped {
                    height_ref_m: truth.height_m,
                    time_constant_s: 30.0,
                })
                .expect("valid loop");
                mech.update(&common::increment(&i))
                    .expect("valid increment");
                let d = horizontal_distance_m(&common::truth_geodetic(&truth), &mech.state().pos);
                max_h = max_h.max(d);
            }
            _ => {}
        }
    }
    println!("smoke, independent truth: max horizontal {max_h:.3e} m");
    assert!(max_h < 0.05, "{max_h}");
}

/// The 2.2 h replica drive on the independent truth, mechanized from the true state as in
/// consistency.rs. Two things the navigation's Earth model leaves out act as constant errors:
/// the north lean of normal gravity (8.1e-9 s⁻² · h · sin 2L, up to ~1e-6 m/s² on the route's
/// hills) drives a Schuler oscillation of at most 2 · lean · R / g, and the Earth rate (the
/// original WGS-84 Ω against the 1997 defining value, 1.5e-12 rad/s apart) acts as a gyro bias,
/// R · Δω · t ≈ 8 cm after 2.2 h. Measured: 1.48 m, 0.07 m with the lean removed from the
/// independent gravity (RESULTS.md).
#[test]
fn replica_drive_on_the_independent_truth_stays_within_the_gravity_lean() {
    let sc = common::load("paper-2018.toml");
    let mut sim = Simulator::with_truth(&sc, PERFECT, None, independent()).expect("sim");
    let first = match sim.next() {
        Some(SimSample::Truth(t)) => t,
        other => panic!("first sample must be the t = 0 truth, got {other:?}"),
    };
    let mut mech = Mechanization::new(common::nav_state(&first));
    let mut truth = first;
    let (mut max_h, mut last, mut lean) = (0.0f64, 0.0f64, 0.0f64);
    for s in sim {
        match s {
            SimSample::Truth(t) => {
                lean = lean.max(8.1e-9 * t.height_m.abs() * (2.0 * t.lat_rad).sin().abs());
                truth = t;
            }
            SimSample::Imu(i) => {
                mech.set_vertical_channel(VerticalChannel::Damped {
                    height_ref_m: truth.height_m,
                    time_constant_s: 30.0,
                })
                .expect("valid loop");
                mech.update(&common::increment(&i))
                    .expect("valid increment");
                last = horizontal_distance_m(&common::truth_geodetic(&truth), &mech.state().pos);
                max_h = max_h.max(last);
            }
            _ => {}
        }
    }
    let r_over_g = 6.371e6 / 9.79;
    let bound = 2.0 * lean * r_over_g + 6.4e6 * 1.5e-12 * sc.duration_s() + 0.05;
    println!(
        "paper-2018 (2.2 h, perfect sensors), independent truth: max horizontal {max_h:.3} m, \
         final {last:.3} m; largest lean {lean:.2e} m/s², bound {bound:.2} m"
    );
    assert!(max_h < bound, "{max_h} m (bound {bound} m)");
}
