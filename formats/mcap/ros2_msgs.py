"""The ROS 2 message definitions evade reads (and writes, for simulated bags) in the form rosbag2
stores them in an MCAP schema record (encoding ``ros2msg``, docs/message_definition_encoding.md of
rosbag2): the type's own .msg text first, then for every nested type, depth first, each type
once, in sorted order of the names as the .msg text spells them, a blank line, a line of 80 ``=``,
``MSG: pkg/Type`` and that type's .msg text (rosbag2_cpp LocalMessageDefinitionSource).

The field lines (types, names, array sizes, constants, defaults) are those of the upstream
packages: common_interfaces (std_msgs, geometry_msgs, sensor_msgs; the Humble/Jazzy
NavSatStatus), builtin_interfaces, ros_canopen's can_msgs, OxTS' oxts_msgs (``char[72]``) and the
KumarRobotics ublox driver's ublox_msgs (NavPVT, u-blox 8/M8 layout). The comments are short
notes written here (decoders ignore comments; a real bag carries the upstream files' comments).

    from evade.formats.mcap.ros2_msgs import IMU, definition
    schema_id = writer.register_msgdef(IMU, definition(IMU))   # mcap_ros2.writer.Writer
"""

from __future__ import annotations

import functools
import re

IMU = "sensor_msgs/msg/Imu"
NAV_SAT_FIX = "sensor_msgs/msg/NavSatFix"
TWIST_WITH_COVARIANCE_STAMPED = "geometry_msgs/msg/TwistWithCovarianceStamped"
NAV_PVT = "ublox_msgs/msg/NavPVT"
UINT8_MULTI_ARRAY = "std_msgs/msg/UInt8MultiArray"
CAN_FRAME = "can_msgs/msg/Frame"
NCOM = "oxts_msgs/msg/Ncom"
# the top-level types evade decodes, in the order of docs/drive-format.md's ROS 2 table
MESSAGE_TYPES = (IMU, NAV_SAT_FIX, TWIST_WITH_COVARIANCE_STAMPED, NAV_PVT, UINT8_MULTI_ARRAY, CAN_FRAME, NCOM)

DELIMITER = "=" * 80 + "\n"

# One .msg file per type, keyed "pkg/Type" (the spelling of a nested field type).
MSG_FILES: dict[str, str] = {
    "builtin_interfaces/Time": (
        "# a point in ROS time: seconds and nanoseconds since the clock's epoch\n"
        "int32 sec\n"
        "uint32 nanosec  # [0, 1e9)\n"),
    "std_msgs/Header": (
        "# stamp and coordinate frame of stamped data\n"
        "builtin_interfaces/Time stamp\n"
        "string frame_id\n"),
    "geometry_msgs/Vector3": (
        "# a free vector\n"
        "float64 x\nfloat64 y\nfloat64 z\n"),
    "geometry_msgs/Quaternion": (
        "# an orientation as a quaternion (x, y, z, w)\n"
        "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"),
    "geometry_msgs/Twist": (
        "# linear [m/s] and angular [rad/s] velocity\n"
        "Vector3  linear\nVector3  angular\n"),
    "geometry_msgs/TwistWithCovariance": (
        "# a twist and its 6x6 covariance, row major (x, y, z, about x, about y, about z)\n"
        "Twist twist\n"
        "float64[36] covariance\n"),
    "geometry_msgs/TwistWithCovarianceStamped": (
        "# a twist with covariance in header.frame_id at header.stamp\n"
        "std_msgs/Header header\n"
        "TwistWithCovariance twist\n"),
    "sensor_msgs/Imu": (
        "# an inertial measurement unit's sample (REP 145): angular velocity [rad/s] and specific\n"
        "# force [m/s^2] in header.frame_id (REP 103: x forward, y left, z up); a covariance of\n"
        "# all zeros means unknown, element 0 = -1 means the quantity is not provided\n"
        "\n"
        "std_msgs/Header header\n"
        "\n"
        "geometry_msgs/Quaternion orientation\n"
        "float64[9] orientation_covariance # row major about x, y, z\n"
        "\n"
        "geometry_msgs/Vector3 angular_velocity\n"
        "float64[9] angular_velocity_covariance # row major about x, y, z\n"
        "\n"
        "geometry_msgs/Vector3 linear_acceleration\n"
        "float64[9] linear_acceleration_covariance # row major x, y, z\n"),
    "sensor_msgs/NavSatStatus": (
        "# fix status of a satellite navigation receiver; a fix is valid when status >= STATUS_FIX\n"
        "\n"
        "int8 STATUS_NO_FIX =  -1        # no position\n"
        "int8 STATUS_FIX =      0        # unaugmented\n"
        "int8 STATUS_SBAS_FIX = 1        # satellite-based augmentation\n"
        "int8 STATUS_GBAS_FIX = 2        # ground-based augmentation\n"
        "\n"
        "int8 status\n"
        "\n"
        "# which systems the receiver used (bits)\n"
        "uint16 SERVICE_GPS =     1\n"
        "uint16 SERVICE_GLONASS = 2\n"
        "uint16 SERVICE_COMPASS = 4      # BeiDou\n"
        "uint16 SERVICE_GALILEO = 8\n"
        "\n"
        "uint16 service\n"),
    "sensor_msgs/NavSatFix": (
        "# a satellite navigation fix on the WGS 84 ellipsoid; header.stamp is the ROS time of the\n"
        "# measurement, header.frame_id the antenna\n"
        "std_msgs/Header header\n"
        "\n"
        "NavSatStatus status\n"
        "\n"
        "float64 latitude   # [deg], north positive\n"
        "float64 longitude  # [deg], east positive\n"
        "float64 altitude   # [m] above the ellipsoid, NaN when unknown\n"
        "\n"
        "# [m^2], East North Up, row major\n"
        "float64[9] position_covariance\n"
        "\n"
        "uint8 COVARIANCE_TYPE_UNKNOWN = 0\n"
        "uint8 COVARIANCE_TYPE_APPROXIMATED = 1\n"
        "uint8 COVARIANCE_TYPE_DIAGONAL_KNOWN = 2\n"
        "uint8 COVARIANCE_TYPE_KNOWN = 3\n"
        "\n"
        "uint8 position_covariance_type\n"),
    "std_msgs/MultiArrayDimension": (
        "string label   # name of the dimension\n"
        "uint32 size    # its size\n"
        "uint32 stride  # stride of the dimension\n"),
    "std_msgs/MultiArrayLayout": (
        "# the layout of a multi-dimensional array in a flat one\n"
        "MultiArrayDimension[] dim # one per dimension\n"
        "uint32 data_offset        # padding before the first element\n"),
    "std_msgs/UInt8MultiArray": (
        "# an array of bytes (here: a slice of a UBX byte stream)\n"
        "MultiArrayLayout  layout\n"
        "uint8[]           data\n"),
    "can_msgs/Frame": (
        "std_msgs/Header header\n"
        "uint32 id\n"
        "bool is_rtr\n"
        "bool is_extended\n"
        "bool is_error\n"
        "uint8 dlc\n"
        "uint8[8] data\n"),
    "oxts_msgs/Ncom": (
        "# an OxTS NCOM packet\n"
        "\n"
        "std_msgs/Header header      # ROS header\n"
        "char[72] raw_packet         # the packet as the INS sent it\n"),
    "ublox_msgs/NavPVT": (
        "# UBX NAV-PVT (0x01 0x07): navigation position velocity time solution (u-blox 8)\n"
        "\n"
        "uint8 CLASS_ID = 1\n"
        "uint8 MESSAGE_ID = 7\n"
        "\n"
        "uint32 i_tow            # GPS time of week [ms]\n"
        "uint16 year             # UTC\n"
        "uint8 month\n"
        "uint8 day\n"
        "uint8 hour\n"
        "uint8 min\n"
        "uint8 sec\n"
        "\n"
        "uint8 valid\n"
        "uint8 VALID_DATE = 1\n"
        "uint8 VALID_TIME = 2\n"
        "uint8 VALID_FULLY_RESOLVED = 4\n"
        "uint8 VALID_MAG = 8\n"
        "\n"
        "uint32 t_acc            # [ns]\n"
        "int32 nano              # [ns], -1e9 .. 1e9\n"
        "\n"
        "uint8 fix_type\n"
        "uint8 FIX_TYPE_NO_FIX = 0\n"
        "uint8 FIX_TYPE_DEAD_RECKONING_ONLY = 1\n"
        "uint8 FIX_TYPE_2D = 2\n"
        "uint8 FIX_TYPE_3D = 3\n"
        "uint8 FIX_TYPE_GNSS_DEAD_RECKONING_COMBINED = 4\n"
        "uint8 FIX_TYPE_TIME_ONLY = 5\n"
        "\n"
        "uint8 flags\n"
        "uint8 FLAGS_GNSS_FIX_OK = 1\n"
        "uint8 FLAGS_DIFF_SOLN = 2\n"
        "uint8 FLAGS_PSM_MASK = 28\n"
        "uint8 PSM_OFF = 0\n"
        "uint8 PSM_ENABLED = 4\n"
        "uint8 PSM_ACQUIRED = 8\n"
        "uint8 PSM_TRACKING = 12\n"
        "uint8 PSM_POWER_OPTIMIZED_TRACKING = 16\n"
        "uint8 PSM_INACTIVE = 20\n"
        "uint8 FLAGS_HEAD_VEH_VALID = 32\n"
        "uint8 FLAGS_CARRIER_PHASE_MASK = 192\n"
        "uint8 CARRIER_PHASE_NO_SOLUTION = 0\n"
        "uint8 CARRIER_PHASE_FLOAT = 64\n"
        "uint8 CARRIER_PHASE_FIXED = 128\n"
        "\n"
        "uint8 flags2\n"
        "uint8 FLAGS2_CONFIRMED_AVAILABLE = 32\n"
        "uint8 FLAGS2_CONFIRMED_DATE = 64\n"
        "uint8 FLAGS2_CONFIRMED_TIME = 128\n"
        "\n"
        "uint8 num_sv\n"
        "int32 lon                # [1e-7 deg]\n"
        "int32 lat                # [1e-7 deg]\n"
        "int32 height             # above the ellipsoid [mm]\n"
        "int32 h_msl              # above mean sea level [mm]\n"
        "uint32 h_acc             # [mm]\n"
        "uint32 v_acc             # [mm]\n"
        "\n"
        "int32 vel_n              # [mm/s]\n"
        "int32 vel_e              # [mm/s]\n"
        "int32 vel_d              # [mm/s]\n"
        "int32 g_speed            # [mm/s]\n"
        "int32 heading            # heading of motion [1e-5 deg]\n"
        "uint32 s_acc             # [mm/s]\n"
        "uint32 head_acc          # [1e-5 deg]\n"
        "\n"
        "uint16 p_dop             # [0.01]\n"
        "uint8[6] reserved1\n"
        "\n"
        "int32 head_veh           # [1e-5 deg]\n"
        "int16 mag_dec            # [1e-2 deg]\n"
        "uint16 mag_acc           # [1e-2 deg]\n"),
}

# rosbag2's reading of a field type: the first word of a line, array brackets stripped
_FIELD_TYPE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")
_PRIMITIVES = frozenset(("bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
                         "int32", "uint32", "int64", "uint64", "string", "wstring"))


def short_name(type_name: str) -> str:
    """``pkg/msg/Type`` -> ``pkg/Type`` (the key of MSG_FILES); ``pkg/Type`` unchanged."""
    parts = type_name.split("/")
    return f"{parts[0]}/{parts[-1]}" if len(parts) == 3 and parts[1] == "msg" else type_name


def nested_types(short: str) -> list[str]:
    """The non-primitive field types of one .msg file, as ``pkg/Type``, sorted (rosbag2's
    std::set); a type without a package is of the file's own package."""
    package = short.split("/")[0]
    text = "\n".join(line.split("#", 1)[0] for line in MSG_FILES[short].splitlines())
    found = set()
    for m in _FIELD_TYPE.finditer(text):
        name = m.group(1)
        if name in _PRIMITIVES:
            continue
        found.add(name if "/" in name else f"{package}/{name}")
    return sorted(found)


@functools.lru_cache(maxsize=None)
def definition(type_name: str) -> str:
    """The complete ros2msg definition of ``type_name`` (``pkg/msg/Type`` or ``pkg/Type``) as
    rosbag2 writes it into the schema record. KeyError for a type this module does not hold."""
    seen: set[str] = set()

    def append(short: str) -> str:
        text = MSG_FILES[short]
        for dep in nested_types(short):
            if dep not in seen:
                seen.add(dep)
                text += "\n" + DELIMITER + f"MSG: {dep}\n" + append(dep)
        return text

    return append(short_name(type_name))


def _fields(text: str) -> dict[str, tuple[tuple[str, str], ...]]:
    """Section name ("" for the top-level type) -> its (type, name) field pairs, comments,
    constants and default values left out, type names as written without the package."""
    out: dict[str, list[tuple[str, str]]] = {"": []}
    section = ""
    for line in text.splitlines():
        if line.startswith("MSG: "):
            section = short_name(line[5:].strip())
            out[section] = []
            continue
        body = line.split("#", 1)[0].strip()
        parts = body.split(None, 1)
        if len(parts) < 2 or set(body) == {"="} or "=" in parts[1]:   # blank, delimiter, constant
            continue
        parts = [parts[0], parts[1].split()[0]]
        out[section].append((parts[0].rsplit("/", 1)[-1], parts[1]))
    return {k: tuple(v) for k, v in out.items()}


def layout_matches(type_name: str, schema_text: str) -> bool:
    """Whether a schema record's ros2msg text lays out ``type_name`` as this module's definition
    does (the same fields in the same order in every section): the condition for reading its
    cdr bytes at fixed offsets."""
    try:
        mine = _fields(definition(type_name))
    except KeyError:
        return False
    return _fields(schema_text) == mine
