//! `ldv-acq`: see `ldvnav_service::run_ldv_acq` (arguments: `ldv-acq --help`; exit codes in the
//! ldvnav-service documentation).

use clap::Parser;

#[derive(Parser)]
#[command(name = "ldv-acq", version, about = "ldvnav service ldv-acq")]
struct Cli {
    #[command(flatten)]
    args: ldvnav_service::AcqArgs,
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    ldvnav_service::main_of("ldv-acq", || ldvnav_service::run_ldv_acq(cli.args))
}
