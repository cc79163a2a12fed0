"""A drive without GNSS delay information (#15 "Show"): sample_logs/dlc_manual_1g.mcap rewritten
without its /gnss/pps channel decodes with t_valid = t_avail - d, d from the profile
(time.gnss_delay = profile, the default) or estimated from GNSS velocity vs the IMU
(time.gnss_delay = estimate, within 20 ms of the drive's true delay); info["time_sync"] and the
run log say which; drives with pulses are untouched."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from evade.formats.drive import open_drive
from evade.formats.mcap.writer import DriveWriter

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "sample_logs" / "dlc_manual_1g.mcap"


def rewrite_without(src: Path, dst: Path, drop_topics: tuple[str, ...]) -> Path:
    """Copy a drive with the project's MCAP writer, leaving out the channels ``drop_topics``
    (schemas, channel metadata, messages, attachments and metadata records otherwise as they are)."""
    with open(src, "rb") as f, DriveWriter(dst) as w:
        reader = make_reader(f)
        ids: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            if channel.topic in drop_topics:
                continue
            if channel.id not in ids:
                ids[channel.id] = w.add_channel(channel.topic, channel.message_encoding,
                                                schema.name if schema else "", schema.encoding if schema else "",
                                                schema.data if schema else b"", metadata=dict(channel.metadata))
            w.write(ids[channel.id], message.log_time, message.data)
        for att in reader.iter_attachments():
            w.attach(att.name, att.data, att.media_type)
        for md in reader.iter_metadata():
            w.add_metadata(md.name, dict(md.metadata))
    return dst


@pytest.fixture(scope="module")
def no_pps(tmp_path_factory) -> Path:
    return rewrite_without(SAMPLE, tmp_path_factory.mktemp("nopps") / "dlc_manual_1g_nopps.mcap", ("/gnss/pps",))


@pytest.fixture(scope="module")
def true_delay_s() -> float:
    g = open_drive(SAMPLE, tables=("gnss",)).tables["gnss"]
    return float(np.mean(g["t_avail"] - g["t_valid"]))


def test_the_rewrite_only_drops_the_pulse(no_pps):
    d = open_drive(no_pps)
    topics = {c["topic"] for c in d.info["channels"]}
    assert "/gnss/pps" not in topics and {"/gnss/ubx", "/can/imu", "/oxts/ncom"} <= topics
    assert "pps" not in d.tables and d.truth is not None
    assert "utc" not in d.tables["gnss"]                       # no pulse: no GPS time on the logger clock


def test_profile_delay(no_pps, true_delay_s):
    d = open_drive(no_pps)
    g = d.tables["gnss"]
    np.testing.assert_array_equal(g["t_valid"].to_numpy(), g["t_avail"].to_numpy() - 0.18)
    ts = d.info["time_sync"]
    assert ts["mode"] == "constant delay" and ts["delay_source"] == "profile" and ts["delay_s"] == 0.18
    assert ts["delay_sigma_s"] is None
    (w,) = [e for e in d.log.warnings() if e.key == "gnss_delay_fallback"]
    assert "0.18 s from time.gnss_delay_fallback_s: the drive has no time pulse" in w.message


def test_estimated_delay(no_pps, true_delay_s):
    d = open_drive(no_pps, sets=("time.gnss_delay=estimate",))
    ts = d.info["time_sync"]
    assert ts["mode"] == "constant delay" and ts["delay_source"] == "estimated"
    assert ts["delay_s"] == pytest.approx(true_delay_s, abs=0.020)
    assert 0 < ts["delay_sigma_s"] < 0.02
    assert [q["quantity"] for q in ts["quantities"]] == ["speed x course rate vs f_y"]
    g = d.tables["gnss"]
    np.testing.assert_allclose(g["t_valid"], g["t_avail"] - ts["delay_s"], rtol=0, atol=1e-12)
    msgs = [e.message for e in d.log.events if e.key == "gnss_delay_estimated"]
    assert len(msgs) == 1 and "estimated from GNSS velocity vs IMU" in msgs[0] and "time.gnss_delay = estimate" in msgs[0]
    assert not any(e.key == "gnss_delay_fallback" for e in d.log.warnings())


def test_failed_estimate_falls_back_with_the_reason(no_pps):
    # a search of +-0.05 s cannot reach the 0.185 s delay: the peak is at its edge
    d = open_drive(no_pps, sets=("time.gnss_delay=estimate", "time.gnss_delay_max_s=0.05"))
    ts = d.info["time_sync"]
    assert ts["delay_source"] == "profile" and ts["delay_s"] == 0.18
    (w,) = [e for e in d.log.warnings() if e.key == "gnss_delay_estimate_failed"]
    assert "search edge" in w.message and "using 0.18 s from time.gnss_delay_fallback_s" in w.message


def test_drive_with_pulses_is_untouched():
    d = open_drive(SAMPLE, sets=("time.gnss_delay=estimate",), tables=("gnss",))
    assert d.info["time_sync"]["mode"] == "time pulse" and "delay_source" not in d.info["time_sync"]
    ref = open_drive(SAMPLE, tables=("gnss",))
    np.testing.assert_array_equal(d.tables["gnss"]["t_valid"], ref.tables["gnss"]["t_valid"])
    assert not any(e.key and e.key.startswith("gnss_delay_e") for e in d.log.events)


def test_replay_says_which_delay(no_pps, true_delay_s, tmp_path):
    """The issue's "Show": the drive without pulses replays (navigation) with the profile's delay
    and with the estimated one; metrics.json and run.log say which."""
    import json

    from evade.runner import replay

    figures = {}
    for name, sets in (("profile", ()), ("estimate", ("time.gnss_delay=estimate",))):
        out = tmp_path / name
        replay(no_pps, stages=("nav",), out_dir=out, sets=sets, report=False)
        m = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
        ts = m["drive"]["time_sync"]
        assert ts["mode"] == "constant delay"
        log = (out / "run.log").read_text(encoding="utf-8")
        if name == "profile":
            assert ts["delay_source"] == "profile" and ts["delay_s"] == 0.18
            assert "GNSS delay 0.18 s from time.gnss_delay_fallback_s: the drive has no time pulse" in log
        else:
            assert ts["delay_source"] == "estimated"
            assert ts["delay_s"] == pytest.approx(true_delay_s, abs=0.020)
            assert f"GNSS delay {ts['delay_s']:.3f} +- {ts['delay_sigma_s']:.3f} s estimated from GNSS velocity vs IMU" in log
        figures[name] = m["nav"]["pos_hor"]["rmse"]
    # both navigate: the horizontal position error against the OxTS stays at the decimetre level
    assert all(0 < v < 0.3 for v in figures.values()), figures
