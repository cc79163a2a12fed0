"""The report's fault events: a table of the run's faults (metrics.json run_log.faults) and shaded
spans on the time plots; a real replay writes the list into metrics.json and run.log."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
from click.testing import CliRunner

from evade.cli.main import cli
from evade.faults import FaultEvent
from evade.reports import plots, tables
from evade.runlog import RunLog

ROOT = Path(__file__).resolve().parents[2]


def _metrics(faults: list[FaultEvent]) -> dict:
    log = RunLog()
    log.add_faults(faults)
    return {"window": {"t0": 10.0, "t1": 20.0, "source": "test"}, "vse": {}, "run_log": log.to_dict()}


FAULTS = [FaultEvent("frozen_signal", "vehicle.wheel_speed_fl", 12.0, 15.0, 300, "wheel_speed_fl frozen", "faults"),
          FaultEvent("gnss_outage", "gnss", 5.0, 11.0, 0, "GNSS outage of 6.00 s", "nav"),
          FaultEvent("gnss_forced", "gnss", 16.0, 16.0, 3, "accepted", "nav"),
          FaultEvent("gnss_rejected", "gnss", 25.0, 26.0, 2, "outside the window", "nav")]


def test_the_fault_table_lists_every_event_in_time_order():
    t = tables.fault_table([("run", _metrics(FAULTS))])
    assert [r[0] for r in t.rows] == ["gnss_outage", "frozen_signal", "gnss_forced", "gnss_rejected"]
    assert t.rows[1][1:6] == ["vehicle.wheel_speed_fl", 12.0, 15.0, 3.0, 300]
    assert "| gnss_outage | gnss | 5.000 | 11.000 | 6.000 | 0 |" in t.to_markdown()
    assert "faults" in [x.key for x in tables.all_tables([("run", _metrics(FAULTS))])]
    assert "faults" not in [x.key for x in tables.all_tables([("run", _metrics([]))])]
    two = tables.fault_table([("a", _metrics(FAULTS[:1])), ("b", _metrics(FAULTS[1:2]))])
    assert [r[0] for r in two.rows] == ["a", "b"]


def _x_extent(patch) -> tuple[float, float]:
    """(left, right) of an axvspan, a Rectangle (matplotlib >= 3.9) or a Polygon."""
    if hasattr(patch, "get_width"):
        return float(patch.get_x()), float(patch.get_x() + patch.get_width())
    xy = np.asarray(patch.get_xy())
    return float(xy[:, 0].min()), float(xy[:, 0].max())


def test_the_time_plots_shade_the_spans_inside_the_window():
    t = np.arange(10.0, 20.0, 0.01)
    vse = pd.DataFrame({"t": t, "v_x": np.full(t.size, 15.0), "v_y": np.zeros(t.size), "yaw_rate": np.zeros(t.size)})
    run = {"label": "run", "tables": {"vse": vse}, "references": {}, "metrics": _metrics(FAULTS)}
    fig = plots.vse_states([run])
    ax = fig.axes[0]
    labels = ax.get_legend_handles_labels()[1]
    assert {"fault: frozen_signal", "fault: gnss_outage", "fault: gnss_forced"} <= set(labels)
    assert "fault: gnss_rejected" not in labels             # outside the window: not drawn
    xs = sorted(_x_extent(p) for p in ax.patches)
    assert xs == [(0.0, 1.0), (2.0, 5.0)]                     # the outage cut at the window start
    assert ax.get_xlim()[1] < 10.5                            # nothing beyond the window added


def test_a_replay_writes_its_faults_into_metrics_and_run_log(tmp_path):
    out = tmp_path / "run"
    res = CliRunner().invoke(cli, ["replay", str(ROOT / "sample_logs" / "dlc_manual_1g.mcap"), "-o", str(out),
                                   "--stages", "nav,vse", "--no-report", "--check-covariance"],
                             catch_exceptions=False)
    assert res.exit_code == 0, res.output
    m = json.loads((out / "metrics.json").read_text())
    assert isinstance(m["run_log"]["faults"], list)
    assert set(m["run_log"]["fault_totals"]) == {f["kind"] for f in m["run_log"]["faults"]}
    log_text = (out / "run.log").read_text()
    assert log_text.count("[fault] ") == len(m["run_log"]["faults"])
    assert "debug.check_covariance" not in res.output        # the check passed on the drive
