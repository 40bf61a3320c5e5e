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

/// A service-set file in a directory of its own (logs and files the set writes next to it go
/// there too); the directory is removed when the test lets go of it, passed or failed.
pub struct SetPath {
    dir: PathBuf,
    file: PathBuf,
}

impl std::ops::Deref for SetPath {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.file
    }
}

impl AsRef<std::ffi::OsStr> for SetPath {
    fn as_ref(&self) -> &std::ffi::OsStr {
        self.file.as_os_str()
    }
}

impl AsRef<Path> for SetPath {
    fn as_ref(&self) -> &Path {
        &self.file
    }
}

impl Drop for SetPath {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

pub fn write_set(name: &str, text: &str) -> SetPath {
    let dir = std::env::temp_dir().join(format!("ldvnav-up-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("set.toml");
    std::fs::write(&file, text).unwrap();
    SetPath { dir, file }
}

pub fn ctl(domain: &Domain, args: &[&str]) -> Output {
    Command::new(bin())
        .args(["ctl", "--domain", &domain.name])
        .args(args)
        .output()
        .unwrap()
}

/// A running `ldvnav up`: stopped (SIGTERM, then SIGKILL after the services' grace) when
/// dropped, so a failing test never leaves a set behind; its services follow it (the
/// supervisor starts them with a parent-death signal). Its stderr is read on a thread, so a
/// chatty supervisor never blocks on a full pipe.
pub struct Up {
    child: Child,
    stderr: Option<std::thread::JoinHandle<String>>,
}

impl std::ops::Deref for Up {
    type Target = Child;
    fn deref(&self) -> &Child {
        &self.child
    }
}

impl std::ops::DerefMut for Up {
    fn deref_mut(&mut self) -> &mut Child {
        &mut self.child
    }
}

impl Up {
    /// A supervisor started some other way (in a network namespace: `ip netns exec … ldvnav
    /// up`, which execs into `ldvnav`, so the child is the supervisor itself).
    pub fn from_parts(child: Child, stderr: std::thread::JoinHandle<String>) -> Self {
        Up {
            child,
            stderr: Some(stderr),
        }
    }

    /// Stops the supervisor (SIGTERM) and returns everything it wrote to stderr.
    pub fn stop_text(&mut self) -> String {
        // SAFETY: kill(2) on our own child.
        unsafe {
            libc::kill(self.child.id() as i32, libc::SIGTERM);
        }
        self.stderr_text()
    }

    /// Everything the supervisor wrote to stderr (waits for it to exit).
    pub fn stderr_text(&mut self) -> String {
        let _ = self.child.wait();
        self.stderr
            .take()
            .map(|t| t.join().unwrap_or_default())
            .unwrap_or_default()
    }
}

impl Drop for Up {
    fn drop(&mut self) {
        if matches!(self.child.try_wait(), Ok(None)) {
            // SAFETY: kill(2) on our own child.
            unsafe {
                libc::kill(self.child.id() as i32, libc::SIGTERM);
            }
            let t0 = Instant::now();
            while matches!(self.child.try_wait(), Ok(None)) {
                if t0.elapsed() > Duration::from_secs(10) {
                    let _ = self.child.kill();
                    break;
                }
                std::thread::sleep(Duration::from_millis(10));
            }
        }
        let _ = self.child.wait();
    }
}

pub fn up(config: &Path, domain: &Domain) -> Up {
    let (child, stderr) = spawn_reading_stderr(
        Command::new(bin())
            .args(["up", "--quiet", "--domain", &domain.name, "--config"])
            .arg(config),
    );
    Up {
        child,
        stderr: Some(stderr),
    }
}

/// Starts `cmd` with its stderr read on a thread (a chatty process never blocks on a full
/// pipe); the thread returns everything it wrote.
pub fn spawn_reading_stderr(cmd: &mut Command) -> (Child, std::thread::JoinHandle<String>) {
    let mut child = cmd
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut pipe = child.stderr.take().unwrap();
    let stderr = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = std::io::Read::read_to_string(&mut pipe, &mut s);
        s
    });
    (child, stderr)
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

/// The vehicle set as `config/vehicle.toml` runs it, recording into `dir`, on the smoke drive
/// (4 minutes, its sheet's 60 s alignment window: navigating at 91 s of sensor time) instead
/// of the endless drive with the replica's 300 s window, which the tests need not wait out.
pub fn vehicle_set(dir: &Path) -> String {
    let text = std::fs::read_to_string(root().join("config/vehicle.toml")).unwrap();
    assert!(text.contains("scenarios/endless.toml") && text.contains("sensors/paper-2018.toml"));
    let text = text
        .replace("scenarios/endless.toml", "scenarios/smoke.toml")
        .replace("sensors/paper-2018.toml", "sensors/smoke.toml");
    rewrite_set(dir, &text)
}

/// A service-set file of the tree (`file`, from the root) with its outputs in `dir`, its
/// config paths absolute and this build's binary.
pub fn set_text(dir: &Path, file: &str) -> String {
    rewrite_set(dir, &std::fs::read_to_string(root().join(file)).unwrap())
}

fn rewrite_set(dir: &Path, text: &str) -> String {
    let cfg = root().join("config").canonicalize().unwrap();
    text.replace("${config_dir}/../out/${domain}", &dir.display().to_string())
        .replace(
            "\"../out/${domain}\"",
            &format!("{:?}", dir.display().to_string()),
        )
        .replace("${config_dir}", &cfg.display().to_string())
        .replace("binary = \"ldvnav\"", &format!("binary = {:?}", bin()))
        // The live view on a port of the kernel's choice: parallel tests (and a user's own
        // set) each have theirs.
        .replace("\"--port\", \"8765\"", "\"--port\", \"0\"")
}
