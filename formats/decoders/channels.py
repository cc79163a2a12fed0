"""Which channel feeds which canonical table: the profile's ``[channels.topics]`` mapping over the
defaults by message type (docs/drive-format.md, "ROS 2 recordings").

A feed is one of ``imu``, ``gnss``, ``gnss_velocity`` (the velocity of a NavSatFix ``gnss``),
``ubx`` (a UBX byte stream, decoded to ``gnss``), ``gnss_reference`` (a second receiver's UBX,
``/gnss/ubx_reference``), ``can:<bus>`` (frames of one CAN bus, decoded
through ``<bus>.dbc``), ``reference`` (OxTS NCOM) or ``ignore``. A topic the profile does not name
feeds what its message type does:

    sensor_msgs/msg/Imu                            imu
    sensor_msgs/msg/NavSatFix                      gnss
    geometry_msgs/msg/TwistWithCovarianceStamped   gnss_velocity
    ublox_msgs/msg/NavPVT                          gnss
    std_msgs/msg/UInt8MultiArray                   ubx when the topic's name contains "ubx"
    can_msgs/msg/Frame                             can:<the topic's last segment>
    oxts_msgs/msg/Ncom                             reference

and the drive layout's own channels: ``/gnss/ubx`` ubx, ``/gnss/ubx_reference`` gnss_reference, ``/can/<bus>`` can:<bus>, ``/oxts/ncom``
reference, ``/gnss/pps`` pps. Two topics feeding one table (two Imu topics, a NavSatFix beside
NavPVT mapped so by the profile, an Imu topic beside the profile's CAN IMU signals) are a
ConfigError that names both and the key that resolves it, raised before any message is decoded.
Several GNSS topics by default (a u-blox driver publishes the fix as NavPVT and as NavSatFix) are
not: the richest feeds the gnss table, the others are ignored, and the run log says so.
"""

from __future__ import annotations

import dataclasses
import difflib
from typing import Any, Iterable, Mapping

from evade.errors import ConfigError
from evade.formats.mcap import ChannelInfo
from evade.formats.mcap import ros2_msgs as rm
from evade.profile import Profile
from evade.schema import CANONICAL_SIGNALS, CHANNEL_FEEDS

FEEDS = CHANNEL_FEEDS   # and "can:<bus>"
# the feeds each message type (or drive-layout encoding) can give; "can:" = any can:<bus>
_TYPE_FEEDS: dict[str, tuple[str, ...]] = {
    rm.IMU: ("imu",), rm.NAV_SAT_FIX: ("gnss",), rm.TWIST_WITH_COVARIANCE_STAMPED: ("gnss_velocity",),
    rm.NAV_PVT: ("gnss",), rm.UINT8_MULTI_ARRAY: ("ubx",), rm.CAN_FRAME: ("can:",), rm.NCOM: ("reference",),
    "ubx": ("ubx", "gnss_reference"), "socketcan": ("can:",), "ncom": ("reference",), "pps": ("pps",),
}
# the table a feed fills (one source each); can:<bus> fills its bus
TABLE_OF_FEED = {"imu": "imu", "gnss": "gnss", "ubx": "gnss", "gnss_velocity": "gnss_velocity",
                  "gnss_reference": "gnss_reference",
                  "reference": "reference", "pps": "pps"}
KEY = "channels.topics"
# which of two GNSS sources to suggest keeping: the receiver's own messages carry every accuracy
# field, satellites and GPS time; NavSatFix none of those
SOURCE_RICHNESS = {"ubx": -3, rm.UINT8_MULTI_ARRAY: -3, rm.NAV_PVT: -2, rm.NAV_SAT_FIX: -1}


@dataclasses.dataclass(frozen=True)
class ChannelFeed:
    topic: str
    kind: str      # the message type (cdr), or the drive layout's encoding (ubx, socketcan, ncom, pps)
    feed: str      # imu, gnss, ..., can:<bus>, ignore; "" = nothing evade decodes
    origin: str    # "profile" (channels.topics), "type" (the default of its message type), "none"


@dataclasses.dataclass(frozen=True)
class ChannelMap:
    """The feed of every channel of one drive, by topic."""

    by_topic: Mapping[str, ChannelFeed]

    def feed(self, topic: str) -> str:
        f = self.by_topic.get(topic)
        return f.feed if f is not None else ""

    def ignored(self, topic: str) -> bool:
        return self.feed(topic) == "ignore"

    def bus(self, topic: str) -> str | None:
        """The CAN bus a topic's frames belong to (None: not a CAN feed)."""
        f = self.feed(topic)
        return f[4:] if f.startswith("can:") else None

    def topics_feeding(self, feed: str) -> list[str]:
        return sorted(t for t, f in self.by_topic.items() if f.feed == feed)

    def as_info(self) -> dict[str, str]:
        """topic -> feed ("ignored" for ignore, "" for nothing) as ``evade info`` shows it."""
        return {t: ("ignored" if f.feed == "ignore" else f.feed) for t, f in sorted(self.by_topic.items())}


def kind_of(channel: ChannelInfo) -> str:
    """What a channel carries: its ROS 2 message type (cdr) or its drive-layout encoding."""
    if (channel.source_encoding or channel.message_encoding) == "cdr":
        return channel.schema_name
    if channel.message_encoding == "json" and channel.topic == "/gnss/pps":
        return "pps"
    return channel.message_encoding


def default_feed(channel: ChannelInfo) -> str:
    """The feed of a channel the profile does not name ("" when evade reads nothing of it)."""
    kind = kind_of(channel)
    if kind == rm.UINT8_MULTI_ARRAY:
        return "ubx" if "ubx" in channel.topic.lower() else ""
    if kind == rm.CAN_FRAME:
        return "can:" + (channel.topic.rstrip("/").rsplit("/", 1)[-1] or channel.topic)
    if kind == "socketcan":
        topic = channel.topic
        return "can:" + (topic[5:] if topic.startswith("/can/") and len(topic) > 5 else topic.strip("/"))
    if kind == "ubx" and channel.topic == "/gnss/ubx_reference":
        return "gnss_reference"
    feeds = _TYPE_FEEDS.get(kind)
    return feeds[0] if feeds else ""


def _checked(topic: str, value: str, channel: ChannelInfo | None, where: str) -> str:
    """A channels.topics value: a known feed, and one the topic's message type can give."""
    key = f'{KEY}."{topic}"'
    if not (value in FEEDS or (value.startswith("can:") and len(value) > 4)):
        close = difflib.get_close_matches(value, list(FEEDS) + ["can:<bus>"], n=1, cutoff=0.5)
        raise ConfigError(f"{where}: {key} = '{value}': expected one of {', '.join(FEEDS)} or can:<bus>"
                          + (f"; did you mean '{close[0]}'?" if close else ""))
    if channel is None or value == "ignore":
        return value
    kind = kind_of(channel)
    allowed = _TYPE_FEEDS.get(kind, ())
    if not any(value == a or (a == "can:" and value.startswith("can:")) for a in allowed):
        can = " or ".join(a if a != "can:" else "can:<bus>" for a in allowed + ("ignore",))
        raise ConfigError(f"{where}: {key} = '{value}': the topic carries {kind or 'an unknown encoding'}, which "
                          f"evade can read as {can}")
    if kind == "socketcan" and value != default_feed(channel):
        raise ConfigError(f"{where}: {key} = '{value}': a drive-layout CAN channel's bus is its topic "
                          f"({default_feed(channel)}); rename the bus with --dbc or use 'ignore'")
    return value


def _imu_signal_buses(profile: Profile) -> set[str]:
    """The CAN buses the profile's [signals.imu_*] read the imu table from."""
    return {spec["bus"] for name, spec in profile["signals"].items()
            if CANONICAL_SIGNALS.get(name, ("",))[0] == "imu"}


def _one_source_each(feeds: Mapping[str, ChannelFeed], profile: Profile, where: str) -> None:
    """ConfigError when two topics fill one table (or one CAN bus), or an Imu topic competes with
    the profile's CAN IMU signals on a bus the drive has."""
    by_table: dict[str, list[str]] = {}
    for topic, f in feeds.items():
        table = f.feed if f.feed.startswith("can:") else TABLE_OF_FEED.get(f.feed)
        if table:
            by_table.setdefault(table, []).append(topic)
    for table, topics in sorted(by_table.items()):
        if len(topics) > 1:
            # the one to keep first: the richer GNSS source (a UBX stream or NavPVT over NavSatFix)
            a, b = sorted(topics, key=lambda t: (SOURCE_RICHNESS.get(feeds[t].kind, 0), t))[:2]
            what = f"CAN bus '{table[4:]}'" if table.startswith("can:") else f"the {table} table"
            raise ConfigError(f"{where}: topics {a} and {b} both feed {what}; keep one with "
                              f'{KEY}."{b}" = "ignore" (or "{KEY}."{a}" = "ignore")'
                              + ("" if not table.startswith("can:") else f', or map one to another bus ("can:<bus>")'))
    imu_topics = by_table.get("imu", [])
    can_buses = {t: f.feed[4:] for t, f in feeds.items() if f.feed.startswith("can:")}
    clash = sorted(t for t, bus in can_buses.items() if bus in _imu_signal_buses(profile))
    if imu_topics and clash:
        raise ConfigError(f"{where}: topic {imu_topics[0]} and the profile's [signals.imu_*] on {clash[0]} "
                          f"(bus '{can_buses[clash[0]]}') both feed the imu table; keep one with "
                          f'{KEY}."{imu_topics[0]}" = "ignore" (or "{KEY}."{clash[0]}" = "ignore")')


def channel_map(channels: Iterable[ChannelInfo], profile: Profile, where: str, log: Any = None) -> ChannelMap:
    """The feed of every channel (see the module docstring); ConfigError for a mapping value that
    is not a feed or that the topic's type cannot give, and for two sources of one table. A
    mapped topic the drive lacks is a run-log line (``log``), with the closest topic."""
    channels = list(channels)
    mapping: Mapping[str, str] = profile["channels"]["topics"]
    by_topic = {c.topic: c for c in channels}
    feeds: dict[str, ChannelFeed] = {}
    for c in channels:
        if c.topic in mapping:
            feeds[c.topic] = ChannelFeed(c.topic, kind_of(c), _checked(c.topic, mapping[c.topic], c, where), "profile")
        else:
            feed = default_feed(c)
            feeds[c.topic] = ChannelFeed(c.topic, kind_of(c), feed, "type" if feed else "none")
    for topic in sorted(set(mapping) - set(by_topic)):
        _checked(topic, mapping[topic], None, where)
        if log is not None:
            close = difflib.get_close_matches(topic, sorted(by_topic), n=1, cutoff=0.6)
            log.warning("formats.drive", f'{KEY}."{topic}": the drive has no such topic'
                        + (f"; did you mean {close[0]}?" if close else ""), key="channels_topic_absent")
    _richest_gnss_by_default(feeds, where, log)
    _one_source_each(feeds, profile, where)
    return ChannelMap(feeds)


def richest_gnss_by_default(feeds: Mapping[str, ChannelFeed]) -> tuple[ChannelFeed | None, list[ChannelFeed]]:
    """A u-blox ROS 2 driver publishes one fix several ways (NavPVT, NavSatFix + its velocity, the
    raw stream): when no GNSS topic is mapped by the profile, the richest feeds the gnss table
    (SOURCE_RICHNESS) and the others are to be ignored; a NavSatFix velocity topic goes with its
    NavSatFix. Returns (the topic kept, the feeds to ignore); (None, []) when there is nothing to
    choose (one GNSS source, or the profile maps them: two mapped to gnss stay an error)."""
    gnss = [f for f in feeds.values() if TABLE_OF_FEED.get(f.feed) == "gnss"]
    if len(gnss) < 2 or any(f.origin == "profile" for f in gnss):
        return None, []
    keep = sorted(gnss, key=lambda f: (SOURCE_RICHNESS.get(f.kind, 0), f.topic))[0]
    drop = [f for f in gnss if f is not keep]
    if keep.kind != rm.NAV_SAT_FIX:
        drop += [f for f in feeds.values() if f.feed == "gnss_velocity" and f.origin == "type"]
    return keep, drop


def _richest_gnss_by_default(feeds: dict[str, ChannelFeed], where: str, log: Any) -> None:
    """Apply :func:`richest_gnss_by_default` to ``feeds`` and say so in the run log."""
    keep, drop = richest_gnss_by_default(feeds)
    for f in drop:
        feeds[f.topic] = dataclasses.replace(f, feed="ignore")
    if keep is not None and log is not None:
        names = ", ".join(sorted(f.topic for f in drop))
        log.warning("formats.drive", f"{where}: several topics carry the GNSS fix: {keep.topic} ({keep.kind}) feeds "
                    f"the gnss table, {names} ignored; choose with {KEY} (evade profile init --from writes it)",
                    key="channels_gnss_chosen")
