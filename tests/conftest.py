"""Shared fixtures. Real files written by others live in ../shared/data (relative to the repo);
tests that need them skip cleanly when that folder is absent (docs/dev/testing.md lists them
and the sibling tests that check the same decoder paths on input they build themselves).

A test parametrized over real files takes them from the marker ``shared_files`` instead of
``parametrize``: the files (a fixed list, or a function of the data folder that discovers them)
when ../shared/data is there, one skipped case when it is not (the test cannot know the files
without the folder)::

    @pytest.mark.shared_files("name", ["a.asc", "b.blf"])
    @pytest.mark.shared_files("src", lambda data: sorted(data.glob("ubx/*/*.log")), ids=str)
"""

from __future__ import annotations

from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"
ABSENT = f"{SHARED_DATA} not present (real third-party files are not part of the project)"


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "shared_files(argnames, values, **parametrize_kwargs): parametrize over real files "
                   "of ../shared/data (values: a list, or a function of the data folder); one skipped "
                   "case when the folder is absent")


def pytest_generate_tests(metafunc):
    marker = metafunc.definition.get_closest_marker("shared_files")
    if marker is None:
        return
    argnames, values = marker.args
    if SHARED_DATA.is_dir():
        metafunc.parametrize(argnames, values(SHARED_DATA) if callable(values) else values, **marker.kwargs)
        return
    names = [a.strip() for a in argnames.split(",")] if isinstance(argnames, str) else list(argnames)
    metafunc.parametrize(argnames, [pytest.param(*[None] * len(names), marks=pytest.mark.skip(reason=ABSENT),
                                                 id="shared-data-absent")])


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(ABSENT)
    return SHARED_DATA


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT


# --------------------------------------------------------------------------------------------
# a logger's raw files built from a simulated drive (evade pack's input; tests/formats/test_pack.py)
# --------------------------------------------------------------------------------------------
PACK_SAMPLE = REPO_ROOT / "sample_logs" / "dlc_manual_1g.mcap"
PACK_OFFSETS_S = {"drive.blf": 0.137, "testrig.asc": -0.061}   # what the CAN traces' clocks are off by


def build_raw_files(drive: Path, out: Path, offsets_s: dict[str, float] = PACK_OFFSETS_S) -> dict[str, Path]:
    """The drive's raw data as a logger without pulses would leave it: a bare .ubx (the chunks
    concatenated), a bare .ncom, a BLF (python-can BLFWriter, buses imu and vehicle on channels
    1 and 2) and an ASC (ASCWriter, bus testrig) whose timestamps are the logger times mapped to
    Unix UTC (through the drive's own GPS clock) plus ``offsets_s``; the DBCs and profile.toml."""
    import can
    import numpy as np

    from evade.formats.can import parse_socketcan
    from evade.formats.drive import open_drive
    from evade.formats.mcap import DriveReader
    from evade.timesync import GPS_EPOCH_UNIX_S, WEEK_S, leap_seconds_at_gps

    out.mkdir(parents=True, exist_ok=True)
    reader = DriveReader(drive)
    payloads: dict[str, list[tuple[float, bytes]]] = {}
    for ch, t_ns, data in reader.iter_messages():
        payloads.setdefault(ch.topic, []).append((t_ns * 1e-9, data))
    files = {"ubx": out / "gnss.ubx", "ncom": out / "rt3003.ncom", "blf": out / "drive.blf",
             "asc": out / "testrig.asc", "profile": out / "car.toml"}
    files["ubx"].write_bytes(b"".join(d for _, d in payloads["/gnss/ubx"]))
    files["ncom"].write_bytes(b"".join(d for _, d in payloads["/oxts/ncom"]))
    for name, data in reader.attachments.items():
        if name.endswith(".dbc"):
            files[name] = out / name
            files[name].write_bytes(data)
    files["profile"].write_bytes(reader.attachments["profile.toml"])
    # the drive's logger clock -> GPS seconds (its pulses fixed that map: t_valid of each epoch)
    g = open_drive(drive, tables=("gnss",)).tables["gnss"]
    gps = g["week"].to_numpy(np.float64) * WEEK_S + g["itow"].to_numpy(np.float64)
    x0, y0 = float(g["t_valid"].iloc[0]), float(gps[0])
    slope, icpt = np.polyfit(g["t_valid"].to_numpy() - x0, gps - y0, 1)

    def unix_of(t_log: np.ndarray, offset_s: float) -> np.ndarray:
        gps_rel = icpt + slope * (t_log - x0)
        leap = leap_seconds_at_gps(y0 + gps_rel)
        return (y0 + GPS_EPOCH_UNIX_S - leap) + gps_rel + offset_s

    def write(writer, buses: dict[str, int], offset_s: float) -> None:
        frames = [(bus, parse_socketcan(payloads[f"/can/{bus}"])) for bus in buses]
        msgs = []
        for bus, f in frames:
            t = unix_of(f.t, offset_s)
            for i in range(len(f)):
                msgs.append(can.Message(timestamp=float(t[i]), arbitration_id=int(f.can_id[i]),
                                        is_extended_id=bool(f.is_extended[i]), data=f.payload(i),
                                        channel=buses[bus], is_fd=bool(f.is_fd[i])))
        for m in sorted(msgs, key=lambda m: m.timestamp):
            writer.on_message_received(m)
        writer.stop()

    write(can.BLFWriter(str(files["blf"])), {"imu": 0, "vehicle": 1}, offsets_s["drive.blf"])
    write(can.ASCWriter(str(files["asc"])), {"testrig": 0}, offsets_s["testrig.asc"])
    return files


@pytest.fixture(scope="session")
def raw_drive_files(tmp_path_factory) -> dict[str, Path]:
    """build_raw_files of sample_logs/dlc_manual_1g.mcap; also "drive" (the original) and the
    introduced clock offsets under "offsets" (file name -> s)."""
    files: dict = build_raw_files(PACK_SAMPLE, tmp_path_factory.mktemp("raw_drive"))
    return {**files, "drive": PACK_SAMPLE, "offsets": dict(PACK_OFFSETS_S)}
