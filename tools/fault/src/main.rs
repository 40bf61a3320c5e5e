//! `ldvnav-fault`: a fault-injecting IMU or LDV producer (see the library).

use std::process::ExitCode;

use clap::Parser;
use ldvnav_fault::{Exit, FaultArgs, run};

fn main() -> ExitCode {
    let args = FaultArgs::parse();
    let r = run(&args);
    match &r {
        Exit::Done => {}
        Exit::Config(e) | Exit::Bus(e) | Exit::Runtime(e) => eprintln!("ldvnav-fault: {e:#}"),
    }
    ExitCode::from(r.code())
}
