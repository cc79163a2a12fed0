"""`evade info` on damaged and foreign drives (the user's dogfood cases): exit codes, the one-line
warnings, the channel list with messages read vs the summary, and the column layout."""

from __future__ import annotations

import io
import re
from pathlib import Path

import pytest
from mcap.reader import make_reader

SAMPLE = Path(__file__).resolve().parents[2] / "sample_logs" / "dlc_manual_1g.mcap"



def _damaged_copy(data: bytes, tmp_path: Path, name: str, offset: int, patch: bytes) -> Path:
    """A copy of the sample drive with ``patch`` written at byte ``offset``."""
    bad = bytearray(data)
    bad[offset:offset + len(patch)] = patch
    p = tmp_path / name
    p.write_bytes(bytes(bad))
    return p

def _channel_lines(out: str) -> dict[str, str]:
    lines = out.splitlines()
    start = lines.index("channels:") + 1
    end = lines.index("tables:")
    return {ln.split()[0]: ln for ln in lines[start:end]}


@pytest.fixture(scope="module")
def sample():
    data = SAMPLE.read_bytes()
    return data, make_reader(io.BytesIO(data)).get_summary()


def test_info_on_a_half_file(sample, evade, tmp_path):
    data, summ = sample
    p = tmp_path / "half.mcap"
    p.write_bytes(data[:len(data) // 2])
    r = evade("info", p)
    assert r.code == 0, r.err
    (w,) = [ln for ln in r.err_lines if ln.startswith("[warning] formats.mcap:")]
    (att,) = [a for a in summ.attachment_indexes if a.name == "truth.parquet"]
    assert f"missing from offset {att.offset}" in w and "unknown number of messages lost" in w
    assert f"damaged: truth.parquet at offset {att.offset} (cut by the end of the file)" in r.out
    ch = _channel_lines(r.out)
    assert re.search(r"\b51 msgs read, total unknown", ch["/oxts/ncom"]), ch["/oxts/ncom"]


def test_info_on_a_damaged_attachment(sample, evade, tmp_path):
    data, _ = sample
    p = _damaged_copy(data, tmp_path, "flip.mcap", 400000, b"\xff" * 8)
    r = evade("info", p)
    assert r.code == 0, r.err
    assert "internal error" not in r.err
    assert [ln for ln in r.err_lines if "attachment truth.parquet at offset" in ln and "(crc mismatch), skipped" in ln]
    # import writes the drive (without truth) and says so too
    r = evade("import", p, "-o", tmp_path / "o")
    assert r.code == 0, r.err
    assert (tmp_path / "o" / "reference.parquet").exists()


def test_info_on_a_damaged_chunk_shows_read_vs_summary(sample, evade, tmp_path):
    data, summ = sample
    p = _damaged_copy(data, tmp_path, "f5000.mcap", 5000, b"\0" * 8)
    r = evade("info", p)
    assert r.code == 0, r.err
    (w,) = [ln for ln in r.err_lines if "damaged chunks" in ln]
    assert "offset 36 (t 1000.000..1024.000 s; /gnss/ubx 428, /gnss/pps 25, /can/imu 2400, /can/testrig 1333 messages)" in w
    ch = _channel_lines(r.out)
    assert re.search(r"\b0 of 428 msgs read", ch["/gnss/ubx"])
    assert re.search(r"\b1067 of 2400 msgs read", ch["/can/testrig"])
    assert re.search(r"\b2401 msgs$", ch["/oxts/ncom"])


def test_dbc_for_an_absent_bus_exits_2(evade, tmp_path):
    dbc = tmp_path / "vw_pq.dbc"
    dbc.write_text('VERSION ""\n', encoding="utf-8")
    r = evade("info", SAMPLE, "--dbc", f"vehcle={dbc}")
    assert r.code == 2 and r.out == ""
    assert len(r.err_lines) == 1 and r.err_lines[0].startswith("evade: error: --dbc vehcle=")
    assert "its buses: imu, testrig, vehicle" in r.err_lines[0]


def test_duration_of_a_foreign_recording(shared_data, evade):
    r = evade("info", shared_data / "mcap" / "rosbag2" / "talker.mcap")
    assert r.code == 0, r.err
    assert re.search(r"MB, 4\.5 s\)", r.out.splitlines()[0]), r.out.splitlines()[0]


def test_cdr_channels_long_schemas_and_extended_ids(builders, evade, tmp_path):
    """A ROS 2 recording with can_msgs/msg/Frame on /can/vehicle (one extended id the DBC does not
    know) and a channel with a long schema name: the encoding column says cdr->socketcan, the
    count column stays aligned, the unknown extended id reads 0x18EBFF00 (ext)."""
    from mcap_ros2.writer import Writer as Ros2Writer

    sep = "=" * 80 + "\n"
    header = "builtin_interfaces/Time stamp\nstring frame_id\n"
    frame = "std_msgs/Header header\nuint32 id\nbool is_rtr\nbool is_extended\nbool is_error\nuint8 dlc\nuint8[8] data\n"
    msgdef = frame + sep + "MSG: std_msgs/Header\n" + header + sep + "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
    p = tmp_path / "ros_can.mcap"
    with open(p, "wb") as f:
        w = Ros2Writer(f)
        s_can = w.register_msgdef("can_msgs/msg/Frame", msgdef)
        s_long = w.register_msgdef("diagnostic_msgs_extended/msg/VeryLongDiagnosticStatusArray", "string data\n")
        hdr = {"stamp": {"sec": 1, "nanosec": 0}, "frame_id": "can0"}
        for k in range(20):
            w.write_message("/can/vehicle", s_can, {"header": hdr, "id": 0x18EBFF00, "is_rtr": False, "is_extended": True,
                                                    "is_error": False, "dlc": 8, "data": bytes(8)},
                            log_time=1_000_000_000 + k * 10_000_000)
        w.write_message("/diagnostics", s_long, {"data": "ok"}, log_time=1_000_000_000)
        w.finish()
    dbc = tmp_path / "vehicle.dbc"
    dbc.write_text(builders.dbc_text("vehicle"), encoding="utf-8")
    r = evade("info", p, "--dbc", f"vehicle={dbc}")
    assert r.code == 0, r.err
    ch = _channel_lines(r.out)
    assert ch["/can/vehicle"].split()[1] == "cdr->socketcan"
    # the count column ends at the same place on every channel line
    ends = {ln.index(" msgs") for ln in ch.values()}
    assert len(ends) == 1, ch
    assert [ln for ln in r.err_lines if "frames with 1 ids not in the DBC skipped: 0x18EBFF00 (ext)" in ln], r.err
    assert not re.search(r"0x[0-9A-F]+x\b", r.err)
    # the same frames on a ROS-style topic
    q = tmp_path / "ros_can_rx.mcap"
    with open(q, "wb") as f:
        w = Ros2Writer(f)
        s_can = w.register_msgdef("can_msgs/msg/Frame", msgdef)
        for k in range(5):
            w.write_message("/vehicle/can_rx", s_can, {"header": hdr, "id": 0x4A0, "is_rtr": False, "is_extended": False,
                                                       "is_error": False, "dlc": 8, "data": bytes(8)}, log_time=k)
        w.finish()
    r = evade("info", q)
    assert r.code == 0, r.err
    assert [ln for ln in r.err_lines if "channel /vehicle/can_rx: no DBC attached" in ln], r.err
    # the bus of a ROS 2 CAN topic is its last segment (docs/drive-format.md), or [channels.topics]
    r = evade("info", q, "--dbc", f"vehcle={dbc}")
    assert r.code == 2 and "its buses: can_rx" in r.err
    r = evade("--json", "info", q, "--dbc", f"can_rx={dbc}")
    assert r.code == 0, r.err
    import json
    assert json.loads(r.out)["can"]["can_rx"]["frames"] == 5
    r = evade("--json", "info", q, "--dbc", f"vehicle={dbc}", "--set", 'channels.topics."/vehicle/can_rx"=can:vehicle')
    assert r.code == 0, r.err
    assert json.loads(r.out)["can"]["vehicle"]["frames"] == 5


@pytest.mark.parametrize("name", ["profile.toml", "vehicle.dbc"])
def test_damaged_profile_or_dbc_attachment_is_one_line_error(sample, evade, tmp_path, name):
    data, summ = sample
    (att,) = [a for a in summ.attachment_indexes if a.name == name]
    mid = att.offset + att.length // 2
    p = _damaged_copy(data, tmp_path, "att.mcap", mid, bytes([data[mid] ^ 0xFF]))
    r = evade("info", p)
    assert r.code == 1 and r.out == "" and len(r.err_lines) == 1, r.err
    assert r.err_lines[0].startswith(f"evade: error: {p}: attachment {name} at offset {att.offset} damaged (crc mismatch)")
    if name == "vehicle.dbc":
        assert r.err_lines[0].endswith("give the DBC with --dbc vehicle=FILE")
