//! A supervised set (`ldvnav up`) spawned by a test, and `ldvnav ctl` on it.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use ldvnav_bus::Domain;

use super::{bin, root};

/// The test's domain, with its leftovers removed however the test ends.
pub struct Scratch(pub Domain);

impl Drop for Scratch {
    fn drop(&mut self) {
        self.0.remove_leftovers();
    }
}

pub fn write_set(name: &str, text: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ldvnav-up-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    let f = d.join("set.toml");
    std::fs::write(&f, text).unwrap();
    f
}

pub fn ctl(domain: &Domain, args: &[&str]) -> Output {
    Command::new(bin())
        .args(["ctl", "--domain", &domain.name])
        .args(args)
        .output()
        .unwrap()
}

pub fn up(config: &Path, domain: &Domain) -> Child {
    Command::new(bin())
        .args(["up", "--quiet", "--domain", &domain.name, "--config"])
        .arg(config)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// Polls `ctl status` until every row says ready; returns the table.
pub fn wait_ready(domain: &Domain, rows: usize) -> String {
    wait_rows(domain, rows, &[" ready "])
}

/// Polls `ctl status` until every row says ready or degraded (running, an input recently
/// silent); returns the table.
pub fn wait_running(domain: &Domain, rows: usize) -> String {
    wait_rows(domain, rows, &[" ready ", " degraded "])
}

fn wait_rows(domain: &Domain, rows: usize, states: &[&str]) -> String {
    let t0 = Instant::now();
    loop {
        let out = ctl(domain, &["status"]);
        let table = String::from_utf8_lossy(&out.stdout).to_string();
        let up: usize = states.iter().map(|s| table.matches(s).count()).sum();
        if out.status.success() && up == rows {
            return table;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(15),
            "set not ready: {table}{}",
            String::from_utf8_lossy(&out.stderr)
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

pub fn wait_exit(child: &mut Child) -> std::process::ExitStatus {
    let t0 = Instant::now();
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return s;
        }
        if t0.elapsed() > Duration::from_secs(15) {
            let _ = child.kill();
            panic!("ldvnav up did not stop");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// The vehicle set as `config/vehicle.toml` runs it, recording into `dir`.
pub fn vehicle_set(dir: &Path) -> String {
    let text = std::fs::read_to_string(root().join("config/vehicle.toml")).unwrap();
    let cfg = root().join("config").canonicalize().unwrap();
    text.replace("${config_dir}/../out/vehicle", &dir.display().to_string())
        .replace(
            "\"../out/vehicle\"",
            &format!("{:?}", dir.display().to_string()),
        )
        .replace("${config_dir}", &cfg.display().to_string())
        .replace("binary = \"ldvnav\"", &format!("binary = {:?}", bin()))
}
