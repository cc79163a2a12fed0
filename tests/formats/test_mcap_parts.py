"""The pieces of the drive reader on their own: records, the summary check, reading through the
chunk indexes, salvage of a file without summary, attachments. The oracle is what the writer was
given and the mcap library's own reading of the same file."""

from __future__ import annotations

import struct

import pytest
from mcap.reader import make_reader
from mcap.records import Channel

from evade.errors import FormatError
from evade.formats.mcap import DriveWriter
from evade.formats.mcap.attachments import Attachments, read_attachment
from evade.formats.mcap.catalog import Catalog
from evade.formats.mcap.chunks import ChunkIndexReader
from evade.formats.mcap.index import read_summary, summary_fits
from evade.formats.mcap.layout import AttachmentInfo
from evade.formats.mcap.records import REC_HDR, ChunkRecords, decompress
from evade.formats.mcap.salvage import RecordScan


def _write(path, n=400, chunk_size=2048, compression="none"):
    """Two channels, messages interleaved by log time; returns [(topic, t, data)]."""
    written = []
    with DriveWriter(path, chunk_size=chunk_size, compression=compression) as w:
        a, b = w.channel("/gnss/ubx"), w.channel("/oxts/ncom")
        for k in range(n):
            cid, topic = (a, "/gnss/ubx") if k % 3 else (b, "/oxts/ncom")
            data = struct.pack("<I", k) * 5
            w.write(cid, 1000 + 10 * k, data)
            written.append((topic, 1000 + 10 * k, data))
        w.attach("profile.toml", b"[vehicle]\nmass = 1500.0\n")
    return written


def _summary(path):
    with open(path, "rb") as f:
        return make_reader(f).get_summary()


def test_chunk_records_stop_at_the_last_complete_record():
    msg = REC_HDR.pack(0x05, 22 + 3) + struct.pack("<HIQQ", 1, 0, 77, 77) + b"abc"
    recs = ChunkRecords(msg + msg[:-2])          # the second message is cut
    assert [(c, t, bytes(d)) for c, t, d in recs.messages] == [(1, 77, b"abc")]
    assert recs.complete_bytes == len(msg)


def test_decompress_refuses_a_bogus_size():
    with pytest.raises(FormatError, match="claims"):
        decompress("zstd", b"\0" * 10, 10**9)
    with pytest.raises(FormatError, match="unsupported chunk compression 'brotli'"):
        decompress("brotli", b"x", 1)


def test_summary_read_and_checked_against_the_file(tmp_path):
    p = tmp_path / "d.mcap"
    _write(p)
    s = read_summary(p)
    assert s is not None and summary_fits(s, p.stat().st_size)
    assert not summary_fits(s, s.chunk_indexes[-1].chunk_start_offset + 5)   # a shorter file
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(p.read_bytes()[:-30])
    assert read_summary(cut) is None                                         # no footer


def test_chunk_index_reader_merges_and_skips_a_damaged_chunk(tmp_path):
    p = tmp_path / "d.mcap"
    written = _write(p)
    s = _summary(p)
    assert len(s.chunk_indexes) > 4
    cat = Catalog(channels=dict(s.channels), schemas=dict(s.schemas))
    reader = ChunkIndexReader(p, p.stat().st_size, cat, s.chunk_indexes)
    got = list(reader.log_time_order(None))
    assert [(t, bytes(d)) for _, t, d in got] == [(t, d) for _, t, d in written]
    assert sorted(reader.file_order(None)) == sorted(got)
    # overwrite the data of the second chunk: its CRC fails
    bad = s.chunk_indexes[1]
    raw = bytearray(p.read_bytes())
    mid = bad.chunk_start_offset + bad.chunk_length // 2
    raw[mid:mid + 8] = b"\xff" * 8
    p.write_bytes(bytes(raw))
    cat = Catalog()
    reader = ChunkIndexReader(p, p.stat().st_size, cat, s.chunk_indexes)
    got = list(reader.log_time_order(None))
    (detail,) = cat.bad_chunk_details.values()
    assert detail["offset"] == bad.chunk_start_offset and cat.problems["bad_chunks"] == 1
    assert (detail["start_ns"], detail["end_ns"]) == (bad.message_start_time, bad.message_end_time)
    assert sum(detail["messages"].values()) == len(written) - len(got) > 0
    assert reader.times_from_message_indexes()   # the indexes themselves are intact


def test_record_scan_salvages_a_cut_file(tmp_path):
    p = tmp_path / "d.mcap"
    written = _write(p, compression="zstd")
    cut = tmp_path / "cut.mcap"
    data = p.read_bytes()
    s = _summary(p)
    mid = s.chunk_indexes[3]
    cut.write_bytes(data[:mid.chunk_start_offset + mid.chunk_length // 2])   # inside the 4th chunk
    cat = Catalog()
    scan = RecordScan(cut, cut.stat().st_size, cat, list_attachments=True)
    msgs = [m for kind, item in scan.records() if kind == "messages" for m in item]
    assert [(t, bytes(d)) for _, t, d in msgs] == [(t, d) for _, t, d in written[:len(msgs)]]
    p_ = cat.problems
    assert p_["unterminated"] and p_["cut_record"] == "CHUNK" and p_["cut_offset"] == mid.chunk_start_offset
    # chunk_length counts the record's 9-byte header: what is there and what is missing of it
    assert (p_["truncated_bytes"], p_["missing_bytes"]) == (mid.chunk_length // 2, mid.chunk_length - mid.chunk_length // 2)
    assert p_["lost_messages_estimate"] >= 1
    assert {c.topic for c in cat.channels.values()} == {"/gnss/ubx", "/oxts/ncom"}
    assert all(isinstance(c, Channel) for c in cat.channels.values())
    assert cat.attachment_info == []   # the attachment came after the cut


def test_attachments_read_lazily_and_checked(tmp_path):
    p = tmp_path / "d.mcap"
    _write(p)
    s = _summary(p)
    (a,) = s.attachment_indexes
    infos = [AttachmentInfo(a.name, a.media_type, a.data_size, a.log_time, a.offset)]
    size = p.stat().st_size
    assert read_attachment(p, size, infos, "profile.toml") == b"[vehicle]\nmass = 1500.0\n"

    class Counting:
        attachment_info = infos
        calls = 0

        def read_attachment(self, name):
            Counting.calls += 1
            return read_attachment(p, size, infos, name)

    view = Attachments(Counting())
    assert list(view) == ["profile.toml"] and Counting.calls == 0
    assert view["profile.toml"] == view["profile.toml"] and Counting.calls == 1
    with pytest.raises(KeyError):
        view["truth.parquet"]
    raw = bytearray(p.read_bytes())
    k = a.offset + a.length - 10          # inside the attachment's data
    raw[k] ^= 0xFF
    p.write_bytes(bytes(raw))
    with pytest.raises(FormatError, match=rf"attachment profile.toml at offset {a.offset} damaged \(crc mismatch\)"):
        read_attachment(p, size, infos, "profile.toml")
