//! The ldvnav supervisor: runs a service set (see [`config`]) and keeps it running.
//!
//! - Startup in dependency order behind a readiness barrier: a service starts when every
//!   service it depends on has reported READY in its heartbeat; nothing sleeps.
//! - Crash (child exit) and hang (heartbeats stop) are restarted with exponential backoff
//!   according to the service's policy; dead nodes' bus resources are cleaned up before the
//!   replacement starts.
//! - Every catalogue service is held open for the set's lifetime.
//! - `ldvnav ctl` talks to it over iceoryx2 request-response ([`ctl`]): status, restart,
//!   stop, swap.
//! - Stop in reverse start order: SIGTERM, SIGKILL after the service's grace period.

pub mod config;
pub mod ctl;
mod process;
mod supervisor;

use std::path::PathBuf;
use std::time::Duration;

use ldvnav_bus::{Bus, Delivery, Domain};
use ldvnav_samples::{CtlRequest, CtlResponse, ctl_command, supervised_state};

pub use config::{ConfigError, RtOptions, ServiceEntry, ServiceSet, SetFile};
pub use ctl::{CtlClient, CtlError};
pub use process::{RtApplied, RtOutcome, split_rt};
pub use supervisor::{
    Event, EventKind, NAV_ROW_ID, Options, Report, Summary, SupervisorError, mode_name,
    nav_summary, run,
};

/// Exit code of a usage or configuration error (the services' contract).
pub const EXIT_CONFIG: u8 = 2;
/// Exit code of a bus setup error.
pub const EXIT_BUS: u8 = 3;

/// Arguments of `ldvnav up` (and of the stand-alone `supervisor`).
#[derive(Debug, Clone, clap::Args)]
pub struct UpArgs {
    /// Service-set file.
    #[arg(long, default_value = "config/vehicle.toml")]
    pub config: PathBuf,
    /// Only validate the file and name every problem (exit 2 on any).
    #[arg(long)]
    pub check: bool,
    /// Isolation domain (overrides the file's).
    #[arg(long)]
    pub domain: Option<String>,
    /// No live status line.
    #[arg(long)]
    pub quiet: bool,
    /// Stop the set after this much wall time [s] (a bounded run; Ctrl-C stops it sooner).
    #[arg(long)]
    pub duration_s: Option<f64>,
}

/// `ldvnav up`: loads the file; with `--check`, prints what would run and stops there.
/// Returns the process exit code.
pub fn up(a: &UpArgs) -> u8 {
    let (config, check, status_line) = (a.config.as_path(), a.check, !a.quiet);
    let domain = a.domain.as_deref();
    let set = match ServiceSet::load(config) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("ldvnav up: {e}");
            return EXIT_CONFIG;
        }
    };
    let domain = match domain.map(Domain::new).transpose() {
        Ok(d) => d,
        Err(e) => {
            eprintln!("ldvnav up: --domain: {:#}", anyhow::Error::from(e));
            return EXIT_CONFIG;
        }
    };
    if check {
        println!(
            "{}: ok, {} services in domain {:?}; start order:",
            config.display(),
            set.services.len(),
            domain.as_ref().unwrap_or(&set.domain).name
        );
        for &i in &set.start_order {
            let s = &set.services[i];
            println!("  {:<12} {}", s.id, s.program.display());
        }
        if let Some(d) = set.log_dir_in(domain.as_ref().unwrap_or(&set.domain)) {
            println!("log_dir {}", d.display());
        }
        return 0;
    }
    let opts = Options {
        domain,
        status_line,
        ..Options::default()
    };
    if let Some(d) = a.duration_s {
        if !(d.is_finite() && d > 0.0) {
            eprintln!("ldvnav up: --duration-s {d}: must be a positive number of seconds");
            return EXIT_CONFIG;
        }
        let stop = opts.stop.clone();
        std::thread::spawn(move || {
            std::thread::sleep(Duration::from_secs_f64(d));
            stop.store(true, std::sync::atomic::Ordering::Relaxed);
        });
    }
    let effective = opts.domain.clone().unwrap_or_else(|| set.domain.clone());
    let r = run(&set, &opts);
    // A clean stop (or a failed start) leaves nothing of the domain behind, once no process of
    // it is left (a monitor or `ldvnav record` still attached keeps it).
    effective.remove_if_unused();
    match r {
        Ok(r) => {
            if let Some(t) = r.startup {
                tracing::info!(startup_ms = t.as_millis() as u64, "stopped");
            }
            eprintln!("{}", summary_text(&r.summary));
            0
        }
        Err(e @ SupervisorError::Bus(_)) => {
            eprintln!("ldvnav up: {:#}", anyhow::Error::from(e));
            EXIT_BUS
        }
        Err(e @ SupervisorError::Ctl(_)) => {
            eprintln!("ldvnav up: {:#}", anyhow::Error::from(e));
            EXIT_BUS
        }
        Err(e @ SupervisorError::LogDir { .. }) => {
            eprintln!("ldvnav up: {:#}", anyhow::Error::from(e));
            EXIT_CONFIG
        }
        Err(e) => {
            eprintln!("ldvnav up: {:#}", anyhow::Error::from(e));
            1
        }
    }
}

/// What `ldvnav up` prints when the set has stopped.
pub fn summary_text(s: &Summary) -> String {
    let mut out = format!(
        "ldvnav up: ran {}; drove {:.2} km; {} navigation solutions{}",
        hms(s.run_time.as_secs_f64()),
        s.distance_m * 1e-3,
        s.solutions,
        s.last_t_s
            .map(|t| format!(" (last at sensor time {t:.1} s)"))
            .unwrap_or_default()
    );
    if let Some(t) = s.drive_ended_t_s {
        out.push_str(&format!("; the drive ended at t = {t:.1} s"));
    }
    out.push_str(&format!(
        "\n  faults seen: {} process failures (crashes, hangs), {} beam exclusions; restarts: {}",
        s.failures, s.beam_exclusions, s.restarts
    ));
    if let Some(r) = &s.recording {
        out.push_str(&format!(
            "\n  recording: {r} (rotated segments: {}-NNNN.mcap next to it)",
            r.strip_suffix(".mcap").unwrap_or(r)
        ));
    }
    out
}

fn hms(secs: f64) -> String {
    let s = secs.max(0.0).round() as u64;
    format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}

/// The navigation as `ctl status` reports it (the row [`NAV_ROW_ID`] of the answer).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct NavStatus {
    /// Sensor time of the latest solution [s].
    pub t_s: Option<f64>,
    /// Aiding mode (`ldv-beam`, `ldv-2d`, `ldv-1d`, `pure-sins`, …).
    pub mode: Option<String>,
    /// `aiding`, `coasting`, `ended`, `unaided` or `aligning` (docs/status.md).
    pub aiding: String,
    /// Flags (docs/status.md).
    pub flags: Vec<String>,
    /// Horizontal position 1σ [m].
    pub position_sigma_m: Option<f64>,
    /// Sensor time since the last LDV-aided solution [s].
    pub since_aiding_s: Option<f64>,
    /// Latest latitude [deg].
    pub lat_deg: Option<f64>,
    /// Latest longitude [deg].
    pub lon_deg: Option<f64>,
    /// Latest speed [km/h].
    pub speed_km_h: Option<f64>,
    /// Sensor time at which the drive ended (every producer finished) [s].
    pub drive_ended_t_s: Option<f64>,
    /// Solutions the supervisor received.
    pub solutions: u64,
    /// Distance travelled by the solution [m].
    pub distance_m: f64,
}

/// The flag names of `nav_health` bits, in the order they are listed.
pub const HEALTH_FLAGS: [(u32, &str); 10] = [
    (
        ldvnav_samples::nav_health::FWD_BEAM_EXCLUDED,
        "fwd-beam-excluded",
    ),
    (
        ldvnav_samples::nav_health::BWD_BEAM_EXCLUDED,
        "bwd-beam-excluded",
    ),
    (ldvnav_samples::nav_health::COASTING, "coasting"),
    (ldvnav_samples::nav_health::LDV_RATE_LOW, "ldv-rate-low"),
    (ldvnav_samples::nav_health::RESUMED, "resumed"),
    (ldvnav_samples::nav_health::INPUT_REJECTED, "input-rejected"),
    (
        ldvnav_samples::nav_health::COVARIANCE_REPAIRED,
        "covariance-repaired",
    ),
    (ldvnav_samples::nav_health::INPUT_ENDED, "input-ended"),
    (ldvnav_samples::nav_health::GNSS_AIDING, "gnss-aiding"),
    (ldvnav_samples::nav_health::IMU_GAP, "imu-gap"),
];

impl NavStatus {
    /// From the navigation row's message and the service rows (whose states and lost-sample
    /// counts give the `degraded` and `gaps` flags).
    pub fn parse(message: &str, services: &[CtlResponse]) -> Self {
        use ldvnav_samples::{nav_health, nav_mode};
        let kv: std::collections::HashMap<&str, &str> = message
            .split_whitespace()
            .filter_map(|p| p.split_once('='))
            .collect();
        let num = |k: &str| kv.get(k).and_then(|v| v.parse::<f64>().ok());
        let health = kv.get("health").and_then(|v| v.parse::<u32>().ok());
        let mode = kv.get("mode").and_then(|v| v.parse::<u32>().ok());
        let mut flags: Vec<String> = HEALTH_FLAGS
            .iter()
            .filter(|(b, _)| health.is_some_and(|h| h & b != 0))
            .map(|(_, n)| n.to_string())
            .collect();
        if services.iter().any(|r| r.lost > 0) {
            flags.push("gaps".into());
        }
        if services
            .iter()
            .any(|r| r.state == supervised_state::DEGRADED)
        {
            flags.push("degraded".into());
        }
        let aiding = match (health, mode) {
            (None, _) => "aligning",
            (Some(h), _) if h & nav_health::INPUT_ENDED != 0 => "ended",
            (Some(_), Some(nav_mode::PURE_SINS)) => "unaided",
            // Inside an IMU gap: LDV dead reckoning at the held attitude, neither aided nor
            // coasting SINS.
            (Some(h), _)
                if h & nav_health::IMU_GAP != 0
                    && h & (nav_health::LDV_AIDING | nav_health::COASTING) == 0 =>
            {
                "imu-gap"
            }
            (Some(h), _) if h & nav_health::LDV_AIDING != 0 => "aiding",
            (Some(_), _) => "coasting",
        };
        let ended = num("ended_t_s");
        Self {
            t_s: num("t_s"),
            mode: mode.map(|m| mode_name(m).to_string()),
            aiding: if ended.is_some() { "ended" } else { aiding }.into(),
            flags,
            position_sigma_m: num("sigma_m"),
            since_aiding_s: num("since_aiding_s"),
            lat_deg: num("lat_deg"),
            lon_deg: num("lon_deg"),
            speed_km_h: num("speed_m_s").map(|v| v * 3.6),
            drive_ended_t_s: ended,
            solutions: num("solutions").unwrap_or(0.0) as u64,
            distance_m: num("distance_m").unwrap_or(0.0),
        }
    }
}

/// `ctl status --json`: the answer as one JSON object (fields in docs/status.md).
pub fn status_json(domain: &str, rows: &[CtlResponse]) -> String {
    let (nav, services): (Vec<&CtlResponse>, Vec<&CtlResponse>) =
        rows.iter().partition(|r| r.service_id() == NAV_ROW_ID);
    let service_rows: Vec<CtlResponse> = services.iter().map(|r| **r).collect();
    let services: Vec<serde_json::Value> = services
        .iter()
        .map(|r| {
            serde_json::json!({
                "id": r.service_id(),
                "state": supervised_state::name(r.state),
                "pid": (r.pid != 0).then_some(r.pid),
                "uptime_s": r.uptime_ms as f64 * 1e-3,
                "restarts": r.restarts,
                "rate_hz": r.rate_hz,
                "samples": r.samples_out,
                "lost": r.lost,
                "imu_gaps": r.imu_gaps,
                "imu_gap_s": r.imu_gap_s,
                "rt": split_rt(&r.message()).0,
                "command": split_rt(&r.message()).1,
            })
        })
        .collect();
    let navigation = nav
        .first()
        .map(|r| NavStatus::parse(&r.message(), &service_rows));
    serde_json::json!({
        "schema": 1,
        "domain": domain,
        "services": services,
        "navigation": navigation,
    })
    .to_string()
}

/// One `ldvnav ctl` command.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CtlCommand {
    /// Service table.
    Status,
    /// Restart a service.
    Restart(String),
    /// Stop the set.
    Stop,
    /// Replace a service's process (empty: back to the configured command).
    Swap(String, Vec<String>),
}

/// Sends `cmd` to the supervisor of `domain` and returns what to print.
pub fn ctl(domain: &Domain, cmd: &CtlCommand, timeout: Duration) -> Result<String, CtlError> {
    ctl_as(domain, cmd, timeout, false)
}

/// As [`ctl`]; `json` prints a status answer as JSON ([`status_json`]).
pub fn ctl_as(
    domain: &Domain,
    cmd: &CtlCommand,
    timeout: Duration,
    json: bool,
) -> Result<String, CtlError> {
    let (code, service, argv): (u32, &str, &[String]) = match cmd {
        CtlCommand::Status => (ctl_command::STATUS, "", &[]),
        CtlCommand::Restart(s) => (ctl_command::RESTART, s, &[]),
        CtlCommand::Stop => (ctl_command::STOP, "", &[]),
        CtlCommand::Swap(s, a) => (ctl_command::SWAP, s, a),
    };
    let req = CtlRequest::new(code, service, argv).ok_or_else(|| {
        CtlError::Refused(format!(
            "command line too long for the control request ({} bytes at most) or contains NUL",
            ldvnav_samples::CTL_ARGV_BYTES
        ))
    })?;
    let rows = call(domain, req, timeout)?;
    Ok(match cmd {
        CtlCommand::Status if json => status_json(&domain.name, &rows),
        CtlCommand::Status => status_table(&rows),
        _ => rows.first().map(|r| r.message()).unwrap_or_default(),
    })
}

/// The rows of a STATUS answer (services in start order, then the navigation row
/// [`NAV_ROW_ID`] of a live set): what `ctl status` prints, for a caller that reads the pids
/// and states itself.
pub fn status_rows(domain: &Domain, timeout: Duration) -> Result<Vec<CtlResponse>, CtlError> {
    let req = CtlRequest::new(ctl_command::STATUS, "", &[])
        .ok_or_else(|| CtlError::Refused("an empty status request did not fit".into()))?;
    call(domain, req, timeout)
}

fn call(domain: &Domain, req: CtlRequest, timeout: Duration) -> Result<Vec<CtlResponse>, CtlError> {
    // A domain that does not exist has no supervisor; opening a node would create it.
    if !domain.exists() {
        return Err(CtlError::NoSupervisor(domain.name.clone()));
    }
    let bus = Bus::open(
        &format!("ldvnav-ctl-{}", std::process::id()),
        domain,
        Delivery::Live,
    )?;
    CtlClient::new(bus)?.call(req, timeout)
}

/// A set run by the supervisor on a thread of this process (`ldvnav run --services`, the
/// benchmark, the tests): the same [`run`] as `ldvnav up`. Dropped, it stops the set (every
/// service in reverse order) and waits for it, so a caller that fails half-way leaves no
/// process behind; its services also get SIGTERM if this process dies (the parent-death
/// signal follows the supervisor's thread, which ends only after the set has stopped).
pub struct Background {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<Result<Report, SupervisorError>>>,
}

impl Background {
    /// Starts `set` with `opts` (whose `stop` flag this handle sets).
    pub fn start(set: ServiceSet, opts: Options) -> Self {
        let stop = opts.stop.clone();
        let thread = std::thread::spawn(move || run(&set, &opts));
        Self {
            stop,
            thread: Some(thread),
        }
    }

    /// True once the supervisor has returned (the set ended, or its start failed).
    pub fn is_finished(&self) -> bool {
        self.thread.as_ref().is_none_or(|t| t.is_finished())
    }

    /// Stops the set and returns the supervisor's journal (a panic of its thread goes on
    /// here).
    pub fn stop(mut self) -> Result<Report, SupervisorError> {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        let t = self.thread.take().expect("joined only here or on drop");
        t.join().unwrap_or_else(|p| std::panic::resume_unwind(p))
    }
}

impl Drop for Background {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The `ctl status` table: one line per service, the command lines after the table (whole,
/// not cut to a column), then the navigation.
pub fn status_table(rows: &[CtlResponse]) -> String {
    let (nav, rows): (Vec<&CtlResponse>, Vec<&CtlResponse>) =
        rows.iter().partition(|r| r.service_id() == NAV_ROW_ID);
    let service_rows: Vec<CtlResponse> = rows.iter().map(|r| **r).collect();
    let mut s = format!(
        "{:<12} {:>8} {:<9} {:>10} {:>8} {:>9} {:>10} {:>6} {:>8} {:>9}\n",
        "service",
        "pid",
        "state",
        "uptime_s",
        "restarts",
        "rate_hz",
        "samples",
        "lost",
        "imu_gaps",
        "imu_gap_s"
    );
    for r in &rows {
        s.push_str(&format!(
            "{:<12} {:>8} {:<9} {:>10.1} {:>8} {:>9.1} {:>10} {:>6} {:>8} {:>9.2}\n",
            r.service_id(),
            if r.pid == 0 {
                "-".to_string()
            } else {
                r.pid.to_string()
            },
            supervised_state::name(r.state),
            r.uptime_ms as f64 * 1e-3,
            r.restarts,
            r.rate_hz,
            r.samples_out,
            r.lost,
            r.imu_gaps,
            r.imu_gap_s,
        ));
    }
    s.push_str("\ncommands:\n");
    for r in &rows {
        s.push_str(&format!(
            "  {:<12} {}\n",
            r.service_id(),
            split_rt(&r.message()).1
        ));
    }
    let messages: Vec<(String, String)> =
        rows.iter().map(|r| (r.service_id(), r.message())).collect();
    let rt: Vec<(&str, &str)> = messages
        .iter()
        .filter_map(|(id, m)| Some((id.as_str(), split_rt(m).0?)))
        .collect();
    if !rt.is_empty() {
        s.push_str("\nreal-time (set file's keys: applied or refused by the kernel):\n");
        for (id, r) in rt {
            s.push_str(&format!("  {id:<12} {r}\n"));
        }
    }
    if let Some(n) = nav.first() {
        let n = NavStatus::parse(&n.message(), &service_rows);
        let opt =
            |v: Option<f64>, digits: usize| v.map_or("-".to_string(), |v| format!("{v:.digits$}"));
        s.push_str(&format!(
            "\nnavigation: mode {}, {}{}\n  t {} s  position sigma {} m  since aiding {} s  \
             {} km/h  flags {}\n  {} solutions, {:.2} km travelled\n",
            n.mode.as_deref().unwrap_or("-"),
            n.aiding,
            n.drive_ended_t_s
                .map(|t| format!(" (drive ended at t = {t:.1} s)"))
                .unwrap_or_default(),
            opt(n.t_s, 1),
            opt(n.position_sigma_m, 2),
            opt(n.since_aiding_s, 2),
            opt(n.speed_km_h, 1),
            if n.flags.is_empty() {
                "-".to_string()
            } else {
                n.flags.join(",")
            },
            n.solutions,
            n.distance_m * 1e-3,
        ));
    }
    s
}
