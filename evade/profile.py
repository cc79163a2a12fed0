"""The vehicle profile: one validated parameter set for decoding, estimation and control.

A profile is a TOML document with the sections of DRIVE-FORMAT.md. The defaults are the thesis'
tables (B.1, B.2, C.1, C.2, D.1, D.2, E.1, 6.1, 6.2) and live in ``evade/defaults/<section>.toml``,
one file per section, each key documented by the comment above it (unit in brackets). The defaults
are also the schema: a key that is not in them is an error with a did-you-mean, a value of the
wrong type is an error naming the key and the expected type, and ``# one of: a | b`` in a key's
comment restricts a string to those choices. Every number also has to lie in its range
(:data:`RANGE_RULES`: by key, or by name pattern such as ``*.sigma_*`` > 0), a fixed-length vector
(``[north, east, down]``, lever arms) keeps its length, and a few keys are checked against each
other (:func:`cross_key_problems`, e.g. ``vse.theta_min < vse.theta_max``) once all overlays are in.

Loading order (later wins): built-in defaults, the drive's ``profile.toml`` attachment, ``--profile``
files/overlays, ``--set section.key=value`` options.

Noise convention: like the thesis, discrete process noise is ``Q_k = Q / T_s`` (3.38, 4.37, 5.87);
the standard deviations in the tables are given so that this convention reproduces them.
"""

from __future__ import annotations

import copy
import difflib
import fnmatch
import functools
import hashlib
import json
import math
import re
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Iterable, Mapping

import tomli_w

from evade.errors import ProfileError
from evade.schema import CANONICAL_SIGNALS, CHANNEL_FEEDS

SECTIONS = (
    "vehicle", "tyre", "mounting", "signals", "time", "nav", "vse", "disturbance",
    "path", "mpc", "speed_profile", "replay", "channels", "faults", "debug",
)

# Sub-schema of one [signals.<canonical>] entry: key -> (type, default, doc)
SIGNAL_KEYS: dict[str, tuple[type | tuple[type, ...], Any, str]] = {
    "bus": (str, None, "CAN bus (channel /can/<bus>, DBC <bus>.dbc)"),
    "message": (str, None, "DBC message name"),
    "signal": (str, None, "DBC signal name (physical value after the DBC's scale and offset)"),
    "unit": (str, None, "unit of the DBC signal, converted to SI: one of " + ", ".join(sorted([
        "m/s", "km/h", "rad", "deg", "rad/s", "deg/s", "m/s^2", "g", "Pa", "bar", "1"]))),
    "factor": ((int, float), 1.0, "extra gain applied before unit conversion, e.g. -1 to flip an axis [-]"),
    "offset": ((int, float), 0.0, "extra offset added after the factor, in the signal's unit"),
    "sign_signal": (str, "", "signal carrying the sign (1 = negative) of an unsigned magnitude, VW style"),
    "lut_in": (list, [], "lookup table input, in SI of the signal (e.g. EPS bevel angle [rad])"),
    "lut_out": (list, [], "lookup table output, in SI of the canonical signal (e.g. wheel angle [rad])"),
}

UNIT_TO_SI: dict[str, float] = {
    "m/s": 1.0, "km/h": 1.0 / 3.6, "rad": 1.0, "deg": 3.141592653589793 / 180.0, "rad/s": 1.0,
    "deg/s": 3.141592653589793 / 180.0, "m/s^2": 1.0, "g": 9.80665, "Pa": 1.0, "bar": 1.0e5, "1": 1.0,
}


@dataclass(frozen=True)
class KeyDoc:
    doc: str
    choices: tuple[str, ...] = ()
    range: str = ""     # the key's RANGE_RULES constraint, e.g. "> 0", "(0, 1]"; "" = any value


def _range_number(text: str) -> float:
    """A bound of a range spec: a number, ``inf``, ``pi`` or ``pi/N``, optionally signed (no eval)."""
    t = text.strip()
    sign = -1.0 if t.startswith("-") else 1.0
    t = t.lstrip("+-")
    if t == "inf":
        return sign * math.inf
    if t == "pi" or t.startswith("pi/"):
        return sign * math.pi / (float(t[3:]) if t.startswith("pi/") else 1.0)
    return sign * float(t)


@dataclass(frozen=True)
class Range:
    """An interval a number (or every element of a numeric list) must lie in."""

    lo: float = -math.inf
    hi: float = math.inf
    lo_open: bool = False
    hi_open: bool = False

    @classmethod
    def parse(cls, spec: str) -> "Range":
        """``> 0``, ``>= 1``, ``< 0``, ``<= 0``, or an interval ``(0, 1]``, ``[0, 5]`` (``pi`` allowed)."""
        spec = spec.strip()
        num = _range_number
        m = re.fullmatch(r"(>=|>|<=|<)\s*(\S+)", spec)
        if m:
            op, v = m.group(1), num(m.group(2))
            return cls(lo=v, lo_open=op == ">") if op.startswith(">") else cls(hi=v, hi_open=op == "<")
        m = re.fullmatch(r"([\[(])\s*([^,]+),\s*([^\])]+)([\])])", spec)
        if not m:
            raise ValueError(f"bad range spec {spec!r}")
        return cls(num(m.group(2)), num(m.group(3)), m.group(1) == "(", m.group(4) == ")")

    def contains(self, v: float) -> bool:
        if not math.isfinite(v):
            return False
        above = v > self.lo if self.lo_open else v >= self.lo
        below = v < self.hi if self.hi_open else v <= self.hi
        return above and below


# Range of every numeric profile key: (glob over the dotted key, constraint, why). The first rule
# whose pattern matches wins; "" means any value (signed offsets, positions, lever arms). A list
# value is checked element by element. tests/test_profile.py checks that every numeric default
# key is covered by a rule and that every default lies in its range.
RANGE_RULES: tuple[tuple[str, str, str], ...] = (
    # vehicle (Table B.1)
    ("vehicle.h_cg_m", ">= 0", "a height above the ground"),
    ("vehicle.*", "> 0", "a mass, inertia, length, time constant or gravity"),
    # tyre (Table B.1, 2.16-2.27)
    ("tyre.alpha_max_rad", "(0, pi/2)", "a slip angle below 90 deg"),
    ("tyre.lambda_max", "(0, 1]", "a longitudinal slip"),
    ("tyre.ellipse_floor", "(0, 1)", "a floor of 1 - f_x^2"),
    ("tyre.*", "> 0", "a friction coefficient, stiffness or shape factor"),
    # mounting (Table B.2)
    ("mounting.correvit_yaw_misalignment_rad", "[-pi, pi]", "an angle"),
    ("mounting.r_*", "", "a lever arm"),
    # time (ch. 3.5.2)
    ("time.gnss_delay_fallback_s", ">= 0", "a delay"),
    ("time.gnss_delay_min_speed_mps", ">= 0", "a speed"),
    ("time.leap_seconds_fallback", ">= 0", "GPS - UTC leap seconds"),
    ("time.pps_online_window", ">= 2", "pulses for a least-squares line"),
    ("time.pps_median_window", ">= 1", "a window of pulses"),
    ("time.pps_online_max_rejects", ">= 1", "a count of edges"),
    ("time.*_s", "> 0", "a time span or tolerance"),
    # channels (ROS 2 topics)
    ("channels.gnss_velocity_tolerance_s", "> 0", "a time tolerance"),
    # nav (ch. 3, Table C.1/C.2)
    ("nav.gate_probability", "(0, 1]", "a probability; 1 switches the gate off"),
    ("nav.gate_max_consecutive", ">= 1", "a count of rejected blocks"),
    ("nav.gnss_min_fix_type", "[0, 5]", "a u-blox fix type"),
    ("nav.gnss_min_num_sv", ">= 0", "a satellite count"),
    ("nav.course_speed_min_mps", ">= 0", "a speed"),
    ("nav.static_speed_mps", ">= 0", "a speed"),
    ("nav.imu_bridge_min_speed_mps", ">= 0", "a speed"),
    ("nav.course_yaw_rate_max_rad_s", "> 0", "a yaw-rate threshold"),
    ("nav.course_straight_s", ">= 0", "a time span (0 = the thesis' one-sample check)"),
    ("nav.vehicle_aid_rate_hz", "> 0", "an update rate"),
    ("nav.wheel_brake_max_pa", ">= 0", "a brake pressure"),
    ("nav.wheel_accel_max_mps2", "> 0", "an acceleration threshold"),
    ("nav.nhc_slip_rad_per_mps2", ">= 0", "a slip angle per lateral acceleration"),
    ("nav.nhc_slip_model_error", ">= 0", "a relative error of the sideslip model"),
    ("nav.wheel_disagreement_max_rel", ">= 0", "a relative speed difference"),
    ("nav.wheel_slip_per_mps2", ">= 0", "a slip per acceleration"),
    ("mpc.combined.brake_dead_time_s", ">= 0", "a dead time (0 = the thesis' lag-only model)"),
    ("nav.*_bias_tau_s", "> 0", "a correlation time"),
    ("nav.*_bias_instability", "> 0", "a bias instability (standard deviation)"),
    ("mpc.combined.q_v_under", ">= 0", "a weight (0 = the thesis' symmetric velocity weight)"),
    ("mpc.combined.brake_dead_time_init_s", ">= 0", "a dead time (0 = brake_dead_time_s throughout)"),
    ("mpc.combined.brake_built_mps2", ">= 0", "a deceleration magnitude"),
    ("mpc.combined.q_v_under_stride", ">= 1", "a step count"),
    ("mpc.combined.q_v_under_margin_mps", ">= 0", "a speed shortfall"),
    ("mpc.combined.coast_rolling_resistance", ">= 0", "a rolling resistance coefficient"),
    ("mpc.combined.coast_drag_area_m2", ">= 0", "a drag area"),
    ("mpc.combined.coast_air_density_kgpm3", "> 0", "an air density"),
    ("mpc.combined.relinearise_stride", ">= 0", "a step count (0 = the thesis' one linearisation)"),
    ("mpc.lateral.steer_dead_time_s", ">= 0", "a dead time (0 = the thesis' lag-only model)"),
    ("nav.readmit_max_sigma_pos_m", "> 0", "a bound of a standard deviation"),
    ("nav.readmit_tracking_epochs", ">= 2", "a count of rejected epochs (2: the second in a row)"),
    ("nav.imu_gap_sigma_*", ">= 0", "a standard deviation of the unknown input over an IMU gap (0: white noise only)"),
    ("nav.*sigma*", "> 0", "a standard deviation"),
    ("nav.receiver_min_*", "> 0", "a lower bound of a standard deviation"),
    ("nav.init_speed_mps", "> 0", "a speed the heading is taken from"),
    ("nav.*_mps", ">= 0", "a speed threshold"),
    ("nav.sample_time_s", "> 0", "a sample time"),
    ("nav.delay_buffer_s", "> 0", "a buffer length; the delayed GNSS updates need one"),
    ("nav.init_window_s", "> 0", "an averaging window"),
    ("nav.imu_gap_max_s", "> 0", "a time span"),
    ("nav.imu_bridge_node_s", "> 0", "a node spacing"),
    ("nav.*_s", ">= 0", "a time span"),
    # vse (ch. 4, Table D.1/D.2)
    ("vse.yardstick_sigma_floor_mps", ">= 0", "a floor under a standard deviation (0: none)"),
    ("vse.*sigma*", "> 0", "a standard deviation"),
    ("vse.guard_*", "> 0", "a time constant, test threshold or bound of the guarded adaptation"),
    ("vse.yardstick_cost", ">= 0", "a price of adapting per step"),
    ("vse.yardstick_d_max", "> 0", "a bound on the selector's evidence (1e12: unbounded)"),
    ("vse.yardstick_*", "> 0", "a time constant or margin of the yardstick selector"),
    ("vse.fusion_bias_*", "> 0", "a correlation time or standard deviation of the yardstick's two-state bias model"),
    ("vse.fusion_nav_tau_s", "> 0", "a correlation time"),
    ("vse.fusion_sigma_e_mps", "> 0", "a standard deviation"),
    ("vse.cond_threshold_*", ">= 1", "a condition number"),
    ("vse.theta_*", "> 0", "a bound of the tyre-force scaling"),
    ("vse.v_o*_mps", ">= 0", "a speed"),
    ("vse.steer_max_rad", "(0, pi/2]", "a wheel steering angle"),
    ("vse.wheel_speed_max_rel_dev", "> 0", "a relative deviation"),
    ("vse.diverged_sideslip_max_rad", "(0, pi/2)", "a sideslip angle below 90 deg"),
    ("vse.input_max_gap_s", "> 0", "a time span"),
    ("vse.step_max_s", "> 0", "a time span one prediction may bridge"),
    ("vse.*_s", ">= 0", "a time span"),
    ("vse.cg_angular_acceleration_cutoff_hz", "> 0", "a cutoff frequency"),
    # disturbance (ch. 6.1, Table E.1)
    ("disturbance.sample_time_s", "> 0", "a sample time"),
    ("disturbance.*sigma*", "> 0", "a standard deviation"),
    # path (6.1, 6.2, 5.57, 5.62)
    ("path.z12_m", "> 0", "a length scale of the first transition, divides z_11"),
    ("path.z22_m", "> 0", "a length scale of the second transition, divides z_21"),
    ("path.z11", "> 0", "a shape coefficient"),
    ("path.z21", "> 0", "a shape coefficient"),
    ("path.end_x_m", "> 0", "a distance along the path"),
    ("path.spline_smoothing", ">= 0", "a smoothing weight"),
    ("path.newton_tol_m", "> 0", "a tolerance"),
    ("path.newton_max_iter", ">= 1", "an iteration count"),
    ("path.*", "", "a signed offset or coordinate"),
    # mpc (ch. 5, Tables 6.1, 6.2)
    ("mpc.min_speed_mps", ">= 0", "a speed"),
    ("mpc.*.sample_time_s", "> 0", "a sample time"),
    ("mpc.*_horizon", ">= 1", "a horizon in steps"),
    ("mpc.*.q_*", ">= 0", "a weight"),
    ("mpc.*.r_*", "> 0", "a weight on the input change; keeps the Hessian positive definite"),
    ("mpc.*.rho_*", ">= 0", "a slack weight"),
    ("mpc.*.steer_max_rad", "(0, pi/2]", "a wheel steering angle"),
    ("mpc.*.steer_step_max_rad", "> 0", "a steering change per step"),
    ("mpc.combined.accel_max_mps2", "<= 0", "a braking acceleration, a_x,br,ref <= 0"),
    ("mpc.combined.accel_min_mps2", "<= 0", "a braking acceleration, a_x,br,ref <= 0"),
    ("mpc.combined.accel_step_max_mps2", ">= 0", "an upper bound of the change per step"),
    ("mpc.combined.accel_step_min_mps2", "<= 0", "a lower bound of the change per step"),
    ("mpc.lateral.xi_alpha", "[0, 1]", "a scaling of the slip-angle limits; 0 = derive it"),
    ("mpc.combined.xi_alpha", "(0, 1]", "a scaling of the slip-angle limits"),
    ("mpc.lateral.xi_alpha_margin", "(0, 1]", "a safety factor"),
    ("mpc.lateral.model_*_factor", "> 0", "a distortion factor"),
    ("mpc.combined.xi_fx", ">= 1", "a factor beyond the friction limit"),
    ("mpc.solver.slack_quadratic_weight", "> 0", "a weight; keeps the Hessian positive definite"),
    ("mpc.solver.max_iter", ">= 1", "an iteration count"),
    ("mpc.solver.osqp_eps_*", ">= 0", "a tolerance"),
    # speed_profile (ch. 6.3.1)
    ("speed_profile.phase_start_s", ">= 0", "times from the manoeuvre start"),
    ("speed_profile.phase_accel_mps2", "", "accelerations"),
    ("speed_profile.*_mps", ">= 0", "a speed"),
    # replay
    ("replay.window_margin_s", ">= 0", "a margin"),
    # faults (evade.frozen)
    ("faults.frozen_min_s", ">= 0", "a duration; 0 = off"),
    ("faults.frozen_*", ">= 0", "a threshold"),
)



@dataclass(frozen=True)
class RequiredKey:
    """A car-specific key: a stage reads it (evade/stages.py ``Stage.requires``) and its default,
    the thesis' Passat CC value, would be wrong for another car."""

    measure: str            # how to measure or find it
    what: str = ""          # what it is, with its unit ("" = the key's documentation, key_docs())
    thesis: str = ""        # the thesis' Passat CC value ("" = the built-in default)


# The car-specific keys. `evade profile init --from DRIVE` writes them as NaN ("required but unset",
# `key = nan  # REQUIRED: ...`); validation accepts NaN for exactly these keys (a lever arm: any of
# its elements), and the replay's preflight (evade.pipeline.preflight) names every one of them a
# requested stage needs before any stage runs. docs/user-guide.md lists them.
REQUIRED_KEYS: dict[str, RequiredKey] = {
    "vehicle.mass_kg": RequiredKey("weigh the car as driven (fuel, driver, measurement equipment), e.g. on "
                                   "four wheel scales"),
    "vehicle.yaw_inertia_kgm2": RequiredKey("from the manufacturer or a yaw swing test; first estimate "
                                            "mass_kg * l_f_m * l_r_m (3852 for the Passat CC)"),
    "vehicle.l_f_m": RequiredKey("wheelbase * (rear axle load / total load), the axle loads from wheel scales"),
    "vehicle.l_r_m": RequiredKey("wheelbase * (front axle load / total load), the axle loads from wheel scales"),
    "vehicle.track_front_m": RequiredKey("distance between the centres of the front tyres' contact patches "
                                         "(data sheet or tape measure)"),
    "vehicle.track_rear_m": RequiredKey("distance between the centres of the rear tyres' contact patches "
                                        "(data sheet or tape measure)"),
    "vehicle.h_cg_m": RequiredKey("axle loads on a scale with one axle lifted (tilt method), or the "
                                  "manufacturer's value"),
    "vehicle.steer_time_constant_s": RequiredKey("fit a first-order lag to a steering step of the actuator "
                                                 "(commanded vs measured wheel angle)"),
    "vehicle.brake_time_constant_s": RequiredKey("fit a first-order lag to a deceleration step (commanded "
                                                 "vs measured a_x)"),
    "tyre.cornering_stiffness_front_npr": RequiredKey("tyre data sheet, or the slope of lateral force over "
                                                      "slip angle from steady-state circular driving"),
    "tyre.cornering_stiffness_rear_npr": RequiredKey("tyre data sheet, or the slope of lateral force over "
                                                     "slip angle from steady-state circular driving"),
    "tyre.long_stiffness_front_n": RequiredKey("tyre data sheet, or the slope of longitudinal force over "
                                               "slip from gentle braking"),
    "tyre.long_stiffness_rear_n": RequiredKey("tyre data sheet, or the slope of longitudinal force over "
                                              "slip from gentle braking"),
    "mounting.r_imu_cg_b_m": RequiredKey("tape-measure the IMU's position; CG from the axle loads (l_f_m) and "
                                         "h_cg_m; forward, right, down from the IMU",
                                         what="vector IMU -> CG r^b_IMU,CG in the IMU's axes, forward, right, down "
                                              "(Table B.2) [m]"),
    "mounting.r_imu_antenna_b_m": RequiredKey("tape-measure from the IMU to the GNSS antenna's phase centre, "
                                              "forward, right, down in the IMU's axes"),
    "mounting.r_imu_oxts_b_m": RequiredKey("tape-measure from the IMU to the OxTS measurement point (its "
                                           "configured output point), forward, right, down"),
    "mounting.r_imu_correvit_b_m": RequiredKey("tape-measure from the IMU to the Correvit sensor head, "
                                               "forward, right, down"),
    "signals.steer_angle.factor": RequiredKey(
        "turn the steering wheel to a few angles and measure the front wheels' angle (turntable plates or "
        "alignment rig); set factor = 1 / steering ratio, or factor = 1 with lut_in/lut_out",
        what="gain from the DBC's steering angle to the front wheel angle, 1 / steering ratio [-]",
        thesis="a lookup table instead (Fig. 2.9, EPS bevel angle -> wheel angle, ratio about 15-16): "
               "factor = 1.0 with the default lut_in/lut_out"),
}


def is_unset(value: Any) -> bool:
    """A required value not set yet: NaN, or a vector with a NaN element."""
    if isinstance(value, float):
        return math.isnan(value)
    return isinstance(value, list) and any(isinstance(v, float) and math.isnan(v) for v in value)


def required_doc(key: str) -> str:
    """What a car-specific key is, with its unit: REQUIRED_KEYS' text, else the defaults' comment."""
    req = REQUIRED_KEYS.get(key)
    if req is not None and req.what:
        return req.what
    if key.startswith("signals.") and key.count(".") == 2:
        return SIGNAL_KEYS[key.rsplit(".", 1)[1]][2]
    doc = _key_docs().get(key)
    return doc.doc if doc is not None else key


# numeric lists whose length is free (tables); every other numeric list keeps its default's length
VARIABLE_LENGTH = frozenset({"path.table_x_m", "path.table_y_m", "speed_profile.phase_start_s",
                             "speed_profile.phase_accel_mps2"})


@functools.cache
def range_rule(dotted: str) -> tuple[str, str, str] | None:
    """The first RANGE_RULES entry matching ``dotted`` (None: no rule); remembered per key, since
    every profile overlay checks every key it sets against the rules."""
    for rule in RANGE_RULES:
        if fnmatch.fnmatchcase(dotted, rule[0]):
            return rule
    return None


def _fmt_num(v: Any) -> str:
    return f"{v:.6g}" if isinstance(v, float) else repr(v)


def _check_range(dotted: str, value: Any, ref: Any, where: str) -> None:
    if isinstance(ref, list) and ref and dotted not in VARIABLE_LENGTH and len(value) != len(ref):
        raise ProfileError(f"{where}: '{dotted}' = {value!r} must have {len(ref)} elements like the default {ref!r}")
    rule = range_rule(dotted)
    if rule is None or not rule[1]:
        return
    rng = Range.parse(rule[1])
    items = value if isinstance(value, list) else [value]
    unset_ok = dotted in REQUIRED_KEYS   # NaN = required but unset, named by the replay's preflight
    for i, v in enumerate(items):
        if unset_ok and isinstance(v, float) and math.isnan(v):
            continue
        if isinstance(v, (int, float)) and not isinstance(v, bool) and not rng.contains(float(v)):
            elem = f" (element {i} = {_fmt_num(v)})" if isinstance(value, list) else ""
            shown = "[" + ", ".join(_fmt_num(x) for x in value) + "]" if isinstance(value, list) else _fmt_num(value)
            raise ProfileError(f"{where}: '{dotted}' = {shown}{elem} is out of range: expected {rule[1]}"
                               f" ({rule[2]})")


def _defaults_text(section: str) -> str:
    return resources.files("evade").joinpath("defaults", f"{section}.toml").read_text(encoding="utf-8")


_KEY_LINE = re.compile(r"^\s*([A-Za-z0-9_]+)\s*=")
_TABLE_LINE = re.compile(r"^\s*\[([A-Za-z0-9_.]+)\]\s*(#.*)?$")
_CHOICES = re.compile(r"one of:\s*([A-Za-z0-9_|\s-]+)")


def key_docs() -> dict[str, KeyDoc]:
    """Dotted key -> its documentation, parsed from the comments of the defaults files (a fresh
    dict of the shared, frozen entries)."""
    return dict(_key_docs())


@functools.cache
def _key_docs() -> dict[str, KeyDoc]:
    """key_docs, parsed once per process: every overlay of a profile validates against it, and a
    replay of the sample drive lays three over the defaults (13 ms each to parse)."""
    docs: dict[str, KeyDoc] = {}
    for section in SECTIONS:
        table = section
        pending: list[str] = []
        for line in _defaults_text(section).splitlines():
            stripped = line.strip()
            if stripped.startswith("#"):
                pending.append(stripped.lstrip("#").strip())
                continue
            m = _TABLE_LINE.match(line)
            if m:
                table = m.group(1)
                pending = []
                continue
            m = _KEY_LINE.match(line)
            if m:
                inline = line.split("#", 1)[1].strip() if "#" in line.split("=", 1)[1] else ""
                text = " ".join(pending + ([inline] if inline else [])).strip()
                cm = _CHOICES.search(text)
                choices = tuple(c.strip() for c in cm.group(1).split("|") if c.strip()) if cm else ()
                dotted = f"{table}.{m.group(1)}"
                rule = range_rule(dotted)
                docs[dotted] = KeyDoc(text, choices, rule[1] if rule else "")
            pending = []
    return docs


def default_data() -> dict[str, Any]:
    """The built-in defaults as one nested dict (a fresh copy)."""
    return copy.deepcopy(_default_data())


@functools.cache
def _default_data() -> dict[str, Any]:
    """The defaults, parsed once per process and never changed: read-only, default_data copies."""
    data: dict[str, Any] = {}
    for section in SECTIONS:
        doc = tomllib.loads(_defaults_text(section))
        data.update(doc if section in doc else {section: doc})
    for section in SECTIONS:
        data.setdefault(section, {})
    data["signals"] = {n: _validate_signal(n, e, "evade/defaults/signals.toml") for n, e in data["signals"].items()}
    return data


def defaults_toml() -> str:
    """The commented defaults, as ``evade profile init`` writes them."""
    parts = ["# evade vehicle profile. Every key is optional: what you leave out keeps its default.\n"
             "# Units are in brackets; Q_k = Q/T_s as in the thesis (3.38, 4.37, 5.87).\n"]
    for section in SECTIONS:
        parts.append(_defaults_text(section).rstrip() + "\n")
    return "\n".join(parts)


def flat_keys(doc: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested tables -> {"section.key": value} (dotted keys as in --set and the error messages)."""
    out: dict[str, Any] = {}
    for k, v in doc.items():
        if isinstance(v, Mapping):
            out.update(flat_keys(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def deep_merge(base: dict[str, Any], overlay: Mapping[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for k, v in overlay.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _type_name(v: Any) -> str:
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string",
            list: "an array", dict: "a table"}.get(type(v), type(v).__name__)


def _suggest(key: str, candidates: Iterable[str], prefix: str = "") -> str:
    """' (did you mean 'prefix.close'?)' for the closest candidate, as the user would type it."""
    close = difflib.get_close_matches(key, list(candidates), n=1, cutoff=0.6)
    return f" (did you mean '{prefix}{close[0]}'?)" if close else ""


def _validate_signal(name: str, entry: Any, where: str) -> dict[str, Any]:
    if name not in CANONICAL_SIGNALS:
        raise ProfileError(f"{where}: [signals.{name}] is not a canonical signal"
                           f"{_suggest(name, CANONICAL_SIGNALS)}; expected one of {', '.join(CANONICAL_SIGNALS)}")
    if not isinstance(entry, Mapping):
        raise ProfileError(f"{where}: signals.{name} must be a table with bus, message, signal, unit")
    out: dict[str, Any] = {}
    for k, v in entry.items():
        if k not in SIGNAL_KEYS:
            raise ProfileError(f"{where}: unknown key 'signals.{name}.{k}'{_suggest(k, SIGNAL_KEYS)}")
        typ = SIGNAL_KEYS[k][0]
        if isinstance(v, bool) or not isinstance(v, typ):
            raise ProfileError(f"{where}: signals.{name}.{k} = {v!r} must be {_type_name(SIGNAL_KEYS[k][1] or '')}")
        out[k] = float(v) if typ == (int, float) else v
    for k in ("bus", "message", "signal", "unit"):
        if k not in out:
            raise ProfileError(f"{where}: signals.{name} lacks '{k}' ({SIGNAL_KEYS[k][2]})")
    if out["unit"] not in UNIT_TO_SI:
        raise ProfileError(f"{where}: signals.{name}.unit = '{out['unit']}' is not one of {', '.join(UNIT_TO_SI)}"
                           f"{_suggest(out['unit'], UNIT_TO_SI)}")
    lut_in, lut_out = out.get("lut_in", []), out.get("lut_out", [])
    if len(lut_in) != len(lut_out) or (lut_in and len(lut_in) < 2):
        raise ProfileError(f"{where}: signals.{name}.lut_in and lut_out must have the same length >= 2")
    if lut_in and any(b <= a for a, b in zip(lut_in, lut_in[1:])):
        raise ProfileError(f"{where}: signals.{name}.lut_in must be strictly increasing")
    for k, (_, default, _) in SIGNAL_KEYS.items():
        if default is not None:
            out.setdefault(k, default)
    return out


def _validate_topics(value: Any, where: str) -> dict[str, str]:
    """[channels.topics]: topic -> one of CHANNEL_FEEDS or "can:<bus>" (checked against the
    drive's message types when a drive is read)."""
    if not isinstance(value, Mapping):
        raise ProfileError(f"{where}: [channels.topics] must be a table of topic = feed")
    for topic, feed in value.items():
        ok = isinstance(feed, str) and (feed in CHANNEL_FEEDS or (feed.startswith("can:") and len(feed) > 4))
        if not ok:
            raise ProfileError(f"{where}: 'channels.topics.\"{topic}\"' = {feed!r} must be one of "
                               f"{', '.join(CHANNEL_FEEDS)} or \"can:<bus>\""
                               + (_suggest(feed, CHANNEL_FEEDS) if isinstance(feed, str) else ""))
    return dict(value)


def _validate(doc: Mapping[str, Any], schema: Mapping[str, Any], docs: Mapping[str, KeyDoc],
              where: str, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in doc.items():
        dotted = f"{prefix}{key}"
        if prefix == "" and key == "signals":
            if not isinstance(value, Mapping):
                raise ProfileError(f"{where}: [signals] must be a table")
            out["signals"] = {n: _validate_signal(n, e, where) for n, e in value.items()}
            continue
        if dotted == "channels.topics":
            out["topics"] = _validate_topics(value, where)
            continue
        if key not in schema:
            raise ProfileError(f"{where}: unknown key '{dotted}'{_suggest(key, schema, prefix)}"
                               + (f"; known keys in [{prefix[:-1]}]: {', '.join(schema)}" if prefix else ""))
        ref = schema[key]
        if isinstance(ref, dict):
            if not isinstance(value, Mapping):
                raise ProfileError(f"{where}: '{dotted}' must be a table, got {_type_name(value)}")
            out[key] = _validate(value, ref, docs, where, dotted + ".")
            continue
        if isinstance(ref, bool):
            ok = isinstance(value, bool)
        elif isinstance(ref, float):
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
            value = float(value) if ok else value
        elif isinstance(ref, int):
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif isinstance(ref, list):
            ok = isinstance(value, list)
            if ok and ref and all(isinstance(x, (int, float)) for x in ref):
                ok = all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value)
                value = [float(x) for x in value] if ok and any(isinstance(x, float) for x in ref) else value
        else:
            ok = isinstance(value, type(ref))
        if not ok:
            raise ProfileError(f"{where}: '{dotted}' = {value!r} must be {_type_name(ref)}"
                               f" like the default {ref!r}")
        choices = docs.get(dotted, KeyDoc("")).choices
        if choices and isinstance(value, str) and value not in choices:
            raise ProfileError(f"{where}: '{dotted}' = '{value}' must be one of {', '.join(choices)}"
                               f"{_suggest(value, choices)}")
        _check_range(dotted, value, ref, where)
        out[key] = value
    return out


def _dotted_parts(key: str) -> list[str]:
    """A --set key's parts: TOML dotted-key syntax (``channels.topics."/imu/data"``), else split at dots."""
    try:
        node: Any = tomllib.loads(f"{key} = 0")
    except tomllib.TOMLDecodeError:
        return key.split(".")
    parts = []
    while isinstance(node, dict) and len(node) == 1:
        k, node = next(iter(node.items()))
        parts.append(k)
    return parts


def parse_set(assignment: str) -> dict[str, Any]:
    """``section.key=value`` (value in TOML syntax; bare words are strings) -> nested overlay."""
    if "=" not in assignment:
        raise ProfileError(f"--set {assignment!r}: expected SECTION.KEY=VALUE, e.g. nav.delay_mode=reprocess")
    key, raw = assignment.split("=", 1)
    key, raw = key.strip(), raw.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    parts = _dotted_parts(key)
    if len(parts) < 2 or not all(parts):
        raise ProfileError(f"--set {assignment!r}: key must be SECTION.KEY, e.g. vse.adaptive=false")
    overlay: dict[str, Any] = {parts[-1]: value}
    for p in reversed(parts[:-1]):
        overlay = {p: overlay}
    return overlay


def _leaf_keys(doc: Mapping[str, Any], prefix: str = "") -> Iterable[str]:
    for k, v in doc.items():
        if isinstance(v, Mapping) and not (prefix.startswith("signals.") and prefix.count(".") >= 2):
            yield from _leaf_keys(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}"


def cross_key_problems(data: Mapping[str, Any]) -> list[tuple[tuple[str, ...], str]]:
    """Constraints between keys of an effective profile that fail: (keys involved, what is expected)."""
    out: list[tuple[tuple[str, ...], str]] = []

    def get(dotted: str) -> Any:
        node: Any = data
        for part in dotted.split("."):
            node = node[part]
        return node

    def need(ok: bool, keys: tuple[str, ...], expected: str) -> None:
        if not ok:
            out.append((keys, expected))

    need(get("vse.theta_min") < get("vse.theta_max"), ("vse.theta_min", "vse.theta_max"), "theta_min < theta_max")
    need(get("vse.guard_theta_min") < get("vse.guard_theta_max"), ("vse.guard_theta_min", "vse.guard_theta_max"),
         "guard_theta_min < guard_theta_max")
    need(get("vse.v_off_mps") <= get("vse.v_on_mps"), ("vse.v_off_mps", "vse.v_on_mps"),
         "v_off_mps <= v_on_mps (switch-off below the re-initialisation speed)")
    nyquist = 0.5 / get("nav.sample_time_s")
    need(get("vse.cg_angular_acceleration_cutoff_hz") < nyquist,
         ("vse.cg_angular_acceleration_cutoff_hz", "nav.sample_time_s"),
         f"a cutoff below the Nyquist frequency 0.5 / sample_time_s = {nyquist:.4g} Hz")
    need(get("nav.imu_gap_max_s") >= get("nav.sample_time_s"), ("nav.imu_gap_max_s", "nav.sample_time_s"),
         "imu_gap_max_s >= sample_time_s (else every IMU interval re-initialises)")
    need(get("nav.imu_bridge_node_s") >= 5.0 * get("nav.sample_time_s"), ("nav.imu_bridge_node_s", "nav.sample_time_s"),
         "imu_bridge_node_s >= 5 sample_time_s (a node interval must stay a gap, whose Q grows)")
    for kind in ("lateral", "combined"):
        need(get(f"mpc.{kind}.control_horizon") <= get(f"mpc.{kind}.prediction_horizon"),
             (f"mpc.{kind}.control_horizon", f"mpc.{kind}.prediction_horizon"), "H_u <= H_p")
    need(get("mpc.combined.accel_min_mps2") <= get("mpc.combined.accel_max_mps2"),
         ("mpc.combined.accel_min_mps2", "mpc.combined.accel_max_mps2"), "accel_min_mps2 <= accel_max_mps2")
    need(get("mpc.combined.accel_step_min_mps2") <= get("mpc.combined.accel_step_max_mps2"),
         ("mpc.combined.accel_step_min_mps2", "mpc.combined.accel_step_max_mps2"),
         "accel_step_min_mps2 <= accel_step_max_mps2")
    starts, accels = get("speed_profile.phase_start_s"), get("speed_profile.phase_accel_mps2")
    need(len(starts) == len(accels) and len(starts) >= 1, ("speed_profile.phase_start_s", "speed_profile.phase_accel_mps2"),
         "arrays of the same length >= 1 (one acceleration per phase)")
    need(all(b > a for a, b in zip(starts, starts[1:])), ("speed_profile.phase_start_s",), "strictly increasing times")
    return out


@dataclass(frozen=True)
class Profile:
    """The effective parameter set. ``profile["nav"]["sigma_pos_m"]`` or ``profile.get("nav.x")``."""

    data: dict[str, Any]
    sources: tuple[str, ...] = field(default=("defaults",))
    origins: Mapping[str, str] = field(default_factory=dict, compare=False)  # dotted key -> source that set it

    def check(self) -> "Profile":
        """Raise ProfileError for the first violated :func:`cross_key_problems` constraint, naming
        the keys' values and where they were set; returns self."""
        for keys, expected in cross_key_problems(self.data):
            origin = {k: self.origins.get(k, "defaults") for k in keys}
            where = next((o for o in reversed(self.sources) if o in origin.values()), "defaults")
            shown = ", ".join(f"'{k}' = {self._shown(k)} ({origin[k]})" for k in keys)
            raise ProfileError(f"{where}: {shown}: expected {expected}")
        return self

    def _shown(self, dotted: str) -> str:
        v = self.get(dotted)
        return "[" + ", ".join(_fmt_num(x) for x in v) + "]" if isinstance(v, list) else _fmt_num(v)

    def __getitem__(self, section: str) -> dict[str, Any]:
        return self.data[section]

    def get(self, dotted: str) -> Any:
        node: Any = self.data
        for part in dotted.split("."):
            if not isinstance(node, Mapping) or part not in node:
                raise ProfileError(f"profile has no key '{dotted}'")
            node = node[part]
        return node

    def overlay(self, doc: Mapping[str, Any], source: str) -> "Profile":
        """A new profile with ``doc`` validated and merged on top. A ``[signals.X]`` entry that
        names only some keys (e.g. ``signal``) keeps the others from the entry it overrides."""
        if isinstance(doc.get("signals"), Mapping):
            doc = dict(doc)
            doc["signals"] = {n: ({**self.data["signals"].get(n, {}), **e} if isinstance(e, Mapping) else e)
                              for n, e in doc["signals"].items()}
        valid = _validate(doc, _default_data(), _key_docs(), source)
        origins = {**self.origins, **{k: source for k in _leaf_keys(valid)}}
        return Profile(deep_merge(self.data, valid), self.sources + (source,), origins)

    def with_set(self, assignments: Iterable[str]) -> "Profile":
        prof = self
        for a in assignments:
            prof = prof.overlay(parse_set(a), f"--set {a}")
        return prof

    def to_toml(self) -> str:
        return tomli_w.dumps(self.data)

    def hash(self) -> str:
        return hashlib.sha256(json.dumps(self.data, sort_keys=True).encode()).hexdigest()[:16]


def profile_subset(data: Mapping[str, Any], paths: Iterable[str]) -> dict[str, Any]:
    """The sections or tables of ``data`` named by dotted ``paths`` ("vehicle", "signals.steer_angle"),
    nested as in the profile; ProfileError naming a path that is not there (with a did-you-mean)."""
    out: dict[str, Any] = {}
    for path in paths:
        src, dst, parts = data, out, path.split(".")
        for i, part in enumerate(parts):
            if not isinstance(src, Mapping) or part not in src:
                have = sorted(src) if isinstance(src, Mapping) else []
                close = difflib.get_close_matches(part, have, n=1)
                raise ProfileError(f"--only {path}: no '{'.'.join(parts[:i + 1])}' in the profile"
                                   + (f"; did you mean '{'.'.join(parts[:i] + [close[0]])}'?" if close else ""))
            src = src[part]
            if i < len(parts) - 1:
                dst = dst.setdefault(part, {})
        dst[parts[-1]] = copy.deepcopy(src)
    return out


def defaults() -> Profile:
    return Profile(default_data())


def load_toml_text(text: str, source: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ProfileError(f"{source}: not valid TOML: {exc}") from None


def named_profiles() -> dict[str, str]:
    """The overlays shipped with evade (evade/defaults/named/NAME.toml): name -> its first comment
    line. ``--profile NAME`` loads one where no file of that name exists, e.g. ``--profile thesis``
    (the controller exactly as Tables 6.1/6.2 and (2.35) give it)."""
    out = {}
    root = resources.files("evade").joinpath("defaults", "named")
    for entry in sorted(root.iterdir(), key=lambda e: e.name):
        if entry.name.endswith(".toml"):
            first = entry.read_text(encoding="utf-8").splitlines()[0] if entry.is_file() else ""
            out[entry.name.removesuffix(".toml")] = first.lstrip("#").strip()
    return out


def named_overlay(name: str) -> dict[str, Any]:
    """The keys the named profile ``name`` sets (:func:`named_profiles`), to lay over any profile."""
    if name not in named_profiles():
        raise ProfileError(f"named profile '{name}': unknown; choose one of {', '.join(named_profiles())}")
    text = resources.files("evade").joinpath("defaults", "named", f"{name}.toml").read_text(encoding="utf-8")
    return load_toml_text(text, f"named profile {name}")


def named_profile(name: str) -> Profile:
    """The defaults with the named overlay ``name`` (:func:`named_profiles`) on top."""
    return defaults().overlay(named_overlay(name), f"named profile {name}")


def _profile_text(p: str | Path) -> tuple[str, str]:
    """(text, source) of a --profile item: a file, else a named profile (evade/defaults/named)."""
    path = Path(p)
    try:
        return path.read_text(encoding="utf-8"), str(path)
    except OSError as exc:
        names = named_profiles()
        if str(p) in names and not path.exists():
            text = resources.files("evade").joinpath("defaults", "named", f"{p}.toml").read_text(encoding="utf-8")
            return text, f"named profile {p}"
        raise ProfileError(f"{path}: cannot read profile: {exc.strerror} (named profiles: "
                           f"{', '.join(names) or 'none'})") from None


def load_profile(paths: Iterable[str | Path] = (), *, attachment: str | None = None,
                 sets: Iterable[str] = ()) -> Profile:
    """Defaults, then the drive's attachment, then each file (or named profile) in ``paths``, then
    ``--set`` items."""
    prof = defaults()
    if attachment is not None:
        prof = prof.overlay(load_toml_text(attachment, "profile.toml attachment"), "profile.toml attachment")
    for p in paths:
        text, source = _profile_text(p)
        prof = prof.overlay(load_toml_text(text, source), source)
    return prof.with_set(sets).check()
