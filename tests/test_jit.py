"""A cached kernel is never stale: numba keys its on-disk cache on the kernel's own source file
only, evade.jit.kernel adds every file whose numba functions the kernel calls (directly, through
a module attribute, transitively), and every evade kernel is built that way."""

from __future__ import annotations

import importlib
import pkgutil
import subprocess
import sys
import textwrap

from numba.core.dispatcher import Dispatcher

import evade
from evade.jit import _CacheWithSources, inlined_sources

DEEP = "from numba import njit\n\n@njit(cache=True)\ndef gain():\n    return {}\n"
MIDDLE = textwrap.dedent("""
    from evade.jit import kernel
    from deep import gain

    @kernel
    def twice():
        return 2.0 * gain()
""")
KERNEL = textwrap.dedent("""
    from numba import njit
    from evade.jit import kernel
    import middle

    @kernel
    def scaled(x):
        return later(x)          # defined below: the walk happens at the first call, not here

    @kernel
    def later(x):
        return middle.twice() * x

    @njit(cache=True)
    def scaled_plain(x):         # numba's own cache=True, for comparison
        return middle.twice() * x
""")
RUN = "import kernel\nprint(kernel.scaled(1.0), kernel.scaled_plain(1.0), len(kernel.scaled.stats.cache_hits))\n"


def _run(tmp_path) -> list[str]:
    env = {"NUMBA_CACHE_DIR": str(tmp_path / "cache"), "PATH": "/usr/bin:/bin"}
    proc = subprocess.run([sys.executable, "run.py"], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.split()


def test_editing_a_transitively_called_module_recompiles_the_cached_kernel(tmp_path):
    (tmp_path / "deep.py").write_text(DEEP.format("1.0"))
    (tmp_path / "middle.py").write_text(MIDDLE)
    (tmp_path / "kernel.py").write_text(KERNEL)
    (tmp_path / "run.py").write_text(RUN)
    assert _run(tmp_path) == ["2.0", "2.0", "0"]          # compiled and cached
    assert _run(tmp_path) == ["2.0", "2.0", "1"]          # loaded from the cache
    (tmp_path / "deep.py").write_text(DEEP.format("3.0"))
    # numba's own cache=True still runs the old helper; evade's kernel does not
    assert _run(tmp_path) == ["6.0", "2.0", "0"]
    assert _run(tmp_path) == ["6.0", "2.0", "1"]          # and is cached again


def _evade_kernels() -> list[Dispatcher]:
    out = []
    for info in pkgutil.walk_packages(evade.__path__, "evade."):
        if info.name.startswith(("evade.cli", "evade.reports")):
            continue
        module = importlib.import_module(info.name)
        out += [v for v in vars(module).values()
                if isinstance(v, Dispatcher) and v.py_func.__module__ == module.__name__]
    return out


def test_every_evade_kernel_covers_the_files_it_inlines():
    kernels = _evade_kernels()
    assert len(kernels) > 100
    plain = [k for k in kernels if not isinstance(k._cache, _CacheWithSources)]
    assert not plain, f"kernels cached on their own file only (use evade.jit.kernel): {plain}"
    eskf = next(k for k in kernels if k.py_func.__name__ == "_gnss_update")
    assert any(s.endswith("geo.py") for s in inlined_sources(eskf.py_func))
    model = next(k for k in kernels if k.py_func.__name__ == "model_eval")
    assert {"tyre.py", "vehicle.py"} <= {s.rsplit("/", 1)[-1] for s in inlined_sources(model.py_func)}


REFCOUNTING = textwrap.dedent("""
    import numpy as np
    from evade.jit import kernel

    @kernel(refcounted=True)
    def total_of_copy(x, out):                 # allocates a temporary
        out[0] = np.sum(x.copy())

    @kernel
    def total_of_copy_inheriting(x, out):
        out[0] = np.sum(x.copy())

    @kernel(refcounted=False)
    def loop(x, out):                          # array views, no reference counting
        for i in range(out.shape[0]):
            total_of_copy(x[i:], out[i:i + 1])

    @kernel(refcounted=False)
    def loop_inheriting(x, out):
        total_of_copy_inheriting(x, out)

    out = np.zeros(3)
    loop(np.arange(4.0), out)
    print(out.tolist())
    try:
        loop_inheriting(np.arange(4.0), np.zeros(1))
        print("compiled")
    except Exception as e:                     # numba's TypingError around NumbaRuntimeError
        print("refused" if "NRT required but not enabled" in str(e) else repr(e))
""")


def test_a_refcounted_kernel_may_allocate_under_a_loop_without_reference_counting(tmp_path):
    """kernel(refcounted=True) keeps numba's reference counting when called from a
    refcounted=False kernel (the navigation step calls the IMU error states' allocating helpers
    so); a kernel without the option inherits the caller's, and numba refuses its allocation."""
    (tmp_path / "run.py").write_text(REFCOUNTING)
    assert _run(tmp_path) == ["[6.0,", "6.0,", "5.0]", "refused"]
