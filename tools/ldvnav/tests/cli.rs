//! End-to-end through the real binary, as a user runs it: sim → run (each mode) → eval.

mod common;

use std::path::Path;
use std::process::Command;

use common::{bin, ok, root, simulate_smoke, tmp};

fn max_error(json: &str) -> f64 {
    let v: serde_json::Value = serde_json::from_str(json).unwrap();
    v["max_horizontal_error_m"].as_f64().unwrap()
}

/// `ldvnav eval`'s maximum horizontal error of `nav` against the truth in `sim`.
fn eval_max(sim: &Path, nav: &Path) -> f64 {
    let json = ok(Command::new(bin())
        .args(["eval", "--json", "--truth"])
        .arg(sim)
        .arg("--nav")
        .arg(nav));
    max_error(&json)
}

/// The smoke replica: the paper's ordering of modes (pure SINS ≫ 1-D > 2-D) on a few minutes of
/// jolting drive with the replica's sensors.
#[test]
fn smoke_replica_orders_the_modes() {
    let d = tmp("smoke");
    let sim = d.join("smoke.mcap");
    let r = root();
    simulate_smoke(&sim);
    let mut err = Vec::new();
    for mode in ["pure-sins", "ldv1d", "ldv2d"] {
        let nav = d.join(format!("nav-{mode}.mcap"));
        ok(Command::new(bin())
            .current_dir(&r)
            .args([
                "run",
                "--sensors",
                "config/sensors/smoke.toml",
                "--mode",
                mode,
                "--input",
            ])
            .arg(&sim)
            .arg("--out")
            .arg(&nav));
        err.push(eval_max(&sim, &nav));
    }
    eprintln!(
        "smoke max horizontal error: pure SINS {:.2} m, 1-D {:.2} m, 2-D {:.2} m",
        err[0], err[1], err[2]
    );
    assert!(
        err[0] > 2.0 * err[1],
        "pure SINS {} vs 1-D {}",
        err[0],
        err[1]
    );
    assert!(err[1] > err[2], "1-D {} vs 2-D {}", err[1], err[2]);
    let _ = std::fs::remove_dir_all(&d);
}

/// `run --mode ldv-beam [--smooth]` end to end: the smoothed output is not worse than the
/// forward one, and `--smooth` is refused for the paper's modes.
#[test]
fn beam_mode_runs_forward_and_smoothed() {
    let d = tmp("beam");
    let sim = d.join("smoke.mcap");
    let r = root();
    simulate_smoke(&sim);
    let mut err = Vec::new();
    for smooth in [false, true] {
        let nav = d.join(format!("nav-{smooth}.mcap"));
        let mut cmd = Command::new(bin());
        cmd.current_dir(&r)
            .args([
                "run",
                "--sensors",
                "config/sensors/smoke.toml",
                "--mode",
                "ldv-beam",
            ])
            .arg("--input")
            .arg(&sim)
            .arg("--out")
            .arg(&nav);
        if smooth {
            cmd.arg("--smooth");
        }
        ok(&mut cmd);
        err.push(eval_max(&sim, &nav));
    }
    eprintln!(
        "smoke beam-level max error: forward {:.2} m, smoothed {:.2} m",
        err[0], err[1]
    );
    assert!(
        err[1] <= err[0],
        "smoothed {} vs forward {}",
        err[1],
        err[0]
    );
    let out = Command::new(bin())
        .current_dir(&r)
        .args(["run", "--mode", "ldv2d", "--smooth", "--input"])
        .arg(&sim)
        .arg("--out")
        .arg(d.join("x.mcap"))
        .output()
        .expect("spawn");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("ldv-beam"));
    let _ = std::fs::remove_dir_all(&d);
}

/// Bad input is named: an unknown sensor key, a missing file, a file that is not MCAP.
#[test]
fn bad_inputs_give_clear_errors() {
    let d = tmp("bad");
    let sensors = d.join("s.toml");
    let text = std::fs::read_to_string(root().join("config/sensors/paper-2018.toml")).unwrap();
    std::fs::write(
        &sensors,
        text.replace("[imu]\n", "[imu]\ngyro_bias = 1.0\n"),
    )
    .unwrap();
    let junk = d.join("junk.mcap");
    std::fs::write(&junk, b"this is not an mcap file at all").unwrap();
    let out = Command::new(bin())
        .args(["run", "--mode", "ldv2d", "--input"])
        .arg(&junk)
        .arg("--out")
        .arg(d.join("o.mcap"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(e.contains("junk.mcap"), "{e}");
    let out = Command::new(bin())
        .args(["run", "--mode", "ldv2d", "--sensors"])
        .arg(&sensors)
        .arg("--input")
        .arg(&junk)
        .arg("--out")
        .arg(d.join("o.mcap"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(e.contains("gyro_bias") && e.contains("s.toml"), "{e}");
    let out = Command::new(bin())
        .args(["sim", "--scenario", "/nonexistent.toml", "--out"])
        .arg(d.join("x.mcap"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent.toml"));
    let _ = std::fs::remove_dir_all(&d);
}
