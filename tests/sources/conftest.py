"""Drives and tables built from the sample drives for the navigation-source and reference tests:
an external navigation table written from a drive's OxTS or truth (CSV, Parquet), and the drive
rewritten without its NCOM channel and with a second (RTK) UBX receiver encoded from the truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from evade.formats.drive import open_drive
from evade.formats.mcap import DriveReader, DriveWriter
from evade.formats.ubx import encode_nav_pvt
from evade.nav.external import shift_position
from evade.nav.maneuver import body_rate_from_euler, dcm_b_n_rows, move_velocity
from evade.profile import defaults

ROOT = Path(__file__).resolve().parents[2]
SAMPLE = ROOT / "sample_logs" / "dlc_manual_1g.mcap"
RTK_SIGMA_POS_M = 0.015
RTK_SIGMA_VEL_MPS = 0.01
RTK_RATE_DIVIDER = 10          # truth at 100 Hz -> NAV-PVT at 10 Hz
RTK_ARRIVAL_DELAY_S = 0.05


@pytest.fixture(scope="session")
def sample_drive():
    return open_drive(SAMPLE)


def external_table(ref: pd.DataFrame, time: str = "gps_time_s") -> pd.DataFrame:
    """An INS table in the documented external format (degrees, deg/s) from a canonical OxTS table."""
    out = pd.DataFrame({time: ref[time].to_numpy()}) if time in ref else pd.DataFrame()
    out["lat_deg"] = np.degrees(ref["lat"].to_numpy())
    out["lon_deg"] = np.degrees(ref["lon"].to_numpy())
    out["height_m"] = ref["height"].to_numpy()
    for c in ("vel_n", "vel_e", "vel_d", "f_x", "f_y", "f_z"):
        out[c] = ref[c].to_numpy()
    for c in ("roll", "pitch", "heading"):
        out[f"{c}_deg"] = np.degrees(ref[c].to_numpy())
    for c in ("w_x", "w_y", "w_z"):
        out[f"{c}_deg_s"] = np.degrees(ref[c].to_numpy())
    return out


def truth_at_point(truth: pd.DataFrame, r_imu_point_b, profile) -> pd.DataFrame:
    """The truth (at CG) moved to a point of the car: lat, lon, height, vel_n/e/d there."""
    t = truth["t"].to_numpy(float)
    roll, pitch, yaw = (truth[c].to_numpy(float) for c in ("roll", "pitch", "yaw"))
    r_bn = dcm_b_n_rows(roll, pitch, yaw)
    d_b = np.asarray(r_imu_point_b, float) - np.asarray(profile["mounting"]["r_imu_cg_b_m"], float)
    lat, lon, h = shift_position(truth["lat"].to_numpy(float), truth["lon"].to_numpy(float),
                                 truth["height"].to_numpy(float), r_bn @ d_b)
    vel = move_velocity(truth[["vel_n", "vel_e", "vel_d"]].to_numpy(float), r_bn,
                        body_rate_from_euler(t, roll, pitch, yaw), d_b)
    return pd.DataFrame({"t": t, "t_gps": truth["t_gps"].to_numpy(float), "lat": lat, "lon": lon, "height": h,
                         "vel_n": vel[:, 0], "vel_e": vel[:, 1], "vel_d": vel[:, 2]})


def rtk_nav_pvt(truth: pd.DataFrame, profile, seed: int = 1) -> tuple[np.ndarray, list[bytes]]:
    """(arrival times [s], NAV-PVT frames) of an RTK receiver at mounting.r_imu_gnss_reference_b_m,
    encoded from the truth with 1.5 cm / 1 cm/s white noise."""
    rng = np.random.default_rng(seed)
    p = truth_at_point(truth, profile["mounting"]["r_imu_gnss_reference_b_m"], profile).iloc[::RTK_RATE_DIVIDER]
    n = len(p)
    r_earth = 6.378e6
    raw = pd.DataFrame({
        "iTOW": p["t_gps"].to_numpy(),
        "lat": p["lat"].to_numpy() + rng.normal(0, RTK_SIGMA_POS_M, n) / r_earth,
        "lon": p["lon"].to_numpy() + rng.normal(0, RTK_SIGMA_POS_M, n) / (r_earth * np.cos(p["lat"].to_numpy())),
        "height": p["height"].to_numpy() + rng.normal(0, RTK_SIGMA_POS_M, n),
        "velN": p["vel_n"].to_numpy() + rng.normal(0, RTK_SIGMA_VEL_MPS, n),
        "velE": p["vel_e"].to_numpy() + rng.normal(0, RTK_SIGMA_VEL_MPS, n),
        "velD": p["vel_d"].to_numpy() + rng.normal(0, RTK_SIGMA_VEL_MPS, n),
        "fixType": np.full(n, 3), "numSV": np.full(n, 20), "gnssFixOK": np.ones(n, bool),
        "carrSoln": np.full(n, 2), "hAcc": np.full(n, 0.014), "vAcc": np.full(n, 0.02), "sAcc": np.full(n, 0.02),
        "headAcc": np.full(n, 0.01)})
    return p["t"].to_numpy() + RTK_ARRIVAL_DELAY_S, encode_nav_pvt(raw)


def rewrite_drive(src: Path, dst: Path, drop_topics=(), add: dict[str, tuple[np.ndarray, list[bytes]]] | None = None) -> Path:
    """``src`` copied to ``dst`` (channels, messages, attachments, metadata) without ``drop_topics``
    and with the UBX channels ``add`` ({topic: (times [s], payloads)})."""
    r = DriveReader(src)
    msgs = []
    with DriveWriter(dst) as w:
        ids = {}
        for ch in r.channels:
            if ch.topic in drop_topics:
                continue
            schema = r.schema(ch.id)
            ids[ch.id] = w.add_channel(ch.topic, ch.message_encoding, ch.schema_name, ch.schema_encoding,
                                       schema.data if schema is not None else b"")
        for ch, t_ns, data in r.iter_messages():
            if ch.id in ids:
                msgs.append((t_ns, ids[ch.id], data))
        for topic, (times, payloads) in (add or {}).items():
            cid = w.add_channel(topic, "ubx")
            msgs += [(int(round(t * 1e9)), cid, p) for t, p in zip(times, payloads)]
        for t_ns, cid, data in sorted(msgs, key=lambda m: m[0]):
            w.write(cid, t_ns, data)
        for name, data in r.attachments.items():
            w.attach(name, data)
        for name, meta in r.metadata.items():
            w.add_metadata(name, meta)
    return dst


@pytest.fixture(scope="session")
def rtk_drive(tmp_path_factory, sample_drive) -> Path:
    """The sample drive without /oxts/ncom, with a second UBX receiver on /gnss/ubx_reference."""
    profile = defaults()
    frames = rtk_nav_pvt(sample_drive.truth, profile)
    return rewrite_drive(SAMPLE, tmp_path_factory.mktemp("rtk") / "rtk.mcap", drop_topics=("/oxts/ncom",),
                         add={"/gnss/ubx_reference": frames})


@pytest.fixture(scope="session")
def to_external():
    """external_table as a fixture (the tests' modules do not import this conftest)."""
    return external_table


@pytest.fixture(scope="session")
def rewrite():
    return rewrite_drive
