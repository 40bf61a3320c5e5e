//! Bad scenario files are refused with an error naming the key or the segment.

mod common;

use ldvnav_sim::{Scenario, ScenarioError};

fn err(text: &str) -> String {
    match Scenario::from_toml_str(text) {
        Ok(_) => panic!("accepted a bad scenario"),
        Err(e) => e.to_string(),
    }
}

fn smoke() -> String {
    common::scenario_text("smoke.toml")
}

#[test]
fn unknown_key_is_named() {
    let e = err(&smoke().replace("heave_hz = 1.2", "heave_hz = 1.2\nheave_gain = 3.0"));
    println!("{e}");
    assert!(e.contains("heave_gain"), "{e}");
}

#[test]
fn key_without_unit_is_refused_and_named() {
    let e = err(&smoke().replace("wheelbase_m = 2.8", "wheelbase = 2.8"));
    println!("{e}");
    assert!(e.contains("wheelbase"), "{e}");
}

#[test]
fn missing_key_is_named() {
    let e = err(&smoke().replace("pitch_hz = 1.4\n", ""));
    println!("{e}");
    assert!(e.contains("pitch_hz"), "{e}");
    let e = err(&smoke()
        .replace("preset = \"navigation\"\n", "")
        .replace("accel_bias_ug = 20.0\n", ""));
    println!("{e}");
    assert!(e.contains("accel_bias_ug"), "{e}");
}

#[test]
fn segment_errors_name_index_kind_and_key() {
    let seg = |s: &str| {
        common::with_segments(&format!(
            "[[segment]]\nkind = \"stationary\"\nduration_s = 5.0\nroad_class = \"B\"\n\n{s}"
        ))
    };
    let e = err(&seg(
        "[[segment]]\nkind = \"accelerate\"\nto_speed_km_h = 30.0\nrate_m_per_s2 = 1.0\n\n[[segment]]\nkind = \"turn\"\ndirection = \"left\"\nradius_m = 10.0\n",
    ));
    println!("{e}");
    assert!(e.contains("segment 2 (turn): angle_deg missing"), "{e}");

    let e = err(&seg(
        "[[segment]]\nkind = \"accelerate\"\nto_speed_km_h = 30.0\nrate_m_per_s2 = 2.5\n",
    ));
    println!("{e}");
    assert!(
        e.contains("segment 1 (accelerate)") && e.contains("acceleration limit"),
        "{e}"
    );

    let e = err(&seg(
        "[[segment]]\nkind = \"turn\"\nangle_deg = 90.0\ndirection = \"right\"\nradius_m = 10.0\n",
    ));
    println!("{e}");
    assert!(
        e.contains("segment 1 (turn)") && e.contains("stopped"),
        "{e}"
    );

    let e = err(&seg("[[segment]]\nkind = \"cruise\"\ndistance_km = 3.0\n"));
    println!("{e}");
    assert!(
        e.contains("segment 1 (cruise)") && e.contains("distance_km"),
        "{e}"
    );

    let e = err(&seg(
        "[[segment]]\nkind = \"accelerate\"\nto_speed_km_h = 50.0\nrate_m_per_s2 = 1.0\n\n[[segment]]\nkind = \"turn\"\nangle_deg = 90.0\ndirection = \"left\"\nradius_m = 10.0\n",
    ));
    println!("{e}");
    assert!(
        e.contains("segment 2 (turn)") && e.contains("lateral acceleration"),
        "{e}"
    );

    let e = err(&seg(
        "[[segment]]\nkind = \"cruise\"\nduration_s = 3.0\nrate_m_per_s2 = 1.0\n",
    ));
    println!("{e}");
    assert!(
        e.contains("segment 1 (cruise)") && e.contains("rate_m_per_s2"),
        "{e}"
    );
}

#[test]
fn io_error_names_the_file() {
    let e = Scenario::load("/nonexistent/x.toml").expect_err("no file");
    assert!(matches!(e, ScenarioError::Io { .. }));
    assert!(e.to_string().contains("/nonexistent/x.toml"));
}

#[test]
fn shipped_scenarios_load() {
    for name in [
        "smoke.toml",
        "paper-2018.toml",
        "paper-2018-calibration.toml",
        "robustness-dropouts.toml",
    ] {
        Scenario::load(common::scenario_path(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
    }
}

/// `duration_s = 1e12` (a typo) would fill the disk: refused, naming the key and the documented
/// maximum; so is a set of segments that adds up to more than it.
#[test]
fn a_scenario_beyond_the_documented_maximum_is_refused() {
    let e = err(&common::with_segments(
        "[[segment]]\nkind = \"stationary\"\nduration_s = 1e12\nroad_class = \"B\"\n",
    ));
    println!("{e}");
    assert!(e.contains("duration_s") && e.contains("86400"), "{e}");
    let e = err(&common::with_segments(
        &"[[segment]]\nkind = \"stationary\"\nduration_s = 50000.0\nroad_class = \"B\"\n\n"
            .repeat(2),
    ));
    println!("{e}");
    assert!(e.contains("at most 86400"), "{e}");
    assert!(
        Scenario::from_toml_str(&common::with_segments(
            "[[segment]]\nkind = \"stationary\"\nduration_s = 86400.0\nroad_class = \"B\"\n",
        ))
        .is_ok()
    );
}
