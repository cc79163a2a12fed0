"""A small interface to the QP solvers used by the LTV-MPC (the thesis used qpOASES, ch. 6.1).

The problem is ``min 1/2 v'Hv + f'v  s.t.  lower <= A v <= upper,  lb <= v <= ub`` with infinite
bounds where a side is absent. Backends:

- ``daqp``: exact dense dual active-set solver (default; see docs/control.md for why),
- ``quadprog``: Goldfarb-Idnani dual active set, dense and exact,
- ``osqp``: ADMM with a fixed sparsity pattern, matrix updates, warm start and polishing.

Each backend returns a :class:`QPResult` with status, iterations and solve time.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from evade.errors import ConfigError

BIG = 1.0e30   # DAQP's "no bound"


@dataclass
class QP:
    h: np.ndarray       # (nv, nv) symmetric positive definite
    f: np.ndarray       # (nv,)
    a: np.ndarray       # (nc, nv)
    lower: np.ndarray   # (nc,) -inf where absent
    upper: np.ndarray   # (nc,) +inf where absent
    lb: np.ndarray      # (nv,)
    ub: np.ndarray      # (nv,)
    a_pattern: np.ndarray | None = None   # (nc, nv) bool: entries that may be non-zero (fixed)

    @property
    def n_var(self) -> int:
        return self.h.shape[0]

    @property
    def n_rows(self) -> int:
        """Constraint rows including the simple bounds."""
        return self.a.shape[0] + self.h.shape[0]


@dataclass
class QPResult:
    x: np.ndarray | None
    ok: bool
    status: str
    iterations: int
    solve_ms: float
    objective: float = math.nan
    info: dict = field(default_factory=dict)


class DaqpSolver:
    name = "daqp"

    def __init__(self, max_iter: int = 4000, **_: object) -> None:
        import daqp  # noqa: F401  (fail early with a clear error when missing)
        self._daqp = daqp
        self.max_iter = max_iter

    def solve(self, qp: QP, warm: np.ndarray | None = None) -> QPResult:
        bu = np.minimum(np.concatenate([qp.ub, qp.upper]), BIG)
        bl = np.maximum(np.concatenate([qp.lb, qp.lower]), -BIG)
        sense = np.zeros(bu.size, dtype=np.int32)
        t0 = time.perf_counter()
        x, fval, flag, info = self._daqp.solve(np.ascontiguousarray(qp.h), np.ascontiguousarray(qp.f),
                                               np.ascontiguousarray(qp.a), bu, bl, sense,
                                               iter_limit=self.max_iter)
        ms = (time.perf_counter() - t0) * 1e3
        ok = flag in (1, 2)
        status = {1: "optimal", 2: "soft_optimal", -1: "infeasible", -2: "cycling", -3: "unbounded",
                  -4: "iter_limit", -5: "nonconvex", -6: "overdetermined"}.get(int(flag), f"exitflag_{flag}")
        return QPResult(np.asarray(x, dtype=float) if ok else None, ok, status,
                        int(info.get("iterations", -1)), ms, float(fval) if ok else math.nan,
                        {"lam": np.asarray(info.get("lam"))} if ok else {})


class QuadprogSolver:
    name = "quadprog"

    def __init__(self, **_: object) -> None:
        import quadprog
        self._solve_qp = quadprog.solve_qp

    def solve(self, qp: QP, warm: np.ndarray | None = None) -> QPResult:
        nv = qp.n_var
        rows = np.vstack([np.eye(nv), qp.a])
        lo = np.concatenate([qp.lb, qp.lower])
        up = np.concatenate([qp.ub, qp.upper])
        fin_lo = np.isfinite(lo)
        fin_up = np.isfinite(up)
        # quadprog: min 1/2 x'Gx - a'x  s.t.  C'x >= b
        c = np.vstack([rows[fin_lo], -rows[fin_up]]).T
        b = np.concatenate([lo[fin_lo], -up[fin_up]])
        t0 = time.perf_counter()
        try:
            x, fval, _, iters, _, _ = self._solve_qp(qp.h, -qp.f, np.ascontiguousarray(c), b, 0)
        except ValueError as exc:
            ms = (time.perf_counter() - t0) * 1e3
            return QPResult(None, False, "infeasible" if "constraints" in str(exc) else "failed", -1, ms)
        ms = (time.perf_counter() - t0) * 1e3
        return QPResult(np.asarray(x, dtype=float), True, "optimal", int(iters[0]), ms, float(fval))


class OsqpSolver:
    """OSQP on a fixed sparsity pattern: set up once, then only values are updated."""

    name = "osqp"

    def __init__(self, eps_abs: float = 1e-3, eps_rel: float = 1e-3, polish: bool = True,
                 warm_start: bool = True, max_iter: int = 4000, **_: object) -> None:
        import osqp
        import scipy.sparse   # here: only OSQP needs it (about 0.1 s of every replay's start-up otherwise)

        self._osqp = osqp
        self._sparse = scipy.sparse
        self.settings = dict(eps_abs=eps_abs, eps_rel=eps_rel, polishing=polish, warm_starting=warm_start,
                             max_iter=max_iter, verbose=False)
        self.warm_start_enabled = warm_start
        self._prob = None
        self._key = None

    def _patterns(self, qp: QP):
        nv = qp.n_var
        pat_a = qp.a_pattern if qp.a_pattern is not None else (qp.a != 0.0)
        full = np.vstack([pat_a, np.eye(nv, dtype=bool)])
        # CSC order of the pattern: column-major
        cols_a, rows_a = np.nonzero(full.T)
        p_rows, p_cols = np.triu_indices(nv)
        order = np.lexsort((p_rows, p_cols))
        return (rows_a, cols_a), (p_rows[order], p_cols[order])

    def solve(self, qp: QP, warm: np.ndarray | None = None) -> QPResult:
        nv, nc = qp.n_var, qp.a.shape[0]
        full_a = np.vstack([qp.a, np.eye(nv)])
        lo = np.concatenate([qp.lower, qp.lb])
        up = np.concatenate([qp.upper, qp.ub])
        key = (nv, nc)
        t0 = time.perf_counter()
        if self._prob is None or self._key != key:
            (ra, ca), (rp, cp) = self._patterns(qp)
            self._a_idx, self._p_idx = (ra, ca), (rp, cp)
            a_csc = self._sparse.csc_matrix((full_a[ra, ca], (ra, ca)), shape=full_a.shape)
            p_csc = self._sparse.csc_matrix((qp.h[rp, cp], (rp, cp)), shape=(nv, nv))
            a_csc.sort_indices()
            p_csc.sort_indices()
            self._prob = self._osqp.OSQP()
            self._prob.setup(p_csc, qp.f, a_csc, lo, up, **self.settings)
            self._key = key
        else:
            ra, ca = self._a_idx
            rp, cp = self._p_idx
            self._prob.update(q=qp.f, l=lo, u=up, Px=qp.h[rp, cp], Ax=full_a[ra, ca])
            if warm is not None and self.warm_start_enabled:
                self._prob.warm_start(x=warm)
        res = self._prob.solve(raise_error=False)
        ms = (time.perf_counter() - t0) * 1e3
        info = res.info
        ok = info.status_val in (1, 2)   # solved, solved inaccurate
        return QPResult(np.asarray(res.x, dtype=float) if ok else None, ok, str(info.status), int(info.iter),
                        ms, float(info.obj_val) if ok else math.nan,
                        {"polished": int(info.status_polish) == 1, "osqp_solve_ms": info.solve_time * 1e3})


BACKENDS = {"daqp": DaqpSolver, "quadprog": QuadprogSolver, "osqp": OsqpSolver}


def make_solver(backend: str, solver_cfg: dict | None = None):
    """A solver instance from the profile's [mpc.solver] table."""
    cfg = solver_cfg or {}
    if backend not in BACKENDS:
        raise ConfigError(f"mpc.solver.backend = '{backend}': expected one of {', '.join(BACKENDS)}")
    if backend == "osqp":
        return OsqpSolver(eps_abs=cfg.get("osqp_eps_abs", 1e-3), eps_rel=cfg.get("osqp_eps_rel", 1e-3),
                          polish=cfg.get("osqp_polish", True), warm_start=cfg.get("osqp_warm_start", True),
                          max_iter=cfg.get("max_iter", 4000))
    return BACKENDS[backend](max_iter=cfg.get("max_iter", 4000))
