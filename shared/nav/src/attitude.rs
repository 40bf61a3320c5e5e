//! Attitude conventions and small rotation utilities.
//!
//! C_b^n = R_z(ψ) R_x(θ) R_y(γ) with yaw ψ counter-clockwise about up, pitch θ about the body's
//! right axis, roll γ about the body's forward axis (lib.rs documents the frames). Heading as
//! reported is clockwise from north: heading = −ψ mod 2π.

use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};

/// Euler angles in the ldvnav convention [rad].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Euler {
    /// Pitch θ, rotation about body x (right), nose up positive.
    pub pitch_rad: f64,
    /// Roll γ, rotation about body y (forward), right wing down positive.
    pub roll_rad: f64,
    /// Yaw ψ, rotation about up, counter-clockwise positive (ψ = −heading).
    pub yaw_rad: f64,
}

impl Euler {
    /// Euler angles from pitch, roll and a clockwise-from-north heading [rad].
    pub fn from_heading(pitch_rad: f64, roll_rad: f64, heading_rad: f64) -> Self {
        Self {
            pitch_rad,
            roll_rad,
            yaw_rad: -heading_rad,
        }
    }

    /// Heading clockwise from north in [0, 2π).
    pub fn heading_rad(&self) -> f64 {
        wrap_2pi(-self.yaw_rad)
    }
}

/// Skew-symmetric (cross-product) matrix: `skew(a) * b == a × b`.
pub fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// C_b^n from Euler angles.
pub fn euler_to_dcm(e: &Euler) -> Matrix3<f64> {
    let (sp, cp) = e.pitch_rad.sin_cos();
    let (sr, cr) = e.roll_rad.sin_cos();
    let (sy, cy) = e.yaw_rad.sin_cos();
    Matrix3::new(
        cy * cr - sy * sp * sr,
        -sy * cp,
        cy * sr + sy * sp * cr,
        sy * cr + cy * sp * sr,
        cy * cp,
        sy * sr - cy * sp * cr,
        -cp * sr,
        sp,
        cp * cr,
    )
}

/// Euler angles from C_b^n (pitch in [−π/2, π/2]).
pub fn dcm_to_euler(c: &Matrix3<f64>) -> Euler {
    let pitch = c[(2, 1)].clamp(-1.0, 1.0).asin();
    if c[(2, 1)].abs() < 0.999_999_999 {
        Euler {
            pitch_rad: pitch,
            roll_rad: (-c[(2, 0)]).atan2(c[(2, 2)]),
            yaw_rad: (-c[(0, 1)]).atan2(c[(1, 1)]),
        }
    } else {
        // Gimbal lock: roll and yaw are not separable; put it all in yaw.
        Euler {
            pitch_rad: pitch,
            roll_rad: 0.0,
            yaw_rad: c[(1, 0)].atan2(c[(0, 0)]),
        }
    }
}

/// q_b^n from Euler angles.
pub fn euler_to_quat(e: &Euler) -> UnitQuaternion<f64> {
    UnitQuaternion::from_matrix(&euler_to_dcm(e))
}

/// Euler angles from q_b^n.
pub fn quat_to_euler(q: &UnitQuaternion<f64>) -> Euler {
    dcm_to_euler(&q.to_rotation_matrix().into_inner())
}

/// Quaternion of the rotation vector `phi` (exact, with a series for small angles so that
/// increments of 1e-9 rad stay accurate).
pub fn rotvec_to_quat(phi: &Vector3<f64>) -> UnitQuaternion<f64> {
    let a2 = phi.norm_squared();
    let a = a2.sqrt();
    let (c, s_over_a) = if a < 1e-4 {
        // cos(a/2), sin(a/2)/a by Taylor series to well below f64 epsilon for a < 1e-4.
        (
            1.0 - a2 / 8.0 + a2 * a2 / 384.0,
            0.5 - a2 / 48.0 + a2 * a2 / 3840.0,
        )
    } else {
        ((0.5 * a).cos(), (0.5 * a).sin() / a)
    };
    UnitQuaternion::new_unchecked(Quaternion::new(
        c,
        s_over_a * phi.x,
        s_over_a * phi.y,
        s_over_a * phi.z,
    ))
}

/// Rotation vector of a unit quaternion (inverse of [`rotvec_to_quat`]).
pub fn quat_to_rotvec(q: &UnitQuaternion<f64>) -> Vector3<f64> {
    q.scaled_axis()
}

/// Quaternion as [w, x, y, z] (the payload layout).
pub fn quat_to_array(q: &UnitQuaternion<f64>) -> [f64; 4] {
    [q.w, q.i, q.j, q.k]
}

/// Quaternion from [w, x, y, z], renormalised.
pub fn quat_from_array(a: &[f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(Quaternion::new(a[0], a[1], a[2], a[3]))
}

/// Wraps an angle to [0, 2π).
pub fn wrap_2pi(a: f64) -> f64 {
    let r = a.rem_euclid(core::f64::consts::TAU);
    if r >= core::f64::consts::TAU { 0.0 } else { r }
}

/// Wraps an angle to (−π, π].
pub fn wrap_pi(a: f64) -> f64 {
    let r = wrap_2pi(a);
    if r > core::f64::consts::PI {
        r - core::f64::consts::TAU
    } else {
        r
    }
}

/// Small-angle tilt φ between an estimated and a true C_b^n, defined by
/// C_est = (I − [φ×]) C_true (the psi-angle convention the filter uses), in the n frame [rad].
pub fn attitude_error(c_est: &Matrix3<f64>, c_true: &Matrix3<f64>) -> Vector3<f64> {
    let d = c_true * c_est.transpose(); // ≈ I + [φ×]
    let q = UnitQuaternion::from_matrix(&d);
    q.scaled_axis()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn euler_round_trip() {
        let e = Euler {
            pitch_rad: 0.1,
            roll_rad: -0.2,
            yaw_rad: 2.5,
        };
        let f = dcm_to_euler(&euler_to_dcm(&e));
        assert!((e.pitch_rad - f.pitch_rad).abs() < 1e-12);
        assert!((e.roll_rad - f.roll_rad).abs() < 1e-12);
        assert!((e.yaw_rad - f.yaw_rad).abs() < 1e-12);
        let q = euler_to_quat(&e);
        let g = quat_to_euler(&q);
        assert!((e.yaw_rad - g.yaw_rad).abs() < 1e-12);
    }

    #[test]
    fn heading_east_points_forward_axis_east() {
        // Heading 90° (east): the body's forward axis (y) must map to ENU east.
        let c = euler_to_dcm(&Euler::from_heading(0.0, 0.0, 90f64.to_radians()));
        let fwd = c * Vector3::new(0.0, 1.0, 0.0);
        assert!((fwd - Vector3::new(1.0, 0.0, 0.0)).norm() < 1e-12);
        // Positive pitch raises the nose.
        let c = euler_to_dcm(&Euler::from_heading(0.1, 0.0, 0.0));
        assert!((c * Vector3::new(0.0, 1.0, 0.0)).z > 0.0);
    }

    #[test]
    fn rotvec_quat_round_trip_small_and_large() {
        for phi in [
            Vector3::new(1e-9, -2e-9, 3e-9),
            Vector3::new(0.3, -0.2, 1.1),
        ] {
            let q = rotvec_to_quat(&phi);
            assert!((q.norm() - 1.0).abs() < 1e-15);
            assert!((quat_to_rotvec(&q) - phi).norm() < 1e-15 * phi.norm().max(1.0) * 10.0);
        }
    }

    #[test]
    fn attitude_error_sign() {
        let c_true = euler_to_dcm(&Euler {
            pitch_rad: 0.05,
            roll_rad: 0.02,
            yaw_rad: 1.0,
        });
        let phi = Vector3::new(1e-4, -2e-4, 3e-4);
        let c_est = (Matrix3::identity() - skew(&phi)) * c_true;
        assert!((attitude_error(&c_est, &c_true) - phi).norm() < 1e-8);
    }
}
