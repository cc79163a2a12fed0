"""`evade info` on a drive without time pulses: what GNSS delay replay uses, and the estimate on
request (--estimate-delay) or when the profile says time.gnss_delay = estimate."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from mcap.reader import make_reader

from evade.formats.mcap.writer import DriveWriter

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def no_pps(tmp_path_factory) -> Path:
    """sample_logs/dlc_manual_1g.mcap without its /gnss/pps channel (the project's MCAP writer)."""
    dst = tmp_path_factory.mktemp("nopps") / "nopps.mcap"
    with open(REPO / "sample_logs" / "dlc_manual_1g.mcap", "rb") as f, DriveWriter(dst) as w:
        reader = make_reader(f)
        ids: dict[int, int] = {}
        for schema, ch, msg in reader.iter_messages(log_time_order=True):
            if ch.topic == "/gnss/pps":
                continue
            if ch.id not in ids:
                ids[ch.id] = w.add_channel(ch.topic, ch.message_encoding, schema.name if schema else "",
                                           schema.encoding if schema else "", schema.data if schema else b"",
                                           metadata=dict(ch.metadata))
            w.write(ids[ch.id], msg.log_time, msg.data)
        for att in reader.iter_attachments():
            w.attach(att.name, att.data, att.media_type)
        for md in reader.iter_metadata():
            w.add_metadata(md.name, dict(md.metadata))
    return dst


def test_info_says_the_delay_is_unknown(no_pps, evade):
    r = evade("info", no_pps)
    assert r.code == 0
    (line,) = [ln for ln in r.out.splitlines() if ln.startswith("time sync:")]
    assert line == ("time sync: GNSS delay unknown (no time pulse): replay uses 0.18 s from "
                    "time.gnss_delay_fallback_s (evade info --estimate-delay estimates it from the drive)")


def test_info_estimate_delay(no_pps, evade):
    r = evade("info", "--estimate-delay", no_pps)
    (line,) = [ln for ln in r.out.splitlines() if ln.startswith("time sync:")]
    assert "estimated from GNSS velocity vs IMU [speed x course rate vs f_y" in line
    assert line.endswith("replay uses 0.18 s from time.gnss_delay_fallback_s (the estimate with "
                         "--set time.gnss_delay=estimate)")
    r = evade("--json", "info", "--set", "time.gnss_delay=estimate", no_pps)
    ts = json.loads(r.out)["time_sync"]
    assert ts["delay_source"] == "estimated" and ts["replay_gnss_delay"] == "estimate"
    assert 0.165 < ts["delay_s"] < 0.205
    r = evade("info", "--set", "time.gnss_delay=estimate", no_pps)
    (line,) = [ln for ln in r.out.splitlines() if ln.startswith("time sync:")]
    assert line.startswith("time sync: GNSS delay unknown (no time pulse): replay uses 0.1")
    assert line.endswith("(time.gnss_delay = estimate)")


def test_info_with_pulses_unchanged(evade):
    r = evade("info", "--estimate-delay", REPO / "sample_logs" / "dlc_manual_1g.mcap")
    (line,) = [ln for ln in r.out.splitlines() if ln.startswith("time sync:")]
    assert line.startswith("time sync: mode=time pulse")
