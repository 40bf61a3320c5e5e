//! `ldvnav ctl`: talk to a running supervisor over its iceoryx2 control service.

use std::time::Duration;

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use ldvnav_bus::Domain;
use ldvnav_supervisor::CtlCommand;

/// Arguments of `ldvnav ctl`.
#[derive(Args)]
pub struct CtlArgs {
    /// Isolation domain of the set [default: $LDVNAV_DOMAIN, else `vehicle`].
    #[arg(long, global = true)]
    domain: Option<String>,
    /// Give up waiting for the answer after this long (restart and swap wait until the new
    /// process is ready).
    #[arg(long, global = true, default_value_t = 30_000)]
    timeout_ms: u64,
    #[command(subcommand)]
    command: CtlSub,
}

#[derive(Subcommand)]
enum CtlSub {
    /// Service table (state, pid, uptime, restarts, rate, lost samples), the command lines
    /// and the navigation (mode, aiding, flags, position σ); fields in docs/status.md.
    Status {
        /// One JSON object instead of the table (stable fields, docs/status.md).
        #[arg(long)]
        json: bool,
    },
    /// Restart one service.
    Restart {
        /// Service id.
        service: String,
    },
    /// Stop the whole set (reverse dependency order).
    Stop,
    /// Replace a service's process with another command on the same streams (no command:
    /// back to the configured one).
    Swap {
        /// Service id.
        service: String,
        /// The command and its arguments, after `--`.
        #[arg(last = true)]
        command: Vec<String>,
    },
}

pub fn main(a: CtlArgs) -> Result<()> {
    let name = a
        .domain
        .or_else(|| std::env::var("LDVNAV_DOMAIN").ok())
        .unwrap_or_else(|| "vehicle".into());
    let domain = Domain::new(&name).context("--domain")?;
    let json = matches!(a.command, CtlSub::Status { json: true });
    let cmd = match a.command {
        CtlSub::Status { .. } => CtlCommand::Status,
        CtlSub::Restart { service } => CtlCommand::Restart(service),
        CtlSub::Stop => CtlCommand::Stop,
        CtlSub::Swap { service, command } => CtlCommand::Swap(service, command),
    };
    let out = ldvnav_supervisor::ctl_as(&domain, &cmd, Duration::from_millis(a.timeout_ms), json)?;
    println!("{}", out.trim_end());
    Ok(())
}
