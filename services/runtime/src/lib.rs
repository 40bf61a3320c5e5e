//! The ldvnav service processes' shared part. Each service binary (`services/<name>`) and
//! `ldvnav service <name>` call one of the `run_*` functions here (imu-acq, ldv-acq, gps-acq,
//! align, navfilter, recorder); the maths they run is
//! `ldvnav-fusion`, the same code the offline runner uses.
//!
//! Exit codes of every service:
//!
//! | code | meaning |
//! |---|---|
//! | 0 | stopped by SIGTERM/SIGINT, or the input ended (replay) |
//! | 1 | runtime error (bus failure while running) |
//! | 2 | usage or configuration error (bad argument, unreadable file, unknown key) |
//! | 3 | bus setup failed (node or service could not be opened) |

mod acq;
mod args;
mod consumer;
mod device;
mod out_queue;
mod recorder;
mod snapshot;
mod source;

use std::process::ExitCode;

pub use acq::{AcqArgs, run_gps_acq, run_imu_acq, run_ldv_acq};
pub use args::{BusArgs, NavArgs, SpeedArg};
pub use consumer::{ConsumerArgs, WakeArg, run_align, run_navfilter};
pub use device::{DeviceArgs, DeviceFormat, DeviceStats, ParityArg, TransportKind};
pub use recorder::{RecorderArgs, run_recorder};
pub use source::{Acquired, Source, SourceArgs, SourceKind};

/// Exit codes (see the crate documentation).
pub mod exit {
    /// Stopped or input ended.
    pub const OK: u8 = 0;
    /// Runtime error.
    pub const RUNTIME: u8 = 1;
    /// Usage or configuration error.
    pub const CONFIG: u8 = 2;
    /// Bus setup error.
    pub const BUS: u8 = 3;
}

/// A service failure with its exit code.
#[derive(Debug)]
pub struct Failure {
    /// One of [`exit`].
    pub code: u8,
    /// What went wrong.
    pub error: anyhow::Error,
}

impl Failure {
    /// A usage or configuration error ([`exit::CONFIG`]).
    pub fn config(e: impl Into<anyhow::Error>) -> Self {
        Self {
            code: exit::CONFIG,
            error: e.into(),
        }
    }
    /// A bus setup error ([`exit::BUS`]).
    pub fn bus(e: impl Into<anyhow::Error>) -> Self {
        Self {
            code: exit::BUS,
            error: e.into(),
        }
    }
    /// A failure while running ([`exit::RUNTIME`]).
    pub fn runtime(e: impl Into<anyhow::Error>) -> Self {
        Self {
            code: exit::RUNTIME,
            error: e.into(),
        }
    }
}

/// [`Failure`]'s constructors as functions, for the `map_err(...)` of a service's set-up outside
/// this crate (the bridge, the viz): one mapping of an error kind to its exit code.
pub mod failure {
    use super::Failure;

    /// [`Failure::config`].
    pub fn config(e: impl Into<anyhow::Error>) -> Failure {
        Failure::config(e)
    }
    /// [`Failure::bus`].
    pub fn bus(e: impl Into<anyhow::Error>) -> Failure {
        Failure::bus(e)
    }
    /// [`Failure::runtime`].
    pub fn runtime(e: impl Into<anyhow::Error>) -> Failure {
        Failure::runtime(e)
    }
}

/// Runs a service body, printing a failure as `<service>: error: …` and mapping it to its
/// exit code.
pub fn main_of(service: &str, body: impl FnOnce() -> Result<(), Failure>) -> ExitCode {
    // Exit code 0 on SIGTERM/SIGINT (the table above) needs the graceful stop: the signals set
    // the bus's stop flag, which every loop checks.
    if let Err(e) = ldvnav_bus::install_stop_signals() {
        tracing::error!("{service}: error: cannot install the SIGTERM/SIGINT handlers: {e}");
        return ExitCode::from(exit::RUNTIME);
    }
    match body() {
        Ok(()) => ExitCode::from(exit::OK),
        Err(f) => {
            tracing::error!("{service}: error: {:#}", f.error);
            ExitCode::from(f.code)
        }
    }
}
