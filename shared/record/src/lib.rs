//! The MCAP layout of every ldvnav recording, for all its writers and readers (simulator,
//! recorder, offline runner, evaluation, replay).
//!
//! # Layout
//! - One channel per payload stream ([`topics`]), schema encoding `ros2msg`, message encoding
//!   `cdr` (little-endian, 4-byte encapsulation header, fixed arrays as fixed arrays), schema
//!   name `ldvnav_msgs/msg/<Type>`. The schema text is generated from the same field list as
//!   the codec ([`RecordSample`]); the channel metadata carries the versioned type name
//!   (`type_name = ldvnav.ImuIncrement.v1`), which the reader checks before decoding.
//! - `/nav/location_fix`: `foxglove.LocationFix` (jsonschema + json) derived from
//!   `NavSolution`, decimated, for Foxglove's Map panel.
//! - `/nav/pose`: `foxglove.PoseInFrame` (jsonschema + json) in a local east-north-up frame,
//!   decimated with the location fix, for Foxglove's 3D panel.
//! - `/health/sequence_gap`: [`GapEvent`] (jsonschema + json), written by [`Recorder`] when a
//!   producer's sequence numbers jump.
//! - `/health/log`: `foxglove.Log` (jsonschema + json) service health events ([`LogEvent`]):
//!   producers attaching, services starting or failing; Foxglove's Log panel shows them.
//! - Log time = the sample's sensor time `t_ns` (run epoch); publish time = log time unless the
//!   writer is given one. Heartbeats (wall-clock stamped) are logged at the latest log time.
//! - Metadata records under the names in [`metadata`].
//!
//! # Crash safety
//! [`Writer`] never seeks and flushes at least every `flush_interval_ns` of log time (1 s by
//! default); [`Recorder`] flushes every 0.5 s of log *and* wall time, so a killed recorder loses
//! at most ~0.5 s (0.47 s measured at the worst point, tests/tests/crash.rs). [`Reader`] reads a
//! file without footer up to its last whole record and says so ([`FileEnd::Unfinished`]).
//! Flushing hands the data to the OS, which keeps it across a killed process; it does not
//! `fsync`, so a power cut can lose what the kernel had not yet written.
//!
//! # Recording live
//! [`Recorder`] is the core of the recorder service: the service subscribes to every stream and
//! passes each sample with its publisher id and receive time to [`Recorder::record`], calls
//! [`Recorder::tick`] when idle and [`Recorder::finish`] on SIGTERM / SIGINT. It detects
//! sequence gaps per (stream, publisher), logs them to `/health/sequence_gap` and
//! `/health/log`, and rotates files by size or duration ([`RecorderOptions`]);
//! [`recording_files`] lists the files of a rotated recording for replay.

#![deny(unsafe_code)]
#![warn(missing_docs)]

pub mod cdr;
mod json;
mod reader;
mod recorder;
mod sample;
mod writer;

pub use json::{
    FoxgloveTime, GAP_SCHEMA, GapEvent, JSON_MESSAGE_ENCODING, JSON_SCHEMA_ENCODING,
    LOCATION_FIX_FRAME, LOCATION_FIX_SCHEMA, LOG_SCHEMA, LocationFix, LogEvent, LogLevel,
    POSE_FRAME, POSE_SCHEMA, Pose, PoseInFrame, Quaternion, Vector3, gap_spec, location_fix_spec,
    log_spec, pose_spec,
};
pub use reader::{
    FileEnd, Location, ReadError, ReadStats, Reader, Recording, UnknownChannel, read_all,
    read_all_but, read_from,
};
pub use recorder::{
    PublisherId, Recorder, RecorderOptions, RecorderStats, RecorderSummary, recording_files,
};
pub use sample::{
    ChannelSpec, DecodeError, MESSAGE_ENCODING, Record, RecordSample, SCHEMA_ENCODING, Stream,
    TYPE_NAME_KEY, catalogue, topics,
};
pub use writer::{
    DEFAULT_TIME_ORIGIN_UNIX_NS, WriteError, WriteStats, Writer, WriterOptions, metadata,
};
