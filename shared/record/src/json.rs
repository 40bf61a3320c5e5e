//! The JSON channels: `foxglove.LocationFix` (Map panel) and `foxglove.PoseInFrame` (3D panel)
//! derived from the navigation solution, and the sequence-gap events a recorder writes.

use ldvnav_samples::NavSolution;
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::sample::{ChannelSpec, topics};

/// Schema encoding of the JSON channels.
pub const JSON_SCHEMA_ENCODING: &str = "jsonschema";
/// Message encoding of the JSON channels.
pub const JSON_MESSAGE_ENCODING: &str = "json";
/// Foxglove's schema name; the Map panel only picks up channels with exactly this name.
pub const LOCATION_FIX_SCHEMA: &str = "foxglove.LocationFix";
/// Schema name of [`GapEvent`].
pub const GAP_SCHEMA: &str = "ldvnav.SequenceGap";
/// `frame_id` written into every location fix.
pub const LOCATION_FIX_FRAME: &str = "ldvnav_nav";
/// Foxglove's schema name of a timestamped pose; the 3D panel draws it as an arrow.
pub const POSE_SCHEMA: &str = "foxglove.PoseInFrame";
/// Foxglove's schema name of a log line; the Log panel shows these.
pub const LOG_SCHEMA: &str = "foxglove.Log";
/// `frame_id` of every pose: a local east-north-up plane at the file's first navigation fix.
pub const POSE_FRAME: &str = "ldvnav_enu";
/// Foxglove `PositionCovarianceType::DIAGONAL_KNOWN`.
const COVARIANCE_DIAGONAL_KNOWN: u8 = 2;

/// Foxglove `time`: seconds and nanoseconds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct FoxgloveTime {
    /// Whole seconds.
    pub sec: u64,
    /// Nanoseconds within the second.
    pub nsec: u32,
}

impl FoxgloveTime {
    /// Splits a nanosecond time stamp.
    pub fn from_ns(t_ns: u64) -> Self {
        FoxgloveTime {
            sec: t_ns / 1_000_000_000,
            nsec: (t_ns % 1_000_000_000) as u32,
        }
    }

    /// The stamp as nanoseconds.
    pub fn to_ns(self) -> u64 {
        self.sec
            .saturating_mul(1_000_000_000)
            .saturating_add(u64::from(self.nsec))
    }
}

/// `foxglove.LocationFix`, field names exactly as Foxglove's schema spells them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LocationFix {
    /// Time of the fix: in the file, on the calendar (the file's time origin + sensor time,
    /// like its log time); `from_nav` gives sensor time.
    pub timestamp: FoxgloveTime,
    /// Reference frame.
    pub frame_id: String,
    /// Latitude [deg].
    pub latitude: f64,
    /// Longitude [deg].
    pub longitude: f64,
    /// Altitude [m].
    pub altitude: f64,
    /// ENU position covariance, row-major 3×3 [m²].
    pub position_covariance: [f64; 9],
    /// 0 unknown, 1 approximated, 2 diagonal known, 3 known.
    pub position_covariance_type: u8,
}

impl LocationFix {
    /// The filter position of a navigation solution, with its diagonal covariance; `None`
    /// when the position is not finite (JSON has no NaN, and serde_json would write `null`,
    /// which the Map panel cannot place).
    pub fn from_nav(nav: &NavSolution) -> Option<Self> {
        let finite = [nav.lat_rad, nav.lon_rad, nav.height_m]
            .iter()
            .chain(nav.pos_std_enu_m.iter())
            .all(|v| v.is_finite());
        if !finite {
            return None;
        }
        let [se, sn, su] = nav.pos_std_enu_m;
        let mut cov = [0.0; 9];
        cov[0] = se * se;
        cov[4] = sn * sn;
        cov[8] = su * su;
        Some(LocationFix {
            timestamp: FoxgloveTime::from_ns(nav.t_ns),
            frame_id: LOCATION_FIX_FRAME.into(),
            latitude: nav.lat_rad.to_degrees(),
            longitude: nav.lon_rad.to_degrees(),
            altitude: nav.height_m,
            position_covariance: cov,
            position_covariance_type: COVARIANCE_DIAGONAL_KNOWN,
        })
    }
}

/// `foxglove.Vector3`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Vector3 {
    /// x [m].
    pub x: f64,
    /// y [m].
    pub y: f64,
    /// z [m].
    pub z: f64,
}

/// `foxglove.Quaternion` (scalar last, as Foxglove spells it).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    /// x.
    pub x: f64,
    /// y.
    pub y: f64,
    /// z.
    pub z: f64,
    /// w (scalar part).
    pub w: f64,
}

/// `foxglove.Pose`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// Position in the pose's frame [m].
    pub position: Vector3,
    /// Orientation in the pose's frame.
    pub orientation: Quaternion,
}

/// `foxglove.PoseInFrame`, field names exactly as Foxglove's schema spells them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseInFrame {
    /// Time of the pose (run-epoch sensor time).
    pub timestamp: FoxgloveTime,
    /// [`POSE_FRAME`].
    pub frame_id: String,
    /// The vehicle pose.
    pub pose: Pose,
}

/// WGS-84 semi-major axis [m] and first eccentricity squared.
const WGS84_A_M: f64 = 6_378_137.0;
const WGS84_E2: f64 = 6.694_379_990_14e-3;

impl PoseInFrame {
    /// The filter pose of `nav` in the east-north-up plane tangent at `origin` (lat, lon
    /// [rad], height [m]). The position uses the origin's meridian and prime-vertical radii:
    /// a display approximation (centimetres over a few km, ~0.1 % of the distance beyond), not
    /// a navigation output. The orientation is that of the vehicle's forward-left-up frame, the
    /// ROS/Foxglove body convention, so the 3D panel's arrow (its x axis) points forward rather
    /// than along our body x (right). `None` when a value is not finite (JSON has no NaN).
    pub fn from_nav(nav: &NavSolution, origin: [f64; 3]) -> Option<Self> {
        let all_finite = [nav.lat_rad, nav.lon_rad, nav.height_m]
            .iter()
            .chain(&nav.q_nb)
            .chain(&origin)
            .all(|v| v.is_finite());
        if !all_finite {
            return None;
        }
        let [lat0, lon0, h0] = origin;
        let s2 = lat0.sin().powi(2);
        let w = (1.0 - WGS84_E2 * s2).sqrt();
        let r_meridian = WGS84_A_M * (1.0 - WGS84_E2) / (w * w * w) + h0;
        let r_prime = WGS84_A_M / w + h0;
        let position = Vector3 {
            x: (nav.lon_rad - lon0) * r_prime * lat0.cos(),
            y: (nav.lat_rad - lat0) * r_meridian,
            z: nav.height_m - h0,
        };
        // C_flu^rfu is +90° about up: forward (FLU x) is our body y, left (FLU y) is -x.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let [w, x, y, z] = quat_mul(nav.q_nb, [h, 0.0, 0.0, h]);
        Some(PoseInFrame {
            timestamp: FoxgloveTime::from_ns(nav.t_ns),
            frame_id: POSE_FRAME.into(),
            pose: Pose {
                position,
                orientation: Quaternion { x, y, z, w },
            },
        })
    }
}

/// Hamilton product of scalar-first quaternions.
fn quat_mul(a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
    let [aw, ax, ay, az] = a;
    let [bw, bx, by, bz] = b;
    [
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ]
}

/// Severity of a [`LogEvent`], numbered as Foxglove's `LogLevel`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
#[repr(u8)]
pub enum LogLevel {
    /// Detail for debugging.
    Debug = 1,
    /// Normal operation worth a line (a producer attached, a file started).
    Info = 2,
    /// Something was lost or degraded but recording goes on.
    Warning = 3,
    /// A service failed.
    Error = 4,
    /// A service cannot continue.
    Fatal = 5,
}

/// A service health event as a `foxglove.Log` line (field names as Foxglove spells them).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct LogEvent {
    /// When: sensor time in this crate's API; in the file on the calendar (the writer adds
    /// the file's time origin, the reader takes it off again).
    pub timestamp: FoxgloveTime,
    /// [`LogLevel`] as its number (0 would be "unknown").
    pub level: u8,
    /// What happened.
    pub message: String,
    /// Who reports it (service or component name).
    pub name: String,
    /// Source file, empty when not applicable.
    pub file: String,
    /// Source line, 0 when not applicable.
    pub line: u32,
}

impl LogEvent {
    /// An event at sensor time `t_ns`.
    pub fn new(t_ns: u64, level: LogLevel, name: &str, message: impl Into<String>) -> Self {
        LogEvent {
            timestamp: FoxgloveTime::from_ns(t_ns),
            level: level as u8,
            message: message.into(),
            name: name.into(),
            file: String::new(),
            line: 0,
        }
    }
}

/// Samples lost on one stream, as a recorder detected them from the sequence numbers.
///
/// `from_seq..=to_seq` is the inclusive range of **missing** sequence numbers of `publisher` on
/// `topic`, so `to_seq - from_seq + 1` samples were lost. Sequence numbers restart per
/// publisher (docs/platform.md), hence the publisher id.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct GapEvent {
    /// Topic of the stream with the gap.
    pub topic: String,
    /// Publisher id (as the recorder prints it).
    pub publisher: String,
    /// First missing sequence number.
    pub from_seq: u64,
    /// Last missing sequence number.
    pub to_seq: u64,
    /// Sensor time at which the gap was detected [ns] (also the log time).
    pub t_ns: u64,
}

impl GapEvent {
    /// Number of samples lost.
    pub fn lost(&self) -> u64 {
        self.to_seq.saturating_sub(self.from_seq).saturating_add(1)
    }
}

fn time_schema() -> serde_json::Value {
    json!({
        "type": "object",
        "title": "time",
        "properties": {
            "sec": { "type": "integer", "minimum": 0 },
            "nsec": { "type": "integer", "minimum": 0, "maximum": 999_999_999 }
        }
    })
}

/// A Foxglove enum field: an integer whose values 0, 1, … carry these names.
fn int_enum(names: &[&str]) -> serde_json::Value {
    let cases: Vec<_> = names
        .iter()
        .enumerate()
        .map(|(i, n)| json!({ "title": n, "const": i }))
        .collect();
    json!({ "type": "integer", "oneOf": cases })
}

/// The `foxglove.LocationFix` channel.
pub fn location_fix_spec() -> ChannelSpec {
    let number = json!({ "type": "number" });
    let schema = json!({
        "title": LOCATION_FIX_SCHEMA,
        "description": "A navigation satellite fix for any Global Navigation Satellite System",
        "type": "object",
        "properties": {
            "timestamp": time_schema(),
            "frame_id": { "type": "string" },
            "latitude": number,
            "longitude": number,
            "altitude": number,
            "position_covariance": {
                "type": "array", "items": number, "minItems": 9, "maxItems": 9
            },
            "position_covariance_type":
                int_enum(&["UNKNOWN", "APPROXIMATED", "DIAGONAL_KNOWN", "KNOWN"])
        }
    });
    ChannelSpec {
        topic: topics::LOCATION_FIX,
        schema_name: LOCATION_FIX_SCHEMA,
        schema_encoding: JSON_SCHEMA_ENCODING,
        schema_text: schema.to_string(),
        message_encoding: JSON_MESSAGE_ENCODING,
        type_name: "foxglove.LocationFix",
    }
}

/// The `foxglove.PoseInFrame` channel.
pub fn pose_spec() -> ChannelSpec {
    let number = json!({ "type": "number" });
    let xyz = |title: &str, extra: &[&str]| {
        let mut props = serde_json::Map::new();
        for k in ["x", "y", "z"].iter().chain(extra) {
            props.insert((*k).to_string(), number.clone());
        }
        json!({ "title": title, "type": "object", "properties": props })
    };
    let schema = json!({
        "title": POSE_SCHEMA,
        "description": "Vehicle pose from the ldvnav navigation filter, in a local east-north-up frame",
        "type": "object",
        "properties": {
            "timestamp": time_schema(),
            "frame_id": { "type": "string" },
            "pose": {
                "title": "foxglove.Pose",
                "type": "object",
                "properties": {
                    "position": xyz("foxglove.Vector3", &[]),
                    "orientation": xyz("foxglove.Quaternion", &["w"])
                }
            }
        }
    });
    ChannelSpec {
        topic: topics::POSE,
        schema_name: POSE_SCHEMA,
        schema_encoding: JSON_SCHEMA_ENCODING,
        schema_text: schema.to_string(),
        message_encoding: JSON_MESSAGE_ENCODING,
        type_name: POSE_SCHEMA,
    }
}

/// The `foxglove.Log` channel of service health events.
pub fn log_spec() -> ChannelSpec {
    let schema = json!({
        "title": LOG_SCHEMA,
        "description": "Service health events of an ldvnav recording",
        "type": "object",
        "properties": {
            "timestamp": time_schema(),
            "level": int_enum(&["UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"]),
            "message": { "type": "string" },
            "name": { "type": "string" },
            "file": { "type": "string" },
            "line": { "type": "integer", "minimum": 0 }
        }
    });
    ChannelSpec {
        topic: topics::LOG,
        schema_name: LOG_SCHEMA,
        schema_encoding: JSON_SCHEMA_ENCODING,
        schema_text: schema.to_string(),
        message_encoding: JSON_MESSAGE_ENCODING,
        type_name: LOG_SCHEMA,
    }
}

/// The sequence-gap channel.
pub fn gap_spec() -> ChannelSpec {
    let uint = json!({ "type": "integer", "minimum": 0 });
    let schema = json!({
        "title": GAP_SCHEMA,
        "description": "Inclusive range [from_seq, to_seq] of sequence numbers missing from one publisher on one topic",
        "type": "object",
        "properties": {
            "topic": { "type": "string" },
            "publisher": { "type": "string" },
            "from_seq": uint,
            "to_seq": uint,
            "t_ns": uint
        },
        "required": ["topic", "publisher", "from_seq", "to_seq", "t_ns"]
    });
    ChannelSpec {
        topic: topics::SEQUENCE_GAP,
        schema_name: GAP_SCHEMA,
        schema_encoding: JSON_SCHEMA_ENCODING,
        schema_text: schema.to_string(),
        message_encoding: JSON_MESSAGE_ENCODING,
        type_name: "ldvnav.SequenceGap.v1",
    }
}
