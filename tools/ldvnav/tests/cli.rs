//! End-to-end through the real binary, as a user runs it: sim → run (each mode) → eval.

mod common;

use std::path::Path;
use std::process::Command;

use common::{bin, ok, root, run, simulate_smoke, tmp};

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

/// `ldvnav calibrate` on the replica's calibration run: the default uses the GPS velocity as
/// well as the positions for eq (28)'s distance and eq (29)'s direction (issue 4), the flags
/// give the paper's positions-only forms, the model's 1σ of the combination is below the
/// positions' own, and without the sheet's `[gps]` section only the positions-only forms run.
#[test]
fn calibrate_flags_choose_the_gps_measurements() {
    let d = tmp("calibrate");
    let sim = d.join("cal.mcap");
    let r = root();
    run(Command::new(bin())
        .current_dir(&r)
        .args([
            "sim",
            "--scenario",
            "config/scenarios/paper-2018-calibration.toml",
            "--seed",
            "1000001",
            "--vehicle-seed",
            "1",
            "--out",
        ])
        .arg(&sim));
    let calibrate = |extra: &[&str], sensors: Option<&Path>| {
        let mut cmd = Command::new(bin());
        cmd.current_dir(&r)
            .args(["calibrate", "--json", "--input"])
            .arg(&sim)
            .arg("--out")
            .arg(d.join("cal.toml"))
            .args(extra);
        if let Some(s) = sensors {
            cmd.arg("--sensors").arg(s);
        }
        cmd.output().expect("spawn ldvnav")
    };
    let json = |o: &std::process::Output| -> serde_json::Value {
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        serde_json::from_slice(&o.stdout).unwrap()
    };
    let comb = json(&calibrate(&[], None));
    let paper = json(&calibrate(
        &[
            "--gps-distance",
            "position-difference",
            "--gps-direction",
            "line-fit",
        ],
        None,
    ));
    let f = |v: &serde_json::Value, k: &str| v[k].as_f64().unwrap();
    assert_eq!(comb["methods"]["distance"], "combined");
    assert_eq!(paper["methods"]["direction"], "line-fit");
    assert_eq!(f(&comb, "scale_factor"), f(&comb, "scale_factor_combined"));
    assert_eq!(
        f(&paper, "scale_factor"),
        f(&comb, "scale_factor_position_difference")
    );
    assert_eq!(
        f(&paper, "mounting_heading_deg"),
        f(&comb, "mounting_heading_line_fit_deg")
    );
    assert!(f(&comb, "scale_factor_sigma_ppm") < f(&paper, "scale_factor_sigma_ppm"));
    assert!(f(&comb, "mounting_heading_sigma_deg") < f(&paper, "mounting_heading_sigma_deg"));
    let text = std::fs::read_to_string(d.join("cal.toml")).unwrap();
    assert!(text.contains("# GPS direction for θ: line-fit"), "{text}");

    // A sheet without the GPS error model.
    let sheet = std::fs::read_to_string(r.join("config/sensors/paper-2018.toml")).unwrap();
    let bare = d.join("no-gps.toml");
    std::fs::write(&bare, sheet.split("[gps]").next().unwrap()).unwrap();
    let refused = calibrate(&[], Some(&bare));
    assert!(!refused.status.success());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("[gps]"));
    let bare_paper = json(&calibrate(
        &[
            "--gps-distance",
            "position-difference",
            "--gps-direction",
            "line-fit",
        ],
        Some(&bare),
    ));
    assert_eq!(f(&bare_paper, "scale_factor"), f(&paper, "scale_factor"));
    assert!(bare_paper["scale_factor_sigma_ppm"].is_null());
    let _ = std::fs::remove_dir_all(&d);
}
