//! Writes a small recording of every stream, for checking with other readers
//! (tests/python/check_mcap.py, Foxglove).
//!
//! `cargo run --release -p ldvnav-record --example demo_file -- out.mcap [--unfinished]`
//! `--unfinished` stops like a killed writer: flushed, then no `finish()`.

use ldvnav_record::{Writer, WriterOptions, metadata, topics};
use ldvnav_samples::*;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let path = args
        .next()
        .ok_or("usage: demo_file OUT.mcap [--unfinished]")?;
    let unfinished = args.next().as_deref() == Some("--unfinished");
    let mut w = Writer::create(&path, WriterOptions::default())?;
    w.write_text_metadata(metadata::SCENARIO, "toml", "[route]\nname = \"demo\"\n")?;
    for i in 0..2_000u64 {
        let t_ns = i * 5_000_000;
        let f = i as f64 * 1e-3;
        w.write(&ImuIncrement {
            t_ns,
            seq: i,
            interval_ns: 5_000_000,
            dtheta_rad: [f, -f, 0.5],
            dv_m_per_s: [0.1, 0.2, 0.049],
            status: 3,
            reserved: 0,
        })?;
        let nav = NavSolution {
            t_ns,
            seq: i,
            lat_rad: 30.5f64.to_radians() + f * 1e-6,
            lon_rad: 114.3f64.to_radians() + f * 1e-6,
            height_m: 20.0,
            q_nb: [1.0, 0.0, 0.0, 0.0],
            pos_std_enu_m: [0.5, 0.5, 1.0],
            mode: nav_mode::LDV_2D,
            ..Default::default()
        };
        w.write(&nav)?;
        if i % 2 == 0 {
            w.write(&LdvDoppler {
                t_ns,
                seq: i / 2,
                doppler_fwd_hz: 1.0e6 + f,
                doppler_bwd_hz: 1.0e6 - f,
                status: 3,
                reserved: 0,
            })?;
        }
        if i % 200 == 0 {
            let mut h = Heartbeat {
                wall_ns: 1_000 + i,
                seq: i / 200,
                state: service_state::READY,
                ..Default::default()
            };
            h.set_service_id("demo");
            w.write(&h)?;
        }
    }
    w.write_gap(topics::LDV, "pub-1", 10, 12, 9_999_000_000)?;
    if unfinished {
        w.flush()?;
        // Simulates kill -9: nothing after the last flush, no summary, no footer.
        std::mem::forget(w);
    } else {
        w.finish()?;
    }
    Ok(())
}
