"""Tables in the layout of the thesis, from metrics.json content of one or several runs.

Navigation (Table 3.1), vehicle state estimation (ch. 4.7) and control (Table 6.3), each with the
raw-sensor baseline beside the filter where the run has one; rendered as Markdown, CSV or JSON.
Units at the edge: position in m, velocity in m/s, angles in deg, yaw rate in deg/s.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

DEG = 180.0 / math.pi


@dataclass
class Table:
    key: str
    title: str
    columns: list[str]
    rows: list[list[Any]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def to_markdown(self) -> str:
        def fmt(v: Any) -> str:
            if v is None or (isinstance(v, float) and not math.isfinite(v)):
                return "–"
            if isinstance(v, float):
                return f"{v:.3f}"
            return str(v)

        lines = [f"**{self.title}**", "", "| " + " | ".join(self.columns) + " |",
                 "| " + " | ".join("---" if i == 0 else "---:" for i in range(len(self.columns))) + " |"]
        lines += ["| " + " | ".join(fmt(v) for v in row) + " |" for row in self.rows]
        lines += [""] + [f"_{n}_" for n in self.notes]
        return "\n".join(lines).rstrip() + "\n"

    def to_csv(self) -> str:
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(self.columns)
        w.writerows(self.rows)
        return buf.getvalue()

    def to_dict(self) -> dict[str, Any]:
        return {"key": self.key, "title": self.title, "columns": self.columns, "rows": self.rows, "notes": self.notes}


def _get(m: Mapping[str, Any], *path: str) -> Any:
    node: Any = m
    for p in path:
        if not isinstance(node, Mapping) or p not in node:
            return None
        node = node[p]
    return node


def _scaled(v: Any, k: float) -> Any:
    return v * k if isinstance(v, (int, float)) and v is not None else None


NAV_ROWS = [  # (label, metric key, unit scale, unit)
    ("x^m position", "pos_x", 1.0, "m"),
    ("y^m position", "pos_y", 1.0, "m"),
    ("horizontal position", "pos_hor", 1.0, "m"),
    ("v_n velocity", "vel_n", 1.0, "m/s"),
    ("v_e velocity", "vel_e", 1.0, "m/s"),
    ("horizontal velocity", "vel_hor", 1.0, "m/s"),
    ("yaw angle", "yaw", DEG, "deg"),
]
VSE_ROWS = [
    ("v_x", "vx", 1.0, "m/s"),
    ("v_y", "vy", 1.0, "m/s"),
    ("yaw rate", "yaw_rate", DEG, "deg/s"),
]


def _error_table(key: str, title: str, section: str, rows_spec: Sequence[tuple[str, str, float, str]],
                 runs: Sequence[tuple[str, Mapping[str, Any]]], extra: Sequence[tuple[str, str]] = ()) -> Table:
    """Rows: quantities; columns per run (and per comparison in ``extra``): max |e| and RMSE."""
    cols = ["quantity", "unit"]
    sources: list[tuple[str, str | None]] = []  # (run label, sub-key)
    for label, m in runs:
        ref = _get(m, section, "reference")
        sources.append((label, None))
        cols += [f"{label} max ({ref or 'no reference'})", f"{label} RMSE"]
        for sub, sub_label in extra:
            if _get(m, section, sub) is not None:
                sources.append((label, sub))
                cols += [f"{label} {sub_label} max", f"{label} {sub_label} RMSE"]
    t = Table(key, title, cols)
    lookup = dict(runs)
    for qlabel, mkey, scale, unit in rows_spec:
        row: list[Any] = [qlabel, unit]
        for label, sub in sources:
            node = _get(lookup[label], section, *((sub,) if sub else ()), mkey) or {}
            row += [_scaled(node.get("max"), scale), _scaled(node.get("rmse"), scale)]
        t.rows.append(row)
    return t


# comparisons beside a run's own nav.* figures: metrics.json sub-key -> column label
NAV_EXTRAS = (("vs_truth", "vs truth"), ("causal", "causal"), ("baseline_gnss", "GNSS only"),
              ("reference_vs_truth", "OxTS vs truth"))


def nav_table(runs: Sequence[tuple[str, Mapping[str, Any]]]) -> Table:
    t = _error_table("nav", "Navigation performance over the evaluation window (cf. Table 3.1)", "nav", NAV_ROWS, runs,
                     extra=NAV_EXTRAS)
    step = ["largest position step", "m"]
    for label, m in runs:
        step += [_get(m, "nav", "pos_step_max"), None]
        for sub, _ in NAV_EXTRAS:
            if _get(m, "nav", sub) is not None:
                step += [_get(m, "nav", sub, "pos_step_max"), None]
    t.rows.append(step)
    t.notes.append("m-frame position at CG (origin at CG at manoeuvre start), n-frame velocity at the IMU, yaw wrapped to ±180°; GNSS only: the receiver's position moved to CG with the filter's attitude, at 5 Hz.")
    if any(_get(m, "nav", "causal") is not None for _, m in runs):
        t.notes.append("causal: with nav.smoother the run's own columns are the smoothed solution; causal is the real-time solution of the same filter pass, which the estimator and the controller read.")
    if any(_get(m, "nav", "reference_vs_truth") is not None for _, m in runs):
        t.notes.append("OxTS vs truth (simulated drives): the reference itself against the truth, the part of every figure against the OxTS that is the reference's own error.")
    return t


def vse_table(runs: Sequence[tuple[str, Mapping[str, Any]]]) -> Table:
    t = _error_table("vse", "Vehicle state estimation over the evaluation window (cf. ch. 4.7)", "vse", VSE_ROWS, runs,
                     extra=(("vs_truth", "vs truth"), ("baseline_wheel_speed", "wheel speeds")))
    for name in ("theta_fx", "theta_fy"):
        row: list[Any] = [f"{name} at window end", "-"]
        for label, m in runs:
            n_cols = 2 + 2 * sum(1 for sub in ("vs_truth", "baseline_wheel_speed") if _get(m, "vse", sub) is not None)
            row += [_get(m, "vse", name)] + [None] * (n_cols - 1)
        t.rows.append(row)
    t.notes.append("Reference: Correvit transferred to CG (yaw rate from the OxTS), or the simulator's truth.")
    return t


# Table 6.3 of the thesis: the nominal controllers fed by the low-cost navigation, closed loop
# (lateral deviation max / RMSE [m], velocity error max / RMSE [m/s])
TABLE_6_3 = {
    "lateral": {("dy", "max"): 0.33, ("dy", "rmse"): 0.18},
    "combined": {("dy", "max"): 0.41, ("dy", "rmse"): 0.20, ("v_cg", "max"): 1.53, ("v_cg", "rmse"): 0.97},
}
CONTROLLER_NAMES = {"lateral": "steering-only", "combined": "steering/braking"}
MANUAL_NOTE = ("{label}: open loop on a manually driven drive: the driver did not follow the evasion path, Δy is "
               "the deviation from the eq. 6.1 path the controller would steer back to; not comparable with "
               "Table 6.3 ({basis}). The recorded commands are the driver's demands, so 'recomputed − recorded' "
               "compares the MPC with the driver.")
UNKNOWN_NOTE = ("{label}: {basis}; so no Table 6.3 column: the comparison holds only if the MPC drove the "
                "recorded car along the eq. 6.1 path.")


def closed_loop_drive(m: Mapping[str, Any]) -> bool | None:
    """True/False/None: the recorded drive was driven by a controller along the path (metrics
    control.recorded_drive.closed_loop; None for runs that do not say)."""
    return _get(m, "control", "recorded_drive", "closed_loop")


def control_table(runs: Sequence[tuple[str, Mapping[str, Any]]]) -> Table:
    """Table 6.3 layout. The thesis' values stand beside a run only when the recorded drive was
    driven by a controller (control.recorded_drive.closed_loop true); a manually driven one
    (false) gets a note saying why it is not comparable, an undecided one (None) says so."""
    cols = ["quantity", "unit"]
    sources: list[tuple[str, str | None]] = []   # (run label, None | controller kind of the thesis column)
    lookup = dict(runs)
    for label, m in runs:
        cols.append(label)
        sources.append((label, None))
        kind = _get(m, "control", "controller")
        if closed_loop_drive(m) is True and kind in TABLE_6_3:
            cols.append(f"Table 6.3 ({CONTROLLER_NAMES[kind]}, low-cost)")
            sources.append((label, kind))
    manual = [label for label, m in runs if closed_loop_drive(m) is False]
    title = "Control performance over the manoeuvre (cf. Table 6.3)"
    if manual and len(manual) == len(runs):
        title = "Control recomputed open loop over the manoeuvre (manually driven drive: not comparable with Table 6.3)"
    t = Table("control", title, cols)
    spec = [
        ("lateral deviation max (estimate)", ("dy", "max"), "m"),
        ("lateral deviation RMSE (estimate)", ("dy", "rmse"), "m"),
        ("lateral deviation max (truth)", ("dy_true", "max"), "m"),
        ("lateral deviation RMSE (truth)", ("dy_true", "rmse"), "m"),
        ("lateral deviation max (reference)", ("dy_ref", "max"), "m"),
        ("lateral deviation RMSE (reference)", ("dy_ref", "rmse"), "m"),
        ("velocity error max", ("v_cg", "max"), "m/s"),
        ("velocity error RMSE", ("v_cg", "rmse"), "m/s"),
        ("steering recomputed − recorded RMSE", ("vs_recorded", "steer_angle_ref", "rmse"), "deg"),
        ("steering recomputed − recorded max", ("vs_recorded", "steer_angle_ref", "max"), "deg"),
        ("a_x,ref recomputed − recorded RMSE", ("vs_recorded", "accel_ref", "rmse"), "m/s^2"),
        ("peak lateral acceleration", ("a_y_peak",), "m/s^2"),
        ("peak horizontal acceleration", ("a_hor_peak",), "m/s^2"),
        ("slip-constraint violation max", ("slip_violation_max",), "deg"),
        ("MPC step time median", ("step_ms", "median"), "ms"),
        ("MPC step time p99", ("step_ms", "p99"), "ms"),
        ("MPC step time max (all steps)", ("step_ms", "max"), "ms"),
        ("MPC step time max without the first step", ("step_ms", "max_after_first"), "ms"),
        ("MPC first step (solver warm-up)", ("step_ms", "first"), "ms"),
        ("QP solve time median", ("solve_ms", "median"), "ms"),
        ("QP solve time max without the first step", ("solve_ms", "max_after_first"), "ms"),
        ("QP failures", ("qp_failures",), "-"),
    ]
    for qlabel, path, unit in spec:
        vals = []
        for label, kind in sources:
            if kind is None:
                v = _get(lookup[label], "control", *path)
                vals.append(_scaled(v, DEG) if unit == "deg" else v)
            else:
                vals.append(TABLE_6_3[kind].get(path))
        if all(v is None for v, (_, kind) in zip(vals, sources) if kind is None):
            continue
        t.rows.append([qlabel, unit] + vals)
    for label, m in runs:
        rd = _get(m, "control", "recorded_drive") or {}
        if rd.get("closed_loop") is False:
            t.notes.append(MANUAL_NOTE.format(label=label, basis=rd.get("basis") or "no recorded controller commands"))
        elif rd.get("closed_loop") is None and rd.get("basis"):
            t.notes.append(UNKNOWN_NOTE.format(label=label, basis=rd["basis"]))
    if any(kind for _, kind in sources):
        t.notes.append("Table 6.3 (thesis): the nominal controller fed by the low-cost navigation, closed loop on the "
                       "test vehicle. This replay is open loop on the recorded car: Δy (estimate) is the deviation "
                       "the recomputed MPC saw, Δy (reference) the recorded car's (OxTS).")
    if any(_get(m, "control", "step_ms", "first") is not None for _, m in runs):
        t.notes.append("MPC step time max (all steps) includes the first step, whose time holds the solver's warm-up "
                       "(first call in the process); the max without it is the steady-state worst case.")
    return t


def _stat(m: Mapping[str, Any], section: str, sub: str | None, key: str, stat: str, scale: float = 1.0) -> Any:
    node = _get(m, section, *((sub,) if sub else ()), key)
    return _scaled(node.get(stat), scale) if isinstance(node, Mapping) else None


NAV_COMPARE = [("hor. max [m]", "pos_hor", "max", 1.0), ("hor. RMSE [m]", "pos_hor", "rmse", 1.0),
               ("x^m max [m]", "pos_x", "max", 1.0), ("y^m max [m]", "pos_y", "max", 1.0),
               ("vel. RMSE [m/s]", "vel_hor", "rmse", 1.0), ("yaw RMSE [deg]", "yaw", "rmse", DEG)]


def nav_compare_table(runs: Sequence[tuple[str, Mapping[str, Any]]]) -> Table:
    """Several runs of navigation: one row per run and comparison (compact, cf. Table 3.1)."""
    t = Table("nav", "Navigation performance over the evaluation window (cf. Table 3.1), runs side by side",
              ["run", "against"] + [c[0] for c in NAV_COMPARE[:2]] + ["largest step [m]"] + [c[0] for c in NAV_COMPARE[2:]])

    def row(label: str, m: Mapping[str, Any], sub: str | None, against: str) -> list[Any]:
        vals = [_stat(m, "nav", sub, k, st, sc) for _, k, st, sc in NAV_COMPARE]
        step = _get(m, "nav", *((sub,) if sub else ()), "pos_step_max")
        return [label, against] + vals[:2] + [step] + vals[2:]

    for label, m in runs:
        if "nav" in m:
            t.rows.append(row(label, m, None, _get(m, "nav", "reference") or "no reference"))
    for label, m in runs:
        if _get(m, "nav", "vs_truth") is not None:
            t.rows.append(row(label, m, "vs_truth", "truth"))
    for label, m in runs:
        if _get(m, "nav", "causal") is not None:
            t.rows.append(row(f"{label} causal", m, "causal", _get(m, "nav", "reference") or "no reference"))
    base = next(((label, m) for label, m in runs if _get(m, "nav", "baseline_gnss") is not None), None)
    if base is not None:
        t.rows.append(row(f"GNSS only ({base[0]})", base[1], "baseline_gnss", _get(base[1], "nav", "reference")))
    ref = next(((label, m) for label, m in runs if _get(m, "nav", "reference_vs_truth") is not None), None)
    if ref is not None:
        t.rows.append(row(f"OxTS reference itself ({ref[0]})", ref[1], "reference_vs_truth", "truth"))
    t.notes.append("m-frame position at CG (origin at CG at manoeuvre start), n-frame velocity at the IMU; "
                   "GNSS only: the receiver's position moved to CG, at 5 Hz.")
    if ref is not None:
        t.notes.append("OxTS reference itself: the simulated RT3003 against the truth, the part of every "
                       "figure against the OxTS that is the reference's own error.")
    return t


VSE_COMPARE = [("v_x RMSE [m/s]", "vx", "rmse", 1.0), ("v_x max [m/s]", "vx", "max", 1.0),
               ("v_y RMSE [m/s]", "vy", "rmse", 1.0), ("v_y max [m/s]", "vy", "max", 1.0),
               ("yaw rate RMSE [deg/s]", "yaw_rate", "rmse", DEG)]


def vse_compare_table(runs: Sequence[tuple[str, Mapping[str, Any]]]) -> Table:
    t = Table("vse", "Vehicle state estimation over the evaluation window (cf. ch. 4.7), runs side by side",
              ["run", "against"] + [c[0] for c in VSE_COMPARE] + ["theta_Fx end", "theta_Fy end"])
    for sub in (None, "vs_truth"):
        for label, m in runs:
            if "vse" not in m or (sub and _get(m, "vse", sub) is None):
                continue
            against = "truth" if sub else (_get(m, "vse", "reference") or "no reference")
            t.rows.append([label, against] + [_stat(m, "vse", sub, k, st, sc) for _, k, st, sc in VSE_COMPARE]
                          + [_get(m, "vse", "theta_fx"), _get(m, "vse", "theta_fy")])
    return t


def all_tables(runs: Sequence[tuple[str, Mapping[str, Any]]]) -> list[Table]:
    out = []
    several = len(runs) > 1
    if any("nav" in m for _, m in runs):
        out.append(nav_compare_table(runs) if several else nav_table(runs))
    if any("vse" in m for _, m in runs):
        out.append(vse_compare_table(runs) if several else vse_table(runs))
    if any("control" in m for _, m in runs):
        out.append(control_table(runs))
    faults = fault_table(runs)
    if faults.rows:
        out.append(faults)
    return out


MAX_FAULT_ROWS = 100


def fault_table(runs: Sequence[tuple[str, Mapping[str, Any]]]) -> Table:
    """The fault events of the runs (metrics.json run_log.faults, evade.faults), in time order."""
    several = len(runs) > 1
    cols = (["run"] if several else []) + ["kind", "channel", "start [s]", "end [s]", "length [s]", "count",
                                           "message"]
    t = Table("faults", "Fault events", cols)
    for label, m in runs:
        for f in (m.get("run_log") or {}).get("faults") or []:
            row = [f["kind"], f["channel"], float(f["t_start_s"]), float(f["t_end_s"]),
                   max(float(f["t_end_s"]) - float(f["t_start_s"]), 0.0), int(f["count"]), f["message"]]
            t.rows.append(([label] if several else []) + row)
    if len(t.rows) > MAX_FAULT_ROWS:
        t.notes.append(f"{len(t.rows) - MAX_FAULT_ROWS} further events not listed (metrics.json run_log.faults "
                       "has them all)")
        t.rows = t.rows[:MAX_FAULT_ROWS]
    if t.rows:
        t.notes.append("times on the drive's logger clock; the time plots shade the spans inside the window")
    return t


def summary_lines(metrics: Mapping[str, Any]) -> list[str]:
    """A few lines for the terminal after a replay."""
    lines = []
    w = metrics.get("window", {})
    if w.get("t0") is not None:
        lines.append(f"window: {w['t0']:.2f}..{w['t1']:.2f} s ({w.get('source')})")
    nav = metrics.get("nav")
    if nav and nav.get("pos_hor"):
        lines.append(f"nav vs {nav.get('reference')}: horizontal position max {nav['pos_hor']['max']:.3f} m, "
                     f"RMSE {nav['pos_hor']['rmse']:.3f} m, step {nav.get('pos_step_max') or float('nan'):.3f} m, "
                     f"yaw RMSE {(nav.get('yaw') or {}).get('rmse', float('nan')) * DEG:.3f} deg")
    vse = metrics.get("vse")
    if vse and vse.get("vy"):
        th = lambda v: "–" if v is None else f"{v:.3f}"  # noqa: E731
        lines.append(f"vse vs {vse.get('reference')}: v_x RMSE {vse['vx']['rmse']:.3f} m/s, v_y RMSE "
                     f"{vse['vy']['rmse']:.3f} m/s, theta_Fx {th(vse.get('theta_fx'))}, theta_Fy {th(vse.get('theta_fy'))}")
    ctl = metrics.get("control")
    if ctl and ctl.get("dy"):
        lines.append(f"control: |dy| max {ctl['dy']['max']:.3f} m, RMSE {ctl['dy']['rmse']:.3f} m, "
                     f"MPC step median {(ctl.get('step_ms') or ctl.get('solve_ms') or {}).get('median', float('nan')):.3f} ms")
        rd = ctl.get("recorded_drive") or {}
        if rd.get("closed_loop") is False:
            lines.append(f"control: open loop on a manually driven drive, not comparable with Table 6.3 ({rd.get('basis')})")
    for stage, why in (metrics.get("missing") or {}).items():
        lines.append(f"{stage}: not run ({why})")
    return lines
