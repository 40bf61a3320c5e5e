//! `ldvnav up`: run the vehicle service set under the supervisor until Ctrl-C.

use std::process::ExitCode;

pub use ldvnav_supervisor::UpArgs;

/// The supervisor's exit code as it is (0, 1 failure, 2 configuration, 3 bus): it has already
/// said what went wrong.
pub fn main(a: UpArgs) -> ExitCode {
    // Ctrl-C / SIGTERM stop the set in reverse order (the supervisor's loop reads the bus's
    // stop flag) instead of killing the supervisor.
    if let Err(e) = ldvnav_bus::install_stop_signals() {
        eprintln!("ldvnav up: cannot install the SIGTERM/SIGINT handlers: {e}");
        return ExitCode::FAILURE;
    }
    ExitCode::from(ldvnav_supervisor::up(&a))
}
