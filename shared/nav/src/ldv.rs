//! Two-beam laser Doppler velocimeter: geometry, the paper's eq (1)–(7), the forward model the
//! simulator uses, mounting rotation and lever-arm compensation.
//!
//! Geometry. Both beams lie in the LDV frame's forward–vertical (y–z) plane, one pointing
//! forward-down and one backward-down, each at inclination α from the forward axis. With the
//! LDV frame right-forward-up and the signed convention "positive when driving forward", each
//! beam measures f = 2 (e · v) / λ along its *sensitivity vector*
//!
//!   e_fwd = [0, cos α, −sin α],  e_bwd = [0, cos α, +sin α].
//!
//! Writing v_d = −v_z (the paper's vertical velocity, positive downward) this is exactly
//! eq (2) f_D1 = 2(v_x cos α + v_d sin α)/λ and eq (3) f_D2 = 2(v_x cos α − v_d sin α)/λ.

use nalgebra::{Matrix3, Vector3};
use thiserror::Error;

use crate::attitude::{Euler, euler_to_dcm};

/// Errors of LDV processing.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum LdvError {
    /// A beam frequency was NaN or infinite.
    #[error("LDV {beam} beam Doppler frequency is not finite ({value_hz})")]
    NonFinite {
        /// "forward" or "backward".
        beam: &'static str,
        /// The offending value [Hz].
        value_hz: f64,
    },
    /// A beam frequency is outside what the sensor can report.
    #[error("LDV {beam} beam Doppler frequency {value_hz} Hz outside the valid range ±{max_hz} Hz")]
    OutOfRange {
        /// "forward" or "backward".
        beam: &'static str,
        /// The offending value [Hz].
        value_hz: f64,
        /// Largest magnitude the geometry allows at the maximum valid speed [Hz].
        max_hz: f64,
    },
    /// The geometry is degenerate (α must be in (0, 90°), λ > 0).
    #[error("invalid LDV geometry: {0}")]
    Geometry(String),
}

/// Which beam.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Beam {
    /// Forward-down beam (beam 1 of the paper).
    Forward,
    /// Backward-down beam (beam 2 of the paper).
    Backward,
}

impl Beam {
    /// Human-readable name used in errors.
    pub fn name(self) -> &'static str {
        match self {
            Beam::Forward => "forward",
            Beam::Backward => "backward",
        }
    }
}

/// The LDV's optical geometry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LdvGeometry {
    /// Laser wavelength λ [m].
    pub wavelength_m: f64,
    /// Beam inclination α from the forward axis [rad] (eq 1).
    pub inclination_rad: f64,
}

impl LdvGeometry {
    /// Validated geometry.
    pub fn new(wavelength_m: f64, inclination_rad: f64) -> Result<Self, LdvError> {
        if !(wavelength_m.is_finite() && wavelength_m > 0.0) {
            return Err(LdvError::Geometry(format!(
                "wavelength {wavelength_m} m must be > 0"
            )));
        }
        if !(inclination_rad > 0.0 && inclination_rad < core::f64::consts::FRAC_PI_2) {
            return Err(LdvError::Geometry(format!(
                "inclination {} deg must be in (0, 90)",
                inclination_rad.to_degrees()
            )));
        }
        Ok(Self {
            wavelength_m,
            inclination_rad,
        })
    }

    /// The paper's Table 1 device: 532 nm, α = 30° from the forward axis.
    pub fn paper() -> Self {
        Self {
            wavelength_m: 532e-9,
            inclination_rad: 30f64.to_radians(),
        }
    }

    /// Sensitivity vector of a beam in the LDV frame (see the module docs).
    pub fn sensitivity(&self, beam: Beam) -> Vector3<f64> {
        let (s, c) = self.inclination_rad.sin_cos();
        match beam {
            Beam::Forward => Vector3::new(0.0, c, -s),
            Beam::Backward => Vector3::new(0.0, c, s),
        }
    }

    /// Forward model, eq (2)–(3): Doppler frequency of one beam for the LDV-frame velocity `v_l`.
    pub fn doppler_hz(&self, beam: Beam, v_l: &Vector3<f64>) -> f64 {
        2.0 * self.sensitivity(beam).dot(v_l) / self.wavelength_m
    }

    /// Velocity along a beam's sensitivity vector from its frequency, f λ / 2 [m/s].
    pub fn beam_velocity(&self, f_hz: f64) -> f64 {
        f_hz * self.wavelength_m / 2.0
    }

    /// eq (4)–(5): forward and *upward* velocity in the LDV frame from both beams [m/s].
    /// (eq 5 gives the downward component; ENU/up is its negative.)
    pub fn solve_2d(&self, f_fwd_hz: f64, f_bwd_hz: f64) -> (f64, f64) {
        let (s, c) = self.inclination_rad.sin_cos();
        let v_fwd = self.wavelength_m * (f_fwd_hz + f_bwd_hz) / (4.0 * c);
        let v_down = self.wavelength_m * (f_fwd_hz - f_bwd_hz) / (4.0 * s);
        (v_fwd, -v_down)
    }

    /// eq (6): forward velocity from the forward beam alone, assuming no vertical motion [m/s].
    pub fn solve_1d(&self, f_fwd_hz: f64) -> f64 {
        self.wavelength_m * f_fwd_hz / (2.0 * self.inclination_rad.cos())
    }

    /// LDV-frame velocity vector from the 2-D solve: [0, v_forward, v_up].
    pub fn velocity_2d(&self, f_fwd_hz: f64, f_bwd_hz: f64) -> Vector3<f64> {
        let (f, u) = self.solve_2d(f_fwd_hz, f_bwd_hz);
        Vector3::new(0.0, f, u)
    }

    /// LDV-frame velocity vector of the 1-D mode: [0, v_forward, 0] (lateral and vertical
    /// velocity assumed zero, as the paper's 1-D row does).
    pub fn velocity_1d(&self, f_fwd_hz: f64) -> Vector3<f64> {
        Vector3::new(0.0, self.solve_1d(f_fwd_hz), 0.0)
    }

    /// Largest valid |f| for a maximum speed [Hz] (a beam sees at most the full speed).
    pub fn max_doppler_hz(&self, max_speed_m_per_s: f64) -> f64 {
        2.0 * max_speed_m_per_s / self.wavelength_m
    }

    /// Rejects NaN/Inf and physically impossible frequencies for one beam.
    pub fn check_frequency(
        &self,
        beam: Beam,
        f_hz: f64,
        max_speed_m_per_s: f64,
    ) -> Result<f64, LdvError> {
        if !f_hz.is_finite() {
            return Err(LdvError::NonFinite {
                beam: beam.name(),
                value_hz: f_hz,
            });
        }
        let max_hz = self.max_doppler_hz(max_speed_m_per_s);
        if f_hz.abs() > max_hz {
            return Err(LdvError::OutOfRange {
                beam: beam.name(),
                value_hz: f_hz,
                max_hz,
            });
        }
        Ok(f_hz)
    }
}

/// eq (7): relative error of the 1-D forward velocity caused by vertical velocity,
/// (v_x' − v_x)/v_x = v_d sin α / (v_x cos α), with v_d the downward velocity.
pub fn one_d_relative_error(
    v_forward_m_per_s: f64,
    v_down_m_per_s: f64,
    inclination_rad: f64,
) -> f64 {
    v_down_m_per_s * inclination_rad.tan() / v_forward_m_per_s
}

/// C_l^b: rotation from the LDV frame to the IMU body frame for the given mounting angles
/// (same Euler convention as the attitude: yaw about up, pitch about right, roll about forward).
pub fn mounting_dcm(mounting: &Euler) -> Matrix3<f64> {
    euler_to_dcm(mounting)
}

/// Lever-arm velocity: the LDV point moves at v_IMU + ω_nb^b × l^b relative to the ground,
/// expressed in the body frame (`lever_b` from the IMU to the beam crossing point) [m/s].
pub fn lever_arm_velocity(omega_nb_b: &Vector3<f64>, lever_b: &Vector3<f64>) -> Vector3<f64> {
    omega_nb_b.cross(lever_b)
}

/// LDV-frame axes the 2-D mode measures (forward and vertical; eq 4–5).
pub const MEASURED_AXES_2D: [bool; 3] = [false, true, true];
/// LDV-frame axes the 1-D mode measures (forward only; eq 6).
pub const MEASURED_AXES_1D: [bool; 3] = [false, true, false];

/// IMU ground velocity in the body frame from an LDV-frame velocity of which only the
/// `measured` axes (l frame) come from the beams [m/s].
///
/// The beams see the velocity of their crossing point, v_IMU + ω_nb × l, but only along the
/// measured axes; the other components of `v_l` (zero from [`LdvGeometry::velocity_2d`] /
/// [`LdvGeometry::velocity_1d`]) are the mode's assumption about the *vehicle*: no side slip
/// (and in 1-D no vertical motion) of the point the navigation describes, the IMU, which the
/// simulator models as moving along the vehicle's (= LDV's) forward axis. So the lever-arm term
/// is removed along the measured axes only. Subtracting all of ω_nb × l instead turns the
/// assumed zero lateral velocity into a false one of yaw rate × longitudinal lever arm
/// (0.42 m/s in a 12 m turn at 15 km/h with the replica's 1.2 m, 67 mm/s on a 250 m curve at
/// 50 km/h), and the in-motion alignment, which reads the velocity at two single epochs, turns
/// that into degrees of heading error.
///
/// `c_bl` is C_l^b ([`mounting_dcm`]); any scale factor is applied to `v_l` by the caller.
pub fn imu_body_velocity(
    v_l: &Vector3<f64>,
    c_bl: &Matrix3<f64>,
    omega_nb_b: &Vector3<f64>,
    lever_b: &Vector3<f64>,
    measured: [bool; 3],
) -> Vector3<f64> {
    let lever_l = c_bl.transpose() * lever_arm_velocity(omega_nb_b, lever_b);
    let mut v = *v_l;
    for (k, m) in measured.iter().enumerate() {
        if *m {
            v[k] -= lever_l[k];
        }
    }
    c_bl * v
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eq4_5_round_trip_through_forward_model() {
        let g = LdvGeometry::paper();
        for v in [
            Vector3::new(0.0, 10.0, 0.5),
            Vector3::new(0.0, 16.7, -0.31),
            Vector3::new(0.0, 0.2, 0.0),
        ] {
            let f1 = g.doppler_hz(Beam::Forward, &v);
            let f2 = g.doppler_hz(Beam::Backward, &v);
            let (vf, vu) = g.solve_2d(f1, f2);
            assert!((vf - v.y).abs() < 1e-12 * v.y.abs().max(1.0));
            assert!((vu - v.z).abs() < 1e-12);
        }
    }

    #[test]
    fn eq2_matches_paper_with_downward_vz() {
        // Paper eq (2): f_D1 = 2(v_x cos α + v_d sin α)/λ with v_d downward.
        let g = LdvGeometry::paper();
        let (vx, vd) = (10.0, 0.5);
        let a = g.inclination_rad;
        let f1 = g.doppler_hz(Beam::Forward, &Vector3::new(0.0, vx, -vd));
        assert!((f1 - 2.0 * (vx * a.cos() + vd * a.sin()) / g.wavelength_m).abs() < 1e-6);
        // 10 m/s at 532 nm, 30°: about 33.5 MHz.
        assert!((f1 / 1e6 - 33.49).abs() < 0.1, "{f1}");
    }

    #[test]
    fn eq7_worked_example_is_2_9_percent() {
        // The paper: v_x = 10 m/s, α = 30°, v_z = 0.5 m/s → 2.9 %.
        let e = one_d_relative_error(10.0, 0.5, 30f64.to_radians());
        assert!((e * 100.0 - 2.887).abs() < 0.001, "{e}");
        // And it is what eq (6) actually does to a forward-model frequency.
        let g = LdvGeometry::paper();
        let v = Vector3::new(0.0, 10.0, -0.5);
        let v1 = g.solve_1d(g.doppler_hz(Beam::Forward, &v));
        assert!(((v1 - 10.0) / 10.0 - e).abs() < 1e-12);
    }

    #[test]
    fn bad_frequencies_are_rejected() {
        let g = LdvGeometry::paper();
        let max = 120.0 / 3.6;
        assert!(matches!(
            g.check_frequency(Beam::Forward, f64::NAN, max),
            Err(LdvError::NonFinite { .. })
        ));
        assert!(matches!(
            g.check_frequency(Beam::Backward, f64::INFINITY, max),
            Err(LdvError::NonFinite { .. })
        ));
        assert!(matches!(
            g.check_frequency(Beam::Forward, 1e9, max),
            Err(LdvError::OutOfRange { .. })
        ));
        assert!(g.check_frequency(Beam::Forward, 3.0e7, max).is_ok());
        assert!(LdvGeometry::new(532e-9, 0.0).is_err());
        assert!(LdvGeometry::new(-1.0, 0.5).is_err());
    }

    #[test]
    fn imu_body_velocity_compensates_measured_axes_only() {
        // The IMU moves along the LDV's forward axis (no side slip) with some heave; the LDV is
        // turned by a small mounting and sits 1.2 m behind, so in a turn its point also slides
        // sideways, which the beams cannot see.
        let c_bl = mounting_dcm(&Euler {
            pitch_rad: 0.005,
            roll_rad: -0.003,
            yaw_rad: 0.009,
        });
        let lever = Vector3::new(0.1, -1.2, -0.4);
        let w = Vector3::new(0.05, -0.02, 0.3);
        let v_imu_l = Vector3::new(0.0, 10.0, 0.05);
        let v_point_l = v_imu_l + c_bl.transpose() * lever_arm_velocity(&w, &lever);
        assert!(
            v_point_l.x.abs() > 0.3,
            "the LDV point slides: {v_point_l:?}"
        );
        let g = LdvGeometry::paper();
        let f = |b| g.doppler_hz(b, &v_point_l);
        let v_l = g.velocity_2d(f(Beam::Forward), f(Beam::Backward));
        let v_b = imu_body_velocity(&v_l, &c_bl, &w, &lever, MEASURED_AXES_2D);
        assert!((v_b - c_bl * v_imu_l).norm() < 1e-9, "{v_b:?}");
        // Removing the whole lever-arm term invents the lateral slide for the IMU.
        let full = c_bl * v_l - lever_arm_velocity(&w, &lever);
        assert!(((c_bl.transpose() * full).x + v_point_l.x).abs() < 1e-9);
        // 1-D: only the forward component is corrected; the vertical stays the assumed zero.
        let v_1 = imu_body_velocity(
            &Vector3::new(0.0, v_point_l.y, 0.0),
            &c_bl,
            &w,
            &lever,
            MEASURED_AXES_1D,
        );
        assert!((v_1 - c_bl * Vector3::new(0.0, v_imu_l.y, 0.0)).norm() < 1e-9);
    }

    #[test]
    fn lever_arm_yaw_rate_gives_lateral_velocity() {
        // Turning left at 0.1 rad/s with the LDV 1.2 m behind the IMU: the LDV point slides to
        // the right (+x) at 0.12 m/s.
        let v = lever_arm_velocity(&Vector3::new(0.0, 0.0, 0.1), &Vector3::new(0.0, -1.2, -0.4));
        assert!((v - Vector3::new(0.12, 0.0, 0.0)).norm() < 1e-12);
    }
}
