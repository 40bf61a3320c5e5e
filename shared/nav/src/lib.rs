//! ldvnav navigation mathematics.
//!
//! A plain library: no IPC, no files, no clocks. Every function takes its inputs as arguments
//! (sensor samples carry their own timestamps), so the offline runner, the services and the
//! tests drive exactly the same code.
//!
//! # Frames and units (documented once, here)
//! - **n**: local-level navigation frame, **ENU** (x east, y north, z up), as in the paper's
//!   eq (9) and (27).
//! - **b**: IMU body frame, **right-forward-up** (x right, y forward, z up), as PSINS uses and as
//!   the replica's lever arm [right, forward, up] is written.
//! - **l**: LDV frame, nominally the vehicle frame (right-forward-up), rotated from b by the
//!   mounting angles; its two beams lie in the l-frame's forward–vertical (y–z) plane.
//! - **e**: ECEF (WGS-84); **i**: ECI, coincident with e at t₀; **ib0**: the body frame frozen
//!   in inertial space at alignment start (eq 8).
//! - Attitude: C_b^n from yaw ψ (about z, counter-clockwise positive), pitch θ (about x), roll γ
//!   (about y): C_b^n = R_z(ψ) R_x(θ) R_y(γ). The *heading* every output reports is clockwise from
//!   north: heading = −ψ wrapped to [0, 2π).
//! - Position: geodetic latitude, longitude [rad] and ellipsoidal height [m] (WGS-84).
//! - SI units everywhere inside (rad, m, s, m/s, rad/s); configuration converts once at load.

pub mod align;
pub mod attitude;
pub mod calib;
pub mod dr;
pub mod earth;
pub mod kf;
pub mod kf_beam;
pub mod kf_gnss;
pub mod ldv;
pub mod mech;
pub mod smoother;
pub mod state;

pub use nalgebra::{Matrix3, UnitQuaternion, Vector3};
