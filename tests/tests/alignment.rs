//! Exploratory harness (to be trimmed).

use std::path::PathBuf;

use ldvnav_nav::align::{AlignConfig, AlignModel, InertialFrameAlignment};
use ldvnav_nav::attitude::{attitude_error, quat_from_array};
use ldvnav_nav::earth::Geodetic;
use ldvnav_nav::state::Increment;
use ldvnav_samples::TruthState;
use ldvnav_sim::{Scenario, SimOptions, SimSample, Simulator};
use nalgebra::{Matrix3, Vector3};

fn scenario(name: &str) -> Scenario {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../config/scenarios")
        .join(name);
    Scenario::load(p).expect("scenario")
}

fn c_nb(t: &TruthState) -> Matrix3<f64> {
    quat_from_array(&t.q_nb).to_rotation_matrix().into_inner()
}

fn deg(v: Vector3<f64>) -> [f64; 3] {
    [v.x.to_degrees(), v.y.to_degrees(), v.z.to_degrees()]
}

fn run_truth(name: &str, window_s: f64, model: AlignModel, dv_err: f64) {
    let sc = scenario(name);
    let sim = Simulator::new(
        &sc,
        SimOptions {
            noise_seed: 1,
            vehicle_seed: 1,
            perfect: true,
        },
    )
    .unwrap();
    let cfg = AlignConfig {
        window_s,
        k1_fraction: 0.5,
        k2_fraction: 1.0,
        model,
        ..AlignConfig::default()
    };
    let mut truth: Option<TruthState> = None;
    let mut t0_truth: Option<TruthState> = None;
    let mut last_imu: Option<u64> = None;
    let mut al: Option<InertialFrameAlignment> = None;
    for s in sim {
        match s {
            SimSample::Truth(t) => truth = Some(t),
            SimSample::Imu(i) => {
                last_imu = Some(i.t_ns);
                if let Some(a) = al.as_mut() {
                    a.feed_imu(&Increment {
                        t_ns: i.t_ns,
                        dt_s: i.interval_ns as f64 * 1e-9,
                        dtheta: i.dtheta_rad.into(),
                        dv: i.dv_m_per_s.into(),
                    })
                    .unwrap();
                }
            }
            SimSample::Ldv(l) => {
                let t = truth.unwrap();
                assert_eq!(t.t_ns, l.t_ns);
                let v_n: Vector3<f64> = t.vel_enu_m_per_s.into();
                let v_b = c_nb(&t).transpose() * v_n;
                if al.is_none() && v_n.norm() > 0.05 {
                    let t0 = last_imu.unwrap();
                    assert_eq!(t0, t.t_ns);
                    t0_truth = Some(t);
                    al = Some(
                        InertialFrameAlignment::new(
                            cfg,
                            Geodetic {
                                lat_rad: t.lat_rad,
                                lon_rad: t.lon_rad,
                                height_m: t.height_m,
                            },
                            t0,
                        )
                        .unwrap(),
                    );
                }
                if let Some(a) = al.as_mut() {
                    a.feed_velocity(l.t_ns, v_b + Vector3::new(0.0, dv_err, 0.0))
                        .unwrap();
                }
            }
            _ => {}
        }
        if al.as_ref().is_some_and(|a| a.is_complete()) {
            break;
        }
    }
    let a = al.unwrap();
    let r = a.solve().unwrap();
    let t = truth.unwrap();
    assert_eq!(t.t_ns, r.t_end_ns);
    let e_end = attitude_error(&r.c_nb, &c_nb(&t));
    let e0 = attitude_error(&r.epochs[0].c_nb, &c_nb(&t0_truth.unwrap()));
    println!(
        "{name} w={window_s} {model:?} dv={dv_err}: t0={:.3} k1={:.3} k2={:.3} angle={:.3e} defect={:.2e} end err {:?} t0 err {:?}",
        r.t0_ns as f64 * 1e-9,
        r.t_k1_ns as f64 * 1e-9,
        r.t_k2_ns as f64 * 1e-9,
        r.u_angle_rad,
        r.orthonormality_defect,
        deg(e_end),
        deg(e0)
    );
}

#[test]
fn explore() {
    for w in [60.0, 120.0, 180.0] {
        for m in [AlignModel::Paper, AlignModel::Refined] {
            run_truth("smoke.toml", w, m, 0.0);
        }
        run_truth("smoke.toml", w, AlignModel::Refined, 0.001);
    }
}

fn run_pipeline(scen: &str, sensors: &str, window_s: f64) {
    use ldvnav_fusion::config::{CalibrationFile, SensorFile};
    use ldvnav_fusion::{Fusion, Mode, Outputs};
    let sc = scenario(scen);
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../config/sensors")
        .join(sensors);
    let mut sf = SensorFile::load(&p).unwrap();
    sf.align.window_s = window_s;
    let cfg = sf.to_config(Mode::Ldv2d, sc.start.pos, &CalibrationFile::default());
    let mut fu = Fusion::new(cfg).unwrap();
    let mut out = Outputs::default();
    let sim = Simulator::new(
        &sc,
        SimOptions {
            noise_seed: 1,
            vehicle_seed: 1,
            perfect: true,
        },
    )
    .unwrap();
    let mut truths = std::collections::HashMap::new();
    let mut last_rate = Vector3::zeros();
    let mut maxerr: f64 = 0.0;
    let mut worst = 0u64;
    for s in sim {
        match s {
            SimSample::Truth(t) => {
                truths.insert(t.t_ns, t);
            }
            SimSample::Imu(i) => {
                last_rate = Vector3::from(i.dtheta_rad) / (i.interval_ns as f64 * 1e-9);
                let _ = fu.push_imu(&i, &mut out);
            }
            SimSample::Ldv(l) => {
                if l.status == 3 {
                    let v_l = cfg.ldv.geometry.velocity_2d(l.doppler_fwd_hz, l.doppler_bwd_hz);
                    let v_b = ldvnav_nav::kf::ldv_body_velocity(
                        &v_l,
                        &Matrix3::identity(),
                        &last_rate,
                        &cfg.ldv.lever_arm_b,
                    );
                    let t = truths[&l.t_ns];
                    let vt = c_nb(&t).transpose() * Vector3::from(t.vel_enu_m_per_s);
                    let e = (v_b - vt).norm();
                    if e > maxerr {
                        maxerr = e;
                        worst = l.t_ns;
                    }
                }
                let _ = fu.push_ldv(&l, &mut out);
            }
            _ => {}
        }
        if let Some(a) = out.align.first() {
            let t = truths[&a.t_ns];
            let e = attitude_error(
                &quat_from_array(&a.q_nb).to_rotation_matrix().into_inner(),
                &c_nb(&t),
            );
            let n0 = out.nav.first().unwrap();
            let e0 = attitude_error(
                &quat_from_array(&n0.q_nb).to_rotation_matrix().into_inner(),
                &c_nb(&truths[&n0.t_ns]),
            );
            println!(
                "pipeline {scen} w={window_s}: t0={:.3} end={:.3} err end {:?} err t0 {:?}; mimic v_b max err {maxerr:.3e} at {:.3}",
                a.window_start_ns as f64 * 1e-9,
                a.t_ns as f64 * 1e-9,
                deg(e),
                deg(e0),
                worst as f64 * 1e-9
            );
            return;
        }
        out.clear();
    }
}

#[test]
fn explore_pipeline() {
    for w in [60.0, 120.0, 180.0] {
        run_pipeline("smoke.toml", "smoke.toml", w);
    }
}

#[test]
fn explore_timeline() {
    let sc = scenario("smoke.toml");
    let sim = Simulator::new(&sc, SimOptions { noise_seed: 1, vehicle_seed: 1, perfect: true }).unwrap();
    let mut last_ldv = 0u64;
    for s in sim {
        match s {
            SimSample::Truth(t) if t.t_ns % 1_000_000_000 == 830_000_000 || (t.t_ns > 150_000_000_000 && t.t_ns < 153_000_000_000 && t.t_ns % 100_000_000 == 0) => {
                let w = Vector3::from(t.omega_ib_b_rad_per_s);
                println!("t={:.2} v={:.3} seg={} w={:.4?}", t.t_ns as f64 * 1e-9, Vector3::from(t.vel_enu_m_per_s).norm(), t.segment, deg(w));
            }
            SimSample::Ldv(l) => {
                if l.status != 3 && l.t_ns > 31_000_000_000 && l.t_ns - last_ldv > 20_000_000 {
                    println!("ldv invalid at {:.2} status {}", l.t_ns as f64 * 1e-9, l.status);
                }
                if l.status != 3 { last_ldv = l.t_ns; }
            }
            _ => {}
        }
        if s.t_ns() > 220_000_000_000 { break; }
    }
}

#[test]
fn explore_vb() {
    let sc = scenario("smoke.toml");
    let geo = ldvnav_nav::ldv::LdvGeometry::new(532e-9, 30f64.to_radians()).unwrap();
    let lever = Vector3::new(0.0, -1.2, -0.4);
    let sim = Simulator::new(&sc, SimOptions { noise_seed: 1, vehicle_seed: 1, perfect: true }).unwrap();
    let mut truth: Option<TruthState> = None;
    let (mut w1, mut w0) = (Vector3::zeros(), Vector3::zeros());
    let mut mx = [Vector3::<f64>::zeros(); 4];
    for s in sim {
        match s {
            SimSample::Truth(t) => truth = Some(t),
            SimSample::Imu(i) => {
                w0 = w1;
                w1 = Vector3::from(i.dtheta_rad) / (i.interval_ns as f64 * 1e-9);
            }
            SimSample::Ldv(l) if l.status == 3 => {
                let t = truth.unwrap();
                let vt = c_nb(&t).transpose() * Vector3::from(t.vel_enu_m_per_s);
                let v_l = geo.velocity_2d(l.doppler_fwd_hz, l.doppler_bwd_hz);
                let wt = Vector3::from(t.omega_ib_b_rad_per_s);
                let mask = |v: Vector3<f64>| Vector3::new(0.0, v.y, v.z);
                let cands = [
                    v_l - w1.cross(&lever),
                    v_l - mask(w1.cross(&lever)),
                    v_l - mask((1.5 * w1 - 0.5 * w0).cross(&lever)),
                    v_l - mask(wt.cross(&lever)),
                ];
                for (m, c) in mx.iter_mut().zip(cands) {
                    let e = c - vt;
                    for k in 0..3 {
                        m[k] = m[k].max(e[k].abs());
                    }
                }
            }
            _ => {}
        }
        if s.t_ns() > 1_100_000_000_000 { break; }
    }
    for (n, m) in ["full lever, last ω", "masked, last ω", "masked, extrapolated ω", "masked, true ω"].iter().zip(mx) {
        println!("{n}: max |v_b err| per axis [mm/s] {:.4?}", m * 1e3);
    }
}
