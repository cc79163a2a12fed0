"""The chunk-by-chunk reading of a drive (formats/mcap/batches.py, DriveReader.iter_batches):
the same messages as the message-by-message reading, found through the chunks' message indexes
only when they describe the bytes exactly, and never more than one chunk's messages held."""

from __future__ import annotations

import numpy as np
import pytest

from evade.formats import drive as drive_fmt
from evade.formats import mcap as mcap_fmt
from evade.formats.bounded import open_bounded
from evade.formats.decoders import REGISTRY, ChannelDecoder
from evade.formats.decoders import payloads as payloads_mod
from evade.formats.decoders import socketcan as socketcan_dec
from evade.formats.mcap import batches as batches_mod
from evade.formats.mcap import chunks as chunks_mod
from evade.formats.mcap.records import REC_HDR, decompress_chunk_body

from .test_drive_blocks import _write_drive


def _per_channel(pairs):
    out: dict[str, list] = {}
    for topic, t, data in pairs:
        out.setdefault(topic, []).append((t, bytes(data)))
    return out


def _interleaved_drive(path, n=3000):
    """Two channels whose messages alternate inside every chunk, with payloads of varying
    length, a channel registered in the middle of the data and log times that go back."""
    rng = np.random.default_rng(2)
    w = mcap_fmt.DriveWriter(path, chunk_size=2048)
    a = w.add_channel("/x/a", "json", schema_name="t.A")
    b = w.add_channel("/x/b", "json", schema_name="t.B")
    c = None
    for k in range(n):
        t = 10**9 + k * 1000 - (500 if k % 7 == 3 else 0)
        w.write(a if k % 2 else b, t, bytes(rng.integers(0, 256, int(rng.integers(0, 40)), dtype=np.uint8)))
        if k == n // 2:
            c = w.add_channel("/x/c", "json", schema_name="t.C")
        if c is not None and k % 5 == 0:
            w.write(c, t, b"{}")
    w.close()
    return path


@pytest.mark.parametrize("maker", ["shuffled", "interleaved"])
def test_batches_hold_the_messages_of_the_file_order_reading(tmp_path, maker):
    path = (_write_drive(tmp_path / "d.mcap", seconds=3.0, shuffle_chunks=True) if maker == "shuffled"
            else _interleaved_drive(tmp_path / "d.mcap"))
    r = mcap_fmt.DriveReader(path)
    filed = [(c.topic, t, d) for c, t, d in r.iter_messages(log_time_order=False, include_foreign=True)]
    counts = dict(r.read_counts)
    r2 = mcap_fmt.DriveReader(path)
    batched = [(c.topic, t, d) for c, b in r2.iter_batches(include_foreign=True) for t, d in b.messages()]
    assert _per_channel(batched) == _per_channel(filed)
    assert r2.read_counts == counts and len(batched) == len(filed) > 1000


def _chunk(path, k):
    """(decompressed chunk, its parsed message indexes) of the k-th chunk of a file."""
    r = mcap_fmt.DriveReader(path)
    ci = sorted(r._index.chunk_indexes, key=lambda c: c.chunk_start_offset)[k]
    with open_bounded(path) as f:
        f.seek(ci.chunk_start_offset)
        data = f.read(ci.chunk_length + ci.message_index_length)
    _, length = REC_HDR.unpack_from(data, 0)
    _, buf = decompress_chunk_body(data[9:9 + length], partial=False)
    return buf, batches_mod.parse_message_indexes(data[ci.chunk_length:])


def test_the_message_index_is_used_only_when_it_describes_the_bytes(tmp_path):
    path = _interleaved_drive(tmp_path / "d.mcap")
    buf, index = _chunk(path, 3)
    found = batches_mod.indexed_batches(buf, index, None)
    assert found is not None                          # the writer's indexes are exact
    walked = batches_mod.batches_of_messages(mcap_fmt.records.ChunkRecords(buf).messages)
    assert {b.channel_id: list(b.messages()) for b in found[0]} == \
        {b.channel_id: sorted(b.messages(), key=lambda m: m[0]) for b in walked}

    def damaged(edit):
        idx = {cid: pairs.copy() for cid, pairs in index.items()}
        edit(idx)
        return batches_mod.indexed_batches(buf, idx, None)

    cid = sorted(index)[0]

    def drop_one(idx):
        idx[cid] = idx[cid][1:]

    def shift_offset(idx):
        idx[cid]["o"][2] += 1

    def wrong_time(idx):
        idx[cid]["t"][1] += 1

    def other_channel(idx):
        idx[cid + 100] = idx.pop(cid)

    def past_the_end(idx):
        idx[cid]["o"][0] = len(buf) + 5

    for edit in (drop_one, shift_offset, wrong_time, other_channel, past_the_end):
        assert damaged(edit) is None, edit.__name__


def test_a_damaged_message_index_falls_back_to_the_record_walk(tmp_path, monkeypatch):
    path = _interleaved_drive(tmp_path / "d.mcap")
    expect = _per_channel((c.topic, t, d) for c, t, d in
                          mcap_fmt.DriveReader(path).iter_messages(log_time_order=False, include_foreign=True))
    real = batches_mod.parse_message_indexes

    def shifted(region):   # every offset one byte off: no chunk's index matches its bytes
        idx = real(region)
        return {c: np.array([(t, o + 1) for t, o in p], dtype=p.dtype) for c, p in idx.items()} if idx else idx

    monkeypatch.setattr(chunks_mod, "parse_message_indexes", shifted)
    got = [(c.topic, t, d) for c, b in mcap_fmt.DriveReader(path).iter_batches(include_foreign=True)
           for t, d in b.messages()]
    assert _per_channel(got) == expect


def test_payloads_extend_equals_append_per_message():
    rng = np.random.default_rng(5)
    one, many = payloads_mod.Payloads(), payloads_mod.Payloads()
    t0 = 10**9
    for k in range(6):   # batches of one channel, the fourth one earlier than the third
        n = int(rng.integers(1, 30))
        times = t0 + 10**6 * (k if k != 3 else 1) + np.sort(rng.integers(0, 10**5, n))
        msgs = [(7, int(t), bytes(rng.integers(0, 256, int(rng.integers(0, 20)), dtype=np.uint8))) for t in times]
        (b,) = batches_mod.batches_of_messages(msgs)
        for lt, data in b.messages():
            one.append(lt * 1e-9, data)
        half = len(b) // 2
        many.extend(b, 0, half)
        many.extend(b, half)
    assert not one.ordered and not many.ordered
    for x, y in zip(one.arrays(), many.arrays()):
        assert (bytes(x) == bytes(y)) if isinstance(x, bytearray) else np.array_equal(x, y)


def test_import_reads_one_chunk_at_a_time_and_holds_bounded_blocks(tmp_path, monkeypatch):
    """The decoders get each chunk's messages as soon as that chunk is read (a bound on what the
    reader holds: the messages of one chunk), and the CAN decoder never holds more frames than
    one block (plus the frames of one message) before it decodes them."""
    path = _write_drive(tmp_path / "d.mcap", seconds=4.0)
    r = mcap_fmt.DriveReader(path)
    with open_bounded(path) as f:
        per_chunk = max(sum(r._index.message_index_counts(f, ci).values()) for ci in r._index.chunk_indexes)
    loaded = []
    real_load = chunks_mod.ChunkIndexReader.load_chunk_batches

    def counting(self, f, ci, wanted):
        loaded.append(ci.chunk_start_offset)
        return real_load(self, f, ci, wanted)

    monkeypatch.setattr(chunks_mod.ChunkIndexReader, "load_chunk_batches", counting)
    seen: list[tuple[int, int]] = []   # (chunks loaded when a batch arrived, its messages)

    class Probe(ChannelDecoder):
        name = "probe"

        def add_batch(self, channel, batch):
            seen.append((len(loaded), len(batch)))

    block = 50
    monkeypatch.setattr(socketcan_dec, "CAN_BLOCK_FRAMES", block)
    held = []
    real_flush = socketcan_dec.SocketcanDecoder._flush

    def flush(self, bus):
        held.append(self.frames_in_block[bus])
        return real_flush(self, bus)

    monkeypatch.setattr(socketcan_dec.SocketcanDecoder, "_flush", flush)
    with REGISTRY.registered(Probe, first_topics=("/oxts/ncom",)):
        d = drive_fmt.open_drive(path)
    assert len(d.tables["imu"]) == 400 and "reference" not in d.tables
    assert len(loaded) == len(r._index.chunk_indexes) > 10
    # the NCOM packets come in several chunks, each one's batch before the next chunk is read
    assert len(seen) > 3 and sum(n for _, n in seen) == 400 and all(n <= per_chunk for _, n in seen)
    ks = [k for k, _ in seen]
    assert all(b > a for a, b in zip(ks, ks[1:]))
    assert max(held) <= block and sum(held) == d.info["can"]["imu"]["frames"] + d.info["can"]["vehicle"]["frames"]


def test_open_drive_tables_do_not_depend_on_how_the_chunks_are_split(tmp_path, monkeypatch):
    """The drive's tables through the message indexes (whole chunks per batch) equal those of
    the record walk, and those of batches of one message each (as the message-by-message
    reading handed them), with CAN blocks of a few frames."""
    from .test_drive_blocks import _assert_tables_equal

    path = _write_drive(tmp_path / "d.mcap", seconds=3.0, shuffle_chunks=True)
    monkeypatch.setattr(socketcan_dec, "CAN_BLOCK_FRAMES", 29)
    indexed = drive_fmt.open_drive(path)
    with monkeypatch.context() as m:
        m.setattr(chunks_mod, "parse_message_indexes", lambda region: None)
        walked = drive_fmt.open_drive(path)
    real = mcap_fmt.DriveReader.iter_batches

    def one_by_one(self, *a, **k):
        for ch, b in real(self, *a, **k):
            for i in range(len(b)):
                yield ch, batches_mod.MessageBatch(b.channel_id, b.log_time_ns[i:i + 1], b.buf,
                                                   b.starts[i:i + 1], b.ends[i:i + 1])

    monkeypatch.setattr(mcap_fmt.DriveReader, "iter_batches", one_by_one)
    single = drive_fmt.open_drive(path)
    assert {"imu", "vehicle", "reference", "gnss"} <= set(indexed.tables)
    for other in (walked, single):
        _assert_tables_equal(other, indexed)
        assert other.info["can"] == indexed.info["can"] and other.info["ncom"] == indexed.info["ncom"]
