"""evade.timealign: clock offsets by cross-correlation (sign, sub-sample accuracy, an honest
sigma over many noise realisations, the errors), their combination, and the GNSS output delay
from GNSS velocity vs the IMU (synthetic drives with known delay and signs, and the simulated
sample drives against their true t_avail - t_valid)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from evade.errors import DataError
from evade.timealign import (OffsetEstimate, combine_offsets, estimate_gnss_delay, estimate_offset,
                             gnss_delay_details, imu_acceleration_at_antenna)

REPO = Path(__file__).resolve().parents[1]
SAMPLE_DRIVES = sorted((REPO / "sample_logs").glob("*.mcap"))


def band_limited(rng, duration_s: float, corner_hz: float = 0.5, rate_hz: float = 1000.0):
    """A smooth random signal: white noise low-passed (4th-order Butterworth), unit std, as a
    function of time (linear interpolation on a fine grid)."""
    from scipy.signal import butter, sosfiltfilt

    t = np.arange(0.0, duration_s, 1.0 / rate_hz)
    sos = butter(4, corner_hz, fs=rate_hz, output="sos")
    x = sosfiltfilt(sos, rng.standard_normal(t.size))
    x /= x.std()
    return lambda tt: np.interp(tt, t, x)


# ------------------------------------------------------------------------------ estimate_offset
@pytest.mark.parametrize("offset", [0.137, -0.137, 0.0042])
def test_offset_sign_and_value(offset):
    """x_b(t_b) = s(t_b + offset): the estimate is +offset (add it to b's times to get a's)."""
    s = band_limited(np.random.default_rng(1), 60.0)
    t_a = np.arange(5.0, 55.0, 0.01)
    t_b = np.arange(5.0, 55.0, 0.02) + 0.003          # another rate and phase
    est = estimate_offset(t_a, s(t_a), t_b, s(t_b + offset), max_lag_s=0.5, quantity="x")
    assert est.offset_s == pytest.approx(offset, abs=1e-3)
    assert est.correlation > 0.999
    assert est.quantity == "x" and est.n_samples > 4000
    # b's times plus the offset are a's clock: shifting b's times removes the offset
    est0 = estimate_offset(t_a, s(t_a), t_b + offset, s(t_b + offset), max_lag_s=0.5)
    assert est0.offset_s == pytest.approx(0.0, abs=1e-3)


@pytest.mark.parametrize("rate_b_hz, noise_a, noise_b", [(100.0, 0.3, 0.3), (10.0, 0.1, 0.5), (50.0, 0.05, 1.0)])
def test_sigma_is_honest(rate_b_hz, noise_a, noise_b):
    """Over many noise realisations the spread of the error matches the reported sigma within a
    factor 1.5, and the mean error is within 3 standard errors of zero."""
    rng = np.random.default_rng(7)
    s = band_limited(rng, 50.0, corner_hz=1.0)
    t_a = np.arange(2.0, 48.0, 0.01)
    t_b = np.arange(2.0, 48.0, 1.0 / rate_b_hz)
    true = 0.083
    errs, sigmas = [], []
    for _ in range(150):
        xa = s(t_a) + noise_a * rng.standard_normal(t_a.size)
        xb = s(t_b + true) + noise_b * rng.standard_normal(t_b.size)
        e = estimate_offset(t_a, xa, t_b, xb, max_lag_s=0.5)
        errs.append(e.offset_s - true)
        sigmas.append(e.sigma_s)
    errs, sigmas = np.array(errs), np.array(sigmas)
    ratio = errs.std() / np.sqrt(np.mean(sigmas ** 2))
    assert 1 / 1.5 < ratio < 1.5, (ratio, errs.std(), sigmas.mean())
    assert abs(errs.mean()) < 3 * errs.std() / np.sqrt(errs.size) + 5e-4


def test_sigma_is_honest_with_coloured_noise():
    """Noise correlated over 0.3 s (Gauss-Markov): the batch means see it, sigma stays honest."""
    rng = np.random.default_rng(11)
    s = band_limited(rng, 80.0, corner_hz=0.7)
    t = np.arange(2.0, 78.0, 0.01)
    phi = np.exp(-0.01 / 0.3)
    errs, sigmas = [], []
    for _ in range(120):
        e_w = rng.standard_normal(t.size) * np.sqrt(1 - phi ** 2) * 0.4
        n = np.zeros(t.size)
        for i in range(1, t.size):
            n[i] = phi * n[i - 1] + e_w[i]
        e = estimate_offset(t, s(t) + 0.1 * rng.standard_normal(t.size), t, s(t - 0.2) + n, max_lag_s=1.0)
        errs.append(e.offset_s + 0.2)
        sigmas.append(e.sigma_s)
    ratio = np.std(errs) / np.sqrt(np.mean(np.square(sigmas)))
    assert 1 / 1.5 < ratio < 1.5, ratio


def test_nan_samples_are_masked():
    """NaN values (a signal that must not be used there) do not bias the estimate."""
    s = band_limited(np.random.default_rng(3), 60.0)
    t = np.arange(1.0, 59.0, 0.01)
    xb = s(t + 0.05)
    xb[(t > 20) & (t < 30)] = np.nan
    est = estimate_offset(t, s(t), t, xb, max_lag_s=0.5)
    assert est.offset_s == pytest.approx(0.05, abs=1e-3)
    assert est.n_samples < 0.9 * t.size


def test_errors_say_what_is_missing():
    rng = np.random.default_rng(5)
    s = band_limited(rng, 60.0)
    t = np.arange(0.0, 60.0, 0.01)
    with pytest.raises(DataError, match="overlap"):            # shorter than 3 max_lag_s
        estimate_offset(t[:300], s(t[:300]), t[:300], s(t[:300]), max_lag_s=2.0, quantity="yaw rate")
    with pytest.raises(DataError, match="overlap 0.000 s"):     # no common time at all
        estimate_offset(t, s(t), t + 100.0, s(t), max_lag_s=1.0)
    with pytest.raises(DataError, match="no variation"):
        estimate_offset(t, s(t), t, 3.0 + 0.2 * t, max_lag_s=1.0)   # a line only
    with pytest.raises(DataError, match="search edge"):         # the offset is larger than the search
        estimate_offset(t, s(t), t, s(t + 0.8), max_lag_s=0.3)
    with pytest.raises(DataError, match="too weak"):            # independent signals
        estimate_offset(t, rng.standard_normal(t.size), t, rng.standard_normal(t.size), max_lag_s=0.5)
    with pytest.raises(DataError, match="at least 3"):
        estimate_offset([0.0, 1.0], [1.0, 2.0], t, s(t), max_lag_s=0.5)


# ------------------------------------------------------------------------------ combine_offsets
def test_combine_consistent_is_inverse_variance_mean():
    a = OffsetEstimate(0.100, 0.010, "p", 100, 0.9)
    b = OffsetEstimate(0.106, 0.020, "q", 200, 0.8)
    c = combine_offsets([a, b])
    w = np.array([1 / 0.01 ** 2, 1 / 0.02 ** 2])
    assert c.offset_s == pytest.approx((w @ [0.100, 0.106]) / w.sum())
    chi2 = float(w @ (np.array([0.100, 0.106]) - c.offset_s) ** 2)
    assert chi2 < 1 and c.chi2_dof == pytest.approx(chi2)
    assert c.sigma_s == pytest.approx(1 / np.sqrt(w.sum()))           # not inflated
    assert c.quantity == "p + q" and c.n_samples == 300 and c.parts == (a, b)
    assert combine_offsets([a]) is a
    d = c.as_dict()
    assert d["offset_s"] == c.offset_s and [p["quantity"] for p in d["parts"]] == ["p", "q"]


def test_combine_inconsistent_inflates_sigma():
    parts = [OffsetEstimate(0.10, 0.01, "p", 1, 1.0), OffsetEstimate(0.20, 0.01, "q", 1, 1.0)]
    c = combine_offsets(parts)
    assert c.offset_s == pytest.approx(0.15)
    assert c.chi2_dof == pytest.approx(50.0)                            # (0.05/0.01)^2 * 2 / 1
    assert c.sigma_s == pytest.approx(0.01 / np.sqrt(2) * np.sqrt(50.0))
    with pytest.raises(DataError, match="no offset estimate"):
        combine_offsets([])


# ------------------------------------------------------------------------------ the GNSS delay
def slalom_drive(delay_s: float, *, seed: int = 0, flip_y: bool = False, lever_b_m=(0.0, 0.0, 0.0),
                 duration_s: float = 40.0):
    """A planar drive: speed 15 m/s with +-2 m/s swells, course weaving right and left; IMU (FRD)
    at 100 Hz at the rear of the antenna (lever arm IMU -> antenna ``lever_b_m``), GNSS velocity
    at 5 Hz of the antenna valid at t_valid, arriving at t_avail = t_valid + delay (+- 10 ms)."""
    rng = np.random.default_rng(seed)
    tt = np.arange(0.0, duration_s, 0.001)
    speed = 15.0 + 2.0 * np.sin(2 * np.pi * 0.11 * tt) + 1.0 * np.sin(2 * np.pi * 0.37 * tt)
    chi = 0.25 * np.sin(2 * np.pi * 0.3 * tt) + 0.1 * np.sin(2 * np.pi * 0.53 * tt + 1.0)
    chi_rate = np.gradient(chi, tt)
    a_long = np.gradient(speed, tt)
    a_lat = speed * chi_rate                    # to the right when chi grows (clockwise from north)
    r = np.asarray(lever_b_m, float)
    # yaw = course (no sideslip): the antenna's velocity adds w_z x r in the body's lateral axis
    v_ant_lat = chi_rate * r[0]
    v_ant_long = -chi_rate * r[1]
    vn = (speed + v_ant_long) * np.cos(chi) - v_ant_lat * np.sin(chi)
    ve = (speed + v_ant_long) * np.sin(chi) + v_ant_lat * np.cos(chi)
    t_imu = np.arange(0.5, duration_s - 0.5, 0.01)
    f_y = np.interp(t_imu, tt, a_lat) * (-1.0 if flip_y else 1.0)
    imu = pd.DataFrame({"t": t_imu, "f_x": np.interp(t_imu, tt, a_long) + 0.05 * rng.standard_normal(t_imu.size),
                        "f_y": f_y + 0.05 * rng.standard_normal(t_imu.size),
                        "f_z": -9.81, "w_x": 0.0, "w_y": 0.0,
                        "w_z": np.interp(t_imu, tt, chi_rate) + 0.002 * rng.standard_normal(t_imu.size)})
    t_valid = np.arange(1.0, duration_s - 1.0, 0.2)
    t_avail = t_valid + delay_s + rng.uniform(-0.01, 0.01, t_valid.size)
    gnss = pd.DataFrame({"t_avail": t_avail, "itow": 300000.0 + t_valid,
                         "vel_n": np.interp(t_valid, tt, vn) + 0.03 * rng.standard_normal(t_valid.size),
                         "vel_e": np.interp(t_valid, tt, ve) + 0.03 * rng.standard_normal(t_valid.size)})
    return gnss, imu


@pytest.mark.parametrize("delay", [0.18, 0.05, 0.35])
def test_gnss_delay_synthetic(delay):
    gnss, imu = slalom_drive(delay)
    est = estimate_gnss_delay(gnss, imu)
    assert est.offset_s == pytest.approx(delay, abs=5e-3)
    assert 0 < est.sigma_s < 0.01
    assert {p.quantity for p in est.parts} == {"d/dt ground speed vs f_x", "speed x course rate vs f_y"}
    for p in est.parts:           # each part on its own, FRD signs: a positive correlation
        assert p.correlation > 0.9 and p.offset_s == pytest.approx(delay, abs=3 * p.sigma_s + 3e-3)
    det = gnss_delay_details(gnss, imu)
    (wz,) = det.reported          # no sideslip here: the course rate is the yaw rate
    assert wz.quantity == "course rate vs w_z" and wz.offset_s == pytest.approx(delay, abs=5e-3)


def test_gnss_delay_frd_sign():
    """f_y with the wrong sign (positive left, FLU) does not correlate: only f_x is left."""
    gnss, imu = slalom_drive(0.18, flip_y=True)
    det = gnss_delay_details(gnss, imu)
    assert "speed x course rate vs f_y" in det.skipped
    assert det.estimate.quantity == "d/dt ground speed vs f_x"


def test_gnss_delay_lever_arm():
    """The antenna 1.5 m ahead of the IMU: its lateral acceleration leads f_y by wdot_z r_x;
    with the lever arm given, the estimate is right again."""
    gnss, imu = slalom_drive(0.18, lever_b_m=(1.5, 0.0, 0.0))
    with_arm = gnss_delay_details(gnss, imu, lever_arm_b_m=(1.5, 0.0, 0.0)).estimate
    without = next(p for p in gnss_delay_details(gnss, imu).estimate.parts
                   if p.quantity == "speed x course rate vs f_y")
    assert with_arm.offset_s == pytest.approx(0.18, abs=5e-3)
    assert abs(without.offset_s - 0.18) > 3 * without.sigma_s + 5e-3
    # the correction itself: a_y = f_y + wdot_z r_x for a pure yaw oscillation
    t = np.arange(0, 10, 0.01)
    w_z = 0.3 * np.sin(2 * np.pi * 0.5 * t)
    imu0 = pd.DataFrame({"t": t, "f_x": 0.0, "f_y": 0.0, "w_x": 0.0, "w_y": 0.0, "w_z": w_z})
    at = imu_acceleration_at_antenna(imu0, (2.0, 0.0, 0.0))
    np.testing.assert_allclose(at.a_y[5:-5], 2.0 * np.gradient(w_z, t)[5:-5], atol=1e-3)
    np.testing.assert_allclose(at.a_x, -2.0 * w_z ** 2, atol=1e-12)       # centripetal, toward the IMU


def test_gnss_delay_standstill_is_a_data_error():
    gnss, imu = slalom_drive(0.18)
    gnss["vel_n"] *= 0.01
    gnss["vel_e"] *= 0.01
    with pytest.raises(DataError, match="faster than 3 m/s"):
        estimate_gnss_delay(gnss, imu)


@pytest.mark.parametrize("path", SAMPLE_DRIVES, ids=lambda p: p.stem)
def test_gnss_delay_of_the_sample_drives(path):
    """Each simulated sample drive: the delay estimated from its gnss table's t_avail and its
    imu table matches the true mean t_avail - t_valid (from the time pulse) within 20 ms."""
    from evade.formats.drive import open_drive

    d = open_drive(path)
    gnss, imu = d.tables["gnss"], d.tables["imu"]
    true = float(np.mean(gnss["t_avail"] - gnss["t_valid"]))
    assert 0.17 < true < 0.20
    est = estimate_gnss_delay(gnss[["t_avail", "itow", "vel_n", "vel_e"]], imu,
                              lever_arm_b_m=d.profile["mounting"]["r_imu_antenna_b_m"])
    assert est.offset_s == pytest.approx(true, abs=0.020)
    assert est.sigma_s < 0.02
    assert abs(est.offset_s - true) < 4 * est.sigma_s + 2e-3
