from __future__ import annotations

import re

import pytest

from evade.errors import ProfileError
from evade.profile import SECTIONS, defaults, defaults_toml, key_docs, load_profile, parse_set
import tomllib


def test_defaults_parse_and_every_key_is_documented_with_a_unit():
    docs = key_docs()
    assert docs, "no keys parsed from the defaults"
    undocumented = [k for k, d in docs.items() if not k.startswith("signals.") and not d.doc]
    assert not undocumented, f"keys without a comment: {undocumented}"
    no_unit = [k for k, d in docs.items() if not k.startswith("signals.")
               and not (re.search(r"\[[^\]]+\]", d.doc) or d.choices or "one of" in d.doc)]
    assert not no_unit, f"keys whose comment names no [unit] or choices: {no_unit}"


def test_profile_init_text_round_trips_to_the_defaults():
    text = defaults_toml()
    for section in SECTIONS:
        assert defaults().overlay(tomllib.loads(text), "init")[section] == defaults()[section], section
    doc = tomllib.loads(text)
    assert {s for s in SECTIONS if defaults()[s]} <= set(doc)


def test_table_b1_values():
    p = defaults()
    assert p["vehicle"]["mass_kg"] == 2098.0
    assert p["vehicle"]["l_f_m"] + p["vehicle"]["l_r_m"] == pytest.approx(2.71)
    assert p["mounting"]["r_imu_antenna_b_m"] == [0.28, 0.19, -0.88]


def test_unknown_key_is_an_error_with_did_you_mean(tmp_path):
    f = tmp_path / "p.toml"
    f.write_text("[vehicle]\nmas_kg = 1500\n")
    with pytest.raises(ProfileError, match=r"p.toml: unknown key 'vehicle.mas_kg' \(did you mean 'mass_kg'\?\)"):
        load_profile([f])


def test_unknown_section_and_wrong_type(tmp_path):
    with pytest.raises(ProfileError, match="did you mean 'vehicle'"):
        defaults().overlay({"vehicel": {}}, "x.toml")
    with pytest.raises(ProfileError, match="'vehicle.mass_kg' = 'heavy' must be a number"):
        defaults().overlay({"vehicle": {"mass_kg": "heavy"}}, "x.toml")


def test_choices_are_enforced():
    with pytest.raises(ProfileError, match="must be one of maneuver, drive"):
        defaults().with_set(["replay.window=manoeuvre"])


def test_set_and_overlay_change_exactly_their_keys():
    base = defaults()
    p = base.with_set(["vehicle.mass_kg=1800", "tyre.mu=0.3"])
    assert p["vehicle"]["mass_kg"] == 1800.0 and p["tyre"]["mu"] == 0.3
    changed = {(s, k) for s in SECTIONS for k in base[s] if base[s][k] != p[s][k]}
    assert changed == {("vehicle", "mass_kg"), ("tyre", "mu")}
    assert p.hash() != base.hash()


def test_signal_mapping_validation():
    with pytest.raises(ProfileError, match="not a canonical signal"):
        defaults().overlay({"signals": {"wheel_speed_xx": {"bus": "a", "message": "b", "signal": "c", "unit": "km/h"}}}, "x")
    with pytest.raises(ProfileError, match="unit = 'kmh'"):
        defaults().overlay({"signals": {"wheel_speed_fl": {"bus": "a", "message": "b", "signal": "c", "unit": "kmh"}}}, "x")
    with pytest.raises(ProfileError, match="must be a table"):
        defaults().overlay({"signals": {"wheel_speed_fl": "Bremse_3"}}, "x")
    with pytest.raises(ProfileError, match="unknown key 'signals.wheel_speed_fl.scale'"):
        defaults().overlay({"signals": {"wheel_speed_fl": {"scale": 2.0}}}, "x")


def test_parse_set_values():
    assert parse_set("vse.adaptive=false") == {"vse": {"adaptive": False}}
    assert parse_set("nav.delay_mode=reprocess") == {"nav": {"delay_mode": "reprocess"}}
    with pytest.raises(ProfileError):
        parse_set("novalue")


def test_partial_signal_override_keeps_the_rest_of_the_entry():
    p = defaults().with_set(["signals.wheel_speed_fl.signal=Radgeschw__VR_4_1"])
    e = p["signals"]["wheel_speed_fl"]
    assert e["signal"] == "Radgeschw__VR_4_1" and e["message"] == "Bremse_3" and e["unit"] == "km/h"
