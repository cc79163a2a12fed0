"""The information argument of docs/nav.md "A 15-s GNSS outage from 3 s before the manoeuvre":
benchmarks/eval_nav_outage_dlc.py maps the filter's error state at t0 and at the window's end
onto the m-frame error at the end and takes its covariance from the filter's own P and
transitions. The map must reproduce the achieved error from the achieved state errors (a wrong
sign of the yaw term or of the m-frame's y axis is off by metres), and the filter's history that
``run_nav_solutions(history_out=...)`` hands out must leave the causal solution as it is."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from evade.formats.drive import open_drive
from evade.nav.replay import run_nav_solutions
from evade.runlog import RunLog

ROOT = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("eval_nav_outage_dlc", ROOT / "benchmarks" / "eval_nav_outage_dlc.py")
bench = importlib.util.module_from_spec(_spec)
sys.modules.setdefault(_spec.name, bench)      # its dataclasses look their module up there
_spec.loader.exec_module(bench)


@pytest.fixture(scope="module")
def outage_drive(tmp_path_factory):
    """The benchmark's drive (the manual lane change, wheel-speed errors, GNSS out from 3 s
    before the manoeuvre), seed 6, written the way the benchmark writes it."""
    work = tmp_path_factory.mktemp("outage")
    (path,) = bench.simulate(work, [6])
    return open_drive(path)


def test_the_history_handed_out_leaves_the_causal_solution_unchanged(outage_drive):
    prof = outage_drive.profile.with_set(["nav.smoother=none"])
    plain, _ = run_nav_solutions(outage_drive.tables, prof, RunLog())
    hist: dict = {}
    with_history, _ = run_nav_solutions(outage_drive.tables, prof, RunLog(), history_out=hist)
    pd.testing.assert_frame_equal(plain, with_history)
    n = len(hist["t"])
    assert n > 0.9 * np.isfinite(plain["lat"].to_numpy(float)).sum()
    assert hist["x"].shape[0] == hist["P"].shape[0] == hist["u"].shape[0] == n
    assert np.all(np.diff(hist["t"]) > 0)
    assert hist["q_psd"].ndim == 1 and hist["dt_nominal"] == pytest.approx(0.01)


def test_the_end_error_map_reproduces_the_achieved_error_and_its_covariance_is_positive(outage_drive):
    e = bench.end_information(outage_drive, [])
    assert e.updates_in_window == 0          # nothing corrects the state inside the window
    assert e.map_error_m < 0.01               # the linear map on the achieved errors (the achieved end error: 0.5 m)
    assert 0.1 < e.sigma_lon_m < 1.0 and 0.1 < e.sigma_lat_m < 1.0
    assert math.isfinite(e.nees) and e.nees > 0.0
    assert 0.0 < e.p_exceed_lon <= e.p_exceed < 1.0
