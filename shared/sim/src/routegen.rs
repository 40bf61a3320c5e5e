//! Random urban routes from a seed: the generator behind the replica route, as a library
//! function so tests and studies can make as many routes as they need.
//!
//! A route is a sequence of blocks. Each block accelerates to a cruise speed, cruises (with a
//! long curve in about a quarter of the blocks), then either brakes to a stop (standing 20–90 s)
//! and turns 90° from standstill, or slows to 15 km/h and turns 90° at the junction. Grades
//! (±4 %) and the ISO 8608 road class (B or C) change per block. Junction directions are a
//! random walk over the four compass directions, optionally biased so the drive ends far from
//! its start. Every block is checked against the scenario's driving limits when the scenario is
//! built ([`crate::Route::build`]), so a generated route is always drivable.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::scenario::{
    CruiseLength, Direction, Endless, Limits, RoadClass, Scenario, ScenarioError, Segment,
    SegmentKind, Start, TurnShape,
};

const DEG: f64 = std::f64::consts::PI / 180.0;

/// Shape of a generated route (SI units).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RouteParams {
    /// Standing still before the drive [s] (the replica's warm-up is 720 s).
    pub warmup_s: f64,
    /// Number of blocks (junction to junction).
    pub blocks: usize,
    /// Mean cruise length of a block [m] (each block draws 0.5–1.5 × this).
    pub mean_block_m: f64,
    /// Share of the blocks that end in a full stop.
    pub stop_fraction: f64,
    /// Stop durations are drawn uniformly in this range [s].
    pub stop_range_s: (f64, f64),
    /// Cruise speeds are drawn from this range [m/s].
    pub cruise_range_m_per_s: (f64, f64),
    /// Share of the blocks on a graded road.
    pub grade_fraction: f64,
    /// Largest |grade| [fraction, 0.04 = 4 %].
    pub max_grade: f64,
    /// Junction turns prefer the start's heading and the one 90° to its right by this factor
    /// (1 = unbiased random walk; the replica route uses 3, so it ends ≥ 5 km away).
    pub heading_bias: f64,
}

impl Default for RouteParams {
    /// An urban drive of the replica's class: 50 blocks of ~600 m, 84 % with a stop.
    fn default() -> Self {
        Self {
            warmup_s: 720.0,
            blocks: 50,
            mean_block_m: 600.0,
            stop_fraction: 0.84,
            stop_range_s: (20.0, 90.0),
            cruise_range_m_per_s: (20.0 / 3.6, 60.0 / 3.6),
            grade_fraction: 0.45,
            max_grade: 0.04,
            heading_bias: 3.0,
        }
    }
}

/// The segment list of a random urban route drawn from `seed` (deterministic: one seed, one
/// route, on every machine).
pub fn generate(seed: u64, p: &RouteParams) -> Vec<Segment> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x726f_7574_6567_656e); // "routegen"
    let mut out = Vec::new();
    let seg = |kind: SegmentKind| Segment {
        kind,
        grade_rad: None,
        road_class: None,
        label: None,
    };
    if p.warmup_s > 0.0 {
        out.push(Segment {
            kind: SegmentKind::Stationary {
                duration_s: p.warmup_s,
            },
            grade_rad: Some(0.0),
            road_class: Some(RoadClass::B),
            label: Some("warm-up".into()),
        });
    }
    // Compass index relative to the start: 0 ahead, 1 right, 2 behind, 3 left.
    let mut heading = 0_u8;
    let turn_dir = |rng: &mut ChaCha8Rng, heading: &mut u8| {
        let right = (*heading + 1) % 4;
        let left = (*heading + 3) % 4;
        let w = |h: u8| if h <= 1 { p.heading_bias } else { 1.0 };
        let (wr, wl) = (w(right), w(left));
        if rng.random_range(0.0..wr + wl) < wr {
            *heading = right;
            Direction::Right
        } else {
            *heading = left;
            Direction::Left
        }
    };
    let mut stopped = true; // the first block starts from standstill
    for b in 0..p.blocks {
        let last = b + 1 == p.blocks;
        let (lo, hi) = p.cruise_range_m_per_s;
        // Cruise speeds on a 1 km/h grid, as a driver holds them.
        let v_c = (rng.random_range(lo..=hi) * 3.6).round() / 3.6;
        let class = if rng.random_range(0.0..1.0) < 0.3 {
            RoadClass::C
        } else {
            RoadClass::B
        };
        let grade = (rng.random_range(0.0..1.0) < p.grade_fraction)
            .then(|| (rng.random_range(-p.max_grade..=p.max_grade) * 200.0).round() / 200.0);
        let accel = rng.random_range(1.0..2.0);
        let brake = rng.random_range(1.5..3.0);
        let stop = last || rng.random_range(0.0..1.0) < p.stop_fraction;
        let cruise_m = p.mean_block_m * rng.random_range(0.5..1.5);
        let curve = (rng.random_range(0.0..1.0) < 0.25).then(|| {
            let angle = [20.0, 30.0, 35.0, 45.0, 60.0][rng.random_range(0..5)] * DEG;
            let radius = [150.0, 200.0, 250.0, 300.0, 400.0][rng.random_range(0..5)];
            let dir = if rng.random_range(0.0..1.0) < 0.5 {
                Direction::Left
            } else {
                Direction::Right
            };
            (angle, radius, dir)
        });
        let turn_radius = [9.0, 10.0, 12.0, 14.0][rng.random_range(0..4)];
        let stop_s = rng.random_range(p.stop_range_s.0..=p.stop_range_s.1);
        // A stop at a straight-on junction: a quarter of the stops.
        let straight_on = stop && rng.random_range(0.0..1.0) < 0.25;

        let mut first = seg(SegmentKind::Accelerate {
            to_speed_m_per_s: v_c,
            rate_m_per_s2: accel,
        });
        first.road_class = Some(class);
        first.grade_rad = grade.map(f64::atan);
        if !stopped {
            // Coming out of a rolling junction turn at 15 km/h: only accelerate if faster.
            if v_c <= 15.0 / 3.6 + 0.1 {
                first.kind = SegmentKind::Cruise(CruiseLength::Duration(1.0));
            }
        }
        out.push(first);
        match curve {
            Some((angle_rad, radius, direction)) => {
                out.push(seg(SegmentKind::Cruise(CruiseLength::Distance(
                    0.5 * cruise_m,
                ))));
                out.push(seg(SegmentKind::Turn {
                    angle_rad,
                    direction,
                    shape: TurnShape::Radius(radius),
                    curve: true,
                }));
                out.push(seg(SegmentKind::Cruise(CruiseLength::Distance(
                    0.5 * cruise_m,
                ))));
            }
            None => out.push(seg(SegmentKind::Cruise(CruiseLength::Distance(cruise_m)))),
        }
        if stop {
            out.push(seg(SegmentKind::Brake {
                to_speed_m_per_s: 0.0,
                rate_m_per_s2: brake,
            }));
            out.push(seg(SegmentKind::Stationary { duration_s: stop_s }));
            stopped = true;
            if !last && !straight_on {
                out.push(seg(SegmentKind::Accelerate {
                    to_speed_m_per_s: 12.0 / 3.6,
                    rate_m_per_s2: 1.2,
                }));
                let direction = turn_dir(&mut rng, &mut heading);
                out.push(seg(SegmentKind::Turn {
                    angle_rad: 90.0 * DEG,
                    direction,
                    shape: TurnShape::Radius(turn_radius),
                    curve: false,
                }));
                stopped = false;
            }
        } else {
            out.push(seg(SegmentKind::Brake {
                to_speed_m_per_s: 15.0 / 3.6,
                rate_m_per_s2: brake,
            }));
            let direction = turn_dir(&mut rng, &mut heading);
            out.push(seg(SegmentKind::Turn {
                angle_rad: 90.0 * DEG,
                direction,
                shape: TurnShape::Radius(turn_radius),
                curve: false,
            }));
            stopped = false;
        }
    }
    out
}

/// Seed of leg `k` of an endless drive: one stream of routes per `route_seed`, each leg its own
/// (splitmix64 of the pair, so neighbouring seeds give unrelated legs).
pub fn leg_seed(route_seed: u64, k: u64) -> u64 {
    let mut z = route_seed
        .wrapping_mul(0x9e37_79b9_7f4a_7c15)
        .wrapping_add(k.wrapping_add(1).wrapping_mul(0xbf58_476d_1ce4_e5b9));
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The segments of leg `k` of an endless drive: [`generate`]d blocks from [`leg_seed`], ending
/// at a stop on level road, so the next leg starts from rest where this one stopped, with the
/// body at rest on the same road (the simulator joins them). The first leg starts with the
/// warm-up; junction turns are an unbiased random walk (the drive wanders, it never heads
/// anywhere). Cruise speeds stay within the scenario's speed limit.
pub fn leg_segments(e: &Endless, k: u64, limits: &Limits) -> Vec<Segment> {
    let defaults = RouteParams::default();
    let hi = defaults
        .cruise_range_m_per_s
        .1
        .min(limits.max_speed_m_per_s);
    let lo = defaults.cruise_range_m_per_s.0.min(0.5 * hi);
    let p = RouteParams {
        // A later leg starts with a second at rest (the driver's foot off the brake): the
        // route then starts without acceleration, as the previous leg ended, and the body
        // starts in the pitch it stood in (an immediate start would step the body's
        // acceleration pitch, 0.2°/(m/s²)).
        warmup_s: if k == 0 { e.warmup_s } else { 1.0 },
        blocks: e.blocks_per_leg,
        mean_block_m: e.mean_block_m,
        cruise_range_m_per_s: (lo, hi),
        heading_bias: 1.0,
        ..defaults
    };
    let mut segs = generate(leg_seed(e.route_seed, k), &p);
    // The last block on level road: the next leg's route starts at grade 0 (the profile's
    // initial grade), so the join has no step in pitch.
    let last_block = segs
        .iter()
        .rposition(|s| s.road_class.is_some() && s.label.is_none())
        .unwrap_or(0);
    segs[last_block].grade_rad = Some(0.0);
    segs
}

impl Scenario {
    /// This scenario's sensors, body and limits on another route: a generated one from `seed`,
    /// starting at `start`. The result is validated (every segment driven once) like a file.
    pub fn with_generated_route(
        &self,
        seed: u64,
        params: &RouteParams,
        start: Start,
    ) -> Result<Scenario, ScenarioError> {
        let mut sc = self.clone();
        sc.name = format!("{}-route{seed}", self.name);
        sc.description = format!(
            "{} on generated route {seed} (start {:.4}°, {:.4}°, heading {:.1}°)",
            self.name,
            start.pos.lat_rad.to_degrees(),
            start.pos.lon_rad.to_degrees(),
            start.heading_rad.to_degrees()
        );
        sc.start = start;
        sc.segments = generate(seed, params);
        sc.route = Some(crate::scenario::GeneratedRoute {
            seed,
            params: *params,
        });
        crate::profile::Route::build(&sc)?;
        Ok(sc)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Route;

    fn template() -> Scenario {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../config/scenarios/paper-2018.toml"
        );
        Scenario::load(path).expect("replica scenario loads")
    }

    #[test]
    fn generated_routes_are_drivable_deterministic_and_urban() {
        let sc = template();
        let p = RouteParams::default();
        for seed in 0..30 {
            let a = sc
                .with_generated_route(seed, &p, sc.start)
                .unwrap_or_else(|e| panic!("route {seed} not drivable: {e}"));
            let b = sc.with_generated_route(seed, &p, sc.start).unwrap();
            assert_eq!(a.segments, b.segments, "route {seed} not deterministic");
            let r = Route::build(&a).unwrap();
            let s = &r.summary;
            // 50 blocks of 300–900 m plus turns: 20–50 km; 84 % of the blocks end in a stop, a
            // quarter of those straight on, so ≈ 38 of the 49 junctions turn (≥ 25 allows 3σ).
            assert!(
                (20e3..50e3).contains(&r.distance_m),
                "route {seed}: {} m",
                r.distance_m
            );
            assert!(
                s.stop_durations_s.len() >= 30,
                "route {seed}: too few stops"
            );
            assert!(s.turns >= 25, "route {seed}: {} turns", s.turns);
            assert!(s.max_abs_grade <= 0.04 + 1e-9);
            assert!(s.cruise_speed_range_m_per_s.1 <= 60.0 / 3.6 + 1e-9);
        }
        let one = generate(1, &p);
        let two = generate(2, &p);
        assert_ne!(one, two, "different seeds give different routes");
    }

    /// A scenario's `[route]` section: its segments are the generator's for its seed and
    /// parameters, another seed draws another route, a file with both `[route]` and segments
    /// is refused, and `gps.reports_velocity = false` gives position-only fixes.
    #[test]
    fn a_route_section_draws_the_segments_from_its_seed() {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../config/scenarios/peer-gnss.toml"
        );
        let sc = Scenario::load(path).expect("peer scenario loads");
        let g = sc.route.expect("[route]");
        assert_eq!(sc.segments, generate(g.seed, &g.params));
        let other = sc
            .with_generated_route(g.seed + 1, &g.params, sc.start)
            .unwrap();
        assert_ne!(other.segments, sc.segments);
        assert_eq!(other.route.map(|r| r.seed), Some(g.seed + 1));
        let text = std::fs::read_to_string(path).unwrap()
            + "\n[[segment]]\nkind = \"stationary\"\nduration_s = 1.0\nroad_class = \"B\"\n";
        assert!(Scenario::from_toml_str(&text).is_err());
        assert!(!sc.gps.reports_velocity);
        let fixes: Vec<_> = crate::Simulator::new(&sc, crate::SimOptions::default())
            .unwrap()
            .filter_map(|s| match s {
                crate::SimSample::Gps(f) => Some(f),
                _ => None,
            })
            .take(3)
            .collect();
        assert_eq!(fixes.len(), 3);
        for f in fixes {
            assert_eq!(f.status, ldvnav_samples::gps_status::POSITION_VALID);
            assert_eq!(f.vel_enu_m_per_s, [0.0; 3]);
        }
    }
}
