//! The set file's real-time keys against the kernel: a small set of shell services started by
//! the supervisor, their scheduling read back from /proc (the kernel's own account, not the
//! supervisor's), and what `ctl status` says was applied or refused.

use std::path::Path;
use std::time::{Duration, Instant};

use ldvnav_bus::Domain;
use ldvnav_supervisor::{Background, CtlCommand, Options, ServiceSet, split_rt};

/// `Name:\tvalue` of /proc/PID/status.
fn status_field(pid: u32, name: &str) -> String {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    s.lines()
        .find_map(|l| l.strip_prefix(&format!("{name}:")))
        .unwrap_or_else(|| panic!("no {name} in /proc/{pid}/status"))
        .trim()
        .to_string()
}

/// (rt_priority, policy) of /proc/PID/stat (fields 40 and 41; policy 1 is SCHED_FIFO).
fn sched_of(pid: u32) -> (u32, u32) {
    let s = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    // Fields from the third on, after the parenthesised command name.
    let f: Vec<&str> = s[s.rfind(')').unwrap() + 2..].split_whitespace().collect();
    (f[40 - 3].parse().unwrap(), f[41 - 3].parse().unwrap())
}

fn timer_slack_ns(pid: u32) -> u64 {
    std::fs::read_to_string(format!("/proc/{pid}/timerslack_ns"))
        .unwrap()
        .trim()
        .parse()
        .unwrap()
}

/// The first child of `pid` (the shell's `sleep`): it must carry what its parent was given.
fn child_of(pid: u32) -> u32 {
    let t0 = Instant::now();
    loop {
        let c =
            std::fs::read_to_string(format!("/proc/{pid}/task/{pid}/children")).unwrap_or_default();
        if let Some(c) = c.split_whitespace().next() {
            return c.parse().unwrap();
        }
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "{pid} started no child"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// (pid, status message) of every service once all run.
fn running(domain: &Domain) -> Vec<(String, u32, String)> {
    let t0 = Instant::now();
    loop {
        if let Ok(rows) = ldvnav_supervisor::status_rows(domain, Duration::from_secs(2)) {
            let rows: Vec<_> = rows
                .iter()
                .filter(|r| r.service_id() != ldvnav_supervisor::NAV_ROW_ID)
                .map(|r| (r.service_id(), r.pid, r.message()))
                .collect();
            if rows.len() == 2 && rows.iter().all(|r| r.1 != 0) {
                return rows;
            }
        }
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "the set did not start"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn applies_affinity_policy_and_slack_and_reports_refusals() {
    // Allowed CPUs of this process: the service is pinned to the last one (a CPU the test
    // may use), the other asks for one no machine here has.
    let own = status_field(std::process::id(), "Cpus_allowed_list");
    let last = rustix::thread::sched_getaffinity(None).unwrap();
    let last = (0..rustix::thread::CpuSet::MAX_CPU)
        .rev()
        .find(|&c| last.is_set(c))
        .unwrap();
    let sh = |id: &str, keys: &str| {
        format!(
            "[[service]]\nid = {id:?}\nbinary = \"/bin/sh\"\n\
             args = [\"-c\", \"sleep 60 & wait\"]\nreadiness = \"spawned\"\n\
             heartbeat_timeout_ms = 0\nrestart = \"never\"\nstop_grace_ms = 2000\n{keys}\n"
        )
    };
    let text = sh(
        "pinned",
        &format!("cpu_affinity = [{last}]\nsched_fifo_priority = 10\ntimer_slack_ns = 1000"),
    ) + &sh("nowhere", "cpu_affinity = [1023]");
    let set = ServiceSet::parse(&text, Path::new("/")).unwrap();
    let domain = Domain::unique("rt");
    let sup = Background::start(
        set,
        Options {
            domain: Some(domain.clone()),
            ..Options::default()
        },
    );
    let rows = running(&domain);
    let table = ldvnav_supervisor::ctl(&domain, &CtlCommand::Status, Duration::from_secs(5));
    // Read everything before stopping, assert after: a failed assertion still stops the set.
    let pinned = rows.iter().find(|r| r.0 == "pinned").unwrap().clone();
    let nowhere = rows.iter().find(|r| r.0 == "nowhere").unwrap().clone();
    let (pid, kid) = (pinned.1, child_of(pinned.1));
    let seen = [pid, kid].map(|p| {
        (
            status_field(p, "Cpus_allowed_list"),
            sched_of(p),
            timer_slack_ns(p),
        )
    });
    let nowhere_cpus = status_field(nowhere.1, "Cpus_allowed_list");
    let still_running = !sup.is_finished();
    let t_stop = ldvnav_bus::monotonic_ns();
    let report = sup.stop().unwrap();
    domain.remove_leftovers();

    let (rt, command) = split_rt(&pinned.2);
    let rt = rt.unwrap_or_else(|| panic!("no real-time outcome in {:?}", pinned.2));
    assert!(command.starts_with("/bin/sh -c"), "{command}");
    assert!(
        rt.contains(&format!("cpu_affinity=[{last}] applied")),
        "{rt}"
    );
    let fifo = rt.contains("sched_fifo_priority=10 applied");
    for (cpus, (prio, policy), slack) in &seen {
        assert_eq!(cpus, &last.to_string());
        // SCHED_FIFO needs CAP_SYS_NICE (or RLIMIT_RTPRIO): where it is refused, the status
        // must say so and the process must run as SCHED_OTHER; where applied, the kernel
        // must show it in the service and in the child it started.
        // The kernel gives a SCHED_FIFO task no timer slack at all, whatever it asked for:
        // the status must say the key is superseded, not applied.
        if fifo {
            assert_eq!((*prio, *policy), (10, 1), "{rt}");
            assert_eq!(*slack, 0);
            assert!(
                rt.contains("timer_slack_ns=1000 superseded (0 in effect)"),
                "{rt}"
            );
        } else {
            assert_eq!(*slack, 1000);
            assert!(rt.contains("timer_slack_ns=1000 applied"), "{rt}");
            assert!(
                rt.contains("sched_fifo_priority=10 refused (E"),
                "neither applied nor refused: {rt}"
            );
            assert_eq!((*prio, *policy), (0, 0), "{rt}");
        }
    }
    // A CPU the machine lacks: refused with the kernel's EINVAL, the service runs on the CPUs
    // it would have had anyway, and the set keeps running.
    let (rt, _) = split_rt(&nowhere.2);
    assert_eq!(rt, Some("cpu_affinity=[1023] refused (EINVAL (22))"));
    assert_eq!(nowhere_cpus, own);
    assert!(still_running);
    assert!(
        !report
            .events
            .iter()
            .any(|e| e.t_ns < t_stop
                && matches!(e.kind, ldvnav_supervisor::EventKind::Exited { .. })),
        "{:?}",
        report.events
    );
    let table = table.unwrap();
    let section = table
        .split_once("real-time")
        .unwrap_or_else(|| panic!("no real-time section in:\n{table}"))
        .1;
    assert!(
        section
            .lines()
            .any(|l| l.split_whitespace().collect::<Vec<_>>()
                == [
                    "nowhere",
                    "cpu_affinity=[1023]",
                    "refused",
                    "(EINVAL",
                    "(22))"
                ]),
        "{table}"
    );
}

/// The refusal path on a machine where SCHED_FIFO is allowed: a supervisor started from a
/// thread without CAP_SYS_NICE in its effective set (capabilities are per thread, and a new
/// thread and a forked child inherit its sets) is refused with EPERM wherever RLIMIT_RTPRIO
/// is 0, as on a vehicle computer where the set runs as an ordinary user.
#[test]
fn reports_a_refused_sched_fifo_and_keeps_the_service() {
    use rustix::process::{Resource, getrlimit, setrlimit};
    use rustix::thread::{CapabilitySet, capabilities, set_capabilities};
    // Without CAP_SYS_NICE the soft RLIMIT_RTPRIO is the highest priority allowed: 0 (the
    // usual default) makes every SCHED_FIFO request EPERM. Lowering a soft limit is always
    // allowed; the other test's services keep CAP_SYS_NICE, which ignores the limit.
    let mut rtprio = getrlimit(Resource::Rtprio);
    rtprio.current = Some(0);
    setrlimit(Resource::Rtprio, rtprio).unwrap();
    let text = "[[service]]\nid = \"fifo\"\nbinary = \"/bin/sh\"\n\
                args = [\"-c\", \"sleep 60 & wait\"]\nreadiness = \"spawned\"\n\
                heartbeat_timeout_ms = 0\nrestart = \"never\"\nsched_fifo_priority = 10\n\
                timer_slack_ns = 1000\n";
    let set = ServiceSet::parse(text, Path::new("/")).unwrap();
    let domain = Domain::unique("rtno");
    let d = domain.clone();
    let sup = std::thread::spawn(move || {
        let mut caps = capabilities(None).unwrap();
        caps.effective.remove(CapabilitySet::SYS_NICE);
        set_capabilities(None, caps).unwrap();
        Background::start(
            set,
            Options {
                domain: Some(d),
                ..Options::default()
            },
        )
    })
    .join()
    .unwrap();
    // This thread keeps its own capabilities.
    assert!(
        capabilities(None)
            .unwrap()
            .effective
            .contains(CapabilitySet::SYS_NICE)
    );
    let t0 = Instant::now();
    let (pid, message) = loop {
        let rows = ldvnav_supervisor::status_rows(&domain, Duration::from_secs(2)).ok();
        if let Some(r) = rows.as_ref().and_then(|r| r.iter().find(|r| r.pid != 0)) {
            break (r.pid, r.message());
        }
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "the set did not start"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    let kid = child_of(pid);
    let seen = [pid, kid].map(|p| (sched_of(p), timer_slack_ns(p)));
    let still_running = !sup.is_finished();
    sup.stop().unwrap();
    domain.remove_leftovers();
    assert_eq!(
        split_rt(&message).0,
        Some("sched_fifo_priority=10 refused (EPERM (1)), timer_slack_ns=1000 applied"),
        "{message}"
    );
    // SCHED_OTHER, and the slack that a SCHED_OTHER task does get.
    assert_eq!(seen, [((0, 0), 1000); 2]);
    assert!(still_running);
}
