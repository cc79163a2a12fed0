"""The covariance debug check (``debug.check_covariance``, ``evade replay --check-covariance``).

After every step of the navigation filter and the state estimator the covariance P must be
finite, symmetric and positive definite. :func:`check_stack` checks a stack of them (the states
after a block of IMU samples, the estimator's priors and posteriors of a drive) and raises
:class:`evade.errors.CovarianceError` naming the stage, the time and the property that failed
at the first step that fails. Symmetry is judged per entry relative to the standard deviations
it couples: |P_ij - P_ji| <= SYMMETRY_REL * sqrt(P_ii P_jj).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from evade.errors import CovarianceError

SYMMETRY_REL = 1e-9


@dataclass(frozen=True)
class CovarianceFailure:
    """The first step of a stack whose covariance fails: its index and what failed."""

    index: int
    what: str


def _asymmetry(P: np.ndarray) -> np.ndarray:
    """Per matrix of the stack (n, k, k): max_ij |P_ij - P_ji| / sqrt(P_ii P_jj)."""
    d = np.sqrt(np.abs(np.einsum("nii->ni", P)))
    scale = d[:, :, None] * d[:, None, :]
    diff = np.abs(P - np.swapaxes(P, 1, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        rel = np.where(diff > 0.0, diff / np.where(scale > 0.0, scale, np.inf), 0.0)
    rel = np.where((diff > 0.0) & (scale == 0.0), np.inf, rel)
    return rel.reshape(len(P), -1).max(axis=1) if P.size else np.zeros(len(P))


def _not_positive_definite(P: np.ndarray) -> int | None:
    """Index of the first matrix of the stack whose Cholesky factorisation fails (None: all pass)."""
    try:
        np.linalg.cholesky(P)
        return None
    except np.linalg.LinAlgError:
        pass
    for i in range(len(P)):
        try:
            np.linalg.cholesky(P[i])
        except np.linalg.LinAlgError:
            return i
    return None


def first_failure(P: np.ndarray) -> CovarianceFailure | None:
    """The first matrix of the stack ``P`` (n, k, k) that is not finite, not symmetric or not
    positive definite, and why; None when every one passes."""
    P = np.asarray(P, float)
    if P.ndim == 2:
        P = P[None]
    if not len(P):
        return None
    fails: list[CovarianceFailure] = []
    finite = np.isfinite(P).reshape(len(P), -1).all(axis=1)
    if not finite.all():
        i = int(np.argmin(finite))
        fails.append(CovarianceFailure(i, "not finite (NaN or inf entries)"))
        P = P[:i]             # the properties below are judged on the steps before it
    if len(P):
        asym = _asymmetry(P)
        bad = np.flatnonzero(asym > SYMMETRY_REL)
        if bad.size:
            fails.append(CovarianceFailure(int(bad[0]), f"not symmetric (|P_ij - P_ji| = {asym[bad[0]]:.3g} "
                                                        f"sqrt(P_ii P_jj) > {SYMMETRY_REL:g})"))
            P = P[:int(bad[0])]
    if len(P):
        i = _not_positive_definite(P)
        if i is not None:
            eig = float(np.linalg.eigvalsh(0.5 * (P[i] + P[i].T)).min())
            fails.append(CovarianceFailure(i, f"not positive definite (Cholesky fails; smallest eigenvalue {eig:.3g})"))
    return min(fails, key=lambda f: f.index) if fails else None


def check_stack(P: np.ndarray, t: np.ndarray, stage: str, step: str) -> None:
    """Raise CovarianceError at the first covariance of ``P`` (n, k, k), at times ``t`` (n,), that
    fails; ``step`` says after what (e.g. "IMU propagation", "GNSS update")."""
    fail = first_failure(P)
    if fail is None:
        return
    t_fail = float(np.atleast_1d(t)[fail.index])
    raise CovarianceError(f"{stage}: covariance after the {step} at t = {t_fail:.6f} s is {fail.what} "
                          "(debug.check_covariance)")


def covcheck_on(profile) -> bool:
    """Whether ``profile`` asks for the check (debug.check_covariance; False without the section)."""
    try:
        return bool(profile["debug"]["check_covariance"])
    except (KeyError, TypeError):
        return False
