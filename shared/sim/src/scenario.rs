//! Scenario files: TOML with the unit in every key name, converted to SI exactly once here.
//!
//! Parsing is two-stage so that every error names what is wrong: serde (with
//! `deny_unknown_fields`) rejects unknown or misspelt keys and reports missing ones, then
//! [`Scenario::from_toml_str`] checks values and walks the segment list (see
//! [`crate::profile`]) so that an impossible segment is reported with its index and kind.

use std::path::{Path, PathBuf};

use ldvnav_nav::earth::Geodetic;
use ldvnav_nav::ldv::LdvGeometry;
use nalgebra::Vector3;
use serde::Deserialize;
use thiserror::Error;

/// Standard gravity used to convert µg figures to m/s² (the unit datasheets mean).
pub const STANDARD_GRAVITY_M_PER_S2: f64 = 9.806_65;
const DEG: f64 = core::f64::consts::PI / 180.0;
const ARCSEC: f64 = DEG / 3600.0;
const UG: f64 = 1e-6 * STANDARD_GRAVITY_M_PER_S2;

/// Why a scenario could not be loaded.
#[derive(Debug, Error)]
pub enum ScenarioError {
    /// The file could not be read.
    #[error("cannot read scenario {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// TOML syntax, an unknown key, a missing key or a wrongly typed value (the message names
    /// the key).
    #[error("scenario TOML: {0}")]
    Parse(String),
    /// A value outside its physical range.
    #[error("[{section}] {key}: {reason}")]
    Invalid {
        /// TOML section.
        section: &'static str,
        /// Key within the section.
        key: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// A segment that is malformed or impossible to drive.
    #[error("segment {index} ({kind}): {reason}")]
    Segment {
        /// 0-based index in the `[[segment]]` list.
        index: usize,
        /// The segment's `kind` (or "?" when it has none).
        kind: String,
        /// What is wrong.
        reason: String,
    },
}

// ---------------------------------------------------------------------------------------------
// Raw file layout (units in key names).
// ---------------------------------------------------------------------------------------------

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawScenario {
    name: String,
    #[serde(default)]
    description: String,
    start: RawStart,
    limits: RawLimits,
    imu: RawImu,
    ldv: RawLdv,
    gps: RawGps,
    body: RawBody,
    /// The sensor sheet the navigation of this scenario uses, by name (config/sensors/NAME.toml).
    #[serde(default)]
    sensor_sheet: Option<String>,
    /// A drive generated leg after leg (instead of the segment list).
    #[serde(default)]
    endless: Option<RawEndless>,
    /// A route generated once from a seed (instead of the segment list).
    #[serde(default)]
    route: Option<RawRoute>,
    /// Kept as plain TOML values so each segment is decoded on its own and its errors carry
    /// the segment's index.
    #[serde(default)]
    segment: Vec<toml::Value>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawEndless {
    route_seed: u64,
    #[serde(default = "default_blocks_per_leg")]
    blocks_per_leg: usize,
    #[serde(default)]
    warmup_s: f64,
    #[serde(default = "default_mean_block_m")]
    mean_block_m: f64,
}

/// `[route]`: the generator's parameters (`routegen::RouteParams`), units in the key names.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRoute {
    seed: u64,
    warmup_s: f64,
    blocks: usize,
    mean_block_m: f64,
    stop_fraction: f64,
    stop_min_s: f64,
    stop_max_s: f64,
    cruise_min_km_h: f64,
    cruise_max_km_h: f64,
    grade_fraction: f64,
    max_grade_pct: f64,
    heading_bias: f64,
}

fn default_true() -> bool {
    true
}

fn default_blocks_per_leg() -> usize {
    8
}

fn default_mean_block_m() -> f64 {
    600.0
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawStart {
    lat_deg: f64,
    lon_deg: f64,
    height_m: f64,
    heading_deg: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawLimits {
    max_accel_m_per_s2: f64,
    max_brake_m_per_s2: f64,
    max_lateral_accel_m_per_s2: f64,
    max_speed_km_h: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawImu {
    #[serde(default)]
    preset: Option<String>,
    rate_hz: f64,
    gyro_bias_deg_per_h: Option<f64>,
    gyro_arw_deg_per_sqrt_h: Option<f64>,
    gyro_scale_factor_ppm: Option<f64>,
    gyro_nonorthogonality_arcsec: Option<f64>,
    accel_bias_ug: Option<f64>,
    accel_vrw_ug_per_sqrt_hz: Option<f64>,
    accel_scale_factor_ppm: Option<f64>,
    accel_nonorthogonality_arcsec: Option<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawLdv {
    wavelength_nm: f64,
    inclination_deg: f64,
    rate_hz: f64,
    fwd_noise_pct: f64,
    bwd_noise_pct: f64,
    fwd_scale_error_sigma_pct: f64,
    bwd_scale_error_sigma_pct: f64,
    mount_heading_sigma_deg: f64,
    mount_pitch_sigma_deg: f64,
    mount_roll_sigma_deg: f64,
    lever_arm_m: [f64; 3],
    min_speed_km_h: f64,
    max_speed_km_h: f64,
    #[serde(default)]
    fwd_dropout_rate_per_min: f64,
    #[serde(default)]
    fwd_dropout_duration_min_s: f64,
    #[serde(default)]
    fwd_dropout_duration_max_s: f64,
    #[serde(default)]
    bwd_dropout_rate_per_min: f64,
    #[serde(default)]
    bwd_dropout_duration_min_s: f64,
    #[serde(default)]
    bwd_dropout_duration_max_s: f64,
    #[serde(default)]
    clock_offset_s: f64,
    #[serde(default)]
    clock_drift_ppm: f64,
    #[serde(default)]
    clock_jitter_s: f64,
    #[serde(default)]
    latency_s: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawGps {
    rate_hz: f64,
    horizontal_gm_sigma_m: f64,
    horizontal_gm_tau_s: f64,
    horizontal_white_sigma_m: f64,
    vertical_gm_sigma_m: f64,
    vertical_gm_tau_s: f64,
    vertical_white_sigma_m: f64,
    velocity_white_sigma_m_per_s: f64,
    #[serde(default = "default_true")]
    reports_velocity: bool,
    #[serde(default)]
    outage_period_s: f64,
    #[serde(default)]
    outage_duration_s: f64,
    #[serde(default)]
    outage_offset_s: f64,
    #[serde(default)]
    long_outage_start_s: f64,
    #[serde(default)]
    long_outage_duration_s: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawBody {
    wheelbase_m: f64,
    heave_hz: f64,
    pitch_hz: f64,
    damping_ratio: f64,
    pitch_deg_per_m_per_s2: f64,
    roll_deg_per_m_per_s2: f64,
    wheel_hop_hz: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSegment {
    kind: String,
    label: Option<String>,
    duration_s: Option<f64>,
    distance_m: Option<f64>,
    to_speed_km_h: Option<f64>,
    rate_m_per_s2: Option<f64>,
    angle_deg: Option<f64>,
    direction: Option<String>,
    radius_m: Option<f64>,
    rate_deg_per_s: Option<f64>,
    grade_pct: Option<f64>,
    road_class: Option<String>,
}

// ---------------------------------------------------------------------------------------------
// SI scenario.
// ---------------------------------------------------------------------------------------------

/// A scenario in SI units (rad, m, s, m/s, rad/s), ready to simulate.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    /// Short name.
    pub name: String,
    /// Free text.
    pub description: String,
    /// Initial position and heading.
    pub start: Start,
    /// Driving limits every segment is checked against.
    pub limits: Limits,
    /// IMU rate and error magnitudes (1σ).
    pub imu: ImuSpec,
    /// LDV geometry, rate and error magnitudes.
    pub ldv: LdvSpec,
    /// GPS rate and error model.
    pub gps: GpsSpec,
    /// Vehicle body (half-car) parameters.
    pub body: BodySpec,
    /// The route, driven in order (of an endless scenario: its first leg).
    pub segments: Vec<Segment>,
    /// The sensor sheet its navigation uses, by name (`config/sensors/<name>.toml`).
    pub sensor_sheet: Option<String>,
    /// A drive without end: generated routes driven one after the other
    /// ([`crate::routegen::leg_segments`], [`crate::Simulator`]).
    pub endless: Option<Endless>,
    /// The generator and seed its segments were drawn from, for a generated route (`[route]`
    /// in the file, or [`Scenario::with_generated_route`]).
    pub route: Option<GeneratedRoute>,
}

/// A route drawn once by [`crate::routegen::generate`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GeneratedRoute {
    /// Route seed.
    pub seed: u64,
    /// Shape of the route.
    pub params: crate::RouteParams,
}

/// An endless drive: legs of generated urban route (`routegen`), each ending at a stop, driven
/// one after the other from where the last one stopped.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Endless {
    /// Seed of the route generator (leg k draws its route from this seed and k).
    pub route_seed: u64,
    /// Blocks (junction to junction) per leg.
    pub blocks_per_leg: usize,
    /// Standing still before the first leg [s].
    pub warmup_s: f64,
    /// Mean cruise length of a block [m].
    pub mean_block_m: f64,
}

/// Initial state: at rest at `pos` facing `heading_rad` (clockwise from north).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Start {
    /// Geodetic start position.
    pub pos: Geodetic,
    /// Heading clockwise from north [rad].
    pub heading_rad: f64,
}

/// Driving limits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// Largest peak acceleration of an `accelerate` segment [m/s²].
    pub max_accel_m_per_s2: f64,
    /// Largest peak deceleration of a `brake` segment [m/s²].
    pub max_brake_m_per_s2: f64,
    /// Largest lateral acceleration of a turn [m/s²].
    pub max_lateral_accel_m_per_s2: f64,
    /// Largest speed [m/s].
    pub max_speed_m_per_s: f64,
}

/// IMU error magnitudes (1σ), SI.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuSpec {
    /// Output rate [Hz].
    pub rate_hz: f64,
    /// Constant gyro bias per axis [rad/s].
    pub gyro_bias_rad_per_s: f64,
    /// Angle random walk [rad/√s].
    pub gyro_arw_rad_per_sqrt_s: f64,
    /// Gyro scale-factor error (dimensionless).
    pub gyro_scale_factor: f64,
    /// Gyro axis non-orthogonality [rad].
    pub gyro_nonorthogonality_rad: f64,
    /// Constant accelerometer bias per axis [m/s²].
    pub accel_bias_m_per_s2: f64,
    /// Velocity random walk [m/s/√s] (= m/s²/√Hz).
    pub accel_vrw_m_per_s_per_sqrt_s: f64,
    /// Accelerometer scale-factor error (dimensionless).
    pub accel_scale_factor: f64,
    /// Accelerometer axis non-orthogonality [rad].
    pub accel_nonorthogonality_rad: f64,
}

impl ImuSpec {
    /// The replica's navigation-grade RLG IMU (docs/replica.md table).
    pub fn navigation() -> Self {
        Self::from_datasheet(200.0, [0.005, 0.0008, 5.0, 5.0], [20.0, 10.0, 20.0, 5.0])
    }

    /// A typical tactical-grade (FOG/MEMS) IMU: 1 °/h, 0.05 °/√h; 300 µg, 50 µg/√Hz.
    pub fn tactical() -> Self {
        Self::from_datasheet(200.0, [1.0, 0.05, 100.0, 30.0], [300.0, 50.0, 300.0, 30.0])
    }

    /// A typical automotive MEMS IMU: 10 °/h, 0.3 °/√h; 2 mg, 100 µg/√Hz.
    pub fn mems() -> Self {
        Self::from_datasheet(
            200.0,
            [10.0, 0.3, 1000.0, 360.0],
            [2000.0, 100.0, 1000.0, 360.0],
        )
    }

    /// From datasheet units: gyro [°/h, °/√h, ppm, ″], accel [µg, µg/√Hz, ppm, ″].
    fn from_datasheet(rate_hz: f64, g: [f64; 4], a: [f64; 4]) -> Self {
        Self {
            rate_hz,
            gyro_bias_rad_per_s: g[0] * DEG / 3600.0,
            gyro_arw_rad_per_sqrt_s: g[1] * DEG / 60.0,
            gyro_scale_factor: g[2] * 1e-6,
            gyro_nonorthogonality_rad: g[3] * ARCSEC,
            accel_bias_m_per_s2: a[0] * UG,
            accel_vrw_m_per_s_per_sqrt_s: a[1] * UG,
            accel_scale_factor: a[2] * 1e-6,
            accel_nonorthogonality_rad: a[3] * ARCSEC,
        }
    }
}

/// Burst dropouts of one LDV beam: bursts start as a Poisson process while the beam is up.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Dropout {
    /// Burst start rate while the beam is up [1/s] (0 = never).
    pub rate_per_s: f64,
    /// Shortest burst [s].
    pub min_s: f64,
    /// Longest burst [s] (durations uniform in [min, max]).
    pub max_s: f64,
}

/// LDV geometry and error magnitudes, SI.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LdvSpec {
    /// Wavelength and inclination.
    pub geometry: LdvGeometry,
    /// Output rate [Hz].
    pub rate_hz: f64,
    /// Per-sample noise relative to the beam's speed, [forward, backward] (1σ, fraction).
    pub noise_rel: [f64; 2],
    /// Per-vehicle beam scale error, [forward, backward] (1σ, fraction).
    pub scale_error_sigma: [f64; 2],
    /// Mounting angle 1σ: heading (yaw), pitch, roll [rad].
    pub mount_sigma_rad: [f64; 3],
    /// Lever arm IMU → beam crossing point in the body frame [m].
    pub lever_arm_b_m: Vector3<f64>,
    /// Slowest valid forward speed [m/s].
    pub min_speed_m_per_s: f64,
    /// Fastest valid forward speed [m/s].
    pub max_speed_m_per_s: f64,
    /// Dropouts, [forward, backward].
    pub dropout: [Dropout; 2],
    /// The LDV's own clock: when it samples and how its samples are stamped.
    pub clock: LdvClock,
}

/// The LDV's sampling clock and stamping, SI (`[ldv]` keys `clock_offset_s`,
/// `clock_drift_ppm`, `clock_jitter_s`, `latency_s`; all zero by default).
///
/// What is modelled: the LDV samples on ticks of its own oscillator, sample k at the true
/// instant t_k = offset + k / (rate (1 + drift)) on the run's (the IMU's) time axis — a
/// positive drift is an oscillator running fast, so its ticks come more often. The sample
/// reaches the acquisition `latency` later and is stamped there, on the run's time axis, with
/// a stamping noise: stamp_k = t_k + latency + jitter_k. The stamp is thus also the delivery
/// time: the simulator emits the sample at its stamp, in time order with the other streams,
/// so a consumer sees it when a real acquisition would, and what it has to undo is the
/// latency (a constant it can be told: the sensor sheet's `ldv.latency_s`) and the jitter
/// (noise). The stamps are on the IMU's time axis, not on the LDV's oscillator: a stamp that
/// drifted with the oscillator (50 ppm is 0.18 s per hour) would need a clock model in the
/// filter, which real acquisitions replace by stamping on the host clock.
///
/// With everything zero and a period that is a whole number of the truth's half-IMU-interval
/// nodes, samples fall on nodes and are taken from them exactly as before; otherwise each
/// sample is evaluated from the truth at its own instant.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LdvClock {
    /// True instant of the first sample [s] (the phase against the IMU's ticks).
    pub offset_s: f64,
    /// Oscillator rate error (fraction; +50 ppm = 5e-5: fast).
    pub drift: f64,
    /// Stamp noise, 1σ [s] (Gaussian, clipped at 3σ so that stamps keep their order).
    pub jitter_s: f64,
    /// Transport latency: stamp minus true instant, before jitter [s].
    pub latency_s: f64,
}

impl LdvClock {
    /// True when the clock is the default one (no phase, drift, jitter or latency).
    pub fn is_ideal(&self) -> bool {
        self.offset_s == 0.0 && self.drift == 0.0 && self.jitter_s == 0.0 && self.latency_s == 0.0
    }
}

/// GPS error model, SI: per axis a first-order Gauss–Markov process plus white noise.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GpsSpec {
    /// Output rate [Hz].
    pub rate_hz: f64,
    /// Horizontal Gauss–Markov 1σ per axis [m].
    pub horizontal_gm_sigma_m: f64,
    /// Horizontal correlation time [s].
    pub horizontal_gm_tau_s: f64,
    /// Horizontal white noise 1σ per axis [m].
    pub horizontal_white_sigma_m: f64,
    /// Vertical Gauss–Markov 1σ [m].
    pub vertical_gm_sigma_m: f64,
    /// Vertical correlation time [s].
    pub vertical_gm_tau_s: f64,
    /// Vertical white noise 1σ [m].
    pub vertical_white_sigma_m: f64,
    /// Velocity white noise 1σ per axis [m/s].
    pub velocity_white_sigma_m_per_s: f64,
    /// Whether the fixes carry the velocity (`false`: position only, as a receiver that
    /// outputs no Doppler velocity, or KF-GINS's GNSS files).
    pub reports_velocity: bool,
    /// GNSS outages (tunnels, urban canyons): one of `outage_duration_s` every
    /// `outage_period_s`, the first starting at `outage_offset_s` (period 0: none) [s].
    pub outage_period_s: f64,
    /// See `outage_period_s` [s].
    pub outage_duration_s: f64,
    /// See `outage_period_s` [s].
    pub outage_offset_s: f64,
    /// One more outage from `long_outage_start_s` for `long_outage_duration_s` (0: none) [s].
    pub long_outage_start_s: f64,
    /// See `long_outage_start_s` [s].
    pub long_outage_duration_s: f64,
}

impl GpsSpec {
    /// Whether the receiver has no fix at drive time `t_s` (inside an outage).
    pub fn in_outage(&self, t_s: f64) -> bool {
        let periodic = self.outage_period_s > 0.0
            && t_s >= self.outage_offset_s
            && (t_s - self.outage_offset_s) % self.outage_period_s < self.outage_duration_s;
        let long = self.long_outage_duration_s > 0.0
            && t_s >= self.long_outage_start_s
            && t_s < self.long_outage_start_s + self.long_outage_duration_s;
        periodic || long
    }
}

/// Half-car body model, SI.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BodySpec {
    /// Axle distance [m]; the IMU sits midway, at the pitch centre.
    pub wheelbase_m: f64,
    /// Heave natural frequency [rad/s].
    pub heave_rad_per_s: f64,
    /// Pitch natural frequency [rad/s].
    pub pitch_rad_per_s: f64,
    /// Damping ratio of both modes.
    pub damping_ratio: f64,
    /// Quasi-static pitch per longitudinal acceleration [rad per m/s²], nose up accelerating.
    pub pitch_rad_per_m_per_s2: f64,
    /// Quasi-static roll per lateral (centripetal) acceleration [rad per m/s²], body leaning
    /// out of the turn.
    pub roll_rad_per_m_per_s2: f64,
    /// Tyre/unsprung-mass low-pass corner frequency of each wheel's road input [rad/s].
    pub wheel_hop_rad_per_s: f64,
}

/// ISO 8608 road roughness class.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RoadClass {
    /// Very good.
    A,
    /// Good.
    B,
    /// Average.
    C,
    /// Poor.
    D,
    /// Very poor.
    E,
}

impl RoadClass {
    /// Displacement PSD at n₀ = 0.1 cycles/m, G_d(n₀) [m³]: the geometric mean of the class
    /// band in ISO 8608 (each class is a factor 4 above the previous, A = 16·10⁻⁶).
    pub fn gd_n0_m3(self) -> f64 {
        match self {
            RoadClass::A => 16e-6,
            RoadClass::B => 64e-6,
            RoadClass::C => 256e-6,
            RoadClass::D => 1024e-6,
            RoadClass::E => 4096e-6,
        }
    }

    fn parse(s: &str) -> Option<Self> {
        match s {
            "A" => Some(Self::A),
            "B" => Some(Self::B),
            "C" => Some(Self::C),
            "D" => Some(Self::D),
            "E" => Some(Self::E),
            _ => None,
        }
    }
}

/// Turn direction.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Direction {
    /// Counter-clockwise seen from above (yaw ψ increases, heading decreases).
    Left,
    /// Clockwise (heading increases).
    Right,
}

/// How tight a turn is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TurnShape {
    /// Path radius [m]; the yaw rate follows from the speed.
    Radius(f64),
    /// Yaw rate [rad/s].
    Rate(f64),
}

/// How long a cruise lasts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CruiseLength {
    /// Distance [m].
    Distance(f64),
    /// Duration [s].
    Duration(f64),
}

/// What a segment does.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SegmentKind {
    /// Standing still.
    Stationary {
        /// [s]
        duration_s: f64,
    },
    /// Jerk-limited speed increase; `rate` is the peak acceleration.
    Accelerate {
        /// Target speed [m/s].
        to_speed_m_per_s: f64,
        /// Peak acceleration [m/s²].
        rate_m_per_s2: f64,
    },
    /// Jerk-limited speed decrease; `rate` is the peak deceleration.
    Brake {
        /// Target speed [m/s].
        to_speed_m_per_s: f64,
        /// Peak deceleration [m/s²] (positive).
        rate_m_per_s2: f64,
    },
    /// Constant speed, straight.
    Cruise(CruiseLength),
    /// A heading change at constant speed: a junction turn (`curve == false`) or a long curve.
    Turn {
        /// Heading change magnitude [rad].
        angle_rad: f64,
        /// Which way.
        direction: Direction,
        /// Radius or rate.
        shape: TurnShape,
        /// Long curve rather than a junction turn (statistics only).
        curve: bool,
    },
}

impl SegmentKind {
    /// The TOML `kind` string.
    pub fn name(&self) -> &'static str {
        match self {
            SegmentKind::Stationary { .. } => "stationary",
            SegmentKind::Accelerate { .. } => "accelerate",
            SegmentKind::Brake { .. } => "brake",
            SegmentKind::Cruise(_) => "cruise",
            SegmentKind::Turn { curve: false, .. } => "turn",
            SegmentKind::Turn { curve: true, .. } => "curve",
        }
    }
}

/// One route segment.
#[derive(Debug, Clone, PartialEq)]
pub struct Segment {
    /// What it does.
    pub kind: SegmentKind,
    /// Road grade from this segment on, as an angle [rad] (`None`: unchanged).
    pub grade_rad: Option<f64>,
    /// Road class from this segment on (`None`: unchanged; required on segment 0).
    pub road_class: Option<RoadClass>,
    /// Optional name (e.g. the calibration stops "P" and "Q").
    pub label: Option<String>,
}

impl Scenario {
    /// Reads and validates a scenario file.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, ScenarioError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| ScenarioError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_toml_str(&text)
    }

    /// Parses, converts to SI and validates (including driving every segment).
    pub fn from_toml_str(text: &str) -> Result<Self, ScenarioError> {
        let raw: RawScenario =
            toml::from_str(text).map_err(|e| ScenarioError::Parse(e.to_string()))?;
        let start = Start {
            pos: Geodetic::from_deg(raw.start.lat_deg, raw.start.lon_deg, raw.start.height_m),
            heading_rad: raw.start.heading_deg * DEG,
        };
        check("start", "lat_deg", raw.start.lat_deg, -89.0, 89.0)?;
        check("start", "lon_deg", raw.start.lon_deg, -180.0, 360.0)?;
        check("start", "height_m", raw.start.height_m, -500.0, 9000.0)?;
        check("start", "heading_deg", raw.start.heading_deg, -360.0, 360.0)?;

        let l = &raw.limits;
        check_pos("limits", "max_accel_m_per_s2", l.max_accel_m_per_s2)?;
        check_pos("limits", "max_brake_m_per_s2", l.max_brake_m_per_s2)?;
        check_pos(
            "limits",
            "max_lateral_accel_m_per_s2",
            l.max_lateral_accel_m_per_s2,
        )?;
        check_pos("limits", "max_speed_km_h", l.max_speed_km_h)?;
        let limits = Limits {
            max_accel_m_per_s2: l.max_accel_m_per_s2,
            max_brake_m_per_s2: l.max_brake_m_per_s2,
            max_lateral_accel_m_per_s2: l.max_lateral_accel_m_per_s2,
            max_speed_m_per_s: l.max_speed_km_h / 3.6,
        };

        let imu = convert_imu(&raw.imu)?;
        let ldv = convert_ldv(&raw.ldv, imu.rate_hz)?;
        let gps = convert_gps(&raw.gps, imu.rate_hz)?;
        let body = convert_body(&raw.body)?;

        let mut segments = Vec::with_capacity(raw.segment.len());
        for (index, value) in raw.segment.into_iter().enumerate() {
            segments.push(convert_segment(index, value)?);
        }
        let endless = match raw.endless {
            None => None,
            Some(e) => {
                if !segments.is_empty() {
                    return Err(ScenarioError::Parse(
                        "[endless] generates the route: a scenario has either [endless] or \
                         [[segment]]s, not both"
                            .into(),
                    ));
                }
                if !(1..=1000).contains(&e.blocks_per_leg) {
                    return Err(ScenarioError::Parse(format!(
                        "endless.blocks_per_leg = {}: must be 1 to 1000",
                        e.blocks_per_leg
                    )));
                }
                check("endless", "warmup_s", e.warmup_s, 0.0, 3600.0)?;
                check("endless", "mean_block_m", e.mean_block_m, 50.0, 10_000.0)?;
                let e = Endless {
                    route_seed: e.route_seed,
                    blocks_per_leg: e.blocks_per_leg,
                    warmup_s: e.warmup_s,
                    mean_block_m: e.mean_block_m,
                };
                // Legs join at whole seconds, where every stream has a sample (see
                // `Simulator`): each rate must divide 1 Hz's period, and the LDV be on the
                // IMU's clock.
                for (name, r) in [
                    ("imu.rate_hz", imu.rate_hz),
                    ("ldv.rate_hz", ldv.rate_hz),
                    ("gps.rate_hz", gps.rate_hz),
                ] {
                    let period_ns = (1e9 / r).round() as u64;
                    if period_ns == 0 || !1_000_000_000u64.is_multiple_of(period_ns) {
                        return Err(ScenarioError::Parse(format!(
                            "{name} = {r}: an endless drive needs rates whose period divides 1 s"
                        )));
                    }
                }
                if !ldv.clock.is_ideal() {
                    return Err(ScenarioError::Parse(
                        "an endless drive needs the LDV on the IMU's clock (no clock_* or \
                         latency_s keys)"
                            .into(),
                    ));
                }
                segments = crate::routegen::leg_segments(&e, 0, &limits);
                Some(e)
            }
        };
        let route = match raw.route {
            None => None,
            Some(r) => {
                if !segments.is_empty() || endless.is_some() {
                    return Err(ScenarioError::Parse(
                        "[route] generates the route: a scenario has one of [route], [endless] \
                         or [[segment]]s"
                            .into(),
                    ));
                }
                let g = convert_route(&r)?;
                segments = crate::routegen::generate(g.seed, &g.params);
                Some(g)
            }
        };
        if segments.is_empty() {
            return Err(ScenarioError::Parse(
                "at least one [[segment]] is required".into(),
            ));
        }
        if let Some(name) = &raw.sensor_sheet
            && (name.is_empty()
                || !name
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_'))
        {
            return Err(ScenarioError::Parse(format!(
                "sensor_sheet = {name:?}: a sheet's name (config/sensors/<name>.toml: letters, \
                 digits, - and _)"
            )));
        }
        let scenario = Scenario {
            name: raw.name,
            description: raw.description,
            start,
            limits,
            imu,
            ldv,
            gps,
            body,
            segments,
            sensor_sheet: raw.sensor_sheet,
            endless,
            route,
        };
        // Driving the route once catches impossible segments at load time, with their index.
        let route = crate::profile::Route::build(&scenario)?;
        if route.duration_s > MAX_DURATION_S {
            return Err(ScenarioError::Parse(format!(
                "the segments last {:.0} s: a scenario lasts at most {MAX_DURATION_S} s",
                route.duration_s
            )));
        }
        Ok(scenario)
    }

    /// Longest scenario [s]: a day of driving (24 h, ~11 times the replica drive; its recording
    /// is some 4 GB). A typo such as `duration_s = 1e12` would otherwise fill the disk.
    pub const MAX_DURATION_S: f64 = MAX_DURATION_S;

    /// Length of the scenario [s] (sum of the segment durations).
    pub fn duration_s(&self) -> f64 {
        crate::profile::Route::build(self)
            .map(|r| r.duration_s)
            .unwrap_or(0.0)
    }
}

/// See [`Scenario::MAX_DURATION_S`].
const MAX_DURATION_S: f64 = 86_400.0;
/// Longest segment distance [m]: a day at the highest speed a scenario allows is far less.
const MAX_DISTANCE_M: f64 = 10_000_000.0;

fn check(
    section: &'static str,
    key: &'static str,
    v: f64,
    lo: f64,
    hi: f64,
) -> Result<(), ScenarioError> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        Err(ScenarioError::Invalid {
            section,
            key,
            reason: format!("{v} outside [{lo}, {hi}]"),
        })
    }
}

fn check_pos(section: &'static str, key: &'static str, v: f64) -> Result<(), ScenarioError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(ScenarioError::Invalid {
            section,
            key,
            reason: format!("{v} must be > 0"),
        })
    }
}

fn check_nonneg(section: &'static str, key: &'static str, v: f64) -> Result<(), ScenarioError> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        Err(ScenarioError::Invalid {
            section,
            key,
            reason: format!("{v} must be ≥ 0"),
        })
    }
}

/// The simulator evaluates the truth at half-IMU-interval nodes, so every other stream's
/// period must be a whole number of those nodes (and the IMU period whole nanoseconds).
fn check_period(
    section: &'static str,
    rate_hz: f64,
    imu_rate_hz: f64,
) -> Result<(), ScenarioError> {
    check_pos(section, "rate_hz", rate_hz)?;
    let node_ns = 0.5e9 / imu_rate_hz;
    let period_ns = 1e9 / rate_hz;
    let ratio = period_ns / node_ns;
    if (ratio - ratio.round()).abs() > 1e-9 || ratio.round() < 1.0 {
        return Err(ScenarioError::Invalid {
            section,
            key: "rate_hz",
            reason: format!(
                "{rate_hz} Hz: the period must be a whole multiple of half the IMU interval ({node_ns} ns)"
            ),
        });
    }
    Ok(())
}

fn convert_imu(r: &RawImu) -> Result<ImuSpec, ScenarioError> {
    let preset = match r.preset.as_deref() {
        None => None,
        Some("navigation") => Some(ImuSpec::navigation()),
        Some("tactical") => Some(ImuSpec::tactical()),
        Some("mems") => Some(ImuSpec::mems()),
        Some(other) => {
            return Err(ScenarioError::Invalid {
                section: "imu",
                key: "preset",
                reason: format!("unknown preset {other:?} (navigation, tactical, mems)"),
            });
        }
    };
    check_pos("imu", "rate_hz", r.rate_hz)?;
    let period_ns = 1e9 / r.rate_hz;
    if (period_ns - period_ns.round()).abs() > 1e-6 || !(period_ns.round() as u64).is_multiple_of(4)
    {
        return Err(ScenarioError::Invalid {
            section: "imu",
            key: "rate_hz",
            reason: format!(
                "{} Hz: the period must be a whole multiple of 4 ns",
                r.rate_hz
            ),
        });
    }
    // Each value: explicit key first, else the preset, else the key is missing.
    let pick = |key: &'static str,
                v: Option<f64>,
                p: Option<f64>,
                scale: f64|
     -> Result<f64, ScenarioError> {
        let out = match (v, p) {
            (Some(x), _) => x * scale,
            (None, Some(x)) => x,
            (None, None) => {
                return Err(ScenarioError::Invalid {
                    section: "imu",
                    key,
                    reason: "missing (give it or set `preset`)".into(),
                });
            }
        };
        check_nonneg("imu", key, out)?;
        Ok(out)
    };
    Ok(ImuSpec {
        rate_hz: r.rate_hz,
        gyro_bias_rad_per_s: pick(
            "gyro_bias_deg_per_h",
            r.gyro_bias_deg_per_h,
            preset.map(|p| p.gyro_bias_rad_per_s),
            DEG / 3600.0,
        )?,
        gyro_arw_rad_per_sqrt_s: pick(
            "gyro_arw_deg_per_sqrt_h",
            r.gyro_arw_deg_per_sqrt_h,
            preset.map(|p| p.gyro_arw_rad_per_sqrt_s),
            DEG / 60.0,
        )?,
        gyro_scale_factor: pick(
            "gyro_scale_factor_ppm",
            r.gyro_scale_factor_ppm,
            preset.map(|p| p.gyro_scale_factor),
            1e-6,
        )?,
        gyro_nonorthogonality_rad: pick(
            "gyro_nonorthogonality_arcsec",
            r.gyro_nonorthogonality_arcsec,
            preset.map(|p| p.gyro_nonorthogonality_rad),
            ARCSEC,
        )?,
        accel_bias_m_per_s2: pick(
            "accel_bias_ug",
            r.accel_bias_ug,
            preset.map(|p| p.accel_bias_m_per_s2),
            UG,
        )?,
        accel_vrw_m_per_s_per_sqrt_s: pick(
            "accel_vrw_ug_per_sqrt_hz",
            r.accel_vrw_ug_per_sqrt_hz,
            preset.map(|p| p.accel_vrw_m_per_s_per_sqrt_s),
            UG,
        )?,
        accel_scale_factor: pick(
            "accel_scale_factor_ppm",
            r.accel_scale_factor_ppm,
            preset.map(|p| p.accel_scale_factor),
            1e-6,
        )?,
        accel_nonorthogonality_rad: pick(
            "accel_nonorthogonality_arcsec",
            r.accel_nonorthogonality_arcsec,
            preset.map(|p| p.accel_nonorthogonality_rad),
            ARCSEC,
        )?,
    })
}

fn convert_dropout(
    rate_key: &'static str,
    min_key: &'static str,
    max_key: &'static str,
    rate_per_min: f64,
    min_s: f64,
    max_s: f64,
) -> Result<Dropout, ScenarioError> {
    check_nonneg("ldv", rate_key, rate_per_min)?;
    if rate_per_min > 0.0 {
        check_pos("ldv", min_key, min_s)?;
        check_pos("ldv", max_key, max_s)?;
        if max_s < min_s {
            return Err(ScenarioError::Invalid {
                section: "ldv",
                key: max_key,
                reason: format!("{max_s} s is shorter than {min_key} = {min_s} s"),
            });
        }
    }
    Ok(Dropout {
        rate_per_s: rate_per_min / 60.0,
        min_s,
        max_s,
    })
}

fn convert_ldv(r: &RawLdv, imu_rate_hz: f64) -> Result<LdvSpec, ScenarioError> {
    check("ldv", "wavelength_nm", r.wavelength_nm, 100.0, 20_000.0)?;
    check("ldv", "inclination_deg", r.inclination_deg, 1.0, 89.0)?;
    let geometry =
        LdvGeometry::new(r.wavelength_nm * 1e-9, r.inclination_deg * DEG).map_err(|e| {
            ScenarioError::Invalid {
                section: "ldv",
                key: "inclination_deg",
                reason: e.to_string(),
            }
        })?;
    // A default clock needs the node grid (samples taken from the truth's nodes, as always);
    // any other clock evaluates the truth at each sample's own instant, so any rate goes.
    let clock = convert_ldv_clock(r)?;
    check("ldv", "rate_hz", r.rate_hz, 0.01, imu_rate_hz)?;
    check_nonneg("ldv", "fwd_noise_pct", r.fwd_noise_pct)?;
    check_nonneg("ldv", "bwd_noise_pct", r.bwd_noise_pct)?;
    check_nonneg(
        "ldv",
        "fwd_scale_error_sigma_pct",
        r.fwd_scale_error_sigma_pct,
    )?;
    check_nonneg(
        "ldv",
        "bwd_scale_error_sigma_pct",
        r.bwd_scale_error_sigma_pct,
    )?;
    check(
        "ldv",
        "mount_heading_sigma_deg",
        r.mount_heading_sigma_deg,
        0.0,
        10.0,
    )?;
    check(
        "ldv",
        "mount_pitch_sigma_deg",
        r.mount_pitch_sigma_deg,
        0.0,
        10.0,
    )?;
    check(
        "ldv",
        "mount_roll_sigma_deg",
        r.mount_roll_sigma_deg,
        0.0,
        10.0,
    )?;
    for v in r.lever_arm_m {
        check("ldv", "lever_arm_m", v, -10.0, 10.0)?;
    }
    check_nonneg("ldv", "min_speed_km_h", r.min_speed_km_h)?;
    check_pos("ldv", "max_speed_km_h", r.max_speed_km_h)?;
    if r.max_speed_km_h <= r.min_speed_km_h {
        return Err(ScenarioError::Invalid {
            section: "ldv",
            key: "max_speed_km_h",
            reason: "must exceed min_speed_km_h".into(),
        });
    }
    Ok(LdvSpec {
        geometry,
        rate_hz: r.rate_hz,
        noise_rel: [r.fwd_noise_pct / 100.0, r.bwd_noise_pct / 100.0],
        scale_error_sigma: [
            r.fwd_scale_error_sigma_pct / 100.0,
            r.bwd_scale_error_sigma_pct / 100.0,
        ],
        mount_sigma_rad: [
            r.mount_heading_sigma_deg * DEG,
            r.mount_pitch_sigma_deg * DEG,
            r.mount_roll_sigma_deg * DEG,
        ],
        lever_arm_b_m: Vector3::from(r.lever_arm_m),
        min_speed_m_per_s: r.min_speed_km_h / 3.6,
        max_speed_m_per_s: r.max_speed_km_h / 3.6,
        dropout: [
            convert_dropout(
                "fwd_dropout_rate_per_min",
                "fwd_dropout_duration_min_s",
                "fwd_dropout_duration_max_s",
                r.fwd_dropout_rate_per_min,
                r.fwd_dropout_duration_min_s,
                r.fwd_dropout_duration_max_s,
            )?,
            convert_dropout(
                "bwd_dropout_rate_per_min",
                "bwd_dropout_duration_min_s",
                "bwd_dropout_duration_max_s",
                r.bwd_dropout_rate_per_min,
                r.bwd_dropout_duration_min_s,
                r.bwd_dropout_duration_max_s,
            )?,
        ],
        clock,
    })
}

fn convert_ldv_clock(r: &RawLdv) -> Result<LdvClock, ScenarioError> {
    let period_s = 1.0 / r.rate_hz;
    check("ldv", "clock_offset_s", r.clock_offset_s, 0.0, 3600.0)?;
    check("ldv", "clock_drift_ppm", r.clock_drift_ppm, -1000.0, 1000.0)?;
    // Clipped at 3σ, two neighbours' jitter cannot swap their stamps while 6σ < one period.
    if !(r.clock_jitter_s.is_finite()
        && r.clock_jitter_s >= 0.0
        && 6.0 * r.clock_jitter_s < period_s)
    {
        return Err(ScenarioError::Invalid {
            section: "ldv",
            key: "clock_jitter_s",
            reason: format!(
                "{} s: must be ≥ 0 and under a sixth of the sample period ({period_s} s)",
                r.clock_jitter_s
            ),
        });
    }
    check("ldv", "latency_s", r.latency_s, 0.0, 1.0)?;
    Ok(LdvClock {
        offset_s: r.clock_offset_s,
        drift: r.clock_drift_ppm * 1e-6,
        jitter_s: r.clock_jitter_s,
        latency_s: r.latency_s,
    })
}

fn convert_route(r: &RawRoute) -> Result<GeneratedRoute, ScenarioError> {
    check("route", "warmup_s", r.warmup_s, 0.0, 3600.0)?;
    if !(1..=1000).contains(&r.blocks) {
        return Err(ScenarioError::Invalid {
            section: "route",
            key: "blocks",
            reason: format!("{}: must be 1 to 1000", r.blocks),
        });
    }
    check("route", "mean_block_m", r.mean_block_m, 50.0, 10_000.0)?;
    check("route", "stop_fraction", r.stop_fraction, 0.0, 1.0)?;
    check("route", "stop_min_s", r.stop_min_s, 0.0, 3600.0)?;
    check("route", "stop_max_s", r.stop_max_s, r.stop_min_s, 3600.0)?;
    check("route", "cruise_min_km_h", r.cruise_min_km_h, 1.0, 300.0)?;
    check(
        "route",
        "cruise_max_km_h",
        r.cruise_max_km_h,
        r.cruise_min_km_h,
        300.0,
    )?;
    check("route", "grade_fraction", r.grade_fraction, 0.0, 1.0)?;
    check("route", "max_grade_pct", r.max_grade_pct, 0.0, 20.0)?;
    check("route", "heading_bias", r.heading_bias, 0.01, 100.0)?;
    Ok(GeneratedRoute {
        seed: r.seed,
        params: crate::RouteParams {
            warmup_s: r.warmup_s,
            blocks: r.blocks,
            mean_block_m: r.mean_block_m,
            stop_fraction: r.stop_fraction,
            stop_range_s: (r.stop_min_s, r.stop_max_s),
            cruise_range_m_per_s: (r.cruise_min_km_h / 3.6, r.cruise_max_km_h / 3.6),
            grade_fraction: r.grade_fraction,
            max_grade: r.max_grade_pct / 100.0,
            heading_bias: r.heading_bias,
        },
    })
}

fn convert_gps(r: &RawGps, imu_rate_hz: f64) -> Result<GpsSpec, ScenarioError> {
    check_period("gps", r.rate_hz, imu_rate_hz)?;
    check_nonneg("gps", "horizontal_gm_sigma_m", r.horizontal_gm_sigma_m)?;
    check_pos("gps", "horizontal_gm_tau_s", r.horizontal_gm_tau_s)?;
    check_nonneg(
        "gps",
        "horizontal_white_sigma_m",
        r.horizontal_white_sigma_m,
    )?;
    check_nonneg("gps", "vertical_gm_sigma_m", r.vertical_gm_sigma_m)?;
    check_pos("gps", "vertical_gm_tau_s", r.vertical_gm_tau_s)?;
    check_nonneg("gps", "vertical_white_sigma_m", r.vertical_white_sigma_m)?;
    check_nonneg(
        "gps",
        "velocity_white_sigma_m_per_s",
        r.velocity_white_sigma_m_per_s,
    )?;
    check_nonneg("gps", "outage_period_s", r.outage_period_s)?;
    check_nonneg("gps", "outage_duration_s", r.outage_duration_s)?;
    check_nonneg("gps", "outage_offset_s", r.outage_offset_s)?;
    check_nonneg("gps", "long_outage_start_s", r.long_outage_start_s)?;
    check_nonneg("gps", "long_outage_duration_s", r.long_outage_duration_s)?;
    if r.outage_period_s > 0.0 && r.outage_duration_s >= r.outage_period_s {
        return Err(ScenarioError::Invalid {
            section: "gps",
            key: "outage_duration_s",
            reason: format!(
                "{} must be shorter than outage_period_s = {}",
                r.outage_duration_s, r.outage_period_s
            ),
        });
    }
    Ok(GpsSpec {
        rate_hz: r.rate_hz,
        horizontal_gm_sigma_m: r.horizontal_gm_sigma_m,
        horizontal_gm_tau_s: r.horizontal_gm_tau_s,
        horizontal_white_sigma_m: r.horizontal_white_sigma_m,
        vertical_gm_sigma_m: r.vertical_gm_sigma_m,
        vertical_gm_tau_s: r.vertical_gm_tau_s,
        vertical_white_sigma_m: r.vertical_white_sigma_m,
        velocity_white_sigma_m_per_s: r.velocity_white_sigma_m_per_s,
        reports_velocity: r.reports_velocity,
        outage_period_s: r.outage_period_s,
        outage_duration_s: r.outage_duration_s,
        outage_offset_s: r.outage_offset_s,
        long_outage_start_s: r.long_outage_start_s,
        long_outage_duration_s: r.long_outage_duration_s,
    })
}

fn convert_body(r: &RawBody) -> Result<BodySpec, ScenarioError> {
    check("body", "wheelbase_m", r.wheelbase_m, 0.5, 10.0)?;
    check("body", "heave_hz", r.heave_hz, 0.2, 10.0)?;
    check("body", "pitch_hz", r.pitch_hz, 0.2, 10.0)?;
    check("body", "damping_ratio", r.damping_ratio, 0.01, 2.0)?;
    check(
        "body",
        "pitch_deg_per_m_per_s2",
        r.pitch_deg_per_m_per_s2,
        0.0,
        5.0,
    )?;
    check(
        "body",
        "roll_deg_per_m_per_s2",
        r.roll_deg_per_m_per_s2,
        0.0,
        5.0,
    )?;
    check("body", "wheel_hop_hz", r.wheel_hop_hz, 2.0, 40.0)?;
    let tau = core::f64::consts::TAU;
    Ok(BodySpec {
        wheelbase_m: r.wheelbase_m,
        heave_rad_per_s: r.heave_hz * tau,
        pitch_rad_per_s: r.pitch_hz * tau,
        damping_ratio: r.damping_ratio,
        pitch_rad_per_m_per_s2: r.pitch_deg_per_m_per_s2 * DEG,
        roll_rad_per_m_per_s2: r.roll_deg_per_m_per_s2 * DEG,
        wheel_hop_rad_per_s: r.wheel_hop_hz * tau,
    })
}

fn convert_segment(index: usize, value: toml::Value) -> Result<Segment, ScenarioError> {
    let kind_hint = value
        .get("kind")
        .and_then(|k| k.as_str())
        .unwrap_or("?")
        .to_string();
    let err = |reason: String| ScenarioError::Segment {
        index,
        kind: kind_hint.clone(),
        reason,
    };
    let r: RawSegment = value
        .try_into()
        .map_err(|e: toml::de::Error| err(e.message().to_string()))?;

    // Which optional keys each kind accepts: anything else is an error, not silently ignored.
    let given: [(&str, bool); 8] = [
        ("duration_s", r.duration_s.is_some()),
        ("distance_m", r.distance_m.is_some()),
        ("to_speed_km_h", r.to_speed_km_h.is_some()),
        ("rate_m_per_s2", r.rate_m_per_s2.is_some()),
        ("angle_deg", r.angle_deg.is_some()),
        ("direction", r.direction.is_some()),
        ("radius_m", r.radius_m.is_some()),
        ("rate_deg_per_s", r.rate_deg_per_s.is_some()),
    ];
    let allowed: &[&str] = match r.kind.as_str() {
        "stationary" => &["duration_s"],
        "accelerate" | "brake" => &["to_speed_km_h", "rate_m_per_s2"],
        "cruise" => &["duration_s", "distance_m"],
        "turn" | "curve" => &["angle_deg", "direction", "radius_m", "rate_deg_per_s"],
        other => {
            return Err(err(format!(
                "unknown kind {other:?} (stationary, accelerate, brake, cruise, turn, curve)"
            )));
        }
    };
    for (key, present) in given {
        if present && !allowed.contains(&key) {
            return Err(err(format!("{key} is not a key of a {} segment", r.kind)));
        }
    }
    let need = |key: &str, v: Option<f64>| v.ok_or_else(|| err(format!("{key} missing")));
    let positive = |key: &str, v: f64| {
        let most = match key {
            "duration_s" => MAX_DURATION_S,
            "distance_m" => MAX_DISTANCE_M,
            _ => f64::INFINITY,
        };
        if v.is_finite() && v > 0.0 && v <= most {
            Ok(v)
        } else if v > most {
            Err(err(format!(
                "{key} = {v} is beyond the documented maximum {most} (a scenario lasts at most \
                 {MAX_DURATION_S} s)"
            )))
        } else {
            Err(err(format!("{key} = {v} must be > 0")))
        }
    };
    let kind = match r.kind.as_str() {
        "stationary" => SegmentKind::Stationary {
            duration_s: positive("duration_s", need("duration_s", r.duration_s)?)?,
        },
        "accelerate" | "brake" => {
            let to = need("to_speed_km_h", r.to_speed_km_h)?;
            if !(to.is_finite() && to >= 0.0) {
                return Err(err(format!("to_speed_km_h = {to} must be ≥ 0")));
            }
            let rate = positive("rate_m_per_s2", need("rate_m_per_s2", r.rate_m_per_s2)?)?;
            if r.kind == "accelerate" {
                SegmentKind::Accelerate {
                    to_speed_m_per_s: to / 3.6,
                    rate_m_per_s2: rate,
                }
            } else {
                SegmentKind::Brake {
                    to_speed_m_per_s: to / 3.6,
                    rate_m_per_s2: rate,
                }
            }
        }
        "cruise" => match (r.distance_m, r.duration_s) {
            (Some(d), None) => {
                SegmentKind::Cruise(CruiseLength::Distance(positive("distance_m", d)?))
            }
            (None, Some(t)) => {
                SegmentKind::Cruise(CruiseLength::Duration(positive("duration_s", t)?))
            }
            (None, None) => return Err(err("distance_m or duration_s missing".into())),
            (Some(_), Some(_)) => {
                return Err(err("give distance_m or duration_s, not both".into()));
            }
        },
        _ => {
            let angle = positive("angle_deg", need("angle_deg", r.angle_deg)?)?;
            if angle > 360.0 {
                return Err(err(format!("angle_deg = {angle} exceeds 360")));
            }
            let direction = match r.direction.as_deref() {
                Some("left") => Direction::Left,
                Some("right") => Direction::Right,
                Some(o) => {
                    return Err(err(format!(
                        "direction {o:?} must be \"left\" or \"right\""
                    )));
                }
                None => return Err(err("direction missing".into())),
            };
            let shape = match (r.radius_m, r.rate_deg_per_s) {
                (Some(rad), None) => TurnShape::Radius(positive("radius_m", rad)?),
                (None, Some(w)) => TurnShape::Rate(positive("rate_deg_per_s", w)? * DEG),
                (None, None) => return Err(err("radius_m or rate_deg_per_s missing".into())),
                (Some(_), Some(_)) => {
                    return Err(err("give radius_m or rate_deg_per_s, not both".into()));
                }
            };
            SegmentKind::Turn {
                angle_rad: angle * DEG,
                direction,
                shape,
                curve: r.kind == "curve",
            }
        }
    };
    let grade_rad = match r.grade_pct {
        None => None,
        Some(g) if g.is_finite() && g.abs() <= 30.0 => Some((g / 100.0).atan()),
        Some(g) => return Err(err(format!("grade_pct = {g} outside ±30"))),
    };
    let road_class = match r.road_class.as_deref() {
        None => None,
        Some(c) => Some(
            RoadClass::parse(c)
                .ok_or_else(|| err(format!("road_class {c:?} must be one of A–E")))?,
        ),
    };
    if index == 0 && road_class.is_none() {
        return Err(err(
            "road_class missing (required on the first segment; later segments inherit it)".into(),
        ));
    }
    Ok(Segment {
        kind,
        grade_rad,
        road_class,
        label: r.label,
    })
}
