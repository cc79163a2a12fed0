"""Physical consistency of the decoded OxTS reference of a simulated drive.

The drive (evade.sim + formats.simdrive, MCAP, decoded by open_drive) is a manual double lane
change at 17 m/s: 13 s straight, then the lane change. Whatever the decoders do to units, frames,
signs or time, the reference must stay a consistent rigid-body motion:

* the NED velocity integrates to the change of position (WGS84 radii of curvature written out
  here, independently of evade.geo) within the reference's own error budget (Gauss-Markov
  position error 2 cm/3 cm, tau 10 s; velocity white noise 0.05 m/s);
* on the straight the heading is the course of the velocity (no sideslip when the car neither
  turns nor slides), and it is not the course mirrored or offset by 90 deg;
* through the lane change the heading changes by the integral of the Euler yaw rate
  (w_y sin(roll) + w_z cos(roll)) / cos(pitch) of the decoded body rates.
"""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from evade.formats.drive import open_drive

WGS84_A = 6378137.0
WGS84_E2 = 6.69437999014e-3
DEG = math.pi / 180.0


def _load_builders():
    name = "evade_tests_cli_conftest"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, Path(__file__).resolve().parents[1] / "cli" / "conftest.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]


@pytest.fixture(scope="module")
def ref(tmp_path_factory, repo_root):
    path = _load_builders().simulated_drive(tmp_path_factory.mktemp("simphys"), repo_root)
    d = open_drive(path, tables=("reference",))
    r = d.tables["reference"]
    assert (r["nav_status"] == 4).all()
    return r.assign(tg=r["gps_time_s"] - r["gps_time_s"].iloc[0])


def _radii(lat):
    """Meridian and prime-vertical radii of curvature of the WGS84 ellipsoid [m]."""
    w = 1.0 - WGS84_E2 * np.sin(lat) ** 2
    return WGS84_A * (1.0 - WGS84_E2) / w ** 1.5, WGS84_A / np.sqrt(w)


def _window(r, a, b):
    t = r["tg"].to_numpy()
    return np.searchsorted(t, a), np.searchsorted(t, b)


@pytest.mark.parametrize("a, b", [(0.0, 10.0), (3.0, 13.0), (5.5, 15.5)])
def test_velocity_integrates_to_the_position_change(ref, a, b):
    i0, i1 = _window(ref, a, b)
    t = ref["tg"].to_numpy()[i0:i1 + 1]
    lat, lon, h = (ref[c].to_numpy()[i0:i1 + 1] for c in ("lat", "lon", "height"))
    # position change along the track as north/east/down arc lengths (exact enough over 170 m)
    r_m, r_n = _radii(lat)
    d_n = np.sum(np.diff(lat) * (0.5 * (r_m[1:] + r_m[:-1]) + 0.5 * (h[1:] + h[:-1])))
    d_e = np.sum(np.diff(lon) * (0.5 * (r_n[1:] + r_n[:-1]) + 0.5 * (h[1:] + h[:-1]))
                 * np.cos(0.5 * (lat[1:] + lat[:-1])))
    d_d = -(h[-1] - h[0])
    v = {c: ref[c].to_numpy()[i0:i1 + 1] for c in ("vel_n", "vel_e", "vel_d")}
    s_n, s_e, s_d = (np.trapezoid(v[c], t) for c in ("vel_n", "vel_e", "vel_d"))
    assert math.hypot(s_n, s_e) > 150.0                       # 10 s at 17 m/s: the test has teeth
    # horizontal: 2 cm Gauss-Markov position error at both ends + 1.6 cm integrated velocity noise
    assert math.hypot(d_n - s_n, d_e - s_e) < 0.08, (d_n - s_n, d_e - s_e)
    assert abs(d_d - s_d) < 0.15                               # vertical: 3 cm Gauss-Markov


def test_heading_is_the_course_on_the_straight(ref):
    i0, i1 = _window(ref, 1.0, 12.0)
    sl = slice(i0, i1)
    w_z = ref["w_z"].to_numpy()[sl]
    assert np.abs(w_z).max() < 0.03                           # driving straight
    vn, ve = ref["vel_n"].to_numpy()[sl], ref["vel_e"].to_numpy()[sl]
    assert np.hypot(vn, ve).min() > 15.0
    course = np.arctan2(ve, vn)
    diff = np.angle(np.exp(1j * (ref["heading"].to_numpy()[sl] - course)))
    # heading noise 0.1 deg and course noise 0.05 m/s / 17 m/s = 0.17 deg per sample
    assert abs(np.degrees(diff.mean())) < 0.1
    assert np.degrees(np.sqrt(np.mean(diff ** 2))) < 0.4


def test_heading_change_is_the_integrated_yaw_rate(ref):
    i0, i1 = _window(ref, 10.0, 15.5)          # end of the straight through the first lane change
    t = ref["tg"].to_numpy()
    roll, pitch = ref["roll"].to_numpy(), ref["pitch"].to_numpy()
    w_y, w_z = ref["w_y"].to_numpy(), ref["w_z"].to_numpy()
    psi_dot = (w_y * np.sin(roll) + w_z * np.cos(roll)) / np.cos(pitch)     # Euler angle kinematics
    heading = np.unwrap(ref["heading"].to_numpy())
    # the same window shifted by -0.25..0.25 s, averaged against the 0.1 deg heading noise
    shifts = range(-25, 26)
    change = np.mean([heading[i1 + k] - heading[i0 + k] for k in shifts])
    integ = np.mean([np.trapezoid(psi_dot[i0 + k:i1 + k + 1], t[i0 + k:i1 + k + 1]) for k in shifts])
    assert abs(np.degrees(integ)) > 5.0                        # the car really turned
    # earth rate (5.6e-5 rad/s vertical at 50.8 deg: 0.02 deg) and the residual noise: < 0.1 deg
    assert abs(np.degrees(change - integ)) < 0.1, (np.degrees(change), np.degrees(integ))
