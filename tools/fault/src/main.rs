//! `ldvnav-fault`: a fault-injecting IMU or LDV producer (see the library).

use std::process::ExitCode;

use clap::Parser;
use ldvnav_fault::{Exit, FaultArgs, install_signals, run};

fn main() -> ExitCode {
    let args = FaultArgs::parse();
    if let Err(e) = install_signals(&args) {
        eprintln!("ldvnav-fault: cannot install the SIGTERM/SIGINT handlers: {e}");
        return ExitCode::FAILURE;
    }
    let r = run(&args);
    match &r {
        Exit::Done => {}
        Exit::Config(e) | Exit::Bus(e) | Exit::Runtime(e) => eprintln!("ldvnav-fault: {e:#}"),
    }
    ExitCode::from(r.code())
}
