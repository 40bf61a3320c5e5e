//! The supervisor's loop: start in dependency order behind the readiness barrier, watch exits
//! and heartbeats, restart with backoff, answer control requests, stop in reverse order.
//!
//! One thread, one loop, woken by heartbeats (every service beats every 100 ms) or a 5 ms
//! tick, whichever is first: child exits are seen within a tick, which keeps a kill -9 to
//! respawn well inside the 200 ms restart budget without a SIGCHLD handler.

use std::collections::HashMap;
use std::io::{IsTerminal, Write};
use std::process::Child;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use ldvnav_bus::catalogue::{Align, FilterStatusTopic, Gps, HeartbeatTopic, Imu, Ldv, Nav, Truth};
use ldvnav_bus::{Bus, BusError, Delivery, Domain, Held, Sub, Waiter, monotonic_ns};
use ldvnav_samples::{
    AlignmentSolution, CtlResponse, NavSolution, align_phase, ctl_command, ctl_result, nav_health,
    nav_mode, service_state, supervised_state,
};
use thiserror::Error;

use crate::config::{Readiness, RestartPolicy, ServiceSet, resolve_binary, substitute};
use crate::ctl::{CtlError, CtlServer, Pending, respond};
use crate::process::{Launch, RT_PREFIX, RT_SEPARATOR, RtApplied, describe, signal_group, spawn};

/// The services' exit code of a usage or configuration error.
const EXIT_CONFIG: i32 = crate::EXIT_CONFIG as i32;

/// Service id of the navigation row in a `ctl status` answer (not a valid service id).
pub const NAV_ROW_ID: &str = "@navigation";

/// Loop period when no heartbeat wakes it.
const TICK: Duration = Duration::from_millis(5);
/// A service that beat this long after it was ready before it failed was not crash-looping: its
/// failure count (and backoff) start over, so an isolated crash is restarted after the base
/// backoff. Measured to its last heartbeat, not to the failure: a process that hung at once is
/// not "stable" because the lease took a while to run out.
const STABLE: Duration = Duration::from_secs(1);
/// Restart-storm damping for hangs: each hang in a row doubles the lease of the service's next
/// process, up to this factor. A machine too loaded for the configured lease then stops
/// killing a live service over and over (each kill costs its stream a restart), and a real
/// hang is still caught, a little later.
const MAX_LEASE_FACTOR: u32 = 4;
/// Beating this many leases without a hang ends a run of hangs (the lease goes back to the
/// configured one).
const LEASE_RECOVERY: u32 = 10;

/// Why the supervisor stopped with an error.
#[derive(Debug, Error)]
pub enum SupervisorError {
    /// Bus or control service setup.
    #[error("bus setup")]
    Bus(#[from] BusError),
    /// Control service setup.
    #[error("control service")]
    Ctl(#[from] CtlError),
    /// The log directory cannot be made or written (checked before anything starts, so the
    /// set never waits for services that could not even open their log).
    #[error("log_dir {path}")]
    LogDir {
        /// The directory.
        path: String,
        /// What failed.
        #[source]
        source: std::io::Error,
    },
    /// A service failed before it was ready during startup; the set was stopped.
    #[error("startup failed: service `{id}` {why}")]
    Startup {
        /// The service.
        id: String,
        /// What happened.
        why: String,
        /// What happened up to then.
        report: Box<Report>,
    },
}

/// Knobs of one run.
#[derive(Debug, Clone, Default)]
pub struct Options {
    /// Overrides the file's domain.
    pub domain: Option<Domain>,
    /// Print a live status line (position, speed, mode, health) on stderr.
    pub status_line: bool,
    /// Set from outside to stop the set (SIGINT/SIGTERM and `ctl stop` also stop it).
    pub stop: Arc<AtomicBool>,
    /// Stop the set once every one of these services has ended (a replay: the navigation
    /// filter has consumed its input; the aligner idles for its hand-over's history until
    /// stopped). Empty: run until stopped or until every service has ended.
    pub until_ended: Vec<String>,
    /// The set's epoch (`LDVNAV_EPOCH_NS`, CLOCK_MONOTONIC [ns]): a caller that places sensor
    /// time 0 itself (a test set, the benchmark joining the drive where it moves). None: the
    /// supervisor's own `LDVNAV_EPOCH_NS`, else now.
    pub epoch_ns: Option<u64>,
    /// Receives a copy of every journal entry as it is made: a caller in the same process
    /// that follows the set (which process exited how) while it runs, not only in the
    /// [`Report`] at the end.
    pub journal: Option<std::sync::mpsc::Sender<Event>>,
}

/// What happened to a service, with the CLOCK_MONOTONIC time it was seen.
#[derive(Debug, Clone, PartialEq)]
pub enum EventKind {
    /// A process was started.
    Spawned {
        /// Its pid.
        pid: u32,
    },
    /// It became ready.
    Ready {
        /// Its pid.
        pid: u32,
    },
    /// Its process ended.
    Exited {
        /// Its pid.
        pid: u32,
        /// "exit code 1", "killed by signal 9 (SIGKILL)", ...
        how: String,
        /// Counted as a failure (restart policy on-failure).
        failure: bool,
    },
    /// No heartbeat within the timeout: killed.
    Hung {
        /// Its pid.
        pid: u32,
    },
    /// SIGTERM was ignored for the grace period: SIGKILL sent.
    Killed {
        /// Its pid.
        pid: u32,
    },
    /// Restarts exhausted (or policy never): left stopped.
    GaveUp {
        /// Why.
        why: String,
    },
    /// Its command was replaced.
    Swapped {
        /// The new command line.
        command: String,
    },
}

/// One journal entry.
#[derive(Debug, Clone, PartialEq)]
pub struct Event {
    /// CLOCK_MONOTONIC [ns].
    pub t_ns: u64,
    /// Service id.
    pub id: String,
    /// What happened.
    pub kind: EventKind,
}

/// The journal of a run.
#[derive(Debug, Clone, Default)]
pub struct Report {
    /// Everything that happened, in order.
    pub events: Vec<Event>,
    /// From the first start to the whole set ready (None: never got there).
    pub startup: Option<Duration>,
    /// What the run did, for the summary `ldvnav up` prints at the end.
    pub summary: Summary,
}

/// A run in figures (the navigation as the supervisor saw it on the bus: a live set only).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Summary {
    /// Wall time from the first start to the stop.
    pub run_time: Duration,
    /// Navigation solutions received.
    pub solutions: u64,
    /// Distance travelled by the navigation solution [m] (sum of the horizontal steps between
    /// the solutions received).
    pub distance_m: f64,
    /// Sensor time of the last solution [s].
    pub last_t_s: Option<f64>,
    /// Restarts of every service (crashes, hangs, `ctl restart`, `ctl swap`).
    pub restarts: u32,
    /// Process failures: crashes, hangs and kills.
    pub failures: u32,
    /// Times a beam was newly excluded by fault detection.
    pub beam_exclusions: u32,
    /// Sensor time at which the drive ended (every producer finished) [s].
    pub drive_ended_t_s: Option<f64>,
    /// The recorder's `--out` (rotated segments are `<stem>-NNNN.mcap` next to it).
    pub recording: Option<String>,
}

/// What the supervisor follows of the navigation (a live set): for the status line, `ctl
/// status` and the summary.
#[derive(Debug, Clone, Default)]
struct NavWatch {
    last: Option<NavSolution>,
    /// Sensor time of the last solution with LDV aiding [ns].
    last_aided_ns: Option<u64>,
    solutions: u64,
    distance_m: f64,
    beam_exclusions: u32,
}

impl NavWatch {
    fn take(&mut self, n: NavSolution) {
        use ldvnav_samples::nav_health as h;
        if let Some(p) = &self.last {
            // Horizontal step on the local sphere: solutions arrive at 200 Hz (a few cm
            // apart), so the flat-Earth step is exact to far below the solution's own error.
            const R_M: f64 = 6_371_000.0;
            let dn = (n.lat_rad - p.lat_rad) * R_M;
            let de = (n.lon_rad - p.lon_rad) * R_M * p.lat_rad.cos();
            let step = dn.hypot(de);
            // A jump (a resumed filter, a restart's re-navigated window) is not travel.
            if step.is_finite() && step < 100.0 && n.t_ns > p.t_ns {
                self.distance_m += step;
            }
            let excl = h::FWD_BEAM_EXCLUDED | h::BWD_BEAM_EXCLUDED;
            if n.health & excl & !p.health != 0 {
                self.beam_exclusions += 1;
            }
        }
        if n.health & h::LDV_AIDING != 0 {
            self.last_aided_ns = Some(n.t_ns);
        }
        self.solutions += 1;
        self.last = Some(n);
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum After {
    Stop,
    Respawn,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    Pending,
    Starting,
    Running,
    Backoff {
        until: Instant,
    },
    Stopping {
        since: Instant,
        killed: bool,
        then: After,
    },
    Stopped,
    /// Exited cleanly on its own (its source ended) and not restarted.
    Finished,
    Failed,
}

struct Proc {
    child: Child,
    pid: u32,
    started: Instant,
    ready_at: Option<Instant>,
    last_beat: Option<Instant>,
    beat_state: u32,
    samples_out: u64,
    lost: u64,
    /// IMU gaps the process met and their total sensor time [s], from its heartbeats.
    imu_gaps: u64,
    imu_gap_s: f64,
    rate_ref: Option<(Instant, u64)>,
    rate_hz: f64,
    /// Killed for missing heartbeats (its exit is then a hang, whatever the status says).
    hung: bool,
    /// The liveness lease of this process: `heartbeat_timeout_ms`, doubled per hang in a row.
    lease: Duration,
    /// Heartbeats with this service's id but another pid (a wrapper that did not exec).
    foreign_pid: Option<u32>,
}

struct Unit {
    spec: usize,
    /// A `swap`ped command line (program, args) replacing the configured one.
    command: Option<Vec<String>>,
    /// The command to go back to if a swap's process never gets ready.
    fallback: Option<Option<Vec<String>>>,
    phase: Phase,
    proc: Option<Proc>,
    restarts: u32,
    failures: u32,
    /// Hangs in a row (restart-storm damping, [`MAX_LEASE_FACTOR`]).
    hangs: u32,
    reply: Option<Pending>,
    /// What the kernel did with the real-time keys in the latest process.
    rt: Option<RtApplied>,
}

/// Runs `set` until stopped. Returns the journal, or why startup failed.
pub fn run(set: &ServiceSet, opts: &Options) -> Result<Report, SupervisorError> {
    let domain = opts.domain.clone().unwrap_or_else(|| set.domain.clone());
    if set.group_access {
        ldvnav_bus::set_group_access(true);
    }
    // Stale state of this domain (dead nodes of a set that crashed, the management segment)
    // goes before anything starts, when no process of the domain is alive. A live supervisor
    // keeps it, and the second is then refused by the control service.
    domain.remove_if_unused();
    if let Some(dir) = set.log_dir_in(&domain) {
        prepare_log_dir(&dir).map_err(|e| SupervisorError::LogDir {
            path: dir.display().to_string(),
            source: e,
        })?;
    }
    let mut s = Supervisor::new(set, opts)?;
    let r = s.main_loop();
    s.stop_all();
    s.follow_nav();
    s.report.summary = s.summary();
    match r {
        Ok(()) => Ok(std::mem::take(&mut s.report)),
        Err((id, mut why)) => {
            if let Some(tail) = log_tail(set, &domain, &id) {
                why.push_str(&format!("; its last output:\n{tail}"));
            }
            Err(SupervisorError::Startup {
                id,
                why,
                report: Box::new(std::mem::take(&mut s.report)),
            })
        }
    }
}

/// Creates the log directory owner-only, or for the group with `group_access` (what a service
/// writes there is the vehicle's track)
/// and checks that a file can be made in it.
fn prepare_log_dir(dir: &std::path::Path) -> std::io::Result<()> {
    use std::os::unix::fs::DirBuilderExt;
    std::fs::DirBuilder::new()
        .recursive(true)
        .mode(ldvnav_bus::access_mode(0o700))
        .create(dir)?;
    // Whatever the umask took off, and whatever mode an older directory had.
    std::fs::set_permissions(
        dir,
        std::os::unix::fs::PermissionsExt::from_mode(ldvnav_bus::access_mode(0o700)),
    )?;
    let probe = dir.join(format!(".ldvnav-probe-{}", std::process::id()));
    std::fs::File::create(&probe)?;
    std::fs::remove_file(&probe)
}

/// The last lines a service wrote to its log file (when the set has a `log_dir`): a startup
/// failure then shows the service's own reason, not only its exit code.
fn log_tail(set: &ServiceSet, domain: &Domain, id: &str) -> Option<String> {
    let text = std::fs::read_to_string(set.log_dir_in(domain)?.join(format!("{id}.log"))).ok()?;
    let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
    let tail = lines[lines.len().saturating_sub(3)..]
        .iter()
        .map(|l| format!("    {}", l.chars().take(300).collect::<String>()))
        .collect::<Vec<_>>()
        .join("\n");
    (!tail.is_empty()).then_some(tail)
}

/// Every service of the catalogue, held open for the set's lifetime.
type HeldServices = (
    Held<Imu>,
    Held<Ldv>,
    Held<Gps>,
    Held<Truth>,
    Held<Align>,
    Held<Nav>,
    Held<FilterStatusTopic>,
);

struct Supervisor<'a> {
    set: &'a ServiceSet,
    opts: &'a Options,
    domain: Domain,
    bus: Bus,
    beats: Sub<HeartbeatTopic>,
    nav: Option<Sub<Nav>>,
    watch: NavWatch,
    /// Services that ended cleanly on their own (a finite source), with the sensor time of
    /// the navigation then [s].
    finished: Vec<(String, Option<f64>)>,
    /// Alignment progress for the status line before navigation starts.
    align: Option<Sub<Align>>,
    last_align: Option<AlignmentSolution>,
    ctl: CtlServer,
    _held: HeldServices,
    units: Vec<Unit>,
    by_id: HashMap<String, usize>,
    epoch_ns: String,
    /// The epoch as Unix time [ns]: `LDVNAV_EPOCH_UNIX_NS`, every recording's time origin.
    epoch_unix_ns: String,
    started: Instant,
    starting_up: bool,
    report: Report,
    last_status: Instant,
}

impl<'a> Supervisor<'a> {
    fn new(set: &'a ServiceSet, opts: &'a Options) -> Result<Self, SupervisorError> {
        let domain = opts.domain.clone().unwrap_or_else(|| set.domain.clone());
        let bus = Bus::open("ldvnav-supervisor", &domain, set.delivery)?;
        let ctl = CtlServer::new(&bus)?;
        let held = (
            Held::new(&bus)?,
            Held::new(&bus)?,
            Held::new(&bus)?,
            Held::new(&bus)?,
            Held::new(&bus)?,
            Held::new(&bus)?,
            Held::new(&bus)?,
        );
        let beats = Sub::new(&bus)?;
        // Only a live set is watched: a lossless (replay) producer would wait for this
        // subscriber, and a status line is for people watching a vehicle anyway.
        // The navigation is followed in a live set for `ctl status` and the summary too.
        let live = set.delivery == Delivery::Live;
        let nav = if live { Some(Sub::new(&bus)?) } else { None };
        let align = if live && opts.status_line {
            Some(Sub::new(&bus)?)
        } else {
            None
        };
        let units = set
            .services
            .iter()
            .enumerate()
            .map(|(i, _)| Unit {
                spec: i,
                command: None,
                fallback: None,
                phase: Phase::Pending,
                proc: None,
                restarts: 0,
                failures: 0,
                hangs: 0,
                reply: None,
                rt: None,
            })
            .collect();
        let by_id = set
            .services
            .iter()
            .enumerate()
            .map(|(i, s)| (s.id.clone(), i))
            .collect();
        // One epoch for the whole set: the caller's, else inherited if the supervisor itself
        // was given one, so every real-time source maps sensor time 0 to the same instant,
        // across restarts too.
        let epoch_ns = match opts.epoch_ns {
            Some(t) => t,
            None => match std::env::var("LDVNAV_EPOCH_NS").map(|v| v.parse::<u64>()) {
                Ok(Ok(t)) => t,
                Ok(Err(e)) => {
                    tracing::warn!(error = %e, "LDVNAV_EPOCH_NS is not a ns count; using now");
                    monotonic_ns()
                }
                Err(_) => monotonic_ns(),
            },
        };
        // The same instant on the calendar, for the recordings' time origin: inherited with an
        // inherited epoch, else read off the two clocks now.
        let epoch_unix_ns = std::env::var("LDVNAV_EPOCH_UNIX_NS")
            .ok()
            .filter(|v| opts.epoch_ns.is_none() && v.parse::<u64>().is_ok())
            .unwrap_or_else(|| {
                // Signed: a caller's epoch may lie ahead (producers that start after it).
                let since = i128::from(monotonic_ns()) - i128::from(epoch_ns);
                let unix = std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map_or(0, |d| d.as_nanos() as i128);
                (unix - since).max(0).to_string()
            });
        let epoch_ns = epoch_ns.to_string();
        Ok(Self {
            set,
            opts,
            domain,
            bus,
            beats,
            nav,
            watch: NavWatch::default(),
            finished: Vec::new(),
            align,
            last_align: None,
            ctl,
            _held: held,
            units,
            by_id,
            epoch_ns,
            epoch_unix_ns,
            started: Instant::now(),
            starting_up: true,
            report: Report::default(),
            last_status: Instant::now(),
        })
    }

    fn log(&mut self, u: usize, kind: EventKind) {
        let id = self.set.services[self.units[u].spec].id.clone();
        match &kind {
            EventKind::Exited { failure: true, .. }
            | EventKind::Hung { .. }
            | EventKind::Killed { .. }
            | EventKind::GaveUp { .. } => tracing::warn!(service = %id, event = ?kind),
            _ => tracing::info!(service = %id, event = ?kind),
        }
        let e = Event {
            t_ns: monotonic_ns(),
            id,
            kind,
        };
        if let Some(j) = &self.opts.journal {
            // A follower that went away only stops following; the set goes on.
            let _ = j.send(e.clone());
        }
        self.report.events.push(e);
    }

    fn stop_wanted(&self) -> bool {
        self.opts.stop.load(Ordering::Relaxed) || self.bus.stop_requested()
    }

    /// Ok when stopped on request; Err((id, why)) when startup failed.
    fn main_loop(&mut self) -> Result<(), (String, String)> {
        let mut waiter = Waiter::new();
        waiter.add(&self.beats);
        loop {
            let now = Instant::now();
            self.drain_beats(now);
            self.reap(now)?;
            self.check_timeouts(now)?;
            self.start_due(now);
            if self.starting_up && self.units.iter().all(|u| matches!(u.phase, Phase::Running)) {
                self.starting_up = false;
                self.report.startup = Some(self.started.elapsed());
                tracing::info!(
                    startup_ms = self.started.elapsed().as_millis() as u64,
                    "set ready"
                );
            }
            self.follow_nav();
            self.serve_ctl(now);
            if self.opts.status_line {
                self.status_line(now);
            }
            if self.stop_wanted() {
                return Ok(());
            }
            if !self.opts.until_ended.is_empty()
                && self.opts.until_ended.iter().all(|id| {
                    self.by_id.get(id).is_some_and(|&i| {
                        matches!(
                            self.units[i].phase,
                            Phase::Stopped | Phase::Finished | Phase::Failed
                        )
                    })
                })
            {
                tracing::info!(services = ?self.opts.until_ended, "ended: stopping the set");
                return Ok(());
            }
            // Everything ended for good (end of input, policy `never`, restarts used up):
            // nothing is left to supervise.
            if !self.starting_up
                && self
                    .units
                    .iter()
                    .all(|u| matches!(u.phase, Phase::Stopped | Phase::Finished | Phase::Failed))
            {
                tracing::info!("every service has ended");
                return Ok(());
            }
            waiter.wait(TICK);
            self.beats.take_events();
        }
    }

    fn drain_beats(&mut self, now: Instant) {
        while let Ok(Some(b)) = self.beats.try_recv() {
            let b = b.value;
            let Some(&u) = self.by_id.get(&b.service_id()) else {
                continue;
            };
            let Some(p) = self.units[u].proc.as_mut() else {
                continue;
            };
            if p.pid != b.pid {
                // Beats of the previous process still in the buffer after a restart, or a
                // wrapper that did not exec the service: never readiness of this process.
                p.foreign_pid = Some(b.pid);
                continue;
            }
            p.last_beat = Some(now);
            p.beat_state = b.state;
            let recovered = p
                .ready_at
                .is_some_and(|r| now - r >= p.lease * LEASE_RECOVERY);
            p.samples_out = b.samples_out;
            p.lost = b.lost;
            p.imu_gaps = b.imu_gaps;
            p.imu_gap_s = b.imu_gap_s;
            match p.rate_ref {
                Some((t, n)) if now - t >= Duration::from_secs(1) => {
                    p.rate_hz = b.samples_out.saturating_sub(n) as f64 / (now - t).as_secs_f64();
                    p.rate_ref = Some((now, b.samples_out));
                }
                None => p.rate_ref = Some((now, b.samples_out)),
                _ => {}
            }
            if recovered {
                self.units[u].hangs = 0;
            }
            let ready = matches!(b.state, service_state::READY | service_state::DEGRADED);
            if ready && self.units[u].phase == Phase::Starting {
                self.became_ready(u, now);
            }
        }
    }

    fn became_ready(&mut self, u: usize, now: Instant) {
        let unit = &mut self.units[u];
        unit.phase = Phase::Running;
        let Some(p) = unit.proc.as_mut() else { return };
        p.ready_at = Some(now);
        let pid = p.pid;
        let line = self.launch(u).command_line();
        if let Some(req) = self.units[u].reply.take() {
            let mut r = CtlResponse::reply(ctl_result::OK, &format!("pid {pid}: {line}"));
            r.pid = pid;
            respond(&req, r);
        }
        self.units[u].fallback = None;
        self.log(u, EventKind::Ready { pid });
    }

    fn launch(&self, u: usize) -> Launch {
        let unit = &self.units[u];
        let spec = &self.set.services[unit.spec];
        let dir = &self.set.config_dir;
        let sub = |s: &str| substitute(s, &self.domain.name, &spec.id, dir);
        let (program, args) = match &unit.command {
            Some(argv) => (
                resolve_binary(&argv[0], dir).unwrap_or_else(|| argv[0].clone().into()),
                argv[1..].iter().map(|a| sub(a)).collect(),
            ),
            None => (
                spec.program.clone(),
                spec.args.iter().map(|a| sub(a)).collect(),
            ),
        };
        let mut env: Vec<(String, String)> =
            spec.env.iter().map(|(k, v)| (k.clone(), sub(v))).collect();
        env.push(("LDVNAV_EPOCH_NS".into(), self.epoch_ns.clone()));
        env.push(("LDVNAV_EPOCH_UNIX_NS".into(), self.epoch_unix_ns.clone()));
        if self.set.group_access {
            env.push(("LDVNAV_GROUP_ACCESS".into(), "1".into()));
        }
        env.push(("LDVNAV_DOMAIN".into(), self.domain.name.clone()));
        env.push(("LDVNAV_SERVICE_ID".into(), spec.id.clone()));
        Launch { program, args, env }
    }

    fn spawn_unit(&mut self, u: usize, now: Instant) {
        let launch = self.launch(u);
        let spec = &self.set.services[self.units[u].spec];
        let lease = spec
            .heartbeat_timeout
            .saturating_mul((1u32 << self.units[u].hangs.min(8)).min(MAX_LEASE_FACTOR));
        let log = self
            .set
            .log_dir_in(&self.domain)
            .map(|d| d.join(format!("{}.log", spec.id)));
        match spawn(&launch, log.as_deref(), &spec.rt) {
            Ok((child, rt)) => {
                let pid = child.id();
                // One warning per refusal, not one per restart: only a change is news.
                if self.units[u].rt.as_ref() != Some(&rt) {
                    for (key, errno) in rt.refused() {
                        tracing::warn!(
                            "service {}: `{key}` refused by the kernel: {}; running without it",
                            spec.id,
                            crate::process::errno_name(errno)
                        );
                    }
                }
                self.units[u].rt = Some(rt);
                self.units[u].proc = Some(Proc {
                    child,
                    pid,
                    started: now,
                    ready_at: None,
                    last_beat: None,
                    beat_state: service_state::STARTING,
                    samples_out: 0,
                    lost: 0,
                    imu_gaps: 0,
                    imu_gap_s: 0.0,
                    rate_ref: None,
                    rate_hz: 0.0,
                    hung: false,
                    lease,
                    foreign_pid: None,
                });
                self.units[u].phase = Phase::Starting;
                self.log(u, EventKind::Spawned { pid });
                if spec.readiness == Readiness::Spawned {
                    self.became_ready(u, now);
                }
            }
            Err(e) => {
                let why = format!("cannot start {}: {e}", launch.program.display());
                self.log(
                    u,
                    EventKind::Exited {
                        pid: 0,
                        how: why.clone(),
                        failure: true,
                    },
                );
                self.after_failure(u, now, why);
            }
        }
    }

    /// Starts what is due: during startup, every pending service whose dependencies are
    /// ready (the barrier); afterwards, services whose backoff has passed.
    fn start_due(&mut self, now: Instant) {
        if self.stop_wanted() {
            return;
        }
        for &i in &self.set.start_order {
            let due = match self.units[i].phase {
                Phase::Pending => self.set.services[i].depends_on.iter().all(|d| {
                    self.by_id
                        .get(d)
                        .is_some_and(|&j| self.units[j].phase == Phase::Running)
                }),
                Phase::Backoff { until } => now >= until,
                _ => false,
            };
            if due {
                self.spawn_unit(i, now);
            }
        }
    }

    fn reap(&mut self, now: Instant) -> Result<(), (String, String)> {
        for u in 0..self.units.len() {
            let Some(p) = self.units[u].proc.as_mut() else {
                continue;
            };
            let status = match p.child.try_wait() {
                Ok(Some(s)) => s,
                Ok(None) => continue,
                Err(e) => {
                    tracing::error!(error = %e, "waitpid");
                    continue;
                }
            };
            let p = self.units[u].proc.take().expect("checked above");
            let pid = p.pid;
            let mut how = describe(status);
            if p.hung {
                how = format!("hung (no heartbeat for {} ms), {how}", p.lease.as_millis());
            }
            let failure = p.hung || !status.success();
            self.log(
                u,
                EventKind::Exited {
                    pid,
                    how: how.clone(),
                    failure,
                },
            );
            // A process that died leaves its node's resources (publisher slots, the
            // heartbeat port); clean them now so the replacement finds free slots.
            if !status.success() {
                self.bus.cleanup_dead_nodes();
            }
            let was_ready = p.ready_at.is_some();
            if let Some(r) = p.ready_at
                && p.last_beat.unwrap_or(r).saturating_duration_since(r) >= STABLE
            {
                self.units[u].failures = 0;
            }
            match self.units[u].phase {
                Phase::Stopping {
                    then: After::Respawn,
                    ..
                } => {
                    self.units[u].restarts += 1;
                    self.spawn_unit(u, now);
                }
                Phase::Stopping {
                    then: After::Stop, ..
                } => self.units[u].phase = Phase::Stopped,
                _ if self.starting_up && !was_ready => {
                    self.units[u].phase = Phase::Failed;
                    let mut why = format!("exited before it was ready: {how}");
                    if let Some(f) = p.foreign_pid {
                        why.push_str(&format!(" (heartbeats came from pid {f}, not {pid})"));
                    }
                    return Err((self.set.services[self.units[u].spec].id.clone(), why));
                }
                _ => {
                    let why = if was_ready {
                        how
                    } else {
                        format!("exited before it was ready: {how}")
                    };
                    let policy = self.set.services[self.units[u].spec].restart;
                    let restart = match policy {
                        RestartPolicy::Never => false,
                        RestartPolicy::OnFailure => failure,
                        RestartPolicy::Always => true,
                    };
                    // Exit 2 is the services' "usage or configuration error": the same
                    // command would fail the same way, so restarting only hides it.
                    if status.code() == Some(EXIT_CONFIG)
                        && !p.hung
                        && self.units[u].fallback.is_some()
                    {
                        // A swapped-in command with a configuration error: the set keeps its
                        // previous producer (after_failure puts it back).
                        self.after_failure(u, now, format!("{why}: a configuration error"));
                    } else if status.code() == Some(EXIT_CONFIG) && !p.hung {
                        self.units[u].phase = Phase::Failed;
                        let why = format!("{why}: a configuration error, not restarted");
                        self.answer_error(u, &why);
                        self.log(u, EventKind::GaveUp { why });
                    } else if restart {
                        self.after_failure(u, now, why);
                    } else if status.success() && was_ready {
                        // Ended on its own: a producer at the end of its scenario or recording.
                        self.units[u].phase = Phase::Finished;
                        self.answer_error(u, &why);
                        let id = self.set.services[self.units[u].spec].id.clone();
                        let t = self.watch.last.map(|n| n.t_ns as f64 * 1e-9);
                        self.finished.push((id, t));
                    } else {
                        self.units[u].phase = Phase::Stopped;
                        self.answer_error(u, &why);
                    }
                }
            }
        }
        Ok(())
    }

    fn answer_error(&mut self, u: usize, why: &str) {
        if let Some(req) = self.units[u].reply.take() {
            let id = &self.set.services[self.units[u].spec].id;
            respond(
                &req,
                CtlResponse::reply(ctl_result::ERROR, &format!("{id}: {why}")),
            );
        }
    }

    /// A failed process: back to the swap's fallback, or a restart after backoff, or give up.
    fn after_failure(&mut self, u: usize, now: Instant, why: String) {
        self.answer_error(u, &why);
        if let Some(prev) = self.units[u].fallback.take() {
            // A swapped-in command that never got ready: the set keeps its old producer.
            self.units[u].command = prev;
            self.units[u].restarts += 1;
            self.spawn_unit(u, now);
            return;
        }
        let spec = &self.set.services[self.units[u].spec];
        let unit = &mut self.units[u];
        if unit.failures >= spec.max_restarts {
            unit.phase = Phase::Failed;
            let why = format!("{} restarts used up; last: {why}", spec.max_restarts);
            self.log(u, EventKind::GaveUp { why });
            return;
        }
        // Exponential backoff: base × 2^(failures in a row), capped.
        let factor = 1u32 << unit.failures.min(16);
        let delay = spec.backoff.saturating_mul(factor).min(spec.backoff_max);
        unit.failures += 1;
        unit.restarts += 1;
        unit.phase = Phase::Backoff { until: now + delay };
    }

    fn check_timeouts(&mut self, now: Instant) -> Result<(), (String, String)> {
        for u in 0..self.units.len() {
            let spec = &self.set.services[self.units[u].spec];
            let phase = self.units[u].phase;
            let Some(p) = self.units[u].proc.as_mut() else {
                continue;
            };
            match phase {
                Phase::Starting if now - p.started > spec.startup_deadline => {
                    let pid = p.pid;
                    let mut why = format!(
                        "not ready within startup_deadline_ms = {}",
                        spec.startup_deadline.as_millis()
                    );
                    match (p.last_beat, p.foreign_pid) {
                        (_, Some(f)) => why.push_str(&format!(
                            " (heartbeats came from pid {f}, not the started pid {pid})"
                        )),
                        (None, None) => why.push_str(" (no heartbeat seen)"),
                        (Some(_), None) => {
                            why.push_str(&format!(" (last heartbeat state {})", p.beat_state))
                        }
                    }
                    signal_group(pid, libc::SIGKILL);
                    let _ = p.child.wait();
                    self.units[u].proc = None;
                    self.log(
                        u,
                        EventKind::Exited {
                            pid,
                            how: why.clone(),
                            failure: true,
                        },
                    );
                    if self.starting_up {
                        self.units[u].phase = Phase::Failed;
                        return Err((spec.id.clone(), why));
                    }
                    self.after_failure(u, now, why);
                }
                Phase::Running
                    if !spec.heartbeat_timeout.is_zero()
                        && !p.hung
                        && p.last_beat.is_some_and(|t| now - t > p.lease) =>
                {
                    // A hung process cannot be trusted to act on SIGTERM: waiting out the
                    // grace period would only lengthen the outage.
                    p.hung = true;
                    let pid = p.pid;
                    signal_group(pid, libc::SIGKILL);
                    self.units[u].hangs += 1;
                    self.log(u, EventKind::Hung { pid });
                }
                Phase::Stopping {
                    since,
                    killed: false,
                    then,
                } if now - since > spec.stop_grace => {
                    let pid = p.pid;
                    signal_group(pid, libc::SIGKILL);
                    self.units[u].phase = Phase::Stopping {
                        since,
                        killed: true,
                        then,
                    };
                    self.log(u, EventKind::Killed { pid });
                }
                _ => {}
            }
        }
        Ok(())
    }

    fn serve_ctl(&mut self, now: Instant) {
        loop {
            let req = match self.ctl.receive() {
                Ok(Some(r)) => r,
                Ok(None) => return,
                Err(e) => {
                    tracing::warn!(
                        error = format!("{:#}", anyhow::Error::from(e)),
                        "control request"
                    );
                    return;
                }
            };
            let cmd = *req.payload();
            match cmd.command {
                ctl_command::STATUS => self.send_status(&req, now),
                ctl_command::STOP => {
                    respond(&req, CtlResponse::reply(ctl_result::OK, "stopping"));
                    self.opts.stop.store(true, Ordering::Relaxed);
                }
                ctl_command::RESTART | ctl_command::SWAP => {
                    if let Err(why) = self.restart_request(req, &cmd, now) {
                        tracing::warn!(%why, "control request refused");
                    }
                }
                other => respond(
                    &req,
                    CtlResponse::reply(ctl_result::ERROR, &format!("unknown command {other}")),
                ),
            }
        }
    }

    /// Starts a restart or swap; the answer follows when the new process is ready.
    fn restart_request(
        &mut self,
        req: Pending,
        cmd: &ldvnav_samples::CtlRequest,
        now: Instant,
    ) -> Result<(), String> {
        let refuse = |req: &Pending, why: String| {
            respond(req, CtlResponse::reply(ctl_result::ERROR, &why));
            Err(why)
        };
        let id = cmd.service_id();
        let Some(&u) = self.by_id.get(&id) else {
            let known: Vec<&str> = self.set.services.iter().map(|s| s.id.as_str()).collect();
            return refuse(
                &req,
                format!("unknown service `{id}` (known: {})", known.join(", ")),
            );
        };
        if self.starting_up {
            return refuse(&req, "the set is still starting".into());
        }
        if self.units[u].reply.is_some() {
            return refuse(
                &req,
                format!("{id}: a restart or swap is already under way"),
            );
        }
        if cmd.command == ctl_command::SWAP {
            let argv = cmd.argv();
            let new = if argv.is_empty() { None } else { Some(argv) };
            if let Some(argv) = &new
                && resolve_binary(&argv[0], &self.set.config_dir).is_none()
            {
                return refuse(
                    &req,
                    format!("{id}: swap: `{}` not found or not executable", argv[0]),
                );
            }
            let prev = std::mem::replace(&mut self.units[u].command, new);
            self.units[u].fallback = Some(prev);
            let command = self.launch(u).command_line();
            self.log(u, EventKind::Swapped { command });
        }
        self.units[u].reply = Some(req);
        self.units[u].failures = 0;
        match self.units[u].proc.as_ref() {
            Some(p) => {
                // Break before make: two producers on one stream at once would interleave
                // two sequences of the same sensor times.
                signal_group(p.pid, libc::SIGTERM);
                self.units[u].phase = Phase::Stopping {
                    since: now,
                    killed: false,
                    then: After::Respawn,
                };
            }
            None => {
                self.units[u].restarts += 1;
                self.spawn_unit(u, now);
            }
        }
        Ok(())
    }

    fn send_status(&self, req: &Pending, now: Instant) {
        let n = self.set.start_order.len() as u32 + u32::from(self.nav.is_some());
        for (k, &u) in self.set.start_order.iter().enumerate() {
            let unit = &self.units[u];
            let mut r = CtlResponse {
                index: k as u32,
                count: n,
                state: state_of(unit),
                restarts: unit.restarts,
                ..CtlResponse::default()
            };
            r.set_service_id(&self.set.services[unit.spec].id);
            // The real-time outcome first: the message is cut at 192 bytes, the command line
            // is the part that may be long.
            let command = self.launch(u).command_line();
            match unit
                .rt
                .as_ref()
                .map(|a| a.summary())
                .filter(|s| !s.is_empty())
            {
                Some(rt) => r.set_message(&format!("{RT_PREFIX}{rt}{RT_SEPARATOR}{command}")),
                None => r.set_message(&command),
            }
            if let Some(p) = &unit.proc {
                r.pid = p.pid;
                r.uptime_ms = p.ready_at.map_or(0, |t| (now - t).as_millis() as u64);
                r.rate_hz = p.rate_hz;
                r.samples_out = p.samples_out;
                r.lost = p.lost;
                r.imu_gaps = p.imu_gaps;
                r.imu_gap_s = p.imu_gap_s;
            }
            respond(req, r);
        }
        if self.nav.is_some() {
            respond(req, self.nav_row(n - 1, n));
        }
    }

    /// Takes the navigation solutions that arrived.
    fn follow_nav(&mut self) {
        if let Some(nav) = &self.nav {
            while let Ok(Some(s)) = nav.try_recv() {
                self.watch.take(s.value);
            }
            nav.take_events();
        }
    }

    /// The drive's end, once every producer has finished: "drive ended at t = 243.1 s".
    fn drive_ended(&self) -> Option<f64> {
        // The acquisition services: those given a `--source` (the sensor producers).
        let producers: Vec<&str> = self
            .set
            .services
            .iter()
            .filter(|s| s.args.iter().any(|a| a == "--source"))
            .map(|s| s.id.as_str())
            .collect();
        if producers.is_empty()
            || !producers
                .iter()
                .all(|p| self.finished.iter().any(|(id, _)| id == p))
        {
            return None;
        }
        self.watch
            .last
            .map(|n| n.t_ns as f64 * 1e-9)
            .or_else(|| {
                self.finished
                    .iter()
                    .filter_map(|(_, t)| *t)
                    .reduce(f64::max)
            })
            .or(Some(0.0))
    }

    /// The run in figures.
    fn summary(&self) -> Summary {
        let failures = self
            .report
            .events
            .iter()
            .filter(|e| {
                matches!(
                    e.kind,
                    EventKind::Exited { failure: true, .. } | EventKind::Hung { .. }
                )
            })
            .count() as u32;
        let recording = self
            .set
            .services
            .iter()
            .zip(&self.units)
            .find_map(|(spec, u)| {
                let args: Vec<String> = match &u.command {
                    Some(argv) => argv.clone(),
                    None => spec.args.clone(),
                };
                let i = args.iter().position(|a| a == "--out")?;
                let is_recorder = args.iter().any(|a| a == "recorder");
                is_recorder.then(|| {
                    substitute(
                        &args[i + 1],
                        &self.domain.name,
                        &spec.id,
                        &self.set.config_dir,
                    )
                })
            });
        Summary {
            run_time: self.started.elapsed(),
            solutions: self.watch.solutions,
            distance_m: self.watch.distance_m,
            last_t_s: self.watch.last.map(|n| n.t_ns as f64 * 1e-9),
            restarts: self.units.iter().map(|u| u.restarts).sum(),
            failures,
            beam_exclusions: self.watch.beam_exclusions,
            drive_ended_t_s: self.drive_ended(),
            recording,
        }
    }

    /// The navigation row of `ctl status` ([`NAV_ROW_ID`]): `key=value` pairs, parsed back by
    /// [`crate::NavStatus::parse`].
    fn nav_row(&self, index: u32, count: u32) -> CtlResponse {
        let mut r = CtlResponse {
            index,
            count,
            ..CtlResponse::default()
        };
        r.set_service_id(NAV_ROW_ID);
        let mut m = String::new();
        if let Some(n) = &self.watch.last {
            let since = self
                .watch
                .last_aided_ns
                .map(|a| format!("{:.3}", n.t_ns.saturating_sub(a) as f64 * 1e-9))
                .unwrap_or_else(|| "-".into());
            let [se, sn, _] = n.pos_std_enu_m;
            let [ve, vn, vu] = n.vel_enu_m_per_s;
            m.push_str(&format!(
                "t_s={:.3} mode={} health={} sigma_m={:.3} since_aiding_s={since} \
                 lat_deg={:.7} lon_deg={:.7} speed_m_s={:.2}",
                n.t_ns as f64 * 1e-9,
                n.mode,
                n.health,
                se.hypot(sn),
                n.lat_rad.to_degrees(),
                n.lon_rad.to_degrees(),
                (ve * ve + vn * vn + vu * vu).sqrt(),
            ));
        }
        if let Some(t) = self.drive_ended() {
            m.push_str(&format!(" ended_t_s={t:.3}"));
        }
        m.push_str(&format!(
            " solutions={} distance_m={:.1}",
            self.watch.solutions, self.watch.distance_m
        ));
        r.set_message(m.trim());
        r
    }

    fn status_line(&mut self, now: Instant) {
        if let Some(align) = &self.align {
            while let Ok(Some(s)) = align.try_recv() {
                self.last_align = Some(s.value);
            }
            align.take_events();
        }
        let tty = std::io::stderr().is_terminal();
        let every = if tty {
            Duration::from_millis(250)
        } else {
            Duration::from_secs(5)
        };
        if now - self.last_status < every {
            return;
        }
        self.last_status = now;
        let ready = self
            .units
            .iter()
            .filter(|u| matches!(state_of(u), supervised_state::READY))
            .count();
        let mut bad: Vec<String> = Vec::new();
        for u in &self.units {
            let st = state_of(u);
            if st != supervised_state::READY {
                bad.push(format!(
                    "{} {}",
                    self.set.services[u.spec].id,
                    supervised_state::name(st)
                ));
            }
        }
        let services = if bad.is_empty() {
            format!("services {ready}/{} ready", self.units.len())
        } else {
            format!(
                "services {ready}/{} ready ({})",
                self.units.len(),
                bad.join(", ")
            )
        };
        let nav = match (&self.watch.last, &self.last_align) {
            (None, Some(a)) => align_summary(a),
            (None, None) => "parked: waiting for the vehicle to move to align".to_string(),
            (n, _) => nav_summary(n.as_ref()),
        };
        let line = match self.drive_ended() {
            Some(t) => format!(
                "drive ended at t = {t:.1} s (the sources finished): navigation no longer aided \
                 | {nav} | {services}"
            ),
            None => format!("{nav} | {services}"),
        };
        let mut err = std::io::stderr().lock();
        if tty {
            let _ = write!(err, "\r\x1b[K{line}");
        } else {
            let _ = writeln!(err, "{line}");
        }
        let _ = err.flush();
    }

    /// Stops every running service, dependents first: SIGTERM, then SIGKILL after its grace.
    fn stop_all(&mut self) {
        let order: Vec<usize> = self.set.start_order.iter().rev().copied().collect();
        for u in order {
            self.answer_error(u, "the set is stopping");
            let Some(mut p) = self.units[u].proc.take() else {
                if !matches!(self.units[u].phase, Phase::Failed | Phase::Finished) {
                    self.units[u].phase = Phase::Stopped;
                }
                continue;
            };
            let grace = self.set.services[self.units[u].spec].stop_grace;
            self.units[u].phase = Phase::Stopping {
                since: Instant::now(),
                killed: false,
                then: After::Stop,
            };
            signal_group(p.pid, libc::SIGTERM);
            let t0 = Instant::now();
            let status = loop {
                match p.child.try_wait() {
                    Ok(Some(s)) => break Some(s),
                    Ok(None) if t0.elapsed() > grace => {
                        signal_group(p.pid, libc::SIGKILL);
                        self.units[u].proc = None;
                        self.log(u, EventKind::Killed { pid: p.pid });
                        break p.child.wait().ok();
                    }
                    Ok(None) => std::thread::sleep(Duration::from_millis(2)),
                    Err(_) => break None,
                }
            };
            let how = status.map_or("gone".into(), describe);
            let failure = !status.is_some_and(|s| s.success());
            self.units[u].phase = Phase::Stopped;
            self.log(
                u,
                EventKind::Exited {
                    pid: p.pid,
                    how,
                    failure,
                },
            );
        }
        if self.opts.status_line && std::io::stderr().is_terminal() {
            eprintln!();
        }
    }
}

fn state_of(u: &Unit) -> u32 {
    match u.phase {
        Phase::Pending => supervised_state::PENDING,
        Phase::Starting => supervised_state::STARTING,
        Phase::Running => match u.proc.as_ref().map(|p| p.beat_state) {
            Some(service_state::DEGRADED) => supervised_state::DEGRADED,
            _ => supervised_state::READY,
        },
        Phase::Backoff { .. } => supervised_state::BACKOFF,
        Phase::Stopping { .. } => supervised_state::STOPPING,
        Phase::Stopped => supervised_state::STOPPED,
        Phase::Finished => supervised_state::FINISHED,
        Phase::Failed => supervised_state::FAILED,
    }
}

/// The alignment's progress before navigation starts.
pub fn align_summary(a: &AlignmentSolution) -> String {
    let t = a.t_ns as f64 * 1e-9;
    match a.phase {
        align_phase::COLLECTING | align_phase::COARSE => format!(
            "t {t:.1} s  aligning in motion: {:.0} s of driving collected",
            (a.t_ns.saturating_sub(a.window_start_ns)) as f64 * 1e-9
        ),
        align_phase::FAILED => format!("t {t:.1} s  alignment window failed: starting over"),
        _ => format!("t {t:.1} s  aligned: handing over to the navigation filter"),
    }
}

/// The name of a [`nav_mode`] value.
pub fn mode_name(mode: u32) -> &'static str {
    match mode {
        nav_mode::UNALIGNED => "unaligned",
        nav_mode::ALIGNING => "aligning",
        nav_mode::PURE_SINS => "pure-sins",
        nav_mode::LDV_1D => "ldv-1d",
        nav_mode::LDV_2D => "ldv-2d",
        nav_mode::LDV_BEAM => "ldv-beam",
        _ => "mode?",
    }
}

/// "t 123.4 s  28.200011°N 112.900032°E  36.2 km/h  ldv-2d  aiding".
pub fn nav_summary(n: Option<&NavSolution>) -> String {
    let Some(n) = n else {
        return "no navigation solution yet".into();
    };
    let [ve, vn, vu] = n.vel_enu_m_per_s;
    let speed = (ve * ve + vn * vn + vu * vu).sqrt() * 3.6;
    let lat = n.lat_rad.to_degrees();
    let lon = n.lon_rad.to_degrees();
    let mode = mode_name(n.mode);
    let flags = [
        (nav_health::LDV_AIDING, "aiding"),
        (nav_health::COASTING, "COASTING"),
        (nav_health::FWD_BEAM_EXCLUDED, "FWD-EXCLUDED"),
        (nav_health::BWD_BEAM_EXCLUDED, "BWD-EXCLUDED"),
        (nav_health::COVARIANCE_REPAIRED, "cov-repaired"),
        (nav_health::INPUT_REJECTED, "input-rejected"),
        (nav_health::RESUMED, "resumed"),
        (nav_health::LDV_RATE_LOW, "LDV-RATE-LOW"),
        (nav_health::INPUT_ENDED, "INPUT-ENDED"),
        (nav_health::GNSS_AIDING, "gnss"),
        (nav_health::IMU_GAP, "IMU-GAP"),
    ];
    let health: Vec<&str> = flags
        .iter()
        .filter(|(b, _)| n.health & b != 0)
        .map(|(_, s)| *s)
        .collect();
    format!(
        "t {:.1} s  {:.6}°{} {:.6}°{}  {speed:.1} km/h  {mode}  {}",
        n.t_ns as f64 * 1e-9,
        lat.abs(),
        if lat >= 0.0 { 'N' } else { 'S' },
        lon.abs(),
        if lon >= 0.0 { 'E' } else { 'W' },
        if health.is_empty() {
            "-".to_string()
        } else {
            health.join(",")
        }
    )
}
