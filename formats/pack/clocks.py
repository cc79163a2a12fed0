"""Every CAN trace onto GPS time: coarse from its absolute clock (Unix UTC -> GPS with the leap
seconds), then the residual offset by cross-correlating a quantity it shares with a GPS-timed
source (yaw rate and longitudinal acceleration vs the NCOM, mean rear wheel speed vs the GNSS
ground speed), or fixed by hand (``--offset``), or by time-pulse edges (``--pps``)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pandas as pd

from evade.errors import ConfigError, DataError
from evade.timesync import GPS_EPOCH_UNIX_S, leap_seconds_at_gps


def coarse_gps_minus_unix_s(t_unix: float) -> float:
    """GPS seconds (since 1980-01-06) - Unix seconds at Unix time t_unix: GPS = UTC + leap seconds."""
    approx = t_unix - GPS_EPOCH_UNIX_S
    leap = int(leap_seconds_at_gps(approx + leap_seconds_at_gps(approx)))
    return float(leap - GPS_EPOCH_UNIX_S)


@dataclasses.dataclass(frozen=True)
class Series:
    """One quantity of one source on a common time axis (s since the provisional log zero)."""

    source: str
    quantity: str
    t: np.ndarray
    x: np.ndarray


def _finite(source: str, quantity: str, t: np.ndarray, x: np.ndarray) -> Series | None:
    ok = np.isfinite(t) & np.isfinite(x)
    return Series(source, quantity, t[ok], x[ok]) if ok.sum() >= 10 else None


def reference_series(ubx_gnss: list[tuple[str, pd.DataFrame]], ncom_refs: list[tuple[str, pd.DataFrame]],
                     zero_s: float) -> dict[str, list[Series]]:
    """The GPS-timed quantities per quantity: NCOM yaw rate and f_x, GNSS and NCOM ground speed."""
    out: dict[str, list[Series]] = {}

    def add(s: Series | None) -> None:
        if s is not None:
            out.setdefault(s.quantity, []).append(s)

    for name, gnss in ubx_gnss:
        t = gnss["gps_s"].to_numpy(np.float64) - zero_s
        add(_finite(name, "speed", t, np.hypot(gnss["vel_n"].to_numpy(np.float64), gnss["vel_e"].to_numpy(np.float64))))
    for name, ref in ncom_refs:
        t = ref["gps_time_s"].to_numpy(np.float64) - zero_s
        for q, col in (("yaw rate", "w_z"), ("longitudinal acceleration", "f_x")):
            add(_finite(name, q, t, ref[col].to_numpy(np.float64)))
        add(_finite(name, "speed", t, np.hypot(ref["vel_n"].to_numpy(np.float64), ref["vel_e"].to_numpy(np.float64))))
    return out


def can_series(name: str, tables: Mapping[str, pd.DataFrame], to_axis_s: float) -> dict[str, Series]:
    """The quantities a CAN trace carries through the profile's [signals], on the coarse axis
    (file time + ``to_axis_s``)."""
    out: dict[str, Series] = {}
    imu = tables.get("imu")
    if imu is not None and len(imu):
        t = imu["t"].to_numpy(np.float64) + to_axis_s
        for q, col in (("yaw rate", "w_z"), ("longitudinal acceleration", "f_x")):
            if col in imu:
                s = _finite(name, q, t, imu[col].to_numpy(np.float64))
                if s is not None:
                    out[q] = s
    veh = tables.get("vehicle")
    if veh is not None and len(veh) and {"wheel_speed_rl", "wheel_speed_rr"} <= set(veh.columns):
        t = veh["t"].to_numpy(np.float64) + to_axis_s
        v = 0.5 * (veh["wheel_speed_rl"].to_numpy(np.float64) + veh["wheel_speed_rr"].to_numpy(np.float64))
        s = _finite(name, "speed", t, v)
        if s is not None:
            out["speed"] = s
    return out


@dataclasses.dataclass(frozen=True)
class PairResult:
    """One cross-correlation: ``offset_s`` added to the CAN trace's coarse GPS times puts it on
    the reference's (None with ``error`` when the estimate failed)."""

    source: str
    reference: str
    quantity: str
    offset_s: float | None
    sigma_s: float | None
    correlation: float | None
    n_samples: int
    error: str = ""

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class SourceOffset:
    """The offset used for one CAN trace and where it came from: "estimated", "set by hand", "pulses"."""

    source: str
    offset_s: float
    sigma_s: float | None
    method: str
    coarse_gps_minus_file_s: float
    pairs: tuple[PairResult, ...] = ()

    def as_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["pairs"] = [p.as_dict() for p in self.pairs]
        return d


def estimate_pair(ref: Series, can: Series, max_lag_s: float):
    """One offset estimate (evade.timealign, helper "align"): the offset to add to the CAN times."""
    from evade.timealign import estimate_offset

    return estimate_offset(ref.t, ref.x, can.t, can.x, max_lag_s=max_lag_s, quantity=can.quantity)


def combine(estimates: list[Any]):
    """One offset from several estimates (evade.timealign.combine_offsets: inverse variance, the
    sigma inflated when they scatter more than their sigmas say)."""
    from evade.timealign import combine_offsets

    return estimates[0] if len(estimates) == 1 else combine_offsets(estimates)


# The quantities a trace and a GPS-timed source may share, in the order they are reported. Yaw
# rate is the same at every point of a rigid body; f_x differs between two mounting points by
# lever-arm terms, the mean rear wheel speed from the ground speed by slip and cornering, so
# their correlation peaks are wider and their sigmas larger (dlc_manual_1g: yaw rate 0.3 ms,
# f_x 54 ms, wheel speed 41 ms against the GNSS): the inverse-variance combination of all of
# them is the yaw rate's offset where the trace has one.
QUANTITIES = ("yaw rate", "longitudinal acceleration", "speed")


def estimate_source_offset(name: str, refs: Mapping[str, list[Series]], cans: Mapping[str, Series],
                           coarse_s: float, max_lag_s: float, gps_names: list[str]) -> SourceOffset:
    """The residual offset of one CAN trace: every quantity it shares with a GPS-timed source is
    cross-correlated and reported; the offset used combines them (inverse variance)."""
    shared = [q for q in QUANTITIES if q in cans and q in refs]
    if not shared:
        gives = ", ".join(cans) or "no yaw rate, f_x or rear wheel speeds through the profile's [signals]"
        raise ConfigError(f"{name} and the GPS-timed sources ({', '.join(gps_names)}) share no quantity to align "
                          f"(the trace gives {gives}; the GPS-timed sources give {', '.join(refs) or 'none'}): "
                          f"give --offset {name}=SECONDS (0 keeps its own clock)")
    pairs: list[PairResult] = []
    ests: list[Any] = []
    for q in shared:
        for ref in refs[q]:
            try:
                e = estimate_pair(ref, cans[q], max_lag_s)
            except DataError as exc:
                pairs.append(PairResult(name, ref.source, q, None, None, None, 0, str(exc)))
                continue
            ests.append(e)
            pairs.append(PairResult(name, ref.source, q, float(e.offset_s), float(e.sigma_s),
                                    float(e.correlation), int(e.n_samples)))
    if not ests:
        why = "; ".join(f"{p.quantity} vs {p.reference}: {p.error}" for p in pairs)
        raise DataError(f"{name}: no clock offset could be estimated ({why}); give --offset {name}=SECONDS")
    best = combine(ests)
    used = ", ".join(dict.fromkeys(p.quantity for p in pairs if p.offset_s is not None))
    return SourceOffset(name, float(best.offset_s), float(best.sigma_s), f"estimated ({used})", coarse_s,
                        tuple(pairs))


def offsets_from_pulses(edges_file_s: np.ndarray, coarse_s: float, path: Path) -> float:
    """The offset that puts time-pulse edges (on a trace's clock) on whole GPS seconds."""
    gps = np.asarray(edges_file_s, np.float64) + coarse_s
    frac = gps - np.rint(gps)
    if frac.size == 0:
        raise ConfigError(f"--pps {path}: no edge times in the file (expected one time in seconds per line)")
    off = -float(np.median(frac))
    spread = float(np.max(np.abs(frac + off))) if frac.size else 0.0
    if spread > 0.05:
        raise DataError(f"--pps {path}: the edges are not one whole second apart on the coarse GPS clock "
                        f"(scatter {spread * 1e3:.1f} ms): not a time-pulse log?")
    return off


def read_pulse_log(path: Path) -> np.ndarray:
    """One edge time [s] per line (blank lines and # comments skipped)."""
    vals = []
    for n, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        s = line.split("#", 1)[0].strip()
        if not s:
            continue
        try:
            vals.append(float(s.split()[0].strip(",;")))
        except ValueError:
            raise ConfigError(f"--pps {path}: line {n}: {s[:40]!r} is not a time in seconds") from None
    return np.asarray(vals, np.float64)
