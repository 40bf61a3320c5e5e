//! Physics tests of the strapdown mechanization (run in release: several million updates).
//!
//! Every scenario generates exact increments from a closed-form truth, so the errors measured
//! are the algorithm's own.

use ldvnav_nav::attitude::{Euler, euler_to_quat, quat_to_rotvec, rotvec_to_quat};
use ldvnav_nav::earth::{
    Geodetic, geodetic_to_enu, gravity_enu, horizontal_distance_m, normal_gravity, omega_en_enu,
    omega_ie_enu, radii,
};
use ldvnav_nav::mech::{
    ConingMode, Mechanization, VerticalChannel, body_rotation_vector, body_velocity_increment,
};
use ldvnav_nav::state::{Increment, InputError, MAX_IMU_INTERVAL_S, NavState};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

const DT_NS_200HZ: u64 = 5_000_000;

fn site() -> Geodetic {
    Geodetic::from_deg(28.2, 112.9, 50.0)
}

fn state_at(pos: Geodetic, vel: Vector3<f64>, q: UnitQuaternion<f64>) -> NavState {
    NavState {
        t_ns: 0,
        pos,
        vel_enu: vel,
        q_nb: q,
    }
}

/// Exact increments for a body held fixed relative to the n frame while the n frame moves at
/// constant velocity `vel` (constant latitude and height): ω_ib^b = C_n^b ω_in^n and
/// f^b = C_n^b [(2ω_ie + ω_en) × v − g], both constant in b, so the increments are these
/// vectors times dt.
fn fixed_body_increments(
    pos: &Geodetic,
    vel: &Vector3<f64>,
    q: &UnitQuaternion<f64>,
    dt: f64,
) -> (Vector3<f64>, Vector3<f64>) {
    let w_ie = omega_ie_enu(pos.lat_rad);
    let w_en = omega_en_enu(pos, vel);
    let f_n = (2.0 * w_ie + w_en).cross(vel) - gravity_enu(pos.lat_rad, pos.height_m);
    let c_nb = q.inverse();
    (c_nb * (w_ie + w_en) * dt, c_nb * f_n * dt)
}

#[test]
fn stationary_perfect_imu_drifts_less_than_a_centimetre_in_an_hour() {
    let pos = site();
    let q = euler_to_quat(&Euler::from_heading(
        3f64.to_radians(),
        -5f64.to_radians(),
        137f64.to_radians(),
    ));
    let dt = 0.005;
    let (dtheta, dv) = fixed_body_increments(&pos, &Vector3::zeros(), &q, dt);
    let mut m = Mechanization::new(state_at(pos, Vector3::zeros(), q));
    let steps = 3600 * 200;
    for k in 1..=steps {
        let inc = Increment {
            t_ns: k * DT_NS_200HZ,
            dt_s: dt,
            dtheta,
            dv,
        };
        m.update(&inc).expect("valid increment");
    }
    let s = m.state();
    let drift = horizontal_distance_m(&pos, &s.pos);
    let dh = s.pos.height_m - pos.height_m;
    let att = quat_to_rotvec(&(s.q_nb * q.inverse())).norm();
    println!(
        "stationary 1 h @200 Hz: horizontal drift {drift:.3e} m, height {dh:.3e} m, \
         velocity {:.3e} m/s, attitude {att:.3e} rad",
        s.vel_enu.norm()
    );
    assert!(drift < 0.01, "horizontal drift {drift} m");
    assert!(dh.abs() < 0.01, "height drift {dh} m");
    assert!(att < 1e-9, "attitude drift {att} rad");
    assert_eq!(s.t_ns, steps * DT_NS_200HZ);
    // The accessors report the last interval: specific force = −g^n, rate = Δθ/dt.
    let g = normal_gravity(pos.lat_rad, pos.height_m);
    assert!((m.specific_force_n() - Vector3::new(0.0, 0.0, g)).norm() < 1e-9);
    assert!((m.angular_rate_b() - dtheta / dt).norm() < 1e-18);
}

/// 20 m/s east at constant latitude and height, body fixed in n (crabbed 30° off the track),
/// at `rate_hz` for `duration_s`: exercises ω_en, Coriolis, the longitude update and the
/// nav-frame rotation ζ. Returns (position error [m], velocity error [m/s]).
fn run_along_parallel(rate_hz: u64, duration_s: u64) -> (Vector3<f64>, f64) {
    let pos = site();
    let vel = Vector3::new(20.0, 0.0, 0.0);
    let q = euler_to_quat(&Euler::from_heading(0.02, 0.01, 60f64.to_radians()));
    let dt_ns = 1_000_000_000 / rate_hz;
    let dt = dt_ns as f64 * 1e-9;
    let (dtheta, dv) = fixed_body_increments(&pos, &vel, &q, dt);
    let mut m = Mechanization::new(state_at(pos, vel, q));
    let steps = duration_s * rate_hz;
    for k in 1..=steps {
        let inc = Increment {
            t_ns: k * dt_ns,
            dt_s: dt,
            dtheta,
            dv,
        };
        m.update(&inc).expect("valid increment");
    }
    let t = steps as f64 * dt;
    let (_, rn) = radii(pos.lat_rad);
    let truth = Geodetic {
        lat_rad: pos.lat_rad,
        lon_rad: pos.lon_rad + vel.x * t / ((rn + pos.height_m) * pos.lat_rad.cos()),
        height_m: pos.height_m,
    };
    let s = m.state();
    (geodetic_to_enu(&s.pos, &truth), (s.vel_enu - vel).norm())
}

#[test]
fn constant_velocity_along_a_parallel_matches_closed_form() {
    for (rate, dur) in [(200, 3600), (100, 600), (1000, 600)] {
        let (err, dvel) = run_along_parallel(rate, dur);
        println!(
            "east 20 m/s, {rate} Hz, {dur} s: position error {:.3e} m (E {:.2e} N {:.2e} \
             U {:.2e}), velocity {dvel:.3e} m/s",
            err.norm(),
            err.x,
            err.y,
            err.z
        );
        assert!(
            err.norm() < 0.01,
            "{rate} Hz: position error {} m",
            err.norm()
        );
        assert!(dvel < 1e-5, "{rate} Hz: velocity error {dvel} m/s");
    }
}

/// Zero crossings (linear interpolation) of a sampled signal, skipping t < `after`.
fn zero_crossings(t: &[f64], y: &[f64], after: f64) -> Vec<f64> {
    let mut out = Vec::new();
    for i in 1..y.len() {
        if t[i - 1] >= after && (y[i - 1] > 0.0) != (y[i] > 0.0) {
            let f = y[i - 1] / (y[i - 1] - y[i]);
            out.push(t[i - 1] + f * (t[i] - t[i - 1]));
        }
    }
    out
}

#[test]
fn accelerometer_bias_gives_schuler_oscillation() {
    // Level, heading north, bias b on the forward (north) accelerometer. The north error obeys
    // δN̈ = b − (g/R)·δN: δN = (bR/g)(1 − cos ω_s t), ω_s = √(g/R), R = R_M + h for the north
    // channel. Earth rate precesses the oscillation (Foucault, ω_ie sin L), so the amplitude is
    // taken from the horizontal error magnitude in the first period, where the precession has
    // turned it by only ~5° (magnitude factor cos 2.5° = 0.999).
    let pos = site();
    let q = euler_to_quat(&Euler::from_heading(0.0, 0.0, 0.0));
    let dt = 0.005;
    let bias = 1e-4;
    let (dtheta, dv0) = fixed_body_increments(&pos, &Vector3::zeros(), &q, dt);
    let dv = dv0 + Vector3::new(0.0, bias, 0.0) * dt;
    let mut m = Mechanization::new(state_at(pos, Vector3::zeros(), q));
    // Pure inertial for 3 h: the free vertical channel would diverge (e-folding ~570 s), so
    // hold it to the known height.
    m.set_vertical_channel(VerticalChannel::Damped {
        height_ref_m: pos.height_m,
        time_constant_s: 30.0,
    })
    .expect("valid vertical channel");

    let steps: u64 = 3 * 3600 * 200;
    let mut ts = Vec::with_capacity(steps as usize / 20);
    let mut vn = Vec::with_capacity(steps as usize / 20);
    let mut max_err = 0.0f64;
    let mut max_dh = 0.0f64;
    for k in 1..=steps {
        let inc = Increment {
            t_ns: k * DT_NS_200HZ,
            dt_s: dt,
            dtheta,
            dv,
        };
        m.update(&inc).expect("valid increment");
        if k % 20 == 0 {
            let t = k as f64 * dt;
            let s = m.state();
            ts.push(t);
            vn.push(s.vel_enu.y);
            if t < 5000.0 {
                max_err = max_err.max(horizontal_distance_m(&pos, &s.pos));
            }
            max_dh = max_dh.max((s.pos.height_m - pos.height_m).abs());
        }
    }

    let (rm, _) = radii(pos.lat_rad);
    let g = normal_gravity(pos.lat_rad, pos.height_m);
    let r = rm + pos.height_m;
    let period_model_s = 2.0 * core::f64::consts::PI * (r / g).sqrt();
    // The north velocity error ∝ sin ω_s t crosses zero every half period.
    let zc = zero_crossings(&ts, &vn, 100.0);
    assert!(zc.len() >= 3, "only {} zero crossings", zc.len());
    let period_s = 2.0 * (zc[zc.len() - 1] - zc[0]) / (zc.len() - 1) as f64;
    let period_min = period_s / 60.0;
    let amp_expected = bias / g * r;
    let amp = 0.5 * max_err;
    println!(
        "Schuler: period {period_min:.3} min (model {:.3} min, nominal 84.4 min, {} crossings), \
         amplitude {amp:.3} m (b/g·R = {amp_expected:.3} m), peak-to-peak {:.3} m, max |δh| {max_dh:.2e} m",
        period_model_s / 60.0,
        zc.len(),
        max_err,
    );
    assert!(
        (period_min - 84.4).abs() / 84.4 < 0.005,
        "period {period_min} min"
    );
    assert!(
        (period_s - period_model_s).abs() / period_model_s < 1e-3,
        "period {period_s} s vs model {period_model_s} s"
    );
    assert!(
        (amp - amp_expected).abs() / amp_expected < 0.01,
        "amplitude {amp} m vs {amp_expected} m"
    );
    assert!(max_dh < 0.01, "damped height error {max_dh} m");
}

#[test]
fn damped_vertical_channel_bounds_what_the_free_one_lets_diverge() {
    // An up-accelerometer bias a: free, the height error grows like (a R/2g)(cosh(t/τ_v) − 1);
    // damped with time constant τ it settles at a·τ² (see `VerticalChannel::Damped`).
    let pos = site();
    let q = UnitQuaternion::identity();
    let dt = 0.01;
    let a = 1e-4;
    let (dtheta, dv0) = fixed_body_increments(&pos, &Vector3::zeros(), &q, dt);
    let dv = dv0 + Vector3::new(0.0, 0.0, a) * dt;
    let tau = 20.0;
    let mut free = Mechanization::new(state_at(pos, Vector3::zeros(), q));
    let mut damped = free.clone();
    damped
        .set_vertical_channel(VerticalChannel::Damped {
            height_ref_m: pos.height_m,
            time_constant_s: tau,
        })
        .expect("valid vertical channel");
    let steps: u64 = 1800 * 100;
    for k in 1..=steps {
        let inc = Increment {
            t_ns: k * 10_000_000,
            dt_s: dt,
            dtheta,
            dv,
        };
        free.update(&inc).expect("valid increment");
        damped.update(&inc).expect("valid increment");
    }
    let t = steps as f64 * dt;
    let g = normal_gravity(pos.lat_rad, pos.height_m);
    let (rm, rn) = radii(pos.lat_rad);
    let grad = 2.0 * g / ((rm * rn).sqrt() + pos.height_m);
    let free_model = a / grad * ((grad.sqrt() * t).cosh() - 1.0);
    let dh_free = free.state().pos.height_m - pos.height_m;
    let dh_damped = damped.state().pos.height_m - pos.height_m;
    let vu_damped = damped.state().vel_enu.z;
    println!(
        "vertical, a = 1e-4 m/s², 30 min: free δh {dh_free:.2} m (model {free_model:.2} m), \
         damped δh {dh_damped:.4} m (a·τ² = {:.4} m), damped v_U {vu_damped:.4} m/s (2aτ = {:.4})",
        a * tau * tau,
        2.0 * a * tau
    );
    assert!(
        (dh_free - free_model).abs() / free_model < 0.02,
        "free {dh_free} vs {free_model}"
    );
    assert!(
        (dh_damped - a * tau * tau).abs() < 1e-3,
        "damped {dh_damped}"
    );
    assert!(
        (vu_damped - 2.0 * a * tau).abs() < 1e-4,
        "damped v_U {vu_damped}"
    );
}

/// Classical coning: q_b^r(t) = [cos β/2, sin β/2 cos Ωt, sin β/2 sin Ωt, 0], a constant
/// rotation β about an axis spinning in the reference x–y plane. From ω = 2 q* ⊗ q̇:
/// ω^b = [−Ω sin β sin Ωt, Ω sin β cos Ωt, −2Ω sin²(β/2)], whose integral gives Δθ exactly.
struct Coning {
    beta: f64,
    omega: f64,
    phase: f64,
}

impl Coning {
    fn quat(&self, t: f64) -> UnitQuaternion<f64> {
        let u = self.omega * t + self.phase;
        let (s, c) = (0.5 * self.beta).sin_cos();
        UnitQuaternion::new_unchecked(Quaternion::new(c, s * u.cos(), s * u.sin(), 0.0))
    }

    fn dtheta(&self, t0: f64, t1: f64) -> Vector3<f64> {
        let (u0, u1) = (self.omega * t0 + self.phase, self.omega * t1 + self.phase);
        let sb = self.beta.sin();
        Vector3::new(
            sb * (u1.cos() - u0.cos()),
            sb * (u1.sin() - u0.sin()),
            -2.0 * self.omega * (0.5 * self.beta).sin().powi(2) * (t1 - t0),
        )
    }
}

fn coning_error(cone: &Coning, h: f64, steps: usize, mode: ConingMode) -> f64 {
    let mut q = cone.quat(0.0);
    // The motion is already going on at t = 0, so the two-sample algorithm gets the interval
    // before it (otherwise its first step is a single-sample one, a one-off sin²β·x³/12).
    let mut prev = Some(cone.dtheta(-h, 0.0));
    for k in 0..steps {
        let d = cone.dtheta(k as f64 * h, (k + 1) as f64 * h);
        let phi = body_rotation_vector(prev.as_ref(), &d, mode);
        q *= rotvec_to_quat(&phi);
        prev = Some(d);
    }
    let truth = cone.quat(steps as f64 * h);
    quat_to_rotvec(&(truth * q.inverse())).norm()
}

#[test]
fn two_sample_coning_beats_single_sample_by_orders_of_magnitude() {
    let cone = Coning {
        beta: 1f64.to_radians(),
        omega: 2.0 * core::f64::consts::PI * 4.0,
        phase: 0.3,
    };
    let h = 0.005;
    let steps = 2000; // 10 s at 200 Hz
    let t = steps as f64 * h;
    let e1 = coning_error(&cone, h, steps, ConingMode::SingleSample);
    let e2 = coning_error(&cone, h, steps, ConingMode::TwoSample);
    // Per interval the single-sample update misses ½∫α×ω dt = ½ sin²β (x − sin x) about the
    // cone axis (x = Ωh); the one-plus-previous-sample term recovers it up to sin²β·x⁵/60.
    let x = cone.omega * h;
    let sb2 = cone.beta.sin().powi(2);
    let e1_model = 0.5 * sb2 * (x - x.sin()) / h * t;
    let e2_model = sb2 * x.powi(5) / 60.0 / h * t;
    println!(
        "coning β = 1°, 4 Hz, 200 Hz, 10 s: single-sample {e1:.3e} rad (model {e1_model:.3e}), \
         two-sample {e2:.3e} rad (model {e2_model:.3e}), ratio {:.0}",
        e1 / e2
    );
    assert!(e1 / e2 >= 10.0, "ratio {}", e1 / e2);
    assert!(
        (e1 - e1_model).abs() / e1_model < 0.005,
        "single {e1} vs {e1_model}"
    );
    assert!(
        (e2 - e2_model).abs() / e2_model < 0.02,
        "two {e2} vs {e2_model}"
    );
}

#[test]
fn sculling_term_is_the_documented_formula() {
    let pth = Vector3::new(1e-3, 2e-3, -1e-3);
    let pdv = Vector3::new(0.01, 0.02, 0.05);
    let th = Vector3::new(-2e-3, 1e-3, 0.5e-3);
    let dv = Vector3::new(0.03, -0.01, 0.048);
    let got = body_velocity_increment(Some((&pth, &pdv)), &th, &dv, ConingMode::TwoSample);
    let rot = 0.5 * th.cross(&dv);
    let scul = (pth.cross(&dv) + pdv.cross(&th)) / 12.0;
    assert!((got - (dv + rot + scul)).norm() < 1e-18);
    let single = body_velocity_increment(Some((&pth, &pdv)), &th, &dv, ConingMode::SingleSample);
    assert!((single - (dv + rot)).norm() < 1e-18);
}

#[test]
fn bad_input_is_rejected_and_leaves_the_state_untouched() {
    let pos = site();
    let q = euler_to_quat(&Euler::from_heading(0.01, 0.02, 1.0));
    let vel = Vector3::new(3.0, -4.0, 0.1);
    let dt = 0.005;
    let (dtheta, dv) = fixed_body_increments(&pos, &vel, &q, dt);
    let mut m = Mechanization::new(state_at(pos, vel, q));
    let good = |k: u64| Increment {
        t_ns: k * DT_NS_200HZ,
        dt_s: dt,
        dtheta: dtheta + Vector3::new(1e-6, 0.0, 0.0) * k as f64,
        dv,
    };
    for k in 1..=10 {
        m.update(&good(k)).expect("valid increment");
    }
    let before = m.clone();
    let next = good(11);
    let last_ns = m.state().t_ns;

    let nan = f64::NAN;
    let inf = f64::INFINITY;
    let cases: Vec<(Increment, InputError)> = vec![
        (
            Increment {
                dtheta: Vector3::new(0.0, nan, 0.0),
                ..next
            },
            InputError::NonFinite {
                what: "IMU angular increment",
            },
        ),
        (
            Increment {
                dv: Vector3::new(0.0, 0.0, -inf),
                ..next
            },
            InputError::NonFinite {
                what: "IMU velocity increment",
            },
        ),
        (
            Increment { dt_s: nan, ..next },
            InputError::NonFinite {
                what: "IMU interval",
            },
        ),
        (
            Increment { dt_s: inf, ..next },
            InputError::NonFinite {
                what: "IMU interval",
            },
        ),
        (
            Increment { dt_s: 0.0, ..next },
            InputError::BadInterval {
                dt_s: 0.0,
                max_s: MAX_IMU_INTERVAL_S,
            },
        ),
        (
            Increment { dt_s: -dt, ..next },
            InputError::BadInterval {
                dt_s: -dt,
                max_s: MAX_IMU_INTERVAL_S,
            },
        ),
        (
            Increment {
                t_ns: last_ns,
                ..next
            },
            InputError::TimeNotIncreasing {
                t_ns: last_ns,
                last_ns,
            },
        ),
        (
            Increment {
                t_ns: last_ns - 3 * DT_NS_200HZ,
                ..next
            },
            InputError::TimeNotIncreasing {
                t_ns: last_ns - 3 * DT_NS_200HZ,
                last_ns,
            },
        ),
    ];
    for (inc, want) in &cases {
        let got = m.update(inc);
        assert_eq!(got.as_ref(), Err(want), "for {inc:?}");
        assert_eq!(m, before, "state changed after rejecting {inc:?}");
    }
    // An absurd rate (a corrupt sample) is refused too.
    let spike = Increment {
        dtheta: Vector3::new(1.0, 0.0, 0.0),
        ..next
    };
    assert!(matches!(
        m.update(&spike),
        Err(InputError::Implausible { .. })
    ));
    assert_eq!(m, before);

    // The rejected samples left no trace: the next good update matches an untouched copy bit
    // for bit (history included).
    let mut reference = before.clone();
    m.update(&next).expect("valid increment");
    reference.update(&next).expect("valid increment");
    assert_eq!(m, reference);
    assert!(m.state().t_ns > last_ns);
}

#[test]
fn reset_history_falls_back_to_single_sample_for_one_interval() {
    // After reset_history the next attitude update must equal q ⊗ q(Δθ) (plus ζ), i.e. what a
    // single-sample mechanization computes from the same state.
    let pos = site();
    let q = euler_to_quat(&Euler::from_heading(0.0, 0.0, 0.5));
    let mut two = Mechanization::new(state_at(pos, Vector3::zeros(), q));
    let cone = Coning {
        beta: 0.05,
        omega: 10.0,
        phase: 0.0,
    };
    let dt = 0.005;
    let inc = |k: u64| Increment {
        t_ns: k * DT_NS_200HZ,
        dt_s: dt,
        dtheta: cone.dtheta((k - 1) as f64 * dt, k as f64 * dt),
        dv: Vector3::new(0.0, 0.0, 9.79 * dt),
    };
    for k in 1..=5 {
        two.update(&inc(k)).expect("valid increment");
    }
    let mut single = two.clone().with_coning_mode(ConingMode::SingleSample);
    two.reset_history();
    // Velocity extrapolation history is forgotten too, so both start from the same footing.
    single.reset_history();
    two.update(&inc(6)).expect("valid increment");
    single.update(&inc(6)).expect("valid increment");
    assert_eq!(two.state(), single.state());
    // Without the reset the two-sample step differs (the coning term is non-zero here).
    let mut two_b = two.clone();
    let mut single_b = single.clone();
    two_b.update(&inc(7)).expect("valid increment");
    single_b.update(&inc(7)).expect("valid increment");
    assert!(quat_to_rotvec(&(two_b.state().q_nb * single_b.state().q_nb.inverse())).norm() > 1e-9);
}
