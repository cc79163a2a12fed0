"""Clock offsets between two recordings of one quantity, by cross-correlation, with an honest sigma.

Two sources see the same physical signal s(tau): source a on its clock, x_a(t_a) = s(t_a), and
source b on another, x_b(t_b) = s(t_b + offset). :func:`estimate_offset` finds ``offset``, the
number to *add to b's times to put b on a's clock* (t_a = t_b + offset):

1. both signals are resampled (cubic spline) onto one grid of step h = 1/rate_hz over their
   overlap; grid points between samples more than 2.5 median intervals apart, or next to NaN
   samples, are masked (a signal may be NaN where it must not be used, e.g. GNSS at standstill).
   Every lag is summed over the same points of a: those where b is there at every lag;
2. at every grid lag L = k h, |L| <= max_lag_s, a straight line in t (mean and trend) is
   removed from a and from b_L(t) = x_b(t - L) over those points (w) and their normalised
   cross-correlation is taken (the partial correlation given [1, t]):

       r(L) = sum w a~ b~_L / sqrt(sum w a~^2 * sum w b~_L^2),   ~: the least-squares line removed

3. the sub-sample peak: a least-squares polynomial over the top of the peak (the lags within
   10 % of r's maximum, or 10x the curve's lag-to-lag noise, each side of the best lag k*; at
   least 2), degree 4 so that the skew and flattening of a wide top do not pull the vertex
   (a parabola through three points is the special case of a narrow top); offset = its vertex;
4. the 1-sigma of the offset is the sandwich (delta-method) formula of an M-estimator:

       sigma^2 = Var(S') / C''^2,   S' = d/dL sum a b_L (the score),  C'' its curvature at the peak

   C'' is the fitted polynomial's second derivative at the vertex / h^2 x norm (covariance units).
   S' = sum_i g_i with the antisymmetric per-sample score g_i = (a'_i u_i - a_i u'_i) / 2, u = b
   aligned at the estimate (interpolated at t - offset), ' the derivative the fit takes (the
   linear coefficient of the same quartic over the same half-width, a Savitzky-Golay filter).
   For the aligned signal itself g_i is exactly zero (s' s - s s'), so g carries only the noise's
   part and Var(S') is the estimator's own scatter. The samples of g are not independent
   (resampling, filtering, slow noise): Var(S') is estimated by batch means over n_b blocks of
   B grid points, B = max(n/16, 10x the lag where the autocorrelation of g falls below 0.05),
   Var(S') = n_b/(n_b - 1) sum_j (G_j - n_j g_bar)^2 with G_j the block sums; Var(S') =
   n^2 Var(g) / N_eff defines the effective number N_eff of independent samples this accounts
   for. tests/test_timealign.py checks over many noise realisations (white and coloured noise,
   different rates) that the spread of the error matches sigma within a factor 1.5. Below a
   peak correlation of 0.5 the curve has bumps of similar height and the linearisation behind
   sigma fails: such a match is refused (DataError).

:func:`combine_offsets` joins several estimates of one offset (inverse-variance mean, the
chi-square of the parts around it; when chi2/dof > 1 the sigma is inflated by sqrt(chi2/dof),
the Birge ratio). :func:`estimate_gnss_delay` estimates the GNSS output delay d (t_valid =
t_avail - d, eq. 3.42) from GNSS velocity vs the IMU.

Pure numpy/scipy (evade core); errors are :class:`evade.errors.DataError` saying what is missing.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Iterable, Sequence

import numpy as np

from evade.errors import DataError

MIN_OVERLAP_LAGS = 3.0        # the overlap must be at least this many max_lag_s
MIN_CORRELATION = 0.5         # below, the curve has bumps of similar height: no honest sigma
N_BLOCKS = 16                 # batch means: blocks of at least 1/16 of the samples
GAP_FACTOR = 2.5              # a gap of more than this many median sample intervals masks the grid


@dataclass(frozen=True)
class OffsetEstimate:
    """offset_s: add to the times of b to put b on a's clock; sigma_s its 1-sigma; quantity: what
    was correlated; n_samples: grid points used; correlation: the peak's normalised correlation;
    parts: the estimates :func:`combine_offsets` joined (empty for one); chi2_dof: their chi2/dof."""

    offset_s: float
    sigma_s: float
    quantity: str
    n_samples: int
    correlation: float
    parts: tuple["OffsetEstimate", ...] = ()
    chi2_dof: float | None = None

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["parts"] = [p.as_dict() for p in self.parts]
        if self.chi2_dof is None:
            del d["chi2_dof"]
        if not self.parts:
            del d["parts"]
        return d


# --------------------------------------------------------------------------------------------
# resampling
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Series:
    """A signal's finite samples, sorted, with the largest gap still interpolated over."""

    t: np.ndarray
    x: np.ndarray
    max_gap_s: float


def _series(t, x, what: str) -> _Series:
    t = np.asarray(t, np.float64).ravel()
    x = np.asarray(x, np.float64).ravel()
    if t.shape != x.shape:
        raise DataError(f"{what}: {t.size} times but {x.size} values")
    ok = np.isfinite(t)
    t, x = t[ok], x[ok]
    order = np.argsort(t, kind="stable")
    t, x = t[order], x[order]
    keep = np.concatenate([[True], np.diff(t) > 0]) if t.size else np.zeros(0, bool)
    t, x = t[keep], x[keep]
    fin = np.isfinite(x)
    if fin.sum() < 3:
        raise DataError(f"{what}: {int(fin.sum())} finite samples, at least 3 needed to align")
    dt = np.diff(t[fin])
    return _Series(t=t, x=x, max_gap_s=GAP_FACTOR * float(np.median(dt)))


def _resample(s: _Series, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cubic-spline interpolation of s onto grid, and the mask of grid points it covers: both
    neighbouring samples finite and at most max_gap_s apart. (Linear interpolation would bias
    the sub-sample peak: its error depends on where a grid point falls between two samples,
    which alternates from one lag to the next when the rates differ.)"""
    from scipy.interpolate import CubicSpline

    j = np.searchsorted(s.t, grid, side="right")
    inside = (j >= 1) & (j <= s.t.size - 1) | (grid == s.t[-1])
    j = np.clip(j, 1, s.t.size - 1)
    t0, t1, x0, x1 = s.t[j - 1], s.t[j], s.x[j - 1], s.x[j]
    valid = inside & (t1 - t0 <= s.max_gap_s) & np.isfinite(x0) & np.isfinite(x1)
    fin = np.isfinite(s.x)
    v = np.zeros(grid.size)
    if valid.any():
        v[valid] = CubicSpline(s.t[fin], s.x[fin])(grid[valid])
    return v, valid


def _line(t: np.ndarray, x: np.ndarray, w: np.ndarray) -> tuple[float, float, float]:
    """(t_mid, value at t_mid, slope) of the least-squares line through the masked samples."""
    tm = float(np.mean(t[w]))
    xm = float(np.mean(x[w]))
    dt = t[w] - tm
    den = float(np.sum(dt * dt))
    slope = float(np.sum(dt * (x[w] - xm)) / den) if den > 0 else 0.0
    return tm, xm, slope


def _detrended(t, x, w, line) -> np.ndarray:
    tm, xm, slope = line
    return np.where(w, x - xm - slope * (t - tm), 0.0)


# --------------------------------------------------------------------------------------------
# the correlation
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Curve:
    lags_s: np.ndarray           # ascending, step h
    r: np.ndarray                # normalised correlation (NaN where too little overlap)
    norm: np.ndarray             # sqrt(var_a var_b) of each lag (covariance units)
    n: np.ndarray                # grid points both cover, per lag


def masked_correlation(a: np.ndarray, wa: np.ndarray, b_ext: np.ndarray, wb: np.ndarray,
                       max_lag_n: int, h: float) -> _Curve:
    """Correlation of a (N points, mask wa) with each window b_ext[K-k : K-k+N] (the grid of b
    extended by K = max_lag_n points each side, mask wb), for lags k = -K..K, each over the points
    both masks cover and with a straight line in time removed from both there (the partial
    correlation given [1, t]); every sum over the window is one FFT correlation."""
    from scipy.signal import correlate

    tt = h * (np.arange(a.size) - 0.5 * (a.size - 1))           # a's grid time, centred [s]
    fa, fb = wa.astype(np.float64), wb.astype(np.float64)
    a0, b0 = np.where(wa, a, 0.0), np.where(wb, b_ext, 0.0)

    def xc(u, v):       # out[k + K] = sum_i u[i] v[i - k + K]
        return correlate(v, u, mode="valid", method="fft")[::-1]

    s_w = np.rint(xc(fa, fb))
    s_t, s_tt = xc(fa * tt, fb), xc(fa * tt * tt, fb)
    s_a, s_ta, s_aa = xc(a0, fb), xc(a0 * tt, fb), xc(a0 * a0, fb)
    s_b, s_tb, s_bb = xc(fa, b0), xc(fa * tt, b0), xc(fa, b0 * b0)
    s_ab = xc(a0, b0)
    with np.errstate(invalid="ignore", divide="ignore"):
        det = s_w * s_tt - s_t ** 2                               # of M = [[S_w, S_t], [S_t, S_tt]]

        def resid(sx, stx, sy, sty, sxy):                         # sum x y - [sx stx] M^-1 [sy sty]'
            return sxy - (sx * (s_tt * sy - s_t * sty) + stx * (s_w * sty - s_t * sy)) / det

        num = resid(s_a, s_ta, s_b, s_tb, s_ab)
        var_a = np.maximum(resid(s_a, s_ta, s_a, s_ta, s_aa), 0.0)
        var_b = np.maximum(resid(s_b, s_tb, s_b, s_tb, s_bb), 0.0)
        norm = np.sqrt(var_a * var_b)
        r = num / norm
    enough = (s_w >= 0.5 * s_w.max()) & (norm > 0) & (det > 0)
    r = np.where(enough, r, np.nan)
    lags = h * np.arange(-max_lag_n, max_lag_n + 1)
    return _Curve(lags_s=lags, r=r, norm=norm, n=s_w.astype(np.int64))


PEAK_TOP_DROP = 0.1           # the polynomial is fitted over the lags within 10 % of the peak value
PEAK_NOISE_FACTOR = 10.0        # ... or 10x the curve's lag-to-lag noise, whichever is larger


@dataclass(frozen=True)
class _Peak:
    vertex: float                # lag index of the vertex (fractional)
    curvature: float             # second derivative of r per lag step^2 (< 0)
    half_width: int              # lags each side used


def peak_vertex(y: np.ndarray) -> tuple[float, float]:
    """(vertex, second derivative at it) of the least-squares quartic through y at x = -m..m
    (x in steps, m >= 2): the root of its derivative next to the centre, by Newton from the
    parabola's vertex -c1 / (2 c2). The cubic and quartic terms take up the skew and flattening
    of a correlation peak over a wide top, which would pull a parabola's vertex."""
    m = (y.size - 1) // 2
    x = np.arange(-m, m + 1, dtype=np.float64)
    c4, c3, c2, c1, _ = np.polyfit(x, y, 4)
    if c2 >= 0:
        return 0.0, float(2.0 * c2)
    v = -c1 / (2.0 * c2)
    for _ in range(20):
        d1 = c1 + 2 * c2 * v + 3 * c3 * v * v + 4 * c4 * v ** 3
        d2 = 2 * c2 + 6 * c3 * v + 12 * c4 * v * v
        if d2 >= 0:
            break
        step = d1 / d2
        v -= step
        if abs(step) < 1e-9:
            break
    return float(v), float(2 * c2 + 6 * c3 * v + 12 * c4 * v * v)


def curve_noise(r: np.ndarray) -> float:
    """The lag-to-lag noise of a correlation curve: robust std of its second differences / sqrt(6)
    (the smooth peak of a band-limited signal has almost none)."""
    d2 = np.diff(r[np.isfinite(r)], 2)
    return float(1.4826 * np.median(np.abs(d2 - np.median(d2))) / np.sqrt(6.0)) if d2.size else 0.0


def top_parabola(r: np.ndarray, k: int, drop: float = PEAK_TOP_DROP) -> _Peak | None:
    """The least-squares parabola over the top of the peak at k: the symmetric window of lags
    up to where r first falls below r[k] - delta on either side, delta = max(drop x r[k],
    10 x the curve's lag-to-lag noise), re-centred once on its vertex. None when that top
    reaches the end of the lags or a lag without a value (a peak at the search edge)."""
    delta = max(drop * r[k], PEAK_NOISE_FACTOR * curve_noise(r))
    for attempt in range(2):
        below = ~(r >= r[k] - delta)                  # NaN counts as below
        left = np.flatnonzero(below[:k])
        right = np.flatnonzero(below[k + 1:])
        if left.size == 0 or right.size == 0:
            return None
        m = max(2, min(k - int(left[-1]), int(right[0]) + 1) - 1)
        if k - m - 1 < 0 or k + m + 1 >= r.size or not np.all(np.isfinite(r[k - m: k + m + 1])):
            return None
        v, c2 = peak_vertex(r[k - m: k + m + 1])
        shift = int(np.rint(v))
        if shift == 0 or attempt == 1 or abs(shift) > m:
            return _Peak(vertex=k + v, curvature=c2, half_width=m)
        k += shift
    return None


def slope_filter(x: np.ndarray, w: np.ndarray, m: int, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Derivative of x as the linear coefficient of the least-squares quartic over i-m..i+m
    (Savitzky-Golay, step h): the derivative :func:`peak_vertex` takes of the correlation curve;
    and the mask of points whose whole window is valid."""
    from scipy.signal import savgol_coeffs

    kern = savgol_coeffs(2 * m + 1, 4, deriv=1, delta=h, use="dot")
    d = np.correlate(np.where(w, x, 0.0), kern, mode="same")
    ok = np.convolve(w.astype(np.float64), np.ones(2 * m + 1), mode="same") > 2 * m + 0.5
    return np.where(ok, d, 0.0), ok


def _first_decorrelation_lag(g: np.ndarray, limit: int) -> int:
    """The first lag at which the autocorrelation of g falls below 0.05 (at most ``limit``)."""
    gc = g - g.mean()
    n = gc.size
    f = np.fft.rfft(gc, 2 * n)
    ac = np.fft.irfft(f * np.conj(f))[: min(limit, n - 1) + 1]
    if ac[0] <= 0:
        return 1
    below = np.flatnonzero(ac / ac[0] < 0.05)
    return int(below[0]) if below.size else limit


def score_variance(g: np.ndarray, ok: np.ndarray) -> float:
    """Var(sum g) over the points ``ok``, by batch means over blocks of B grid points (B = 10x
    g's decorrelation lag, >= 20, <= n/8), the blocks taken as independent."""
    n = g.size
    B = max(n // N_BLOCKS, 10 * _first_decorrelation_lag(np.where(ok, g, 0.0), max(1, n // 80)))
    B = min(B, max(1, n // 8))
    nb = n // B
    if nb < 2:
        return float(np.sum(np.where(ok, g, 0.0) ** 2))
    gs = np.where(ok, g, 0.0)[: nb * B].reshape(nb, B)
    cnt = ok[: nb * B].reshape(nb, B).sum(axis=1)
    G = gs.sum(axis=1)
    g_bar = G.sum() / max(cnt.sum(), 1)
    resid = G - cnt * g_bar
    var = nb / (nb - 1) * float(np.sum(resid ** 2))
    tail = np.where(ok, g, 0.0)[nb * B:]
    return var * (1.0 + tail.size / (nb * B))


def estimate_offset(t_a, x_a, t_b, x_b, *, max_lag_s: float, quantity: str = "",
                    rate_hz: float = 100.0, min_correlation: float = MIN_CORRELATION) -> OffsetEstimate:
    """The offset to add to b's times to put b on a's clock (x_b(t_b) = x_a(t_b + offset)), by
    normalised cross-correlation within +-max_lag_s on a grid at rate_hz (see the module
    docstring for the method and the sigma). NaN values are masked.

    Raises DataError when there is nothing to align: overlap shorter than 3 max_lag_s, a signal
    without variation, the correlation peak at the search edge, a peak below ``min_correlation``.
    """
    what = quantity or "signal"
    if not (max_lag_s > 0 and rate_hz > 0):
        raise DataError(f"{what}: max_lag_s ({max_lag_s}) and rate_hz ({rate_hz}) must be > 0")
    sa, sb = _series(t_a, x_a, f"{what} (a)"), _series(t_b, x_b, f"{what} (b)")
    h = 1.0 / rate_hz
    K = int(np.ceil(max_lag_s * rate_hz))
    lo, hi = max(sa.t[0], sb.t[0] + K * h), min(sa.t[-1], sb.t[-1] - K * h)
    need = MIN_OVERLAP_LAGS * max_lag_s
    if hi - lo < need:
        span = min(sa.t[-1], sb.t[-1]) - max(sa.t[0], sb.t[0])
        raise DataError(f"{what}: the two signals overlap {max(span, 0.0):.3f} s, at least "
                        f"{need + 2 * K * h:.3f} s needed ({MIN_OVERLAP_LAGS:g} x max_lag_s = {need:g} s "
                        f"plus the +-{max_lag_s:g} s search); record longer or reduce max_lag_s")
    grid = lo + h * np.arange(int(np.floor((hi - lo) / h)) + 1)
    a, wa = _resample(sa, grid)
    ext = grid[0] - K * h + h * np.arange(grid.size + 2 * K)
    b, wb = _resample(sb, ext)
    if wa.sum() * h < need or wb.sum() * h < need:
        side = "a" if wa.sum() * h < need else "b"
        raise DataError(f"{what}: signal {side} covers {min(wa.sum(), wb.sum()) * h:.3f} s of the overlap "
                        f"(gaps or NaN), at least {need:g} s ({MIN_OVERLAP_LAGS:g} x max_lag_s) needed")
    for side, t, v, w in (("a", grid, a, wa), ("b", ext, b, wb)):
        r_line = _detrended(t, v, w, _line(t, v, w))[w]
        if np.std(r_line) <= 1e-9 * max(1.0, float(np.max(np.abs(v[w])))):
            raise DataError(f"{what}: signal {side} has no variation over the overlap (constant after "
                            "removing its mean and trend): nothing to correlate")
    # every lag over the same points of a: those where b is there at every lag (a gap of b then
    # costs +-max_lag_s around it, but the sum does not gain or lose points with the lag, which
    # would tilt the curve)
    b_all = np.convolve(wb.astype(np.float64), np.ones(2 * K + 1), mode="valid") > 2 * K + 0.5
    wa = wa & b_all
    if wa.sum() * h < need:
        raise DataError(f"{what}: the two signals share {wa.sum() * h:.3f} s without gaps at every lag "
                        f"within +-{max_lag_s:g} s, at least {need:g} s ({MIN_OVERLAP_LAGS:g} x max_lag_s) needed")
    curve = masked_correlation(a, wa, b, wb, K, h)
    return _peak_estimate(curve, sb, grid, wa, a, h, what, quantity, min_correlation)


def _peak_estimate(curve: _Curve, sb: _Series, grid, wa, a, h: float,
                   what: str, quantity: str, min_correlation: float) -> OffsetEstimate:
    """Offset and sigma from the correlation curve (steps 3 and 4 of the module docstring)."""
    r = curve.r
    if not np.isfinite(r).any():
        raise DataError(f"{what}: no lag with enough common samples to correlate")
    k = int(np.nanargmax(r))
    r0 = float(r[k])
    peak = top_parabola(r, k)
    if r0 < min_correlation:
        raise DataError(f"{what}: correlation too weak (peak r = {r0:.2f} at {curve.lags_s[k]:+.3f} s, "
                        f"at least {min_correlation:g} needed): the signals do not share enough variation")
    if peak is None or k == 0 or k == r.size - 1:
        raise DataError(f"{what}: the correlation peak (r = {r0:.2f}) is at the search edge "
                        f"{curve.lags_s[k]:+.3f} s: the offset may be larger than max_lag_s = "
                        f"{curve.lags_s[-1]:g} s (widen it) or the signals do not match")
    if peak.curvature >= 0:
        raise DataError(f"{what}: the correlation has no peak at {curve.lags_s[k]:+.3f} s (flat)")
    offset = float(curve.lags_s[0] + peak.vertex * h)
    # step 4: the score of b aligned at the estimate, its variance by batch means
    u, wu = _resample(sb, grid - offset)
    w = wa & wu
    a_c = _detrended(grid, a, w, _line(grid, a, w))
    u_c = _detrended(grid, u, w, _line(grid, u, w))
    da, oka = slope_filter(a_c, w, peak.half_width, h)
    du, oku = slope_filter(u_c, w, peak.half_width, h)
    ok = oka & oku
    g = np.where(ok, 0.5 * (da * u_c - a_c * du), 0.0)
    c2 = peak.curvature / h ** 2 * float(curve.norm[k])
    sigma = float(np.sqrt(score_variance(g, ok)) / abs(c2))
    return OffsetEstimate(offset_s=offset, sigma_s=sigma, quantity=quantity, n_samples=int(curve.n[k]),
                          correlation=r0)


# --------------------------------------------------------------------------------------------
# several estimates of one offset
# --------------------------------------------------------------------------------------------
def combine_offsets(estimates: Iterable[OffsetEstimate]) -> OffsetEstimate:
    """Inverse-variance weighted mean of estimates of one offset, sigma = 1/sqrt(sum 1/sigma_i^2),
    inflated by sqrt(chi2/dof) when the parts scatter more than their sigmas allow
    (chi2 = sum ((o_i - mean)/sigma_i)^2, dof = n - 1; the Birge ratio)."""
    parts = tuple(estimates)
    if not parts:
        raise DataError("no offset estimate to combine (every quantity failed)")
    if len(parts) == 1:
        return parts[0]
    o = np.array([p.offset_s for p in parts])
    s = np.array([p.sigma_s for p in parts])
    if not (np.all(np.isfinite(s)) and np.all(s > 0)):
        raise DataError("offset estimates to combine need finite sigma_s > 0: "
                        + ", ".join(f"{p.quantity or '?'} {p.sigma_s}" for p in parts))
    wgt = 1.0 / s ** 2
    mean = float(np.sum(wgt * o) / np.sum(wgt))
    sigma = float(1.0 / np.sqrt(np.sum(wgt)))
    chi2_dof = float(np.sum(wgt * (o - mean) ** 2) / (len(parts) - 1))
    if chi2_dof > 1.0:
        sigma *= float(np.sqrt(chi2_dof))
    corr = float(np.sum(wgt * [p.correlation for p in parts]) / np.sum(wgt))
    return OffsetEstimate(offset_s=mean, sigma_s=sigma, quantity=" + ".join(p.quantity for p in parts),
                          n_samples=int(sum(p.n_samples for p in parts)), correlation=corr,
                          parts=parts, chi2_dof=chi2_dof)


# --------------------------------------------------------------------------------------------
# the GNSS output delay
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class GnssKinematics:
    """Accelerations from GNSS velocity at the solutions' arrival times (NaN where slower than
    the speed threshold): a_long = d|v|/dt, a_lat = |v| dchi/dt, course_rate = dchi/dt."""

    t_avail: np.ndarray
    a_long: np.ndarray
    a_lat: np.ndarray
    course_rate: np.ndarray
    interval_s: float            # median interval of the solutions


def gnss_kinematics(gnss, min_speed_mps: float) -> GnssKinematics:
    """Horizontal accelerations from the velocity's central differences (over the solutions'
    validity times: iTOW when the table has it, else t_avail), projected on the direction of
    travel: a_long = (v_n a_n + v_e a_e)/|v|, a_lat = (v_n a_e - v_e a_n)/|v| (positive to the
    right, chi clockwise from north), course rate a_lat/|v|."""
    for col in ("t_avail", "vel_n", "vel_e"):
        if col not in gnss:
            raise DataError(f"gnss table: column {col!r} missing, needed to estimate the GNSS delay")
    df = gnss.sort_values("t_avail", kind="stable")
    t_av = df["t_avail"].to_numpy(np.float64)
    vn, ve = df["vel_n"].to_numpy(np.float64), df["vel_e"].to_numpy(np.float64)
    tv = df["itow"].to_numpy(np.float64) if "itow" in df else t_av
    if not np.all(np.isfinite(tv)) or np.any(np.diff(tv) <= 0):
        tv = t_av
    if t_av.size < 3:
        raise DataError(f"gnss table: {t_av.size} solutions, at least 3 needed to estimate the GNSS delay")
    an, ae = _nonuniform_central(vn, tv), _nonuniform_central(ve, tv)
    v = np.hypot(vn, ve)
    moving = v > min_speed_mps
    with np.errstate(invalid="ignore", divide="ignore"):
        a_long = np.where(moving, (vn * an + ve * ae) / v, np.nan)
        a_lat = np.where(moving, (vn * ae - ve * an) / v, np.nan)
        course_rate = a_lat / v
    return GnssKinematics(t_avail=t_av, a_long=a_long, a_lat=a_lat, course_rate=course_rate,
                          interval_s=float(np.median(np.diff(tv))))


def _nonuniform_central(x: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(x[i+1] - x[i-1]) / (t[i+1] - t[i-1]); NaN at the ends and across gaps > 2.5 intervals."""
    d = np.full(x.size, np.nan)
    dt2 = t[2:] - t[:-2]
    step = float(np.median(np.diff(t)))
    ok = dt2 <= 2 * GAP_FACTOR * step
    d[1:-1] = np.where(ok, (x[2:] - x[:-2]) / np.where(ok, dt2, 1.0), np.nan)
    return d


def _boxcar_s(t: np.ndarray, x: np.ndarray, width_s: float) -> np.ndarray:
    """Centred moving average of x over width_s (the window a GNSS central difference averages
    its acceleration over, so both sides of the correlation see the same filter)."""
    dt = float(np.median(np.diff(t)))
    n = max(1, int(round(width_s / dt)))
    n += (n + 1) % 2                       # odd: centred
    if n == 1 or x.size < n:
        return x
    c = np.concatenate([[0.0], np.cumsum(x)])
    out = np.full(x.size, np.nan)
    m = n // 2
    out[m: x.size - m] = (c[n:] - c[:-n]) / n
    return out


G0_MPS2 = 9.80665             # standard gravity, for the small-angle gravity term of the IMU's f


@dataclass(frozen=True)
class ImuAtAntenna:
    """What the GNSS antenna's horizontal acceleration should be by the IMU, in the body's
    forward (a_x) and right (a_y) axes, and the IMU yaw rate w_z; times t of the IMU."""

    t: np.ndarray
    a_x: np.ndarray
    a_y: np.ndarray
    w_z: np.ndarray


def _tilt_from_rate(t: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Small-angle roll or pitch [rad] as the integral of its body rate, its straight line
    (a constant gyro bias and the unknown start angle) removed."""
    ang = np.concatenate([[0.0], np.cumsum(0.5 * (w[1:] + w[:-1]) * np.diff(t))])
    tc = t - t.mean()
    p = np.polyfit(tc, ang, 1)
    return ang - np.polyval(p, tc)


def imu_acceleration_at_antenna(imu, lever_arm_b_m: Sequence[float] = (0.0, 0.0, 0.0)) -> ImuAtAntenna:
    """The inertial acceleration of the antenna in the body frame from the IMU (FRD):
    a = f + g_b + wdot x r + w x (w x r), r the IMU -> antenna lever arm (mounting.r_imu_antenna_b_m);
    g_b = g (-theta, phi, 1) to first order, roll phi and pitch theta integrated from w_x, w_y
    (:func:`_tilt_from_rate`). The lever-arm term matters: the antenna sits ahead of and above the
    IMU, and wdot_z r_x - wdot_x r_z leads f_y by a quarter period (about -15 ms of apparent delay
    on the sample drives without it)."""
    for col in ("t", "f_x", "f_y", "w_x", "w_y", "w_z"):
        if col not in imu:
            raise DataError(f"imu table: column {col!r} missing, needed to estimate the GNSS delay")
    im = imu.sort_values("t", kind="stable")
    t = im["t"].to_numpy(np.float64)
    if t.size < 3 or not np.all(np.diff(t) > 0):
        raise DataError(f"imu table: {t.size} samples with increasing t, at least 3 needed")
    w = im[["w_x", "w_y", "w_z"]].to_numpy(np.float64)
    r = np.asarray(lever_arm_b_m, np.float64).reshape(3)
    wdot = np.gradient(w, t, axis=0)
    lever = np.cross(wdot, r) + np.cross(w, np.cross(w, r))
    roll, pitch = _tilt_from_rate(t, w[:, 0]), _tilt_from_rate(t, w[:, 1])
    a_x = im["f_x"].to_numpy(np.float64) - G0_MPS2 * pitch + lever[:, 0]
    a_y = im["f_y"].to_numpy(np.float64) + G0_MPS2 * roll + lever[:, 1]
    return ImuAtAntenna(t=t, a_x=a_x, a_y=a_y, w_z=w[:, 2])


@dataclass(frozen=True)
class DelayQuantity:
    """One pair for the GNSS delay: a GNSS kinematics field vs an IMU field; ``combined``: whether
    it enters the delay (else it is estimated and reported only)."""

    name: str
    gnss_field: str              # of GnssKinematics
    imu_field: str               # of ImuAtAntenna
    combined: bool = True


# FRD, so a_long ~ f_x, a_lat ~ f_y and the course rate ~ w_z, all with a plus sign (a right
# turn: chi grows, f_y > 0, w_z > 0). The course rate is the yaw rate plus the sideslip rate;
# in a manoeuvre the yaw rate leads the lateral acceleration (by 70..150 ms on the sample drives),
# so "course rate vs w_z" measures that lead as much as the delay: reported, not combined.
GNSS_DELAY_QUANTITIES = (DelayQuantity("d/dt ground speed vs f_x", "a_long", "a_x"),
                         DelayQuantity("speed x course rate vs f_y", "a_lat", "a_y"),
                         DelayQuantity("course rate vs w_z", "course_rate", "w_z", combined=False))
GNSS_DELAY_MIN_CORRELATION = 0.6


@dataclass(frozen=True)
class GnssDelayResult:
    """The combined estimate; the quantities estimated but not combined; per quantity that
    failed, why (quantity -> message)."""

    estimate: OffsetEstimate
    reported: tuple[OffsetEstimate, ...]
    skipped: dict[str, str]


def estimate_gnss_delay(gnss, imu, *, lever_arm_b_m: Sequence[float] = (0.0, 0.0, 0.0),
                        min_speed_mps: float = 3.0, max_delay_s: float = 1.0,
                        rate_hz: float = 100.0) -> OffsetEstimate:
    """The GNSS output delay d, t_valid = t_avail - d (3.42), from GNSS-derived accelerations at
    t_avail vs the IMU (FRD) while moving faster than ``min_speed_mps``: d/dt ground speed vs
    f_x and speed x course rate vs f_y (the IMU's f moved to the antenna by ``lever_arm_b_m``
    and cleared of gravity, :func:`imu_acceleration_at_antenna`), each by
    :func:`estimate_offset` (searched within +-max_delay_s), combined by
    :func:`combine_offsets` over those that correlate. Raises DataError naming why each
    quantity failed when none does. :func:`gnss_delay_details` also gives course rate vs w_z."""
    return gnss_delay_details(gnss, imu, lever_arm_b_m=lever_arm_b_m, min_speed_mps=min_speed_mps,
                              max_delay_s=max_delay_s, rate_hz=rate_hz).estimate


def gnss_delay_details(gnss, imu, *, lever_arm_b_m: Sequence[float] = (0.0, 0.0, 0.0),
                       min_speed_mps: float = 3.0, max_delay_s: float = 1.0, rate_hz: float = 100.0,
                       quantities: Sequence[DelayQuantity] = GNSS_DELAY_QUANTITIES,
                       min_correlation: float = GNSS_DELAY_MIN_CORRELATION) -> GnssDelayResult:
    """:func:`estimate_gnss_delay` with the reported parts and the reasons of those that failed."""
    kin = gnss_kinematics(gnss, min_speed_mps)
    ins = imu_acceleration_at_antenna(imu, lever_arm_b_m)
    found, reported, skipped = [], [], {}
    for q in quantities:
        x_imu = _boxcar_s(ins.t, getattr(ins, q.imu_field), 2.0 * kin.interval_s)
        try:
            # a = GNSS on its arrival clock: x(t_avail) = s(t_avail - d); b = IMU: x(t) = s(t), so
            # the offset that puts the IMU on the arrival clock (t_avail = t + offset) is d
            est = estimate_offset(kin.t_avail, getattr(kin, q.gnss_field), ins.t, x_imu,
                                  max_lag_s=max_delay_s, quantity=q.name, rate_hz=rate_hz,
                                  min_correlation=min_correlation)
        except DataError as exc:
            skipped[q.name] = str(exc)
            continue
        (found if q.combined else reported).append(est)
    if not found:
        why = "; ".join(f"{k}: {v}" for k, v in skipped.items())
        raise DataError(f"GNSS delay: no GNSS acceleration correlates with the IMU while moving faster "
                        f"than {min_speed_mps:g} m/s ({why})")
    return GnssDelayResult(estimate=combine_offsets(found), reported=tuple(reported), skipped=skipped)
