//! Starting the beam navigator: the alignment window is re-navigated, twice.
//!
//! The in-motion alignment (eq 8–24) needs the LDV velocity in the IMU frame, so it runs with
//! whatever calibration is configured (none, in the online-calibration case), and its window
//! track is dead reckoning with that calibration: 0.13 % scale error over the replica's 2.3 km
//! window is 3 m. The beam navigator therefore buffers the samples it sees before the hand-over and,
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

use ldvnav_nav::attitude::quat_from_array;
use ldvnav_nav::dr::DeadReckoner;
use ldvnav_nav::earth::Geodetic;
use ldvnav_nav::kf::{Checkpoint, FilterError, idx};
use ldvnav_nav::kf_beam::{BeamConfig, BeamFilter, NB, aug};
use ldvnav_nav::mech::Mechanization;
use ldvnav_nav::state::NavState;
use ldvnav_samples::{AlignmentSolution, align_phase};
use nalgebra::{SVector, Vector3};

use super::{BeamNavigator, Mark, Running, beam_config};
use crate::SampleSink;
use crate::frontend::Frontend;
use crate::gap::GapBridge;
use crate::navigator::{StartError, complete_of};
use crate::{Navigator, Outputs, SampleError};
use ldvnav_samples::Sample;

/// How one pass over the window starts: the filter's configuration, whether it records for the
/// smoother, and the covariance and biases it starts from (the first pass's smoothed ones).
struct Pass<'a> {
    bc: BeamConfig,
    smoothing: bool,
    restore: Option<&'a Checkpoint<NB>>,
}

impl BeamNavigator {
    /// Starts from the COMPLETE solution among `align` (with the window's TRACK epochs before
    /// it) and re-navigates the buffered window. Outputs of the window go to `out`, the
    /// refusals of its samples to `rejected`.
    pub fn start(
        &mut self,
        align: &[AlignmentSolution],
        out: &mut Outputs,
        rejected: &mut Vec<SampleError>,
    ) -> Result<(), StartError> {
        if self.run.is_some() {
            return Err(StartError::AlreadyNavigating);
        }
        let a = complete_of(align)?;
        // Validates the hand-over exactly as the velocity navigator does.
        Navigator::<{ ldvnav_nav::kf::N }>::new(self.cfg)
            .map_err(|source| StartError::Config { seq: a.seq, source })?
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
        // one: the window's position σ does not apply, unless that start was carried across a
        // given-up window (dead-reckoned through it).
        bc.kf.initial.pos_m = Vector3::repeat(crate::navigator::carried_position_sigma_m(
            a,
            self.cfg.beam.start_position_sigma_m,
            self.cfg.align.position_sigma_m,
        ));
        let buffered: Vec<Sample> = self.buffer.drain(..).collect();
        let invalid = |source: FilterError| StartError::Filter { seq: a.seq, source };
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
            // Its refusals are the second pass's (the same samples), reported from there.
            let mut first_pass_rejected = Vec::new();
            self.begin(
                Pass {
                    bc: bc1,
                    smoothing: true,
                    restore: None,
                },
                &state,
                &buffered,
                &mut Outputs::default(),
                &mut first_pass_rejected,
            )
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
                    gyro_z_coupling: e.fixed_rows::<3>(aug::GYRO_Z_COUPLING).into_owned(),
                });
            }
            self.run = None;
            self.nav_seq = 0;
            self.status_seq = 0;
            self.ldv_gated = 0;
            self.covariance_repairs = 0;
        }
        self.begin(
            Pass {
                bc,
                smoothing: self.smoothing,
                restore: restore.as_ref(),
            },
            &state,
            &buffered,
            out,
            rejected,
        )
        .map_err(invalid)
    }

    /// Starts the filter at `state` and navigates the buffered samples after it.
    fn begin(
        &mut self,
        pass: Pass<'_>,
        state: &NavState,
        buffered: &[Sample],
        out: &mut Outputs,
        rejected: &mut Vec<SampleError>,
    ) -> Result<(), FilterError> {
        let Pass {
            bc,
            smoothing,
            restore,
        } = pass;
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
        // Every buffered sample passed a front end's checks on its way in, and a fresh front
        // end takes the same sequence the same way.
        for b in buffered.iter().filter(|b| b.t_ns() <= state.t_ns) {
            let seeded = match b {
                Sample::Imu(s) => run.fe.imu(s).map(|_| ()),
                Sample::Ldv(s) => run.fe.ldv(&self.cfg, s).map(|_| ()),
                Sample::Gps(_) => Ok(()),
            };
            let internal = &mut run.fe.counters.internal_errors;
            crate::cannot_fail(internal, "seeding the window's front end", seeded);
        }
        self.run = Some(run);
        let smoothing_before = self.smoothing;
        self.smoothing = smoothing;
        for b in buffered.iter().filter(|b| b.t_ns() > state.t_ns) {
            // The buffered samples passed the front end's checks once already; the filter
            // can still refuse a step, as it can live.
            if let Err(e) = self.push(b, out) {
                rejected.push(e);
            }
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
}
