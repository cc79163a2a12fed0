"""formats.profile_guess: which DBC signal carries which canonical signal, by name (English and
German/VW), wheel position or axis, unit and sign bit. On the real VW PQ DBC (../shared, the
manifest names the expected messages), on the sample vehicle's DBCs (the mapping of the defaults
must come out), and on DBCs built here with cantools (Database/Message/Signal, dumped as DBC
text and read back through evade.formats.can.load_dbc) in other naming styles."""

from __future__ import annotations

import cantools
import pytest
from cantools.database.can import Database, Message, Signal
from cantools.database.conversion import BaseConversion

from evade.formats import can as can_fmt
from evade.formats.profile_guess import best_matches, match_signals, normalise_unit, sign_bit_of, tokens
from evade.formats.simdrive import dbc_text
from evade.profile import default_data


def sig(name: str, start: int, length: int, unit: str | None = None, scale: float = 1.0, offset: float = 0.0,
        signed: bool = False, comment: str | None = None, mux_ids: list[int] | None = None,
        is_mux: bool = False) -> Signal:
    return Signal(name, start, length, is_signed=signed, conversion=BaseConversion.factory(scale, offset),
                  unit=unit, comment=comment, multiplexer_ids=mux_ids, is_multiplexer=is_mux,
                  multiplexer_signal="Mux" if mux_ids else None)


def build(messages: list[tuple[int, str, list[Signal]]]):
    """A cantools Database of ``messages``, dumped as DBC text and loaded back as evade does."""
    db = Database(messages=[Message(fid, name, 8, sigs, strict=False) for fid, name, sigs in messages])
    return can_fmt.load_dbc(db.as_dbc_string(), name="built.dbc")


def where(best, name):
    m = best[name]
    return (m.bus, m.message, m.signal, m.unit, m.sign_signal)


# ----------------------------------------------------------------------------------- the pieces
def test_tokens_of_dbc_names():
    assert tokens("LH3_BLWSign") == ["lh", "3", "blw", "sign"]
    assert tokens("Radgeschw__VL_4_1") == ["radgeschw", "vl", "4", "1"]
    assert tokens("WheelSpeedFL") == ["wheel", "speed", "fl"]
    assert tokens("BR8_Längsbeschl") == ["br", "8", "laengsbeschl"]


@pytest.mark.parametrize("dbc_unit, want", [
    ("km/h", ("km/h", 1.0)), ("kph", ("km/h", 1.0)), ("Unit_KiloMeterPerHour", ("km/h", 1.0)),
    ("\u00b0", ("deg", 1.0)), ("\u00c2\u00b0Grad", ("deg", 1.0)), ("Grad", ("deg", 1.0)),
    ("Grad/sec", ("deg/s", 1.0)), ("deg/sek", ("deg/s", 1.0)), ("\u00b0/s", ("deg/s", 1.0)),
    ("rad/s", ("rad/s", 1.0)), ("Unit_MeterPerSeconSquar", ("m/s^2", 1.0)), ("m/s\u00b2", ("m/s^2", 1.0)),
    ("g", ("g", 1.0)), ("bar", ("bar", 1.0)), ("kPa", ("Pa", 1000.0)), ("", ("1", 1.0)), (None, ("1", 1.0)),
    ("U/sec", None), ("%", None), ("tics", None)])
def test_dbc_units_normalised(dbc_unit, want):
    assert normalise_unit(dbc_unit) == want


def test_sign_bit_pairing_vw_style():
    m = Message(0x4A8, "Bremse_5", 8, [
        sig("BR5_Giergeschw", 0, 14, "Grad/sec", 0.01), sig("BR5_Sta_Gierrate", 14, 1), sig("BR5_Vorzeichen", 15, 1),
        sig("BR5_Bremsdruck", 16, 12, "bar", 0.1), sig("BR5_Sign_Druck", 31, 1)], strict=False)
    assert sign_bit_of(m, m.get_signal_by_name("BR5_Giergeschw")) == "BR5_Vorzeichen"
    assert sign_bit_of(m, m.get_signal_by_name("BR5_Bremsdruck")) == "BR5_Sign_Druck"
    lh = Message(0xD0, "Lenkhilfe_3", 6, [sig("LH3_LM", 16, 10), sig("LH3_LMSign", 26, 1), sig("LH3_BLW", 32, 12),
                                          sig("LH3_BLWSign", 44, 1), sig("LH3_BLWValid", 45, 1)], strict=False)
    assert sign_bit_of(lh, lh.get_signal_by_name("LH3_BLW")) == "LH3_BLWSign"
    assert sign_bit_of(lh, lh.get_signal_by_name("LH3_LM")) == "LH3_LMSign"
    # two bare sign bits: no way to tell which one belongs to the signal
    two = Message(0x10, "X", 8, [sig("A_Wert", 0, 12), sig("A_Vorzeichen", 12, 1), sig("A_VZ", 13, 1)], strict=False)
    assert sign_bit_of(two, two.get_signal_by_name("A_Wert")) == ""


# ------------------------------------------------------------------ the sample vehicle's DBCs
def test_sample_dbcs_give_the_defaults_mapping():
    dbcs = {bus: can_fmt.load_dbc(dbc_text(bus), name=bus) for bus in ("vehicle", "imu", "testrig")}
    best = best_matches(match_signals(dbcs))
    defaults = default_data()["signals"]
    assert set(best) == set(defaults)
    for name, spec in defaults.items():
        assert where(best, name) == (spec["bus"], spec["message"], spec["signal"], spec["unit"],
                                     spec["sign_signal"]), name
    # the sample's BR5_Vorzeichen is the sign of the brake pressure, a magnitude: named, not used
    assert any("BR5_Vorzeichen" in n for n in best["brake_pressure"].notes)


# ------------------------------------------------------------------------- the real VW PQ DBC
@pytest.mark.shared_files("name", ["dbc/opendbc/vw_pq.dbc"])
def test_vw_pq_dbc_as_the_manifest_says(shared_data, name):
    db = cantools.database.load_file(str(shared_data / name), strict=False)
    matches = match_signals({"vehicle": db})
    best = best_matches(matches)
    for corner, vw in (("fl", "VL"), ("fr", "VR"), ("rl", "HL"), ("rr", "HR")):
        assert where(best, f"wheel_speed_{corner}") == ("vehicle", "Bremse_3", f"Radgeschw__{vw}_4_1", "km/h", "")
    assert where(best, "steer_angle") == ("vehicle", "Lenkwinkel_1", "LW1_LRW", "deg", "LW1_LRW_Sign")
    others = [(m.message, m.signal, m.sign_signal) for m in matches["steer_angle"][1:]]
    assert ("Lenkhilfe_3", "LH3_BLW", "LH3_BLWSign") in others          # listed as another candidate
    assert next(m for m in matches["steer_angle"] if m.signal == "LH3_BLW").unit_assumed   # no unit in the DBC
    assert where(best, "brake_pressure")[:4] == ("vehicle", "Bremse_5", "BR5_Bremsdruck", "bar")
    assert where(best, "imu_w_z") == ("vehicle", "Bremse_5", "BR5_Giergeschw", "deg/s", "BR5_Vorzeichen")
    assert where(best, "imu_f_x") == ("vehicle", "Bremse_8", "BR8_Laengsbeschl", "m/s^2", "")
    assert where(best, "imu_f_y") == ("vehicle", "Bremse_2", "Querbeschleunigung", "g", "")
    assert any("multiplexed" in n for n in best["imu_f_y"].notes)
    # nothing on a VW body CAN is a test rig's command, a manoeuvre flag or a Correvit
    assert not {"steer_angle_ref", "accel_ref", "maneuver_active", "correvit_v_long", "correvit_v_lat"} & set(best)


def vw_style():
    """The VW PQ layout of the manifest, built here: German names, °Grad / Grad/sec /
    Unit_MeterPerSeconSquar units, magnitude + sign bits, a multiplexed lateral acceleration."""
    return build([
        (0x4A0, "Bremse_3", [sig("Frei_Bremse_3_1", 0, 1), sig("Radgeschw__VL_4_1", 1, 15, "km/h", 0.01),
                             sig("Frei_Bremse_3_2", 16, 1, "km/h", 0.01), sig("Radgeschw__VR_4_1", 17, 15, "km/h", 0.01),
                             sig("Radgeschw__HL_4_1", 33, 15, "km/h", 0.01), sig("Radgeschw__HR_4_1", 49, 15, "km/h", 0.01)]),
        (0xC2, "Lenkwinkel_1", [sig("LW1_LRW", 0, 15, "\u00b0Grad", 0.04375, comment="Steering wheel angle"),
                                sig("LW1_LRW_Sign", 15, 1), sig("LW1_Lenk_Gesch", 16, 15, "\u00b0Grad/s", 0.04375),
                                sig("LW1_Gesch_Sign", 31, 1), sig("LW1_ID", 32, 8)]),
        (0x4A8, "Bremse_5", [sig("BR5_Giergeschw", 0, 14, "Grad/sec", 0.01), sig("BR5_Sta_Gierrate", 14, 1),
                             sig("BR5_Vorzeichen", 15, 1), sig("BR5_Bremsdruck", 16, 12, "bar", 0.1),
                             sig("BR5_Sign_Druck", 31, 1)]),
        (0x1AC, "Bremse_8", [sig("BR8_Istbeschl", 16, 9, "Unit_MeterPerSeconSquar", 0.02, -7.22),
                             sig("BR8_Laengsbeschl", 32, 10, "Unit_MeterPerSeconSquar", 0.03125, -16.0)]),
        (0x5A0, "Bremse_2", [sig("Mux", 0, 1, is_mux=True), sig("Querbeschleunigung", 1, 8, "g", 0.01, -1.27, mux_ids=[0]),
                             sig("Timer", 1, 8, "usec", 0.04, mux_ids=[1]),
                             sig("mittlere_Raddrehzahl__Bremse_2", 9, 15, "U/sec", 0.002)]),
    ])


def test_vw_style_built_dbc_sibling():
    best = best_matches(match_signals({"vehicle": vw_style()}))
    assert where(best, "wheel_speed_rl") == ("vehicle", "Bremse_3", "Radgeschw__HL_4_1", "km/h", "")
    assert where(best, "steer_angle") == ("vehicle", "Lenkwinkel_1", "LW1_LRW", "deg", "LW1_LRW_Sign")
    assert where(best, "imu_w_z") == ("vehicle", "Bremse_5", "BR5_Giergeschw", "deg/s", "BR5_Vorzeichen")
    assert where(best, "brake_pressure")[:3] == ("vehicle", "Bremse_5", "BR5_Bremsdruck")
    assert where(best, "imu_f_x")[:4] == ("vehicle", "Bremse_8", "BR8_Laengsbeschl", "m/s^2")
    assert where(best, "imu_f_y")[:4] == ("vehicle", "Bremse_2", "Querbeschleunigung", "g")
    assert best["brake_pressure"].sign_signal == ""          # a magnitude: the sign bit only named
    assert any("BR5_Sign_Druck" in n for n in best["brake_pressure"].notes)
    assert "mittlere_Raddrehzahl__Bremse_2" not in {m.signal for m in best.values()}   # U/sec: no wheel corner


def test_generic_english_upper_case_style():
    db = build([
        (0x1F0, "WHEEL_SPEEDS", [sig("WHEEL_SPEED_FL", 0, 16, "kph", 0.01), sig("WHEEL_SPEED_FR", 16, 16, "kph", 0.01),
                                 sig("WHEEL_SPEED_RL", 32, 16, "kph", 0.01), sig("WHEEL_SPEED_RR", 48, 16, "kph", 0.01)]),
        (0x25, "STEERING", [sig("STEER_ANGLE", 0, 16, "deg", 0.1, signed=True), sig("STEER_RATE", 16, 16, "deg/s", 0.1),
                            sig("STEER_ANGLE_VALID", 32, 1)]),
        (0x130, "ESP", [sig("YAW_RATE", 0, 16, "rad/s", 0.0001, signed=True), sig("LAT_ACCEL", 16, 16, "m/s2", 0.001, signed=True),
                        sig("LONG_ACCEL", 32, 16, "m/s2", 0.001, signed=True), sig("BRAKE_PRESSURE", 48, 12, "bar", 0.1)]),
        (0x200, "VEHICLE", [sig("VEHICLE_SPEED", 0, 16, "km/h", 0.01)]),
    ])
    best = best_matches(match_signals({"can0": db}))
    for c in ("fl", "fr", "rl", "rr"):
        assert where(best, f"wheel_speed_{c}") == ("can0", "WHEEL_SPEEDS", f"WHEEL_SPEED_{c.upper()}", "km/h", "")
    assert where(best, "steer_angle") == ("can0", "STEERING", "STEER_ANGLE", "deg", "")   # signed: no sign bit
    assert where(best, "imu_w_z") == ("can0", "ESP", "YAW_RATE", "rad/s", "")
    assert where(best, "imu_f_y") == ("can0", "ESP", "LAT_ACCEL", "m/s^2", "")
    assert where(best, "imu_f_x") == ("can0", "ESP", "LONG_ACCEL", "m/s^2", "")
    assert where(best, "brake_pressure") == ("can0", "ESP", "BRAKE_PRESSURE", "bar", "")
    assert "imu_f_z" not in best and "imu_w_x" not in best                # nothing names them
    assert "STEER_RATE" not in {m.signal for m in best.values()}          # a rate, not an angle


def test_camel_case_style_with_imu_bus_preferred_and_ambiguity_ranked():
    vehicle = build([
        (0x100, "WhlSpd", [sig("WhlSpdFL", 0, 16, "m/s", 0.01), sig("WhlSpdFR", 16, 16, "m/s", 0.01),
                           sig("WhlSpdRL", 32, 16, "m/s", 0.01), sig("WhlSpdRR", 48, 16, "m/s", 0.01)]),
        (0x101, "WhlSpdRaw", [sig("WheelSpeedFrontLeftRaw", 0, 16, None, 0.01)]),
        (0x102, "Steering", [sig("SteeringWheelAngle", 0, 16, "rad", 0.001, signed=True)]),
        (0x103, "Esc", [sig("YawRate", 0, 16, "\u00b0/s", 0.01, signed=True),
                        sig("AccelerationLateral", 16, 16, "g", 0.001, signed=True),
                        sig("BrakePressureMasterCyl", 32, 16, "kPa", 1.0)]),
    ])
    imu = build([(0x300, "ImuRates", [sig("GyroX", 0, 16, "deg/s", 0.01, signed=True),
                                      sig("GyroY", 16, 16, "deg/s", 0.01, signed=True),
                                      sig("GyroZ", 32, 16, "deg/s", 0.01, signed=True)]),
                 (0x301, "ImuAccel", [sig("AccX", 0, 16, "m/s^2", 0.001, signed=True),
                                      sig("AccY", 16, 16, "m/s^2", 0.001, signed=True),
                                      sig("AccZ", 32, 16, "m/s^2", 0.001, signed=True)])])
    matches = match_signals({"vehicle": vehicle, "imu": imu})
    best = best_matches(matches)
    assert where(best, "wheel_speed_fl") == ("vehicle", "WhlSpd", "WhlSpdFL", "m/s", "")
    # the ambiguity: the raw wheel speed without unit is the other, lower candidate
    fl = matches["wheel_speed_fl"]
    assert [m.signal for m in fl] == ["WhlSpdFL", "WheelSpeedFrontLeftRaw"] and fl[0].score > fl[1].score
    assert fl[1].unit_assumed and fl[1].unit == "km/h"
    assert where(best, "steer_angle") == ("vehicle", "Steering", "SteeringWheelAngle", "rad", "")
    assert where(best, "imu_w_z") == ("imu", "ImuRates", "GyroZ", "deg/s", "")       # the IMU before the ESC
    assert [m.signal for m in matches["imu_w_z"]] == ["GyroZ", "YawRate"]
    assert where(best, "imu_f_y") == ("imu", "ImuAccel", "AccY", "m/s^2", "")
    assert where(best, "imu_f_z") == ("imu", "ImuAccel", "AccZ", "m/s^2", "")
    assert where(best, "imu_w_x")[:3] == ("imu", "ImuRates", "GyroX")
    assert where(best, "brake_pressure") == ("vehicle", "Esc", "BrakePressureMasterCyl", "Pa", "")
    assert best["brake_pressure"].factor == 1000.0                      # kPa -> Pa


def test_test_rig_commands_and_correvit_by_name():
    db = build([(0x200, "Cmd", [sig("SteerAngleSoll", 0, 16, "deg", 0.01, signed=True),
                                sig("AxTarget", 16, 16, "m/s^2", 0.001, signed=True),
                                sig("ManoeuvreActive", 32, 1)]),
                (0x201, "CorrevitS350", [sig("Vx", 0, 16, "km/h", 0.01, signed=True),
                                         sig("Vy", 16, 16, "km/h", 0.01, signed=True)]),
                (0x202, "Kombi", [sig("Vx_Anzeige", 0, 16, "km/h", 0.01)])])
    best = best_matches(match_signals({"rig": db}))
    assert where(best, "steer_angle_ref") == ("rig", "Cmd", "SteerAngleSoll", "deg", "")
    assert where(best, "accel_ref") == ("rig", "Cmd", "AxTarget", "m/s^2", "")
    assert where(best, "maneuver_active") == ("rig", "Cmd", "ManoeuvreActive", "1", "")
    assert where(best, "correvit_v_long") == ("rig", "CorrevitS350", "Vx", "km/h", "")
    assert where(best, "correvit_v_lat") == ("rig", "CorrevitS350", "Vy", "km/h", "")
    assert "steer_angle" not in best           # a command is not the measured steering angle
