//! The streaming simulator: one iterator of time-ordered samples.

use std::collections::VecDeque;

use ldvnav_samples::{
    GpsFix, ImuIncrement, LdvDoppler, TruthState, gps_status, imu_status, ldv_status,
};
use thiserror::Error;

use crate::profile::{Route, RouteSummary};
use crate::road::{RoadHead, RoadProfile};
use crate::scenario::{Endless, LdvClock, Scenario, ScenarioError, SegmentKind, Start};
use crate::sensors::{GpsModel, ImuModel, LdvModel, VehicleParams, gauss, noise_rng, stream};
use crate::truth::{Node, TruthEngine, TruthModel};

/// Simpson panels per IMU interval (nodes every T_imu/4). One panel leaves a systematic
/// 0.27 m horizontal drift in the perfect-sensor replica mechanization; two bring it to the
/// mechanization's own level (7 mm), four change nothing further.
pub const DEFAULT_PANELS: usize = 2;

/// How the truth is computed: the Earth model and the quadrature's node spacing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TruthOptions {
    /// Earth model (the default shares `ldvnav_nav::earth` with the filter).
    pub model: TruthModel,
    /// Simpson panels per IMU interval (nodes every T_imu / (2 · panels)), ≥ 1.
    pub panels: usize,
}

impl Default for TruthOptions {
    fn default() -> Self {
        Self {
            model: TruthModel::Default,
            panels: DEFAULT_PANELS,
        }
    }
}

/// Seeds and switches of one run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SimOptions {
    /// Per-run randomness: sensor noise, GPS errors, dropouts, road surface.
    pub noise_seed: u64,
    /// Per-vehicle randomness: biases, scale factors, non-orthogonality, mounting, beam scale.
    pub vehicle_seed: u64,
    /// Every sensor error off (the truth, road and body motion are unchanged).
    pub perfect: bool,
}

/// Why a simulator could not be built.
#[derive(Debug, Error)]
pub enum SimError {
    /// The scenario is invalid.
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
}

/// One simulator output, in time order.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SimSample {
    /// Ground truth at an IMU epoch (and at t = 0).
    Truth(TruthState),
    /// IMU increments over the interval ending at `t_ns`.
    Imu(ImuIncrement),
    /// LDV beam frequencies.
    Ldv(LdvDoppler),
    /// GPS fix.
    Gps(GpsFix),
}

impl SimSample {
    /// Sensor time [ns].
    pub fn t_ns(&self) -> u64 {
        match self {
            SimSample::Truth(s) => s.t_ns,
            SimSample::Imu(s) => s.t_ns,
            SimSample::Ldv(s) => s.t_ns,
            SimSample::Gps(s) => s.t_ns,
        }
    }
}

/// Per-stream sample counts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StreamCounts {
    /// Truth states.
    pub truth: u64,
    /// IMU increments.
    pub imu: u64,
    /// LDV samples.
    pub ldv: u64,
    /// GPS fixes.
    pub gps: u64,
}

/// The simulator. Iterate it to get every sample of the scenario in time order; within one
/// timestamp the order is Truth, Imu, Ldv, Gps.
pub struct Simulator {
    engine: TruthEngine,
    imu: ImuModel,
    ldv: LdvModel,
    gps: GpsModel,
    vehicle: VehicleParams,
    imu_period_ns: u64,
    ldv_period_ns: u64,
    gps_period_ns: u64,
    gps_spec: crate::scenario::GpsSpec,
    end_epoch: u64,
    epoch: u64,
    counts: StreamCounts,
    segment_hint: usize,
    queue: VecDeque<SimSample>,
    duration_s: f64,
    /// The LDV on its own clock (`None`: samples on the truth's nodes, the default clock).
    ldv_clock: Option<LdvTimer>,
    /// An endless scenario's chain of legs (`None`: the scenario's one route).
    chain: Option<Box<LegChain>>,
}

/// The legs of an endless drive. Each leg is a simulator of its own generated route; the next
/// one is built when a leg ends, from the pose it stopped in and the road under the car, so
/// only one leg's road and route are in memory however long the drive. Sample times, sequence
/// numbers, distance and segment indices run on across legs.
struct LegChain {
    template: Scenario,
    endless: Endless,
    options: SimOptions,
    truth: TruthOptions,
    vehicle: VehicleParams,
    /// Index of the current leg.
    leg: u64,
    /// Sensor time of the current leg's t = 0 [ns].
    t_offset_ns: u64,
    distance_offset_m: f64,
    segment_offset: u32,
    /// Samples emitted per stream over all legs (their sequence numbers).
    counts: StreamCounts,
}

/// The scenario of leg `k` of an endless drive starting at `start`: the template's sensors on
/// the leg's generated route, its last stop held to a whole second so that legs join where
/// every stream (rates dividing 1 Hz, checked at load) has a sample.
fn leg_scenario(
    template: &Scenario,
    e: &Endless,
    k: u64,
    start: Start,
) -> Result<Scenario, SimError> {
    let mut sc = template.clone();
    sc.start = start;
    sc.segments = crate::routegen::leg_segments(e, k, &template.limits);
    let d = Route::build(&sc)?.duration_s;
    let pad = d.ceil() - d;
    if let Some(SegmentKind::Stationary { duration_s }) =
        sc.segments.last_mut().map(|s| &mut s.kind)
    {
        *duration_s += pad;
    }
    Ok(sc)
}

/// Sampling instants and stamps of an LDV on its own clock (see [`LdvClock`]).
struct LdvTimer {
    clock: LdvClock,
    /// True sample spacing, 1 / (rate (1 + drift)) [s].
    spacing_s: f64,
    /// Index and true instant of the next sample [s].
    k: u64,
    next_s: f64,
    jitter_rng: rand_chacha::ChaCha8Rng,
    /// Measured samples whose stamp lies ahead of the truth generated so far.
    due: VecDeque<LdvDoppler>,
}

impl LdvTimer {
    fn advance(&mut self) {
        self.k += 1;
        self.next_s = self.clock.offset_s + self.k as f64 * self.spacing_s;
    }

    /// The stamp of a sample taken at `t_s`: latency plus clipped Gaussian jitter [ns].
    fn stamp_ns(&mut self, t_s: f64) -> u64 {
        let c = &self.clock;
        let j = if c.jitter_s > 0.0 {
            (c.jitter_s * gauss(&mut self.jitter_rng)).clamp(-3.0 * c.jitter_s, 3.0 * c.jitter_s)
        } else {
            0.0
        };
        ((t_s + c.latency_s + j) * 1e9).round().max(0.0) as u64
    }
}

/// Order of samples at equal stamps: Truth, Imu, Ldv, Gps.
fn rank(s: &SimSample) -> u8 {
    match s {
        SimSample::Truth(_) => 0,
        SimSample::Imu(_) => 1,
        SimSample::Ldv(_) => 2,
        SimSample::Gps(_) => 3,
    }
}

impl Simulator {
    /// Builds the route, draws the vehicle and the road, and positions the simulator at t = 0.
    pub fn new(scenario: &Scenario, options: SimOptions) -> Result<Self, SimError> {
        Self::with_panels(scenario, options, DEFAULT_PANELS)
    }

    /// As [`Simulator::new`] with `panels` Simpson panels per IMU interval (1 = nodes at the
    /// interval ends and middle only). Other values only serve to check quadrature convergence.
    #[doc(hidden)]
    pub fn with_panels(
        scenario: &Scenario,
        options: SimOptions,
        panels: usize,
    ) -> Result<Self, SimError> {
        let vehicle = if options.perfect {
            VehicleParams::default()
        } else {
            VehicleParams::draw(options.vehicle_seed, &scenario.imu, &scenario.ldv)
        };
        Self::build(
            scenario,
            options,
            TruthOptions {
                panels,
                ..TruthOptions::default()
            },
            vehicle,
        )
    }

    /// As [`Simulator::new`] with the truth computed as `truth` says (an independent Earth
    /// model, a finer quadrature), and optionally an explicit vehicle as in
    /// [`Simulator::with_vehicle`].
    pub fn with_truth(
        scenario: &Scenario,
        options: SimOptions,
        vehicle: Option<VehicleParams>,
        truth: TruthOptions,
    ) -> Result<Self, SimError> {
        let vehicle = match vehicle {
            Some(v) => v,
            None if options.perfect => VehicleParams::default(),
            None => VehicleParams::draw(options.vehicle_seed, &scenario.imu, &scenario.ldv),
        };
        Self::build(scenario, options, truth, vehicle)
    }

    /// As [`Simulator::new`] with an explicit vehicle instead of the draw from
    /// `options.vehicle_seed` (which is then unused). `options.perfect` still switches the
    /// per-run noise off (IMU and LDV white noise, dropouts, GPS errors), so
    /// `perfect: true` plus a vehicle holding only a mounting gives perfect sensors on a
    /// mis-mounted IMU: the case that checks the mounting geometry end to end, which
    /// [`SimOptions::perfect`] alone cannot (it zeroes the mounting with every other error).
    pub fn with_vehicle(
        scenario: &Scenario,
        options: SimOptions,
        vehicle: VehicleParams,
    ) -> Result<Self, SimError> {
        Self::build(scenario, options, TruthOptions::default(), vehicle)
    }

    fn build(
        scenario: &Scenario,
        options: SimOptions,
        truth: TruthOptions,
        vehicle: VehicleParams,
    ) -> Result<Self, SimError> {
        let Some(endless) = scenario.endless else {
            return Self::build_leg(scenario, options, truth, vehicle, None);
        };
        let first = leg_scenario(scenario, &endless, 0, scenario.start)?;
        let mut sim = Self::build_leg(&first, options, truth, vehicle, None)?;
        {
            sim.chain = Some(Box::new(LegChain {
                template: scenario.clone(),
                endless,
                options,
                truth,
                vehicle,
                leg: 0,
                t_offset_ns: 0,
                distance_offset_m: 0.0,
                segment_offset: 0,
                counts: StreamCounts::default(),
            }));
        }
        Ok(sim)
    }

    /// One route's simulator; `head` continues the previous leg's road under the car.
    fn build_leg(
        scenario: &Scenario,
        options: SimOptions,
        truth: TruthOptions,
        vehicle: VehicleParams,
        head: Option<RoadHead>,
    ) -> Result<Self, SimError> {
        let route = Route::build(scenario)?;
        let half_wb = 0.5 * scenario.body.wheelbase_m;
        // The road depends on the noise seed only: one road for every vehicle draw.
        let mut road_rng = noise_rng(options.noise_seed, stream::ROAD);
        let road = match head {
            None => RoadProfile::generate(
                -half_wb - 2.0,
                route.distance_m + half_wb + 2.0,
                |s| route.class_at(s),
                &mut road_rng,
            ),
            Some(h) => RoadProfile::generate_after(
                h,
                route.distance_m + half_wb + 2.0,
                |s| route.class_at(s),
                &mut road_rng,
            ),
        };
        let imu_period_ns = (1e9 / scenario.imu.rate_hz).round() as u64;
        let ldv_period_ns = (1e9 / scenario.ldv.rate_hz).round() as u64;
        let gps_period_ns = (1e9 / scenario.gps.rate_hz).round() as u64;
        let duration_s = route.duration_s;
        let end_epoch = ((duration_s * 1e9).round() as u64).div_ceil(imu_period_ns);
        let dt = imu_period_ns as f64 * 1e-9;
        let engine = TruthEngine::new(scenario, route, road, truth.panels, &vehicle, truth.model);
        // The default clock on the half-interval node grid keeps the node sampling (bit for
        // bit what it always produced); any other clock samples the truth between nodes.
        let clock = scenario.ldv.clock;
        let on_grid = (2 * ldv_period_ns).is_multiple_of(imu_period_ns);
        let ldv_clock = (!(clock.is_ideal() && on_grid)).then(|| LdvTimer {
            clock,
            spacing_s: 1.0 / (scenario.ldv.rate_hz * (1.0 + clock.drift)),
            k: 0,
            next_s: clock.offset_s,
            jitter_rng: noise_rng(options.noise_seed, stream::LDV_CLOCK),
            due: VecDeque::new(),
        });
        let mut sim = Self {
            imu: ImuModel::new(
                &vehicle,
                &scenario.imu,
                dt,
                options.perfect,
                options.noise_seed,
            ),
            ldv: LdvModel::new(&vehicle, &scenario.ldv, options.perfect, options.noise_seed),
            gps: GpsModel::new(&scenario.gps, options.perfect, options.noise_seed),
            engine,
            vehicle,
            imu_period_ns,
            ldv_period_ns,
            gps_period_ns,
            gps_spec: scenario.gps,
            end_epoch,
            epoch: 0,
            counts: StreamCounts::default(),
            segment_hint: 0,
            queue: VecDeque::with_capacity(16),
            duration_s,
            ldv_clock,
            chain: None,
        };
        let n0 = *sim.engine.current();
        sim.push_truth(0, &n0);
        sim.push_aiding(0, &n0);
        if sim.ldv_clock.is_some() {
            sim.measure_ldv_between(&[n0], 0.0);
            sim.release_ldv(0);
        }
        Ok(sim)
    }

    /// The drawn vehicle (all zero with `perfect`, the given one with [`Simulator::with_vehicle`]).
    pub fn vehicle(&self) -> &VehicleParams {
        &self.vehicle
    }

    /// Scenario length [s] (the last IMU epoch is at or just after it); infinite for an
    /// endless scenario.
    pub fn duration_s(&self) -> f64 {
        if self.chain.is_some() {
            f64::INFINITY
        } else {
            self.duration_s
        }
    }

    /// True when the scenario is endless (the iterator never ends).
    pub fn is_endless(&self) -> bool {
        self.chain.is_some()
    }

    /// Index of the leg being driven (0 for a scenario of one route).
    pub fn leg(&self) -> u64 {
        self.chain.as_ref().map_or(0, |c| c.leg)
    }

    /// Starts the next leg of an endless drive where the current one stopped.
    fn next_leg(&mut self) -> Result<(), SimError> {
        let Some(mut chain) = self.chain.take() else {
            return Ok(());
        };
        let end = *self.engine.current();
        let route = self.engine.route();
        let leg_distance_m = route.distance_m;
        let leg_segments = route.spans.len() as u32;
        let start = Start {
            pos: end.pos,
            // The route's yaw is counter-clockwise from north, the heading clockwise.
            heading_rad: -end.vehicle_euler.yaw_rad,
        };
        // The rear wheel and the interpolation's neighbours behind it, as the first leg's
        // road starts (`build_leg`).
        let back_m = 0.5 * chain.template.body.wheelbase_m + 2.0;
        let head = self.engine.road().tail_from(leg_distance_m, back_m);
        let k = chain.leg + 1;
        let sc = leg_scenario(&chain.template, &chain.endless, k, start)?;
        let options = SimOptions {
            noise_seed: crate::routegen::leg_seed(chain.options.noise_seed, k),
            ..chain.options
        };
        let next = Self::build_leg(&sc, options, chain.truth, chain.vehicle, Some(head))?;
        chain.t_offset_ns += self.end_epoch * self.imu_period_ns;
        chain.distance_offset_m += end.distance_m;
        chain.segment_offset += leg_segments;
        chain.leg = k;
        *self = next;
        self.chain = Some(chain);
        Ok(())
    }

    /// Sensor time reached so far [s].
    pub fn time_s(&self) -> f64 {
        self.engine.current().t_s
    }

    /// Fraction of the scenario generated, 0–1.
    pub fn progress(&self) -> f64 {
        if self.end_epoch == 0 {
            1.0
        } else {
            self.epoch as f64 / self.end_epoch as f64
        }
    }

    /// Samples emitted so far, per stream.
    pub fn counts(&self) -> StreamCounts {
        self.counts
    }

    /// Expected total number of samples per stream.
    pub fn expected_counts(&self) -> StreamCounts {
        let end_ns = self.end_epoch * self.imu_period_ns;
        let ldv = match &self.ldv_clock {
            None => end_ns / self.ldv_period_ns + 1,
            // Up to jitter at the very end.
            Some(c) => {
                let span_s = end_ns as f64 * 1e-9 - c.clock.offset_s - c.clock.latency_s;
                if span_s < 0.0 {
                    0
                } else {
                    (span_s / c.spacing_s).floor() as u64 + 1
                }
            }
        };
        StreamCounts {
            truth: self.end_epoch + 1,
            imu: self.end_epoch,
            ldv,
            gps: (0..=end_ns / self.gps_period_ns)
                .filter(|k| {
                    !self
                        .gps_spec
                        .in_outage((k * self.gps_period_ns) as f64 * 1e-9)
                })
                .count() as u64,
        }
    }

    /// Route statistics of the scenario.
    pub fn route_summary(&self) -> &RouteSummary {
        &self.engine.route().summary
    }

    fn push_truth(&mut self, t_ns: u64, n: &Node) {
        self.segment_hint = self.engine.route().segment_at(n.t_s, self.segment_hint);
        let q = self.engine.imu_quaternion(n);
        let s = TruthState {
            t_ns,
            seq: self.counts.truth,
            lat_rad: n.pos.lat_rad,
            lon_rad: n.pos.lon_rad,
            height_m: n.pos.height_m,
            vel_enu_m_per_s: n.v_n.into(),
            q_nb: [q.w, q.i, q.j, q.k],
            omega_ib_b_rad_per_s: n.omega_ib_b.into(),
            f_b_m_per_s2: n.f_b.into(),
            distance_m: n.distance_m,
            segment: self.segment_hint as u32,
            reserved: 0,
        };
        self.counts.truth += 1;
        self.queue.push_back(SimSample::Truth(s));
    }

    /// One LDV sample from the truth node `n` (at the sample's true instant).
    fn ldv_sample(&mut self, t_ns: u64, n: &Node) -> LdvDoppler {
        let v_l = self.ldv.velocity_l(&n.c_bn, &n.v_n, &n.omega_nb_b);
        let r = self.ldv.measure(n.t_s, &v_l);
        let mut status = 0;
        if r.valid[0] {
            status |= ldv_status::FWD_VALID;
        }
        if r.valid[1] {
            status |= ldv_status::BWD_VALID;
        }
        let s = LdvDoppler {
            t_ns,
            seq: self.counts.ldv,
            doppler_fwd_hz: r.f_hz[0],
            doppler_bwd_hz: r.f_hz[1],
            status,
            reserved: 0,
        };
        self.counts.ldv += 1;
        s
    }

    /// Measures every LDV sample of an own-clock LDV whose true instant lies in
    /// [`nodes[0].t_s`, `t_end_s`] (`nodes` in time order, the first at or before the first
    /// instant), each from the truth at that instant, into the queue of samples due.
    fn measure_ldv_between(&mut self, nodes: &[Node], t_end_s: f64) {
        while let Some(c) = self.ldv_clock.as_ref()
            && c.next_s <= t_end_s
        {
            let t = c.next_s;
            let j = nodes.partition_point(|n| n.t_s <= t).max(1) - 1;
            let n = self.engine.between(&nodes[j], t);
            let c = self.ldv_clock.as_mut().expect("own clock");
            let stamp = c.stamp_ns(t);
            c.advance();
            let s = self.ldv_sample(stamp, &n);
            if let Some(c) = self.ldv_clock.as_mut() {
                c.due.push_back(s);
            }
        }
    }

    /// Moves the own-clock LDV samples stamped at or before `t_ns` into the output, in time
    /// order with what is already queued (Truth, Imu, Ldv, Gps at equal stamps).
    fn release_ldv(&mut self, t_ns: u64) {
        let Some(c) = self.ldv_clock.as_mut() else {
            return;
        };
        if c.due.front().is_none_or(|s| s.t_ns > t_ns) {
            return;
        }
        let mut all: Vec<SimSample> = self.queue.drain(..).collect();
        while let Some(s) = c.due.front()
            && s.t_ns <= t_ns
        {
            all.push(SimSample::Ldv(*s));
            c.due.pop_front();
        }
        all.sort_by_key(|s| (s.t_ns(), rank(s)));
        self.queue.extend(all);
    }

    /// LDV and GPS samples due at node time `t_ns`.
    fn push_aiding(&mut self, t_ns: u64, n: &Node) {
        if self.ldv_clock.is_none() && t_ns.is_multiple_of(self.ldv_period_ns) {
            let s = self.ldv_sample(t_ns, n);
            self.queue.push_back(SimSample::Ldv(s));
        }
        if t_ns.is_multiple_of(self.gps_period_ns) {
            // The error processes run through an outage (the receiver's errors do not wait),
            // so a drive with outages has the same fixes outside them as one without.
            let r = self.gps.measure(&n.pos, &n.v_n);
            if self.gps_spec.in_outage(t_ns as f64 * 1e-9) {
                return;
            }
            self.queue.push_back(SimSample::Gps(GpsFix {
                t_ns,
                seq: self.counts.gps,
                lat_rad: r.pos.lat_rad,
                lon_rad: r.pos.lon_rad,
                height_m: r.pos.height_m,
                vel_enu_m_per_s: if self.gps_spec.reports_velocity {
                    r.vel_enu.into()
                } else {
                    [0.0; 3]
                },
                pos_std_enu_m: r.std_enu,
                status: if self.gps_spec.reports_velocity {
                    gps_status::POSITION_VALID | gps_status::VELOCITY_VALID
                } else {
                    gps_status::POSITION_VALID
                },
                num_sats: 0,
            }));
            self.counts.gps += 1;
        }
    }

    /// Generates the next IMU interval into the queue.
    fn step(&mut self) {
        let t0_ns = self.epoch * self.imu_period_ns;
        self.epoch += 1;
        let t1_ns = self.epoch * self.imu_period_ns;
        let start = *self.engine.current();
        let out = self.engine.advance(t1_ns as f64 * 1e-9);
        let count = out.nodes.len() as u64;
        let last = out.nodes.len() - 1;
        for (i, n) in out.nodes.iter().enumerate() {
            let t_ns = t0_ns + (t1_ns - t0_ns) * (i as u64 + 1) / count;
            if i == last {
                self.push_truth(t_ns, n);
                let (g, a) = self.imu.measure(&out.dtheta, &out.dv);
                self.queue.push_back(SimSample::Imu(ImuIncrement {
                    t_ns,
                    seq: self.counts.imu,
                    interval_ns: self.imu_period_ns,
                    dtheta_rad: g.into(),
                    dv_m_per_s: a.into(),
                    status: imu_status::GYRO_VALID | imu_status::ACCEL_VALID,
                    reserved: 0,
                }));
                self.counts.imu += 1;
            }
            self.push_aiding(t_ns, n);
        }
        if self.ldv_clock.is_some() {
            let mut nodes = Vec::with_capacity(out.nodes.len() + 1);
            nodes.push(start);
            nodes.extend_from_slice(&out.nodes);
            self.measure_ldv_between(&nodes, t1_ns as f64 * 1e-9);
            self.release_ldv(t1_ns);
        }
    }
}

impl Simulator {
    fn next_in_leg(&mut self) -> Option<SimSample> {
        loop {
            if let Some(s) = self.queue.pop_front() {
                return Some(s);
            }
            if self.epoch >= self.end_epoch {
                return None;
            }
            self.step();
        }
    }
}

impl LegChain {
    /// A leg's sample on the drive's axes: time, sequence number, distance and segment.
    fn rewrite(&mut self, s: SimSample) -> SimSample {
        let t = self.t_offset_ns;
        let c = &mut self.counts;
        let next = |n: &mut u64| {
            let v = *n;
            *n += 1;
            v
        };
        match s {
            SimSample::Truth(mut x) => {
                x.t_ns += t;
                x.seq = next(&mut c.truth);
                x.distance_m += self.distance_offset_m;
                x.segment += self.segment_offset;
                SimSample::Truth(x)
            }
            SimSample::Imu(mut x) => {
                x.t_ns += t;
                x.seq = next(&mut c.imu);
                SimSample::Imu(x)
            }
            SimSample::Ldv(mut x) => {
                x.t_ns += t;
                x.seq = next(&mut c.ldv);
                SimSample::Ldv(x)
            }
            SimSample::Gps(mut x) => {
                x.t_ns += t;
                x.seq = next(&mut c.gps);
                SimSample::Gps(x)
            }
        }
    }
}

impl Iterator for Simulator {
    type Item = SimSample;

    fn next(&mut self) -> Option<SimSample> {
        loop {
            let s = self.next_in_leg();
            match (s, self.chain.as_mut()) {
                (Some(s), None) => return Some(s),
                // A leg's t = 0 samples are the previous leg's last ones (same instant, same
                // state: the car at rest on the same road).
                (Some(s), Some(c)) if c.leg > 0 && s.t_ns() == 0 => continue,
                (Some(s), Some(c)) => return Some(c.rewrite(s)),
                (None, None) => return None,
                (None, Some(_)) => {
                    if let Err(e) = self.next_leg() {
                        // Leg routes are generated within the scenario's limits; one that is
                        // not drivable ends the drive rather than the process.
                        eprintln!("endless drive: the next leg cannot be built: {e}");
                        return None;
                    }
                }
            }
        }
    }
}
