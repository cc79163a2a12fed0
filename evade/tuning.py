"""Covariance and threshold tuning: bounded optimisation of profile parameters (ch. 3.8.1, 4.7.1:
"optimizing the nominal system performance in a variety of test scenarios").

Pure numerics: the objective is a callable of a dict {profile key: value}; the caller decides
what a value costs (replaying drives). Variances and standard deviations are searched in log
space. Nelder-Mead (bounded, through the unit-box transform) for up to three parameters,
Powell for a few more, differential evolution for many; all with a fixed seed. Every evaluation
is memoised by its parameter vector, so a resumed run replays its own trace for free.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from scipy import optimize


@dataclass(frozen=True)
class Param:
    key: str            # dotted profile key, e.g. "nav.sigma_pos_lw_m"
    lo: float
    hi: float
    start: float
    log: bool = True    # search log10(value): right for variances and standard deviations

    def to_unit(self, value: float) -> float:
        if self.log:
            return (math.log10(value) - math.log10(self.lo)) / (math.log10(self.hi) - math.log10(self.lo))
        return (value - self.lo) / (self.hi - self.lo)

    def from_unit(self, u: float) -> float:
        u = min(max(u, 0.0), 1.0)
        if self.log:
            return 10.0 ** (math.log10(self.lo) + u * (math.log10(self.hi) - math.log10(self.lo)))
        return self.lo + u * (self.hi - self.lo)


def default_bounds(start: float, log: bool = True, factor: float = 100.0) -> tuple[float, float]:
    """Bounds a factor of ``factor`` either side of a positive start value (or +-100 % linear)."""
    if log and start > 0:
        return start / factor, start * factor
    span = abs(start) if start else 1.0
    return start - span, start + span


@dataclass
class Evaluation:
    values: dict[str, float]
    objective: float
    index: int


@dataclass
class TuneResult:
    best: Evaluation
    trace: list[Evaluation] = field(default_factory=list)
    method: str = ""
    evaluations: int = 0


def choose_method(n_params: int) -> str:
    return "nelder-mead" if n_params <= 3 else ("powell" if n_params <= 6 else "differential-evolution")


def optimise(objective: Callable[[dict[str, float]], float], params: Sequence[Param], *, method: str = "auto",
             max_evals: int = 60, seed: int = 0, callback: Callable[[Evaluation, Evaluation], None] | None = None,
             memo: Mapping[tuple[float, ...], float] | None = None) -> TuneResult:
    """Minimise ``objective`` over the parameter box. ``memo`` holds earlier evaluations (rounded
    parameter tuples -> objective) from a resumed run's log."""
    for p in params:
        if not (p.lo < p.hi) or not (p.lo <= p.start <= p.hi):
            raise ValueError(f"{p.key}: bounds {p.lo:g}:{p.hi:g} must contain the start value {p.start:g}")
        if p.log and p.lo <= 0:
            raise ValueError(f"{p.key}: log-space search needs positive bounds, got {p.lo:g}")
    method = choose_method(len(params)) if method == "auto" else method
    cache: dict[tuple[float, ...], float] = dict(memo or {})
    trace: list[Evaluation] = []
    best: list[Evaluation] = []

    def values_of(u: np.ndarray) -> dict[str, float]:
        return {p.key: p.from_unit(float(x)) for p, x in zip(params, u)}

    def f(u: np.ndarray) -> float:
        vals = values_of(u)
        key = tuple(round(v, 12) for v in vals.values())
        if key in cache:
            val = cache[key]
        else:
            val = float(objective(vals))
            if not math.isfinite(val):
                val = 1e12  # a failed replay: a wall, not a crash
            cache[key] = val
        ev = Evaluation(vals, val, len(trace))
        trace.append(ev)
        if not best or val < best[0].objective:
            best[:] = [ev]
        if callback:
            callback(ev, best[0])
        return val

    x0 = np.array([p.to_unit(p.start) for p in params])
    bounds = [(0.0, 1.0)] * len(params)
    if method == "nelder-mead":
        simplex = np.vstack([x0] + [np.clip(x0 + 0.25 * np.eye(len(params))[i] * (1 if x0[i] < 0.75 else -1), 0, 1)
                                    for i in range(len(params))])
        optimize.minimize(f, x0, method="Nelder-Mead", bounds=bounds,
                          options={"maxfev": max_evals, "initial_simplex": simplex, "xatol": 1e-3, "fatol": 1e-6})
    elif method == "powell":
        optimize.minimize(f, x0, method="Powell", bounds=bounds, options={"maxfev": max_evals, "xtol": 1e-3})
    elif method == "differential-evolution":
        popsize = max(2, max_evals // (10 * len(params)) or 2)
        optimize.differential_evolution(f, bounds, seed=seed, maxiter=max(1, max_evals // (popsize * len(params)) - 1),
                                        popsize=popsize, x0=x0, polish=False, tol=1e-6)
    else:
        raise ValueError(f"unknown method {method!r}; expected nelder-mead, powell or differential-evolution")
    return TuneResult(best=best[0], trace=trace, method=method, evaluations=len(trace))


def overlay_toml(values: Mapping[str, float], comments: Mapping[str, str]) -> str:
    """The tuned keys as a profile overlay, each with a comment saying where it came from."""
    by_section: dict[str, list[tuple[str, float]]] = {}
    for key, v in values.items():
        section, _, name = key.rpartition(".")
        by_section.setdefault(section, []).append((name, v))
    lines = []
    for section, items in by_section.items():
        lines.append(f"[{section}]")
        for name, v in items:
            c = comments.get(f"{section}.{name}")
            if c:
                lines.append(f"# {c}")
            lines.append(f"{name} = {v!r}")
        lines.append("")
    return "\n".join(lines)
