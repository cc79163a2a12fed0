"""Where evade keeps its compiled numba kernels, and the lines it prints while it compiles them.

This module imports neither numba nor numpy, so ``evade --help``, ``evade info --cache`` and the
CLI's set-up can use it without paying for them; :mod:`evade.jit` does the compiling.

The cache is a user cache directory (platformdirs-style: ``$EVADE_CACHE_DIR``, else
``$XDG_CACHE_HOME/evade`` or ``~/.cache/evade`` on Linux, ``~/Library/Caches/evade`` on macOS,
``%LOCALAPPDATA%\\evade\\Cache`` on Windows). Kernels live in ``numba/py<ver>-numba<ver>/<module>/
<source hash>/``: the hash covers the kernel's file and every file whose numba functions it
inlines, so one cache serves every installation, virtual environment and checkout of the same
sources (a reinstall, a second clone, CI restoring the directory) and two versions of a file never
evict each other. ``NUMBA_CACHE_DIR``, when set, keeps numba's own placement instead.

A wheel built by evade's build backend (``_build/evade_build.py``, ``pip install .``) ships the
kernels of a replay compiled at install, in ``evade/_kernels/`` below the installed package with
the same layout; :func:`seed_from_bundle` copies a kernel from there into the user cache when the
user cache does not have it (the package folder is only read).
"""

from __future__ import annotations

import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Callable

CACHE_ENV = "EVADE_CACHE_DIR"


def cache_root() -> Path:
    """evade's user cache directory (``$EVADE_CACHE_DIR`` first), not created here."""
    explicit = os.environ.get(CACHE_ENV)
    if explicit:
        return Path(explicit).expanduser()
    home = Path.home()
    if sys.platform == "win32":
        base = os.environ.get("LOCALAPPDATA") or str(home / "AppData" / "Local")
        return Path(base) / "evade" / "Cache"
    if sys.platform == "darwin":
        return home / "Library" / "Caches" / "evade"
    return Path(os.environ.get("XDG_CACHE_HOME") or home / ".cache") / "evade"


def _numba_version() -> str:
    try:
        return version("numba")
    except PackageNotFoundError:      # pragma: no cover - numba is a declared dependency
        return "unknown"


def kernel_cache_dir() -> Path:
    """The folder of this Python's and this numba's compiled kernels (machine code is valid for
    one Python minor version and one numba release; numba's index also checks the CPU)."""
    return cache_root() / "numba" / f"py{sys.version_info[0]}{sys.version_info[1]}-numba{_numba_version()}"


def numba_places_cache() -> bool:
    """True when the user set NUMBA_CACHE_DIR: numba's own placement is kept then."""
    return bool(os.environ.get("NUMBA_CACHE_DIR"))


def cache_location() -> str:
    """Where the kernels of this process are cached, in words for a help text or a log line."""
    if numba_places_cache():
        return f"{os.environ['NUMBA_CACHE_DIR']} (NUMBA_CACHE_DIR)"
    return str(kernel_cache_dir())


BUNDLE_DIR = "_kernels"      # below the installed evade package: kernels compiled when the wheel was built


def bundled_root() -> Path:
    """The folder of the kernels compiled into the installed wheel (may not exist: editable
    installs, ``EVADE_BUILD_KERNELS=0``), laid out as :func:`cache_root`."""
    return Path(__file__).resolve().parent / BUNDLE_DIR


def seed_from_bundle(folder: str | os.PathLike, filename_base: str, bundle: Path | None = None) -> bool:
    """Copy one kernel's compiled signatures (numba's index ``<filename_base>.nbi`` and its
    ``<filename_base>.<n>.nbc`` data files) from the wheel's bundle into the user cache
    ``folder`` (below :func:`cache_root`) when the user cache has no index of that kernel. The
    index is written last and atomically, so a process reading meanwhile sees all or nothing.
    Returns whether anything was copied; numba still checks versions, CPU and sources on load."""
    try:
        rel = Path(folder).relative_to(cache_root())
    except ValueError:           # not evade's cache folder (NUMBA_CACHE_DIR): nothing to seed
        return False
    src = (bundle if bundle is not None else bundled_root()) / rel
    index = f"{filename_base}.nbi"
    dst = Path(folder)
    if not (src / index).is_file() or (dst / index).exists():
        return False
    for data in src.glob(f"{filename_base}.*.nbc"):
        target = dst / data.name
        if not target.exists():
            shutil.copyfile(data, target)
    tmp = dst / f".{index}.{os.getpid()}.tmp"
    shutil.copyfile(src / index, tmp)
    os.replace(tmp, dst / index)
    return True


@dataclass(frozen=True)
class CacheUsage:
    """What the kernel cache holds: its folder, the number of compiled kernel signatures (data
    files) and their bytes, over every Python/numba version in the folder."""

    path: Path
    entries: int
    bytes: int


def cache_usage(root: Path | None = None) -> CacheUsage:
    """Count the compiled kernels under ``root`` (default: evade's numba cache folder)."""
    root = root if root is not None else cache_root() / "numba"
    entries = size = 0
    if root.is_dir():
        for p in root.rglob("*.nbc"):
            entries += 1
            try:
                size += p.stat().st_size
            except OSError:     # removed meanwhile by another process
                pass
    return CacheUsage(root, entries, size)


# ------------------------------------------------------------------------- lines while compiling
def group_of(module: str) -> str:
    """The kernel group a module's kernels are announced under: its package below evade
    (``evade.nav.eskf`` -> ``evade.nav``), or the module itself (``evade.geo``)."""
    parts = module.split(".")
    return ".".join(parts[:2]) if len(parts) > 2 else module


GROUP_WORDS = {
    "evade.nav": "navigation filter",
    "evade.vse": "vehicle state estimator",
    "evade.control": "planner/MPC",
    "evade.sim": "simulator",
    "evade.formats": "decoders",
}


@dataclass
class CompileReport:
    """Counts the top-level kernel compilations of a process and says, through ``say``, one line
    when a kernel group starts compiling (so a first run is never silent, on a terminal or not)
    and one summary at the end. Nested compilations (the functions a kernel calls) count towards
    the kernel that needs them."""

    say: Callable[[str], None]
    hint: bool = True                 # name `evade warmup` in the first line
    announced: set[str] = field(default_factory=set)
    kernels: int = 0
    seconds: float = 0.0
    _depth: int = 0
    _t0: float = 0.0

    def started(self, module: str, qualname: str) -> None:
        if self._depth == 0:
            self._t0 = time.perf_counter()
            group = group_of(module)
            if module.startswith("evade") and group not in self.announced:
                self.announced.add(group)
                words = f"{GROUP_WORDS[group]} kernels ({group})" if group in GROUP_WORDS else f"{group} kernels"
                first = "" if len(self.announced) > 1 else (
                    f" (once after an install or an edit; cached in {cache_location()}"
                    + ("; `evade warmup` does it ahead)" if self.hint else ")"))
                self.say(f"evade: compiling the {words}{first} ...")
        self._depth += 1

    def finished(self) -> None:
        self._depth = max(0, self._depth - 1)
        if self._depth == 0:
            self.kernels += 1
            self.seconds += time.perf_counter() - self._t0

    def summary(self) -> str | None:
        if not self.kernels:
            return None
        return (f"evade: compiled {self.kernels} kernel(s) in {self.seconds:.1f} s; "
                f"the next run loads them from {cache_location()}")


_REPORT: CompileReport | None = None


def report_compiles(say: Callable[[str], None] | None) -> CompileReport | None:
    """Have every top-level kernel compilation of this process announced through ``say`` (None:
    silence); returns the report whose :meth:`CompileReport.summary` the caller prints at the end."""
    global _REPORT
    _REPORT = CompileReport(say) if say is not None else None
    return _REPORT


def current_report() -> CompileReport | None:
    """The report :func:`report_compiles` installed, read by evade.jit's numba event listener."""
    return _REPORT
