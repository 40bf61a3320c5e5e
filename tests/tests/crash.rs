//! A recorder process killed with SIGKILL mid-recording: the file keeps everything up to at most
//! one second before the kill — and so does the file cut at the recorder's last sync to the
//! disk, which is what a power loss leaves — reads back with the project reader and with Python's
//! `NonSeekingReader`, and `pymcap-cli recover` turns it into a file `doctor` accepts, still
//! within one second of the kill.
//!
//! The recording process is this test binary itself, re-run with [`CHILD_ENV`] set so that only
//! [`child_records_until_killed`] does anything: a real process, writing in real time with the
//! library's default settings, with nothing of the parent in it.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use ldvnav_record::*;
use ldvnav_samples::{GpsFix, Heartbeat, ImuIncrement, LdvDoppler, NavSolution};
use ldvnav_tests::{messages, pymcap, python_decode};

const CHILD_ENV: &str = "LDVNAV_CRASH_CHILD_OUT";
/// Set (to seconds) to make the child rotate its files that often.
const ROTATE_ENV: &str = "LDVNAV_CRASH_CHILD_ROTATE_S";
const MS: u64 = 1_000_000;
/// How long the child records before the kill: just before its 3.5 s flush (the recorder
/// flushes every 0.5 s), close to the worst case.
const RUN: Duration = Duration::from_millis(3_480);
/// LDV samples the child never sends, so the file must hold gap events for them.
const LDV_DROPPED: [u64; 3] = [40, 41, 150];

fn wall_now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .expect("clock after 1970")
        .as_nanos() as u64
}

fn imu(i: u64) -> ImuIncrement {
    let x = i as f64 * 1e-4;
    ImuIncrement {
        t_ns: i * 5 * MS,
        seq: i,
        interval_ns: 5 * MS,
        dtheta_rad: [x, -x, 0.5 * x],
        dv_m_per_s: [0.01 + x, 0.02, 0.049],
        status: 3,
        reserved: 0,
    }
}

fn nav(i: u64) -> NavSolution {
    NavSolution {
        t_ns: i * 5 * MS,
        seq: i,
        lat_rad: 0.5 + i as f64 * 1e-9,
        lon_rad: 2.0,
        height_m: 10.0,
        q_nb: [1.0, 0.0, 0.0, 0.0],
        ..NavSolution::default()
    }
}

fn ldv(k: u64) -> LdvDoppler {
    LdvDoppler {
        t_ns: k * 10 * MS,
        seq: k,
        doppler_fwd_hz: 1e6 + k as f64,
        doppler_bwd_hz: 1e6 - k as f64,
        status: 3,
        reserved: 0,
    }
}

/// The recording process: 200 Hz IMU + nav, 100 Hz LDV, 1 Hz GPS and heartbeat, paced by the
/// wall clock, until it is killed. Does nothing in a normal test run.
#[test]
fn child_records_until_killed() {
    let Some(out) = std::env::var_os(CHILD_ENV) else {
        return;
    };
    let start = Instant::now();
    let wall0 = wall_now_ns();
    let rotate_s: Option<u64> = std::env::var(ROTATE_ENV).ok().map(|v| v.parse().unwrap());
    let opts = RecorderOptions {
        rotate_duration_ns: rotate_s.map(|s| s * 1_000_000_000),
        // Not a multiple of the 0.5 s flush: the kill then finds data flushed after the last
        // sync (at 2.8 s; flushed to 3.3 s), which the power-loss cut drops.
        fsync_wall_interval_ns: Some(700 * MS),
        ..RecorderOptions::default()
    };
    let mut r = Recorder::create(&out, opts, wall0).unwrap();
    r.add_text_metadata(metadata::CONFIG, "toml", "crash = true\n")
        .unwrap();
    println!("started {wall0}");
    let mut syncs = 0;
    let (imu_pub, ldv_pub, gps_pub) = (PublisherId(1), PublisherId(2), PublisherId(3));
    for i in 0u64.. {
        let due = start + Duration::from_nanos(i * 5 * MS);
        if let Some(wait) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
        let wall = wall0 + start.elapsed().as_nanos() as u64;
        let t_rec = Instant::now();
        r.record(imu_pub, &imu(i), wall).unwrap();
        let rec_us = t_rec.elapsed().as_secs_f64() * 1e6;
        r.record(imu_pub, &nav(i), wall).unwrap();
        // What has been handed to the recorder, for the parent's loss measurement (stdout is
        // line-buffered: each line reaches the pipe at once).
        println!("recorded {}", imu(i).t_ns);
        if r.stats().syncs > syncs {
            syncs = r.stats().syncs;
            // What a power loss now would leave: the file up to this length, at least.
            let (_, len) = r.synced();
            println!("synced {len} {}", imu(i).t_ns);
            // The record call that synced: its time is the sync's cost.
            println!("sync_us {rec_us:.0}");
        }
        if i % 2 == 0 && !LDV_DROPPED.contains(&(i / 2)) {
            r.record(ldv_pub, &ldv(i / 2), wall).unwrap();
        }
        if i % 200 == 0 {
            let fix = GpsFix {
                t_ns: i * 5 * MS,
                seq: i / 200,
                lat_rad: 0.5,
                ..GpsFix::default()
            };
            r.record(gps_pub, &fix, wall).unwrap();
            let mut hb = Heartbeat {
                wall_ns: wall,
                seq: i / 200,
                ..Heartbeat::default()
            };
            hb.set_service_id("recorder-crash-child");
            r.record(PublisherId(4), &hb, wall).unwrap();
        }
    }
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ldvnav-crash-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d.join(name)
}

/// Seconds of sensor time missing at the end: the child had recorded samples up to
/// `produced_ns` when it was killed, the file ends with IMU time `last_t_ns`. (Measured on the
/// samples, not on the kill time, so a child running late on a loaded machine is not counted
/// as loss.)
fn loss_s(produced_ns: u64, last_t_ns: u64) -> f64 {
    produced_ns.saturating_sub(last_t_ns) as f64 * 1e-9
}

fn python_last_imu_t(decoded: &serde_json::Value) -> (usize, u64) {
    let m = messages(decoded, topics::IMU);
    let last = m.last().expect("python read IMU messages");
    (m.len(), last["data"]["t_ns"].as_u64().unwrap())
}

/// A running recording child and the reader of its lines.
struct Child {
    process: std::process::Child,
    lines: std::sync::mpsc::Receiver<String>,
    reader: std::thread::JoinHandle<()>,
    started_wall_ns: u64,
}

fn spawn_child(out: &Path, rotate_s: Option<u64>) -> Child {
    let mut cmd = Command::new(std::env::current_exe().unwrap());
    cmd.args(["--exact", "child_records_until_killed", "--nocapture"])
        .env(CHILD_ENV, out)
        .stdout(Stdio::piped());
    if let Some(s) = rotate_s {
        cmd.env(ROTATE_ENV, s.to_string());
    }
    let mut process = cmd.spawn().expect("spawn the recording child");
    // The child's lines, read on a thread so its pipe never fills: "started <wall ns>", then
    // "recorded <t_ns>" after each IMU sample it handed to the recorder.
    let stdout = BufReader::new(process.stdout.take().unwrap());
    let (tx, lines) = std::sync::mpsc::channel::<String>();
    let reader = std::thread::spawn(move || {
        for l in stdout.lines().map_while(Result::ok) {
            if tx.send(l).is_err() {
                break;
            }
        }
    });
    let started_wall_ns = loop {
        let l = lines
            .recv_timeout(Duration::from_secs(30))
            .expect("the child did not start");
        if let Some(ns) = l.trim().strip_prefix("started ") {
            break ns.parse::<u64>().unwrap();
        }
    };
    Child {
        process,
        lines,
        reader,
        started_wall_ns,
    }
}

/// SIGKILLs the child; returns the sensor time it had produced up to and its last sync point
/// (file length, IMU time recorded up to then).
fn kill(mut c: Child) -> (u64, Option<(u64, u64)>) {
    c.process.kill().unwrap(); // SIGKILL
    let killed_at = wall_now_ns();
    c.process.wait().unwrap();
    c.reader.join().unwrap();
    let lines: Vec<String> = c.lines.try_iter().collect();
    let handed_over = lines
        .iter()
        .filter_map(|l| l.trim().strip_prefix("recorded ")?.parse::<u64>().ok())
        .next_back()
        .expect("the child recorded samples");
    let mut sync_us: Vec<f64> = lines
        .iter()
        .filter_map(|l| l.trim().strip_prefix("sync_us ")?.parse().ok())
        .collect();
    sync_us.sort_by(f64::total_cmp);
    if let (Some(m), Some(w)) = (sync_us.get(sync_us.len() / 2), sync_us.last()) {
        eprintln!(
            "fsync every 0.7 s: {} syncs, median {m:.0} µs, worst {w:.0} µs per sync",
            sync_us.len()
        );
    }
    let synced = lines
        .iter()
        .filter_map(|l| {
            let (len, t) = l.trim().strip_prefix("synced ")?.split_once(' ')?;
            Some((len.parse().ok()?, t.parse().ok()?))
        })
        .next_back();
    // One more IMU period: a sample can be recorded and the process killed before its line.
    let produced = handed_over + 5 * MS;
    eprintln!(
        "child killed {:.3} s after its start, {:.3} s of samples handed to the recorder",
        (killed_at - c.started_wall_ns) as f64 * 1e-9,
        produced as f64 * 1e-9
    );
    (produced, synced)
}

/// One plain and one rotating (every second) recording process, killed at the same moment.
#[test]
fn sigkill_loses_at_most_one_second() {
    let out = scratch("killed.mcap");
    let rotated = scratch("rotated.mcap");
    let children = [spawn_child(&out, None), spawn_child(&rotated, Some(1))];
    std::thread::sleep(RUN);
    let [(plain, synced), (rot, _)] = children.map(kill);
    check_power_loss(&out, plain, synced.expect("the child synced its file"));
    check_plain(&out, plain);
    check_rotated(&rotated, rot);
}

/// A power loss drops what the kernel had not yet written back: the file cut at the recorder's
/// last sync point (its length then) still holds every sample recorded before that sync, loses
/// at most one second, and reads with the project reader and Python's `NonSeekingReader`.
fn check_power_loss(out: &Path, produced: u64, (len, synced_t): (u64, u64)) {
    let cut = scratch("power-loss.mcap");
    let bytes = std::fs::read(out).unwrap();
    assert!(
        len as usize <= bytes.len() && len > 0,
        "synced {len} of {}",
        bytes.len()
    );
    std::fs::write(&cut, &bytes[..len as usize]).unwrap();
    let rec = read_all(&cut).unwrap();
    for e in &rec.errors {
        assert!(matches!(e, ReadError::Truncated { .. }), "{e}");
    }
    let last = rec.imu.last().expect("IMU samples before the sync").t_ns;
    let loss = loss_s(produced, last);
    eprintln!(
        "power loss at the kill (file cut at its last sync, {len} of {} bytes): {} IMU samples \
         to t = {:.3} s, loss {loss:.3} s",
        bytes.len(),
        rec.imu.len(),
        last as f64 * 1e-9
    );
    assert!(
        last >= synced_t,
        "samples recorded before the sync are missing"
    );
    assert!(loss <= 1.0, "lost {loss:.3} s");
    assert_eq!(
        rec.imu,
        (0..rec.imu.len() as u64).map(imu).collect::<Vec<_>>()
    );
    let py = python_decode(&cut);
    assert_eq!(py["unfinished"], true, "{}", py["error"]);
    let (n_py, last_py) = python_last_imu_t(&py);
    assert_eq!((n_py, last_py), (rec.imu.len(), last));
    std::fs::remove_file(&cut).ok();
}

fn check_plain(out: &Path, produced: u64) {
    // The project reader: an unfinished file, every sample equal to what was sent, ≤ 1 s lost.
    let rec = read_all(out).unwrap();
    assert!(
        matches!(
            rec.end,
            Some(FileEnd::Unfinished { .. } | FileEnd::Damaged { .. })
        ),
        "{:?}",
        rec.end
    );
    for e in &rec.errors {
        assert!(matches!(e, ReadError::Truncated { .. }), "{e}");
    }
    let last = rec.imu.last().expect("IMU samples survived").t_ns;
    let loss = loss_s(produced, last);
    eprintln!(
        "project reader: {} IMU samples to t = {:.3} s, loss {loss:.3} s",
        rec.imu.len(),
        last as f64 * 1e-9
    );
    assert!(loss <= 1.0, "lost {loss:.3} s");
    assert_eq!(
        rec.imu,
        (0..rec.imu.len() as u64).map(imu).collect::<Vec<_>>()
    );
    assert!(rec.nav.iter().enumerate().all(|(i, n)| *n == nav(i as u64)));
    assert_eq!(rec.text_metadata(metadata::CONFIG), Some("crash = true\n"));
    let gaps: Vec<(u64, u64)> = rec.gaps.iter().map(|g| (g.from_seq, g.to_seq)).collect();
    assert_eq!(gaps, [(40, 41), (150, 150)]);
    assert!(rec.gaps.iter().all(|g| g.topic == topics::LDV));
    assert!(!rec.heartbeat.is_empty());

    // Python's NonSeekingReader reads the same messages up to the cut.
    let py = python_decode(out);
    assert_eq!(py["unfinished"], true, "{}", py["error"]);
    let (n_py, last_py) = python_last_imu_t(&py);
    assert_eq!(n_py, rec.imu.len());
    assert_eq!(last_py, last);
    assert_eq!(messages(&py, topics::SEQUENCE_GAP).len(), 2);

    // doctor rejects the killed file; recover repairs it and loses nothing more.
    let out_s = out.to_str().unwrap();
    let (code, text) = pymcap(&["doctor", out_s]);
    assert_ne!(code, 0, "doctor accepted a file without footer:\n{text}");
    let fixed = scratch("recovered.mcap");
    let (code, text) = pymcap(&["recover", out_s, "-o", fixed.to_str().unwrap(), "--force"]);
    assert!(code == 0 || code == 3, "recover exit {code}:\n{text}");
    check_recovered(&fixed, produced, rec.imu.len());
    for f in [out, &fixed] {
        std::fs::remove_file(f).ok();
    }
}

/// The rotating child: every file before the last is finished (doctor passes), the last is
/// unfinished; together they hold every sample up to ≤ 1 s before the kill, gaps included.
fn check_rotated(base: &Path, produced: u64) {
    let files = recording_files(base);
    assert!(files.len() >= 3, "{files:?}");
    let mut imu_all = Vec::new();
    let mut gaps = Vec::new();
    for (k, f) in files.iter().enumerate() {
        let rec = read_all(f).unwrap();
        let last = k + 1 == files.len();
        assert_eq!(rec.is_intact(), !last, "{}: {:?}", f.display(), rec.end);
        assert_eq!(rec.text_metadata(metadata::CONFIG), Some("crash = true\n"));
        if !last {
            let (code, text) = pymcap(&["doctor", f.to_str().unwrap()]);
            assert_eq!(code, 0, "doctor {}:\n{text}", f.display());
        }
        imu_all.extend(rec.imu);
        gaps.extend(rec.gaps.iter().map(|g| (g.from_seq, g.to_seq)));
    }
    let loss = loss_s(produced, imu_all.last().unwrap().t_ns);
    eprintln!(
        "rotating recorder: {} files, {} IMU samples, loss {loss:.3} s",
        files.len(),
        imu_all.len()
    );
    assert!(loss <= 1.0, "lost {loss:.3} s");
    assert_eq!(
        imu_all,
        (0..imu_all.len() as u64).map(imu).collect::<Vec<_>>()
    );
    assert_eq!(gaps, [(40, 41), (150, 150)]);
    let py = python_decode(files.last().unwrap());
    assert_eq!(py["unfinished"], true);
    for f in &files {
        std::fs::remove_file(f).ok();
    }
}

fn check_recovered(fixed: &Path, produced: u64, imu_count: usize) {
    let (code, text) = pymcap(&["doctor", fixed.to_str().unwrap()]);
    assert_eq!(code, 0, "doctor on the recovered file:\n{text}");
    let py = python_decode(fixed);
    assert_eq!(py["unfinished"], false);
    let (n, last) = python_last_imu_t(&py);
    assert_eq!(n, imu_count, "recover kept every IMU sample");
    let loss = loss_s(produced, last);
    eprintln!("after pymcap-cli recover: {n} IMU samples, loss {loss:.3} s");
    assert!(loss <= 1.0, "lost {loss:.3} s after recover");
    let ours = read_all(fixed).unwrap();
    assert!(ours.is_intact(), "{:?}", ours.errors);
    assert_eq!(ours.imu.len(), imu_count);
}
