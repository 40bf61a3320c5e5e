//! Fixed-layout payload types: every stream the ldvnav pipeline carries.
//!
//! Each type is `#[repr(C)]`, `Copy`, [`ZeroCopySend`] and carries an explicit, versioned
//! iceoryx2 type name. iceoryx2 identifies a payload by type name + size + alignment, so a
//! layout change without a version bump makes `open` fail with `IncompatibleTypes` instead of
//! silently misreading memory. The tests at the bottom pin every size and alignment: changing a
//! layout means changing the test *and* the `vN` in the type name, deliberately.
//!
//! Conventions shared by all types (see ARCHITECTURE.md, "Frames and units"):
//! - `t_ns`: sensor time in nanoseconds since the run epoch (the start of the recording or of
//!   the simulator's scenario), **not** wall time. IMU increments are stamped at the *end* of
//!   their interval.
//! - `seq`: per-producer sequence number, +1 per sample; a gap means samples were lost.
//! - `status`: bit flags defined next to each type; bit meaning never changes within a version.
//! - Units are in the field names (`_rad`, `_m_per_s`, `_hz`, `_ns`, ...).
//! - Navigation frame: local-level ENU. Body frame: right-forward-up (x right, y forward, z up).
//!   Angles in radians, positions geodetic (WGS-84) in radians and metres.

#![deny(unsafe_code)]

use iceoryx2::prelude::ZeroCopySend;

/// Bits of [`ImuIncrement::status`].
pub mod imu_status {
    /// The gyro triad reported a valid measurement over the interval.
    pub const GYRO_VALID: u32 = 1 << 0;
    /// The accelerometer triad reported a valid measurement over the interval.
    pub const ACCEL_VALID: u32 = 1 << 1;
    /// The producer injected a deliberate fault into this sample (fault producers set it so a
    /// recording shows where faults were; the filter must never rely on it).
    pub const FAULT_INJECTED: u32 = 1 << 31;
}

/// Inertial increments over one IMU interval, in the IMU body frame (right-forward-up).
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("ldvnav.ImuIncrement.v1")]
#[repr(C)]
pub struct ImuIncrement {
    /// Sensor time at the end of the interval [ns].
    pub t_ns: u64,
    /// Per-producer sequence number.
    pub seq: u64,
    /// Length of the interval the increments integrate over [ns].
    pub interval_ns: u64,
    /// Angular increment ∫ω_ib^b dt over the interval [rad].
    pub dtheta_rad: [f64; 3],
    /// Velocity increment ∫f^b dt over the interval [m/s].
    pub dv_m_per_s: [f64; 3],
    /// [`imu_status`] bits.
    pub status: u32,
    /// Explicit padding (always 0) so the layout has no implicit holes.
    pub reserved: u32,
}

/// Bits of [`LdvDoppler::status`].
pub mod ldv_status {
    /// Forward-down beam (beam 1 of the paper) has a valid Doppler measurement.
    pub const FWD_VALID: u32 = 1 << 0;
    /// Backward-down beam (beam 2 of the paper) has a valid Doppler measurement.
    pub const BWD_VALID: u32 = 1 << 1;
    /// Both beams valid.
    pub const BOTH_VALID: u32 = FWD_VALID | BWD_VALID;
    /// See [`super::imu_status::FAULT_INJECTED`].
    pub const FAULT_INJECTED: u32 = 1 << 31;
}

/// Raw Doppler frequency of each LDV beam, as the sensor outputs it.
///
/// Sign convention: positive when the vehicle moves forward. With the LDV frame right-forward-up
/// and beam inclination α, the forward beam sees f_fwd = 2(v_y cos α − v_z sin α)/λ and the
/// backward beam f_bwd = 2(v_y cos α + v_z sin α)/λ, which is the paper's eq (2)–(3) with its
/// v_z positive downward.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("ldvnav.LdvDoppler.v1")]
#[repr(C)]
pub struct LdvDoppler {
    /// Sensor time of the measurement [ns].
    pub t_ns: u64,
    /// Per-producer sequence number.
    pub seq: u64,
    /// Doppler frequency of the forward-down beam [Hz].
    pub doppler_fwd_hz: f64,
    /// Doppler frequency of the backward-down beam [Hz].
    pub doppler_bwd_hz: f64,
    /// [`ldv_status`] bits.
    pub status: u32,
    /// Explicit padding (always 0).
    pub reserved: u32,
}

/// Bits of [`GpsFix::status`].
pub mod gps_status {
    /// Position fields are valid.
    pub const POSITION_VALID: u32 = 1 << 0;
    /// Velocity fields are valid.
    pub const VELOCITY_VALID: u32 = 1 << 1;
    /// See [`super::imu_status::FAULT_INJECTED`].
    pub const FAULT_INJECTED: u32 = 1 << 31;
}

/// A GNSS fix (reference and calibration only in the paper's system).
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("ldvnav.GpsFix.v1")]
#[repr(C)]
pub struct GpsFix {
    /// Sensor time of the fix [ns].
    pub t_ns: u64,
    /// Per-producer sequence number.
    pub seq: u64,
    /// Geodetic latitude [rad].
    pub lat_rad: f64,
    /// Geodetic longitude [rad].
    pub lon_rad: f64,
    /// Height above the WGS-84 ellipsoid [m].
    pub height_m: f64,
    /// Velocity in ENU [m/s].
    pub vel_enu_m_per_s: [f64; 3],
    /// 1σ position accuracy the receiver claims, E/N/U [m].
    pub pos_std_enu_m: [f64; 3],
    /// [`gps_status`] bits.
    pub status: u32,
    /// Number of satellites used (0 if unknown).
    pub num_sats: u32,
}

/// Phase of the in-motion alignment, [`AlignmentSolution::phase`].
pub mod align_phase {
    /// Collecting data; attitude not yet available.
    pub const COLLECTING: u32 = 0;
    /// Coarse attitude available (eq 24 solved), window still running.
    pub const COARSE: u32 = 1;
    /// Alignment window complete: the navigation filter may start from this solution.
    pub const COMPLETE: u32 = 2;
    /// Alignment failed (degenerate geometry, invalid input); see the status bits.
    pub const FAILED: u32 = 3;
    /// One epoch of a completed window, published after the solve: the attitude of eq (8) at
    /// that epoch and the position dead-reckoned with it. These back-fill the navigation
    /// solution over the window (the drive is covered from its first metre); consumers that
    /// only need the hand-over wait for [`COMPLETE`], which follows the last of them.
    pub const TRACK: u32 = 4;
}

/// Bits of [`AlignmentSolution::status`] (0 in a window that started where the drive did).
pub mod align_status {
    /// The window's start position was carried across a restarted window (an IMU gap or a
    /// failed solve): dead-reckoned through the failed window's epochs in this window's solved
    /// attitude, so the position is degraded by that dead reckoning (LDV scale, heading and the
    /// rotation bridged across the gap, times the distance driven before this window) rather
    /// than known. Set on the window's TRACK epochs and on its COMPLETE hand-over.
    pub const POSITION_CARRIED: u32 = 1 << 0;
}

/// Which input stream a sample came from, in the pipeline's processing order at equal time
/// stamps ([`AlignmentSolution::trigger_stream`]).
pub mod stream_rank {
    /// IMU increments (processed first at equal time: an LDV update at t needs the state at t).
    pub const IMU: u32 = 0;
    /// LDV Doppler samples.
    pub const LDV: u32 = 1;
    /// GNSS fixes (after the LDV update of the same epoch; only the beam-level filter's
    /// optional aiding reads them).
    pub const GPS: u32 = 2;
}

/// The sensor streams of the pipeline: one entry each in [`STREAMS`], which the bus catalogue
/// (service names, QoS class), the consumers' time-ordered merge (rank, nominal rate) and the
/// recorder (MCAP topic) all read. Adding a sensor stream is a payload type, a variant here
/// and in [`Sample`], and its row in [`STREAMS`]; the compiler then names every `match` that
/// must learn it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum StreamKind {
    /// [`ImuIncrement`]s.
    Imu,
    /// [`LdvDoppler`] samples.
    Ldv,
    /// [`GpsFix`]es.
    Gps,
}

/// Where a stream's nominal rate comes from (the sensor sheet's key, for the messages).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RateSource {
    /// `imu.rate_hz` of the sensor sheet.
    ImuRate,
    /// `ldv.rate_hz` of the sensor sheet.
    LdvRate,
    /// `gps.rate_hz` of the sensor sheet.
    GpsRate,
}

/// One row of the stream table.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StreamInfo {
    /// The stream.
    pub kind: StreamKind,
    /// Short name (`imu`, `ldv`, `gps`): logs, heartbeat counters, status.
    pub name: &'static str,
    /// iceoryx2 service name (also its event service's).
    pub service: &'static str,
    /// MCAP topic of recordings (the service name without the `ldvnav` prefix).
    pub topic: &'static str,
    /// Payload type name (as in its `type_name`).
    pub payload: &'static str,
    /// Order at equal stamps ([`stream_rank`]).
    pub rank: u32,
    /// The sheet key of its nominal rate (the merge's watermark and the silence timeout).
    pub rate: RateSource,
}

/// The stream table, indexed by [`StreamKind`] (`STREAMS[kind as usize]`).
pub const STREAMS: [StreamInfo; 3] = [
    StreamInfo {
        kind: StreamKind::Imu,
        name: "imu",
        service: "ldvnav/imu/increments",
        topic: "/imu/increments",
        payload: "ldvnav.ImuIncrement.v1",
        rank: stream_rank::IMU,
        rate: RateSource::ImuRate,
    },
    StreamInfo {
        kind: StreamKind::Ldv,
        name: "ldv",
        service: "ldvnav/ldv/doppler",
        topic: "/ldv/doppler",
        payload: "ldvnav.LdvDoppler.v1",
        rank: stream_rank::LDV,
        rate: RateSource::LdvRate,
    },
    StreamInfo {
        kind: StreamKind::Gps,
        name: "gps",
        service: "ldvnav/gps/fix",
        topic: "/gps/fix",
        payload: "ldvnav.GpsFix.v1",
        rank: stream_rank::GPS,
        rate: RateSource::GpsRate,
    },
];

impl StreamKind {
    /// Its row of [`STREAMS`].
    pub const fn info(self) -> &'static StreamInfo {
        &STREAMS[self as usize]
    }
}

/// One sensor sample of any stream, as the merge releases it and the pipeline consumes it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Sample {
    /// IMU increment.
    Imu(ImuIncrement),
    /// LDV Doppler sample.
    Ldv(LdvDoppler),
    /// GNSS fix.
    Gps(GpsFix),
}

impl Sample {
    /// Sensor time [ns].
    pub fn t_ns(&self) -> u64 {
        match self {
            Sample::Imu(s) => s.t_ns,
            Sample::Ldv(s) => s.t_ns,
            Sample::Gps(s) => s.t_ns,
        }
    }

    /// Per-producer sequence number.
    pub fn seq(&self) -> u64 {
        match self {
            Sample::Imu(s) => s.seq,
            Sample::Ldv(s) => s.seq,
            Sample::Gps(s) => s.seq,
        }
    }

    /// Its stream.
    pub fn kind(&self) -> StreamKind {
        match self {
            Sample::Imu(_) => StreamKind::Imu,
            Sample::Ldv(_) => StreamKind::Ldv,
            Sample::Gps(_) => StreamKind::Gps,
        }
    }

    /// [`stream_rank`] of its stream.
    pub fn rank(&self) -> u32 {
        self.kind().info().rank
    }

    /// The processing-order key: sensor time, then stream rank.
    pub fn key(&self) -> (u64, u32) {
        (self.t_ns(), self.rank())
    }
}

/// Result of the LDV-aided inertial-frame alignment (eq 8–24).
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("ldvnav.AlignmentSolution.v2")]
#[repr(C)]
pub struct AlignmentSolution {
    /// Sensor time the attitude refers to [ns].
    pub t_ns: u64,
    /// Per-producer sequence number.
    pub seq: u64,
    /// Sensor time the alignment window started [ns].
    pub window_start_ns: u64,
    /// Attitude quaternion body→nav (C_b^n), scalar first: w, x, y, z.
    pub q_nb: [f64; 4],
    /// Pitch (about body x, right) [rad].
    pub pitch_rad: f64,
    /// Roll (about body y, forward) [rad].
    pub roll_rad: f64,
    /// Heading, clockwise from north, in [0, 2π) [rad].
    pub heading_rad: f64,
    /// Position at `t_ns`, dead-reckoned over the window: latitude [rad].
    pub lat_rad: f64,
    /// Longitude [rad].
    pub lon_rad: f64,
    /// Height above the ellipsoid [m].
    pub height_m: f64,
    /// Velocity in ENU [m/s].
    pub vel_enu_m_per_s: [f64; 3],
    /// 1σ attitude uncertainty E/N/U tilt [rad].
    pub att_std_rad: [f64; 3],
    /// [`align_phase`] value.
    pub phase: u32,
    /// [`align_status`] bits.
    pub status: u32,
    /// Time stamp of the input sample whose processing completed (or failed) the window [ns].
    /// With [`Self::trigger_stream`] it fixes the exact hand-over point in the time-ordered
    /// input: the navigation filter processes every sample after it, so a filter in another
    /// process starts exactly where the in-process one does (v2: added for the service set).
    pub trigger_t_ns: u64,
    /// [`stream_rank`] of that sample.
    pub trigger_stream: u32,
    /// Reserved (0).
    pub reserved: u32,
}

/// Bits of [`NavSolution::mode`].
pub mod nav_mode {
    /// Not yet aligned.
    pub const UNALIGNED: u32 = 0;
    /// Aligning (the alignment service has not reported COMPLETE).
    pub const ALIGNING: u32 = 1;
    /// Pure inertial (no aiding).
    pub const PURE_SINS: u32 = 2;
    /// SINS aided by the forward beam only (eq 6).
    pub const LDV_1D: u32 = 3;
    /// SINS aided by the 2-D LDV velocity (eq 4–5).
    pub const LDV_2D: u32 = 4;
    /// SINS aided by per-beam measurements (beam-level filter).
    pub const LDV_BEAM: u32 = 5;
    /// Loosely coupled GNSS/INS, no LDV (`--mode gnss-ins`).
    pub const GNSS_INS: u32 = 6;
    /// Beam-level LDV filter with GNSS aiding (`--mode ldv-gnss`).
    pub const LDV_GNSS: u32 = 7;
}

/// Bits of [`NavSolution::health`].
pub mod nav_health {
    /// LDV aiding used within the last second.
    pub const LDV_AIDING: u32 = 1 << 0;
    /// Coasting on the SINS: aiding lost for more than one second.
    pub const COASTING: u32 = 1 << 1;
    /// Forward beam excluded by fault detection.
    pub const FWD_BEAM_EXCLUDED: u32 = 1 << 2;
    /// Backward beam excluded by fault detection.
    pub const BWD_BEAM_EXCLUDED: u32 = 1 << 3;
    /// Covariance had to be repaired (symmetrised / floored) this epoch.
    pub const COVARIANCE_REPAIRED: u32 = 1 << 4;
    /// Input samples were rejected recently (NaN, time going backwards, ...).
    pub const INPUT_REJECTED: u32 = 1 << 5;
    /// Filter resumed from a checkpoint after a restart.
    pub const RESUMED: u32 = 1 << 6;
    /// LDV samples arrive at well under the nominal rate, or none for as long (running mean
    /// interval, or the time since the last one, above 2.5 periods): the filter uses what
    /// comes, with less support.
    pub const LDV_RATE_LOW: u32 = 1 << 7;
    /// A GNSS fix entered the filter within the last 1.5 s (modes `gnss-ins` and `ldv-gnss`).
    pub const GNSS_AIDING: u32 = 1 << 8;
    /// Live set: no IMU or LDV sample for [`INPUT_ENDED_AFTER_S`] while navigating (the drive
    /// ended, or every source is gone). Set on one last copy of the latest solution, with
    /// `LDV_AIDING` cleared and `COASTING` set: the filter is no longer aided, and nothing
    /// follows until input returns.
    pub const INPUT_ENDED: u32 = 1 << 9;
    /// IMU increments were lost (time missing between two increments beyond half the nominal
    /// interval: a killed producer, a damaged recording): the navigator bridges the gap —
    /// tilt and body-frame velocity held, heading turned at the vehicle's turn rate, LDV dead
    /// reckoning, covariance grown by the gap's unknown motion — and flags the solutions inside
    /// it (published at the LDV instants, never with `LDV_AIDING` or `COASTING`) and for 2 s of
    /// sensor time after it.
    pub const IMU_GAP: u32 = 1 << 10;
    /// Wall time without any input after which a live navigation filter reports
    /// [`INPUT_ENDED`] [s] (a producer's restart takes well under it).
    pub const INPUT_ENDED_AFTER_S: f64 = 2.0;
}

/// The navigation solution, published at the IMU rate.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("ldvnav.NavSolution.v1")]
#[repr(C)]
pub struct NavSolution {
    /// Sensor time [ns].
    pub t_ns: u64,
    /// Per-producer sequence number.
    pub seq: u64,
    /// Filter latitude [rad].
    pub lat_rad: f64,
    /// Filter longitude [rad].
    pub lon_rad: f64,
    /// Filter height above the ellipsoid [m].
    pub height_m: f64,
    /// Velocity in ENU [m/s].
    pub vel_enu_m_per_s: [f64; 3],
    /// Attitude quaternion body→nav (C_b^n), scalar first.
    pub q_nb: [f64; 4],
    /// Pitch (about body x) [rad].
    pub pitch_rad: f64,
    /// Roll (about body y) [rad].
    pub roll_rad: f64,
    /// Heading clockwise from north in [0, 2π) [rad].
    pub heading_rad: f64,
    /// Dead-reckoned (SINS attitude + LDV velocity) latitude [rad].
    pub dr_lat_rad: f64,
    /// Dead-reckoned longitude [rad].
    pub dr_lon_rad: f64,
    /// Dead-reckoned height [m].
    pub dr_height_m: f64,
    /// 1σ position E/N/U [m].
    pub pos_std_enu_m: [f64; 3],
    /// 1σ velocity E/N/U [m/s].
    pub vel_std_enu_m_per_s: [f64; 3],
    /// 1σ attitude error E/N/U [rad].
    pub att_std_rad: [f64; 3],
    /// Estimated gyro bias, body axes [rad/s].
    pub gyro_bias_rad_per_s: [f64; 3],
    /// Estimated accelerometer bias, body axes [m/s²].
    pub accel_bias_m_per_s2: [f64; 3],
    /// [`nav_mode`] value.
    pub mode: u32,
    /// [`nav_health`] bits.
    pub health: u32,
}

/// Bits of [`FilterStatus::decisions`]: one pair per measurement component i (bit i accepted,
/// bit 8+i rejected by the χ² gate); components not present have neither bit.
pub mod filter_decision {
    /// Component `i` was used in the update.
    pub const fn accepted(i: u32) -> u32 {
        1 << i
    }
    /// Component `i` was rejected by the innovation gate.
    pub const fn rejected(i: u32) -> u32 {
        1 << (8 + i)
    }
    /// Component `i` (a beam) is excluded by fault detection (beam-level filter).
    pub const fn excluded(i: u32) -> u32 {
        1 << (16 + i)
    }
    /// The update was made while [`super::nav_health::IMU_GAP`] held: on a state bridged
    /// across an IMU gap, or within 2 s after it.
    pub const IMU_GAP: u32 = 1 << 24;
}

/// Kalman filter diagnostics, published at the LDV (measurement) rate.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("ldvnav.FilterStatus.v2")]
#[repr(C)]
pub struct FilterStatus {
    /// Sensor time of the measurement [ns].
    pub t_ns: u64,
    /// Per-producer sequence number.
    pub seq: u64,
    /// Innovation of each measurement component (unit of that component: m/s) ; unused = 0.
    pub innovation: [f64; 4],
    /// Predicted innovation standard deviation √S_ii per component; unused = 0.
    pub innovation_std: [f64; 4],
    /// Normalised innovation squared of the accepted components.
    pub nis: f64,
    /// The χ² gate threshold applied.
    pub gate_threshold: f64,
    /// Number of measurement components offered.
    pub num_components: u32,
    /// [`filter_decision`] bits.
    pub decisions: u32,
    /// Updates applied since start.
    pub updates_total: u64,
    /// Components rejected since start.
    pub rejections_total: u64,
    /// Online LDV calibration of the beam-level filter, and of modes ldv2d and ldv1d where
    /// they estimate the installation (`filter.ldv_installation_states`): scale k (a beam
    /// reports (1 + k) × the true frequency), mounting pitch and heading [rad]; zeros
    /// otherwise.
    pub ldv_calibration: [f64; 3],
    /// 1σ of `ldv_calibration`.
    pub ldv_calibration_std: [f64; 3],
}

/// Simulator ground truth at one IMU epoch (simulation and evaluation only; never fused).
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("ldvnav.TruthState.v1")]
#[repr(C)]
pub struct TruthState {
    /// Sensor time [ns].
    pub t_ns: u64,
    /// Per-producer sequence number.
    pub seq: u64,
    /// IMU latitude [rad].
    pub lat_rad: f64,
    /// IMU longitude [rad].
    pub lon_rad: f64,
    /// IMU height above the ellipsoid [m].
    pub height_m: f64,
    /// IMU velocity in ENU [m/s].
    pub vel_enu_m_per_s: [f64; 3],
    /// True attitude body→nav (C_b^n), scalar first.
    pub q_nb: [f64; 4],
    /// True angular rate ω_ib^b [rad/s].
    pub omega_ib_b_rad_per_s: [f64; 3],
    /// True specific force f^b [m/s²].
    pub f_b_m_per_s2: [f64; 3],
    /// Distance driven since the start [m].
    pub distance_m: f64,
    /// Index of the scenario segment being driven.
    pub segment: u32,
    /// Reserved (0).
    pub reserved: u32,
}

/// Service state reported in a [`Heartbeat`].
pub mod service_state {
    /// Starting up, not ready.
    pub const STARTING: u32 = 0;
    /// Ready: inputs and outputs open, processing.
    pub const READY: u32 = 1;
    /// Running but degraded (inputs missing, errors counted).
    pub const DEGRADED: u32 = 2;
    /// Shutting down.
    pub const STOPPING: u32 = 3;
}

/// Liveness and readiness of one service, published about once a second.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("ldvnav.Heartbeat.v2")]
#[repr(C)]
pub struct Heartbeat {
    /// Monotonic wall time of the publishing process [ns] (heartbeats are about processes, not
    /// sensor time).
    pub wall_ns: u64,
    /// Per-producer sequence number.
    pub seq: u64,
    /// Service id, NUL-padded UTF-8.
    pub service_id: [u8; 32],
    /// OS process id.
    pub pid: u32,
    /// [`service_state`] value.
    pub state: u32,
    /// Samples published since start.
    pub samples_out: u64,
    /// Input samples rejected since start (bad values, time going backwards, ...).
    pub rejected_in: u64,
    /// Samples lost to overflow or sequence gaps since start.
    pub lost: u64,
    /// IMU gaps (time missing between increments) the service met since start, bridged by a
    /// navigator, restarting a window in the aligner (v2; the IMU's consumers: navfilter,
    /// align; 0 elsewhere).
    pub imu_gaps: u64,
    /// Total sensor time of those gaps [s].
    pub imu_gap_s: f64,
}

impl Heartbeat {
    /// Stores `id` (truncated to 32 bytes) in [`Heartbeat::service_id`].
    pub fn set_service_id(&mut self, id: &str) {
        put_str(&mut self.service_id, id);
    }

    /// The service id as a string (lossy on invalid UTF-8).
    pub fn service_id(&self) -> String {
        get_str(&self.service_id)
    }
}

/// Writes `s` NUL-padded into `dst`, truncated to its length.
fn put_str(dst: &mut [u8], s: &str) {
    dst.fill(0);
    let n = s.len().min(dst.len());
    dst[..n].copy_from_slice(&s.as_bytes()[..n]);
}

/// Reads a NUL-padded string (lossy on invalid UTF-8).
fn get_str(src: &[u8]) -> String {
    let end = src.iter().position(|&b| b == 0).unwrap_or(src.len());
    String::from_utf8_lossy(&src[..end]).into_owned()
}

/// Commands of a [`CtlRequest`] to the supervisor.
pub mod ctl_command {
    /// The service table.
    pub const STATUS: u32 = 1;
    /// Restart one service (stop, then start with its current command).
    pub const RESTART: u32 = 2;
    /// Stop the whole set in reverse dependency order; the supervisor then exits.
    pub const STOP: u32 = 3;
    /// Replace one service's process with the command in `argv` (empty: the configured one).
    pub const SWAP: u32 = 4;
}

/// Room for a swap command line in [`CtlRequest::argv`] [bytes].
pub const CTL_ARGV_BYTES: usize = 1024;

/// A request to the supervisor's control service.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("ldvnav.CtlRequest.v1")]
#[repr(C)]
pub struct CtlRequest {
    /// [`ctl_command`] value.
    pub command: u32,
    /// Number of NUL-terminated arguments in `argv`.
    pub argc: u32,
    /// Target service id (RESTART, SWAP), NUL-padded UTF-8.
    pub service_id: [u8; 32],
    /// Command line of SWAP: program then arguments, each NUL-terminated.
    pub argv: [u8; CTL_ARGV_BYTES],
}

impl Default for CtlRequest {
    fn default() -> Self {
        Self {
            command: 0,
            argc: 0,
            service_id: [0; 32],
            argv: [0; CTL_ARGV_BYTES],
        }
    }
}

impl CtlRequest {
    /// A request for `command` on `service` (may be empty) with the command line `argv`;
    /// `None` when the arguments do not fit in [`CTL_ARGV_BYTES`] or contain a NUL.
    pub fn new(command: u32, service: &str, argv: &[String]) -> Option<Self> {
        let mut r = Self {
            command,
            argc: argv.len() as u32,
            ..Self::default()
        };
        put_str(&mut r.service_id, service);
        let mut at = 0;
        for a in argv {
            let b = a.as_bytes();
            if b.contains(&0) || at + b.len() + 1 > CTL_ARGV_BYTES {
                return None;
            }
            r.argv[at..at + b.len()].copy_from_slice(b);
            at += b.len() + 1;
        }
        Some(r)
    }

    /// The target service id.
    pub fn service_id(&self) -> String {
        get_str(&self.service_id)
    }

    /// The command line (at most `argc` arguments; a truncated buffer yields fewer).
    pub fn argv(&self) -> Vec<String> {
        self.argv
            .split(|&b| b == 0)
            .take(self.argc as usize)
            .map(|a| String::from_utf8_lossy(a).into_owned())
            .collect()
    }
}

/// [`CtlResponse::result`] values.
pub mod ctl_result {
    /// Done; for STATUS, one row of the table.
    pub const OK: u32 = 0;
    /// Refused or failed; `message` says why.
    pub const ERROR: u32 = 1;
}

/// State of a supervised service in a [`CtlResponse`] row.
pub mod supervised_state {
    /// Not started yet (waits for its dependencies).
    pub const PENDING: u32 = 0;
    /// Process started, not ready yet.
    pub const STARTING: u32 = 1;
    /// Ready (heartbeats say READY).
    pub const READY: u32 = 2;
    /// Running, heartbeats say DEGRADED.
    pub const DEGRADED: u32 = 3;
    /// Died or hung; waiting out the restart backoff.
    pub const BACKOFF: u32 = 4;
    /// Being stopped.
    pub const STOPPING: u32 = 5;
    /// Exited and not restarted (policy, or the set stops).
    pub const STOPPED: u32 = 6;
    /// Gave up: restarts exhausted or startup failed.
    pub const FAILED: u32 = 7;
    /// Ended on its own, cleanly (exit 0): a producer whose source is exhausted (the end of a
    /// finite scenario or of a recording), not restarted.
    pub const FINISHED: u32 = 8;

    /// Lower-case name of a state.
    pub fn name(state: u32) -> &'static str {
        match state {
            PENDING => "pending",
            STARTING => "starting",
            READY => "ready",
            DEGRADED => "degraded",
            BACKOFF => "backoff",
            STOPPING => "stopping",
            STOPPED => "stopped",
            FAILED => "failed",
            FINISHED => "finished",
            _ => "unknown",
        }
    }
}

/// One answer of the supervisor: a STATUS request gets one response per service (`index` of
/// `count`), every other request a single one.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("ldvnav.CtlResponse.v2")]
#[repr(C)]
pub struct CtlResponse {
    /// Row index within this answer.
    pub index: u32,
    /// Rows in this answer.
    pub count: u32,
    /// [`ctl_result`] value.
    pub result: u32,
    /// [`supervised_state`] value.
    pub state: u32,
    /// OS process id (0: no process).
    pub pid: u32,
    /// Restarts since the set started (crashes, hangs, `restart`, `swap`).
    pub restarts: u32,
    /// Time since the current process became ready [ms] (0: not ready).
    pub uptime_ms: u64,
    /// Samples the service published per second, from its heartbeats [Hz].
    pub rate_hz: f64,
    /// Samples published by the current process.
    pub samples_out: u64,
    /// Samples the current process counted as lost.
    pub lost: u64,
    /// IMU gaps the current process met, from its heartbeats (v2).
    pub imu_gaps: u64,
    /// Their total sensor time [s].
    pub imu_gap_s: f64,
    /// Service id, NUL-padded UTF-8.
    pub service_id: [u8; 32],
    /// Error message or the service's command line, NUL-padded UTF-8.
    pub message: [u8; 192],
}

impl Default for CtlResponse {
    fn default() -> Self {
        Self {
            index: 0,
            count: 1,
            result: ctl_result::OK,
            state: 0,
            pid: 0,
            restarts: 0,
            uptime_ms: 0,
            rate_hz: 0.0,
            samples_out: 0,
            lost: 0,
            imu_gaps: 0,
            imu_gap_s: 0.0,
            service_id: [0; 32],
            message: [0; 192],
        }
    }
}

impl CtlResponse {
    /// A single answer: `result` with `message`.
    pub fn reply(result: u32, message: &str) -> Self {
        let mut r = Self {
            result,
            ..Self::default()
        };
        r.set_message(message);
        r
    }

    /// Stores the service id (truncated to 32 bytes).
    pub fn set_service_id(&mut self, id: &str) {
        put_str(&mut self.service_id, id);
    }

    /// The service id.
    pub fn service_id(&self) -> String {
        get_str(&self.service_id)
    }

    /// Stores the message (truncated to 192 bytes).
    pub fn set_message(&mut self, m: &str) {
        put_str(&mut self.message, m);
    }

    /// The message.
    pub fn message(&self) -> String {
        get_str(&self.message)
    }
}

/// The 128-byte payload of the transport benchmark (`ldvnav bench`): the send time stamp
/// and padding to the size of a typical sensor sample with its header.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("ldvnav.BenchPayload.v1")]
#[repr(C)]
pub struct BenchPayload {
    /// CLOCK_MONOTONIC at the send call [ns].
    pub sent_ns: u64,
    /// Sequence number.
    pub seq: u64,
    /// Padding to 128 bytes.
    pub pad: [u64; 14],
}

#[cfg(test)]
mod tests {
    use super::*;
    use core::mem::{align_of, size_of};

    /// The table is indexed by its kind, its ranks are the processing order, and every
    /// service name is its MCAP topic under `ldvnav` (the recorder maps one to the other).
    #[test]
    fn stream_table_is_consistent() {
        for (i, s) in STREAMS.iter().enumerate() {
            assert_eq!(s.kind as usize, i, "{}", s.name);
            assert_eq!(s.kind.info(), s);
            assert_eq!(s.service, format!("ldvnav{}", s.topic), "{}", s.name);
            if i > 0 {
                assert!(STREAMS[i - 1].rank < s.rank, "{}", s.name);
            }
        }
        let fix = Sample::Gps(GpsFix {
            t_ns: 7,
            ..GpsFix::default()
        });
        assert_eq!(fix.key(), (7, stream_rank::GPS));
        assert!(
            Sample::Imu(ImuIncrement::default()).key() < Sample::Ldv(LdvDoppler::default()).key()
        );
    }

    /// A failure here means a layout changed: bump the type's `vN` and update the numbers.
    #[test]
    fn layouts_are_pinned() {
        assert_eq!(
            (size_of::<ImuIncrement>(), align_of::<ImuIncrement>()),
            (80, 8)
        );
        assert_eq!((size_of::<LdvDoppler>(), align_of::<LdvDoppler>()), (40, 8));
        assert_eq!((size_of::<GpsFix>(), align_of::<GpsFix>()), (96, 8));
        assert_eq!(
            (
                size_of::<AlignmentSolution>(),
                align_of::<AlignmentSolution>()
            ),
            (176, 8)
        );
        assert_eq!(
            (size_of::<NavSolution>(), align_of::<NavSolution>()),
            (272, 8)
        );
        assert_eq!(
            (size_of::<FilterStatus>(), align_of::<FilterStatus>()),
            (168, 8)
        );
        assert_eq!((size_of::<Heartbeat>(), align_of::<Heartbeat>()), (96, 8));
        assert_eq!(size_of::<BenchPayload>(), 128);
        assert_eq!(
            (size_of::<CtlRequest>(), align_of::<CtlRequest>()),
            (1064, 4)
        );
        assert_eq!(
            (size_of::<CtlResponse>(), align_of::<CtlResponse>()),
            (296, 8)
        );
        assert_eq!(
            (size_of::<TruthState>(), align_of::<TruthState>()),
            (160, 8)
        );
    }

    #[allow(unsafe_code)]
    fn name_of<T: ZeroCopySend>() -> &'static str {
        // SAFETY: `type_name` only returns the string set by `#[type_name]`; it is `unsafe` in
        // iceoryx2 because implementing it wrongly breaks type identity, not because calling it
        // can misbehave.
        unsafe { <T as ZeroCopySend>::type_name() }
    }

    #[test]
    fn type_names_are_versioned() {
        for name in [
            name_of::<ImuIncrement>(),
            name_of::<LdvDoppler>(),
            name_of::<GpsFix>(),
            name_of::<AlignmentSolution>(),
            name_of::<NavSolution>(),
            name_of::<FilterStatus>(),
            name_of::<Heartbeat>(),
            name_of::<TruthState>(),
            name_of::<CtlRequest>(),
            name_of::<CtlResponse>(),
        ] {
            assert!(name.starts_with("ldvnav."), "{name}");
            assert!(name.rsplit('.').next().unwrap().starts_with('v'), "{name}");
        }
    }

    #[test]
    fn heartbeat_id_round_trip() {
        let mut h = Heartbeat::default();
        h.set_service_id("navfilter");
        assert_eq!(h.service_id(), "navfilter");
        h.set_service_id(&"x".repeat(40));
        assert_eq!(h.service_id().len(), 32);
    }

    #[test]
    fn ctl_request_round_trip() {
        let argv: Vec<String> = ["ldvnav-fault", "--stream", "ldv", ""]
            .iter()
            .map(|s| s.to_string())
            .collect();
        let r = CtlRequest::new(ctl_command::SWAP, "ldv-acq", &argv).unwrap();
        assert_eq!(r.service_id(), "ldv-acq");
        assert_eq!(r.argv(), argv);
        assert!(CtlRequest::new(ctl_command::SWAP, "x", &["a\0b".to_string()]).is_none());
        assert!(CtlRequest::new(ctl_command::SWAP, "x", &["y".repeat(CTL_ARGV_BYTES)]).is_none());
    }
}
