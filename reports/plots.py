"""The thesis' figures for the user's drive (matplotlib, headless, fixed style).

Each function takes run tables (and optionally several runs for overlays) and returns a Figure
whose axes carry labelled series with units; :func:`all_figures` decides which apply to a run.
File names are deterministic: ``<key>.png``.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Mapping, Sequence

import matplotlib

matplotlib.use("Agg")      # for whoever imports pyplot after us (the figures here need no backend)
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from evade.reports.metrics import interp_onto, window_mask, wrap_angle  # noqa: E402

DEG = 180.0 / math.pi
STYLE = {
    "figure.figsize": (8.0, 5.0), "figure.dpi": 100, "axes.grid": True, "grid.alpha": 0.3,
    "axes.titlesize": 11, "axes.labelsize": 10, "legend.fontsize": 8, "lines.linewidth": 1.2,
    "savefig.bbox": "tight", "font.family": "DejaVu Sans",
}
REF_STYLE = {"color": "k", "linestyle": "--", "linewidth": 1.0}


RunData = Mapping[str, Any]  # {"label": str, "tables": {...}, "references": {...}, "metrics": {...}}


def _window(run: RunData) -> tuple[float, float] | None:
    w = run["metrics"].get("window", {}) if run.get("metrics") else {}
    return (w["t0"], w["t1"]) if w.get("t0") is not None else None


def _rel_t(t: np.ndarray, run: RunData) -> np.ndarray:
    w = _window(run)
    return t - (w[0] if w else t[0])


def _shade_outages(ax: Any, nav: pd.DataFrame, t0: float) -> None:
    """Shade GNSS outages (no GNSS update for > 1 s) on a time axis."""
    if "gnss_update" not in nav:
        return
    t = nav["t"].to_numpy(float)
    tu = t[nav["gnss_update"].to_numpy(bool)]
    if len(tu) < 2:
        return
    gaps = np.flatnonzero(np.diff(tu) > 1.0)
    for i, g in enumerate(gaps):
        ax.axvspan(tu[g] - t0, tu[g + 1] - t0, color="tab:red", alpha=0.08, label="GNSS outage" if i == 0 else None)


FAULT_COLOURS = {"gnss": "tab:red", "imu": "tab:purple", "vehicle": "tab:orange", "vse": "tab:brown",
                 "control": "tab:olive", "pps": "tab:cyan"}


def run_faults(run: RunData) -> list[Mapping[str, Any]]:
    """The fault events of a run (metrics.json run_log.faults, evade.faults)."""
    return list(((run.get("metrics") or {}).get("run_log") or {}).get("faults") or [])


def _shade_faults(ax: Any, run: RunData) -> None:
    """Shade the spans of the run's fault events that fall into the window, a line for an event
    without a span; one legend entry per kind."""
    w = _window(run)
    if w is None:
        return
    seen: set[str] = set()
    for f in run_faults(run):
        a, b = max(float(f["t_start_s"]), w[0]), min(float(f["t_end_s"]), w[1])
        if b < a:
            continue
        colour = FAULT_COLOURS.get(str(f["channel"]).split(".")[0], "tab:gray")
        label = None if f["kind"] in seen else f"fault: {f['kind']}"
        seen.add(f["kind"])
        if b > a:
            ax.axvspan(a - w[0], b - w[0], color=colour, alpha=0.12, label=label)
        else:
            ax.axvline(a - w[0], color=colour, alpha=0.5, linewidth=1.0, label=label)


def _legend(ax: Any) -> None:
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best")


def _figure(nrows: int = 1, sharex: bool = False, squeeze: bool = True, **figure_kw: Any) -> tuple[Figure, Any]:
    """A Figure in the report's STYLE and its axes (Figure.subplots, one column). A Figure of its
    own, not pyplot's: the report imports no pyplot (0.1 s of every replay's start) and keeps no
    figure registry, so a figure not returned is simply dropped; savefig draws with Agg."""
    with matplotlib.rc_context(STYLE):
        fig = Figure(**figure_kw)
        axes = fig.subplots(nrows, 1, sharex=sharex, squeeze=squeeze)
    return fig, axes


def _new(nrows: int = 1, title: str = "", sharex: bool = True) -> tuple[Figure, Any]:
    fig, axes = _figure(nrows, sharex=sharex and nrows > 1, squeeze=False, figsize=(8.0, 2.6 * nrows + 1.0))
    fig.suptitle(title)
    return fig, axes[:, 0]


def position_m_frame(runs: Sequence[RunData]) -> Figure | None:
    """Fig. 3.10-3.12: m-frame position estimate vs reference, and its error."""
    fig, (ax, axe) = _new(2, "Position in the m-frame (CG)", sharex=False)
    drawn = False
    for run in runs:
        nav, ref = run["tables"].get("nav"), run["references"].get("ref_m", run["references"].get("truth_m"))
        if nav is None or "x_m" not in nav:
            continue
        m = window_mask(nav["t"].to_numpy(float), _window(run)) & np.isfinite(nav["x_m"].to_numpy(float))
        ax.plot(nav["x_m"][m], nav["y_m"][m], label=f"{run['label']} estimate")
        if ref is not None and "x_m" in ref:
            t = nav["t"].to_numpy(float)[m]
            ex = nav["x_m"].to_numpy(float)[m] - interp_onto(t, ref["t"], ref["x_m"])
            ey = nav["y_m"].to_numpy(float)[m] - interp_onto(t, ref["t"], ref["y_m"])
            axe.plot(_rel_t(t, run), np.hypot(ex, ey), label=f"{run['label']} horizontal error")
            if "sigma_pos_n" in nav and "sigma_pos_e" in nav:
                s = np.hypot(nav["sigma_pos_n"].to_numpy(float)[m], nav["sigma_pos_e"].to_numpy(float)[m])
                axe.plot(_rel_t(t, run), 3 * s, ":", label=f"{run['label']} 3σ")
        drawn = True
    ref_run = runs[0]
    ref = ref_run["references"].get("ref_m", ref_run["references"].get("truth_m"))
    if ref is not None and "x_m" in ref:
        m = window_mask(ref["t"].to_numpy(float), _window(ref_run))
        ax.plot(ref["x_m"][m], ref["y_m"][m], label="reference", **REF_STYLE)
    if not drawn:
        return None
    ax.set_xlabel("x^m [m]"); ax.set_ylabel("y^m [m]"); _legend(ax)
    axe.set_xlabel("time in window [s]"); axe.set_ylabel("horizontal error [m]"); _legend(axe)
    return fig


def velocity_yaw_errors(runs: Sequence[RunData]) -> Figure | None:
    """Fig. 3.13-3.14: n-frame velocity and yaw errors, heading-aiding flag."""
    fig, axes = _new(3, "Velocity and yaw errors")
    drawn = False
    for run in runs:
        nav, ref = run["tables"].get("nav"), run["references"].get("ref_m", run["references"].get("truth_m"))
        if nav is None or ref is None:
            continue
        t = nav["t"].to_numpy(float)
        m = window_mask(t, _window(run))
        tr = _rel_t(t[m], run)
        for ax, (ce, cr, lab) in zip(axes[:2], (("vel_n", "vel_n", "v_n"), ("vel_e", "vel_e", "v_e"))):
            if ce in nav and cr in ref:
                ax.plot(tr, nav[ce].to_numpy(float)[m] - interp_onto(t[m], ref["t"], ref[cr]), label=f"{run['label']} {lab} error")
                ax.set_ylabel(f"{lab} error [m/s]")
        if "yaw" in nav and "yaw" in ref:
            e = wrap_angle(nav["yaw"].to_numpy(float)[m] - interp_onto(t[m], ref["t"], ref["yaw"], angle=True))
            axes[2].plot(tr, e * DEG, label=f"{run['label']} yaw error")
        if "course_aiding" in nav:
            axes[2].fill_between(tr, 0, nav["course_aiding"].to_numpy(float)[m] * 0.1, step="post", alpha=0.2,
                                 label=f"{run['label']} heading aiding active")
        _shade_outages(axes[0], nav, (_window(run) or (t[0],))[0])
        for ax in axes:
            _shade_faults(ax, run)
        drawn = True
    if not drawn:
        return None
    axes[2].set_ylabel("yaw error [deg]"); axes[2].set_xlabel("time in window [s]")
    for ax in axes:
        _legend(ax)
    return fig


def vse_states(runs: Sequence[RunData]) -> Figure | None:
    """Fig. 4.6, 4.8, 4.10: v_x, v_y, yaw rate vs the Correvit (and truth)."""
    fig, axes = _new(3, "Vehicle state estimate vs reference")
    drawn = False
    for run in runs:
        vse = run["tables"].get("vse")
        if vse is None:
            continue
        t = vse["t"].to_numpy(float)
        m = window_mask(t, _window(run))
        for ax, col, unit, k in zip(axes, ("v_x", "v_y", "yaw_rate"), ("m/s", "m/s", "deg/s"), (1, 1, DEG)):
            if col in vse:
                ax.plot(_rel_t(t[m], run), vse[col].to_numpy(float)[m] * k, label=f"{run['label']} estimate")
            ax.set_ylabel(f"{col} [{unit}]")
            _shade_faults(ax, run)
        drawn = True
    run = runs[0]
    ref = run["references"].get("correvit_cg")
    if ref is not None:
        t = ref["t"].to_numpy(float)
        m = window_mask(t, _window(run))
        for ax, col, k in zip(axes, ("v_x", "v_y", "yaw_rate"), (1, 1, DEG)):
            if col in ref:
                ax.plot(_rel_t(t[m], run), ref[col].to_numpy(float)[m] * k, label="Correvit at CG" if col != "yaw_rate" else "OxTS", **REF_STYLE)
    if not drawn:
        return None
    axes[-1].set_xlabel("time in window [s]")
    for ax in axes:
        _legend(ax)
    return fig


def vse_adaptation(runs: Sequence[RunData]) -> Figure | None:
    """Fig. 4.7, 4.9, 4.11: adaptation states with observability flags, and the accelerations
    that excite them."""
    fig, axes = _new(3, "Adaptation states, observability and accelerations")
    drawn = False
    for run in runs:
        vse = run["tables"].get("vse")
        if vse is None or "theta_fy" not in vse:
            continue
        t = vse["t"].to_numpy(float)
        m = window_mask(t, _window(run))
        tr = _rel_t(t[m], run)
        for ax, th, ob in zip(axes, ("theta_fx", "theta_fy"), ("obs_fx", "obs_fy")):
            ax.plot(tr, vse[th].to_numpy(float)[m], label=f"{run['label']} {th}")
            if ob in vse:
                ax.fill_between(tr, 0, vse[ob].to_numpy(float)[m], step="post", alpha=0.15, label=f"{run['label']} {ob} observable")
            ax.set_ylabel(f"{th} [-]")
        nav = run["tables"].get("nav")
        if nav is not None and {"a_x_cg", "a_y_cg"} <= set(nav):
            tn = nav["t"].to_numpy(float)
            mn = window_mask(tn, _window(run))
            axes[2].plot(_rel_t(tn[mn], run), nav["a_x_cg"].to_numpy(float)[mn], label=f"{run['label']} a_x")
            axes[2].plot(_rel_t(tn[mn], run), nav["a_y_cg"].to_numpy(float)[mn], label=f"{run['label']} a_y")
        drawn = True
    if not drawn:
        return None
    axes[2].set_ylabel("acceleration at CG [m/s^2]")
    axes[-1].set_xlabel("time in window [s]")
    for ax in axes:
        _legend(ax)
    return fig


def _finite(c: pd.DataFrame, col: str) -> bool:
    return col in c and bool(np.isfinite(c[col].to_numpy(float)).any())


def _longitudinal(c: pd.DataFrame) -> bool:
    """The run's controller demands an acceleration (steering/braking, ch. 5.3): v_ref is set or
    accel_ref is not identically zero. The steering-only controller's a_x,ref is a flat zero."""
    if _finite(c, "v_ref"):
        return True
    return "accel_ref" in c and bool(np.nanmax(np.abs(c["accel_ref"].to_numpy(float)), initial=0.0) > 0.0)


def control_inputs(runs: Sequence[RunData]) -> Figure | None:
    """Fig. 6.2, 6.4, 6.6, 6.9, 6.11: control inputs and lateral deviation; for the
    steering/braking controller also v_CG against v_ref (Fig. 6.9) and a_x,ref with the recorded
    demand (Fig. 6.11)."""
    ctl = [(run, run["tables"].get("control")) for run in runs]
    ctl = [(run, c) for run, c in ctl if c is not None and len(c)]
    if not ctl:
        return None
    longit = any(_longitudinal(c) for _, c in ctl)
    panels = ["steer"] + (["speed", "accel"] if longit else []) + ["dy"]
    fig, axes = _new(len(panels), "Control inputs and lateral deviation")
    ax = dict(zip(panels, axes))
    for run, c in ctl:
        t = c["t"].to_numpy(float)
        tr = _rel_t(t, run)
        lab = run["label"]
        manual = (run.get("metrics") or {}).get("control", {}).get("recorded_drive", {}).get("closed_loop") is False
        recorded = "recorded: the driver's demand" if manual else "recorded"
        if "steer_angle_ref" in c:
            ax["steer"].plot(tr, c["steer_angle_ref"].to_numpy(float) * DEG, label=f"{lab} δ_ref (MPC, recomputed)")
        if _finite(c, "recorded_steer_angle_ref"):
            ax["steer"].plot(tr, c["recorded_steer_angle_ref"].to_numpy(float) * DEG, label=f"{lab} δ_ref ({recorded})",
                             **REF_STYLE)
        if "steer_angle" in c:
            ax["steer"].plot(tr, c["steer_angle"].to_numpy(float) * DEG, ":", label=f"{lab} δ (measured)")
        if longit and _longitudinal(c):
            if "v_cg" in c:
                ax["speed"].plot(tr, c["v_cg"].to_numpy(float), label=f"{lab} v_CG (estimate)")
            if _finite(c, "v_ref"):
                ax["speed"].plot(tr, c["v_ref"].to_numpy(float), label=f"{lab} v_ref (6.3.1)",
                                 **REF_STYLE)
            if "accel_ref" in c:
                ax["accel"].plot(tr, c["accel_ref"].to_numpy(float), drawstyle="steps-post",
                                 label=f"{lab} a_x,ref (MPC, recomputed)")
            if _finite(c, "recorded_accel_ref"):
                ax["accel"].plot(tr, c["recorded_accel_ref"].to_numpy(float), drawstyle="steps-post",
                                 label=f"{lab} a_x,ref ({recorded})", **REF_STYLE)
            if _finite(c, "a_x"):
                ax["accel"].plot(tr, c["a_x"].to_numpy(float), ":", label=f"{lab} a_x (measured at CG)")
        for col, name in (("dy", "Δy (estimate)"), ("dy_true", "Δy (truth)"), ("dy_ref", "Δy (reference)")):
            if col in c:
                ax["dy"].plot(tr, c[col].to_numpy(float), label=f"{lab} {name}")
    ax["steer"].set_ylabel("steering angle [deg]")
    if longit:
        ax["speed"].set_ylabel("speed [m/s]")
        ax["accel"].set_ylabel("acceleration [m/s^2]")
    ax["dy"].set_ylabel("lateral deviation [m]"); ax["dy"].set_xlabel("time in window [s]")
    for a in axes:
        _legend(a)
    return fig


def slip_angles(runs: Sequence[RunData]) -> Figure | None:
    """Fig. 6.3, 6.5, 6.7, 6.10, 6.12: tyre slip angles against their limits, accelerations."""
    fig, axes = _new(2, "Tyre slip angles and accelerations")
    drawn = False
    for run in runs:
        c = run["tables"].get("control")
        if c is None:
            continue
        tr = _rel_t(c["t"].to_numpy(float), run)
        for axle, color in (("front", "tab:blue"), ("rear", "tab:orange")):
            if f"alpha_{axle}" in c:
                axes[0].plot(tr, c[f"alpha_{axle}"].to_numpy(float) * DEG, color=color, label=f"{run['label']} α_{axle}")
            for lim in ("min", "max"):
                col = f"alpha_{lim}_{axle}"
                if col in c:
                    axes[0].plot(tr, c[col].to_numpy(float) * DEG, color=color, linestyle=":",
                                 label=f"α_{axle} limits" if lim == "max" else None)
        nav = run["tables"].get("nav")
        if nav is not None and {"a_x_cg", "a_y_cg"} <= set(nav):
            t = nav["t"].to_numpy(float)
            m = (t >= c["t"].iloc[0]) & (t <= c["t"].iloc[-1])
            tn = _rel_t(t[m], run)
            ax_, ay_ = nav["a_x_cg"].to_numpy(float)[m], nav["a_y_cg"].to_numpy(float)[m]
            axes[1].plot(tn, ax_, label=f"{run['label']} a_x")
            axes[1].plot(tn, ay_, label=f"{run['label']} a_y")
            axes[1].plot(tn, np.hypot(ax_, ay_), label=f"{run['label']} horizontal")
        drawn = True
    if not drawn:
        return None
    axes[0].set_ylabel("slip angle [deg]"); axes[1].set_ylabel("acceleration [m/s^2]")
    axes[1].set_xlabel("time in window [s]")
    for ax in axes:
        _legend(ax)
    return fig


def top_view(runs: Sequence[RunData]) -> Figure | None:
    """Top view of path, reference and estimate over the manoeuvre."""
    fig, ax = _figure()
    drawn = False
    for run in runs:
        nav = run["tables"].get("nav")
        if nav is not None and "x_m" in nav:
            ok = np.isfinite(nav["x_m"].to_numpy(float))
            ax.plot(nav["x_m"][ok], nav["y_m"][ok], label=f"{run['label']} estimate")
            drawn = True
        c = run["tables"].get("control")
        if c is not None and "path_y" in c and "x_m" in c:
            ax.plot(c["x_m"], c["path_y"], color="tab:green", label="path")
    ref = runs[0]["references"].get("ref_m", runs[0]["references"].get("truth_m"))
    if ref is not None and "x_m" in ref:
        ok = np.isfinite(ref["x_m"].to_numpy(float))
        ax.plot(ref["x_m"][ok], ref["y_m"][ok], label="reference", **REF_STYLE)
    if not drawn:
        return None
    ax.set_xlabel("x^m [m]"); ax.set_ylabel("y^m [m]"); ax.set_title("Top view (m-frame)"); _legend(ax)
    return fig


def tune_trace(objectives: Sequence[float], expr: str = "objective", method: str = "") -> Figure:
    """``evade tune-covariances`` trace: every evaluation's objective and the best so far, a step
    function (the best changes only at an evaluation that improves it, and holds until the next
    one), over integer evaluation numbers. Failed replays (objective >= 1e12, the optimiser's wall,
    or non-finite) are not drawn."""
    from matplotlib.ticker import MaxNLocator

    vals = np.asarray(objectives, dtype=float).copy()
    vals[~np.isfinite(vals) | (vals >= 1e12)] = np.nan
    n = np.arange(1, len(vals) + 1)
    fig, ax = _figure(figsize=(7, 4))
    ax.plot(n, vals, ".", label="evaluation")
    if len(vals):
        ax.plot(n, np.fmin.accumulate(vals), drawstyle="steps-post", label="best so far")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    finite = vals[np.isfinite(vals)]
    if len(finite) and (finite > 0).all():
        ax.set_yscale("log")
    ax.set_xlabel("evaluation [-]"); ax.set_ylabel(f"{expr} (mean over drives)")
    ax.set_title("tune-covariances trace" + (f" ({method})" if method else ""))
    _legend(ax)
    return fig


FIGURES: dict[str, Callable[[Sequence[RunData]], Figure | None]] = {
    "position_m_frame": position_m_frame,
    "velocity_yaw_errors": velocity_yaw_errors,
    "vse_states": vse_states,
    "vse_adaptation": vse_adaptation,
    "control_inputs": control_inputs,
    "slip_angles": slip_angles,
    "top_view": top_view,
}


# a line of more samples than this is thinned before drawing (issue 19: a one-hour drive's
# 360 k IMU-rate rows per line cost the report seconds, and 800 pixels cannot show them)
MAX_LINE_POINTS = 8000


def envelope_indices(y: np.ndarray, buckets: int) -> np.ndarray:
    """Indices into ``y`` that keep its shape when drawn: the first and last sample and, in each
    of ``buckets`` runs of consecutive samples, the smallest and the largest (NaN counted as
    neither: a run of only NaNs keeps a NaN, so gaps stay gaps). Sorted, unique."""
    y = np.asarray(y, float)
    n = y.size
    k = max(1, -(-n // buckets))
    pad = -n % k
    low = np.concatenate([np.where(np.isnan(y), np.inf, y), np.full(pad, np.inf)]).reshape(-1, k)
    high = np.concatenate([np.where(np.isnan(y), -np.inf, y), np.full(pad, -np.inf)]).reshape(-1, k)
    start = np.arange(low.shape[0]) * k
    idx = np.concatenate([[0, n - 1], start + np.argmin(low, axis=1), start + np.argmax(high, axis=1)])
    return np.unique(np.clip(idx, 0, n - 1))


def thin_lines(fig: Figure, max_points: int = MAX_LINE_POINTS) -> None:
    """Thin every line of ``fig`` longer than ``max_points`` to its envelope
    (:func:`envelope_indices`, about max_points samples): for drawing only, the run's tables
    are not touched."""
    for ax in fig.axes:
        for line in ax.get_lines():
            x, y = np.asarray(line.get_xdata(), float), np.asarray(line.get_ydata(), float)
            if x.size > max_points and x.size == y.size:
                keep = envelope_indices(y, max_points // 2)
                line.set_data(x[keep], y[keep])


def all_figures(runs: Sequence[RunData]) -> dict[str, Figure]:
    out = {}
    for key, fn in FIGURES.items():
        fig = fn(runs)
        if fig is not None:
            thin_lines(fig)
            out[key] = fig
    return out
