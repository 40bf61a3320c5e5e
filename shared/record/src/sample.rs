//! The channel catalogue of the payload streams and their CDR codecs.
//!
//! Each payload type is described once, by the `record_sample!` invocation below: topic, schema
//! name, versioned type name and the ordered field list. The schema text, the encoder and the
//! decoder are all generated from that list. The decoder builds the struct with a literal that
//! names every field with the type declared in the list, so a field added, removed, renamed or
//! retyped in `ldvnav-samples` without updating the list is a compile error, not a silent drift.

use ldvnav_samples::{
    AlignmentSolution, FilterStatus, GpsFix, Heartbeat, ImuIncrement, LdvDoppler, NavSolution,
    TruthState,
};

use crate::cdr::{self, CDR_LE_HEADER, CdrField, CdrReader, CdrWriter, Field};
use crate::json::GapEvent;

/// Schema encoding of every payload channel.
pub const SCHEMA_ENCODING: &str = "ros2msg";
/// Message encoding of every payload channel.
pub const MESSAGE_ENCODING: &str = "cdr";
/// Channel-metadata key holding the versioned payload type name (`ldvnav.ImuIncrement.v1`).
/// The reader only decodes a channel whose type name matches (or which has none), so a file
/// written with an older layout is skipped and counted instead of misread.
pub const TYPE_NAME_KEY: &str = "type_name";

/// Topic names of every channel the project writes.
pub mod topics {
    /// [`ImuIncrement`](ldvnav_samples::ImuIncrement), 200 Hz.
    pub const IMU: &str = "/imu/increments";
    /// [`LdvDoppler`](ldvnav_samples::LdvDoppler), 100 Hz.
    pub const LDV: &str = "/ldv/doppler";
    /// [`GpsFix`](ldvnav_samples::GpsFix), 1 Hz.
    pub const GPS: &str = "/gps/fix";
    /// [`TruthState`](ldvnav_samples::TruthState), simulator only.
    pub const TRUTH: &str = "/truth/state";
    /// [`AlignmentSolution`](ldvnav_samples::AlignmentSolution).
    pub const ALIGN: &str = "/align/solution";
    /// [`NavSolution`](ldvnav_samples::NavSolution), IMU rate.
    pub const NAV: &str = "/nav/solution";
    /// [`FilterStatus`](ldvnav_samples::FilterStatus), LDV rate.
    pub const FILTER_STATUS: &str = "/nav/filter_status";
    /// [`Heartbeat`](ldvnav_samples::Heartbeat), ~1 Hz per service.
    pub const HEARTBEAT: &str = "/health/heartbeat";
    /// `foxglove.LocationFix` (JSON) derived from the filter position, for the Map panel.
    pub const LOCATION_FIX: &str = "/nav/location_fix";
    /// `foxglove.PoseInFrame` (JSON) derived from the filter position and attitude, for the 3D
    /// panel.
    pub const POSE: &str = "/nav/pose";
    /// `foxglove.Log` (JSON): service health events ([`LogEvent`](crate::LogEvent)).
    pub const LOG: &str = "/health/log";
    /// [`GapEvent`](crate::GapEvent) (JSON): a sequence gap seen by a recorder.
    pub const SEQUENCE_GAP: &str = "/health/sequence_gap";
}

/// Why a CDR payload could not be decoded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    /// Payload length differs from the fixed encoded length of the type.
    #[error("{type_name}: payload is {actual} bytes, expected {expected}")]
    WrongLength {
        /// Versioned type name.
        type_name: &'static str,
        /// Fixed encoded length of the type, header included.
        expected: usize,
        /// Length found.
        actual: usize,
    },
    /// Encapsulation header is not little-endian plain CDR.
    #[error("{type_name}: encapsulation header {header:02x?} is not CDR_LE [00, 01, 00, 00]")]
    Encapsulation {
        /// Versioned type name.
        type_name: &'static str,
        /// The header found.
        header: [u8; 4],
    },
}

/// A payload type recorded on its own channel, with its hand-written CDR codec.
pub trait RecordSample: Copy + Sized + 'static {
    /// Stream id.
    const STREAM: Stream;
    /// MCAP topic.
    const TOPIC: &'static str;
    /// ros2msg schema name (`ldvnav_msgs/msg/...`).
    const SCHEMA_NAME: &'static str;
    /// Versioned type name, the same string as the iceoryx2 `#[type_name]` of the payload.
    const TYPE_NAME: &'static str;
    /// The fields in encoding order.
    const FIELDS: &'static [Field];
    /// Encoded length including the 4-byte encapsulation header.
    const ENCODED_LEN: usize = cdr::encoded_len(Self::FIELDS);

    /// The ros2msg schema text, generated from [`Self::FIELDS`].
    fn schema_text() -> String {
        cdr::ros2msg_text(Self::TYPE_NAME, Self::FIELDS)
    }

    /// The MCAP log time of the sample: its sensor time, or `None` for samples stamped in
    /// another clock (heartbeats carry process wall time), which the writer then logs at the
    /// latest log time it has written so the file stays in one time base.
    fn log_time_ns(&self) -> Option<u64>;

    /// Appends the CDR encoding (header included) to `out`.
    fn encode(&self, out: &mut Vec<u8>);

    /// Decodes a CDR payload of exactly [`Self::ENCODED_LEN`] bytes.
    fn decode(bytes: &[u8]) -> Result<Self, DecodeError>;

    /// The producer's sequence number (`seq`), which a recorder checks for gaps.
    fn seq(&self) -> u64;

    /// The fields as a JSON object keyed by field name, decoded from the CDR encoding by the
    /// field list alone (see [`cdr::to_json`]): what any schema-driven CDR decoder must see.
    fn to_json(&self) -> serde_json::Value {
        let mut buf = Vec::with_capacity(Self::ENCODED_LEN);
        self.encode(&mut buf);
        cdr::to_json(Self::FIELDS, &buf).unwrap_or_default()
    }

    /// Wraps the sample in the reader's [`Record`].
    fn into_record(self) -> Record;
}

/// Checks length and header; returns the body after the header.
fn check_payload<'a>(
    bytes: &'a [u8],
    type_name: &'static str,
    expected: usize,
) -> Result<&'a [u8], DecodeError> {
    if bytes.len() != expected {
        return Err(DecodeError::WrongLength {
            type_name,
            expected,
            actual: bytes.len(),
        });
    }
    let (header, body) = bytes.split_at(CDR_LE_HEADER.len());
    // The options bytes (2..4) carry no meaning for plain CDR; only the representation id counts.
    if header[..2] != CDR_LE_HEADER[..2] {
        return Err(DecodeError::Encapsulation {
            type_name,
            header: [header[0], header[1], header[2], header[3]],
        });
    }
    Ok(body)
}

macro_rules! record_sample {
    (
        $ty:ident, $variant:ident, topic: $topic:expr, schema: $schema:literal,
        type_name: $type_name:literal, log_time: |$s:ident| $log_time:expr,
        fields { $($field:ident : $fty:ty),* $(,)? }
    ) => {
        impl RecordSample for $ty {
            const STREAM: Stream = Stream::$variant;
            const TOPIC: &'static str = $topic;
            const SCHEMA_NAME: &'static str = $schema;
            const TYPE_NAME: &'static str = $type_name;
            const FIELDS: &'static [Field] = &[
                $(Field { name: stringify!($field), ty: <$fty as CdrField>::TYPE }),*
            ];

            fn log_time_ns(&self) -> Option<u64> {
                let $s = self;
                $log_time
            }

            fn encode(&self, out: &mut Vec<u8>) {
                let mut w = CdrWriter::new(out, Self::ENCODED_LEN);
                $(<$fty as CdrField>::put(&self.$field, &mut w);)*
            }

            fn decode(bytes: &[u8]) -> Result<Self, DecodeError> {
                let body = check_payload(bytes, Self::TYPE_NAME, Self::ENCODED_LEN)?;
                let mut r = CdrReader::new(body);
                let internal = || DecodeError::WrongLength {
                    type_name: Self::TYPE_NAME,
                    expected: Self::ENCODED_LEN,
                    actual: bytes.len(),
                };
                // A struct literal: every field must be listed, with the declared type.
                Ok($ty {
                    $($field: <$fty as CdrField>::get(&mut r).ok_or_else(internal)?,)*
                })
            }

            fn seq(&self) -> u64 {
                self.seq
            }

            fn into_record(self) -> Record {
                Record::$variant(self)
            }
        }
    };
}

record_sample!(ImuIncrement, Imu, topic: topics::IMU, schema: "ldvnav_msgs/msg/ImuIncrement",
type_name: "ldvnav.ImuIncrement.v1", log_time: |s| Some(s.t_ns),
fields {
    t_ns: u64, seq: u64, interval_ns: u64, dtheta_rad: [f64; 3], dv_m_per_s: [f64; 3],
    status: u32, reserved: u32,
});

record_sample!(LdvDoppler, Ldv, topic: topics::LDV, schema: "ldvnav_msgs/msg/LdvDoppler",
type_name: "ldvnav.LdvDoppler.v1", log_time: |s| Some(s.t_ns),
fields {
    t_ns: u64, seq: u64, doppler_fwd_hz: f64, doppler_bwd_hz: f64, status: u32, reserved: u32,
});

record_sample!(GpsFix, Gps, topic: topics::GPS, schema: "ldvnav_msgs/msg/GpsFix",
type_name: "ldvnav.GpsFix.v1", log_time: |s| Some(s.t_ns),
fields {
    t_ns: u64, seq: u64, lat_rad: f64, lon_rad: f64, height_m: f64,
    vel_enu_m_per_s: [f64; 3], pos_std_enu_m: [f64; 3], status: u32, num_sats: u32,
});

record_sample!(TruthState, Truth, topic: topics::TRUTH, schema: "ldvnav_msgs/msg/TruthState",
type_name: "ldvnav.TruthState.v1", log_time: |s| Some(s.t_ns),
fields {
    t_ns: u64, seq: u64, lat_rad: f64, lon_rad: f64, height_m: f64,
    vel_enu_m_per_s: [f64; 3], q_nb: [f64; 4], omega_ib_b_rad_per_s: [f64; 3],
    f_b_m_per_s2: [f64; 3], distance_m: f64, segment: u32, reserved: u32,
});

record_sample!(AlignmentSolution, Align, topic: topics::ALIGN,
schema: "ldvnav_msgs/msg/AlignmentSolution",
type_name: "ldvnav.AlignmentSolution.v2", log_time: |s| Some(s.t_ns),
fields {
    t_ns: u64, seq: u64, window_start_ns: u64, q_nb: [f64; 4], pitch_rad: f64,
    roll_rad: f64, heading_rad: f64, lat_rad: f64, lon_rad: f64, height_m: f64,
    vel_enu_m_per_s: [f64; 3], att_std_rad: [f64; 3], phase: u32, status: u32,
    trigger_t_ns: u64, trigger_stream: u32, reserved: u32,
});

record_sample!(NavSolution, Nav, topic: topics::NAV, schema: "ldvnav_msgs/msg/NavSolution",
type_name: "ldvnav.NavSolution.v1", log_time: |s| Some(s.t_ns),
fields {
    t_ns: u64, seq: u64, lat_rad: f64, lon_rad: f64, height_m: f64,
    vel_enu_m_per_s: [f64; 3], q_nb: [f64; 4], pitch_rad: f64, roll_rad: f64,
    heading_rad: f64, dr_lat_rad: f64, dr_lon_rad: f64, dr_height_m: f64,
    pos_std_enu_m: [f64; 3], vel_std_enu_m_per_s: [f64; 3], att_std_rad: [f64; 3],
    gyro_bias_rad_per_s: [f64; 3], accel_bias_m_per_s2: [f64; 3], mode: u32, health: u32,
});

record_sample!(FilterStatus, FilterStatus, topic: topics::FILTER_STATUS,
schema: "ldvnav_msgs/msg/FilterStatus",
type_name: "ldvnav.FilterStatus.v2", log_time: |s| Some(s.t_ns),
fields {
    t_ns: u64, seq: u64, innovation: [f64; 4], innovation_std: [f64; 4], nis: f64,
    gate_threshold: f64, num_components: u32, decisions: u32, updates_total: u64,
    rejections_total: u64, ldv_calibration: [f64; 3], ldv_calibration_std: [f64; 3],
});

record_sample!(Heartbeat, Heartbeat, topic: topics::HEARTBEAT, schema: "ldvnav_msgs/msg/Heartbeat",
type_name: "ldvnav.Heartbeat.v2", log_time: |_s| None,
fields {
    wall_ns: u64, seq: u64, service_id: [u8; 32], pid: u32, state: u32, samples_out: u64,
    rejected_in: u64, lost: u64, imu_gaps: u64, imu_gap_s: f64,
});

/// The payload streams, in catalogue order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Stream {
    /// [`ImuIncrement`] on [`topics::IMU`].
    Imu,
    /// [`LdvDoppler`] on [`topics::LDV`].
    Ldv,
    /// [`GpsFix`] on [`topics::GPS`].
    Gps,
    /// [`TruthState`] on [`topics::TRUTH`].
    Truth,
    /// [`AlignmentSolution`] on [`topics::ALIGN`].
    Align,
    /// [`NavSolution`] on [`topics::NAV`].
    Nav,
    /// [`FilterStatus`] on [`topics::FILTER_STATUS`].
    FilterStatus,
    /// [`Heartbeat`] on [`topics::HEARTBEAT`].
    Heartbeat,
}

/// Everything a writer or reader needs to know about one channel.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChannelSpec {
    /// MCAP topic.
    pub topic: &'static str,
    /// Schema name.
    pub schema_name: &'static str,
    /// Schema encoding (`ros2msg` or `jsonschema`).
    pub schema_encoding: &'static str,
    /// Schema text.
    pub schema_text: String,
    /// Message encoding (`cdr` or `json`).
    pub message_encoding: &'static str,
    /// Versioned type name stored in the channel metadata under [`TYPE_NAME_KEY`].
    pub type_name: &'static str,
}

fn spec_of<T: RecordSample>() -> ChannelSpec {
    ChannelSpec {
        topic: T::TOPIC,
        schema_name: T::SCHEMA_NAME,
        schema_encoding: SCHEMA_ENCODING,
        schema_text: T::schema_text(),
        message_encoding: MESSAGE_ENCODING,
        type_name: T::TYPE_NAME,
    }
}

impl Stream {
    /// All payload streams.
    pub const ALL: [Stream; 8] = [
        Stream::Imu,
        Stream::Ldv,
        Stream::Gps,
        Stream::Truth,
        Stream::Align,
        Stream::Nav,
        Stream::FilterStatus,
        Stream::Heartbeat,
    ];

    /// Index into [`Stream::ALL`].
    pub fn index(self) -> usize {
        self as usize
    }

    /// The channel of this stream.
    pub fn spec(self) -> ChannelSpec {
        match self {
            Stream::Imu => spec_of::<ImuIncrement>(),
            Stream::Ldv => spec_of::<LdvDoppler>(),
            Stream::Gps => spec_of::<GpsFix>(),
            Stream::Truth => spec_of::<TruthState>(),
            Stream::Align => spec_of::<AlignmentSolution>(),
            Stream::Nav => spec_of::<NavSolution>(),
            Stream::FilterStatus => spec_of::<FilterStatus>(),
            Stream::Heartbeat => spec_of::<Heartbeat>(),
        }
    }

    /// Decodes a payload of this stream.
    pub fn decode(self, bytes: &[u8]) -> Result<Record, DecodeError> {
        fn d<T: RecordSample>(b: &[u8]) -> Result<Record, DecodeError> {
            T::decode(b).map(T::into_record)
        }
        match self {
            Stream::Imu => d::<ImuIncrement>(bytes),
            Stream::Ldv => d::<LdvDoppler>(bytes),
            Stream::Gps => d::<GpsFix>(bytes),
            Stream::Truth => d::<TruthState>(bytes),
            Stream::Align => d::<AlignmentSolution>(bytes),
            Stream::Nav => d::<NavSolution>(bytes),
            Stream::FilterStatus => d::<FilterStatus>(bytes),
            Stream::Heartbeat => d::<Heartbeat>(bytes),
        }
    }
}

/// The full channel catalogue: the payload streams, then the JSON channels (location fix, pose,
/// sequence gap, health log).
pub fn catalogue() -> Vec<ChannelSpec> {
    let mut v: Vec<ChannelSpec> = Stream::ALL.iter().map(|s| s.spec()).collect();
    v.push(crate::json::location_fix_spec());
    v.push(crate::json::pose_spec());
    v.push(crate::json::gap_spec());
    v.push(crate::json::log_spec());
    v
}

/// One decoded message, as the reader yields it.
#[derive(Debug, Clone, PartialEq)]
pub enum Record {
    /// From [`topics::IMU`].
    Imu(ImuIncrement),
    /// From [`topics::LDV`].
    Ldv(LdvDoppler),
    /// From [`topics::GPS`].
    Gps(GpsFix),
    /// From [`topics::TRUTH`].
    Truth(TruthState),
    /// From [`topics::ALIGN`].
    Align(AlignmentSolution),
    /// From [`topics::NAV`].
    Nav(NavSolution),
    /// From [`topics::FILTER_STATUS`].
    FilterStatus(FilterStatus),
    /// From [`topics::HEARTBEAT`].
    Heartbeat(Heartbeat),
    /// From [`topics::SEQUENCE_GAP`].
    Gap(GapEvent),
    /// From [`topics::LOG`].
    Log(crate::json::LogEvent),
    /// A message this layout does not decode: the derived [`topics::LOCATION_FIX`] and
    /// [`topics::POSE`] channels, an unknown topic, or a known topic with an unexpected schema /
    /// type version.
    Other {
        /// Its topic.
        topic: String,
    },
}
