//! The service set as real processes over iceoryx2, driven through the `ldvnav` binary.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

mod common;
use common::set::{Collector, TestSet};
use common::{adaptive_speed, bin, max_error_m, ok, root, smoke_offline_in, smoke_paths, tmp};

/// Raw message bytes per topic, in file order.
fn messages(path: &Path) -> BTreeMap<String, Vec<Vec<u8>>> {
    let bytes = std::fs::read(path).unwrap();
    let mut m: BTreeMap<String, Vec<Vec<u8>>> = BTreeMap::new();
    for msg in mcap::MessageStream::new(&bytes).unwrap() {
        let msg = msg.unwrap();
        m.entry(msg.channel.topic.clone())
            .or_default()
            .push(msg.data.into_owned());
    }
    m
}

/// The navigation outputs of two runs (`messages` of their files) are the same bytes, message
/// for message; a topic absent from both (no alignment in mode gnss-ins) is the same too.
fn assert_same_outputs(
    a: &BTreeMap<String, Vec<Vec<u8>>>,
    b: &BTreeMap<String, Vec<Vec<u8>>>,
    mode: &str,
) {
    let empty = Vec::new();
    for topic in ["/nav/solution", "/nav/filter_status", "/align/solution"] {
        let (x, y) = (
            a.get(topic).unwrap_or(&empty),
            b.get(topic).unwrap_or(&empty),
        );
        assert_eq!(x.len(), y.len(), "{mode} {topic}: message count");
        if let Some(i) = (0..x.len()).find(|&i| x[i] != y[i]) {
            panic!("{mode} {topic}: message {i} differs");
        }
    }
}

/// `ldvnav run` of `rec` in `mode` offline and with `--services` (and `--sensors` when given);
/// the two output files, in `d`.
fn run_offline_and_services(
    d: &Path,
    rec: &Path,
    mode: &str,
    sensors: Option<&Path>,
) -> (std::path::PathBuf, std::path::PathBuf) {
    let off = d.join(format!("offline-{mode}.mcap"));
    let svc = d.join(format!("services-{mode}.mcap"));
    for (out, services) in [(&off, false), (&svc, true)] {
        let mut c = Command::new(bin());
        c.args(["run", "--mode", mode, "--input"])
            .arg(rec)
            .arg("--out")
            .arg(out);
        if let Some(s) = sensors {
            c.arg("--sensors").arg(s);
        }
        if services {
            c.arg("--services");
        }
        ok(&mut c);
    }
    (off, svc)
}

/// `ldvnav run --services` replays a recording through imu-acq, ldv-acq, align and navfilter
/// (lossless, as fast as possible) and publishes exactly what the offline runner computes: on
/// the first 40 minutes of the replica drive (parked, 300 s of alignment while driving, then
/// over 21 minutes navigating) every
/// navigation solution, filter status and alignment payload is identical byte for byte.
#[test]
fn services_replay_is_byte_identical_to_offline() {
    let d = tmp("determinism");
    let rec = d.join("excerpt.mcap");
    ok(Command::new(bin())
        .args(["sim", "--duration-s", "2400", "--scenario"])
        .arg(root().join("config/scenarios/paper-2018.toml"))
        .arg("--out")
        .arg(&rec));
    // Every filter: the 2-D velocity filter with the LDV installation states (no calibration
    // file), the paper's 15-state one (the sheet saying `never`), and the beam-level one
    // (which re-navigates the alignment window at the hand-over).
    let paper = d.join("paper-filter.toml");
    let sheet = std::fs::read_to_string(root().join("config/sensors/paper-2018.toml")).unwrap();
    let line = "ldv_installation_states = \"uncalibrated\"";
    assert!(sheet.contains(line));
    std::fs::write(
        &paper,
        sheet.replace(line, "ldv_installation_states = \"never\""),
    )
    .unwrap();
    for (mode, sensors) in [
        ("ldv2d", None),
        ("ldv2d", Some(paper.as_path())),
        ("ldv-beam", None),
    ] {
        let (off, svc) = run_offline_and_services(&d, &rec, mode, sensors);
        let (a, b) = (messages(&off), messages(&svc));
        let nav = &a["/nav/solution"];
        // 21 minutes at 200 Hz after the hand-over.
        assert!(nav.len() > 21 * 60 * 200, "{mode}: {} solutions", nav.len());
        assert_same_outputs(&a, &b, mode);
    }
    std::fs::remove_dir_all(&d).ok();
}

/// The same on an LDV with a clock of its own (97 Hz, +50 ppm, 3.3 ms phase, 0.1 ms jitter,
/// 2 ms latency; the sheet told the latency): samples held for the latency and applied inside
/// IMU intervals take the same steps in the services as offline, on the smoke drive.
#[test]
fn services_replay_of_an_ldv_on_its_own_clock_is_byte_identical() {
    let d = tmp("determinism-async");
    let rec = d.join("async.mcap");
    let (scn, sensors) = smoke_paths();
    ok(Command::new(bin())
        .args(["sim", "--scenario", &scn, "--out"])
        .arg(&rec)
        .args([
            "--ldv-rate-hz",
            "97",
            "--ldv-clock-offset-s",
            "0.0033",
            "--ldv-clock-drift-ppm",
            "50",
            "--ldv-clock-jitter-s",
            "0.0001",
            "--ldv-latency-s",
            "0.002",
        ]));
    let sheet = d.join("sensors.toml");
    let text = std::fs::read_to_string(&sensors).unwrap();
    assert!(text.contains("rate_hz = 100.0\nnoise_fwd_pct"));
    std::fs::write(
        &sheet,
        text.replace(
            "rate_hz = 100.0\nnoise_fwd_pct",
            "rate_hz = 97.0\nlatency_s = 0.002\nnoise_fwd_pct",
        ),
    )
    .unwrap();
    for mode in ["ldv2d", "ldv-beam"] {
        let (off, svc) = run_offline_and_services(&d, &rec, mode, Some(&sheet));
        let (a, b) = (messages(&off), messages(&svc));
        // Most of the 4-minute drive after the 60 s window, at 200 Hz.
        assert!(a["/nav/solution"].len() > 120 * 200, "{mode}");
        assert_same_outputs(&a, &b, mode);
    }
    std::fs::remove_dir_all(&d).ok();
}

/// GNSS through the service set: `run --services` starts a gps-acq replaying the fixes, the
/// navfilter takes the GNSS stream from the stream table into its merge, and the solution is
/// the offline one byte for byte — in mode `ldv-gnss` (the beam filter with GNSS aiding, after
/// the LDV alignment) and `gnss-ins` (no align service, no LDV). The solutions must carry the
/// GNSS_AIDING flag: the fixes were fused, not dropped on the way.
#[test]
fn services_replay_with_gnss_is_byte_identical_to_offline() {
    let d = tmp("determinism-gnss");
    let rec = d.join("smoke.mcap");
    let (scn, sensors) = smoke_paths();
    ok(Command::new(bin())
        .args(["sim", "--scenario", &scn, "--out"])
        .arg(&rec));
    for mode in ["ldv-gnss", "gnss-ins"] {
        let (off, svc) = run_offline_and_services(&d, &rec, mode, Some(Path::new(&sensors)));
        let (a, b) = (messages(&off), messages(&svc));
        let nav = &a["/nav/solution"];
        assert!(nav.len() > 120 * 200, "{mode}: {} solutions", nav.len());
        let aided = ldvnav_record::read_all(&svc)
            .unwrap()
            .nav
            .iter()
            .filter(|n| n.health & ldvnav_samples::nav_health::GNSS_AIDING != 0)
            .count();
        assert!(
            aided > nav.len() / 2,
            "{mode}: {aided} GNSS-aided solutions"
        );
        assert_same_outputs(&a, &b, mode);
    }
    // The MEMS sheet starts ldv-gnss from the GNSS track (`align.solver = "gnss-track"`): the
    // align service then takes the GPS stream instead of the LDV, and its hand-over is
    // triggered by a fix.
    let dm = d.join("mems");
    std::fs::create_dir_all(&dm).unwrap();
    let mems = root().join("config/sensors/mems.toml");
    let (off, svc) = run_offline_and_services(&dm, &rec, "ldv-gnss", Some(&mems));
    let (a, b) = (messages(&off), messages(&svc));
    assert!(
        a["/nav/solution"].len() > 120 * 200,
        "MEMS sheet: too few solutions"
    );
    let align = ldvnav_record::read_all(&svc).unwrap().align;
    let complete: Vec<_> = align
        .iter()
        .filter(|x| x.phase == ldvnav_samples::align_phase::COMPLETE)
        .collect();
    assert_eq!(complete.len(), 1, "MEMS sheet: one hand-over");
    assert_eq!(
        complete[0].trigger_stream,
        ldvnav_samples::stream_rank::GPS,
        "MEMS sheet: the hand-over comes from a GNSS fix"
    );
    assert_same_outputs(&a, &b, "ldv-gnss, MEMS sheet");
    std::fs::remove_dir_all(&d).ok();
}

/// Truth and the offline (in-process) solution of the smoke drive.
fn smoke_offline() -> (
    Vec<ldvnav_samples::TruthState>,
    Vec<ldvnav_samples::NavSolution>,
) {
    smoke_offline_in(ldvnav_fusion::Mode::Ldv2d)
}

/// Declares the consumers (navfilter, align) of the smoke drive in mode ldv2d.
fn start_consumers(set: &mut TestSet) {
    start_consumers_with(set, "ldv2d", &[]);
}

fn start_consumers_with(set: &mut TestSet, mode: &str, navfilter_args: &[&str]) {
    let (scn, sensors) = smoke_paths();
    for s in CONSUMERS {
        let mut a = vec!["--sensors", &sensors, "--scenario", &scn, "--mode", mode];
        if s == "navfilter" {
            a.extend_from_slice(navfilter_args);
        }
        set.spawn(s, s, &a);
    }
}

const CONSUMERS: [&str; 2] = ["navfilter", "align"];

/// Starts the declared set and waits until the consumers are ready (the producers follow
/// them: the supervisor's barrier).
fn start(set: &mut TestSet, col: &mut Collector) {
    set.start();
    assert!(
        col.collect_until(Duration::from_secs(60), |c| c.ready(&CONSUMERS)),
        "consumers not ready: {:?}",
        col.last_beat.keys().collect::<Vec<_>>()
    );
}

/// The speed of the live sets here: up to 20× real time, less on a loaded machine (a set that
/// cannot keep up drops samples, which is another test), chosen once per test binary.
fn live_speed() -> u32 {
    static SPEED: std::sync::OnceLock<u32> = std::sync::OnceLock::new();
    *SPEED.get_or_init(|| adaptive_speed(20, 4))
}

/// A wall-time limit for what takes `secs` at 20× real time, at [`live_speed`]: it only catches
/// a set that stopped, so it is generous.
fn at_speed(secs: u64) -> Duration {
    Duration::from_secs(10 + secs * 20 / live_speed() as u64)
}

fn start_producer(set: &mut TestSet, service: &str) {
    let (scn, _) = smoke_paths();
    let speed = live_speed().to_string();
    set.spawn_after(
        service,
        service,
        &["--source", "sim", "--scenario", &scn, "--speed", &speed],
        &CONSUMERS,
    );
}

fn stop(set: &mut TestSet, ids: &[&str]) {
    for id in ids {
        set.signal(id, libc::SIGTERM);
    }
    for id in ids {
        assert_eq!(
            set.wait(id, Duration::from_secs(10)),
            Some(0),
            "{id}: exit code after SIGTERM"
        );
    }
}

/// The set live on the simulator (20x real time): every stage a separate process, producers
/// never blocked. The navigation solution tracks the offline run's: its maximum horizontal
/// error against the truth stays within the offline one's (+2 %: a live run may lose a
/// sample to scheduling, and must say so in its counters).
#[test]
fn live_run_stays_within_the_offline_error() {
    let (truth, offline) = smoke_offline();
    let mut set = TestSet::new("live", "live");
    let mut col = Collector::new(&set);
    start_consumers(&mut set);
    start_producer(&mut set, "imu-acq");
    start_producer(&mut set, "ldv-acq");
    start(&mut set, &mut col);
    let done = col.collect_until(at_speed(60), |c| {
        c.navs
            .last()
            .is_some_and(|n| n.t_ns >= offline.last().unwrap().t_ns)
    });
    assert!(
        done,
        "live run did not reach the end: {} solutions",
        col.navs.len()
    );
    stop(&mut set, &["navfilter", "align"]);
    let (e_off, e_live) = (
        max_error_m(&truth, &offline),
        max_error_m(&truth, &col.navs),
    );
    println!(
        "max horizontal error: offline {e_off:.3} m, live {e_live:.3} m, {} / {} solutions",
        col.navs.len(),
        offline.len()
    );
    assert!(col.navs.len() as f64 > 0.99 * offline.len() as f64);
    // The reference itself: the offline 2-D run of this drive and seed is deterministic,
    // 18.20 m (printed above; the 60 s window's dead reckoning and heading error over the
    // 1.5 km drive, ≈ 1.4° 1σ; 44.33 m before the uncalibrated 2-D filter estimated the LDV's
    // scale and mounting, 33.74 m before the smoke sheet named the IMU triad's errors:
    // RESULTS.md); 25 m leaves room for retuning, and the ratio below then bounds the live
    // run too.
    assert!(e_off < 25.0, "offline max error {e_off} m");
    assert!(
        e_live <= 1.02 * e_off + 0.05,
        "live {e_live} m vs offline {e_off} m"
    );
}

/// GNSS in the live set: a gps-acq beside the IMU and LDV producers, the consumers in mode
/// `ldv-gnss`. The navigation filter takes the fixes from the bus as they come (1 Hz), so the
/// solutions carry GNSS_AIDING, and the error stays within the offline ldv-gnss run's (+2 %, as
/// for the set without GNSS).
#[test]
fn live_gnss_set_fuses_the_fixes() {
    let (scn, sensors) = smoke_paths();
    let sc = ldvnav_sim::Scenario::load(&scn).unwrap();
    let sheet = ldvnav_fusion::config::SensorFile::load(Path::new(&sensors)).unwrap();
    let (mut truth, mut imu, mut ldv, mut gps) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for s in ldvnav_sim::Simulator::new(&sc, ldvnav_sim::SimOptions::default()).unwrap() {
        match s {
            ldvnav_sim::SimSample::Truth(t) => truth.push(t),
            ldvnav_sim::SimSample::Imu(i) => imu.push(i),
            ldvnav_sim::SimSample::Ldv(l) => ldv.push(l),
            ldvnav_sim::SimSample::Gps(g) => gps.push(g),
        }
    }
    let cfg = sheet.to_config(
        ldvnav_fusion::Mode::LdvGnss,
        sc.start.pos,
        &Default::default(),
    );
    let mut f = ldvnav_fusion::Fusion::new(cfg).unwrap();
    let mut offline = Vec::new();
    ldvnav_fusion::run_streams_gps_until(&mut f, &imu, &ldv, &gps, |o| {
        offline.extend_from_slice(&o.nav);
        true
    });
    let mut set = TestSet::new("livegnss", "live");
    let mut col = Collector::new(&set);
    start_consumers_with(&mut set, "ldv-gnss", &[]);
    for p in ["imu-acq", "ldv-acq", "gps-acq"] {
        start_producer(&mut set, p);
    }
    start(&mut set, &mut col);
    let end = offline.last().unwrap().t_ns;
    assert!(
        col.collect_until(at_speed(60), |c| c
            .navs
            .last()
            .is_some_and(|n| n.t_ns >= end)),
        "live run did not reach the end: {} solutions",
        col.navs.len()
    );
    stop(&mut set, &["navfilter", "align"]);
    let aided = |v: &[ldvnav_samples::NavSolution]| {
        v.iter()
            .filter(|n| n.health & ldvnav_samples::nav_health::GNSS_AIDING != 0)
            .count()
    };
    let (e_off, e_live) = (
        max_error_m(&truth, &offline),
        max_error_m(&truth, &col.navs),
    );
    println!(
        "ldv-gnss: max horizontal error offline {e_off:.3} m, live {e_live:.3} m; GNSS-aided \
         solutions {} / {} live, {} / {} offline",
        aided(&col.navs),
        col.navs.len(),
        aided(&offline),
        offline.len()
    );
    assert!(aided(&offline) > offline.len() / 2);
    assert!(
        aided(&col.navs) as f64 > 0.95 * aided(&offline) as f64,
        "live: {} GNSS-aided solutions",
        aided(&col.navs)
    );
    assert!(
        e_live <= 1.02 * e_off + 0.05,
        "live {e_live} m vs offline {e_off} m"
    );
}

/// kill -9 of the LDV producer mid-drive, restarted by hand 0.4 s later (8 s of sensor time at
/// 20x): the consumers keep running, navigation coasts on the SINS through the gap, the new
/// producer (a new publisher, its sequence restarting) is picked up with no action on their
/// side, and LDV updates resume.
#[test]
fn producer_killed_and_restarted_while_consumers_run() {
    let (truth, offline) = smoke_offline();
    let mut set = TestSet::new("restart", "live");
    let mut col = Collector::new(&set);
    start_consumers(&mut set);
    start_producer(&mut set, "imu-acq");
    start_producer(&mut set, "ldv-acq");
    start(&mut set, &mut col);
    // Navigating for 10 s of sensor time.
    assert!(col.collect_until(at_speed(30), |c| c.statuses.len() > 1000));
    set.signal("ldv-acq", libc::SIGKILL);
    // Killed by a signal: no exit code.
    assert_eq!(set.wait("ldv-acq", Duration::from_secs(5)), None);
    let t_kill = col.statuses.last().unwrap().t_ns;
    // 8 s of sensor time without LDV (0.4 s of wall time at 20x).
    col.collect_for(Duration::from_secs_f64(8.0 / live_speed() as f64));
    assert!(set.is_running("navfilter") && set.is_running("align"));
    let n_before = col.statuses.len();
    start_producer(&mut set, "ldv-acq");
    let end = offline.last().unwrap().t_ns;
    assert!(col.collect_until(at_speed(60), |c| {
        c.navs.last().is_some_and(|n| n.t_ns >= end)
    }));
    stop(&mut set, &["navfilter", "align"]);
    let after: Vec<_> = col.statuses[n_before..].iter().collect();
    assert!(!after.is_empty(), "no LDV update after the restart");
    let gap_s = (after[0].t_ns - t_kill) as f64 * 1e-9;
    let e = max_error_m(&truth, &col.navs);
    println!(
        "LDV outage {gap_s:.1} s of sensor time; {} updates after it; max error {e:.2} m (offline {:.2} m)",
        after.len(),
        max_error_m(&truth, &offline)
    );
    assert!(gap_s > 2.0 && gap_s < 30.0, "outage {gap_s} s");
    // Navigation continued through the outage: solutions at the IMU rate without a hole.
    let worst_hole = col
        .navs
        .windows(2)
        .map(|w| w[1].t_ns - w[0].t_ns)
        .max()
        .unwrap();
    assert!(
        worst_hole < 50_000_000,
        "hole of {worst_hole} ns in the navigation solution"
    );
    assert!(e < 5.0 * max_error_m(&truth, &offline) + 5.0, "error {e} m");
}

/// Two replay sets in different domains at the same time: neither sees the other's samples,
/// and both produce exactly the offline result.
#[test]
fn two_domains_side_by_side() {
    let d = tmp("domains");
    let rec = d.join("smoke.mcap");
    let (scn, sensors) = smoke_paths();
    ok(Command::new(bin())
        .args(["sim", "--scenario", &scn])
        .arg("--out")
        .arg(&rec));
    let run = |out: &Path, services: bool| {
        let mut c = Command::new(bin());
        c.args(["run", "--mode", "ldv2d", "--sensors", &sensors, "--input"])
            .arg(&rec)
            .arg("--out")
            .arg(out);
        if services {
            c.arg("--services");
        }
        c
    };
    ok(&mut run(&d.join("offline.mcap"), false));
    let mut a = run(&d.join("a.mcap"), true).spawn().unwrap();
    let mut b = run(&d.join("b.mcap"), true).spawn().unwrap();
    assert!(a.wait().unwrap().success() && b.wait().unwrap().success());
    let reference = messages(&d.join("offline.mcap"));
    for f in ["a.mcap", "b.mcap"] {
        let m = messages(&d.join(f));
        for topic in ["/nav/solution", "/nav/filter_status", "/align/solution"] {
            assert!(
                m[topic] == reference[topic],
                "{f}: {topic} differs from the offline run"
            );
        }
    }
    std::fs::remove_dir_all(&d).ok();
}

/// Bad input on the bus — NaN, time going backwards, a sequence gap, a second (unknown)
/// producer — is counted and reported in the heartbeats, never a panic; the services stop
/// cleanly afterwards.
#[test]
fn bad_input_on_the_bus_is_counted_not_fatal() {
    use ldvnav_bus::catalogue::{Imu, Ldv};
    use ldvnav_samples::{ImuIncrement, LdvDoppler, imu_status, ldv_status};
    let mut set = TestSet::new("badin", "live");
    let mut col = Collector::new(&set);
    start_consumers(&mut set);
    start(&mut set, &mut col);
    let mut imu = ldvnav_bus::Pub::<Imu>::new(&col.bus).unwrap();
    let mut ldv = ldvnav_bus::Pub::<Ldv>::new(&col.bus).unwrap();
    let good = |k: u64| ImuIncrement {
        t_ns: k * 5_000_000,
        seq: k,
        interval_ns: 5_000_000,
        dtheta_rad: [0.0, 0.0, 3.6e-7],
        dv_m_per_s: [0.0, 0.0, 0.049],
        status: imu_status::GYRO_VALID | imu_status::ACCEL_VALID,
        reserved: 0,
    };
    let mut sent_bad = 0;
    for k in 1..=400u64 {
        let mut s = good(k);
        if k == 100 {
            s.dtheta_rad[0] = f64::NAN;
            sent_bad += 1;
        }
        if k == 200 {
            s.t_ns = 10_000_000; // backwards
            sent_bad += 1;
        }
        if (250..260).contains(&k) {
            continue; // a gap of 10 in the sequence
        }
        imu.send(&s).unwrap();
        if k % 2 == 0 {
            let l = LdvDoppler {
                t_ns: k * 5_000_000,
                seq: k / 2,
                doppler_fwd_hz: if k == 300 { f64::INFINITY } else { 0.0 },
                doppler_bwd_hz: 0.0,
                status: if k == 300 { ldv_status::BOTH_VALID } else { 0 },
                reserved: 0,
            };
            sent_bad += usize::from(k == 300);
            ldv.send(&l).unwrap();
        }
        std::thread::sleep(Duration::from_micros(200));
    }
    // An unknown second producer replaying old IMU times.
    let mut rogue = ldvnav_bus::Pub::<Imu>::new(&col.bus).unwrap();
    for k in 1..=5u64 {
        rogue.send(&good(k)).unwrap();
    }
    let counted = col.collect_until(Duration::from_secs(5), |c| {
        c.last_beat
            .get("align")
            .is_some_and(|b| b.rejected_in >= sent_bad as u64 + 5 && b.lost >= 10)
    });
    let b = col.last_beat["align"];
    assert!(
        counted,
        "align heartbeat: rejected {} lost {} (sent {sent_bad} bad + 5 rogue)",
        b.rejected_in, b.lost
    );
    assert!(set.is_running("navfilter") && set.is_running("align"));
    drop((imu, ldv, rogue));
    stop(&mut set, &["navfilter", "align"]);
}

/// A recorder attached to a running set records every stream from that moment on, without a
/// gap, and finishes its file on SIGTERM (summary and indexes: the file reads back intact).
#[test]
fn recorder_attaches_to_a_running_set_and_finishes_on_sigterm() {
    let d = tmp("recorder");
    let out = d.join("attached.mcap");
    let mut set = TestSet::new("rec", "live");
    let mut col = Collector::new(&set);
    start_consumers(&mut set);
    start_producer(&mut set, "imu-acq");
    start_producer(&mut set, "ldv-acq");
    start(&mut set, &mut col);
    assert!(col.collect_until(at_speed(30), |c| c.statuses.len() > 200));
    set.attach("recorder", "recorder", &["--out", out.to_str().unwrap()]);
    assert!(col.collect_until(Duration::from_secs(10), |c| c.ready(&["recorder"])));
    // 30 s of sensor time (1.5 s of wall time at 20x).
    col.collect_for(Duration::from_secs_f64(30.0 / live_speed() as f64));
    stop(&mut set, &["recorder"]);
    let rec = ldvnav_record::read_all(&out).unwrap();
    assert!(rec.is_intact(), "{:?} {:?}", rec.end, rec.errors);
    for (what, n) in [
        ("imu", rec.imu.len()),
        ("ldv", rec.ldv.len()),
        ("nav", rec.nav.len()),
        ("filter status", rec.filter_status.len()),
        ("heartbeat", rec.heartbeat.len()),
    ] {
        assert!(n > 0, "no {what} recorded");
    }
    assert!(rec.gaps.is_empty(), "gaps: {:?}", rec.gaps);
    // 30 s of sensor time: at 200 Hz, some 6000 increments, consecutive.
    assert!(rec.imu.len() > 3000, "{} IMU samples", rec.imu.len());
    assert!(rec.imu.windows(2).all(|w| w[1].seq == w[0].seq + 1));
    stop(&mut set, &["navfilter", "align"]);
    std::fs::remove_dir_all(&d).ok();
}

/// A navigation filter killed with -9 and restarted resumes from its last snapshot (state and
/// full covariance, written every second of sensor time) instead of realigning: the solution
/// carries on from where it was, and the error over the whole drive stays near the offline
/// one. (Restarting from the alignment hand-over instead would put the vehicle back where
/// the alignment ended: errors of kilometres.)
#[test]
fn navfilter_restart_resumes_from_its_snapshot() {
    for mode in ["ldv2d", "ldv-beam"] {
        resume_after_kill_9(mode);
    }
}

fn resume_after_kill_9(mode: &str) {
    let m = if mode == "ldv2d" {
        ldvnav_fusion::Mode::Ldv2d
    } else {
        ldvnav_fusion::Mode::LdvBeam
    };
    let (truth, offline) = smoke_offline_in(m);
    let d = tmp(&format!("resume-{mode}"));
    let snap = d.join("navfilter.snapshot.json");
    let snap_s = snap.to_str().unwrap().to_string();
    let mut set = TestSet::new("resume", "live");
    let mut col = Collector::new(&set);
    start_consumers_with(&mut set, mode, &["--resume-file", &snap_s]);
    start_producer(&mut set, "imu-acq");
    start_producer(&mut set, "ldv-acq");
    start(&mut set, &mut col);
    // Killed while navigating, past its first snapshots (the hand-over is at 91 s).
    assert!(col.collect_until(at_speed(30), |c| {
        c.navs.last().is_some_and(|n| n.t_ns >= 110_000_000_000)
    }));
    set.signal("navfilter", libc::SIGKILL);
    assert_eq!(set.wait("navfilter", Duration::from_secs(5)), None);
    let t_kill = col.navs.last().unwrap().t_ns;
    let n_before = col.navs.len();
    let (scn, sensors) = smoke_paths();
    set.spawn(
        "navfilter",
        "navfilter",
        &[
            "--sensors",
            &sensors,
            "--scenario",
            &scn,
            "--mode",
            mode,
            "--resume-file",
            &snap_s,
        ],
    );
    let end = offline.last().unwrap().t_ns;
    assert!(col.collect_until(at_speed(60), |c| {
        c.navs.last().is_some_and(|n| n.t_ns >= end)
    }));
    stop(&mut set, &["navfilter", "align"]);
    let first_after = &col.navs[n_before];
    // The restarted filter resumes from its last snapshot (up to 1 s before the kill) and
    // re-navigates the IMU history it finds, so its first solutions may overlap the old ones.
    let outage_s = first_after.t_ns.saturating_sub(t_kill) as f64 * 1e-9;
    let (e_off, e) = (
        max_error_m(&truth, &offline),
        max_error_m(&truth, &col.navs),
    );
    let e_after = max_error_m(&truth, &col.navs[n_before..]);
    let resumed = col.navs[n_before..]
        .iter()
        .any(|n| n.health & ldvnav_samples::nav_health::RESUMED != 0);
    println!(
        "{mode}: navfilter outage {outage_s:.2} s of sensor time; max error {e:.2} m (after the restart {e_after:.2} m), offline {e_off:.2} m"
    );
    assert!(outage_s < 5.0, "{mode}: outage {outage_s} s");
    assert!(resumed, "{mode}: no solution flagged RESUMED");
    assert!(
        e < 2.0 * e_off + 5.0,
        "max error {e} m vs offline {e_off} m"
    );
    std::fs::remove_dir_all(&d).ok();
}
