//! The beam-level filter (`ldvnav_nav::kf_beam` through `ldvnav_fusion::beam`) on simulator
//! data: online calibration on noise-free data, consistency (NEES) on the smoke drive, the
//! smoother against the forward filter, and fault detection.
//!
//! The harness starts the navigator from the truth at the first motion (a COMPLETE hand-over
//! made from the truth, with the configured σ), so these tests see the filter alone, not the
//! alignment.

use ldvnav_fusion::beam::BeamNavigator;
use ldvnav_fusion::config::{CalibrationFile, SensorFile};
use ldvnav_fusion::{FusionConfig, Mode, Outputs, SampleSink};
use ldvnav_nav::attitude::{Euler, attitude_error, quat_from_array};
use ldvnav_nav::earth::{Geodetic, geodetic_to_enu};
use ldvnav_nav::ldv::LdvGeometry;
use ldvnav_samples::{
    AlignmentSolution, FilterStatus, GpsFix, ImuIncrement, LdvDoppler, NavSolution, TruthState,
    align_phase, filter_decision, ldv_status,
};
use ldvnav_sim::{Scenario, SimOptions, SimSample, Simulator, VehicleParams};
use nalgebra::Vector3;

use ldvnav_tests::config_path;

fn scenario(name: &str) -> Scenario {
    Scenario::load(config_path("scenarios", name)).expect("scenario loads")
}

fn sensors() -> SensorFile {
    SensorFile::load(&config_path("sensors", "smoke.toml")).expect("sensor file")
}

#[derive(Default)]
struct Data {
    imu: Vec<ImuIncrement>,
    ldv: Vec<LdvDoppler>,
    gps: Vec<GpsFix>,
    truth: Vec<TruthState>,
}

fn simulate(
    sc: &Scenario,
    opts: SimOptions,
    vehicle: Option<VehicleParams>,
) -> (Data, VehicleParams) {
    let sim = match vehicle {
        Some(v) => Simulator::with_vehicle(sc, opts, v),
        None => Simulator::new(sc, opts),
    }
    .expect("simulator");
    let v = *sim.vehicle();
    let mut d = Data::default();
    for s in sim {
        match s {
            SimSample::Truth(t) => d.truth.push(t),
            SimSample::Imu(x) => d.imu.push(x),
            SimSample::Ldv(x) => d.ldv.push(x),
            SimSample::Gps(x) => d.gps.push(x),
        }
    }
    (d, v)
}

fn truth_at(d: &Data, t_ns: u64) -> &TruthState {
    let i = d.truth.partition_point(|t| t.t_ns < t_ns);
    &d.truth[i.min(d.truth.len() - 1)]
}

/// What one run produced.
struct Run {
    nav: Vec<NavSolution>,
    status: Vec<FilterStatus>,
    smoothed: Option<Vec<NavSolution>>,
    scale: f64,
    mounting: Euler,
    sigmas: [f64; 3],
}

/// One harness run: the beam navigator started from the truth at `t_start_ns` (an IMU epoch,
/// the start position offset by `pos_offset_enu_m`) and run to the end over `ldv` (the
/// simulated LDV, or a faulty copy) and `gps`. `probe` sees the navigator after every LDV
/// sample on a whole second.
struct Setup<'a> {
    cfg: FusionConfig,
    d: &'a Data,
    ldv: &'a [LdvDoppler],
    gps: &'a [GpsFix],
    t_start_ns: u64,
    smooth: bool,
    pos_offset_enu_m: Vector3<f64>,
    /// Initial attitude error φ (E, N, U) [rad] and velocity error [m/s].
    att_offset_rad: Vector3<f64>,
    vel_offset_m_per_s: Vector3<f64>,
}

fn run(x: &Setup<'_>, mut probe: impl FnMut(&BeamNavigator, u64)) -> Run {
    let cfg = x.cfg;
    let mut nav = BeamNavigator::new(cfg, x.smooth).expect("navigator");
    let mut out = Outputs::default();
    let mut all = Outputs::default();
    let (mut i, mut j, mut k, mut started) = (0, 0, 0, false);
    let (imu, ldv, gps) = (&x.d.imu, x.ldv, x.gps);
    while i < imu.len() || j < ldv.len() {
        let t = [
            imu.get(i).map_or(u64::MAX, |s| s.t_ns),
            ldv.get(j).map_or(u64::MAX, |s| s.t_ns),
            gps.get(k).map_or(u64::MAX, |s| s.t_ns),
        ];
        out.clear();
        if t[0] <= t[1] && t[0] <= t[2] {
            nav.push_imu(&imu[i], &mut out).expect("IMU accepted");
            i += 1;
            if !started && t[0] == x.t_start_ns {
                let tr = truth_at(x.d, x.t_start_ns);
                let p0 = Geodetic {
                    lat_rad: tr.lat_rad,
                    lon_rad: tr.lon_rad,
                    height_m: tr.height_m,
                };
                let p = ldvnav_nav::earth::enu_to_geodetic(&x.pos_offset_enu_m, &p0);
                // Ĉ = (I − [φ×]) C: rotate the truth by −φ in the n frame.
                let q = ldvnav_nav::attitude::rotvec_to_quat(&-x.att_offset_rad)
                    * quat_from_array(&tr.q_nb);
                let a = AlignmentSolution {
                    t_ns: tr.t_ns,
                    q_nb: ldvnav_nav::attitude::quat_to_array(&q),
                    lat_rad: p.lat_rad,
                    lon_rad: p.lon_rad,
                    height_m: p.height_m,
                    vel_enu_m_per_s: (Vector3::from(tr.vel_enu_m_per_s) + x.vel_offset_m_per_s)
                        .into(),
                    att_std_rad: [
                        cfg.align.tilt_sigma_rad,
                        cfg.align.tilt_sigma_rad,
                        cfg.align.heading_sigma_rad,
                    ],
                    phase: align_phase::COMPLETE,
                    window_start_ns: tr.t_ns,
                    ..Default::default()
                };
                nav.start(&[a], &mut out, &mut Vec::new()).expect("start");
                started = true;
            }
        } else if t[1] <= t[2] {
            nav.push_ldv(&ldv[j], &mut out).expect("LDV accepted");
            j += 1;
            if started && t[1] % 1_000_000_000 == 0 {
                probe(&nav, t[1]);
            }
        } else {
            nav.push_gps(&gps[k], &mut out).expect("GNSS accepted");
            k += 1;
        }
        all.nav.extend_from_slice(&out.nav);
        all.status.extend_from_slice(&out.status);
    }
    let smoothed = x.smooth.then(|| {
        let sm = nav.smoothing();
        let mut s = all.nav.clone();
        sm.apply(&mut s);
        s
    });
    let f = nav.filter().expect("navigating");
    Run {
        nav: all.nav,
        status: all.status,
        smoothed,
        scale: f.scale(),
        mounting: f.mounting(),
        sigmas: f.calibration_sigmas(),
    }
}

fn setup<'a>(cfg: FusionConfig, d: &'a Data) -> Setup<'a> {
    Setup {
        cfg,
        d,
        ldv: &d.ldv,
        gps: &[],
        t_start_ns: first_motion_imu_ns(d),
        smooth: false,
        pos_offset_enu_m: Vector3::zeros(),
        att_offset_rad: Vector3::zeros(),
        vel_offset_m_per_s: Vector3::zeros(),
    }
}

/// Standard normal draws from a fixed seed (xorshift + Box–Muller): initial errors for the
/// Monte Carlo runs, reproducible without a random-number crate.
fn normals(seed: u64, n: usize) -> Vec<f64> {
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut uniform = || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        (x >> 11) as f64 / (1u64 << 53) as f64
    };
    (0..n)
        .map(|_| {
            let (u1, u2) = (uniform().max(1e-300), uniform());
            (-2.0 * u1.ln()).sqrt() * (2.0 * core::f64::consts::PI * u2).cos()
        })
        .collect()
}

/// Horizontal error [m] of each solution against the truth at its epoch, every `step`-th.
fn horizontal_errors(d: &Data, nav: &[NavSolution], step: usize) -> Vec<(f64, f64)> {
    nav.iter()
        .step_by(step)
        .map(|s| {
            let t = truth_at(d, s.t_ns);
            let e = geodetic_to_enu(
                &Geodetic {
                    lat_rad: s.lat_rad,
                    lon_rad: s.lon_rad,
                    height_m: s.height_m,
                },
                &Geodetic {
                    lat_rad: t.lat_rad,
                    lon_rad: t.lon_rad,
                    height_m: t.height_m,
                },
            );
            (s.t_ns as f64 * 1e-9, e.x.hypot(e.y))
        })
        .collect()
}

fn first_motion_imu_ns(d: &Data) -> u64 {
    let g = LdvGeometry::paper();
    let t = d
        .ldv
        .iter()
        .find(|l| {
            l.status & ldv_status::BOTH_VALID == ldv_status::BOTH_VALID
                && g.solve_2d(l.doppler_fwd_hz, l.doppler_bwd_hz).0 > 1.0
        })
        .expect("the car moves")
        .t_ns;
    let i = d.imu.partition_point(|s| s.t_ns <= t);
    d.imu[i - 1].t_ns
}

/// The simulated effective calibration the filter estimates (module docs of `kf_beam`):
/// common scale (k_f + k_b)/2, pitch θ_m + (k_f − k_b)/(2 tan α), heading ψ_m.
fn effective_truth(v: &VehicleParams, g: &LdvGeometry) -> [f64; 3] {
    let [kf, kb] = v.ldv_scale_error;
    [
        0.5 * (kf + kb),
        v.ldv_mount_pitch_rad + (kf - kb) / (2.0 * g.inclination_rad.tan()),
        v.ldv_mount_yaw_rad,
    ]
}

fn max_error(d: &Data, nav: &[NavSolution]) -> f64 {
    horizontal_errors(d, nav, 200)
        .iter()
        .map(|x| x.1)
        .fold(0.0, f64::max)
}

/// The beam-level configuration from the smoke sheet, told the IMU triad's error σ that the
/// scenario draws from (the sheet gives the same figures; this keeps the tests on the
/// scenario's own if either changes).
fn beam_cfg(sc: &Scenario) -> FusionConfig {
    let mut c = sensors().to_config(Mode::LdvBeam, sc.start.pos, &CalibrationFile::default());
    c.imu.gyro_scale_factor = sc.imu.gyro_scale_factor;
    c.imu.gyro_nonorthogonality_rad = sc.imu.gyro_nonorthogonality_rad;
    c.imu.accel_scale_factor = sc.imu.accel_scale_factor;
    c.imu.accel_nonorthogonality_rad = sc.imu.accel_nonorthogonality_rad;
    c
}

/// The smoke drive on noise-free sensors (perfect IMU and LDV) with a mis-installed LDV:
/// unequal per-beam scale errors, mounting pitch and heading.
fn mis_installed_noise_free_smoke() -> (Scenario, Data, VehicleParams) {
    let sc = scenario("smoke.toml");
    let vehicle = VehicleParams {
        ldv_scale_error: [0.0021, 0.0013],
        ldv_mount_yaw_rad: 0.45f64.to_radians(),
        ldv_mount_pitch_rad: -0.25f64.to_radians(),
        ..VehicleParams::default()
    };
    let opts = SimOptions {
        perfect: true,
        ..SimOptions::default()
    };
    let (d, v) = simulate(&sc, opts, Some(vehicle));
    (sc, d, v)
}

/// Noise-free data (perfect IMU and LDV, no GPS error) on a mis-calibrated LDV: unequal
/// per-beam scale errors, mounting pitch and heading. The filter starts with k̂ = 0 and zero
/// mounting and must find the effective values (`effective_truth`) over the 4-minute smoke
/// drive. Reached (printed): scale +0.02 ppm, pitch −0.0001°, heading −0.00004°, 13 mm of
/// horizontal error; asserted: 5 ppm and 0.001° (the final 1σ: 14 ppm, 0.001°).
#[test]
fn noise_free_calibration_converges_to_the_simulated_values() {
    let (sc, d, v) = mis_installed_noise_free_smoke();
    let cfg = beam_cfg(&sc);
    let r = run(&setup(cfg, &d), |_, _| {});
    let truth = effective_truth(&v, &cfg.ldv.geometry);
    let err = [
        (r.scale - truth[0]) * 1e6,
        (r.mounting.pitch_rad - truth[1]).to_degrees(),
        (r.mounting.yaw_rad - truth[2]).to_degrees(),
    ];
    println!(
        "noise-free: k {:+.2} ppm (σ {:.1}), pitch {:+.5}° (σ {:.5}), heading {:+.5}° (σ {:.5}); max horizontal error {:.3} m",
        err[0],
        r.sigmas[0] * 1e6,
        err[1],
        r.sigmas[1].to_degrees(),
        err[2],
        r.sigmas[2].to_degrees(),
        max_error(&d, &r.nav)
    );
    assert!(err[0].abs() < 5.0, "scale error {} ppm", err[0]);
    assert!(err[1].abs() < 0.001, "pitch error {}°", err[1]);
    assert!(err[2].abs() < 0.001, "heading error {}°", err[2]);
    // The roll mounting is not estimated and stays at its configured zero.
    assert_eq!(r.mounting.roll_rad, 0.0);
    // And the navigation is near exact with it.
    assert!(max_error(&d, &r.nav) < 0.05);
}

/// The same mis-calibrated LDV on noise-free data through the whole pipeline in mode ldv2d
/// without a calibration file: its installation states (the paper's filter plus δk, δθ_m,
/// δψ_m) find the same effective values, reported in `FilterStatus::ldv_calibration` with
/// a σ that covers the error. Reached (printed): scale +2.04 ppm (σ 18.5), pitch −0.0001°,
/// heading −0.00001° (σ 0.001°); asserted: 10 ppm, 0.001°, 0.001° and within 3σ.
#[test]
fn ldv2d_installation_states_converge_to_the_simulated_values() {
    use ldvnav_fusion::{Fusion, run_streams};
    let (sc, d, v) = mis_installed_noise_free_smoke();
    let cfg = sensors().to_config(Mode::Ldv2d, sc.start.pos, &CalibrationFile::default());
    assert!(cfg.ldv.installation_states);
    let mut fusion = Fusion::new(cfg).expect("pipeline");
    let mut last = None;
    let errors = run_streams(&mut fusion, &d.imu, &d.ldv, |o| {
        if let Some(s) = o.status.last() {
            last = Some(*s);
        }
    });
    assert!(errors.is_empty(), "{errors:?}");
    let st = last.expect("filter status");
    let truth = effective_truth(&v, &cfg.ldv.geometry);
    let err = [
        (st.ldv_calibration[0] - truth[0]) * 1e6,
        (st.ldv_calibration[1] - truth[1]).to_degrees(),
        (st.ldv_calibration[2] - truth[2]).to_degrees(),
    ];
    let sig = [
        st.ldv_calibration_std[0] * 1e6,
        st.ldv_calibration_std[1].to_degrees(),
        st.ldv_calibration_std[2].to_degrees(),
    ];
    println!(
        "ldv2d installation states: k {:+.2} ppm (σ {:.1}), pitch {:+.5}° (σ {:.5}), heading {:+.5}° (σ {:.5})",
        err[0], sig[0], err[1], sig[1], err[2], sig[2]
    );
    for (i, (bound, what)) in [
        (10.0, "scale ppm"),
        (0.001, "pitch °"),
        (0.001, "heading °"),
    ]
    .into_iter()
    .enumerate()
    {
        assert!(err[i].abs() < bound, "{what}: error {}", err[i]);
        assert!(
            err[i].abs() < 3.0 * sig[i],
            "{what}: error {} σ {}",
            err[i],
            sig[i]
        );
    }
}

/// Normalised estimation error squared of the 9 navigation states and the 3 calibration
/// states against the truth, with the filter's covariance of those 12 states.
fn nees(nav: &BeamNavigator, d: &Data, truth_cal: &[f64; 3], t_ns: u64) -> f64 {
    use ldvnav_nav::kf::idx;
    use ldvnav_nav::kf_beam::aug;
    let st = nav.state().expect("navigating");
    let f = nav.filter().expect("navigating");
    let tr = truth_at(d, t_ns);
    assert_eq!(tr.t_ns, t_ns);
    let c_est = st.q_nb.to_rotation_matrix().into_inner();
    let c_true = quat_from_array(&tr.q_nb).to_rotation_matrix().into_inner();
    let phi = attitude_error(&c_est, &c_true);
    let dv = st.vel_enu - Vector3::from(tr.vel_enu_m_per_s);
    let m = f.mounting();
    let e = nalgebra::SVector::<f64, 12>::from_column_slice(&[
        phi.x,
        phi.y,
        phi.z,
        dv.x,
        dv.y,
        dv.z,
        st.pos.lat_rad - tr.lat_rad,
        st.pos.lon_rad - tr.lon_rad,
        st.pos.height_m - tr.height_m,
        f.scale() - truth_cal[0],
        m.pitch_rad - truth_cal[1],
        m.yaw_rad - truth_cal[2],
    ]);
    let ix = [
        idx::ATT,
        idx::ATT + 1,
        idx::ATT + 2,
        idx::VEL,
        idx::VEL + 1,
        idx::VEL + 2,
        idx::LAT,
        idx::LON,
        idx::HGT,
        aug::SCALE,
        aug::MOUNT_PITCH,
        aug::MOUNT_HEADING,
    ];
    let p = f.kf().p();
    let ps = nalgebra::SMatrix::<f64, 12, 12>::from_fn(|i, j| p[(ix[i], ix[j])]);
    let chol = nalgebra::Cholesky::new(ps).expect("P positive definite");
    e.dot(&chol.solve(&e))
}

/// NEES of the two tilt states alone (the "tilt NEES").
fn tilt_nees(nav: &BeamNavigator, d: &Data, t_ns: u64) -> f64 {
    let st = nav.state().expect("navigating");
    let tr = truth_at(d, t_ns);
    let c_est = st.q_nb.to_rotation_matrix().into_inner();
    let c_true = quat_from_array(&tr.q_nb).to_rotation_matrix().into_inner();
    let phi = attitude_error(&c_est, &c_true);
    let p = nav.filter().expect("navigating").kf().p();
    let pt = nalgebra::Matrix2::new(p[(0, 0)], p[(0, 1)], p[(1, 0)], p[(1, 1)]);
    let e = nalgebra::Vector2::new(phi.x, phi.y);
    let inv = pt.try_inverse().expect("tilt P invertible");
    e.dot(&(inv * e))
}

/// Consistency on the smoke drive: the NEES of the 12 navigation and calibration states,
/// averaged over seeds at each second, must lie inside the two-sided 99 % χ² interval of that
/// average at nearly every second, and its time average near 12.
///
/// Every sensor error of the simulator is on: IMU noise, biases, scale factors and
/// non-orthogonality, LDV noise, per-beam scale errors and mounting, the rough road. The 5″
/// gyro non-orthogonality tilts the platform by 5″ per radian turned (3.8e-5 rad in the
/// junction turn, ten times the tilt σ of a filter that does not model it: NEES 185, RESULTS.md);
/// the filter's yaw-rate coupling states take it. `LDVNAV_MODELLED_IMU=1` measures the run with
/// the triad errors off instead (RESULTS.md has both).
#[test]
fn filter_is_consistent_on_the_smoke_drive() {
    let sc = scenario("smoke.toml");
    let cfg = beam_cfg(&sc);
    let seeds = 4u64;
    let mut per_second: std::collections::BTreeMap<u64, Vec<f64>> = Default::default();
    for seed in 1..=seeds {
        let opts = SimOptions {
            noise_seed: seed,
            vehicle_seed: seed,
            perfect: false,
        };
        let drawn = VehicleParams::draw(seed, &sc.imu, &sc.ldv);
        let modelled_only = VehicleParams {
            gyro_scale_factor: [0.0; 3],
            accel_scale_factor: [0.0; 3],
            gyro_nonorthogonality_rad: [0.0; 6],
            accel_nonorthogonality_rad: [0.0; 6],
            ..drawn
        };
        let full = std::env::var_os("LDVNAV_MODELLED_IMU").is_none();
        let (d, v) = simulate(&sc, opts, Some(if full { drawn } else { modelled_only }));
        let truth = effective_truth(&v, &cfg.ldv.geometry);
        // Initial errors drawn from the filter's own P₀ (the sensor sheet's alignment σ, the
        // start position σ, 0.05 m/s), so that NEES has its χ² expectation from the start.
        let z = normals(seed, 9);
        let (ts, hs) = (cfg.align.tilt_sigma_rad, cfg.align.heading_sigma_rad);
        let ps = cfg.beam.start_position_sigma_m;
        let x = Setup {
            att_offset_rad: Vector3::new(z[0] * ts, z[1] * ts, z[2] * hs),
            pos_offset_enu_m: Vector3::new(z[3], z[4], z[5]) * ps,
            vel_offset_m_per_s: Vector3::new(z[6], z[7], z[8]) * 0.05,
            ..setup(cfg, &d)
        };
        let mut tilt_max: f64 = 0.0;
        let mut all: Vec<f64> = Vec::new();
        run(&x, |nav, t| {
            let n = nees(nav, &d, &truth, t);
            all.push(n);
            tilt_max = tilt_max.max(tilt_nees(nav, &d, t));
            per_second.entry(t).or_default().push(n);
        });
        all.sort_by(f64::total_cmp);
        println!(
            "seed {seed}: NEES12 median {:.2} p95 {:.2} max {:.2}; tilt NEES max {tilt_max:.1}",
            all[all.len() / 2],
            all[all.len() * 95 / 100],
            all[all.len() - 1]
        );
    }
    let dof = 12.0 * seeds as f64;
    // Wilson–Hilferty χ² quantiles at z = ±2.576.
    let q = |z: f64| {
        let a = 2.0 / (9.0 * dof);
        dof * (1.0 - a + z * a.sqrt()).powi(3) / seeds as f64
    };
    let (lo, hi) = (q(-2.576), q(2.576));
    let means: Vec<f64> = per_second
        .values()
        .filter(|v| v.len() == seeds as usize)
        .map(|v| v.iter().sum::<f64>() / v.len() as f64)
        .collect();
    let inside = means.iter().filter(|m| **m >= lo && **m <= hi).count();
    let frac = inside as f64 / means.len() as f64;
    let avg = means.iter().sum::<f64>() / means.len() as f64;
    println!(
        "NEES (12 states, {seeds} seeds): time average {avg:.2}, {:.0} % of {} seconds inside [{lo:.2}, {hi:.2}]",
        frac * 100.0,
        means.len()
    );
    assert!(frac > 0.9, "only {:.0} % inside", frac * 100.0);
    assert!((6.0..24.0).contains(&avg), "time-averaged NEES {avg}");
}

fn noisy_smoke(seed: u64) -> (Scenario, Data, VehicleParams) {
    let sc = scenario("smoke.toml");
    let opts = SimOptions {
        noise_seed: seed,
        vehicle_seed: seed,
        perfect: false,
    };
    let (d, v) = simulate(&sc, opts, None);
    (sc, d, v)
}

/// The absolute bound of a horizontal error [m] measured once on these deterministic runs
/// (seeded noise and initial errors, a fixed sheet): 1.5× the measured value plus 5 cm. The
/// margin covers another machine's floating point and small retuning; it catches what a
/// ratio between two runs cannot (both sides of the ratio worse together).
fn bound_m(measured_m: f64) -> f64 {
    1.5 * measured_m + 0.05
}

fn rms(v: &[(f64, f64)]) -> f64 {
    (v.iter().map(|x| x.1 * x.1).sum::<f64>() / v.len() as f64).sqrt()
}

/// The fixed-interval smoother on the smoke drive with every sensor error on, from initial
/// errors drawn from P₀: on every run its maximum and RMS horizontal error are not above the
/// forward filter's. (Second by second it can be: where the forward error happens to swing
/// through zero the smoothed one, an estimate from the whole drive, need not; the printout
/// shows the largest such excess. At the last epoch both are the same state.)
#[test]
fn smoother_is_never_worse_than_the_forward_filter() {
    // Measured (seed: forward max, smoothed max [m]): the absolute figures behind the
    // comparison.
    let measured = [(1, 0.418, 0.082), (2, 1.225, 0.359), (3, 0.685, 0.374)];
    for (seed, fwd_m, sm_m) in measured {
        let (sc, d, _) = noisy_smoke(seed);
        let cfg = beam_cfg(&sc);
        let z = normals(100 + seed, 6);
        let (ts, hs) = (cfg.align.tilt_sigma_rad, cfg.align.heading_sigma_rad);
        let x = Setup {
            smooth: true,
            att_offset_rad: Vector3::new(z[0] * ts, z[1] * ts, z[2] * hs),
            vel_offset_m_per_s: Vector3::new(z[3], z[4], z[5]) * 0.05,
            ..setup(cfg, &d)
        };
        let r = run(&x, |_, _| {});
        let fwd = horizontal_errors(&d, &r.nav, 200);
        let sm = horizontal_errors(&d, r.smoothed.as_ref().expect("smoothed"), 200);
        let worst_excess = fwd
            .iter()
            .zip(&sm)
            .map(|(f, s)| s.1 - f.1)
            .fold(f64::MIN, f64::max);
        let max = |v: &[(f64, f64)]| v.iter().map(|x| x.1).fold(0.0, f64::max);
        println!(
            "seed {seed}: forward max {:.3} m rms {:.3} m; smoothed max {:.3} m rms {:.3} m; worst per-second excess {worst_excess:+.3} m",
            max(&fwd),
            rms(&fwd),
            max(&sm),
            rms(&sm)
        );
        assert!(max(&sm) <= max(&fwd), "seed {seed}");
        assert!(rms(&sm) <= rms(&fwd), "seed {seed}");
        assert!(
            max(&fwd) < bound_m(fwd_m),
            "seed {seed}: forward {}",
            max(&fwd)
        );
        assert!(
            max(&sm) < bound_m(sm_m),
            "seed {seed}: smoothed {}",
            max(&sm)
        );
    }
}

/// First status at or after `t_ns` that reports `beam` excluded, as a delay [s].
fn exclusion_delay(status: &[FilterStatus], beam: u32, t_ns: u64) -> Option<f64> {
    status
        .iter()
        .find(|s| s.t_ns >= t_ns && s.decisions & filter_decision::excluded(beam) != 0)
        .map(|s| (s.t_ns - t_ns) as f64 * 1e-9)
}

/// A bias step (30 kHz ≈ 8 mm/s, 2σ of one sample: under the per-sample gate) on the forward
/// beam and, separately, a frozen backward beam, injected mid-drive: each is excluded within
/// 1 s and stays excluded while it lasts; the other beam keeps the error near the fault-free
/// run's; and the fault-free run excludes nothing (no false alarm).
#[test]
fn bias_step_and_stuck_beam_are_detected_within_a_second_and_excluded() {
    use ldvnav_sim::faults::{LdvFault, inject};
    let (sc, d, _) = noisy_smoke(2);
    let cfg = beam_cfg(&sc);
    let clean = run(&setup(cfg, &d), |_, _| {});
    let any_exclusion = clean
        .status
        .iter()
        .any(|s| s.decisions & (filter_decision::excluded(0) | filter_decision::excluded(1)) != 0);
    assert!(!any_exclusion, "false alarm in the fault-free run");
    let base = max_error(&d, &clean.nav);
    // The faulty runs are bounded relative to this one: it is bounded itself (0.542 m
    // measured).
    assert!(base < bound_m(0.542), "fault-free run: {base} m");
    let g = cfg.ldv.geometry;
    let from = d
        .ldv
        .iter()
        .position(|s| {
            s.t_ns >= 100_000_000_000
                && s.status & ldv_status::BOTH_VALID == ldv_status::BOTH_VALID
                && g.solve_2d(s.doppler_fwd_hz, s.doppler_bwd_hz).0 > 5.0
        })
        .expect("moving at 100 s");
    for (beam, fault) in [
        (0u32, LdvFault::ForwardBias(30e3)),
        (1, LdvFault::BackwardStuck),
    ] {
        let mut ldv = d.ldv.clone();
        inject(&mut ldv, from, fault);
        let t_fault = ldv[from].t_ns;
        let r = run(
            &Setup {
                ldv: &ldv,
                ..setup(cfg, &d)
            },
            |_, _| {},
        );
        let delay = exclusion_delay(&r.status, beam, t_fault).expect("fault detected");
        // From detection on, every sample with the faulty beam valid reports it excluded.
        let t_det = t_fault + (delay * 1e9) as u64;
        let bit = if beam == 0 {
            ldv_status::FWD_VALID
        } else {
            ldv_status::BWD_VALID
        };
        let lapses = r
            .status
            .iter()
            .filter(|s| s.t_ns >= t_det)
            .filter(|s| {
                let valid = ldv
                    .iter()
                    .find(|l| l.t_ns == s.t_ns)
                    .is_some_and(|l| l.status & bit != 0);
                valid && s.decisions & filter_decision::excluded(beam) == 0
            })
            .count();
        let m = max_error(&d, &r.nav);
        println!(
            "{fault:?}: excluded after {delay:.2} s, {lapses} readmissions, max error {m:.3} m (fault-free {base:.3} m)"
        );
        assert!(delay < 1.0, "{fault:?}: {delay} s");
        assert_eq!(lapses, 0, "{fault:?} readmitted");
        assert!(m < 1.5 * base + 0.2, "{fault:?}: {m} m");
    }
}

/// One beam dropping out a third of the time in 1–20 s bursts: the beam-level filter keeps
/// navigating on the other one (and the lateral constraint) within 1.2× of its error without
/// dropouts (plus 0.1 m for the smoke drive's few-metre scale).
#[test]
fn one_beam_dropping_out_costs_little() {
    let (sc, d, _) = noisy_smoke(3);
    let cfg = beam_cfg(&sc);
    let clean = max_error(&d, &run(&setup(cfg, &d), |_, _| {}).nav);
    // Deterministic bursts: out for 1 + (k mod 20) s, in for twice as long.
    let mut ldv = d.ldv.clone();
    let (mut t_next, mut out) = (40.0, false);
    let mut k = 0u64;
    let mut out_s = 0.0;
    for s in &mut ldv {
        let t = s.t_ns as f64 * 1e-9;
        if t >= t_next {
            out = !out;
            let len = 1.0 + (k % 20) as f64;
            t_next = t + if out { len } else { 2.0 * len };
            k += 1;
        }
        if out {
            s.status &= !ldv_status::FWD_VALID;
            out_s += 0.01;
        }
    }
    let r = run(
        &Setup {
            ldv: &ldv,
            ..setup(cfg, &d)
        },
        |_, _| {},
    );
    let m = max_error(&d, &r.nav);
    let count = |bit: u32| r.status.iter().filter(|s| s.decisions & bit != 0).count();
    println!(
        "statuses {} fwd acc {} rej {} exc {}; bwd acc {} rej {} exc {}",
        r.status.len(),
        count(filter_decision::accepted(0)),
        count(filter_decision::rejected(0)),
        count(filter_decision::excluded(0)),
        count(filter_decision::accepted(1)),
        count(filter_decision::rejected(1)),
        count(filter_decision::excluded(1))
    );
    for (t, e) in horizontal_errors(&d, &r.nav, 2000) {
        println!("t {t:.0} err {e:.3}");
    }
    println!("forward beam out {out_s:.0} s: max error {m:.3} m, without dropouts {clean:.3} m");
    assert!(m <= 1.2 * clean + 0.1, "{m} m against {clean} m");
    // The reference itself, 0.261 m measured (with dropouts 0.342 m).
    assert!(clean < bound_m(0.261), "without dropouts: {clean} m");
}

/// Optional GNSS aiding with its lever arm: fixes of an antenna 1.5 m above and 0.5 m ahead of
/// the IMU (made from the truth, 0.5 m σ) pull a 20 m initial position error back, which the
/// LDV alone never observes; with the lever arm ignored the solution sits off by it.
#[test]
fn gnss_aiding_with_lever_arm_bounds_the_position() {
    let (sc, d, _) = noisy_smoke(4);
    let mut sf = sensors();
    sf.beam.gnss_aiding = true;
    sf.beam.gnss_lever_arm_m = [0.0, 0.5, 1.5];
    // A start position known only to 25 m (a cold start): the prior must cover the offset.
    sf.beam.start_position_sigma_m = 25.0;
    let cfg = sf.to_config(Mode::LdvBeam, sc.start.pos, &CalibrationFile::default());
    let arm = Vector3::from(sf.beam.gnss_lever_arm_m);
    let gps: Vec<GpsFix> = d
        .gps
        .iter()
        .map(|g| {
            let t = truth_at(&d, g.t_ns);
            let c = quat_from_array(&t.q_nb).to_rotation_matrix().into_inner();
            let p = Geodetic {
                lat_rad: t.lat_rad,
                lon_rad: t.lon_rad,
                height_m: t.height_m,
            };
            let a = ldvnav_nav::earth::enu_to_geodetic(&(c * arm), &p);
            GpsFix {
                lat_rad: a.lat_rad,
                lon_rad: a.lon_rad,
                height_m: a.height_m,
                vel_enu_m_per_s: t.vel_enu_m_per_s,
                pos_std_enu_m: [0.5; 3],
                status: g.status & ldvnav_samples::gps_status::POSITION_VALID,
                ..*g
            }
        })
        .collect();
    let offset = Vector3::new(20.0, -15.0, 0.0);
    let end_error = |cfg: FusionConfig| {
        let r = run(
            &Setup {
                gps: &gps,
                pos_offset_enu_m: offset,
                ..setup(cfg, &d)
            },
            |_, _| {},
        );
        horizontal_errors(&d, &r.nav, 200)
            .last()
            .expect("solutions")
            .1
    };
    let aided = end_error(cfg);
    let mut no_arm = cfg;
    no_arm.beam.gnss_lever_arm_b = Vector3::zeros();
    let wrong_arm = end_error(no_arm);
    let mut off = cfg;
    off.beam.gnss_aiding = false;
    let unaided = end_error(off);
    println!(
        "final horizontal error: GNSS-aided {aided:.3} m, lever arm ignored {wrong_arm:.3} m, unaided {unaided:.3} m"
    );
    assert!(unaided > 15.0, "{unaided}");
    assert!(aided < 0.3, "{aided}");
    assert!(wrong_arm > aided + 0.2, "{wrong_arm} vs {aided}");
}

/// The whole pipeline (aligner, then the beam navigator's two passes over the window) on the
/// smoke drive with every sensor error on, IMU scale and non-orthogonality included, for
/// several seeds: the fault-free drive excludes no beam, and the beam filter's maximum error
/// stays within 1.5× that of mode ldv2d (no calibration file: the paper's filter with the
/// LDV installation states) on the same data. The smoke drive aligns over 60 s, which leaves
/// ≈ 1.4° of heading σ that only the drive's accelerations let a filter learn back; before
/// the first pass took a tilt σ floor, seed 1 excluded both beams 4 s into the window and
/// ended at 105 m against 13 m.
#[test]
fn pipeline_on_the_smoke_drive_excludes_nothing_and_matches_the_paper_filter() {
    use ldvnav_fusion::{Fusion, run_streams};
    // Measured (seed: beam-level max, paper 2-D max [m]): the ratio below holds with a wide
    // margin (the beam filter is 2.5–3.4× better), so each is bounded on its own as well. With
    // the smoke sheet's IMU triad errors (what the scenario simulates; before it named none:
    // 4.25 / 3.63 / 1.97 and 33.32 / 17.74 / 15.34 m) the aligner fits the gyros' yaw coupling
    // and the gravity terms and hands over an honest heading σ (≈ 1.4°; `ldvnav study align`
    // on the smoke route, NEES 3.75 over 15 cases against 4.94 before), and the beam filter
    // runs its yaw-coupling states. Seed 3 had been the lucky draw of the three: its 3.59 m
    // is the other seeds' 3.7–4.8 m, and the paper filter, whose heading the 60 s window sets
    // (unobservable after it: a heading error turns the SINS and the LDV velocity alike),
    // followed that hand-over heading: 43.9 / 11.2 / 40.0 m. Since 24 Dec 2026 it estimates
    // the uncalibrated LDV's scale and mounting as states (no calibration file: 18 states),
    // which it had read as attitude error: 18.1 / 14.8 / 17.3 m, the rest the window's dead
    // reckoning and hand-over heading (seed 2 had been the lucky draw: its heading error and
    // the mounting's cancelled). Since 25 Dec 2026 its covariance stays in the coordinates the
    // LDV measures, so it no longer reads heading out of the linearisation (RESULTS.md, "The
    // heading leak"): 12.18 / 10.02 / 12.22 m.
    let measured = [(1, 4.77, 12.18), (2, 3.74, 10.02), (3, 3.59, 12.22)];
    for (seed, beam_m, paper_m) in measured {
        let (sc, d, _) = noisy_smoke(seed);
        let run_mode = |mode: Mode| {
            let cfg = sensors().to_config(mode, sc.start.pos, &CalibrationFile::default());
            let mut fusion = Fusion::new(cfg).expect("pipeline");
            let (mut nav, mut status) = (Vec::new(), Vec::new());
            let errors = run_streams(&mut fusion, &d.imu, &d.ldv, |o| {
                nav.extend_from_slice(&o.nav);
                status.extend_from_slice(&o.status);
            });
            assert!(errors.is_empty(), "seed {seed} {mode:?}: {errors:?}");
            assert!(!nav.is_empty(), "seed {seed} {mode:?}: never navigated");
            (nav, status)
        };
        let (beam_nav, beam_status) = run_mode(Mode::LdvBeam);
        let (paper_nav, _) = run_mode(Mode::Ldv2d);
        let excluded = beam_status
            .iter()
            .filter(|s| {
                s.decisions & (filter_decision::excluded(0) | filter_decision::excluded(1)) != 0
            })
            .count();
        let (mb, mp) = (max_error(&d, &beam_nav), max_error(&d, &paper_nav));
        println!(
            "seed {seed}: beam-level max error {mb:.2} m, paper 2-D {mp:.2} m, {excluded} LDV epochs with a beam excluded"
        );
        assert_eq!(excluded, 0, "seed {seed}: false exclusion");
        assert!(
            mb <= 1.5 * mp,
            "seed {seed}: beam {mb:.2} m vs paper {mp:.2} m"
        );
        assert!(mb < bound_m(beam_m), "seed {seed}: beam-level {mb:.2} m");
        assert!(mp < bound_m(paper_m), "seed {seed}: paper 2-D {mp:.2} m");
    }
}

/// The yaw-rate coupling states against the truth: the smoke drive on a gyro triad with
/// 100″ of m_xz and m_yz and 300 ppm of z scale factor (a tactical triad's size; the filter is
/// told those σ), everything else as the scenario draws it. The turns (a junction and a long
/// curve) make each term observable through the tilt and heading they build up: at the end
/// each estimate is within 3σ of the simulated value and its σ below half the prior (a wrong
/// sign in F or in the compensation would double the error instead). Measured: 4.73e-4 /
/// −4.43e-4 / 3.45e-4 against 4.85e-4 / −4.85e-4 / 3.0e-4, σ 2.3e-5 / 2.8e-5 / 5.2e-5.
#[test]
fn yaw_rate_coupling_is_estimated() {
    let sc = scenario("smoke.toml");
    let mut cfg = beam_cfg(&sc);
    let (m, s) = ((100.0f64 / 3600.0).to_radians(), 300e-6);
    cfg.imu.gyro_nonorthogonality_rad = m;
    cfg.imu.gyro_scale_factor = s;
    let seed = 2;
    let mut truth = VehicleParams::draw(seed, &sc.imu, &sc.ldv);
    truth.gyro_nonorthogonality_rad[1] = m;
    truth.gyro_nonorthogonality_rad[3] = -m;
    truth.gyro_scale_factor[2] = s;
    let opts = SimOptions {
        noise_seed: seed,
        vehicle_seed: seed,
        perfect: false,
    };
    let (d, _) = simulate(&sc, opts, Some(truth));
    let mut last: Option<([f64; 3], [f64; 3])> = None;
    let r = run(&setup(cfg, &d), |nav, _| {
        let kf = nav.filter().expect("navigating").kf();
        let e = kf.gyro_z_coupling();
        let p = kf.p();
        let g = ldvnav_nav::kf_beam::aug::GYRO_Z_COUPLING;
        last = Some(([e.x, e.y, e.z], [0, 1, 2].map(|k| p[(g + k, g + k)].sqrt())));
    });
    let (est, sig) = last.expect("navigated");
    let want = [m, -m, s];
    for k in 0..3 {
        println!(
            "state {k}: estimate {:.3e}, simulated {:.3e}, 1σ {:.3e}",
            est[k], want[k], sig[k]
        );
        assert!((est[k] - want[k]).abs() < 3.0 * sig[k], "state {k}");
        assert!(
            sig[k] < 0.5 * want[k].abs(),
            "state {k}: σ not below half its prior"
        );
    }
    println!("max horizontal error {:.3} m", max_error(&d, &r.nav));
}
