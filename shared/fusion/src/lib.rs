//! The ldvnav navigation pipeline: payload samples in, navigation payloads out.
//!
//! ```text
//!  Parked ──(LDV speed > threshold)──▶ Aligning (eq 8–24) ──(window complete)──▶ Navigating
//!  known start          C_b^ib0, ∫C f dt, V, U; eq 24 solve;     SINS + 15-state filter (eq 25–27)
//!  position             dead reckoning across the window          + parallel dead reckoner
//! ```
//!
//! Two halves, [`Aligner`] and [`Navigator`], joined by one payload: the COMPLETE
//! [`AlignmentSolution`], which names the input sample that completed the window. [`Fusion`]
//! runs both in one process (the offline runner, `ldvnav run`); the `align` and `navfilter`
//! services run one each, fed the same samples in the same order (sensor time, IMU before LDV
//! at equal stamps; [`merge_key`]). Nothing here holds a clock or does I/O, so the same input
//! gives the same output bytes in one process or in two.

mod aligner;
pub mod beam;
pub mod calibration;
mod carry;
pub mod config;
mod frontend;
pub mod gap;
pub mod gnss;
mod half;
mod navigator;
pub mod stage;
mod stamps;

use ldvnav_nav::align::AlignError;
use ldvnav_nav::align::{AlignConfig, AlignModel, AlignPriors, AlignSolver};
use ldvnav_nav::kf::FilterError;
use ldvnav_nav::kf::{self, InitialSigmas, KfConfig, VelocityModel};
use ldvnav_nav::ldv::LdvError;
use ldvnav_nav::state::{Increment, InputError};
use ldvnav_samples::{
    AlignmentSolution, FilterStatus, GpsFix, ImuIncrement, LdvDoppler, NavSolution, Sample,
    stream_rank,
};
use nalgebra::Vector3;
use thiserror::Error;

pub use aligner::Aligner;
use config::{AlignModelName, AlignSolverName, VelocityModelName};
pub use half::NavHalf;
pub use navigator::{
    Navigator, PURE_SINS_VERTICAL_TAU_S, Snapshot, StartError, track_as_nav, whole_drive,
};
pub use stage::{LateStart, NavStage};

const NS: f64 = 1e-9;
pub use config::{FusionConfig, Mode};

/// Why one input sample was refused. The pipeline keeps running; the caller counts and logs.
/// A variant that wraps a lower error names the sample in its own message and leaves the
/// cause to [`std::error::Error::source`]: print it with [`Chain`] (or anyhow's `{:#}`).
#[derive(Debug, Error, Clone, PartialEq)]
pub enum SampleError {
    /// An IMU sample was invalid.
    #[error("IMU sample seq {seq} at {t_ns} ns rejected")]
    Imu {
        /// Its sequence number.
        seq: u64,
        /// Its time.
        t_ns: u64,
        /// Why.
        #[source]
        source: InputError,
    },
    /// The IMU flagged its own sample invalid.
    #[error("IMU sample seq {seq} at {t_ns} ns flagged invalid by the sensor (status {status:#x})")]
    ImuFlagged {
        /// Its sequence number.
        seq: u64,
        /// Its time.
        t_ns: u64,
        /// Status bits.
        status: u32,
    },
    /// The filter refused a step (its state was left unchanged).
    #[error("filter step at {t_ns} ns refused")]
    Filter {
        /// Sample time.
        t_ns: u64,
        /// Why.
        #[source]
        source: FilterError,
    },
    /// A GNSS fix had a non-finite or out-of-range position, velocity or σ.
    #[error(
        "GNSS fix seq {seq} at {t_ns} ns rejected: position, velocity or σ not finite or out of \
         range"
    )]
    Gps {
        /// Its sequence number.
        seq: u64,
        /// Its time.
        t_ns: u64,
    },
    /// The GNSS filter refused a fix (its state was left unchanged).
    #[error("GNSS fix seq {seq} at {t_ns} ns refused")]
    GpsRefused {
        /// Its sequence number.
        seq: u64,
        /// Its time.
        t_ns: u64,
        /// Why.
        #[source]
        source: FilterError,
    },
    /// An alignment window failed and restarts at the next moving LDV sample.
    #[error("alignment window ending at {t_ns} ns failed")]
    AlignmentFailed {
        /// Time of the failure.
        t_ns: u64,
        /// Why.
        #[source]
        source: AlignError,
    },
    /// An IMU gap inside an alignment window: the window restarts at the next moving LDV
    /// sample (`Aligner`: eq 8's attitude product cannot bridge a lost rotation).
    #[error(
        "alignment window ending at {t_ns} ns failed: IMU gap of {gap_s:.3} s before increment \
         seq {seq} inside the window: restarting it"
    )]
    AlignmentImuGap {
        /// Time of the failure.
        t_ns: u64,
        /// Length of the gap [s].
        gap_s: f64,
        /// The increment after the gap.
        seq: u64,
    },
    /// An LDV sample was invalid (its time, its clock).
    #[error("LDV sample seq {seq} at {t_ns} ns rejected: {why}")]
    Ldv {
        /// Its sequence number.
        seq: u64,
        /// Its time.
        t_ns: u64,
        /// What was wrong with it (a description, no lower error).
        why: String,
    },
    /// An LDV sample was refused by the computation it went into.
    #[error("LDV sample seq {seq} at {t_ns} ns rejected")]
    LdvRefused {
        /// Its sequence number.
        seq: u64,
        /// Its time.
        t_ns: u64,
        /// Why.
        #[source]
        source: LdvCause,
    },
    /// The navigator refused the alignment's hand-over; it keeps waiting (no navigation
    /// output follows).
    #[error("hand-over at {t_ns} ns refused")]
    HandOver {
        /// The alignment's trigger time.
        t_ns: u64,
        /// Why.
        #[source]
        source: StartError,
    },
    /// One beam of an LDV sample was invalid (NaN, infinite, beyond the speed range) while the
    /// sensor flagged it valid: the sample was used without that beam. Reported after the
    /// sample has been processed, so the other beam's measurement is not lost with it.
    #[error("LDV sample seq {seq} at {t_ns} ns: {beam} beam rejected; used without it")]
    LdvBeam {
        /// Its sequence number.
        seq: u64,
        /// Its time.
        t_ns: u64,
        /// `forward` or `backward`.
        beam: &'static str,
        /// Why.
        #[source]
        source: LdvError,
    },
}

/// What refused an LDV sample ([`SampleError::LdvRefused`]).
#[derive(Debug, Error, Clone, PartialEq)]
pub enum LdvCause {
    /// Its beams' values ([`ldvnav_nav::ldv`]).
    #[error(transparent)]
    Ldv(#[from] LdvError),
    /// The alignment (eq 8–24).
    #[error(transparent)]
    Align(#[from] AlignError),
    /// The filter's update.
    #[error(transparent)]
    Filter(#[from] FilterError),
}

/// An error and its sources on one line, `outer: inner: …` (as anyhow's `{:#}`): the log
/// form of a [`SampleError`], whose message leaves its cause to the source chain.
pub struct Chain<'a>(pub &'a (dyn std::error::Error + 'static));

impl std::fmt::Display for Chain<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.0)?;
        let mut cause = self.0.source();
        while let Some(c) = cause {
            write!(f, ": {c}")?;
            cause = c.source();
        }
        Ok(())
    }
}

/// Fatal configuration problems found when the pipeline is built.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum FusionError {
    /// The alignment configuration was refused.
    #[error("alignment configuration")]
    Align(#[source] AlignError),
    /// The filter configuration was refused.
    #[error("filter configuration")]
    Filter(#[source] FilterError),
}

/// What one call produced. The caller drains the vectors (they are cleared by the next call).
#[derive(Debug, Default, Clone)]
pub struct Outputs {
    /// Navigation solutions (IMU rate while navigating).
    pub nav: Vec<NavSolution>,
    /// Filter diagnostics, one per LDV update.
    pub status: Vec<FilterStatus>,
    /// Alignment results: when a window completes its TRACK epochs then the COMPLETE
    /// hand-over; one FAILED per failed window.
    pub align: Vec<AlignmentSolution>,
}

impl Outputs {
    /// Empties every vector, keeping capacity.
    pub fn clear(&mut self) {
        self.nav.clear();
        self.status.clear();
        self.align.clear();
    }
}

/// Counters for health reporting.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Counters {
    /// IMU samples accepted.
    pub imu_ok: u64,
    /// IMU samples rejected.
    pub imu_rejected: u64,
    /// LDV samples accepted (at least one beam used).
    pub ldv_ok: u64,
    /// LDV samples rejected (bad values, time going backwards).
    pub ldv_rejected: u64,
    /// LDV samples used without one beam whose frequency was bad (NaN, out of range).
    pub ldv_beams_rejected: u64,
    /// LDV velocity updates rejected by the χ² gate.
    pub ldv_gated: u64,
    /// LDV samples measured before the navigation state's time, not applied (released out of
    /// order after a silence: `stamps`); counted among `ldv_ok` by the front end.
    pub ldv_stale: u64,
    /// GNSS fixes measured before the navigation state's time, not applied (mode `gnss-ins`).
    pub gps_stale: u64,
    /// Alignment windows that failed and restarted.
    pub align_failures: u64,
    /// Filter covariance repairs.
    pub covariance_repairs: u64,
    /// IMU gaps: time missing between two accepted increments beyond half the sheet's
    /// interval (`gap::IMU_GAP_INTERVALS`), each bridged by the navigators (`gap`).
    pub imu_gaps: u64,
    /// Total sensor time of those gaps [ns].
    pub imu_gap_ns: u64,
    /// IMU increments that ended at or before a state already bridged past them (they came
    /// after the LDV samples of their time, released first across the gap), not applied.
    pub imu_stale: u64,
    /// LDV gaps: samples missing by sequence number, or a time gap beyond 1.5 nominal periods.
    pub ldv_gaps: u64,
    /// Results the code holds impossible that happened anyway (each is a debug assertion; a
    /// release build counts it and goes on): nonzero is a bug to report.
    pub internal_errors: u64,
}

impl std::ops::Add for Counters {
    type Output = Counters;
    fn add(self, o: Counters) -> Counters {
        Counters {
            imu_ok: self.imu_ok + o.imu_ok,
            imu_rejected: self.imu_rejected + o.imu_rejected,
            ldv_ok: self.ldv_ok + o.ldv_ok,
            ldv_rejected: self.ldv_rejected + o.ldv_rejected,
            ldv_beams_rejected: self.ldv_beams_rejected + o.ldv_beams_rejected,
            ldv_gated: self.ldv_gated + o.ldv_gated,
            ldv_stale: self.ldv_stale + o.ldv_stale,
            gps_stale: self.gps_stale + o.gps_stale,
            align_failures: self.align_failures + o.align_failures,
            covariance_repairs: self.covariance_repairs + o.covariance_repairs,
            imu_gaps: self.imu_gaps + o.imu_gaps,
            imu_gap_ns: self.imu_gap_ns + o.imu_gap_ns,
            imu_stale: self.imu_stale + o.imu_stale,
            ldv_gaps: self.ldv_gaps + o.ldv_gaps,
            internal_errors: self.internal_errors + o.internal_errors,
        }
    }
}

/// A result that cannot be an error: asserted in debug builds, counted in `internal_errors`
/// in release builds (the caller goes on as if it had succeeded).
pub(crate) fn cannot_fail<E: std::fmt::Display>(
    internal_errors: &mut u64,
    what: &str,
    r: Result<(), E>,
) {
    if let Err(e) = r {
        debug_assert!(false, "{what}: {e}");
        *internal_errors += 1;
    }
}

/// One dead-reckoning step at an LDV instant. An instant the reckoner has already passed is
/// skipped: a resumed filter is given its producer's recent history, which its snapshot's
/// dead-reckoned position already holds. Non-finite input cannot reach it (the front end
/// refuses such samples).
pub(crate) fn dead_reckon_step(
    dr: &mut ldvnav_nav::dr::DeadReckoner,
    t_ns: u64,
    c_nb: &nalgebra::Matrix3<f64>,
    v_b: &Vector3<f64>,
    internal_errors: &mut u64,
) {
    match dr.update(t_ns, c_nb, v_b) {
        Ok(()) | Err(InputError::TimeNotIncreasing { .. }) => {}
        Err(e) => cannot_fail(internal_errors, "dead reckoning", Err(e)),
    }
}

/// Sort key that puts samples of several streams in the pipeline's processing order: sensor
/// time, then IMU before LDV at equal time (the LDV update at t must see the state propagated
/// to t). `stream_rank` is a [`ldvnav_samples::stream_rank`] value.
pub fn merge_key(t_ns: u64, stream_rank: u32) -> (u64, u32) {
    (t_ns, stream_rank)
}

/// What every stage of the pipeline is to its caller: [`Aligner`], the navigators
/// ([`Navigator`], [`beam::BeamNavigator`], [`gnss::GnssNavigator`]), their [`NavHalf`] and
/// the whole [`Fusion`] take samples in processing order (the refusal of one sample is
/// returned; the stage keeps running), report their health counters and say whether they
/// navigate. The hand-over (`start`, `snapshot`, `resume`) is not in it: its input differs
/// between the navigators (one COMPLETE solution, or the window's TRACK epochs with it), so
/// [`NavHalf`] dispatches it itself.
pub trait SampleSink {
    /// One IMU sample.
    fn push_imu(&mut self, s: &ImuIncrement, out: &mut Outputs) -> Result<(), SampleError>;

    /// One LDV sample.
    fn push_ldv(&mut self, s: &LdvDoppler, out: &mut Outputs) -> Result<(), SampleError>;

    /// One GNSS fix; a stage that does not fuse GNSS ignores it. A navigator's outputs of it
    /// come with the next IMU sample; the aligner's GNSS-track hand-over comes in `out`.
    fn push_gps(&mut self, _s: &GpsFix, _out: &mut Outputs) -> Result<(), SampleError> {
        Ok(())
    }

    /// One sample of any stream, in processing order.
    fn push(&mut self, s: &Sample, out: &mut Outputs) -> Result<(), SampleError> {
        match s {
            Sample::Imu(i) => self.push_imu(i, out),
            Sample::Ldv(l) => self.push_ldv(l, out),
            Sample::Gps(g) => self.push_gps(g, out),
        }
    }

    /// Health counters (since the hand-over, for a navigator).
    fn counters(&self) -> Counters;

    /// True once navigation solutions come out.
    fn is_navigating(&self) -> bool;
}

/// The whole pipeline in one process: every sample goes to the navigator's stage
/// ([`NavStage`]: bookkeeping until the hand-over) and then to the aligner, whose messages go
/// to the stage at once — exactly what the two services do across processes, where the
/// navfilter's stage receives them from the align service.
pub struct Fusion {
    aligner: Aligner,
    stage: NavStage,
    /// Rejections of the current call (kept for its capacity).
    rejected: Vec<SampleError>,
}

impl Fusion {
    /// A pipeline parked at `cfg.start`, waiting for the vehicle to move.
    pub fn new(cfg: FusionConfig) -> Result<Self, FusionError> {
        Self::with_smoothing(cfg, false)
    }

    /// As [`Fusion::new`]; with `smoothing` the beam-level navigator (mode `ldv-beam`) records
    /// its forward pass for [`Fusion::smoothing`].
    pub fn with_smoothing(cfg: FusionConfig, smoothing: bool) -> Result<Self, FusionError> {
        Ok(Self {
            aligner: Aligner::new(cfg)?,
            // The aligner is in this process: its COMPLETE solution comes in the call of its
            // trigger, so nothing needs holding.
            stage: NavStage::new(NavHalf::new(cfg, smoothing)?, 0),
            rejected: Vec::new(),
        })
    }

    /// The beam-level navigator, in mode `ldv-beam`.
    pub fn beam(&mut self) -> Option<&mut beam::BeamNavigator> {
        self.stage.navigator_mut().beam()
    }
}

impl SampleSink for Fusion {
    /// Health counters of the whole run.
    fn counters(&self) -> Counters {
        self.aligner.counters() + self.stage.navigator().counters()
    }

    /// True once the filter navigates.
    fn is_navigating(&self) -> bool {
        self.stage.is_navigating()
    }

    fn push_imu(&mut self, s: &ImuIncrement, out: &mut Outputs) -> Result<(), SampleError> {
        self.push(&Sample::Imu(*s), out)
    }

    fn push_ldv(&mut self, s: &LdvDoppler, out: &mut Outputs) -> Result<(), SampleError> {
        self.push(&Sample::Ldv(*s), out)
    }

    /// One GNSS fix: the navigation of modes `gnss-ins` and `ldv-gnss`, and the alignment of
    /// `align.solver = "gnss-track"` (whose hand-over comes out in `out`); others ignore it.
    fn push_gps(&mut self, s: &GpsFix, out: &mut Outputs) -> Result<(), SampleError> {
        self.push(&Sample::Gps(*s), out)
    }

    /// One sample of any stream, in processing order; the first refusal it caused.
    fn push(&mut self, s: &Sample, out: &mut Outputs) -> Result<(), SampleError> {
        self.rejected.clear();
        self.stage.push(s, out, &mut self.rejected);
        // Mode gnss-ins aligns itself from GNSS: no LDV alignment runs.
        if !self.stage.navigator().aligns_itself() {
            let first = out.align.len();
            if let Err(e) = self.aligner.push(s, out) {
                self.rejected.push(e);
            }
            for k in first..out.align.len() {
                let a = out.align[k];
                self.stage.push_align(&a, out, &mut self.rejected);
            }
        }
        match self.rejected.first() {
            Some(e) => Err(e.clone()),
            None => Ok(()),
        }
    }
}

fn align_config(cfg: &FusionConfig) -> AlignConfig {
    AlignConfig {
        window_s: cfg.align.window_s,
        k1_fraction: cfg.align.epoch1_fraction,
        model: match cfg.align.model {
            AlignModelName::Paper => AlignModel::Paper,
            AlignModelName::Refined => AlignModel::Refined,
        },
        solver: match cfg.align.solver {
            AlignSolverName::MultiEpoch => AlignSolver::MultiEpoch,
            AlignSolverName::TwoEpoch => AlignSolver::TwoEpoch,
            // Not eq (8)–(24) at all (the aligner's GNSS-track start): the window solver is
            // never run, and its configuration only has to validate.
            AlignSolverName::GnssTrack => AlignSolver::MultiEpoch,
        },
        priors: align_priors(cfg),
        ..AlignConfig::default()
    }
}

/// The multi-epoch alignment's error model from the sensor sheet: the LDV's installation
/// priors of the beam-level filter (the aligner sees the LDV before any calibration could
/// correct it), the IMU's bias spec, and the LDV noise as it reaches the body velocity.
fn align_priors(cfg: &FusionConfig) -> AlignPriors {
    const G0: f64 = 9.806_65;
    let tan_a = cfg.ldv.geometry.inclination_rad.tan();
    // Per-beam relative noise σ_b gives the forward velocity σ_b v/√2 and the vertical one
    // σ_b v/(√2 tan α) (eq 4–5): the larger of the two bounds the body velocity's error.
    let beam = cfg.ldv.noise_rel[0].max(cfg.ldv.noise_rel[1]);
    AlignPriors {
        ldv_scale_sigma: cfg.beam.scale_sigma,
        ldv_pitch_sigma_rad: cfg.beam.mount_sigma_rad[0],
        ldv_heading_sigma_rad: cfg.beam.mount_sigma_rad[1],
        // Under gravity a scale error and a non-orthogonality of the triad read as a bias
        // of g × the error: over the window they are one more constant body-frame bias.
        accel_bias_sigma_m_per_s2: (cfg.imu.accel_bias_m_per_s2.powi(2)
            + (G0 * cfg.imu.accel_scale_factor).powi(2)
            + (G0 * cfg.imu.accel_nonorthogonality_rad).powi(2))
        .sqrt(),
        gyro_bias_sigma_rad_per_s: cfg.imu.gyro_bias_rad_per_s,
        gyro_scale_sigma: cfg.imu.gyro_scale_factor,
        gyro_nonorthogonality_sigma_rad: cfg.imu.gyro_nonorthogonality_rad,
        velocity_noise_rel: beam * std::f64::consts::FRAC_1_SQRT_2 * (1.0 / tan_a).max(1.0),
        velocity_noise_floor_m_per_s: cfg.extra_velocity_noise_m_per_s,
        velocity_error_corr_s: 1.0,
        gyro_arw_rad_per_sqrt_s: cfg.imu.gyro_arw_rad_per_sqrt_s,
        accel_vrw_m_per_s_per_sqrt_s: cfg.imu.accel_vrw_m_per_s_per_sqrt_s,
        correlated_residuals: cfg.align.residual_noise == config::ResidualNoiseName::Correlated,
    }
}

fn kf_config(cfg: &FusionConfig) -> KfConfig {
    let spec = kf::ImuSpec {
        gyro_bias_deg_per_h: cfg.imu.gyro_bias_rad_per_s.to_degrees() * 3600.0,
        arw_deg_per_sqrt_h: cfg.imu.gyro_arw_rad_per_sqrt_s.to_degrees() * 60.0,
        accel_bias_ug: cfg.imu.accel_bias_m_per_s2 / 9.806_65e-6,
        vrw_ug_per_sqrt_hz: cfg.imu.accel_vrw_m_per_s_per_sqrt_s / 9.806_65e-6,
        gyro_bias_instability_deg_per_h: cfg.imu.gyro_bias_instability_rad_per_s.to_degrees()
            * 3600.0,
        accel_bias_instability_ug: cfg.imu.accel_bias_instability_m_per_s2 / 9.806_65e-6,
        bias_instability_time_s: 3600.0,
    };
    let mut k = KfConfig::from_imu_spec(
        &spec,
        InitialSigmas {
            att_rad: Vector3::new(
                cfg.align.tilt_sigma_rad,
                cfg.align.tilt_sigma_rad,
                cfg.align.heading_sigma_rad,
            ),
            vel_m_per_s: Vector3::repeat(0.05),
            pos_m: Vector3::repeat(cfg.align.position_sigma_m),
            gyro_bias_rad_per_s: Vector3::zeros(),
            accel_bias_m_per_s2: Vector3::zeros(),
        },
    );
    k.velocity_model = match cfg.velocity_model {
        VelocityModelName::Paper => VelocityModel::Paper,
        VelocityModelName::AttitudeCoupled => VelocityModel::AttitudeCoupled,
    };
    k
}

/// The navigation core's view of an IMU payload (not validated: see [`Increment::validate`]).
pub fn increment_of(s: &ImuIncrement) -> Increment {
    Increment {
        t_ns: s.t_ns,
        dt_s: s.interval_ns as f64 * NS,
        dtheta: Vector3::from(s.dtheta_rad),
        dv: Vector3::from(s.dv_m_per_s),
    }
}

/// An LDV-sample error naming the sample.
fn ldv_error(s: &LdvDoppler, e: impl Into<LdvCause>) -> SampleError {
    SampleError::LdvRefused {
        seq: s.seq,
        t_ns: s.t_ns,
        source: e.into(),
    }
}

/// Drives `fusion` over recorded IMU and LDV samples in processing order (sensor time, IMU
/// before LDV at equal stamps), handing every call's outputs to `sink`. This is the offline
/// runner's whole loop; the services feed the same `push_*` calls in the same order from their
/// time-ordered merge. Returns the rejected samples' errors (the run continues past them).
pub fn run_streams(
    fusion: &mut Fusion,
    imu: &[ImuIncrement],
    ldv: &[LdvDoppler],
    mut sink: impl FnMut(&Outputs),
) -> Vec<SampleError> {
    run_streams_until(fusion, imu, ldv, |o| {
        sink(o);
        true
    })
}

/// [`run_streams`] that stops as soon as `sink` returns `false` (e.g. once the alignment is
/// complete, for alignment-only studies).
pub fn run_streams_until(
    fusion: &mut Fusion,
    imu: &[ImuIncrement],
    ldv: &[LdvDoppler],
    sink: impl FnMut(&Outputs) -> bool,
) -> Vec<SampleError> {
    run_streams_gps_until(fusion, imu, ldv, &[], sink)
}

/// [`run_streams_until`] with GNSS fixes merged in (rank after IMU and LDV at equal stamps);
/// they matter only to the beam-level navigator with `beam.gnss_aiding` on.
pub fn run_streams_gps_until(
    fusion: &mut impl SampleSink,
    imu: &[ImuIncrement],
    ldv: &[LdvDoppler],
    gps: &[GpsFix],
    mut sink: impl FnMut(&Outputs) -> bool,
) -> Vec<SampleError> {
    let mut out = Outputs::default();
    let mut errors = Vec::new();
    let (mut i, mut j, mut k) = (0, 0, 0);
    loop {
        let keys = [
            imu.get(i).map(|s| merge_key(s.t_ns, stream_rank::IMU)),
            ldv.get(j).map(|s| merge_key(s.t_ns, stream_rank::LDV)),
            gps.get(k).map(|s| merge_key(s.t_ns, stream_rank::GPS)),
        ];
        let Some((which, _)) = keys
            .iter()
            .enumerate()
            .filter_map(|(n, key)| key.map(|key| (n, key)))
            .min_by_key(|(_, key)| *key)
        else {
            break;
        };
        out.clear();
        let r = match which {
            0 => {
                i += 1;
                fusion.push_imu(&imu[i - 1], &mut out)
            }
            1 => {
                j += 1;
                fusion.push_ldv(&ldv[j - 1], &mut out)
            }
            _ => {
                k += 1;
                fusion.push_gps(&gps[k - 1], &mut out)
            }
        };
        if let Err(e) = r {
            errors.push(e);
        }
        if !sink(&out) {
            break;
        }
    }
    errors
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{CalibrationFile, PAPER_2018_SENSORS, SensorFile};
    use ldvnav_nav::earth::{Geodetic, gravity_enu, omega_ie_enu};
    use ldvnav_nav::ldv::Beam;
    use ldvnav_samples::{imu_status, ldv_status};

    /// A window too short for eq (24) (U(t_k1) and U(t_k2) nearly parallel) is reported as an
    /// error, published as a FAILED alignment and counted; the pipeline keeps running.
    #[test]
    fn failed_alignment_is_reported_not_swallowed() {
        let mut sheet = SensorFile::parse_str("paper-2018.toml", PAPER_2018_SENSORS).unwrap();
        sheet.align.window_s = 2.0;
        let start = Geodetic::from_deg(28.2, 112.9, 50.0);
        let mut f =
            Fusion::new(sheet.to_config(Mode::Ldv2d, start, &CalibrationFile::default())).unwrap();
        let g = sheet.ldv_geometry();
        // Level, facing north, crawling forward at 1 m/s: increments of a parked IMU are
        // enough to reach the solve.
        let w = omega_ie_enu(start.lat_rad);
        let fz = -gravity_enu(start.lat_rad, start.height_m);
        let v = Vector3::new(0.0, 1.0, 0.0);
        let mut out = Outputs::default();
        let mut errors = Vec::new();
        for k in 1..=1000u64 {
            let t_ns = k * 5_000_000;
            let imu = ImuIncrement {
                t_ns,
                seq: k,
                interval_ns: 5_000_000,
                dtheta_rad: (w * 0.005).into(),
                dv_m_per_s: (fz * 0.005).into(),
                status: imu_status::GYRO_VALID | imu_status::ACCEL_VALID,
                reserved: 0,
            };
            if let Err(e) = f.push_imu(&imu, &mut out) {
                errors.push(e);
            }
            if k % 2 == 0 {
                let ldv = LdvDoppler {
                    t_ns,
                    seq: k / 2,
                    doppler_fwd_hz: g.doppler_hz(Beam::Forward, &v),
                    doppler_bwd_hz: g.doppler_hz(Beam::Backward, &v),
                    status: ldv_status::BOTH_VALID,
                    reserved: 0,
                };
                if let Err(e) = f.push_ldv(&ldv, &mut out) {
                    errors.push(e);
                }
            }
        }
        assert!(
            errors.iter().any(|e| matches!(
                e,
                SampleError::AlignmentFailed { .. } | SampleError::AlignmentImuGap { .. }
            )),
            "{errors:?}"
        );
        assert!(f.counters().align_failures >= 1);
        assert!(!f.is_navigating());
    }

    /// The aligner's gap policy: a few lost increments (20 ms) are filled and the window goes
    /// on; an IMU gap of 0.5 s inside the window gives the window up — published FAILED,
    /// counted, reported as an IMU gap — and a new window starts at the next moving LDV sample
    /// after it; both gaps are counted with their lengths.
    #[test]
    fn an_imu_gap_restarts_the_alignment_window() {
        let mut sheet = SensorFile::parse_str("paper-2018.toml", PAPER_2018_SENSORS).unwrap();
        sheet.align.window_s = 100.0;
        let start = Geodetic::from_deg(28.2, 112.9, 50.0);
        let cfg = sheet.to_config(Mode::Ldv2d, start, &CalibrationFile::default());
        let mut a = Aligner::new(cfg).unwrap();
        let g = sheet.ldv_geometry();
        let w = omega_ie_enu(start.lat_rad);
        let fz = -gravity_enu(start.lat_rad, start.height_m);
        let v = Vector3::new(0.0, 1.0, 0.0);
        let mut out = Outputs::default();
        let mut align = Vec::new();
        let mut errors = Vec::new();
        // IMU increments ending in (5 s, 5.02 s] and (10 s, 10.5 s] are lost.
        let lost = |k: u64| (1001..=1004).contains(&k) || (2001..=2100).contains(&k);
        for k in 1..=4000u64 {
            let t_ns = k * 5_000_000;
            out.clear();
            if !lost(k) {
                let imu = ImuIncrement {
                    t_ns,
                    seq: k,
                    interval_ns: 5_000_000,
                    dtheta_rad: (w * 0.005).into(),
                    dv_m_per_s: (fz * 0.005).into(),
                    status: imu_status::GYRO_VALID | imu_status::ACCEL_VALID,
                    reserved: 0,
                };
                if let Err(e) = a.push_imu(&imu, &mut out) {
                    errors.push(e);
                }
            }
            if k % 2 == 0 {
                let ldv = LdvDoppler {
                    t_ns,
                    seq: k / 2,
                    doppler_fwd_hz: g.doppler_hz(Beam::Forward, &v),
                    doppler_bwd_hz: g.doppler_hz(Beam::Backward, &v),
                    status: ldv_status::BOTH_VALID,
                    reserved: 0,
                };
                if let Err(e) = a.push_ldv(&ldv, &mut out) {
                    errors.push(e);
                }
            }
            align.extend_from_slice(&out.align);
        }
        assert_eq!(errors.len(), 1, "{errors:?}");
        assert!(
            matches!(&errors[0], SampleError::AlignmentImuGap { t_ns, .. }
                if *t_ns == 10_505_000_000)
                && errors[0].to_string().contains("IMU gap of 0.500 s"),
            "{errors:?}"
        );
        let failed: Vec<_> = align
            .iter()
            .filter(|s| s.phase == ldvnav_samples::align_phase::FAILED)
            .collect();
        assert_eq!(failed.len(), 1);
        assert_eq!(failed[0].window_start_ns, 10_000_000, "the first LDV epoch");
        let c = a.counters();
        assert_eq!(
            (c.align_failures, c.imu_gaps, c.imu_gap_ns),
            (1, 2, 520_000_000)
        );
        // The new window starts after the gap, and runs.
        let last = align.last().unwrap();
        assert_eq!(last.phase, ldvnav_samples::align_phase::COLLECTING);
        assert!(last.window_start_ns >= 10_505_000_000, "{last:?}");
        assert!(last.t_ns >= 19_000_000_000);
    }
}
