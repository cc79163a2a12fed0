"""The top-level formats/, reports/ and cli/ folders install as evade.formats, evade.reports and
evade.cli, never as top-level packages of their own."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest


@pytest.fixture(scope="module")
def wheel(tmp_path_factory, repo_root) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", str(repo_root), "--no-deps", "--no-build-isolation",
                           "-q", "-w", str(out)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    (whl,) = out.glob("evade-*.whl")
    return whl


def test_wheel_has_no_top_level_formats_cli_reports(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/", 1)[0] for n in names if "/" in n}
    assert not tops & {"formats", "cli", "reports"}, tops
    for sub in ("formats", "cli", "reports", "nav", "control", "sim"):
        assert f"evade/{sub}/__init__.py" in names


def test_wheel_ships_defaults_and_dbcs(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    for section in ("vehicle", "tyre", "mounting", "signals", "nav", "vse", "mpc"):
        assert f"evade/defaults/{section}.toml" in names
