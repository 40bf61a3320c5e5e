"""Independent references for the Earth model and the LDV forward model (tests/tests/references.rs).

Nothing here imports or mirrors the Rust code: the geodesy is pymap3d's (pinned in
tools/python-requirements.txt), normal gravity is computed from WGS-84's published defining and
derived constants (NIMA TR8350.2: a, f, GM, omega, and the published equator and pole normal
gravity), and the LDV Doppler is computed from the frames as ARCHITECTURE.md documents them.

Usage: python references.py {earth,ldv} < request.json > answer.json
"""

import json
import math
import sys

import pymap3d
from pymap3d import rcurve

WGS84 = pymap3d.Ellipsoid.from_name("wgs84")
A = WGS84.semimajor_axis
B = WGS84.semiminor_axis
E2 = WGS84.eccentricity**2
# Published WGS-84 constants (TR8350.2 tables 3.1 and 3.4).
GM = 3.986004418e14
OMEGA = 7.292115e-5
GAMMA_EQUATOR = 9.7803253359
GAMMA_POLE = 9.8321849378
# Linear eccentricity of the ellipsoid.
LIN_E = math.sqrt(A * A - B * B)


def somigliana(lat):
    """Normal gravity on the ellipsoid, Somigliana's closed form in its original a/b shape."""
    c2 = math.cos(lat) ** 2
    s2 = math.sin(lat) ** 2
    return (A * GAMMA_EQUATOR * c2 + B * GAMMA_POLE * s2) / math.sqrt(A * A * c2 + B * B * s2)


def _q(u):
    return 0.5 * ((1 + 3 * u * u / LIN_E**2) * math.atan(LIN_E / u) - 3 * u / LIN_E)


def _dq_du(u):
    e2 = LIN_E**2
    return 0.5 * (
        6 * u / e2 * math.atan(LIN_E / u) - (1 + 3 * u * u / e2) * LIN_E / (u * u + e2) - 3 / LIN_E
    )


def normal_gravity_ecef(x, y, z):
    """Gradient of the normal potential of the level ellipsoid (gravitation + centrifugal),
    exact at any height, in ellipsoidal-harmonic coordinates (u, beta):
    U = GM/E atan(E/u) + 1/2 w^2 a^2 q(u)/q(b) (sin^2 beta - 1/3) + 1/2 w^2 (u^2+E^2) cos^2 beta.
    """
    e2 = LIN_E**2
    r2 = x * x + y * y + z * z
    p = math.hypot(x, y)
    u = math.sqrt(0.5 * (r2 - e2) * (1 + math.sqrt(1 + 4 * e2 * z * z / (r2 - e2) ** 2)))
    s = math.sqrt(u * u + e2)
    beta = math.atan2(z * s, u * p)
    lam = math.atan2(y, x)
    sb, cb = math.sin(beta), math.cos(beta)
    q0 = _q(B)
    du_pot = -GM / (u * u + e2) + 0.5 * OMEGA**2 * A * A * _dq_du(u) / q0 * (sb * sb - 1 / 3) + OMEGA**2 * u * cb * cb
    db_pot = OMEGA**2 * sb * cb * (A * A * _q(u) / q0 - (u * u + e2))
    w2 = u * u + e2 * sb * sb
    # grad U = sum_i (1/h_i^2) dU/dq_i dr/dq_i, with h_u^2 = w2/s^2 and h_beta^2 = w2.
    dr_du = (u / s * cb * math.cos(lam), u / s * cb * math.sin(lam), sb)
    dr_db = (-s * sb * math.cos(lam), -s * sb * math.sin(lam), u * cb)
    return [du_pot * s * s / w2 * dr_du[i] + db_pot / w2 * dr_db[i] for i in range(3)]


def ecef_to_enu_vector(v, lat_deg, lon_deg):
    return list(pymap3d.ecef2enuv(v[0], v[1], v[2], lat_deg, lon_deg, deg=True))


def c_en(lat_deg, lon_deg):
    """Rows of C_e^n (ECEF -> ENU) from pymap3d, one ECEF axis at a time."""
    cols = [ecef_to_enu_vector(axis, lat_deg, lon_deg) for axis in ([1, 0, 0], [0, 1, 0], [0, 0, 1])]
    return [[cols[j][i] for j in range(3)] for i in range(3)]


def transport_rate(lat_deg, lon_deg, h, v_enu, dt):
    """omega_en^n and the geodetic rates of a point moving at v_enu, by central differences of
    ECEF positions: the skew part of C_n^e(t-dt)^T C_n^e(t+dt) is 2 dt [omega_en^n x]."""
    x0, y0, z0 = pymap3d.geodetic2ecef(lat_deg, lon_deg, h, deg=True)
    ve = pymap3d.enu2uvw(v_enu[0], v_enu[1], v_enu[2], lat_deg, lon_deg, deg=True)
    geo = []
    for sgn in (-1, 1):
        r = [x0 + sgn * dt * ve[0], y0 + sgn * dt * ve[1], z0 + sgn * dt * ve[2]]
        geo.append(pymap3d.ecef2geodetic(r[0], r[1], r[2], deg=True))
    cm = c_en(geo[0][0], geo[0][1])
    cp = c_en(geo[1][0], geo[1][1])
    # R = C_n^e(-)^T C_n^e(+) = C_e^n(-) C_e^n(+)^T
    r = [[sum(cm[i][k] * cp[j][k] for k in range(3)) for j in range(3)] for i in range(3)]
    omega = [
        (r[2][1] - r[1][2]) / (4 * dt),
        (r[0][2] - r[2][0]) / (4 * dt),
        (r[1][0] - r[0][1]) / (4 * dt),
    ]
    rate = [
        math.radians(geo[1][0] - geo[0][0]) / (2 * dt),
        math.radians(geo[1][1] - geo[0][1]) / (2 * dt),
        (geo[1][2] - geo[0][2]) / (2 * dt),
    ]
    return omega, rate


def earth(req):
    out = []
    o = req["origin"]
    for p in req["points"]:
        lat, lon, h = p["lat_deg"], p["lon_deg"], p["height_m"]
        x, y, z = pymap3d.geodetic2ecef(lat, lon, h, deg=True)
        back = pymap3d.ecef2geodetic(p["ecef"][0], p["ecef"][1], p["ecef"][2], deg=True)
        g_e = normal_gravity_ecef(x, y, z)
        g_n = ecef_to_enu_vector(g_e, lat, lon)
        omega_en, geo_rate = transport_rate(lat, lon, h, p["vel_enu"], req["dt_s"])
        out.append(
            {
                "ecef": [x, y, z],
                "geodetic_of_ecef": [back[0], back[1], back[2]],
                "meridian_m": rcurve.meridian(lat, WGS84, deg=True),
                "prime_vertical_m": rcurve.transverse(lat, WGS84, deg=True),
                "somigliana": somigliana(math.radians(lat)),
                "gravity_enu": g_n,
                "omega_ie_enu": ecef_to_enu_vector([0.0, 0.0, OMEGA], lat, lon),
                "c_en": c_en(lat, lon),
                "enu_from_origin": list(
                    pymap3d.geodetic2enu(lat, lon, h, o["lat_deg"], o["lon_deg"], o["height_m"], deg=True)
                ),
                "omega_en_enu": omega_en,
                "geodetic_rate": geo_rate,
            }
        )
    return {"points": out, "omega_rad_per_s": OMEGA, "gm": GM}


def rz(a):
    c, s = math.cos(a), math.sin(a)
    return [[c, -s, 0], [s, c, 0], [0, 0, 1]]


def rx(a):
    c, s = math.cos(a), math.sin(a)
    return [[1, 0, 0], [0, c, -s], [0, s, c]]


def ry(a):
    c, s = math.cos(a), math.sin(a)
    return [[c, 0, s], [0, 1, 0], [-s, 0, c]]


def mul(a, b):
    return [[sum(a[i][k] * b[k][j] for k in range(3)) for j in range(3)] for i in range(3)]


def mv(a, v):
    return [sum(a[i][k] * v[k] for k in range(3)) for i in range(3)]


def tr(a):
    return [[a[j][i] for j in range(3)] for i in range(3)]


def cross(a, b):
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def quat_dcm(q):
    """C_b^n of the Hamilton quaternion q_nb = [w, x, y, z] (v^n = q v^b q*)."""
    w, x, y, z = q
    return [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]


def ldv(req):
    """Beam Doppler from the truth, ARCHITECTURE.md's frames: ENU navigation frame, body and
    LDV frames right-forward-up, C_l^b = R_z(yaw) R_x(pitch) R_y(roll) of the mounting, beams in
    the LDV's forward-vertical plane at inclination alpha, f = 2 e.v / lambda."""
    lam = req["wavelength_m"]
    al = math.radians(req["inclination_deg"])
    beams = [[0.0, math.cos(al), -math.sin(al)], [0.0, math.cos(al), math.sin(al)]]
    m = req["mounting_rad"]
    c_lb = mul(mul(rz(m["yaw"]), rx(m["pitch"])), ry(m["roll"]))
    lever = req["lever_arm_b_m"]
    scale = req["scale_error"]
    out = []
    for s in req["samples"]:
        lat_deg, lon_deg, h = math.degrees(s["lat_rad"]), math.degrees(s["lon_rad"]), s["height_m"]
        c_bn = quat_dcm(s["q_nb"])
        v_n = s["vel_enu"]
        # omega_nb^b = omega_ib^b - C_n^b (omega_ie^n + omega_en^n), the navigation-frame rate
        # from pymap3d's ENU axes and radii of curvature.
        w_ie = ecef_to_enu_vector([0.0, 0.0, OMEGA], lat_deg, lon_deg)
        rm = rcurve.meridian(lat_deg, WGS84, deg=True) + h
        rn = rcurve.transverse(lat_deg, WGS84, deg=True) + h
        lat = s["lat_rad"]
        w_en = [-v_n[1] / rm, v_n[0] / rn, v_n[0] * math.tan(lat) / rn]
        w_in_b = mv(tr(c_bn), [w_ie[i] + w_en[i] for i in range(3)])
        w_nb = [s["omega_ib_b"][i] - w_in_b[i] for i in range(3)]
        v_b = mv(tr(c_bn), v_n)
        lev = cross(w_nb, lever)
        v_l = mv(tr(c_lb), [v_b[i] + lev[i] for i in range(3)])
        f = [2 * sum(e[i] * v_l[i] for i in range(3)) / lam * (1 + k) for e, k in zip(beams, scale)]
        out.append({"t_ns": s["t_ns"], "doppler_hz": f})
    return {"samples": out}


def main():
    cmd = sys.argv[1]
    req = json.load(sys.stdin)
    res = {"earth": earth, "ldv": ldv}[cmd](req)
    json.dump(res, sys.stdout)


if __name__ == "__main__":
    main()
