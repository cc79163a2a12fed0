"""formats.mcap.DriveReader and formats.drive.open_drive on ROS 2 bags written here with
mcap-ros2-support's writer (``mcap_ros2.writer.Writer``) from real ROS 2 .msg definitions: the
siblings of the rosbag2 recordings of test_mcap.py / test_damaged_drives.py, which skip without
../shared. Every channel is foreign to evade (test_msgs, std_msgs, rcl_interfaces, sensor_msgs):
listed with its schema and count, skipped when reading, counted. The oracle is the mcap library's
reader (and mcap-ros2-support's decoder) on the same file."""

from __future__ import annotations

from collections import Counter

import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.writer import Writer

from evade.errors import FormatError
from evade.formats import mcap as fm
from evade.formats.mcap import ros2_msgs as rm
from evade.formats.drive import open_drive

SEP = "=" * 80 + "\n"
TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
# the message definitions as ROS 2 (rosidl) publishes them in a bag's schema records
SCHEMAS = {
    "test_msgs/msg/BasicTypes": (
        "bool bool_value\nbyte byte_value\nchar char_value\nfloat32 float32_value\nfloat64 float64_value\n"
        "int8 int8_value\nuint8 uint8_value\nint16 int16_value\nuint16 uint16_value\nint32 int32_value\n"
        "uint32 uint32_value\nint64 int64_value\nuint64 uint64_value\n"),
    "test_msgs/msg/Arrays": (
        "bool[3] bool_values\nfloat64[3] float64_values\nint32[3] int32_values\nstring[3] string_values\n"),
    "std_msgs/msg/String": "string data\n",
    "rcl_interfaces/msg/Log": (
        "byte DEBUG=10\nbyte INFO=20\nbuiltin_interfaces/Time stamp\nuint8 level\nstring name\nstring msg\n"
        "string file\nstring function\nuint32 line\n" + SEP + TIME),
    # sensor messages evade does not read (Imu, NavSatFix... are decoded: test_ros2_std.py);
    # the nested definitions as rosbag2 writes them (formats.mcap.ros2_msgs)
    "sensor_msgs/msg/Temperature": (
        "std_msgs/Header header\nfloat64 temperature\nfloat64 variance\n" + SEP + "MSG: std_msgs/Header\n"
        + rm.MSG_FILES["std_msgs/Header"] + SEP + TIME),
    "sensor_msgs/msg/MagneticField": (
        "std_msgs/Header header\ngeometry_msgs/Vector3 magnetic_field\nfloat64[9] magnetic_field_covariance\n"
        + SEP + "MSG: geometry_msgs/Vector3\n" + rm.MSG_FILES["geometry_msgs/Vector3"]
        + SEP + "MSG: std_msgs/Header\n" + rm.MSG_FILES["std_msgs/Header"] + SEP + TIME),
}


def _stamp(k: int) -> dict:
    return {"sec": 1_700_000_000 + k // 10, "nanosec": (k % 10) * 100_000_000}


def sample(schema: str, k: int) -> dict:
    if schema == "test_msgs/msg/BasicTypes":
        return {"bool_value": bool(k % 2), "byte_value": k % 256, "char_value": 65 + k % 26,
                "float32_value": 0.5 * k, "float64_value": -1.25 * k, "int8_value": -k % 100, "uint8_value": k % 200,
                "int16_value": -300 * k, "uint16_value": 7 * k, "int32_value": -70000 * k, "uint32_value": 9 * k,
                "int64_value": -(2 ** 40) - k, "uint64_value": 2 ** 50 + k}
    if schema == "test_msgs/msg/Arrays":
        return {"bool_values": [True, False, bool(k % 2)], "float64_values": [k, -k, 0.5],
                "int32_values": [k, 2 * k, 3 * k], "string_values": ["a", "bc" * k, ""]}
    if schema == "std_msgs/msg/String":
        return {"data": f"Hello World: {k}"}
    if schema == "rcl_interfaces/msg/Log":
        return {"stamp": _stamp(k), "level": 20, "name": "talker", "msg": f"Publishing: {k}",
                "file": "talker.cpp", "function": "on_timer", "line": 42}
    header = {"stamp": _stamp(k), "frame_id": "imu" if "Magnetic" in schema else "thermometer"}
    if schema == "sensor_msgs/msg/MagneticField":
        return {"header": header, "magnetic_field": {"x": 2e-5, "y": -1e-6 * k, "z": 4e-5},
                "magnetic_field_covariance": [0.0] * 9}
    return {"header": header, "temperature": 21.5 + 0.1 * k, "variance": 0.01}


# recordings like the rosbag2 test bags: (topic, schema, messages)
BAGS = {
    "cdr_test": [("/test_topic", "test_msgs/msg/BasicTypes", 3), ("/array_topic", "test_msgs/msg/Arrays", 4)],
    "talker": [("/rosout", "rcl_interfaces/msg/Log", 10), ("/topic", "std_msgs/msg/String", 10)],
    "wbag": [(f"/{c * 3}", "std_msgs/msg/String", 150 + 7 * i) for i, c in enumerate("ABCDEFGH")],
    "sensors": [("/imu/mag", "sensor_msgs/msg/MagneticField", 200), ("/temperature", "sensor_msgs/msg/Temperature", 20),
                ("/rosout", "rcl_interfaces/msg/Log", 5)],
}


def write_bag(path, channels, chunk_size: int = 4096) -> None:
    """A bag as rosbag2 records it: every message at its log time (10 ms apart, interleaved)."""
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=chunk_size)
        schemas = {name: w.register_msgdef(name, SCHEMAS[name]) for _, name, _ in channels}
        events = sorted((1_700_000_000_000_000_000 + (k * len(channels) + j) * 10_000_000, j, k)
                        for j, (_, _, n) in enumerate(channels) for k in range(n))
        for t, j, k in events:
            topic, name, _ = channels[j]
            w.write_message(topic, schemas[name], sample(name, k), log_time=t, publish_time=t)
        w.finish()


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    folder = tmp_path_factory.mktemp("ros2")
    out = {}
    for name, channels in BAGS.items():
        out[name] = folder / f"{name}.mcap"
        write_bag(out[name], channels)
    return out


def library_view(path):
    """(messages by topic, schema name by topic, log times) through the mcap library."""
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        topics, schemas, times = Counter(), {}, []
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            topics[channel.topic] += 1
            schemas[channel.topic] = schema.name
            times.append(message.log_time)
            assert decoded is not None                  # the bag is valid ROS 2 cdr
    return topics, schemas, times


@pytest.mark.parametrize("bag", sorted(BAGS))
def test_foreign_channels_listed_with_schema_and_count(bags, bag):
    topics, schemas, _ = library_view(bags[bag])
    chans = fm.DriveReader(bags[bag]).channels
    assert all(not c.supported and c.source_encoding == "cdr" for c in chans)
    assert {c.topic: c.count for c in chans} == dict(topics)
    assert {c.topic: c.schema_name for c in chans} == schemas
    assert {c.topic: c.count for c in chans} == {t: n for t, _, n in BAGS[bag]}


@pytest.mark.parametrize("bag", sorted(BAGS))
def test_foreign_messages_skipped_and_counted(bags, bag):
    topics, _, _ = library_view(bags[bag])
    r = fm.DriveReader(bags[bag])
    assert list(r.iter_messages()) == []
    assert r.problems["foreign_messages_skipped"] == sum(topics.values())
    assert Counter(c.topic for c, _, _ in r.iter_messages(include_foreign=True)) == topics
    assert fm.summary(bags[bag])["messages"] == sum(topics.values())


@pytest.mark.parametrize("bag", sorted(BAGS))
def test_foreign_messages_keep_their_log_time_and_bytes(bags, bag):
    with open(bags[bag], "rb") as f:
        lib = [(ch.topic, m.log_time, m.data) for _, ch, m in make_reader(f).iter_messages(log_time_order=True)]
    ours = [(c.topic, t, bytes(d)) for c, t, d in fm.DriveReader(bags[bag]).iter_messages(include_foreign=True)]
    assert ours == lib


@pytest.mark.parametrize("bag", sorted(BAGS))
def test_duration_of_foreign_recordings(bags, bag):
    _, _, times = library_view(bags[bag])
    d = open_drive(bags[bag])
    assert d.tables == {}
    assert d.info["duration_s"] == pytest.approx((max(times) - min(times)) * 1e-9, abs=1e-9)


@pytest.mark.parametrize("frac", [0.1, 0.4, 0.7, 0.95])
@pytest.mark.parametrize("bag", sorted(BAGS))
def test_truncated_bag_never_raises(bags, tmp_path, bag, frac):
    data = bags[bag].read_bytes()
    total = sum(n for _, _, n in BAGS[bag])
    p = tmp_path / "cut.mcap"
    p.write_bytes(data[: int(len(data) * frac)])
    try:
        r = fm.DriveReader(p)
    except FormatError as exc:                     # too little left to be an MCAP: one named error
        assert str(p) in str(exc) and len(data) * frac < 4096
        return
    n = sum(1 for _ in r.iter_messages(include_foreign=True))
    assert n <= total and r.problems["no_summary"]
    assert sum(max(c.count, 0) for c in r.channels) == n



@pytest.mark.parametrize("schema", sorted(SCHEMAS))
def test_each_foreign_schema_alone(tmp_path, schema):
    """One channel of each ROS 2 message type: listed with its schema (ros2msg) and count,
    skipped and counted, its raw cdr handed out unchanged with include_foreign."""
    p = tmp_path / "one.mcap"
    write_bag(p, [("/x", schema, 12)])
    (c,) = fm.DriveReader(p).channels
    assert (c.topic, c.schema_name, c.count, c.supported, c.source_encoding) == ("/x", schema, 12, False, "cdr")
    r = fm.DriveReader(p)
    assert list(r.iter_messages()) == [] and r.problems["foreign_messages_skipped"] == 12
    with open(p, "rb") as f:
        lib = [m.data for _, _, m in make_reader(f).iter_messages()]
    assert [bytes(d) for _, _, d in fm.DriveReader(p).iter_messages(include_foreign=True)] == lib


@pytest.mark.parametrize("schema", sorted(SCHEMAS))
def test_each_foreign_schema_is_valid_ros2(tmp_path, schema):
    """The oracle side: mcap-ros2-support decodes what was written (the bag is what ROS 2 records),
    and open_drive reports the span of the recording without inventing a table."""
    p = tmp_path / "one.mcap"
    write_bag(p, [("/x", schema, 5)])
    with open(p, "rb") as f:
        decoded = [d for _, _, _, d in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages()]
    assert len(decoded) == 5
    first = sample(schema, 0)
    key = next(iter(first))
    got = getattr(decoded[0], key)
    assert (got == first[key]) if not isinstance(first[key], dict) else got is not None
    d = open_drive(p)
    assert d.tables == {} and d.info["duration_s"] == pytest.approx(4 * 0.01, abs=1e-9)
