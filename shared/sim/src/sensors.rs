//! Sensor error models: the per-vehicle draw ([`VehicleParams`]) and the per-run noise.
//!
//! Two independent random streams: the *vehicle* seed fixes everything that is a property of
//! the installed hardware (biases, scale factors, non-orthogonality, LDV mounting and beam
//! scale), so a calibration run and a drive with the same vehicle seed share one car; the
//! *noise* seed fixes everything that varies per run (white noise, GPS errors, dropouts, the
//! road surface). Each noise source has its own ChaCha stream, so switching one sensor off does
//! not reshuffle the others.

use ldvnav_nav::attitude::Euler;
use ldvnav_nav::earth::{Geodetic, radii};
use ldvnav_nav::ldv::{Beam, mounting_dcm};
use nalgebra::{Matrix3, Vector3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Exp1, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::scenario::{Dropout, GpsSpec, ImuSpec, LdvSpec};

/// Noise streams derived from the noise seed.
pub(crate) mod stream {
    pub const IMU: u64 = 1;
    pub const LDV: u64 = 2;
    pub const GPS: u64 = 3;
    pub const DROPOUT: u64 = 4;
    pub const ROAD: u64 = 5;
    pub const LDV_CLOCK: u64 = 6;
}

/// A ChaCha8 generator for one noise source.
pub(crate) fn noise_rng(seed: u64, which: u64) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    r.set_stream(which);
    r
}

#[inline]
pub(crate) fn gauss<R: rand::Rng + ?Sized>(rng: &mut R) -> f64 {
    rng.sample(StandardNormal)
}

/// The sensor errors drawn for one vehicle (what calibration and the filter try to estimate).
///
/// A sensor triad's output is `M · true + bias` with `M = I + diag(scale_factor) + N`, where N
/// holds the non-orthogonality off the diagonal in the order (xy, xz, yx, yz, zx, zy): element
/// `xy` couples the true y rate into the x output.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct VehicleParams {
    /// Gyro constant bias, body axes [rad/s].
    pub gyro_bias_rad_per_s: [f64; 3],
    /// Accelerometer constant bias, body axes [m/s²].
    pub accel_bias_m_per_s2: [f64; 3],
    /// Gyro scale-factor error per axis (fraction).
    pub gyro_scale_factor: [f64; 3],
    /// Accelerometer scale-factor error per axis (fraction).
    pub accel_scale_factor: [f64; 3],
    /// Gyro non-orthogonality (xy, xz, yx, yz, zx, zy) [rad].
    pub gyro_nonorthogonality_rad: [f64; 6],
    /// Accelerometer non-orthogonality (xy, xz, yx, yz, zx, zy) [rad].
    pub accel_nonorthogonality_rad: [f64; 6],
    /// LDV mounting yaw ψ_m [rad]; C_l^b = mounting_dcm(Euler). The LDV frame is the vehicle
    /// frame (the car drives along it), so ψ_m > 0 turns the direction of travel
    /// counter-clockwise in the IMU frame and the IMU heading (clockwise from north) exceeds the
    /// vehicle's by ψ_m: eq (29)'s θ.
    pub ldv_mount_yaw_rad: f64,
    /// LDV mounting pitch [rad].
    pub ldv_mount_pitch_rad: f64,
    /// LDV mounting roll [rad].
    pub ldv_mount_roll_rad: f64,
    /// LDV beam scale errors, [forward, backward] (fraction): f_meas = f (1 + k).
    pub ldv_scale_error: [f64; 2],
}

impl VehicleParams {
    /// Draws a vehicle. Standard normals are drawn in a fixed order and then scaled, so the
    /// same seed gives the same *normalised* vehicle whatever the σ values.
    pub fn draw(seed: u64, imu: &ImuSpec, ldv: &LdvSpec) -> Self {
        let mut r = rand_chacha::ChaCha20Rng::seed_from_u64(seed);
        let mut v3 = |s: f64| [s * gauss(&mut r), s * gauss(&mut r), s * gauss(&mut r)];
        let gyro_bias_rad_per_s = v3(imu.gyro_bias_rad_per_s);
        let accel_bias_m_per_s2 = v3(imu.accel_bias_m_per_s2);
        let gyro_scale_factor = v3(imu.gyro_scale_factor);
        let accel_scale_factor = v3(imu.accel_scale_factor);
        let mut v6 = |s: f64| core::array::from_fn(|_| s * gauss(&mut r));
        let gyro_nonorthogonality_rad = v6(imu.gyro_nonorthogonality_rad);
        let accel_nonorthogonality_rad = v6(imu.accel_nonorthogonality_rad);
        let ldv_mount_yaw_rad = ldv.mount_sigma_rad[0] * gauss(&mut r);
        let ldv_mount_pitch_rad = ldv.mount_sigma_rad[1] * gauss(&mut r);
        let ldv_mount_roll_rad = ldv.mount_sigma_rad[2] * gauss(&mut r);
        let ldv_scale_error = [
            ldv.scale_error_sigma[0] * gauss(&mut r),
            ldv.scale_error_sigma[1] * gauss(&mut r),
        ];
        Self {
            gyro_bias_rad_per_s,
            accel_bias_m_per_s2,
            gyro_scale_factor,
            accel_scale_factor,
            gyro_nonorthogonality_rad,
            accel_nonorthogonality_rad,
            ldv_mount_yaw_rad,
            ldv_mount_pitch_rad,
            ldv_mount_roll_rad,
            ldv_scale_error,
        }
    }

    /// LDV mounting angles as an [`Euler`].
    pub fn ldv_mounting(&self) -> Euler {
        Euler {
            pitch_rad: self.ldv_mount_pitch_rad,
            roll_rad: self.ldv_mount_roll_rad,
            yaw_rad: self.ldv_mount_yaw_rad,
        }
    }

    /// C_l^b of the drawn mounting.
    pub fn ldv_c_lb(&self) -> Matrix3<f64> {
        mounting_dcm(&self.ldv_mounting())
    }

    /// Gyro error matrix M = I + diag(sf) + N.
    pub fn gyro_matrix(&self) -> Matrix3<f64> {
        error_matrix(&self.gyro_scale_factor, &self.gyro_nonorthogonality_rad)
    }

    /// Accelerometer error matrix M = I + diag(sf) + N.
    pub fn accel_matrix(&self) -> Matrix3<f64> {
        error_matrix(&self.accel_scale_factor, &self.accel_nonorthogonality_rad)
    }
}

fn error_matrix(sf: &[f64; 3], n: &[f64; 6]) -> Matrix3<f64> {
    Matrix3::new(
        1.0 + sf[0],
        n[0],
        n[1],
        n[2],
        1.0 + sf[1],
        n[3],
        n[4],
        n[5],
        1.0 + sf[2],
    )
}

/// The IMU: exact increments in, measured increments out.
pub(crate) struct ImuModel {
    m_gyro: Matrix3<f64>,
    m_accel: Matrix3<f64>,
    bias_gyro: Vector3<f64>,
    bias_accel: Vector3<f64>,
    sigma_dtheta: f64,
    sigma_dv: f64,
    rng: ChaCha8Rng,
}

impl ImuModel {
    pub(crate) fn new(
        v: &VehicleParams,
        spec: &ImuSpec,
        dt_s: f64,
        perfect: bool,
        seed: u64,
    ) -> Self {
        let (sg, sa) = if perfect {
            (0.0, 0.0)
        } else {
            // Random walk: the increment of white rate noise of density N over dt has σ = N√dt.
            (
                spec.gyro_arw_rad_per_sqrt_s * dt_s.sqrt(),
                spec.accel_vrw_m_per_s_per_sqrt_s * dt_s.sqrt(),
            )
        };
        Self {
            m_gyro: v.gyro_matrix(),
            m_accel: v.accel_matrix(),
            bias_gyro: Vector3::from(v.gyro_bias_rad_per_s) * dt_s,
            bias_accel: Vector3::from(v.accel_bias_m_per_s2) * dt_s,
            sigma_dtheta: sg,
            sigma_dv: sa,
            rng: noise_rng(seed, stream::IMU),
        }
    }

    pub(crate) fn measure(
        &mut self,
        dtheta: &Vector3<f64>,
        dv: &Vector3<f64>,
    ) -> (Vector3<f64>, Vector3<f64>) {
        let mut g = self.m_gyro * dtheta + self.bias_gyro;
        let mut a = self.m_accel * dv + self.bias_accel;
        if self.sigma_dtheta > 0.0 || self.sigma_dv > 0.0 {
            for i in 0..3 {
                g[i] += self.sigma_dtheta * gauss(&mut self.rng);
            }
            for i in 0..3 {
                a[i] += self.sigma_dv * gauss(&mut self.rng);
            }
        }
        (g, a)
    }
}

/// Poisson burst dropouts of one beam.
struct DropoutProcess {
    spec: Dropout,
    /// Current or next burst [start, end) [s].
    start_s: f64,
    end_s: f64,
}

impl DropoutProcess {
    fn new<R: rand::Rng + ?Sized>(spec: Dropout, rng: &mut R) -> Self {
        let mut p = Self {
            spec,
            start_s: f64::INFINITY,
            end_s: f64::INFINITY,
        };
        if spec.rate_per_s > 0.0 {
            p.schedule(0.0, rng);
        }
        p
    }

    fn schedule<R: rand::Rng + ?Sized>(&mut self, from_s: f64, rng: &mut R) {
        let gap: f64 = rng.sample::<f64, _>(Exp1) / self.spec.rate_per_s;
        let len = self.spec.min_s + (self.spec.max_s - self.spec.min_s) * rng.random::<f64>();
        self.start_s = from_s + gap;
        self.end_s = self.start_s + len;
    }

    /// Whether the beam is out at `t` (t non-decreasing between calls).
    fn out<R: rand::Rng + ?Sized>(&mut self, t: f64, rng: &mut R) -> bool {
        while t >= self.end_s {
            let from = self.end_s;
            self.schedule(from, rng);
        }
        t >= self.start_s
    }
}

/// The two-beam LDV.
pub(crate) struct LdvModel {
    spec: LdvSpec,
    c_bl: Matrix3<f64>,
    scale: [f64; 2],
    noise: [f64; 2],
    rng: ChaCha8Rng,
    drop_rng: ChaCha8Rng,
    dropouts: [DropoutProcess; 2],
}

/// One LDV reading: frequencies [Hz] and validity per beam.
pub(crate) struct LdvReading {
    pub f_hz: [f64; 2],
    pub valid: [bool; 2],
}

impl LdvModel {
    pub(crate) fn new(v: &VehicleParams, spec: &LdvSpec, perfect: bool, seed: u64) -> Self {
        let mut drop_rng = noise_rng(seed, stream::DROPOUT);
        let d = if perfect {
            [Dropout::default(); 2]
        } else {
            spec.dropout
        };
        let dropouts = [
            DropoutProcess::new(d[0], &mut drop_rng),
            DropoutProcess::new(d[1], &mut drop_rng),
        ];
        Self {
            spec: *spec,
            c_bl: v.ldv_c_lb().transpose(),
            scale: v.ldv_scale_error,
            noise: if perfect { [0.0; 2] } else { spec.noise_rel },
            rng: noise_rng(seed, stream::LDV),
            drop_rng,
            dropouts,
        }
    }

    /// True LDV-frame velocity: v^l = C_b^l (C_n^b v^n + ω_nb^b × l^b), with the IMU's
    /// attitude and rate (the lever arm l^b is given in the IMU frame). Since the truth moves
    /// along the LDV (vehicle) frame, its lateral component holds only lever-arm terms.
    #[inline]
    pub(crate) fn velocity_l(
        &self,
        c_bn: &Matrix3<f64>,
        v_n: &Vector3<f64>,
        omega_nb_b: &Vector3<f64>,
    ) -> Vector3<f64> {
        let v_b = c_bn.transpose() * v_n + omega_nb_b.cross(&self.spec.lever_arm_b_m);
        self.c_bl * v_b
    }

    pub(crate) fn measure(&mut self, t_s: f64, v_l: &Vector3<f64>) -> LdvReading {
        let g = &self.spec.geometry;
        let fwd_speed = v_l.y.abs();
        let in_range =
            fwd_speed >= self.spec.min_speed_m_per_s && fwd_speed <= self.spec.max_speed_m_per_s;
        let mut out = LdvReading {
            f_hz: [0.0; 2],
            valid: [false; 2],
        };
        for (i, beam) in [Beam::Forward, Beam::Backward].into_iter().enumerate() {
            // Draw noise and advance dropouts every epoch, valid or not, so the random stream
            // does not depend on the trajectory.
            let w = gauss(&mut self.rng);
            let dropped = self.dropouts[i].out(t_s, &mut self.drop_rng);
            if !in_range || dropped {
                continue;
            }
            let f = g.doppler_hz(beam, v_l);
            out.f_hz[i] = f * (1.0 + self.scale[i]) + self.noise[i] * f.abs() * w;
            out.valid[i] = true;
        }
        out
    }
}

/// GPS: per axis a first-order Gauss–Markov error plus white noise.
pub(crate) struct GpsModel {
    spec: GpsSpec,
    dt_s: f64,
    gm: Option<[f64; 3]>,
    enabled: bool,
    rng: ChaCha8Rng,
}

/// One GPS fix.
pub(crate) struct GpsReading {
    pub pos: Geodetic,
    pub vel_enu: Vector3<f64>,
    pub std_enu: [f64; 3],
}

impl GpsModel {
    pub(crate) fn new(spec: &GpsSpec, perfect: bool, seed: u64) -> Self {
        Self {
            spec: *spec,
            dt_s: 1.0 / spec.rate_hz,
            gm: None,
            enabled: !perfect,
            rng: noise_rng(seed, stream::GPS),
        }
    }

    pub(crate) fn measure(&mut self, pos: &Geodetic, vel_enu: &Vector3<f64>) -> GpsReading {
        let s = &self.spec;
        let sig = [
            s.horizontal_gm_sigma_m,
            s.horizontal_gm_sigma_m,
            s.vertical_gm_sigma_m,
        ];
        let tau = [
            s.horizontal_gm_tau_s,
            s.horizontal_gm_tau_s,
            s.vertical_gm_tau_s,
        ];
        let white = [
            s.horizontal_white_sigma_m,
            s.horizontal_white_sigma_m,
            s.vertical_white_sigma_m,
        ];
        let std_enu = core::array::from_fn(|i| sig[i].hypot(white[i]));
        if !self.enabled {
            return GpsReading {
                pos: *pos,
                vel_enu: *vel_enu,
                std_enu,
            };
        }
        let rng = &mut self.rng;
        let gm = match self.gm {
            // Start in the stationary distribution: a receiver switched on long ago.
            None => core::array::from_fn(|i| sig[i] * gauss(rng)),
            Some(prev) => core::array::from_fn(|i| {
                let phi = (-self.dt_s / tau[i]).exp();
                phi * prev[i] + sig[i] * (1.0 - phi * phi).sqrt() * gauss(rng)
            }),
        };
        self.gm = Some(gm);
        let e: [f64; 3] = core::array::from_fn(|i| gm[i] + white[i] * gauss(rng));
        let (rm, rn) = radii(pos.lat_rad);
        let out = Geodetic {
            lat_rad: pos.lat_rad + e[1] / (rm + pos.height_m),
            lon_rad: pos.lon_rad + e[0] / ((rn + pos.height_m) * pos.lat_rad.cos()),
            height_m: pos.height_m + e[2],
        };
        let sv = s.velocity_white_sigma_m_per_s;
        let vel = vel_enu + Vector3::new(sv * gauss(rng), sv * gauss(rng), sv * gauss(rng));
        GpsReading {
            pos: out,
            vel_enu: vel,
            std_enu,
        }
    }
}
