"""evade's build backend: setuptools' own, plus the numba kernels a replay and a simulation need
compiled into the wheel (issue #19: a first ``evade replay`` after ``pip install .`` in seconds,
not minutes).

``build_wheel`` (``pip install .``, ``pip wheel .``, ``python -m build``) builds the wheel with
setuptools, unpacks it into a temporary folder, runs ``evade warmup -j 2`` from there (the
sample drive and two simulated seconds, two processes) with a temporary ``EVADE_CACHE_DIR``, and adds the compiled kernels
to the wheel as ``evade/_kernels/numba/py<ver>-numba<ver>/...``. At run time
:mod:`evade.jitcache` copies a kernel from there into the user's cache the first time the user's
cache misses it (the installed package stays read-only); numba's index still checks the Python
and numba versions and the CPU, so a wheel moved to another machine compiles as before.

For that the build environment needs evade's run-time dependencies as well
(``get_requires_for_build_wheel`` names them; pip installs them from its cache). Editable
installs (``pip install -e``: ``build_editable``) and sdists compile nothing.

``EVADE_BUILD_KERNELS=0`` (or ``false``, ``no``, ``off``) builds a plain wheel without kernels,
as setuptools alone would: no extra build dependencies, no compiling. A failure of the warm-up
never fails the build: the wheel is then shipped without kernels, and the reason printed.
"""

from __future__ import annotations

import base64
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path

from setuptools import build_meta as _setuptools
from setuptools.build_meta import *  # noqa: F401,F403  (every hook not overridden below)

OPT_OUT = "EVADE_BUILD_KERNELS"
BUNDLE = "evade/_kernels"            # inside the wheel; evade.jitcache.BUNDLE_DIR below the package

WARMUP = "from evade.runner import warmup; r = warmup(jobs=2); print(r.compiled, r.loaded, round(r.seconds, 1))"


def _wanted() -> bool:
    return os.environ.get(OPT_OUT, "1").strip().lower() not in ("0", "false", "no", "off")


def _runtime_requirements() -> list[str]:
    try:
        import tomllib
    except ModuleNotFoundError:       # Python < 3.11: evade needs 3.11, setuptools builds the error
        return []
    with open("pyproject.toml", "rb") as f:
        return list(tomllib.load(f)["project"]["dependencies"])


def get_requires_for_build_wheel(config_settings=None):
    base = _setuptools.get_requires_for_build_wheel(config_settings)
    return base + _runtime_requirements() if _wanted() else base


def _say(msg: str) -> None:
    print(f"evade build: {msg}", file=sys.stderr, flush=True)


def _record_line(name: str, data: bytes) -> str:
    digest = base64.urlsafe_b64encode(hashlib.sha256(data).digest()).rstrip(b"=").decode()
    return f"{name},sha256={digest},{len(data)}"


def _add_to_wheel(wheel: Path, root: Path, prefix: str) -> int:
    """Rewrite ``wheel`` with every file below ``root`` added below ``prefix``, RECORD updated."""
    files = sorted(p for p in root.rglob("*") if p.is_file())
    tmp = wheel.with_suffix(".tmp")
    with zipfile.ZipFile(wheel) as src, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as dst:
        record_name = next(n for n in src.namelist() if n.endswith(".dist-info/RECORD"))
        record = src.read(record_name).decode().splitlines()
        record = [ln for ln in record if ln and not ln.startswith(record_name + ",")]
        for info in src.infolist():
            if info.filename != record_name:
                dst.writestr(info, src.read(info))
        for p in files:
            name = f"{prefix}/{p.relative_to(root).as_posix()}"
            data = p.read_bytes()
            dst.writestr(name, data)
            record.append(_record_line(name, data))
        record.append(f"{record_name},,")
        dst.writestr(record_name, "\n".join(record) + "\n")
    os.replace(tmp, wheel)
    return len(files)


def _compile_kernels(wheel: Path) -> None:
    with tempfile.TemporaryDirectory(prefix="evade-kernels-") as tmpdir:
        site, cache = Path(tmpdir) / "site", Path(tmpdir) / "cache"
        with zipfile.ZipFile(wheel) as zf:
            zf.extractall(site)
        env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "NUMBA_DISABLE_JIT")}
        env["EVADE_CACHE_DIR"] = str(cache)
        env["PYTHONPATH"] = os.pathsep.join([str(site)] + [p for p in sys.path if p])
        _say(f"compiling the numba kernels of a replay and a simulation into the wheel (2 processes; {OPT_OUT}=0 skips it) ...")
        t0 = time.time()
        proc = subprocess.run([sys.executable, "-c", WARMUP], cwd=tmpdir, env=env, capture_output=True, text=True)
        if not (cache / "numba").is_dir():
            _say(f"warm-up failed (exit {proc.returncode}); the wheel ships without kernels, the first run "
                 f"compiles them:\n{proc.stderr[-2000:]}")
            return
        if proc.returncode != 0:       # the kernels it did compile are whole entries (numba writes atomically)
            _say(f"warm-up failed part-way (exit {proc.returncode}); the wheel ships the kernels it compiled, "
                 f"the first run compiles the others:\n{proc.stderr[-2000:]}")
        n = _add_to_wheel(wheel, cache / "numba", f"{BUNDLE}/numba")     # the layout of the user cache
        _say(f"{n} kernel file(s) added to {wheel.name} in {time.time() - t0:.0f} s")


def build_wheel(wheel_directory, config_settings=None, metadata_directory=None):
    name = _setuptools.build_wheel(wheel_directory, config_settings, metadata_directory)
    if _wanted():
        _compile_kernels(Path(wheel_directory) / name)
    return name
