"""Small dense linear algebra for the compiled kernels of the estimators and the controller.

Explicit loops instead of BLAS calls: at 5x5 to 30x30 the call overhead of numpy's matmul and
LAPACK dominates. Used by evade.vse, evade.control and evade.nav (never by evade.sim, which stays
independent of them).
"""

from __future__ import annotations

import math

import numpy as np

from evade.jit import kernel


@kernel
def matmul_small(a, b):
    """a @ b for small matrices; zero entries of a are skipped (the Jacobians are sparse)."""
    n, k = a.shape
    m = b.shape[1]
    out = np.zeros((n, m))
    for i in range(n):
        for l in range(k):
            ail = a[i, l]
            if ail != 0.0:
                for j in range(m):
                    out[i, j] += ail * b[l, j]
    return out


@kernel
def matmul_abt(a, b):
    """a @ b.T for small matrices without the transposed copy (matmul_small on the transposed view):
    the same sums in the same order as matmul_small(a, b.T.copy()), so the same bits."""
    return matmul_small(a, b.T)


@kernel
def symmetrise_in_place(s):
    """s <- (s + s^T) / 2, element for element as 0.5 * (s + s.T) computes it."""
    n = s.shape[0]
    for i in range(n):
        for j in range(i + 1, n):
            v = 0.5 * (s[i, j] + s[j, i])
            s[i, j] = v
            s[j, i] = v
    return s


@kernel
def matvec_small(a, x):
    """a @ x for a small matrix and vector."""
    n, k = a.shape
    out = np.zeros(n)
    for i in range(n):
        acc = 0.0
        for p in range(k):
            acc += a[i, p] * x[p]
        out[i] = acc
    return out


@kernel
def solve_spd_right(b, s):
    """b s^-1 for a symmetric positive definite s (Cholesky); all NaN when s is not positive definite."""
    m = s.shape[0]
    low = np.zeros((m, m))
    for i in range(m):
        for j in range(i + 1):
            acc = s[i, j]
            for k in range(j):
                acc -= low[i, k] * low[j, k]
            if i == j:
                if acc <= 0.0:
                    return np.full(b.shape, np.nan)
                low[i, i] = math.sqrt(acc)
            else:
                low[i, j] = acc / low[j, j]
    n = b.shape[0]
    out = np.empty((n, m))
    z = np.empty(m)
    for r in range(n):
        # solve s x = b[r] (s symmetric): L z = b[r], L^T x = z
        for i in range(m):
            acc = b[r, i]
            for k in range(i):
                acc -= low[i, k] * z[k]
            z[i] = acc / low[i, i]
        for i in range(m - 1, -1, -1):
            acc = z[i]
            for k in range(i + 1, m):
                acc -= low[k, i] * out[r, k]
            out[r, i] = acc / low[i, i]
    return out
