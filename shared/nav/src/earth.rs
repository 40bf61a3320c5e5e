//! WGS-84 Earth model: radii, normal gravity, Earth and transport rate, coordinate transforms.

use nalgebra::{Matrix3, Vector3};

/// WGS-84 semi-major axis [m].
pub const A_M: f64 = 6_378_137.0;
/// WGS-84 flattening.
pub const F: f64 = 1.0 / 298.257_223_563;
/// First eccentricity squared, e² = f(2 − f).
pub const E2: f64 = F * (2.0 - F);
/// Earth rotation rate [rad/s].
pub const OMEGA_IE_RAD_PER_S: f64 = 7.292_115_146_7e-5;
/// WGS-84 gravitational constant GM [m³/s²].
pub const GM_M3_PER_S2: f64 = 3.986_004_418e14;
/// Normal gravity at the equator [m/s²] (Somigliana).
const GAMMA_E: f64 = 9.780_325_335_9;
/// Somigliana constant k = (b γ_p − a γ_e) / (a γ_e).
const SOMIGLIANA_K: f64 = 0.001_931_852_652_41;
/// m = ω² a² b / GM.
const M_RATIO: f64 = 0.003_449_786_506_84;

/// Geodetic position: latitude, longitude [rad], ellipsoidal height [m].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Geodetic {
    /// Latitude [rad].
    pub lat_rad: f64,
    /// Longitude [rad].
    pub lon_rad: f64,
    /// Height above the ellipsoid [m].
    pub height_m: f64,
}

impl Geodetic {
    /// Position from degrees and metres.
    pub fn from_deg(lat_deg: f64, lon_deg: f64, height_m: f64) -> Self {
        Self {
            lat_rad: lat_deg.to_radians(),
            lon_rad: lon_deg.to_radians(),
            height_m,
        }
    }
}

/// Meridian radius of curvature R_M and prime-vertical radius R_N at latitude `lat` [m].
pub fn radii(lat_rad: f64) -> (f64, f64) {
    radii_of_sin(lat_rad.sin())
}

/// [`radii`] from sin L, for a caller that needs sin L for other quantities of the same
/// latitude too (the mechanization's step, the filter's F): one libm call instead of one per
/// quantity, the same numbers.
pub fn radii_of_sin(s: f64) -> (f64, f64) {
    let w2 = 1.0 - E2 * s * s;
    let w = w2.sqrt();
    let rn = A_M / w;
    let rm = rn * (1.0 - E2) / w2;
    (rm, rn)
}

/// sin L, cos L and the radii of curvature of one latitude: what the solution's σ, the gap
/// bookkeeping's turn rate and the next mechanization step each need at the state's
/// latitude, computed once per step ([`crate::mech::Mechanization::lat_trig_at`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LatTrig {
    /// The latitude these are of [rad].
    pub lat_rad: f64,
    /// sin L.
    pub sin: f64,
    /// cos L.
    pub cos: f64,
    /// Meridian radius of curvature R_M [m].
    pub rm: f64,
    /// Prime-vertical radius of curvature R_N [m].
    pub rn: f64,
}

impl LatTrig {
    /// The quantities at `lat_rad`: the same numbers as `lat_rad.sin()`, `.cos()` and
    /// [`radii`].
    pub fn at(lat_rad: f64) -> Self {
        let (sin, cos) = (lat_rad.sin(), lat_rad.cos());
        let (rm, rn) = radii_of_sin(sin);
        Self {
            lat_rad,
            sin,
            cos,
            rm,
            rn,
        }
    }

    /// Whether these are of exactly `lat_rad` (same bits).
    pub fn is_of(&self, lat_rad: f64) -> bool {
        self.lat_rad.to_bits() == lat_rad.to_bits()
    }
}

/// Normal gravity magnitude at latitude and height [m/s²]: Somigliana on the ellipsoid with
/// the second-order free-air height correction (WGS-84, NIMA TR8350.2 eq 4-1 and 4-3).
pub fn normal_gravity(lat_rad: f64, height_m: f64) -> f64 {
    normal_gravity_of_sin(lat_rad.sin(), height_m)
}

/// [`normal_gravity`] from sin L (see [`radii_of_sin`]).
pub fn normal_gravity_of_sin(sin_lat: f64, height_m: f64) -> f64 {
    let s2 = sin_lat.powi(2);
    let g0 = GAMMA_E * (1.0 + SOMIGLIANA_K * s2) / (1.0 - E2 * s2).sqrt();
    let h = height_m / A_M;
    g0 * (1.0 - 2.0 * h * (1.0 + F + M_RATIO - 2.0 * F * s2) + 3.0 * h * h)
}

/// Gravity vector in ENU: [0, 0, −g]. Normal gravity already contains the centrifugal term,
/// so the mechanization must not add it again.
pub fn gravity_enu(lat_rad: f64, height_m: f64) -> Vector3<f64> {
    Vector3::new(0.0, 0.0, -normal_gravity(lat_rad, height_m))
}

/// Earth rate in ENU, ω_ie^n = [0, ω cos L, ω sin L] (paper eq 14).
pub fn omega_ie_enu(lat_rad: f64) -> Vector3<f64> {
    omega_ie_of(lat_rad.sin(), lat_rad.cos())
}

/// [`omega_ie_enu`] from sin L and cos L (see [`radii_of_sin`]).
pub fn omega_ie_of(sin_lat: f64, cos_lat: f64) -> Vector3<f64> {
    Vector3::new(
        0.0,
        OMEGA_IE_RAD_PER_S * cos_lat,
        OMEGA_IE_RAD_PER_S * sin_lat,
    )
}

/// Transport rate in ENU, ω_en^n = [−v_N/(R_M+h), v_E/(R_N+h), v_E tan L/(R_N+h)] (paper eq 15,
/// written for ENU).
pub fn omega_en_enu(pos: &Geodetic, vel_enu: &Vector3<f64>) -> Vector3<f64> {
    omega_en_of(radii(pos.lat_rad), pos.lat_rad.tan(), pos.height_m, vel_enu)
}

/// [`omega_en_enu`] from the radii and tan L of the position (see [`radii_of_sin`]).
pub fn omega_en_of(
    (rm, rn): (f64, f64),
    tan_lat: f64,
    height_m: f64,
    vel_enu: &Vector3<f64>,
) -> Vector3<f64> {
    let rmh = rm + height_m;
    let rnh = rn + height_m;
    Vector3::new(-vel_enu.y / rmh, vel_enu.x / rnh, vel_enu.x * tan_lat / rnh)
}

/// Rate of change of geodetic position from ENU velocity: (L̇, λ̇, ḣ).
pub fn geodetic_rate(pos: &Geodetic, vel_enu: &Vector3<f64>) -> Vector3<f64> {
    let (rm, rn) = radii(pos.lat_rad);
    Vector3::new(
        vel_enu.y / (rm + pos.height_m),
        vel_enu.x / ((rn + pos.height_m) * pos.lat_rad.cos()),
        vel_enu.z,
    )
}

/// Geodetic → ECEF [m].
pub fn geodetic_to_ecef(p: &Geodetic) -> Vector3<f64> {
    let (_, rn) = radii(p.lat_rad);
    let (sl, cl) = p.lat_rad.sin_cos();
    let (so, co) = p.lon_rad.sin_cos();
    Vector3::new(
        (rn + p.height_m) * cl * co,
        (rn + p.height_m) * cl * so,
        (rn * (1.0 - E2) + p.height_m) * sl,
    )
}

/// ECEF → geodetic. Iterates the latitude to full double precision (converges in a few steps
/// for any terrestrial point).
pub fn ecef_to_geodetic(r: &Vector3<f64>) -> Geodetic {
    let p = (r.x * r.x + r.y * r.y).sqrt();
    let lon = r.y.atan2(r.x);
    let mut lat = r.z.atan2(p * (1.0 - E2));
    let mut h = 0.0;
    for _ in 0..10 {
        let (_, rn) = radii(lat);
        h = if lat.cos().abs() > 1e-9 {
            p / lat.cos() - rn
        } else {
            r.z.abs() - rn * (1.0 - E2)
        };
        let next = r.z.atan2(p * (1.0 - E2 * rn / (rn + h)));
        let done = (next - lat).abs() < 1e-15;
        lat = next;
        if done {
            break;
        }
    }
    Geodetic {
        lat_rad: lat,
        lon_rad: lon,
        height_m: h,
    }
}

/// C_e^n: rotation from ECEF to the ENU frame at `p` (paper eq 9 with Δλ measured from the
/// Greenwich meridian).
pub fn c_en(p: &Geodetic) -> Matrix3<f64> {
    let (sl, cl) = p.lat_rad.sin_cos();
    let (so, co) = p.lon_rad.sin_cos();
    Matrix3::new(-so, co, 0.0, -sl * co, -sl * so, cl, cl * co, cl * so, sl)
}

/// ENU coordinates [m] of `p` relative to the reference `origin`.
pub fn geodetic_to_enu(p: &Geodetic, origin: &Geodetic) -> Vector3<f64> {
    c_en(origin) * (geodetic_to_ecef(p) - geodetic_to_ecef(origin))
}

/// Geodetic position of the ENU point `enu` [m] relative to `origin`.
pub fn enu_to_geodetic(enu: &Vector3<f64>, origin: &Geodetic) -> Geodetic {
    ecef_to_geodetic(&(geodetic_to_ecef(origin) + c_en(origin).transpose() * enu))
}

/// Horizontal distance [m] between two nearby geodetic points, measured in the local level
/// frame of `a` (exact enough for the ≤ 100 km spans of a drive).
pub fn horizontal_distance_m(a: &Geodetic, b: &Geodetic) -> f64 {
    let d = geodetic_to_enu(b, a);
    d.x.hypot(d.y)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gravity_matches_wgs84_reference_values() {
        // WGS-84 normal gravity: 9.7803253359 at the equator, 9.8321849378 at the poles.
        assert!((normal_gravity(0.0, 0.0) - 9.780_325_335_9).abs() < 1e-9);
        assert!((normal_gravity(core::f64::consts::FRAC_PI_2, 0.0) - 9.832_184_937_8).abs() < 1e-8);
        // Free-air gradient ≈ −3.086e-6 s⁻² at low height.
        let grad = (normal_gravity(0.5, 100.0) - normal_gravity(0.5, 0.0)) / 100.0;
        assert!((grad + 3.086e-6).abs() < 0.01e-6, "{grad}");
    }

    #[test]
    fn ecef_round_trip_is_sub_millimetre() {
        for &(lat, lon, h) in &[
            (28.2, 112.9, 50.0),
            (-45.0, -70.0, 3000.0),
            (89.9, 10.0, -20.0),
        ] {
            let p = Geodetic::from_deg(lat, lon, h);
            let q = ecef_to_geodetic(&geodetic_to_ecef(&p));
            assert!((q.lat_rad - p.lat_rad).abs() * A_M < 1e-4);
            assert!((q.lon_rad - p.lon_rad).abs() * A_M < 1e-4);
            assert!((q.height_m - p.height_m).abs() < 1e-4);
        }
    }

    #[test]
    fn enu_round_trip_and_axes() {
        let o = Geodetic::from_deg(28.2, 112.9, 50.0);
        let enu = Vector3::new(1234.5, -678.9, 12.0);
        let p = enu_to_geodetic(&enu, &o);
        assert!((geodetic_to_enu(&p, &o) - enu).norm() < 1e-6);
        // Moving north raises the latitude by dN / (R_M + h).
        let (rm, _) = radii(o.lat_rad);
        let n = enu_to_geodetic(&Vector3::new(0.0, 100.0, 0.0), &o);
        assert!(((n.lat_rad - o.lat_rad) * (rm + o.height_m) - 100.0).abs() < 1e-3);
    }
}
