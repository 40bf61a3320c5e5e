//! IMU gaps in navigation: a lost stretch of increments is bridged, never integrated as one
//! increment.
//!
//! Without increments the SINS knows neither the rotation nor the specific force over the gap.
//! The navigators carry the state across it with the motion a road vehicle most likely made
//! and tell the filter how little that motion is known:
//!
//! - **Attitude**: the tilt is held (a car's pitch and roll rates are oscillations about the
//!   suspension's rest attitude, zero on average), and the heading turns at the vehicle's turn
//!   rate about the local vertical: the mean of the last [`TURN_RATE_MEAN_S`] before the gap,
//!   and, once the first increment after the gap is in (the gap closes), linearly from that
//!   mean to the turn rate that increment measured. On a straight road both are zero and the
//!   attitude is the last one.
//! - **Velocity**: held in the body frame (it turns with the heading, as a car's velocity
//!   does along its forward axis). The LDV samples that arrive inside the gap are applied to
//!   the bridged state at their instants, so across the gap the navigation is dead reckoning
//!   on the LDV at the held attitude.
//! - **Covariance**: the synthetic increments run through the filter's own propagation (eq 26
//!   with its Q: the angle and velocity random walks and bias models over the gap's length),
//!   and the unknown part of the motion is added ([`add_gap_motion_noise`]): the turn rate's
//!   departure from the model (a yaw acceleration of [`TURN_ACCEL_SIGMA_RAD_PER_S2`], heading σ
//!   ½ σ_α T²), the tilt's excursion and the vehicle's acceleration.
//!
//! Solutions inside a gap (published at the LDV instants) and for [`IMU_GAP_FLAG_NS`] after it
//! carry `nav_health::IMU_GAP`; inside it they never carry `LDV_AIDING`.

use ldvnav_nav::earth::{
    Geodetic, LatTrig, gravity_enu, omega_en_enu, omega_en_of, omega_ie_enu, omega_ie_of, radii,
};
use ldvnav_nav::kf::{ErrorStateKf, FilterError, idx};
use ldvnav_nav::mech::Mechanization;
use ldvnav_nav::state::{Increment, NavState};
use ldvnav_samples::{ImuIncrement, nav_health};
use nalgebra::{Matrix3, SMatrix, SVector, Vector3};

const NS: f64 = 1e-9;

/// Time missing between two IMU increments (the later one's start, `t_ns − interval_ns`,
/// minus the earlier one's end) beyond this fraction of the nominal interval is a gap [-]: a
/// clock's jitter is a small fraction of an interval, one lost increment leaves a whole one.
pub const IMU_GAP_INTERVALS: f64 = 0.5;

/// An LDV measurement instant more than this many nominal IMU intervals after the navigation
/// state (with no increment waiting that would cover it) lies inside an IMU gap [-]: in stamp
/// order every increment ending before the instant has arrived by then, so without a gap the
/// state is at most one interval behind.
pub const GAP_AHEAD_INTERVALS: f64 = 1.5;

/// The pacer hands an LDV sample on ahead of the IMU (an IMU gap, `Pacer::with_gap_after`)
/// only this many nominal intervals past the last increment [-]. An increment may be longer
/// than the nominal interval: the device reader bridges up to 10 lost frames into one
/// increment with no motion lost (docs/devices.md). Released at 1.5 intervals, the LDV samples
/// before such an increment were taken for a gap, bridged with made-up motion and the real
/// increment dropped (3.8× the error of the simulator-source run in the devices end-to-end
/// test). Twelve intervals (60 ms at 200 Hz) wait for the longest bridged increment; in a real
/// gap (a killed producer: 0.2–6 s) the samples held meanwhile go on together, each bridged to
/// (they are more than [`GAP_AHEAD_INTERVALS`] ahead).
pub const GAP_RELEASE_INTERVALS: f64 = 12.0;

/// How long after a gap closes the solutions still carry `IMU_GAP` [ns]: a 1 Hz display shows
/// it, and the LDV updates remove the tilt and velocity error a gap leaves within it.
pub const IMU_GAP_FLAG_NS: u64 = 2_000_000_000;

/// Time constant of the mean turn rate carried into a gap [s]: long against a car's yaw
/// oscillations and the gyro noise of one 5 ms increment, short against a curve's entry.
pub const TURN_RATE_MEAN_S: f64 = 0.2;

/// 1σ yaw acceleration the turn-rate model does not know over a gap [rad/s²]: at 10 m/s a
/// path curvature changing by 1/3300 m⁻¹ per second (a clothoid entering a 300 m curve over
/// 11 s) — what the turn rates at the gap's two ends do not show. Heading σ ½ σ_α T²: 0.09°
/// after a 1 s gap, 3° after 6 s. Sized on the smoke drive's damaged chunks (RESULTS.md, IMU
/// gaps): the heading a bridged second of straight road leaves is good to 0.003°, and a σ
/// of 0.5° there (σ_α = 0.02) let the beam-level filter move its heading on the innovations
/// after the gap (+6 m over the drive), while 0.002–0.005 kept the intact file's error.
pub const TURN_ACCEL_SIGMA_RAD_PER_S2: f64 = 0.003;

/// Growth of the tilt's 1σ over a gap [rad/s] (a car's pitch and roll rates on a rough road)
/// ...
pub const TILT_RATE_SIGMA_RAD_PER_S: f64 = 0.02;

/// ... up to the suspension's excursion about its rest attitude plus a grade change [rad]
/// (0.57°).
pub const TILT_SIGMA_MAX_RAD: f64 = 0.01;

/// Correlation time of the body's pitch and roll rates on the suspension [s] (a fifth of the
/// ≈ 1.2 Hz pitch mode's period): the held tilt's variance grows at least as a random walk of
/// [`TILT_RATE_SIGMA_RAD_PER_S`]² τ per second, so it does not stop at
/// [`TILT_SIGMA_MAX_RAD`] (from 1.25 s into a gap on): the body goes on pitching while the
/// updates inside the gap (the held grade with the LDV) pull the estimate, and a variance
/// frozen at the cap let a 2.5 s gap end with a pitch σ far below its error.
pub const TILT_CORRELATION_S: f64 = 0.2;

/// 1σ unknown acceleration of the vehicle over a gap [m/s²]: a car's typical longitudinal and
/// lateral accelerations (the value the resume bridge assumes).
pub const ACCEL_SIGMA_M_PER_S2: f64 = 1.0;

/// Correlation time of that acceleration [s]: over a bridged stretch shorter than this
/// (between two LDV updates inside a gap) the velocity variance grows as a random walk
/// σ² τ dt, over a longer one (no LDV either) as a constant acceleration, σ² dt².
pub const ACCEL_CORRELATION_S: f64 = 1.0;

/// 1σ change of the road grade over a gap [1/s]: a crest or sag curve of 3000 m radius at
/// 15 m/s. The grade the vehicle drove at the gap's start is held across it
/// ([`GapBridge::hold_grade`]).
pub const GRADE_RATE_SIGMA_PER_S: f64 = 0.005;

/// 1σ vertical velocity of the body about the road's line [m/s]: the suspension's heave (and
/// the grade estimate's own error), what the held grade does not model.
pub const HEAVE_SIGMA_M_PER_S: f64 = 0.05;

/// The held grade is told to the filter at most this often inside a gap [ns]: the heave it
/// allows for is correlated over its period (≈ 1 s), so an update at every LDV instant would
/// count the same heave a hundred times.
pub const GRADE_HOLD_INTERVAL_NS: u64 = 250_000_000;

/// The gap state of one navigator: the open gap, the flag's hold and the turn-rate memory.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct GapBridge {
    /// Start of the gap being bridged (end of the last real increment) [ns].
    open_since_ns: Option<u64>,
    /// Road grade at the gap's start, v_U / |v_EN| [-], and when it was last told to the
    /// filter [ns].
    grade: f64,
    grade_told_ns: u64,
    /// Solutions before this time carry `IMU_GAP` (after the gap closed) [ns].
    flag_until_ns: u64,
    /// Mean turn rate about the navigation frame's up axis [rad/s].
    turn_rate_rad_per_s: f64,
}

/// The turn rate about the local vertical, (C_b^n ω_ib^b − ω_ie − ω_en)_U [rad/s], of a body
/// at `st` turning at `w_ib_b`.
pub(crate) fn turn_rate(st: &NavState, w_ib_b: &Vector3<f64>) -> f64 {
    turn_rate_with(st, w_ib_b, &LatTrig::at(st.pos.lat_rad))
}

/// [`turn_rate`] with the latitude's trigonometry and radii at hand (`trig` of the state's).
fn turn_rate_with(st: &NavState, w_ib_b: &Vector3<f64>, trig: &LatTrig) -> f64 {
    let w_ie = omega_ie_of(trig.sin, trig.cos);
    let w_en = omega_en_of(
        (trig.rm, trig.rn),
        st.pos.lat_rad.tan(),
        st.pos.height_m,
        &st.vel_enu,
    );
    let w_n = st.q_nb * w_ib_b - w_ie - w_en;
    w_n.z
}

/// The increment a vehicle at `state` measures over `dt_s` ending at `t_ns` when it turns at
/// `turn_rate_rad_per_s` about the local vertical with its tilt and body-frame velocity held:
/// ω_ib^n = ω_ie + ω_en + r U, and f^n = r U × v (the velocity turning with the body) +
/// (2ω_ie + ω_en) × v − g, both in body axes.
pub(crate) fn synthetic_increment(
    state: &NavState,
    turn_rate_rad_per_s: f64,
    t_ns: u64,
    dt_s: f64,
) -> Increment {
    let c_bn = state.q_nb.to_rotation_matrix().into_inner().transpose();
    let w_ie = omega_ie_enu(state.pos.lat_rad);
    let w_en = omega_en_enu(&state.pos, &state.vel_enu);
    let up = Vector3::z() * turn_rate_rad_per_s;
    let w_ib_n = w_ie + w_en + up;
    let v = state.vel_enu;
    let f_n = up.cross(&v) + (2.0 * w_ie + w_en).cross(&v)
        - gravity_enu(state.pos.lat_rad, state.pos.height_m);
    Increment {
        t_ns,
        dt_s,
        dtheta: c_bn * w_ib_n * dt_s,
        dv: c_bn * f_n * dt_s,
    }
}

impl GapBridge {
    /// True while a gap is being bridged.
    pub(crate) fn is_open(&self) -> bool {
        self.open_since_ns.is_some()
    }

    /// Closing a gap that ends at `end_ns` (the first increment after it starts there) and was
    /// bridged so far, from its start to the state's time, at the held mean rate r0 (LDV
    /// instants inside it): over the whole gap the rate runs linearly from r0 to `r1`, the
    /// rate that increment measured, so the stretch already bridged missed heading
    /// ∫ (r1 − r0)(t − since)/T dt = (r1 − r0) D²/(2T) (D bridged of T) and, with the
    /// velocity turning with it, the sideways displacement ∫ v (r1 − r0) t²/(2T) dt =
    /// (U × v)(r1 − r0) D³/(6T). Both are turned in now (heading about the vertical, the
    /// body-fixed velocity with it, the position moved sideways); returns the rate at the
    /// state's time on that line, where the rest of the gap starts (the gap closes with the
    /// increment that follows, so the turn-in is made once). A curve's exit inside a
    /// gap (yaw rate falling from 0.03 rad/s to 0 over 1.5 s) otherwise leaves the whole
    /// held rate's heading, 2.6° — the live kill-loop's heading step on the smoke drive.
    /// No-op without an open gap or when nothing of it was bridged.
    pub(crate) fn turn_in_missed(&mut self, mech: &mut Mechanization, r1: f64, end_ns: u64) -> f64 {
        let r0 = self.turn_rate_rad_per_s;
        let t0 = mech.state().t_ns;
        let Some(since) = self.open_since_ns.filter(|&s| t0 > s) else {
            return r0;
        };
        let done_s = (t0 - since) as f64 * NS;
        let total_s = (end_ns.max(t0) - since) as f64 * NS;
        let dr = r1 - r0;
        let missed = dr * done_s * done_s / (2.0 * total_s);
        let st = mech.state_mut();
        let sideways = Vector3::z().cross(&st.vel_enu) * (dr * done_s.powi(3) / (6.0 * total_s));
        let (rm, rn) = radii(st.pos.lat_rad);
        let h = st.pos.height_m;
        st.pos.lat_rad += sideways.y / (rm + h);
        st.pos.lon_rad += sideways.x / ((rn + h) * st.pos.lat_rad.cos());
        let turn = nalgebra::UnitQuaternion::from_axis_angle(&Vector3::z_axis(), missed);
        st.q_nb = turn * st.q_nb;
        st.vel_enu = turn * st.vel_enu;
        r0 + dr * done_s / total_s
    }

    /// `IMU_GAP` while a gap is open and until [`IMU_GAP_FLAG_NS`] after it closed.
    pub(crate) fn health(&self, t_ns: u64) -> u32 {
        if self.is_open() || t_ns < self.flag_until_ns {
            nav_health::IMU_GAP
        } else {
            0
        }
    }

    /// After a real increment was integrated (mechanization at its end): closes an open gap
    /// and follows the mean turn rate.
    pub(crate) fn after_increment(&mut self, mech: &Mechanization, dt_s: f64) {
        let st = mech.state();
        if self.open_since_ns.take().is_some() {
            self.flag_until_ns = st.t_ns + IMU_GAP_FLAG_NS;
        }
        let r = turn_rate_with(
            st,
            &mech.angular_rate_b(),
            &mech.lat_trig_at(st.pos.lat_rad),
        );
        let a = (dt_s / TURN_RATE_MEAN_S).min(1.0);
        self.turn_rate_rad_per_s += a * (r - self.turn_rate_rad_per_s);
    }

    /// Carries the navigation state from its time to `t_ns` across an IMU gap in synthetic
    /// increments of `step_ns` (the nominal interval) through the mechanization and the
    /// filter's propagation, then adds the unknown motion over the stretch to P. `end_rate`:
    /// the turn rate at `t_ns` when known (the first increment after the gap is in), which
    /// the turn rate then follows linearly from the mean before the gap; without it the mean
    /// is held. The gap stays open until [`GapBridge::after_increment`]; no-op when `t_ns` is
    /// not ahead of the state.
    pub(crate) fn bridge_to<const S: usize>(
        &mut self,
        mech: &mut Mechanization,
        kf: &mut ErrorStateKf<S>,
        t_ns: u64,
        step_ns: u64,
        end_rate: Option<f64>,
    ) -> Result<(), FilterError> {
        let t0 = mech.state().t_ns;
        if t_ns <= t0 {
            return Ok(());
        }
        if self.open_since_ns.is_none() {
            let v = mech.state().vel_enu;
            let vh = v.x.hypot(v.y);
            self.grade = if vh > 1.0 { v.z / vh } else { 0.0 };
            self.grade_told_ns = t0;
        }
        let since = *self.open_since_ns.get_or_insert(t0);
        // The two-sample coning and sculling terms and the acceleration extrapolation must
        // not mix real and synthetic increments.
        mech.reset_history();
        let mut r0 = self.turn_rate_rad_per_s;
        if let Some(r1) = end_rate {
            r0 = self.turn_in_missed(mech, r1, t_ns);
        }
        let span = (t_ns - t0) as f64;
        let step_ns = step_ns.max(1);
        let mut t = t0;
        while t < t_ns {
            let next = (t + step_ns).min(t_ns);
            let dt_s = (next - t) as f64 * NS;
            let r = end_rate.map_or(r0, |r1| {
                r0 + (r1 - r0) * (0.5 * (t + next) as f64 - t0 as f64) / span
            });
            let inc = synthetic_increment(mech.state(), r, next, dt_s);
            mech.update(&inc)
                .map_err(|e| FilterError::Config(format!("bridging an IMU gap: {e}")))?;
            let st = *mech.state();
            let c_nb = st.q_nb.to_rotation_matrix().into_inner();
            kf.accumulate(&st, &c_nb, &mech.specific_force_n(), dt_s)?;
            t = next;
        }
        if let Some(r1) = end_rate {
            self.turn_rate_rad_per_s = r1;
        }
        mech.reset_history();
        kf.flush();
        let mut p = *kf.p();
        let st = mech.state();
        add_gap_motion_noise(
            &mut p,
            &st.pos,
            &st.vel_enu,
            (t0 - since) as f64 * NS,
            (t_ns - since) as f64 * NS,
        );
        kf.set_p(&p);
        if end_rate.is_some() || t_ns >= self.grade_told_ns + GRADE_HOLD_INTERVAL_NS {
            self.hold_grade(mech.state(), kf, (t_ns - since) as f64 * NS)?;
            self.grade_told_ns = t_ns;
        }
        Ok(())
    }

    /// Tells the filter that the vehicle still drives along the road's line, `e_s` into the
    /// gap: the vertical velocity is the grade at the gap's start times the horizontal speed,
    /// within the heave and the grade's change over `e_s`. Without it the held tilt is
    /// unchecked: the body pitches on its suspension about the road (the truth's
    /// θ = grade + body pitch), the LDV's body-frame velocity (eq 27; beam level, eq 1–7)
    /// sees that pitch as a vertical velocity component of u δθ, and with the velocity's
    /// variance grown by the gap's unknown acceleration the filter put it into the velocity
    /// rather than the pitch: the pitch came out of a gap 0.4–0.7° off. A measurement of the
    /// nav-frame vertical velocity next to the LDV's body-frame one separates the two. Not
    /// applied (left to the gate) where the grade does change faster.
    fn hold_grade<const S: usize>(
        &self,
        st: &NavState,
        kf: &mut ErrorStateKf<S>,
        e_s: f64,
    ) -> Result<(), FilterError> {
        let v = st.vel_enu;
        let vh = v.x.hypot(v.y);
        let mut h = SMatrix::<f64, 1, S>::zeros();
        h[idx::VEL + 2] = 1.0;
        if vh > 1e-3 {
            h[idx::VEL] = -self.grade * v.x / vh;
            h[idx::VEL + 1] = -self.grade * v.y / vh;
        }
        let z = SVector::<f64, 1>::new(v.z - self.grade * vh);
        let var = HEAVE_SIGMA_M_PER_S.powi(2) + (vh * GRADE_RATE_SIGMA_PER_S * e_s).powi(2);
        let r = SMatrix::<f64, 1, 1>::new(var);
        kf.update(&z, &h, &r, ldvnav_nav::kf::Gate::p999(1).as_ref())?;
        Ok(())
    }
}

/// Adds the unknown motion of the stretch from `e0_s` to `e1_s` after a gap's start to the
/// covariance `p` (attitude and velocity ENU, geodetic position at `pos`, velocity
/// `vel_enu`):
///
/// - attitude: heading σ ½ [`TURN_ACCEL_SIGMA_RAD_PER_S2`] e² and tilt σ
///   [`TILT_RATE_SIGMA_RAD_PER_S`] e (at most [`TILT_SIGMA_MAX_RAD`], then the random walk of
///   [`TILT_CORRELATION_S`]) at e seconds into the gap: nothing inside it measures them. The velocity error carries the same rotation:
///   held in the body frame, the velocity turns with an attitude error φ, δv = v × φ (with
///   Ĉ = (I − [φ×]) C, `kf::correct_state`). Added independently, the zero lateral velocity
///   the LDV reports inside a gap would read as a heading measurement.
/// - velocity: [`ACCEL_SIGMA_M_PER_S2`] over this stretch (the LDV measures the velocity
///   between stretches), position by that acceleration's ½ a dt².
pub(crate) fn add_gap_motion_noise<const S: usize>(
    p: &mut SMatrix<f64, S, S>,
    pos: &Geodetic,
    vel_enu: &Vector3<f64>,
    e0_s: f64,
    e1_s: f64,
) {
    let dt = (e1_s - e0_s).max(0.0);
    let tilt = |e: f64| {
        (TILT_RATE_SIGMA_RAD_PER_S * e)
            .min(TILT_SIGMA_MAX_RAD)
            .powi(2)
            .max(TILT_RATE_SIGMA_RAD_PER_S.powi(2) * TILT_CORRELATION_S * e)
    };
    let heading = |e: f64| (0.5 * TURN_ACCEL_SIGMA_RAD_PER_S2 * e * e).powi(2);
    let q_tilt = tilt(e1_s) - tilt(e0_s);
    let q_att =
        Matrix3::from_diagonal(&Vector3::new(q_tilt, q_tilt, heading(e1_s) - heading(e0_s)));
    let j = vel_enu.cross_matrix();
    let blocks = [
        (idx::ATT, idx::ATT, q_att),
        (idx::VEL, idx::ATT, j * q_att),
        (idx::ATT, idx::VEL, q_att * j.transpose()),
        (idx::VEL, idx::VEL, j * q_att * j.transpose()),
    ];
    for (r, c, b) in blocks {
        let mut v = p.fixed_view_mut::<3, 3>(r, c);
        v += b;
    }
    let var_v = ACCEL_SIGMA_M_PER_S2.powi(2) * dt * dt.max(ACCEL_CORRELATION_S);
    for k in 0..3 {
        p[(idx::VEL + k, idx::VEL + k)] += var_v;
    }
    let sp = 0.5 * ACCEL_SIGMA_M_PER_S2 * dt * dt;
    let (rm, rn) = radii(pos.lat_rad);
    let h = pos.height_m;
    p[(idx::LAT, idx::LAT)] += (sp / (rm + h)).powi(2);
    p[(idx::LON, idx::LON)] += (sp / ((rn + h) * pos.lat_rad.cos())).powi(2);
    p[(idx::HGT, idx::HGT)] += sp * sp;
}

/// True when an LDV measurement at `t_ns` lies inside an IMU gap after the state at
/// `state_ns` (the IMU's nominal interval `period_ns`): more than [`GAP_AHEAD_INTERVALS`]
/// ahead, or ahead at all once a gap is `open`.
pub(crate) fn gap_ahead(state_ns: u64, t_ns: u64, period_ns: u64, open: bool) -> bool {
    let ahead = t_ns.saturating_sub(state_ns);
    ahead as f64 > GAP_AHEAD_INTERVALS * period_ns as f64 || (open && ahead > 0)
}

/// The time missing before an increment starting at `start_ns` after a state at `state_ns`
/// [ns], when it is a gap (beyond [`IMU_GAP_INTERVALS`] of `period_ns`); else 0.
pub(crate) fn missing_before(state_ns: u64, start_ns: u64, period_ns: u64) -> u64 {
    let missing = start_ns.saturating_sub(state_ns);
    if missing as f64 > IMU_GAP_INTERVALS * period_ns as f64 {
        missing
    } else {
        0
    }
}

/// The IMU gaps of a recorded stream in time order by the rule every consumer applies
/// ([`IMU_GAP_INTERVALS`] of the nominal interval of `rate_hz`): (count, total [ns]).
pub fn stream_gaps(imu: &[ImuIncrement], rate_hz: f64) -> (u64, u64) {
    let period_ns = (1e9 / rate_hz).round() as u64;
    let mut n = 0;
    let mut total = 0;
    for w in imu.windows(2) {
        let m = missing_before(
            w[0].t_ns,
            w[1].t_ns.saturating_sub(w[1].interval_ns),
            period_ns,
        );
        if m > 0 {
            n += 1;
            total += m;
        }
    }
    (n, total)
}

/// What a navigator does with an increment (a whole one or a pacer's part, `s` and `inc`)
/// after the state at `mech`: `None` when it ends at or before the state (a state bridged past
/// it); otherwise the increment to integrate — after bridging an IMU gap up to its start
/// (closed with the turn rate the increment measured, bias-corrected by `kf`), or only its
/// share after the state when a bridged state lies inside its interval.
pub(crate) fn prepare_increment<const S: usize>(
    gap: &mut GapBridge,
    mech: &mut Mechanization,
    kf: &mut ErrorStateKf<S>,
    s: &ImuIncrement,
    inc: &Increment,
    period_ns: u64,
) -> Result<Option<Increment>, FilterError> {
    let t0 = mech.state().t_ns;
    if s.t_ns <= t0 {
        return Ok(None);
    }
    let start = s.t_ns.saturating_sub(s.interval_ns);
    let w_after = kf.compensated_rate(&(inc.dtheta / inc.dt_s));
    if missing_before(t0, start, period_ns) > 0 || (gap.is_open() && start > t0) {
        let r1 = turn_rate(mech.state(), &w_after);
        gap.bridge_to(mech, kf, start, period_ns, Some(r1))?;
        return Ok(Some(*inc));
    }
    if gap.is_open() {
        // The state was bridged to an LDV instant at or past the increment's start: the gap
        // ends here, and what the held rate missed is turned in before the increment.
        let r1 = turn_rate(mech.state(), &w_after);
        gap.turn_in_missed(mech, r1, start);
        gap.turn_rate_rad_per_s = r1;
    }
    if gap.is_open() && start < t0 {
        // The linear share after the state, as the pacer splits an interval.
        let share = (s.t_ns - t0) as f64 / (s.t_ns - start) as f64;
        return Ok(Some(Increment {
            dt_s: (s.t_ns - t0) as f64 * NS,
            dtheta: inc.dtheta * share,
            dv: inc.dv * share,
            ..*inc
        }));
    }
    Ok(Some(*inc))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{CalibrationFile, PAPER_2018_SENSORS, SensorFile};
    use crate::kf_config;
    use crate::{FusionConfig, Mode, Outputs};
    use crate::{NavHalf, SampleSink};
    use ldvnav_nav::kf::Kf;
    use ldvnav_nav::ldv::Beam;
    use ldvnav_samples::{
        AlignmentSolution, FilterStatus, LdvDoppler, NavSolution, align_phase, filter_decision,
        imu_status, ldv_status,
    };
    use nalgebra::UnitQuaternion;

    const MS: u64 = 1_000_000;
    const IMU_NS: u64 = 5 * MS;

    fn start() -> Geodetic {
        Geodetic::from_deg(28.2, 112.9, 50.0)
    }

    fn config(mode: Mode) -> FusionConfig {
        let sheet = SensorFile::parse_str("paper-2018.toml", PAPER_2018_SENSORS).unwrap();
        sheet.to_config(mode, start(), &CalibrationFile::default())
    }

    fn level_state(v_north: f64) -> NavState {
        NavState {
            t_ns: 0,
            pos: start(),
            vel_enu: Vector3::new(0.0, v_north, 0.0),
            q_nb: UnitQuaternion::identity(),
        }
    }

    /// A drive made of the increments the bridge's own motion model gives (body ≡ ENU at the
    /// start, heading north, level): `turn_rad_per_s` about the vertical and `accel(t)` along
    /// the body's forward axis, integrated by a reference mechanization. The navigator sees
    /// the increments; the LDV sees the reference's body velocity at the LDV point.
    struct Drive {
        imu: Vec<ImuIncrement>,
        truth: Vec<NavState>,
    }

    fn drive_of(n: u64, turn_rad_per_s: f64, accel: impl Fn(f64) -> f64) -> Drive {
        drive_turning(n, |_| turn_rad_per_s, accel)
    }

    /// [`drive_of`] with the turn rate a function of time [s] (held over each increment at
    /// its midpoint).
    fn drive_turning(n: u64, turn: impl Fn(f64) -> f64, accel: impl Fn(f64) -> f64) -> Drive {
        let mut mech = Mechanization::new(level_state(10.0));
        let mut imu = Vec::new();
        let mut truth = vec![*mech.state()];
        for k in 1..=n {
            let st = *mech.state();
            let dt = IMU_NS as f64 * NS;
            let mid_s = (k * IMU_NS) as f64 * NS - 0.5 * dt;
            let mut inc = synthetic_increment(&st, turn(mid_s), k * IMU_NS, dt);
            let fwd = st.q_nb * Vector3::y();
            let c_bn = st.q_nb.to_rotation_matrix().into_inner().transpose();
            inc.dv += c_bn * fwd * accel((k * IMU_NS) as f64 * NS - 0.5 * dt) * dt;
            mech.update(&inc).unwrap();
            truth.push(*mech.state());
            imu.push(ImuIncrement {
                t_ns: k * IMU_NS,
                seq: k,
                interval_ns: IMU_NS,
                dtheta_rad: inc.dtheta.into(),
                dv_m_per_s: inc.dv.into(),
                status: imu_status::GYRO_VALID | imu_status::ACCEL_VALID,
                reserved: 0,
            });
        }
        Drive { imu, truth }
    }

    /// The LDV sample at IMU epoch `k` (100 Hz: even k) of the reference state there.
    fn ldv(cfg: &FusionConfig, d: &Drive, k: u64, turn_rad_per_s: f64) -> LdvDoppler {
        let st = &d.truth[k as usize];
        let c_bn = st.q_nb.to_rotation_matrix().into_inner().transpose();
        let w_nb = Vector3::z() * turn_rad_per_s;
        let v_point = c_bn * st.vel_enu + w_nb.cross(&cfg.ldv.lever_arm_b);
        let c_bl = ldvnav_nav::ldv::mounting_dcm(&cfg.ldv.mounting);
        let v_l = c_bl.transpose() * v_point;
        let g = &cfg.ldv.geometry;
        // A dither of 2e-5 (a twentieth of the beams' noise): a tracker repeating its
        // frequency exactly is a frozen one to the beam-level filter's fault detection.
        let dither = |phase: f64| 1.0 + 2e-5 * (k as f64 * 0.7 + phase).sin();
        LdvDoppler {
            t_ns: k * IMU_NS,
            seq: k / 2,
            doppler_fwd_hz: g.doppler_hz(Beam::Forward, &v_l) * dither(0.0),
            doppler_bwd_hz: g.doppler_hz(Beam::Backward, &v_l) * dither(1.0),
            status: ldv_status::BOTH_VALID,
            reserved: 0,
        }
    }

    fn hand_over() -> AlignmentSolution {
        let p = start();
        AlignmentSolution {
            t_ns: 0,
            q_nb: [1.0, 0.0, 0.0, 0.0],
            lat_rad: p.lat_rad,
            lon_rad: p.lon_rad,
            height_m: p.height_m,
            vel_enu_m_per_s: [0.0, 10.0, 0.0],
            att_std_rad: [1e-4, 1e-4, 1e-4],
            phase: align_phase::COMPLETE,
            ..Default::default()
        }
    }

    struct Run {
        nav: Vec<NavSolution>,
        status: Vec<FilterStatus>,
        counters: crate::Counters,
    }

    /// Navigates `d` from a perfect hand-over at 0 without the IMU increments ending in
    /// `imu_lost` and the LDV samples in `ldv_lost` (both (from, to] [ns]).
    fn navigate(
        mode: Mode,
        d: &Drive,
        turn: f64,
        imu_lost: (u64, u64),
        ldv_lost: (u64, u64),
    ) -> Run {
        navigate_turning(mode, d, |_| turn, imu_lost, ldv_lost)
    }

    /// [`navigate`] of a drive turning at `turn(t)` (the LDV's lever-arm rate).
    fn navigate_turning(
        mode: Mode,
        d: &Drive,
        turn: impl Fn(f64) -> f64,
        imu_lost: (u64, u64),
        ldv_lost: (u64, u64),
    ) -> Run {
        let cfg = config(mode);
        let mut nav = NavHalf::new(cfg, false).unwrap();
        let mut out = Outputs::default();
        nav.start_with(&[hand_over()], &mut out, &mut Vec::new())
            .unwrap();
        let mut run = Run {
            nav: Vec::new(),
            status: Vec::new(),
            counters: Default::default(),
        };
        let inside = |t: u64, (a, b): (u64, u64)| t > a && t <= b;
        for s in &d.imu {
            out.clear();
            let k = s.seq;
            if !inside(s.t_ns, imu_lost) {
                nav.push_imu(s, &mut out).unwrap();
            }
            if k % 2 == 0 && !inside(s.t_ns, ldv_lost) {
                let t_s = s.t_ns as f64 * NS;
                nav.push_ldv(&ldv(&cfg, d, k, turn(t_s)), &mut out).unwrap();
            }
            run.nav.extend_from_slice(&out.nav);
            run.status.extend_from_slice(&out.status);
        }
        run.counters = nav.counters();
        run
    }

    /// Horizontal position error of a solution against the drive's reference state [m].
    fn error_m(d: &Drive, n: &NavSolution) -> f64 {
        let t = &d.truth[(n.t_ns / IMU_NS) as usize];
        let (rm, rn) = radii(t.pos.lat_rad);
        let dn = (n.lat_rad - t.pos.lat_rad) * (rm + t.pos.height_m);
        let de = (n.lon_rad - t.pos.lon_rad) * (rn + t.pos.height_m) * t.pos.lat_rad.cos();
        dn.hypot(de)
    }

    fn worst(d: &Drive, r: &Run) -> f64 {
        r.nav.iter().map(|n| error_m(d, n)).fold(0.0, f64::max)
    }

    /// Braking at 2 m/s² from 10.5 s to 13 s on a straight road.
    fn braking(t: f64) -> f64 {
        if (10.5..13.0).contains(&t) { -2.0 } else { 0.0 }
    }

    /// A 2 s IMU gap (a killed producer: the LDV goes on) with the braking starting inside
    /// it, for the velocity and the beam-level navigator: bridged, not integrated as one
    /// increment (that would leave the position 20 m behind); the position stays within what
    /// LDV dead reckoning makes of noise-free samples (10 ms of held velocity between LDV
    /// epochs at 2 m/s² is 2 cm/s: under 4 cm over the gap); the solutions go on at the LDV
    /// epochs inside the gap, flagged IMU_GAP and never LDV_AIDING; the flag holds 2 s after
    /// the gap and clears; the filter status inside carries filter_decision::IMU_GAP; the gap
    /// is counted once, with its length.
    #[test]
    fn a_gap_is_bridged_on_the_ldv_and_flagged() {
        let d = drive_of(4000, 0.0, braking);
        let gap = (10_200 * MS, 12_200 * MS);
        for mode in [Mode::Ldv2d, Mode::LdvBeam] {
            let clean = navigate(mode, &d, 0.0, (0, 0), (0, 0));
            let bridged = navigate(mode, &d, 0.0, gap, (0, 0));
            let (w_clean, w_gap) = (worst(&d, &clean), worst(&d, &bridged));
            eprintln!("{mode:?}: max error {w_clean:.4} m without the gap, {w_gap:.4} m with");
            assert!(w_clean < 0.01, "{mode:?}: {w_clean}");
            assert!(w_gap < 0.04, "{mode:?}: {w_gap} m");
            let inside: Vec<&NavSolution> = bridged
                .nav
                .iter()
                .filter(|n| n.t_ns > gap.0 && n.t_ns <= gap.1)
                .collect();
            // One per LDV epoch of the gap (200 in 2 s).
            assert_eq!(inside.len(), 200, "{mode:?}");
            let flag = nav_health::IMU_GAP;
            assert!(inside.iter().all(|n| n.health & flag != 0));
            assert!(
                inside
                    .iter()
                    .all(|n| n.health & nav_health::LDV_AIDING == 0)
            );
            let flagged = |t0: u64, t1: u64| {
                bridged
                    .nav
                    .iter()
                    .filter(|n| n.t_ns > t0 && n.t_ns < t1)
                    .all(|n| n.health & flag != 0)
            };
            assert!(
                flagged(gap.1, gap.1 + IMU_GAP_FLAG_NS),
                "{mode:?}: held 2 s"
            );
            let after = gap.1 + IMU_GAP_FLAG_NS + IMU_NS;
            assert!(
                bridged
                    .nav
                    .iter()
                    .filter(|n| n.t_ns > after)
                    .all(|n| n.health & flag == 0 && n.health & nav_health::LDV_AIDING != 0),
                "{mode:?}: cleared, aiding again"
            );
            assert!(clean.nav.iter().all(|n| n.health & flag == 0));
            let st_gap = bridged
                .status
                .iter()
                .filter(|s| s.t_ns > gap.0 && s.t_ns <= gap.1);
            assert!(st_gap.clone().count() >= 190, "{mode:?}");
            assert!(
                st_gap
                    .clone()
                    .all(|s| s.decisions & filter_decision::IMU_GAP != 0)
            );
            assert!(
                clean
                    .status
                    .iter()
                    .all(|s| s.decisions & filter_decision::IMU_GAP == 0)
            );
            assert_eq!(bridged.counters.imu_gaps, 1, "{mode:?}");
            assert_eq!(bridged.counters.imu_gap_ns, 2_000 * MS, "{mode:?}");
            assert_eq!(clean.counters.imu_gaps, 0);
        }
    }

    /// A lost recording chunk on a curve: IMU and LDV both missing for 1 s while the car turns
    /// at 0.1 rad/s (5.7°/s) at 10 m/s. Held at the last attitude the heading would end
    /// 0.1 rad off and the track drift sideways at 1 m/s; bridged with the turn rate either
    /// side of the gap — the motion this drive makes is the bridge's model, so what is left
    /// is the filter's own estimate noise — it ends within 1e-6 rad, and the position within
    /// 5 mm of the truth (against 0.5 m after one second at the held heading).
    #[test]
    fn a_lost_chunk_on_a_curve_is_bridged_with_the_turn_rate() {
        let turn = 0.1;
        let d = drive_of(4000, turn, |_| 0.0);
        let gap = (10_000 * MS, 11_000 * MS);
        for mode in [Mode::Ldv2d, Mode::LdvBeam] {
            let clean = navigate(mode, &d, turn, (0, 0), (0, 0));
            let bridged = navigate(mode, &d, turn, gap, gap);
            let (w_clean, w_gap) = (worst(&d, &clean), worst(&d, &bridged));
            let heading_after = |r: &Run| {
                let n = r.nav.iter().find(|n| n.t_ns == gap.1 + IMU_NS).unwrap();
                let t = &d.truth[(n.t_ns / IMU_NS) as usize];
                (UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                    n.q_nb[0], n.q_nb[1], n.q_nb[2], n.q_nb[3],
                )) * t.q_nb.inverse())
                .angle()
            };
            let (h_clean, h_gap) = (heading_after(&clean), heading_after(&bridged));
            eprintln!(
                "{mode:?}: max error {w_clean:.4} m / {w_gap:.4} m; attitude error after the \
                 gap {h_clean:.2e} / {h_gap:.2e} rad"
            );
            assert!(w_clean < 0.01, "{mode:?}: {w_clean}");
            assert!(w_gap < 0.005, "{mode:?}: {w_gap} m");
            assert!(h_gap < 1e-6, "{mode:?}: {h_gap} rad");
            assert_eq!(bridged.counters.imu_gaps, 1, "{mode:?}");
        }
    }

    /// A curve's exit inside an IMU gap with the LDV on (a killed producer): the turn rate
    /// falls linearly from 0.05 rad/s to 0 over the 1.5 s gap. The bridge holds the rate
    /// before the gap while it publishes the LDV instants inside it, and the last of them lies
    /// at the first increment's start; at the close the heading the held rate missed,
    /// ½ (r1 − r0) T = −0.0375 rad, and its sideways displacement ((r1 − r0) v T²/6 = 0.19 m)
    /// are turned in — the linear ramp is this drive's motion, so after the gap the attitude
    /// is within 1e-4 rad of the truth (0.0375 rad without the turn-in) and the position
    /// within 5 cm.
    #[test]
    fn a_curve_exit_inside_a_gap_is_turned_in_at_the_close() {
        let turn = |t: f64| 0.05 * ((11.5 - t) / 1.5).clamp(0.0, 1.0);
        let d = drive_turning(4000, turn, |_| 0.0);
        let gap = (10_000 * MS, 11_500 * MS);
        for mode in [Mode::Ldv2d, Mode::LdvBeam] {
            let bridged = navigate_turning(mode, &d, turn, gap, (0, 0));
            let n = bridged
                .nav
                .iter()
                .find(|n| n.t_ns == gap.1 + IMU_NS)
                .unwrap();
            let t = &d.truth[(n.t_ns / IMU_NS) as usize];
            let att = (UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                n.q_nb[0], n.q_nb[1], n.q_nb[2], n.q_nb[3],
            )) * t.q_nb.inverse())
            .angle();
            let e = error_m(&d, n);
            eprintln!("{mode:?}: after the gap attitude error {att:.2e} rad, position {e:.4} m");
            assert!(att < 1e-4, "{mode:?}: {att} rad");
            assert!(e < 0.05, "{mode:?}: {e} m");
            assert_eq!(bridged.counters.imu_gaps, 1, "{mode:?}");
        }
    }

    /// The covariance a bridged gap of N increments (no LDV inside) leaves: the heading
    /// variance grows by the filter's angle random walk and gyro-bias prior over T plus the
    /// unknown yaw acceleration's (½ σ_α T²)², the north velocity variance by the VRW plus
    /// the unknown acceleration's σ² T² (T ≥ its correlation time), the position σ by at
    /// least its ½ σ T²; and one stretch of T gives the same attitude covariance as the same
    /// gap bridged in ten stretches (LDV epochs without a measurement), so the growth depends
    /// on the gap's length only (the pitch within the held grade's few more updates).
    #[test]
    fn bridged_covariance_grows_with_the_gap_length() {
        let cfg = config(Mode::Ldv2d);
        let kfc = kf_config(&cfg);
        for n_inc in [200u64, 600] {
            let t_ns = n_inc * IMU_NS;
            let t = t_ns as f64 * NS;
            let bridged = |pieces: u64| {
                let mut mech = Mechanization::new(level_state(10.0));
                let mut kf = Kf::new(kfc, &start()).unwrap();
                let p0 = *kf.p();
                let mut gb = GapBridge::default();
                for j in 1..=pieces {
                    gb.bridge_to(&mut mech, &mut kf, t_ns * j / pieces, IMU_NS, None)
                        .unwrap();
                }
                assert!(gb.is_open());
                assert_eq!(gb.health(0), nav_health::IMU_GAP);
                (p0, *kf.p(), *mech.state())
            };
            let (p0, p1, st) = bridged(1);
            let arw = kfc.arw_rad_per_sqrt_s.z;
            let bias = p0[(idx::GYRO_BIAS + 2, idx::GYRO_BIAS + 2)];
            let want_h =
                arw * arw * t + bias * t * t + (0.5 * TURN_ACCEL_SIGMA_RAD_PER_S2 * t * t).powi(2);
            let got_h = p1[(idx::ATT + 2, idx::ATT + 2)] - p0[(idx::ATT + 2, idx::ATT + 2)];
            assert!(
                (got_h / want_h - 1.0).abs() < 0.02,
                "{n_inc}: {got_h} vs {want_h}"
            );
            let vrw = kfc.vrw_m_per_s_per_sqrt_s.y;
            let want_v = vrw * vrw * t + (ACCEL_SIGMA_M_PER_S2 * t).powi(2);
            let got_v = p1[(idx::VEL + 1, idx::VEL + 1)] - p0[(idx::VEL + 1, idx::VEL + 1)];
            // The tilt and accelerometer-bias priors couple into the velocity over the gap.
            assert!(
                (got_v / want_v - 1.0).abs() < 0.05,
                "{n_inc}: {got_v} vs {want_v}"
            );
            let (rm, _) = radii(start().lat_rad);
            let sd_north = p1[(idx::LAT, idx::LAT)].sqrt() * (rm + 50.0);
            assert!(sd_north >= 0.5 * ACCEL_SIGMA_M_PER_S2 * t * t, "{sd_north}");
            // Level and due north stay so; the position moved on at the held speed.
            let d = (st.pos.lat_rad - start().lat_rad) * (rm + 50.0);
            assert!((d - 10.0 * t).abs() < 1e-3, "{d}");
            assert!((st.vel_enu.y - 10.0).abs() < 1e-6 && st.q_nb.angle() < 1e-4 * t);
            let (_, p10, _) = bridged(10);
            for k in 1..3 {
                let (a, b) = (p1[(k, k)], p10[(k, k)]);
                assert!((a / b - 1.0).abs() < 1e-3, "{n_inc}, axis {k}: {a} vs {b}");
            }
            // The pitch (about east, driving north) is what the held grade informs, told at
            // most every GRADE_HOLD_INTERVAL_NS: more often in ten stretches, with nothing
            // else measured it takes off little.
            let (a, b) = (p1[(0, 0)], p10[(0, 0)]);
            assert!(
                b <= a * (1.0 + 1e-3) && b >= 0.9 * a,
                "{n_inc}, pitch: {a} vs {b}"
            );
        }
    }

    /// The stream rule `ldvnav run` reports with: one 2 s gap in a drive's increments, none
    /// in the whole stream.
    #[test]
    fn stream_gaps_counts_missing_time() {
        let d = drive_of(4000, 0.0, |_| 0.0);
        let lossy: Vec<ImuIncrement> = d
            .imu
            .iter()
            .filter(|s| !(2041..=2440).contains(&s.seq))
            .copied()
            .collect();
        assert_eq!(stream_gaps(&lossy, 200.0), (1, 2_000 * MS));
        assert_eq!(stream_gaps(&d.imu, 200.0), (0, 0));
        // Jitter of a third of an interval is no gap.
        let mut jittered = d.imu[..10].to_vec();
        jittered[5].t_ns += IMU_NS / 3;
        assert_eq!(stream_gaps(&jittered, 200.0), (0, 0));
    }
}
