//! Helpers of the end-to-end tests that run the real binary.
#![allow(dead_code)]

pub mod set;
pub mod supervised;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_ldvnav")
}

pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// A scratch directory per test process and name (tests run in parallel).
pub fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ldvnav-cli-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Runs the command, failing the test with its stderr unless it succeeds.
pub fn run(cmd: &mut Command) -> Output {
    let out = cmd.output().expect("spawn ldvnav");
    assert!(
        out.status.success(),
        "{cmd:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// [`run`], returning stdout.
pub fn ok(cmd: &mut Command) -> String {
    String::from_utf8(run(cmd).stdout).unwrap()
}

/// `ldvnav sim` of the smoke scenario, noise seed 3, into `out`.
pub fn simulate_smoke(out: &Path) {
    run(&mut smoke_sim(out));
}

/// The `ldvnav sim` command of [`simulate_smoke`], not yet run.
pub fn smoke_sim(out: &Path) -> Command {
    let mut c = Command::new(bin());
    c.current_dir(root())
        .args([
            "sim",
            "--scenario",
            "config/scenarios/smoke.toml",
            "--seed",
            "3",
            "--out",
        ])
        .arg(out);
    c
}

/// The share of one core a thread of this process gets now, in (0, 1]: it spins for 300 ms of
/// wall time and reads its own CPU time. About 1 on an idle machine, 2/(n + 1) with n busy
/// processes on 2 cores (≈ 0.3 at load 6).
pub fn cpu_share() -> f64 {
    let cpu_ns = || {
        let mut ts = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        // SAFETY: a valid, writable timespec; the thread CPU clock always exists on Linux.
        unsafe {
            libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts);
        }
        ts.tv_sec as f64 * 1e9 + ts.tv_nsec as f64
    };
    let (t0, c0) = (std::time::Instant::now(), cpu_ns());
    let mut x = 0u64;
    while t0.elapsed() < std::time::Duration::from_millis(300) {
        x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
    }
    ((cpu_ns() - c0) / t0.elapsed().as_nanos() as f64).clamp(0.01, 1.0)
}

/// The real-time factor for a live set in a test: `max` when the machine has a core to spare,
/// scaled down with [`cpu_share`] on a loaded one (never below `min`), so the set's processes
/// keep up with their sensors whatever else runs. Every assertion is on sensor time, so the
/// factor changes how long a test takes, not what it checks.
pub fn adaptive_speed(max: u32, min: u32) -> u32 {
    let share = cpu_share();
    let speed = ((max as f64 * share).floor() as u32).clamp(min, max);
    eprintln!("CPU share {share:.2}: live set at {speed}× real time");
    speed
}

/// The smoke scenario and its sensor sheet, absolute.
pub fn smoke_paths() -> (String, String) {
    (
        root()
            .join("config/scenarios/smoke.toml")
            .display()
            .to_string(),
        root()
            .join("config/sensors/smoke.toml")
            .display()
            .to_string(),
    )
}

/// Truth and the offline (in-process) solution of the smoke drive (noise and vehicle seed 1,
/// the simulator source's defaults) in `mode`.
pub fn smoke_offline_in(
    mode: ldvnav_fusion::Mode,
) -> (
    Vec<ldvnav_samples::TruthState>,
    Vec<ldvnav_samples::NavSolution>,
) {
    let (scn, sensors) = smoke_paths();
    let sc = ldvnav_sim::Scenario::load(&scn).unwrap();
    let sheet = ldvnav_fusion::config::SensorFile::load(Path::new(&sensors)).unwrap();
    let (mut truth, mut imu, mut ldv) = (Vec::new(), Vec::new(), Vec::new());
    for s in ldvnav_sim::Simulator::new(
        &sc,
        ldvnav_sim::SimOptions {
            noise_seed: 1,
            vehicle_seed: 1,
            perfect: false,
        },
    )
    .unwrap()
    {
        match s {
            ldvnav_sim::SimSample::Truth(t) => truth.push(t),
            ldvnav_sim::SimSample::Imu(i) => imu.push(i),
            ldvnav_sim::SimSample::Ldv(l) => ldv.push(l),
            ldvnav_sim::SimSample::Gps(_) => {}
        }
    }
    let cfg = sheet.to_config(mode, sc.start.pos, &Default::default());
    let mut f = ldvnav_fusion::Fusion::new(cfg).unwrap();
    let mut navs = Vec::new();
    ldvnav_fusion::run_streams(&mut f, &imu, &ldv, |o| navs.extend_from_slice(&o.nav));
    (truth, navs)
}

/// Largest horizontal distance of the solutions from the truth at their time stamps [m].
pub fn max_error_m(
    truth: &[ldvnav_samples::TruthState],
    navs: &[ldvnav_samples::NavSolution],
) -> f64 {
    const R: f64 = 6_371_000.0;
    navs.iter()
        .filter_map(|n| {
            let i = truth.partition_point(|t| t.t_ns < n.t_ns);
            let t = truth.get(i)?;
            let de = (n.lon_rad - t.lon_rad) * R * t.lat_rad.cos();
            let dn = (n.lat_rad - t.lat_rad) * R;
            Some(de.hypot(dn))
        })
        .fold(0.0, f64::max)
}
