//! `navfilter`: see `ldvnav_service::run_navfilter` (arguments: `navfilter --help`; exit codes in the
//! ldvnav-service documentation).

use clap::Parser;

#[derive(Parser)]
#[command(name = "navfilter", version, about = "ldvnav service navfilter")]
struct Cli {
    #[command(flatten)]
    args: ldvnav_service::ConsumerArgs,
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    ldvnav_service::main_of("navfilter", || ldvnav_service::run_navfilter(cli.args))
}
