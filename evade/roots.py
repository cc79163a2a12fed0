"""Scalar root finding without scipy.optimize, which would otherwise be imported by every replay
(about 0.6 s of start-up, issue 19, through evade.control.slip_limits).

:func:`brentq` is, step by step, the algorithm of ``scipy.optimize.brentq`` (Brent's method as in
scipy's Zeros/brentq.c: inverse quadratic interpolation or the secant, else bisection), so it
returns the same root to the last bit (tests/test_roots.py).
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

RTOL = 4.0 * np.finfo(float).eps      # scipy.optimize.brentq's default rtol


def brentq(f: Callable[[float], float], xa: float, xb: float, xtol: float = 2e-12, rtol: float = RTOL,
           maxiter: int = 100) -> float:
    """A root of ``f`` in [xa, xb] (f(xa), f(xb) of opposite signs) to within xtol + rtol |x|."""
    xpre, xcur = float(xa), float(xb)
    fpre, fcur = float(f(xpre)), float(f(xcur))
    if fpre == 0.0:
        return xpre
    if fcur == 0.0:
        return xcur
    if math.copysign(1.0, fpre) == math.copysign(1.0, fcur):
        raise ValueError(f"brentq: f({xa}) = {fpre} and f({xb}) = {fcur} must have opposite signs")
    xblk = fblk = spre = scur = 0.0
    for _ in range(maxiter):
        if fpre != 0.0 and fcur != 0.0 and math.copysign(1.0, fpre) != math.copysign(1.0, fcur):
            xblk, fblk = xpre, fpre
            spre = scur = xcur - xpre
        if abs(fblk) < abs(fcur):
            xpre, xcur, xblk = xcur, xblk, xcur
            fpre, fcur, fblk = fcur, fblk, fcur
        delta = (xtol + rtol * abs(xcur)) / 2.0
        sbis = (xblk - xcur) / 2.0
        if fcur == 0.0 or abs(sbis) < delta:
            return xcur
        if abs(spre) > delta and abs(fcur) < abs(fpre):
            if xpre == xblk:
                stry = -fcur * (xcur - xpre) / (fcur - fpre)                     # secant
            else:
                dpre = (fpre - fcur) / (xpre - xcur)
                dblk = (fblk - fcur) / (xblk - xcur)
                stry = -fcur * (fblk * dblk - fpre * dpre) / (dblk * dpre * (fblk - fpre))   # inverse quadratic
            if 2.0 * abs(stry) < min(abs(spre), 3.0 * abs(sbis) - delta):
                spre, scur = scur, stry
            else:
                spre = scur = sbis
        else:
            spre = scur = sbis
        xpre, fpre = xcur, fcur
        xcur += scur if abs(scur) > delta else (delta if sbis > 0 else -delta)
        fcur = float(f(xcur))
    return xcur
