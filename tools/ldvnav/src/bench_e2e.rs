//! `ldvnav bench` tables 2 and 3: end-to-end latency of the live service set, and replay
//! throughput of the set and of the offline runner.

use std::collections::HashMap;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use ldvnav_bus::catalogue::{HeartbeatTopic, Imu, Nav};
use ldvnav_bus::{Bus, Delivery, Domain, Sub, monotonic_ns};
use ldvnav_samples::service_state;

use crate::bench::percentile;
use crate::services::Set;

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

fn run_e2e(
    imu_rate_hz: f64,
    wake: &str,
    duration_s: f64,
    dir: &Path,
    viewer: Option<Viewer>,
) -> Result<E2e> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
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
    let bus = Bus::open("bench-e2e", &domain, Delivery::Live)?;
    let beats = Sub::<HeartbeatTopic>::new(&bus)?;
    let nav = Sub::<Nav>::new(&bus)?;
    let imu = Sub::<Imu>::new(&bus)?;
    let common = [
        "--domain".to_string(),
        domain.name.clone(),
        "--delivery".into(),
        "live".into(),
    ];
    let s = |x: &Path| x.display().to_string();
    let mut procs = Set::default();
    for id in ["navfilter", "align"] {
        let mut a = vec![id.to_string()];
        a.extend(common.iter().cloned());
        a.extend(["--sensors".into(), s(&sen), "--scenario".into(), s(&scn)]);
        if id == "navfilter" {
            a.extend([
                "--stamps".into(),
                s(&nav_stamps),
                "--wake".into(),
                wake.into(),
            ]);
        }
        procs.spawn_with(id, &a, None, true)?;
    }
    let mut consumers = 2;
    if let Some(v) = &viewer {
        let mut a = vec!["viz".to_string()];
        a.extend(common.iter().cloned());
        a.extend(["--port".into(), v.port.to_string()]);
        procs.spawn_with("viz", &a, None, true)?;
        consumers += 1;
    }
    let t0 = Instant::now();
    let mut ready = 0;
    while ready < consumers {
        while let Some(b) = beats.try_recv()? {
            ready += usize::from(b.value.state == service_state::READY);
        }
        if t0.elapsed() > Duration::from_secs(20) {
            bail!("consumers not ready");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let epoch = monotonic_ns() - (SKIP_TO_S * 1e9) as u64;
    for id in ["imu-acq", "ldv-acq"] {
        let mut a = vec![id.to_string()];
        a.extend(common.iter().cloned());
        a.extend([
            "--source".into(),
            "sim".into(),
            "--scenario".into(),
            s(&scn),
            "--speed".into(),
            "1".into(),
        ]);
        if id == "imu-acq" {
            a.extend(["--stamps".into(), s(&imu_stamps)]);
        }
        procs.spawn_with(id, &a, Some(epoch), true)?;
    }
    // Alignment first (not measured), then the measurement interval.
    let t_align = Instant::now();
    while nav.try_recv()?.is_none() {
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
    let pids = procs.pids();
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
    // Producers first, so the consumers see the end of their input.
    for (id, _) in pids.iter().rev() {
        procs.terminate(id);
    }
    procs.wait_all(Duration::from_secs(10));
    drop(beats);
    drop(bus);
    domain.remove_leftovers();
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
    })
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

/// Table 2.
pub fn table(duration_s: f64) -> Result<String> {
    let dir = std::env::temp_dir().join(format!("ldvnav-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let mut s = String::from(
        "### 2. End to end, real time: IMU sample published → navigation solution published\n\n\
         | IMU / LDV rate | navfilter wake-up | p50 [µs] | p99 [µs] | p99.9 [µs] | samples | CPU [% of a core]: navfilter, align, imu-acq, ldv-acq |\n\
         |---|---|---|---|---|---|---|\n",
    );
    // The four runs without a viewer, then the vehicle set's case (200 Hz, event wake-up)
    // with the viz serving a Foxglove viewer that subscribed to everything.
    let runs = [
        (200.0, "event", false),
        (200.0, "predictive", false),
        (1000.0, "event", false),
        (1000.0, "predictive", false),
        (200.0, "event", true),
    ];
    for (rate, wake, with_viewer) in runs {
        let viewer = with_viewer
            .then(|| {
                std::net::TcpListener::bind("127.0.0.1:0")
                    .and_then(|l| l.local_addr())
                    .map(|a| Viewer { port: a.port() })
            })
            .transpose()?;
        let r = run_e2e(rate, wake, duration_s, &dir, viewer)?;
        let cpu: Vec<String> = r.cpu_pct.iter().map(|(_, c)| format!("{c:.2}")).collect();
        eprintln!(
            "e2e {rate} Hz {wake} viewer {with_viewer}: p50 {:.1} µs, cpu {:?}",
            r.p50_us, r.cpu_pct
        );
        let label = if with_viewer {
            format!(
                "{wake}, Foxglove viewer on the viz (CPU: navfilter, align, viz, imu-acq, ldv-acq)"
            )
        } else {
            wake.to_string()
        };
        s.push_str(&format!(
            "| {rate:.0} / 100 Hz | {label} | {:.1} | {:.1} | {:.1} | {} | {} |\n",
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
         The last row adds the viz service and a Foxglove WebSocket viewer \
         (tests/python/foxglove_client.py) subscribed to all its channels, connected \
         before the measurement.\n\n"
    ));
    std::fs::remove_dir_all(&dir).ok();
    Ok(s)
}

/// Table 3's gnss-ins row alone, `runs` times over `input` (or the simulated replica drive).
pub fn gnss_ins_row(input: Option<&Path>, runs: usize) -> Result<String> {
    let dir = std::env::temp_dir().join(format!("ldvnav-bench-gi-{}", std::process::id()));
    let rec = match input {
        Some(p) => p.to_path_buf(),
        None => {
            std::fs::create_dir_all(&dir)?;
            let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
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
    let cfg = sheet.to_config(ldvnav_fusion::Mode::GnssIns, start, &Default::default());
    let mut secs = Vec::new();
    for _ in 0..runs.max(1) {
        let opts = crate::common::NavOptions {
            gps: &data.gps,
            smooth: false,
        };
        let (_, t) =
            crate::bench::timed(|| crate::common::navigate_with(cfg, &data.imu, &[], opts))?;
        secs.push(t);
    }
    if input.is_none() {
        let _ = std::fs::remove_dir_all(&dir);
    }
    secs.sort_by(f64::total_cmp);
    let (best, med) = (secs[0], secs[secs.len() / 2]);
    Ok(format!(
        "| offline, mode gnss-ins (`Fusion`, IMU and GNSS in memory), {} runs | fastest {best:.2} \
         / median {med:.2} | {:.0} / {:.0} |\n\nSensor time of the drive: {sensor_s:.0} s.\n",
        secs.len(),
        sensor_s / best,
        sensor_s / med
    ))
}

/// Table 3.
pub fn throughput_table(replica_seeds: u64) -> Result<String> {
    let dir = std::env::temp_dir().join(format!("ldvnav-bench-tp-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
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
    let cfg = sheet.to_config(ldvnav_fusion::Mode::Ldv2d, start, &Default::default());
    let (_, t_off) =
        crate::bench::timed(|| crate::common::navigate(cfg, &rec_data.imu, &rec_data.ldv))?;
    // Mode gnss-ins in memory: the IMU and the fixes, no LDV (issue 20's 10000× target).
    let cfg_gnss = sheet.to_config(ldvnav_fusion::Mode::GnssIns, start, &Default::default());
    let gnss_opts = crate::common::NavOptions {
        gps: &rec_data.gps,
        smooth: false,
    };
    let (_, t_gnss) = crate::bench::timed(|| {
        crate::common::navigate_with(cfg_gnss, &rec_data.imu, &[], gnss_opts)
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
        "\nSensor time of the drive: {sensor_s:.0} s. Targets: offline ≥ 10000× (both modes), \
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
    anyhow::ensure!(
        libc::WIFEXITED(status) && libc::WEXITSTATUS(status) == 0,
        "{what} failed (wait status {status})"
    );
    Ok((secs, ru.ru_maxrss as u64 * 1024))
}
