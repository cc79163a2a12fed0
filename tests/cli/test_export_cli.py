"""`evade export DRIVE --to raw|ros2 -o OUT` end to end (in-process and as a user's shell runs
it): what it writes, what it prints, and its refusals (exit 2, nothing written)."""

from __future__ import annotations

import json

import can
import pytest
from mcap.reader import make_reader

DRIVE = "sample_logs/dlc_manual_1g.mcap"


@pytest.fixture(scope="module")
def drive(repo_root):
    return repo_root / DRIVE


def test_help_teaches_with_examples(evade):
    res = evade("export", "--help")
    assert res.code == 0
    assert "evade export sample_logs/dlc_manual_1g.mcap --to raw -o car/ --clock-offset 0.037" in res.out
    assert "--to ros2" in res.out and "--with-pps" in res.out and "UTC of the GPS time" in res.out
    assert "export" in evade("--help").out


def test_raw_export_writes_the_logger_directory(evade, drive, tmp_path):
    out = tmp_path / "car"
    res = evade("export", drive, "--to", "raw", "-o", out, "--clock-offset", "0.025", "--can-format", "asc",
                "--with-pps")
    assert res.code == 0, res.err
    assert f"wrote {out} (raw, clock offset +0.025000 s, leap seconds 16)" in res.out
    assert "can.asc" in res.out and "(imu on channel 1, testrig on channel 2, vehicle on channel 3)" in res.out
    assert f"to pack them into a drive again: cd {out} && evade pack gnss.ubx rt3003.ncom can.asc" in res.out
    names = sorted(p.name for p in out.iterdir())
    assert names == ["can.asc", "export.json", "gnss.ubx", "imu.dbc", "pps.txt", "profile.toml", "rt3003.ncom",
                     "testrig.dbc", "truth.parquet", "vehicle.dbc"]
    manifest = json.loads((out / "export.json").read_text())
    assert manifest["clock"]["offset_s"] == 0.025 and manifest["can_format"] == ".asc"
    msgs = list(can.ASCReader(str(out / "can.asc"), relative_timestamp=False))
    assert len(msgs) == manifest["files"]["can.asc"]["frames"] == 16800
    assert abs(msgs[0].timestamp - manifest["files"]["can.asc"]["first_frame_unix_s"]) < 2e-6


def test_per_bus_layout(evade, drive, tmp_path):
    out = tmp_path / "car"
    assert evade("export", drive, "--to", "raw", "-o", out, "--can-layout", "per-bus").code == 0
    assert {"imu.blf", "testrig.blf", "vehicle.blf"} <= {p.name for p in out.iterdir()}
    assert not (out / "can.blf").exists() and not (out / "pps.txt").exists()


def test_ros2_export_json_output(evade, drive, tmp_path):
    out = tmp_path / "bag.mcap"
    res = evade("--json", "export", drive, "--to", "ros2", "-o", out, "--clock-offset", "-0.01", "--with-ubx")
    assert res.code == 0, res.err
    doc = json.loads(res.out)
    assert doc["output"] == str(out) and doc["to"] == "ros2" and doc["clock"]["offset_s"] == -0.01
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
    assert counts == {t: v["messages"] for t, v in doc["topics"].items()}
    assert counts["/ublox/fix"] == 120 and counts["/imu/data"] == 2400 and "/ublox/ubx" in counts


def test_existing_output_is_kept_exit_2(evade, drive, tmp_path):
    out = tmp_path / "car"
    out.mkdir()
    (out / "mine.txt").write_text("keep")
    res = evade("export", drive, "--to", "raw", "-o", out)
    assert res.code == 2 and f"{out}: exists; give --force to replace it" in res.err
    assert [p.name for p in out.iterdir()] == ["mine.txt"]
    assert evade("export", drive, "--to", "raw", "-o", out, "--force").code == 0
    assert (out / "export.json").exists() and not (out / "mine.txt").exists()


@pytest.mark.parametrize("args, message", [
    (("--to", "raw", "--with-ubx"), "--with-ubx, --gnss-from and --no-attach are options of --to ros2"),
    (("--to", "ros2", "--with-pps"), "--with-pps, --can-format and --can-layout are options of --to raw"),
    (("--to", "raw", "--can-format", "mf4"), "'mf4' is not one of"),
    (("--to", "zip",), "'zip' is not one of"),
])
def test_usage_errors_exit_2_and_write_nothing(evade, drive, tmp_path, args, message):
    out = tmp_path / "out"
    res = evade("export", drive, "-o", out, *args)
    assert res.code == 2 and message in res.err
    assert list(tmp_path.iterdir()) == []


def test_missing_drive_exit_2(evade, tmp_path):
    res = evade("export", tmp_path / "nope.mcap", "--to", "raw", "-o", tmp_path / "car")
    assert res.code == 2 and "does not exist" in res.err
