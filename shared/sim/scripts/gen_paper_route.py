#!/usr/bin/env python3
"""Generates the [[segment]] list of config/scenarios/paper-2018.toml (run once; the TOML is
the source of truth, this script only documents how the replica route was made). Routes for
studies and tests come from the library generator in shared/sim/src/routegen.rs
(`Scenario::with_generated_route`, `ldvnav study align`), which follows the same recipe.

Urban drive per docs/replica.md: 720 s stationary, then ~2 h (7200 s) of driving over 29.67 km with
junction turns (mostly 90 deg), some long curves, >= 20 stops of 20-90 s, cruise 20-60 km/h,
accel <= 2, braking <= 3 m/s^2, grades within +-4 %, ISO 8608 class B ~70 % / C ~30 % of the
distance, start-to-end >= 5 km.

Arithmetic: 29.67 km in 7200 s is a mean of 14.8 km/h including stops. With cruise >= 20 km/h
and slow junction turns the moving time is ~4400 s, so ~2800 s must be spent standing: with
stops capped at 90 s that needs >= 31 stops (we use ~40), not the 20 the spec allows as minimum.

The timing formulas mirror shared/sim/src/profile.rs (quintic speed steps: duration
1.875 dv/a; turns: angle/rate + ramp, ramp = clamp(0.2 angle/rate, 1, 6) s).
Usage: python3 gen_paper_route.py > segments.toml
"""
import math
import random
import sys

SEED = 2018
TARGET_DISTANCE_M = 29670.0
DRIVE_S = 7200.0
TURN_SPEED = 15.0 / 3.6
START_TURN_SPEED = 12.0 / 3.6


def speed_change(u0, u1, a):
    t = 1.875 * abs(u1 - u0) / a
    return t, 0.5 * (u0 + u1) * t


def turn(u, angle_deg, radius):
    rate = u / radius
    nominal = math.radians(angle_deg) / rate
    ramp = min(max(0.2 * nominal, 1.0), 6.0, nominal)
    t = nominal + ramp
    return t, u * t


def build(rng):
    """Block list; each block is a list of segment dicts (cruise distances as weights)."""
    heading = 0  # 0 N, 1 E, 2 S, 3 W
    blocks = []
    n_blocks = 50
    stop_blocks = set(rng.sample(range(n_blocks), 42))
    for b in range(n_blocks):
        segs = []
        stop = b in stop_blocks
        v_c = rng.choice([20, 22, 24, 25, 26, 28, 30, 30, 32, 35, 40, 45, 60]) / 3.6
        cls = "C" if rng.random() < 0.3 else "B"
        grade = None
        if rng.random() < 0.45:
            grade = round(rng.uniform(-4.0, 4.0) * 2) / 2
        blocks.append(dict(v_c=v_c, cls=cls, grade=grade, stop=stop,
                           weight=rng.uniform(0.5, 1.5),
                           curve=rng.random() < 0.25,
                           curve_angle=rng.choice([20, 30, 35, 45, 60]),
                           curve_radius=rng.choice([150, 200, 250, 300, 400]),
                           curve_dir=rng.choice(["left", "right"]),
                           brake=rng.uniform(1.5, 3.0), accel=rng.uniform(1.0, 2.0),
                           turn_radius=rng.choice([9.0, 10.0, 12.0, 14.0]),
                           straight=stop and rng.random() < 0.25))
    # Junction directions: a random walk biased towards N and E so the drive ends far away.
    for blk in blocks:
        if blk["straight"]:
            blk["turn"] = None
            continue
        options = []
        for d, dh in (("left", -1), ("right", 1)):
            nh = (heading + dh) % 4
            options.append((d, nh, 3.0 if nh in (0, 1) else 1.0))
        total = sum(w for _, _, w in options)
        r = rng.random() * total
        for d, nh, w in options:
            r -= w
            if r <= 0:
                blk["turn"] = d
                heading = nh
                break
    return blocks


def segments_for(blocks, k, stop_s):
    """Segment dicts with cruise distances weight*k and the given stop durations."""
    out = []
    u = 0.0
    si = 0
    for i, blk in enumerate(blocks):
        head = {}
        head["road_class"] = blk["cls"]
        if blk["grade"] is not None:
            head["grade_pct"] = blk["grade"]
        out.append(dict(kind="accelerate", to_speed_km_h=round(blk["v_c"] * 3.6, 1),
                        rate_m_per_s2=round(blk["accel"], 2), **head,
                        comment=f"block {i + 1}"))
        u = round(blk["v_c"] * 3.6, 1) / 3.6
        d = blk["weight"] * k
        if blk["curve"]:
            out.append(dict(kind="cruise", distance_m=round(0.5 * d, 1)))
            out.append(dict(kind="curve", angle_deg=blk["curve_angle"], direction=blk["curve_dir"],
                            radius_m=blk["curve_radius"]))
            out.append(dict(kind="cruise", distance_m=round(0.5 * d, 1)))
        else:
            out.append(dict(kind="cruise", distance_m=round(d, 1)))
        last = i == len(blocks) - 1
        if blk["stop"] or last:
            out.append(dict(kind="brake", to_speed_km_h=0.0, rate_m_per_s2=round(blk["brake"], 2)))
            out.append(dict(kind="stationary", duration_s=stop_s[si]))
            si += 1
            if not last and blk["turn"] is not None:
                out.append(dict(kind="accelerate", to_speed_km_h=12.0, rate_m_per_s2=1.2))
                out.append(dict(kind="turn", angle_deg=90.0, direction=blk["turn"],
                                radius_m=blk["turn_radius"]))
        else:
            out.append(dict(kind="brake", to_speed_km_h=15.0, rate_m_per_s2=round(blk["brake"], 2)))
            out.append(dict(kind="turn", angle_deg=90.0, direction=blk["turn"],
                            radius_m=blk["turn_radius"]))
    return out


def measure(segs):
    t = s = u = 0.0
    for g in segs:
        k = g["kind"]
        if k == "stationary":
            t += g["duration_s"]
        elif k in ("accelerate", "brake"):
            u1 = g["to_speed_km_h"] / 3.6
            dt, ds = speed_change(u, u1, g["rate_m_per_s2"])
            t += dt
            s += ds
            u = u1
        elif k == "cruise":
            t += g["distance_m"] / u
            s += g["distance_m"]
        else:
            dt, ds = turn(u, g["angle_deg"], g["radius_m"])
            t += dt
            s += ds
    return t, s


def main():
    rng = random.Random(SEED)
    blocks = build(rng)
    n_stops = sum(1 for b in blocks if b["stop"]) + (0 if blocks[-1]["stop"] else 1)
    zero = [0.0] * n_stops
    # Distance is linear in k: solve for the target.
    _, s0 = measure(segments_for(blocks, 0.0, zero))
    _, s1 = measure(segments_for(blocks, 1000.0, zero))
    k = 1000.0 * (TARGET_DISTANCE_M - s0) / (s1 - s0)
    t_move, s = measure(segments_for(blocks, k, zero))
    stop_total = DRIVE_S - t_move
    w = [rng.uniform(0.3, 1.0) for _ in range(n_stops)]
    # Weights scaled to the right total within [20, 90] s: clamp the out-of-range ones and
    # rescale the rest until nothing moves.
    if not 20.0 * n_stops <= stop_total <= 90.0 * n_stops:
        raise SystemExit(f"infeasible: {stop_total:.0f} s of stops over {n_stops} stops")
    stops = [None] * n_stops
    while True:
        free = [i for i in range(n_stops) if stops[i] is None]
        remaining = stop_total - sum(x for x in stops if x is not None)
        scale = remaining / sum(w[i] for i in free)
        changed = False
        for i in free:
            x = w[i] * scale
            if x > 90.0 or x < 20.0:
                stops[i] = min(max(x, 20.0), 90.0)
                changed = True
        if not changed:
            for i in free:
                stops[i] = w[i] * scale
            break
    stops = [round(x, 1) for x in stops]
    i_max = max(range(n_stops), key=lambda i: 90.0 - stops[i])
    stops[i_max] = round(stops[i_max] + (stop_total - sum(stops)), 1)
    segs = segments_for(blocks, k, stops)
    t, s = measure(segs)
    c_dist = 0.0
    print(f"# generated by shared/sim/scripts/gen_paper_route.py (seed {SEED}):", file=sys.stderr)
    print(f"# moving {t_move:.0f} s, stops {len(stops)} totalling {stop_total:.0f} s "
          f"(min {min(stops)}, max {max(stops)}), distance {s:.1f} m, drive {t:.1f} s", file=sys.stderr)
    print("[[segment]]\nkind = \"stationary\"\nduration_s = 720.0\nroad_class = \"B\"\n"
          "grade_pct = 0.0\nlabel = \"warm-up\"\n")
    for g in segs:
        c = g.pop("comment", None)
        if c:
            print(f"# {c}")
        print("[[segment]]")
        for key in ("kind", "distance_m", "duration_s", "to_speed_km_h", "rate_m_per_s2",
                    "angle_deg", "direction", "radius_m", "grade_pct", "road_class"):
            if key in g:
                v = g[key]
                print(f"{key} = " + (f"\"{v}\"" if isinstance(v, str) else
                                     (f"{float(v):.1f}" if key != "rate_m_per_s2" else f"{float(v):.2f}")))
        print()


if __name__ == "__main__":
    main()
