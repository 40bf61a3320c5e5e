//! `ldvnav up` and `ldvnav ctl` through the real binary: checking service-set files, running a
//! set of plain programs (readiness "spawned"), and stopping it by `ctl stop` or SIGTERM.

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use ldvnav_bus::{Delivery, Domain};

mod common;
use common::set::Collector;
use common::supervised::{
    Scratch, ctl, up, vehicle_set, wait_exit, wait_ready, wait_running, write_set,
};
use common::{adaptive_speed, bin, root};

/// Two long sleepers, `b` after `a`.
const SLEEPERS: &str = r#"
[[service]]
id = "a"
binary = "sleep"
args = ["60"]
readiness = "spawned"
stop_grace_ms = 500
[[service]]
id = "b"
binary = "sleep"
args = ["60"]
depends_on = ["a"]
readiness = "spawned"
stop_grace_ms = 500
"#;

fn pid_alive(pid: &str) -> bool {
    Path::new("/proc").join(pid).exists()
}

fn pids(table: &str) -> Vec<String> {
    // The service rows: after the header, up to the blank line before the command lines.
    table
        .lines()
        .skip(1)
        .take_while(|l| !l.trim().is_empty())
        .filter_map(|l| l.split_whitespace().nth(1).map(String::from))
        .collect()
}

/// `up --check` of a shipped set file: it passes, and the position of each service in the
/// start order it prints.
fn checked_start_order(file: &str) -> impl Fn(&str) -> usize {
    let out = Command::new(bin())
        .args(["up", "--check", "--config"])
        .arg(root().join(file))
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{file}: {text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    move |id: &str| {
        text.find(&format!("  {id} "))
            .unwrap_or_else(|| panic!("{id}: {text}"))
    }
}

#[test]
fn check_accepts_the_vehicle_set_in_dependency_order() {
    let at = checked_start_order("config/vehicle.toml");
    // Recorder first, then the consumers, the producers last: every consumer listens before
    // the first sample is published.
    assert!(at("recorder") < at("align") && at("align") < at("navfilter"));
    assert!(at("navfilter") < at("imu-acq") && at("navfilter") < at("ldv-acq"));
}

/// The GNSS vehicle set checks too, with its gps-acq after the consumers like the other
/// producers.
#[test]
fn check_accepts_the_gnss_vehicle_set() {
    let at = checked_start_order("config/vehicle-gnss.toml");
    assert!(at("navfilter") < at("gps-acq") && at("align") < at("gps-acq"));
}

#[test]
fn check_names_every_problem_and_exits_2() {
    let f = write_set(
        "bad",
        r#"
        domain = "has space"
        [[service]]
        id = "a"
        binary = "no-such-binary-anywhere"
        depends_on = ["ghost"]
        restrat = "always"
        [[service]]
        id = "b"
        binary = "sleep"
        backoff_ms = "fast"
        "#,
    );
    let out = Command::new(bin())
        .args(["up", "--check", "--config"])
        .arg(&f)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    for needle in [
        "domain",
        "unknown key `restrat`",
        "unknown dependency `ghost`",
        "`no-such-binary-anywhere` not found",
        "service `b`",
        "5 problem(s)",
    ] {
        assert!(err.contains(needle), "missing {needle:?} in:\n{err}");
    }
}

#[test]
fn up_runs_until_ctl_stop_and_restart_replaces_the_process() {
    let scratch = Scratch(Domain::unique("upctl"));
    let d = &scratch.0;
    let f = write_set("ctl", SLEEPERS);
    let mut child = up(&f, d);
    let table = wait_ready(d, 2);
    let before = pids(&table);
    let out = ctl(d, &["restart", "b"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let after = pids(&wait_ready(d, 2));
    assert_eq!(before[0], after[0], "a untouched");
    assert_ne!(before[1], after[1], "b has a new process");
    assert!(!pid_alive(&before[1]));
    let out = ctl(d, &["restart", "nope"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("unknown service `nope`"),
        "{err}"
    );

    assert!(ctl(d, &["stop"]).status.success());
    assert!(wait_exit(&mut child).success());
    for p in &after {
        assert!(!pid_alive(p), "service {p} outlived the set");
    }
    let out = ctl(d, &["status"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("no supervisor"),
        "{err}"
    );
}

#[test]
fn up_stops_the_set_on_sigterm() {
    let scratch = Scratch(Domain::unique("upterm"));
    let d = &scratch.0;
    let f = write_set("term", SLEEPERS);
    let mut child = up(&f, d);
    let services = pids(&wait_ready(d, 2));
    let kill = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(kill.success());
    assert!(wait_exit(&mut child).success());
    for p in &services {
        assert!(!pid_alive(p), "service {p} outlived the set");
    }
}

#[test]
fn up_ends_when_every_service_has_ended() {
    let scratch = Scratch(Domain::unique("upend"));
    let d = &scratch.0;
    let f = write_set(
        "end",
        r#"
        [[service]]
        id = "once"
        binary = "true"
        readiness = "spawned"
        restart = "never"
        "#,
    );
    let mut child = up(&f, d);
    assert!(wait_exit(&mut child).success());
}

#[test]
fn a_second_supervisor_in_the_domain_is_refused() {
    let scratch = Scratch(Domain::unique("uptwo"));
    let d = &scratch.0;
    let f = write_set("two", SLEEPERS);
    let mut first = up(&f, d);
    wait_ready(d, 2);
    let second = Command::new(bin())
        .args(["up", "--quiet", "--domain", &d.name, "--config"])
        .arg(&f)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&second.stderr);
    assert_eq!(second.status.code(), Some(3), "{err}");
    assert!(err.contains("another supervisor already runs"), "{err}");
    assert!(ctl(d, &["stop"]).status.success());
    assert!(wait_exit(&mut first).success());
}

#[test]
fn services_do_not_outlive_a_killed_supervisor_and_a_new_one_takes_over() {
    let scratch = Scratch(Domain::unique("upkill"));
    let d = &scratch.0;
    let f = write_set("kill", SLEEPERS);
    let mut first = up(&f, d);
    let orphans = pids(&wait_ready(d, 2));
    first.kill().unwrap();
    first.wait().unwrap();
    let t0 = Instant::now();
    while orphans.iter().any(|p| pid_alive(p)) {
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "services outlived the supervisor"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    // The dead supervisor's control server is cleaned up by the next one.
    let mut second = up(&f, d);
    wait_ready(d, 2);
    assert!(ctl(d, &["stop"]).status.success());
    assert!(wait_exit(&mut second).success());
}

#[test]
fn a_configuration_error_exit_is_not_restarted() {
    let scratch = Scratch(Domain::unique("upexit2"));
    let d = &scratch.0;
    let f = write_set(
        "exit2",
        r#"
        [[service]]
        id = "misconfigured"
        binary = "sh"
        args = ["-c", "sleep 0.2; exit 2"]
        readiness = "spawned"
        restart = "always"
        "#,
    );
    let mut child = up(&f, d);
    assert!(wait_exit(&mut child).success());
    let err = child.stderr_text();
    assert_eq!(err.matches("not restarted").count(), 1, "{err}");
    assert!(!err.contains("Spawned"), "{err}");
}

/// The vehicle set at up to 20× real time (less on a loaded machine), navigating, survives kill -9 of each service in turn:
/// the supervisor restarts it, navigation goes on (the navigation filter resumes from its
/// snapshot), and the recorder — killed first, so that its replacement records the rest —
/// finds no sample lost within any producer's life (a killed producer's downtime is not a
/// gap: its replacement is another publisher).
#[test]
fn the_vehicle_set_survives_kill_9_of_each_service() {
    let scratch = Scratch(Domain::unique("vehkill"));
    let d = &scratch.0;
    let dir = std::env::temp_dir().join(format!("ldvnav-up-{}-veh", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let speed = adaptive_speed(20, 4);
    let text =
        vehicle_set(&dir).replace("\"--speed\", \"1\"", &format!("\"--speed\", \"{speed}\""));
    // Wall-time limits only catch a set that stopped: three times the nominal duration.
    let wall = |sensor_s: f64| Duration::from_secs_f64(10.0 + 3.0 * sensor_s / speed as f64);
    let f = write_set("veh", &text);
    let mut col = Collector::on(d, Delivery::Live);
    let mut child = up(&f, d);
    let ids = [
        "recorder",
        "imu-acq",
        "ldv-acq",
        "align",
        "navfilter",
        "viz",
    ];
    let last_nav = |c: &Collector| c.navs.last().map_or(0, |n| n.t_ns);
    // Navigating (the smoke drive's hand-over is at 91 s of sensor time).
    let t_up = Instant::now();
    assert!(
        col.collect_until(wall(100.0), |c| last_nav(c) >= 100_000_000_000),
        "never navigated"
    );
    eprintln!(
        "navigating after {:.1} s: {} solutions",
        t_up.elapsed().as_secs_f64(),
        col.navs.len()
    );
    let mut restart_ms = Vec::new();
    let mut nav_gaps = Vec::new();
    for id in ids {
        let row = |t: &str| -> Vec<String> {
            t.lines()
                .find(|l| l.starts_with(id))
                .unwrap()
                .split_whitespace()
                .map(String::from)
                .collect()
        };
        let old = row(&wait_running(d, ids.len()))[1].clone();
        col.collect_for(Duration::from_millis(1));
        let (t_kill, n_before) = (last_nav(&col), col.navs.len());
        let t0 = Instant::now();
        assert!(
            Command::new("kill")
                .args(["-9", &old])
                .status()
                .unwrap()
                .success()
        );
        loop {
            let out = ctl(d, &["status"]);
            let r = row(&String::from_utf8_lossy(&out.stdout));
            if r[1] != old && (r[2] == "ready" || r[2] == "degraded") {
                break;
            }
            assert!(t0.elapsed() < Duration::from_secs(10), "{id} not back");
            std::thread::sleep(Duration::from_millis(5));
        }
        restart_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        // Navigation goes on: 2 s of sensor time past the kill.
        assert!(
            col.collect_until(wall(2.0), |c| last_nav(c) >= t_kill + 2_000_000_000),
            "{id}: navigation did not resume"
        );
        let gap = col.navs[n_before..]
            .iter()
            .fold((t_kill, 0u64), |(prev, g), n| {
                (n.t_ns.max(prev), g.max(n.t_ns.saturating_sub(prev)))
            })
            .1;
        nav_gaps.push((id, gap as f64 * 1e-9));
    }
    assert!(ctl(d, &["stop"]).status.success());
    assert!(wait_exit(&mut child).success());
    let err = std::fs::read_to_string(dir.join("recorder.log")).unwrap();
    // The second recorder's summary at its clean stop: every producer restart seen, nothing
    // lost within any producer's life.
    assert!(err.contains("0 gaps (0 samples lost)"), "{err}");
    // The navigation filter, killed and resumed from its snapshot, re-navigated from the
    // snapshot's instant; the recording still holds one solution and one filter status per
    // sensor instant.
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    files.sort();
    assert!(files.len() >= 2, "{files:?}");
    for f in &files {
        let rec = ldvnav_record::read_all(f).unwrap();
        let increasing = |t: Vec<u64>| t.windows(2).all(|w| w[0] < w[1]);
        assert!(
            increasing(rec.nav.iter().map(|n| n.t_ns).collect()),
            "{}: a sensor instant with two solutions",
            f.display()
        );
        assert!(
            increasing(rec.filter_status.iter().map(|n| n.t_ns).collect()),
            "{}: a sensor instant with two filter statuses",
            f.display()
        );
    }
    restart_ms.sort_by(|a, b| a.total_cmp(b));
    eprintln!(
        "kill -9 → replacement READY (seen through ldvnav ctl): {restart_ms:.0?} ms, median {:.0} ms; \
         longest gap in the navigation solution after each kill [s of sensor time]: {nav_gaps:.2?}",
        restart_ms[restart_ms.len() / 2]
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// One file run in two domains at once: `${domain}` in `log_dir` gives each set its own log
/// directory (created owner-only), and `--check` names it.
#[test]
fn each_domain_of_one_file_gets_its_own_log_dir() {
    use std::os::unix::fs::PermissionsExt;
    let s1 = Scratch(Domain::unique("updom"));
    let s2 = Scratch(Domain::unique("updom"));
    let f = write_set(
        "dom",
        &format!("log_dir = \"logs/${{domain}}\"\n{SLEEPERS}"),
    );
    let logs = f.parent().unwrap().join("logs");
    let check = Command::new(bin())
        .args(["up", "--check", "--domain", &s1.0.name, "--config"])
        .arg(&f)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&check.stdout);
    assert!(
        text.contains(&logs.join(&s1.0.name).display().to_string()),
        "{text}"
    );
    let mut a = up(&f, &s1.0);
    let mut b = up(&f, &s2.0);
    wait_ready(&s1.0, 2);
    wait_ready(&s2.0, 2);
    for d in [&s1.0, &s2.0] {
        let dir = logs.join(&d.name);
        for id in ["a", "b"] {
            let log = dir.join(format!("{id}.log"));
            let mode = std::fs::metadata(&log).unwrap().permissions().mode() & 0o777;
            assert_eq!(mode, 0o600, "{}", log.display());
        }
        let mode = std::fs::metadata(&dir).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o700, "{}", dir.display());
    }
    for (d, child) in [(&s1.0, &mut a), (&s2.0, &mut b)] {
        assert!(ctl(d, &["stop"]).status.success());
        assert!(wait_exit(child).success());
    }
    let _ = std::fs::remove_dir_all(&logs);
}

/// A log directory that cannot be made: one error naming it, exit 2, before anything starts
/// (before, every service failed to start with "No such file or directory" and `up` waited at
/// 0/2 ready for ever).
#[test]
fn an_unusable_log_dir_is_one_clear_error() {
    let scratch = Scratch(Domain::unique("uplog"));
    let f = write_set(
        "badlog",
        &format!("log_dir = \"/dev/null/logs\"\n{SLEEPERS}"),
    );
    let mut child = up(&f, &scratch.0);
    let status = wait_exit(&mut child);
    let err = child.stderr_text();
    assert_eq!(status.code(), Some(2), "{err}");
    assert!(err.contains("/dev/null/logs"), "{err}");
    assert_eq!(
        err.lines().filter(|l| !l.trim().is_empty()).count(),
        1,
        "{err}"
    );
}

/// The domain's files: owner-only while the set runs (iceoryx2's management segment, which it
/// creates writable by everyone, included), gone after a clean stop; stale state of the domain
/// (a dead set's leftovers, here a junk segment and a dead node's directory) is removed by the
/// next `up` before it starts.
#[test]
fn the_domain_is_owner_only_and_nothing_is_left_after_a_clean_stop() {
    use std::os::unix::fs::PermissionsExt;
    let scratch = Scratch(Domain::unique("upown"));
    let d = &scratch.0;
    let root = std::path::PathBuf::from(d.root_path());
    let shm = || -> Vec<(String, u32)> {
        std::fs::read_dir("/dev/shm")
            .unwrap()
            .flatten()
            .filter(|e| e.file_name().to_string_lossy().starts_with(&d.prefix()))
            // A segment can vanish between the listing and the stat (iceoryx2 removes its
            // transient ones); only those still there are judged.
            .filter_map(|e| {
                let mode = e.metadata().ok()?.permissions().mode() & 0o777;
                Some((e.file_name().to_string_lossy().into_owned(), mode))
            })
            .collect()
    };
    // Leftovers of a set that died: a segment and a node directory.
    std::fs::create_dir_all(root.join("nodes/dead-node")).unwrap();
    let junk = format!("/dev/shm/{}junk_segment", d.prefix());
    std::fs::write(&junk, [0xffu8; 16]).unwrap();
    let f = write_set("own", SLEEPERS);
    let mut child = up(&f, d);
    // The supervisor removes stale state only when no process of the domain is alive, so
    // this test opens no node of its own (a status client is one) before the junk is gone:
    // under load the client's node came first and the supervisor rightly kept everything.
    let t0 = std::time::Instant::now();
    while Path::new(&junk).exists() && t0.elapsed() < Duration::from_secs(30) {
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(!Path::new(&junk).exists(), "stale segment kept");
    wait_ready(d, 2);
    assert!(
        !root.join("nodes/dead-node").exists(),
        "stale node directory kept"
    );
    let files = shm();
    assert!(!files.is_empty());
    for (name, mode) in &files {
        assert_eq!(mode & 0o077, 0, "{name} is {mode:o}");
    }
    let mode = std::fs::metadata(&root).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode, 0o700, "{}", root.display());
    assert!(ctl(d, &["stop"]).status.success());
    assert!(wait_exit(&mut child).success());
    assert_eq!(shm(), Vec::<(String, u32)>::new(), "left in /dev/shm");
    assert!(!root.exists(), "{} left", root.display());
}

/// `group_access = true` in the set file: the domain directory and the logs are the owner's
/// group's too (0770 / 0660), still nothing for anyone else, and no shared-memory segment is
/// open to others; the services are told so (`LDVNAV_GROUP_ACCESS=1`).
#[test]
fn group_access_in_the_set_file_opens_the_domain_to_the_group_and_no_further() {
    use std::os::unix::fs::PermissionsExt;
    let scratch = Scratch(Domain::unique("upgrp"));
    let d = &scratch.0;
    let root = std::path::PathBuf::from(d.root_path());
    let text = format!(
        "group_access = true\nlog_dir = \"logs-${{domain}}\"\n{}",
        SLEEPERS.replace(
            "binary = \"sleep\"\nargs = [\"60\"]\ndepends_on",
            "binary = \"sh\"\nargs = [\"-c\", \"echo $LDVNAV_GROUP_ACCESS; sleep 60\"]\ndepends_on"
        )
    );
    let f = write_set("grp", &text);
    let logs = f.parent().unwrap().join(format!("logs-{}", d.name));
    let mut child = up(&f, d);
    wait_ready(d, 2);
    let mode = |p: &Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
    let segments: Vec<_> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with(&d.prefix()))
        // Stat while listing: a transient segment removed in between is not judged.
        .filter_map(|e| Some((e.path(), e.metadata().ok()?.permissions().mode() & 0o777)))
        .collect();
    assert!(!segments.is_empty());
    for (p, m) in &segments {
        assert_eq!(m & 0o007, 0, "{} is {:o}", p.display(), m);
    }
    assert_eq!(mode(&root), 0o770, "{}", root.display());
    assert_eq!(mode(&logs), 0o770, "{}", logs.display());
    let b_log = logs.join("b.log");
    assert_eq!(mode(&b_log), 0o660, "{}", b_log.display());
    // The service saw the setting (its log has the echo once it ran).
    let mut said = String::new();
    for _ in 0..200 {
        said = std::fs::read_to_string(&b_log).unwrap_or_default();
        if !said.is_empty() {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    assert_eq!(said.trim(), "1", "b.log: {said:?}");
    assert!(ctl(d, &["stop"]).status.success());
    assert!(wait_exit(&mut child).success());
    std::fs::remove_dir_all(&logs).ok();
}

/// A set started ahead of its shared epoch (the halves of a split set on two hosts share one;
/// a half that comes up first waits seconds for sensor time 0): the producers wait, beating,
/// and are neither taken for hung nor restarted (their lease is 3 s; here they wait 6 s), and
/// then publish from sensor time 0 on.
#[test]
fn producers_waiting_for_the_epoch_are_not_taken_for_hung() {
    let scratch = Scratch(Domain::unique("epochwait"));
    let d = &scratch.0;
    let dir = std::env::temp_dir().join(format!("ldvnav-up-{}-epoch", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let f = write_set("epoch", &vehicle_set(&dir));
    let mut col = Collector::on(d, Delivery::Live);
    let epoch_ns = ldvnav_bus::monotonic_ns() + 6_000_000_000;
    let (child, stderr) = common::supervised::spawn_reading_stderr(
        Command::new(bin())
            .args(["up", "--quiet", "--domain", &d.name, "--config"])
            .arg(&f)
            .env("LDVNAV_EPOCH_NS", epoch_ns.to_string()),
    );
    let mut set = common::supervised::Up::from_parts(child, stderr);
    wait_running(d, 6);
    // Past the epoch by a second of sensor time, judged on the heartbeats' samples_out: the
    // producers have published, so they waited the whole time before it.
    let published = |c: &Collector| {
        ["imu-acq", "ldv-acq"]
            .iter()
            .all(|id| c.last_beat.get(*id).is_some_and(|b| b.samples_out > 100))
    };
    assert!(
        col.collect_until(Duration::from_secs(60), published),
        "the producers did not publish after the epoch: {:?}",
        col.last_beat.keys().collect::<Vec<_>>()
    );
    let out = ctl(d, &["status", "--json"]);
    let status: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let restarts: Vec<(String, u64)> = status["services"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| {
            (
                s["id"].as_str().unwrap_or("?").to_string(),
                s["restarts"].as_u64().unwrap_or(u64::MAX),
            )
        })
        .collect();
    if restarts.iter().any(|(_, n)| *n != 0) {
        panic!("restarts {restarts:?}\n{}", set.stop_text());
    }
    drop(set);
    let _ = std::fs::remove_dir_all(&dir);
}
