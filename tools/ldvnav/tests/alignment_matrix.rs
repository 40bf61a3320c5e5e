//! The in-motion alignment (eq 8–24, multi-epoch fit) on drives it was not designed on:
//! generated routes × start headings × latitudes, through `ldvnav study align` (the same
//! `Fusion` pipeline as `ldvnav run`, streamed from the simulator).
//!
//! - Perfect sensors: what is left is the model's error alone. The bound 0.001° is the issue's
//!   acceptance figure; the two-epoch eq (24) gave 0.0039° heading and 0.0019° tilt on the
//!   same routes (RESULTS.md, "Alignment over routes").
//! - The replica's sensors on three vehicles: the heading is then limited by the IMU's noise
//!   and biases over a 300 s window — the gyro's bias and angle random walk and the
//!   accelerometer's random walk, about equally (RESULTS.md, "Alignment over routes", takes
//!   them one at a time): the earlier reading, the east gyro bias over the Earth rate alone,
//!   was wrong (a vehicle without gyro bias aligns no better). The default fit weighs its
//!   epochs as independent and its σ (0.015–0.044°) happens to match; the 0.02° median
//!   / 0.05° worst is beyond what a 300 s window with this IMU gives at high latitudes. The
//!   bounds here: median ≤ 0.03°, worst ≤ 0.1°, no case beyond 4 of its own reported σ; tilt
//!   ≤ 0.01° worst. The reported σ must bear the errors out: no more than a quarter of the
//!   cases above the χ²(3) 95 % point (5 % expected if the model were exact; the three
//!   vehicles' bias draws are shared by all their cases, so the cases are not independent and
//!   the count is lumpy) and a mean NEES within a factor of 2.5 of its expectation 3.
//! - The same with the correlated-residual weighing (`[align] residual_noise = "correlated"`):
//!   its σ includes the random walks and is borne out more tightly.

mod common;

use std::process::Command;

use common::{bin, ok, root};

fn study(args: &[&str]) -> serde_json::Value {
    let out = ok(Command::new(bin())
        .current_dir(root())
        .args(["study", "align", "--json"])
        .args(args));
    serde_json::from_str(&out).expect("study JSON")
}

fn triple(v: &serde_json::Value, key: &str) -> [f64; 3] {
    let a = v[key].as_array().unwrap_or_else(|| panic!("{key} missing"));
    [0, 1, 2].map(|i| a[i].as_f64().unwrap())
}

/// The replica-sensor matrix (20 routes, headings and latitudes cycled, vehicles 1–3) with
/// `extra` arguments: (cases, heading and tilt median / 90 % / worst, mean NEES, cases above
/// the χ²(3) 95 % point).
fn replica_matrix(
    what: &str,
    extra: &[&str],
) -> (Vec<serde_json::Value>, [f64; 3], [f64; 3], f64, u64) {
    let mut args = vec![
        "--routes",
        "20",
        "--cycled",
        "--headings-deg",
        "0,90,180,270",
        "--lats-deg",
        "0,30,45,60",
        "--vehicles",
        "1,2,3",
        "--warmup-s",
        "5",
    ];
    args.extend_from_slice(extra);
    let v = study(&args);
    let cases = v["cases"].as_array().unwrap().clone();
    assert_eq!(cases.len(), 60, "every case ran");
    let h = triple(&v, "heading_deg");
    let t = triple(&v, "tilt_deg");
    let mean_nees = v["mean_nees"].as_f64().unwrap();
    let over = v["nees_over_p95"].as_u64().unwrap();
    println!(
        "{what}, {} cases: heading {h:?}°, tilt {t:?}°, mean NEES {mean_nees:.2}, {over} above the 95 % point",
        cases.len()
    );
    (cases, h, t, mean_nees, over)
}

#[test]
fn perfect_sensors_align_to_a_thousandth_of_a_degree_on_any_route() {
    let v = study(&[
        "--perfect",
        "--routes",
        "20",
        "--headings-deg",
        "0,90,180,270",
        "--lats-deg",
        "0,30,45,60",
        "--warmup-s",
        "5",
    ]);
    let n = v["cases"].as_array().unwrap().len();
    assert_eq!(n, 20 * 4 * 4, "every case of the matrix ran");
    let h = triple(&v, "heading_deg");
    let t = triple(&v, "tilt_deg");
    println!("perfect sensors, {n} cases: heading {h:?}°, tilt {t:?}° (median, 90 %, worst)");
    assert!(h[2] <= 0.001, "heading worst {}°", h[2]);
    assert!(t[2] <= 0.001, "tilt worst {}°", t[2]);
}

#[test]
fn replica_sensors_align_within_the_imu_noise_and_report_an_honest_sigma() {
    let (cases, h, t, mean_nees, over) = replica_matrix("replica sensors", &[]);
    assert!(h[0] <= 0.03, "heading median {}°", h[0]);
    assert!(h[2] <= 0.1, "heading worst {}°", h[2]);
    for c in &cases {
        let (e, s) = (
            c["heading_deg"].as_f64().unwrap(),
            c["sigma_deg"][2].as_f64().unwrap(),
        );
        assert!(e.abs() <= 4.0 * s, "heading {e}° against σ {s}°: {c}");
    }
    assert!(t[2] <= 0.01, "tilt worst {}°", t[2]);
    assert!(
        (3.0 / 2.5..=3.0 * 2.5).contains(&mean_nees),
        "mean NEES {mean_nees}"
    );
    assert!(
        over as usize <= cases.len() / 4,
        "{over} cases above χ²(3) 95 %"
    );
}

/// The same matrix with `[align] residual_noise = "correlated"`: the fit weighs its epochs
/// through the model of the IMU's random walks that correlate them, so its σ now carries them
/// (0.022–0.071°, against 0.015–0.044°) and the errors must bear that σ out more tightly than
/// the default's: no case above the χ²(3) 95 % point, a mean NEES of 2.29 (measured) within
/// [1.2, 3.5], heading median ≤ 0.03° (0.0230° measured; vehicles 4–9 0.0191°), worst ≤ 0.12°
/// (0.09996° measured, 1.6 of that case's σ: 1.7 of the largest σ), tilt ≤ 0.01°.
#[test]
fn correlated_residuals_report_the_imu_random_walks_in_their_sigma() {
    let (cases, h, t, mean_nees, over) =
        replica_matrix("correlated residuals", &["--residual-noise", "correlated"]);
    assert!(h[0] <= 0.03, "heading median {}°", h[0]);
    assert!(h[2] <= 0.12, "heading worst {}°", h[2]);
    assert!(t[2] <= 0.01, "tilt worst {}°", t[2]);
    let max_sigma = cases
        .iter()
        .map(|c| c["sigma_deg"][2].as_f64().unwrap())
        .fold(0.0, f64::max);
    assert!(
        (0.05..0.1).contains(&max_sigma),
        "largest heading σ {max_sigma}° (the random walks at 60° N)"
    );
    assert!((1.2..=3.5).contains(&mean_nees), "mean NEES {mean_nees}");
    assert_eq!(over, 0, "cases above χ²(3) 95 %");
}
