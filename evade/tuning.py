"""Covariance and threshold tuning: bounded optimisation of profile parameters (ch. 3.8.1, 4.7.1:
"optimizing the nominal system performance in a variety of test scenarios").

Pure numerics: the objective is a callable of a dict {profile key: value}; the caller decides
what a value costs (replaying drives). Variances and standard deviations are searched in log
space. Nelder-Mead (bounded, through the unit-box transform) for up to three parameters,
Powell for a few more, differential evolution for many; all with a fixed seed. Every evaluation
is memoised by its parameter vector, so a resumed run replays its own trace for free.

List-valued keys (the GNSS noise vectors R_nom, R_lw of Table C.2) are searched as one scale
factor on the whole vector, which keeps the thesis' north/east/down ratios, or element by element
(``KEY[i]``). The consistency keys (NIS of the GNSS innovations, NEES against a simulated drive's
truth, per dimension) give an objective that needs no judgement of which error matters.
"""

from __future__ import annotations

import ast
import math
import re
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import pandas as pd

from evade import stages as stage_table
from evade.errors import ConfigError, EvadeError
from evade.consistency import EPOCH_KEYS, TRUTH_KEYS
from evade.profile import flat_keys


@dataclass(frozen=True)
class Param:
    """One searched variable. A scalar profile key is searched as its value. A list-valued key
    (e.g. nav.sigma_pos_lw_m = [10, 10, 10]) is searched either as one common scale factor on the
    whole vector (``key`` = the profile key, ``vector`` = its start list, ``index`` None; start 1)
    or, written ``KEY[i]``, as its element i alone (``index`` = i)."""

    key: str            # dotted profile key, e.g. "nav.sigma_pos_lw_m", or "nav.sigma_pos_nom_m[2]"
    lo: float
    hi: float
    start: float
    log: bool = True    # search log10(value): right for variances and standard deviations
    vector: tuple[float, ...] | None = None   # start value of a list-valued profile key
    index: int | None = None                  # element of ``vector`` searched (None: scale factor)

    @property
    def profile_key(self) -> str:
        return self.key.partition("[")[0]

    @property
    def is_scale(self) -> bool:
        return self.vector is not None and self.index is None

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


def profile_values(params: Sequence[Param], values: Mapping[str, float]) -> dict[str, Any]:
    """The profile entries for searched values: scalars as they are, a scale factor times its
    start vector, an element ``KEY[i]`` put into its vector (several elements of one key combine)."""
    out: dict[str, Any] = {}
    for p in params:
        v = float(values[p.key])
        if p.vector is None:
            out[p.key] = v
        elif p.index is None:
            out[p.profile_key] = [v * x for x in p.vector]
        else:
            vec = out.setdefault(p.profile_key, list(p.vector))
            vec[p.index] = v
    return out


def parse_param(text: str, profile: Any) -> Param:
    """``KEY``, ``KEY=LO:HI``, ``KEY[i]`` or ``KEY[i]=LO:HI`` against a profile -> Param. A
    list-valued KEY without [i] is searched as a common scale factor on its vector (start 1,
    LO:HI bounds on the factor, default 0.01:100). ConfigError naming the key for anything else."""
    spec, _, rng = text.partition("=")
    spec = spec.strip()
    m = re.fullmatch(r"([A-Za-z_][\w.]*)(?:\[(\d+)\])?", spec)
    if not m or "." not in m.group(1):
        raise ConfigError(f"--param {text!r}: expected SECTION.KEY[=LO:HI] or SECTION.KEY[i][=LO:HI], "
                          f"e.g. nav.sigma_pos_lw_m=0.1:10")
    key, idx = m.group(1), (int(m.group(2)) if m.group(2) is not None else None)
    try:
        value = profile.get(key)
    except EvadeError:
        section = key.partition(".")[0]
        hint = ""
        try:
            import difflib

            names = [f"{section}.{k}" for k in profile[section]]
            close = difflib.get_close_matches(key, names, n=1, cutoff=0.6)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
        except (KeyError, TypeError):  # no such section, or not a table: no hint
            pass
        raise ConfigError(f"--param {text!r}: unknown profile key '{key}'{hint} "
                          f"(see `evade profile show --doc`)") from None

    def is_num(x: Any) -> bool:
        return isinstance(x, (int, float)) and not isinstance(x, bool)

    vector = None
    if isinstance(value, list):
        if not value or not all(is_num(x) for x in value):
            raise ConfigError(f"--param {text!r}: '{key}' = {value!r} is not a list of numbers")
        vector = tuple(float(x) for x in value)
        if idx is not None:
            if idx >= len(vector):
                raise ConfigError(f"--param {text!r}: '{key}' has {len(vector)} elements, index {idx} is out of range")
            start = vector[idx]
        else:
            start = 1.0   # the scale factor on the whole vector
    elif idx is not None:
        raise ConfigError(f"--param {text!r}: '{key}' = {value!r} is not a list, drop the [{idx}]")
    elif is_num(value):
        start = float(value)
    else:
        raise ConfigError(f"--param {text!r}: '{key}' = {value!r} is not a number")
    log = start > 0 and (vector is None or idx is not None or all(x > 0 for x in vector))
    if rng:
        try:
            lo, hi = (float(x) for x in rng.split(":"))
        except ValueError:
            raise ConfigError(f"--param {text!r}: expected KEY=LO:HI with two numbers, e.g. nav.sigma_pos_lw_m=0.1:100") from None
    else:
        lo, hi = default_bounds(start, log)
    what = "the scale factor 1 of the whole vector" if vector is not None and idx is None else f"the start value {start:g}"
    if not lo < hi:
        raise ConfigError(f"--param {text!r}: empty bounds {lo:g}:{hi:g} (LO must be below HI)")
    if not lo <= start <= hi:
        raise ConfigError(f"--param {text!r}: bounds {lo:g}:{hi:g} do not contain {what} (the base profile's {key})")
    lo, hi = _within_range(text, key, vector if idx is None else None, lo, hi, explicit=bool(rng))
    if log and lo <= 0:
        log = False
    return Param(spec, lo, hi, start, log, vector, idx)


def _within_range(text: str, key: str, vector: tuple[float, ...] | None, lo: float, hi: float,
                  explicit: bool) -> tuple[float, float]:
    """Bounds whose every value keeps ``key`` in its profile range (evade.profile.RANGE_RULES):
    default bounds are narrowed to it, explicit LO:HI outside it are a ConfigError. ``vector``:
    the bounds are on a scale factor of this start vector."""
    from evade.profile import Range, range_rule

    rule = range_rule(key)
    if rule is None or not rule[1]:
        return lo, hi
    rng = Range.parse(rule[1])

    def ok(v: float) -> bool:
        return all(rng.contains(v * x) for x in vector) if vector is not None else rng.contains(v)

    if ok(lo) and ok(hi):
        return lo, hi
    if explicit:
        what = f"a scale factor of {list(vector)}" if vector is not None else "values"
        raise ConfigError(f"--param {text!r}: bounds {lo:g}:{hi:g} give {what} outside the range of '{key}' "
                          f"(expected {rule[1]}: {rule[2]})")
    if vector is None:   # default bounds of a scalar: clip into the range (closed ends as they are)
        eps = 1e-9 * max(1.0, abs(rng.lo), abs(rng.hi) if math.isfinite(rng.hi) else 1.0)
        if not ok(lo):
            lo = rng.lo + (eps if rng.lo_open else 0.0)
        if not ok(hi):
            hi = rng.hi - (eps if rng.hi_open else 0.0)
    return lo, hi


def check_params(params: Sequence[Param]) -> None:
    """Each searched variable once; a list key either scaled as a whole or tuned by element."""
    seen: dict[str, str] = {}
    for p in params:
        if p.key in seen:
            raise ConfigError(f"--param {p.key}: given twice")
        seen[p.key] = p.key
    scaled = {p.profile_key for p in params if p.is_scale}
    for p in params:
        if p.index is not None and p.profile_key in scaled:
            raise ConfigError(f"--param {p.key}: '{p.profile_key}' is also tuned as a whole (scale factor); use one or the other")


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

    from scipy import optimize   # here: the replay's metrics import this module, not the optimiser

    x0 = np.array([p.to_unit(p.start) for p in params])
    bounds = [(0.0, 1.0)] * len(params)
    if method == "nelder-mead":
        simplex = np.vstack([x0] + [np.clip(x0 + 0.25 * np.eye(len(params))[i] * (1 if x0[i] < 0.75 else -1), 0, 1)
                                    for i in range(len(params))])
        optimize.minimize(f, x0, method="Nelder-Mead", bounds=bounds,
                          options={"maxfev": max_evals, "initial_simplex": simplex, "xatol": 1e-3, "fatol": 1e-6})
    elif method == "powell":
        # line searches to 1 % of the box: the replay objectives are noisy below that, and a few
        # evaluations per direction let every parameter move within a small budget
        optimize.minimize(f, x0, method="Powell", bounds=bounds, options={"maxfev": max_evals, "xtol": 1e-2, "ftol": 1e-4})
    elif method == "differential-evolution":
        popsize = max(2, max_evals // (10 * len(params)) or 2)
        optimize.differential_evolution(f, bounds, seed=seed, maxiter=max(1, max_evals // (popsize * len(params)) - 1),
                                        popsize=popsize, x0=x0, polish=False, tol=1e-6)
    else:
        raise ValueError(f"unknown method {method!r}; expected nelder-mead, powell or differential-evolution")
    return TuneResult(best=best[0], trace=trace, method=method, evaluations=len(trace))


# ------------------------------------------------------------------- the base profile of each drive
# A tuned overlay is only as good as the base it was tuned on: each drive is replayed (before and
# during the search) on exactly the profile `evade replay` would use for it, i.e. the defaults,
# the drive's attached profile.toml, --profile and --set. The overlay records a fingerprint of
# each base (the effective profile without the tuned keys) in a comment line, so that replay can
# warn when the overlay is applied on top of a different one.
BASE_TAG = "# evade tune-covariances base:"


def base_fingerprint(profile: Any, tuned_keys: Sequence[str]) -> str:
    """A short hash of the profile's values apart from ``tuned_keys`` (dotted profile keys)."""
    import hashlib
    import json

    flat = {k: v for k, v in flat_keys(profile.data).items() if k not in set(tuned_keys)}
    return hashlib.sha256(json.dumps(flat, sort_keys=True).encode()).hexdigest()[:12]


def base_differences(a: Any, b: Any, tuned_keys: Sequence[str] = ()) -> list[str]:
    """Dotted keys whose values differ between two profiles (tuned keys left out)."""
    fa, fb = flat_keys(a.data), flat_keys(b.data)
    return sorted(k for k in set(fa) | set(fb) if k not in set(tuned_keys) and fa.get(k) != fb.get(k))


def start_values(profile: Any, keys: Sequence[str]) -> dict[str, Any]:
    """The values of the dotted profile keys ``keys`` in ``profile``."""
    return {k: profile.get(k) for k in keys}


def read_base_tag(text: str) -> tuple[list[str], list[str]] | None:
    """(fingerprints, tuned keys) from an overlay written by tune-covariances; None for any other TOML."""
    import tomllib

    for line in text.splitlines():
        if line.startswith(BASE_TAG):
            fps = line[len(BASE_TAG):].split("(")[0].split()
            try:
                keys = list(flat_keys(tomllib.loads(text)))
            except tomllib.TOMLDecodeError:
                return None
            return fps, keys
    return None


def _toml_value(v: Any) -> str:
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(float(v)) if isinstance(v, float) else repr(v)


def overlay_toml(values: Mapping[str, Any], comments: Mapping[str, str], header: Sequence[str] = ()) -> str:
    """The tuned keys (profile values: numbers or lists of numbers) as a profile overlay, each with
    a comment saying where it came from; ``header`` lines (comments, e.g. the BASE_TAG line) first."""
    by_section: dict[str, list[tuple[str, float]]] = {}
    for key, v in values.items():
        section, _, name = key.rpartition(".")
        by_section.setdefault(section, []).append((name, v))
    lines = [h if h.startswith("#") else f"# {h}" for h in header] + ([""] if header else [])
    for section, items in by_section.items():
        lines.append(f"[{section}]")
        for name, v in items:
            c = comments.get(f"{section}.{name}")
            if c:
                lines.append(f"# {c}")
            lines.append(f"{name} = {_toml_value(v)}")
        lines.append("")
    return "\n".join(lines)


# ------------------------------------------------------------------ consistency (NEES / NIS) metrics
# A consistent filter's normalised errors are chi-square distributed with the dimension as mean;
# per dimension the ideal value is 1 (Bar-Shalom, ch. 5.4). Too small: the noise is over-stated
# (the filter ignores information); too large: under-stated (overconfident). These keys are
# computed here, not in reports.metrics, because they exist for tuning.
CONSISTENCY_KEYS = {
    "consistency.nav.nis": "mean NIS per measurement dimension of the accepted GNSS updates [-]",
    "consistency.nav.nis_nominal": "the same in nominal mode (R_nom) [-]",
    "consistency.nav.nis_lwm": "the same in low-weight mode (R_lw) [-]",
    "consistency.nav.nees_pos": "mean horizontal-position NEES per dimension against the truth, after init [-]",
    "consistency.nav.nees_pos_window": "the same within the manoeuvre window [-]",
    "consistency.vse.nees_vy": "mean v_y NEES against the truth, estimator active, in the window [-]",
    # over every GNSS epoch, rejected ones included (evade.nav.consistency; metrics.json nav.consistency.*)
    **{f"consistency.nav.{k}": v for k, v in {**EPOCH_KEYS, **TRUTH_KEYS}.items()},
}


def nis_per_dof(nav: pd.DataFrame, mode: str | None = None) -> float | None:
    """Mean of NIS / m over the GNSS epochs whose blocks were all accepted, m = the number of
    measurement components formed (finite innovations: position 3, velocity 3, course 0-1)."""
    if "nis" not in nav or "gnss_update" not in nav:
        return None
    sel = nav["gnss_update"].to_numpy(bool) & np.isfinite(nav["nis"].to_numpy(float))
    if "gated" in nav:
        sel &= ~nav["gated"].to_numpy(bool)
    if mode is not None and "mode" in nav:
        sel &= (nav["mode"] == mode).to_numpy()
    innov = nav[[c for c in nav.columns if c.startswith("innov_")]].to_numpy(float)[sel]
    dof = np.isfinite(innov).sum(axis=1)
    nis = nav["nis"].to_numpy(float)[sel]
    ok = dof > 0
    return float(np.mean(nis[ok] / dof[ok])) if ok.any() else None


def horizontal_error_n_m(nav: pd.DataFrame, truth_imu: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """North and east position error of the IMU point [m], truth interpolated onto nav's times
    (meridian and prime-vertical radii at the truth's latitude, (3.17)-(3.18))."""
    from evade.geo import radii_of_curvature

    t = nav["t"].to_numpy(float)
    tt = truth_imu["t"].to_numpy(float)
    lat_t = np.interp(t, tt, truth_imu["lat"].to_numpy(float), left=np.nan, right=np.nan)
    lon_t = np.interp(t, tt, truth_imu["lon"].to_numpy(float), left=np.nan, right=np.nan)
    h_t = np.interp(t, tt, truth_imu["height"].to_numpy(float), left=np.nan, right=np.nan)
    r_n, r_e = radii_of_curvature(lat_t)
    d_n = (nav["lat"].to_numpy(float) - lat_t) * (r_n + h_t)
    d_e = (nav["lon"].to_numpy(float) - lon_t) * (r_e + h_t) * np.cos(lat_t)
    return d_n, d_e


def nees_per_dof(errors: Sequence[np.ndarray], sigmas: Sequence[np.ndarray], sel: np.ndarray) -> float | None:
    """Mean diagonal NEES sum_i (e_i / sigma_i)^2 / n over the selected rows (correlations between
    the components ignored, as the nav table carries only the covariance diagonal)."""
    e = np.column_stack(errors)[sel]
    s = np.column_stack(sigmas)[sel]
    q = ((e / s) ** 2).sum(axis=1) / e.shape[1]
    q = q[np.isfinite(q)]
    return float(q.mean()) if len(q) else None


def consistency_metrics(result: Any, profile: Any) -> dict[str, float | None]:
    """The CONSISTENCY_KEYS of a replay result (None where the drive lacks what they need: NEES
    needs the simulator's truth)."""
    out: dict[str, float | None] = dict.fromkeys(CONSISTENCY_KEYS)
    nav, vse = result.nav, result.vse
    truth = result.references.get("truth")
    t0, t1 = result.window[0], result.window[1]
    if nav is not None and len(nav):
        out["consistency.nav.nis"] = nis_per_dof(nav)
        out["consistency.nav.nis_nominal"] = nis_per_dof(nav, "nominal")
        out["consistency.nav.nis_lwm"] = nis_per_dof(nav, "lwm")
        from evade.consistency import consistency_section

        for k, v in consistency_section(nav, truth, profile).items():
            out[f"consistency.nav.{k}"] = v
        if truth is not None and {"sigma_pos_n", "sigma_pos_e"} <= set(nav.columns):
            from evade.nav.maneuver import truth_at_imu

            d_n, d_e = horizontal_error_n_m(nav, truth_at_imu(truth, profile))
            sig = (nav["sigma_pos_n"].to_numpy(float), nav["sigma_pos_e"].to_numpy(float))
            after_init = (nav["mode"] != "init").to_numpy() if "mode" in nav else np.ones(len(nav), bool)
            out["consistency.nav.nees_pos"] = nees_per_dof((d_n, d_e), sig, after_init)
            if np.isfinite(t0) and np.isfinite(t1):
                t = nav["t"].to_numpy(float)
                out["consistency.nav.nees_pos_window"] = nees_per_dof((d_n, d_e), sig, after_init & (t >= t0) & (t <= t1))
    if vse is not None and len(vse) and truth is not None and "sigma_v_y" in vse:
        t = vse["t"].to_numpy(float)
        ref = np.interp(t, truth["t"].to_numpy(float), truth["v_y"].to_numpy(float), left=np.nan, right=np.nan)
        sel = vse["active"].to_numpy(bool).copy() if "active" in vse else np.ones(len(vse), bool)
        if np.isfinite(t0) and np.isfinite(t1):
            sel &= (t >= t0) & (t <= t1)
        out["consistency.vse.nees_vy"] = nees_per_dof((vse["v_y"].to_numpy(float) - ref,),
                                                      (vse["sigma_v_y"].to_numpy(float),), sel)
    return out


# ------------------------------------------------------------------------------- the objective
_KEY_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(?:\.[A-Za-z_][A-Za-z0-9_]*)+")


class Objective:
    """A safe arithmetic expression over metric keys (+ - * / **, numbers, min/max/abs/sqrt/log).
    A key whose value is missing (None) or a math error (log of 0) makes the value NaN."""

    FUNCS = {"min": min, "max": max, "abs": abs, "sqrt": math.sqrt, "log": math.log}

    def __init__(self, expr: str) -> None:
        self.expr = expr
        self.keys = sorted(set(_KEY_RE.findall(expr)))
        metric_key = stage_table.metric_key_re()
        for k in self.keys:
            if not metric_key.match(k) and k not in CONSISTENCY_KEYS:
                raise ConfigError(f"--objective {expr!r}: unknown metric key '{k}' (metric keys: docs/metrics.md; "
                                  f"consistency keys: {', '.join(CONSISTENCY_KEYS)})")
        if not self.keys:
            raise ConfigError(f"--objective {expr!r}: names no metric key, e.g. nav.pos_hor.rmse")
        code = expr
        self.names = {k: f"m{i}" for i, k in enumerate(self.keys)}
        for k in sorted(self.keys, key=len, reverse=True):
            code = code.replace(k, self.names[k])
        try:
            tree = ast.parse(code, mode="eval")
        except SyntaxError as exc:
            raise ConfigError(f"--objective {expr!r}: not an arithmetic expression ({exc.msg})") from None
        allowed = (ast.Expression, ast.BinOp, ast.UnaryOp, ast.Constant, ast.Name, ast.Load, ast.Call,
                   ast.Add, ast.Sub, ast.Mult, ast.Div, ast.Pow, ast.USub, ast.UAdd)
        for node in ast.walk(tree):
            if not isinstance(node, allowed) or (isinstance(node, ast.Name) and node.id not in self.FUNCS
                                                 and node.id not in self.names.values()):
                raise ConfigError(f"--objective {expr!r}: only metric keys, numbers, + - * / ** and "
                                  f"min/max/abs/sqrt/log are allowed")
        self.code = compile(tree, "<objective>", "eval")

    def __call__(self, values: Mapping[str, Any]) -> float:
        env = dict(self.FUNCS)
        for k, n in self.names.items():
            v = values.get(k)
            env[n] = float("nan") if v is None else float(v)
        try:
            return float(eval(self.code, {"__builtins__": {}}, env))  # noqa: S307 - validated AST
        except (ValueError, ZeroDivisionError, OverflowError):
            return float("nan")
