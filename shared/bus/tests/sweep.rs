//! `Domain::sweep_dead_unique`: what a one-off run killed with SIGKILL (its leftovers guard
//! never ran) leaves in /dev/shm and /tmp/iceoryx2 goes at the next sweep; a domain whose
//! process lives is kept. The killed run is this test binary re-executed as a child that
//! opens a bus and a publisher in a unique domain of its own, says the domain's name and
//! waits to be killed.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};

use ldvnav_bus::catalogue::BenchHop;
use ldvnav_bus::{Bus, Delivery, Domain, Pub};

const CHILD: &str = "LDVNAV_SWEEP_TEST_CHILD";

fn shm_files(prefix: &str) -> usize {
    std::fs::read_dir("/dev/shm")
        .map(|rd| {
            rd.flatten()
                .filter(|e| e.file_name().to_string_lossy().starts_with(prefix))
                .count()
        })
        .unwrap_or(0)
}

#[test]
fn a_killed_runs_domain_is_swept_and_a_live_one_kept() {
    if std::env::var_os(CHILD).is_some() {
        let domain = Domain::unique("sweeptest");
        let bus = Bus::open("sweep-child", &domain, Delivery::Live).expect("bus");
        let _publ = Pub::<BenchHop>::new(&bus).expect("publisher");
        println!("{}", domain.name);
        std::thread::sleep(std::time::Duration::from_secs(600));
        return;
    }
    // The parent's own domain, live: kept by the sweep.
    let mine = Domain::unique("sweeptest");
    let _mine_guard = mine.leftovers_guard();
    let bus = Bus::open("sweep-parent", &mine, Delivery::Live).expect("bus");
    let _publ = Pub::<BenchHop>::new(&bus).expect("publisher");

    let mut child = Command::new(std::env::current_exe().unwrap())
        .args([
            "--exact",
            "a_killed_runs_domain_is_swept_and_a_live_one_kept",
            "--nocapture",
        ])
        .env(CHILD, "1")
        .stdout(Stdio::piped())
        .spawn()
        .expect("child");
    // Kill and reap the child however the test ends.
    struct Reap(std::process::Child);
    impl Drop for Reap {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let stdout = child.stdout.take().unwrap();
    let mut child = Reap(child);
    let name = BufReader::new(stdout)
        .lines()
        .map_while(Result::ok)
        .find(|l| l.starts_with("sweeptest-"))
        .expect("the child names its domain");
    let theirs = Domain::new(&name).expect("domain");
    assert!(theirs.exists(), "the child's domain root exists");
    assert!(
        shm_files(&theirs.prefix()) > 0,
        "the child's files are in /dev/shm"
    );
    child.0.kill().unwrap();
    child.0.wait().unwrap();

    Domain::sweep_dead_unique();
    assert!(!theirs.exists(), "the killed run's root directory is gone");
    assert_eq!(
        shm_files(&theirs.prefix()),
        0,
        "the killed run's /dev/shm files are gone"
    );
    assert!(mine.exists(), "the live domain is kept");
    assert!(
        shm_files(&mine.prefix()) > 0,
        "the live domain's files are kept"
    );
}
