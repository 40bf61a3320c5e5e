//! The graceful-stop contract of the bus's stop flag, in a process of its own (`harness =
//! false`: the waits run on the main thread, which is where the kernel delivers a signal sent
//! to the process while that thread can take it):
//!
//! - after [`install_stop_signals`] (the library installs no handler of its own), SIGTERM and
//!   SIGINT set the flag and the process lives on;
//! - a signal cuts a blocked [`Waiter::wait`] (ppoll) and [`wake::sleep_until`]
//!   (clock_nanosleep) short, which is what stops a service promptly.
//!
//! Outcomes only, no timing: a wait that the signal did not cut would end by its 60 s timeout,
//! which the test reports as a failure (`Timeout`, or the deadline reached).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use ldvnav_bus::{WaitOutcome, Waiter, install_stop_signals, monotonic_ns, stop_requested, wake};
use rustix::process::{Signal, getpid, kill_process};

/// Sends `sig` to this process every 10 ms until `done`: one of them lands while the main
/// thread is blocked, whichever comes first, the wait or the first signal.
fn keep_signalling(sig: Signal, done: Arc<AtomicBool>) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        while !done.load(Ordering::SeqCst) {
            kill_process(getpid(), sig).expect("kill(getpid())");
            std::thread::sleep(Duration::from_millis(10));
        }
    })
}

fn main() {
    assert!(!stop_requested(), "the flag starts clear");
    install_stop_signals().expect("handlers");

    // SIGTERM while blocked in ppoll (no descriptors: only the timeout or a signal end it).
    let done = Arc::new(AtomicBool::new(false));
    let t = keep_signalling(Signal::TERM, done.clone());
    let outcome = Waiter::new().wait(Duration::from_secs(60));
    done.store(true, Ordering::SeqCst);
    t.join().unwrap();
    assert_eq!(
        outcome,
        WaitOutcome::Interrupted,
        "SIGTERM must cut the wait short"
    );
    assert!(stop_requested(), "SIGTERM sets the stop flag");

    // SIGINT while blocked in an absolute clock_nanosleep.
    ldvnav_bus::stop_flag().store(false, Ordering::SeqCst);
    let done = Arc::new(AtomicBool::new(false));
    let t = keep_signalling(Signal::INT, done.clone());
    let deadline = monotonic_ns() + 60_000_000_000;
    wake::sleep_until(deadline);
    let woke_early = monotonic_ns() < deadline;
    done.store(true, Ordering::SeqCst);
    t.join().unwrap();
    assert!(woke_early, "SIGINT must cut the sleep short");
    assert!(stop_requested(), "SIGINT sets the stop flag");
    println!("stop_signals: ok (SIGTERM interrupted ppoll, SIGINT interrupted clock_nanosleep)");
}
