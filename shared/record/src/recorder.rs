//! The recorder core: every stream into rotating, crash-safe files, with per-producer sequence
//! gap detection. No IPC and no clocks: the service that subscribes to the bus passes each
//! sample with its publisher id and receive time, and calls [`Recorder::tick`] from its idle
//! wake-ups, so tests drive it with any time line.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use crate::json::{LogEvent, LogLevel};
use crate::sample::{RecordSample, Stream};
use crate::writer::{WriteError, Writer, WriterOptions, metadata};

/// Identity of one producer (an iceoryx2 publisher: its unique id as a number). Sequence
/// numbers restart when a producer is replaced, so gaps are tracked per (stream, publisher).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct PublisherId(pub u128);

impl std::fmt::Display for PublisherId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:032x}", self.0)
    }
}

/// Recorder settings.
#[derive(Debug, Clone, PartialEq)]
pub struct RecorderOptions {
    /// File layout, compression, log-time flush interval.
    pub writer: WriterOptions,
    /// Start a new file once this many bytes were written to the current one; `None`: never.
    pub rotate_bytes: Option<u64>,
    /// Start a new file once the log time advanced this much in the current one [ns];
    /// `None`: never.
    pub rotate_duration_ns: Option<u64>,
    /// Flush at least this often in wall time [ns], so a kill loses at most this much even
    /// when log time stalls (inputs paused) or runs slower than the wall clock.
    pub flush_wall_interval_ns: u64,
    /// Also put the file on the disk (fdatasync) at least this often in wall time [ns]: a
    /// flush survives a killed process, only a sync survives a power loss (the vehicle's
    /// ignition off). `None`: never (the operating system writes back when it likes, ~30 s).
    pub fsync_wall_interval_ns: Option<u64>,
    /// The file's calendar when the set's epoch is not known
    /// ([`WriterOptions::time_origin_unix_ns`] then unused): the first sample's receive wall
    /// time minus its sensor time, which for a live set at real time is its epoch within the
    /// transport latency (a recorder attached to a running set with `ldvnav record`).
    pub time_origin_from_first_sample: bool,
}

/// Half a second between flushes, in log and in wall time: a kill then loses at most ~0.5 s
/// plus the scheduling delay of the last flush, safely inside the one-second budget (a 1 s
/// interval would put the worst case right at the limit). At live rates a flush closes a
/// ~30 KB chunk, which costs little compression.
const LIVE_FLUSH_NS: u64 = 500_000_000;

impl Default for RecorderOptions {
    fn default() -> Self {
        RecorderOptions {
            writer: WriterOptions {
                flush_interval_ns: LIVE_FLUSH_NS,
                ..WriterOptions::default()
            },
            rotate_bytes: None,
            rotate_duration_ns: None,
            flush_wall_interval_ns: LIVE_FLUSH_NS,
            // With every wall-time flush: a power loss then loses what a kill loses, < 1 s.
            // Its cost at live rates is in BENCHMARKS.md.
            fsync_wall_interval_ns: Some(LIVE_FLUSH_NS),
            time_origin_from_first_sample: false,
        }
    }
}

impl RecorderOptions {
    fn rotates(&self) -> bool {
        self.rotate_bytes.is_some() || self.rotate_duration_ns.is_some()
    }
}

/// Counters of a recorder, over all its files.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RecorderStats {
    /// Samples recorded (payload messages, without derived or gap messages).
    pub samples: u64,
    /// Gap events written to `/health/sequence_gap`.
    pub gaps: u64,
    /// Samples missing according to the sequence numbers (sum over the gap events).
    pub lost: u64,
    /// Samples whose sequence number was not above the last one of their producer (duplicate
    /// or reordered delivery); recorded anyway.
    pub out_of_sequence: u64,
    /// Navigation outputs (solution, filter status) not recorded because one for the same or a
    /// later sensor instant already was: a navigation filter restarted from its snapshot
    /// re-navigates from the snapshot's instant and republishes what its predecessor had
    /// already sent. The first copy is kept, so the recording has one per instant.
    pub duplicates: u64,
    /// (stream, producer) pairs seen.
    pub producers: u64,
    /// Files started (1 without rotation).
    pub files: u64,
    /// Flushes triggered by wall time ([`RecorderOptions::flush_wall_interval_ns`]).
    pub wall_flushes: u64,
    /// Syncs to the disk ([`RecorderOptions::fsync_wall_interval_ns`]).
    pub syncs: u64,
    /// Health events written to `/health/log` (the recorder's own and [`Recorder::event`]s).
    pub events: u64,
}

/// What [`Recorder::finish`] returns.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecorderSummary {
    /// Counters.
    pub stats: RecorderStats,
    /// Every file written, in order.
    pub files: Vec<PathBuf>,
}

/// Records samples of every stream into one file, or a numbered series when rotating.
///
/// Without rotation the output is exactly the path given. With rotation, `run.mcap` becomes
/// `run-0000.mcap`, `run-0001.mcap`, …; each file is complete on its own: the whole channel
/// catalogue, every metadata record given so far and an [`metadata::RECORDING`] record naming
/// its segment number and predecessor.
pub struct Recorder {
    base: PathBuf,
    opts: RecorderOptions,
    writer: Writer<BufWriter<File>>,
    files: Vec<PathBuf>,
    /// Replayed into every new file.
    metadata: Vec<(String, BTreeMap<String, String>)>,
    start_wall_ns: u64,
    segment_start_log_ns: Option<u64>,
    last_seq: HashMap<(Stream, PublisherId), u64>,
    /// The latest sensor instant recorded per derived stream (see [`RecorderStats::duplicates`]).
    last_output_ns: HashMap<Stream, u64>,
    next_wall_flush_ns: u64,
    next_fsync_ns: Option<u64>,
    /// The current file's length at its last sync.
    synced_len: u64,
    stats: RecorderStats,
    /// The drive's `foxglove.PoseInFrame` origin, carried into every new file.
    pose_origin: Option<[f64; 3]>,
}

impl Recorder {
    /// Creates the first file. `start_wall_ns` is the wall time the recording starts [ns since
    /// the Unix epoch]; it is written into every file and starts the wall-time flush clock.
    pub fn create(
        out: impl AsRef<Path>,
        opts: RecorderOptions,
        start_wall_ns: u64,
    ) -> Result<Self, WriteError> {
        let base = out.as_ref().to_path_buf();
        let first = segment_path(&base, &opts, 0);
        let mut writer = Writer::create(&first, opts.writer.clone())?;
        writer.write_metadata(
            metadata::RECORDING,
            &recording_entries(start_wall_ns, 0, None),
        )?;
        Ok(Recorder {
            base,
            next_wall_flush_ns: start_wall_ns.saturating_add(opts.flush_wall_interval_ns),
            next_fsync_ns: opts
                .fsync_wall_interval_ns
                .map(|d| start_wall_ns.saturating_add(d)),
            synced_len: 0,
            opts,
            writer,
            files: vec![first],
            metadata: Vec::new(),
            start_wall_ns,
            segment_start_log_ns: None,
            last_seq: HashMap::new(),
            last_output_ns: HashMap::new(),
            stats: RecorderStats {
                files: 1,
                ..RecorderStats::default()
            },
            pose_origin: None,
        })
    }

    /// The origin of the `foxglove.PoseInFrame` frame for the whole recording (lat, lon
    /// [rad], height [m]): every file, the current one and each rotated one, uses it. Without
    /// it, the first file's first fix is carried over to the later files.
    pub fn set_pose_origin(&mut self, o: [f64; 3]) -> Result<(), WriteError> {
        self.pose_origin = Some(o);
        self.writer.set_pose_origin(o)
    }

    /// Adds a metadata record (scenario, configuration, calibration, software version) to the
    /// current file and to every later one.
    pub fn add_metadata(
        &mut self,
        name: &str,
        entries: BTreeMap<String, String>,
    ) -> Result<(), WriteError> {
        self.writer.write_metadata(name, &entries)?;
        self.metadata.push((name.to_string(), entries));
        Ok(())
    }

    /// [`Recorder::add_metadata`] of a text document, stored as
    /// [`Writer::write_text_metadata`] does.
    pub fn add_text_metadata(
        &mut self,
        name: &str,
        format: &str,
        text: &str,
    ) -> Result<(), WriteError> {
        self.add_metadata(name, metadata::text_entries(format, text))
    }

    /// Records one sample from `publisher`, received at `receive_wall_ns` (which paces the
    /// flushes and syncs). The message's log and publish times are both the sample's sensor
    /// time on the file's calendar: a replay at N× or a machine whose clocks disagree gives
    /// the same file, and the MCAP rule publish ≤ log holds. A jump in the producer's
    /// sequence numbers (the payload's `seq`) is written as a gap event before the sample.
    pub fn record<T: RecordSample>(
        &mut self,
        publisher: PublisherId,
        sample: &T,
        receive_wall_ns: u64,
    ) -> Result<(), WriteError> {
        self.record_tagged(publisher, sample.seq(), sample, receive_wall_ns)
    }

    /// [`Recorder::record`] with the sequence number given by the transport instead of the
    /// payload's own.
    pub fn record_tagged<T: RecordSample>(
        &mut self,
        publisher: PublisherId,
        seq: u64,
        sample: &T,
        receive_wall_ns: u64,
    ) -> Result<(), WriteError> {
        if matches!(T::STREAM, Stream::Nav | Stream::FilterStatus)
            && let Some(t) = sample.log_time_ns()
        {
            match self.last_output_ns.get(&T::STREAM) {
                Some(&last) if t <= last => {
                    self.stats.duplicates += 1;
                    return Ok(());
                }
                _ => {
                    self.last_output_ns.insert(T::STREAM, t);
                }
            }
        }
        let log_ns = sample
            .log_time_ns()
            .unwrap_or(self.writer.last_log_time_ns());
        if self.opts.time_origin_from_first_sample {
            let origin = receive_wall_ns.saturating_sub(log_ns);
            if self.writer.set_time_origin_unix_ns(origin) {
                self.opts.writer.time_origin_unix_ns = origin;
                self.opts.time_origin_from_first_sample = false;
            }
        }
        self.rotate_if_due(log_ns)?;
        match self.last_seq.insert((T::STREAM, publisher), seq) {
            None => {
                self.stats.producers += 1;
                let msg = format!("producer {publisher} on {} from seq {seq}", T::TOPIC);
                self.log_at(log_ns, LogLevel::Info, msg)?;
            }
            Some(last) if seq == last.wrapping_add(1) => {}
            Some(last) if seq > last => {
                let (from, to) = (last + 1, seq - 1);
                self.writer
                    .write_gap(T::TOPIC, &publisher.to_string(), from, to, log_ns)?;
                self.stats.gaps += 1;
                self.stats.lost += to - from + 1;
                let msg = format!(
                    "lost {} samples of {} from producer {publisher}: seq {from}..={to}",
                    to - from + 1,
                    T::TOPIC
                );
                self.log_at(log_ns, LogLevel::Warning, msg)?;
            }
            Some(last) => {
                self.stats.out_of_sequence += 1;
                // Keep the highest seen, so one late duplicate does not fake a gap after it.
                self.last_seq.insert((T::STREAM, publisher), last);
            }
        }
        self.writer.write_at(sample, log_ns, log_ns)?;
        self.stats.samples += 1;
        self.tick(receive_wall_ns)
    }

    /// Writes a service health event (a service started, restarted, died, ...) to
    /// `/health/log`, at the latest log time recorded so far.
    pub fn event(&mut self, level: LogLevel, name: &str, message: &str) -> Result<(), WriteError> {
        let e = LogEvent::new(self.writer.last_log_time_ns(), level, name, message);
        self.put_event(&e)
    }

    /// The recorder's own events (producers attaching, losses), at the sample's log time.
    fn log_at(&mut self, log_ns: u64, level: LogLevel, message: String) -> Result<(), WriteError> {
        self.put_event(&LogEvent::new(log_ns, level, "recorder", message))
    }

    fn put_event(&mut self, e: &LogEvent) -> Result<(), WriteError> {
        self.writer.write_log(e, e.timestamp.to_ns())?;
        self.stats.events += 1;
        Ok(())
    }

    /// Flushes if the wall-time flush interval has passed. Call it from the service's idle
    /// wake-ups too, so a stalled input still gets its data to disk within the interval.
    pub fn tick(&mut self, wall_ns: u64) -> Result<(), WriteError> {
        if let (Some(due), Some(every)) = (self.next_fsync_ns, self.opts.fsync_wall_interval_ns)
            && wall_ns >= due
        {
            self.next_fsync_ns = Some(wall_ns.saturating_add(every));
            self.next_wall_flush_ns = wall_ns.saturating_add(self.opts.flush_wall_interval_ns);
            self.stats.wall_flushes += 1;
            self.synced_len = self.writer.sync()?;
            self.stats.syncs += 1;
            return Ok(());
        }
        if wall_ns < self.next_wall_flush_ns {
            return Ok(());
        }
        self.next_wall_flush_ns = wall_ns.saturating_add(self.opts.flush_wall_interval_ns);
        self.stats.wall_flushes += 1;
        self.writer.flush()
    }

    /// The file being written and its length at its last sync to the disk: what a power loss
    /// now would leave of it at least (0 before the first sync).
    pub fn synced(&self) -> (&Path, u64) {
        (
            self.files
                .last()
                .map_or(self.base.as_path(), |p| p.as_path()),
            self.synced_len,
        )
    }

    /// Bytes handed to the current file so far (restarts at 0 with each rotated file; the open
    /// chunk is not counted until it closes).
    pub fn bytes_written(&self) -> u64 {
        self.writer.bytes_written()
    }

    /// Flushes now (e.g. before a planned pause).
    pub fn flush(&mut self) -> Result<(), WriteError> {
        self.writer.flush()
    }

    /// Counters so far.
    pub fn stats(&self) -> RecorderStats {
        self.stats
    }

    /// Files started so far; the last one is being written.
    pub fn files(&self) -> &[PathBuf] {
        &self.files
    }

    /// Finishes the current file (summary, indexes, footer): the path for SIGTERM / SIGINT.
    pub fn finish(self) -> Result<RecorderSummary, WriteError> {
        self.writer.finish()?;
        Ok(RecorderSummary {
            stats: self.stats,
            files: self.files,
        })
    }

    fn rotate_if_due(&mut self, log_ns: u64) -> Result<(), WriteError> {
        let start = *self.segment_start_log_ns.get_or_insert(log_ns);
        let by_size = self
            .opts
            .rotate_bytes
            .is_some_and(|max| self.writer.bytes_written() >= max);
        let by_time = self
            .opts
            .rotate_duration_ns
            .is_some_and(|d| log_ns >= start.saturating_add(d));
        if !(by_size || by_time) {
            return Ok(());
        }
        let segment = self.files.len();
        let path = segment_path(&self.base, &self.opts, segment);
        // The next file is complete before the current one is closed: if it cannot be created,
        // recording goes on in the current file and the error is returned.
        let mut next = Writer::create(&path, self.opts.writer.clone())?;
        let previous = self.files.last().map(|p| file_name(p));
        next.write_metadata(
            metadata::RECORDING,
            &recording_entries(self.start_wall_ns, segment, previous.as_deref()),
        )?;
        for (name, entries) in &self.metadata {
            next.write_metadata(name, entries)?;
        }
        // One frame for the whole drive: the 3-D view does not jump back to 0 at a rotation.
        if let Some(o) = self.pose_origin.or(self.writer.pose_origin()) {
            self.pose_origin = Some(o);
            next.set_pose_origin(o)?;
        }
        std::mem::replace(&mut self.writer, next).finish()?;
        self.synced_len = 0;
        self.files.push(path);
        self.stats.files += 1;
        self.segment_start_log_ns = Some(log_ns);
        Ok(())
    }
}

fn file_name(p: &Path) -> String {
    p.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// `out` itself without rotation, else `<stem>-<NNNN>.<ext>` next to it.
fn segment_path(base: &Path, opts: &RecorderOptions, segment: usize) -> PathBuf {
    if opts.rotates() {
        numbered(base, segment)
    } else {
        base.to_path_buf()
    }
}

/// The files of the recording a [`Recorder`] wrote for `out`, in order: `out` itself if it
/// exists, else its numbered segments from `-0000` up to the first number missing. This is
/// what a replay of `ldvnav record --out F.mcap` plays, rotated or not.
pub fn recording_files(out: impl AsRef<Path>) -> Vec<PathBuf> {
    let out = out.as_ref();
    if out.is_file() {
        return vec![out.to_path_buf()];
    }
    (0..)
        .map(|k| numbered(out, k))
        .take_while(|p| p.is_file())
        .collect()
}

fn numbered(base: &Path, segment: usize) -> PathBuf {
    let stem = base
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "recording".into());
    let name = match base.extension() {
        Some(ext) => format!("{stem}-{segment:04}.{}", ext.to_string_lossy()),
        None => format!("{stem}-{segment:04}"),
    };
    base.with_file_name(name)
}

fn recording_entries(
    start_wall_ns: u64,
    segment: usize,
    previous: Option<&str>,
) -> BTreeMap<String, String> {
    BTreeMap::from([
        ("start_wall_ns".to_string(), start_wall_ns.to_string()),
        ("segment".to_string(), segment.to_string()),
        (
            "previous_file".to_string(),
            previous.unwrap_or("").to_string(),
        ),
        (
            "recorder".to_string(),
            format!("ldvnav-record {}", env!("CARGO_PKG_VERSION")),
        ),
    ])
}
