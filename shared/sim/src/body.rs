//! Half-car body motion: heave of the body (at the IMU, the pitch centre midway between the
//! axles) and pitch relative to the road, driven by the front and rear wheel inputs.
//!
//! With the axles symmetric about the pitch centre, heave and pitch decouple into two damped
//! oscillators with the given natural frequencies and damping ratio:
//!   z̈ = ω_h²(z_in − z) + 2ζω_h(ż_in − ż),            z_in = (z_f + z_r)/2
//!   θ̈ = ω_p²(θ_in + k_p a − θ) + 2ζω_p(θ̇_in − θ̇),    θ_in = (z_f − z_r)/wheelbase
//! The longitudinal acceleration a shifts the pitch equilibrium by k_p a (squat when
//! accelerating, nose down when braking): the inertial moment acts like a spring preload, not
//! through the damper. Each wheel input is the road height low-passed by a second-order filter
//! at the wheel-hop frequency, standing in for tyre compliance and the unsprung mass, so the
//! body sees a smooth input.

use crate::scenario::BodySpec;

/// Damping ratio of the wheel (tyre + unsprung mass) low-pass.
const WHEEL_DAMPING: f64 = 0.7;

/// [z, ż, θ, θ̇, z_f, ż_f, z_r, ż_r]: body heave [m] and pitch [rad] relative to the road, and
/// the filtered front and rear wheel heights [m].
pub(crate) type BodyState = [f64; 8];

/// Time derivative of the body state for road heights under the wheels and a longitudinal
/// acceleration.
#[inline]
pub(crate) fn body_rhs(
    b: &BodySpec,
    x: &BodyState,
    road_front_m: f64,
    road_rear_m: f64,
    accel_m_per_s2: f64,
) -> BodyState {
    let (wh, wp, ww) = (b.heave_rad_per_s, b.pitch_rad_per_s, b.wheel_hop_rad_per_s);
    let zeta = b.damping_ratio;
    let zf_dd = ww * ww * (road_front_m - x[4]) - 2.0 * WHEEL_DAMPING * ww * x[5];
    let zr_dd = ww * ww * (road_rear_m - x[6]) - 2.0 * WHEEL_DAMPING * ww * x[7];
    let z_in = 0.5 * (x[4] + x[6]);
    let z_in_d = 0.5 * (x[5] + x[7]);
    let th_in = (x[4] - x[6]) / b.wheelbase_m;
    let th_in_d = (x[5] - x[7]) / b.wheelbase_m;
    let z_dd = wh * wh * (z_in - x[0]) + 2.0 * zeta * wh * (z_in_d - x[1]);
    let th_dd = wp * wp * (th_in + b.pitch_rad_per_m_per_s2 * accel_m_per_s2 - x[2])
        + 2.0 * zeta * wp * (th_in_d - x[3]);
    [x[1], z_dd, x[3], th_dd, x[5], zf_dd, x[7], zr_dd]
}

/// Body at rest on the road with the given wheel heights and acceleration.
pub(crate) fn body_at_rest(b: &BodySpec, zf: f64, zr: f64, accel_m_per_s2: f64) -> BodyState {
    [
        0.5 * (zf + zr),
        0.0,
        (zf - zr) / b.wheelbase_m + b.pitch_rad_per_m_per_s2 * accel_m_per_s2,
        0.0,
        zf,
        0.0,
        zr,
        0.0,
    ]
}

#[inline]
pub(crate) fn axpy(x: &BodyState, a: f64, k: &BodyState) -> BodyState {
    let mut o = *x;
    for i in 0..8 {
        o[i] += a * k[i];
    }
    o
}
