//! One strapdown mechanization update per iteration, on 200 Hz increments of a vehicle
//! driving at 15 m/s with a slow turn and vibration-like angular and linear motion (so the
//! coning, sculling and transport-rate terms are all non-trivial).

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use ldvnav_nav::attitude::{Euler, euler_to_quat};
use ldvnav_nav::earth::Geodetic;
use ldvnav_nav::mech::Mechanization;
use ldvnav_nav::state::{Increment, NavState};
use nalgebra::Vector3;

const DT_S: f64 = 0.005;
const DT_NS: u64 = 5_000_000;
/// Length of the pre-generated increment sequence (cycled; 20 s of data).
const N: usize = 4000;

fn increments() -> Vec<Increment> {
    (1..=N)
        .map(|k| {
            let t = k as f64 * DT_S;
            // ~0.02 rad/s yaw plus 7 Hz pitch/roll vibration of 1 mrad, forward acceleration
            // and 0.3 m/s² vertical vibration on top of gravity.
            let w = Vector3::new(
                0.0063 * (44.0 * t).cos(),
                0.0063 * (44.0 * t + 1.0).sin(),
                0.02,
            );
            let f = Vector3::new(0.01, 0.2, 9.79 + 0.3 * (44.0 * t).sin());
            Increment {
                t_ns: 0, // set when fed
                dt_s: DT_S,
                dtheta: w * DT_S,
                dv: f * DT_S,
            }
        })
        .collect()
}

fn bench_update(c: &mut Criterion) {
    let incs = increments();
    let start = NavState {
        t_ns: 0,
        pos: Geodetic::from_deg(28.2, 112.9, 50.0),
        vel_enu: Vector3::new(10.0, 11.0, 0.0),
        q_nb: euler_to_quat(&Euler::from_heading(0.01, -0.02, 0.74)),
    };
    let fresh = Mechanization::new(start);
    let mut mech = fresh.clone();
    let mut k: u64 = 0;
    c.bench_function("mech_update_200hz", |b| {
        b.iter(|| {
            k += 1;
            let i = (k as usize) % N;
            if i == 0 {
                // Restart the 20 s sequence from the initial state so that the free vertical
                // channel and the forward acceleration never take the state anywhere
                // unrealistic over millions of iterations (amortised over N updates).
                mech = fresh.clone();
            }
            let mut inc = incs[i];
            inc.t_ns = k * DT_NS;
            // Errors are impossible here (valid data, increasing time); black_box keeps the
            // result alive without a branch in the timed loop.
            black_box(mech.update(black_box(&inc)))
        })
    });
    // The state after the run must still be sane, or the timing measured NaN arithmetic.
    let s = mech.state();
    assert!(
        s.vel_enu.norm() < 100.0 && s.pos.height_m.abs() < 1e4,
        "{s:?}"
    );
}

criterion_group!(benches, bench_update);
criterion_main!(benches);
