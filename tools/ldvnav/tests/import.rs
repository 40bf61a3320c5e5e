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
