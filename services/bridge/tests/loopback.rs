//! Two bridges over loopback joining two iceoryx2 domains: the samples cross byte for byte,
//! a sequence gap is counted as lost, a wrong type or version and a truncated payload are
//! refused and counted (and never reach the far domain), and the counters reach the heartbeat.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use ldvnav_bus::catalogue::{HeartbeatTopic, Imu};
use ldvnav_bus::{Bus, Delivery, Domain, Pub, Sub};
use ldvnav_samples::{Heartbeat, ImuIncrement, service_state};
use zenoh::Wait;

/// The bridges of the test: SIGTERM'd (then killed) and the domains cleaned when dropped, so a
/// failing test leaves nothing behind.
struct Bridges {
    children: Vec<Child>,
    domains: Vec<Domain>,
}

impl Drop for Bridges {
    fn drop(&mut self) {
        for c in &mut self.children {
            let _ = c.kill();
            let _ = c.wait();
        }
        for d in &self.domains {
            d.remove_leftovers();
        }
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn bridge(domain: &Domain, id: &str, args: &[String]) -> Child {
    Command::new(env!("CARGO_BIN_EXE_ldvnav-bridge"))
        .args(["service", "--domain", &domain.name, "--id", id])
        .args(args)
        .stdin(Stdio::null())
        .spawn()
        .unwrap()
}

fn stats(path: &Path) -> serde_json::Value {
    std::fs::read_to_string(path)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or_default()
}

fn imu(seq: u64) -> ImuIncrement {
    ImuIncrement {
        t_ns: 5_000_000 * (seq + 1),
        seq,
        interval_ns: 5_000_000,
        dtheta_rad: [1e-6 * seq as f64, -2e-7, 3.5e-6],
        dv_m_per_s: [0.001, 0.02 + seq as f64 * 1e-9, -0.049],
        status: 3,
        reserved: 0,
    }
}

fn sigterm(c: &Child) {
    let pid = rustix::process::Pid::from_raw(c.id() as i32).unwrap();
    let _ = rustix::process::kill_process(pid, rustix::process::Signal::TERM);
}

#[test]
fn samples_cross_and_bad_ones_are_refused() {
    let (dx, dy) = (Domain::unique("bridge-x"), Domain::unique("bridge-y"));
    let mut g = Bridges {
        children: Vec::new(),
        domains: vec![dx.clone(), dy.clone()],
    };
    let dir = std::env::temp_dir().join(format!("ldvnav-bridge-loopback-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (px, py) = (free_port(), free_port());
    let vehicle = format!("test{}", std::process::id());
    let (sx, sy) = (dir.join("x.json"), dir.join("y.json"));
    let s = |v: &str| v.to_string();

    // The far side's subscribers first: the bridge's publisher keeps no history to replay.
    let bus_y = Bus::open("test-y", &dy, Delivery::Live).unwrap();
    let sub_y = Sub::<Imu>::new(&bus_y).unwrap();
    let beats_y = Sub::<HeartbeatTopic>::new(&bus_y).unwrap();
    let bus_x = Bus::open("test-x", &dx, Delivery::Live).unwrap();
    let mut pub_x = Pub::<Imu>::new(&bus_x).unwrap();

    g.children.push(bridge(
        &dx,
        "bx",
        &[
            s("--vehicle"),
            vehicle.clone(),
            s("--listen"),
            format!("tcp/127.0.0.1:{px}"),
            s("--out"),
            s("imu/increments"),
            s("--stats"),
            sx.display().to_string(),
        ],
    ));
    g.children.push(bridge(
        &dy,
        "by",
        &[
            s("--vehicle"),
            vehicle.clone(),
            s("--listen"),
            format!("tcp/127.0.0.1:{py}"),
            s("--connect"),
            format!("tcp/127.0.0.1:{px}"),
            s("--in"),
            s("imu/increments"),
            s("--stats"),
            sy.display().to_string(),
        ],
    ));

    // Probe until the link carries a sample: until then samples have nowhere to go.
    let t0 = Instant::now();
    let mut seq = 0;
    let first = loop {
        pub_x.send(&imu(seq)).unwrap();
        seq += 1;
        std::thread::sleep(Duration::from_millis(20));
        if let Some(r) = sub_y.try_recv().unwrap() {
            break r.value.seq;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "no sample crossed the link in 60 s"
        );
    };
    // What the probe sent after the first one that crossed.
    let mut got: Vec<ImuIncrement> = Vec::new();
    let mut sent: Vec<ImuIncrement> = (first + 1..seq).map(imu).collect();
    // 200 samples, 10 left out in the middle (sequence numbers seq+100 … seq+109).
    for k in seq..seq + 210 {
        if (seq + 100..seq + 110).contains(&k) {
            continue;
        }
        pub_x.send(&imu(k)).unwrap();
        sent.push(imu(k));
        std::thread::sleep(Duration::from_millis(1));
    }

    // A sender that is not this version's bridge, on the same key: a v2 type name, then the
    // right name with a truncated payload.
    let mut zc = zenoh::Config::default();
    zc.insert_json5("mode", "\"peer\"").unwrap();
    zc.insert_json5("listen/endpoints", "[]").unwrap();
    zc.insert_json5("connect/endpoints", &format!("[\"tcp/127.0.0.1:{py}\"]"))
        .unwrap();
    zc.insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    let z = zenoh::open(zc).wait().unwrap();
    let key = format!("ldvnav/{vehicle}/imu/increments");
    let zp = z.declare_publisher(key).wait().unwrap();
    let attachment = |name: &str, seq: u64| {
        let mut a = b"LDVZ\x01\x00".to_vec();
        a.extend_from_slice(&(name.len() as u16).to_le_bytes());
        a.extend_from_slice(&seq.to_le_bytes());
        a.extend_from_slice(&0i64.to_le_bytes());
        a.extend_from_slice(&7u128.to_le_bytes());
        a.extend_from_slice(name.as_bytes());
        a
    };
    let payload = vec![0u8; 80];
    let t0 = Instant::now();
    loop {
        // Repeated until the far bridge has counted both kinds (the peer needs a moment to
        // learn the subscriber).
        zp.put(payload.clone())
            .attachment(attachment("ldvnav.ImuIncrement.v2", 1))
            .wait()
            .unwrap();
        zp.put(payload[..72].to_vec())
            .attachment(attachment("ldvnav.ImuIncrement.v1", 1))
            .wait()
            .unwrap();
        std::thread::sleep(Duration::from_millis(50));
        while let Some(r) = sub_y.try_recv().unwrap() {
            got.push(r.value);
        }
        let st = stats(&sy);
        let refused = st["topics"][0]["refused"].as_u64().unwrap_or(0);
        if refused >= 2 && got.len() >= sent.len() {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "far side: {} of {} samples, stats {st}",
            got.len(),
            sent.len()
        );
    }
    std::thread::sleep(Duration::from_millis(1500));
    while let Some(r) = sub_y.try_recv().unwrap() {
        got.push(r.value);
    }

    // Byte for byte, in order, and nothing the refused senders put.
    assert_eq!(got.len(), sent.len(), "samples crossing");
    for (a, b) in got.iter().zip(&sent) {
        assert_eq!(a, b);
    }
    let st = stats(&sy);
    let t = &st["topics"][0];
    assert_eq!(t["direction"], "in");
    assert_eq!(t["lost"], 10, "{st}");
    assert_eq!(t["gaps"], 1, "{st}");
    assert!(t["refused"].as_u64().unwrap() >= 2, "{st}");
    assert!(
        t["last_refusal"].as_str().unwrap().contains("ImuIncrement"),
        "{st}"
    );
    assert_eq!(
        t["forwarded"].as_u64().unwrap(),
        got.len() as u64 + 1,
        "{st}"
    );
    assert!(t["latency_p50_ms"].as_f64().unwrap() >= 0.0, "{st}");
    let sx_st = stats(&sx);
    assert_eq!(sx_st["topics"][0]["direction"], "out");
    assert!(sx_st["topics"][0]["forwarded"].as_u64().unwrap() >= got.len() as u64);

    // The sums in the far bridge's heartbeat (what `ctl status` shows).
    let mut beat: Option<Heartbeat> = None;
    let t0 = Instant::now();
    while beat.is_none_or(|b| b.rejected_in < 2) && t0.elapsed() < Duration::from_secs(10) {
        while let Some(b) = beats_y.try_recv().unwrap() {
            if b.value.service_id() == "by" {
                beat = Some(b.value);
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let b = beat.expect("a heartbeat of the far bridge");
    assert!(b.state == service_state::READY || b.state == service_state::DEGRADED);
    assert!(b.rejected_in >= 2 && b.lost == 10, "{b:?}");

    // A last burst, stopped the moment it has crossed: the stats file written as the bridge
    // stops counts it (the one written every second would miss most of it).
    let forwarded_before = got.len() as u64 + 1;
    let burst: Vec<ImuIncrement> = (seq + 210..seq + 220).map(imu).collect();
    for x in &burst {
        pub_x.send(x).unwrap();
    }
    let (mut crossed, t0) = (0, Instant::now());
    while crossed < burst.len() {
        while let Some(r) = sub_y.try_recv().unwrap() {
            assert_eq!(r.value, burst[crossed], "the burst crosses in order");
            crossed += 1;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "burst: {crossed} crossed"
        );
        std::thread::sleep(Duration::from_millis(1));
    }
    drop(z);
    for c in &g.children {
        sigterm(c);
    }
    for c in &mut g.children {
        let t0 = Instant::now();
        let code = loop {
            if let Some(s) = c.try_wait().unwrap() {
                break s.code();
            }
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "bridge did not stop"
            );
            std::thread::sleep(Duration::from_millis(10));
        };
        assert_eq!(code, Some(0), "bridge exit code after SIGTERM");
    }
    let st = stats(&sy);
    assert_eq!(
        st["topics"][0]["forwarded"].as_u64().unwrap(),
        forwarded_before + burst.len() as u64,
        "the far bridge's stats at exit: {st}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_arguments_exit_2_naming_the_problem() {
    for (args, says) in [
        (vec!["--out", "imu/nothing"], "imu/nothing"),
        (vec!["--in", "health/heartbeat"], "supervisor"),
        (
            vec!["--vehicle", "a/b", "--out", "imu/increments"],
            "--vehicle",
        ),
        (
            vec!["--zenoh-mode", "client", "--out", "imu/increments"],
            "--connect",
        ),
    ] {
        let out = Command::new(env!("CARGO_BIN_EXE_ldvnav-bridge"))
            .args(["service", "--domain", "never-opened"])
            .args(&args)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(says), "{args:?}: {err}");
    }
}

/// A lossless link (`--delivery lossless`): a producer as fast as possible on one side, a
/// consumer that takes its time on the other. Nothing is sent before the far bridge is ready
/// (the producer waits in its bridge's subscriber buffer, as for a local consumer), nothing is
/// lost although the producer outruns the consumer (credit-based flow control),
/// the samples arrive in order byte for byte, and when the producer leaves, the far domain
/// sees its stream's publisher leave too (the end of a replay's input).
#[test]
fn a_lossless_link_loses_nothing_and_ends_with_its_producer() {
    let (dx, dy) = (Domain::unique("bridge-lx"), Domain::unique("bridge-ly"));
    let mut g = Bridges {
        children: Vec::new(),
        domains: vec![dx.clone(), dy.clone()],
    };
    let (px, py) = (free_port(), free_port());
    let vehicle = format!("lossless{}", std::process::id());
    let s = |v: &str| v.to_string();
    let lossless = [
        s("--delivery"),
        s("lossless"),
        s("--vehicle"),
        vehicle.clone(),
    ];
    let bus_y = Bus::open("test-ly", &dy, Delivery::Lossless).unwrap();
    let sub_y = Sub::<Imu>::new(&bus_y).unwrap();
    g.children.push(bridge(
        &dx,
        "lbx",
        &[
            &lossless[..],
            &[
                s("--listen"),
                format!("tcp/127.0.0.1:{px}"),
                s("--out"),
                s("imu/increments"),
            ],
        ]
        .concat(),
    ));
    // Far consumers first, so everything it sends has a taker: the bridge waits for one.
    g.children.push(bridge(
        &dy,
        "lby",
        &[
            &lossless[..],
            &[
                s("--listen"),
                format!("tcp/127.0.0.1:{py}"),
                s("--connect"),
                format!("tcp/127.0.0.1:{px}"),
                s("--in"),
                s("imu/increments"),
                s("--wait-subscribers"),
                s("1"),
            ],
        ]
        .concat(),
    ));
    // The producer in a thread of its own (iceoryx2 ports stay in their thread): 20 000
    // samples as fast as the link lets it, once its one local consumer (the bridge) listens.
    const N: u64 = 20_000;
    let dxt = dx.clone();
    let producer = std::thread::spawn(move || {
        let bus = Bus::open("test-lx", &dxt, Delivery::Lossless).unwrap();
        let mut p = Pub::<Imu>::new(&bus).unwrap();
        assert!(p.wait_for_subscribers(&bus, 1, Duration::from_secs(60)));
        for k in 0..N {
            p.send(&imu(k)).unwrap();
        }
        p.notify_pending().unwrap();
    });
    let mut got: Vec<ImuIncrement> = Vec::new();
    let t0 = Instant::now();
    let mut seen_publisher = false;
    loop {
        // A slow consumer: 200 samples, then a pause.
        for _ in 0..200 {
            match sub_y.try_recv().unwrap() {
                Some(r) => got.push(r.value),
                None => break,
            }
        }
        let _ = sub_y.take_events();
        seen_publisher |= sub_y.publishers() > 0;
        if seen_publisher && sub_y.publishers() == 0 && !sub_y.has_samples() {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "{} of {N} samples crossed; publishers {}",
            got.len(),
            sub_y.publishers()
        );
        std::thread::sleep(Duration::from_millis(2));
    }
    producer.join().unwrap();
    // Which ones are missing says where they went (a block after the first buffer-full: a
    // subscriber that had not attached yet; the tail: the end of the stream).
    let have: std::collections::BTreeSet<u64> = got.iter().map(|a| a.seq).collect();
    let missing: Vec<u64> = (0..N).filter(|k| !have.contains(k)).collect();
    assert!(
        missing.is_empty(),
        "{} of {N} samples lost crossing a lossless link, seq {:?} to {:?}",
        missing.len(),
        missing.first(),
        missing.last()
    );
    assert_eq!(
        got.len() as u64,
        N,
        "samples crossing a lossless link (repeats?)"
    );
    for (k, a) in got.iter().enumerate() {
        assert_eq!(*a, imu(k as u64), "sample {k}");
    }
    let _ = g;
}
