"""CAN frames as numpy columns (:class:`Frames`) and the linux/can.h constants of the package.

Every reader of the package (socketcan records, CAN log files, the DBC encoder) produces
:class:`Frames`; :func:`evade.formats.can.decode` turns them into per-message tables.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable

import numpy as np

# linux/can.h
CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
CAN_SFF_MASK = 0x000007FF
CAN_EFF_MASK = 0x1FFFFFFF
CANFD_BRS = 0x01
CANFD_ESI = 0x02
CANFD_FDF = 0x04
CAN_MTU = 16
CANFD_MTU = 72
CAN_MAX_DLEN = 8
CANFD_MAX_DLEN = 64


def _one_line(exc: BaseException) -> str:
    """A library's error message on one line (its type name when it has no message), for the
    warnings and errors that name a damaged file."""
    text = " ".join(str(exc).split())
    return text if text else type(exc).__name__


@dataclasses.dataclass
class Frames:
    """CAN frames as numpy columns (one row per frame).

    ``t`` float64 [s], ``can_id`` uint32 (without flag bits), ``is_extended``/``is_fd``/
    ``is_error``/``is_remote`` bool, ``dlc`` uint8 = payload length in bytes (for remote frames the
    requested length), ``data`` (N, 64) uint8, zero beyond ``dlc``. ``problems`` counts what the
    reader could not turn into frames (``truncated_bytes``, ``bad_length``, ``bad_id``, ...) and
    ``details`` says where (e.g. ``{"bad_lines": "lines 51, 90"}``). ``channel`` (optional,
    object array of str) is the bus channel a log file names for each frame (``can0``, ``1``);
    None where the source has one bus (an MCAP ``/can/<bus>`` channel).
    """

    t: np.ndarray
    can_id: np.ndarray
    is_extended: np.ndarray
    is_fd: np.ndarray
    is_error: np.ndarray
    is_remote: np.ndarray
    dlc: np.ndarray
    data: np.ndarray
    problems: dict[str, int] = dataclasses.field(default_factory=dict)
    channel: np.ndarray | None = None
    details: dict[str, str] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        self.t = np.asarray(self.t, dtype=np.float64).reshape(-1)
        n = self.t.shape[0]
        self.can_id = np.asarray(self.can_id, dtype=np.uint32).reshape(-1)
        self.is_extended = np.asarray(self.is_extended, dtype=bool).reshape(-1)
        self.is_fd = np.asarray(self.is_fd, dtype=bool).reshape(-1)
        self.is_error = np.asarray(self.is_error, dtype=bool).reshape(-1)
        self.is_remote = np.asarray(self.is_remote, dtype=bool).reshape(-1)
        self.dlc = np.asarray(self.dlc, dtype=np.uint8).reshape(-1)
        data = np.asarray(self.data, dtype=np.uint8)
        if data.ndim != 2 or data.shape[1] > CANFD_MAX_DLEN:
            raise ValueError(f"Frames.data must be (N, <=64) uint8, got shape {data.shape}")
        if data.shape[1] < CANFD_MAX_DLEN:
            data = np.pad(data, ((0, 0), (0, CANFD_MAX_DLEN - data.shape[1])))
        self.data = data
        for col in ("can_id", "is_extended", "is_fd", "is_error", "is_remote", "dlc", "data"):
            if getattr(self, col).shape[0] != n:
                raise ValueError(f"Frames.{col} has {getattr(self, col).shape[0]} rows, t has {n}")
        self.problems = dict(self.problems)
        self.details = dict(self.details)
        if self.channel is not None:
            self.channel = np.asarray(self.channel, dtype=object).reshape(-1)
            if self.channel.shape[0] != n:
                raise ValueError(f"Frames.channel has {self.channel.shape[0]} rows, t has {n}")

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @classmethod
    def empty(cls) -> Frames:
        z = np.zeros(0)
        return cls(z, z, z, z, z, z, z, np.zeros((0, CANFD_MAX_DLEN), np.uint8))

    def take(self, index) -> Frames:
        """Rows selected by a boolean mask or an index array (problems are kept)."""
        return Frames(self.t[index], self.can_id[index], self.is_extended[index],
                      self.is_fd[index], self.is_error[index], self.is_remote[index],
                      self.dlc[index], self.data[index], dict(self.problems),
                      None if self.channel is None else self.channel[index], dict(self.details))

    def channels(self) -> dict[str, int]:
        """Frames per channel name (``{}`` when the source names no channels)."""
        if self.channel is None or len(self) == 0:
            return {}
        names, counts = np.unique(self.channel.astype(str), return_counts=True)
        return {str(k): int(v) for k, v in zip(names, counts)}

    @classmethod
    def concat(cls, parts: Iterable[Frames]) -> Frames:
        parts = list(parts)
        if not parts:
            return cls.empty()
        problems: dict[str, int] = {}
        details: dict[str, str] = {}
        for p in parts:
            for k, v in p.problems.items():
                problems[k] = problems.get(k, 0) + v
            for k, v in p.details.items():
                details.setdefault(k, v)
        cat = lambda col: np.concatenate([getattr(p, col) for p in parts])  # noqa: E731
        channel = None
        if any(p.channel is not None for p in parts):
            channel = np.concatenate([p.channel if p.channel is not None else np.full(len(p), "", object)
                                      for p in parts])
        return cls(cat("t"), cat("can_id"), cat("is_extended"), cat("is_fd"), cat("is_error"),
                   cat("is_remote"), cat("dlc"), cat("data"), problems, channel, details)

    def payload(self, i: int) -> bytes:
        """The data bytes of frame ``i`` (``dlc`` long; empty for remote frames)."""
        return b"" if self.is_remote[i] else bytes(self.data[i, : self.dlc[i]])
