//! `ldvnav service <name>`: one service process of the set, and the orchestration of a set for
//! `ldvnav run --services`.

use std::process::ExitCode;

use clap::Subcommand;
use ldvnav_service::{AcqArgs, ConsumerArgs, RecorderArgs, main_of};

/// The services.
#[derive(Subcommand)]
pub enum ServiceCommand {
    /// IMU acquisition: publishes raw increments from a source.
    ImuAcq(AcqArgs),
    /// LDV acquisition: publishes raw Doppler frequencies from a source.
    LdvAcq(AcqArgs),
    /// GNSS acquisition: publishes the receiver's fixes from a source (modes gnss-ins and
    /// ldv-gnss fuse them; the recorder keeps them as the drive's reference).
    GpsAcq(AcqArgs),
    /// In-motion alignment: publishes the window track and the hand-over.
    Align(ConsumerArgs),
    /// Navigation filter and dead reckoning.
    Navfilter(ConsumerArgs),
    /// Records every stream of a running set into MCAP.
    Recorder(RecorderArgs),
    /// Live view: serves the set's streams to Foxglove over its WebSocket protocol
    /// (ws://127.0.0.1:8765 by default; layout docs/foxglove-layout.json).
    #[cfg(feature = "viz")]
    Viz(ldvnav_viz::VizArgs),
}

/// Runs a service in this process.
pub fn main(c: ServiceCommand) -> ExitCode {
    match c {
        ServiceCommand::ImuAcq(a) => main_of("imu-acq", || ldvnav_service::run_imu_acq(a)),
        ServiceCommand::LdvAcq(a) => main_of("ldv-acq", || ldvnav_service::run_ldv_acq(a)),
        ServiceCommand::GpsAcq(a) => main_of("gps-acq", || ldvnav_service::run_gps_acq(a)),
        ServiceCommand::Align(a) => main_of("align", || ldvnav_service::run_align(a)),
        ServiceCommand::Navfilter(a) => main_of("navfilter", || ldvnav_service::run_navfilter(a)),
        ServiceCommand::Recorder(a) => main_of("recorder", || ldvnav_service::run_recorder(a)),
        #[cfg(feature = "viz")]
        ServiceCommand::Viz(a) => main_of("viz", || ldvnav_viz::run_viz(a)),
    }
}

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use ldvnav_bus::catalogue::{Align, FilterStatusTopic, HeartbeatTopic, Nav};
use ldvnav_bus::{Bus, Delivery, Domain, Sub, Waiter};
use ldvnav_fusion::Mode;
use ldvnav_samples::service_state;

use crate::common::RunOutput;

/// Service processes (`ldvnav service …` children of this process), killed if the
/// orchestration fails half-way.
#[derive(Default)]
pub(crate) struct Set {
    children: Vec<(String, Child)>,
}

impl Set {
    fn spawn(&mut self, id: &str, args: &[String]) -> Result<()> {
        self.spawn_with(id, args, None, false)
    }

    /// [`Set::spawn`] with a shared epoch (`LDVNAV_EPOCH_NS`) and, `quiet`, stderr discarded.
    pub(crate) fn spawn_with(
        &mut self,
        id: &str,
        args: &[String],
        epoch_ns: Option<u64>,
        quiet: bool,
    ) -> Result<()> {
        let exe = std::env::current_exe().context("locating the ldvnav executable")?;
        let mut c = Command::new(exe);
        c.arg("service").args(args).stdin(Stdio::null());
        if quiet {
            c.stderr(Stdio::null());
        }
        if let Some(e) = epoch_ns {
            c.env("LDVNAV_EPOCH_NS", e.to_string());
        }
        // SAFETY: the closure runs in the child between fork and exec and only calls prctl
        // and getppid, which are async-signal-safe.
        unsafe {
            std::os::unix::process::CommandExt::pre_exec(&mut c, || {
                // This process killed (even by SIGKILL) must not leave its services running
                // and holding the domain's shared memory: they get SIGTERM and stop.
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
                if libc::getppid() == 1 {
                    return Err(std::io::Error::other("parent exited during spawn"));
                }
                Ok(())
            });
        }
        let child = c.spawn().with_context(|| format!("starting {id}"))?;
        self.children.push((id.to_string(), child));
        Ok(())
    }

    /// (id, pid) of every child, in start order.
    pub(crate) fn pids(&self) -> Vec<(String, u32)> {
        self.children
            .iter()
            .map(|(id, c)| (id.clone(), c.id()))
            .collect()
    }

    /// A child that exited, with its status (taken out of the set).
    fn exited(&mut self) -> Option<(String, std::process::ExitStatus)> {
        let i = self
            .children
            .iter_mut()
            .position(|(_, c)| matches!(c.try_wait(), Ok(Some(_))))?;
        let (id, mut c) = self.children.remove(i);
        let st = c.wait().ok()?;
        Some((id, st))
    }

    pub(crate) fn terminate(&mut self, id: &str) {
        if let Some((_, c)) = self.children.iter_mut().find(|(i, _)| i == id) {
            // SAFETY: kill(2) on a child's pid we own; at worst the pid already exited.
            unsafe {
                libc::kill(c.id() as i32, libc::SIGTERM);
            }
        }
    }

    pub(crate) fn wait_all(&mut self, grace: Duration) -> Vec<(String, Option<i32>)> {
        let t0 = Instant::now();
        let mut out = Vec::new();
        for (id, c) in &mut self.children {
            let code = loop {
                match c.try_wait() {
                    Ok(Some(st)) => break st.code(),
                    Ok(None) if t0.elapsed() < grace => {
                        std::thread::sleep(Duration::from_millis(5))
                    }
                    _ => {
                        let _ = c.kill();
                        break c.wait().ok().and_then(|s| s.code());
                    }
                }
            };
            out.push((id.clone(), code));
        }
        self.children.clear();
        out
    }
}

impl Drop for Set {
    fn drop(&mut self) {
        for (_, c) in &mut self.children {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// What `ldvnav run --services` needs to start the set.
pub struct ReplaySet<'a> {
    /// Recording to replay.
    pub input: &'a Path,
    /// Mode.
    pub mode: Mode,
    /// Sensor file.
    pub sensors: Option<&'a Path>,
    /// Calibration file.
    pub calibration: Option<&'a Path>,
    /// Known start: latitude [deg], longitude [deg], height [m].
    pub start_deg: [f64; 3],
    /// The mode fuses GNSS (`FusionConfig::uses_gnss`): a gps-acq replays the fixes.
    pub uses_gnss: bool,
}

/// Replays a recording through the real service processes as fast as possible (lossless) and
/// collects what they publish: the navigation solutions, filter status and alignment.
pub fn run_replay_set(r: &ReplaySet) -> Result<RunOutput> {
    let domain = Domain::unique("run");
    let out = run_in(&domain, r);
    domain.remove_leftovers();
    out
}

fn run_in(domain: &Domain, r: &ReplaySet) -> Result<RunOutput> {
    let bus = Bus::open("run-collector", domain, Delivery::Lossless)?;
    // Subscribe before anything publishes: lossless means nothing is lost once subscribed.
    let nav = Sub::<Nav>::new(&bus)?;
    let align = Sub::<Align>::new(&bus)?;
    let status = Sub::<FilterStatusTopic>::new(&bus)?;
    let beats = Sub::<HeartbeatTopic>::new(&bus)?;
    let mut waiter = Waiter::new();
    waiter.add(&nav);
    waiter.add(&align);
    waiter.add(&status);
    waiter.add(&beats);
    let common = vec![
        "--domain".to_string(),
        domain.name.clone(),
        "--delivery".into(),
        "lossless".into(),
    ];
    let mut nav_args = common.clone();
    nav_args.extend([
        "--mode".into(),
        r.mode.name().into(),
        // Display of f64 is the shortest text that parses back to the same bits.
        format!("--start-lat-deg={}", r.start_deg[0]),
        format!("--start-lon-deg={}", r.start_deg[1]),
        format!("--start-height-m={}", r.start_deg[2]),
    ]);
    let path_arg = |flag: &str, p: Option<&Path>| -> Vec<String> {
        p.map(|p| vec![flag.to_string(), p.display().to_string()])
            .unwrap_or_default()
    };
    nav_args.extend(path_arg("--sensors", r.sensors));
    nav_args.extend(path_arg("--calibration", r.calibration));
    let mut set = Set::default();
    // Mode gnss-ins aligns itself from GNSS: no align service, and its filter takes no LDV.
    let with_align = r.mode != Mode::GnssIns;
    let consumers: &[&str] = if with_align {
        &["navfilter", "align"]
    } else {
        &["navfilter"]
    };
    for id in consumers {
        let mut a = vec![id.to_string()];
        a.extend(nav_args.iter().cloned());
        set.spawn(id, &a)?;
    }
    // Readiness barrier: every consumer subscribed before any producer starts.
    let mut ready: Vec<String> = Vec::new();
    let t0 = Instant::now();
    while !consumers.iter().all(|c| ready.iter().any(|r| r == c)) {
        while let Some(b) = beats.try_recv()? {
            if b.value.state == service_state::READY {
                ready.push(b.value.service_id());
            }
        }
        beats.take_events();
        if let Some((id, st)) = set.exited() {
            bail!("{id} exited before it was ready ({st})");
        }
        if t0.elapsed() > Duration::from_secs(30) {
            bail!("{consumers:?} not ready after 30 s (ready: {ready:?})");
        }
        waiter.wait(Duration::from_millis(20));
    }
    let input = r.input.display().to_string();
    // Each producer waits for every consumer of its stream (lossless: a sample sent before
    // its consumers listen is lost).
    let producers = [
        ("imu-acq", consumers.len()),
        ("ldv-acq", usize::from(with_align) * 2),
        ("gps-acq", usize::from(r.uses_gnss)),
    ];
    for (id, subscribers) in producers {
        if subscribers == 0 {
            continue;
        }
        let mut a = vec![id.to_string()];
        a.extend(common.iter().cloned());
        a.extend([
            "--source".into(),
            "replay".into(),
            "--input".into(),
            input.clone(),
            "--speed".into(),
            "max".into(),
            "--wait-subscribers".into(),
            subscribers.to_string(),
        ]);
        set.spawn(id, &a)?;
    }
    let mut out = RunOutput::default();
    let mut navfilter_done = false;
    let mut align_done = false;
    loop {
        let mut got = false;
        while let Some(s) = nav.try_recv()? {
            out.nav.push(s.value);
            got = true;
        }
        while let Some(s) = align.try_recv()? {
            out.align.push(s.value);
            got = true;
        }
        while let Some(s) = status.try_recv()? {
            out.status.push(s.value);
            got = true;
        }
        while beats.try_recv()?.is_some() {}
        for s in [nav.take_events(), align.take_events(), status.take_events()] {
            let _ = s;
        }
        beats.take_events();
        if !got {
            if navfilter_done {
                break;
            }
            // The aligner ends only when its input ended before the window completed (once
            // complete it stays for its hand-over): the filter would wait for a hand-over that
            // never comes. The offline run's error, not a hang.
            if with_align
                && align_done
                && !out
                    .align
                    .iter()
                    .any(|a| a.phase == ldvnav_samples::align_phase::COMPLETE)
            {
                bail!("{}", crate::common::NO_ALIGNMENT);
            }
            if let Some((id, st)) = set.exited() {
                if id == "navfilter" {
                    // Its last samples are already in our buffers: one more drain, then stop.
                    navfilter_done = true;
                    if !st.success() {
                        bail!("navfilter failed ({st})");
                    }
                    continue;
                }
                if !st.success() {
                    bail!("{id} failed ({st})");
                }
                align_done |= id == "align";
            }
            waiter.wait(Duration::from_millis(20));
        }
    }
    set.terminate("align");
    for (id, code) in set.wait_all(Duration::from_secs(5)) {
        if code != Some(0) {
            bail!("{id} ended with exit code {code:?}");
        }
    }
    Ok(out)
}
