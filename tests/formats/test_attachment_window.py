"""A large attachment (the simulator's truth.parquet) read in parts from the file
(DriveReader.open_attachment): the same bytes as the whole-record read, the CRC still checked,
and the drive's truth table the same as the one-shot read."""

from __future__ import annotations

import io

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from evade.errors import FormatError
from evade.formats import drive as drive_fmt
from evade.formats import mcap as mcap_fmt
from evade.runlog import RunLog


def _drive(path, truth: pd.DataFrame, names=("a.txt",), preserve_index=False):
    w = mcap_fmt.DriveWriter(path)
    ch = w.add_channel("/gnss/pps", "json", schema_name="evade.Pps")
    w.write(ch, 10**9, b"{}")
    for name in names:
        w.attach(name, name.encode() * 3)
    buf = io.BytesIO()
    pq.write_table(pa.Table.from_pandas(truth, preserve_index=preserve_index), buf, row_group_size=700)
    w.attach("truth.parquet", buf.getvalue())
    w.close()
    return path


def _truth(n=3000):
    rng = np.random.default_rng(1)
    return pd.DataFrame({"t": np.arange(n) * 0.01, **{f"c{k}": rng.normal(size=n) for k in range(6)},
                         "flag": rng.integers(0, 3, n).astype(np.int8)})


def test_the_window_reads_the_bytes_of_the_attachment(tmp_path):
    r = mcap_fmt.DriveReader(_drive(tmp_path / "d.mcap", _truth()))
    whole = r.read_attachment("truth.parquet")
    with r.open_attachment("truth.parquet") as f:
        assert f.read(10) == whole[:10]
        f.seek(-7, io.SEEK_END)
        assert f.read() == whole[-7:]
        f.seek(100)
        assert f.read(5000) == whole[100:5100] and f.tell() == 5100
        f.seek(0)
        assert f.read() == whole
    with r.open_attachment("a.txt") as f:
        assert f.read() == b"a.txta.txta.txt"
    with pytest.raises(KeyError):
        r.open_attachment("nothing")


@pytest.mark.parametrize("stored_index", [False, True])
def test_the_truth_table_equals_the_one_shot_read(tmp_path, stored_index):
    """Read column by column (or whole, when the file stores a pandas index)."""
    truth = _truth().set_index("t") if stored_index else _truth()
    r = mcap_fmt.DriveReader(_drive(tmp_path / "d.mcap", truth, preserve_index=stored_index))
    got, damaged = drive_fmt._truth(r, r.path, RunLog())
    assert damaged == []
    one_shot = pq.read_table(io.BytesIO(r.read_attachment("truth.parquet"))).to_pandas()
    pd.testing.assert_frame_equal(got, one_shot)
    pd.testing.assert_frame_equal(got, truth)


def test_a_crc_mismatch_is_found_without_reading_the_attachment_whole(tmp_path):
    path = _drive(tmp_path / "d.mcap", _truth())
    r = mcap_fmt.DriveReader(path)
    (info,) = [a for a in r.attachment_info if a.name == "truth.parquet"]
    raw = bytearray(path.read_bytes())
    raw[info.offset + 200] ^= 0xFF          # a byte inside the Parquet data
    path.write_bytes(bytes(raw))
    r = mcap_fmt.DriveReader(path)
    with pytest.raises(FormatError, match=r"truth.parquet at offset \d+ damaged \(crc mismatch\)"):
        r.open_attachment("truth.parquet")
    with pytest.raises(FormatError, match="crc mismatch"):
        r.read_attachment("truth.parquet")
    log = RunLog()
    got, damaged = drive_fmt._truth(r, r.path, log)
    assert got is None and damaged == [{"name": "truth.parquet", "offset": info.offset, "reason": "crc mismatch"}]
