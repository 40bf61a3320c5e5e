//! The live view: a set (producers, align, navfilter, viz) on the simulator, and a real
//! WebSocket viewer speaking the Foxglove protocol (tests/python/foxglove_client.py, Python
//! `websockets` from tools/python-requirements.txt) that subscribes like the Foxglove app.

use std::io::Read;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

mod common;
use common::adaptive_speed;
use common::root;
use common::set::{Collector, TestSet};
use ldvnav_samples::NavSolution;
use serde_json::Value;

/// A TCP port free on loopback now (the kernel's pick; the viz binds it right after).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn smoke(name: &str) -> String {
    root().join("config").join(name).display().to_string()
}

/// Runs the Python viewer while the collector keeps draining the set's outputs (a collector
/// left unpolled would overflow and lose the solutions the fixes are compared with).
fn viewer(col: &mut Collector, args: &[String], limit: Duration) -> Value {
    let mut child = Command::new(ldvnav_tests::python())
        .arg(root().join("tests/python/foxglove_client.py"))
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("cannot start the Python viewer");
    let mut out = child.stdout.take().unwrap();
    let reader = std::thread::spawn(move || {
        let mut s = String::new();
        out.read_to_string(&mut s).unwrap();
        s
    });
    let t0 = Instant::now();
    let status = loop {
        col.collect_for(Duration::from_millis(20));
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        if t0.elapsed() > limit {
            let _ = child.kill();
            panic!("the viewer did not finish within {limit:?}");
        }
    };
    let mut err = String::new();
    child.stderr.take().unwrap().read_to_string(&mut err).ok();
    let text = reader.join().unwrap();
    assert!(status.success(), "viewer failed ({status}): {err}\n{text}");
    serde_json::from_str(&text).expect("the viewer prints one JSON object")
}

fn t_ns(stamp: &Value) -> u64 {
    stamp["sec"].as_u64().unwrap() * 1_000_000_000 + stamp["nsec"].as_u64().unwrap()
}

/// The viewer subscribes to /nav/location_fix and gets fixes whose positions are the
/// navigation solution's at the same sensor instants (to 1e-9 deg: JSON carries the f64
/// exactly, so any difference is a conversion or a mix-up of instants), stamped and logged in
/// sensor time on the decimation grid (at most 20 Hz). Every documented channel is
/// advertised with the schema Foxglove's panels look for, and the health log reports the
/// services it sees.
#[test]
fn a_foxglove_viewer_gets_fixes_that_match_the_navigation_solution() {
    let speed = adaptive_speed(20, 4);
    let mut set = TestSet::new("viz", "live");
    let mut col = Collector::new(&set);
    let (scn, sensors) = (smoke("scenarios/smoke.toml"), smoke("sensors/smoke.toml"));
    for s in ["navfilter", "align"] {
        let a = ["--sensors", &sensors, "--scenario", &scn, "--mode", "ldv2d"];
        set.spawn(s, s, &a);
    }
    let port = free_port();
    set.spawn(
        "viz",
        "viz",
        &["--port", &port.to_string(), "--rate-hz", "20"],
    );
    // The producers once the consumers are ready (the supervisor's barrier).
    let consumers = ["navfilter", "align", "viz"];
    let speed_s = speed.to_string();
    for p in ["imu-acq", "ldv-acq"] {
        let a = ["--source", "sim", "--scenario", &scn, "--speed", &speed_s];
        set.spawn_after(p, p, &a, &consumers);
    }
    set.start();
    assert!(
        col.collect_until(Duration::from_secs(60), |c| c.ready(&consumers)),
        "consumers not ready: {:?}",
        col.last_beat.keys().collect::<Vec<_>>()
    );
    // 300 fixes at 20 Hz: 15 s of navigation after the smoke drive's hand-over at 91 s.
    let n_fix = 300;
    let wall = Duration::from_secs(30 + 130 * 20 / speed as u64);
    let out = viewer(
        &mut col,
        &[
            format!("--url=ws://127.0.0.1:{port}"),
            format!("--topic=/nav/location_fix:{n_fix}"),
            // The kept lines come at once on subscribing: at least the three services' "up".
            "--topic=/health/log:3".into(),
            "--timeout-s=600".into(),
        ],
        wall,
    );
    col.collect_for(Duration::from_millis(200));
    let solutions: std::collections::HashMap<u64, NavSolution> =
        col.navs.iter().map(|n| (n.t_ns, *n)).collect();

    // The advertised channels and their schemas.
    let channels = out["channels"].as_array().unwrap();
    let channel = |topic: &str| {
        channels
            .iter()
            .find(|c| c["topic"] == topic)
            .unwrap_or_else(|| panic!("{topic} not advertised: {channels:?}"))
    };
    for (topic, schema, encoding) in [
        ("/nav/location_fix", "foxglove.LocationFix", "json"),
        ("/nav/pose", "foxglove.PoseInFrame", "json"),
        ("/nav/trajectory", "foxglove.PosesInFrame", "json"),
        ("/health/log", "foxglove.Log", "json"),
        ("/nav/solution", "ldvnav_msgs/msg/NavSolution", "cdr"),
        ("/nav/filter_status", "ldvnav_msgs/msg/FilterStatus", "cdr"),
        ("/ldv/doppler", "ldvnav_msgs/msg/LdvDoppler", "cdr"),
        ("/imu/increments", "ldvnav_msgs/msg/ImuIncrement", "cdr"),
        (
            "/align/solution",
            "ldvnav_msgs/msg/AlignmentSolution",
            "cdr",
        ),
        ("/health/heartbeat", "ldvnav_msgs/msg/Heartbeat", "cdr"),
    ] {
        let c = channel(topic);
        assert_eq!(c["schemaName"], schema, "{topic}: {c}");
        assert_eq!(c["encoding"], encoding, "{topic}: {c}");
    }
    assert_eq!(channel("/nav/solution")["schemaEncoding"], "ros2msg");

    let fixes = out["messages"]["/nav/location_fix"].as_array().unwrap();
    assert_eq!(fixes.len(), n_fix);
    let (mut matched, mut worst_deg, mut prev) = (0, 0.0f64, None::<u64>);
    for f in fixes {
        let d = &f["data"];
        let t = t_ns(&d["timestamp"]);
        assert_eq!(f["log_time"].as_u64(), Some(t), "log time is sensor time");
        if let Some(p) = prev {
            // Decimated to 20 Hz of sensor time: one fix per 50 ms cell of the sensor clock.
            assert!(
                t / 50_000_000 > p / 50_000_000,
                "fixes {p} → {t} ns in one 50 ms cell"
            );
        }
        prev = Some(t);
        let Some(n) = solutions.get(&t) else {
            continue;
        };
        matched += 1;
        let dlat = (d["latitude"].as_f64().unwrap() - n.lat_rad.to_degrees()).abs();
        let dlon = (d["longitude"].as_f64().unwrap() - n.lon_rad.to_degrees()).abs();
        worst_deg = worst_deg.max(dlat).max(dlon);
        assert!(dlat <= 1e-9 && dlon <= 1e-9, "fix at {t} ns: {d} vs {n:?}");
        assert!((d["altitude"].as_f64().unwrap() - n.height_m).abs() <= 1e-6);
        let se = d["position_covariance"][0].as_f64().unwrap().sqrt();
        assert!((se - n.pos_std_enu_m[0]).abs() <= 1e-9 * se.max(1.0));
    }
    println!(
        "viewer: {} fixes over {:.1} s of sensor time, {matched} matched with the bus's \
         solutions, worst |Δ| {worst_deg:.1e} deg; subprotocol {}",
        fixes.len(),
        (prev.unwrap() - t_ns(&fixes[0]["data"]["timestamp"])) as f64 * 1e-9,
        out["subprotocol"]
    );
    // The collector drains the same stream on a loaded machine: it may miss a few.
    assert!(
        matched as f64 >= 0.95 * fixes.len() as f64,
        "only {matched} of {} fixes have a solution with their stamp",
        fixes.len()
    );
    let log = out["messages"]["/health/log"].as_array().unwrap();
    let lines: Vec<&str> = log
        .iter()
        .filter_map(|l| l["data"]["message"].as_str())
        .collect();
    // The health log reaches the viewer: services' "… up" lines. Which of them it gets
    // depends on when it subscribed (a line sent before that is not replayed): once the
    // navfilter's came before the viewer and only viz, align and ldv-acq arrived.
    assert!(
        lines
            .iter()
            .any(|l| l.contains(" up (pid ") && l.ends_with("ready)")),
        "{lines:?}"
    );
}
