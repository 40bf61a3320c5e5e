//! Filter cost per IMU step and per LDV velocity update (targets ≤ 3 µs each).
//!
//! Run: `cargo bench -p ldvnav-nav --bench filter -- --verbose` (the verbose report prints the
//! median next to the mean).

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use ldvnav_nav::attitude::{Euler, euler_to_dcm};
use ldvnav_nav::earth::Geodetic;
use ldvnav_nav::kf::{Gate, Kf, KfConfig};
use ldvnav_nav::state::NavState;
use nalgebra::{Matrix3, UnitQuaternion, Vector3};

fn setup() -> (Kf, NavState, Matrix3<f64>, Vector3<f64>) {
    let c = euler_to_dcm(&Euler {
        pitch_rad: 0.02,
        roll_rad: -0.01,
        yaw_rad: 0.7,
    });
    let st = NavState {
        t_ns: 0,
        pos: Geodetic::from_deg(28.2, 112.9, 50.0),
        vel_enu: c * Vector3::new(0.0, 15.0, 0.0),
        q_nb: UnitQuaternion::from_matrix(&c),
    };
    let mut kf = Kf::new(KfConfig::replica(), &st.pos).expect("config");
    let f_n = c * Vector3::new(0.2, 0.5, 9.79);
    // Populate correlations so the benchmark does not run on a diagonal P.
    for k in 0..200 {
        kf.predict(&st, &c, &f_n, 0.005).expect("predict");
        if k % 2 == 0 {
            let v_b = Vector3::new(0.001, 15.0, -0.002);
            let r = Matrix3::from_diagonal_element(1e-4);
            kf.update_velocity(&st, &c, &v_b, &r, None).expect("update");
        }
    }
    (kf, st, c, f_n)
}

fn bench(c: &mut Criterion) {
    let (kf0, st, c_nb, f_n) = setup();

    let mut kf = kf0.clone();
    c.bench_function("kf_predict_per_imu_step_200hz", |b| {
        b.iter(|| {
            kf.predict(
                black_box(&st),
                black_box(&c_nb),
                black_box(&f_n),
                black_box(0.005),
            )
            .expect("predict")
        })
    });

    // Accumulating: two IMU steps per LDV sample (200 Hz / 100 Hz), one propagation per pair.
    let mut kf = kf0.clone();
    c.bench_function("kf_accumulate_2_steps_then_flush", |b| {
        b.iter(|| {
            kf.accumulate(black_box(&st), &c_nb, &f_n, 0.005)
                .expect("acc");
            kf.accumulate(black_box(&st), &c_nb, &f_n, 0.005)
                .expect("acc");
            kf.flush()
        })
    });

    let v_b = Vector3::new(0.001, 15.0, -0.002);
    let r_b = Matrix3::from_diagonal(&Vector3::new(0.008, 0.007, 0.008).map(|s| s * s));
    let gate = Gate::p999(3);
    c.bench_function("kf_ldv_velocity_update", |b| {
        b.iter_batched_ref(
            || kf0.clone(),
            |kf| {
                kf.update_velocity(
                    black_box(&st),
                    black_box(&c_nb),
                    black_box(&v_b),
                    black_box(&r_b),
                    gate.as_ref(),
                )
                .expect("update")
            },
            criterion::BatchSize::SmallInput,
        )
    });

    let mut kf = kf0.clone();
    let mut s = st;
    c.bench_function("kf_feedback", |b| b.iter(|| kf.feedback(black_box(&mut s))));
}

criterion_group!(benches, bench);
criterion_main!(benches);
