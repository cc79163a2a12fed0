"""The replay pipeline on the sample drive: stages in order, every reference in the same m-frame,
the raw-GNSS baseline beside the filter, the evaluation window from the manoeuvre flag."""

from __future__ import annotations

import numpy as np
import pytest

from evade import pipeline
from evade.formats.drive import open_drive
from evade.reports.metrics import compute


@pytest.fixture(scope="module")
def sample(repo_root):
    path = repo_root / "sample_logs" / "dlc_manual_1g.mcap"
    if not path.exists():
        pytest.skip("sample drive not generated")
    return open_drive(path)


def test_nav_stage_with_references_and_gnss_baseline(sample):
    res = pipeline.replay(sample.tables, sample.truth, sample.profile, sample.log, stages=("nav",))
    assert res.vse is None and res.control is None
    t0, t1, source = res.window
    assert source == "maneuver flag" and 4.0 < t1 - t0 < 8.0
    cmd = sample.tables["commands"]
    flag_t = cmd["t"][cmd["maneuver_active"]]
    assert t0 == pytest.approx(flag_t.iloc[0]) and t1 == pytest.approx(flag_t.iloc[-1])
    for name in ("ref_m", "truth_m", "gnss_m"):
        ref = res.references[name]
        # every m-frame starts at its origin: CG at the manoeuvre start
        ok = np.isfinite(ref["x_m"])
        x0 = np.interp(t0, ref["t"][ok], ref["x_m"][ok])
        y0 = np.interp(t0, ref["t"][ok], ref["y_m"][ok])
        assert abs(x0) < 0.05 and abs(y0) < 0.05, (name, x0, y0)
    m = compute(res)
    nav = m["nav"]
    assert nav["reference"] == "oxts"
    # the filter is better than the raw receiver it fuses, in position and velocity
    assert nav["pos_hor"]["rmse"] < nav["baseline_gnss"]["pos_hor"]["rmse"]
    assert nav["vel_hor"]["rmse"] < nav["baseline_gnss"]["vel_hor"]["rmse"]
    # the OxTS reference and the truth agree on the vehicle's path to centimetres
    ref, tru = res.references["ref_m"], res.references["truth_m"]
    ok = np.isfinite(tru["x_m"]) & (tru["t"] <= t1)
    dy = np.interp(tru["t"][ok], ref["t"], ref["y_m"]) - tru["y_m"][ok]
    assert np.nanmax(np.abs(dy)) < 0.2


def test_unknown_stage_is_an_error(sample):
    from evade.errors import DataError

    with pytest.raises(DataError, match="unknown stage"):
        pipeline.replay(sample.tables, sample.truth, sample.profile, sample.log, stages=("navigation",))


def test_smoothed_navigation_is_evaluated_but_the_chain_reads_the_causal_one(sample):
    prof = sample.profile.with_set(["nav.smoother=rts"])
    res = pipeline.replay(sample.tables, sample.truth, prof, sample.log, stages=("nav", "vse"))
    causal = pipeline.replay(sample.tables, sample.truth, sample.profile, sample.log, stages=("nav", "vse"))
    assert res.nav_causal is not None
    np.testing.assert_array_equal(res.nav_causal["x_m"].to_numpy(), causal.nav["x_m"].to_numpy())
    assert not np.allclose(res.nav["x_m"].dropna(), causal.nav["x_m"].dropna())
    # the state estimator ran on the causal navigation solution: identical to the causal replay
    np.testing.assert_array_equal(res.vse["v_y"].to_numpy(), causal.vse["v_y"].to_numpy())
