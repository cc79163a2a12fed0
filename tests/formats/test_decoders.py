"""The channel-decoder registry and each built-in decoder on its own.

Each decoder is fed messages built with the project's encoders (UBX NAV-PVT/TIM-TP, NCOM, CAN
frames through the sample DBCs) or mcap-ros2-support's writer, and checked against the values
encoded; open_drive is checked to take a new encoding from one registered toy decoder."""

from __future__ import annotations

import struct
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from evade.formats import can as can_fmt
from evade.formats import ncom as ncom_fmt
from evade.formats import ubx as ubx_fmt
from evade.formats.decoders import REGISTRY, ChannelDecoder, DecodeContext, DecodedTables, Registry
from evade.formats.decoders.ncom import NcomDecoder
from evade.formats.decoders.pps import PpsDecoder
from evade.formats.decoders.ros2 import Ros2CanDecoder
from evade.formats.decoders.socketcan import SocketcanDecoder
from evade.formats.decoders.ubx import UbxDecoder
from evade.formats.drive import open_drive
from evade.formats.mcap import ChannelInfo, DriveReader, DriveWriter
from evade.formats.simdrive import dbc_text
from evade.profile import load_profile
from evade.runlog import RunLog


def _channel(topic: str, enc: str, schema: str = "", cid: int = 1, supported: bool = True) -> ChannelInfo:
    return ChannelInfo(id=cid, topic=topic, message_encoding=enc, schema_name=schema, schema_encoding="",
                       count=0, source_encoding=enc, supported=supported)


def _context(path: Path) -> DecodeContext:
    reader = DriveReader(path)
    return DecodeContext(path=path, reader=reader, profile=load_profile(), log=RunLog(), channels=reader.channels)


@pytest.fixture
def empty_drive(tmp_path):
    """An MCAP with the imu bus' channel and DBC and nothing else (the context's reader)."""
    path = tmp_path / "empty.mcap"
    with DriveWriter(path) as w:
        w.channel("/can/imu")
        w.attach("imu.dbc", dbc_text("imu").encode())
    return path


# --------------------------------------------------------------------------------------------
# the registry
# --------------------------------------------------------------------------------------------
def test_builtin_decoders_are_registered_by_name():
    look = REGISTRY.lookup
    assert look(_channel("/gnss/ubx", "ubx")) == "ubx"
    assert look(_channel("/gnss/pps", "json", "evade.Pps")) == "pps"
    assert look(_channel("/can/vehicle", "socketcan")) == "socketcan"
    assert look(_channel("/oxts/ncom", "ncom")) == "ncom"
    assert look(_channel("/vehicle/can_rx", "cdr", "can_msgs/msg/Frame")) == "ros2.can_frame"
    assert look(_channel("/ins", "cdr", "oxts_msgs/msg/Ncom")) == "ros2.ncom"
    assert look(_channel("/chatter", "cdr", "std_msgs/msg/String", supported=False)) is None
    assert look(_channel("/diag", "json", supported=False)) is None
    # a topic of the drive layout names its decoder only for a channel the reader yields
    assert look(_channel("/gnss/pps", "json", "evade.Other")) == "pps"
    assert look(_channel("/gnss/pps", "protobuf", supported=False)) is None
    assert [c.name for c in REGISTRY.classes()][:3] == ["pps", "ubx", "socketcan"]


def test_a_name_is_registered_once():
    reg = Registry()

    class A(ChannelDecoder):
        name = "a"

    reg.register(A, encodings=("x",))
    with pytest.raises(ValueError, match="'a' is already registered"):
        reg.register(A, encodings=("y",))
    reg.unregister("a")
    assert reg.lookup(_channel("/t", "x")) is None and reg.classes() == []


class CounterDecoder(ChannelDecoder):
    """A toy encoding: each message is one little-endian uint32 counter; the table ``counter``."""

    name = "toy.counter"

    def __init__(self, ctx):
        super().__init__(ctx)
        self.t: list[float] = []
        self.value: list[int] = []
        self.short = 0

    def add(self, channel, t, data):
        try:
            (v,) = struct.unpack("<I", data)
        except struct.error:   # the error it expects: a payload of the wrong size
            self.short += 1
            return
        self.t.append(t)
        self.value.append(v)

    def finish(self, out):
        if self.t:
            out.tables["counter"] = pd.DataFrame({"t": self.t, "value": self.value})
        if self.short:
            self.ctx.log.warning("toy", f"{self.short} counter messages of the wrong size skipped", key="toy_short")


def test_a_new_encoding_is_one_registered_decoder(tmp_path):
    path = tmp_path / "toy.mcap"
    with DriveWriter(path) as w:
        toy = w.add_channel("/toy/counter", "toy-counter")
        for k in range(50):
            w.write(toy, 1_000_000_000 + k * 10_000_000, struct.pack("<I", 7 * k))
        w.write(toy, 2_000_000_000, b"\x01\x02")       # damaged: counted, not an error
    before = open_drive(path)                          # unknown: listed and skipped
    assert "counter" not in before.tables
    (ch,) = [c for c in before.info["channels"] if c["topic"] == "/toy/counter"]
    assert not ch["supported"] and ch["messages_read"] == 51
    assert any("/toy/counter" in e.message and "no decoder, skipped" in e.message for e in before.log.events)
    with REGISTRY.registered(CounterDecoder, encodings=("toy-counter",)):
        d = open_drive(path)
    counter = d.tables["counter"]
    np.testing.assert_array_equal(counter["value"], 7 * np.arange(50))
    np.testing.assert_allclose(counter["t"], 1.0 + 0.01 * np.arange(50))
    assert d.info["tables"]["counter"]["rows"] == 50
    (ch,) = [c for c in d.info["channels"] if c["topic"] == "/toy/counter"]
    assert ch["supported"] and ch["messages_read"] == 51
    assert [e.format() for e in d.log.warnings()] == ["[warning] toy: 1 counter messages of the wrong size skipped"]
    assert not any("/toy/counter" in e.message for e in d.log.events if e.level == "info")
    assert REGISTRY.lookup(_channel("/toy/counter", "toy-counter", supported=False)) is None  # unregistered again


def test_an_own_registry_replaces_the_default(tmp_path):
    path = tmp_path / "toy.mcap"
    with DriveWriter(path) as w:
        toy = w.add_channel("/toy/counter", "toy-counter")
        w.write(toy, 5, struct.pack("<I", 3))
        ncom = w.channel("/oxts/ncom")
        w.write(ncom, 6, bytes(72))
    reg = Registry()
    reg.register(CounterDecoder, encodings=("toy-counter",))
    d = open_drive(path, registry=reg)
    assert list(d.tables) == ["counter"] and "ncom" not in d.info   # no NCOM decoder in this registry
    assert any("/oxts/ncom: 1 messages skipped" in e.message for e in d.log.events)


# --------------------------------------------------------------------------------------------
# each decoder alone
# --------------------------------------------------------------------------------------------
def _pvt(n: int) -> pd.DataFrame:
    t = np.arange(n) * 0.2
    return pd.DataFrame({"iTOW": 300000.0 + t, "lat": 0.88 + 1e-7 * np.arange(n), "lon": np.full(n, 0.106),
                         "height": np.full(n, 200.0), "velN": np.full(n, 15.0), "velE": np.zeros(n),
                         "velD": np.zeros(n), "fixType": np.full(n, 3), "numSV": np.full(n, 9),
                         "gnssFixOK": np.ones(n, bool)})


def test_ubx_decoder_reassembles_a_split_stream_and_counts_damage(empty_drive):
    ctx = _context(empty_drive)
    dec = UbxDecoder(ctx)
    ctx.decoders["ubx"] = dec
    frames = ubx_fmt.encode_nav_pvt(_pvt(20))
    bad = bytearray(frames[5])
    bad[-1] ^= 0xFF                                      # checksum broken
    stream = b"".join(frames[:5]) + bytes(bad) + b"$GPGGA,junk*00\r\n" + b"".join(frames[6:])
    cuts = np.linspace(0, len(stream), 37).astype(int)   # chunks split frames arbitrarily
    chunks = [(10.0 + 0.01 * k, stream[a:b]) for k, (a, b) in enumerate(zip(cuts[:-1], cuts[1:]))]
    for t, data in reversed(chunks):                     # out of log-time order: sorted back
        dec.add(_channel("/gnss/ubx", "ubx"), t, data)
    out = DecodedTables()
    dec.finish(out)
    gnss = out.tables["gnss"]
    assert len(gnss) == 19 and out.info["ubx"]["counts"]["NAV-PVT"] == 19
    np.testing.assert_allclose(gnss["lat"].to_numpy(), np.delete(0.88 + 1e-7 * np.arange(20), 5), atol=1e-9)
    assert out.info["ubx"]["problems"]["bad_checksum"] == 1
    assert [e.key for e in ctx.log.warnings() if e.stage == "formats.ubx"] == ["ubx_bad_checksum"]
    assert out.info["time_sync"]["mode"] == "constant delay" and out.clock is None   # no pulses


def test_pps_decoder_keeps_the_edges():
    dec = PpsDecoder(DecodeContext(path=Path("x"), reader=None, profile=None, log=RunLog()))
    for t in (1.0, 2.0, 3.0):
        dec.add(_channel("/gnss/pps", "json", "evade.Pps"), t, b"{}")
    out = DecodedTables()
    dec.finish(out)
    assert dec.times == [1.0, 2.0, 3.0] and out.tables == {}


def _reference(n: int) -> pd.DataFrame:
    return pd.DataFrame({"gps_time_s": 1.4e9 + 0.01 * np.arange(n), "lat": 0.88 + 1e-7 * np.arange(n),
                         "lon": np.full(n, 0.106), "height": np.full(n, 200.0), "vel_n": np.linspace(0, 20, n)})


def test_ncom_decoder_counts_a_damaged_packet(empty_drive):
    ctx = _context(empty_drive)
    dec = NcomDecoder(ctx)
    packets = ncom_fmt.encode_ncom(_reference(40))
    packets[7] = packets[7][:10] + bytes([packets[7][10] ^ 0x55]) + packets[7][11:]   # batch A checksum fails
    ch = _channel("/oxts/ncom", "ncom")
    for k, p in enumerate(packets):
        dec.add(ch, 5.0 + 0.01 * k, p)
    out = DecodedTables()
    dec.finish(out)
    ref = out.tables["reference"]
    assert len(ref) == 39 and out.info["ncom"]["problems"]["bad_checksum"] == 1
    np.testing.assert_allclose(ref["vel_n"].to_numpy(), np.delete(np.linspace(0, 20, 40), 7), atol=1e-3)
    # the damaged packet's 72 bytes are skipped as bytes outside packets until the next sync
    assert [e.key for e in ctx.log.warnings()] == ["ncom_bad_checksum", "ncom_resyncs", "ncom_garbage_bytes"]
    assert out.info["ncom"]["problems"]["garbage_bytes"] == 72


def test_socketcan_decoder_through_the_dbc(empty_drive):
    ctx = _context(empty_drive)
    dec = SocketcanDecoder(ctx)
    db = can_fmt.load_dbc(dbc_text("imu"), name="imu")
    t = 1.0 + 0.01 * np.arange(30)
    ax = np.linspace(-2, 2, 30)
    frames = can_fmt.Frames.concat([
        can_fmt.encode(db, "IMU_Accel", t, {"AccelX": ax, "AccelY": np.zeros(30), "AccelZ": np.full(30, -9.81)}),
        can_fmt.encode(db, "IMU_Rate", t + 3e-4, {"RateX": np.zeros(30), "RateY": np.zeros(30), "RateZ": np.ones(30)})])
    ch = _channel("/can/imu", "socketcan")
    assert dec.accepts(ch) and not dec.accepts(_channel("/can/chassis", "socketcan"))   # no DBC for chassis
    for ti, data in can_fmt.to_socketcan(frames):
        dec.add(ch, ti, data)
    dec.add(ch, 2.0, struct.pack("<IBBBB8s", 0x7FE, 8, 0, 0, 0, bytes(8)))   # an id the DBC lacks
    dec.end_of_messages()
    out = DecodedTables()
    dec.finish(out)
    imu = out.tables["imu"]
    assert len(imu) == 30
    res = db.get_message_by_name("IMU_Accel").get_signal_by_name("AccelX").scale
    np.testing.assert_allclose(imu["f_x"].to_numpy(), ax, atol=res / 2 + 1e-12)
    assert out.info["can"]["imu"]["frames"] == 61 and out.info["can"]["imu"]["unknown_id_frames"] == 1
    assert ctx.log.counters["can.unknown_id_frames"] == 1


FRAME_MSG = "std_msgs/Header header\nuint32 id\nbool is_rtr\nbool is_extended\nbool is_error\nuint8 dlc\nuint8[8] data\n"


def test_ros2_can_decoder_converts_and_counts_what_does_not_decode(tmp_path):
    sys.path.insert(0, str(Path(__file__).parent))
    from test_mcap import _msgdef
    from mcap_ros2.writer import Writer as Ros2Writer

    path = tmp_path / "ros2.mcap"
    with open(path, "wb") as f:
        w = Ros2Writer(f)
        s = w.register_msgdef("can_msgs/msg/Frame", _msgdef(FRAME_MSG))
        hdr = {"stamp": {"sec": 1, "nanosec": 0}, "frame_id": "can0"}
        for k in range(3):
            w.write_message("/imu", s, {"header": hdr, "id": 0x7FE, "is_rtr": False, "is_extended": False,
                                        "is_error": False, "dlc": 8, "data": bytes(8)}, log_time=1000 + k)
        w.finish()
    reader = DriveReader(path)
    (ch,) = reader.channels
    ctx = DecodeContext(path=path, reader=reader, profile=load_profile(), log=RunLog(), channels=reader.channels,
                        dbc_overrides={"imu": str(_dbc_file(tmp_path))})
    ctx.decoders["socketcan"] = can = SocketcanDecoder(ctx)
    ros = Ros2CanDecoder(ctx)
    raw = [d for _, _, d in reader.iter_messages(convert_cdr=False)]
    for k, d in enumerate(raw):
        ros.add(ch, 1e-6 * k, d)
    ros.add(ch, 1.0, raw[0][:6])                         # cut: does not decode
    can.end_of_messages()
    out = DecodedTables()
    can.finish(out)
    assert ctx.problems == {"bad_cdr": 1}
    assert out.info["can"]["imu"] == {"frames": 3, "messages": {}, "unknown_id_frames": 3}


def _dbc_file(tmp_path: Path) -> Path:
    p = tmp_path / "imu.dbc"
    p.write_text(dbc_text("imu"), encoding="utf-8")
    return p


def test_ros2_schema_that_does_not_parse_is_counted_not_raised(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "bad_schema.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("oxts_msgs/msg/Ncom", "ros2msg", b"this is not a ros2 msg {{{")
        cid = w.register_channel("/oxts/ncom", "cdr", sid)
        for k in range(4):
            w.add_message(cid, k, bytes(20), k)
        w.finish()
    d = open_drive(path)
    assert d.info["container"]["bad_cdr"] == 4 and "reference" not in d.tables
    assert [e.key for e in d.log.warnings()] == ["mcap_bad_cdr"]
    r = DriveReader(path)                 # the reader's own conversion counts them alike
    assert list(r.iter_messages()) == [] and r.problems["bad_cdr"] == 4


def test_signal_to_si_scales_then_offsets_then_signs_then_converts():
    """The DBC physical value times the profile's factor plus its offset, negated where the sign
    bit is set, then in SI (km/h / 3.6), then the lookup table: a closed-form case of each."""
    import numpy as np

    from evade.formats.decoders.signals import signal_to_si

    spec = {"factor": 0.5, "offset": 1.0, "unit": "km/h", "lut_in": [], "lut_out": []}
    got = signal_to_si(np.array([1, 2, 4], np.int16), np.array([0, 1, 0]), spec)
    np.testing.assert_allclose(got, [1.5 / 3.6, -2.0 / 3.6, 3.0 / 3.6], rtol=0, atol=1e-15)
    lut = {**spec, "factor": 1.0, "offset": 0.0, "unit": "m/s", "lut_in": [0.0, 2.0], "lut_out": [0.0, 1.0]}
    np.testing.assert_allclose(signal_to_si(np.array([1.0, 3.0]), None, lut), [0.5, np.nan])
    raw = np.array([1.0, 2.0])
    signal_to_si(raw, np.array([1, 1]), spec)
    assert raw.tolist() == [1.0, 2.0]               # scaled in a copy, the decoded column untouched
