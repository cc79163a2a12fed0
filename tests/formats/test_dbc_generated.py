"""formats.can's DBC decoding and encoding against cantools on a VW-PQ-like DBC written here: the
siblings of the vw_pq.dbc tests of test_can_decode.py and test_can_encode.py, which skip without
../shared. The DBC has what makes the real one hard: unsigned magnitudes with a separate sign bit
(Lenkhilfe_3, Bremse_5), a multiplexed lateral acceleration (Bremse_2), overlapping signals that
need strict=False (Slave_1), signals beyond the message's DBC length (Lenkhilfe_1), Motorola
signals, an extended id, value tables and cp1252 comments. The layouts of Bremse_3, Lenkhilfe_3
and Bremse_5 are those of the sample vehicle DBC (formats/dbc), which follows the VW PQ platform.

Frames come from cantools' encoder (``db.encode_message``) and from random payloads; the expected
values are cantools' decode of the same bytes."""

from __future__ import annotations

import copy
import math

import cantools
import numpy as np
import pytest

from evade.formats import can
from evade.runlog import RunLog

VW_PQ_LIKE = """VERSION "evade test: VW PQ-like vehicle bus"

NS_ :

BS_:

BU_: Bremse Lenkhilfe Gateway Logger

BO_ 1184 Bremse_3: 8 Bremse
 SG_ Frei_Bremse_3_1 : 0|1@1+ (1,0) [0|0] "" Logger
 SG_ Radgeschw__VL_4_1 : 1|15@1+ (0.01,0) [0|327.67] "km/h" Logger
 SG_ Frei_Bremse_3_2 : 16|1@1+ (1,0) [0|0] "" Logger
 SG_ Radgeschw__VR_4_1 : 17|15@1+ (0.01,0) [0|327.67] "km/h" Logger
 SG_ Frei_Bremse_3_3 : 32|1@1+ (1,0) [0|0] "" Logger
 SG_ Radgeschw__HL_4_1 : 33|15@1+ (0.01,0) [0|327.67] "km/h" Logger
 SG_ Frei_Bremse_3_4 : 48|1@1+ (1,0) [0|0] "" Logger
 SG_ Radgeschw__HR_4_1 : 49|15@1+ (0.01,0) [0|327.67] "km/h" Logger

BO_ 208 Lenkhilfe_3: 6 Lenkhilfe
 SG_ LH3_Zaehler : 0|4@1+ (1,0) [0|15] "" Logger
 SG_ LH3_LM : 8|10@1+ (1,0) [0|1023] "" Logger
 SG_ LH3_LMSign : 18|1@1+ (1,0) [0|1] "" Logger
 SG_ LH3_BLW : 32|12@1+ (0.15,0) [0|614.25] "deg" Logger
 SG_ LH3_BLWSign : 44|1@1+ (1,0) [0|1] "" Logger
 SG_ LH3_BLWValid : 45|1@1+ (1,0) [0|1] "" Logger

BO_ 1192 Bremse_5: 8 Bremse
 SG_ BR5_Giergeschw : 0|14@1+ (0.01,0) [0|100] "Grad/s" Logger
 SG_ BR5_Vorzeichen : 15|1@1+ (1,0) [0|1] "" Logger
 SG_ BR5_Bremsdruck : 16|12@1+ (0.1,0) [0|409.5] "bar" Logger
 SG_ BR5_Druckvorz : 28|1@1+ (1,0) [0|1] "" Logger
 SG_ BR5_Druckvalid : 29|1@1+ (1,0) [0|1] "" Logger
 SG_ BR5_Zaehler : 52|4@1+ (1,0) [0|15] "" Logger
 SG_ BR5_Checksumme : 56|8@1+ (1,0) [0|255] "" Logger

BO_ 428 Bremse_8: 8 Bremse
 SG_ BR8_Checksumme : 0|8@1+ (1,0) [0|255] "" Logger
 SG_ BR8_Zaehler : 8|4@1+ (1,0) [0|15] "" Logger
 SG_ BR8_Laengsbeschl : 16|10@1+ (0.03125,-16) [-16|15.96875] "m/s2" Logger
 SG_ BR8_Querbeschl : 26|10@1- (0.03125,0) [-16|15.96875] "m/s2" Logger

BO_ 1440 Bremse_2: 8 Bremse
 SG_ Multiplex_Code_Bremse_2 M : 0|1@1+ (1,0) [0|1] "" Logger
 SG_ Querbeschleunigung m0 : 8|8@1+ (0.01,-1.27) [-1.27|1.28] "g" Logger
 SG_ Timer m1 : 8|16@1+ (0.04,0) [0|2621.4] "s" Logger
 SG_ mittlere_Raddrehzahl__Bremse_2 : 25|15@1+ (0.002,0) [0|65.278] "U/sec" Logger
 SG_ Laengsbeschleunigung m0 : 40|10@1+ (0.03125,-16) [-16|15.96875] "m/s2" Logger

BO_ 1056 Slave_1: 8 Gateway
 SG_ SL1_Status : 0|8@1+ (1,0) [0|255] "" Logger
 SG_ SL1_Modus : 7|4@1+ (1,0) [0|15] "" Logger
 SG_ SL1_Wert : 16|16@1- (0.5,0) [-16384|16383.5] "" Logger

BO_ 1344 Lenkhilfe_1: 2 Lenkhilfe
 SG_ LH1_Status : 0|8@1+ (1,0) [0|255] "" Logger
 SG_ LH1_Moment : 24|12@1+ (0.01,-20) [-20|20.95] "Nm" Logger
 SG_ LH1_Zaehler : 40|4@1+ (1,0) [0|15] "" Logger

BO_ 194 Lenkwinkel_1: 8 Lenkhilfe
 SG_ LW1_Lenkradwinkel : 7|15@0+ (0.04375,0) [0|1433.55] "deg" Logger
 SG_ LW1_Vorzeichen : 8|1@0+ (1,0) [0|1] "" Logger
 SG_ LW1_Geschw : 23|12@0- (0.5,0) [-1024|1023.5] "deg/s" Logger
 SG_ LW1_Zaehler : 51|4@0+ (1,0) [0|15] "" Logger

BO_ 2566844416 Diagnose_Ext: 8 Gateway
 SG_ DG_Wert : 0|32@1- (0.001,0) [-2147483.648|2147483.647] "" Logger
 SG_ DG_Code : 32|16@1+ (1,0) [0|65535] "" Logger

CM_ BO_ 1184 "Raddrehzahlen (Geschwindigkeitsmaß je Rad)";
CM_ SG_ 208 LH3_BLW "Lenkwinkel Betrag; Vorzeichen in LH3_BLWSign (1 = negativ, nach rechts)";
CM_ SG_ 1192 BR5_Bremsdruck "Hauptbremszylinderdruck, Betrag; Vorzeichen in BR5_Druckvorz";
VAL_ 208 LH3_BLWSign 0 "positiv" 1 "negativ" ;
VAL_ 1192 BR5_Druckvalid 0 "ungültig" 1 "gültig" ;
"""

MESSAGES = ("Bremse_3", "Lenkhilfe_3", "Bremse_5", "Bremse_8", "Bremse_2", "Slave_1", "Lenkhilfe_1",
            "Lenkwinkel_1", "Diagnose_Ext")
OVERLAPPING = {"Slave_1"}          # SL1_Status and SL1_Modus share bit 7: cantools cannot unpack it
BEYOND_LENGTH = {"Lenkhilfe_1"}    # signals up to byte 5 of a 2-byte message


@pytest.fixture(scope="module")
def db():
    return can.load_dbc(VW_PQ_LIKE.encode("cp1252"), name="vw_pq_like.dbc")


@pytest.fixture(scope="module")
def oracle_db():
    return cantools.database.load_string(VW_PQ_LIKE, database_format="dbc", strict=False)


def frames_for(message, data: np.ndarray, dlc=None, t0: float = 0.0) -> can.Frames:
    n = data.shape[0]
    return can.Frames(t0 + 0.01 * np.arange(n), np.full(n, message.frame_id),
                      np.full(n, bool(message.is_extended_frame)), np.zeros(n, bool), np.zeros(n, bool),
                      np.zeros(n, bool), np.full(n, message.length) if dlc is None else dlc, data)


def random_payloads(rng, n: int, length: int = 8) -> np.ndarray:
    data = np.zeros((n, 64), np.uint8)
    data[:, :length] = rng.integers(0, 256, (n, length), dtype=np.uint8)
    return data


def single_signal(message, signal, length=None):
    """A cantools Message holding only ``signal``, unmultiplexed: the oracle of one signal."""
    sig = copy.deepcopy(signal)
    sig.multiplexer_ids, sig.multiplexer_signal, sig.is_multiplexer = None, None, False
    return cantools.database.can.Message(frame_id=message.frame_id, name=message.name,
                                         length=length or message.length, signals=[sig], strict=False,
                                         is_extended_frame=message.is_extended_frame)


def expected_rows(message, data: np.ndarray, length: int) -> list[dict]:
    """cantools' physical values of every frame: the whole message where cantools can unpack it,
    signal by signal where signals overlap or lie beyond the DBC length; multiplexed signals only
    in the frames whose multiplexer selects them."""
    whole = message.name not in OVERLAPPING | BEYOND_LENGTH
    one = {s.name: single_signal(message, s, length) for s in message.signals}
    rows = []
    for i in range(data.shape[0]):
        payload = bytes(data[i, :length])
        if whole:
            rows.append(message.decode(payload, decode_choices=False, scaling=True))
            continue
        row = {}
        for s in message.signals:
            row[s.name] = one[s.name].decode(payload, decode_choices=False, scaling=True)[s.name]
        rows.append(row)
    return rows


def assert_table_equals(message, table, rows):
    assert list(table.columns) == ["t"] + [s.name for s in message.signals] and len(table) == len(rows)
    for s in message.signals:
        col = table[s.name].to_numpy()
        for i, row in enumerate(rows):
            if s.name in row:
                assert col[i] == row[s.name], (message.name, s.name, i, col[i], row[s.name])
            else:                                     # not selected by its multiplexer
                assert s.multiplexer_signal is not None and math.isnan(col[i]), (message.name, s.name, i)


def test_the_dbc_is_as_hard_as_the_real_one(db, oracle_db):
    assert sorted(m.name for m in db.messages) == sorted(MESSAGES)
    with pytest.raises(Exception):              # only strict=False loads it (cantools' own check)
        cantools.database.load_string(VW_PQ_LIKE, database_format="dbc", strict=True)
    assert db.get_message_by_name("Diagnose_Ext").is_extended_frame
    assert db.get_message_by_name("Bremse_2").is_multiplexed()
    assert oracle_db.get_message_by_name("Bremse_3").frame_id == 0x4A0


@pytest.mark.parametrize("name", [m for m in MESSAGES if m not in BEYOND_LENGTH])
def test_random_payloads_equal_cantools(db, oracle_db, name):
    rng = np.random.default_rng(sum(map(ord, name)))
    message = oracle_db.get_message_by_name(name)
    data = random_payloads(rng, 300, message.length)
    log = RunLog()
    table = can.decode(db, frames_for(message, data), log)[name]
    assert_table_equals(message, table, expected_rows(message, data, message.length))
    assert not log.warnings()


def _physical(message, rng, n):
    """Physical values on each signal's raw grid inside its [min|max], multiplexer branches alternating."""
    values = []
    for k in range(n):
        v = {}
        for s in message.signals:
            if s.is_multiplexer:
                v[s.name] = k % 2
                continue
            if s.multiplexer_ids is not None and (k % 2) not in s.multiplexer_ids:
                continue
            if s.minimum is None or s.maximum is None:        # [0|0]: the whole bit field
                lo, hi = (-(2 ** (s.length - 1)), 2 ** (s.length - 1) - 1) if s.is_signed else (0, 2 ** s.length - 1)
            else:
                lo, hi = sorted(((s.minimum - s.offset) / s.scale, (s.maximum - s.offset) / s.scale))
            raw = int(rng.integers(math.ceil(lo - 1e-9), math.floor(hi + 1e-9) + 1))
            v[s.name] = raw * s.scale + s.offset
        values.append(v)
    return values


@pytest.mark.parametrize("name", [m for m in MESSAGES if m not in OVERLAPPING | BEYOND_LENGTH])
def test_frames_from_cantools_encoder_decode_to_the_values_encoded(db, oracle_db, name):
    rng = np.random.default_rng(len(name))
    message = oracle_db.get_message_by_name(name)
    values = _physical(message, rng, 200)
    data = np.zeros((len(values), 64), np.uint8)
    for i, v in enumerate(values):
        data[i, :message.length] = np.frombuffer(oracle_db.encode_message(name, v, strict=False), np.uint8)
    table = can.decode(db, frames_for(message, data), RunLog())[name]
    rows = expected_rows(message, data, message.length)
    assert_table_equals(message, table, rows)
    for s in message.signals:
        got = table[s.name].to_numpy(np.float64)
        want = np.array([v.get(s.name, np.nan) for v in values], np.float64)
        np.testing.assert_allclose(got, want, rtol=0, atol=abs(s.scale) * 1e-6, err_msg=s.name)


def test_sign_bit_and_magnitude_give_the_signed_value(db, oracle_db):
    """Lenkhilfe_3 and Bremse_5 carry a magnitude and a sign bit (1 = negative): the decoded
    columns are the raw DBC values, and magnitude * (1 - 2 sign) is the signed angle / pressure."""
    m = oracle_db.get_message_by_name("Lenkhilfe_3")
    angles = np.round(np.linspace(-300, 300, 41) / 0.15) * 0.15
    data = np.zeros((len(angles), 64), np.uint8)
    for i, a in enumerate(angles):
        data[i, :6] = np.frombuffer(oracle_db.encode_message(
            "Lenkhilfe_3", {"LH3_Zaehler": i % 16, "LH3_LM": 0, "LH3_LMSign": 0, "LH3_BLW": abs(a),
                            "LH3_BLWSign": int(a < 0), "LH3_BLWValid": 1}), np.uint8)
    t = can.decode(db, frames_for(m, data), RunLog())["Lenkhilfe_3"]
    np.testing.assert_allclose(t["LH3_BLW"] * (1 - 2 * t["LH3_BLWSign"]), angles, atol=1e-9)
    assert t["LH3_BLWSign"].dtype.kind in "iu"           # a value table keeps the integer code


def test_integer_and_scaled_dtypes(db, oracle_db):
    msg = oracle_db.get_message_by_name("Bremse_5")
    data = random_payloads(np.random.default_rng(1), 50)
    table = can.decode(db, frames_for(msg, data), RunLog())["Bremse_5"]
    for s in msg.signals:
        if float(s.scale).is_integer() and float(s.offset).is_integer():
            assert table[s.name].dtype.kind in "iu", s.name
        else:
            assert table[s.name].dtype == np.float64, s.name


def test_signals_beyond_dbc_length(db):
    """Lenkhilfe_1 is 2 bytes in the DBC but places signals up to byte 5: the oracle is cantools on
    the same DBC with the message declared 8 bytes long; a 2-byte frame leaves them NaN."""
    oracle8 = cantools.database.load_string(VW_PQ_LIKE.replace("BO_ 1344 Lenkhilfe_1: 2", "BO_ 1344 Lenkhilfe_1: 8"),
                                            database_format="dbc", strict=False)
    msg8 = oracle8.get_message_by_name("Lenkhilfe_1")
    msg = db.get_message_by_name("Lenkhilfe_1")
    data = random_payloads(np.random.default_rng(7), 200, 8)
    dlc = np.where(np.arange(200) % 2 == 0, 8, 2)
    data[dlc == 2, 2:] = 0
    log = RunLog()
    table = can.decode(db, frames_for(msg, data, dlc=dlc), log)["Lenkhilfe_1"]
    assert any(e.key == "can.signals_beyond_dbc_length" for e in log.events)
    for i in range(200):
        ref = msg8.decode(bytes(data[i, :8]), decode_choices=False)
        for s in msg.signals:
            last_byte = (s.start + s.length - 1) // 8
            if last_byte < dlc[i]:
                assert table[s.name].iloc[i] == ref[s.name], (s.name, i)
            else:
                assert math.isnan(table[s.name].iloc[i]), (s.name, i)


def test_short_unknown_error_remote_frames_are_counted_and_skipped(db, oracle_db):
    msg = oracle_db.get_message_by_name("Bremse_3")
    n = 40
    data = random_payloads(np.random.default_rng(3), n)
    dlc = np.full(n, 8)
    dlc[:5] = 6
    ids = np.full(n, msg.frame_id)
    ids[5:8] = 0x7FF
    ids[7] = msg.frame_id | 0x800                 # an "11-bit" id above 0x7FF must not alias 0x4A0
    err = np.zeros(n, bool)
    err[8:10] = True
    rtr = np.zeros(n, bool)
    rtr[10:14] = True
    ext = np.zeros(n, bool)
    ext[14] = True                                # extended 0x4A0 is not the standard-id message
    frames = can.Frames(np.arange(n) * 0.01, ids, ext, np.zeros(n, bool), err, rtr, dlc, data)
    log = RunLog()
    table = can.decode(db, frames, log, source="/can/vehicle")["Bremse_3"]
    assert len(table) == n - 5 - 3 - 2 - 4 - 1
    np.testing.assert_array_equal(table["t"].to_numpy(), frames.t[15:])
    assert_table_equals(msg, table, expected_rows(msg, data[15:], 8))
    assert log.counters["can.short_frames"] == 5 and log.counters["can.unknown_id_frames"] == 4
    assert log.counters["can.error_frames"] == 2 and log.counters["can.remote_frames"] == 4
    assert all("/can/vehicle" in e.message for e in log.warnings())


def test_extended_id_message(db, oracle_db):
    msg = oracle_db.get_message_by_name("Diagnose_Ext")
    data = random_payloads(np.random.default_rng(5), 100)
    frames = frames_for(msg, data)
    assert frames.is_extended.all() and int(frames.can_id[0]) == 0x18FEF000
    table = can.decode(db, frames, RunLog())["Diagnose_Ext"]
    assert_table_equals(msg, table, expected_rows(msg, data, 8))
    std = can.Frames(frames.t, frames.can_id, np.zeros(100, bool), frames.is_fd, frames.is_error,
                     frames.is_remote, frames.dlc, frames.data)
    log = RunLog()
    tables = can.decode(db, std, log)             # the same id as a standard frame is another message
    assert len(tables.get("Diagnose_Ext", ())) == 0 and log.counters["can.unknown_id_frames"] == 100


def test_dbc_signal_units_and_attachment_bytes(db, oracle_db):
    units = can.dbc_signal_units(db)
    assert set(units) == set(MESSAGES)
    assert units["Bremse_3"] == {s.name: (s.unit or "") for s in oracle_db.get_message_by_name("Bremse_3").signals}
    assert units["Bremse_5"]["BR5_Bremsdruck"] == "bar"
    # as an MCAP attachment holds it: bytes in cp1252 (umlauts in comments and value tables)
    raw = VW_PQ_LIKE.encode("cp1252")
    assert b"\xfc" in raw                          # 'ü' in cp1252
    again = can.load_dbc(raw, name="vehicle.dbc")
    assert len(again.messages) == len(MESSAGES) and again.get_message_by_name("Bremse_3").frame_id == 0x4A0


# --------------------------------------------------------------------------------- encoding
@pytest.mark.parametrize("name", [m for m in MESSAGES if m not in OVERLAPPING | BEYOND_LENGTH])
def test_encode_bytes_equal_cantools_encoder(db, oracle_db, name):
    message = oracle_db.get_message_by_name(name)
    values = _physical(message, np.random.default_rng(len(name) + 1), 100)
    if message.is_multiplexed():
        values = [v for v in values if v["Multiplex_Code_Bremse_2"] == 0]
    cols = {s.name: np.array([v.get(s.name, np.nan) for v in values], float) for s in message.signals
            if all(s.name in v for v in values)}
    t = 0.01 * np.arange(len(values))
    frames = can.encode(db, name, t, cols)
    assert len(frames) == len(values)
    for i, v in enumerate(values):
        want = oracle_db.encode_message(name, {k: v[k] for k in cols}, strict=False, padding=False)
        assert frames.payload(i) == want, (name, i)
    # and the round trip
    table = can.decode(db, frames, RunLog())[name]
    for k, col in cols.items():
        np.testing.assert_allclose(table[k].to_numpy(float), col, atol=1e-9, err_msg=k)


# ------------------------------------------------------------------------- signal by signal
_ORACLE = cantools.database.load_string(VW_PQ_LIKE, database_format="dbc", strict=False)
_DECODED: dict = {}


def decoded(db, mode: str, name: str):
    """(evade's table, cantools' rows, physical values encoded or None) of one message, built once:
    300 random payloads, or 200 frames from cantools' encoder."""
    if (mode, name) not in _DECODED:
        message = _ORACLE.get_message_by_name(name)
        rng = np.random.default_rng(sum(map(ord, mode + name)))
        values = None
        if mode == "random-payloads":
            data = random_payloads(rng, 300, message.length)
        else:
            values = _physical(message, rng, 200)
            data = np.zeros((len(values), 64), np.uint8)
            for i, v in enumerate(values):
                data[i, :message.length] = np.frombuffer(_ORACLE.encode_message(name, v, strict=False), np.uint8)
        table = can.decode(db, frames_for(message, data), RunLog())[name]
        _DECODED[mode, name] = (table, expected_rows(message, data, message.length), values)
    return _DECODED[mode, name]


SIGNALS = [(m.name, s.name) for m in _ORACLE.messages if m.name not in BEYOND_LENGTH for s in m.signals]
ENCODABLE = [(m, s) for m, s in SIGNALS if m not in OVERLAPPING]


@pytest.mark.parametrize("name, signal", SIGNALS)
def test_every_signal_on_random_payloads_equals_cantools(db, name, signal):
    """One signal's layout (start, length, byte order, sign, scale, offset, multiplexer)."""
    table, rows, _ = decoded(db, "random-payloads", name)
    col = table[signal].to_numpy()
    sig = _ORACLE.get_message_by_name(name).get_signal_by_name(signal)
    for i, row in enumerate(rows):
        if signal in row:
            assert col[i] == row[signal], (i, col[i], row[signal])
        else:
            assert sig.multiplexer_signal is not None and math.isnan(col[i]), i


@pytest.mark.parametrize("name, signal", ENCODABLE)
def test_every_signal_from_cantools_encoder_is_the_value_encoded(db, name, signal):
    table, rows, values = decoded(db, "cantools-encoder", name)
    sig = _ORACLE.get_message_by_name(name).get_signal_by_name(signal)
    got = table[signal].to_numpy(np.float64)
    want = np.array([v.get(signal, np.nan) for v in values], np.float64)
    np.testing.assert_allclose(got, want, rtol=0, atol=abs(sig.scale) * 1e-6)
    np.testing.assert_array_equal(got, np.array([r.get(signal, np.nan) for r in rows], np.float64))


@pytest.mark.parametrize("name, signal", ENCODABLE)
def test_every_signal_off_its_grid_encodes_as_cantools_encoder(db, name, signal):
    """Physical values up to 0.49 LSB off the raw grid: evade's encoder rounds them to the same
    raw value (and bytes) as cantools' encoder."""
    message = _ORACLE.get_message_by_name(name)
    sig = message.get_signal_by_name(signal)
    rng = np.random.default_rng(sum(map(ord, signal)))
    branch = 0 if sig.multiplexer_ids is None else sig.multiplexer_ids[0]
    values = [v for v in _physical(message, rng, 120)
              if not message.is_multiplexed() or v["Multiplex_Code_Bremse_2"] == branch]
    if not sig.is_multiplexer:
        for v in values:
            off = v[signal] + rng.uniform(-0.49, 0.49) * abs(sig.scale)
            if sig.minimum is not None and sig.maximum is not None:
                off = min(max(off, sig.minimum), sig.maximum)
            v[signal] = off
    names = [s.name for s in message.signals if all(s.name in v for v in values)]
    assert signal in names
    frames = can.encode(db, name, 0.01 * np.arange(len(values)),
                        {k: np.array([v[k] for v in values], float) for k in names})
    for i, v in enumerate(values):
        want = _ORACLE.encode_message(name, {k: v[k] for k in names}, strict=False, padding=False)
        assert frames.payload(i) == want, (i, v[signal])


def test_rounding_clipping_and_initial_value(db):
    s = _ORACLE.get_message_by_name("Bremse_3").get_signal_by_name("Radgeschw__VL_4_1")   # 0.01 km/h steps
    v = np.array([12.344, 12.346, -5.0, 1e9, np.nan])
    frames = can.encode(db, "Bremse_3", np.arange(5.0), {s.name: v})
    got = can.decode(db, frames, RunLog())["Bremse_3"][s.name].to_numpy()
    ref = [_ORACLE.decode_message("Bremse_3", frames.payload(i), decode_choices=False)[s.name] for i in range(5)]
    np.testing.assert_array_equal(got, ref)
    assert got[0] == pytest.approx(12.34) and got[1] == pytest.approx(12.35)
    assert got[2] == 0.0 and got[3] == pytest.approx(s.maximum)       # clipped to the DBC range
    assert got[4] == (s.raw_initial or 0) * s.scale + s.offset        # NaN: the DBC initial value


def test_multiplexed_bremse_2_encodes_each_branch(db):
    mux = np.array([0, 1, 0, 1])
    frames = can.encode(db, "Bremse_2", np.arange(4.0), {
        "Multiplex_Code_Bremse_2": mux, "Querbeschleunigung": np.array([0.5, 0.5, -1.0, -1.0]),
        "Timer": np.array([4.0, 4.0, 8.0, 8.0])})
    table = can.decode(db, frames, RunLog())["Bremse_2"]
    q, timer = table["Querbeschleunigung"].to_numpy(), table["Timer"].to_numpy()
    np.testing.assert_allclose(q[mux == 0], [0.5, -1.0])
    assert np.isnan(q[mux == 1]).all() and np.isnan(timer[mux == 0]).all()
    np.testing.assert_allclose(timer[mux == 1], [4.0, 8.0])
    msg = _ORACLE.get_message_by_name("Bremse_2")
    for i in range(4):
        ref = msg.decode(frames.payload(i), decode_choices=False)
        assert ("Timer" in ref) == (mux[i] == 1) and ref["Multiplex_Code_Bremse_2"] == mux[i]


def test_encode_errors(db):
    from evade.errors import DataError

    with pytest.raises(DataError, match="Bremse_3: signals not in the DBC message: nope"):
        can.encode(db, "Bremse_3", np.zeros(2), {"nope": np.zeros(2)})
    with pytest.raises(DataError, match="3 values for 2 frame times"):
        can.encode(db, "Bremse_3", np.zeros(2), {"Radgeschw__VL_4_1": np.zeros(3)})
    with pytest.raises(DataError, match="not in the DBC"):
        can.encode(db, "NoSuchMessage", np.zeros(2), {})
