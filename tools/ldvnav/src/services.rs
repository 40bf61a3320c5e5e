//! `ldvnav service <name>`: one service process of the set; `ldvnav run --services`, the
//! replay set under the supervisor (the one `ldvnav up` runs), in memory; and the entries the
//! benchmark's live set is made of.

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
use std::time::Duration;

use anyhow::{Context, Result, bail};
use ldvnav_bus::catalogue::{Align, FilterStatusTopic, HeartbeatTopic, Nav};
use ldvnav_bus::{Bus, Delivery, Domain, Sub, Waiter};
use ldvnav_fusion::Mode;
use ldvnav_samples::{StreamKind, service_state};
use ldvnav_supervisor::{ServiceEntry, SetFile};

use crate::common::{OutputFilter, RunOutput};

/// `ldvnav service <id> --domain ${domain} --id ${id} <args>` of the running ldvnav binary, as
/// an entry of an in-memory set (the replay set here, the benchmark's live set).
pub(crate) fn service_entry(
    id: &str,
    delivery: &str,
    args: Vec<String>,
    depends_on: &[&str],
) -> Result<ServiceEntry> {
    let exe = std::env::current_exe().context("locating the ldvnav executable")?;
    let mut argv: Vec<String> = [
        "service",
        id,
        "--domain",
        "${domain}",
        "--id",
        "${id}",
        "--delivery",
        delivery,
    ]
    .map(String::from)
    .to_vec();
    argv.extend(args);
    Ok(ServiceEntry {
        id: id.into(),
        binary: exe.display().to_string(),
        args: argv,
        depends_on: depends_on.iter().map(|d| d.to_string()).collect(),
        ..ServiceEntry::default()
    })
}

/// The set `file` checked as `ldvnav up` checks a file.
pub(crate) fn checked(file: &SetFile, what: &str) -> Result<ldvnav_supervisor::ServiceSet> {
    file.to_set()
        .map_err(|p| anyhow::anyhow!("{what}: {}", p.join("; ")))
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
    /// The streams the navigation filter takes (`FusionConfig::navigation_streams`).
    pub nav_streams: Vec<StreamKind>,
    /// The streams the align service takes (`FusionConfig::alignment_streams`); `None` for a
    /// mode that aligns itself (gnss-ins: no align service).
    pub align_streams: Option<Vec<StreamKind>>,
    /// What to say when the set never aligns (`common::no_alignment`).
    pub no_alignment: &'static str,
}

/// Replays a recording through the real service processes as fast as possible (lossless) and
/// collects what they publish: the alignment whole, the navigation solutions and filter status
/// as `keep` selects (each stream in time order, as it arrives: a [`crate::common::NavFileSink`]
/// writes the file while the set runs).
pub fn run_replay_set(r: &ReplaySet, keep: &mut dyn OutputFilter) -> Result<RunOutput> {
    let domain = Domain::unique("run");
    let _leftovers = domain.leftovers_guard();
    run_in(&domain, r, keep)
}

/// One service of the replay set: never restarted (a replay that fails is an error to report,
/// not to retry), with a lease of minutes: a lossless producer blocks, without beating, while
/// the navigation filter re-navigates its window (seconds; the filter beats through it for up
/// to a minute).
fn replay_service(id: &str, args: Vec<String>, depends_on: &[&str]) -> Result<ServiceEntry> {
    Ok(ServiceEntry {
        restart: Some("never".into()),
        heartbeat_timeout_ms: Some(REPLAY_LEASE_MS),
        startup_deadline_ms: Some(30_000),
        stop_grace_ms: Some(5_000),
        ..service_entry(id, "lossless", args, depends_on)?
    })
}

/// The replay services' liveness lease [ms]: five times the longest hand-over beat limit.
const REPLAY_LEASE_MS: u64 = 300_000;

fn run_in(domain: &Domain, r: &ReplaySet, keep: &mut dyn OutputFilter) -> Result<RunOutput> {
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
    let mut nav_args = vec![
        "--mode".to_string(),
        r.mode.name().into(),
        // Display of f64 is the shortest text that parses back to the same bits.
        format!("--start-lat-deg={}", r.start_deg[0]),
        format!("--start-lon-deg={}", r.start_deg[1]),
        format!("--start-height-m={}", r.start_deg[2]),
    ];
    let path_arg = |flag: &str, p: Option<&Path>| -> Vec<String> {
        p.map(|p| vec![flag.to_string(), p.display().to_string()])
            .unwrap_or_default()
    };
    nav_args.extend(path_arg("--sensors", r.sensors));
    nav_args.extend(path_arg("--calibration", r.calibration));
    // Mode gnss-ins aligns itself from GNSS: no align service, and its filter takes no LDV.
    let with_align = r.align_streams.is_some();
    let consumers: &[&str] = if with_align {
        &["navfilter", "align"]
    } else {
        &["navfilter"]
    };
    let mut services = Vec::new();
    for id in consumers {
        services.push(replay_service(id, nav_args.clone(), &[])?);
    }
    // Each producer starts once every consumer is READY (subscribed), and waits for every
    // consumer of its stream (lossless: a sample sent before its consumers listen is lost).
    let takers = |k: StreamKind| {
        usize::from(r.nav_streams.contains(&k))
            + usize::from(r.align_streams.as_ref().is_some_and(|a| a.contains(&k)))
    };
    let producers = [
        ("imu-acq", takers(StreamKind::Imu)),
        ("ldv-acq", takers(StreamKind::Ldv)),
        ("gps-acq", takers(StreamKind::Gps)),
    ];
    for (id, subscribers) in producers {
        if subscribers == 0 {
            continue;
        }
        let args = [
            "--source",
            "replay",
            "--input",
            &r.input.display().to_string(),
            "--speed",
            "max",
            "--wait-subscribers",
            &subscribers.to_string(),
        ]
        .map(String::from)
        .to_vec();
        services.push(replay_service(id, args, consumers)?);
    }
    let file = SetFile {
        domain: domain.name.clone(),
        delivery: "lossless".into(),
        log_dir: None,
        service: services,
    };
    let set = checked(&file, "the replay set")?;
    // The supervisor the vehicle set runs under, in this process: the set ends when the
    // navigation filter has consumed the recording.
    let opts = ldvnav_supervisor::Options {
        domain: Some(domain.clone()),
        until_ended: vec!["navfilter".into()],
        ..Default::default()
    };
    let supervisor = ldvnav_supervisor::Background::start(set, opts);
    let mut out = RunOutput::default();
    let mut align_ended = false;
    let collected = loop {
        let mut got = false;
        while let Some(s) = nav.try_recv()? {
            keep.nav(&s.value, &mut out.nav);
            got = true;
        }
        while let Some(s) = align.try_recv()? {
            keep.align(&s.value);
            out.align.push(s.value);
            got = true;
        }
        while let Some(s) = status.try_recv()? {
            keep.status(&s.value, &mut out.status);
            got = true;
        }
        while let Some(b) = beats.try_recv()? {
            align_ended |=
                b.value.service_id() == "align" && b.value.state == service_state::STOPPING;
        }
        for s in [nav.take_events(), align.take_events(), status.take_events()] {
            let _ = s;
        }
        beats.take_events();
        if got {
            continue;
        }
        if supervisor.is_finished() {
            // Every output was published before its service ended: it is in our buffers,
            // and this turn found none left.
            break Ok(());
        }
        // The aligner ends only when its input ended before the window completed (once
        // complete it stays for its hand-over): the filter would wait for a hand-over that
        // never comes. The offline run's error, not a hang.
        if with_align
            && align_ended
            && !out
                .align
                .iter()
                .any(|a| a.phase == ldvnav_samples::align_phase::COMPLETE)
        {
            break Err(anyhow::anyhow!("{}", r.no_alignment));
        }
        waiter.wait(Duration::from_millis(20));
    };
    keep.finish(&mut out.nav, &mut out.status);
    let report = supervisor.stop().context("the replay set")?;
    collected?;
    // A service that failed (a non-zero exit, a signal) fails the run; the aligner stopped
    // by the set's end is not a failure.
    for e in &report.events {
        if let ldvnav_supervisor::EventKind::Exited { how, failure, .. } = &e.kind
            && *failure
        {
            bail!("{} failed ({how})", e.id);
        }
    }
    if out.nav.is_empty()
        && !report.events.iter().any(|e| {
            e.id == "navfilter" && matches!(e.kind, ldvnav_supervisor::EventKind::Exited { .. })
        })
    {
        bail!("the navigation filter never ran");
    }
    Ok(out)
}
