//! Loosely coupled GNSS/INS: a 25-state error-state Kalman filter without any LDV.
//!
//! # State
//! x = [φ (3), δv (3), δL δλ δh, ε (3), ∇ (3), δs_g (3), δs_a (3), δm_xz, δm_yz, δθ_v, δψ_v]: the
//! 15 states of eq (25) (`kf`, same order, units and "estimate minus truth" signs) followed by
//! the residual gyro and accelerometer scale factors per body axis [-], the two gyro
//! non-orthogonality terms that put the rate about body z into the x and y gyros [rad], and the
//! IMU's mounting in the vehicle, pitch and yaw [rad], which only the vehicle constraint sees. The
//! IMU is modelled as ω̃ = (I + diag s_g + M) ω + b_g, M with m_xz and m_yz in its third column
//! (a car turns about z: the other terms of the triad multiply pitch and roll rates that average
//! out), and f̃ = (I + diag s_a) f + b_a; the compensated outputs
//! ω̂ = (ω̃ − b̂_g − M̂ ω̃) ⊘ (1 + ŝ_g) then carry ε + diag(ω) δs_g + δM ω, so beyond eq (26)
//! the attitude rows get −Ĉ_b^n diag(ω̂) in the scale columns and −ω̂_z Ĉ_b^n's first two columns
//! in the non-orthogonality columns, and the velocity rows Ĉ_b^n diag(f̂) in the accelerometer
//! scale columns. A sheet that gives no σ for them leaves those states at zero variance: they
//! never move, and the filter is the 15-state one.
//!
//! # Model
//! F is eq (26)'s (`kf::system_matrix`) with the scale columns; the scale factors are random
//! walks. Prediction accumulates IMU steps (time-averaged Ĉ_b^n, f^n, ω^b, f^b) and propagates
//! them in one step with Φ = I + F dt + (F dt)²/2 and the trapezoid Q_d, as `kf` does.
//!
//! # Measurement
//! GNSS antenna position, and velocity when the receiver gives it, at the antenna lever arm
//! l^b: z_r = r̂_IMU + Ĉ l − r_GNSS (ENU metres) with H = [[(Ĉ l)×] 0 D_r 0 …] and
//! z_v = v̂ + Ĉ (ω_nb × l) − v_GNSS with H = [[(Ĉ(ω_nb × l))×] I 0 …], one joint update,
//! Joseph form, χ² gated (`kf::chi2_999`).
//!
//! # Vehicle constraint
//! A car's wheels neither slide sideways nor leave the road: at the vehicle point (the rear
//! axle's centre, `point_lever_b` from the IMU) the velocity in the vehicle frame has no lateral
//! and no vertical component. That is a measurement of zero, as the LDV's unmeasured axes are
//! (`kf_beam::l_frame_row`, the vehicle frame in the LDV frame's place: z = Ĉ_b^vᵀ … (Ĉ_n^b
//! v̂^n + ω̂_nb^b × l^b) along x and z, with Ĉ_b^v the estimated mounting). Between fixes and through
//! GNSS outages it holds the heading and the velocity direction to the road, which position
//! fixes alone do only once the vehicle turns. The mounting states take what the IMU's yaw and
//! pitch in the car leave in those components (v δψ_v, v δθ_v), so a misaligned IMU is not read
//! as a heading or pitch error. Applied where the vehicle moves (slow, the components are
//! noise-sized anyway), χ² gated, never forced: a skid simply breaks it for a while.

use nalgebra::{Cholesky, Matrix3, SMatrix, SVector, Vector3};

use crate::attitude::{Euler, skew};
use crate::earth::{self, Geodetic};
use crate::kf::{self, FilterError, KfConfig, chi2_999, idx};
use crate::kf_beam::{GnssFix, aug, l_frame_row};
use crate::ldv::{lever_arm_velocity, mounting_dcm};
use crate::state::{Increment, NavState};

/// Number of states.
pub const NG: usize = 25;
/// First gyro scale-factor state.
pub const GYRO_SCALE: usize = 15;
/// First accelerometer scale-factor state.
pub const ACCEL_SCALE: usize = 18;
/// Gyro non-orthogonality m_xz, then m_yz.
pub const GYRO_NONORTH: usize = 21;
/// The IMU's mounting in the vehicle: pitch δθ_v, then yaw δψ_v (the vehicle constraint's).
pub const VEHICLE_MOUNT: usize = 23;
/// Longest accumulated prediction before it is propagated [s]: `kf::MAX_PENDING_S`. The scale
/// coupling changes with the rate in turns, but the vehicle constraint (5 Hz) flushes the
/// prediction at its own pace there, so the averaged F stays representative.
pub const MAX_PENDING_S: f64 = 0.2;
/// Consecutive gated-out fixes after which the next one is taken anyway: a filter that has
/// drifted beyond its own covariance (a long outage on a poor IMU) must not lock itself out.
pub const MAX_GATED_RUN: u32 = 5;

type Mat = SMatrix<f64, NG, NG>;
type VecNg = SVector<f64, NG>;

/// Configuration, SI.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GnssInsConfig {
    /// IMU noise, bias walks and the initial σ of the first 15 states.
    pub kf: KfConfig,
    /// Initial 1σ gyro scale factor per axis [-] (0: state frozen).
    pub gyro_scale_sigma: f64,
    /// Initial 1σ accelerometer scale factor per axis [-] (0: state frozen).
    pub accel_scale_sigma: f64,
    /// Scale-factor random walk [1/√s] (both sensors; 0 with a zero σ).
    pub scale_rw_per_sqrt_s: f64,
    /// Initial 1σ of the gyro non-orthogonality m_xz, m_yz [rad] (0: states frozen); they
    /// are random constants.
    pub gyro_nonorthogonality_sigma_rad: f64,
    /// Initial 1σ of the IMU's mounting pitch and yaw in the vehicle [rad] (0: states frozen,
    /// the IMU taken as aligned with the vehicle); random constants.
    pub vehicle_mount_sigma_rad: f64,
}

/// What one vehicle-constraint update did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConstraintReport {
    /// Predicted lateral and vertical velocity of the vehicle point (the innovation) [m/s].
    pub innovation: [f64; 2],
    /// Normalised innovation squared.
    pub nis: f64,
    /// Whether it entered the filter (χ² gate).
    pub applied: bool,
}

/// What one GNSS update did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GnssReport {
    /// Innovation: position E, N, U [m], then velocity E, N, U [m/s] (zeros without one).
    pub innovation: [f64; 6],
    /// √S_ii of each component.
    pub innovation_std: [f64; 6],
    /// Components offered (3 or 6).
    pub components: usize,
    /// Normalised innovation squared.
    pub nis: f64,
    /// χ² threshold used.
    pub gate: f64,
    /// Whether the fix entered the filter.
    pub applied: bool,
}

#[derive(Debug, Clone, Copy)]
struct Pending {
    dt_s: f64,
    c_dt: Matrix3<f64>,
    fn_dt: Vector3<f64>,
    w_dt: Vector3<f64>,
    fb_dt: Vector3<f64>,
    v_dt: Vector3<f64>,
    pos: Geodetic,
}

impl Pending {
    fn empty() -> Self {
        Self {
            dt_s: 0.0,
            c_dt: Matrix3::zeros(),
            fn_dt: Vector3::zeros(),
            w_dt: Vector3::zeros(),
            fb_dt: Vector3::zeros(),
            v_dt: Vector3::zeros(),
            pos: Geodetic {
                lat_rad: 0.0,
                lon_rad: 0.0,
                height_m: 0.0,
            },
        }
    }
}

/// The top nine rows of Φ = I + F dt + (F dt)²/2 (`fd` = the top nine rows of F dt): F's rows
/// below the navigation states are zero (biases and scale factors are random walks), so Φ is
/// the identity there and (F dt)² needs only the navigation rows, [A A, A B] for
/// F dt = [A B; 0 0]. The sums run over the same terms in the same order as the dense
/// product's, whose extra terms are exact zeros.
fn transition_top(fd: &SMatrix<f64, 9, NG>) -> SMatrix<f64, 9, NG> {
    let a: SMatrix<f64, 9, 9> = fd.fixed_view::<9, 9>(0, 0).into_owned();
    let mut eye = SMatrix::<f64, 9, NG>::zeros();
    eye.fill_diagonal(1.0);
    (eye + fd) + (a * fd) * 0.5
}

/// M ← Φ M Φᵀ for Φ = [R; 0 I] (`r` its top nine rows), in place: Φ M differs from M in the
/// top rows only (R M), and (Φ M) Φᵀ from Φ M in the left nine columns only ((Φ M) Rᵀ). Of
/// those, the bottom rows M_b Rᵀ are (R M_:,b)ᵀ, the top rows' right columns transposed, term
/// for term, when M's bottom rows are its right columns transposed bit for bit, as the
/// filter's P is (`enforce_health` symmetrises it, and Qc's blocks off the navigation states
/// are diagonal). So the product costs 9 · 23² + 9² · 23 multiply-adds instead of 2 · 23³, each
/// sum over the dense product's terms in its order (the identity part contributes its one
/// element exactly), and the bottom-right block is M's own.
fn propagate(r: &SMatrix<f64, 9, NG>, m: &mut Mat) {
    const NB: usize = NG - 9;
    debug_assert!(
        (9..NG).all(|i| (0..NG).all(|k| m[(i, k)].to_bits() == m[(k, i)].to_bits())),
        "propagate: M's bottom rows are not its right columns transposed"
    );
    let m_ref: &Mat = m;
    let top: SMatrix<f64, 9, NG> = r * m_ref;
    let rt = r.transpose();
    let left_top: SMatrix<f64, 9, 9> = top * rt;
    let left_bottom: SMatrix<f64, NB, 9> = top.fixed_columns::<NB>(9).transpose();
    m.fixed_view_mut::<9, NB>(0, 9)
        .copy_from(&top.fixed_columns::<NB>(9));
    m.fixed_view_mut::<9, 9>(0, 0).copy_from(&left_top);
    m.fixed_view_mut::<NB, 9>(9, 0).copy_from(&left_bottom);
}

/// √max(0, P_ii) of each state.
fn std_devs(p: &Mat) -> VecNg {
    p.diagonal().map(|v| v.max(0.0).sqrt())
}

/// The GNSS/INS filter (see the module documentation).
#[derive(Debug, Clone)]
pub struct GnssInsFilter {
    cfg: GnssInsConfig,
    x: VecNg,
    p: Mat,
    p0: Mat,
    qc_aug: f64,
    gyro_bias: Vector3<f64>,
    accel_bias: Vector3<f64>,
    gyro_scale: Vector3<f64>,
    accel_scale: Vector3<f64>,
    /// Non-orthogonality estimate [m_xz, m_yz, 0]: the third column of M̂.
    gyro_nonorth: Vector3<f64>,
    /// The IMU's mounting in the vehicle (pitch, yaw; roll is not observed): C_v^b.
    vehicle_mount: Euler,
    pending: Pending,
    gated_run: u32,
    repairs: u64,
    last_repaired: bool,
    /// √max(0, P_ii), refreshed wherever P changes (a flush every 0.1 s, a fix, a gap),
    /// so that the σ of each 200 Hz solution does not take 21 square roots.
    sd: VecNg,
}

impl GnssInsFilter {
    /// A filter with P₀ from `cfg` (position σ converted to radians at `pos`), x = 0.
    pub fn new(cfg: GnssInsConfig, pos: &Geodetic) -> Result<Self, FilterError> {
        for (what, v) in [
            ("gyro scale sigma", cfg.gyro_scale_sigma),
            ("accelerometer scale sigma", cfg.accel_scale_sigma),
            ("scale random walk", cfg.scale_rw_per_sqrt_s),
            (
                "gyro non-orthogonality sigma",
                cfg.gyro_nonorthogonality_sigma_rad,
            ),
            ("vehicle mounting sigma", cfg.vehicle_mount_sigma_rad),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(FilterError::Config(format!(
                    "{what} must be finite and >= 0, got {v}"
                )));
            }
        }
        // The 15-state part exactly as `kf` builds it (and validates it).
        let base = kf::Kf::new(cfg.kf, pos)?;
        let mut p0 = Mat::zeros();
        p0.fixed_view_mut::<15, 15>(0, 0).copy_from(base.p0());
        for k in 0..3 {
            p0[(GYRO_SCALE + k, GYRO_SCALE + k)] = cfg.gyro_scale_sigma.powi(2);
            p0[(ACCEL_SCALE + k, ACCEL_SCALE + k)] = cfg.accel_scale_sigma.powi(2);
        }
        for k in 0..2 {
            p0[(GYRO_NONORTH + k, GYRO_NONORTH + k)] = cfg.gyro_nonorthogonality_sigma_rad.powi(2);
            p0[(VEHICLE_MOUNT + k, VEHICLE_MOUNT + k)] = cfg.vehicle_mount_sigma_rad.powi(2);
        }
        Ok(Self {
            cfg,
            x: VecNg::zeros(),
            p: p0,
            p0,
            qc_aug: cfg.scale_rw_per_sqrt_s.powi(2),
            gyro_bias: Vector3::zeros(),
            accel_bias: Vector3::zeros(),
            gyro_scale: Vector3::zeros(),
            accel_scale: Vector3::zeros(),
            gyro_nonorth: Vector3::zeros(),
            vehicle_mount: Euler::default(),
            pending: Pending::empty(),
            gated_run: 0,
            repairs: 0,
            last_repaired: false,
            sd: std_devs(&p0),
        })
    }

    /// The increment with the estimated biases and scale factors removed.
    pub fn compensate(&self, inc: &Increment) -> Increment {
        let one = Vector3::repeat(1.0);
        Increment {
            dtheta: (inc.dtheta - self.gyro_bias * inc.dt_s - self.gyro_nonorth * inc.dtheta.z)
                .component_div(&(one + self.gyro_scale)),
            dv: (inc.dv - self.accel_bias * inc.dt_s).component_div(&(one + self.accel_scale)),
            ..*inc
        }
    }

    /// Adds one mechanized IMU step (`comp` the compensated increment, `state` the state at its
    /// end, `f_n` the specific force in n) to the pending prediction; propagates once the
    /// pending interval reaches [`MAX_PENDING_S`].
    pub fn accumulate(
        &mut self,
        state: &NavState,
        f_n: &Vector3<f64>,
        comp: &Increment,
    ) -> Result<(), FilterError> {
        let dt = comp.dt_s;
        if !(dt.is_finite() && dt > 0.0 && dt <= kf::MAX_PREDICT_S) {
            return Err(FilterError::BadInterval {
                dt_s: dt,
                max_s: kf::MAX_PREDICT_S,
            });
        }
        let finite = [f_n.as_slice(), comp.dtheta.as_slice(), comp.dv.as_slice()]
            .iter()
            .all(|s| s.iter().all(|v| v.is_finite()));
        if !finite {
            return Err(FilterError::NonFinite {
                what: "prediction input (f^n, Δθ, Δv)",
                index: 0,
            });
        }
        let c = state.q_nb.to_rotation_matrix().into_inner();
        let p = &mut self.pending;
        p.dt_s += dt;
        p.c_dt += c * dt;
        p.fn_dt += f_n * dt;
        p.w_dt += comp.dtheta;
        p.fb_dt += comp.dv;
        p.v_dt += state.vel_enu * dt;
        p.pos = state.pos;
        if p.dt_s >= MAX_PENDING_S {
            self.flush();
        }
        Ok(())
    }

    /// Propagates the pending interval, if any.
    pub fn flush(&mut self) {
        let p = self.pending;
        if p.dt_s <= 0.0 {
            return;
        }
        self.pending = Pending::empty();
        let inv = 1.0 / p.dt_s;
        let (c, f_n, w_b, f_b) = (p.c_dt * inv, p.fn_dt * inv, p.w_dt * inv, p.fb_dt * inv);
        let st = NavState {
            t_ns: 0,
            pos: p.pos,
            vel_enu: p.v_dt * inv,
            q_nb: Default::default(),
        };
        // F's top nine rows: the rows below (sensor errors, random walks) are zero.
        let (f11, f12) = kf::nav_blocks(&st.pos, &st.vel_enu, &c, &f_n);
        let mut f = SMatrix::<f64, 9, NG>::zeros();
        f.fixed_view_mut::<9, 9>(0, 0).copy_from(&f11);
        f.fixed_view_mut::<9, 6>(0, 9).copy_from(&f12);
        f.fixed_view_mut::<3, 3>(idx::ATT, GYRO_SCALE)
            .copy_from(&(-c * Matrix3::from_diagonal(&w_b)));
        f.fixed_view_mut::<3, 3>(idx::VEL, ACCEL_SCALE)
            .copy_from(&(c * Matrix3::from_diagonal(&f_b)));
        f.fixed_view_mut::<3, 2>(idx::ATT, GYRO_NONORTH)
            .copy_from(&(c.fixed_columns::<2>(0) * -w_b.z));
        // Qc = G Q Gᵀ of eq (26) (its non-zero blocks) plus the scale-factor walks; the
        // non-orthogonality states are constants. Added to P block by block: the other
        // elements of Qc are zeros.
        let blocks = kf::noise_blocks(&self.cfg.kf, &c);
        let pieces = (p.dt_s / kf::MAX_PREDICT_S).ceil().max(1.0);
        let dt = p.dt_s / pieces;
        let phi_top = transition_top(&(f * dt));
        let h = 0.5 * dt;
        for _ in 0..pieces as usize {
            self.add_noise(&blocks, h);
            propagate(&phi_top, &mut self.p);
            self.add_noise(&blocks, h);
            let x_top = phi_top * self.x;
            self.x.fixed_rows_mut::<9>(0).copy_from(&x_top);
        }
        self.enforce_health();
    }

    /// P += Qc h (trapezoid half of Q_d), Qc's non-zero blocks only.
    fn add_noise(&mut self, blocks: &[Matrix3<f64>; 4], h: f64) {
        for (blk, start) in blocks
            .iter()
            .zip([idx::ATT, idx::VEL, idx::GYRO_BIAS, idx::ACCEL_BIAS])
        {
            for j in 0..3 {
                for i in 0..3 {
                    self.p[(start + i, start + j)] += blk[(i, j)] * h;
                }
            }
        }
        for k in GYRO_SCALE..GYRO_NONORTH {
            if self.p0[(k, k)] > 0.0 {
                self.p[(k, k)] += self.qc_aug * h;
            }
        }
    }

    /// One GNSS fix at the state's instant: joint position (+ velocity) update, gated, then
    /// closed-loop feedback into `state`. `omega_ib_b` is the raw gyro rate for the lever-arm
    /// velocity.
    pub fn update_gnss(
        &mut self,
        state: &mut NavState,
        fix: &GnssFix,
        lever_b: &Vector3<f64>,
        omega_ib_b: &Vector3<f64>,
    ) -> Result<GnssReport, FilterError> {
        let finite = [fix.pos.lat_rad, fix.pos.lon_rad, fix.pos.height_m]
            .iter()
            .chain(fix.pos_std_m.iter())
            .all(|v| v.is_finite());
        if !finite || fix.pos_std_m.iter().any(|s| *s <= 0.0) {
            return Err(FilterError::NonFinite {
                what: "GNSS position or its σ (must be finite, σ > 0)",
                index: 0,
            });
        }
        self.flush();
        let st = *state;
        let c = st.q_nb.to_rotation_matrix().into_inner();
        let (rm, rn) = earth::radii(st.pos.lat_rad);
        let arm_n = c * lever_b;
        let dr = earth::geodetic_to_enu(&st.pos, &fix.pos) + arm_n;
        let mut h = SMatrix::<f64, 6, NG>::zeros();
        h[(0, idx::LON)] = (rn + st.pos.height_m) * st.pos.lat_rad.cos();
        h[(1, idx::LAT)] = rm + st.pos.height_m;
        h[(2, idx::HGT)] = 1.0;
        h.fixed_view_mut::<3, 3>(0, idx::ATT)
            .copy_from(&skew(&arm_n));
        let mut z = SVector::<f64, 6>::zeros();
        z.fixed_rows_mut::<3>(0).copy_from(&dr);
        let mut r = SMatrix::<f64, 6, 6>::zeros();
        for k in 0..3 {
            r[(k, k)] = fix.pos_std_m[k].powi(2);
        }
        let vel = fix
            .vel_enu
            .filter(|v| v.iter().all(|x| x.is_finite()) && fix.vel_std_m_per_s > 0.0);
        let report = if let Some(v_fix) = vel {
            let w_nb = kf::omega_nb_body(
                &((omega_ib_b - self.gyro_bias - self.gyro_nonorth * omega_ib_b.z)
                    .component_div(&(Vector3::repeat(1.0) + self.gyro_scale))),
                &c,
                &st.pos,
                &st.vel_enu,
            );
            let arm_v = c * lever_arm_velocity(&w_nb, lever_b);
            z.fixed_rows_mut::<3>(3)
                .copy_from(&(st.vel_enu + arm_v - v_fix));
            h.fixed_view_mut::<3, 3>(3, idx::VEL)
                .copy_from(&Matrix3::identity());
            h.fixed_view_mut::<3, 3>(3, idx::ATT)
                .copy_from(&skew(&arm_v));
            for k in 3..6 {
                r[(k, k)] = fix.vel_std_m_per_s.powi(2);
            }
            self.update(&z, &h, &r, true)?
        } else {
            let z3: SVector<f64, 3> = z.fixed_rows::<3>(0).into_owned();
            let h3: SMatrix<f64, 3, NG> = h.fixed_rows::<3>(0).into_owned();
            let r3: Matrix3<f64> = r.fixed_view::<3, 3>(0, 0).into_owned();
            self.update(&z3, &h3, &r3, true)?
        };
        if report.applied {
            self.feedback(state);
        }
        Ok(report)
    }

    /// The vehicle constraint at the state's instant (module documentation): zero lateral
    /// and vertical velocity of the vehicle point `point_lever_b` (body, from the IMU [m]),
    /// with 1σ `sigma_m_per_s` (lateral, vertical), gated, then closed-loop feedback into
    /// `state`. `omega_ib_b` is the raw gyro rate, for the lever-arm velocity.
    pub fn update_vehicle_constraint(
        &mut self,
        state: &mut NavState,
        omega_ib_b: &Vector3<f64>,
        point_lever_b: &Vector3<f64>,
        sigma_m_per_s: [f64; 2],
    ) -> Result<ConstraintReport, FilterError> {
        if sigma_m_per_s.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
            return Err(FilterError::Config(format!(
                "vehicle constraint σ must be finite and > 0, got {sigma_m_per_s:?}"
            )));
        }
        self.flush();
        let st = *state;
        let c = st.q_nb.to_rotation_matrix().into_inner();
        let w_nb = kf::omega_nb_body(
            &((omega_ib_b - self.gyro_bias - self.gyro_nonorth * omega_ib_b.z)
                .component_div(&(Vector3::repeat(1.0) + self.gyro_scale))),
            &c,
            &st.pos,
            &st.vel_enu,
        );
        let v_b = c.transpose() * st.vel_enu + lever_arm_velocity(&w_nb, point_lever_b);
        let v_v = mounting_dcm(&self.vehicle_mount).transpose() * v_b;
        let mut z = SVector::<f64, 2>::zeros();
        let mut h = SMatrix::<f64, 2, NG>::zeros();
        for (row, axis) in [0usize, 2].into_iter().enumerate() {
            let e = Vector3::ith(axis, 1.0);
            let full = l_frame_row(
                &e,
                1.0,
                &c,
                &st.vel_enu,
                &v_b,
                &self.vehicle_mount,
                Some(point_lever_b),
                0.0,
            );
            h.fixed_view_mut::<1, 15>(row, 0)
                .copy_from(&full.fixed_columns::<15>(0));
            h[(row, VEHICLE_MOUNT)] = full[aug::MOUNT_PITCH];
            h[(row, VEHICLE_MOUNT + 1)] = full[aug::MOUNT_HEADING];
            z[row] = v_v[axis];
        }
        let r = SMatrix::<f64, 2, 2>::from_diagonal(&SVector::<f64, 2>::new(
            sigma_m_per_s[0].powi(2),
            sigma_m_per_s[1].powi(2),
        ));
        let rep = self.update(&z, &h, &r, false)?;
        if rep.applied {
            self.feedback(state);
        }
        Ok(ConstraintReport {
            innovation: [rep.innovation[0], rep.innovation[1]],
            nis: rep.nis,
            applied: rep.applied,
        })
    }

    /// One joint update, χ² gated. `forced_after_run`: a run of [`MAX_GATED_RUN`] gated-out
    /// updates lets the next one in (the GNSS fixes); otherwise a gated-out one is only skipped.
    fn update<const M: usize>(
        &mut self,
        z: &SVector<f64, M>,
        h: &SMatrix<f64, M, NG>,
        r: &SMatrix<f64, M, M>,
        forced_after_run: bool,
    ) -> Result<GnssReport, FilterError> {
        let y = z - h * self.x;
        let ph: SMatrix<f64, NG, M> = self.p * h.transpose();
        let s = h * ph + r;
        let s = (s + s.transpose()) * 0.5;
        let chol = Cholesky::new(s).ok_or(FilterError::SingularInnovation)?;
        let nis = y.dot(&chol.solve(&y));
        if !nis.is_finite() {
            return Err(FilterError::SingularInnovation);
        }
        let gate = chi2_999(M).unwrap_or(f64::INFINITY);
        let mut rep = GnssReport {
            innovation: [0.0; 6],
            innovation_std: [0.0; 6],
            components: M,
            nis,
            gate,
            applied: false,
        };
        for k in 0..M {
            rep.innovation[k] = y[k];
            rep.innovation_std[k] = s[(k, k)].sqrt();
        }
        if !forced_after_run {
            if nis > gate {
                return Ok(rep);
            }
        } else if nis > gate && self.gated_run < MAX_GATED_RUN {
            self.gated_run += 1;
            return Ok(rep);
        } else {
            self.gated_run = 0;
        }
        let k: SMatrix<f64, NG, M> = chol.solve(&ph.transpose()).transpose();
        // The Joseph form (I − K H) P (I − K H)ᵀ + K R Kᵀ, multiplied out: P − K (P Hᵀ)ᵀ −
        // (P Hᵀ) Kᵀ + K S Kᵀ, the same for any K, in 2 n² m multiply-adds instead of the dense
        // products' 2 n³ (n = 25, m = 2 for the vehicle constraint at 5 Hz: a tenth of the work).
        // The sum of terms of size ‖P‖ loses ε ‖P‖ where the result is small, so a near-exact
        // measurement (R below 10⁻⁶ of its H P Hᵀ: a receiver claiming millimetres against a
        // metre of σ) takes the dense product, as `kf::Kf` always does (its module notes).
        let exact = (0..M).any(|i| r[(i, i)] < 1e-6 * (s[(i, i)] - r[(i, i)]));
        if exact {
            let a = Mat::identity() - k * h;
            self.p = a * self.p * a.transpose() + k * r * k.transpose();
        } else {
            let kp = k * ph.transpose();
            self.p += (k * s) * k.transpose() - kp - kp.transpose();
        }
        self.x += k * y;
        self.enforce_health();
        rep.applied = true;
        Ok(rep)
    }

    /// Closed-loop correction: removes the navigation errors from `state`, adds the sensor
    /// error estimates to the compensation, zeroes x.
    pub fn feedback(&mut self, state: &mut NavState) {
        self.flush();
        let x = self.x;
        kf::correct_state(state, &x);
        self.gyro_bias += x.fixed_rows::<3>(idx::GYRO_BIAS);
        self.accel_bias += x.fixed_rows::<3>(idx::ACCEL_BIAS);
        self.gyro_scale += x.fixed_rows::<3>(GYRO_SCALE);
        self.accel_scale += x.fixed_rows::<3>(ACCEL_SCALE);
        self.gyro_nonorth.x += x[GYRO_NONORTH];
        self.gyro_nonorth.y += x[GYRO_NONORTH + 1];
        // Estimate minus truth, as the beam filter's LDV mounting (`kf_beam`).
        self.vehicle_mount.pitch_rad -= x[VEHICLE_MOUNT];
        self.vehicle_mount.yaw_rad -= x[VEHICLE_MOUNT + 1];
        self.x = VecNg::zeros();
    }

    fn enforce_health(&mut self) {
        self.last_repaired = false;
        // (P + Pᵀ)/2, each pair once (the same numbers as with the transposed copy), in the
        // same pass as the check that every element was finite before it (a P or x that was
        // not is replaced below; the pass has no early exit, so that it vectorises).
        let mut finite = self.x.iter().fold(true, |ok, v| ok & v.is_finite());
        let s = self.p.as_mut_slice();
        for j in 0..NG {
            for i in j..NG {
                let (a, b) = (s[j * NG + i], s[i * NG + j]);
                finite &= a.is_finite() & b.is_finite();
                let m = (a + b) * 0.5;
                s[j * NG + i] = m;
                s[i * NG + j] = m;
            }
        }
        if !finite {
            self.p = self.p0;
            self.x = VecNg::zeros();
            self.repairs += 1;
            self.last_repaired = true;
            self.sd = std_devs(&self.p);
            return;
        }
        for i in 0..NG {
            if self.p[(i, i)] < 0.0 {
                self.p.row_mut(i).fill(0.0);
                self.p.column_mut(i).fill(0.0);
                self.repairs += 1;
                self.last_repaired = true;
            }
        }
        self.sd = std_devs(&self.p);
    }

    /// Sets the attitude error's covariance with the accelerometer bias states for a level
    /// taken from the accelerometers at rest: there the level absorbs the bias, φ = M δ∇ + w
    /// (`m` the map, w independent with the attitude covariance already set), so
    /// P_φφ = M P_∇∇ Mᵀ + P_ww and P_φ∇ = M P_∇∇. The horizontal acceleration error g φ + C ∇
    /// then starts near zero, as it is.
    pub fn correlate_level_with_accel_bias(&mut self, m: &Matrix3<f64>) {
        let pb: Matrix3<f64> = self
            .p
            .fixed_view::<3, 3>(idx::ACCEL_BIAS, idx::ACCEL_BIAS)
            .into_owned();
        let pw: Matrix3<f64> = self.p.fixed_view::<3, 3>(idx::ATT, idx::ATT).into_owned();
        let cross = m * pb;
        self.p
            .fixed_view_mut::<3, 3>(idx::ATT, idx::ATT)
            .copy_from(&(cross * m.transpose() + pw));
        self.p
            .fixed_view_mut::<3, 3>(idx::ATT, idx::ACCEL_BIAS)
            .copy_from(&cross);
        self.p
            .fixed_view_mut::<3, 3>(idx::ACCEL_BIAS, idx::ATT)
            .copy_from(&cross.transpose());
        self.p0 = self.p;
        self.sd = std_devs(&self.p);
    }

    /// Sets the velocity and position errors' covariance with the heading error for a start
    /// whose heading is a rotation of an otherwise accurate IMU path about the vertical (the
    /// position-only start: the fit's rotation turns the path's velocity and its offset from the
    /// fixes' centroid with it): δv = j_v φ_U + w_v and δr = j_r φ_U + w_r (ENU metres, w
    /// independent with the covariance already set), so P becomes A P Aᵀ, A the identity with
    /// j_v and j_r (in the position states' radians) in φ_U's column. The velocity error then
    /// starts as the heading error's, and the filter learns both as one.
    ///
    /// Only `shared_sigma_rad` of the heading's σ is the path's rotation (at most all of it):
    /// φ_U = δα + ε with δα that rotation, shared by v and r, and ε the attitude's own (the gyro
    /// errors over the stretch after the fit), independent. A shared part as large as a
    /// generously inflated heading σ let the first fixes after the start, through the
    /// position's correlation with it, turn the heading by a degree and more. Call it on the
    /// start's covariance, where φ_U is still uncorrelated.
    pub fn correlate_path_with_heading(
        &mut self,
        pos: &Geodetic,
        j_v: &Vector3<f64>,
        j_r: &Vector3<f64>,
        shared_sigma_rad: f64,
    ) {
        let (rm, rn) = earth::radii(pos.lat_rad);
        let psi = idx::ATT + 2;
        // Only the shared part of the heading error moves the velocity and the position: the
        // covariance is built from it, and the attitude's own part added afterwards.
        let shared_var = shared_sigma_rad.powi(2).min(self.p[(psi, psi)]);
        let own_var = self.p[(psi, psi)] - shared_var;
        for k in 0..NG {
            self.p[(psi, k)] = 0.0;
            self.p[(k, psi)] = 0.0;
        }
        self.p[(psi, psi)] = shared_var;
        let mut a = Mat::identity();
        for k in 0..3 {
            a[(idx::VEL + k, psi)] = j_v[k];
        }
        a[(idx::LAT, psi)] = j_r.y / (rm + pos.height_m);
        a[(idx::LON, psi)] = j_r.x / ((rn + pos.height_m) * pos.lat_rad.cos());
        a[(idx::HGT, psi)] = j_r.z;
        self.p = a * self.p * a.transpose();
        self.p[(psi, psi)] += own_var;
        self.p = (self.p + self.p.transpose()) * 0.5;
        self.p0 = self.p;
        self.sd = std_devs(&self.p);
    }

    /// Error-state covariance.
    pub fn p(&self) -> &Mat {
        &self.p
    }

    /// Adds `gap_s` of unmodelled acceleration `accel_sigma` to velocity and position (an IMU
    /// gap bridged at constant velocity).
    pub fn inflate_gap(&mut self, pos: &Geodetic, gap_s: f64, accel_sigma_m_per_s2: f64) {
        self.flush();
        let (rm, rn) = earth::radii(pos.lat_rad);
        let sv = accel_sigma_m_per_s2 * gap_s;
        let sp = 0.5 * accel_sigma_m_per_s2 * gap_s * gap_s;
        for i in 0..3 {
            self.p[(idx::VEL + i, idx::VEL + i)] += sv * sv;
        }
        self.p[(idx::LAT, idx::LAT)] += (sp / (rm + pos.height_m)).powi(2);
        self.p[(idx::LON, idx::LON)] += (sp / ((rn + pos.height_m) * pos.lat_rad.cos())).powi(2);
        self.p[(idx::HGT, idx::HGT)] += sp * sp;
        self.sd = std_devs(&self.p);
    }

    /// 1σ in navigation units at `pos`.
    pub fn sigmas(&self, pos: &Geodetic) -> kf::Sigmas {
        self.sigmas_with(pos, &earth::LatTrig::at(pos.lat_rad))
    }

    /// [`Self::sigmas`] with the latitude's trigonometry and radii at hand (`trig` of
    /// `pos.lat_rad`).
    pub fn sigmas_with(&self, pos: &Geodetic, trig: &earth::LatTrig) -> kf::Sigmas {
        debug_assert!(trig.is_of(pos.lat_rad));
        let d = &self.sd;
        let (rm, rn) = (trig.rm, trig.rn);
        kf::Sigmas {
            att_rad: d.fixed_rows::<3>(idx::ATT).into_owned(),
            vel_m_per_s: d.fixed_rows::<3>(idx::VEL).into_owned(),
            pos_m: Vector3::new(
                d[idx::LON] * (rn + pos.height_m) * trig.cos,
                d[idx::LAT] * (rm + pos.height_m),
                d[idx::HGT],
            ),
            gyro_bias_rad_per_s: d.fixed_rows::<3>(idx::GYRO_BIAS).into_owned(),
            accel_bias_m_per_s2: d.fixed_rows::<3>(idx::ACCEL_BIAS).into_owned(),
        }
    }

    /// Gyro bias estimate, body [rad/s].
    pub fn gyro_bias(&self) -> Vector3<f64> {
        self.gyro_bias
    }
    /// Accelerometer bias estimate, body [m/s²].
    pub fn accel_bias(&self) -> Vector3<f64> {
        self.accel_bias
    }
    /// Gyro scale-factor estimate per axis [-].
    pub fn gyro_scale(&self) -> Vector3<f64> {
        self.gyro_scale
    }
    /// Accelerometer scale-factor estimate per axis [-].
    pub fn accel_scale(&self) -> Vector3<f64> {
        self.accel_scale
    }
    /// Gyro non-orthogonality estimate m_xz, m_yz [rad].
    pub fn gyro_nonorthogonality(&self) -> [f64; 2] {
        [self.gyro_nonorth.x, self.gyro_nonorth.y]
    }
    /// The IMU's estimated mounting in the vehicle: pitch, yaw [rad] (C_v^b's angles).
    pub fn vehicle_mount(&self) -> [f64; 2] {
        [self.vehicle_mount.pitch_rad, self.vehicle_mount.yaw_rad]
    }
    /// Covariance repairs and resets so far.
    pub fn repairs(&self) -> u64 {
        self.repairs
    }
    /// The last step needed a repair.
    pub fn last_step_repaired(&self) -> bool {
        self.last_repaired
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::attitude::{Euler, euler_to_quat};

    fn cfg(scale_sigma: f64) -> GnssInsConfig {
        GnssInsConfig {
            kf: KfConfig::replica(),
            gyro_scale_sigma: scale_sigma,
            accel_scale_sigma: scale_sigma,
            scale_rw_per_sqrt_s: 0.0,
            gyro_nonorthogonality_sigma_rad: 0.0,
            vehicle_mount_sigma_rad: 0.0,
        }
    }

    fn state() -> NavState {
        NavState {
            t_ns: 0,
            pos: Geodetic::from_deg(30.5, 114.3, 20.0),
            vel_enu: Vector3::new(3.0, 9.0, 0.1),
            q_nb: euler_to_quat(&Euler {
                pitch_rad: 0.02,
                roll_rad: -0.01,
                yaw_rad: 0.7,
            }),
        }
    }

    /// The structured Φ and Φ M Φᵀ give the dense products' numbers exactly (`==`, so a zero's
    /// sign aside): the same terms in the same order, the skipped ones exact zeros.
    #[test]
    fn structured_propagation_equals_the_dense_one() {
        let mut seed = 0x2545_f491_4f6c_dd1d_u64;
        let mut next = || {
            seed = seed
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            (seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        // F dt with zero rows below the navigation states; M symmetric with a scale spread
        // like a covariance's.
        let mut fd = Mat::zeros();
        for i in 0..9 {
            for j in 0..NG {
                fd[(i, j)] = next() * 1e-2;
            }
        }
        let g = Mat::from_fn(|i, j| next() * 10f64.powi(-((i + j) as i32 % 7)));
        let m = g * g.transpose();
        let phi = Mat::identity() + fd + fd * fd * 0.5;
        let r = transition_top(&fd.fixed_rows::<9>(0).into_owned());
        assert!(
            r == phi.fixed_rows::<9>(0).into_owned(),
            "top rows of Φ differ"
        );
        assert!(
            phi.fixed_rows::<12>(9).into_owned()
                == Mat::identity().fixed_rows::<12>(9).into_owned()
        );
        let dense = phi * m * phi.transpose();
        let mut structured = m;
        propagate(&r, &mut structured);
        for i in 0..NG {
            for j in 0..NG {
                assert!(
                    structured[(i, j)] == dense[(i, j)],
                    "({i}, {j}): {} against {}",
                    structured[(i, j)],
                    dense[(i, j)]
                );
            }
        }
    }

    /// Qc from its non-zero blocks gives the dense G diag(Q) Gᵀ's numbers (`==`), for an
    /// attitude of no special structure.
    #[test]
    fn noise_blocks_equal_the_dense_g_q_gt() {
        let c = state().q_nb.to_rotation_matrix().into_inner();
        // Per-axis densities of different sizes, so that Ĉ Q Ĉᵀ has no zero element.
        let kcfg = KfConfig {
            arw_rad_per_sqrt_s: Vector3::new(1e-4, 3e-4, 2e-4),
            vrw_m_per_s_per_sqrt_s: Vector3::new(2e-3, 1e-3, 5e-3),
            ..KfConfig::replica()
        };
        let g = kf::noise_input(&c);
        let dense =
            g * SMatrix::<f64, 12, 12>::from_diagonal(&kf::noise_psd(&kcfg)) * g.transpose();
        let mut blocks = SMatrix::<f64, 15, 15>::zeros();
        for (blk, start) in kf::noise_blocks(&kcfg, &c).iter().zip([
            idx::ATT,
            idx::VEL,
            idx::GYRO_BIAS,
            idx::ACCEL_BIAS,
        ]) {
            blocks.fixed_view_mut::<3, 3>(start, start).copy_from(blk);
        }
        assert!(
            dense[(0, 1)] != 0.0 && dense[(3, 5)] != 0.0,
            "blocks must be full"
        );
        assert_eq!(blocks, dense);
    }

    /// The σ of a solution are those of P as it is after every kind of change of P (the
    /// filter keeps their square roots from the last change): a flush, a fix, a gap, the
    /// start-up correlations.
    #[test]
    fn sigmas_follow_every_change_of_p() {
        let st = state();
        let direct = |f: &GnssInsFilter| {
            let d = f.p().diagonal().map(|v| v.max(0.0).sqrt());
            let (rm, rn) = earth::radii(st.pos.lat_rad);
            Vector3::new(
                d[idx::LON] * (rn + st.pos.height_m) * st.pos.lat_rad.cos(),
                d[idx::LAT] * (rm + st.pos.height_m),
                d[idx::HGT],
            )
        };
        let check = |f: &GnssInsFilter, what: &str| {
            let s = f.sigmas(&st.pos);
            let d = f.p().diagonal().map(|v| v.max(0.0).sqrt());
            assert_eq!(s.pos_m, direct(f), "{what}: position σ");
            assert_eq!(
                s.att_rad,
                d.fixed_rows::<3>(idx::ATT).into_owned(),
                "{what}"
            );
            assert_eq!(
                s.accel_bias_m_per_s2,
                d.fixed_rows::<3>(idx::ACCEL_BIAS).into_owned(),
                "{what}"
            );
        };
        let mut f = GnssInsFilter::new(cfg(1e-3), &st.pos).unwrap();
        check(&f, "new");
        f.correlate_level_with_accel_bias(&(Matrix3::identity() * 0.1));
        check(&f, "level correlation");
        f.correlate_path_with_heading(
            &st.pos,
            &Vector3::new(-9.0, 3.0, 0.0),
            &Vector3::new(50.0, -20.0, 0.0),
            f64::INFINITY,
        );
        check(&f, "heading correlation");
        let before = *f.p();
        let inc = Increment {
            t_ns: 5_000_000,
            dt_s: 0.005,
            dtheta: Vector3::new(1e-5, -2e-5, 3e-4),
            dv: Vector3::new(0.001, 0.002, 0.049),
        };
        let f_n = Vector3::new(0.2, 0.4, 9.8);
        for _ in 0..50 {
            f.accumulate(&st, &f_n, &inc).unwrap();
        }
        assert_ne!(*f.p(), before, "no flush happened");
        check(&f, "flush");
        f.inflate_gap(&st.pos, 0.5, 2.0);
        check(&f, "gap");
        let fix = GnssFix {
            pos: Geodetic {
                lat_rad: st.pos.lat_rad + 1e-7,
                ..st.pos
            },
            vel_enu: None,
            pos_std_m: Vector3::new(2.0, 2.0, 4.0),
            vel_std_m_per_s: 0.0,
        };
        let mut s2 = st;
        let rep = f
            .update_gnss(&mut s2, &fix, &Vector3::zeros(), &Vector3::zeros())
            .unwrap();
        assert!(rep.applied);
        check(&f, "fix");
    }

    /// H of the position rows against central differences of the antenna position as a
    /// function of the error state (errors = estimate − truth, φ from Ĉ = (I − [φ×]) C).
    #[test]
    fn position_rows_match_numerical_jacobian() {
        let truth = state();
        let lever = Vector3::new(0.3, -0.5, 1.4);
        let antenna = |x: &VecNg| {
            let mut est = truth;
            est.pos.lat_rad += x[idx::LAT];
            est.pos.lon_rad += x[idx::LON];
            est.pos.height_m += x[idx::HGT];
            let phi = Vector3::new(x[0], x[1], x[2]);
            est.q_nb = crate::attitude::rotvec_to_quat(&-phi) * truth.q_nb;
            earth::geodetic_to_enu(&est.pos, &truth.pos) + est.q_nb * lever
        };
        let mut f = GnssInsFilter::new(cfg(0.0), &truth.pos).unwrap();
        let fix = GnssFix {
            pos: truth.pos,
            vel_enu: None,
            pos_std_m: Vector3::repeat(1.0),
            vel_std_m_per_s: 0.1,
        };
        // The filter's H is reached through its innovation: with x = e_k·δ the innovation
        // changes by H e_k δ; compare with the numerical derivative of the antenna position.
        for k in [0, 1, 2, idx::LAT, idx::LON, idx::HGT] {
            let step = if k < 3 {
                1e-6
            } else if k == idx::HGT {
                1e-3
            } else {
                1e-9
            };
            let mut e = VecNg::zeros();
            e[k] = step;
            let num = (antenna(&e) - antenna(&(-e))) / (2.0 * step);
            f.x = VecNg::zeros();
            let mut s0 = truth;
            let r0 = f
                .update_gnss(&mut s0, &fix, &lever, &Vector3::zeros())
                .unwrap();
            // Restore and repeat with x = e: innovation z − H x drops by H e.
            let mut f2 = GnssInsFilter::new(cfg(0.0), &truth.pos).unwrap();
            f2.x = e;
            let mut s1 = truth;
            let r1 = f2
                .update_gnss(&mut s1, &fix, &lever, &Vector3::zeros())
                .unwrap();
            for i in 0..3 {
                let he = (r0.innovation[i] - r1.innovation[i]) / step;
                assert!(
                    (he - num[i]).abs() <= 1e-4 * num.norm().max(1.0),
                    "state {k} row {i}: H {he} vs numerical {}",
                    num[i]
                );
            }
            f = GnssInsFilter::new(cfg(0.0), &truth.pos).unwrap();
        }
    }

    /// The vehicle constraint's rows (attitude, velocity, the two mounting states) against the
    /// numerical derivative of the vehicle point's lateral and vertical velocity, reached
    /// through the innovation as the position rows are.
    #[test]
    fn vehicle_constraint_rows_match_numerical_jacobian() {
        let truth = state();
        let lever = Vector3::new(0.2, -1.3, -0.4);
        let rate = Vector3::new(0.01, -0.02, 0.3);
        let mut vc_cfg = cfg(0.0);
        vc_cfg.vehicle_mount_sigma_rad = 0.01;
        let vehicle_velocity = |x: &VecNg| {
            let mut est = truth;
            est.vel_enu += Vector3::new(x[idx::VEL], x[idx::VEL + 1], x[idx::VEL + 2]);
            let phi = Vector3::new(x[0], x[1], x[2]);
            est.q_nb = crate::attitude::rotvec_to_quat(&-phi) * truth.q_nb;
            let c = est.q_nb.to_rotation_matrix().into_inner();
            // The lever term's rate at the nominal attitude: H neglects how the attitude turns
            // the Earth and transport rates removed from it (|ω_ie × l| ≈ 1e-4 m/s per rad), as
            // the LDV rows do.
            let c0 = truth.q_nb.to_rotation_matrix().into_inner();
            let w_nb = kf::omega_nb_body(&rate, &c0, &est.pos, &est.vel_enu);
            let v_b = c.transpose() * est.vel_enu + lever_arm_velocity(&w_nb, &lever);
            let mount = Euler {
                pitch_rad: x[VEHICLE_MOUNT],
                roll_rad: 0.0,
                yaw_rad: x[VEHICLE_MOUNT + 1],
            };
            let v_v = mounting_dcm(&mount).transpose() * v_b;
            Vector3::new(v_v.x, v_v.z, 0.0)
        };
        let sigma = [0.1, 0.1];
        for k in [0, 1, 2, 3, 4, 5, VEHICLE_MOUNT, VEHICLE_MOUNT + 1] {
            let step = 1e-6;
            let mut e = VecNg::zeros();
            e[k] = step;
            let num = (vehicle_velocity(&e) - vehicle_velocity(&(-e))) / (2.0 * step);
            let mut f0 = GnssInsFilter::new(vc_cfg, &truth.pos).unwrap();
            let r0 = f0
                .update_vehicle_constraint(&mut truth.clone(), &rate, &lever, sigma)
                .unwrap();
            let mut f1 = GnssInsFilter::new(vc_cfg, &truth.pos).unwrap();
            f1.x = e;
            let r1 = f1
                .update_vehicle_constraint(&mut truth.clone(), &rate, &lever, sigma)
                .unwrap();
            for i in 0..2 {
                let he = (r0.innovation[i] - r1.innovation[i]) / step;
                assert!(
                    (he - num[i]).abs() <= 1e-5 * num.norm().max(1.0),
                    "state {k} row {i}: H {he} vs numerical {}",
                    num[i]
                );
            }
        }
        // What the rows predict is the truth's own side and vertical velocity.
        let r = GnssInsFilter::new(vc_cfg, &truth.pos)
            .unwrap()
            .update_vehicle_constraint(&mut truth.clone(), &rate, &lever, sigma)
            .unwrap();
        let v = vehicle_velocity(&VecNg::zeros());
        assert!((r.innovation[0] - v.x).abs() < 1e-12 && (r.innovation[1] - v.y).abs() < 1e-12);
    }

    /// A mounting yaw of the IMU in the car reads, to the constraint, as side slip
    /// v sin δψ; with the mounting states the filter takes it there, not into the heading,
    /// and converges to the true mounting within its σ.
    #[test]
    fn vehicle_constraint_learns_the_imu_mounting_not_a_heading_error() {
        let mut truth = state();
        let mount_yaw = 0.5f64.to_radians();
        // The car moves along its own forward axis: the IMU, yawed by `mount_yaw` in it, sees
        // the velocity turned the other way.
        let c = truth.q_nb.to_rotation_matrix().into_inner();
        let speed = 15.0;
        let v_vehicle_b = mounting_dcm(&Euler {
            pitch_rad: 0.0,
            roll_rad: 0.0,
            yaw_rad: mount_yaw,
        }) * Vector3::new(0.0, speed, 0.0);
        truth.vel_enu = c * v_vehicle_b;
        let mut vc_cfg = cfg(0.0);
        vc_cfg.vehicle_mount_sigma_rad = 1f64.to_radians();
        let mut f = GnssInsFilter::new(vc_cfg, &truth.pos).unwrap();
        let mut st = truth;
        for _ in 0..50 {
            f.update_vehicle_constraint(&mut st, &Vector3::zeros(), &Vector3::zeros(), [0.1, 0.1])
                .unwrap();
        }
        let [_, yaw] = f.vehicle_mount();
        let sd = f.p()[(VEHICLE_MOUNT + 1, VEHICLE_MOUNT + 1)].sqrt();
        assert!(
            (yaw - mount_yaw).abs() < 3.0 * sd && (yaw - mount_yaw).abs() < 0.3 * mount_yaw,
            "mounting yaw {:.4}° (truth {:.4}°, σ {:.4}°)",
            yaw.to_degrees(),
            mount_yaw.to_degrees(),
            sd.to_degrees()
        );
        // The velocity (and with it the attitude) was left where it was: it is right.
        assert!(
            (st.vel_enu - truth.vel_enu).norm() < 0.05,
            "{:?}",
            st.vel_enu - truth.vel_enu
        );
    }

    /// A residual gyro scale factor is observable through the attitude it builds up in a
    /// turn: F's scale column equals the attitude error a rotation at rate ω and scale δs
    /// leaves, −Ĉ diag(ω) δs per second.
    #[test]
    fn scale_column_drives_attitude_as_a_scaled_rate() {
        let st = state();
        let mut f = GnssInsFilter::new(cfg(1e-3), &st.pos).unwrap();
        let w = Vector3::new(0.0, 0.0, 0.3);
        let comp = Increment {
            t_ns: 5_000_000,
            dt_s: 0.005,
            dtheta: w * 0.005,
            dv: Vector3::new(0.0, 0.0, 9.8 * 0.005),
        };
        f.x[GYRO_SCALE + 2] = 1e-3;
        let f_n = Vector3::new(0.0, 0.0, 9.8);
        for _ in 0..20 {
            f.accumulate(&st, &f_n, &comp).unwrap();
        }
        f.flush();
        let c = st.q_nb.to_rotation_matrix().into_inner();
        let expect = -c * Vector3::new(0.0, 0.0, 0.3e-3) * 0.1;
        let got = Vector3::new(f.x[0], f.x[1], f.x[2]);
        assert!(
            (got - expect).norm() < 0.02 * expect.norm(),
            "{got} vs {expect}"
        );
    }

    /// The update's covariance, multiplied out, against the dense Joseph form it replaces, on a
    /// covariance with correlations everywhere (the start's heading and level couplings and a
    /// second of propagation) and a two-row H over navigation and augmented states.
    #[test]
    fn multiplied_out_joseph_update_equals_the_dense_product() {
        let st = state();
        let mut f = GnssInsFilter::new(cfg(1e-3), &st.pos).unwrap();
        f.correlate_level_with_accel_bias(&(Matrix3::identity() * 0.1));
        f.correlate_path_with_heading(
            &st.pos,
            &Vector3::new(-9.0, 3.0, 0.0),
            &Vector3::new(50.0, -20.0, 0.0),
            f64::INFINITY,
        );
        let comp = Increment {
            t_ns: 5_000_000,
            dt_s: 0.005,
            dtheta: Vector3::new(0.001, -0.002, 0.3 * 0.005),
            dv: Vector3::new(0.1, 0.2, 9.8 * 0.005),
        };
        for _ in 0..200 {
            f.accumulate(&st, &Vector3::new(0.3, 0.1, 9.8), &comp)
                .unwrap();
        }
        f.flush();
        let mut h = SMatrix::<f64, 2, NG>::zeros();
        for j in 0..NG {
            h[(0, j)] = ((j * 7 % 11) as f64 - 5.0) * 0.1;
            h[(1, j)] = ((j * 3 % 5) as f64 - 2.0) * 0.2;
        }
        let r = SMatrix::<f64, 2, 2>::new(0.04, 0.01, 0.01, 0.09);
        let p0 = *f.p();
        let ph = p0 * h.transpose();
        let s = h * ph + r;
        let k = ph * s.try_inverse().unwrap();
        let a = Mat::identity() - k * h;
        let dense = a * p0 * a.transpose() + k * r * k.transpose();
        let z = SVector::<f64, 2>::new(0.01, -0.02);
        let rep = f.update(&z, &h, &r, false).unwrap();
        assert!(rep.applied);
        let scale = dense.abs().max();
        let diff = (f.p() - dense).abs().max();
        assert!(diff <= 1e-12 * scale, "max |ΔP| {diff:e} of {scale:e}");
        // A near-exact measurement: the dense product, its σ left positive.
        let r_exact = SMatrix::<f64, 2, 2>::from_diagonal(&SVector::<f64, 2>::new(1e-14, 1e-14));
        let p1 = *f.p();
        let rep = f.update(&(h * f.x), &h, &r_exact, false).unwrap();
        assert!(rep.applied);
        let hph = h * f.p() * h.transpose();
        assert!(
            hph[(0, 0)] > 0.0
                && hph[(1, 1)] > 0.0
                && hph[(0, 0)] < 1e-6 * (h * p1 * h.transpose())[(0, 0)],
            "{hph}"
        );
    }

    /// The heading correlation is the covariance of δv = j_v φ_U + w_v, δr = j_r φ_U + w_r:
    /// the cross terms are j P_ψψ, the velocity variance j_v² P_ψψ plus its own, and a position
    /// fix that sees the heading's share of the position error moves the heading estimate.
    #[test]
    fn heading_correlation_is_the_rotated_paths_covariance() {
        let st = state();
        let mut f = GnssInsFilter::new(cfg(0.0), &st.pos).unwrap();
        let p_before = *f.p();
        let (j_v, j_r) = (
            Vector3::new(9.0, -3.0, 0.0),
            Vector3::new(400.0, -250.0, 0.0),
        );
        f.correlate_path_with_heading(&st.pos, &j_v, &j_r, f64::INFINITY);
        let p = f.p();
        let psi = idx::ATT + 2;
        let pp = p_before[(psi, psi)];
        let (rm, _) = earth::radii(st.pos.lat_rad);
        for k in 0..3 {
            let v = idx::VEL + k;
            assert!((p[(v, psi)] - j_v[k] * pp).abs() <= 1e-12 * (j_v[k] * pp).abs().max(1e-18));
            let want = j_v[k] * j_v[k] * pp + p_before[(v, v)];
            assert!((p[(v, v)] - want).abs() <= 1e-12 * want);
        }
        let lat = p[(idx::LAT, psi)] * (rm + st.pos.height_m);
        assert!((lat - j_r.y * pp).abs() <= 1e-9 * (j_r.y * pp).abs());
        assert_eq!(p[(psi, psi)], pp);
        // A fix 1 m north of the predicted position: the heading moves by the gain's share of
        // j_r.y's direction (sign of j_r.y · innovation), which an uncorrelated P would not do.
        let mut s1 = st;
        let mut fix_pos = st.pos;
        fix_pos.lat_rad -= 1.0 / (rm + st.pos.height_m);
        let fix = GnssFix {
            pos: fix_pos,
            vel_enu: None,
            pos_std_m: Vector3::repeat(0.5),
            vel_std_m_per_s: 0.1,
        };
        let q0 = s1.q_nb;
        f.update_gnss(&mut s1, &fix, &Vector3::zeros(), &Vector3::zeros())
            .unwrap();
        let turned = (s1.q_nb * q0.inverse()).scaled_axis().z;
        assert!(turned.abs() > 1e-6, "heading unmoved: {turned}");
        // Half the heading σ shared: the cross terms and the velocity's share are a quarter of
        // the full ones, the heading's own variance unchanged.
        let mut g = GnssInsFilter::new(cfg(0.0), &st.pos).unwrap();
        g.correlate_path_with_heading(&st.pos, &j_v, &j_r, 0.5 * pp.sqrt());
        let q = g.p();
        assert!((q[(psi, psi)] - pp).abs() <= 1e-12 * pp);
        for k in 0..3 {
            let v = idx::VEL + k;
            let want = 0.25 * j_v[k] * pp;
            assert!((q[(v, psi)] - want).abs() <= 1e-12 * want.abs().max(1e-18));
            let want = 0.25 * j_v[k] * j_v[k] * pp + p_before[(v, v)];
            assert!((q[(v, v)] - want).abs() <= 1e-12 * want);
        }
    }

    /// A frozen state (σ = 0) never moves, whatever the fix says.
    #[test]
    fn zero_sigma_scale_states_stay_frozen() {
        let mut st = state();
        let mut f = GnssInsFilter::new(cfg(0.0), &st.pos).unwrap();
        let comp = Increment {
            t_ns: 5_000_000,
            dt_s: 0.005,
            dtheta: Vector3::new(0.0, 0.0, 0.3 * 0.005),
            dv: Vector3::new(0.1, 0.2, 9.8 * 0.005),
        };
        for _ in 0..200 {
            f.accumulate(&st, &Vector3::new(0.0, 0.0, 9.8), &comp)
                .unwrap();
        }
        let mut pos = st.pos;
        pos.lat_rad += 1e-6;
        let fix = GnssFix {
            pos,
            vel_enu: Some(st.vel_enu + Vector3::new(0.2, 0.0, 0.0)),
            pos_std_m: Vector3::repeat(2.0),
            vel_std_m_per_s: 0.1,
        };
        f.update_gnss(&mut st, &fix, &Vector3::zeros(), &Vector3::zeros())
            .unwrap();
        assert_eq!(f.gyro_scale(), Vector3::zeros());
        assert_eq!(f.accel_scale(), Vector3::zeros());
    }
}
