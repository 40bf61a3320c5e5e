//! Navigation configuration: the sensor spec sheet the filter is tuned from, the alignment
//! window, and the calibration file. TOML with units in every key, converted to SI once here.

use std::path::Path;

use ldvnav_nav::attitude::Euler;
use ldvnav_nav::earth::Geodetic;
use ldvnav_nav::ldv::LdvGeometry;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Configuration errors name the file and the key.
#[derive(Debug, Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("{path}: {source}")]
    Io {
        /// File.
        path: String,
        /// Cause.
        source: std::io::Error,
    },
    /// TOML syntax, unknown key, wrong type or missing key (toml names the key and line).
    #[error("{path}: {msg}")]
    Parse {
        /// File.
        path: String,
        /// toml's message, which names the key.
        msg: String,
    },
    /// A value is out of its physical range.
    #[error("{path}: {key} = {value}: {why}")]
    Invalid {
        /// File.
        path: String,
        /// Offending key.
        key: &'static str,
        /// Its value.
        value: f64,
        /// What is wrong.
        why: &'static str,
    },
}

/// Which aiding the filter uses (the paper's table rows).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Mode {
    /// No aiding after alignment.
    PureSins,
    /// Forward beam only, eq (6): lateral and vertical velocity assumed zero.
    Ldv1d,
    /// Both beams, eq (4)–(5).
    Ldv2d,
    /// Beyond the paper: each beam's own measurement plus zero lateral velocity, with the LDV
    /// scale and mounting estimated online (`ldvnav_nav::kf_beam`).
    LdvBeam,
    /// Loosely coupled GNSS/INS without the LDV (`ldvnav_nav::kf_gnss`), aligned from GNSS.
    GnssIns,
    /// The beam-level LDV filter with GNSS aiding (`ldv-beam` with `beam.gnss_aiding` on).
    LdvGnss,
}

impl Mode {
    /// The paper's modes, in the order of its table.
    pub const ALL: [Mode; 3] = [Mode::PureSins, Mode::Ldv1d, Mode::Ldv2d];
    /// Every mode: the paper's, the beam-level filter, and the two with GNSS.
    pub const EVERY: [Mode; 6] = [
        Mode::PureSins,
        Mode::Ldv1d,
        Mode::Ldv2d,
        Mode::LdvBeam,
        Mode::GnssIns,
        Mode::LdvGnss,
    ];

    /// The kebab-case name used on the command line and in reports.
    pub fn name(self) -> &'static str {
        match self {
            Mode::PureSins => "pure-sins",
            Mode::Ldv1d => "ldv1d",
            Mode::Ldv2d => "ldv2d",
            Mode::LdvBeam => "ldv-beam",
            Mode::GnssIns => "gnss-ins",
            Mode::LdvGnss => "ldv-gnss",
        }
    }
}

/// Which measurement matrix the velocity update uses (see `ldvnav_nav::kf`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum VelocityModelName {
    /// H = [0 I 0] exactly as the paper's eq (27).
    Paper,
    /// With the attitude-error coupling −[v^n×] (default).
    AttitudeCoupled,
}

/// When modes `ldv2d` and `ldv1d` estimate the LDV's scale, mounting pitch and mounting heading errors as
/// three more filter states (`filter.ldv_installation_states`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum InstallationStatesName {
    /// Only without a calibration file (default): with one, the paper's 15-state filter. A
    /// calibration equal to the nominal installation (scale 1, mounting heading 0 exactly)
    /// counts as none: it says nothing about the vehicle.
    #[default]
    Uncalibrated,
    /// Always, starting from the calibration file's scale and mounting heading when given.
    Always,
    /// Never: the paper's 15-state filter, calibrated or not.
    Never,
}

/// `[imu]` of the sensor file: the spec sheet, not the simulated truth.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ImuSpecToml {
    /// Nominal output rate [Hz].
    pub rate_hz: f64,
    /// Gyro constant bias, 1σ [°/h].
    pub gyro_bias_deg_per_h: f64,
    /// Gyro angle random walk [°/√h].
    pub gyro_arw_deg_per_sqrt_h: f64,
    /// Accelerometer constant bias, 1σ [µg].
    pub accel_bias_ug: f64,
    /// Accelerometer velocity random walk [µg/√Hz].
    pub accel_vrw_ug_per_sqrt_hz: f64,
    /// Gyro bias instability (random-walk growth per hour) [°/h].
    pub gyro_bias_instability_deg_per_h: f64,
    /// Accelerometer bias instability (growth per hour) [µg].
    pub accel_bias_instability_ug: f64,
    /// Gyro scale factor error, 1σ per axis [ppm] (0 when the sheet is silent).
    #[serde(default)]
    pub gyro_scale_factor_ppm: f64,
    /// Gyro axis non-orthogonality, 1σ per axis pair [″] (0 when silent).
    #[serde(default)]
    pub gyro_nonorthogonality_arcsec: f64,
    /// Accelerometer scale factor error, 1σ per axis [ppm] (0 when the sheet is silent).
    #[serde(default)]
    pub accel_scale_factor_ppm: f64,
    /// Accelerometer axis non-orthogonality, 1σ per axis pair [″] (0 when silent).
    #[serde(default)]
    pub accel_nonorthogonality_arcsec: f64,
}

/// `[ldv]` of the sensor file.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct LdvSpecToml {
    /// Wavelength [nm].
    pub wavelength_nm: f64,
    /// Beam inclination from the forward axis [°].
    pub inclination_deg: f64,
    /// Output rate [Hz].
    pub rate_hz: f64,
    /// Forward beam noise, 1σ relative to the beam speed [%].
    pub noise_fwd_pct: f64,
    /// Backward beam noise [%].
    pub noise_bwd_pct: f64,
    /// Lowest valid speed [km/h].
    pub min_speed_km_h: f64,
    /// Highest valid speed [km/h].
    pub max_speed_km_h: f64,
    /// Lever arm IMU → beam crossing point, body right/forward/up [m].
    pub lever_arm_m: [f64; 3],
    /// How much later than the measurement a sample is stamped [s] (≥ 0; 0 when absent): the
    /// transport delay from the LDV's sampling instant to the acquisition's stamp. The filters
    /// take a sample as measured at stamp − latency_s.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub latency_s: f64,
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

/// `[align]` of the sensor file.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct AlignToml {
    /// Length of the in-motion alignment window [s] (the replica uses 300).
    pub window_s: f64,
    /// First solve epoch t_k1 as a fraction of the window (eq 24); t_k2 is the window end.
    pub epoch1_fraction: f64,
    /// Speed that starts the window [m/s].
    pub motion_threshold_m_per_s: f64,
    /// Alignment model: "paper" (eq 11's fixed local frame, as printed) or "refined"
    /// (moving local frame and the Earth-rate term restored; see `ldvnav_nav::align`).
    pub model: AlignModelName,
    /// How C_ib0^i is solved: "multi-epoch" (a least-squares fit over the whole window,
    /// the default) or "two-epoch" (the paper's eq 24 from t_k1 and t_k2); "gnss-track"
    /// skips the LDV alignment and starts from the GNSS track (see [`AlignSolverName`]).
    #[serde(default)]
    pub solver: AlignSolverName,
    /// How the multi-epoch fit weighs its epochs: "independent" (the default) or
    /// "correlated" (through a model of the IMU's random walks and the velocity floor that
    /// correlate them; see `ldvnav_nav::align::AlignPriors::correlated_residuals`).
    #[serde(default)]
    pub residual_noise: ResidualNoiseName,
    /// Prior 1σ level (tilt) error after alignment, for the filter's P₀ [°].
    pub tilt_sigma_deg: f64,
    /// Prior 1σ heading error after alignment [°].
    pub heading_sigma_deg: f64,
    /// Prior 1σ position error after dead reckoning across the window [m].
    pub position_sigma_m: f64,
}

/// Alignment model name in TOML.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum AlignModelName {
    /// As printed in the paper.
    Paper,
    /// With the moving local frame and the Earth-rate term.
    Refined,
}

/// How the multi-epoch alignment fit weighs its epochs, in TOML.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ResidualNoiseName {
    /// Each epoch's noise on its own (epochs closer than 1 s weighed as one).
    #[default]
    Independent,
    /// Whitened through the state-space model of the IMU's random walks and the floor.
    Correlated,
}

/// Alignment solver name in TOML (see `ldvnav_nav::align::AlignSolver`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum AlignSolverName {
    /// Wahba fit over every epoch of the window.
    #[default]
    MultiEpoch,
    /// The paper's eq (24) from two epochs.
    TwoEpoch,
    /// No eq (8)–(24): level from the specific force between two GNSS fixes and heading from
    /// the GNSS track, as mode `gnss-ins` aligns (`crate::gnss`). For an IMU whose gyro cannot
    /// find north from the Earth rate (a MEMS gyro's 10 °/h against 15 °/h): the LDV modes
    /// then start from GNSS and the filter refines the rest. Needs GNSS fixes in the input.
    GnssTrack,
}

/// `[filter]` of the sensor file.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct FilterToml {
    /// Velocity measurement model.
    pub velocity_model: VelocityModelName,
    /// χ² gate on the velocity innovation (3 dof); 0 disables gating.
    pub gate_chi2: f64,
    /// Extra velocity measurement noise for unmodelled effects (road texture, vibration), 1σ
    /// per axis [m/s].
    pub extra_velocity_noise_m_per_s: f64,
    /// Modes ldv2d's and ldv1d's LDV installation states (absent: `uncalibrated`).
    #[serde(default)]
    pub ldv_installation_states: InstallationStatesName,
}

/// `[beam]` of the sensor file: the beam-level filter (mode `ldv-beam`). Every key has the
/// default of [`BeamToml::default`], so sheets without the section keep working.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct BeamToml {
    /// Unmodelled noise per beam (road texture, vibration), 1σ [m/s].
    pub beam_noise_floor_m_per_s: f64,
    /// σ of the zero-lateral-velocity pseudo-measurement [m/s] (0: off).
    pub lateral_velocity_sigma_m_per_s: f64,
    /// σ of the zero-velocity update at stops [m/s] (0: off).
    pub zupt_sigma_m_per_s: f64,
    /// Prior 1σ of the LDV scale factor before online calibration [%].
    pub scale_sigma_pct: f64,
    /// Prior 1σ of the LDV mounting pitch [°].
    pub mount_pitch_sigma_deg: f64,
    /// Prior 1σ of the LDV mounting heading [°].
    pub mount_heading_sigma_deg: f64,
    /// Random walk of the scale factor [ppm/√h].
    pub scale_walk_ppm_per_sqrt_h: f64,
    /// Random walk of the mounting angles [°/√h].
    pub mount_walk_deg_per_sqrt_h: f64,
    /// Per-beam χ²(1) gate on y²/S.
    pub gate_chi2: f64,
    /// Consecutive gate rejections that exclude a beam.
    pub fde_reject_run_samples: u32,
    /// Sliding window of the bias test [s].
    pub fde_window_s: f64,
    /// χ²(1) threshold of the bias test.
    pub fde_window_chi2: f64,
    /// Identical consecutive frequencies that mean a stuck beam.
    pub fde_stuck_samples: u32,
    /// Clean time before an excluded beam is readmitted [s].
    pub fde_readmit_s: f64,
    /// Fuse GNSS position and velocity (calibration drives, outage studies).
    pub gnss_aiding: bool,
    /// Lever arm IMU → GNSS antenna, body right/forward/up [m].
    pub gnss_lever_arm_m: [f64; 3],
    /// 1σ of a GNSS velocity [m/s] (the fix carries its own position σ).
    pub gnss_velocity_sigma_m_per_s: f64,
    /// 1σ of the known start position where the filter starts (the window's first epoch) [m].
    pub start_position_sigma_m: f64,
    /// Tilt (pitch and roll) 1σ floor of the first pass over the alignment window [°]: the
    /// first pass does not take the aligner's configured tilt σ at face value (`beam.rs`).
    pub first_pass_tilt_sigma_deg: f64,
    /// Interval of the smoother's marks (`ldvnav run --smooth`) [s].
    pub smoother_mark_interval_s: f64,
}

impl Default for BeamToml {
    /// Sigmas from the replica's installation spec (docs/replica.md: 0.2 % per beam, mounting 0.3°
    /// pitch and 0.5° heading), widened a little: the estimated pitch is the effective one
    /// (`kf_beam` docs), which adds (k_fwd − k_bwd)/(2 tan α) ≈ 0.14° (1σ) to the pitch.
    fn default() -> Self {
        Self {
            beam_noise_floor_m_per_s: 0.002,
            lateral_velocity_sigma_m_per_s: 0.01,
            // σ covers the creep below the LDV's 0.1 km/h floor in the last second before a
            // stop. With both beams it costs a little (replica seeds 1–3: 0.69 / 0.96 / 1.01 m
            // against 0.48 / 0.91 / 1.00 m without); with one beam it is what bounds the
            // along-track drift (forward beam excluded from 3000 s on: 0.73 m median max error
            // with it, 5.85 m without), so it is on.
            zupt_sigma_m_per_s: 0.02,
            scale_sigma_pct: 0.2,
            mount_pitch_sigma_deg: 0.4,
            mount_heading_sigma_deg: 0.6,
            scale_walk_ppm_per_sqrt_h: 1.0,
            mount_walk_deg_per_sqrt_h: 0.0005,
            gate_chi2: 15.14,
            fde_reject_run_samples: 5,
            fde_window_s: 0.5,
            fde_window_chi2: 15.14,
            fde_stuck_samples: 3,
            fde_readmit_s: 1.0,
            gnss_aiding: false,
            gnss_lever_arm_m: [0.0, 0.0, 1.5],
            gnss_velocity_sigma_m_per_s: 0.1,
            start_position_sigma_m: 0.1,
            // The replica's alignment table: roll error 0.51° worst after a 60 s window (0.004°
            // after 300 s). Tilt is observed within seconds through gravity (δv̇ = f × φ), so a
            // wide floor costs the first pass little and the smoother removes it.
            first_pass_tilt_sigma_deg: 1.0,
            smoother_mark_interval_s: 1.0,
        }
    }
}

/// `[gps]` of the sensor file: the receiver's spec-sheet error model, horizontal, per axis.
/// Only the calibration uses it (the variances of eq 28's GPS distances,
/// `ldvnav_nav::calib`); the replica drive never fuses GPS.
#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct GpsToml {
    /// Gauss–Markov position error 1σ per horizontal axis [m].
    pub horizontal_gm_sigma_m: f64,
    /// Its correlation time [s].
    pub horizontal_gm_tau_s: f64,
    /// White position noise 1σ per horizontal axis [m].
    pub horizontal_white_sigma_m: f64,
    /// White (Doppler) velocity noise 1σ per horizontal axis [m/s].
    pub velocity_white_sigma_m_per_s: f64,
    /// Nominal fix rate [Hz] (default 1): the navigation filter's input merge waits for a
    /// fix no earlier than 98 % of a period after the last.
    #[serde(default = "default_gps_rate_hz")]
    pub rate_hz: f64,
}

fn default_gps_rate_hz() -> f64 {
    1.0
}

/// The whole sensor file (`config/sensors/*.toml`).
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct SensorFile {
    /// IMU spec.
    pub imu: ImuSpecToml,
    /// LDV spec.
    pub ldv: LdvSpecToml,
    /// Alignment settings.
    pub align: AlignToml,
    /// Filter settings.
    pub filter: FilterToml,
    /// Beam-level filter settings (optional section).
    #[serde(default)]
    pub beam: BeamToml,
    /// GPS receiver error model (optional section; the calibration's combined GPS distance
    /// needs it).
    #[serde(default)]
    pub gps: Option<GpsToml>,
    /// GNSS/INS settings of mode `gnss-ins` (optional section).
    #[serde(default)]
    pub gnss_ins: GnssInsToml,
}

/// `[gnss_ins]` of the sensor file: mode `gnss-ins`'s alignment and the fallbacks for fixes
/// that claim no accuracy. The antenna lever arm is `beam.gnss_lever_arm_m` (one antenna).
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct GnssInsToml {
    /// Horizontal GNSS speed from which the track gives the heading [m/s].
    pub align_speed_m_per_s: f64,
    /// Prior 1σ tilt after the coarse level [°].
    pub align_tilt_sigma_deg: f64,
    /// Prior 1σ heading after the track alignment (sideslip, antenna motion) [°]; the track's
    /// own σ_v / speed when larger.
    pub align_heading_sigma_deg: f64,
    /// The track is not used while its σ_v / speed exceeds this [°].
    pub align_heading_max_deg: f64,
    /// Receiver velocity 1σ per axis [m/s].
    pub velocity_sigma_m_per_s: f64,
    /// Horizontal position 1σ for fixes that claim none [m].
    pub position_sigma_m: f64,
    /// Vertical position 1σ for fixes that claim none [m].
    pub vertical_sigma_m: f64,
    /// Random walk of the IMU scale-factor states [ppm/√h].
    pub scale_walk_ppm_per_sqrt_h: f64,
    /// The vehicle (non-holonomic) constraint: a car's wheels neither slide sideways nor
    /// leave the road, so the vehicle point has no lateral and no vertical velocity
    /// (`kf_gnss`'s module documentation). Off for a platform that is no wheeled vehicle.
    pub vehicle_constraint: bool,
    /// 1σ of the lateral velocity the constraint allows (tyre slip, body roll) [m/s].
    pub vehicle_lateral_sigma_m_per_s: f64,
    /// 1σ of the vertical velocity the constraint allows (suspension, road surface) [m/s].
    pub vehicle_vertical_sigma_m_per_s: f64,
    /// How often the constraint is applied [Hz] (it is a model, not a sensor: its errors are
    /// correlated in time, so more often is not more information).
    pub vehicle_constraint_rate_hz: f64,
    /// Below this speed the constraint is not applied [m/s] (at a crawl the lever-arm terms
    /// and the body's pitching dominate what is left).
    pub vehicle_constraint_min_speed_m_per_s: f64,
    /// Prior 1σ of the IMU's mounting pitch and yaw in the vehicle [°] (0: the IMU's axes are
    /// the vehicle's).
    pub vehicle_mount_sigma_deg: f64,
    /// IMU → the vehicle point where the constraint holds (the rear axle's centre), body
    /// x right, y forward, z up [m].
    pub vehicle_point_lever_m: [f64; 3],
}

impl Default for GnssInsToml {
    fn default() -> Self {
        Self {
            align_speed_m_per_s: 3.0,
            align_tilt_sigma_deg: 1.0,
            align_heading_sigma_deg: 2.0,
            align_heading_max_deg: 10.0,
            velocity_sigma_m_per_s: 0.1,
            position_sigma_m: 2.5,
            vertical_sigma_m: 5.0,
            scale_walk_ppm_per_sqrt_h: 1.0,
            vehicle_constraint: true,
            vehicle_lateral_sigma_m_per_s: 0.1,
            vehicle_vertical_sigma_m_per_s: 0.1,
            vehicle_constraint_rate_hz: 5.0,
            vehicle_constraint_min_speed_m_per_s: 2.0,
            vehicle_mount_sigma_deg: 1.0,
            vehicle_point_lever_m: [0.0; 3],
        }
    }
}

/// [`GnssInsToml`] in SI.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GnssInsSpec {
    /// See [`GnssInsToml`].
    pub align_speed_m_per_s: f64,
    /// [rad].
    pub align_tilt_sigma_rad: f64,
    /// [rad].
    pub align_heading_sigma_rad: f64,
    /// [rad].
    pub align_heading_max_rad: f64,
    /// [m/s].
    pub velocity_sigma_m_per_s: f64,
    /// [m].
    pub position_sigma_m: f64,
    /// [m].
    pub vertical_sigma_m: f64,
    /// [1/√s].
    pub scale_rw_per_sqrt_s: f64,
    /// IMU → antenna, body [m] (`beam.gnss_lever_arm_m`).
    pub lever_arm_b: Vector3<f64>,
    /// The receiver's nominal fix rate (`gps.rate_hz`) [Hz].
    pub gps_rate_hz: f64,
    /// The vehicle constraint, `None` when off.
    pub vehicle: Option<VehicleConstraintSpec>,
}

/// The vehicle constraint of [`GnssInsToml`] in SI.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleConstraintSpec {
    /// Lateral, vertical 1σ [m/s].
    pub sigma_m_per_s: [f64; 2],
    /// Interval between updates [ns].
    pub interval_ns: u64,
    /// [m/s].
    pub min_speed_m_per_s: f64,
    /// [rad].
    pub mount_sigma_rad: f64,
    /// Body [m].
    pub point_lever_b: Vector3<f64>,
}

/// `[ldv]` of a calibration file (eq 28–29 results).
#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CalibrationLdv {
    /// LDV scale factor k (eq 28), multiplies the LDV velocity. Fitted to the 2-D velocity of
    /// eq (4), i.e. to the mean of both beams' scales; the 2-D and beam-level modes use it.
    pub scale_factor: f64,
    /// eq (28) fitted to the 1-D velocity of eq (6), the forward beam alone: the 1-D mode's
    /// scale (with its own beam's error, not the mean of both). Absent in older files, where
    /// the 1-D mode falls back to `scale_factor`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub forward_beam_scale_factor: Option<f64>,
    /// IMU mounting heading angle θ (eq 29) [°].
    pub mounting_heading_deg: f64,
}

impl CalibrationLdv {
    /// The scale factor `mode` applies to its LDV velocity.
    pub fn scale_factor_for(&self, mode: Mode) -> f64 {
        match mode {
            Mode::Ldv1d => self.forward_beam_scale_factor.unwrap_or(self.scale_factor),
            _ => self.scale_factor,
        }
    }
}

/// A calibration file (`ldvnav calibrate` writes it, `ldvnav run --calibration` reads it).
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CalibrationFile {
    /// LDV calibration.
    pub ldv: CalibrationLdv,
}

impl Default for CalibrationFile {
    fn default() -> Self {
        Self {
            ldv: CalibrationLdv {
                scale_factor: 1.0,
                forward_beam_scale_factor: None,
                mounting_heading_deg: 0.0,
            },
        }
    }
}

fn read(path: &Path) -> Result<String, ConfigError> {
    std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
        path: path.display().to_string(),
        source,
    })
}

fn parse<T: for<'de> Deserialize<'de>>(path: &Path, text: &str) -> Result<T, ConfigError> {
    toml::from_str(text).map_err(|e| ConfigError::Parse {
        path: path.display().to_string(),
        msg: e.to_string(),
    })
}

impl CalibrationFile {
    /// Loads and checks a calibration file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let c: Self = parse(path, &read(path)?)?;
        let p = || path.display().to_string();
        for (key, k) in [
            ("ldv.scale_factor", Some(c.ldv.scale_factor)),
            (
                "ldv.forward_beam_scale_factor",
                c.ldv.forward_beam_scale_factor,
            ),
        ] {
            if let Some(k) = k
                && !(k.is_finite() && (0.9..1.1).contains(&k))
            {
                return Err(ConfigError::Invalid {
                    path: p(),
                    key,
                    value: k,
                    why: "must be within 10 % of 1",
                });
            }
        }
        if !(c.ldv.mounting_heading_deg.is_finite() && c.ldv.mounting_heading_deg.abs() < 10.0) {
            return Err(ConfigError::Invalid {
                path: p(),
                key: "ldv.mounting_heading_deg",
                value: c.ldv.mounting_heading_deg,
                why: "must be within ±10°",
            });
        }
        Ok(c)
    }

    /// TOML text of this calibration.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).unwrap_or_default()
    }
}

/// IMU noise spec in SI.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuSpec {
    /// Nominal rate [Hz].
    pub rate_hz: f64,
    /// Gyro bias 1σ [rad/s].
    pub gyro_bias_rad_per_s: f64,
    /// Gyro ARW [rad/√s].
    pub gyro_arw_rad_per_sqrt_s: f64,
    /// Accel bias 1σ [m/s²].
    pub accel_bias_m_per_s2: f64,
    /// Accel VRW [m/s/√s].
    pub accel_vrw_m_per_s_per_sqrt_s: f64,
    /// Gyro bias instability per hour [rad/s].
    pub gyro_bias_instability_rad_per_s: f64,
    /// Accel bias instability per hour [m/s²].
    pub accel_bias_instability_m_per_s2: f64,
    /// Gyro scale factor error 1σ (fraction).
    pub gyro_scale_factor: f64,
    /// Gyro non-orthogonality 1σ [rad].
    pub gyro_nonorthogonality_rad: f64,
    /// Accel scale factor error 1σ (fraction).
    pub accel_scale_factor: f64,
    /// Accel non-orthogonality 1σ [rad].
    pub accel_nonorthogonality_rad: f64,
}

/// LDV spec and installation in SI.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LdvSpec {
    /// Optical geometry.
    pub geometry: LdvGeometry,
    /// Output rate [Hz].
    pub rate_hz: f64,
    /// Relative 1σ noise of the forward and backward beams.
    pub noise_rel: [f64; 2],
    /// Valid speed range [m/s].
    pub speed_range_m_per_s: (f64, f64),
    /// Lever arm in the body frame [m].
    pub lever_arm_b: Vector3<f64>,
    /// Calibrated scale factor k (eq 28).
    pub scale_factor: f64,
    /// Mounting angles C_l^b (the calibration supplies the heading; pitch and roll nominal 0).
    pub mounting: Euler,
    /// Stamp minus measurement instant [ns] (`ldv.latency_s`).
    pub latency_ns: u64,
    /// Modes `ldv2d` and `ldv1d` estimate the LDV's scale, mounting pitch and mounting heading errors as
    /// filter states (18 instead of eq 25's 15): by default where no calibration file
    /// (eq 28–29) was given, so the installation is only the sheet's nominal one; with a
    /// calibration the filter is the paper's (`filter.ldv_installation_states`).
    pub installation_states: bool,
}

/// Alignment settings in SI.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AlignSpec {
    /// Window [s].
    pub window_s: f64,
    /// t_k1 fraction of the window.
    pub epoch1_fraction: f64,
    /// Speed that starts the window [m/s].
    pub motion_threshold_m_per_s: f64,
    /// Model.
    pub model: AlignModelName,
    /// Solver.
    pub solver: AlignSolverName,
    /// How the fit weighs its epochs.
    pub residual_noise: ResidualNoiseName,
    /// Prior tilt σ [rad].
    pub tilt_sigma_rad: f64,
    /// Prior heading σ [rad].
    pub heading_sigma_rad: f64,
    /// Prior position σ [m].
    pub position_sigma_m: f64,
}

/// Beam-level filter settings in SI (see [`BeamToml`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BeamSpec {
    /// Per-beam noise floor [m/s].
    pub beam_noise_floor_m_per_s: f64,
    /// Lateral pseudo-measurement σ [m/s].
    pub lateral_sigma_m_per_s: f64,
    /// ZUPT σ [m/s].
    pub zupt_sigma_m_per_s: f64,
    /// Scale prior σ (fraction).
    pub scale_sigma: f64,
    /// Mounting pitch and heading prior σ [rad].
    pub mount_sigma_rad: [f64; 2],
    /// Scale random walk [1/√s].
    pub scale_rw_per_sqrt_s: f64,
    /// Mounting random walk [rad/√s].
    pub mount_rw_rad_per_sqrt_s: f64,
    /// Fault detection and exclusion, in samples at the LDV rate.
    pub fde: ldvnav_nav::kf_beam::FdeConfig,
    /// GNSS aiding on.
    pub gnss_aiding: bool,
    /// GNSS antenna lever arm [m].
    pub gnss_lever_arm_b: Vector3<f64>,
    /// GNSS velocity σ [m/s].
    pub gnss_velocity_sigma_m_per_s: f64,
    /// Start position σ [m].
    pub start_position_sigma_m: f64,
    /// First-pass tilt σ floor [rad].
    pub first_pass_tilt_sigma_rad: f64,
    /// Smoother mark interval [ns].
    pub smoother_mark_ns: u64,
}

/// Everything the pipeline needs, in SI.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FusionConfig {
    /// Aiding mode.
    pub mode: Mode,
    /// Known start position (a surveyed point: the vehicle is parked there until it drives).
    pub start: Geodetic,
    /// IMU spec.
    pub imu: ImuSpec,
    /// LDV spec and calibration.
    pub ldv: LdvSpec,
    /// Alignment.
    pub align: AlignSpec,
    /// Velocity model.
    pub velocity_model: VelocityModelName,
    /// χ² gate (0 = off).
    pub gate_chi2: f64,
    /// Extra velocity noise [m/s].
    pub extra_velocity_noise_m_per_s: f64,
    /// Beam-level filter.
    pub beam: BeamSpec,
    /// Mode `gnss-ins` settings.
    pub gnss: GnssInsSpec,
}

impl FusionConfig {
    /// True when the navigation of this configuration fuses GNSS fixes: mode `gnss-ins`, and
    /// the beam-level filter with its GNSS aiding on (mode `ldv-gnss`, or `ldv-beam` with
    /// `beam.gnss_aiding`).
    pub fn uses_gnss(&self) -> bool {
        match self.mode {
            Mode::GnssIns => true,
            Mode::LdvBeam | Mode::LdvGnss => self.beam.gnss_aiding,
            _ => false,
        }
    }

    /// The sensor streams the navigation filter takes, with their nominal rates [Hz]: IMU
    /// always, LDV unless the mode is `gnss-ins`, GNSS when [`Self::uses_gnss`].
    pub fn navigation_streams(&self) -> Vec<(ldvnav_samples::StreamKind, f64)> {
        use ldvnav_samples::StreamKind;
        let mut v = vec![(StreamKind::Imu, self.imu.rate_hz)];
        if self.mode != Mode::GnssIns {
            v.push((StreamKind::Ldv, self.ldv.rate_hz));
        }
        if self.uses_gnss() {
            v.push((StreamKind::Gps, self.gnss.gps_rate_hz));
        }
        v
    }

    /// The streams the in-motion alignment takes: IMU and LDV (eq 8–24), IMU and GNSS for
    /// `align.solver = "gnss-track"`.
    pub fn alignment_streams(&self) -> Vec<(ldvnav_samples::StreamKind, f64)> {
        use ldvnav_samples::StreamKind;
        if self.align.solver == AlignSolverName::GnssTrack {
            return vec![
                (StreamKind::Imu, self.imu.rate_hz),
                (StreamKind::Gps, self.gnss.gps_rate_hz),
            ];
        }
        vec![
            (StreamKind::Imu, self.imu.rate_hz),
            (StreamKind::Ldv, self.ldv.rate_hz),
        ]
    }

    /// True when the alignment takes GNSS fixes (`align.solver = "gnss-track"`).
    pub fn aligns_on_gnss(&self) -> bool {
        self.align.solver == AlignSolverName::GnssTrack
    }
}

const DEG_PER_H: f64 = core::f64::consts::PI / 180.0 / 3600.0;
const UG: f64 = 9.806_65e-6;

impl SensorFile {
    /// Loads a sensor file; unknown keys are an error naming the key.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let s: Self = parse(path, &read(path)?)?;
        s.check(path)?;
        Ok(s)
    }

    /// Parses sensor-file text (for embedded defaults and tests).
    pub fn parse_str(name: &str, text: &str) -> Result<Self, ConfigError> {
        let p = Path::new(name);
        let s: Self = parse(p, text)?;
        s.check(p)?;
        Ok(s)
    }

    fn check(&self, path: &Path) -> Result<(), ConfigError> {
        let bad = |key: &'static str, value: f64, why: &'static str| ConfigError::Invalid {
            path: path.display().to_string(),
            key,
            value,
            why,
        };
        let pos = [
            ("imu.rate_hz", self.imu.rate_hz),
            ("ldv.wavelength_nm", self.ldv.wavelength_nm),
            ("ldv.rate_hz", self.ldv.rate_hz),
            ("ldv.noise_fwd_pct", self.ldv.noise_fwd_pct),
            ("ldv.noise_bwd_pct", self.ldv.noise_bwd_pct),
            ("ldv.max_speed_km_h", self.ldv.max_speed_km_h),
            ("align.window_s", self.align.window_s),
            // Priors and gates of zero give a singular covariance or a filter that refuses
            // every measurement ("0 solutions", exit 0): refused here, by name.
            ("align.tilt_sigma_deg", self.align.tilt_sigma_deg),
            ("align.heading_sigma_deg", self.align.heading_sigma_deg),
            ("align.position_sigma_m", self.align.position_sigma_m),
            ("filter.gate_chi2", self.filter.gate_chi2),
        ];
        for (k, v) in pos {
            if !(v.is_finite() && v > 0.0) {
                return Err(bad(k, v, "must be a positive number"));
            }
        }
        if !(self.ldv.latency_s.is_finite() && (0.0..=1.0).contains(&self.ldv.latency_s)) {
            return Err(bad(
                "ldv.latency_s",
                self.ldv.latency_s,
                "must be in [0, 1] s (the stamp lies that much after the measurement)",
            ));
        }
        if !(self.ldv.inclination_deg > 0.0 && self.ldv.inclination_deg < 90.0) {
            return Err(bad(
                "ldv.inclination_deg",
                self.ldv.inclination_deg,
                "must be in (0, 90)",
            ));
        }
        let i = &self.imu;
        let noise = [
            ("imu.gyro_bias_deg_per_h", i.gyro_bias_deg_per_h),
            ("imu.gyro_arw_deg_per_sqrt_h", i.gyro_arw_deg_per_sqrt_h),
            ("imu.accel_bias_ug", i.accel_bias_ug),
            ("imu.accel_vrw_ug_per_sqrt_hz", i.accel_vrw_ug_per_sqrt_hz),
            (
                "imu.gyro_bias_instability_deg_per_h",
                i.gyro_bias_instability_deg_per_h,
            ),
            ("imu.accel_bias_instability_ug", i.accel_bias_instability_ug),
            ("ldv.min_speed_km_h", self.ldv.min_speed_km_h),
            (
                "align.motion_threshold_m_per_s",
                self.align.motion_threshold_m_per_s,
            ),
            (
                "filter.extra_velocity_noise_m_per_s",
                self.filter.extra_velocity_noise_m_per_s,
            ),
        ];
        for (k, v) in noise {
            if !(v.is_finite() && v >= 0.0) {
                return Err(bad(
                    k,
                    v,
                    "must be a number >= 0 (a noise or bias 1σ, a speed)",
                ));
            }
        }
        let b = &self.beam;
        let nonneg = [
            ("beam.beam_noise_floor_m_per_s", b.beam_noise_floor_m_per_s),
            (
                "beam.lateral_velocity_sigma_m_per_s",
                b.lateral_velocity_sigma_m_per_s,
            ),
            ("beam.zupt_sigma_m_per_s", b.zupt_sigma_m_per_s),
            ("beam.scale_sigma_pct", b.scale_sigma_pct),
            ("beam.mount_pitch_sigma_deg", b.mount_pitch_sigma_deg),
            ("beam.mount_heading_sigma_deg", b.mount_heading_sigma_deg),
            (
                "beam.first_pass_tilt_sigma_deg",
                b.first_pass_tilt_sigma_deg,
            ),
            (
                "beam.scale_walk_ppm_per_sqrt_h",
                b.scale_walk_ppm_per_sqrt_h,
            ),
            (
                "beam.mount_walk_deg_per_sqrt_h",
                b.mount_walk_deg_per_sqrt_h,
            ),
        ];
        let positive_sigmas = [
            (
                "beam.gnss_velocity_sigma_m_per_s",
                b.gnss_velocity_sigma_m_per_s,
            ),
            ("beam.start_position_sigma_m", b.start_position_sigma_m),
        ];
        for (k, v) in nonneg {
            if !(v.is_finite() && v >= 0.0) {
                return Err(bad(k, v, "must be a number >= 0"));
            }
        }
        let positive = [
            positive_sigmas[0],
            positive_sigmas[1],
            ("beam.gate_chi2", b.gate_chi2),
            ("beam.fde_window_s", b.fde_window_s),
            ("beam.fde_window_chi2", b.fde_window_chi2),
            ("beam.fde_readmit_s", b.fde_readmit_s),
            ("beam.smoother_mark_interval_s", b.smoother_mark_interval_s),
        ];
        for (k, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(bad(k, v, "must be a positive number"));
            }
        }
        if let Some(g) = &self.gps {
            let nonneg = [
                ("gps.horizontal_gm_sigma_m", g.horizontal_gm_sigma_m),
                ("gps.horizontal_white_sigma_m", g.horizontal_white_sigma_m),
                (
                    "gps.velocity_white_sigma_m_per_s",
                    g.velocity_white_sigma_m_per_s,
                ),
            ];
            for (k, v) in nonneg {
                if !(v.is_finite() && v >= 0.0) {
                    return Err(bad(k, v, "must be a number >= 0"));
                }
            }
            for (k, v) in [
                ("gps.horizontal_gm_tau_s", g.horizontal_gm_tau_s),
                ("gps.rate_hz", g.rate_hz),
            ] {
                if !(v.is_finite() && v > 0.0) {
                    return Err(bad(k, v, "must be a positive number"));
                }
            }
        }
        let v = &self.gnss_ins;
        if v.vehicle_constraint {
            for (k, x) in [
                (
                    "gnss_ins.vehicle_lateral_sigma_m_per_s",
                    v.vehicle_lateral_sigma_m_per_s,
                ),
                (
                    "gnss_ins.vehicle_vertical_sigma_m_per_s",
                    v.vehicle_vertical_sigma_m_per_s,
                ),
                (
                    "gnss_ins.vehicle_constraint_rate_hz",
                    v.vehicle_constraint_rate_hz,
                ),
            ] {
                if !(x.is_finite() && x > 0.0) {
                    return Err(bad(k, x, "must be a positive number"));
                }
            }
            for (k, x) in [
                (
                    "gnss_ins.vehicle_constraint_min_speed_m_per_s",
                    v.vehicle_constraint_min_speed_m_per_s,
                ),
                (
                    "gnss_ins.vehicle_mount_sigma_deg",
                    v.vehicle_mount_sigma_deg,
                ),
            ] {
                if !(x.is_finite() && x >= 0.0) {
                    return Err(bad(k, x, "must be a number >= 0"));
                }
            }
            if let Some(x) = v.vehicle_point_lever_m.iter().find(|x| !x.is_finite()) {
                return Err(bad(
                    "gnss_ins.vehicle_point_lever_m",
                    *x,
                    "must be three finite numbers [m]",
                ));
            }
        }
        if !(self.align.epoch1_fraction > 0.05 && self.align.epoch1_fraction < 0.95) {
            return Err(bad(
                "align.epoch1_fraction",
                self.align.epoch1_fraction,
                "must be in (0.05, 0.95)",
            ));
        }
        Ok(())
    }

    /// The LDV optical geometry of the sheet (SI).
    pub fn ldv_geometry(&self) -> LdvGeometry {
        LdvGeometry {
            wavelength_m: self.ldv.wavelength_nm * 1e-9,
            inclination_rad: self.ldv.inclination_deg.to_radians(),
        }
    }

    /// The GPS error model of the `[gps]` section, if the sheet has one.
    pub fn gps_error_model(&self) -> Option<ldvnav_nav::calib::GpsErrorModel> {
        self.gps.map(|g| ldvnav_nav::calib::GpsErrorModel {
            gm_sigma_m: g.horizontal_gm_sigma_m,
            gm_tau_s: g.horizontal_gm_tau_s,
            white_sigma_m: g.horizontal_white_sigma_m,
            velocity_sigma_m_per_s: g.velocity_white_sigma_m_per_s,
        })
    }

    /// SI configuration for one mode, start position and calibration.
    pub fn to_config(&self, mode: Mode, start: Geodetic, cal: &CalibrationFile) -> FusionConfig {
        FusionConfig {
            mode,
            start,
            imu: ImuSpec {
                rate_hz: self.imu.rate_hz,
                gyro_bias_rad_per_s: self.imu.gyro_bias_deg_per_h * DEG_PER_H,
                gyro_arw_rad_per_sqrt_s: self.imu.gyro_arw_deg_per_sqrt_h.to_radians() / 60.0,
                accel_bias_m_per_s2: self.imu.accel_bias_ug * UG,
                accel_vrw_m_per_s_per_sqrt_s: self.imu.accel_vrw_ug_per_sqrt_hz * UG,
                gyro_bias_instability_rad_per_s: self.imu.gyro_bias_instability_deg_per_h
                    * DEG_PER_H,
                accel_bias_instability_m_per_s2: self.imu.accel_bias_instability_ug * UG,
                gyro_scale_factor: self.imu.gyro_scale_factor_ppm * 1e-6,
                gyro_nonorthogonality_rad: (self.imu.gyro_nonorthogonality_arcsec / 3600.0)
                    .to_radians(),
                accel_scale_factor: self.imu.accel_scale_factor_ppm * 1e-6,
                accel_nonorthogonality_rad: (self.imu.accel_nonorthogonality_arcsec / 3600.0)
                    .to_radians(),
            },
            ldv: LdvSpec {
                geometry: self.ldv_geometry(),
                rate_hz: self.ldv.rate_hz,
                noise_rel: [
                    self.ldv.noise_fwd_pct / 100.0,
                    self.ldv.noise_bwd_pct / 100.0,
                ],
                speed_range_m_per_s: (self.ldv.min_speed_km_h / 3.6, self.ldv.max_speed_km_h / 3.6),
                lever_arm_b: Vector3::from(self.ldv.lever_arm_m),
                scale_factor: cal.ldv.scale_factor_for(mode),
                // θ > 0: the IMU's heading exceeds the vehicle's, so the LDV (vehicle) forward
                // axis appears rotated counter-clockwise by θ in the body frame: C_l^b = R_z(θ).
                mounting: Euler {
                    pitch_rad: 0.0,
                    roll_rad: 0.0,
                    yaw_rad: cal.ldv.mounting_heading_deg.to_radians(),
                },
                latency_ns: (self.ldv.latency_s * 1e9).round() as u64,
                installation_states: matches!(mode, Mode::Ldv1d | Mode::Ldv2d)
                    && match self.filter.ldv_installation_states {
                        InstallationStatesName::Uncalibrated => *cal == CalibrationFile::default(),
                        InstallationStatesName::Always => true,
                        InstallationStatesName::Never => false,
                    },
            },
            align: AlignSpec {
                window_s: self.align.window_s,
                epoch1_fraction: self.align.epoch1_fraction,
                motion_threshold_m_per_s: self.align.motion_threshold_m_per_s,
                model: self.align.model,
                solver: self.align.solver,
                residual_noise: self.align.residual_noise,
                tilt_sigma_rad: self.align.tilt_sigma_deg.to_radians(),
                heading_sigma_rad: self.align.heading_sigma_deg.to_radians(),
                position_sigma_m: self.align.position_sigma_m,
            },
            velocity_model: self.filter.velocity_model,
            gate_chi2: self.filter.gate_chi2,
            extra_velocity_noise_m_per_s: self.filter.extra_velocity_noise_m_per_s,
            beam: BeamSpec {
                // Mode ldv-gnss is the beam-level filter with its GNSS aiding on.
                gnss_aiding: self.beam.gnss_aiding || mode == Mode::LdvGnss,
                ..self.beam_spec()
            },
            gnss: self.gnss_ins_spec(),
        }
    }

    fn gnss_ins_spec(&self) -> GnssInsSpec {
        let g = &self.gnss_ins;
        GnssInsSpec {
            align_speed_m_per_s: g.align_speed_m_per_s,
            align_tilt_sigma_rad: g.align_tilt_sigma_deg.to_radians(),
            align_heading_sigma_rad: g.align_heading_sigma_deg.to_radians(),
            align_heading_max_rad: g.align_heading_max_deg.to_radians(),
            velocity_sigma_m_per_s: g.velocity_sigma_m_per_s,
            position_sigma_m: g.position_sigma_m,
            vertical_sigma_m: g.vertical_sigma_m,
            // ppm/√h → 1/√s.
            scale_rw_per_sqrt_s: g.scale_walk_ppm_per_sqrt_h * 1e-6 / 60.0,
            lever_arm_b: Vector3::from(self.beam.gnss_lever_arm_m),
            gps_rate_hz: self.gps.map_or(default_gps_rate_hz(), |g| g.rate_hz),
            vehicle: g.vehicle_constraint.then(|| VehicleConstraintSpec {
                sigma_m_per_s: [
                    g.vehicle_lateral_sigma_m_per_s,
                    g.vehicle_vertical_sigma_m_per_s,
                ],
                interval_ns: (1e9 / g.vehicle_constraint_rate_hz).round() as u64,
                min_speed_m_per_s: g.vehicle_constraint_min_speed_m_per_s,
                mount_sigma_rad: g.vehicle_mount_sigma_deg.to_radians(),
                point_lever_b: Vector3::from(g.vehicle_point_lever_m),
            }),
        }
    }

    fn beam_spec(&self) -> BeamSpec {
        let b = &self.beam;
        let samples = |s: f64| (s * self.ldv.rate_hz).round().max(1.0);
        BeamSpec {
            beam_noise_floor_m_per_s: b.beam_noise_floor_m_per_s,
            lateral_sigma_m_per_s: b.lateral_velocity_sigma_m_per_s,
            zupt_sigma_m_per_s: b.zupt_sigma_m_per_s,
            scale_sigma: b.scale_sigma_pct / 100.0,
            mount_sigma_rad: [
                b.mount_pitch_sigma_deg.to_radians(),
                b.mount_heading_sigma_deg.to_radians(),
            ],
            // ppm/√h → 1/√s: × 1e-6 / 60; °/√h → rad/√s: × π/180 / 60.
            scale_rw_per_sqrt_s: b.scale_walk_ppm_per_sqrt_h * 1e-6 / 60.0,
            mount_rw_rad_per_sqrt_s: b.mount_walk_deg_per_sqrt_h.to_radians() / 60.0,
            fde: ldvnav_nav::kf_beam::FdeConfig {
                gate_nis: b.gate_chi2,
                reject_run_samples: b.fde_reject_run_samples.max(1),
                window_samples: samples(b.fde_window_s) as usize,
                window_nis: b.fde_window_chi2,
                stuck_samples: b.fde_stuck_samples.max(2),
                readmit_samples: samples(b.fde_readmit_s) as u32,
            },
            gnss_aiding: b.gnss_aiding,
            gnss_lever_arm_b: Vector3::from(b.gnss_lever_arm_m),
            gnss_velocity_sigma_m_per_s: b.gnss_velocity_sigma_m_per_s,
            start_position_sigma_m: b.start_position_sigma_m,
            first_pass_tilt_sigma_rad: b.first_pass_tilt_sigma_deg.to_radians(),
            smoother_mark_ns: (b.smoother_mark_interval_s * 1e9).round() as u64,
        }
    }
}

/// The replica's sensor file, embedded so the CLI works without a config directory.
pub const PAPER_2018_SENSORS: &str = include_str!("../../../config/sensors/paper-2018.toml");

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedded_sensor_file_parses_and_converts() {
        let s = SensorFile::parse_str("paper-2018.toml", PAPER_2018_SENSORS).unwrap();
        let c = s.to_config(
            Mode::Ldv2d,
            Geodetic::from_deg(28.2, 112.9, 50.0),
            &CalibrationFile::default(),
        );
        // 0.005 °/h = 2.424e-8 rad/s; 20 µg = 1.961e-4 m/s².
        assert!((c.imu.gyro_bias_rad_per_s - 2.424e-8).abs() < 1e-11);
        assert!((c.imu.accel_bias_m_per_s2 - 1.961e-4).abs() < 1e-7);
        assert!((c.ldv.speed_range_m_per_s.1 - 33.333).abs() < 1e-3);
        let g = s
            .gps_error_model()
            .expect("the replica sheet has a [gps] section");
        assert_eq!((g.gm_sigma_m, g.gm_tau_s), (2.5, 300.0));
        assert_eq!((g.white_sigma_m, g.velocity_sigma_m_per_s), (0.3, 0.05));
        // The section is optional, and checked when present.
        let cut = PAPER_2018_SENSORS.split("[gps]").next().unwrap_or_default();
        let without = SensorFile::parse_str("x.toml", cut).unwrap();
        assert!(without.gps_error_model().is_none());
        let text =
            PAPER_2018_SENSORS.replace("horizontal_gm_tau_s = 300.0", "horizontal_gm_tau_s = 0.0");
        let e = SensorFile::parse_str("x.toml", &text)
            .unwrap_err()
            .to_string();
        assert!(e.contains("gps.horizontal_gm_tau_s"), "{e}");
    }

    #[test]
    fn unknown_key_is_named() {
        let text = PAPER_2018_SENSORS.replace("[imu]\n", "[imu]\ngyro_bias_rad = 1\n");
        let e = SensorFile::parse_str("x.toml", &text)
            .unwrap_err()
            .to_string();
        assert!(e.contains("gyro_bias_rad"), "{e}");
    }

    /// `filter.ldv_installation_states`: by default only modes ldv2d and ldv1d without a calibration
    /// file estimates the installation; `always` and `never` override the calibration's say,
    /// no other mode takes it, and an absent key is the default.
    #[test]
    fn ldv_installation_states_follow_the_key_and_the_calibration() {
        let start = Geodetic::from_deg(28.2, 112.9, 50.0);
        let none = CalibrationFile::default();
        let mut cal = CalibrationFile::default();
        cal.ldv.scale_factor = 1.0011;
        let sheet = |v: &str| {
            let line = "ldv_installation_states = \"uncalibrated\"";
            assert!(PAPER_2018_SENSORS.contains(line));
            SensorFile::parse_str("x.toml", &PAPER_2018_SENSORS.replace(line, v)).unwrap()
        };
        let on = |s: &SensorFile, mode, c| s.to_config(mode, start, c).ldv.installation_states;
        for (key, uncal, calibrated) in [
            ("", true, false),
            ("ldv_installation_states = \"uncalibrated\"", true, false),
            ("ldv_installation_states = \"always\"", true, true),
            ("ldv_installation_states = \"never\"", false, false),
        ] {
            let s = sheet(key);
            for m in [Mode::Ldv2d, Mode::Ldv1d] {
                assert_eq!(on(&s, m, &none), uncal, "{key} {m:?}");
                assert_eq!(on(&s, m, &cal), calibrated, "{key} {m:?}");
            }
            for m in [Mode::PureSins, Mode::LdvBeam, Mode::GnssIns, Mode::LdvGnss] {
                assert!(!on(&s, m, &none), "{key} {m:?}");
            }
        }
        let e = SensorFile::parse_str(
            "x.toml",
            &PAPER_2018_SENSORS.replace("\"uncalibrated\"", "\"sometimes\""),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("sometimes"), "{e}");
    }

    /// `ldv.latency_s`: 0 when absent (and not written back then), converted to ns, and a
    /// negative value (a stamp before its measurement) refused by name.
    #[test]
    fn ldv_latency_is_optional_and_checked() {
        let start = Geodetic::from_deg(28.2, 112.9, 50.0);
        let s = SensorFile::parse_str("x.toml", PAPER_2018_SENSORS).unwrap();
        assert_eq!(s.ldv.latency_s, 0.0);
        let cal = CalibrationFile::default();
        assert_eq!(s.to_config(Mode::Ldv2d, start, &cal).ldv.latency_ns, 0);
        assert!(!toml::to_string(&s).unwrap().contains("latency_s"));
        let with =
            |v: &str| PAPER_2018_SENSORS.replace("[ldv]\n", &format!("[ldv]\nlatency_s = {v}\n"));
        let s = SensorFile::parse_str("x.toml", &with("0.0025")).unwrap();
        assert_eq!(
            s.to_config(Mode::Ldv2d, start, &cal).ldv.latency_ns,
            2_500_000
        );
        let e = SensorFile::parse_str("x.toml", &with("-0.002"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("ldv.latency_s"), "{e}");
    }

    /// Zero priors and gates, and negative noise, were accepted and gave a filter that
    /// produced nothing (rc 0): each is refused naming its key.
    #[test]
    fn zero_priors_zero_gates_and_negative_noise_are_named() {
        let sheet = |from: &str, to: &str| {
            assert!(PAPER_2018_SENSORS.contains(from), "{from}");
            SensorFile::parse_str("x.toml", &PAPER_2018_SENSORS.replace(from, to))
                .unwrap_err()
                .to_string()
        };
        for (from, to, key) in [
            (
                "tilt_sigma_deg = 0.01",
                "tilt_sigma_deg = 0.0",
                "align.tilt_sigma_deg",
            ),
            (
                "heading_sigma_deg = 0.05",
                "heading_sigma_deg = 0",
                "align.heading_sigma_deg",
            ),
            ("gate_chi2 = 21.1", "gate_chi2 = 0.0", "filter.gate_chi2"),
            ("gate_chi2 = 21.1", "gate_chi2 = -3.0", "filter.gate_chi2"),
        ] {
            let e = sheet(from, to);
            assert!(e.contains(key), "{to}: {e}");
        }
        let neg = PAPER_2018_SENSORS
            .lines()
            .find(|l| l.starts_with("gyro_arw_deg_per_sqrt_h"))
            .unwrap();
        let e = sheet(neg, "gyro_arw_deg_per_sqrt_h = -0.001");
        assert!(e.contains("imu.gyro_arw_deg_per_sqrt_h"), "{e}");
        let neg = PAPER_2018_SENSORS
            .lines()
            .find(|l| l.starts_with("noise_fwd_pct"))
            .unwrap();
        let e = sheet(neg, "noise_fwd_pct = -0.04");
        assert!(e.contains("ldv.noise_fwd_pct"), "{e}");
    }

    #[test]
    fn bad_value_is_named() {
        let text = PAPER_2018_SENSORS.replace("inclination_deg = 30.0", "inclination_deg = 95.0");
        let e = SensorFile::parse_str("x.toml", &text)
            .unwrap_err()
            .to_string();
        assert!(e.contains("ldv.inclination_deg"), "{e}");
    }
}
