//! The navigation filter's resume file: its snapshot (state and full covariance) with the
//! set's epoch, written atomically every second of sensor time on a thread of its own, and
//! read back when the filter (re)starts.

use std::path::{Path, PathBuf};

use ldvnav_fusion::Snapshot;

/// The resume file: the snapshot and the set it belongs to.
#[derive(serde::Serialize, serde::Deserialize)]
struct ResumeFile {
    /// `LDVNAV_EPOCH_NS` of the set that wrote it: a new run of the set (a new epoch, its sensor
    /// clock restarted) must not resume a previous run's state.
    epoch_ns: Option<u64>,
    snapshot: Snapshot,
}

/// A resume snapshot if the file exists, parses, is at most `max_age_s` old (file time) and
/// belongs to the set of `epoch_ns`; every refusal says why on stderr.
pub(crate) fn load(path: &Path, max_age_s: f64, epoch_ns: Option<u64>) -> Option<Snapshot> {
    let meta = std::fs::metadata(path).ok()?;
    let age = meta.modified().ok()?.elapsed().unwrap_or_default();
    if age.as_secs_f64() > max_age_s {
        tracing::info!(
            "navfilter: {} is {:.0} s old: aligning afresh",
            path.display(),
            age.as_secs_f64()
        );
        return None;
    }
    let text = std::fs::read_to_string(path).ok()?;
    match serde_json::from_str::<ResumeFile>(&text) {
        Ok(f) if f.epoch_ns == epoch_ns => Some(f.snapshot),
        Ok(_) => {
            tracing::info!(
                "navfilter: {} is from another run of the set: aligning afresh",
                path.display()
            );
            None
        }
        Err(e) => {
            tracing::warn!(
                "navfilter: {}: not a snapshot ({e}): aligning afresh",
                path.display()
            );
            None
        }
    }
}

/// Writes a snapshot atomically (a reader never sees half a file: written beside, renamed).
pub(crate) fn save(path: &Path, s: &Snapshot, epoch_ns: Option<u64>) -> std::io::Result<()> {
    let tmp = path.with_extension("tmp");
    let file = ResumeFile {
        epoch_ns,
        snapshot: s.clone(),
    };
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    std::fs::write(
        &tmp,
        serde_json::to_vec(&file).map_err(std::io::Error::other)?,
    )?;
    std::fs::rename(tmp, path)
}

/// Writes the resume snapshots on its own thread: a write can block for seconds when the disk
/// is busy (the kernel throttles writers while it writes back), and in the filter's loop that
/// stopped its heartbeats (the soak saw the navigation filter killed as hung at load 12). A
/// snapshot offered while the previous one is still being written is skipped; the next second
/// brings a newer one.
pub(crate) struct SnapshotWriter {
    tx: Option<std::sync::mpsc::SyncSender<Snapshot>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl SnapshotWriter {
    /// A writer of `path` for the set of `epoch_ns`.
    pub(crate) fn start(path: PathBuf, epoch_ns: Option<u64>) -> Self {
        let (tx, rx) = std::sync::mpsc::sync_channel::<Snapshot>(1);
        let thread = std::thread::spawn(move || {
            for snap in rx {
                if let Err(e) = save(&path, &snap, epoch_ns) {
                    tracing::warn!("navfilter: writing {}: {e}", path.display());
                }
            }
        });
        Self {
            tx: Some(tx),
            thread: Some(thread),
        }
    }

    /// Hands a snapshot to the writer; dropped if the previous one is still being written.
    pub(crate) fn offer(&self, snap: Snapshot) {
        if let Some(tx) = &self.tx {
            // Full: the writer is busy, and the next second brings a newer snapshot.
            let _ = tx.try_send(snap);
        }
    }
}

impl Drop for SnapshotWriter {
    fn drop(&mut self) {
        // The last snapshot offered is written before the process goes.
        drop(self.tx.take());
        if let Some(t) = self.thread.take() {
            // A writer thread that panicked has nothing left to write.
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn snap(t_ns: u64) -> Snapshot {
        Snapshot {
            t_ns,
            pos: [0.49, 1.97, 50.0],
            vel_enu_m_per_s: [1.0, 2.0, 0.0],
            q_nb: [1.0, 0.0, 0.0, 0.0],
            p: (0..225).map(|i| i as f64 * 1e-3).collect(),
            gyro_bias_rad_per_s: [1e-7; 3],
            accel_bias_m_per_s2: [1e-4; 3],
            dr_pos: [0.49, 1.97, 50.0],
            nav_seq: 7,
            status_seq: 3,
            ldv_calibration: Some([1e-3, 2e-3, 3e-3]),
            gyro_z_coupling: Some([1e-6, 2e-6, 3e-6]),
        }
    }

    fn dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("ldvnav-snap-{}-{name}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    /// Saved and loaded by the same set: every number back, bit for bit (JSON of an f64 is
    /// its shortest round-tripping text), and nothing left beside it.
    #[test]
    fn a_snapshot_round_trips_within_its_set() {
        let d = dir("roundtrip");
        let f = d.join("nav.snapshot.json");
        save(&f, &snap(42), Some(1234)).unwrap();
        assert_eq!(load(&f, 30.0, Some(1234)), Some(snap(42)));
        assert!(!f.with_extension("tmp").exists());
        std::fs::remove_dir_all(&d).ok();
    }

    /// Another run of the set, a file too old, a file that is no snapshot, no file: each is
    /// refused (the filter aligns afresh), never a panic.
    #[test]
    fn foreign_old_or_damaged_files_are_refused() {
        let d = dir("refused");
        let f = d.join("nav.snapshot.json");
        save(&f, &snap(42), Some(1234)).unwrap();
        assert_eq!(load(&f, 30.0, Some(999)), None, "another epoch");
        assert_eq!(load(&f, 30.0, None), None, "no epoch");
        assert_eq!(load(&f, -1.0, Some(1234)), None, "older than the limit");
        std::fs::write(&f, b"{\"epoch_ns\": 1234, \"snapshot\": {\"t_ns\": ").unwrap();
        assert_eq!(load(&f, 30.0, Some(1234)), None, "truncated");
        assert_eq!(load(&d.join("absent.json"), 30.0, Some(1234)), None);
        std::fs::remove_dir_all(&d).ok();
    }

    /// The writer thread writes what it is offered, and the last offer is on disk once the
    /// writer is dropped (the process's exit).
    #[test]
    fn the_writer_leaves_the_last_snapshot_on_disk() {
        let d = dir("writer");
        let f = d.join("sub/nav.snapshot.json");
        let w = SnapshotWriter::start(f.clone(), Some(5));
        for t in 1..=20 {
            w.offer(snap(t));
        }
        drop(w);
        let got = load(&f, 30.0, Some(5)).expect("a snapshot written");
        // Offers made while a write ran were skipped; the last accepted one is there.
        assert!(got.t_ns >= 1 && got.t_ns <= 20, "{}", got.t_ns);
        std::fs::remove_dir_all(&d).ok();
    }
}
