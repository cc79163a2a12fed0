"""Where evade's kernels are cached (evade.jitcache), that a warm cache means no compilation in a
fresh process, that the cache follows the sources (not their path, not their mtime), and the
lines a first run prints while it compiles. Everything runs in fresh processes (subprocess): a
numba cache is only ever read by the process that starts cold."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from evade import jitcache

HELPER = "from evade.jit import kernel\n\n@kernel\ndef offset():\n    return {}\n"
TOY = textwrap.dedent("""
    from evade.jit import kernel
    import evade_toy_helper

    @kernel
    def shifted(x):
        return x + evade_toy_helper.offset()
""")
RUN = textwrap.dedent("""
    import json, sys
    from evade import jit, jitcache
    lines = []
    jitcache.report_compiles(lines.append)
    import evade_toy
    value = evade_toy.shifted(1.0)
    print(json.dumps({"value": value, "compiled": jit.compiled_from_source(),
                      "loaded": sum(sum(k.stats.cache_hits.values()) for k in jit.KERNELS),
                      "lines": lines, "folder": evade_toy.shifted._cache.cache_path}))
""")


def _env(cache: Path, **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", jitcache.CACHE_ENV)}
    env[jitcache.CACHE_ENV] = str(cache)
    env.update(extra)
    return env


def _run_toy(where: Path, cache: Path) -> dict:
    proc = subprocess.run([sys.executable, "run.py"], cwd=where, env=_env(cache), capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def _write_toy(where: Path, offset: str) -> None:
    where.mkdir(parents=True, exist_ok=True)
    (where / "evade_toy_helper.py").write_text(HELPER.format(offset))
    (where / "evade_toy.py").write_text(TOY)
    (where / "run.py").write_text(RUN)


def test_cache_root_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv(jitcache.CACHE_ENV, str(tmp_path / "c"))
    assert jitcache.cache_root() == tmp_path / "c"
    monkeypatch.delenv(jitcache.CACHE_ENV)
    if sys.platform.startswith("linux"):
        monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
        assert jitcache.cache_root() == tmp_path / "xdg" / "evade"
    d = jitcache.kernel_cache_dir()
    assert d.parent == jitcache.cache_root() / "numba"
    assert d.name.startswith(f"py{sys.version_info[0]}{sys.version_info[1]}-numba")


def test_cache_is_keyed_on_the_sources_not_their_place(tmp_path):
    """Compiled once; a second process loads it; a copy of the same sources elsewhere (another
    checkout, another virtual environment) loads it too; an edit of the inlined helper compiles
    again into a folder of its own, and the old sources still find theirs."""
    cache = tmp_path / "cache"
    first, second = tmp_path / "checkout1", tmp_path / "checkout2"
    _write_toy(first, "1.0")
    cold = _run_toy(first, cache)
    assert (cold["value"], cold["compiled"]) == (2.0, 2)      # shifted and the helper it calls
    assert Path(cold["folder"]).parent.name == "evade_toy"
    assert Path(cold["folder"]).is_relative_to(cache / "numba")
    warm = _run_toy(first, cache)
    assert (warm["value"], warm["compiled"], warm["loaded"]) == (2.0, 0, 1)
    assert warm["lines"] == []
    shutil.copytree(first, second)
    os.utime(second / "evade_toy.py", (1e9, 1e9))                 # another mtime: the content counts
    moved = _run_toy(second, cache)
    assert (moved["value"], moved["compiled"], moved["loaded"]) == (2.0, 0, 1)
    assert moved["folder"] == cold["folder"]
    (second / "evade_toy_helper.py").write_text(HELPER.format("5.0"))
    edited = _run_toy(second, cache)
    assert (edited["value"], edited["compiled"]) == (6.0, 2)
    assert edited["folder"] != cold["folder"]
    again = _run_toy(first, cache)                                  # the first checkout is still warm
    assert (again["value"], again["compiled"], again["loaded"]) == (2.0, 0, 1)


LINK = textwrap.dedent("""
    import json
    import numba
    from evade import jit
    import evade_toy, evade_toy_helper
    kernels = {"shifted": evade_toy.shifted, "offset": evade_toy_helper.offset}
    values = {"shifted": evade_toy.shifted(1.0), "offset": evade_toy_helper.offset()}
    libraries = {name: k.overloads[k.signatures[0]].library for name, k in kernels.items()}
    unparsed = {name: lib._shared_module is None and lib._linking_bitcode is not None
                for name, lib in libraries.items()}

    @numba.njit
    def doubled(x):                   # compiled in this process: links the loaded helper in
        return 2.0 * x + evade_toy_helper.offset()

    linked = doubled(1.0)
    helper = libraries["offset"]
    print(json.dumps({"values": values, "unparsed": unparsed, "linked": linked,
                      "parsed_when_linked": helper._shared_module is not None and helper._linking_bitcode is None,
                      "compiled": jit.compiled_from_source()}))
""")


def test_a_loaded_kernel_parses_its_linking_bitcode_only_when_a_new_kernel_links_it(tmp_path):
    """A kernel loaded from the cache keeps the bitcode numba needs to link it into another kernel
    unparsed (a third of the loading time); a kernel compiled later in the process that calls it
    gets it parsed, links and computes right."""
    where, cache = tmp_path / "src", tmp_path / "cache"
    _write_toy(where, "1.0")
    assert _run_toy(where, cache)["compiled"] == 2
    (where / "link.py").write_text(LINK)
    proc = subprocess.run([sys.executable, "link.py"], cwd=where, env=_env(cache), capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["compiled"] == 0
    assert out["values"] == {"shifted": 2.0, "offset": 1.0}
    assert out["unparsed"] == {"shifted": True, "offset": True}
    assert out["linked"] == 3.0
    assert out["parsed_when_linked"]


REBUILD = textwrap.dedent("""
    import json
    from numba.core.caching import CompileResultCacheImpl
    from evade import jit
    import evade_toy
    kernel = evade_toy.shifted
    kernel(1.0)
    cres = kernel.overloads[kernel.signatures[0]]
    out = {}
    for name, impl in (("numba", CompileResultCacheImpl(kernel.py_func)), ("evade", jit._LinkingOnDemandImpl(kernel.py_func))):
        payload = impl.reduce(cres)
        rebuilt = jit._LinkingOnDemandImpl(kernel.py_func).rebuild(cres.target_context, payload)
        out[name] = {"kind": payload[0][1], "value": rebuilt.entry_point(2.0),
                     "symbols_defined": all(rebuilt.library.get_pointer_to_function(f.name) != 0
                                            for f in cres.library._get_module_for_linking().functions
                                            if not f.is_declaration)}
    print(json.dumps(out))
""")


def test_cache_entries_of_either_kind_rebuild_to_a_working_kernel(tmp_path):
    """An entry as numba writes it (plain object code) and one as evade writes it (with the defined
    symbols, the linking bitcode unparsed) both rebuild into a callable kernel whose every symbol
    the JIT engine finds."""
    where = tmp_path / "src"
    _write_toy(where, "1.0")
    (where / "rebuild.py").write_text(REBUILD)
    proc = subprocess.run([sys.executable, "rebuild.py"], cwd=where, env=_env(tmp_path / "cache"),
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["numba"]["kind"] == "object"
    assert out["evade"]["kind"] != "object"
    for rebuilt in out.values():
        assert rebuilt["value"] == 3.0
        assert rebuilt["symbols_defined"]


def test_a_first_run_says_what_it_compiles(tmp_path):
    """One line when a kernel group starts compiling (whatever stderr is) and a summary; nothing
    when the cache is warm."""
    _write_toy(tmp_path / "src", "1.0")
    cold = _run_toy(tmp_path / "src", tmp_path / "cache")
    assert len(cold["lines"]) == 1, cold["lines"]
    assert cold["lines"][0].startswith("evade: compiling the evade_toy kernels")
    assert str(tmp_path / "cache") in cold["lines"][0]


def test_compile_report_counts_top_level_kernels_only():
    said: list[str] = []
    report = jitcache.CompileReport(said.append)
    report.started("evade.nav.eskf", "gnss_update")
    report.started("evade.geo", "skew")                 # compiled because gnss_update calls it
    report.finished()
    report.finished()
    report.started("evade.nav.eskf", "propagate_block")
    report.finished()
    report.started("evade.vse.kernel", "run_steps")
    report.finished()
    assert report.kernels == 3
    assert [s.split(" (")[0] for s in said] == ["evade: compiling the navigation filter kernels",
                                               "evade: compiling the vehicle state estimator kernels"]
    assert "compiled 3 kernel(s)" in report.summary()
    assert jitcache.CompileReport(said.append).summary() is None


def test_cache_usage_counts_data_files(tmp_path):
    (tmp_path / "a" / "b").mkdir(parents=True)
    (tmp_path / "a" / "b" / "k-1.py311.1.nbc").write_bytes(b"x" * 10)
    (tmp_path / "a" / "b" / "k-1.py311.nbi").write_bytes(b"y")
    usage = jitcache.cache_usage(tmp_path)
    assert (usage.entries, usage.bytes) == (1, 10)


REPLAY = textwrap.dedent("""
    import json, sys
    from numba.core import event
    from evade import jit
    from evade.runner import replay, sample_drive
    compiles = []
    class Count(event.Listener):
        def on_start(self, ev):
            compiles.append(ev.data["dispatcher"].py_func.__qualname__)
        def on_end(self, ev):
            pass
    event.register("numba:compile", Count())
    replay(sample_drive(), (), None, None)
    print(json.dumps({"misses": jit.compiled_from_source(), "compiles": compiles,
                      "loaded": sum(sum(k.stats.cache_hits.values()) for k in jit.KERNELS)}))
""")


def test_a_replay_with_a_warm_cache_compiles_nothing(tmp_path):
    """The whole replay of the sample drive in a fresh process, twice on the same cache (evade's
    own folder, as the suite uses it): the second run compiles no function at all (numba's compile
    events, which count the functions a kernel calls too) and loads every kernel it needs."""
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}

    def run() -> dict:
        proc = subprocess.run([sys.executable, "-c", REPLAY], cwd=tmp_path, env=env, capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr
        return json.loads(proc.stdout.splitlines()[-1])

    run()
    warm = run()
    assert warm["compiles"] == [] and warm["misses"] == 0, warm
    assert warm["loaded"] > 10


# ------------------------------------------------------------- kernels compiled into the wheel
CORE = ("__init__.py", "jit.py", "jitcache.py")        # all a toy kernel needs of evade
RUN_INSTALLED = RUN.replace('"folder":', '"jitcache": jitcache.__file__, "folder":')


def _installed_toy(site: Path, repo_root: Path) -> None:
    """A stand-in for an installed wheel: evade's kernel machinery and the toy kernels in one folder."""
    (site / "evade").mkdir(parents=True)
    for name in CORE:
        shutil.copyfile(repo_root / "evade" / name, site / "evade" / name)
    _write_toy(site, "1.0")


def _run_installed(site: Path, cache: Path) -> dict:
    (site / "run.py").write_text(RUN_INSTALLED)
    env = _env(cache, PYTHONPATH=str(site))
    proc = subprocess.run([sys.executable, "run.py"], cwd=site, env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}


def test_kernels_bundled_in_the_package_load_without_compiling(tmp_path, repo_root):
    """What `pip install .` ships (evade/_kernels/, the layout of the user cache, compiled when the
    wheel was built): a fresh process with an empty user cache loads the kernel from there and
    compiles nothing, the user cache is seeded and the package folder left as it was; after an
    edit of the inlined helper the bundled kernel is not used (compiled again)."""
    site = tmp_path / "site"
    _installed_toy(site, repo_root)
    build_cache = tmp_path / "build-cache"
    built = _run_installed(site, build_cache)
    assert built["compiled"] == 2 and Path(built["jitcache"]).parent == site / "evade"
    shutil.copytree(build_cache / "numba", site / "evade" / jitcache.BUNDLE_DIR / "numba")
    bundle = _files(site / "evade" / jitcache.BUNDLE_DIR)
    user = tmp_path / "user-cache"
    seeded = _run_installed(site, user)
    assert (seeded["value"], seeded["compiled"], seeded["loaded"], seeded["lines"]) == (2.0, 0, 1, [])
    assert Path(seeded["folder"]).is_relative_to(user / "numba")
    assert any(p.suffix == ".nbi" for p in Path(seeded["folder"]).iterdir())
    assert _files(site / "evade" / jitcache.BUNDLE_DIR) == bundle
    again = _run_installed(site, user)                         # from the user cache now
    assert (again["compiled"], again["loaded"]) == (0, 1)
    (site / "evade_toy_helper.py").write_text(HELPER.format("5.0"))
    edited = _run_installed(site, tmp_path / "user-cache-2")
    assert (edited["value"], edited["compiled"]) == (6.0, 2)


def test_seed_from_bundle_copies_only_what_the_user_cache_lacks(tmp_path, monkeypatch):
    monkeypatch.setenv(jitcache.CACHE_ENV, str(tmp_path / "user"))
    rel = Path("numba", "py3-numba0", "mod", "abc")
    src, dst = tmp_path / "bundle" / rel, tmp_path / "user" / rel
    src.mkdir(parents=True)
    dst.mkdir(parents=True)
    for name, data in (("k-1.py3.nbi", b"i"), ("k-1.py3.0.nbc", b"d0"), ("k-1.py3.1.nbc", b"d1"),
                       ("other-9.py3.nbi", b"o")):
        (src / name).write_bytes(data)
    assert jitcache.seed_from_bundle(dst, "k-1.py3", bundle=tmp_path / "bundle")
    assert sorted(p.name for p in dst.iterdir()) == ["k-1.py3.0.nbc", "k-1.py3.1.nbc", "k-1.py3.nbi"]
    (dst / "k-1.py3.nbi").write_bytes(b"user's own")
    assert not jitcache.seed_from_bundle(dst, "k-1.py3", bundle=tmp_path / "bundle")
    assert (dst / "k-1.py3.nbi").read_bytes() == b"user's own"
    assert not jitcache.seed_from_bundle(dst, "missing-1.py3", bundle=tmp_path / "bundle")
    assert not jitcache.seed_from_bundle(tmp_path / "elsewhere", "k-1.py3", bundle=tmp_path / "bundle")


def test_a_numba_without_the_engines_symbol_set_rebuilds_evades_entries_its_own_way():
    """Should a numba's JIT engine keep its defined symbols otherwise, evade's entry goes to
    numba's own unserializer as the plain kind it extends (object code and linking bitcode)."""
    from evade import jit

    seen = []

    class Library:
        @staticmethod
        def _unserialize(codegen, state):
            seen.append(state)
            return "numba's library"

    class Codegen:
        _library_class = Library
        _engine = object()            # no _defined_symbols

    state = ("kernel", jit._LINKING_ON_DEMAND, (b"elf", b"bitcode", frozenset({"f"})))
    assert jit._unserialize_linking_on_demand(Codegen(), state) == "numba's library"
    assert seen == [("kernel", "object", (b"elf", b"bitcode"))]


def _run_toy_raw(where: Path, cache: Path, script: str = "run.py") -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, script], cwd=where, env=_env(cache), capture_output=True, text=True)


@pytest.mark.parametrize("part", ["data", "index"])
def test_a_damaged_cache_entry_is_compiled_again_and_replaced(tmp_path, part):
    """A cache entry cut short (a full disk, a killed process) is not a numba traceback: the
    replay says which kernel and folder, compiles it again and the new entry replaces the
    damaged one, so the next process loads it."""
    cache = tmp_path / "cache"
    _write_toy(tmp_path / "src", "2.0")
    first = _run_toy(tmp_path / "src", cache)
    assert first["compiled"] == 2
    folder = Path(first["folder"])
    files = sorted(folder.glob("evade_toy.shifted-*" + (".nbc" if part == "data" else ".nbi")))
    assert files
    for f in files:
        f.write_bytes(f.read_bytes()[:40])
    proc = _run_toy_raw(tmp_path / "src", cache)
    assert proc.returncode == 0, proc.stderr
    again = json.loads(proc.stdout)
    assert again["value"] == 3.0 and again["compiled"] == 1          # the helper still loads
    assert "evade: the cached kernel evade_toy.shifted in " in proc.stderr
    assert "could not be read (UnpicklingError" in proc.stderr and "compiling it again" in proc.stderr
    assert "Traceback" not in proc.stderr
    healed = _run_toy(tmp_path / "src", cache)
    assert healed["value"] == 3.0 and healed["compiled"] == 0


def test_a_cache_that_cannot_be_written_still_runs_the_kernel(tmp_path):
    """Saving a compiled kernel that fails (here numba's write raising ENOSPC) is one line on
    stderr; the kernel runs all the same, and the next process compiles it again."""
    cache = tmp_path / "cache"
    _write_toy(tmp_path / "src", "2.0")
    (tmp_path / "src" / "full.py").write_text(textwrap.dedent("""
        import errno
        from numba.core.caching import IndexDataCacheFile
        def no_space(self, key, data):
            raise OSError(errno.ENOSPC, "No space left on device")
        IndexDataCacheFile.save = no_space
        exec(open("run.py").read())
    """))
    proc = _run_toy_raw(tmp_path / "src", cache, "full.py")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["value"] == 3.0 and out["compiled"] == 2
    assert "evade: could not cache the compiled kernel evade_toy.shifted in " in proc.stderr
    assert "No space left on device" in proc.stderr and "Traceback" not in proc.stderr
    assert _run_toy(tmp_path / "src", cache)["compiled"] == 2


LIGHT = textwrap.dedent("""
    from evade.jit import kernel
    import numpy as np

    @kernel
    def distinct(keys):                # a set: the NRT's and the hash secrets' symbols
        return float(len(set(keys)))

    @kernel
    def norm_of(a):                    # numpy's linalg: a lowering registry of its own
        return np.linalg.norm(a @ a)
""")
LIGHT_RUN = textwrap.dedent("""
    import json, sys
    import numpy as np
    import numba.core.base as base
    calls = []
    refresh = base.BaseContext.refresh
    base.BaseContext.refresh = lambda self: (calls.append(1), refresh(self))[1]
    from evade import jit
    import evade_light
    a = evade_light.distinct(np.array([3, 1, 3, 2, 3]))
    b = evade_light.norm_of(np.eye(2) * 2.0)
    loaded_refreshes = len(calls)

    import numba

    @numba.njit                        # compiled after the loads, in the same process, never cached
    def later(x):
        return np.sum(np.cumsum(x))
    c = later(np.arange(4.0))
    print(json.dumps({"values": [a, b, c], "refreshes_while_loading": loaded_refreshes,
                      "compiled": jit.compiled_from_source(), "light": jit.light_load()}))
""")


def test_cached_kernels_load_without_numbas_full_refresh_and_compile_after(tmp_path):
    """A warm cache: the kernels (a set, numpy's linalg) load and compute right without
    numba's target_context.refresh() on the numba versions prepare_to_load was read for, and a
    kernel compiled afterwards in that process (numba's compiler refreshes then) is right too."""
    cache = tmp_path / "cache"
    (tmp_path / "evade_light.py").write_text(LIGHT)
    (tmp_path / "run.py").write_text(LIGHT_RUN)

    def run() -> dict:
        proc = subprocess.run([sys.executable, "run.py"], cwd=tmp_path, env=_env(cache), capture_output=True,
                              text=True)
        assert proc.returncode == 0, proc.stderr
        return json.loads(proc.stdout)

    cold = run()
    warm = run()
    assert cold["values"] == warm["values"] == [3.0, 4.0 * 2 ** 0.5, 10.0]
    assert cold["compiled"] == 2 and warm["compiled"] == 0   # evade's kernels: compiled, then loaded
    if warm["light"]:
        assert warm["refreshes_while_loading"] == 0
    else:
        assert warm["refreshes_while_loading"] > 0


def test_prepare_to_load_runs_numbas_refresh_on_other_numba_versions(monkeypatch):
    from evade import jit

    calls = []

    class Context:
        def refresh(self):
            calls.append("refresh")

    monkeypatch.setattr(jit.numba, "__version__", "0.59.1")
    assert jit.light_load() is False
    jit.prepare_to_load(Context())
    assert calls == ["refresh"]
    for version in ("0+untagged.1.gabcdef", "", "dev"):      # a source build's version: no traceback
        monkeypatch.setattr(jit.numba, "__version__", version)
        assert jit.light_load() is False
    monkeypatch.setattr(jit.numba, "__version__", "0.68.2rc1")
    assert jit.light_load() is True
