"""Small signal filters without scipy, so that the replay does not import scipy.signal or scipy.ndimage
(about 1.4 s and 0.6 s of every `evade replay`'s start-up, issue 19).

- :func:`butter2_lowpass`: the second-order digital Butterworth low-pass, in closed form (the
  bilinear transform with pre-warping that ``scipy.signal.butter(2, wn)`` computes);
- :func:`filtfilt_iir2`: forward-backward (zero-phase) filtering with a second-order IIR filter,
  as ``scipy.signal.filtfilt(b, a, x, axis=0, padlen=...)`` does it (odd extension at both ends,
  the steady-state initial conditions of ``lfilter_zi`` scaled by the first sample of each pass);
- :func:`running_median`: ``scipy.ndimage.median_filter(v, size, mode="nearest")`` of a 1-d array.

The recursion is a compiled loop in scipy's transposed direct form II, with scipy's order of
operations (:mod:`evade.iir`; tests/test_lowpass.py compares them). A doubling scan in numpy (complex first-order
recursions, log2 of the impulse response's length in vectorised passes) took 0.2 s for the three
rates of a one-hour drive; the loop takes a few milliseconds.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np


class IIR2(NamedTuple):
    """A second-order IIR filter, a0 = 1: b = (b0, b1, b2), a = (1, a1, a2)."""

    b: tuple[float, float, float]
    a: tuple[float, float, float]


def butter2_lowpass(wn: float) -> IIR2:
    """Second-order Butterworth low-pass at ``wn`` = cutoff / Nyquist (0 < wn < 1): the analog
    prototype 1 / (s^2 + sqrt(2) s + 1) at the pre-warped cutoff K = tan(pi wn / 2), through the
    bilinear transform s = (z - 1) / (z + 1)."""
    if not 0.0 < wn < 1.0:
        raise ValueError(f"butter2_lowpass: wn = {wn} must lie in (0, 1) (cutoff / Nyquist)")
    k = math.tan(math.pi * wn / 2.0)
    k2, r2k = k * k, math.sqrt(2.0) * k
    norm = 1.0 / (1.0 + r2k + k2)
    b0 = k2 * norm
    return IIR2((b0, 2.0 * b0, b0), (1.0, 2.0 * (k2 - 1.0) * norm, (1.0 - r2k + k2) * norm))


def steady_state_zi(f: IIR2) -> np.ndarray:
    """The transposed-direct-form state of a unit step in steady state (scipy.signal.lfilter_zi):
    (I - A) z = b[1:] - a[1:] b0 with A the transposed companion matrix, solved in closed form."""
    (b0, b1, b2), (_, a1, a2) = f.b, f.a
    r0, r1 = b1 - a1 * b0, b2 - a2 * b0
    z0 = (r0 + r1) / (1.0 + a1 + a2)
    return np.array([z0, r1 - a2 * z0])


def lfilter_iir2(f: IIR2, x: np.ndarray, zi: np.ndarray) -> np.ndarray:
    """y = lfilter(b, a, x, axis=0, zi=zi) for a second-order filter, x (n, k), zi (2, k)."""
    from evade.iir import lfilter_columns_into   # compiled; evade.lowpass itself loads no numba (evade import)

    (b0, b1, b2), (_, a1, a2) = f.b, f.a
    x = np.ascontiguousarray(x, dtype=np.float64)
    y = np.empty_like(x)
    lfilter_columns_into(b0, b1, b2, a1, a2, x, np.ascontiguousarray(zi, dtype=np.float64), y)
    return y


def filtfilt_iir2(f: IIR2, x: np.ndarray, padlen: int) -> np.ndarray:
    """Zero-phase filtering of the columns of ``x`` (n, k), n > padlen: scipy.signal.filtfilt(b,
    a, x, axis=0, padtype="odd", padlen=padlen)."""
    x = np.asarray(x, float)
    if padlen > 0:
        left = 2.0 * x[0] - x[padlen:0:-1]
        right = 2.0 * x[-1] - x[-2:-(padlen + 2):-1]
        ext = np.concatenate([left, x, right])
    else:
        ext = x
    zi = steady_state_zi(f)[:, None]
    y = lfilter_iir2(f, ext, zi * ext[0])
    y = lfilter_iir2(f, y[::-1], zi * y[-1])[::-1]
    return y[padlen:len(y) - padlen] if padlen > 0 else y


def running_median(v: np.ndarray, size: int) -> np.ndarray:
    """The running median of the 1-d ``v`` over ``size`` samples, the window [i - size//2,
    i - size//2 + size - 1] with the end samples repeated beyond the ends; for an even ``size``
    the upper of the two middle values: scipy.ndimage.median_filter(v, size, mode="nearest")."""
    v = np.asarray(v, float)
    size = max(1, min(int(size), v.size))
    if v.size == 0 or size == 1:
        return v.copy()
    lo = size // 2
    padded = np.concatenate([np.full(lo, v[0]), v, np.full(size - 1 - lo, v[-1])])
    windows = np.lib.stride_tricks.sliding_window_view(padded, size)
    return np.partition(windows, lo, axis=1)[:, lo]
