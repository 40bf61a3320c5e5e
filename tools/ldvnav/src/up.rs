//! `ldvnav up`: run the vehicle service set under the supervisor until Ctrl-C.

use std::process::ExitCode;

pub use ldvnav_supervisor::UpArgs;

/// The supervisor's exit code as it is (0, 1 failure, 2 configuration, 3 bus): it has already
/// said what went wrong.
pub fn main(a: UpArgs) -> ExitCode {
    ExitCode::from(ldvnav_supervisor::up(&a))
}
