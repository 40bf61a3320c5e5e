//! 1-D (eq 6) versus 2-D (eq 4–5) LDV forward velocity against the true LDV-frame forward
//! velocity, with the replica sensors: the jolt (eq 7) dominates the 1-D error; the 2-D solve
//! removes it and leaves the beam noise.

mod common;

use ldvnav_nav::attitude::quat_from_array;
use ldvnav_nav::earth::{Geodetic, omega_en_enu, omega_ie_enu};
use ldvnav_nav::ldv::{Beam, LdvGeometry};
use ldvnav_samples::{TruthState, ldv_status};
use ldvnav_sim::{SimOptions, SimSample, Simulator};
use nalgebra::Vector3;

fn true_v_l(t: &TruthState, c_lb: &nalgebra::Matrix3<f64>, lever: &Vector3<f64>) -> Vector3<f64> {
    let q = quat_from_array(&t.q_nb);
    let c_bn = q.to_rotation_matrix().into_inner();
    let pos = Geodetic {
        lat_rad: t.lat_rad,
        lon_rad: t.lon_rad,
        height_m: t.height_m,
    };
    let v_n = Vector3::from(t.vel_enu_m_per_s);
    let w_in = omega_ie_enu(pos.lat_rad) + omega_en_enu(&pos, &v_n);
    let w_nb = Vector3::from(t.omega_ib_b_rad_per_s) - c_bn.transpose() * w_in;
    c_lb.transpose() * (c_bn.transpose() * v_n + w_nb.cross(lever))
}

#[test]
fn two_beam_solve_removes_the_jolt_error() {
    let sc = common::load("smoke.toml");
    let opts = SimOptions {
        noise_seed: 5,
        vehicle_seed: 9,
        perfect: false,
    };
    let sim = Simulator::new(&sc, opts).expect("simulator");
    let v = *sim.vehicle();
    let c_lb = v.ldv_c_lb();
    let lever = sc.ldv.lever_arm_b_m;
    let g: LdvGeometry = sc.ldv.geometry;
    // Scale errors are a calibration matter, not the jolt: remove the drawn ones here.
    let k = v.ldv_scale_error;
    let mut truth: Option<TruthState> = None;
    let (mut n, mut e1, mut e2, mut e2v, mut jolt) = (0u64, 0.0, 0.0, 0.0, 0.0);
    let mut perfect_max = 0.0_f64;
    for s in sim {
        match s {
            SimSample::Truth(t) => truth = Some(t),
            SimSample::Ldv(l) => {
                let Some(t) = truth.filter(|t| t.t_ns == l.t_ns) else {
                    continue;
                };
                if l.status & ldv_status::BOTH_VALID != ldv_status::BOTH_VALID {
                    continue;
                }
                let vl = true_v_l(&t, &c_lb, &lever);
                if vl.y < 2.0 {
                    continue;
                }
                // Forward model check: without noise the frequencies are exactly eq (2)–(3).
                let f1 = g.doppler_hz(Beam::Forward, &vl) * (1.0 + k[0]);
                perfect_max = perfect_max.max(((l.doppler_fwd_hz - f1) / f1).abs());
                let ff = l.doppler_fwd_hz / (1.0 + k[0]);
                let fb = l.doppler_bwd_hz / (1.0 + k[1]);
                let v1 = g.solve_1d(ff);
                let (v2, vu) = g.solve_2d(ff, fb);
                n += 1;
                e1 += (v1 - vl.y).powi(2);
                e2 += (v2 - vl.y).powi(2);
                e2v += (vu - vl.z).powi(2);
                jolt += (vl.z * g.inclination_rad.tan()).powi(2);
            }
            _ => {}
        }
    }
    let rms = |x: f64| (x / n as f64).sqrt();
    println!(
        "LDV over {n} epochs: 1-D forward RMS error {:.4} m/s (eq 7 prediction from the true vertical velocity {:.4}), \
         2-D forward RMS {:.5} m/s, 2-D vertical RMS {:.5} m/s; max relative deviation from the forward model {:.2e}",
        rms(e1),
        rms(jolt),
        rms(e2),
        rms(e2v),
        perfect_max
    );
    assert!(
        rms(e1) > 5.0 * rms(e2),
        "1-D {} vs 2-D {}",
        rms(e1),
        rms(e2)
    );
    // The 1-D error is the jolt: it agrees with eq (7) to within the beam noise.
    assert!((rms(e1) / rms(jolt) - 1.0).abs() < 0.1);
    // 2-D: beam noise only (≈ 0.045 % of the speed / √2 after averaging the beams).
    assert!(rms(e2) < 0.01);
    assert!(perfect_max < 0.005);
}
