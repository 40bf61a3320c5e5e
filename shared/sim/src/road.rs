//! Road surface per ISO 8608: a displacement profile with one-sided PSD
//! G_d(n) = G_d(n₀)(n/n₀)⁻², n₀ = 0.1 cycles/m, generated along the route in distance.
//!
//! A profile with an n⁻² spectrum is integrated white noise: dz/ds = w with w white of one-sided
//! PSD G_w gives G_z(n) = G_w/(2πn)², so G_w = (2π n₀)² G_d(n₀). A slow first-order high-pass
//! (dz/ds = −a z + w, a = 2π·0.01 m⁻¹, the lower end of the ISO 8608 band) keeps the height
//! bounded over long drives without changing the spectrum above 0.01 cycles/m. The recursion
//! is the exact discretisation of that process on a fixed distance grid, so the class can change
//! from one grid point to the next without a discontinuity in the profile.

use rand::RngExt;
use rand_distr::StandardNormal;

use crate::scenario::RoadClass;

/// Grid spacing of the profile [m] (Nyquist 5 cycles/m, beyond the tyre's enveloping).
pub const ROAD_GRID_M: f64 = 0.1;
/// ISO 8608 reference spatial frequency n₀ [cycles/m].
pub const ISO8608_N0: f64 = 0.1;
/// High-pass corner of the generated profile [cycles/m].
const HIGH_PASS_N: f64 = 0.01;

/// A sampled road profile z(s) [m] with C¹ (Catmull–Rom) interpolation.
#[derive(Debug, Clone)]
pub(crate) struct RoadProfile {
    s0_m: f64,
    z_m: Vec<f64>,
}

impl RoadProfile {
    /// Generates the profile on [s0, s1]; `class_at(s)` gives the roughness class.
    pub(crate) fn generate<R: rand::Rng + ?Sized>(
        s0_m: f64,
        s1_m: f64,
        class_at: impl Fn(f64) -> RoadClass,
        rng: &mut R,
    ) -> Self {
        let n = ((s1_m - s0_m) / ROAD_GRID_M).ceil() as usize + 4;
        let a = core::f64::consts::TAU * HIGH_PASS_N;
        let phi = (-a * ROAD_GRID_M).exp();
        // Two-sided white intensity q = G_w/2; the exact step variance is q(1 − φ²)/(2a).
        let gain = |c: RoadClass| {
            let gw = (core::f64::consts::TAU * ISO8608_N0).powi(2) * c.gd_n0_m3();
            (0.5 * gw * (1.0 - phi * phi) / (2.0 * a)).sqrt()
        };
        let mut z_m = Vec::with_capacity(n);
        let mut z = 0.0_f64;
        let mut class = class_at(s0_m);
        let mut sigma = gain(class);
        for i in 0..n {
            z_m.push(z);
            let s = s0_m + (i as f64 + 1.0) * ROAD_GRID_M;
            let c = class_at(s);
            if c != class {
                class = c;
                sigma = gain(c);
            }
            let w: f64 = rng.sample(StandardNormal);
            z = phi * z + sigma * w;
        }
        Self { s0_m, z_m }
    }

    /// The samples from `back_m` before `s_m` on, shifted by −`s_m`: the head of the next
    /// leg's road when a leg ends at distance `s_m` (`back_m` covers the rear wheel and the
    /// interpolation's neighbours), on the same grid points, so the heights under the car are
    /// the same numbers, not an interpolation.
    pub(crate) fn tail_from(&self, s_m: f64, back_m: f64) -> RoadHead {
        let i0 = ((((s_m - back_m) - self.s0_m) / ROAD_GRID_M)
            .floor()
            .max(0.0) as usize)
            .min(self.z_m.len().saturating_sub(4));
        RoadHead {
            s0_m: self.s0_m + i0 as f64 * ROAD_GRID_M - s_m,
            z_m: self.z_m[i0..].to_vec(),
        }
    }

    /// A profile continuing `head` (its grid and samples) to `s1_m`, as [`Self::generate`]
    /// does from zero.
    pub(crate) fn generate_after<R: rand::Rng + ?Sized>(
        head: RoadHead,
        s1_m: f64,
        class_at: impl Fn(f64) -> RoadClass,
        rng: &mut R,
    ) -> Self {
        let RoadHead { s0_m, mut z_m } = head;
        let n = (((s1_m - s0_m) / ROAD_GRID_M).ceil() as usize + 4).max(z_m.len());
        let a = core::f64::consts::TAU * HIGH_PASS_N;
        let phi = (-a * ROAD_GRID_M).exp();
        let mut z = *z_m.last().unwrap_or(&0.0);
        for i in z_m.len()..n {
            let s = s0_m + i as f64 * ROAD_GRID_M;
            let gw = (core::f64::consts::TAU * ISO8608_N0).powi(2) * class_at(s).gd_n0_m3();
            let sigma = (0.5 * gw * (1.0 - phi * phi) / (2.0 * a)).sqrt();
            let w: f64 = rng.sample(StandardNormal);
            z = phi * z + sigma * w;
            z_m.push(z);
        }
        Self { s0_m, z_m }
    }

    /// Height at distance `s` [m] (held at the ends outside the generated span).
    #[inline]
    pub(crate) fn height(&self, s: f64) -> f64 {
        let x = (s - self.s0_m) / ROAD_GRID_M;
        let last = self.z_m.len() - 3;
        // Truncation instead of `floor().max(1.0)`: the same index for every x (below 1 and
        // NaN both give 1), without the libm call (1.7 % of `ldvnav sim`, BENCHMARKS.md).
        let i = (x as usize).max(1).min(last);
        let tau = (x - i as f64).clamp(0.0, 1.0);
        let (p0, p1, p2, p3) = (
            self.z_m[i - 1],
            self.z_m[i],
            self.z_m[i + 1],
            self.z_m[i + 2],
        );
        // Catmull–Rom: C¹ through the samples, so the wheel input has no slope jumps.
        0.5 * (2.0 * p1
            + tau
                * ((p2 - p0)
                    + tau
                        * ((2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3)
                            + tau * (3.0 * (p1 - p2) + p3 - p0))))
    }
}

/// The end of a road profile, carried over to the next leg of an endless drive.
#[derive(Debug, Clone)]
pub(crate) struct RoadHead {
    s0_m: f64,
    z_m: Vec<f64>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// The generated profile's slope variance over a band must match ∫G_d(n)(2πn)² dn.
    #[test]
    fn class_c_roughness_matches_iso8608_level() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let road = RoadProfile::generate(0.0, 200_000.0, |_| RoadClass::C, &mut rng);
        // Variance of the height difference over Δ = 1 m: for an n⁻² profile (Brownian in s)
        // the structure function is E[(z(s+Δ) − z(s))²] ≈ q Δ = G_w Δ / 2 for aΔ ≪ 1.
        let gw = (core::f64::consts::TAU * ISO8608_N0).powi(2) * RoadClass::C.gd_n0_m3();
        let expect = 0.5 * gw * 1.0;
        let mut acc = 0.0;
        let n = 150_000;
        for k in 0..n {
            let s = k as f64 * 1.0 + 10.0;
            acc += (road.height(s + 1.0) - road.height(s)).powi(2);
        }
        let got = acc / n as f64;
        assert!(
            (got / expect - 1.0).abs() < 0.05,
            "got {got} expect {expect}"
        );
    }
}
