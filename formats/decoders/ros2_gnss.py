"""``ros2.navsatfix`` + ``ros2.gnss_velocity``: ``sensor_msgs/msg/NavSatFix`` with the velocity of
a ``geometry_msgs/msg/TwistWithCovarianceStamped`` topic -> the ``gnss`` table.

- position: latitude/longitude [deg] -> lat/lon [rad], altitude (above the WGS 84 ellipsoid) ->
  height; t_avail = the message time (header.stamp, or log_time: ``channels.time``);
- accuracy from position_covariance (ENU, row major, m^2): ``h_acc = sqrt((c_EE + c_NN) / 2)``
  (the horizontal standard deviation per axis; u-blox drivers publish c_EE = c_NN = hAcc^2),
  ``v_acc = sqrt(c_UU)``; NaN when position_covariance_type is COVARIANCE_TYPE_UNKNOWN;
- fix: status >= STATUS_FIX -> fix_type 3, valid; STATUS_NO_FIX -> fix_type 0, not valid;
  num_sv unknown (<NA>), itow NaN, week -1 (NavSatFix carries no GPS time);
- velocity: twist.twist.linear in ENU (the frame GNSS drivers publish it in) -> vel_n = v_y,
  vel_e = v_x, vel_d = -v_z, joined to the fix of nearest stamp within
  ``channels.gnss_velocity_tolerance_s`` (NaN without one); ``s_acc = sqrt((c_xx + c_yy) / 2)``
  from its covariance (NaN when not given); course = atan2(vel_e, vel_n) in [0, 2 pi);
- t_valid from the arrival (no pulses): left out here, set by open_drive's delay step (formats.gnss_delay).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from evade.formats.decoders.base import DecodedTables
from evade.formats.decoders.registry import register
from evade.formats.decoders.ros2 import Ros2MessageDecoder, message_times, stamp_s
from evade.formats.mcap import ChannelInfo
from evade.formats.mcap import ros2_msgs as rm
from evade.schema import TABLES

COVARIANCE_TYPE_UNKNOWN = 0
STATUS_FIX = 0


def horizontal_vertical_sigma(cov_enu: np.ndarray, cov_type: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(h_acc, v_acc) [m] from row-major ENU position covariances (n, 9): sqrt((c_EE + c_NN) / 2)
    and sqrt(c_UU); NaN where the covariance type is unknown or a variance is negative."""
    c = np.asarray(cov_enu, np.float64)
    known = np.asarray(cov_type) != COVARIANCE_TYPE_UNKNOWN
    with np.errstate(invalid="ignore"):
        h = np.sqrt(0.5 * (c[:, 0] + c[:, 4]))
        v = np.sqrt(c[:, 8])
    return np.where(known, h, np.nan), np.where(known, v, np.nan)


def enu_to_ned(v_enu: np.ndarray) -> np.ndarray:
    """Velocities (n, 3) east-north-up -> north-east-down."""
    v = np.asarray(v_enu, np.float64)
    return np.stack([v[:, 1], v[:, 0], -v[:, 2]], axis=1)


def speed_sigma(c_xx: np.ndarray, c_yy: np.ndarray) -> np.ndarray:
    """s_acc [m/s] from the linear x and y variances of twist covariances (elements 0 and 7 of
    the row-major 6x6): sqrt((c_xx + c_yy) / 2); NaN where they are not positive (not given)."""
    s = 0.5 * (np.asarray(c_xx, np.float64) + np.asarray(c_yy, np.float64))
    return np.where(s > 0, np.sqrt(np.where(s > 0, s, 0.0)), np.nan)


def course_of(vel_n: np.ndarray, vel_e: np.ndarray) -> np.ndarray:
    """Course over ground [rad] in [0, 2 pi), clockwise from north (NaN without velocity)."""
    return np.mod(np.arctan2(vel_e, vel_n), 2 * np.pi)


def nearest_within(t: np.ndarray, t_src: np.ndarray, tol: float) -> np.ndarray:
    """Index into sorted ``t_src`` of the sample nearest each ``t`` (-1 when none within ``tol``)."""
    if len(t_src) == 0:
        return np.full(len(t), -1)
    j = np.clip(np.searchsorted(t_src, t), 1, max(len(t_src) - 1, 1))
    prev = np.clip(j - 1, 0, len(t_src) - 1)
    nxt = np.clip(j, 0, len(t_src) - 1)
    pick = np.where(np.abs(t_src[nxt] - t) < np.abs(t - t_src[prev]), nxt, prev)
    return np.where(np.abs(t_src[pick] - t) <= tol, pick, -1)


class Ros2GnssVelocityDecoder(Ros2MessageDecoder):
    name = "ros2.gnss_velocity"
    feed = "gnss_velocity"

    def __init__(self, ctx) -> None:
        super().__init__(ctx)
        self.rows: list[tuple[float, ...]] = []

    def convert(self, msg: Any) -> tuple[float, ...]:
        lin = msg.twist.twist.linear
        cov = [float(x) for x in msg.twist.covariance]
        if len(cov) != 36:
            raise ValueError("covariance must have 36 elements")
        return (stamp_s(msg.header), float(lin.x), float(lin.y), float(lin.z), cov[0], cov[7])

    def take(self, channel: ChannelInfo, t: float, item: tuple[float, ...]) -> None:
        self.rows.append((t, *item))

    def velocities(self) -> pd.DataFrame:
        """t (the message time), vel_n/e/d [m/s], s_acc [m/s], sorted by t."""
        r = np.array(self.rows, np.float64).reshape(-1, 7)
        t, _ = message_times(r[:, 1], r[:, 0], self.ctx.profile["channels"]["time"])
        v = enu_to_ned(r[:, 2:5])
        df = pd.DataFrame({"t": t, "vel_n": v[:, 0], "vel_e": v[:, 1], "vel_d": v[:, 2],
                           "s_acc": speed_sigma(r[:, 5], r[:, 6])})
        return df.sort_values("t", kind="stable").reset_index(drop=True)

    def finish(self, out: DecodedTables) -> None:
        if self.rows and not self.ctx.decoders["ros2.navsatfix"].topics:
            self.ctx.log.info("formats.ros2", f"{next(iter(self.topics), '')}: GNSS velocity without a NavSatFix "
                              "topic to join; not used", key="ros2_velocity_unused")
        self.rows = []


class Ros2NavSatFixDecoder(Ros2MessageDecoder):
    name = "ros2.navsatfix"
    feed = "gnss"
    order = 24  # before the velocity decoder's finish, which only reports an unused velocity topic

    def __init__(self, ctx) -> None:
        super().__init__(ctx)
        self.rows: list[tuple[float, ...]] = []

    def convert(self, msg: Any) -> tuple[float, ...]:
        cov = [float(x) for x in msg.position_covariance]
        if len(cov) != 9:
            raise ValueError("position_covariance must have 9 elements")
        return (stamp_s(msg.header), float(int(msg.status.status)), float(msg.latitude), float(msg.longitude),
                float(msg.altitude), *cov, float(int(msg.position_covariance_type)))

    def take(self, channel: ChannelInfo, t: float, item: tuple[float, ...]) -> None:
        self.rows.append((t, *item))

    def finish(self, out: DecodedTables) -> None:
        if not self.rows:
            return
        r = np.array(self.rows, np.float64)
        self.rows = []
        chan = self.ctx.profile["channels"]
        t, n_zero = message_times(r[:, 1], r[:, 0], chan["time"])
        status = r[:, 2].astype(np.int64)
        h_acc, v_acc = horizontal_vertical_sigma(r[:, 6:15], r[:, 15].astype(np.int64))
        n = len(r)
        vel = self.ctx.decoders["ros2.gnss_velocity"]
        vdf = vel.velocities() if vel.rows else pd.DataFrame({c: np.zeros(0) for c in ("t", "vel_n", "vel_e", "vel_d", "s_acc")})
        k = nearest_within(t, vdf["t"].to_numpy(), float(chan["gnss_velocity_tolerance_s"]))
        has = k >= 0

        def joined(col: str) -> np.ndarray:
            return np.where(has, vdf[col].to_numpy()[np.maximum(k, 0)] if len(vdf) else np.nan, np.nan)

        vel_n, vel_e, vel_d = joined("vel_n"), joined("vel_e"), joined("vel_d")
        ok = (status >= STATUS_FIX) & np.isfinite(r[:, 3]) & np.isfinite(r[:, 4])
        gnss = pd.DataFrame({
            "t_valid": np.full(n, np.nan), "t_avail": t, "itow": np.full(n, np.nan), "week": np.full(n, -1, np.int64),
            "lat": np.deg2rad(r[:, 3]), "lon": np.deg2rad(r[:, 4]), "height": r[:, 5],
            "vel_n": vel_n, "vel_e": vel_e, "vel_d": vel_d, "course": course_of(vel_n, vel_e),
            "h_acc": h_acc, "v_acc": v_acc, "s_acc": joined("s_acc"), "course_acc": np.full(n, np.nan),
            "fix_type": np.where(ok, 3, 0).astype(np.int64), "num_sv": pd.array([pd.NA] * n, dtype="Int64"),
            "valid": ok,
        })[list(TABLES["gnss"])]
        gnss = gnss.sort_values("t_avail", kind="stable").reset_index(drop=True)
        out.tables["gnss"] = gnss   # t_valid: open_drive's delay step (formats.gnss_delay)
        topic = next(iter(self.topics), "")
        if n_zero:
            self.ctx.log.warning("formats.ros2", f"{topic}: {n_zero} of {n} NavSatFix messages have a zero "
                                 "header.stamp; their log_time used", key="ros2_stamp_zero")
        if len(vdf) and (~has).any():
            self.ctx.log.info("formats.ros2", f"{topic}: {int((~has).sum())} of {n} fixes without a velocity "
                              f"within {chan['gnss_velocity_tolerance_s']:g} s (channels.gnss_velocity_tolerance_s)",
                              key="ros2_fix_without_velocity")
        elif not len(vdf):
            self.ctx.log.warning("formats.ros2", f"{topic}: no GNSS velocity topic (geometry_msgs/msg/"
                                 "TwistWithCovarianceStamped); vel_n/e/d NaN", key="ros2_no_gnss_velocity")
        self.info(out.info, "gnss", time=chan["time"], stamp_zero=n_zero, velocity_topics=dict(vel.topics),
                  velocity_joined=int(has.sum()))
        out.info.setdefault("time_sync", {"mode": "constant delay", "delay_s": self.ctx.profile["time"]["gnss_delay_fallback_s"]})


register(Ros2NavSatFixDecoder, schemas=(("cdr", rm.NAV_SAT_FIX),))
register(Ros2GnssVelocityDecoder, schemas=(("cdr", rm.TWIST_WITH_COVARIANCE_STAMPED),))
