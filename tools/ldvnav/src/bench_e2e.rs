//! `ldvnav bench` tables 2 and 3: end-to-end latency of the live service set, and replay
//! throughput of the set and of the offline runner.

use std::collections::HashMap;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use ldvnav_bus::catalogue::{Imu, Nav};
use ldvnav_bus::{Bus, Delivery, Domain, Sub, monotonic_ns};
use ldvnav_supervisor::{ServiceEntry, SetFile};

use crate::bench::percentile;
use crate::services::{checked, service_entry};

/// Where the smoke drive is moving (its first segment is parked) [s]: producers join a set
/// whose sensor clock started this long ago, so alignment starts at once.
const SKIP_TO_S: f64 = 31.0;
/// Alignment window of the benchmark's sensor file [s]: the smoke sheet's own (shorter ones
/// fail the eq-24 geometry on the drive's first straight).
const BENCH_WINDOW_S: f64 = 60.0;

/// CPU time of a process from /proc (user + system) [ns].
fn proc_cpu_ns(pid: u32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let rest = &s[s.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: u64 = f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?;
    let hz = rustix::param::clock_ticks_per_second().max(1);
    Some(ticks * 1_000_000_000 / hz)
}

fn read_stamps(p: &Path) -> Result<HashMap<u64, u64>> {
    let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
    Ok(text
        .lines()
        .skip(1)
        .filter_map(|l| {
            let (a, b) = l.split_once(',')?;
            Some((a.parse().ok()?, b.parse().ok()?))
        })
        .collect())
}

struct E2e {
    p50_us: f64,
    p99_us: f64,
    p999_us: f64,
    n: usize,
    cpu_pct: Vec<(String, f64)>,
    /// The real-time keys the kernel refused, as `ctl status` reports them (`id: summary`).
    rt_refused: Vec<String>,
}

/// Where the latency path's services may run (`cpu_affinity` in the set file).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Placement {
    /// No key: the scheduler's choice.
    Any,
    /// The producers on the first CPU, the navfilter on the last.
    Apart,
    /// The producers and the navfilter all on the last CPU.
    Together,
}

/// The real-time options of one e2e run: the navfilter's `--wake` and the set file's keys
/// for the services on the latency path (imu-acq, ldv-acq, navfilter).
#[derive(Clone, Copy, Debug)]
struct RtRow {
    wake: &'static str,
    timer_slack_ns: Option<u64>,
    placement: Placement,
    sched_fifo_priority: Option<u32>,
}

impl RtRow {
    const EVENT: Self = Self {
        wake: "event",
        timer_slack_ns: None,
        placement: Placement::Any,
        sched_fifo_priority: None,
    };

    fn wake(wake: &'static str) -> Self {
        Self {
            wake,
            ..Self::EVENT
        }
    }

    /// `predictive, timer_slack_ns 1, cpu_affinity apart, sched_fifo_priority 10`.
    fn label(&self) -> String {
        let mut s = self.wake.to_string();
        if let Some(n) = self.timer_slack_ns {
            s.push_str(&format!(", timer_slack_ns {n}"));
        }
        match self.placement {
            Placement::Any => {}
            Placement::Apart => s.push_str(", cpu_affinity: producers / navfilter apart"),
            Placement::Together => s.push_str(", cpu_affinity: all on one CPU"),
        }
        if let Some(p) = self.sched_fifo_priority {
            s.push_str(&format!(", sched_fifo_priority {p}"));
        }
        s
    }

    /// Sets the keys of service `id`'s entry; a service off the latency path keeps none.
    fn apply(&self, id: &str, e: &mut ServiceEntry) {
        let producer = matches!(id, "imu-acq" | "ldv-acq");
        if !producer && id != "navfilter" {
            return;
        }
        let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
        let (first, last) = (0, cpus - 1);
        e.cpu_affinity = match self.placement {
            Placement::Any => None,
            Placement::Apart if producer => Some(vec![first]),
            Placement::Apart | Placement::Together => Some(vec![last]),
        };
        e.timer_slack_ns = self.timer_slack_ns;
        e.sched_fifo_priority = self.sched_fifo_priority;
    }
}

/// A Foxglove viewer on the set: the viz service and a WebSocket client subscribed to every
/// channel it serves (tests/python/foxglove_client.py with the repository's pinned Python).
struct Viewer {
    port: u16,
}

/// The viewer's topics: everything the viz serves.
const VIEWER_TOPICS: [&str; 10] = [
    "/nav/location_fix",
    "/nav/pose",
    "/nav/trajectory",
    "/nav/solution",
    "/nav/filter_status",
    "/ldv/doppler",
    "/imu/increments",
    "/align/solution",
    "/health/heartbeat",
    "/health/log",
];

/// The Python with the pinned clients: `$LDVNAV_PYTHON`, else the repository's .venv.
fn viewer_python(root: &Path) -> Result<std::path::PathBuf> {
    let p = std::env::var_os("LDVNAV_PYTHON")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| root.join(".venv/bin/python"));
    anyhow::ensure!(
        p.exists(),
        "the e2e table's viewer needs the pinned Python clients: {} is missing (run \
         tools/setup-python.sh or set LDVNAV_PYTHON)",
        p.display()
    );
    Ok(p)
}

/// Two hosts' halves of the set in two iceoryx2 domains of this machine, joined only by two
/// bridges over Zenoh on TCP loopback (docs/bridge.md): the software of the hop between two
/// computers (iceoryx2 → Zenoh → TCP → Zenoh → iceoryx2), without a wire's own latency.
struct Bridged {
    /// The `ldvnav-bridge` binary.
    program: std::path::PathBuf,
}

/// The `ldvnav-bridge` next to this `ldvnav`, if it was built.
fn bridge_program() -> Option<std::path::PathBuf> {
    let p = std::env::current_exe()
        .ok()?
        .parent()?
        .join("ldvnav-bridge");
    p.is_file().then_some(p)
}

/// A free TCP port on loopback (the kernel's choice; released for the bridge to take).
fn free_port() -> Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port())
}

fn run_e2e(
    imu_rate_hz: f64,
    rt: RtRow,
    duration_s: f64,
    dir: &Path,
    viewer: Option<Viewer>,
) -> Result<E2e> {
    run_e2e_on(imu_rate_hz, rt, duration_s, dir, viewer, None)
}

fn run_e2e_on(
    imu_rate_hz: f64,
    rt: RtRow,
    duration_s: f64,
    dir: &Path,
    viewer: Option<Viewer>,
    bridged: Option<Bridged>,
) -> Result<E2e> {
    let root = crate::common::repo_root()?;
    let scn_text = std::fs::read_to_string(root.join("config/scenarios/smoke.toml"))?;
    let sen_text = std::fs::read_to_string(root.join("config/sensors/smoke.toml"))?;
    let scn_text = set_key(&scn_text, "imu", "rate_hz", &format!("{imu_rate_hz:.1}"))?;
    let sen_text = set_key(&sen_text, "imu", "rate_hz", &format!("{imu_rate_hz:.1}"))?;
    let sen_text = set_key(
        &sen_text,
        "align",
        "window_s",
        &format!("{BENCH_WINDOW_S:.1}"),
    )?;
    let scn = dir.join(format!("scenario-{imu_rate_hz}.toml"));
    let sen = dir.join(format!("sensors-{imu_rate_hz}.toml"));
    std::fs::write(&scn, scn_text)?;
    std::fs::write(&sen, sen_text)?;
    let imu_stamps = dir.join("imu-stamps.csv");
    let nav_stamps = dir.join("nav-stamps.csv");
    let domain = Domain::unique("e2e");
    // Every exit removes the run's iceoryx2 files, a failed run's too (dropped last).
    let _leftovers = domain.leftovers_guard();
    let bus = Bus::open("bench-e2e", &domain, Delivery::Live)?;
    let nav = Sub::<Nav>::new(&bus)?;
    // Bridged: host A's domain (the producers and bridge-a), with a supervisor of its own;
    // `domain` is host B's.
    let domain_a = bridged.as_ref().map(|_| Domain::unique("e2ea"));
    let _leftovers_a = domain_a.as_ref().map(Domain::leftovers_guard);
    let bus_a = match &domain_a {
        Some(d) => Some(Bus::open("bench-e2e-a", d, Delivery::Live)?),
        None => None,
    };
    let imu = Sub::<Imu>::new(bus_a.as_ref().unwrap_or(&bus))?;
    let s = |x: &Path| x.display().to_string();
    // The live set under the supervisor, as `ldvnav up` runs the vehicle set: the consumers
    // (and the viz), then the producers once they are ready. Never restarted: a service
    // that fails spoils the run, which then fails rather than measure a replacement. Each
    // service's output goes to its log in `dir`, not to the table's terminal.
    let entry = |id: &str, args: Vec<String>, after: &[&str]| -> Result<ServiceEntry> {
        let mut e = ServiceEntry {
            restart: Some("never".into()),
            startup_deadline_ms: Some(20_000),
            stop_grace_ms: Some(10_000),
            ..service_entry(id, "live", args, after)?
        };
        rt.apply(id, &mut e);
        Ok(e)
    };
    let mut services = Vec::new();
    for id in ["navfilter", "align"] {
        let mut a = vec!["--sensors".into(), s(&sen), "--scenario".into(), s(&scn)];
        if id == "navfilter" {
            a.extend([
                "--stamps".into(),
                s(&nav_stamps),
                "--wake".into(),
                rt.wake.into(),
            ]);
        }
        services.push(entry(id, a, &[])?);
    }
    let mut consumers = vec!["navfilter", "align"];
    if let Some(v) = &viewer {
        services.push(entry(
            "viz",
            vec!["--port".into(), v.port.to_string()],
            &[],
        )?);
        consumers.push("viz");
    }
    let mut services_a = Vec::new();
    if let Some(b) = &bridged {
        let (port_a, port_b) = (free_port()?, free_port()?);
        let zenoh = |port: u16| format!("tcp/127.0.0.1:{port}");
        // The bridge is its own binary, with the same service arguments as `ldvnav service`.
        let bridge = |id: &str, args: &[&str]| -> Result<ServiceEntry> {
            let mut argv: Vec<String> = [
                "service",
                "--domain",
                "${domain}",
                "--id",
                "${id}",
                "--delivery",
                "live",
            ]
            .map(String::from)
            .to_vec();
            argv.extend(args.iter().map(|a| a.to_string()));
            Ok(ServiceEntry {
                binary: b.program.display().to_string(),
                args: argv,
                ..entry(id, Vec::new(), &[])?
            })
        };
        let (listen_a, listen_b) = (zenoh(port_a), zenoh(port_b));
        services_a.push(bridge(
            "bridge-a",
            &[
                "--listen",
                &listen_a,
                "--out",
                "imu/increments",
                "--out",
                "ldv/doppler",
            ],
        )?);
        // bridge-b retries its connection until bridge-a listens.
        services.push(bridge(
            "bridge-b",
            &[
                "--listen",
                &listen_b,
                "--connect",
                &listen_a,
                "--in",
                "imu/increments",
                "--in",
                "ldv/doppler",
            ],
        )?);
    }
    // On one host the producers wait for the consumers; split, for bridge-a (host B's set is
    // ready before host A's starts).
    let producers_after: Vec<&str> = if bridged.is_some() {
        vec!["bridge-a"]
    } else {
        consumers.clone()
    };
    for id in ["imu-acq", "ldv-acq"] {
        let mut a = vec![
            "--source".into(),
            "sim".into(),
            "--scenario".into(),
            s(&scn),
            "--speed".into(),
            "1".into(),
        ];
        if id == "imu-acq" {
            a.extend(["--stamps".into(), s(&imu_stamps)]);
        }
        let e = entry(id, a, &producers_after)?;
        match bridged {
            Some(_) => services_a.push(e),
            None => services.push(e),
        }
    }
    let set_file = |d: &Domain, logs: &str, service: Vec<ServiceEntry>| SetFile {
        domain: d.name.clone(),
        delivery: "live".into(),
        log_dir: Some(s(&dir.join(logs))),
        service,
    };
    let file = set_file(&domain, "logs", services);
    // Sensor time SKIP_TO_S is now: the producers, started once the consumers are ready,
    // join the drive where it moves. Both halves of a split set share the epoch, as both
    // hosts' supervisors do with one `LDVNAV_EPOCH_NS`.
    let epoch_ns = monotonic_ns() - (SKIP_TO_S * 1e9) as u64;
    let opts = |d: &Domain| ldvnav_supervisor::Options {
        domain: Some(d.clone()),
        epoch_ns: Some(epoch_ns),
        ..Default::default()
    };
    let supervisor =
        ldvnav_supervisor::Background::start(checked(&file, "the e2e set")?, opts(&domain));
    let supervisor_a = match &domain_a {
        Some(d) => {
            wait_ready(&domain, &supervisor)?;
            let file_a = set_file(d, "logs-a", services_a);
            Some(ldvnav_supervisor::Background::start(
                checked(&file_a, "host A's e2e set")?,
                opts(d),
            ))
        }
        None => None,
    };
    // Alignment first (not measured), then the measurement interval.
    let t_align = Instant::now();
    while nav.try_recv()?.is_none() {
        if supervisor_a.as_ref().is_some_and(|a| a.is_finished()) {
            let why = match supervisor_a.map(|a| a.stop()) {
                Some(Err(e)) => format!("{:#}", anyhow::Error::from(e)),
                _ => "every service ended".into(),
            };
            bail!("host A's e2e set stopped before the set navigated: {why}");
        }
        if supervisor.is_finished() {
            let why = match supervisor.stop() {
                Err(e) => format!("{:#}", anyhow::Error::from(e)),
                Ok(_) => "every service ended".into(),
            };
            bail!("the e2e set stopped before it navigated: {why}");
        }
        if t_align.elapsed() > Duration::from_secs_f64(3.0 * BENCH_WINDOW_S + 30.0) {
            bail!("the set did not start navigating");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    // The first solution comes out before the navfilter has re-navigated its held window
    // (the hand-over); the measurement starts once it is caught up, not during that burst.
    wait_caught_up(&nav, &imu, "the set navigates")?;
    // The viewer connects once the set navigates, and reads everything until the end.
    let mut client = match &viewer {
        Some(v) => {
            let mut c = Command::new(viewer_python(&root)?);
            c.arg(root.join("tests/python/foxglove_client.py"))
                .arg(format!("--url=ws://127.0.0.1:{}", v.port))
                .arg(format!("--timeout-s={}", duration_s + 60.0))
                .stdout(Stdio::null())
                .stderr(Stdio::null());
            for t in VIEWER_TOPICS {
                c.arg(format!("--topic={t}:100000000"));
            }
            let child = c.spawn().context("starting the viewer")?;
            // Connected and subscribed before the measurement starts, and the set caught up
            // with whatever the viewer's start cost it.
            std::thread::sleep(Duration::from_secs(3));
            wait_caught_up(&nav, &imu, "the viewer connected")?;
            Some(child)
        }
        None => None,
    };
    drop(nav);
    drop(imu);
    // The processes measured are the ones the supervisor runs, in start order (consumers,
    // then producers), as `ctl status` lists them.
    let (mut pids, mut rt_refused) = service_pids(&domain)?;
    if let Some(d) = &domain_a {
        let (p, r) = service_pids(d)?;
        pids.extend(p);
        rt_refused.extend(r);
    }
    let cpu0: Vec<Option<u64>> = pids.iter().map(|(_, pid)| proc_cpu_ns(*pid)).collect();
    let w0 = monotonic_ns();
    std::thread::sleep(Duration::from_secs_f64(duration_s));
    let cpu1: Vec<Option<u64>> = pids.iter().map(|(_, pid)| proc_cpu_ns(*pid)).collect();
    let wall = (monotonic_ns() - w0) as f64;
    let cpu_pct = pids
        .iter()
        .zip(cpu0.iter().zip(&cpu1))
        .map(|((id, _), (a, b))| {
            let pct = match (a, b) {
                (Some(a), Some(b)) => 100.0 * (b - a) as f64 / wall,
                _ => f64::NAN,
            };
            (id.clone(), pct)
        })
        .collect();
    if let Some(c) = &mut client {
        let _ = c.kill();
        let _ = c.wait();
    }
    // The supervisor stops the producers first, so the consumers see the end of their input.
    // Split, host A (the producers) stops first.
    let t_stop = monotonic_ns();
    let mut events = Vec::new();
    if let Some(a) = supervisor_a {
        events.extend(a.stop().context("host A's e2e set")?.events);
    }
    events.extend(supervisor.stop().context("the e2e set")?.events);
    drop(bus);
    drop(bus_a);
    // A service that failed or was replaced during the run spoils its figures.
    for e in events.iter().filter(|e| e.t_ns < t_stop) {
        match &e.kind {
            ldvnav_supervisor::EventKind::Exited { how, failure, .. } if *failure => {
                bail!("{} failed during the e2e run ({how})", e.id)
            }
            ldvnav_supervisor::EventKind::Spawned { pid }
                if !pids.iter().any(|(id, p)| *id == e.id && p == pid) =>
            {
                bail!("{} was restarted during the e2e run", e.id)
            }
            _ => {}
        }
    }
    let imu = read_stamps(&imu_stamps)?;
    let nav = read_stamps(&nav_stamps)?;
    let mut lat: Vec<u64> = nav
        .iter()
        .filter(|(_, t_pub)| **t_pub >= w0)
        .filter_map(|(t, &t_nav)| Some(t_nav.saturating_sub(*imu.get(t)?)))
        .collect();
    lat.sort_unstable();
    Ok(E2e {
        p50_us: percentile(&lat, 50.0) / 1e3,
        p99_us: percentile(&lat, 99.0) / 1e3,
        p999_us: percentile(&lat, 99.9) / 1e3,
        n: lat.len(),
        cpu_pct,
        rt_refused,
    })
}

/// Waits until every service of the set in `domain` is ready (its status row has an uptime),
/// or fails if the set stops or takes more than 60 s.
fn wait_ready(domain: &Domain, supervisor: &ldvnav_supervisor::Background) -> Result<()> {
    let t0 = Instant::now();
    loop {
        if supervisor.is_finished() {
            bail!("the e2e set stopped before it was ready");
        }
        if let Ok(rows) = ldvnav_supervisor::status_rows(domain, Duration::from_secs(2)) {
            let services: Vec<_> = rows
                .iter()
                .filter(|r| r.service_id() != ldvnav_supervisor::NAV_ROW_ID)
                .collect();
            if !services.is_empty() && services.iter().all(|r| r.uptime_ms > 0) {
                return Ok(());
            }
        }
        if t0.elapsed() > Duration::from_secs(60) {
            bail!("the e2e set was not ready within 60 s");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// A service's id and pid.
type ServicePid = (String, u32);

/// (id, pid) of every service of the set in `domain`, in start order, from its supervisor's
/// status (`ldvnav ctl status`), an error if one is not running; and the real-time outcome
/// of every service where the kernel refused a key.
fn service_pids(domain: &Domain) -> Result<(Vec<ServicePid>, Vec<String>)> {
    let rows = ldvnav_supervisor::status_rows(domain, Duration::from_secs(10))
        .context("the e2e set's status")?;
    let services: Vec<_> = rows
        .iter()
        .filter(|r| r.service_id() != ldvnav_supervisor::NAV_ROW_ID)
        .collect();
    let pids = services
        .iter()
        .map(|r| match r.pid {
            0 => bail!("{} is not running", r.service_id()),
            pid => Ok((r.service_id(), pid)),
        })
        .collect::<Result<_>>()?;
    let refused = services
        .iter()
        .filter_map(|r| {
            let m = r.message();
            let rt = ldvnav_supervisor::split_rt(&m).0?;
            rt.contains("refused")
                .then(|| format!("{}: {rt}", r.service_id()))
        })
        .collect();
    Ok((pids, refused))
}

/// How close to the newest IMU sample a solution must be for the set to count as caught up
/// [ns]: a few IMU intervals, far below the hand-over's backlog (a whole window).
const CAUGHT_UP_NS: u64 = 50_000_000;

/// Waits until a navigation solution is within [`CAUGHT_UP_NS`] of the newest IMU sample on the
/// bus (both sensor time, so the wait is the same at any load), draining both subscribers.
fn wait_caught_up(nav: &Sub<Nav>, imu: &Sub<Imu>, after: &str) -> Result<()> {
    let t0 = Instant::now();
    let (mut t_imu, mut t_nav) = (0u64, 0u64);
    loop {
        while let Some(s) = imu.try_recv()? {
            t_imu = t_imu.max(s.value.t_ns);
        }
        while let Some(s) = nav.try_recv()? {
            t_nav = t_nav.max(s.value.t_ns);
        }
        if t_imu > 0 && t_nav + CAUGHT_UP_NS >= t_imu {
            return Ok(());
        }
        if t0.elapsed() > Duration::from_secs(120) {
            bail!(
                "the navfilter did not catch up after {after}: solution at {:.3} s, IMU at {:.3} s",
                t_nav as f64 * 1e-9,
                t_imu as f64 * 1e-9
            );
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Replaces `key = …` in section `[section]` of a TOML text.
fn set_key(text: &str, section: &str, key: &str, value: &str) -> Result<String> {
    let mut out = String::new();
    let mut in_sec = false;
    let mut done = false;
    for line in text.lines() {
        let t = line.trim();
        if t.starts_with('[') {
            in_sec = t == format!("[{section}]");
        }
        if in_sec && !done && t.split('=').next().map(str::trim) == Some(key) {
            out.push_str(&format!("{key} = {value}\n"));
            done = true;
        } else {
            out.push_str(line);
            out.push('\n');
        }
    }
    if !done {
        bail!("no {key} in [{section}]");
    }
    Ok(out)
}

/// Table 2's runs: the 200 Hz study of the real-time options (issue 17), the 1000 Hz pair,
/// and the vehicle set's case with a viewer.
fn table_runs() -> Vec<(f64, RtRow, bool)> {
    let slack = |wake| RtRow {
        timer_slack_ns: Some(1),
        ..RtRow::wake(wake)
    };
    let fifo = |r: RtRow| RtRow {
        sched_fifo_priority: Some(RT_PRIORITY),
        ..r
    };
    let placed = |r: RtRow, placement| RtRow { placement, ..r };
    vec![
        (200.0, RtRow::EVENT, false),
        (200.0, RtRow::wake("predictive"), false),
        (200.0, slack("predictive"), false),
        (200.0, placed(slack("predictive"), Placement::Apart), false),
        (
            200.0,
            placed(slack("predictive"), Placement::Together),
            false,
        ),
        (200.0, fifo(slack("predictive")), false),
        (200.0, fifo(slack("event")), false),
        (
            200.0,
            fifo(placed(slack("predictive"), Placement::Apart)),
            false,
        ),
        (1000.0, RtRow::EVENT, false),
        (1000.0, RtRow::wake("predictive"), false),
        (200.0, VEHICLE, true),
    ]
}

/// The SCHED_FIFO priority of the study's rows: above every SCHED_OTHER task, far below the
/// kernel's own real-time threads (which run at 50 and above).
const RT_PRIORITY: u32 = 10;

/// The options config/vehicle.toml gives the latency path (keep the two in step).
const VEHICLE: RtRow = RtRow {
    wake: "event",
    timer_slack_ns: Some(1),
    placement: Placement::Any,
    sched_fifo_priority: Some(RT_PRIORITY),
};

/// Table 2; `only`: the rows whose label contains it (all when None).
pub fn table(duration_s: f64, only: Option<&str>) -> Result<String> {
    let dir = std::env::temp_dir().join(format!("ldvnav-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let mut s = String::from(
        "### 2. End to end, real time: IMU sample published → navigation solution published\n\n\
         | IMU / LDV rate | navfilter wake-up; set-file keys of imu-acq, ldv-acq, navfilter | p50 [µs] | p99 [µs] | p99.9 [µs] | samples | CPU [% of a core]: navfilter, align, imu-acq, ldv-acq |\n\
         |---|---|---|---|---|---|---|\n",
    );
    let mut refusals = Vec::new();
    for (rate, rt, with_viewer) in table_runs() {
        let label = if with_viewer {
            format!(
                "{} (the vehicle set's), Foxglove viewer on the viz (CPU: navfilter, align, viz, imu-acq, ldv-acq)",
                rt.label()
            )
        } else {
            rt.label()
        };
        let row = format!("{rate:.0} Hz {label}");
        if only.is_some_and(|o| !row.contains(o)) {
            continue;
        }
        let viewer = with_viewer
            .then(|| {
                std::net::TcpListener::bind("127.0.0.1:0")
                    .and_then(|l| l.local_addr())
                    .map(|a| Viewer { port: a.port() })
            })
            .transpose()?;
        let r = run_e2e(rate, rt, duration_s, &dir, viewer)?;
        let cpu: Vec<String> = r.cpu_pct.iter().map(|(_, c)| format!("{c:.2}")).collect();
        eprintln!(
            "e2e {row}: p50 {:.1} µs, p99 {:.1} µs, cpu {:?}, refused {:?}",
            r.p50_us, r.p99_us, r.cpu_pct, r.rt_refused
        );
        let mark = if r.rt_refused.is_empty() {
            String::new()
        } else {
            refusals.push(format!("{row}: {}", r.rt_refused.join("; ")));
            " (refused, see below)".to_string()
        };
        s.push_str(&format!(
            "| {rate:.0} / 100 Hz | {label}{mark} | {:.1} | {:.1} | {:.1} | {} | {} |\n",
            r.p50_us,
            r.p99_us,
            r.p999_us,
            r.n,
            cpu.join(", ")
        ));
    }
    s.push_str(&format!(
        "\nThe smoke drive on the simulator in real time, navfilter in the paper's 2-D mode, \
         {duration_s:.0} s measured after a {BENCH_WINDOW_S:.0} s alignment; latency = navfilter's publish stamp of the solution \
         at sensor time t minus imu-acq's publish stamp of the increment at t (one \
         CLOCK_MONOTONIC). The LDV stamps coincide with every other IMU stamp at 200 Hz, so \
         half the solutions also wait for the LDV sample of the same instant (the merge \
         releases the IMU sample before an LDV one only when no LDV sample can come first). \
         The set-file keys (`timer_slack_ns`, `cpu_affinity`, `sched_fifo_priority`, applied by \
         the supervisor at spawn) go to imu-acq, ldv-acq and navfilter; \"apart\": the producers \
         on CPU 0, the navfilter on the last CPU; \"one CPU\": all three on the last. \
         The last row is the vehicle set's own options (config/vehicle.toml) with the viz \
         service and a Foxglove WebSocket viewer (tests/python/foxglove_client.py) subscribed \
         to all its channels, connected before the measurement.\n\n"
    ));
    if !refusals.is_empty() {
        s.push_str(&format!(
            "Refused by the kernel (the row ran without it): {}.\n\n",
            refusals.join("; ")
        ));
    }
    std::fs::remove_dir_all(&dir).ok();
    Ok(s)
}

/// Table 4: the set split over two hosts (two iceoryx2 domains joined by the Zenoh bridges
/// over TCP loopback) beside the single-host set of table 2, and the bridges' CPU.
pub fn bridge_table(duration_s: f64) -> Result<String> {
    let mut s = String::from(
        "### 4. Two hosts over the Zenoh bridge: IMU sample published on host A → navigation \
         solution published on host B\n\n",
    );
    let Some(program) = bridge_program() else {
        s.push_str(
            "Not measured: `ldvnav-bridge` is not next to `ldvnav` (`cargo build --release -p \
             ldvnav-bridge`).\n\n",
        );
        return Ok(s);
    };
    let dir = std::env::temp_dir().join(format!("ldvnav-bench-bridge-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    s.push_str(
        "| set | IMU / LDV rate | p50 [µs] | p99 [µs] | p99.9 [µs] | samples | CPU [% of a core] | \
         bridge CPU per 1 k samples/s [% of a core] |\n|---|---|---|---|---|---|---|---|\n",
    );
    let rate = 200.0;
    let one = run_e2e(rate, RtRow::EVENT, duration_s, &dir, None)?;
    let two = run_e2e_on(
        rate,
        RtRow::EVENT,
        duration_s,
        &dir,
        None,
        Some(Bridged { program }),
    )?;
    // Samples per second through each bridge: the IMU and the LDV stream.
    let through_k = (rate + 100.0) / 1000.0;
    for (label, r) in [
        ("one host (table 2's set)", &one),
        ("two hosts, bridged", &two),
    ] {
        let cpu: Vec<String> = r
            .cpu_pct
            .iter()
            .map(|(id, c)| format!("{id} {c:.2}"))
            .collect();
        let per_k: Vec<String> = r
            .cpu_pct
            .iter()
            .filter(|(id, _)| id.starts_with("bridge"))
            .map(|(id, c)| format!("{id} {:.2}", c / through_k))
            .collect();
        eprintln!(
            "bridge table {label}: p50 {:.1} µs, cpu {:?}",
            r.p50_us, r.cpu_pct
        );
        s.push_str(&format!(
            "| {label} | {rate:.0} / 100 Hz | {:.1} | {:.1} | {:.1} | {} | {} | {} |\n",
            r.p50_us,
            r.p99_us,
            r.p999_us,
            r.n,
            cpu.join(", "),
            if per_k.is_empty() {
                "–".to_string()
            } else {
                per_k.join(", ")
            }
        ));
    }
    s.push_str(&format!(
        "\nTable 2's first row (event wake-up, 2-D mode, {duration_s:.0} s after the \
         alignment) measured again in the same run, then the same set split: imu-acq, ldv-acq \
         and bridge-a in one iceoryx2 domain, bridge-b, align and navfilter in another, the \
         two joined only by Zenoh over TCP on loopback (live: congestion control drop, \
         batched). Two domains on one machine are the honest measure of the hop's software \
         (both halves on one CLOCK_MONOTONIC, so the stamps compare); a real link adds its \
         wire time. Bridge CPU per 1 k samples/s: each bridge's CPU share over the \
         {through_k:.1} k samples/s it carries (IMU and LDV).\n\n"
    ));
    std::fs::remove_dir_all(&dir).ok();
    Ok(s)
}

/// Table 3's gnss-ins row alone, `runs` times over `input` (or the simulated replica drive).
pub fn gnss_ins_row(input: Option<&Path>, runs: usize) -> Result<String> {
    offline_rows(input, runs, &[ldvnav_fusion::Mode::GnssIns])
}

/// Table 3's two offline rows (ldv2d, the paper's filter, and gnss-ins), `runs` times each
/// over `input` (or the simulated replica drive), the runs of the two modes alternated so that
/// a change of load on the machine reaches both.
pub fn offline_table(input: Option<&Path>, runs: usize) -> Result<String> {
    offline_rows(
        input,
        runs,
        &[ldvnav_fusion::Mode::Ldv2d, ldvnav_fusion::Mode::GnssIns],
    )
}

/// The in-memory navigation of table 3's offline rows for `modes`, `runs` times each: the
/// fastest and the median wall time.
fn offline_rows(
    input: Option<&Path>,
    runs: usize,
    modes: &[ldvnav_fusion::Mode],
) -> Result<String> {
    let dir = std::env::temp_dir().join(format!("ldvnav-bench-gi-{}", std::process::id()));
    let rec = match input {
        Some(p) => p.to_path_buf(),
        None => {
            std::fs::create_dir_all(&dir)?;
            let root = crate::common::repo_root()?;
            let rec = dir.join("replica.mcap");
            let mut sim = Command::new(std::env::current_exe()?);
            sim.args(["sim", "--scenario"])
                .arg(root.join("config/scenarios/paper-2018.toml"))
                .arg("--out")
                .arg(&rec)
                .stderr(Stdio::null());
            timed_child(&mut sim, "simulating the replica drive")?;
            rec
        }
    };
    let data = ldvnav_record::read_all(&rec)?;
    let sensor_s = data.imu.last().map_or(0.0, |s| s.t_ns as f64 * 1e-9);
    let start = crate::common::start_of(&data)?;
    let sheet = crate::common::load_sensors(None)?;
    let mut secs = vec![Vec::new(); modes.len()];
    for _ in 0..runs.max(1) {
        for (m, mode) in modes.iter().enumerate() {
            let mut cfg = sheet.to_config(*mode, start, &Default::default());
            // The rows time the paper's 15-state filter, as since the first bench (without a
            // calibration file ldv2d would add the LDV installation states: ≈ 15 % more).
            cfg.ldv.installation_states = false;
            // What table 3 gives each mode: the LDV to the LDV modes, the fixes to gnss-ins.
            let gnss = *mode == ldvnav_fusion::Mode::GnssIns;
            let opts = crate::common::NavOptions {
                gps: if gnss { &data.gps } else { &[] },
                smooth: false,
            };
            let ldv: &[_] = if gnss { &[] } else { &data.ldv };
            let mut count = crate::common::CountOnly::default();
            let (_, t) = crate::bench::timed(|| {
                crate::common::navigate_filtered(cfg, &data.imu, ldv, opts, &mut count)
            })?;
            if count.nav == 0 {
                bail!("mode {mode:?} produced no navigation solution");
            }
            secs[m].push(t);
        }
    }
    if input.is_none() {
        let _ = std::fs::remove_dir_all(&dir);
    }
    let mut s = String::new();
    for (mode, secs) in modes.iter().zip(&mut secs) {
        secs.sort_by(f64::total_cmp);
        let (best, med) = (secs[0], secs[secs.len() / 2]);
        let label = match mode {
            ldvnav_fusion::Mode::GnssIns => {
                "offline, mode gnss-ins (`Fusion`, IMU and GNSS in memory)"
            }
            _ => "offline (`Fusion` in one process, recording in memory)",
        };
        s.push_str(&format!(
            "| {label}, {} runs | fastest {best:.2} / median {med:.2} | {:.0} / {:.0} |\n",
            secs.len(),
            sensor_s / best,
            sensor_s / med
        ));
    }
    s.push_str(&format!(
        "\nSensor time of the drive: {sensor_s:.0} s. The in-memory rows count their \
         navigation solutions without keeping them (`CountOnly`).\n"
    ));
    Ok(s)
}

/// Table 3.
pub fn throughput_table(replica_seeds: u64) -> Result<String> {
    let dir = std::env::temp_dir().join(format!("ldvnav-bench-tp-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let root = crate::common::repo_root()?;
    let rec = dir.join("replica.mcap");
    let exe = std::env::current_exe()?;
    let mut sim = Command::new(&exe);
    sim.args(["sim", "--scenario"])
        .arg(root.join("config/scenarios/paper-2018.toml"))
        .arg("--out")
        .arg(&rec)
        .stderr(Stdio::null());
    let (sim_s, _) = timed_child(&mut sim, "simulating the replica drive")?;
    let rec_data = ldvnav_record::read_all(&rec)?;
    let rec_messages =
        rec_data.imu.len() + rec_data.ldv.len() + rec_data.gps.len() + rec_data.truth.len();
    let sensor_s = rec_data.imu.last().map_or(0.0, |s| s.t_ns as f64 * 1e-9);
    // In-process navigation alone (what `ldvnav run` spends between reading and writing).
    let start = crate::common::start_of(&rec_data)?;
    let sheet = crate::common::load_sensors(None)?;
    let mut cfg = sheet.to_config(ldvnav_fusion::Mode::Ldv2d, start, &Default::default());
    // The paper's 15-state filter, as in every earlier bench (see `offline_rows`).
    cfg.ldv.installation_states = false;
    // The in-memory rows time the navigation: the solutions are counted, not kept (keeping
    // 1.58 M of them is page faults and copies, not navigation; `ldvnav run` keeps them).
    let (_, t_off) = crate::bench::timed(|| {
        crate::common::navigate_filtered(
            cfg,
            &rec_data.imu,
            &rec_data.ldv,
            Default::default(),
            &mut crate::common::CountOnly::default(),
        )
    })?;
    // Mode gnss-ins in memory: the IMU and the fixes, no LDV (issue 20's 10000× target).
    let cfg_gnss = sheet.to_config(ldvnav_fusion::Mode::GnssIns, start, &Default::default());
    let gnss_opts = crate::common::NavOptions {
        gps: &rec_data.gps,
        smooth: false,
    };
    let (_, t_gnss) = crate::bench::timed(|| {
        crate::common::navigate_filtered(
            cfg_gnss,
            &rec_data.imu,
            &[],
            gnss_opts,
            &mut crate::common::CountOnly::default(),
        )
    })?;
    drop(rec_data);
    let mut s = String::from(
        "### 3. Throughput: the 2.2 h replica drive, 2-D mode unless named\n\n\
         | runner | wall [s] | × real time |\n|---|---|---|\n",
    );
    s.push_str(&format!(
        "| `ldvnav sim` (simulate, write MCAP: {} messages) | {sim_s:.2} | {:.0} |\n",
        rec_messages,
        sensor_s / sim_s
    ));
    s.push_str(&format!(
        "| offline (`Fusion` in one process, recording in memory) | {t_off:.2} | {:.0} |\n",
        sensor_s / t_off
    ));
    s.push_str(&format!(
        "| offline, mode gnss-ins (`Fusion`, IMU and GNSS in memory) | {t_gnss:.2} | {:.0} |\n",
        sensor_s / t_gnss
    ));
    // The child runs take the same sheet with the paper's filter named (`never`), as above.
    let mut paper_sheet = sheet.clone();
    paper_sheet.filter.ldv_installation_states =
        ldvnav_fusion::config::InstallationStatesName::Never;
    let sheet_path = dir.join("sensors-paper-filter.toml");
    std::fs::write(&sheet_path, toml::to_string(&paper_sheet)?)
        .with_context(|| format!("writing {}", sheet_path.display()))?;
    for (label, mode, services) in [
        ("`ldvnav run` (read, navigate, write MCAP)", "ldv2d", false),
        (
            "`ldvnav run --mode gnss-ins` (read, navigate, write MCAP)",
            "gnss-ins",
            false,
        ),
        (
            "`ldvnav run --services` (4 processes over iceoryx2, lossless; read and write included)",
            "ldv2d",
            true,
        ),
    ] {
        let mut c = Command::new(&exe);
        c.args(["run", "--mode", mode, "--input"])
            .arg(&rec)
            .arg("--sensors")
            .arg(&sheet_path)
            .arg("--out")
            .arg(dir.join("nav.mcap"))
            .stderr(Stdio::null());
        if services {
            c.arg("--services");
        }
        let (secs, _) = timed_child(&mut c, label)?;
        s.push_str(&format!(
            "| {label} | {secs:.2} | {:.0} |\n",
            sensor_s / secs
        ));
    }
    s.push_str(&format!(
        "\nSensor time of the drive: {sensor_s:.0} s. The two in-memory rows count their \
         solutions without keeping them (`CountOnly`). Targets: offline ≥ 10000× (both modes), \
         `ldvnav run` ≥ 5000×, multiprocess ≥ 2000×, `ldvnav sim` ≤ 4 s.\n\n"
    ));
    if replica_seeds > 0 {
        let mut c = Command::new(&exe);
        c.current_dir(&root)
            .args(["replica", "--seeds", &replica_seeds.to_string(), "--out"])
            .arg(dir.join("replica-out"))
            .stdout(Stdio::null())
            .stderr(Stdio::null());
        let (secs, rss) = timed_child(&mut c, "ldvnav replica")?;
        s.push_str(&format!(
            "**The study** (`ldvnav replica --seeds {replica_seeds}`: per seed a calibration \
             run, the drive and the dropout drive simulated, 13 navigation runs, table and \
             figures): {secs:.1} s wall, peak RSS {:.2} GB (targets for 5 seeds: ≤ 60 s, \
             ≤ 1.5 GB).\n\n",
            rss as f64 / 1e9
        ));
    }
    std::fs::remove_dir_all(&dir).ok();
    Ok(s)
}

/// Runs a child to its end: wall time [s] and its peak resident set [bytes] (the child's own
/// rusage, not the maximum over every child this process waited for).
fn timed_child(c: &mut Command, what: &str) -> Result<(f64, u64)> {
    // The child's stderr (progress bars while it works) goes to a file that a failure quotes.
    let err_path =
        std::env::temp_dir().join(format!("ldvnav-bench-child-{}.stderr", std::process::id()));
    let err_file = std::fs::File::create(&err_path)
        .with_context(|| format!("creating {}", err_path.display()))?;
    c.stderr(err_file);
    let t = Instant::now();
    let child = c.spawn().with_context(|| format!("starting {what}"))?;
    let mut status = 0;
    // SAFETY: a zeroed rusage is a valid value for the kernel to fill.
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: the child is ours and not waited for elsewhere; both pointers are valid.
    let r = unsafe { libc::wait4(child.id() as libc::pid_t, &mut status, 0, &mut ru) };
    let secs = t.elapsed().as_secs_f64();
    anyhow::ensure!(
        r > 0,
        "waiting for {what}: {}",
        std::io::Error::last_os_error()
    );
    let stderr = std::fs::read_to_string(&err_path).unwrap_or_default();
    let _ = std::fs::remove_file(&err_path);
    if !(libc::WIFEXITED(status) && libc::WEXITSTATUS(status) == 0) {
        let last: Vec<&str> = stderr.lines().rev().take(5).collect();
        let last: Vec<&str> = last.into_iter().rev().collect();
        anyhow::bail!("{what} failed (wait status {status}): {}", last.join(" / "));
    }
    Ok((secs, ru.ru_maxrss as u64 * 1024))
}
