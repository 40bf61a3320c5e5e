//! The supervisor against real processes: fault producers (`ldvnav-fault`) as the services.
//! The supervisor runs in a thread of the test (its library entry point, with a stop flag);
//! the test talks to it through the real control service, kills its children, and reads the
//! streams they publish.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use ldvnav_bus::catalogue::{Imu, Ldv};
use ldvnav_bus::{Bus, Delivery, Domain, Sub, monotonic_ns};
use ldvnav_samples::{
    CtlRequest, CtlResponse, ctl_command, imu_status, ldv_status, supervised_state,
};
use ldvnav_supervisor::{
    CtlClient, CtlError, Event, EventKind, Options, Report, ServiceSet, SupervisorError,
};

const FAULT: &str = env!("CARGO_BIN_EXE_ldvnav-fault");

fn scenario() -> String {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../config/scenarios/smoke.toml")
        .display()
        .to_string()
}

/// One `[[service]]` running the fault producer.
fn svc(id: &str, stream: &str, deps: &[&str], extra: &str, more_keys: &str) -> String {
    let mut args = vec![
        "--stream".to_string(),
        stream.to_string(),
        "--scenario".to_string(),
        scenario(),
    ];
    args.extend(extra.split_whitespace().map(String::from));
    let args: Vec<String> = args.iter().map(|a| format!("{a:?}")).collect();
    let deps: Vec<String> = deps.iter().map(|d| format!("{d:?}")).collect();
    format!(
        "[[service]]\nid = {id:?}\nbinary = {FAULT:?}\nargs = [{}]\ndepends_on = [{}]\n{more_keys}\n",
        args.join(", "),
        deps.join(", ")
    )
}

/// The usual pair: `imu-acq`, then an LDV producer `ldv_id` depending on it.
fn imu_then_ldv(ldv_id: &str, ldv_extra: &str, ldv_keys: &str) -> String {
    svc("imu-acq", "imu", &[], "", ldv_keys)
        + &svc(ldv_id, "ldv", &["imu-acq"], ldv_extra, ldv_keys)
}

struct Running {
    domain: Domain,
    /// The set's log directory, removed with the set.
    logs: std::path::PathBuf,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<Result<Report, SupervisorError>>>,
}

impl Running {
    fn start(stem: &str, services: &str) -> Self {
        let domain = Domain::unique(stem);
        let logs = std::env::temp_dir().join(format!("ldvnav-sup-test-{}", domain.name));
        let text = format!("log_dir = {:?}\n{services}", logs.display().to_string());
        let set = ServiceSet::parse(&text, &std::env::temp_dir()).expect("test set is valid");
        let stop = Arc::new(AtomicBool::new(false));
        let opts = Options {
            domain: Some(domain.clone()),
            status_line: false,
            stop: stop.clone(),
            ..Options::default()
        };
        let thread = Some(std::thread::spawn(move || {
            ldvnav_supervisor::run(&set, &opts)
        }));
        Self {
            domain,
            logs,
            stop,
            thread,
        }
    }

    /// Starts the set and waits until every service is ready.
    fn start_ready(stem: &str, services: &str) -> (Self, CtlClient) {
        let run = Self::start(stem, services);
        let c = run.client();
        run.wait_status(&c, "all ready", all_ready);
        (run, c)
    }

    /// A node of the test's own, to read the streams.
    fn watcher(&self) -> Bus {
        Bus::open("test-watch", &self.domain, Delivery::Live).unwrap()
    }

    fn client(&self) -> CtlClient {
        let t0 = Instant::now();
        loop {
            // The supervisor creates the domain and cleans up stale nodes as it starts: a node
            // opened in that moment can fail (iceoryx2 InternalError); try again, as for a
            // supervisor not yet listening.
            let bus = match Bus::open("test-ctl", &self.domain, Delivery::Live) {
                Ok(b) => b,
                Err(e) if t0.elapsed() < Duration::from_secs(10) => {
                    eprintln!("test-ctl: {e}; retrying");
                    std::thread::sleep(Duration::from_millis(10));
                    continue;
                }
                Err(e) => panic!("{e}"),
            };
            match CtlClient::new(bus) {
                Ok(c) => return c,
                Err(CtlError::NoSupervisor(_)) if t0.elapsed() < Duration::from_secs(10) => {
                    std::thread::sleep(Duration::from_millis(10))
                }
                Err(e) => panic!("{e}"),
            }
        }
    }

    fn status(&self, c: &CtlClient) -> Vec<CtlResponse> {
        c.call(
            CtlRequest::new(ctl_command::STATUS, "", &[]).unwrap(),
            Duration::from_secs(5),
        )
        .unwrap()
    }

    /// Polls the status until `ok` holds (generous bound: a broken supervisor fails here).
    fn wait_status(&self, c: &CtlClient, what: &str, ok: impl Fn(&[CtlResponse]) -> bool) {
        let t0 = Instant::now();
        loop {
            let rows = self.status(c);
            if ok(&rows) {
                return;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(15),
                "timed out waiting for {what}: {}",
                ldvnav_supervisor::status_table(&rows)
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// Stops the set and returns the supervisor's result.
    fn finish(&mut self) -> Result<Report, SupervisorError> {
        self.stop.store(true, Ordering::Relaxed);
        self.join()
    }

    /// Waits for the supervisor to end by itself (startup failure, `ctl stop`).
    fn join(&mut self) -> Result<Report, SupervisorError> {
        self.thread.take().unwrap().join().unwrap()
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        // A failed assertion still stops the set, so no producer outlives the test. `run` is
        // the first local of every test, so it drops last, after the test's own nodes: only
        // then are the domain's files no longer in use.
        if let Some(t) = self.thread.take() {
            self.stop.store(true, Ordering::Relaxed);
            let _ = t.join();
        }
        self.domain.remove_leftovers();
        let _ = std::fs::remove_dir_all(&self.logs);
    }
}

/// Every service row ready (the status answer's navigation row is not a service).
fn all_ready(rows: &[CtlResponse]) -> bool {
    rows.iter()
        .filter(|r| r.service_id() != ldvnav_supervisor::NAV_ROW_ID)
        .all(|r| r.state == supervised_state::READY)
}

fn row<'a>(rows: &'a [CtlResponse], id: &str) -> &'a CtlResponse {
    rows.iter().find(|r| r.service_id() == id).unwrap()
}

fn position(events: &[Event], id: &str, pred: impl Fn(&EventKind) -> bool) -> usize {
    events
        .iter()
        .position(|e| e.id == id && pred(&e.kind))
        .unwrap_or_else(|| panic!("no such event for {id} in {events:#?}"))
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

#[test]
fn starts_in_dependency_order_behind_readiness_and_stops_in_reverse() {
    // `imu` is slow to get ready: `ldv` must not start before it is, however long it takes.
    let set = [
        svc("nav", "imu", &["ldv"], "", ""),
        svc("ldv", "ldv", &["imu"], "", ""),
        svc("imu", "imu", &[], "--init-delay-ms 300", ""),
    ]
    .concat();
    let (mut run, c) = Running::start_ready("order", &set);
    let rows = run.status(&c);
    let order: Vec<String> = rows
        .iter()
        .map(|r| r.service_id())
        .filter(|id| id != ldvnav_supervisor::NAV_ROW_ID)
        .collect();
    assert_eq!(order, ["imu", "ldv", "nav"], "status lists start order");
    let r = run.finish().unwrap();
    let ev = &r.events;
    let ready = |id| position(ev, id, |k| matches!(k, EventKind::Ready { .. }));
    let spawned = |id| position(ev, id, |k| matches!(k, EventKind::Spawned { .. }));
    let exited = |id| position(ev, id, |k| matches!(k, EventKind::Exited { .. }));
    assert!(ready("imu") < spawned("ldv"));
    assert!(ready("ldv") < spawned("nav"));
    // The barrier waited for the slow start, it did not just keep file order.
    let t = |i: usize| ev[i].t_ns;
    assert!(t(spawned("ldv")) - t(spawned("imu")) >= 300_000_000);
    assert!(exited("nav") < exited("ldv") && exited("ldv") < exited("imu"));
    for e in ev {
        if let EventKind::Exited { how, failure, .. } = &e.kind {
            assert_eq!((how.as_str(), *failure), ("exit code 0", false), "{e:?}");
        }
    }
    eprintln!(
        "startup of 3 services (one with a 300 ms init): {:?}",
        r.startup.unwrap()
    );
}

#[test]
fn a_service_that_crashes_at_start_fails_startup_and_stops_the_rest() {
    let set = [
        svc("imu", "imu", &[], "", ""),
        svc("ldv", "ldv", &["imu"], "--crash-after 0", ""),
        svc("nav", "imu", &["ldv"], "", ""),
    ]
    .concat();
    let mut run = Running::start("crashstart", &set);
    let err = run.join().unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.contains("service `ldv` exited before it was ready") && msg.contains("SIGABRT"),
        "{msg}"
    );
    let SupervisorError::Startup { report, .. } = err else {
        panic!("{msg}")
    };
    // `imu` had started and was stopped; `nav` never started.
    position(&report.events, "imu", |k| {
        matches!(k, EventKind::Exited { .. })
    });
    assert!(!report.events.iter().any(|e| e.id == "nav"));
}

#[test]
fn a_hung_service_is_killed_and_restarted() {
    let set = imu_then_ldv(
        "ldv",
        "--hang-after-init",
        "heartbeat_timeout_ms = 300\nbackoff_ms = 20\nmax_restarts = 100",
    );
    let mut run = Running::start("hang", &set);
    let c = run.client();
    run.wait_status(&c, "a restart of the hung service", |rows| {
        row(rows, "ldv").restarts >= 1 && row(rows, "ldv").state == supervised_state::READY
    });
    let imu = row(&run.status(&c), "imu-acq").pid;
    let r = run.finish().unwrap();
    let hung = position(&r.events, "ldv", |k| matches!(k, EventKind::Hung { .. }));
    let EventKind::Hung { pid } = r.events[hung].kind else {
        unreachable!()
    };
    let exit = position(
        &r.events,
        "ldv",
        |k| matches!(k, EventKind::Exited { pid: p, .. } if *p == pid),
    );
    let EventKind::Exited { how, failure, .. } = &r.events[exit].kind else {
        unreachable!()
    };
    assert!(
        *failure && how.contains("hung") && how.contains("SIGKILL"),
        "{how}"
    );
    // The hung process's only heartbeat was its READY one: READY → hung is the detection delay.
    let ready = position(
        &r.events,
        "ldv",
        |k| matches!(k, EventKind::Ready { pid: p } if *p == pid),
    );
    eprintln!(
        "hang detected {:.0} ms after the last heartbeat (heartbeat_timeout_ms = 300)",
        (r.events[hung].t_ns - r.events[ready].t_ns) as f64 * 1e-6
    );
    assert!(
        r.events[exit + 1..]
            .iter()
            .any(|e| e.id == "ldv" && matches!(e.kind, EventKind::Spawned { pid: p } if p != pid))
    );
    // The healthy service kept its process throughout.
    assert!(
        !r.events
            .iter()
            .any(|e| e.id == "imu" && matches!(e.kind, EventKind::Spawned { pid } if pid != imu))
    );
}

#[test]
fn a_service_ignoring_sigterm_is_killed_after_its_grace() {
    let set = imu_then_ldv("stubborn", "--ignore-sigterm", "stop_grace_ms = 300");
    let (mut run, _c) = Running::start_ready("sigterm", &set);
    let t0 = Instant::now();
    let r = run.finish().unwrap();
    let stop_s = t0.elapsed().as_secs_f64();
    let killed = position(&r.events, "stubborn", |k| {
        matches!(k, EventKind::Killed { .. })
    });
    let exit = position(&r.events, "stubborn", |k| {
        matches!(k, EventKind::Exited { .. })
    });
    assert!(killed < exit);
    let EventKind::Exited { how, .. } = &r.events[exit].kind else {
        unreachable!()
    };
    assert!(how.contains("SIGKILL"), "{how}");
    // The well-behaved one still got its SIGTERM and exited cleanly, after the stubborn one.
    let imu = position(&r.events, "imu-acq", |k| {
        matches!(k, EventKind::Exited { .. })
    });
    assert!(imu > exit);
    assert!(matches!(
        &r.events[imu].kind,
        EventKind::Exited { failure: false, .. }
    ));
    eprintln!("stop with a 300 ms grace: {stop_s:.3} s");
}

/// Reads a stream and records sequence gaps per publisher change.
struct Watch<T: ldvnav_bus::catalogue::Topic> {
    sub: Sub<T>,
    last: Option<(u128, u64, u64)>,
    /// (missing samples, sensor time of the gap [ns]) for every gap seen.
    gaps: Vec<(u64, u64)>,
    n: u64,
}

impl<T: ldvnav_bus::catalogue::Topic> Watch<T> {
    fn new(bus: &Bus) -> Self {
        Self {
            sub: Sub::new(bus).unwrap(),
            last: None,
            gaps: Vec::new(),
            n: 0,
        }
    }

    fn drain(&mut self, key: impl Fn(&T::Payload) -> (u64, u64)) {
        while let Some(s) = self.sub.try_recv().unwrap() {
            let (seq, t) = key(&s.value);
            if let Some((_, last_seq, _)) = self.last
                && seq > last_seq + 1
            {
                self.gaps.push((seq - last_seq - 1, t));
            }
            self.last = Some((s.origin, seq, t));
            self.n += 1;
        }
        self.sub.take_events();
    }
}

#[test]
fn kill_9_of_each_service_is_restarted_and_only_its_downtime_is_lost() {
    let set = imu_then_ldv("ldv-acq", "", "backoff_ms = 50");
    let (mut run, c) = Running::start_ready("kill9", &set);
    let bus = run.watcher();
    let mut imu = Watch::<Imu>::new(&bus);
    let mut ldv = Watch::<Ldv>::new(&bus);
    let drain = |imu: &mut Watch<Imu>, ldv: &mut Watch<Ldv>| {
        imu.drain(|s| (s.seq, s.t_ns));
        ldv.drain(|s| (s.seq, s.t_ns));
    };
    let mut kills = Vec::new();
    let mut downtime_ms = Vec::new();
    for round in 0..3 {
        for id in ["imu-acq", "ldv-acq"] {
            // Let the stream settle (and the watchers see it) before the next kill.
            let settle = Instant::now();
            while settle.elapsed() < Duration::from_millis(600) {
                drain(&mut imu, &mut ldv);
                std::thread::sleep(Duration::from_millis(5));
            }
            let before = *row(&run.status(&c), id);
            let t_kill = monotonic_ns();
            let pid = rustix::process::Pid::from_raw(before.pid as i32).expect("a child's pid");
            rustix::process::kill_process(pid, rustix::process::Signal::KILL).expect("kill");
            let t0 = Instant::now();
            loop {
                drain(&mut imu, &mut ldv);
                let r = *row(&run.status(&c), id);
                if r.pid != before.pid && r.state == supervised_state::READY {
                    break;
                }
                assert!(
                    t0.elapsed() < Duration::from_secs(5),
                    "{id} not back (round {round})"
                );
                std::thread::sleep(Duration::from_millis(2));
            }
            downtime_ms.push((monotonic_ns() - t_kill) as f64 * 1e-6);
            kills.push(t_kill);
        }
    }
    let settle = Instant::now();
    while settle.elapsed() < Duration::from_millis(300) {
        drain(&mut imu, &mut ldv);
        std::thread::sleep(Duration::from_millis(5));
    }
    let rows = run.status(&c);
    assert_eq!(row(&rows, "imu-acq").restarts, 3);
    assert_eq!(row(&rows, "ldv-acq").restarts, 3);
    let r = run.finish().unwrap();

    // Kill → respawn and kill → READY of the replacement, from the journal (the
    // supervisor's own clock).
    let ids = ["imu-acq", "ldv-acq"].repeat(3);
    let since_kill = |pred: fn(&EventKind) -> bool| -> Vec<f64> {
        kills
            .iter()
            .zip(&ids)
            .map(|(&t, id)| {
                let e = r
                    .events
                    .iter()
                    .find(|e| e.id == *id && e.t_ns > t && pred(&e.kind))
                    .unwrap();
                (e.t_ns - t) as f64 * 1e-6
            })
            .collect()
    };
    let mut to_exit = since_kill(|k| matches!(k, EventKind::Exited { .. }));
    let to_ready = since_kill(|k| matches!(k, EventKind::Ready { .. }));
    let mut to_spawn = since_kill(|k| matches!(k, EventKind::Spawned { .. }));
    // Generous bound only: the target (200 ms) is reported, not asserted.
    assert!(to_ready.iter().all(|&ms| ms < 2000.0), "{to_ready:?}");
    eprintln!(
        "kill -9 → exit seen median {:.1} ms, → respawn {:.1} ms, → READY {:.1} ms (max {:.1}) over {} kills",
        median(&mut to_exit),
        median(&mut to_spawn),
        median(&mut to_ready.clone()),
        to_ready.iter().cloned().fold(0.0, f64::max),
        to_ready.len()
    );

    // Each stream lost samples only while its own producer was down: 3 gaps each (one per
    // kill of that producer), each no longer than the downtime allows.
    for (name, gaps, period_ms) in [("imu", &imu.gaps, 5.0), ("ldv", &ldv.gaps, 10.0)] {
        assert_eq!(gaps.len(), 3, "{name}: gaps {gaps:?}");
        let worst = downtime_ms.iter().cloned().fold(0.0, f64::max);
        for &(missing, _) in gaps.iter() {
            assert!(
                missing as f64 * period_ms <= worst + 100.0,
                "{name}: {missing} samples missing, downtime at most {worst:.0} ms"
            );
        }
        eprintln!("{name}: gaps (samples missing, at sensor ns) {gaps:?}");
    }
    assert!(imu.n > 0 && ldv.n > 0);
}

#[test]
fn swap_replaces_one_producer_and_a_bad_swap_falls_back() {
    let set = imu_then_ldv("ldv-acq", "", "");
    let (mut run, c) = Running::start_ready("swap", &set);
    let imu_pid = row(&run.status(&c), "imu-acq").pid;
    let bus = run.watcher();
    let ldv = Sub::<Ldv>::new(&bus).unwrap();
    let imu = Sub::<Imu>::new(&bus).unwrap();

    let swap = |argv: &[&str]| {
        let argv: Vec<String> = argv.iter().map(|s| s.to_string()).collect();
        c.call(
            CtlRequest::new(ctl_command::SWAP, "ldv-acq", &argv).unwrap(),
            Duration::from_secs(10),
        )
    };
    let sc = scenario();
    let answer = swap(&[
        FAULT,
        "--stream",
        "ldv",
        "--scenario",
        &sc,
        "--fault",
        "dropout",
        "--beam",
        "fwd",
    ])
    .unwrap();
    assert!(
        answer[0].message().contains("--fault dropout"),
        "{}",
        answer[0].message()
    );
    // The faulty samples arrive: forward beam invalid, backward valid, marked as injected.
    let t0 = Instant::now();
    let faulty = loop {
        if let Some(s) = ldv.try_recv().unwrap()
            && s.value.status & ldv_status::FAULT_INJECTED != 0
        {
            break s.value;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "no faulty LDV sample"
        );
        std::thread::sleep(Duration::from_millis(2));
    };
    // (The backward beam's validity follows the vehicle: below the LDV's minimum speed the
    // simulator itself flags both beams, so only the forward beam is checked here; the unit
    // tests check that the other beam is left alone.)
    assert_eq!(faulty.status & ldv_status::FWD_VALID, 0);
    assert_eq!(faulty.doppler_fwd_hz, 0.0);
    // The IMU producer was never touched and its stream is clean.
    assert!(
        imu.try_recv()
            .unwrap()
            .is_some_and(|s| s.value.status & imu_status::FAULT_INJECTED == 0)
    );
    assert_eq!(row(&run.status(&c), "imu-acq").pid, imu_pid);

    // A command that is not there is refused, naming it; one that dies before it is ready
    // is reported and the previous producer comes back.
    let e = swap(&["/no/such/producer"]).unwrap_err().to_string();
    assert!(e.contains("/no/such/producer"), "{e}");
    let e = swap(&[
        FAULT,
        "--stream",
        "ldv",
        "--scenario",
        &sc,
        "--crash-after",
        "0",
    ])
    .unwrap_err()
    .to_string();
    assert!(e.contains("exited before it was ready"), "{e}");
    run.wait_status(&c, "fallback ready", |rows| {
        let r = row(rows, "ldv-acq");
        r.state == supervised_state::READY && r.message().contains("--fault dropout")
    });
    // A command that exits at once with a configuration error (exit 2, here an unknown flag)
    // is not "given up": the previous producer comes back as well.
    let e = swap(&[
        FAULT,
        "--stream",
        "ldv",
        "--scenario",
        &sc,
        "--no-such-flag",
    ])
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("exit code 2") && e.contains("configuration error"),
        "{e}"
    );
    run.wait_status(&c, "fallback ready after a configuration error", |rows| {
        let r = row(rows, "ldv-acq");
        r.state == supervised_state::READY && r.message().contains("--fault dropout")
    });
    // An empty swap returns to the configured command.
    let answer = swap(&[]).unwrap();
    assert!(
        !answer[0].message().contains("--fault"),
        "{}",
        answer[0].message()
    );
    assert_eq!(row(&run.status(&c), "imu-acq").pid, imu_pid);

    let e = c
        .call(
            CtlRequest::new(ctl_command::RESTART, "gps-acq", &[]).unwrap(),
            Duration::from_secs(5),
        )
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("unknown service `gps-acq`") && e.contains("imu-acq"),
        "{e}"
    );
    let r = run.finish().unwrap();
    assert!(
        r.events
            .iter()
            .any(|e| matches!(e.kind, EventKind::Swapped { .. }))
    );
}

#[test]
fn ctl_without_a_supervisor_says_so() {
    let d = Domain::unique("nosup");
    let bus = Bus::open("test-ctl", &d, Delivery::Live).unwrap();
    let e = CtlClient::new(bus).err().unwrap().to_string();
    assert!(e.contains("no supervisor is running"), "{e}");
    d.remove_leftovers();
}

#[test]
fn every_ldv_fault_mode_and_a_stuck_imu_run_as_swapped_in_producers() {
    let set = imu_then_ldv("ldv-acq", "", "");
    let (mut run, c) = Running::start_ready("modes", &set);
    let bus = run.watcher();
    let ldv = Sub::<Ldv>::new(&bus).unwrap();
    let sc = scenario();
    for mode in [
        "bias-step",
        "scale-step",
        "stuck",
        "dropout",
        "noise-burst",
        "nan",
        "time-jump",
        "time-backwards",
        "rate-drop",
    ] {
        // A jump back of 0.1 s stays above t = 0 this early in the run.
        let argv: Vec<String> = [
            FAULT,
            "--stream",
            "ldv",
            "--scenario",
            &sc,
            "--fault",
            mode,
            "--jump-s",
            "0.1",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        let answer = c
            .call(
                CtlRequest::new(ctl_command::SWAP, "ldv-acq", &argv).unwrap(),
                Duration::from_secs(10),
            )
            .unwrap_or_else(|e| panic!("swap to {mode}: {e}"));
        assert!(answer[0].message().contains(mode));
        // Everything before the swap, and the clean samples of the old producer, go first.
        while ldv.try_recv().unwrap().is_some() {}
        let mut got = Vec::new();
        let t0 = Instant::now();
        while got.len() < 3 {
            if let Some(s) = ldv.try_recv().unwrap() {
                if s.value.status & ldv_status::FAULT_INJECTED != 0 {
                    got.push(s.value);
                }
            } else {
                assert!(
                    t0.elapsed() < Duration::from_secs(5),
                    "{mode}: no faulty samples"
                );
                std::thread::sleep(Duration::from_millis(2));
            }
        }
        match mode {
            "nan" => assert!(got.iter().all(|s| s.doppler_fwd_hz.is_nan())),
            "stuck" => assert!(
                got.windows(2)
                    .all(|w| w[0].doppler_bwd_hz == w[1].doppler_bwd_hz)
            ),
            "dropout" => assert!(got.iter().all(|s| s.status & ldv_status::BOTH_VALID == 0)),
            // Rate drop keeps one sample in 10 of a 100 Hz stream: 0.1 s apart in sensor time.
            "rate-drop" => assert!(got.windows(2).all(|w| w[1].t_ns - w[0].t_ns == 100_000_000)),
            // Stamps lie by 0.1 s against the sequence number, which still counts samples.
            "time-jump" => assert!(
                got.iter()
                    .all(|s| s.t_ns == s.seq * 10_000_000 + 100_000_000)
            ),
            "time-backwards" => {
                assert!(
                    got.iter()
                        .all(|s| s.t_ns + 100_000_000 == s.seq * 10_000_000)
                )
            }
            _ => {}
        }
    }
    let rows = run.status(&c);
    assert_eq!(
        row(&rows, "imu-acq").restarts,
        0,
        "the IMU producer was never touched"
    );

    // The IMU side goes through the same machinery: a stuck gyro/accelerometer triad.
    let imu = Sub::<Imu>::new(&bus).unwrap();
    let argv: Vec<String> = [
        FAULT,
        "--stream",
        "imu",
        "--scenario",
        &sc,
        "--fault",
        "stuck",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    c.call(
        CtlRequest::new(ctl_command::SWAP, "imu-acq", &argv).unwrap(),
        Duration::from_secs(10),
    )
    .unwrap();
    while imu.try_recv().unwrap().is_some() {}
    let mut got = Vec::new();
    let t0 = Instant::now();
    while got.len() < 3 {
        match imu.try_recv().unwrap() {
            Some(s) if s.value.status & imu_status::FAULT_INJECTED != 0 => got.push(s.value),
            Some(_) => {}
            None => {
                assert!(
                    t0.elapsed() < Duration::from_secs(5),
                    "no faulty IMU samples"
                );
                std::thread::sleep(Duration::from_millis(2));
            }
        }
    }
    assert!(
        got.windows(2)
            .all(|w| w[0].dv_m_per_s == w[1].dv_m_per_s && w[0].t_ns < w[1].t_ns)
    );
    assert_eq!(row(&run.status(&c), "ldv-acq").restarts, 9);
    run.finish().unwrap();
}
