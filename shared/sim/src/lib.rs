//! ldvnav scenario simulator.
//!
//! A scenario file ([`Scenario`]) describes the start, the sensors and a route as a list of
//! segments. [`Simulator`] turns it into a time-ordered stream of [`SimSample`]s: ground truth at
//! every IMU epoch, IMU increments, raw two-beam LDV Doppler frequencies and GPS fixes.
//!
//! Physics, in the order the data flows:
//! 1. [`profile`]: speed, yaw rate and grade as C² (jerk-limited) functions, distance and yaw
//!    in closed form.
//! 2. [`road`]: an ISO 8608 road profile per class along the route; [`body`]: a half-car
//!    heave/pitch model driven by the front and rear wheels (rear delayed by wheelbase/speed)
//!    plus quasi-static pitch under acceleration and roll in turns.
//! 3. `truth`: the vehicle (= LDV frame) moves along the road without side slip; the IMU's
//!    attitude is the vehicle's turned by the drawn mounting (C_b^n = C_v^n (C_l^b)ᵀ). The
//!    truth is the IMU's attitude, ENU velocity and WGS-84 geodetic position, with the sensed
//!    ω_ib^b and f^b derived from them through the strapdown equations and integrated into
//!    Δθ, Δv by Simpson quadrature, so a perfect mechanization reproduces the truth.
//! 4. [`sensors`]: per-vehicle errors ([`VehicleParams`]) and per-run noise for the IMU, the
//!    LDV (eq 2–3 forward model of `ldvnav_nav::ldv`) and GPS.
//!
//! Frames and units are those of `ldvnav_nav` (ENU navigation frame, right-forward-up body).

pub mod body;
pub mod faults;
pub mod geodesy;
pub mod profile;
pub mod road;
pub mod routegen;
pub mod scenario;
pub mod sensors;
mod sim;
mod truth;

pub use profile::{Route, RouteSummary, SegmentSpan};
pub use routegen::RouteParams;
pub use scenario::{Scenario, ScenarioError};
pub use sensors::VehicleParams;
pub use sim::{
    DEFAULT_PANELS, SimError, SimOptions, SimSample, Simulator, StreamCounts, TruthOptions,
};
pub use truth::TruthModel;
