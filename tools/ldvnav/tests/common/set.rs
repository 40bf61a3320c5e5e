//! A service set of a test, in its own domain, run by the supervisor library in this process
//! (the code path of `ldvnav up` and `ldvnav run --services`), and a collector on its outputs.

use std::collections::HashMap;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::{Receiver, channel};
use std::time::{Duration, Instant};

use ldvnav_bus::catalogue::{FilterStatusTopic, HeartbeatTopic, Ldv, Nav};
use ldvnav_bus::{Bus, Delivery, Domain, Sub, Waiter};
use ldvnav_samples::{FilterStatus, Heartbeat, NavSolution, supervised_state};
use ldvnav_supervisor::{
    Background, CtlCommand, CtlError, Event, EventKind, ServiceEntry, SetFile,
};

use super::bin;

/// Restarts and swaps asked through the control interface: answered once the new process is
/// ready, so they run beside the test, which keeps draining its collector meanwhile.
type Request = std::thread::JoinHandle<Result<String, CtlError>>;

/// A set declared service by service ([`TestSet::spawn`], [`TestSet::spawn_after`]) and started
/// as a whole ([`TestSet::start`]) under the supervisor, never restarting a service on its own
/// (what a test does to a service is the test's). What a test does to a running service goes
/// through what a user has: the pids of `ctl status`, `ctl restart` and `ctl swap`; the exits
/// come from the supervisor's journal. Dropped (a failing test too), it stops the set, every
/// process with it, and removes the domain's leftovers.
pub struct TestSet {
    pub domain: Domain,
    pub delivery: &'static str,
    pub epoch_ns: u64,
    entries: Vec<ServiceEntry>,
    supervisor: Option<Background>,
    journal: Option<Receiver<Event>>,
    events: Vec<Event>,
    /// The pid each service had when the test last signalled it.
    signalled: HashMap<String, u32>,
    requests: Vec<(String, Request)>,
    /// Processes that joined the running set from outside ([`TestSet::attach`]).
    attached: Vec<(String, Child)>,
}

/// Answers of the control interface within this (a loaded machine's scheduling, not the set).
const CTL_TIMEOUT: Duration = Duration::from_secs(30);

impl TestSet {
    pub fn new(stem: &str, delivery: &'static str) -> Self {
        Self {
            domain: Domain::unique(stem),
            delivery,
            // One epoch for every process of the set: producers map sensor time 0 to this
            // instant (the consumers are ready well before it; a producer started after it
            // skips what is already past — the parked start of the drive).
            epoch_ns: ldvnav_bus::monotonic_ns() + 1_000_000_000,
            entries: Vec::new(),
            supervisor: None,
            journal: None,
            events: Vec::new(),
            signalled: HashMap::new(),
            requests: Vec::new(),
            attached: Vec::new(),
        }
    }

    fn args(&self, service: &str, id: &str, args: &[&str]) -> Vec<String> {
        ["service", service, "--domain", &self.domain.name]
            .into_iter()
            .chain(["--delivery", self.delivery, "--id", id])
            .chain(args.iter().copied())
            .map(String::from)
            .collect()
    }

    /// `ldvnav service <service> --domain … --delivery … --id <id> <args>`: declared before
    /// [`TestSet::start`]; on a running set, the service `id` started again with this command
    /// (`ctl restart` when it is the configured one, else `ctl swap`).
    pub fn spawn(&mut self, service: &str, id: &str, args: &[&str]) {
        self.spawn_after(service, id, args, &[]);
    }

    /// As [`TestSet::spawn`]; the supervisor starts it once every service of `after` is ready.
    pub fn spawn_after(&mut self, service: &str, id: &str, args: &[&str], after: &[&str]) {
        let argv = self.args(service, id, args);
        if self.supervisor.is_none() {
            assert!(
                self.entries.iter().all(|e| e.id != id),
                "{id} declared twice"
            );
            self.entries.push(ServiceEntry {
                id: id.into(),
                binary: bin().into(),
                args: argv,
                depends_on: after.iter().map(|a| a.to_string()).collect(),
                restart: Some("never".into()),
                // Liveness is not what these sets test (the supervised ones do): a lease of
                // minutes never mistakes a loaded machine's pause for a hang.
                heartbeat_timeout_ms: Some(300_000),
                startup_deadline_ms: Some(60_000),
                // As long as a test waits for a service's exit after SIGTERM.
                stop_grace_ms: Some(10_000),
                ..ServiceEntry::default()
            });
            return;
        }
        let entry = self
            .entries
            .iter()
            .find(|e| e.id == id)
            .unwrap_or_else(|| panic!("{id} is not in the set (attach it instead)"));
        let cmd = if entry.args == argv {
            CtlCommand::Restart(id.into())
        } else {
            CtlCommand::Swap(
                id.into(),
                [bin().to_string()].into_iter().chain(argv).collect(),
            )
        };
        let domain = self.domain.clone();
        self.requests.push((
            id.to_string(),
            std::thread::spawn(move || ldvnav_supervisor::ctl(&domain, &cmd, CTL_TIMEOUT)),
        ));
    }

    /// Starts the declared set under the supervisor.
    pub fn start(&mut self) {
        let file = SetFile {
            domain: self.domain.name.clone(),
            delivery: self.delivery.into(),
            log_dir: None,
            service: self.entries.clone(),
        };
        let set = file
            .to_set()
            .unwrap_or_else(|p| panic!("the test set: {p:?}"));
        let (tx, rx) = channel();
        let opts = ldvnav_supervisor::Options {
            domain: Some(self.domain.clone()),
            epoch_ns: Some(self.epoch_ns),
            journal: Some(tx),
            ..Default::default()
        };
        self.supervisor = Some(Background::start(set, opts));
        self.journal = Some(rx);
    }

    /// `ldvnav service …` joining the running set from outside, as a user attaches a recorder
    /// to a vehicle: not supervised; killed when the set is dropped.
    pub fn attach(&mut self, service: &str, id: &str, args: &[&str]) {
        let child = Command::new(bin())
            .args(self.args(service, id, args))
            .env("LDVNAV_EPOCH_NS", self.epoch_ns.to_string())
            .stdin(Stdio::null())
            .spawn()
            .expect("spawn service");
        self.attached.push((id.to_string(), child));
    }

    /// A restart or swap that failed fails the test here.
    fn check_requests(&mut self) {
        let (done, pending) = std::mem::take(&mut self.requests)
            .into_iter()
            .partition(|(_, r)| r.is_finished());
        self.requests = pending;
        for (id, r) in done {
            if let Err(e) = r.join().unwrap() {
                panic!("starting {id} again: {:#}", anyhow::Error::from(e));
            }
        }
    }

    /// `ctl status`'s row of `id`.
    fn row(&self, id: &str) -> ldvnav_samples::CtlResponse {
        let rows = ldvnav_supervisor::status_rows(&self.domain, CTL_TIMEOUT)
            .unwrap_or_else(|e| panic!("ctl status: {:#}", anyhow::Error::from(e)));
        rows.into_iter()
            .find(|r| r.service_id() == id)
            .unwrap_or_else(|| panic!("{id} is not in ctl status"))
    }

    pub fn pid(&self, id: &str) -> u32 {
        if let Some((_, c)) = self.attached.iter().find(|(i, _)| i == id) {
            return c.id();
        }
        let pid = self.row(id).pid;
        assert!(pid != 0, "{id} has no process");
        pid
    }

    /// kill(2) of `id`'s process (its pid from `ctl status`), as a user would.
    pub fn signal(&mut self, id: &str, sig: i32) {
        self.check_requests();
        let pid = self.pid(id);
        self.signalled.insert(id.to_string(), pid);
        // SAFETY: kill(2) on a process of this test's set.
        unsafe {
            libc::kill(pid as i32, sig);
        }
    }

    /// Waits for `id`'s process (the one last signalled) to exit; its exit code (None: ended
    /// by a signal, or still running after `timeout`).
    pub fn wait(&mut self, id: &str, timeout: Duration) -> Option<i32> {
        let t0 = Instant::now();
        if let Some(i) = self.attached.iter().position(|(x, _)| x == id) {
            loop {
                if let Ok(Some(st)) = self.attached[i].1.try_wait() {
                    self.attached.remove(i);
                    return st.code();
                }
                if t0.elapsed() > timeout {
                    return None;
                }
                std::thread::sleep(Duration::from_millis(5));
            }
        }
        let pid = self.signalled.get(id).copied();
        loop {
            if let Some(j) = &self.journal {
                self.events.extend(j.try_iter());
            }
            let exit = self.events.iter().rev().find_map(|e| match &e.kind {
                EventKind::Exited { pid: p, how, .. }
                    if e.id == id && pid.is_none_or(|s| s == *p) =>
                {
                    Some(how.clone())
                }
                _ => None,
            });
            if let Some(how) = exit {
                // The supervisor's words for an exit status: "exit code N", else a signal.
                return how.strip_prefix("exit code ").and_then(|c| c.parse().ok());
            }
            if t0.elapsed() > timeout {
                return None;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// Whether `id` has a process that is starting or running (`ctl status`).
    pub fn is_running(&mut self, id: &str) -> bool {
        self.check_requests();
        if let Some((_, c)) = self.attached.iter_mut().find(|(i, _)| i == id) {
            return matches!(c.try_wait(), Ok(None));
        }
        let r = self.row(id);
        r.pid != 0
            && [
                supervised_state::STARTING,
                supervised_state::READY,
                supervised_state::DEGRADED,
            ]
            .contains(&r.state)
    }
}

impl Drop for TestSet {
    fn drop(&mut self) {
        for (_, c) in &mut self.attached {
            let _ = c.kill();
            let _ = c.wait();
        }
        // Stops every supervised service (SIGTERM, SIGKILL after its grace) and waits.
        drop(self.supervisor.take());
        for (_, r) in self.requests.drain(..) {
            let _ = r.join();
        }
        self.domain.remove_leftovers();
    }
}

/// Subscribes to the set's outputs and heartbeats.
pub struct Collector {
    pub bus: Bus,
    nav: Sub<Nav>,
    status: Sub<FilterStatusTopic>,
    beats: Sub<HeartbeatTopic>,
    waiter: Waiter,
    pub navs: Vec<NavSolution>,
    pub statuses: Vec<FilterStatus>,
    pub last_beat: std::collections::BTreeMap<String, Heartbeat>,
    /// With [`Collector::watch_ldv`]: the first LDV sample flagged FAULT_INJECTED [ns].
    ldv: Option<Sub<Ldv>>,
    pub first_fault_ldv_ns: Option<u64>,
    /// The last LDV sample before the first flagged one [ns]: the fault's onset on the
    /// set's clock (a faulty stamp itself may be shifted).
    pub last_clean_ldv_ns: Option<u64>,
}

impl Collector {
    pub fn new(set: &TestSet) -> Self {
        let delivery = if set.delivery == "lossless" {
            Delivery::Lossless
        } else {
            Delivery::Live
        };
        Self::on(&set.domain, delivery)
    }

    /// A collector on any domain (a supervised set's).
    pub fn on(domain: &Domain, delivery: Delivery) -> Self {
        let bus = Bus::open("test-collector", domain, delivery).unwrap();
        let nav = Sub::<Nav>::new(&bus).unwrap();
        let status = Sub::<FilterStatusTopic>::new(&bus).unwrap();
        let beats = Sub::<HeartbeatTopic>::new(&bus).unwrap();
        let mut waiter = Waiter::new();
        waiter.add(&nav);
        waiter.add(&status);
        waiter.add(&beats);
        Self {
            bus,
            nav,
            status,
            beats,
            waiter,
            navs: Vec::new(),
            statuses: Vec::new(),
            last_beat: Default::default(),
            ldv: None,
            first_fault_ldv_ns: None,
            last_clean_ldv_ns: None,
        }
    }

    /// Also watches the LDV stream for the first sample a fault producer flagged.
    pub fn watch_ldv(&mut self) {
        self.ldv = Some(Sub::<Ldv>::new(&self.bus).unwrap());
    }

    /// Collects for `d`.
    pub fn collect_for(&mut self, d: Duration) {
        let t0 = Instant::now();
        while t0.elapsed() < d {
            self.poll(Duration::from_millis(10));
        }
    }

    /// Collects until `pred` holds or `timeout` passes; whether it held.
    pub fn collect_until(
        &mut self,
        timeout: Duration,
        mut pred: impl FnMut(&Self) -> bool,
    ) -> bool {
        let t0 = Instant::now();
        while t0.elapsed() < timeout {
            if pred(self) {
                return true;
            }
            self.poll(Duration::from_millis(10));
        }
        pred(self)
    }

    fn poll(&mut self, wait: Duration) {
        let mut got = false;
        while let Some(s) = self.nav.try_recv().unwrap() {
            self.navs.push(s.value);
            got = true;
        }
        while let Some(s) = self.status.try_recv().unwrap() {
            self.statuses.push(s.value);
            got = true;
        }
        while let Some(b) = self.beats.try_recv().unwrap() {
            self.last_beat.insert(b.value.service_id(), b.value);
            got = true;
        }
        if let Some(l) = &self.ldv {
            while let Some(s) = l.try_recv().unwrap() {
                if self.first_fault_ldv_ns.is_some() {
                    continue;
                }
                if s.value.status & ldvnav_samples::ldv_status::FAULT_INJECTED != 0 {
                    self.first_fault_ldv_ns = Some(s.value.t_ns);
                } else {
                    self.last_clean_ldv_ns = Some(s.value.t_ns);
                }
            }
            l.take_events();
        }
        self.nav.take_events();
        self.status.take_events();
        self.beats.take_events();
        if !got {
            self.waiter.wait(wait);
        }
    }

    /// True once every id has published a READY (or DEGRADED) heartbeat.
    pub fn ready(&self, ids: &[&str]) -> bool {
        ids.iter().all(|id| {
            self.last_beat.get(*id).is_some_and(|b| {
                b.state == ldvnav_samples::service_state::READY
                    || b.state == ldvnav_samples::service_state::DEGRADED
            })
        })
    }
}
