"""formats.mcap.ros2_msgs: every definition is what rosbag2 writes (the nested sections in its
order, each type once) and round-trips through mcap-ros2-support's writer and decoder (a real
MCAP file written with ``mcap_ros2.writer.Writer``, read back with the mcap reader)."""

from __future__ import annotations

import math

import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.writer import Writer

from evade.formats.mcap import ros2_msgs as rm


def _stamp(k: int) -> dict:
    return {"sec": 1_700_000_000 + k, "nanosec": 123_456_789}


def _header(k: int) -> dict:
    return {"stamp": _stamp(k), "frame_id": "base_link"}


def _vec(a: float, b: float, c: float) -> dict:
    return {"x": a, "y": b, "z": c}


def example(type_name: str, k: int) -> dict:
    """One message of each type with distinct, exactly representable values."""
    if type_name == rm.IMU:
        return {"header": _header(k), "orientation": {"x": 0.0, "y": 0.0, "z": 0.5, "w": 0.75},
                "orientation_covariance": [-1.0] + [0.0] * 8, "angular_velocity": _vec(0.125 * k, -0.25, 0.5),
                "angular_velocity_covariance": [1e-4 * (i + 1) for i in range(9)],
                "linear_acceleration": _vec(1.5, -2.25 * k, 9.8125),
                "linear_acceleration_covariance": [0.0] * 9}
    if type_name == rm.NAV_SAT_FIX:
        return {"header": _header(k), "status": {"status": 2, "service": 1 | 8}, "latitude": 50.5 + k * 1e-6,
                "longitude": -6.25, "altitude": 181.5, "position_covariance": [0.25, 0, 0, 0, 0.5, 0, 0, 0, 4.0],
                "position_covariance_type": 2}
    if type_name == rm.TWIST_WITH_COVARIANCE_STAMPED:
        return {"header": _header(k), "twist": {"twist": {"linear": _vec(10.0, -2.5 * k, 0.125),
                                                          "angular": _vec(0.0, 0.0, 0.0)},
                                                "covariance": [0.01 * i for i in range(36)]}}
    if type_name == rm.NAV_PVT:
        return {"i_tow": 345_600_000 + 200 * k, "year": 2024, "month": 5, "day": 17, "hour": 8, "min": 30,
                "sec": 12, "valid": 7, "t_acc": 25, "nano": -12_345, "fix_type": 3, "flags": 1 | 128,
                "flags2": 224, "num_sv": 17, "lon": 60_612_345, "lat": 507_812_345, "height": 231_456,
                "h_msl": 184_321, "h_acc": 1_234, "v_acc": 2_345, "vel_n": 12_345, "vel_e": -6_789,
                "vel_d": 123, "g_speed": 14_087, "heading": 33_123_456, "s_acc": 150, "head_acc": 456_789,
                "p_dop": 132, "reserved1": [0] * 6, "head_veh": 0, "mag_dec": -250, "mag_acc": 300}
    if type_name == rm.UINT8_MULTI_ARRAY:
        return {"layout": {"dim": [{"label": "bytes", "size": 5, "stride": 5}], "data_offset": 0},
                "data": bytes([0xB5, 0x62, 1, 7, k % 256])}
    if type_name == rm.CAN_FRAME:
        return {"header": _header(k), "id": 0x18FF_1234, "is_rtr": False, "is_extended": True, "is_error": False,
                "dlc": 8, "data": bytes(range(k % 8, k % 8 + 8))}
    if type_name == rm.NCOM:
        # char is int8 to mcap-ros2-support (and uint8 to rosidl): the bytes written as signed
        return {"header": _header(k), "raw_packet": [b - 256 if b > 127 else b for b in ncom_bytes(k)]}
    raise KeyError(type_name)


def ncom_bytes(k: int) -> bytes:
    return bytes([0xE7] + [(i * 7 + k) % 256 for i in range(71)])


def _same(got, want) -> bool:
    """A decoded message (objects, lists, bytes) equals the dict it was written from."""
    if isinstance(want, dict):
        return all(_same(getattr(got, key), value) for key, value in want.items())
    if isinstance(want, (list, bytes)):
        got = list(got)
        return len(got) == len(want) and all(_same(g, w) for g, w in zip(got, list(want)))
    if isinstance(want, float):
        return got == want or (math.isnan(got) and math.isnan(want))
    return got == want


@pytest.mark.parametrize("type_name", rm.MESSAGE_TYPES)
def test_definition_round_trips_through_mcap_ros2(tmp_path, type_name):
    path = tmp_path / "one.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        schema = w.register_msgdef(type_name, rm.definition(type_name))
        for k in range(4):
            w.write_message("/x", schema, example(type_name, k), log_time=k * 10_000_000)
        w.finish()
    with open(path, "rb") as f:
        got = list(make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
    assert [s.name for s, _, _, _ in got] == [type_name] * 4
    assert all(s.encoding == "ros2msg" and s.data.decode() == rm.definition(type_name) for s, _, _, _ in got)
    for k, (_, _, _, decoded) in enumerate(got):
        assert _same(decoded, example(type_name, k)), (type_name, k)


def _sections(text: str) -> list[str]:
    return [line[5:] for line in text.splitlines() if line.startswith("MSG: ")]


@pytest.mark.parametrize("type_name, nested", [
    (rm.IMU, ["geometry_msgs/Quaternion", "geometry_msgs/Vector3", "std_msgs/Header", "builtin_interfaces/Time"]),
    (rm.NAV_SAT_FIX, ["sensor_msgs/NavSatStatus", "std_msgs/Header", "builtin_interfaces/Time"]),
    (rm.TWIST_WITH_COVARIANCE_STAMPED, ["geometry_msgs/TwistWithCovariance", "geometry_msgs/Twist",
                                        "geometry_msgs/Vector3", "std_msgs/Header", "builtin_interfaces/Time"]),
    (rm.NAV_PVT, []),
    (rm.UINT8_MULTI_ARRAY, ["std_msgs/MultiArrayLayout", "std_msgs/MultiArrayDimension"]),
    (rm.CAN_FRAME, ["std_msgs/Header", "builtin_interfaces/Time"]),
    (rm.NCOM, ["std_msgs/Header", "builtin_interfaces/Time"]),
])
def test_nested_sections_in_rosbag2_order(type_name, nested):
    """Depth first, sorted by the name as the field spells it, each type once, the delimiter a
    blank line + 80 '=' + 'MSG: pkg/Type'."""
    text = rm.definition(type_name)
    assert _sections(text) == nested
    assert text.count("\n" + "=" * 80 + "\nMSG: ") == len(nested)
    assert text.startswith(rm.MSG_FILES[rm.short_name(type_name)])


def test_navpvt_fields_of_the_kumarrobotics_driver():
    """The field list (name order = the UBX payload order, 92 bytes) of ublox_msgs/NavPVT."""
    fields = [line.split()[1] for line in rm.MSG_FILES["ublox_msgs/NavPVT"].splitlines()
              if line and not line.startswith("#") and "=" not in line.split("#")[0]]
    assert fields == ["i_tow", "year", "month", "day", "hour", "min", "sec", "valid", "t_acc", "nano", "fix_type",
                      "flags", "flags2", "num_sv", "lon", "lat", "height", "h_msl", "h_acc", "v_acc", "vel_n",
                      "vel_e", "vel_d", "g_speed", "heading", "s_acc", "head_acc", "p_dop", "reserved1",
                      "head_veh", "mag_dec", "mag_acc"]


def test_short_name_and_unknown_type():
    assert rm.short_name("sensor_msgs/msg/Imu") == "sensor_msgs/Imu" == rm.short_name("sensor_msgs/Imu")
    assert rm.definition("sensor_msgs/Imu") == rm.definition(rm.IMU)
    with pytest.raises(KeyError):
        rm.definition("sensor_msgs/msg/Image")


def test_ncom_char_array_converts_to_the_packet(tmp_path):
    """OxTS' char[72] (signed to mcap-ros2-support) gives back the packet's bytes unchanged."""
    from evade.formats.mcap.ros2 import cdr_converter

    path = tmp_path / "ncom.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        schema = w.register_msgdef(rm.NCOM, rm.definition(rm.NCOM))
        w.write_message("/ncom", schema, example(rm.NCOM, 3), log_time=0)
        w.finish()
    with open(path, "rb") as f:
        ((schema, _, message),) = list(make_reader(f).iter_messages())
    assert cdr_converter(schema)(message.data) == ncom_bytes(3)


def test_layout_matches_ignores_comments_constants_and_defaults_only():
    text = rm.definition(rm.IMU)
    assert rm.layout_matches(rm.IMU, text)
    assert rm.layout_matches(rm.IMU, text.replace("float64 w 1", "float64 w").replace("# a free vector\n", ""))
    assert rm.layout_matches(rm.NAV_SAT_FIX, rm.definition(rm.NAV_SAT_FIX).replace("int8 STATUS_GBAS_FIX = 2", ""))
    assert rm.layout_matches(rm.IMU, text.replace("MSG: std_msgs/Header", "MSG: std_msgs/msg/Header"))
    assert not rm.layout_matches(rm.IMU, text.replace("float64[9] orientation_covariance", "float32[9] orientation_covariance"))
    assert not rm.layout_matches(rm.CAN_FRAME, rm.definition(rm.CAN_FRAME).replace("bool is_error\n", ""))
    assert not rm.layout_matches("sensor_msgs/msg/Image", "uint32 height\n")
