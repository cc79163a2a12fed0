from __future__ import annotations

import math
import tomllib

import pytest

from evade.profile import defaults
from evade.tuning import Param, optimise, overlay_toml


def test_nelder_mead_finds_the_optimum_of_a_log_space_bowl():
    # optimum at sigma_a = 0.03, sigma_b = 2.0, searched from 10x off
    target = {"a": 0.03, "b": 2.0}

    def f(v):
        return sum((math.log10(v[k]) - math.log10(target[k])) ** 2 for k in target)

    params = [Param("a", 1e-4, 10.0, 0.3), Param("b", 1e-2, 100.0, 20.0)]
    res = optimise(f, params, max_evals=200)
    assert res.method == "nelder-mead"
    assert res.best.values["a"] == pytest.approx(0.03, rel=0.02)
    assert res.best.values["b"] == pytest.approx(2.0, rel=0.02)


def test_differential_evolution_on_many_parameters_is_seeded():
    def f(v):
        return sum((math.log10(x) - 0.5) ** 2 for x in v.values())

    params = [Param(f"p{i}", 0.1, 100.0, 1.0) for i in range(7)]
    r1 = optimise(f, params, max_evals=600, seed=3)
    r2 = optimise(f, params, max_evals=600, seed=3)
    assert r1.method == "differential-evolution"
    assert r1.best.objective == r2.best.objective
    assert r1.best.objective < f({p.key: p.start for p in params})


def test_memo_replays_a_resumed_trace_without_calling_the_objective():
    calls = []

    def f(v):
        calls.append(v)
        return (v["a"] - 1.0) ** 2

    params = [Param("a", 0.01, 10.0, 5.0)]
    first = optimise(f, params, max_evals=40)
    memo = {tuple(round(x, 12) for x in e.values.values()): e.objective for e in first.trace}
    calls.clear()
    again = optimise(f, params, max_evals=40, memo=memo)
    assert calls == []
    assert again.best.objective == first.best.objective


def test_bounds_must_contain_the_start():
    with pytest.raises(ValueError, match="must contain the start"):
        optimise(lambda v: 0.0, [Param("a", 1.0, 2.0, 5.0)])


def test_overlay_applied_on_a_profile_changes_exactly_its_keys():
    text = overlay_toml({"vehicle.mass_kg": 1900.0, "tyre.mu": 0.8}, {"tyre.mu": "tuned over 3 drives"})
    assert "# tuned over 3 drives" in text
    base = defaults()
    tuned = base.overlay(tomllib.loads(text), "overlay.toml")
    changed = {(s, k) for s in base.data for k in base[s] if base[s][k] != tuned[s][k]}
    assert changed == {("vehicle", "mass_kg"), ("tyre", "mu")}
