//! Whole files: round trip, crash safety, damaged files.

mod common;

use std::collections::BTreeMap;
use std::fs;
use std::path::Path;

use common::*;
use ldvnav_record::*;

/// What a test wrote, stream by stream.
#[derive(Default, Debug)]
struct Written {
    rec: Recording,
    /// Messages written when the writer last flushed, and the log time then.
    at_last_flush: (usize, u64),
    last_t_ns: u64,
}

fn count(r: &Recording) -> usize {
    r.imu.len()
        + r.ldv.len()
        + r.gps.len()
        + r.truth.len()
        + r.align.len()
        + r.nav.len()
        + r.filter_status.len()
        + r.heartbeat.len()
        + r.gaps.len()
}

/// Writes `ticks` IMU epochs (5 ms) of every stream in time order.
fn write_ticks<W: std::io::Write>(w: &mut Writer<W>, ticks: u64, out: &mut Written) {
    let mut flushes = w.stats().flushes;
    let e = &mut out.rec;
    for i in 0..ticks {
        let before = count(e);
        w.write(&imu(i)).unwrap();
        e.imu.push(imu(i));
        w.write(&truth(i)).unwrap();
        e.truth.push(truth(i));
        w.write(&nav(i)).unwrap();
        e.nav.push(nav(i));
        if i % 2 == 0 {
            w.write(&ldv(i / 2)).unwrap();
            e.ldv.push(ldv(i / 2));
            w.write(&filter_status(i / 2)).unwrap();
            e.filter_status.push(filter_status(i / 2));
        }
        if i % 20 == 0 {
            w.write(&align(i / 20)).unwrap();
            e.align.push(align(i / 20));
        }
        if i % 200 == 0 {
            w.write(&gps(i / 200)).unwrap();
            e.gps.push(gps(i / 200));
            w.write(&heartbeat(i / 200)).unwrap();
            e.heartbeat.push(heartbeat(i / 200));
        }
        if i % 997 == 500 {
            w.write_gap(topics::LDV, "pub-7", i, i + 2, i * 5 * MS + 3)
                .unwrap();
            e.gaps.push(GapEvent {
                topic: topics::LDV.into(),
                publisher: "pub-7".into(),
                from_seq: i,
                to_seq: i + 2,
                t_ns: i * 5 * MS + 3,
            });
        }
        out.last_t_ns = i * 5 * MS;
        if w.stats().flushes != flushes {
            flushes = w.stats().flushes;
            // The flush ran somewhere inside this tick: all earlier ticks are flushed.
            out.at_last_flush = (before, i * 5 * MS);
        }
    }
}

fn write_metadata<W: std::io::Write>(w: &mut Writer<W>) {
    w.write_text_metadata(metadata::SCENARIO, "toml", "[route]\nname = \"loop\"\n")
        .unwrap();
    let sw = BTreeMap::from([
        ("version".to_string(), "0.1.0".to_string()),
        ("git".to_string(), "abc123".to_string()),
    ]);
    w.write_metadata(metadata::SOFTWARE, &sw).unwrap();
}

/// `got` must be the first `got.len()` elements of `want`.
fn assert_prefix<T: PartialEq + std::fmt::Debug>(what: &str, got: &[T], want: &[T]) {
    assert!(got.len() <= want.len(), "{what}: more read than written");
    assert!(
        got == &want[..got.len()],
        "{what}: values differ from what was written"
    );
}

fn assert_prefix_all(got: &Recording, want: &Recording) {
    assert_prefix("imu", &got.imu, &want.imu);
    assert_prefix("ldv", &got.ldv, &want.ldv);
    assert_prefix("gps", &got.gps, &want.gps);
    assert_prefix("truth", &got.truth, &want.truth);
    assert_prefix("align", &got.align, &want.align);
    assert_prefix("nav", &got.nav, &want.nav);
    assert_prefix("filter_status", &got.filter_status, &want.filter_status);
    assert_prefix("heartbeat", &got.heartbeat, &want.heartbeat);
    assert_prefix("gaps", &got.gaps, &want.gaps);
}

fn layouts() -> Vec<(&'static str, WriterOptions)> {
    vec![
        ("zstd-chunks", WriterOptions::default()),
        (
            "plain-chunks",
            WriterOptions {
                compression: false,
                ..WriterOptions::default()
            },
        ),
        (
            "unchunked",
            WriterOptions {
                chunk_size: None,
                ..WriterOptions::default()
            },
        ),
    ]
}

fn write_file(path: &Path, opts: WriterOptions, ticks: u64) -> Written {
    let mut out = Written::default();
    let mut w = Writer::create(path, opts).unwrap();
    write_metadata(&mut w);
    write_ticks(&mut w, ticks, &mut out);
    let stats = w.finish().unwrap();
    assert_eq!(
        stats.messages as usize,
        count(&out.rec) + (stats.location_fixes + stats.poses) as usize
    );
    out
}

/// A stream left out is counted and absent, and every other stream reads as in full.
#[test]
fn a_stream_left_out_is_counted_and_the_rest_reads_whole() {
    let path = scratch("left-out.mcap");
    let written = write_file(&path, WriterOptions::default(), 2_000);
    let whole = read_all(&path).unwrap();
    let got = read_all_but(&path, &[Stream::Truth]).unwrap();
    assert!(got.errors.is_empty(), "{:?}", got.errors);
    assert!(got.truth.is_empty());
    assert_eq!(got.stats.left_out as usize, written.rec.truth.len());
    assert!(!written.rec.truth.is_empty());
    assert_eq!(whole.stats.left_out, 0);
    assert_eq!(
        got.stats.decoded + got.stats.left_out,
        whole.stats.decoded,
        "left out = not decoded"
    );
    assert_eq!(got.stats.skipped(), 0);
    assert_eq!(got.imu, whole.imu);
    assert_eq!(got.ldv, whole.ldv);
    assert_eq!(got.gps, whole.gps);
    assert_eq!(got.nav, whole.nav);
    assert_eq!(got.filter_status, whole.filter_status);
    assert_eq!(got.metadata, whole.metadata);
    assert_eq!(got.end, whole.end);
}

#[test]
fn file_round_trip_every_layout() {
    for (name, opts) in layouts() {
        let path = scratch(&format!("round-trip-{name}.mcap"));
        let written = write_file(&path, opts, 2_000);
        let got = read_all(&path).unwrap();
        assert!(got.errors.is_empty(), "{name}: {:?}", got.errors);
        assert_eq!(got.end, Some(FileEnd::Complete), "{name}");
        assert!(got.is_intact());
        let w = &written.rec;
        assert_eq!(got.imu, w.imu, "{name}");
        assert_eq!(got.ldv, w.ldv);
        assert_eq!(got.gps, w.gps);
        assert_eq!(got.truth, w.truth);
        assert_eq!(got.align, w.align);
        assert_eq!(got.nav, w.nav);
        assert_eq!(got.filter_status, w.filter_status);
        assert_eq!(got.heartbeat, w.heartbeat);
        assert_eq!(got.gaps, w.gaps);
        assert_eq!(got.gaps[0].lost(), 3);
        assert_eq!(
            got.text_metadata(metadata::SCENARIO),
            Some("[route]\nname = \"loop\"\n")
        );
        assert_eq!(got.metadata[metadata::SOFTWARE]["git"], "abc123");
        // 10 s of nav at 10 Hz decimation.
        assert_eq!(got.stats.location_fixes, 100, "{name}");
        assert_eq!(got.stats.poses, 100, "{name}");
        assert!(got.stats.unknown_channels.is_empty(), "{name}");
        assert_eq!(got.stats.skipped(), 0);
        assert_eq!(got.stats.out_of_order, 0, "{name}");
        // mcap's own reader agrees on a finished file, and its summary/index is usable.
        let bytes = fs::read(&path).unwrap();
        let n = mcap::MessageStream::new(&bytes).unwrap().count() as u64;
        assert_eq!(n, got.stats.messages);
        let summary = mcap::Summary::read(&bytes).unwrap().expect("summary");
        assert_eq!(summary.stats.unwrap().message_count, n);
        fs::remove_file(&path).ok();
    }
}

#[test]
fn heartbeats_are_logged_at_the_latest_sensor_time() {
    let mut w = Writer::from_writer(Vec::new(), "mem", WriterOptions::default()).unwrap();
    w.write(&imu(1000)).unwrap();
    w.write(&heartbeat(3)).unwrap();
    w.write_with_publish_time(&imu(1001), 77).unwrap();
    let (bytes, _) = w.finish_into_inner().unwrap();
    let mut r = Reader::new(bytes.as_slice(), "mem", Some(bytes.len() as u64));
    assert!(matches!(r.next(), Some(Ok(Record::Imu(_)))));
    assert!(matches!(r.next(), Some(Ok(Record::Heartbeat(h))) if h == heartbeat(3)));
    assert_eq!(r.last_log_time_ns(), imu(1000).t_ns);
    assert!(matches!(r.next(), Some(Ok(Record::Imu(_)))));
    assert_eq!(
        (r.last_log_time_ns(), r.last_publish_time_ns()),
        (imu(1001).t_ns, 77)
    );
    assert!(r.next().is_none());
    assert_eq!(r.end(), Some(FileEnd::Complete));
}

/// A killed writer: flushes ran, then the process vanished (no `finish`, no BufWriter flush).
#[test]
fn killed_writer_loses_at_most_the_last_second() {
    for (name, opts) in layouts() {
        let path = scratch(&format!("killed-{name}.mcap"));
        let mut out = Written::default();
        let mut w = Writer::create(&path, opts).unwrap();
        write_metadata(&mut w);
        // 10.7 s of data: the last periodic flush is at ~10 s.
        write_ticks(&mut w, 2_140, &mut out);
        std::mem::forget(w);

        let got = read_all(&path).unwrap();
        let (flushed, t_flush) = out.at_last_flush;
        assert!(
            out.last_t_ns - t_flush <= S,
            "{name}: flushes more than 1 s of log time apart"
        );
        assert!(
            count(&got) >= flushed,
            "{name}: read {} of the {flushed} messages flushed",
            count(&got)
        );
        assert_prefix_all(&got, &out.rec);
        assert!(
            got.imu.last().unwrap().t_ns + S >= out.last_t_ns,
            "{name}: more than 1 s lost"
        );
        assert!(
            matches!(
                got.end,
                Some(FileEnd::Unfinished { .. }) | Some(FileEnd::Damaged { .. })
            ),
            "{name}: {:?}",
            got.end
        );
        assert!(!got.is_intact());
        assert!(got.text_metadata(metadata::SCENARIO).is_some());
        let err = read_all(&path).unwrap().ensure_intact().unwrap_err();
        assert!(
            err.to_string().contains(&path.display().to_string()),
            "{err}"
        );
        fs::remove_file(&path).ok();
    }
}

/// Cut a finished file at many byte positions: never a panic, always a prefix of what was
/// written, and cutting later never returns less.
#[test]
fn truncated_anywhere_returns_a_prefix() {
    for (name, opts) in layouts() {
        let path = scratch(&format!("truncate-{name}.mcap"));
        let written = write_file(&path, opts, 1_000);
        let bytes = fs::read(&path).unwrap();
        let data_end = top_level_records(&bytes)
            .iter()
            .find(|r| r.1 == 0x0F)
            .map(|r| r.0)
            .unwrap();
        let mut previous = 0;
        let cuts: Vec<usize> = (0..40)
            .map(|k| k * data_end / 40 + 13 * k)
            .chain([0, 3, 8, 9, data_end, bytes.len() - 1])
            .collect();
        let mut sorted = cuts.clone();
        sorted.sort();
        for cut in sorted {
            let part = &bytes[..cut.min(bytes.len())];
            let r = Reader::new(part, format!("cut@{cut}"), Some(part.len() as u64));
            let got = read_from(r);
            if cut < 8 {
                assert!(
                    matches!(got, Err(ReadError::NotMcap { .. })),
                    "{name} cut {cut}"
                );
                continue;
            }
            let got = got.unwrap();
            assert_prefix_all(&got, &written.rec);
            let n = count(&got);
            assert!(n >= previous, "{name}: cut {cut} read {n} < {previous}");
            previous = n;
            assert_ne!(got.end, Some(FileEnd::Complete), "{name} cut {cut}");
            for e in &got.errors {
                assert!(
                    matches!(e, ReadError::Truncated { .. }),
                    "{name} cut {cut}: {e}"
                );
                assert!(e.to_string().contains(&format!("cut@{cut}")));
            }
        }
        // Cut right before DataEnd: everything is there.
        assert_eq!(previous, count(&written.rec), "{name}");
        fs::remove_file(&path).ok();
    }
}

#[test]
fn garbage_inside_a_chunk_skips_that_chunk_only() {
    for (name, opts) in layouts().into_iter().take(2) {
        let path = scratch(&format!("garbage-chunk-{name}.mcap"));
        let written = write_file(&path, opts, 2_000);
        let mut bytes = fs::read(&path).unwrap();
        let chunks: Vec<_> = top_level_records(&bytes)
            .into_iter()
            .filter(|r| r.1 == 0x06)
            .collect();
        let (off, _, len) = chunks[chunks.len() / 2];
        let mid = off + 9 + len / 2;
        bytes[mid..mid + 16].fill(0xA5);
        fs::write(&path, &bytes).unwrap();

        let got = read_all(&path).unwrap();
        assert_eq!(got.errors.len(), 1, "{name}: {:?}", got.errors);
        let msg = got.errors[0].to_string();
        assert!(
            matches!(got.errors[0], ReadError::BadChunk { offset, .. } if offset == off as u64),
            "{name}: {msg}"
        );
        assert!(msg.contains(&path.display().to_string()) && msg.contains(&off.to_string()));
        assert_eq!(got.stats.bad_chunks, 1);
        // Reading went on after the damaged chunk, to the footer.
        assert_eq!(got.end, Some(FileEnd::Complete));
        assert_eq!(got.imu.last(), written.rec.imu.last());
        let lost = count(&written.rec) - count(&got);
        assert!(lost > 0 && lost < 1_000, "{name}: lost {lost}");
        // Everything before the damaged chunk is there, in order.
        let first_gap = got
            .imu
            .iter()
            .zip(&written.rec.imu)
            .position(|(a, b)| a != b);
        assert!(first_gap.unwrap_or(0) > 0);
        fs::remove_file(&path).ok();
    }
}

#[test]
fn garbage_over_a_record_header_stops_there_with_its_offset() {
    for (name, opts) in layouts() {
        let path = scratch(&format!("garbage-header-{name}.mcap"));
        let written = write_file(&path, opts, 2_000);
        let mut bytes = fs::read(&path).unwrap();
        let recs = top_level_records(&bytes);
        let (off, _, _) = recs[recs.len() / 2];
        bytes[off..off + 9].fill(0xFF);
        fs::write(&path, &bytes).unwrap();

        let got = read_all(&path).unwrap();
        assert_eq!(got.errors.len(), 1, "{name}: {:?}", got.errors);
        assert!(
            matches!(got.errors[0], ReadError::Corrupt { offset, .. } if offset == off as u64),
            "{name}: {}",
            got.errors[0]
        );
        assert_eq!(
            got.end,
            Some(FileEnd::Damaged {
                valid_bytes: off as u64
            })
        );
        assert_prefix_all(&got, &written.rec);
        assert!(
            count(&got) > count(&written.rec) / 4,
            "{name}: records before the damage"
        );
        fs::remove_file(&path).ok();
    }
}

#[test]
fn wrong_magic_and_empty_file_are_not_mcap() {
    let path = scratch("bad-magic.mcap");
    write_file(&path, WriterOptions::default(), 100);
    let mut bytes = fs::read(&path).unwrap();
    bytes[1] = b'X';
    fs::write(&path, &bytes).unwrap();
    let err = read_all(&path).unwrap_err();
    assert!(matches!(err, ReadError::NotMcap { .. }));
    assert!(err.to_string().contains("bad-magic.mcap") && err.to_string().contains("byte 0"));
    fs::write(&path, b"").unwrap();
    assert!(matches!(read_all(&path), Err(ReadError::NotMcap { .. })));
    assert!(matches!(
        read_all(scratch("does-not-exist.mcap")),
        Err(ReadError::Open { .. })
    ));
    fs::remove_file(&path).ok();
}

/// A file from "another writer": a bad payload length, an unknown topic, a known topic with a
/// foreign schema and one with a newer type version. Skipped and counted, never misread.
#[test]
fn wrong_payloads_and_unknown_channels_are_skipped_and_counted() {
    let mut w = mcap::WriteOptions::new()
        .compression(None)
        .create(std::io::Cursor::new(Vec::new()))
        .unwrap();
    let imu_schema = w
        .add_schema(
            ImuIncrementSchema::NAME,
            "ros2msg",
            ImuIncrementSchema::text().as_bytes(),
        )
        .unwrap();
    let none = BTreeMap::new();
    let imu_ch = w
        .add_channel(imu_schema, topics::IMU, "cdr", &none)
        .unwrap();
    let other = w.add_schema("x/msg/Foo", "ros2msg", b"uint8 a").unwrap();
    let foo_ch = w.add_channel(other, "/foo", "cdr", &none).unwrap();
    let foreign_ch = w.add_channel(other, topics::LDV, "cdr", &none).unwrap();
    let v2 = BTreeMap::from([(TYPE_NAME_KEY.to_string(), "ldvnav.GpsFix.v2".to_string())]);
    let gps_schema = w
        .add_schema("ldvnav_msgs/msg/GpsFix", "ros2msg", b"uint64 t_ns")
        .unwrap();
    let gps_v2 = w.add_channel(gps_schema, topics::GPS, "cdr", &v2).unwrap();

    let mut put = |ch: u16, data: &[u8]| {
        let h = mcap::records::MessageHeader {
            channel_id: ch,
            sequence: 0,
            log_time: 1,
            publish_time: 1,
        };
        w.write_to_known_channel(&h, data).unwrap();
    };
    let enc = |i: u64| {
        let mut b = Vec::new();
        imu(i).encode(&mut b);
        b
    };
    put(imu_ch, &enc(0));
    put(imu_ch, &enc(1));
    put(imu_ch, &enc(2)[..10]);
    put(foo_ch, &[1]);
    put(foreign_ch, &[1, 2, 3]);
    put(gps_v2, &[0; 100]);
    put(imu_ch, &enc(3));
    w.finish().unwrap();
    let bytes = w.into_inner().into_inner();

    let got = read_from(Reader::new(bytes.as_slice(), "foreign.mcap", None)).unwrap();
    assert_eq!(got.imu, vec![imu(0), imu(1), imu(3)]);
    assert_eq!(got.errors.len(), 1, "{:?}", got.errors);
    let msg = format!(
        "{} / {}",
        got.errors[0],
        std::error::Error::source(&got.errors[0]).unwrap()
    );
    assert!(
        matches!(&got.errors[0], ReadError::BadPayload { topic, source: DecodeError::WrongLength { expected: 84, actual: 10, .. }, .. } if topic == topics::IMU),
        "{msg}"
    );
    for part in [
        "foreign.mcap",
        "/imu/increments",
        "ldvnav.ImuIncrement.v1",
        "84",
        "10",
        "chunk",
    ] {
        assert!(msg.contains(part), "{part} missing in: {msg}");
    }
    assert_eq!(got.stats.bad_payloads, 1);
    assert_eq!(got.stats.skipped_by_topic["/foo"], 1);
    assert_eq!(got.stats.skipped_by_topic[topics::LDV], 1);
    assert_eq!(got.stats.skipped_by_topic[topics::GPS], 1);
    assert_eq!(got.stats.skipped(), 4);
    assert!(got.gps.is_empty() && got.ldv.is_empty());
    assert_eq!(got.end, Some(FileEnd::Complete));
    // Each skipped channel is reported once, with where it is defined and what was expected.
    let unknown = &got.stats.unknown_channels;
    let topics_seen: Vec<&str> = unknown.iter().map(|c| c.topic.as_str()).collect();
    assert_eq!(topics_seen, ["/foo", topics::LDV, topics::GPS]);
    let foo = unknown[0].to_string();
    assert!(foo.contains("/foo") && foo.contains("x/msg/Foo"), "{foo}");
    assert!(foo.contains("not in the ldvnav layout"), "{foo}");
    // mcap's default writer puts channel definitions in the first chunk.
    assert!(
        matches!(unknown[0].location, Location::InChunk { chunk_offset, .. } if chunk_offset > 8)
    );
    assert!(foo.contains("of the chunk at byte"), "{foo}");
    let ldv = unknown[1].to_string();
    assert!(
        ldv.contains("x/msg/Foo") && ldv.contains("ldvnav_msgs/msg/LdvDoppler"),
        "{ldv}"
    );
    let gps = unknown[2].to_string();
    assert!(
        gps.contains("ldvnav.GpsFix.v2") && gps.contains("ldvnav.GpsFix.v1"),
        "{gps}"
    );
}

/// The IMU schema as the writer emits it (name and text), for the foreign-file test.
struct ImuIncrementSchema;
impl ImuIncrementSchema {
    const NAME: &'static str = <ldvnav_samples::ImuIncrement as RecordSample>::SCHEMA_NAME;
    fn text() -> String {
        <ldvnav_samples::ImuIncrement as RecordSample>::schema_text()
    }
}

/// One bit flipped in each chunk in turn (compressed and plain): the chunk CRC catches it, the
/// error names the file and the chunk's offset, and every other chunk still reads. The first
/// chunk holds only the channel definitions: the messages after it are orphans until the
/// summary section repeats the definitions, and are then decoded, so nothing is lost.
#[test]
fn one_flipped_bit_in_any_chunk_costs_that_chunk_only() {
    for (name, opts) in layouts().into_iter().take(2) {
        let path = scratch(&format!("bitflip-{name}.mcap"));
        let written = write_file(&path, opts, 600);
        let whole = count(&written.rec);
        let clean = fs::read(&path).unwrap();
        let chunks: Vec<_> = top_level_records(&clean)
            .into_iter()
            .filter(|r| r.1 == 0x06)
            .collect();
        assert!(chunks.len() > 3, "{name}: {} chunks", chunks.len());
        for (k, &(off, _, len)) in chunks.iter().enumerate() {
            let mut bytes = clean.clone();
            // Past the chunk header (times, sizes, CRC, compression name): inside the records.
            bytes[off + 9 + len - len / 3] ^= 0x10;
            let label = format!("flip-{name}-{k}.mcap");
            let got = read_from(Reader::new(
                bytes.as_slice(),
                &label,
                Some(bytes.len() as u64),
            ))
            .unwrap();
            assert_eq!(got.stats.bad_chunks, 1, "{label}: {:?}", got.errors);
            assert_eq!(got.errors.len(), 1, "{label}");
            let msg = got.errors[0].to_string();
            assert!(
                msg.contains(&label) && msg.contains(&format!("byte {off}")),
                "{msg}"
            );
            assert_eq!(got.end, Some(FileEnd::Complete), "{label}");
            assert_eq!(got.stats.orphan_messages, 0, "{label}");
            if k == 0 {
                assert!(got.stats.orphans_recovered > 0, "{label}");
                assert_eq!(count(&got), whole, "{label}: definitions chunk");
                assert_prefix_all(&got, &written.rec);
            } else {
                assert_eq!(got.stats.orphans_recovered, 0, "{label}");
                let n = count(&got);
                assert!(n < whole && n + 700 > whole, "{label}: read {n} of {whole}");
            }
        }
        fs::remove_file(&path).ok();
    }
}
