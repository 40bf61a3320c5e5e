//! 15-state indirect (error-state) Kalman filter of the SINS/LDV system, eq (25)–(27).
//!
//! # State, eq (25), ENU
//! x = [φE φN φU, δvE δvN δvU, δL δλ δh, εx εy εz, ∇x ∇y ∇z] (the paper writes φ_D; in ENU the
//! third angle is about *up*). Units: rad, m/s, rad/rad/m, rad/s (gyro bias, body frame),
//! m/s² (accelerometer bias, body frame). [`idx`] names the blocks.
//!
//! Every error is "estimate minus truth": δv = v̂ − v, δL = L̂ − L, ε = (measured rate − true
//! rate) still left after the bias estimate is removed, and φ is the small rotation with
//! Ĉ_b^n = (I − [φ×]) C_b^n (`attitude::attitude_error`). φ is measured against the *true*
//! local-level frame, so the attitude equation carries δω_in^n terms driven by the velocity
//! and position errors (the "phi-angle" form of the ENU error model).
//!
//! # Model, eq (26)
//! ẋ = F x + G w with F = [F_N F_S; 0 0]: the 9×9 navigation block F_N (Earth rate, transport
//! rate, curvature and normal-gravity terms) and F_S = [−Ĉ_b^n 0; 0 Ĉ_b^n; 0 0] mapping the body
//! biases into attitude and velocity. The biases are random walks (zero rows in F). The noise
//! w = [gyro white (ARW), accelerometer white (VRW), gyro bias walk, accelerometer bias walk]
//! has the power spectral densities of [`KfConfig`]. The discrete step uses
//! Φ = I + F dt + (F dt)²/2 and the trapezoid Q_d = (Φ G Q Gᵀ Φᵀ + G Q Gᵀ) dt/2.
//!
//! # Yaw-rate coupling of the gyro triad (optional, beyond eq 25)
//! A filter with [`ErrorStateKf::with_gyro_z_coupling`] carries three more states,
//! μ = [m_xz, m_yz, s_z]: how much of the rate about body z reaches the x, y and z gyro outputs
//! beyond the identity (two non-orthogonality terms and the z scale factor of the triad's
//! ω̃ = (I + diag s + N) ω + b). On a car the rate about z is the only large one, so these are the
//! three triad errors that build up attitude error, in proportion to the angle turned; the
//! other six multiply pitch and roll rates that average out. Like the biases, μ is "what is
//! left after the estimate is removed": the compensated rate ω̃ − b̂ − μ̂ ω̃_z carries ε + μ ω_z,
//! so F gets −ω_z Ĉ_b^n in the attitude rows of μ's columns, and feedback adds μ to μ̂.
//!
//! # Measurement, eq (27)
//! z = v_INS^n − Ĉ_b^n v_LDV^b. See [`VelocityModel`] for the two H matrices.
//!
//! # Numerical contract
//! The update uses the Joseph form. P is symmetrised after every step and checked: a non-finite
//! entry resets P to the initial covariance, a non-positive variance or an impossible
//! correlation is repaired in place. Both are counted in [`CovarianceHealth`]; nothing here
//! panics or exits on bad data, and non-finite inputs are refused with an error naming them.

use nalgebra::{Cholesky, Matrix3, SMatrix, SVector, Vector3};
use thiserror::Error;

use crate::attitude::{rotvec_to_quat, skew};
use crate::earth::{self, Geodetic};
use crate::ldv::lever_arm_velocity;
use crate::state::NavState;

/// Number of filter states (eq 25).
pub const N: usize = 15;
/// Error-state vector.
pub type StateVector = SVector<f64, N>;
/// Error-state covariance / transition matrix.
pub type StateMatrix = SMatrix<f64, N, N>;

/// Index of each state block (first element) and of the single position states, eq (25).
pub mod idx {
    /// Attitude error φE, φN, φU [rad].
    pub const ATT: usize = 0;
    /// Velocity error δvE, δvN, δvU [m/s].
    pub const VEL: usize = 3;
    /// Position error δL, δλ [rad], δh [m].
    pub const POS: usize = 6;
    /// Latitude error δL [rad].
    pub const LAT: usize = 6;
    /// Longitude error δλ [rad].
    pub const LON: usize = 7;
    /// Height error δh [m].
    pub const HGT: usize = 8;
    /// Gyro bias εx, εy, εz, body frame [rad/s].
    pub const GYRO_BIAS: usize = 9;
    /// Accelerometer bias ∇x, ∇y, ∇z, body frame [m/s²].
    pub const ACCEL_BIAS: usize = 12;
    /// Size of the navigation block F_N of eq (26).
    pub const NAV: usize = 9;
}

/// Longest single prediction interval accepted [s]. The second-order Φ of eq (26) is accurate to
/// well below the noise for the ≤ 1 s steps of the Schuler-rate dynamics; longer gaps mean a lost
/// stream and must be handled by the caller, not silently extrapolated.
pub const MAX_PREDICT_S: f64 = 1.0;

/// Accumulated predictions are flushed automatically once they span this long [s], so that the
/// averaged F stays representative of the interval.
pub const MAX_PENDING_S: f64 = 0.2;

/// Relative variance floor used when a variance collapses to ≤ 0 (fraction of the initial
/// variance of that state).
const VARIANCE_FLOOR_REL: f64 = 1e-12;
/// Absolute floor, for states whose initial σ is zero.
const VARIANCE_FLOOR_ABS: f64 = 1e-40;

const DEG: f64 = core::f64::consts::PI / 180.0;
/// Standard gravity used for µg conversions [m/s²].
const G0: f64 = 9.806_65;

/// Errors of the filter. Every variant says what was wrong; none leaves the filter altered.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum FilterError {
    /// An input value was NaN or infinite.
    #[error("{what}[{index}] is not finite")]
    NonFinite {
        /// Which input.
        what: &'static str,
        /// Component (column-major linear index for matrices).
        index: usize,
    },
    /// The prediction interval is zero, negative or too long.
    #[error("prediction interval {dt_s} s is outside (0, {max_s}] s")]
    BadInterval {
        /// The offending interval [s].
        dt_s: f64,
        /// The largest accepted interval [s].
        max_s: f64,
    },
    /// The innovation covariance H P Hᵀ + R is not positive definite.
    #[error("innovation covariance is not positive definite (R must be a covariance)")]
    SingularInnovation,
    /// A configuration value is invalid.
    #[error("invalid filter configuration: {0}")]
    Config(String),
}

/// Which measurement matrix the LDV velocity update uses (eq 27).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum VelocityModel {
    /// H = [0₃ I₃ 0₃ₓ₉] exactly as printed under eq (27). It ignores that v_LDV^n was rotated
    /// with the *estimated* attitude, so an attitude error shows up in z but the filter can only
    /// explain it as a velocity error. Kept to reproduce the paper.
    Paper,
    /// H = [−[v_LDV^n ×]  I₃  0₃ₓ₉]. The default: z = v̂_INS − Ĉ_b^n v^b with
    /// Ĉ_b^n = (I − [φ×]) C_b^n gives z = δv + φ × v^n = δv − [v^n×] φ to first order, so the
    /// measurement does depend on φ (a 1 mrad heading error at 15 m/s is 15 mm/s of lateral
    /// velocity, larger than the LDV noise). Modelling it is what makes heading and the level
    /// angles observable from the LDV and keeps the filter consistent; leaving it out makes the
    /// filter push that residual into δv and the accelerometer biases.
    #[default]
    AttitudeCoupled,
}

/// The IMU error specification in the units data sheets (and docs/replica.md) use. Converted once
/// to SI by [`KfConfig::from_imu_spec`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuSpec {
    /// Constant gyro bias, 1σ per axis [°/h] (initial σ of the gyro-bias states).
    pub gyro_bias_deg_per_h: f64,
    /// Gyro angle random walk [°/√h].
    pub arw_deg_per_sqrt_h: f64,
    /// Constant accelerometer bias, 1σ per axis [µg].
    pub accel_bias_ug: f64,
    /// Accelerometer velocity random walk [µg/√Hz].
    pub vrw_ug_per_sqrt_hz: f64,
    /// Gyro bias instability: how far the bias may wander over `bias_instability_time_s` [°/h].
    pub gyro_bias_instability_deg_per_h: f64,
    /// Accelerometer bias instability over `bias_instability_time_s` [µg].
    pub accel_bias_instability_ug: f64,
    /// Time over which the instabilities above accumulate as a random walk [s].
    pub bias_instability_time_s: f64,
}

impl ImuSpec {
    /// The replica's navigation-grade RLG IMU (docs/replica.md, "IMU"): 0.005 °/h bias,
    /// 0.0008 °/√h ARW, 20 µg bias, 10 µg/√Hz VRW. docs/replica.md specifies constant biases only;
    /// the instabilities (0.001 °/h and 2 µg per hour, i.e. 20 % and 10 % of the constant bias)
    /// are filter tuning, not part of the scenario: they keep the bias states from freezing and
    /// leave room for the unmodelled scale-factor and misalignment errors.
    pub const REPLICA: ImuSpec = ImuSpec {
        gyro_bias_deg_per_h: 0.005,
        arw_deg_per_sqrt_h: 0.0008,
        accel_bias_ug: 20.0,
        vrw_ug_per_sqrt_hz: 10.0,
        gyro_bias_instability_deg_per_h: 0.001,
        accel_bias_instability_ug: 2.0,
        bias_instability_time_s: 3600.0,
    };
}

/// Initial 1σ errors (diagonal P₀), SI.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InitialSigmas {
    /// Attitude error φE, φN, φU [rad].
    pub att_rad: Vector3<f64>,
    /// Velocity error E, N, U [m/s].
    pub vel_m_per_s: Vector3<f64>,
    /// Position error E, N, U [m] (converted to δλ, δL at the initial position).
    pub pos_m: Vector3<f64>,
    /// Gyro bias, body axes [rad/s].
    pub gyro_bias_rad_per_s: Vector3<f64>,
    /// Accelerometer bias, body axes [m/s²].
    pub accel_bias_m_per_s2: Vector3<f64>,
}

/// Filter configuration, SI units throughout.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KfConfig {
    /// Initial covariance.
    pub initial: InitialSigmas,
    /// Gyro angle random walk per body axis (white rate noise) [rad/√s].
    pub arw_rad_per_sqrt_s: Vector3<f64>,
    /// Accelerometer velocity random walk per body axis [m/s/√s].
    pub vrw_m_per_s_per_sqrt_s: Vector3<f64>,
    /// Gyro bias random-walk driving noise [rad/s/√s].
    pub gyro_bias_rw_rad_per_s_per_sqrt_s: Vector3<f64>,
    /// Accelerometer bias random-walk driving noise [m/s²/√s].
    pub accel_bias_rw_m_per_s2_per_sqrt_s: Vector3<f64>,
    /// H model of the LDV velocity update.
    pub velocity_model: VelocityModel,
}

impl KfConfig {
    /// Builds the configuration from a data-sheet IMU spec and SI initial sigmas.
    ///
    /// Conversions: °/h → rad/s (× π/180/3600); °/√h → rad/√s (× π/180/60); µg → m/s²
    /// (× 9.80665e-6); µg/√Hz → m/s/√s (same factor: a PSD of (m/s²)²/Hz is (m/s)²/s). The bias
    /// walk density is instability/√T, so the walk grows by the instability over T.
    pub fn from_imu_spec(spec: &ImuSpec, initial_nav: InitialSigmas) -> Self {
        let dph = DEG / 3600.0;
        let ug = 1e-6 * G0;
        let sqrt_t = spec.bias_instability_time_s.max(f64::MIN_POSITIVE).sqrt();
        let mut initial = initial_nav;
        initial.gyro_bias_rad_per_s = Vector3::repeat(spec.gyro_bias_deg_per_h * dph);
        initial.accel_bias_m_per_s2 = Vector3::repeat(spec.accel_bias_ug * ug);
        Self {
            initial,
            arw_rad_per_sqrt_s: Vector3::repeat(spec.arw_deg_per_sqrt_h * DEG / 60.0),
            vrw_m_per_s_per_sqrt_s: Vector3::repeat(spec.vrw_ug_per_sqrt_hz * ug),
            gyro_bias_rw_rad_per_s_per_sqrt_s: Vector3::repeat(
                spec.gyro_bias_instability_deg_per_h * dph / sqrt_t,
            ),
            accel_bias_rw_m_per_s2_per_sqrt_s: Vector3::repeat(
                spec.accel_bias_instability_ug * ug / sqrt_t,
            ),
            velocity_model: VelocityModel::default(),
        }
    }

    /// The replica IMU with initial navigation errors typical after the in-motion alignment:
    /// attitude 0.005° level / 0.03° heading, velocity 0.05 m/s, position 1 m (tune freely;
    /// only the IMU part is fixed by docs/replica.md).
    pub fn replica() -> Self {
        Self::from_imu_spec(
            &ImuSpec::REPLICA,
            InitialSigmas {
                att_rad: Vector3::new(0.005 * DEG, 0.005 * DEG, 0.03 * DEG),
                vel_m_per_s: Vector3::repeat(0.05),
                pos_m: Vector3::repeat(1.0),
                gyro_bias_rad_per_s: Vector3::zeros(),
                accel_bias_m_per_s2: Vector3::zeros(),
            },
        )
    }

    fn validate(&self) -> Result<(), FilterError> {
        let i = &self.initial;
        let groups: [(&str, &Vector3<f64>); 9] = [
            ("initial attitude sigma", &i.att_rad),
            ("initial velocity sigma", &i.vel_m_per_s),
            ("initial position sigma", &i.pos_m),
            ("initial gyro bias sigma", &i.gyro_bias_rad_per_s),
            ("initial accelerometer bias sigma", &i.accel_bias_m_per_s2),
            ("ARW", &self.arw_rad_per_sqrt_s),
            ("VRW", &self.vrw_m_per_s_per_sqrt_s),
            (
                "gyro bias random walk",
                &self.gyro_bias_rw_rad_per_s_per_sqrt_s,
            ),
            (
                "accelerometer bias random walk",
                &self.accel_bias_rw_m_per_s2_per_sqrt_s,
            ),
        ];
        for (name, v) in groups {
            if let Some(bad) = v.iter().find(|x| !(x.is_finite() && **x >= 0.0)) {
                return Err(FilterError::Config(format!(
                    "{name} must be finite and >= 0, got {bad}"
                )));
            }
        }
        Ok(())
    }
}

/// χ² gate of a measurement update.
///
/// The vector gate rejects the whole measurement when its NIS yᵀS⁻¹y exceeds `vector_max_nis`
/// (M degrees of freedom). The optional component gate then drops single components whose
/// normalised innovation y_i²/S_ii exceeds `component_max_nis` (1 degree of freedom) and updates
/// with the rest; dropping a component is exact (it marginalises it out of R).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gate {
    /// Threshold on the vector NIS; `None` disables the vector gate.
    pub vector_max_nis: Option<f64>,
    /// Threshold on each component's y_i²/S_ii; `None` disables the component gate.
    pub component_max_nis: Option<f64>,
}

impl Gate {
    /// Vector gate at the 99.9 % χ² quantile for `dof` degrees of freedom (1–6), no component
    /// gate. `None` outside the table.
    pub fn p999(dof: usize) -> Option<Self> {
        chi2_999(dof).map(|t| Self {
            vector_max_nis: Some(t),
            component_max_nis: None,
        })
    }
}

/// 99.9 % quantile of χ² with 1–6 degrees of freedom (tabulated values).
pub fn chi2_999(dof: usize) -> Option<f64> {
    const T: [f64; 6] = [10.828, 13.816, 16.266, 18.467, 20.515, 22.458];
    dof.checked_sub(1).and_then(|i| T.get(i).copied())
}

/// What one measurement update did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UpdateReport<const M: usize> {
    /// Innovation y = z − H x̂ (before gating).
    pub innovation: SVector<f64, M>,
    /// Diagonal of S = H P Hᵀ + R.
    pub s_diag: SVector<f64, M>,
    /// Normalised innovation squared yᵀ S⁻¹ y of the full vector.
    pub nis: f64,
    /// Per-component y_i² / S_ii.
    pub component_nis: SVector<f64, M>,
    /// Which components entered the update.
    pub accepted: [bool; M],
    /// False if the whole vector was rejected (vector gate, or every component gated).
    pub applied: bool,
    /// The covariance needed a repair after this update (see [`CovarianceHealth`]).
    pub covariance_repaired: bool,
}

/// Running record of covariance repairs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CovarianceHealth {
    /// Times a variance or correlation was repaired in place.
    pub repairs: u64,
    /// Times P held a non-finite value and was reset to the initial covariance.
    pub resets: u64,
    /// The most recent predict/update needed a repair or reset.
    pub last_step_repaired: bool,
}

/// 1σ summary of the covariance in navigation units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sigmas {
    /// Attitude φE, φN, φU [rad].
    pub att_rad: Vector3<f64>,
    /// Velocity E, N, U [m/s].
    pub vel_m_per_s: Vector3<f64>,
    /// Position E, N, U [m].
    pub pos_m: Vector3<f64>,
    /// Residual gyro bias, body [rad/s].
    pub gyro_bias_rad_per_s: Vector3<f64>,
    /// Residual accelerometer bias, body [m/s²].
    pub accel_bias_m_per_s2: Vector3<f64>,
}

/// Saved filter: covariance and bias estimates, no navigation state (the error state is zero
/// after feedback, so P and the biases are everything the filter carries between runs).
/// Augmented filters keep the estimates of their extra states themselves.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Checkpoint<const S: usize = N> {
    /// Error-state covariance.
    pub p: SMatrix<f64, S, S>,
    /// Accumulated gyro bias estimate, body [rad/s].
    pub gyro_bias_rad_per_s: Vector3<f64>,
    /// Accumulated accelerometer bias estimate, body [m/s²].
    pub accel_bias_m_per_s2: Vector3<f64>,
    /// Accumulated yaw-rate coupling estimate μ̂ = [m_xz, m_yz, s_z] (zero without those
    /// states, see [`ErrorStateKf::with_gyro_z_coupling`]).
    pub gyro_z_coupling: Vector3<f64>,
}

/// Accumulated prediction inputs (time-weighted sums) awaiting one discrete step.
#[derive(Debug, Clone, Copy)]
struct Pending {
    dt_s: f64,
    c_dt: Matrix3<f64>,
    f_dt: Vector3<f64>,
    v_dt: Vector3<f64>,
    /// Σ of the compensated z gyro increments [rad] (the yaw-rate coupling's ω_z dt).
    wz_dt: f64,
    pos: Geodetic,
}

impl Pending {
    fn empty() -> Self {
        Self {
            dt_s: 0.0,
            c_dt: Matrix3::zeros(),
            f_dt: Vector3::zeros(),
            v_dt: Vector3::zeros(),
            wz_dt: 0.0,
            pos: Geodetic {
                lat_rad: 0.0,
                lon_rad: 0.0,
                height_m: 0.0,
            },
        }
    }
}

type Mat9 = SMatrix<f64, 9, 9>;
type Mat9x6 = SMatrix<f64, 9, 6>;
/// The yaw-rate coupling's block of Φ's top rows, and its first column in the state.
pub(crate) type Mat9x3 = SMatrix<f64, 9, 3>;

/// The SINS/LDV error-state Kalman filter with `S` states: the 15 of eq (25) first, then
/// `S − 15` augmented states (sensor parameters such as the LDV scale factor and mounting
/// angles, `kf_beam`) that are random walks: zero rows in F, identity in Φ, and a driving-noise
/// density each. The augmented states' estimates live with whoever defines them: after
/// [`ErrorStateKf::feedback`] they read the returned correction.
#[derive(Debug, Clone)]
pub struct ErrorStateKf<const S: usize> {
    cfg: KfConfig,
    x: SVector<f64, S>,
    p: SMatrix<f64, S, S>,
    p0: SMatrix<f64, S, S>,
    /// Random-walk PSD of each state beyond the 15 of eq (25) (zero for those) [unit²/s].
    aug_psd: SVector<f64, S>,
    gyro_bias: Vector3<f64>,
    accel_bias: Vector3<f64>,
    /// First of the three yaw-rate coupling states, when the filter has them.
    gyro_z_coupling: Option<usize>,
    gyro_z_coupling_est: Vector3<f64>,
    pending: Pending,
    health: CovarianceHealth,
    tap: Option<Box<crate::smoother::Tap<S>>>,
}

/// The 15-state filter of eq (25)–(27).
pub type Kf = ErrorStateKf<N>;

impl Kf {
    /// A filter with P = P₀ from `cfg.initial` (position sigmas converted to radians at `pos`),
    /// x = 0 and zero bias estimates.
    pub fn new(cfg: KfConfig, pos: &Geodetic) -> Result<Self, FilterError> {
        Self::augmented(cfg, pos, &[], &[])
    }
}

impl<const S: usize> ErrorStateKf<S> {
    /// A filter with the 15 states of eq (25) initialised as [`Kf::new`] does, plus `S − 15`
    /// augmented states with initial 1σ `aug_sigma0` and random-walk densities `aug_rw`
    /// [unit/√s] (both of length `S − 15`).
    pub fn augmented(
        cfg: KfConfig,
        pos: &Geodetic,
        aug_sigma0: &[f64],
        aug_rw: &[f64],
    ) -> Result<Self, FilterError> {
        cfg.validate()?;
        if S < N || aug_sigma0.len() != S - N || aug_rw.len() != S - N {
            return Err(FilterError::Config(format!(
                "{S} states need {} augmented sigmas and walks, got {} and {}",
                S.saturating_sub(N),
                aug_sigma0.len(),
                aug_rw.len()
            )));
        }
        if let Some(bad) = aug_sigma0
            .iter()
            .chain(aug_rw)
            .find(|x| !(x.is_finite() && **x >= 0.0))
        {
            return Err(FilterError::Config(format!(
                "augmented-state sigma or walk must be finite and >= 0, got {bad}"
            )));
        }
        check_finite(
            "initial position",
            &[pos.lat_rad, pos.lon_rad, pos.height_m],
        )?;
        let (rm, rn) = earth::radii(pos.lat_rad);
        let rmh = rm + pos.height_m;
        let rnh_cos = (rn + pos.height_m) * pos.lat_rad.cos();
        let i = &cfg.initial;
        let mut d = SVector::<f64, S>::zeros();
        let mut aug_psd = SVector::<f64, S>::zeros();
        for k in 0..S - N {
            d[N + k] = aug_sigma0[k];
            aug_psd[N + k] = aug_rw[k] * aug_rw[k];
        }
        for k in 0..3 {
            d[idx::ATT + k] = i.att_rad[k];
            d[idx::VEL + k] = i.vel_m_per_s[k];
            d[idx::GYRO_BIAS + k] = i.gyro_bias_rad_per_s[k];
            d[idx::ACCEL_BIAS + k] = i.accel_bias_m_per_s2[k];
        }
        d[idx::LAT] = i.pos_m.y / rmh;
        d[idx::LON] = i.pos_m.x / rnh_cos.abs().max(1e-9);
        d[idx::HGT] = i.pos_m.z;
        let p0 = SMatrix::<f64, S, S>::from_diagonal(&d.component_mul(&d));
        Ok(Self {
            cfg,
            x: SVector::zeros(),
            p: p0,
            p0,
            aug_psd,
            gyro_bias: Vector3::zeros(),
            accel_bias: Vector3::zeros(),
            gyro_z_coupling: None,
            gyro_z_coupling_est: Vector3::zeros(),
            pending: Pending::empty(),
            health: CovarianceHealth::default(),
            tap: None,
        })
    }

    /// Makes the three augmented states from `first` on the yaw-rate coupling μ = [m_xz, m_yz,
    /// s_z] of the module documentation (their σ and walks are the `augmented` ones).
    pub fn with_gyro_z_coupling(mut self, first: usize) -> Result<Self, FilterError> {
        if first < N || first + 3 > S {
            return Err(FilterError::Config(format!(
                "yaw-rate coupling states {first}..{} are not augmented states of a {S}-state filter",
                first + 3
            )));
        }
        self.gyro_z_coupling = Some(first);
        Ok(self)
    }

    /// The gyro increment's correction for `dtheta` over `dt_s`: b̂ dt, plus μ̂ dθ_z with the
    /// yaw-rate coupling states. Subtract it from the increment.
    pub fn gyro_correction(&self, dtheta: &Vector3<f64>, dt_s: f64) -> Vector3<f64> {
        match self.gyro_z_coupling {
            None => self.gyro_bias * dt_s,
            Some(_) => self.gyro_bias * dt_s + self.gyro_z_coupling_est * dtheta.z,
        }
    }

    /// A gyro rate with the estimated errors removed (bias, and the yaw-rate coupling).
    pub fn compensated_rate(&self, omega_ib_b: &Vector3<f64>) -> Vector3<f64> {
        omega_ib_b - self.gyro_correction(omega_ib_b, 1.0)
    }

    /// The yaw-rate coupling estimate μ̂ = [m_xz, m_yz, s_z] (zero without those states).
    pub fn gyro_z_coupling(&self) -> Vector3<f64> {
        self.gyro_z_coupling_est
    }

    /// The configuration in use.
    pub fn config(&self) -> &KfConfig {
        &self.cfg
    }

    /// Switches the LDV measurement model (takes effect at the next update).
    pub fn set_velocity_model(&mut self, model: VelocityModel) {
        self.cfg.velocity_model = model;
    }

    /// One discrete time update over `dt_s` (eq 26). Call it per IMU step, or once per several
    /// steps with `dt_s` their total and `f_n`, `c_nb` representative (mean) values; see also
    /// [`Kf::accumulate`]. Pending accumulated steps are flushed first.
    pub fn predict(
        &mut self,
        state: &NavState,
        c_nb: &Matrix3<f64>,
        f_n: &Vector3<f64>,
        dt_s: f64,
    ) -> Result<(), FilterError> {
        check_predict_inputs(state, c_nb, f_n, dt_s)?;
        self.flush();
        self.step(&state.pos, &state.vel_enu, c_nb, f_n, 0.0, dt_s);
        Ok(())
    }

    /// Adds one IMU step to the pending prediction instead of propagating now. The pending
    /// interval is propagated in one step (with time-averaged C_b^n, f^n and velocity, and the
    /// latest position) by [`Kf::flush`], by the next update, predict or feedback, or
    /// automatically once it spans [`MAX_PENDING_S`]. This trades a little accuracy of F for
    /// one 15×15 propagation per measurement instead of per IMU sample.
    pub fn accumulate(
        &mut self,
        state: &NavState,
        c_nb: &Matrix3<f64>,
        f_n: &Vector3<f64>,
        dt_s: f64,
    ) -> Result<(), FilterError> {
        self.accumulate_turning(state, c_nb, f_n, 0.0, dt_s)
    }

    /// [`Kf::accumulate`] with the step's compensated z gyro increment `dtheta_z_rad`, which
    /// drives the yaw-rate coupling states (ignored by a filter without them).
    pub fn accumulate_turning(
        &mut self,
        state: &NavState,
        c_nb: &Matrix3<f64>,
        f_n: &Vector3<f64>,
        dtheta_z_rad: f64,
        dt_s: f64,
    ) -> Result<(), FilterError> {
        check_predict_inputs(state, c_nb, f_n, dt_s)?;
        check_finite("z gyro increment", &[dtheta_z_rad])?;
        let p = &mut self.pending;
        p.dt_s += dt_s;
        p.wz_dt += dtheta_z_rad;
        p.c_dt += c_nb * dt_s;
        p.f_dt += f_n * dt_s;
        p.v_dt += state.vel_enu * dt_s;
        p.pos = state.pos;
        if p.dt_s >= MAX_PENDING_S {
            self.flush();
        }
        Ok(())
    }

    /// Propagates the accumulated interval, if any. It cannot fail: every pending step was
    /// checked when it was accumulated.
    pub fn flush(&mut self) {
        let p = self.pending;
        if p.dt_s <= 0.0 {
            return;
        }
        self.pending = Pending::empty();
        let inv = 1.0 / p.dt_s;
        // Each piece is at most MAX_PENDING_S long unless a single step was longer; split so
        // that the second-order Φ stays within MAX_PREDICT_S.
        let pieces = (p.dt_s / MAX_PREDICT_S).ceil().max(1.0);
        let dt = p.dt_s / pieces;
        for _ in 0..pieces as usize {
            self.step(
                &p.pos,
                &(p.v_dt * inv),
                &(p.c_dt * inv),
                &(p.f_dt * inv),
                p.wz_dt * inv,
                dt,
            );
        }
    }

    /// Length of the accumulated, not yet propagated interval [s].
    pub fn pending_s(&self) -> f64 {
        self.pending.dt_s
    }

    fn step(
        &mut self,
        pos: &Geodetic,
        vel: &Vector3<f64>,
        c_nb: &Matrix3<f64>,
        f_n: &Vector3<f64>,
        omega_z: f64,
        dt: f64,
    ) {
        let (f11, f12) = nav_blocks(pos, vel, c_nb, f_n);
        // Φ = I + F dt + (F dt)²/2 with F = [A B; 0 0]: (F dt)² = [A² AB; 0 0] (eq 26).
        let a = f11 * dt;
        let b = f12 * dt;
        let phi11 = Mat9::identity() + a + a * a * 0.5;
        let phi12 = b + a * b * 0.5;
        // The yaw-rate coupling's columns: F dt = [C; 0] with C = −ω_z dt Ĉ_b^n in the attitude
        // rows, so Φ's block is [C; 0] + A[:, att] C / 2.
        let coupling = self.gyro_z_coupling.map(|first| {
            let c = c_nb * (-omega_z * dt);
            let mut phi13: Mat9x3 = a.fixed_view::<9, 3>(0, idx::ATT) * c * 0.5;
            let mut top = phi13.fixed_view_mut::<3, 3>(idx::ATT, 0);
            top += c;
            (phi13, first)
        });

        // Q_d = (Φ Qc Φᵀ + Qc) dt/2 = Φ (P + Qc dt/2) Φᵀ + Qc dt/2 after adding to P.
        let qc = self.continuous_noise_blocks(c_nb);
        self.add_qc(&qc, 0.5 * dt);
        propagate_cov(&mut self.p, &phi11, &phi12, coupling.as_ref());
        self.add_qc(&qc, 0.5 * dt);
        if let Some(t) = self.tap.as_deref_mut() {
            t.predict(&phi11, &phi12, coupling.as_ref());
        }

        let mut top = phi11 * self.x.fixed_rows::<9>(0) + phi12 * self.x.fixed_rows::<6>(9);
        if let Some((phi13, first)) = &coupling {
            top += phi13 * self.x.fixed_rows::<3>(*first);
        }
        self.x.fixed_rows_mut::<9>(0).copy_from(&top);
        self.enforce_health();
    }

    /// Non-zero blocks of Qc = G Q Gᵀ: attitude, velocity (rotated to n) and the two bias
    /// diagonals.
    fn continuous_noise_blocks(&self, c_nb: &Matrix3<f64>) -> [Matrix3<f64>; 4] {
        noise_blocks(&self.cfg, c_nb)
    }

    fn add_qc(&mut self, qc: &[Matrix3<f64>; 4], scale: f64) {
        for (blk, start) in qc
            .iter()
            .zip([idx::ATT, idx::VEL, idx::GYRO_BIAS, idx::ACCEL_BIAS])
        {
            let mut v = self.p.fixed_view_mut::<3, 3>(start, start);
            v += blk * scale;
        }
        for k in N..S {
            self.p[(k, k)] += self.aug_psd[k] * scale;
        }
    }

    /// Generic measurement update z = H x + v, v ~ N(0, R), in Joseph form
    /// P⁺ = (I − K H) P (I − K H)ᵀ + K R Kᵀ, with optional χ² gating (see [`Gate`]).
    /// Pending predictions are flushed first. A gated-out measurement is not an error: the
    /// report says `applied == false`.
    pub fn update<const M: usize>(
        &mut self,
        z: &SVector<f64, M>,
        h: &SMatrix<f64, M, S>,
        r: &SMatrix<f64, M, M>,
        gate: Option<&Gate>,
    ) -> Result<UpdateReport<M>, FilterError> {
        check_finite("measurement z", z.as_slice())?;
        check_finite("measurement matrix H", h.as_slice())?;
        check_finite("measurement noise R", r.as_slice())?;
        self.flush();

        let y = z - h * self.x;
        let ph_t = mul_sparse_t(&self.p, h);
        let s = sym(&(mul_sparse(h, &ph_t) + r));
        let chol = Cholesky::new(s).ok_or(FilterError::SingularInnovation)?;
        let nis = y.dot(&chol.solve(&y));
        let s_diag = s.diagonal();
        let component_nis = y.component_mul(&y).component_div(&s_diag);

        let mut report = UpdateReport {
            innovation: y,
            s_diag,
            nis,
            component_nis,
            accepted: [true; M],
            applied: false,
            covariance_repaired: false,
        };
        if !nis.is_finite() {
            return Err(FilterError::SingularInnovation);
        }
        if let Some(max) = gate.and_then(|g| g.vector_max_nis)
            && nis > max
        {
            report.accepted = [false; M];
            return Ok(report);
        }
        if let Some(max) = gate.and_then(|g| g.component_max_nis) {
            for (i, a) in report.accepted.iter_mut().enumerate() {
                *a = component_nis[i] <= max;
            }
        }
        let n_ok = report.accepted.iter().filter(|a| **a).count();
        if n_ok == 0 {
            return Ok(report);
        }
        if n_ok == M {
            self.joseph(&y, h, r, &ph_t, &chol);
        } else {
            // Drop gated components: zero their H rows and innovations and their R cross terms.
            // K's column for such a component is then zero, which is exactly the update with the
            // remaining rows and the matching sub-block of R.
            let (mut hm, mut rm, mut ym) = (*h, *r, y);
            for (i, ok) in report.accepted.iter().enumerate() {
                if !ok {
                    hm.row_mut(i).fill(0.0);
                    ym[i] = 0.0;
                    let rii = r[(i, i)];
                    rm.row_mut(i).fill(0.0);
                    rm.column_mut(i).fill(0.0);
                    rm[(i, i)] = if rii > 0.0 { rii } else { 1.0 };
                }
            }
            let ph_t = mul_sparse_t(&self.p, &hm);
            let s = sym(&(mul_sparse(&hm, &ph_t) + rm));
            let chol = Cholesky::new(s).ok_or(FilterError::SingularInnovation)?;
            self.joseph(&ym, &hm, &rm, &ph_t, &chol);
        }
        report.applied = true;
        report.covariance_repaired = self.health.last_step_repaired;
        Ok(report)
    }

    fn joseph<const M: usize>(
        &mut self,
        y: &SVector<f64, M>,
        h: &SMatrix<f64, M, S>,
        r: &SMatrix<f64, M, M>,
        ph_t: &SMatrix<f64, S, M>,
        chol: &Cholesky<f64, nalgebra::Const<M>>,
    ) {
        if let Some(t) = self.tap.as_deref_mut() {
            t.update(y, h, ph_t, chol);
        }
        // K = P Hᵀ S⁻¹, solved rather than inverted: Kᵀ = S⁻¹ (H P).
        let k: SMatrix<f64, S, M> = chol.solve(&ph_t.transpose()).transpose();
        // Joseph form with A = I − K H formed explicitly. Expanding A P = P − K (H P) would be
        // cheaper but loses the point of the form: for a near-exact measurement the rows of A
        // are O(ε) and A P must be a product of that small A with P (error ε² ‖P‖), not a
        // difference of two nearly equal matrices (error ε ‖P‖). The Joseph test in
        // tests/filter.rs breaks both the conventional and the expanded form.
        let a = SMatrix::<f64, S, S>::identity() - k * h;
        self.p = joseph_product(&a, &self.p) + k * r * k.transpose();
        self.x += k * y;
        self.enforce_health();
    }

    /// Closed-loop correction: subtracts the estimated errors from `state` (position, velocity,
    /// attitude), adds the bias estimates to [`Kf::gyro_bias`] / [`Kf::accel_bias`], zeroes x
    /// and returns the correction that was applied. P is unchanged (the reset is a shift of the
    /// error origin). Pending predictions are flushed first so that x refers to `state`'s time.
    pub fn feedback(&mut self, state: &mut NavState) -> SVector<f64, S> {
        self.flush();
        let x = self.x;
        correct_state(state, &x);
        // ε, ∇ are what is left after the current estimate is subtracted, so they add to it.
        self.gyro_bias += x.fixed_rows::<3>(idx::GYRO_BIAS);
        self.accel_bias += x.fixed_rows::<3>(idx::ACCEL_BIAS);
        if let Some(first) = self.gyro_z_coupling {
            self.gyro_z_coupling_est += x.fixed_rows::<3>(first);
        }
        self.x = SVector::zeros();
        x
    }

    /// Re-expresses P for a velocity estimate moved by `a` [m/s, ENU] with the attitude held:
    /// the error coordinates (φ, δv) become (φ, δv + [a×]φ), P ← T P Tᵀ with T the identity
    /// plus [a×] in the velocity rows' attitude columns.
    ///
    /// Why: the attitude-coupled eq (27) measures η = δv − [v̂×]φ, and a rotation of the whole
    /// solution about the vertical changes φ_U and δv = [v̂×]φ together and η not at all —
    /// heading is unobservable from the LDV but through the Earth rate. P holds that direction
    /// only as long as it is written about the v̂ in H. Propagation keeps it (F's f × φ follows
    /// v̂'s rate), but a feedback moves v̂ by −x_v at once and leaves P about the old v̂: the
    /// lateral row's two heading terms then miss each other by |Δv| / |v| (0.13 % after the
    /// hand-over's first update on the smoke drive), which against a 2 mm/s lateral floor
    /// reads as heading information — σ 1.41° → 0.54° in 0.07 s with nothing observed, and a
    /// filter frozen on a wrong heading (RESULTS.md, ldv2d's heading after the hand-over).
    /// Calling this after each feedback with a = Δv keeps P in η's coordinates (the velocity
    /// error of an invariant EKF); calling it once with a = v̂ turns a P₀ whose velocity error
    /// is η's (the LDV's, independent of the attitude) into the (φ, δv) one.
    pub fn shear_velocity_by_attitude(&mut self, a: &Vector3<f64>) {
        let k = skew(a);
        // Rows first (T P), then columns ((T P) Tᵀ): each reads the attitude block it needs
        // before the velocity block it shears is overwritten.
        let rows = k * self.p.fixed_rows::<3>(idx::ATT);
        let mut v = self.p.fixed_rows_mut::<3>(idx::VEL);
        v += rows;
        let cols = self.p.fixed_columns::<3>(idx::ATT) * k.transpose();
        let mut c = self.p.fixed_columns_mut::<3>(idx::VEL);
        c += cols;
        // To a smoother the shear is one more transition, T, without noise.
        if let Some(t) = self.tap.as_deref_mut() {
            let mut phi11 = Mat9::identity();
            phi11
                .fixed_view_mut::<3, 3>(idx::VEL, idx::ATT)
                .copy_from(&k);
            t.predict(&phi11, &Mat9x6::zeros(), None);
        }
        self.enforce_health();
    }

    /// Error-state estimate (zero right after [`Kf::feedback`]).
    pub fn x(&self) -> &SVector<f64, S> {
        &self.x
    }

    /// Error-state covariance.
    pub fn p(&self) -> &SMatrix<f64, S, S> {
        &self.p
    }

    /// Initial covariance P₀ (also the reset target of the health check).
    pub fn p0(&self) -> &SMatrix<f64, S, S> {
        &self.p0
    }

    /// Accumulated gyro bias estimate, body frame [rad/s]; subtract ×dt from Δθ.
    pub fn gyro_bias(&self) -> Vector3<f64> {
        self.gyro_bias
    }

    /// Accumulated accelerometer bias estimate, body frame [m/s²]; subtract ×dt from Δv.
    pub fn accel_bias(&self) -> Vector3<f64> {
        self.accel_bias
    }

    /// Covariance repair counters.
    pub fn health(&self) -> CovarianceHealth {
        self.health
    }

    /// 1σ of the current covariance, position in metres E/N/U at `pos`.
    pub fn sigmas(&self, pos: &Geodetic) -> Sigmas {
        self.sigmas_with(pos, &earth::LatTrig::at(pos.lat_rad))
    }

    /// [`Self::sigmas`] with the latitude's trigonometry and radii at hand (`trig` of
    /// `pos.lat_rad`, e.g. the mechanization's [`crate::mech::Mechanization::lat_trig_at`]).
    pub fn sigmas_with(&self, pos: &Geodetic, trig: &earth::LatTrig) -> Sigmas {
        debug_assert!(trig.is_of(pos.lat_rad));
        let sd = |i: usize| self.p[(i, i)].max(0.0).sqrt();
        let v3 = |s: usize| Vector3::new(sd(s), sd(s + 1), sd(s + 2));
        let (rm, rn) = (trig.rm, trig.rn);
        Sigmas {
            att_rad: v3(idx::ATT),
            vel_m_per_s: v3(idx::VEL),
            pos_m: Vector3::new(
                sd(idx::LON) * (rn + pos.height_m) * trig.cos.abs(),
                sd(idx::LAT) * (rm + pos.height_m),
                sd(idx::HGT),
            ),
            gyro_bias_rad_per_s: v3(idx::GYRO_BIAS),
            accel_bias_m_per_s2: v3(idx::ACCEL_BIAS),
        }
    }

    /// Starts recording the forward pass for the fixed-interval smoother ([`crate::smoother`]),
    /// with the first mark now (`t_ns`). Call right after a feedback (x = 0).
    pub fn enable_smoothing(&mut self, t_ns: u64) {
        self.flush();
        self.tap = Some(Box::new(crate::smoother::Tap::new(t_ns, &self.p)));
    }

    /// Closes a smoother interval at `t_ns` (after the feedback of that epoch). No-op unless
    /// smoothing is enabled.
    pub fn smoother_mark(&mut self, t_ns: u64) {
        self.flush();
        let p = self.p;
        if let Some(t) = self.tap.as_deref_mut() {
            t.mark(t_ns, &p);
        }
    }

    /// The smoother intervals recorded since smoothing was enabled (or last taken).
    pub fn take_smoother_intervals(&mut self) -> Vec<crate::smoother::Interval<S>> {
        self.tap
            .as_deref_mut()
            .map(|t| t.take_intervals())
            .unwrap_or_default()
    }

    /// Saves P and the bias estimates.
    pub fn checkpoint(&self) -> Checkpoint<S> {
        Checkpoint {
            p: self.p,
            gyro_bias_rad_per_s: self.gyro_bias,
            accel_bias_m_per_s2: self.accel_bias,
            gyro_z_coupling: self.gyro_z_coupling_est,
        }
    }

    /// Restores a checkpoint: x = 0, pending predictions dropped. A non-finite checkpoint is
    /// refused; an asymmetric or non-positive one is repaired like any other P.
    pub fn restore(&mut self, cp: &Checkpoint<S>) -> Result<(), FilterError> {
        check_finite("checkpoint P", cp.p.as_slice())?;
        check_finite("checkpoint gyro bias", cp.gyro_bias_rad_per_s.as_slice())?;
        check_finite(
            "checkpoint accelerometer bias",
            cp.accel_bias_m_per_s2.as_slice(),
        )?;
        check_finite(
            "checkpoint yaw-rate coupling",
            cp.gyro_z_coupling.as_slice(),
        )?;
        self.p = cp.p;
        if self.gyro_z_coupling.is_some() {
            self.gyro_z_coupling_est = cp.gyro_z_coupling;
        }
        self.gyro_bias = cp.gyro_bias_rad_per_s;
        self.accel_bias = cp.accel_bias_m_per_s2;
        self.x = SVector::zeros();
        self.pending = Pending::empty();
        self.enforce_health();
        Ok(())
    }

    /// Replaces P (for tests and for callers that tune it). Goes through the health check.
    pub fn set_p(&mut self, p: &SMatrix<f64, S, S>) {
        self.p = *p;
        self.enforce_health();
    }

    /// Symmetrises P and repairs it. Returns whether anything had to be repaired.
    fn enforce_health(&mut self) -> bool {
        // One pass over every element, without the early exit of `all`, so that it vectorises.
        let finite = self.p.iter().fold(true, |ok, v| ok & v.is_finite())
            && self.x.iter().fold(true, |ok, v| ok & v.is_finite());
        if !finite {
            // Nothing in a poisoned P can be trusted, and x was computed from it.
            self.p = self.p0;
            self.x = SVector::zeros();
            self.health.resets += 1;
            self.health.last_step_repaired = true;
            return true;
        }
        let repaired = if (0..S).all(|i| self.p[(i, i)] > 0.0) {
            // Symmetrisation leaves the diagonal as it is, so with no variance to repair the
            // correlation bound of each pair can be checked as the pair is symmetrised.
            sym_and_clip(&mut self.p)
        } else {
            sym_in_place(&mut self.p);
            self.repair_variances_and_clip()
        };
        if repaired {
            self.health.repairs += 1;
        }
        self.health.last_step_repaired = repaired;
        repaired
    }

    /// The repairs of a symmetric P with a variance at or below zero: such a state is
    /// decoupled and floored, then every correlation is clipped to |ρ| ≤ 1.
    fn repair_variances_and_clip(&mut self) -> bool {
        let mut repaired = false;
        for i in 0..S {
            if self.p[(i, i)] <= 0.0 {
                // A variance at or below zero means the filter believes it knows that state
                // exactly; decouple it and give it a tiny but positive variance.
                let floor = (self.p0[(i, i)] * VARIANCE_FLOOR_REL).max(VARIANCE_FLOOR_ABS);
                self.p.row_mut(i).fill(0.0);
                self.p.column_mut(i).fill(0.0);
                self.p[(i, i)] = floor;
                repaired = true;
            }
        }
        for j in 0..S {
            for i in (j + 1)..S {
                let lim2 = self.p[(i, i)] * self.p[(j, j)];
                let v = self.p[(i, j)];
                if v * v > lim2 {
                    // |ρ| > 1 is impossible for a covariance; clip to the bound.
                    let c = lim2.sqrt().copysign(v);
                    self.p[(i, j)] = c;
                    self.p[(j, i)] = c;
                    repaired = true;
                }
            }
        }
        repaired
    }
}

impl<const S: usize> ErrorStateKf<S> {
    /// LDV velocity update, eq (27): z = v_INS^n − Ĉ_b^n v_LDV^b with H from the configured
    /// [`VelocityModel`] (zero over any augmented states). `v_ldv_b` is the LDV velocity
    /// already transformed to the IMU body frame and lever-arm compensated
    /// ([`ldv_body_velocity`]); `r_b` its covariance in the body frame [(m/s)²], rotated here to
    /// R^n = Ĉ R_b Ĉᵀ.
    pub fn update_velocity(
        &mut self,
        state: &NavState,
        c_nb: &Matrix3<f64>,
        v_ldv_b: &Vector3<f64>,
        r_b: &Matrix3<f64>,
        gate: Option<&Gate>,
    ) -> Result<UpdateReport<3>, FilterError> {
        check_finite("INS velocity v_n (E, N, U)", state.vel_enu.as_slice())?;
        check_finite("attitude C_b^n", c_nb.as_slice())?;
        check_finite(
            "LDV body velocity v_b (right, forward, up)",
            v_ldv_b.as_slice(),
        )?;
        check_finite("LDV velocity covariance R_b", r_b.as_slice())?;
        let (z, h15) = velocity_measurement(self.cfg.velocity_model, &state.vel_enu, c_nb, v_ldv_b);
        let mut h = SMatrix::<f64, 3, S>::zeros();
        h.fixed_columns_mut::<N>(0).copy_from(&h15);
        let r_n = sym(&(c_nb * r_b * c_nb.transpose()));
        self.update(&z, &h, &r_n, gate)
    }
}

/// Removes the navigation part of an error estimate `x` (eq 25's first nine states) from
/// `state`: what [`ErrorStateKf::feedback`] does to the navigation state.
pub fn correct_state<const S: usize>(state: &mut NavState, x: &SVector<f64, S>) {
    state.pos.lat_rad -= x[idx::LAT];
    state.pos.lon_rad -= x[idx::LON];
    state.pos.height_m -= x[idx::HGT];
    state.vel_enu -= x.fixed_rows::<3>(idx::VEL);
    // Ĉ = (I − [φ×]) C ⇒ C = (I − [φ×])⁻¹ Ĉ ≈ exp([φ×]) Ĉ: rotate by +φ in the n frame.
    let phi: Vector3<f64> = x.fixed_rows::<3>(idx::ATT).into_owned();
    state.q_nb = rotvec_to_quat(&phi) * state.q_nb;
}

fn check_finite(what: &'static str, v: &[f64]) -> Result<(), FilterError> {
    match v.iter().position(|x| !x.is_finite()) {
        Some(index) => Err(FilterError::NonFinite { what, index }),
        None => Ok(()),
    }
}

fn check_predict_inputs(
    state: &NavState,
    c_nb: &Matrix3<f64>,
    f_n: &Vector3<f64>,
    dt_s: f64,
) -> Result<(), FilterError> {
    if !(dt_s.is_finite() && dt_s > 0.0 && dt_s <= MAX_PREDICT_S) {
        return Err(FilterError::BadInterval {
            dt_s,
            max_s: MAX_PREDICT_S,
        });
    }
    let p = &state.pos;
    check_finite(
        "position (lat, lon, h)",
        &[p.lat_rad, p.lon_rad, p.height_m],
    )?;
    check_finite("INS velocity v_n (E, N, U)", state.vel_enu.as_slice())?;
    check_finite("attitude C_b^n", c_nb.as_slice())?;
    check_finite("specific force f_n (E, N, U)", f_n.as_slice())
}

/// The non-zero blocks of Qc = G Q Gᵀ ([`noise_input`], [`noise_psd`]): attitude
/// Ĉ Q_g Ĉᵀ, velocity Ĉ Q_a Ĉᵀ, and the two bias-walk diagonals, at the states'
/// [`idx::ATT`], [`idx::VEL`], [`idx::GYRO_BIAS`], [`idx::ACCEL_BIAS`]. Each element is the
/// dense G (Q Gᵀ)'s sum over the same non-zero terms in the same order (the attitude block's
/// (−Ĉ)(−Ĉ) products are exactly Ĉ Ĉ's), without its exact-zero terms.
pub(crate) fn noise_blocks(cfg: &KfConfig, c_nb: &Matrix3<f64>) -> [Matrix3<f64>; 4] {
    let sq = |v: &Vector3<f64>| Matrix3::from_diagonal(&v.component_mul(v));
    [
        c_nb * sq(&cfg.arw_rad_per_sqrt_s) * c_nb.transpose(),
        c_nb * sq(&cfg.vrw_m_per_s_per_sqrt_s) * c_nb.transpose(),
        sq(&cfg.gyro_bias_rw_rad_per_s_per_sqrt_s),
        sq(&cfg.accel_bias_rw_m_per_s2_per_sqrt_s),
    ]
}

/// [`sym`] in place: each pair computed once (the sum is commutative, so both halves get the
/// same number `sym` gives them), without the transposed copy.
pub(crate) fn sym_in_place<const M: usize>(a: &mut SMatrix<f64, M, M>) {
    let s = a.as_mut_slice();
    for j in 0..M {
        for i in j..M {
            let m = (s[j * M + i] + s[i * M + j]) * 0.5;
            s[j * M + i] = m;
            s[i * M + j] = m;
        }
    }
}

/// [`sym_in_place`] of a matrix with a positive diagonal, each off-diagonal pair then clipped
/// to |ρ| ≤ 1 against the diagonal (which symmetrisation leaves unchanged); the same numbers
/// as symmetrising first and clipping after. Returns whether a pair was clipped.
fn sym_and_clip<const M: usize>(a: &mut SMatrix<f64, M, M>) -> bool {
    let s = a.as_mut_slice();
    let mut clipped = false;
    for j in 0..M {
        // (a + a) / 2 of a diagonal element, as `sym` computes it.
        s[j * M + j] = (s[j * M + j] + s[j * M + j]) * 0.5;
        let pjj = s[j * M + j];
        for i in (j + 1)..M {
            let mut m = (s[j * M + i] + s[i * M + j]) * 0.5;
            let lim2 = s[i * M + i] * pjj;
            if m * m > lim2 {
                // |ρ| > 1 is impossible for a covariance; clip to the bound.
                m = lim2.sqrt().copysign(m);
                clipped = true;
            }
            s[j * M + i] = m;
            s[i * M + j] = m;
        }
    }
    clipped
}

/// P Hᵀ skipping the zero elements of H (an LDV or GNSS H is mostly zeros). Each element is
/// the same sum, in the same order, as the dense product's: a skipped term is an exact zero,
/// which cannot change a sum (only, at most, the sign of a sum that is zero).
fn mul_sparse_t<const S: usize, const M: usize>(
    p: &SMatrix<f64, S, S>,
    h: &SMatrix<f64, M, S>,
) -> SMatrix<f64, S, M> {
    let mut out = SMatrix::<f64, S, M>::zeros();
    for j in 0..M {
        let mut first = true;
        for k in 0..S {
            let hjk = h[(j, k)];
            if hjk == 0.0 {
                continue;
            }
            let col = p.column(k);
            let mut o = out.column_mut(j);
            if first {
                o.copy_from(&(col * hjk));
                first = false;
            } else {
                o += col * hjk;
            }
        }
    }
    out
}

/// H X skipping the zero elements of H, the dense product's sums in its order ([`mul_sparse_t`]).
fn mul_sparse<const S: usize, const M: usize, const C: usize>(
    h: &SMatrix<f64, M, S>,
    x: &SMatrix<f64, S, C>,
) -> SMatrix<f64, M, C> {
    let mut out = SMatrix::<f64, M, C>::zeros();
    for c in 0..C {
        for i in 0..M {
            let mut acc: Option<f64> = None;
            for k in 0..S {
                let hik = h[(i, k)];
                if hik != 0.0 {
                    let t = hik * x[(k, c)];
                    acc = Some(acc.map_or(t, |a| a + t));
                }
            }
            out[(i, c)] = acc.unwrap_or(0.0);
        }
    }
    out
}

/// A P Aᵀ of the Joseph form for A = I − K H. A column of A differs from the identity's only
/// where H has a non-zero column, so with C the set of those columns
/// (A P)ᵢⱼ = Σ_{k∈C} Aᵢₖ Pₖⱼ + [i ∉ C] Pᵢⱼ, and (A P) Aᵀ likewise: two S × |C| × S products
/// instead of two S × S × S ones.
///
/// When C lies within the first six states (the paper's LDV velocity update, eq 27: attitude
/// and velocity), the identity's term comes after every term of C in the dense product's
/// order, so each element is the dense product's sum in the dense order without its exact-zero
/// terms: the same numbers (the 15-state filter's outputs are pinned bit for bit). Elsewhere
/// (the beam-level filter's LDV scale and mounting columns, the GNSS lever arm) the sums are
/// reordered, equal to the dense product to rounding.
fn joseph_product<const S: usize>(
    a: &SMatrix<f64, S, S>,
    p: &SMatrix<f64, S, S>,
) -> SMatrix<f64, S, S> {
    const W: usize = 6;
    let mut cols = [0usize; S];
    let mut w = 0;
    for k in 0..S {
        if (0..S).any(|i| a[(i, k)] != if i == k { 1.0 } else { 0.0 }) {
            cols[w] = k;
            w += 1;
        }
    }
    let cols = &cols[..w];
    if S >= W && cols.iter().all(|&k| k < W) {
        let a_w = a.fixed_view::<S, W>(0, 0);
        let mut ap: SMatrix<f64, S, S> = a_w * p.fixed_view::<W, S>(0, 0);
        for j in 0..S {
            for i in W..S {
                ap[(i, j)] += p[(i, j)];
            }
        }
        let mut out: SMatrix<f64, S, S> = ap.fixed_view::<S, W>(0, 0) * a_w.transpose();
        for j in W..S {
            let mut c = out.column_mut(j);
            c += ap.column(j);
        }
        return out;
    }
    if 2 * w > S {
        return a * p * a.transpose();
    }
    // Column-major: the inner loops run down contiguous columns.
    let in_c = |i: usize| cols.contains(&i);
    let mut ap = SMatrix::<f64, S, S>::zeros();
    for j in 0..S {
        for &k in cols {
            let pkj = p[(k, j)];
            for i in 0..S {
                ap[(i, j)] += a[(i, k)] * pkj;
            }
        }
    }
    for i in (0..S).filter(|&i| !in_c(i)) {
        for j in 0..S {
            ap[(i, j)] += p[(i, j)];
        }
    }
    let mut out = SMatrix::<f64, S, S>::zeros();
    for j in 0..S {
        for &k in cols {
            let ajk = a[(j, k)];
            for i in 0..S {
                out[(i, j)] += ap[(i, k)] * ajk;
            }
        }
        if !in_c(j) {
            for i in 0..S {
                out[(i, j)] += ap[(i, j)];
            }
        }
    }
    out
}

fn sym<const M: usize>(a: &SMatrix<f64, M, M>) -> SMatrix<f64, M, M> {
    (a + a.transpose()) * 0.5
}

/// P ← Φ P Φᵀ for Φ = [Φ11 Φ12 0; 0 I 0; 0 0 I] (9 navigation + 6 bias + S − 15 augmented
/// states): only the top 9 rows of Φ differ from the identity, so everything below them is
/// unchanged and the product costs a fraction of a dense one; in place, without copying P.
/// With the yaw-rate coupling (`coupling` = its block Φ13 and first column c), R has Φ13 in
/// columns c..c+3 as well, and the same structure holds.
fn propagate_cov<const S: usize>(
    p: &mut SMatrix<f64, S, S>,
    phi11: &Mat9,
    phi12: &Mat9x6,
    coupling: Option<&(Mat9x3, usize)>,
) {
    // R P with R = [Φ11 Φ12 0] (9×S).
    let mut rp: SMatrix<f64, 9, S> =
        phi11 * p.fixed_view::<9, S>(0, 0) + phi12 * p.fixed_view::<6, S>(9, 0);
    if let Some((phi13, c)) = coupling {
        rp += phi13 * p.fixed_view::<3, S>(*c, 0);
    }
    let mut tl: Mat9 = rp.fixed_view::<9, 9>(0, 0) * phi11.transpose()
        + rp.fixed_view::<9, 6>(0, 9) * phi12.transpose();
    if let Some((phi13, c)) = coupling {
        tl += rp.fixed_view::<9, 3>(0, *c) * phi13.transpose();
    }
    p.fixed_view_mut::<9, S>(0, 0).copy_from(&rp);
    p.fixed_view_mut::<9, 9>(0, 0).copy_from(&tl);
    for i in 0..9 {
        for j in 9..S {
            p[(j, i)] = p[(i, j)];
        }
    }
}

/// Rate of change of normal gravity magnitude with latitude and height, by central differences
/// of `earth::normal_gravity` (exact in h, where it is quadratic; O(10⁻¹²) in latitude).
/// `sin_lat` is sin L of `pos` (the caller has it; the height differences need no other).
fn gravity_gradient(pos: &Geodetic, sin_lat: f64) -> (f64, f64) {
    const DL: f64 = 1e-4;
    const DH: f64 = 1.0;
    let (l, h) = (pos.lat_rad, pos.height_m);
    let d_lat = (earth::normal_gravity(l + DL, h) - earth::normal_gravity(l - DL, h)) / (2.0 * DL);
    let d_h = (earth::normal_gravity_of_sin(sin_lat, h + DH)
        - earth::normal_gravity_of_sin(sin_lat, h - DH))
        / (2.0 * DH);
    (d_lat, d_h)
}

/// The blocks [F_N | F_S] (top nine rows of F, eq 26) at the given navigation state.
pub(crate) fn nav_blocks(
    pos: &Geodetic,
    v: &Vector3<f64>,
    c_nb: &Matrix3<f64>,
    f_n: &Vector3<f64>,
) -> (Mat9, Mat9x6) {
    // sin L and cos L once for the radii, ω_ie, ω_en and the gravity gradient.
    let (sl, cl) = pos.lat_rad.sin_cos();
    let (rm, rn) = earth::radii_of_sin(sl);
    let rmh = rm + pos.height_m;
    let rnh = rn + pos.height_m;
    let tl = sl / cl;
    let sec = 1.0 / cl;
    let w = earth::OMEGA_IE_RAD_PER_S;
    let (ve, vn) = (v.x, v.y);

    let w_ie = earth::omega_ie_of(sl, cl);
    let w_en = earth::omega_en_of((rm, rn), pos.lat_rad.tan(), pos.height_m, v);
    let w_in = w_ie + w_en;

    // ∂ω_en/∂v (eq 15 differentiated).
    let m_av = Matrix3::new(
        0.0,
        -1.0 / rmh,
        0.0,
        1.0 / rnh,
        0.0,
        0.0,
        tl / rnh,
        0.0,
        0.0,
    );
    // ∂ω_ie/∂(δL, δλ, δh) (eq 14 differentiated).
    let m1 = Matrix3::new(0.0, 0.0, 0.0, -w * sl, 0.0, 0.0, w * cl, 0.0, 0.0);
    // Latitude derivatives of the radii of curvature. The textbook model drops them (they are
    // e² ≈ 0.7 % of the neighbouring terms); they cost nothing, so F keeps them and matches the
    // exact Jacobian.
    let w2 = 1.0 - earth::E2 * sl * sl;
    let drm = 3.0 * rm * earth::E2 * sl * cl / w2;
    let drn = rn * earth::E2 * sl * cl / w2;
    // ∂ω_en/∂(δL, δλ, δh).
    let m2 = Matrix3::new(
        vn * drm / (rmh * rmh),
        0.0,
        vn / (rmh * rmh),
        -ve * drn / (rnh * rnh),
        0.0,
        -ve / (rnh * rnh),
        ve * sec * sec / rnh - ve * tl * drn / (rnh * rnh),
        0.0,
        -ve * tl / (rnh * rnh),
    );

    let vx = skew(v);
    let (dg_dlat, dg_dh) = gravity_gradient(pos, sl);

    // Attitude: φ̇ = −ω_in × φ + δω_in − Ĉ ε.
    let f_aa = -skew(&w_in);
    let f_av = m_av;
    let f_ap = m1 + m2;
    // Velocity: δv̇ = f^n × φ − (2ω_ie + ω_en) × δv − (2δω_ie + δω_en) × v + δg + Ĉ ∇.
    let f_va = skew(f_n);
    let f_vv = vx * m_av - skew(&(w_ie * 2.0 + w_en));
    let mut f_vp = vx * (m1 * 2.0 + m2);
    // g^n = [0, 0, −γ(L, h)] ⇒ δg_U = −∂γ/∂L δL − ∂γ/∂h δh.
    f_vp[(2, 0)] -= dg_dlat;
    f_vp[(2, 2)] -= dg_dh;
    // Position: L̇ = v_N/(R_M+h), λ̇ = v_E/((R_N+h) cos L), ḣ = v_U.
    let f_pv = Matrix3::new(0.0, 1.0 / rmh, 0.0, sec / rnh, 0.0, 0.0, 0.0, 0.0, 1.0);
    let f_pp = Matrix3::new(
        -vn * drm / (rmh * rmh),
        0.0,
        -vn / (rmh * rmh),
        ve * sec * tl / rnh - ve * sec * drn / (rnh * rnh),
        0.0,
        -ve * sec / (rnh * rnh),
        0.0,
        0.0,
        0.0,
    );

    let mut f11 = Mat9::zeros();
    let blocks = [
        (0, 0, f_aa),
        (0, 3, f_av),
        (0, 6, f_ap),
        (3, 0, f_va),
        (3, 3, f_vv),
        (3, 6, f_vp),
        (6, 3, f_pv),
        (6, 6, f_pp),
    ];
    for (r, c, m) in blocks {
        f11.fixed_view_mut::<3, 3>(r, c).copy_from(&m);
    }
    // F_S: gyro bias drives attitude through −Ĉ_b^n, accelerometer bias velocity through Ĉ_b^n.
    let mut f12 = Mat9x6::zeros();
    f12.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-c_nb));
    f12.fixed_view_mut::<3, 3>(3, 3).copy_from(c_nb);
    (f11, f12)
}

/// The full 15×15 F of eq (26) at a navigation state (for analysis and tests; the filter uses
/// the same blocks without assembling this matrix).
pub fn system_matrix(state: &NavState, c_nb: &Matrix3<f64>, f_n: &Vector3<f64>) -> StateMatrix {
    let (f11, f12) = nav_blocks(&state.pos, &state.vel_enu, c_nb, f_n);
    let mut f = StateMatrix::zeros();
    f.fixed_view_mut::<9, 9>(0, 0).copy_from(&f11);
    f.fixed_view_mut::<9, 6>(0, 9).copy_from(&f12);
    f
}

/// Noise input matrix G (15×12) of eq (26) for w = [gyro white, accelerometer white,
/// gyro-bias walk, accelerometer-bias walk].
pub fn noise_input(c_nb: &Matrix3<f64>) -> SMatrix<f64, N, 12> {
    let mut g = SMatrix::<f64, N, 12>::zeros();
    g.fixed_view_mut::<3, 3>(idx::ATT, 0).copy_from(&(-c_nb));
    g.fixed_view_mut::<3, 3>(idx::VEL, 3).copy_from(c_nb);
    g.fixed_view_mut::<3, 3>(idx::GYRO_BIAS, 6)
        .copy_from(&Matrix3::identity());
    g.fixed_view_mut::<3, 3>(idx::ACCEL_BIAS, 9)
        .copy_from(&Matrix3::identity());
    g
}

/// Diagonal of the continuous noise PSD Q matching [`noise_input`].
pub fn noise_psd(cfg: &KfConfig) -> SVector<f64, 12> {
    let mut q = SVector::<f64, 12>::zeros();
    let parts = [
        cfg.arw_rad_per_sqrt_s,
        cfg.vrw_m_per_s_per_sqrt_s,
        cfg.gyro_bias_rw_rad_per_s_per_sqrt_s,
        cfg.accel_bias_rw_m_per_s2_per_sqrt_s,
    ];
    for (k, p) in parts.iter().enumerate() {
        for i in 0..3 {
            q[3 * k + i] = p[i] * p[i];
        }
    }
    q
}

/// Measurement of eq (27): z = v_INS^n − Ĉ_b^n v_LDV^b and its H for the chosen model.
pub fn velocity_measurement(
    model: VelocityModel,
    v_ins_n: &Vector3<f64>,
    c_nb: &Matrix3<f64>,
    v_ldv_b: &Vector3<f64>,
) -> (Vector3<f64>, SMatrix<f64, 3, N>) {
    let v_ldv_n = c_nb * v_ldv_b;
    let z = v_ins_n - v_ldv_n;
    let mut h = SMatrix::<f64, 3, N>::zeros();
    h.fixed_view_mut::<3, 3>(0, idx::VEL)
        .copy_from(&Matrix3::identity());
    if model == VelocityModel::AttitudeCoupled {
        // z ≈ δv + φ × v^n = δv − [v^n×] φ (VelocityModel::AttitudeCoupled), linearised
        // about the SINS's v̂ (the prediction, as the LDV-frame rows of `kf_beam` are): with
        // Ĉ v_LDV^b instead, which differs from v̂ by the innovation, the heading terms of the
        // velocity and attitude columns miss each other and the update reads heading out of
        // nothing ([`ErrorStateKf::shear_velocity_by_attitude`]).
        h.fixed_view_mut::<3, 3>(0, idx::ATT)
            .copy_from(&(-skew(v_ins_n)));
    }
    (z, h)
}

/// IMU-frame velocity the LDV implies: v^b = C_l^b v^l − ω_nb^b × l^b.
///
/// The LDV measures its own point, which moves at v_IMU^b + ω_nb^b × l^b
/// (`ldv::lever_arm_velocity`); subtracting the lever-arm term gives the IMU's velocity, which is
/// what eq (27) compares with the SINS. `c_bl` is `ldv::mounting_dcm` (calibrated), `lever_b`
/// runs from the IMU to the beam crossing point in the body frame [m]; any LDV scale factor is
/// applied to `v_l` by the caller.
pub fn ldv_body_velocity(
    v_l: &Vector3<f64>,
    c_bl: &Matrix3<f64>,
    omega_nb_b: &Vector3<f64>,
    lever_b: &Vector3<f64>,
) -> Vector3<f64> {
    c_bl * v_l - lever_arm_velocity(omega_nb_b, lever_b)
}

/// Body rate relative to the navigation frame, ω_nb^b = ω_ib^b − C_n^b (ω_ie^n + ω_en^n), for the
/// lever-arm term of [`ldv_body_velocity`]. (Strictly the ground velocity of a point on the
/// body involves ω_eb^b = ω_nb^b + C_n^b ω_en^n; the difference, |v|/R × |l| ≈ 3 µm/s for the
/// replica's 1.26 m lever arm, is far below the LDV noise.)
pub fn omega_nb_body(
    omega_ib_b: &Vector3<f64>,
    c_nb: &Matrix3<f64>,
    pos: &Geodetic,
    vel_enu: &Vector3<f64>,
) -> Vector3<f64> {
    let w_in = earth::omega_ie_enu(pos.lat_rad) + earth::omega_en_enu(pos, vel_enu);
    omega_ib_b - c_nb.transpose() * w_in
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::attitude::{Euler, euler_to_dcm, euler_to_quat};

    fn nav(c: &Matrix3<f64>, v: Vector3<f64>) -> NavState {
        NavState {
            t_ns: 0,
            pos: Geodetic::from_deg(28.2, 112.9, 50.0),
            vel_enu: v,
            q_nb: nalgebra::UnitQuaternion::from_matrix(c),
        }
    }

    /// A straight drive at 14 m/s with the LDV velocity update and closed-loop feedback every
    /// 10 ms, started 3.6 cm/s off: heading is unobservable there (but for the Earth rate), so
    /// its σ must stay. With P sheared after each feedback it does; without, the velocity
    /// corrections make P read heading out of nothing. Also checks the shear against the
    /// dense T P Tᵀ.
    #[test]
    fn velocity_feedback_keeps_heading_unobservable_with_the_shear() {
        let sigma_h = 1.4 * DEG;
        let run = |shear: bool| -> f64 {
            let pos = Geodetic::from_deg(45.0, 10.0, 50.0);
            let mut cfg = KfConfig::replica();
            cfg.initial.att_rad = Vector3::new(1e-4, 1e-4, sigma_h);
            let mut kf = Kf::new(cfg, &pos).unwrap();
            let c0 = euler_to_dcm(&Euler {
                pitch_rad: 0.0,
                roll_rad: 0.0,
                yaw_rad: 0.4,
            });
            let v_b = Vector3::new(0.0, 14.0, 0.0);
            let mut st = nav(&c0, c0 * v_b + Vector3::new(0.03, -0.02, 0.0));
            st.pos = pos;
            if shear {
                kf.shear_velocity_by_attitude(&st.vel_enu);
            }
            let f = Vector3::new(0.0, 0.0, 9.8);
            let r_b = Matrix3::from_diagonal(&Vector3::new(
                2e-3f64.powi(2),
                5e-3f64.powi(2),
                5e-3f64.powi(2),
            ));
            for _ in 0..200 {
                let c = st.q_nb.to_rotation_matrix().into_inner();
                kf.accumulate(&st, &c, &f, 0.01).unwrap();
                let before = st.vel_enu;
                kf.update_velocity(&st, &c, &v_b, &r_b, None).unwrap();
                kf.feedback(&mut st);
                if shear {
                    kf.shear_velocity_by_attitude(&(st.vel_enu - before));
                }
            }
            kf.p()[(2, 2)].sqrt() / sigma_h
        };
        let (kept, lost) = (run(true), run(false));
        assert!(kept > 0.99, "heading σ with the shear: {kept} of its start");
        assert!(lost < 0.5, "heading σ without: {lost} of its start");

        let mut kf = Kf::new(KfConfig::replica(), &Geodetic::from_deg(30.0, 0.0, 0.0)).unwrap();
        let mut p = SMatrix::<f64, N, N>::from_fn(|i, j| 0.01 * ((i * 7 + j * 3) % 11) as f64);
        p = p * p.transpose() + SMatrix::<f64, N, N>::identity();
        kf.set_p(&p);
        let a = Vector3::new(3.0, -2.0, 0.5);
        kf.shear_velocity_by_attitude(&a);
        let mut t = SMatrix::<f64, N, N>::identity();
        t.fixed_view_mut::<3, 3>(idx::VEL, idx::ATT)
            .copy_from(&skew(&a));
        let dense = t * p * t.transpose();
        assert!((kf.p() - dense).abs().max() < 1e-12 * dense.abs().max());
    }

    /// A 90° turn about up at 0.2 rad/s, standing still: the yaw-rate coupling states add
    /// exactly their own share to the attitude covariance, σ_m² |∫ C_b^n e_x dψ|² = 2 σ_m² to
    /// each level axis (and likewise e_y) and σ_s² (π/2)² to heading, against the same filter
    /// without those states.
    #[test]
    fn yaw_rate_coupling_tilts_by_the_angle_turned() {
        let (sm, ss) = (2.4e-5, 5e-6);
        let cfg = KfConfig::replica();
        let st0 = nav(&Matrix3::identity(), Vector3::zeros());
        let with = ErrorStateKf::<{ N + 3 }>::augmented(cfg, &st0.pos, &[sm, sm, ss], &[0.0; 3])
            .expect("config")
            .with_gyro_z_coupling(N)
            .expect("states");
        let without = ErrorStateKf::<{ N + 3 }>::augmented(cfg, &st0.pos, &[sm, sm, ss], &[0.0; 3])
            .expect("config");
        let (rate, dt) = (0.2, 0.005);
        let steps = (std::f64::consts::FRAC_PI_2 / rate / dt).round() as usize;
        let f_n = Vector3::new(0.0, 0.0, 9.79);
        let mut kfs = [with, without];
        for kf in &mut kfs {
            for k in 0..steps {
                let c = euler_to_dcm(&Euler {
                    yaw_rad: rate * dt * (k as f64 + 0.5),
                    ..Euler::default()
                });
                let st = nav(&c, Vector3::zeros());
                kf.accumulate_turning(&st, &c, &f_n, rate * dt, dt)
                    .expect("accumulate");
                kf.flush();
            }
        }
        let d = kfs[0].p().fixed_view::<3, 3>(idx::ATT, idx::ATT)
            - kfs[1].p().fixed_view::<3, 3>(idx::ATT, idx::ATT);
        let expect = Matrix3::from_diagonal(&Vector3::new(
            2.0 * sm * sm,
            2.0 * sm * sm,
            (std::f64::consts::FRAC_PI_2 * ss).powi(2),
        ));
        for i in 0..3 {
            for j in 0..3 {
                let tol = 2e-3 * expect[(i, i)].max(expect[(j, j)]);
                assert!(
                    (d[(i, j)] - expect[(i, j)]).abs() < tol,
                    "ΔP[{i},{j}] = {:e}, expected {:e}",
                    d[(i, j)],
                    expect[(i, j)]
                );
            }
        }
    }

    #[test]
    fn replica_spec_converts_to_si() {
        let c = KfConfig::replica();
        // 0.005 °/h = 2.424e-8 rad/s; 0.0008 °/√h = 2.327e-7 rad/√s; 20 µg = 1.961e-4 m/s².
        assert!((c.initial.gyro_bias_rad_per_s.x - 2.424e-8).abs() < 1e-11);
        assert!((c.arw_rad_per_sqrt_s.x - 2.327e-7).abs() < 1e-10);
        assert!((c.initial.accel_bias_m_per_s2.x - 1.961e-4).abs() < 1e-7);
        assert!((c.vrw_m_per_s_per_sqrt_s.x - 9.807e-5).abs() < 1e-8);
        assert_eq!(c.velocity_model, VelocityModel::AttitudeCoupled);
    }

    /// Derivatives of the continuous nav equations (ENU) for an estimated state with errors and
    /// biased sensors, minus the true ones: the numerical counterpart of F x (eq 26).
    fn error_rate(
        truth: (&Geodetic, &Vector3<f64>, &Matrix3<f64>),
        w_ib: &Vector3<f64>,
        f_b: &Vector3<f64>,
        x: &StateVector,
    ) -> StateVector {
        let deriv = |p: &Geodetic,
                     v: &Vector3<f64>,
                     c: &Matrix3<f64>,
                     w: &Vector3<f64>,
                     f: &Vector3<f64>| {
            let (rm, rn) = earth::radii(p.lat_rad);
            let pdot = Vector3::new(
                v.y / (rm + p.height_m),
                v.x / ((rn + p.height_m) * p.lat_rad.cos()),
                v.z,
            );
            let w_ie = earth::omega_ie_enu(p.lat_rad);
            let w_en = earth::omega_en_enu(p, v);
            let vdot =
                c * f - (w_ie * 2.0 + w_en).cross(v) + earth::gravity_enu(p.lat_rad, p.height_m);
            let cdot = c * skew(w) - skew(&(w_ie + w_en)) * c;
            (pdot, vdot, cdot)
        };
        let (p, v, c) = truth;
        let phi: Vector3<f64> = x.fixed_rows::<3>(0).into_owned();
        let c_est = rotvec_to_quat(&-phi).to_rotation_matrix().into_inner() * c;
        let v_est = v + x.fixed_rows::<3>(3);
        let p_est = Geodetic {
            lat_rad: p.lat_rad + x[6],
            lon_rad: p.lon_rad + x[7],
            height_m: p.height_m + x[8],
        };
        let w_est = w_ib + x.fixed_rows::<3>(9);
        let f_est = f_b + x.fixed_rows::<3>(12);
        let (pd0, vd0, cd0) = deriv(p, v, c, w_ib, f_b);
        let (pd1, vd1, cd1) = deriv(&p_est, &v_est, &c_est, &w_est, &f_est);
        // [φ×] = I − Ĉ Cᵀ ⇒ [φ̇×] = −(Ĉ̇ Cᵀ + Ĉ Ċᵀ).
        let m = -(cd1 * c.transpose() + c_est * cd0.transpose());
        let phidot = Vector3::new(
            m[(2, 1)] - m[(1, 2)],
            m[(0, 2)] - m[(2, 0)],
            m[(1, 0)] - m[(0, 1)],
        ) * 0.5;
        let mut out = StateVector::zeros();
        out.fixed_rows_mut::<3>(0).copy_from(&phidot);
        out.fixed_rows_mut::<3>(3).copy_from(&(vd1 - vd0));
        out.fixed_rows_mut::<3>(6).copy_from(&(pd1 - pd0));
        out
    }

    #[test]
    fn f_matches_numerical_jacobian_of_nav_equations() {
        // A car turning and braking on a grade, fast enough that every transport-rate term is
        // visible; attitude far from identity.
        let c = euler_to_dcm(&Euler {
            pitch_rad: 0.03,
            roll_rad: -0.02,
            yaw_rad: 2.2,
        });
        let v = Vector3::new(-18.0, 9.0, 0.6);
        let pos = Geodetic::from_deg(28.2, 112.9, 50.0);
        let w_ib = Vector3::new(0.01, -0.02, 0.15);
        let f_b = Vector3::new(0.8, -2.0, 9.9);
        let st = nav(&c, v);
        let st = NavState { pos, ..st };
        let f = system_matrix(&st, &c, &(c * f_b));
        // Unit-scaled perturbation directions per state, so each block is exercised.
        let scale = [
            1e-5, 1e-5, 1e-5, 1e-3, 1e-3, 1e-3, 1e-7, 1e-7, 1.0, 1e-6, 1e-6, 1e-6, 1e-4, 1e-4, 1e-4,
        ];
        let mut worst: f64 = 0.0;
        for j in 0..N {
            let mut x = StateVector::zeros();
            x[j] = scale[j];
            let num = (error_rate((&pos, &v, &c), &w_ib, &f_b, &x)
                - error_rate((&pos, &v, &c), &w_ib, &f_b, &(-x)))
                * 0.5;
            let lin = f.column(j) * scale[j];
            for i in 0..9 {
                // Element-wise 1e-4 relative, plus 1e-7 of the block's response for entries that
                // are zero in both (round-off of the central difference).
                let blk = num.fixed_rows::<3>(i / 3 * 3).norm();
                let tol = 1e-4 * num[i].abs().max(lin[i].abs()) + 1e-7 * blk;
                if blk > 0.0 {
                    worst = worst.max((num[i] - lin[i]).abs() / blk);
                }
                assert!(
                    (num[i] - lin[i]).abs() <= tol,
                    "F[{i},{j}]: numeric {} vs model {}",
                    num[i] / scale[j],
                    lin[i] / scale[j]
                );
            }
        }
        println!("F vs numerical Jacobian: worst |Δ| / block response = {worst:.2e}");
    }

    #[test]
    fn coupled_h_sign_matches_numerical_attitude_perturbation() {
        let c_true = euler_to_dcm(&Euler {
            pitch_rad: 0.04,
            roll_rad: 0.01,
            yaw_rad: -0.8,
        });
        let v_b = Vector3::new(0.05, 16.0, -0.2);
        let v_n = c_true * v_b;
        let phi = Vector3::new(2e-4, -3e-4, 5e-4);
        let dv = Vector3::new(0.01, -0.02, 0.005);
        // Estimated attitude per the φ convention Ĉ = (I − [φ×]) C (exact rotation).
        let c_est = rotvec_to_quat(&-phi).to_rotation_matrix().into_inner() * c_true;
        assert!((crate::attitude::attitude_error(&c_est, &c_true) - phi).norm() < 1e-10);
        let (z, h) =
            velocity_measurement(VelocityModel::AttitudeCoupled, &(v_n + dv), &c_est, &v_b);
        let mut x = StateVector::zeros();
        x.fixed_rows_mut::<3>(0).copy_from(&phi);
        x.fixed_rows_mut::<3>(3).copy_from(&dv);
        let pred = h * x;
        let err = (z - pred).norm();
        println!("coupled H: |z| = {:.3e}, |z − Hx| = {:.3e}", z.norm(), err);
        // Residual is second order: |φ|² |v| ≈ 5e-6.
        assert!(err < 1e-5, "{err}");
        // The opposite sign would be off by 2|φ×v| ≈ 1e-2.
        let (_, h_paper) = velocity_measurement(VelocityModel::Paper, &(v_n + dv), &c_est, &v_b);
        let err_paper = (z - h_paper * x).norm();
        println!("paper H:   |z − Hx| = {err_paper:.3e}");
        assert!(err_paper > 1e-3);
    }

    #[test]
    fn feedback_removes_errors_with_the_right_signs() {
        let c_true = euler_to_dcm(&Euler {
            pitch_rad: 0.02,
            roll_rad: -0.01,
            yaw_rad: 1.3,
        });
        let truth = nav(&c_true, Vector3::new(3.0, 4.0, 0.1));
        let phi = Vector3::new(1e-4, -2e-4, 3e-4);
        let mut est = truth;
        est.q_nb = rotvec_to_quat(&-phi) * truth.q_nb;
        est.vel_enu += Vector3::new(0.1, -0.2, 0.3);
        est.pos.lat_rad += 1e-6;
        est.pos.lon_rad -= 2e-6;
        est.pos.height_m += 3.0;
        let mut kf = Kf::new(KfConfig::replica(), &truth.pos).expect("config");
        kf.x.fixed_rows_mut::<3>(0).copy_from(&phi);
        kf.x.fixed_rows_mut::<3>(3)
            .copy_from(&Vector3::new(0.1, -0.2, 0.3));
        kf.x[6] = 1e-6;
        kf.x[7] = -2e-6;
        kf.x[8] = 3.0;
        kf.x[9] = 1e-8;
        kf.x[14] = 2e-5;
        kf.feedback(&mut est);
        let c_est = est.q_nb.to_rotation_matrix().into_inner();
        assert!(crate::attitude::attitude_error(&c_est, &c_true).norm() < 1e-7);
        assert!((est.vel_enu - truth.vel_enu).norm() < 1e-12);
        assert!((est.pos.lat_rad - truth.pos.lat_rad).abs() < 1e-15);
        assert!((est.pos.height_m - truth.pos.height_m).abs() < 1e-12);
        assert_eq!(kf.x().norm(), 0.0);
        assert_eq!(kf.gyro_bias().x, 1e-8);
        assert_eq!(kf.accel_bias().z, 2e-5);
    }

    #[test]
    fn nan_measurement_is_rejected_and_names_the_component() {
        let c = euler_to_dcm(&Euler::default());
        let st = nav(&c, Vector3::new(0.0, 10.0, 0.0));
        let mut kf = Kf::new(KfConfig::replica(), &st.pos).expect("config");
        let p_before = *kf.p();
        let err = kf
            .update_velocity(
                &st,
                &c,
                &Vector3::new(0.0, f64::NAN, 0.0),
                &Matrix3::identity(),
                None,
            )
            .expect_err("NaN must be refused");
        assert_eq!(
            err,
            FilterError::NonFinite {
                what: "LDV body velocity v_b (right, forward, up)",
                index: 1
            }
        );
        println!("NaN measurement error: {err}");
        let z = SVector::<f64, 3>::new(0.0, 0.0, f64::INFINITY);
        let h = SMatrix::<f64, 3, N>::zeros();
        assert!(matches!(
            kf.update(&z, &h, &Matrix3::identity(), None),
            Err(FilterError::NonFinite {
                what: "measurement z",
                index: 2
            })
        ));
        assert_eq!(*kf.p(), p_before);
        assert_eq!(kf.x().norm(), 0.0);
        // Predict refuses NaN force and bad intervals without touching P.
        assert!(
            kf.predict(&st, &c, &Vector3::new(f64::NAN, 0.0, 9.8), 0.005)
                .is_err()
        );
        assert!(matches!(
            kf.predict(&st, &c, &Vector3::new(0.0, 0.0, 9.8), -1.0),
            Err(FilterError::BadInterval { .. })
        ));
        assert_eq!(*kf.p(), p_before);
    }

    #[test]
    fn covariance_repair_resets_nan_and_floors_negative_variance() {
        let c = euler_to_dcm(&Euler::default());
        let st = nav(&c, Vector3::new(0.0, 10.0, 0.0));
        let mut kf = Kf::new(KfConfig::replica(), &st.pos).expect("config");
        let f_n = Vector3::new(0.0, 0.0, 9.79);
        for _ in 0..10 {
            kf.predict(&st, &c, &f_n, 0.005).expect("predict");
        }
        assert_eq!(kf.health().resets, 0);
        // Inject a NaN into P: the next step must notice and reset to P₀, not propagate it.
        let mut p = *kf.p();
        p[(4, 7)] = f64::NAN;
        kf.p = p;
        kf.predict(&st, &c, &f_n, 0.005).expect("predict");
        let h = kf.health();
        assert_eq!(h.resets, 1);
        assert!(h.last_step_repaired);
        assert!(kf.p().iter().all(|v| v.is_finite()));
        // One more step from P₀ is healthy again.
        kf.predict(&st, &c, &f_n, 0.005).expect("predict");
        assert!(!kf.health().last_step_repaired);
        // A negative variance is floored and decoupled.
        let mut p = *kf.p();
        p[(5, 5)] = -1.0;
        kf.set_p(&p);
        assert_eq!(kf.health().repairs, 1);
        assert!(kf.p()[(5, 5)] > 0.0);
        assert!(Cholesky::new(*kf.p()).is_some());
        // A NaN checkpoint is refused.
        let mut cp = kf.checkpoint();
        cp.p[(0, 0)] = f64::NAN;
        assert!(kf.restore(&cp).is_err());
    }

    #[test]
    fn checkpoint_round_trip() {
        let c = euler_to_quat(&Euler::default())
            .to_rotation_matrix()
            .into_inner();
        let st = nav(&c, Vector3::new(0.0, 10.0, 0.0));
        let mut kf = Kf::new(KfConfig::replica(), &st.pos).expect("config");
        kf.predict(&st, &c, &Vector3::new(0.0, 0.0, 9.79), 0.01)
            .expect("predict");
        kf.gyro_bias = Vector3::new(1e-8, 2e-8, 3e-8);
        let cp = kf.checkpoint();
        let mut other = Kf::new(KfConfig::replica(), &st.pos).expect("config");
        other.restore(&cp).expect("restore");
        assert_eq!(other.p(), kf.p());
        assert_eq!(other.gyro_bias(), kf.gyro_bias());
    }

    #[test]
    fn accumulated_prediction_matches_per_step_prediction() {
        let c = euler_to_dcm(&Euler {
            pitch_rad: 0.01,
            roll_rad: 0.0,
            yaw_rad: 0.5,
        });
        let st = nav(&c, c * Vector3::new(0.0, 15.0, 0.0));
        let f_n = c * Vector3::new(0.3, 1.0, 9.79);
        let mut a = Kf::new(KfConfig::replica(), &st.pos).expect("config");
        let mut b = a.clone();
        for _ in 0..2000 {
            a.predict(&st, &c, &f_n, 0.005).expect("predict");
            b.accumulate(&st, &c, &f_n, 0.005).expect("accumulate");
        }
        b.flush();
        let (sa, sb) = (a.sigmas(&st.pos), b.sigmas(&st.pos));
        let rel = |x: &Vector3<f64>, y: &Vector3<f64>| (x - y).norm() / x.norm();
        println!(
            "10 s: σpos per-step {:?} vs accumulated {:?}",
            sa.pos_m.as_slice(),
            sb.pos_m.as_slice()
        );
        assert!(rel(&sa.pos_m, &sb.pos_m) < 1e-3);
        assert!(rel(&sa.att_rad, &sb.att_rad) < 1e-3);
        assert!(rel(&sa.vel_m_per_s, &sb.vel_m_per_s) < 1e-3);
        assert_eq!(b.pending_s(), 0.0);
    }

    #[test]
    fn component_gate_drops_only_the_outlier() {
        let c = euler_to_dcm(&Euler::default());
        let st = nav(&c, Vector3::new(0.0, 10.0, 0.0));
        let mut kf = Kf::new(KfConfig::replica(), &st.pos).expect("config");
        let r = Matrix3::from_diagonal_element(1e-4);
        let gate = Gate {
            vector_max_nis: None,
            component_max_nis: Some(10.828),
        };
        // 1 m/s lateral outlier, small forward residual.
        let v_ldv_b = Vector3::new(-1.0, 10.0 - 0.01, 0.0);
        let rep = kf
            .update_velocity(&st, &c, &v_ldv_b, &r, Some(&gate))
            .expect("update");
        assert!(rep.applied);
        assert_eq!(rep.accepted, [false, true, true]);
        assert!(kf.x()[idx::VEL].abs() < 1e-12, "east not updated");
        assert!(kf.x()[idx::VEL + 1] > 0.0);
        // The vector gate rejects everything and leaves x untouched.
        let mut kf2 = Kf::new(KfConfig::replica(), &st.pos).expect("config");
        let rep = kf2
            .update_velocity(&st, &c, &v_ldv_b, &r, Gate::p999(3).as_ref())
            .expect("update");
        println!("gated NIS = {:.1} (threshold {})", rep.nis, 16.266);
        assert!(!rep.applied);
        assert_eq!(kf2.x().norm(), 0.0);
    }

    #[test]
    fn lever_arm_helper_removes_rotation_induced_velocity() {
        // Yawing left at 0.1 rad/s with the LDV 1.2 m behind: the LDV point slides right at
        // 0.12 m/s while the IMU moves straight ahead.
        let v_l = Vector3::new(0.12, 10.0, 0.0);
        let v_b = ldv_body_velocity(
            &v_l,
            &Matrix3::identity(),
            &Vector3::new(0.0, 0.0, 0.1),
            &Vector3::new(0.0, -1.2, -0.4),
        );
        assert!((v_b - Vector3::new(0.0, 10.0, 0.0)).norm() < 1e-12);
        // Stationary on Earth: ω_nb = 0 when ω_ib is exactly the Earth rate.
        let c = euler_to_dcm(&Euler {
            pitch_rad: 0.1,
            roll_rad: 0.2,
            yaw_rad: 0.3,
        });
        let pos = Geodetic::from_deg(28.2, 112.9, 50.0);
        let w_ib = c.transpose() * earth::omega_ie_enu(pos.lat_rad);
        assert!(omega_nb_body(&w_ib, &c, &pos, &Vector3::zeros()).norm() < 1e-20);
    }

    /// The structured products of the update give the dense products' numbers bit for bit
    /// (an LDV H of the attitude-coupled model, a K and P of no structure).
    #[test]
    fn sparse_update_products_equal_the_dense_ones() {
        let p = StateMatrix::from_fn(|i, j| {
            let (a, b) = (i.min(j), i.max(j));
            ((a * 31 + b * 17) as f64).sin() * 10f64.powi((a + b) as i32 % 5 - 2)
        });
        let c = euler_to_dcm(&Euler {
            pitch_rad: 0.03,
            roll_rad: -0.02,
            yaw_rad: 1.1,
        });
        let (_, h) = velocity_measurement(
            VelocityModel::AttitudeCoupled,
            &Vector3::new(3.0, 9.0, 0.1),
            &c,
            &Vector3::new(0.02, 9.5, -0.03),
        );
        assert_eq!(mul_sparse_t(&p, &h), p * h.transpose());
        let ph_t = p * h.transpose();
        assert_eq!(mul_sparse(&h, &ph_t), h * ph_t);
        let k = SMatrix::<f64, N, 3>::from_fn(|i, j| ((i * 7 + j * 3) as f64).cos() * 0.3);
        let a = StateMatrix::identity() - k * h;
        assert_eq!(joseph_product(&a, &p), a * p * a.transpose());
    }

    /// A scalar H with columns beyond the first six (the beam-level filter's beam: attitude,
    /// velocity, LDV scale and mounting of 21 states) takes the column-set product: the dense
    /// product's numbers to rounding, and its rows and columns outside C exactly those of P
    /// where they must be (a state no row of H touches keeps its own variance).
    #[test]
    fn column_set_joseph_product_equals_the_dense_one() {
        const S: usize = 21;
        let p = SMatrix::<f64, S, S>::from_fn(|i, j| {
            let (a, b) = (i.min(j), i.max(j));
            let off = ((a * 31 + b * 17) as f64).sin() * 10f64.powi((a + b) as i32 % 5 - 2);
            if i == j { 50.0 + off.abs() } else { off }
        });
        let mut h = SMatrix::<f64, 1, S>::zeros();
        for (k, v) in [
            (0, 0.3),
            (1, -2.0),
            (3, 0.9),
            (4, 0.4),
            (5, -0.1),
            (15, 8.0),
            (16, -3.0),
            (17, 0.5),
        ] {
            h[k] = v;
        }
        let k = SMatrix::<f64, S, 1>::from_fn(|i, _| ((i * 7) as f64).cos() * 0.03);
        let a = SMatrix::<f64, S, S>::identity() - k * h;
        let dense = a * p * a.transpose();
        let sparse = joseph_product(&a, &p);
        let scale = p.amax();
        for i in 0..S {
            for j in 0..S {
                assert!(
                    (sparse[(i, j)] - dense[(i, j)]).abs() <= 1e-13 * scale,
                    "({i}, {j}): {} vs {}",
                    sparse[(i, j)],
                    dense[(i, j)]
                );
            }
        }
        // Columns of A that are the identity's but K non-zero in their row: A P's row i is
        // P's row i minus K_i (H P); nothing is special there. With K zero in a row outside C,
        // that row of A P A' is P's (up to the columns C).
        let mut k0 = k;
        k0[9] = 0.0;
        let a0 = SMatrix::<f64, S, S>::identity() - k0 * h;
        let s0 = joseph_product(&a0, &p);
        assert_eq!(s0[(9, 9)], p[(9, 9)]);
    }

    /// Symmetrising and clipping in one pass gives the numbers of the two passes.
    #[test]
    fn one_pass_symmetrisation_and_clip_equal_two_passes() {
        let mut a = StateMatrix::from_fn(|i, j| ((i * 31 + j * 17) as f64).sin());
        for i in 0..N {
            a[(i, i)] = 0.5 + i as f64 * 0.1;
        }
        let mut one = a;
        let clipped = sym_and_clip(&mut one);
        let mut two = sym(&a);
        let mut clipped_two = false;
        for j in 0..N {
            for i in (j + 1)..N {
                let lim2 = two[(i, i)] * two[(j, j)];
                let v = two[(i, j)];
                if v * v > lim2 {
                    let c = lim2.sqrt().copysign(v);
                    two[(i, j)] = c;
                    two[(j, i)] = c;
                    clipped_two = true;
                }
            }
        }
        assert!(clipped && clipped_two);
        assert_eq!(one, two);
    }

    /// The in-place symmetrisation gives `sym`'s numbers exactly.
    #[test]
    fn in_place_symmetrisation_equals_sym() {
        let a = StateMatrix::from_fn(|i, j| {
            ((i * 31 + j * 17) as f64).sin() * 10f64.powi(j as i32 % 5)
        });
        let mut b = a;
        sym_in_place(&mut b);
        assert_eq!(b, sym(&a));
        assert_ne!(a, sym(&a));
    }
}
