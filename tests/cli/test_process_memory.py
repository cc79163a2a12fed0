"""The ``evade`` process's malloc settings (evade.cli.main.keep_freed_memory_in_this_process): freed
arrays are reused instead of being handed back to the kernel and faulted in again.

Each case runs in a fresh process: allocate 60 arrays of 2 MiB and touch them, free them, do it
again, and count the minor page faults of the second round (getrusage). With glibc's defaults the
arrays are mapped one by one (each is above the mmap threshold when it is allocated) and unmapped
when freed, so the second round faults every page in again; with the settings it reuses the heap.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys

import pytest

PROBE = """
import json, resource, sys
import numpy as np
from evade.cli.main import keep_freed_memory_in_this_process
took = keep_freed_memory_in_this_process() if sys.argv[1] == "1" else None
def round_():
    arrays = [np.ones(1 << 18) for _ in range(60)]          # 60 x 2 MiB, every page touched
    return sum(float(a[-1]) for a in arrays)
round_()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
round_()
print(json.dumps({"took": took, "faults": resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before}))
"""
PAGES = 60 * (2 << 20) // 4096          # the second round's pages: 30 720

glibc = pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc",
                           reason="mallopt settings are glibc's")


def _second_round(keep: bool) -> dict:
    proc = subprocess.run([sys.executable, "-c", PROBE, "1" if keep else "0"], capture_output=True, text=True,
                          env={**os.environ, "NUMPY_MADVISE_HUGEPAGE": "0"})
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.splitlines()[-1])


@glibc
def test_freed_arrays_are_reused_without_page_faults():
    kept = _second_round(keep=True)
    assert kept["took"] is True
    assert kept["faults"] < 0.1 * PAGES, kept


@glibc
def test_without_the_settings_the_same_arrays_fault_again():
    """The probe itself can tell: glibc's defaults fault most of the second round in again."""
    assert _second_round(keep=False)["faults"] > 0.5 * PAGES


def test_elsewhere_it_reports_that_it_did_nothing(monkeypatch):
    from evade.cli import main as cli_main

    monkeypatch.setattr(platform, "libc_ver", lambda *a, **k: ("musl", "1.2"))
    assert cli_main.keep_freed_memory_in_this_process() is False
