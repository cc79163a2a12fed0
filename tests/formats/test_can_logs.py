"""read_can_log on real candump/ASC/BLF/TRC files, checked against python-can's own reader and
the frame counts of shared/data/MANIFEST.md."""

from __future__ import annotations

import can as pycan
import numpy as np
import pytest

from evade.errors import FormatError
from evade.formats import can

PYTHON_CAN_FILES = {
    # file: (frames, error frames, FD frames, extended ids) from MANIFEST.md
    "issue_1256.asc": (1457, 0, 0, 0),
    "issue_1299.asc": (4, 0, 0, 0),
    "issue_1905.blf": (22, 0, 22, 0),
    "logfile.asc": (20, 4, 3, 9),
    "logfile_errorframes.asc": (12, 3, 0, 6),
    "single_frame.asc": (1, 0, 0, 1),
    "test_CanErrorFrameExt.blf": (2, 2, 0, 0),
    "test_CanErrorFrames.asc": (4, 4, 0, 0),
    "test_CanFdMessage.asc": (3, 0, 3, 1),
    "test_CanFdMessage.blf": (2, 0, 2, 0),
    "test_CanFdMessage64.asc": (2, 0, 2, 1),
    "test_CanFdMessage64.blf": (2, 0, 2, 0),
    "test_CanFdRemoteMessage.asc": (1, 0, 1, 1),
    "test_CanMessage.asc": (2, 0, 0, 0),
    "test_CanMessage.asc.gz": (2, 0, 0, 0),
    "test_CanMessage.blf": (2, 0, 0, 0),
    "test_CanMessage.trc": (2, 0, 0, 0),
    "test_CanMessage2.blf": (2, 0, 0, 0),
    "test_CanMessage_V1_0_BUS1.trc": (11, 0, 0, 7),
    "test_CanMessage_V1_1.trc": (11, 0, 0, 7),
    "test_CanMessage_V1_3.trc": (11, 0, 0, 7),
    "test_CanMessage_V2_0_BUS1.trc": (11, 0, 0, 7),
    "test_CanMessage_V2_1.trc": (11, 0, 0, 7),
    "test_CanRemoteMessage.asc": (None, 0, 0, None),
}


@pytest.mark.shared_files("name", sorted(PYTHON_CAN_FILES))
def test_python_can_test_files(shared_data, name, frames_equal):
    path = shared_data / "can/python-can" / name
    frames = can.read_can_log(path)
    frames_equal(frames, list(pycan.LogReader(path)))
    n, n_err, n_fd, n_ext = PYTHON_CAN_FILES[name]
    if n is not None:
        assert len(frames) == n
        assert int(frames.is_error.sum()) == n_err
        assert int((frames.is_fd & ~frames.is_error).sum()) == n_fd   # MANIFEST counts data frames
    if n_ext is not None and n_err == 0:
        assert int(frames.is_extended.sum()) == n_ext


def test_savvycan_candump(shared_data, frames_equal):
    path = shared_data / "can/savvycan/candump.log"
    frames = can.read_can_log(path)
    frames_equal(frames, list(pycan.LogReader(path)))
    assert len(frames) == 12974 and len(np.unique(frames.can_id)) == 180
    assert not frames.is_fd.any() and not frames.is_extended.any() and not frames.is_error.any()
    assert frames.t.max() - frames.t.min() == 8.0
    # the socketcan round trip of a real capture is lossless
    back = can.parse_socketcan(can.to_socketcan(frames))
    order = np.argsort(frames.t, kind="stable")
    for col in ("t", "can_id", "is_extended", "is_fd", "dlc", "data"):
        np.testing.assert_array_equal(getattr(back, col), getattr(frames, col)[order])


def test_unreadable_logs_are_one_line_format_errors(tmp_path):
    cases = {
        "garbage.blf": bytes(range(256)) * 2,
        "garbage.trc": b"this is not a trc file\nfoo bar baz\n",
        "garbage.log": b"(12.0) can0 12G#zz\n",
    }
    for name, content in cases.items():
        path = tmp_path / name
        path.write_bytes(content)
        with pytest.raises(FormatError) as info:
            can.read_can_log(path)
        assert name in str(info.value) and "\n" not in str(info.value)
    with pytest.raises(FormatError, match="not found"):
        can.read_can_log(tmp_path / "missing.asc")
    with pytest.raises(FormatError, match="unsupported CAN log type '.mf4'"):
        can.read_can_log(tmp_path / "x.mf4")
