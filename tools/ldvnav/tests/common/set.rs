//! A service set spawned by a test in its own domain, and a collector on its outputs.

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use ldvnav_bus::catalogue::{FilterStatusTopic, HeartbeatTopic, Ldv, Nav};
use ldvnav_bus::{Bus, Delivery, Domain, Sub, Waiter};
use ldvnav_samples::{FilterStatus, Heartbeat, NavSolution};

use super::bin;

/// Processes of one set; killed and the domain cleaned when dropped.
pub struct TestSet {
    pub domain: Domain,
    pub delivery: &'static str,
    children: Vec<(String, Child)>,
    pub epoch_ns: u64,
}

impl TestSet {
    pub fn new(stem: &str, delivery: &'static str) -> Self {
        Self {
            domain: Domain::unique(stem),
            delivery,
            children: Vec::new(),
            // One epoch for every process of the set, as a supervisor gives: producers map
            // sensor time 0 to this instant (the consumers are ready well before it; a producer
            // started after it skips what is already past — the parked start of the drive).
            epoch_ns: ldvnav_bus::monotonic_ns() + 1_000_000_000,
        }
    }

    /// `ldvnav service <service> --domain … --delivery … --id <id> <args>`.
    pub fn spawn(&mut self, service: &str, id: &str, args: &[&str]) {
        let child = Command::new(bin())
            .args([
                "service",
                service,
                "--domain",
                &self.domain.name,
                "--delivery",
                self.delivery,
                "--id",
                id,
            ])
            .args(args)
            .env("LDVNAV_EPOCH_NS", self.epoch_ns.to_string())
            .stdin(Stdio::null())
            .spawn()
            .expect("spawn service");
        self.children.push((id.to_string(), child));
    }

    pub fn pid(&self, id: &str) -> u32 {
        self.children
            .iter()
            .find(|(i, _)| i == id)
            .expect(id)
            .1
            .id()
    }

    pub fn signal(&self, id: &str, sig: i32) {
        // SAFETY: kill(2) on our own child.
        unsafe {
            libc::kill(self.pid(id) as i32, sig);
        }
    }

    /// Waits for `id` to exit; its exit code.
    pub fn wait(&mut self, id: &str, timeout: Duration) -> Option<i32> {
        let i = self.children.iter().position(|(x, _)| x == id).expect(id);
        let t0 = Instant::now();
        loop {
            if let Ok(Some(st)) = self.children[i].1.try_wait() {
                self.children.remove(i);
                return st.code();
            }
            if t0.elapsed() > timeout {
                return None;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    pub fn is_running(&mut self, id: &str) -> bool {
        let c = &mut self.children.iter_mut().find(|(i, _)| i == id).expect(id).1;
        matches!(c.try_wait(), Ok(None))
    }
}

impl Drop for TestSet {
    fn drop(&mut self) {
        for (_, c) in &mut self.children {
            let _ = c.kill();
            let _ = c.wait();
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
