//! `recorder`: see `ldvnav_service::run_recorder` (arguments: `recorder --help`; exit codes in the
//! ldvnav-service documentation).

use clap::Parser;

#[derive(Parser)]
#[command(name = "recorder", version, about = "ldvnav service recorder")]
struct Cli {
    #[command(flatten)]
    args: ldvnav_service::RecorderArgs,
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    ldvnav_service::main_of("recorder", || ldvnav_service::run_recorder(cli.args))
}
