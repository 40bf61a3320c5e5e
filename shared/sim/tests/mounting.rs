//! The mounting geometry: the car drives along its own (= the LDV's) forward axis and the IMU
//! is turned against it by the mounting angles. So the LDV sees no lateral velocity beyond the
//! lever-arm terms, the IMU sees −v sin ψ_m, and the IMU heading exceeds the direction of travel
//! by ψ_m: the offset that the paper's eq (29) calibration exists to find.

mod common;

use ldvnav_nav::attitude::{dcm_to_euler, quat_from_array, wrap_pi};
use ldvnav_nav::earth::{Geodetic, omega_en_enu, omega_ie_enu};
use ldvnav_samples::TruthState;
use ldvnav_sim::{Scenario, SimOptions, SimSample, Simulator, VehicleParams};
use nalgebra::{Matrix3, Vector3};

const YAW_DEG: f64 = 0.5;
const PITCH_DEG: f64 = 0.3;

/// Per truth epoch: IMU-frame velocity of the IMU point v^b = C_n^b v^n, the LDV-frame velocity
/// v^l = C_b^l (v^b + ω_nb^b × l^b) and its lever-arm part C_b^l (ω_nb^b × l^b), the horizontal
/// speed, and IMU heading minus track heading [rad] (both clockwise from north).
struct Epoch {
    v_b: Vector3<f64>,
    v_l: Vector3<f64>,
    lever_l: Vector3<f64>,
    speed_m_per_s: f64,
    heading_offset_rad: f64,
    /// Roll of the vehicle frame, C_v^n = C_b^n C_l^b [rad].
    vehicle_roll_rad: f64,
}

fn epoch(t: &TruthState, c_lb: &Matrix3<f64>, lever: &Vector3<f64>) -> Epoch {
    let c_bn = quat_from_array(&t.q_nb).to_rotation_matrix().into_inner();
    let pos = Geodetic {
        lat_rad: t.lat_rad,
        lon_rad: t.lon_rad,
        height_m: t.height_m,
    };
    let v_n = Vector3::from(t.vel_enu_m_per_s);
    let w_in = omega_ie_enu(pos.lat_rad) + omega_en_enu(&pos, &v_n);
    let w_nb = Vector3::from(t.omega_ib_b_rad_per_s) - c_bn.transpose() * w_in;
    let v_b = c_bn.transpose() * v_n;
    let lever_l = c_lb.transpose() * w_nb.cross(lever);
    let imu_heading = -dcm_to_euler(&c_bn).yaw_rad;
    let track_heading = v_n.x.atan2(v_n.y);
    Epoch {
        v_b,
        v_l: c_lb.transpose() * v_b + lever_l,
        lever_l,
        speed_m_per_s: v_n.xy().norm(),
        heading_offset_rad: wrap_pi(imu_heading - track_heading),
        vehicle_roll_rad: dcm_to_euler(&(c_bn * c_lb)).roll_rad,
    }
}

fn mounted_sim(sc: &Scenario) -> (Simulator, Matrix3<f64>) {
    let v = VehicleParams {
        ldv_mount_yaw_rad: YAW_DEG.to_radians(),
        ldv_mount_pitch_rad: PITCH_DEG.to_radians(),
        ..VehicleParams::default()
    };
    let opts = SimOptions {
        noise_seed: 4,
        vehicle_seed: 0,
        perfect: true,
    };
    let sim = Simulator::with_vehicle(sc, opts, v).expect("simulator");
    assert_eq!(*sim.vehicle(), v);
    (sim, v.ldv_c_lb())
}

#[derive(Default)]
struct Worst {
    n: u64,
    lat_l: f64,
    lat_l_minus_lever: f64,
    no_slip: f64,
    rel_lat_b: f64,
    heading: f64,
}

/// Worst case over the epochs at ≥ 2 m/s (the relative figures need a speed).
fn worst(sc: &Scenario) -> Worst {
    let (sim, c_lb) = mounted_sim(sc);
    let lever = sc.ldv.lever_arm_b_m;
    let psi = YAW_DEG.to_radians();
    let mut w = Worst::default();
    for s in sim {
        let SimSample::Truth(t) = s else { continue };
        let e = epoch(&t, &c_lb, &lever);
        if e.speed_m_per_s < 2.0 {
            continue;
        }
        w.n += 1;
        w.lat_l = w.lat_l.max(e.v_l.x.abs());
        let (lat, up) = (e.v_l.x - e.lever_l.x, e.v_l.z - e.lever_l.z);
        w.lat_l_minus_lever = w.lat_l_minus_lever.max(lat.abs());
        // No slip: the velocity lies in the vehicle's forward–up plane before the body rolls
        // about its forward axis, so in the rolled frame lateral = −tan γ · vertical.
        w.no_slip = w.no_slip.max((lat + e.vehicle_roll_rad.tan() * up).abs());
        let expect = -e.speed_m_per_s * psi.sin();
        w.rel_lat_b = w.rel_lat_b.max((e.v_b.x / expect - 1.0).abs());
        w.heading = w.heading.max((e.heading_offset_rad / psi - 1.0).abs());
    }
    w
}

#[test]
fn straight_calibration_road_ldv_lateral_is_zero_imu_lateral_is_minus_v_sin_psi() {
    let w = worst(&common::load("paper-2018-calibration.toml"));
    println!(
        "calibration run, mounting yaw {YAW_DEG}° pitch {PITCH_DEG}°, {} epochs ≥ 2 m/s: max |v^l lateral| {:.3e} m/s, \
         max relative deviation of v^b lateral from −v sin ψ_m {:.3e}, of (IMU − track heading) from ψ_m {:.3e}",
        w.n, w.lat_l, w.rel_lat_b, w.heading
    );
    assert!(w.n > 10_000);
    assert!(w.lat_l < 1e-3, "{}", w.lat_l);
    assert!(w.rel_lat_b < 0.01, "{}", w.rel_lat_b);
    assert!(w.heading < 0.01, "{}", w.heading);
}

#[test]
fn winding_drive_ldv_lateral_is_only_lever_arm_and_roll() {
    // In turns the lever arm (1.2 m behind the IMU) sweeps sideways at 1.2 m · ψ̇, and the body
    // roll γ (leaning out of the turn) tilts the vertical velocity (heave, pitch against the
    // road) into the lateral axis by −tan γ; nothing else may remain.
    let w = worst(&common::load("smoke.toml"));
    println!(
        "smoke drive, mounting yaw {YAW_DEG}° pitch {PITCH_DEG}°, {} epochs ≥ 2 m/s: max |v^l lateral| {:.3e} m/s, \
         {:.3e} without the lever-arm term, {:.3e} without lever arm and roll tilt; \
         max relative deviation of v^b lateral from −v sin ψ_m {:.3e}",
        w.n, w.lat_l, w.lat_l_minus_lever, w.no_slip, w.rel_lat_b
    );
    assert!(w.n > 1000);
    assert!(w.no_slip < 1e-9, "{}", w.no_slip);
    // Roll and pitch against the road are small: the IMU still sees −v sin ψ_m to a few per
    // cent (4.6 % worst, at low speed in a turn).
    assert!(w.rel_lat_b < 0.1, "{}", w.rel_lat_b);
}
