"""The top-level formats/, reports/ and cli/ folders install as evade.formats, evade.reports and
evade.cli, never as top-level packages of their own."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest


@pytest.fixture(scope="module")
def wheel(tmp_path_factory, repo_root) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", str(repo_root), "--no-deps", "--no-build-isolation",
                           "-q", "-w", str(out)], capture_output=True, text=True,
                          env={**os.environ, "EVADE_BUILD_KERNELS": "0"})     # no kernels: tests/test_build_backend.py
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
    assert "evade/defaults/named/thesis.toml" in names     # --profile thesis (evade.profile.named_profiles)


def test_wheel_ships_the_sample_drive_evade_warmup_replays(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    assert "evade/samples/dlc_manual_1g.mcap" in names
    assert not [n for n in names if n.startswith("evade/samples/") and n.endswith(".mcap")
                and not n.endswith("dlc_manual_1g.mcap")]          # the one drive, not all of sample_logs


def test_evade_package_path_is_its_own_folder(repo_root):
    """No import-time extension of evade.__path__: the subpackages resolve through the install
    (the build backend's source mapping), not through the checkout root."""
    import evade

    assert [Path(p).resolve() for p in evade.__path__] == [repo_root.resolve() / "evade"]


@pytest.mark.parametrize("where", ["checkout", "elsewhere"])
def test_cli_help_runs_from_the_installed_package(repo_root, tmp_path, where):
    """`python -m evade.cli --help` works from the repository root (evade itself then imports from
    the checkout) and from any other folder."""
    cwd = repo_root if where == "checkout" else tmp_path
    proc = subprocess.run([sys.executable, "-m", "evade.cli", "--help"], cwd=cwd, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "replay" in proc.stdout
    proc = subprocess.run([sys.executable, "-c", "import evade.formats, evade.reports, evade.cli, sys;"
                           "print(evade.formats.__file__)"], cwd=cwd, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert Path(proc.stdout.strip()).resolve().parent == repo_root.resolve() / "formats"


def test_ci_runs_the_readmes_test_command(repo_root):
    """.ci/run calls the README's test command, word for word."""
    readme = (repo_root / "README.md").read_text()
    test_cmd = [ln for ln in readme.splitlines() if "pytest" in ln and ln.startswith("python3 -m venv")]
    assert len(test_cmd) == 1, test_cmd
    ci = [ln for ln in (repo_root / ".ci" / "run").read_text().splitlines() if not ln.startswith("#")]
    assert test_cmd[0] in ci
