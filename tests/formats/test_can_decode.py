"""formats.can decode against cantools' decode_message (independent oracle), frame by frame.

Every signal of every full-length frame must equal cantools' value (decode_choices=False,
scaling on); multiplexed signals that cantools does not return for a frame must be NaN.
"""

from __future__ import annotations

import copy
import math
import re

import cantools
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from evade.errors import FormatError
from evade.formats import can
from evade.runlog import RunLog

N_PER_MESSAGE = 300


@pytest.fixture(scope="module")
def vw_pq(shared_data):
    return can.load_dbc(shared_data / "dbc/opendbc/vw_pq.dbc")


def frames_for(message, data: np.ndarray, t0: float = 0.0, dlc=None) -> can.Frames:
    n = data.shape[0]
    return can.Frames(t0 + 0.01 * np.arange(n), np.full(n, message.frame_id),
                      np.full(n, bool(message.is_extended_frame)), np.zeros(n, bool),
                      np.zeros(n, bool), np.zeros(n, bool),
                      np.full(n, message.length) if dlc is None else dlc, data)


def random_payloads(rng, n: int, length: int) -> np.ndarray:
    data = np.zeros((n, 64), np.uint8)
    data[:, :length] = rng.integers(0, 256, (n, length), dtype=np.uint8)
    return data


def single_signal_oracle(message, signal):
    """A cantools Message holding only ``signal`` (unmultiplexed): the oracle for signals that
    cantools cannot decode as part of their message."""
    sig = copy.deepcopy(signal)
    sig.multiplexer_ids = None
    sig.multiplexer_signal = None
    sig.is_multiplexer = False
    return cantools.database.can.Message(frame_id=message.frame_id, name=message.name,
                                         length=message.length, signals=[sig], strict=False)


def tree_names(node) -> set:
    names = set()
    for item in node:
        if isinstance(item, str):
            names.add(item)
        else:
            for mux, branches in item.items():
                names.add(mux)
                for sub in branches.values():
                    names |= tree_names(sub)
    return names


OVERLAPPING = set()   # messages cantools cannot unpack at all (overlapping signals)
UNTREED = set()       # multiplexed signals cantools leaves out of its signal tree


def assert_equals_cantools(message, table, data: np.ndarray) -> tuple[int, set]:
    """Compare every signal of every frame with cantools; returns (frames cantools decoded as a
    whole or signal by signal, multiplexed (signal, mux value) pairs seen selected)."""
    decoded, branches = 0, set()
    by_name = {s.name: s for s in message.signals}
    cols = {name: table[name].to_numpy() for name in by_name}
    in_tree = tree_names(message.signal_tree)
    oracles = {}
    try:
        message.decode(bytes(message.length), decode_choices=False)
    except cantools.database.DecodeError as exc:
        if "unpacking failed" in str(exc):   # overlapping signals: check signal by signal
            OVERLAPPING.add(message.name)
            oracles = {s.name: single_signal_oracle(message, s) for s in message.signals}
    for s in message.signals:
        if s.name not in in_tree:           # e.g. vw_pq Motor_2: muxed, yet not in cantools' tree
            UNTREED.add((message.name, s.name))
            oracles[s.name] = single_signal_oracle(message, s)

    def selected(name, i) -> bool:
        sig = by_name[name]
        if sig.multiplexer_signal is None:
            return True
        if not selected(sig.multiplexer_signal, i):   # nested: the multiplexer itself is NaN
            return False
        return int(cols[sig.multiplexer_signal][i]) in (sig.multiplexer_ids or [])

    for i in range(data.shape[0]):
        payload = bytes(data[i, : message.length])
        ref = None
        if message.name not in OVERLAPPING:
            try:
                ref = message.decode(payload, decode_choices=False, scaling=True)
            except cantools.database.DecodeError:
                ref = None   # a multiplexer value that selects no branch: cantools refuses
        else:
            ref = {}
        for name, oracle in oracles.items():
            if ref is not None and selected(name, i):
                ref.update(oracle.decode(payload, decode_choices=False, scaling=True))
        if ref is None:
            for name, sig in by_name.items():
                if sig.multiplexer_signal is not None and not selected(name, i):
                    assert math.isnan(cols[name][i]), (message.name, name, i)
            continue
        decoded += 1
        for name in by_name:
            ours = cols[name][i]
            if name not in ref:
                assert not selected(name, i) and math.isnan(ours), (message.name, name, i, ours)
                continue
            assert selected(name, i), (message.name, name, i)
            if by_name[name].multiplexer_signal is not None:
                branches.add((name, int(cols[by_name[name].multiplexer_signal][i])))
            assert ours == ref[name], (message.name, name, i, ours, ref[name])
    return decoded, branches


def test_vw_pq_every_message_equals_cantools(vw_pq):
    rng = np.random.default_rng(20140101)
    all_branches = set()
    checked = 0
    for message in vw_pq.messages:
        if message.name == "Lenkhilfe_1":
            continue  # signals beyond its DBC length: cantools cannot decode it (own test below)
        data = random_payloads(rng, N_PER_MESSAGE, message.length)
        log = RunLog()
        tables = can.decode(vw_pq, frames_for(message, data), log)
        table = tables[message.name]
        assert list(table.columns) == ["t"] + [s.name for s in message.signals]
        assert len(table) == N_PER_MESSAGE
        decoded, branches = assert_equals_cantools(message, table, data)
        assert decoded > 0, message.name
        all_branches |= branches
        checked += 1
    assert checked == len(vw_pq.messages) - 1
    # messages with overlapping signals are checked signal by signal (Slave_1 is why the DBC
    # needs strict=False; Gate_Komf_1 is multiplexed as well)
    assert {"Slave_1", "Gate_Komf_1"} <= OVERLAPPING
    assert {m for m, _ in UNTREED} == {"Motor_2"}
    # the multiplexed lateral acceleration of Bremse_2 (0x5A0) was decoded in both branches
    assert ("Querbeschleunigung", 0) in all_branches and ("Timer", 1) in all_branches


def test_vw_pq_integer_and_scaled_dtypes(vw_pq):
    rng = np.random.default_rng(1)
    msg = vw_pq.get_message_by_name("Bremse_3")
    data = random_payloads(rng, 50, msg.length)
    table = can.decode(vw_pq, frames_for(msg, data), RunLog())["Bremse_3"]
    for s in msg.signals:
        if float(s.scale).is_integer() and float(s.offset).is_integer():
            assert table[s.name].dtype.kind in "iu", s.name   # value tables keep integer codes
        else:
            assert table[s.name].dtype == np.float64, s.name


def test_lenkhilfe_1_signals_beyond_dbc_length(vw_pq, shared_data):
    """vw_pq's Lenkhilfe_1 is 2 bytes long in the DBC but places signals up to byte 5. The oracle
    is cantools on the same DBC with the message declared 8 bytes long."""
    text = (shared_data / "dbc/opendbc/vw_pq.dbc").read_text(encoding="cp1252")
    text8, nsub = re.subn(r"(BO_ \d+ Lenkhilfe_1\s*:\s*)2(\s)", r"\g<1>8\2", text)
    assert nsub == 1
    oracle = cantools.database.load_string(text8, database_format="dbc", strict=False)
    msg8 = oracle.get_message_by_name("Lenkhilfe_1")
    msg = vw_pq.get_message_by_name("Lenkhilfe_1")
    rng = np.random.default_rng(7)
    data = random_payloads(rng, 200, 8)
    dlc = np.where(np.arange(200) % 2 == 0, 8, 2)
    data[dlc == 2, 2:] = 0
    log = RunLog()
    table = can.decode(vw_pq, frames_for(msg, data, dlc=dlc), log)["Lenkhilfe_1"]
    assert any(e.key == "can.signals_beyond_dbc_length" for e in log.events)
    for i in range(200):
        ref = msg8.decode(bytes(data[i, :8]), decode_choices=False)
        for s in msg.signals:
            fits = can._byte_span(s)[1] < dlc[i]
            if fits:
                assert table[s.name].iloc[i] == ref[s.name], (s.name, i)
            else:
                assert math.isnan(table[s.name].iloc[i]), (s.name, i)


def test_short_unknown_error_remote_frames_are_counted_and_skipped(vw_pq):
    rng = np.random.default_rng(3)
    msg = vw_pq.get_message_by_name("Bremse_3")
    n = 40
    data = random_payloads(rng, n, 8)
    dlc = np.full(n, 8)
    dlc[:5] = 6                      # 5 short frames
    ids = np.full(n, msg.frame_id)
    ids[5:8] = 0x7FF                 # 3 unknown ids
    err = np.zeros(n, bool)
    err[8:10] = True                 # 2 error frames
    rtr = np.zeros(n, bool)
    rtr[10:14] = True                # 4 remote frames
    ext = np.zeros(n, bool)
    ext[14] = True                   # extended id 0x4A0 is not the standard-id message 0x4A0
    ids[7] = msg.frame_id | 0x800    # an "11-bit" id above 0x7FF must not alias 0x4A0
    frames = can.Frames(np.arange(n) * 0.01, ids, ext, np.zeros(n, bool), err, rtr, dlc, data)
    log = RunLog()
    table = can.decode(vw_pq, frames, log, source="/can/vehicle")["Bremse_3"]
    assert len(table) == n - 5 - 3 - 2 - 4 - 1
    np.testing.assert_array_equal(table["t"].to_numpy(), frames.t[15:])
    assert log.counters["can.short_frames"] == 5
    assert log.counters["can.unknown_id_frames"] == 4
    assert log.counters["can.error_frames"] == 2
    assert log.counters["can.remote_frames"] == 4
    assert all("/can/vehicle" in e.message for e in log.warnings())
    assert any("Bremse_3" in e.message and "shorter" in e.message for e in log.warnings())


# --- synthetic DBC: CAN FD 64-byte payloads, Motorola/Intel, signed, floats, 64-bit, nested mux ----

@st.composite
def signal_layouts(draw, nbytes=64):
    """A random signal inside an ``nbytes`` payload: byte order, start, length, sign, scale."""
    big = draw(st.booleans())
    is_float = draw(st.integers(0, 9)) == 0
    length = draw(st.sampled_from([32, 64])) if is_float else draw(st.integers(1, 64))
    first = draw(st.integers(0, nbytes * 8 - length))      # network/LSB-first position
    if big:
        start = 8 * (first // 8) + 7 - first % 8             # DBC sawtooth MSB position
    else:
        start = first
    signed = (not is_float) and draw(st.booleans())
    if is_float:
        scale, offset = 1, 0
    else:
        scale, offset = draw(st.sampled_from([(1, 0), (1, -5), (3, 7), (0.01, 0), (0.125, -40.5),
                                              (-0.39, 99.45), (1e-7, 0)]))
    return start, length, "0" if big else "1", "-" if signed else "+", scale, offset, is_float


def dbc_text(layouts, length=64, frame_id=0x123) -> str:
    lines = ['VERSION ""', "", "BU_: ECU", "", f"BO_ {frame_id} FdTest: {length} ECU"]
    floats = []
    for i, (start, n, order, sign, scale, offset, is_float) in enumerate(layouts):
        lines.append(f' SG_ S{i} : {start}|{n}@{order}{sign} ({scale},{offset}) [0|0] "u{i}" ECU')
        if is_float:
            floats.append(f"SIG_VALTYPE_ {frame_id} S{i} : {1 if n == 32 else 2};")
    return "\n".join(lines + [""] + floats) + "\n"


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(layouts=st.lists(signal_layouts(), min_size=1, max_size=12), seed=st.integers(0, 2**32 - 1))
def test_fd_64_byte_random_layouts_equal_cantools(layouts, seed):
    check_random_layouts(layouts, seed, 64)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(layouts=st.lists(signal_layouts(8), min_size=1, max_size=12), seed=st.integers(0, 2**32 - 1))
def test_classic_8_byte_random_layouts_equal_cantools(layouts, seed):
    """8-byte messages take the fused (numba) path: the same oracle must hold."""
    check_random_layouts(layouts, seed, 8)


def check_random_layouts(layouts, seed, nbytes):
    db = can.load_dbc(dbc_text(layouts, length=nbytes))
    msg = db.messages[0]
    rng = np.random.default_rng(seed)
    data = random_payloads(rng, 64, nbytes)
    frames = frames_for(msg, data)
    frames.is_fd[:] = nbytes > 8
    table = can.decode(db, frames, RunLog())["FdTest"]
    # random layouts overlap, which cantools cannot unpack in one message: one oracle per signal
    oracles = {s.name: single_signal_oracle(msg, s) for s in msg.signals}
    cols = {name: table[name].to_numpy() for name in oracles}
    for i in range(data.shape[0]):
        for s in msg.signals:
            expected = oracles[s.name].decode(bytes(data[i, :nbytes]), decode_choices=False)[s.name]
            ours = cols[s.name][i]
            if s.is_float:
                np.testing.assert_equal(ours, expected)  # NaN == NaN, inf == inf, bit-exact
            elif isinstance(expected, int) and cols[s.name].dtype.kind == "f":
                # an integer-scaled field too wide for int64 arithmetic: nearest double
                assert abs(expected) > 2**53 or ours == expected, (s.name, i)
                assert ours == pytest.approx(expected, rel=2**-52), (s.name, i)
            else:
                assert ours == expected, (s, i, ours, expected)


NESTED_MUX_DBC = """VERSION ""

BU_: ECU

BO_ 1024 Nested: 8 ECU
 SG_ Top M : 0|2@1+ (1,0) [0|3] "" ECU
 SG_ Inner m1M : 8|2@1+ (1,0) [0|3] "" ECU
 SG_ A m0 : 16|16@1- (0.5,0) [0|0] "" ECU
 SG_ B m1 : 32|8@1+ (1,0) [0|0] "" ECU
 SG_ C m2 : 47|12@0- (0.1,-3) [0|0] "" ECU
 SG_ Plain : 56|8@1+ (1,0) [0|0] "" ECU

SG_MUL_VAL_ 1024 Inner Top 1-1;
SG_MUL_VAL_ 1024 B Inner 1-1, 3-3;
SG_MUL_VAL_ 1024 C Inner 2-2;
SG_MUL_VAL_ 1024 A Top 0-0;
"""


def test_nested_multiplexing_equals_cantools():
    db = can.load_dbc(NESTED_MUX_DBC, name="nested.dbc")
    msg = db.get_message_by_name("Nested")
    rng = np.random.default_rng(11)
    data = random_payloads(rng, 600, 8)
    table = can.decode(db, frames_for(msg, data), RunLog())["Nested"]
    decoded, branches = assert_equals_cantools(msg, table, data)
    assert decoded > 100
    assert {"A", "B", "C"} <= {name for name, _ in branches}
    top, inner = data[:, 0] & 3, data[:, 1] & 3
    assert np.isnan(table["B"].to_numpy()[top != 1]).all()           # Inner not selected
    assert np.isnan(table["C"].to_numpy()[(top == 1) & (inner != 2)]).all()
    assert not np.isnan(table["B"].to_numpy()[(top == 1) & ((inner == 1) | (inner == 3))]).any()


# --- real capture: SavvyCAN candump with the ThinkCity DBC ------------------------------------------

def test_savvycan_candump_with_thinkcity_equals_cantools(shared_data):
    folder = shared_data / "can/savvycan"
    db = can.load_dbc(folder / "ThinkCity.dbc")
    frames = can.read_can_log(folder / "candump.log")
    assert len(frames) == 12974
    log = RunLog()
    tables = can.decode(db, frames, log)
    by_key = {(m.frame_id, bool(m.is_extended_frame)): m for m in db.messages}
    n_checked = 0
    for i in range(len(frames)):
        msg = by_key.get((int(frames.can_id[i]), bool(frames.is_extended[i])))
        if msg is None or frames.dlc[i] < msg.length:
            continue
        ref = msg.decode(frames.payload(i), decode_choices=False)
        row = tables[msg.name]
        # rows of one message keep the frames' order: locate this frame by its ordinal
        ordinal = _ordinal(frames, msg, i)
        for name, expected in ref.items():
            assert row[name].iloc[ordinal] == expected, (msg.name, name, i)
        n_checked += 1
    assert n_checked > 100
    assert sum(len(t) for t in tables.values()) == n_checked
    known = sum(1 for i in range(len(frames))
                if (int(frames.can_id[i]), bool(frames.is_extended[i])) in by_key)
    assert log.counters["can.unknown_id_frames"] == len(frames) - known
    assert log.counters.get("can.short_frames", 0) == known - n_checked


_ORDINALS: dict = {}


def _ordinal(frames, msg, i) -> int:
    key = (id(frames), msg.frame_id, bool(msg.is_extended_frame))
    if key not in _ORDINALS:
        sel = (frames.can_id == msg.frame_id) & (frames.is_extended == bool(msg.is_extended_frame))
        sel &= frames.dlc >= msg.length
        _ORDINALS[key] = np.cumsum(sel) - 1
    return int(_ORDINALS[key][i])


# --- bad input --------------------------------------------------------------------------------

def test_bad_dbc_is_one_line_format_error_with_file_name(tmp_path):
    path = tmp_path / "broken.dbc"
    path.write_text('VERSION ""\n\nBO_ 100 M: 8 X\n SG_ a : 0|8@1+ (1,0 [0|0] "" X\n')
    with pytest.raises(FormatError) as info:
        can.load_dbc(path)
    text = str(info.value)
    assert "\n" not in text and "broken.dbc" in text and "line 4" in text


def test_dbc_errors_for_missing_file_and_empty_text(tmp_path):
    with pytest.raises(FormatError, match="nope.dbc: DBC file not found"):
        can.load_dbc(tmp_path / "nope.dbc")
    with pytest.raises(FormatError, match="bus.dbc"):
        can.load_dbc(b"this is not a dbc", name="bus.dbc")


def test_dbc_signal_units(vw_pq):
    units = can.dbc_signal_units(vw_pq)
    assert set(units) == {m.name for m in vw_pq.messages}
    msg = vw_pq.get_message_by_name("Bremse_3")
    assert units["Bremse_3"] == {s.name: (s.unit or "") for s in msg.signals}


def test_dbc_from_attachment_bytes_and_impossible_signal(shared_data):
    raw = (shared_data / "dbc/opendbc/vw_pq.dbc").read_bytes()   # as an MCAP attachment holds it
    db = can.load_dbc(raw, name="vehicle.dbc")
    assert len(db.messages) == 86
    assert db.get_message_by_name("Bremse_3").frame_id == 0x4A0
    text = 'VERSION ""\n\nBU_: X\n\nBO_ 5 Big: 64 X\n SG_ beyond : 600|16@1+ (1,0) [0|0] "" X\n'
    with pytest.raises(FormatError, match=r"big.dbc: signal Big.beyond .* beyond byte 63"):
        can.load_dbc(text, name="big.dbc")
