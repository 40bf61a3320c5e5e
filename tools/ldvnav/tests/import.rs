//! `ldvnav import`: both formats through the real binary, back through the project reader.

mod common;

use std::path::Path;
use std::process::Command;

use common::{bin, root, run, simulate_smoke, tmp};
use ldvnav_nav::attitude::{quat_from_array, quat_to_euler};
use ldvnav_record::read_all;

/// One CSV row: the tag, then each value with Rust's shortest round-trip formatting.
fn row(csv: &mut String, tag: &str, values: &[f64]) {
    csv.push_str(tag);
    for v in values {
        csv.push(',');
        csv.push_str(&v.to_string());
    }
    csv.push('\n');
}

fn import(format: &str, input: &Path, out: &Path, extra: &[&str]) -> (serde_json::Value, String) {
    let o = run(Command::new(bin())
        .args(["import", "--json", "--format", format, "--input"])
        .arg(input)
        .arg("--out")
        .arg(out)
        .args(extra));
    (
        serde_json::from_slice(&o.stdout).unwrap(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

fn max_error(truth: &Path, nav: &Path) -> f64 {
    let o = run(Command::new(bin())
        .args(["eval", "--json", "--truth"])
        .arg(truth)
        .arg("--nav")
        .arg(nav));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    v["max_horizontal_error_m"].as_f64().unwrap()
}

fn navigate(input: &Path, out: &Path) {
    run(Command::new(bin())
        .current_dir(root())
        .args([
            "run",
            "--sensors",
            "config/sensors/smoke.toml",
            "--mode",
            "ldv2d",
        ])
        .arg("--input")
        .arg(input)
        .arg("--out")
        .arg(out));
}

/// A simulator drive exported to the documented CSV (Rust's `{}` of an f64 is the shortest
/// text that parses back to the same value), imported again: the sensor streams come back
/// bit for bit, truth to rounding of the degree conversion, and navigating the import gives
/// the same errors as navigating the original.
#[test]
fn csv_round_trip_navigates_like_the_original() {
    let d = tmp("csv");
    let sim = d.join("sim.mcap");
    simulate_smoke(&sim);
    let orig = read_all(&sim).unwrap();
    let mut csv = String::from("# ldvnav CSV v1, exported by the import test\n");
    csv.push_str("stream,t_s,...\n");
    let t = |ns: u64| ns as f64 * 1e-9;
    for s in &orig.truth {
        let e = quat_to_euler(&quat_from_array(&s.q_nb));
        let [ve, vn, vu] = s.vel_enu_m_per_s;
        let (lat, lon) = (s.lat_rad.to_degrees(), s.lon_rad.to_degrees());
        let att = [e.roll_rad, e.pitch_rad, e.heading_rad()].map(f64::to_degrees);
        let values = [t(s.t_ns), lat, lon, s.height_m, ve, vn, vu];
        row(
            &mut csv,
            "truth",
            &[&values[..], &att, &[s.distance_m]].concat(),
        );
    }
    for s in &orig.imu {
        let (a, b) = (s.dtheta_rad, s.dv_m_per_s);
        row(
            &mut csv,
            "imu",
            &[t(s.t_ns), a[0], a[1], a[2], b[0], b[1], b[2]],
        );
    }
    for s in &orig.ldv {
        let valid = [s.status & 1, (s.status >> 1) & 1].map(f64::from);
        let values = [t(s.t_ns), s.doppler_fwd_hz, s.doppler_bwd_hz];
        row(&mut csv, "ldv", &[&values[..], &valid].concat());
    }
    for s in &orig.gps {
        let (lat, lon) = (s.lat_rad.to_degrees(), s.lon_rad.to_degrees());
        let head = [t(s.t_ns), lat, lon, s.height_m];
        let tail = [f64::from(s.num_sats)];
        let all = [&head[..], &s.vel_enu_m_per_s, &s.pos_std_enu_m, &tail].concat();
        row(&mut csv, "gps", &all);
    }
    let csv_path = d.join("drive.csv");
    std::fs::write(&csv_path, csv).unwrap();
    let imported = d.join("imported.mcap");
    let (summary, _) = import("csv", &csv_path, &imported, &[]);
    assert_eq!(summary["rejected_rows"], 0);
    assert_eq!(summary["imu"], orig.imu.len());

    let got = read_all(&imported).unwrap();
    assert!(got.is_intact());
    // Sensor streams: exact, including times, sequence numbers and IMU intervals.
    assert!(got.imu == orig.imu, "IMU differs after the CSV round trip");
    let ldv_same = got.ldv.iter().zip(&orig.ldv).all(|(a, b)| {
        (a.t_ns, a.doppler_fwd_hz, a.doppler_bwd_hz, a.status & 3)
            == (b.t_ns, b.doppler_fwd_hz, b.doppler_bwd_hz, b.status & 3)
    });
    assert!(ldv_same && got.ldv.len() == orig.ldv.len());
    assert_eq!(got.gps.len(), orig.gps.len());
    for (a, b) in got.gps.iter().zip(&orig.gps) {
        assert_eq!(a.t_ns, b.t_ns);
        assert!((a.lat_rad - b.lat_rad).abs() < 1e-15);
        assert_eq!(a.pos_std_enu_m, b.pos_std_enu_m);
    }
    assert_eq!(got.truth.len(), orig.truth.len());
    for (a, b) in got.truth.iter().zip(&orig.truth) {
        assert!((a.lon_rad - b.lon_rad).abs() < 1e-15 && a.distance_m == b.distance_m);
        let dot: f64 = a.q_nb.iter().zip(&b.q_nb).map(|(x, y)| x * y).sum();
        assert!(1.0 - dot.abs() < 1e-12, "truth attitude at {} ns", a.t_ns);
    }

    navigate(&sim, &d.join("nav-orig.mcap"));
    navigate(&imported, &d.join("nav-imported.mcap"));
    let e_orig = max_error(&sim, &d.join("nav-orig.mcap"));
    let e_imp = max_error(&imported, &d.join("nav-imported.mcap"));
    assert!(
        (e_orig - e_imp).abs() < 1e-6,
        "original {e_orig} m, imported {e_imp} m"
    );
    let _ = std::fs::remove_dir_all(&d);
}

/// A level KF-GINS IMU at rest: front-right-down, so the gravity reaction is −g·dt on its z
/// (down) axis, which must become +g·dt on our z (up); front goes to our y, right to our x.
/// Every axis carries a distinct value, so a swap or a sign shows.
#[test]
fn kf_gins_is_converted_to_our_body_frame_and_time_base() {
    let d = tmp("kfgins");
    let dt = 0.005;
    let t0 = 456_300.0;
    let mut imu = String::new();
    for i in 0..400 {
        let k = i as f64 * 1e-9;
        let t = format!("{:.3}", t0 + (i + 1) as f64 * dt);
        let values = [
            3.5e-7 + k,
            1e-9 + k,
            3.1e-7 + k,
            2e-5 + k,
            -3e-5 + k,
            -9.8 * dt,
        ];
        let cols: Vec<String> = values.iter().map(|v| format!("{v:e}")).collect();
        imu.push_str(&format!("{t} {}\n", cols.join(" ")));
    }
    imu.push_str("456302.010 1 2 3 4 5\n"); // six fields
    imu.push_str("456302.015 1 2 nan 4 5 6\n"); // not a number
    let imu_path = d.join("imu.txt");
    std::fs::write(&imu_path, imu).unwrap();
    let gnss_path = d.join("gnss.txt");
    std::fs::write(
        &gnss_path,
        "456300.000 30.4447873 114.4718019 20.910 0.005 0.004 0.008\n\
         456301.000 30.4447874 114.4718020 20.911 0.006 0.004 0.009\n",
    )
    .unwrap();
    let out = d.join("kfgins.mcap");
    let (summary, stderr) = import(
        "kf-gins",
        &imu_path,
        &out,
        &["--gnss", gnss_path.to_str().unwrap()],
    );
    assert_eq!(summary["rejected_rows"], 2, "{stderr}");
    assert!(
        stderr.contains("imu.txt:401") && stderr.contains("7 fields"),
        "{stderr}"
    );
    assert!(
        stderr.contains("imu.txt:402") && stderr.contains("`nan`"),
        "{stderr}"
    );
    let rec = read_all(&out).unwrap();
    assert_eq!(rec.imu.len(), 400);
    // Epoch: the start of the first increment, which is also the first GNSS time.
    assert_eq!(
        rec.metadata["ldvnav.import"]["epoch_s"]
            .parse::<f64>()
            .unwrap(),
        t0
    );
    for (i, s) in rec.imu.iter().enumerate() {
        let k = i as f64 * 1e-9;
        assert_eq!(s.t_ns, (i as u64 + 1) * 5_000_000);
        assert_eq!(s.interval_ns, 5_000_000);
        assert_eq!(s.seq, i as u64);
        assert_eq!(s.dtheta_rad, [1e-9 + k, 3.5e-7 + k, -(3.1e-7 + k)]);
        assert_eq!(s.dv_m_per_s, [-3e-5 + k, 2e-5 + k, 9.8 * dt]);
    }
    assert_eq!(rec.gps.len(), 2);
    assert_eq!(rec.gps[1].t_ns, 1_000_000_000);
    assert_eq!(rec.gps[0].pos_std_enu_m, [0.004, 0.005, 0.008]);
    let start = &rec.metadata["ldvnav.start"];
    assert!((start["lat_deg"].parse::<f64>().unwrap() - 30.4447873).abs() < 1e-9);
    let _ = std::fs::remove_dir_all(&d);
}

/// Bad CSV rows are skipped one by one, each named by file and line; the rest is imported.
#[test]
fn bad_csv_rows_are_named_and_skipped() {
    let d = tmp("badcsv");
    let p = d.join("bad.csv");
    std::fs::write(
        &p,
        "stream,t_s,...\n\
         imu,0.005,1e-6,2e-6,3e-6,0.1,0.2,0.049\n\
         imu,0.010,1e-6,2e-6,3e-6,0.1,0.2,0.049\n\
         imu,0.010,1e-6,2e-6,3e-6,0.1,0.2,0.049\n\
         imu,0.015,1e-6,2e-6,3e-6,0.1,0.2\n\
         ldv,0.010,1000,1001,1,2\n\
         ldv,0.010,1000,1001,1,0\n\
         odo,0.010,3\n\
         gps,0.5,30,114,20,1,,0,1,1,2,9\n\
         gps,1.0,30,114,20,,,,1,1,2,9\n\
         imu,0.020,1e-6,2e-6,3e-6,0.1,0.2,0.049\n",
    )
    .unwrap();
    let out = d.join("o.mcap");
    let (summary, stderr) = import("csv", &p, &out, &[]);
    assert_eq!(summary["rejected_rows"], 5, "{stderr}");
    for (line, what) in [
        (4, "does not increase"),
        (5, "needs 8 fields"),
        (6, "expected 0 or 1"),
        (8, "unknown row tag `odo`"),
        (9, "all three velocities"),
    ] {
        assert!(
            stderr.contains(&format!("bad.csv:{line}: ")) && stderr.contains(what),
            "line {line} ({what}) not reported in:\n{stderr}"
        );
    }
    let rec = read_all(&out).unwrap();
    assert_eq!(rec.imu.len(), 3);
    assert_eq!(rec.ldv.len(), 1);
    assert_eq!(rec.ldv[0].status, 1);
    assert_eq!(rec.gps.len(), 1);
    assert_eq!(rec.gps[0].status, 1, "position valid, velocity not given");
    let _ = std::fs::remove_dir_all(&d);
}

/// `ldvnav import` that must fail: exit status and stderr.
fn import_fails(input: &Path, out: &Path) -> String {
    let o = Command::new(bin())
        .args(["import", "--format", "csv", "--input"])
        .arg(input)
        .arg("--out")
        .arg(out)
        .output()
        .expect("spawn ldvnav");
    assert!(
        !o.status.success(),
        "import of {} succeeded",
        input.display()
    );
    assert!(!out.exists(), "a failed import left {}", out.display());
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// 20 IMU rows at 200 Hz from `t0` and an LDV row, as CSV text.
fn regular_rows(t0: f64) -> String {
    let mut csv = String::new();
    for i in 1..=20 {
        let t = t0 + i as f64 * 0.005;
        csv.push_str(&format!("imu,{t},1e-6,2e-6,3e-6,0.1,0.2,0.049\n"));
    }
    csv.push_str(&format!("ldv,{},1000,1001,1,1\n", t0 + 0.05));
    csv
}

/// Issue 14: one wrong stamp (`imu,1e9,…` in the middle, `imu,1e300,…` at the end) costs its
/// own row, not the rest of the stream; each is named by its line.
#[test]
fn outlier_timestamps_cost_their_own_rows() {
    let d = tmp("outlier");
    let p = d.join("o.csv");
    let mut rows: Vec<String> = regular_rows(100.0).lines().map(String::from).collect();
    rows.insert(8, "imu,1e9,1e-6,2e-6,3e-6,0.1,0.2,0.049".into()); // line 9
    rows.push("imu,1e300,1e-6,2e-6,3e-6,0.1,0.2,0.049".into()); // line 23
    rows.push("imu,2e9,1e-6,2e-6,3e-6,0.1,0.2,0.049".into()); // line 24: after the drive
    std::fs::write(&p, rows.join("\n")).unwrap();
    let (summary, stderr) = import("csv", &p, &d.join("o.mcap"), &[]);
    assert_eq!(summary["rejected_rows"], 3, "{stderr}");
    assert_eq!(summary["imu"], 20, "{stderr}");
    for (line, what) in [
        (9, "out of order"),
        (23, "beyond ±1e10 s"),
        (24, "away from the rest of the imu stream"),
    ] {
        assert!(
            stderr.contains(&format!("o.csv:{line}: ")) && stderr.contains(what),
            "line {line} ({what}) not reported in:\n{stderr}"
        );
    }
    let rec = read_all(d.join("o.mcap")).unwrap();
    assert!(
        rec.imu
            .windows(2)
            .all(|w| w[1].t_ns - w[0].t_ns == 5_000_000)
    );
    let _ = std::fs::remove_dir_all(&d);
}

/// Issue 14: positions outside the Earth's coordinates are refused with their line; a 0–360°
/// longitude is taken and wrapped.
#[test]
fn impossible_positions_are_refused_with_their_line() {
    let d = tmp("positions");
    let p = d.join("p.csv");
    let mut csv = regular_rows(0.0);
    csv.push_str("gps,0.5,95,114,20,,,,1,1,2,9\n"); // line 22
    csv.push_str("truth,0.5,30,400,20,0,10,0,0,0,0,\n"); // line 23
    csv.push_str("gps,0.6,30,250,20,,,,1,1,2,9\n"); // line 24: 250° E = 110° W
    csv.push_str("gps,0.7,30,114,20,,,,-1,1,2,9\n"); // line 25: negative σ
    std::fs::write(&p, csv).unwrap();
    let (summary, stderr) = import("csv", &p, &d.join("p.mcap"), &[]);
    assert_eq!(summary["rejected_rows"], 3, "{stderr}");
    for (line, what) in [
        (22, "latitude 95° is outside"),
        (23, "longitude 400° is outside"),
        (25, "must be > 0"),
    ] {
        assert!(
            stderr.contains(&format!("p.csv:{line}: ")) && stderr.contains(what),
            "line {line} ({what}) not reported in:\n{stderr}"
        );
    }
    let rec = read_all(d.join("p.mcap")).unwrap();
    assert_eq!(rec.gps.len(), 1);
    assert!((rec.gps[0].lon_rad.to_degrees() + 110.0).abs() < 1e-9);
    let _ = std::fs::remove_dir_all(&d);
}

/// Issue 14: a Latin-1 byte rejects its line only; a file whose every row is rejected, a file
/// without data rows and a directory end with a non-zero exit and a message saying so.
#[test]
fn bad_bytes_empty_files_and_directories() {
    let d = tmp("bytes");
    let p = d.join("latin1.csv");
    let mut bytes = b"# exported by a spreadsheet\n".to_vec();
    bytes.extend_from_slice(regular_rows(0.0).as_bytes());
    bytes.extend_from_slice(b"ldv,0.06,1000,1001,1,1 # 20\xb0C\n"); // line 23
    bytes.extend_from_slice(b"ldv,0.07,1000,1001,1,1\n");
    std::fs::write(&p, bytes).unwrap();
    let (summary, stderr) = import("csv", &p, &d.join("l.mcap"), &[]);
    assert_eq!(summary["rejected_rows"], 1, "{stderr}");
    assert_eq!(summary["ldv"], 2, "{stderr}");
    assert!(
        stderr.contains("latin1.csv:23: not UTF-8 text (byte 0xB0"),
        "{stderr}"
    );

    let bad = d.join("bad.csv");
    std::fs::write(&bad, "imu,x,1,2,3,4,5,6\nldv,0.1,1,2\nodo,3\n").unwrap();
    let e = import_fails(&bad, &d.join("bad.mcap"));
    assert!(e.contains("every one of its 3 rows was rejected"), "{e}");

    let empty = d.join("empty.csv");
    std::fs::write(&empty, "# nothing\nstream,t_s\n\n").unwrap();
    let e = import_fails(&empty, &d.join("empty.mcap"));
    assert!(e.contains("no data rows"), "{e}");

    let e = import_fails(&d, &d.join("dir.mcap"));
    assert!(e.contains("is a directory, not a data file"), "{e}");
    let _ = std::fs::remove_dir_all(&d);
}

/// Linear interpolation of `f` between the samples `(t, value)` around `t`.
fn lerp_at(samples: &[(f64, f64)], t: f64) -> Option<f64> {
    let i = samples.partition_point(|s| s.0 <= t);
    let (a, b) = (samples.get(i.checked_sub(1)?)?, samples.get(i)?);
    Some(a.1 + (b.1 - a.1) * (t - a.0) / (b.0 - a.0))
}

/// Issue 13 item 6: a drive as an outside tool would hand it over. From a simulated smoke
/// drive: the LDV resampled at 97 Hz with a 3.3 ms phase (linear interpolation of the 100 Hz
/// frequencies, so no stamp falls on an IMU tick), 13 IMU rows lost in four gaps, the truth at
/// 10 Hz off the IMU ticks with attitude converted by this test's own formulas, distance left
/// empty, every time on a GNSS-seconds-of-week epoch. The import reports each of these, `run`
/// and `eval` take the result, and the error stays within the original's plus what the lost
/// rows' missing advance and the resampling can cost.
#[test]
fn outside_drive_navigates_with_every_problem_reported() {
    let d = tmp("outside");
    let sim = d.join("sim.mcap");
    simulate_smoke(&sim);
    let orig = read_all(&sim).unwrap();
    let t0 = 345_600.0; // a GNSS time of week [s]
    let t = |ns: u64| t0 + ns as f64 * 1e-9;
    let mut csv = String::from("# outside drive, written by a tool that is not ldvnav\n");
    // IMU: four gaps while moving (1, 1, 1 and 10 rows).
    let lost: Vec<usize> = [9_000, 15_000, 21_000]
        .into_iter()
        .chain(30_000..30_010)
        .collect();
    let mut deficit_m = 0.0;
    for (i, s) in orig.imu.iter().enumerate() {
        if lost.contains(&i) {
            // The position the navigation cannot advance over a lost increment.
            let v = orig.truth[i + 1].vel_enu_m_per_s;
            deficit_m += v[0].hypot(v[1]) * s.interval_ns as f64 * 1e-9;
            continue;
        }
        let (a, b) = (s.dtheta_rad, s.dv_m_per_s);
        row(
            &mut csv,
            "imu",
            &[t(s.t_ns), a[0], a[1], a[2], b[0], b[1], b[2]],
        );
    }
    // LDV at 97 Hz, 3.3 ms after the IMU ticks, valid where both neighbours are.
    let series = |k: usize| -> Vec<(f64, f64)> {
        orig.ldv
            .iter()
            .filter(|l| l.status & 3 == 3)
            .map(|l| {
                (
                    l.t_ns as f64 * 1e-9,
                    [l.doppler_fwd_hz, l.doppler_bwd_hz][k],
                )
            })
            .collect()
    };
    let (fwd, bwd) = (series(0), series(1));
    let end_s = orig.ldv.last().unwrap().t_ns as f64 * 1e-9;
    let mut n_ldv = 0;
    for k in 0.. {
        let ts = 0.0033 + k as f64 / 97.0;
        if ts > end_s {
            break;
        }
        let (f1, f2) = (lerp_at(&fwd, ts), lerp_at(&bwd, ts));
        // A neighbour invalid (standing, below the LDV's speed floor): report invalid.
        let near = |s: &[(f64, f64)]| {
            let i = s.partition_point(|x| x.0 <= ts);
            i > 0 && i < s.len() && s[i].0 - s[i - 1].0 < 0.0101
        };
        let ok = f1.is_some() && near(&fwd) && near(&bwd);
        let (a, b) = if ok {
            (f1.unwrap(), f2.unwrap())
        } else {
            (0.0, 0.0)
        };
        let v = f64::from(u8::from(ok));
        row(&mut csv, "ldv", &[t0 + ts, a, b, v, v]);
        n_ldv += 1;
    }
    // Truth at 10 Hz, 13.7 ms off the ticks: positions and velocity interpolated, attitude
    // from the nearest truth epoch through this test's own roll/pitch/heading formulas.
    let tt: Vec<f64> = orig.truth.iter().map(|s| s.t_ns as f64 * 1e-9).collect();
    let mut n_truth = 0;
    for k in 0.. {
        let ts = 0.0137 + k as f64 * 0.1;
        let i = tt.partition_point(|x| *x <= ts);
        if i == 0 || i >= tt.len() {
            break;
        }
        let (a, b) = (&orig.truth[i - 1], &orig.truth[i]);
        let w = (ts - tt[i - 1]) / (tt[i] - tt[i - 1]);
        let mix = |x: f64, y: f64| x + w * (y - x);
        let near = if w < 0.5 { a } else { b };
        let [qw, qx, qy, qz] = near.q_nb;
        // C_b^n of q_nb; pitch about right, roll about forward, heading clockwise from north.
        let c21 = 2.0 * (qy * qz + qw * qx);
        let c20 = 2.0 * (qx * qz - qw * qy);
        let c22 = 1.0 - 2.0 * (qx * qx + qy * qy);
        let c01 = 2.0 * (qx * qy - qw * qz);
        let c11 = 1.0 - 2.0 * (qx * qx + qz * qz);
        let pitch = c21.asin().to_degrees();
        let roll = (-c20).atan2(c22).to_degrees();
        let heading = c01.atan2(c11).to_degrees().rem_euclid(360.0);
        let v = [0, 1, 2].map(|j| mix(a.vel_enu_m_per_s[j], b.vel_enu_m_per_s[j]));
        csv.push_str(&format!(
            "truth,{},{},{},{},{},{},{},{roll},{pitch},{heading},\n",
            t0 + ts,
            mix(a.lat_rad, b.lat_rad).to_degrees(),
            mix(a.lon_rad, b.lon_rad).to_degrees(),
            mix(a.height_m, b.height_m),
            v[0],
            v[1],
            v[2]
        ));
        n_truth += 1;
    }
    for s in &orig.gps {
        let (lat, lon) = (s.lat_rad.to_degrees(), s.lon_rad.to_degrees());
        let head = [t(s.t_ns), lat, lon, s.height_m];
        let all = [&head[..], &s.vel_enu_m_per_s, &s.pos_std_enu_m, &[9.0]].concat();
        row(&mut csv, "gps", &all);
    }
    let csv_path = d.join("outside.csv");
    std::fs::write(&csv_path, csv).unwrap();
    let imported = d.join("imported.mcap");
    let (summary, stderr) = import("csv", &csv_path, &imported, &[]);
    println!("{stderr}\n{summary}");
    assert_eq!(summary["rejected_rows"], 0, "{stderr}");
    let tm = &summary["timing"];
    assert_eq!(tm["imu_gaps"], 4, "{summary}");
    assert_eq!(tm["imu_lost_rows"], 13, "{summary}");
    assert!((tm["ldv_rate_hz"].as_f64().unwrap() - 97.0).abs() < 0.01);
    assert_eq!(
        tm["ldv_off_imu_ticks"], n_ldv,
        "every LDV stamp is between IMU ticks"
    );
    assert!((tm["truth_rate_hz"].as_f64().unwrap() - 10.0).abs() < 1e-6);
    assert_eq!(summary["truth"], n_truth);
    assert!(stderr.contains("4 gaps, 13 rows lost"), "{stderr}");
    let rec = read_all(&imported).unwrap();
    // The lost rows stay visible: stamps and sequence numbers skip them, intervals do not.
    let gaps = rec
        .imu
        .windows(2)
        .filter(|w| w[1].seq - w[0].seq > 1 && w[1].t_ns - w[0].t_ns > w[1].interval_ns)
        .count();
    assert_eq!(gaps, 4);
    assert!(
        rec.imu
            .iter()
            .all(|s| (4_990_000..=5_010_000).contains(&s.interval_ns))
    );

    // The sheet of the outside LDV: 97 Hz.
    let sheet = std::fs::read_to_string(root().join("config/sensors/smoke.toml"))
        .unwrap()
        .replacen("rate_hz = 100.0", "rate_hz = 97.0", 1);
    assert!(sheet.contains("rate_hz = 97.0"));
    let sheet_path = d.join("outside-sensors.toml");
    std::fs::write(&sheet_path, sheet).unwrap();
    let nav = d.join("nav.mcap");
    run(Command::new(bin())
        .args(["run", "--mode", "ldv2d", "--sensors"])
        .arg(&sheet_path)
        .arg("--input")
        .arg(&imported)
        .arg("--out")
        .arg(&nav));
    let e_out = max_error(&imported, &nav);
    navigate(&sim, &d.join("nav-orig.mcap"));
    let e_orig = max_error(&sim, &d.join("nav-orig.mcap"));
    println!(
        "outside drive: max error {e_out:.3} m (original {e_orig:.3} m; lost rows' advance \
         {deficit_m:.3} m)"
    );
    // The lost rows' advance is missing from the position for as long as the navigator does
    // not bridge gaps; the 97 Hz resampling and the LDV stamps between IMU ticks add at most
    // the original's error again (issue 13 measured ×2.5 for the beam filter at 97 Hz).
    assert!(
        e_out.is_finite() && e_out < 2.5 * e_orig + deficit_m + 0.5,
        "outside drive {e_out} m, original {e_orig} m, deficit {deficit_m} m"
    );
    let _ = std::fs::remove_dir_all(&d);
}

/// A spreadsheet's export of the same rows — a UTF-8 byte-order mark, CRLF line ends, quoted
/// fields, capitalised tags and header — imports to the same samples as the plain CSV, with
/// no row refused.
#[test]
fn a_spreadsheet_export_imports_like_the_plain_csv() {
    let d = tmp("sheetcsv");
    let plain = format!("stream,t_s,...\n{}", regular_rows(100.0));
    let quoted: String = plain
        .lines()
        .enumerate()
        .map(|(i, l)| {
            let fields: Vec<String> = l
                .split(',')
                .enumerate()
                .map(|(k, f)| {
                    let f = if k == 0 {
                        f.to_ascii_uppercase()
                    } else {
                        f.to_string()
                    };
                    if i % 2 == 0 { format!("\"{f}\"") } else { f }
                })
                .collect();
            fields.join(",") + "\r\n"
        })
        .collect();
    let (a, b) = (d.join("plain.csv"), d.join("sheet.csv"));
    std::fs::write(&a, &plain).unwrap();
    std::fs::write(&b, format!("\u{feff}{quoted}")).unwrap();
    let (oa, ob) = (d.join("a.mcap"), d.join("b.mcap"));
    let (sa, _) = import("csv", &a, &oa, &[]);
    let (sb, eb) = import("csv", &b, &ob, &[]);
    assert_eq!(sb["rejected_rows"], 0, "{eb}");
    assert_eq!(sa["rejected_rows"], 0);
    let (ra, rb) = (read_all(&oa).unwrap(), read_all(&ob).unwrap());
    assert_eq!(ra.imu.len(), 20);
    assert_eq!(ra.imu, rb.imu);
    assert_eq!(ra.ldv, rb.ldv);
    let _ = std::fs::remove_dir_all(&d);
}
