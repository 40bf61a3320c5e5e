//! The split set on two real hosts: two network namespaces joined by a veth pair, each running
//! its own supervised half (config/split-a.toml: the acquisition services; config/split-b.toml:
//! alignment, navigation filter, recorder) in its own iceoryx2 domain, the halves joined only
//! by the Zenoh bridges over the veth link (the namespaces share /dev/shm, the domains keep the
//! halves apart). Needs root (`ip netns`); elsewhere the tests say so and pass as skipped.
//! Everything is judged on sensor time; the bridge binary is `ldvnav-bridge`, next to
//! `ldvnav` (`cargo build --release -p ldvnav-bridge`).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

mod common;
use common::set::Collector;
use common::supervised::{Scratch, Up, ctl, set_text, spawn_reading_stderr, wait_running};
use common::{adaptive_speed, bin, max_error_m, smoke_offline_in};
use ldvnav_bus::{Delivery, Domain};
use ldvnav_record::RecordSample;
use ldvnav_samples::{NavSolution, nav_health};

/// `ip` with `args`; its stderr on failure.
fn ip(args: &[&str]) -> Result<(), String> {
    let out = Command::new("ip")
        .args(args)
        .output()
        .map_err(|e| format!("ip: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "ip {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

/// Network namespaces made by the test, and veth pairs between them; every namespace is
/// deleted when dropped (deleting a namespace deletes its ends of the pairs, and with them the
/// other ends), however the test ends.
struct Net {
    tag: String,
    namespaces: Vec<String>,
    links: usize,
}

impl Drop for Net {
    fn drop(&mut self) {
        for ns in &self.namespaces {
            let _ = ip(&["netns", "del", ns]);
        }
    }
}

/// One end of a veth pair: its namespace, device and address.
#[derive(Clone)]
struct End {
    ns: String,
    dev: String,
    addr: String,
}

impl Net {
    /// Namespaces named after `hosts`, or `None` (the reason printed) where they cannot be
    /// made.
    fn new(tag: &str, hosts: &[&str]) -> Option<Net> {
        let mut net = Net {
            tag: tag.into(),
            namespaces: Vec::new(),
            links: 0,
        };
        for h in hosts {
            let ns = format!("ldvz-{tag}-{h}-{}", std::process::id());
            if let Err(e) = ip(&["netns", "add", &ns]) {
                eprintln!(
                    "SKIPPED: network namespaces are not permitted here ({e}); the multi-host \
                     bridge tests need root and `ip netns`"
                );
                return None;
            }
            net.namespaces.push(ns.clone());
            ip(&["-n", &ns, "link", "set", "lo", "up"]).unwrap();
        }
        Some(net)
    }

    fn ns(&self, i: usize) -> &str {
        &self.namespaces[i]
    }

    /// A veth pair between hosts `i` and `j`, each end up with an address of one /24 of its
    /// own (inside these namespaces only: no address outside them is ever used).
    fn link(&mut self, i: usize, j: usize) -> (End, End) {
        let pid = std::process::id();
        let k = self.links;
        self.links += 1;
        let subnet = 16 + (pid as usize * 7 + self.tag.len() * 31 + k) % 200;
        // Interface names have at most 15 bytes.
        let end = |h: usize, side: char| End {
            ns: self.namespaces[h].clone(),
            dev: format!("vz{}{k}{side}{}", &self.tag[..1], pid % 100_000),
            addr: format!("10.231.{subnet}.{}", if side == 'a' { 1 } else { 2 }),
        };
        let (a, b) = (end(i, 'a'), end(j, 'b'));
        ip(&[
            "link", "add", &a.dev, "type", "veth", "peer", "name", &b.dev,
        ])
        .unwrap();
        for e in [&a, &b] {
            ip(&["link", "set", &e.dev, "netns", &e.ns]).unwrap();
            ip(&[
                "-n",
                &e.ns,
                "addr",
                "add",
                &format!("{}/24", e.addr),
                "dev",
                &e.dev,
            ])
            .unwrap();
            ip(&["-n", &e.ns, "link", "set", &e.dev, "up"]).unwrap();
        }
        (a, b)
    }
}

/// Host A and host B of the split set, one veth pair between them.
struct Hosts {
    a: End,
    b: End,
    _net: Net,
}

fn hosts(tag: &str) -> Option<Hosts> {
    let mut net = Net::new(tag, &["a", "b"])?;
    let (a, b) = net.link(0, 1);
    Some(Hosts { a, b, _net: net })
}

/// The bridge binary next to this build's `ldvnav` (the supervisor looks there too).
fn bridge_bin() -> PathBuf {
    let b = Path::new(bin()).with_file_name("ldvnav-bridge");
    assert!(
        b.is_file(),
        "{} missing: build it with `cargo build --release -p ldvnav-bridge`",
        b.display()
    );
    b
}

/// One half's set file (from config/split-{a,b}.toml): the smoke drive at `speed`, the
/// halves' addresses on the veth link, outputs in `dir`.
fn half(dir: &Path, file: &str, h: &Hosts, speed: u32) -> PathBuf {
    let text = set_text(dir, file)
        .replace("scenarios/endless.toml", "scenarios/smoke.toml")
        .replace("sensors/paper-2018.toml", "sensors/smoke.toml")
        .replace("\"--speed\", \"1\"", &format!("\"--speed\", \"{speed}\""))
        .replace(
            "binary = \"ldvnav-bridge\"",
            &format!("binary = {:?}", bridge_bin().display().to_string()),
        )
        .replace("tcp/127.0.0.1:7447", &format!("tcp/{}:7447", h.a.addr))
        .replace("tcp/127.0.0.1:7448", &format!("tcp/{}:7448", h.b.addr));
    assert!(text.contains(&h.a.addr), "{file}: endpoints not found");
    let name = file.rsplit('/').next().unwrap().trim_end_matches(".toml");
    let f = dir.join(format!("{name}.toml"));
    std::fs::write(&f, text).unwrap();
    f
}

/// `ldvnav up` of `config` in namespace `ns` and domain `domain`, with the shared epoch.
fn up_in(ns: &str, config: &Path, domain: &Domain, epoch_ns: u64) -> Up {
    let (child, stderr) = spawn_reading_stderr(
        Command::new("ip")
            .args([
                "netns",
                "exec",
                ns,
                bin(),
                "up",
                "--quiet",
                "--domain",
                &domain.name,
            ])
            .arg("--config")
            .arg(config)
            .env("LDVNAV_EPOCH_NS", epoch_ns.to_string()),
    );
    Up::from_parts(child, stderr)
}

/// `ctl status --json` of a domain.
fn status(d: &Domain) -> serde_json::Value {
    let out = ctl(d, &["status", "--json"]);
    serde_json::from_slice(&out.stdout).unwrap_or_default()
}

/// Restarts of every service of a domain's set.
fn restarts(d: &Domain) -> Vec<(String, u64)> {
    status(d)["services"]
        .as_array()
        .map(|v| {
            v.iter()
                .map(|s| {
                    (
                        s["id"].as_str().unwrap_or("?").to_string(),
                        s["restarts"].as_u64().unwrap_or(u64::MAX),
                    )
                })
                .collect()
        })
        .unwrap_or_default()
}

/// Both halves started (B first: its consumers listen before A publishes), ready.
struct Split {
    // Dropped in this order: the sets, then the domains' leftovers, then the namespaces.
    b: Up,
    a: Up,
    db: Scratch,
    da: Scratch,
    dir: PathBuf,
}

fn start(h: &Hosts, tag: &str, speed: u32) -> Split {
    let dir = std::env::temp_dir().join(format!("ldvnav-bridge-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (da, db) = (
        Scratch(Domain::unique(&format!("spa{tag}"))),
        Scratch(Domain::unique(&format!("spb{tag}"))),
    );
    let (ca, cb) = (
        half(&dir, "config/split-a.toml", h, speed),
        half(&dir, "config/split-b.toml", h, speed),
    );
    // Sensor time 0 ahead of the start: both halves are up and joined by then (the first
    // sample B gets is checked to be the drive's first).
    let epoch = ldvnav_bus::monotonic_ns() + 10_000_000_000;
    let b = up_in(&h.b.ns, &cb, &db.0, epoch);
    wait_running(&db.0, 4);
    let a = up_in(&h.a.ns, &ca, &da.0, epoch);
    wait_running(&da.0, 3);
    Split { b, a, db, da, dir }
}

fn bridge_stats(dir: &Path, name: &str) -> serde_json::Value {
    std::fs::read_to_string(dir.join(name))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or_default()
}

/// The live speed of these tests: up to 10× real time, less on a loaded machine (four
/// more processes than the single-host set, two Zenoh runtimes among them).
fn speed() -> u32 {
    adaptive_speed(10, 3)
}

/// Navigation across the link, to the end of the smoke drive, within 1.01× + 5 cm of the
/// single-host error: the single-host set equals the offline run sample for sample when
/// nothing is lost (`ldvnav run --services` is byte-identical to it), so the offline run is
/// the reference; the 5 cm are the live set's own allowance (services.rs: a live run may lose
/// a sample to scheduling on a loaded machine, and the bridge adds a hop that may too).
#[test]
fn split_set_navigates_across_the_link() {
    let Some(h) = hosts("n") else { return };
    let (truth, offline) = smoke_offline_in(ldvnav_fusion::Mode::LdvBeam);
    let s = start(&h, "n", speed());
    let mut col = Collector::on(&s.db.0, Delivery::Live);
    let imu_b = ldvnav_bus::Sub::<ldvnav_bus::catalogue::Imu>::new(&col.bus).unwrap();
    let end = offline.last().unwrap().t_ns;
    let done = col.collect_until(Duration::from_secs(240), |c| {
        c.navs.last().is_some_and(|n| n.t_ns >= end)
    });
    // The link may join a few samples after the producers start (a live set: on a quiet
    // machine at 9× it once missed 3); within the parked start's first second (200 samples)
    // nothing of the navigation depends on them (the alignment starts when the car moves).
    let first_imu = imu_b.try_recv().unwrap().map(|r| r.value.seq);
    assert!(
        first_imu.is_some_and(|s| s < 200),
        "host B did not get the drive from its parked start (the link joined late): first IMU \
         seq {first_imu:?}"
    );
    let stats_b = bridge_stats(&s.dir, "bridge-b.json");
    assert!(
        done,
        "the split set did not reach the drive's end: {} solutions; bridge-b {stats_b}",
        col.navs.len()
    );
    let (e_off, e_split) = (
        max_error_m(&truth, &offline),
        max_error_m(&truth, &col.navs),
    );
    for t in stats_b["topics"].as_array().into_iter().flatten() {
        if t["direction"] == "in" {
            println!(
                "link {}: forwarded {} lost {} expired {} latency p50 {} p99 {} max {} ms",
                t["topic"],
                t["forwarded"],
                t["lost"],
                t["expired"],
                t["latency_p50_ms"],
                t["latency_p99_ms"],
                t["latency_max_ms"]
            );
        }
    }
    println!(
        "max horizontal error: single host (offline) {e_off:.3} m, across the link {e_split:.3} m; \
         {} / {} solutions; bridge-b: {stats_b}",
        col.navs.len(),
        offline.len()
    );
    assert!(col.navs.len() as f64 > 0.99 * offline.len() as f64);
    assert!(
        e_split <= 1.01 * e_off + 0.05,
        "across the link {e_split} m vs single host {e_off} m"
    );
    // The halves shared nothing but the link: host A's domain never saw a solution.
    let a_nav = status(&s.da.0)["navigation"]["solutions"]
        .as_u64()
        .unwrap_or(0);
    assert_eq!(
        a_nav, 0,
        "host A's domain has solutions: shared memory leaked across"
    );
    let _ = std::fs::remove_dir_all(&s.dir);
}

/// The link cut for 2 s of wall time while navigating (`ip link set down` on host A's end):
/// the far side takes it as an IMU gap, flagged in the solutions (IMU_GAP) and counted in the
/// navigation filter's heartbeat; the backlog that arrives when the link is back is older
/// than bridge-b's `--max-age-ms` and dropped, counted; the filter aids again after it and no
/// service of either half was restarted.
#[test]
fn a_cut_link_is_a_flagged_gap_and_the_set_recovers() {
    let Some(h) = hosts("c") else { return };
    let mut s = start(&h, "c", speed());
    let mut col = Collector::on(&s.db.0, Delivery::Live);
    let aiding = |n: &NavSolution| n.health & nav_health::LDV_AIDING != 0;
    // Navigating and aided: the smoke drive's hand-over is at 91 s of sensor time.
    assert!(
        col.collect_until(Duration::from_secs(120), |c| c
            .navs
            .last()
            .is_some_and(|n| n.t_ns > 100_000_000_000 && aiding(n))),
        "not navigating: {} solutions",
        col.navs.len()
    );
    let before = col.navs.last().unwrap().t_ns;
    ip(&["-n", &h.a.ns, "link", "set", &h.a.dev, "down"]).unwrap();
    col.collect_for(Duration::from_secs(2));
    ip(&["-n", &h.a.ns, "link", "set", &h.a.dev, "up"]).unwrap();
    // The first solution flagged IMU_GAP from the cut on.
    let gap = |c: &Collector| {
        c.navs
            .iter()
            .position(|n| n.t_ns >= before && n.health & nav_health::IMU_GAP != 0)
    };
    // Until the filter has aided again for 5 s of sensor time after the flagged gap.
    let recovered = col.collect_until(Duration::from_secs(90), |c| {
        let Some(g) = gap(c) else { return false };
        let after = &c.navs[g..];
        after.last().is_some_and(|l| {
            aiding(l)
                && l.health & nav_health::IMU_GAP == 0
                && l.t_ns > after[0].t_ns + 5_000_000_000
        })
    });
    let stats_b = bridge_stats(&s.dir, "bridge-b.json");
    let gap_at = gap(&col).map(|g| col.navs[g].t_ns as f64 / 1e9);
    println!(
        "cut at {:.1} s of sensor time, flagged IMU_GAP from {gap_at:?} s; bridge-b {stats_b}",
        before as f64 / 1e9
    );
    assert!(
        recovered,
        "no flagged gap followed by aiding: {} solutions, last {:?}; bridge-b {stats_b}",
        col.navs.len(),
        col.navs.last()
    );
    let nf = col.last_beat.get("navfilter").expect("navfilter heartbeat");
    assert!(
        nf.imu_gaps >= 1 && nf.imu_gap_s > 0.5,
        "navfilter counters {nf:?}"
    );
    // The backlog or the drop on the link shows in bridge-b's counters.
    let imu = stats_b["topics"]
        .as_array()
        .and_then(|t| t.iter().find(|t| t["topic"] == "imu/increments"))
        .cloned()
        .unwrap_or_default();
    let missed = imu["expired"].as_u64().unwrap_or(0) + imu["lost"].as_u64().unwrap_or(0);
    assert!(missed > 0, "bridge-b counted nothing of the cut: {imu}");
    // No restart on either host: the producers on A neither block on the link (their only
    // consumer there is the bridge, and a live publisher never waits for a consumer) nor fall
    // silent while they wait for the set's shared epoch before sensor time 0.
    let (ra, rb) = (restarts(&s.da.0), restarts(&s.db.0));
    let clean = |r: &[(String, u64)]| !r.is_empty() && r.iter().all(|(_, n)| *n == 0);
    println!("restarts: host A {ra:?}, host B {rb:?}");
    if !clean(&ra) || !clean(&rb) {
        let (ta, tb) = (s.a.stop_text(), s.b.stop_text());
        panic!("restarts: host A {ra:?}, host B {rb:?}\nhost A:\n{ta}\nhost B:\n{tb}");
    }
    let _ = std::fs::remove_dir_all(&s.dir);
}

/// A vehicle's set for the fleet test: acquisition, alignment and navigation filter on the
/// smoke drive, and a bridge sending the solution and the health to whoever connects on
/// `listen`.
fn vehicle_set(dir: &Path, vehicle: &str, listen: &str, speed: u32) -> PathBuf {
    let cfg = common::root().join("config").canonicalize().unwrap();
    let (scn, sensors) = (
        cfg.join("scenarios/smoke.toml"),
        cfg.join("sensors/smoke.toml"),
    );
    let (scn, sensors) = (scn.display(), sensors.display());
    let service = |id: &str, binary: &str, args: String, deps: &str| {
        format!(
            "[[service]]\nid = \"{id}\"\nbinary = {binary:?}\nargs = [{args}]\n\
             depends_on = [{deps}]\nreadiness = \"heartbeat\"\nrestart = \"on-failure\"\n\n"
        )
    };
    let nav = |s: &str| {
        format!(
            "\"service\", \"{s}\", \"--domain\", \"${{domain}}\", \"--id\", \"${{id}}\", \
             \"--sensors\", \"{sensors}\", \"--mode\", \"ldv-beam\", \"--scenario\", \"{scn}\""
        )
    };
    let acq = |s: &str| {
        format!(
            "\"service\", \"{s}\", \"--domain\", \"${{domain}}\", \"--id\", \"${{id}}\", \
             \"--source\", \"sim\", \"--scenario\", \"{scn}\", \"--speed\", \"{speed}\""
        )
    };
    let bridge = format!(
        "\"service\", \"--domain\", \"${{domain}}\", \"--id\", \"${{id}}\", \"--vehicle\", \
         \"{vehicle}\", \"--listen\", \"{listen}\", \"--out\", \"nav/solution\", \"--out\", \
         \"health/heartbeat\""
    );
    let bridge_bin = bridge_bin().display().to_string();
    let text = format!(
        "domain = \"fleet\"\ndelivery = \"live\"\nlog_dir = {:?}\n\n{}{}{}{}{}",
        dir.join(vehicle).display().to_string(),
        service("bridge", &bridge_bin, bridge, ""),
        service("align", bin(), nav("align"), "\"bridge\""),
        service("navfilter", bin(), nav("navfilter"), "\"align\""),
        service("imu-acq", bin(), acq("imu-acq"), "\"navfilter\""),
        service("ldv-acq", bin(), acq("ldv-acq"), "\"navfilter\""),
    );
    let f = dir.join(format!("{vehicle}.toml"));
    std::fs::write(&f, text).unwrap();
    f
}

/// Messages per topic of an MCAP file.
fn topics_of(path: &Path) -> std::collections::BTreeMap<String, usize> {
    let bytes = std::fs::read(path).unwrap();
    let mut m = std::collections::BTreeMap::new();
    for msg in mcap::MessageStream::new(&bytes).unwrap() {
        *m.entry(msg.unwrap().channel.topic.clone()).or_insert(0) += 1;
    }
    m
}

/// A fleet back end in a third namespace, joined to two vehicles (each its own namespace, set
/// and domain) by a veth pair each: `ldvnav record --zenoh` records both into one MCAP per
/// vehicle, and the Python example (eclipse-zenoh) prints both vehicles' position and health.
#[test]
fn a_back_end_records_two_vehicles() {
    let Some(mut net) = Net::new("f", &["car1", "car2", "back"]) else {
        return;
    };
    let (c1, _) = net.link(0, 2);
    let (c2, _) = net.link(1, 2);
    let dir = std::env::temp_dir().join(format!("ldvnav-bridge-fleet-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let speed = speed();
    let epoch = ldvnav_bus::monotonic_ns() + 3_000_000_000;
    let (d1, d2) = (
        Scratch(Domain::unique("fleet1")),
        Scratch(Domain::unique("fleet2")),
    );
    let mut sets = Vec::new();
    for (car, end, d) in [("car1", &c1, &d1), ("car2", &c2, &d2)] {
        let f = vehicle_set(&dir, car, &format!("tcp/{}:7447", end.addr), speed);
        sets.push(up_in(&end.ns, &f, &d.0, epoch));
        wait_running(&d.0, 5);
    }
    let rec_dir = dir.join("fleet");
    let (mut rec, rec_err) = spawn_reading_stderr(
        Command::new("ip")
            .args(["netns", "exec", net.ns(2), bin(), "record"])
            .args(["--zenoh", &format!("tcp/{}:7447", c1.addr)])
            .args(["--zenoh", &format!("tcp/{}:7447", c2.addr)])
            .args(["--vehicle", "*", "--out"])
            .arg(&rec_dir),
    );
    // Both vehicles navigating (hand-over at 91 s of sensor time) before the recording ends.
    for d in [&d1, &d2] {
        let mut col = Collector::on(&d.0, Delivery::Live);
        assert!(
            col.collect_until(Duration::from_secs(120), |c| c
                .navs
                .last()
                .is_some_and(|n| n.t_ns > 95_000_000_000)),
            "{}: not navigating",
            d.0.name
        );
    }
    let py = Command::new("ip")
        .args(["netns", "exec", net.ns(2)])
        .arg(ldvnav_tests::python())
        .arg(common::root().join("tools/python/zenoh_fleet.py"))
        .args(["--json", "--duration-s", "5"])
        .args(["--connect", &format!("tcp/{}:7447", c1.addr)])
        .args(["--connect", &format!("tcp/{}:7447", c2.addr)])
        .output()
        .unwrap();
    let _ = Command::new("kill")
        .args(["-TERM", &rec.id().to_string()])
        .status();
    let status = common::supervised::wait_exit(&mut rec);
    let err = rec_err.join().unwrap_or_default();
    assert!(status.success(), "fleet recorder: {status:?}: {err}");
    for car in ["car1", "car2"] {
        let f = rec_dir.join(format!("{car}.mcap"));
        assert!(f.is_file(), "{car}: no recording; {err}");
        let t = topics_of(&f);
        println!("{car}: {t:?}");
        assert!(
            t.get("/nav/solution").copied().unwrap_or(0) > 1000,
            "{car}: {t:?}"
        );
        assert!(
            t.get("/health/heartbeat").copied().unwrap_or(0) > 10,
            "{car}: {t:?}"
        );
    }
    // The Python back end, run while both navigate, saw both vehicles' positions and health.
    let text = String::from_utf8_lossy(&py.stdout);
    assert!(
        py.status.success(),
        "zenoh_fleet.py: {}",
        String::from_utf8_lossy(&py.stderr)
    );
    for car in ["car1", "car2"] {
        let last: serde_json::Value = text
            .lines()
            .rev()
            .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
            .find(|v| v["vehicle"] == car)
            .unwrap_or_else(|| panic!("zenoh_fleet.py printed nothing of {car}: {text}"));
        assert_eq!(last["services"]["navfilter"], "ready", "{car}: {last}");
        assert!(
            last["lat_deg"].as_f64().is_some_and(|l| l.abs() > 1.0),
            "{car}: {last}"
        );
        assert_eq!(last["refused"], 0, "{car}: {last}");
    }
    drop(sets);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Raw message bytes per topic of an MCAP file, in file order.
fn messages(path: &Path) -> std::collections::BTreeMap<String, Vec<Vec<u8>>> {
    let bytes = std::fs::read(path).unwrap();
    let mut m: std::collections::BTreeMap<String, Vec<Vec<u8>>> = Default::default();
    for msg in mcap::MessageStream::new(&bytes).unwrap() {
        let msg = msg.unwrap();
        m.entry(msg.channel.topic.clone())
            .or_default()
            .push(msg.data.into_owned());
    }
    m
}

/// The `ldvnav.start` metadata of a recording (`ldvnav sim` writes it): the known start as
/// the replay set gives it to its consumers (`ldvnav run --services`).
fn start_of(rec: &Path) -> [String; 3] {
    let bytes = std::fs::read(rec).unwrap();
    for r in mcap::read::LinearReader::new(&bytes).unwrap() {
        if let Ok(mcap::records::Record::Metadata(m)) = r
            && m.name == "ldvnav.start"
        {
            return ["lat_deg", "lon_deg", "height_m"].map(|k| m.metadata[k].clone());
        }
    }
    panic!("{}: no ldvnav.start metadata", rec.display());
}

/// One `[[service]]` of a replay half: lossless, never restarted (a replay that fails is an
/// error to report), with the single-host replay set's lease (`ldvnav run --services`: a
/// lossless producer waits, without beating, while the navigation filter re-navigates).
fn replay_service(id: &str, binary: &str, args: &[String], deps: &[&str]) -> String {
    let q = |v: &[String]| {
        v.iter()
            .map(|a| format!("{a:?}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let deps: Vec<String> = deps.iter().map(|d| d.to_string()).collect();
    format!(
        "[[service]]\nid = \"{id}\"\nbinary = {binary:?}\nargs = [{}]\ndepends_on = [{}]\n\
         readiness = \"heartbeat\"\nrestart = \"never\"\nheartbeat_timeout_ms = 300000\n\
         startup_deadline_ms = 30000\nstop_grace_ms = 5000\n\n",
        q(&args
            .iter()
            .cloned()
            .chain(
                [
                    "--domain",
                    "${domain}",
                    "--id",
                    "${id}",
                    "--delivery",
                    "lossless",
                ]
                .map(String::from),
            )
            .collect::<Vec<_>>()),
        q(&deps)
    )
}

fn strings(v: &[&str]) -> Vec<String> {
    v.iter().map(|s| s.to_string()).collect()
}

/// A lossless replay through two hosts: the recording's producers on host A, alignment,
/// navigation filter and recorder on host B, the halves joined only by their bridges over the
/// veth link (credit-based flow control, docs/bridge.md). Every navigation solution, filter
/// status and alignment payload host B's services publish (taken by lossless subscribers on
/// B, as `ldvnav run --services` takes them) is byte for byte, in the recordings' codec, the
/// offline run's on the same recording (`ldvnav run`), as on one host.
#[test]
fn replay_through_two_hosts_is_byte_identical_to_offline() {
    let Some(h) = hosts("r") else { return };
    let dir = std::env::temp_dir().join(format!("ldvnav-bridge-r-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (scn, sensors) = common::smoke_paths();
    let rec = dir.join("smoke.mcap");
    let off = dir.join("offline.mcap");
    common::ok(
        Command::new(bin())
            .args(["sim", "--scenario", &scn, "--out"])
            .arg(&rec),
    );
    common::ok(
        Command::new(bin())
            .args([
                "run",
                "--mode",
                "ldv-beam",
                "--sensors",
                &sensors,
                "--input",
            ])
            .arg(&rec)
            .arg("--out")
            .arg(&off),
    );
    let [lat, lon, height] = start_of(&rec);
    let bridge = bridge_bin().display().to_string();
    let (rec_s, stats_a, stats_b, drive) = (
        rec.display().to_string(),
        dir.join("bridge-a.json").display().to_string(),
        dir.join("bridge-b.json").display().to_string(),
        dir.join("drive.mcap").display().to_string(),
    );
    let (ep_a, ep_b) = (
        format!("tcp/{}:7447", h.a.addr),
        format!("tcp/{}:7448", h.b.addr),
    );
    let head = |d: &str| {
        format!(
            "domain = \"x\"\ndelivery = \"lossless\"\nlog_dir = {:?}\n\n",
            dir.join(d).display().to_string()
        )
    };
    // Host A: the bridge first (subscribed before a sample exists), then the producers, each
    // waiting for its one local consumer, the bridge, which waits for host B's credit.
    let acq = |s: &str| {
        strings(&[
            "service",
            s,
            "--source",
            "replay",
            "--input",
            &rec_s,
            "--speed",
            "max",
            "--wait-subscribers",
            "1",
        ])
    };
    let text_a = head("a")
        + &replay_service(
            "bridge-a",
            &bridge,
            &strings(&[
                "service",
                "--vehicle",
                "vehicle",
                "--listen",
                &ep_a,
                "--out",
                "imu/increments",
                "--out",
                "ldv/doppler",
                "--stats",
                &stats_a,
            ]),
            &[],
        )
        + &replay_service("imu-acq", bin(), &acq("imu-acq"), &["bridge-a"])
        + &replay_service("ldv-acq", bin(), &acq("ldv-acq"), &["bridge-a"]);
    // Host B: the consumers as `ldvnav run --services` starts them, the recorder, and last
    // the bridge, which grants credit once all three listen to each sensor stream.
    let nav = |s: &str| {
        strings(&[
            "service",
            s,
            "--mode",
            "ldv-beam",
            &format!("--start-lat-deg={lat}"),
            &format!("--start-lon-deg={lon}"),
            &format!("--start-height-m={height}"),
            "--sensors",
            &sensors,
        ])
    };
    let text_b = head("b")
        + &replay_service(
            "recorder",
            bin(),
            &strings(&["service", "recorder", "--out", &drive]),
            &[],
        )
        + &replay_service("align", bin(), &nav("align"), &["recorder"])
        + &replay_service("navfilter", bin(), &nav("navfilter"), &["align"])
        + &replay_service(
            "bridge-b",
            &bridge,
            &strings(&[
                "service",
                "--vehicle",
                "vehicle",
                "--listen",
                &ep_b,
                "--connect",
                &ep_a,
                "--in",
                "imu/increments",
                "--in",
                "ldv/doppler",
                "--wait-subscribers",
                "3",
                "--stats",
                &stats_b,
            ]),
            &["recorder", "align", "navfilter"],
        );
    for d in ["a", "b"] {
        std::fs::create_dir_all(dir.join(d)).unwrap();
    }
    let (ca, cb) = (dir.join("replay-a.toml"), dir.join("replay-b.toml"));
    std::fs::write(&ca, text_a).unwrap();
    std::fs::write(&cb, text_b).unwrap();
    let (da, db) = (
        Scratch(Domain::unique("rpa")),
        Scratch(Domain::unique("rpb")),
    );
    let epoch = ldvnav_bus::monotonic_ns();
    let mut b = up_in(&h.b.ns, &cb, &db.0, epoch);
    wait_running(&db.0, 4);
    // What host B's services publish, taken as `ldvnav run --services` takes it: lossless
    // subscribers, there before the first sample (host A is not started yet).
    let bus = ldvnav_bus::Bus::open("test-replay", &db.0, Delivery::Lossless).unwrap();
    let nav = ldvnav_bus::Sub::<ldvnav_bus::catalogue::Nav>::new(&bus).unwrap();
    let stat = ldvnav_bus::Sub::<ldvnav_bus::catalogue::FilterStatusTopic>::new(&bus).unwrap();
    let align = ldvnav_bus::Sub::<ldvnav_bus::catalogue::Align>::new(&bus).unwrap();
    let mut a = up_in(&h.a.ns, &ca, &da.0, epoch);
    let (mut navs, mut statuses, mut aligns) = (Vec::new(), Vec::new(), Vec::new());
    let mut drain = || {
        let mut got = false;
        while let Ok(Some(s)) = nav.try_recv() {
            navs.push(s.value);
            got = true;
        }
        while let Ok(Some(s)) = stat.try_recv() {
            statuses.push(s.value);
            got = true;
        }
        while let Ok(Some(s)) = align.try_recv() {
            aligns.push(s.value);
            got = true;
        }
        let _ = (nav.take_events(), stat.take_events(), align.take_events());
        got
    };
    // Until host B's navigation filter has ended on its own (the end of the recording came
    // through the link: host A's producers left, bridge-b's publishers with them) and every
    // output it published is taken.
    let t0 = std::time::Instant::now();
    let state = |d: &Domain, id: &str| {
        status(d)["services"]
            .as_array()
            .and_then(|v| v.iter().find(|s| s["id"] == id).cloned())
            .map(|s| s["state"].as_str().unwrap_or("?").to_string())
            .unwrap_or_default()
    };
    let mut last_look = std::time::Instant::now();
    loop {
        if drain() {
            continue;
        }
        std::thread::sleep(Duration::from_millis(5));
        if last_look.elapsed() < Duration::from_millis(500) {
            continue;
        }
        last_look = std::time::Instant::now();
        let st = state(&db.0, "navfilter");
        if st == "finished" && !drain() {
            break;
        }
        if t0.elapsed() > Duration::from_secs(300) || st == "failed" || st == "stopped" {
            let (ta, tb) = (a.stop_text(), b.stop_text());
            panic!(
                "host B's navigation filter did not finish ({st}); bridge-a {}, bridge-b {}\n\
                 host A:\n{ta}\nhost B:\n{tb}",
                bridge_stats(&dir, "bridge-a.json"),
                bridge_stats(&dir, "bridge-b.json")
            );
        }
    }
    let replay_s = t0.elapsed().as_secs_f64();
    // The bridges rewrite their counters every second: the last file has every sample.
    std::thread::sleep(Duration::from_millis(1500));
    let stats_b = bridge_stats(&dir, "bridge-b.json");
    let (_ta, tb) = (a.stop_text(), b.stop_text());
    // The bytes the offline run wrote against the same codec's bytes of what host B published.
    let encode = |v: &dyn Fn(&mut Vec<u8>), out: &mut Vec<Vec<u8>>| {
        let mut b = Vec::new();
        v(&mut b);
        out.push(b);
    };
    let mut y: std::collections::BTreeMap<String, Vec<Vec<u8>>> = Default::default();
    for n in &navs {
        encode(
            &|b| n.encode(b),
            y.entry("/nav/solution".into()).or_default(),
        );
    }
    for n in &statuses {
        encode(
            &|b| n.encode(b),
            y.entry("/nav/filter_status".into()).or_default(),
        );
    }
    for n in &aligns {
        encode(
            &|b| n.encode(b),
            y.entry("/align/solution".into()).or_default(),
        );
    }
    let x = messages(&off);
    println!(
        "replay through two hosts: {replay_s:.1} s; {} solutions offline, {} from host B; \
         bridge-b {stats_b}",
        x.get("/nav/solution").map_or(0, Vec::len),
        navs.len()
    );
    let empty = Vec::new();
    for topic in ["/nav/solution", "/nav/filter_status", "/align/solution"] {
        let (p, q) = (
            x.get(topic).unwrap_or(&empty),
            y.get(topic).unwrap_or(&empty),
        );
        assert!(!p.is_empty(), "offline {topic}: nothing");
        if let Some(i) = (0..p.len().min(q.len())).find(|&i| p[i] != q[i]) {
            panic!(
                "{topic}: message {i} of {} differs; bridge-b {stats_b}\nhost B:\n{tb}",
                p.len()
            );
        }
        assert_eq!(
            p.len(),
            q.len(),
            "{topic}: message count; bridge-b {stats_b}\nhost B:\n{tb}"
        );
    }
    // Lossless: nothing lost, expired or refused on the way.
    for t in stats_b["topics"].as_array().into_iter().flatten() {
        for k in ["lost", "expired", "refused", "duplicates"] {
            assert_eq!(t[k], 0, "bridge-b {}: {k}: {t}", t["topic"]);
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}
