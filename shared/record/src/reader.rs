//! A tolerant, streaming reader of the project layout.
//!
//! It drives mcap's sans-io `LinearReader` with `skip_end_magic(true)` (docs/platform.md: the only
//! Rust reader that reads a crashed file up to its last whole record) and `emit_chunks(true)`,
//! so it sees every top-level record whole and can count byte offsets for error messages
//! (the linear reader does not report them). Each chunk is then opened with a second
//! `LinearReader` that validates the chunk CRC *before* yielding any record, so a damaged chunk
//! is skipped as a whole, reported, and reading continues with the next chunk. Messages whose
//! channel definition was lost that way are kept (up to 256 MiB) and decoded when the summary
//! section of a finished file defines the channel again ([`ReadStats::orphans_recovered`]).
//!
//! Messages come out in **file order**. The project's offline writers write in time order; a
//! live recorder interleaves streams in arrival order, which can be a few ms off across streams.
//! [`ReadStats::out_of_order`] counts messages whose log time is below the largest seen before;
//! [`Recording::sort_by_time`] sorts each stream when a consumer needs it.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::fs::File;
use std::io::{self, Read};
use std::path::Path;

use ldvnav_samples::{
    AlignmentSolution, FilterStatus, GpsFix, Heartbeat, ImuIncrement, LdvDoppler, NavSolution,
    TruthState,
};
use mcap::McapError;
use mcap::records::{self, op};
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};

use crate::json::{FoxgloveTime, GapEvent};
use crate::sample::{
    DecodeError, MESSAGE_ENCODING, Record, SCHEMA_ENCODING, Stream, TYPE_NAME_KEY, topics,
};
use crate::writer::metadata;

/// Opcode + length prefix of every MCAP record.
const RECORD_PREFIX: u64 = 9;
/// Fixed part of a message record: channel id, sequence, log time, publish time.
const MESSAGE_HEADER_LEN: usize = 2 + 4 + 8 + 8;
/// Bytes read from the source per request (the linear reader's own requests are tiny).
const READ_SIZE: usize = 1 << 20;
/// Largest uncompressed chunk accepted: a bound on what a damaged chunk header can make us
/// allocate. Our writer's chunks are ~64 KiB; other writers' default is 1 MiB.
const CHUNK_LIMIT: usize = 256 << 20;
/// Orphaned message bytes kept for a later channel definition; beyond this they are only
/// counted, so a file whose definitions are all lost cannot exhaust memory.
const ORPHAN_LIMIT: usize = 256 << 20;
/// Largest top-level record accepted when the source length is unknown.
const RECORD_LIMIT_UNKNOWN_LEN: usize = 1 << 30;

/// Where in the file something was found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Location {
    /// A top-level record starting at this byte offset.
    Record {
        /// Byte offset of the record's opcode.
        offset: u64,
    },
    /// Record number `index` (0-based) inside the chunk starting at `chunk_offset`.
    InChunk {
        /// Byte offset of the chunk record.
        chunk_offset: u64,
        /// Record index within the chunk.
        index: u64,
    },
}

impl std::fmt::Display for Location {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Location::Record { offset } => write!(f, "byte {offset}"),
            Location::InChunk {
                chunk_offset,
                index,
            } => write!(f, "record {index} of the chunk at byte {chunk_offset}"),
        }
    }
}

/// Why (part of) a file could not be read. Every variant names the file and the place.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    /// The file could not be opened.
    #[error("cannot open recording {path}")]
    Open {
        /// File.
        path: String,
        /// Cause.
        #[source]
        source: io::Error,
    },
    /// Reading the source failed.
    #[error("{path}: read error near byte {offset}")]
    Io {
        /// File.
        path: String,
        /// Offset of the record being read.
        offset: u64,
        /// Cause.
        #[source]
        source: io::Error,
    },
    /// The file does not start with the MCAP magic (or is empty).
    #[error("{path}: not an MCAP file (bad or missing magic at byte 0)")]
    NotMcap {
        /// File.
        path: String,
    },
    /// The file ends inside a record: cut off while being written (or truncated later).
    #[error("{path}: file ends inside the record at byte {offset}; read up to there")]
    Truncated {
        /// File.
        path: String,
        /// Start of the incomplete record.
        offset: u64,
    },
    /// A top-level record is malformed; nothing after it can be framed.
    #[error("{path}: corrupt record at byte {offset}; read up to there")]
    Corrupt {
        /// File.
        path: String,
        /// Start of the bad record.
        offset: u64,
        /// Cause.
        #[source]
        source: McapError,
    },
    /// A chunk failed its CRC or decompression; its messages were skipped, reading went on.
    #[error("{path}: chunk at byte {offset} is damaged, its messages were skipped")]
    BadChunk {
        /// File.
        path: String,
        /// Start of the chunk record.
        offset: u64,
        /// Cause.
        #[source]
        source: McapError,
    },
    /// A record inside a valid chunk, or a small top-level record, could not be parsed.
    #[error("{path}: malformed record at {location}")]
    BadRecord {
        /// File.
        path: String,
        /// Where.
        location: Location,
        /// Cause.
        #[source]
        source: McapError,
    },
    /// A message payload did not decode; the message was skipped.
    #[error("{path}: bad message on {topic} at {location}")]
    BadPayload {
        /// File.
        path: String,
        /// Where.
        location: Location,
        /// Channel topic.
        topic: String,
        /// Cause.
        #[source]
        source: DecodeError,
    },
    /// A JSON message did not parse; the message was skipped.
    #[error("{path}: bad JSON message on {topic} at {location}")]
    BadJson {
        /// File.
        path: String,
        /// Where.
        location: Location,
        /// Channel topic.
        topic: String,
        /// Cause.
        #[source]
        source: serde_json::Error,
    },
    /// Produced by [`Recording::ensure_intact`] for a file without footer.
    #[error("{path}: unfinished recording (no footer; writer killed?), {valid_bytes} valid bytes")]
    Unfinished {
        /// File.
        path: String,
        /// Bytes up to the last whole record.
        valid_bytes: u64,
    },
}

/// How the file ended, once the reader got there.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FileEnd {
    /// The footer was read: the writer finished the file.
    Complete,
    /// It ends on a record boundary without footer: the writer was killed (or is still
    /// writing). Everything up to its last flush is there.
    Unfinished {
        /// Bytes up to the end of the last whole record.
        valid_bytes: u64,
    },
    /// Reading stopped at a cut or damaged record (see the error the reader yielded).
    Damaged {
        /// Bytes up to the end of the last whole record before the damage.
        valid_bytes: u64,
    },
}

/// Counters of what the reader saw and what it skipped.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ReadStats {
    /// Message records seen.
    pub messages: u64,
    /// Messages decoded into a payload or gap [`Record`].
    pub decoded: u64,
    /// `foxglove.LocationFix` messages (yielded as [`Record::Other`]).
    pub location_fixes: u64,
    /// `foxglove.PoseInFrame` messages (yielded as [`Record::Other`]).
    pub poses: u64,
    /// Every channel definition the layout does not decode, with why (its messages are counted
    /// in `skipped_by_topic`).
    pub unknown_channels: Vec<UnknownChannel>,
    /// Messages skipped because their channel is not in the layout (unknown topic, schema or
    /// type version), by topic.
    pub skipped_by_topic: BTreeMap<String, u64>,
    /// Messages on a channel id never defined (e.g. its definition was in a damaged chunk).
    pub orphan_messages: u64,
    /// Orphans decoded after all, once a later definition of their channel was read (the
    /// summary section of a finished file repeats every channel). They are yielded where that
    /// definition is, i.e. after the data section, in their own file order.
    pub orphans_recovered: u64,
    /// Messages whose payload did not decode.
    pub bad_payloads: u64,
    /// Chunks read.
    pub chunks: u64,
    /// Chunks skipped as damaged.
    pub bad_chunks: u64,
    /// Records with an opcode this reader does not know (skipped, as the MCAP spec asks).
    pub unknown_records: u64,
    /// Messages whose log time is below the largest log time before them.
    pub out_of_order: u64,
    /// Messages of the streams the reader was told to leave out ([`Reader::leave_out`]):
    /// neither decoded nor yielded.
    pub left_out: u64,
}

/// A channel the reader skips: a topic outside the layout, or a layout topic whose schema,
/// encoding or type version differs from what this build decodes (a file from another writer or
/// another version).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UnknownChannel {
    /// Channel id in the file.
    pub id: u16,
    /// Topic.
    pub topic: String,
    /// Schema name (empty when the channel has no schema or it was never defined).
    pub schema_name: String,
    /// Schema encoding.
    pub schema_encoding: String,
    /// Message encoding.
    pub message_encoding: String,
    /// The channel's [`TYPE_NAME_KEY`] metadata, if any.
    pub type_name: Option<String>,
    /// Where the channel record is.
    pub location: Location,
    /// What this build expected instead, or why the topic is unknown.
    pub expected: String,
}

impl std::fmt::Display for UnknownChannel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "channel {} `{}` at {}: schema `{}` ({}), messages {}, type {}; {}",
            self.id,
            self.topic,
            self.location,
            self.schema_name,
            self.schema_encoding,
            self.message_encoding,
            self.type_name.as_deref().unwrap_or("unnamed"),
            self.expected
        )
    }
}

impl ReadStats {
    /// All skipped messages: unknown channels, orphans, bad payloads.
    pub fn skipped(&self) -> u64 {
        self.skipped_by_topic.values().sum::<u64>() + self.orphan_messages + self.bad_payloads
    }
}

#[derive(Debug, Clone)]
enum ChannelKind {
    Sample(Stream),
    LocationFix,
    Pose,
    Gap,
    Log,
    Unknown,
}

#[derive(Debug, Clone)]
struct ChannelInfo {
    topic: String,
    kind: ChannelKind,
}

struct Decoded {
    record: Record,
    log_time: u64,
    publish_time: u64,
}

/// Everything the record handler touches, apart from the outer linear reader (split out so the
/// borrow of a yielded record and the mutation of this state can coexist).
struct State {
    path: String,
    schemas: HashMap<u16, records::SchemaHeader>,
    channels: HashMap<u16, ChannelInfo>,
    queue: VecDeque<Result<Decoded, ReadError>>,
    metadata: BTreeMap<String, BTreeMap<String, String>>,
    stats: ReadStats,
    header_seen: bool,
    footer_seen: bool,
    max_log_time: u64,
    /// The file's [`metadata::TIME`] origin [Unix ns], taken off every log and publish time
    /// (0 for files written before it existed: their times are sensor time already).
    time_origin_ns: u64,
    /// Messages on channels not (yet) defined, kept in case a definition follows.
    orphans: Vec<Orphan>,
    orphan_bytes: usize,
    /// Streams neither decoded nor yielded, by [`Stream::index`].
    left_out: [bool; Stream::ALL.len()],
}

/// A message record whose channel was unknown when it was read.
struct Orphan {
    channel_id: u16,
    data: Vec<u8>,
    location: Location,
}

/// Streams the records of one recording. See the module documentation for ordering.
///
/// The iterator yields `Err` for every problem: after a non-fatal one (bad payload, damaged
/// chunk) it continues; after a fatal one (cut or unframeable record) it ends. [`Reader::end`]
/// then says how the file ended.
pub struct Reader<R: Read> {
    src: R,
    outer: LinearReader,
    /// Byte offset of the next top-level record.
    offset: u64,
    state: State,
    end: Option<FileEnd>,
    /// Bytes handed to the linear reader; once 8 arrived without `BadMagic`, the magic is good.
    fed: u64,
    last_log_time: u64,
    last_publish_time: u64,
}

impl Reader<File> {
    /// Opens a recording file.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, ReadError> {
        let path = path.as_ref();
        let name = path.display().to_string();
        let open_err = |source| ReadError::Open {
            path: name.clone(),
            source,
        };
        let file = File::open(path).map_err(open_err)?;
        let meta = file.metadata().map_err(open_err)?;
        if meta.is_dir() {
            // Reading a directory fails with EISDIR at the first byte: "read error near byte 8"
            // said nothing about why.
            return Err(open_err(io::Error::new(
                io::ErrorKind::IsADirectory,
                "a directory, not an MCAP file",
            )));
        }
        Ok(Self::new(file, name, Some(meta.len())))
    }
}

impl<R: Read> Reader<R> {
    /// Reads from any source; `name` is used in errors, `len` (if known) bounds record sizes so
    /// a damaged length field fails at once instead of allocating.
    pub fn new(src: R, name: impl Into<String>, len: Option<u64>) -> Self {
        let limit = len
            .and_then(|l| usize::try_from(l).ok())
            .unwrap_or(RECORD_LIMIT_UNKNOWN_LEN);
        let outer = LinearReader::new_with_options(
            LinearReaderOptions::default()
                .with_skip_end_magic(true)
                .with_emit_chunks(true)
                .with_record_length_limit(limit),
        );
        Reader {
            src,
            outer,
            offset: mcap::MAGIC.len() as u64,
            state: State {
                path: name.into(),
                schemas: HashMap::new(),
                channels: HashMap::new(),
                queue: VecDeque::new(),
                metadata: BTreeMap::new(),
                stats: ReadStats::default(),
                header_seen: false,
                footer_seen: false,
                max_log_time: 0,
                time_origin_ns: 0,
                orphans: Vec::new(),
                orphan_bytes: 0,
                left_out: [false; Stream::ALL.len()],
            },
            end: None,
            fed: 0,
            last_log_time: 0,
            last_publish_time: 0,
        }
    }

    /// Leaves the messages of `streams` out: counted ([`ReadStats::left_out`]), neither
    /// decoded nor yielded (a consumer that never uses them, e.g. the truth of a simulated drive
    /// when only navigating it, skips their decoding and their memory).
    pub fn leave_out(mut self, streams: &[Stream]) -> Self {
        for s in streams {
            self.state.left_out[s.index()] = true;
        }
        self
    }

    /// The file name used in errors.
    pub fn path(&self) -> &str {
        &self.state.path
    }

    /// How the file ended; `None` until the iterator has returned `None`.
    pub fn end(&self) -> Option<FileEnd> {
        self.end
    }

    /// Counters so far.
    pub fn stats(&self) -> &ReadStats {
        &self.state.stats
    }

    /// A metadata record read so far, by name (the last one wins if a name repeats).
    pub fn metadata(&self, name: &str) -> Option<&BTreeMap<String, String>> {
        self.state.metadata.get(name)
    }

    /// All metadata read so far.
    pub fn all_metadata(&self) -> &BTreeMap<String, BTreeMap<String, String>> {
        &self.state.metadata
    }

    /// The file's time origin [ns since the Unix epoch] (metadata `ldvnav.time`; 0 for files
    /// without one): the log times in the file are this plus the sensor times this reader
    /// returns.
    pub fn time_origin_unix_ns(&self) -> u64 {
        self.state.time_origin_ns
    }

    /// Log time of the message last yielded [ns, sensor time: the file's origin taken off].
    pub fn last_log_time_ns(&self) -> u64 {
        self.last_log_time
    }

    /// Publish time of the message last yielded [ns].
    pub fn last_publish_time_ns(&self) -> u64 {
        self.last_publish_time
    }

    /// Reads until something is queued or the file ended.
    fn advance(&mut self) {
        while self.state.queue.is_empty() && self.end.is_none() {
            let Some(event) = self.outer.next_event() else {
                self.end = Some(if self.state.footer_seen && self.end_magic_follows() {
                    FileEnd::Complete
                } else if self.state.footer_seen {
                    // Footer there but the end magic cut or padded: all data is readable, yet
                    // the file is not the one the writer finished.
                    FileEnd::Damaged {
                        valid_bytes: self.offset,
                    }
                } else if self.magic_ok() {
                    FileEnd::Unfinished {
                        valid_bytes: self.offset,
                    }
                } else {
                    // An empty file, or one cut inside the magic.
                    self.fail(ReadError::NotMcap {
                        path: self.state.path.clone(),
                    });
                    FileEnd::Damaged { valid_bytes: 0 }
                });
                continue;
            };
            match event {
                Ok(LinearReadEvent::ReadRequest(need)) => {
                    let buf = self.outer.insert(need.max(READ_SIZE));
                    match read_some(&mut self.src, buf) {
                        Ok(n) => {
                            self.fed += n as u64;
                            self.outer.notify_read(n)
                        }
                        Err(source) => {
                            self.outer.notify_read(0);
                            let err = ReadError::Io {
                                path: self.state.path.clone(),
                                offset: self.offset,
                                source,
                            };
                            self.fail(err);
                        }
                    }
                }
                Ok(LinearReadEvent::Record { opcode, data }) => {
                    let offset = self.offset;
                    self.offset += RECORD_PREFIX + data.len() as u64;
                    self.state.top_level(opcode, data, offset);
                }
                Err(e) => {
                    let path = self.state.path.clone();
                    let offset = self.offset;
                    let err = match e {
                        McapError::BadMagic => ReadError::NotMcap { path },
                        McapError::UnexpectedEof if !self.magic_ok() => ReadError::NotMcap { path },
                        McapError::UnexpectedEof => ReadError::Truncated { path, offset },
                        // A record of a known kind that runs past the end of the file is what a
                        // writer killed mid-record leaves; an unknown opcode with an impossible
                        // length is damage.
                        McapError::RecordTooLarge { opcode, .. }
                            if (op::HEADER..=op::DATA_END).contains(&opcode) =>
                        {
                            ReadError::Truncated { path, offset }
                        }
                        source => ReadError::Corrupt {
                            path,
                            offset,
                            source,
                        },
                    };
                    self.fail(err);
                }
            }
        }
    }

    /// Exactly the 8 magic bytes follow the footer (the linear reader skips them unchecked
    /// with `skip_end_magic`, so count what was fed past the footer plus what is left).
    fn end_magic_follows(&mut self) -> bool {
        let mut rest = [0u8; 16];
        let mut extra = 0;
        while extra < rest.len() {
            match read_some(&mut self.src, &mut rest[extra..]) {
                Ok(0) | Err(_) => break,
                Ok(n) => extra += n,
            }
        }
        self.fed + extra as u64 == self.offset + mcap::MAGIC.len() as u64
    }

    fn magic_ok(&self) -> bool {
        self.fed >= mcap::MAGIC.len() as u64
    }

    fn fail(&mut self, err: ReadError) {
        let not_mcap = matches!(err, ReadError::NotMcap { .. });
        self.state.queue.push_back(Err(err));
        self.end = Some(FileEnd::Damaged {
            valid_bytes: if !not_mcap { self.offset } else { 0 },
        });
    }
}

impl<R: Read> Iterator for Reader<R> {
    type Item = Result<Record, ReadError>;

    fn next(&mut self) -> Option<Self::Item> {
        self.advance();
        match self.state.queue.pop_front()? {
            Ok(d) => {
                self.last_log_time = d.log_time;
                self.last_publish_time = d.publish_time;
                Some(Ok(d.record))
            }
            Err(e) => Some(Err(e)),
        }
    }
}

/// Decodes a message of one of the JSON event channels.
fn json_record(kind: &ChannelKind, payload: &[u8]) -> Result<Record, serde_json::Error> {
    Ok(match kind {
        ChannelKind::Log => Record::Log(serde_json::from_slice(payload)?),
        _ => Record::Gap(serde_json::from_slice::<GapEvent>(payload)?),
    })
}

/// Channel id, log time, publish time and payload of a message record; parsed by hand, as
/// the fixed 22-byte header is all the reader needs and this is the hot path.
fn split_message(data: &[u8]) -> Option<(u16, u64, u64, &[u8])> {
    let (head, payload) = data.split_first_chunk::<MESSAGE_HEADER_LEN>()?;
    let u64_at = |i: usize| {
        let mut t = [0u8; 8];
        t.copy_from_slice(&head[i..i + 8]);
        u64::from_le_bytes(t)
    };
    Some((
        u16::from_le_bytes([head[0], head[1]]),
        u64_at(6),
        u64_at(14),
        payload,
    ))
}

/// `read` that retries on EINTR; 0 means end of file.
fn read_some(src: &mut impl Read, buf: &mut [u8]) -> io::Result<usize> {
    loop {
        match src.read(buf) {
            Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
            r => return r,
        }
    }
}

impl State {
    fn top_level(&mut self, opcode: u8, data: &[u8], offset: u64) {
        if opcode == op::CHUNK {
            self.chunk(data, offset);
        } else {
            self.record(opcode, data, Location::Record { offset });
        }
    }

    fn chunk(&mut self, body: &[u8], offset: u64) {
        self.stats.chunks += 1;
        // A second linear reader over just this chunk record: it decompresses and checks the
        // CRC of the whole chunk before yielding its first record, so a damaged chunk yields
        // nothing rather than garbage followed by an error.
        let mut inner = LinearReader::new_with_options(
            LinearReaderOptions::default()
                .with_skip_start_magic(true)
                .with_skip_end_magic(true)
                .with_prevalidate_chunk_crcs(true)
                .with_record_length_limit(CHUNK_LIMIT),
        );
        let total = RECORD_PREFIX as usize + body.len();
        let buf = inner.insert(total);
        buf[0] = op::CHUNK;
        buf[1..9].copy_from_slice(&(body.len() as u64).to_le_bytes());
        buf[9..].copy_from_slice(body);
        inner.notify_read(total);
        let mut index = 0;
        while let Some(event) = inner.next_event() {
            match event {
                // Everything is already inserted: a request means the chunk is short.
                Ok(LinearReadEvent::ReadRequest(_)) => inner.notify_read(0),
                Ok(LinearReadEvent::Record { opcode, data }) => {
                    let location = Location::InChunk {
                        chunk_offset: offset,
                        index,
                    };
                    index += 1;
                    if opcode == op::CHUNK {
                        // Chunks do not nest; treat like an unknown record.
                        self.stats.unknown_records += 1;
                    } else {
                        self.record(opcode, data, location);
                    }
                }
                Err(source) => {
                    self.stats.bad_chunks += 1;
                    self.queue.push_back(Err(ReadError::BadChunk {
                        path: self.path.clone(),
                        offset,
                        source,
                    }));
                    return;
                }
            }
        }
    }

    fn record(&mut self, opcode: u8, data: &[u8], location: Location) {
        if opcode == op::MESSAGE {
            self.message(data, location);
            return;
        }
        match mcap::parse_record(opcode, data) {
            Ok(records::Record::Header(_)) => self.header_seen = true,
            Ok(records::Record::Footer(_)) => self.footer_seen = true,
            Ok(records::Record::Schema { header, .. }) => {
                self.schemas.insert(header.id, header);
            }
            Ok(records::Record::Channel(ch)) => self.channel(ch, location),
            Ok(records::Record::Metadata(m)) => {
                if m.name == metadata::TIME
                    && let Some(t) = m
                        .metadata
                        .get(metadata::ORIGIN_UNIX_NS_KEY)
                        .and_then(|v| v.parse().ok())
                {
                    self.time_origin_ns = t;
                }
                self.metadata.insert(m.name, m.metadata);
            }
            Ok(records::Record::Unknown { .. }) => self.stats.unknown_records += 1,
            // Indexes, statistics, attachments, data end: nothing this layout needs.
            Ok(_) => {}
            Err(source) => self.queue.push_back(Err(ReadError::BadRecord {
                path: self.path.clone(),
                location,
                source,
            })),
        }
    }

    fn channel(&mut self, ch: records::Channel, location: Location) {
        // The summary section repeats every channel; keep the first definition.
        if self.channels.contains_key(&ch.id) {
            return;
        }
        let schema = self.schemas.get(&ch.schema_id);
        let schema_is = |name: &str, encoding: &str| {
            schema.is_some_and(|s| s.name == name && s.encoding == encoding)
        };
        let type_name = ch.metadata.get(TYPE_NAME_KEY);
        let type_ok = |want: &str| type_name.is_none_or(|t| t == want);
        let json_ok = |name: &str| {
            schema_is(name, crate::json::JSON_SCHEMA_ENCODING)
                && ch.message_encoding == crate::json::JSON_MESSAGE_ENCODING
        };
        let (kind, expected) = if let Some(stream) =
            Stream::ALL.iter().find(|s| s.spec().topic == ch.topic)
        {
            let spec = stream.spec();
            let ok = schema_is(spec.schema_name, SCHEMA_ENCODING)
                && ch.message_encoding == MESSAGE_ENCODING
                && type_ok(spec.type_name);
            let expected = format!(
                "expected schema `{}` ({SCHEMA_ENCODING}), messages {MESSAGE_ENCODING}, type {}",
                spec.schema_name, spec.type_name
            );
            (ChannelKind::Sample(*stream), (!ok).then_some(expected))
        } else {
            let derived = [
                (
                    topics::LOCATION_FIX,
                    crate::json::LOCATION_FIX_SCHEMA,
                    ChannelKind::LocationFix,
                ),
                (topics::POSE, crate::json::POSE_SCHEMA, ChannelKind::Pose),
                (
                    topics::SEQUENCE_GAP,
                    crate::json::GAP_SCHEMA,
                    ChannelKind::Gap,
                ),
                (topics::LOG, crate::json::LOG_SCHEMA, ChannelKind::Log),
            ];
            match derived.into_iter().find(|(t, _, _)| *t == ch.topic) {
                Some((_, name, kind)) => {
                    let expected = format!(
                        "expected schema `{name}` ({}), messages {}",
                        crate::json::JSON_SCHEMA_ENCODING,
                        crate::json::JSON_MESSAGE_ENCODING
                    );
                    (kind, (!json_ok(name)).then_some(expected))
                }
                None => (
                    ChannelKind::Unknown,
                    Some("topic not in the ldvnav layout".to_string()),
                ),
            }
        };
        let kind = match expected {
            None => kind,
            Some(expected) => {
                self.stats.unknown_channels.push(UnknownChannel {
                    id: ch.id,
                    topic: ch.topic.clone(),
                    schema_name: schema.map(|s| s.name.clone()).unwrap_or_default(),
                    schema_encoding: schema.map(|s| s.encoding.clone()).unwrap_or_default(),
                    message_encoding: ch.message_encoding.clone(),
                    type_name: type_name.cloned(),
                    location,
                    expected,
                });
                ChannelKind::Unknown
            }
        };
        self.channels.insert(
            ch.id,
            ChannelInfo {
                topic: ch.topic,
                kind,
            },
        );
        self.adopt_orphans(ch.id);
    }

    fn message(&mut self, data: &[u8], location: Location) {
        self.stats.messages += 1;
        let Some((channel_id, log_time, _, _)) = split_message(data) else {
            self.queue.push_back(Err(ReadError::BadRecord {
                path: self.path.clone(),
                location,
                source: McapError::UnexpectedEoc,
            }));
            return;
        };
        if log_time < self.max_log_time {
            self.stats.out_of_order += 1;
        }
        self.max_log_time = self.max_log_time.max(log_time);
        if !self.channels.contains_key(&channel_id) {
            self.stats.orphan_messages += 1;
            if self.orphan_bytes + data.len() <= ORPHAN_LIMIT {
                self.orphan_bytes += data.len();
                self.orphans.push(Orphan {
                    channel_id,
                    data: data.to_vec(),
                    location,
                });
            }
            return;
        }
        self.deliver(data, location);
    }

    /// Decodes the orphans of a channel just defined.
    fn adopt_orphans(&mut self, channel_id: u16) {
        if !self.orphans.iter().any(|o| o.channel_id == channel_id) {
            return;
        }
        let (mine, rest): (Vec<Orphan>, Vec<Orphan>) = std::mem::take(&mut self.orphans)
            .into_iter()
            .partition(|o| o.channel_id == channel_id);
        self.orphans = rest;
        for o in mine {
            self.orphan_bytes -= o.data.len();
            self.stats.orphan_messages -= 1;
            self.stats.orphans_recovered += 1;
            self.deliver(&o.data, o.location);
        }
    }

    /// Decodes a message record of a known channel and queues the result.
    fn deliver(&mut self, data: &[u8], location: Location) {
        let Some((channel_id, log_time, publish_time, payload)) = split_message(data) else {
            return;
        };
        let Some(info) = self.channels.get(&channel_id) else {
            return;
        };
        let record = match info.kind {
            ChannelKind::Sample(stream) if self.left_out[stream.index()] => {
                self.stats.left_out += 1;
                return;
            }
            ChannelKind::Sample(stream) => match stream.decode(payload) {
                Ok(r) => r,
                Err(source) => {
                    self.stats.bad_payloads += 1;
                    let topic = info.topic.clone();
                    self.queue.push_back(Err(ReadError::BadPayload {
                        path: self.path.clone(),
                        location,
                        topic,
                        source,
                    }));
                    return;
                }
            },
            ChannelKind::Gap | ChannelKind::Log => match json_record(&info.kind, payload) {
                Ok(Record::Log(mut l)) => {
                    l.timestamp = FoxgloveTime::from_ns(
                        l.timestamp.to_ns().saturating_sub(self.time_origin_ns),
                    );
                    Record::Log(l)
                }
                Ok(r) => r,
                Err(source) => {
                    self.stats.bad_payloads += 1;
                    let topic = info.topic.clone();
                    self.queue.push_back(Err(ReadError::BadJson {
                        path: self.path.clone(),
                        location,
                        topic,
                        source,
                    }));
                    return;
                }
            },
            ChannelKind::LocationFix | ChannelKind::Pose => {
                if matches!(info.kind, ChannelKind::Pose) {
                    self.stats.poses += 1;
                } else {
                    self.stats.location_fixes += 1;
                }
                Record::Other {
                    topic: info.topic.clone(),
                }
            }
            ChannelKind::Unknown => {
                *self
                    .stats
                    .skipped_by_topic
                    .entry(info.topic.clone())
                    .or_insert(0) += 1;
                Record::Other {
                    topic: info.topic.clone(),
                }
            }
        };
        if !matches!(record, Record::Other { .. }) {
            self.stats.decoded += 1;
        }
        self.queue.push_back(Ok(Decoded {
            record,
            log_time: log_time.saturating_sub(self.time_origin_ns),
            publish_time: publish_time.saturating_sub(self.time_origin_ns),
        }));
    }
}

/// A whole recording in memory: one `Vec` per stream in file order, plus metadata, counters,
/// how the file ended and every error met.
#[derive(Debug, Default)]
pub struct Recording {
    /// File name.
    pub path: String,
    /// [`topics::IMU`].
    pub imu: Vec<ImuIncrement>,
    /// [`topics::LDV`].
    pub ldv: Vec<LdvDoppler>,
    /// [`topics::GPS`].
    pub gps: Vec<GpsFix>,
    /// [`topics::TRUTH`].
    pub truth: Vec<TruthState>,
    /// [`topics::ALIGN`].
    pub align: Vec<AlignmentSolution>,
    /// [`topics::NAV`].
    pub nav: Vec<NavSolution>,
    /// [`topics::FILTER_STATUS`].
    pub filter_status: Vec<FilterStatus>,
    /// [`topics::HEARTBEAT`].
    pub heartbeat: Vec<Heartbeat>,
    /// [`topics::SEQUENCE_GAP`].
    pub gaps: Vec<GapEvent>,
    /// [`topics::LOG`].
    pub logs: Vec<crate::json::LogEvent>,
    /// Metadata records by name.
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    /// Counters.
    pub stats: ReadStats,
    /// How the file ended (`None` only for a default-constructed value).
    pub end: Option<FileEnd>,
    /// Every error met, in file order.
    pub errors: Vec<ReadError>,
}

impl Recording {
    /// The file's time origin [ns since the Unix epoch] (see
    /// [`Reader::time_origin_unix_ns`]); 0 for a file without one.
    pub fn time_origin_unix_ns(&self) -> u64 {
        self.metadata
            .get(metadata::TIME)
            .and_then(|m| m.get(metadata::ORIGIN_UNIX_NS_KEY))
            .and_then(|v| v.parse().ok())
            .unwrap_or(0)
    }

    /// The text of a metadata record written with
    /// [`Writer::write_text_metadata`](crate::Writer::write_text_metadata).
    pub fn text_metadata(&self, name: &str) -> Option<&str> {
        self.metadata
            .get(name)?
            .get(metadata::TEXT_KEY)
            .map(String::as_str)
    }

    /// True for a finished file read without any error.
    pub fn is_intact(&self) -> bool {
        self.errors.is_empty() && self.end == Some(FileEnd::Complete)
    }

    /// For consumers that must not work on partial data: the first error, or
    /// [`ReadError::Unfinished`] for a file without footer.
    pub fn ensure_intact(mut self) -> Result<Self, ReadError> {
        if !self.errors.is_empty() {
            return Err(self.errors.remove(0));
        }
        match self.end {
            Some(FileEnd::Unfinished { valid_bytes }) | Some(FileEnd::Damaged { valid_bytes }) => {
                Err(ReadError::Unfinished {
                    path: self.path,
                    valid_bytes,
                })
            }
            _ => Ok(self),
        }
    }

    /// Stable-sorts every stream by its time stamp (`t_ns`; `wall_ns` for heartbeats). Cheap
    /// on already-sorted input.
    pub fn sort_by_time(&mut self) {
        self.imu.sort_by_key(|s| s.t_ns);
        self.ldv.sort_by_key(|s| s.t_ns);
        self.gps.sort_by_key(|s| s.t_ns);
        self.truth.sort_by_key(|s| s.t_ns);
        self.align.sort_by_key(|s| s.t_ns);
        self.nav.sort_by_key(|s| s.t_ns);
        self.filter_status.sort_by_key(|s| s.t_ns);
        self.heartbeat.sort_by_key(|s| s.wall_ns);
        self.gaps.sort_by_key(|g| g.t_ns);
        self.logs
            .sort_by_key(|l| (l.timestamp.sec, l.timestamp.nsec));
    }
}

/// Reads a whole recording. `Err` only when nothing can be read (cannot open, not an MCAP
/// file); damage further in is reported in [`Recording::errors`] and [`Recording::end`] with
/// everything before it returned.
pub fn read_all(path: impl AsRef<Path>) -> Result<Recording, ReadError> {
    read_from(Reader::open(path)?)
}

/// [`read_all`] without the messages of `streams` ([`Reader::leave_out`]).
pub fn read_all_but(path: impl AsRef<Path>, streams: &[Stream]) -> Result<Recording, ReadError> {
    read_from(Reader::open(path)?.leave_out(streams))
}

/// [`read_all`] over any reader.
pub fn read_from<R: Read>(mut reader: Reader<R>) -> Result<Recording, ReadError> {
    let mut rec = Recording {
        path: reader.path().to_string(),
        ..Recording::default()
    };
    for item in reader.by_ref() {
        match item {
            Ok(Record::Imu(s)) => rec.imu.push(s),
            Ok(Record::Ldv(s)) => rec.ldv.push(s),
            Ok(Record::Gps(s)) => rec.gps.push(s),
            Ok(Record::Truth(s)) => rec.truth.push(s),
            Ok(Record::Align(s)) => rec.align.push(s),
            Ok(Record::Nav(s)) => rec.nav.push(s),
            Ok(Record::FilterStatus(s)) => rec.filter_status.push(s),
            Ok(Record::Heartbeat(s)) => rec.heartbeat.push(s),
            Ok(Record::Gap(g)) => rec.gaps.push(g),
            Ok(Record::Log(l)) => rec.logs.push(l),
            Ok(Record::Other { .. }) => {}
            Err(e @ ReadError::NotMcap { .. }) => return Err(e),
            Err(e) => rec.errors.push(e),
        }
    }
    rec.metadata = std::mem::take(&mut reader.state.metadata);
    rec.stats = reader.state.stats.clone();
    rec.end = reader.end();
    Ok(rec)
}
