//! In-motion inertial-frame alignment (eq 8–24) on noise-free simulator data.
//!
//! With perfect sensors the only errors left are the model's, so the attitude must come out
//! (nearly) exact whatever the window. Two paths are checked separately:
//! - `InertialFrameAlignment` fed directly with the truth's IMU velocity in b: the maths alone;
//! - the `Fusion` pipeline fed with the raw simulated LDV Doppler samples: the maths plus the
//!   pipeline's LDV → body-velocity conversion (lever arm, rate at the LDV epoch).
//!
//! The window's geometry is weak for short windows: a velocity error δV at t_k1 (north)
//! changes the heading by 0.20°/(mm/s) with a 60 s window, 0.05 with 120 s, 0.008 with 300 s
//! (`geometry_sensitivity_is_below_a_degree_per_mm_per_s`). A single bad epoch therefore shows
//! up as degrees: the 6.3° (60 s) / 2.8° (120 s) smoke-drive heading errors came from a false
//! lateral IMU velocity of yaw rate × 1.2 m (67 mm/s on the 250 m curve at 50 km/h) when the
//! pipeline removed the whole lever-arm term, including the lateral part the beams never see.

use std::collections::HashMap;

use ldvnav_fusion::config::{CalibrationFile, SensorFile};
use ldvnav_fusion::{Fusion, Mode, Outputs, SampleSink};
use ldvnav_nav::align::{AlignConfig, AlignModel, InertialFrameAlignment, gravity_integral_origin};
use ldvnav_nav::attitude::{attitude_error, dcm_to_euler, quat_from_array, wrap_pi};
use ldvnav_nav::earth::{self, Geodetic};
use ldvnav_nav::state::Increment;
use ldvnav_samples::{TruthState, align_phase};
use ldvnav_sim::{Scenario, SimOptions, SimSample, Simulator};
use nalgebra::{Matrix3, Vector3};

const PERFECT: SimOptions = SimOptions {
    noise_seed: 1,
    vehicle_seed: 1,
    perfect: true,
};

use ldvnav_tests::config_path;

fn scenario(name: &str) -> Scenario {
    Scenario::load(config_path("scenarios", name)).expect("scenario loads")
}

fn c_nb(t: &TruthState) -> Matrix3<f64> {
    quat_from_array(&t.q_nb).to_rotation_matrix().into_inner()
}

/// Attitude error as [heading, pitch, roll] differences [deg] and as the small-angle tilt
/// vector φ (E, N, U) [deg].
struct AttError {
    hpr_deg: [f64; 3],
    phi_deg: Vector3<f64>,
}

impl AttError {
    fn new(est: &Matrix3<f64>, truth: &Matrix3<f64>) -> Self {
        let (e, t) = (dcm_to_euler(est), dcm_to_euler(truth));
        Self {
            hpr_deg: [
                // heading is −yaw
                -wrap_pi(e.yaw_rad - t.yaw_rad).to_degrees(),
                (e.pitch_rad - t.pitch_rad).to_degrees(),
                wrap_pi(e.roll_rad - t.roll_rad).to_degrees(),
            ],
            phi_deg: attitude_error(est, truth).map(f64::to_degrees),
        }
    }

    fn max_abs_deg(&self) -> f64 {
        self.hpr_deg
            .iter()
            .fold(self.phi_deg.amax(), |m, x| m.max(x.abs()))
    }
}

/// `InertialFrameAlignment` driven straight from the simulator: the window starts at the IMU
/// epoch of the first LDV epoch above 0.05 m/s (as the pipeline does), and every LDV epoch
/// gets the truth's IMU velocity C_n^b v^n. Returns the error at the window end.
fn align_from_truth(scenario_name: &str, window_s: f64) -> AttError {
    let sc = scenario(scenario_name);
    let cfg = AlignConfig {
        window_s,
        model: AlignModel::Refined,
        ..AlignConfig::default()
    };
    let mut truth: Option<TruthState> = None;
    let mut al: Option<InertialFrameAlignment> = None;
    for s in Simulator::new(&sc, PERFECT).expect("simulator") {
        match s {
            SimSample::Truth(t) => truth = Some(t),
            SimSample::Imu(i) => {
                if let Some(a) = al.as_mut() {
                    a.feed_imu(&Increment {
                        t_ns: i.t_ns,
                        dt_s: i.interval_ns as f64 * 1e-9,
                        dtheta: i.dtheta_rad.into(),
                        dv: i.dv_m_per_s.into(),
                    })
                    .expect("valid increment");
                }
            }
            SimSample::Ldv(l) => {
                // The simulator emits the truth and the IMU sample before the LDV sample of
                // the same epoch, so `truth` is at the LDV time and t0 is an IMU epoch.
                let t = truth.expect("truth first");
                assert_eq!(t.t_ns, l.t_ns);
                let v_n = Vector3::from(t.vel_enu_m_per_s);
                if al.is_none() && v_n.norm() > 0.05 {
                    let origin = Geodetic {
                        lat_rad: t.lat_rad,
                        lon_rad: t.lon_rad,
                        height_m: t.height_m,
                    };
                    al = Some(InertialFrameAlignment::new(cfg, origin, t.t_ns).expect("config"));
                }
                if let Some(a) = al.as_mut() {
                    a.feed_velocity(l.t_ns, c_nb(&t).transpose() * v_n)
                        .expect("valid velocity");
                }
            }
            SimSample::Gps(_) => {}
        }
        if let Some(a) = al.as_ref().filter(|a| a.is_complete()) {
            let r = a.solve().expect("alignment solves");
            let t = truth.expect("truth");
            assert_eq!(
                t.t_ns, r.t_end_ns,
                "the window ends at the latest IMU epoch"
            );
            return AttError::new(&r.c_nb, &c_nb(&t));
        }
    }
    panic!("{scenario_name}: alignment never completed");
}

/// The pipeline on raw simulated samples (2-D LDV mode), stopped at its alignment result.
/// Returns the error of the reported attitude at the window end.
fn align_through_pipeline(scenario_name: &str, sensors: &str, window_s: Option<f64>) -> AttError {
    let sc = scenario(scenario_name);
    let mut sf = SensorFile::load(&config_path("sensors", sensors)).expect("sensor file");
    if let Some(w) = window_s {
        sf.align.window_s = w;
    }
    let cfg = sf.to_config(Mode::Ldv2d, sc.start.pos, &CalibrationFile::default());
    let mut fusion = Fusion::new(cfg).expect("pipeline");
    let mut out = Outputs::default();
    // Truth by time: the alignment reports at an IMU epoch already passed.
    let mut truth: HashMap<u64, TruthState> = HashMap::new();
    for s in Simulator::new(&sc, PERFECT).expect("simulator") {
        match s {
            SimSample::Truth(t) => {
                truth.insert(t.t_ns, t);
            }
            SimSample::Imu(i) => fusion.push_imu(&i, &mut out).expect("IMU accepted"),
            SimSample::Ldv(l) => fusion.push_ldv(&l, &mut out).expect("LDV accepted"),
            SimSample::Gps(_) => {}
        }
        if let Some(a) = out.align.iter().find(|a| a.phase == align_phase::COMPLETE) {
            let est = quat_from_array(&a.q_nb).to_rotation_matrix().into_inner();
            return AttError::new(&est, &c_nb(&truth[&a.t_ns]));
        }
        out.clear();
    }
    panic!("{scenario_name}: the pipeline never aligned");
}

fn report(what: &str, e: &AttError) {
    println!(
        "{what}: heading/pitch/roll error {:+.5}/{:+.5}/{:+.5} deg, φ (E, N, U) [{:+.5}, {:+.5}, \
         {:+.5}] deg",
        e.hpr_deg[0], e.hpr_deg[1], e.hpr_deg[2], e.phi_deg.x, e.phi_deg.y, e.phi_deg.z
    );
}

/// The maths alone: with the true IMU velocity the refined model recovers the attitude to
/// 3e-4° (60 s) … 3e-5° (180 s) on the smoke drive, whatever lies at t_k1 and t_k2 (a curve,
/// a stop, cruise).
#[test]
fn alignment_from_truth_velocity_is_exact_for_every_window() {
    for w in [60.0, 120.0, 180.0] {
        let e = align_from_truth("smoke.toml", w);
        report(&format!("smoke, truth v_b, {w} s window"), &e);
        assert!(e.max_abs_deg() < 0.002, "{w} s: {:?}", e.hpr_deg);
    }
}

/// Regression: the pipeline's alignment on the perfect smoke drive no longer depends wildly on
/// the window (it was 6.3° / 2.8° / 0.0004° of heading for 60 / 120 / 180 s). What is left,
/// ≤ 0.035°, is the IMU's own lateral velocity that no 2-D LDV sees (body roll tilting the heave
/// velocity sideways, ≈ 1 mm/s on the curve at t_k2) times the 60 s window's geometry.
#[test]
fn smoke_pipeline_alignment_does_not_depend_on_the_window() {
    for w in [60.0, 120.0, 180.0] {
        let e = align_through_pipeline("smoke.toml", "smoke.toml", Some(w));
        report(&format!("smoke, pipeline, {w} s window"), &e);
        assert!(e.max_abs_deg() < 0.1, "{w} s: {:?}", e.hpr_deg);
    }
}

/// Issue acceptance: "Alignment on noise-free data recovers the true attitude to < 0.01° in
/// all axes" — the replica scenario, its sensor sheet (300 s window, refined model), the
/// pipeline end to end.
#[test]
fn paper_2018_alignment_recovers_the_true_attitude_to_a_hundredth_of_a_degree() {
    let e = align_through_pipeline("paper-2018.toml", "paper-2018.toml", None);
    report("paper-2018, pipeline, 300 s window", &e);
    for (axis, x) in ["heading", "pitch", "roll"].iter().zip(e.hpr_deg) {
        assert!(x.abs() < 0.01, "{axis} error {x} deg");
    }
    assert!(e.phi_deg.amax() < 0.01, "{:?}", e.phi_deg);
}

/// The window's geometry: how much a 1 mm/s error in V(t_k1) along north turns the heading
/// (eq 24 solved exactly, then orthonormalised as `align` does). About 0.2°/(mm/s) for 60 s,
/// falling as 1/T²; an error in V(t_k2) costs half as much. So the geometry is weak but does
/// not by itself explain degrees: that takes tens of mm/s at one epoch.
#[test]
fn geometry_sensitivity_is_below_a_degree_per_mm_per_s() {
    let o = Geodetic::from_deg(28.2, 112.9, 50.0);
    let g = earth::normal_gravity(o.lat_rad, o.height_m);
    let c_ne = earth::c_en(&o); // C_e^n at t0 = C_i^n
    let rows = |a: &Vector3<f64>, b: &Vector3<f64>| {
        Matrix3::from_rows(&[a.transpose(), b.transpose(), a.cross(b).transpose()])
    };
    let mut prev: Option<(f64, f64)> = None;
    for w in [60.0, 120.0, 180.0, 300.0] {
        let u1 = gravity_integral_origin(o.lat_rad, o.lon_rad, g, 0.0, 0.5 * w);
        let u2 = gravity_integral_origin(o.lat_rad, o.lon_rad, g, 0.0, w);
        let mu_inv = rows(&u1, &u2).try_inverse().expect("invertible");
        // True C_ib0^i = I, so V = U; perturb V1 by 1 mm/s north.
        let v1 = u1 + c_ne.transpose() * Vector3::new(0.0, 1e-3, 0.0);
        let svd = (mu_inv * rows(&v1, &u2)).svd(true, true);
        let c = svd.u.expect("u") * svd.v_t.expect("v");
        // C_est V = U: the estimate of C_ib0^i is cᵀ.
        let phi_n = c_ne * attitude_error(&c.transpose(), &Matrix3::identity());
        let s = phi_n.z.abs().to_degrees();
        println!("{w} s window: heading {s:.4} deg per mm/s of north error in V(t_k1)");
        assert!(s < 1.0);
        if let Some((pw, ps)) = prev {
            let ratio = ps / s / (w / pw).powi(2);
            assert!((ratio - 1.0).abs() < 0.05, "1/T² scaling: {ratio}");
        }
        prev = Some((w, s));
    }
}

/// A stop inside the alignment window, reached while the forward beam is out (noise-free
/// smoke drive, 150 s window covering its stop at ≈ 130–157 s, forward beam flagged invalid
/// from 115 s to 165 s): the window's dead-reckoned track must not travel through the stop.
/// Before the stop was fed to the window as zero velocity, and recognised through the lone
/// backward beam, the track bridged the whole gap with the velocities at its ends; on the
/// replica's dropout drive that was 360 m at the hand-over.
#[test]
fn a_stop_during_a_forward_beam_dropout_does_not_move_the_window_track() {
    let sc = scenario("smoke.toml");
    let mut sf = SensorFile::load(&config_path("sensors", "smoke.toml")).expect("sensor file");
    sf.align.window_s = 150.0;
    let cfg = sf.to_config(Mode::Ldv2d, sc.start.pos, &CalibrationFile::default());
    let mut fusion = Fusion::new(cfg).expect("pipeline");
    let mut out = Outputs::default();
    let mut truth: HashMap<u64, TruthState> = HashMap::new();
    let dropout = 115_000_000_000..165_000_000_000u64;
    let mut worst = 0.0f64;
    let mut complete = false;
    for s in Simulator::new(&sc, PERFECT).expect("simulator") {
        match s {
            SimSample::Truth(t) => {
                truth.insert(t.t_ns, t);
            }
            SimSample::Imu(i) => fusion.push_imu(&i, &mut out).expect("IMU accepted"),
            SimSample::Ldv(mut l) => {
                if dropout.contains(&l.t_ns) {
                    l.status &= !ldvnav_samples::ldv_status::FWD_VALID;
                }
                fusion.push_ldv(&l, &mut out).expect("LDV accepted");
            }
            SimSample::Gps(_) => {}
        }
        for a in &out.align {
            if a.phase == align_phase::FAILED {
                println!("FAILED at {}", a.t_ns);
            }
            if a.phase == align_phase::TRACK || a.phase == align_phase::COMPLETE {
                let t = &truth[&a.t_ns];
                let e = earth::geodetic_to_enu(
                    &Geodetic {
                        lat_rad: a.lat_rad,
                        lon_rad: a.lon_rad,
                        height_m: a.height_m,
                    },
                    &Geodetic {
                        lat_rad: t.lat_rad,
                        lon_rad: t.lon_rad,
                        height_m: t.height_m,
                    },
                );
                worst = worst.max(e.x.hypot(e.y));
                complete |= a.phase == align_phase::COMPLETE;
            }
        }
        out.clear();
        if complete {
            break;
        }
    }
    println!("window track through a stop in a forward-beam dropout: max error {worst:.2} m");
    assert!(complete, "the window never completed");
    assert!(worst < 2.0, "track {worst:.1} m off");
}
