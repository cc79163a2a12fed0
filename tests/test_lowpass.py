"""evade.lowpass against the scipy functions it replaces in the replay (scipy.signal's butter and
filtfilt, scipy.ndimage's median_filter): the same coefficients, the same filtered signal to
round-off, the same running median exactly."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import median_filter
from scipy.signal import butter, filtfilt, lfilter, lfilter_zi

from evade.lowpass import butter2_lowpass, filtfilt_iir2, lfilter_iir2, running_median, steady_state_zi


@pytest.mark.parametrize("wn", [0.002, 0.02, 0.1, 0.5, 0.95])
def test_butter2_coefficients_are_scipys(wn):
    b, a = butter(2, wn)
    f = butter2_lowpass(wn)
    np.testing.assert_allclose(f.b, b, rtol=1e-13, atol=0)
    np.testing.assert_allclose(f.a, a, rtol=1e-13, atol=1e-15)
    # both solve with 1 + a1 + a2 (~ pi^2 wn^2 at low wn): they agree to round-off divided by it
    tol = 1e-14 / sum(f.a)
    np.testing.assert_allclose(steady_state_zi(f), lfilter_zi(b, a), rtol=tol, atol=tol)


def test_butter2_unit_dc_gain_and_bad_cutoff():
    f = butter2_lowpass(0.1)
    assert sum(f.b) / sum(f.a) == pytest.approx(1.0, rel=1e-14)
    for wn in (0.0, 1.0, -0.1):
        with pytest.raises(ValueError, match="wn"):
            butter2_lowpass(wn)


def test_lfilter_with_initial_state_is_scipys():
    rng = np.random.default_rng(4)
    f = butter2_lowpass(0.2)
    x = rng.normal(size=(50, 3))
    zi = rng.normal(size=(2, 3))
    want = lfilter(f.b, f.a, x, axis=0, zi=zi)[0]
    np.testing.assert_array_equal(lfilter_iir2(f, x, zi), want)     # scipy's operations in scipy's order
    np.testing.assert_array_equal(lfilter_iir2(f, x[::2], zi), lfilter(f.b, f.a, x[::2], axis=0, zi=zi)[0])   # a strided view


@pytest.mark.parametrize("wn", [0.01, 0.1, 0.5, 0.9])
@pytest.mark.parametrize("n", [13, 200, 20000])
def test_filtfilt_is_scipys(wn, n):
    """The replay's call (evade.nav.maneuver.angular_acceleration_zero_phase): rates as columns,
    padlen min(9, n - 1)."""
    rng = np.random.default_rng(n)
    x = np.cumsum(rng.normal(size=(n, 3)), axis=0) + np.array([0.1, -5.0, 30.0])
    b, a = butter(2, wn)
    padlen = min(9, n - 1)
    want = filtfilt(b, a, x, axis=0, padlen=padlen)
    got = filtfilt_iir2(butter2_lowpass(wn), x, padlen=padlen)
    assert got.shape == want.shape
    tol = 2e-13 + 1e-14 / sum(butter2_lowpass(wn).a)          # the initial states' round-off, above
    np.testing.assert_allclose(got, want, rtol=0, atol=tol * np.max(np.abs(want)))


@pytest.mark.parametrize("size", [1, 2, 3, 4, 15, 16, 99])
@pytest.mark.parametrize("n", [1, 2, 7, 60, 3600])
def test_running_median_is_ndimage_median_filter(size, n):
    rng = np.random.default_rng(size * 1000 + n)
    v = rng.normal(size=n)
    v[::5] = 3.0                                       # repeated values and outliers
    want = median_filter(v, size=max(1, min(size, n)), mode="nearest")
    np.testing.assert_array_equal(running_median(v, size), want)
