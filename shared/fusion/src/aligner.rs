//! The first half of the pipeline: parked → in-motion alignment (eq 8–24) → hand-over.
//!
//! It publishes, when a window completes, the window's epochs dead-reckoned with the aligned
//! attitude history ([`align_phase::TRACK`]) and then the hand-over solution
//! ([`align_phase::COMPLETE`]) that the [`Navigator`](crate::Navigator) starts from; a window
//! whose solve fails is published as [`align_phase::FAILED`] and starts over. While a window
//! runs it reports its progress once a second of sensor time ([`align_phase::COLLECTING`]).

use ldvnav_nav::align::{AlignmentResult, InertialFrameAlignment};
use ldvnav_nav::attitude::{quat_to_array, quat_to_euler};
use ldvnav_nav::dr::DeadReckoner;
use ldvnav_nav::earth::Geodetic;
use ldvnav_samples::{
    AlignmentSolution, GpsFix, ImuIncrement, LdvDoppler, align_phase, align_status, gps_status,
    stream_rank,
};
use nalgebra::{UnitQuaternion, Vector3};

use crate::SampleSink;
use crate::carry::Carry;
use crate::frontend::{Frontend, LdvReading};
use crate::stamps::{Pacer, Step};
use crate::{Counters, FusionConfig, FusionError, Outputs, SampleError, align_config, ldv_error};
use ldvnav_nav::state::Increment;

/// Spacing of the published window track [ns]. The track is for evaluation and display, so
/// 10 Hz is plenty, and it keeps the burst at completion to 3000 samples for a 300 s window
/// (one subscriber buffer on the bus) instead of 30 000 at the LDV rate.
const TRACK_INTERVAL_NS: u64 = 100_000_000;

/// Spacing of the COLLECTING progress solutions while a window runs [ns]: a status line (and
/// a supervisor) can say how far the alignment is.
const PROGRESS_INTERVAL_NS: u64 = 1_000_000_000;

/// Smallest attitude σ the aligner reports [rad] (1e-6 rad ≈ 0.00006°): a fit that claims
/// more is not believed, and the filter needs a positive P₀.
const MIN_ATT_SIGMA_RAD: f64 = 1e-6;

/// Longest IMU gap inside a window that is filled rather than giving the window up [ns]: a
/// few lost increments, over which the rates and specific forces interpolated between the
/// increments either side are good to 1e-4 rad even in a car body's 1.4 Hz pitching. Longer
/// gaps restart the window (`Aligner::restart_window`).
const FILL_MAX_NS: u64 = 50_000_000;

enum Phase {
    Parked,
    Aligning {
        align: Box<InertialFrameAlignment>,
        t0_ns: u64,
        /// Next progress report due [ns].
        next_progress_ns: u64,
    },
    Done,
}

/// See the module documentation.
pub struct Aligner {
    cfg: FusionConfig,
    fe: Frontend,
    /// Measurement-instant order (`stamps`); no splitting: the alignment interpolates LDV
    /// epochs inside the last IMU interval itself.
    pacer: Pacer<(LdvDoppler, LdvReading)>,
    phase: Phase,
    seq: u64,
    failures: u64,
    /// End of the last increment stepped [ns], and its ω_ib^b and f^b [rad/s, m/s²]: one
    /// end of a filled gap.
    last_step: Option<(u64, Vector3<f64>, Vector3<f64>)>,
    /// `align.solver = "gnss-track"`: the specific force since the last fix (no eq 8–24).
    track: Option<crate::gnss::Level>,
    /// The track of the windows given up so far, which the next window's start carries
    /// (`carry`); `None` until a window is given up.
    carry: Option<Carry>,
}

impl Aligner {
    /// An aligner parked at `cfg.start`, waiting for the vehicle to move.
    pub fn new(cfg: FusionConfig) -> Result<Self, FusionError> {
        align_config(&cfg).validate().map_err(FusionError::Align)?;
        Ok(Self {
            fe: Frontend::new(&cfg),
            pacer: Pacer::new(cfg.ldv.latency_ns, false),
            cfg,
            phase: Phase::Parked,
            seq: 0,
            failures: 0,
            last_step: None,
            track: cfg.aligns_on_gnss().then(crate::gnss::Level::default),
            carry: None,
        })
    }

    /// True once a window has completed (the aligner then ignores its input).
    pub fn is_complete(&self) -> bool {
        matches!(self.phase, Phase::Done)
    }

    /// Runs paced steps in order until the window completes; `trigger` is the input sample
    /// (stamp, stream) being processed, which a completion names. The first error is
    /// returned, the rest still run.
    fn run_steps(
        &mut self,
        mut steps: Vec<Step<(LdvDoppler, LdvReading)>>,
        trigger: (u64, u32),
        out: &mut Outputs,
    ) -> Result<(), SampleError> {
        let mut result = Ok(());
        for step in steps.drain(..) {
            if self.is_complete() {
                break;
            }
            let r = match step {
                Step::Imu { s, inc, .. } => self.imu_step(&s, &inc, trigger, out),
                Step::Ldv {
                    t_ns,
                    item: (s, reading),
                } => self.ldv_step(t_ns, &s, reading, trigger, out),
            };
            if result.is_ok() {
                result = r;
            }
        }
        self.pacer.recycle(steps);
        result
    }

    fn imu_step(
        &mut self,
        s: &ImuIncrement,
        inc: &Increment,
        trigger: (u64, u32),
        out: &mut Outputs,
    ) -> Result<(), SampleError> {
        let rates = (inc.dtheta / inc.dt_s, inc.dv / inc.dt_s);
        let before = self.last_step.replace((s.t_ns, rates.0, rates.1));
        let start = s.t_ns.saturating_sub(s.interval_ns);
        let gap_ns = before.map_or(0, |(end, ..)| {
            crate::gap::missing_before(end, start, self.fe.imu_period_ns)
        });
        if gap_ns > FILL_MAX_NS && matches!(self.phase, Phase::Aligning { .. }) {
            return Err(self.restart_window(s, inc, before, gap_ns, out));
        }
        if let (Phase::Parked, Some(carry)) = (&self.phase, &mut self.carry) {
            // Between windows the carry integrates the rotation itself, bridging a gap as
            // the window does.
            if let Some((_, w0, _)) = before.filter(|_| gap_ns > 0) {
                carry.bridge(start, &w0, &rates.0);
            }
            carry.imu(inc);
            return Ok(());
        }
        if let Phase::Aligning {
            align,
            t0_ns,
            next_progress_ns,
        } = &mut self.phase
        {
            if s.t_ns >= *next_progress_ns {
                *next_progress_ns += PROGRESS_INTERVAL_NS;
                let progress = AlignmentSolution {
                    t_ns: s.t_ns,
                    seq: self.seq,
                    window_start_ns: *t0_ns,
                    phase: align_phase::COLLECTING,
                    ..Default::default()
                };
                self.seq += 1;
                out.align.push(progress);
            }
            if s.t_ns <= *t0_ns {
                // An increment ending at or before the window start (it arrived after the
                // LDV sample that opened the window: live merge across a producer's start)
                // belongs before the window.
                return Ok(());
            }
            if let Some((_, w0, f0)) = before.filter(|_| gap_ns > 0 && start > *t0_ns) {
                // A few lost increments: filled at the nominal interval with rates and
                // specific forces interpolated between the increments either side.
                let (t_start, step) = (start - gap_ns, self.fe.imu_period_ns.max(1));
                let mut t = t_start;
                while t < start {
                    let next = (t + step).min(start);
                    let dt_s = (next - t) as f64 * 1e-9;
                    let x = (0.5 * (t + next) as f64 - t_start as f64) / gap_ns as f64;
                    let fill = Increment {
                        t_ns: next,
                        dt_s,
                        dtheta: (w0 + (rates.0 - w0) * x) * dt_s,
                        dv: (f0 + (rates.1 - f0) * x) * dt_s,
                    };
                    align.feed_imu(&fill).map_err(|source| SampleError::Imu {
                        seq: s.seq,
                        t_ns: s.t_ns,
                        source,
                    })?;
                    t = next;
                }
            }
            align.feed_imu(inc).map_err(|source| SampleError::Imu {
                seq: s.seq,
                t_ns: s.t_ns,
                source,
            })?;
            if align.is_complete() {
                self.finish(trigger.0, trigger.1, out)?;
            }
        }
        Ok(())
    }

    fn push_ldv_screened(&mut self, s: &LdvDoppler, out: &mut Outputs) -> Result<(), SampleError> {
        if self.is_complete() || self.track.is_some() {
            return Ok(());
        }
        let reading = self.fe.ldv(&self.cfg, s)?;
        let mut steps = self.pacer.buffer();
        // The aligner's pacer does not split: never stale.
        let _ = self.pacer.push_ldv(s.t_ns, (*s, reading), &mut steps);
        self.run_steps(steps, (s.t_ns, stream_rank::LDV), out)
    }

    /// One LDV epoch at its measurement instant `t_ns`.
    fn ldv_step(
        &mut self,
        t_ns: u64,
        s: &LdvDoppler,
        reading: LdvReading,
        trigger: (u64, u32),
        out: &mut Outputs,
    ) -> Result<(), SampleError> {
        let err = |e| ldv_error(s, e);
        let v_l = match reading {
            LdvReading::Velocity(v) => v,
            // Inside the window a stop is an epoch of zero velocity and a dropout one the IMU
            // bridges, both for the window's track only: without them the track bridged a
            // stop entered during a forward-beam dropout with the speeds at the gap's ends
            // (360 m of phantom travel on the replica's dropout drive). Neither starts a
            // window.
            LdvReading::Standstill | LdvReading::Nothing => {
                if let (Phase::Parked, Some(carry)) = (&self.phase, &mut self.carry) {
                    carry.ldv(
                        t_ns,
                        (reading == LdvReading::Standstill).then(Vector3::zeros),
                    );
                }
                if let Phase::Aligning { align, .. } = &mut self.phase {
                    let fed = if reading == LdvReading::Standstill {
                        align.feed_stop(t_ns)
                    } else {
                        align.feed_gap(t_ns)
                    };
                    fed.map_err(err)?;
                }
                return Ok(());
            }
        };
        if matches!(self.phase, Phase::Parked) {
            if v_l.norm() <= self.cfg.align.motion_threshold_m_per_s {
                if let Some(carry) = &mut self.carry {
                    let v_b = self
                        .fe
                        .imu_velocity_b(&self.cfg, &v_l, &self.fe.rate_at(t_ns));
                    carry.ldv(t_ns, Some(v_b));
                }
                return Ok(());
            }
            // The window starts at the IMU epoch at or before this sample's instant, so the
            // first increment fed starts exactly at t₀.
            let t0 = self.pacer.released_ns().unwrap_or(t_ns).min(t_ns);
            if let Some(carry) = &mut self.carry {
                carry.window_starts(t0);
            }
            let align = InertialFrameAlignment::new(align_config(&self.cfg), self.cfg.start, t0)
                .map_err(err)?;
            self.phase = Phase::Aligning {
                align: Box::new(align),
                t0_ns: t0,
                next_progress_ns: t0 + PROGRESS_INTERVAL_NS,
            };
        }
        let v_b = self
            .fe
            .imu_velocity_b(&self.cfg, &v_l, &self.fe.rate_at(t_ns));
        let Phase::Aligning { align, .. } = &mut self.phase else {
            return Ok(());
        };
        align.feed_velocity(t_ns, v_b).map_err(err)?;
        if align.is_complete() {
            self.finish(trigger.0, trigger.1, out)?;
        }
        Ok(())
    }

    /// Solves the completed window and publishes the track and the hand-over; a failed solve
    /// is reported (counted, published as FAILED) and the window starts over.
    fn finish(
        &mut self,
        trigger_t_ns: u64,
        trigger_stream: u32,
        out: &mut Outputs,
    ) -> Result<(), SampleError> {
        let Phase::Aligning { align, t0_ns, .. } = &mut self.phase else {
            return Ok(());
        };
        let t0_ns = *t0_ns;
        let base = AlignmentSolution {
            window_start_ns: t0_ns,
            trigger_t_ns,
            trigger_stream,
            att_std_rad: [
                self.cfg.align.tilt_sigma_rad,
                self.cfg.align.tilt_sigma_rad,
                self.cfg.align.heading_sigma_rad,
            ],
            ..Default::default()
        };
        let solved = match &self.carry {
            None => align.solve().map(|res| (res, self.cfg.start)),
            Some(carry) => carried_solve(align, carry, self.cfg.start),
        };
        match solved {
            Ok((res, start)) => {
                let base = AlignmentSolution {
                    status: if self.carry.take().is_some() {
                        align_status::POSITION_CARRIED
                    } else {
                        0
                    },
                    ..base
                };
                // The multi-epoch fit's own covariance where it has one (E, N, U at the
                // window end); eq (24) has no error model and keeps the sheet's σ.
                let base = match res.att_cov_enu {
                    Some(p) => AlignmentSolution {
                        att_std_rad: std::array::from_fn(|i| {
                            p[(i, i)].max(0.0).sqrt().max(MIN_ATT_SIGMA_RAD)
                        }),
                        ..base
                    },
                    None => base,
                };
                self.publish(&res, start, base, out);
                self.phase = Phase::Done;
                Ok(())
            }
            Err(e) => {
                self.failures += 1;
                self.carry = Some(Carry::absorb(self.carry.take(), align));
                let t_ns = self.fe.last_imu_ns.unwrap_or(trigger_t_ns);
                out.align.push(AlignmentSolution {
                    t_ns,
                    seq: self.next_seq(),
                    phase: align_phase::FAILED,
                    att_std_rad: [0.0; 3],
                    ..base
                });
                // Start over: the parked logic restarts the window at the next moving sample.
                self.phase = Phase::Parked;
                Err(SampleError::AlignmentFailed { t_ns, source: e })
            }
        }
    }

    /// An IMU gap inside the window longer than [`FILL_MAX_NS`]: the window is given up
    /// (published FAILED, counted) and a new one starts at the next moving LDV sample. It is
    /// not bridged as the navigators bridge theirs: eq (8)'s C_b(t)^b(0) is the product of
    /// every increment since the window's start, so a lost rotation sits in every later
    /// epoch's ∫C f dt, and eq (24) turns a tilt error δ into a specific-force error g δ over
    /// the rest of the window, which the aligner's σ does not report. A new window costs
    /// driving time; a wrong hand-over costs the whole drive.
    ///
    /// What the window drove is not lost: its epochs go into the carry (`carry`), which
    /// rotates on across the gap with the rates interpolated between `before` (the increment
    /// before the gap) and `inc`, so the next window starts where the vehicle is.
    fn restart_window(
        &mut self,
        s: &ImuIncrement,
        inc: &Increment,
        before: Option<(u64, Vector3<f64>, Vector3<f64>)>,
        gap_ns: u64,
        out: &mut Outputs,
    ) -> SampleError {
        let window_start_ns = match std::mem::replace(&mut self.phase, Phase::Parked) {
            Phase::Aligning { align, t0_ns, .. } => {
                let mut carry = Carry::absorb(self.carry.take(), &align);
                let w1 = inc.dtheta / inc.dt_s;
                let w0 = before.map_or(w1, |b| b.1);
                carry.bridge(s.t_ns.saturating_sub(s.interval_ns), &w0, &w1);
                carry.imu(inc);
                self.carry = Some(carry);
                t0_ns
            }
            _ => 0,
        };
        self.failures += 1;
        out.align.push(AlignmentSolution {
            t_ns: s.t_ns,
            seq: self.next_seq(),
            window_start_ns,
            trigger_t_ns: s.t_ns,
            trigger_stream: stream_rank::IMU,
            phase: align_phase::FAILED,
            ..Default::default()
        });
        SampleError::AlignmentImuGap {
            t_ns: s.t_ns,
            gap_s: gap_ns as f64 * 1e-9,
            seq: s.seq,
        }
    }

    fn next_seq(&mut self) -> u64 {
        self.seq += 1;
        self.seq - 1
    }

    /// Dead-reckons the window with the aligned attitude history (REPLICA: the solution covers
    /// the whole drive) and publishes it, then the hand-over at the window's end.
    /// `start` is the position at the window's start: the configured start, or where the
    /// windows given up before it carried it (`carry`).
    fn publish(
        &mut self,
        res: &AlignmentResult,
        start: Geodetic,
        base: AlignmentSolution,
        out: &mut Outputs,
    ) {
        let mut dr = DeadReckoner::new(start, base.window_start_ns);
        let mut next_track_ns = base.window_start_ns;
        for e in &res.epochs {
            if dr.update(e.t_ns, &e.c_nb, &e.v_b).is_err() || e.t_ns < next_track_ns {
                continue;
            }
            next_track_ns = e.t_ns + TRACK_INTERVAL_NS;
            let q = UnitQuaternion::from_matrix(&e.c_nb);
            let sol = self.solution(base, e.t_ns, &q, &dr.position(), &e.vel_enu);
            out.align.push(AlignmentSolution {
                phase: align_phase::TRACK,
                ..sol
            });
        }
        // The final epoch may lie a little before t_end: hold the last velocity up to it.
        let c_end = res.c_nb;
        if res.t_end_ns > dr.t_ns() {
            let v_b_end = c_end.transpose() * res.vel_enu;
            crate::dead_reckon_step(
                &mut dr,
                res.t_end_ns,
                &c_end,
                &v_b_end,
                &mut self.fe.counters.internal_errors,
            );
        }
        let q_end = UnitQuaternion::from_matrix(&c_end);
        let sol = self.solution(base, res.t_end_ns, &q_end, &dr.position(), &res.vel_enu);
        out.align.push(AlignmentSolution {
            phase: align_phase::COMPLETE,
            ..sol
        });
    }

    fn solution(
        &mut self,
        base: AlignmentSolution,
        t_ns: u64,
        q: &UnitQuaternion<f64>,
        p: &Geodetic,
        vel_enu: &Vector3<f64>,
    ) -> AlignmentSolution {
        let eul = quat_to_euler(q);
        AlignmentSolution {
            t_ns,
            seq: self.next_seq(),
            q_nb: quat_to_array(q),
            pitch_rad: eul.pitch_rad,
            roll_rad: eul.roll_rad,
            heading_rad: eul.heading_rad(),
            lat_rad: p.lat_rad,
            lon_rad: p.lon_rad,
            height_m: p.height_m,
            vel_enu_m_per_s: (*vel_enu).into(),
            ..base
        }
    }
}

/// The solve of a window that started where earlier windows were given up: solved once from
/// the configured start, which gives the attitude the carried track is dead-reckoned in, then
/// again from where that track ends (an origin kilometres off tilts eq 8's local level by the
/// distance over the Earth's radius), and the carried start dead-reckoned again with that
/// solve. A third pass would move the start by the second's tilt change (≈ 1e-7 rad) times the
/// distance: micrometres.
fn carried_solve(
    align: &mut InertialFrameAlignment,
    carry: &Carry,
    start: Geodetic,
) -> Result<(AlignmentResult, Geodetic), ldvnav_nav::align::AlignError> {
    let first = align.solve()?;
    let origin = carry.position(&first, start);
    align.set_origin(origin)?;
    let res = align.solve()?;
    let carried = carry.position(&res, start);
    Ok((res, carried))
}

impl SampleSink for Aligner {
    /// Input counters up to completion, and the failed windows.
    fn counters(&self) -> Counters {
        Counters {
            align_failures: self.failures,
            ..self.fe.counters
        }
    }
    /// One IMU sample.
    fn push_imu(&mut self, s: &ImuIncrement, out: &mut Outputs) -> Result<(), SampleError> {
        if self.is_complete() {
            return Ok(());
        }
        let inc = self.fe.imu(s)?;
        if let Some(lv) = &mut self.track {
            lv.imu(&inc);
            return Ok(());
        }
        let mut steps = self.pacer.buffer();
        self.pacer.push_imu(s, &inc, &mut steps);
        self.run_steps(steps, (s.t_ns, stream_rank::IMU), out)
    }

    /// One GNSS fix: the `gnss-track` solver's start (ignored by eq 8–24's solvers). Level from
    /// the mean specific force since the previous fix, heading from the track (`gnss` module
    /// documentation), published as a COMPLETE hand-over at the fix's instant with the
    /// `gnss_ins.align_*` σ; the navigation filter then refines what GNSS and the LDV observe.
    /// An increment that spans the fix's instant is taken whole by the filter after it: a
    /// receiver stamped on IMU ticks (the simulator's) is exact, another one is off by under
    /// one IMU interval of motion, far inside the start's position σ.
    fn push_gps(&mut self, s: &GpsFix, out: &mut Outputs) -> Result<(), SampleError> {
        if self.is_complete() {
            return Ok(());
        }
        let Some(lv) = self.track.as_mut() else {
            return Ok(());
        };
        crate::gnss::check_fix(s)?;
        if s.status & gps_status::POSITION_VALID == 0 {
            return Ok(());
        }
        let window_start_ns = lv.prev.map_or(s.t_ns, |p| p.t_ns);
        let Some(start) = lv.fix(&self.cfg, s) else {
            return Ok(());
        };
        let base = AlignmentSolution {
            window_start_ns,
            trigger_t_ns: s.t_ns,
            trigger_stream: stream_rank::GPS,
            att_std_rad: start.att_sigma_rad.into(),
            ..Default::default()
        };
        let st = start.state;
        let sol = self.solution(base, st.t_ns, &st.q_nb, &st.pos, &st.vel_enu);
        out.align.push(AlignmentSolution {
            phase: align_phase::COMPLETE,
            ..sol
        });
        self.phase = Phase::Done;
        Ok(())
    }

    /// One LDV sample.
    fn push_ldv(&mut self, s: &LdvDoppler, out: &mut Outputs) -> Result<(), SampleError> {
        // One bad beam masks that beam, not the sample (`frontend::screen_ldv`).
        let (s, masked) = crate::frontend::screen_ldv(&self.cfg, s);
        let used = self.push_ldv_screened(&s, out);
        self.fe.beam_masked(used, masked)
    }

    /// Never: the aligner's output is the hand-over ([`Aligner::is_complete`]), not a
    /// navigation solution.
    fn is_navigating(&self) -> bool {
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Mode;
    use crate::config::{CalibrationFile, SensorFile};
    use ldvnav_nav::earth::horizontal_distance_m;
    use ldvnav_samples::{Sample, TruthState};
    use ldvnav_sim::{Scenario, SimOptions, SimSample, Simulator};

    /// The first 170 s of the smoke drive (30 s parked, then a 60 s window), in processing
    /// order, and its truth at every IMU epoch.
    fn smoke() -> (FusionConfig, Vec<Sample>, Vec<TruthState>) {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let sc = Scenario::load(root.join("config/scenarios/smoke.toml")).unwrap();
        let sheet = SensorFile::load(&root.join("config/sensors/smoke.toml")).unwrap();
        let cfg = sheet.to_config(Mode::Ldv2d, sc.start.pos, &CalibrationFile::default());
        let (mut samples, mut truth) = (Vec::new(), Vec::new());
        for s in Simulator::new(&sc, SimOptions::default()).unwrap() {
            if s.t_ns() >= 170_000_000_000 {
                break;
            }
            match s {
                SimSample::Imu(i) => samples.push(Sample::Imu(i)),
                SimSample::Ldv(l) => samples.push(Sample::Ldv(l)),
                SimSample::Truth(t) => truth.push(t),
                SimSample::Gps(_) => {}
            }
        }
        samples.sort_by_key(|s| s.key());
        (cfg, samples, truth)
    }

    /// The aligner's messages over `samples` without the IMU increments ending in `cut`.
    fn align(cfg: FusionConfig, samples: &[Sample], cut: &[(u64, u64)]) -> Vec<AlignmentSolution> {
        let mut a = Aligner::new(cfg).unwrap();
        let mut out = Outputs::default();
        let mut msgs = Vec::new();
        for s in samples {
            out.clear();
            let _ = match s {
                Sample::Imu(i) if cut.iter().any(|c| i.t_ns > c.0 && i.t_ns <= c.1) => continue,
                Sample::Imu(i) => a.push_imu(i, &mut out),
                Sample::Ldv(l) => a.push_ldv(l, &mut out),
                Sample::Gps(_) => Ok(()),
            };
            msgs.extend_from_slice(&out.align);
        }
        msgs
    }

    fn truth_at(truth: &[TruthState], t_ns: u64) -> &TruthState {
        let k = truth.partition_point(|t| t.t_ns < t_ns);
        assert_eq!(truth[k].t_ns, t_ns, "truth at every IMU epoch");
        &truth[k]
    }

    fn horizontal_error_m(a: &AlignmentSolution, t: &TruthState) -> f64 {
        horizontal_distance_m(
            &Geodetic {
                lat_rad: a.lat_rad,
                lon_rad: a.lon_rad,
                height_m: a.height_m,
            },
            &Geodetic {
                lat_rad: t.lat_rad,
                lon_rad: t.lon_rad,
                height_m: t.height_m,
            },
        )
    }

    /// The LDV scale error the carried track may have, per metre [-]: 0.2 % per beam (1σ),
    /// 3σ.
    const LDV_SCALE_3SIGMA: f64 = 0.006;

    /// An IMU gap inside the window restarts it; the track driven in the failed window carries
    /// into the new window's start, so the new window starts off by the dead-reckoning error
    /// of that distance in the new window's attitude (its heading error and the LDV scale
    /// times the distance, plus the rotation the 1 s gap's interpolated rates miss), not by
    /// the distance itself. Gaps early, midway and late in the window, and two restarts in a
    /// row (the carry chained across both).

    #[test]
    fn a_restarted_window_carries_the_failed_windows_track() {
        let (cfg, samples, truth) = smoke();
        let clean = align(cfg, &samples, &[]);
        let done = clean
            .iter()
            .find(|a| a.phase == align_phase::COMPLETE)
            .unwrap();
        let base_err = horizontal_error_m(done, truth_at(&truth, done.t_ns));
        let t0 = done.window_start_ns;
        let mut cases = Vec::new();
        for after_s in [&[10u64][..], &[30], &[50], &[10, 40]] {
            let gaps: Vec<(u64, u64)> = after_s
                .iter()
                .map(|s| (t0 + s * 1_000_000_000, t0 + (s + 1) * 1_000_000_000))
                .collect();
            let gap = *gaps.last().unwrap();
            let msgs = align(cfg, &samples, &gaps);
            let done = *msgs
                .iter()
                .find(|a| a.phase == align_phase::COMPLETE)
                .unwrap();
            let err = horizontal_error_m(&done, truth_at(&truth, done.t_ns));
            let driven_m =
                truth_at(&truth, done.window_start_ns).distance_m - truth_at(&truth, t0).distance_m;
            eprintln!(
                "IMU gaps of 1 s at {after_s:?} s into the window: hand-over {err:.2} m off \
                 (gap-free {base_err:.2} m), {driven_m:.0} m driven in the failed window"
            );
            // The carried start alone: the new window's first track epoch.
            let first = msgs
                .iter()
                .find(|a| {
                    a.phase == align_phase::TRACK && a.window_start_ns == done.window_start_ns
                })
                .unwrap();
            let start_err = horizontal_error_m(first, truth_at(&truth, first.t_ns));
            // The carried track is dead-reckoned in the new window's attitude: rotated by its
            // heading error (the truth's at the hand-over) and scaled by the LDV's; 1 m for
            // the LDV noise and the interpolated rates across the gap.
            let t = truth_at(&truth, done.t_ns);
            let psi = ldvnav_nav::attitude::quat_to_euler(&ldvnav_nav::attitude::quat_from_array(
                &t.q_nb,
            ))
            .heading_rad();
            let d_psi = (done.heading_rad - psi + std::f64::consts::PI)
                .rem_euclid(std::f64::consts::TAU)
                - std::f64::consts::PI;
            let start_bound_m = (d_psi.abs() + LDV_SCALE_3SIGMA) * driven_m + 1.0;
            eprintln!(
                "  its start {start_err:.2} m off; new window's heading {:.2}° off: bound \
                 {start_bound_m:.2} m",
                d_psi.to_degrees()
            );
            let failed = msgs
                .iter()
                .filter(|a| a.phase == align_phase::FAILED)
                .count();
            cases.push((
                after_s,
                gap,
                done,
                err,
                (start_err, start_bound_m),
                driven_m,
                failed,
            ));
        }
        for (after_s, gap, done, err, (start_err, start_bound_m), driven_m, failed) in cases {
            assert_eq!(failed, after_s.len(), "{after_s:?} s");
            assert!(
                done.window_start_ns > gap.1,
                "{after_s:?} s: the window restarted"
            );
            assert!(
                driven_m > 50.0,
                "{after_s:?} s: {driven_m} m driven before the restart"
            );
            assert!(
                start_err < start_bound_m,
                "{after_s:?} s into the window: the new window starts {start_err:.2} m off, \
                 {driven_m:.0} m driven in the failed window"
            );
            // The hand-over adds the new window's own dead reckoning, as the gap-free one has.
            assert!(
                err < base_err + start_bound_m,
                "{after_s:?} s into the window: hand-over {err:.2} m off (gap-free {base_err:.2} m), \
                 {driven_m:.0} m driven in the failed window"
            );
            assert_ne!(
                done.status & ldvnav_samples::align_status::POSITION_CARRIED,
                0,
                "the hand-over says its position was carried across a restart"
            );
        }
        assert_eq!(
            done.status, 0,
            "a gap-free window's position is not carried"
        );
    }
}
