"""encode(): the inverse of decode, checked by round trips and against cantools' encoder."""

from __future__ import annotations

import math

import cantools
import numpy as np
import pytest

from evade.errors import DataError
from evade.formats import can
from evade.runlog import RunLog

N = 200


@pytest.fixture(scope="module")
def vw_pq(shared_data):
    return can.load_dbc(shared_data / "dbc/opendbc/vw_pq.dbc")


def raw_interval(s) -> tuple[int, int] | None:
    """Raw values whose physical value lies inside both the bit field and the DBC [min|max]."""
    lo, hi = can._raw_limits(s)
    if s.minimum is not None and s.maximum is not None and s.maximum > s.minimum:
        a = (s.minimum - s.offset) / s.scale
        b = (s.maximum - s.offset) / s.scale
        a, b = min(a, b), max(a, b)
        lo, hi = max(lo, math.ceil(a - 1e-9)), min(hi, math.floor(b + 1e-9))
    return (lo, hi) if lo <= hi else None


def random_physical(rng, message, n):
    """Physical values on the signal's raw grid, inside its range, plus the raw values."""
    values, raws = {}, {}
    for s in message.signals:
        iv = raw_interval(s)
        if iv is None:
            continue
        lo, hi = iv
        raw = rng.integers(lo, hi, n, endpoint=True, dtype=np.int64) if hi > lo else np.full(n, lo)
        if s.multiplexer_signal is None and s.is_multiplexer:
            ids = sorted({i for x in message.signals if x.multiplexer_signal == s.name
                          for i in (x.multiplexer_ids or [])})
            if ids:   # select a branch in every frame
                raw = rng.choice(np.asarray(ids, dtype=np.int64), n)
        raws[s.name] = raw
        values[s.name] = raw * s.scale + s.offset
    return values, raws


def overlapping(message) -> bool:
    """Two signals that can be present in the same frame share a bit (not invertible)."""
    def positions(s):   # both byte orders in LSB-first numbering
        if s.byte_order == "little_endian":
            return set(range(s.start, s.start + s.length))
        first = can._network_msb(s)
        return {8 * (p // 8) + 7 - p % 8 for p in range(first, first + s.length)}

    sigs = message.signals
    for i, a in enumerate(sigs):
        for b in sigs[i + 1:]:
            if a.multiplexer_signal is not None and a.multiplexer_signal == b.multiplexer_signal \
                    and not set(a.multiplexer_ids or []) & set(b.multiplexer_ids or []):
                continue   # different branches of one multiplexer never coexist
            if positions(a) & positions(b):
                return True
    return False


def test_round_trip_every_vw_pq_message(vw_pq):
    rng = np.random.default_rng(42)
    skipped = set()
    for message in vw_pq.messages:
        if overlapping(message):   # e.g. Slave_1: one bit belongs to two signals
            skipped.add(message.name)
            continue
        values, raws = random_physical(rng, message, N)
        t = 0.02 * np.arange(N)
        frames = can.encode(vw_pq, message.name, t, values)
        assert len(frames) == N and (frames.dlc == message.length).all()
        assert (frames.can_id == message.frame_id).all()
        table = can.decode(vw_pq, frames, RunLog())[message.name]
        np.testing.assert_array_equal(table["t"].to_numpy(), t)
        for s in message.signals:
            if s.name not in values:
                continue
            got = table[s.name].to_numpy()
            sel = ~np.isnan(got.astype(float))
            if s.multiplexer_signal is None and can._byte_span(s)[1] < message.length:
                assert sel.all(), (message.name, s.name)
            np.testing.assert_allclose(got[sel], values[s.name][sel], rtol=1e-12, atol=1e-12,
                                       err_msg=f"{message.name}.{s.name}")
    assert "Slave_1" in skipped and len(skipped) <= 6, skipped


def test_bytes_equal_cantools_encoder(vw_pq):
    rng = np.random.default_rng(43)
    compared = 0
    for message in vw_pq.messages:
        if message.name in {"Slave_1", "Fahrwerk_1", "PSG_1", "Gate_Komf_1", "Lenkhilfe_1", "Motor_2"}:
            continue  # overlapping / out-of-length / untreed signals: cantools cannot encode them
        values, _ = random_physical(rng, message, 30)
        frames = can.encode(vw_pq, message, np.zeros(30), values)
        tree = message.signal_tree
        for i in range(30):
            row = {name: float(v[i]) for name, v in values.items()}
            wanted = _tree_signals(tree, row)
            for s in message.signals:   # cantools needs every signal of the selected branches
                if s.name in wanted and s.name not in row:
                    row[s.name] = s.raw_initial * s.scale + s.offset if s.raw_initial else s.offset
            ref = message.encode({k: row[k] for k in wanted}, scaling=True, padding=False,
                                 strict=False)
            assert bytes(frames.data[i, : message.length]) == ref, (message.name, i)
            compared += 1
    assert compared > 70 * 30


def _tree_signals(node, row) -> set:
    names = set()
    for item in node:
        if isinstance(item, str):
            names.add(item)
        else:
            for mux, branches in item.items():
                names.add(mux)
                names |= _tree_signals(branches.get(int(row.get(mux, 0)), []), row)
    return names


def test_rounding_and_clipping(vw_pq):
    msg = vw_pq.get_message_by_name("Bremse_3")      # wheel speeds, 0.01 km/h steps
    s = msg.get_signal_by_name("Radgeschw__VL_4_1")
    lo, hi = raw_interval(s)
    phys_max = hi * s.scale + s.offset
    v = np.array([12.344, 12.346, -5.0, 1e9, np.nan])
    frames = can.encode(vw_pq, msg, np.arange(5.0), {s.name: v})
    got = can.decode(vw_pq, frames, RunLog())["Bremse_3"][s.name].to_numpy()
    step = s.scale
    assert got[0] == pytest.approx(round(12.344 / step) * step)
    assert got[1] == pytest.approx(round(12.346 / step) * step)
    assert got[2] == pytest.approx(max(s.minimum if s.minimum is not None else 0, s.offset))
    assert got[3] == pytest.approx(phys_max)       # clipped to the DBC / bit range
    initial = (s.raw_initial or 0) * s.scale + s.offset
    assert got[4] == pytest.approx(initial)        # NaN: the DBC initial value


def test_signed_motorola_saturates_at_bit_range():
    db = can.load_dbc('VERSION ""\n\nBU_: X\n\nBO_ 300 M: 8 X\n'
                      ' SG_ s : 7|12@0- (0.5,0) [0|0] "" X\n'
                      ' SG_ u : 20|3@1+ (1,0) [0|0] "" X\n', name="m.dbc")
    frames = can.encode(db, "M", np.zeros(4), {"s": np.array([-5000, -3.26, 1023.4, 5000]),
                                               "u": np.array([-1, 3, 7, 99])})
    table = can.decode(db, frames, RunLog())["M"]
    np.testing.assert_array_equal(table["s"].to_numpy(), [-1024.0, -3.5, 1023.5, 1023.5])
    np.testing.assert_array_equal(table["u"].to_numpy(), [0, 3, 7, 7])
    ref = cantools.database.load_string(
        'VERSION ""\n\nBU_: X\n\nBO_ 300 M: 8 X\n SG_ s : 7|12@0- (0.5,0) [0|0] "" X\n'
        ' SG_ u : 20|3@1+ (1,0) [0|0] "" X\n', strict=False).get_message_by_name("M")
    assert bytes(frames.data[1, :8]) == ref.encode({"s": -3.5, "u": 3}, padding=False)


def test_multiplexed_bremse_2(vw_pq):
    msg = vw_pq.get_message_by_name("Bremse_2")
    mux = np.array([0, 1, 0, 1])
    frames = can.encode(vw_pq, "Bremse_2", np.arange(4.0), {
        "Querbeschl__TimerTic": mux, "Querbeschleunigung": np.array([0.5, 0.5, -1.0, -1.0]),
        "Timer": np.array([4.0, 4.0, 8.0, 8.0])})
    table = can.decode(vw_pq, frames, RunLog())["Bremse_2"]
    q, timer = table["Querbeschleunigung"].to_numpy(), table["Timer"].to_numpy()
    np.testing.assert_allclose(q[mux == 0], [0.5, -1.0])
    assert np.isnan(q[mux == 1]).all() and np.isnan(timer[mux == 0]).all()
    np.testing.assert_allclose(timer[mux == 1], [4.0, 8.0])
    for i in range(4):
        ref = msg.decode(bytes(frames.data[i, :8]), decode_choices=False)
        assert ("Timer" in ref) == (mux[i] == 1)


def test_fd_message_through_socketcan():
    db = can.load_dbc('VERSION ""\n\nBU_: X\n\nBO_ 2147484000 Big: 64 X\n'
                      ' SG_ first : 0|16@1- (0.01,0) [0|0] "m" X\n'
                      ' SG_ wide : 388|64@0+ (1,0) [0|0] "" X\n'
                      ' SG_ last : 500|12@1+ (1,0) [0|0] "" X\n', name="fd.dbc")
    msg = db.get_message_by_name("Big")
    assert msg.is_extended_frame
    rng = np.random.default_rng(9)
    wide = rng.integers(0, 2**63, 50, dtype=np.uint64).astype(np.float64)
    values = {"first": rng.integers(-3000, 3000, 50) * 0.01, "wide": wide,
              "last": rng.integers(0, 4096, 50)}
    frames = can.encode(db, "Big", np.arange(50) * 1e-3, values)
    assert frames.is_fd.all() and (frames.dlc == 64).all() and frames.is_extended.all()
    back = can.parse_socketcan(can.to_socketcan(frames))
    table = can.decode(db, back, RunLog())["Big"]
    np.testing.assert_allclose(table["first"].to_numpy(), values["first"], atol=1e-9)
    np.testing.assert_array_equal(table["last"].to_numpy(), values["last"])
    np.testing.assert_array_equal(table["wide"].to_numpy().astype(np.float64), wide)


def test_encode_errors(vw_pq):
    with pytest.raises(DataError, match="Bremse_3: signals not in the DBC message: nope"):
        can.encode(vw_pq, "Bremse_3", np.zeros(2), {"nope": np.zeros(2)})
    with pytest.raises(DataError, match="3 values for 2 frame times"):
        can.encode(vw_pq, "Bremse_3", np.zeros(2), {"Radgeschw__VL_4_1": np.zeros(3)})
    with pytest.raises(DataError, match="not in the DBC"):
        can.encode(vw_pq, "NoSuchMessage", np.zeros(2), {})
