//! The service set as real processes over iceoryx2, driven through the `ldvnav` binary.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

mod common;
use common::{bin, ok, root, tmp};

/// Raw message bytes per topic, in file order.
fn messages(path: &Path) -> BTreeMap<String, Vec<Vec<u8>>> {
    let bytes = std::fs::read(path).unwrap();
    let mut m: BTreeMap<String, Vec<Vec<u8>>> = BTreeMap::new();
    for msg in mcap::MessageStream::new(&bytes).unwrap() {
        let msg = msg.unwrap();
        m.entry(msg.channel.topic.clone())
            .or_default()
            .push(msg.data.into_owned());
    }
    m
}

/// `ldvnav run --services` replays a recording through imu-acq, ldv-acq, align and navfilter
/// (lossless, as fast as possible) and publishes exactly what the offline runner computes: on
/// the first 40 minutes of the replica drive (parked, 300 s of alignment while driving, then
/// over 21 minutes navigating) every
/// navigation solution, filter status and alignment payload is identical byte for byte.
#[test]
fn services_replay_is_byte_identical_to_offline() {
    let d = tmp("determinism");
    let rec = d.join("excerpt.mcap");
    ok(Command::new(bin())
        .args(["sim", "--duration-s", "2400", "--scenario"])
        .arg(root().join("config/scenarios/paper-2018.toml"))
        .arg("--out")
        .arg(&rec));
    let off = d.join("offline.mcap");
    let svc = d.join("services.mcap");
    for (out, services) in [(&off, false), (&svc, true)] {
        let mut c = Command::new(bin());
        c.args(["run", "--mode", "ldv2d", "--input"])
            .arg(&rec)
            .arg("--out")
            .arg(out);
        if services {
            c.arg("--services");
        }
        ok(&mut c);
    }
    let (a, b) = (messages(&off), messages(&svc));
    let nav = &a["/nav/solution"];
    // 21 minutes at 200 Hz after the hand-over.
    assert!(nav.len() > 21 * 60 * 200, "{} solutions", nav.len());
    for topic in ["/nav/solution", "/nav/filter_status", "/align/solution"] {
        let (x, y) = (&a[topic], &b[topic]);
        assert_eq!(x.len(), y.len(), "{topic}: message count");
        if let Some(i) = (0..x.len()).find(|&i| x[i] != y[i]) {
            panic!("{topic}: message {i} differs");
        }
    }
    std::fs::remove_dir_all(&d).ok();
}
