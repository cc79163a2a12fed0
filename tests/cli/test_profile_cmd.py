"""`evade profile show --doc`: every key with its value, documentation and allowed range."""

from __future__ import annotations

import pytest


def test_profile_show_doc_lists_value_and_allowed_range(evade):
    import json
    r = evade("--json", "profile", "show", "--doc")
    assert r.code == 0, r.err
    doc = json.loads(r.out)
    assert doc["nav.gate_probability"]["range"] == "(0, 1]"
    assert doc["nav.gate_probability"]["value"] == pytest.approx(0.9999)
    assert doc["nav.maneuver_mode"]["choices"] == ["lwm", "dr", "nominal"]
    text = evade("profile", "show", "--doc").out
    assert "(allowed: (0, 1])" in text


def test_profile_show_only_is_an_overlay_of_those_tables(evade, tmp_path):
    import tomllib

    from evade.profile import load_profile
    r = evade("profile", "show", "--only", "vehicle,signals.steer_angle", "--set", "vehicle.mass_kg=1500")
    assert r.code == 0, r.err
    part = tomllib.loads(r.out)
    assert set(part) == {"vehicle", "signals"} and set(part["signals"]) == {"steer_angle"}
    assert part["vehicle"]["mass_kg"] == 1500.0
    f = tmp_path / "values.toml"
    f.write_text(r.out)
    assert load_profile([f])["vehicle"]["mass_kg"] == 1500.0     # loads back as an overlay
    bad = evade("profile", "show", "--only", "signals.steer_angel")
    assert bad.code == 2 and "did you mean 'signals.steer_angle'" in bad.err
