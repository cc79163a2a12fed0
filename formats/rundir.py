"""The run directory of DRIVE-FORMAT.md: what ``evade replay`` writes and ``evade report`` reads.

``nav.parquet``, ``vse.parquet``, ``control.parquet`` (the stages that ran; with ``nav.smoother``
also ``nav_causal.parquet``, the causal solution the later stages read), ``references.parquet``
files for the frames the metrics compared in (``ref_m``, ``truth_m``, ``correvit_cg``),
``metrics.json``, ``run.toml`` (effective profile, evade version, input hash, command line) and
``run.log``. Every file is written atomically.
"""

from __future__ import annotations

import hashlib
import json
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import pandas as pd
import tomli_w

from evade import __version__
from evade.errors import EvadeError
from evade.formats.parquet import read_table, write_table

STAGE_FILES = ("nav", "vse", "control")
# tables a run may hold besides the stages' -> the schema table their columns follow
OPTIONAL_FILES = {"nav_causal": "nav"}
REFERENCE_FILES = ("ref_m", "truth_m", "correvit_cg", "truth")


def file_sha256(path: str | Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def _atomic_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)


def write_json(path: Path, data: Any) -> None:
    _atomic_text(path, json.dumps(json_safe(data), indent=2, sort_keys=False, default=_default, allow_nan=False) + "\n")


def json_safe(o: Any) -> Any:
    """``o`` with every NaN/inf (Python or numpy float) as None and numpy scalars/arrays as plain
    Python values: json.dumps would write NaN/Infinity, which strict readers (jq, browsers,
    other languages) reject."""
    import math

    import numpy as np

    if isinstance(o, dict):
        return {k: json_safe(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [json_safe(v) for v in o]
    if isinstance(o, np.ndarray):
        return [json_safe(v) for v in o.tolist()]
    if isinstance(o, (bool, np.bool_)):
        return bool(o)
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, (float, np.floating)):
        return float(o) if math.isfinite(o) else None
    return o


def _default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return None if not np.isfinite(o) else float(o)
    if isinstance(o, np.bool_):
        return bool(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def write_run(out_dir: str | Path, *, tables: Mapping[str, pd.DataFrame], references: Mapping[str, pd.DataFrame],
              metrics: Mapping[str, Any], profile_toml: str, run_meta: Mapping[str, Any], log_text: str) -> Path:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for name, df in tables.items():
        write_table(df, out / f"{name}.parquet", table=OPTIONAL_FILES.get(name, name))
    for name, df in references.items():
        if name == "truth":
            continue  # already in the drive; the m-frame version is what the metrics used
        write_table(df, out / f"reference_{name}.parquet", table=name)
    write_json(out / "metrics.json", metrics)
    meta = {"evade": {"version": __version__, **{k: v for k, v in run_meta.items() if v is not None}}}
    _atomic_text(out / "run.toml", tomli_w.dumps(meta) + "\n# effective profile\n" + profile_toml)
    _atomic_text(out / "run.log", log_text + ("\n" if log_text else ""))
    return out


@dataclass
class Run:
    path: Path
    tables: dict[str, pd.DataFrame] = field(default_factory=dict)
    references: dict[str, pd.DataFrame] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)
    profile: dict[str, Any] = field(default_factory=dict)
    missing: list[str] = field(default_factory=list)

    @property
    def name(self) -> str:
        return self.path.name


def read_run(path: str | Path) -> Run:
    """Read what a run directory holds; what is absent is listed in ``Run.missing``."""
    p = Path(path)
    if not p.is_dir():
        raise EvadeError(f"{p}: not a run directory (expected a folder written by `evade replay`)")
    run = Run(p)
    for name in STAGE_FILES:
        f = p / f"{name}.parquet"
        if f.exists():
            run.tables[name] = read_table(f)
        else:
            run.missing.append(f"{name}.parquet")
    for name in OPTIONAL_FILES:
        f = p / f"{name}.parquet"
        if f.exists():
            run.tables[name] = read_table(f)
    for name in REFERENCE_FILES:
        f = p / f"reference_{name}.parquet"
        if f.exists():
            run.references[name] = read_table(f)
    mf = p / "metrics.json"
    if mf.exists():
        try:
            run.metrics = json.loads(mf.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise EvadeError(f"{mf}: not valid JSON ({exc})") from None
    else:
        run.missing.append("metrics.json")
    rt = p / "run.toml"
    if rt.exists():
        try:
            doc = tomllib.loads(rt.read_text(encoding="utf-8"))
        except tomllib.TOMLDecodeError as exc:
            raise EvadeError(f"{rt}: not valid TOML ({exc})") from None
        run.meta = doc.pop("evade", {})
        run.profile = doc
    else:
        run.missing.append("run.toml")
    if not run.tables and not run.metrics:
        raise EvadeError(f"{p}: holds neither stage tables nor metrics.json; is it a run directory?")
    return run
