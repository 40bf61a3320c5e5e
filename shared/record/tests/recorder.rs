//! The recorder core: gap detection per producer, rotation, wall-time flushing.

mod common;

use std::collections::BTreeMap;
use std::fs;

use common::*;
use ldvnav_record::*;

const A: PublisherId = PublisherId(0xA);
const B: PublisherId = PublisherId(0xB);
const WALL0: u64 = 1_700_000_000 * S;

/// IMU from publisher A with seq 10–12 and 50 missing, then A dies and its replacement B
/// restarts at 0 (not a gap), B delivers one duplicate, and LDV from A has its own counter.
#[test]
fn gaps_are_detected_per_producer_and_written() {
    let path = scratch("gaps.mcap");
    let mut r = Recorder::create(&path, RecorderOptions::default(), WALL0).unwrap();
    let mut want_imu = Vec::new();
    for i in (0..80).filter(|i| !(10..=12).contains(i) && *i != 50) {
        r.record(A, &imu(i), WALL0 + i * 5 * MS).unwrap();
        want_imu.push(imu(i));
    }
    for k in 0..20u64 {
        let mut s = imu(100 + k);
        s.seq = k;
        r.record(B, &s, WALL0 + (100 + k) * 5 * MS).unwrap();
        want_imu.push(s);
    }
    let mut dup = imu(119);
    dup.seq = 19;
    r.record(B, &dup, WALL0 + S).unwrap();
    want_imu.push(dup);
    for i in 0..10 {
        r.record(A, &ldv(i), WALL0 + i * 10 * MS).unwrap();
    }
    let st = r.stats();
    assert_eq!(
        (st.gaps, st.lost, st.out_of_sequence, st.producers),
        (2, 4, 1, 3)
    );
    let summary = r.finish().unwrap();
    assert_eq!(summary.files, vec![path.clone()]);
    assert_eq!(recording_files(&path), summary.files);

    let got = read_all(&path).unwrap();
    assert!(got.is_intact(), "{:?}", got.errors);
    assert_eq!(got.imu, want_imu);
    assert_eq!(got.ldv.len(), 10);
    let gap = |from_seq, to_seq, t_ns| GapEvent {
        topic: topics::IMU.into(),
        publisher: "0000000000000000000000000000000a".into(),
        from_seq,
        to_seq,
        t_ns,
    };
    assert_eq!(
        got.gaps,
        vec![gap(10, 12, imu(13).t_ns), gap(50, 50, imu(51).t_ns)]
    );
    assert_eq!(got.gaps.iter().map(GapEvent::lost).sum::<u64>(), 4);
    // The Log panel's view: one line per producer attaching, one warning per gap, in order.
    let lines: Vec<(u8, &str)> = got
        .logs
        .iter()
        .map(|l| (l.level, l.message.as_str()))
        .collect();
    let a_id = "0000000000000000000000000000000a";
    let b_id = "0000000000000000000000000000000b";
    assert_eq!(
        lines,
        [
            (
                2,
                format!("producer {a_id} on /imu/increments from seq 0").as_str()
            ),
            (
                3,
                format!("lost 3 samples of /imu/increments from producer {a_id}: seq 10..=12")
                    .as_str()
            ),
            (
                3,
                format!("lost 1 samples of /imu/increments from producer {a_id}: seq 50..=50")
                    .as_str()
            ),
            (
                2,
                format!("producer {b_id} on /imu/increments from seq 0").as_str()
            ),
            (
                2,
                format!("producer {a_id} on /ldv/doppler from seq 0").as_str()
            ),
        ]
    );
    assert_eq!(got.logs[1].timestamp, FoxgloveTime::from_ns(imu(13).t_ns));
    assert!(got.logs.iter().all(|l| l.name == "recorder"));
    // Log and publish time are the sensor time (on the file's calendar: the reader takes the
    // origin off), whatever the receive wall time was.
    let mut rd = Reader::open(&path).unwrap();
    let first = rd.find(|m| matches!(m, Ok(Record::Imu(_)))).unwrap();
    assert!(matches!(first, Ok(Record::Imu(s)) if s == imu(0)));
    assert_eq!(
        (rd.last_log_time_ns(), rd.last_publish_time_ns()),
        (imu(0).t_ns, imu(0).t_ns)
    );
    assert_eq!(rd.time_origin_unix_ns(), DEFAULT_TIME_ORIGIN_UNIX_NS);
    let rec = &got.metadata[metadata::RECORDING];
    assert_eq!(rec["start_wall_ns"], WALL0.to_string());
    assert_eq!(rec["segment"], "0");
    fs::remove_file(&path).ok();
}

/// 35 s of IMU + LDV + nav, a new file every 10 s of log time: four complete files, each with
/// the metadata, together holding every sample once, in order.
#[test]
fn rotation_by_duration_makes_complete_numbered_files() {
    let base = scratch("rot-time.mcap");
    let opts = RecorderOptions {
        rotate_duration_ns: Some(10 * S),
        ..RecorderOptions::default()
    };
    let mut r = Recorder::create(&base, opts, WALL0).unwrap();
    r.add_text_metadata(metadata::CONFIG, "toml", "rate_hz = 200\n")
        .unwrap();
    let ticks = 35 * 200;
    for i in 0..ticks {
        let wall = WALL0 + i * 5 * MS;
        r.record(A, &imu(i), wall).unwrap();
        r.record(A, &nav(i), wall).unwrap();
        if i % 2 == 0 {
            r.record(B, &ldv(i / 2), wall).unwrap();
        }
    }
    let summary = r.finish().unwrap();
    assert_eq!(summary.stats.files, 4);
    assert_eq!(summary.stats.gaps, 0);
    let names: Vec<String> = summary
        .files
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(
        names,
        [
            "rot-time-0000.mcap",
            "rot-time-0001.mcap",
            "rot-time-0002.mcap",
            "rot-time-0003.mcap"
        ]
    );
    assert!(
        !base.exists(),
        "the unnumbered name is not written when rotating"
    );
    let mut all_imu = Vec::new();
    let mut all_ldv = 0;
    for (k, p) in summary.files.iter().enumerate() {
        let got = read_all(p).unwrap();
        assert!(got.is_intact(), "{}: {:?}", p.display(), got.errors);
        assert_eq!(got.text_metadata(metadata::CONFIG), Some("rate_hz = 200\n"));
        let rec = &got.metadata[metadata::RECORDING];
        assert_eq!(rec["segment"], k.to_string());
        let prev = if k == 0 { "" } else { names[k - 1].as_str() };
        assert_eq!(rec["previous_file"], prev);
        // Each file spans at most the rotation duration of log time.
        let (t0, t1) = (got.imu[0].t_ns, got.imu.last().unwrap().t_ns);
        assert!(t1 - t0 < 10 * S, "{}: {t0}..{t1}", p.display());
        assert!(got.stats.location_fixes > 0 && got.stats.poses > 0);
        assert!(got.metadata.contains_key(metadata::POSE_ORIGIN));
        all_imu.extend(got.imu);
        all_ldv += got.ldv.len();
        fs::remove_file(p).ok();
    }
    assert_eq!(all_imu, (0..ticks).map(imu).collect::<Vec<_>>());
    assert_eq!(all_ldv as u64, ticks / 2);
}

#[test]
fn rotation_by_size_bounds_every_file() {
    let base = scratch("rot-size.mcap");
    let max = 300_000;
    let opts = RecorderOptions {
        rotate_bytes: Some(max),
        ..RecorderOptions::default()
    };
    let mut r = Recorder::create(&base, opts, WALL0).unwrap();
    let ticks = 60 * 200;
    for i in 0..ticks {
        r.record(A, &truth(i), WALL0 + i * 5 * MS).unwrap();
    }
    let summary = r.finish().unwrap();
    let n = summary.files.len();
    assert!(n >= 3, "{n} files");
    let mut total = 0;
    for (k, p) in summary.files.iter().enumerate() {
        let size = fs::metadata(p).unwrap().len();
        // Rotation happens at the first sample after the limit is seen, which lags by the open
        // chunk (64 KiB uncompressed) and the summary is added on finish.
        assert!(size < max + 128 * 1024, "{}: {size} B", p.display());
        if k + 1 < n {
            assert!(size >= max, "{}: rotated early at {size} B", p.display());
        }
        let got = read_all(p).unwrap();
        assert!(got.is_intact());
        total += got.truth.len();
        fs::remove_file(p).ok();
    }
    assert_eq!(total as u64, ticks);
}

/// Log time stops (the same sensor instant over and over) while wall time runs: the wall-time
/// flush alone must get the data to disk, readable without `finish`.
#[test]
fn wall_time_flush_reaches_the_disk_while_log_time_stalls() {
    let path = scratch("wall-flush.mcap");
    let opts = RecorderOptions::default();
    let every = opts.flush_wall_interval_ns;
    assert!(
        every <= S / 2,
        "the crash budget needs flushes well inside 1 s"
    );
    let mut r = Recorder::create(&path, opts, WALL0).unwrap();
    let stalled = |seq| {
        let mut s = imu(0);
        s.seq = seq;
        s
    };
    for seq in 0..50 {
        r.record(A, &stalled(seq), WALL0 + seq * MS).unwrap();
    }
    let before = read_all(&path).unwrap();
    assert_eq!(before.imu.len(), 0, "nothing should be flushed yet");
    r.tick(WALL0 + every - 1).unwrap();
    assert_eq!(read_all(&path).unwrap().imu.len(), 0);
    r.tick(WALL0 + every).unwrap();
    let after = read_all(&path).unwrap();
    assert_eq!(after.imu.len(), 50);
    assert!(matches!(after.end, Some(FileEnd::Unfinished { .. })));
    assert_eq!(r.stats().wall_flushes, 1);
    // The next flush is one interval after the last one, not after the start.
    r.record(A, &stalled(50), WALL0 + every + every / 2)
        .unwrap();
    assert_eq!(read_all(&path).unwrap().imu.len(), 50);
    r.tick(WALL0 + 2 * every).unwrap();
    assert_eq!(read_all(&path).unwrap().imu.len(), 51);
    r.finish().unwrap();
    assert!(read_all(&path).unwrap().is_intact());
    fs::remove_file(&path).ok();
}

#[test]
fn metadata_is_kept_for_every_file() {
    let base = scratch("rot-meta.mcap");
    let opts = RecorderOptions {
        rotate_duration_ns: Some(S),
        ..RecorderOptions::default()
    };
    let mut r = Recorder::create(&base, opts, WALL0).unwrap();
    let sw = BTreeMap::from([("version".to_string(), "9.9.9".to_string())]);
    r.add_metadata(metadata::SOFTWARE, sw).unwrap();
    r.add_text_metadata(metadata::CALIBRATION, "toml", "scale = 1.0\n")
        .unwrap();
    for i in 0..700 {
        r.record(A, &imu(i), WALL0 + i * 5 * MS).unwrap();
    }
    let files = r.finish().unwrap().files;
    assert_eq!(files.len(), 4);
    for p in &files {
        let got = read_all(p).unwrap();
        assert_eq!(got.metadata[metadata::SOFTWARE]["version"], "9.9.9");
        assert_eq!(
            got.text_metadata(metadata::CALIBRATION),
            Some("scale = 1.0\n")
        );
        fs::remove_file(p).ok();
    }
}

/// A navigation filter restarted from its snapshot (publisher B) re-navigates from the
/// snapshot's instant and republishes solutions its predecessor (A) had already sent: the
/// recording keeps one solution and one filter status per sensor instant (the first copy),
/// and counts the rest. Sensor streams are not touched.
#[test]
fn a_resumed_filter_republishing_solutions_leaves_one_per_instant() {
    let path = scratch("dups.mcap");
    let mut r = Recorder::create(&path, RecorderOptions::default(), WALL0).unwrap();
    for i in 0..50 {
        r.record(A, &nav(i), WALL0 + i * MS).unwrap();
        r.record(A, &filter_status(i), WALL0 + i * MS).unwrap();
    }
    // A died after solution 49; B resumes from a snapshot at 40 and goes on to 80.
    for (k, i) in (40..80).enumerate() {
        let mut n = nav(i);
        n.seq = k as u64;
        n.health |= ldvnav_samples::nav_health::RESUMED;
        r.record(B, &n, WALL0 + (60 + i) * MS).unwrap();
        let mut s = filter_status(i);
        s.seq = k as u64;
        r.record(B, &s, WALL0 + (60 + i) * MS).unwrap();
    }
    // The same IMU instant from two producers is recorded twice: sensor data is never dropped.
    r.record(A, &imu(7), WALL0).unwrap();
    r.record(B, &imu(7), WALL0).unwrap();
    // Solutions and statuses 40..=49 of B: A had recorded them.
    assert_eq!(r.stats().duplicates, 10 + 10);
    r.finish().unwrap();
    let got = read_all(&path).unwrap();
    assert!(got.is_intact(), "{:?}", got.errors);
    let t: Vec<u64> = got.nav.iter().map(|n| n.t_ns).collect();
    assert_eq!(t, (0..80).map(|i| nav(i).t_ns).collect::<Vec<_>>());
    assert_eq!(got.nav[..50], (0..50).map(nav).collect::<Vec<_>>()[..]);
    assert!(
        got.nav[50..]
            .iter()
            .all(|n| n.health & ldvnav_samples::nav_health::RESUMED != 0)
    );
    let ts: Vec<u64> = got.filter_status.iter().map(|s| s.t_ns).collect();
    assert_eq!(
        ts,
        (0..80).map(|i| filter_status(i).t_ns).collect::<Vec<_>>()
    );
    assert_eq!(got.imu.len(), 2);
    fs::remove_file(&path).ok();
}

/// A recorder that does not know the set's epoch takes its calendar from the first sample:
/// receive wall time minus sensor time; the raw MCAP times are that origin plus the stamps, in
/// every rotated file, and the reader gives the stamps back.
#[test]
fn a_recorder_started_by_hand_puts_the_drive_on_the_calendar_of_its_first_sample() {
    let base = scratch("origin-first-sample.mcap");
    let opts = RecorderOptions {
        rotate_duration_ns: Some(S),
        time_origin_from_first_sample: true,
        ..RecorderOptions::default()
    };
    let mut r = Recorder::create(&base, opts, WALL0).unwrap();
    // The set started 7 s before the recorder saw its first sample (t = 100 × 5 ms = 0.5 s),
    // 250 µs after it was published.
    let origin = WALL0 - 7 * S;
    for i in 100..700u64 {
        let s = imu(i);
        r.record(A, &s, origin + s.t_ns + 250_000).unwrap();
    }
    let summary = r.finish().unwrap();
    assert!(summary.files.len() >= 3, "{:?}", summary.files);
    for f in &summary.files {
        let bytes = fs::read(f).unwrap();
        let rec = read_all(f).unwrap();
        assert_eq!(
            rec.time_origin_unix_ns(),
            origin + 250_000,
            "{}",
            f.display()
        );
        // The raw header of every message: log = publish = origin + t.
        let mut raw = mcap::MessageStream::new(&bytes).unwrap();
        let m = raw.next().unwrap().unwrap();
        assert_eq!(m.log_time, m.publish_time);
        assert!(m.log_time >= origin + imu(100).t_ns, "{}", m.log_time);
        let first = rec.imu.first().unwrap();
        assert_eq!(m.log_time - rec.time_origin_unix_ns(), first.t_ns);
        fs::remove_file(f).ok();
    }
}
