"""`evade profile init PATH --from DRIVE`: a profile skeleton from what the drive holds, and the
replay's preflight that names each value the skeleton left unset.

- the skeletons of the six sample drives reproduce their [signals] mapping, load with tomllib
  (nan) and validate; replayed with the required values filled in they give the metrics of the
  drive's own profile;
- `evade replay` with a value unset: one line per missing key, exit 2, nothing written; a stage
  that does not read the key runs when asked alone;
- a ROS 2 bag written here with mcap_ros2.writer: its topics with their message types in
  [channels.topics], the signals of its CAN topic from --dbc;
- the real VW PQ DBC (../shared) and a VW-style DBC built with cantools given with --dbc.
"""

from __future__ import annotations

import json
import math
import re
import tomllib
from pathlib import Path

import pytest
import tomli_w

from evade import runner
from evade.gates import flatten
from evade.formats import can as can_fmt
from evade.formats.drive import read_profile_attachment
from evade.formats.simdrive import dbc_text
from evade.profile import REQUIRED_KEYS, SECTIONS, is_unset, load_profile

REPO = Path(__file__).resolve().parents[2]
SAMPLES = sorted((REPO / "sample_logs").glob("*.mcap"))
SIGNAL_FIELDS = ("bus", "message", "signal", "unit", "sign_signal", "offset")


def drive_profile(drive: Path, *overlays: Path):
    return load_profile(overlays, attachment=read_profile_attachment(drive))


def filled_overlay(skeleton: Path, drive: Path, out: Path) -> Path:
    """The values the skeleton asks for (its nan keys), as the drive's own profile has them: what
    a user of the sample vehicle would type in."""
    own = drive_profile(drive)
    unset = [k for k in REQUIRED_KEYS if is_unset(drive_profile(drive, skeleton).get(k))]
    doc: dict = {}
    for key in unset:
        *path, name = key.split(".")
        node = doc
        for part in path:
            node = node.setdefault(part, {})
        node[name] = own.get(key)
        if key == "signals.steer_angle.factor":   # the Passat CC's steering: the lookup table of Fig. 2.9
            node["lut_in"], node["lut_out"] = own.get("signals.steer_angle.lut_in"), own.get("signals.steer_angle.lut_out")
    out.write_text(tomli_w.dumps(doc), encoding="utf-8")
    return out


@pytest.fixture(scope="module")
def skeletons(tmp_path_factory):
    """Skeleton path of each sample drive, written through the CLI."""
    from evade.cli.main import main

    d = tmp_path_factory.mktemp("skeletons")
    out = {}
    for drive in SAMPLES:
        p = d / f"{drive.stem}.toml"
        assert main(["profile", "init", str(p), "--from", str(drive)]) == 0
        out[drive.stem] = p
    return out


@pytest.mark.parametrize("drive", SAMPLES, ids=lambda p: p.stem)
def test_skeleton_reproduces_the_sample_drives_signals(skeletons, drive):
    sk = skeletons[drive.stem]
    data = tomllib.loads(sk.read_text(encoding="utf-8"))
    assert math.isnan(data["vehicle"]["mass_kg"]) and all(math.isnan(v) for v in data["mounting"]["r_imu_cg_b_m"])
    own, guessed = drive_profile(drive), drive_profile(drive, sk)
    assert set(guessed["signals"]) == set(own["signals"])
    for name, spec in own["signals"].items():
        for f in SIGNAL_FIELDS:
            assert guessed["signals"][name][f] == spec[f], f"signals.{name}.{f}"
        if name != "steer_angle":
            assert guessed["signals"][name]["factor"] == spec["factor"]
            assert guessed["signals"][name]["lut_in"] == spec["lut_in"] == []
    # the drive's other profile keys (its attached profile.toml) are untouched by the skeleton
    assert guessed["nav"] == own["nav"] and guessed["vse"] == own["vse"]


def test_skeleton_marks_and_explains_the_required_values(skeletons):
    text = skeletons["dlc_manual_1g"].read_text(encoding="utf-8")
    required = [ln for ln in text.splitlines() if "# REQUIRED: " in ln]
    keys = {ln.split("=")[0].strip() for ln in required}
    assert {"mass_kg", "yaw_inertia_kgm2", "l_f_m", "l_r_m", "r_imu_cg_b_m", "r_imu_antenna_b_m",
            "cornering_stiffness_front_npr", "factor"} <= keys
    mass = next(ln for ln in required if ln.startswith("mass_kg"))
    # what it is with its unit, how to measure it, the thesis' Passat CC value
    assert mass.startswith("mass_kg = nan  # REQUIRED: Vehicle mass") and "[kg]" in mass
    assert "weigh" in mass and "the thesis' Passat CC: 2098.0" in mass
    arm = next(ln for ln in required if ln.startswith("r_imu_antenna_b_m"))
    assert arm.startswith("r_imu_antenna_b_m = [nan, nan, nan]  # REQUIRED:") and "[0.28, 0.19, -0.88]" in arm
    assert "lut_in = [-10.472" in text          # the Passat's steering table, offered as a comment


@pytest.mark.parametrize("stem", ["dlc_manual_1g", "evasion_brake_20"])
def test_replay_with_the_skeleton_filled_in_equals_the_drives_own_profile(skeletons, tmp_path, stem):
    drive = REPO / "sample_logs" / f"{stem}.mcap"
    filled = filled_overlay(skeletons[drive.stem], drive, tmp_path / "filled.toml")
    a = runner.replay(drive, report=False)
    b = runner.replay(drive, [skeletons[drive.stem], filled], report=False)
    assert b.meta["profile_hash"] == a.meta["profile_hash"]     # the same effective profile
    def figures(metrics):   # every metric but the controller's wall-clock timings (solve_ms, step_ms)
        flat = flatten({k: metrics[k] for k in ("window", "nav", "vse", "control")})
        return {k: v for k, v in flat.items() if not re.search(r"\.(solve|step)_ms\.", k)}

    fa, fb = figures(a.metrics), figures(b.metrics)
    assert len(fa) > 50 and fa.keys() == fb.keys()
    assert json.dumps(fb, sort_keys=True, default=str) == json.dumps(fa, sort_keys=True, default=str)


def test_replay_names_each_missing_value_exit_2_nothing_written(evade, skeletons, tmp_path):
    drive = REPO / "sample_logs" / "dlc_manual_1g.mcap"
    sk = skeletons[drive.stem]
    out = tmp_path / "run"
    r = evade("replay", drive, "--profile", sk, "-o", out)
    assert r.code == 2
    lines = r.err_lines
    unset = [k for k in REQUIRED_KEYS if is_unset(drive_profile(drive, sk).get(k))]
    assert len(lines) == len(unset) == 18
    for key in unset:
        line = next(ln for ln in lines if f"profile key {key} is not set (REQUIRED: " in ln)
        assert f"set it in {sk}" in line and f"--set {key}=" in line
    assert not out.exists()


def test_a_stage_that_does_not_read_the_key_runs_alone(evade, skeletons, tmp_path):
    drive = REPO / "sample_logs" / "dlc_manual_1g.mcap"
    sk = skeletons[drive.stem]
    filled = filled_overlay(sk, drive, tmp_path / "filled.toml")
    doc = tomllib.loads(filled.read_text(encoding="utf-8"))
    nav_only = tmp_path / "mounting.toml"     # only the lever arms: vehicle and tyre still unset
    nav_only.write_text(tomli_w.dumps({"mounting": doc["mounting"]}), encoding="utf-8")
    out = tmp_path / "nav"
    r = evade("replay", drive, "--profile", sk, "--profile", nav_only, "--stages", "nav", "--no-report", "-o", out)
    assert r.code == 0, r.err
    assert (out / "nav.parquet").exists() and not (out / "vse.parquet").exists()
    r = evade("replay", drive, "--profile", sk, "--profile", nav_only, "--stages", "vse", "-o", tmp_path / "vse")
    assert r.code == 2
    assert any("vehicle.mass_kg is not set" in ln for ln in r.err_lines)
    assert not any("mounting." in ln for ln in r.err_lines)
    assert not (tmp_path / "vse").exists()
    # --set fills one on the command line
    r = evade("replay", drive, "--profile", sk, "--profile", nav_only, "--stages", "vse", "--set",
              "vehicle.mass_kg=2098.0", "-o", tmp_path / "vse2")
    assert r.code == 2 and not any("vehicle.mass_kg" in ln for ln in r.err_lines)


def test_json_report_of_init_from(evade, tmp_path):
    drive = REPO / "sample_logs" / "accel_dlc.mcap"
    r = evade("--json", "profile", "init", tmp_path / "car.toml", "--from", drive)
    assert r.code == 0, r.err
    doc = json.loads(r.out)
    assert doc["signals"]["wheel_speed_fl"] == "vehicle: Bremse_3.Radgeschw__VL_4_1"
    assert "vehicle.mass_kg" in doc["required"] and doc["missing_signals"] == [] and doc["topics"] == []


def test_init_from_bad_inputs(evade, tmp_path, tiny_drive):
    drive = REPO / "sample_logs" / "accel_dlc.mcap"
    existing = tmp_path / "car.toml"
    existing.write_text("# mine\n", encoding="utf-8")
    r = evade("profile", "init", existing, "--from", drive)
    assert r.code == 2 and "exists; use --force" in r.err and existing.read_text() == "# mine\n"
    dbc = tmp_path / "x.dbc"
    dbc.write_text(dbc_text("vehicle"), encoding="utf-8")
    r = evade("profile", "init", tmp_path / "a.toml", "--from", drive, "--dbc", f"chassis={dbc}")
    assert r.code == 2 and "has no CAN bus 'chassis'" in r.err and not (tmp_path / "a.toml").exists()
    r = evade("profile", "init", tmp_path / "b.toml", "--dbc", f"vehicle={dbc}")
    assert r.code == 2 and "--dbc needs --from" in r.err
    # a drive the tests build (formats.mcap.DriveWriter, the sample DBCs attached): its mapping comes out
    r = evade("profile", "init", tmp_path / "c.toml", "--from", tiny_drive.path)
    assert r.code == 0, r.err
    assert drive_profile(tiny_drive.path, tmp_path / "c.toml")["signals"]["imu_w_z"]["signal"] == "RateZ"


def test_init_from_a_drive_without_dbcs(evade, tmp_path, ubx_only_drive):
    r = evade("--json", "profile", "init", tmp_path / "c.toml", "--from", ubx_only_drive.path)
    assert r.code == 0, r.err
    doc = json.loads(r.out)
    assert doc["signals"] == {} and len(doc["missing_signals"]) == 17
    text = (tmp_path / "c.toml").read_text(encoding="utf-8")
    assert "# [signals.wheel_speed_fl]: no DBC signal matches" in text
    assert "vehicle.mass_kg" not in doc["required"]     # no vehicle table: the estimator would not run
    load_profile([tmp_path / "c.toml"])


# --------------------------------------------------------------------------------- DBCs via --dbc
def _vw_style_dbc(path: Path) -> Path:
    from cantools.database.can import Database, Message, Signal
    from cantools.database.conversion import BaseConversion

    def s(name, start, length, unit=None, scale=1.0):
        return Signal(name, start, length, conversion=BaseConversion.factory(scale, 0.0), unit=unit)

    db = Database(messages=[
        Message(0x4A0, "Bremse_3", 8, [s("Radgeschw__VL_4_1", 1, 15, "km/h", 0.01), s("Radgeschw__VR_4_1", 17, 15, "km/h", 0.01),
                                       s("Radgeschw__HL_4_1", 33, 15, "km/h", 0.01), s("Radgeschw__HR_4_1", 49, 15, "km/h", 0.01)]),
        Message(0xC2, "Lenkwinkel_1", 8, [s("LW1_LRW", 0, 15, "\u00b0Grad", 0.04375), s("LW1_LRW_Sign", 15, 1)]),
        Message(0x4A8, "Bremse_5", 8, [s("BR5_Giergeschw", 0, 14, "Grad/sec", 0.01), s("BR5_Vorzeichen", 15, 1),
                                       s("BR5_Bremsdruck", 16, 12, "bar", 0.1)])])
    path.write_text(db.as_dbc_string(), encoding="utf-8")
    return path


def _check_vw(text: str) -> None:
    data = tomllib.loads(text)
    sig = data["signals"]
    assert (sig["wheel_speed_fl"]["message"], sig["wheel_speed_fl"]["signal"]) == ("Bremse_3", "Radgeschw__VL_4_1")
    assert (sig["steer_angle"]["message"], sig["steer_angle"]["signal"], sig["steer_angle"]["sign_signal"]) == \
        ("Lenkwinkel_1", "LW1_LRW", "LW1_LRW_Sign")
    assert math.isnan(sig["steer_angle"]["factor"])      # the steering ratio: REQUIRED
    # the drive's own IMU bus before the ESP's yaw rate, which is listed as the other candidate
    assert (sig["imu_w_z"]["bus"], sig["imu_w_z"]["signal"]) == ("imu", "RateZ")
    assert "other candidates: vehicle: Bremse_5.BR5_Giergeschw" in text
    load_profile([])  # the defaults still load
    from evade.profile import defaults, load_toml_text
    defaults().overlay(load_toml_text(text, "skeleton"), "skeleton")


def test_vw_style_dbc_built_with_cantools_via_dbc(evade, tmp_path):
    dbc = _vw_style_dbc(tmp_path / "vw.dbc")
    r = evade("profile", "init", tmp_path / "car.toml", "--from", REPO / "sample_logs" / "accel_dlc.mcap",
              "--dbc", f"vehicle={dbc}")
    assert r.code == 0, r.err
    _check_vw((tmp_path / "car.toml").read_text(encoding="utf-8"))


@pytest.mark.shared_files("name", ["dbc/opendbc/vw_pq.dbc"])
def test_real_vw_pq_dbc_via_dbc(evade, tmp_path, shared_data, name):
    r = evade("profile", "init", tmp_path / "car.toml", "--from", REPO / "sample_logs" / "accel_dlc.mcap",
              "--dbc", f"vehicle={shared_data / name}")
    assert r.code == 0, r.err
    text = (tmp_path / "car.toml").read_text(encoding="utf-8")
    _check_vw(text)
    assert "Lenkhilfe_3.LH3_BLW" in text          # the other steering candidate, listed
    sig = tomllib.loads(text)["signals"]
    assert (sig["brake_pressure"]["message"], sig["brake_pressure"]["signal"]) == ("Bremse_5", "BR5_Bremsdruck")
    # the drive's IMU bus first; the ESP's accelerations are the other candidates
    assert (sig["imu_f_x"]["bus"], sig["imu_f_y"]["bus"]) == ("imu", "imu")
    assert "vehicle: Bremse_8.BR8_Laengsbeschl" in text and "vehicle: Bremse_2.Querbeschleunigung" in text


# ---------------------------------------------------------------------------------- a ROS 2 bag
SEP = "=" * 80 + "\n"
TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
VEC3 = "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n"
MSGDEFS = {
    "sensor_msgs/msg/Imu": (
        "std_msgs/Header header\ngeometry_msgs/Quaternion orientation\nfloat64[9] orientation_covariance\n"
        "geometry_msgs/Vector3 angular_velocity\nfloat64[9] angular_velocity_covariance\n"
        "geometry_msgs/Vector3 linear_acceleration\nfloat64[9] linear_acceleration_covariance\n"
        + SEP + HEADER + SEP + TIME + SEP + "MSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\n"
        "float64 w\n" + SEP + VEC3),
    "sensor_msgs/msg/NavSatFix": (
        "std_msgs/Header header\nsensor_msgs/NavSatStatus status\nfloat64 latitude\nfloat64 longitude\n"
        "float64 altitude\nfloat64[9] position_covariance\nuint8 position_covariance_type\n"
        + SEP + HEADER + SEP + TIME + SEP + "MSG: sensor_msgs/NavSatStatus\nint8 status\nuint16 service\n"),
    "geometry_msgs/msg/TwistWithCovarianceStamped": (
        "std_msgs/Header header\ngeometry_msgs/TwistWithCovariance twist\n" + SEP + HEADER + SEP + TIME + SEP
        + "MSG: geometry_msgs/TwistWithCovariance\ngeometry_msgs/Twist twist\nfloat64[36] covariance\n" + SEP
        + "MSG: geometry_msgs/Twist\ngeometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular\n" + SEP + VEC3),
    "std_msgs/msg/UInt8MultiArray": (
        "std_msgs/MultiArrayLayout layout\nuint8[] data\n" + SEP
        + "MSG: std_msgs/MultiArrayLayout\nstd_msgs/MultiArrayDimension[] dim\nuint32 data_offset\n" + SEP
        + "MSG: std_msgs/MultiArrayDimension\nstring label\nuint32 size\nuint32 stride\n"),
    "can_msgs/msg/Frame": ("std_msgs/Header header\nuint32 id\nbool is_rtr\nbool is_extended\nbool is_error\n"
                           "uint8 dlc\nuint8[8] data\n" + SEP + HEADER + SEP + TIME),
    "oxts_msgs/msg/Ncom": "std_msgs/Header header\nuint8[72] raw_packet\n" + SEP + HEADER + SEP + TIME,
    "std_msgs/msg/String": "string data\n",
}
BAG_TOPICS = {"/imu/data": "sensor_msgs/msg/Imu", "/gnss/fix": "sensor_msgs/msg/NavSatFix",
              "/gnss/vel": "geometry_msgs/msg/TwistWithCovarianceStamped", "/gnss/ubx": "std_msgs/msg/UInt8MultiArray",
              "/can/vehicle": "can_msgs/msg/Frame", "/oxts/ncom": "oxts_msgs/msg/Ncom", "/chatter": "std_msgs/msg/String"}
# of the three GNSS topics the raw UBX stream is the richest: NavSatFix and its velocity are ignored
FEEDS = {"/imu/data": "imu", "/gnss/fix": "ignore", "/gnss/vel": "ignore", "/gnss/ubx": "ubx",
         "/can/vehicle": "can:vehicle", "/oxts/ncom": "reference", "/chatter": "ignore"}


def _message(msgtype: str, k: int) -> dict:
    hdr = {"header": {"stamp": {"sec": k, "nanosec": 0}, "frame_id": "base_link"}}
    v = {"x": 0.0, "y": 0.0, "z": 0.0}
    if msgtype == "sensor_msgs/msg/Imu":
        return {**hdr, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}, "orientation_covariance": [0.0] * 9,
                "angular_velocity": v, "angular_velocity_covariance": [0.0] * 9, "linear_acceleration": v,
                "linear_acceleration_covariance": [0.0] * 9}
    if msgtype == "sensor_msgs/msg/NavSatFix":
        return {**hdr, "status": {"status": 0, "service": 1}, "latitude": 50.78, "longitude": 6.06, "altitude": 181.0,
                "position_covariance": [1.0] * 9, "position_covariance_type": 2}
    if msgtype == "geometry_msgs/msg/TwistWithCovarianceStamped":
        return {**hdr, "twist": {"twist": {"linear": v, "angular": v}, "covariance": [0.0] * 36}}
    if msgtype == "std_msgs/msg/UInt8MultiArray":
        return {"layout": {"dim": [], "data_offset": 0}, "data": b"\xb5\x62"}
    if msgtype == "can_msgs/msg/Frame":
        return {**hdr, "id": 0x4A0, "is_rtr": False, "is_extended": False, "is_error": False, "dlc": 8, "data": bytes(8)}
    if msgtype == "oxts_msgs/msg/Ncom":
        return {**hdr, "raw_packet": bytes(72)}
    return {"data": f"hello {k}"}


def write_bag(path: Path, n: int = 5, topics: dict[str, str] = BAG_TOPICS) -> Path:
    from mcap_ros2.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        schemas = {t: w.register_msgdef(mt, MSGDEFS[mt]) for t, mt in topics.items()}
        for k in range(n):
            for j, (topic, mt) in enumerate(topics.items()):
                t = 1_700_000_000_000_000_000 + k * 10_000_000 + j * 1000
                w.write_message(topic, schemas[topic], _message(mt, k), log_time=t, publish_time=t)
        w.finish()
    return path


def test_ros2_bag_topics_and_types_in_the_skeleton(evade, tmp_path):
    bag = write_bag(tmp_path / "bag.mcap")
    dbc = _vw_style_dbc(tmp_path / "vehicle.dbc")
    r = evade("--json", "profile", "init", tmp_path / "car.toml", "--from", bag, "--dbc", f"vehicle={dbc}")
    assert r.code == 0, r.err
    doc = json.loads(r.out)
    assert {t["topic"]: (t["type"], t["feeds"]) for t in doc["topics"]} == \
        {t: (BAG_TOPICS[t], FEEDS[t]) for t in BAG_TOPICS}
    text = (tmp_path / "car.toml").read_text(encoding="utf-8")
    # one line per topic: "topic" = "feeds"  # type, N messages (a comment until [channels] exists)
    rows = {m.group(1): (m.group(2), m.group(3)) for m in
            re.finditer(r'^(?:# )?"([^"]+)" = "([^"]+)"  # (\S+), 5 messages(?:; ignored: .*)?$', text, re.M)}
    assert rows == {t: (FEEDS[t], BAG_TOPICS[t]) for t in BAG_TOPICS}
    if "channels" in SECTIONS:
        assert tomllib.loads(text)["channels"]["topics"] == FEEDS
    # the CAN topic's signals from --dbc; the IMU topic and the NCOM make the lever arms required
    data = tomllib.loads(text)
    assert data["signals"]["wheel_speed_fl"]["signal"] == "Radgeschw__VL_4_1"
    # the bag's IMU is its Imu topic: the ESP's yaw rate on CAN is not mapped to imu_w_z
    assert "imu_w_z" not in data["signals"]
    assert "# [signals.imu_w_z]: the IMU is topic /imu/data (see [channels.topics]), not CAN" in text
    assert {"mounting.r_imu_antenna_b_m", "mounting.r_imu_oxts_b_m", "vehicle.mass_kg"} <= set(doc["required"])
    can_fmt.load_dbc(dbc.read_text(encoding="utf-8"))  # the DBC used is a valid one


def test_vehicle_bus_yaw_rate_as_the_imu_gets_a_word_on_the_axes(evade, tmp_path):
    """A bag without an Imu topic: the ESP's yaw rate, with its VW sign bit, and the reminder that
    imu_* are forward-right-down."""
    bag = write_bag(tmp_path / "bag.mcap", topics={t: v for t, v in BAG_TOPICS.items() if t != "/imu/data"})
    dbc = _vw_style_dbc(tmp_path / "vehicle.dbc")
    r = evade("profile", "init", tmp_path / "car.toml", "--from", bag, "--dbc", f"vehicle={dbc}")
    assert r.code == 0, r.err
    text = (tmp_path / "car.toml").read_text(encoding="utf-8")
    w_z = tomllib.loads(text)["signals"]["imu_w_z"]
    assert (w_z["message"], w_z["signal"], w_z["sign_signal"]) == ("Bremse_5", "BR5_Giergeschw", "BR5_Vorzeichen")
    block = text[text.index("[signals.imu_w_z]"):].split("\n\n")[0]
    assert "# check the sign: imu_* are in the IMU's axes forward-right-down" in block


def test_init_without_from_still_writes_the_commented_defaults(evade, tmp_path):
    from evade.profile import defaults_toml

    r = evade("profile", "init", tmp_path / "defaults.toml")
    assert r.code == 0 and (tmp_path / "defaults.toml").read_text(encoding="utf-8") == defaults_toml()


def test_unmatched_signal_on_a_bus_of_the_drive_is_taken_off_it(evade, tmp_path):
    """A DBC whose signals match no canonical signal on the bus the defaults map to: the skeleton
    puts those signals on no bus, so the drive decodes (the defaults' Bremse_3 is not looked for)."""
    from cantools.database.can import Database, Message, Signal

    from evade.formats.drive import open_drive

    dbc = tmp_path / "engine.dbc"
    dbc.write_text(Database(messages=[Message(0x280, "Motor_1", 8, [Signal("Motordrehzahl", 16, 16, unit="U/min")])])
                   .as_dbc_string(), encoding="utf-8")
    drive = REPO / "sample_logs" / "accel_dlc.mcap"
    sk = tmp_path / "car.toml"
    r = evade("profile", "init", sk, "--from", drive, "--dbc", f"vehicle={dbc}")
    assert r.code == 0, r.err
    text = sk.read_text(encoding="utf-8")
    assert "# [signals.wheel_speed_fl]: no DBC signal matches" in text
    assert drive_profile(drive, sk)["signals"]["wheel_speed_fl"]["bus"] == ""
    assert "vehicle.mass_kg" not in text          # no vehicle table: the estimator's keys are not asked for
    d = open_drive(drive, profiles=[sk], dbc_overrides={"vehicle": str(dbc)})
    assert "vehicle" not in d.tables and "imu" in d.tables
