"""nav.gnss_pos_corr_time_s: the GNSS position error as a first-order Gauss-Markov process, its
white-noise equivalent R (evade.nav.filter.correlated_noise_factor), checked in closed form, by
Monte Carlo and on a generated drive whose receiver error is correlated."""

from __future__ import annotations

import math

import numpy as np
import pytest

from evade.geo import geodetic_add_ned
from evade.nav import run_nav
from evade.nav.filter import correlated_noise_factor
from evade.profile import defaults
from evade.runlog import RunLog


def _mean_variance_exact(sigma: float, rho: float, n: int) -> float:
    """Variance of the mean of n consecutive samples of a stationary AR(1) process (the sampled
    first-order Gauss-Markov process): sigma^2 / n [1 + 2 sum_k (1 - k/n) rho^k]."""
    k = np.arange(1, n)
    return sigma ** 2 / n * (1.0 + 2.0 * float(np.sum((1.0 - k / n) * rho ** k)))


def _gauss_markov(rng, sigma: float, rho: float, n: int, m: int) -> np.ndarray:
    """m stationary realisations (rows) of n samples, x_k+1 = rho x_k + sqrt(1 - rho^2) sigma w_k."""
    x = np.empty((m, n))
    x[:, 0] = rng.normal(0.0, sigma, m)
    q = sigma * math.sqrt(1.0 - rho * rho)
    for i in range(1, n):
        x[:, i] = rho * x[:, i - 1] + rng.normal(0.0, q, m)
    return x


def test_factor_is_the_limit_of_the_mean_variance_and_one_for_white_noise():
    dt, tau, sigma = 0.2, 120.0, 2.05
    rho = math.exp(-dt / tau)
    f = correlated_noise_factor(dt, tau)
    assert f ** 2 == pytest.approx((1 + rho) / (1 - rho))
    assert f ** 2 == pytest.approx(2 * tau / dt, rel=1e-5)          # interval << tau
    n = 200_000                                                        # 1e4 tau: the limit
    assert _mean_variance_exact(sigma, rho, n) == pytest.approx(f ** 2 * sigma ** 2 / n, rel=0.01)
    assert correlated_noise_factor(dt, 0.0) == 1.0                     # off: the thesis' white R
    assert correlated_noise_factor(math.inf, tau) == 1.0               # the first epoch
    assert correlated_noise_factor(1e4 * tau, tau) == pytest.approx(1.0)   # decorrelated samples


def test_monte_carlo_mean_of_a_gauss_markov_error_has_the_inflated_variance():
    """2000 realisations of 400 samples over 20 tau: the mean's variance is the closed form's,
    ~f^2 / n of sigma^2 and nowhere near the white sigma^2 / n."""
    rng = np.random.default_rng(11)
    dt, tau, sigma, n = 0.5, 10.0, 1.0, 400
    rho = math.exp(-dt / tau)
    x = _gauss_markov(rng, sigma, rho, n, 2000)
    var_mc = float(np.var(x.mean(axis=1)))
    exact = _mean_variance_exact(sigma, rho, n)
    assert var_mc == pytest.approx(exact, rel=0.1)                    # MC error ~ sqrt(2/2000) = 3 %
    f2 = correlated_noise_factor(dt, tau) ** 2
    assert exact == pytest.approx(f2 * sigma ** 2 / n, rel=0.1)       # the limit holds at n dt = 20 tau
    assert var_mc > 20.0 * sigma ** 2 / n                              # white noise would claim 1/40 of it


def _correlated_receiver(tables, sigma_m: float, tau_s: float, seed: int):
    g = tables["gnss"].copy()
    dt = float(np.median(np.diff(g["t_valid"].to_numpy())))
    err = _gauss_markov(np.random.default_rng(seed), sigma_m, math.exp(-dt / tau_s), len(g), 2)
    for i in range(len(g)):
        lat, lon, h = geodetic_add_ned(g.at[i, "lat"], g.at[i, "lon"], g.at[i, "height"],
                                       np.array([err[0, i], err[1, i], 0.0]))
        g.at[i, "lat"], g.at[i, "lon"], g.at[i, "height"] = lat, lon, h
    g["h_acc"] = sigma_m
    return {**tables, "gnss": g}


def test_a_correlated_receiver_error_keeps_the_position_sigma_honest():
    """A receiver whose 2-m error is correlated over 120 s, reporting hAcc = 2 m: treated as white,
    60 s of 5-Hz epochs shrink the filter's horizontal sigma far below the 2 m the position is
    really known to; with nav.gnss_pos_corr_time_s = 120 it stays near the receiver's sigma."""
    from tests.nav.conftest import Trajectory, make_drive

    tables, truth = make_drive(Trajectory(speed=15.0), duration=60.0, gnss_rate=5.0, seed=4,
                           imu_noise=(0.002, 0.0002), gnss_noise=(0.0, 0.05, 0.005))
    tables = _correlated_receiver(tables, 2.0, 120.0, seed=5)
    base = ["nav.gnss_noise=receiver", "nav.sigma_acc_noise=0.005", "nav.sigma_gyro_noise=0.0005",
            "nav.init_sigma_pos_m=[2.0, 2.0, 4.0]"]
    sig, err = {}, {}
    for tau in (0.0, 120.0):
        nav = run_nav(tables, defaults().with_set([*base, f"nav.gnss_pos_corr_time_s={tau}"]), RunLog())
        end, tr = nav.iloc[-1], truth.iloc[-1]
        sig[tau] = math.hypot(end["sigma_pos_n"], end["sigma_pos_e"]) / math.sqrt(2.0)
        err[tau] = math.hypot((end["lat"] - tr["lat"]) * 6378137.0,
                              (end["lon"] - tr["lon"]) * 6378137.0 * math.cos(tr["lat"])) / math.sqrt(2.0)
    assert err[0.0] == pytest.approx(err[120.0], abs=0.3)   # both sit on the receiver's slow error
    assert sig[0.0] < 0.4            # white: ~2 m / sqrt(300 epochs) and the INS (measured 0.15 m)
    assert 1.0 < sig[120.0] < 2.1    # correlated: 300 epochs hold the information of ~1-2 samples (1.8 m)
    assert err[0.0] > 5.0 * sig[0.0] and err[120.0] < 2.0 * sig[120.0]
