//! The crash-safe MCAP writer of the project layout.
//!
//! Crash safety follows the measurements in docs/platform.md: the mcap writer runs with
//! `disable_seeking(true)` on a [`NoSeek`] stream, so nothing is ever rewritten in place and a
//! killed process leaves a file that is valid up to the last completed write; the open chunk and
//! the `BufWriter` are pushed out by a `flush()` at least every `flush_interval_ns` of log time,
//! which bounds the loss on `kill -9` to that interval. zstd runs on the calling thread
//! (`compression_threads(0)`), which was faster than the threaded default on two cores.

use std::any::Any;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use ldvnav_samples::NavSolution;
use mcap::records::{MessageHeader, Metadata};
use mcap::write::NoSeek;
use mcap::{Compression, McapError, WriteOptions};

use crate::json::{FoxgloveTime, GapEvent, LocationFix, LogEvent, PoseInFrame};
use crate::sample::{ChannelSpec, RecordSample, Stream, TYPE_NAME_KEY, catalogue};

/// Well-known metadata record names.
pub mod metadata {
    /// The scenario file the run was generated from (text).
    pub const SCENARIO: &str = "ldvnav.scenario";
    /// The service / filter configuration (text).
    pub const CONFIG: &str = "ldvnav.config";
    /// Sensor calibration in use (text or key/value).
    pub const CALIBRATION: &str = "ldvnav.calibration";
    /// Software version of the writing process (`version`, `git` keys, ...).
    pub const SOFTWARE: &str = "ldvnav.software";
    /// The simulator's random vehicle draw: seed and sampled error parameters.
    pub const VEHICLE_DRAW: &str = "ldvnav.vehicle_draw";
    /// A live recording: start wall time, segment number, previous segment (see
    /// [`Recorder`](crate::Recorder)).
    pub const RECORDING: &str = "ldvnav.recording";
    /// The file's time origin (`origin_unix_ns`): every message's log and publish time is this
    /// Unix instant plus the sample's sensor stamp (see [`WriterOptions::time_origin_unix_ns`]).
    pub const TIME: &str = "ldvnav.time";
    /// Key of [`TIME`]'s origin [ns since the Unix epoch].
    pub const ORIGIN_UNIX_NS_KEY: &str = "origin_unix_ns";
    /// Origin (`lat_rad`, `lon_rad`, `height_m`) of the `foxglove.PoseInFrame` east-north-up
    /// frame: the drive's when the writer is told it ([`Writer::set_pose_origin`]; a
    /// recorder keeps one origin across its rotated files), else the file's first finite
    /// navigation fix.
    pub const POSE_ORIGIN: &str = "ldvnav.pose_origin";
    /// Key under which [`Writer::write_text_metadata`](crate::Writer::write_text_metadata) stores
    /// the text.
    pub const TEXT_KEY: &str = "text";
    /// Key under which it stores the text's format (`toml`, `json`, ...).
    pub const FORMAT_KEY: &str = "format";

    /// The entries of a text document record: [`FORMAT_KEY`] and [`TEXT_KEY`].
    pub fn text_entries(format: &str, text: &str) -> std::collections::BTreeMap<String, String> {
        std::collections::BTreeMap::from([
            (FORMAT_KEY.to_string(), format.to_string()),
            (TEXT_KEY.to_string(), text.to_string()),
        ])
    }
}

/// Writer settings.
#[derive(Debug, Clone, PartialEq)]
pub struct WriterOptions {
    /// zstd-compress chunks (ignored when unchunked: MCAP compresses chunks only).
    pub compression: bool,
    /// Target uncompressed chunk size [bytes]; `None` writes messages unchunked (no chunk CRCs
    /// and no compression, but nothing is held in memory between flushes beyond the BufWriter).
    pub chunk_size: Option<u64>,
    /// Flush (close the chunk, flush the stream) whenever log time advanced this much [ns].
    pub flush_interval_ns: u64,
    /// Write a `foxglove.LocationFix` and a `foxglove.PoseInFrame` from a NavSolution at most
    /// this often [ns] (Foxglove's Map and 3D panels do not need 200 Hz, and JSON is ~10× the
    /// CDR size); `None` disables both.
    pub foxglove_interval_ns: Option<u64>,
    /// zstd level (0 = library default).
    pub compression_level: u32,
    /// The Unix instant of sensor time 0 [ns]: MCAP log and publish times are this plus the
    /// sensor stamp, so viewers show the drive on the calendar (a live set's epoch as Unix
    /// time; simulated and imported data [`DEFAULT_TIME_ORIGIN_UNIX_NS`] unless they carry
    /// their own). Written into the file as metadata [`metadata::TIME`]; the reader subtracts
    /// it again, so every API of this crate stays in sensor time.
    pub time_origin_unix_ns: u64,
}

/// Sensor time 0 of simulated data and of imports without absolute stamps:
/// 2018-01-01T00:00:00Z, the year of the paper this project follows. A documented constant,
/// not "now", so the same input always gives the same bytes.
pub const DEFAULT_TIME_ORIGIN_UNIX_NS: u64 = 1_514_764_800_000_000_000;

impl Default for WriterOptions {
    fn default() -> Self {
        WriterOptions {
            compression: true,
            // Small chunks: at the real-time rates a one-second flush closes a ~60 KB chunk
            // anyway; the cap keeps memory and per-crash loss small in faster-than-real-time runs.
            chunk_size: Some(64 * 1024),
            flush_interval_ns: 1_000_000_000,
            foxglove_interval_ns: Some(100_000_000),
            compression_level: 1,
            time_origin_unix_ns: DEFAULT_TIME_ORIGIN_UNIX_NS,
        }
    }
}

/// Why a write failed. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum WriteError {
    /// The file could not be created.
    #[error("cannot create recording {path}")]
    Create {
        /// File.
        path: String,
        /// Cause.
        #[source]
        source: io::Error,
    },
    /// The mcap writer failed.
    #[error("{path}: writing {what} failed")]
    Mcap {
        /// File.
        path: String,
        /// What was being written (topic, metadata name, ...).
        what: String,
        /// Cause.
        #[source]
        source: McapError,
    },
    /// Flushing the underlying stream failed.
    #[error("{path}: flushing the stream failed")]
    Flush {
        /// File.
        path: String,
        /// Cause.
        #[source]
        source: io::Error,
    },
    /// A JSON message could not be encoded.
    #[error("{path}: encoding {what} as JSON failed")]
    Json {
        /// File.
        path: String,
        /// What was being encoded.
        what: String,
        /// Cause.
        #[source]
        source: serde_json::Error,
    },
}

/// Counts of what a writer wrote.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct WriteStats {
    /// Messages written, all channels.
    pub messages: u64,
    /// Of which `foxglove.LocationFix`.
    pub location_fixes: u64,
    /// Of which `foxglove.PoseInFrame`.
    pub poses: u64,
    /// Of which gap events.
    pub gaps: u64,
    /// Of which health log events.
    pub logs: u64,
    /// Flushes done (explicit and periodic).
    pub flushes: u64,
    /// Of which also synced to the disk ([`Writer::sync`]).
    pub syncs: u64,
}

/// Channel slots, in [`catalogue`] order: the payload streams by [`Stream::index`], then the
/// JSON channels.
const FIX_SLOT: usize = Stream::ALL.len();
const POSE_SLOT: usize = Stream::ALL.len() + 1;
const GAP_SLOT: usize = Stream::ALL.len() + 2;
const LOG_SLOT: usize = Stream::ALL.len() + 3;
const SLOTS: usize = Stream::ALL.len() + 4;

/// Counts the bytes handed to the stream, for size-based rotation. The count is shared because
/// the mcap writer owns the stream and offers no way to reach it until `into_inner`.
struct Counted<W> {
    inner: W,
    bytes: Arc<AtomicU64>,
}

impl<W: Write> Write for Counted<W> {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.bytes.fetch_add(n as u64, Ordering::Relaxed);
        Ok(n)
    }
    fn flush(&mut self) -> io::Result<()> {
        self.inner.flush()
    }
}

/// Writes one recording in the project layout.
///
/// Dropping it without [`Writer::finish`] still finishes the file (the mcap writer's `Drop`
/// writes the summary) but swallows errors; only a killed process leaves an unfinished file.
pub struct Writer<W: Write> {
    inner: mcap::Writer<NoSeek<Counted<W>>>,
    bytes: Arc<AtomicU64>,
    path: String,
    opts: WriterOptions,
    channel_ids: [u16; SLOTS],
    sequence: [u32; SLOTS],
    buf: Vec<u8>,
    last_log_ns: u64,
    next_flush_ns: Option<u64>,
    next_fix_ns: u64,
    pose_origin: Option<[f64; 3]>,
    stats: WriteStats,
    /// The file behind the stream (a second handle), for [`Writer::sync`]; and whether its
    /// directory entry was synced yet.
    sync_file: Option<(File, bool)>,
    /// Whether the [`metadata::TIME`] record is in the file (it precedes the first message).
    origin_written: bool,
}

impl Writer<BufWriter<File>> {
    /// Creates (truncates) `path`.
    pub fn create(path: impl AsRef<Path>, opts: WriterOptions) -> Result<Self, WriteError> {
        let path = path.as_ref();
        let name = path.display().to_string();
        let file = File::create(path).map_err(|source| WriteError::Create {
            path: name.clone(),
            source,
        })?;
        // Only a regular file is synced: fsync on a FIFO or a character device (a viewer's
        // pipe, /dev/null) fails with EINVAL, and there is no disk behind it to wait for.
        let sync = file
            .metadata()
            .is_ok_and(|m| m.is_file())
            .then(|| file.try_clone().ok())
            .flatten()
            .map(|f| (f, false));
        let mut w = Self::from_writer(BufWriter::with_capacity(64 * 1024, file), name, opts)?;
        w.sync_file = sync;
        Ok(w)
    }
}

impl<W: Write> Writer<W> {
    /// Writes to any stream; `name` is used in error messages.
    pub fn from_writer(
        w: W,
        name: impl Into<String>,
        opts: WriterOptions,
    ) -> Result<Self, WriteError> {
        let path = name.into();
        let compression = if opts.compression {
            Some(Compression::Zstd)
        } else {
            None
        };
        let mcap_err = |what: &str, source| WriteError::Mcap {
            path: path.clone(),
            what: what.into(),
            source,
        };
        let bytes = Arc::new(AtomicU64::new(0));
        let counted = Counted {
            inner: w,
            bytes: Arc::clone(&bytes),
        };
        let mut inner = WriteOptions::new()
            .library(format!("ldvnav-record {}", env!("CARGO_PKG_VERSION")))
            .compression(compression)
            .compression_level(opts.compression_level)
            .compression_threads(0)
            .use_chunks(opts.chunk_size.is_some())
            .chunk_size(opts.chunk_size)
            .disable_seeking(true)
            .create(NoSeek::new(counted))
            .map_err(|e| mcap_err("the header", e))?;

        // Register the whole catalogue up front, so every file self-describes even for streams
        // that stay empty, and flush at once so the definitions sit in their own small chunk at
        // the start of the file, apart from any later damage.
        let mut channel_ids = [0u16; SLOTS];
        for (slot, spec) in catalogue().iter().enumerate() {
            channel_ids[slot] =
                add_channel(&mut inner, spec).map_err(|e| mcap_err(spec.topic, e))?;
        }
        inner
            .flush()
            .map_err(|e| mcap_err("the channel definitions", e))?;

        Ok(Writer {
            inner,
            bytes,
            path,
            opts,
            channel_ids,
            sequence: [0; SLOTS],
            buf: Vec::with_capacity(512),
            last_log_ns: 0,
            next_flush_ns: None,
            next_fix_ns: 0,
            pose_origin: None,
            stats: WriteStats::default(),
            sync_file: None,
            origin_written: false,
        })
    }

    /// Sets the file's time origin ([`WriterOptions::time_origin_unix_ns`]) while no message
    /// is written yet (a recorder that learns the set's epoch from its first sample); `false`
    /// once the file's times are fixed.
    pub fn set_time_origin_unix_ns(&mut self, origin_unix_ns: u64) -> bool {
        if self.origin_written {
            return false;
        }
        self.opts.time_origin_unix_ns = origin_unix_ns;
        true
    }

    /// The file's time origin [ns since the Unix epoch].
    pub fn time_origin_unix_ns(&self) -> u64 {
        self.opts.time_origin_unix_ns
    }

    /// Writes a sample at its own log time ([`RecordSample::log_time_ns`]), publish time = log
    /// time.
    pub fn write<T: RecordSample>(&mut self, sample: &T) -> Result<(), WriteError> {
        let log = sample.log_time_ns().unwrap_or(self.last_log_ns);
        self.write_at(sample, log, log)
    }

    /// Writes a sample at its own log time with an explicit publish time (e.g. the receive
    /// wall time of a live recorder).
    pub fn write_with_publish_time<T: RecordSample>(
        &mut self,
        sample: &T,
        publish_time_ns: u64,
    ) -> Result<(), WriteError> {
        let log = sample.log_time_ns().unwrap_or(self.last_log_ns);
        self.write_at(sample, log, publish_time_ns)
    }

    /// Writes a sample with explicit log and publish times.
    pub fn write_at<T: RecordSample>(
        &mut self,
        sample: &T,
        log_time_ns: u64,
        publish_time_ns: u64,
    ) -> Result<(), WriteError> {
        self.buf.clear();
        sample.encode(&mut self.buf);
        self.put(T::STREAM.index(), log_time_ns, publish_time_ns)?;
        if let Some(nav) = (sample as &dyn Any).downcast_ref::<NavSolution>() {
            self.maybe_foxglove(nav, log_time_ns, publish_time_ns)?;
        }
        self.maybe_flush()
    }

    /// Records a sequence gap: `from_seq..=to_seq` of `publisher` on `topic` are missing.
    pub fn write_gap(
        &mut self,
        topic: &str,
        publisher: &str,
        from_seq: u64,
        to_seq: u64,
        t_ns: u64,
    ) -> Result<(), WriteError> {
        let gap = GapEvent {
            topic: topic.into(),
            publisher: publisher.into(),
            from_seq,
            to_seq,
            t_ns,
        };
        self.put_json(&gap, "a gap event", GAP_SLOT, t_ns, t_ns)?;
        self.stats.gaps += 1;
        self.maybe_flush()
    }

    /// Writes a health event to [`topics::LOG`](crate::topics::LOG), logged at the event's
    /// timestamp, published at `publish_time_ns`.
    pub fn write_log(&mut self, event: &LogEvent, publish_time_ns: u64) -> Result<(), WriteError> {
        let log_ns = event.timestamp.to_ns();
        // Foxglove's Log panel shows the event's own timestamp: on the calendar, like the
        // message's log time.
        let shown = LogEvent {
            timestamp: self.absolute(event.timestamp),
            ..event.clone()
        };
        self.put_json(&shown, "a log event", LOG_SLOT, log_ns, publish_time_ns)?;
        self.stats.logs += 1;
        self.maybe_flush()
    }

    /// Writes a metadata record. Metadata is written outside chunks (the mcap writer closes
    /// the open chunk first); write it at the start so a crash cannot lose it.
    pub fn write_metadata(
        &mut self,
        name: &str,
        entries: &BTreeMap<String, String>,
    ) -> Result<(), WriteError> {
        let record = Metadata {
            name: name.into(),
            metadata: entries.clone(),
        };
        self.inner
            .write_metadata(&record)
            .map_err(|source| WriteError::Mcap {
                path: self.path.clone(),
                what: format!("metadata {name}"),
                source,
            })
    }

    /// Writes a text document (scenario, config, ...) as metadata `name` with keys
    /// [`metadata::FORMAT_KEY`] and [`metadata::TEXT_KEY`].
    pub fn write_text_metadata(
        &mut self,
        name: &str,
        format: &str,
        text: &str,
    ) -> Result<(), WriteError> {
        self.write_metadata(name, &metadata::text_entries(format, text))
    }

    /// Closes the open chunk and flushes the stream: everything written so far survives a kill.
    /// A live recorder should also call this from an idle timer, since the automatic flush is
    /// driven by log time and log time stops when the inputs stop.
    pub fn flush(&mut self) -> Result<(), WriteError> {
        self.stats.flushes += 1;
        self.inner.flush().map_err(|source| WriteError::Mcap {
            path: self.path.clone(),
            what: "a flush".into(),
            source,
        })
    }

    /// [`Writer::flush`], then has the operating system put the file's data on the disk
    /// (fdatasync; the first time also its directory entry): what was written survives a power
    /// loss, not only a killed process. Returns the file's length at that point: a file cut
    /// there (the unsynced pages a power loss drops) reads back with everything before it.
    /// A writer without a file behind it ([`Writer::from_writer`]) only flushes.
    pub fn sync(&mut self) -> Result<u64, WriteError> {
        self.flush()?;
        if let Some((f, dir_synced)) = self.sync_file.as_mut() {
            let err = |source| WriteError::Flush {
                path: self.path.clone(),
                source,
            };
            f.sync_data().map_err(err)?;
            if !*dir_synced {
                if let Some(dir) = Path::new(&self.path).parent() {
                    let dir = if dir.as_os_str().is_empty() {
                        Path::new(".")
                    } else {
                        dir
                    };
                    File::open(dir).and_then(|d| d.sync_all()).map_err(err)?;
                }
                *dir_synced = true;
            }
            self.stats.syncs += 1;
        }
        Ok(self.bytes_written())
    }

    /// What was written so far.
    pub fn stats(&self) -> WriteStats {
        self.stats
    }

    /// Bytes handed to the stream so far. The open chunk is not counted until it closes (at
    /// most `chunk_size` plus a flush interval behind).
    pub fn bytes_written(&self) -> u64 {
        self.bytes.load(Ordering::Relaxed)
    }

    /// The file name used in errors.
    pub fn path(&self) -> &str {
        &self.path
    }

    /// Largest log time written so far [ns].
    pub fn last_log_time_ns(&self) -> u64 {
        self.last_log_ns
    }

    /// Writes the summary, footer and end magic, flushes (and syncs a file to the disk), and
    /// returns the stream.
    pub fn finish_into_inner(mut self) -> Result<(W, WriteStats), WriteError> {
        // A finished file (a clean stop, a rotation) goes to the disk as a whole.
        let sync = self.sync_file.take();
        self.inner.finish().map_err(|source| WriteError::Mcap {
            path: self.path.clone(),
            what: "the summary".into(),
            source,
        })?;
        let stats = self.stats;
        let path = self.path.clone();
        let mut w = self.inner.into_inner().into_inner().inner;
        w.flush().map_err(|source| WriteError::Flush {
            path: path.clone(),
            source,
        })?;
        if let Some((f, _)) = sync {
            f.sync_data()
                .map_err(|source| WriteError::Flush { path, source })?;
        }
        Ok((w, stats))
    }

    /// Finishes the file (see [`Writer::finish_into_inner`]).
    pub fn finish(self) -> Result<WriteStats, WriteError> {
        self.finish_into_inner().map(|(_, s)| s)
    }

    /// A sensor-time Foxglove timestamp on the file's calendar ([`WriterOptions::time_origin_unix_ns`]).
    fn absolute(&self, t: FoxgloveTime) -> FoxgloveTime {
        FoxgloveTime::from_ns(t.to_ns().saturating_add(self.opts.time_origin_unix_ns))
    }

    fn put(&mut self, slot: usize, log_time: u64, publish_time: u64) -> Result<(), WriteError> {
        if !self.origin_written {
            // Before the first message, so a streaming reader knows the origin from it on.
            let entries = BTreeMap::from([(
                metadata::ORIGIN_UNIX_NS_KEY.to_string(),
                self.opts.time_origin_unix_ns.to_string(),
            )]);
            self.write_metadata(metadata::TIME, &entries)?;
            self.origin_written = true;
        }
        let header = MessageHeader {
            channel_id: self.channel_ids[slot],
            // Per-channel write counter: a hole in it means the writer lost messages, which the
            // payload `seq` (producer side) cannot tell.
            sequence: self.sequence[slot],
            log_time: log_time.saturating_add(self.opts.time_origin_unix_ns),
            publish_time: publish_time.saturating_add(self.opts.time_origin_unix_ns),
        };
        self.sequence[slot] = self.sequence[slot].wrapping_add(1);
        self.inner
            .write_to_known_channel(&header, &self.buf)
            .map_err(|source| WriteError::Mcap {
                path: self.path.clone(),
                what: format!("a message on {}", catalogue_topic(slot)),
                source,
            })?;
        self.stats.messages += 1;
        self.last_log_ns = self.last_log_ns.max(log_time);
        Ok(())
    }

    /// Sets the origin of the `foxglove.PoseInFrame` frame (lat, lon [rad], height [m]) and
    /// records it ([`metadata::POSE_ORIGIN`]), unless the file already has one: every pose of
    /// the file is then relative to it, so the files of one drive share one frame.
    pub fn set_pose_origin(&mut self, o: [f64; 3]) -> Result<(), WriteError> {
        if self.pose_origin.is_some() || !o.iter().all(|v| v.is_finite()) {
            return Ok(());
        }
        let entries = [("lat_rad", o[0]), ("lon_rad", o[1]), ("height_m", o[2])]
            .into_iter()
            // `{:e}` of an f64 prints the shortest digits that parse back exactly.
            .map(|(k, v)| (k.to_string(), format!("{v:e}")))
            .collect();
        self.write_metadata(metadata::POSE_ORIGIN, &entries)?;
        self.pose_origin = Some(o);
        Ok(())
    }

    /// The origin of this file's `foxglove.PoseInFrame` frame, once known.
    pub fn pose_origin(&self) -> Option<[f64; 3]> {
        self.pose_origin
    }

    /// The Foxglove views of a navigation solution, decimated together so the Map and 3D
    /// panels show the same instants.
    fn maybe_foxglove(
        &mut self,
        nav: &NavSolution,
        log_time: u64,
        publish_time: u64,
    ) -> Result<(), WriteError> {
        let Some(interval) = self.opts.foxglove_interval_ns else {
            return Ok(());
        };
        if nav.t_ns < self.next_fix_ns {
            return Ok(());
        }
        let Some(mut fix) = LocationFix::from_nav(nav) else {
            return Ok(());
        };
        fix.timestamp = self.absolute(fix.timestamp);
        self.put_json(&fix, "a location fix", FIX_SLOT, log_time, publish_time)?;
        self.stats.location_fixes += 1;
        let origin = match self.pose_origin {
            Some(o) => o,
            None => {
                let o = [nav.lat_rad, nav.lon_rad, nav.height_m];
                self.set_pose_origin(o)?;
                o
            }
        };
        if let Some(mut pose) = PoseInFrame::from_nav(nav, origin) {
            pose.timestamp = self.absolute(pose.timestamp);
            self.put_json(&pose, "a pose", POSE_SLOT, log_time, publish_time)?;
            self.stats.poses += 1;
        }
        self.next_fix_ns = nav.t_ns.saturating_add(interval);
        Ok(())
    }

    fn put_json<T: serde::Serialize>(
        &mut self,
        value: &T,
        what: &str,
        slot: usize,
        log_time: u64,
        publish_time: u64,
    ) -> Result<(), WriteError> {
        self.buf.clear();
        serde_json::to_writer(&mut self.buf, value).map_err(|source| WriteError::Json {
            path: self.path.clone(),
            what: what.into(),
            source,
        })?;
        self.put(slot, log_time, publish_time)
    }

    /// Flushes once log time passed the next flush mark. The mark follows the largest log time
    /// seen, so out-of-order streams cannot cause a flush per message.
    fn maybe_flush(&mut self) -> Result<(), WriteError> {
        match self.next_flush_ns {
            None => {
                self.next_flush_ns =
                    Some(self.last_log_ns.saturating_add(self.opts.flush_interval_ns));
                Ok(())
            }
            Some(mark) if self.last_log_ns >= mark => {
                self.next_flush_ns =
                    Some(self.last_log_ns.saturating_add(self.opts.flush_interval_ns));
                self.flush()
            }
            Some(_) => Ok(()),
        }
    }
}

fn catalogue_topic(slot: usize) -> &'static str {
    match Stream::ALL.get(slot) {
        Some(s) => s.spec().topic,
        None if slot == FIX_SLOT => crate::topics::LOCATION_FIX,
        None if slot == POSE_SLOT => crate::topics::POSE,
        None if slot == LOG_SLOT => crate::topics::LOG,
        None => crate::topics::SEQUENCE_GAP,
    }
}

fn add_channel<W: Write>(
    w: &mut mcap::Writer<NoSeek<Counted<W>>>,
    spec: &ChannelSpec,
) -> Result<u16, McapError> {
    let schema_id = w.add_schema(
        spec.schema_name,
        spec.schema_encoding,
        spec.schema_text.as_bytes(),
    )?;
    let meta = BTreeMap::from([(TYPE_NAME_KEY.to_string(), spec.type_name.to_string())]);
    w.add_channel(schema_id, spec.topic, spec.message_encoding, &meta)
}
