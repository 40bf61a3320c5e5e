//! The command-line contract shared by every service.

use std::path::PathBuf;

use clap::{Args, ValueEnum};
use ldvnav_bus::{Bus, Delivery, Domain};
use ldvnav_fusion::config::{CalibrationFile, PAPER_2018_SENSORS, SensorFile};
use ldvnav_fusion::{FusionConfig, Mode};
use ldvnav_nav::earth::Geodetic;

use crate::Failure;

/// Bus arguments of every service.
#[derive(Args, Debug, Clone)]
pub struct BusArgs {
    /// Isolation domain: service sets in different domains never see each other.
    #[arg(long, default_value = "vehicle")]
    pub domain: String,
    /// Hand-over policy of the set: `live` never blocks a producer, `lossless` (replay as
    /// fast as possible) waits for the slowest consumer.
    #[arg(long, value_enum, default_value = "live")]
    pub delivery: DeliveryArg,
    /// Service id in heartbeats and status (default: the service's name).
    #[arg(long)]
    pub id: Option<String>,
}

/// `--delivery`.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum DeliveryArg {
    /// Real time.
    Live,
    /// Replay as fast as possible.
    Lossless,
}

impl BusArgs {
    /// Opens this process's node.
    pub fn open(&self, service: &str) -> Result<(Bus, String), Failure> {
        let id = self.id.clone().unwrap_or_else(|| service.to_string());
        let domain = Domain::new(&self.domain).map_err(Failure::config)?;
        let delivery = match self.delivery {
            DeliveryArg::Live => Delivery::Live,
            DeliveryArg::Lossless => Delivery::Lossless,
        };
        // Node names are for `iox2 node list`: the id, which is unique within a set.
        let bus = Bus::open(&id, &domain, delivery).map_err(Failure::bus)?;
        Ok((bus, id))
    }
}

/// `--speed`: a factor of real time, or `max` (as fast as possible).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum SpeedArg {
    /// × real time.
    Factor(f64),
    /// No pacing.
    Max,
}

impl std::str::FromStr for SpeedArg {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if s == "max" {
            return Ok(SpeedArg::Max);
        }
        match s.parse::<f64>() {
            Ok(f) if f.is_finite() && f > 0.0 => Ok(SpeedArg::Factor(f)),
            _ => Err(format!(
                "--speed {s:?}: a positive factor of real time, or `max`"
            )),
        }
    }
}

/// Navigation arguments of `align` and `navfilter`.
#[derive(Args, Debug, Clone)]
pub struct NavArgs {
    /// Sensor spec file (default: the embedded config/sensors/paper-2018.toml).
    #[arg(long)]
    pub sensors: Option<PathBuf>,
    /// Aiding mode.
    #[arg(long, default_value = "ldv2d", value_parser = parse_mode)]
    pub mode: Mode,
    /// Calibration file from `ldvnav calibrate`.
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// Scenario whose start position is the known start (simulated runs).
    #[arg(long, conflicts_with_all = ["start_lat_deg", "start_lon_deg", "start_height_m"])]
    pub scenario: Option<PathBuf>,
    /// Known start latitude [deg].
    #[arg(long, requires_all = ["start_lon_deg", "start_height_m"], allow_hyphen_values = true)]
    pub start_lat_deg: Option<f64>,
    /// Known start longitude [deg].
    #[arg(long, allow_hyphen_values = true)]
    pub start_lon_deg: Option<f64>,
    /// Known start height above the ellipsoid [m].
    #[arg(long, allow_hyphen_values = true)]
    pub start_height_m: Option<f64>,
}

fn parse_mode(s: &str) -> Result<Mode, String> {
    Mode::EVERY
        .into_iter()
        .find(|m| m.name() == s)
        .ok_or_else(|| {
            let names: Vec<&str> = Mode::EVERY.iter().map(|m| m.name()).collect();
            format!("unknown mode {s:?} ({})", names.join(", "))
        })
}

impl NavArgs {
    /// The pipeline configuration.
    pub fn config(&self) -> Result<FusionConfig, Failure> {
        let sheet = match &self.sensors {
            Some(p) => SensorFile::load(p),
            None => SensorFile::parse_str(
                "config/sensors/paper-2018.toml (embedded)",
                PAPER_2018_SENSORS,
            ),
        }
        .map_err(Failure::config)?;
        let cal = match &self.calibration {
            Some(p) => CalibrationFile::load(p).map_err(Failure::config)?,
            None => CalibrationFile::default(),
        };
        let start = match (&self.scenario, self.start_lat_deg) {
            (Some(p), _) => {
                ldvnav_sim::Scenario::load(p)
                    .map_err(Failure::config)?
                    .start
                    .pos
            }
            (None, Some(lat)) => Geodetic::from_deg(
                lat,
                self.start_lon_deg.unwrap_or_default(),
                self.start_height_m.unwrap_or_default(),
            ),
            (None, None) => {
                return Err(Failure::config(anyhow::anyhow!(
                    "the known start position is missing: give --scenario or \
                     --start-lat-deg/--start-lon-deg/--start-height-m"
                )));
            }
        };
        Ok(sheet.to_config(self.mode, start, &cal))
    }
}
