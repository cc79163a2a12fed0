"""Machine-readable output is strict JSON: NaN/inf (an unknown figure, e.g. a drift from one pulse
or a metric of an empty window) become null, numpy values plain numbers; strict parsers (jq,
JavaScript, Go) reject the NaN that json.dumps writes by default."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from evade.cli.common import Ctx, emit
from evade.formats.rundir import json_safe, write_json

DATA = {"a": float("nan"), "b": [1.0, np.float64("inf"), np.float32(2.5)], "c": {"d": np.int64(3), "e": np.nan},
        "f": np.array([1.0, np.nan]), "g": np.bool_(True), "h": "text", "i": None, "j": (np.float64(-np.inf),)}
WANT = {"a": None, "b": [1.0, None, 2.5], "c": {"d": 3, "e": None}, "f": [1.0, None], "g": True, "h": "text",
        "i": None, "j": [None]}


def _strict(text: str):
    def reject(c):
        raise ValueError(f"non-standard JSON constant {c}")
    return json.loads(text, parse_constant=reject)


def test_json_safe():
    assert json_safe(DATA) == WANT
    assert json_safe({"x": 1.5, "y": [2]}) == {"x": 1.5, "y": [2]}
    assert math.isnan(DATA["a"])                              # the input is not modified


def test_emit_writes_strict_json(capsys):
    emit(Ctx(json=True), DATA, "text form")
    assert _strict(capsys.readouterr().out) == WANT
    emit(Ctx(json=False), DATA, "text form")
    assert capsys.readouterr().out == "text form\n"


def test_run_directory_json_is_strict(tmp_path):
    write_json(tmp_path / "metrics.json", DATA)
    assert _strict((tmp_path / "metrics.json").read_text(encoding="utf-8")) == WANT


@pytest.mark.parametrize("args", [("--json", "info"), ("--json", "import")])
def test_cli_json_is_strict_on_the_tiny_drive(tiny_drive, evade, tmp_path, args):
    extra = ("-o", tmp_path / "o") if args[1] == "import" else ()
    r = evade(*args, tiny_drive.path, *extra)
    assert r.code == 0, r.err
    _strict(r.out)
