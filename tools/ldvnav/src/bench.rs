//! `ldvnav bench`: the transport and pipeline benchmarks, measured in one run and written as
//! tables (BENCHMARKS.md).
//!
//! 1. One hop, 128-byte payload: iceoryx2 with plain event wake-up, iceoryx2 with predictive
//!    wake-up, UDP on loopback — latency percentiles and the subscriber's CPU share.
//! 2. End to end, real time: IMU sample published → navigation solution published, and every
//!    service's CPU share.
//! 3. Throughput: the 2.2 h replica through the service set (lossless, as fast as possible)
//!    and through the offline runner.
//!
//! Latencies compare CLOCK_MONOTONIC stamps taken in different processes (one clock per
//! machine). Processes are children of this one (`ldvnav bench-peer …`).

use std::io::{BufRead, BufReader, Write as _};
use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use crate::common::Killed;
use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use ldvnav_bus::catalogue::BenchHop;
use ldvnav_bus::wake::{self, set_timer_slack_1ns, sleep_until};
use ldvnav_bus::{Bus, Delivery, Domain, Pub, Sub, Waiter, monotonic_ns};
use ldvnav_samples::BenchPayload;

/// Arguments of `ldvnav bench`.
#[derive(Args)]
pub struct BenchArgs {
    /// Which tables.
    #[arg(long, value_enum, default_value = "all")]
    table: Table,
    /// Seconds of traffic per hop measurement.
    #[arg(long, default_value_t = 10.0)]
    hop_duration_s: f64,
    /// Seconds of navigation per end-to-end measurement.
    #[arg(long, default_value_t = 20.0)]
    e2e_duration_s: f64,
    /// With the e2e table: only the rows whose label contains this (e.g. `sched_fifo`).
    #[arg(long)]
    e2e_rows: Option<String>,
    /// Replace the generated section of this Markdown file with the tables.
    #[arg(long)]
    write: Option<PathBuf>,
    /// Noise seeds of the study row of the throughput table (`ldvnav replica`; 0 leaves the
    /// row out).
    #[arg(long, default_value_t = 5)]
    replica_seeds: u64,
    /// With `--table gnss-ins` or `offline`: the replica drive's recording to navigate (default: simulate
    /// it, `ldvnav sim --scenario config/scenarios/paper-2018.toml`).
    #[arg(long)]
    input: Option<PathBuf>,
    /// With `--table gnss-ins` or `offline`: timed runs of each mode (the table gives the fastest and the median).
    #[arg(long, default_value_t = 3)]
    runs: usize,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Table {
    All,
    Hop,
    E2e,
    Throughput,
    /// Only the device acquisition section (also part of `throughput`).
    Devices,
    /// Table 4 alone: the set split over two iceoryx2 domains joined by the Zenoh bridges.
    Bridge,
    /// Table 3's gnss-ins row alone (`Fusion` in memory, IMU and GNSS), repeated: the speed
    /// work's before/after without the whole throughput table.
    GnssIns,
    /// Table 3's two offline rows alone (ldv2d and gnss-ins, `Fusion` in memory), repeated
    /// and alternated: fastest and median of each.
    Offline,
}

/// Arguments of the hidden `ldvnav bench-peer`.
#[derive(Args)]
pub struct PeerArgs {
    /// pub or sub.
    #[arg(long)]
    role: String,
    /// iox-event, iox-predictive or udp.
    #[arg(long)]
    scheme: String,
    /// Domain (iceoryx2 schemes).
    #[arg(long, default_value = "bench")]
    domain: String,
    /// Rate [Hz].
    #[arg(long)]
    rate_hz: f64,
    /// Samples to send / receive.
    #[arg(long)]
    count: u64,
    /// UDP port of the subscriber (publisher role).
    #[arg(long, default_value_t = 0)]
    port: u16,
}

const SCHEMES: [&str; 3] = ["iox-event", "iox-predictive", "udp"];

/// Removes what earlier bench runs killed before their guards ran (SIGTERM, SIGKILL) left: the
/// iceoryx2 files of their one-off domains and their scratch directories in the temp dir
/// (`ldvnav-bench-…-PID`), wherever that process is gone.
fn sweep_dead_runs() {
    let domains = ldvnav_bus::Domain::sweep_dead_unique();
    let mut dirs = 0;
    if let Ok(rd) = std::fs::read_dir(std::env::temp_dir()) {
        for e in rd.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            let Some(rest) = name.strip_prefix("ldvnav-bench-") else {
                continue;
            };
            let rest = rest.strip_suffix(".stderr").unwrap_or(rest);
            let Some(pid) = rest.rsplit('-').next().and_then(|p| p.parse::<i32>().ok()) else {
                continue;
            };
            if pid == std::process::id() as i32 || ldvnav_bus::process_alive(pid) {
                continue;
            }
            let path = e.path();
            let gone = if path.is_dir() {
                std::fs::remove_dir_all(&path)
            } else {
                std::fs::remove_file(&path)
            };
            if gone.is_ok() {
                dirs += 1;
            }
        }
    }
    if domains + dirs > 0 {
        eprintln!(
            "ldvnav bench: removed what killed earlier runs left: {domains} iceoryx2 domains, {dirs} scratch files"
        );
    }
}

/// `ldvnav bench`.
pub fn main(a: BenchArgs) -> Result<()> {
    sweep_dead_runs();
    let mut md = String::new();
    md.push_str(&format!(
        "Measured by `ldvnav bench` on {} ({} logical CPUs); medians of one run, other load on \
         the machine as it was (load average {} at the start).\n\n",
        hostname(),
        std::thread::available_parallelism().map_or(0, |n| n.get()),
        load_average()
    ));
    // A table that fails says so in its place and the others are still measured and written:
    // one broken part (a stale binary, a refused port) must not cost a 20-minute run.
    let mut failed: Vec<&str> = Vec::new();
    let mut table = |name: &'static str, md: &mut String, r: Result<String>| match r {
        Ok(t) => md.push_str(&t),
        Err(e) => {
            eprintln!("ldvnav bench: the {name} table failed: {e:#}");
            md.push_str(&format!("**The {name} table failed:** {e:#}\n\n"));
            failed.push(name);
        }
    };
    if matches!(a.table, Table::All | Table::Hop) {
        table("hop", &mut md, hop_table(a.hop_duration_s));
    }
    if matches!(a.table, Table::All | Table::E2e) {
        let r = crate::bench_e2e::table(a.e2e_duration_s, a.e2e_rows.as_deref());
        table("e2e", &mut md, r);
    }
    if matches!(a.table, Table::All | Table::Throughput) {
        let r = crate::bench_e2e::throughput_table(a.replica_seeds);
        table("throughput", &mut md, r);
    }
    if matches!(a.table, Table::All | Table::Throughput | Table::Devices) {
        table("devices", &mut md, crate::bench_devices::table());
    }
    if matches!(a.table, Table::All | Table::Bridge) {
        let r = crate::bench_e2e::bridge_table(a.e2e_duration_s);
        table("bridge", &mut md, r);
    }
    if a.table == Table::GnssIns {
        let r = crate::bench_e2e::gnss_ins_row(a.input.as_deref(), a.runs);
        table("gnss-ins", &mut md, r);
    }
    if a.table == Table::Offline {
        let r = crate::bench_e2e::offline_table(a.input.as_deref(), a.runs);
        table("offline", &mut md, r);
    }
    print!("{md}");
    if let Some(p) = &a.write {
        write_section(p, &md)?;
        eprintln!("wrote the tables into {}", p.display());
    }
    anyhow::ensure!(failed.is_empty(), "tables failed: {}", failed.join(", "));
    Ok(())
}

const BEGIN: &str = "<!-- ldvnav bench: begin (generated, do not edit) -->";
const END: &str = "<!-- ldvnav bench: end -->";

/// Replaces the generated section of a Markdown file (appending one if there is none).
fn write_section(path: &Path, body: &str) -> Result<()> {
    let old = std::fs::read_to_string(path).unwrap_or_default();
    let section = format!("{BEGIN}\n{body}{END}\n");
    let new = match (old.find(BEGIN), old.find(END)) {
        (Some(i), Some(j)) if j > i => format!(
            "{}{section}{}",
            &old[..i],
            &old[j + END.len()..].trim_start_matches('\n')
        ),
        _ => format!("{old}\n## Service set and transport (`ldvnav bench`)\n\n{section}"),
    };
    std::fs::write(path, new).with_context(|| format!("writing {}", path.display()))
}

/// The 1, 5 and 15 min load averages (/proc/loadavg), or "unknown".
fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .map(|l| l.split_whitespace().take(3).collect::<Vec<_>>().join(", "))
        .unwrap_or_else(|| "unknown".into())
}

fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|s| s.trim().to_string())
        .unwrap_or_else(|_| "this machine".into())
}

/// One hop measurement's result.
#[derive(Debug, Clone, Copy)]
pub struct HopResult {
    /// Latency percentiles [µs].
    pub p50_us: f64,
    /// 99th.
    pub p99_us: f64,
    /// 99.9th.
    pub p999_us: f64,
    /// Subscriber CPU time / wall time [%].
    pub cpu_pct: f64,
    /// Samples received of those sent.
    pub received: u64,
}

fn hop_table(duration_s: f64) -> Result<String> {
    let mut s = String::from(
        "### 1. One hop, 128-byte payload\n\n\
         | rate | scheme | p50 [µs] | p99 [µs] | p99.9 [µs] | subscriber CPU [% of a core] | received |\n\
         |---|---|---|---|---|---|---|\n",
    );
    for rate in [200.0, 1000.0] {
        let count = (rate * duration_s) as u64;
        let mut base = None;
        for scheme in SCHEMES {
            let r = run_hop(scheme, rate, count)?;
            eprintln!("hop {scheme} @ {rate} Hz: {r:?}");
            let ratio = match base {
                None => {
                    base = Some(r.p50_us);
                    String::new()
                }
                Some(b) => format!(" ({:.2}× event)", r.p50_us / b),
            };
            s.push_str(&format!(
                "| {rate:.0} Hz | {scheme} | {:.1}{ratio} | {:.1} | {:.1} | {:.2} | {}/{count} |\n",
                r.p50_us, r.p99_us, r.p999_us, r.cpu_pct, r.received
            ));
        }
    }
    s.push_str(
        "\n`iox-event`: the subscriber blocks on the event service until the publisher's \
         notification. `iox-predictive`: sensor streams are periodic, so the subscriber sleeps \
         until shortly before the next expected sample (timer slack 1 ns), polls the \
         subscriber briefly, and falls back to the event wait when a sample is late. `udp`: a \
         blocking `recv` on a loopback socket.\n\n",
    );
    Ok(s)
}

fn peer(args: &[String]) -> Result<Child> {
    Command::new(std::env::current_exe()?)
        .arg("bench-peer")
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .spawn()
        .context("starting a bench peer")
}

fn run_hop(scheme: &str, rate_hz: f64, count: u64) -> Result<HopResult> {
    let domain = Domain::unique("hop");
    let _leftovers = domain.leftovers_guard();
    let common = |role: &str| -> Vec<String> {
        vec![
            "--role".into(),
            role.into(),
            "--scheme".into(),
            scheme.into(),
            "--domain".into(),
            domain.name.clone(),
            "--rate-hz".into(),
            rate_hz.to_string(),
            "--count".into(),
            count.to_string(),
        ]
    };
    let mut sub = Killed(peer(&common("sub"))?);
    let mut lines = BufReader::new(sub.0.stdout.take().context("sub stdout")?).lines();
    let ready = lines.next().context("subscriber said nothing")??;
    let port = ready
        .strip_prefix("ready ")
        .context("subscriber's first line")?
        .to_string();
    let mut pa = common("pub");
    pa.extend(["--port".into(), port]);
    let mut publ = Killed(peer(&pa)?);
    let result = lines.next().context("subscriber gave no result")??;
    let _ = publ.0.wait();
    let _ = sub.0.wait();
    let v: Vec<f64> = result
        .split_whitespace()
        .map(|x| x.parse().unwrap_or(f64::NAN))
        .collect();
    if v.len() != 5 {
        bail!("subscriber result {result:?}");
    }
    Ok(HopResult {
        p50_us: v[0],
        p99_us: v[1],
        p999_us: v[2],
        cpu_pct: v[3],
        received: v[4] as u64,
    })
}

/// `ldvnav bench-peer`.
pub fn peer_main(a: PeerArgs) -> Result<()> {
    set_timer_slack_1ns();
    let period_ns = (1e9 / a.rate_hz) as u64;
    match (a.role.as_str(), a.scheme.as_str()) {
        ("sub", "udp") => {
            let sock = UdpSocket::bind("127.0.0.1:0")?;
            println!("ready {}", sock.local_addr()?.port());
            std::io::stdout().flush()?;
            let mut lat = Vec::with_capacity(a.count as usize);
            let mut buf = [0u8; 256];
            sock.set_read_timeout(Some(Duration::from_secs(5)))?;
            let cpu0 = cpu_ns();
            let t0 = monotonic_ns();
            while (lat.len() as u64) < a.count {
                let Ok(n) = sock.recv(&mut buf) else { break };
                let now = monotonic_ns();
                if n >= 8 {
                    let sent = u64::from_le_bytes(buf[..8].try_into().unwrap());
                    lat.push(now.saturating_sub(sent));
                }
            }
            report(&mut lat, cpu_ns() - cpu0, monotonic_ns() - t0);
        }
        ("pub", "udp") => {
            let sock = UdpSocket::bind("127.0.0.1:0")?;
            let to = format!("127.0.0.1:{}", a.port);
            let mut payload = [0u8; 128];
            periodic(period_ns, a.count, |_| {
                payload[..8].copy_from_slice(&monotonic_ns().to_le_bytes());
                let _ = sock.send_to(&payload, &to);
            });
        }
        ("sub", scheme) => {
            let domain = Domain::new(&a.domain)?;
            let bus = Bus::open("bench-sub", &domain, Delivery::Live)?;
            let sub = Sub::<BenchHop>::new(&bus)?;
            let mut waiter = Waiter::new();
            waiter.add(&sub);
            println!("ready 0");
            std::io::stdout().flush()?;
            let predictive = scheme == "iox-predictive";
            let mut lat = Vec::with_capacity(a.count as usize);
            let cpu0 = cpu_ns();
            let t0 = monotonic_ns();
            let mut next_due: Option<u64> = None;
            let deadline = t0 + (a.count + 50) * period_ns + 5_000_000_000;
            while (lat.len() as u64) < a.count && monotonic_ns() < deadline {
                if predictive && let Some(due) = next_due {
                    // Its stamps are the sender's: no oversleep to correct.
                    let _ = wake::predictive_wait(due, || sub.has_samples());
                }
                if !sub.has_samples() {
                    waiter.wait(Duration::from_millis(200));
                }
                while let Some(r) = sub.try_recv()? {
                    let now = monotonic_ns();
                    lat.push(now.saturating_sub(r.value.sent_ns));
                    next_due = Some(r.value.sent_ns + period_ns);
                }
                // Draining the notifications is a system call: after the stamp, not before.
                sub.take_events();
            }
            report(&mut lat, cpu_ns() - cpu0, monotonic_ns() - t0);
        }
        ("pub", _) => {
            let domain = Domain::new(&a.domain)?;
            let bus = Bus::open("bench-pub", &domain, Delivery::Live)?;
            let mut publ = Pub::<BenchHop>::new(&bus)?;
            publ.wait_for_subscribers(&bus, 1, Duration::from_secs(10));
            let mut p = BenchPayload::default();
            periodic(period_ns, a.count, |k| {
                p.seq = k;
                p.sent_ns = monotonic_ns();
                let _ = publ.send(&p);
            });
        }
        _ => bail!("unknown role {}", a.role),
    }
    Ok(())
}

/// Calls `f(k)` at t₀ + k·period for k = 0..count.
fn periodic(period_ns: u64, count: u64, mut f: impl FnMut(u64)) {
    let t0 = monotonic_ns() + 20_000_000;
    for k in 0..count {
        sleep_until(t0 + k * period_ns);
        f(k);
    }
}

/// This process's CPU time (user + system, every thread) [ns]: CLOCK_PROCESS_CPUTIME_ID, the
/// same sum as getrusage(RUSAGE_SELF)'s utime + stime at ns instead of µs resolution.
pub fn cpu_ns() -> u64 {
    let t = rustix::time::clock_gettime(rustix::time::ClockId::ProcessCPUTime);
    t.tv_sec as u64 * 1_000_000_000 + t.tv_nsec as u64
}

/// Percentile of sorted values.
pub fn percentile(sorted: &[u64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((p / 100.0) * (sorted.len() - 1) as f64).round() as usize;
    sorted[i.min(sorted.len() - 1)] as f64
}

fn report(lat: &mut [u64], cpu: u64, wall: u64) {
    lat.sort_unstable();
    println!(
        "{:.2} {:.2} {:.2} {:.3} {}",
        percentile(lat, 50.0) / 1e3,
        percentile(lat, 99.0) / 1e3,
        percentile(lat, 99.9) / 1e3,
        100.0 * cpu as f64 / wall.max(1) as f64,
        lat.len()
    );
}

/// Elapsed wall time of a closure [s].
pub fn timed<T>(f: impl FnOnce() -> Result<T>) -> Result<(T, f64)> {
    let t = Instant::now();
    let v = f()?;
    Ok((v, t.elapsed().as_secs_f64()))
}
