"""The numbers of a replay that a refactoring must not change, and how to compare them.

:func:`fingerprint` reads a run directory written by ``evade replay`` and returns every number
of its ``metrics.json`` (flattened to dotted keys) and, for every column of every result table
(nav, nav_causal, vse, control, reference_*), its count of finite values, sum and sum of squares.
Keys that measure the machine rather than the chain are left out (:data:`VOLATILE`, with the
reason). Run this file to rewrite the baselines from the current code (only when a change of the
figures is intended and explained in its commit):

    python tests/regression/fingerprint.py            # replays the seven sample drives
"""

from __future__ import annotations

import json
import math
import re
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
BASELINE_DIR = HERE / "baseline"
DRIVES = ("dlc_manual_1g", "sine_manual_1g", "accel_dlc", "dlc_auto_15_5", "dlc_auto_15_5_snow",
          "evasion_brake_20", "track_lap")

# key pattern -> why it is not compared
VOLATILE = {
    r"^stages\.[^.]+\.(seconds|real_time_factor)$": "wall-clock time of a stage",
    r"^control\.(solve_ms|step_ms)\.": "wall-clock time of the MPC",
    r"^drive\.file$": "the path the drive was given by",
    r"^evade_version$": "the package version",
    r"^run_log\.": "messages: compared as their (stage, level, key) triples below",
}
# result columns (table, column pattern) -> why they are not compared
VOLATILE_COLUMNS = {
    ("control", r"^(solve|step)_ms$"): "wall-clock time of the MPC",
}
REL_TOL = 1e-9
ABS_TOL = 1e-12
# result columns (table, column pattern) -> (relative tolerance, why it is looser)
LOOSE_COLUMNS = {
    ("vse", r"^cond_"): (1e-5, "condition numbers of the observability test (4.44)-(4.45) of nearly "
                               "singular matrices amplify round-off: numpy/LAPACK take CPU-specific "
                               "SIMD paths, and on another CPU these sums move by up to 1e-6 relative "
                               "while every other column stays within 1e-9"),
}


def _walk(obj, prefix=""):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _walk(v, f"{prefix}.{k}" if prefix else str(k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _walk(v, f"{prefix}[{i}]")
    else:
        yield prefix, obj


def fingerprint(run_dir: Path) -> dict:
    metrics = json.loads((run_dir / "metrics.json").read_text())
    flat = {}
    for key, value in _walk(metrics):
        if any(re.search(p, key) for p in VOLATILE):
            continue
        flat[key] = value
    events = [[e.get("stage"), e.get("level"), e.get("key")] for e in metrics.get("run_log", {}).get("events", [])]
    tables = {}
    for path in sorted(run_dir.glob("*.parquet")):
        table = pq.read_table(path, use_threads=False)
        cols = {}
        for name in table.column_names:
            if any(t == path.stem and re.search(p, name) for t, p in VOLATILE_COLUMNS):
                continue
            try:
                x = np.asarray(table.column(name).to_numpy(zero_copy_only=False), dtype=np.float64)
            except (TypeError, ValueError):
                continue
            ok = np.isfinite(x)
            cols[name] = [int(ok.sum()), float(x[ok].sum()), float((x[ok] ** 2).sum())]
        tables[path.stem] = {"rows": table.num_rows, "columns": cols}
    return {"metrics": flat, "events": events, "tables": tables}


def _close(a, b, rel_tol: float = REL_TOL) -> bool:
    if isinstance(a, bool) or isinstance(b, bool) or not isinstance(a, (int, float)) or not isinstance(b, (int, float)):
        return a == b
    if math.isnan(a) and math.isnan(b):
        return True
    return math.isclose(a, b, rel_tol=rel_tol, abs_tol=ABS_TOL)


def _column_tol(table: str, column: str) -> float:
    return next((tol for (t, p), (tol, _) in LOOSE_COLUMNS.items() if t == table and re.search(p, column)), REL_TOL)


def differences(base: dict, new: dict) -> list[str]:
    """One line per number that moved, key set that changed, or event list that differs."""
    out = []
    bm, nm = base["metrics"], new["metrics"]
    for k in sorted(set(bm) | set(nm)):
        if k not in nm:
            out.append(f"metrics {k}: gone (was {bm[k]!r})")
        elif k not in bm:
            out.append(f"metrics {k}: new ({nm[k]!r})")
        elif not _close(bm[k], nm[k]):
            out.append(f"metrics {k}: {bm[k]!r} -> {nm[k]!r}")
    if base["events"] != new["events"]:
        out.append(f"run log events (stage, level, key): {base['events']} -> {new['events']}")
    bt, nt = base["tables"], new["tables"]
    for t in sorted(set(bt) | set(nt)):
        if t not in nt or t not in bt:
            out.append(f"table {t}: {'gone' if t not in nt else 'new'}")
            continue
        if bt[t]["rows"] != nt[t]["rows"]:
            out.append(f"table {t}: {bt[t]['rows']} -> {nt[t]['rows']} rows")
        bc, nc = bt[t]["columns"], nt[t]["columns"]
        for c in sorted(set(bc) | set(nc)):
            if c not in bc or c not in nc:
                out.append(f"table {t} column {c}: {'gone' if c not in nc else 'new'}")
            elif not all(_close(x, y, _column_tol(t, c)) for x, y in zip(bc[c], nc[c])):
                out.append(f"table {t} column {c}: (n, sum, sum of squares) {bc[c]} -> {nc[c]}")
    return out


def replay_args(drive: str, out: Path) -> list[str]:
    return ["replay", str(ROOT / "sample_logs" / f"{drive}.mcap"), "-o", str(out), "--no-report"]


if __name__ == "__main__":  # rewrite the baselines
    import tempfile

    from click.testing import CliRunner

    from evade.cli.main import cli

    BASELINE_DIR.mkdir(exist_ok=True)
    for drive in (sys.argv[1:] or DRIVES):
        with tempfile.TemporaryDirectory() as tmp:
            result = CliRunner().invoke(cli, replay_args(drive, Path(tmp) / "run"), catch_exceptions=False)
            assert result.exit_code == 0, result.output
            fp = fingerprint(Path(tmp) / "run")
        (BASELINE_DIR / f"{drive}.json").write_text(json.dumps(fp, indent=1, sort_keys=True) + "\n")
        print(f"{drive}: {len(fp['metrics'])} metrics, {sum(len(t['columns']) for t in fp['tables'].values())} columns")
