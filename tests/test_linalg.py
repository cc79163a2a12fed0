"""evade.linalg: the small dense kernels of the estimators and the controller against numpy."""

from __future__ import annotations

import numpy as np
import pytest

from evade.linalg import matmul_small, matvec_small, solve_spd_right


def test_matmul_and_matvec_equal_numpy_on_sparse_and_dense_inputs():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(5, 7))
    a[a < 0.3] = 0.0                       # the skipped zero entries must not change the product
    b = rng.normal(size=(7, 4))
    np.testing.assert_allclose(matmul_small(a, b), a @ b, rtol=1e-14, atol=1e-14)
    x = rng.normal(size=7)
    np.testing.assert_allclose(matvec_small(a, x), a @ x, rtol=1e-14, atol=1e-14)


def test_solve_spd_right_is_b_times_the_inverse():
    rng = np.random.default_rng(4)
    m = rng.normal(size=(6, 6))
    s = m @ m.T + 6.0 * np.eye(6)
    b = rng.normal(size=(5, 6))
    k = solve_spd_right(b, s)
    np.testing.assert_allclose(k @ s, b, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(k, b @ np.linalg.inv(s), rtol=1e-10)


def test_solve_spd_right_gives_nan_for_an_indefinite_matrix():
    s = np.diag([1.0, -1.0, 2.0])
    assert np.all(np.isnan(solve_spd_right(np.ones((2, 3)), s)))


@pytest.mark.parametrize("n", [1, 3])
def test_identity_is_neutral(n):
    a = np.arange(float(n * n)).reshape(n, n)
    np.testing.assert_array_equal(matmul_small(a, np.eye(n)), a)


def test_matmul_abt_and_the_in_place_symmetrisation_give_the_bits_of_the_plain_expressions():
    """The estimator's step uses them instead of matmul_small(a, b.T.copy()) and 0.5 * (s + s.T)
    (evade.vse.ekf, evade.vse.kernel) on the promise that nothing changes but the temporaries."""
    from evade.linalg import matmul_abt, matmul_small, symmetrise_in_place

    rng = np.random.default_rng(3)
    for n, k, m in ((5, 5, 5), (5, 9, 4), (6, 5, 5), (1, 3, 2)):
        a = rng.normal(size=(n, k))
        a[rng.random(a.shape) < 0.3] = 0.0                  # the sparse Jacobians skip zero entries
        b = rng.normal(size=(m, k))
        np.testing.assert_array_equal(matmul_abt(a, b), matmul_small(a, b.T.copy()))
        s = rng.normal(size=(n, n)) * 10.0 ** rng.uniform(-3, 3, size=(n, n))
        want = 0.5 * (s + s.T)
        got = symmetrise_in_place(s.copy())
        np.testing.assert_array_equal(got, want)
        assert (got == got.T).all()


def test_matmul_small_gives_the_bits_of_zeros_plus_the_products_in_order():
    """matmul_small_into writes the first product of each row onto 0.0 instead of zeroing the row
    first: the same sums, down to the sign of a zero (0.0 + -0.0 is 0.0) and a NaN from inf * 0."""
    def reference(a, b):
        out = np.zeros((a.shape[0], b.shape[1]))
        for i in range(a.shape[0]):
            for l in range(a.shape[1]):
                if a[i, l] != 0.0:
                    out[i] += a[i, l] * b[l]
        return out

    rng = np.random.default_rng(5)
    for n, k, m in ((5, 9, 9), (5, 5, 5), (4, 5, 4), (1, 3, 2)):
        a = rng.normal(size=(n, k))
        a[rng.random(a.shape) < 0.4] = 0.0
        a[0] = 0.0                                    # a row without products
        b = rng.normal(size=(k, m))
        b[rng.random(b.shape) < 0.3] = -0.0
        a[-1, -1], b[-1, 0] = np.inf, 0.0
        with np.errstate(invalid="ignore"):
            got, want = matmul_small(a, b), reference(a, b)
        np.testing.assert_array_equal(got, want)
        assert (np.signbit(got) == np.signbit(want)).all()
