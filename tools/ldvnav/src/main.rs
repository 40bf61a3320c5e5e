//! `ldvnav`: the command line of the ldvnav navigation system (see docs/cli.md and
//! README.md). Each subcommand is a thin wrapper over the library crates.

mod bench;
mod bench_devices;
mod bench_e2e;
mod calibrate;
mod common;
mod ctl;
mod emulate;
mod evaluate;
mod export;
mod import;
mod replica;
mod replica_beam;
mod replica_keep;
mod run;
mod services;
mod sim;
mod study;
mod study_gnss;
mod up;
mod write_thread;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "ldvnav",
    version,
    about = "SINS / 2-D laser Doppler velocimeter integrated navigation"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// `ldvnav study …`.
#[derive(Subcommand)]
enum StudyCommand {
    /// The in-motion alignment (eq 8–24) at the window end: heading and tilt error
    /// distributions and the reported σ's consistency (NEES).
    Align(study::StudyArgs),
    /// Modes gnss-ins and ldv-gnss over generated drives of the issue 20 peer's class (with
    /// and without GNSS outages): horizontal RMS / max and per-outage maxima, median and worst.
    Gnss(study_gnss::GnssStudyArgs),
}

#[derive(Subcommand)]
enum Command {
    /// Simulate truth, IMU, LDV and GPS for a scenario into an MCAP file.
    Sim(sim::SimArgs),
    /// LDV scale factor (eq 28) and IMU mounting heading (eq 29) from a calibration run.
    Calibrate(calibrate::CalibrateArgs),
    /// Align and navigate a recording in one process (the same code the services run).
    Run(run::RunArgs),
    /// Horizontal and attitude errors of a navigation output against truth and GPS.
    Eval(evaluate::EvalArgs),
    /// The whole paper study: calibration, drives for several noise seeds, every mode, table and figures.
    Replica(replica::ReplicaArgs),
    /// Studies over many generated routes, start headings, latitudes and vehicles.
    #[command(subcommand)]
    Study(StudyCommand),
    /// Transport and pipeline benchmarks (tables for BENCHMARKS.md).
    Bench(bench::BenchArgs),
    /// A peer process of `ldvnav bench` (internal).
    #[command(hide = true)]
    BenchPeer(bench::PeerArgs),
    /// A fault-injecting IMU or LDV producer (what `ldvnav ctl swap` puts in place of an
    /// acquisition service; same as the `ldvnav-fault` binary).
    Fault(ldvnav_fault::FaultArgs),
    /// Attach a recorder to a running set (every stream into MCAP; SIGINT/SIGTERM finishes the
    /// file), or with `--zenoh` record a fleet's vehicles from Zenoh, one MCAP per vehicle.
    Record(RecordArgs),
    /// Run one service process of the set (the same code as the stand-alone service binaries).
    #[command(subcommand)]
    Service(services::ServiceCommand),
    /// Import an outside data set (KF-GINS IMU text, or the ldvnav CSV) into an MCAP file.
    Import(import::ImportArgs),
    /// Run the vehicle service set under the supervisor until Ctrl-C (the main job).
    Up(up::UpArgs),
    /// Talk to a running supervisor: status, restart, stop, swap.
    Ctl(ctl::CtlArgs),
    /// Export a navigation output to an outside format (KF-GINS navigation result text).
    Export(export::ExportArgs),
    /// Play the simulator or a recording as IMU or LDV-counter device frames over UDP or a
    /// pseudo-terminal, with a device clock and byte faults (docs/devices.md).
    Emulate(emulate::EmulateArgs),
}

/// `ldvnav record`.
#[derive(clap::Args)]
struct RecordArgs {
    #[command(flatten)]
    rec: ldvnav_service::RecorderArgs,
    /// Record from Zenoh instead of a local set: the endpoint of a vehicle's bridge or of a
    /// router (repeatable), e.g. `tcp/10.0.0.7:7447`; `--out` is then a directory holding
    /// `<vehicle>.mcap` per vehicle (docs/bridge.md). Runs the `ldvnav-bridge` binary next to
    /// this one.
    #[arg(long)]
    zenoh: Vec<String>,
    /// With `--zenoh`: the vehicle to record, or `*` for all.
    #[arg(long, requires = "zenoh", default_value = "*")]
    vehicle: String,
}

/// `ldvnav record --zenoh`: runs `ldvnav-bridge record` in this process's place (its own
/// binary, so that this one does not link Zenoh); returns only when that fails.
fn record_zenoh(a: &RecordArgs) -> ExitCode {
    use std::os::unix::process::CommandExt;
    let bridge = std::env::current_exe()
        .ok()
        .and_then(|e| e.parent().map(|d| d.join("ldvnav-bridge")));
    let Some(bridge) = bridge.filter(|b| b.is_file()) else {
        eprintln!(
            "ldvnav record --zenoh: the ldvnav-bridge binary is not next to ldvnav; build it with \
             `cargo build --release -p ldvnav-bridge`"
        );
        return ExitCode::from(ldvnav_service::exit::CONFIG);
    };
    let mut c = std::process::Command::new(&bridge);
    c.args(["record", "--vehicle", &a.vehicle, "--out"])
        .arg(&a.rec.out);
    for e in &a.zenoh {
        c.args(["--connect", e]);
    }
    let e = c.exec();
    eprintln!(
        "ldvnav record --zenoh: cannot run {}: {e}",
        bridge.display()
    );
    ExitCode::from(ldvnav_service::exit::RUNTIME)
}

/// The log subscriber (`RUST_LOG` overrides the default filter). The processes that run the
/// service runtime (`service`, `record`, `fault`, `emulate`) log its lines at info and as the
/// bare message, `<service>: …`, the form their logs and the tests read; the other commands
/// log warnings in tracing's usual form.
fn init_logging(command: &Command) {
    let service = matches!(
        command,
        Command::Service(_) | Command::Record(_) | Command::Fault(_) | Command::Emulate(_)
    );
    let default = if service {
        "warn,ldvnav_service=info"
    } else {
        "warn"
    };
    let filter =
        tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| default.into());
    // A service's stderr is its log file under the supervisor: colour codes only on a
    // terminal.
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let fmt = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(ansi);
    if service {
        fmt.without_time()
            .with_level(false)
            .with_target(false)
            .init();
    } else {
        fmt.init();
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    init_logging(&cli.command);
    // Services have their own documented exit codes.
    match cli.command {
        Command::Service(s) => return services::main(s),
        Command::Record(a) if !a.zenoh.is_empty() => return record_zenoh(&a),
        Command::Record(RecordArgs { rec: a, .. }) => {
            // Attaching to a set that is not there would record nothing, silently (and
            // create the domain's files).
            match ldvnav_bus::Domain::new(&a.bus.domain) {
                Ok(d) if d.is_unused() => {
                    eprintln!(
                        "ldvnav record: no service set is running in domain {:?} (start one with \
                         `ldvnav up`, or name its domain with --domain)",
                        d.name
                    );
                    return ExitCode::from(ldvnav_service::exit::CONFIG);
                }
                _ => {}
            }
            return services::main(services::ServiceCommand::Recorder(a));
        }
        Command::Fault(a) => {
            if let Err(e) = ldvnav_fault::install_signals(&a) {
                eprintln!("ldvnav fault: cannot install the SIGTERM/SIGINT handlers: {e}");
                return ExitCode::FAILURE;
            }
            let r = ldvnav_fault::run(&a);
            if let ldvnav_fault::Exit::Config(e)
            | ldvnav_fault::Exit::Bus(e)
            | ldvnav_fault::Exit::Runtime(e) = &r
            {
                eprintln!("ldvnav fault: {e:#}");
            }
            return ExitCode::from(r.code());
        }
        Command::Up(a) => return up::main(a),
        _ => {}
    }
    // The one-shot commands print results a user pipes on (`ldvnav run --json | head -1`):
    // a reader that closes the pipe ends the command, as it ends any Unix filter, instead of
    // `println!` panicking on EPIPE (Rust ignores SIGPIPE by default). The services above keep
    // their own handling: a closed log pipe must not kill a navigation filter.
    // SAFETY: setting a signal's disposition to the default before any thread is started.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    let r = match cli.command {
        Command::Sim(a) => sim::main(a),
        Command::Calibrate(a) => calibrate::main(a),
        Command::Run(a) => run::main(a),
        Command::Eval(a) => evaluate::main(a),
        Command::Replica(a) => replica::main(a),
        Command::Study(StudyCommand::Align(a)) => study::main(a),
        Command::Study(StudyCommand::Gnss(a)) => study_gnss::main(a),
        Command::Bench(a) => bench::main(a),
        Command::BenchPeer(a) => bench::peer_main(a),
        Command::Service(_) | Command::Record(_) | Command::Up(_) | Command::Fault(_) => {
            unreachable!("handled above")
        }
        Command::Import(a) => import::main(a),
        Command::Ctl(a) => ctl::main(a),
        Command::Export(a) => export::main(a),
        Command::Emulate(a) => emulate::main(a),
    };
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("ldvnav: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
