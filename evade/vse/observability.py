"""Local observability of the adaptation states (4.42)-(4.47, Table D.2): condition numbers of the
observability matrices of the linearised model, from small Gramians by Jacobi rotations."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from evade.jit import kernel

@kernel
def symmetric_eigenvalue_extremes(a):
    """(smallest, largest) eigenvalue of a small symmetric matrix by cyclic Jacobi rotations.

    For the 5x5 Gramians of the observability test this is several times faster than LAPACK.
    """
    return eigenvalue_extremes_in_place(a.copy())


@kernel(refcounted=False)
def _jacobi_converged(ms, b):
    """Whether the off-diagonal of the symmetric ms[b] is below 1e-8 of its diagonal (cond to ~1e-6)."""
    n = ms.shape[1]
    off = 0.0
    diag = 0.0
    for i in range(n):
        diag += ms[b, i, i] * ms[b, i, i]
        for j in range(i + 1, n):
            off += ms[b, i, j] * ms[b, i, j]
    return off <= 1e-16 * diag


@kernel(refcounted=False)
def _jacobi_rotate(ms, b, p, q):
    """The Jacobi rotation of ms[b] in the plane (p, q) that zeroes its entry (p, q) (none when that
    is zero already), applied to the columns, then to the rows of the whole matrix."""
    n = ms.shape[1]
    apq = ms[b, p, q]
    if apq == 0.0:
        return
    theta = (ms[b, q, q] - ms[b, p, p]) / (2.0 * apq)
    tt = (1.0 if theta >= 0.0 else -1.0) / (abs(theta) + math.sqrt(theta * theta + 1.0))
    c = 1.0 / math.sqrt(tt * tt + 1.0)
    s = tt * c
    for k in range(n):
        mkp, mkq = ms[b, k, p], ms[b, k, q]
        ms[b, k, p] = c * mkp - s * mkq
        ms[b, k, q] = s * mkp + c * mkq
    for k in range(n):
        mpk, mqk = ms[b, p, k], ms[b, q, k]
        ms[b, p, k] = c * mpk - s * mqk
        ms[b, q, k] = s * mpk + c * mqk


@kernel(refcounted=False)
def _diagonal_extremes(ms, b):
    """(smallest, largest) diagonal entry of ms[b]."""
    n = ms.shape[1]
    lo = ms[b, 0, 0]
    hi = ms[b, 0, 0]
    for i in range(1, n):
        lo = min(lo, ms[b, i, i])
        hi = max(hi, ms[b, i, i])
    return lo, hi


@kernel(refcounted=False)
def eigenvalue_extremes_of_stack_in_place(ms, lo, hi):
    """lo[b], hi[b] <- (smallest, largest) eigenvalue of each small symmetric matrix ms[b] by cyclic
    Jacobi rotations (at most 50 sweeps), overwriting ms (no copy).

    The matrices take their rotations in turn, each exactly the rotations it takes alone
    (eigenvalue_extremes_in_place), so the same bits; the rotations of one matrix wait on each
    other (two square roots and three divisions in a row), those of different matrices do not and
    overlap in the processor.
    """
    count = ms.shape[0]
    n = ms.shape[1]
    all_done = (1 << count) - 1
    done = 0                                   # bit b: ms[b] converged
    for _sweep in range(50):
        for b in range(count):
            if not (done >> b) & 1 and _jacobi_converged(ms, b):
                done |= 1 << b
        if done == all_done:
            break
        for p in range(n - 1):
            for q in range(p + 1, n):
                for b in range(count):
                    if not (done >> b) & 1:
                        _jacobi_rotate(ms, b, p, q)
    for b in range(count):
        lo[b], hi[b] = _diagonal_extremes(ms, b)


@kernel(refcounted=False)
def eigenvalue_extremes_in_place(m):
    """symmetric_eigenvalue_extremes on a scratch matrix it overwrites (no copy)."""
    n = m.shape[0]
    ms = m.reshape((1, n, n))
    for _sweep in range(50):
        if _jacobi_converged(ms, 0):
            break
        for p in range(n - 1):
            for q in range(p + 1, n):
                _jacobi_rotate(ms, 0, p, q)
    return _diagonal_extremes(ms, 0)


class ObservabilityScratch(NamedTuple):
    """The intermediates of the observability test of ``rows`` measurement rows and n states
    (new_observability_scratch)."""

    hf: np.ndarray         # (rows, n) h_r F^j
    tmp: np.ndarray        # (rows, n) h_r F^(j+1)
    gram: np.ndarray       # (rows, n, n) the per-row Gramians
    cases: np.ndarray      # (3, n, n) the Gramians of cases 1-3 (4.44)-(4.47), overwritten by the test
    lo: np.ndarray         # (3,) their smallest eigenvalues
    hi: np.ndarray         # (3,) and largest


@kernel
def new_observability_scratch(rows, n):
    return ObservabilityScratch(np.empty((rows, n)), np.empty((rows, n)), np.empty((rows, n, n)),
                                np.empty((3, n, n)), np.empty(3), np.empty(3))


@kernel(refcounted=False)
def observability_row_gramians_into(h, f, hf, tmp, gram):
    """gram[r] <- sum_j (h_r F^j)^T (h_r F^j), j = 0..n-1, per measurement row r; ``hf``, ``tmp``
    (rows, n) scratch.

    The Gramian O^T O of O_LTI = [H; H F; ...; H F^(n-1)] (4.42) for any choice of rows of H is
    the sum of these, so the three observability cases share one pass over the powers of F.
    """
    n = f.shape[0]
    rows = h.shape[0]
    gram[:, :, :] = 0.0
    for r in range(rows):
        for j in range(n):
            hf[r, j] = h[r, j]
    for power in range(n):
        for r in range(rows):
            for i in range(n):
                hi = hf[r, i]
                for j in range(i, n):
                    gram[r, i, j] += hi * hf[r, j]
        if power == n - 1:
            break
        for r in range(rows):
            for j in range(n):
                acc = 0.0
                for k in range(n):
                    acc += hf[r, k] * f[k, j]
                tmp[r, j] = acc
        for r in range(rows):
            for j in range(n):
                hf[r, j] = tmp[r, j]
    for r in range(rows):
        for i in range(n):
            for j in range(i):
                gram[r, i, j] = gram[r, j, i]


@kernel
def observability_row_gramians(h, f):
    """Per measurement row r: sum_j (h_r F^j)^T (h_r F^j), j = 0..n-1, shape (rows, n, n)
    (observability_row_gramians_into into a new array)."""
    n = f.shape[0]
    rows = h.shape[0]
    gram = np.empty((rows, n, n))
    observability_row_gramians_into(h, f, np.empty((rows, n)), np.empty((rows, n)), gram)
    return gram


@kernel
def condition_from_extremes(lo, hi):
    """cond(O) = sqrt(lambda_max / lambda_min) of O^T O (4.43) from its extreme eigenvalues; inf
    when O is rank deficient."""
    if lo <= 0.0 or lo <= hi * 1e-30:
        return np.inf
    return math.sqrt(hi / lo)


@kernel
def condition_from_scratch_gramian(oto):
    """cond(O) (4.43) of O^T O, overwriting the Gramian ``oto``."""
    lo, hi = eigenvalue_extremes_in_place(oto)
    return condition_from_extremes(lo, hi)


@kernel
def condition_from_gramian(oto):
    """cond(O) (4.43) of the Gramian O^T O, which is left as it is."""
    return condition_from_scratch_gramian(oto.copy())


@kernel
def observability_condition(h, f):
    """cond(O_LTI) (4.43) of O_LTI = [H; H F; ...; H F^(n-1)] (4.42)."""
    gram = observability_row_gramians(h, f)
    return condition_from_gramian(gram.sum(axis=0))


@kernel(refcounted=False)
def assess_observability_into(h_full, f, c_fxfy, c_fx, c_fy, sc):
    """Local observability of theta_Fx, theta_Fy (4.44)-(4.47), with the intermediates in ``sc``
    (new_observability_scratch(6, n)).

    ``h_full``: the six rows of H (4.23)-(4.28). Returns (obs_fx, obs_fy, cond_fxfy/c_fxfy,
    cond_fx/c_fx, cond_fy/c_fy): the condition numbers of case 1 (both observable: rows a_x,
    a_y, psi', v_CG), case 2 (only theta_Fx: plus the virtual row holding theta_Fy) and case 3
    (only theta_Fy: plus the row holding theta_Fx), normalised by their thresholds (4.45).
    """
    gram = sc.gram
    observability_row_gramians_into(h_full, f, sc.hf, sc.tmp, gram)
    n = f.shape[0]
    cases = sc.cases
    for i in range(n):
        for j in range(n):
            v = ((gram[0, i, j] + gram[1, i, j]) + gram[2, i, j]) + gram[3, i, j]
            cases[0, i, j] = v                 # case 1: the rows a_x, a_y, psi', v_CG
            cases[1, i, j] = v + gram[5, i, j]  # case 2: and the virtual row holding theta_Fy
            cases[2, i, j] = v + gram[4, i, j]  # case 3: and the one holding theta_Fx
    lo, hi = sc.lo, sc.hi
    eigenvalue_extremes_of_stack_in_place(cases, lo, hi)
    n_fxfy = condition_from_extremes(lo[0], hi[0]) / c_fxfy
    n_fx = condition_from_extremes(lo[1], hi[1]) / c_fx
    n_fy = condition_from_extremes(lo[2], hi[2]) / c_fy
    if n_fxfy <= 1.0:                                          # (4.44)
        return True, True, n_fxfy, n_fx, n_fy
    obs_fx = n_fx < n_fy and n_fx <= 1.0                       # (4.46)
    obs_fy = n_fy <= n_fx and n_fy <= 1.0                      # (4.47), ties go to theta_Fy
    return obs_fx, obs_fy, n_fxfy, n_fx, n_fy


@kernel
def assess_observability(h_full, f, c_fxfy, c_fx, c_fy):
    """Local observability of theta_Fx, theta_Fy (4.44)-(4.47) (assess_observability_into with
    its own scratch)."""
    return assess_observability_into(h_full, f, c_fxfy, c_fx, c_fy,
                                     new_observability_scratch(h_full.shape[0], f.shape[0]))
