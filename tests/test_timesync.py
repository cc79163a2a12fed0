"""evade.timesync: the time-pulse clock map (ch. 3.5.2) on synthetic clocks with a known truth,
and the UTC/GPS time bases on a real timing-receiver capture."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pandas as pd
import pytest

from evade import timesync
from evade.formats import ubx
from evade.profile import defaults
from evade.runlog import RunLog

WEEK = 604800.0


class SynthDrive:
    """GPS pulses every second, a logger clock with offset and drift, TIM-TP 0.8 s before each
    pulse, NAV-PVT at 5 Hz arriving 0.18 s after validity; all through the real UBX encoder and
    decoder. The drive starts 300 s before a GPS week rollover."""

    def __init__(self, n_s=600, drift_ppm=20.0, drift_ppm_amp=0.0, jitter_s=30e-9, seed=0,
                 week=2300, tow_start=WEEK - 300.0):
        rng = np.random.default_rng(seed)
        self.week, self.tow_start = week, tow_start
        self.drift, self.amp = drift_ppm * 1e-6, drift_ppm_amp * 1e-6
        x = np.arange(n_s, dtype=np.float64)                 # GPS seconds since the first pulse
        self.edge = self.logger(x) + rng.normal(0, jitter_s, n_s)
        t_ann = self.logger(x) - 0.82 + rng.uniform(0, 0.05, n_s)
        tow, wk = self.gps(x)
        keep_tp = np.ones(n_s, bool)
        keep_edge = np.ones(n_s, bool)
        keep_edge[100] = False                           # a missing pulse
        keep_tp[200] = False                             # a missing TIM-TP
        self.edge[300] += 5e-3                           # an outlier edge
        spurious = self.logger(400.0) + 0.3              # a spurious extra edge
        self.pps = np.sort(np.append(self.edge[keep_edge], spurious))
        tp = pd.DataFrame({"towMS": np.floor(tow * 1e3) * 1e-3, "towSubMS": 0.0, "qErr": 0.0,
                           "week": wk, "utc": 1})[keep_tp]
        chunks = [(float(t), f) for t, f in zip(t_ann[keep_tp], ubx.encode_tim_tp(tp))]
        # NAV-PVT at 5 Hz, no UTC date (week unknown to the table, resolved by the clock)
        xe = np.arange(0, n_s - 1, 0.2)
        self.t_valid_true = self.logger(xe)
        t_av = self.t_valid_true + 0.18 + rng.uniform(-0.02, 0.02, xe.size)
        etow, _ = self.gps(xe)
        pvt = pd.DataFrame({"iTOW": np.rint(etow * 1e3) * 1e-3, "lat": 0.88, "lon": 0.1,
                            "height": 200.0, "velN": 10.0, "velE": 0.0, "velD": 0.0,
                            "fixType": 3, "gnssFixOK": 1, "numSV": 9})
        chunks += [(float(t), f) for t, f in zip(t_av, ubx.encode_nav_pvt(pvt))]
        chunks.sort(key=lambda c: c[0])
        self.res = ubx.decode_ubx(chunks)
        self.gnss = ubx.gnss_table(self.res)

    def logger(self, x):
        x = np.asarray(x, np.float64)
        wander = -self.amp * 3600 / (2 * np.pi) * (np.cos(2 * np.pi * x / 3600) - 1)
        return 1234.5 + x + self.drift * x + wander

    def gps(self, x):
        t = self.tow_start + np.asarray(x, np.float64)
        return np.mod(t, WEEK), self.week + (t // WEEK).astype(np.int64)


@pytest.fixture(scope="module")
def drive():
    return SynthDrive()


def test_clock_recovers_t_valid_across_week_rollover(drive):
    log = RunLog()
    prof = defaults()
    clock = timesync.fit_clock(drive.res.messages["TIM-TP"], drive.pps, prof, log,
                               messages=drive.res.messages)
    assert clock is not None
    q = clock.quality()
    assert q["pulses_rejected"] == 2                   # the 5 ms outlier and the spurious edge
    assert q["edges_unpaired"] == 1                    # the edge whose TIM-TP is missing
    assert q["pulses_used"] == 600 - 1 - 1 - 1         # minus missing pulse, missing TIM-TP, outlier
    assert q["drift_ppm"] == pytest.approx(20.0, abs=0.01)
    assert q["residual_rms_s"] < 60e-9
    assert log.counters["timesync.pps_rejected"] == 2
    g = timesync.assign_t_valid(drive.gnss, clock, prof, log)
    err = g["t_valid"].to_numpy() - drive.t_valid_true
    assert np.max(np.abs(err)) < 1e-6                  # target 1 ms; the fit reaches jitter level
    assert clock.quality()["delay_mean_s"] == pytest.approx(0.18, abs=0.005)
    # the week rolls over inside the drive, and the map is invertible there
    assert set(drive.gnss["week"]) == {-1}
    tow, week = clock.gps_from_log(g["t_valid"].to_numpy())
    assert set(week) == {2300, 2301}
    np.testing.assert_allclose(tow, drive.gnss["itow"], atol=1e-9)


def test_piecewise_fit_follows_a_changing_drift():
    d = SynthDrive(n_s=7200, drift_ppm=20.0, drift_ppm_amp=5.0, seed=1)
    prof = defaults()
    clock = timesync.fit_clock(d.res.messages["TIM-TP"], d.pps, prof, RunLog())
    err = timesync.assign_t_valid(d.gnss, clock, prof, RunLog())["t_valid"] - d.t_valid_true
    assert np.max(np.abs(err)) < 5e-6
    assert clock.quality()["drift_ppm_min"] == pytest.approx(15.0, abs=0.3)
    assert clock.quality()["drift_ppm_max"] == pytest.approx(25.0, abs=0.3)
    # one straight line cannot: the drift wander integrates to ~3 ms
    one_line = prof.overlay({"time": {"pps_fit_segment_s": 1e7}}, "test")
    clock1 = timesync.fit_clock(d.res.messages["TIM-TP"], d.pps, one_line, RunLog())
    err1 = timesync.assign_t_valid(d.gnss, clock1, prof, RunLog())["t_valid"] - d.t_valid_true
    assert np.max(np.abs(err1)) > 1e-3


def test_no_clock_without_pulses_warns(drive):
    """Without pulse edges there is no clock (the constant delay is formats.gnss_delay's step,
    tested in tests/formats/test_gnss_delay.py)."""
    log = RunLog()
    prof = defaults()
    assert timesync.fit_clock(drive.res.messages["TIM-TP"], np.zeros(0), prof, log) is None
    assert "no_time_pulse" in [e.key for e in log.warnings()]
    assert timesync.sync_quality(None, prof)["mode"] == "constant delay"


def test_pulses_that_never_follow_a_tim_tp_give_no_clock(drive):
    log = RunLog()
    early = drive.pps - 1000.0       # every edge before the first announcement
    assert timesync.fit_clock(drive.res.messages["TIM-TP"], early, defaults(), log) is None
    assert any(e.key == "no_time_pulse" for e in log.warnings())


def test_implausible_delay_is_reported(drive):
    clock = timesync.fit_clock(drive.res.messages["TIM-TP"], drive.pps, defaults(), RunLog())
    log = RunLog()
    early = drive.gnss.assign(t_avail=drive.gnss["t_avail"] - 0.5)   # "available before valid"
    timesync.assign_t_valid(early, clock, defaults(), log)
    assert [e.key for e in log.warnings()] == ["gnss_delay_implausible"]
    assert clock.quality()["delay_mean_s"] == pytest.approx(-0.32, abs=0.005)


def test_utc_ns_and_inverse(drive):
    clock = timesync.fit_clock(drive.res.messages["TIM-TP"], drive.pps, defaults(), RunLog())
    t = clock.log_from_gps(WEEK - 10.25, 2300)
    assert clock.gps_from_log(t)[1] == 2300
    assert clock.gps_from_log(t)[0] == pytest.approx(WEEK - 10.25, abs=1e-9)
    expect = dt.datetime(1980, 1, 6, tzinfo=dt.timezone.utc) + dt.timedelta(
        weeks=2300, seconds=WEEK - 10.25 - 18)
    ns = int(clock.utc_ns(np.array([t]))[0])
    assert abs(ns - int(expect.timestamp()) * 10**9 - 750_000_000) < 1000
    assert clock.leap_source == "default" and clock.leap_s == 18


def test_pps_table(drive):
    clock = timesync.fit_clock(drive.res.messages["TIM-TP"], drive.pps, defaults(), RunLog())
    pps = timesync.pps_table(drive.res.messages["TIM-TP"], drive.pps, clock)
    assert list(pps.columns) == ["t_log", "tow_pulse", "week"] and len(pps) == drive.pps.size
    good = pps["week"] >= 0
    assert good.sum() == clock.quality()["pulses_used"]
    np.testing.assert_allclose(clock.log_from_gps(pps["tow_pulse"][good], pps["week"][good]),
                               pps["t_log"][good], atol=2e-7)
    raw = timesync.pps_table(drive.res.messages["TIM-TP"], drive.pps, None)
    assert (raw["week"] >= 0).sum() == clock.quality()["pulses_paired"]


def test_online_clock_causal(drive):
    prof = defaults()
    oc = timesync.OnlineClock(prof)
    tp = drive.res.messages["TIM-TP"]
    tow, week, _ = timesync.announced_pulse_gps(tp, 18)
    events = [(t, 0, i) for i, t in enumerate(tp["t_avail"])]
    events += [(t, 1, i) for i, t in enumerate(drive.pps)]
    events += [(t, 2, i) for i, t in enumerate(drive.gnss["t_avail"])]
    errs = []
    for t, kind, i in sorted(events):
        if kind == 0:
            oc.add_tim_tp(t, tow[i], week[i])
        elif kind == 1:
            oc.add_pulse(drive.pps[i])
        elif oc.ready and oc.n_used >= 2:
            # NAV-PVT rows carry no week: the caller uses the pulse week nearest in time
            ref_tow, ref_week = oc.gps_from_log(t)
            itow = drive.gnss["itow"][i]
            w = ref_week + (1 if ref_tow - itow > WEEK / 2 else -1 if itow - ref_tow > WEEK / 2 else 0)
            errs.append(oc.log_from_gps(itow, w) - drive.t_valid_true[i])
    assert oc.n_rejected == 2
    assert len(errs) > 2500 and np.max(np.abs(errs)) < 1e-5


def test_online_clock_recovers_from_a_bad_first_pulse():
    prof = defaults()
    oc = timesync.OnlineClock(prof)
    oc.add_tim_tp(0.5, 100.0, 2000)
    assert oc.add_pulse(1.0 + 0.3)        # wrong edge first (300 ms late)
    for k in range(1, 6):
        oc.add_tim_tp(k + 0.2, 100.0 + k, 2000)
        oc.add_pulse(k + 1.0)
    assert abs(oc.log_from_gps(110.0, 2000) - 11.0) < 1e-9
    # max_rejects - 1 rejections, then the window restarts from the good pulses
    assert oc.n_rejected == 2 and oc.n_restarts == 1


def test_leap_seconds_and_utc_time_base_on_real_timing_receiver(shared_data):
    data = (shared_data / "ubx" / "gpsd" / "u-blox-m8t-time.log").read_bytes()
    res = ubx.decode_ubx(data)
    log = RunLog()
    leap, src = timesync.leap_seconds(res.messages, defaults(), log)
    assert (leap, src) == (18, "NAV-TIMEUTC")
    assert res.messages["NAV-TIMEGPS"]["leapS"].eq(18).all()
    tp = res.messages["TIM-TP"]
    assert tp["timeBase"].all()                       # this receiver announces pulses in UTC
    tow, week, ok = timesync.announced_pulse_gps(tp, leap)
    assert ok.all()
    # each TIM-TP announces the pulse one second after the epoch of the NAV-TIMEGPS following it
    tg = res.messages["NAV-TIMEGPS"]
    nxt = np.searchsorted(tg["offset"], tp["offset"])
    m = nxt < len(tg)
    np.testing.assert_array_equal(tow[m], tg["iTOW"].to_numpy()[nxt[m]] + 1.0)
    np.testing.assert_array_equal(week[m], tg["week"].to_numpy()[nxt[m]])


def test_announced_pulse_in_other_gnss_time_bases():
    tp = pd.DataFrame({"towMS": [100.0, 100.0, 100.0, 604790.0, 5.0],
                       "towSubMS": [0.0, 0.0, 0.0, 0.0, 0.0], "week": [1000, 900, 2000, 2300, 2300],
                       "timeBase": [0, 0, 0, 1, 0], "utc": [1, 1, 1, 1, 1],
                       "timeRefGnss": [2, 3, 0, 0, 1]})
    log = RunLog()
    tow, week, ok = timesync.announced_pulse_gps(tp, 18, log)
    np.testing.assert_array_equal(ok, [True, True, True, True, False])      # GLONASS unusable
    np.testing.assert_allclose(tow[:4], [114.0, 100.0, 100.0, 604808.0 - WEEK])
    np.testing.assert_array_equal(week[:4], [2356, 1924, 2000, 2301])
    assert log.counters["timesync.tim_tp_unusable"] == 1


def _pvt_with_utc(week: int, tows: np.ndarray, leap: int) -> pd.DataFrame:
    """NAV-PVT rows whose UTC fields are computed with the standard library (independent of
    evade): UTC = GPS epoch + week + tow - leap, rounded to the second with the rest in nano."""
    rows = []
    for tow in tows:
        utc = dt.datetime(1980, 1, 6) + dt.timedelta(weeks=int(week), seconds=float(tow) - leap)
        r = (utc + dt.timedelta(microseconds=500_000)).replace(microsecond=0)
        rows.append({"iTOW": tow, "year": r.year, "month": r.month, "day": r.day, "hour": r.hour,
                     "min": r.minute, "sec": r.second, "nano": (utc - r).total_seconds(),
                     "validDate": 1, "validTime": 1, "fullyResolved": 1, "lat": 0.9, "lon": 0.1,
                     "height": 100.0, "velN": 0.0, "velE": 0.0, "velD": 0.0})
    return pd.DataFrame(rows)


def test_leap_seconds_and_week_from_nav_pvt_utc_fields():
    tows = np.array([0.4, 86400.0, 604799.8])
    res = ubx.decode_ubx(b"".join(ubx.encode_nav_pvt(_pvt_with_utc(2300, tows, 18))))
    log = RunLog()
    assert timesync.leap_seconds(res.messages, defaults(), log) == (18, "NAV-PVT")
    g = ubx.gnss_table(res)
    np.testing.assert_array_equal(g["week"], [2300, 2300, 2300])   # even 0.4 s after the rollover
    res17 = ubx.decode_ubx(b"".join(ubx.encode_nav_pvt(_pvt_with_utc(1800, tows, 16))))
    assert timesync.leap_seconds(res17.messages, defaults(), log)[0] == 16


def _spline_by_scipy_sparse(x, o, segment_s):
    """The clock-offset spline's normal equations as scipy.sparse assembles and solves them (the
    oracle of the dense numpy solve in evade.timesync)."""
    from scipy.sparse import coo_matrix, diags
    from scipy.sparse.linalg import spsolve
    x0, x1 = float(x.min()), float(x.max())
    n_seg = max(1, int(np.ceil((x1 - x0) / segment_s)))
    knots = x0 + segment_s * np.arange(n_seg + 1) if n_seg > 1 else np.array([x0, max(x1, x0 + 1.0)])
    j = np.clip(np.searchsorted(knots, x, side="right") - 1, 0, len(knots) - 2)
    w = (x - knots[j]) / np.diff(knots)[j]
    b = coo_matrix((np.concatenate([1.0 - w, w]), (np.concatenate([np.arange(x.size)] * 2), np.concatenate([j, j + 1]))),
                   shape=(x.size, len(knots))).tocsr()
    a = (b.T @ b).tocsr()
    if len(knots) > 2:
        d = diags([1.0, -2.0, 1.0], [0, 1, 2], shape=(len(knots) - 2, len(knots)))
        a = a + 1e-3 * (d.T @ d)
    return knots, spsolve(a.tocsc(), b.T @ o)


@pytest.mark.parametrize("span_s, gap", [(50.0, None), (3600.0, None), (4 * 3600.0, (1000.0, 1400.0)), (600.0, (60.0, 250.0))])
def test_the_offset_spline_equals_the_sparse_solve(span_s, gap):
    """One pulse per second with jitter and a drifting offset, optionally a gap without pulses
    (knots there only held by the second-difference penalty)."""
    rng = np.random.default_rng(3)
    x = np.arange(0.0, span_s, 1.0) + rng.normal(0.0, 1e-3, int(span_s))
    if gap is not None:
        x = x[(x < gap[0]) | (x > gap[1])]
    o = 0.3 + 2e-5 * x + 1e-4 * np.sin(x / 900.0) + rng.normal(0.0, 3e-8, x.size)
    knots, c = timesync._fit_linear_spline(x, o, 60.0)
    knots_s, c_s = _spline_by_scipy_sparse(x, o, 60.0)
    np.testing.assert_array_equal(knots, knots_s)
    # [s]: round-off; the knots inside a gap, held by the weak penalty alone, differ by 1e-12 s
    np.testing.assert_allclose(c, c_s, rtol=0.0, atol=1e-10)
    # and the spline fits the offsets it was given to their noise
    assert np.abs(np.interp(x, knots, c) - o).max() < 2e-5
