"""Metrics on constructed signals with known answers."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from evade.reports import metrics as M


def _frames(offset=0.0, shift=0.0, n=1001):
    t = np.linspace(0.0, 10.0, n)
    ref = pd.DataFrame({"t": t, "x_m": 2.0 * t, "y_m": np.sin(t), "yaw": np.full(n, math.pi - 0.01),
                        "vel_n": np.ones(n), "vel_e": np.zeros(n)})
    est = pd.DataFrame({"t": t, "x_m": 2.0 * (t - shift) + offset, "y_m": np.sin(t - shift),
                        "yaw": np.full(n, -math.pi + 0.01), "vel_n": np.ones(n) + 0.1, "vel_e": np.zeros(n)})
    return est, ref


def test_constant_offset():
    est, ref = _frames(offset=0.3)
    s = M.nav_metrics(est, ref, None)
    assert s["pos_x"]["max"] == pytest.approx(0.3)
    assert s["pos_x"]["rmse"] == pytest.approx(0.3)
    assert s["pos_y"]["max"] == pytest.approx(0.0, abs=1e-12)
    assert s["pos_hor"]["rmse"] == pytest.approx(0.3)
    assert s["pos_step_max"] == pytest.approx(0.0, abs=1e-9)
    assert s["vel_n"]["rmse"] == pytest.approx(0.1)
    assert s["vel_hor"]["max"] == pytest.approx(0.1)


def test_yaw_error_wraps_across_pi():
    est, ref = _frames()
    s = M.nav_metrics(est, ref, None)
    assert s["yaw"]["max"] == pytest.approx(0.02, abs=1e-9)


def test_step_is_the_largest_jump_of_the_error():
    est, ref = _frames()
    est.loc[est["t"] >= 5.0, "x_m"] += 0.25
    s = M.nav_metrics(est, ref, None)
    assert s["pos_step_max"] == pytest.approx(0.25)
    assert s["pos_x"]["max"] == pytest.approx(0.25)
    assert s["pos_x"]["rmse"] == pytest.approx(0.25 * math.sqrt(0.5), rel=2e-3)


def test_time_shift_gives_velocity_times_shift():
    est, ref = _frames(shift=0.05)
    s = M.nav_metrics(est, ref, (1.0, 9.0))
    assert s["pos_x"]["max"] == pytest.approx(0.1, rel=1e-6)  # 2 m/s * 0.05 s


def test_reference_is_interpolated_onto_the_estimate_time_base():
    est, ref = _frames()
    ref_coarse = ref.iloc[::10].reset_index(drop=True)  # 10 Hz reference, linear x: exact
    s = M.nav_metrics(est, ref_coarse, None)
    assert s["pos_x"]["max"] == pytest.approx(0.0, abs=1e-9)
    assert s["pos_x"]["n"] == len(est)


def test_window_restricts_samples_and_nan_outside_reference():
    est, ref = _frames(offset=1.0)
    s = M.nav_metrics(est, ref[ref["t"] <= 5.0], (0.0, 10.0))
    assert s["pos_x"]["n"] == int((est["t"] <= 5.0).sum())
    s2 = M.nav_metrics(est, ref, (2.0, 3.0))
    assert s2["pos_x"]["n"] == int(((est["t"] >= 2.0) & (est["t"] <= 3.0)).sum())


def test_error_stats_known_values():
    s = M.error_stats(np.array([3.0, -4.0, np.nan]))
    assert s["max"] == 4.0 and s["rmse"] == pytest.approx(math.sqrt(12.5)) and s["n"] == 2
    assert M.error_stats(np.array([np.nan]))["max"] is None


def test_reference_gap_is_not_bridged():
    t = np.arange(0, 10, 0.01)
    ref_t = np.concatenate([t[t < 3], t[t > 6]])
    out = M.interp_onto(t, ref_t, ref_t * 0 + 1.0)
    assert np.isnan(out[(t > 3.1) & (t < 5.9)]).all()
    assert np.isfinite(out[t < 2.9]).all()
