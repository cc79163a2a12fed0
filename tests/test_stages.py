"""The stage table: adding a stage is one entry in evade.stages.TABLE. A toy stage (the horizontal
speed of the navigation solution) is added to the table for this module only, and without
touching any other file it is run by the replay after the stage it needs, accepted by --stages,
written to the run directory under its file name with its column metadata, and its metric key is
a batch column that a gate can check. The table also reproduces what was written out by hand
before it existed (the stage names, file names, tune-covariances' stages)."""

from __future__ import annotations

import json

import click
import numpy as np
import pandas as pd
import pytest

from evade import stages
from evade.schema import Col

SPEED_MAX = 100.0   # m/s: the toy metric's gate (a car's horizontal speed is well below it)


def _run_toy(x: stages.StageInput) -> dict[str, pd.DataFrame]:
    nav = x.inputs["nav"]   # the stage it needs has run before it
    return {"toy": pd.DataFrame({"t": nav["t"].to_numpy(float),
                                 "speed": np.hypot(nav["vel_n"].to_numpy(float), nav["vel_e"].to_numpy(float))})}


def _toy_metrics(table: pd.DataFrame, result) -> dict:
    return {"speed_max": float(np.nanmax(table["speed"].to_numpy(float)))}


TOY = stages.Stage("toy", ("nav",), _run_toy, "toy", without_needs="no navigation solution",
                   metric_keys=(r"toy\.speed_max",), metrics=_toy_metrics,
                   columns={"t": Col("s", "logger clock", "time"), "speed": Col("m/s", "n (NED)", "horizontal speed")})


@pytest.fixture(scope="module")
def toy_table():
    # the commands' --stages defaults are made from the table when their modules are imported:
    # import them before the toy is added, or a later module's replay would default to it
    import importlib

    for name in ("replay", "batch", "tune"):
        importlib.import_module(f"evade.cli.{name}")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(stages, "TABLE", stages.TABLE + (TOY,))
        yield


@pytest.fixture(scope="module")
def drive(repo_root):
    path = repo_root / "sample_logs" / "dlc_manual_1g.mcap"
    if not path.exists():
        pytest.skip("sample drive not generated")
    return path


def test_the_table_holds_what_was_written_out_by_hand_before():
    from evade import pipeline
    from evade.cli import jobs, tune
    from evade.formats import rundir

    assert stages.names() == pipeline.STAGES == jobs.STAGES == ("nav", "vse", "control")
    assert rundir.STAGE_FILES == ("nav", "vse", "control") and rundir.OPTIONAL_FILES == {"nav_causal": "nav"}
    assert tune.STAGE_OF == {"nav": ("nav",), "vse": ("nav", "vse"), "disturbance": ("nav", "vse", "control")}
    assert stages.with_needs(("control",)) == ("nav", "vse", "control")
    assert stages.stage_of_metric("stages.vse.seconds") == "vse" and stages.stage_of_metric("control.dy.max") == "control"


def test_stages_option_accepts_the_new_stage_and_suggests_it(toy_table):
    from evade.cli.jobs import parse_stages

    assert parse_stages("nav,toy") == ("nav", "toy")
    with pytest.raises(click.BadParameter, match=r"unknown stage 'toi' \(did you mean 'toy'\?\); "
                                                 r"expected some of nav, vse, control, toy"):
        parse_stages("toi")


def test_the_commands_name_the_new_stage_in_their_usage_error(toy_table, drive, tmp_path, capsys):
    from evade.cli.main import main

    for cmd in (["replay", str(drive), "-o", str(tmp_path / "r")], ["batch", str(drive), "-o", str(tmp_path / "b")]):
        assert main([*cmd, "--stages", "nav,toi"]) == 2
        err = capsys.readouterr().err
        assert "unknown stage 'toi' (did you mean 'toy'?); expected some of nav, vse, control, toy" in err
    assert not (tmp_path / "r").exists() and not (tmp_path / "b").exists()


def test_new_stage_runs_after_its_need_is_written_and_is_a_gated_batch_column(toy_table, drive, tmp_path):
    from evade import runner
    from evade.formats.parquet import read_column_meta, read_table
    from evade.formats.rundir import read_run

    gates = tmp_path / "gates.toml"
    gates.write_text(f'gates = ["toy.speed_max <= {SPEED_MAX}"]\n')
    res = runner.batch([drive], tmp_path / "out", stages=("toy",), gates=gates, junit=tmp_path / "junit.xml")
    assert res.exit_status == 0, res.rows
    (row,) = res.rows
    run_dir = tmp_path / "out" / "runs" / drive.stem
    metrics = json.loads((run_dir / "metrics.json").read_text())
    # only toy was asked for: nav ran first because toy needs it, then toy; vse and control did not
    assert list(metrics["stages"]) == ["nav", "toy"]
    assert (run_dir / "nav.parquet").exists() and not (run_dir / "vse.parquet").exists()
    toy = read_table(run_dir / "toy.parquet")
    nav = read_table(run_dir / "nav.parquet")
    assert len(toy) == len(nav)
    assert np.allclose(toy["speed"], np.hypot(nav["vel_n"], nav["vel_e"]), equal_nan=True)
    assert read_column_meta(run_dir / "toy.parquet")["speed"]["unit"] == "m/s"
    assert "toy" in read_run(run_dir).tables
    # the metric is a column of the batch, checked by the gate
    speed_max = metrics["toy"]["speed_max"]
    assert 5.0 < speed_max < SPEED_MAX
    assert row["metrics"]["toy.speed_max"] == pytest.approx(speed_max)
    assert row["metrics"]["stages.toy.seconds"] > 0
    summary = read_table(tmp_path / "out" / "summary.parquet")
    assert summary["toy.speed_max"].iloc[0] == pytest.approx(speed_max)
    assert [g.name for g in res.gate_results[row["run"]]] == [f"toy.speed_max <= {SPEED_MAX:g}"]


def test_a_stage_whose_need_did_not_run_says_why(toy_table, drive):
    from evade import pipeline
    from evade.formats.drive import open_drive
    from evade.runlog import RunLog

    d = open_drive(drive)
    tables = {k: v for k, v in d.tables.items() if k != "gnss"}   # no navigation without GNSS
    res = pipeline.replay(tables, d.truth, d.profile, RunLog(), stages=("toy",))
    assert res.missing == {"nav": "the drive has no gnss table", "toy": "no navigation solution"}
    assert res.get("toy") is None and "toy" not in res.tables()
