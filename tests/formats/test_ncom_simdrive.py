"""NCOM on a simulated drive: the decoded reference is physically consistent (velocity integrates
to the position change, heading follows the course, GPS time runs with the logger clock)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from evade.formats import mcap as fm
from evade.formats import ncom

SCENARIO = Path(__file__).resolve().parents[2] / "sample_logs" / "scenarios" / "sine_manual_1g.toml"


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    if not SCENARIO.exists():
        pytest.skip(f"{SCENARIO} not present")
    import evade.sim as sim
    from evade.formats.simdrive import write_drive

    scen = sim.load_scenario(SCENARIO.read_text(), source=SCENARIO.name)
    path = write_drive(sim.simulate(scen, seed=0), scen, tmp_path_factory.mktemp("sim") / "sine.mcap")
    r = fm.DriveReader(path)
    res = ncom.decode_ncom([(t * 1e-9, d) for _, t, d in r.iter_messages(topics=["/oxts/ncom"])])
    assert not any(res.problems.values()), res.problems
    tab = res.table
    return tab[np.isfinite(tab.gps_time_s) & (tab.nav_status == 4)].reset_index(drop=True)


def test_velocity_integrates_to_position_change(reference):
    tab = reference
    a, f = 6378137.0, 1 / 298.257223563
    e2 = f * (2 - f)
    lat, lon, h = (tab[c].to_numpy() for c in ("lat", "lon", "height"))
    tg = tab.gps_time_s.to_numpy()
    s2 = np.sin(lat[0]) ** 2
    rn, re = a * (1 - e2) / (1 - e2 * s2) ** 1.5 + h[0], (a / np.sqrt(1 - e2 * s2) + h[0]) * np.cos(lat[0])
    dt = np.diff(tg)

    def integral(v: np.ndarray) -> np.ndarray:
        return np.cumsum(0.5 * (v[1:] + v[:-1]) * dt)

    north, east, down = (lat[1:] - lat[0]) * rn, (lon[1:] - lon[0]) * re, -(h[1:] - h[0])
    horiz = np.hypot(integral(tab.vel_n.to_numpy()) - north, integral(tab.vel_e.to_numpy()) - east)
    assert np.hypot(north[-1], east[-1]) > 100  # the drive goes somewhere
    assert horiz.max() < 0.2  # m over the whole drive
    assert np.abs(integral(tab.vel_d.to_numpy()) - down).max() < 0.2


def test_heading_follows_course_and_gps_time_follows_the_logger(reference):
    tab = reference
    course = np.arctan2(tab.vel_e, tab.vel_n).to_numpy()
    moving = np.hypot(tab.vel_n, tab.vel_e).to_numpy() > 5
    d = np.angle(np.exp(1j * (tab.heading.to_numpy() - course)))[moving]
    assert abs(d.mean()) < 0.01  # side slip averages out over the sine manoeuvre
    assert np.abs(d).max() < 0.2  # and stays a slip angle, not a sign or axis error
    offset = tab.gps_time_s.to_numpy() - tab.t.to_numpy()
    assert np.ptp(offset) < 5e-3  # s: one clock offset (ms quantisation plus arrival jitter)
