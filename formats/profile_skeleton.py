"""``evade profile init PATH --from DRIVE``: a profile skeleton from what a drive holds.

What the drive tells is filled in: ``[signals]`` from the DBC signals of its CAN buses that match
the canonical signals by name and unit (:mod:`evade.formats.profile_guess`; the DBCs attached
to the drive or given with ``--dbc BUS=FILE``), and ``[channels.topics]`` from the topics of a
ROS 2 bag with their message types. What no drive can tell (lever arms, vehicle mass, yaw
inertia, axle distances, the steering ratio, tyre stiffnesses: :data:`evade.profile.REQUIRED_KEYS`)
is written as ``key = nan  # REQUIRED: what it is [unit]; how to measure it; the thesis' Passat
CC value``, for the keys the stages read on this drive (``Stage.required_keys``); `evade replay`
names each one still unset, one line each, before any stage runs. Every other key keeps evade's
default.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from evade import stages as stage_table
from evade.errors import ConfigError, ProfileError
from evade.formats import mcap as mcap_fmt
from evade.formats.decoders.channels import ChannelFeed, default_feed, kind_of, richest_gnss_by_default
from evade.formats.decoders.socketcan import bus_of, load_dbcs
from evade.formats.profile_guess import SignalMatch, best_matches, match_signals
from evade.profile import REQUIRED_KEYS, SECTIONS, default_data, flat_keys, load_toml_text, required_doc
from evade.runlog import RunLog
from evade.schema import CANONICAL_SIGNALS

# what a fed table means for the drive's canonical tables (which stages' keys are required)
_FEED_TABLES = {"imu": "imu", "gnss": "gnss", "gnss_velocity": "gnss", "ubx": "gnss", "reference": "reference"}
# canonical signals whose axis flips between the IMU's forward-right-down and forward-left-up
_FLU_FLIPS = ("imu_f_y", "imu_f_z", "imu_w_y", "imu_w_z")


@dataclass(frozen=True)
class Topic:
    """A ROS 2 topic of the drive and what it feeds ("imu" | "gnss" | ... | "can:<bus>" | "ignore")."""

    topic: str
    message_type: str
    count: int
    feeds: str
    note: str = ""     # why a topic is ignored (another topic feeds its table)


def topic_feeds_of(channels: list[mcap_fmt.ChannelInfo]) -> tuple[Topic, ...]:
    """The ROS 2 topics with what each feeds by default (formats.decoders.channels.default_feed,
    as the replay maps them); of several GNSS topics the one the replay would take
    (channels.richest_gnss_by_default), the others "ignore" with the reason in their comment."""
    feeds = {c.topic: ChannelFeed(c.topic, kind_of(c), default_feed(c) or "ignore", "type") for c in channels}
    keep, drop = richest_gnss_by_default(feeds)
    dropped = {f.topic for f in drop}
    return tuple(Topic(c.topic, c.schema_name, c.count, "ignore" if c.topic in dropped else feeds[c.topic].feed,
                       f"ignored: {keep.topic} feeds the gnss table" if c.topic in dropped else "")
                 for c in channels)


@dataclass(frozen=True)
class DriveContents:
    """What a drive holds, for the skeleton."""

    path: Path
    buses: dict[str, str]                       # bus -> its channel
    dbc_source: dict[str, str]                  # bus -> "attachment <bus>.dbc" | the --dbc file
    dbcs: dict[str, Any]                        # bus -> cantools Database
    topics: tuple[Topic, ...] = ()              # ROS 2 topics (empty for a drive in evade's layout)
    layout_tables: frozenset[str] = frozenset()  # tables its evade-layout channels feed (gnss, reference)
    attached: Mapping[str, Any] = field(default_factory=dict)  # the attached profile.toml, flat keys


@dataclass(frozen=True)
class Skeleton:
    """The skeleton's text and what went into it."""

    text: str
    signals: dict[str, SignalMatch]             # canonical -> the match taken
    alternatives: dict[str, list[SignalMatch]]  # canonical -> the others
    required: tuple[str, ...]                   # the keys written as nan
    topics: tuple[Topic, ...]
    missing_signals: tuple[str, ...]            # canonical signals no DBC signal matched


def _is_ros2(ch: mcap_fmt.ChannelInfo) -> bool:
    return "cdr" in (ch.source_encoding, ch.message_encoding) or ch.schema_encoding == "ros2msg"


def read_drive_contents(path: str | Path, dbc_overrides: Mapping[str, str] | None = None) -> DriveContents:
    """The drive's CAN buses with their DBCs (``--dbc`` before the attachments), its ROS 2 topics
    and its attached profile. ConfigError for a ``--dbc`` bus the drive does not have."""
    path = Path(path)
    reader = mcap_fmt.DriveReader(path)
    overrides = dict(dbc_overrides or {})
    buses = {bus_of(c.topic): c.topic for c in reader.channels if c.message_encoding == "socketcan"}
    for bus in sorted(set(overrides) - set(buses)):
        raise ConfigError(f"--dbc {bus}={overrides[bus]}: {path} has no CAN bus '{bus}' (its buses: "
                          + (", ".join(sorted(buses)) if buses else "none") + ")")
    dbcs = load_dbcs(reader, set(buses), overrides, RunLog())
    source = {b: (overrides[b] if b in overrides else f"attachment {b}.dbc") for b in dbcs}
    topics = topic_feeds_of([c for c in reader.channels if _is_ros2(c)])
    layout = frozenset(t for c in reader.channels if not _is_ros2(c)
                       for t in ({"ubx": ("gnss",), "ncom": ("reference",)}.get(c.message_encoding, ())))
    attached: dict[str, Any] = {}
    text = reader.attachments.get("profile.toml")
    if text is not None:
        attached = flat_keys(load_toml_text(bytes(text).decode("utf-8"), f"{path}: profile.toml attachment"))
    return DriveContents(path, buses, source, dbcs, topics, layout, attached)


def drive_tables(contents: DriveContents, signals: Mapping[str, SignalMatch]) -> set[str]:
    """The canonical tables a replay of the drive with these signals would have (which stages'
    car-specific keys the skeleton must ask for)."""
    tables = set(contents.layout_tables)
    tables |= {CANONICAL_SIGNALS[name][0] for name in signals}
    tables |= {_FEED_TABLES[t.feeds] for t in contents.topics if t.feeds in _FEED_TABLES}
    return tables


def required_for(tables: set[str], signals: Mapping[str, SignalMatch]) -> tuple[str, ...]:
    """The car-specific keys some stage reads on a drive with ``tables``, in REQUIRED_KEYS order
    (the steering ratio only when a steering angle was found)."""
    keys = {k for s in stage_table.all_stages() for k in s.required_keys(tables)}
    if "steer_angle" not in signals:
        keys.discard("signals.steer_angle.factor")
    return tuple(k for k in REQUIRED_KEYS if k in keys)


def build_skeleton(path: str | Path, dbc_overrides: Mapping[str, str] | None = None) -> Skeleton:
    """The profile skeleton of the drive at ``path`` (see the module docstring)."""
    contents = read_drive_contents(path, dbc_overrides)
    matches = match_signals(contents.dbcs)
    imu_topics = [t.topic for t in contents.topics if t.feeds == "imu"]
    if imu_topics:   # the IMU of a ROS 2 bag is its Imu topic: CAN candidates only listed (in the comment)
        matches = {c: ms for c, ms in matches.items() if CANONICAL_SIGNALS[c][0] != "imu"}
    best = best_matches(matches)
    alternatives = {c: [m for m in matches[c] if m != best[c]] for c in best}
    required = required_for(drive_tables(contents, best), best)
    missing = tuple(c for c in CANONICAL_SIGNALS if c not in best)
    text = render(contents, best, alternatives, required, missing, imu_topics)
    check_skeleton(text, f"skeleton of {contents.path}")
    return Skeleton(text, best, alternatives, required, contents.topics, missing)


# ------------------------------------------------------------------------------------ rendering
def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def _required_line(key: str, attached: Mapping[str, Any]) -> str:
    """``name = nan  # REQUIRED: ...`` (or the drive's attached value, said so)."""
    name = key.rsplit(".", 1)[1]
    req = REQUIRED_KEYS[key]
    default = _default(key)
    if key in attached:
        return f"{name} = {_toml_value(attached[key])}  # from the drive's profile.toml attachment: {required_doc(key)}"
    unset: Any = [math.nan] * len(default) if isinstance(default, list) else math.nan
    thesis = req.thesis or _toml_value(default)
    return f"{name} = {_toml_value(unset)}  # REQUIRED: {required_doc(key)}; {req.measure}; the thesis' Passat CC: {thesis}"


def _default(key: str) -> Any:
    node: Any = default_data()
    for part in key.split("."):
        node = node[part]
    return node


def _signal_block(name: str, m: SignalMatch, others: list[SignalMatch], required: tuple[str, ...],
                  attached: Mapping[str, Any]) -> list[str]:
    lines = [f"[signals.{name}]"]
    dbc_unit = f"DBC unit '{m.dbc_unit}'" if m.dbc_unit else "no unit in the DBC"
    lines.append(f"# {m.bus}: {m.message}.{m.signal} ({dbc_unit}; match score {m.score:g})")
    lines += [f"# {note}" for note in m.notes]
    if others:
        shown = ", ".join(f"{o.where} ({o.score:g})" for o in others[:5])
        more = f" and {len(others) - 5} more" if len(others) > 5 else ""
        lines.append(f"# other candidates: {shown}{more}")
    if name in _FLU_FLIPS and "imu" not in f"{m.bus} {m.message}".lower():
        lines.append("# check the sign: imu_* are in the IMU's axes forward-right-down (f_y > 0 to the right, "
                     "w_z > 0 turning right); a vehicle bus' signal is often forward-left-up: then factor = -1.0")
    lines += [f"bus = {_toml_value(m.bus)}", f"message = {_toml_value(m.message)}",
              f"signal = {_toml_value(m.signal)}", f"unit = {_toml_value(m.unit)}",
              f"sign_signal = {_toml_value(m.sign_signal)}", "offset = 0.0"]
    key = f"signals.{name}.factor"
    if key in required:
        lines.append(_required_line(key, attached))
        lut_in, lut_out = _default(f"signals.{name}.lut_in"), _default(f"signals.{name}.lut_out")
        lines.append(f"# or factor = 1.0 with a lookup table; the thesis' Passat CC (Fig. 2.9, rad -> rad):")
        lines.append(f"# lut_in = {_toml_value(lut_in)}")
        lines.append(f"# lut_out = {_toml_value(lut_out)}")
    else:
        lines.append(f"factor = {_toml_value(m.factor)}")
    lines += ["lut_in = []", "lut_out = []"]
    return lines


def _missing_block(name: str, contents: DriveContents, imu_topics: list[str]) -> list[str]:
    """A canonical signal no DBC signal matched (or an IMU signal of a bag with an Imu topic): a
    comment, and an entry on no bus where the default mapping would otherwise be looked for on one
    of the drive's buses."""
    if imu_topics and CANONICAL_SIGNALS[name][0] == "imu":
        lines = [f"# [signals.{name}]: the IMU is topic {', '.join(imu_topics)} (see [channels.topics]), not CAN"]
    else:
        lines = [f"# [signals.{name}]: no DBC signal matches (buses: "
                 + (", ".join(f"{b} ({contents.dbc_source.get(b, 'no DBC')})" for b in sorted(contents.buses))
                    or "none") + "); map it by hand: bus, message, signal, unit"]
    if _default(f"signals.{name}.bus") in contents.buses:
        lines += [f"[signals.{name}]", '# bus "" (none): the default mapping is not looked for on this drive',
                  'bus = ""', 'message = ""', 'signal = ""', f"unit = {_toml_value(_default(f'signals.{name}.unit'))}",
                  'sign_signal = ""', "lut_in = []", "lut_out = []"]
    return lines


def _topics_block(topics: tuple[Topic, ...]) -> list[str]:
    live = "channels" in SECTIONS
    pre = "" if live else "# "
    lines = ["# ROS 2 topics and the tables they feed (by message type; \"ignore\" skips a topic)"]
    if not live:
        lines.append("# (this evade has no [channels] section yet: the table is written as a comment)")
    lines.append(f"{pre}[channels.topics]")
    for t in topics:
        count = f", {t.count} messages" if t.count >= 0 else ""
        note = f"; {t.note}" if t.note else ""
        lines.append(f"{pre}{_toml_value(t.topic)} = {_toml_value(t.feeds)}  # {t.message_type or 'no schema'}{count}{note}")
    return lines


def render(contents: DriveContents, best: Mapping[str, SignalMatch], alternatives: Mapping[str, list[SignalMatch]],
           required: tuple[str, ...], missing: tuple[str, ...], imu_topics: list[str] = ()) -> str:
    """The skeleton's TOML text."""
    from evade import __version__

    buses = ", ".join(f"{b} ({contents.dbc_source.get(b, 'no DBC: give one with --dbc ' + b + '=FILE')})"
                      for b in sorted(contents.buses)) or "none"
    out = [f"# evade vehicle profile skeleton of {contents.path.name}, written by `evade profile init --from` "
           f"(evade {__version__}).",
           "# Filled in from the drive: [signals] (DBC signals matching the canonical signals by name and unit,",
           "# the best match taken, the others listed) and [channels.topics] (ROS 2 topics by message type).",
           "# What no drive can tell is `nan  # REQUIRED: ...`: set each one; `evade replay` names every one still",
           "# unset that the requested stages read (exit 2) before any stage runs. Every other key keeps evade's",
           "# default (`evade profile show --doc` explains each key).",
           f"# CAN buses: {buses}", ""]
    for section in ("vehicle", "tyre", "mounting"):
        keys = [k for k in required if k.startswith(section + ".")]
        if keys:
            out.append(f"[{section}]")
            out += [_required_line(k, contents.attached) for k in keys]
            out.append("")
    for name in CANONICAL_SIGNALS:
        if name in best:
            out += _signal_block(name, best[name], alternatives.get(name, []), required, contents.attached)
        else:
            out += _missing_block(name, contents, list(imu_topics))
        out.append("")
    if contents.topics:
        out += _topics_block(contents.topics)
        out.append("")
    return "\n".join(out).rstrip() + "\n"


def check_skeleton(text: str, source: str) -> None:
    """The skeleton loads as a profile (NaN where required): a ProfileError names what does not."""
    from evade.profile import defaults

    try:
        defaults().overlay(load_toml_text(text, source), source)
    except ProfileError as exc:
        raise ProfileError(f"the skeleton does not validate (a bug in evade, please report): {exc}") from None

