"""docs/cli.md is generated from the commands' --help (docs/gen_cli_docs.py): it must be current,
so the reference a user reads is the CLI they run."""

from __future__ import annotations

import importlib.util
import os


def test_cli_reference_is_current(repo_root, monkeypatch):
    monkeypatch.setenv("COLUMNS", "100")
    spec = importlib.util.spec_from_file_location("gen_cli_docs", repo_root / "docs" / "gen_cli_docs.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    text = mod.render()
    assert (repo_root / "docs" / "cli.md").read_text() == text, \
        "docs/cli.md is stale: run `python docs/gen_cli_docs.py`"
    for cmd in ("info", "import", "simulate", "replay", "report", "tune-covariances", "batch", "profile"):
        assert f"## `evade {cmd}`" in text
