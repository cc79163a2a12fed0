"""Frames -> one table per DBC message (:func:`decode`), with every skipped frame counted.

What :func:`decode` skips is counted in the RunLog (``can.*`` counters) and summarised in one
warning per kind: error frames, remote frames, frames whose id is not in the DBC, and frames
shorter than their DBC message (never decoded from padding); and the problems the reader counted
in ``Frames.problems`` (damaged socketcan records, unreadable log lines, a cut file). Signals a
DBC places beyond its message length (real DBCs do, e.g. vw_pq's Lenkhilfe_1) are decoded where
the frame is long enough and NaN elsewhere, with a warning.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from evade.formats.can.codec import _byte_span, decode_message_frames, message_width
from evade.formats.can.frames import CAN_SFF_MASK, Frames
from evade.formats.can.logs import _LINE_PROBLEMS
from evade.runlog import RunLog

STAGE = "formats.can"


def decode(db, frames: Frames, log: RunLog | None = None, source: str = "") -> dict[str, pd.DataFrame]:
    """Frames -> ``{DBC message name: DataFrame}`` with ``t`` and one column per signal
    (physical units of the DBC; value tables kept as integer codes; multiplexed signals NaN where
    not selected). Rows keep the frames' order. Error and remote frames, frames with ids not in
    the DBC and frames shorter than their DBC message are skipped and counted in ``log``
    (``source`` names the bus/channel in the warnings). Frames from a log with more than one
    channel (``Frames.channel``) get a ``channel`` column after ``t`` (``can_channel`` if the DBC
    message has a signal named channel). ``df.attrs`` holds ``frame_id``, ``is_extended`` and
    ``units``."""
    log = log if log is not None else RunLog()
    where = f"{source}: " if source else ""
    for key, value in sorted(frames.problems.items()):
        if value:
            log.count(f"can.{key}", int(value))
            at = frames.details.get(key)
            if key in _LINE_PROBLEMS:
                text = f"{value} {_LINE_PROBLEMS[key].format(s='' if value == 1 else 's')}" + (f": {at}" if at else "")
            elif key == "truncated_file_bytes":
                text = f"file truncated or damaged, {value} bytes not read" + (f": {at}" if at else "")
            else:
                text = f"{value} {key.replace('_', ' ')} in socketcan records (skipped)" + (f": {at}" if at else "")
            log.warning(STAGE, f"{where}{text}", key=f"can.{key}")
    n = len(frames)
    if n == 0:
        return {}
    special = frames.is_error | frames.is_remote
    n_err, n_rtr = int(frames.is_error.sum()), int((frames.is_remote & ~frames.is_error).sum())
    if n_err:
        log.count("can.error_frames", n_err)
        log.warning(STAGE, f"{where}{n_err} error frames skipped", key="can.error_frames")
    if n_rtr:
        log.count("can.remote_frames", n_rtr)
        log.warning(STAGE, f"{where}{n_rtr} remote frames skipped", key="can.remote_frames")

    # message index of every frame (-1: unknown id, -2: error/remote), by table lookup
    messages = list(db.messages)
    index = _message_index(messages, frames)
    index[special] = -2
    counts = np.bincount(index + 2, minlength=len(messages) + 2)
    order = np.argsort(index, kind="stable")  # radix sort on int16
    bounds = np.r_[0, np.cumsum(counts)]
    le0 = None
    if any(message_width(m) == 8 for m in messages):
        le0 = np.ascontiguousarray(frames.data[:, :8]).view("<u8").reshape(-1).astype(np.uint64)
    tables: dict[str, pd.DataFrame] = {}
    # a log with several channels (can0/can1, Vector channels 1/2): each table says which
    multi_channel = len(frames.channels()) > 1
    unknown_frames = int(counts[1])
    short = {}
    for k, message in enumerate(messages):
        idx = order[bounds[k + 2]:bounds[k + 3]]
        if idx.size == 0:
            continue
        full = frames.dlc[idx] >= message.length
        if not full.all():
            short[message.name] = int((~full).sum())
            idx = idx[full]
            if idx.size == 0:
                continue
        width = message_width(message)
        beyond = [s.name for s in message.signals if _byte_span(s)[1] >= message.length]
        if beyond:
            log.warning(STAGE, f"{where}DBC message {message.name} ({message.length} bytes) places "
                        f"{len(beyond)} signals beyond its length ({', '.join(beyond[:4])}"
                        f"{', ...' if len(beyond) > 4 else ''}): decoded where the frame holds "
                        "them, NaN elsewhere", key="can.signals_beyond_dbc_length")
        if width == 8:
            signals = decode_message_frames(message, None, frames.dlc[idx], le0=le0[idx])
        else:
            signals = decode_message_frames(message, frames.data[idx, :width], frames.dlc[idx])
        # fresh columns owned by nobody else: no copy, no block consolidation
        lead = {"t": frames.t[idx]}
        if multi_channel:
            lead["channel" if "channel" not in signals else "can_channel"] = frames.channel[idx].astype(str)
        df = pd.DataFrame({**lead, **signals}, copy=False)
        df.attrs.update(frame_id=int(message.frame_id), is_extended=bool(message.is_extended_frame),
                        units={s.name: (s.unit or "") for s in message.signals})
        tables[message.name] = df
    unknown_ids = set()
    if unknown_frames:
        unk = index == -1
        unknown_ids = set(np.unique(frames.can_id[unk].astype(np.int64)
                                    | (frames.is_extended[unk].astype(np.int64) << 32)).tolist())
    if unknown_frames:
        log.count("can.unknown_id_frames", unknown_frames)
        ids = ", ".join(_format_id(k) for k in sorted(unknown_ids)[:8])
        more = f" (+{len(unknown_ids) - 8} more)" if len(unknown_ids) > 8 else ""
        log.warning(STAGE, f"{where}{unknown_frames} frames with {len(unknown_ids)} ids not in the "
                    f"DBC skipped: {ids}{more}", key="can.unknown_id_frames")
    for name, count in short.items():
        log.count("can.short_frames", count)
        log.warning(STAGE, f"{where}{count} frames of {name} shorter than its DBC length "
                    f"{db.get_message_by_name(name).length} bytes skipped", key="can.short_frames")
    return tables


def _message_index(messages, frames: Frames) -> np.ndarray:
    """Index into ``messages`` of each frame's (id, IDE) pair, -1 where the DBC has none (int16).
    Standard ids through a 2048-entry table, extended ids through the few distinct ids present."""
    dtype = np.int16 if len(messages) < 2**15 - 2 else np.int32
    index = np.full(len(frames), -1, dtype)
    std_table = np.full(CAN_SFF_MASK + 1, -1, dtype)
    ext_ids: dict[int, int] = {}
    for k, m in enumerate(messages):
        if m.is_extended_frame:
            ext_ids[int(m.frame_id)] = k
        elif m.frame_id <= CAN_SFF_MASK:
            std_table[m.frame_id] = k
    ext = frames.is_extended
    std = ~ext
    std_ids = frames.can_id[std]
    # an 11-bit frame claiming a larger id matches nothing (never masked onto another message)
    index[std] = np.where(std_ids <= CAN_SFF_MASK, std_table[np.minimum(std_ids, CAN_SFF_MASK)], -1)
    if ext.any() and ext_ids:
        ids, inverse = np.unique(frames.can_id[ext], return_inverse=True)
        lookup = np.array([ext_ids.get(int(i), -1) for i in ids], dtype)
        index[ext] = lookup[inverse]
    return index


def _format_id(key: int) -> str:
    can_id, ext = key & 0xFFFFFFFF, key >> 32
    return f"0x{can_id:08X}x" if ext else f"0x{can_id:03X}"
