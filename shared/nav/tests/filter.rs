//! Statistical consistency of the 15-state filter (eq 25–27) and Joseph-form robustness.
//!
//! The consistency test is a linear error-state simulation: the truth error is propagated with
//! a *dense* discretisation written here (Φ = I + F dt + (F dt)²/2, Q_d by the trapezoid) and
//! driven by noise sampled with exactly that Q_d, the measurement is H x + v with v ~ R. The
//! filter must then be consistent: its average NEES over Monte Carlo runs lies inside the 95 %
//! χ² interval. Because the truth path does not use the filter's structured propagation, a
//! mistake there (or in the gain, the Joseph update or the Q_d bookkeeping) shows up as NEES
//! outside the interval; a deliberately over-confident filter is checked to fail.

use ldvnav_nav::attitude::{Euler, euler_to_dcm};
use ldvnav_nav::earth::{self, Geodetic};
use ldvnav_nav::kf::{
    self, Kf, KfConfig, N, StateMatrix, StateVector, VelocityModel, idx, noise_input, noise_psd,
    system_matrix, velocity_measurement,
};
use ldvnav_nav::state::NavState;
use nalgebra::{Cholesky, Matrix3, SMatrix, SVector, UnitQuaternion, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// Wilson–Hilferty approximation of the χ² quantile for `dof` degrees of freedom at the normal
/// quantile `z` (relative error ≲ 1e-4 for the hundreds of degrees of freedom used here).
fn chi2_quantile(dof: f64, z: f64) -> f64 {
    let a = 2.0 / (9.0 * dof);
    dof * (1.0 - a + z * a.sqrt()).powi(3)
}

const Z975: f64 = 1.959_963_985;

fn randn<const M: usize>(rng: &mut ChaCha8Rng) -> SVector<f64, M> {
    SVector::<f64, M>::from_fn(|_, _| StandardNormal.sample(rng))
}

/// One epoch of a car drive: state, attitude, specific force.
#[derive(Clone, Copy)]
struct Epoch {
    nav: NavState,
    c_nb: Matrix3<f64>,
    f_n: Vector3<f64>,
    v_b: Vector3<f64>,
}

/// A drive that excites the states: accelerate, cruise, 90° turns both ways, a grade, a stop.
fn trajectory(dt: f64, steps: usize) -> Vec<Epoch> {
    let mut out = Vec::with_capacity(steps);
    let mut pos = Geodetic::from_deg(28.2, 112.9, 50.0);
    let (mut yaw, mut speed) = (0.3f64, 0.0f64);
    for k in 0..steps {
        let t = k as f64 * dt;
        let phase = t % 120.0;
        // Speed profile: 0–10 s accelerate at 1.5 m/s², cruise, brake 100–110 s, stand 10 s.
        let accel = if phase < 10.0 {
            1.5
        } else if (100.0..110.0).contains(&phase) {
            -1.5
        } else {
            0.0
        };
        let yaw_rate = if (30.0..40.0).contains(&phase) {
            0.157
        } else if (60.0..70.0).contains(&phase) {
            -0.157
        } else {
            0.0
        };
        let pitch = if (40.0..60.0).contains(&phase) {
            0.03
        } else {
            0.0
        } - 0.0035 * accel;
        let c_nb = euler_to_dcm(&Euler {
            pitch_rad: pitch,
            roll_rad: 0.02 * (0.7 * t).sin(),
            yaw_rad: yaw,
        });
        let fwd = c_nb * Vector3::new(0.0, 1.0, 0.0);
        let v_n = fwd * speed;
        let turn = Vector3::new(0.0, 0.0, yaw_rate).cross(&v_n);
        let g = earth::normal_gravity(pos.lat_rad, pos.height_m);
        let f_n = fwd * accel + turn + Vector3::new(0.0, 0.0, g);
        let nav = NavState {
            t_ns: (t * 1e9) as u64,
            pos,
            vel_enu: v_n,
            q_nb: UnitQuaternion::from_matrix(&c_nb),
        };
        out.push(Epoch {
            nav,
            c_nb,
            f_n,
            v_b: c_nb.transpose() * v_n,
        });
        speed = (speed + accel * dt).max(0.0);
        yaw += yaw_rate * dt;
        let rate = earth::geodetic_rate(&pos, &v_n);
        pos.lat_rad += rate.x * dt;
        pos.lon_rad += rate.y * dt;
        pos.height_m += rate.z * dt;
    }
    out
}

/// Dense reference discretisation, eq (26): Φ and a square-root-free sampler of Q_d.
struct DenseStep {
    phi: StateMatrix,
    /// Q_d = (Φ Gq Gqᵀ Φᵀ + Gq Gqᵀ) dt/2 with Gq = G √Q, sampled as
    /// √(dt/2) (Φ Gq n₁ + Gq n₂).
    gq: SMatrix<f64, N, 12>,
    dt: f64,
}

impl DenseStep {
    fn new(e: &Epoch, cfg: &KfConfig, dt: f64) -> Self {
        let f = system_matrix(&e.nav, &e.c_nb, &e.f_n) * dt;
        let phi = StateMatrix::identity() + f + f * f * 0.5;
        let q = noise_psd(cfg).map(f64::sqrt);
        let gq = noise_input(&e.c_nb) * SMatrix::<f64, 12, 12>::from_diagonal(&q);
        Self { phi, gq, dt }
    }

    fn sample(&self, rng: &mut ChaCha8Rng) -> StateVector {
        let s = (0.5 * self.dt).sqrt();
        (self.phi * (self.gq * randn::<12>(rng)) + self.gq * randn::<12>(rng)) * s
    }
}

/// NEES eᵀ P⁻¹ e, computed on the correlation matrix (P spans ~30 orders of magnitude).
fn nees(e: &StateVector, p: &StateMatrix) -> f64 {
    let d = p.diagonal().map(|v| 1.0 / v.sqrt());
    let corr = StateMatrix::from_fn(|i, j| p[(i, j)] * d[i] * d[j]);
    let en = e.component_mul(&d);
    match Cholesky::new(corr) {
        Some(c) => en.dot(&c.solve(&en)),
        None => f64::INFINITY,
    }
}

struct McResult {
    mean_nees: f64,
    frac_epochs_inside: f64,
    mean_nis: f64,
    /// Mean of e_φU² / P_φUφU (heading alone, χ²(1) per sample).
    mean_heading_nees: f64,
    bounds: (f64, f64),
    nis_bounds: (f64, f64),
}

/// Monte Carlo of the linear error-state system. The measurement is generated with `truth`'s H
/// and processed with `filter`'s; `r_scale_filter` < 1 makes the filter over-confident
/// (negative control).
fn monte_carlo(
    runs: usize,
    r_scale_filter: f64,
    truth: VelocityModel,
    filter: VelocityModel,
) -> McResult {
    let dt = 0.05; // predict at 20 Hz ...
    let upd_every = 2; // ... update at 10 Hz
    let steps = 240 * 20; // 240 s: two cycles of the drive
    let traj = trajectory(dt, steps);
    let mut cfg = KfConfig::replica();
    cfg.velocity_model = filter;
    // Larger bias walks than the RLG spec so that bias states move within the 240 s window.
    cfg.gyro_bias_rw_rad_per_s_per_sqrt_s = Vector3::repeat(1e-8);
    cfg.accel_bias_rw_m_per_s2_per_sqrt_s = Vector3::repeat(1e-6);
    let dense: Vec<DenseStep> = traj.iter().map(|e| DenseStep::new(e, &cfg, dt)).collect();
    let r_b = Matrix3::from_diagonal(&Vector3::new(0.008, 0.007, 0.008).map(|s| s * s));

    let sample_every = 20; // NEES epochs once per second
    let n_epochs = steps / sample_every;
    let mut nees_sum = vec![0.0; n_epochs];
    let (mut nis_sum, mut nis_n) = (0.0, 0usize);
    let mut head_sum = 0.0;
    let mut rng = ChaCha8Rng::seed_from_u64(20_180_101);
    for _ in 0..runs {
        let mut kf = Kf::new(cfg, &traj[0].nav.pos).expect("config");
        let p0_sqrt = kf.p0().diagonal().map(f64::sqrt);
        let mut x_true: StateVector = p0_sqrt.component_mul(&randn::<N>(&mut rng));
        for (k, e) in traj.iter().enumerate() {
            x_true = dense[k].phi * x_true + dense[k].sample(&mut rng);
            kf.predict(&e.nav, &e.c_nb, &e.f_n, dt).expect("predict");
            if k % upd_every == 0 {
                let (_, h_t) = velocity_measurement(truth, &e.nav.vel_enu, &e.c_nb, &e.v_b);
                let (_, h) = velocity_measurement(filter, &e.nav.vel_enu, &e.c_nb, &e.v_b);
                let r_n = e.c_nb * r_b * e.c_nb.transpose();
                let v_noise = Cholesky::new(r_n).expect("R").l() * randn::<3>(&mut rng);
                let z = h_t * x_true + v_noise;
                let rep = kf
                    .update(&z, &h, &(r_n * r_scale_filter), None)
                    .expect("update");
                nis_sum += rep.nis;
                nis_n += 1;
            }
            if k % sample_every == sample_every - 1 {
                let e = x_true - kf.x();
                nees_sum[k / sample_every] += nees(&e, kf.p());
                let i = idx::ATT + 2;
                head_sum += e[i] * e[i] / kf.p()[(i, i)];
            }
        }
        assert_eq!(kf.health().resets, 0);
    }
    let r = runs as f64;
    let per_epoch: Vec<f64> = nees_sum.iter().map(|s| s / r).collect();
    let dof = N as f64 * r;
    let bounds = (chi2_quantile(dof, -Z975) / r, chi2_quantile(dof, Z975) / r);
    let inside = per_epoch
        .iter()
        .filter(|v| **v >= bounds.0 && **v <= bounds.1)
        .count();
    // NIS: each epoch's NIS ~ χ²(3); the run-and-time average of nis_n values is bounded by the
    // per-epoch interval with `runs` samples (updates within a run are nearly independent for
    // a consistent filter, but we keep the conservative `runs`-based bound).
    let nis_dof = 3.0 * r;
    McResult {
        mean_nees: per_epoch.iter().sum::<f64>() / n_epochs as f64,
        frac_epochs_inside: inside as f64 / n_epochs as f64,
        mean_nis: nis_sum / nis_n as f64,
        mean_heading_nees: head_sum / (r * n_epochs as f64),
        bounds,
        nis_bounds: (
            chi2_quantile(nis_dof, -Z975) / r,
            chi2_quantile(nis_dof, Z975) / r,
        ),
    }
}

#[test]
fn filter_is_consistent_in_linear_error_state_simulation() {
    // Each H against a truth generated with the same H: the filter machinery must be exactly
    // consistent whichever model is selected.
    for model in [VelocityModel::AttitudeCoupled, VelocityModel::Paper] {
        let runs = 40;
        let m = monte_carlo(runs, 1.0, model, model);
        println!(
            "{model:?}: mean NEES {:.3} (15 states; 95 % bounds for {runs} runs [{:.3}, {:.3}]), \
             {:.1} % of epochs inside; mean NIS {:.3} (bounds [{:.3}, {:.3}]); heading NEES {:.3}",
            m.mean_nees,
            m.bounds.0,
            m.bounds.1,
            100.0 * m.frac_epochs_inside,
            m.mean_nis,
            m.nis_bounds.0,
            m.nis_bounds.1,
            m.mean_heading_nees
        );
        assert!(
            m.mean_nees > m.bounds.0 && m.mean_nees < m.bounds.1,
            "{model:?}: mean NEES {} outside {:?}",
            m.mean_nees,
            m.bounds
        );
        assert!(m.frac_epochs_inside > 0.85, "{}", m.frac_epochs_inside);
        assert!(m.mean_nis > m.nis_bounds.0 && m.mean_nis < m.nis_bounds.1);
    }
}

#[test]
fn overconfident_filter_fails_the_nees_check() {
    // Negative control: tell the filter R is 10× smaller than it is.
    let runs = 20;
    let m = monte_carlo(
        runs,
        0.1,
        VelocityModel::AttitudeCoupled,
        VelocityModel::AttitudeCoupled,
    );
    println!(
        "over-confident (R/10): mean NEES {:.2} vs upper bound {:.2}; mean NIS {:.2}",
        m.mean_nees, m.bounds.1, m.mean_nis
    );
    assert!(m.mean_nees > m.bounds.1);
    assert!(m.mean_nis > m.nis_bounds.1);
}

#[test]
fn joseph_update_keeps_p_symmetric_positive_definite() {
    // 10⁵ random updates built to break the conventional (I − KH) P form: H mixes all states in
    // units of their current σ (so no state hides behind the others' scale), measurement noise
    // down to 1e-6 σ (R ≪ H P Hᵀ, where the subtraction cancels), occasional exact single-state
    // measurements (R = 1e-20 σ², below the f64 resolution of H P Hᵀ: the conventional form
    // then subtracts P from itself), only rare predictions to refill P.
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let traj = trajectory(0.05, 400);
    let mut kf = Kf::new(KfConfig::replica(), &traj[0].nav.pos).expect("config");
    let mut min_eig = f64::INFINITY;
    let mut max_asym: f64 = 0.0;
    let mut chol_fail = 0;
    for k in 0..100_000usize {
        let e = &traj[k % traj.len()];
        if k % 50 == 0 {
            kf.predict(&e.nav, &e.c_nb, &e.f_n, 0.05).expect("predict");
        }
        let sd = kf.p().diagonal().map(f64::sqrt);
        let u: f64 = StandardNormal.sample(&mut rng);
        let rel = 10f64.powf(-6.0 + 3.0 * u.abs().min(2.0));
        if k % 7 == 0 {
            // Exact scalar measurement of one state.
            let col = (k / 7) % N;
            let mut h = SMatrix::<f64, 1, N>::zeros();
            h[(0, col)] = 1.0 / sd[col];
            let r = SMatrix::<f64, 1, 1>::new(if k % 14 == 0 { 1e-20 } else { 1e-12 });
            kf.update(&SVector::<f64, 1>::new(0.0), &h, &r, None)
                .expect("scalar update");
        } else {
            let h = SMatrix::<f64, 3, N>::from_fn(|_, j| {
                let g: f64 = StandardNormal.sample(&mut rng);
                g / sd[j]
            });
            let a: Matrix3<f64> = Matrix3::from_fn(|_, _| StandardNormal.sample(&mut rng));
            let r = (a * a.transpose() + Matrix3::identity()) * (rel * rel);
            let z = randn::<3>(&mut rng) * rel;
            kf.update(&z, &h, &r, None).expect("update");
        }
        let p = kf.p();
        max_asym = max_asym.max((p - p.transpose()).abs().max());
        let d = p.diagonal().map(|v| 1.0 / v.sqrt());
        let corr = StateMatrix::from_fn(|i, j| p[(i, j)] * d[i] * d[j]);
        if Cholesky::new(corr).is_none() {
            chol_fail += 1;
        }
        if k % 100 == 0 {
            min_eig = min_eig.min(corr.symmetric_eigenvalues().min());
        }
    }
    let h = kf.health();
    println!(
        "Joseph 1e5 updates: max |P−Pᵀ| = {max_asym:e}, Cholesky failures {chol_fail}, \
         min eigenvalue of correlation {min_eig:.3e}, repairs {}, resets {}",
        h.repairs, h.resets
    );
    assert_eq!(max_asym, 0.0);
    assert_eq!(chol_fail, 0);
    assert_eq!(h.repairs + h.resets, 0, "Joseph form must not need repairs");
    assert!(min_eig > 0.0);
}

#[test]
fn predict_structured_matches_dense_reference() {
    // The filter's block propagation against Φ P Φᵀ + Q_d formed densely, over one 0.05 s step
    // with a turning, accelerating vehicle and a fully populated P.
    let traj = trajectory(0.05, 800);
    let e = &traj[700];
    let cfg = KfConfig::replica();
    let mut kf = Kf::new(cfg, &e.nav.pos).expect("config");
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let a = StateMatrix::from_fn(|_, _| StandardNormal.sample(&mut rng));
    let s = kf.p0().diagonal().map(f64::sqrt);
    let p = StateMatrix::from_diagonal(&s)
        * (a * a.transpose() + StateMatrix::identity() * 15.0)
        * StateMatrix::from_diagonal(&s);
    kf.set_p(&p);
    kf.predict(&e.nav, &e.c_nb, &e.f_n, 0.05).expect("predict");
    let d = DenseStep::new(e, &cfg, 0.05);
    let gqg = d.gq * d.gq.transpose();
    let reference = d.phi * p * d.phi.transpose() + (d.phi * gqg * d.phi.transpose() + gqg) * 0.025;
    let mut worst: f64 = 0.0;
    for i in 0..N {
        for j in 0..N {
            let scale = (reference[(i, i)] * reference[(j, j)]).sqrt();
            worst = worst.max((kf.p()[(i, j)] - reference[(i, j)]).abs() / scale);
        }
    }
    println!("structured vs dense predict: worst normalised difference {worst:.2e}");
    assert!(worst < 1e-12, "{worst}");
}

#[test]
fn paper_h_is_inconsistent_when_the_measurement_is_attitude_coupled() {
    // Physics of the default. Rotating the LDV velocity with the estimated attitude makes the
    // real measurement z = δv − [v^n×] φ. For straight-line acceleration the INS velocity error
    // from a heading error is δv = −φ × v, so z ≈ 0: heading is (correctly) hard to observe.
    // The paper's H = [0 I 0] instead reads that δv as pure velocity error and "learns" heading
    // from it, becoming over-confident. Truth generated with the coupled measurement, filtered
    // with the paper's H, must therefore fail the NEES test, with the heading term far off.
    let runs = 20;
    let m = monte_carlo(
        runs,
        1.0,
        VelocityModel::AttitudeCoupled,
        VelocityModel::Paper,
    );
    println!(
        "truth coupled, filter Paper: mean NEES {:.2} (upper bound {:.2}); heading NEES {:.1} \
         (should be ≈ 1); mean NIS {:.2}",
        m.mean_nees, m.bounds.1, m.mean_heading_nees, m.mean_nis
    );
    assert!(m.mean_nees > m.bounds.1);
    assert!(m.mean_heading_nees > 3.0);
    let _ = kf::MAX_PREDICT_S;
}
