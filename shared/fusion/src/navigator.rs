//! The second half of the pipeline: SINS mechanization, the 15-state filter with the LDV
//! velocity update (eq 25–27) and a parallel dead reckoner, started from a hand-over
//! [`AlignmentSolution`]. Without an LDV calibration (eq 28–29) the filter carries the LDV's
//! scale and mounting errors as three more states ([`Navigator`]'s `S` = 18).
//!
//! Before the hand-over it only keeps the input bookkeeping (last time stamps, the IMU rate
//! history for the lever arm, standstill), so a navigator in another process that is handed the
//! same samples up to and including the alignment's trigger sample starts in exactly the state
//! the in-process one does. Its counters count from the hand-over.

use ldvnav_nav::attitude::Euler;
use ldvnav_nav::attitude::{quat_from_array, quat_to_array, quat_to_euler};
use ldvnav_nav::dr::DeadReckoner;
use ldvnav_nav::earth::Geodetic;
use ldvnav_nav::kf::{self, ErrorStateKf, FilterError, Gate};
use ldvnav_nav::kf_beam::{self, aug};
use ldvnav_nav::ldv;
use ldvnav_nav::mech::{Mechanization, VerticalChannel, VerticalChannelError};
use ldvnav_nav::state::{Increment, NavState};
use ldvnav_samples::{
    AlignmentSolution, FilterStatus, ImuIncrement, LdvDoppler, NavSolution, align_phase,
    filter_decision, nav_health, nav_mode,
};
use nalgebra::{Matrix3, SMatrix, Vector3};
use thiserror::Error;

use crate::SampleSink;
use crate::frontend::{Frontend, LdvReading};
use crate::gap::{self, GapBridge};
use crate::stamps::{Pacer, Step, each_step};
use crate::{
    Counters, FusionConfig, FusionError, Mode, Outputs, SampleError, kf_config, ldv_error,
};

/// Largest velocity feedback after which P is sheared to the new velocity estimate [m/s]
/// (`ErrorStateKf::shear_velocity_by_attitude`): the shear is a second-order re-linearisation,
/// right for the centimetres per second of an update in motion (2.2 cm/s after the smoke
/// hand-over); a larger step — the close of a long IMU gap — keeps the plain reset. Applied
/// after every feedback in the beam-level filter (no bound), the shear let it diverge after
/// a 2.9 s link cut (velocity 10¹⁵ m/s, `tools/ldvnav/tests/bridge.rs`): not understood,
/// so that filter does not shear (RESULTS.md, "The heading leak").
const SHEAR_MAX_DV_M_PER_S: f64 = 0.1;

/// After this many consecutive gate rejections (1 s at 100 Hz) the filter, not the sensor, is
/// taken to be wrong: the update is applied so the filter can recover instead of coasting away.
const MAX_GATED_IN_A_ROW: u32 = 100;

/// Time constant of the damped vertical channel in pure-SINS mode [s].
pub const PURE_SINS_VERTICAL_TAU_S: f64 = 100.0;

/// Why a hand-over was refused.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum StartError {
    /// Only a COMPLETE alignment can start navigation.
    #[error("alignment solution seq {seq} has phase {phase}, not COMPLETE")]
    NotComplete {
        /// Its sequence number.
        seq: u64,
        /// Its phase.
        phase: u32,
    },
    /// The solution's numbers are unusable.
    #[error("alignment solution seq {seq} rejected: {why}")]
    Invalid {
        /// Its sequence number.
        seq: u64,
        /// What is wrong.
        why: String,
    },
    /// The filter refused the solution's state or covariance.
    #[error("alignment solution seq {seq} rejected by the filter")]
    Filter {
        /// Its sequence number.
        seq: u64,
        /// Why.
        #[source]
        source: FilterError,
    },
    /// The mechanization refused its damped vertical channel at the solution's height.
    #[error("alignment solution seq {seq} rejected by the vertical channel")]
    VerticalChannel {
        /// Its sequence number.
        seq: u64,
        /// Why.
        #[source]
        source: VerticalChannelError,
    },
    /// The navigator's configuration was refused.
    #[error("alignment solution seq {seq} cannot start the navigator")]
    Config {
        /// Its sequence number.
        seq: u64,
        /// Why.
        #[source]
        source: crate::FusionError,
    },
    /// The navigator already navigates.
    #[error("already navigating")]
    AlreadyNavigating,
}

/// The COMPLETE hand-over among the alignment messages of a window (the last one: the aligner
/// publishes its TRACK epochs, then COMPLETE); without one, which message was last instead.
pub(crate) fn complete_of(align: &[AlignmentSolution]) -> Result<&AlignmentSolution, StartError> {
    align
        .iter()
        .rfind(|a| a.phase == align_phase::COMPLETE)
        .ok_or_else(|| StartError::NotComplete {
            seq: align.last().map_or(0, |a| a.seq),
            phase: align.last().map_or(0, |a| a.phase),
        })
}

struct Navigating<const S: usize> {
    mech: Mechanization,
    kf: ErrorStateKf<S>,
    /// The LDV installation the measurements are read with: the configured one, and with the
    /// installation states (`S` = [`kf_beam::NL`]) the filter's running estimate of it.
    ldv: Installation,
    dr: DeadReckoner,
    gate: Option<Gate>,
    last_ldv_ns: u64,
    /// Resumed from a snapshot: the first increment bridges the outage (see `bridge`).
    bridge_pending: bool,
    /// Solutions before this time carry `RESUMED` [ns].
    resumed_until_ns: u64,
    /// IMU gaps (`crate::gap`).
    gap: GapBridge,
}

/// The LDV scale error k̂ (a reading is (1 + k̂) times what the configured scale gives) and
/// mounting C_l^b the measurements are read with.
#[derive(Debug, Clone, Copy)]
struct Installation {
    scale: f64,
    mounting: Euler,
}

/// How long solutions after a resume carry `RESUMED` [ns]: long enough for a 1 Hz status
/// display to show it.
pub(crate) const RESUMED_FLAG_NS: u64 = 10_000_000_000;

/// What a navigation filter needs to resume where a previous process left off: the state, the
/// filter's full covariance and bias estimates, and the dead-reckoned position. Plain numbers
/// (serde), written by the navfilter service every second and read when it restarts.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Snapshot {
    /// State time [ns].
    pub t_ns: u64,
    /// Latitude, longitude [rad], height [m].
    pub pos: [f64; 3],
    /// Velocity ENU [m/s].
    pub vel_enu_m_per_s: [f64; 3],
    /// C_b^n quaternion (w, x, y, z).
    pub q_nb: [f64; 4],
    /// Error-state covariance, S × S column-major (eq 25 order, then the filter's augmented
    /// states: 15, 18 for the velocity navigator with LDV installation states, 21 for the
    /// beam-level filter).
    pub p: Vec<f64>,
    /// Gyro bias estimate [rad/s].
    pub gyro_bias_rad_per_s: [f64; 3],
    /// Accelerometer bias estimate [m/s²].
    pub accel_bias_m_per_s2: [f64; 3],
    /// Dead-reckoned latitude, longitude [rad], height [m].
    pub dr_pos: [f64; 3],
    /// Next sequence numbers of the navigation solution and filter status.
    pub nav_seq: u64,
    /// See `nav_seq`.
    pub status_seq: u64,
    /// The beam-level filter's and the velocity navigator's LDV installation estimate, where
    /// they carry one: scale k (a beam reports (1 + k) × the true frequency), mounting pitch
    /// and heading [rad], whose covariance is `p`'s rows 15–17.
    #[serde(default)]
    pub ldv_calibration: Option<[f64; 3]>,
    /// Beam-level filter only: its gyro yaw-rate coupling estimate m_xz, m_yz [rad], s_z [-]
    /// (`ldvnav_nav::kf`), whose covariance is in `p` after the calibration's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gyro_z_coupling: Option<[f64; 3]>,
}

impl Snapshot {
    /// The filter checkpoint it holds (the caller has checked that `p` is S × S).
    pub(crate) fn checkpoint<const S: usize>(&self) -> kf::Checkpoint<S> {
        kf::Checkpoint {
            p: nalgebra::SMatrix::<f64, S, S>::from_column_slice(&self.p),
            gyro_bias_rad_per_s: Vector3::from(self.gyro_bias_rad_per_s),
            accel_bias_m_per_s2: Vector3::from(self.accel_bias_m_per_s2),
            gyro_z_coupling: Vector3::from(self.gyro_z_coupling.unwrap_or_default()),
        }
    }

    /// The dead-reckoned position it holds.
    pub(crate) fn dr_position(&self) -> Geodetic {
        Geodetic {
            lat_rad: self.dr_pos[0],
            lon_rad: self.dr_pos[1],
            height_m: self.dr_pos[2],
        }
    }

    /// A snapshot of a navigating filter of any size: its state, checkpoint (covariance and
    /// biases), dead-reckoned position, next output sequence numbers (solution, status), its
    /// LDV installation estimate where it carries one and, with `gyro_z_coupling`, the
    /// checkpoint's yaw-rate coupling (the beam-level filter's).
    pub(crate) fn capture<const S: usize>(
        st: &NavState,
        cp: &kf::Checkpoint<S>,
        dr: &Geodetic,
        seqs: [u64; 2],
        ldv_calibration: Option<[f64; 3]>,
        gyro_z_coupling: bool,
    ) -> Self {
        Self {
            t_ns: st.t_ns,
            pos: [st.pos.lat_rad, st.pos.lon_rad, st.pos.height_m],
            vel_enu_m_per_s: st.vel_enu.into(),
            q_nb: quat_to_array(&st.q_nb),
            p: cp.p.as_slice().to_vec(),
            gyro_bias_rad_per_s: cp.gyro_bias_rad_per_s.into(),
            accel_bias_m_per_s2: cp.accel_bias_m_per_s2.into(),
            dr_pos: [dr.lat_rad, dr.lon_rad, dr.height_m],
            nav_seq: seqs[0],
            status_seq: seqs[1],
            ldv_calibration,
            gyro_z_coupling: gyro_z_coupling.then(|| cp.gyro_z_coupling.into()),
        }
    }
}

/// Unknown vehicle acceleration while no navigator ran (1σ) [m/s²]: a car's typical
/// longitudinal and lateral accelerations, so the bridged state's covariance says honestly how
/// little is known after the outage.
const OUTAGE_ACCEL_SIGMA_M_PER_S2: f64 = 1.0;

/// See the module documentation. `S` is the filter's state count: the 15 of eq (25) (the
/// paper's filter, the default), or [`kf_beam::NL`] = 18 with the LDV's scale, mounting pitch
/// and mounting heading errors as states (modes `ldv2d` and `ldv1d` without an offline calibration,
/// [`crate::config::LdvSpec::installation_states`]).
pub struct Navigator<const S: usize = { kf::N }> {
    cfg: FusionConfig,
    fe: Frontend,
    /// Puts the input in measurement-instant order (`stamps`); LDV steps carry the screened
    /// sample and its reading.
    pacer: Pacer<(LdvDoppler, LdvReading)>,
    nav: Option<Box<Navigating<S>>>,
    nav_seq: u64,
    status_seq: u64,
    /// Consecutive LDV updates the χ² gate refused.
    gated_in_a_row: u32,
    ldv_gated: u64,
    covariance_repairs: u64,
}

impl<const S: usize> Navigator<S> {
    /// A navigator waiting for its hand-over.
    pub fn new(cfg: FusionConfig) -> Result<Self, FusionError> {
        new_kf::<S>(&cfg, kf_config(&cfg), &cfg.start).map_err(FusionError::Filter)?;
        Ok(Self {
            fe: Frontend::new(&cfg),
            pacer: paced(&cfg),
            cfg,
            nav: None,
            nav_seq: 0,
            status_seq: 0,
            gated_in_a_row: 0,
            ldv_gated: 0,
            covariance_repairs: 0,
        })
    }

    /// Starts navigating from a COMPLETE alignment at its `t_ns`; every sample pushed after
    /// this call must come after the alignment's trigger sample in processing order.
    pub fn start(&mut self, a: &AlignmentSolution) -> Result<(), StartError> {
        if self.nav.is_some() {
            return Err(StartError::AlreadyNavigating);
        }
        if a.phase != align_phase::COMPLETE {
            return Err(StartError::NotComplete {
                seq: a.seq,
                phase: a.phase,
            });
        }
        let invalid = |why: &str| StartError::Invalid {
            seq: a.seq,
            why: why.to_string(),
        };
        let finite = a.q_nb.iter().all(|x| x.is_finite())
            && [a.lat_rad, a.lon_rad, a.height_m]
                .iter()
                .all(|x| x.is_finite())
            && a.vel_enu_m_per_s.iter().all(|x| x.is_finite())
            && a.att_std_rad.iter().all(|x| x.is_finite() && *x > 0.0);
        if !finite {
            return Err(invalid("non-finite value or non-positive σ"));
        }
        let qn: f64 = a.q_nb.iter().map(|x| x * x).sum::<f64>().sqrt();
        if (qn - 1.0).abs() > 1e-6 {
            return Err(invalid("attitude quaternion is not unit length"));
        }
        let pos = Geodetic {
            lat_rad: a.lat_rad,
            lon_rad: a.lon_rad,
            height_m: a.height_m,
        };
        let state = NavState {
            t_ns: a.t_ns,
            pos,
            vel_enu: Vector3::from(a.vel_enu_m_per_s),
            q_nb: quat_from_array(&a.q_nb),
        };
        let mut mech = Mechanization::new(state);
        if self.cfg.mode == Mode::PureSins {
            // Pure inertial: the vertical channel diverges within minutes (τ ≈ 570 s); hold it
            // to the height at alignment end, as a land INS without a barometer does.
            mech.set_vertical_channel(VerticalChannel::Damped {
                height_ref_m: pos.height_m,
                time_constant_s: PURE_SINS_VERTICAL_TAU_S,
            })
            .map_err(|source| StartError::VerticalChannel { seq: a.seq, source })?;
        }
        let mut kfc = kf_config(&self.cfg);
        kfc.initial.att_rad = Vector3::from(a.att_std_rad);
        kfc.initial.pos_m = Vector3::repeat(carried_position_sigma_m(
            a,
            self.cfg.align.position_sigma_m,
            self.cfg.align.position_sigma_m,
        ));
        let mut kf = new_kf::<S>(&self.cfg, kfc, &pos)
            .map_err(|source| StartError::Filter { seq: a.seq, source })?;
        if self.attitude_coupled() {
            // The aligner read the hand-over's velocity from the LDV in its solved attitude:
            // its error is the LDV's, η = δv − [v̂×]φ, independent of φ. In the filter's
            // (φ, δv) that is δv = η + [v̂×]φ (`shear_velocity_by_attitude`). With δv and φ
            // independent instead, the first update read the LDV's velocity noise as heading
            // (σ 1.41° → 0.58° within 0.05 s on the smoke drive, RESULTS.md).
            kf.shear_velocity_by_attitude(&state.vel_enu);
        }
        let gate = (self.cfg.gate_chi2 > 0.0).then_some(Gate {
            vector_max_nis: Some(self.cfg.gate_chi2),
            component_max_nis: None,
        });
        self.nav = Some(Box::new(Navigating {
            mech,
            kf,
            ldv: self.configured_installation(),
            dr: DeadReckoner::new(pos, a.t_ns),
            gate,
            last_ldv_ns: a.t_ns,
            bridge_pending: false,
            resumed_until_ns: 0,
            gap: GapBridge::default(),
        }));
        // Counters count from the hand-over: a process that started late has no earlier ones.
        self.fe.counters = Counters::default();
        Ok(())
    }

    /// True when the LDV update couples attitude and velocity (eq 27 with H_φ = −[v̂×]): the
    /// installation states' LDV-frame rows always, the 15 states with the attitude-coupled
    /// model. Then P is kept in the coordinates of what that update measures.
    fn attitude_coupled(&self) -> bool {
        S == kf_beam::NL
            || self.cfg.velocity_model == crate::config::VelocityModelName::AttitudeCoupled
    }

    /// The state to resume from, while navigating.
    pub fn snapshot(&self) -> Option<Snapshot> {
        let n = self.nav.as_deref()?;
        Some(Snapshot::capture(
            n.mech.state(),
            &n.kf.checkpoint(),
            &n.dr.position(),
            [self.nav_seq, self.status_seq],
            (S == kf_beam::NL).then(|| installation_estimate_of(&self.cfg, &n.ldv)),
            false,
        ))
    }

    /// The installation of the configuration: no scale error beyond the configured scale.
    fn configured_installation(&self) -> Installation {
        Installation {
            scale: 0.0,
            mounting: self.cfg.ldv.mounting,
        }
    }

    /// Resumes navigation from a snapshot instead of waiting for an alignment (a restarted
    /// filter process). The first IMU sample after it bridges the outage: the position moves
    /// on at the last velocity and the covariance grows by an unknown acceleration over the
    /// gap, so the LDV updates that follow pull the state back with the right weight.
    pub fn resume(&mut self, s: &Snapshot) -> Result<(), StartError> {
        if self.nav.is_some() {
            return Err(StartError::AlreadyNavigating);
        }
        let invalid = |why: &str| StartError::Invalid {
            seq: s.nav_seq,
            why: why.to_string(),
        };
        if s.p.len() != S * S || s.ldv_calibration.is_some() != (S == kf_beam::NL) {
            return Err(invalid(if S == kf::N {
                "not a 15-state snapshot (a beam-level filter's, or one with LDV installation states?)"
            } else {
                "not a snapshot of the velocity filter with LDV installation states"
            }));
        }
        let pos = Geodetic {
            lat_rad: s.pos[0],
            lon_rad: s.pos[1],
            height_m: s.pos[2],
        };
        let state = NavState {
            t_ns: s.t_ns,
            pos,
            vel_enu: Vector3::from(s.vel_enu_m_per_s),
            q_nb: quat_from_array(&s.q_nb),
        };
        let filter_refused = |source| StartError::Filter {
            seq: s.nav_seq,
            source,
        };
        let mut kf = new_kf::<S>(&self.cfg, kf_config(&self.cfg), &pos).map_err(filter_refused)?;
        kf.restore(&s.checkpoint()).map_err(filter_refused)?;
        let dr_pos = s.dr_position();
        let mut mech = Mechanization::new(state);
        if self.cfg.mode == Mode::PureSins {
            mech.set_vertical_channel(VerticalChannel::Damped {
                height_ref_m: pos.height_m,
                time_constant_s: PURE_SINS_VERTICAL_TAU_S,
            })
            .map_err(|source| StartError::VerticalChannel {
                seq: s.nav_seq,
                source,
            })?;
        }
        let ldv = match s.ldv_calibration {
            Some([k, pitch_rad, yaw_rad]) => Installation {
                scale: {
                    let sane = [k, pitch_rad, yaw_rad].iter().all(|x| x.is_finite())
                        && k > -0.5
                        && k < 0.5
                        && pitch_rad.abs() < 0.5
                        && yaw_rad.abs() < 0.5;
                    if !sane {
                        return Err(invalid("LDV installation estimate out of range"));
                    }
                    (1.0 + k) * self.cfg.ldv.scale_factor - 1.0
                },
                mounting: Euler {
                    pitch_rad,
                    yaw_rad,
                    ..self.cfg.ldv.mounting
                },
            },
            None => self.configured_installation(),
        };
        self.nav = Some(Box::new(Navigating {
            mech,
            kf,
            ldv,
            dr: DeadReckoner::new(dr_pos, s.t_ns),
            gate: (self.cfg.gate_chi2 > 0.0).then_some(Gate {
                vector_max_nis: Some(self.cfg.gate_chi2),
                component_max_nis: None,
            }),
            last_ldv_ns: s.t_ns,
            bridge_pending: true,
            resumed_until_ns: 0,
            gap: GapBridge::default(),
        }));
        self.nav_seq = s.nav_seq;
        self.status_seq = s.status_seq;
        self.fe.counters = Counters::default();
        Ok(())
    }

    /// Runs paced steps in order; the first error is returned, the rest still run.
    fn run_steps(
        &mut self,
        mut steps: Vec<Step<(LdvDoppler, LdvReading)>>,
        out: &mut Outputs,
    ) -> Result<(), SampleError> {
        let r = each_step(&mut steps, |step| match step {
            Step::Imu { s, inc, end } => self.imu_step(&s, &inc, end, out),
            Step::Ldv {
                t_ns,
                item: (s, reading),
            } => self.ldv_step(t_ns, &s, reading, out),
        });
        self.pacer.recycle(steps);
        r
    }

    /// A SINS step over an increment or a part of one; at the IMU epoch, the solution.
    fn imu_step(
        &mut self,
        s: &ImuIncrement,
        inc: &Increment,
        end: bool,
        out: &mut Outputs,
    ) -> Result<(), SampleError> {
        let Some(n) = self.nav.as_deref_mut() else {
            return Ok(());
        };
        if s.t_ns <= n.mech.state().t_ns {
            // Already in the state (a resumed filter gets its producer's recent history), or
            // a state bridged across an IMU gap past it.
            if n.gap.health(n.mech.state().t_ns) != 0 {
                self.fe.counters.imu_stale += 1;
            }
            return Ok(());
        }
        if n.bridge_pending {
            n.bridge_pending = false;
            n.resumed_until_ns = s.t_ns + RESUMED_FLAG_NS;
            crate::cannot_fail(
                &mut self.fe.counters.internal_errors,
                "bridging a resumed outage",
                bridge(&mut n.mech, &mut n.kf, s.t_ns.saturating_sub(s.interval_ns)),
            );
        }
        let period_ns = self.fe.imu_period_ns;
        let Some(inc) =
            gap::prepare_increment(&mut n.gap, &mut n.mech, &mut n.kf, s, inc, period_ns).map_err(
                |e| SampleError::Filter {
                    t_ns: s.t_ns,
                    source: e,
                },
            )?
        else {
            return Ok(());
        };
        let st = sins_step(&mut n.mech, &mut n.kf, s, &inc)?;
        n.gap.after_increment(&n.mech, inc.dt_s);
        if !end {
            return Ok(());
        }
        let health = health_bits(
            n,
            self.cfg.mode,
            self.fe.last_ldv_ns,
            self.fe.input_health(s.t_ns),
        );
        out.nav.push(nav_solution(
            n,
            &st,
            mode_code(self.cfg.mode),
            health,
            self.nav_seq,
        ));
        self.nav_seq += 1;
        Ok(())
    }

    fn push_ldv_screened(&mut self, s: &LdvDoppler, out: &mut Outputs) -> Result<(), SampleError> {
        let reading = self.fe.ldv(&self.cfg, s)?;
        if reading.velocity().is_none() {
            return Ok(());
        }
        let mut steps = self.pacer.buffer();
        if !self.pacer.push_ldv(s.t_ns, (*s, reading), &mut steps) {
            self.fe.counters.ldv_stale += 1;
        }
        self.run_steps(steps, out)
    }

    /// One LDV measurement at its instant `t_ns`, the SINS state propagated there: dead
    /// reckoning in every mode and the filter update in the aided modes.
    fn ldv_step(
        &mut self,
        t_ns: u64,
        s: &LdvDoppler,
        reading: LdvReading,
        out: &mut Outputs,
    ) -> Result<(), SampleError> {
        let Some(v_l) = reading.velocity() else {
            return Ok(());
        };
        let standstill = reading == LdvReading::Standstill;
        if self.nav.as_deref().is_some_and(|n| t_ns > n.last_ldv_ns) {
            self.bridge_gap_to(t_ns, out)?;
        }
        let Some(n) = self.nav.as_deref() else {
            return Ok(());
        };
        let rate_b = self.fe.rate_at(t_ns);
        if t_ns <= n.last_ldv_ns {
            return Ok(());
        }
        let st = *n.mech.state();
        let c_nb = st.q_nb.to_rotation_matrix().into_inner();
        let online = S == kf_beam::NL;
        let measured = if self.cfg.mode == Mode::Ldv1d {
            ldv::MEASURED_AXES_1D
        } else {
            ldv::MEASURED_AXES_2D
        };
        let w_nb = kf::omega_nb_body(&(rate_b - n.kf.gyro_bias()), &c_nb, &st.pos, &st.vel_enu);
        let v_b = if standstill {
            Vector3::zeros()
        } else if online {
            // Read with the estimated installation (dead reckoning uses it too).
            ldv::imu_body_velocity(
                &(v_l / (1.0 + n.ldv.scale)),
                &ldv::mounting_dcm(&n.ldv.mounting),
                &w_nb,
                &self.cfg.ldv.lever_arm_b,
                measured,
            )
        } else {
            self.fe.imu_velocity_b(&self.cfg, &v_l, &w_nb)
        };
        let r_l = ldv_covariance_l(&self.cfg, s);
        let aided = self.cfg.mode != Mode::PureSins;
        let gate_off = self.gated_in_a_row >= MAX_GATED_IN_A_ROW;
        let attitude_coupled = self.attitude_coupled();
        let Some(n) = self.nav.as_deref_mut() else {
            return Ok(());
        };
        n.last_ldv_ns = t_ns;
        // Dead reckoning runs in every mode, from the SINS attitude of this run.
        crate::dead_reckon_step(
            &mut n.dr,
            t_ns,
            &c_nb,
            &v_b,
            &mut self.fe.counters.internal_errors,
        );
        // Stops feed dead reckoning only. As a zero-velocity update in the filter they made
        // the 2-D replica worse (11.5 m against 8.0 m median max): with the offline scale
        // factor ~0.09 % off, stops pull the filter's error budget (accelerometer bias, tilt)
        // away from what the moving updates need. The beam-level filter with an estimated
        // scale factor is where ZUPTs belong. While `IMU_GAP` holds they are applied: the
        // velocity is then the bridge's held one, not an inertial one, and a stop is the only
        // measurement of it (a damaged chunk lost as the car came to rest left 1.2 m/s, which
        // the coasting SINS carried through a 20 s stop: 11 m on the smoke drive).
        if !aided || (standstill && n.gap.health(t_ns) == 0) {
            return Ok(());
        }
        let gate = if gate_off { None } else { n.gate };
        let update = if online && !standstill {
            // Eq (27) in the LDV frame with the installation states (`kf_beam::ldv_frame_rows`).
            let (pred, h_nb) = kf_beam::ldv_frame_rows(
                &c_nb,
                &st.vel_enu,
                &w_nb,
                &self.cfg.ldv.lever_arm_b,
                n.ldv.scale,
                &n.ldv.mounting,
                measured,
            );
            let meas = Vector3::from_fn(|k, _| if measured[k] { v_l[k] } else { 0.0 });
            let z = pred - meas;
            let h = SMatrix::<f64, 3, S>::from_fn(|r, c| h_nb[(r, c)]);
            n.kf.update(&z, &h, &r_l, gate.as_ref())
        } else {
            let c_bl = if online {
                ldv::mounting_dcm(&n.ldv.mounting)
            } else {
                self.fe.c_bl
            };
            let r_b = c_bl * r_l * c_bl.transpose();
            n.kf.update_velocity(&st, &c_nb, &v_b, &r_b, gate.as_ref())
        };
        let r = update.map_err(|e| {
            self.fe.counters.ldv_rejected += 1;
            ldv_error(s, e)
        })?;
        let in_gap = n.gap.health(t_ns) != 0;
        let mut status = FilterStatus {
            t_ns,
            seq: self.status_seq,
            num_components: 3,
            gate_threshold: n.gate.and_then(|g| g.vector_max_nis).unwrap_or(0.0),
            nis: r.nis,
            ..Default::default()
        };
        self.status_seq += 1;
        for i in 0..3 {
            status.innovation[i] = r.innovation[i];
            status.innovation_std[i] = r.s_diag[i].max(0.0).sqrt();
            status.decisions |= if r.accepted[i] && r.applied {
                filter_decision::accepted(i as u32)
            } else {
                filter_decision::rejected(i as u32)
            };
        }
        if r.applied {
            self.gated_in_a_row = 0;
            let mut corrected = st;
            let x = n.kf.feedback(&mut corrected);
            let dv = corrected.vel_enu - st.vel_enu;
            if attitude_coupled && dv.norm() <= SHEAR_MAX_DV_M_PER_S {
                // P follows the velocity estimate the feedback moved (`shear_velocity_by_attitude`).
                n.kf.shear_velocity_by_attitude(&dv);
            }
            if online {
                n.ldv.scale -= x[aug::SCALE];
                n.ldv.mounting.pitch_rad -= x[aug::MOUNT_PITCH];
                n.ldv.mounting.yaw_rad -= x[aug::MOUNT_HEADING];
            }
            *n.mech.state_mut() = corrected;
        } else {
            self.ldv_gated += 1;
            self.gated_in_a_row += 1;
        }
        if r.covariance_repaired {
            self.covariance_repairs += 1;
        }
        if in_gap {
            status.decisions |= filter_decision::IMU_GAP;
        }
        // After the feedback: the estimate this update left.
        if online {
            status.ldv_calibration = installation_estimate_of(&self.cfg, &n.ldv);
            let p = n.kf.p();
            status.ldv_calibration_std = [aug::SCALE, aug::MOUNT_PITCH, aug::MOUNT_HEADING]
                .map(|i| p[(i, i)].max(0.0).sqrt());
            status.ldv_calibration_std[0] /= self.cfg.ldv.scale_factor;
        }
        status.updates_total = self.fe.counters.ldv_ok;
        status.rejections_total = self.ldv_gated;
        out.status.push(status);
        Ok(())
    }

    /// An LDV instant inside an IMU gap (`gap::gap_ahead`): bridges the state there and
    /// publishes the bridged solution, flagged `IMU_GAP`, so the stream and the status line
    /// go on through the gap on the LDV's dead reckoning.
    fn bridge_gap_to(&mut self, t_ns: u64, out: &mut Outputs) -> Result<(), SampleError> {
        let period_ns = self.fe.imu_period_ns;
        let Some(n) = self.nav.as_deref_mut() else {
            return Ok(());
        };
        if !gap::gap_ahead(n.mech.state().t_ns, t_ns, period_ns, n.gap.is_open()) {
            return Ok(());
        }
        n.gap
            .bridge_to(&mut n.mech, &mut n.kf, t_ns, period_ns, None)
            .map_err(|e| SampleError::Filter { t_ns, source: e })?;
        let st = *n.mech.state();
        let health = health_bits(
            n,
            self.cfg.mode,
            self.fe.last_ldv_ns,
            self.fe.input_health(t_ns),
        );
        out.nav.push(nav_solution(
            n,
            &st,
            mode_code(self.cfg.mode),
            health,
            self.nav_seq,
        ));
        self.nav_seq += 1;
        Ok(())
    }
}

impl<const S: usize> SampleSink for Navigator<S> {
    /// True once started.
    fn is_navigating(&self) -> bool {
        self.nav.is_some()
    }
    /// Counters since the hand-over.
    fn counters(&self) -> Counters {
        Counters {
            ldv_gated: self.ldv_gated,
            covariance_repairs: self.covariance_repairs,
            ..self.fe.counters
        }
    }
    /// One IMU sample: bookkeeping before the hand-over, SINS steps and a navigation solution
    /// per IMU epoch after it (with the LDV samples measured inside its interval applied at
    /// their instants: `stamps`).
    fn push_imu(&mut self, s: &ImuIncrement, out: &mut Outputs) -> Result<(), SampleError> {
        let inc = self.fe.imu(s)?;
        let mut steps = self.pacer.buffer();
        self.pacer.push_imu(s, &inc, &mut steps);
        self.run_steps(steps, out)
    }
    /// One LDV sample: bookkeeping before the hand-over; after it, dead reckoning in every mode
    /// and the filter update in the aided modes.
    fn push_ldv(&mut self, s: &LdvDoppler, out: &mut Outputs) -> Result<(), SampleError> {
        // One bad beam masks that beam, not the sample (`frontend::screen_ldv`).
        let (s, masked) = crate::frontend::screen_ldv(&self.cfg, s);
        let used = self.push_ldv_screened(&s, out);
        self.fe.beam_masked(used, masked)
    }
}

/// The navigators' pacer: the sheet's LDV latency, splitting, and the IMU-gap release
/// (`Pacer::with_gap_after`) at [`gap::GAP_RELEASE_INTERVALS`] nominal IMU intervals.
pub(crate) fn paced<L>(cfg: &FusionConfig) -> Pacer<L> {
    let period_ns = 1e9 / cfg.imu.rate_hz;
    Pacer::new(cfg.ldv.latency_ns, true)
        .with_gap_after((gap::GAP_RELEASE_INTERVALS * period_ns).round() as u64)
}

/// One SINS step of both navigators: the filter's bias estimates removed from the increment,
/// the mechanization advanced, and the covariance propagation accumulated (it is applied once
/// per LDV interval instead of per IMU step, which loses nothing measurable at 200 Hz and
/// halves the filter's cost).
pub(crate) fn sins_step<const S: usize>(
    mech: &mut Mechanization,
    kf: &mut ErrorStateKf<S>,
    s: &ImuIncrement,
    inc: &Increment,
) -> Result<NavState, SampleError> {
    let corrected = Increment {
        dtheta: inc.dtheta - kf.gyro_correction(&inc.dtheta, inc.dt_s),
        dv: inc.dv - kf.accel_bias() * inc.dt_s,
        ..*inc
    };
    mech.update(&corrected).map_err(|source| SampleError::Imu {
        seq: s.seq,
        t_ns: s.t_ns,
        source,
    })?;
    let st = *mech.state();
    let c_nb = st.q_nb.to_rotation_matrix().into_inner();
    kf.accumulate_turning(
        &st,
        &c_nb,
        &mech.specific_force_n(),
        corrected.dtheta.z,
        inc.dt_s,
    )
    .map_err(|e| SampleError::Filter {
        t_ns: s.t_ns,
        source: e,
    })?;
    Ok(st)
}

/// Carries a resumed state across the outage up to `t_ns` (the start of the first increment
/// after it): position at the last velocity, covariance grown by an unknown acceleration.
/// Bridges the outage of a resumed filter up to `t_ns`: the position moves on at the last
/// velocity and the covariance grows by an unknown acceleration over the gap (the 15 states of
/// eq 25 lead every filter's state vector).
pub(crate) fn bridge<const S: usize>(
    mech: &mut Mechanization,
    kf: &mut ErrorStateKf<S>,
    t_ns: u64,
) -> Result<(), FilterError> {
    let st = *mech.state();
    if t_ns <= st.t_ns {
        return Ok(());
    }
    let gap_s = (t_ns - st.t_ns) as f64 * 1e-9;
    let (r_m, r_n) = ldvnav_nav::earth::radii(st.pos.lat_rad);
    let h = st.pos.height_m;
    let d = st.vel_enu * gap_s;
    let mut moved = st;
    moved.t_ns = t_ns;
    moved.pos.lat_rad += d.y / (r_m + h);
    moved.pos.lon_rad += d.x / ((r_n + h) * st.pos.lat_rad.cos());
    moved.pos.height_m += d.z;
    *mech.state_mut() = moved;
    let mut cp = kf.checkpoint();
    let sv = OUTAGE_ACCEL_SIGMA_M_PER_S2 * gap_s;
    let sp = 0.5 * OUTAGE_ACCEL_SIGMA_M_PER_S2 * gap_s * gap_s;
    for i in 0..3 {
        cp.p[(kf::idx::VEL + i, kf::idx::VEL + i)] += sv * sv;
    }
    cp.p[(kf::idx::LAT, kf::idx::LAT)] += (sp / (r_m + h)).powi(2);
    cp.p[(kf::idx::LON, kf::idx::LON)] += (sp / ((r_n + h) * st.pos.lat_rad.cos())).powi(2);
    cp.p[(kf::idx::HGT, kf::idx::HGT)] += sp * sp;
    // The grown covariance is finite whenever the filter's was (its health check keeps it
    // so), so the restore cannot refuse it.
    kf.restore(&cp)
}

/// The payload's mode code of a pipeline mode.
fn mode_code(mode: Mode) -> u32 {
    match mode {
        Mode::PureSins => nav_mode::PURE_SINS,
        Mode::Ldv1d => nav_mode::LDV_1D,
        Mode::Ldv2d => nav_mode::LDV_2D,
        Mode::LdvBeam => nav_mode::LDV_BEAM,
        Mode::GnssIns => nav_mode::GNSS_INS,
        Mode::LdvGnss => nav_mode::LDV_GNSS,
    }
}

/// Health bits of a navigating pipeline.
fn health_bits<const S: usize>(
    n: &Navigating<S>,
    mode: Mode,
    last_ldv_ns: Option<u64>,
    input_health: u32,
) -> u32 {
    let mut h = input_health | n.gap.health(n.mech.state().t_ns);
    if n.mech.state().t_ns < n.resumed_until_ns {
        h |= nav_health::RESUMED;
    }
    // Inside an IMU gap the solution is the LDV's dead reckoning at a held attitude: neither
    // aided SINS nor coasting SINS.
    if mode != Mode::PureSins && !n.gap.is_open() {
        let recent = last_ldv_ns.is_some_and(|t| t + 1_000_000_000 >= n.mech.state().t_ns);
        h |= if n.kf.pending_s() < 1.0 && recent {
            nav_health::LDV_AIDING
        } else {
            nav_health::COASTING
        };
    }
    if n.kf.health().last_step_repaired {
        h |= nav_health::COVARIANCE_REPAIRED;
    }
    h
}

fn nav_solution<const S: usize>(
    n: &Navigating<S>,
    st: &NavState,
    mode: u32,
    health: u32,
    seq: u64,
) -> NavSolution {
    let est = FilterEstimates {
        sigmas: n
            .kf
            .sigmas_with(&st.pos, &n.mech.lat_trig_at(st.pos.lat_rad)),
        gyro_bias: n.kf.gyro_bias(),
        accel_bias: n.kf.accel_bias(),
    };
    solution_of(st, &n.dr.position(), &est, mode, health, seq)
}

/// What a filter contributes to a navigation solution besides the state.
pub(crate) struct FilterEstimates {
    pub(crate) sigmas: kf::Sigmas,
    pub(crate) gyro_bias: Vector3<f64>,
    pub(crate) accel_bias: Vector3<f64>,
}

/// The payload of a navigation state, its dead-reckoned twin and the filter's estimates.
pub(crate) fn solution_of(
    st: &NavState,
    dr: &Geodetic,
    est: &FilterEstimates,
    mode: u32,
    health: u32,
    seq: u64,
) -> NavSolution {
    let eul = quat_to_euler(&st.q_nb);
    let sig = &est.sigmas;
    NavSolution {
        t_ns: st.t_ns,
        seq,
        lat_rad: st.pos.lat_rad,
        lon_rad: st.pos.lon_rad,
        height_m: st.pos.height_m,
        vel_enu_m_per_s: st.vel_enu.into(),
        q_nb: quat_to_array(&st.q_nb),
        pitch_rad: eul.pitch_rad,
        roll_rad: eul.roll_rad,
        heading_rad: eul.heading_rad(),
        dr_lat_rad: dr.lat_rad,
        dr_lon_rad: dr.lon_rad,
        dr_height_m: dr.height_m,
        pos_std_enu_m: sig.pos_m.into(),
        vel_std_enu_m_per_s: sig.vel_m_per_s.into(),
        att_std_rad: sig.att_rad.into(),
        gyro_bias_rad_per_s: est.gyro_bias.into(),
        accel_bias_m_per_s2: est.accel_bias.into(),
        mode,
        health,
    }
}

/// A window-track epoch of the alignment as a navigation solution (mode ALIGNING), so that
/// evaluation covers the whole drive: the dead-reckoned position is both the solution and the
/// dead-reckoning one there (no position σ is estimated over the window: zeros).
pub fn track_as_nav(a: &AlignmentSolution) -> NavSolution {
    NavSolution {
        t_ns: a.t_ns,
        seq: a.seq,
        lat_rad: a.lat_rad,
        lon_rad: a.lon_rad,
        height_m: a.height_m,
        vel_enu_m_per_s: a.vel_enu_m_per_s,
        q_nb: a.q_nb,
        pitch_rad: a.pitch_rad,
        roll_rad: a.roll_rad,
        heading_rad: a.heading_rad,
        dr_lat_rad: a.lat_rad,
        dr_lon_rad: a.lon_rad,
        dr_height_m: a.height_m,
        att_std_rad: a.att_std_rad,
        mode: nav_mode::ALIGNING,
        ..Default::default()
    }
}

/// The navigation over the whole drive: the last completed window's track (and its hand-over
/// point), then the navigation solutions after it.
pub fn whole_drive(align: &[AlignmentSolution], nav: &[NavSolution]) -> Vec<NavSolution> {
    let t_nav = nav.first().map_or(u64::MAX, |s| s.t_ns);
    let mut v: Vec<NavSolution> = align
        .iter()
        .filter(|a| {
            (a.phase == align_phase::TRACK || a.phase == align_phase::COMPLETE) && a.t_ns < t_nav
        })
        .map(track_as_nav)
        .collect();
    v.extend_from_slice(nav);
    v
}

/// LDV-frame covariance of the LDV velocity of one sample (the body frame's is
/// C_l^b R_l C_b^l), from the spec sheet's per-beam relative noise propagated through
/// eq (4)–(5) (or eq 6), plus the configured floor for unmodelled effects on every axis (in 1-D mode that floor is all the filter is told about the
/// vertical jolt the forward beam mistakes for speed — as in the paper).
fn ldv_covariance_l(cfg: &FusionConfig, s: &LdvDoppler) -> Matrix3<f64> {
    let g = &cfg.ldv.geometry;
    let (sa, ca) = g.inclination_rad.sin_cos();
    let lam = g.wavelength_m;
    let s1 = cfg.ldv.noise_rel[0] * s.doppler_fwd_hz.abs();
    let s2 = cfg.ldv.noise_rel[1] * s.doppler_bwd_hz.abs();
    let floor = cfg.extra_velocity_noise_m_per_s.powi(2);
    let mut r_l = Matrix3::from_diagonal_element(floor);
    match cfg.mode {
        Mode::Ldv1d => {
            let a = lam / (2.0 * ca);
            r_l[(1, 1)] += (a * s1).powi(2);
        }
        _ => {
            // v_f = a (f1 + f2), v_u = −b (f1 − f2): var, var and covariance −ab(σ1² − σ2²).
            let a = lam / (4.0 * ca);
            let b = lam / (4.0 * sa);
            r_l[(1, 1)] += a * a * (s1 * s1 + s2 * s2);
            r_l[(2, 2)] += b * b * (s1 * s1 + s2 * s2);
            let c = -a * b * (s1 * s1 - s2 * s2);
            r_l[(1, 2)] += c;
            r_l[(2, 1)] += c;
        }
    }
    r_l
}

/// An installation as the beam-level filter reports it: the scale k a beam reads
/// (1 + k) × the truth with, where the navigator's k̂ is relative to the configured scale
/// factor sf (the reading is sf × the beams' velocity): 1 + k = (1 + k̂) / sf.
fn installation_estimate_of(cfg: &FusionConfig, i: &Installation) -> [f64; 3] {
    [
        (1.0 + i.scale) / cfg.ldv.scale_factor - 1.0,
        i.mounting.pitch_rad,
        i.mounting.yaw_rad,
    ]
}

/// The filter of a navigator with `S` states: the 15 of eq (25), or with the LDV's
/// installation errors after them (σ and walks of the sheet's `[beam]` installation priors,
/// as the beam-level filter starts from).
fn new_kf<const S: usize>(
    cfg: &FusionConfig,
    kfc: kf::KfConfig,
    pos: &Geodetic,
) -> Result<ErrorStateKf<S>, FilterError> {
    let b = &cfg.beam;
    let sigma0 = [b.scale_sigma, b.mount_sigma_rad[0], b.mount_sigma_rad[1]];
    let walk = [
        b.scale_rw_per_sqrt_s,
        b.mount_rw_rad_per_sqrt_s,
        b.mount_rw_rad_per_sqrt_s,
    ];
    match S {
        kf::N => ErrorStateKf::<S>::augmented(kfc, pos, &[], &[]),
        kf_beam::NL => ErrorStateKf::<S>::augmented(kfc, pos, &sigma0, &walk),
        _ => Err(FilterError::Config(format!(
            "a velocity navigator has {} or {} states, not {S}",
            kf::N,
            kf_beam::NL
        ))),
    }
}

/// The start position σ [m] of a navigator handed `a`: `known_m` where the window started at
/// the configured start; where it started from a track carried across a given-up window
/// (`align_status::POSITION_CARRIED`), that track's dead reckoning adds one window's worth,
/// `window_m` (`align.position_sigma_m`), in quadrature. The hand-over carries no position σ
/// of its own (`AlignmentSolution`'s layout), so the configured one stands in for it.
pub(crate) fn carried_position_sigma_m(a: &AlignmentSolution, known_m: f64, window_m: f64) -> f64 {
    if a.status & ldvnav_samples::align_status::POSITION_CARRIED != 0 {
        known_m.hypot(window_m)
    } else {
        known_m
    }
}
