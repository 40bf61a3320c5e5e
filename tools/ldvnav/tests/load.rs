//! The supervisor on a loaded machine (its own test binary: the load it makes must not slow
//! the other tests down).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use ldvnav_bus::Domain;

mod common;
use common::supervised::{Scratch, ctl, up, wait_exit, wait_ready, write_set};
use common::{bin, root};

/// Busy threads, three per core (load ≈ 6 on 2 cores), until dropped.
struct Load(Arc<AtomicBool>, Vec<std::thread::JoinHandle<()>>);

impl Load {
    fn start() -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let n = 3 * std::thread::available_parallelism().map_or(2, |n| n.get());
        let threads = (0..n)
            .map(|_| {
                let stop = stop.clone();
                std::thread::spawn(move || {
                    let mut x = 1u64;
                    while !stop.load(Ordering::Relaxed) {
                        x = std::hint::black_box(x.wrapping_mul(6364136223846793005) ^ 1);
                    }
                })
            })
            .collect();
        Self(stop, threads)
    }
}

impl Drop for Load {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
        for t in self.1.drain(..) {
            let _ = t.join();
        }
    }
}

fn restarts(d: &Domain) -> (u32, String) {
    // The supervisor shares the loaded cores too: a status request may time out; ask again.
    let t0 = Instant::now();
    let table = loop {
        let out = ctl(d, &["status", "--timeout-ms", "5000"]);
        if out.status.success() || t0.elapsed() > Duration::from_secs(30) {
            break String::from_utf8_lossy(&out.stdout).to_string()
                + &String::from_utf8_lossy(&out.stderr);
        }
    };
    let col = |name: &str| {
        table
            .lines()
            .next()
            .and_then(|h| h.split_whitespace().position(|c| c == name))
            .unwrap_or_else(|| panic!("no column {name}: {table}"))
    };
    let (restarts, state) = (col("restarts"), col("state"));
    let row: Vec<&str> = table
        .lines()
        .find(|l| l.starts_with("imu-acq"))
        .unwrap_or_else(|| panic!("{table}"))
        .split_whitespace()
        .collect();
    (
        row[restarts].parse().unwrap_or(u32::MAX),
        row[state].to_string(),
    )
}

/// The real IMU producer (simulator source, 10× real time) under the default lease, on a
/// machine loaded with three busy threads per core, kill -9'd 80 s of sensor time into the
/// drive: its replacement skips those 80 s (16 000 samples the simulator must generate) before
/// it publishes "now". It is restarted once, for the kill, and never taken for
/// hung: before, the skip sent no heartbeat and a 500 ms lease killed the catching-up
/// producer again and again (4 times in 3 s at load 6, a 4 s IMU hole).
#[test]
fn a_restarted_producer_on_a_loaded_machine_is_not_taken_for_hung() {
    let scratch = Scratch(Domain::unique("upload"));
    let d = &scratch.0;
    let scenario = root().join("config/scenarios/smoke.toml");
    let dir = std::env::temp_dir().join(format!("ldvnav-load-{}", std::process::id()));
    let f = write_set(
        "load",
        &format!(
            r#"
            log_dir = {dir:?}
            [[service]]
            id = "imu-acq"
            binary = {bin:?}
            args = ["service", "imu-acq", "--domain", "${{domain}}", "--id", "${{id}}",
                    "--source", "sim", "--scenario", {scenario:?}, "--speed", "10"]
            "#,
            dir = dir.display().to_string(),
            bin = bin(),
            scenario = scenario.display().to_string(),
        ),
    );
    let mut child = up(&f, d);
    let table = wait_ready(d, 1);
    let pid = table
        .lines()
        .find(|l| l.starts_with("imu-acq"))
        .and_then(|l| l.split_whitespace().nth(1))
        .unwrap()
        .to_string();
    let load = Load::start();
    // 80 s of sensor time at 10× (the 4-minute drive ends 24 s after the start: this test
    // is done well before).
    let t_ready = Instant::now();
    std::thread::sleep(Duration::from_secs(8));
    let log = dir.join("imu-acq.log");
    let skip_lines = || {
        let text = std::fs::read_to_string(&log).unwrap_or_default();
        let lines: Vec<String> = text
            .lines()
            .filter(|l| l.contains("earlier samples not sent"))
            .map(String::from)
            .collect();
        (lines, text)
    };
    // The first process may have skipped a little too (it started after the set's epoch).
    let before = skip_lines().0.len();
    // SAFETY: kill(2) of the supervised producer.
    unsafe {
        libc::kill(pid.parse().unwrap(), libc::SIGKILL);
    }
    let t0 = Instant::now();
    let skipped = loop {
        let (lines, text) = skip_lines();
        if lines.len() > before {
            break lines[before].clone();
        }
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "the replacement never published: {:?}\n{text}",
            restarts(d)
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    let skip_s = t0.elapsed().as_secs_f64();
    // One lease (3 s) more: a replacement taken for hung would have been killed by now.
    std::thread::sleep(Duration::from_millis(3500));
    let (n, state) = restarts(d);
    drop(load);
    eprintln!(
        "killed {:.1} s into the run; the replacement published {skip_s:.1} s after the kill: \
         {skipped}",
        t_ready.elapsed().as_secs_f64() - skip_s - 3.5
    );
    assert_eq!(n, 1, "restarts other than the kill's (state {state})");
    // "… (N earlier samples not sent)"
    let samples: u64 = skipped
        .rsplit_once('(')
        .and_then(|(_, r)| r.split_whitespace().next())
        .and_then(|w| w.parse().ok())
        .unwrap_or(0);
    // At least a minute of the drive (200 Hz) skipped: the catching-up this test is about.
    assert!(samples >= 12_000, "{skipped}");
    assert!(ctl(d, &["stop"]).status.success());
    let err = child.stderr_text();
    assert!(!err.contains("hung"), "{err}");
    let _ = wait_exit(&mut child);
    let _ = std::fs::remove_dir_all(&dir);
}
