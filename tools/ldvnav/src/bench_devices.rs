//! `ldvnav bench`: the device source's two figures (docs/devices.md): frames the stream parsers
//! (ldvnav's IMU and LDV counter frames, the Xsens MTData2 message) take per second, and the latency it adds between a frame's receipt and its sample's
//! publication on the bus (an `ldv-acq --source device` process fed by `ldvnav emulate`).

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::common::{Killed, term};
use anyhow::{Context, Result, bail};
use ldvnav_devices::xsens::{Precision, encode_mtdata2, sample_from_body};
use ldvnav_devices::{
    AxisMap, BeamCount, DeviceKind, ImuFrame, LdvFrame, StreamParser, XsensParser, encode_imu,
    encode_ldv,
};

/// Frames per kind in the parse measurement.
const FRAMES: u64 = 400_000;
/// Sensor seconds of the latency measurement.
const LATENCY_S: f64 = 15.0;

/// The Markdown section.
pub fn table() -> Result<String> {
    let mut md = String::from(
        "### Device acquisition (`--source device`)\n\n\
         | figure | IMU frames (48 B) | LDV counter frames (38 B) | Xsens MTData2 (58 B) |\n\
         |---|---|---|---|\n",
    );
    let (imu_fps, imu_mbs) = parse_rate(DeviceKind::Imu)?;
    let (ldv_fps, ldv_mbs) = parse_rate(DeviceKind::Ldv)?;
    let (xs_fps, xs_mbs) = xsens_parse_rate()?;
    md.push_str(&format!(
        "| stream parser, 4 KiB reads, one core | {:.2} M frames/s ({imu_mbs:.0} MB/s) | {:.2} M frames/s ({ldv_mbs:.0} MB/s) | {:.2} M frames/s ({xs_mbs:.0} MB/s) |\n",
        imu_fps / 1e6,
        ldv_fps / 1e6,
        xs_fps / 1e6
    ));
    let (p50, p99, n) = receive_to_publish_us()?;
    md.push_str(&format!(
        "| added latency, datagram received → sample published (ldv-acq, 100 Hz over UDP loopback, {n} samples) | | p50 {p50:.1} µs, p99 {p99:.1} µs | |\n\n"
    ));
    Ok(md)
}

/// Frames per second and MB/s of the parser on a clean stream.
fn parse_rate(kind: DeviceKind) -> Result<(f64, f64)> {
    let mut stream = Vec::new();
    for k in 0..FRAMES {
        let seq = k as u16;
        match kind {
            DeviceKind::Imu => stream.extend_from_slice(&encode_imu(&ImuFrame {
                seq,
                status: 3,
                tick: k * 50_000,
                interval_ticks: 50_000,
                dtheta: [k as i32; 3],
                dv: [-(k as i32); 3],
            })),
            DeviceKind::Ldv => stream.extend_from_slice(&encode_ldv(&LdvFrame {
                seq,
                status: 3,
                tick: k * 1_000_000,
                fwd: BeamCount {
                    count: 300_000 + k as u32,
                    gate_ticks: 1_000_000,
                    level: 200,
                },
                bwd: BeamCount {
                    count: 290_000,
                    gate_ticks: 1_000_000,
                    level: 200,
                },
            })),
        }
    }
    let mut p = StreamParser::new(kind);
    timed_parse(
        &stream,
        "parser",
        &mut p,
        |p, chunk, out| p.push(chunk, out),
        |_, _| {},
    )
}

/// Frames per second and MB/s of `parser` fed `stream` by `push` in 4 KiB reads, then
/// `finish` (its end-of-stream flush); an error unless every one of [`FRAMES`] frames came out.
fn timed_parse<T, P>(
    stream: &[u8],
    what: &str,
    parser: &mut T,
    mut push: impl FnMut(&mut T, &[u8], &mut Vec<P>),
    finish: impl FnOnce(&mut T, &mut Vec<P>),
) -> Result<(f64, f64)> {
    let mut out = Vec::with_capacity(256);
    let t0 = Instant::now();
    let mut n = 0u64;
    for chunk in stream.chunks(4096) {
        out.clear();
        push(parser, chunk, &mut out);
        n += out.len() as u64;
    }
    out.clear();
    finish(parser, &mut out);
    n += out.len() as u64;
    let dt = t0.elapsed().as_secs_f64();
    if n != FRAMES {
        bail!("the {what} found {n} of {FRAMES} frames in a clean stream");
    }
    Ok((n as f64 / dt, stream.len() as f64 / dt / 1e6))
}

/// Frames per second and MB/s of the Xsens parser on a clean stream of f32 MTData2 messages
/// (PacketCounter, SampleTimeFine, DeltaQ, DeltaV, StatusWord).
fn xsens_parse_rate() -> Result<(f64, f64)> {
    let mut stream = Vec::new();
    let axes = AxisMap::default();
    for k in 0..FRAMES {
        let w = [1e-3, -2e-3, 5e-4].map(|x| x * (1.0 + (k % 7) as f64 * 0.1));
        let m = sample_from_body(
            k as u16,
            (k * 50) as u32,
            w,
            [0.01, -0.02, 0.049],
            (true, true),
            &axes,
        );
        stream.extend_from_slice(&encode_mtdata2(&m, Precision::F32));
    }
    let mut p = XsensParser::new();
    // The flush judges a message still waiting for the bytes after it.
    timed_parse(
        &stream,
        "Xsens parser",
        &mut p,
        |p, chunk, out| p.push(chunk, out),
        |p, out| p.flush_partial(out),
    )
}

/// p50 and p99 of publish − receive [µs] over an emulated LDV counter's samples, and how many.
fn receive_to_publish_us() -> Result<(f64, f64, usize)> {
    let exe = std::env::current_exe()?;
    let dir = std::env::temp_dir().join(format!("ldvnav-bench-devices-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let csv = dir.join("stamps.csv");
    let port = std::net::UdpSocket::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    let addr = format!("127.0.0.1:{port}");
    let domain = ldvnav_bus::Domain::unique("bdev");
    let _leftovers = domain.leftovers_guard();
    let scenario = crate::common::repo_root()?.join("config/scenarios/smoke.toml");
    let mut reader = Killed(
        Command::new(&exe)
            .args([
                "service",
                "ldv-acq",
                "--domain",
                &domain.name,
                "--source",
                "device",
            ])
            .args(["--udp-bind", &addr, "--stamps"])
            .arg(&csv)
            .stdin(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .context("starting ldv-acq")?,
    );
    // The reader binds before its bus is up; give it a moment to listen.
    std::thread::sleep(Duration::from_millis(500));
    let emulator = Killed(
        Command::new(&exe)
            .args([
                "emulate",
                "--device",
                "ldv",
                "--udp-target",
                &addr,
                "--scenario",
            ])
            .arg(&scenario)
            .stdin(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .context("starting the emulator")?,
    );
    std::thread::sleep(Duration::from_secs_f64(LATENCY_S));
    drop(emulator);
    // It writes the stamps at exit.
    term(&reader.0);
    let _ = reader.0.wait();
    let text = std::fs::read_to_string(&csv).context("the reader's stamps")?;
    let mut lat: Vec<f64> = text
        .lines()
        .skip(1)
        .filter_map(|l| {
            let v: Vec<u64> = l.split(',').filter_map(|x| x.parse().ok()).collect();
            (v.len() == 3).then(|| v[1].saturating_sub(v[2]) as f64 / 1e3)
        })
        .collect();
    let _ = std::fs::remove_dir_all(&dir);
    if lat.len() < 100 {
        bail!("only {} samples published by the device reader", lat.len());
    }
    lat.sort_by(f64::total_cmp);
    let q = |p: f64| lat[((lat.len() - 1) as f64 * p).round() as usize];
    Ok((q(0.5), q(0.99), lat.len()))
}
