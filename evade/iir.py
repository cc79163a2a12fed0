"""The compiled recursion of :mod:`evade.lowpass` (a module of its own, so that importing
evade.lowpass, whose running median the time-pulse screen of every `evade import` uses, loads no
numba, about 100 MB of resident memory: tests/formats/test_drive_blocks.py)."""

from __future__ import annotations

import numpy as np

from evade.jit import kernel


@kernel(refcounted=False)
def lfilter_columns_into(b0: float, b1: float, b2: float, a1: float, a2: float, x: np.ndarray,
                         zi: np.ndarray, y: np.ndarray) -> None:
    """y = lfilter((b0, b1, b2), (1, a1, a2), x, axis=0, zi=zi) into y: the transposed direct form
    II with scipy's own order of operations (scipy/signal/_lfilter.c), column by column."""
    for k in range(x.shape[1]):
        z0, z1 = zi[0, k], zi[1, k]
        for n in range(x.shape[0]):
            xn = x[n, k]
            yn = z0 + b0 * xn
            z0 = z1 + xn * b1 - yn * a1
            z1 = xn * b2 - yn * a2
            y[n, k] = yn
