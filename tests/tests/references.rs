//! The Earth model and the LDV forward model against independent implementations
//! (tests/python/references.py): pymap3d's WGS-84 geodesy (pinned in
//! tools/python-requirements.txt), normal gravity from WGS-84's published constants (Somigliana's
//! a/b form, and the exact normal field of the level ellipsoid for the height dependence), the
//! transport rate from finite differences of ECEF positions, and the beam Doppler computed in
//! Python from the documented frames. The simulator's truth and the filter share
//! `ldvnav_nav::earth` and `ldvnav_nav::ldv`, so an error there would cancel in every navigation
//! test; here it cannot. Needs tools/setup-python.sh.

use std::io::Write;
use std::process::{Command, Stdio};

use ldvnav_nav::earth::{self, Geodetic};
use ldvnav_sim::{Scenario, SimOptions, SimSample, Simulator, VehicleParams};
use ldvnav_tests::{config_path, python, repo_root};
use nalgebra::Vector3;
use serde_json::{Value, json};

/// Runs tests/python/references.py `cmd` with `req` on stdin; its JSON answer.
fn reference(cmd: &str, req: &Value) -> Value {
    let script = repo_root().join("tests/python/references.py");
    let mut child = Command::new(python())
        .arg(script)
        .arg(cmd)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("cannot start the Python references");
    child
        .stdin
        .take()
        .expect("stdin")
        .write_all(req.to_string().as_bytes())
        .expect("write the request");
    let out = child.wait_with_output().expect("python references");
    assert!(
        out.status.success(),
        "references.py {cmd} failed (is pymap3d installed? tools/setup-python.sh): {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("references.py prints one JSON object")
}

fn f(v: &Value) -> f64 {
    v.as_f64().expect("a number")
}

fn vec3(v: &Value) -> Vector3<f64> {
    Vector3::new(f(&v[0]), f(&v[1]), f(&v[2]))
}

const LATITUDES_DEG: [f64; 7] = [0.0, 30.0, 45.0, 60.0, 80.0, -45.0, -80.0];
const HEIGHTS_M: [f64; 5] = [-100.0, 0.0, 100.0, 1000.0, 10_000.0];
const LONGITUDES_DEG: [f64; 5] = [-170.0, -60.0, 0.0, 112.9, 179.5];

/// Every latitude × height, with a longitude and an ENU velocity that vary along the grid.
fn grid() -> Vec<(Geodetic, Vector3<f64>)> {
    let mut out = Vec::new();
    for (i, lat) in LATITUDES_DEG.iter().enumerate() {
        for (j, h) in HEIGHTS_M.iter().enumerate() {
            let lon = LONGITUDES_DEG[(i + j) % LONGITUDES_DEG.len()];
            let k = (i * HEIGHTS_M.len() + j) as f64;
            // A car's speed in every direction: 8–25 m/s, with some climb.
            let dir = 0.7 * k;
            let speed = 8.0 + (k * 1.3) % 17.0;
            let v = Vector3::new(speed * dir.sin(), speed * dir.cos(), 0.3 * (k * 0.9).sin());
            out.push((Geodetic::from_deg(*lat, lon, *h), v));
        }
    }
    out
}

/// The "earth" reference for every grid point.
fn earth_reference(pts: &[(Geodetic, Vector3<f64>)]) -> Value {
    let req = json!({
        "origin": {"lat_deg": 45.0, "lon_deg": 10.0, "height_m": 100.0},
        // Finite-difference half step of the transport rate [s]: 80–250 m of travel, where the
        // O((ω dt)²) truncation is ~1e-10 of the rate and the geodetic round-off ~1e-8.
        "dt_s": 10.0,
        "points": pts.iter().map(|(p, v)| json!({
            "lat_deg": p.lat_rad.to_degrees(),
            "lon_deg": p.lon_rad.to_degrees(),
            "height_m": p.height_m,
            "vel_enu": [v.x, v.y, v.z],
            "ecef": earth::geodetic_to_ecef(p).as_slice(),
        })).collect::<Vec<_>>(),
    });
    reference("earth", &req)
}

/// The simulator's own geodesy (the independent truth model's, `ldvnav_sim::geodesy`) against
/// pymap3d and the Python normal field, on the same grid.
#[test]
fn simulator_geodesy_matches_pymap3d() {
    use ldvnav_sim::geodesy;
    let pts = grid();
    let ans = earth_reference(&pts);
    let mut worst_g = 0.0f64;
    for ((p, _), r) in pts.iter().zip(ans["points"].as_array().expect("points")) {
        let at = format!("lat {:.0}° h {} m", p.lat_rad.to_degrees(), p.height_m);
        let x = geodesy::ecef(p.lat_rad, p.lon_rad, p.height_m);
        let x_py = vec3(&r["ecef"]);
        assert!((x - x_py).norm() < 1e-6, "{at}: ECEF {x:?} vs {x_py:?}");
        // pymap3d's ECEF point back through the simulator's Heikkinen conversion.
        let (lat, lon, h) = geodesy::geodetic(&x_py);
        let back = geodesy::ecef(lat, lon, h);
        assert!(
            (back - x_py).norm() < 1e-6,
            "{at}: geodetic of ECEF off by {} m",
            (back - x_py).norm()
        );
        assert!((h - p.height_m).abs() < 1e-6, "{at}: height {h}");
        let c = geodesy::ecef_to_enu(p.lat_rad, p.lon_rad);
        for i in 0..3 {
            for j in 0..3 {
                let d = (c[(i, j)] - f(&r["c_en"][i][j])).abs();
                assert!(d < 1e-14, "{at}: C_e^n[{i}][{j}] differs by {d}");
            }
        }
        // The same field written twice (here in Rust, there in Python): round-off, 1e-12 of g.
        let g = c * geodesy::normal_gravity(&x);
        let d = (g - vec3(&r["gravity_enu"])).norm();
        worst_g = worst_g.max(d);
        assert!(d < 1e-11, "{at}: normal gravity {g:?} differs by {d} m/s²");
    }
    println!("simulator geodesy: worst normal-gravity difference {worst_g:.2e} m/s²");
}

#[test]
fn earth_model_matches_pymap3d_and_published_gravity() {
    let pts = grid();
    let origin = Geodetic::from_deg(45.0, 10.0, 100.0);
    let ans = earth_reference(&pts);
    let omega_published = f(&ans["omega_rad_per_s"]);
    let mut worst = [0.0f64; 8];
    for ((p, v), r) in pts.iter().zip(ans["points"].as_array().expect("points")) {
        let at = format!(
            "lat {:.0}° lon {:.1}° h {} m",
            p.lat_rad.to_degrees(),
            p.lon_rad.to_degrees(),
            p.height_m
        );
        // Geodetic → ECEF: both closed form, so agreement to round-off (1e-9 m at 6e6 m).
        let d_ecef = (earth::geodetic_to_ecef(p) - vec3(&r["ecef"])).norm();
        assert!(d_ecef < 1e-6, "{at}: ECEF differs by {d_ecef} m");
        // ECEF → geodetic of our ECEF point (pymap3d's own iteration): 1e-6 m in position.
        let g = &r["geodetic_of_ecef"];
        let q = earth::ecef_to_geodetic(&earth::geodetic_to_ecef(p));
        let (rm, rn) = earth::radii(p.lat_rad);
        let d_lat = (q.lat_rad - f(&g[0]).to_radians()).abs() * (rm + p.height_m);
        let d_lon = (q.lon_rad - f(&g[1]).to_radians()).abs() * (rn + p.height_m);
        let d_h = (q.height_m - f(&g[2])).abs();
        assert!(
            d_lat < 1e-6 && d_lon < 1e-6 && d_h < 1e-6,
            "{at}: ECEF→geodetic differs by {d_lat} m N, {d_lon} m E, {d_h} m up"
        );
        // Radii: closed forms of the same ellipsoid, relative round-off.
        let e_rm = (rm / f(&r["meridian_m"]) - 1.0).abs();
        let e_rn = (rn / f(&r["prime_vertical_m"]) - 1.0).abs();
        assert!(
            e_rm < 1e-13 && e_rn < 1e-13,
            "{at}: radii off by {e_rm}, {e_rn} (relative)"
        );
        // Normal gravity. On the ellipsoid: Somigliana from the published γ_e, γ_p; the sheet's
        // k = (bγ_p − aγ_e)/(aγ_e) carries 12 digits, which is 6e-11 m/s² at the pole. Above and
        // below it: the exact normal field; the second-order height series of TR8350.2 eq 4-3
        // leaves 1e-10 m/s² per metre of height (its linear coefficient is first order in f),
        // 7e-7 m/s² at 10 km (measured), so 1.2e-10 |h| + 2e-10.
        let g_py = vec3(&r["gravity_enu"]);
        let g_nav = earth::gravity_enu(p.lat_rad, p.height_m);
        if p.height_m == 0.0 {
            let d = (earth::normal_gravity(p.lat_rad, 0.0) - f(&r["somigliana"])).abs();
            assert!(d < 2e-10, "{at}: Somigliana differs by {d} m/s²");
            worst[0] = worst[0].max(d);
        }
        let d_up = (g_nav.z - g_py.z).abs();
        let tol = 2e-10 + 1.2e-10 * p.height_m.abs();
        assert!(
            d_up < tol,
            "{at}: normal gravity differs by {d_up} m/s² (tolerance {tol})"
        );
        worst[1] = worst[1].max(d_up / tol);
        // The navigation frame's gravity is along −up: the true normal field leans north off
        // the ellipsoid (−8e-9 s⁻² · h · sin 2L) and has no east part. Checked here so that the
        // neglect stays as small as it is documented to be (1e-7 m/s² per 10 m, 0.01 µrad).
        assert!(
            g_py.x.abs() < 1e-12,
            "{at}: the reference field has an east part"
        );
        assert!(
            g_py.y.abs() < 1e-9 + 9e-9 * p.height_m.abs(),
            "{at}: north component {} m/s²",
            g_py.y
        );
        // Earth rate: the nav crate's Ω is the original WGS-84 7.2921151467e-5 rad/s, the
        // published defining value 7.292115e-5: 1.5e-12 rad/s apart.
        let d_ie = (earth::omega_ie_enu(p.lat_rad) - vec3(&r["omega_ie_enu"])).norm();
        assert!(d_ie < 3e-12, "{at}: Earth rate differs by {d_ie} rad/s");
        assert!((earth::OMEGA_IE_RAD_PER_S - omega_published).abs() < 3e-12);
        // C_e^n: element by element, round-off.
        let c = earth::c_en(p);
        for i in 0..3 {
            for j in 0..3 {
                let d = (c[(i, j)] - f(&r["c_en"][i][j])).abs();
                assert!(d < 1e-14, "{at}: C_e^n[{i}][{j}] differs by {d}");
            }
        }
        // ENU of the point from the origin (up to 1e7 m away): 1e-6 m.
        let d_enu = (earth::geodetic_to_enu(p, &origin) - vec3(&r["enu_from_origin"])).norm();
        assert!(
            d_enu < 1e-6,
            "{at}: ENU from the origin differs by {d_enu} m"
        );
        let back = earth::enu_to_geodetic(&vec3(&r["enu_from_origin"]), &origin);
        let d_back = (earth::geodetic_to_ecef(&back) - earth::geodetic_to_ecef(p)).norm();
        assert!(d_back < 1e-6, "{at}: ENU → geodetic off by {d_back} m");
        // Transport rate and geodetic rates against central differences of ECEF positions
        // (10 s of travel): 2e-12 rad/s absolute, which is 1e-6 of the rate, while swapping
        // R_M and R_N changes it by 2e-4 (80°) to 7e-3 (equator) and a sign all of it.
        let w = earth::omega_en_enu(p, v);
        let w_py = vec3(&r["omega_en_enu"]);
        let d_en = (w - w_py).norm();
        assert!(
            d_en < 2e-12,
            "{at}: transport rate {w:?} vs {w_py:?} ({d_en} rad/s)"
        );
        worst[2] = worst[2].max(d_en);
        let rate = earth::geodetic_rate(p, v);
        let rate_py = vec3(&r["geodetic_rate"]);
        assert!(
            (rate.x - rate_py.x).abs() < 2e-12
                && (rate.y - rate_py.y).abs() < 2e-12 / p.lat_rad.cos()
                && (rate.z - rate_py.z).abs() < 1e-6,
            "{at}: geodetic rate {rate:?} vs {rate_py:?}"
        );
    }
    println!(
        "worst: Somigliana {:.2e} m/s², gravity {:.2} of its tolerance, transport rate {:.2e} rad/s",
        worst[0], worst[1], worst[2]
    );
}

/// The simulator's beam frequencies (the forward model `ldvnav_nav::ldv::LdvGeometry::doppler_hz`
/// on the lever-arm velocity the truth gives) against the same Doppler computed in Python from
/// the truth (attitude, velocity, angular rate) and the documented frames, on a perfect-sensor
/// smoke drive with a mounting, a lever arm and two beam scale errors.
#[test]
fn ldv_forward_model_matches_independent_doppler() {
    let sc = Scenario::load(config_path("scenarios", "smoke.toml")).expect("smoke scenario");
    let vehicle = VehicleParams {
        ldv_mount_yaw_rad: 0.6f64.to_radians(),
        ldv_mount_pitch_rad: -0.35f64.to_radians(),
        ldv_mount_roll_rad: 0.25f64.to_radians(),
        ldv_scale_error: [0.0031, -0.0017],
        ..VehicleParams::default()
    };
    let opts = SimOptions {
        perfect: true,
        ..SimOptions::default()
    };
    let sim = Simulator::with_vehicle(&sc, opts, vehicle).expect("simulator");
    // Truth at each IMU epoch, LDV samples on the epochs they share with it.
    let mut truth = std::collections::HashMap::new();
    let mut pairs = Vec::new();
    for s in sim {
        if s.t_ns() > 120_000_000_000 {
            break;
        }
        match s {
            SimSample::Truth(t) => {
                truth.insert(t.t_ns, t);
            }
            SimSample::Ldv(l) => {
                if let Some(t) = truth.get(&l.t_ns) {
                    pairs.push((*t, l));
                }
            }
            _ => {}
        }
    }
    let moving: Vec<_> = pairs
        .iter()
        .filter(|(_, l)| {
            l.status & ldvnav_samples::ldv_status::BOTH_VALID
                == ldvnav_samples::ldv_status::BOTH_VALID
        })
        .collect();
    assert!(
        moving.len() > 5000,
        "only {} LDV samples on truth epochs while moving",
        moving.len()
    );
    let g = sc.ldv.geometry;
    let lever = sc.ldv.lever_arm_b_m;
    let req = json!({
        "wavelength_m": g.wavelength_m,
        "inclination_deg": g.inclination_rad.to_degrees(),
        "lever_arm_b_m": [lever.x, lever.y, lever.z],
        "mounting_rad": {
            "yaw": vehicle.ldv_mount_yaw_rad,
            "pitch": vehicle.ldv_mount_pitch_rad,
            "roll": vehicle.ldv_mount_roll_rad,
        },
        "scale_error": vehicle.ldv_scale_error,
        "samples": moving.iter().map(|(t, _)| json!({
            "t_ns": t.t_ns,
            "lat_rad": t.lat_rad,
            "lon_rad": t.lon_rad,
            "height_m": t.height_m,
            "q_nb": t.q_nb,
            "vel_enu": t.vel_enu_m_per_s,
            "omega_ib_b": t.omega_ib_b_rad_per_s,
        })).collect::<Vec<_>>(),
    });
    let ans = reference("ldv", &req);
    let mut worst = 0.0f64;
    let mut largest_lever = 0.0f64;
    for ((t, l), r) in moving
        .iter()
        .zip(ans["samples"].as_array().expect("samples"))
    {
        let f_py = &r["doppler_hz"];
        for (k, f_sim) in [l.doppler_fwd_hz, l.doppler_bwd_hz].into_iter().enumerate() {
            // 0.01 Hz is 2.7 nm/s along the beam; the quantities tested are 1e4–1e7 times that
            // (0.2 % beam scale 6e4 Hz, 0.3° mounting pitch 1e5 Hz, the lever arm up to 2e5 Hz).
            let d = (f_sim - f(&f_py[k])).abs();
            worst = worst.max(d);
            assert!(
                d < 0.01,
                "t = {} s beam {k}: simulator {f_sim} Hz, independent {} Hz",
                t.t_ns as f64 * 1e-9,
                f(&f_py[k])
            );
        }
        let w = Vector3::from(t.omega_ib_b_rad_per_s);
        largest_lever = largest_lever.max(w.cross(&lever).norm());
    }
    println!(
        "{} samples: worst |Δf| {worst:.2e} Hz; lever-arm velocity up to {largest_lever:.3} m/s",
        moving.len()
    );
    // The drive must exercise the lever arm for the comparison to test it.
    assert!(
        largest_lever > 0.02,
        "lever-arm term only {largest_lever} m/s"
    );
}
