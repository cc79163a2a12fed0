"""The 60-s GNSS outage scenarios (sample_logs/scenarios/outage60_*.toml, issue 16): what
benchmarks/eval_nav_outage.py writes, with the outage where its figures assume it and the manoeuvre
flag after it (so the error at the outage's end is a pure outage figure)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from evade.sim import load_scenario, simulate

ROOT = Path(__file__).resolve().parents[2]


def _benchmark():
    spec = importlib.util.spec_from_file_location("eval_nav_outage", ROOT / "benchmarks" / "eval_nav_outage.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("kind", ["straight", "curve"])
def test_the_scenario_file_is_what_the_benchmark_writes_and_the_flag_comes_after_the_outage(kind):
    bench = _benchmark()
    path = bench.scenario_path(kind)
    text = path.read_text(encoding="utf-8")
    assert text == bench.scenario(kind), f"{path}: regenerate with python benchmarks/eval_nav_outage.py --write-scenarios"
    scen = load_scenario(text, str(path))
    gnss = scen.sensors["gnss"]
    assert (gnss["outage_start_s"], gnss["outage_duration_s"]) == bench.OUTAGE
    assert scen.sensors["vehicle"]["wheel_radius_error_max"] == 0.015
    out = simulate(scen, sensors=False)
    assert out.info["trigger_t_sim"] > sum(bench.OUTAGE) + 1.0
    assert out.truth["maneuver_active"].any()
