//! `ldvnav sim`: scenario → MCAP (truth, IMU, LDV, GPS), in the layout the recorder writes.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use ldvnav_record::{Writer, WriterOptions};
use ldvnav_sim::{Scenario, SimOptions, SimSample, Simulator, TruthModel, TruthOptions};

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
    /// Earth model of the truth: `default` shares the navigation's (ldvnav_nav::earth: a
    /// perfect mechanization reproduces the truth exactly); `independent` integrates the
    /// position in ECEF with the simulator's own WGS-84 geodesy, transport rate and exact
    /// normal gravity field, so an error shared by the truth and the filter shows.
    #[arg(long, value_enum, default_value_t = TruthModelArg::Default)]
    truth_model: TruthModelArg,
    /// Simpson panels per IMU interval of the truth quadrature (nodes every
    /// T_imu / (2 · panels)); more checks the integration's own convergence.
    #[arg(long, default_value_t = ldvnav_sim::DEFAULT_PANELS)]
    truth_panels: usize,
    /// Stop after this much sensor time [s] (an excerpt of the scenario's drive).
    #[arg(long)]
    duration_s: Option<f64>,
    /// The LDV on a clock of its own, over the scenario's `[ldv]` keys of the same names (the
    /// recording's scenario text carries the result): output rate [Hz] (any, with a clock of
    /// its own; on the default clock a whole multiple of half the IMU interval samples the
    /// truth's nodes).
    #[arg(long)]
    ldv_rate_hz: Option<f64>,
    /// True instant of the LDV's first sample [s] (its phase against the IMU ticks).
    #[arg(long)]
    ldv_clock_offset_s: Option<f64>,
    /// LDV oscillator rate error [ppm] (> 0: fast, more samples per second).
    #[arg(long, allow_negative_numbers = true)]
    ldv_clock_drift_ppm: Option<f64>,
    /// LDV stamp noise, 1σ [s] (clipped at 3σ).
    #[arg(long)]
    ldv_clock_jitter_s: Option<f64>,
    /// LDV transport latency: stamp minus measurement instant [s]; tell the filter with the
    /// sensor sheet's `ldv.latency_s`.
    #[arg(long)]
    ldv_latency_s: Option<f64>,
    /// Seed of the scenario's generated route (`[route] seed`, or `[endless] route_seed`):
    /// another route of the same kind, same sensors and vehicle. The recording's scenario text
    /// carries the seed. Refused for a scenario with a fixed segment list.
    #[arg(long)]
    route_seed: Option<u64>,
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

/// `--truth-model`.
#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
pub enum TruthModelArg {
    /// ldvnav_nav::earth, as the filter.
    Default,
    /// The simulator's own geodesy and gravity, ECEF integration.
    Independent,
}

impl TruthModelArg {
    fn model(self) -> TruthModel {
        match self {
            TruthModelArg::Default => TruthModel::Default,
            TruthModelArg::Independent => TruthModel::Independent,
        }
    }

    fn name(self) -> &'static str {
        match self {
            TruthModelArg::Default => "default",
            TruthModelArg::Independent => "independent",
        }
    }
}

/// Sets `[ldv]` keys of a scenario text (the command line's LDV clock), keeping the rest.
fn with_ldv_keys(text: &str, keys: &[(&str, Option<f64>)]) -> Result<String> {
    if keys.iter().all(|(_, v)| v.is_none()) {
        return Ok(text.to_string());
    }
    let mut doc: toml::Table = toml::from_str(text).context("scenario TOML")?;
    let ldv = doc
        .get_mut("ldv")
        .and_then(|v| v.as_table_mut())
        .context("the scenario has no [ldv] table")?;
    for (k, v) in keys {
        if let Some(v) = v {
            ldv.insert((*k).to_string(), toml::Value::Float(*v));
        }
    }
    Ok(toml::to_string(&doc)?)
}

/// Sets the seed of a scenario text's generated route (`[route] seed` or `[endless]
/// route_seed`), keeping the rest.
fn with_route_seed(text: &str, seed: Option<u64>) -> Result<String> {
    let Some(seed) = seed else {
        return Ok(text.to_string());
    };
    let seed = i64::try_from(seed).context("--route-seed: at most 2^63 - 1")?;
    let mut doc: toml::Table = toml::from_str(text).context("scenario TOML")?;
    let (table, key) = if doc.contains_key("route") {
        ("route", "seed")
    } else if doc.contains_key("endless") {
        ("endless", "route_seed")
    } else {
        anyhow::bail!(
            "--route-seed: the scenario drives a fixed segment list; only a scenario with a \
             [route] or [endless] section generates its route from a seed"
        );
    };
    doc.get_mut(table)
        .and_then(|v| v.as_table_mut())
        .with_context(|| format!("the scenario's [{table}] is not a table"))?
        .insert(key.to_string(), toml::Value::Integer(seed));
    Ok(toml::to_string(&doc)?)
}

/// Writes one simulation, its truth computed as `truth` says, to `out`; returns the number of
/// messages.
pub fn simulate_to_file(
    scenario: &std::path::Path,
    opts: SimOptions,
    truth: TruthOptions,
    out: &std::path::Path,
    duration_s: Option<f64>,
    ldv_keys: &[(&str, Option<f64>)],
    route_seed: Option<u64>,
) -> Result<u64> {
    anyhow::ensure!(
        (1..=64).contains(&truth.panels),
        "--truth-panels {}: must be 1 to 64",
        truth.panels
    );
    if let Some(d) = duration_s {
        anyhow::ensure!(
            d.is_finite() && d > 0.0,
            "--duration-s {d}: must be a positive number of seconds"
        );
    }
    let end_ns = duration_s.map_or(u64::MAX, |d| (d * 1e9) as u64);
    let text = std::fs::read_to_string(scenario)
        .with_context(|| format!("reading {}", scenario.display()))?;
    let text = with_ldv_keys(&text, ldv_keys)?;
    let text = with_route_seed(&text, route_seed)?;
    let scn = Scenario::from_toml_str(&text)
        .with_context(|| format!("scenario {}", scenario.display()))?;
    let mut sim = Simulator::with_truth(&scn, opts, None, truth)?;
    anyhow::ensure!(
        !sim.is_endless() || duration_s.is_some(),
        "scenario {} is endless ([endless]): give --duration-s",
        scenario.display()
    );
    crate::common::write_atomically(out, |tmp| {
        write_sim(&mut sim, &scn, &text, opts, truth, tmp, end_ns)
    })
}

fn write_sim(
    sim: &mut Simulator,
    scn: &Scenario,
    text: &str,
    opts: SimOptions,
    truth: TruthOptions,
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
        (
            "truth_model",
            match truth.model {
                TruthModel::Default => "default",
                TruthModel::Independent => "independent",
            }
            .to_string(),
        ),
        ("truth_panels", truth.panels.to_string()),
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
    let span_s = if end_ns == u64::MAX {
        scn.duration_s()
    } else {
        (end_ns as f64 * 1e-9).min(sim.duration_s())
    };
    // The samples are written on a second thread (`write_thread`) in the order simulated:
    // the same file, with the encoding and compression off the simulator's core.
    let mut writer = crate::write_thread::WriteThread::spawn(move |mut feed| {
        while let Some(batch) = feed.next_batch() {
            for s in &batch {
                match s {
                    SimSample::Truth(x) => w.write(x)?,
                    SimSample::Imu(x) => w.write(x)?,
                    SimSample::Ldv(x) => w.write(x)?,
                    SimSample::Gps(x) => w.write(x)?,
                }
            }
            feed.recycle(batch);
        }
        w.finish()?;
        Ok(())
    })?;
    let mut n = 0u64;
    for s in sim.by_ref() {
        if s.t_ns() > end_ns {
            break;
        }
        let t_ns = s.t_ns();
        writer.push(s);
        n += 1;
        if n.is_multiple_of(50_000) {
            pb.set_position((1000.0 * t_ns as f64 * 1e-9 / span_s.max(1e-9)) as u64);
        }
    }
    writer.finish()?;
    pb.finish_and_clear();
    Ok(n)
}

/// `ldvnav sim`.
pub fn main(a: SimArgs) -> Result<()> {
    let opts = SimOptions {
        noise_seed: a.seed,
        vehicle_seed: a.vehicle_seed,
        perfect: a.perfect,
    };
    // A FIFO or a device (`/dev/null`) is written into, not replaced: only a file or a
    // directory there would be lost.
    let occupied = std::fs::metadata(&a.out).is_ok_and(|m| m.is_file() || m.is_dir());
    if occupied && !a.force {
        anyhow::bail!(
            "--out {} exists: refusing to overwrite it (--force replaces it)",
            a.out.display()
        );
    }
    crate::common::refuse_overwriting_input(&a.out, &[&a.scenario])?;
    let t = std::time::Instant::now();
    let keys = [
        ("rate_hz", a.ldv_rate_hz),
        ("clock_offset_s", a.ldv_clock_offset_s),
        ("clock_drift_ppm", a.ldv_clock_drift_ppm),
        ("clock_jitter_s", a.ldv_clock_jitter_s),
        ("latency_s", a.ldv_latency_s),
    ];
    let truth = TruthOptions {
        model: a.truth_model.model(),
        panels: a.truth_panels,
    };
    let n = simulate_to_file(
        &a.scenario,
        opts,
        truth,
        &a.out,
        a.duration_s,
        &keys,
        a.route_seed,
    )?;
    let secs = t.elapsed().as_secs_f64();
    if a.json {
        println!(
            "{}",
            serde_json::json!({
                "out": a.out.display().to_string(),
                "messages": n,
                "seconds": secs,
                "truth_model": a.truth_model.name(),
            })
        );
    } else {
        eprintln!("wrote {} ({n} messages) in {secs:.1} s", a.out.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn route_of(text: &str) -> Vec<ldvnav_sim::scenario::Segment> {
        Scenario::from_toml_str(text).unwrap().segments
    }

    #[test]
    fn route_seed_draws_another_route_of_the_same_kind() {
        let text = include_str!("../../../config/scenarios/peer-gnss.toml");
        let (a, b) = (
            with_route_seed(text, Some(2)).unwrap(),
            with_route_seed(text, Some(3)).unwrap(),
        );
        let (ra, rb) = (route_of(&a), route_of(&b));
        assert_ne!(ra, rb, "seeds 2 and 3 drew one route");
        // The same seed twice is the same route, and seed 1 is the file's own.
        assert_eq!(ra, route_of(&a));
        let own = with_route_seed(text, Some(1)).unwrap();
        assert_eq!(route_of(&own), route_of(text));
        assert_eq!(with_route_seed(text, None).unwrap(), text);
    }

    #[test]
    fn route_seed_is_refused_for_a_fixed_segment_list() {
        let text = include_str!("../../../config/scenarios/smoke.toml");
        let e = with_route_seed(text, Some(2)).unwrap_err().to_string();
        assert!(
            e.contains("--route-seed") && e.contains("fixed segment list"),
            "{e}"
        );
    }
}
