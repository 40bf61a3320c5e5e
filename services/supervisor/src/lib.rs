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

pub use config::{ConfigError, ServiceSet};
pub use ctl::{CtlClient, CtlError};
pub use supervisor::{Event, EventKind, Options, Report, SupervisorError, nav_summary, run};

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
            eprintln!("ldvnav up: --domain: {e}");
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
            0
        }
        Err(e @ SupervisorError::Bus(_)) => {
            eprintln!("ldvnav up: {e}");
            EXIT_BUS
        }
        Err(e @ SupervisorError::Ctl(_)) => {
            eprintln!("ldvnav up: {e}");
            EXIT_BUS
        }
        Err(e @ SupervisorError::LogDir { .. }) => {
            eprintln!("ldvnav up: {e}");
            EXIT_CONFIG
        }
        Err(e) => {
            eprintln!("ldvnav up: {e}");
            1
        }
    }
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
    // A domain that does not exist has no supervisor; opening a node would create it.
    if !domain.exists() {
        return Err(CtlError::NoSupervisor(domain.name.clone()));
    }
    let bus = Bus::open(
        &format!("ldvnav-ctl-{}", std::process::id()),
        domain,
        Delivery::Live,
    )?;
    let client = CtlClient::new(bus)?;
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
    let rows = client.call(req, timeout)?;
    Ok(match cmd {
        CtlCommand::Status => status_table(&rows),
        _ => rows.first().map(|r| r.message()).unwrap_or_default(),
    })
}

/// The `ctl status` table.
pub fn status_table(rows: &[CtlResponse]) -> String {
    let mut s = format!(
        "{:<12} {:>8} {:<9} {:>10} {:>8} {:>9} {:>10} {:>6}  command\n",
        "service", "pid", "state", "uptime_s", "restarts", "rate_hz", "samples", "lost"
    );
    for r in rows {
        s.push_str(&format!(
            "{:<12} {:>8} {:<9} {:>10.1} {:>8} {:>9.1} {:>10} {:>6}  {}\n",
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
            r.message()
        ));
    }
    s
}
