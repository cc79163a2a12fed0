"""End to end: the simulated sample drive MCAP, decoded and time-synchronised by evade.formats,
through the navigation filter (the decoded GNSS rows carry t_valid from the time pulse)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from evade.nav import reference_m_frame, run_nav, truth_m_frame
from evade.runlog import RunLog

DRIVE = Path(__file__).resolve().parents[2] / "sample_logs" / "dlc_manual_1g.mcap"
_spec = importlib.util.spec_from_file_location("nav_sim_validation", Path(__file__).with_name("test_sim_validation.py"))


@pytest.mark.skipif(not DRIVE.is_file(), reason="sample_logs/dlc_manual_1g.mcap not present")
def test_sample_drive_mcap_through_the_filter():
    drive_mod = pytest.importorskip("evade.formats.drive")
    val = importlib.util.module_from_spec(_spec)
    _spec.loader.exec_module(val)
    drive = drive_mod.open_drive(DRIVE)
    assert np.isfinite(drive.tables["gnss"]["t_valid"]).all()
    delay = (drive.tables["gnss"]["t_avail"] - drive.tables["gnss"]["t_valid"]).to_numpy()
    assert 0.15 < delay.mean() < 0.22
    log = RunLog()
    prof = drive.profile.with_set(val.SIM_MATCHED)
    nav = run_nav(drive.tables, prof, log)
    assert len(nav) == len(drive.tables["imu"])
    assert set(nav["mode"]) == {"init", "nominal", "lwm"}
    assert log.counters["nav.gnss_updates"] > 100
    m = (nav["maneuver_active"] & (nav["mode"] != "init")).to_numpy()
    t0 = float(nav["t"].to_numpy()[m][0])
    r = val.window_metrics(nav, truth_m_frame(drive.truth, t0, prof))
    assert r["hor_max"] <= 0.24 and r["hor_rms"] <= 0.15 and r["step"] <= 0.07 and r["yaw_rms"] <= 0.29
    r = val.window_metrics(nav, reference_m_frame(drive.tables["reference"], t0, prof))
    assert r["hor_rms"] <= 0.15 and r["yaw_rms"] <= 0.29
