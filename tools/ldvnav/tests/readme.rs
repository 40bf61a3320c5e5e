//! Every command line of README.md's `sh` code blocks runs as written, from the repository's
//! root, in the README's order, and succeeds. A line no rule below covers fails the test, so a
//! command added to the README is either run here or explicitly mapped.
//!
//! What is run as written and what is a short variant (the mapping):
//! - `cargo run --release -p ldvnav -- ARGS` runs this build's `ldvnav ARGS`.
//! - Paths under `out/` go to a scratch directory (tests run in parallel; the user's `out/` is
//!   left alone).
//! - `up` runs in the background in a domain of its own (`--domain`), bounded by
//!   `--duration-s 900`; the `ctl` lines after it talk to that set (`LDVNAV_DOMAIN`) once it is
//!   ready; `ctl stop` must stop it, `up` must exit 0 and print its summary with the
//!   recording's path. Its files (out/<domain>/) are removed at the end.
//! - `sim … --duration-s 3600` (an hour of drive) simulates 420 s: past the 30 s stand and
//!   the 300 s alignment window, so the `run` and `eval` after it still navigate.
//! - `replica` (an hour of computing) runs with `--help` appended: its flags must parse; the
//!   study itself is the replica tests' (tests/tests/replica*.rs).
//! - `tools/test.sh` is syntax-checked (`bash -n`): run here it would run this test again.
//! - `tools/soak.sh M S` runs one minute (`tools/soak.sh 1 S`, a sample every 20 s).

mod common;

use std::path::PathBuf;
use std::process::{Child, Command, Output};
use std::time::{Duration, Instant};

use common::{bin, root};
use ldvnav_bus::Domain;

/// The command lines of the README's `sh` blocks, in order (comments and blank lines skipped).
fn readme_commands() -> Vec<String> {
    let text = std::fs::read_to_string(root().join("README.md")).unwrap();
    let mut out = Vec::new();
    let mut in_sh = false;
    for line in text.lines() {
        let t = line.trim();
        if let Some(lang) = t.strip_prefix("```") {
            in_sh = !in_sh && (lang == "sh" || lang == "bash" || lang == "shell");
            continue;
        }
        if in_sh && !t.is_empty() && !t.starts_with('#') {
            out.push(t.to_string());
        }
    }
    out
}

const CARGO_RUN: &str = "cargo run --release -p ldvnav -- ";

fn output_text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// The running `up` of the README; killed if the test fails midway.
struct UpRun {
    child: Option<Child>,
    domain: Domain,
    stderr: Option<std::thread::JoinHandle<String>>,
}

impl Drop for UpRun {
    fn drop(&mut self) {
        if let Some(c) = self.child.as_mut() {
            let _ = Command::new("kill")
                .args(["-TERM", &c.id().to_string()])
                .status();
            let t0 = Instant::now();
            while c.try_wait().ok().flatten().is_none() && t0.elapsed() < Duration::from_secs(15) {
                std::thread::sleep(Duration::from_millis(50));
            }
            let _ = c.kill();
            let _ = c.wait();
        }
        let _ = std::fs::remove_dir_all(root().join("out").join(&self.domain.name));
        self.domain.remove_if_unused();
    }
}

fn ctl_ready(domain: &Domain, services: usize) {
    let t0 = Instant::now();
    loop {
        let o = Command::new(bin())
            .args(["ctl", "--domain", &domain.name, "status", "--json"])
            .output()
            .unwrap();
        if o.status.success() {
            let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
            let ready = v["services"]
                .as_array()
                .unwrap()
                .iter()
                .filter(|s| s["state"] == "ready")
                .count();
            if ready == services {
                return;
            }
        }
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "the README's set never got ready: {}",
            output_text(&o)
        );
        std::thread::sleep(Duration::from_millis(200));
    }
}

#[test]
fn every_readme_command_runs_as_written() {
    let commands = readme_commands();
    assert!(commands.len() >= 10, "{commands:?}");
    let scratch: PathBuf =
        std::env::temp_dir().join(format!("ldvnav-readme-{}", std::process::id()));
    std::fs::create_dir_all(scratch.join("out")).unwrap();
    let mut up: Option<UpRun> = None;
    let mut covered = Vec::new();
    for line in &commands {
        assert!(
            !line.contains(['"', '\'', '|', '>', '<', '&', ';', '$']),
            "{line}: README commands are plain words (this test splits on spaces)"
        );
        let t0 = Instant::now();
        if let Some(rest) = line.strip_prefix(CARGO_RUN) {
            let mut args: Vec<String> = rest
                .split_whitespace()
                .map(|a| match a.strip_prefix("out/") {
                    Some(p) => scratch.join("out").join(p).display().to_string(),
                    None => a.to_string(),
                })
                .collect();
            match args[0].as_str() {
                "up" => {
                    let domain = Domain::unique("readme");
                    args.extend(["--domain".into(), domain.name.clone()]);
                    args.extend(["--duration-s".into(), "900".into()]);
                    let (child, stderr) = common::supervised::spawn_reading_stderr(
                        Command::new(bin()).args(&args).current_dir(root()),
                    );
                    // Every service of the default set (config/vehicle.toml) ready.
                    let set = std::fs::read_to_string(root().join("config/vehicle.toml")).unwrap();
                    ctl_ready(&domain, set.matches("[[service]]").count());
                    up = Some(UpRun {
                        child: Some(child),
                        domain,
                        stderr: Some(stderr),
                    });
                }
                "ctl" => {
                    let set = up
                        .as_mut()
                        .unwrap_or_else(|| panic!("{line}: no `up` before it in the README"));
                    let o = Command::new(bin())
                        .args(&args)
                        .current_dir(root())
                        .env("LDVNAV_DOMAIN", &set.domain.name)
                        .output()
                        .unwrap();
                    assert!(o.status.success(), "{line}: {}", output_text(&o));
                    if args.iter().any(|a| a == "--json") {
                        let v: serde_json::Value = serde_json::from_slice(&o.stdout)
                            .unwrap_or_else(|e| panic!("{line}: not JSON ({e})"));
                        assert_eq!(v["schema"], 1, "{v}");
                        let set =
                            std::fs::read_to_string(root().join("config/vehicle.toml")).unwrap();
                        let n = set.matches("[[service]]").count();
                        assert_eq!(v["services"].as_array().map(Vec::len), Some(n), "{v}");
                        assert!(v["navigation"]["aiding"].is_string(), "{v}");
                    }
                    if args.get(1).map(String::as_str) == Some("stop") {
                        let mut child = set.child.take().unwrap();
                        let t0 = Instant::now();
                        let status = loop {
                            if let Some(s) = child.try_wait().unwrap() {
                                break s;
                            }
                            assert!(t0.elapsed() < Duration::from_secs(30), "up did not stop");
                            std::thread::sleep(Duration::from_millis(50));
                        };
                        let err = set.stderr.take().unwrap().join().unwrap();
                        assert!(status.success(), "up: {status}: {err}");
                        // The summary: run time, distance, solutions, faults, the recording.
                        assert!(err.contains("ldvnav up: ran "), "{err}");
                        assert!(err.contains("faults seen:"), "{err}");
                        let rec = format!("out/{}/drive.mcap", set.domain.name);
                        assert!(err.contains(&rec), "no recording path {rec}: {err}");
                    }
                }
                "sim" => {
                    if let Some(i) = args.iter().position(|a| a == "--duration-s")
                        && args[i + 1] == "3600"
                    {
                        args[i + 1] = "420".into();
                    }
                    run_ok(line, Command::new(bin()).args(&args));
                }
                "replica" => {
                    args.push("--help".into());
                    run_ok(line, Command::new(bin()).args(&args));
                }
                _ => {
                    run_ok(line, Command::new(bin()).args(&args));
                }
            }
        } else if line == "tools/test.sh" {
            run_ok(line, Command::new("bash").args(["-n", "tools/test.sh"]));
        } else if let Some(rest) = line.strip_prefix("tools/soak.sh") {
            let speed = rest.split_whitespace().nth(1).unwrap_or("20").to_string();
            let o = run_ok(
                line,
                Command::new("tools/soak.sh")
                    .args(["1", &speed])
                    .env("SAMPLE_S", "20"),
            );
            assert!(output_text(&o).contains("change per process"), "{line}");
        } else {
            panic!("{line}: a README command this test neither runs nor maps (add a rule)");
        }
        covered.push(format!("{:6.1} s  {line}", t0.elapsed().as_secs_f64()));
    }
    assert!(
        up.as_ref().is_none_or(|u| u.child.is_none()),
        "the README starts `up` but never stops it"
    );
    drop(up);
    let _ = std::fs::remove_dir_all(&scratch);
    eprintln!("README commands run:\n{}", covered.join("\n"));
}

fn run_ok(line: &str, cmd: &mut Command) -> Output {
    let o = cmd.current_dir(root()).output().unwrap();
    assert!(o.status.success(), "{line}: {}", output_text(&o));
    o
}
