"""StreamingVSE: the estimator fed piece by piece gives run_vse's rows bit for bit."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from evade import vse
from evade.tyre import distorted_profile
from evade.errors import DataError
from evade.profile import defaults
from evade.runlog import RunLog

WHEELS = ("fl", "fr", "rl", "rr")


def _profile():
    """Distorted tyres (ch. 4.7.3) with adaptation, so theta_Fy moves and its hold matters."""
    # the thesis' adaptation rule, as the closed loop runs it (these nav rows have no sigma columns,
    # the default selector would stay nominal; its streaming is tests/vse/test_yardstick.py's)
    prof = defaults().overlay({"vse": {"accel_without_angular_acceleration": False, "adaptation": "thesis"}}, "test")
    return distorted_profile(prof, 2.0, 1.5, "ch. 4.7.3")


@pytest.fixture(scope="module")
def drive(sine_truth):
    """Nav at 100 Hz; the CAN at 100 Hz too but 3 ms later, starting 0.2 s after nav and ending
    0.1 s before it, with a wheel-speed dropout, a CAN gap, an implausible steering angle, a
    low-speed and a reverse-driving pause (every reason path and the re-initialisation)."""
    tr = sine_truth
    t_nav = tr["t"].to_numpy() + 100.0
    nav = pd.DataFrame({"t": t_nav, "a_x_cg": tr["a_x"], "a_y_cg": tr["a_y"], "yaw_rate_cg": tr["yaw_rate"],
                        "v_cg": np.hypot(tr["v_x"], tr["v_y"]), "vel_n_cg": tr["v_x"],
                        "vel_e_cg": -tr["v_y"], "yaw": 0.0, "mode": "nominal"})
    rel = t_nav - 100.0
    nav.loc[(rel > 6.0) & (rel < 6.5), "v_cg"] = 1.0                   # speed gate
    # v_CG inside the hysteresis band (v_off, v_on) for longer than a fed piece: the gate stays
    # open (the wheel speeds are then implausible), so its state must carry across the pieces
    nav.loc[(rel > 7.0) & (rel < 7.5), "v_cg"] = 2.5
    nav.loc[(rel > 8.0) & (rel < 8.3), "vel_n_cg"] *= -1.0             # reverse
    t_can = np.arange(0.203, tr["t"].iloc[-1] - 0.1, 0.01) + 100.0
    veh = pd.DataFrame({"t": t_can, "steer_angle": np.interp(t_can, t_nav, tr["steer_angle"]),
                        **{f"wheel_speed_{w}": np.interp(t_can, t_nav, tr[f"wheel_speed_{w}"]) for w in WHEELS}})
    rc = t_can - 100.0
    veh.loc[(rc > 2.0) & (rc < 2.5), "wheel_speed_rl"] = np.nan        # dropout
    veh.loc[(rc > 4.0) & (rc < 4.2), "steer_angle"] = 1.5              # out of range
    veh = veh[~((rc > 5.3) & (rc < 5.42))].reset_index(drop=True)     # 0.13 s without CAN
    return nav, veh


def _stream(nav, veh, profile, seed):
    """Feed nav in random pieces of 1-40 rows, the CAN up to a random lead/lag around them."""
    rng = np.random.default_rng(seed)
    log = RunLog()
    sv = vse.StreamingVSE(profile, log)
    outs, i, j = [], 0, 0
    tv = veh["t"].to_numpy()
    while i < len(nav):
        n = int(rng.integers(1, 41))
        chunk = nav.iloc[i:i + n]
        i += n
        t_can_until = chunk["t"].iloc[-1] + rng.uniform(-0.05, 0.03)
        k = int(np.searchsorted(tv, t_can_until, side="right"))
        got = sv.feed(chunk, veh.iloc[j:max(j, k)])
        j = max(j, k)
        if len(got):
            outs.append(got)
            pd.testing.assert_series_equal(sv.latest, got.iloc[-1])
    outs.append(sv.feed(None, veh.iloc[j:]))
    outs.append(sv.finish())
    return pd.concat([o for o in outs if len(o)], ignore_index=True), log


@pytest.mark.parametrize("seed", [0, 1])
def test_streaming_equals_run_vse_bit_for_bit(drive, seed):
    nav, veh = drive
    prof = _profile()
    log_batch = RunLog()
    batch = vse.run_vse({"vehicle": veh}, nav, prof, log_batch)
    streamed, log = _stream(nav, veh, prof, seed)
    pd.testing.assert_frame_equal(streamed, batch, check_exact=True)
    # the drive exercises what the state carries: pauses of every kind, re-initialisation, adaptation
    reasons = set(batch["inactive_reason"])
    assert {"", "outside the vehicle CAN data", "wheel speed dropout", "steering angle out of range",
            "low speed", "reverse driving", "wheel speed implausible"} <= reasons, reasons
    assert batch["obs_fy"].any() and batch["theta_fy"].min() < 0.9
    assert [e.message for e in log.events] == [e.message for e in log_batch.events]
    assert log.counters == log_batch.counters


def test_rows_are_final_once_the_can_brackets_them(drive):
    """No waiting beyond what the interpolation onto nav's time needs: with the CAN 3 ms behind
    nav, a nav row comes out as soon as the next CAN sample after it has arrived."""
    nav, veh = drive
    sv = vse.StreamingVSE(_profile())
    t_n = nav["t"].to_numpy()
    sel_nav = t_n < 101.5
    got = sv.feed(nav[sel_nav], veh[veh["t"] < 101.5])
    t_can_last = veh.loc[veh["t"] < 101.5, "t"].iloc[-1]
    assert len(got) == int((t_n < t_can_last).sum())
    assert sv.latest["t"] == t_n[t_n < t_can_last][-1]
    # a row the CAN has not reached yet waits
    assert sv.feed(None, None).empty


def test_input_order_errors_name_the_input(drive):
    nav, veh = drive
    sv = vse.StreamingVSE(_profile())
    sv.feed(nav.iloc[:50], veh.iloc[10:20])
    with pytest.raises(DataError, match="vehicle rows out of time order"):
        sv.feed(None, veh.iloc[0:5])
    with pytest.raises(DataError, match="nav 't' is not strictly increasing"):
        sv.feed(nav.iloc[40:60], None)
    with pytest.raises(DataError, match="vehicle table lacks column"):
        sv.feed(None, veh.iloc[20:30].drop(columns="steer_angle"))


@pytest.mark.parametrize("vse_keys", [{"adaptation": "thesis"}, {"adaptation": "yardstick"},
                                      {"adaptation": "guarded"}, {"adaptive": False},
                                      {"adaptation": "thesis", "fused_v_y": True}],
                         ids=["thesis", "yardstick", "guarded", "nominal", "fused_v_y"])
def test_run_vse_over_pieces_equals_one_piece(drive, monkeypatch, vse_keys):
    """run_vse runs its filters over pieces of vse.run.VSE_PIECE_STEPS steps (their per-step rows
    held for one piece): pieces of 97 steps (every pause, the re-initialisation and the adaptation
    cut across) give the one piece's table, run log and counters bit for bit."""
    from evade.vse import run as vse_run

    nav, veh = drive
    nav = nav.assign(sigma_vel_n=0.05, sigma_vel_e=0.05, sigma_yaw=0.002)   # for the yardstick's variance
    prof = _profile().overlay({"vse": vse_keys}, "test")
    monkeypatch.setattr(vse_run, "VSE_PIECE_STEPS", 10**9)
    log_one = RunLog()
    one = vse.run_vse({"vehicle": veh}, nav, prof, log_one)
    monkeypatch.setattr(vse_run, "VSE_PIECE_STEPS", 97)
    log_pieces, done = RunLog(), []
    pieces = vse.run_vse({"vehicle": veh}, nav, prof, log_pieces, progress=lambda i, n, what: done.append(i))
    assert len(nav) > 10 * 97 and done[-1] == len(nav) and len(done) > 10
    pd.testing.assert_frame_equal(pieces, one, check_exact=True)
    assert [e.message for e in log_pieces.events] == [e.message for e in log_one.events]
    assert log_pieces.counters == log_one.counters
