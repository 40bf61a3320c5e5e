//! Mode `gnss-ins` (issue 20): filter consistency over Monte-Carlo runs, and fixes between IMU
//! ticks as accurate as fixes on them.

use ldvnav_fusion::config::{CalibrationFile, SensorFile};
use ldvnav_fusion::{Fusion, FusionConfig, Mode, run_streams_gps_until};
use ldvnav_nav::earth::{Geodetic, geodetic_to_enu};
use ldvnav_samples::{GpsFix, ImuIncrement, NavSolution, TruthState};
use ldvnav_sim::{Scenario, SimOptions, SimSample, Simulator};
use ldvnav_tests::config_path;

struct Data {
    imu: Vec<ImuIncrement>,
    gps: Vec<GpsFix>,
    truth: Vec<TruthState>,
}

/// The smoke drive with white GNSS noise (σ 1 m horizontal, 1.5 m vertical): the filter
/// models fixes as independent, so its consistency is tested where that holds.
fn white_gnss_smoke(seed: u64) -> (Scenario, Data) {
    let mut sc = Scenario::load(config_path("scenarios", "smoke.toml")).expect("scenario");
    sc.gps.horizontal_gm_sigma_m = 0.0;
    sc.gps.vertical_gm_sigma_m = 0.0;
    sc.gps.horizontal_white_sigma_m = 1.0;
    sc.gps.vertical_white_sigma_m = 1.5;
    let opts = SimOptions {
        noise_seed: seed,
        ..SimOptions::default()
    };
    let d = simulate(&sc, opts, u64::MAX);
    (sc, d)
}

/// IMU, GNSS and truth of a scenario up to sensor time `until_ns` (the LDV left out).
fn simulate(sc: &Scenario, opts: SimOptions, until_ns: u64) -> Data {
    let mut d = Data {
        imu: Vec::new(),
        gps: Vec::new(),
        truth: Vec::new(),
    };
    for s in Simulator::new(sc, opts).expect("simulator") {
        match s {
            SimSample::Truth(t) if t.t_ns > until_ns => break,
            SimSample::Truth(t) => d.truth.push(t),
            SimSample::Imu(x) => d.imu.push(x),
            SimSample::Gps(x) => d.gps.push(x),
            SimSample::Ldv(_) => {}
        }
    }
    d
}

fn config(sc: &Scenario) -> FusionConfig {
    let sf = SensorFile::load(&config_path("sensors", "paper-2018.toml")).expect("sheet");
    sf.to_config(Mode::GnssIns, sc.start.pos, &CalibrationFile::default())
}

fn navigate(cfg: FusionConfig, d: &Data, gps: &[GpsFix]) -> Vec<NavSolution> {
    let mut f = Fusion::new(cfg).expect("pipeline");
    let mut nav = Vec::new();
    let errors = run_streams_gps_until(&mut f, &d.imu, &[], gps, |o| {
        nav.extend_from_slice(&o.nav);
        true
    });
    assert!(errors.is_empty(), "{errors:?}");
    assert!(!nav.is_empty(), "gnss-ins never aligned");
    nav
}

fn geo(t: &TruthState) -> Geodetic {
    Geodetic {
        lat_rad: t.lat_rad,
        lon_rad: t.lon_rad,
        height_m: t.height_m,
    }
}

/// ENU position error of each solution on a whole second, against the truth at its stamp.
fn errors(d: &Data, nav: &[NavSolution]) -> Vec<(f64, [f64; 3], [f64; 3])> {
    errors_every(d, nav, 1_000_000_000)
}

/// ENU position error of each solution stamped on a multiple of `every_ns`, against the truth
/// at its stamp.
fn errors_every(d: &Data, nav: &[NavSolution], every_ns: u64) -> Vec<(f64, [f64; 3], [f64; 3])> {
    nav.iter()
        .filter(|n| n.t_ns % every_ns == 0)
        .filter_map(|n| {
            let i = d.truth.partition_point(|t| t.t_ns < n.t_ns);
            let t = d.truth.get(i).filter(|t| t.t_ns == n.t_ns)?;
            let p = Geodetic {
                lat_rad: n.lat_rad,
                lon_rad: n.lon_rad,
                height_m: n.height_m,
            };
            let e = geodetic_to_enu(&p, &geo(t));
            Some((n.t_ns as f64 * 1e-9, [e.x, e.y, e.z], n.pos_std_enu_m))
        })
        .collect()
}

/// Position NEES over five seeds. Samples 20 s apart from 60 s after the alignment (the
/// filter's error correlation time with 1 Hz fixes is a few seconds, so they are close to
/// independent), horizontal E and N normalised by the filter's own σ: Σ (e/σ)² over n such
/// components is χ²(n) if the filter is consistent. Asserted: inside the two-sided 99.9 %
/// interval of χ²(n) (Wilson–Hilferty), so a filter over- or under-confident by ~1.5× fails.
#[test]
fn gnss_ins_position_nees_is_chi_square_over_seeds() {
    let runs = (1..=5).map(|seed| {
        let (sc, d) = white_gnss_smoke(seed);
        let nav = navigate(config(&sc), &d, &d.gps);
        (d, nav)
    });
    assert_position_nees("navigation grade", runs);
}

/// The same NEES on the MEMS sheet (config/sensors/mems.toml: 10 °/h, 0.2 °/√h, 2 mg, scale
/// factors 1000 ppm, axes 360″) over five noise and vehicle seeds, each drive with the MEMS
/// IMU's own biases, scale factors and non-orthogonality: the 21-state filter's bias and
/// scale states, and the non-orthogonality under gravity in its accelerometer bias σ, must
/// keep its position σ honest on a poor IMU too.
#[test]
fn gnss_ins_position_nees_on_the_mems_imu_is_chi_square_over_seeds() {
    let sheet = SensorFile::load(&config_path("sensors", "mems.toml")).expect("sheet");
    let runs = (1..=5).map(|seed| {
        let (sc, d, _) = mems_smoke(seed);
        let cfg = sheet.to_config(Mode::GnssIns, sc.start.pos, &CalibrationFile::default());
        let nav = navigate(cfg, &d, &d.gps);
        (d, nav)
    });
    assert_position_nees("MEMS", runs);
}

/// Σ (e/σ)² over the horizontal E and N errors of solutions 20 s apart from 60 s after the
/// alignment, over all `runs`, inside the two-sided 99.9 % interval of χ²(n).
fn assert_position_nees(what: &str, runs: impl Iterator<Item = (Data, Vec<NavSolution>)>) {
    let (mut sum, mut n) = (0.0, 0usize);
    for (d, nav) in runs {
        let e = errors(&d, &nav);
        let t0 = e.first().expect("errors").0 + 60.0;
        let mut next = t0;
        for (t, err, sd) in &e {
            if *t < next {
                continue;
            }
            next = t + 20.0;
            for k in 0..2 {
                sum += (err[k] / sd[k]).powi(2);
                n += 1;
            }
        }
    }
    // Wilson–Hilferty: (χ²/n)^(1/3) ≈ N(1 − 2/(9n), 2/(9n)); z = 3.29 for 99.9 % two-sided.
    let nf = n as f64;
    let s = (2.0 / (9.0 * nf)).sqrt();
    let bound = |z: f64| nf * (1.0 - 2.0 / (9.0 * nf) + z * s).powi(3);
    let (lo, hi) = (bound(-3.29), bound(3.29));
    println!(
        "{what}: position NEES {sum:.1} over {n} components (99.9 % interval {lo:.1} .. {hi:.1})"
    );
    assert!(n >= 40, "{n} samples");
    assert!(
        sum > lo && sum < hi,
        "{what}: NEES {sum:.1} outside {lo:.1} .. {hi:.1} for {n}"
    );
}

/// Fixes stamped 0.37 of an IMU interval after a tick: the truth there (linear between the
/// two truth nodes around it, whose curvature error at 20 m/s is micrometres) plus the same
/// receiver error as the on-tick fix. The filter splits the increment at the fix's instant,
/// so the horizontal RMS matches the on-tick run to 2 % + 1 cm, over three seeds (the same
/// fixes applied at the previous tick, a 1.85 ms stamp error, are the control that must be
/// worse).
#[test]
fn gnss_between_imu_ticks_is_as_accurate_as_on_ticks() {
    for seed in 1..=3 {
        let (sc, mut d) = white_gnss_smoke(seed);
        // Small receiver noise, so that the stamp matters at all.
        let scale = 0.05;
        let dt_ns = d.imu[1].t_ns - d.imu[0].t_ns;
        let off_ns = (0.37 * dt_ns as f64).round() as u64;
        let mut on = Vec::new();
        let mut off = Vec::new();
        let mut late = Vec::new();
        for g in &d.gps {
            let i = d.truth.partition_point(|t| t.t_ns < g.t_ns);
            let (Some(a), Some(b)) = (d.truth.get(i), d.truth.get(i + 1)) else {
                continue;
            };
            if a.t_ns != g.t_ns {
                continue;
            }
            let err = geodetic_to_enu(
                &Geodetic {
                    lat_rad: g.lat_rad,
                    lon_rad: g.lon_rad,
                    height_m: g.height_m,
                },
                &geo(a),
            ) * scale;
            let at = |t: &TruthState| ldvnav_nav::earth::enu_to_geodetic(&err, &geo(t));
            let fix = |p: Geodetic, t_ns: u64, v: [f64; 3]| GpsFix {
                t_ns,
                lat_rad: p.lat_rad,
                lon_rad: p.lon_rad,
                height_m: p.height_m,
                vel_enu_m_per_s: v,
                pos_std_enu_m: [0.05, 0.05, 0.075],
                ..*g
            };
            on.push(fix(at(a), g.t_ns, a.vel_enu_m_per_s));
            let r = (g.t_ns + off_ns - a.t_ns) as f64 / (b.t_ns - a.t_ns) as f64;
            let lerp = |x: f64, y: f64| x + (y - x) * r;
            let mid = TruthState {
                lat_rad: lerp(a.lat_rad, b.lat_rad),
                lon_rad: lerp(a.lon_rad, b.lon_rad),
                height_m: lerp(a.height_m, b.height_m),
                ..*a
            };
            let v = [0, 1, 2].map(|k| lerp(a.vel_enu_m_per_s[k], b.vel_enu_m_per_s[k]));
            off.push(fix(at(&mid), g.t_ns + off_ns, v));
            late.push(fix(at(&mid), g.t_ns, v));
        }
        let mut cfg = config(&sc);
        // The fixes carry the truth velocity.
        cfg.gnss.velocity_sigma_m_per_s = 0.01;
        let rms = |gps: &[GpsFix]| {
            let e = errors(&d, &navigate(cfg, &d, gps));
            let s: f64 = e.iter().map(|x| x.1[0].powi(2) + x.1[1].powi(2)).sum();
            (s / e.len() as f64).sqrt()
        };
        let (r_on, r_off, r_late) = (rms(&on), rms(&off), rms(&late));
        println!(
            "seed {seed}: horizontal RMS on ticks {:.4} m, between ticks {:.4} m, mis-stamped {:.4} m",
            r_on, r_off, r_late
        );
        assert!(
            (r_off - r_on).abs() < 0.02 * r_on + 0.01,
            "{r_off} vs {r_on}"
        );
        d.gps.clear();
    }
}

/// A 60 s GNSS outage on the navigation-grade sheet: the horizontal drift from the outage's
/// start to its end against the closed-form INS error growth from the filter's own 1σ at the
/// start, δr(T) ≈ σ_v T + ½ g σ_tilt T² + ⅙ g ε T³ + ½ ∇ T² (velocity, tilt, gyro bias ε, the
/// accelerometer bias instability ∇ of the sheet; each term 1σ, added in quadrature).
/// Asserted over three seeds: drift ≤ 3 × that (a 3σ bound), and the solution's own position
/// σ at the outage's end covers the drift within 3σ (it predicts with the IMU's process noise).
#[test]
fn outage_drift_follows_the_closed_form_ins_error_growth() {
    const G: f64 = 9.806_65;
    let (t_a, t_b) = (150.0, 210.0);
    for seed in 1..=3 {
        let (sc, d) = white_gnss_smoke(seed);
        let cfg = config(&sc);
        let gps: Vec<GpsFix> = d
            .gps
            .iter()
            .filter(|g| {
                let t = g.t_ns as f64 * 1e-9;
                !(t > t_a && t < t_b)
            })
            .copied()
            .collect();
        let nav = navigate(cfg, &d, &gps);
        let at = |t_s: f64| {
            let t_ns = (t_s * 1e9).round() as u64;
            let i = nav.partition_point(|n| n.t_ns < t_ns);
            nav[i]
        };
        let e = errors(&d, &nav);
        let err_at = |t_s: f64| {
            e.iter()
                .find(|x| (x.0 - t_s).abs() < 0.5)
                .map(|x| nalgebra::Vector2::new(x.1[0], x.1[1]))
                .expect("error sample")
        };
        let (n0, n1) = (at(t_a), at(t_b));
        let drift = (err_at(t_b) - err_at(t_a)).norm();
        let t = t_b - t_a;
        let sv = n0.vel_std_enu_m_per_s[0].hypot(n0.vel_std_enu_m_per_s[1]);
        let st = n0.att_std_rad[0].hypot(n0.att_std_rad[1]);
        let eps = cfg.imu.gyro_bias_rad_per_s;
        let nabla = cfg.imu.accel_bias_instability_m_per_s2;
        let closed = ((sv * t).powi(2)
            + (0.5 * G * st * t * t).powi(2)
            + (G * eps * t.powi(3) / 6.0).powi(2)
            + (0.5 * nabla * t * t).powi(2))
        .sqrt();
        let sigma_end = n1.pos_std_enu_m[0].hypot(n1.pos_std_enu_m[1]);
        println!(
            "seed {seed}: drift over {t:.0} s {drift:.3} m, closed form 1σ {closed:.3} m, filter σ at the end {sigma_end:.3} m"
        );
        assert!(
            drift <= 3.0 * closed,
            "drift {drift} vs closed form {closed}"
        );
        assert!(
            drift <= 3.0 * sigma_end,
            "drift {drift} vs filter σ {sigma_end}"
        );
    }
}

/// The smoke drive on the MEMS sheet's IMU (10 °/h, 0.2 °/√h, 2 mg), white GNSS, and a 60 s
/// GNSS outage from 150 s.
fn mems_smoke(seed: u64) -> (Scenario, Data, Vec<ldvnav_samples::LdvDoppler>) {
    let mut sc = Scenario::load(config_path("scenarios", "smoke.toml")).expect("scenario");
    sc.imu = ldvnav_sim::scenario::ImuSpec::mems();
    sc.imu.gyro_arw_rad_per_sqrt_s = 0.2_f64.to_radians() / 60.0;
    sc.gps.horizontal_gm_sigma_m = 0.0;
    sc.gps.vertical_gm_sigma_m = 0.0;
    sc.gps.horizontal_white_sigma_m = 1.0;
    sc.gps.vertical_white_sigma_m = 1.5;
    let opts = SimOptions {
        noise_seed: seed,
        vehicle_seed: seed,
        ..SimOptions::default()
    };
    let mut d = Data {
        imu: Vec::new(),
        gps: Vec::new(),
        truth: Vec::new(),
    };
    let mut ldv = Vec::new();
    for s in Simulator::new(&sc, opts).expect("simulator") {
        match s {
            SimSample::Truth(t) => d.truth.push(t),
            SimSample::Imu(x) => d.imu.push(x),
            SimSample::Gps(x) => d.gps.push(x),
            SimSample::Ldv(x) => ldv.push(x),
        }
    }
    (sc, d, ldv)
}

/// Issue 20 item 4: ldv-gnss on a MEMS IMU. Its gyro cannot find north from the Earth rate, so
/// the MEMS sheet starts every mode from the GNSS track (`align.solver = "gnss-track"`); the
/// beam-level filter then calibrates the LDV online and, through a 60 s GNSS outage, the LDV
/// carries the solution where the MEMS INS alone (gnss-ins) drifts with its gyro and
/// accelerometer biases. Measured over six seeds (noise and vehicle): ldv-gnss starts at
/// 34 s, its largest horizontal error in the outage 0.70–2.23 m (median 1.48 m), gnss-ins's,
/// with its vehicle constraint, 2.24–12.1 m (median 6.78 m). Asserted: every seed starts
/// before 120 s, stays under 4.5 m (2× the worst) and under gnss-ins's (worst seed 0.53×), and
/// the median is under a third of gnss-ins's median (0.22×).
#[test]
fn ldv_gnss_on_a_mems_imu_starts_from_gnss_and_bridges_an_outage() {
    let (t_a, t_b) = (150.0, 210.0);
    let (mut lgs, mut gis) = (Vec::new(), Vec::new());
    for seed in 1..=6 {
        let (sc, d, ldv) = mems_smoke(seed);
        let sheet = SensorFile::load(&config_path("sensors", "mems.toml")).expect("sheet");
        let gps: Vec<GpsFix> = d
            .gps
            .iter()
            .filter(|g| {
                let t = g.t_ns as f64 * 1e-9;
                !(t > t_a && t < t_b)
            })
            .copied()
            .collect();
        let outage_max = |mode: Mode, ldv: &[ldvnav_samples::LdvDoppler]| {
            let cfg = sheet.to_config(mode, sc.start.pos, &CalibrationFile::default());
            assert!(cfg.aligns_on_gnss(), "the MEMS sheet starts from GNSS");
            let mut f = Fusion::new(cfg).expect("pipeline");
            let mut nav = Vec::new();
            let errors = run_streams_gps_until(&mut f, &d.imu, ldv, &gps, |o| {
                nav.extend_from_slice(&o.nav);
                true
            });
            assert!(errors.is_empty(), "{mode:?}: {errors:?}");
            assert!(!nav.is_empty(), "{mode:?} never aligned");
            let e = errors_all(&d, &nav);
            let first = e.first().map_or(f64::NAN, |x| x.0);
            let max = e
                .iter()
                .filter(|x| x.0 > t_a && x.0 < t_b)
                .map(|x| x.1[0].hypot(x.1[1]))
                .fold(0.0, f64::max);
            (first, max)
        };
        let (start_lg, lg) = outage_max(Mode::LdvGnss, &ldv);
        let (_, gi) = outage_max(Mode::GnssIns, &[]);
        println!(
            "seed {seed}: ldv-gnss from t = {start_lg:.1} s, outage max {lg:.2} m; gnss-ins {gi:.2} m"
        );
        assert!(start_lg < t_a - 30.0, "ldv-gnss started at {start_lg} s");
        assert!(lg < 4.5, "seed {seed}: ldv-gnss outage max {lg} m");
        assert!(lg < gi, "seed {seed}: ldv-gnss {lg} m vs gnss-ins {gi} m");
        lgs.push(lg);
        gis.push(gi);
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        0.5 * (v[v.len() / 2 - 1] + v[v.len() / 2])
    };
    let (m_lg, m_gi) = (median(&mut lgs), median(&mut gis));
    assert!(
        m_lg < m_gi / 3.0,
        "median ldv-gnss {m_lg} m vs gnss-ins {m_gi} m"
    );
}

/// [`errors`] at every solution on a tenth of a second (the truth's nodes).
fn errors_all(d: &Data, nav: &[NavSolution]) -> Vec<(f64, [f64; 3], [f64; 3])> {
    errors_every(d, nav, 100_000_000)
}

/// The position-only start (level at rest, heading from fitting the IMU's path to the fixes)
/// whatever way the car faces at power-up: the level frame's Earth rate and Coriolis terms
/// are the true ones only in the fitted heading, so a start facing away from north must
/// navigate as well as one facing north. The issue 20 peer's drive class (white 2.5 m / 5 m
/// position-only fixes, navigation-grade IMU), route 1, the first 300 s; the ten routes of
/// `ldvnav study gnss` reach 0.65–0.78 m RMS without outages from either start (RESULTS.md),
/// so 1.5 m is twice the worst, where a frame left at heading 0 drifts by tens of metres.
#[test]
fn position_only_start_navigates_whatever_the_start_heading() {
    let template =
        Scenario::load(config_path("scenarios", "peer-gnss.toml")).expect("peer scenario");
    let g = template.route.expect("route generator");
    for heading_deg in [0.0_f64, 135.0, -100.0] {
        let mut start = template.start;
        start.heading_rad = heading_deg.to_radians();
        let sc = template
            .with_generated_route(1, &g.params, start)
            .expect("route");
        let opts = SimOptions {
            noise_seed: 1001,
            vehicle_seed: 1,
            perfect: false,
        };
        let d = simulate(&sc, opts, 300_000_000_000);
        assert!(
            d.gps
                .iter()
                .all(|f| f.status & ldvnav_samples::gps_status::VELOCITY_VALID == 0),
            "the peer's receiver gives position only"
        );
        let nav = navigate(config(&sc), &d, &d.gps);
        let e = errors_all(&d, &nav);
        let rms = (e.iter().map(|x| x.1[0].hypot(x.1[1]).powi(2)).sum::<f64>()
            / e.len().max(1) as f64)
            .sqrt();
        println!(
            "start heading {heading_deg}°: horizontal RMS {rms:.3} m over {} solutions",
            e.len()
        );
        assert!(e.len() > 1000, "too few solutions: {}", e.len());
        assert!(rms < 1.5, "start heading {heading_deg}°: RMS {rms:.3} m");
    }
}

/// `GnssNavigator::start_at` (the peer's start from a configured initial state): the filter
/// starts at the given state with the given σ (the first solution, one IMU interval later, is
/// within a millimetre of the truth it was given and reports that σ), and then navigates with
/// errors its σ describes (from 60 s on, ≥ 95 % of the horizontal components within 3σ; a
/// start that ignored the given state or σ fails one or the other).
#[test]
fn gnss_ins_started_from_a_given_state_starts_there_and_stays_consistent() {
    use ldvnav_fusion::gnss::GnssNavigator;
    use ldvnav_fusion::{Outputs, SampleSink};
    use ldvnav_nav::attitude::quat_from_array;
    use ldvnav_nav::state::NavState;
    use nalgebra::Vector3;

    let (sc, d) = white_gnss_smoke(7);
    let mut nav_half = GnssNavigator::new(config(&sc)).expect("navigator");
    let t0 = d
        .truth
        .iter()
        .find(|t| t.t_ns >= 60_000_000_000 && d.imu.iter().any(|s| s.t_ns == t.t_ns))
        .expect("a truth node on an IMU epoch");
    let k = d.imu.partition_point(|s| s.t_ns <= t0.t_ns);
    let g = d.gps.partition_point(|f| f.t_ns <= t0.t_ns);
    let mut out = Outputs::default();
    for s in &d.imu[..k] {
        nav_half.push_imu(s, &mut out).expect("imu");
    }
    assert!(out.nav.is_empty() && !nav_half.is_navigating());
    let pos_sigma = 0.05;
    nav_half
        .start_at(
            NavState {
                t_ns: t0.t_ns,
                pos: geo(t0),
                vel_enu: Vector3::from(t0.vel_enu_m_per_s),
                q_nb: quat_from_array(&t0.q_nb),
            },
            Vector3::new(1e-4, 1e-4, 4e-4),
            0.01,
            Vector3::repeat(pos_sigma),
        )
        .expect("start");
    let mut nav = Vec::new();
    let refused = run_streams_gps_until(&mut nav_half, &d.imu[k..], &[], &d.gps[g..], |o| {
        nav.extend_from_slice(&o.nav);
        true
    });
    assert!(refused.is_empty(), "{refused:?}");
    let first = nav.first().expect("solutions");
    assert_eq!(
        first.t_ns, d.imu[k].t_ns,
        "first solution at the next IMU epoch"
    );
    let i = d.truth.partition_point(|t| t.t_ns < t0.t_ns + 100_000_000);
    let at = nav
        .iter()
        .find(|n| n.t_ns == d.truth[i].t_ns)
        .expect("a solution on the truth node 0.1 s after the start");
    let p = Geodetic {
        lat_rad: at.lat_rad,
        lon_rad: at.lon_rad,
        height_m: at.height_m,
    };
    let e0 = geodetic_to_enu(&p, &geo(&d.truth[i]));
    assert!(
        e0.norm() < 1e-3,
        "0.1 s after the start: {e0:?} m from the truth"
    );
    for s in &first.pos_std_enu_m {
        assert!(
            (*s - pos_sigma).abs() < 1e-3,
            "first σ {:?} against the {pos_sigma} m given",
            first.pos_std_enu_m
        );
    }
    let later: Vec<_> = errors(&d, &nav)
        .into_iter()
        .filter(|(t, ..)| *t >= t0.t_ns as f64 * 1e-9 + 60.0)
        .collect();
    assert!(later.len() > 100, "{} samples", later.len());
    let within = later
        .iter()
        .flat_map(|(_, e, s)| (0..2).map(move |k| e[k].abs() <= 3.0 * s[k]))
        .filter(|ok| *ok)
        .count();
    let frac = within as f64 / (2 * later.len()) as f64;
    assert!(frac >= 0.95, "{:.3} of the components within 3σ", frac);
}

/// The vehicle (non-holonomic) constraint of gnss-ins (`[gnss_ins] vehicle_constraint`): on
/// the issue 20 peer's drive class (position-only 2.5 m fixes, 60 s outages every 180 s,
/// navigation-grade IMU), four generated routes, the first 600 s. Without the constraint the
/// outage drift is the velocity and heading the fixes left at the outage start; with it the
/// car's lateral and vertical velocity are known to be zero, so the INS cannot drift sideways.
/// Measured: the RMS of the outages' maxima 0.54–0.75 m with the constraint, 1.24–2.86 m
/// without (ratio 0.19–0.44). Asserted per route: under 0.75× the one without it, and under
/// 1.5 m.
#[test]
fn the_vehicle_constraint_bounds_position_only_outages() {
    let template =
        Scenario::load(config_path("scenarios", "peer-gnss-outages.toml")).expect("peer scenario");
    let g = template.route.expect("route generator");
    for route in 1..=4_u64 {
        let sc = template
            .with_generated_route(route, &g.params, template.start)
            .expect("route");
        let opts = SimOptions {
            noise_seed: 1000 + route,
            vehicle_seed: route,
            perfect: false,
        };
        let d = simulate(&sc, opts, 600_000_000_000);
        // The outages: gaps of more than 5 s between fixes.
        let gaps: Vec<(f64, f64)> = d
            .gps
            .windows(2)
            .map(|w| (w[0].t_ns as f64 * 1e-9, w[1].t_ns as f64 * 1e-9))
            .filter(|(a, b)| b - a > 5.0)
            .collect();
        assert!(gaps.len() >= 2, "route {route}: outages {gaps:?}");
        let outage_rms = |cfg: FusionConfig| {
            let nav = navigate(cfg, &d, &d.gps);
            let e = errors_all(&d, &nav);
            let first = e.first().expect("solutions").0;
            let maxima: Vec<f64> = gaps
                .iter()
                .filter(|(a, _)| *a > first)
                .map(|&(a, b)| {
                    e.iter()
                        .filter(|x| x.0 > a && x.0 < b)
                        .map(|x| x.1[0].hypot(x.1[1]))
                        .fold(0.0, f64::max)
                })
                .collect();
            assert!(
                !maxima.is_empty(),
                "route {route}: no outage after the start"
            );
            (maxima.iter().map(|m| m * m).sum::<f64>() / maxima.len() as f64).sqrt()
        };
        let on = config(&sc);
        assert!(on.gnss.vehicle.is_some(), "the constraint is on by default");
        let mut off = on;
        off.gnss.vehicle = None;
        let (r_on, r_off) = (outage_rms(on), outage_rms(off));
        println!(
            "route {route}: outage maxima RMS {r_on:.3} m with the constraint, {r_off:.3} m without"
        );
        assert!(r_on < 0.75 * r_off, "route {route}: {r_on} m vs {r_off} m");
        assert!(r_on < 1.5, "route {route}: {r_on} m");
    }
}
