//! Mode `ldv-beam`: the navigation half with the beam-level filter (`ldvnav_nav::kf_beam`):
//! each beam's own Doppler measurement, zero lateral velocity, ZUPTs at stops, the
//! LDV scale and mounting estimated online, per-beam fault detection and exclusion, optional
//! GNSS aiding and a recording for the fixed-interval smoother (`ldvnav run --smooth`).
//!
//! # The alignment window is re-navigated
//! The in-motion alignment (eq 8–24) needs the LDV velocity in the IMU frame, so it runs with
//! whatever calibration is configured (none, in the online-calibration case), and its window
//! track is dead reckoning with that calibration: 0.13 % scale error over the replica's 2.3 km
//! window is 3 m. This navigator therefore buffers the samples it sees before the hand-over and,
//! when the COMPLETE solution arrives, starts the filter at the window's *first* track epoch
//! (attitude from the aligned attitude history, the known start position) and runs it over the
//! buffered window before going live. The window is then filtered like the rest of the drive,
//! and its outputs are published at the hand-over, exactly when the aligner publishes its
//! track: nothing uses data from the future.
//!
//! The aligner's heading does not inherit the unknown mounting heading: it rests on the Earth
//! rate in the gravity integral, and the LDV velocity only removes the vehicle's own
//! acceleration (replica seed 1: 0.006° heading error with the 0.56° mounting not calibrated).
//! So P₀ keeps the attitude and the mounting uncorrelated; telling the filter that the
//! alignment had absorbed the mounting (φ_U = δψ_m) made it move a correct heading by 0.2°.

use std::collections::VecDeque;

use ldvnav_nav::attitude::{Euler, quat_from_array, quat_to_array, quat_to_euler, rotvec_to_quat};
use ldvnav_nav::dr::DeadReckoner;
use ldvnav_nav::earth::Geodetic;
use ldvnav_nav::kf::{Checkpoint, FilterError, idx};
use ldvnav_nav::kf_beam::{
    BeamConfig, BeamFilter, BeamReport, Decision, GnssFix, NB, aug, component,
};
use ldvnav_nav::ldv::{self, mounting_dcm};
use ldvnav_nav::mech::Mechanization;
use ldvnav_nav::smoother::{self, Smoothed};
use ldvnav_nav::state::NavState;
use ldvnav_samples::{
    AlignmentSolution, FilterStatus, GpsFix, ImuIncrement, LdvDoppler, NavSolution, align_phase,
    filter_decision, gps_status, ldv_status, nav_health, nav_mode,
};
use nalgebra::{SMatrix, SVector, Vector3};

use crate::frontend::{Frontend, LdvReading};
use crate::gap::{self, GapBridge};
use crate::navigator::{FilterEstimates, StartError, solution_of};
use crate::stamps::{Pacer, Step};
use crate::{Counters, FusionConfig, FusionError, Navigator, Outputs, SampleError, kf_config};
use ldvnav_nav::state::Increment;

/// Samples kept before the hand-over, in alignment windows: a window spans its driving time
/// plus the stops inside it (324 s for the replica's 300 s), so several windows' worth [-].
const BUFFER_WINDOWS: f64 = 4.0;

#[derive(Debug, Clone, Copy)]
enum Buffered {
    Imu(ImuIncrement),
    Ldv(LdvDoppler),
    Gps(GpsFix),
}

impl Buffered {
    fn t_ns(&self) -> u64 {
        match self {
            Buffered::Imu(s) => s.t_ns,
            Buffered::Ldv(s) => s.t_ns,
            Buffered::Gps(s) => s.t_ns,
        }
    }
}

/// A smoother mark: the forward filter's correction at that LDV epoch (the navigation
/// solution stamped at the epoch was published before it).
#[derive(Debug, Clone, Copy)]
struct Mark {
    t_ns: u64,
    correction: SVector<f64, NB>,
}

struct Running {
    fe: Frontend,
    /// Measurement-instant order (`stamps`).
    pacer: Pacer<(LdvDoppler, LdvReading)>,
    mech: Mechanization,
    filter: BeamFilter,
    dr: DeadReckoner,
    last_ldv_ns: u64,
    /// Last LDV epoch at which a beam or the stop's zero velocity was used [ns]: the lateral
    /// constraint alone does not make the solution aided (the along-track error is then free).
    last_aided_ns: u64,
    /// Last GNSS fix fused (`beam.gnss_aiding`) [ns].
    last_fix_ns: Option<u64>,
    /// Resumed from a snapshot: the first IMU sample bridges the outage.
    bridge_pending: bool,
    /// Solutions before this time carry `RESUMED` [ns].
    resumed_until_ns: u64,
    /// IMU gaps (`crate::gap`).
    gap: GapBridge,
    next_mark_ns: u64,
    marks: Vec<Mark>,
}

/// The beam-level navigation half (see the module documentation).
pub struct BeamNavigator {
    cfg: FusionConfig,
    fe: Frontend,
    smoothing: bool,
    buffer: VecDeque<Buffered>,
    run: Option<Box<Running>>,
    nav_seq: u64,
    status_seq: u64,
    ldv_gated: u64,
    covariance_repairs: u64,
}

/// The smoother's result: one entry per mark, in time order.
#[derive(Debug, Clone, Default)]
pub struct Smoothing {
    /// Mark time, the smoothed error of the forward state just after that epoch's feedback,
    /// and the forward correction applied at that epoch.
    marks: Vec<(u64, Smoothed<NB>, SVector<f64, NB>)>,
}

impl Smoothing {
    /// Number of marks.
    pub fn len(&self) -> usize {
        self.marks.len()
    }

    /// True without marks.
    pub fn is_empty(&self) -> bool {
        self.marks.is_empty()
    }

    /// Smoothed LDV calibration at each mark: (t_ns, [k, θ_m, ψ_m] corrections to subtract
    /// from the forward estimates, their smoothed 1σ).
    pub fn calibration_corrections(&self) -> Vec<(u64, [f64; 3], [f64; 3])> {
        let ix = [aug::SCALE, aug::MOUNT_PITCH, aug::MOUNT_HEADING];
        self.marks
            .iter()
            .map(|(t, s, _)| {
                (
                    *t,
                    ix.map(|i| s.error[i]),
                    ix.map(|i| s.p[(i, i)].max(0.0).sqrt()),
                )
            })
            .collect()
    }

    /// Applies the smoothed corrections to forward navigation solutions (any order; those
    /// outside the marked span are left alone). A solution at time t between marks j and j+1
    /// gets the correction interpolated between ê_j (state after the feedback at j) and
    /// ê_j+1 + c_j+1 (the forward correction c at j+1: the solution stamped at an LDV epoch is
    /// the state before that epoch's feedback). The forward filter's own, much smaller,
    /// corrections at the epochs in between are not undone.
    pub fn apply(&self, nav: &mut [NavSolution]) {
        if self.marks.len() < 2 {
            return;
        }
        let t0 = self.marks[0].0;
        let t1 = self.marks[self.marks.len() - 1].0;
        for s in nav.iter_mut() {
            if s.t_ns <= t0 || s.t_ns > t1 || s.mode != nav_mode::LDV_BEAM {
                continue;
            }
            let j = self.marks.partition_point(|m| m.0 < s.t_ns) - 1;
            let (ta, a, _) = &self.marks[j];
            let (tb, b, cb) = &self.marks[j + 1];
            let w = (s.t_ns - ta) as f64 / (tb - ta) as f64;
            let e = a.error * (1.0 - w) + (b.error + cb) * w;
            let pos_var = a.p.diagonal() * (1.0 - w) + b.p.diagonal() * w;
            correct_solution(s, &e, &pos_var);
        }
    }
}

fn correct_solution(s: &mut NavSolution, e: &SVector<f64, NB>, var: &SVector<f64, NB>) {
    s.lat_rad -= e[idx::LAT];
    s.lon_rad -= e[idx::LON];
    s.height_m -= e[idx::HGT];
    for k in 0..3 {
        s.vel_enu_m_per_s[k] -= e[idx::VEL + k];
    }
    let phi = Vector3::new(e[idx::ATT], e[idx::ATT + 1], e[idx::ATT + 2]);
    let q = rotvec_to_quat(&phi) * quat_from_array(&s.q_nb);
    let eul = quat_to_euler(&q);
    s.q_nb = quat_to_array(&q);
    s.pitch_rad = eul.pitch_rad;
    s.roll_rad = eul.roll_rad;
    s.heading_rad = eul.heading_rad();
    let (rm, rn) = ldvnav_nav::earth::radii(s.lat_rad);
    let sd = |i: usize| var[i].max(0.0).sqrt();
    s.pos_std_enu_m = [
        sd(idx::LON) * (rn + s.height_m) * s.lat_rad.cos().abs(),
        sd(idx::LAT) * (rm + s.height_m),
        sd(idx::HGT),
    ];
    for k in 0..3 {
        s.vel_std_enu_m_per_s[k] = sd(idx::VEL + k);
        s.att_std_rad[k] = sd(idx::ATT + k);
    }
}

impl BeamNavigator {
    /// A navigator waiting for its hand-over; `smoothing` records the forward pass for
    /// [`BeamNavigator::smoothing`].
    pub fn new(cfg: FusionConfig, smoothing: bool) -> Result<Self, FusionError> {
        BeamFilter::new(beam_config(&cfg, &Euler::default()), &cfg.start)
            .map_err(|e| FusionError::Filter(e.to_string()))?;
        Ok(Self {
            fe: Frontend::new(&cfg),
            cfg,
            smoothing,
            buffer: VecDeque::new(),
            run: None,
            nav_seq: 0,
            status_seq: 0,
            ldv_gated: 0,
            covariance_repairs: 0,
        })
    }

    /// True once started.
    pub fn is_navigating(&self) -> bool {
        self.run.is_some()
    }

    /// Counters since the hand-over.
    pub fn counters(&self) -> Counters {
        let fe = self
            .run
            .as_ref()
            .map_or(self.fe.counters, |r| r.fe.counters);
        Counters {
            ldv_gated: self.ldv_gated,
            covariance_repairs: self.covariance_repairs,
            ..fe
        }
    }

    /// The navigation state after the last sample (after the hand-over).
    pub fn state(&self) -> Option<NavState> {
        self.run.as_ref().map(|r| *r.mech.state())
    }

    /// The filter (after the hand-over), for its calibration estimates and faults.
    pub fn filter(&self) -> Option<&BeamFilter> {
        self.run.as_ref().map(|r| &r.filter)
    }

    fn buffer(&mut self, b: Buffered) {
        let keep_ns = (self.cfg.align.window_s * BUFFER_WINDOWS * 1e9) as u64;
        let t = b.t_ns();
        self.buffer.push_back(b);
        while self.buffer.front().is_some_and(|f| f.t_ns() + keep_ns < t) {
            self.buffer.pop_front();
        }
    }

    /// One IMU sample.
    pub fn push_imu(&mut self, s: &ImuIncrement, out: &mut Outputs) -> Result<(), SampleError> {
        match self.run.as_deref_mut() {
            None => {
                self.fe.imu(s)?;
                self.buffer(Buffered::Imu(*s));
                Ok(())
            }
            Some(r) => {
                let steps = r.arrive_imu(s)?;
                self.run_steps(steps, out)
            }
        }
    }

    /// Runs paced steps in order (after the hand-over); the first error is returned, the rest
    /// still run.
    fn run_steps(
        &mut self,
        mut steps: Vec<Step<(LdvDoppler, LdvReading)>>,
        out: &mut Outputs,
    ) -> Result<(), SampleError> {
        let result = self.run_steps_in(&mut steps, out);
        if let Some(r) = self.run.as_deref_mut() {
            r.pacer.recycle(steps);
        }
        result
    }

    fn run_steps_in(
        &mut self,
        steps: &mut Vec<Step<(LdvDoppler, LdvReading)>>,
        out: &mut Outputs,
    ) -> Result<(), SampleError> {
        let mut result = Ok(());
        let smoothing = self.smoothing;
        for step in steps.drain(..) {
            let Some(r) = self.run.as_deref_mut() else {
                break;
            };
            let r = match step {
                Step::Imu { s, inc, end } => r.imu_step(&s, &inc, end, self.nav_seq).map(|sol| {
                    if let Some(sol) = sol {
                        self.nav_seq += 1;
                        out.nav.push(sol);
                    }
                }),
                Step::Ldv {
                    t_ns,
                    item: (s, reading),
                } => {
                    // Inside an IMU gap the state is bridged to the instant first, and the
                    // stream gets the bridged solution there.
                    let bridged = r.bridge_gap_to(t_ns, self.nav_seq).map(|sol| {
                        if let Some(sol) = sol {
                            self.nav_seq += 1;
                            out.nav.push(sol);
                        }
                    });
                    let Some(r) = self.run.as_deref_mut() else {
                        break;
                    };
                    bridged.and(
                        r.ldv_step(&self.cfg, t_ns, &s, reading, smoothing)
                            .map(|x| {
                                if let Some((rep, status)) = x {
                                    self.account(&rep, status, out);
                                }
                            }),
                    )
                }
            };
            if result.is_ok() {
                result = r;
            }
        }
        result
    }

    /// One LDV sample.
    pub fn push_ldv(&mut self, s: &LdvDoppler, out: &mut Outputs) -> Result<(), SampleError> {
        // One bad beam masks that beam, not the sample (`frontend::screen_ldv`).
        let (s, masked) = crate::frontend::screen_ldv(&self.cfg, s);
        let used = self.push_ldv_screened(&s, out);
        let fe = match self.run.as_deref_mut() {
            Some(r) => &mut r.fe,
            None => &mut self.fe,
        };
        fe.beam_masked(used, masked)
    }

    fn push_ldv_screened(&mut self, s: &LdvDoppler, out: &mut Outputs) -> Result<(), SampleError> {
        let Some(r) = self.run.as_deref_mut() else {
            self.fe.ldv(&self.cfg, s)?;
            self.buffer(Buffered::Ldv(*s));
            return Ok(());
        };
        let steps = r.arrive_ldv(&self.cfg, s)?;
        self.run_steps(steps, out)
    }

    /// One GNSS fix: fused when `beam.gnss_aiding` is on, otherwise ignored.
    pub fn push_gps(&mut self, s: &GpsFix) -> Result<(), SampleError> {
        match self.run.as_deref_mut() {
            None => {
                self.buffer(Buffered::Gps(*s));
                Ok(())
            }
            Some(r) => r.gps(&self.cfg, s),
        }
    }

    fn account(&mut self, rep: &BeamReport, mut status: FilterStatus, out: &mut Outputs) {
        status.seq = self.status_seq;
        self.status_seq += 1;
        let rejected = rep
            .components
            .iter()
            .filter(|c| matches!(c.decision, Decision::Rejected | Decision::Excluded))
            .count() as u64;
        self.ldv_gated += rejected;
        if rep.covariance_repaired {
            self.covariance_repairs += 1;
        }
        status.rejections_total = self.ldv_gated;
        out.status.push(status);
    }

    /// Starts from the COMPLETE solution among `align` (with the window's TRACK epochs before
    /// it) and re-navigates the buffered window. Outputs of the window go to `out`.
    pub fn start(
        &mut self,
        align: &[AlignmentSolution],
        out: &mut Outputs,
    ) -> Result<(), StartError> {
        if self.run.is_some() {
            return Err(StartError::AlreadyNavigating);
        }
        let Some(a) = align.iter().rfind(|a| a.phase == align_phase::COMPLETE) else {
            return Err(StartError::NotComplete {
                seq: align.last().map_or(0, |a| a.seq),
                phase: align.last().map_or(0, |a| a.phase),
            });
        };
        // Validates the hand-over exactly as the velocity navigator does.
        Navigator::new(self.cfg)
            .map_err(|e| StartError::Invalid {
                seq: a.seq,
                why: e.to_string(),
            })?
            .start(a)?;
        // The first track epoch the buffer still covers (all of them unless the window was
        // longer than the buffer).
        let covered_ns = self
            .buffer
            .front()
            .map_or(a.t_ns, |b| b.t_ns())
            .max(a.window_start_ns);
        let first = align
            .iter()
            .find(|t| t.phase == align_phase::TRACK && t.t_ns >= covered_ns)
            .unwrap_or(a);
        let state = NavState {
            t_ns: first.t_ns,
            pos: Geodetic {
                lat_rad: first.lat_rad,
                lon_rad: first.lon_rad,
                height_m: first.height_m,
            },
            vel_enu: Vector3::from(first.vel_enu_m_per_s),
            q_nb: quat_from_array(&first.q_nb),
        };
        let mut bc = beam_config(&self.cfg, &self.cfg.ldv.mounting);
        bc.kf.initial.att_rad = Vector3::from(a.att_std_rad);
        // At the window's first epoch the position is the known start, not a dead-reckoned
        // one: the window's position σ does not apply.
        bc.kf.initial.pos_m = Vector3::repeat(self.cfg.beam.start_position_sigma_m);
        let buffered: Vec<Buffered> = self.buffer.drain(..).collect();
        let invalid = |e: FilterError| StartError::Invalid {
            seq: a.seq,
            why: e.to_string(),
        };
        let mut state = state;
        let mut restore = None;
        if buffered.iter().any(|b| b.t_ns() > state.t_ns) {
            // Two passes over the window. The first is filtered and smoothed back to the
            // window's start, and its navigation discarded; the second starts from that
            // smoothed initial state — attitude, velocity, biases and LDV calibration — and
            // navigates the window. Why: the aligner reports one σ whatever its window held
            // (0.05° of heading), but with beam dropouts its heading came out 0.34° off on the
            // replica's dropout drive, and the first ~100 s ran on the installation priors of
            // the calibration (0.4° of beam-plane pitch is 0.4 % of a lone beam's speed). The
            // second pass sees the same data again, so the refined σ are doubled (capped at the
            // prior) to keep from counting them twice at full weight.
            // The first pass does not trust the aligner's heading σ, a configured number that
            // says nothing about the window it aligned on: it widens it by the mounting-heading
            // prior, the error of an alignment that took the direction of travel for the IMU's
            // heading. A wide prior only slows the first pass, and the smoother then fixes the
            // window-start heading from the whole window. With the aligner's 0.05° the first
            // pass could not move a 0.34° error far (dropout seeds 1 and 5: 1.52 and 1.69 m
            // max error; widened: 0.62 and 0.51 m; no dropouts: 0.70 → 0.69 m).
            // Nor does it trust the configured tilt σ (0.01°): after a short window the tilt
            // is off by far more (smoke drive, 60 s: ≈ 0.5° at the window's start). With the
            // tilt held at 0.01° the lateral and beam innovations grew by g·0.5° per second
            // from the first epoch, at walking speed, where only the calibration states were
            // free to absorb them: the scale ran to −2.8 %, the mounting heading to −10°, and
            // the bias test then excluded one beam after the other (105 m of error, against
            // 14.6 m with the floor, which is the 60 s window's heading error and no filter's).
            let mut bc1 = bc;
            bc1.kf.initial.att_rad.z = bc1.kf.initial.att_rad.z.hypot(bc.mount_sigma0_rad[1]);
            let tilt = self.cfg.beam.first_pass_tilt_sigma_rad;
            bc1.kf.initial.att_rad.x = bc1.kf.initial.att_rad.x.max(tilt);
            bc1.kf.initial.att_rad.y = bc1.kf.initial.att_rad.y.max(tilt);
            self.begin(bc1, &state, true, None, &buffered, &mut Outputs::default())
                .map_err(invalid)?;
            let sm = self.smoothing();
            if let Some((t0, s0, _)) = sm.marks.first()
                && *t0 == state.t_ns
            {
                let e = &s0.error;
                ldvnav_nav::kf::correct_state(&mut state, e);
                bc.scale0 -= e[aug::SCALE];
                bc.mounting0.pitch_rad -= e[aug::MOUNT_PITCH];
                bc.mounting0.yaw_rad -= e[aug::MOUNT_HEADING];
                // Heading and the calibration take the smoothed σ, doubled; the other states
                // keep their prior: the smoothed tilt σ would hand the filter's overconfidence
                // about unmodelled IMU errors (misalignment in turns: see the NEES test) to the
                // second pass — all of P smoothed gave 1.5 m instead of 0.7 m on seed 1.
                let prior = *BeamFilter::new(bc, &state.pos).map_err(invalid)?.kf().p0();
                let mut p = prior;
                let refined = [
                    idx::ATT + 2,
                    aug::SCALE,
                    aug::MOUNT_PITCH,
                    aug::MOUNT_HEADING,
                ];
                for &i in &refined {
                    for &j in &refined {
                        p[(i, j)] = 4.0 * s0.p[(i, j)];
                    }
                }
                for &i in &refined {
                    let f = (prior[(i, i)] / p[(i, i)]).min(1.0).sqrt();
                    p.row_mut(i).scale_mut(f);
                    p.column_mut(i).scale_mut(f);
                }
                restore = Some(Checkpoint {
                    p,
                    gyro_bias_rad_per_s: Vector3::new(e[9], e[10], e[11]),
                    accel_bias_m_per_s2: Vector3::new(e[12], e[13], e[14]),
                });
            }
            self.run = None;
            self.nav_seq = 0;
            self.status_seq = 0;
            self.ldv_gated = 0;
            self.covariance_repairs = 0;
        }
        self.begin(bc, &state, self.smoothing, restore.as_ref(), &buffered, out)
            .map_err(invalid)
    }

    /// Starts the filter at `state` and navigates the buffered samples after it.
    fn begin(
        &mut self,
        bc: BeamConfig,
        state: &NavState,
        smoothing: bool,
        restore: Option<&Checkpoint<NB>>,
        buffered: &[Buffered],
        out: &mut Outputs,
    ) -> Result<(), FilterError> {
        let mut filter = BeamFilter::new(bc, &state.pos)?;
        if let Some(cp) = restore {
            filter.kf_mut().restore(cp)?;
        }
        if smoothing {
            filter.kf_mut().enable_smoothing(state.t_ns);
        }
        let mut run = Box::new(Running {
            fe: Frontend::new(&self.cfg),
            pacer: crate::navigator::paced(&self.cfg),
            mech: Mechanization::new(*state),
            filter,
            dr: DeadReckoner::new(state.pos, state.t_ns),
            last_ldv_ns: state.t_ns,
            last_aided_ns: state.t_ns,
            last_fix_ns: None,
            bridge_pending: false,
            resumed_until_ns: 0,
            gap: GapBridge::default(),
            next_mark_ns: state.t_ns + self.cfg.beam.smoother_mark_ns,
            marks: vec![Mark {
                t_ns: state.t_ns,
                correction: SVector::zeros(),
            }],
        });
        // Seed the run's front end with the samples up to the start epoch (rate history,
        // standstill, time order), then navigate the rest.
        for b in buffered.iter().filter(|b| b.t_ns() <= state.t_ns) {
            match b {
                Buffered::Imu(s) => {
                    let _ = run.fe.imu(s);
                }
                Buffered::Ldv(s) => {
                    let _ = run.fe.ldv(&self.cfg, s);
                }
                Buffered::Gps(_) => {}
            }
        }
        self.run = Some(run);
        let smoothing_before = self.smoothing;
        self.smoothing = smoothing;
        for b in buffered.iter().filter(|b| b.t_ns() > state.t_ns) {
            // The buffered samples passed the front end's checks once already.
            let _ = match b {
                Buffered::Imu(s) => self.push_imu(s, out),
                Buffered::Ldv(s) => self.push_ldv(s, out),
                Buffered::Gps(s) => self.push_gps(s),
            };
        }
        self.smoothing = smoothing_before;
        // Gaps in the seeded history and the re-navigated window are the aligner's to count
        // (the velocity navigator's counters start at the hand-over too).
        if let Some(r) = self.run.as_deref_mut() {
            let c = &mut r.fe.counters;
            (c.imu_gaps, c.imu_gap_ns, c.imu_stale, c.ldv_gaps) = (0, 0, 0, 0);
        }
        Ok(())
    }

    /// Runs the smoother's backward pass over everything recorded (needs `smoothing`).
    pub fn smoothing(&mut self) -> Smoothing {
        let Some(r) = self.run.as_deref_mut() else {
            return Smoothing::default();
        };
        let intervals = r.filter.kf_mut().take_smoother_intervals();
        let sm = smoother::smooth(&intervals);
        Smoothing {
            marks: sm
                .into_iter()
                .zip(&r.marks)
                .map(|(s, m)| (m.t_ns, s, m.correction))
                .collect(),
        }
    }
}

impl Running {
    /// An IMU sample in: checked, then paced.
    fn arrive_imu(
        &mut self,
        s: &ImuIncrement,
    ) -> Result<Vec<Step<(LdvDoppler, LdvReading)>>, SampleError> {
        let inc = self.fe.imu(s)?;
        let mut steps = self.pacer.buffer();
        self.pacer.push_imu(s, &inc, &mut steps);
        Ok(steps)
    }

    /// An LDV sample in: checked, then paced.
    fn arrive_ldv(
        &mut self,
        cfg: &FusionConfig,
        s: &LdvDoppler,
    ) -> Result<Vec<Step<(LdvDoppler, LdvReading)>>, SampleError> {
        let reading = self.fe.ldv(cfg, s)?;
        let mut steps = self.pacer.buffer();
        if !self.pacer.push_ldv(s.t_ns, (*s, reading), &mut steps) {
            self.fe.counters.ldv_stale += 1;
        }
        Ok(steps)
    }

    /// A SINS step over an increment or a part of one; at the IMU epoch, the solution.
    fn imu_step(
        &mut self,
        s: &ImuIncrement,
        inc: &Increment,
        end: bool,
        seq: u64,
    ) -> Result<Option<NavSolution>, SampleError> {
        if s.t_ns <= self.mech.state().t_ns {
            // Already in the state (a resumed filter gets its producer's recent history), or
            // a state bridged across an IMU gap past it.
            if self.gap.health(self.mech.state().t_ns) != 0 {
                self.fe.counters.imu_stale += 1;
            }
            return Ok(None);
        }
        if self.bridge_pending {
            self.bridge_pending = false;
            self.resumed_until_ns = s.t_ns + crate::navigator::RESUMED_FLAG_NS;
            crate::navigator::bridge(
                &mut self.mech,
                self.filter.kf_mut(),
                s.t_ns.saturating_sub(s.interval_ns),
            );
        }
        let period_ns = self.fe.imu_period_ns;
        let Some(inc) = gap::prepare_increment(
            &mut self.gap,
            &mut self.mech,
            self.filter.kf_mut(),
            s,
            inc,
            period_ns,
        )
        .map_err(|e| SampleError::Filter {
            t_ns: s.t_ns,
            why: e.to_string(),
        })?
        else {
            return Ok(None);
        };
        let st = crate::navigator::sins_step(&mut self.mech, self.filter.kf_mut(), s, &inc)?;
        self.gap.after_increment(&self.mech, inc.dt_s);
        Ok(end.then(|| self.solution(&st, seq)))
    }

    /// An LDV instant inside an IMU gap (`gap::gap_ahead`): the state bridged there, and its
    /// solution (flagged `IMU_GAP`).
    fn bridge_gap_to(&mut self, t_ns: u64, seq: u64) -> Result<Option<NavSolution>, SampleError> {
        let period_ns = self.fe.imu_period_ns;
        if t_ns <= self.last_ldv_ns
            || !gap::gap_ahead(self.mech.state().t_ns, t_ns, period_ns, self.gap.is_open())
        {
            return Ok(None);
        }
        self.gap
            .bridge_to(&mut self.mech, self.filter.kf_mut(), t_ns, period_ns, None)
            .map_err(|e| SampleError::Filter {
                t_ns,
                why: e.to_string(),
            })?;
        let st = *self.mech.state();
        Ok(Some(self.solution(&st, seq)))
    }

    fn solution(&self, st: &NavState, seq: u64) -> NavSolution {
        let kf = self.filter.kf();
        let recent = self.last_aided_ns + 1_000_000_000 >= st.t_ns;
        // Inside an IMU gap the solution is the LDV's dead reckoning at a held attitude:
        // neither aided nor coasting SINS.
        let mut health = if self.gap.is_open() {
            0
        } else if recent && kf.pending_s() < 1.0 {
            nav_health::LDV_AIDING
        } else {
            nav_health::COASTING
        };
        health |= self.gap.health(st.t_ns);
        if kf.health().last_step_repaired {
            health |= nav_health::COVARIANCE_REPAIRED;
        }
        health |= self.fe.input_health(st.t_ns);
        if st.t_ns < self.resumed_until_ns {
            health |= nav_health::RESUMED;
        }
        if self
            .last_fix_ns
            .is_some_and(|t| st.t_ns.saturating_sub(t) <= crate::gnss::COAST_AFTER_NS)
        {
            health |= nav_health::GNSS_AIDING;
        }
        // Fault exclusion in the solution itself, so a consumer of the navigation stream alone
        // sees it (the filter status carries the per-epoch decisions).
        let [fwd, bwd] = self.filter.excluded();
        if fwd.is_some() {
            health |= nav_health::FWD_BEAM_EXCLUDED;
        }
        if bwd.is_some() {
            health |= nav_health::BWD_BEAM_EXCLUDED;
        }
        let est = FilterEstimates {
            sigmas: kf.sigmas(&st.pos),
            gyro_bias: kf.gyro_bias(),
            accel_bias: kf.accel_bias(),
        };
        solution_of(
            st,
            &self.dr.position(),
            &est,
            nav_mode::LDV_BEAM,
            health,
            seq,
        )
    }

    /// One LDV measurement at its instant `t_ns`, the state propagated there.
    fn ldv_step(
        &mut self,
        cfg: &FusionConfig,
        t_ns: u64,
        s: &LdvDoppler,
        reading: LdvReading,
        smoothing: bool,
    ) -> Result<Option<(BeamReport, FilterStatus)>, SampleError> {
        if t_ns <= self.last_ldv_ns {
            return Ok(None);
        }
        self.last_ldv_ns = t_ns;
        let fwd = s.status & ldv_status::FWD_VALID != 0;
        let bwd = s.status & ldv_status::BWD_VALID != 0;
        // A stop: the front end's standstill, and really no beam at all (one beam valid at low
        // speed is a dropout of the other, not a stop).
        let standstill = reading == LdvReading::Standstill && !fwd && !bwd;
        let rate = self.fe.rate_at(t_ns);
        let mut st = *self.mech.state();
        let f_hz = [
            fwd.then_some(s.doppler_fwd_hz),
            bwd.then_some(s.doppler_bwd_hz),
        ];
        let rep = self
            .filter
            .update_ldv(&mut st, &rate, f_hz, standstill)
            .map_err(|e| crate::ldv_error(s, e))?;
        *self.mech.state_mut() = st;
        let used = [component::FWD, component::BWD, component::ZUPT]
            .iter()
            .any(|&i| rep.components[i].decision == Decision::Accepted);
        if used {
            self.last_aided_ns = t_ns;
        }
        self.dead_reckon(cfg, t_ns, s, &st, &rate, standstill);
        if smoothing && t_ns >= self.next_mark_ns {
            self.filter.kf_mut().smoother_mark(t_ns);
            self.marks.push(Mark {
                t_ns,
                correction: SVector::from_column_slice(&rep.correction),
            });
            self.next_mark_ns += cfg.beam.smoother_mark_ns;
        }
        let status = self.status(t_ns, &rep);
        Ok(Some((rep, status)))
    }

    /// The parallel dead reckoner: SINS attitude with the 2-D LDV velocity, calibrated with
    /// the filter's current scale and mounting estimates.
    fn dead_reckon(
        &mut self,
        cfg: &FusionConfig,
        t_ns: u64,
        s: &LdvDoppler,
        st: &NavState,
        rate: &Vector3<f64>,
        standstill: bool,
    ) {
        let c_nb = st.q_nb.to_rotation_matrix().into_inner();
        let both = s.status & ldv_status::BOTH_VALID == ldv_status::BOTH_VALID;
        let v_b = if standstill {
            Vector3::zeros()
        } else if both {
            let v_l = cfg
                .ldv
                .geometry
                .velocity_2d(s.doppler_fwd_hz, s.doppler_bwd_hz)
                / (1.0 + self.filter.scale());
            let w_nb = ldvnav_nav::kf::omega_nb_body(
                &(rate - self.filter.kf().gyro_bias()),
                &c_nb,
                &st.pos,
                &st.vel_enu,
            );
            ldv::imu_body_velocity(
                &v_l,
                &mounting_dcm(&self.filter.mounting()),
                &w_nb,
                &cfg.ldv.lever_arm_b,
                ldv::MEASURED_AXES_2D,
            )
        } else {
            return;
        };
        let _ = self.dr.update(t_ns, &c_nb, &v_b);
    }

    fn status(&self, t_ns: u64, rep: &BeamReport) -> FilterStatus {
        let f = &self.filter;
        let sig = f.calibration_sigmas();
        let m = f.mounting();
        let mut status = FilterStatus {
            t_ns,
            num_components: 4,
            gate_threshold: f.config().fde.gate_nis,
            nis: rep.nis,
            updates_total: self.fe.counters.ldv_ok,
            ldv_calibration: [f.scale(), m.pitch_rad, m.yaw_rad],
            ldv_calibration_std: sig,
            ..Default::default()
        };
        if self.gap.health(t_ns) != 0 {
            status.decisions |= filter_decision::IMU_GAP;
        }
        for (i, c) in rep.components.iter().enumerate() {
            status.innovation[i] = c.innovation;
            status.innovation_std[i] = c.std;
            let i = i as u32;
            status.decisions |= match c.decision {
                Decision::Absent => 0,
                Decision::Accepted => filter_decision::accepted(i),
                Decision::Rejected => filter_decision::rejected(i),
                Decision::Excluded => filter_decision::excluded(i),
            };
        }
        for (i, fault) in rep.excluded.iter().enumerate() {
            if fault.is_some() {
                status.decisions |= filter_decision::excluded(i as u32);
            }
        }
        status
    }

    fn gps(&mut self, cfg: &FusionConfig, s: &GpsFix) -> Result<(), SampleError> {
        if !cfg.beam.gnss_aiding || s.status & gps_status::POSITION_VALID == 0 {
            return Ok(());
        }
        let fix = GnssFix {
            pos: Geodetic {
                lat_rad: s.lat_rad,
                lon_rad: s.lon_rad,
                height_m: s.height_m,
            },
            vel_enu: (s.status & gps_status::VELOCITY_VALID != 0)
                .then(|| Vector3::from(s.vel_enu_m_per_s)),
            pos_std_m: Vector3::from(s.pos_std_enu_m),
            vel_std_m_per_s: cfg.beam.gnss_velocity_sigma_m_per_s,
        };
        let rate = self.fe.rate_at(s.t_ns);
        let mut st = *self.mech.state();
        self.filter
            .update_gnss(&mut st, &fix, &cfg.beam.gnss_lever_arm_b, &rate, true)
            .map_err(|e| SampleError::Filter {
                t_ns: s.t_ns,
                why: e.to_string(),
            })?;
        *self.mech.state_mut() = st;
        self.last_fix_ns = Some(s.t_ns);
        Ok(())
    }
}

/// The beam filter's configuration from the pipeline's: IMU part as the 15-state filter, LDV
/// from the spec sheet, starting from the configured calibration (scale k̂ = 1/k_cal − 1: the
/// calibration file's k multiplies velocities) and `mounting`.
impl BeamNavigator {
    /// The state to resume from after a restart: navigation state, the 18-state covariance,
    /// biases, the LDV calibration and the dead-reckoned position. Fault-exclusion state is
    /// not kept: a resumed filter judges both beams afresh.
    pub fn snapshot(&self) -> Option<crate::Snapshot> {
        let r = self.run.as_deref()?;
        let m = r.filter.mounting();
        Some(crate::Snapshot::capture(
            r.mech.state(),
            &r.filter.kf().checkpoint(),
            &r.dr.position(),
            [self.nav_seq, self.status_seq],
            Some([r.filter.scale(), m.pitch_rad, m.yaw_rad]),
        ))
    }

    /// Resumes from a snapshot instead of re-navigating an alignment window (a restarted
    /// filter process); the first IMU sample bridges the outage as the velocity navigator's
    /// does.
    pub fn resume(&mut self, s: &crate::Snapshot) -> Result<(), StartError> {
        if self.run.is_some() {
            return Err(StartError::AlreadyNavigating);
        }
        let invalid = |why: String| StartError::Invalid {
            seq: s.nav_seq,
            why,
        };
        let Some([k, pitch, yaw]) = s.ldv_calibration else {
            return Err(invalid(
                "not a beam-level snapshot (no LDV calibration)".into(),
            ));
        };
        if s.p.len() != NB * NB {
            return Err(invalid(format!("covariance is not {NB} × {NB}")));
        }
        let state = NavState {
            t_ns: s.t_ns,
            pos: Geodetic {
                lat_rad: s.pos[0],
                lon_rad: s.pos[1],
                height_m: s.pos[2],
            },
            vel_enu: Vector3::from(s.vel_enu_m_per_s),
            q_nb: quat_from_array(&s.q_nb),
        };
        let mut bc = beam_config(&self.cfg, &self.cfg.ldv.mounting);
        bc.scale0 = k;
        bc.mounting0 = Euler {
            pitch_rad: pitch,
            yaw_rad: yaw,
            ..bc.mounting0
        };
        let mut filter = BeamFilter::new(bc, &state.pos).map_err(|e| invalid(e.to_string()))?;
        filter
            .kf_mut()
            .restore(&Checkpoint {
                p: SMatrix::<f64, NB, NB>::from_column_slice(&s.p),
                gyro_bias_rad_per_s: Vector3::from(s.gyro_bias_rad_per_s),
                accel_bias_m_per_s2: Vector3::from(s.accel_bias_m_per_s2),
            })
            .map_err(|e| invalid(e.to_string()))?;
        let dr_pos = Geodetic {
            lat_rad: s.dr_pos[0],
            lon_rad: s.dr_pos[1],
            height_m: s.dr_pos[2],
        };
        self.run = Some(Box::new(Running {
            fe: Frontend::new(&self.cfg),
            pacer: crate::navigator::paced(&self.cfg),
            mech: Mechanization::new(state),
            filter,
            dr: DeadReckoner::new(dr_pos, s.t_ns),
            last_ldv_ns: s.t_ns,
            last_aided_ns: s.t_ns,
            last_fix_ns: None,
            bridge_pending: true,
            resumed_until_ns: 0,
            gap: GapBridge::default(),
            next_mark_ns: u64::MAX,
            marks: Vec::new(),
        }));
        self.buffer.clear();
        self.nav_seq = s.nav_seq;
        self.status_seq = s.status_seq;
        Ok(())
    }
}

fn beam_config(cfg: &FusionConfig, mounting: &Euler) -> BeamConfig {
    let b = &cfg.beam;
    BeamConfig {
        kf: kf_config(cfg),
        geometry: cfg.ldv.geometry,
        lever_arm_b_m: cfg.ldv.lever_arm_b,
        noise_rel: cfg.ldv.noise_rel,
        beam_noise_floor_m_per_s: b.beam_noise_floor_m_per_s,
        lateral_sigma_m_per_s: b.lateral_sigma_m_per_s,
        zupt_sigma_m_per_s: b.zupt_sigma_m_per_s,
        scale0: 1.0 / cfg.ldv.scale_factor - 1.0,
        scale_sigma0: b.scale_sigma,
        mounting0: *mounting,
        mount_sigma0_rad: b.mount_sigma_rad,
        scale_rw_per_sqrt_s: b.scale_rw_per_sqrt_s,
        mount_rw_rad_per_sqrt_s: b.mount_rw_rad_per_sqrt_s,
        fde: b.fde,
    }
}

/// The navigation half of the configured mode: the velocity [`Navigator`] (paper modes) or
/// the [`BeamNavigator`] (mode `ldv-beam`). [`crate::Fusion`] runs it in one process, the
/// navfilter service in its own.
pub enum NavHalf {
    /// Paper modes.
    Velocity(Box<Navigator>),
    /// Mode `ldv-beam`.
    Beam(Box<BeamNavigator>),
    /// Mode `gnss-ins` (no LDV, aligned from GNSS).
    Gnss(Box<crate::gnss::GnssNavigator>),
}

impl NavHalf {
    /// The half for `cfg.mode`; `smoothing` records the beam filter's pass for the smoother.
    pub fn new(cfg: FusionConfig, smoothing: bool) -> Result<Self, FusionError> {
        Ok(match cfg.mode {
            crate::Mode::LdvBeam | crate::Mode::LdvGnss => {
                NavHalf::Beam(Box::new(BeamNavigator::new(cfg, smoothing)?))
            }
            crate::Mode::GnssIns => NavHalf::Gnss(Box::new(crate::gnss::GnssNavigator::new(cfg)?)),
            _ => NavHalf::Velocity(Box::new(Navigator::new(cfg)?)),
        })
    }

    #[allow(missing_docs)]
    pub fn counters(&self) -> Counters {
        match self {
            NavHalf::Velocity(n) => n.counters(),
            NavHalf::Beam(n) => n.counters(),
            NavHalf::Gnss(n) => n.counters(),
        }
    }

    #[allow(missing_docs)]
    pub fn is_navigating(&self) -> bool {
        match self {
            NavHalf::Velocity(n) => n.is_navigating(),
            NavHalf::Beam(n) => n.is_navigating(),
            NavHalf::Gnss(n) => n.is_navigating(),
        }
    }

    #[allow(missing_docs)]
    pub fn push_imu(&mut self, s: &ImuIncrement, out: &mut Outputs) -> Result<(), SampleError> {
        match self {
            NavHalf::Velocity(n) => n.push_imu(s, out),
            NavHalf::Beam(n) => n.push_imu(s, out),
            NavHalf::Gnss(n) => n.push_imu(s, out),
        }
    }

    #[allow(missing_docs)]
    pub fn push_ldv(&mut self, s: &LdvDoppler, out: &mut Outputs) -> Result<(), SampleError> {
        match self {
            NavHalf::Velocity(n) => n.push_ldv(s, out),
            NavHalf::Beam(n) => n.push_ldv(s, out),
            // No LDV in this mode.
            NavHalf::Gnss(_) => Ok(()),
        }
    }

    #[allow(missing_docs)]
    pub fn push_gps(&mut self, s: &GpsFix) -> Result<(), SampleError> {
        match self {
            NavHalf::Velocity(_) => Ok(()),
            NavHalf::Beam(n) => n.push_gps(s),
            NavHalf::Gnss(n) => n.push_gps(s),
        }
    }

    /// Starts from the alignment messages of the completed window (its TRACK epochs, then the
    /// COMPLETE hand-over, as the aligner publishes them); the beam navigator's re-navigated
    /// window is appended to `out`.
    pub fn start_with(
        &mut self,
        align: &[AlignmentSolution],
        out: &mut Outputs,
    ) -> Result<(), StartError> {
        let Some(a) = align.iter().rfind(|a| a.phase == align_phase::COMPLETE) else {
            return Err(StartError::NotComplete {
                seq: align.last().map_or(0, |a| a.seq),
                phase: align.last().map_or(0, |a| a.phase),
            });
        };
        match self {
            NavHalf::Velocity(n) => n.start(a),
            NavHalf::Beam(n) => n.start(align, out),
            // Aligns itself from GNSS: an LDV alignment is not its start.
            NavHalf::Gnss(_) => Ok(()),
        }
    }

    /// The state to resume from after a restart.
    pub fn snapshot(&self) -> Option<crate::Snapshot> {
        match self {
            NavHalf::Velocity(n) => n.snapshot(),
            NavHalf::Beam(n) => n.snapshot(),
            NavHalf::Gnss(_) => None,
        }
    }

    /// Resumes from a snapshot of the same kind of navigator.
    pub fn resume(&mut self, s: &crate::Snapshot) -> Result<(), StartError> {
        match self {
            NavHalf::Velocity(n) => n.resume(s),
            NavHalf::Beam(n) => n.resume(s),
            NavHalf::Gnss(_) => Err(StartError::NotComplete {
                seq: s.nav_seq,
                phase: 0,
            }),
        }
    }

    /// True for the mode that aligns itself from GNSS (`gnss-ins`): no LDV alignment is its
    /// start, so nothing waits for one.
    pub fn aligns_itself(&self) -> bool {
        matches!(self, NavHalf::Gnss(_))
    }

    #[allow(missing_docs)]
    pub fn beam(&mut self) -> Option<&mut BeamNavigator> {
        match self {
            NavHalf::Velocity(_) | NavHalf::Gnss(_) => None,
            NavHalf::Beam(n) => Some(n),
        }
    }
}
