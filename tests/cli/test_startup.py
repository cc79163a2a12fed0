"""Process start-up: `evade --help` and every command's --help load neither the numerical stack's
heavy parts (scipy, matplotlib, numba, pandas, pyarrow) nor compile anything; the command modules
are imported only to show their help. (With pandas, through evade.faults and evade.stages, a help
text took 0.5-0.75 s on the project's VM; without it 0.17-0.26 s.)"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

HEAVY = ("scipy", "matplotlib", "numba", "pandas", "pyarrow")
PROBE = """
import json, sys
from evade.cli.main import main
code = main({args!r})
print(json.dumps({{"code": code, "heavy": sorted({{m.split(".")[0] for m in sys.modules}} & {heavy!r})}}))
"""


def _probe(args: list[str]) -> dict:
    proc = subprocess.run([sys.executable, "-c", PROBE.format(args=args, heavy=set(HEAVY))],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.splitlines()[-1])


COMMANDS = ("info", "import", "pack", "profile", "simulate", "replay", "report", "tune-covariances",
            "identify-tyres", "batch", "export", "warmup")


def test_the_commands_are_all_probed():
    from evade.cli.main import cli

    assert tuple(cli.list_commands(None)) == COMMANDS


@pytest.mark.parametrize("args", [["--help"], ["--version"], ["warmup", "--where"],
                                  *([c, "--help"] for c in COMMANDS)])
def test_help_imports_no_scipy_matplotlib_numba_pandas(args):
    out = _probe(args)
    assert out["code"] == 0
    assert out["heavy"] == [], f"evade {' '.join(args)} imported {out['heavy']}"


def test_old_import_paths_of_cli_tune_still_resolve():
    from evade.cli import tune
    from evade.runner import evaluate_drive
    from evade.tuning import Objective

    assert tune.Objective is Objective and tune.evaluate_drive is evaluate_drive
    with pytest.raises(AttributeError):
        tune.no_such_name  # noqa: B018


REPLAY_PROBE = """
import json, sys
from evade.cli.main import main
codes = [main(["-q", "replay", {drive!r}, "-o", {out!r}, "--no-report"]) for _ in range(2)]   # the 2nd into a run dir
print(json.dumps({{"codes": codes, "modules": sorted(m for m in sys.modules if m.startswith(("scipy.", "matplotlib")))}}))
"""
# what the replay's import path left behind (issue 19: about 2.5 s of each warm replay's
# start-up on a quiet machine): scipy.signal (zero-phase Butterworth, now evade.lowpass), scipy.ndimage
# (the time-pulse screen's running median, now evade.lowpass), scipy.optimize (the slip-angle
# limit's root, now evade.roots; the tuner imports it when it tunes), scipy.stats (pulled in by
# scipy.signal), scipy.sparse (the clock map's spline, now solved densely with numpy: 0.2 s)
NOT_ON_THE_REPLAY_PATH = ("scipy.signal", "scipy.ndimage", "scipy.optimize", "scipy.stats", "scipy.interpolate",
                          "scipy.sparse")


def test_replay_imports_no_scipy_signal_ndimage_optimize(tmp_path):
    """And with --no-report no matplotlib, also when the run directory of an earlier run is
    cleared (its figure files are recognised by name, evade.reports.FIGURE_KEYS)."""
    from pathlib import Path

    drive = Path(__file__).resolve().parents[2] / "sample_logs" / "dlc_manual_1g.mcap"
    proc = subprocess.run([sys.executable, "-c", REPLAY_PROBE.format(drive=str(drive), out=str(tmp_path / "run"))],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout.splitlines()[-1])
    assert out["codes"] == [0, 0]
    loaded = [m for m in NOT_ON_THE_REPLAY_PATH + ("matplotlib",) if m in out["modules"]]
    assert loaded == [], f"evade replay imported {loaded}"
    assert "scipy.special" in out["modules"]          # the probe sees scipy at all (the chi-square gate)


REPORT_PROBE = """
import json, sys
from evade.cli.main import main
code = main(["-q", "replay", {drive!r}, "-o", {out!r}])
print(json.dumps({{"code": code, "modules": sorted(m for m in sys.modules if m.startswith("matplotlib"))}}))
"""


def test_the_report_draws_its_figures_without_pyplot(tmp_path):
    """The report's figures are matplotlib Figures of their own (reports.plots._figure): pyplot,
    with its figure registry and backend machinery, costs 0.1 s of each replay's start-up."""
    from pathlib import Path

    drive = Path(__file__).resolve().parents[2] / "sample_logs" / "dlc_manual_1g.mcap"
    proc = subprocess.run([sys.executable, "-c", REPORT_PROBE.format(drive=str(drive), out=str(tmp_path / "run"))],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout.splitlines()[-1])
    assert out["code"] == 0 and (tmp_path / "run" / "top_view.png").stat().st_size > 10_000
    assert "matplotlib.figure" in out["modules"] and "matplotlib.pyplot" not in out["modules"]
