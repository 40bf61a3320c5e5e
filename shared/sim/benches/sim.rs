//! Generation time of the whole 2.2 h replica drive (every Truth, IMU, LDV and GPS sample), and
//! of the smoke scenario. `cargo bench -p ldvnav-sim`.

use std::hint::black_box;
use std::path::PathBuf;
use std::time::Duration;

use criterion::{Criterion, criterion_group, criterion_main};
use ldvnav_sim::{Scenario, SimOptions, SimSample, Simulator};

fn scenario(name: &str) -> Scenario {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../config/scenarios")
        .join(name);
    Scenario::load(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

fn drain(sc: &Scenario) -> u64 {
    let opts = SimOptions {
        noise_seed: 1,
        vehicle_seed: 1,
        perfect: false,
    };
    let sim = Simulator::new(sc, opts).unwrap_or_else(|e| panic!("{e}"));
    let mut n = 0u64;
    for s in sim {
        if let SimSample::Imu(i) = &s {
            black_box(i);
        }
        n += 1;
    }
    n
}

fn bench(c: &mut Criterion) {
    let smoke = scenario("smoke.toml");
    let paper = scenario("paper-2018.toml");
    let mut g = c.benchmark_group("generate");
    g.sample_size(10).measurement_time(Duration::from_secs(20));
    g.bench_function("smoke", |b| b.iter(|| drain(&smoke)));
    g.bench_function("paper-2018 (7920 s)", |b| b.iter(|| drain(&paper)));
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
