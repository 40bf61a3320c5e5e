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
    run(Command::new(bin())
        .current_dir(root())
        .args([
            "sim",
            "--scenario",
            "config/scenarios/smoke.toml",
            "--seed",
            "3",
            "--out",
        ])
        .arg(out));
}
