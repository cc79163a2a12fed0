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


def _damaged_imu(imu):
    """The sample drive's IMU with a bridged 60-ms gap, a repeated time stamp and a 3-s gap that
    re-initialises the filter (> nav.imu_gap_max_s = 2.5 s), all while the CAN rows go on."""
    imu = imu.reset_index(drop=True)
    t = imu["t"].to_numpy() - imu["t"].iat[0]
    keep = np.ones(len(imu), bool)
    keep[(t > 8.0) & (t < 8.06)] = False
    keep[(t > 15.0) & (t < 18.0)] = False
    imu = imu[keep].reset_index(drop=True)
    k = int(np.searchsorted(imu["t"].to_numpy() - imu["t"].iat[0], 11.0))
    imu.loc[k + 1, "t"] = imu.loc[k, "t"]                 # a repeated time stamp (the table is sorted)
    return imu


@pytest.mark.skipif(not DRIVE.is_file(), reason="sample_logs/dlc_manual_1g.mcap not present")
@pytest.mark.parametrize("case", ["clean", "damaged", "rts", "lwm", "gnss_outage"])
def test_batched_can_rows_give_the_one_event_at_a_time_filter(case, monkeypatch):
    """run_nav_solutions hands the filter the IMU samples and CAN rows between two GNSS epochs
    in one compiled call (NavigationFilter.feed_imu_with_vehicle): nav.parquet, the smoothed table
    and the run log's counters and events equal those of feed_imu and on_vehicle one event at a
    time, bit for bit, with IMU gaps, a repeated time stamp, the RTS history and the manoeuvre
    mode's wheel rule."""
    from evade.formats.drive import open_drive
    from evade.nav.filter import NavigationFilter
    from evade.nav.replay import run_nav_solutions

    drive = open_drive(DRIVE)
    tables, prof = dict(drive.tables), drive.profile
    if case == "damaged":
        tables["imu"] = _damaged_imu(tables["imu"])
    if case == "rts":
        prof = prof.with_set(["nav.smoother=rts"])
    if case == "lwm":
        prof = prof.with_set(["nav.maneuver_mode=lwm", "nav.wheel_in_maneuver=false", "nav.vehicle_aid_rate_hz=50"])
    if case == "gnss_outage":        # 3 s without GNSS: more samples between two epochs than the buffer holds,
        prof = prof.with_set(["nav.smoother=rts"])          # whose overwritten slots go into the RTS history
        g = tables["gnss"]
        t_g = g["t_avail"].to_numpy() - g["t_avail"].iat[0]
        tables["gnss"] = g[(t_g < 10.0) | (t_g > 13.0)].reset_index(drop=True)

    def run():
        log = RunLog()
        causal, smoothed = run_nav_solutions(tables, prof, log)
        return causal, smoothed, log

    batched = run()
    calls = []
    real = NavigationFilter.feed_imu_with_vehicle
    monkeypatch.setattr(NavigationFilter, "feed_imu_with_vehicle",
                        lambda self, *a: calls.append(len(a[0]) >= self.buf.capacity) or real(self, *a))
    run()
    assert len(calls) > 100                                   # the batched path ran
    assert any(calls) == (case == "gnss_outage")              # and cut a batch at the buffer's length
    monkeypatch.setattr(NavigationFilter, "vehicle_batches", lambda self: False)
    single = run()
    for a, b in zip(batched[:2], single[:2]):
        if b is None:
            assert a is None
            continue
        assert list(a.columns) == list(b.columns)
        for c in b.columns:
            np.testing.assert_array_equal(a[c].to_numpy(), b[c].to_numpy(), err_msg=c)
    assert batched[2].counters == single[2].counters
    assert [(e.key, e.t) for e in batched[2].events] == [(e.key, e.t) for e in single[2].events]
    assert batched[2].counters["nav.wheel_updates"] + batched[2].counters["nav.nhc_updates"] > 100
    if case == "damaged":
        assert batched[2].counters["nav.imu_gaps_bridged"] >= 1 and batched[2].counters["nav.reinit"] >= 1
        assert batched[2].counters["nav.imu_non_monotonic"] >= 1
    if case == "lwm":
        assert batched[2].counters["nav.wheel_off_in_maneuver"] > 0
