//! KF-GINS interoperability (issue 20): KF-GINS-format IMU + GNSS text → `ldvnav import` →
//! `ldvnav run --mode gnss-ins` → `ldvnav export --format kf-gins-nav`, through the binary.

mod common;

use std::process::Command;

use common::{bin, root, run, simulate_smoke, tmp};
use ldvnav_nav::earth::{Geodetic, horizontal_distance_m};
use ldvnav_record::read_all;

/// The smoke drive written as KF-GINS files (IMU front-right-down, times in seconds of week,
/// GNSS from the truth with a 0.1 m σ, an RTK-class receiver without velocity), imported,
/// navigated and exported. Asserted: one exported row per solution; each row's seconds of week
/// is an input IMU time to 1 µs (the import's epoch comes back); latitude and longitude equal
/// the solution's to 1e-9° (the format's own precision); the drive ends within 1 m of the truth.
#[test]
fn kf_gins_import_run_export_round_trip() {
    let d = tmp("gnss-roundtrip");
    let sim = d.join("smoke.mcap");
    simulate_smoke(&sim);
    let rec = read_all(&sim).unwrap();
    let sow0 = 456_300.0;
    let mut imu = String::new();
    let mut imu_times = Vec::new();
    for s in &rec.imu {
        let t = sow0 + s.t_ns as f64 * 1e-9;
        imu_times.push(t);
        let (a, v) = (s.dtheta_rad, s.dv_m_per_s);
        // Ours right-forward-up → KF-GINS front-right-down.
        imu.push_str(&format!(
            "{t:.6} {:e} {:e} {:e} {:e} {:e} {:e}\n",
            a[1], a[0], -a[2], v[1], v[0], -v[2]
        ));
    }
    let mut gnss = String::new();
    for g in &rec.gps {
        let i = rec.truth.partition_point(|t| t.t_ns < g.t_ns);
        let t = &rec.truth[i];
        gnss.push_str(&format!(
            "{:.6} {:.10} {:.10} {:.4} 0.1 0.1 0.2\n",
            sow0 + g.t_ns as f64 * 1e-9,
            t.lat_rad.to_degrees(),
            t.lon_rad.to_degrees(),
            t.height_m
        ));
    }
    let (imu_path, gnss_path) = (d.join("imu.txt"), d.join("gnss.txt"));
    std::fs::write(&imu_path, imu).unwrap();
    std::fs::write(&gnss_path, gnss).unwrap();
    let imported = d.join("imported.mcap");
    run(Command::new(bin())
        .args(["import", "--format", "kf-gins", "--input"])
        .arg(&imu_path)
        .arg("--gnss")
        .arg(&gnss_path)
        .arg("--out")
        .arg(&imported));
    let nav_path = d.join("nav.mcap");
    run(Command::new(bin())
        .current_dir(root())
        .args([
            "run",
            "--mode",
            "gnss-ins",
            "--sensors",
            "config/sensors/paper-2018.toml",
            "--input",
        ])
        .arg(&imported)
        .arg("--out")
        .arg(&nav_path));
    let out = d.join("nav.txt");
    run(Command::new(bin())
        .args(["export", "--format", "kf-gins-nav", "--input"])
        .arg(&nav_path)
        .arg("--out")
        .arg(&out));
    let nav = read_all(&nav_path).unwrap().nav;
    let text = std::fs::read_to_string(&out).unwrap();
    let rows: Vec<Vec<f64>> = text
        .lines()
        .map(|l| l.split_whitespace().map(|x| x.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), nav.len());
    assert!(nav.len() > 10_000, "{} solutions", nav.len());
    for (r, n) in rows.iter().zip(&nav) {
        assert_eq!(r.len(), 11);
        let k = imu_times.partition_point(|t| *t < r[1] - 5e-7);
        assert!(
            (imu_times[k] - r[1]).abs() < 1e-6,
            "exported time {} is no input IMU time",
            r[1]
        );
        assert!((r[2] - n.lat_rad.to_degrees()).abs() < 1e-9);
        assert!((r[3] - n.lon_rad.to_degrees()).abs() < 1e-9);
    }
    let last = rows.last().unwrap();
    let end = rec.truth.last().unwrap();
    let e = horizontal_distance_m(
        &Geodetic::from_deg(last[2], last[3], last[4]),
        &Geodetic {
            lat_rad: end.lat_rad,
            lon_rad: end.lon_rad,
            height_m: end.height_m,
        },
    );
    println!(
        "round trip: {} rows, final horizontal error {e:.3} m",
        rows.len()
    );
    assert!(e < 1.0, "final horizontal error {e} m");
    std::fs::remove_dir_all(&d).ok();
}
