"""The run directory of a real replay (`evade replay` on the sample drives): every column of every
Parquet table carries unit, frame and description in its Arrow field metadata, as the `evade
import` tables do; docs/run-directory.md names every column."""

from __future__ import annotations

from pathlib import Path

import pytest

from evade.formats.parquet import read_column_meta, read_table_meta
from evade.formats.rundir import REFERENCE_COLUMNS, TABLE_COLUMNS

REPO = Path(__file__).resolve().parents[2]
DRIVES = ("dlc_manual_1g", "evasion_brake_20")


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    from evade.cli.main import main

    out = {}
    for name in DRIVES:
        drive = REPO / "sample_logs" / f"{name}.mcap"
        if not drive.exists():
            pytest.skip(f"{drive} not present")
        run = tmp_path_factory.mktemp("runs") / name
        assert main(["-q", "replay", str(drive), "-o", str(run)]) == 0
        out[name] = run
    return out


@pytest.mark.parametrize("name", DRIVES)
def test_every_column_of_every_run_table_has_unit_frame_description(runs, name):
    run = runs[name]
    files = sorted(run.glob("*.parquet"))
    names = {f.stem for f in files}
    assert {"nav", "vse", "control"} <= names
    assert {"reference_ref_m", "reference_correvit_cg"} <= names
    import pyarrow.parquet as pq

    for f in files:
        meta = read_column_meta(f)
        for col in pq.read_schema(f).names:
            assert col in meta, f"{f.name}: column {col} has no field metadata"
            m = meta[col]
            assert m.get("unit"), f"{f.name}: {col} has no unit"
            assert m.get("frame"), f"{f.name}: {col} has no frame"
            assert m.get("description"), f"{f.name}: {col} has no description"
        assert read_table_meta(f)["evade.table"]
    # the steering/braking controller's own columns are there and described
    if name == "evasion_brake_20":
        meta = read_column_meta(run / "control.parquet")
        assert meta["v_ref"]["unit"] == "m/s" and meta["accel_ref"]["unit"] == "m/s^2"
        assert meta["stop_logic"]["unit"] == "-"
    nav = read_column_meta(run / "nav.parquet")
    assert nav["yaw"]["unit"] == "rad" and "NED" not in nav["x_m"]["frame"] and "m" in nav["x_m"]["frame"]
    assert 'df["mode"]' in nav["mode"]["description"]


def test_smoothed_run_writes_nav_causal_with_metadata(tmp_path):
    from evade.cli.main import main
    from evade.formats.rundir import columns_meta

    drive = REPO / "sample_logs" / "dlc_manual_1g.mcap"
    if not drive.exists():
        pytest.skip(f"{drive} not present")
    run = tmp_path / "rts"
    assert main(["-q", "replay", str(drive), "-o", str(run), "--stages", "nav", "--no-report",
                 "--set", "nav.smoother=rts"]) == 0
    import pyarrow.parquet as pq

    meta = read_column_meta(run / "nav_causal.parquet")
    assert set(pq.read_schema(run / "nav_causal.parquet").names) <= set(meta)
    assert all(m.get("unit") for m in meta.values())
    assert columns_meta("nav_causal") is columns_meta("nav")
    assert columns_meta("unknown") == {}


def test_run_directory_doc_names_every_column():
    doc = (REPO / "docs" / "run-directory.md").read_text(encoding="utf-8")
    for table, cols in list(TABLE_COLUMNS.items()) + [(f"reference_{k}", v) for k, v in REFERENCE_COLUMNS.items()]:
        assert f"{table}.parquet" in doc, table
        for col in cols:
            assert f"`{col}`" in doc, f"docs/run-directory.md: {table}.{col} not described"
    for f in ("metrics.json", "run.log", "run.toml", "tables.json", "report.md", "report.html", "cache.json",
              "table_control.csv", "control_inputs.png", 'df["mode"]'):
        assert f in doc, f
