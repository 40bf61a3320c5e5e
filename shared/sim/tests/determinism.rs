//! Seeds fully determine a run; the vehicle draw depends on the vehicle seed only.

mod common;

use ldvnav_samples::ldv_status;
use ldvnav_sim::{SimOptions, SimSample, Simulator};

fn opts(noise_seed: u64, vehicle_seed: u64) -> SimOptions {
    SimOptions {
        noise_seed,
        vehicle_seed,
        perfect: false,
    }
}

#[test]
fn same_seeds_give_identical_samples() {
    let sc = common::load("smoke.toml");
    let a: Vec<SimSample> = Simulator::new(&sc, opts(7, 8)).expect("sim").collect();
    let b: Vec<SimSample> = Simulator::new(&sc, opts(7, 8)).expect("sim").collect();
    assert_eq!(a.len(), b.len());
    assert!(a == b, "same seeds must reproduce bit-identical samples");
    // Time order, per-stream sequence numbers and expected counts.
    let sim = Simulator::new(&sc, opts(7, 8)).expect("sim");
    let expect = sim.expected_counts();
    let mut last = 0;
    let mut seq = [0u64; 4];
    for s in &a {
        assert!(s.t_ns() >= last);
        last = s.t_ns();
        let (i, q) = match s {
            SimSample::Truth(x) => (0, x.seq),
            SimSample::Imu(x) => (1, x.seq),
            SimSample::Ldv(x) => (2, x.seq),
            SimSample::Gps(x) => (3, x.seq),
        };
        assert_eq!(q, seq[i]);
        seq[i] += 1;
    }
    assert_eq!(seq, [expect.truth, expect.imu, expect.ldv, expect.gps]);
    println!("smoke: {} samples, counts {:?}", a.len(), expect);
}

#[test]
fn noise_seed_changes_noise_not_the_vehicle() {
    let sc = common::load("smoke.toml");
    let a = Simulator::new(&sc, opts(1, 42)).expect("sim");
    let b = Simulator::new(&sc, opts(2, 42)).expect("sim");
    let c = Simulator::new(&sc, opts(1, 43)).expect("sim");
    assert_eq!(a.vehicle(), b.vehicle());
    assert_ne!(a.vehicle(), c.vehicle());
    // The calibration run draws the same vehicle from the same seed.
    let cal = common::load("paper-2018-calibration.toml");
    let d = Simulator::new(&cal, opts(9, 42)).expect("sim");
    assert_eq!(a.vehicle(), d.vehicle());
    let first_imu = |s: Simulator| {
        s.filter_map(|x| match x {
            SimSample::Imu(i) => Some(i),
            _ => None,
        })
        .nth(10)
        .expect("imu")
    };
    // Serialisable for the evaluation report.
    let text = toml::to_string(b.vehicle()).expect("serialise");
    assert_ne!(first_imu(a).dv_m_per_s, first_imu(b).dv_m_per_s);
    println!("{text}");
    assert!(text.contains("ldv_scale_error"));
}

#[test]
fn perfect_flag_turns_errors_off_and_dropouts_appear_when_configured() {
    let sc = common::load("smoke.toml");
    let p = Simulator::new(
        &sc,
        SimOptions {
            perfect: true,
            ..opts(1, 1)
        },
    )
    .expect("sim");
    assert_eq!(*p.vehicle(), ldvnav_sim::VehicleParams::default());

    let rob = ldvnav_sim::Scenario::from_toml_str(&common::with_segments(
        "[[segment]]\nkind = \"stationary\"\nduration_s = 5.0\nroad_class = \"B\"\n\n\
         [[segment]]\nkind = \"accelerate\"\nto_speed_km_h = 40.0\nrate_m_per_s2 = 1.0\n\n\
         [[segment]]\nkind = \"cruise\"\nduration_s = 1200.0\n",
    )
    .replace(
        "fwd_dropout_rate_per_min = 0.0",
        "fwd_dropout_rate_per_min = 2.449\nfwd_dropout_duration_min_s = 1.0\nfwd_dropout_duration_max_s = 20.0",
    ))
    .expect("scenario");
    let (mut n, mut fwd_out, mut bwd_out) = (0u64, 0u64, 0u64);
    for s in Simulator::new(&rob, opts(3, 3)).expect("sim") {
        if let SimSample::Ldv(l) = s {
            if l.t_ns < 30_000_000_000 {
                continue;
            }
            n += 1;
            fwd_out += u64::from(l.status & ldv_status::FWD_VALID == 0);
            bwd_out += u64::from(l.status & ldv_status::BWD_VALID == 0);
        }
    }
    let frac = fwd_out as f64 / n as f64;
    println!(
        "dropouts: forward beam out {:.1} % of {n} epochs, backward {bwd_out}",
        frac * 100.0
    );
    assert_eq!(bwd_out, 0);
    assert!((0.18..0.42).contains(&frac), "{frac}");
}
