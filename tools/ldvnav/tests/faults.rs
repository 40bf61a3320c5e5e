//! Fault injection by swapping the LDV producer of a running vehicle set (`ldvnav ctl swap
//! ldv-acq -- ldvnav fault …`), one fault mode per set, at up to 20× real time on the smoke
//! drive (less on a loaded machine: [`common::adaptive_speed`]):
//! the navigation filter must flag the fault within 1 s of sensor time, exclude what is bad
//! (the faulty beam, or the whole stream when its samples or clock cannot be trusted), and its
//! position must stay within a bound of the fault-free run's.

use std::collections::HashMap;
use std::process::Command;
use std::time::{Duration, Instant};

use ldvnav_bus::{Delivery, Domain};
use ldvnav_samples::{FilterStatus, NavSolution, filter_decision, nav_health};

mod common;
use common::set::Collector;
use common::supervised::{Scratch, ctl, up, vehicle_set, wait_exit, write_set};
use common::{adaptive_speed, bin, root, run, tmp};

/// Fastest replay speed of the set [× real time]; a loaded machine gets less.
const MAX_SPEED: u32 = 20;
/// Slowest: 100 s of sensor time to the hand-over still take under half a minute.
const MIN_SPEED: u32 = 4;
/// Sensor time after the fault's onset over which the deviation is measured [s].
const WATCH_S: f64 = 10.0;
/// Largest deviation from the fault-free run allowed within `WATCH_S` [m]. Coasting on the
/// navigation-grade SINS alone for 10 s (a stream refused) stays well inside it; a filter
/// that took a faulty beam in would leave it within a second (0.8 m/s of bias).
const MAX_DEVIATION_M: f64 = 2.0;

/// What the filter must do about a fault.
#[derive(Clone, Copy, Debug)]
enum Expect {
    /// Exclude the forward beam by fault detection and keep using the backward one.
    ExcludeForward,
    /// Stop using the beams the sensor itself flags invalid (`both`: then coast).
    NotUsed { both: bool },
    /// Drop the bad forward frequency from each sample, flagged, and keep using the backward
    /// beam of the same samples.
    MaskForward,
    /// Refuse the samples, flagged in the solution (INPUT_REJECTED, or LDV_RATE_LOW while
    /// nothing comes up for processing).
    Rejected,
    /// Keep using what comes, flagged as a low rate.
    RateLow,
}

struct Case {
    name: &'static str,
    args: &'static [&'static str],
    expect: Expect,
}

const CASES: &[Case] = &[
    Case {
        name: "bias step 3 MHz (0.8 m/s), forward beam",
        args: &["--fault", "bias-step", "--beam", "fwd"],
        expect: Expect::ExcludeForward,
    },
    Case {
        name: "bias step 30 kHz (8 mm/s), forward beam",
        args: &[
            "--fault",
            "bias-step",
            "--beam",
            "fwd",
            "--bias-hz",
            "30000",
        ],
        expect: Expect::ExcludeForward,
    },
    Case {
        name: "scale step +1 %, forward beam",
        args: &["--fault", "scale-step", "--beam", "fwd", "--scale", "1.01"],
        expect: Expect::ExcludeForward,
    },
    Case {
        name: "stuck forward beam",
        args: &["--fault", "stuck", "--beam", "fwd"],
        expect: Expect::ExcludeForward,
    },
    Case {
        name: "noise burst 3 MHz, forward beam",
        args: &["--fault", "noise-burst", "--beam", "fwd"],
        expect: Expect::ExcludeForward,
    },
    Case {
        name: "dropout, forward beam",
        args: &["--fault", "dropout", "--beam", "fwd"],
        expect: Expect::NotUsed { both: false },
    },
    Case {
        name: "dropout, both beams",
        args: &["--fault", "dropout", "--beam", "both"],
        expect: Expect::NotUsed { both: true },
    },
    Case {
        name: "NaN, forward beam",
        args: &["--fault", "nan", "--beam", "fwd"],
        expect: Expect::MaskForward,
    },
    Case {
        name: "time jump +1 s",
        args: &["--fault", "time-jump"],
        expect: Expect::Rejected,
    },
    Case {
        name: "time backwards 1 s",
        args: &["--fault", "time-backwards"],
        expect: Expect::Rejected,
    },
    Case {
        name: "rate drop to 10 Hz",
        args: &["--fault", "rate-drop"],
        expect: Expect::RateLow,
    },
];

/// The fault-free run: the same drive offline, solution by sensor time.
fn baseline() -> HashMap<u64, (f64, f64)> {
    let dir = tmp("faults-base");
    let (drive, nav) = (dir.join("drive.mcap"), dir.join("nav.mcap"));
    run(Command::new(bin())
        .current_dir(root())
        .args(["sim", "--scenario", "config/scenarios/smoke.toml", "--out"])
        .arg(&drive));
    run(Command::new(bin())
        .current_dir(root())
        .args(["run", "--mode", "ldv-beam"])
        .args(["--sensors", "config/sensors/smoke.toml", "--input"])
        .arg(&drive)
        .arg("--out")
        .arg(&nav));
    let rec = ldvnav_record::read_all(&nav).unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    rec.nav
        .iter()
        .map(|n| (n.t_ns, (n.lat_rad, n.lon_rad)))
        .collect()
}

fn deviation_m(n: &NavSolution, base: &HashMap<u64, (f64, f64)>) -> Option<f64> {
    let (lat, lon) = base.get(&n.t_ns)?;
    let r = 6_378_137.0;
    Some(((n.lat_rad - lat) * r).hypot((n.lon_rad - lon) * r * lat.cos()))
}

struct Outcome {
    delay_s: f64,
    deviation_m: f64,
    note: String,
}

/// One fault mode swapped in for the LDV producer of its own vehicle set.
fn inject(k: usize, case: &Case, base: &HashMap<u64, (f64, f64)>, speed: u32) -> Outcome {
    let scratch = Scratch(Domain::unique(&format!("flt{k}")));
    let d = &scratch.0;
    let dir = tmp(&format!("faults-{k}"));
    let text =
        vehicle_set(&dir).replace("\"--speed\", \"1\"", &format!("\"--speed\", \"{speed}\""));
    let speed_arg = speed.to_string();
    // Wall-time limits only catch a set that stopped: three times the nominal duration.
    let wall = |sensor_s: f64| Duration::from_secs_f64(10.0 + 3.0 * sensor_s / speed as f64);
    let f = write_set(&format!("flt{k}"), &text);
    let mut col = Collector::on(d, Delivery::Live);
    col.watch_ldv();
    let mut child = up(&f, d);
    // Navigating (the smoke drive's 60 s window ends at 91 s of sensor time).
    assert!(
        col.collect_until(wall(100.0), |c| c
            .navs
            .last()
            .is_some_and(|n| n.t_ns >= 100_000_000_000)),
        "{}: never navigated",
        case.name
    );
    let scenario = root().join("config/scenarios/smoke.toml");
    let mut swap = vec![
        "swap",
        "ldv-acq",
        "--",
        bin(),
        "fault",
        "--stream",
        "ldv",
        "--domain",
        &d.name,
        "--id",
        "ldv-acq",
        "--source",
        "sim",
        "--scenario",
        scenario.to_str().unwrap(),
        "--speed",
        &speed_arg,
        "--fault-after-s",
        "1",
    ];
    swap.extend_from_slice(case.args);
    let out = ctl(d, &swap);
    assert!(
        out.status.success(),
        "{}: swap failed: {}",
        case.name,
        String::from_utf8_lossy(&out.stderr)
    );
    let watch_ns = (WATCH_S * 1e9) as u64;
    let t0 = Instant::now();
    let watched = |c: &Collector| {
        let last_nav = c.navs.last().map_or(0, |n| n.t_ns);
        c.first_fault_ldv_ns.is_some()
            && c.last_clean_ldv_ns
                .is_some_and(|t| last_nav >= t + watch_ns)
    };
    while !watched(&col) {
        assert!(
            t0.elapsed() < wall(WATCH_S + 5.0),
            "{}: no fault seen or no navigation after it",
            case.name
        );
        col.collect_for(Duration::from_millis(20));
    }
    assert!(ctl(d, &["stop"]).status.success());
    assert!(wait_exit(&mut child).success());

    // The onset on the set's clock: just after the last clean sample.
    let onset = col.last_clean_ldv_ns.unwrap() + 1;
    let end = onset + watch_ns;
    let navs: Vec<&NavSolution> = col
        .navs
        .iter()
        .filter(|n| n.t_ns >= onset && n.t_ns <= end)
        .collect();
    let statuses: Vec<&FilterStatus> = col
        .statuses
        .iter()
        .filter(|s| s.t_ns >= onset && s.t_ns <= end)
        .collect();
    let used = |s: &FilterStatus, beam: u32| s.decisions & filter_decision::accepted(beam) != 0;
    let first_nav = |bits: u32| navs.iter().find(|n| n.health & bits != 0).map(|n| n.t_ns);
    let (flag_ns, note) = match case.expect {
        Expect::ExcludeForward => {
            let t = first_nav(nav_health::FWD_BEAM_EXCLUDED);
            let after: Vec<&&NavSolution> = navs
                .iter()
                .filter(|n| t.is_some_and(|t| n.t_ns >= t))
                .collect();
            let kept = after
                .iter()
                .filter(|n| n.health & nav_health::FWD_BEAM_EXCLUDED != 0)
                .count();
            let bwd_out = navs
                .iter()
                .any(|n| n.health & nav_health::BWD_BEAM_EXCLUDED != 0);
            assert!(
                !bwd_out,
                "{}: the good backward beam was excluded",
                case.name
            );
            assert!(
                kept as f64 >= 0.99 * after.len() as f64,
                "{}: forward beam readmitted ({kept} of {} solutions excluded)",
                case.name,
                after.len()
            );
            (t, "forward beam excluded, backward kept".to_string())
        }
        Expect::NotUsed { both } => {
            let t = statuses
                .iter()
                .find(|s| !used(s, 0) && (!both || !used(s, 1)))
                .map(|s| s.t_ns);
            let coasting = first_nav(nav_health::COASTING);
            if both {
                assert!(coasting.is_some(), "{}: never flagged COASTING", case.name);
            }
            (
                t,
                if both {
                    format!(
                        "no beam used; COASTING after {:.2} s",
                        (coasting.unwrap() - onset) as f64 * 1e-9
                    )
                } else {
                    "forward beam not used, backward kept".to_string()
                },
            )
        }
        Expect::MaskForward => {
            let t = first_nav(nav_health::INPUT_REJECTED);
            let moving: Vec<&&FilterStatus> = statuses
                .iter()
                .filter(|s| s.innovation_std[1] > 0.0)
                .collect();
            let bwd = moving.iter().filter(|s| used(s, 1)).count();
            let fwd = moving.iter().filter(|s| used(s, 0)).count();
            assert!(
                bwd as f64 >= 0.95 * moving.len() as f64 && fwd == 0,
                "{}: backward beam used {bwd}, forward {fwd} of {}",
                case.name,
                moving.len()
            );
            (
                t,
                "forward frequency dropped (INPUT_REJECTED), backward kept".to_string(),
            )
        }
        Expect::Rejected => {
            // A sample stamped a second ahead comes up for processing only a second later;
            // until then the stream is silent, which the solution flags as a low rate.
            let t = first_nav(nav_health::INPUT_REJECTED | nav_health::LDV_RATE_LOW);
            let rejected = first_nav(nav_health::INPUT_REJECTED)
                .unwrap_or_else(|| panic!("{}: no sample refused", case.name));
            (
                t,
                format!(
                    "samples refused: INPUT_REJECTED after {:.2} s",
                    (rejected - onset) as f64 * 1e-9
                ),
            )
        }
        Expect::RateLow => (
            first_nav(nav_health::LDV_RATE_LOW),
            "LDV_RATE_LOW, samples used".to_string(),
        ),
    };
    let flag_ns = flag_ns.unwrap_or_else(|| panic!("{}: never flagged", case.name));
    let deviation = navs
        .iter()
        .filter_map(|n| deviation_m(n, base))
        .fold(0.0, f64::max);
    // Kept when a case fails above: the set's logs and recording say why.
    let _ = std::fs::remove_dir_all(&dir);
    Outcome {
        delay_s: (flag_ns - onset) as f64 * 1e-9,
        deviation_m: deviation,
        note,
    }
}

// After a swap the merge declares the LDV stream silent and lets the IMU go on; the new
// producer's first samples then come out of order, measured up to ~0.65 s before the state.
// Applied there, they had the beam filter exclude both good beams before the fault began;
// the navigators now drop them as stale (`ldvnav_fusion` `stamps`), and no case excludes the
// backward beam any more. In the suite again (25 Dec 2026): 19x on a quiet machine, 7x at
// load 5 (CPU share 0.37), every case flagged within 0.22 s and within 0.89 m of the
// fault-free run (70 s and 182 s). At load 14 (CPU share below the 4x floor) the noise
// burst was once flagged after 1.01-1.88 s and the both-beam dropout once deviated by 274 m:
// a set slower than its replay, which the suite's load 6 does not reach.
#[test]
fn swapped_in_ldv_faults_are_flagged_within_a_second_and_the_error_stays_bounded() {
    let base = baseline();
    let speed = adaptive_speed(MAX_SPEED, MIN_SPEED);
    // One set at a time: two at once at 20× real time overload a 2-core machine, and a live
    // set that cannot keep up is another test.
    let results: Vec<(usize, Outcome)> = CASES
        .iter()
        .enumerate()
        .filter(|(_, c)| {
            // LDVNAV_FAULT_CASES=substring runs only the matching cases.
            std::env::var("LDVNAV_FAULT_CASES").map_or(true, |f| c.name.contains(f.as_str()))
        })
        .map(|(k, c)| (k, inject(k, c, &base, speed)))
        .collect();
    let mut results = results;
    results.sort_by_key(|(k, _)| *k);
    eprintln!("at {speed}× real time");
    eprintln!(
        "| fault (swapped in for ldv-acq) | flagged after [s] | max deviation in {WATCH_S} s [m] | what the filter did |"
    );
    eprintln!("|---|---|---|---|");
    for (k, o) in &results {
        eprintln!(
            "| {} | {:.2} | {:.3} | {} |",
            CASES[*k].name, o.delay_s, o.deviation_m, o.note
        );
    }
    for (k, o) in &results {
        let name = CASES[*k].name;
        assert!(o.delay_s <= 1.0, "{name}: flagged after {:.2} s", o.delay_s);
        assert!(
            o.deviation_m <= MAX_DEVIATION_M,
            "{name}: {:.2} m from the fault-free run",
            o.deviation_m
        );
    }
}
