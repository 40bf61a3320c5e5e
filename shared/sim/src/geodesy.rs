//! The simulator's own WGS-84 geodesy and gravity, for the independent truth model
//! ([`crate::TruthModel::Independent`]).
//!
//! Nothing here calls `ldvnav_nav::earth`: the navigation filter uses that module, and a truth
//! built on it would hide any error it has (a wrong constant or sign cancels between the truth
//! and the filter). The constants are typed again from WGS-84's published values (NIMA TR8350.2,
//! the 1997 defining Ω); the conversions use other methods than the nav crate's: Heikkinen's
//! closed form for ECEF → geodetic, and the exact normal gravity field of the level ellipsoid
//! (ellipsoidal harmonics) instead of Somigliana with a height series.

use nalgebra::{Matrix3, Vector3};

/// Semi-major axis a [m].
pub const SEMI_MAJOR_M: f64 = 6_378_137.0;
/// Inverse flattening 1/f.
pub const INVERSE_FLATTENING: f64 = 298.257_223_563;
/// GM including the atmosphere [m³/s²].
pub const GM_M3_PER_S2: f64 = 3.986_004_418e14;
/// Earth rotation rate, the defining value [rad/s].
pub const OMEGA_RAD_PER_S: f64 = 7.292_115e-5;

fn b_m() -> f64 {
    SEMI_MAJOR_M * (1.0 - 1.0 / INVERSE_FLATTENING)
}

fn e2() -> f64 {
    let b = b_m();
    1.0 - b * b / (SEMI_MAJOR_M * SEMI_MAJOR_M)
}

/// Geodetic (latitude, longitude [rad], ellipsoidal height [m]) → ECEF [m].
pub fn ecef(lat_rad: f64, lon_rad: f64, height_m: f64) -> Vector3<f64> {
    let e2 = e2();
    let (sl, cl) = lat_rad.sin_cos();
    let n = SEMI_MAJOR_M / (1.0 - e2 * sl * sl).sqrt();
    Vector3::new(
        (n + height_m) * cl * lon_rad.cos(),
        (n + height_m) * cl * lon_rad.sin(),
        (n * (1.0 - e2) + height_m) * sl,
    )
}

/// ECEF [m] → (latitude, longitude [rad], height [m]): Heikkinen's closed form, then two
/// fixed-point steps on the latitude.
pub fn geodetic(r: &Vector3<f64>) -> (f64, f64, f64) {
    let a = SEMI_MAJOR_M;
    let b = b_m();
    let e2 = e2();
    let ep2 = (a * a - b * b) / (b * b);
    let (x, y, z) = (r.x, r.y, r.z);
    let p = x.hypot(y);
    let f = 54.0 * b * b * z * z;
    let g = p * p + (1.0 - e2) * z * z - e2 * (a * a - b * b);
    let c = e2 * e2 * f * p * p / (g * g * g);
    let s = (1.0 + c + (c * c + 2.0 * c).sqrt()).cbrt();
    let k = s + 1.0 + 1.0 / s;
    let pp = f / (3.0 * k * k * g * g);
    let q = (1.0 + 2.0 * e2 * e2 * pp).sqrt();
    let r0 = -pp * e2 * p / (1.0 + q)
        + (0.5 * a * a * (1.0 + 1.0 / q)
            - pp * (1.0 - e2) * z * z / (q * (1.0 + q))
            - 0.5 * pp * p * p)
            .max(0.0)
            .sqrt();
    let v = ((p - e2 * r0).powi(2) + (1.0 - e2) * z * z).sqrt();
    let z0 = b * b * z / (a * v);
    let mut lat = ((z + ep2 * z0) / p).atan();
    // Polish with the fixed point tan L = (z + e² N(L) sin L) / p (contraction ≈ e²), and take
    // h from the projection onto the normal, p cos L + z sin L = h + a²/N (no 1/cos L).
    for _ in 0..2 {
        let sl = lat.sin();
        let n = a / (1.0 - e2 * sl * sl).sqrt();
        lat = (z + e2 * n * sl).atan2(p);
    }
    let (sl, cl) = lat.sin_cos();
    let n = a / (1.0 - e2 * sl * sl).sqrt();
    let h = p * cl + z * sl - a * a / n;
    (lat, y.atan2(x), h)
}

/// C_e^n: ECEF → ENU at (lat, lon); rows are the east, north and up unit vectors.
pub fn ecef_to_enu(lat_rad: f64, lon_rad: f64) -> Matrix3<f64> {
    let (sl, cl) = lat_rad.sin_cos();
    let (so, co) = lon_rad.sin_cos();
    let east = Vector3::new(-so, co, 0.0);
    let up = Vector3::new(cl * co, cl * so, sl);
    let north = up.cross(&east);
    Matrix3::from_rows(&[east.transpose(), north.transpose(), up.transpose()])
}

/// Normal gravity (gravitation + centrifugal) in ECEF [m/s²] at any point outside the
/// ellipsoid's focal disc: the gradient of the level ellipsoid's normal potential
/// U = GM/E · atan(E/u) + ½ω²a² q(u)/q(b) (sin²β − ⅓) + ½ω² (u² + E²) cos²β
/// in ellipsoidal-harmonic coordinates (u, β), E the linear eccentricity (Heiskanen & Moritz
/// §2-7). Unlike the navigation's normal gravity it is exact at any height and leans north of
/// the ellipsoid normal above and below the ellipsoid (−8e-9 s⁻² · h · sin 2L).
pub fn normal_gravity(r: &Vector3<f64>) -> Vector3<f64> {
    let a = SEMI_MAJOR_M;
    let b = b_m();
    let w2 = OMEGA_RAD_PER_S * OMEGA_RAD_PER_S;
    let le2 = a * a - b * b;
    let le = le2.sqrt();
    let q = |u: f64| 0.5 * ((1.0 + 3.0 * u * u / le2) * (le / u).atan() - 3.0 * u / le);
    let dq = |u: f64| {
        0.5 * (6.0 * u / le2 * (le / u).atan()
            - (1.0 + 3.0 * u * u / le2) * le / (u * u + le2)
            - 3.0 / le)
    };
    let q0 = q(b);
    let r2 = r.norm_squared();
    let p = r.x.hypot(r.y);
    let d = r2 - le2;
    let u = (0.5 * d * (1.0 + (1.0 + 4.0 * le2 * r.z * r.z / (d * d)).sqrt())).sqrt();
    let s = (u * u + le2).sqrt();
    let beta = (r.z * s).atan2(u * p);
    let lon = r.y.atan2(r.x);
    let (sb, cb) = beta.sin_cos();
    let (so, co) = lon.sin_cos();
    let du = -GM_M3_PER_S2 / (u * u + le2)
        + 0.5 * w2 * a * a * dq(u) / q0 * (sb * sb - 1.0 / 3.0)
        + w2 * u * cb * cb;
    let db = w2 * sb * cb * (a * a * q(u) / q0 - (u * u + le2));
    let h2 = u * u + le2 * sb * sb;
    // ∇U = Σ (1/h_i²) ∂U/∂q_i ∂r/∂q_i with h_u² = h2/s², h_β² = h2.
    let dr_du = Vector3::new(u / s * cb * co, u / s * cb * so, sb);
    let dr_db = Vector3::new(-s * sb * co, -s * sb * so, u * cb);
    dr_du * (du * s * s / h2) + dr_db * (db / h2)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_published_surface_gravity() {
        for &(lat, lon, h) in &[
            (0.0, 0.0, 0.0),
            (28.2, 112.9, 50.0),
            (-45.0, -70.0, 3000.0),
            (80.0, 10.0, -100.0),
            (89.99, 10.0, 10_000.0),
        ] {
            let (la, lo) = (f64::to_radians(lat), f64::to_radians(lon));
            let (l2, o2, h2) = geodetic(&ecef(la, lo, h));
            assert!((l2 - la).abs() * SEMI_MAJOR_M < 1e-7, "{lat}: {}", l2 - la);
            assert!((o2 - lo).abs() * SEMI_MAJOR_M < 1e-7);
            assert!((h2 - h).abs() < 1e-7, "{lat}: h {h2} vs {h}");
        }
        // WGS-84's published normal gravity on the ellipsoid: 9.7803253359 (equator),
        // 9.8321849378 (pole) m/s², normal to it.
        for (lat, want) in [(0.0f64, 9.780_325_335_9), (90.0, 9.832_184_937_8)] {
            let la = lat.to_radians();
            let g = ecef_to_enu(la, 0.3) * normal_gravity(&ecef(la, 0.3, 0.0));
            assert!((g.z + want).abs() < 2e-9, "{lat}: {}", g.z);
            assert!(g.x.abs() < 1e-12 && g.y.abs() < 1e-9, "{lat}: {g:?}");
        }
    }
}
