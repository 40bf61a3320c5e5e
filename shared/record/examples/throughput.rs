//! Write/read throughput of the layout on a 2.2 h simulator-like recording
//! (200 Hz IMU + 100 Hz LDV + 200 Hz truth + 1 Hz GPS ≈ 4 M messages).
//!
//! `cargo run --release -p ldvnav-record --example throughput [seconds] [dir]`

use std::time::Instant;

use ldvnav_record::{Writer, WriterOptions, read_all};
use ldvnav_samples::{GpsFix, ImuIncrement, LdvDoppler, TruthState};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let seconds: u64 = args.next().map(|s| s.parse()).transpose()?.unwrap_or(7_920);
    let dir = args
        .next()
        .unwrap_or_else(|| std::env::temp_dir().display().to_string());
    let layouts = [
        ("zstd 64 KiB chunks (default)", WriterOptions::default()),
        (
            "plain 64 KiB chunks",
            WriterOptions {
                compression: false,
                ..WriterOptions::default()
            },
        ),
        (
            "unchunked",
            WriterOptions {
                chunk_size: None,
                ..WriterOptions::default()
            },
        ),
    ];
    println!("| layout | messages | MB | write s | write Mmsg/s | read s | read Mmsg/s |");
    println!("|---|---|---|---|---|---|---|");
    for (name, opts) in layouts {
        let path = format!("{dir}/ldvnav-throughput.mcap");
        let t0 = Instant::now();
        let mut w = Writer::create(&path, opts)?;
        let ticks = seconds * 200;
        for i in 0..ticks {
            let t_ns = i * 5_000_000;
            let f = i as f64 * 1e-6;
            w.write(&ImuIncrement {
                t_ns,
                seq: i,
                interval_ns: 5_000_000,
                dtheta_rad: [f, 2.0 * f, 1e-5],
                dv_m_per_s: [0.01, f, 0.049],
                status: 3,
                reserved: 0,
            })?;
            w.write(&TruthState {
                t_ns,
                seq: i,
                lat_rad: 0.5 + f * 1e-3,
                lon_rad: 2.0,
                height_m: 10.0 + f,
                distance_m: f * 10.0,
                ..Default::default()
            })?;
            if i % 2 == 0 {
                w.write(&LdvDoppler {
                    t_ns,
                    seq: i / 2,
                    doppler_fwd_hz: 1e6 + f,
                    doppler_bwd_hz: 1e6 - f,
                    status: 3,
                    reserved: 0,
                })?;
            }
            if i % 200 == 0 {
                w.write(&GpsFix {
                    t_ns,
                    seq: i / 200,
                    lat_rad: 0.5,
                    ..Default::default()
                })?;
            }
        }
        let stats = w.finish()?;
        let write_s = t0.elapsed().as_secs_f64();
        let mb = std::fs::metadata(&path)?.len() as f64 / 1e6;
        let t1 = Instant::now();
        let rec = read_all(&path)?;
        let read_s = t1.elapsed().as_secs_f64();
        assert!(rec.is_intact(), "{:?}", rec.errors);
        let n = stats.messages as f64;
        println!(
            "| {name} | {} | {mb:.0} | {write_s:.2} | {:.2} | {read_s:.2} | {:.2} |",
            stats.messages,
            n / write_s / 1e6,
            n / read_s / 1e6
        );
        std::fs::remove_file(&path)?;
    }
    Ok(())
}
