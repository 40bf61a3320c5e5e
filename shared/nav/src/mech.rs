//! Strapdown mechanization on IMU increments (ENU navigation frame, right-forward-up body).
//!
//! One [`Mechanization::update`] advances attitude, velocity and position over one IMU interval
//! from the gyro increment Δθ = ∫ω_ib^b dt and the accelerometer increment Δv = ∫f^b dt. The
//! algorithm is the usual single-speed (one update per IMU interval) strapdown update:
//!
//! 1. Earth quantities (ω_ie^n, ω_en^n, g^n) at **mid-interval**, from position and velocity
//!    extrapolated half an interval ahead with the previous interval's acceleration. The
//!    continuous equations are the paper's eq (13)–(15); evaluating their coefficients at the
//!    interval's midpoint makes the update second-order accurate in dt.
//! 2. Velocity (eq 13 integrated over the interval): body increment with the rotation and
//!    sculling corrections, projected with C_b^n(k−1) and the nav-frame rotation ζ = ω_in^n dt,
//!    plus the Coriolis/gravity increment.
//! 3. Position: trapezoidal integration of the velocity, with the curvature radii at the
//!    interval's mid position.
//! 4. Attitude: body rotation vector with the two-sample coning correction, nav-frame rotation
//!    ζ, quaternion update and renormalisation (the continuous form is the paper's eq (12)
//!    written for C_b^n: Ċ_b^n = C_b^n [ω_ib^b×] − [ω_in^n×] C_b^n).
//!
//! The correction formulas are the standard ones of Savage, *Strapdown inertial navigation
//! integration algorithm design*, JGCD 21(1) and 21(2), 1998 (coning part 1, sculling part 2),
//! and of Titterton & Weston, *Strapdown Inertial Navigation Technology*, 2nd ed., ch. 11. They
//! assume near-equal successive intervals, which an IMU stream provides; after a gap the caller
//! calls [`Mechanization::reset_history`] and the next interval falls back to one-sample forms.

use nalgebra::{UnitQuaternion, Vector3};
use thiserror::Error;

use crate::attitude::rotvec_to_quat;
use crate::earth::{
    Geodetic, LatTrig, normal_gravity_of_sin, omega_en_of, omega_ie_of, radii_of_sin,
};
use crate::state::{Increment, InputError, NavState};

/// Which multi-sample algorithm the attitude and velocity updates use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ConingMode {
    /// One-sample forms: φ = Δθ_k, no sculling term. Exact only for a fixed rotation axis;
    /// kept for comparison and tests.
    SingleSample,
    /// Two-sample forms using the previous interval ("one-plus-previous-sample"):
    /// φ = Δθ_k + Δθ_{k−1}×Δθ_k/12 and the matching sculling term.
    #[default]
    TwoSample,
}

/// How the (inherently unstable) vertical channel is handled.
///
/// With gravity decreasing with height, a height error δh produces an acceleration error
/// +(2g/R)·δh of the same sign, so the free-inertial height error grows as e^{t/τ_v} with
/// τ_v = √(R/2g) ≈ 570 s (the classical vertical-channel instability; Titterton & Weston,
/// 2nd ed., discuss it with the baro-inertial loops).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum VerticalChannel {
    /// No height aiding. Right when a filter observes the up velocity (the LDV does), because
    /// the filter then bounds the channel; unstable in a pure-inertial run of more than a few
    /// minutes.
    #[default]
    Free,
    /// Second-order damping loop towards an external height reference (barometer, map, or a
    /// known constant height in a pure-inertial test).
    ///
    /// With δh = h − h_ref at the start of each interval the loop adds
    /// `ḣ −= k1·δh` and `v̇_U −= k2·δh`, so the height error obeys
    /// δḧ + k1·δḣ + (k2 − 2g/R)·δh = (up-acceleration error). The gains are chosen for a
    /// critically damped double pole at s = −1/τ:
    /// k1 = 2/τ, k2 = 1/τ² + 2g/R. The `+2g/R` in k2 cancels the gravity-gradient positive
    /// feedback exactly, so τ alone sets the response. Critical damping because the reference
    /// is usually noisy (no overshoot, reference noise low-passed at bandwidth 1/τ). A
    /// constant up-acceleration error a leaves δh = a·τ² and δv_U = 2a·τ (a second-order loop
    /// does not remove the velocity offset; a filter with an up-velocity measurement does).
    /// τ of 30–300 s suits a barometer; a few tens of seconds suits an exact reference.
    Damped {
        /// Height reference [m], same datum as the navigation height (ellipsoidal).
        height_ref_m: f64,
        /// Loop time constant τ [s] (> 0).
        time_constant_s: f64,
    },
}

/// Why a vertical-channel configuration was refused.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum VerticalChannelError {
    /// The height reference was NaN or infinite.
    #[error("height reference {0} m is not finite")]
    NonFiniteReference(f64),
    /// The time constant was not a finite positive number.
    #[error("vertical-channel time constant {0} s must be finite and > 0")]
    BadTimeConstant(f64),
}

impl VerticalChannel {
    fn check(&self) -> Result<(), VerticalChannelError> {
        match *self {
            VerticalChannel::Free => Ok(()),
            VerticalChannel::Damped {
                height_ref_m,
                time_constant_s,
            } => {
                if !height_ref_m.is_finite() {
                    return Err(VerticalChannelError::NonFiniteReference(height_ref_m));
                }
                if !(time_constant_s.is_finite() && time_constant_s > 0.0) {
                    return Err(VerticalChannelError::BadTimeConstant(time_constant_s));
                }
                Ok(())
            }
        }
    }
}

/// Body-frame rotation vector φ of one interval (attitude update b(k−1) → b(k)).
///
/// Two-sample form (Savage 1998 part 1, "one plus previous sample" coning correction):
/// φ = Δθ_k + (1/12)·Δθ_{k−1}×Δθ_k. The cross term approximates the non-commutativity
/// integral ½∫α×ω dt, which is what a fixed-axis integration misses under coning motion; for
/// classical coning the residual drops from O((Ωh)²) to O((Ωh)⁴). With `prev` = `None`
/// (first interval, or after a gap) or in [`ConingMode::SingleSample`], φ = Δθ_k.
pub fn body_rotation_vector(
    prev_dtheta: Option<&Vector3<f64>>,
    dtheta: &Vector3<f64>,
    mode: ConingMode,
) -> Vector3<f64> {
    match (mode, prev_dtheta) {
        (ConingMode::TwoSample, Some(p)) => dtheta + p.cross(dtheta) / 12.0,
        _ => *dtheta,
    }
}

/// Body-frame velocity increment of one interval, expressed in b(k−1), i.e. Δv plus the
/// rotation and sculling corrections (Savage 1998 part 2):
///
/// - rotation: ½·Δθ_k×Δv_k — the body turns during the interval, so the specific force
///   sensed late in it points along axes rotated by about Δθ_k relative to b(k−1);
/// - sculling (two-sample only): (Δθ_{k−1}×Δv_k + Δv_{k−1}×Δθ_k)/12 — the correlated part of
///   angular and linear vibration that a per-interval product misses.
///
/// `prev` is the previous interval's (Δθ, Δv); `None` or [`ConingMode::SingleSample`] omits
/// the sculling term.
pub fn body_velocity_increment(
    prev: Option<(&Vector3<f64>, &Vector3<f64>)>,
    dtheta: &Vector3<f64>,
    dv: &Vector3<f64>,
    mode: ConingMode,
) -> Vector3<f64> {
    let rot = 0.5 * dtheta.cross(dv);
    let scul = match (mode, prev) {
        (ConingMode::TwoSample, Some((pth, pdv))) => (pth.cross(dv) + pdv.cross(dtheta)) / 12.0,
        _ => Vector3::zeros(),
    };
    dv + rot + scul
}

/// The previous interval's increments, kept for the two-sample corrections.
#[derive(Debug, Clone, Copy, PartialEq)]
struct History {
    dtheta: Vector3<f64>,
    dv: Vector3<f64>,
    /// Nav-frame acceleration of the previous interval, (v_k − v_{k−1})/dt [m/s²]; used only to
    /// extrapolate velocity and position to mid-interval.
    accel_n: Vector3<f64>,
}

/// Strapdown mechanization: owns the navigation state and the previous increment.
#[derive(Debug, Clone, PartialEq)]
pub struct Mechanization {
    state: NavState,
    history: Option<History>,
    coning: ConingMode,
    vertical: VerticalChannel,
    /// Specific force in n averaged over the last interval [m/s²].
    f_n: Vector3<f64>,
    /// ω_ib^b averaged over the last interval [rad/s].
    w_ib_b: Vector3<f64>,
    /// The trigonometry and radii of the state's latitude as of the last update (stale once
    /// a feedback moves the latitude: [`Self::lat_trig_at`] checks).
    end_trig: LatTrig,
}

impl Mechanization {
    /// Starts from `state` (its `t_ns` is the time of the state; the first increment must end
    /// after it). Two-sample algorithms and a free vertical channel.
    pub fn new(state: NavState) -> Self {
        Self {
            end_trig: LatTrig::at(state.pos.lat_rad),
            state,
            history: None,
            coning: ConingMode::default(),
            vertical: VerticalChannel::default(),
            f_n: Vector3::zeros(),
            w_ib_b: Vector3::zeros(),
        }
    }

    /// Builder form of [`Self::set_coning_mode`].
    pub fn with_coning_mode(mut self, mode: ConingMode) -> Self {
        self.coning = mode;
        self
    }

    /// Selects the coning/sculling algorithm for the following intervals.
    pub fn set_coning_mode(&mut self, mode: ConingMode) {
        self.coning = mode;
    }

    /// The coning/sculling algorithm in use.
    pub fn coning_mode(&self) -> ConingMode {
        self.coning
    }

    /// Selects the vertical-channel handling. Refuses a non-finite reference or a time
    /// constant that is not finite and positive (the setting is then unchanged).
    pub fn set_vertical_channel(
        &mut self,
        vc: VerticalChannel,
    ) -> Result<(), VerticalChannelError> {
        vc.check()?;
        self.vertical = vc;
        Ok(())
    }

    /// Updates the height reference of a damped vertical channel (e.g. a new barometer
    /// reading). No effect in [`VerticalChannel::Free`].
    pub fn set_height_reference(&mut self, height_m: f64) -> Result<(), VerticalChannelError> {
        if !height_m.is_finite() {
            return Err(VerticalChannelError::NonFiniteReference(height_m));
        }
        if let VerticalChannel::Damped { height_ref_m, .. } = &mut self.vertical {
            *height_ref_m = height_m;
        }
        Ok(())
    }

    /// The vertical-channel handling in use.
    pub fn vertical_channel(&self) -> VerticalChannel {
        self.vertical
    }

    /// The current navigation state.
    pub fn state(&self) -> &NavState {
        &self.state
    }

    /// Mutable access for closed-loop feedback of the filter's error estimates. The attitude is
    /// renormalised at the next update, so a corrected quaternion need not be exactly unit.
    pub fn state_mut(&mut self) -> &mut NavState {
        &mut self.state
    }

    /// sin L, cos L and the radii at `pos`'s latitude: those of the last update's end when
    /// that is the latitude (the solution of that epoch, the next step's start), otherwise
    /// computed. The same numbers either way.
    pub fn lat_trig_at(&self, lat_rad: f64) -> LatTrig {
        if self.end_trig.is_of(lat_rad) {
            self.end_trig
        } else {
            LatTrig::at(lat_rad)
        }
    }

    /// Forgets the previous increment (after a data gap or a reset), so the next interval uses
    /// the one-sample forms and no mid-interval acceleration extrapolation.
    pub fn reset_history(&mut self) {
        self.history = None;
    }

    /// Specific force in the navigation frame averaged over the last interval [m/s²]: the
    /// projected, rotation- and sculling-corrected Δv divided by dt (the f^n of the filter's
    /// velocity-error equation). Zero before the first update.
    pub fn specific_force_n(&self) -> Vector3<f64> {
        self.f_n
    }

    /// Angular rate ω_ib^b averaged over the last interval, Δθ/dt [rad/s]. Zero before the
    /// first update.
    pub fn angular_rate_b(&self) -> Vector3<f64> {
        self.w_ib_b
    }

    /// Advances the state over one IMU interval.
    ///
    /// Refuses (leaving every field untouched) an increment that fails
    /// [`Increment::validate`] or whose end time is not after the state's time.
    pub fn update(&mut self, inc: &Increment) -> Result<(), InputError> {
        inc.validate()?;
        if inc.t_ns <= self.state.t_ns {
            return Err(InputError::TimeNotIncreasing {
                t_ns: inc.t_ns,
                last_ns: self.state.t_ns,
            });
        }
        let dt = inc.dt_s;
        let half = 0.5 * dt;
        let s = self.state;
        let (prev_dtheta, prev_dv, a_prev) = match &self.history {
            Some(h) => (Some(&h.dtheta), Some(&h.dv), h.accel_n),
            None => (None, None, Vector3::zeros()),
        };

        // --- 1. Mid-interval extrapolation for the Earth quantities -------------------------
        // v(t_{k−1}+dt/2) ≈ v_{k−1} + a_{k−1}·dt/2, and the position moved by the mean velocity
        // of that half interval, v_{k−1} + a·dt/4. The radii at the start are accurate enough
        // for a half-step displacement (relative change of R over 1 m is ~1e-9).
        let v_mid = s.vel_enu + a_prev * half;
        let v_q = s.vel_enu + a_prev * (0.25 * dt);
        let start = self.lat_trig_at(s.pos.lat_rad);
        let (rm0, rn0) = (start.rm, start.rn);
        let h_mid = s.pos.height_m + v_q.z * half;
        let pos_mid = Geodetic {
            lat_rad: s.pos.lat_rad + v_q.y * half / (rm0 + h_mid),
            // Longitude enters none of the Earth quantities.
            lon_rad: s.pos.lon_rad,
            height_m: h_mid,
        };
        // sin L of the mid position serves the radii, ω_ie and gravity: one libm call.
        let (s_mid, c_mid) = (pos_mid.lat_rad.sin(), pos_mid.lat_rad.cos());
        let w_ie = omega_ie_of(s_mid, c_mid); // eq (14)
        let w_en = omega_en_of(
            radii_of_sin(s_mid),
            pos_mid.lat_rad.tan(),
            pos_mid.height_m,
            &v_mid,
        ); // eq (15), ENU form
        let g_n = Vector3::new(0.0, 0.0, -normal_gravity_of_sin(s_mid, pos_mid.height_m));
        // Rotation of the n frame over the interval, ζ = ω_in^n·dt (ω_in = ω_ie + ω_en).
        let zeta = (w_ie + w_en) * dt;

        // --- 2. Velocity (eq 13 over one interval) -----------------------------------------
        let prev = prev_dtheta.zip(prev_dv);
        let dv_b = body_velocity_increment(prev, &inc.dtheta, &inc.dv, self.coning);
        // C_b^n(k−1) takes the body increment to n(k−1). The specific force is integrated in
        // n(t), which turns by ω_in^n·(t − t_{k−1}) from n(k−1); averaged over the interval
        // that is (I − ½[ζ×]), first order in ζ (ζ ≲ 1e-6 rad per interval on a road
        // vehicle, so the neglected ζ² terms are < 1e-12 of Δv).
        let dv_nk1 = s.q_nb * dv_b;
        let dv_sf = dv_nk1 - 0.5 * zeta.cross(&dv_nk1);
        // Coriolis and gravity with the mid-interval quantities: −(2ω_ie + ω_en)×v + g.
        let dv_cg = (g_n - (2.0 * w_ie + w_en).cross(&v_mid)) * dt;
        let mut vel = s.vel_enu + dv_sf + dv_cg;

        // --- 3. Position: trapezoid, radii at the mid position ------------------------------
        let mut v_avg = 0.5 * (s.vel_enu + vel);
        let mut h = s.pos.height_m + v_avg.z * dt;

        // Vertical-channel damping, driven by the height error at the start of the interval.
        if let VerticalChannel::Damped {
            height_ref_m,
            time_constant_s,
        } = self.vertical
        {
            let dh = s.pos.height_m - height_ref_m;
            // 2g/R with R the Gaussian mean radius √(R_M R_N) + h: the free-air gravity
            // gradient the loop must cancel (see `VerticalChannel::Damped`).
            let grad = 2.0 * g_n.z.abs() / ((rm0 * rn0).sqrt() + h_mid);
            let k1 = 2.0 / time_constant_s;
            let k2 = 1.0 / (time_constant_s * time_constant_s) + grad;
            vel.z -= k2 * dh * dt;
            h -= k1 * dh * dt;
            v_avg = 0.5 * (s.vel_enu + vel);
        }

        let h_c = 0.5 * (s.pos.height_m + h);
        let lat_c = s.pos.lat_rad + 0.5 * v_avg.y * dt / (rm0 + h_c);
        let (s_c, c_c) = (lat_c.sin(), lat_c.cos());
        let (rm, rn) = radii_of_sin(s_c);
        let lat = s.pos.lat_rad + v_avg.y * dt / (rm + h_c);
        let mut lon = s.pos.lon_rad + v_avg.x * dt / ((rn + h_c) * c_c);
        if lon > core::f64::consts::PI {
            lon -= core::f64::consts::TAU;
        } else if lon <= -core::f64::consts::PI {
            lon += core::f64::consts::TAU;
        }

        // --- 4. Attitude: q_k = q(ζ)* ⊗ q_{k−1} ⊗ q(φ) --------------------------------------
        // q(φ) turns b(k) into b(k−1); q(ζ)* turns n(k−1) into n(k). Both are exact rotation
        // vector → quaternion conversions, so the only algorithmic errors are in φ and ζ.
        let phi = body_rotation_vector(prev_dtheta, &inc.dtheta, self.coning);
        let q = rotvec_to_quat(&zeta).inverse() * s.q_nb * rotvec_to_quat(&phi);
        // Renormalise: products of unit quaternions drift off unit length by ~1e-16 per step,
        // and a closed-loop correction may have written a slightly non-unit quaternion.
        let q = UnitQuaternion::new_normalize(q.into_inner());

        // --- Commit ---------------------------------------------------------------------
        let inv_dt = 1.0 / dt;
        self.f_n = dv_sf * inv_dt;
        self.w_ib_b = inc.dtheta * inv_dt;
        self.history = Some(History {
            dtheta: inc.dtheta,
            dv: inc.dv,
            accel_n: (vel - s.vel_enu) * inv_dt,
        });
        self.end_trig = LatTrig::at(lat);
        self.state = NavState {
            t_ns: inc.t_ns,
            pos: Geodetic {
                lat_rad: lat,
                lon_rad: lon,
                height_m: h,
            },
            vel_enu: vel,
            q_nb: q,
        };
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn coning_term_follows_formula_and_modes() {
        let p = Vector3::new(1e-3, -2e-3, 0.5e-3);
        let c = Vector3::new(-0.7e-3, 1.1e-3, 2e-3);
        let two = body_rotation_vector(Some(&p), &c, ConingMode::TwoSample);
        let expect = c + p.cross(&c) / 12.0;
        assert_eq!(two, expect);
        assert_eq!(
            body_rotation_vector(Some(&p), &c, ConingMode::SingleSample),
            c
        );
        assert_eq!(body_rotation_vector(None, &c, ConingMode::TwoSample), c);
    }

    #[test]
    fn sculling_vanishes_for_constant_increments() {
        // Constant rate and specific force: Δθ_{k−1}×Δv + Δv_{k−1}×Δθ = a×b + b×a = 0, so only
        // the rotation term remains.
        let th = Vector3::new(1e-4, 2e-4, -3e-4);
        let dv = Vector3::new(0.01, -0.02, 0.049);
        let out = body_velocity_increment(Some((&th, &dv)), &th, &dv, ConingMode::TwoSample);
        let expect = dv + 0.5 * th.cross(&dv);
        assert!((out - expect).norm() < 1e-18);
    }

    /// The latitude's trigonometry kept from the last step is used only while the state is
    /// at that latitude: after a feedback moves it, the next step and the σ of the solution
    /// are those of a mechanization that starts at the moved state.
    #[test]
    fn kept_latitude_quantities_follow_a_moved_state() {
        let s0 = NavState {
            t_ns: 0,
            pos: Geodetic::from_deg(28.2, 112.9, 50.0),
            vel_enu: Vector3::new(4.0, 12.0, 0.1),
            q_nb: UnitQuaternion::from_euler_angles(0.01, -0.02, 0.6),
        };
        let inc = |k: u64| Increment {
            t_ns: 5_000_000 * k,
            dt_s: 0.005,
            dtheta: Vector3::new(1e-5, -2e-5, 3e-4),
            dv: Vector3::new(0.001, 0.002, 0.049),
        };
        let mut m = Mechanization::new(s0);
        m.update(&inc(1)).unwrap();
        let end = m.state().pos.lat_rad;
        assert_eq!(m.lat_trig_at(end), LatTrig::at(end));
        // A feedback far enough for stale radii to show in the next step's numbers.
        m.state_mut().pos.lat_rad += 0.2;
        m.reset_history();
        let moved = *m.state();
        assert_eq!(
            m.lat_trig_at(moved.pos.lat_rad),
            LatTrig::at(moved.pos.lat_rad)
        );
        let mut fresh = Mechanization::new(moved);
        m.update(&inc(2)).unwrap();
        fresh.update(&inc(2)).unwrap();
        assert_eq!(m.state(), fresh.state());
    }

    #[test]
    fn vertical_channel_config_is_checked() {
        let s = NavState {
            t_ns: 0,
            pos: Geodetic::from_deg(28.2, 112.9, 50.0),
            vel_enu: Vector3::zeros(),
            q_nb: UnitQuaternion::identity(),
        };
        let mut m = Mechanization::new(s);
        let bad = VerticalChannel::Damped {
            height_ref_m: 50.0,
            time_constant_s: 0.0,
        };
        assert_eq!(
            m.set_vertical_channel(bad),
            Err(VerticalChannelError::BadTimeConstant(0.0))
        );
        assert_eq!(m.vertical_channel(), VerticalChannel::Free);
        assert!(m.set_height_reference(f64::NAN).is_err());
    }
}
