"""Metric keys and quality gates: which dotted keys of metrics.json are metrics (the patterns of
the stages in evade.stages.TABLE, listed in docs/metrics.md), their values, and the gates and
baseline checks of ``evade batch --gates/--baseline`` over them."""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

from evade import stages as stage_table
from evade.errors import ConfigError

# every documented metric key of the stages of the table at import time; the functions below
# read the table when they are called
METRIC_KEY = stage_table.metric_key_re()


def flatten(d: Mapping[str, Any]) -> dict[str, Any]:
    """The numeric (or null) leaves of nested metrics under their dotted keys."""
    from evade.profile import flat_keys
    return {k: v for k, v in flat_keys(d).items()
            if v is None or isinstance(v, (int, float)) and not isinstance(v, bool)}


def metric_values(metrics: Mapping[str, Any]) -> dict[str, float | None]:
    """Every documented metric key of a metrics.json (see docs/metrics.md) -> value: the batch's
    metric columns, one per key of the stages of evade.stages.TABLE."""
    key_re = stage_table.metric_key_re()
    return {k: v for k, v in flatten({s: metrics.get(s, {}) for s in stage_table.metric_sections()}).items()
            if key_re.match(k)}


# ------------------------------------------------------------------------------------------ gates
@dataclass(frozen=True)
class Gate:
    key: str
    op: str
    threshold: float

    def check(self, value: float | None) -> bool:
        if value is None or not math.isfinite(value):
            return False
        return {"<=": value <= self.threshold, "<": value < self.threshold, ">=": value >= self.threshold,
                ">": value > self.threshold}[self.op]

    def __str__(self) -> str:
        return f"{self.key} {self.op} {self.threshold:g}"


@dataclass
class GateSpec:
    gates: list[Gate] = field(default_factory=list)
    rel_tol: dict[str, float] = field(default_factory=dict)  # key -> tolerance against baseline
    default_rel_tol: float = 0.1


_GATE_RE = re.compile(r"^\s*([A-Za-z0-9_.]+)\s*(<=|>=|<|>)\s*([-+0-9.eE]+)\s*$")


def _check_key(key: str, where: str) -> None:
    if not stage_table.metric_key_re().match(key):
        import difflib

        examples = ["nav.pos_hor.max", "nav.pos_hor.rmse", "nav.pos_step_max", "vse.vy.rmse", "control.dy.max",
                    "control.solve_ms.p99"]
        close = difflib.get_close_matches(key, examples, n=1, cutoff=0.5)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        raise ConfigError(f"{where}: unknown metric key '{key}'{hint}; keys are listed in docs/metrics.md")


def load_gates(path: str | Path) -> GateSpec:
    """gates.toml: ``gates = ["nav.pos_hor.max <= 0.5", ...]`` and optionally
    ``[baseline] rel_tol = 0.1`` with per-key overrides ``"nav.pos_hor.rmse" = 0.05``."""
    p = Path(path)
    try:
        doc = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read gates file: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    unknown = set(doc) - {"gates", "baseline"}
    if unknown:
        raise ConfigError(f"{p}: unknown section(s) {', '.join(sorted(unknown))}; expected 'gates' and [baseline]")
    spec = GateSpec()
    for i, expr in enumerate(doc.get("gates", [])):
        m = _GATE_RE.match(str(expr))
        if not m:
            raise ConfigError(f"{p}: gates[{i}] = {expr!r}: expected 'METRIC OP NUMBER', e.g. 'nav.pos_hor.max <= 0.5'")
        _check_key(m.group(1), f"{p}: gates[{i}]")
        spec.gates.append(Gate(m.group(1), m.group(2), float(m.group(3))))
    base = doc.get("baseline", {})
    for k, v in base.items():
        if k == "rel_tol":
            spec.default_rel_tol = float(v)
            continue
        _check_key(k, f"{p}: [baseline]")
        spec.rel_tol[k] = float(v)
    return spec


@dataclass
class GateResult:
    name: str
    passed: bool
    value: float | None
    message: str


def fmt_value(v: float | None) -> str:
    """A metric value in messages: 4 significant digits (the full value is in summary.json)."""
    return "None" if v is None else f"{v:.4g}"


def not_available(key: str, missing: Mapping[str, str] | None = None, stages_run: Sequence[str] | None = None) -> str:
    """Why a metric has no value: its stage did not run (with the reason, when known) or the drive
    lacks the reference it is computed against."""
    stage = stage_table.stage_of_metric(key)
    why = (missing or {}).get(stage)
    if why is None and stages_run is not None and stage in stage_table.names() and stage not in stages_run:
        why = f"not in --stages {','.join(stages_run)}"
    if why:
        return f"{key}: not available in this run (stage {stage} not run: {why})"
    if stages_run is not None and stage in stages_run:
        return f"{key}: not available in this run (stage {stage} ran; no reference for this figure in the drive)"
    return f"{key}: not available in this run (stage not run / no reference)"


def evaluate_gates(values: Mapping[str, Any], spec: GateSpec | None, baseline: Mapping[str, Any] | None,
                   missing: Mapping[str, str] | None = None, stages_run: Sequence[str] | None = None) -> list[GateResult]:
    """Gate and baseline checks of one drive's metric values; ``missing`` (metrics.json's
    "missing": stage -> why) and ``stages_run`` (the --stages) explain a value that is absent."""
    out: list[GateResult] = []

    def absent(v: Any) -> bool:
        return v is None or not math.isfinite(v)

    if spec:
        for g in spec.gates:
            v = values.get(g.key)
            ok = g.check(v)
            msg = "" if ok else (f"{not_available(g.key, missing, stages_run)}; gate {g}" if absent(v)
                                 else f"{g.key} = {fmt_value(v)} violates {g.op} {g.threshold:.4g}")
            out.append(GateResult(str(g), ok, v, msg))
    if baseline:
        keys = list(spec.rel_tol) if spec and spec.rel_tol else [g.key for g in (spec.gates if spec else [])]
        if not keys:
            keys = [k for k in baseline if k.endswith((".max", ".rmse", "pos_step_max"))]
        for k in keys:
            b, v = baseline.get(k), values.get(k)
            if b is None:
                continue
            tol = (spec.rel_tol.get(k, spec.default_rel_tol) if spec else 0.1)
            limit = b * (1.0 + tol) + 1e-12
            ok = not absent(v) and v <= limit
            msg = "" if ok else (f"{not_available(k, missing, stages_run)}; baseline {fmt_value(b)}" if absent(v)
                                 else f"{k} = {fmt_value(v)} exceeds baseline {fmt_value(b)} by more than {tol:.0%} "
                                      f"(limit {fmt_value(limit)})")
            out.append(GateResult(f"{k} vs baseline", ok, v, msg))
    return out
