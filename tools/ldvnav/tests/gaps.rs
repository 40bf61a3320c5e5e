//! IMU gaps end to end (issue 13): a recording with flipped bytes loses whole chunks — IMU
//! and LDV together for about a second each — and the navigation must bridge every gap (not
//! integrate it as one increment), flag it, report it, and stay near the intact file's.

use std::collections::HashMap;
use std::path::Path;
use std::process::Command;

use ldvnav_samples::{NavSolution, nav_health};

mod common;
use common::{bin, root, run, tmp};

/// Allowed growth of the maximum horizontal error over the intact file's [m] (issue 13).
const MAX_EXTRA_ERROR_M: f64 = 5.0;

/// Truth position by sensor time.
type Truth = HashMap<u64, (f64, f64)>;

fn truth_of(path: &Path) -> Truth {
    let rec = ldvnav_record::read_all(path).unwrap();
    rec.truth
        .iter()
        .map(|t| (t.t_ns, (t.lat_rad, t.lon_rad)))
        .collect()
}

/// Max horizontal error of the solutions at truth epochs [m] (spherical Earth: the errors
/// are metres, the radius' 0.3 % across latitudes does not matter).
fn max_error_m(navs: &[NavSolution], truth: &Truth) -> f64 {
    let r = 6_378_137.0;
    navs.iter()
        .filter_map(|n| {
            let (lat, lon) = truth.get(&n.t_ns)?;
            Some(((n.lat_rad - lat) * r).hypot((n.lon_rad - lon) * r * lat.cos()))
        })
        .fold(0.0, f64::max)
}

/// `ldvnav run --mode ldv-beam --json` of `input` into `out`: the JSON summary and stderr.
fn navigate(input: &Path, out: &Path) -> (serde_json::Value, String) {
    let o = run(Command::new(bin())
        .current_dir(root())
        .args(["run", "--mode", "ldv-beam", "--json", "--input"])
        .arg(input)
        .arg("--out")
        .arg(out));
    (
        serde_json::from_slice(&o.stdout).unwrap(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

/// 10 bytes of the smoke drive's recording flipped at fixed positions spread over its
/// navigation part (from 45 % of the file, after the 91 s hand-over: a damaged chunk inside
/// the alignment window restarts the window, which the fusion tests cover): the reader skips
/// each damaged chunk and says so; `ldvnav run` reports the IMU gaps (one per skipped chunk:
/// each holds about a second of every stream) and their length; the solutions after each
/// bridged gap carry IMU_GAP, none of the intact file's do; and the maximum horizontal error
/// stays within 5 m of the intact file's.
#[test]
fn flipped_bytes_are_gaps_bridged_within_5_m() {
    let dir = tmp("gaps-flip");
    let (drive, flipped) = (dir.join("drive.mcap"), dir.join("flipped.mcap"));
    common::simulate_smoke(&drive);
    let mut bytes = std::fs::read(&drive).unwrap();
    let n = bytes.len();
    for k in 0..10 {
        bytes[n * (45 + 6 * k) / 100] ^= 0xFF;
    }
    std::fs::write(&flipped, &bytes).unwrap();
    let bad_chunks = ldvnav_record::read_all(&flipped).unwrap().stats.bad_chunks;
    assert!(bad_chunks >= 5, "{bad_chunks} damaged chunks");
    let (nav_ok, nav_bad) = (dir.join("ok.mcap"), dir.join("bad.mcap"));
    let (j_ok, _) = navigate(&drive, &nav_ok);
    let (j_bad, stderr) = navigate(&flipped, &nav_bad);
    let truth = truth_of(&drive);
    let ok = ldvnav_record::read_all(&nav_ok).unwrap().nav;
    let bad = ldvnav_record::read_all(&nav_bad).unwrap().nav;
    let (e_ok, e_bad) = (max_error_m(&ok, &truth), max_error_m(&bad, &truth));
    let gaps = j_bad["imu_gaps"].as_u64().unwrap();
    let gap_s = j_bad["imu_gap_s"].as_f64().unwrap();
    eprintln!(
        "{bad_chunks} damaged chunks, {gaps} IMU gaps ({gap_s:.3} s), {} solutions flagged; \
         max horizontal error {e_bad:.2} m, intact {e_ok:.2} m",
        j_bad["imu_gap_solutions"]
    );
    assert_eq!(j_bad["damaged_chunks"].as_u64(), Some(bad_chunks));
    assert_eq!(j_ok["imu_gaps"].as_u64(), Some(0));
    // One gap per chunk (two neighbouring damaged chunks would make one longer gap), each of
    // at most a chunk's span (the smoke recording's chunks hold ≈ 1 s).
    assert!(gaps >= bad_chunks - 1 && gaps <= bad_chunks, "{gaps} gaps");
    assert!(
        gap_s > 0.5 * gaps as f64 && gap_s < 1.5 * gaps as f64,
        "{gap_s} s"
    );
    assert!(
        stderr.contains("is damaged, its messages were skipped"),
        "{stderr}"
    );
    assert!(stderr.contains("bridged"), "{stderr}");
    let flagged = bad
        .iter()
        .filter(|n| n.health & nav_health::IMU_GAP != 0)
        .count();
    assert_eq!(Some(flagged as u64), j_bad["imu_gap_solutions"].as_u64());
    // Each gap's flag holds 2 s of sensor time after it: at least a second's 200 solutions
    // each.
    assert!(flagged as u64 >= 200 * gaps, "{flagged} flagged");
    assert!(ok.iter().all(|n| n.health & nav_health::IMU_GAP == 0));
    assert!(
        e_bad <= e_ok + MAX_EXTRA_ERROR_M,
        "max error {e_bad:.2} m, intact {e_ok:.2} m"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
