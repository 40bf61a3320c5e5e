//! The truth trajectory and the exact inertial increments.
//!
//! Two frames ride on the car. The *vehicle* frame v (= the LDV frame l: the LDV is bolted to
//! the body and defines the car's axes) is what moves along the road: its forward axis is the
//! direction of travel, without side slip. The IMU body frame b is the vehicle frame turned by
//! the fixed mounting, C_b^n = C_v^n C_b^v with C_b^v = (C_l^b)ᵀ, C_l^b =
//! `VehicleParams::ldv_c_lb()`. That is the paper's §1.2.3 premise ("the IMU heading is not the
//! vehicle heading"): with a mounting yaw ψ_m the car drives along the IMU's forward axis turned
//! counter-clockwise by ψ_m, the IMU sees a lateral velocity −v sin ψ_m, and its heading
//! (clockwise from north) exceeds the vehicle's by ψ_m, which eq (29) calibrates.
//!
//! The vehicle's attitude and velocity are closed-form functions of the smooth profile plus the
//! body-motion ODE state:
//! - Euler angles of C_v^n (lib.rs convention R_z(ψ) R_x(θ) R_y(γ)): yaw ψ = ψ₀ + ∫ψ̇ (closed
//!   form), pitch θ = road grade angle + body pitch, roll γ = k_r · u ψ̇ (leaning out of turns).
//! - ENU velocity v^n = R_z(ψ) R_x(θ_g) [0, u, ż]: speed along the road plus body heave along
//!   the road normal (the IMU sits at the pitch centre, so the mounting rotates its axes but
//!   does not move the point the truth describes).
//!
//! The vehicle rate follows from the Euler rates, ω_nv^v = R_yᵀR_xᵀ e_z ψ̇ + R_yᵀ e_x θ̇ + e_y γ̇;
//! the mounting is rigid, so ω_nb^b = C_v^b ω_nv^v. v̇^n comes analytically from u̇, ψ̇, θ̇_g and
//! the ODE's z̈. The strapdown equations then *define* the sensed quantities in the IMU frame:
//!   ω_ib^b = ω_nb^b + C_n^b (ω_ie^n + ω_en^n)
//!   f^b    = C_n^b (v̇^n + (2ω_ie^n + ω_en^n) × v^n − g^n)
//! so a perfect mechanization fed with their integrals reproduces the truth (the IMU's
//! position, velocity and attitude C_b^n), whatever the mounting.
//!
//! Time stepping: nodes every h = T_imu/(2P) (P = 2 Simpson panels per IMU interval by default). The body ODE advances node to node with RK4,
//! geodetic position with RK4 over node pairs (the pair's midpoint node supplies RK4's midpoint
//! velocity), the midpoint position by cubic Hermite interpolation, and Δθ = ∫ω_ib^b dt,
//! Δv = ∫f^b dt by composite Simpson over the nodes of each IMU interval (error O(h⁴)).
//!
//! Two Earth models ([`TruthModel`]). `Default` takes position rates, Earth and transport rate
//! and gravity from `ldvnav_nav::earth`, the functions the filter uses, so the mechanization
//! reproduces the truth to its own round-off. `Independent` uses none of them: the position is
//! integrated in ECEF (RK4 of ṙ^e = C_n^e v^n, the same node scheme), geodetic coordinates and
//! the ENU axes come from the simulator's own [`crate::geodesy`], the transport rate from the
//! rates of change of latitude and longitude of that ECEF track (λ̇ in closed form, L̇ by a
//! central difference along the velocity), gravity from the exact normal field of the level
//! ellipsoid (which also has the north component the filter's model leaves out), and the
//! specific force from the ECEF equation f = r̈^e + 2ω_ie × ṙ^e − g^e. An error shared by the
//! truth and the filter then no longer cancels.

use ldvnav_nav::attitude::{Euler, euler_to_dcm};
use ldvnav_nav::earth::{Geodetic, geodetic_rate, gravity_enu, omega_en_enu, omega_ie_enu};
use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};

use crate::body::{BodyState, axpy, body_at_rest, body_rhs};
use crate::geodesy;
use crate::profile::Route;
use crate::road::RoadProfile;
use crate::scenario::{BodySpec, Scenario};
use crate::sensors::VehicleParams;

/// Which Earth model the truth is computed with (module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TruthModel {
    /// `ldvnav_nav::earth`, as the filter: the mechanization reproduces the truth exactly.
    #[default]
    Default,
    /// The simulator's own geodesy and gravity, integrated in ECEF.
    Independent,
}

/// Truth at one node.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Node {
    pub t_s: f64,
    pub pos: Geodetic,
    /// (L̇, λ̇, ḣ) at this node (reused as the next RK4 step's first stage).
    pub pos_rate: Vector3<f64>,
    pub v_n: Vector3<f64>,
    /// IMU attitude C_b^n = C_v^n C_b^v.
    pub c_bn: Matrix3<f64>,
    /// Vehicle (= LDV frame) attitude C_v^n as Euler angles; the IMU's follows with the mounting.
    pub vehicle_euler: Euler,
    /// IMU body rate relative to the navigation frame, in the IMU frame.
    pub omega_nb_b: Vector3<f64>,
    pub omega_ib_b: Vector3<f64>,
    pub f_b: Vector3<f64>,
    pub distance_m: f64,
    body: BodyState,
    body_rate: BodyState,
    /// ECEF position and velocity (independent model only).
    r_e: Vector3<f64>,
    r_rate: Vector3<f64>,
}

/// q = q_z(ψ) ⊗ q_x(θ) ⊗ q_y(γ), exactly matching `euler_to_dcm` (the half-angle product,
/// not a conversion from the matrix, so the truth quaternion carries no extra rounding).
fn euler_quaternion(e: &Euler) -> UnitQuaternion<f64> {
    let (sz, cz) = (0.5 * e.yaw_rad).sin_cos();
    let (sx, cx) = (0.5 * e.pitch_rad).sin_cos();
    let (sy, cy) = (0.5 * e.roll_rad).sin_cos();
    let qz = Quaternion::new(cz, 0.0, 0.0, sz);
    let qx = Quaternion::new(cx, sx, 0.0, 0.0);
    let qy = Quaternion::new(cy, 0.0, sy, 0.0);
    UnitQuaternion::new_normalize(qz * qx * qy)
}

/// Output of one IMU interval.
pub(crate) struct Interval {
    /// Nodes after the interval start, in time order; the last one is the IMU epoch.
    pub nodes: Vec<Node>,
    pub dtheta: Vector3<f64>,
    pub dv: Vector3<f64>,
}

/// The truth integrator.
pub(crate) struct TruthEngine {
    route: Route,
    road: RoadProfile,
    body: BodySpec,
    half_wb: f64,
    panels: usize,
    model: TruthModel,
    /// C_v^b = C_l^b: vehicle (LDV) axes to IMU axes.
    c_vb: Matrix3<f64>,
    /// C_b^v = (C_l^b)ᵀ, applied to the vehicle attitude to give the IMU's.
    c_bv: Matrix3<f64>,
    /// q_b^v, the quaternion of C_b^v.
    q_bv: UnitQuaternion<f64>,
    node: Node,
}

#[inline]
fn geo_add(p: &Geodetic, d: &Vector3<f64>, a: f64) -> Geodetic {
    Geodetic {
        lat_rad: p.lat_rad + a * d.x,
        lon_rad: p.lon_rad + a * d.y,
        height_m: p.height_m + a * d.z,
    }
}

impl TruthEngine {
    /// The truth of `sc` along `route` over `road`, for the IMU of `vehicle` (only its mounting
    /// matters here: the road and the vehicle's path do not depend on the vehicle draw).
    pub(crate) fn new(
        sc: &Scenario,
        route: Route,
        road: RoadProfile,
        panels: usize,
        vehicle: &VehicleParams,
        model: TruthModel,
    ) -> Self {
        let body = sc.body;
        let c_vb = vehicle.ldv_c_lb();
        let q_bv = euler_quaternion(&vehicle.ldv_mounting()).inverse();
        let half_wb = 0.5 * body.wheelbase_m;
        let a0 = route.speed.eval(0.0).1;
        let b0 = body_at_rest(&body, road.height(half_wb), road.height(-half_wb), a0);
        let mut e = Self {
            route,
            road,
            body,
            half_wb,
            panels: panels.max(1),
            model,
            c_vb,
            c_bv: c_vb.transpose(),
            q_bv,
            node: placeholder_node(sc.start.pos),
        };
        let pos = sc.start.pos;
        let mut n = e.kinematics(0.0, b0);
        n.pos = pos;
        n.pos_rate = geodetic_rate(&pos, &n.v_n);
        if model == TruthModel::Independent {
            n.r_e = geodesy::ecef(pos.lat_rad, pos.lon_rad, pos.height_m);
            n.r_rate = ecef_velocity(&n.r_e, &n.v_n);
        }
        e.finish(&mut n);
        e.node = n;
        e
    }

    pub(crate) fn current(&self) -> &Node {
        &self.node
    }

    pub(crate) fn road(&self) -> &RoadProfile {
        &self.road
    }

    pub(crate) fn route(&self) -> &Route {
        &self.route
    }

    /// The IMU attitude q_b^n = q_v^n ⊗ q_b^v of a node (what the truth reports).
    pub(crate) fn imu_quaternion(&self, n: &Node) -> UnitQuaternion<f64> {
        euler_quaternion(&n.vehicle_euler) * self.q_bv
    }

    /// Body-state derivative at time `t`.
    #[inline]
    fn body_deriv(&self, t: f64, x: &BodyState) -> BodyState {
        let s = self.route.speed.integral(t);
        let a = self.route.speed.eval(t).1;
        body_rhs(
            &self.body,
            x,
            self.road.height(s + self.half_wb),
            self.road.height(s - self.half_wb),
            a,
        )
    }

    /// Attitude, rates, velocity and acceleration at `t` for the body state `x` (position and
    /// the Earth terms are filled in by [`Self::finish`]).
    fn kinematics(&self, t: f64, x: BodyState) -> Node {
        let r = &self.route;
        let (u, ud, _) = r.speed.eval(t);
        let s = r.speed.integral(t);
        let (w, wd, _) = r.yaw_rate.eval(t);
        let yaw = r.yaw0_rad + r.yaw_rate.integral(t);
        let (tg, tg_ds, _) = r.grade.eval(s);
        let tg_d = tg_ds * u;
        let xd = body_rhs(
            &self.body,
            &x,
            self.road.height(s + self.half_wb),
            self.road.height(s - self.half_wb),
            ud,
        );
        let (z_d, z_dd, thb, thb_d) = (x[1], xd[1], x[2], x[3]);
        let k_r = self.body.roll_rad_per_m_per_s2;
        let roll = k_r * u * w;
        let roll_d = k_r * (ud * w + u * wd);
        let euler = Euler {
            pitch_rad: tg + thb,
            roll_rad: roll,
            yaw_rad: yaw,
        };
        let pitch_d = tg_d + thb_d;
        let c_vn = euler_to_dcm(&euler);
        let (sp, cp) = euler.pitch_rad.sin_cos();
        let (sr, cr) = roll.sin_cos();
        // ω_nv^v = R_yᵀ R_xᵀ e_z ψ̇ + R_yᵀ e_x θ̇ + e_y γ̇ (R_xᵀ e_z = [0, sθ, cθ]).
        let omega_nv_v = Vector3::new(
            cr * pitch_d - sr * cp * w,
            sp * w + roll_d,
            sr * pitch_d + cr * cp * w,
        );
        // The IMU is rigidly mounted: same rotation, seen in its own axes.
        let c_bn = c_vn * self.c_bv;
        let omega_nb_b = self.c_vb * omega_nv_v;
        // v^n = P w with P = R_z(ψ) R_x(θ_g), w = [0, u, ż]; v̇^n = P (Ω × w + ẇ) with the path
        // frame's rate Ω = [θ̇_g, sθ_g ψ̇, cθ_g ψ̇].
        let (sy, cy) = yaw.sin_cos();
        let (sg, cg) = tg.sin_cos();
        let p = Matrix3::new(cy, -sy * cg, sy * sg, sy, cy * cg, -cy * sg, 0.0, sg, cg);
        let wv = Vector3::new(0.0, u, z_d);
        let om = Vector3::new(tg_d, sg * w, cg * w);
        let v_n = p * wv;
        let vdot_n = p * (om.cross(&wv) + Vector3::new(0.0, ud, z_dd));
        Node {
            t_s: t,
            pos: self.node.pos,
            pos_rate: Vector3::zeros(),
            v_n,
            c_bn,
            vehicle_euler: euler,
            omega_nb_b,
            omega_ib_b: Vector3::zeros(),
            // f^b is completed in `finish`; keep v̇^n here meanwhile.
            f_b: vdot_n,
            distance_m: s,
            body: x,
            body_rate: xd,
            r_e: self.node.r_e,
            r_rate: Vector3::zeros(),
        }
    }

    /// Adds the Earth terms once the node's position is known.
    #[inline]
    fn finish(&self, n: &mut Node) {
        if self.model == TruthModel::Independent {
            finish_independent(n);
            return;
        }
        let w_ie = omega_ie_enu(n.pos.lat_rad);
        let w_en = omega_en_enu(&n.pos, &n.v_n);
        let c_nb = n.c_bn.transpose();
        n.omega_ib_b = n.omega_nb_b + c_nb * (w_ie + w_en);
        let vdot = n.f_b;
        n.f_b = c_nb
            * (vdot + (2.0 * w_ie + w_en).cross(&n.v_n)
                - gravity_enu(n.pos.lat_rad, n.pos.height_m));
    }

    /// Body state one node step `h` after node `n` (RK4; k1 is the node's stored derivative).
    fn body_step(&self, n: &Node, h: f64) -> BodyState {
        let t = n.t_s;
        let x = &n.body;
        let k1 = n.body_rate;
        let k2 = self.body_deriv(t + 0.5 * h, &axpy(x, 0.5 * h, &k1));
        let k3 = self.body_deriv(t + 0.5 * h, &axpy(x, 0.5 * h, &k2));
        let k4 = self.body_deriv(t + h, &axpy(x, h, &k3));
        let mut o = *x;
        for i in 0..8 {
            o[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
        }
        o
    }

    /// The truth's attitude, velocity and rates at `t_s` (≥ the time of `from`, within the
    /// node step after it), for a sensor sampling between nodes (an LDV on its own clock):
    /// the body state by one RK4 step from `from` — the integrator's own order, so the sample
    /// is as exact as a node — and everything else from the closed-form profile. Position and
    /// the Earth terms are not filled in (`pos` is the engine's current one; `omega_ib_b` and
    /// `f_b` are not the sensed values): no LDV quantity depends on them.
    pub(crate) fn between(&self, from: &Node, t_s: f64) -> Node {
        let x = self.body_step(from, t_s - from.t_s);
        self.kinematics(t_s, x)
    }

    /// Advances one IMU interval ending at `t_end_s`.
    pub(crate) fn advance(&mut self, t_end_s: f64) -> Interval {
        let t_start = self.node.t_s;
        let panels = self.panels;
        let span = t_end_s - t_start;
        let h = span / (2 * panels) as f64;
        let mut nodes = Vec::with_capacity(2 * panels);
        let (mut dtheta, mut dv) = (Vector3::zeros(), Vector3::zeros());
        let mut n0 = self.node;
        for p in 0..panels {
            let tm = t_start + (2 * p + 1) as f64 * h;
            let t1 = if p + 1 == panels {
                t_end_s
            } else {
                t_start + (2 * p + 2) as f64 * h
            };
            let xm = self.body_step(&n0, tm - n0.t_s);
            let mut nm = self.kinematics(tm, xm);
            let x1 = self.body_step(&nm, t1 - tm);
            let mut n1 = self.kinematics(t1, x1);
            match self.model {
                TruthModel::Default => step_geodetic(&n0, &mut nm, &mut n1),
                TruthModel::Independent => step_ecef(&n0, &mut nm, &mut n1),
            }
            self.finish(&mut nm);
            self.finish(&mut n1);
            let hh = t1 - n0.t_s;
            // Simpson over the panel.
            dtheta += hh / 6.0 * (n0.omega_ib_b + 4.0 * nm.omega_ib_b + n1.omega_ib_b);
            dv += hh / 6.0 * (n0.f_b + 4.0 * nm.f_b + n1.f_b);
            nodes.push(nm);
            nodes.push(n1);
            n0 = n1;
        }
        self.node = n0;
        Interval { nodes, dtheta, dv }
    }
}

/// Position over one node pair (default model): RK4 of the geodetic rates over [t0, t1] with
/// the midpoint node's velocity, the midpoint by cubic Hermite interpolation.
fn step_geodetic(n0: &Node, nm: &mut Node, n1: &mut Node) {
    let hh = n1.t_s - n0.t_s;
    let k1 = n0.pos_rate;
    let k2 = geodetic_rate(&geo_add(&n0.pos, &k1, 0.5 * hh), &nm.v_n);
    let k3 = geodetic_rate(&geo_add(&n0.pos, &k2, 0.5 * hh), &nm.v_n);
    let k4 = geodetic_rate(&geo_add(&n0.pos, &k3, hh), &n1.v_n);
    let incr = (k1 + 2.0 * k2 + 2.0 * k3 + k4) / 6.0;
    n1.pos = geo_add(&n0.pos, &incr, hh);
    n1.pos_rate = geodetic_rate(&n1.pos, &n1.v_n);
    // Cubic Hermite midpoint: (p0 + p1)/2 + hh/8 (ṗ0 − ṗ1).
    let mid = 0.5
        * (Vector3::new(n0.pos.lat_rad, n0.pos.lon_rad, n0.pos.height_m)
            + Vector3::new(n1.pos.lat_rad, n1.pos.lon_rad, n1.pos.height_m))
        + hh / 8.0 * (n0.pos_rate - n1.pos_rate);
    nm.pos = Geodetic {
        lat_rad: mid.x,
        lon_rad: mid.y,
        height_m: mid.z,
    };
    nm.pos_rate = geodetic_rate(&nm.pos, &nm.v_n);
}

/// ṙ^e = C_n^e v^n at the ECEF point `r` (the simulator's own ENU axes).
fn ecef_velocity(r: &Vector3<f64>, v_n: &Vector3<f64>) -> Vector3<f64> {
    let (lat, lon, _) = geodesy::geodetic(r);
    geodesy::ecef_to_enu(lat, lon).transpose() * v_n
}

fn geodetic_of(r: &Vector3<f64>) -> Geodetic {
    let (lat_rad, lon_rad, height_m) = geodesy::geodetic(r);
    Geodetic {
        lat_rad,
        lon_rad,
        height_m,
    }
}

/// Position over one node pair (independent model): RK4 of ṙ^e = C_n^e(r) v^n, the midpoint by
/// cubic Hermite interpolation, geodetic coordinates from the simulator's own conversion.
fn step_ecef(n0: &Node, nm: &mut Node, n1: &mut Node) {
    let hh = n1.t_s - n0.t_s;
    let k1 = n0.r_rate;
    let k2 = ecef_velocity(&(n0.r_e + 0.5 * hh * k1), &nm.v_n);
    let k3 = ecef_velocity(&(n0.r_e + 0.5 * hh * k2), &nm.v_n);
    let k4 = ecef_velocity(&(n0.r_e + hh * k3), &n1.v_n);
    n1.r_e = n0.r_e + hh / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4);
    n1.r_rate = ecef_velocity(&n1.r_e, &n1.v_n);
    nm.r_e = 0.5 * (n0.r_e + n1.r_e) + hh / 8.0 * (n0.r_rate - n1.r_rate);
    nm.r_rate = ecef_velocity(&nm.r_e, &nm.v_n);
    n1.pos = geodetic_of(&n1.r_e);
    nm.pos = geodetic_of(&nm.r_e);
}

/// Half length [m] of the central difference that gives L̇: the latitude changes by ~1e-5 rad
/// over it (round-off ~1e-11 of L̇), its curvature along the chord by (50 m / R)² ≈ 6e-11.
const LATITUDE_DIFFERENCE_M: f64 = 50.0;

/// The Earth terms of the independent model (module docs). `n.f_b` holds v̇^n on entry.
fn finish_independent(n: &mut Node) {
    let r = n.r_e;
    let (lat, lon, _) = geodesy::geodetic(&r);
    let c_en = geodesy::ecef_to_enu(lat, lon);
    let r_dot = n.r_rate;
    // Transport rate ω_en^n = [−L̇, λ̇ cos L, λ̇ sin L]: the ENU axes turn with the latitude about
    // east (negatively) and with the longitude about the polar axis.
    let lon_rate = (r.x * r_dot.y - r.y * r_dot.x) / (r.x * r.x + r.y * r.y);
    let speed = r_dot.norm();
    let lat_rate = if speed > 0.0 {
        let d = r_dot * (LATITUDE_DIFFERENCE_M / speed);
        let (lp, _, _) = geodesy::geodetic(&(r + d));
        let (lm, _, _) = geodesy::geodetic(&(r - d));
        (lp - lm) / (2.0 * LATITUDE_DIFFERENCE_M) * speed
    } else {
        0.0
    };
    let w_en = Vector3::new(-lat_rate, lon_rate * lat.cos(), lon_rate * lat.sin());
    let w_ie_e = Vector3::new(0.0, 0.0, geodesy::OMEGA_RAD_PER_S);
    let c_nb = n.c_bn.transpose();
    n.omega_ib_b = n.omega_nb_b + c_nb * (c_en * w_ie_e + w_en);
    // r̈^e = d/dt (C_n^e v^n) = C_n^e (v̇^n + ω_en^n × v^n); f^e = r̈^e + 2 ω_ie^e × ṙ^e − g^e.
    let vdot = n.f_b;
    let r_ddot = c_en.transpose() * (vdot + w_en.cross(&n.v_n));
    let f_e = r_ddot + 2.0 * w_ie_e.cross(&r_dot) - geodesy::normal_gravity(&r);
    n.f_b = c_nb * (c_en * f_e);
}

fn placeholder_node(pos: Geodetic) -> Node {
    Node {
        t_s: 0.0,
        pos,
        pos_rate: Vector3::zeros(),
        v_n: Vector3::zeros(),
        c_bn: Matrix3::identity(),
        vehicle_euler: Euler::default(),
        omega_nb_b: Vector3::zeros(),
        omega_ib_b: Vector3::zeros(),
        f_b: Vector3::zeros(),
        distance_m: 0.0,
        body: [0.0; 8],
        body_rate: [0.0; 8],
        r_e: Vector3::zeros(),
        r_rate: Vector3::zeros(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn engine(panels: usize) -> TruthEngine {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../config/scenarios/smoke.toml"
        );
        let sc = Scenario::load(path).expect("smoke scenario");
        let route = Route::build(&sc).expect("route");
        let half_wb = 0.5 * sc.body.wheelbase_m;
        let mut rng = crate::sensors::noise_rng(7, 5);
        let road = RoadProfile::generate(
            -half_wb - 2.0,
            route.distance_m + half_wb + 2.0,
            |s| route.class_at(s),
            &mut rng,
        );
        TruthEngine::new(
            &sc,
            route,
            road,
            panels,
            &VehicleParams::default(),
            TruthModel::Default,
        )
    }

    /// The truth between two nodes (what an LDV on its own clock samples) is as accurate as
    /// the nodes themselves: against an engine with four times the panels (nodes every
    /// 0.3125 ms instead of 1.25 ms), the instants between the coarse nodes differ by no more
    /// than twice what the coarse nodes themselves differ by (the ODE's step error, RK4 over
    /// the road's piecewise input), and that is far below anything an LDV resolves (µm/s
    /// against the beams' mm/s noise). Checked on the rough class C stretch, at speed.
    #[test]
    fn the_truth_between_nodes_is_as_exact_as_the_nodes() {
        let (mut coarse, mut fine) = (engine(2), engine(8));
        let dt = 0.005;
        // [velocity m/s, rate rad/s, attitude], between nodes and at the coarse nodes.
        let mut between = [0.0_f64; 3];
        let mut at_nodes = [0.0_f64; 3];
        let diff = |a: &Node, b: &Node| {
            [
                (a.v_n - b.v_n).norm(),
                (a.omega_nb_b - b.omega_nb_b).norm(),
                (a.c_bn - b.c_bn).norm(),
            ]
        };
        let worst = |w: &mut [f64; 3], d: [f64; 3]| {
            for k in 0..3 {
                w[k] = w[k].max(d[k]);
            }
        };
        for k in 1..=12_000u32 {
            let t1 = k as f64 * dt;
            let start = *coarse.current();
            let c = coarse.advance(t1);
            let f = fine.advance(t1);
            if t1 < 35.0 {
                continue;
            }
            // 16 fine nodes per interval; every fourth is a coarse node.
            for (i, nf) in f.nodes.iter().enumerate() {
                if i % 4 == 3 {
                    worst(&mut at_nodes, diff(&c.nodes[i / 4], nf));
                    continue;
                }
                let prev = std::iter::once(&start)
                    .chain(c.nodes.iter())
                    .rfind(|n| n.t_s <= nf.t_s)
                    .expect("a node before");
                worst(&mut between, diff(&coarse.between(prev, nf.t_s), nf));
            }
        }
        for k in 0..3 {
            assert!(
                between[k] <= 2.0 * at_nodes[k] + 1e-12,
                "quantity {k}: between nodes {:e}, at nodes {:e}",
                between[k],
                at_nodes[k]
            );
        }
        assert!(at_nodes[0] > 0.0 && at_nodes[0] < 1e-6, "{at_nodes:?}");
    }
}
