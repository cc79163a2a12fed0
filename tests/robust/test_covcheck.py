"""The covariance debug check (evade.covcheck, debug.check_covariance): it names the stage, the
time and the property that fails; it catches a covariance corrupted in the middle of a real
filter run (the navigation filter and the state estimator on a sample drive), and it passes on
the undamaged drive. The benchmark's faults with the check on: benchmarks/reliability.py
--check-covariance (docs/reliability.md)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from evade import covcheck
from evade.errors import CovarianceError, EvadeError
from evade.formats.drive import open_drive
from evade.nav.filter import NavigationFilter
from evade.nav.replay import _gnss_rows, _imu_arrays
from evade.runlog import RunLog

ROOT = Path(__file__).resolve().parents[2]
DRIVE = ROOT / "sample_logs" / "dlc_manual_1g.mcap"


def _spd(n: int = 5, seed: int = 0) -> np.ndarray:
    a = np.random.default_rng(seed).normal(size=(n, n))
    return a @ a.T + n * np.eye(n)


def test_first_failure_names_each_property_at_its_step():
    good = np.stack([_spd(seed=i) for i in range(6)])
    assert covcheck.first_failure(good) is None
    nan = good.copy()
    nan[4, 1, 2] = np.nan
    asym = good.copy()
    asym[2, 0, 3] += 1e-6 * np.sqrt(asym[2, 0, 0] * asym[2, 3, 3])
    indef = good.copy()
    indef[3, 1, 1] = -1.0
    f = covcheck.first_failure(nan)
    assert (f.index, f.what.split(" (")[0]) == (4, "not finite")
    f = covcheck.first_failure(asym)
    assert (f.index, f.what.split(" (")[0]) == (2, "not symmetric")
    f = covcheck.first_failure(indef)
    assert (f.index, f.what.split(" (")[0]) == (3, "not positive definite")
    both = asym.copy()
    both[1, 1, 1] = -1.0            # the earlier step is the one named
    assert covcheck.first_failure(both).index == 1


def test_symmetry_is_relative_to_the_coupled_sigmas():
    """An asymmetry of 1e-10 of sqrt(P_ii P_jj) passes, 1e-8 fails, whatever the scale of P."""
    for scale in (1e-14, 1.0, 1e8):
        P = _spd() * scale
        ok, bad = P.copy(), P.copy()
        ok[0, 1] += 1e-10 * np.sqrt(P[0, 0] * P[1, 1])
        bad[0, 1] += 1e-8 * np.sqrt(P[0, 0] * P[1, 1])
        assert covcheck.first_failure(ok) is None
        assert covcheck.first_failure(bad).what.startswith("not symmetric")


def test_check_stack_raises_an_evade_error_naming_stage_time_and_property():
    P = np.stack([_spd(), _spd()])
    P[1, 0, 0] = -5.0
    with pytest.raises(CovarianceError) as exc:
        covcheck.check_stack(P, np.array([1.0, 2.5]), "nav", "IMU propagation")
    msg = str(exc.value)
    assert isinstance(exc.value, EvadeError)
    assert "nav" in msg and "t = 2.500000 s" in msg and "IMU propagation" in msg and "not positive definite" in msg


@pytest.fixture(scope="module")
def drive():
    return open_drive(DRIVE)


def _checked(profile):
    return profile.overlay({"debug": {"check_covariance": True}}, "test")


def _initialised_filter(drive, profile):
    """A navigation filter fed the drive up to a second after its initialisation, and the rest."""
    log = RunLog()
    t, u = _imu_arrays(drive.tables["imu"], log)
    rows = _gnss_rows(drive.tables["gnss"], profile, log)
    nf = NavigationFilter(profile, log, sample_time_s=float(np.median(np.diff(t))))
    i = 0
    for row in rows:
        e = int(np.searchsorted(t, row["t_avail"], side="right"))
        nf.feed_imu(t[i:e], u[i:e])
        i = e
        nf.on_gnss(row)
        if nf.initialised:
            break
    assert nf.initialised
    e = int(np.searchsorted(t, t[i] + 1.0))
    nf.feed_imu(t[i:e], u[i:e])
    return nf, t[e:], u[e:]


@pytest.mark.parametrize("corrupt, what", [
    (lambda P: P.__setitem__((3, 3), -1.0), "not positive definite"),
    (lambda P: P.__setitem__((2, 2), np.nan), "not finite"),
])
def test_the_navigation_filter_stops_at_a_corrupted_covariance(drive, corrupt, what):
    """(An asymmetric P is not among the cases: the propagation symmetrises P before it is stored,
    so only a kernel that stopped doing that would leave one, which the unit tests above cover.)"""
    nf, t, u = _initialised_filter(drive, _checked(drive.profile))
    nf.feed_imu(t[:10], u[:10])          # the undamaged filter passes
    corrupt(nf.sol.P)
    with pytest.raises(CovarianceError) as exc:
        nf.feed_imu(t[10:20], u[10:20])
    msg = str(exc.value)
    assert msg.startswith("nav: covariance after the IMU propagation") and what in msg
    assert f"t = {t[10]:.6f} s" in msg     # the first step after the corruption


def test_without_the_check_a_corrupted_covariance_goes_unnoticed(drive):
    nf, t, u = _initialised_filter(drive, drive.profile)
    nf.sol.P[3, 3] = -1.0
    nf.feed_imu(t[:10], u[:10])          # no error: the check is off by default


def test_the_state_estimator_stops_at_a_corrupted_covariance(drive):
    from evade import pipeline
    from evade.vse.run import StreamingVSE

    profile = _checked(drive.profile)
    res = pipeline.replay(drive.tables, drive.truth, profile, RunLog(), stages=("nav", "vse"))
    assert res.vse is not None and res.vse["active"].any()       # the check passes on the drive
    nav, veh = res.nav_for_chain, drive.tables["vehicle"]
    t_active = res.vse["t"][res.vse["active"]].to_numpy()
    t_mid = float(t_active[len(t_active) // 2])
    sv = StreamingVSE(profile)
    sv.feed(nav[nav["t"] < t_mid], veh[veh["t"] < t_mid + 0.1])
    p = sv._est.state.arrays.p
    p[0, 1] += 1e-3 * np.sqrt(p[0, 0] * p[1, 1])
    with pytest.raises(CovarianceError) as exc:
        sv.feed(nav[nav["t"] >= t_mid], veh[veh["t"] >= t_mid + 0.1])
        sv.finish()
    assert str(exc.value).startswith("vse: covariance after the time update (prior)")
    assert "not symmetric" in str(exc.value)
