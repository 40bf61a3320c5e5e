//! Initial alignment: the paper's LDV-aided in-motion inertial-frame alignment (§1.2.1,
//! eq 8–24) and a stationary analytic coarse alignment for runs that start parked.
//!
//! # Inertial-frame alignment
//! The attitude is split as eq (8), C_b^n(t) = C_e^n(t) C_i^e(t) C_ib0^i C_b^ib0(t):
//! - C_e^n(t): eq (9), the ENU frame at the current position. The paper replaces it with its
//!   value at the start, eq (11); [`AlignModel::Paper`] does the same.
//! - C_i^e(t): eq (10), Earth rotation since t₀. Here the i frame coincides with the
//!   Greenwich-based ECEF frame at t₀ (the paper measures Δλ from λ₀ instead: a constant
//!   rotation about the polar axis that cancels in eq 8).
//! - C_b^ib0(t): the body attitude relative to itself at t₀, integrated from the gyro
//!   increments alone (eq 12); ib0 is inertial, so no Earth-rate or transport-rate term enters.
//! - C_ib0^i: constant and unknown; eq (24) solves it from two epochs.
//!
//! The specific-force equation written in the inertial frame (the exact form behind eq 17) is
//!
//!   C_ib0^i [v̇^ib0 − f^ib0] + ω_ie^i × (C_ib0^i v^ib0) = C_n^i g^n,   v^ib0 = C_b^ib0 v^b,
//!
//! with v^b the LDV ground velocity in the body frame. Integrating from the first LDV epoch
//! t_s ≥ t₀ (eq 20–21), and using ∫C_b^ib0 (ω_ib^b × v^b + v̇^b) dt = C_b^ib0 v^b |_{t_s}^{t}
//! exactly,
//!
//!   V(t) = C_b^ib0(t) v^b(t) − C_b^ib0(t_s) v^b(t_s) − ∫ C_b^ib0 f^b dt,
//!   U(t) = ∫ C_n^i g^n dt            (closed form with eq 11, see [`gravity_integral_origin`]),
//!   C_ib0^i V(t) = U(t)              (eq 22, the paper dropping the ω_ie term, eq 17 → 18).
//!
//! # The neglected ω_ie term and eq (11)
//! Dropping ω_ie^i × C_ib0^i ∫v^ib0 dt leaves, in the integrated equation, an error vector of
//! size ω_ie·D (D the distance driven so far, ≈ 0.2 m/s after 3 km) against |U| ≈ g·t
//! (≈ 2900 m/s after 300 s): it acts like an accelerometer bias of ω_ie × v (≈ 8·10⁻⁵ g at
//! 40 km/h), i.e. a tilt error of order ω_ie·v/g ≈ 0.005° and a much smaller heading error.
//! Eq (11) (n frame frozen at the start) costs more while moving: the local vertical turns by
//! D/R (≈ 0.027° after 3 km), which enters both U and the eq (8) output. [`AlignModel::Refined`]
//! removes both: it dead-reckons the position over the window with the current solution,
//! integrates U with the true C_n^i(t) and local gravity, adds the ω_ie term (it is constant in
//! ib0: ω_ie^ib0 = C_i^ib0 ω_ie^i, so it is known once C_ib0^i is) and iterates.

use std::collections::VecDeque;

use nalgebra::{Matrix3, SMatrix, SVector, UnitQuaternion, Vector3};
use thiserror::Error;

use crate::attitude::{rotvec_to_quat, skew};
use crate::earth::{self, Geodetic, OMEGA_IE_RAD_PER_S};
use crate::state::{Increment, InputError};

/// Which equations the alignment solves.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum AlignModel {
    /// Exactly the paper: eq (11) for C_e^n, closed-form U (eq 19), ω_ie × v neglected (eq 18).
    #[default]
    Paper,
    /// Paper solution refined by iteration: dead-reckoned position in C_e^n(t) and U(t), local
    /// gravity, and the ω_ie^ib0 × v^ib0 term of eq (17) restored.
    Refined,
}

/// Alignment configuration (SI units).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AlignConfig {
    /// Alignment window length [s], measured from t₀.
    pub window_s: f64,
    /// t_k1 as a fraction of the window, in (0, 1).
    pub k1_fraction: f64,
    /// t_k2 as a fraction of the window, in (k1_fraction, 1].
    pub k2_fraction: f64,
    /// Smallest accepted angle between U(t_k1) and U(t_k2) [rad]. The heading comes from the
    /// Earth-rate rotation of the gravity integral between the two epochs, so a small angle
    /// magnifies every velocity error into heading error (≈ 0.28° for 300 s at 28° N).
    pub min_u_angle_rad: f64,
    /// Which model.
    pub model: AlignModel,
    /// Fixed-point iterations of [`AlignModel::Refined`] (2 already converge to < 1e-9 rad).
    pub refine_iterations: usize,
    /// How C_ib0^i is solved from the window: eq (24) from two epochs, or a least-squares fit
    /// over every epoch of the window.
    pub solver: AlignSolver,
    /// The multi-epoch fit's error model: what it estimates besides the attitude, and the
    /// noise it weighs the epochs with (also what its reported covariance rests on).
    pub priors: AlignPriors,
}

/// Error model of the multi-epoch fit (SI units; 1σ). A prior σ of 0 holds that error at
/// zero (not estimated).
///
/// Why these: eq (22) equates the LDV-derived V(t) with the gravity integral U(t), so anything
/// that makes the LDV velocity or the IMU integral wrong by a few cm/s moves the heading by a
/// tenth of a degree (the heading is carried by the Earth-rate arc of U, only ≈ 30 m/s long
/// after 300 s). The large ones are systematic and have a known shape over the window: an
/// uncalibrated LDV scale (V's velocity term scaled), the beam plane's pitch (body-vertical
/// velocity from forward speed; a difference of the two beams' scales is one too), the LDV's
/// mounting heading (lateral body velocity v ψ that a 2-D LDV never sees: 87 mm/s at 36 km/h
/// and 0.5°), and the IMU biases (∫C b dt). Fitted jointly with the attitude under their
/// installation priors, they cost the attitude only what the window cannot tell apart.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct AlignPriors {
    /// LDV scale factor error (fraction).
    pub ldv_scale_sigma: f64,
    /// Beam-plane (effective mounting) pitch [rad].
    pub ldv_pitch_sigma_rad: f64,
    /// LDV mounting heading [rad].
    pub ldv_heading_sigma_rad: f64,
    /// Accelerometer bias per axis [m/s²].
    pub accel_bias_sigma_m_per_s2: f64,
    /// Gyro bias per axis [rad/s].
    pub gyro_bias_sigma_rad_per_s: f64,
    /// Gyro z-axis scale factor error (fraction).
    pub gyro_scale_sigma: f64,
    /// Gyro x and y axes' non-orthogonality to z [rad].
    pub gyro_nonorthogonality_sigma_rad: f64,
    /// LDV velocity noise per epoch as a fraction of the speed.
    pub velocity_noise_rel: f64,
    /// Velocity noise floor per epoch (unmodelled: road texture, body roll's lateral
    /// velocity) [m/s].
    pub velocity_noise_floor_m_per_s: f64,
    /// Correlation time of the unmodelled velocity errors [s]: epochs closer than this weigh
    /// as one; with `correlated_residuals` also the floor's Gauss–Markov time.
    pub velocity_error_corr_s: f64,
    /// Gyro angle random walk [rad/√s]: integrated, it turns every later specific-force
    /// increment of eq (20), so the epochs' residuals are correlated over the whole window.
    pub gyro_arw_rad_per_sqrt_s: f64,
    /// Accelerometer velocity random walk [m/s/√s]: a random walk of ∫C f dt.
    pub accel_vrw_m_per_s_per_sqrt_s: f64,
    /// Weigh the epochs through the state-space model of what correlates their residuals
    /// (the random walks above, the floor as Gauss–Markov; `ResidualNoise`) instead of as
    /// independent. Off by default: see RESULTS.md, "Alignment over routes", for what it
    /// gains (an honest σ, 5–18 % in heading over 300 s) and what held it back.
    pub correlated_residuals: bool,
}

/// What the multi-epoch fit estimated besides the attitude (same sign conventions as the
/// priors: a measured LDV body velocity is v (1 + k) + θ x̂ × v − ψ ẑ × v).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AlignFit {
    /// LDV scale error k.
    pub ldv_scale: f64,
    /// Beam-plane pitch θ [rad].
    pub ldv_pitch_rad: f64,
    /// Mounting heading ψ [rad].
    pub ldv_heading_rad: f64,
    /// Accelerometer bias, body frame [m/s²].
    pub accel_bias: Vector3<f64>,
    /// Gyro bias, body frame [rad/s].
    pub gyro_bias: Vector3<f64>,
    /// Gyro errors proportional to the yaw rotation [K_xz, K_yz, K_zz] (non-orthogonality of
    /// x and y to z [rad], z scale factor).
    pub gyro_yaw_coupling: Vector3<f64>,
    /// 1σ of the twelve above, in the same order.
    pub sigma: [f64; NP],
    /// Epochs in the fit.
    pub epochs: usize,
    /// RMS of the normalised residuals (≈ 1 when the noise model holds).
    pub rms_normalised_residual: f64,
}

/// How eq (22), C_ib0^i V(t) = U(t), is solved for C_ib0^i.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum AlignSolver {
    /// The paper's eq (24): the two epochs t_k1 and t_k2 and their cross product, inverted,
    /// then the nearest rotation. Fragile twice over: U(t_k1) and U(t_k2) are only
    /// ω_ie (t_k2 − t_k1) cos L apart (≈ 0.6° for 150 s), so a relative mismatch δ between
    /// |V1|/|U1| and |V2|/|U2| (a scale error of the LDV, a beam-plane pitch error times a
    /// different speed at the two epochs) becomes a shear of ≈ δ / angle in the inverted matrix
    /// (10⁻⁴ → 0.6°), which the orthonormalisation turns into a tilt and heading error; and
    /// every velocity error at the two instants (body roll's lateral velocity that no 2-D LDV
    /// sees, a jolt) enters undamped.
    TwoEpoch,
    /// Wahba's problem over every measured epoch from `first_epoch_fraction` of the window to
    /// t_k2: minimise Σ |U(t_k) − C V(t_k)|², solved exactly by the SVD of Σ U V^T. A common
    /// scale error of V does not rotate the solution at all, and epoch-to-epoch velocity
    /// errors average out over the window.
    #[default]
    MultiEpoch,
}

/// Epochs before this fraction of the window take no part in the multi-epoch fit: their U is
/// short and nearly parallel to every later one, so they add noise, not geometry.
const FIRST_EPOCH_FRACTION: f64 = 0.1;

/// At most this many epochs enter the multi-epoch fit (evenly spread): 3000 over a 300 s
/// window is one every 0.1 s, well inside the correlation time of the velocity errors.
const MAX_FIT_EPOCHS: usize = 3000;

impl Default for AlignConfig {
    /// The replica's 300 s window, t_k1 at its midpoint and t_k2 at its end.
    fn default() -> Self {
        Self {
            window_s: 300.0,
            k1_fraction: 0.5,
            k2_fraction: 1.0,
            min_u_angle_rad: 5e-4,
            model: AlignModel::Paper,
            refine_iterations: 3,
            solver: AlignSolver::TwoEpoch,
            priors: AlignPriors::default(),
        }
    }
}

impl AlignConfig {
    /// Checks ranges; every message names the offending field.
    pub fn validate(&self) -> Result<(), AlignError> {
        if !(self.window_s.is_finite() && self.window_s > 0.0 && self.window_s <= 86_400.0) {
            return Err(AlignError::Config(format!(
                "window_s = {} must be in (0, 86400]",
                self.window_s
            )));
        }
        if !(self.k1_fraction > 0.0 && self.k1_fraction < 1.0) {
            return Err(AlignError::Config(format!(
                "k1_fraction = {} must be in (0, 1)",
                self.k1_fraction
            )));
        }
        if !(self.k2_fraction > self.k1_fraction && self.k2_fraction <= 1.0) {
            return Err(AlignError::Config(format!(
                "k2_fraction = {} must be in (k1_fraction = {}, 1]",
                self.k2_fraction, self.k1_fraction
            )));
        }
        if !(self.min_u_angle_rad.is_finite() && self.min_u_angle_rad > 0.0) {
            return Err(AlignError::Config(format!(
                "min_u_angle_rad = {} must be > 0",
                self.min_u_angle_rad
            )));
        }
        Ok(())
    }
}

/// Errors of the alignment.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum AlignError {
    /// The configuration is out of range.
    #[error("invalid alignment configuration: {0}")]
    Config(String),
    /// A refused input sample.
    #[error(transparent)]
    Input(#[from] InputError),
    /// An LDV sample arrived after the IMU stream had moved past the interval that contains it
    /// (the attitude at its time is no longer available for interpolation).
    #[error(
        "LDV sample at {t_ns} ns is older than the last IMU interval, which starts at {start_ns} ns"
    )]
    LdvTooLate {
        /// The sample's time [ns].
        t_ns: u64,
        /// Start of the oldest IMU interval still held [ns].
        start_ns: u64,
    },
    /// Too many LDV samples are waiting for IMU data (the IMU stream stalled).
    #[error("{pending} LDV samples are waiting for IMU data; the IMU stream has stalled")]
    Backlog {
        /// Number of samples buffered.
        pending: usize,
    },
    /// `solve` was called before both epochs were reached.
    #[error("alignment window incomplete: {have_s:.2} s of {need_s:.2} s with LDV data")]
    Incomplete {
        /// Time covered so far [s].
        have_s: f64,
        /// Time needed [s].
        need_s: f64,
    },
    /// The two gravity integrals are too close to parallel for eq (24).
    #[error(
        "degenerate alignment geometry: U(t_k1) and U(t_k2) are {angle_rad:.3e} rad apart \
         (minimum {min_rad:.3e} rad); lengthen the window or move t_k1 earlier"
    )]
    Degenerate {
        /// Angle between U(t_k1) and U(t_k2) [rad].
        angle_rad: f64,
        /// The configured minimum [rad].
        min_rad: f64,
    },
    /// A matrix of eq (24) could not be inverted or the data are unusable.
    #[error("alignment solve failed: {0}")]
    Singular(String),
    /// Stationary coarse alignment: the averaged sensor data do not look like a parked vehicle.
    #[error("stationary alignment impossible: {0}")]
    NotStationary(String),
}

/// One LDV epoch of the window, kept for the solve and for the attitude history.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Epoch {
    t_ns: u64,
    /// C_b^ib0 at the epoch.
    q_ib0_b: UnitQuaternion<f64>,
    /// LDV ground velocity in b [m/s] (for a gap epoch, see `measured`: zero until bridged).
    v_b: Vector3<f64>,
    /// What the velocity here is: the LDV's, a stop's zero, or unknown inside a dropout
    /// (the track then takes it from the IMU once C_ib0^i is known, `bridge_gaps`).
    kind: EpochKind,
    /// ∫_{t0}^{t} C_b^ib0 f^b dt [m/s].
    s_f: Vector3<f64>,
    /// ∫_{t_s}^{t} v^ib0 dt [m] (for the ω_ie term of the refined model).
    w: Vector3<f64>,
    /// ∫_{t0}^{t} C_b^ib0 dt [s]: how a constant body-frame IMU bias enters, ∫C b dt = M b
    /// (an accelerometer bias into ∫C f dt, a gyro bias into the attitude of C_b^ib0).
    m: Matrix3<f64>,
    /// Σ over the increments of (M ε) × Δv^ib0 per unit ε: the gyro bias's effect on
    /// ∫C f dt, N ε (the attitude error M ε turning each velocity increment).
    n: Matrix3<f64>,
    /// ∫ C_b^ib0 dθ_z: how the gyro errors proportional to the yaw rotation (the z scale
    /// factor and the x, y axes' non-orthogonality to z, k = [K_xz, K_yz, K_zz]) turn
    /// C_b^ib0, by M_z k. A car turns mostly about z, and every junction adds 90° of it.
    mz: Matrix3<f64>,
    /// Like `n`, for `mz`.
    nz: Matrix3<f64>,
}

/// See [`Epoch::kind`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum EpochKind {
    /// Measured by the LDV: a candidate for eq (24)'s two epochs.
    Measured,
    /// The LDV says the car stands: zero for the track, but not for eq (24) — the car may
    /// still creep below the LDV's 0.1 km/h floor (28 mm/s), which at t_k1 would turn the
    /// heading by degrees (0.008°/(mm/s) even with a 300 s window).
    Stop,
    /// No velocity (a dropout): bridged by the IMU for the track.
    Gap,
}

/// Attitude and velocity at one LDV epoch of the window, from the solved C_ib0^i via eq (8).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AlignedEpoch {
    /// Sensor time [ns].
    pub t_ns: u64,
    /// C_b^n (eq 8).
    pub c_nb: Matrix3<f64>,
    /// LDV ground velocity in b as fed, or bridged by the IMU across a dropout [m/s].
    pub v_b: Vector3<f64>,
    /// Ground velocity in ENU, C_b^n v^b [m/s].
    pub vel_enu: Vector3<f64>,
    /// Position used for C_e^n in eq (8): the origin (paper, eq 11) or the dead-reckoned
    /// position (refined).
    pub pos: Geodetic,
}

/// One LDV epoch of a window as the sensors recorded it, before (or without) a solve: what a
/// window that cannot be solved still knows. The gyros give the relative attitude to gyro
/// accuracy; only the window's initial attitude, C_ib0^i, is missing, and a later window's solve
/// supplies it ([`AlignmentResult::c_nb_before`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RelativeEpoch {
    /// Sensor time [ns].
    pub t_ns: u64,
    /// C_b^ib0 at the epoch (eq 12 integrated from the window's start; at an epoch after the
    /// last increment, `None`: the caller rotates it on with the rates it bridges a gap with).
    pub q_ib0_b: Option<UnitQuaternion<f64>>,
    /// LDV ground velocity in b [m/s]: zero at a stop, the last measured one held across a
    /// dropout; `None` in a dropout after the last increment (the caller holds its last one).
    pub v_b: Option<Vector3<f64>>,
}

/// Outcome of the inertial-frame alignment.
#[derive(Debug, Clone, PartialEq)]
pub struct AlignmentResult {
    /// Which model produced it.
    pub model: AlignModel,
    /// Start of the window [ns].
    pub t0_ns: u64,
    /// The two solve epochs actually used (LDV epochs) [ns].
    pub t_k1_ns: u64,
    /// See [`Self::t_k1_ns`].
    pub t_k2_ns: u64,
    /// Last IMU epoch processed (≥ t_k2): where the mechanization should take over [ns].
    pub t_end_ns: u64,
    /// C_b^n at `t_end_ns` (eq 8), with C_e^n at `pos_end`.
    pub c_nb: Matrix3<f64>,
    /// Position used for C_e^n at the end: the origin (paper) or dead-reckoned (refined).
    pub pos_end: Geodetic,
    /// Ground velocity in ENU at t_k2 [m/s].
    pub vel_enu: Vector3<f64>,
    /// The solved C_ib0^i (orthonormalised).
    pub c_i_ib0: Matrix3<f64>,
    /// Angle between U(t_k1) and U(t_k2) [rad] (the geometry's strength).
    pub u_angle_rad: f64,
    /// ‖CᵀC − I‖_F of eq (24)'s raw matrix before orthonormalisation (data inconsistency).
    pub orthonormality_defect: f64,
    /// C_b^n at every LDV epoch of the window (eq 8), for dead reckoning across it.
    pub epochs: Vec<AlignedEpoch>,
    /// Covariance of the attitude error φ (E, N, U) at `t_end_ns` [rad²] from the multi-epoch
    /// fit's error model (`None` for eq 24, which has none).
    pub att_cov_enu: Option<Matrix3<f64>>,
    /// The multi-epoch fit's nuisance estimates.
    pub fit: Option<AlignFit>,
    raw: Vec<(u64, UnitQuaternion<f64>)>,
    q_end: UnitQuaternion<f64>,
}

impl AlignmentResult {
    /// C_b^n at any time in [t_s, t_end] via eq (8) with the exact eq (9) at the caller's
    /// position `pos` (e.g. its own dead-reckoned one). C_b^ib0 is interpolated between the
    /// recorded epochs. `None` outside the window.
    pub fn c_nb_at(&self, t_ns: u64, pos: &Geodetic) -> Option<Matrix3<f64>> {
        let q = if t_ns == self.t_end_ns {
            self.q_end
        } else {
            let first = self.raw.first()?;
            let last = self.raw.last()?;
            if t_ns < first.0 {
                return None;
            }
            if t_ns > last.0 {
                // Between the last LDV epoch and the last IMU epoch (≤ one IMU interval).
                if t_ns > self.t_end_ns {
                    return None;
                }
                let f = frac(t_ns, last.0, self.t_end_ns);
                last.1.slerp(&self.q_end, f)
            } else {
                let j = self.raw.partition_point(|e| e.0 <= t_ns);
                let (ta, qa) = self.raw[j - 1];
                match self.raw.get(j) {
                    Some(&(tb, qb)) => qa.slerp(&qb, frac(t_ns, ta, tb)),
                    None => qa,
                }
            }
        };
        Some(eq8(pos, self.t0_ns, t_ns, &self.c_i_ib0, &q))
    }

    /// C_b^n at an instant `t_ns` before the window (eq 8 run backwards) at `pos`, from the body
    /// attitude then relative to this window's start, `q_ib0_b` = C_b(t)^ib0 (the gyros'
    /// rotation from t to t₀, inverted): how a failed window's epochs get the attitude their own
    /// solve could not give. The fitted gyro bias is not taken out before t₀: over a window it
    /// turns the attitude by M ε̂, under 1e-5 rad for a navigation-grade gyro's 0.005°/h.
    pub fn c_nb_before(
        &self,
        t_ns: u64,
        q_ib0_b: &UnitQuaternion<f64>,
        pos: &Geodetic,
    ) -> Matrix3<f64> {
        eq8(pos, self.t0_ns, t_ns, &self.c_i_ib0, q_ib0_b)
    }

    /// An LDV body velocity with the fit's LDV errors (scale, beam-plane pitch, mounting
    /// heading) taken out, as the window's own track has them (`bridge_gaps`); unchanged for
    /// eq (24), which fits none.
    pub fn ldv_corrected(&self, v_b: &Vector3<f64>) -> Vector3<f64> {
        match &self.fit {
            Some(f) => {
                let mut p = Nuisance::zeros();
                (p[0], p[1], p[2]) = (f.ldv_scale, f.ldv_pitch_rad, f.ldv_heading_rad);
                v_b - ldv_error(&p, v_b)
            }
            None => *v_b,
        }
    }
}

/// Streaming LDV-aided inertial-frame alignment (eq 8–24).
///
/// Feed IMU increments and LDV body velocities in time order (the two streams may interleave
/// freely: an LDV sample newer than the last IMU epoch waits for the increment that covers it).
/// Samples before t₀ and after the window is complete are ignored. For an exact start, t₀
/// should be an IMU epoch; an increment straddling t₀ is cut proportionally.
#[derive(Debug, Clone)]
pub struct InertialFrameAlignment {
    cfg: AlignConfig,
    origin: Geodetic,
    t0_ns: u64,
    t_k1_target_ns: u64,
    t_k2_target_ns: u64,
    // IMU integration state at the last epoch and the one before (for LDV interpolation).
    t_imu_ns: u64,
    t_prev_ns: u64,
    q: UnitQuaternion<f64>,
    q_prev: UnitQuaternion<f64>,
    s_f: Vector3<f64>,
    s_f_prev: Vector3<f64>,
    m: Matrix3<f64>,
    m_prev: Matrix3<f64>,
    n: Matrix3<f64>,
    n_prev: Matrix3<f64>,
    mz: Matrix3<f64>,
    mz_prev: Matrix3<f64>,
    nz: Matrix3<f64>,
    nz_prev: Matrix3<f64>,
    last_phi: Vector3<f64>,
    last_dv_ib0: Vector3<f64>,
    prev_dtheta: Vector3<f64>,
    prev_dv: Vector3<f64>,
    // LDV
    pending: VecDeque<(u64, Vector3<f64>, EpochKind)>,
    last_ldv_ns: Option<u64>,
    epochs: Vec<Epoch>,
    k1: Option<usize>,
    k2: Option<usize>,
}

/// Largest LDV backlog waiting for IMU data (≈ 100 s at 100 Hz).
const MAX_PENDING: usize = 10_000;

impl InertialFrameAlignment {
    /// New alignment starting at `t0_ns` at `origin`.
    pub fn new(cfg: AlignConfig, origin: Geodetic, t0_ns: u64) -> Result<Self, AlignError> {
        cfg.validate()?;
        if !(origin.lat_rad.is_finite()
            && origin.lon_rad.is_finite()
            && origin.height_m.is_finite())
        {
            return Err(AlignError::Config("origin is not finite".into()));
        }
        let ns = |f: f64| t0_ns.saturating_add((f * cfg.window_s * 1e9).round() as u64);
        Ok(Self {
            cfg,
            origin,
            t0_ns,
            t_k1_target_ns: ns(cfg.k1_fraction),
            t_k2_target_ns: ns(cfg.k2_fraction),
            t_imu_ns: t0_ns,
            t_prev_ns: t0_ns,
            q: UnitQuaternion::identity(), // C_b^ib0(t0) = I (eq 12)
            q_prev: UnitQuaternion::identity(),
            s_f: Vector3::zeros(),
            s_f_prev: Vector3::zeros(),
            m: Matrix3::zeros(),
            m_prev: Matrix3::zeros(),
            n: Matrix3::zeros(),
            n_prev: Matrix3::zeros(),
            mz: Matrix3::zeros(),
            mz_prev: Matrix3::zeros(),
            nz: Matrix3::zeros(),
            nz_prev: Matrix3::zeros(),
            last_phi: Vector3::zeros(),
            last_dv_ib0: Vector3::zeros(),
            prev_dtheta: Vector3::zeros(),
            prev_dv: Vector3::zeros(),
            pending: VecDeque::new(),
            last_ldv_ns: None,
            epochs: Vec::new(),
            k1: None,
            k2: None,
        })
    }

    /// Both solve epochs have been reached.
    pub fn is_complete(&self) -> bool {
        self.k2.is_some()
    }

    /// Seconds of the window covered by LDV epochs so far.
    pub fn covered_s(&self) -> f64 {
        match (self.epochs.first(), self.epochs.last()) {
            (Some(_), Some(l)) => secs(l.t_ns, self.t0_ns),
            _ => 0.0,
        }
    }

    /// Sets the position the solve takes as the window's start (eq 11's origin, and the start
    /// of the refined model's dead reckoning): a window that starts where an earlier one
    /// failed knows where it is only once it has solved (`Aligner`), and an origin kilometres
    /// off tilts the local level by the distance over the Earth's radius (2 km ≈ 0.02°).
    pub fn set_origin(&mut self, origin: Geodetic) -> Result<(), AlignError> {
        if !(origin.lat_rad.is_finite()
            && origin.lon_rad.is_finite()
            && origin.height_m.is_finite())
        {
            return Err(AlignError::Config("origin is not finite".into()));
        }
        self.origin = origin;
        Ok(())
    }

    /// The window's start [ns].
    pub fn t0_ns(&self) -> u64 {
        self.t0_ns
    }

    /// The last IMU epoch integrated [ns] and C_b^ib0 there.
    pub fn relative_attitude(&self) -> (u64, UnitQuaternion<f64>) {
        (self.t_imu_ns, self.q)
    }

    /// Every LDV epoch of the window so far, stored or still waiting for the increment that
    /// covers it, in time order, without a solve (see [`RelativeEpoch`]).
    pub fn relative_epochs(&self) -> Vec<RelativeEpoch> {
        let mut out: Vec<RelativeEpoch> = self
            .epochs
            .iter()
            .map(|e| RelativeEpoch {
                t_ns: e.t_ns,
                q_ib0_b: Some(e.q_ib0_b),
                v_b: Some(e.v_b),
            })
            .collect();
        // Waiting epochs have no attitude yet; a dropout's has no velocity either (the caller
        // holds the last one, as `record` does).
        out.extend(self.pending.iter().map(|&(t_ns, v_b, kind)| RelativeEpoch {
            t_ns,
            q_ib0_b: None,
            v_b: (kind != EpochKind::Gap).then_some(v_b),
        }));
        out
    }

    /// One IMU increment. C_b^ib0 advances by a coning-corrected rotation vector (eq 12 in
    /// discrete form); ∫C_b^ib0 f^b dt by the rotation- and sculling-compensated increment.
    pub fn feed_imu(&mut self, inc: &Increment) -> Result<(), InputError> {
        inc.validate()?;
        if self.is_complete() {
            return Ok(());
        }
        if inc.t_ns <= self.t_imu_ns {
            if self.t_imu_ns == self.t0_ns && self.epochs.is_empty() && inc.t_ns <= self.t0_ns {
                return Ok(()); // before the window
            }
            return Err(InputError::TimeNotIncreasing {
                t_ns: inc.t_ns,
                last_ns: self.t_imu_ns,
            });
        }
        let span_s = secs(inc.t_ns, self.t_imu_ns);
        let (mut dth, mut dv) = (inc.dtheta, inc.dv);
        if self.t_imu_ns == self.t0_ns && inc.dt_s > span_s {
            // Straddles t0: keep the part after t0 (linear share; exact for constant rates).
            let r = span_s / inc.dt_s;
            dth *= r;
            dv *= r;
        }
        // Two-sample (current + previous) coning correction of the rotation vector.
        let phi = dth + self.prev_dtheta.cross(&dth) / 12.0;
        // Rotation compensation ½Δθ×Δv and previous-sample sculling.
        let dv_b = dv
            + 0.5 * dth.cross(&dv)
            + (self.prev_dtheta.cross(&dv) + self.prev_dv.cross(&dth)) / 12.0;
        let dv_ib0 = self.q * dv_b;
        self.q_prev = self.q;
        self.s_f_prev = self.s_f;
        self.m_prev = self.m;
        self.n_prev = self.n;
        self.mz_prev = self.mz;
        self.nz_prev = self.nz;
        // The gyro errors' attitude error at mid-interval turns this interval's Δv (first
        // order: they are at most degrees per hour and parts per million).
        let c_a = self.q.to_rotation_matrix().into_inner();
        self.n -= skew(&dv_ib0) * (self.m + 0.5 * span_s * c_a);
        self.nz -= skew(&dv_ib0) * (self.mz + 0.5 * dth.z * c_a);
        self.q = UnitQuaternion::new_normalize((self.q * rotvec_to_quat(&phi)).into_inner());
        let c_mid = 0.5 * (c_a + self.q.to_rotation_matrix().into_inner());
        self.m += span_s * c_mid;
        self.mz += dth.z * c_mid;
        self.s_f += dv_ib0;
        self.last_phi = phi;
        self.last_dv_ib0 = dv_ib0;
        self.prev_dtheta = dth;
        self.prev_dv = dv;
        self.t_prev_ns = self.t_imu_ns;
        self.t_imu_ns = inc.t_ns;
        while let Some(&(t, v, kind)) = self.pending.front() {
            if t > self.t_imu_ns || self.is_complete() {
                break;
            }
            self.pending.pop_front();
            self.record(t, v, kind);
        }
        if self.is_complete() {
            self.pending.clear();
        }
        Ok(())
    }

    /// One LDV ground velocity in the body frame (mounting and lever arm already compensated).
    pub fn feed_velocity(&mut self, t_ns: u64, v_b: Vector3<f64>) -> Result<(), AlignError> {
        if !v_b.iter().all(|x| x.is_finite()) {
            return Err(InputError::NonFinite {
                what: "LDV body velocity",
            }
            .into());
        }
        self.feed_epoch(t_ns, v_b, EpochKind::Measured)
    }

    /// An LDV epoch at a stop (zero velocity for the window's track, not a candidate for
    /// eq 24): without it the track bridged a stop with the velocities at its ends.
    pub fn feed_stop(&mut self, t_ns: u64) -> Result<(), AlignError> {
        self.feed_epoch(t_ns, Vector3::zeros(), EpochKind::Stop)
    }

    /// An LDV epoch without a velocity (the beams the mode needs are out). It takes no part
    /// in eq (24), but the window's track needs it: across a dropout the velocity comes from
    /// the IMU once C_ib0^i is known, where interpolating between the dropout's ends would
    /// drive through a stop (or miss one) inside it.
    pub fn feed_gap(&mut self, t_ns: u64) -> Result<(), AlignError> {
        self.feed_epoch(t_ns, Vector3::zeros(), EpochKind::Gap)
    }

    fn feed_epoch(
        &mut self,
        t_ns: u64,
        v_b: Vector3<f64>,
        kind: EpochKind,
    ) -> Result<(), AlignError> {
        if t_ns < self.t0_ns || self.is_complete() {
            return Ok(());
        }
        if kind != EpochKind::Measured && self.epochs.is_empty() && self.pending.is_empty() {
            // The window starts at a measured epoch (it is the reference of eq 20).
            return Ok(());
        }
        let last = self.pending.back().map(|p| p.0).or(self.last_ldv_ns);
        if let Some(last_ns) = last
            && t_ns <= last_ns
        {
            return Err(InputError::TimeNotIncreasing { t_ns, last_ns }.into());
        }
        if t_ns <= self.t_imu_ns {
            if t_ns < self.t_prev_ns {
                return Err(AlignError::LdvTooLate {
                    t_ns,
                    start_ns: self.t_prev_ns,
                });
            }
            self.record(t_ns, v_b, kind);
        } else {
            if self.pending.len() >= MAX_PENDING {
                return Err(AlignError::Backlog {
                    pending: self.pending.len(),
                });
            }
            self.pending.push_back((t_ns, v_b, kind));
        }
        Ok(())
    }

    /// Stores one LDV epoch inside the last IMU interval [t_prev, t_imu].
    /// `v_b` is the epoch's velocity (zero at a stop; ignored in a gap).
    fn record(&mut self, t_ns: u64, v_b: Vector3<f64>, kind: EpochKind) {
        let f = frac(t_ns, self.t_prev_ns, self.t_imu_ns);
        // Inside one IMU interval: rotation vector and velocity increment scaled linearly
        // (errors are second order in the interval, ~1e-9 rad and ~1e-6 m/s at 200 Hz).
        let q = UnitQuaternion::new_normalize(
            (self.q_prev * rotvec_to_quat(&(self.last_phi * f))).into_inner(),
        );
        let s_f = self.s_f_prev + self.last_dv_ib0 * f;
        let m = self.m_prev + (self.m - self.m_prev) * f;
        let n = self.n_prev + (self.n - self.n_prev) * f;
        let mz = self.mz_prev + (self.mz - self.mz_prev) * f;
        let nz = self.nz_prev + (self.nz - self.nz_prev) * f;
        // ∫v^ib0 dt only feeds the small ω_ie term: across a gap the last measured velocity
        // is held.
        let v_ib0 = match (kind, self.epochs.last()) {
            (EpochKind::Gap, Some(p)) => p.q_ib0_b * p.v_b,
            (EpochKind::Gap, None) => Vector3::zeros(),
            _ => q * v_b,
        };
        let w = match self.epochs.last() {
            Some(p) => {
                let dt = secs(t_ns, p.t_ns);
                p.w + 0.5 * dt * (p.q_ib0_b * p.v_b + v_ib0)
            }
            None => Vector3::zeros(),
        };
        self.epochs.push(Epoch {
            t_ns,
            q_ib0_b: q,
            v_b: q.inverse() * v_ib0,
            kind,
            s_f,
            w,
            m,
            n,
            mz,
            nz,
        });
        self.last_ldv_ns = Some(t_ns);
        if kind != EpochKind::Measured {
            return;
        }
        let idx = self.epochs.len() - 1;
        if self.k1.is_none() && t_ns >= self.t_k1_target_ns {
            self.k1 = Some(idx);
        }
        if self.k1.is_some_and(|k| k < idx) && self.k2.is_none() && t_ns >= self.t_k2_target_ns {
            self.k2 = Some(idx);
        }
    }

    /// Solves eq (24) (and, for [`AlignModel::Refined`], iterates it) and returns C_b^n at the
    /// end of the window plus the attitude at every LDV epoch.
    pub fn solve(&self) -> Result<AlignmentResult, AlignError> {
        let refined = self.cfg.model == AlignModel::Refined;
        self.solve_with(refined, refined)
    }

    /// The solve with the two refinements switched separately: `moving_frame` (dead-reckoned
    /// position in C_e^n and U, local gravity) and `earth_rate_term` (ω_ie × v of eq 17).
    fn solve_with(
        &self,
        moving_frame: bool,
        earth_rate_term: bool,
    ) -> Result<AlignmentResult, AlignError> {
        let (Some(k1), Some(k2)) = (self.k1, self.k2) else {
            return Err(AlignError::Incomplete {
                have_s: self.covered_s(),
                need_s: self.cfg.k2_fraction * self.cfg.window_s,
            });
        };
        let ep = &self.epochs;
        let e0 = ep[0];
        // eq (20) in the exact integrated form: V(t) = C v^b|_{t_s}^{t} − ∫C f dt.
        let big_v = |e: &Epoch| e.q_ib0_b * e.v_b - e0.q_ib0_b * e0.v_b - (e.s_f - e0.s_f);
        // The epochs whose (U, V) pairs the solve uses: eq (24)'s two, or the fit's set.
        let fit = self.fit_epochs(k1, k2);
        let vs: Vec<Vector3<f64>> = fit.iter().map(|&k| big_v(&ep[k])).collect();
        let g0 = earth::normal_gravity(self.origin.lat_rad, self.origin.height_m);
        let ts = secs(e0.t_ns, self.t0_ns);
        let mut us: Vec<Vector3<f64>> = fit
            .iter()
            .map(|&k| {
                gravity_integral_origin(
                    self.origin.lat_rad,
                    self.origin.lon_rad,
                    g0,
                    ts,
                    secs(ep[k].t_ns, self.t0_ns),
                )
            })
            .collect();
        let (mut c, mut angle, mut defect) = self.solve_pairs(&us, &vs)?;
        let batch = self.cfg.solver == AlignSolver::MultiEpoch;
        let mut p = Nuisance::zeros();
        let mut fit_out: Option<BatchFit> = None;
        if batch && !(moving_frame || earth_rate_term) {
            let f = self.fit_batch(&us, &fit, &c, &p)?;
            (c, p) = (f.c, f.p);
            fit_out = Some(f);
        }

        let mut positions: Vec<Geodetic> = vec![self.origin; ep.len()];
        let mut v_b = self.bridge_gaps(&c, &positions, earth_rate_term, &p);
        if moving_frame || earth_rate_term {
            let w_ie_i = Vector3::new(0.0, 0.0, OMEGA_IE_RAD_PER_S);
            for _ in 0..self.cfg.refine_iterations.max(1) {
                if moving_frame {
                    positions = self.dead_reckon(&c, &v_b);
                    // U(t) = ∫ C_e^i(t) C_n^e(pos_t) g^n(pos_t) dt by the trapezoid rule (the
                    // integrand turns at ω_ie: the rule's error is ~1e-10 m/s over 300 s).
                    let mut acc = Vector3::zeros();
                    let mut prev = self.gravity_i(&positions[0], e0.t_ns);
                    let mut next = fit.iter().copied().zip(us.iter_mut()).peekable();
                    while let Some((_, u)) = next.next_if(|(k, _)| *k == 0) {
                        *u = Vector3::zeros();
                    }
                    for j in 1..=k2 {
                        let cur = self.gravity_i(&positions[j], ep[j].t_ns);
                        acc += 0.5 * secs(ep[j].t_ns, ep[j - 1].t_ns) * (prev + cur);
                        prev = cur;
                        while let Some((_, u)) = next.next_if(|(k, _)| *k == j) {
                            *u = acc;
                        }
                    }
                }
                let mut uc = us.clone();
                if earth_rate_term {
                    // Restore the ω_ie term of eq (17): C V = U − ω_ie^i × C W, W = ∫v^ib0 dt.
                    for (u, &k) in uc.iter_mut().zip(&fit) {
                        *u -= w_ie_i.cross(&(c * ep[k].w));
                    }
                }
                if batch {
                    let f = self.fit_batch(&uc, &fit, &c, &p)?;
                    (c, p) = (f.c, f.p);
                    defect = f.rms;
                    fit_out = Some(f);
                } else {
                    (c, angle, defect) = self.solve_pairs(&uc, &vs)?;
                }
                v_b = self.bridge_gaps(&c, &positions, earth_rate_term, &p);
            }
            if moving_frame {
                positions = self.dead_reckon(&c, &v_b);
            }
        }

        // The fitted gyro bias turned C_b^ib0 by M ε̂ by each epoch: take it back out.
        let (eps, kz) = (gyro_part(&p), yaw_part(&p));
        let unbias = |q: &UnitQuaternion<f64>, m: &Matrix3<f64>, mz: &Matrix3<f64>| {
            let d = m * eps + mz * kz;
            UnitQuaternion::new_normalize((rotvec_to_quat(&(-d)) * q).into_inner())
        };
        let epochs: Vec<AlignedEpoch> = ep[..=k2]
            .iter()
            .zip(positions.iter())
            .zip(v_b.iter())
            .map(|((e, p), v)| {
                let c_nb = eq8(p, self.t0_ns, e.t_ns, &c, &unbias(&e.q_ib0_b, &e.m, &e.mz));
                AlignedEpoch {
                    t_ns: e.t_ns,
                    c_nb,
                    v_b: *v,
                    vel_enu: c_nb * v,
                    pos: *p,
                }
            })
            .collect();
        let pos_end = positions[k2];
        let q_end = unbias(&self.q, &self.m, &self.mz);
        let (att_cov_enu, fit_summary) = match &fit_out {
            Some(f) => {
                // e_i = e_α − C M_end e_ε (the end attitude also carries the gyro bias's
                // error), turned into the ENU frame at the end.
                let mut j = SMatrix::<f64, 3, NX>::zeros();
                j.fixed_view_mut::<3, 3>(0, 0)
                    .copy_from(&Matrix3::identity());
                j.fixed_view_mut::<3, 3>(0, 9).copy_from(&(-(c * self.m)));
                j.fixed_view_mut::<3, 3>(0, 12).copy_from(&(-(c * self.mz)));
                let cov_i = j * f.cov * j.transpose();
                let c_ni = earth::c_en(&pos_end) * c_ie(secs(self.t_imu_ns, self.t0_ns));
                let sigma = std::array::from_fn(|i| f.cov[(3 + i, 3 + i)].max(0.0).sqrt());
                (
                    Some(c_ni * cov_i * c_ni.transpose()),
                    Some(AlignFit {
                        ldv_scale: p[0],
                        ldv_pitch_rad: p[1],
                        ldv_heading_rad: p[2],
                        accel_bias: Vector3::new(p[3], p[4], p[5]),
                        gyro_bias: eps,
                        gyro_yaw_coupling: kz,
                        sigma,
                        epochs: fit.len(),
                        rms_normalised_residual: f.rms,
                    }),
                )
            }
            None => (None, None),
        };
        Ok(AlignmentResult {
            model: self.cfg.model,
            t0_ns: self.t0_ns,
            t_k1_ns: ep[k1].t_ns,
            t_k2_ns: ep[k2].t_ns,
            t_end_ns: self.t_imu_ns,
            c_nb: eq8(&pos_end, self.t0_ns, self.t_imu_ns, &c, &q_end),
            pos_end,
            vel_enu: epochs[k2].vel_enu,
            c_i_ib0: c,
            u_angle_rad: angle,
            orthonormality_defect: defect,
            epochs,
            raw: ep[..=k2]
                .iter()
                .map(|e| (e.t_ns, unbias(&e.q_ib0_b, &e.m, &e.mz)))
                .collect(),
            q_end,
            att_cov_enu,
            fit: fit_summary,
        })
    }

    /// Indices of the epochs the solve uses, in time order: [k1, k2] for eq (24); for the
    /// multi-epoch fit the measured epochs from [`FIRST_EPOCH_FRACTION`] of the window to k2
    /// (evenly thinned to [`MAX_FIT_EPOCHS`]), always including k1 and k2.
    fn fit_epochs(&self, k1: usize, k2: usize) -> Vec<usize> {
        if self.cfg.solver == AlignSolver::TwoEpoch {
            return vec![k1, k2];
        }
        let t_min = self.t0_ns
            + (FIRST_EPOCH_FRACTION * self.cfg.k2_fraction * self.cfg.window_s * 1e9) as u64;
        let measured: Vec<usize> = (0..=k2)
            .filter(|&k| self.epochs[k].kind == EpochKind::Measured && self.epochs[k].t_ns >= t_min)
            .collect();
        let step = measured.len().div_ceil(MAX_FIT_EPOCHS).max(1);
        let mut out: Vec<usize> = measured.iter().copied().step_by(step).collect();
        out.extend([k1, k2]);
        out.sort_unstable();
        out.dedup();
        out
    }

    /// C_ib0^i from the (U, V) pairs with the configured solver; returns (C, the angle the U
    /// vectors span, a data-inconsistency figure: eq (24)'s ‖CᵀC − I‖_F, or the fit's RMS
    /// residual relative to the RMS |U|).
    fn solve_pairs(
        &self,
        us: &[Vector3<f64>],
        vs: &[Vector3<f64>],
    ) -> Result<(Matrix3<f64>, f64, f64), AlignError> {
        match self.cfg.solver {
            AlignSolver::TwoEpoch => {
                solve_eq24(&us[0], &us[1], &vs[0], &vs[1], self.cfg.min_u_angle_rad)
            }
            AlignSolver::MultiEpoch => solve_wahba(us, vs, self.cfg.min_u_angle_rad),
        }
    }

    /// The multi-epoch fit with the nuisance errors of [`AlignPriors`]: Gauss–Newton from
    /// (`c`, `p`) on rᵀ Σ⁻¹ r + Σ_j p_j² / σ_j², r the stacked U_k − C (V_k − A_k p), where A_k
    /// holds how each nuisance error moves V at epoch k (linear in the error) and Σ the
    /// epochs' noise: diagonal by default, with `correlated_residuals` the correlated noise of
    /// [`ResidualNoise`] (applied by whitening, never formed).
    /// Each step linearises the
    /// rotation as C ← exp([α×]) C; four steps converge (the problem is nearly linear once
    /// Wahba's solution starts it). Returns the estimate and the inverse normal matrix, the
    /// covariance of (α, p) under the noise model.
    fn fit_batch(
        &self,
        us: &[Vector3<f64>],
        fit: &[usize],
        c: &Matrix3<f64>,
        p: &Nuisance,
    ) -> Result<BatchFit, AlignError> {
        let ep = &self.epochs;
        let e0 = &ep[0];
        let pr = &self.cfg.priors;
        let big_v = |e: &Epoch| e.q_ib0_b * e.v_b - e0.q_ib0_b * e0.v_b - (e.s_f - e0.s_f);
        let a0 = sensitivity(e0);
        let white2 = |e: &Epoch| (pr.velocity_noise_rel * e.v_b.norm()).powi(2);
        // The LDV's own noise is white only at the epochs' spacing if that is no shorter than
        // the correlation time of the velocity errors: closer epochs weigh as one.
        let span_s = match (fit.first(), fit.last()) {
            (Some(&a), Some(&b)) if fit.len() > 1 => secs(ep[b].t_ns, ep[a].t_ns),
            _ => 0.0,
        };
        let spacing_s = span_s / (fit.len().max(2) - 1) as f64;
        let inflation = (pr.velocity_error_corr_s / spacing_s.max(1e-9)).max(1.0);
        let rows: Vec<FitRow> = fit
            .iter()
            .map(|&k| {
                let e = &ep[k];
                FitRow {
                    v: big_v(e),
                    a: sensitivity(e) - a0,
                    white2: white2(e),
                    t_s: secs(e.t_ns, e0.t_ns),
                    s_f: e.s_f - e0.s_f,
                }
            })
            .collect();
        let noise = ResidualNoise {
            q_gyro: pr.gyro_arw_rad_per_sqrt_s.powi(2),
            q_accel: pr.accel_vrw_m_per_s_per_sqrt_s.powi(2),
            floor2: pr.velocity_noise_floor_m_per_s.powi(2),
            corr_s: pr.velocity_error_corr_s,
            first_white2: white2(e0),
            lead_s: secs(e0.t_ns, self.t0_ns),
        };
        let prior_sigma = [
            pr.ldv_scale_sigma,
            pr.ldv_pitch_sigma_rad,
            pr.ldv_heading_sigma_rad,
            pr.accel_bias_sigma_m_per_s2,
            pr.accel_bias_sigma_m_per_s2,
            pr.accel_bias_sigma_m_per_s2,
            pr.gyro_bias_sigma_rad_per_s,
            pr.gyro_bias_sigma_rad_per_s,
            pr.gyro_bias_sigma_rad_per_s,
            pr.gyro_nonorthogonality_sigma_rad,
            pr.gyro_nonorthogonality_sigma_rad,
            pr.gyro_scale_sigma,
        ];
        // A zero prior pins the error at zero; the huge weight keeps the normal matrix
        // invertible with the same code path.
        let lam: [f64; NP] = prior_sigma.map(|s| if s > 0.0 { 1.0 / (s * s) } else { 1e20 });
        let (mut c, mut p) = (*c, *p);
        let mut cov = SMatrix::<f64, NX, NX>::zeros();
        let mut rms = 0.0;
        for _ in 0..4 {
            // Residual and Jacobian of every epoch: r = U − C (V − A p) ≈ −H dx + C e.
            let signals: Vec<SMatrix<f64, 3, NS>> = us
                .iter()
                .zip(&rows)
                .map(|(u, row)| {
                    let y = c * (row.v - row.a * p);
                    let mut h = SMatrix::<f64, 3, NX>::zeros();
                    h.fixed_view_mut::<3, 3>(0, 0).copy_from(&skew(&y));
                    h.fixed_view_mut::<3, NP>(0, 3).copy_from(&(c * row.a));
                    let mut sig = SMatrix::<f64, 3, NS>::zeros();
                    sig.set_column(0, &(u - y));
                    sig.fixed_view_mut::<3, NX>(0, 1).copy_from(&h);
                    sig
                })
                .collect();
            let (mut nm, mut rhs, chi2) = if pr.correlated_residuals {
                // The noise model lives in ib0: Cᵀ r = −Cᵀ H dx + e.
                let ct = c.transpose();
                let ib0: Vec<SMatrix<f64, 3, NS>> = signals.iter().map(|g| ct * g).collect();
                noise.whitened_normal_equations(&rows, &ib0, inflation)
            } else {
                independent_normal_equations(&rows, &signals, pr, inflation)
            };
            for j in 0..NP {
                nm[(3 + j, 3 + j)] += lam[j];
                rhs[3 + j] -= lam[j] * p[j];
            }
            let Some(inv) = nm.try_inverse() else {
                return Err(AlignError::Singular(
                    "normal matrix of the multi-epoch fit is singular".into(),
                ));
            };
            let dx = inv * rhs;
            if !dx.iter().all(|x| x.is_finite()) {
                return Err(AlignError::Singular("multi-epoch fit diverged".into()));
            }
            let alpha = Vector3::new(dx[0], dx[1], dx[2]);
            c = rotvec_to_quat(&alpha).to_rotation_matrix().into_inner() * c;
            p += dx.fixed_rows::<NP>(3);
            cov = inv;
            rms = (chi2 / (3 * rows.len()).max(1) as f64).sqrt();
        }
        Ok(BatchFit { c, p, cov, rms })
    }

    /// C_n^i(t) g^n at `pos` (ENU gravity [0, 0, −γ]).
    fn gravity_i(&self, pos: &Geodetic, t_ns: u64) -> Vector3<f64> {
        let c_ie = c_ie(secs(t_ns, self.t0_ns)).transpose(); // C_e^i
        c_ie * (earth::c_en(pos).transpose() * earth::gravity_enu(pos.lat_rad, pos.height_m))
    }

    /// Epochs up to k2 (all of them before the window completes).
    fn window_len(&self) -> usize {
        self.k2
            .map_or(self.epochs.len(), |k| k + 1)
            .min(self.epochs.len())
    }

    /// The body velocity at every epoch up to k2: the LDV's where it measured, and across a
    /// dropout the IMU's, integrated from the last epoch with the specific-force equation the
    /// solve rests on, v^ib0(t) = v^ib0(t_a) + ∫C_b^ib0 f^b dt + C_i^ib0 ∫C_n^i g^n dt
    /// (− C_i^ib0 ω_ie^i × C_ib0^i ∫v^ib0 dt with the refined model's Earth-rate term), now
    /// that C_ib0^i is known. Over a 15 s dropout a 20 µg accelerometer bias costs 3 mm/s.
    fn bridge_gaps(
        &self,
        c: &Matrix3<f64>,
        positions: &[Geodetic],
        earth_rate_term: bool,
        nu: &Nuisance,
    ) -> Vec<Vector3<f64>> {
        let b_a = Vector3::new(nu[3], nu[4], nu[5]);
        let ep = &self.epochs[..self.window_len()];
        let c_t = c.transpose();
        let w_ie_i = Vector3::new(0.0, 0.0, OMEGA_IE_RAD_PER_S);
        let mut out = Vec::with_capacity(ep.len());
        let mut prev_ib0 = Vector3::zeros();
        for (j, e) in ep.iter().enumerate() {
            let v_ib0 = if e.kind != EpochKind::Gap || j == 0 {
                e.q_ib0_b * (e.v_b - ldv_error(nu, &e.v_b))
            } else {
                let p = &ep[j - 1];
                let dt = secs(e.t_ns, p.t_ns);
                let g = 0.5
                    * dt
                    * (self.gravity_i(&positions[j - 1], p.t_ns)
                        + self.gravity_i(&positions[j], e.t_ns));
                let mut dv = (e.s_f - p.s_f) - (e.m - p.m) * b_a + c_t * g;
                if earth_rate_term {
                    dv -= c_t * w_ie_i.cross(&(c * prev_ib0)) * dt;
                }
                prev_ib0 + dv
            };
            out.push(e.q_ib0_b.inverse() * v_ib0);
            prev_ib0 = v_ib0;
        }
        out
    }

    /// Positions at every stored epoch (up to k2) from the epochs' velocity `v_b` (LDV, or
    /// bridged) and the attitude of eq (8) with the given C_ib0^i (trapezoidal in velocity).
    fn dead_reckon(&self, c: &Matrix3<f64>, v_b: &[Vector3<f64>]) -> Vec<Geodetic> {
        let n = self.window_len();
        let mut out = Vec::with_capacity(n);
        let mut pos = self.origin;
        let mut v_prev: Option<(u64, Vector3<f64>)> = None;
        for (e, v) in self.epochs[..n].iter().zip(v_b) {
            let v_n = eq8(&pos, self.t0_ns, e.t_ns, c, &e.q_ib0_b) * v;
            if let Some((tp, vp)) = v_prev {
                let r = earth::geodetic_rate(&pos, &(0.5 * (vp + v_n))) * secs(e.t_ns, tp);
                pos.lat_rad += r.x;
                pos.lon_rad += r.y;
                pos.height_m += r.z;
            }
            v_prev = Some((e.t_ns, v_n));
            out.push(pos);
        }
        out
    }
}

/// Nuisance errors of the multi-epoch fit: LDV scale, beam-plane pitch, mounting heading,
/// accelerometer bias (3), gyro bias (3), gyro yaw coupling (3) — the order of
/// [`AlignFit::sigma`].
pub const NP: usize = 12;
/// The fit's unknowns: the attitude correction α (3) and the nuisance errors.
const NX: usize = 3 + NP;
type Nuisance = SVector<f64, NP>;

/// Outcome of [`InertialFrameAlignment::fit_batch`].
struct BatchFit {
    c: Matrix3<f64>,
    p: Nuisance,
    cov: SMatrix<f64, NX, NX>,
    rms: f64,
}

/// The residual's signals per epoch: column 0 the residual, columns 1.. the Jacobian.
const NS: usize = 1 + NX;
/// The noise states of [`ResidualNoise`]: b (3), θ (3), E (3), c (3).
const NZ: usize = 12;

/// One epoch of the multi-epoch fit.
struct FitRow {
    /// V(t) of eq (20) [m/s].
    v: Vector3<f64>,
    /// How the nuisance errors move V here (relative to the first epoch).
    a: SMatrix<f64, 3, NP>,
    /// Variance of the LDV's white noise in C v at this epoch [m²/s²].
    white2: f64,
    /// Time since the first LDV epoch t_s [s].
    t_s: f64,
    /// ∫_{t_s}^{t} C_b^ib0 f^b dt [m/s].
    s_f: Vector3<f64>,
}

/// What makes eq (22)'s residual at one epoch correlated with the next: the IMU's noise
/// integrates (the accelerometer's into a random walk b of ∫C f dt; the gyro's into an attitude
/// random walk θ of C_b^ib0, which turns every later specific-force increment: E = ∫θ × C f dt,
/// the dominant one, since C f is g), the unmodelled velocity errors are first-order
/// Gauss–Markov (c, correlation time `corr_s`), and only the LDV's own noise is white. The
/// first epoch's velocity error is subtracted from every V (eq 20), so it starts b. Weighed
/// as independent (the default, with a blanket inflation), these errors reach the heading at
/// a few hundredths of a degree unreported; with `AlignPriors::correlated_residuals` the fit
/// whitens the residuals and the Jacobian with a Kalman filter over this model (generalised
/// least squares, exact for it).
struct ResidualNoise {
    /// Gyro angle random walk PSD [rad²/s].
    q_gyro: f64,
    /// Accelerometer velocity random walk PSD [m²/s³].
    q_accel: f64,
    /// Variance of the unmodelled velocity errors [m²/s²].
    floor2: f64,
    /// Their correlation time [s].
    corr_s: f64,
    /// White-noise variance of the first epoch [m²/s²].
    first_white2: f64,
    /// From t₀ (C_b^ib0 = I) to the first LDV epoch [s]: θ's start.
    lead_s: f64,
}

impl ResidualNoise {
    /// Covariance of the noise states at the first LDV epoch (state order b, θ, E, c).
    fn initial_covariance(&self) -> SMatrix<f64, NZ, NZ> {
        let i3 = Matrix3::identity();
        let mut pz = SMatrix::<f64, NZ, NZ>::zeros();
        pz.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&(i3 * (self.first_white2 + self.floor2)));
        pz.fixed_view_mut::<3, 3>(3, 3)
            .copy_from(&(i3 * (self.q_gyro * self.lead_s)));
        pz.fixed_view_mut::<3, 3>(9, 9)
            .copy_from(&(i3 * self.floor2));
        // b starts as minus the first epoch's error, part of which is c's value there.
        pz.fixed_view_mut::<3, 3>(0, 9)
            .copy_from(&(i3 * -self.floor2));
        pz.fixed_view_mut::<3, 3>(9, 0)
            .copy_from(&(i3 * -self.floor2));
        pz
    }

    /// The residual's correlated part, b + E + c.
    fn measurement() -> SMatrix<f64, 3, NZ> {
        let i3 = Matrix3::identity();
        let mut hm = SMatrix::<f64, 3, NZ>::zeros();
        hm.fixed_view_mut::<3, 3>(0, 0).copy_from(&i3);
        hm.fixed_view_mut::<3, 3>(0, 6).copy_from(&i3);
        hm.fixed_view_mut::<3, 3>(0, 9).copy_from(&i3);
        hm
    }

    /// Transition and process noise over `dt` [s] in which ∫C f dt grew by `ds` [m/s]: E gains
    /// θ × ΔS, and θ's own growth inside the interval adds the Q terms of an integrated random
    /// walk (C f taken constant over the interval).
    fn transition(
        &self,
        dt: f64,
        ds: &Vector3<f64>,
    ) -> (SMatrix<f64, NZ, NZ>, SMatrix<f64, NZ, NZ>) {
        let i3 = Matrix3::identity();
        let phi = if self.corr_s > 0.0 {
            (-dt / self.corr_s).exp()
        } else {
            0.0
        };
        let sk = -skew(ds); // ∂E/∂θ over the interval, −[ΔS×]
        let mut f = SMatrix::<f64, NZ, NZ>::identity();
        f.fixed_view_mut::<3, 3>(6, 3).copy_from(&sk);
        f.fixed_view_mut::<3, 3>(9, 9).copy_from(&(i3 * phi));
        let mut q = SMatrix::<f64, NZ, NZ>::zeros();
        q.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&(i3 * (self.q_accel * dt)));
        q.fixed_view_mut::<3, 3>(3, 3)
            .copy_from(&(i3 * (self.q_gyro * dt)));
        let e_theta = sk * (self.q_gyro * dt / 2.0);
        q.fixed_view_mut::<3, 3>(6, 3).copy_from(&e_theta);
        q.fixed_view_mut::<3, 3>(3, 6)
            .copy_from(&e_theta.transpose());
        q.fixed_view_mut::<3, 3>(6, 6)
            .copy_from(&(sk * sk.transpose() * (self.q_gyro * dt / 3.0)));
        q.fixed_view_mut::<3, 3>(9, 9)
            .copy_from(&(i3 * (self.floor2 * (1.0 - phi * phi))));
        (f, q)
    }

    /// Runs the noise model's Kalman filter over the epochs, applying it to every signal
    /// (residual and Jacobian columns) alike; returns the normal matrix Σ ν_Hᵀ S⁻¹ ν_H, the
    /// right-hand side −Σ ν_Hᵀ S⁻¹ ν_r and the residual's χ² Σ ν_rᵀ S⁻¹ ν_r.
    fn whitened_normal_equations(
        &self,
        rows: &[FitRow],
        signals: &[SMatrix<f64, 3, NS>],
        inflation: f64,
    ) -> (SMatrix<f64, NX, NX>, SVector<f64, NX>, f64) {
        let i3 = Matrix3::identity();
        let mut pz = self.initial_covariance();
        let mut xs = SMatrix::<f64, NZ, NS>::zeros();
        let hm = Self::measurement();
        let mut nm = SMatrix::<f64, NX, NX>::zeros();
        let mut rhs = SVector::<f64, NX>::zeros();
        let mut chi2 = 0.0;
        let (mut t_prev, mut s_prev) = (0.0, Vector3::zeros());
        for (row, sig) in rows.iter().zip(signals) {
            let dt = (row.t_s - t_prev).max(0.0);
            let ds: Vector3<f64> = row.s_f - s_prev;
            (t_prev, s_prev) = (row.t_s, row.s_f);
            let (f, q) = self.transition(dt, &ds);
            xs = f * xs;
            pz = f * pz * f.transpose() + q;
            // A stopped LDV has no white noise; keep S invertible regardless.
            let r = i3 * (row.white2 * inflation).max(1e-12);
            let nu = sig - hm * xs;
            let s = hm * pz * hm.transpose() + r;
            // S ≥ R > 0: only non-finite input fails here, and the fit's step check catches it.
            let Some(s_inv) = s.try_inverse() else {
                continue;
            };
            let k = pz * hm.transpose() * s_inv;
            xs += k * nu;
            let ikh = SMatrix::<f64, NZ, NZ>::identity() - k * hm;
            pz = ikh * pz * ikh.transpose() + k * r * k.transpose();
            let nu_r = nu.column(0);
            let nu_h = nu.fixed_view::<3, NX>(0, 1);
            nm += nu_h.transpose() * s_inv * nu_h;
            rhs -= nu_h.transpose() * s_inv * nu_r;
            chi2 += (nu_r.transpose() * s_inv * nu_r)[(0, 0)];
        }
        (nm, rhs, chi2)
    }
}

/// The fit's normal equations with the epochs weighed as independent (`AlignPriors::
/// correlated_residuals` off, the default): each epoch's noise is the LDV's plus the floor,
/// and epochs closer than the errors' correlation time weigh as one (`inflation`). Arguments
/// and results as [`ResidualNoise::whitened_normal_equations`] (the signals in the i frame).
fn independent_normal_equations(
    rows: &[FitRow],
    signals: &[SMatrix<f64, 3, NS>],
    pr: &AlignPriors,
    inflation: f64,
) -> (SMatrix<f64, NX, NX>, SVector<f64, NX>, f64) {
    let mut nm = SMatrix::<f64, NX, NX>::zeros();
    let mut rhs = SVector::<f64, NX>::zeros();
    let mut chi2 = 0.0;
    for (row, sig) in rows.iter().zip(signals) {
        let sig2 = row.white2 + pr.velocity_noise_floor_m_per_s.powi(2);
        let r = sig.column(0);
        let h = sig.fixed_view::<3, NX>(0, 1);
        let w = 1.0 / (sig2 * inflation);
        nm += h.transpose() * h * w;
        rhs -= h.transpose() * r * w;
        chi2 += r.norm_squared() / sig2;
    }
    (nm, rhs, chi2)
}

/// How each nuisance error moves C_b^ib0 v^b − ∫C f dt at an epoch (V is this minus its value
/// at the first epoch): columns scale, pitch, heading, accelerometer bias, gyro bias.
fn sensitivity(e: &Epoch) -> SMatrix<f64, 3, NP> {
    let c = e.q_ib0_b.to_rotation_matrix().into_inner();
    let cv = c * e.v_b;
    let mut a = SMatrix::<f64, 3, NP>::zeros();
    a.set_column(0, &cv);
    a.set_column(1, &(c * Vector3::x().cross(&e.v_b)));
    a.set_column(2, &(-(c * Vector3::z().cross(&e.v_b))));
    a.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-e.m));
    a.fixed_view_mut::<3, 3>(0, 6)
        .copy_from(&(-(skew(&cv) * e.m) - e.n));
    a.fixed_view_mut::<3, 3>(0, 9)
        .copy_from(&(-(skew(&cv) * e.mz) - e.nz));
    a
}

/// The LDV part of the nuisance errors as a body-velocity error at velocity `v`.
fn ldv_error(p: &Nuisance, v: &Vector3<f64>) -> Vector3<f64> {
    p[0] * v + p[1] * Vector3::x().cross(v) - p[2] * Vector3::z().cross(v)
}

/// The gyro bias of the nuisance errors.
fn gyro_part(p: &Nuisance) -> Vector3<f64> {
    Vector3::new(p[6], p[7], p[8])
}

/// The gyro yaw coupling of the nuisance errors.
fn yaw_part(p: &Nuisance) -> Vector3<f64> {
    Vector3::new(p[9], p[10], p[11])
}

/// eq (10): C_i^e after `dt_s` seconds of Earth rotation.
fn c_ie(dt_s: f64) -> Matrix3<f64> {
    let (s, c) = (OMEGA_IE_RAD_PER_S * dt_s).sin_cos();
    Matrix3::new(c, s, 0.0, -s, c, 0.0, 0.0, 0.0, 1.0)
}

/// eq (8): C_b^n = C_e^n(pos) C_i^e(t) C_ib0^i C_b^ib0(t).
fn eq8(
    pos: &Geodetic,
    t0_ns: u64,
    t_ns: u64,
    c_i_ib0: &Matrix3<f64>,
    q_ib0_b: &UnitQuaternion<f64>,
) -> Matrix3<f64> {
    earth::c_en(pos) * c_ie(secs(t_ns, t0_ns)) * c_i_ib0 * q_ib0_b.to_rotation_matrix().into_inner()
}

/// eq (19) integrated analytically (eq 21) from `t_a_s` to `t_b_s` (seconds after t₀), with
/// the n frame frozen at the origin (eq 11) and gravity magnitude `g`:
/// C_n^i g^n = −g [cos L cos(λ + ω t), cos L sin(λ + ω t), sin L], so
/// U = −g [cos L (sin b − sin a)/ω, −cos L (cos b − cos a)/ω, sin L (t_b − t_a)].
/// The differences use product formulas so that they stay exact for ω Δt ≪ 1.
pub fn gravity_integral_origin(
    lat_rad: f64,
    lon_rad: f64,
    g: f64,
    t_a_s: f64,
    t_b_s: f64,
) -> Vector3<f64> {
    let w = OMEGA_IE_RAD_PER_S;
    let a = lon_rad + w * t_a_s;
    let b = lon_rad + w * t_b_s;
    let (mid, half) = (0.5 * (a + b), 0.5 * (b - a));
    let sh = half.sin();
    let dsin = 2.0 * mid.cos() * sh; // sin b − sin a
    let dcos = -2.0 * mid.sin() * sh; // cos b − cos a
    let (sl, cl) = lat_rad.sin_cos();
    -g * Vector3::new(cl * dsin / w, -cl * dcos / w, sl * (t_b_s - t_a_s))
}

/// eq (24): C_ib0^i = [U1ᵀ; U2ᵀ; (U1×U2)ᵀ]⁻¹ [V1ᵀ; V2ᵀ; (V1×V2)ᵀ], then orthonormalised.
/// Returns (C, angle between U1 and U2, ‖C_rawᵀ C_raw − I‖_F).
///
/// Orthonormalisation: with noisy data the raw matrix is not a rotation. It is replaced by the
/// nearest rotation in the Frobenius norm, the orthogonal polar factor U Vᵀ of its SVD (with
/// the sign of the smallest singular direction flipped if det < 0). This spreads the
/// correction over all three axes instead of favouring one row, as Gram–Schmidt would.
fn solve_eq24(
    u1: &Vector3<f64>,
    u2: &Vector3<f64>,
    v1: &Vector3<f64>,
    v2: &Vector3<f64>,
    min_angle: f64,
) -> Result<(Matrix3<f64>, f64, f64), AlignError> {
    let (n1, n2) = (u1.norm(), u2.norm());
    if !(n1 > 0.0 && n2 > 0.0 && n1.is_finite() && n2.is_finite()) {
        return Err(AlignError::Singular(
            "gravity integral U is zero or not finite".into(),
        ));
    }
    let u3 = u1.cross(u2);
    let angle = u3.norm().atan2(u1.dot(u2));
    if angle.is_nan() || angle < min_angle {
        return Err(AlignError::Degenerate {
            angle_rad: angle,
            min_rad: min_angle,
        });
    }
    let v3 = v1.cross(v2);
    let (m1, m2) = (v1.norm(), v2.norm());
    // The V vectors must show the same geometry as the U vectors; a factor-of-ten mismatch
    // means the data are not a vehicle under gravity (wrong units, missing samples...).
    if !(m1.is_finite()
        && m2.is_finite()
        && m1 > 0.1 * n1
        && m1 < 10.0 * n1
        && m2 > 0.1 * n2
        && m2 < 10.0 * n2)
    {
        return Err(AlignError::Singular(format!(
            "velocity integrals |V1| = {m1:.3e}, |V2| = {m2:.3e} inconsistent with gravity \
             integrals |U1| = {n1:.3e}, |U2| = {n2:.3e} m/s"
        )));
    }
    let mu = Matrix3::from_rows(&[u1.transpose(), u2.transpose(), u3.transpose()]);
    let mv = Matrix3::from_rows(&[v1.transpose(), v2.transpose(), v3.transpose()]);
    let mu_inv = mu
        .try_inverse()
        .ok_or_else(|| AlignError::Singular("matrix of U vectors is singular".into()))?;
    let raw = mu_inv * mv;
    let defect = (raw.transpose() * raw - Matrix3::identity()).norm();
    let c = nearest_rotation(&raw)
        .ok_or_else(|| AlignError::Singular("eq (24) matrix cannot be orthonormalised".into()))?;
    Ok((c, angle, defect))
}

/// Wahba's problem: the rotation C minimising Σ |U_k − C V_k|² (equal weights: the velocity
/// errors the fit has to absorb are of one size whatever the epoch, so the long late U's
/// carry most of the geometry, as they should). With B = Σ U_k V_kᵀ = P S Qᵀ, the optimum
/// is C = P diag(1, 1, det P det Q) Qᵀ — exact, with no linearisation and no orthonormalising
/// of a raw matrix. Returns (C, the largest angle between the first U and any other, RMS
/// residual / RMS |U|).
fn solve_wahba(
    us: &[Vector3<f64>],
    vs: &[Vector3<f64>],
    min_angle: f64,
) -> Result<(Matrix3<f64>, f64, f64), AlignError> {
    let (Some(first), Some(last)) = (us.first(), us.last()) else {
        return Err(AlignError::Singular("no epochs to fit".into()));
    };
    if !us.iter().chain(vs).all(|x| x.iter().all(|c| c.is_finite())) {
        return Err(AlignError::Singular(
            "gravity or velocity integrals are not finite".into(),
        ));
    }
    let angle = us
        .iter()
        .map(|u| u.cross(first).norm().atan2(u.dot(first)))
        .fold(0.0, f64::max);
    if angle.is_nan() || angle < min_angle {
        return Err(AlignError::Degenerate {
            angle_rad: angle,
            min_rad: min_angle,
        });
    }
    let (nu, nv) = (last.norm(), vs[vs.len() - 1].norm());
    // Same plausibility test as eq (24): V must look like a vehicle under gravity.
    if !(nv > 0.1 * nu && nv < 10.0 * nu) {
        return Err(AlignError::Singular(format!(
            "velocity integral |V| = {nv:.3e} inconsistent with the gravity integral |U| = \
             {nu:.3e} m/s"
        )));
    }
    let b: Matrix3<f64> = us.iter().zip(vs).map(|(u, v)| u * v.transpose()).sum();
    let svd = b.svd(true, true);
    let (Some(p), Some(qt)) = (svd.u, svd.v_t) else {
        return Err(AlignError::Singular(
            "SVD of the attitude profile failed".into(),
        ));
    };
    let mut d = Matrix3::identity();
    if (p * qt).determinant() < 0.0 {
        d[(2, 2)] = -1.0; // singular values are sorted: flip the weakest direction
    }
    let c = p * d * qt;
    let (mut r2, mut u2) = (0.0, 0.0);
    for (u, v) in us.iter().zip(vs) {
        r2 += (u - c * v).norm_squared();
        u2 += u.norm_squared();
    }
    Ok((c, angle, (r2 / u2).sqrt()))
}

/// Nearest rotation (Frobenius) to `m`: the polar factor from the SVD.
fn nearest_rotation(m: &Matrix3<f64>) -> Option<Matrix3<f64>> {
    if !m.iter().all(|x| x.is_finite()) {
        return None;
    }
    let svd = m.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let mut d = Matrix3::identity();
    if (u * vt).determinant() < 0.0 {
        d[(2, 2)] = -1.0; // singular values are sorted: flip the weakest direction
    }
    Some(u * d * vt)
}

/// Stationary analytic coarse alignment (double-vector / TRIAD with gravity as the primary
/// vector) from the window means of specific force `mean_f_b` [m/s²] and angular rate
/// `mean_w_b` [rad/s].
///
/// Parked, f^n = [0, 0, g] (up) and ω^n = [0, Ω cos L, Ω sin L], so in the body frame
/// up = f/|f|, east ∝ ω × up, north = up × east, and C_b^n has rows eastᵀ, northᵀ, upᵀ.
/// Levelling uses gravity alone; the heading comes from the horizontal Earth rate, so a gyro
/// bias ε_E on the east axis tilts the east vector by ε_E/(Ω cos L): the classic heading limit.
/// `lat_rad` checks that the rates look like a stationary vehicle at that latitude.
pub fn coarse_align_stationary(
    mean_f_b: &Vector3<f64>,
    mean_w_b: &Vector3<f64>,
    lat_rad: f64,
) -> Result<Matrix3<f64>, AlignError> {
    if !(mean_f_b.iter().all(|x| x.is_finite())
        && mean_w_b.iter().all(|x| x.is_finite())
        && lat_rad.is_finite())
    {
        return Err(AlignError::Input(InputError::NonFinite {
            what: "stationary alignment input",
        }));
    }
    let g = earth::normal_gravity(lat_rad, 0.0);
    let fmag = mean_f_b.norm();
    if (fmag - g).abs() > 0.05 * g {
        return Err(AlignError::NotStationary(format!(
            "mean specific force {fmag:.4} m/s^2 is not gravity ({g:.4} m/s^2)"
        )));
    }
    let expected_h = OMEGA_IE_RAD_PER_S * lat_rad.cos();
    if expected_h < OMEGA_IE_RAD_PER_S * 0.05 {
        return Err(AlignError::NotStationary(format!(
            "latitude {:.2} deg is too close to a pole for gyrocompassing",
            lat_rad.to_degrees()
        )));
    }
    let up = mean_f_b / fmag;
    let east_raw = mean_w_b.cross(&up); // |ω_h| along east
    let horiz = east_raw.norm();
    if !(horiz > 0.25 * expected_h && horiz < 4.0 * expected_h) {
        return Err(AlignError::NotStationary(format!(
            "horizontal angular rate {horiz:.3e} rad/s is not Earth rate ({expected_h:.3e} rad/s): \
             the vehicle is moving or the gyro bias is too large"
        )));
    }
    let east = east_raw / horiz;
    let north = up.cross(&east);
    Ok(Matrix3::from_rows(&[
        east.transpose(),
        north.transpose(),
        up.transpose(),
    ]))
}

/// Mean specific force and angular rate [m/s², rad/s] over a slice of increments (for
/// [`coarse_align_stationary`]).
pub fn mean_rates(incs: &[Increment]) -> Result<(Vector3<f64>, Vector3<f64>), AlignError> {
    let mut dv = Vector3::zeros();
    let mut dth = Vector3::zeros();
    let mut t = 0.0;
    for inc in incs {
        inc.validate()?;
        dv += inc.dv;
        dth += inc.dtheta;
        t += inc.dt_s;
    }
    if t <= 0.0 {
        return Err(AlignError::NotStationary("no IMU data to average".into()));
    }
    Ok((dv / t, dth / t))
}

/// Seconds from `from_ns` to `to_ns` (`to ≥ from` in every use).
fn secs(to_ns: u64, from_ns: u64) -> f64 {
    (to_ns as i128 - from_ns as i128) as f64 * 1e-9
}

/// Position of `t` in [a, b] as a fraction (0 for an empty interval).
fn frac(t: u64, a: u64, b: u64) -> f64 {
    if b > a {
        ((t.saturating_sub(a)) as f64 / (b - a) as f64).clamp(0.0, 1.0)
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The Kalman-filter whitening of the fit's residuals is generalised least squares: the
    /// same normal equations as weighing the stacked epochs with the inverse of their full
    /// covariance, built here directly from the state-space model (unconditional state
    /// covariance propagated epoch to epoch, cross-covariance Φ P between epochs).
    #[test]
    fn whitened_fit_equals_dense_generalised_least_squares() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Uniform};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let unit = Uniform::new(0.0, 1.0).expect("unit interval");
        // Noise magnitudes scaled up from the replica's so every term matters at this size.
        let noise = ResidualNoise {
            q_gyro: 1e-8,
            q_accel: 1e-6,
            floor2: 4e-6,
            corr_s: 1.5,
            first_white2: 2e-5,
            lead_s: 3.0,
        };
        let n = 25;
        let mut rows = Vec::new();
        let mut signals = Vec::new();
        let (mut t, mut s_f) = (0.0_f64, Vector3::zeros());
        for k in 0..n {
            t += 0.2 + 0.8 * unit.sample(&mut rng);
            s_f += Vector3::new(0.3 * unit.sample(&mut rng), -0.2, 9.8) * t.min(1.0);
            rows.push(FitRow {
                v: Vector3::zeros(),
                a: SMatrix::zeros(),
                white2: 1e-5 * (1.0 + k as f64 % 3.0),
                t_s: t,
                s_f,
            });
            signals.push(SMatrix::<f64, 3, NS>::from_fn(|_, _| {
                unit.sample(&mut rng) - 0.5
            }));
        }
        let (nm, rhs, chi2) = noise.whitened_normal_equations(&rows, &signals, 1.0);

        // Dense: Σ_ij = Hm Φ(j←i) P_i Hmᵀ (+ R_i on the diagonal), P_i unconditional.
        let hm = ResidualNoise::measurement();
        let mut p_un = Vec::new();
        let mut phis = Vec::new();
        let (mut prev, mut tp, mut sp) = (noise.initial_covariance(), 0.0, Vector3::zeros());
        for row in &rows {
            let (f, q) = noise.transition(row.t_s - tp, &(row.s_f - sp));
            (tp, sp) = (row.t_s, row.s_f);
            prev = f * prev * f.transpose() + q;
            p_un.push(prev);
            phis.push(f);
        }
        let m = 3 * n;
        let mut sigma = nalgebra::DMatrix::<f64>::zeros(m, m);
        for i in 0..n {
            let mut phi = SMatrix::<f64, NZ, NZ>::identity();
            for j in i..n {
                if j > i {
                    phi = phis[j] * phi;
                }
                let block = hm * phi * p_un[i] * hm.transpose();
                for a in 0..3 {
                    for b in 0..3 {
                        sigma[(3 * j + a, 3 * i + b)] = block[(a, b)];
                        sigma[(3 * i + b, 3 * j + a)] = block[(a, b)];
                    }
                }
            }
            for a in 0..3 {
                sigma[(3 * i + a, 3 * i + a)] += rows[i].white2;
            }
        }
        let mut y = nalgebra::DVector::<f64>::zeros(m);
        let mut h = nalgebra::DMatrix::<f64>::zeros(m, NX);
        for (i, sig) in signals.iter().enumerate() {
            for a in 0..3 {
                y[3 * i + a] = sig[(a, 0)];
                for c in 0..NX {
                    h[(3 * i + a, c)] = sig[(a, 1 + c)];
                }
            }
        }
        let chol = sigma.cholesky().expect("Σ positive definite");
        let wh = chol.solve(&h);
        let wy = chol.solve(&y);
        let nm_dense = h.transpose() * &wh;
        let rhs_dense = -(h.transpose() * &wy);
        let chi2_dense = (y.transpose() * &wy)[(0, 0)];
        let scale = nm_dense.abs().max();
        for r in 0..NX {
            for c in 0..NX {
                assert!(
                    (nm[(r, c)] - nm_dense[(r, c)]).abs() <= 1e-9 * scale,
                    "normal matrix ({r}, {c}): {} against {}",
                    nm[(r, c)],
                    nm_dense[(r, c)]
                );
            }
            assert!((rhs[r] - rhs_dense[r]).abs() <= 1e-9 * scale, "rhs {r}");
        }
        assert!(
            (chi2 - chi2_dense).abs() <= 1e-9 * chi2_dense,
            "χ² {chi2} against {chi2_dense}"
        );
    }
    use crate::attitude::{Euler, attitude_error, euler_to_dcm};

    const T0_NS: u64 = 1_000_000_000;
    const IMU_DT_NS: u64 = 5_000_000; // 200 Hz
    const LDV_DT_NS: u64 = 10_000_000; // 100 Hz
    const LDV_OFFSET_NS: u64 = 3_000_000; // LDV epochs fall inside IMU intervals

    fn origin() -> Geodetic {
        Geodetic::from_deg(28.2, 112.9, 50.0)
    }

    fn deg3(v: &Vector3<f64>) -> [f64; 3] {
        [v.x.to_degrees(), v.y.to_degrees(), v.z.to_degrees()]
    }

    /// Feeds interleaved IMU and LDV samples produced by `imu(t_start_ns, t_end_ns)` and
    /// `ldv(t_ns)` until the alignment completes.
    fn run(
        cfg: AlignConfig,
        imu: &mut dyn FnMut(u64, u64) -> (Vector3<f64>, Vector3<f64>),
        ldv: &mut dyn FnMut(u64) -> Vector3<f64>,
    ) -> Result<AlignmentResult, AlignError> {
        feed_all(cfg, imu, ldv)?.solve()
    }

    fn feed_all(
        cfg: AlignConfig,
        imu: &mut dyn FnMut(u64, u64) -> (Vector3<f64>, Vector3<f64>),
        ldv: &mut dyn FnMut(u64) -> Vector3<f64>,
    ) -> Result<InertialFrameAlignment, AlignError> {
        let mut al = InertialFrameAlignment::new(cfg, origin(), T0_NS)?;
        let mut t_ldv = T0_NS + LDV_OFFSET_NS;
        let mut t = T0_NS;
        while !al.is_complete() {
            let t1 = t + IMU_DT_NS;
            let (dth, dv) = imu(t, t1);
            al.feed_imu(&Increment {
                t_ns: t1,
                dt_s: IMU_DT_NS as f64 * 1e-9,
                dtheta: dth,
                dv,
            })?;
            while t_ldv <= t1 + IMU_DT_NS && !al.is_complete() {
                // Up to one IMU interval ahead: exercises the pending queue.
                al.feed_velocity(t_ldv, ldv(t_ldv))?;
                t_ldv += LDV_DT_NS;
            }
            t = t1;
            if t > T0_NS + 4_000_000_000_000 {
                break;
            }
        }
        Ok(al)
    }

    fn stationary(cfg: AlignConfig, c_nb: Matrix3<f64>) -> Result<AlignmentResult, AlignError> {
        let o = origin();
        // Parked: the body turns with the Earth at a constant rate, f^b is constant, so the
        // increments ω dt and f dt are exact (constant axis: no coning, no sculling).
        let w_b = c_nb.transpose() * earth::omega_ie_enu(o.lat_rad);
        let f_b = -(c_nb.transpose() * earth::gravity_enu(o.lat_rad, o.height_m));
        run(
            cfg,
            &mut |a, b| {
                let dt = secs(b, a);
                (w_b * dt, f_b * dt)
            },
            &mut |_| Vector3::zeros(),
        )
    }

    #[test]
    fn stationary_inertial_frame_alignment_recovers_attitude() {
        let truth = euler_to_dcm(&Euler {
            pitch_rad: 3f64.to_radians(),
            roll_rad: -2f64.to_radians(),
            yaw_rad: 130f64.to_radians(),
        });
        for model in [AlignModel::Paper, AlignModel::Refined] {
            let cfg = AlignConfig {
                model,
                ..AlignConfig::default()
            };
            let r = stationary(cfg, truth).expect("alignment");
            let err = attitude_error(&r.c_nb, &truth);
            println!(
                "stationary {model:?}: attitude error [E, N, U] = {:?} deg, U angle {:.4} deg, \
                 defect {:.2e}",
                deg3(&err),
                r.u_angle_rad.to_degrees(),
                r.orthonormality_defect
            );
            assert!(err.amax() < 0.001f64.to_radians(), "{err:?}");
            // History and c_nb_at agree with the truth mid-window too.
            let mid = r.epochs[r.epochs.len() / 2];
            assert!(attitude_error(&mid.c_nb, &truth).amax() < 0.001f64.to_radians());
            let c = r
                .c_nb_at(mid.t_ns + 1_000_000, &origin())
                .expect("inside window");
            assert!(attitude_error(&c, &truth).amax() < 0.001f64.to_radians());
            assert!(r.c_nb_at(T0_NS + 400_000_000_000, &origin()).is_none());
        }
    }

    #[test]
    fn short_window_is_degenerate_not_a_panic() {
        let cfg = AlignConfig {
            window_s: 2.0,
            ..AlignConfig::default()
        };
        let r = stationary(cfg, Matrix3::identity());
        assert!(matches!(r, Err(AlignError::Degenerate { .. })), "{r:?}");
    }

    #[test]
    fn bad_config_and_inputs_are_refused() {
        let bad = AlignConfig {
            k1_fraction: 0.7,
            k2_fraction: 0.6,
            ..AlignConfig::default()
        };
        assert!(matches!(
            InertialFrameAlignment::new(bad, origin(), T0_NS),
            Err(AlignError::Config(_))
        ));
        let mut al = InertialFrameAlignment::new(AlignConfig::default(), origin(), T0_NS).unwrap();
        assert!(matches!(al.solve(), Err(AlignError::Incomplete { .. })));
        assert!(
            al.feed_velocity(T0_NS + 10, Vector3::new(f64::NAN, 0.0, 0.0))
                .is_err()
        );
        let inc = Increment {
            t_ns: T0_NS + IMU_DT_NS,
            dt_s: 0.005,
            dtheta: Vector3::new(0.0, f64::INFINITY, 0.0),
            dv: Vector3::zeros(),
        };
        assert!(al.feed_imu(&inc).is_err());
        let ok = Increment {
            dtheta: Vector3::zeros(),
            ..inc
        };
        al.feed_imu(&ok).unwrap();
        assert!(matches!(
            al.feed_imu(&ok),
            Err(InputError::TimeNotIncreasing { .. })
        ));
        al.feed_velocity(T0_NS + 4_000_000, Vector3::zeros())
            .unwrap();
        assert!(
            al.feed_velocity(T0_NS + 4_000_000, Vector3::zeros())
                .is_err()
        );
    }

    /// A moving vehicle over the real (rotating, ellipsoidal) Earth. The truth is written in
    /// ECEF: position r(t) = r₀ + C_n0^e p(t) with p(t) analytic in the start's ENU frame, the
    /// body attitude C_b^e = C_n0^e C(Euler(t)) analytic. Then ω_ib^b, f^b and v^b follow in
    /// closed form at any instant; the increments are their integrals by 4-point
    /// Gauss–Legendre quadrature per 5 ms interval (error ≪ 1e-12 for these smooth motions).
    /// Not closed-form increments, but exact to double precision for the alignment's purpose.
    struct Moving {
        r0: Vector3<f64>,
        c_e_n0: Matrix3<f64>,
    }

    impl Moving {
        fn new() -> Self {
            let o = origin();
            Self {
                r0: earth::geodetic_to_ecef(&o),
                c_e_n0: earth::c_en(&o).transpose(),
            }
        }

        /// (p, ṗ, p̈) in the start's ENU frame: ~10 m/s north-east with weaving and a hump.
        fn path(t: f64) -> [Vector3<f64>; 3] {
            use core::f64::consts::TAU;
            let (w1, a1) = (TAU / 100.0, 40.0);
            let (w2, a2) = (TAU / 150.0, 30.0);
            let (w3, a3) = (TAU / 50.0, 1.0);
            let p = Vector3::new(
                6.0 * t + a1 * (w1 * t).sin(),
                8.0 * t + a2 * (1.0 - (w2 * t).cos()),
                a3 * (w3 * t).sin(),
            );
            let v = Vector3::new(
                6.0 + a1 * w1 * (w1 * t).cos(),
                8.0 + a2 * w2 * (w2 * t).sin(),
                a3 * w3 * (w3 * t).cos(),
            );
            let a = Vector3::new(
                -a1 * w1 * w1 * (w1 * t).sin(),
                a2 * w2 * w2 * (w2 * t).cos(),
                -a3 * w3 * w3 * (w3 * t).sin(),
            );
            [p, v, a]
        }

        /// Euler angles and their rates relative to the start's ENU frame: slow yaw swings
        /// and body pitch/roll oscillation at the suspension frequencies.
        fn attitude(t: f64) -> (Euler, Vector3<f64>) {
            use core::f64::consts::TAU;
            let (wy, wp, wr) = (TAU / 120.0, TAU * 1.4, TAU * 1.2);
            let e = Euler {
                pitch_rad: 0.02 * (wp * t).sin(),
                roll_rad: 0.01 * (wr * t + 0.3).sin(),
                yaw_rad: -0.6 + 0.5 * (wy * t).sin(),
            };
            let rates = Vector3::new(
                0.02 * wp * (wp * t).cos(),
                0.01 * wr * (wr * t + 0.3).cos(),
                0.5 * wy * (wy * t).cos(),
            );
            (e, rates)
        }

        /// (ω_ib^b, f^b, v^b, true C_b^n, position) at t seconds after t₀.
        fn at(
            &self,
            t: f64,
        ) -> (
            Vector3<f64>,
            Vector3<f64>,
            Vector3<f64>,
            Matrix3<f64>,
            Geodetic,
        ) {
            let [p, pd, pdd] = Self::path(t);
            let r = self.r0 + self.c_e_n0 * p;
            let rd = self.c_e_n0 * pd;
            let rdd = self.c_e_n0 * pdd;
            let pos = earth::ecef_to_geodetic(&r);
            let w_ie = Vector3::new(0.0, 0.0, OMEGA_IE_RAD_PER_S);
            let g_e = earth::c_en(&pos).transpose() * earth::gravity_enu(pos.lat_rad, pos.height_m);
            // f = r̈ + 2ω×ṙ − g in ECEF (normal gravity contains the centrifugal term).
            let f_e = rdd + 2.0 * w_ie.cross(&rd) - g_e;
            let (e, er) = Self::attitude(t);
            let c_n0b = euler_to_dcm(&e);
            let c_eb = self.c_e_n0 * c_n0b;
            // C = Rz(ψ)Rx(θ)Ry(γ) ⇒ ω_{n0 b}^b = Ryᵀ Rxᵀ ψ̇ e_z + Ryᵀ θ̇ e_x + γ̇ e_y.
            let ry = euler_to_dcm(&Euler {
                roll_rad: e.roll_rad,
                ..Euler::default()
            });
            let rx = euler_to_dcm(&Euler {
                pitch_rad: e.pitch_rad,
                ..Euler::default()
            });
            let w_nb = ry.transpose() * rx.transpose() * Vector3::new(0.0, 0.0, er.z)
                + ry.transpose() * Vector3::new(er.x, 0.0, 0.0)
                + Vector3::new(0.0, er.y, 0.0);
            let w_ib = c_eb.transpose() * w_ie + w_nb;
            (
                w_ib,
                c_eb.transpose() * f_e,
                c_eb.transpose() * rd,
                earth::c_en(&pos) * c_eb,
                pos,
            )
        }

        fn increments(&self, a_ns: u64, b_ns: u64) -> (Vector3<f64>, Vector3<f64>) {
            const X: [f64; 4] = [
                -0.861_136_311_594_052_6,
                -0.339_981_043_584_856_3,
                0.339_981_043_584_856_3,
                0.861_136_311_594_052_6,
            ];
            const W: [f64; 4] = [
                0.347_854_845_137_453_8,
                0.652_145_154_862_546_1,
                0.652_145_154_862_546_1,
                0.347_854_845_137_453_8,
            ];
            let (ta, tb) = (secs(a_ns, T0_NS), secs(b_ns, T0_NS));
            let (m, h) = (0.5 * (ta + tb), 0.5 * (tb - ta));
            let mut dth = Vector3::zeros();
            let mut dv = Vector3::zeros();
            for (x, w) in X.iter().zip(W.iter()) {
                let (wb, fb, ..) = self.at(m + h * x);
                dth += h * w * wb;
                dv += h * w * fb;
            }
            (dth, dv)
        }
    }

    #[test]
    fn moving_alignment_paper_versus_refined() {
        let truth = Moving::new();
        let al = feed_all(
            AlignConfig::default(),
            &mut |a, b| truth.increments(a, b),
            &mut |t| truth.at(secs(t, T0_NS)).2,
        )
        .expect("feeding");
        let mut err = Vec::new();
        for (name, moving_frame, earth_rate) in [
            ("paper (eq 11, eq 18)", false, false),
            ("paper + ω_ie×v term", false, true),
            ("paper + moving n frame", true, false),
            ("refined (both)", true, true),
        ] {
            let r = al.solve_with(moving_frame, earth_rate).expect("alignment");
            let (.., c_true, pos_true) = truth.at(secs(r.t_end_ns, T0_NS));
            let e = attitude_error(&r.c_nb, &c_true);
            // eq (8) evaluated with the true position (exact eq 9) isolates the solve's error.
            let c_at_true = r.c_nb_at(r.t_end_ns, &pos_true).expect("end epoch");
            let e_solve = attitude_error(&c_at_true, &c_true);
            println!(
                "moving, {name}: error [E, N, U] = {:?} deg; with the true position in eq (9): \
                 {:?} deg; defect {:.2e}",
                deg3(&e),
                deg3(&e_solve),
                r.orthonormality_defect
            );
            err.push(e_solve);
        }
        // Freezing the n frame (eq 11) makes the transport rate −v_N/R about east look like an
        // east gyro bias to the inertial-frame fit: heading error ≈ v_N / (R Ω cos L).
        let (rm, _) = earth::radii(origin().lat_rad);
        let predicted = 8.0 / (rm * OMEGA_IE_RAD_PER_S * origin().lat_rad.cos());
        println!(
            "predicted eq (11) heading error {:.3} deg",
            predicted.to_degrees()
        );
        assert!(
            (err[0].z.abs() / predicted - 1.0).abs() < 0.1,
            "{:?}",
            err[0]
        );
        // The ω_ie × v term alone is small: compare with and without it in the moving frame.
        let d_wie = (err[2] - err[3]).amax();
        println!("ω_ie×v term effect {:.2e} deg", d_wie.to_degrees());
        assert!(d_wie < 0.01f64.to_radians());
        assert!(err[3].amax() < 0.001f64.to_radians(), "{:?}", err[3]);
        let r = al.solve().expect("default model");
        assert_eq!(r.model, AlignModel::Paper);
    }

    #[test]
    fn coarse_stationary_heading_error_matches_gyro_bias_limit() {
        let o = origin();
        let truth = euler_to_dcm(&Euler {
            pitch_rad: 1.5f64.to_radians(),
            roll_rad: -0.8f64.to_radians(),
            yaw_rad: -40f64.to_radians(),
        });
        let f_b = -(truth.transpose() * earth::gravity_enu(o.lat_rad, 0.0));
        let w_n = earth::omega_ie_enu(o.lat_rad);
        // Unbiased: exact.
        let c = coarse_align_stationary(&f_b, &(truth.transpose() * w_n), o.lat_rad).unwrap();
        assert!(attitude_error(&c, &truth).amax() < 1e-12);
        // East gyro bias of 0.01 °/h: heading error ε_E / (Ω cos L) ≈ 0.0432°.
        let eps_e = (0.01f64 / 3600.0).to_radians();
        let w_b = truth.transpose() * (w_n + Vector3::new(eps_e, 0.0, 0.0));
        let c = coarse_align_stationary(&f_b, &w_b, o.lat_rad).unwrap();
        let err = attitude_error(&c, &truth);
        let limit = eps_e / (OMEGA_IE_RAD_PER_S * o.lat_rad.cos());
        println!(
            "coarse: error [E, N, U] = {:?} deg, limit {:.5} deg",
            deg3(&err),
            limit.to_degrees()
        );
        assert!(
            (err.z.abs() - limit).abs() < 1e-3 * limit,
            "{err:?} vs {limit}"
        );
        assert!(err.x.abs().max(err.y.abs()) < 1e-12);
        // Moving or nonsense data are refused.
        assert!(coarse_align_stationary(&(f_b * 1.3), &w_b, o.lat_rad).is_err());
        assert!(coarse_align_stationary(&f_b, &(w_b * 50.0), o.lat_rad).is_err());
        assert!(coarse_align_stationary(&f_b, &w_b, 89.9f64.to_radians()).is_err());
        assert!(coarse_align_stationary(&Vector3::new(f64::NAN, 0.0, 9.8), &w_b, 0.5).is_err());
    }
}
