//! `align`: see `ldvnav_service::run_align` (arguments: `align --help`; exit codes in the
//! ldvnav-service documentation).

use clap::Parser;

#[derive(Parser)]
#[command(name = "align", version, about = "ldvnav service align")]
struct Cli {
    #[command(flatten)]
    args: ldvnav_service::ConsumerArgs,
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    ldvnav_service::main_of("align", || ldvnav_service::run_align(cli.args))
}
