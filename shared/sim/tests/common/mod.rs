//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;

use ldvnav_nav::attitude::quat_from_array;
use ldvnav_nav::earth::Geodetic;
use ldvnav_nav::state::{Increment, NavState};
use ldvnav_samples::{ImuIncrement, TruthState};
use ldvnav_sim::Scenario;

pub fn scenario_path(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../config/scenarios")
        .join(name)
}

pub fn load(name: &str) -> Scenario {
    Scenario::load(scenario_path(name)).expect("scenario loads")
}

pub fn scenario_text(name: &str) -> String {
    std::fs::read_to_string(scenario_path(name)).expect("scenario readable")
}

/// The smoke scenario's sections with the segment list replaced.
pub fn with_segments(segments: &str) -> String {
    let text = scenario_text("smoke.toml");
    let head = text.split("[[segment]]").next().expect("has sections");
    format!("{head}{segments}")
}

pub fn truth_geodetic(t: &TruthState) -> Geodetic {
    Geodetic {
        lat_rad: t.lat_rad,
        lon_rad: t.lon_rad,
        height_m: t.height_m,
    }
}

pub fn nav_state(t: &TruthState) -> NavState {
    NavState {
        t_ns: t.t_ns,
        pos: truth_geodetic(t),
        vel_enu: t.vel_enu_m_per_s.into(),
        q_nb: quat_from_array(&t.q_nb),
    }
}

pub fn increment(i: &ImuIncrement) -> Increment {
    Increment {
        t_ns: i.t_ns,
        dt_s: i.interval_ns as f64 * 1e-9,
        dtheta: i.dtheta_rad.into(),
        dv: i.dv_m_per_s.into(),
    }
}
