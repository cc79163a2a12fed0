"""Every fault of benchmarks/reliability.py, written into a simulated drive the way the benchmark
writes it, replayed with the covariance debug check on (debug.check_covariance): no covariance
fails the check, and the run log has the fault as an event of its kind whose span covers the
damaged one. (The figures of docs/reliability.md come from the benchmark itself.)"""

from __future__ import annotations

import dataclasses
import importlib.util
import sys
from pathlib import Path

import pytest

from evade import faults as fk
from evade import pipeline
from evade.formats.drive import open_drive
from evade.runlog import RunLog

ROOT = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("reliability_benchmark", ROOT / "benchmarks" / "reliability.py")
bench = importlib.util.module_from_spec(_spec)
sys.modules.setdefault(_spec.name, bench)      # its dataclasses look their module up there
_spec.loader.exec_module(bench)

DURATION_S = 45.0
AFTER_MANEUVER_S = 24.0     # the scenario's lane change is at 13-19 s: the faults go on the straight after it
# fault name -> the kind of event it must give (None: none expected, the drive absorbs it)
EXPECTED = {
    "none (the undamaged replay)": None,
    "GNSS outage 5 s": fk.GNSS_OUTAGE,
    "GNSS outage 15 s": fk.GNSS_OUTAGE,
    "GNSS outage 60 s": fk.GNSS_OUTAGE,
    "GNSS jump 5 m": None,             # partly admitted, partly rejected: depends on the seed
    "GNSS jump 20 m": fk.GNSS_REJECTED,
    "GNSS jump 100 m": fk.GNSS_REJECTED,
    "GNSS 3 m off, reports 1 cm": None,
    "IMU dropout 50 ms": None,         # bridged (below nav.imu_gap_max_s)
    "IMU dropout 2 s": fk.IMU_GAP,
    "wheel speeds frozen": fk.FROZEN_SIGNAL,
    "steering frozen": None,           # held on a straight: not a fault
    "CAN NaN / out of range": fk.CAN_NAN,
    "time pulse lost 30 s": fk.TIME_PULSE_LOST,
    "log_time jumps back 0.5 s": fk.LOG_TIME_BACK,
}


@pytest.fixture(scope="module")
def sim_drive(tmp_path_factory):
    d = tmp_path_factory.mktemp("reliability")
    path = bench.simulate(DURATION_S, 0, d)
    return path, open_drive(path), d


def test_the_table_covers_every_fault_of_the_benchmark():
    assert set(EXPECTED) == {f.name for f in bench.faults(DURATION_S)}


@pytest.mark.slow
@pytest.mark.parametrize("fault", bench.faults(DURATION_S), ids=lambda f: f.name)
def test_each_fault_passes_the_covariance_check_and_is_an_event(sim_drive, fault):
    """(Inside the lane change the filter weighs the GNSS position low, nav.maneuver_mode = lwm,
    so a 20-m jump there passes the gate with a small NIS: the faults go after it.)"""
    path, drive, d = sim_drive
    if fault.start_s == 0.3 * DURATION_S:
        fault = dataclasses.replace(fault, start_s=AFTER_MANEUVER_S)
    t_start = float(drive.tables["imu"]["t"].iloc[0])
    t0, t1 = t_start + fault.start_s, t_start + fault.start_s + fault.length_s
    if fault.raw:
        tables = open_drive(bench.without_pulses(path, t0, t1, d / f"nopps_{fault.start_s}.mcap")).tables
    else:
        tables = {k: v.copy() for k, v in drive.tables.items()}
        fault.apply(tables, t0, t1)
    profile = drive.profile.overlay({"debug": {"check_covariance": True}}, "test")
    log = RunLog()
    pipeline.replay(tables, drive.truth, profile, log, stages=("nav", "vse"))   # raises if a P fails
    kind = EXPECTED[fault.name]
    if kind is None:
        return
    events = [f for f in log.faults if f.kind == kind]
    assert events, f"{fault.name}: no {kind} event in {sorted({f.kind for f in log.faults})}"
    if fault.length_s > 0.5:
        # the event overlaps the damaged span, within a GNSS epoch / a pulse of its edges
        assert any(f.t_start_s <= t1 + 1.0 and f.t_end_s >= t0 - 1.0 for f in events), events
