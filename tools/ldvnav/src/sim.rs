//! `ldvnav sim`: scenario → MCAP (truth, IMU, LDV, GPS), in the layout the recorder writes.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use ldvnav_record::{Writer, WriterOptions};
use ldvnav_sim::{Scenario, SimOptions, SimSample, Simulator};

use crate::common::{meta, progress, start_entries};

/// Arguments of `ldvnav sim`.
#[derive(Args)]
pub struct SimArgs {
    /// Scenario file (config/scenarios/*.toml).
    #[arg(long)]
    scenario: PathBuf,
    /// Noise seed (sensor noise, GPS errors, dropouts, road surface).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Vehicle seed (biases, scale factors, mounting angles): share it between a calibration
    /// run and a drive.
    #[arg(long, default_value_t = 1)]
    vehicle_seed: u64,
    /// Turn every sensor error off.
    #[arg(long)]
    perfect: bool,
    /// Stop after this much sensor time [s] (an excerpt of the scenario's drive).
    #[arg(long)]
    duration_s: Option<f64>,
    /// Output MCAP file (never overwritten without `--force`).
    #[arg(long)]
    out: PathBuf,
    /// Replace an existing `--out`.
    #[arg(long)]
    force: bool,
    /// Print a JSON summary on stdout.
    #[arg(long)]
    json: bool,
}

/// Writes one simulation to `out`; returns the number of messages.
pub fn simulate_to_file(
    scenario: &std::path::Path,
    opts: SimOptions,
    out: &std::path::Path,
    duration_s: Option<f64>,
) -> Result<u64> {
    if let Some(d) = duration_s {
        anyhow::ensure!(
            d.is_finite() && d > 0.0,
            "--duration-s {d}: must be a positive number of seconds"
        );
    }
    let end_ns = duration_s.map_or(u64::MAX, |d| (d * 1e9) as u64);
    let text = std::fs::read_to_string(scenario)
        .with_context(|| format!("reading {}", scenario.display()))?;
    let scn = Scenario::from_toml_str(&text)
        .with_context(|| format!("scenario {}", scenario.display()))?;
    let mut sim = Simulator::new(&scn, opts)?;
    crate::common::write_atomically(out, |tmp| {
        write_sim(&mut sim, &scn, &text, opts, tmp, end_ns)
    })
}

fn write_sim(
    sim: &mut Simulator,
    scn: &Scenario,
    text: &str,
    opts: SimOptions,
    out: &std::path::Path,
    end_ns: u64,
) -> Result<u64> {
    let mut w = Writer::create(out, WriterOptions::default())?;
    w.write_text_metadata(meta::SCENARIO, "toml", text)?;
    let sim_meta: BTreeMap<String, String> = [
        ("scenario_name", scn.name.clone()),
        ("noise_seed", opts.noise_seed.to_string()),
        ("vehicle_seed", opts.vehicle_seed.to_string()),
        ("perfect", opts.perfect.to_string()),
        ("software", format!("ldvnav {}", env!("CARGO_PKG_VERSION"))),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    w.write_metadata(meta::SIM, &sim_meta)?;
    w.write_text_metadata(
        meta::VEHICLE,
        "json",
        &serde_json::to_string(sim.vehicle())?,
    )?;
    w.write_metadata(meta::START, &start_entries(&scn.start.pos))?;
    let pb = progress(1000, "simulating");
    let mut n = 0u64;
    for s in sim.by_ref() {
        if s.t_ns() > end_ns {
            break;
        }
        match &s {
            SimSample::Truth(x) => w.write(x)?,
            SimSample::Imu(x) => w.write(x)?,
            SimSample::Ldv(x) => w.write(x)?,
            SimSample::Gps(x) => w.write(x)?,
        }
        n += 1;
        if n.is_multiple_of(50_000) {
            pb.set_position((1000.0 * s.t_ns() as f64 * 1e-9 / scn.duration_s().max(1e-9)) as u64);
        }
    }
    pb.finish_and_clear();
    w.finish()?;
    Ok(n)
}

/// `ldvnav sim`.
pub fn main(a: SimArgs) -> Result<()> {
    let opts = SimOptions {
        noise_seed: a.seed,
        vehicle_seed: a.vehicle_seed,
        perfect: a.perfect,
    };
    if a.out.exists() && !a.force {
        anyhow::bail!(
            "--out {} exists: refusing to overwrite it (--force replaces it)",
            a.out.display()
        );
    }
    crate::common::refuse_overwriting_input(&a.out, &[&a.scenario])?;
    let t = std::time::Instant::now();
    let n = simulate_to_file(&a.scenario, opts, &a.out, a.duration_s)?;
    let secs = t.elapsed().as_secs_f64();
    if a.json {
        println!(
            "{}",
            serde_json::json!({"out": a.out.display().to_string(), "messages": n, "seconds": secs})
        );
    } else {
        eprintln!("wrote {} ({n} messages) in {secs:.1} s", a.out.display());
    }
    Ok(())
}
