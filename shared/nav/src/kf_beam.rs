//! Beam-level LDV/SINS filter with online LDV calibration, per-beam fault detection and
//! exclusion, a zero-lateral-velocity pseudo-measurement, zero-velocity updates at stops and
//! optional GNSS aiding. Beyond the paper, which fuses the 2-D velocity of eq (4)–(5) and
//! calibrates the LDV offline (eq 28–29).
//!
//! # State (21)
//! The 15 states of eq (25) ([`crate::kf::idx`]), then [`aug`]:
//! - δk: error of the estimated LDV scale factor k (a beam reports f = (1 + k) f_true);
//! - δθ_m, δψ_m: errors of the estimated pitch and heading mounting angles of the LDV in the
//!   IMU frame (C_l^b = R_z(ψ_m) R_x(θ_m) R_y(γ_m), `ldv::mounting_dcm`);
//! - μ = [m_xz, m_yz, s_z]: the gyro triad's yaw-rate coupling (`kf`'s module documentation),
//!   the two non-orthogonality terms that put the rate about body z into the x and y gyros and
//!   the z scale factor, random constants with the sheet's σ. A car turns about z: unmodelled,
//!   5″ of m_xz tilt the platform by 5″ per radian turned, several times the filter's tilt σ
//!   after a junction (the NEES test in tests/tests/beam.rs). The other six triad errors
//!   multiply pitch and roll rates, which average out on a road, and stay unmodelled.
//!
//! The LDV calibration states are constants driven by a small random walk. The roll mounting γ_m is *not*
//! estimated: it turns the beams' plane about the forward axis, along which the car moves, so
//! it changes neither beam's projection nor the lateral velocity to first order. Nothing
//! observes it; it stays at its configured (calibrated or zero) value.
//!
//! # One scale factor, not one per beam
//! The replica draws an independent 0.2 % scale error per beam, but for motion along the LDV's
//! forward axis a scale *difference* d = (k_fwd − k_bwd)/2 changes the forward beam by
//! +d v cos α and the backward one by −d v cos α, exactly what a mounting pitch change of
//! d / tan α does (±v sin α δθ). The two separate only through the vertical velocity of the LDV
//! frame times d — tens of µm/s, far below the beam noise — so two per-beam scale states plus
//! the pitch would leave one direction unobservable. The filter therefore estimates the common
//! scale (k_fwd + k_bwd)/2 and an *effective* beam-plane pitch θ_m + (k_fwd − k_bwd)/(2 tan α),
//! which predicts both beams, one at a time as well, to first order exactly (a single beam
//! keeps working in a dropout of the other).
//!
//! # Measurements, each a scalar
//! - Beam i (valid, not excluded): ũ_i = f_i λ/2, the velocity along its sensitivity vector
//!   e_i (`ldv`, eq 2–3), predicted as û_i = (1 + k̂) e_iᵀ Ĉ_b^l (Ĉ_n^b v̂^n + ω̂_nb^b × l^b): the
//!   lever arm l^b from the IMU to the beams' crossing point is compensated in the model. The
//!   innovation is û − ũ (estimate minus measurement, as eq 27), H from [`beam_row`].
//! - Zero lateral velocity: the car does not slide sideways at the IMU (the simulator's
//!   no-side-slip point), so (Ĉ_b^l Ĉ_n^b v̂^n)_x = 0 with the configured σ. It is what makes
//!   the heading mounting observable (the beams see nothing lateral).
//! - Zero velocity at stops (the beams go invalid after a slow valid sample): v̂^n = 0 (σ > 0).
//! - GNSS position and velocity of an antenna at its own lever arm (optional, off by default).
//!
//! # Fault detection and exclusion, per beam
//! A beam's innovation is gated at χ²(1); a beam is *excluded* when it is gated out
//! [`FdeConfig::reject_run_samples`] times in a row, when the mean of its normalised
//! innovations over a sliding window fails a χ²(1) test (a bias too small for the gate), or
//! when it reports the same frequency [`FdeConfig::stuck_samples`] times in a row (a frozen
//! tracker: real Doppler noise is kHz). An excluded beam contributes nothing; it is
//! readmitted after [`FdeConfig::readmit_samples`] consecutive samples that would have passed
//! the gate and are not stuck. The other beam and the lateral constraint keep working
//! meanwhile. Decisions are reported per component in [`BeamReport`].

use nalgebra::{Matrix3, SMatrix, SVector, Vector3};

use crate::attitude::{Euler, skew};
use crate::earth::{self, Geodetic};
use crate::kf::{ErrorStateKf, FilterError, Gate, KfConfig, N, UpdateReport, idx};
use crate::ldv::{Beam, LdvGeometry, lever_arm_velocity, mounting_dcm};
use crate::state::NavState;

/// Number of states of the beam-level filter.
pub const NB: usize = N + 6;

/// Indices of the augmented states.
pub mod aug {
    /// LDV scale-factor error δk (fraction).
    pub const SCALE: usize = 15;
    /// Mounting pitch error δθ_m [rad].
    pub const MOUNT_PITCH: usize = 16;
    /// Mounting heading (yaw) error δψ_m [rad].
    pub const MOUNT_HEADING: usize = 17;
    /// First yaw-rate coupling state, m_xz [rad]; then m_yz [rad] and the z gyro scale
    /// factor s_z [-] (`kf`'s module documentation).
    pub const GYRO_Z_COUPLING: usize = 18;
}

/// Components of one LDV epoch, in the order of [`BeamReport::components`].
pub mod component {
    /// Forward beam.
    pub const FWD: usize = 0;
    /// Backward beam.
    pub const BWD: usize = 1;
    /// Zero lateral velocity.
    pub const LATERAL: usize = 2;
    /// Zero velocity at a stop.
    pub const ZUPT: usize = 3;
}

/// Fault detection and exclusion settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FdeConfig {
    /// Gate on one beam's y²/S (χ²(1); 15.14 is the 99.99 % quantile).
    pub gate_nis: f64,
    /// Consecutive gate rejections that exclude a beam.
    pub reject_run_samples: u32,
    /// Length of the sliding window of normalised innovations.
    pub window_samples: usize,
    /// Threshold on (Σ r)² / n over the window (χ²(1) under no fault).
    pub window_nis: f64,
    /// Identical consecutive frequencies that mean a stuck beam.
    pub stuck_samples: u32,
    /// Consecutive clean samples that readmit an excluded beam.
    pub readmit_samples: u32,
}

impl Default for FdeConfig {
    /// Gates at 99.99 % (a false alarm per beam every ~100 s at 100 Hz is then one rejected
    /// sample, not an exclusion: that needs a run of 5); 0.5 s windows; readmission after 1 s.
    fn default() -> Self {
        Self {
            gate_nis: 15.14,
            reject_run_samples: 5,
            window_samples: 50,
            window_nis: 15.14,
            stuck_samples: 3,
            readmit_samples: 100,
        }
    }
}

/// Configuration of the beam-level filter, SI units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BeamConfig {
    /// The 15-state part (IMU spec, initial navigation sigmas).
    pub kf: KfConfig,
    /// Optical geometry.
    pub geometry: LdvGeometry,
    /// IMU → beam crossing point, body frame [m].
    pub lever_arm_b_m: Vector3<f64>,
    /// Per-beam noise relative to the beam's own speed (1σ), [forward, backward].
    pub noise_rel: [f64; 2],
    /// Unmodelled noise added to each beam [m/s].
    pub beam_noise_floor_m_per_s: f64,
    /// σ of the zero-lateral-velocity pseudo-measurement [m/s] (≤ 0: not used).
    pub lateral_sigma_m_per_s: f64,
    /// σ of the zero-velocity update at stops [m/s] (≤ 0: not used).
    pub zupt_sigma_m_per_s: f64,
    /// Initial scale estimate k̂ (f = (1 + k) f_true) and its 1σ.
    pub scale0: f64,
    /// See `scale0`.
    pub scale_sigma0: f64,
    /// Initial mounting estimate (pitch, roll, yaw); roll stays fixed.
    pub mounting0: Euler,
    /// Initial 1σ of the mounting pitch and heading [rad].
    pub mount_sigma0_rad: [f64; 2],
    /// Random walk of the scale [1/√s].
    pub scale_rw_per_sqrt_s: f64,
    /// Random walk of the mounting angles [rad/√s].
    pub mount_rw_rad_per_sqrt_s: f64,
    /// 1σ of the gyro non-orthogonality terms m_xz, m_yz [rad] (the sheet's).
    pub gyro_nonorthogonality_sigma_rad: f64,
    /// 1σ of the z gyro scale factor [-] (the sheet's).
    pub gyro_scale_sigma: f64,
    /// Fault detection and exclusion.
    pub fde: FdeConfig,
}

/// What happened to one measurement component.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Decision {
    /// Not offered (beam invalid, pseudo-measurement not applicable).
    #[default]
    Absent,
    /// Used in the update.
    Accepted,
    /// Gated out this epoch.
    Rejected,
    /// Beam excluded by fault detection.
    Excluded,
}

/// One component of an epoch's report.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ComponentReport {
    /// Innovation y (m/s).
    pub innovation: f64,
    /// √S.
    pub std: f64,
    /// Decision.
    pub decision: Decision,
}

/// Why a beam is excluded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fault {
    /// Gated out too many times in a row.
    Innovation,
    /// Mean innovation over the window failed the χ² test (a bias).
    Bias,
    /// The same frequency repeated (a stuck tracker).
    Stuck,
}

/// What one LDV epoch did.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct BeamReport {
    /// Per [`component`].
    pub components: [ComponentReport; 4],
    /// Sum of the accepted components' y²/S.
    pub nis: f64,
    /// Beams excluded after this epoch, and why.
    pub excluded: [Option<Fault>; 2],
    /// A beam was newly excluded at this epoch.
    pub newly_excluded: [bool; 2],
    /// The covariance needed a repair.
    pub covariance_repaired: bool,
    /// The correction fed back into the navigation state (error-state vector, [`NB`]).
    pub correction: [f64; NB],
}

#[derive(Debug, Clone, Default)]
struct BeamHealth {
    rejected_run: u32,
    window: std::collections::VecDeque<f64>,
    window_sum: f64,
    last_f_hz: Option<f64>,
    same_run: u32,
    excluded: Option<Fault>,
    clean_run: u32,
}

impl BeamHealth {
    fn push_window(&mut self, r: f64, len: usize) -> f64 {
        self.window.push_back(r);
        self.window_sum += r;
        while self.window.len() > len {
            self.window_sum -= self.window.pop_front().unwrap_or(0.0);
        }
        let n = self.window.len() as f64;
        if self.window.len() < len {
            0.0
        } else {
            self.window_sum * self.window_sum / n
        }
    }

    fn clear_window(&mut self) {
        self.window.clear();
        self.window_sum = 0.0;
    }
}

/// An antenna fix for [`BeamFilter::update_gnss`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GnssFix {
    /// Antenna position.
    pub pos: Geodetic,
    /// Antenna velocity ENU [m/s] (`None`: position only).
    pub vel_enu: Option<Vector3<f64>>,
    /// Position 1σ E, N, U [m].
    pub pos_std_m: Vector3<f64>,
    /// Velocity 1σ [m/s].
    pub vel_std_m_per_s: f64,
}

/// The beam-level filter: 21-state error-state filter plus the LDV parameter estimates.
#[derive(Debug, Clone)]
pub struct BeamFilter {
    cfg: BeamConfig,
    kf: ErrorStateKf<NB>,
    scale: f64,
    mounting: Euler,
    health: [BeamHealth; 2],
    both_out_run: u32,
    common_run: u32,
}

/// One offered beam of an epoch: frequency, raw residual (predicted − measured), H, variance.
struct Offered {
    f: f64,
    y: f64,
    h: SMatrix<f64, 1, NB>,
    var: f64,
}

/// How the beams of one epoch are gated.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum GateMode {
    /// Each beam on its own.
    PerBeam,
    /// Both failed the gate together: skip both, blame neither.
    Hold,
    /// Both have failed together for a while: update ungated.
    Force,
}

/// Row of H (1 × 18) for a velocity component along `e_l` in the LDV frame at the IMU point
/// (`lever_b` = None) or at the beams' point, times `gain` (1 + k̂ for a beam, 1 for the lateral
/// constraint); `scale_col` is e_lᵀ v^l for a beam (its dependence on k), 0 otherwise.
///
/// Derivatives (errors are estimate − truth): Ĉ_n^b = C_n^b (I + [φ×]) gives −Ĉ_n^b [v^n×] for
/// φ; ω̂ = ω + ε gives −[l×] for the gyro bias; C_l^b(ψ + δψ) = [ẑ×] C_l^b δψ + C_l^b and
/// C_l^b(θ + δθ) = [(R_z(ψ) x̂)×] C_l^b δθ + C_l^b give −Ĉ_b^l [a×] v^b for the mounting.
#[allow(clippy::too_many_arguments)]
pub fn l_frame_row(
    e_l: &Vector3<f64>,
    gain: f64,
    c_nb: &Matrix3<f64>,
    v_n: &Vector3<f64>,
    v_b: &Vector3<f64>,
    mounting: &Euler,
    lever_b: Option<&Vector3<f64>>,
    scale_col: f64,
) -> SMatrix<f64, 1, NB> {
    let c_lb = mounting_dcm(mounting);
    let c_bl = c_lb.transpose();
    let el_bl = e_l.transpose() * c_bl * gain;
    let el_bln = el_bl * c_nb.transpose();
    let mut h = SMatrix::<f64, 1, NB>::zeros();
    h.fixed_view_mut::<1, 3>(0, idx::VEL).copy_from(&el_bln);
    h.fixed_view_mut::<1, 3>(0, idx::ATT)
        .copy_from(&(-el_bln * skew(v_n)));
    if let Some(l) = lever_b {
        h.fixed_view_mut::<1, 3>(0, idx::GYRO_BIAS)
            .copy_from(&(-el_bl * skew(l)));
    }
    h[aug::SCALE] = scale_col;
    let (sy, cy) = mounting.yaw_rad.sin_cos();
    let pitch_axis = Vector3::new(cy, sy, 0.0);
    h[aug::MOUNT_PITCH] = -(el_bl * pitch_axis.cross(v_b))[0];
    h[aug::MOUNT_HEADING] = -(el_bl * Vector3::z().cross(v_b))[0];
    h
}

/// Predicted velocity along beam `beam` and its H row, for the nominal state, body rate ω_nb^b
/// (bias-corrected), scale and mounting estimates. The LDV point moves at
/// C_n^b v^n + ω_nb × l^b (`ldv::lever_arm_velocity`).
#[allow(clippy::too_many_arguments)]
pub fn beam_row(
    geometry: &LdvGeometry,
    beam: Beam,
    c_nb: &Matrix3<f64>,
    v_n: &Vector3<f64>,
    omega_nb_b: &Vector3<f64>,
    lever_b: &Vector3<f64>,
    scale: f64,
    mounting: &Euler,
) -> (f64, SMatrix<f64, 1, NB>) {
    let e = geometry.sensitivity(beam);
    let v_b = c_nb.transpose() * v_n + lever_arm_velocity(omega_nb_b, lever_b);
    let v_l = mounting_dcm(mounting).transpose() * v_b;
    let along = e.dot(&v_l);
    let h = l_frame_row(
        &e,
        1.0 + scale,
        c_nb,
        v_n,
        &v_b,
        mounting,
        Some(lever_b),
        along,
    );
    ((1.0 + scale) * along, h)
}

/// Number of states of the velocity filter with the LDV's installation errors (modes
/// `ldv2d` and `ldv1d` without an offline calibration): the 15 of eq (25), then δk, δθ_m, δψ_m at the
/// [`aug`] indices of the beam-level filter.
pub const NL: usize = N + 3;

/// Predicted LDV-frame velocity of modes `ldv2d` and `ldv1d` (x lateral, y forward, z up)
/// and its H (3 × [`NB`]; the yaw-rate coupling columns are zero), for the nominal state,
/// body rate ω_nb^b (bias-corrected), scale and mounting estimates; `measured` names the
/// LDV-frame axes the beams give (`ldv::MEASURED_AXES_2D`, `ldv::MEASURED_AXES_1D`).
///
/// A measured axis is what eq (4)–(5) (or eq 6) make of the beams: the velocity of the beams'
/// point, (1 + k̂) Ĉ_b^l (Ĉ_n^b v̂^n + ω̂_nb^b × l^b), as for a beam. An unmeasured one is no
/// measurement but the mode's assumption about the IMU point (`ldv::imu_body_velocity`: no
/// side slip, and in 1-D no vertical motion), (Ĉ_b^l Ĉ_n^b v̂^n)_axis, unscaled, as the
/// beam-level filter's lateral constraint. With the installation errors as states this is
/// eq (27) in the LDV frame: the residual a mounting heading leaves in the lateral velocity
/// (v δψ_m), a mounting pitch in the vertical one (v δθ_m) and a scale error in the forward
/// one (v δk) are no longer attitude errors.
pub fn ldv_frame_rows(
    c_nb: &Matrix3<f64>,
    v_n: &Vector3<f64>,
    omega_nb_b: &Vector3<f64>,
    lever_b: &Vector3<f64>,
    scale: f64,
    mounting: &Euler,
    measured: [bool; 3],
) -> (Vector3<f64>, SMatrix<f64, 3, NB>) {
    let c_lb = mounting_dcm(mounting).transpose();
    let v_b0 = c_nb.transpose() * v_n;
    let v_pt = v_b0 + lever_arm_velocity(omega_nb_b, lever_b);
    let (u_pt, u_imu) = (c_lb * v_pt, c_lb * v_b0);
    let mut pred = Vector3::zeros();
    let mut h = SMatrix::<f64, 3, NB>::zeros();
    for (axis, &m) in measured.iter().enumerate() {
        let e = Vector3::ith(axis, 1.0);
        let row = if m {
            pred[axis] = (1.0 + scale) * u_pt[axis];
            l_frame_row(
                &e,
                1.0 + scale,
                c_nb,
                v_n,
                &v_pt,
                mounting,
                Some(lever_b),
                u_pt[axis],
            )
        } else {
            pred[axis] = u_imu[axis];
            l_frame_row(&e, 1.0, c_nb, v_n, &v_b0, mounting, None, 0.0)
        };
        h.set_row(axis, &row);
    }
    (pred, h)
}

impl BeamFilter {
    /// A filter at `pos` with P₀ from `cfg` (the 15-state part as `Kf::new`).
    pub fn new(cfg: BeamConfig, pos: &Geodetic) -> Result<Self, FilterError> {
        let checks = [
            ("scale sigma", cfg.scale_sigma0),
            ("mounting pitch sigma", cfg.mount_sigma0_rad[0]),
            ("mounting heading sigma", cfg.mount_sigma0_rad[1]),
            ("scale walk", cfg.scale_rw_per_sqrt_s),
            ("mounting walk", cfg.mount_rw_rad_per_sqrt_s),
            ("beam noise floor", cfg.beam_noise_floor_m_per_s),
            (
                "gyro non-orthogonality sigma",
                cfg.gyro_nonorthogonality_sigma_rad,
            ),
            ("gyro scale sigma", cfg.gyro_scale_sigma),
        ];
        for (what, v) in checks {
            if !(v.is_finite() && v >= 0.0) {
                return Err(FilterError::Config(format!(
                    "{what} must be finite and >= 0, got {v}"
                )));
            }
        }
        if !(cfg.fde.gate_nis > 0.0 && cfg.fde.window_nis > 0.0 && cfg.fde.window_samples > 0) {
            return Err(FilterError::Config(
                "fault detection thresholds and window must be > 0".into(),
            ));
        }
        let kf = ErrorStateKf::<NB>::augmented(
            cfg.kf,
            pos,
            &[
                cfg.scale_sigma0,
                cfg.mount_sigma0_rad[0],
                cfg.mount_sigma0_rad[1],
                cfg.gyro_nonorthogonality_sigma_rad,
                cfg.gyro_nonorthogonality_sigma_rad,
                cfg.gyro_scale_sigma,
            ],
            &[
                cfg.scale_rw_per_sqrt_s,
                cfg.mount_rw_rad_per_sqrt_s,
                cfg.mount_rw_rad_per_sqrt_s,
                0.0,
                0.0,
                0.0,
            ],
        )?
        .with_gyro_z_coupling(aug::GYRO_Z_COUPLING)?;
        Ok(Self {
            scale: cfg.scale0,
            mounting: cfg.mounting0,
            cfg,
            kf,
            health: Default::default(),
            both_out_run: 0,
            common_run: 0,
        })
    }

    /// The underlying error-state filter (prediction, biases, covariance, smoothing).
    pub fn kf(&self) -> &ErrorStateKf<NB> {
        &self.kf
    }

    /// Mutable access to the error-state filter (prediction, smoothing marks).
    pub fn kf_mut(&mut self) -> &mut ErrorStateKf<NB> {
        &mut self.kf
    }

    /// The configuration.
    pub fn config(&self) -> &BeamConfig {
        &self.cfg
    }

    /// Estimated LDV scale k (a beam reports (1 + k) × the true frequency).
    pub fn scale(&self) -> f64 {
        self.scale
    }

    /// Estimated mounting (pitch and yaw estimated, roll as configured).
    pub fn mounting(&self) -> Euler {
        self.mounting
    }

    /// 1σ of [k, θ_m, ψ_m].
    pub fn calibration_sigmas(&self) -> [f64; 3] {
        let p = self.kf.p();
        [aug::SCALE, aug::MOUNT_PITCH, aug::MOUNT_HEADING].map(|i| p[(i, i)].max(0.0).sqrt())
    }

    /// Fault state of each beam.
    pub fn excluded(&self) -> [Option<Fault>; 2] {
        [self.health[0].excluded, self.health[1].excluded]
    }

    /// Applies the filter's correction to `state`, its bias estimates and its LDV parameter
    /// estimates, and zeroes the error state. Returns the correction.
    pub fn feedback(&mut self, state: &mut NavState) -> SVector<f64, NB> {
        let x = self.kf.feedback(state);
        self.scale -= x[aug::SCALE];
        self.mounting.pitch_rad -= x[aug::MOUNT_PITCH];
        self.mounting.yaw_rad -= x[aug::MOUNT_HEADING];
        x
    }

    /// Scalar update with the raw residual z = predicted − measured; the filter forms the
    /// innovation z − H x with this epoch's earlier updates in x (sequential scalar updates of
    /// independent components equal the joint one).
    fn scalar(
        &mut self,
        z: f64,
        h: &SMatrix<f64, 1, NB>,
        var: f64,
    ) -> Result<UpdateReport<1>, FilterError> {
        self.kf.update(
            &SVector::<f64, 1>::new(z),
            h,
            &SMatrix::<f64, 1, 1>::new(var),
            None,
        )
    }

    /// The LDV epoch: per-beam updates (`f_hz[i]` = `None` when beam i is invalid), the
    /// lateral constraint, a ZUPT when `standstill`, then feedback into `state`.
    /// `omega_ib_b` is the gyro rate at the epoch (bias not yet removed).
    pub fn update_ldv(
        &mut self,
        state: &mut NavState,
        omega_ib_b: &Vector3<f64>,
        f_hz: [Option<f64>; 2],
        standstill: bool,
    ) -> Result<BeamReport, FilterError> {
        let st = *state;
        let c_nb = st.q_nb.to_rotation_matrix().into_inner();
        let w_nb = crate::kf::omega_nb_body(
            &self.kf.compensated_rate(omega_ib_b),
            &c_nb,
            &st.pos,
            &st.vel_enu,
        );
        let mut rep = BeamReport::default();
        if standstill {
            if self.cfg.zupt_sigma_m_per_s > 0.0 {
                let mut h = SMatrix::<f64, 3, NB>::zeros();
                h.fixed_view_mut::<3, 3>(0, idx::VEL)
                    .copy_from(&Matrix3::identity());
                let r = Matrix3::from_diagonal_element(self.cfg.zupt_sigma_m_per_s.powi(2));
                let u = self.kf.update(&st.vel_enu, &h, &r, None)?;
                let c = &mut rep.components[component::ZUPT];
                c.innovation = u.innovation.norm();
                c.std = u.s_diag.max().sqrt();
                c.decision = Decision::Accepted;
                rep.nis += u.nis;
                rep.covariance_repaired |= u.covariance_repaired;
            }
        } else {
            if self.cfg.lateral_sigma_m_per_s > 0.0 {
                let v_b0 = c_nb.transpose() * st.vel_enu;
                let e = Vector3::x();
                let y = (mounting_dcm(&self.mounting).transpose() * v_b0).x;
                let h = l_frame_row(
                    &e,
                    1.0,
                    &c_nb,
                    &st.vel_enu,
                    &v_b0,
                    &self.mounting,
                    None,
                    0.0,
                );
                let u = self.scalar(y, &h, self.cfg.lateral_sigma_m_per_s.powi(2))?;
                rep.components[component::LATERAL] = ComponentReport {
                    innovation: u.innovation[0],
                    std: u.s_diag[0].sqrt(),
                    decision: Decision::Accepted,
                };
                rep.nis += u.nis;
                rep.covariance_repaired |= u.covariance_repaired;
            }
            // Both beams' models and gate tests first, against the state before either update.
            let mut offered: [Option<Offered>; 2] = [None, None];
            let mut gated = [false; 2];
            for (i, beam) in [Beam::Forward, Beam::Backward].into_iter().enumerate() {
                let Some(f) = f_hz[i] else {
                    self.health[i].last_f_hz = None;
                    self.health[i].same_run = 0;
                    continue;
                };
                let u_meas = self.cfg.geometry.beam_velocity(f);
                let (u_pred, h) = beam_row(
                    &self.cfg.geometry,
                    beam,
                    &c_nb,
                    &st.vel_enu,
                    &w_nb,
                    &self.cfg.lever_arm_b_m,
                    self.scale,
                    &self.mounting,
                );
                let var = (self.cfg.noise_rel[i] * u_meas.abs()).powi(2)
                    + self.cfg.beam_noise_floor_m_per_s.powi(2);
                let y = u_pred - u_meas;
                let y_now = y - (h * self.kf.x())[0];
                let s = (h * self.kf.p() * h.transpose())[0] + var;
                gated[i] = y_now * y_now > self.cfg.fde.gate_nis * s;
                offered[i] = Some(Offered { f, y, h, var });
            }
            // Both beams failing together is the filter being off (a poor alignment, a long
            // coast), not two faults at once: neither is blamed, and if it persists the updates
            // are applied ungated so that the filter recovers.
            let common = offered.iter().all(|o| o.is_some())
                && gated.iter().all(|g| *g)
                && self.health.iter().all(|h| h.excluded.is_none());
            self.common_run = if common { self.common_run + 1 } else { 0 };
            let mode = if !common {
                GateMode::PerBeam
            } else if self.common_run >= self.cfg.fde.reject_run_samples {
                GateMode::Force
            } else {
                GateMode::Hold
            };
            for (i, o) in offered.iter().enumerate() {
                let Some(o) = o else {
                    continue;
                };
                let (c, newly) = self.beam_update(i, o.f, o.y, &o.h, o.var, mode)?;
                rep.components[i] = c;
                rep.newly_excluded[i] = newly;
                if c.decision == Decision::Accepted {
                    rep.nis += c.innovation.powi(2) / c.std.powi(2);
                }
            }
        }
        // Both beams excluded is more likely the filter being wrong than two faults at once:
        // after the readmission time with both offered, start them afresh (the gate and the
        // bias test then decide again).
        let both_out = self.health.iter().all(|h| h.excluded.is_some());
        let both_offered = f_hz.iter().all(|f| f.is_some());
        if both_out && both_offered {
            if self.health.iter().all(|h| h.clean_run == 0) {
                self.both_out_run += 1;
            }
            if self.both_out_run >= self.cfg.fde.readmit_samples {
                for h in &mut self.health {
                    *h = BeamHealth::default();
                }
                self.both_out_run = 0;
            }
        } else {
            self.both_out_run = 0;
        }
        rep.excluded = self.excluded();
        let x = self.feedback(state);
        rep.correction.copy_from_slice(x.as_slice());
        Ok(rep)
    }

    /// One beam through fault detection and, if clean, the update.
    fn beam_update(
        &mut self,
        i: usize,
        f_hz: f64,
        y: f64,
        h: &SMatrix<f64, 1, NB>,
        var: f64,
        mode: GateMode,
    ) -> Result<(ComponentReport, bool), FilterError> {
        let fde = self.cfg.fde;
        // Innovation against the current estimate (x from this epoch's earlier updates).
        let y_now = y - (h * self.kf.x())[0];
        let s = (h * self.kf.p() * h.transpose())[0] + var;
        if !(s.is_finite() && s > 0.0) {
            return Err(FilterError::SingularInnovation);
        }
        let r = y_now / s.sqrt();
        let hl = &mut self.health[i];
        // Real Doppler noise is ~10 kHz: an exactly repeated frequency is a frozen tracker.
        hl.same_run = if hl.last_f_hz == Some(f_hz) {
            hl.same_run + 1
        } else {
            0
        };
        hl.last_f_hz = Some(f_hz);
        let stuck = hl.same_run + 1 >= fde.stuck_samples;
        let gated = r * r > fde.gate_nis;
        let mut report = ComponentReport {
            innovation: y_now,
            std: s.sqrt(),
            decision: Decision::Rejected,
        };
        if hl.excluded.is_some() {
            // Readmission: a run of samples that would pass the gate, not stuck, and a window
            // whose mean passes the bias test (a small bias passes the gate sample by sample).
            let window_stat = hl.push_window(r, fde.window_samples);
            let window_full = hl.window.len() >= fde.window_samples;
            hl.clean_run = if gated || stuck { 0 } else { hl.clean_run + 1 };
            if hl.clean_run >= fde.readmit_samples && window_full && window_stat <= fde.window_nis {
                hl.excluded = None;
                hl.rejected_run = 0;
                hl.clear_window();
            } else {
                report.decision = Decision::Excluded;
                return Ok((report, false));
            }
        }
        if gated && mode != GateMode::PerBeam && !stuck {
            // Common mode: not this beam's fault. Hold this epoch, or force the update.
            if mode == GateMode::Force {
                let u = self.scalar(y, h, var)?;
                if u.applied {
                    report.decision = Decision::Accepted;
                }
            }
            return Ok((report, false));
        }
        let window_stat = if gated {
            0.0
        } else {
            hl.push_window(r, fde.window_samples)
        };
        hl.rejected_run = if gated { hl.rejected_run + 1 } else { 0 };
        let fault = if stuck {
            Some(Fault::Stuck)
        } else if hl.rejected_run >= fde.reject_run_samples {
            Some(Fault::Innovation)
        } else if window_stat > fde.window_nis {
            Some(Fault::Bias)
        } else {
            None
        };
        if let Some(f) = fault {
            hl.excluded = Some(f);
            hl.clean_run = 0;
            hl.clear_window();
            report.decision = Decision::Excluded;
            return Ok((report, true));
        }
        if gated {
            return Ok((report, false));
        }
        let u = self.scalar(y, h, var)?;
        report.decision = if u.applied {
            Decision::Accepted
        } else {
            Decision::Rejected
        };
        Ok((report, false))
    }

    /// GNSS antenna fix: position (and velocity) of the antenna at `lever_b` (IMU → antenna,
    /// body frame [m]), with `omega_ib_b` the gyro rate for the velocity's lever-arm term.
    /// Gated at χ²(M) 99.9 % when `gate` is set. Feeds back into `state`.
    pub fn update_gnss(
        &mut self,
        state: &mut NavState,
        fix: &GnssFix,
        lever_b: &Vector3<f64>,
        omega_ib_b: &Vector3<f64>,
        gate: bool,
    ) -> Result<bool, FilterError> {
        let st = *state;
        let c_nb = st.q_nb.to_rotation_matrix().into_inner();
        let (rm, rn) = earth::radii(st.pos.lat_rad);
        let (rmh, rnh_cos) = (
            rm + st.pos.height_m,
            (rn + st.pos.height_m) * st.pos.lat_rad.cos(),
        );
        let arm_n = c_nb * lever_b;
        // Predicted antenna minus fix, ENU metres: the IMU position error plus Ĉ l's attitude
        // error ([(Ĉ l)×] φ, from Ĉ = (I − [φ×]) C).
        let d = earth::geodetic_to_enu(&st.pos, &fix.pos) + arm_n;
        let mut h = SMatrix::<f64, 3, NB>::zeros();
        h[(0, idx::LON)] = rnh_cos;
        h[(1, idx::LAT)] = rmh;
        h[(2, idx::HGT)] = 1.0;
        h.fixed_view_mut::<3, 3>(0, idx::ATT)
            .copy_from(&skew(&arm_n));
        let r = Matrix3::from_diagonal(&fix.pos_std_m.component_mul(&fix.pos_std_m));
        let g = gate.then(|| Gate::p999(3)).flatten();
        let mut ok = self.kf.update(&d, &h, &r, g.as_ref())?.applied;
        if let Some(v_fix) = fix.vel_enu {
            let w_nb = crate::kf::omega_nb_body(
                &self.kf.compensated_rate(omega_ib_b),
                &c_nb,
                &st.pos,
                &st.vel_enu,
            );
            let arm_v = c_nb * lever_arm_velocity(&w_nb, lever_b);
            let dv = st.vel_enu + arm_v - v_fix;
            let mut hv = SMatrix::<f64, 3, NB>::zeros();
            hv.fixed_view_mut::<3, 3>(0, idx::VEL)
                .copy_from(&Matrix3::identity());
            hv.fixed_view_mut::<3, 3>(0, idx::ATT)
                .copy_from(&skew(&arm_v));
            let rv = Matrix3::from_diagonal_element(fix.vel_std_m_per_s.powi(2));
            ok |= self.kf.update(&dv, &hv, &rv, g.as_ref())?.applied;
        }
        self.feedback(state);
        Ok(ok)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::attitude::{euler_to_dcm, rotvec_to_quat};

    /// The attitude, velocity, body rate and mounting of the truth with the error state `x`
    /// applied (errors are estimate − truth; Ĉ_n^b = C_n^b (I + [φ×])).
    fn perturbed(
        x: &SVector<f64, NB>,
        c_true: &Matrix3<f64>,
        v_n: &Vector3<f64>,
        w: &Vector3<f64>,
        mount: &Euler,
    ) -> (Matrix3<f64>, Vector3<f64>, Vector3<f64>, Euler) {
        let phi = Vector3::new(x[0], x[1], x[2]);
        let c = rotvec_to_quat(&-phi).to_rotation_matrix().into_inner() * c_true;
        let m = Euler {
            pitch_rad: mount.pitch_rad + x[aug::MOUNT_PITCH],
            yaw_rad: mount.yaw_rad + x[aug::MOUNT_HEADING],
            ..*mount
        };
        (
            c,
            v_n + Vector3::new(x[3], x[4], x[5]),
            w + Vector3::new(x[9], x[10], x[11]),
            m,
        )
    }

    /// H of a beam and of the lateral constraint against central differences of the full
    /// nonlinear prediction, state by state (errors = estimate − truth).
    #[test]
    fn beam_and_lateral_rows_match_numerical_jacobian() {
        let g = LdvGeometry::paper();
        let c_true = euler_to_dcm(&Euler {
            pitch_rad: 0.03,
            roll_rad: -0.02,
            yaw_rad: 2.2,
        });
        let v_n = Vector3::new(-9.0, 12.0, 0.3);
        let w = Vector3::new(0.05, -0.03, 0.2);
        let lever = Vector3::new(0.1, -1.2, -0.4);
        let k = 0.0017;
        let mount = Euler {
            pitch_rad: 0.004,
            roll_rad: 0.002,
            yaw_rad: -0.008,
        };
        // Prediction as a function of an error vector x applied to the truth.
        let predict = |x: &SVector<f64, NB>, beam: Option<Beam>| -> f64 {
            let (c, v, wn, m) = perturbed(x, &c_true, &v_n, &w, &mount);
            match beam {
                Some(b) => beam_row(&g, b, &c, &v, &wn, &lever, k + x[aug::SCALE], &m).0,
                None => (mounting_dcm(&m).transpose() * c.transpose() * v).x,
            }
        };
        let zero = SVector::<f64, NB>::zeros();
        for beam in [Some(Beam::Forward), Some(Beam::Backward), None] {
            let h = match beam {
                Some(b) => beam_row(&g, b, &c_true, &v_n, &w, &lever, k, &mount).1,
                None => {
                    let v_b = c_true.transpose() * v_n;
                    l_frame_row(&Vector3::x(), 1.0, &c_true, &v_n, &v_b, &mount, None, 0.0)
                }
            };
            for j in (0..6).chain(9..12).chain(15..NB) {
                let step = match j {
                    0..=2 => 1e-5,
                    3..=5 => 1e-3,
                    9..=11 => 1e-4,
                    _ => 1e-5,
                };
                let mut x = zero;
                x[j] = step;
                let num = (predict(&x, beam) - predict(&-x, beam)) / (2.0 * step);
                let tol = 1e-6 * num.abs().max(1.0);
                assert!(
                    (num - h[j]).abs() < tol,
                    "{beam:?} state {j}: numeric {num} vs H {}",
                    h[j]
                );
            }
        }
    }

    /// The rows of modes `ldv2d` and `ldv1d` with installation states against central
    /// differences.
    #[test]
    fn ldv_frame_rows_match_numerical_jacobian() {
        for measured in [crate::ldv::MEASURED_AXES_2D, crate::ldv::MEASURED_AXES_1D] {
            ldv_frame_rows_against_differences(measured);
        }
    }

    fn ldv_frame_rows_against_differences(measured: [bool; 3]) {
        let c_true = euler_to_dcm(&Euler {
            pitch_rad: -0.02,
            roll_rad: 0.03,
            yaw_rad: -1.1,
        });
        let v_n = Vector3::new(7.0, -11.0, -0.4);
        let w = Vector3::new(-0.04, 0.02, -0.3);
        let lever = Vector3::new(0.05, -1.2, -0.4);
        let k = -0.0021;
        let mount = Euler {
            pitch_rad: -0.003,
            roll_rad: 0.001,
            yaw_rad: 0.006,
        };
        let predict = |x: &SVector<f64, NB>| -> Vector3<f64> {
            let (c, v, wn, m) = perturbed(x, &c_true, &v_n, &w, &mount);
            ldv_frame_rows(&c, &v, &wn, &lever, k + x[aug::SCALE], &m, measured).0
        };
        let (u0, h) = ldv_frame_rows(&c_true, &v_n, &w, &lever, k, &mount, measured);
        // The prediction itself: measured axes at the beams' point and scaled, the others at
        // the IMU.
        let c_lb = mounting_dcm(&mount).transpose();
        let at_pt = c_lb * (c_true.transpose() * v_n + w.cross(&lever)) * (1.0 + k);
        let at_imu = c_lb * c_true.transpose() * v_n;
        for axis in 0..3 {
            let want = if measured[axis] {
                at_pt[axis]
            } else {
                at_imu[axis]
            };
            assert!((u0[axis] - want).abs() < 1e-12, "axis {axis}");
        }
        for j in (0..6).chain(9..12).chain(15..18) {
            let step = match j {
                0..=2 => 1e-5,
                3..=5 => 1e-3,
                9..=11 => 1e-4,
                _ => 1e-5,
            };
            let mut x = SVector::<f64, NB>::zeros();
            x[j] = step;
            let num = (predict(&x) - predict(&-x)) / (2.0 * step);
            for r in 0..3 {
                let tol = 1e-6 * num[r].abs().max(1.0);
                assert!(
                    (num[r] - h[(r, j)]).abs() < tol,
                    "{measured:?} row {r} state {j}: numeric {} vs H {}",
                    num[r],
                    h[(r, j)]
                );
            }
        }
        // Nothing else moves it: position, accelerometer bias and the coupling columns are 0.
        for j in (6..9).chain(12..15).chain(18..NB) {
            assert_eq!(h.column(j).norm(), 0.0, "state {j}");
        }
    }

    /// The effective-pitch argument of the module docs: with per-beam scale errors k_f ≠ k_b
    /// and forward motion, one common scale and a pitch shifted by (k_f − k_b)/(2 tan α)
    /// predict *each* beam to first order.
    #[test]
    fn scale_difference_is_an_effective_pitch() {
        let g = LdvGeometry::paper();
        let (kf, kb) = (0.0031, -0.0007);
        let mount = Euler {
            pitch_rad: 0.005,
            roll_rad: 0.0,
            yaw_rad: 0.0,
        };
        let c = Matrix3::identity();
        let v_n = mounting_dcm(&mount) * Vector3::new(0.0, 15.0, 0.0);
        let z = Vector3::zeros();
        let truth = |b: Beam, k: f64| beam_row(&g, b, &c, &v_n, &z, &z, k, &mount).0;
        let eff = Euler {
            pitch_rad: mount.pitch_rad + (kf - kb) / (2.0 * g.inclination_rad.tan()),
            ..mount
        };
        let common = 0.5 * (kf + kb);
        let model = |b: Beam| beam_row(&g, b, &c, &v_n, &z, &z, common, &eff).0;
        for (b, k) in [(Beam::Forward, kf), (Beam::Backward, kb)] {
            let rel = (model(b) - truth(b, k)) / truth(b, k);
            assert!(rel.abs() < 1e-5, "{b:?}: relative misfit {rel}");
        }
        // A pitch of the same size without the sign flip would be 1e-3 off.
        let wrong = Euler {
            pitch_rad: mount.pitch_rad - (kf - kb) / (2.0 * g.inclination_rad.tan()),
            ..mount
        };
        let bad = beam_row(&g, Beam::Forward, &c, &v_n, &z, &z, common, &wrong).0;
        assert!(((bad - truth(Beam::Forward, kf)) / bad).abs() > 1e-3);
    }
}
