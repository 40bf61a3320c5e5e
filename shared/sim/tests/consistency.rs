//! Perfect sensors + the true initial state: the strapdown mechanization of
//! `ldvnav_nav::mech` must reproduce the truth, which checks that the simulated increments are
//! the integrals of the truth's ω_ib^b and f^b (and that the truth itself is self-consistent).
//! `perfect` zeroes the IMU mounting with every other error, so the mounting geometry (IMU
//! attitude = vehicle attitude turned by the mounting) is checked separately with perfect sensors
//! on an explicitly mis-mounted vehicle ([`Simulator::with_vehicle`]).

mod common;

use ldvnav_nav::earth::horizontal_distance_m;
use ldvnav_nav::mech::{Mechanization, VerticalChannel};
use ldvnav_sim::{Scenario, SimOptions, SimSample, Simulator, VehicleParams};

const PERFECT: SimOptions = SimOptions {
    noise_seed: 11,
    vehicle_seed: 3,
    perfect: true,
};

struct Errors {
    max_horizontal_m: f64,
    final_horizontal_m: f64,
    max_vertical_m: f64,
}

/// Runs the mechanization against the truth. The vertical channel is damped towards the true
/// height (free-inertial height diverges with τ ≈ 570 s whatever the inputs' accuracy); the
/// horizontal channels are free.
fn run(sc: &Scenario, panels: usize) -> Errors {
    run_sim(Simulator::with_panels(sc, PERFECT, panels).expect("simulator"))
}

/// Perfect sensors on an IMU mounted at (yaw, pitch, roll) [°] to the vehicle (LDV) frame.
fn mounted(sc: &Scenario, yaw_deg: f64, pitch_deg: f64, roll_deg: f64) -> Simulator {
    let v = VehicleParams {
        ldv_mount_yaw_rad: yaw_deg.to_radians(),
        ldv_mount_pitch_rad: pitch_deg.to_radians(),
        ldv_mount_roll_rad: roll_deg.to_radians(),
        ..VehicleParams::default()
    };
    Simulator::with_vehicle(sc, PERFECT, v).expect("simulator")
}

fn run_sim(mut sim: Simulator) -> Errors {
    let first = match sim.next() {
        Some(SimSample::Truth(t)) => t,
        other => panic!("first sample must be the t = 0 truth, got {other:?}"),
    };
    let mut mech = Mechanization::new(common::nav_state(&first));
    let mut e = Errors {
        max_horizontal_m: 0.0,
        final_horizontal_m: 0.0,
        max_vertical_m: 0.0,
    };
    let mut truth = first;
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
                assert_eq!(i.t_ns, truth.t_ns, "truth precedes its IMU sample");
                let p = mech.state().pos;
                let d = horizontal_distance_m(&common::truth_geodetic(&truth), &p);
                e.max_horizontal_m = e.max_horizontal_m.max(d);
                e.final_horizontal_m = d;
                e.max_vertical_m = e.max_vertical_m.max((p.height_m - truth.height_m).abs());
            }
            _ => {}
        }
    }
    e
}

#[test]
fn stationary_hour_stays_within_a_centimetre() {
    let sc = Scenario::from_toml_str(&common::with_segments(
        "[[segment]]\nkind = \"stationary\"\nduration_s = 3600.0\nroad_class = \"B\"\n",
    ))
    .expect("scenario");
    let e = run(&sc, ldvnav_sim::DEFAULT_PANELS);
    println!(
        "stationary 1 h: max horizontal {:.3e} m, final {:.3e} m, max vertical {:.3e} m",
        e.max_horizontal_m, e.final_horizontal_m, e.max_vertical_m
    );
    assert!(e.max_horizontal_m < 0.01, "{}", e.max_horizontal_m);
}

#[test]
fn smoke_drive_is_consistent() {
    let e = run(&common::load("smoke.toml"), ldvnav_sim::DEFAULT_PANELS);
    println!(
        "smoke: max horizontal {:.3e} m, final {:.3e} m, max vertical {:.3e} m",
        e.max_horizontal_m, e.final_horizontal_m, e.max_vertical_m
    );
    assert!(e.max_horizontal_m < 0.05, "{}", e.max_horizontal_m);
}

#[test]
fn replica_drive_stays_within_two_centimetres() {
    let sc = common::load("paper-2018.toml");
    let e = run(&sc, ldvnav_sim::DEFAULT_PANELS);
    println!(
        "paper-2018 (2.2 h, perfect sensors): max horizontal {:.4e} m, final {:.4e} m, max vertical {:.4e} m",
        e.max_horizontal_m, e.final_horizontal_m, e.max_vertical_m
    );
    // The same with twice the default quadrature panels: if the error barely changes, what
    // remains is the mechanization's own (two-sample, 200 Hz) algorithm error, not the
    // simulator's.
    let f = run(&sc, 2 * ldvnav_sim::DEFAULT_PANELS);
    println!(
        "paper-2018 with twice the Simpson panels per IMU interval: max horizontal {:.4e} m, final {:.4e} m",
        f.max_horizontal_m, f.final_horizontal_m
    );
    // Perfect sensors and a deterministic run: the 6.7 mm measured is the mechanization's
    // algorithm error over 2.2 h. 3× of it leaves room for another machine's floating point;
    // an inconsistency between the truth and the increments (a missing Earth-rate or
    // transport-rate term, a mounting applied to one output only) costs metres over the drive.
    assert!(e.max_horizontal_m < 0.02, "{}", e.max_horizontal_m);
    // The convergence the comment above promises: were the simulator's quadrature error the
    // residual, halving the panel width would shrink it ≈ 2⁴ = 16× (Simpson, O(h⁴)); measured
    // it moves 5 % (6.69 → 7.03 mm), so what remains is the mechanization's. Under 20 %
    // asserts it.
    let change = (f.max_horizontal_m - e.max_horizontal_m).abs();
    assert!(
        change < 0.2 * e.max_horizontal_m,
        "twice the panels moved the error by {change:.3e} m of {:.3e} m: the simulator's quadrature, \
         not the mechanization, limits it",
        e.max_horizontal_m
    );
}

#[test]
fn smoke_drive_with_a_large_mounting_is_consistent() {
    // Well beyond the 1σ mounting, so that a mounting applied to one IMU output and not another
    // would show.
    let e = run_sim(mounted(&common::load("smoke.toml"), 3.0, -2.0, 1.5));
    println!(
        "smoke, mounting (3°, −2°, 1.5°): max horizontal {:.3e} m, final {:.3e} m, max vertical {:.3e} m",
        e.max_horizontal_m, e.final_horizontal_m, e.max_vertical_m
    );
    assert!(e.max_horizontal_m < 0.05, "{}", e.max_horizontal_m);
}

#[test]
fn replica_drive_with_mounting_stays_within_two_centimetres() {
    // The docs/replica.md 1σ mounting (heading 0.5°, pitch 0.3°, roll 0.2°).
    let e = run_sim(mounted(&common::load("paper-2018.toml"), 0.5, 0.3, 0.2));
    println!(
        "paper-2018 (2.2 h, perfect sensors, mounting (0.5°, 0.3°, 0.2°)): max horizontal {:.4e} m, final {:.4e} m, max vertical {:.4e} m",
        e.max_horizontal_m, e.final_horizontal_m, e.max_vertical_m
    );
    // As without the mounting (6.7 mm measured, the same algorithm error): a mounting that
    // one IMU output missed would show as metres.
    assert!(e.max_horizontal_m < 0.02, "{}", e.max_horizontal_m);
}

/// Default quadrature against twice as many panels: the increments agree to the quadrature's
/// O(h⁴) error (the truth also moves a little because the body ODE's step changes).
#[test]
fn increments_converge_with_finer_quadrature() {
    let sc = common::load("smoke.toml");
    let coarse = Simulator::with_panels(&sc, PERFECT, ldvnav_sim::DEFAULT_PANELS).expect("sim");
    let fine = Simulator::with_panels(&sc, PERFECT, 2 * ldvnav_sim::DEFAULT_PANELS).expect("sim");
    let (mut dth, mut dv, mut pos) = (0.0_f64, 0.0_f64, 0.0_f64);
    for (a, b) in coarse.zip(fine) {
        match (a, b) {
            (SimSample::Imu(a), SimSample::Imu(b)) => {
                for k in 0..3 {
                    dth = dth.max((a.dtheta_rad[k] - b.dtheta_rad[k]).abs());
                    dv = dv.max((a.dv_m_per_s[k] - b.dv_m_per_s[k]).abs());
                }
            }
            (SimSample::Truth(a), SimSample::Truth(b)) => {
                pos = pos.max(horizontal_distance_m(
                    &common::truth_geodetic(&a),
                    &common::truth_geodetic(&b),
                ));
            }
            (a, b) => assert_eq!(a.t_ns(), b.t_ns()),
        }
    }
    println!(
        "2 vs 4 panels: max |ΔΔθ| {dth:.3e} rad, max |ΔΔv| {dv:.3e} m/s, max truth position {pos:.3e} m"
    );
    assert!(dth < 1e-8 && dv < 1e-6, "{dth} {dv}");
    // The truth moves only through the body ODE's step (2.6 µm measured over the smoke
    // drive); 1e-4 m is far below anything the navigation tests resolve, far above the
    // measured, and fails if the panels changed the trajectory itself.
    assert!(pos < 1e-4, "truth moved {pos} m with the panels");
}
