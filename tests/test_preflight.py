"""The car-specific profile keys (evade.profile.REQUIRED_KEYS): NaN means "required but unset"
and validates for exactly these keys; the stage table names which stage reads which; the replay's
preflight (evade.pipeline.preflight) names every unset key the requested stages need, one line
each, before any stage runs."""

from __future__ import annotations

import math
import tomllib

import pandas as pd
import pytest

from evade import pipeline
from evade import stages as stage_table
from evade.errors import ProfileError
from evade.profile import REQUIRED_KEYS, default_data, defaults, is_unset, key_docs, load_toml_text, required_doc
from evade.runlog import RunLog

TABLES = {"imu": pd.DataFrame(), "gnss": pd.DataFrame(), "vehicle": pd.DataFrame(), "reference": pd.DataFrame(),
          "correvit": pd.DataFrame()}


def _unset(*keys: str):
    """The defaults with ``keys`` set to NaN through a TOML overlay, as a skeleton writes them."""
    data = default_data()
    lines: dict[str, list[str]] = {}
    for key in keys:
        *table, name = key.split(".")
        node = data
        for part in key.split("."):
            node = node[part]
        value = "[nan, nan, nan]" if isinstance(node, list) else "nan"
        lines.setdefault(".".join(table), []).append(f"{name} = {value}")
    text = "\n".join(f"[{t}]\n" + "\n".join(v) for t, v in lines.items())
    return defaults().overlay(load_toml_text(text, "car.toml"), "car.toml")


def test_toml_nan_loads_and_validates_for_required_keys_only():
    assert math.isnan(tomllib.loads("x = nan")["x"])
    prof = _unset("vehicle.mass_kg", "mounting.r_imu_antenna_b_m", "signals.steer_angle.factor")
    assert is_unset(prof.get("vehicle.mass_kg")) and is_unset(prof.get("mounting.r_imu_antenna_b_m"))
    assert prof.origins["vehicle.mass_kg"] == "car.toml"
    # a key that is not car-specific keeps refusing NaN (its range rule)
    with pytest.raises(ProfileError, match=r"nav.sigma_acc_noise.*out of range"):
        defaults().overlay({"nav": {"sigma_acc_noise": math.nan}}, "car.toml")
    with pytest.raises(ProfileError, match=r"vehicle.gravity_mps2.*out of range"):
        defaults().overlay({"vehicle": {"gravity_mps2": math.nan}}, "car.toml")
    # a set value still has to lie in its range
    with pytest.raises(ProfileError, match=r"vehicle.mass_kg.*out of range"):
        defaults().overlay({"vehicle": {"mass_kg": -5.0}}, "car.toml")


def test_is_unset():
    assert is_unset(math.nan) and is_unset([1.0, math.nan, 0.0])
    assert not is_unset(1.0) and not is_unset([1.0, 2.0]) and not is_unset("x") and not is_unset([])


def test_every_required_key_is_read_by_a_stage_and_documented():
    read = {k for s in stage_table.all_stages() for k in (*s.requires, *(k for v in s.requires_with.values() for k in v))}
    assert read == set(REQUIRED_KEYS)
    docs = key_docs()
    for key, req in REQUIRED_KEYS.items():
        assert req.measure
        assert key in docs or req.what, key          # what it is, with its unit
        assert "[" in required_doc(key), key         # the unit in brackets


def test_stage_required_keys_follow_the_drive_tables():
    nav, vse = stage_table.get("nav"), stage_table.get("vse")
    assert nav.required_keys({"imu", "gnss"}) == ("mounting.r_imu_antenna_b_m", "mounting.r_imu_cg_b_m")
    assert "mounting.r_imu_oxts_b_m" in nav.required_keys({"imu", "gnss", "reference"})
    assert "mounting.r_imu_correvit_b_m" in nav.required_keys({"imu", "gnss", "correvit"})
    assert vse.required_keys({"imu", "gnss"}) == ()       # skipped without a vehicle table
    assert "vehicle.mass_kg" in vse.required_keys({"vehicle": None})


def test_missing_values_for_the_requested_stages_and_their_needs():
    prof = _unset("vehicle.mass_kg", "vehicle.steer_time_constant_s", "mounting.r_imu_antenna_b_m")
    by_stage = {st: [m.key for m in pipeline.missing_values(TABLES, prof, st)]
                for st in (("nav",), ("vse",), ("control",), None)}
    assert by_stage[("nav",)] == ["mounting.r_imu_antenna_b_m"]
    assert by_stage[("vse",)] == ["mounting.r_imu_antenna_b_m", "vehicle.mass_kg"]   # vse needs nav
    assert by_stage[("control",)] == by_stage[None] == ["mounting.r_imu_antenna_b_m", "vehicle.mass_kg",
                                                        "vehicle.steer_time_constant_s"]
    mass = next(m for m in pipeline.missing_values(TABLES, prof) if m.key == "vehicle.mass_kg")
    assert mass.stages == ("vse", "control") and mass.source == "car.toml"
    assert mass.line() == ("profile key vehicle.mass_kg is not set (REQUIRED: Vehicle mass, full tank and 2 persons "
                           "(Table B.1) [kg]; read by stages vse, control); set it in car.toml or with "
                           "--set vehicle.mass_kg=...")
    assert pipeline.missing_values(TABLES, defaults()) == []


def test_preflight_names_every_key_one_line_each_before_any_stage():
    prof = _unset("vehicle.mass_kg", "tyre.cornering_stiffness_front_npr", "mounting.r_imu_cg_b_m")
    log = RunLog()
    with pytest.raises(ProfileError) as exc:
        pipeline.replay(TABLES, None, prof, log)       # empty tables: a stage that ran would fail otherwise
    lines = str(exc.value).splitlines()
    assert len(lines) == 3
    assert [ln.split()[2] for ln in lines] == ["mounting.r_imu_cg_b_m", "vehicle.mass_kg",
                                               "tyre.cornering_stiffness_front_npr"]
    assert all("is not set (REQUIRED: " in ln and "--set " in ln for ln in lines)
    assert "--set mounting.r_imu_cg_b_m=[x,y,z]" in lines[0]
    assert log.events == []


def test_preflight_passes_a_stage_that_does_not_read_the_key():
    prof = _unset("vehicle.mass_kg")
    pipeline.preflight(TABLES, prof, ("nav",))
    with pytest.raises(ProfileError, match="vehicle.mass_kg"):
        pipeline.preflight(TABLES, prof, ("vse",))
    pipeline.preflight({"imu": None, "gnss": None}, prof, ("vse",))  # no vehicle table: vse would be skipped


def test_user_guide_lists_every_required_key(repo_root):
    text = (repo_root / "docs" / "user-guide.md").read_text(encoding="utf-8")
    section = text[text.index("`evade profile init --from`"):text.index("## 4. Replay")]
    for key in REQUIRED_KEYS:
        assert f"`{key}`" in section, key
