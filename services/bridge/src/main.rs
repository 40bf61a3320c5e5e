//! `ldvnav-bridge`: the ldvnav set over Zenoh (docs/bridge.md).
//!
//! - `ldvnav-bridge service …`: the `bridge` service of a set (a `[[service]]` with
//!   `binary = "ldvnav-bridge"`), iceoryx2 topics to and from `ldvnav/<vehicle>/<topic>`.
//! - `ldvnav-bridge record …`: the fleet recorder, one MCAP per vehicle (`ldvnav record
//!   --zenoh` runs it).
//!
//! A binary of its own so that the `ldvnav` CLI does not link Zenoh (its build time).
//! Exit codes as every service's: 0 stopped, 1 runtime error, 2 configuration, 3 bus setup.

mod flow;
mod record;
mod service;
mod topics;
mod wire;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "ldvnav-bridge",
    version,
    about = "ldvnav streams over Zenoh: the set's bridge service and the fleet recorder"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The bridge service: chosen iceoryx2 topics to and from Zenoh keys
    /// `ldvnav/<vehicle>/<topic>`.
    Service(service::BridgeArgs),
    /// Record every vehicle's bridged streams, one MCAP file per vehicle.
    Record(record::RecordArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // The service runtime logs through tracing: its lines (the error that ends the service
    // among them) at info, as the bare message, the form every service's log has; the rest
    // (Zenoh's own) at warn. `RUST_LOG` overrides. Colour codes only on a terminal.
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| "warn,ldvnav_service=info".into());
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .without_time()
        .with_level(false)
        .with_target(false)
        .init();
    match cli.command {
        Command::Service(a) => ldvnav_service::main_of("bridge", || service::run(a)),
        Command::Record(a) => ldvnav_service::main_of("ldvnav-bridge record", || record::run(a)),
    }
}
