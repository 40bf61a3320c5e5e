//! `imu-acq`: see `ldvnav_service::run_imu_acq` (arguments: `imu-acq --help`; exit codes in the
//! ldvnav-service documentation).

use clap::Parser;

#[derive(Parser)]
#[command(name = "imu-acq", version, about = "ldvnav service imu-acq")]
struct Cli {
    #[command(flatten)]
    args: ldvnav_service::AcqArgs,
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    ldvnav_service::main_of("imu-acq", || ldvnav_service::run_imu_acq(cli.args))
}
