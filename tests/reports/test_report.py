"""Report on a run directory with constructed tables: every table row in the HTML, images
embedded, no network references; plots carry their series and labels."""

from __future__ import annotations

import re

import numpy as np
import pandas as pd
import pytest
from matplotlib.figure import Figure

from evade.formats.rundir import read_run, write_run
from evade.reports import plots
from evade.reports.report import write_report
from evade.reports.tables import all_tables


def _run(tmp_path, name="run_a", offset=0.1, stages=("nav", "vse")):
    t = np.arange(0.0, 20.0, 0.01)
    ref = pd.DataFrame({"t": t, "x_m": 15 * (t - 10), "y_m": np.sin(t), "yaw": np.zeros_like(t),
                        "vel_n": np.full_like(t, 15.0), "vel_e": np.zeros_like(t)})
    nav = pd.DataFrame({"t": t, "x_m": ref.x_m + offset, "y_m": ref.y_m, "yaw": np.full_like(t, 0.001),
                        "vel_n": ref.vel_n + 0.02, "vel_e": ref.vel_e, "gnss_update": (np.arange(len(t)) % 20) == 0,
                        "sigma_pos_n": np.full_like(t, 0.05), "sigma_pos_e": np.full_like(t, 0.05)})
    vse = pd.DataFrame({"t": t, "v_x": np.full_like(t, 15.05), "v_y": 0.1 * np.sin(t), "yaw_rate": np.zeros_like(t),
                        "theta_fx": np.ones_like(t), "theta_fy": np.ones_like(t), "obs_fx": t > 5, "obs_fy": t > 8,
                        "active": np.ones_like(t, bool)})
    corr = pd.DataFrame({"t": t, "v_x": np.full_like(t, 15.0), "v_y": 0.1 * np.sin(t), "yaw_rate": np.zeros_like(t)})
    from evade.pipeline import ReplayResult
    from evade.reports.metrics import compute

    res = ReplayResult(nav=nav, vse=vse if "vse" in stages else None, references={"ref_m": ref, "correvit_cg": corr},
                       window=(10.0, 15.0, "maneuver flag"))
    metrics = compute(res)
    out = tmp_path / name
    write_run(out, tables=res.tables(), references=res.references, metrics=metrics, profile_toml="",
              run_meta={"drive": "x.mcap"}, log_text="")
    return out, metrics


def test_nav_metrics_known_offset(tmp_path):
    _, m = _run(tmp_path)
    assert m["nav"]["pos_x"]["max"] == pytest.approx(0.1)
    assert m["nav"]["vel_n"]["rmse"] == pytest.approx(0.02)
    assert m["vse"]["vx"]["rmse"] == pytest.approx(0.05)
    assert m["window"]["source"] == "maneuver flag"


def test_html_holds_every_table_row_and_no_network(tmp_path):
    out, m = _run(tmp_path)
    res = write_report([out], out)
    html = (out / "report.html").read_text()
    for t in all_tables([("run_a", m)]):
        for row in t.rows:
            assert f"<td>{row[0]}</td>" in html.replace("&#x27;", "'") or row[0] in html
    assert "data:image/png;base64," in html
    assert not re.search(r"(src|href)=['\"]https?://", html)
    assert "report.md" in res["written"] and (out / "position_m_frame.png").exists()
    assert "| horizontal position | m |" in (out / "report.md").read_text()


def test_several_runs_side_by_side_and_missing_stage(tmp_path):
    a, _ = _run(tmp_path, "lwm", 0.1)
    b, _ = _run(tmp_path, "dr", 0.3, stages=("nav",))
    res = write_report([a, b], tmp_path / "cmp")
    md = (tmp_path / "cmp" / "report.md").read_text()
    assert "| lwm | oxts | 0.100 | 0.100 |" in md and "| dr | oxts | 0.300 | 0.300 |" in md
    assert any("dr: vse.parquet" in m for m in res["missing"])


def test_plot_has_labelled_series(tmp_path):
    out, _ = _run(tmp_path)
    run = read_run(out)
    fig = plots.position_m_frame([{"label": "r", "tables": run.tables, "references": run.references, "metrics": run.metrics}])
    ax, axe = fig.axes[:2]
    labels = [l.get_label() for l in ax.get_lines()]
    assert "r estimate" in labels and "reference" in labels
    assert ax.get_xlabel() == "x^m [m]" and axe.get_ylabel() == "horizontal error [m]"
    err = axe.get_lines()[0].get_ydata()
    assert np.allclose(err, 0.1, atol=1e-9)


def test_read_run_rejects_a_non_run_directory(tmp_path):
    from evade.errors import EvadeError

    with pytest.raises(EvadeError, match="not a run directory|neither stage tables"):
        read_run(tmp_path)


def test_figure_keys_are_the_figures_the_report_draws():
    """evade.reports.FIGURE_KEYS (read when a run directory's files are recognised, without
    matplotlib) lists exactly evade.reports.plots.FIGURES."""
    from evade.reports import FIGURE_KEYS, plots

    assert FIGURE_KEYS == tuple(plots.FIGURES)


def test_long_lines_are_thinned_to_their_envelope_for_drawing():
    """reports.plots.thin_lines: a line of 100 k samples is drawn from about MAX_LINE_POINTS of
    them, its extremes, ends and NaN gap kept; a short line is left as it is."""
    import numpy as np

    from evade.reports import plots

    t = np.linspace(0.0, 3600.0, 100_000)
    y = np.sin(t / 30.0) + 1e-3 * np.cos(7.0 * t)
    y[54_321] = 5.0                                   # a one-sample spike
    y[20_000:20_500] = np.nan                         # a gap
    fig = Figure()
    ax = fig.subplots()
    long_line, = ax.plot(t, y)
    short_line, = ax.plot(t[:100], y[:100])
    plots.thin_lines(fig)
    xs, ys = long_line.get_xdata(), long_line.get_ydata()
    assert len(xs) <= plots.MAX_LINE_POINTS + 2
    assert np.nanmax(ys) == 5.0 and np.nanmin(ys) == np.nanmin(y)
    assert xs[0] == t[0] and xs[-1] == t[-1] and np.all(np.diff(xs) > 0)
    assert np.isnan(ys[(xs > t[20_000]) & (xs < t[20_499])]).any()
    assert len(short_line.get_xdata()) == 100
