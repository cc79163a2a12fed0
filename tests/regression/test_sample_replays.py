"""Behaviour unchanged: the six sample drives replay to the numbers recorded before the
architecture change (tests/regression/baseline/, written by fingerprint.py from 61e4258), every
metric and every result column within a relative 1e-9. Keys that measure the machine are left
out with their reason (fingerprint.VOLATILE)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from evade.cli.main import cli

_spec = importlib.util.spec_from_file_location("regression_fingerprint", Path(__file__).with_name("fingerprint.py"))
fp = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fp)


@pytest.mark.parametrize("drive", fp.DRIVES)
def test_replay_matches_the_baseline(drive, tmp_path):
    base = json.loads((fp.BASELINE_DIR / f"{drive}.json").read_text())
    result = CliRunner().invoke(cli, fp.replay_args(drive, tmp_path / "run"), catch_exceptions=False)
    assert result.exit_code == 0, result.output
    diff = fp.differences(base, fp.fingerprint(tmp_path / "run"))
    assert not diff, f"{drive}: {len(diff)} numbers moved:\n" + "\n".join(diff[:40])


def test_differences_sees_a_moved_number():
    """The comparison itself: a change in the 10th digit passes, one in the 8th does not."""
    base = {"metrics": {"nav.pos_hor.rmse": 0.1, "nav.reference": "oxts"}, "events": [],
            "tables": {"nav": {"rows": 3, "columns": {"x": [3, 1.0, 2.0]}}}}
    same = json.loads(json.dumps(base))
    same["metrics"]["nav.pos_hor.rmse"] = 0.1 * (1 + 1e-11)
    assert fp.differences(base, same) == []
    moved = json.loads(json.dumps(base))
    moved["metrics"]["nav.pos_hor.rmse"] = 0.1 * (1 + 1e-8)
    moved["tables"]["nav"]["columns"]["x"][1] = 1.001
    assert len(fp.differences(base, moved)) == 2
