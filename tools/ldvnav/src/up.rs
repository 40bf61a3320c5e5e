//! `ldvnav up`: run the vehicle service set under the supervisor until Ctrl-C.

use anyhow::{Result, bail};
pub use ldvnav_supervisor::UpArgs;

pub fn main(a: UpArgs) -> Result<()> {
    match ldvnav_supervisor::up(&a) {
        0 => Ok(()),
        1 => bail!("the service set stopped with an error"),
        // The supervisor already said what went wrong; keep its exit code (2: configuration,
        // 3: bus) rather than the generic failure.
        c => std::process::exit(c.into()),
    }
}
