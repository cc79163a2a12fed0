"""The drive container: DriveWriter -> DriveReader round trip, damage tolerance, ROS 2 bags."""

from __future__ import annotations

import hashlib
import json
import re
import struct
from collections import Counter
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from mcap.reader import make_reader
from mcap.writer import IndexType, Writer

from evade.errors import FormatError
from evade.formats import mcap as fm
from evade.formats import ncom

ROSBAGS = ["cdr_test_0.mcap", "only_topics.mcap", "talker.mcap", "wbag_0.mcap"]


def make_drive(path: Path, seconds: float = 20.0, chunk_size: int = 64 * 1024) -> list[tuple[str, int, bytes]]:
    """A small drive in the DRIVE-FORMAT layout; returns the messages written (topic, t_ns, data)."""
    rng = np.random.default_rng(7)
    written: list[tuple[str, int, bytes]] = []
    with fm.DriveWriter(path, chunk_size=chunk_size) as w:
        ubx, pps, can, oxts = (w.channel(t) for t in ("/gnss/ubx", "/gnss/pps", "/can/vehicle", "/oxts/ncom"))
        n = int(seconds * 100)
        ref = pd.DataFrame({"gps_time_s": 1.43e9 + np.arange(n) * 0.01, "lat": np.full(n, 0.886),
                            "lon": np.full(n, 0.106), "height": np.full(n, 200.0)})
        packets = ncom.encode_ncom(ref)
        for k in range(n):
            t = 1_000_000_000 + k * 10_000_000
            items = [(can, "/can/vehicle", t + 1000, rng.integers(0, 256, 16 * (1 + k % 3), dtype=np.uint8).tobytes()),
                     (oxts, "/oxts/ncom", t + 2000, packets[k])]
            if k % 10 == 0:
                items.insert(0, (ubx, "/gnss/ubx", t, rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes()))
            if k % 100 == 50:
                items.append((pps, "/gnss/pps", t + 3000, b"{}"))
            for cid, topic, tt, data in items:
                w.write(cid, tt, data)
                written.append((topic, tt, data))
        w.attach("vehicle.dbc", b'VERSION ""\nBO_ 1184 Bremse_3: 8 XXX\n')
        w.attach("profile.toml", b"[vehicle]\nmass = 1700.0\n")
        w.attach("truth.parquet", bytes(range(256)) * 40)
        w.add_metadata("evade.drive", {"vehicle": "Passat CC", "scenario": "double lane change",
                                       "date": "2014-05-06", "simulated": "true"})
    return written


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    path = tmp_path_factory.mktemp("drive") / "drive.mcap"
    written = make_drive(path)
    return path, written


def test_round_trip_messages_attachments_metadata(drive):
    path, written = drive
    r = fm.DriveReader(path)
    assert r.has_summary and not r.problems["no_summary"]
    got = [(c.topic, t, d) for c, t, d in r.iter_messages()]
    assert got == sorted(written, key=lambda m: m[1])
    chans = {c.topic: c for c in r.channels}
    assert chans["/gnss/ubx"].message_encoding == "ubx"
    assert chans["/can/vehicle"].message_encoding == "socketcan"
    assert chans["/oxts/ncom"].message_encoding == "ncom"
    assert (chans["/gnss/pps"].message_encoding, chans["/gnss/pps"].schema_name) == ("json", "evade.Pps")
    assert json.loads(fm.PPS_SCHEMA)["title"] == "evade.Pps"
    counts = Counter(m[0] for m in written)
    assert {t: c.count for t, c in chans.items()} == dict(counts)
    att = r.attachments
    assert att["profile.toml"] == b"[vehicle]\nmass = 1700.0\n"
    assert att["truth.parquet"] == bytes(range(256)) * 40
    media = {a.name: a.media_type for a in r.attachment_info}
    assert media == {"vehicle.dbc": "text/x-dbc", "profile.toml": "application/toml",
                     "truth.parquet": "application/vnd.apache.parquet"}
    assert r.metadata["evade.drive"]["simulated"] == "true"
    # topic filter
    only = [(c.topic, t, d) for c, t, d in r.iter_messages(topics=["/gnss/pps"])]
    assert only == [m for m in sorted(written, key=lambda m: m[1]) if m[0] == "/gnss/pps"]


def test_independent_oracle_mcap_library_reads_the_same(drive):
    path, written = drive
    with open(path, "rb") as f:
        lib = [(ch.topic, m.log_time, m.data) for _, ch, m in make_reader(f).iter_messages(log_time_order=True)]
        f.seek(0)
        attachments = {a.name: a for a in make_reader(f).iter_attachments()}
    assert lib == [(c.topic, t, d) for c, t, d in fm.DriveReader(path).iter_messages()]
    assert all(a.create_time == 0 and a.log_time == 0 for a in attachments.values())


def test_summary_counts_times_rates(drive):
    path, written = drive
    s = fm.summary(path)
    ch = {c["topic"]: c for c in s["channels"]}
    assert ch["/oxts/ncom"]["rate_hz"] == pytest.approx(100.0)
    assert ch["/gnss/ubx"]["rate_hz"] == pytest.approx(10.0)
    assert ch["/gnss/pps"]["rate_hz"] == pytest.approx(1.0)
    for topic, c in ch.items():
        times = [t for tp, t, _ in written if tp == topic]
        assert c["first_s"] == pytest.approx(min(times) * 1e-9) and c["last_s"] == pytest.approx(max(times) * 1e-9)
        assert c["count"] == len(times)
    assert s["messages"] == len(written) and s["indexed"]
    assert {a["name"] for a in s["attachments"]} == {"vehicle.dbc", "profile.toml", "truth.parquet"}


def test_writer_is_deterministic_and_atomic(tmp_path):
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    make_drive(a, seconds=3)
    make_drive(b, seconds=3)
    assert hashlib.sha256(a.read_bytes()).digest() == hashlib.sha256(b.read_bytes()).digest()
    c = tmp_path / "c.mcap"
    w = fm.DriveWriter(c)
    w.write(w.channel("/gnss/ubx"), 1, b"x")
    assert not c.exists()  # nothing visible before close
    w.close()
    assert c.exists()
    with pytest.raises(RuntimeError):
        with fm.DriveWriter(tmp_path / "d.mcap") as w:
            w.write(w.channel("/gnss/ubx"), 1, b"x")
            raise RuntimeError("simulator failed")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.mcap", "b.mcap", "c.mcap"]
    with pytest.raises(ValueError):
        fm.DriveWriter(tmp_path / "e.mcap").add_channel("/lidar")


@pytest.mark.parametrize("fraction", [0.0, 0.02, 0.3, 0.55, 0.8, 0.97, 0.999])
def test_truncated_copies_read_what_is_there(drive, tmp_path, fraction):
    path, written = drive
    data = path.read_bytes()
    cut = 8 + int((len(data) - 8) * fraction) if fraction else 9
    p = tmp_path / "cut.mcap"
    p.write_bytes(data[:cut])
    r = fm.DriveReader(p)
    got = [(c.topic, t, d) for c, t, d in r.iter_messages()]
    full = sorted(written, key=lambda m: m[1])
    # what is read is exactly a prefix of the drive (chunks are in time order)
    assert got == full[:len(got)]
    prob = r.problems
    assert prob["no_summary"]
    assert prob["truncated_bytes"] + (cut - 8) <= len(data)
    if 0.02 <= fraction <= 0.8:
        assert prob["truncated_bytes"] > 0 and prob["unterminated"]
    assert sum(c.count for c in r.channels) == len(got)
    if fraction >= 0.97:  # only the summary section is gone
        assert len(got) == len(written)


@pytest.mark.parametrize("which", [0, 1, "middle", "last"])
def test_cut_inside_a_chunk_reports_lost_bytes_and_messages(drive, tmp_path, which):
    path, written = drive
    with open(path, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    k = {"middle": len(chunks) // 2, "last": len(chunks) - 1}.get(which, which)
    ci = chunks[k]
    cut = ci.chunk_start_offset + ci.chunk_length // 2
    p = tmp_path / "cut.mcap"
    p.write_bytes(path.read_bytes()[:cut])
    r = fm.DriveReader(p)
    got = list(r.iter_messages())
    prob = r.problems
    before = sum(1 for m in written if m[1] < ci.message_start_time)
    upto = sum(1 for m in written if m[1] <= ci.message_end_time)
    assert before <= len(got) < upto
    assert prob["truncated_bytes"] == cut - ci.chunk_start_offset
    assert prob["missing_bytes"] == ci.chunk_start_offset + ci.chunk_length - cut
    if k == 0 and not got:
        # a single-block zstd chunk yields nothing until complete, and nothing came before it
        assert prob["lost_estimate_basis"] == "none (lower bound)" and prob["lost_messages_estimate"] >= 1
    else:
        # read + estimated lost = the messages up to the end of the cut chunk (within 5 %)
        assert len(got) + prob["lost_messages_estimate"] == pytest.approx(upto, rel=0.05)


def test_lost_message_estimate_of_a_cut_chunk_is_close(tmp_path):
    p = tmp_path / "one_chunk.mcap"
    rng = np.random.default_rng(0)
    with fm.DriveWriter(p, chunk_size=8 * 2**20) as w:
        cid = w.channel("/can/vehicle")
        for k in range(50_000):
            w.write(cid, k * 1000, rng.integers(0, 256, 16, dtype=np.uint8).tobytes())
    data = p.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    r = fm.DriveReader(cut)
    n = sum(1 for _ in r.iter_messages())
    assert 0 < n < 50_000
    assert r.problems["recovered_from_cut_chunk"] == n
    assert abs(n + r.problems["lost_messages_estimate"] - 50_000) <= 50


@pytest.mark.parametrize("drop_summary", [False, True])
def test_corrupted_chunk_is_skipped_and_counted(drive, tmp_path, drop_summary):
    path, written = drive
    with open(path, "rb") as f:
        summ = make_reader(f).get_summary()
    chunks = sorted(summ.chunk_indexes, key=lambda c: c.chunk_start_offset)
    bad = chunks[1]
    data = bytearray(path.read_bytes())
    mid = bad.chunk_start_offset + bad.chunk_length // 2
    data[mid:mid + 8] = bytes(8)  # damage inside the compressed records
    if drop_summary:
        data = data[: chunks[-1].chunk_start_offset + chunks[-1].chunk_length]
    p = tmp_path / "damaged.mcap"
    p.write_bytes(bytes(data))
    r = fm.DriveReader(p)
    got = [(c.topic, t, d) for c, t, d in r.iter_messages()]
    assert r.problems["bad_chunks"] == 1
    lost = [m for m in written if bad.message_start_time <= m[1] <= bad.message_end_time]
    assert got == [m for m in sorted(written, key=lambda m: m[1]) if m not in lost]


def test_not_an_mcap_raises_format_error_naming_the_file(tmp_path):
    bad = tmp_path / "notes.mcap"
    bad.write_bytes(b"PK\x03\x04 this is a zip file")
    with pytest.raises(FormatError, match="notes.mcap.*not an MCAP"):
        fm.DriveReader(bad)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(FormatError, match="empty.mcap"):
        fm.DriveReader(empty)


def test_file_without_summary_or_index(tmp_path):
    p = tmp_path / "nosummary.mcap"
    with open(p, "wb") as f:
        w = Writer(f, index_types=IndexType.NONE, repeat_channels=False, repeat_schemas=False,
                   use_statistics=False, use_summary_offsets=False, chunk_size=2000)
        w.start()
        cid = w.register_channel("/oxts/ncom", "ncom", 0)
        fid = w.register_channel("/camera", "protobuf", 0)
        for k in range(500):
            w.add_message(cid, 1000 + k, bytes([k % 256]) * 72, 1000 + k)
            w.add_message(fid, 1000 + k, b"jpeg", 1000 + k)
        w.add_attachment(0, 0, "profile.toml", "application/toml", b"[nav]\n")
        w.add_metadata("evade.drive", {"simulated": "false"})
        w.finish()
    r = fm.DriveReader(p)
    assert not r.has_summary and r.problems["no_summary"] and not r.problems["unterminated"]
    ch = {c.topic: c for c in r.channels}
    assert ch["/oxts/ncom"].count == 500 and ch["/camera"].count == 500 and not ch["/camera"].supported
    msgs = list(r.iter_messages())
    assert [t for _, t, _ in msgs] == list(range(1000, 1500))
    assert r.problems["foreign_messages_skipped"] == 500
    assert r.attachments == {"profile.toml": b"[nav]\n"}
    assert r.metadata == {"evade.drive": {"simulated": "false"}}


def test_unchunked_file_with_summary(tmp_path):
    p = tmp_path / "unchunked.mcap"
    with open(p, "wb") as f:
        w = Writer(f, use_chunking=False)
        w.start()
        cid = w.register_channel("/gnss/ubx", "ubx", 0)
        for k in range(100):
            w.add_message(cid, k, b"\xb5\x62" + bytes([k]), k)
        w.finish()
    r = fm.DriveReader(p)
    assert [d for _, _, d in r.iter_messages()] == [b"\xb5\x62" + bytes([k]) for k in range(100)]
    assert r.channels[0].count == 100


# ---------------------------------------------------------------- ROS 2 (cdr)
SEP = "=" * 80 + "\n"
# std_msgs/Header and builtin_interfaces/Time as in ros2/common_interfaces and rcl_interfaces
HEADER_MSG = "builtin_interfaces/Time stamp\nstring frame_id\n"
TIME_MSG = "int32 sec\nuint32 nanosec\n"
# ros-drivers/ros_canopen can_msgs/msg/Frame.msg
FRAME_MSG = "std_msgs/Header header\nuint32 id\nbool is_rtr\nbool is_extended\nbool is_error\nuint8 dlc\nuint8[8] data\n"
# OxfordTechnicalSolutions/oxts_ros2_driver oxts_msgs/msg/Ncom.msg
NCOM_MSG = "std_msgs/Header header\nbyte[72] raw_packet\n"


def _msgdef(main: str) -> str:
    return main + SEP + "MSG: std_msgs/Header\n" + HEADER_MSG + SEP + "MSG: builtin_interfaces/Time\n" + TIME_MSG


@pytest.mark.parametrize("ncom_msg", [NCOM_MSG, NCOM_MSG.replace("byte[72]", "uint8[72]")])
def test_ros2_can_frame_and_ncom_are_converted(tmp_path, ncom_msg):
    from mcap_ros2.writer import Writer as Ros2Writer

    p = tmp_path / "ros2.mcap"
    ref = pd.DataFrame({"gps_time_s": 1.43e9 + np.arange(8) * 0.01, "lat": np.full(8, 0.88),
                        "lon": np.full(8, 0.1), "height": np.full(8, 100.0), "vel_n": np.arange(8.0)})
    packets = ncom.encode_ncom(ref)
    frames = [(0x4A0, False, False, False, 8, bytes(range(8))),
              (0x18EBFF00, True, False, False, 3, b"\x01\x02\x03\0\0\0\0\0"),
              (0x123, False, True, False, 0, bytes(8)),
              (0x20000004, False, False, True, 8, bytes([0, 4, 0, 0, 0, 0, 0, 0]))]
    with open(p, "wb") as f:
        w = Ros2Writer(f)
        s_can = w.register_msgdef("can_msgs/msg/Frame", _msgdef(FRAME_MSG))
        s_ncom = w.register_msgdef("oxts_msgs/msg/Ncom", _msgdef(ncom_msg))
        s_str = w.register_msgdef("std_msgs/msg/String", "string data\n")
        hdr = {"stamp": {"sec": 999, "nanosec": 5}, "frame_id": "can0"}
        for k, (i, ext, rtr, err, dlc, data) in enumerate(frames):
            w.write_message("/vehicle/can_rx", s_can, {"header": hdr, "id": i, "is_rtr": rtr, "is_extended": ext,
                                                       "is_error": err, "dlc": dlc, "data": data},
                            log_time=10_000 + k)
        for k, pkt in enumerate(packets):
            w.write_message("/oxts/ncom", s_ncom, {"header": hdr, "raw_packet": pkt}, log_time=20_000 + k)
        w.write_message("/chatter", s_str, {"data": "hello"}, log_time=30_000)
        w.finish()
    r = fm.DriveReader(p)
    ch = {c.topic: c for c in r.channels}
    assert (ch["/vehicle/can_rx"].message_encoding, ch["/vehicle/can_rx"].source_encoding) == ("socketcan", "cdr")
    assert ch["/oxts/ncom"].message_encoding == "ncom" and not ch["/chatter"].supported
    out = list(r.iter_messages())
    can = [(t, d) for c, t, d in out if c.topic == "/vehicle/can_rx"]
    assert [t for t, _ in can] == [10_000, 10_001, 10_002, 10_003]  # log_time, not the header stamp
    decoded = [struct.unpack("<IBBBB8s", d) for _, d in can]
    assert decoded[0] == (0x4A0, 8, 0, 0, 0, bytes(range(8)))
    assert decoded[1][0] == 0x18EBFF00 | fm.CAN_EFF_FLAG and decoded[1][1] == 3
    assert decoded[2][0] == 0x123 | fm.CAN_RTR_FLAG
    assert decoded[3][0] & fm.CAN_ERR_FLAG
    nc = [(t * 1e-9, d) for c, t, d in out if c.topic == "/oxts/ncom"]
    assert [d for _, d in nc] == packets
    res = ncom.decode_ncom(nc)
    np.testing.assert_allclose(res.table.vel_n, np.arange(8.0))
    assert r.problems["foreign_messages_skipped"] == 1 and r.problems["bad_cdr"] == 0


@pytest.mark.shared_files("name", ROSBAGS)
def test_real_rosbag2_files_foreign_channels_listed_and_skipped(shared_data, name):
    path = shared_data / "mcap" / "rosbag2" / name
    with open(path, "rb") as f:
        lib = Counter(ch.topic for _, ch, _ in make_reader(f).iter_messages())
    r = fm.DriveReader(path)
    chans = r.channels
    assert all(not c.supported and c.source_encoding == "cdr" for c in chans)
    assert {c.topic: c.count for c in chans if c.count > 0} == dict(lib)
    assert list(r.iter_messages()) == []
    assert r.problems["foreign_messages_skipped"] == sum(lib.values())
    assert Counter(c.topic for c, _, _ in r.iter_messages(include_foreign=True)) == lib
    s = fm.summary(path)
    assert s["messages"] == sum(lib.values())


def test_rosbag2_counts_match_the_manifest(shared_data):
    base = shared_data / "mcap" / "rosbag2"
    c = {ch.topic: ch for ch in fm.DriveReader(base / "cdr_test_0.mcap").channels}
    assert (c["/test_topic"].count, c["/test_topic"].schema_name) == (3, "test_msgs/msg/BasicTypes")
    assert (c["/array_topic"].count, c["/array_topic"].schema_name) == (4, "test_msgs/msg/Arrays")
    t = {ch.topic: ch.count for ch in fm.DriveReader(base / "talker.mcap").channels}
    assert t["/rosout"] == 10 and t["/topic"] == 10
    w = fm.DriveReader(base / "wbag_0.mcap").channels
    assert len(w) == 8 and sum(ch.count for ch in w) == 1246


def test_truncated_rosbag_never_raises(shared_data, tmp_path):
    data = (shared_data / "mcap" / "rosbag2" / "wbag_0.mcap").read_bytes()
    for frac in (0.1, 0.4, 0.7, 0.95):
        p = tmp_path / f"w{frac}.mcap"
        p.write_bytes(data[: int(len(data) * frac)])
        r = fm.DriveReader(p)
        n = sum(1 for _ in r.iter_messages(include_foreign=True))
        assert n <= 1246 and r.problems["no_summary"]
        assert sum(max(c.count, 0) for c in r.channels) == n


def test_random_damage_never_raises_anything_but_format_error(tmp_path):
    src = tmp_path / "src.mcap"
    make_drive(src, seconds=4, chunk_size=8000)
    data = src.read_bytes()
    rng = np.random.default_rng(11)
    with open(src, "rb") as f:
        att = [(a.offset, a.offset + a.length) for a in make_reader(f).get_summary().attachment_indexes]
    format_errors = 0
    for it in range(150):
        d = bytearray(data)
        hits = [int(rng.integers(0, len(d))) for _ in range(int(rng.integers(1, 6)))]
        for k in hits:
            d[k] = int(rng.integers(0, 256))
        if it % 3 == 0:
            d = d[: int(rng.integers(8, len(d)))]
        p = tmp_path / "damaged.mcap"
        p.write_bytes(bytes(d))
        try:
            r = fm.DriveReader(p)
            n = sum(1 for _ in r.iter_messages())
            assert n <= len(data)
            r.channels, r.metadata, r.problems, fm.summary(p)
            dict(r.attachments)
        except FormatError as e:  # bad magic, or an attachment record that is damaged
            assert str(p) in str(e)
            if re.search(r"attachment \S+ at offset \d+ damaged \(crc mismatch\)", str(e)):
                # the attachment CRC caught it: a byte inside that attachment really was changed
                assert any(lo <= k < hi for k in hits for lo, hi in att if d[k:k + 1] != data[k:k + 1]), str(e)
            else:
                format_errors += 1
    assert format_errors < 30


def test_channel_times_with_and_without_message_indexes(drive, tmp_path):
    path, written = drive
    first = {}
    last = {}
    for topic, t, _ in written:
        first.setdefault(topic, t)
        first[topic] = min(first[topic], t)
        last[topic] = max(last.get(topic, t), t)
    for c in fm.DriveReader(path).channels:  # from the message indexes
        assert (c.first_log_time_ns, c.last_log_time_ns) == (first[c.topic], last[c.topic])
    p = tmp_path / "chunk_index_only.mcap"
    with open(p, "wb") as f:
        w = Writer(f, index_types=IndexType.CHUNK, chunk_size=4000)
        w.start()
        cid = w.register_channel("/gnss/ubx", "ubx", 0)
        for k in range(300):
            w.add_message(cid, 5000 + 7 * k, bytes(50), 5000 + 7 * k)
        w.finish()
    s = fm.summary(p)  # falls back to reading the messages for the times
    (c,) = s["channels"]
    assert (c["first_s"], c["last_s"], c["count"]) == (5000e-9, (5000 + 7 * 299) * 1e-9, 300)
