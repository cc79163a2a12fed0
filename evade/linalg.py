"""Small dense linear algebra for the compiled kernels of the estimators and the controller.

Explicit loops instead of BLAS calls: at 5x5 to 30x30 the call overhead of numpy's matmul and
LAPACK dominates. Used by evade.vse, evade.control and evade.nav (never by evade.sim, which stays
independent of them).
"""

from __future__ import annotations

import math

import numpy as np

from evade.jit import kernel


@kernel(refcounted=False)
def matmul_small_into(a, b, out):
    """out <- a @ b for small matrices; zero entries of a are skipped (the Jacobians are sparse).
    ``out`` (rows of a, columns of b) must not share memory with a or b."""
    n, k = a.shape
    m = b.shape[1]
    for i in range(n):
        first = True                   # out[i] still the 0.0 that the first term is added to
        for l in range(k):
            ail = a[i, l]
            if ail != 0.0:
                if first:
                    for j in range(m):
                        out[i, j] = 0.0 + ail * b[l, j]
                    first = False
                else:
                    for j in range(m):
                        out[i, j] += ail * b[l, j]
        if first:
            for j in range(m):
                out[i, j] = 0.0


@kernel
def matmul_small(a, b):
    """a @ b for small matrices (matmul_small_into into a new array)."""
    out = np.empty((a.shape[0], b.shape[1]))
    matmul_small_into(a, b, out)
    return out


@kernel(refcounted=False)
def matmul_abt_into(a, b, out):
    """out <- a @ b.T without the transposed copy (matmul_small_into on the transposed view): the
    same sums in the same order as matmul_small(a, b.T.copy()), so the same bits."""
    matmul_small_into(a, b.T, out)


@kernel
def matmul_abt(a, b):
    """a @ b.T for small matrices (matmul_abt_into into a new array)."""
    out = np.empty((a.shape[0], b.shape[0]))
    matmul_abt_into(a, b, out)
    return out


@kernel(inline="always")
def leading_block(flat, rows, cols):
    """The first rows * cols entries of the 1-d scratch array ``flat`` as a C-contiguous (rows, cols)
    matrix (a view, no copy): room for matrices whose size varies from call to call."""
    return flat[:rows * cols].reshape((rows, cols))


@kernel(refcounted=False)
def symmetrise(s):
    """s <- (s + s^T) / 2 in place, element for element as 0.5 * (s + s.T) computes it."""
    n = s.shape[0]
    for i in range(n):
        for j in range(i + 1, n):
            v = 0.5 * (s[i, j] + s[j, i])
            s[i, j] = v
            s[j, i] = v


@kernel
def symmetrise_in_place(s):
    """symmetrise(s), returning s."""
    symmetrise(s)
    return s


@kernel(inline="always")
def copy_vector_into(src, out):
    """out <- src (1-d) element by element: no temporary, unlike out[:] = src, which numba copies
    first when the two might overlap."""
    for i in range(src.shape[0]):
        out[i] = src[i]


@kernel(inline="always")
def copy_matrix_into(src, out):
    """out <- src (2-d) element by element (see copy_vector_into)."""
    for i in range(src.shape[0]):
        for j in range(src.shape[1]):
            out[i, j] = src[i, j]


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


@kernel(refcounted=False)
def solve_spd_right_into(b, s, low, z, out):
    """out <- b s^-1 for a symmetric positive definite s (Cholesky), with the scratch ``low``
    (m, m) for the factor and ``z`` (m,); ``out`` all NaN when s is not positive definite."""
    m = s.shape[0]
    for i in range(m):
        for j in range(m):
            low[i, j] = 0.0
    for i in range(m):
        for j in range(i + 1):
            acc = s[i, j]
            for k in range(j):
                acc -= low[i, k] * low[j, k]
            if i == j:
                if acc <= 0.0:
                    out[:, :] = np.nan
                    return
                low[i, i] = math.sqrt(acc)
            else:
                low[i, j] = acc / low[j, j]
    n = b.shape[0]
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


@kernel
def solve_spd_right(b, s):
    """b s^-1 for a symmetric positive definite s (solve_spd_right_into into a new array); all NaN
    when s is not positive definite."""
    m = s.shape[0]
    out = np.empty((b.shape[0], m))
    solve_spd_right_into(b, s, np.empty((m, m)), np.empty(m), out)
    return out
