//! Recordings checked with the real Python clients: `mcap` + `mcap-ros2-support` decode every
//! channel to the values that were written, and `pymcap-cli doctor` accepts finished files.
//! Needs tools/setup-python.sh (the tests fail, naming it, when the clients are missing).

use std::path::{Path, PathBuf};

use ldvnav_record::cdr::{CdrField, CdrWriter, FieldType};
use ldvnav_record::*;
use ldvnav_samples::*;
use ldvnav_tests::{messages, pymcap, python_decode, repo_root};
use serde_json::Value;

const MS: u64 = 1_000_000;
const WALL0: u64 = 1_765_000_000_000_000_000;

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ldvnav-clients-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d.join(name)
}

/// Sample `i` of a type with every field distinct (so a misaligned or swapped field shows),
/// `t_ns = i * period_ns`, `seq = i`; built from the field list through the CDR codec.
fn distinct<T: RecordSample>(i: u64, period_ns: u64) -> T {
    let mut buf = Vec::new();
    let mut w = CdrWriter::new(&mut buf, T::ENCODED_LEN);
    for (k, f) in T::FIELDS.iter().enumerate() {
        let x = i as f64 * 1.25e-3 + k as f64 * 0.1 + 1.0 / 3.0;
        match (f.name, f.ty) {
            ("t_ns" | "wall_ns", _) => (i * period_ns).put(&mut w),
            ("seq", _) => i.put(&mut w),
            (_, FieldType::U32) => ((k as u32) << 16 | i as u32).put(&mut w),
            (_, FieldType::U64) => ((k as u64) << 32 | i).put(&mut w),
            (_, FieldType::F64) => x.put(&mut w),
            (_, FieldType::F64Array(n)) => (0..n).for_each(|j| (x + j as f64 * 1e-2).put(&mut w)),
            (_, FieldType::U8Array(n)) => (0..n).for_each(|j| [(j + k) as u8].put(&mut w)),
        }
    }
    T::decode(&buf).expect("generated payload decodes")
}

/// Python's decoding of `T`'s channel equals `written`, value for value, with log time and
/// publish time both the sample time on the file's calendar (`origin` + `t_ns`,
/// docs/formats.md "Time in the recordings").
fn assert_channel<T: RecordSample>(decoded: &Value, written: &[T], origin: u64) {
    let got = messages(decoded, T::TOPIC);
    assert_eq!(got.len(), written.len(), "{}: message count", T::TOPIC);
    let ch = &decoded["channels"][T::TOPIC];
    assert_eq!(ch["schema"], T::SCHEMA_NAME);
    assert_eq!(ch["message_encoding"], "cdr");
    for (i, (m, s)) in got.iter().zip(written).enumerate() {
        assert_eq!(m["data"], s.to_json(), "{} message {i}", T::TOPIC);
        if let Some(t) = s.log_time_ns() {
            assert_eq!(m["log_time"], origin + t, "{} message {i}", T::TOPIC);
            assert_eq!(m["publish_time"], origin + t, "{} message {i}", T::TOPIC);
        }
    }
}

/// `pymcap-cli doctor` finds nothing to complain about: exit 0, and no error or warning
/// among its findings (only its "info" notes, e.g. a file without attachments).
fn doctor_passes(file: &Path) {
    let (code, text) = pymcap(&["doctor", file.to_str().unwrap()]);
    assert_eq!(code, 0, "pymcap-cli doctor {}:\n{text}", file.display());
    let lower = text.to_lowercase();
    assert!(
        !lower.contains("warning") && !lower.contains("error"),
        "pymcap-cli doctor {} reports warnings or errors:\n{text}",
        file.display()
    );
}

/// Every stream the recorder takes, through the Recorder, rotated once: Python decodes each
/// channel of each file to exactly the values recorded; doctor passes on both files.
#[test]
fn python_decodes_every_channel_of_a_recording() {
    let base = scratch("all-streams.mcap");
    let opts = RecorderOptions {
        rotate_duration_ns: Some(3_000 * MS),
        ..RecorderOptions::default()
    };
    let mut r = Recorder::create(&base, opts, WALL0).unwrap();
    r.add_text_metadata(metadata::CONFIG, "toml", "[imu]\nrate_hz = 200\n")
        .unwrap();
    let p = PublisherId(7);
    let mut imu: Vec<ImuIncrement> = (0..1000).map(|i| distinct(i, 5 * MS)).collect();
    imu[3].dv_m_per_s[1] = f64::NAN;
    imu[4].dtheta_rad[0] = f64::NEG_INFINITY;
    let ldv: Vec<LdvDoppler> = (0..500).map(|i| distinct(i, 10 * MS)).collect();
    let gps: Vec<GpsFix> = (0..5).map(|i| distinct(i, 1_000 * MS)).collect();
    let truth: Vec<TruthState> = (0..1000).map(|i| distinct(i, 5 * MS)).collect();
    let align: Vec<AlignmentSolution> = (0..3).map(|i| distinct(i, 1_500 * MS)).collect();
    let mut nav: Vec<NavSolution> = (0..1000).map(|i| distinct(i, 5 * MS)).collect();
    for n in &mut nav {
        // Plausible geodetic values, so the derived Foxglove channels are written.
        n.lat_rad = 0.5 + n.lat_rad * 1e-7;
        n.lon_rad = 2.0 + n.lon_rad * 1e-7;
        n.q_nb = [1.0, 0.0, 0.0, 0.0];
    }
    let status: Vec<FilterStatus> = (0..500).map(|i| distinct(i, 10 * MS)).collect();
    let heartbeat: Vec<Heartbeat> = (0..5).map(|i| distinct(i, 1_000 * MS)).collect();
    let wall = |t: u64| WALL0 + t + 250_000;
    for i in 0..1000usize {
        let t = imu[i].t_ns;
        r.record(p, &imu[i], wall(t)).unwrap();
        r.record(p, &truth[i], wall(t)).unwrap();
        r.record(p, &nav[i], wall(t)).unwrap();
        if i % 2 == 0 {
            r.record(PublisherId(8), &ldv[i / 2], wall(t)).unwrap();
            r.record(p, &status[i / 2], wall(t)).unwrap();
        }
        if i % 300 == 0 && i / 300 < 3 {
            r.record(p, &align[i / 300], wall(t)).unwrap();
        }
        if i % 200 == 0 {
            r.record(p, &gps[i / 200], wall(t)).unwrap();
            r.record(PublisherId(9), &heartbeat[i / 200], wall(t))
                .unwrap();
        }
    }
    r.event(LogLevel::Error, "navfilter", "filter diverged")
        .unwrap();
    // A lost sample: LDV seq 500 and 501 never arrive.
    let late: LdvDoppler = distinct(502, 10 * MS);
    r.record(PublisherId(8), &late, wall(late.t_ns)).unwrap();
    let summary = r.finish().unwrap();
    assert_eq!(summary.files.len(), 2);
    assert_eq!(summary.stats.gaps, 1);

    // Split what was written by file, as our own reader sees it (the rotation point is the
    // recorder's business); then Python must agree with it and with the written values.
    let ours: Vec<Recording> = summary.files.iter().map(|f| read_all(f).unwrap()).collect();
    let n_imu0 = ours[0].imu.len();
    // The recorder's calendar is its options' (a set's recorder gets the set's epoch).
    let origin = RecorderOptions::default().writer.time_origin_unix_ns;
    assert!(ours.iter().all(|r| r.time_origin_unix_ns() == origin));
    // NaN != NaN, so compare written and read samples through their JSON view.
    let same = |a: &[ImuIncrement], b: &[ImuIncrement]| {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_json() == y.to_json())
    };
    let mut gaps_seen = 0;
    for (k, file) in summary.files.iter().enumerate() {
        assert!(ours[k].is_intact());
        doctor_passes(file);
        let py = python_decode(file);
        assert_eq!(py["unfinished"], false);
        assert_eq!(py["error"], Value::Null);
        let (a, b) = (ours[k].imu.len(), ours[k].nav.len());
        let off = if k == 0 { 0 } else { n_imu0 };
        assert!(
            same(&imu[off..off + a], &ours[k].imu),
            "file {k}: IMU differs"
        );
        assert_channel(&py, &ours[k].imu, origin);
        assert_channel(&py, &ours[k].truth, origin);
        assert_channel(&py, &ours[k].nav, origin);
        assert!(nav[off..off + b] == ours[k].nav, "file {k}: nav differs");
        assert_channel(&py, &ours[k].ldv, origin);
        assert_channel(&py, &ours[k].gps, origin);
        assert_channel(&py, &ours[k].align, origin);
        assert_channel(&py, &ours[k].filter_status, origin);
        assert_channel(&py, &ours[k].heartbeat, origin);

        // The derived Foxglove channels: first message equals what the library derives.
        let fixes = messages(&py, topics::LOCATION_FIX);
        let poses = messages(&py, topics::POSE);
        assert_eq!(fixes.len() as u64, ours[k].stats.location_fixes);
        assert_eq!(poses.len(), fixes.len());
        assert!(!poses.is_empty());
        // Their timestamps are on the file's calendar, like the message times.
        let n0 = &ours[k].nav[0];
        let on_calendar = FoxgloveTime::from_ns(origin + n0.t_ns);
        let fix = LocationFix {
            timestamp: on_calendar,
            ..LocationFix::from_nav(n0).unwrap()
        };
        assert_eq!(fixes[0]["data"], serde_json::to_value(&fix).unwrap());
        // The pose frame is the drive's, not the file's: centred on the first solution of
        // the first file, in every rotated file.
        let d0 = &ours[0].nav[0];
        let pose = PoseInFrame {
            timestamp: on_calendar,
            ..PoseInFrame::from_nav(n0, [d0.lat_rad, d0.lon_rad, d0.height_m]).unwrap()
        };
        assert_eq!(poses[0]["data"], serde_json::to_value(&pose).unwrap());
        assert_eq!(
            py["channels"][topics::POSE]["schema"],
            "foxglove.PoseInFrame"
        );
        assert_eq!(
            py["channels"][topics::LOCATION_FIX]["schema"],
            "foxglove.LocationFix"
        );
        for g in messages(&py, topics::SEQUENCE_GAP) {
            let want = GapEvent {
                topic: topics::LDV.into(),
                publisher: PublisherId(8).to_string(),
                from_seq: 500,
                to_seq: 501,
                t_ns: late.t_ns,
            };
            assert_eq!(g["data"], serde_json::to_value(&want).unwrap());
            gaps_seen += 1;
        }
    }
    assert_eq!(gaps_seen, 1);
    let logs_seen: usize = summary
        .files
        .iter()
        .zip(&ours)
        .map(|(file, rec)| {
            let py = python_decode(file);
            let lines = messages(&py, topics::LOG);
            assert_eq!(lines.len(), rec.logs.len());
            for (m, l) in lines.iter().zip(&rec.logs) {
                let shown = LogEvent {
                    timestamp: FoxgloveTime::from_ns(origin + l.timestamp.to_ns()),
                    ..l.clone()
                };
                assert_eq!(m["data"], serde_json::to_value(&shown).unwrap());
                assert_eq!(m["log_time"], origin + l.timestamp.to_ns());
            }
            if !lines.is_empty() {
                assert_eq!(py["channels"][topics::LOG]["schema"], "foxglove.Log");
            }
            lines.len()
        })
        .sum();
    // Eight (stream, producer) pairs attached, one gap, one service event.
    assert_eq!(summary.stats.producers, 8);
    assert_eq!(logs_seen, 10);
    let last = ours
        .last()
        .unwrap()
        .logs
        .iter()
        .find(|l| l.level == 4)
        .unwrap();
    assert_eq!(
        (last.name.as_str(), last.message.as_str()),
        ("navfilter", "filter diverged")
    );
    // Everything written is in the two files.
    let total_imu: usize = ours.iter().map(|r| r.imu.len()).sum();
    assert_eq!(total_imu, imu.len());
    for f in &summary.files {
        std::fs::remove_file(f).ok();
    }
}

/// A simulator drive (the smoke scenario) written with the project writer: Python decodes the
/// same values as the project reader, on every sensor and truth channel.
#[test]
fn python_decodes_a_simulator_file() {
    let scn = ldvnav_sim::Scenario::load(repo_root().join("config/scenarios/smoke.toml")).unwrap();
    let mut sim = ldvnav_sim::Simulator::new(&scn, ldvnav_sim::SimOptions::default()).unwrap();
    let path = scratch("smoke.mcap");
    let mut w = Writer::create(&path, WriterOptions::default()).unwrap();
    // The first 60 s: every stream, including GPS fixes, at a fraction of the full drive.
    for s in sim.by_ref().take_while(|s| s.t_ns() < 60_000 * MS) {
        match &s {
            ldvnav_sim::SimSample::Truth(x) => w.write(x),
            ldvnav_sim::SimSample::Imu(x) => w.write(x),
            ldvnav_sim::SimSample::Ldv(x) => w.write(x),
            ldvnav_sim::SimSample::Gps(x) => w.write(x),
        }
        .unwrap();
    }
    w.finish().unwrap();
    let ours = read_all(&path).unwrap();
    assert!(ours.is_intact());
    assert!(ours.imu.len() > 10_000 && ours.gps.len() >= 50 && !ours.ldv.is_empty());
    let py = python_decode(&path);
    let origin = DEFAULT_TIME_ORIGIN_UNIX_NS;
    assert_eq!(ours.time_origin_unix_ns(), origin);
    assert_channel(&py, &ours.imu, origin);
    assert_channel(&py, &ours.ldv, origin);
    assert_channel(&py, &ours.gps, origin);
    assert_channel(&py, &ours.truth, origin);
    doctor_passes(&path);
    std::fs::remove_file(&path).ok();
}
