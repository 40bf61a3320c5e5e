//! The disk filling up under a running vehicle set: the recorder ends its file as well as the
//! disk allows, says so, and steps aside; the set goes on navigating.

use std::process::Command;
use std::time::Duration;

use ldvnav_bus::{Delivery, Domain};

mod common;
use common::adaptive_speed;
use common::set::Collector;
use common::supervised::{Scratch, ctl, up, vehicle_set, wait_exit, write_set};

/// A small tmpfs mounted for the test (root only), unmounted when dropped.
struct Tmpfs(std::path::PathBuf);

impl Tmpfs {
    fn mount(dir: &std::path::Path, size: &str) -> Option<Self> {
        std::fs::create_dir_all(dir).ok()?;
        let ok = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(dir)
            .stderr(std::process::Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
        ok.then(|| Self(dir.to_path_buf()))
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).status();
        let _ = std::fs::remove_dir(&self.0);
    }
}

/// The recording on a 6 MiB tmpfs with `--min-free-mib 4` (where the test may mount one; else
/// on /dev/full, a disk that is full from the first byte, where the failed write itself is the
/// signal): the recorder reports the full disk, finishes its file cleanly (intact, with its
/// summary) and exits 0 (not restarted: it would fail the same way), and the navigation
/// solution goes on for 10 s of sensor time after the recorder ended.
#[test]
fn a_full_disk_ends_the_recording_and_the_set_keeps_navigating() {
    let scratch = Scratch(Domain::unique("diskfull"));
    let d = &scratch.0;
    let dir = std::env::temp_dir().join(format!("ldvnav-diskfull-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let fs = Tmpfs::mount(&dir.join("disk"), "6m");
    let out = match &fs {
        Some(t) => t.0.join("drive.mcap"),
        None => {
            eprintln!("cannot mount a tmpfs here: recording to /dev/full");
            std::path::PathBuf::from("/dev/full")
        }
    };
    let speed = adaptive_speed(20, 4);
    let text = vehicle_set(&dir)
        .replace("\"--speed\", \"1\"", &format!("\"--speed\", \"{speed}\""))
        .replace(
            &format!("{:?}", dir.join("drive.mcap").display().to_string()),
            &format!("{:?}", out.display().to_string()),
        )
        // Stop while 4 of the 6 MiB are still free: the file is finished cleanly.
        .replace(
            "\"--rotate-s\", \"600\",",
            "\"--rotate-s\", \"600\", \"--min-free-mib\", \"4\",",
        );
    assert!(text.contains(&out.display().to_string()), "{text}");
    let f = write_set("diskfull", &text);
    let mut col = Collector::on(d, Delivery::Live);
    let mut child = up(&f, d);
    let log = dir.join("recorder.log");
    let wall = |sensor_s: f64| Duration::from_secs_f64(20.0 + 3.0 * sensor_s / speed as f64);
    let mut said = String::new();
    assert!(
        col.collect_until(wall(240.0), |_| {
            said = std::fs::read_to_string(&log).unwrap_or_default();
            // The whole message: the recorder may be half-way through writing it.
            said.find("disk full")
                .is_some_and(|i| said[i..].contains("the set goes on"))
        }),
        "the recorder never reported a full disk:\n{said}"
    );
    // From "disk full" to the end of the message (an error's own text may span lines).
    let from = said.find("disk full").unwrap();
    let to = from + said[from..].find("the set goes on").unwrap();
    let line = said[from..to + "the set goes on".len()].to_string();
    eprintln!("{line}");
    assert!(line.contains("the set goes on"), "{line}");
    // Navigating on: 10 s of sensor time past the moment the recorder stopped.
    col.collect_for(Duration::from_millis(1));
    let t_full = col.navs.last().map_or(0, |n| n.t_ns);
    assert!(
        col.collect_until(wall(110.0), |c| c.navs.last().is_some_and(|n| {
            n.t_ns >= t_full.max(100_000_000_000) + 10_000_000_000
        })),
        "navigation stopped with the recording (last solution at {:?} ns)",
        col.navs.last().map(|n| n.t_ns)
    );
    let table = String::from_utf8_lossy(&ctl(d, &["status"]).stdout).to_string();
    let recorder = table.lines().find(|l| l.starts_with("recorder")).unwrap();
    // Ended on its own (exit 0) and not restarted.
    assert!(recorder.contains("finished"), "{table}");
    for id in ["imu-acq", "ldv-acq", "align", "navfilter"] {
        let row = table.lines().find(|l| l.starts_with(id)).unwrap();
        assert!(
            row.contains(" ready ") || row.contains(" degraded "),
            "{table}"
        );
    }
    assert!(ctl(d, &["stop"]).status.success());
    assert!(wait_exit(&mut child).success());
    if fs.is_some() {
        // The set rotates its recording (drive-0000.mcap, …): the disk filled in the first.
        let files = ldvnav_record::recording_files(&out);
        assert_eq!(files.len(), 1, "{files:?}");
        let rec = ldvnav_record::read_all(&files[0]).unwrap();
        assert!(!rec.imu.is_empty(), "{:?}", rec.errors);
        // Either the free-space check stopped the recorder first and it finished the file, or
        // (a fast set on a small disk: the space went between two checks) the write itself
        // hit ENOSPC, and then the file must be readable up to its last flush and say so.
        if line.contains("finished cleanly") {
            assert!(rec.is_intact(), "{:?} {:?}", rec.end, rec.errors);
        } else {
            assert!(
                line.contains("disk full") && line.contains("readable up to its last flush"),
                "{line}"
            );
        }
        eprintln!(
            "{}: {} IMU samples to t = {:.1} s, end {:?}",
            files[0].display(),
            rec.imu.len(),
            rec.imu.last().unwrap().t_ns as f64 * 1e-9,
            rec.end
        );
    }
    drop(fs);
    let _ = std::fs::remove_dir_all(&dir);
}
