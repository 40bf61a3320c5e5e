//! `supervisor`: the stand-alone binary of `ldvnav up`.

use std::process::ExitCode;

use clap::Parser;
use ldvnav_supervisor::UpArgs;

/// Runs an ldvnav service set until Ctrl-C / SIGTERM.
#[derive(Parser)]
#[command(name = "supervisor", version)]
struct Args {
    #[command(flatten)]
    up: UpArgs,
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()),
        )
        .with_writer(std::io::stderr)
        // A service's stderr is its log file under the supervisor: colour codes only on a
        // terminal.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    let args = Args::parse();
    // Ctrl-C / SIGTERM stop the set in reverse order (the supervisor's loop reads the bus's
    // stop flag) instead of killing the supervisor.
    if let Err(e) = ldvnav_bus::install_stop_signals() {
        eprintln!("supervisor: cannot install the SIGTERM/SIGINT handlers: {e}");
        return ExitCode::FAILURE;
    }
    ExitCode::from(ldvnav_supervisor::up(&args.up))
}
