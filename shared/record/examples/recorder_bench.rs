//! Sustained write rate of the [`Recorder`] at its live settings (zstd 64 KiB chunks, a flush
//! every 0.5 s of log and wall time, gap detection on every sample), and the read rate of the
//! file it wrote, on the pipeline's stream mix: IMU and navigation solution at 200 Hz, LDV and
//! filter status at 100 Hz, GPS 1 Hz, six heartbeats per second. Medians over the repetitions.
//!
//! `cargo run --release -p ldvnav-record --example recorder_bench [seconds] [reps] [dir]`

use std::time::Instant;

use ldvnav_record::{PublisherId, Recorder, RecorderOptions, read_all};
use ldvnav_samples::{FilterStatus, GpsFix, Heartbeat, ImuIncrement, LdvDoppler, NavSolution};

struct Run {
    messages: u64,
    bytes: u64,
    write_s: f64,
    read_s: f64,
}

fn one(seconds: u64, path: &str) -> Result<Run, Box<dyn std::error::Error>> {
    let t0 = Instant::now();
    let wall0 = 1_765_000_000_000_000_000u64;
    let wall = || wall0 + t0.elapsed().as_nanos() as u64;
    let mut r = Recorder::create(path, RecorderOptions::default(), wall0)?;
    let (imu_p, nav_p, ldv_p, hb_p) = (
        PublisherId(1),
        PublisherId(2),
        PublisherId(3),
        PublisherId(4),
    );
    for i in 0..seconds * 200 {
        let t_ns = i * 5_000_000;
        let f = i as f64 * 1e-6;
        let now = wall();
        r.record(
            imu_p,
            &ImuIncrement {
                t_ns,
                seq: i,
                interval_ns: 5_000_000,
                dtheta_rad: [f, 2.0 * f, 1e-5],
                dv_m_per_s: [0.01, f, 0.049],
                status: 3,
                reserved: 0,
            },
            now,
        )?;
        let nav = NavSolution {
            t_ns,
            seq: i,
            lat_rad: 0.5 + f * 1e-3,
            lon_rad: 2.0,
            height_m: 10.0,
            q_nb: [1.0, 0.0, 0.0, 0.0],
            ..NavSolution::default()
        };
        r.record(nav_p, &nav, now)?;
        if i % 2 == 0 {
            let k = i / 2;
            let ldv = LdvDoppler {
                t_ns,
                seq: k,
                doppler_fwd_hz: 1e6 + f,
                doppler_bwd_hz: 1e6 - f,
                status: 3,
                reserved: 0,
            };
            r.record(ldv_p, &ldv, now)?;
            let st = FilterStatus {
                t_ns,
                seq: k,
                nis: f,
                ..FilterStatus::default()
            };
            r.record(nav_p, &st, now)?;
        }
        if i % 200 == 0 {
            let gps = GpsFix {
                t_ns,
                seq: i / 200,
                lat_rad: 0.5,
                ..GpsFix::default()
            };
            r.record(PublisherId(5), &gps, now)?;
            for s in 0..6u128 {
                let hb = Heartbeat {
                    wall_ns: now,
                    seq: i / 200,
                    ..Heartbeat::default()
                };
                r.record(PublisherId(hb_p.0 + 16 * s), &hb, now)?;
            }
        }
    }
    let summary = r.finish()?;
    let write_s = t0.elapsed().as_secs_f64();
    let bytes = std::fs::metadata(path)?.len();
    let t1 = Instant::now();
    let rec = read_all(path)?;
    let read_s = t1.elapsed().as_secs_f64();
    assert!(rec.is_intact(), "{:?}", rec.errors);
    assert_eq!(summary.stats.gaps, 0);
    std::fs::remove_file(path)?;
    Ok(Run {
        messages: rec.stats.messages,
        bytes,
        write_s,
        read_s,
    })
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let seconds: u64 = args.next().map(|s| s.parse()).transpose()?.unwrap_or(1_800);
    let reps: usize = args.next().map(|s| s.parse()).transpose()?.unwrap_or(5);
    let dir = args
        .next()
        .unwrap_or_else(|| std::env::temp_dir().display().to_string());
    let path = format!("{dir}/ldvnav-recorder-bench.mcap");
    let runs: Vec<Run> = (0..reps)
        .map(|_| one(seconds, &path))
        .collect::<Result<_, _>>()?;
    let (n, mb) = (runs[0].messages as f64, runs[0].bytes as f64 / 1e6);
    let w = median(runs.iter().map(|r| r.write_s).collect());
    let rd = median(runs.iter().map(|r| r.read_s).collect());
    let live_rate = n / seconds as f64;
    println!(
        "{seconds} s of pipeline streams: {} messages ({live_rate:.0}/s live), {mb:.1} MB, {reps} runs",
        runs[0].messages
    );
    println!("| what | median | messages/s | MB/s | × live rate |");
    println!("|---|---|---|---|---|");
    println!(
        "| recorder write | {w:.3} s | {:.2} M | {:.0} | {:.0} |",
        n / w / 1e6,
        mb / w,
        n / w / live_rate
    );
    println!(
        "| `read_all` of its file | {rd:.3} s | {:.2} M | {:.0} | {:.0} |",
        n / rd / 1e6,
        mb / rd,
        n / rd / live_rate
    );
    Ok(())
}
