#!/usr/bin/env python3
"""Every vehicle's position and health from the ldvnav bridges (docs/bridge.md), with
eclipse-zenoh: subscribes to ldvnav/<vehicle>/nav/solution and ldvnav/<vehicle>/health/heartbeat
and prints one line per vehicle per second of wall time.

    .venv/bin/python tools/python/zenoh_fleet.py --connect tcp/10.0.0.7:7447 [--vehicle '*']
        [--duration-s 30] [--json]

With --json it prints one JSON object per vehicle per line instead (what the tests read).
"""

import argparse
import json
import math
import struct
import sys
import time

import zenoh

MAGIC = b"LDVZ"
NAV_TYPE = "ldvnav.NavSolution.v1"
BEAT_TYPE = "ldvnav.Heartbeat.v2"
NAV = struct.Struct("<2Q31d2I")  # 272 bytes
BEAT = struct.Struct("<QQ32sIIQQQQd")  # 96 bytes
STATES = {0: "starting", 1: "ready", 2: "degraded", 3: "stopping"}
HEALTH_BITS = ["LDV_AIDING", "COASTING", "FWD_BEAM_EXCLUDED", "BWD_BEAM_EXCLUDED",
               "COVARIANCE_REPAIRED", "INPUT_REJECTED", "RESUMED", "LDV_RATE_LOW",
               "GNSS_AIDING", "INPUT_ENDED", "IMU_GAP"]


def attachment(raw):
    """(type name, seq, sent Unix ns) of a bridge attachment, or None if it is not one."""
    if raw is None or len(raw) < 40 or raw[:4] != MAGIC or raw[4] != 1:
        return None
    (n,) = struct.unpack_from("<H", raw, 6)
    if len(raw) != 40 + n:
        return None
    seq, sent_ns = struct.unpack_from("<Qq", raw, 8)
    return raw[40:].decode("utf-8", "replace"), seq, sent_ns


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--connect", action="append", default=[], help="Zenoh endpoint (repeatable)")
    ap.add_argument("--vehicle", default="*")
    ap.add_argument("--duration-s", type=float, default=None)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps(a.connect))
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    fleet = {}
    refused = {}

    def vehicle_of(key):
        parts = str(key).split("/")
        return parts[1] if len(parts) > 2 else None

    def on_nav(sample):
        v = vehicle_of(sample.key_expr)
        att = attachment(bytes(sample.attachment.to_bytes()) if sample.attachment else None)
        payload = bytes(sample.payload.to_bytes())
        if att is None or att[0] != NAV_TYPE or len(payload) != NAV.size:
            refused[v] = refused.get(v, 0) + 1
            return
        f = NAV.unpack(payload)
        lat, lon, h = f[2], f[3], f[4]
        heading = f[14]
        pos_std = f[18:21]
        mode, health = f[33], f[34]
        d = fleet.setdefault(v, {"vehicle": v, "services": {}})
        d.update(t_s=f[0] / 1e9, lat_deg=math.degrees(lat), lon_deg=math.degrees(lon),
                 height_m=h, heading_deg=math.degrees(heading),
                 pos_std_m=math.hypot(pos_std[0], pos_std[1]), mode=mode,
                 health=[b for i, b in enumerate(HEALTH_BITS) if health >> i & 1],
                 latency_ms=(time.time_ns() - att[2]) / 1e6)

    def on_beat(sample):
        v = vehicle_of(sample.key_expr)
        att = attachment(bytes(sample.attachment.to_bytes()) if sample.attachment else None)
        payload = bytes(sample.payload.to_bytes())
        if att is None or att[0] != BEAT_TYPE or len(payload) != BEAT.size:
            refused[v] = refused.get(v, 0) + 1
            return
        f = BEAT.unpack(payload)
        sid = f[2].split(b"\0", 1)[0].decode("utf-8", "replace")
        d = fleet.setdefault(v, {"vehicle": v, "services": {}})
        d["services"][sid] = {"state": STATES.get(f[4], "unknown"), "lost": f[7],
                              "imu_gaps": f[8], "seen": time.monotonic()}

    with zenoh.open(conf) as session:
        subs = [session.declare_subscriber(f"ldvnav/{a.vehicle}/nav/solution", on_nav),
                session.declare_subscriber(f"ldvnav/{a.vehicle}/health/heartbeat", on_beat)]
        t0 = time.monotonic()
        while a.duration_s is None or time.monotonic() - t0 < a.duration_s:
            time.sleep(1.0)
            now = time.monotonic()
            for v, d in sorted(fleet.items()):
                # A service not heard from for 3 s (the set's liveness lease) is silent.
                svc = {k: (s["state"] if now - s["seen"] < 3.0 else "silent")
                       for k, s in d["services"].items()}
                if a.json:
                    out = {k: x for k, x in d.items() if k != "services"}
                    out["services"] = svc
                    out["refused"] = refused.get(v, 0)
                    print(json.dumps(out), flush=True)
                elif "lat_deg" in d:
                    print(f"{v}: t {d['t_s']:9.2f} s  {d['lat_deg']:.7f}° {d['lon_deg']:.7f}° "
                          f"h {d['height_m']:.1f} m  heading {d['heading_deg']:5.1f}°  "
                          f"σ {d['pos_std_m']:.2f} m  {','.join(d['health']) or '-'}  "
                          f"latency {d['latency_ms']:.1f} ms  services "
                          + " ".join(f"{k}={s}" for k, s in sorted(svc.items())), flush=True)
                else:
                    print(f"{v}: no solution yet; services "
                          + " ".join(f"{k}={s}" for k, s in sorted(svc.items())), flush=True)
        del subs
    return 0


if __name__ == "__main__":
    sys.exit(main())
