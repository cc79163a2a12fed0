"""RTS smoother over the error-state filter (evade.nav.smoother).

Linear-Gaussian toy case: the RTS pass over a closed-loop (error fed back) Kalman filter equals
the batch least-squares / information-form solution of all measurements at once. Nonlinear case:
the history inversion (error_between) undoes correct_state, and the recomputed propagation
reproduces the filter's own covariances.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from evade.errors import ConfigError
from evade.geo import radii_of_curvature
from evade.nav import run_nav, truth_at_imu
from evade.nav.replay import run_nav_solutions
from evade.nav.eskf import correct_state
from evade.nav.smoother import error_between, rts_backward
from evade.runlog import RunLog


def _toy(seed=0, N=60):
    rng = np.random.default_rng(seed)
    dt = 0.1
    A = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 0.98]])
    Q = np.diag([1e-4, 4e-4, 2.5e-3])
    H = np.array([[1.0, 0.0, 0.0]])
    R = np.array([[0.3**2]])
    m0, P0 = np.array([0.0, 1.0, 0.0]), np.diag([1.0, 0.5, 0.2])
    x = rng.multivariate_normal(m0, P0)
    xs, ys, has = [], [], []
    for k in range(N):
        if k:
            x = A @ x + rng.multivariate_normal(np.zeros(3), Q)
        xs.append(x)
        has.append(k % 3 != 1)                 # some steps without a measurement
        ys.append(H @ x + rng.normal(0.0, 0.3, 1))
    return A, Q, H, R, m0, P0, np.array(xs), np.array(ys), np.array(has)


def _closed_loop_kf(A, Q, H, R, m0, P0, ys, has):
    """Filter in the closed-loop error form: nominal x^+, correction dx (x^+ = x^- - dx)."""
    N, n = len(ys), len(m0)
    xp, Pp, Pm, Phi, dx = (np.zeros((N, n)), np.zeros((N, n, n)), np.zeros((N, n, n)),
                           np.zeros((N, n, n)), np.zeros((N, n)))
    x, P = m0.copy(), P0.copy()
    for k in range(N):
        if k:
            x, P = A @ x, A @ P @ A.T + Q
            Pm[k], Phi[k] = P, A
        if has[k]:
            S = H @ P @ H.T + R
            K = P @ H.T @ np.linalg.inv(S)
            d = K @ (H @ x - ys[k])          # residual predicted - measured: the estimated error
            ikh = np.eye(n) - K @ H
            P = ikh @ P @ ikh.T + K @ R @ K.T
            x = x - d
            dx[k] = d
        xp[k], Pp[k] = x, P
    return xp, Pp, Pm, Phi, dx


def _batch_information_form(A, Q, H, R, m0, P0, ys, has):
    """argmin |x0 - m0|^2_P0^-1 + sum |x_k - A x_(k-1)|^2_Q^-1 + sum |y_k - H x_k|^2_R^-1 over the
    whole trajectory, solved as one linear system; its inverse is the joint covariance."""
    N, n = len(ys), len(m0)
    Lam = np.zeros((N * n, N * n))
    eta = np.zeros(N * n)
    Qi, Ri, P0i = np.linalg.inv(Q), np.linalg.inv(R), np.linalg.inv(P0)
    Lam[:n, :n] += P0i
    eta[:n] += P0i @ m0
    for k in range(1, N):
        a, b = slice((k - 1) * n, k * n), slice(k * n, (k + 1) * n)
        Lam[a, a] += A.T @ Qi @ A
        Lam[a, b] -= A.T @ Qi
        Lam[b, a] -= Qi @ A
        Lam[b, b] += Qi
    for k in range(N):
        if has[k]:
            b = slice(k * n, (k + 1) * n)
            Lam[b, b] += H.T @ Ri @ H
            eta[b] += H.T @ Ri @ ys[k]
    cov = np.linalg.inv(Lam)
    return (cov @ eta).reshape(N, n), np.array([cov[k * n:(k + 1) * n, k * n:(k + 1) * n] for k in range(N)])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rts_equals_batch_least_squares_on_a_linear_gaussian_toy(seed):
    A, Q, H, R, m0, P0, xs, ys, has = _toy(seed)
    xp, Pp, Pm, Phi, dx = _closed_loop_kf(A, Q, H, R, m0, P0, ys, has)
    e, Ps = rts_backward(Pp, Pm, Phi, dx)
    x_smooth = xp - e                          # estimate = truth + error: remove the smoothed error
    x_batch, P_batch = _batch_information_form(A, Q, H, R, m0, P0, ys, has)
    np.testing.assert_allclose(x_smooth, x_batch, rtol=0, atol=1e-9)
    np.testing.assert_allclose(Ps, P_batch, rtol=1e-8, atol=1e-12)
    # the last sample is the filter's; earlier ones are better than the filter's
    np.testing.assert_allclose(x_smooth[-1], xp[-1], atol=1e-12)
    assert np.all(np.trace(Ps, axis1=1, axis2=2) <= np.trace(Pp, axis1=1, axis2=2) + 1e-12)
    assert np.mean(np.sum((x_smooth - xs) ** 2, 1)) < np.mean(np.sum((xp - xs) ** 2, 1))


def test_error_between_inverts_the_correction():
    rng = np.random.default_rng(4)
    x = np.zeros(16)
    x[0:3] = 0.88, 0.11, 210.0
    x[3:6] = 15.0, -3.0, 0.2
    q = rng.normal(size=4)
    x[6:10] = q / np.linalg.norm(q)
    x[10:16] = rng.normal(0, 0.01, 6)
    for _ in range(5):
        dx = np.concatenate([rng.normal(0, 0.5, 3), rng.normal(0, 0.1, 3), rng.normal(0, 0.01, 3),
                             rng.normal(0, 0.01, 6)])
        np.testing.assert_allclose(error_between(x, correct_state(x, dx)), dx, rtol=1e-6, atol=1e-9)


# ---------------------------------------------------------------- on a simulated drive

sim = pytest.importorskip("evade.sim")
SCENARIO = Path(__file__).resolve().parents[2] / "sample_logs" / "scenarios" / "dlc_manual_1g.toml"


@pytest.fixture(scope="module")
def smoothed_drive():
    from evade.sim.sensors import canonical_tables

    scen = sim.load_scenario(SCENARIO.read_text(), source=str(SCENARIO))
    out = sim.simulate(scen, seed=3)
    tables = canonical_tables(out.streams)
    runs = {}
    # the smoother over the thesis' GNSS/INS filter: with the vehicle-motion aids (the default since
    # issue 16) the causal yaw in the manoeuvre is already as good as the smoothed one on this seed
    # (0.059 vs 0.065 deg RMS); tests/nav/test_aid_filter.py runs the smoother over the aids
    gnss_ins = ["nav.wheel_aiding=false", "nav.nhc_aiding=false"]
    for name in ("none", "rts"):
        log = RunLog()
        prof = scen.profile.with_set([f"nav.smoother={name}", *gnss_ins])
        runs[name] = (run_nav(tables, prof, log), log)
    # the override a caller that needs the causal solution passes (e.g. the MPC replay)
    runs["override"] = (run_nav(tables, scen.profile.with_set(["nav.smoother=rts", *gnss_ins]), RunLog(),
                                smoother="none"), None)
    with pytest.raises(ConfigError, match="nav.smoother"):
        run_nav(tables, scen.profile, RunLog(), smoother="rtss")
    return runs, out.truth, scen.profile


def _errors(nav, truth, profile):
    """Errors against the truth at the IMU: NED position [m], velocity [m/s], attitude rotation
    vector [rad] (estimate relative to truth), rows after the initialisation."""
    ti = truth_at_imu(truth, profile).set_index("t").reindex(nav["t"], method="nearest").reset_index()
    sel = (nav["mode"] != "init").to_numpy()
    lat, lon, h = (nav[c].to_numpy()[sel] for c in ("lat", "lon", "height"))
    r_n, r_e = radii_of_curvature(lat)
    ep = np.column_stack([(lat - ti["lat"].to_numpy()[sel]) * (r_n + h),
                          (lon - ti["lon"].to_numpy()[sel]) * (r_e + h) * np.cos(lat),
                          -(h - ti["height"].to_numpy()[sel])])
    ev = nav[["vel_n", "vel_e", "vel_d"]].to_numpy()[sel] - ti[["vel_n", "vel_e", "vel_d"]].to_numpy()[sel]
    rn = Rotation.from_euler("ZYX", nav[["yaw", "pitch", "roll"]].to_numpy()[sel]).as_matrix()
    rt = Rotation.from_euler("ZYX", ti[["yaw", "pitch", "roll"]].to_numpy()[sel]).as_matrix()
    ea = Rotation.from_matrix(rn @ np.transpose(rt, (0, 2, 1))).as_rotvec()
    man = nav["maneuver_active"].to_numpy()[sel]
    sig = nav[[f"sigma_{c}" for c in ("vel_n", "vel_e", "vel_d", "roll", "pitch", "yaw")]].to_numpy()[sel]
    return ep, ev, ea, man, sig


def test_rts_on_a_simulated_drive_beats_the_causal_filter_and_stays_consistent(smoothed_drive):
    runs, truth, profile = smoothed_drive
    (causal, _), (smooth, log) = runs["none"], runs["rts"]
    pd.testing.assert_frame_equal(runs["override"][0], causal)
    msgs = [e.message for e in log.events if e.key == "smoother"]
    assert len(msgs) == 1 and "smoothed" in msgs[0] and "mismatch 0.0e+00" in msgs[0], msgs
    assert log.counters["nav.smoothed_samples"] > 1000
    # the causal columns that do not depend on the state estimate stay as they were
    for c in ("t", "mode", "gnss_update", "innov_pos_n", "nis"):
        pd.testing.assert_series_equal(causal[c], smooth[c])
    ec, es = _errors(causal, truth, profile), _errors(smooth, truth, profile)
    rms = lambda a: float(np.sqrt(np.mean(np.sum(a ** 2, axis=1))))  # noqa: E731
    man = ec[3]
    # velocity and yaw (observable through GNSS velocity and course; roll and pitch are barely
    # observable on this drive: sigma ~0.5 deg, and smoothing moves them only within it)
    for name, a, b in (("velocity", es[1], ec[1]), ("yaw", es[2][:, 2:], ec[2][:, 2:])):
        assert rms(a) < 0.8 * rms(b), (name, rms(a), rms(b))
        assert rms(a[man]) < 0.8 * rms(b[man]), (name, rms(a[man]), rms(b[man]))
    # the smoothed horizontal position is smoother: its largest 10 ms step is smaller
    step = lambda e: float(np.hypot(*np.diff(e[man][:, :2], axis=0).T).max())  # noqa: E731
    assert step(es[0]) < step(ec[0])
    # smoothed sigmas are no larger than the causal ones, and the last sample is the filter's
    sc = causal[[c for c in causal if c.startswith("sigma_")]].to_numpy()
    ss = smooth[[c for c in smooth if c.startswith("sigma_")]].to_numpy()
    ok = np.isfinite(sc[:, 0])
    assert np.all(ss[ok] <= sc[ok] * (1 + 1e-9) + 1e-15)
    np.testing.assert_allclose(ss[-1], sc[-1], rtol=1e-9)
    # NEES of velocity and attitude (6 dof) against the smoothed sigmas: in its 95 % band on average
    from scipy.stats import chi2
    nees = float(((np.column_stack([es[1], es[2]]) / es[4]) ** 2).sum(axis=1)[man].mean())
    assert chi2.ppf(0.025, 6) < nees < chi2.ppf(0.975, 6), nees


@pytest.mark.parametrize("delay_mode", ["approx", "ignore"])
def test_rts_history_is_an_exact_replay_in_every_delay_mode(delay_mode):
    from evade.sim.sensors import canonical_tables

    scen = sim.load_scenario(SCENARIO.read_text(), source=str(SCENARIO), overrides={"sim.duration_s": 16.0})
    tables = canonical_tables(sim.simulate(scen, seed=2).streams)
    log = RunLog()
    nav = run_nav(tables, scen.profile.with_set([f"nav.delay_mode={delay_mode}", "nav.smoother=rts"]), log)
    msgs = [e.message for e in log.events if e.key == "smoother"]
    assert len(msgs) == 1 and "mismatch 0.0e+00" in msgs[0], msgs
    assert np.isfinite(nav.loc[nav["mode"] != "init", ["lat", "vel_n", "yaw", "sigma_yaw"]].to_numpy()).all()


def test_rts_smooths_each_initialisation_segment_after_an_imu_gap():
    """An IMU gap longer than nav.imu_gap_max_s (here 0.2 s) re-initialises the filter: the smoother
    runs on the two segments separately (no transition across the gap) and every initialised row is
    smoothed."""
    from evade.sim.sensors import canonical_tables

    scen = sim.load_scenario(SCENARIO.read_text(), source=str(SCENARIO), overrides={"sim.duration_s": 16.0})
    tables = dict(canonical_tables(sim.simulate(scen, seed=2).streams))
    imu = tables["imu"]
    tables["imu"] = imu[(imu["t"] < imu["t"].iloc[0] + 8.0) | (imu["t"] > imu["t"].iloc[0] + 8.5)]
    logs = {}
    navs = {}
    for name in ("none", "rts"):
        logs[name] = RunLog()
        navs[name] = run_nav(tables, scen.profile.with_set([f"nav.smoother={name}", "nav.imu_gap_max_s=0.2"]),
                             logs[name])
    assert logs["rts"].counters["nav.reinit"] == 1
    msgs = [e.message for e in logs["rts"].events if e.key == "smoother"]
    assert "2 segment(s)" in msgs[0] and "mismatch 0.0e+00" in msgs[0], msgs
    init = (navs["none"]["mode"] != "init").to_numpy()
    assert ((navs["rts"]["mode"] != "init").to_numpy() == init).all()
    assert np.isfinite(navs["rts"].loc[init, ["lat", "vel_n", "yaw"]].to_numpy()).all()
    # smoothed differs from causal before the gap (later measurements of segment 1 were used)
    before = init & (navs["none"]["t"].to_numpy() < imu["t"].iloc[0] + 7.0)
    assert np.abs(navs["rts"]["vel_n"].to_numpy()[before] - navs["none"]["vel_n"].to_numpy()[before]).max() > 1e-3


def test_rts_smooths_across_a_bridged_imu_gap_with_the_filters_own_gap_noise():
    """The same 0.5-s gap bridged (the default nav.imu_gap_max_s = 2.5 s): one segment, and the
    backward pass recomputes the bridge's transition with the filter's own grown noise
    (evade.nav.eskf.gap_noise_psd), so the history check finds no mismatch; the smoothed heading at
    the gap is closer to the truth than the causal one."""
    from evade.sim.sensors import canonical_tables

    scen = sim.load_scenario(SCENARIO.read_text(), source=str(SCENARIO), overrides={"sim.duration_s": 16.0})
    run = sim.simulate(scen, seed=2)
    tables = dict(canonical_tables(run.streams))
    imu = tables["imu"]
    t_gap = imu["t"].iloc[0] + 8.5
    tables["imu"] = imu[(imu["t"] < imu["t"].iloc[0] + 8.0) | (imu["t"] > t_gap)]
    log = RunLog()
    causal, smoothed = run_nav_solutions(tables, scen.profile.with_set(["nav.smoother=rts"]), log)
    assert "nav.reinit" not in log.counters and log.counters["nav.imu_gaps_bridged"] == 1
    msgs = [e.message for e in log.events if e.key == "smoother"]
    assert "1 segment(s)" in msgs[0] and "mismatch 0.0e+00" in msgs[0], msgs
    init = (smoothed["mode"] != "init").to_numpy()
    assert np.isfinite(smoothed.loc[init, ["lat", "vel_n", "yaw"]].to_numpy()).all()
    ti = truth_at_imu(run.truth, scen.profile).set_index("t").reindex(causal["t"], method="nearest")
    after = (causal["t"].to_numpy() > t_gap) & (causal["t"].to_numpy() < t_gap + 0.5)
    yaw_err = {name: np.abs(np.angle(np.exp(1j * (nav["yaw"].to_numpy() - ti["yaw"].to_numpy()))))[after].max()
               for name, nav in (("causal", causal), ("smoothed", smoothed))}
    print(f"heading error in the 0.5 s after a bridged 0.5-s gap: causal {np.rad2deg(yaw_err['causal']):.3f} deg, "
          f"smoothed {np.rad2deg(yaw_err['smoothed']):.3f} deg")
    assert yaw_err["smoothed"] < yaw_err["causal"]
