"""evade's build backend (_build/evade_build.py): a non-editable wheel carries the kernels of a
replay compiled at build time, an editable install and EVADE_BUILD_KERNELS=0 compile nothing, and
the kernels of a real wheel load in a fresh process without compiling."""

from __future__ import annotations

import base64
import hashlib
import importlib.util
import json
import os
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import pytest
from setuptools import build_meta


@pytest.fixture(scope="module")
def backend(repo_root):
    spec = importlib.util.spec_from_file_location("evade_build", repo_root / "_build" / "evade_build.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_pyproject_names_the_in_tree_backend(repo_root):
    import tomllib

    system = tomllib.loads((repo_root / "pyproject.toml").read_text())["build-system"]
    assert (system["build-backend"], system["backend-path"]) == ("evade_build", ["_build"])
    assert "include _build/*.py" in (repo_root / "MANIFEST.in").read_text()     # in the sdist too


def test_only_a_wheel_with_kernels_needs_the_runtime_dependencies(backend, repo_root, monkeypatch):
    monkeypatch.chdir(repo_root)
    monkeypatch.delenv(backend.OPT_OUT, raising=False)
    with_kernels = backend.get_requires_for_build_wheel()
    assert any(r.startswith("numba") for r in with_kernels)
    for off in ("0", "false", "No", "off"):
        monkeypatch.setenv(backend.OPT_OUT, off)
        assert backend.get_requires_for_build_wheel() == build_meta.get_requires_for_build_wheel()
    # pip install -e: setuptools' own hooks, nothing compiled
    assert backend.build_editable is build_meta.build_editable
    assert backend.get_requires_for_build_editable is build_meta.get_requires_for_build_editable
    assert backend.build_sdist is build_meta.build_sdist


def _check_record(whl: Path) -> list[str]:
    with zipfile.ZipFile(whl) as zf:
        (record_name,) = [n for n in zf.namelist() if n.endswith(".dist-info/RECORD")]
        rows = [ln.split(",") for ln in zf.read(record_name).decode().splitlines() if ln]
        assert sorted(r[0] for r in rows) == sorted(zf.namelist())
        for name, digest, size in rows:
            if name == record_name:
                assert (digest, size) == ("", "")
                continue
            data = zf.read(name)
            assert digest == "sha256=" + base64.urlsafe_b64encode(hashlib.sha256(data).digest()).rstrip(b"=").decode()
            assert int(size) == len(data)
        return zf.namelist()


def test_kernels_are_added_to_the_wheel_with_its_record(backend, tmp_path):
    whl = tmp_path / "toy-1.0-py3-none-any.whl"
    with zipfile.ZipFile(whl, "w") as zf:
        zf.writestr("toy/__init__.py", "x = 1\n")
        data = b"x = 1\n"
        digest = base64.urlsafe_b64encode(hashlib.sha256(data).digest()).rstrip(b"=").decode()
        zf.writestr("toy-1.0.dist-info/RECORD", f"toy/__init__.py,sha256={digest},6\ntoy-1.0.dist-info/RECORD,,\n")
    kernels = tmp_path / "cache" / "numba"
    (kernels / "py311-numba0" / "evade.geo" / "abc").mkdir(parents=True)
    (kernels / "py311-numba0" / "evade.geo" / "abc" / "geo.f-3.py311.nbi").write_bytes(b"\x00index")
    (kernels / "py311-numba0" / "evade.geo" / "abc" / "geo.f-3.py311.0.nbc").write_bytes(b"\x01data" * 100)
    assert backend._add_to_wheel(whl, kernels, "evade/_kernels/numba") == 2
    names = _check_record(whl)
    assert "evade/_kernels/numba/py311-numba0/evade.geo/abc/geo.f-3.py311.nbi" in names
    assert "toy/__init__.py" in names


def _toy_wheel(tmp_path: Path) -> Path:
    whl = tmp_path / "toy-1.0-py3-none-any.whl"
    with zipfile.ZipFile(whl, "w") as zf:
        data = b"x = 1\n"
        zf.writestr("toy/__init__.py", data)
        digest = base64.urlsafe_b64encode(hashlib.sha256(data).digest()).rstrip(b"=").decode()
        zf.writestr("toy-1.0.dist-info/RECORD", f"toy/__init__.py,sha256={digest},6\ntoy-1.0.dist-info/RECORD,,\n")
    return whl


@pytest.mark.parametrize("compiled_some", [True, False])
def test_a_warm_up_that_fails_part_way_still_ships_what_it_compiled(backend, tmp_path, monkeypatch, compiled_some):
    """Should the build's warm-up fail (a part that raises, exit 1), the wheel keeps the kernels it
    did compile and says so; with nothing compiled it ships none. Either way the wheel is whole."""
    write = ("import os, pathlib; p = pathlib.Path(os.environ['EVADE_CACHE_DIR'], 'numba', 'py311-numba0', 'm', 'h'); "
             "p.mkdir(parents=True); (p / 'm.f-3.py311.nbi').write_bytes(b'index'); ") if compiled_some else ""
    monkeypatch.setattr(backend, "WARMUP", write + "import sys; print('a part raised', file=sys.stderr); sys.exit(1)")
    said = []
    monkeypatch.setattr(backend, "_say", said.append)
    whl = _toy_wheel(tmp_path)
    backend._compile_kernels(whl)
    names = _check_record(whl)
    bundled = [n for n in names if n.startswith("evade/_kernels/")]
    if compiled_some:
        assert bundled == ["evade/_kernels/numba/py311-numba0/m/h/m.f-3.py311.nbi"]
        assert any("failed part-way (exit 1)" in s and "a part raised" in s for s in said)
    else:
        assert bundled == [] and any("ships without kernels" in s for s in said)


REPLAY = textwrap.dedent("""
    import json
    from evade import jit, jitcache
    from evade.runner import replay, sample_drive
    replay(sample_drive(), (), None, None)
    print(json.dumps({"compiled": jit.compiled_from_source(), "jitcache": jitcache.__file__,
                      "loaded": sum(sum(k.stats.cache_hits.values()) for k in jit.KERNELS)}))
""")


@pytest.mark.slow
def test_a_real_wheel_replays_the_sample_drive_without_compiling(repo_root, tmp_path):
    """`pip wheel .` (the kernels compiled in two processes while it builds, minutes of CPU), then
    the wheel's evade in a fresh process with an empty user cache: the sample replay compiles
    nothing."""
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "EVADE_BUILD_KERNELS")}
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", str(repo_root), "--no-deps", "--no-build-isolation",
                           "-q", "-w", str(tmp_path / "dist")], capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stderr
    (whl,) = (tmp_path / "dist").glob("evade-*.whl")
    names = _check_record(whl)
    assert [n for n in names if n.startswith("evade/_kernels/numba/") and n.endswith(".nbi")]
    site = tmp_path / "site"
    zipfile.ZipFile(whl).extractall(site)
    env.update(EVADE_CACHE_DIR=str(tmp_path / "user-cache"), PYTHONPATH=str(site))
    proc = subprocess.run([sys.executable, "-c", REPLAY], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.splitlines()[-1])
    assert Path(out["jitcache"]).parent == site / "evade"
    assert out["compiled"] == 0 and out["loaded"] > 10, out
