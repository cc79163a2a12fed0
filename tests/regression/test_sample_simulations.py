"""The simulator unchanged: the open-loop sample drives regenerate from their scenarios.

Byte for byte on a machine whose floating-point paths match the one that wrote them. numpy's
transcendental functions take CPU-specific SIMD paths (AVX-512 or AVX2), whose last bits differ,
so on another CPU the structural plant of ``track_lap`` gives a drive equal only to round-off
(truth 1e-15..1e-8 relative; one NCOM sample one quantisation step off). Then every table the
drive decodes to must equal the shipped one to round-off, with at most a few samples one
quantisation step apart, the truth attachment to 1e-6 of each column's scale, and every other
attachment byte for byte. The closed-loop sample drives do not regenerate to the shipped bytes
today (evasion_brake_20 differs from byte 242,496 on), so their replay baselines cover them instead."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from evade.cli.main import cli
from evade.formats.drive import open_drive

ROOT = Path(__file__).resolve().parents[2]
ROUND_OFF = 1e-12          # of a column's largest magnitude
STEP_SHARE = 1e-3          # of a column's samples that may be one quantisation step off
STEP_MAX = 1e-3            # of a column's largest magnitude: a quantisation step of a 16-bit field is ~3e-5


def _assert_tables_equal_to_round_off(name: str, table: str, shipped: pd.DataFrame, new: pd.DataFrame) -> None:
    assert list(shipped.columns) == list(new.columns) and len(shipped) == len(new), f"{name} {table}: shape"
    for c in shipped.columns:
        a, b = shipped[c].to_numpy(), new[c].to_numpy()
        if a.dtype.kind != "f":
            assert (a == b).all(), f"{name} {table}.{c}: non-float values differ"
            continue
        assert np.array_equal(np.isnan(a), np.isnan(b)), f"{name} {table}.{c}: NaNs at other rows"
        scale = max(float(np.nanmax(np.abs(a))) if np.isfinite(a).any() else 0.0, 1e-300)
        d = np.nan_to_num(np.abs(a - b)) / scale
        off = d > ROUND_OFF
        assert off.sum() <= max(1, STEP_SHARE * len(a)) and d.max(initial=0.0) <= STEP_MAX, (
            f"{name} {table}.{c}: {int(off.sum())} of {len(a)} samples beyond round-off, worst {d.max():.3g} of the scale")


@pytest.mark.parametrize("name", ["dlc_manual_1g", "sine_manual_1g", "accel_dlc", "track_lap"])
def test_sample_drive_regenerates(name, tmp_path):
    out = tmp_path / f"{name}.mcap"
    result = CliRunner().invoke(cli, ["simulate", str(ROOT / "sample_logs" / "scenarios" / f"{name}.toml"),
                                      "-o", str(out)], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    shipped_path = ROOT / "sample_logs" / f"{name}.mcap"
    if out.read_bytes() == shipped_path.read_bytes():
        return
    shipped, new = open_drive(shipped_path), open_drive(out)
    assert sorted(shipped.tables) == sorted(new.tables)
    for table in shipped.tables:
        _assert_tables_equal_to_round_off(name, table, shipped.tables[table], new.tables[table])
    assert (shipped.truth is None) == (new.truth is None)
    if shipped.truth is not None:
        assert list(shipped.truth.columns) == list(new.truth.columns)
        for c in shipped.truth.columns:
            a, b = shipped.truth[c].to_numpy(float), new.truth[c].to_numpy(float)
            scale = max(float(np.nanmax(np.abs(a))), 1e-300)
            np.testing.assert_allclose(b, a, rtol=0, atol=1e-6 * scale, err_msg=f"{name} truth.{c}")
    from mcap.reader import make_reader

    def attachments(path: Path) -> dict[str, bytes]:
        with path.open("rb") as f:
            return {a.name: a.data for a in make_reader(f).iter_attachments() if a.name != "truth.parquet"}

    assert attachments(shipped_path) == attachments(out)
