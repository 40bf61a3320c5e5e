//! End-to-end through the real binary, as a user runs it: sim → run (each mode) → eval.

mod common;

use std::path::Path;
use std::process::Command;

use common::{bin, ok, root, run, simulate_smoke, smoke_sim, tmp};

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

/// `ldvnav replica` runs each seed's drives and rows in parallel: the table and the JSON are
/// the same bytes with one worker thread and with two (every run is computed alone from its
/// inputs and the results are assembled in a fixed order). The smoke drive stands in for the
/// 2.2 h one (and for the dropout drive), with alignment and fault times that fit it. A study
/// over several vehicles (`--vehicle-seeds 2,1`) holds each vehicle's drives, and vehicle 1's
/// seed 1 there is the same result as in the one-vehicle study: a drive does not depend on
/// which other vehicles the study holds.
#[test]
fn replica_results_do_not_depend_on_the_thread_count() {
    let d = tmp("replica-threads");
    let r = root();
    let run_with = |threads: &str, seeds: &str, vehicles: &str| -> (String, String) {
        let out = d.join(format!("threads-{threads}-vehicles-{vehicles}"));
        ok(Command::new(bin()).current_dir(&r).args([
            "replica",
            "--seeds",
            seeds,
            "--vehicle-seeds",
            vehicles,
            "--scenario",
            "config/scenarios/smoke.toml",
            "--robustness-scenario",
            "config/scenarios/smoke.toml",
            "--sensors",
            "config/sensors/smoke.toml",
            "--alignment-windows-s",
            "60",
            "--fault-from-s",
            "100,150",
            "--threads",
            threads,
            "--out",
            out.to_str().unwrap(),
        ]));
        (
            std::fs::read_to_string(out.join("table.md")).unwrap(),
            std::fs::read_to_string(out.join("replica.json")).unwrap(),
        )
    };
    let (t1, j1) = run_with("1", "2", "1");
    let (t2, j2) = run_with("2", "2", "1");
    assert!(t1.contains("| 2-D LDV/SINS |"), "{t1}");
    assert!(t1.contains("| 60 |"), "{t1}");
    assert!(t1.contains("vehicle seed 1, 2 drives"), "{t1}");
    assert_eq!(t1, t2);
    assert_eq!(j1, j2);

    let (tv, jv) = run_with("2", "1", "2,1");
    assert!(tv.contains("vehicle seeds 2, 1, 2 drives"), "{tv}");
    let seeds = |j: &str| -> Vec<serde_json::Value> {
        let v: serde_json::Value = serde_json::from_str(j).unwrap();
        v["seeds"].as_array().unwrap().clone()
    };
    let (one, many) = (seeds(&j1), seeds(&jv));
    let pick = |v: &[serde_json::Value], vehicle: u64| -> serde_json::Value {
        v.iter()
            .find(|s| s["vehicle_seed"] == vehicle && s["seed"] == 1)
            .unwrap_or_else(|| panic!("no vehicle {vehicle} seed 1"))
            .clone()
    };
    assert_eq!(pick(&one, 1), pick(&many, 1));
    // Another vehicle draw is another drive (its biases, scale factors and mounting differ).
    assert_ne!(
        pick(&many, 2)["rows"]["ldv2d"],
        pick(&many, 1)["rows"]["ldv2d"]
    );
    let vehicles: serde_json::Value = serde_json::from_str(&jv).unwrap();
    assert_eq!(vehicles["vehicles"].as_array().map(Vec::len), Some(2));
    let _ = std::fs::remove_dir_all(&d);
}

/// `ldvnav replica --route-seeds`: the drives go on generated routes of the scenario's kind,
/// one per seed (here the 15 min peer drive's class, two routes), each route a drive of its
/// own length, and the table says which routes it holds.
#[test]
fn replica_over_generated_routes_drives_each_route() {
    let d = tmp("replica-routes");
    let out = d.join("out");
    ok(Command::new(bin()).current_dir(root()).args([
        "replica",
        "--seeds",
        "1",
        "--route-seeds",
        "3,4",
        "--scenario",
        "config/scenarios/peer-gnss.toml",
        "--robustness-scenario",
        "config/scenarios/peer-gnss.toml",
        "--alignment-windows-s",
        "300",
        "--fault-from-s",
        "400,500",
        "--out",
        out.to_str().unwrap(),
    ]));
    let table = std::fs::read_to_string(out.join("table.md")).unwrap();
    assert!(
        table.contains("vehicle seed 1, generated routes 3, 4, 2 drives"),
        "{table}"
    );
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("replica.json")).unwrap()).unwrap();
    let seeds = j["seeds"].as_array().unwrap();
    let routes: Vec<u64> = seeds
        .iter()
        .filter_map(|s| s["route_seed"].as_u64())
        .collect();
    assert_eq!(routes, [3, 4]);
    let dist: Vec<f64> = seeds
        .iter()
        .map(|s| s["rows"]["ldv2d"]["distance_m"].as_f64().unwrap())
        .collect();
    // Two routes of the peer class (12 blocks of ≈ 650 m): kilometres each, not the same.
    assert!(
        dist.iter().all(|&m| (3000.0..20000.0).contains(&m)),
        "{dist:?}"
    );
    assert!((dist[0] - dist[1]).abs() > 1.0, "{dist:?}");
    // The calibration drive keeps its own route: both routes' drives take the same
    // calibration (run once, shared).
    let cal =
        |r: u64| std::fs::read_to_string(out.join(format!("calibration-route{r}-seed1.toml")));
    assert_eq!(cal(3).unwrap(), cal(4).unwrap());
    let _ = std::fs::remove_dir_all(&d);
}

/// The smoke replica: every mode's error on a few minutes of jolting drive with the replica's
/// sensors, and the 2-D LDV's advantage over the 1-D (eq 7).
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
    // Each mode against its own figure (noise seed 3, the smoke sheet's 60 s window): pure
    // SINS 48.2 m (limited over a few minutes by the window's heading, like the aided modes),
    // 1-D 64.2 m (the forward beam's jolt error, eq 7), 2-D 12.0 m. (Before the sheet named
    // the IMU triad's scale factors and non-orthogonality: 29.9, 110.9, 31.8 m. With them the
    // aligner fits the gyros' yaw coupling and the gravity terms, and its heading at the
    // hand-over moves, vehicle 1 on this route from ≈ −0.9° to ≈ −1.4° (`ldvnav study align`),
    // within its σ of ≈ 1.4°: pure SINS and 2-D, both heading-limited, move together. Without
    // a calibration file the 1-D and 2-D filters estimate the LDV's scale and mounting as
    // states since 24 Dec 2026 (18 states): 2-D 42.1 → 18.0 m, the rest of it the window's
    // dead reckoning and hand-over heading; 1-D 117.5 → 82.3 m, still the jolts of eq 7. Since
    // the velocity navigator keeps P in the coordinates the LDV measures (25 Dec 2026, its
    // heading no longer read out of the linearisation: RESULTS.md, "The heading leak"): 2-D
    // 18.0 → 12.0 m, 1-D 82.3 → 64.2 m.) The run is deterministic,
    // so the band is for another machine's floating point and small retuning: within 1.5× of
    // the figure either way. Above it is a regression; far below it the evaluation is not
    // measuring what it should (a solution compared with itself, a truth read as the nav).
    for (name, e, measured) in [
        ("pure SINS", err[0], 48.2),
        ("1-D", err[1], 64.2),
        ("2-D", err[2], 12.0),
    ] {
        assert!(
            (measured / 1.5..=measured * 1.5).contains(&e),
            "{name}: {e} m, measured {measured} m"
        );
    }
    assert!(err[1] > 2.0 * err[2], "1-D {} vs 2-D {}", err[1], err[2]);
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
    // The figures themselves (measured: forward 2.86 m, smoothed 0.22 m on the same
    // deterministic drive as above), 1.5× plus 5 cm: what the ordering alone would let through
    // is both getting worse together, e.g. back to the paper 2-D filter's 31.8 m.
    for (name, e, measured) in [("forward", err[0], 2.86), ("smoothed", err[1], 0.22)] {
        assert!(
            e < 1.5 * measured + 0.05,
            "beam-level {name}: {e} m, measured {measured} m"
        );
    }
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

/// A drive that stays parked (the smoke scenario cut after its first, parked segment): the
/// alignment never completes. The offline run and `run --services` end with the same error
/// and exit code; before, the service set waited for a hand-over that never came.
#[test]
fn run_services_ends_with_the_offline_error_when_the_alignment_never_completes() {
    let d = tmp("noalign");
    let text = std::fs::read_to_string(root().join("config/scenarios/smoke.toml")).unwrap();
    let cut = text.match_indices("[[segment]]").nth(1).unwrap().0;
    let scenario = d.join("parked.toml");
    std::fs::write(&scenario, &text[..cut]).unwrap();
    let drive = d.join("parked.mcap");
    run(Command::new(bin())
        .args(["sim", "--scenario"])
        .arg(&scenario)
        .arg("--out")
        .arg(&drive));
    let mut outcomes = Vec::new();
    for services in [false, true] {
        let mut cmd = Command::new(bin());
        cmd.current_dir(root())
            .args([
                "run",
                "--mode",
                "ldv-beam",
                "--sensors",
                "config/sensors/smoke.toml",
            ])
            .arg("--input")
            .arg(&drive)
            .arg("--out")
            .arg(d.join("nav.mcap"))
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped());
        if services {
            cmd.arg("--services");
        }
        let mut child = cmd.spawn().unwrap();
        let t0 = std::time::Instant::now();
        while child.try_wait().unwrap().is_none() {
            if t0.elapsed() > std::time::Duration::from_secs(60) {
                let _ = child.kill();
                panic!("run (services: {services}) still waiting after 60 s");
            }
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        let out = child.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr).to_string();
        let line = err
            .lines()
            .find(|l| l.starts_with("ldvnav: error:"))
            .unwrap_or_else(|| panic!("no error line (services: {services}):\n{err}"))
            .to_string();
        assert!(line.contains("no alignment"), "{line}");
        outcomes.push((out.status.code(), line));
    }
    assert_eq!(outcomes[0], outcomes[1]);
    assert!(!d.join("nav.mcap").exists(), "no output from a failed run");
    let _ = std::fs::remove_dir_all(&d);
}

/// The processes of one domain (`--domain <name>` on their command line).
fn processes_of_domain(stem: &str) -> Vec<u32> {
    let mut pids = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let Ok(cmd) = std::fs::read(e.path().join("cmdline")) else {
            continue;
        };
        let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
        let zombie = std::fs::read_to_string(e.path().join("stat")).is_ok_and(|s| {
            s.rsplit(')')
                .next()
                .is_some_and(|r| r.trim_start().starts_with('Z'))
        });
        if cmd.contains(stem) && !zombie {
            pids.push(pid);
        }
    }
    pids
}

/// `ldvnav run --services` killed with SIGKILL while its services run: they follow it (a
/// parent-death signal) instead of running on and holding the domain's shared memory.
#[test]
fn services_of_a_killed_run_follow_it() {
    let d = tmp("orphans");
    let drive = d.join("smoke.mcap");
    simulate_smoke(&drive);
    let mut parent = Command::new(bin())
        .current_dir(root())
        .args([
            "run",
            "--mode",
            "ldv-beam",
            "--sensors",
            "config/sensors/smoke.toml",
        ])
        .arg("--input")
        .arg(&drive)
        .arg("--out")
        .arg(d.join("nav.mcap"))
        .arg("--services")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // The run's domain is `run-<its pid>-0`.
    let stem = format!("--domain run-{}-", parent.id());
    let t0 = std::time::Instant::now();
    let children = loop {
        let c = processes_of_domain(&stem);
        if !c.is_empty() {
            break c;
        }
        assert!(
            parent.try_wait().unwrap().is_none(),
            "the run ended before a service was seen"
        );
        assert!(
            t0.elapsed() < std::time::Duration::from_secs(30),
            "no service started"
        );
        std::thread::sleep(std::time::Duration::from_millis(1));
    };
    parent.kill().unwrap();
    parent.wait().unwrap();
    let t0 = std::time::Instant::now();
    loop {
        let left = processes_of_domain(&stem);
        if left.is_empty() {
            break;
        }
        if t0.elapsed() > std::time::Duration::from_secs(10) {
            for p in &left {
                // SAFETY: kill(2); cleaning up after a failed assertion.
                unsafe {
                    libc::kill(*p as i32, libc::SIGKILL);
                }
            }
            panic!("services {left:?} (of {children:?}) outlived their killed parent");
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    ldvnav_bus::Domain {
        name: format!("run-{}-0", parent.id()),
    }
    .remove_leftovers();
    let _ = std::fs::remove_dir_all(&d);
}

/// No command destroys its input: `run --out` naming the input (directly or through a link) is
/// refused and the input is untouched; `sim` does not overwrite an existing file without
/// `--force`; outputs appear only complete (written under a temporary name, then renamed).
#[test]
fn no_command_overwrites_its_input_or_an_existing_output() {
    let d = tmp("overwrite");
    let drive = d.join("drive.mcap");
    simulate_smoke(&drive);
    let before = std::fs::read(&drive).unwrap();
    let link = d.join("link.mcap");
    std::fs::hard_link(&drive, &link).unwrap();
    for out in [&drive, &link] {
        let o = Command::new(bin())
            .current_dir(root())
            .args(["run", "--mode", "ldv2d", "--input"])
            .arg(&drive)
            .arg("--out")
            .arg(out)
            .output()
            .unwrap();
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && e.contains("refusing to overwrite"),
            "{e}"
        );
    }
    assert!(
        std::fs::read(&drive).unwrap() == before,
        "the input changed"
    );
    let sim = |force: bool| {
        let mut c = Command::new(bin());
        c.current_dir(root())
            .args([
                "sim",
                "--scenario",
                "config/scenarios/smoke.toml",
                "--seed",
                "4",
            ])
            .arg("--out")
            .arg(&drive);
        if force {
            c.arg("--force");
        }
        c.output().unwrap()
    };
    let o = sim(false);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("--force"), "{e}");
    assert!(
        std::fs::read(&drive).unwrap() == before,
        "sim overwrote without --force"
    );
    assert!(sim(true).status.success());
    assert!(
        std::fs::read(&drive).unwrap() != before,
        "--force replaced the file"
    );
    // Nothing half-written is left next to the outputs.
    let names: Vec<String> = std::fs::read_dir(&d)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    assert!(names.iter().all(|n| !n.contains("partial")), "{names:?}");
    let _ = std::fs::remove_dir_all(&d);
}

/// More bad input, each refused with an error naming what is wrong: a directory as `--input`,
/// `record --rotate-mib 0`, `record` on a domain where no set runs, `eval --plots` on a path
/// that cannot be a directory, `calibrate` on a drive that is not straight (the smoke drive
/// turns), `ctl` on a domain that does not exist (which creates nothing).
#[test]
fn more_bad_inputs_are_named() {
    let d = tmp("bad2");
    let drive = d.join("smoke.mcap");
    simulate_smoke(&drive);
    let fails = |args: &[&str], needles: &[&str]| {
        let o = Command::new(bin())
            .current_dir(root())
            .args(args)
            .output()
            .unwrap();
        let e = String::from_utf8_lossy(&o.stderr).to_string();
        assert!(!o.status.success(), "{args:?} succeeded:\n{e}");
        for n in needles {
            assert!(e.contains(n), "{args:?}: {n:?} missing in:\n{e}");
        }
        e
    };
    let dir = d.display().to_string();
    let out = d.join("o.mcap").display().to_string();
    fails(
        &["run", "--mode", "ldv2d", "--input", &dir, "--out", &out],
        &[&dir, "a directory"],
    );
    let nosuch = format!("nosuch-{}", std::process::id());
    fails(
        &["record", "--domain", &nosuch, "--out", &out],
        &["no service set is running", &nosuch],
    );
    fails(
        &[
            "service",
            "recorder",
            "--domain",
            &nosuch,
            "--out",
            &out,
            "--rotate-mib",
            "0",
        ],
        &["--rotate-mib 0"],
    );
    let shm_before = std::fs::read_dir("/dev/shm").unwrap().count();
    fails(
        &["ctl", "--domain", &nosuch, "status"],
        &["no supervisor", &nosuch],
    );
    assert!(
        !Path::new(&format!("/tmp/iceoryx2/ldvnav-{nosuch}")).exists(),
        "ctl created the domain"
    );
    let leftovers: Vec<String> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(&nosuch))
        .collect();
    assert!(
        leftovers.is_empty(),
        "{leftovers:?} (of {shm_before} files)"
    );
    let nav = d.join("nav.mcap");
    run(Command::new(bin())
        .current_dir(root())
        .args([
            "run",
            "--mode",
            "ldv2d",
            "--sensors",
            "config/sensors/smoke.toml",
        ])
        .arg("--input")
        .arg(&drive)
        .arg("--out")
        .arg(&nav));
    let plots = format!("{}/x", drive.display());
    fails(
        &[
            "eval",
            "--truth",
            drive.to_str().unwrap(),
            "--nav",
            nav.to_str().unwrap(),
            "--plots",
            &plots,
        ],
        &["--plots", &plots],
    );
    let cal = d.join("cal.toml");
    fails(
        &[
            "calibrate",
            "--sensors",
            "config/sensors/smoke.toml",
            "--input",
            drive.to_str().unwrap(),
            "--out",
            cal.to_str().unwrap(),
        ],
        &["not a straight calibration drive", "rms"],
    );
    assert!(!cal.exists(), "a calibration was written");
    let _ = std::fs::remove_dir_all(&d);
}

/// Makes a FIFO at `path` and reads it on a thread: the bytes a command writes into it.
fn fifo_reader(path: &Path) -> std::thread::JoinHandle<Vec<u8>> {
    let c = std::ffi::CString::new(path.as_os_str().as_encoded_bytes()).unwrap();
    // SAFETY: `c` is a valid NUL-terminated path for the call's duration.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0, "mkfifo");
    let p = path.to_path_buf();
    // The open blocks until the command opens the FIFO to write; a command that renamed a
    // file over it instead leaves this thread blocked, and the assertions below fail first.
    std::thread::spawn(move || std::fs::read(p).unwrap())
}

fn is_fifo(path: &Path) -> bool {
    use std::os::unix::fs::FileTypeExt;
    std::fs::symlink_metadata(path).is_ok_and(|m| m.file_type().is_fifo())
}

/// An output that is no regular file — a FIFO a viewer reads, `/dev/null` — is written into
/// and stays what it was: `sim` and `export` once renamed their finished file over it, which
/// replaced a machine's `/dev/null` with a plain file. `sim` needs no `--force` for it (it
/// destroys nothing). The bytes through the FIFO are the whole output: an MCAP that `eval`
/// reads, the KF-GINS text with one line per solution.
#[test]
fn outputs_into_a_fifo_stay_a_fifo() {
    let d = tmp("fifo");
    let drive = d.join("drive.mcap");
    simulate_smoke(&drive);
    let expected = std::fs::read(&drive).unwrap();
    let fifo = d.join("sim.fifo");
    let reader = fifo_reader(&fifo);
    let o = smoke_sim(&fifo).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(is_fifo(&fifo), "sim replaced the FIFO");
    let got = reader.join().unwrap();
    // simulate_smoke runs the same command: the same bytes.
    assert_eq!(got.len(), expected.len(), "bytes through the FIFO");
    assert!(got == expected, "the FIFO's bytes differ from the file's");

    let nav = d.join("nav.mcap");
    ok(Command::new(bin())
        .current_dir(root())
        .args(["run", "--mode", "ldv2d", "--input"])
        .arg(&drive)
        .arg("--out")
        .arg(&nav));
    let text_fifo = d.join("nav.fifo");
    let reader = fifo_reader(&text_fifo);
    let o = Command::new(bin())
        .current_dir(root())
        .args(["export", "--format", "kf-gins-nav", "--input"])
        .arg(&nav)
        .arg("--out")
        .arg(&text_fifo)
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{e}");
    assert!(is_fifo(&text_fifo), "export replaced the FIFO");
    let text = String::from_utf8(reader.join().unwrap()).unwrap();
    let n: usize = e
        .split_whitespace()
        .find_map(|w| w.parse().ok())
        .expect("export names its solution count");
    assert_eq!(text.lines().count(), n, "{e}");
    assert!(text.lines().all(|l| l.split_whitespace().count() == 11));
    let _ = std::fs::remove_dir_all(&d);
}

/// A one-shot command whose reader closed the pipe (`ldvnav run --json | head -0`) ends as a
/// Unix filter does, by SIGPIPE, with its output file complete and no panic on stderr.
#[test]
fn a_closed_stdout_pipe_ends_a_command_quietly() {
    use std::os::unix::process::ExitStatusExt;
    use std::process::Stdio;
    let d = tmp("sigpipe");
    let drive = d.join("drive.mcap");
    simulate_smoke(&drive);
    let nav = d.join("nav.mcap");
    let mut child = Command::new(bin())
        .current_dir(root())
        .args(["run", "--mode", "ldv2d", "--json", "--input"])
        .arg(&drive)
        .arg("--out")
        .arg(&nav)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // The reader goes away before the command prints.
    drop(child.stdout.take());
    let o = child.wait_with_output().unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!e.contains("panicked"), "{e}");
    assert_eq!(
        o.status.signal(),
        Some(libc::SIGPIPE),
        "{:?}: {e}",
        o.status
    );
    // The JSON summary is printed after the file is written.
    assert!(ldvnav_record::read_all(&nav).is_ok_and(|r| !r.nav.is_empty()));
    let _ = std::fs::remove_dir_all(&d);
}
