"""Damaged copies of a real sample drive (sample_logs/dlc_manual_1g.mcap) through open_drive: a
file cut inside an attachment, an attachment whose CRC fails, a damaged chunk with and without the
summary, a --dbc for a bus the drive lacks, the duration of foreign recordings. Offsets and counts
come from the mcap library (the oracle), never from evade's own reader."""

from __future__ import annotations

import io
import re
import struct
from collections import Counter
from pathlib import Path

import pytest
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import MessageIndex

from evade.errors import ConfigError
from evade.formats.drive import _format_can_id, open_drive

SAMPLE = Path(__file__).resolve().parents[2] / "sample_logs" / "dlc_manual_1g.mcap"


@pytest.fixture(scope="module")
def sample():
    """(bytes, summary, {channel id: topic}, per-topic message counts) of the sample drive."""
    data = SAMPLE.read_bytes()
    summ = make_reader(io.BytesIO(data)).get_summary()
    topics = {cid: ch.topic for cid, ch in summ.channels.items()}
    counts = Counter(ch.topic for _, ch, _ in make_reader(io.BytesIO(data)).iter_messages())
    return data, summ, topics, counts


@pytest.fixture(scope="module")
def full():
    return open_drive(SAMPLE)


def _chunk_counts(data: bytes, ci) -> dict[int, int]:
    """Messages per channel id of one chunk, from its MessageIndex records (mcap's parser)."""
    out = {}
    for cid, off in ci.message_index_offsets.items():
        (length,) = struct.unpack_from("<Q", data, off + 1)
        out[cid] = len(MessageIndex.read(ReadDataStream(io.BytesIO(data[off + 9:off + 9 + length]))).records)
    return out


def _warnings(d) -> list[str]:
    return [e.message for e in d.log.warnings()]


# ------------------------------------------------------------------------------------ truncation
def test_cut_inside_the_truth_attachment_says_the_rest_is_missing(sample, tmp_path):
    data, summ, topics, counts = sample
    (att,) = [a for a in summ.attachment_indexes if a.name == "truth.parquet"]
    cut = len(data) // 2
    assert att.offset < cut < att.offset + att.length  # the cut is inside truth.parquet
    p = tmp_path / "half.mcap"
    p.write_bytes(data[:cut])
    d = open_drive(p)
    (w,) = [m for m in _warnings(d) if "truncated" in m]
    assert f"the rest of the file is missing from offset {att.offset}" in w
    assert "unknown number of messages lost" in w and "attachment truth.parquet lost" in w
    assert "no message lost (an index" not in w
    c = d.info["container"]
    assert c["lost_messages_estimate"] is None and c["cut_record"] == "ATTACHMENT" and c["cut_offset"] == att.offset
    assert d.truth is None
    assert d.info["attachments_damaged"] == [{"name": "truth.parquet", "offset": att.offset,
                                              "reason": "cut by the end of the file"}]
    # per channel: what was read = the chunks wholly before the cut; the total is unknown
    before = Counter()
    for ci in summ.chunk_indexes:
        if ci.chunk_start_offset + ci.chunk_length <= cut:
            for cid, n in _chunk_counts(data, ci).items():
                before[topics[cid]] += n
    ch = {c["topic"]: c for c in d.info["channels"]}
    assert {t: c["messages_read"] for t, c in ch.items()} == {t: before[t] for t in counts}
    assert all(c["messages"] is None for c in ch.values())
    assert ch["/oxts/ncom"]["messages_read"] < counts["/oxts/ncom"]
    assert len(d.tables["reference"]) == before["/oxts/ncom"]


def test_cut_between_two_records_is_not_reported_as_complete(sample, tmp_path):
    """A file that ends exactly after a chunk (no DataEnd): the rest may be missing, and the
    warning says so instead of nothing."""
    data, summ, _, _ = sample
    (att,) = [a for a in summ.attachment_indexes if a.name == "truth.parquet"]
    p = tmp_path / "cut.mcap"
    p.write_bytes(data[:att.offset])  # the record before it (profile.toml) is complete
    d = open_drive(p)
    (w,) = [m for m in _warnings(d) if "truncated" in m]
    assert f"missing from offset {att.offset}" in w and "between two records" in w
    assert "unknown number of messages lost" in w
    assert d.info["container"]["lost_messages_estimate"] is None


# ------------------------------------------------------------------------------------ attachment
def test_damaged_truth_attachment_is_skipped_with_a_warning(sample, full, tmp_path):
    data, summ, _, _ = sample
    (att,) = [a for a in summ.attachment_indexes if a.name == "truth.parquet"]
    bad = bytearray(data)
    bad[400000:400008] = b"\xff" * 8
    assert att.offset < 400000 < att.offset + att.length
    p = tmp_path / "flip.mcap"
    p.write_bytes(bytes(bad))
    d = open_drive(p)
    assert d.truth is None and full.truth is not None
    assert [m for m in _warnings(d) if m == f"{p}: attachment truth.parquet at offset {att.offset} damaged "
            "(crc mismatch), skipped (no truth table; the drive itself is read)"]
    assert {k: len(v) for k, v in d.tables.items()} == {k: len(v) for k, v in full.tables.items()}
    assert d.info["attachments_damaged"][0]["reason"] == "crc mismatch"


# ------------------------------------------------------------------------------------ damaged chunk
@pytest.mark.parametrize("drop_summary", [False, True])
def test_damaged_chunk_names_offset_time_range_and_lost_messages(sample, full, tmp_path, drop_summary):
    data, summ, topics, counts = sample
    first = min(summ.chunk_indexes, key=lambda c: c.chunk_start_offset)
    bad = bytearray(data)
    bad[5000:5008] = b"\0" * 8
    assert first.chunk_start_offset < 5000 < first.chunk_start_offset + first.chunk_length
    if drop_summary:  # keep the data section up to its DataEnd record (13 bytes), drop the summary
        data_end = max(max(ci.message_index_offsets.values()) for ci in summ.chunk_indexes)
        (length,) = struct.unpack_from("<Q", data, data_end + 1)
        stop = data_end + 9 + length
        assert data[stop] == 0x0F  # DataEnd
        bad = bad[:stop + 13]
    p = tmp_path / "f5000.mcap"
    p.write_bytes(bytes(bad))
    d = open_drive(p)
    held = {topics[cid]: n for cid, n in _chunk_counts(data, first).items()}
    if drop_summary:
        # the Channel records of those channels were inside the damaged chunk: only ids are left
        held = {f"channel id {cid}": n for cid, n in _chunk_counts(data, first).items()}
    (w,) = [m for m in _warnings(d) if "damaged chunks" in m]
    assert w.startswith(f"{p}: 1 damaged chunks")
    assert (f"offset {first.chunk_start_offset} (t {first.message_start_time * 1e-9:.3f}.."
            f"{first.message_end_time * 1e-9:.3f} s; ") in w
    for topic, n in held.items():
        assert f"{topic} {n}" in w
    (det,) = d.info["container"]["bad_chunk_details"]
    assert det["messages"] == held and det["offset"] == first.chunk_start_offset
    ch = {c["topic"]: c for c in d.info["channels"]}
    assert "gnss" not in d.tables and "imu" not in d.tables
    assert len(d.tables["vehicle"]) == len(full.tables["vehicle"])
    if not drop_summary:
        for topic, n in counts.items():
            assert ch[topic]["messages_read"] == n - held.get(topic, 0), topic
            assert ch[topic]["messages"] == n  # the summary's count
        assert len(d.tables["commands"]) == counts["/can/testrig"] - held["/can/testrig"]
    else:
        # channels defined only in the damaged chunk are unknown; their later messages are
        # skipped and counted, and the warning says why
        assert set(ch) == {"/can/vehicle", "/oxts/ncom"}
        assert all(c["messages"] is None for c in ch.values())
        assert ch["/oxts/ncom"]["messages_read"] == counts["/oxts/ncom"]
        later = counts["/can/testrig"] - held["channel id 4"]
        assert d.info["container"]["unknown_channel_messages"] == later
        assert [m for m in _warnings(d) if f"{later} messages of channels whose Channel record" in m]
        assert "commands" not in d.tables
    assert not [m for m in _warnings(d) if "truncated" in m]


# ------------------------------------------------------------------------------------ duration
def test_duration_is_the_span_of_the_messages(sample, full):
    _, summ, _, _ = sample
    st = summ.statistics
    assert full.info["duration_s"] == pytest.approx((st.message_end_time - st.message_start_time) * 1e-9, abs=1e-9)


@pytest.mark.shared_files("name", ["talker.mcap", "cdr_test_0.mcap", "wbag_0.mcap"])
def test_duration_of_foreign_recordings(shared_data, name):
    path = shared_data / "mcap" / "rosbag2" / name
    with open(path, "rb") as f:
        times = [m.log_time for _, _, m in make_reader(f).iter_messages()]
    d = open_drive(path)
    assert d.tables == {}
    assert d.info["duration_s"] == pytest.approx((max(times) - min(times)) * 1e-9, abs=1e-9)
    if name == "talker.mcap":
        assert d.info["duration_s"] > 4.0


# ------------------------------------------------------------------------------------ --dbc
def test_dbc_for_a_bus_the_drive_lacks_is_a_usage_error(tmp_path):
    dbc = tmp_path / "vw_pq.dbc"
    dbc.write_text('VERSION ""\n', encoding="utf-8")
    with pytest.raises(ConfigError) as e:
        open_drive(SAMPLE, dbc_overrides={"vehcle": str(dbc)})
    msg = str(e.value)
    assert e.value.exit_code == 2 and "\n" not in msg
    assert f"--dbc vehcle={dbc}" in msg and "no CAN bus 'vehcle'" in msg
    assert "its buses: imu, testrig, vehicle" in msg and "did you mean --dbc vehicle=" in msg


def test_can_ids_as_a_user_reads_them():
    assert _format_can_id(0x7FF) == "0x7FF"
    assert _format_can_id(0x18EBFF00 | (1 << 32)) == "0x18EBFF00 (ext)"
    assert not re.search(r"[0-9A-F]x\b", _format_can_id(0x18EBFF00 | (1 << 32)))


# ------------------------------------------------------------------------------------ NCOM batch B
def test_ncom_batch_b_damage_keeps_batch_a_rows_that_consumers_do_not_use_as_positions(tmp_path):
    """Packets whose batch B (navigation, checksum 2) is damaged keep their batch A rows (time,
    accelerations, rates) with NaN navigation in `reference`, one warning counts them, and the
    m-frame reference (what nav metrics and dy_ref use) is the one of the intact rows: the NaN
    rows are never positions, even the row at the manoeuvre start t0."""
    import numpy as np
    import pandas as pd

    from evade.formats import mcap as fm
    from evade.formats import ncom
    from evade.nav import reference_m_frame
    from evade.profile import defaults

    n = 400
    k = np.arange(n)
    ref = pd.DataFrame({"gps_time_s": 1.4364e9 + k * 0.01, "lat": 0.8860 + k * 1e-8, "lon": 0.1060 + k * 2e-8,
                        "height": np.full(n, 120.0), "vel_n": np.full(n, 10.0), "vel_e": np.full(n, 12.0),
                        "vel_d": np.zeros(n), "roll": np.full(n, 0.01), "pitch": np.full(n, -0.02),
                        "heading": np.full(n, 0.87), "f_x": np.full(n, 0.5), "f_y": np.full(n, -0.2),
                        "f_z": np.full(n, -9.81), "w_x": np.zeros(n), "w_y": np.zeros(n), "w_z": np.full(n, 0.05),
                        "nav_status": np.full(n, 4)})
    packets = ncom.encode_ncom(ref)
    damaged = [50, 200, 201, 333]
    for i in damaged:
        b = bytearray(packets[i])
        b[40] ^= 0x5A  # altitude bytes: checksum 2 (and 3) fail, checksum 1 holds
        packets[i] = bytes(b)
    p = tmp_path / "ncom_b.mcap"
    with fm.DriveWriter(p) as w:
        cid = w.channel("/oxts/ncom")
        for i, pkt in enumerate(packets):
            w.write(cid, 1_000_000_000 + i * 10_000_000, pkt)
    d = open_drive(p)
    table = d.tables["reference"]
    assert len(table) == n
    bad = table.index.isin(damaged)
    assert table.loc[bad, ["lat", "lon", "height", "vel_n", "heading"]].isna().all().all()
    assert table.loc[~bad, ["lat", "lon", "height", "vel_n", "heading"]].notna().all().all()
    np.testing.assert_allclose(table.loc[bad, "w_z"], 0.05, atol=1e-5)  # batch A kept
    assert d.info["ncom"]["problems"]["batch_b_discarded"] == len(damaged)
    assert [m for m in _warnings(d) if m.startswith(f"/oxts/ncom: {len(damaged)} packets with a damaged batch B")]
    t0 = float(table["t"].iloc[200])  # the manoeuvre start falls on a damaged row
    prof = defaults()
    m_all = reference_m_frame(table, t0, prof)
    m_ok = reference_m_frame(table.loc[~bad], t0, prof)
    got = m_all.set_index("t").loc[m_ok["t"]]
    np.testing.assert_allclose(got["x_m"].to_numpy(), m_ok["x_m"].to_numpy(), atol=1e-9, equal_nan=True)
    np.testing.assert_allclose(got["y_m"].to_numpy(), m_ok["y_m"].to_numpy(), atol=1e-9, equal_nan=True)
    assert np.isfinite(m_ok["x_m"].to_numpy()[m_ok["t"].to_numpy() > t0]).all()
