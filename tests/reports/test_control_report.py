"""The control section of the report: a manually driven drive (no controller commands, or a
recorded car far off the eq. 6.1 path, or a steering demand that is not a sampled controller's)
is said to be open loop and not compared with Table 6.3; a drive the MPC drove is. The MPC step
time max is shown with and without the first step (solver warm-up)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg

from evade.formats.rundir import write_run
from evade.reports.metrics import control_metrics, recorded_drive
from evade.reports.report import write_report
from evade.reports.tables import control_table, summary_lines

REPO = Path(__file__).resolve().parents[2]


def _replay(name):
    drive = REPO / "sample_logs" / f"{name}.mcap"
    if not drive.exists():
        pytest.skip(f"{drive} not present")
    from evade import pipeline
    from evade.formats.drive import open_drive
    from evade.reports import metrics as metrics_mod

    d = open_drive(drive)
    res = pipeline.replay(d.tables, d.truth, d.profile, d.log)
    return d, res, metrics_mod.compute(res, d.log, tables=d.tables)


@pytest.fixture(scope="module")
def replays():
    return {n: _replay(n) for n in ("dlc_manual_1g", "sine_manual_1g", "evasion_brake_20")}


@pytest.mark.parametrize("name", ["dlc_manual_1g", "sine_manual_1g"])
def test_manual_drive_is_open_loop_and_not_compared_with_table_6_3(replays, name, tmp_path):
    d, res, m = replays[name]
    rd = m["control"]["recorded_drive"]
    assert rd["closed_loop"] is False, rd
    out = tmp_path / name
    write_run(out, tables=res.tables(), references=res.references, metrics=m, profile_toml="", run_meta={}, log_text="")
    write_report([out], out, plots_enabled=False)
    md = (out / "report.md").read_text()
    ctl = md[md.index("Control"):]
    assert f"| quantity | unit | {name} |\n" in ctl        # no thesis comparison column
    assert not any("Table 6.3" in c for c in control_table([(name, m)]).columns)
    assert "open loop on a manually driven drive" in ctl
    assert "not comparable with Table 6.3" in ctl
    assert "deviation from the eq. 6.1 path the controller would steer back to" in ctl
    assert any("manually driven" in line for line in summary_lines(m))


def test_manual_drive_detection_reasons(replays):
    # sine: the recorded car is metres off the DLC path; dlc: the demand changes at every 10 ms sample
    assert "deviated up to" in replays["sine_manual_1g"][2]["control"]["recorded_drive"]["basis"]
    rd = replays["dlc_manual_1g"][2]["control"]["recorded_drive"]
    assert rd["commands_hold_s"] == pytest.approx(0.01, abs=1e-3)
    # without the drive's commands table only the path deviation is left: the DLC drive is unknown
    _, res, _ = replays["dlc_manual_1g"]
    m = control_metrics(res.control, res.references, (res.window[0], res.window[1]))
    assert m["recorded_drive"]["closed_loop"] is None
    t = control_table([("r", {"control": m})])
    assert any("could not tell" in n for n in t.notes)


def test_mpc_driven_drive_is_compared_with_table_6_3(replays):
    _, res, m = replays["evasion_brake_20"]
    rd = m["control"]["recorded_drive"]
    assert rd["closed_loop"] is True and rd["commands_hold_s"] == pytest.approx(0.04, abs=1e-3)
    assert m["control"]["controller"] == "combined"
    t = control_table([("run", m)])
    assert "Table 6.3 (steering/braking, low-cost)" in t.columns
    row = next(r for r in t.rows if r[0] == "velocity error RMSE")
    assert row[-1] == pytest.approx(0.97)
    assert not any("manually driven" in n for n in t.notes)
    assert m["control"]["vs_recorded"]["steer_angle_ref"]["rmse"] < np.radians(5)


def test_no_recorded_commands_is_open_loop():
    ctl = pd.DataFrame({"t": np.arange(10) * 0.02, "recorded_steer_angle_ref": np.nan})
    assert recorded_drive(ctl, None, None, None)["closed_loop"] is False
    assert recorded_drive(ctl.drop(columns="recorded_steer_angle_ref"), None, None, 0.1)["closed_loop"] is False


def test_step_time_max_with_and_without_the_warm_up():
    t = np.arange(50) * 0.02
    step = np.full(50, 0.4)
    step[0], step[10] = 21.0, 0.9
    ctl = pd.DataFrame({"t": t, "dy": np.zeros(50), "step_ms": step, "solve_ms": step / 4})
    m = control_metrics(ctl, {}, (0.0, 1.0))
    assert m["step_ms"]["max"] == 21.0                   # the documented meaning: all steps
    assert m["step_ms"]["first"] == 21.0 and m["step_ms"]["max_after_first"] == 0.9
    m2 = control_metrics(ctl, {}, (0.1, 1.0))            # window after the first step: no warm-up in it
    assert m2["step_ms"]["first"] is None and m2["step_ms"]["max_after_first"] == m2["step_ms"]["max"] == 0.9
    t6 = control_table([("r", {"control": m})])
    rows = {r[0]: r[2] for r in t6.rows}
    assert rows["MPC step time max (all steps)"] == 21.0
    assert rows["MPC step time max without the first step"] == 0.9
    assert rows["MPC first step (solver warm-up)"] == 21.0
    assert any("warm-up" in n for n in t6.notes)


def _labels(ax):
    return [line.get_label() for line in ax.get_lines()]


def test_control_inputs_of_the_steering_braking_controller(replays):
    from evade.reports import plots

    _, res, m = replays["evasion_brake_20"]
    fig = plots.control_inputs([{"label": "eb", "tables": res.tables(), "references": res.references, "metrics": m}])
    axes = fig.axes
    assert len(axes) == 4
    speed, accel = axes[1], axes[2]
    assert "eb v_ref (6.3.1)" in _labels(speed) and "eb v_CG (estimate)" in _labels(speed)
    assert "eb a_x,ref (recorded)" in _labels(accel) and "eb a_x,ref (MPC, recomputed)" in _labels(accel)
    rec = next(line for line in accel.get_lines() if line.get_label() == "eb a_x,ref (recorded)")
    assert np.nanmin(rec.get_ydata()) < -5                         # the recorded braking is drawn
    assert speed.get_ylabel() == "speed [m/s]" and accel.get_ylabel() == "acceleration [m/s^2]"


def test_control_inputs_of_the_steering_only_controller_has_no_flat_accel_panel(replays):
    from evade.reports import plots

    _, res, m = replays["dlc_manual_1g"]
    assert (res.control["accel_ref"] == 0).all()
    fig = plots.control_inputs([{"label": "dm", "tables": res.tables(), "references": res.references, "metrics": m}])
    assert len(fig.axes) == 2
    assert not any("a_x,ref" in lab for ax in fig.axes for lab in _labels(ax))
    assert "dm δ_ref (recorded: the driver's demand)" in _labels(fig.axes[0])


def test_tune_trace_best_so_far_is_a_step_function_on_integer_ticks():
    from evade.reports import plots

    fig = plots.tune_trace([3.0, 2.0, 2.5, 1e12, 1.5, 1.7, 1.6], "consistency", "nelder-mead")
    ax = fig.axes[0]
    best = next(line for line in ax.get_lines() if line.get_label() == "best so far")
    assert best.get_drawstyle() == "steps-post"
    assert list(best.get_ydata()) == [3.0, 2.0, 2.0, 2.0, 1.5, 1.5, 1.5]   # the failed replay is not a best
    evals = next(line for line in ax.get_lines() if line.get_label() == "evaluation")
    assert np.isnan(evals.get_ydata()[3])
    FigureCanvasAgg(fig).draw()          # the report's own figures have no backend canvas of their own
    ticks = [t for t in ax.get_xticks() if ax.get_xlim()[0] <= t <= ax.get_xlim()[1]]
    assert ticks and all(float(t).is_integer() for t in ticks)
    # few evaluations: still integer ticks, no 0.5 steps
    fig = plots.tune_trace([2.0, 1.0], "x")
    FigureCanvasAgg(fig).draw()          # the report's own figures have no backend canvas of their own
    ax = fig.axes[0]
    assert all(float(t).is_integer() for t in ax.get_xticks())


def test_undecided_drive_gets_no_table_6_3_column(replays):
    _, res, _ = replays["dlc_manual_1g"]
    m = control_metrics(res.control, res.references, (res.window[0], res.window[1]))   # no commands table
    assert m["recorded_drive"]["closed_loop"] is None
    t = control_table([("r", {"control": m})])
    assert t.columns == ["quantity", "unit", "r"]
